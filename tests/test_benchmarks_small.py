"""The benchmark scripts no other test runs, at tiny sizes: what they return and print holds
together (expected keys, positive rates, the ratios they derive equal to the numbers they
derive them from, finite), not just "it ran".

- ``robodreamer.benchmarks.collision_bench``: ``measure`` for both collision sets and ``main``;
- ``robodreamer.benchmarks.motion_bench``: ``run_convert`` and (slow: two fresh processes)
  ``run_library``;
- ``robodreamer.benchmarks.collector_bench.run``: the in-process modes (``single``,
  ``single-1t``); the multi-process collectors are exercised by test_distributed_collection.py.
"""

from __future__ import annotations

import json
import math
import re
import statistics

import pytest


def positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


# --------------------------------------------------------------------------------------
# collision_bench
# --------------------------------------------------------------------------------------
COLLISION_KEYS = {
    "collision",
    "ngeom_colliding",
    "ncon_standing",
    "nefc_standing",
    "steps_per_s_random",
    "ncon_random_mean",
    "nefc_random_mean",
    "steps_per_s_standing",
    "self_contacts_arm_in_torso",
    "upright_s_default_targets",
}


def test_collision_bench_measures_both_collision_sets():
    from robodreamer.benchmarks.collision_bench import measure

    # steps=100 is the smallest that runs: the contact count loop reads 100 control steps of targets
    rows = {c: measure(c, n=2, steps=100) for c in ("primitive", "mesh")}
    for collision, r in rows.items():
        assert set(r) == COLLISION_KEYS and r["collision"] == collision
        assert positive(r["steps_per_s_random"]) and positive(r["steps_per_s_standing"]), r
        assert isinstance(r["ngeom_colliding"], int) and r["ngeom_colliding"] > 0
        assert 0 < r["ncon_standing"] <= r["nefc_standing"]  # settled on the floor: foot contacts, each with rows
        # thrashing on the floor under random targets: contacts, each with at least one constraint row
        assert r["ncon_random_mean"] > 0 and r["nefc_random_mean"] >= r["ncon_random_mean"]
        # the arm driven into the torso is detected as a robot-robot contact with the torso
        pairs = r["self_contacts_arm_in_torso"]
        assert pairs and all(len(p) == 2 and all(isinstance(b, str) and b for b in p) for p in pairs)
        assert any("torso_link" in p and any(b.startswith("left_") for b in p) for p in pairs), pairs
        assert all("world" not in p for p in pairs)  # robot-robot only, no floor
        # PD held at the default pose without a policy: it stands a while, then falls (before the 10 s cap)
        assert 0.1 < r["upright_s_default_targets"] < 10.0
    # the primitive set is the cheaper, coarser one
    assert rows["primitive"]["ngeom_colliding"] < rows["mesh"]["ngeom_colliding"]


def test_collision_bench_runs_with_fewer_steps():
    from robodreamer.benchmarks.collision_bench import measure

    assert measure("primitive", n=2, steps=20)["collision"] == "primitive"


def test_collision_bench_standing_pose_touches_the_floor():
    from robodreamer.benchmarks.collision_bench import measure

    assert measure("primitive", n=2, steps=20)["ncon_standing"] > 0


def test_collision_bench_main_prints_both_rows_and_their_ratios(monkeypatch, capsys):
    import functools

    import robodreamer.benchmarks.collision_bench as bench

    monkeypatch.setattr(bench, "measure", functools.partial(bench.measure, n=2, steps=100))
    bench.main()
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("primitive ") and lines[2].startswith("mesh ")
    for line in (lines[0], lines[2]):
        rates = re.search(r"rate standing +(\d+)/s +random +(\d+)/s", line)
        assert rates and all(int(x) > 0 for x in rates.groups()), line
        assert re.search(r"upright \(PD at default\) (\d+\.\d\d) s", line), line
    ratio = re.fullmatch(r"ratio primitive/mesh, standing: (\S+), random: (\S+)", lines[-1])
    assert ratio, lines[-1]
    assert all(math.isfinite(float(x)) and float(x) > 0 for x in ratio.groups())


