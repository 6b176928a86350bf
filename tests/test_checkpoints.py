"""Checkpoints you can trust: safe (weights_only) loading everywhere, and a killed run resumes cleanly."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import random
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from robodreamer.cli import main
from robodreamer.training.checkpoint import UnsafeCheckpointError, convert_checkpoint, load_checkpoint, save_checkpoint
from robodreamer.training.config import preset
from robodreamer.training.logger import RunLogger
from robodreamer.training.policies import load_policy

REPO = Path(__file__).resolve().parents[1]


class _CreatesAFile:
    """Pickles to ``exec(<create self.target>)``: what a malicious checkpoint carries."""

    def __init__(self, target: Path):
        self.target = str(target)

    def __reduce__(self):
        return exec, (f"open({self.target!r}, 'w').close()",)


def _malicious(path: Path, target: Path, kind: str = "teacher") -> Path:
    cfg = dataclasses.asdict(preset(kind, "smoke"))
    torch.save(
        {"modules": {"policy": {}}, "config": cfg, "step": 1, "extra": {"kind": kind, "x": _CreatesAFile(target)}}, path
    )
    return path


def _read_steps(run: Path) -> tuple[list[int], list[int]]:
    jsonl = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    with open(run / "metrics.csv") as f:
        csv_steps = [int(float(r["step"])) for r in csv.DictReader(f)]
    return jsonl, csv_steps


def test_the_malicious_file_would_run_code_with_weights_only_false(tmp_path):
    # the check the refusal tests rely on: this file does create its target when unpickled
    target = tmp_path / "pwned"
    torch.load(_malicious(tmp_path / "evil.pt", target), weights_only=False)
    assert target.exists()


def test_a_malicious_checkpoint_is_refused_by_every_loader(tmp_path):
    from robodreamer.deploy.runner import load_backend
    from robodreamer.training.policies import load_student, load_teacher

    target = tmp_path / "pwned"
    evil = _malicious(tmp_path / "evil.pt", target)
    for load in (load_policy, load_teacher, load_student, load_checkpoint, load_backend):
        with pytest.raises(
            UnsafeCheckpointError, match=r"refused to load .*evil\.pt: it needs the global builtins\.exec"
        ):
            load(evil)
    assert not target.exists()


@pytest.mark.slow
def test_every_cli_command_refuses_a_malicious_checkpoint_in_one_line(tmp_path, capsys):
    target = tmp_path / "pwned"
    evil = _malicious(tmp_path / "evil.pt", target)
    student_evil = _malicious(tmp_path / "student_evil.pt", target, kind="student")
    (tmp_path / "t").mkdir()
    _malicious(tmp_path / "t" / "latest.pt", target)
    (tmp_path / "s").mkdir()
    _malicious(tmp_path / "s" / "latest.pt", target, kind="student")
    (tmp_path / "m" / "teacher").mkdir(parents=True)
    _malicious(tmp_path / "m" / "teacher" / "latest.pt", target)
    smoke = ["--preset", "smoke", "--set", "wandb='disabled'"]
    commands = [
        ["evaluate", str(evil), "--episodes", "1", "--seconds", "0.2", "--no-plots", "--out", str(tmp_path / "ev")],
        [
            "evaluate",
            str(student_evil),
            "--episodes",
            "1",
            "--seconds",
            "0.2",
            "--no-plots",
            "--out",
            str(tmp_path / "ev"),
        ],
        ["export", str(evil), "--out", str(tmp_path / "x.onnx")],
        ["play", str(evil), "--seconds", "0.2", "--no-realtime"],
        ["distill", "--teacher", str(evil), "--run-dir", str(tmp_path / "d"), *smoke],
        ["train-teacher", "--run-dir", str(tmp_path / "t"), "--resume", *smoke],
        ["distill", "--teacher", str(evil), "--run-dir", str(tmp_path / "s"), "--resume", *smoke],
        [
            "main",
            "--run-dir",
            str(tmp_path / "m"),
            "--preset",
            "smoke",
            "--resume",
            "--set-teacher",
            "wandb='disabled'",
        ],
        [
            "experiment",
            "masking",
            "--scale",
            "smoke",
            "--clips",
            "stand",
            "--teacher",
            f"stand={evil}",
            "--train-only",
            "--out",
            str(tmp_path / "e"),
        ],
    ]
    for argv in commands:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err, (argv, err)
        assert "builtins.exec" in err and ("evil.pt" in err or "latest.pt" in err), (argv, err)
        assert not target.exists(), argv


def test_old_checkpoints_convert_only_with_trust(tmp_path, capsys):
    net = torch.nn.Linear(3, 2)
    old = tmp_path / "old.pt"
    cfg = dataclasses.asdict(preset("student", "smoke"))
    # the format written before the safe one: numpy's RNG state as its tuple with an ndarray
    torch.save(
        {
            "modules": {"policy": net.state_dict()},
            "optimizer": None,
            "config": cfg,
            "step": 3,
            "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()},
            "extra": {"env_steps": np.int64(96), "kind": "student"},
        },
        old,
    )
    with pytest.raises(UnsafeCheckpointError, match="numpy"):
        load_checkpoint(old)
    with pytest.raises(ValueError, match="to a new path"):
        convert_checkpoint(old, old)
    assert main(["convert-checkpoint", str(old), str(tmp_path / "new.pt")]) == 2
    assert "--trust" in capsys.readouterr().err and not (tmp_path / "new.pt").exists()
    assert main(["convert-checkpoint", str(old), str(tmp_path / "new.pt"), "--trust"]) == 0
    assert "weights_only=False" in capsys.readouterr().err
    expected = np.random.get_state()
    np.random.rand(5)
    payload = torch.load(tmp_path / "new.pt", weights_only=True)
    assert payload["step"] == 3 and payload["extra"]["env_steps"] == 96 and payload["config"] == cfg
    assert torch.equal(payload["modules"]["policy"]["weight"], net.weight.detach())
    load_checkpoint(tmp_path / "new.pt")
    assert np.array_equal(np.random.get_state()[1], expected[1]) and np.random.get_state()[2] == expected[2]


def test_checkpoint_rng_streams_are_tensors_and_continue(tmp_path):
    net = torch.nn.Linear(3, 2)
    path = save_checkpoint(
        tmp_path / "c.pt", modules={"net": net}, optimizer=None, config=preset("teacher", "smoke"), step=2
    )
    expected = (torch.rand(3), np.random.rand(3), random.random(), np.random.randn())
    payload = torch.load(path, weights_only=True)
    assert isinstance(payload["rng"]["numpy"]["keys"], torch.Tensor) and isinstance(
        payload["rng"]["python"]["state"], torch.Tensor
    )
    torch.rand(7), np.random.rand(7), random.random()
    load_checkpoint(path)
    got = (torch.rand(3), np.random.rand(3), random.random(), np.random.randn())
    assert torch.equal(got[0], expected[0]) and np.array_equal(got[1], expected[1])
    assert got[2] == expected[2] and got[3] == expected[3]


def test_truncated_or_foreign_files_give_one_line_errors(tmp_path):
    good = save_checkpoint(
        tmp_path / "c.pt",
        modules={"net": torch.nn.Linear(3, 2)},
        optimizer=None,
        config=preset("teacher", "smoke"),
        step=1,
    )
    torn = tmp_path / "torn.pt"
    torn.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_checkpoint(torn)
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(ValueError, match="not a RoboDreamer checkpoint"):
        load_policy(tmp_path / "list.pt")
    # a safe file whose weights do not fit its config
    cfg = dataclasses.asdict(preset("teacher", "smoke", d_model=16))
    torch.save(
        {"modules": {"policy": {"action_head.bias": torch.zeros(3)}}, "config": cfg, "extra": {"kind": "teacher"}},
        tmp_path / "misfit.pt",
    )
    with pytest.raises(ValueError, match=r"module 'policy' does not fit its config"):
        load_policy(tmp_path / "misfit.pt")
    with pytest.raises(ValueError, match="has no module 'net'"):
        load_checkpoint(tmp_path / "misfit.pt", modules={"net": torch.nn.Linear(3, 2)})
    cfg["not_a_field"] = 1
    torch.save({"modules": {"policy": {}}, "config": cfg, "extra": {"kind": "teacher"}}, tmp_path / "newer.pt")
    with pytest.raises(ValueError, match=r"fields this version does not know: \['not_a_field'\]"):
        load_policy(tmp_path / "newer.pt")


def test_a_torn_metrics_line_and_redone_iterations_are_dropped(tmp_path):
    rows = [json.dumps({"step": s, "reward": 0.1 * s}) for s in range(1, 6)]
    (tmp_path / "metrics.jsonl").write_text("\n".join(rows) + '\n{"step": 6, "rew')  # killed while writing row 6
    log = RunLogger(tmp_path, "teacher", "disabled", start_step=3)  # the checkpoint holds iteration 3
    assert log.dropped == 3 and [r["step"] for r in log.rows] == [1, 2, 3]
    assert [json.loads(x)["step"] for x in (tmp_path / "metrics.jsonl").read_text().splitlines()] == [1, 2, 3]
    log.log(4, {"reward": 7.0})
    log.close()
    assert _read_steps(tmp_path) == ([1, 2, 3, 4], [1, 2, 3, 4])
    assert log.rows[1]["reward"] == pytest.approx(0.2) and log.rows[3]["reward"] == 7.0
    # a last row that lost only its newline is kept and does not swallow the next row
    (tmp_path / "metrics.jsonl").write_text(json.dumps({"step": 1, "reward": 1.0}))
    log = RunLogger(tmp_path, "teacher", "disabled", start_step=1)
    log.log(2, {"reward": 2.0})
    log.close()
    assert _read_steps(tmp_path) == ([1, 2], [1, 2])
    # a fresh run (start_step 0) starts an empty log
    RunLogger(tmp_path, "teacher", "disabled").close()
    assert (tmp_path / "metrics.jsonl").read_text() == ""


def test_every_checkpoint_kind_we_write_loads_with_weights_only(tmp_path):
    from robodreamer.training.student import distill_student
    from robodreamer.training.teacher import train_teacher

    tcfg = preset("teacher", "smoke", iterations=1, d_model=16, wandb="disabled")
    train_teacher(tcfg, tmp_path / "t")
    scfg = preset("student", "smoke", iterations=1, d_model=16, wandb="disabled")
    distill_student(scfg, tmp_path / "t" / "teacher.pt", tmp_path / "s")
    frames = tcfg.num_envs * tcfg.steps_per_env
    for path, kind, cfg in (
        ("t/teacher.pt", "teacher", tcfg),
        ("t/latest.pt", "teacher", tcfg),
        ("s/student.pt", "student", scfg),
        ("s/latest.pt", "student", scfg),
    ):
        payload = torch.load(tmp_path / path, weights_only=True)
        assert payload["step"] == 1 and payload["extra"]["env_steps"] == frames, path
        assert payload["config"] == dataclasses.asdict(cfg), path
        policy, loaded_cfg, loaded_kind = load_policy(tmp_path / path)
        assert loaded_kind == kind and loaded_cfg == cfg, path
        for name, value in policy.state_dict().items():
            assert torch.equal(value, payload["modules"]["policy"][name]), (path, name)
    assert torch.load(tmp_path / "t/latest.pt", weights_only=True)["optimizer"]["state"]  # Adam moments kept


_TORN_SAVE = """
import io, os, signal, sys, torch
KILL_STEP = int(sys.argv.pop(1))
real_save = torch.save
def torn_save(obj, f, *args, **kwargs):
    # the SIGKILL lands half-way through writing latest.pt (its temp file) at iteration KILL_STEP
    if isinstance(obj, dict) and obj.get("step") == KILL_STEP and str(getattr(f, "name", "")).endswith("latest.pt.tmp"):
        buf = io.BytesIO()
        real_save(obj, buf, *args, **kwargs)
        f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
        f.flush()
        os.kill(os.getpid(), signal.SIGKILL)
    return real_save(obj, f, *args, **kwargs)
