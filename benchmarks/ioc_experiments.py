"""The local IOC experiments of thesis §4.6 (Figures 4.4-4.6): cost loss of learned costs vs examples and links.

Subcommands (each writes ``runs.csv``, PNG plots and ``summary.md`` into ``--out``, default
``benchmarks/results/ioc/<subcommand>/``, and prints the markdown table of means to stdout):

* ``fig44``: planar navigation, globally vs locally optimal examples, cost loss vs number of examples for
  linear and GP local IOC, MaxEnt IRL and OptV (Figure 4.4).
* ``fig45``: the 2-link arm with the 5x5 end-effector Gaussian grid vs the end-effector position features,
  linear and GP local IOC (plus MaxEnt and OptV on the grid features), globally optimal examples (Figure 4.5).
* ``driving``: highway driving (§4.6.4): three driving styles learned by GP and linear local IOC, Table 4.1,
  Fig. 4.7 and a GIF per style (:mod:`sb3_gps.bench.ioc_driving`, also ``sb3-gps-bench ioc-driving``; outputs in
  ``benchmarks/results/ioc/driving/``).
* ``fig46``: arms with 2..8 links, a fixed number of globally optimal examples, linear and GP local IOC: cost
  loss and fit wall time per link count (Figure 4.6).

Outputs: ``runs.csv`` has one row per fit (``experiment, method, setting, n_links`` (0 for navigation),
``n_examples, repeat, seed, cost_loss, fit_seconds, eval_seconds, error``); ``fig44_cost_loss.png``,
``fig45_cost_loss.png`` or ``fig46_cost_loss.png`` + ``fig46_fit_seconds.png`` show the mean over repeats with
standard-deviation error bars; ``summary.md`` holds the tables of means. ``--out`` is relative to the working
directory (run from the repository root).

Every run ``(setting, n_examples, repeat)`` draws its example starts from ``default_rng([seed, n, repeat])``
(globally and locally optimal examples of one run share their starts); the evaluation states are the fixed
held-out :func:`~sb3_gps.ioc.cost_loss.evaluation_states`, the same for every method. A fit or evaluation
that fails is recorded with its ``error`` and a NaN cost loss instead of ending the experiment.

Run (single-threaded BLAS is faster for these small problems)::

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/ioc_experiments.py fig44 [--counts 4 8 16 32 64] [--repeats 8]
    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/ioc_experiments.py fig45 [--counts 4 8 16 32]
    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/ioc_experiments.py fig46 [--links 2 4 6 8] [--n-examples 16]

``--settings`` restricts ``fig44``/``fig45`` to some of their panels and ``--first-repeat`` skips the first
repeats (to run one sweep as parallel processes), and
``--resume a/runs.csv b/runs.csv`` keeps the runs of earlier sweeps instead of repeating them: with every run
already present it only merges the files and redraws the plots and tables.

``--quick`` swaps in coarse planners and baseline discretizations (for smoke tests only: the losses it
reports carry a large discretization error).
"""

from __future__ import annotations

import argparse
import csv
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: the experiments run on servers without a display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import ScalarFormatter  # noqa: E402

from sb3_gps.costs.base import Array, Cost, CostDerivatives  # noqa: E402
from sb3_gps.envs import FeatureKind, PlanarNavigationEnv, RobotArmEnv, TroughPeaksEnv  # noqa: E402
from sb3_gps.ioc import (  # noqa: E402
    CostLossEvaluator,
    LocalIOC,
    MaxEntIRL,
    OptV,
    Planner,
    global_planner,
    globally_optimal_examples,
    locally_optimal_examples,
)
from sb3_gps.ioc.examples import Demo  # noqa: E402

logger = logging.getLogger("ioc_experiments")

