"""The regularized, control-limited Riccati recursion of iLQG (thesis §3.2), as a pure function of the
expansion.

:func:`backward_pass` takes the linearized dynamics ``f_x = A_t, f_u = B_t`` and the cost expansion
``l_x, l_u, l_xx, l_uu, l_ux`` of a whole trajectory and returns the gains and the value function; it reads
no solver state, so :class:`~sb3_gps.trajopt.ilqg.ILQG`, the benchmarks and other recursions (e.g. the
feedback of a nominal that is held fixed) all call this one implementation. It is MuJoCo MPC's
``planners/ilqg/backward_pass.cc``. In tangent-space deviations::

    Q_x  = l_x  + A^T V_x'          Q_u  = l_u  + B^T V_x'
    Q_xx = l_xx + A^T V_xx' A       Q_uu = l_uu + B^T V_xx' B       Q_ux = l_ux + B^T V_xx' A

regularized on the value function (Tassa, Erez & Todorov 2012, "Synthesis and stabilization of complex
behaviors through online trajectory optimization", IROS, eq. 10)::

    Q~_uu = l_uu + B^T (V_xx' + mu I) B        Q~_ux = l_ux + B^T (V_xx' + mu I) A

gains ``k = -Q~_uu^{-1} Q_u``, ``K = -Q~_uu^{-1} Q~_ux`` and the value update with the unregularized ``Q``
(Tassa 2012 eq. 11)::

    V_x  = Q_x  + K^T Q_uu k + K^T Q_u  + Q_ux^T k
    V_xx = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K

``Q~_uu`` is tested for positive definiteness with a Cholesky factorization; on failure the pass returns
``None`` and the caller restarts it with a larger ``mu``.

**Control limits** (Tassa, Mansard & Todorov 2014, "Control-limited differential dynamic programming",
ICRA): ``k`` solves the box QP ``min_k 1/2 k^T Q~_uu k + k^T Q_u`` s.t. ``lower - u_t <= k <= upper - u_t``
(:func:`~sb3_gps.trajopt.box_qp.box_qp`, warm-started from the previous iteration's ``k``), and ``K``'s rows
of clamped controls are zero (``K_f = -Q~_ff^{-1} Q~_fx`` on the free ones). The QP is only solved where the
unconstrained ``k`` violates the box: elsewhere that ``k`` is the QP's solution. Without a QP solver the
cheaper clamp-and-zero approximation is used instead (clip the unconstrained ``k`` and zero the feedback
rows of the clipped controls).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack

from sb3_gps.dynamics.base import Array
from sb3_gps.trajopt.box_qp import BoolArray, BoxQPResult, box_qp

logger = logging.getLogger(__name__)

BoxQPSolver = Callable[[Array, Array, Array, Array, "Array | None"], BoxQPResult]
"""``solver(H, g, lower, upper, x0) -> BoxQPResult``: :func:`~sb3_gps.trajopt.box_qp.box_qp` with fixed
options (e.g. a ``functools.partial`` of it)."""


@dataclass
class BackwardPassResult:
    """Output of :func:`backward_pass`.

    :param K: feedback gains ``[T, nu, ndx]``.
    :param k: feedforward steps ``[T, nu]``.
    :param Vx: value gradients ``[T + 1, ndx]`` (entry ``T`` is the final cost's).
    :param Vxx: value Hessians ``[T + 1, ndx, ndx]``.
    :param Quu: unregularized ``Q_uu`` ``[T, nu, nu]``.
    :param Quu_reg: regularized ``Q~_uu`` ``[T, nu, nu]`` (equal to ``Quu`` when ``mu == 0``).
    :param dV: ``(sum_t k^T Q_u, 1/2 sum_t k^T Q_uu k)``; the expected change for step ``alpha`` is
        ``alpha * dV[0] + alpha**2 * dV[1]``.
    :param clamped: boolean mask ``[T, nu]`` of controls clamped at a bound.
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


def symmetrize(M: Array) -> Array:
    """``(M + M^T) / 2`` over the last two axes.

    :param M: square matrices ``[..., n, n]``.
    :return: their symmetric parts.
    """
    return 0.5 * (M + np.swapaxes(M, -1, -2))


def positive_definite_steps(Q: Array) -> BoolArray:
    """Which of the symmetric matrices ``Q [T, n, n]`` are finite and positive definite.

    :param Q: symmetric matrices ``[T, n, n]``.
    :return: ``[T]`` booleans.
    """
    finite = np.all(np.isfinite(Q), axis=(1, 2))
    ok = np.zeros(Q.shape[0], dtype=bool)
    if np.any(finite):
        ok[finite] = np.min(np.linalg.eigvalsh(Q[finite]), axis=1) > 0.0
    return ok


def backward_pass(
    fx: Array,
    fu: Array,
    lx: Array,
    lu: Array,
    lxx: Array,
    luu: Array,
    lux: Array,
    mu: float = 0.0,
    *,
    bounds: tuple[Array, Array] | None = None,
    U: Array | None = None,
    k_warm: Array | None = None,
    qp_solver: BoxQPSolver | None = box_qp,
    feedforward: bool = True,
) -> BackwardPassResult | None:
    """One regularized (and, with control bounds, control-limited) backward pass; see the module docstring.

    :param fx: state Jacobians ``A [T, ndx, ndx]``.
    :param fu: control Jacobians ``B [T, ndx, nu]``.
    :param lx: cost gradients in the state ``[T + 1, ndx]`` (entry ``T`` is the final cost's).
    :param lu: cost gradients in the control ``[T, nu]``.
    :param lxx: cost Hessians in the state ``[T + 1, ndx, ndx]``.
    :param luu: cost Hessians in the control ``[T, nu, nu]``.
    :param lux: mixed cost Hessians ``[T, nu, ndx]``.
    :param mu: value-function regularization ``mu`` (``V_xx + mu I``); 0 for none.
    :param bounds: control bounds ``(lower [nu], upper [nu])``, or ``None`` for unbounded controls.
    :param U: nominal controls ``[T, nu]``; required with ``bounds`` (the box for ``k`` is
        ``[lower - U_t, upper - U_t]``), ignored without.
    :param k_warm: warm start ``[T, nu]`` for the box QP (e.g. the previous iteration's ``k``), or ``None``.
    :param qp_solver: the box-QP solver of the control-limited steps (default
        :func:`~sb3_gps.trajopt.box_qp.box_qp` with Tassa's tolerances); ``None`` selects the clamp-and-zero
        approximation.
    :param feedforward: compute the step ``k`` (default). ``False`` gives the feedback law of a nominal
        that is held fixed: ``k = 0``, the controls that sit at a bound with ``Q_u`` pushing outward are
        clamped (the box QP's active set at the zero step), ``K_f = -Q~_ff^{-1} Q~_fx`` on the others, and
        the value update has no ``k`` terms.
    :return: the gains and value function, or ``None`` if ``Q~_uu`` (or its free block) was not positive
        definite at some step (the caller should increase ``mu``).
    :raises ValueError: on inconsistent shapes, or bounds without ``U``.
    """
    T, ndx, nu = fu.shape
    expected = {
        "fx": (fx, (T, ndx, ndx)),
        "lx": (lx, (T + 1, ndx)),
        "lu": (lu, (T, nu)),
        "lxx": (lxx, (T + 1, ndx, ndx)),
        "luu": (luu, (T, nu, nu)),
        "lux": (lux, (T, nu, ndx)),
    }
    for name, (arr, shape) in expected.items():
        if np.shape(arr) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {np.shape(arr)}")
    if bounds is not None and U is None:
        raise ValueError("the dynamics have control bounds: backward_pass needs the nominal U")
    n = ndx + nu
    F = np.concatenate((fx, fu), axis=2)  # [T, ndx, n]
    FT = np.ascontiguousarray(np.swapaxes(F, 1, 2))  # [T, n, ndx]
    # Cost Hessian and gradient in (x, u) blocks, built once for all t.
    H = np.empty((T, n, n))
    H[:, :ndx, :ndx] = lxx[:T]
    H[:, ndx:, ndx:] = luu
    H[:, ndx:, :ndx] = lux
    H[:, :ndx, ndx:] = np.swapaxes(lux, 1, 2)
    H = symmetrize(H)
    g = np.concatenate((lx[:T], lu), axis=1)
    # mu B^T [A B] for all t: the regularization of the control rows of Q (Tassa 2012 eq. 10).
    reg = mu * np.einsum("tiu,tij->tuj", fu, F) if mu > 0.0 else None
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
    Vx = np.array(lx[T], dtype=np.float64)
    Vxx = symmetrize(np.array(lxx[T], dtype=np.float64))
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
        if not feedforward:
            k = np.zeros(nu)
            if lo is not None and hi is not None:
                held = ((lo[t] >= 0.0) & (Qu > 0.0)) | ((hi[t] <= 0.0) & (Qu < 0.0))
                if held.any():
                    K_free = _free_feedback(Quu_r, Qux_r, ~held)
                    if K_free is None:
                        return None
                    K = K_free
                    clamped_all[t] = held
        elif lo is not None and hi is not None and (np.any(k < lo[t]) or np.any(k > hi[t])):
            x0 = None if k_warm is None else k_warm[t]
            k_c, K_c, clamped = _constrained_gains(Quu_r, Qux_r, Qu, k, lo[t], hi[t], x0, qp_solver)
            if k_c is None or K_c is None:
                return None
            k, K = k_c, K_c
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


def _free_feedback(Quu_r: Array, Qux_r: Array, free: BoolArray) -> Array | None:
    """``K_f = -Q~_ff^{-1} Q~_fx`` on the free controls, zero rows for the clamped ones.

    :return: ``K [nu, ndx]``, or ``None`` if the free block of ``Q~_uu`` is not positive definite.
    """
    K = np.zeros(Qux_r.shape)
    if free.any():
        chol_f, info = lapack.dpotrf(Quu_r[np.ix_(free, free)], lower=1, clean=1)
        if info != 0:
            return None
        sol, _ = lapack.dpotrs(chol_f, Qux_r[free], lower=1)
        K[free] = -sol
    return K


def _constrained_gains(
    Quu_r: Array,
    Qux_r: Array,
    Qu: Array,
    k_unc: Array,
    lo: Array,
    hi: Array,
    x0: Array | None,
    qp_solver: BoxQPSolver | None,
) -> tuple[Array | None, Array | None, BoolArray]:
    """Control-limited ``k, K`` at one step (box QP of Tassa 2014, or clamp-and-zero without a solver).

    :param x0: the box QP's warm start, or ``None``.
    :return: ``(k, K, clamped)``; ``k`` and ``K`` are ``None`` if the free-subspace Hessian was not
        positive definite.
    """
    if qp_solver is None:
        k = np.clip(k_unc, lo, hi)
        clamped = np.asarray(k != k_unc, dtype=np.bool_)
        K = -np.asarray(np.linalg.solve(Quu_r, Qux_r), dtype=np.float64)
        K[clamped] = 0.0
        return k, K, clamped
    res = qp_solver(Quu_r, Qu, lo, hi, x0)
    if res.status < 0:
        # Tassa 2014: a QP without a positive-definite free Hessian fails the backward pass. (Status 0,
        # "no descent direction", cannot mean that here: Q~_uu already passed its Cholesky test, so it
        # means the warm start is optimal to round-off and is accepted, unlike Tassa's code.)
        return None, None, ~res.free
    K_free = _free_feedback(Quu_r, Qux_r, res.free)
    if K_free is None:
        return None, None, ~res.free
    return res.x, K_free, ~res.free
