"""The policy-KL penalty of the GPS trajectory optimizations (thesis §5.4.1, Algorithm 4 lines 1-10).

Constrained GPS optimizes the trajectory distribution ``q(tau)`` of one condition against the Lagrangian

    L(q) = sum_t E_q[l(x_t, u_t)] - 1/2 log|A_t| + lambda_t E_q(x_t)[KL(pi(u_t | x_t) || q(u_t | x_t))]

with ``q(u_t | x_t) = N(U_t + K_t (x_t ⊖ X_t), A_t)``. The policy enters through its (sample-averaged)
linearization ``mu_pi(x) ≈ m_t + M_t (x ⊖ X_t)`` and its covariance ``Sigma_pi``.

* **Mean pass** (Algorithm 4 lines 1-10, eqs. 5.9-5.11). With ``A_t`` fixed, the mean-dependent part of
  ``L`` is the cost plus ``lambda_t / 2 |u_t - mu_pi(x_t)|^2_{A_t^{-1}}``: exactly an iLQG problem with that
  penalty as an extra cost. Expanding it gives ``Q_uu + lambda A^{-1}``, ``Q_u - lambda A^{-1} m`` and
  ``Q_ux - lambda A^{-1} M``, i.e. eqs. 5.9 and 5.10, and the value recursion of eq. 5.11. So the mean
  pass is :class:`~sb3_gps.trajopt.ilqg.ILQG` with :class:`PolicyKLPenalty` as its ``extra_cost``. Its line
  search evaluates the penalty with the *nonlinear* policy (sample-averaged as below), which is what
  Algorithm 4 line 10 compares. The same penalty, with other weights and precisions, steers the trajectory
  optimizations of variational GPS and ISGPS towards the policy. The covariance part of ``L`` (lines
  11-21) is :mod:`sb3_gps.trajopt.covariance_pass`, used by constrained GPS only.
* **Sample-averaged policy terms** (end of §5.4.1, the approximation the thesis used instead of the exact
  Appendix C gradients): ``m_t`` and ``M_t`` are the averages of ``mu_pi`` and ``d mu_pi / dx`` over states
  drawn from ``q(x_t)``. :class:`PolicyKLPenalty` holds fixed, zero-mean tangent offsets drawn from the
  marginals and adds them to whatever mean trajectory it is evaluated on.

:func:`gaussian_kl` measures the KL divergence itself, between the policy's and the trajectory
distribution's action Gaussians.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.costs.base import BaseCost, CostDerivatives, check_trajectory
from sb3_gps.dynamics.base import Array

PolicyMean = Callable[[Array], Array]
"""``mean(X[..., nx]) -> mu[..., nu]``: the policy's mean action at states."""
PolicyMeanJacobian = Callable[[Array], tuple[Array, Array]]
"""``mean_and_jacobian(X[N, nx]) -> (mu[N, nu], d mu / d dx [N, nu, ndx])`` in the tangent space."""
StateAdd = Callable[[Array, Array], Array]
"""``state_add(x[..., nx], dx[..., ndx]) -> x ⊕ dx``."""


