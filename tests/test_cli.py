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
    assert "pd_replay" in text and "E_mpkpe" in text
    res = json.loads(out.read_text())["results"]
    assert set(res) == {"pd_replay", "zero"}
    for r in res.values():
        assert 0 < r["episode_length"] <= 20 and np.isfinite(r["mpkpe_mm"])


def test_convert_and_inspect_motion(tmp_path, capsys):
    csv = tmp_path / "clip.csv"
    save_csv(builtin_clip("squat"), csv, fps=30)
    npz = tmp_path / "clip.npz"
    assert main(["convert-motion", str(csv), str(npz)]) == 0
    clip = load_motion(npz)
    assert clip.fps == 50.0 and clip.joint_pos.shape[1] == 29
    assert main(["inspect-motion", str(npz)]) == 0
    assert "fps" in capsys.readouterr().out


def test_bad_motion_file_gives_exit_code_2_and_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    np.savez(bad, joint_pos=np.zeros((10, 12)))
    assert main(["inspect-motion", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err and "Traceback" not in err


def test_console_script_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "robodreamer.cli", "--help"], capture_output=True, text=True, check=True).stdout
    for cmd in ("rollout", "convert-motion", "inspect-motion", "benchmark"):
        assert cmd in out