DEFAULT_OUT = Path("benchmarks/results/ioc")
ALL_METHODS = ("linear", "gp", "maxent", "optv")
LOCAL_METHODS = ("linear", "gp")
METHOD_LABELS = {"linear": "LocalIOC (linear)", "gp": "LocalIOC (GP)", "maxent": "MaxEnt IRL", "optv": "OptV"}
CSV_FIELDS = (
    "experiment",
    "method",
    "setting",
    "n_links",
    "n_examples",
    "repeat",
    "seed",
    "cost_loss",
    "fit_seconds",
    "eval_seconds",
    "error",
)
# Coarse discretizations of --quick (smoke tests): navigation 21x21 states, the arm (8, 8, 3, 3) with 3 torque
# levels and no restarts. The full runs use the envs' defaults (61x61 and (24, 24, 9, 9)).
QUICK_NAV_GRID = 21
QUICK_ARM_GRID = (8, 8, 3, 3)
QUICK_ACTION_LEVELS = 3
# MaxEnt's state-action grids: finer ones cost O(S A) memory and time per L-BFGS step for every fit.
MAXENT_NAV_GRID, MAXENT_NAV_ACTIONS = 31, 9
MAXENT_ARM_GRID, MAXENT_ARM_ACTIONS = (16, 16, 7, 7), 3
# OptV's passive actions per dimension (5 levels: -1, -0.5, 0, 0.5, 1).
OPTV_ACTION_LEVELS = 5
# The GP kernel's input noise s2 per task. LocalIOC's default 0.1 suits the arm; on navigation nearly half the
# locally optimal examples run outward and stop in the flat region outside the peaks, and with s2 = 0.1 the
# GP explains them with sharp spurious wells there: the cost loss grew from 0.86 (16 examples) to 5.2 (64).
# s2 = 2.0 smooths those away (0.78 and 0.078). Chosen from single probe fits on repeat 0's examples.
GP_INPUT_NOISE_NAVIGATION = 2.0
# Fig. 4.6 (arms of 2..8 links, grid features) uses s2 = 0.5 instead of the arm's 0.1: with 0.1 the 8-link GP
# costs came out too flat away from the examples (their own plans from the demo starts scored 0.90 under the
# learned cost against the demos' 1.72, paths with a quarter of the optimal action cost), a loss of 1.28; a
# probe fit of 8-link repeat 1 gave 1.91 with 0.1 and 0.014 with 0.5. Fig. 4.5 keeps 0.1: its end-effector
# position features need it (0.42 against 6.5 with 1.0, 16.3 with 2.0).
GP_INPUT_NOISE_ARM_LINKS = 0.5
# Batch rows per Cost.value call in evaluation: value iteration asks for the cost of every (grid state, action)
# pair at once (1.2M pairs on the 2-link arm), and GPCost.value materializes [rows, 2, inducing, features]
# differences (45 GiB there); chunks of this many rows keep that near 0.5 GB.
VALUE_CHUNK_ROWS = 10_000


class ChunkedCost:
    """Delegates to a cost, but evaluates large batches of :meth:`value` in chunks of leading rows.

    :param cost: the learned cost.
    :param rows: the chunk size along the leading batch axis.
    """

    def __init__(self, cost: Cost, rows: int = VALUE_CHUNK_ROWS) -> None:
        self.cost = cost
        self.rows = int(rows)

    def evaluate(self, X: Array, U: Array) -> CostDerivatives:
        """The wrapped cost's derivatives along one trajectory (never batched, so never chunked)."""
        return self.cost.evaluate(X, U)

    def value(self, X: Array, U: Array) -> Array:
        """The wrapped cost's per-step values ``[..., T + 1]``, computed chunk by chunk over the first axis."""
        X, U = np.asarray(X), np.asarray(U)
        if X.ndim < 3 or X.shape[0] <= self.rows:
            return np.asarray(self.cost.value(X, U), dtype=np.float64)
        chunks = [self.cost.value(X[i : i + self.rows], U[i : i + self.rows]) for i in range(0, X.shape[0], self.rows)]
        return np.concatenate([np.asarray(c, dtype=np.float64) for c in chunks], axis=0)

    def __repr__(self) -> str:
        return f"ChunkedCost({self.cost!r}, rows={self.rows})"


Setting = tuple[str, str, FeatureKind, Sequence[str]]
"""``(setting name, example kind "global"/"local", feature set, methods)`` of one sweep."""


