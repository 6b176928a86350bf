"""Procedural reference clips for tests, demos and the default training job.

Every clip starts from the knees-bent default pose (``DEFAULT_JOINT_POS``), moves
joints along smooth curves (sinusoids under a smoothstep envelope, so every clip starts
and ends at rest in the default pose) and places the root kinematically:

- **height**: per frame, the root z that puts the lowest foot point (capsule end point
  minus radius, over all 6 foot capsules) exactly on the floor z = 0;
- **xy**: integrated so that the feet in stance do not move: each frame the root moves
  by minus the mean displacement (relative to the root) of the feet that are in stance
  at both ends of the step. Both feet are in stance for stand/squat/arm_wave; for
  step_in_place/walk a phase schedule says which. Single-support stance feet therefore do
  not slide at all; in double support the two feet share the (small) mismatch of their
  relative motions, and the stride amplitude only ramps during single support (a time
  warp), so ramping does not slide a foot either. Measured on walk: stance feet move
  < 4 mm/s, about 2 mm in total over the clip.
- **orientation**: pelvis upright, yaw 0 (walk heads along +x), except turn_in_place, whose
  pelvis turns during each left single support while the left hip yaw turns the other way
  (so the stance foot keeps its heading) and the swinging right foot turns with the pelvis.

What each clip exercises: stand (quiet stance), squat (repeated knee bends), crouch (a deep,
held crouch with the torso leaning forward), arm_wave (upper body on a still stance),
single_leg (weight shift and 2.2 s on one foot, each side), step_in_place and walk
(alternating single support, forward travel), turn_in_place (stepping while turning 80°).

Feet stay flat because each ankle pitch/roll cancels the hip + knee pitch / hip roll
offsets of its leg (the legs' pitch axes are parallel while hip roll/yaw stay small).

Clips are generated once per process and cached; the returned arrays are read-only.
"""

from __future__ import annotations

import functools

import numpy as np

from robodreamer.assets import g1_constants as C
from robodreamer.motion.clip import CANONICAL_FPS, MotionClip
from robodreamer.motion.convert import clip_from_qpos
from robodreamer.motion.kinematics import foot_capsules, foot_points, forward_kinematics
from robodreamer.motion.rotations import quat_from_yaw

BUILTIN_CLIPS: tuple[str, ...] = (
    "stand",
    "squat",
    "arm_wave",
    "step_in_place",
    "walk",
    "crouch",
    "single_leg",
    "turn_in_place",
)
#: Clip used by the main training job: slow arm swinging on a still, two-footed stance.
DEFAULT_CLIP = "arm_wave"

_J = {name.removesuffix("_joint"): i for i, name in enumerate(C.JOINT_NAMES)}
_DT = 1.0 / CANONICAL_FPS


def builtin_clip(name: str) -> MotionClip:
    """The built-in clip ``name`` (one of :data:`BUILTIN_CLIPS`), 50 Hz, cached.

    Raises:
        KeyError: unknown name.
    """
    if name not in BUILTIN_CLIPS:
        raise KeyError(f"unknown built-in motion {name!r}; choose one of {list(BUILTIN_CLIPS)}")
    return _cached(name)


@functools.cache
def _cached(name: str) -> MotionClip:
    joints, stance, *yaw = _GENERATORS[name]()
    clip = clip_from_qpos(place_root(joints, stance, *yaw), CANONICAL_FPS, name, source=f"built-in '{name}'")
    for arr in clip.arrays().values():
        arr.flags.writeable = False
    return clip


# --------------------------------------------------------------------------- placement


