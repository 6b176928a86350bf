"""Real retargeted human motion (the walk / jog development set): the files load as stored and
agree with FK on our model, and the whole main job runs on one of them."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np

from robodreamer.motion import load_motion
from robodreamer.motion.io import FK_CHECK_TOL
from robodreamer.motion.kinematics import forward_kinematics


def test_real_clips_load_as_stored_and_their_bodies_equal_fk(real_motion_dir):
    files = sorted(real_motion_dir.glob("*.npz"))
    assert len(files) >= 1
    for path in files:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a regenerated body set would warn
            clip = load_motion(path)
        with np.load(path) as raw:
            np.testing.assert_array_equal(clip.body_pos_w, raw["body_pos_w"].astype(np.float32))  # taken as stored
            np.testing.assert_array_equal(clip.joint_pos, raw["joint_pos"].astype(np.float32))
        kin = forward_kinematics(clip.qpos())  # every frame, not the loader's 8 spot checks
        err = np.linalg.norm(kin.body_pos_w - clip.body_pos_w, axis=-1)
        assert err.max() <= FK_CHECK_TOL, (path.name, float(err.max()))
        dot = np.abs(np.sum(kin.body_quat_w * clip.body_quat_w, axis=-1))
        assert dot.min() > 1 - 1e-4, (path.name, float(dot.min()))
        travel = np.linalg.norm(clip.body_pos_w[-1, 0, :2] - clip.body_pos_w[0, 0, :2])
        assert travel > 1.0, (path.name, travel)  # locomotion: the pelvis travels metres


def test_main_job_smoke_on_a_real_clip_writes_per_clip_rows(tmp_path, real_motion_dir):
    from robodreamer.evaluation.protocols import EvalConfig
    from robodreamer.training.config import preset
    from robodreamer.training.pipeline import VERDICTS, run_main_job

    clip = str(sorted(real_motion_dir.glob("jog_*.npz"))[0])
    tcfg = preset("teacher", "smoke", clip=clip, reference_action=True, anchor_xy_termination=0.5, max_env_steps=64)
    scfg = preset("student", "smoke", clip=clip, max_env_steps=64)
    ecfg = EvalConfig(clip=clip, num_envs=4, episode_s=1.0, mask_prob=scfg.mask_prob, mask_len=scfg.mask_len)
    run_main_job(tmp_path, tcfg, scfg, ecfg, parallel_students=False)
    summary = json.loads((tmp_path / "summary.json").read_text())
    ((label, rows),) = summary["per_clip"].items()
    assert label in clip and rows == summary["results"]
    assert set(rows) == {"untrained", "pd_replay", "teacher", "student_masked", "student_unmasked"}
    clean = rows["teacher"]["clean"]
    assert clean["num_episodes"] == 4 and "end_xy_error_m" in clean and "end_xy_episodes" in clean
    assert summary["verdict"]["label"] in VERDICTS
    assert summary["teacher_training"]["env_steps"] == 64 and summary["teacher_training"]["iterations"] == 2
    assert summary["teacher_training"]["update_precision"] == "float32"  # the smoke preset's
    report = (tmp_path / "report.md").read_text()
    assert "| clip | teacher success |" in report and f"| {label} |" in report
    assert "| stage | iterations | env steps | minutes | update precision |" in report
    assert "| teacher | 2 | 64 |" in report and " | float32 |" in report
    assert math.isfinite(clean["mpkpe_mm"])
