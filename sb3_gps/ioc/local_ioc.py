"""Local IOC (thesis chapter 4): the §4.4 augmented-Lagrangian driver that fits a linear or GP cost to demos.

The cost's parameters maximize the summed local log-likelihood (:mod:`sb3_gps.ioc.likelihood`) of the
demos: the weights of a linear cost (:class:`~sb3_gps.ioc.linear.LinearLikelihood`, §4.4) or the GP
outputs, kernel parameters and linear weights of the §4.5 cost (:class:`~sb3_gps.ioc.gp.GPLikelihood`).
Early in the optimization some ``Q_uu`` may not be positive definite, where the likelihood is undefined,
so a dummy regularizer feature (:class:`DummyRegularizer`: zero gradient, identity Hessian at every step)
with weight ``w_r`` is added. Its initial weight is found by doubling until every ``Q_uu`` of every demo
is positive definite, and it is then driven to zero with the augmented Lagrangian method (Birgin &
Martínez, 2009): round ``j`` maximizes

    L(w, w_r) / n  - 1/2 mu_j w_r^2 + lambda_j w_r        (w_r >= 0)

with L-BFGS-B, where ``n`` is the total number of demo actions (dividing by it makes ``mu`` and
``lambda`` independent of the amount of data), then sets ``mu_{j+1} = 10 mu_j`` if ``w_r`` did not
decrease and ``lambda_{j+1} = lambda_j - mu_j w_r``, until ``w_r <= reg_tol * max_i |w_i|`` (see
``min_decrease`` in :class:`LocalIOC` for the stricter "decreased enough" test of Birgin & Martínez).

L-BFGS-B cannot cope with the undefined (non-positive-definite) region itself: ``+inf`` or NaN at a
trial point ends its line search (and the run) at once, and the iterate it returns may be that trial
point. Trial points there get a finite value above every feasible one (so the line search backtracks),
the best feasible point is tracked, and a run cut short there is restarted from it (``max_restarts``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import minimize

from sb3_gps.costs.base import Array, check_trajectory
from sb3_gps.dynamics.base import Dynamics
from sb3_gps.ioc.features import BaseFeature, Feature, FeatureDerivatives, feature_labels
from sb3_gps.ioc.gp import DEFAULT_INDUCING_SELECTION, INDUCING_SELECTIONS, GPCost, GPLikelihood, GPParams
from sb3_gps.ioc.likelihood import validate_demos
from sb3_gps.ioc.linear import LinearFeatureCost, LinearLikelihood

logger = logging.getLogger(__name__)


class IOCOptimizationError(RuntimeError):
    """The IOC optimization could not start or did not reach its termination criterion."""


# ---------------------------------------------------------------------------------------------- regularizer
class DummyRegularizer(BaseFeature):
    """The dummy regularizer feature of §4.4: zero value and gradient, identity Hessian at every step.

    It is not a function of the state (its Hessian is "centred" on whatever trajectory it is evaluated
    on), so it only makes sense as a relaxation during IOC and never appears in a learned cost. The
    final state gets the identity state Hessian as well.

    :param ndx: tangent size; ``None`` means ``nx``.
    """

    def __init__(self, ndx: int | None = None) -> None:
        if ndx is not None and ndx < 1:
            raise ValueError(f"ndx must be >= 1, got {ndx}")
        self._ndx = ndx

    @property
    def size(self) -> int:
        """One feature."""
        return 1

    @property
    def labels(self) -> tuple[str, ...]:
        """``("regularizer",)``."""
        return ("regularizer",)

    def value(self, X: Array, U: Array) -> Array:
        """Zeros, batched: ``[..., T + 1, 1]``.

        :param X: states ``[..., T + 1, nx]``.
        :param U: controls ``[..., T, nu]``.
        :return: zeros ``[..., T + 1, 1]``.
        """
        Xa, Ua = check_trajectory(X, U)
        batch = np.broadcast_shapes(Xa.shape[:-2], Ua.shape[:-2])
        return np.zeros(batch + (Ua.shape[-2] + 1, 1))

    def evaluate(self, X: Array, U: Array) -> FeatureDerivatives:
        """Zero value and gradients, identity ``fxx`` and ``fuu``, zero ``fux``.

        :param X: states ``[T + 1, nx]``.
        :param U: controls ``[T, nu]``.
        :return: the derivative block.
        """
        Xa, Ua = check_trajectory(X, U, batched=False)
        T, nu = Ua.shape
        ndx = Xa.shape[1] if self._ndx is None else self._ndx
        return FeatureDerivatives(
            f=np.zeros((T + 1, 1)),
            fx=np.zeros((T + 1, 1, ndx)),
            fu=np.zeros((T, 1, nu)),
            fxx=np.broadcast_to(np.eye(ndx), (T + 1, 1, ndx, ndx)).copy(),
            fuu=np.broadcast_to(np.eye(nu), (T, 1, nu, nu)).copy(),
            fux=np.zeros((T, 1, nu, ndx)),
        )

    def __repr__(self) -> str:
        return "DummyRegularizer()"


# ---------------------------------------------------------------------------------------------- results
@dataclass
class _RoundState:
    """Bookkeeping of one augmented-Lagrangian round's objective evaluations."""

    best_z: Array
    best_f: float = math.inf
    evals: int = 0
    infeasible: int = 0


