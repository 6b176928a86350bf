"""Compare the two collision sets of the G1 scene: speed and contact behaviour.

Run: ``python -m robodreamer.benchmarks.collision_bench``. For ``primitive`` and ``mesh``:

- physics rate (control steps/s, 4 substeps) through ``mujoco.rollout`` on all cores, 64
  worlds, from the knees-bent pose with random PD targets (the robot ends up thrashing on
  the floor), plus the same while standing still (targets = default pose, first 0.5 s);
- contacts and constraint rows standing in the default pose;
- whether self-collision is detected: the left elbow is driven into the torso (shoulder
  roll inwards) and we look for a robot-robot contact;
- how long the default pose stays upright with targets held at the default (no policy).
"""

from __future__ import annotations

import os
import time

import mujoco
import mujoco.rollout
import numpy as np

from robodreamer.assets import G1ModelConfig, load_g1_model
from robodreamer.assets import g1_constants as C


def _rate(model, init, ctrl, nthread):
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    with mujoco.rollout.Rollout(nthread=nthread) as r:
        r.rollout(model, datas, init, ctrl[:, :40])
        t0 = time.perf_counter()
        r.rollout(model, datas, init, ctrl)
        dt = time.perf_counter() - t0
    return init.shape[0] * ctrl.shape[1] / 4 / dt


def measure(collision: str, n: int = 64, steps: int = 100) -> dict:
    m = load_g1_model(G1ModelConfig(collision=collision))
    d = mujoco.MjData(m)
    key = m.key("knees_bent").id
    mujoco.mj_resetDataKeyframe(m, d, key)
    mujoco.mj_forward(m, d)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    s = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, s, spec)
    init = np.tile(s, (n, 1))
    rng = np.random.default_rng(0)
    rand = C.DEFAULT_JOINT_POS + C.ACTION_SCALE * rng.uniform(-1, 1, (n, steps, 29))
    rand = np.repeat(rand, 4, axis=1)
    still = np.tile(C.DEFAULT_JOINT_POS, (n, 4 * 25, 1))
    nthread = os.cpu_count() or 1
    rate_random = _rate(m, init, rand, nthread)
    rate_stand = _rate(m, init, still, nthread)

    # contacts / constraint rows standing: the keyframe's feet start above the floor, so settle
    # 0.2 s with PD held at the default pose first
    mujoco.mj_resetDataKeyframe(m, d, key)
    d.ctrl[:] = C.DEFAULT_JOINT_POS
    while d.time < 0.2:
        mujoco.mj_step(m, d)
    ncon, nefc = d.ncon, d.nefc

    # self-collision: left shoulder roll strongly inwards, elbow bent -> arm into torso
    mujoco.mj_resetDataKeyframe(m, d, key)
    d.qpos[7 + C.JOINT_NAMES.index("left_shoulder_roll_joint")] = -1.2
    d.qpos[7 + C.JOINT_NAMES.index("left_elbow_joint")] = 1.5
    mujoco.mj_forward(m, d)
    robot_pairs = [
        (m.body(m.geom_bodyid[c.geom1]).name, m.body(m.geom_bodyid[c.geom2]).name)
        for c in d.contact[: d.ncon]
        if m.geom_bodyid[c.geom1] != 0 and m.geom_bodyid[c.geom2] != 0
    ]

    # mean contacts / constraint rows over (at most) 2 s of random targets (one world, Python loop)
    mujoco.mj_resetDataKeyframe(m, d, key)
    cons, rows = [], []
    for t in range(min(100, steps)):
        d.ctrl[:] = rand[0, 4 * t]
        for _ in range(4):
            mujoco.mj_step(m, d)
        cons.append(d.ncon)
        rows.append(d.nefc)

    # time upright with PD held at the default pose
    mujoco.mj_resetDataKeyframe(m, d, key)
    mujoco.mj_forward(m, d)
    d.ctrl[:] = C.DEFAULT_JOINT_POS
    upright = 0.0
    while d.time < 10.0 and d.xpos[m.body("torso_link").id, 2] > 0.6:
        mujoco.mj_step(m, d)
        upright = d.time
    return {
        "collision": collision,
        "ngeom_colliding": int(sum(1 for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g])),
        "ncon_standing": int(ncon),
        "nefc_standing": int(nefc),
        "steps_per_s_random": rate_random,
        "ncon_random_mean": float(np.mean(cons)),
        "nefc_random_mean": float(np.mean(rows)),
        "steps_per_s_standing": rate_stand,
        "self_contacts_arm_in_torso": robot_pairs,
        "upright_s_default_targets": upright,
    }


def main() -> None:
    rows = [measure(c) for c in ("primitive", "mesh")]
    for r in rows:
        print(
            f"{r['collision']:9s} colliders {r['ngeom_colliding']:3d}  standing ncon {r['ncon_standing']:2d} "
            f"nefc {r['nefc_standing']:3d}  "
            f"rate standing {r['steps_per_s_standing']:6.0f}/s  random {r['steps_per_s_random']:6.0f}/s "
            f"(ncon {r['ncon_random_mean']:.1f}, nefc {r['nefc_random_mean']:.0f})  "
            f"upright (PD at default) {r['upright_s_default_targets']:.2f} s"
        )
        print(f"          self-contacts with the arm pushed into the torso: {r['self_contacts_arm_in_torso']}")
    standing = rows[0]["steps_per_s_standing"] / rows[1]["steps_per_s_standing"]
    random_ = rows[0]["steps_per_s_random"] / rows[1]["steps_per_s_random"]
    print(f"ratio primitive/mesh, standing: {standing:.2f}, random: {random_:.2f}")


if __name__ == "__main__":
    main()
