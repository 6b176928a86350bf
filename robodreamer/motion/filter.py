"""Physics-plausibility filter for reference clips (method §1, the paper's stability rule).

A frame is *stable* when the ground projection of the whole-body CoM is within
``eps_stab`` of the centre of pressure. Without contact forces the CoP is estimated
kinematically, and a frame must pass two checks:

1. **ZMP check**: the zero-moment point of the point-mass model,
   ``p_zmp = p_com_xy - z_com · a_xy / (g + a_z)`` (floor at z = 0, CoM acceleration by
   central differences on the clip's grid, second order at the ends, smoothed by a centred moving average), must be
   within ``eps_stab`` of the CoM projection, i.e. ``|p_com_xy - p_zmp| <= eps_stab``;
2. **support check**: the CoM projection must be within ``eps_stab`` of the support
   polygon, the convex hull (xy) of the foot capsule end points whose capsule surface is
   within ``contact_height`` of the floor. No foot point near the floor -> unstable.

A clip is kept iff its first and last frames are stable and its longest run of
consecutive unstable frames is shorter than ``max_unstable_run`` (100 frames = 2 s).

``python -m robodreamer.motion filter-table [FILES...]`` prints a markdown table of the
results (the built-in clips when no file is given).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robodreamer.motion.clip import MotionClip
from robodreamer.motion.kinematics import center_of_mass, foot_points

GRAVITY = 9.81  # m/s²


@dataclass
class FilterReport:
    """Result of :func:`motion_filter` for one clip of T frames.

    Attributes:
        stable: (T,) bool, frame passes both checks.
        longest_unstable_run: longest run of consecutive unstable frames.
        keep: whether the clip passes the filter.
        reason: "ok" or why the clip is rejected.
        zmp_offset: (T,) |p_com_xy - p_zmp|, m (inf when g + a_z <= 0).
        support_distance: (T,) distance of the CoM projection to the support polygon, m
            (0 inside; inf without foot contact).
        com_w: (T, 3) CoM trajectory, m.
        eps_stab: the threshold used, m.
    """

    stable: np.ndarray
    longest_unstable_run: int
    keep: bool
    reason: str
    zmp_offset: np.ndarray
    support_distance: np.ndarray
    com_w: np.ndarray
    eps_stab: float

    @property
    def stable_fraction(self) -> float:
        """Fraction of stable frames."""
        return float(self.stable.mean())


def motion_filter(
    clip: MotionClip,
    eps_stab: float = 0.1,
    contact_height: float = 0.03,
    max_unstable_run: int = 100,
    accel_smoothing: int = 5,
) -> FilterReport:
    """Judge a clip by the stability rule.

    Args:
        clip: the motion (any fps; velocities are re-derived from body positions).
        eps_stab: allowed CoM-projection to CoP distance, m.
        contact_height: a foot point supports the robot if its capsule surface is at most
            this high above z = 0, m.
        max_unstable_run: a clip is rejected when an unstable run reaches this many frames.
        accel_smoothing: width (frames) of the centred moving average on the CoM
            acceleration (1 = none); damps differentiation noise of 30 fps mocap
            that was linearly resampled to 50 Hz.

    Returns:
        :class:`FilterReport`.
    """
    dt = 1.0 / float(clip.fps)
    com = center_of_mass(clip.body_pos_w, clip.body_quat_w)
    # second-order accurate at the ends too: the first/last frames decide the verdict
    acc = np.gradient(np.gradient(com, dt, axis=0, edge_order=2), dt, axis=0, edge_order=2)
    acc = _moving_average(acc, accel_smoothing)
    denom = GRAVITY + acc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        shift = com[:, 2:3] * acc[:, :2] / denom[:, None]
    zmp_offset = np.where(denom > 1e-3, np.linalg.norm(shift, axis=1), np.inf)

    points, bottom = foot_points(clip.body_pos_w, clip.body_quat_w)
    support = support_distances(com[:, :2], points[..., :2], bottom <= contact_height)
    stable = (zmp_offset <= eps_stab) & (support <= eps_stab)
    run = longest_false_run(stable)
    if not stable[0]:
        keep, reason = False, "first frame unstable"
    elif not stable[-1]:
        keep, reason = False, "last frame unstable"
    elif run >= max_unstable_run:
        keep, reason = False, f"unstable run of {run} frames >= {max_unstable_run}"
    else:
        keep, reason = True, "ok"
    return FilterReport(stable, run, keep, reason, zmp_offset, support, com, float(eps_stab))


def longest_false_run(flags: np.ndarray) -> int:
    """Length of the longest run of consecutive False values in a 1-D bool array."""
    best = cur = 0
    for f in np.asarray(flags, dtype=bool):
        cur = 0 if f else cur + 1
        best = max(best, cur)
    return best


def _moving_average(x: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average along axis 0 (edge-replicated); width 1 returns x."""
    if width <= 1:
        return x
    pad = width // 2
    xp = np.concatenate((np.repeat(x[:1], pad, axis=0), x, np.repeat(x[-1:], width - 1 - pad, axis=0)))
    c = np.cumsum(np.concatenate((np.zeros_like(x[:1]), xp)), axis=0)
    return (c[width:] - c[:-width]) / width


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull (H, 2) of (P, 2) points (Andrew's monotone chain)."""
    pts = np.unique(np.asarray(points, dtype=np.float64), axis=0)
    if len(pts) <= 2:
        return pts

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 1e-12:
            lower.pop()
        lower.append(p)
    upper: list = []
    for p in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 1e-12:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def _distance_to_hull(p: np.ndarray, points: np.ndarray) -> float:
    """Distance from p (2,) to the convex hull of points (P, 2); 0 inside, inf if P = 0."""
    if len(points) == 0:
        return float("inf")
    hull = convex_hull(points)
    if len(hull) == 1:
        return float(np.linalg.norm(p - hull[0]))
    a, b = hull, np.roll(hull, -1, axis=0)
    if len(hull) >= 3:
        edge = b - a
        rel = p - a
        if np.all(edge[:, 0] * rel[:, 1] - edge[:, 1] * rel[:, 0] >= -1e-12):
            return 0.0
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0.0, 1.0)
    closest = a + t[:, None] * ab
    return float(np.min(np.linalg.norm(closest - p, axis=1)))