@dataclass
class Run:
    """One fitted and evaluated cost (one CSV row)."""

    experiment: str
    method: str
    setting: str
    n_links: int
    n_examples: int
    repeat: int
    seed: int
    cost_loss: float = math.nan
    fit_seconds: float = math.nan
    eval_seconds: float = math.nan
    error: str = ""


@dataclass
class Config:
    """Options shared by the subcommands (see :func:`build_parser`)."""

    experiment: str
    counts: list[int]
    repeats: int
    eval_states: int
    seed: int
    methods: list[str]
    out: Path
    quick: bool = False
    links: list[int] = field(default_factory=lambda: [2])
    settings: list[str] = field(default_factory=list)
    first_repeat: int = 0
    # Runs of --resume files, by (method, setting, n_links, n_examples, repeat); kept out of the logged repr.
    done: dict[tuple[str, str, int, int, int], Run] = field(default_factory=dict, repr=False)


# ---------------------------------------------------------------------------------------------- pieces
def make_planner(env: TroughPeaksEnv, quick: bool, seed: int) -> Planner:
    """The globally optimal planner for examples and evaluation (coarse with ``quick``).

    :param env: the task.
    :param quick: use the coarse smoke-test discretization.
    :param seed: seed of the planner's random restarts.
    :return: the planner.
    """
    if not quick:
        return global_planner(env, seed=seed)
    if isinstance(env, PlanarNavigationEnv):
        return global_planner(env, grid_shape=QUICK_NAV_GRID, vi_restarts=0, seed=seed)
    if env.value_iteration_feasible:
        return global_planner(
            env, grid_shape=QUICK_ARM_GRID, action_levels=QUICK_ACTION_LEVELS, vi_restarts=0, seed=seed
        )
    return global_planner(env, restarts=1, seed=seed)


def make_learner(
    method: str, env: TroughPeaksEnv, features: FeatureKind, quick: bool, gp_noise: float | None = None
) -> Callable[[list[Demo]], Cost]:
    """A ``fit(demos) -> Cost`` for one method on one feature set.

    :param method: one of :data:`ALL_METHODS`.
    :param env: the task.
    :param features: ``"grid"`` or ``"position"`` (:meth:`~sb3_gps.envs.base.TroughPeaksEnv.ioc_features`).
    :param quick: coarse baseline discretizations.
    :param gp_noise: the GP kernel's input noise; ``None`` uses the task's (:data:`GP_INPUT_NOISE_NAVIGATION`
        on navigation, 0.1 on the arm).
    :return: the fitting function.
    :raises ValueError: on an unknown method.
    """
    dyn = env.dynamics()
    feats = env.ioc_features(features)  # [state feature, ActionSquared]
    if method == "linear":
        # min_decrease=0.5 (Birgin & Martinez) rather than §4.4's 1: the latter can stall for many rounds.
        return LocalIOC(dyn, feats, min_decrease=0.5).fit
    if method == "gp":
        # The GP models the state part; the action penalty stays linear, as in §4.5. Looser tolerances than
        # the defaults: the GP objective is costlier and the cost loss does not resolve the last digits.
        noise = gp_noise
        if noise is None:
            noise = GP_INPUT_NOISE_NAVIGATION if isinstance(env, PlanarNavigationEnv) else 0.1
        return LocalIOC(
            dyn, feats[:-1], "gp", linear_features=feats[-1:], min_decrease=0.5, gtol=1e-6, ftol=1e-10, gp_noise=noise
        ).fit
    if method == "maxent":
        nav = isinstance(env, PlanarNavigationEnv)
        if quick:
            grid = env.state_grid(QUICK_NAV_GRID if nav else QUICK_ARM_GRID)
            actions = env.action_grid(QUICK_ACTION_LEVELS)
        elif nav:
            grid, actions = env.state_grid(MAXENT_NAV_GRID), env.action_grid(MAXENT_NAV_ACTIONS)
        else:
            grid, actions = env.state_grid(MAXENT_ARM_GRID), env.action_grid(MAXENT_ARM_ACTIONS)
        return MaxEntIRL(dyn, feats, grid, actions).fit
    if method == "optv":
        levels = QUICK_ACTION_LEVELS if quick else OPTV_ACTION_LEVELS
        return OptV(dyn, env.action_grid(levels), env.action_weight, periodic=env.state_bounds()[2]).fit
    raise ValueError(f"unknown method {method!r}; available: {', '.join(ALL_METHODS)}")


