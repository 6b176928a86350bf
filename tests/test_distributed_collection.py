"""Collection on several processes (robodreamer.collectors.distributed): config checks, worker envs,
MultiSync / MultiAsync collectors with the real G1 env and teacher policy, weight sync, and the
teacher / student loops on them. (Ray: tests/test_ray_collector.py.)"""

from __future__ import annotations

import copy
import pickle

import pytest
import torch

from robodreamer import keys
from robodreamer.collectors.distributed import WorkerEnvFactory, make_collector, ray_address, worker_threads
from robodreamer.modules import make_ppo_actor
from robodreamer.training.config import apply_overrides, envs_per_worker, preset
from robodreamer.training.policies import make_teacher_policy, teacher_in_keys
from robodreamer.training.teacher import make_teacher_env


def test_config_fields_validate():
    assert preset("teacher", "cpu").collector == "single" and preset("student", "cpu").num_workers == 1
    cfg = preset("teacher", "smoke", collector="multisync", num_workers=2)
    assert envs_per_worker(cfg) == 2 and envs_per_worker(preset("student", "cpu")) == 64
    with pytest.raises(ValueError, match="not divisible by num_workers=3"):
        preset("teacher", "smoke", collector="multisync", num_workers=3)
    with pytest.raises(ValueError, match="collector must be one of"):
        preset("student", "smoke", collector="threads")
    with pytest.raises(ValueError, match="num_workers must be 1"):
        preset("teacher", "smoke", num_workers=2)
    with pytest.raises(ValueError, match="num_workers must be >= 1"):
        preset("teacher", "smoke", collector="ray", num_workers=0)
    cfg = apply_overrides(
        preset("student", "cpu"), ["collector='multiasync'", "num_workers=4", "ray_address='10.0.0.1:6379'"]
    )
    assert (cfg.collector, envs_per_worker(cfg), cfg.ray_address) == ("multiasync", 16, "10.0.0.1:6379")


def test_single_collector_hands_out_each_batch_once_and_never_rewrites_it():
    """The in-process collector stacks every batch into new tensors and returns it without a
    clone: a batch kept by the caller must stay as it was while the next ones are collected,
    and hold the values a default TorchRL Collector (buffer + clone) collects from the same seeds."""
    from torchrl.collectors import Collector

    cfg = preset("teacher", "smoke", seed=3)
    batches = {}
    for kind in ("ours", "torchrl"):
        torch.manual_seed(0)
        policy = make_ppo_actor(make_teacher_policy(cfg), in_keys=teacher_in_keys())
        env = make_teacher_env(cfg)
        if kind == "ours":
            col, _ = make_collector(cfg, make_teacher_env, policy, env=env)
            assert col.return_same_td and not col._use_buffers
        else:
            col = Collector(
                env,
                policy,
                frames_per_batch=cfg.num_envs * cfg.steps_per_env,
                total_frames=-1,
                auto_register_policy_transforms=False,
            )
        try:
            it = iter(col)
            first = next(it)
            kept = first.clone()
            later = [next(it) for _ in range(2)]
        finally:
            col.shutdown()
            env.close()
        assert all(b.get(keys.TEACHER_WINDOW).data_ptr() != first.get(keys.TEACHER_WINDOW).data_ptr() for b in later)
        assert (first == kept).all(), "a later batch overwrote the first one"
        batches[kind] = [first, *later]
    for ours, ref in zip(batches["ours"], batches["torchrl"]):
        assert set(ours.keys(True, True)) == set(ref.keys(True, True))
        for key in ref.keys(True, True):
            assert torch.equal(ours[key], ref[key]), key


