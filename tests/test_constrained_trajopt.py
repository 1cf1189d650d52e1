"""Constrained trajectory optimization (thesis §5.4.1): the CARE of eq. 5.14, the policy penalty's
derivatives, and the covariance pass checked against independent computations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import solve_continuous_are

from sb3_gps.costs.base import CostDerivatives
from sb3_gps.trajopt.covariance_pass import covariance_pass, solve_covariance_care
from sb3_gps.trajopt.policy_kl import PolicyKLPenalty, gaussian_kl

RNG = np.random.default_rng(0)


def _spd(rng, n, scale=1.0):
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T + n * np.eye(n)) / n


@pytest.mark.parametrize("lam", [0.0, 0.3, 1.0, 7.5, 1e4])
def test_care_closed_form_solves_eq_5_14_and_matches_scipy(lam):
    rng = np.random.default_rng(int(lam * 10) + 1)
    nu = 3
    Q = _spd(rng, nu, 2.0)
    M = _spd(rng, nu, 0.5)
    A = solve_covariance_care(Q, M, lam)
    residual = A @ Q @ A + (lam - 1.0) * A - lam * M
    assert np.max(np.abs(residual)) < 1e-9 * max(1.0, lam) * np.max(np.abs(M))
    assert np.all(np.linalg.eigvalsh(A) > 0)
    # scipy's CARE a^T X + X a - X b r^-1 b^T X + q = 0 with a = -(lam-1)/2 I, b = I, r = Q^-1, q = lam M.
    X = solve_continuous_are(-(lam - 1.0) / 2.0 * np.eye(nu), np.eye(nu), lam * M, np.linalg.inv(Q))
    np.testing.assert_allclose(A, X, rtol=1e-7, atol=1e-10)
    if lam == 0.0:
        np.testing.assert_allclose(A, np.linalg.inv(Q), rtol=1e-12)


def test_care_is_batched_over_time():
    rng = np.random.default_rng(3)
    Q = np.stack([_spd(rng, 2) for _ in range(4)])
    M = np.stack([_spd(rng, 2) for _ in range(4)])
    lam = np.array([0.0, 0.5, 2.0, 30.0])
    A = solve_covariance_care(Q, M, lam)
    for t in range(4):
        np.testing.assert_allclose(A[t], solve_covariance_care(Q[t], M[t], lam[t]), rtol=1e-12)


def test_gaussian_kl_matches_monte_carlo_free_formula():
    rng = np.random.default_rng(4)
    d = 3
    mp, mq = rng.normal(size=d), rng.normal(size=d)
    Cp, Cq = _spd(rng, d), _spd(rng, d)
    # Independent evaluation of the closed form with explicit inverses and determinants.
    iq = np.linalg.inv(Cq)
    ref = 0.5 * (np.trace(iq @ Cp) + (mq - mp) @ iq @ (mq - mp) - d + np.log(np.linalg.det(Cq) / np.linalg.det(Cp)))
    assert gaussian_kl(mp, Cp, mq, Cq) == pytest.approx(ref, rel=1e-12)
    assert gaussian_kl(mp, Cp, mp, Cp) == pytest.approx(0.0, abs=1e-12)


class _LinearPolicy:
    """mu(x) = G x + h: its Gauss-Newton expansion is exact."""

    def __init__(self, G, h):
        self.G, self.h = G, h

    def mean(self, X):
        return X @ self.G.T + self.h

    def mean_and_jacobian(self, X):
        return self.mean(X), np.broadcast_to(self.G, X.shape[:-1] + self.G.shape).copy()


def _penalty(T=5, nx=3, nu=2, offsets=None, seed=5):
    rng = np.random.default_rng(seed)
    pol = _LinearPolicy(rng.normal(size=(nu, nx)), rng.normal(size=nu))
    lam = rng.uniform(0.1, 2.0, T)
    prec = np.stack([_spd(rng, nu) for _ in range(T)])
    return PolicyKLPenalty(lam, prec, pol.mean, pol.mean_and_jacobian, lambda x, dx: x + dx, offsets), pol, rng


def test_policy_penalty_derivatives_equal_finite_differences():
    pen, _, rng = _penalty()
    T, nx, nu = 5, 3, 2
    X, U = rng.normal(size=(T + 1, nx)), rng.normal(size=(T, nu))
    d = pen.evaluate(X, U)
    np.testing.assert_allclose(d.l, pen.value(X, U), rtol=1e-12)
    eps = 1e-6
    for t in range(T):
        for i in range(nx):
            e = np.zeros_like(X)
            e[t, i] = eps
            fd = (pen.value(X + e, U)[t] - pen.value(X - e, U)[t]) / (2 * eps)
            assert d.lx[t, i] == pytest.approx(fd, rel=1e-6, abs=1e-8)
        for j in range(nu):
            e = np.zeros_like(U)
            e[t, j] = eps
            fd = (pen.value(X, U + e)[t] - pen.value(X, U - e)[t]) / (2 * eps)
            assert d.lu[t, j] == pytest.approx(fd, rel=1e-6, abs=1e-8)
    # Second derivatives of a quadratic in (x, u): exact for a linear policy.
    for t in range(T):
        H = np.block([[d.lxx[t], d.lux[t].T], [d.lux[t], d.luu[t]]])
        z = np.concatenate([X[t], U[t]])
        dz = rng.normal(size=nx + nu) * 1e-3

        def val(zz, t=t):
            Xp, Up = X.copy(), U.copy()
            Xp[t], Up[t] = zz[:nx], zz[nx:]
            return pen.value(Xp, Up)[t]

        g = np.concatenate([d.lx[t], d.lu[t]])
        assert val(z + dz) == pytest.approx(val(z) + g @ dz + 0.5 * dz @ H @ dz, rel=1e-10, abs=1e-14)
    assert np.all(d.lxx[T] == 0) and d.l[T] == 0


def test_policy_penalty_sample_average_is_exact_for_a_linear_policy():
    rng = np.random.default_rng(6)
    T, nx = 5, 3
    offs = rng.normal(size=(T, 7, nx))
    offs -= offs.mean(axis=1, keepdims=True)
    pen_avg, pol, _ = _penalty(offsets=offs)
    pen_mean, _, _ = _penalty(offsets=None)
    X, U = rng.normal(size=(T + 1, nx)), rng.normal(size=(T, 2))
    np.testing.assert_allclose(pen_avg.value(X, U), pen_mean.value(X, U), rtol=1e-12, atol=1e-12)
    # Batched candidates, as the line search asks.
    Xb, Ub = np.stack([X, X + 0.1]), np.stack([U, U])
    np.testing.assert_allclose(pen_avg.value(Xb, Ub)[1], pen_avg.value(X + 0.1, U), rtol=1e-12)


def _lq_problem(T=6, ndx=3, nu=2, seed=7):
    rng = np.random.default_rng(seed)
    A = np.stack([np.eye(ndx) + 0.1 * rng.normal(size=(ndx, ndx)) for _ in range(T)])
    B = 0.5 * rng.normal(size=(T, ndx, nu))
    lxx = np.stack([_spd(rng, ndx, 0.5) for _ in range(T + 1)])
    luu = np.stack([_spd(rng, nu, 0.3) for _ in range(T)])
    lux = 0.05 * rng.normal(size=(T, nu, ndx))
    derivs = CostDerivatives(
        l=np.zeros(T + 1), lx=np.zeros((T + 1, ndx)), lu=np.zeros((T, nu)), lxx=lxx, luu=luu, lux=lux
    )
    M_pi = 0.3 * rng.normal(size=(T, nu, ndx))
    residual = 0.2 * rng.normal(size=(T, nu))
    Sig = _spd(rng, nu, 0.2)
    lam = rng.uniform(0.2, 3.0, T)
    S0 = _spd(rng, ndx, 0.1)
    return A, B, derivs, residual, M_pi, Sig, lam, S0


def _lagrangian(K, cov, A, B, derivs, residual, M_pi, Sig, lam, S0, noise=None):
    """The Laplace-approximated Lagrangian of §5.4.1 in (K, A) at a fixed mean, assembled directly (``noise``:
    the dynamics noise ``F_t`` added to each next state covariance)."""
    T, ndx, nu = B.shape
    S = S0
    total = 0.0
    for t in range(T):
        Sigma = np.block([[S, S @ K[t].T], [K[t] @ S, K[t] @ S @ K[t].T + cov[t]]])
        H = np.block([[derivs.lxx[t], derivs.lux[t].T], [derivs.lux[t], derivs.luu[t]]])
        P = np.linalg.inv(cov[t])
        D = K[t] - M_pi[t]
        _, logdet = np.linalg.slogdet(cov[t])
        total += 0.5 * np.trace(Sigma @ H) - 0.5 * logdet + 0.5 * lam[t] * logdet
        total += 0.5 * lam[t] * (residual[t] @ P @ residual[t] + np.trace(P @ Sig) + np.trace(S @ D.T @ P @ D))
        F = np.hstack([A[t], B[t]])
        S = F @ Sigma @ F.T + (0.0 if noise is None else noise[t])
    return total + 0.5 * np.trace(S @ derivs.lxx[T])


@pytest.mark.parametrize("with_noise", [False, True], ids=["deterministic", "dynamics-noise"])
def test_covariance_pass_reaches_a_stationary_point_of_the_lagrangian(with_noise):
    A, B, derivs, r, M_pi, Sig, lam, S0 = _lq_problem()
    T, ndx, nu = B.shape
    K0 = np.zeros((T, nu, ndx))
    cov0 = np.stack([np.eye(nu)] * T)
    rng = np.random.default_rng(13)
    noise = np.stack([_spd(rng, ndx, 0.05) for _ in range(T)]) if with_noise else None
    res = covariance_pass(
        A, B, derivs, r, M_pi, Sig, lam, K0, cov0, S0, sweeps=30, inner_iterations=50, tol=1e-13, dynamics_cov=noise
    )
    args = (A, B, derivs, r, M_pi, Sig, lam, S0, noise)
    L0 = _lagrangian(res.K, res.cov, *args)
    eps = 1e-6
    grad_K = np.zeros_like(res.K)
    for idx in np.ndindex(res.K.shape):
        e = np.zeros_like(res.K)
        e[idx] = eps
        grad_K[idx] = (_lagrangian(res.K + e, res.cov, *args) - _lagrangian(res.K - e, res.cov, *args)) / (2 * eps)
    grad_A = np.zeros_like(res.cov)
    for t in range(T):
        for i in range(nu):
            for j in range(i, nu):
                e = np.zeros_like(res.cov)
                e[t, i, j] = e[t, j, i] = eps
                grad_A[t, i, j] = (_lagrangian(res.K, res.cov + e, *args) - _lagrangian(res.K, res.cov - e, *args)) / (
                    2 * eps
                )
    assert np.max(np.abs(grad_K)) < 1e-6, np.max(np.abs(grad_K))
    assert np.max(np.abs(grad_A)) < 1e-6, np.max(np.abs(grad_A))
    # ... and it is a minimum along random directions.
    rng = np.random.default_rng(8)
    for _ in range(5):
        dK = 1e-2 * rng.normal(size=res.K.shape)
        assert _lagrangian(res.K + dK, res.cov, *args) > L0
    assert res.regularized_steps == 0
    np.testing.assert_allclose(res.state_cov[0], S0)


def test_covariance_pass_without_duals_is_the_soft_optimal_controller():
    """lambda = 0: K is the LQR feedback and A = Q_uu^{-1}, from an independent Riccati recursion."""
    A, B, derivs, r, M_pi, Sig, lam, S0 = _lq_problem(seed=9)
    T, ndx, nu = B.shape
    res = covariance_pass(
        A, B, derivs, r, M_pi, Sig, np.zeros(T), np.zeros((T, nu, ndx)), np.stack([np.eye(nu)] * T), S0
    )
    V = derivs.lxx[T]
    for t in range(T - 1, -1, -1):
        Quu = derivs.luu[t] + B[t].T @ V @ B[t]
        Qux = derivs.lux[t] + B[t].T @ V @ A[t]
        Qxx = derivs.lxx[t] + A[t].T @ V @ A[t]
        K = -np.linalg.solve(Quu, Qux)
        np.testing.assert_allclose(res.K[t], K, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(res.cov[t], np.linalg.inv(Quu), rtol=1e-9)
        V = Qxx + Qux.T @ K
        V = 0.5 * (V + V.T)


def test_covariance_pass_keeps_A_positive_definite_when_the_care_solution_is_singular():
    """With lambda >= 1 and a singular M (a collapsed policy covariance, no residual, S0 = 0), eq. 5.14's
    solution is singular, and inverting it for the next inner iteration used to raise LinAlgError."""
    A, B, derivs, r, M_pi, _, lam, _ = _lq_problem(seed=11)
    T, ndx, nu = B.shape
    Sig = np.diag([1e-3, 0.0])
    S0 = np.zeros((ndx, ndx))
    K0 = M_pi.copy()  # K = M_pi makes D S D^T vanish too: M_t = Sigma_pi, singular
    lam = np.full(T, 10.0)
    res = covariance_pass(A, B, derivs, np.zeros((T, nu)), M_pi, Sig, lam, K0, np.stack([np.eye(nu)] * T), S0)
    assert np.all(np.isfinite(res.K)) and np.all(np.isfinite(res.cov))
    w = np.linalg.eigvalsh(res.cov)
    assert np.all(w > 0)
    assert res.regularized_steps > 0
    # The floor is relative: nothing is lifted on a well-posed problem (checked with regularized_steps == 0
    # in the stationarity test above), and here only the singular direction is.
    assert np.all(w[:, -1] / w[:, 0] <= 1.0001e12)


def test_covariance_pass_adds_the_dynamics_noise_to_the_state_covariances_only():
    """``F_t`` (the env's motor noise) widens every ``S_{t+1}`` by itself and its propagation under the returned
    ``K``, ``A`` (an independent recursion of the thesis' marginal formula)."""
    A, B, derivs, r, M_pi, Sig, lam, S0 = _lq_problem(seed=11)
    T, ndx, nu = B.shape
    rng = np.random.default_rng(12)
    F = np.stack([_spd(rng, ndx, 0.05) for _ in range(T)])
    K0, cov0 = np.zeros((T, nu, ndx)), np.stack([np.eye(nu)] * T)
    quiet = covariance_pass(A, B, derivs, r, M_pi, Sig, lam, K0, cov0, S0)
    noisy = covariance_pass(A, B, derivs, r, M_pi, Sig, lam, K0, cov0, S0, dynamics_cov=F)
    S = S0
    for t in range(T):
        K = noisy.K[t]
        Sigma = np.block([[S, S @ K.T], [K @ S, K @ S @ K.T + noisy.cov[t]]])
        G = np.hstack([A[t], B[t]])
        S = G @ Sigma @ G.T + F[t]
        np.testing.assert_allclose(noisy.state_cov[t + 1], S, rtol=1e-10, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(noisy.state_cov[1:] - quiet.state_cov[1:]) > 0.0)


def test_gaussian_kl_to_precision_matches_the_covariance_form_and_never_raises():
    from sb3_gps.trajopt.policy_kl import gaussian_kl_to_precision

    rng = np.random.default_rng(3)
    d, n = 3, 5
    A = rng.standard_normal((n, d, d))
    B = rng.standard_normal((n, d, d))
    Cp = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(d)
    Cq = B @ np.swapaxes(B, 1, 2) + 0.1 * np.eye(d)
    mp, mq = rng.standard_normal((n, d)), rng.standard_normal((n, d))
    np.testing.assert_allclose(
        gaussian_kl_to_precision(mp, Cp, mq, np.linalg.inv(Cq)), gaussian_kl(mp, Cp, mq, Cq), rtol=1e-10
    )
    # A precision that is not positive definite, and a collapsed policy covariance, give NaN where the
    # covariance form raises LinAlgError.
    bad = np.linalg.inv(Cq)
    bad[1] = -bad[1]
    Cp_bad = Cp.copy()
    Cp_bad[2] = 0.0
    kl = gaussian_kl_to_precision(mp, Cp_bad, mq, bad)
    assert np.isnan(kl[1]) and np.isnan(kl[2]) and np.all(np.isfinite(kl[[0, 3, 4]]))
