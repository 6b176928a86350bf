"""The 50 Hz runner and the robot interfaces (simulated G1 with latency / dropouts, bridge stub)."""

import json
import sys
import time
import types

import numpy as np
import pytest
import torch

from robodreamer.assets import g1_constants as C
from robodreamer.cli import main
from robodreamer.deploy.export import export_policy
from robodreamer.deploy.interfaces import MujocoRobot, ReplayRobot, UnitreeBridge
from robodreamer.deploy.runner import Runner, TorchPolicyBackend, format_report, parse_mode, run_policy
from robodreamer.training.checkpoint import save_checkpoint
from robodreamer.training.config import StudentConfig
from robodreamer.training.policies import load_policy, make_student_policy

H = 8
DT = 0.02


@pytest.fixture(scope="module")
def student_ckpt(tmp_path_factory):
    """A random-weight Mamba student (h = 8) with non-trivial normaliser, [M] token and head."""
    torch.manual_seed(0)
    cfg = StudentConfig(history=H)
    p = make_student_policy(cfg)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        p.obs_norm.mean.copy_(torch.randn(154, generator=g) * 0.5)
        p.obs_norm.var.copy_(torch.rand(154, generator=g) + 0.5)
        p.obs_norm.count.fill_(100)
        p.mask_token.copy_(torch.randn(p.d_model, generator=g))
        p.action_head.weight.mul_(20.0)  # actions of O(0.1): the robot moves, but a random policy stays upright ~1 s
    path = tmp_path_factory.mktemp("play") / "student.pt"
    save_checkpoint(path, modules={"policy": p}, optimizer=None, config=cfg, step=0, extra={"kind": "student"})
    return path


def test_runner_short_run_gives_finite_metrics_and_timing(student_ckpt):
    rep = run_policy(student_ckpt, mode="plain", seconds=1.0, realtime=False, latency_ms=20, dropout=0.1, seed=1)
    t, m = rep["timing"], rep["tracking"]
    assert 1 <= t["steps"] <= 50 and m["episode_length"] == t["steps"]
    for key in ("compute_ms", "robot_io_ms", "work_ms", "period_ms"):
        stats = t[key]
        assert all(np.isfinite(v) and v > 0 for v in stats.values()), key
        assert stats["p50"] <= stats["p99"] <= stats["max"]
    assert t["budget_ms"] == 20.0 and 0 <= t["overruns"] <= t["steps"]
    for key in ("mpkpe_mm", "mpjpe", "vel", "yaw_vel"):
        assert np.isfinite(m[key]) and m[key] > 0, key
    assert 10.0 < m["mpkpe_mm"] < 1000.0  # a body-position error in mm, not m
    assert m["fell"] in (0.0, 1.0) and m["success"] == (1.0 - m["fell"] if m["episode_length"] == 50 else 0.0)
    text = format_report(rep)
    assert "E_mpkpe" in text and "loop period" in text and "overruns" in text


def test_realtime_mode_paces_the_loop_at_50_hz(student_ckpt):
    """On the real clock: tick k of a realtime episode starts no earlier than the loop's start +
    k x 20 ms, so 15 control steps and the closing read span at least 15 x 20 ms of wall time (a
    free-running loop takes ~5 ms per step here). Load can only stretch the loop, never break this
    bound. How close to 20 ms the periods stay on a given machine is what ``robodreamer play``'s
    timing report measures; it is not asserted here (a loaded 2-core CI machine reached 41 ms)."""
    robot = MujocoRobot("arm_wave", seed=0)
    try:
        runner = Runner(student_ckpt, robot, mode="plain", realtime=True)
        t0 = time.perf_counter()
        ep = runner.run_episode(seconds=0.3)
        wall = time.perf_counter() - t0
    finally:
        robot.close()
    assert ep.steps == 15 and len(ep.period_s) == 15
    assert wall >= 15 * DT - 1e-6


class _FakeClock:
    """``perf_counter`` / ``sleep`` on a simulated clock: time moves only when the loop sleeps or
    the robot's ``write_targets`` spends the work time the test sets."""

    def __init__(self):
        self.now = 1000.0
        self.slept = []

    def perf_counter(self):
        return self.now

    def sleep(self, seconds):
        assert seconds > 0
        self.slept.append(seconds)
        self.now += seconds