def test_ray_address_resolution(monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    cfg = preset("teacher", "smoke", collector="ray", num_workers=2)
    assert ray_address(cfg) is None  # start a local cluster
    monkeypatch.setenv("RAY_ADDRESS", "head:6379")
    assert ray_address(cfg) == "head:6379"
    cfg.ray_address = "other:6379"
    assert ray_address(cfg) == "other:6379"  # the config wins over the environment


def test_worker_env_factory():
    cfg = preset("teacher", "smoke", collector="multisync", num_workers=2, seed=5)
    factory = pickle.loads(pickle.dumps(WorkerEnvFactory(make_teacher_env, cfg, 1)))
    assert (factory.cfg.num_envs, factory.cfg.seed, factory.cfg.collector, factory.cfg.num_workers) == (
        2,
        6,
        "single",
        1,
    )
    assert factory.cfg.num_threads == worker_threads(cfg) >= 1
    state = torch.random.get_rng_state()
    env = factory()  # in the creating process: the global generator is left alone
    assert torch.equal(torch.random.get_rng_state(), state)
    try:
        assert env.batch_size == (2,) and env.base_env.cfg.seed == 6
        assert env.base_env.physics.num_threads == factory.cfg.num_threads
    finally:
        env.close()
    ray_cfg = preset("teacher", "smoke", collector="ray", num_workers=2)
    assert (
        worker_threads(ray_cfg) == 1
        and worker_threads(preset("teacher", "smoke", collector="ray", num_workers=2, num_threads=3)) == 3
    )


def _loc(actor, batch) -> torch.Tensor:
    with torch.no_grad():
        return actor(batch.select(*teacher_in_keys()).clone())[keys.LOC]


def _perturb_(actor, policy, batch) -> None:
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.05 * torch.randn_like(p))
    policy.update_normalizer(batch.get(keys.TEACHER_OBS))  # buffers must travel too


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["multisync", "multiasync"])
def test_process_collectors_ship_weights(kind):
    torch.manual_seed(0)
    cfg = preset("teacher", "smoke", collector=kind, num_workers=2)
    policy = make_teacher_policy(cfg)
    actor = make_ppo_actor(policy, in_keys=teacher_in_keys())
    old = copy.deepcopy(actor)
    collector, env = make_collector(cfg, make_teacher_env, actor)
    assert env is None
    try:
        it = iter(collector)
        b1 = next(it)
        expected = (2, 2, cfg.steps_per_env) if kind == "multisync" else (2, cfg.steps_per_env)
        assert b1.batch_size == expected and b1.names[-1] == "time"
        torch.testing.assert_close(b1[keys.LOC], _loc(old, b1), atol=1e-5, rtol=1e-5)
        if kind == "multisync":
            # workers are seeded apart: different start states and different exploration noise
            assert not torch.allclose(b1[keys.TEACHER_OBS][0, :, 0], b1[keys.TEACHER_OBS][1, :, 0])
            noise = (b1[keys.ACTION] - b1[keys.LOC]) / b1[keys.SCALE]
            assert not torch.allclose(noise[0], noise[1])
        _perturb_(actor, policy, b1)
        new = copy.deepcopy(actor)
        b2 = next(it)  # not synced yet: still the old weights
        torch.testing.assert_close(b2[keys.LOC], _loc(old, b2), atol=1e-5, rtol=1e-5)
        assert not torch.allclose(_loc(new, b2), b2[keys.LOC], atol=1e-3)
        collector.update_policy_weights_()
        if kind == "multisync":
            b3 = next(it)
            torch.testing.assert_close(b3[keys.LOC], _loc(new, b3), atol=1e-5, rtol=1e-5)
        else:
            # rollouts in flight during the update may mix both versions (step by step, never within
            # a policy call: atomic sync); a rollout started after the update is all new weights
            after = [next(it) for _ in range(4)]
            for b in after:
                stored = b[keys.LOC]
                is_old = torch.isclose(stored, _loc(old, b), atol=1e-5).all(-1)
                is_new = torch.isclose(stored, _loc(new, b), atol=1e-5).all(-1)
                assert (is_old | is_new).all()
            assert is_new.all()
    finally:
        collector.shutdown()


@pytest.mark.slow
def test_teacher_multisync_then_student_multiasync(tmp_path):
    from robodreamer.training.student import distill_student
    from robodreamer.training.teacher import train_teacher

    tcfg = preset("teacher", "smoke", collector="multisync", num_workers=2, wandb="disabled")
    summary = train_teacher(tcfg, tmp_path / "teacher")
    assert summary["iterations"] == 2 and summary["env_steps"] == 2 * tcfg.num_envs * tcfg.steps_per_env
    scfg = preset("student", "smoke", collector="multiasync", num_workers=2, wandb="disabled", iterations=3)
    summary = distill_student(scfg, tmp_path / "teacher" / "teacher.pt", tmp_path / "student")
    # multiasync: each iteration trains on one worker's rollout (num_envs / num_workers envs)
    assert summary["iterations"] == 3 and summary["env_steps"] == 3 * (scfg.num_envs // 2) * scfg.steps_per_env
    assert (tmp_path / "student" / "student.pt").is_file()


def test_cli_dispatches_collector_benchmark(monkeypatch):
    import robodreamer.benchmarks.collector_bench as bench
    from robodreamer.cli import main

    seen = {}
    monkeypatch.setattr(bench, "run", lambda **kw: seen.update(kw))
    assert (
        main(["benchmark", "collector", "--workers", "4", "--num-envs", "32", "--batch-steps", "12", "--repeats", "2"])
        == 0
    )
    assert (seen["workers"], seen["num_envs"], seen["steps"], seen["repeats"]) == (4, 32, 12, 2)


def test_weight_sync_uses_schemes_and_no_updater_subclass_of_ours():
    """The filtered TorchRL deprecation warnings are about TorchRL's own classes only: no
    RoboDreamer class subclasses WeightUpdaterBase (its warning would not be filtered)."""
    from torchrl.collectors.weight_update import WeightUpdaterBase

    import robodreamer.collectors  # noqa: F401  (imports torchrl.collectors and our collector code)
    import robodreamer.collectors.distributed  # noqa: F401

    def subclasses(cls):
        for sub in cls.__subclasses__():
            yield sub
            yield from subclasses(sub)

    found = list(subclasses(WeightUpdaterBase))
    assert {c.__name__ for c in found} >= {"VanillaWeightUpdater", "MultiProcessedWeightUpdater"}
    assert all(c.__module__.startswith("torchrl.") for c in found), [f"{c.__module__}.{c.__name__}" for c in found]