@dataclass
class ALRound:
    """One augmented-Lagrangian round.

    :param mu: penalty weight used in the round.
    :param lam: multiplier estimate used in the round.
    :param reg_weight: ``w_r`` at the end of the round.
    :param log_likelihood: summed log-likelihood (with the regularizer) at the end of the round.
    :param lbfgs_iterations: L-BFGS-B iterations over all restarts.
    :param evaluations: objective evaluations (including non-positive-definite trial points).
    :param infeasible_evaluations: trial points where some ``Q_uu`` was not positive definite, or where the
        gradient was not finite.
    :param restarts: L-BFGS-B restarts after runs that stopped at the undefined region.
    :param message: L-BFGS-B's message of the last run.
    """

    mu: float
    lam: float
    reg_weight: float
    log_likelihood: float
    lbfgs_iterations: int
    evaluations: int
    infeasible_evaluations: int
    restarts: int
    message: str


@dataclass
class IOCResult:
    """What :meth:`LocalIOC.fit` found.

    :param weights: learned linear weights, one per linearly weighted scalar feature (for the linear model
        ``features`` then ``linear_features``; for the GP model ``linear_features``).
    :param labels: the matching feature labels.
    :param reg_weight: final regularizer weight ``w_r`` (not part of the learned cost).
    :param reg_weight_init: ``w_r`` found by doubling.
    :param log_likelihood: summed IOC log-likelihood of the learned cost alone (``w_r = 0``); ``-inf`` if
        some ``Q_uu`` is not positive definite without the regularizer.
    :param log_likelihood_regularized: the maximized objective with the final ``w_r`` (for the GP model it
        includes the GP log-prior).
    :param num_steps: total number of demo actions.
    :param rounds: the augmented-Lagrangian rounds.
    :param converged: whether ``w_r <= reg_tol * scale`` was reached.
    :param log_prior: GP log-prior at the solution (0 for the linear model).
    :param gp: the GP parameters (``None`` for the linear model).
    """

    weights: Array
    labels: tuple[str, ...]
    reg_weight: float
    reg_weight_init: float
    log_likelihood: float
    log_likelihood_regularized: float
    num_steps: int
    rounds: list[ALRound] = field(default_factory=list)
    converged: bool = False
    log_prior: float = 0.0
    gp: GPParams | None = None