def test_realtime_schedule_sleeps_to_each_tick_and_restarts_after_an_overrun(student_ckpt, monkeypatch):
    """The pacing rule on a simulated clock (no wall time, so no load can change it): a tick's
    work of 5 ms is followed by a sleep to the next 20 ms tick; a tick whose work overruns (30 ms)
    starts the next tick at once, and the schedule restarts from there instead of catching up
    (the period after it is 20 ms again, not 10)."""
    import robodreamer.deploy.runner as runner_module

    clock = _FakeClock()
    monkeypatch.setattr(runner_module, "time", clock)
    work = [0.005] * 10
    work[3] = 0.030  # tick 3 overruns its 20 ms
    ticks = []
    robot = MujocoRobot("arm_wave", seed=0)
    write = robot.write_targets

    def write_and_spend(q_target):  # the tick's work time passes on the simulated clock
        clock.now += work[len(ticks)]
        ticks.append(q_target)
        write(q_target)

    monkeypatch.setattr(robot, "write_targets", write_and_spend)
    try:
        ep = Runner(student_ckpt, robot, mode="plain", realtime=True).run_episode(seconds=0.2)
    finally:
        robot.close()
    assert ep.steps == 10 and len(ticks) == 10
    expected = [0.02, 0.02, 0.02, 0.03, 0.02, 0.02, 0.02, 0.02, 0.02, 0.02]
    np.testing.assert_allclose(ep.period_s, expected, atol=1e-9)
    # every tick but the overrun slept its 20 ms tick less its 5 ms of work, after the restart too
    np.testing.assert_allclose(clock.slept, [0.015] * 9, atol=1e-9)


def test_dropouts_become_exactly_the_masked_slots(student_ckpt):
    rate = 0.3
    policy, cfg, kind = load_policy(student_ckpt)

    class Spy(TorchPolicyBackend):
        seen = []

        def windowed(self, window, valid, mask):
            self.seen.append((valid.clone(), mask.clone()))
            return super().windowed(window, valid, mask)

    backend = Spy(policy, cfg, kind)
    robot = MujocoRobot("arm_wave", dropout=rate, seed=3)
    runner = Runner(backend, robot, mode="plain", realtime=False, record=True)
    current = []
    try:
        for _ in range(3):
            ep = runner.run_episode(seconds=1.0)
            dropped = np.asarray(robot.dropped[: ep.steps])
            masks = np.stack([r.window_mask for r in ep.records])
            valid = np.stack([r.window_valid for r in ep.records])
            assert not dropped[0]  # the reset observation always arrives
            np.testing.assert_array_equal(masks[:, -1], dropped)  # exactly the dropped steps are masked ...
            for k in range(ep.steps):  # ... and stay masked while they are in the window
                lo = max(0, k - H + 1)
                np.testing.assert_array_equal(masks[k, H - (k - lo + 1) :], dropped[lo : k + 1])
                assert not masks[k][~valid[k]].any()
            current.append(masks[:, -1])
    finally:
        robot.close()
    current = np.concatenate(current)
    assert len(current) >= 100
    assert abs(current.mean() - rate) < 0.1
    # what the policy itself was given: the same masks (plain mode passes the window unshifted)
    seen_valid = torch.cat([v for v, _ in Spy.seen]).numpy()
    seen_mask = torch.cat([m for _, m in Spy.seen]).numpy()
    assert len(Spy.seen) == len(current)
    np.testing.assert_array_equal(seen_mask[:, -1], current)
    assert abs(seen_mask[seen_valid].mean() - rate) < 0.1


def _held(robot, targets):
    """Write the targets in turn; return the (decimation, 29) actuator targets and joint positions per step."""
    applied, q = [], []
    for tgt in targets:
        robot.write_targets(tgt)
        applied.append(robot.applied_targets.copy())
        q.append(robot.read_state().joint_pos.copy())
    return applied, q