torch.save = torn_save
from robodreamer.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


def _latest(run: Path) -> dict:
    return torch.load(run / "latest.pt", weights_only=True)


@pytest.mark.slow
def test_a_killed_teacher_run_resumes_cleanly(tmp_path):
    from robodreamer.training.teacher import train_teacher

    run = tmp_path / "run"
    its, every = 6, 2
    args = [
        "train-teacher",
        "--run-dir",
        str(run),
        "--preset",
        "smoke",
        "--set",
        f"iterations={its}",
        f"save_every={every}",
        "d_model=16",
        "wandb='disabled'",
    ]
    frames = 4 * 8  # smoke: num_envs x steps_per_env
    # 1. killed during the checkpoint write of iteration 4: latest.pt stays the complete one of iteration 2
    proc = subprocess.run(
        [sys.executable, "-c", _TORN_SAVE, "4", *args], env=_env(), capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    assert (run / "latest.pt.tmp").is_file() and _latest(run)["step"] == 2
    saved = _latest(run)
    assert saved["extra"]["env_steps"] == 2 * frames and saved["extra"]["elapsed_s"] > 0
    before = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in before] == [1, 2, 3, 4]
    with open(run / "metrics.jsonl", "a") as f:  # and a torn row, as from a kill during a log write
        f.write('{"step": 5, "reward": 0.0')
    # 2. resumed, then killed at a random point (after a random iteration's progress line), drawn
    # from a seeded generator ($ROBODREAMER_KILL_SEED, default 0) and printed, so a failure reproduces
    kill_seed = int(os.environ.get("ROBODREAMER_KILL_SEED", "0"))
    kill_after = random.Random(kill_seed).randint(3, its - 1)
    print(f"SIGKILL after iteration {kill_after} (ROBODREAMER_KILL_SEED={kill_seed})")
    proc = subprocess.Popen(
        [sys.executable, "-c", "from robodreamer.cli import main; main()", *args, "--resume"],
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    out = []
    for line in proc.stdout:
        out.append(line)
        if line.startswith(f"[teacher] it {kill_after}/"):
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait(timeout=300)
    log = "".join(out)
    assert f"resumed from {run / 'latest.pt'} at iteration 2" in log, log[-2000:]
    assert proc.returncode == -signal.SIGKILL, (kill_after, log[-2000:])
    step = _latest(run)["step"]
    assert step in (2, 4) and kill_after - step < every + 1, (kill_after, step)  # lose at most save_every iterations
    # 3. resumed to the end
    proc = subprocess.run(
        [sys.executable, "-c", "from robodreamer.cli import main; main()", *args, "--resume"],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, (kill_after, proc.stdout[-2000:] + proc.stderr[-2000:])
    assert f"at iteration {step}" in proc.stdout
    final = _latest(run)
    assert final["step"] == its and final["extra"]["env_steps"] == its * frames
    assert final["extra"]["elapsed_s"] > saved["extra"]["elapsed_s"]  # the wall-clock budget carried on
    jsonl, csv_steps = _read_steps(run)
    assert jsonl == csv_steps == list(range(1, its + 1)), kill_after  # each iteration exactly once
    after = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert after[:2] == before[:2]  # the rows of the kept iterations are the original ones
    assert [r["env_steps"] for r in after] == [frames * s for s in range(1, its + 1)]
    teacher = torch.load(run / "teacher.pt", weights_only=True)
    for name, value in teacher["modules"]["policy"].items():
        assert torch.equal(value, final["modules"]["policy"][name]), name

    # what a resume keeps: resuming the finished run (no iteration left) writes back the same
    # parameters, normalisers, optimiser state, lr schedule and counters it loaded
    cfg = preset("teacher", "smoke", iterations=its, save_every=every, d_model=16, wandb="disabled")
    train_teacher(cfg, run, resume=True)
    again = _latest(run)
    assert again["step"] == its and again["extra"]["env_steps"] == its * frames
    assert again["extra"]["lr_schedule"] == final["extra"]["lr_schedule"]
    for mod in ("policy", "critic"):
        for name, value in final["modules"][mod].items():
            assert torch.equal(value, again["modules"][mod][name]), (mod, name)
    for i, state in final["optimizer"]["state"].items():
        for k, v in state.items():
            assert torch.equal(v, again["optimizer"]["state"][i][k]), (i, k)
    assert [g["lr"] for g in again["optimizer"]["param_groups"]] == [
        g["lr"] for g in final["optimizer"]["param_groups"]
    ]
    assert _read_steps(run)[0] == list(range(1, its + 1))


class _Killed(Exception):
    pass


@pytest.mark.slow
def test_a_killed_student_run_resumes_cleanly(tmp_path, monkeypatch):
    import robodreamer.training.student as student_mod
    from robodreamer.training.teacher import train_teacher

    train_teacher(preset("teacher", "smoke", iterations=1, d_model=16, wandb="disabled"), tmp_path / "t")
    teacher = tmp_path / "t" / "teacher.pt"
    run = tmp_path / "s"
    cfg = preset("student", "smoke", iterations=4, save_every=2, d_model=16, wandb="disabled", beta_iterations=4)
    real_save = student_mod.save_checkpoint

    def dies_at_4(path, **kw):  # the process dies as it starts to save iteration 4 (rows 1-4 logged)
        if kw["step"] == 4:
            raise _Killed
        return real_save(path, **kw)

    monkeypatch.setattr(student_mod, "save_checkpoint", dies_at_4)
    with pytest.raises(_Killed):
        student_mod.distill_student(cfg, teacher, run)
    monkeypatch.setattr(student_mod, "save_checkpoint", real_save)
    assert _latest(run)["step"] == 2 and not (run / "student.pt").exists()
    assert [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()] == [1, 2, 3, 4]
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"step": 5, "be')
    student_mod.distill_student(cfg, teacher, run, resume=True)
    final = _latest(run)
    frames = cfg.num_envs * cfg.steps_per_env
    assert (
        final["step"] == 4 and final["extra"]["env_steps"] == 4 * frames and final["extra"]["teacher"] == str(teacher)
    )
    assert _read_steps(run) == ([1, 2, 3, 4], [1, 2, 3, 4])
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["beta"] for r in rows] == pytest.approx([0.75, 0.5, 0.25, 0.0])  # the DAgger schedule went on from 2
