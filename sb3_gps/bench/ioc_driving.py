"""Thesis §4.6.4 / Table 4.1 / Fig. 4.7: local IOC of three driving styles on ``sb3_gps/Driving-v0``.

One command, with the same options everywhere (:func:`build_parser`)::

    sb3-gps-bench ioc-driving [options]          # installed: pip install sb3-gps[bench]
    python -m sb3_gps.bench ioc-driving [options]
    benchmarks/ioc_experiments.py driving [options]  # in a checkout; or benchmarks/ioc_driving.py [options]

Per style (aggressive, evasive, tailgater):

1. the style's synthetic driver (:class:`~sb3_gps.envs.driving.StyleDemonstrator`, a hidden cost that is not a
   weighting of the learner's features, small action noise) drives 16 training and 16 holdout examples of
   13 s (130 steps of 0.1 s) from random starts in one fixed traffic scenario;
2. local IOC learns a linear cost (§4.4) and a GP cost (§4.5: a GP over the state features plus all features
   linearly, a residual GP on the linear solution, which stays fixed; :func:`make_learner`) from the training
   examples alone; the GP's input noise is chosen among ``--gp-noise`` by cross-validation on the training
   examples (:func:`select_gp_noise`);
3. paths optimal under each learned cost (best iLQG optimum of the same cost-free initializations the
   demonstrator uses) are planned from the holdout starts and compared with the holdout demos by the
   Table 4.1 statistics (:mod:`sb3_gps.envs.driving.evaluation`);
4. a style check classifies each learned cost's paths by the nearest holdout statistics.

Outputs in ``--out`` (default ``benchmarks/results/ioc/driving/``, relative to the working directory):
``table.md`` (Table 4.1 layout plus the acceptance checks), ``stats.csv`` (one row per style and path set),
``results.json`` (statistics, checks, learned weights, timings, settings), ``fig47_<model>.png`` (top-down
maps of each learned cost around the other cars), ``<style>.gif`` (one learned GP path per style) and
``demos/<style>_{train,holdout}.npz``.
The table is also printed. The figures and GIFs need matplotlib and imageio (the ``bench`` extra).

``--jobs N`` runs the independent pieces of each style (its two demo sets, the cross-validation's folds and
fold x candidate fits, the holdout paths) in ``N`` single-threaded processes
(:class:`~sb3_gps.bench.processes.Workers`); every number is the same as with one.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import importlib
import io
import json
import logging
import os
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.bench.processes import Workers
from sb3_gps.costs.base import Array, Cost
from sb3_gps.envs.driving import (
    CAR_LENGTH,
    CAR_WIDTH,
    STYLES,
    DrivingDemos,
    DrivingDynamics,
    OffRoad,
    PathSearch,
    PathStats,
    Scenario,
    StyleDemonstrator,
    check_style,
    classify_style,
    driving_action_features,
    driving_state_features,
    path_stats,
    plan_path,
    sample_initial_states,
    tolerance_ratios,
    within_tolerance,
)
from sb3_gps.ioc import IOCOptimizationError, LocalIOC
from sb3_gps.ioc.features import Feature
from sb3_gps.ioc.gp import DEFAULT_INDUCING_SELECTION, INDUCING_SELECTIONS

logger = logging.getLogger(__name__)

DEFAULT_OUT = Path("benchmarks/results/ioc/driving")
MODELS = ("gp", "linear")
MODEL_LABELS = {"gp": "learned (GP)", "linear": "learned (linear)", "holdout": "holdout demos"}
# The GP fit: inducing points (evenly subsampled demo steps), L-BFGS-B iterations and restarts per
# augmented-Lagrangian round, the first regularizer weight tried from the linear warm start, and the kernel's
# input noise s2. The linear part stays at the linear IOC's weights (LocalIOC's gp_fixed_linear): fitted
# jointly, the weights traded off against GP outputs that exist only near the demos, and the further the fit
# converged the worse it extrapolated (aggressive, s2 = 3, 200 iterations: the planned paths drove at 240 km/h
# against the demos' 156). On the fixed base 200 iterations are safe, and the fit no longer depends on an
# early stop (40 iterations gave the earlier rows).
GP_INDUCING = 50
GP_MAX_ITER = 200
GP_MAX_RESTARTS = 1
GP_GTOL = 1e-5
GP_FTOL = 1e-8
GP_REG_INIT_WARM = 1e-3
# The kernel's input noise s2, in units of each GP input's variance (GPLikelihood's relative_noise). In
# absolute units the squared heading (variance ~1e-6) alone made exp(-1/2 s2 sum lambda) underflow, and the
# GP term was exactly 0: the earlier "GP" rows were the linear cost re-fitted. s2 sets how far the GP reaches
# from the demo states, and with it how far the learned cost bends away from the linear one, so it is chosen
# per style by cross-validation on the training demos alone (select_gp_noise): GP_NOISE_FOLDS folds, each
# candidate's paths planned from the held-out fold's starts, scored by the Table 4.1 statistics against those
# demos. GP_NOISE is the value a single-candidate run uses.
GP_NOISE = 1.0
GP_NOISE_CANDIDATES = (0.3, 1.0, 3.0, 10.0)
GP_NOISE_FOLDS = 2
# Which linear base the folds' GPs are fitted on: "fold" (the default, which made the committed results), a
# linear IOC refitted to each fold's demos, or "training", the linear IOC of all the training demos (the base
# the final GP has). With "fold", one of the two aggressive 8-demo linear fits alone sent its validation paths
# in front of cars for 24.7 s at 144 km/h (the 16-demo fit: 6.9 s at 156 km/h from the training starts), so
# every candidate was scored on a base unlike the final one (sensitivity/cv_linear.log). "training" removes
# that, but with farthest-point inducing points it chose s2 = 3 for aggressive, whose paths drive at
# 134.9 km/h on the holdout starts (sensitivity/cv_training_base_farthest_seed0.log).
CV_BASES = ("fold", "training")
# The regularizer tolerance relative to the learned cost's scale, and the round limit: from the warm start
# w_r is small from the first round on, and each round costs minutes.
GP_REG_TOL = 1e-4
GP_MAX_ROUNDS = 8


def require_bench_extra(gif: bool = True) -> None:
    """Check that the plotting packages of the ``bench`` extra import, before anything is computed or written.

    :param gif: also check imageio (the GIFs).
    :raises ModuleNotFoundError: naming the missing package and ``pip install sb3-gps[bench]``.
    """
    for name in ("matplotlib", "imageio") if gif else ("matplotlib",):
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise ModuleNotFoundError(
                f"the driving experiment needs {name} for its figures: pip install sb3-gps[bench]", name=name
            ) from exc


def _atomic_write(path: Path, writer: Callable[[Any], None], binary: bool = False) -> None:
    """Write a file through a temporary file in the same folder, renamed into place.

    :param path: the target.
    :param writer: called with the open temporary file.
    :param binary: open it in binary mode.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb" if binary else "w", newline=None if binary else "") as fh:
            writer(fh)
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would make results unreadable to others
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def make_learner(
    model: str,
    dynamics: DrivingDynamics,
    scenario: Scenario,
    quick: bool = False,
    warm_start: Array | None = None,
    output_scale: float = 1.0,
    gp_noise: float = GP_NOISE,
    inducing_selection: str = DEFAULT_INDUCING_SELECTION,
) -> LocalIOC:
    """The local IOC learner of one cost model.

    The GP model is a residual GP: its linear part holds the state features too (§4.5's ``w^T f_l``), so
    that the cost extrapolates linearly away from the demos, where the zero-mean GP term reverts to 0, and
    the GP models what the linear features miss. The linear part stays at the linear IOC's weights
    (``warm_start``), so away from the demos the cost is the linear IOC's; the GP starts at ``y = 0``, i.e.
    exactly at the linear solution. Its input noise is relative to each input's variance (the inputs' scales
    differ by 10^5) and its prior output scale is ``output_scale``.

    :param model: ``"gp"`` or ``"linear"``.
    :param dynamics: the ego dynamics.
    :param scenario: the traffic (the car-zone features move with it).
    :param quick: smoke-test settings (few iterations, a loose regularizer tolerance); not for results.
    :param warm_start: ``"gp"`` only: the (fixed) weights of its linear part (state then action features),
        e.g. the linear IOC's; ``None`` means ones.
    :param output_scale: ``"gp"`` only: the prior scale of the GP outputs in cost units, e.g.
        :func:`per_step_cost_scale` of the linear cost (its weights are in the hundreds; the thesis' prior,
        scale 1, would hold the GP term to a fraction of a percent of it).
    :param gp_noise: ``"gp"`` only: the kernel's input noise ``s2`` in units of each input's variance.
    :param inducing_selection: ``"gp"`` only: how the inducing points are chosen among the demo steps
        (:data:`~sb3_gps.ioc.gp.INDUCING_SELECTIONS`).
    :return: the learner.
    :raises ValueError: on an unknown model.
    """
    state, actions = driving_state_features(scenario), driving_action_features()
    if model not in MODELS:
        raise ValueError(f"unknown cost model {model!r}; available: {', '.join(MODELS)}")
    nonneg = off_road_weights([*state, *actions])
    if model == "linear":
        if quick:
            return LocalIOC(
                dynamics,
                [*state, *actions],
                nonnegative_weights=nonneg,
                min_decrease=0.5,
                max_iter=30,
                max_restarts=1,
                reg_tol=1e-2,
            )
        return LocalIOC(
            dynamics,
            [*state, *actions],
            nonnegative_weights=nonneg,
            min_decrease=0.5,
            gtol=1e-6,
            ftol=1e-9,
            max_iter=300,
        )
    # From the linear solution w_r starts small: the linear cost alone already makes every Q_uu positive
    # definite, and a large w_r would first pull the weights away from it.
    reg_init = 1.0 if warm_start is None else GP_REG_INIT_WARM
    settings: dict[str, Any] = (
        dict(max_iter=30, max_restarts=1, reg_tol=1e-2, max_inducing=20)
        if quick
        # Looser tolerances than LocalIOC's defaults and few inducing points: one GP objective evaluation
        # over 16 x 130 steps costs O(n) in them, and the Table 4.1 statistics do not resolve the last digits.
        else dict(
            gtol=GP_GTOL,
            ftol=GP_FTOL,
            max_iter=GP_MAX_ITER,
            max_restarts=GP_MAX_RESTARTS,
            max_inducing=GP_INDUCING,
            max_rounds=GP_MAX_ROUNDS,
            reg_tol=GP_REG_TOL,
        )
    )
    return LocalIOC(
        dynamics,
        state,
        "gp",
        linear_features=[*state, *actions],
        init_weights=warm_start,
        nonnegative_weights=nonneg,
        reg_init=reg_init,
        min_decrease=0.5,
        gp_relative_noise=True,
        gp_output_scale=output_scale,
        gp_fixed_linear=True,
        gp_noise=gp_noise,
        gp_inducing_selection=inducing_selection,
        **settings,
    )


