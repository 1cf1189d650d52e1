"""The local IOC learners of the driving experiment's two cost models, and their settings.

:func:`make_learner` builds the linear (§4.4) or residual GP (§4.5) :class:`~sb3_gps.ioc.LocalIOC` of a style;
the GP fit's settings, the off-road weight's sign constraint, the GP's prior output scale and the fixed linear
base (:class:`LinearBase`) it sits on belong with it, since the cross-validation (:mod:`.cross_validation`)
and the experiment (:mod:`.experiment`) build every learner through it.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_gps.costs.base import Array, Cost
from sb3_gps.envs.driving import (
    DrivingDynamics,
    OffRoad,
    Scenario,
    driving_action_features,
    driving_state_features,
)
from sb3_gps.ioc import IOCOptimizationError, LocalIOC
from sb3_gps.ioc.features import Feature
from sb3_gps.ioc.gp import DEFAULT_INDUCING_SELECTION

logger = logging.getLogger(__name__)

MODELS = ("gp", "linear")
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
# GP term was exactly 0: the earlier "GP" rows were the linear cost re-fitted. GP_NOISE is the value a
# single-candidate run uses; between several, cross_validation.select_gp_noise chooses (its module says why).
GP_NOISE = 1.0
# The regularizer tolerance relative to the learned cost's scale, and the round limit: from the warm start
# w_r is small from the first round on, and each round costs minutes.
GP_REG_TOL = 1e-4
GP_MAX_ROUNDS = 8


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
