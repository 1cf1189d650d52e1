"""The ``sb3-gps-bench`` command (also ``python -m sb3_gps.bench``): ``list``, ``run``, ``report`` and ``ioc-driving``.

``run`` and ``report`` are the GPS-vs-baselines suites; ``ioc-driving`` is the local IOC highway driving
experiment of thesis §4.6.4 (Table 4.1, Fig. 4.7; :mod:`sb3_gps.bench.ioc_driving`, ``ioc-driving -h``).

Examples::

    sb3-gps-bench list
    sb3-gps-bench run smoke --out runs/bench
    sb3-gps-bench run vs-ppo --envs Swimmer-v5 --algos cgps ppo --seeds 2 --budget-minutes 45 --jobs 2
    sb3-gps-bench run vs-ppo --executor ray          # on the Ray cluster this machine is part of
    sb3-gps-bench run vs-ppo-long --out runs/bench   # 3 x 3 hours; the same command continues it after a kill
    sb3-gps-bench report runs/bench
    sb3-gps-bench ioc-driving --models gp linear --out runs/ioc-driving
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from sb3_gps.bench import ioc_driving
from sb3_gps.bench.config import Budget, RunSpec
from sb3_gps.bench.registry import ALGORITHMS, SUITES

logger = logging.getLogger(__name__)

IOC_DRIVING_HELP = "local IOC of three highway driving styles (thesis §4.6.4): Table 4.1, Fig. 4.7 and GIFs"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sb3-gps-bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="the suites, envs and algorithms")
    r = sub.add_parser(
        "run",
        help="run a suite (finished runs are skipped and a PPO, A2C, SAC or mpcgps run interrupted half way "
        "continues from its checkpoint: an interrupted suite resumes)",
    )
    r.add_argument("suite", choices=sorted(SUITES))
    r.add_argument("--envs", nargs="+", default=None, help="env ids (default: the suite's)")
    r.add_argument("--algos", nargs="+", default=None, help="algorithms (default: the suite's)")
    r.add_argument("--seeds", type=int, default=None, help="number of seeds 0..N-1 (default: the suite's)")
    r.add_argument(
        "--hidden", type=int, nargs="+", default=None, help="hidden-unit sweep points (default: the suite's sweep)"
    )
    b = r.add_mutually_exclusive_group()
    b.add_argument("--budget-minutes", type=float, default=None, help="wall-clock budget per run")
    b.add_argument(
        "--budget-steps",
        type=int,
        default=None,
        help="simulated-step budget per run (GPS: all simulated steps; SB3 baselines: env steps)",
    )
    r.add_argument("--jobs", type=int, default=1, help="runs in parallel processes (spawned, single-threaded)")
    r.add_argument("--out", type=Path, default=Path("runs/bench"), help="output directory (default runs/bench)")
    r.add_argument("--executor", choices=("local", "ray"), default="local")
    r.add_argument("--ray-address", default="auto", help="with --executor ray: the cluster ('local': start one)")
    r.add_argument(
        "--train-on-gps-cost",
        action="store_true",
        help="train the SB3 baselines on -(GPS cost), not the stock reward (runs: ALGO-gpscost; GPS: no effect)",
    )
    r.add_argument(
        "--train-gps-on-stock-cost",
        action="store_true",
        help="train the GPS runs on minus the stock reward, not their default cost (runs: ALGO-stockcost; SB3: "
        "no effect)",
    )
    r.add_argument("--no-progress", action="store_true", help="no progress bars")
    r.add_argument(
        "--no-plan-cache",
        action="store_true",
        help="plan every GPS run's initial distributions itself (default: share them via OUT/plan_cache)",
    )
    r.add_argument(
        "--checkpoint-minutes",
        type=float,
        default=10.0,
        help="least training minutes between two checkpoints of a PPO, A2C or SAC run (mpcgps: every "
        "iteration); 0: no checkpoints, an interrupted run starts again (default 10)",
    )
    rep = sub.add_parser("report", help="table, CSV/JSON summaries and figures from finished runs")
    rep.add_argument("dir", type=Path)
    rep.add_argument("--to", type=Path, default=None, help="output folder (default DIR/report)")
    # The experiment's own option list, so that the CLI and benchmarks/ioc_driving.py cannot drift apart.
    ioc_driving.build_parser(
        sub.add_parser(
            "ioc-driving",
            help=IOC_DRIVING_HELP,
            description=ioc_driving.__doc__,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
    )
    return p


def _write(msg: str) -> None:
    from tqdm.auto import tqdm

    tqdm.write(msg)


def cmd_list() -> int:
    """Print the suites and algorithms."""
    _write("Suites:")
    for s in SUITES.values():
        budget = s.budget
        _write(f"  {s.name:<12} {s.description}")
        _write(
            f"  {'':<12} envs: {', '.join(s.envs)}; algos: {', '.join(s.algos)}; seeds: {s.seeds}; "
            f"budget: wall {budget.wall_minutes} min, sim steps {budget.sim_steps}, "
            f"iterations {budget.max_iterations}"
            + (f"; hidden units swept over {', '.join(map(str, s.hidden_sweep))}" if s.hidden_sweep else "")
        )
        if s.per_env:
            # The per-env departures (episode lengths, mostly), so that a listed suite says what its runs get.
            own = [
                f"{e.env_id} GPS horizon {s.gps_for(e.env_id).horizon}, "
                f"evaluated over {s.evaluation_for(e.env_id).max_steps} steps"
                for e in s.per_env
            ]
            _write(f"  {'':<12} per env: {'; '.join(own)}")
    _write("Algorithms:")
    for a in ALGORITHMS.values():
        _write(f"  {a.name:<12} [{a.family}] {a.description}")
    envs = sorted({e for s in SUITES.values() for e in s.envs})
    _write(f"Envs: {', '.join(envs)}")
    _write("Experiments:")
    _write(f"  {'ioc-driving':<12} {IOC_DRIVING_HELP} (sb3-gps-bench ioc-driving -h)")
    return 0


def _budget(args: argparse.Namespace, default: Budget) -> Budget | None:
    if args.budget_minutes is not None:
        return Budget(wall_minutes=args.budget_minutes, max_iterations=default.max_iterations)
    if args.budget_steps is not None:
        return Budget(wall_minutes=None, sim_steps=args.budget_steps, max_iterations=default.max_iterations)
    return None


def cmd_run(args: argparse.Namespace) -> int:
    """Run (or resume) a suite; see :func:`main`."""
    from tqdm.auto import tqdm

    from sb3_gps.bench.checkpoint import CHECKPOINT_FILE
    from sb3_gps.bench.runner import load_result, plan_runs, run_local

    suite = SUITES[args.suite]
    if args.hidden:
        suite = replace(suite, hidden_sweep=tuple(args.hidden))
    progress = not args.no_progress
    specs = plan_runs(
        suite,
        args.out,
        envs=args.envs,
        algos=args.algos,
        seeds=args.seeds,
        budget=_budget(args, suite.budget),
        train_on_gps_cost=args.train_on_gps_cost,
        train_gps_on_stock_cost=args.train_gps_on_stock_cost,
        progress=progress and args.jobs == 1 and args.executor == "local",
        plan_cache=not args.no_plan_cache,
        checkpoint_every_seconds=60.0 * args.checkpoint_minutes if args.checkpoint_minutes > 0 else None,
    )
    finished = sum(load_result(s) is not None for s in specs)
    checkpointed = sum(load_result(s) is None and (s.run_dir / CHECKPOINT_FILE).is_file() for s in specs)
    resuming = f", {checkpointed} to continue from a checkpoint" if checkpointed else ""
    _write(f"{suite.name}: {len(specs)} runs, {finished} finished earlier{resuming}, writing to {args.out}")
    bar = tqdm(total=len(specs), desc=f"{suite.name} runs", position=0, disable=not progress, initial=0)

    def on_result(spec: RunSpec, result: dict[str, Any]) -> None:
        f = result["final"]
        state = "done earlier" if result.get("skipped") else f"{result['train_wall_s']:.0f} s"
        _write(
            f"{spec.key}: return {f['ret']:.2f}, cost {f['cost']:.4g}, fall rate {f['fall_rate']:.2f}, "
            f"velocity {f['velocity']:.3f} ({state}, stopped by {result['stopped_by']})"
        )
        bar.update(1)

    try:
        if args.executor == "ray":
            from sb3_gps.bench.ray_executor import run_ray

            address = None if args.ray_address == "local" else args.ray_address
            run_ray(specs, address=address, num_cpus=args.jobs if address is None else None, on_result=on_result)
        else:
            run_local(specs, jobs=args.jobs, on_result=on_result)
    finally:
        bar.close()
    _write(f"all {len(specs)} runs finished; `sb3-gps-bench report {args.out}` writes the table and figures")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """Write the report of a benchmark directory; see :func:`main`."""
    from sb3_gps.bench.report import write_report

    written = write_report(args.dir, args.to)
    for name, path in written.items():
        _write(f"{name}: {path}")
    _write((Path(written["report.md"])).read_text())
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``sb3-gps-bench``.

    :param argv: arguments (default ``sys.argv[1:]``).
    :return: the exit status.
    """
    args = _parser().parse_args(argv)
    if not logging.getLogger().handlers:
        # ioc-driving reports its progress (demos, fits, plans; minutes each) at INFO, as its script does.
        level = logging.INFO if args.command == "ioc-driving" else logging.WARNING
        logging.basicConfig(level=level, format="%(asctime)s %(name)s: %(message)s")
    if args.command == "list":
        return cmd_list()
    if args.command == "run":
        return cmd_run(args)
    if args.command == "ioc-driving":
        ioc_driving.execute(args)
        return 0
    return cmd_report(args)


if __name__ == "__main__":
    sys.exit(main())