def make_examples(env: TroughPeaksEnv, kind: str, n: int, rng: np.random.Generator, planner: Planner) -> list[Demo]:
    """Globally (``kind="global"``) or locally (``"local"``) optimal examples of the true cost.

    :param env: the task.
    :param kind: ``"global"`` or ``"local"``.
    :param n: number of examples.
    :param rng: generator of the starts (and of the local initializations).
    :param planner: the globally optimal planner.
    :return: the examples.
    """
    if kind == "global":
        return globally_optimal_examples(env, n, rng=rng, planner=planner)
    if kind == "local":
        return locally_optimal_examples(env, n, rng=rng)
    raise ValueError(f"unknown example kind {kind!r}")


def run_one(
    run: Run,
    env: TroughPeaksEnv,
    features: FeatureKind,
    demos: list[Demo],
    evaluator: CostLossEvaluator,
    quick: bool,
    gp_noise: float | None = None,
) -> Run:
    """Fit one method on ``demos`` and score it, recording (not raising) failures.

    :param run: the run's identity; its result fields are filled in.
    :param env: the task.
    :param features: the feature set.
    :param demos: the examples.
    :param evaluator: the cost-loss evaluator of the task.
    :param quick: coarse baseline discretizations.
    :param gp_noise: the GP's input noise (:func:`make_learner`).
    :return: ``run``.
    """
    start = time.perf_counter()
    try:
        cost = make_learner(run.method, env, features, quick, gp_noise)(demos)
        run.fit_seconds = time.perf_counter() - start
        start = time.perf_counter()
        result = evaluator.evaluate(ChunkedCost(cost))
        run.cost_loss = result.loss
        if result.scale != 1.0:
            logger.info("%s planned at %.3g times its learned scale", run.method, result.scale)
        run.eval_seconds = time.perf_counter() - start
    # A sweep of many fits must survive one that fails (IOCOptimizationError, a non-finite learned cost the
    # planner rejects, a singular GP kernel, ...): the failure is a result, recorded in the CSV.
    except Exception as exc:
        run.error = f"{type(exc).__name__}: {exc}".replace("\n", " ")
        logger.warning(
            "%s %s n=%d repeat=%d failed: %s", run.method, run.setting, run.n_examples, run.repeat, run.error
        )
        logger.debug("traceback", exc_info=True)
    logger.info(
        "%-6s %-8s links=%d n=%-3d repeat=%d: loss %.4g  fit %.2fs  eval %.2fs",
        run.method,
        run.setting,
        run.n_links,
        run.n_examples,
        run.repeat,
        run.cost_loss,
        run.fit_seconds,
        run.eval_seconds,
    )
    return run


def make_evaluator(env: TroughPeaksEnv, cfg: Config, planner: Planner, match_scale: bool = False) -> CostLossEvaluator:
    """The evaluator on ``cfg.eval_states`` held-out states (plans the true-optimal paths once, timed).

    :param env: the task.
    :param cfg: the options.
    :param planner: the globally optimal planner.
    :param match_scale: plan learned costs at the true cost's scale (:class:`~sb3_gps.ioc.CostLossEvaluator`).
    :return: the evaluator.
    """
    start = time.perf_counter()
    evaluator = CostLossEvaluator(env, n_states=cfg.eval_states, planner=planner, match_scale=match_scale)
    logger.info("%r: true-optimal evaluation paths in %.2fs", planner, time.perf_counter() - start)
    return evaluator