def off_road_weights(features: Sequence[Feature]) -> tuple[int, ...]:
    """Indices of the off-road features' weights among ``features``' linear weights (held ``>= 0``).

    The demos stay on the road, so the off-road term is nearly 0 along them and the local likelihood hardly
    determines its weight. A negative one makes leaving the road ever cheaper: on seed 3's evasive demos the
    unconstrained linear fit gave it -6.35, and its paths left the road and reached 242 km/h.

    :param features: the linearly weighted feature blocks, in order.
    :return: the indices.
    """
    out: list[int] = []
    start = 0
    for f in features:
        if isinstance(f, OffRoad):
            out += range(start, start + f.size)
        start += f.size
    return tuple(out)


def per_step_cost_scale(cost: Cost, demos: Sequence[tuple[Array, Array]]) -> float:
    """The standard deviation of a cost's per-step values along demos (the GP's prior output scale).

    :param cost: the cost (e.g. the linear IOC's).
    :param demos: ``(X[T + 1, 6], U[T, 2])`` pairs.
    :return: the scale; 1 if the cost is constant along them.
    """
    steps = np.concatenate([np.asarray(cost.value(X, U))[:-1] for X, U in demos])
    scale = float(np.std(steps))
    return scale if np.isfinite(scale) and scale > 0.0 else 1.0


