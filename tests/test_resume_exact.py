"""A resumed run starts from exactly what its checkpoint holds, and not from a fresh start.

The collected data of a resumed run differ from those of an uninterrupted one (the env is
rebuilt and re-reset, its state is not checkpointed), so "N + M straight == N, then resume M"
does not hold bit for bit. What is compared instead is the state the resumed run takes its
first optimiser step from: ``torch.optim.Adam.step`` is wrapped (the training code is not
touched) to snapshot, before the first step of a run, every parameter the optimiser updates
and the optimiser's ``state_dict()`` (Adam moments, step counts, param-group learning rates).

- resumed: each of those parameters equals, element for element, a tensor of the checkpoint's
  modules, and the optimiser state equals the checkpoint's (every tensor ``torch.equal``, the
  param groups ``==``); the first update uses the checkpoint's adapted learning rate (the KL
  schedule's state), and the observation normalisers go on counting from the saved count;
- a fresh run of the same seed takes its first step from different parameters, an empty
  optimiser state and the configured learning rate: a resume that silently re-initialised
  would fail every check above.
"""

from __future__ import annotations

import json

import pytest
import torch

from robodreamer.training.config import preset


class FirstStepSnapshots:
    """Wraps ``torch.optim.Adam.step``: ``arm()`` makes the next step record the optimiser's
    parameters and state before it runs (one snapshot per ``arm()``)."""

    def __init__(self, monkeypatch):
        self.snapshots: list[dict] = []
        self._armed = False
        real_step = torch.optim.Adam.step

        def step(opt, *args, **kwargs):
            if self._armed:
                self._armed = False
                sd = opt.state_dict()
                self.snapshots.append(
                    {
                        "params": [p.detach().clone() for g in opt.param_groups for p in g["params"]],
                        "state": {
                            i: {k: v.clone() if torch.is_tensor(v) else v for k, v in s.items()}
                            for i, s in sd["state"].items()
                        },
                        "param_groups": [dict(g) for g in sd["param_groups"]],
                    }
                )
            return real_step(opt, *args, **kwargs)

        monkeypatch.setattr(torch.optim.Adam, "step", step)

    def arm(self) -> None:
        self._armed = True

    def pop(self) -> dict:
        assert self.snapshots and not self._armed, "the run took no torch.optim.Adam step"
        return self.snapshots.pop()


#: one torch thread (tests/conftest.py): on a shared 2-core machine a second OpenMP thread mostly spins
pytestmark = pytest.mark.usefixtures("one_thread")