def place_root(joints: np.ndarray, stance: np.ndarray, yaw: np.ndarray | None = None) -> np.ndarray:
    """Root pose for a joint trajectory so stance feet stay put and the feet touch z = 0.

    Args:
        joints: (T, 29) joint angles, rad, at 50 Hz.
        stance: (T, 2) weights >= 0 of (left, right) foot being in stance (not both 0).
        yaw: (T,) heading, rad (default 0).

    Returns:
        (T, 36) qpos (root quaternion wxyz).
    """
    num = joints.shape[0]
    yaw = np.zeros(num) if yaw is None else yaw
    qpos = np.zeros((num, 7 + C.NUM_JOINTS))
    qpos[:, 3:7] = quat_from_yaw(yaw)
    qpos[:, 7:] = joints
    kin = forward_kinematics(qpos)  # root at the origin
    points, bottom = foot_points(kin.body_pos_w, kin.body_quat_w)
    left = np.array([C.BODY_NAMES[c.body_index].startswith("left") for c in foot_capsules()]).repeat(2)
    feet = np.stack((points[:, left, :2].mean(axis=1), points[:, ~left, :2].mean(axis=1)), axis=1)  # (T,2,2)
    step = np.diff(feet, axis=0)  # (T-1, 2 feet, 2) displacement relative to the root
    # a foot anchors a step only if it is in stance at both ends of it (touch-down and
    # lift-off steps are left to the other foot); fall back to the end-of-step stance
    w = np.minimum(stance[1:], stance[:-1])
    none = w.sum(axis=1) <= 0
    w[none] = stance[1:][none]
    w = w / w.sum(axis=1, keepdims=True)
    root_step = -np.einsum("tf,tfk->tk", w, step)
    qpos[1:, 0:2] = np.cumsum(root_step, axis=0)
    qpos[:, 2] = -bottom.min(axis=1)
    return qpos