def _fit_or_none(ioc: LocalIOC, pairs: Sequence[tuple[Array, Array]], what: str) -> Cost | None:
    """``ioc.fit(pairs)``, or ``None`` with a warning when the IOC optimization fails.

    :param ioc: the learner.
    :param pairs: ``(X, U)`` demos.
    :param what: what is fitted, for the warning.
    :return: the learned cost, or ``None``.
    """
    try:
        return ioc.fit(pairs)
    except IOCOptimizationError as exc:
        logger.warning("%s: IOC failed: %s", what, exc)
        return None


@dataclass(frozen=True)
class LinearBase:
    """The fixed linear part of a residual GP cost.

    :param weights: the linear IOC's weights (state then action features).
    :param output_scale: the GP outputs' prior scale (:func:`per_step_cost_scale` of that linear cost).
    """

    weights: Array
    output_scale: float


def select_gp_noise(
    style: str,
    pairs: Sequence[tuple[Array, Array]],
    scenario: Scenario,
    dynamics: DrivingDynamics,
    candidates: Sequence[float],
    folds: int,
    quick: bool = False,
    base: LinearBase | None = None,
    inducing_selection: str = DEFAULT_INDUCING_SELECTION,
    workers: Workers | None = None,
) -> tuple[float, list[dict[str, Any]]]:
    """The GP's input noise ``s2`` by cross-validation on the training demos (the holdout is not looked at).

    Demo ``i`` is in validation fold ``i mod folds``. Per fold, the GP of every candidate is fitted to the
    other folds' demos on a fixed linear base, and paths are planned from the validation demos' starts. The
    base is ``base`` (the final GP's, fitted to all the training demos, validation folds included) or, if
    ``None``, a linear IOC fitted to the fold's demos. Each candidate's paths, pooled over the folds, are compared
    with all the training demos by the Table 4.1 statistics; its score is the largest error as a fraction of
    its tolerance (:func:`~sb3_gps.envs.driving.tolerance_ratios`), so a score of at most 1 means the
    acceptance check would pass. The lowest score wins, ties going to the lower sum of ratios.

    :param style: the style (for the log).
    :param pairs: the training demos, ``(X[T + 1, 6], U[T, 2])``.
    :param scenario: the traffic.
    :param dynamics: the ego dynamics.
    :param candidates: the values of ``s2`` tried (relative to each input's variance).
    :param folds: the number of folds (at most the number of demos).
    :param quick: smoke-test IOC settings.
    :param base: the linear base of every fold's GP; ``None`` refits it per fold.
    :param inducing_selection: how the GPs choose their inducing points (:func:`make_learner`).
    :param workers: where the folds' linear bases, and then the fold x candidate fits, run (independent of each
        other; the results do not depend on it); ``None``: in this process.
    :return: the chosen ``s2`` and one record per candidate (its pooled statistics, ratios, score, seconds).
        With a single candidate that candidate and no records; if every candidate's fit fails, :data:`GP_NOISE`.
    :raises ValueError: with fewer than 2 folds or 2 demos.
    """
    if len(candidates) == 1:
        return float(candidates[0]), []
    folds = min(folds, len(pairs))
    if folds < 2:
        raise ValueError(f"choosing the GP noise by cross-validation needs 2 folds and 2 demos, got {folds}")
    T = np.shape(pairs[0][1])[0]
    workers = Workers() if workers is None else workers
    planned: dict[float, list[tuple[Array, Array]]] = {float(c): [] for c in candidates}
    seconds = dict.fromkeys(planned, 0.0)
    failed: set[float] = set()
    validation = [[p for i, p in enumerate(pairs) if i % folds == fold] for fold in range(folds)]
    fitting = [[p for i, p in enumerate(pairs) if i % folds != fold] for fold in range(folds)]
    if base is None:
        n = folds
        bases = workers.map(
            _fold_linear_base, [style] * n, range(folds), fitting, [scenario] * n, [dynamics] * n, [quick] * n
        )
    else:
        bases = [base] * folds
    if any(b is None for b in bases):
        failed.update(planned)
    else:
        # Every (fold, candidate) fit, also those of a candidate that already failed in another fold: they are
        # independent, so that the pool can run them all at once.
        tasks = [(fold, s2) for fold in range(folds) for s2 in planned]
        n = len(tasks)
        outcomes = workers.map(
            _validation_paths,
            [style] * n,
            [fold for fold, _ in tasks],
            [s2 for _, s2 in tasks],
            [fitting[fold] for fold, _ in tasks],
            [[X[0] for X, _ in validation[fold]] for fold, _ in tasks],
            [T] * n,
            [scenario] * n,
            [dynamics] * n,
            [quick] * n,
            [bases[fold] for fold, _ in tasks],
            [inducing_selection] * n,
        )
        for (_, s2), (paths, task_s) in zip(tasks, outcomes, strict=True):
            seconds[s2] += task_s
            if paths is None:
                failed.add(s2)
            else:
                planned[s2] += paths
    reference = path_stats(pairs, scenario, dynamics.dt)
    records: list[dict[str, Any]] = []
    for s2, paths in planned.items():
        record: dict[str, Any] = {"input_noise": s2, "seconds": seconds[s2]}
        if s2 in failed:
            record.update(score=float("inf"), failed=True)
        else:
            stats = path_stats(paths, scenario, dynamics.dt)
            ratios = tolerance_ratios(stats, reference)
            record.update(stats=stats.as_dict(), tolerance_ratios=ratios, score=max(ratios.values()), failed=False)
            logger.info("%s GP s2=%g, cross-validated: %s, score %.2f", style, s2, stats, record["score"])
        records.append(record)
    usable = [r for r in records if not r["failed"]]
    if not usable:
        logger.warning("%s: every GP noise candidate failed; using s2 = %g", style, GP_NOISE)
        return GP_NOISE, records
    best = min(usable, key=lambda r: (r["score"], sum(r["tolerance_ratios"].values())))
    return float(best["input_noise"]), records


