"""Box-constrained quadratic programs by projected Newton (Tassa, Mansard & Todorov 2014, "Control-limited
differential dynamic programming", ICRA, Algorithm 3).

The control-limited backward pass (:mod:`sb3_gps.trajopt.backward_pass`) solves, at each step where the
unconstrained step would leave the box, ::

    min_k  1/2 k^T Q~_uu k + k^T Q_u    s.t.  lower - u_t <= k <= upper - u_t

and needs, besides ``k``, the set of *free* (not clamped) controls: the feedback ``K`` acts on those only.
Projected Newton gives both and, warm-started from the previous iteration's ``k``, usually converges in a few
iterations because the active set changes little between iLQG iterations. The same file is
``planners/ilqg/boxqp.h`` in MuJoCo MPC.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lapack

from sb3_gps.dynamics.base import Array

BoolArray = NDArray[np.bool_]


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
