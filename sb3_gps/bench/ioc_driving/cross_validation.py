"""Choosing the GP cost's input noise ``s2`` by cross-validation on the training demos (:func:`select_gp_noise`).

Its own module because it is the experiment's one model-selection step: folds of the training demos, a GP
per fold and candidate (:func:`~.learners.make_learner`) on a linear base, and paths scored by the Table 4.1
statistics; the holdout demos are never looked at.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from sb3_gps.bench.ioc_driving.learners import GP_NOISE, LinearBase, _fit_or_none, make_learner, per_step_cost_scale
from sb3_gps.bench.processes import Workers
from sb3_gps.costs.base import Array
from sb3_gps.envs.driving import DrivingDynamics, Scenario, path_stats, plan_path, tolerance_ratios
from sb3_gps.ioc.gp import DEFAULT_INDUCING_SELECTION

logger = logging.getLogger(__name__)

# s2 sets how far the GP reaches from the demo states, and with it how far the learned cost bends away from the
# linear one (learners.GP_NOISE), so it is chosen per style by cross-validation on the training demos alone
# (select_gp_noise): GP_NOISE_FOLDS folds, each candidate's paths planned from the held-out fold's starts, scored
# by the Table 4.1 statistics against those demos.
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