def _validation_paths(
    style: str,
    fold: int,
    s2: float,
    fitting: Sequence[tuple[Array, Array]],
    starts: Sequence[Array],
    T: int,
    scenario: Scenario,
    dynamics: DrivingDynamics,
    quick: bool,
    base: LinearBase,
    inducing_selection: str,
) -> tuple[list[tuple[Array, Array]] | None, float]:
    """One cross-validation task of :func:`select_gp_noise`: the GP of ``s2`` on ``base``, fitted to the other
    folds' demos, and its paths from the validation starts; ``None`` paths if the fit fails. Also the seconds."""
    start = time.perf_counter()
    ioc = make_learner(
        "gp",
        dynamics,
        scenario,
        quick,
        warm_start=base.weights,
        output_scale=base.output_scale,
        gp_noise=s2,
        inducing_selection=inducing_selection,
    )
    cost = _fit_or_none(ioc, fitting, f"{style} fold {fold} GP s2={s2:g}")
    if cost is None:
        return None, time.perf_counter() - start
    paths = [(p.X, p.U) for p in (plan_path(dynamics, cost, scenario, x0, T) for x0 in starts)]
    return paths, time.perf_counter() - start


def _fold_linear_base(
    style: str,
    fold: int,
    fitting: Sequence[tuple[Array, Array]],
    scenario: Scenario,
    dynamics: DrivingDynamics,
    quick: bool,
) -> LinearBase | None:
    """The linear IOC fitted to one fold's demos as a :class:`LinearBase`, or ``None`` if the fit fails."""
    linear_ioc = make_learner("linear", dynamics, scenario, quick)
    linear = _fit_or_none(linear_ioc, fitting, f"{style} fold {fold} linear")
    if linear is None or linear_ioc.result_ is None:
        return None
    return LinearBase(linear_ioc.result_.weights.copy(), per_step_cost_scale(linear, fitting))


