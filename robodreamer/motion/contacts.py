"""Contacts a reference clip asks for: how deep the G1's own collision geometry interpenetrates,
and the floor, when the robot is put exactly on each frame.

A retargeted clip made for another body can ask for poses our collision set cannot reach: the
real walks of the development set swing the wrists 20-50 mm into the hip capsules in most
frames. The simulator then pushes the arms out at every reset and whenever the policy follows
the reference there. :func:`reference_penetration` measures it (``robodreamer inspect-motion``
prints it), so a user sees what the data asks before training on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from robodreamer.motion.clip import MotionClip
from robodreamer.motion.kinematics import fk_model


@dataclass
class PenetrationReport:
    """Interpenetration of a clip's frames on the G1 collision set (m; 0 where nothing touches).

    Attributes:
        self_depth: (T,) deepest robot-robot penetration per frame.
        floor_depth: (T,) deepest robot-floor penetration per frame.
        worst_pair: the two bodies of the deepest robot-robot penetration over the clip ("" if none).
    """

    self_depth: np.ndarray
    floor_depth: np.ndarray
    worst_pair: str

    def summary(self, threshold: float = 0.005) -> str:
        """One line: the deepest self / floor penetration and the share of frames beyond ``threshold``."""

        def part(depth: np.ndarray) -> str:
            share = 100.0 * float(np.mean(depth > threshold))
            return f"up to {1000 * depth.max():.0f} mm ({share:.0f} % of frames > {1000 * threshold:.0f} mm)"

        pair = f", deepest {self.worst_pair}" if self.worst_pair else ""
        return (
            f"penetration on the G1 collision set: self {part(self.self_depth)}{pair}; floor {part(self.floor_depth)}"
        )


def reference_penetration(clip: MotionClip) -> PenetrationReport:
    """Put the G1 on every frame of ``clip`` (root pose and joints) and read MuJoCo's contacts."""
    model, data = fk_model()
    qpos = clip.qpos()
    self_depth = np.zeros(len(qpos))
    floor_depth = np.zeros(len(qpos))
    worst, worst_pair = 0.0, ""
    for t, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        for i in range(data.ncon):
            con = data.contact[i]
            depth = -float(con.dist)
            if depth <= 0:
                continue
            b1, b2 = model.geom_bodyid[con.geom1], model.geom_bodyid[con.geom2]
            if b1 == 0 or b2 == 0:  # the world body: the floor
                floor_depth[t] = max(floor_depth[t], depth)
                continue
            self_depth[t] = max(self_depth[t], depth)
            if depth > worst:
                worst, worst_pair = depth, f"{model.body(b1).name}-{model.body(b2).name}"
    return PenetrationReport(self_depth, floor_depth, worst_pair)
