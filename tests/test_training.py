"""Training loops: checkpoints, resume, config errors, and end-to-end smoke runs (CI-sized)."""

from __future__ import annotations

import json

import pytest
import torch

from robodreamer.training.checkpoint import load_checkpoint, save_checkpoint
from robodreamer.training.config import apply_overrides, preset


def test_checkpoint_roundtrip_restores_modules_optimizer_and_rng(tmp_path):
    net = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    net(torch.randn(4, 3)).sum().backward()
    opt.step()
    cfg = preset("teacher", "smoke")
    path = save_checkpoint(tmp_path / "c.pt", modules={"net": net}, optimizer=opt, config=cfg, step=7, extra={"env_steps": 3})
    expected_draw = torch.rand(3)
    net2 = torch.nn.Linear(3, 2)
    opt2 = torch.optim.Adam(net2.parameters(), lr=1e-3)
    payload = load_checkpoint(path, modules={"net": net2}, optimizer=opt2)
    assert payload["step"] == 7 and payload["extra"]["env_steps"] == 3 and payload["config"]["history"] == 8
    for a, b in zip(net.parameters(), net2.parameters()):
        assert torch.equal(a, b)
    assert torch.equal(opt.state_dict()["state"][0]["exp_avg"], opt2.state_dict()["state"][0]["exp_avg"])
    assert torch.equal(torch.rand(3), expected_draw)  # RNG restored to the saved state
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")


def test_config_presets_and_overrides_validate():
    cfg = preset("teacher", "paper")
    assert cfg.num_envs == 4096 and cfg.steps_per_env == 24 and cfg.ppo.epochs == 5
    cfg = apply_overrides(preset("teacher", "cpu"), ["ppo.lr=3e-4", "backbone='gru'"])
    assert cfg.ppo.lr == 3e-4 and cfg.backbone == "gru"
    with pytest.raises(ValueError, match="unknown config field"):
        apply_overrides(preset("student", "cpu"), ["nope=1"])
    with pytest.raises(ValueError, match="mask_len"):
        preset("student", "cpu", mask_len=99)
    with pytest.raises(ValueError, match="backbone"):
        preset("teacher", "cpu", backbone="rnn")
    with pytest.raises(ValueError, match="preset"):
        preset("teacher", "huge")


@pytest.mark.slow
def test_teacher_resume_continues_and_student_and_main_job_run(tmp_path):
    from robodreamer.training.pipeline import run_main_job
    from robodreamer.training.teacher import train_teacher
    from robodreamer.evaluation.protocols import EvalConfig

    run = tmp_path / "teacher"
    cfg = preset("teacher", "smoke", iterations=1)
    s1 = train_teacher(cfg, run)
    assert s1["iterations"] == 1
    first = torch.load(run / "latest.pt", weights_only=False)
    cfg2 = preset("teacher", "smoke", iterations=2)
    s2 = train_teacher(cfg2, run, resume=True)
    assert s2["iterations"] == 2 and s2["env_steps"] == 2 * cfg.num_envs * cfg.steps_per_env
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    second = torch.load(run / "latest.pt", weights_only=False)
    changed = [not torch.equal(first["modules"]["policy"][k], second["modules"]["policy"][k]) for k in first["modules"]["policy"]]
    assert any(changed)  # the resumed run trained further from the saved weights

    main = tmp_path / "main"
    summary = run_main_job(main, preset("teacher", "smoke"), preset("student", "smoke"),
                           EvalConfig(num_envs=2, episode_s=0.4, mask_len=3))
    for name in ("untrained", "pd_replay", "teacher", "student_masked", "student_unmasked"):
        for protocol in ("clean", "mask"):
            r = summary[name][protocol]
            assert set(r) >= {"success_rate", "episode_length", "mpkpe_mm", "mpjpe", "vel", "yaw_vel"}
            assert 0 < r["episode_length"] <= 20
    assert set(summary["wall_clock_s"]) >= {"teacher", "student_masked", "student_unmasked", "evaluation"}
    assert (main / "report.md").is_file() and (main / "summary.json").is_file()
    saved = json.loads((main / "summary.json").read_text())
    assert saved["teacher"]["clean"]["mpkpe_mm"] == summary["teacher"]["clean"]["mpkpe_mm"]


def test_stage_configs_select_the_physics_backend():
    from robodreamer.training.config import StudentConfig, TeacherConfig
    from robodreamer.training.teacher import make_env_config

    with pytest.raises(ValueError, match="physics_backend"):
        TeacherConfig(physics_backend="bullet")
    env_cfg = make_env_config(StudentConfig(physics_backend="warp", warp_device="cuda:1"), 8, 0)
    assert (env_cfg.physics_backend, env_cfg.warp_device) == ("warp", "cuda:1")
    assert make_env_config(TeacherConfig(), 8, 0).physics_backend == "mujoco"
    delayed = make_env_config(StudentConfig(action_delay_substeps=(4, 6)), 8, 0).events.action_delay
    assert (delayed.min_substeps, delayed.max_substeps) == (4, 6)
    with pytest.raises(ValueError, match="min_substeps"):
        make_env_config(StudentConfig(action_delay_substeps=(6, 4)), 8, 0)
