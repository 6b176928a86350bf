"""Torch intra-op thread counts on the hot paths: the env's step / reset and the training
collection run at their configured count and hand the caller's count back."""

from __future__ import annotations

import pytest
import torch

from robodreamer.utils.threads import torch_threads


@pytest.fixture
def two_threads():
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(previous)


def test_torch_threads_sets_and_restores_the_count(two_threads):
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == 2
    with torch_threads(None):
        assert torch.get_num_threads() == 2
    with pytest.raises(RuntimeError, match="boom"):
        with torch_threads(1):
            raise RuntimeError("boom")
    assert torch.get_num_threads() == 2  # restored after an exception too
    with pytest.raises(ValueError, match="intra-op threads must be >= 1"):
        with torch_threads(0):
            pass


def test_env_steps_and_resets_at_its_torch_threads(two_threads, monkeypatch):
    import robodreamer.envs.g1_tracking as g1

    seen = []
    real_score, real_observe = g1.G1TrackingEnv._score, g1.G1TrackingEnv._observe

    def score(self, *a, **k):
        seen.append(("step", torch.get_num_threads()))
        return real_score(self, *a, **k)

    def observe(self, *a, **k):
        seen.append(("observe", torch.get_num_threads()))
        return real_observe(self, *a, **k)

    monkeypatch.setattr(g1.G1TrackingEnv, "_score", score)
    monkeypatch.setattr(g1.G1TrackingEnv, "_observe", observe)
    for threads, expected in ((1, 1), (None, 2)):
        env = g1.G1TrackingEnv(g1.G1TrackingConfig(num_envs=2, torch_threads=threads), "stand")
        seen.clear()
        td = env.reset()
        assert torch.get_num_threads() == 2
        env.rand_step(td)
        assert torch.get_num_threads() == 2
        env.close()
        assert ("step", expected) in seen and ("observe", expected) in seen
        assert {n for _, n in seen} == {expected}
    with pytest.raises(ValueError, match="torch_threads must be >= 1"):
        g1.G1TrackingConfig(torch_threads=0)


def test_stage_loop_collects_at_collect_threads_and_updates_at_the_process_count(two_threads):
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv
    from robodreamer.training.config import preset
    from robodreamer.training.stage import run_stage_loop

    env = G1TrackingEnv(G1TrackingConfig(num_envs=2), "stand")
    batch = env.rollout(2, break_when_any_done=False)  # a (2, 2) batch with every key the loop logs
    env.close()
    counts = {"collect": [], "update": []}

    class Collector:
        def __iter__(self):
            while True:
                counts["collect"].append(torch.get_num_threads())
                yield batch.clone()

        def shutdown(self):
            pass

    class Logger:
        def log(self, it, row):
            pass

        def close(self):
            pass

    def update(batch, it):
        counts["update"].append(torch.get_num_threads())
        return {}

    for threads, expected in ((1, 1), (None, 2)):
        counts = {"collect": [], "update": []}
        cfg = preset("teacher", "smoke", iterations=3, collect_threads=threads)
        it, steps, _ = run_stage_loop(cfg, "t", Collector(), None, Logger(), update, lambda *a: None, 0, 0, 0.0)
        assert (it, steps) == (3, 12)  # 3 batches of 2 x 2
        assert counts["collect"] == [expected] * 3 and counts["update"] == [2] * 3
    with pytest.raises(ValueError, match="collect_threads must be >= 1"):
        preset("teacher", "smoke", collect_threads=0)


def test_evaluation_runs_at_its_torch_threads_and_restores_the_count(two_threads, monkeypatch):
    import robodreamer.evaluation.protocols as P

    seen = []
    real = P.evaluate_policy

    def evaluate_policy(env, module, **kw):
        seen.append(torch.get_num_threads())
        return real(env, module, **kw)

    monkeypatch.setattr(P, "evaluate_policy", evaluate_policy)
    results = {}
    for threads in (1, None):
        cfg = P.EvalConfig(clip="stand", num_envs=2, episode_s=0.2, torch_threads=threads)
        results[threads] = P.evaluate("zero", None, "clean", cfg).metrics["mpkpe"]
        assert torch.get_num_threads() == 2
    assert seen == [1, 2]
    assert results[1] == pytest.approx(results[None], abs=1e-6)  # the thread count does not change the values
