"""The covariance pass of constrained GPS (thesis §5.4.1, Algorithm 4 lines 11-21, eqs. 5.12-5.14).

With the mean of the trajectory distribution fixed (the mean pass of :mod:`sb3_gps.trajopt.policy_kl`),
:func:`covariance_pass` updates its feedback gains and covariances against the policy constraint: it
re-linearizes around the new mean, propagates the state covariances ``S_t`` forward with the current
``K_t, A_t``, and sweeps backward computing ``K_t`` by eq. 5.13 and ``A_t`` by the CARE of eq. 5.14
(:func:`solve_covariance_care`), a few times per step, then the value Hessian ``2 L_S`` of eq. 5.12. The
whole forward/backward sweep is repeated (two passes by default, as the thesis).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.costs.base import CostDerivatives
from sb3_gps.dynamics.base import Array


# ---------------------------------------------------------------------------------------------- eq. 5.14
def solve_covariance_care(Q_uu: ArrayLike, M: ArrayLike, lam: ArrayLike) -> Array:
    """The positive-definite solution ``A`` of eq. 5.14, ``A Q_uu A + (lambda - 1) A - lambda M = 0``.

    The equation is a CARE (``scipy.linalg.solve_continuous_are(a=-(lambda-1)/2 I, b=I, q=lambda M,
    r=Q_uu^{-1})`` solves it too, which the tests check). With ``Q_uu = L L^T`` and ``Y = L^T A L`` it becomes
    ``Y^2 + (lambda - 1) Y - lambda N = 0`` with ``N = L^T M L``, so ``Y`` shares ``N``'s eigenvectors and each
    eigenvalue is the positive root ``y = (-(lambda-1) + sqrt((lambda-1)^2 + 4 lambda n)) / 2``. That closed
    form is exact, batched over time, and costs one Cholesky and one symmetric eigendecomposition per step.
    ``lambda = 0`` gives the soft-optimal ``A = Q_uu^{-1}``.

    :param Q_uu: positive-definite action Hessians ``[..., nu, nu]``.
    :param M: positive-semidefinite ``Sigma_pi + r r^T + (K - M_pi) S (K - M_pi)^T`` ``[..., nu, nu]``.
    :param lam: non-negative dual variables ``[...]``.
    :return: ``A[..., nu, nu]``, symmetric positive definite where ``M`` is positive definite or
        ``lambda < 1``.
    :raises np.linalg.LinAlgError: if some ``Q_uu`` is not positive definite.
    """
    Q = np.asarray(Q_uu, dtype=np.float64)
    Mm = np.asarray(M, dtype=np.float64)
    la = np.asarray(lam, dtype=np.float64)[..., None]
    L = np.linalg.cholesky(0.5 * (Q + np.swapaxes(Q, -1, -2)))
    N = np.swapaxes(L, -1, -2) @ Mm @ L
    n, V = np.linalg.eigh(0.5 * (N + np.swapaxes(N, -1, -2)))
    n = np.maximum(n, 0.0)
    b = la - 1.0
    root = np.sqrt(b**2 + 4.0 * la * n)
    # Positive root without cancellation: for b > 0 use y = 2 lambda n / (b + root).
    with np.errstate(divide="ignore", invalid="ignore"):
        y = np.where(b > 0.0, 2.0 * la * n / np.where(b + root > 0.0, b + root, 1.0), 0.5 * (root - b))
    Y = (V * y[..., None, :]) @ np.swapaxes(V, -1, -2)
    # A = L^{-T} Y L^{-1}
    Linv = np.linalg.inv(L)
    A = np.swapaxes(Linv, -1, -2) @ Y @ Linv
    return 0.5 * (A + np.swapaxes(A, -1, -2))


# ---------------------------------------------------------------------------------------------- covariance pass
@dataclass
class CovariancePassResult:
    """Output of :func:`covariance_pass`.

    :param K: feedback gains ``[T, nu, ndx]`` (eq. 5.13).
    :param cov: conditional action covariances ``A_t`` ``[T, nu, nu]`` (eq. 5.14).
    :param state_cov: state covariances ``S_t`` ``[T + 1, ndx, ndx]`` under the returned ``K``, ``A``.
    :param regularized_steps: steps (in the last sweep) where ``Q_uu`` was not positive definite or ``A_t``
        was nearly singular, and its eigenvalues were lifted.
    :param max_change: largest relative change of ``A`` in the last sweep (convergence diagnostic).
    """

    K: Array
    cov: Array
    state_cov: Array
    regularized_steps: int
    max_change: float


def _floor_relative_eigenvalues(A: Array, rel: float) -> tuple[Array, bool]:
    """``A`` with its eigenvalues lifted to at least ``rel`` times the largest, and whether any was."""
    w, V = np.linalg.eigh(A)
    floor = max(rel * float(w[-1]), np.finfo(np.float64).tiny)
    if w[0] >= floor:
        return A, False
    return (V * np.maximum(w, floor)) @ V.T, True


def _propagate_state_cov(Ad: Array, Bd: Array, K: Array, cov: Array, S0: Array, noise: Array) -> Array:
    """``S_{t+1} = [A B] [[S, S K^T], [K S, K S K^T + A_t]] [A B]^T + F_t`` (``noise`` is ``F [T, ndx, ndx]``)."""
    T = K.shape[0]
    S = np.empty((T + 1,) + S0.shape)
    S[0] = S0
    for t in range(T):
        closed_loop = Ad[t] + Bd[t] @ K[t]
        St = closed_loop @ S[t] @ closed_loop.T + Bd[t] @ cov[t] @ Bd[t].T + noise[t]
        S[t + 1] = 0.5 * (St + St.T)
    return S


def covariance_pass(
    Ad: ArrayLike,
    Bd: ArrayLike,
    derivs: CostDerivatives,
    residual: ArrayLike,
    M_pi: ArrayLike,
    policy_cov: ArrayLike,
    lam: ArrayLike,
    K_init: ArrayLike,
    cov_init: ArrayLike,
    S0: ArrayLike,
    *,
    sweeps: int = 2,
    inner_iterations: int = 5,
    min_eig: float = 1e-8,
    min_relative_eig: float = 1e-12,
    tol: float = 1e-6,
    dynamics_cov: ArrayLike | None = None,
) -> CovariancePassResult:
    """Update ``K_t`` and ``A_t`` around a fixed mean (Algorithm 4 lines 12-21).

    In each sweep, ``S_t`` is propagated forward with the current ``K``, ``A``; then, backward from ``T``,
    ``Q = l'' + f'^T V_xx f'`` (with ``V_xx = 2 L_S`` of eq. 5.12 from the step after), and ``K_t`` (eq. 5.13)
    and ``A_t`` (eq. 5.14) are recomputed from each other ``inner_iterations`` times. ``Q_uu`` that is not
    positive definite is lifted to ``min_eig`` on its eigenvalues (the CARE needs a positive-definite
    ``Q_uu``; iLQG's mean pass has its own regularization), and ``A_t`` is kept positive definite the same
    way (``min_relative_eig``). Each lift counts in ``regularized_steps``.

    :param Ad: state Jacobians ``[T, ndx, ndx]`` at the mean.
    :param Bd: control Jacobians ``[T, ndx, nu]``.
    :param derivs: the cost's derivatives at the mean (without the policy penalty).
    :param residual: ``r_t = U_t - m_t``, mean action minus (averaged) policy mean ``[T, nu]``.
    :param M_pi: averaged policy Jacobians ``[T, nu, ndx]``.
    :param policy_cov: policy action covariance ``Sigma_pi`` ``[nu, nu]`` or ``[T, nu, nu]``.
    :param lam: dual variables ``[T]``.
    :param K_init: current feedback gains ``[T, nu, ndx]`` (they set ``S_t`` in the first sweep).
    :param cov_init: current ``A_t`` ``[T, nu, nu]``.
    :param S0: initial state covariance ``[ndx, ndx]``.
    :param sweeps: forward/backward sweeps (2, the thesis' "about 2 iterations").
    :param inner_iterations: ``K``/``A`` fixed-point iterations per step (5, the thesis' "about 5").
    :param min_eig: eigenvalue floor of ``Q_uu`` (default 1e-8).
    :param min_relative_eig: eigenvalue floor of each ``A_t``, relative to its largest eigenvalue (default
        1e-12). For ``lambda >= 1`` the CARE's solution is singular where ``M`` is (a policy covariance that
        has collapsed in some direction, or round-off), and ``A_t^{-1}`` is the next step's precision.
    :param tol: stop the inner iterations when ``A`` changes by less than this, relatively (default 1e-6).
    :param dynamics_cov: dynamics noise covariance ``F_t`` added to every ``S_{t+1}``, ``[ndx, ndx]`` or
        ``[T, ndx, ndx]`` (default ``None``: deterministic dynamics). Through the ``S_t`` it reaches ``A_t``
        (eq. 5.14 weighs the feedback mismatch ``D S_t D^T``) and with it ``K_t``.
    :return: the new ``K``, ``A`` and the state covariances under them.
    """
    Ad_a = np.asarray(Ad, dtype=np.float64)
    Bd_a = np.asarray(Bd, dtype=np.float64)
    T, ndx, nu = Bd_a.shape
    r = np.asarray(residual, dtype=np.float64)
    Mp = np.asarray(M_pi, dtype=np.float64)
    Sig = np.broadcast_to(np.asarray(policy_cov, dtype=np.float64), (T, nu, nu))
    la = np.asarray(lam, dtype=np.float64)
    K = np.array(K_init, dtype=np.float64)
    cov = np.array(cov_init, dtype=np.float64)
    S0_a = np.asarray(S0, dtype=np.float64)
    noise = np.zeros((T, ndx, ndx)) if dynamics_cov is None else np.asarray(dynamics_cov, dtype=np.float64)
    noise = np.broadcast_to(noise, (T, ndx, ndx))
    mean_term = Sig + r[:, :, None] * r[:, None, :]
    regularized = 0
    max_change = 0.0
    S = _propagate_state_cov(Ad_a, Bd_a, K, cov, S0_a, noise)
    for _ in range(max(int(sweeps), 1)):
        regularized = 0
        max_change = 0.0
        Vxx = 0.5 * (derivs.lxx[T] + derivs.lxx[T].T)
        for t in range(T - 1, -1, -1):
            At, Bt = Ad_a[t], Bd_a[t]
            VB = Vxx @ Bt
            Q_xx = derivs.lxx[t] + At.T @ Vxx @ At
            Q_uu = derivs.luu[t] + Bt.T @ VB
            Q_ux = derivs.lux[t] + VB.T @ At
            Q_uu = 0.5 * (Q_uu + Q_uu.T)
            w, V = np.linalg.eigh(Q_uu)
            lifted = bool(w[0] < min_eig)
            if lifted:
                Q_uu = (V * np.maximum(w, min_eig)) @ V.T
            A_t, floored = _floor_relative_eigenvalues(cov[t], min_relative_eig)
            lifted = lifted or floored
            for _ in range(max(int(inner_iterations), 1)):
                P = np.linalg.inv(A_t)
                lP = la[t] * P
                K_t = -np.linalg.solve(Q_uu + lP, Q_ux - lP @ Mp[t])
                D = K_t - Mp[t]
                A_new, floored = _floor_relative_eigenvalues(
                    solve_covariance_care(Q_uu, mean_term[t] + D @ S[t] @ D.T, la[t]), min_relative_eig
                )
                lifted = lifted or floored
                change = float(np.linalg.norm(A_new - A_t)) / max(float(np.linalg.norm(A_t)), 1e-300)
                A_t = A_new
                if change < tol:
                    break
            max_change = max(max_change, change)
            regularized += lifted
            P = np.linalg.inv(A_t)
            K_t = -np.linalg.solve(Q_uu + la[t] * P, Q_ux - la[t] * P @ Mp[t])
            K[t], cov[t] = K_t, A_t
            D = K_t - Mp[t]
            Vxx = Q_xx + Q_ux.T @ K_t + K_t.T @ Q_ux + K_t.T @ Q_uu @ K_t + la[t] * D.T @ P @ D
            Vxx = 0.5 * (Vxx + Vxx.T)
        S = _propagate_state_cov(Ad_a, Bd_a, K, cov, S0_a, noise)
    return CovariancePassResult(K=K, cov=cov, state_cov=S, regularized_steps=regularized, max_change=max_change)
