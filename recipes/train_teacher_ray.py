"""Recipe: stage I (PPO + consistency teacher) with Ray collection (TorchRL's RayCollector).

    python recipes/train_teacher_ray.py [--preset cpu|paper|smoke] [--workers 2] [--address HOST:PORT]
                                        [--run-dir runs/teacher_ray] [--resume]

The learner (PPO update) runs in this process; ``--workers`` remote collectors each simulate
``num_envs / workers`` worlds and receive the new weights after every update. Without
``--address`` (and without ``$RAY_ADDRESS``) a local Ray cluster is started on this machine
(loopback only, one CPU per worker). Equivalent to ``robodreamer train-teacher --set
collector='ray' num_workers=N [ray_address='HOST:PORT']``. docs/scale_out.md: an existing
cluster, SLURM.
"""

import argparse

from robodreamer.training.config import preset
from robodreamer.training.teacher import train_teacher

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="cpu", choices=["cpu", "paper", "smoke"])
    ap.add_argument("--workers", type=int, default=2, help="remote collectors (num_envs must divide by it)")
    ap.add_argument("--address", default=None, help="Ray cluster address (default: $RAY_ADDRESS, else a local cluster)")
    ap.add_argument("--run-dir", default="runs/teacher_ray")
    ap.add_argument("--resume", action="store_true")
    args = ap.parse_args()
    # remote workers cannot switch the env mid-run: randomised, with every termination, from the start
    cfg = preset(
        "teacher",
        args.preset,
        collector="ray",
        num_workers=args.workers,
        ray_address=args.address,
        dr_start=0.0,
        easy_fraction=0.0,
    )
    # Edit here, e.g.: cfg.num_envs = 256; cfg.num_threads = 4  (physics threads = CPUs reserved per worker)
    print(train_teacher(cfg, args.run_dir, resume=args.resume))
