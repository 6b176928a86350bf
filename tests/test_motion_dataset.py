"""Whole motion datasets: folder / glob conversion in parallel with a broken file, the
index file, up-to-date skipping, MotionLibrary from folder = index = glob = comma list."""

from __future__ import annotations

import argparse
import json
import os

import numpy as np
import pytest
import torch

from robodreamer.motion import MotionFormatError, MotionLibrary, builtin_clip, load_motion, save_csv
from robodreamer.motion.cli import add_commands
from robodreamer.motion.dataset import INDEX_NAME, convert_dataset, read_index
from robodreamer.motion.io import save_gmr_pickle
from robodreamer.motion.library import expand_clip_spec


@pytest.fixture()
def raw_folder(tmp_path):
    """Three good files in three formats (one in a sub-folder) and two bad ones."""
    src = tmp_path / "raw"
    (src / "sub").mkdir(parents=True)
    save_csv(builtin_clip("arm_wave"), src / "wave.csv")
    save_gmr_pickle(builtin_clip("stand"), src / "stand_gmr.pkl")
    np.savez(src / "sub" / "squat.npz", qpos=builtin_clip("squat").qpos(), fps=np.array(50.0))
    np.savetxt(src / "broken.csv", np.zeros((20, 35)), delimiter=",")  # 35 columns
    (src / "notes.txt").write_text("not a motion")  # ignored: not a motion extension
    return src


def test_folder_conversion_with_a_broken_file_converts_the_rest(tmp_path, raw_folder):
    out = tmp_path / "converted"
    rep = convert_dataset(raw_folder, out, workers=2, progress=False)
    by_name = {r.name: r for r in rep.results}
    assert sorted(by_name) == ["broken", "stand_gmr", "sub/squat", "wave"]
    assert [r.name for r in rep.failed] == ["broken"]
    assert "36 columns" in by_name["broken"].error and "broken.csv" in by_name["broken"].error
    for name in ("stand_gmr", "sub/squat", "wave"):
        r = by_name[name]
        assert r.status == "converted" and (out / r.file).is_file()
    # frames: 50 Hz; the CSV and the pickle went through 30 fps (two frames shorter)
    assert by_name["sub/squat"].frames == 501 and by_name["wave"].frames == 499 and by_name["stand_gmr"].frames == 299
    index = read_index(out / INDEX_NAME)
    assert [e["name"] for e in index["clips"]] == ["stand_gmr", "sub/squat", "wave"]
    entry = next(e for e in index["clips"] if e["name"] == "sub/squat")
    assert entry["file"] == "sub/squat.npz" and entry["duration_s"] == pytest.approx(10.0)
    assert entry["filter"]["keep"] is True and entry["filter"]["reason"] == "ok"
    assert index["failed"][0]["source"].endswith("broken.csv")
    text = rep.summary()
    assert "4 motion files: 3 converted, 0 up to date, 1 failed" in text
    assert "| failed file | error |" in text and "broken.csv" in text
    # the converted clip equals a direct load of the source
    np.testing.assert_array_equal(
        load_motion(out / "wave.npz").joint_pos, load_motion(raw_folder / "wave.csv").joint_pos
    )


def test_up_to_date_outputs_are_skipped(tmp_path, raw_folder):
    out = tmp_path / "converted"
    convert_dataset(raw_folder, out, workers=1, progress=False)
    mtimes = {p: p.stat().st_mtime_ns for p in out.rglob("*.npz")}
    rep = convert_dataset(raw_folder, out, workers=1, progress=False)
    assert {r.name: r.status for r in rep.results} == {
        "broken": "failed",
        "stand_gmr": "skipped",
        "sub/squat": "skipped",
        "wave": "skipped",
    }
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.npz")} == mtimes
    assert [e["name"] for e in read_index(out / INDEX_NAME)["clips"]] == ["stand_gmr", "sub/squat", "wave"]
    # a newer source, or other options, convert again
    later = mtimes[out / "wave.npz"] / 1e9 + 10
    os.utime(raw_folder / "wave.csv", (later, later))
    rep = convert_dataset(raw_folder, out, workers=1, progress=False)
    assert {r.name: r.status for r in rep.results}["wave"] == "converted"
    assert {r.name: r.status for r in rep.results}["stand_gmr"] == "skipped"
    rep = convert_dataset(raw_folder, out, workers=1, progress=False, input_fps=25.0)
    assert rep.count("converted") == 3


def test_glob_conversion_and_comma_list(tmp_path, raw_folder):
    rep = convert_dataset(str(raw_folder / "**" / "*.npz"), tmp_path / "g", workers=1, progress=False)
    assert [(r.name, r.status) for r in rep.results] == [("sub/squat", "converted")]
    rep = convert_dataset(
        f"{raw_folder / 'wave.csv'},{raw_folder / 'stand_gmr.pkl'}", tmp_path / "c", workers=1, progress=False
    )
    assert [r.name for r in rep.results] == ["wave", "stand_gmr"] and not rep.failed
    with pytest.raises(MotionFormatError, match="matches no motion files"):
        convert_dataset(str(tmp_path / "nothing*.csv"), tmp_path / "x", progress=False)


def _assert_same_library(a: MotionLibrary, b: MotionLibrary) -> None:
    assert a.names == b.names
    assert torch.equal(a.lengths, b.lengths) and torch.equal(a.weights, b.weights)
    for k in a._data:
        assert torch.equal(a._data[k], b._data[k]), k


