"""The ``robodreamer`` command: one entry point, one subcommand per job.

    robodreamer rollout [--clip NAME] [--policy pd_replay|zero] ...   # env rollout + tracking metrics
    robodreamer convert-motion IN OUT [--input-fps F]                  # CSV / npz -> canonical npz
    robodreamer inspect-motion FILE_OR_BUILTIN                          # fps, ranges, motion filter
    robodreamer benchmark env [--json PATH]                             # env vs physics ceiling
    robodreamer benchmark policy [--json PATH] [--quick]                # backbone latency table
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def _cmd_rollout(args: argparse.Namespace) -> int:
    from robodreamer.envs import G1TrackingConfig, G1TrackingEnv
    from robodreamer.evaluation import evaluate_policy
    from robodreamer.modules.baseline_policies import PDReplayPolicy, ZeroPolicy
    from robodreamer.motion import DEFAULT_CLIP

    clip = args.clip or DEFAULT_CLIP
    policies = {"pd_replay": PDReplayPolicy, "zero": ZeroPolicy}
    names = list(policies) if args.policy == "all" else [args.policy]
    print(f"G1 tracking rollout: clip '{clip}', {args.num_envs} envs x 1 episode (<= {args.seconds:.0f} s), evaluation preset")
    results = {}
    for name in names:
        cfg = G1TrackingConfig.evaluation(num_envs=args.num_envs, seed=args.seed)
        cfg.terminations.episode_length_s = args.seconds
        env = G1TrackingEnv(cfg, clip)
        t0 = time.perf_counter()
        stats = evaluate_policy(env, policies[name](), progress=args.verbose)
        wall = time.perf_counter() - t0
        env.close()
        rep = stats.to_report()
        rep["wall_clock_s"] = wall
        results[name] = rep
        print(
            f"  {name:10s} success {rep['success_rate']:.2f}  episode length {rep['episode_length']:6.1f} steps  "
            f"E_mpkpe {rep['mpkpe_mm']:7.1f} mm  E_mpjpe {rep['mpjpe']:6.1f}  E_vel {rep['vel']:.3f} m/s  "
            f"E_yaw-vel {rep['yaw_vel']:.3f} rad/s  ({wall:.1f} s)"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"clip": clip, "results": results}, f, indent=2)
        print(f"wrote {args.json}")
    return 0


def _cmd_benchmark(args: argparse.Namespace) -> int:
    if args.what == "env":
        from robodreamer.benchmarks.env_bench import run

        run(num_envs=args.num_envs, steps=args.steps, repeats=args.repeats, motion=args.clip, json_path=args.json)
    else:
        from robodreamer.benchmarks.policy_bench import run

        run(json_path=args.json, quick=args.quick)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="robodreamer", description="RoboDreamer: robust humanoid motion tracking (TorchRL + MuJoCo).")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("rollout", help="roll a reference policy on a built-in clip and print tracking metrics")
    p.add_argument("--clip", default=None, help="built-in clip name or motion file (default: the built-in default clip)")
    p.add_argument("--policy", default="all", choices=["all", "pd_replay", "zero"])
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--seconds", type=float, default=10.0, help="episode length (s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--verbose", action="store_true")
    p.set_defaults(func=_cmd_rollout)

    from robodreamer.motion.cli import add_commands as add_motion_commands

    add_motion_commands(sub)

    p = sub.add_parser("benchmark", help="speed benchmarks (print numbers and ratios against a same-run baseline)")
    p.add_argument("what", choices=["env", "policy"])
    p.add_argument("--json", default=None, help="write the records here")
    p.add_argument("--num-envs", type=int, default=64, help="env: number of worlds")
    p.add_argument("--steps", type=int, default=200, help="env: control steps per repeat")
    p.add_argument("--repeats", type=int, default=3, help="env: repeats (median reported)")
    p.add_argument("--clip", default=None, help="env: motion clip")
    p.add_argument("--quick", action="store_true", help="policy: small batches (smoke test)")
    p.set_defaults(func=_cmd_benchmark)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:  # clear one-line errors for bad input
        print(f"robodreamer {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