# ---------------------------------------------------------------------------------------------- the penalty
class PolicyKLPenalty(BaseCost):
    """``lambda_t / 2 (u_t - m_t(x_t))^T A_t^{-1} (u_t - m_t(x_t))``: the mean part of the policy constraint.

    ``m_t(x)`` is the policy mean averaged over fixed tangent offsets ``x ⊕ d_ti`` (zero offsets, or none,
    give the policy at ``x`` itself). Derivatives are Gauss-Newton in the policy (its second derivatives are
    dropped, as the thesis' linearization does) with the averaged Jacobian ``M_t``::

        l_u = lambda P r,  l_x = -lambda M^T P r,  l_uu = lambda P,  l_ux = -lambda P M,  l_xx = lambda M^T P M

    with ``r = u - m_t(x)`` and ``P = A_t^{-1}``. The final state carries no penalty.

    :param lam: dual variables ``[T]`` (non-negative).
    :param precision: ``A_t^{-1}`` ``[T, nu, nu]`` (symmetric positive semidefinite).
    :param mean: the policy mean at states (batched).
    :param mean_and_jacobian: the policy mean and its tangent-space Jacobian at a flat batch of states.
    :param state_add: ``x ⊕ dx`` of the dynamics.
    :param offsets: zero-mean tangent offsets ``[T, M, ndx]`` drawn from ``q(x_t)`` for the sample average,
        or ``None`` to linearize at the mean itself.
    :raises ValueError: on inconsistent shapes or negative duals.
    """

    def __init__(
        self,
        lam: ArrayLike,
        precision: ArrayLike,
        mean: PolicyMean,
        mean_and_jacobian: PolicyMeanJacobian,
        state_add: StateAdd,
        offsets: ArrayLike | None = None,
    ) -> None:
        self.lam = np.asarray(lam, dtype=np.float64)
        self.precision = np.asarray(precision, dtype=np.float64)
        if self.lam.ndim != 1 or np.any(self.lam < 0.0) or not np.all(np.isfinite(self.lam)):
            raise ValueError(f"lam must be a finite non-negative vector [T], got shape {self.lam.shape}")
        T = self.lam.shape[0]
        shape = self.precision.shape
        if len(shape) != 3 or shape[0] != T or shape[1] != shape[2]:
            raise ValueError(f"precision must have shape [T={T}, nu, nu], got {self.precision.shape}")
        self.offsets = None if offsets is None else np.asarray(offsets, dtype=np.float64)
        if self.offsets is not None and (self.offsets.ndim != 3 or self.offsets.shape[0] != T):
            raise ValueError(f"offsets must have shape [T={T}, M, ndx], got {self.offsets.shape}")
        self._mean = mean
        self._mean_and_jacobian = mean_and_jacobian
        self._state_add = state_add
        # lambda_t P_t, the weight of the squared residual.
        self._W = self.lam[:, None, None] * self.precision

    @property
    def horizon(self) -> int:
        """Number of penalized steps ``T``."""
        return int(self.lam.shape[0])

    def _sample_states(self, X: Array) -> Array:
        """``X_t ⊕ d_ti`` for the first ``T`` states of ``X[..., T + 1, nx]`` -> ``[..., T, M, nx]``."""
        T = self.horizon
        Xt = X[..., :T, :]
        if self.offsets is None:
            return Xt[..., None, :]
        M = self.offsets.shape[1]
        Xb = np.broadcast_to(Xt[..., None, :], Xt.shape[:-1] + (M, Xt.shape[-1]))
        return np.asarray(self._state_add(Xb, np.broadcast_to(self.offsets, Xb.shape[:-2] + self.offsets.shape[1:])))

    def averaged_mean(self, X: ArrayLike) -> Array:
        """``m_t`` along (batches of) trajectories: ``X[..., T + 1, nx] -> [..., T, nu]``.

        :param X: states.
        :return: sample-averaged policy means.
        """
        S = self._sample_states(np.asarray(X, dtype=np.float64))
        return np.mean(np.asarray(self._mean(S), dtype=np.float64), axis=-2)

    def linearization(self, X: ArrayLike) -> tuple[Array, Array]:
        """``m_t`` and the averaged Jacobian ``M_t`` along one trajectory ``X[T + 1, nx]``.

        :param X: states.
        :return: ``m[T, nu]`` and ``M[T, nu, ndx]``.
        """
        S = self._sample_states(np.asarray(X, dtype=np.float64))
        T, M_s, nx = S.shape
        mu, J = self._mean_and_jacobian(S.reshape(T * M_s, nx))
        mu = np.asarray(mu, dtype=np.float64).reshape(T, M_s, -1)
        J = np.asarray(J, dtype=np.float64).reshape(T, M_s, mu.shape[-1], -1)
        return mu.mean(axis=1), J.mean(axis=1)

    def value(self, X: Array, U: Array) -> Array:
        """Per-step penalties ``[..., T + 1]`` (the last, final-state entry is 0).

        :param X: states ``[..., T + 1, nx]``.
        :param U: controls ``[..., T, nu]``.
        :return: the penalties.
        """
        X = np.asarray(X, dtype=np.float64)
        U = np.asarray(U, dtype=np.float64)
        r = U - self.averaged_mean(X)
        per_step = 0.5 * np.einsum("...ti,tij,...tj->...t", r, self._W, r)
        return np.concatenate([per_step, np.zeros(per_step.shape[:-1] + (1,))], axis=-1)

    def evaluate(self, X: Array, U: Array) -> CostDerivatives:
        """Values and Gauss-Newton derivatives along one trajectory (see the class docstring).

        :param X: states ``[T + 1, nx]``.
        :param U: controls ``[T, nu]``.
        :return: the derivatives.
        """
        Xa, Ua = check_trajectory(X, U, batched=False)
        T = self.horizon
        if Ua.shape[0] != T:
            raise ValueError(f"PolicyKLPenalty has horizon {T}, got {Ua.shape[0]} controls")
        m, M = self.linearization(Xa)
        r = Ua - m
        W = self._W
        Wr = np.einsum("tij,tj->ti", W, r)
        ndx = M.shape[-1]
        nu = Ua.shape[1]
        l = np.zeros(T + 1)
        l[:T] = 0.5 * np.einsum("ti,ti->t", r, Wr)
        lx = np.zeros((T + 1, ndx))
        lx[:T] = -np.einsum("tia,ti->ta", M, Wr)
        lxx = np.zeros((T + 1, ndx, ndx))
        WM = W @ M
        lxx[:T] = np.swapaxes(M, 1, 2) @ WM
        return CostDerivatives(l=l, lx=lx, lu=Wr, lxx=lxx, luu=W.copy(), lux=-WM.reshape(T, nu, ndx))