def test_library_from_index_equals_library_from_folder(tmp_path, raw_folder):
    out = tmp_path / "converted"
    convert_dataset(raw_folder, out, workers=1, progress=False)
    (out / "stray.txt").write_text("x")
    folder_lib = MotionLibrary(out)
    index_lib = MotionLibrary(out / INDEX_NAME)
    assert folder_lib.names == ("stand_gmr", "sub/squat", "wave")
    _assert_same_library(folder_lib, index_lib)
    _assert_same_library(folder_lib, MotionLibrary(str(out / "**" / "*.npz")))
    comma = ",".join(str(out / f) for f in ("stand_gmr.npz", "sub/squat.npz", "wave.npz"))
    assert MotionLibrary(comma).names == ("stand_gmr", "squat", "wave")  # single files: their stems
    assert expand_clip_spec(str(out / INDEX_NAME)) == [
        str(out / f) for f in ("stand_gmr.npz", "sub/squat.npz", "wave.npz")
    ]
    # per-clip weights from the index; an explicit weights argument wins
    data = json.loads((out / INDEX_NAME).read_text())
    data["clips"][1]["weight"] = 3.0
    (out / INDEX_NAME).write_text(json.dumps(data))
    lib = MotionLibrary(out / INDEX_NAME)
    np.testing.assert_allclose(lib.weights.numpy(), [0.2, 0.6, 0.2], atol=1e-7)
    np.testing.assert_allclose(MotionLibrary(out / INDEX_NAME, weights=[1, 1, 2]).weights.numpy(), [0.25, 0.25, 0.5])
    # a mixed list: index + built-in name
    mixed = MotionLibrary([out / INDEX_NAME, "walk"])
    assert mixed.names[-1] == "walk" and mixed.num_clips == 4
    np.testing.assert_allclose(mixed.weights.numpy(), np.array([1, 3, 1, 1]) / 6, atol=1e-7)
    data["clips"][0]["weight"] = -1
    (out / INDEX_NAME).write_text(json.dumps(data))
    with pytest.raises(MotionFormatError, match="weights must be numbers >= 0"):
        MotionLibrary(out / INDEX_NAME)
    with pytest.raises(MotionFormatError, match="not a motion file, folder, glob, index"):
        MotionLibrary("no_such_clip")


def test_library_memory_is_held_once(tmp_path):
    lib = MotionLibrary(["walk", "squat"])
    assert lib.nbytes == lib.total_frames * 448 * 4
    for c in lib.clips:
        assert np.shares_memory(c.body_pos_w, lib._data["body_pos_w"].numpy())
        np.testing.assert_array_equal(c.joint_pos, builtin_clip(c.name).joint_pos)
        assert not c.joint_pos.flags.writeable
    assert builtin_clip("walk").joint_pos is not lib.clips[0].joint_pos  # the cached built-in is untouched


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="robodreamer")
    add_commands(parser.add_subparsers(dest="command", required=True))
    return parser


def test_cli_dataset_convert_and_inspect(tmp_path, capsys, raw_folder):
    out = tmp_path / "converted"
    args = _parser().parse_args(["convert-motion", str(raw_folder), str(out), "--workers", "2", "--no-progress"])
    assert args.func(args) == 1  # one file failed, the rest converted
    text = capsys.readouterr().out
    assert "3 converted" in text and "broken.csv" in text
    args = _parser().parse_args(["inspect-motion", str(out)])
    assert args.func(args) == 0
    table = capsys.readouterr().out
    assert "| clip | frames |" in table and "| sub/squat | 501 | 10.00 | keep | ok |" in table
    assert "| broken | – | – | failed |" in table
    args = _parser().parse_args(["inspect-motion", str(raw_folder / "sub")])  # no index: loaded + filtered
    assert args.func(args) == 0
    assert "| squat | 501 | 10.00 | keep | ok |" in capsys.readouterr().out
    args = _parser().parse_args(["convert-motion", str(raw_folder), str(tmp_path / "x.npz")])
    assert args.func(args) == 2
    assert "OUT must be a folder" in capsys.readouterr().err


def test_vectorised_support_distance_equals_the_per_frame_hull():
    from robodreamer.motion.filter import _distance_to_hull, support_distances

    rng = np.random.default_rng(0)
    T, P = 2000, 12
    pts = rng.normal(size=(T, P, 2))
    valid = rng.random((T, P)) < 0.4  # 0 to 12 valid points per frame, often 1 or 2
    p = rng.normal(size=(T, 2)) * 1.5
    new = support_distances(p, pts, valid)
    ref = np.array([_distance_to_hull(p[k], pts[k, valid[k]]) for k in range(T)])
    assert np.array_equal(np.isinf(new), np.isinf(ref)) and np.isinf(ref).any()
    fin = np.isfinite(ref)
    np.testing.assert_allclose(new[fin], ref[fin], atol=1e-12)
    assert 0.05 < np.mean(ref == 0) < 0.5 and np.all(new[ref == 0] == 0)


def test_index_with_a_stale_frame_count_raises(tmp_path):
    from robodreamer.motion import save_motion

    save_motion(builtin_clip("stand"), tmp_path / "d" / "stand.npz")
    rep = convert_dataset(tmp_path / "d", tmp_path / "out", workers=1, progress=False)
    assert not rep.failed
    data = json.loads((tmp_path / "out" / INDEX_NAME).read_text())
    data["clips"][0]["frames"] = 250
    (tmp_path / "out" / INDEX_NAME).write_text(json.dumps(data))
    with pytest.raises(MotionFormatError, match="the index says 250 frames, the file holds 301"):
        MotionLibrary(tmp_path / "out" / INDEX_NAME)