def sweep(
    cfg: Config,
    env: TroughPeaksEnv,
    settings: Sequence[Setting],
    counts: Sequence[int],
    planner: Planner,
    evaluator: CostLossEvaluator,
    earlier: Sequence[Run] = (),
    gp_noise: float | None = None,
) -> list[Run]:
    """All runs of one env: settings x counts x repeats x methods.

    ``runs.csv`` is rewritten after every fit (``earlier`` runs first), so a sweep of hours can be watched
    and a stopped one keeps what it finished.

    :param cfg: the options.
    :param env: the task.
    :param settings: ``(setting name, example kind, feature set, methods)`` tuples.
    :param counts: numbers of examples.
    :param planner: the globally optimal planner (examples).
    :param evaluator: the evaluator.
    :param earlier: runs of the same experiment already finished (other envs of :func:`fig46`).
    :param gp_noise: the GP's input noise (:func:`make_learner`).
    :return: the runs of this call.
    """
    n_links = getattr(env, "n_links", 0)
    runs = []
    # Settings that differ only in the features share their examples: planning them is not free.
    cache: dict[tuple[str, int, int], list[Demo]] = {}
    for setting, kind, features, methods in settings:
        if cfg.settings and setting not in cfg.settings:
            continue
        for n in counts:
            for repeat in range(cfg.first_repeat, cfg.repeats):
                todo = [m for m in methods if (m, setting, n_links, n, repeat) not in cfg.done]
                runs += [cfg.done[m, setting, n_links, n, repeat] for m in methods if m not in todo]
                if not todo:
                    continue
                if (kind, n, repeat) not in cache:
                    # Seeded by (seed, n, repeat) only, so both example kinds see the same starts.
                    start = time.perf_counter()
                    rng = np.random.default_rng([cfg.seed, n, repeat])
                    cache[kind, n, repeat] = make_examples(env, kind, n, rng, planner)
                    logger.info("%d %s examples in %.2fs", n, kind, time.perf_counter() - start)
                demos = cache[kind, n, repeat]
                for method in todo:
                    run = Run(cfg.experiment, method, setting, n_links, n, repeat, cfg.seed)
                    runs.append(run_one(run, env, features, demos, evaluator, cfg.quick, gp_noise))
                    write_csv([*earlier, *runs], cfg.out / "runs.csv")
    return runs


# ---------------------------------------------------------------------------------------------- outputs
def write_csv(runs: Sequence[Run], path: Path) -> None:
    """Write every run as one CSV row (:data:`CSV_FIELDS`).

    Written to a temporary file and renamed: the sweep rewrites the file after every fit, and a sweep stopped
    mid-write must still leave a complete file to ``--resume`` from.
    """
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        for run in runs:
            writer.writerow(asdict(run))
    tmp.replace(path)


def read_runs(path: Path) -> list[Run]:
    """The runs of a ``runs.csv`` written by :func:`write_csv`."""
    out = []
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            out.append(
                Run(
                    experiment=row["experiment"],
                    method=row["method"],
                    setting=row["setting"],
                    n_links=int(row["n_links"]),
                    n_examples=int(row["n_examples"]),
                    repeat=int(row["repeat"]),
                    seed=int(row["seed"]),
                    cost_loss=float(row["cost_loss"]),
                    fit_seconds=float(row["fit_seconds"]),
                    eval_seconds=float(row["eval_seconds"]),
                    error=row["error"],
                )
            )
    return out


def aggregate(runs: Sequence[Run], key: str, x: str, value: str) -> dict[tuple[str, str], dict[int, list[float]]]:
    """Group a value by ``(method, run.<key>)`` and ``run.<x>``, dropping failed runs.

    :return: ``{(method, group): {x: [values]}}``.
    """
    out: dict[tuple[str, str], dict[int, list[float]]] = {}
    for run in runs:
        series = out.setdefault((run.method, str(getattr(run, key))), {})
        values = series.setdefault(int(getattr(run, x)), [])
        v = float(getattr(run, value))
        if not run.error and math.isfinite(v):
            values.append(v)
    return out


