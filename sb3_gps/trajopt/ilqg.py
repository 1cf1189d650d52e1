"""Iterative LQG (DDP with first-order dynamics, thesis §3.2) with control limits and soft-optimal output.

The algorithm follows Tassa, Erez & Todorov (2012), "Synthesis and stabilization of complex behaviors
through online trajectory optimization" (IROS), for regularization and line search, and Tassa, Mansard &
Todorov (2014), "Control-limited differential dynamic programming" (ICRA), for control limits:

* **Backward pass** on the linearized dynamics ``A_t, B_t`` (from ``dynamics.linearize``) and the cost
  expansion (from ``cost.evaluate``), in tangent-space deviations::

      Q_x  = l_x  + A^T V_x'          Q_u  = l_u  + B^T V_x'
      Q_xx = l_xx + A^T V_xx' A       Q_uu = l_uu + B^T V_xx' B       Q_ux = l_ux + B^T V_xx' A

  regularized on the value function (Tassa 2012 eq. 10)::

      Q~_uu = l_uu + B^T (V_xx' + mu I) B        Q~_ux = l_ux + B^T (V_xx' + mu I) A

  gains ``k = -Q~_uu^{-1} Q_u``, ``K = -Q~_uu^{-1} Q~_ux`` and the value update with the unregularized
  ``Q`` (Tassa 2012 eq. 11)::

      V_x  = Q_x  + K^T Q_uu k + K^T Q_u  + Q_ux^T k
      V_xx = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K

  ``Q~_uu`` is tested for positive definiteness with a Cholesky factorization; on failure the pass is
  restarted with a larger ``mu``.
* **Control limits** (when ``dynamics.control_bounds`` is not ``None``): every commanded control is
  clipped to the bounds before it enters the cost and the dynamics. In the backward pass ``k`` solves
  the box QP ``min_k 1/2 k^T Q~_uu k + k^T Q_u`` s.t. ``lower - u_t <= k <= upper - u_t`` with the
  projected-Newton solver of Tassa 2014 (:func:`box_qp`, warm-started from the previous iteration's
  ``k``), and ``K``'s rows of clamped controls are zero (``K_f = -Q~_ff^{-1} Q~_fx`` on the free ones).
  The QP is only solved where the unconstrained ``k`` violates the box (elsewhere that ``k`` is the QP's
  solution). ``box_qp=False`` selects the cheaper clamp-and-zero approximation instead (clip the
  unconstrained ``k`` and zero the feedback rows of the clipped controls).
* **Line search**: candidates ``u_t = clip(U_t + alpha k_t + K_t (x_t ⊖ X_t))`` for
  ``alphas = 10 ** linspace(0, -3, 11)`` are rolled out *batched* with one call of
  ``dynamics.rollout_feedback`` per chunk of ``line_search_batch`` alphas (largest first; the next chunk
  is only tried if none in the chunk is accepted), one policy per candidate so that multithreaded
  dynamics simulate each candidate start to finish on one thread, costed with one batched ``cost.value`` call, and the
  largest alpha whose ratio ``z = (J - J_new) / -dV(alpha)`` exceeds ``c1`` is accepted, with
  ``dV(alpha) = alpha sum_t k^T Q_u + alpha^2 / 2 sum_t k^T Q_uu k``. Candidates with non-finite states,
  controls or cost are rejected.
* **Regularization schedule** (Tassa 2012 §II-F), with ``Delta`` starting at 1::

      increase:  Delta <- max(Delta_0, Delta * Delta_0),   mu <- max(mu_min, mu * Delta)
      decrease:  Delta <- min(1 / Delta_0, Delta / Delta_0), mu <- mu * Delta if mu * Delta > mu_min else 0

  ``mu`` is increased on a failed backward pass and on a failed line search, decreased on success. The
  solver stops (``converged=False``) once ``mu > mu_max``.
* **Convergence**: the gradient test of Tassa's reference implementation, ``mean_t max_i |k_ti| /
  (|u_ti| + 1) < tol_grad`` while ``mu < grad_check_mu``, or an accepted step with relative cost
  decrease ``(J - J_new) / |J| < tol_rel_cost``.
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
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import lapack

from sb3_gps.costs.base import Cost, CostDerivatives
from sb3_gps.dynamics.base import Array, Dynamics
from sb3_gps.trajopt.controller import LinearGaussianController

logger = logging.getLogger(__name__)

StateDiff = Callable[[Array, Array], Array]
BoolArray = NDArray[np.bool_]


# ---------------------------------------------------------------------------------------------- box QP
@dataclass
class BoxQPResult:
    """Solution of :func:`box_qp`.

    :param x: the minimizer ``[n]``.
    :param free: boolean mask ``[n]`` of the dimensions not clamped at a bound.
    :param status: termination code of Tassa 2014's solver: ``-1`` Hessian not positive definite,
        ``0`` no descent direction, ``1`` iteration limit, ``2`` line search failed, ``4`` relative
        improvement below tolerance, ``5`` gradient below tolerance, ``6`` all dimensions clamped.
    :param iterations: Newton iterations taken.
    """

    x: Array
    free: BoolArray
    status: int
    iterations: int


def box_qp(
    H: Array,
    g: Array,
    lower: Array,
    upper: Array,
    x0: Array | None = None,
    *,
    max_iter: int = 100,
    min_grad: float = 1e-8,
    min_rel_improve: float = 1e-8,
    step_dec: float = 0.6,
    min_step: float = 1e-22,
    armijo: float = 0.1,
) -> BoxQPResult:
    """Minimize ``1/2 x^T H x + g^T x`` subject to ``lower <= x <= upper`` (projected Newton).

    A port of ``boxQP.m`` from Tassa, Mansard & Todorov (2014): Newton steps on the free subspace, with
    dimensions clamped when they sit on a bound and the gradient pushes outward, and an Armijo line
    search along the projected path. The defaults are that implementation's.

    :param H: positive-definite Hessian ``[n, n]``.
    :param g: gradient ``[n]``.
    :param lower: lower bounds ``[n]`` (may be ``-inf``).
    :param upper: upper bounds ``[n]`` (may be ``inf``).
    :param x0: warm start (clipped into the box); ``None`` starts at the box's midpoint (0 where a side
        is unbounded).
    :param max_iter: Newton iteration limit (100).
    :param min_grad: stop when the free gradient's norm falls below this (1e-8).
    :param min_rel_improve: stop when the relative objective improvement falls below this (1e-8).
    :param step_dec: backtracking factor of the Armijo search (0.6).
    :param min_step: smallest step before the line search gives up (1e-22).
    :param armijo: Armijo sufficient-decrease constant (0.1).
    :return: the solution and termination status.
    """
    n = g.shape[0]
    if x0 is None:
        # -inf + inf is NaN for a doubly unbounded dimension; those start at 0 like one-sided ones.
        with np.errstate(invalid="ignore"):
            mid = 0.5 * (lower + upper)
        x = np.where(np.isfinite(mid), mid, 0.0)
    else:
        x = np.array(x0, dtype=np.float64)
    x = np.clip(x, lower, upper)
    value = float(x @ g + 0.5 * x @ H @ x)
    clamped = np.zeros(n, dtype=bool)
    free = np.ones(n, dtype=bool)
    chol_free: Array | None = None
    status = 0
    old_value = 0.0
    it = 0
    for it in range(max_iter):  # noqa: B007 (``it`` is reported)
        if it > 0 and (old_value - value) < min_rel_improve * abs(old_value):
            status = 4
            break
        old_value = value
        grad = g + H @ x
        old_clamped = clamped
        clamped = ((x == lower) & (grad > 0.0)) | ((x == upper) & (grad < 0.0))
        free = ~clamped
        if clamped.all():
            status = 6
            break
        if it == 0 or np.any(old_clamped != clamped) or chol_free is None:
            chol_free, info = lapack.dpotrf(H[np.ix_(free, free)], lower=1, clean=1)
            if info != 0:
                status = -1
                break
        if np.linalg.norm(grad[free]) < min_grad:
            status = 5
            break
        # Newton step on the free dims with the clamped dims held at their bounds.
        grad_clamped = g + H @ (x * clamped)
        search = np.zeros(n)
        sol, _ = lapack.dpotrs(chol_free, grad_clamped[free], lower=1)
        search[free] = -sol - x[free]
        sdotg = float(search @ grad)
        if sdotg >= 0.0:
            # Numerically no descent left (status 0). H is positive definite here, so the current point is
            # optimal to round-off; callers may accept it (Tassa's code treats it as a failure).
            break
        step = 1.0
        x_new = np.clip(x + step * search, lower, upper)
        v_new = float(x_new @ g + 0.5 * x_new @ H @ x_new)
        while (v_new - value) / (step * sdotg) < armijo:
            step *= step_dec
            x_new = np.clip(x + step * search, lower, upper)
            v_new = float(x_new @ g + 0.5 * x_new @ H @ x_new)
            if step < min_step:
                status = 2
                break
        x, value = x_new, v_new
    else:
        status = 1
    return BoxQPResult(x=x, free=free, status=status, iterations=it + 1)


# ---------------------------------------------------------------------------------------------- results
@dataclass
class BackwardPassResult:
    """Output of :meth:`ILQG.backward_pass`.

    :param K: feedback gains ``[T, nu, ndx]``.
    :param k: feedforward steps ``[T, nu]``.
    :param Vx: value gradients ``[T + 1, ndx]`` (entry ``T`` is the final cost's).
    :param Vxx: value Hessians ``[T + 1, ndx, ndx]``.
    :param Quu: unregularized ``Q_uu`` ``[T, nu, nu]``.
    :param Quu_reg: regularized ``Q~_uu`` ``[T, nu, nu]`` (equal to ``Quu`` when ``mu == 0``).
    :param dV: ``(sum_t k^T Q_u, 1/2 sum_t k^T Q_uu k)``; the expected change for step ``alpha`` is
        ``alpha * dV[0] + alpha**2 * dV[1]``.
    :param clamped: boolean mask ``[T, nu]`` of controls clamped by the box QP.
    :param mu: the regularization used.
    """

    K: Array
    k: Array
    Vx: Array
    Vxx: Array
    Quu: Array
    Quu_reg: Array
    dV: tuple[float, float]
    clamped: BoolArray
    mu: float

    def expected_change(self, alpha: float | Array) -> float | Array:
        """The quadratic model's predicted cost change ``dV(alpha)`` (negative for a descent step).

        :param alpha: step size(s).
        :return: ``alpha * dV[0] + alpha**2 * dV[1]``.
        """
        return alpha * self.dV[0] + alpha**2 * self.dV[1]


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


class _CandidatePolicy:
    """Line-search policy for one step size: ``U_t + alpha k_t + K_t (x ⊖ X_t)``, clipped."""

    def __init__(
        self,
        X: Array,
        U: Array,
        K: Array,
        k: Array,
        alpha: float,
        state_diff: StateDiff,
        bounds: tuple[Array, Array] | None,
    ) -> None:
        self._X, self._K = X, K
        # The feedforward part U_t + alpha k_t for all t at once.
        self._u_ff = U + alpha * k
        self._state_diff = state_diff
        self._bounds = bounds

    @property
    def horizon(self) -> int:
        return self._u_ff.shape[0]

    def act(self, t: int, x: Array, noise: Array | None = None) -> Array:
        dx = self._state_diff(self._X[t], x)
        u = self._u_ff[t] + dx @ self._K[t].T
        if self._bounds is not None:
            u = np.clip(u, self._bounds[0], self._bounds[1])
        return u


def _symmetrize(M: Array) -> Array:
    return 0.5 * (M + np.swapaxes(M, -1, -2))


# ---------------------------------------------------------------------------------------------- iLQG
class ILQG:
    """iLQG trajectory optimizer on a :class:`~sb3_gps.dynamics.base.Dynamics` and a
    :class:`~sb3_gps.costs.base.Cost` (see the module docstring for the algorithm).

    :param dynamics: the system; its ``linearize``, ``rollout``, ``rollout_feedback``, ``state_diff`` and
        ``control_bounds`` are used.
    :param cost: the trajectory cost.
    :param temperature: cost scale of the soft-optimal controller, ``cov = temperature * Q_uu^{-1}``
        (default 1, the thesis' maximum-entropy objective); 0 gives a deterministic controller.
    :param mu_init: initial regularization ``mu`` (default 1, as Tassa's reference implementation; use 0 for
        a plain Newton/Riccati step on well-conditioned problems).
    :param mu_min: ``mu`` below which it is reset to 0 (default 1e-6, Tassa 2012).
    :param mu_max: ``mu`` above which the solver gives up (default 1e10, Tassa's implementation).
    :param delta_0: regularization growth factor ``Delta_0`` (default 2, Tassa 2012).
    :param c1: acceptance threshold on ``z = actual / expected`` reduction (default 0, Tassa 2012: any
        actual decrease along a descent direction is accepted).
    :param alphas: line-search step sizes, tried largest first; ``None`` means ``10 ** linspace(0, -3, 11)``
        (Tassa 2012).
    :param line_search_from_last: start each line search one alpha above the previous iteration's
        accepted one instead of at 1 (default ``False``: Tassa 2012's order). On contact-rich systems the
        accepted alpha stays small for many iterations (about 0.01 on Walker2d) and starting at 1 rolls
        out most of the 11 candidates every iteration; this departure saves some of those rollouts, but
        alpha can then grow by only one step per iteration.
    :param line_search_batch: how many alphas are rolled out per batched call (default 4: the first call
        covers alphas 1 .. 0.13, which is where most steps are accepted; the remaining 7 are only rolled
        out if none of those is, so a typical iteration costs 4 rollouts instead of 11).
    :param tol_rel_cost: stop when an accepted step decreases the cost by less than this fraction of
        ``|J|``, or when the line search fails and the full step's predicted decrease is below it
        (default 1e-7, relative version of Tassa's ``tolFun``).
    :param tol_grad: stop when ``mean_t max_i |k_ti| / (|u_ti| + 1)`` falls below this (default 1e-4,
        Tassa's ``tolGrad``) ...
    :param grad_check_mu: ... while ``mu`` is below this (default 1e-5, Tassa's implementation: a small
        ``k`` under heavy regularization says nothing about optimality).
    :param box_qp: solve the control-limited QP of Tassa 2014 in the backward pass (default ``True``);
        ``False`` clips the unconstrained ``k`` and zeros the feedback of clipped controls instead.
    :param box_qp_max_iter: :func:`box_qp` iteration limit (default 100).
    :param box_qp_min_grad: :func:`box_qp` gradient tolerance (default 1e-8).
    :param box_qp_min_rel_improve: :func:`box_qp` relative-improvement tolerance (default 1e-8).
    :param fd_eps: ``eps`` passed to ``dynamics.linearize`` (default 1e-6).
    :param fd_centered: ``centered`` passed to ``dynamics.linearize`` (default ``False``: one-sided
        differences cost half as many rollouts).
    :raises ValueError: if a constant is out of range.
    """

    def __init__(
        self,
        dynamics: Dynamics,
        cost: Cost,
        *,
        temperature: float = 1.0,
        mu_init: float = 1.0,
        mu_min: float = 1e-6,
        mu_max: float = 1e10,
        delta_0: float = 2.0,
        c1: float = 0.0,
        alphas: Sequence[float] | None = None,
        line_search_batch: int = 4,
        line_search_from_last: bool = False,
        tol_rel_cost: float = 1e-7,
        tol_grad: float = 1e-4,
        grad_check_mu: float = 1e-5,
        box_qp: bool = True,
        box_qp_max_iter: int = 100,
        box_qp_min_grad: float = 1e-8,
        box_qp_min_rel_improve: float = 1e-8,
        fd_eps: float = 1e-6,
        fd_centered: bool = False,
    ) -> None:
        if temperature < 0.0 or not math.isfinite(temperature):
            raise ValueError(f"temperature must be finite and >= 0, got {temperature}")
        if mu_init < 0.0 or mu_min <= 0.0 or mu_max <= mu_min:
            raise ValueError(f"need mu_init >= 0, mu_min > 0 and mu_max > mu_min, got {mu_init}, {mu_min}, {mu_max}")
        if delta_0 <= 1.0:
            raise ValueError(f"delta_0 must exceed 1, got {delta_0}")
        if line_search_batch < 1:
            raise ValueError(f"line_search_batch must be >= 1, got {line_search_batch}")
        alpha_arr = 10.0 ** np.linspace(0.0, -3.0, 11) if alphas is None else np.asarray(alphas, float)
        if alpha_arr.ndim != 1 or alpha_arr.size == 0 or np.any(alpha_arr <= 0.0):
            raise ValueError(f"alphas must be a non-empty sequence of positive numbers, got {alphas}")
        self.dynamics = dynamics
        self.cost = cost
        self.temperature = float(temperature)
        self.mu_init = float(mu_init)
        self.mu_min = float(mu_min)
        self.mu_max = float(mu_max)
        self.delta_0 = float(delta_0)
        self.c1 = float(c1)
        self.alphas = np.sort(alpha_arr)[::-1].copy()
        self.line_search_batch = int(line_search_batch)
        self.line_search_from_last = bool(line_search_from_last)
        self.tol_rel_cost = float(tol_rel_cost)
        self.tol_grad = float(tol_grad)
        self.grad_check_mu = float(grad_check_mu)
        self.box_qp = bool(box_qp)
        self.box_qp_max_iter = int(box_qp_max_iter)
        self.box_qp_min_grad = float(box_qp_min_grad)
        self.box_qp_min_rel_improve = float(box_qp_min_rel_improve)
        self.fd_eps = float(fd_eps)
        self.fd_centered = bool(fd_centered)

    # ------------------------------------------------------------------ regularization schedule
    def _increase_mu(self, mu: float, delta: float) -> tuple[float, float]:
        delta = max(self.delta_0, delta * self.delta_0)
        return max(self.mu_min, mu * delta), delta

    def _decrease_mu(self, mu: float, delta: float) -> tuple[float, float]:
        delta = min(1.0 / self.delta_0, delta / self.delta_0)
        mu = mu * delta
        return (mu if mu > self.mu_min else 0.0), delta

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
        A, B = self.dynamics.linearize(X, U, eps=self.fd_eps, centered=self.fd_centered)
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
        """One regularized (and, with control bounds, box-constrained) backward pass.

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
        T, ndx, nu = B.shape
        if A.shape != (T, ndx, ndx):
            raise ValueError(f"A must have shape {(T, ndx, ndx)}, got {A.shape}")
        bounds = self.dynamics.control_bounds
        if bounds is not None and U is None:
            raise ValueError("the dynamics have control bounds: backward_pass needs the nominal U")
        n = ndx + nu
        F = np.concatenate((A, B), axis=2)  # [T, ndx, n]
        FT = np.ascontiguousarray(np.swapaxes(F, 1, 2))  # [T, n, ndx]
        # Cost Hessian and gradient in (x, u) blocks, built once for all t.
        H = np.empty((T, n, n))
        H[:, :ndx, :ndx] = derivs.lxx[:T]
        H[:, ndx:, ndx:] = derivs.luu
        H[:, ndx:, :ndx] = derivs.lux
        H[:, :ndx, ndx:] = np.swapaxes(derivs.lux, 1, 2)
        H = _symmetrize(H)
        g = np.concatenate((derivs.lx[:T], derivs.lu), axis=1)
        # mu B^T [A B] for all t: the regularization of the control rows of Q (Tassa 2012 eq. 10).
        reg = mu * np.einsum("tiu,tij->tuj", B, F) if mu > 0.0 else None
        lo = hi = None
        if bounds is not None and U is not None:
            lo = bounds[0] - U
            hi = bounds[1] - U

        Ks = np.zeros((T, nu, ndx))
        ks = np.zeros((T, nu))
        Vxs = np.empty((T + 1, ndx))
        Vxxs = np.empty((T + 1, ndx, ndx))
        Quus = np.empty((T, nu, nu))
        Quus_reg = np.empty((T, nu, nu))
        clamped_all = np.zeros((T, nu), dtype=bool)
        Vx = np.array(derivs.lx[T], dtype=np.float64)
        Vxx = _symmetrize(np.array(derivs.lxx[T], dtype=np.float64))
        Vxs[T], Vxxs[T] = Vx, Vxx
        dV1 = 0.0
        dV2 = 0.0
        rhs = np.empty((nu, 1 + ndx))
        potrf, potrs = lapack.dpotrf, lapack.dpotrs
        for t in range(T - 1, -1, -1):
            FTt = FT[t]
            Q = H[t] + (FTt @ Vxx) @ F[t]
            q = g[t] + FTt @ Vx
            Qx, Qu = q[:ndx], q[ndx:]
            Qxx, Quu, Qux = Q[:ndx, :ndx], Q[ndx:, ndx:], Q[ndx:, :ndx]
            if reg is not None:
                Qu_rows = Q[ndx:] + reg[t]
                Quu_r, Qux_r = Qu_rows[:, ndx:], Qu_rows[:, :ndx]
            else:
                Quu_r, Qux_r = Quu, Qux
            chol, info = potrf(Quu_r, lower=1, clean=0)
            if info != 0:
                logger.debug("iLQG backward pass: Q_uu not positive definite at t=%d (mu=%g)", t, mu)
                return None
            rhs[:, 0] = Qu
            rhs[:, 1:] = Qux_r
            sol, _ = potrs(chol, rhs, lower=1)
            k = -sol[:, 0]
            K = -sol[:, 1:]
            if lo is not None and hi is not None and (np.any(k < lo[t]) or np.any(k > hi[t])):
                k, K, clamped = self._constrained_gains(Quu_r, Qux_r, Qu, k, lo[t], hi[t], k_warm, t)
                if k is None or K is None:
                    return None
                clamped_all[t] = clamped
            Quu_k = Quu @ k
            Vx = Qx + K.T @ (Quu_k + Qu) + Qux.T @ k
            KtQux = K.T @ Qux
            Vxx = Qxx + K.T @ Quu @ K + KtQux + KtQux.T
            Vxx = 0.5 * (Vxx + Vxx.T)
            dV1 += float(k @ Qu)
            dV2 += 0.5 * float(k @ Quu_k)
            Ks[t], ks[t], Vxs[t], Vxxs[t] = K, k, Vx, Vxx
            Quus[t], Quus_reg[t] = Quu, Quu_r
        return BackwardPassResult(
            K=Ks,
            k=ks,
            Vx=Vxs,
            Vxx=Vxxs,
            Quu=Quus,
            Quu_reg=Quus_reg,
            dV=(dV1, dV2),
            clamped=clamped_all,
            mu=mu,
        )

    def _constrained_gains(
        self,
        Quu_r: Array,
        Qux_r: Array,
        Qu: Array,
        k_unc: Array,
        lo: Array,
        hi: Array,
        k_warm: Array | None,
        t: int,
    ) -> tuple[Array | None, Array | None, BoolArray]:
        """Control-limited ``k, K`` at one step (box QP of Tassa 2014, or clamp-and-zero).

        :return: ``(k, K, clamped)``; ``k`` and ``K`` are ``None`` if the free-subspace Hessian was not
            positive definite.
        """
        nu, ndx = Qux_r.shape
        if not self.box_qp:
            k = np.clip(k_unc, lo, hi)
            clamped = np.asarray(k != k_unc, dtype=np.bool_)
            K = -np.asarray(np.linalg.solve(Quu_r, Qux_r), dtype=np.float64)
            K[clamped] = 0.0
            return k, K, clamped
        x0 = None if k_warm is None else k_warm[t]
        res = box_qp(
            Quu_r,
            Qu,
            lo,
            hi,
            x0,
            max_iter=self.box_qp_max_iter,
            min_grad=self.box_qp_min_grad,
            min_rel_improve=self.box_qp_min_rel_improve,
        )
        if res.status < 0:
            # Tassa 2014: a QP without a positive-definite free Hessian fails the backward pass. (Status 0,
            # "no descent direction", cannot mean that here: Q~_uu already passed its Cholesky test, so it
            # means the warm start is optimal to round-off and is accepted, unlike Tassa's code.)
            return None, None, ~res.free
        K = np.zeros((nu, ndx))
        free = res.free
        if free.any():
            chol_f, info = lapack.dpotrf(Quu_r[np.ix_(free, free)], lower=1, clean=1)
            if info != 0:
                return None, None, ~free
            sol, _ = lapack.dpotrs(chol_f, Qux_r[free], lower=1)
            K[free] = -sol
        return res.x, K, ~free

    # ------------------------------------------------------------------ line search
    def _line_search(
        self,
        x0: Array,
        X: Array,
        U: Array,
        J: float,
        bp: BackwardPassResult,
        cost: Cost,
        first_index: int = 0,
    ) -> tuple[int | None, Array, Array, Array, int, int]:
        """Batched line search over Tassa's alphas.

        The first batch is the ``line_search_batch`` alphas from ``first_index`` on (0, i.e. Tassa's
        order, unless ``line_search_from_last``); if none of them is accepted, the remaining alphas follow
        in batches, largest first.

        :param first_index: index into :attr:`alphas` where the first batch starts.
        :return: ``(index of accepted alpha or None, X_new, U_new, candidate costs, candidates rolled
            out, invalid candidates)``; the arrays are the accepted candidate's (the nominal if none).
        """
        nx = x0.shape[0]
        bounds = self.dynamics.control_bounds
        state_diff = self.dynamics.state_diff
        all_costs = np.full(self.alphas.size, np.inf)
        n_rolled = 0
        n_invalid = 0
        n_alpha = self.alphas.size
        first = min(max(int(first_index), 0), n_alpha - 1)
        head = list(range(first, min(n_alpha, first + self.line_search_batch)))
        rest = [i for i in range(n_alpha) if i not in head]
        batches = [head] + [rest[j : j + self.line_search_batch] for j in range(0, len(rest), self.line_search_batch)]
        for batch in batches:
            if not batch:
                continue
            idx = np.asarray(batch)
            chunk = self.alphas[idx]
            # One policy per candidate, so that multithreaded dynamics can run each over the whole horizon.
            policies = [_CandidatePolicy(X, U, bp.K, bp.k, float(a), state_diff, bounds) for a in chunk]
            x0s = np.broadcast_to(x0, (chunk.size, nx)).copy()
            # Diverging candidates are expected (they are rejected), so silence their overflow warnings.
            with np.errstate(all="ignore"):
                Xc, Uc = self.dynamics.rollout_feedback(x0s, policies)
                Xc = np.asarray(Xc, dtype=np.float64)
                Uc = np.asarray(Uc, dtype=np.float64)
                valid = np.all(np.isfinite(Xc), axis=(1, 2)) & np.all(np.isfinite(Uc), axis=(1, 2))
                # Cost only finite candidates: a cost may not cope with NaN states.
                Jc = np.full(chunk.size, np.inf)
                if valid.any():
                    Jc[valid] = np.sum(cost.value(Xc[valid], Uc[valid]), axis=-1)
            Jc[~np.isfinite(Jc)] = np.inf
            n_rolled += chunk.size
            n_invalid += int(np.sum(~np.isfinite(Jc)))
            all_costs[idx] = Jc
            for i, alpha in enumerate(chunk):
                if not np.isfinite(Jc[i]):
                    continue
                expected = -float(bp.expected_change(float(alpha)))
                # Tassa's implementation: without a predicted decrease, accept any actual decrease.
                z = (J - Jc[i]) / expected if expected > 0.0 else float(np.sign(J - Jc[i]))
                if z > self.c1:
                    return int(idx[i]), Xc[i].copy(), Uc[i].copy(), all_costs, n_rolled, n_invalid
        return None, X, U, all_costs, n_rolled, n_invalid

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        x0: ArrayLike,
        U_init: ArrayLike,
        extra_cost: Cost | None = None,
        max_iter: int = 100,
        compute_controller: bool = True,
    ) -> ILQGResult:
        """Optimize a trajectory from ``x0``, starting from the open-loop controls ``U_init``.

        :param x0: initial state ``[nx]``.
        :param U_init: initial controls ``[T, nu]`` (clipped to the control bounds).
        :param extra_cost: an additional cost added to :attr:`cost` in every evaluation (e.g. GPS's
            ``-log pi(u | x)`` or penalty terms); ``None`` for none.
        :param max_iter: iteration limit (default 100).
        :param compute_controller: build the soft-optimal controller (one more linearization and
            backward pass at the final trajectory); MPC switches this off.
        :return: the optimized trajectory, controller and statistics; never contains NaN.
        :raises ValueError: on wrong shapes or if the initial trajectory is not finite.
        """
        t_start = time.perf_counter()
        dyn = self.dynamics
        x0_arr = np.array(x0, dtype=np.float64)
        U = np.array(U_init, dtype=np.float64)
        if x0_arr.shape != (dyn.nx,):
            raise ValueError(f"x0 must have shape [nx={dyn.nx}], got {x0_arr.shape}")
        if U.ndim != 2 or U.shape[1] != dyn.nu or U.shape[0] < 1:
            raise ValueError(f"U_init must have shape [T >= 1, nu={dyn.nu}], got {U.shape}")
        if max_iter < 0:
            raise ValueError(f"max_iter must be >= 0, got {max_iter}")
        cost: Cost = self.cost if extra_cost is None else _TotalCost(self.cost, extra_cost)
        bounds = dyn.control_bounds
        if bounds is not None:
            U = np.clip(U, bounds[0], bounds[1])
        X = np.asarray(dyn.rollout(x0_arr, U), dtype=np.float64)
        J = float(np.sum(cost.value(X, U)))
        if not (np.all(np.isfinite(X)) and math.isfinite(J)):
            raise ValueError("the initial trajectory (x0, U_init) has non-finite states or cost")

        timing = ILQGTiming()
        costs = [J]
        stats: list[ILQGIteration] = []
        mu, delta = self.mu_init, 1.0
        converged = False
        message = f"reached max_iter={max_iter}"
        need_expansion = True
        A = B = None
        derivs: CostDerivatives | None = None
        k_warm: Array | None = None
        bp: BackwardPassResult | None = None
        ls_start = 0

        for it in range(max_iter):
            if need_expansion:
                t0 = time.perf_counter()
                A, B, derivs = self.expand(X, U, cost)
                timing.fd += time.perf_counter() - t0
                need_expansion = False
            assert A is not None and B is not None and derivs is not None

            # Backward pass, restarted with larger mu while Q~_uu is not positive definite.
            t0 = time.perf_counter()
            failures = 0
            bp = None
            while True:
                bp = self.backward_pass(A, B, derivs, mu, U, k_warm)
                if bp is not None:
                    break
                failures += 1
                mu, delta = self._increase_mu(mu, delta)
                if mu > self.mu_max:
                    break
            timing.backward += time.perf_counter() - t0
            if bp is None:
                message = f"mu exceeded mu_max={self.mu_max:g} in the backward pass"
                logger.debug("iLQG: %s", message)
                break
            k_warm = bp.k

            grad_norm = float(np.mean(np.max(np.abs(bp.k) / (np.abs(U) + 1.0), axis=1)))
            if grad_norm < self.tol_grad and mu < self.grad_check_mu:
                mu, delta = self._decrease_mu(mu, delta)
                converged = True
                message = f"gradient norm {grad_norm:.3g} below tol_grad={self.tol_grad:g}"
                stats.append(
                    ILQGIteration(it, J, bp.mu, None, 0.0, 0.0, None, grad_norm, failures, 0, 0, int(bp.clamped.sum()))
                )
                break

            t0 = time.perf_counter()
            idx, X_new, U_new, Jc, n_rolled, n_invalid = self._line_search(
                x0_arr, X, U, J, bp, cost, first_index=ls_start
            )
            timing.line_search += time.perf_counter() - t0

            if idx is not None:
                alpha = float(self.alphas[idx])
                if self.line_search_from_last:
                    # Next line search starts one alpha above this one, so alpha may grow again.
                    ls_start = max(idx - 1, 0)
                J_new = float(Jc[idx])
                expected = -float(bp.expected_change(alpha))
                ratio = (J - J_new) / expected if expected > 0.0 else float(np.sign(J - J_new))
                stats.append(
                    ILQGIteration(
                        it,
                        J_new,
                        bp.mu,
                        alpha,
                        expected,
                        J - J_new,
                        ratio,
                        grad_norm,
                        failures,
                        n_rolled,
                        n_invalid,
                        int(bp.clamped.sum()),
                    )
                )
                rel_decrease = (J - J_new) / max(abs(J), np.finfo(float).tiny)
                X, U, J = X_new, U_new, J_new
                costs.append(J)
                need_expansion = True
                mu, delta = self._decrease_mu(mu, delta)
                logger.debug("iLQG it %d: cost %.6g alpha %.3g mu %.3g", it, J, alpha, mu)
                if rel_decrease < self.tol_rel_cost:
                    converged = True
                    message = f"relative cost decrease {rel_decrease:.3g} below tol_rel_cost={self.tol_rel_cost:g}"
                    break
            else:
                best = float(np.min(Jc))
                expected = -float(bp.expected_change(float(self.alphas[min(n_rolled, self.alphas.size) - 1])))
                stats.append(
                    ILQGIteration(
                        it,
                        J,
                        bp.mu,
                        None,
                        expected,
                        J - best,
                        None,
                        grad_norm,
                        failures,
                        n_rolled,
                        n_invalid,
                        int(bp.clamped.sum()),
                    )
                )
                # The full step's predicted decrease is below the convergence tolerance: the quadratic model
                # says there is nothing left to gain, so climbing the mu ladder to mu_max (up to ~35
                # fruitless backward passes and line searches) would only waste time. This matters in MPC,
                # where most windows start converged.
                ls_start = 0  # every alpha was tried; after a failure, start from the full step again
                full_step_expected = -float(bp.expected_change(1.0))
                if full_step_expected < self.tol_rel_cost * max(abs(J), np.finfo(float).tiny):
                    converged = True
                    message = (
                        f"line search failed with a predicted decrease {full_step_expected:.3g} below "
                        f"tol_rel_cost * |J|"
                    )
                    break
                mu, delta = self._increase_mu(mu, delta)
                logger.debug("iLQG it %d: line search failed, mu -> %.3g", it, mu)
                if mu > self.mu_max:
                    message = f"mu exceeded mu_max={self.mu_max:g} after a failed line search"
                    logger.debug("iLQG: %s", message)
                    break

        controller = None
        controller_mu = 0.0
        cov_regularized = False
        final_bp: BackwardPassResult | None = bp
        if compute_controller:
            if need_expansion or A is None or derivs is None:
                t0 = time.perf_counter()
                A, B, derivs = self.expand(X, U, cost)
                timing.fd += time.perf_counter() - t0
            assert A is not None and B is not None and derivs is not None
            t0 = time.perf_counter()
            controller, controller_mu, cov_regularized, final_bp = self._soft_controller(X, U, A, B, derivs, mu, k_warm)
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
            jacobians=(A, B) if controller is not None and A is not None and B is not None else None,
        )

    def _soft_controller(
        self,
        X: Array,
        U: Array,
        A: Array,
        B: Array,
        derivs: CostDerivatives,
        mu: float,
        k_warm: Array | None,
    ) -> tuple[LinearGaussianController | None, float, bool, BackwardPassResult | None]:
        """The soft-optimal controller ``N(U + K dx, temperature * Q_uu^{-1})`` at the final nominal.

        Tries an unregularized backward pass first; if ``Q_uu`` is not positive definite there, retries
        with increasing ``mu`` (from ``max(mu, mu_min)``) and takes the covariance from the unregularized
        ``Q_uu`` if that is positive definite, else from the regularized ``Q~_uu``.

        :return: ``(controller or None, mu used, covariance regularized?, backward pass)``.
        """
        bp = self.backward_pass(A, B, derivs, 0.0, U, k_warm)
        mu_c, delta = 0.0, 1.0
        if bp is None:
            mu_c = max(mu, self.mu_min)
            while bp is None and mu_c <= self.mu_max:
                bp = self.backward_pass(A, B, derivs, mu_c, U, k_warm)
                if bp is None:
                    mu_c, delta = self._increase_mu(mu_c, delta)
        if bp is None:
            logger.warning("iLQG: no positive-definite Q_uu at the final trajectory; no controller")
            return None, mu_c, False, None
        regularized = False
        Quu = _symmetrize(bp.Quu)
        try:
            np.linalg.cholesky(Quu)
        except np.linalg.LinAlgError:
            Quu = _symmetrize(bp.Quu_reg)
            regularized = True
            logger.info("iLQG: unregularized Q_uu not positive definite; controller uses mu=%g", mu_c)
        if self.temperature > 0.0:
            # Lower Cholesky factor of temperature * Q_uu^{-1}.
            cov_unit = np.asarray(np.linalg.inv(Quu), dtype=np.float64)
            chol = math.sqrt(self.temperature) * np.linalg.cholesky(_symmetrize(cov_unit))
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