def get_demos(style: str, scenario: Scenario, x0s: Array, T: int, seed: int, path: Path, noise: float) -> DrivingDemos:
    """The style's demos from ``x0s``, read from ``path`` if they are what the demonstrator drives now, else driven
    and saved.

    A file is reused when it holds exactly these starts and its first demo is the one the demonstrator drives
    again from the first start with the same noise seed, so a file from another noise level, seed or
    demonstrator (e.g. another :class:`~sb3_gps.envs.driving.PathSearch`) is driven again, not reused.

    :param style: the style.
    :param scenario: the traffic.
    :param x0s: initial states ``[N, 6]``.
    :param T: steps.
    :param seed: seed of the action noise.
    :param path: the cache file.
    :param noise: action noise standard deviation.
    :return: the demos.
    """
    dem = StyleDemonstrator(style, scenario, noise_std=noise)
    if path.exists():
        demos = DrivingDemos.load(path)
        if (
            demos.scenario == scenario
            and demos.style == style
            and demos.horizon == T
            and demos.obs.shape[0] == x0s.shape[0]
            and np.allclose(demos.obs[:, 0], x0s)
        ):
            ((X, U),) = dem.demonstrate(x0s[:1], T, np.random.default_rng(seed))
            if np.allclose(demos.acts[0], U, rtol=0.0, atol=1e-9) and np.allclose(demos.obs[0], X, rtol=0.0, atol=1e-6):
                logger.info("%s: demos read from %s", style, path)
                return demos
            logger.info("%s: %s was driven by another demonstrator; driving the demos again", style, path)
    start = time.perf_counter()
    pairs = dem.demonstrate(x0s, T, np.random.default_rng(seed))
    logger.info("%s: %d demos driven in %.1fs", style, len(pairs), time.perf_counter() - start)
    demos = DrivingDemos.from_pairs(pairs, scenario, style, dem.dynamics.dt)
    demos.save(path)
    return demos