def plot_panels(
    runs: Sequence[Run],
    panels: Sequence[str],
    x: str,
    value: str,
    xlabel: str,
    ylabel: str,
    path: Path,
    *,
    log_x: bool = True,
    log_y: bool = False,
    panel_key: str = "setting",
    titles: dict[str, str] | None = None,
) -> None:
    """One subplot per panel, one line per method: mean with standard-deviation error bars over repeats.

    :param runs: the runs.
    :param panels: the ``run.<panel_key>`` values, one subplot each.
    :param x: the run field on the x axis.
    :param value: the run field on the y axis.
    :param xlabel: x axis label.
    :param ylabel: y axis label.
    :param path: the PNG to write.
    :param log_x: base-2 log x axis (example counts double).
    :param log_y: log y axis (wall times).
    :param panel_key: the run field selecting a panel.
    :param titles: panel titles (default: the panel values).
    """
    groups = aggregate(runs, panel_key, x, value)
    methods = [m for m in ALL_METHODS if any(key[0] == m for key in groups)]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.6), squeeze=False, sharey=True)
    for ax, panel in zip(axes[0], panels, strict=True):
        for method in methods:
            series = groups.get((method, panel))
            if not series:
                continue
            xs = sorted(k for k, v in series.items() if v)
            if not xs:
                continue
            means = [float(np.mean(series[k])) for k in xs]
            stds = [float(np.std(series[k])) for k in xs]
            # One colour per method across panels and figures.
            color = f"C{ALL_METHODS.index(method)}"
            ax.errorbar(xs, means, yerr=stds, marker="o", capsize=3, color=color, label=METHOD_LABELS[method])
        if log_x:
            ax.set_xscale("log", base=2)
        if log_y:
            ax.set_yscale("log")
        ax.set_xticks(sorted({int(getattr(r, x)) for r in runs}))
        ax.get_xaxis().set_major_formatter(ScalarFormatter())
        ax.set_title((titles or {}).get(panel, panel))
        ax.set_xlabel(xlabel)
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel(ylabel)
    # One legend of every method drawn in any panel (panels may show different methods).
    handles: dict[str, Any] = {}
    for ax in axes[0]:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(label, handle)
    if handles:  # every run may have failed
        axes[0][0].legend(list(handles.values()), list(handles), fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def markdown_table(runs: Sequence[Run], x: str, value: str, title: str) -> str:
    """Means (± standard deviation, failures noted) per ``(method, setting)`` row and ``run.<x>`` column.

    :param runs: the runs.
    :param x: the run field of the columns.
    :param value: the run field averaged.
    :param title: the table's heading.
    :return: the markdown.
    """
    groups = aggregate(runs, "setting", x, value)
    columns = sorted({int(getattr(r, x)) for r in runs})
    failures: dict[tuple[str, str, int], int] = {}
    for run in runs:
        if run.error:
            k = (run.method, run.setting, int(getattr(run, x)))
            failures[k] = failures.get(k, 0) + 1
    lines = [f"### {title}", "", "| method | setting | " + " | ".join(f"{x}={c}" for c in columns) + " |"]
    lines.append("|---|---|" + "---|" * len(columns))
    for (method, setting), series in groups.items():
        cells = []
        for c in columns:
            values = series.get(c, [])
            cell = f"{np.mean(values):.4g} ± {np.std(values):.2g}" if values else "–"
            if failures.get((method, setting, c)):
                cell += f" ({failures[(method, setting, c)]} failed)"
            cells.append(cell)
        lines.append(f"| {METHOD_LABELS[method]} | {setting} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def finish(cfg: Config, runs: Sequence[Run], tables: Sequence[str]) -> str:
    """Write the CSV and markdown and print the tables (the script's only stdout).

    :return: the markdown.
    """
    write_csv(runs, cfg.out / "runs.csv")
    text = "\n".join(tables)
    (cfg.out / "summary.md").write_text(text)
    logger.info("wrote %s", cfg.out)
    print(text)
    return text


# ---------------------------------------------------------------------------------------------- experiments
def fig44(cfg: Config) -> list[Run]:
    """Figure 4.4: navigation, globally vs locally optimal examples, all methods."""
    env = PlanarNavigationEnv()
    planner = make_planner(env, cfg.quick, cfg.seed)
    evaluator = make_evaluator(env, cfg, planner)
    settings: list[Setting] = [("global", "global", "grid", cfg.methods), ("local", "local", "grid", cfg.methods)]
    runs = sweep(cfg, env, settings, cfg.counts, planner, evaluator)
    plot_panels(
        runs,
        ["global", "local"],
        "n_examples",
        "cost_loss",
        "examples",
        "cost loss",
        cfg.out / "fig44_cost_loss.png",
        titles={"global": "globally optimal examples", "local": "locally optimal examples"},
    )
    finish(cfg, runs, [markdown_table(runs, "n_examples", "cost_loss", "Fig 4.4: navigation cost loss")])
    return runs


def fig45(cfg: Config) -> list[Run]:
    """Figure 4.5: the 2-link arm, grid vs end-effector position features, globally optimal examples."""
    env = RobotArmEnv(2)
    planner = make_planner(env, cfg.quick, cfg.seed)
    evaluator = make_evaluator(env, cfg, planner)
    # The baselines only on the grid: OptV ignores the features, and MaxEnt needs a linear basis.
    settings: list[Setting] = [
        ("grid", "global", "grid", cfg.methods),
        ("position", "global", "position", [m for m in cfg.methods if m in LOCAL_METHODS]),
    ]
    runs = sweep(cfg, env, settings, cfg.counts, planner, evaluator)
    plot_panels(
        runs,
        ["grid", "position"],
        "n_examples",
        "cost_loss",
        "examples",
        "cost loss",
        cfg.out / "fig45_cost_loss.png",
        titles={"grid": "grid features", "position": "end-effector position features"},
    )
    finish(cfg, runs, [markdown_table(runs, "n_examples", "cost_loss", "Fig 4.5: 2-link arm cost loss")])
    return runs


def fig46(cfg: Config) -> list[Run]:
    """Figure 4.6: arms of ``cfg.links`` links, ``cfg.counts[0]`` globally optimal examples, local IOC."""
    runs: list[Run] = []
    for n_links in cfg.links:
        env = RobotArmEnv(n_links)
        planner = make_planner(env, cfg.quick, cfg.seed)
        # Arms of more than 2 links are planned by iLQG restarts alone, whose basin depends on the cost's
        # scale through iLQG's absolute regularization: at 8 links the linear weights come out ~5e7 times the
        # true ones and the loss of one repeat fell from 2.92 to 0.50 when planned at the true scale.
        # Fig. 4.4 and 4.5 plan by value iteration first, which is scale-invariant, and do not rescale.
        evaluator = make_evaluator(env, cfg, planner, match_scale=True)
        settings: list[Setting] = [("grid", "global", "grid", cfg.methods)]
        runs += sweep(
            cfg, env, settings, cfg.counts[:1], planner, evaluator, earlier=runs, gp_noise=GP_INPUT_NOISE_ARM_LINKS
        )
    for value, label, log_y in (("cost_loss", "cost loss", False), ("fit_seconds", "fit wall time [s]", True)):
        plot_panels(
            runs,
            ["grid"],
            "n_links",
            value,
            "links",
            label,
            cfg.out / f"fig46_{value}.png",
            log_x=False,
            log_y=log_y,
            titles={"grid": f"{cfg.counts[0]} examples"},
        )
    tables = [
        markdown_table(runs, "n_links", "cost_loss", "Fig 4.6: arm cost loss by links"),
        markdown_table(runs, "n_links", "fit_seconds", "Fig 4.6: fit wall time [s] by links"),
    ]
    finish(cfg, runs, tables)
    return runs


EXPERIMENTS: dict[str, Callable[[Config], list[Run]]] = {"fig44": fig44, "fig45": fig45, "fig46": fig46}


# ---------------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    """The command line (module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="experiment", required=True)
    specs: dict[str, tuple[str, list[int], Sequence[str]]] = {
        "fig44": ("navigation, globally vs locally optimal examples", [4, 8, 16, 32, 64], ALL_METHODS),
        "fig45": ("2-link arm, grid vs end-effector position features", [4, 8, 16, 32], ALL_METHODS),
        "fig46": ("arm with 2..8 links, fixed number of examples", [16], LOCAL_METHODS),
    }
    # Listed for --help only: main() hands ``driving`` and its options to sb3_gps.bench.ioc_driving.
    sub.add_parser(
        "driving", help="highway driving styles, Table 4.1 and Fig. 4.7 (sb3_gps.bench.ioc_driving; `driving -h`)"
    )
    for name, (help_text, counts, methods) in specs.items():
        p = sub.add_parser(name, help=help_text)
        if name == "fig46":
            p.add_argument("--links", type=int, nargs="+", default=[2, 4, 6, 8], help="link counts (2..8)")
            p.add_argument("--n-examples", "--counts", dest="counts", type=int, nargs=1, default=counts)
        else:
            p.add_argument("--counts", type=int, nargs="+", default=counts, help="numbers of examples")
        p.add_argument("--repeats", type=int, default=8, help="repeats per count (new example starts each)")
        p.add_argument(
            "--first-repeat", type=int, default=0, help="skip the repeats before this one (to split a sweep)"
        )
        p.add_argument("--eval-states", type=int, default=32, help="held-out evaluation states")
        p.add_argument("--seed", type=int, default=0, help="seed of the example starts and planner restarts")
        p.add_argument("--methods", nargs="+", choices=methods, default=list(methods))
        p.add_argument("--out", type=Path, default=None, help=f"output folder (default {DEFAULT_OUT}/{name}/)")
        p.add_argument("--quick", action="store_true", help="coarse planners and baselines, for smoke tests only")
        p.add_argument(
            "--resume",
            type=Path,
            nargs="+",
            default=[],
            help="runs.csv files of earlier (possibly interrupted) sweeps of the same experiment and seed: their "
            "runs are kept and not repeated; with every run present this only merges them and redraws the outputs",
        )
        if name != "fig46":
            settings = ["global", "local"] if name == "fig44" else ["grid", "position"]
            p.add_argument("--settings", nargs="+", choices=settings, default=settings, help="settings to run")
    return parser


def parse_config(argv: Sequence[str] | None = None) -> tuple[Config, bool]:
    """Parse and check the command line.

    :return: the config and whether to log at debug level.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if min(args.counts) < 1 or args.repeats < 1 or args.eval_states < 1:
        parser.error("--counts, --repeats and --eval-states must be positive")
    if not 0 <= args.first_repeat < args.repeats:
        parser.error("--first-repeat must be in [0, --repeats)")
    links: list[int] = getattr(args, "links", [2])
    if not all(2 <= n <= 8 for n in links):
        parser.error("--links must be between 2 and 8")
    out = args.out if args.out is not None else DEFAULT_OUT / args.experiment
    cfg = Config(
        experiment=args.experiment,
        counts=list(args.counts),
        repeats=args.repeats,
        eval_states=args.eval_states,
        seed=args.seed,
        methods=list(dict.fromkeys(args.methods)),
        out=out,
        quick=args.quick,
        links=list(links),
        settings=list(getattr(args, "settings", [])),
        first_repeat=args.first_repeat,
    )
    for path in args.resume:
        for run in read_runs(path):
            if run.experiment != cfg.experiment or run.seed != cfg.seed:
                parser.error(
                    f"{path} holds a run of {run.experiment} seed {run.seed}, not {cfg.experiment} seed {cfg.seed}"
                )
            cfg.done[run.method, run.setting, run.n_links, run.n_examples, run.repeat] = run
    return cfg, bool(args.verbose)


def run_driving(argv: Sequence[str]) -> None:
    """The ``driving`` subcommand: :mod:`sb3_gps.bench.ioc_driving`'s experiment with the options ``argv``.

    :param argv: the options after ``driving``.
    """
    from sb3_gps.bench.ioc_driving import main as driving_main

    driving_main(list(argv))


def main(argv: Sequence[str] | None = None) -> list[Run]:
    """Run one experiment from the command line (``argv``; ``None``: ``sys.argv``).

    :return: the runs (none for ``driving``, which writes its own results).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] == ["driving"]:
        run_driving(args[1:])
        return []
    cfg, verbose = parse_config(argv)
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg.out.mkdir(parents=True, exist_ok=True)
    logger.info("%s", cfg)
    return EXPERIMENTS[cfg.experiment](cfg)


if __name__ == "__main__":
    main()
