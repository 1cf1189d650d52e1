"""``python -m sb3_gps.demo [train | plan]``: the two demos' command line (``train`` when none is named)."""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

from sb3_gps.demo.planning import run_planning_demo
from sb3_gps.demo.training import TrainingDemoSettings, run_training_demo, summary_lines

COMMANDS = ("train", "plan")


def _parser() -> argparse.ArgumentParser:
    defaults = TrainingDemoSettings()
    parser = argparse.ArgumentParser(prog="python -m sb3_gps.demo", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    train = sub.add_parser("train", help="train ConstrainedGPS and evaluate it from held-out seeds (default)")
    train.add_argument("--env", default=defaults.env_id)
    train.add_argument("--conditions", type=int, default=defaults.n_conditions)
    train.add_argument("--horizon", type=int, default=defaults.horizon)
    train.add_argument("--iterations", type=int, default=defaults.iterations)
    train.add_argument("--eval-episodes", type=int, default=len(defaults.eval_seeds))
    train.add_argument("--eval-steps", type=int, default=defaults.eval_steps)
    train.add_argument("--seed", type=int, default=defaults.seed)
    train.add_argument("--no-progress-bar", action="store_true")
    train.add_argument("--out", type=Path, default=Path("runs/demo"))
    plan = sub.add_parser("plan", help="plan one MPC + soft iLQG trajectory distribution and replay it")
    plan.add_argument("--env", default="Hopper-v5")
    plan.add_argument("--T", type=int, default=500)
    plan.add_argument("--out", type=Path, default=Path("runs/demo-plan"))
    return parser


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point.

    :param argv: arguments (defaults to ``sys.argv[1:]``); without a command, ``train`` runs.
    """
    import sys

    args_in = list(sys.argv[1:] if argv is None else argv)
    if not args_in or args_in[0] not in (*COMMANDS, "-h", "--help"):
        args_in.insert(0, "train")
    args = _parser().parse_args(args_in)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.command == "train":
        first_eval = TrainingDemoSettings().eval_seeds[0]
        settings = TrainingDemoSettings(
            env_id=args.env,
            n_conditions=args.conditions,
            horizon=args.horizon,
            iterations=args.iterations,
            eval_seeds=tuple(range(first_eval, first_eval + args.eval_episodes)),
            eval_steps=args.eval_steps,
            seed=args.seed,
            progress_bar=not args.no_progress_bar,
        )
        record = run_training_demo(settings, args.out)
        print("\n" + "\n".join(summary_lines(record, args.out)))
        return
    s = run_planning_demo(args.env, args.T, args.out)
    ok = s["healthy_steps"] == args.T
    print(
        f"\n{args.env}, T={args.T}, from the env's initial state:\n"
        f"  cost: MPC {s['mpc_cost']:.2f} -> soft iLQG {s['refined_cost']:.2f}\n"
        f"  mean forward velocity {s['mean_x_velocity']:.3f} m/s, stock return {s['stock_return']:.1f}\n"
        f"  env health checks: {int(s['healthy_steps'])}/{args.T} steps healthy ({'PASS' if ok else 'FAIL'})\n"
        f"  wall time: MPC {s['mpc_seconds']:.1f} s, soft iLQG {s['refine_seconds']:.1f} s, "
        f"total {s['wall_seconds']:.1f} s\n"
        f"  replay through env.step matches the planned states to {s['max_replay_state_error']:.1e}\n"
        f"  TensorBoard logs, trajectory.png and trajectory.gif in {args.out}/"
    )