def cost_map(cost: Cost, scenario: Scenario, t: float, speed: float, car: int, grid: tuple[Array, Array]) -> Array:
    """The learned per-step cost over ego positions around one car at time ``t`` (zero actions, heading 0).

    :param cost: the cost.
    :param scenario: the traffic.
    :param t: time [s].
    :param speed: ego speed [m/s].
    :param car: index of the centred car.
    :param grid: offsets ``(dx[nx], y[ny])``: longitudinal offsets from the car [m] and lateral positions [m].
    :return: costs ``[ny, nx]``.
    """
    cx = scenario.car_positions(t)[car, 0]
    DX, Y = np.meshgrid(grid[0], grid[1])
    X = np.zeros(DX.shape + (2, 6))
    X[..., 0] = (cx + DX)[..., None]
    X[..., 1] = Y[..., None]
    X[..., 3] = speed
    X[..., 5] = t
    X[..., 1, 5] = t  # a one-step trajectory; only its first (running) cost is used
    return np.asarray(cost.value(X, np.zeros(DX.shape + (1, 2))))[..., 0]


def plot_cost_maps(
    costs: dict[str, Cost], scenario: Scenario, speeds: dict[str, float], t: float, car: int, path: Path, title: str
) -> None:
    """Fig. 4.7: one top-down cost map per style around ``car`` at time ``t`` (other cars drawn too).

    :param costs: learned cost per style.
    :param scenario: the traffic.
    :param speeds: ego speed per style for the maps [m/s] (the holdout demos' mean).
    :param t: time [s].
    :param car: the centred car.
    :param path: the PNG to write.
    :param title: figure title.
    """
    import matplotlib

    matplotlib.use("Agg")  # headless: the experiment runs on servers without a display
    import matplotlib.pyplot as plt

    dx = np.linspace(-40.0, 40.0, 161)
    lo, hi = scenario.road_edges
    y = np.linspace(lo, hi, 49)
    fig, axes = plt.subplots(len(costs), 1, figsize=(8, 2.0 * len(costs) + 0.6), squeeze=False)
    cars = scenario.car_positions(t)
    cx = cars[car, 0]
    for ax, (style, cost) in zip(axes[:, 0], costs.items(), strict=True):
        c = cost_map(cost, scenario, t, speeds[style], car, (dx, y))
        # Colour by rank-robust limits so one huge value (inside a car) does not wash out the map.
        vmin, vmax = np.percentile(c, [2, 98])
        im = ax.imshow(c, extent=(dx[0], dx[-1], y[-1], y[0]), aspect="auto", cmap="viridis", vmin=vmin, vmax=vmax)
        for p in cars:
            if abs(p[0] - cx) < 45.0:
                ax.add_patch(
                    plt.Rectangle(
                        (p[0] - cx - CAR_LENGTH / 2, p[1] - CAR_WIDTH / 2),
                        CAR_LENGTH,
                        CAR_WIDTH,
                        facecolor="none",
                        edgecolor="white",
                        lw=1.5,
                    )
                )
        for yl in np.arange(scenario.n_lanes + 1) * scenario.lane_width - scenario.lane_width / 2:
            ax.axhline(yl, color="w", lw=0.5, ls="--", alpha=0.6)
        ax.set_xlim(dx[0], dx[-1])
        ax.set_ylim(y[-1], y[0])
        ax.set_title(f"{style} (ego at {speeds[style] * 3.6:.0f} km/h)", fontsize=9)
        ax.set_ylabel("y [m]")
        fig.colorbar(im, ax=ax, label="cost")
    axes[-1, 0].set_xlabel("x relative to the centre car [m] (traffic drives to the right)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    _atomic_write(path, lambda fh: fh.write(buf.getvalue()), binary=True)


def write_gif(scenario: Scenario, X: Array, path: Path, every: int = 2, fps: int = 5) -> None:
    """A GIF of one path, rendered with highway-env's graphics.

    :param scenario: the traffic.
    :param X: states ``[T + 1, 6]``.
    :param path: the GIF to write.
    :param every: keep every ``every``-th state.
    :param fps: frames per second (``10 / every`` plays in real time at ``dt = 0.1``).
    """
    import imageio.v2 as imageio

    from sb3_gps.envs.driving.render import HighwayRenderer

    renderer = HighwayRenderer(scenario, width=480, scaling=4.0)
    try:
        frames: list[ArrayLike] = [renderer.frame(x) for x in X[::every]]
    finally:
        renderer.close()
    buf = io.BytesIO()
    imageio.mimsave(buf, frames, format="GIF", duration=1.0 / fps, loop=0)
    _atomic_write(path, lambda fh: fh.write(buf.getvalue()), binary=True)


def markdown_table(stats: dict[str, dict[str, PathStats]], checks: dict[str, dict[str, Any]]) -> str:
    """Table 4.1's layout: per style the learned (GP, linear) and holdout statistics, plus the checks.

    :param stats: ``stats[style][kind]`` for kinds ``"gp"``, ``"linear"``, ``"holdout"``.
    :param checks: ``checks[style][model]`` with ``"within"`` (per-statistic booleans) and ``"classified"``.
    :return: markdown.
    """
    lines = [
        "| style | path | average speed | time behind | time in front | within tolerance | classified as |",
        "|---|---|---|---|---|---|---|",
    ]
    for style, by_kind in stats.items():
        first = True
        for kind in ("gp", "linear", "holdout"):
            if kind not in by_kind:
                continue
            s = by_kind[kind]
            if kind == "holdout":
                ok, cls = "", ""
            else:
                within = checks[style][kind]["within"]
                ok = "yes" if all(within.values()) else "no (" + ", ".join(k for k, v in within.items() if not v) + ")"
                cls = checks[style][kind]["classified"]
            lines.append(
                f"| {style if first else ''} | {MODEL_LABELS[kind]} | {s.speed_kmh:.1f} km/h | {s.time_behind:.1f} s | "
                f"{s.time_front:.1f} s | {ok} | {cls} |"
            )
            first = False
    return "\n".join(lines) + "\n"


def report(
    results: dict[str, Any],
    stats: dict[str, dict[str, PathStats]],
    styles: Sequence[str],
    models: Sequence[str],
    out: Path,
) -> str:
    """The acceptance checks, ``table.md``, ``stats.csv`` and ``results.json`` from the statistics.

    :param results: the results dict (its ``"styles"`` entries get the checks, and a ``"summary"`` is set).
    :param stats: ``stats[style][kind]`` for ``"holdout"`` and each fitted model.
    :param styles: the styles.
    :param models: the cost models.
    :param out: the output folder.
    :return: the table's markdown (with its header).
    """
    # Acceptance checks: tolerances against the style's own holdout, and nearest-holdout classification.
    refs = {s: stats[s]["holdout"] for s in styles}
    checks: dict[str, dict[str, Any]] = {s: {} for s in styles}
    for style in styles:
        for model in models:
            if model not in stats[style]:
                checks[style][model] = {"within": {"fit": False}, "classified": "-", "correct": False}
                continue
            within = within_tolerance(stats[style][model], refs[style])
            cls = classify_style(stats[style][model], refs)
            checks[style][model] = {"within": within, "classified": cls, "correct": cls == style}
            results["styles"][style]["models"][model]["within_tolerance"] = within
            results["styles"][style]["models"][model]["classified_as"] = cls
    results["summary"] = {
        model: {
            "all_within_tolerance": all(all(checks[s][model]["within"].values()) for s in styles),
            "all_classified_correctly": all(checks[s][model]["correct"] for s in styles),
        }
        for model in models
    }
    cfg = results["settings"]
    n, seconds = cfg["n_holdout"], cfg["horizon_steps"] * cfg["dt"]
    header = (
        f"Table 4.1 layout: {n} holdout starts per style, {seconds:g} s each; times are totals over the {n} paths, "
        "speeds their mean. Tolerance: speed within 5 %, times within 25 % or 1.5 s, whichever is larger.\n\n"
    )
    table = header + markdown_table(stats, checks)
    _atomic_write(out / "table.md", lambda fh: fh.write(table))
    rows = [
        {"style": s, "path": kind, **stats[s][kind].as_dict()}
        for s in styles
        for kind in ("holdout", *models)
        if kind in stats[s]
    ]

    def write_csv(fh: Any) -> None:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)

    _atomic_write(out / "stats.csv", write_csv)
    _atomic_write(out / "results.json", lambda fh: json.dump(results, fh, indent=1))
    return table


