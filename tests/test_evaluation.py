"""Evaluation protocols, confidence intervals, the suite report, plots and the video path.

Orderings are checked on hand-built policies whose behaviour under each protocol is known:
PD replay reads the current observation directly (sensing protocols cannot change it);
windowed PD replay reads its window and has no notion of [M] (masking must hurt it).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from robodreamer.evaluation.protocols import EvalConfig, Protocol, Sim2SimConfig, evaluate, parse_protocol
from robodreamer.evaluation.rollout import EpisodeStats, mean_ci, t_quantile_975


def test_parse_protocol_labels_and_errors():
    assert parse_protocol("clean") == Protocol("clean")
    assert parse_protocol("chunk:3").chunk == 3 and parse_protocol("chunk:3").label == "chunk:3"
    p = parse_protocol("mask:0.3:4")
    assert (p.mask_prob, p.mask_len, p.label) == (0.3, 4, "mask:0.3:4")
    b = parse_protocol("blackout:10@20,60")
    assert (b.blackout_len, b.blackout_schedule, b.label) == (10, (20, 60), "blackout:10@20,60")
    for bad in ("chunk", "chunk:0", "chunk:x", "mask:2", "blackout:0", "refine:2", "noise", "sim2sim:1"):
        with pytest.raises(ValueError):
            parse_protocol(bad)


def test_mean_ci_is_the_student_t_interval():
    v = [1.0, 2.0, 3.0, 4.0, 6.0]
    mean, half = mean_ci(v)
    std = torch.tensor(v, dtype=torch.float64).std().item()
    assert mean == pytest.approx(3.2)
    assert half == pytest.approx(2.776 * std / math.sqrt(5))
    assert mean_ci([7.0]) == (7.0, 0.0)
    assert t_quantile_975(1000) == pytest.approx(1.96)
    pooled = EpisodeStats.pool([_fake_stats([1.0, 2.0]), _fake_stats([3.0])])
    assert pooled.num_episodes == 3 and pooled.episode_length == pytest.approx(2.0)


def _fake_stats(lengths):
    from robodreamer.envs.mdp.metrics import METRIC_NAMES
    from robodreamer.evaluation.rollout import stats_from_episodes

    n = len(lengths)
    pe = {k: [0.1] * n for k in METRIC_NAMES}
    pe.update({"episode_length": lengths, "success": [0.0] * n, "return": [1.0] * n, "smoothness": [0.0] * n})
    return stats_from_episodes(pe)


SHORT = dict(num_envs=3, episode_s=0.8)  # 40 steps: before PD replay falls (~60 steps)


def _arms_forward_clip():
    """1.5 s standing with both shoulders pitched 0.3 rad forward of the default pose: a
    reference that differs from the default pose from frame 0 on, so a policy that falls
    back to the default pose on [M] pays for it in E_mpjpe (PD replay survives all 40 steps)."""
    import numpy as np

    from robodreamer.assets import g1_constants as C
    from robodreamer.motion.builtin import place_root
    from robodreamer.motion.convert import clip_from_qpos

    q = np.tile(np.asarray(C.DEFAULT_JOINT_POS, dtype=np.float64), (75, 1))
    for side in ("left", "right"):
        q[:, C.JOINT_NAMES.index(f"{side}_shoulder_pitch_joint")] -= 0.3
    return clip_from_qpos(place_root(q, np.ones((75, 2))), 50.0, "arms_forward")


def _report(kind, protocol, clip="squat", history=10, **kw):
    return evaluate(kind, None, protocol, EvalConfig(clip=clip, **{**SHORT, **kw}), history=history).to_report()


def test_sensing_protocols_do_not_change_pd_replay():
    """PD replay reads the current observation, not the window: masking and blackouts
    must leave it exactly unchanged (same seeds), i.e. 'blackout makes PD replay no worse'."""
    clean = _report("pd_replay", "clean")
    for proto in ("mask", "blackout", "blackout:5@10"):
        assert _report("pd_replay", proto) == clean, proto
    # and the windowed variant, unmasked, is the same policy
    assert _report("windowed_pd_replay", "clean") == clean
    assert _report("windowed_pd_replay", "chunk:1") == clean


def test_masking_and_chunking_hurt_a_policy_without_mask_training():
    clip = _arms_forward_clip()
    clean = _report("windowed_pd_replay", "clean", clip)
    masked = _report("windowed_pd_replay", "mask:1.0:5", clip)
    chunked = _report("windowed_pd_replay", "chunk:4", clip)
    for name, rep in (("mask", masked), ("chunk:4", chunked)):
        assert rep["mpjpe"] > clean["mpjpe"] + 1.0, name  # joint error (rad x 1000) grows
        assert rep["smoothness"] > clean["smoothness"], name  # and the actions jump
    # a 10-step blackout from step 15: the joint error during it grows, identical before it
    cfg = EvalConfig(clip=clip, **SHORT)
    traces = [
        torch.tensor(
            evaluate("windowed_pd_replay", None, p, cfg, history=10, record_trace=("mpjpe",)).trace["mpjpe"]
        ).mean(1)
        for p in ("clean", "blackout:10@15")
    ]
    assert torch.equal(traces[0][:15], traces[1][:15])
    assert traces[1][16:26].mean() > traces[0][16:26].mean() + 0.005  # rad (0.0097 measured)


def test_sim2sim_perturbs_the_simulator():
    from robodreamer.assets import g1_constants as C
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv

    cfg = G1TrackingConfig.evaluation(num_envs=1)
    s = Sim2SimConfig()
    s.apply(cfg)
    env = G1TrackingEnv(cfg, "stand")
    nominal = G1TrackingEnv(G1TrackingConfig.evaluation(num_envs=1), "stand")
    try:
        assert env.model.actuator_gainprm[:, 0] == pytest.approx(s.kp_scale * torch.tensor(C.KP).numpy())
        assert env.model.actuator_biasprm[:, 2] == pytest.approx(-s.kd_scale * torch.tensor(C.KD).numpy())
        assert env.model.body_mass[1:].sum() == pytest.approx(s.mass_scale * nominal.model.body_mass[1:].sum())
        assert env.model.opt.iterations == s.iterations
        assert cfg.events.action_delay.min_substeps == 4 and cfg.events.action_delay.max_substeps == 6
    finally:
        env.close()
        nominal.close()
    assert _report("pd_replay", "sim2sim") != _report("pd_replay", "clean")


def test_suite_writes_json_markdown_and_headless_plots(tmp_path):
    from robodreamer.evaluation.suite import PolicyEntry, masking_event_traces, run_suite, write_report

    entries = [PolicyEntry("pd_replay", "pd_replay"), PolicyEntry("windowed", "windowed_pd_replay", history=6)]
    cfg = EvalConfig(num_envs=2, episode_s=0.3)
    suite = run_suite(entries, ["clean", "mask", "chunk:1", "chunk:2"], ["stand", "squat"], cfg, progress=False)
    assert set(suite["results"]["windowed"]) == {"clean", "mask", "chunk:1", "chunk:2"}
    assert set(suite["results"]["pd_replay"]) == {"clean", "mask"}  # chunking needs a windowed policy
    rec = suite["results"]["windowed"]["clean"]
    assert set(rec["per_clip"]) == {"stand", "squat"} and rec["overall"]["num_episodes"] == 4
    suite["event"] = masking_event_traces(entries, "squat", cfg, start=5, length=3)
    tr = suite["event"]["traces"]["windowed"]
    assert len(tr["clean"]) == len(tr["event"]) == 15
    assert tr["clean"][:6] == tr["event"][:6]  # identical until the blackout starts to matter
    paths = write_report(suite, tmp_path)
    data = json.loads(paths["json"].read_text())
    assert data["clips"] == ["stand", "squat"]
    md = paths["markdown"].read_text()
    assert "| windowed | chunk:2 |" in md and "## Clip `squat`" in md
    for key in ("protocols", "chunking", "event"):
        assert paths[key].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", key


def _tiny_student_checkpoint(path):
    from robodreamer.training.checkpoint import save_checkpoint
    from robodreamer.training.config import StudentConfig
    from robodreamer.training.policies import make_student_policy

    cfg = StudentConfig(history=6, mask_len=3, clip="stand")
    save_checkpoint(
        path,
        modules={"policy": make_student_policy(cfg)},
        optimizer=None,
        config=cfg,
        step=0,
        extra={"kind": "student"},
    )
    return path


def test_cli_evaluate_checkpoint_and_video(tmp_path):
    ckpt = _tiny_student_checkpoint(tmp_path / "student.pt")
    out = tmp_path / "eval"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("MUJOCO_GL", None)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "robodreamer.cli",
            "evaluate",
            str(ckpt),
            "--names",
            "student",
            "--baselines",
            "pd_replay",
            "--episodes",
            "2",
            "--seconds",
            "0.3",
            "--protocols",
            "clean",
            "chunk:2",
            "refine",
            "--no-event",
            "--out",
            str(out),
            "--video",
            str(out / "roll.gif"),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    data = json.loads((out / "results.json").read_text())
    assert set(data["results"]["student"]) == {"clean", "chunk:2", "refine"}
    assert data["policies"]["student"]["kind"] == "student"
    assert (out / "roll.gif").read_bytes()[:6] == b"GIF89a"


def test_cli_evaluate_rejects_bad_input(tmp_path, capsys):
    from robodreamer.cli import main

    assert main(["evaluate", "--baselines", "pd_replay", "--protocols", "chunk:0", "--out", str(tmp_path)]) == 2
    assert "bad protocol" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path / "missing.pt"), "--out", str(tmp_path)]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    assert main(["evaluate", "--out", str(tmp_path)]) == 2


def test_success_rate_on_an_episode_scripted_to_fall():
    """Env 0 is laid flat on the floor before its 6th step (a fall: the anchor terms fire), the
    others stand still through the 20-step episode: success rate 2/3, lengths 6, 20, 20."""
    from robodreamer import keys
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv
    from robodreamer.envs.mdp.terminations import TerminationConfig
    from robodreamer.evaluation.rollout import evaluate_policy

    env = G1TrackingEnv(G1TrackingConfig(num_envs=3, terminations=TerminationConfig(episode_length_s=0.4)), "stand")
    calls = []

    def policy(td):
        calls.append(1)
        if len(calls) == 6:  # script the fall of env 0
            env.physics.qpos[0, 2] = 0.15
            env.physics.qpos[0, 3:7] = [math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0]
            env.mark_state_edited()
        return td.set(keys.ACTION, torch.zeros(3, 29))

    try:
        assert env.cfg.max_episode_steps == 20
        stats = evaluate_policy(env, policy)
    finally:
        env.close()
    assert stats.per_episode["success"] == [0.0, 1.0, 1.0]
    assert stats.per_episode["episode_length"] == [6.0, 20.0, 20.0]
    assert stats.success_rate == pytest.approx(2 / 3)
    assert stats.episode_length == pytest.approx(46 / 3)
    # the fall is attributed to the anchor terms (height 0.15 m, lying on its side), the time-outs to none
    assert stats.per_episode["ended_by_anchor_pos"] == [1.0, 0.0, 0.0]
    assert stats.per_episode["ended_by_anchor_ori"] == [1.0, 0.0, 0.0]
    assert stats.to_report()["ended_by_anchor_pos"] == pytest.approx(1 / 3)


def test_cli_evaluate_set_changes_the_perturbed_simulator(tmp_path, capsys):
    """``--set sim2sim.<field>=...`` runs that variant of the sim2sim protocol, results.json
    records it, and an unknown field is one clear error."""
    from robodreamer.cli import main

    common = [
        "evaluate",
        "--baselines",
        "pd_replay",
        "--protocols",
        "sim2sim",
        "--clips",
        "squat",
        "--episodes",
        "2",
        "--seconds",
        "0.4",
        "--no-event",
        "--no-plots",
    ]
    assert main(common + ["--out", str(tmp_path / "default")]) == 0
    assert (
        main(
            common + ["--out", str(tmp_path / "soft"), "--set", "sim2sim.kp_scale=0.3", "sim2sim.delay_substeps=(0,0)"]
        )
        == 0
    )
    default, soft = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("default", "soft"))
    assert default["config"]["sim2sim"]["kp_scale"] == 0.9 and soft["config"]["sim2sim"]["kp_scale"] == 0.3
    assert soft["config"]["sim2sim"]["delay_substeps"] in ([0, 0], (0, 0))
    a = default["results"]["pd_replay"]["sim2sim"]["overall"]["mpkpe_mm"]
    b = soft["results"]["pd_replay"]["sim2sim"]["overall"]["mpkpe_mm"]
    assert b > a  # 30 % of the stiffness tracks the squat worse than 90 %
    capsys.readouterr()
    assert main(common + ["--out", str(tmp_path / "bad"), "--set", "sim2sim.kp=0.5"]) == 2
    assert "unknown config field 'sim2sim.kp'" in capsys.readouterr().err


def _placed_rollout(clip, offset):
    """One 20-step episode per env of 3 on ``clip``: before every step envs 0 and 1 are put on the
    reference, env 1 then moved by ``offset(env, k)`` = (dx, dy) m at the k-th step; env 2 falls at
    step 3. Returns (the env, its EpisodeStats)."""
    from robodreamer import keys
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv
    from robodreamer.envs.mdp.terminations import TerminationConfig
    from robodreamer.evaluation.rollout import evaluate_policy

    cfg = G1TrackingConfig.evaluation(num_envs=3, terminations=TerminationConfig(episode_length_s=0.4))
    env = G1TrackingEnv(cfg, clip)
    calls = []

    def policy(td):
        calls.append(1)
        if len(calls) == 4:
            env.physics.qpos[2, 2] = 0.15  # env 2 falls
            env.mark_state_edited()
        env.set_robot_to_reference(torch.tensor([0, 1]))
        dx, dy = offset(env, len(calls))
        env.physics.qpos[1, 0] += dx
        env.physics.qpos[1, 1] += dy
        env.mark_state_edited()
        return td.set(keys.ACTION, torch.zeros(3, 29))

    try:
        return env, evaluate_policy(env, policy)
    finally:
        env.close()


@pytest.mark.parametrize("clip_frames", [10, None])
def test_end_xy_error_is_the_torso_offset_at_the_clips_last_frame(clip_frames):
    """``end_xy_error``: before the k-th step envs 0 and 1 are put on the reference, env 1 then
    (0.006 k, 0.008 k) m off it (0.01 k m horizontally), and env 2 falls at step 3. With a
    10-frame clip the error is read at its last frame (k = the clip's length); with a clip
    longer than the 20-step episode, at the time-out (k = 20). Read one 20-ms physics step
    after the placement: within 2 mm."""
    from robodreamer.motion import builtin_clip, clip_from_qpos

    stand = builtin_clip("stand")
    clip = stand if clip_frames is None else clip_from_qpos(stand.qpos()[:clip_frames], 50.0, "short_stand")
    env, stats = _placed_rollout(clip, lambda env, k: (0.006 * k, 0.008 * k))
    err = stats.per_episode["end_xy_error"]
    assert stats.per_episode["episode_length"][2] < 20 and math.isnan(err[2])  # fell first: no value
    # read before the call that tracks the last frame (the env's first observation already looks
    # at frame 1): the robot placed at call k, L - 2 for a clip of L frames, 19 at the time-out
    k = int(env.motion.lengths[0]) - 2 if clip_frames is not None else 19
    assert err[0] < 0.002, err
    assert abs(err[1] - 0.01 * k) < 0.002, (err, k)
    report = stats.to_report()
    assert report["end_xy_episodes"] == 2
    assert report["end_xy_error_m"] == pytest.approx((err[0] + err[1]) / 2)


def test_lag_and_lateral_are_the_torso_errors_along_and_across_the_references_travel():
    """``lag`` / ``lateral``: before every step env 0 is put on the reference and env 1 on it moved
    0.05 m back along the reference torso's direction of travel and 0.03 m to its side; env 2 falls
    at step 3. Env 1's lag exceeds env 0's by 0.05 m and its lateral error is 0.03 m, within 4 mm
    (one 20-ms physics step after the placement); on a clip that stays in place there is none."""
    from robodreamer.assets import g1_constants as C
    from robodreamer.motion import builtin_clip, clip_from_qpos

    def back_and_left(env, k):  # 0.05 m back along the reference torso's travel, 0.03 m to its left
        v = env.motion.get_frames(env.clip_ids[1:2], env.frames[1:2]).body_lin_vel_w[0, C.ANCHOR_BODY_ID, :2]
        h = v / v.norm().clamp_min(1e-9)
        return float(-0.05 * h[0] - 0.03 * h[1]), float(-0.05 * h[1] + 0.03 * h[0])

    def run(clip_name):  # the clip from frame 200: the built-in walk's torso moves at ~0.4 m/s there
        clip = builtin_clip(clip_name)
        return _placed_rollout(clip_from_qpos(clip.qpos()[200:260], 50.0, f"{clip_name}_200"), back_and_left)[1]

    walk = run("walk")
    lag, lateral = walk.per_episode["lag"], walk.per_episode["lateral"]
    assert abs(lag[1] - lag[0] - 0.05) < 0.004, lag
    assert abs(lateral[1] - 0.03) < 0.004 and lateral[0] < 0.004, lateral
    report = walk.to_report()
    assert report["lag_m"] == pytest.approx(sum(lag) / 3) and report["lateral_m"] == pytest.approx(sum(lateral) / 3)
    stand = run("stand")
    assert all(math.isnan(v) for v in stand.per_episode["lag"] + stand.per_episode["lateral"])  # it never moves
    assert "lag_m" not in stand.to_report() and "lateral_m" not in stand.to_report()


def test_field_starts_perturb_the_reset_within_the_configured_range():
    """``starts="field"``: the joints start off the clip's first frame by up to the configured
    0.1 rad and not beyond, the root within its pose ranges; two seeds start differently; exact
    starts are the first frame itself."""
    from robodreamer.envs.mdp.events import ResetNoiseConfig
    from robodreamer.evaluation.protocols import make_eval_env
    from robodreamer.motion import builtin_clip

    first = builtin_clip("arm_wave").qpos()[0]
    noise = ResetNoiseConfig()
    starts = {}
    for name, seed in (("exact", 1), ("field", 1), ("field", 2)):
        env, _ = make_eval_env(EvalConfig(clip="arm_wave", num_envs=64, seed=seed, starts=name), "student", "clean", 4)
        try:
            env.reset()
            starts[name, seed] = env.base_env.physics.qpos.copy()
        finally:
            env.close()
    exact = starts["exact", 1]
    assert abs(exact - first).max() < 1e-6
    for seed in (1, 2):
        q = starts["field", seed]
        dj = abs(q[:, 7:] - first[7:])
        assert dj.max() <= noise.joint_pos + 1e-6 and dj.max() > 0.9 * noise.joint_pos, dj.max()
        dp = abs(q[:, :3] - first[:3])
        assert dp[:, :2].max() <= noise.pos_xy + 1e-6 and dp[:, 2].max() <= noise.pos_z + 1e-6
        assert dp[:, :2].max() > 0.8 * noise.pos_xy
    assert abs(starts["field", 1] - starts["field", 2]).max() > 0.05
    with pytest.raises(ValueError, match="starts must be one of"):
        EvalConfig(starts="random")


@pytest.mark.parametrize("protocol", ["push", "clean"])
def test_push_protocol_kicks_the_root_within_range_at_the_interval(protocol):
    """``push``: every env's root velocity jumps by a draw inside mjlab's ranges, 1-3 s apart
    (50-150 control steps); ``clean`` never pushes."""
    from robodreamer import keys
    from robodreamer.envs.mdp.events import PushConfig
    from robodreamer.evaluation.protocols import make_eval_env
    from robodreamer.motion.rotations import quat_rotate

    cfg = EvalConfig(clip="stand", num_envs=6, episode_s=4.0)
    env, _ = make_eval_env(cfg, "student", protocol, 4)
    base = env.base_env
    kicks = []  # (step, env, d lin vel world, d ang vel world)
    original = base._apply_pushes
    step = {"t": 0}

    def recording():
        before = base.physics.qvel[:, :6].copy()
        original()
        delta = base.physics.qvel[:, :6] - before
        quat = base.physics.qpos[:, 3:7]
        for i in np.flatnonzero(abs(delta).max(1) > 0):
            kicks.append((step["t"], i, delta[i, :3], quat_rotate(quat[i : i + 1], delta[i : i + 1, 3:6])[0]))

    base._apply_pushes = recording
    try:
        td = env.reset()
        for t in range(200):
            step["t"] = t
            base.set_robot_to_reference()  # keep every env up: only the kicks matter here
            base.mark_state_edited()
            td.set(keys.ACTION, torch.zeros(6, 29))
            td = env.step_mdp(env.step(td))
    finally:
        env.close()
    if protocol == "clean":
        assert kicks == []
        return
    p = PushConfig()
    assert {i for _, i, _, _ in kicks} == set(range(6))  # every env was pushed
    for _, _, dv, dw in kicks:
        assert abs(dv[:2]).max() <= p.lin_vel_xy + 1e-6 and abs(dv[2]) <= p.lin_vel_z + 1e-6
        assert abs(dw[:2]).max() <= p.ang_vel_xy + 1e-5 and abs(dw[2]) <= p.ang_vel_z + 1e-5
    for i in range(6):
        times = [t for t, j, _, _ in kicks if j == i]
        gaps = np.diff(times)
        assert len(times) >= 1 and all(50 <= g <= 150 for g in gaps), (i, times)
        assert times[0] <= 150
    assert max(abs(dv[:2]).max() for _, _, dv, _ in kicks) > 0.2  # not all tiny


def test_video_draws_the_reference_ghost():
    """The recorder draws the reference pose as a translucent blue ghost: with the robot moved
    1 m away from the reference, the frame with the ghost has blue pixels the one without lacks."""
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv
    from robodreamer.evaluation.video import VideoRecorder

    env = G1TrackingEnv(G1TrackingConfig.evaluation(num_envs=1), "stand")
    try:
        env.reset()
        env.physics.qpos[0, 1] += 1.0  # the robot 1 m to the side of its reference
        frames = {}
        for ghost in (False, True):
            rec = VideoRecorder(env, "unused.gif", 25, (120, 160), env.cfg.step_dt, reference_ghost=ghost)
            rec.capture()
            rec.renderer.close()
            frames[ghost] = rec.frames[0].astype(int)
    finally:
        env.close()
    blue = lambda f: ((f[..., 2] - f[..., 0] > 60) & (f[..., 2] > 120)).sum()  # noqa: E731
    assert blue(frames[True]) > 200 and blue(frames[False]) < 20, (blue(frames[True]), blue(frames[False]))
