"""Iterative LQG (DDP with first-order dynamics, thesis §3.2) with control limits and soft-optimal output.

The algorithm follows Tassa, Erez & Todorov (2012), "Synthesis and stabilization of complex behaviors
through online trajectory optimization" (IROS), for regularization and line search, and Tassa, Mansard &
Todorov (2014), "Control-limited differential dynamic programming" (ICRA), for control limits. It is split
as MuJoCo MPC splits ``planners/ilqg/``: this module holds the solver loop and its settings
(:class:`ILQGSettings`, MJPC's ``settings.h``); the pieces it calls are pure functions in their own modules.

* **Expansion** (:meth:`ILQG.expand`): the linearized dynamics ``A_t, B_t`` (from ``dynamics.linearize``)
  and the cost expansion (from ``cost.evaluate``) along the nominal trajectory, in tangent-space
  deviations.
* **Backward pass** (:func:`~sb3_gps.trajopt.backward_pass.backward_pass`): the Riccati recursion on the
  value function regularized by ``mu`` (Tassa 2012 eqs. 10-11), with the control-limited step of Tassa 2014
  (:func:`~sb3_gps.trajopt.box_qp.box_qp`) when ``dynamics.control_bounds`` is not ``None``. Every
  commanded control is clipped to the bounds before it enters the cost and the dynamics. A pass whose
  ``Q~_uu`` is not positive definite is restarted with a larger ``mu``.
* **Line search** (:func:`~sb3_gps.trajopt.line_search.line_search`): the candidates
  ``u_t = clip(U_t + alpha k_t + K_t (x_t ⊖ X_t))`` for Tassa's ``alphas`` are rolled out in batches and
  the largest alpha whose ratio of actual to predicted decrease exceeds ``c1`` is accepted.
* **Regularization schedule** (Tassa 2012 §II-F), with ``Delta`` starting at 1::

      increase:  Delta <- max(Delta_0, Delta * Delta_0),   mu <- max(mu_min, mu * Delta)
      decrease:  Delta <- min(1 / Delta_0, Delta / Delta_0), mu <- mu * Delta if mu * Delta > mu_min else 0

  ``mu`` is increased on a failed backward pass and on a failed line search, decreased on success. The
  solver stops (``converged=False``) once ``mu > mu_max``.
* **Convergence**: the gradient test of Tassa's reference implementation, ``mean_t max_i |k_ti| /
  (|u_ti| + 1) < tol_grad`` while ``mu < grad_check_mu``, or an accepted step with relative cost
  decrease ``(J - J_new) / |J| < tol_rel_cost``, or a failed line search whose full step predicts a
  decrease below ``tol_rel_cost * |J|``.
* **Soft optimality** (thesis §3.4): after the last iteration one more backward pass at the final
  nominal trajectory (unregularized when possible) gives the controller
  ``q(u | x) = N(U + K (x ⊖ X), temperature * Q_uu^{-1})``. Its reference is the final nominal trajectory
  and its feedforward ``k`` is stored as zero: the nominal is the accepted optimum, and a nonzero ``k``
  would make the controller's mean trajectory differ from the returned ``X, U``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.costs.base import Cost, CostDerivatives
from sb3_gps.dynamics.base import Array, Dynamics
from sb3_gps.trajopt.backward_pass import BackwardPassResult, BoxQPSolver, backward_pass, symmetrize
from sb3_gps.trajopt.box_qp import BoxQPResult, box_qp
from sb3_gps.trajopt.controller import LinearGaussianController
from sb3_gps.trajopt.line_search import LineSearchResult, acceptance_ratio, line_search

__all__ = [
    "ILQG",
    "BackwardPassResult",
    "BoxQPResult",
    "ILQGIteration",
    "ILQGResult",
    "ILQGSettings",
    "ILQGTiming",
    "box_qp",
]

logger = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------- settings
def _tassa_alphas() -> tuple[float, ...]:
    return tuple(float(a) for a in 10.0 ** np.linspace(0.0, -3.0, 11))


@dataclass(frozen=True)
class ILQGSettings:
    """Every constant and switch of :class:`ILQG` (MuJoCo MPC's ``planners/ilqg/settings.h``).

    The defaults are Tassa's where he gives one. The soft controller's ``temperature`` is not a setting: it
    is the scale of the problem's cost, which the GPS algorithms calibrate per run (see :class:`ILQG`).

    :param mu_init: initial regularization ``mu`` of every solve (default 1, as Tassa's reference
        implementation; use 0 for a plain Newton/Riccati step on well-conditioned problems).
    :param mu_min: ``mu`` below which it is reset to 0, and its smallest nonzero value (default 1e-6,
        Tassa 2012).
    :param mu_max: ``mu`` above which the solver gives up (default 1e10, Tassa's implementation).
    :param delta_0: regularization growth factor ``Delta_0`` (default 2, Tassa 2012).
    :param c1: acceptance threshold on ``z = actual / expected`` reduction (default 0, Tassa 2012: any
        actual decrease along a descent direction is accepted).
    :param alphas: line-search step sizes, stored largest first (default ``10 ** linspace(0, -3, 11)``,
        Tassa 2012).
    :param line_search_batch: how many alphas are rolled out per batched call (default 4: the first call
        covers alphas 1 .. 0.13, which is where most steps are accepted; the remaining 7 are only rolled
        out if none of those is, so a typical iteration costs 4 rollouts instead of 11).
    :param line_search_from_last: start each line search one alpha above the previous iteration's
        accepted one instead of at 1 (default ``False``: Tassa 2012's order). On contact-rich systems the
        accepted alpha stays small for many iterations (about 0.01 on Walker2d) and starting at 1 rolls
        out most of the 11 candidates every iteration; this departure saves some of those rollouts, but
        alpha can then grow by only one step per iteration.
    :param tol_rel_cost: stop when an accepted step decreases the cost by less than this fraction of
        ``|J|``, or when the line search fails and the full step's predicted decrease is below it
        (default 1e-7, relative version of Tassa's ``tolFun``).
    :param tol_grad: stop when ``mean_t max_i |k_ti| / (|u_ti| + 1)`` falls below this (default 1e-4,
        Tassa's ``tolGrad``) ...
    :param grad_check_mu: ... while ``mu`` is below this (default 1e-5, Tassa's implementation: a small
        ``k`` under heavy regularization says nothing about optimality).
    :param box_qp: solve the control-limited QP of Tassa 2014 in the backward pass (default ``True``);
        ``False`` clips the unconstrained ``k`` and zeros the feedback of clipped controls instead.
    :param box_qp_max_iter: :func:`~sb3_gps.trajopt.box_qp.box_qp` Newton iteration limit (default 100).
    :param box_qp_min_grad: box-QP tolerance on the free gradient's norm (default 1e-8).
    :param box_qp_min_rel_improve: box-QP tolerance on the relative objective improvement (default 1e-8).
    :param box_qp_step_dec: backtracking factor of the box QP's Armijo search (default 0.6).
    :param box_qp_min_step: smallest box-QP step before its line search gives up (default 1e-22).
    :param box_qp_armijo: the box QP's Armijo sufficient-decrease constant (default 0.1). The six box-QP
        defaults are those of Tassa 2014's ``boxQP.m``.
    :param fd_eps: ``eps`` passed to ``dynamics.linearize`` (default 1e-6).
    :param fd_centered: ``centered`` passed to ``dynamics.linearize`` (default ``False``: one-sided
        differences cost half as many rollouts).
    :raises ValueError: if a constant is out of range.
    """

    mu_init: float = 1.0
    mu_min: float = 1e-6
    mu_max: float = 1e10
    delta_0: float = 2.0
    c1: float = 0.0
    alphas: tuple[float, ...] = field(default_factory=_tassa_alphas)
    line_search_batch: int = 4
    line_search_from_last: bool = False
    tol_rel_cost: float = 1e-7
    tol_grad: float = 1e-4
    grad_check_mu: float = 1e-5
    box_qp: bool = True
    box_qp_max_iter: int = 100
    box_qp_min_grad: float = 1e-8
    box_qp_min_rel_improve: float = 1e-8
    box_qp_step_dec: float = 0.6
    box_qp_min_step: float = 1e-22
    box_qp_armijo: float = 0.1
    fd_eps: float = 1e-6
    fd_centered: bool = False

    def __post_init__(self) -> None:
        # Plain Python scalars whatever the caller passed (ints, numpy scalars), as the solver always stored
        # them, and the alphas largest first. (The annotations are strings: ``from __future__``.)
        kinds = {"float": float, "int": int, "bool": bool}
        for f in fields(self):
            kind = kinds.get(str(f.type))
            if kind is not None:
                object.__setattr__(self, f.name, kind(getattr(self, f.name)))
        alphas = np.asarray(self.alphas, dtype=float)
        if alphas.ndim != 1 or alphas.size == 0 or np.any(alphas <= 0.0):
            raise ValueError(f"alphas must be a non-empty sequence of positive numbers, got {self.alphas}")
        object.__setattr__(self, "alphas", tuple(float(a) for a in np.sort(alphas)[::-1]))
        if self.mu_init < 0.0 or self.mu_min <= 0.0 or self.mu_max <= self.mu_min:
            raise ValueError(
                f"need mu_init >= 0, mu_min > 0 and mu_max > mu_min, got {self.mu_init}, {self.mu_min}, {self.mu_max}"
            )
        if self.delta_0 <= 1.0:
            raise ValueError(f"delta_0 must exceed 1, got {self.delta_0}")
        if not math.isfinite(self.c1):
            raise ValueError(f"c1 must be finite, got {self.c1}")
        if self.line_search_batch < 1:
            raise ValueError(f"line_search_batch must be >= 1, got {self.line_search_batch}")
        for name in ("tol_rel_cost", "tol_grad", "grad_check_mu", "box_qp_min_grad", "box_qp_min_rel_improve"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.box_qp_max_iter < 1:
            raise ValueError(f"box_qp_max_iter must be >= 1, got {self.box_qp_max_iter}")
        if not (0.0 < self.box_qp_step_dec < 1.0 and 0.0 < self.box_qp_armijo < 1.0):
            raise ValueError(
                f"box_qp_step_dec and box_qp_armijo must lie in (0, 1), got {self.box_qp_step_dec}, "
                f"{self.box_qp_armijo}"
            )
        if not (self.box_qp_min_step > 0.0 and self.fd_eps > 0.0):
            raise ValueError(f"box_qp_min_step and fd_eps must be > 0, got {self.box_qp_min_step}, {self.fd_eps}")


# ---------------------------------------------------------------------------------------------- results
@dataclass
class ILQGIteration:
    """Statistics of one iLQG iteration (one successful backward pass plus its line search).

    :param iteration: index, from 0.
    :param cost: nominal total cost after the iteration.
    :param mu: regularization of the successful backward pass.
    :param alpha: accepted step size, ``None`` if the line search failed.
    :param expected_reduction: ``-dV(alpha)`` for the accepted alpha (for the smallest alpha tried if
        none was accepted).
    :param actual_reduction: ``J - J_new`` for the accepted alpha (for the best candidate otherwise;
        ``-inf`` if every candidate was invalid).
    :param ratio: acceptance ratio ``z`` of the accepted alpha, ``None`` if none was accepted.
    :param grad_norm: ``mean_t max_i |k_ti| / (|u_ti| + 1)``.
    :param backward_failures: backward passes restarted because ``Q~_uu`` was not positive definite.
    :param candidates: candidate trajectories rolled out in the line search.
    :param invalid_candidates: candidates rejected for non-finite states, controls or cost.
    :param clamped: number of clamped control entries in the backward pass.
    """

    iteration: int
    cost: float
    mu: float
    alpha: float | None
    expected_reduction: float
    actual_reduction: float
    ratio: float | None
    grad_norm: float
    backward_failures: int
    candidates: int
    invalid_candidates: int
    clamped: int


@dataclass
class ILQGTiming:
    """Wall-clock seconds spent in each phase of :meth:`ILQG.solve`.

    :param fd: linearizing the dynamics (finite differences for MuJoCo) and expanding the cost.
    :param backward: backward passes (including restarts and the final controller pass).
    :param line_search: candidate rollouts and their costs.
    :param total: the whole solve.
    """

    fd: float = 0.0
    backward: float = 0.0
    line_search: float = 0.0
    total: float = 0.0


@dataclass
class ILQGResult:
    """Output of :meth:`ILQG.solve`.

    :param X: final nominal states ``[T + 1, nx]`` (always finite).
    :param U: final nominal controls ``[T, nu]`` (within the control bounds).
    :param controller: the soft-optimal linear-Gaussian controller around ``X, U`` (``k = 0``,
        ``cov = temperature * Q_uu^{-1}``), or ``None`` if not requested or if no positive-definite
        ``Q_uu`` could be obtained.
    :param costs: total cost of the initial trajectory and after every accepted step.
    :param iterations: per-iteration statistics.
    :param converged: whether a convergence test (gradient or relative decrease) was met.
    :param mu: the regularization when the solver stopped.
    :param timing: wall-clock breakdown.
    :param message: why the solver stopped.
    :param controller_mu: regularization of the controller's backward pass (0 if unregularized).
    :param controller_cov_regularized: ``True`` if the controller's covariance had to use the
        regularized ``Q~_uu`` because the unregularized one was not positive definite.
    :param backward: the backward pass behind :attr:`controller` (at the final trajectory); without a
        controller, the last iteration's backward pass (at the trajectory before the last step).
    :param jacobians: the dynamics Jacobians ``(A[T, ndx, ndx], B[T, ndx, nu])`` at the final trajectory
        that :attr:`controller` was built from (``None`` without a controller), so that callers propagating
        its marginals need not linearize again.
    """

    X: Array
    U: Array
    controller: LinearGaussianController | None
    costs: Array
    iterations: list[ILQGIteration]
    converged: bool
    mu: float
    timing: ILQGTiming
    message: str
    controller_mu: float = 0.0
    controller_cov_regularized: bool = False
    backward: BackwardPassResult | None = field(default=None, repr=False)
    jacobians: tuple[Array, Array] | None = field(default=None, repr=False)

    @property
    def cost(self) -> float:
        """Total cost of the returned trajectory."""
        return float(self.costs[-1])


# ---------------------------------------------------------------------------------------------- helpers
class _TotalCost:
    """``cost + extra_cost`` (both following the :class:`Cost` protocol)."""

    def __init__(self, cost: Cost, extra: Cost) -> None:
        self._cost, self._extra = cost, extra

    def evaluate(self, X: Array, U: Array) -> CostDerivatives:
        return self._cost.evaluate(X, U) + self._extra.evaluate(X, U)

    def value(self, X: Array, U: Array) -> Array:
        return np.asarray(self._cost.value(X, U), dtype=np.float64) + np.asarray(
            self._extra.value(X, U), dtype=np.float64
        )


def _qp_solver(settings: ILQGSettings) -> BoxQPSolver | None:
    """The backward pass's box-QP solver with the settings' tolerances, or ``None`` for clamp-and-zero."""
    if not settings.box_qp:
        return None
    return partial(
        box_qp,
        max_iter=settings.box_qp_max_iter,
        min_grad=settings.box_qp_min_grad,
        min_rel_improve=settings.box_qp_min_rel_improve,
        step_dec=settings.box_qp_step_dec,
        min_step=settings.box_qp_min_step,
        armijo=settings.box_qp_armijo,
    )


def _iteration_record(
    it: int,
    J: float,
    bp: BackwardPassResult,
    ls: LineSearchResult,
    alphas: Array,
    grad_norm: float,
    failures: int,
) -> ILQGIteration:
    """The statistics of an iteration that ran a line search (see :class:`ILQGIteration`)."""
    clamped = int(bp.clamped.sum())
    if ls.index is None:
        # The predicted decrease of the smallest alpha tried, and the best candidate's actual one.
        expected = -float(bp.expected_change(float(alphas[min(ls.rolled_out, alphas.size) - 1])))
        best = float(np.min(ls.costs))
        return ILQGIteration(
            it, J, bp.mu, None, expected, J - best, None, grad_norm, failures, ls.rolled_out, ls.invalid, clamped
        )
    alpha = float(alphas[ls.index])
    J_new = float(ls.costs[ls.index])
    expected = -float(bp.expected_change(alpha))
    ratio = acceptance_ratio(J, J_new, expected)
    return ILQGIteration(
        it, J_new, bp.mu, alpha, expected, J - J_new, ratio, grad_norm, failures, ls.rolled_out, ls.invalid, clamped
    )


# ---------------------------------------------------------------------------------------------- iLQG
class ILQG:
    """iLQG trajectory optimizer on a :class:`~sb3_gps.dynamics.base.Dynamics` and a
    :class:`~sb3_gps.costs.base.Cost` (see the module docstring for the algorithm).

    The solver's constants are an :class:`ILQGSettings`. The keyword arguments named after its fields
    override them (``None`` keeps the settings' value), so that ``ILQG(dyn, cost, mu_init=0.0)`` keeps
    working; the box QP's line-search constants are set through ``settings`` only.

    :param dynamics: the system; its ``linearize``, ``rollout``, ``rollout_feedback``, ``state_diff`` and
        ``control_bounds`` are used.
    :param cost: the trajectory cost.
    :param settings: the solver's constants; ``None`` means ``ILQGSettings()`` (Tassa's defaults).
    :param temperature: cost scale of the soft-optimal controller, ``cov = temperature * Q_uu^{-1}``
        (default 1, the thesis' maximum-entropy objective); 0 gives a deterministic controller. It belongs to
        the problem rather than to the solver's settings: the GPS algorithms calibrate it per run.
    :param mu_init: overrides :attr:`ILQGSettings.mu_init`.
    :param mu_min: overrides :attr:`ILQGSettings.mu_min`.
    :param mu_max: overrides :attr:`ILQGSettings.mu_max`.
    :param delta_0: overrides :attr:`ILQGSettings.delta_0`.
    :param c1: overrides :attr:`ILQGSettings.c1`.
    :param alphas: overrides :attr:`ILQGSettings.alphas` (any order; sorted largest first).
    :param line_search_batch: overrides :attr:`ILQGSettings.line_search_batch`.
    :param line_search_from_last: overrides :attr:`ILQGSettings.line_search_from_last`.
    :param tol_rel_cost: overrides :attr:`ILQGSettings.tol_rel_cost`.
    :param tol_grad: overrides :attr:`ILQGSettings.tol_grad`.
    :param grad_check_mu: overrides :attr:`ILQGSettings.grad_check_mu`.
    :param box_qp: overrides :attr:`ILQGSettings.box_qp`.
    :param box_qp_max_iter: overrides :attr:`ILQGSettings.box_qp_max_iter`.
    :param box_qp_min_grad: overrides :attr:`ILQGSettings.box_qp_min_grad`.
    :param box_qp_min_rel_improve: overrides :attr:`ILQGSettings.box_qp_min_rel_improve`.
    :param fd_eps: overrides :attr:`ILQGSettings.fd_eps`.
    :param fd_centered: overrides :attr:`ILQGSettings.fd_centered`.
    :raises ValueError: if a constant or the temperature is out of range.
    """

    def __init__(
        self,
        dynamics: Dynamics,
        cost: Cost,
        settings: ILQGSettings | None = None,
        *,
        temperature: float = 1.0,
        mu_init: float | None = None,
        mu_min: float | None = None,
        mu_max: float | None = None,
        delta_0: float | None = None,
        c1: float | None = None,
        alphas: Sequence[float] | None = None,
        line_search_batch: int | None = None,
        line_search_from_last: bool | None = None,
        tol_rel_cost: float | None = None,
        tol_grad: float | None = None,
        grad_check_mu: float | None = None,
        box_qp: bool | None = None,
        box_qp_max_iter: int | None = None,
        box_qp_min_grad: float | None = None,
        box_qp_min_rel_improve: float | None = None,
        fd_eps: float | None = None,
        fd_centered: bool | None = None,
    ) -> None:
        if temperature < 0.0 or not math.isfinite(temperature):
            raise ValueError(f"temperature must be finite and >= 0, got {temperature}")
        overrides: dict[str, Any] = {
            "mu_init": mu_init,
            "mu_min": mu_min,
            "mu_max": mu_max,
            "delta_0": delta_0,
            "c1": c1,
            "alphas": None if alphas is None else tuple(alphas),
            "line_search_batch": line_search_batch,
            "line_search_from_last": line_search_from_last,
            "tol_rel_cost": tol_rel_cost,
            "tol_grad": tol_grad,
            "grad_check_mu": grad_check_mu,
            "box_qp": box_qp,
            "box_qp_max_iter": box_qp_max_iter,
            "box_qp_min_grad": box_qp_min_grad,
            "box_qp_min_rel_improve": box_qp_min_rel_improve,
            "fd_eps": fd_eps,
            "fd_centered": fd_centered,
        }
        base = ILQGSettings() if settings is None else settings
        self.settings = replace(base, **{name: value for name, value in overrides.items() if value is not None})
        self.dynamics = dynamics
        self.cost = cost
        self.temperature = float(temperature)
        self.alphas = np.asarray(self.settings.alphas, dtype=np.float64)
        self._qp_solver = _qp_solver(self.settings)

    # ------------------------------------------------------------------ regularization schedule
    def _increase_mu(self, mu: float, delta: float) -> tuple[float, float]:
        s = self.settings
        delta = max(s.delta_0, delta * s.delta_0)
        return max(s.mu_min, mu * delta), delta

    def _decrease_mu(self, mu: float, delta: float) -> tuple[float, float]:
        s = self.settings
        delta = min(1.0 / s.delta_0, delta / s.delta_0)
        mu = mu * delta
        return (mu if mu > s.mu_min else 0.0), delta

    # ------------------------------------------------------------------ expansions
    def expand(self, X: Array, U: Array, cost: Cost | None = None) -> tuple[Array, Array, CostDerivatives]:
        """Linearize the dynamics and expand the cost along a trajectory.

        Non-finite Jacobian or derivative entries (a simulator blowing up inside a finite-difference
        perturbation) are replaced by zeros with a warning, so one bad entry cannot poison the backward
        pass.

        :param X: states ``[T + 1, nx]``.
        :param U: controls ``[T, nu]``.
        :param cost: the cost to expand; ``None`` means :attr:`cost`.
        :return: ``A[T, ndx, ndx]``, ``B[T, ndx, nu]`` and the cost derivatives.
        :raises ValueError: if the dynamics or cost return arrays of the wrong shape.
        """
        cost = self.cost if cost is None else cost
        T = U.shape[0]
        ndx, nu = self.dynamics.ndx, self.dynamics.nu
        A, B = self.dynamics.linearize(X, U, eps=self.settings.fd_eps, centered=self.settings.fd_centered)
        A = np.asarray(A, dtype=np.float64)
        B = np.asarray(B, dtype=np.float64)
        if A.shape != (T, ndx, ndx) or B.shape != (T, ndx, nu):
            raise ValueError(
                f"dynamics.linearize returned A{A.shape}, B{B.shape}; expected A{(T, ndx, ndx)}, B{(T, ndx, nu)}"
            )
        d = cost.evaluate(X, U)
        expected = {
            "l": (T + 1,),
            "lx": (T + 1, ndx),
            "lu": (T, nu),
            "lxx": (T + 1, ndx, ndx),
            "luu": (T, nu, nu),
            "lux": (T, nu, ndx),
        }
        for name, shape in expected.items():
            if np.shape(getattr(d, name)) != shape:
                raise ValueError(
                    f"cost.evaluate returned {name} of shape {np.shape(getattr(d, name))}, expected {shape}"
                )
        arrays = {"A": A, "B": B, "lx": d.lx, "lu": d.lu, "lxx": d.lxx, "luu": d.luu, "lux": d.lux}
        for name, arr in arrays.items():
            bad = ~np.isfinite(arr)
            if bad.any():
                logger.warning("iLQG: %d non-finite entries in %s replaced by 0", int(bad.sum()), name)
                arr = np.where(bad, 0.0, arr)
                if name == "A":
                    A = arr
                elif name == "B":
                    B = arr
                else:
                    setattr(d, name, arr)
        return A, B, d

    # ------------------------------------------------------------------ backward pass
    def backward_pass(
        self,
        A: Array,
        B: Array,
        derivs: CostDerivatives,
        mu: float = 0.0,
        U: Array | None = None,
        k_warm: Array | None = None,
    ) -> BackwardPassResult | None:
        """:func:`~sb3_gps.trajopt.backward_pass.backward_pass` with this solver's control bounds and box QP.

        :param A: state Jacobians ``[T, ndx, ndx]``.
        :param B: control Jacobians ``[T, ndx, nu]``.
        :param derivs: cost derivatives along the nominal trajectory.
        :param mu: value-function regularization ``mu`` (``V_xx + mu I``).
        :param U: nominal controls ``[T, nu]``; required for the control limits (the box for ``k`` is
            ``[lower - U_t, upper - U_t]``), ignored if the dynamics are unbounded.
        :param k_warm: warm start ``[T, nu]`` for the box QP (e.g. the previous iteration's ``k``).
        :return: the gains and value function, or ``None`` if ``Q~_uu`` was not positive definite at some
            step (the caller should increase ``mu``).
        :raises ValueError: on inconsistent shapes.
        """
        d = derivs
        return backward_pass(
            A,
            B,
            d.lx,
            d.lu,
            d.lxx,
            d.luu,
            d.lux,
            mu,
            bounds=self.dynamics.control_bounds,
            U=U,
            k_warm=k_warm,
            qp_solver=self._qp_solver,
        )

    def _backward_with_restarts(
        self,
        expansion: tuple[Array, Array, CostDerivatives],
        mu: float,
        delta: float,
        U: Array,
        k_warm: Array | None,
    ) -> tuple[BackwardPassResult | None, float, float, int]:
        """Backward passes from ``mu`` on, increasing ``mu`` after each failure until one succeeds or
        ``mu > mu_max``.

        :return: ``(pass or None, mu, Delta, failures)``; ``mu`` is the successful pass's, or the first
            value above ``mu_max``.
        """
        failures = 0
        while True:
            bp = self.backward_pass(*expansion, mu, U, k_warm)
            if bp is not None:
                return bp, mu, delta, failures
            failures += 1
            mu, delta = self._increase_mu(mu, delta)
            if mu > self.settings.mu_max:
                return None, mu, delta, failures

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        x0: ArrayLike,
        U_init: ArrayLike,
        extra_cost: Cost | None = None,
        max_iter: int = 100,
        compute_controller: bool = True,
        mu_init: float | None = None,
    ) -> ILQGResult:
        """Optimize a trajectory from ``x0``, starting from the open-loop controls ``U_init``.

        :param x0: initial state ``[nx]``.
        :param U_init: initial controls ``[T, nu]`` (clipped to the control bounds).
        :param extra_cost: an additional cost added to :attr:`cost` in every evaluation (e.g. GPS's
            ``-log pi(u | x)`` or penalty terms); ``None`` for none.
        :param max_iter: iteration limit (default 100).
        :param compute_controller: build the soft-optimal controller (one more linearization and
            backward pass at the final trajectory); MPC switches this off.
        :param mu_init: the first backward pass's regularization for this solve only; ``None`` (default)
            means ``settings.mu_init``. A solve warm-started near its optimum (a replanned window) wants a
            small one, so that its few iterations are not spent descending the regularization schedule.
        :return: the optimized trajectory, controller and statistics; never contains NaN.
        :raises ValueError: on wrong shapes, a negative or non-finite ``mu_init``, or if the initial
            trajectory is not finite.
        """
        t_start = time.perf_counter()
        s = self.settings
        cost: Cost = self.cost if extra_cost is None else _TotalCost(self.cost, extra_cost)
        if mu_init is not None and not (math.isfinite(mu_init) and mu_init >= 0.0):
            raise ValueError(f"mu_init must be finite and >= 0, got {mu_init}")
        x0_arr, X, U, J = self._initial_trajectory(x0, U_init, max_iter, cost)
        timing = ILQGTiming()
        costs = [J]
        stats: list[ILQGIteration] = []
        mu, delta = (s.mu_init if mu_init is None else float(mu_init)), 1.0
        converged = False
        message = f"reached max_iter={max_iter}"
        expansion: tuple[Array, Array, CostDerivatives] | None = None  # at (X, U); None when stale
        k_warm: Array | None = None
        bp: BackwardPassResult | None = None
        ls_start = 0

        for it in range(max_iter):
            if expansion is None:
                expansion = self._timed_expand(X, U, cost, timing)
            t0 = time.perf_counter()
            bp, mu, delta, failures = self._backward_with_restarts(expansion, mu, delta, U, k_warm)
            timing.backward += time.perf_counter() - t0
            if bp is None:
                message = f"mu exceeded mu_max={s.mu_max:g} in the backward pass"
                logger.debug("iLQG: %s", message)
                break
            k_warm = bp.k

            grad_norm = float(np.mean(np.max(np.abs(bp.k) / (np.abs(U) + 1.0), axis=1)))
            if grad_norm < s.tol_grad and mu < s.grad_check_mu:
                mu, delta = self._decrease_mu(mu, delta)
                converged = True
                message = f"gradient norm {grad_norm:.3g} below tol_grad={s.tol_grad:g}"
                stats.append(
                    ILQGIteration(it, J, bp.mu, None, 0.0, 0.0, None, grad_norm, failures, 0, 0, int(bp.clamped.sum()))
                )
                break

            t0 = time.perf_counter()
            ls = line_search(
                self.dynamics,
                cost,
                x0_arr,
                X,
                U,
                J,
                bp,
                self.alphas,
                batch=s.line_search_batch,
                first_index=ls_start,
                c1=s.c1,
            )
            timing.line_search += time.perf_counter() - t0
            record = _iteration_record(it, J, bp, ls, self.alphas, grad_norm, failures)
            stats.append(record)

            if ls.index is not None:
                if s.line_search_from_last:
                    # Next line search starts one alpha above this one, so alpha may grow again.
                    ls_start = max(ls.index - 1, 0)
                rel_decrease = (J - record.cost) / max(abs(J), np.finfo(float).tiny)
                X, U, J = ls.X, ls.U, record.cost
                costs.append(J)
                expansion = None
                mu, delta = self._decrease_mu(mu, delta)
                logger.debug("iLQG it %d: cost %.6g alpha %.3g mu %.3g", it, J, record.alpha, mu)
                if rel_decrease < s.tol_rel_cost:
                    converged = True
                    message = f"relative cost decrease {rel_decrease:.3g} below tol_rel_cost={s.tol_rel_cost:g}"
                    break
                continue
            # The full step's predicted decrease is below the convergence tolerance: the quadratic model
            # says there is nothing left to gain, so climbing the mu ladder to mu_max (up to ~35
            # fruitless backward passes and line searches) would only waste time. This matters in MPC,
            # where most windows start converged.
            ls_start = 0  # every alpha was tried; after a failure, start from the full step again
            full_step_expected = -float(bp.expected_change(1.0))
            if full_step_expected < s.tol_rel_cost * max(abs(J), np.finfo(float).tiny):
                converged = True
                message = (
                    f"line search failed with a predicted decrease {full_step_expected:.3g} below tol_rel_cost * |J|"
                )
                break
            mu, delta = self._increase_mu(mu, delta)
            logger.debug("iLQG it %d: line search failed, mu -> %.3g", it, mu)
            if mu > s.mu_max:
                message = f"mu exceeded mu_max={s.mu_max:g} after a failed line search"
                logger.debug("iLQG: %s", message)
                break

        controller = None
        controller_mu = 0.0
        cov_regularized = False
        final_bp: BackwardPassResult | None = bp
        if compute_controller:
            if expansion is None:
                expansion = self._timed_expand(X, U, cost, timing)
            t0 = time.perf_counter()
            controller, controller_mu, cov_regularized, final_bp = self._soft_controller(X, U, expansion, mu, k_warm)
            timing.backward += time.perf_counter() - t0
        timing.total = time.perf_counter() - t_start
        return ILQGResult(
            X=X,
            U=U,
            controller=controller,
            costs=np.asarray(costs),
            iterations=stats,
            converged=converged,
            mu=mu,
            timing=timing,
            message=message,
            controller_mu=controller_mu,
            controller_cov_regularized=cov_regularized,
            backward=final_bp,
            jacobians=(expansion[0], expansion[1]) if controller is not None and expansion is not None else None,
        )

    def _initial_trajectory(
        self, x0: ArrayLike, U_init: ArrayLike, max_iter: int, cost: Cost
    ) -> tuple[Array, Array, Array, float]:
        """Check :meth:`solve`'s arguments and roll out the initial controls, clipped to the bounds.

        :return: ``(x0, X, U, J)`` as float arrays and the total cost.
        :raises ValueError: on wrong shapes, a negative ``max_iter`` or a non-finite initial trajectory.
        """
        dyn = self.dynamics
        x0_arr = np.array(x0, dtype=np.float64)
        U = np.array(U_init, dtype=np.float64)
        if x0_arr.shape != (dyn.nx,):
            raise ValueError(f"x0 must have shape [nx={dyn.nx}], got {x0_arr.shape}")
        if U.ndim != 2 or U.shape[1] != dyn.nu or U.shape[0] < 1:
            raise ValueError(f"U_init must have shape [T >= 1, nu={dyn.nu}], got {U.shape}")
        if max_iter < 0:
            raise ValueError(f"max_iter must be >= 0, got {max_iter}")
        bounds = dyn.control_bounds
        if bounds is not None:
            U = np.clip(U, bounds[0], bounds[1])
        X = np.asarray(dyn.rollout(x0_arr, U), dtype=np.float64)
        J = float(np.sum(cost.value(X, U)))
        if not (np.all(np.isfinite(X)) and math.isfinite(J)):
            raise ValueError("the initial trajectory (x0, U_init) has non-finite states or cost")
        return x0_arr, X, U, J

    def _timed_expand(self, X: Array, U: Array, cost: Cost, timing: ILQGTiming) -> tuple[Array, Array, CostDerivatives]:
        """:meth:`expand`, its wall time added to ``timing.fd``."""
        t0 = time.perf_counter()
        expansion = self.expand(X, U, cost)
        timing.fd += time.perf_counter() - t0
        return expansion

    def _soft_controller(
        self,
        X: Array,
        U: Array,
        expansion: tuple[Array, Array, CostDerivatives],
        mu: float,
        k_warm: Array | None,
    ) -> tuple[LinearGaussianController | None, float, bool, BackwardPassResult | None]:
        """The soft-optimal controller ``N(U + K dx, temperature * Q_uu^{-1})`` at the final nominal.

        Tries an unregularized backward pass first; if ``Q_uu`` is not positive definite there, retries
        with increasing ``mu`` (from ``max(mu, mu_min)``) and takes the covariance from the unregularized
        ``Q_uu`` if that is positive definite, else from the regularized ``Q~_uu``.

        :return: ``(controller or None, mu used, covariance regularized?, backward pass)``.
        """
        bp = self.backward_pass(*expansion, 0.0, U, k_warm)
        mu_c = 0.0
        if bp is None:
            mu_c = max(mu, self.settings.mu_min)
            if mu_c <= self.settings.mu_max:
                bp, mu_c, _, _ = self._backward_with_restarts(expansion, mu_c, 1.0, U, k_warm)
        if bp is None:
            logger.warning("iLQG: no positive-definite Q_uu at the final trajectory; no controller")
            return None, mu_c, False, None
        regularized = False
        Quu = symmetrize(bp.Quu)
        try:
            np.linalg.cholesky(Quu)
        except np.linalg.LinAlgError:
            Quu = symmetrize(bp.Quu_reg)
            regularized = True
            logger.info("iLQG: unregularized Q_uu not positive definite; controller uses mu=%g", mu_c)
        if self.temperature > 0.0:
            # Lower Cholesky factor of temperature * Q_uu^{-1}.
            cov_unit = np.asarray(np.linalg.inv(Quu), dtype=np.float64)
            chol = math.sqrt(self.temperature) * np.linalg.cholesky(symmetrize(cov_unit))
        else:
            chol = np.zeros_like(Quu)
        controller = LinearGaussianController(
            X,
            U,
            bp.K,
            np.zeros_like(U),
            chol,
            state_diff=self.dynamics.state_diff,
            control_bounds=self.dynamics.control_bounds,
        )
        return controller, mu_c, regularized, bp
