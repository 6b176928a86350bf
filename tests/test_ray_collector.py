"""Ray collection through TorchRL's RayCollector (robodreamer.collectors.distributed, collector="ray").

A local Ray head (2 CPUs, loopback only, no dashboard) serves two remote collectors, each on
its own G1 env (2 worlds) with the real teacher policy. One PPO step on the first batch, then
``update_policy_weights_()``: the next batch's stored action means must be those of the
updated policy (parameters and normaliser buffers) and no longer those of the old one.
"""

from __future__ import annotations

import copy
import importlib.util
import json

import pytest
import torch

from robodreamer import keys

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("ray") is None, reason="ray not installed: pip install 'robodreamer[ray]'"
)


@pytest.fixture(scope="module")
def local_ray():
    import ray

    from robodreamer.collectors.distributed import init_ray

    assert not ray.is_initialized()
    init_ray(None, num_cpus=2, log_to_driver=False, object_store_memory=256 * 1024**2)
    try:
        yield ray
    finally:
        ray.shutdown()


def test_local_head_is_loopback_only(local_ray):
    nodes = local_ray.nodes()
    assert len(nodes) == 1 and nodes[0]["NodeManagerAddress"] == "127.0.0.1"
    assert local_ray.cluster_resources()["CPU"] == 2


def test_ray_collector_trains_and_ships_weights(local_ray, monkeypatch):
    from robodreamer.collectors.distributed import make_collector
    from robodreamer.modules import make_critic, make_ppo_actor
    from robodreamer.objectives import TeacherLoss, compute_advantages, ppo_update
    from robodreamer.training.config import preset
    from robodreamer.training.policies import make_teacher_policy, teacher_in_keys
    from robodreamer.training.teacher import make_teacher_env

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    torch.manual_seed(0)
    cfg = preset("teacher", "smoke", collector="ray", num_workers=2)
    policy = make_teacher_policy(cfg)
    actor = make_ppo_actor(policy, in_keys=teacher_in_keys())
    critic = make_critic()
    loss = TeacherLoss(actor, critic)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
    old = copy.deepcopy(actor)

    def loc(module, batch):
        with torch.no_grad():
            return module(batch.select(*teacher_in_keys()).clone())[keys.LOC]

    collector, env = make_collector(cfg, make_teacher_env, actor)
    assert env is None and collector.num_workers == 2
    try:
        it = iter(collector)
        b1 = next(it)
        assert b1.batch_size == (2, 2, cfg.steps_per_env)
        torch.testing.assert_close(b1[keys.LOC], loc(old, b1), atol=1e-5, rtol=1e-5)
        assert not torch.allclose(b1[keys.TEACHER_OBS][0, :, 0], b1[keys.TEACHER_OBS][1, :, 0])  # seeded apart
        # each remote collector returns consecutive steps: obs_{t+1} = next obs_t unless the episode ended
        cont = ~b1["next", keys.DONE][..., :-1, :].expand(-1, -1, -1, b1[keys.TEACHER_OBS].shape[-1])
        torch.testing.assert_close(
            b1[keys.TEACHER_OBS][..., 1:, :][cont], b1["next", keys.TEACHER_OBS][..., :-1, :][cont]
        )
        assert cont.any()
        # one training step (PPO + consistency) and the normaliser update, as train_teacher does
        compute_advantages(loss, b1)
        stats = ppo_update(loss, optim, b1, epochs=1, minibatches=2)
        assert torch.isfinite(torch.tensor(stats["loss"]))
        policy.update_normalizer(b1.get(keys.TEACHER_OBS))
        new = copy.deepcopy(actor)
        assert not torch.allclose(loc(new, b1), b1[keys.LOC], atol=1e-4)  # the update changed the policy
        collector.update_policy_weights_()
        b2 = next(it)
        torch.testing.assert_close(b2[keys.LOC], loc(new, b2), atol=1e-5, rtol=1e-5)
        assert not torch.allclose(b2[keys.LOC], loc(old, b2), atol=1e-4)
    finally:
        collector.shutdown()


def test_train_teacher_with_ray_collector(local_ray, tmp_path, monkeypatch):
    """The config path: collector="ray" runs the teacher loop on the (already running) cluster."""
    from robodreamer.training.config import preset
    from robodreamer.training.teacher import train_teacher

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    cfg = preset("teacher", "smoke", collector="ray", num_workers=2, wandb="disabled")
    summary = train_teacher(cfg, tmp_path)
    assert summary["iterations"] == 2 and summary["env_steps"] == 2 * cfg.num_envs * cfg.steps_per_env
    assert (tmp_path / "teacher.pt").is_file()
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]  # one log row per iteration, as the local collector gives
    assert summary["collect_s"] == pytest.approx(sum(r["collect_s"] for r in rows))
    assert local_ray.is_initialized()  # a cluster the loop did not start is left running