# --------------------------------------------------------------------------------------
# motion_bench
# --------------------------------------------------------------------------------------
def test_motion_bench_convert_record(tmp_path, capsys):
    from robodreamer.benchmarks.motion_bench import run_convert

    path = tmp_path / "convert.json"
    clips, minutes = 2, 0.05
    rec = run_convert(clips=clips, minutes=minutes, workers=(1, 2), json_path=str(path))
    assert json.loads(path.read_text()) == json.loads(json.dumps(rec))  # the record written is the one returned
    assert {
        "clips",
        "minutes_per_clip",
        "frames_per_clip_30fps",
        "cpu_count",
        "loadavg_before",
        "loadavg_after",
        "runs",
        "one_clip_s",
    } <= set(rec)
    assert rec["clips"] == clips and rec["frames_per_clip_30fps"] == 90  # 0.05 min at 30 fps
    one = rec["one_clip_s"]
    assert all(positive(one[k]) for k in ("read_resample_fk", "filter", "write"))
    # 90 frames at 30 fps span 89 / 30 s: ~149 frames at 50 Hz
    assert abs(one["frames_50hz"] - 89 / 30 * 50) <= 2
    assert [r["workers"] for r in rec["runs"]] == [1, 2]
    for r in rec["runs"]:
        assert positive(r["wall_s"])
        assert r["clips_per_s"] == pytest.approx(clips / r["wall_s"], rel=1e-12)
        assert r["realtime_factor"] == pytest.approx(clips * minutes * 60 / r["wall_s"], rel=1e-12)
    out = capsys.readouterr().out
    assert re.search(r"workers 1: 2 clips of 0\.05 min in [\d.]+ s = [\d.]+ clips/s", out)


@pytest.mark.slow
def test_motion_bench_library_record(tmp_path):
    """The library benchmark: a synthetic dataset (the 8 built-in clips and their mirrors at one
    time warp: 16 files), converted, then loaded from its index and from the folder, each in a
    fresh process (~20 s of interpreter start-up on a busy 2-core machine)."""
    from robodreamer.benchmarks.motion_bench import run_library

    rec = run_library(hours=0.001, json_path=str(tmp_path / "lib.json"))
    assert json.loads((tmp_path / "lib.json").read_text()) == json.loads(json.dumps(rec))
    assert rec["files"] == 16 and positive(rec["motion_hours"]) and rec["motion_hours"] < 0.2
    assert rec["convert_clips_per_s"] == pytest.approx(rec["files"] / rec["convert_wall_s"], rel=1e-12)
    for label in ("index", "folder"):
        r = rec[label]
        assert r["clips"] == rec["files"] and r["frames"] > 0 and positive(r["load_s"]) and positive(r["tensor_mb"])
        assert r["bytes_per_frame"] == pytest.approx(r["tensor_mb"] * 2**20 / r["frames"], rel=1e-12)
        assert 0 < r["rss_before_mb"] <= r["rss_peak_mb"] and r["rss_after_mb"] <= r["rss_peak_mb"]
    # the same dataset whichever way it is named
    assert (rec["index"]["frames"], rec["index"]["bytes_per_frame"]) == (
        rec["folder"]["frames"],
        rec["folder"]["bytes_per_frame"],
    )
    # about 10 s of motion per built-in clip at the slowest warp: 50 Hz frames match the hours within a frame per clip
    assert abs(rec["index"]["frames"] - rec["motion_hours"] * 3600 * 50) <= 2 * rec["files"]