def gaussian_kl(mean_p: Array, cov_p: Array, mean_q: Array, cov_q: Array) -> Array:
    """``KL(N(mean_p, cov_p) || N(mean_q, cov_q))``, batched over leading dims.

    :param mean_p: ``[..., d]``.
    :param cov_p: ``[..., d, d]``.
    :param mean_q: ``[..., d]``.
    :param cov_q: ``[..., d, d]``.
    :return: ``[...]`` (nats).
    """
    d = mean_p.shape[-1]
    lead = np.broadcast_shapes(mean_p.shape[:-1], cov_p.shape[:-2], mean_q.shape[:-1], cov_q.shape[:-2])
    Lq = np.linalg.cholesky(np.broadcast_to(cov_q, lead + (d, d)))
    Lp = np.linalg.cholesky(np.broadcast_to(cov_p, lead + (d, d)))
    diff = np.broadcast_to(mean_q - mean_p, lead + (d,))[..., None]
    sol = np.linalg.solve(Lq, diff)[..., 0]
    trace = np.sum(np.linalg.solve(Lq, Lp) ** 2, axis=(-1, -2))
    logdet_q = 2.0 * np.sum(np.log(np.diagonal(Lq, axis1=-2, axis2=-1)), axis=-1)
    logdet_p = 2.0 * np.sum(np.log(np.diagonal(Lp, axis1=-2, axis2=-1)), axis=-1)
    return 0.5 * (trace + np.sum(sol**2, axis=-1) - d + logdet_q - logdet_p)


def gaussian_kl_to_precision(mean_p: Array, cov_p: Array, mean_q: Array, precision_q: Array) -> Array:
    """``KL(N(mean_p, cov_p) || N(mean_q, precision_q^{-1}))`` from q's precision, batched over leading dims.

    Labels carry precisions; inverting a precision of 1e19 to a covariance first loses its definiteness in
    floating point, so this form never inverts. It never raises either: an element whose ``cov_p`` or
    ``precision_q`` is not positive definite (a non-positive determinant) or not finite gives NaN, for
    the caller to leave out.

    :param mean_p: ``[..., d]``.
    :param cov_p: ``[..., d, d]``.
    :param mean_q: ``[..., d]``.
    :param precision_q: ``[..., d, d]``.
    :return: ``[...]`` (nats).
    """
    d = mean_p.shape[-1]
    lead = np.broadcast_shapes(mean_p.shape[:-1], cov_p.shape[:-2], mean_q.shape[:-1], precision_q.shape[:-2])
    P = np.broadcast_to(precision_q, lead + (d, d))
    S = np.broadcast_to(cov_p, lead + (d, d))
    diff = np.broadcast_to(mean_q - mean_p, lead + (d,))
    with np.errstate(all="ignore"):
        sign_p, logdet_prec_q = np.linalg.slogdet(P)
        sign_s, logdet_p = np.linalg.slogdet(S)
        trace = np.einsum("...ij,...ji->...", P, S)
        quad = np.einsum("...i,...ij,...j->...", diff, P, diff)
        kl = 0.5 * (trace + quad - d - logdet_prec_q - logdet_p)
    return np.where((sign_p > 0) & (sign_s > 0) & np.isfinite(kl), kl, np.nan)