# --------------------------------------------------------------------------- curves


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """C2 ramp 0 -> 1 on [0, 1] (quintic smootherstep), clipped outside."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


def _envelope(t: np.ndarray, duration: float, rest: float, ramp: float) -> np.ndarray:
    """0 during ``rest`` s at both ends, smooth ramps of ``ramp`` s, 1 in the middle."""
    return _smoothstep((t - rest) / ramp) * _smoothstep((duration - rest - t) / ramp)


def _time(duration: float) -> np.ndarray:
    return np.arange(int(round(duration * CANONICAL_FPS)) + 1) * _DT


def _default(num: int) -> np.ndarray:
    return np.tile(C.DEFAULT_JOINT_POS, (num, 1))


def _both(num: int) -> np.ndarray:
    return np.ones((num, 2))


def _flat_feet(q: np.ndarray) -> None:
    """Set ankle pitch/roll so each foot keeps its default orientation w.r.t. the pelvis."""
    d = C.DEFAULT_JOINT_POS
    for side in ("left", "right"):
        hp, kn, ap = _J[f"{side}_hip_pitch"], _J[f"{side}_knee"], _J[f"{side}_ankle_pitch"]
        hr, ar = _J[f"{side}_hip_roll"], _J[f"{side}_ankle_roll"]
        q[:, ap] = d[ap] - ((q[:, hp] - d[hp]) + (q[:, kn] - d[kn]))
        q[:, ar] = d[ar] - (q[:, hr] - d[hr])


# --------------------------------------------------------------------------- clips


def _stand() -> tuple[np.ndarray, np.ndarray]:
    """6 s: default pose with slow, small waist yaw (±0.1 rad, 0.25 Hz) and arm sway."""
    duration = 6.0
    t = _time(duration)
    env = _envelope(t, duration, 0.5, 1.0)
    q = _default(len(t))
    s = np.sin(2 * np.pi * 0.25 * (t - 0.5))
    q[:, _J["waist_yaw"]] += 0.1 * env * s
    q[:, _J["left_shoulder_pitch"]] += 0.1 * env * s
    q[:, _J["right_shoulder_pitch"]] -= 0.1 * env * s
    return q, _both(len(t))


def _squat() -> tuple[np.ndarray, np.ndarray]:
    """10 s: three squats of 3 s (hip/ankle -0.35 rad, knee +0.7 rad), arms reach forward."""
    duration, period, depth = 10.0, 3.0, 0.35
    t = _time(duration)
    active = (t >= 0.5) & (t <= duration - 0.5)
    s = np.where(active, 0.5 * (1.0 - np.cos(2 * np.pi * (t - 0.5) / period)), 0.0)  # 0..1, rests at 0
    q = _default(len(t))
    for side in ("left", "right"):
        q[:, _J[f"{side}_hip_pitch"]] -= depth * s
        q[:, _J[f"{side}_knee"]] += 2 * depth * s
        q[:, _J[f"{side}_shoulder_pitch"]] -= 0.5 * s
    _flat_feet(q)
    return q, _both(len(t))


def _arm_wave() -> tuple[np.ndarray, np.ndarray]:
    """10 s: shoulder pitch ±0.6 rad at 0.5 Hz, arms in antiphase, elbows ±0.3 rad."""
    duration = 10.0
    t = _time(duration)
    env = _envelope(t, duration, 0.5, 1.0)
    s = env * np.sin(2 * np.pi * 0.5 * (t - 0.5))
    c = env * (1.0 - np.cos(2 * np.pi * 0.5 * (t - 0.5))) * 0.5
    q = _default(len(t))
    q[:, _J["left_shoulder_pitch"]] += 0.6 * s
    q[:, _J["right_shoulder_pitch"]] -= 0.6 * s
    q[:, _J["left_elbow"]] += 0.3 * c
    q[:, _J["right_elbow"]] += 0.3 * c
    return q, _both(len(t))


# Gait: one cycle of period T_g, leg phase φ in [0, 1); stance for φ < DUTY (the right
# leg runs half a cycle behind). Hip pitch offset: linear from -A to +A in stance (the
# foot travels back under the pelvis at constant rate), cubic Hermite back to -A in
# swing with matching slopes; swing adds knee flexion K sin²(πu) (hip flexes by half of
# it to keep the foot under the hip); hip roll sways the pelvis towards the stance foot.
_GAIT_PERIOD = 1.2  # s
_DUTY = 0.6


def _leg_phase(t: np.ndarray, offset: float) -> np.ndarray:
    return np.mod(t / _GAIT_PERIOD + offset, 1.0)


def _hip_swing(phase: np.ndarray, amp: float) -> np.ndarray:
    """Hip pitch offset (rad) of one leg over its phase: stance ramp + Hermite swing."""
    slope = 2.0 * amp / _DUTY  # rad per unit phase
    out = -amp + slope * phase
    sw = phase >= _DUTY
    d = 1.0 - _DUTY
    u = (phase[sw] - _DUTY) / d
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    out[sw] = h00 * amp + h10 * d * slope + h01 * (-amp) + h11 * d * slope
    return out


def _swing_lift(phase: np.ndarray) -> np.ndarray:
    """0 in stance, sin²(π u) over the swing (u = swing progress)."""
    u = np.clip((phase - _DUTY) / (1.0 - _DUTY), 0.0, 1.0)
    return np.where(phase >= _DUTY, np.sin(np.pi * u) ** 2, 0.0)


# At tc = 0 (end of the initial rest) the right leg begins its first swing.
_LEFT_OFFSET = _DUTY - 0.5  # left leg phase at tc = 0 (start of its single support)
_RIGHT_OFFSET = _DUTY  # right leg phase at tc = 0 (start of its swing)


def _window(t: np.ndarray, t_on: float, t_off: float, ramp: float) -> np.ndarray:
    """Smooth 0 -> 1 ramp starting at t_on and 1 -> 0 ramp ending at t_off (each ``ramp`` s)."""
    return _smoothstep((t - t_on) / ramp) * _smoothstep((t_off - t) / ramp)


def _double_support_free_time(tc: np.ndarray) -> np.ndarray:
    """A time warp τ(tc) that stands still while both feet are in stance.

    τ' = g / mean(g) with g = sin²(π u) over each single-support window (u = progress
    through the window) and g = 0 in double support, so τ ≈ tc on average. An amplitude
    that follows τ changes only in single support, where the stance foot is the sole
    anchor; changing it in double support would make one of the two feet slide.
    """
    phase = _leg_phase(tc, _LEFT_OFFSET)
    ds = _DUTY - 0.5  # length of each double-support window (phase units)
    ss = 1.0 - _DUTY  # length of each single-support window
    u = np.full_like(phase, -1.0)
    first = (phase >= ds) & (phase < 0.5)
    second = phase >= _DUTY
    u[first] = (phase[first] - ds) / ss
    u[second] = (phase[second] - _DUTY) / ss
    g = np.where(u >= 0, np.sin(np.pi * u) ** 2, 0.0)
    mean_g = ss  # two windows of length ss per cycle, mean of sin² = 1/2
    return np.concatenate(([0.0], np.cumsum(0.5 * (g[1:] + g[:-1])) * _DT)) / mean_g + tc[0]


def _gait(duration: float, stride_amp: float, lift: float, sway: float, arm: float):
    """Joint trajectory and stance schedule of a gait (see the constants above).

    Schedule (tc = t - rest): the stride amplitude ramps up over 2.4 s on the warped
    clock τ and is back to 0 half a cycle before the lifts stop; each swing's knee lift
    gets one gain, taken at the middle of that swing from a 0.6 s ramp, so a foot never
    shuffles along the floor with a tiny lift; the pelvis sway ramps over 1.2 s.
    """
    t = _time(duration)
    rest = 0.6
    tc = t - rest
    end = duration - 2 * rest  # in tc: lifts/sway are over by then
    swing_time = (1.0 - _DUTY) * _GAIT_PERIOD
    stride_env = _window(_double_support_free_time(tc), 0.0, end - 0.5 * _GAIT_PERIOD, 2.4)
    sway_env = _window(tc, 0.0, end, 1.2)
    q = _default(len(t))
    stance = np.zeros((len(t), 2))
    hip_offsets = {}
    for k, (side, offset) in enumerate((("left", _LEFT_OFFSET), ("right", _RIGHT_OFFSET))):
        ph = _leg_phase(tc, offset)
        in_swing = ph >= _DUTY
        swing_mid = tc - (ph - _DUTY) * _GAIT_PERIOD + 0.5 * swing_time
        gain = np.where(in_swing, _window(swing_mid, 0.0, end, 0.6), 0.0)
        hip = stride_env * _hip_swing(ph, stride_amp)
        knee = gain * lift * _swing_lift(ph)
        hip_offsets[side] = hip
        q[:, _J[f"{side}_hip_pitch"]] += hip - 0.5 * knee
        q[:, _J[f"{side}_knee"]] += knee
        # a foot is in stance outside its swings and in swings that lift nothing
        stance[:, k] = np.where(in_swing & (gain > 1e-9), 0.0, 1.0)
    # left single support is centred at left phase DUTY/2; the same roll on both hips
    # shifts the pelvis sideways towards the stance foot.
    centre = (0.5 * _DUTY - _LEFT_OFFSET) * _GAIT_PERIOD
    roll = -sway * sway_env * np.cos(2 * np.pi * (tc - centre) / _GAIT_PERIOD)
    for side in ("left", "right"):
        q[:, _J[f"{side}_hip_roll"]] += roll
    # arms swing against the leg of the same side
    q[:, _J["left_shoulder_pitch"]] -= arm * hip_offsets["left"]
    q[:, _J["right_shoulder_pitch"]] -= arm * hip_offsets["right"]
    _flat_feet(q)
    return q, stance


def _step_in_place() -> tuple[np.ndarray, np.ndarray]:
    """8 s: alternate foot lifts (knee +0.5 rad) at 1.2 s per cycle, pelvis sway ±0.06 rad roll."""
    return _gait(8.0, stride_amp=0.0, lift=0.5, sway=0.06, arm=0.0)


def _walk() -> tuple[np.ndarray, np.ndarray]:
    """12 s: forward walk at 0.4 m/s (1.2 s cycle, hip ±0.24 rad), same lift/sway as step_in_place."""
    return _gait(12.0, stride_amp=0.24, lift=0.5, sway=0.06, arm=1.0)


def _crouch() -> tuple[np.ndarray, np.ndarray]:
    """8 s: down over 2 s into a deep crouch (knee +1.1 rad, hip -0.8 rad: the torso leans
    0.25 rad forward, so the flat feet need 0.3 rad less ankle flexion than an upright
    squat of that depth), held 2 s with the arms reaching forward, back up over 2 s."""
    duration, depth, lean = 8.0, 0.55, 0.25
    t = _time(duration)
    s = _envelope(t, duration, 1.0, 2.0)
    q = _default(len(t))
    for side in ("left", "right"):
        q[:, _J[f"{side}_hip_pitch"]] -= (depth + lean) * s
        q[:, _J[f"{side}_knee"]] += 2 * depth * s
        q[:, _J[f"{side}_shoulder_pitch"]] -= 0.8 * s
    _flat_feet(q)
    return q, _both(len(t))


def _single_leg() -> tuple[np.ndarray, np.ndarray]:
    """10 s: weight onto the left foot (both hip rolls -0.17 rad shift the pelvis over it),
    the right foot lifted (knee +0.7 rad, 10 cm clear) for 2.2 s, back to both feet; then the mirror
    image on the right foot. Each side takes 4.5 s; the arms spread for balance."""
    duration, roll, lift = 10.0, 0.17, 0.7
    t = _time(duration)
    q = _default(len(t))
    stance = _both(len(t))
    for start, lifted_side, sign in ((0.5, "right", -1.0), (5.0, "left", 1.0)):  # left stance first, then right
        shift = _window(t, start, start + 4.5, 1.0)  # weight over the stance foot
        raise_ = _window(t, start + 1.0, start + 3.5, 0.5)  # the other foot in the air
        for side in ("left", "right"):
            q[:, _J[f"{side}_hip_roll"]] += sign * roll * shift
        q[:, _J[f"{lifted_side}_knee"]] += lift * raise_
        q[:, _J[f"{lifted_side}_hip_pitch"]] -= 0.5 * lift * raise_
        q[:, _J["left_shoulder_roll"]] += 0.3 * shift
        q[:, _J["right_shoulder_roll"]] -= 0.3 * shift
        stance[raise_ > 1e-9, 1 if lifted_side == "right" else 0] = 0.0
    _flat_feet(q)
    return q, stance


def _turn_in_place() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """10 s: step_in_place's gait turning left by 0.2 rad per cycle (1.4 rad, 80°, in all).

    The pelvis yaws only while the right foot swings (left single support), and the left
    hip yaw turns by the opposite angle, so the left stance foot keeps its heading; the
    swinging right foot turns with the pelvis. During the next left swing the left hip yaw
    returns to 0, turning that foot in the air; the last right swing does not turn, so the
    clip ends in the default pose. Turns happen over the middle 70 % of a swing, when the
    foot is clear of the floor. Returns the yaw too.
    """
    duration, per_cycle = 10.0, 0.2
    q, stance = _gait(duration, stride_amp=0.0, lift=0.5, sway=0.06, arm=0.0)
    tc = _time(duration) - 0.6

    def airborne_progress(offset):  # 0 -> 1 over the middle 70 % of a swing, when the foot is clear
        u = np.clip((_leg_phase(tc, offset) - _DUTY) / (1.0 - _DUTY), 0.0, 1.0)
        return np.clip((u - 0.15) / 0.7, 0.0, 1.0)

    u_right, u_left = airborne_progress(_RIGHT_OFFSET), airborne_progress(_LEFT_OFFSET)
    yaw = np.zeros(len(tc))
    hip_yaw = np.zeros(len(tc))
    turned = 0.0  # yaw at the start of the current right swing
    anchor = 0.0  # pelvis yaw when the left foot was last put down
    left_offset = 0.0  # left hip yaw when the left foot lifted off
    left_lifts = np.flatnonzero(np.diff((stance[:, 0] == 0.0).astype(int)) == 1) + 1
    last_left_lift = left_lifts[-1]  # no turn after it: its swing is the left hip yaw's last way back to 0
    for i in range(len(tc)):
        right_up, left_up = stance[i, 1] == 0.0 and i < last_left_lift, stance[i, 0] == 0.0
        if right_up:
            yaw[i] = turned + per_cycle * _smoothstep(u_right[i])
        else:
            if i > 0 and stance[i - 1, 1] == 0.0 and i <= last_left_lift:  # the right foot has just landed
                turned = yaw[i - 1]
            yaw[i] = turned
        if left_up:
            hip_yaw[i] = left_offset * (1.0 - _smoothstep(u_left[i]))
        else:
            if i > 0 and stance[i - 1, 0] == 0.0:  # the left foot has just landed
                anchor = yaw[i]
            hip_yaw[i] = -(yaw[i] - anchor)
            left_offset = hip_yaw[i]
    q[:, _J["left_hip_yaw"]] += hip_yaw
    return q, stance, yaw


_GENERATORS = {
    "stand": _stand,
    "squat": _squat,
    "arm_wave": _arm_wave,
    "step_in_place": _step_in_place,
    "walk": _walk,
    "crouch": _crouch,
    "single_leg": _single_leg,
    "turn_in_place": _turn_in_place,
}
assert tuple(_GENERATORS) == BUILTIN_CLIPS