def report_only(out: Path) -> str:
    """Redo :func:`report` from an earlier run's ``results.json`` (no demos, fits or plans).

    :param out: the output folder of that run.
    :return: the table.
    :raises SystemExit: if there is no ``results.json``.
    """
    path = out / "results.json"
    if not path.exists():
        raise SystemExit(f"--report-only needs {path} from an earlier run")
    results = json.loads(path.read_text())
    styles = list(results["styles"])
    models = list(results["settings"]["models"])
    stats: dict[str, dict[str, PathStats]] = {}
    for style, entry in results["styles"].items():
        stats[style] = {"holdout": PathStats(**entry["holdout"])}
        for model, m in entry["models"].items():
            if "stats" in m:
                stats[style][model] = PathStats(**m["stats"])
    return report(results, stats, styles, models, out)


def without_timings(results: Any) -> Any:
    """``results`` (e.g. a ``results.json``) without what differs between two runs of the same computation:
    every ``*seconds*`` entry and the ``jobs`` setting. Two runs of the same options give equal dicts.

    :param results: the results, or any part of them.
    :return: a copy without those entries.
    """
    if isinstance(results, dict):
        return {k: without_timings(v) for k, v in results.items() if "seconds" not in k and k != "jobs"}
    if isinstance(results, list):
        return [without_timings(v) for v in results]
    return results


def run(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    """The experiment (module docstring).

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
    p = parser if parser is not None else argparse.ArgumentParser(description=__doc__)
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


if __name__ == "__main__":
    main()