def test_latency_delays_what_reaches_the_actuators():
    kwargs = dict(seed=5, domain_randomization=False)  # no encoder bias: the actuators get q* itself
    robots = {lat: MujocoRobot("arm_wave", latency_ms=lat, **kwargs) for lat in (0.0, 30.0)}
    try:
        first = {lat: r.reset() for lat, r in robots.items()}
        A = robots[0.0].env.prev_target[0].double().numpy()  # the reset pose: the latency line's initial target
        B = A + 0.15
        seq = [A, A, A, B, B, B]
        res = {lat: _held(r, seq) for lat, r in robots.items()}
        # zero latency: B acts from the first substep of the step it was written in
        assert np.allclose(res[0.0][0][3], B)
        # 30 ms = 6 substeps of 5 ms: written at t = 60 ms, active from t = 90 ms (step 4, substep 2)
        app = res[30.0][0]
        assert all(np.allclose(a, A) for a in app[:4])
        assert np.allclose(app[4][:2], A) and np.allclose(app[4][2:], B)
        assert np.allclose(app[5], B)
        # physically: the delayed robot follows the zero-latency one only one step later
        q0, q30 = res[0.0][1], res[30.0][1]
        for k in range(3):  # (1e-6: the float32 raw action round trip of the zero-latency robot's targets)
            np.testing.assert_allclose(q30[k], q0[k], atol=1e-6)
        assert np.abs(q30[3] - q0[3]).max() > 1e-3  # zero latency already moved towards B, the delayed one not
        np.testing.assert_allclose(first[0.0].policy_obs, first[30.0].policy_obs)
    finally:
        for r in robots.values():
            r.close()


def test_latency_jitter_stays_in_range_and_keeps_order():
    robot = MujocoRobot("arm_wave", latency_ms=25.0, jitter_ms=10.0, seed=2)
    try:
        robot.reset()
        for _ in range(30):
            robot.write_targets(C.DEFAULT_JOINT_POS)
            robot.read_state()
        log = np.asarray(robot.env.activation_log)
    finally:
        robot.close()
    delay = log[:, 1] - log[:, 0]
    assert delay.min() >= 0.015 - 1e-9 and delay.max() <= 0.035 + 1e-9 and delay.std() > 1e-3
    assert (np.diff(log[:, 1]) >= 0).all()  # commands never overtake each other


def _record(ckpt, mode, states=None, seconds=H * DT, **robot_kwargs):
    robot = ReplayRobot(states) if states is not None else MujocoRobot("arm_wave", **robot_kwargs)
    try:
        ep = Runner(ckpt, robot, mode=mode, realtime=False, record=True).run_episode(seconds)
    finally:
        robot.close()
    return ep


def test_recurrent_equals_windowed_over_the_first_h_steps(student_ckpt, tmp_path):
    """RecurrentMambaPolicy's documented equivalence: the first h steps of an episode, masks
    that never change once a slot is in the window -- which is what dropouts give."""
    n = 2 * H
    ep = _record(student_ckpt, "plain", seconds=n * DT, dropout=0.25, seed=4)
    assert ep.steps == n and any(not r.fresh for r in ep.records[:H])  # some dropouts inside the first h steps
    states = [r.state for r in ep.records] + [ep.final_state]
    plain = np.stack([r.action for r in ep.records])
    ts_rec = tmp_path / "rec.ts"
    ts_win = tmp_path / "win.ts"
    export_policy(student_ckpt, ts_rec, format="torchscript", mode="recurrent")
    export_policy(student_ckpt, ts_win, format="torchscript", mode="windowed")
    for policy, mode in ((student_ckpt, "recurrent"), (ts_rec, "recurrent"), (ts_win, "plain")):
        other = np.stack([r.action for r in _record(policy, mode, states=states, seconds=n * DT).records])
        np.testing.assert_allclose(other[:H], plain[:H], atol=1e-5, rtol=1e-5)
        if mode == "recurrent":  # after h steps the window forgets, the recurrence does not
            first, after = np.abs(other[:H] - plain[:H]).max(), np.abs(other[H:] - plain[H:]).max()
            assert after > 1e-5 and after > 10 * first
        else:
            np.testing.assert_allclose(other, plain, atol=1e-5, rtol=1e-5)


def _shifted_window(states, masked: int):
    """The h = 8 window of ``states`` (o_0 .. o_k, all valid) followed by ``masked`` valid [M]
    slots: what chunking (k slots ahead) and refine (one slot ahead) feed the policy."""
    win = torch.zeros(1, H, 154)
    valid = torch.zeros(1, H, dtype=torch.bool)
    first = H - masked - len(states)
    for j, s in enumerate(states):
        win[0, first + j] = torch.from_numpy(s.policy_obs)
    valid[0, first:] = True
    mask = torch.zeros(1, H, dtype=torch.bool)
    mask[0, H - masked :] = True
    return win, valid, mask