def support_distances(p: np.ndarray, points: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per-frame distance from p[k] (T, 2) to the convex hull of the valid points[k] (T, P, 2).

    Vectorised over frames (no hull is built): outside the hull, the nearest hull point lies
    on a hull edge, which is a segment between two of the points, and no segment between
    two points is nearer than the hull (it lies inside it), so the distance is the minimum
    over all point pairs (i <= j; i = j covers a single point) of the point-segment
    distance. Inside (distance 0) iff the directions from p to the points leave no angular
    gap wider than pi. Equal to :func:`_distance_to_hull` per frame; inf where no point is valid.
    """
    p = np.asarray(p, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    P = pts.shape[1]
    i, j = np.triu_indices(P)
    a, b = pts[:, i], pts[:, j]  # (T, pairs, 2)
    ab = b - a
    ap = p[:, None] - a
    t = np.clip(np.einsum("tkd,tkd->tk", ap, ab) / np.maximum(np.einsum("tkd,tkd->tk", ab, ab), 1e-18), 0.0, 1.0)
    dist = np.linalg.norm(ap - t[..., None] * ab, axis=-1)
    dist = np.where(valid[:, i] & valid[:, j], dist, np.inf).min(axis=1)
    # inside test: p lies in the hull iff the directions from p to the valid points leave no
    # angular gap wider than pi (a wider gap is a line through p with every point on one side)
    d = pts - p[:, None]
    ang = np.arctan2(d[..., 1], d[..., 0])
    first = np.argmax(valid, axis=1)
    ang = np.where(valid, ang, np.take_along_axis(ang, first[:, None], axis=1))  # invalid: repeat a valid one
    ang = np.sort(ang, axis=1)
    gaps = np.concatenate((np.diff(ang, axis=1), (ang[:, :1] + 2 * np.pi) - ang[:, -1:]), axis=1)
    inside = valid.any(axis=1) & (gaps.max(axis=1) <= np.pi + 1e-12)
    dist = np.where(inside, 0.0, dist)
    return dist


def filter_table(clips: list[MotionClip], eps_stab: float = 0.1) -> str:
    """Markdown table of :func:`motion_filter` results for the given clips."""
    lines = [
        "| clip | frames | stable frames | longest unstable run | max ZMP offset (m) | max support distance "
        "(m) | keep | reason |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for clip in clips:
        r = motion_filter(clip, eps_stab=eps_stab)
        lines.append(
            f"| {clip.name} | {clip.num_frames} | {100 * r.stable_fraction:.1f} % | {r.longest_unstable_run} | "
            f"{np.max(r.zmp_offset):.3f} | {np.max(r.support_distance):.3f} | {'yes' if r.keep else 'no'} | {r.reason} |"
        )
    return "\n".join(lines)