# --------------------------------------------------------------------------------------
# collector_bench
# --------------------------------------------------------------------------------------
def test_collector_bench_run_records_rates_and_ratios(tmp_path, capsys, one_thread):
    from robodreamer.benchmarks.collector_bench import run

    num_envs, steps, repeats = 4, 4, 2
    rec = run(
        num_envs=num_envs,
        steps=steps,
        batches=1,
        warmup=0,
        workers=2,
        repeats=repeats,
        json_path=str(tmp_path / "collector.json"),
        modes=("single", "single-1t"),
    )
    assert json.loads((tmp_path / "collector.json").read_text()) == json.loads(json.dumps(rec))
    assert {
        "num_envs",
        "steps",
        "batches",
        "warmup",
        "workers",
        "repeats",
        "clip",
        "single_baseline_steps_per_s",
        "single_drift",
        "records",
    } <= set(rec)
    records = rec["records"]
    assert [r["mode"] for r in records] == ["single", "single-1t", "single"]  # single first and last
    for r in records:
        assert r["batch_shape"] == (num_envs, steps) and r["workers"] == 1 and r["envs_per_worker"] == num_envs
        assert len(r["env_steps_per_s_all"]) == repeats and all(positive(x) for x in r["env_steps_per_s_all"])
        assert r["env_steps_per_s"] == pytest.approx(statistics.median(r["env_steps_per_s_all"]), rel=1e-12)
        assert positive(r["startup_s"]) and positive(r["ratio_vs_single"])
    assert records[1]["threads_per_process"] == "1 physics / 1 torch"
    first, last = records[0]["env_steps_per_s"], records[-1]["env_steps_per_s"]
    assert rec["single_baseline_steps_per_s"] == pytest.approx((first + last) / 2, rel=1e-12)
    assert rec["single_drift"] == pytest.approx(last / first - 1.0, rel=1e-12) and math.isfinite(rec["single_drift"])
    for r in records:
        assert r["ratio_vs_single"] == pytest.approx(
            r["env_steps_per_s"] / rec["single_baseline_steps_per_s"], rel=1e-12
        )
    # the two single runs average to the baseline: their ratios sum to 2
    assert records[0]["ratio_vs_single"] + records[-1]["ratio_vs_single"] == pytest.approx(2.0, rel=1e-12)
    out = capsys.readouterr().out
    table = [line.split() for line in out.splitlines() if re.match(r"  single(-1t)? +1 ", line)]
    assert [row[0] for row in table] == ["single", "single-1t", "single"]
    # after the batch shape "[4, 4]": start-up s, env-steps/s, x single
    cells = [row[next(i for i, t in enumerate(row) if t.endswith("]")) + 1 :][:3] for row in table]
    assert [float(c[2]) for c in cells] == pytest.approx([r["ratio_vs_single"] for r in records], abs=0.006)
    assert [float(c[1]) for c in cells] == pytest.approx([r["env_steps_per_s"] for r in records], abs=0.51)
    assert "single baseline = mean of the first and last single runs; drift between them" in out


# --------------------------------------------------------------------------------------
# update_bench
# --------------------------------------------------------------------------------------
def test_update_bench_times_both_precisions_of_both_updates(tmp_path, capsys, one_thread):
    from robodreamer.benchmarks.update_bench import run

    rec = run(preset_name="smoke", rounds=2, json_path=str(tmp_path / "update.json"))
    assert json.loads((tmp_path / "update.json").read_text()) == json.loads(json.dumps(rec))
    assert rec["preset"] == "smoke" and isinstance(rec["native_bf16"], bool)
    assert [r["name"] for r in rec["records"]] == ["teacher", "student"]
    for r in rec["records"]:
        assert len(r["float32_all"]) == len(r["bfloat16_all"]) == r["rounds"] == 2
        assert all(positive(x) for x in r["float32_all"] + r["bfloat16_all"])
        assert r["float32_s"] == pytest.approx(statistics.median(r["float32_all"]), rel=1e-12)
        ratios = [b / a for a, b in zip(r["float32_all"], r["bfloat16_all"])]
        assert r["ratio"] == pytest.approx(statistics.median(ratios), rel=1e-12)
        assert r["ratio_min"] <= r["ratio"] <= r["ratio_max"]
        assert r["samples"] == 4 * 8 and r["steps"] >= 1
    out = capsys.readouterr().out
    assert "teacher: 32 samples" in out and "student: 32 samples" in out and "bf16 / fp32" in out
