"""The robodreamer command: subcommands run and bad input gives one clear error."""

import json
import subprocess
import sys

import numpy as np

from robodreamer.cli import main
from robodreamer.motion import builtin_clip, load_motion, save_csv


def test_rollout_prints_metrics_and_writes_json(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["rollout", "--clip", "stand", "--num-envs", "2", "--seconds", "0.4", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "pd_replay" in text and "E_mpkpe" in text and "(<= 0.4 s)" in text
    res = json.loads(out.read_text())["results"]
    assert set(res) == {"pd_replay", "zero"}
    for r in res.values():
        # 0.4 s at 50 Hz = 20 steps; standing still does not fall in that time
        assert r["episode_length"] == 20.0 and r["success_rate"] == 1.0 and r["num_episodes"] == 2
        assert 1.0 < r["mpkpe_mm"] < 100.0  # millimetres: a settling stand is off by centimetres, not metres
        assert f"E_mpkpe {r['mpkpe_mm']:7.1f} mm" in text
    # the stand reference is the default pose, so replaying it commands zero actions: the same rollout
    assert res["pd_replay"]["mpkpe_mm"] == res["zero"]["mpkpe_mm"]


def test_convert_and_inspect_motion(tmp_path, capsys):
    csv = tmp_path / "clip.csv"
    save_csv(builtin_clip("squat"), csv, fps=30)
    npz = tmp_path / "clip.npz"
    assert main(["convert-motion", str(csv), str(npz)]) == 0
    clip = load_motion(npz)
    src = builtin_clip("squat")
    assert clip.fps == 50.0 and clip.joint_pos.shape[1] == 29
    # 501 frames (10 s) at 50 Hz -> 300 at 30 fps (9.967 s) -> 499 on the 50 Hz grid, within the
    # 30 fps interpolation error of the squat
    assert src.num_frames == 501 and clip.num_frames == 499
    np.testing.assert_allclose(clip.joint_pos, src.joint_pos[:499], atol=5e-3)
    capsys.readouterr()
    assert main(["inspect-motion", str(npz)]) == 0
    out = capsys.readouterr().out
    assert "fps: 50   frames: 499   duration: 9.96 s" in out
    assert "left_knee_joint             +0.669 .. +1.369" in out


def test_bad_motion_file_gives_exit_code_2_and_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    np.savez(bad, joint_pos=np.zeros((10, 12)))
    assert main(["inspect-motion", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err and "bad.npz" in err


def test_console_script_help_lists_subcommands():
    out = subprocess.run(
        [sys.executable, "-m", "robodreamer.cli", "--help"], capture_output=True, text=True, check=True
    ).stdout
    for cmd in ("rollout", "convert-motion", "inspect-motion", "benchmark"):
        assert cmd in out


def test_cli_preset_choices_are_the_training_presets():
    from robodreamer.cli import PRESET_NAMES
    from robodreamer.training.config import PRESETS

    assert set(PRESET_NAMES) == set(PRESETS["teacher"]) == set(PRESETS["student"])


def test_main_picks_the_real_motion_preset_for_motion_files():
    from robodreamer.cli import resolve_preset

    assert resolve_preset(None, None) == "cpu"  # the default clip
    assert resolve_preset(None, "arm_wave") == "cpu" and resolve_preset(None, "stand, walk") == "cpu"
    assert resolve_preset(None, "data/walk.npz") == "cpu-real" and resolve_preset(None, "data/real_g1/") == "cpu-real"
    assert resolve_preset(None, "stand,data/walk.npz") == "cpu-real"
    assert resolve_preset("cpu", "data/walk.npz") == "cpu" and resolve_preset("smoke", "arm_wave") == "smoke"
