"""The driving experiment's driver: :func:`run` (the steps of the package docstring), its options and command.

It puts the pieces together, per style: demos (:mod:`~sb3_gps.bench.ioc_driving.demos`), the linear and GP
learners (:mod:`.learners`), the GP noise's cross-validation (:mod:`.cross_validation`), the holdout paths, then
the checks and tables (:mod:`.results`) and the figures (:mod:`.figures`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_gps.bench.ioc_driving.cross_validation import CV_BASES, GP_NOISE_CANDIDATES, GP_NOISE_FOLDS, select_gp_noise
from sb3_gps.bench.ioc_driving.demos import get_demos
from sb3_gps.bench.ioc_driving.figures import plot_cost_maps, require_bench_extra, write_gif
from sb3_gps.bench.ioc_driving.learners import (
    GP_INDUCING,
    GP_MAX_ITER,
    GP_MAX_RESTARTS,
    GP_MAX_ROUNDS,
    GP_NOISE,
    GP_REG_INIT_WARM,
    GP_REG_TOL,
    MODELS,
    LinearBase,
    make_learner,
    per_step_cost_scale,
)
from sb3_gps.bench.ioc_driving.results import MODEL_LABELS, report, report_only
from sb3_gps.bench.processes import Workers
from sb3_gps.costs.base import Array, Cost
from sb3_gps.envs.driving import (
    STYLES,
    DrivingDynamics,
    PathSearch,
    PathStats,
    Scenario,
    check_style,
    path_stats,
    plan_path,
    sample_initial_states,
)
from sb3_gps.ioc import IOCOptimizationError
from sb3_gps.ioc.gp import DEFAULT_INDUCING_SELECTION, INDUCING_SELECTIONS

logger = logging.getLogger(__name__)

DEFAULT_OUT = Path("benchmarks/results/ioc/driving")


def run(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    """The experiment (the package docstring, :mod:`sb3_gps.bench.ioc_driving`).

    :param args: parsed options (:func:`build_parser`).
    :return: the results dict written to ``results.json`` and the table written to ``table.md``.
    :raises ValueError: on an unknown style, before anything is written.
    :raises ModuleNotFoundError: without the ``bench`` extra's plotting packages, before anything is written.
    """
    styles = [check_style(s) for s in args.styles]  # before anything is written
    require_bench_extra(gif=not args.no_gif)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    scenario = Scenario.from_seed(args.scenario_seed)
    dyn = DrivingDynamics()
    T = args.horizon
    rng = np.random.default_rng([args.seed, 0])
    x_train = sample_initial_states(scenario, rng, args.n_train)
    x_hold = sample_initial_states(scenario, rng, args.n_holdout)
    stats: dict[str, dict[str, PathStats]] = {}
    learned: dict[str, dict[str, Cost]] = {m: {} for m in args.models}
    paths: dict[str, dict[str, list[tuple[Array, Array]]]] = {}
    results: dict[str, Any] = {
        "settings": {
            "scenario_seed": args.scenario_seed,
            "seed": args.seed,
            "n_train": args.n_train,
            "n_holdout": args.n_holdout,
            "horizon_steps": T,
            "dt": dyn.dt,
            "action_noise": args.noise,
            "jobs": args.jobs,
            "path_search": dataclasses.asdict(PathSearch()),
            "nonnegative_weights": "the off-road feature's, in both cost models (off_road_weights)",
            "models": list(args.models),
            "gp": {
                "form": (
                    "residual: GP over the state features plus all features linear, "
                    "the linear part fixed at the linear IOC's weights"
                ),
                "max_inducing": GP_INDUCING if not args.quick else 20,
                "inducing_selection": args.gp_inducing,
                "max_iter": GP_MAX_ITER if not args.quick else 30,
                "max_restarts": GP_MAX_RESTARTS,
                "reg_init_warm": GP_REG_INIT_WARM,
                "input_noise_candidates": list(args.gp_noise),
                "input_noise_units": "variance of each GP input over the inducing points",
                "input_noise_selection": (
                    f"{args.cv_folds}-fold cross-validation on the training demos: the lowest largest "
                    "Table 4.1 error as a fraction of its tolerance"
                ),
                "input_noise_selection_base": args.cv_base,
                "output_scale": "std of the linear cost per training demo step",
                "reg_tol": GP_REG_TOL,
                "max_rounds": GP_MAX_ROUNDS,
            },
        },
        "styles": {},
    }
    # Independent fits and plans run in --jobs processes; the results do not depend on how many.
    with Workers(args.jobs) as workers:
        for style in styles:
            # The noise seeds follow the style, not its place in --styles, so that a run of some styles drives
            # (and reads back from the cache) the same demos as a run of all.
            k = STYLES.index(style)
            train, hold = workers.map(
                get_demos,
                [style] * 2,
                [scenario] * 2,
                [x_train, x_hold],
                [T] * 2,
                [1000 + k, 2000 + k],
                [out / "demos" / f"{style}_train.npz", out / "demos" / f"{style}_holdout.npz"],
                [args.noise] * 2,
            )
            stats[style] = {"holdout": path_stats(hold.pairs(), scenario, dyn.dt)}
            paths[style] = {}
            entry: dict[str, Any] = {"holdout": stats[style]["holdout"].as_dict(), "models": {}}
            logger.info("%s holdout: %s", style, stats[style]["holdout"])
            # The linear fit first: its weights warm-start the GP's linear part (make_learner), and it is
            # fitted for that even when only the GP is asked for.
            warm: Array | None = None
            warm_s, warm_scale = 0.0, 1.0
            order = ["linear"] if "gp" in args.models else []
            order += [m for m in args.models if m not in order]
            for model in order:
                gp = model == "gp"
                noise, select_s = GP_NOISE, 0.0
                selection: list[dict[str, Any]] = []
                if gp:
                    start = time.perf_counter()
                    # The linear fit came first (order); if it failed, the folds refit their own bases.
                    noise, selection = select_gp_noise(
                        style,
                        train.pairs(),
                        scenario,
                        dyn,
                        args.gp_noise,
                        args.cv_folds,
                        args.quick,
                        base=LinearBase(warm, warm_scale) if args.cv_base == "training" and warm is not None else None,
                        inducing_selection=args.gp_inducing,
                        workers=workers,
                    )
                    select_s = time.perf_counter() - start
                    logger.info("%s GP: s2 = %g chosen in %.0fs", style, noise, select_s)
                ioc = make_learner(
                    model,
                    dyn,
                    scenario,
                    args.quick,
                    warm_start=warm if gp else None,
                    output_scale=warm_scale,
                    gp_noise=noise,
                    inducing_selection=args.gp_inducing,
                )
                start = time.perf_counter()
                try:
                    cost = ioc.fit(train.pairs())
                except IOCOptimizationError as exc:  # recorded, and the other fits still run
                    logger.warning("%s %s: IOC failed: %s", style, model, exc)
                    entry["models"][model] = {"error": str(exc)}
                    continue
                fit_s = time.perf_counter() - start
                if model == "linear":
                    assert ioc.result_ is not None
                    warm, warm_s = ioc.result_.weights.copy(), fit_s
                    warm_scale = per_step_cost_scale(cost, train.pairs())
                    if model not in args.models:
                        continue
                start = time.perf_counter()
                n = len(x_hold)
                planned = workers.map(plan_path, [dyn] * n, [cost] * n, [scenario] * n, list(x_hold), [T] * n)
                plan_s = time.perf_counter() - start
                learned[model][style] = cost
                paths[style][model] = [(p.X, p.U) for p in planned]
                stats[style][model] = path_stats(paths[style][model], scenario, dyn.dt)
                res = ioc.result_
                assert res is not None
                entry["models"][model] = {
                    "stats": stats[style][model].as_dict(),
                    "fit_seconds": fit_s,
                    "plan_seconds": plan_s,
                    "log_likelihood": res.log_likelihood,
                    "al_rounds": len(res.rounds),
                    "evaluations": int(sum(r.evaluations for r in res.rounds)),
                    "linear_weights": dict(zip(res.labels, res.weights.tolist(), strict=True)),
                }
                if res.gp is not None:
                    entry["models"][model]["gp_lambda"] = res.gp.lam.tolist()
                    entry["models"][model]["gp_y_range"] = [float(res.gp.y.min()), float(res.gp.y.max())]
                    entry["models"][model]["warm_start"] = "linear" if warm is not None else "ones"
                    entry["models"][model]["warm_start_fit_seconds"] = warm_s
                    entry["models"][model]["gp_output_scale"] = warm_scale
                    entry["models"][model]["gp_beta"] = res.gp.beta
                    entry["models"][model]["gp_input_noise"] = noise
                    entry["models"][model]["gp_input_noise_selection"] = selection
                    entry["models"][model]["gp_input_noise_selection_seconds"] = select_s
                logger.info("%s %s: %s (fit %.0fs, plan %.0fs)", style, model, stats[style][model], fit_s, plan_s)
            results["styles"][style] = entry
    table = report(results, stats, styles, list(args.models), out)
    # Fig. 4.7 maps around one car in the middle lane at t = 6.5 s, ego at each style's holdout speed.
    speeds = {s: stats[s]["holdout"].speed_kmh / 3.6 for s in styles}
    mid = [j for j, c in enumerate(scenario.cars) if c.lane == scenario.n_lanes // 2]
    car = mid[len(mid) // 2] if mid else 0
    for model in args.models:
        if set(learned[model]) != set(styles):
            continue
        plot_cost_maps(
            learned[model],
            scenario,
            speeds,
            6.5,
            car,
            out / f"fig47_{model}.png",
            f"Fig. 4.7: costs {MODEL_LABELS[model]} around a car (white boxes: cars at t = 6.5 s)",
        )
    if not args.no_gif:
        for style in styles:
            shown = next((m for m in ("gp", "linear") if m in paths[style]), None)
            if shown is None:
                continue
            write_gif(scenario, paths[style][shown][0][0], out / f"{style}.gif")
    return results, table


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    """The options of the driving experiment.

    :param parser: a (sub)parser to add them to; ``None`` makes a new one.
    :return: the parser.
    """
    # Described by the package's docstring, as the bench CLI's subcommand is (sb3_gps.bench.cli); the package is
    # in sys.modules whenever this module is, so this imports nothing.
    description = sys.modules[__name__.rpartition(".")[0]].__doc__
    p = parser if parser is not None else argparse.ArgumentParser(description=description)
    p.add_argument("--styles", nargs="+", default=list(STYLES), help="driving styles")
    p.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS), help="cost models")
    p.add_argument("--n-train", type=int, default=16, help="training examples per style")
    p.add_argument("--n-holdout", type=int, default=16, help="holdout examples per style")
    p.add_argument("--horizon", type=int, default=130, help="steps per example (0.1 s each)")
    p.add_argument("--noise", type=float, default=0.03, help="demonstrators' action noise")
    p.add_argument("--scenario-seed", type=int, default=0, help="seed of the traffic")
    p.add_argument("--seed", type=int, default=0, help="seed of the starts")
    p.add_argument(
        "--gp-noise",
        nargs="+",
        type=float,
        default=list(GP_NOISE_CANDIDATES),
        metavar="S2",
        help="candidate GP input noises, relative to each input's variance; several are chosen between by "
        "cross-validation on the training demos",
    )
    p.add_argument("--cv-folds", type=int, default=GP_NOISE_FOLDS, help="folds of that cross-validation")
    p.add_argument(
        "--cv-base",
        choices=CV_BASES,
        default=CV_BASES[0],
        help="linear base of the folds' GPs: refitted to each fold's demos, or the linear IOC of all training demos",
    )
    p.add_argument(
        "--gp-inducing",
        choices=INDUCING_SELECTIONS,
        default=DEFAULT_INDUCING_SELECTION,
        help="GP inducing points: evenly spaced in time, or farthest-point sampling in the GP inputs",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="processes for the independent fits and plans (demo sets, cross-validation folds and candidates, "
        "holdout paths), each single-threaded; the results do not depend on it",
    )
    p.add_argument("--no-gif", action="store_true", help="skip the GIFs")
    p.add_argument("--quick", action="store_true", help="smoke-test IOC settings (not for results)")
    p.add_argument(
        "--report-only", action="store_true", help="redo the checks and tables from --out's results.json (no fits)"
    )
    p.add_argument(
        "--out",
        type=Path,
        default=DEFAULT_OUT,
        help=f"output folder, relative to the working directory (default {DEFAULT_OUT})",
    )
    return p


def execute(args: argparse.Namespace) -> dict[str, Any]:
    """The command: check the options, run the experiment (or only its report) and print the table.

    Shared by :func:`main` and ``sb3-gps-bench ioc-driving`` (:mod:`sb3_gps.bench.cli`), which parse the same
    options (:func:`build_parser`) and set up logging themselves.

    :param args: parsed options (:func:`build_parser`).
    :return: the results (``results.json``).
    :raises SystemExit: on a non-positive size, a GP noise that is not positive and finite, several GP noises
        without 2 folds, or ``--report-only`` without an earlier run's ``results.json``.
    """
    if min(args.n_train, args.n_holdout, args.horizon, args.jobs) < 1:
        raise SystemExit("--n-train, --n-holdout, --horizon and --jobs must be positive")
    if not all(np.isfinite(s2) and s2 > 0.0 for s2 in args.gp_noise):
        raise SystemExit(f"--gp-noise values must be positive and finite, got {args.gp_noise}")
    if len(args.gp_noise) > 1 and min(args.cv_folds, args.n_train) < 2:
        raise SystemExit("choosing between several --gp-noise values needs --cv-folds and --n-train of at least 2")
    if args.report_only:
        table = report_only(args.out)
        results: dict[str, Any] = json.loads((args.out / "results.json").read_text())
    else:
        results, table = run(args)
    sys.stdout.write(table + "\n")  # the command's output, as the bench CLI's tables
    return results


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run from the command line.

    :param argv: arguments (``None``: ``sys.argv``).
    :return: the results.
    """
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    return execute(args)