class _Objective(Protocol):
    """What the augmented-Lagrangian driver needs from a likelihood (parameters ``z``, ``w_r`` last)."""

    @property
    def num_steps(self) -> int: ...

    def value(self, z: ArrayLike) -> float: ...

    def value_and_grad(self, z: ArrayLike) -> tuple[float, Array | None]: ...

    def positive_definite(self, z: ArrayLike) -> bool: ...


# ---------------------------------------------------------------------------------------------- IOC
class LocalIOC:
    """Local inverse optimal control (thesis chapter 4) from locally optimal demonstrations.

    :param dynamics: the system the demos were recorded on (linearized along each demo).
    :param features: the cost feature blocks: weighted linearly (``"linear"``) or the GP's inputs (``"gp"``).
    :param cost_model: ``"linear"`` (a :class:`~sb3_gps.ioc.linear.LinearFeatureCost`, §4.4) or ``"gp"`` (a
        :class:`~sb3_gps.ioc.gp.GPCost`, §4.5).
    :param linear_features: extra linearly weighted feature blocks; for ``"linear"`` they are appended to
        ``features``, for ``"gp"`` they form the cost's linear part (e.g. an action penalty). The dummy
        regularizer is always added after them.
    :param init_weights: initial linear weights (one per linearly weighted scalar feature); ``None`` means
        all ones.
    :param nonnegative_weights: indices (in ``init_weights``' order) of linear weights held ``>= 0`` (default
        none). Use it for a pure penalty the demos barely excite, such as an off-road term: the local
        likelihood then hardly determines its weight, and a negative one makes the cost unbounded below away
        from the demos, where a planner will find it.
    :param reg_init: first regularizer weight tried; it is doubled until every ``Q_uu`` is positive
        definite (default 1).
    :param reg_max: give up (:class:`IOCOptimizationError`) if ``w_r`` would exceed this (default 1e8).
    :param mu_init: initial augmented-Lagrangian penalty ``mu`` on the per-step objective (default 10).
    :param min_decrease: ``mu`` is multiplied by 10 after a round unless ``w_r < min_decrease * w_r_prev``
        (``w_r_prev``: the previous round's, or the doubled initial value after the first round). The
        default 1 is §4.4's rule ("if w_r has not decreased"); it can stall, with ``w_r`` shrinking by a
        constant factor close to 1 per round, when ``mu`` is small compared with the likelihood's
        curvature in ``w_r`` (large action variances); Birgin & Martínez's 0.5 avoids that.
    :param reg_tol: stop once ``w_r <= reg_tol * scale`` (default 1e-5), where ``scale`` is the largest
        learned weight magnitude (for ``"gp"``: of the linear weights and the GP outputs ``y``).
    :param max_rounds: augmented-Lagrangian round limit (default 100).
    :param max_iter: L-BFGS-B iteration limit per run (default 1000).
    :param max_restarts: L-BFGS-B restarts per round after a run stopped at the undefined region
        (default 20).
    :param gtol: L-BFGS-B projected-gradient tolerance on the per-step objective (default 1e-9).
    :param ftol: L-BFGS-B relative objective tolerance (default 1e-12).
    :param max_inducing: ``"gp"`` only: at most this many inducing points among the demo steps (default 200;
        each objective evaluation costs ``O(max_inducing^3)``).
    :param gp_inducing_selection: ``"gp"`` only: how they are chosen, ``"even"`` (evenly in time, the default)
        or ``"farthest"`` (farthest-point sampling in the standardized GP inputs, for demos that spend little
        of their time in the states that matter); :func:`~sb3_gps.ioc.gp.select_inducing`.
    :param gp_noise: ``"gp"`` only: the kernel's input noise ``s2`` in squared feature units (default 0.1,
        for features of order 1).
    :param gp_output_scale: ``"gp"`` only: the prior scale ``sigma_y`` of the GP outputs in cost units
        (default 1, the thesis' prior; :class:`~sb3_gps.ioc.gp.GPLikelihood`). Set it to the scale of the
        linear part's cost when that is far from 1, or the prior leaves the GP term no room.
    :param gp_relative_noise: ``"gp"`` only: ``gp_noise`` is in units of each GP input's variance over the
        inducing points, as if the inputs were standardized (default ``False``: squared feature units). Use it
        when the GP inputs have very different scales; see :class:`~sb3_gps.ioc.gp.GPLikelihood`.
    :param gp_fixed_linear: ``"gp"`` only: keep the linear part at ``init_weights`` and learn only the GP term
        (with the regularizer). With the linear IOC's weights this is a residual GP on a fixed base: away from
        the demos, where the zero-mean GP term reverts to 0, the cost is the linear IOC's. Re-fitting the linear
        weights jointly lets them trade off against GP outputs that only exist near the demos (default
        ``False``: learned jointly, as in §4.5).
    :raises ValueError: on an unknown cost model, no features, or bad constants.
    """

    def __init__(
        self,
        dynamics: Dynamics,
        features: Sequence[Feature],
        cost_model: str = "linear",
        *,
        linear_features: Sequence[Feature] = (),
        init_weights: ArrayLike | None = None,
        nonnegative_weights: Sequence[int] = (),
        reg_init: float = 1.0,
        reg_max: float = 1e8,
        mu_init: float = 10.0,
        min_decrease: float = 1.0,
        reg_tol: float = 1e-5,
        max_rounds: int = 100,
        max_iter: int = 1000,
        max_restarts: int = 20,
        gtol: float = 1e-9,
        ftol: float = 1e-12,
        max_inducing: int = 200,
        gp_noise: float = 0.1,
        gp_output_scale: float = 1.0,
        gp_relative_noise: bool = False,
        gp_fixed_linear: bool = False,
        gp_inducing_selection: str = DEFAULT_INDUCING_SELECTION,
    ) -> None:
        if cost_model not in ("linear", "gp"):
            raise ValueError(f"unknown cost_model {cost_model!r}; available: 'linear', 'gp'")
        feats, lin_feats = list(features), list(linear_features)
        if not feats:
            raise ValueError("LocalIOC needs at least one feature")
        for feat in (*feats, *lin_feats):
            if not isinstance(feat, Feature):
                raise ValueError(f"{feat!r} does not follow the Feature protocol (size, labels, evaluate, value)")
        if not (0.0 < reg_init <= reg_max) or not math.isfinite(reg_max):
            raise ValueError(f"need 0 < reg_init <= reg_max < inf, got reg_init={reg_init}, reg_max={reg_max}")
        if not 0.0 < min_decrease <= 1.0:
            raise ValueError(f"min_decrease must be in (0, 1], got {min_decrease}")
        if mu_init <= 0.0 or reg_tol < 0.0 or max_rounds < 1 or max_iter < 1 or max_restarts < 0:
            raise ValueError(
                f"need mu_init > 0, reg_tol >= 0, max_rounds >= 1, max_iter >= 1, max_restarts >= 0; got "
                f"{mu_init}, {reg_tol}, {max_rounds}, {max_iter}, {max_restarts}"
            )
        if max_inducing < 1 or gp_noise < 0.0 or not math.isfinite(gp_noise):
            raise ValueError(f"need max_inducing >= 1 and a finite gp_noise >= 0, got {max_inducing}, {gp_noise}")
        if not (math.isfinite(gp_output_scale) and gp_output_scale > 0.0):
            raise ValueError(f"gp_output_scale must be a finite positive number, got {gp_output_scale}")
        if gp_inducing_selection not in INDUCING_SELECTIONS:
            raise ValueError(
                f"unknown gp_inducing_selection {gp_inducing_selection!r}; available: {', '.join(INDUCING_SELECTIONS)}"
            )
        self.dynamics = dynamics
        self.features = tuple(feats)
        self.linear_features = tuple(lin_feats)
        self.cost_model = cost_model
        linear = (*feats, *lin_feats) if cost_model == "linear" else tuple(lin_feats)
        size = sum(int(f.size) for f in linear)
        if init_weights is None:
            w0 = np.ones(size)
        else:
            w0 = np.asarray(init_weights, dtype=np.float64)
            if w0.shape != (size,) or not np.all(np.isfinite(w0)):
                raise ValueError(
                    f"init_weights must be {size} finite numbers (one per linearly weighted scalar feature), "
                    f"got {init_weights!r}"
                )
        self.init_weights = w0
        nonneg = tuple(int(i) for i in nonnegative_weights)
        if any(not 0 <= i < size for i in nonneg) or any(w0[i] < 0.0 for i in nonneg):
            raise ValueError(
                f"nonnegative_weights must index the {size} linear weights, with non-negative initial weights there; "
                f"got {tuple(nonnegative_weights)} with init_weights {w0}"
            )
        self.nonnegative_weights = nonneg
        self.reg_init = float(reg_init)
        self.reg_max = float(reg_max)
        self.mu_init = float(mu_init)
        self.min_decrease = float(min_decrease)
        self.reg_tol = float(reg_tol)
        self.max_rounds = int(max_rounds)
        self.max_iter = int(max_iter)
        self.max_restarts = int(max_restarts)
        self.gtol = float(gtol)
        self.ftol = float(ftol)
        self.max_inducing = int(max_inducing)
        self.gp_noise = float(gp_noise)
        self.gp_output_scale = float(gp_output_scale)
        self.gp_relative_noise = bool(gp_relative_noise)
        self.gp_fixed_linear = bool(gp_fixed_linear)
        self.gp_inducing_selection = gp_inducing_selection
        self.result_: IOCResult | None = None

    # ------------------------------------------------------------------ pieces
    def _initial_regularizer(self, objective: _Objective, z: Array) -> float:
        """Double ``w_r`` (the last entry of ``z``) from ``reg_init`` until every ``Q_uu`` is positive definite."""
        reg = self.reg_init
        while not objective.positive_definite(np.append(z[:-1], reg)):
            reg *= 2.0
            if reg > self.reg_max:
                raise IOCOptimizationError(
                    f"no regularizer weight up to reg_max={self.reg_max:g} makes every Q_uu positive definite "
                    f"with the initial weights {self.init_weights}; increase reg_max, pass init_weights under "
                    "which the demos are closer to local optima (e.g. positive weights on the action penalty), "
                    "or rescale the features"
                )
        return reg

    def _solve_round(
        self, objective: _Objective, z0: Array, mu: float, lam: float, frozen: slice | None = None
    ) -> tuple[Array, ALRound]:
        """Maximize ``L / n - 1/2 mu w_r^2 + lam w_r`` over ``z`` (``w_r = z[-1] >= 0``) from ``z0``, with the
        entries ``z[frozen]`` held at their values in ``z0``."""
        n = float(objective.num_steps)
        state = _RoundState(best_z=z0.copy())

        def fun(z: Array) -> tuple[float, Array]:
            state.evals += 1
            ll, g = objective.value_and_grad(z)
            # A finite value with a non-finite gradient (an overflow inside the GP's gradient) is as
            # unusable to L-BFGS-B as the undefined region, so it is treated the same way.
            if g is None or not (math.isfinite(ll) and np.all(np.isfinite(g))):
                state.infeasible += 1
                # A finite value above every feasible one makes the line search backtrack; +inf or NaN
                # would end L-BFGS-B's line search (and the run) at once.
                base = state.best_f if math.isfinite(state.best_f) else 0.0
                return base + 1.0 + abs(base), np.zeros_like(z)
            wr = z[-1]
            f = -(ll / n - 0.5 * mu * wr**2 + lam * wr)
            grad = -g / n
            grad[-1] -= -mu * wr + lam
            if f < state.best_f:
                state.best_f, state.best_z = f, z.copy()
            return f, grad

        bounds: list[tuple[float | None, float | None]] = [(None, None)] * (z0.size - 1) + [(0.0, None)]
        # The linear weights are the entries just before w_r in both cost models.
        first_weight = z0.size - 1 - self.init_weights.size
        for i in self.nonnegative_weights:
            bounds[first_weight + i] = (0.0, None)
        if frozen is not None:
            for i in range(*frozen.indices(z0.size - 1)):
                bounds[i] = (float(z0[i]), float(z0[i]))
        iters = 0
        message = ""
        z = z0.copy()
        restarts = 0
        for attempt in range(self.max_restarts + 1):
            before_f, before_infeasible = state.best_f, state.infeasible
            res = minimize(
                fun,
                z,
                jac=True,
                method="L-BFGS-B",
                bounds=bounds,
                options={"maxiter": self.max_iter, "gtol": self.gtol, "ftol": self.ftol, "maxls": 50},
            )
            iters += int(res.nit)
            message = str(res.message)
            # L-BFGS-B returns its last iterate, which may be a rejected trial point: use the best feasible.
            z = state.best_z.copy()
            hit_boundary = state.infeasible > before_infeasible
            # (Before any feasible point, before_f is +inf and any finite best_f is progress; inf - inf is NaN.)
            improved = (
                math.isfinite(state.best_f)
                if not math.isfinite(before_f)
                else state.best_f < before_f - 1e-12 * (1.0 + abs(before_f))
            )
            # Restart when the run was cut short by the undefined region, or stopped on a small relative
            # decrease (L-BFGS-B's ftol test, which the undefined region's backtracking trips) without a
            # small gradient, and it still made progress; a fresh run drops the stale curvature pairs.
            stalled = hit_boundary or "PGTOL" not in message
            if not (stalled and improved) or attempt == self.max_restarts:
                break
            restarts += 1
            logger.debug("IOC: L-BFGS-B restart %d after non-positive-definite trial points", restarts)
        value = objective.value(z)
        return z, ALRound(mu, lam, float(z[-1]), value, iters, state.evals, state.infeasible, restarts, message)

    def _augmented_lagrangian(
        self, objective: _Objective, z: Array, scale: Callable[[Array], float], frozen: slice | None = None
    ) -> tuple[Array, float, list[ALRound], bool]:
        """§4.4's schedule from ``z`` (``w_r = z[-1]`` found by doubling), ``z[frozen]`` held fixed; returns
        ``(z, w_r0, rounds, converged)``."""
        reg0 = self._initial_regularizer(objective, z)
        logger.info("IOC: initial regularizer weight %g", reg0)
        z = np.append(z[:-1], reg0)
        mu, lam = self.mu_init, 0.0
        rounds: list[ALRound] = []
        prev_reg = reg0
        for _ in range(self.max_rounds):
            z, info = self._solve_round(objective, z, mu, lam, frozen)
            rounds.append(info)
            reg = float(z[-1])
            logger.debug(
                "IOC round %d: mu=%g lambda=%g w_r=%g objective=%g", len(rounds), mu, lam, reg, info.log_likelihood
            )
            if reg <= self.reg_tol * scale(z):
                return z, reg0, rounds, True
            # §4.4: raise the penalty only when w_r did not decrease; update the multiplier with the old mu.
            new_mu = mu * 10.0 if reg >= self.min_decrease * prev_reg else mu
            lam = lam - mu * reg
            mu = new_mu
            prev_reg = reg
        return z, reg0, rounds, False

    def _finish(self, result: IOCResult, scale: float) -> None:
        self.result_ = result
        if not result.converged:
            raise IOCOptimizationError(
                f"the regularizer weight w_r={result.reg_weight:.3g} did not fall below reg_tol * scale = "
                f"{self.reg_tol * scale:.3g} in max_rounds={self.max_rounds} augmented-Lagrangian rounds; "
                "increase max_rounds or mu_init (or set min_decrease=0.5), or add features that make the demos "
                "locally optimal (e.g. an action penalty)"
            )
        if not math.isfinite(result.log_likelihood):
            logger.warning("IOC: the learned cost alone leaves some Q_uu not positive definite")

    # ------------------------------------------------------------------ fit
    def fit(self, demos: Sequence[tuple[ArrayLike, ArrayLike]]) -> LinearFeatureCost | GPCost:
        """Learn the cost from demonstrations.

        :param demos: ``(X[T + 1, nx], U[T, nu])`` pairs (lengths may differ between demos).
        :return: the learned cost without the regularizer: a :class:`~sb3_gps.ioc.linear.LinearFeatureCost`
            for ``"linear"``, a :class:`~sb3_gps.ioc.gp.GPCost` for ``"gp"``; details in :attr:`result_`.
        :raises ValueError: on bad demos (empty list, mismatched shapes, NaN or inf).
        :raises IOCOptimizationError: if no positive-definite start exists up to ``reg_max``, or ``w_r`` did
            not reach ``reg_tol * scale`` within ``max_rounds`` rounds (:attr:`result_` is set then too).
        """
        demo_arrays = validate_demos(demos, self.dynamics.nx, self.dynamics.nu)
        regularizer = DummyRegularizer(ndx=self.dynamics.ndx)
        if self.cost_model == "gp":
            return self._fit_gp(demo_arrays, regularizer)
        linear = [*self.features, *self.linear_features]
        lik = LinearLikelihood(self.dynamics, [*linear, regularizer], demo_arrays)

        def scale(z: Array) -> float:
            return float(np.max(np.abs(z[:-1])))

        z, reg0, rounds, converged = self._augmented_lagrangian(lik, np.append(self.init_weights, 0.0), scale)
        weights = z[:-1].copy()
        result = IOCResult(
            weights=weights,
            labels=feature_labels(linear),
            reg_weight=float(z[-1]),
            reg_weight_init=reg0,
            log_likelihood=lik.value(np.append(weights, 0.0)),
            log_likelihood_regularized=lik.value(z),
            num_steps=lik.num_steps,
            rounds=rounds,
            converged=converged,
        )
        self._finish(result, scale(z))
        return LinearFeatureCost(linear, weights)

    def _fit_gp(self, demos: list[tuple[Array, Array]], regularizer: DummyRegularizer) -> GPCost:
        """The §4.5 model: GP outputs, kernel parameters and linear weights, jointly."""
        lik = GPLikelihood(
            self.dynamics,
            self.features,
            [*self.linear_features, regularizer],
            demos,
            max_inducing=self.max_inducing,
            noise=self.gp_noise,
            output_scale=self.gp_output_scale,
            relative_noise=self.gp_relative_noise,
            inducing_selection=self.gp_inducing_selection,
        )
        z0 = lik.initial_point(np.append(self.init_weights, 0.0))
        # The linear weights are the last entries of z but the regularizer's.
        frozen = slice(lik.size - 1 - self.init_weights.size, lik.size - 1) if self.gp_fixed_linear else None
        z, reg0, rounds, converged = self._augmented_lagrangian(lik, z0, lik.cost_scale, frozen)
        params = lik.unpack(z)
        z_free = z.copy()
        z_free[-1] = 0.0
        ioc, prior = lik.parts(z_free)
        result = IOCResult(
            weights=params.weights[:-1].copy(),
            labels=feature_labels(self.linear_features),
            reg_weight=float(z[-1]),
            reg_weight_init=reg0,
            log_likelihood=ioc,
            log_likelihood_regularized=lik.value(z),
            num_steps=lik.num_steps,
            rounds=rounds,
            converged=converged,
            log_prior=prior,
            gp=params,
        )
        self._finish(result, lik.cost_scale(z))
        return lik.cost(z)