def _rows(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def _saved_tensors(payload, names):
    return {f"{m}.{k}": v for m in names for k, v in payload["modules"][m].items()}


def _assert_params_are_the_saved_ones(params, saved: dict):
    """Every optimised tensor equals (shape and every element) one of the checkpoint's tensors,
    and the matched tensors account for every saved parameter element but the normalisers'."""
    matched = set()
    for i, p in enumerate(params):
        names = [n for n, t in saved.items() if t.shape == p.shape and t.dtype == p.dtype and torch.equal(t, p)]
        assert names, f"optimised tensor {i} {tuple(p.shape)} is none of the checkpoint's tensors"
        matched.update(names)
    assert sum(p.numel() for p in params) == sum(
        t.numel() for n, t in saved.items() if t.is_floating_point() and "obs_norm." not in n
    )


def _assert_optimizer_state_is(snapshot, saved_optim):
    assert snapshot["param_groups"] == saved_optim["param_groups"]
    # (a parameter that never gets a gradient, the teacher's unused mask token, has no Adam state)
    assert snapshot["state"].keys() == saved_optim["state"].keys() and 0 < len(snapshot["state"]) <= len(
        snapshot["params"]
    )
    for i, state in saved_optim["state"].items():
        assert state.keys() == snapshot["state"][i].keys(), i
        for k, v in state.items():
            assert torch.equal(torch.as_tensor(snapshot["state"][i][k]), torch.as_tensor(v)), (i, k)


def test_a_resumed_teacher_starts_from_exactly_the_saved_parameters_optimizer_and_schedule(tmp_path, monkeypatch):
    from robodreamer.training.teacher import train_teacher

    n, m = 2, 2
    snaps = FirstStepSnapshots(monkeypatch)
    cfg = preset("teacher", "smoke", iterations=n, backbone="gru", d_model=16, wandb="disabled", save_every=1)
    frames = cfg.num_envs * cfg.steps_per_env
    run = tmp_path / "run"
    snaps.arm()
    train_teacher(cfg, run)
    fresh_start = snaps.pop()
    saved = torch.load(run / "latest.pt", weights_only=True)
    assert saved["step"] == n and saved["extra"]["env_steps"] == n * frames
    saved_lr = saved["extra"]["lr_schedule"]["lr"]
    assert saved_lr == saved["optimizer"]["param_groups"][0]["lr"]
    # the KL rule moved the rate in 2 iterations (KL ~0.06 > 2 x 0.01), so the schedule's state is visible
    assert saved_lr != cfg.ppo.lr

    snaps.arm()
    cfg.iterations = n + m
    train_teacher(cfg, run, resume=True)
    resumed = snaps.pop()
    tensors = _saved_tensors(saved, ("policy", "critic"))
    _assert_params_are_the_saved_ones(resumed["params"], tensors)
    _assert_optimizer_state_is(resumed, saved["optimizer"])
    steps = [s["step"] for s in saved["optimizer"]["state"].values()]
    assert all(int(s) == n * cfg.ppo.epochs * cfg.ppo.minibatches for s in steps)  # Adam's step count carried on
    rows = _rows(run)
    assert [r["step"] for r in rows] == list(range(1, n + m + 1))
    assert rows[n]["lr"] == saved_lr  # the first resumed update used the saved adapted rate
    assert [r["env_steps"] for r in rows[n:]] == [frames * s for s in range(n + 1, n + m + 1)]
    final = torch.load(run / "latest.pt", weights_only=True)
    for mod in ("policy", "critic"):  # the normalisers counted on from the saved count
        key = (
            "obs_norm.count"
            if mod == "policy"
            else next(k for k in final["modules"][mod] if k.endswith("obs_norm.count"))
        )
        assert int(saved["modules"][mod][key]) == n * frames
        assert int(final["modules"][mod][key]) == (n + m) * frames, mod

    # a re-initialised run (the same seed, no resume) starts elsewhere: the checks above tell them apart
    assert len(fresh_start["params"]) == len(resumed["params"]) and fresh_start["state"] == {}
    differ = [not torch.equal(a, b) for a, b in zip(fresh_start["params"], resumed["params"], strict=True)]
    assert sum(differ) >= len(differ) // 2, f"{sum(differ)} of {len(differ)} tensors moved in {n} iterations"
    with pytest.raises(AssertionError):
        _assert_params_are_the_saved_ones(fresh_start["params"], tensors)
    assert fresh_start["param_groups"][0]["lr"] == cfg.ppo.lr != saved_lr


def test_a_resumed_student_starts_from_exactly_the_saved_parameters_and_optimizer(tmp_path, monkeypatch):
    from robodreamer.training.student import distill_student
    from robodreamer.training.teacher import train_teacher

    train_teacher(
        preset("teacher", "smoke", iterations=1, backbone="gru", d_model=16, wandb="disabled"), tmp_path / "teacher"
    )
    teacher = tmp_path / "teacher" / "teacher.pt"
    n, m = 2, 1
    snaps = FirstStepSnapshots(monkeypatch)
    cfg = preset(
        "student",
        "smoke",
        iterations=n,
        backbone="gru",
        d_model=16,
        wandb="disabled",
        save_every=1,
        lr=1e-3,
        lr_final=1e-4,
        beta_iterations=4,
    )
    frames = cfg.num_envs * cfg.steps_per_env
    run = tmp_path / "student"
    snaps.arm()
    distill_student(cfg, teacher, run)
    fresh_start = snaps.pop()
    saved = torch.load(run / "latest.pt", weights_only=True)
    snaps.arm()
    cfg.iterations = n + m
    distill_student(cfg, teacher, run, resume=True)
    resumed = snaps.pop()
    tensors = _saved_tensors(saved, ("policy",))
    _assert_params_are_the_saved_ones(resumed["params"], tensors)
    # the learning rate is the schedule's, set for each update: compare the rest of the groups as saved
    for group, saved_group in zip(resumed["param_groups"], saved["optimizer"]["param_groups"], strict=True):
        assert {k: v for k, v in group.items() if k != "lr"} == {k: v for k, v in saved_group.items() if k != "lr"}
    _assert_optimizer_state_is({**resumed, "param_groups": saved["optimizer"]["param_groups"]}, saved["optimizer"])
    rows = _rows(run)
    assert [r["step"] for r in rows] == list(range(1, n + m + 1))
    # lr falls linearly over iterations/(n + m) = 3: 1e-3, then 7e-4 at 1/3 and 4e-4 at 2/3 of the (resumed) budget;
    # beta goes on from iteration n: 1 - 3/4
    assert rows[n]["lr"] == pytest.approx(1e-3 + (1e-4 - 1e-3) * n / (n + m), rel=1e-9)
    assert resumed["param_groups"][0]["lr"] == pytest.approx(rows[n]["lr"], rel=1e-12)
    assert rows[n]["beta"] == pytest.approx(1.0 - (n + 1) / 4)
    final = torch.load(run / "latest.pt", weights_only=True)
    assert int(saved["modules"]["policy"]["obs_norm.count"]) == n * frames
    assert int(final["modules"]["policy"]["obs_norm.count"]) == (n + m) * frames
    assert fresh_start["state"] == {}
    with pytest.raises(AssertionError):
        _assert_params_are_the_saved_ones(fresh_start["params"], tensors)