def test_chunk_and_refine_modes_run_open_loop(student_ckpt):
    ep = _record(student_ckpt, "plain", seconds=12 * DT, seed=6)
    states = [r.state for r in ep.records] + [ep.final_state]
    chunk = np.stack([r.action for r in _record(student_ckpt, "chunk:3", states=states, seconds=12 * DT).records])
    policy, _, _ = load_policy(student_ckpt)
    # step 3 starts a new chunk: its actions are the last 3 outputs of [o_0 .. o_3, M, M]
    with torch.no_grad():
        expect = policy(*_shifted_window(states[:4], masked=2))[0][0, -3:].numpy()
    np.testing.assert_allclose(chunk[3:6], expect, atol=1e-5)
    refine = np.stack([r.action for r in _record(student_ckpt, "refine", states=states, seconds=12 * DT).records])
    assert refine.shape == (12, 29)
    # refine at step 3: the mean of a_2, a_3, a_4 read off [o_0 .. o_3, M] (the window shifted by one)
    with torch.no_grad():
        expect = policy(*_shifted_window(states[:4], masked=1))[0][0, -3:].mean(0).numpy()
    np.testing.assert_allclose(refine[3], expect, atol=1e-5)
    assert np.abs(refine[3] - chunk[3]).max() > 1e-4  # a different rule from chunking


def test_bridge_stub_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "unitree_sdk2py", None)  # the SDK is missing
    with pytest.raises(ImportError, match=r"pip install -e \.\[robot\].*unitree-sdk2"):
        UnitreeBridge()
    monkeypatch.setitem(sys.modules, "unitree_sdk2py", types.ModuleType("unitree_sdk2py"))  # present
    with pytest.raises(RuntimeError, match="stub"):
        UnitreeBridge("enp2s0")


def test_bad_modes_and_robot_settings(student_ckpt):
    assert parse_mode("chunk:5", 8).chunk == 5 and str(parse_mode("chunk:2")) == "chunk:2"
    for bad in ("chunk:0", "chunk:9", "chunk:x", "fast"):
        with pytest.raises(ValueError):
            parse_mode(bad, 8)
    with pytest.raises(ValueError, match="refine"):
        parse_mode("refine", 2)
    with pytest.raises(ValueError, match="dropout"):
        MujocoRobot("arm_wave", dropout=1.0)
    with pytest.raises(ValueError, match="latency"):
        MujocoRobot("arm_wave", latency_ms=-1)


def test_cli_export_and_play(student_ckpt, tmp_path, capsys):
    out = tmp_path / "s.ts"
    assert main(["export", str(student_ckpt), "--format", "torchscript", "--out", str(out)]) == 0
    assert out.is_file() and (tmp_path / "s.ts.json").is_file()
    rep_path = tmp_path / "rep.json"
    assert (
        main(
            [
                "play",
                str(out),
                "--mode",
                "chunk:2",
                "--seconds",
                "0.2",
                "--no-realtime",
                "--latency-ms",
                "30",
                "--dropout",
                "0.1",
                "--json",
                str(rep_path),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "E_mpkpe" in text and "chunk:2" in text
    rep = json.loads(rep_path.read_text())
    assert rep["mode"] == "chunk:2" and rep["format"] == "torchscript" and rep["timing"]["steps"] == 10
    assert rep["robot"]["latency_ms"] == 30.0 and rep["clip"] == "arm_wave"
    assert main(["play", str(out), "--mode", "turbo", "--no-realtime", "--seconds", "0.1"]) == 2
    assert main(["export", str(tmp_path / "missing.pt")]) == 2
    assert main(["play", str(out), "--mode", "recurrent", "--no-realtime", "--seconds", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "unknown inference mode" in err and "no checkpoint" in err


def test_play_records_an_offscreen_video(student_ckpt, tmp_path):
    """Offscreen rendering (EGL when MUJOCO_GL is unset and there is no display)."""
    video = tmp_path / "v.gif"
    robot = MujocoRobot("arm_wave", seed=0, video_path=str(video), video_size=(120, 160))
    try:
        Runner(student_ckpt, robot, realtime=False).run_episode(seconds=0.2)
    finally:
        robot.close()
    from PIL import Image

    with Image.open(video) as im:  # 10 steps + the reset frame at 25 fps
        assert im.n_frames == 6 and im.size == (160, 120)
        frame = np.asarray(im.convert("RGB"))
    assert frame.std() > 5.0  # a rendered scene, not a blank image
