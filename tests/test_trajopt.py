"""Tests for :mod:`sb3_gps.trajopt`: iLQG against closed-form Riccati solutions, controller marginals
against Monte Carlo, robustness (NaN dynamics, non-convex costs), control limits and MPC.

The costs used here are small helpers defined in this file, so the tests do not depend on the library's
cost implementations.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from sb3_gps.costs.base import CostDerivatives
from sb3_gps.dynamics.analytic import LinearDynamics, PendulumDynamics
from sb3_gps.dynamics.base import Array, FeedbackPolicy
from sb3_gps.trajopt import ILQG, MPC, ILQGSettings, LinearGaussianController, box_qp


# ---------------------------------------------------------------------------------------------- helpers
class QuadCost:
    """Quadratic cost in absolute coordinates around a goal ``x_goal``, with cross and linear terms::

    l_t = 1/2 d^T Q d + 1/2 u^T R u + u^T N d + q^T d + r^T u,    d = x_t - x_goal
    l_T = 1/2 d^T Qf d + qf^T d
    """

    def __init__(
        self,
        Q: Array,
        R: Array,
        N: Array | None = None,
        q: Array | None = None,
        r: Array | None = None,
        Qf: Array | None = None,
        qf: Array | None = None,
        x_goal: Array | None = None,
    ) -> None:
        n, m = Q.shape[0], R.shape[0]
        self.Q, self.R = Q, R
        self.N = np.zeros((m, n)) if N is None else N
        self.q = np.zeros(n) if q is None else q
        self.r = np.zeros(m) if r is None else r
        self.Qf = np.zeros((n, n)) if Qf is None else Qf
        self.qf = np.zeros(n) if qf is None else qf
        self.x_goal = np.zeros(n) if x_goal is None else x_goal

    def value(self, X: Array, U: Array) -> Array:
        D = X - self.x_goal
        d = D[..., :-1, :]
        run = (
            0.5 * np.einsum("...i,ij,...j->...", d, self.Q, d)
            + 0.5 * np.einsum("...i,ij,...j->...", U, self.R, U)
            + np.einsum("...i,ij,...j->...", U, self.N, d)
            + d @ self.q
            + U @ self.r
        )
        dT = D[..., -1, :]
        final = 0.5 * np.einsum("...i,ij,...j->...", dT, self.Qf, dT) + dT @ self.qf
        return np.concatenate([run, final[..., None]], axis=-1)

    def evaluate(self, X: Array, U: Array) -> CostDerivatives:
        T = U.shape[0]
        D = X - self.x_goal
        d = D[:-1]
        lx = np.concatenate([d @ self.Q.T + U @ self.N + self.q, (self.Qf @ D[-1] + self.qf)[None]])
        lu = U @ self.R.T + d @ self.N.T + self.r
        lxx = np.concatenate([np.broadcast_to(self.Q, (T, *self.Q.shape)), self.Qf[None]])
        return CostDerivatives(
            self.value(X, U),
            lx,
            lu,
            np.array(lxx),
            np.array(np.broadcast_to(self.R, (T, *self.R.shape))),
            np.array(np.broadcast_to(self.N, (T, *self.N.shape))),
        )


def random_lq_problem(seed: int, T: int = 30, n: int = 4, m: int = 2) -> tuple[LinearDynamics, QuadCost, Array, Array]:
    """A random time-varying affine system with a convex quadratic cost with cross terms."""
    rng = np.random.default_rng(seed)
    A = np.eye(n) + 0.2 * rng.standard_normal((T, n, n))
    B = 0.5 * rng.standard_normal((T, n, m))
    c = 0.1 * rng.standard_normal((T, n))
    # A positive-definite joint Hessian [[Q, N^T], [N, R]] with nonzero cross terms.
    M = rng.standard_normal((n + m, n + m))
    H = M @ M.T / (n + m) + 0.1 * np.eye(n + m)
    Q, N, R = H[:n, :n], H[n:, :n], H[n:, n:]
    Mf = rng.standard_normal((n, n))
    cost = QuadCost(
        Q,
        R,
        N,
        q=rng.standard_normal(n),
        r=rng.standard_normal(m),
        Qf=Mf @ Mf.T + np.eye(n),
        qf=rng.standard_normal(n),
    )
    x0 = rng.standard_normal(n)
    U0 = rng.standard_normal((T, m))
    return LinearDynamics(A, B, c), cost, x0, U0


def riccati(dyn: LinearDynamics, cost: QuadCost, T: int) -> dict[str, Array]:
    """Finite-horizon LQR with affine terms in absolute coordinates: ``V_t(x) = 1/2 x^T P x + p^T x``
    and the optimal policy ``u = Kabs x + kabs`` (goal at the origin)."""
    n, m = dyn.nx, dyn.nu
    A_all, B_all = dyn.linearize(np.zeros((T + 1, n)), np.zeros((T, m)))
    c_all = np.array([dyn.step_at(t, np.zeros(n), np.zeros(m)) for t in range(T)])
    P, p = cost.Qf.copy(), cost.qf.copy()
    out = {
        "P": np.empty((T + 1, n, n)),
        "p": np.empty((T + 1, n)),
        "Kabs": np.empty((T, m, n)),
        "kabs": np.empty((T, m)),
        "Quu": np.empty((T, m, m)),
    }
    out["P"][T], out["p"][T] = P, p
    for t in range(T - 1, -1, -1):
        A, B, c = A_all[t], B_all[t], c_all[t]
        Pc_p = P @ c + p
        Quu = cost.R + B.T @ P @ B
        Qux = cost.N + B.T @ P @ A
        Qu = cost.r + B.T @ Pc_p
        Qxx = cost.Q + A.T @ P @ A
        Qx = cost.q + A.T @ Pc_p
        out["Kabs"][t] = -np.linalg.solve(Quu, Qux)
        out["kabs"][t] = -np.linalg.solve(Quu, Qu)
        out["Quu"][t] = Quu
        P = Qxx - Qux.T @ np.linalg.solve(Quu, Qux)
        p = Qx - Qux.T @ np.linalg.solve(Quu, Qu)
        P = 0.5 * (P + P.T)
        out["P"][t], out["p"][t] = P, p
    return out


def control_gradient(dyn: LinearDynamics, cost: QuadCost, X: Array, U: Array) -> Array:
    """``dJ/dU`` of the total cost of the rollout through ``dyn`` (adjoint method)."""
    A, B = dyn.linearize(X, U)
    d = cost.evaluate(X, U)
    lam = d.lx[-1]
    grad = np.empty_like(U)
    for t in range(U.shape[0] - 1, -1, -1):
        grad[t] = d.lu[t] + B[t].T @ lam
        lam = d.lx[t] + A[t].T @ lam
    return grad


def pendulum_cost() -> QuadCost:
    """Swing-up cost: small running terms, strong final term at the upright state ``[pi, 0]``."""
    return QuadCost(np.diag([0.1, 0.01]), np.eye(1) * 0.01, Qf=np.diag([100.0, 10.0]), x_goal=np.array([np.pi, 0.0]))


class NaNPendulum(PendulumDynamics):
    """Fault injection: NaN next states whenever ``|u| > u_nan``, or at step ``t_nan`` when
    ``|theta_dot| > v_nan``. Unbounded torques, so the optimizer wants controls that blow it up."""

    def __init__(self, u_nan: float = np.inf, t_nan: int = -1, v_nan: float = np.inf) -> None:
        super().__init__(max_torque=None)
        self.u_nan, self.t_nan, self.v_nan = u_nan, t_nan, v_nan

    def step_at(self, t: int, x: Array, u: Array) -> Array:
        out = np.array(self.step(x, u))
        bad = np.abs(np.asarray(u)[..., 0]) > self.u_nan
        if t == self.t_nan:
            bad = bad | (np.abs(np.asarray(x)[..., 1]) > self.v_nan)
        out[np.broadcast_to(bad, out.shape[:-1])] = np.nan
        return out


# ---------------------------------------------------------------------------------------------- LQ exactness
def test_backward_pass_equals_riccati() -> None:
    dyn, cost, x0, U0 = random_lq_problem(0)
    T = U0.shape[0]
    opt = ILQG(dyn, cost, mu_init=0.0)
    X0 = dyn.rollout(x0, U0)
    bp = opt.backward_pass(*opt.expand(X0, U0), mu=0.0)
    assert bp is not None
    ref = riccati(dyn, cost, T)
    # iLQG works in deviations around the nominal: u = U0 + k + K (x - X0).
    np.testing.assert_allclose(bp.K, ref["Kabs"], rtol=1e-8, atol=1e-8)
    k_expected = np.einsum("tij,tj->ti", ref["Kabs"], X0[:T]) + ref["kabs"] - U0
    np.testing.assert_allclose(bp.k, k_expected, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(bp.Vxx, ref["P"], rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(bp.Vx, np.einsum("tij,tj->ti", ref["P"], X0) + ref["p"], rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(bp.Quu, ref["Quu"], rtol=1e-8, atol=1e-8)


def test_one_iteration_reaches_the_lq_optimum() -> None:
    dyn, cost, x0, U0 = random_lq_problem(1)
    T = U0.shape[0]
    res = ILQG(dyn, cost, mu_init=0.0).solve(x0, U0, max_iter=1)
    assert res.iterations[0].alpha == 1.0
    # The Newton step of the expected reduction is exact on an LQ problem.
    assert res.iterations[0].ratio == pytest.approx(1.0, abs=1e-6)
    ref = riccati(dyn, cost, T)
    x = x0
    for t in range(T):
        u = ref["Kabs"][t] @ x + ref["kabs"][t]
        np.testing.assert_allclose(res.U[t], u, rtol=1e-8, atol=1e-8)
        x = dyn.step_at(t, x, u)
    grad = control_gradient(dyn, cost, res.X, res.U)
    scale = np.abs(control_gradient(dyn, cost, dyn.rollout(x0, U0), U0)).max()
    assert np.abs(grad).max() < 1e-9 * scale
    # A further solve from the optimum stops on the gradient test without moving.
    again = ILQG(dyn, cost, mu_init=0.0).solve(x0, res.U, max_iter=5)
    assert again.converged and "gradient" in again.message
    np.testing.assert_allclose(again.U, res.U, atol=1e-10)


def test_solve_mu_init_overrides_the_settings_for_one_solve() -> None:
    dyn, cost, x0, U0 = random_lq_problem(1)
    opt = ILQG(dyn, cost, mu_init=1.0)
    # From mu = 0 the first step is the exact LQ optimum (as above); from the settings' mu = 1 it is not.
    exact = opt.solve(x0, U0, max_iter=1, mu_init=0.0)
    assert exact.iterations[0].mu == 0.0
    assert exact.iterations[0].ratio == pytest.approx(1.0, abs=1e-6)
    regularized = opt.solve(x0, U0, max_iter=1)
    assert regularized.iterations[0].mu == 1.0
    assert regularized.cost > exact.cost + 1e-6 * abs(exact.cost)
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="mu_init"):
            opt.solve(x0, U0, max_iter=1, mu_init=bad)


def test_soft_controller_covariance_is_temperature_times_inverse_quu() -> None:
    dyn, cost, x0, U0 = random_lq_problem(2, T=20)
    temperature = 0.37
    res = ILQG(dyn, cost, mu_init=0.0, temperature=temperature).solve(x0, U0, max_iter=10)
    assert res.converged and res.controller is not None
    assert res.controller_mu == 0.0 and not res.controller_cov_regularized
    ref = riccati(dyn, cost, 20)
    np.testing.assert_allclose(res.controller.cov, temperature * np.linalg.inv(ref["Quu"]), rtol=1e-8)
    np.testing.assert_allclose(res.controller.K, ref["Kabs"], rtol=1e-8, atol=1e-8)
    # Its reference is the returned trajectory and its mean reproduces it.
    np.testing.assert_array_equal(res.controller.X_ref, res.X)
    np.testing.assert_array_equal(res.controller.k, 0.0)
    X_mean, U_mean = dyn.rollout_feedback(x0, res.controller)
    np.testing.assert_allclose(U_mean, res.U, atol=1e-12)


def test_extra_cost_is_added_everywhere() -> None:
    dyn, cost, x0, U0 = random_lq_problem(3, T=15)
    rng = np.random.default_rng(30)
    n, m = 4, 2
    extra = QuadCost(np.zeros((n, n)), 2.0 * np.eye(m), r=rng.standard_normal(m))
    combined = QuadCost(cost.Q, cost.R + extra.R, cost.N, cost.q, cost.r + extra.r, cost.Qf, cost.qf)
    with_extra = ILQG(dyn, cost, mu_init=0.0).solve(x0, U0, extra_cost=extra, max_iter=3)
    direct = ILQG(dyn, combined, mu_init=0.0).solve(x0, U0, max_iter=3)
    np.testing.assert_allclose(with_extra.U, direct.U, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(with_extra.costs, direct.costs, rtol=1e-10)
    assert with_extra.controller is not None and direct.controller is not None
    np.testing.assert_allclose(with_extra.controller.cov, direct.controller.cov, rtol=1e-9)


# ---------------------------------------------------------------------------------------------- marginals
class NoisyLinear(LinearDynamics):
    """``x' = A x + B u + c + F^{1/2} w``, ``w ~ N(0, I)``: the dynamics noise of the marginals."""

    def __init__(self, A: Array, B: Array, c: Array, chol_F: Array, seed: int) -> None:
        super().__init__(A, B, c)
        self.chol_F = chol_F
        self.rng = np.random.default_rng(seed)

    def step_at(self, t: int, x: Array, u: Array) -> Array:
        mean = super().step_at(t, x, u)
        return mean + self.rng.standard_normal(mean.shape) @ self.chol_F.T


def test_marginals_match_monte_carlo() -> None:
    rng = np.random.default_rng(4)
    T, n, m, N = 12, 4, 2, 10_000
    A = np.eye(n) + 0.15 * rng.standard_normal((T, n, n))
    B = 0.5 * rng.standard_normal((T, n, m))
    c = 0.1 * rng.standard_normal((T, n))
    chol_F = 0.1 * np.tril(rng.standard_normal((n, n))) + 0.1 * np.eye(n)
    noisy = NoisyLinear(A, B, c, chol_F, seed=40)
    clean = LinearDynamics(A, B, c)
    x_start = rng.standard_normal(n)
    U_ref = rng.standard_normal((T, m))
    X_ref = clean.rollout(x_start, U_ref)  # marginals need a dynamically consistent reference
    K = 0.3 * rng.standard_normal((T, m, n))
    k = 0.2 * rng.standard_normal((T, m))
    chol = 0.3 * np.tril(rng.standard_normal((T, m, m)))
    chol[:, np.arange(m), np.arange(m)] = 0.2 + np.abs(chol[:, np.arange(m), np.arange(m)])
    ctrl = LinearGaussianController(X_ref, U_ref, K, k, chol)
    m0 = 0.2 * rng.standard_normal(n)
    L0 = 0.3 * np.tril(rng.standard_normal((n, n))) + 0.2 * np.eye(n)
    S0 = L0 @ L0.T

    marg = ctrl.marginals(A, B, m0, S0, dynamics_cov=chol_F @ chol_F.T)

    x0 = X_ref[0] + m0 + rng.standard_normal((N, n)) @ L0.T
    X, U = noisy.rollout_feedback(x0, ctrl, ctrl.sample_noise(rng, (N,)))
    dX, dU = X - X_ref, U - U_ref
    # Joint [dx_t; du_t] samples for t < T, and dx_T alone.
    Z = np.concatenate([dX[:, :T], dU], axis=2)
    mean_pred = np.concatenate([marg.dx_mean[:T], marg.du_mean], axis=1)
    cov_pred = marg.joint_cov
    # Standard errors for N samples: mean_i ~ sqrt(S_ii / N); Gaussian sample covariance entry
    # S_ij ~ sqrt((S_ii S_jj + S_ij^2) / N). 5 standard errors per entry: over the ~600 compared entries
    # a correct propagation fails with probability < 1e-3, while a missing term (e.g. the cross
    # covariance S K^T or F) shifts entries by far more than 5 standard errors at this sample size.
    for Zs, mu, S in ((Z, mean_pred, cov_pred), (dX[:, T:], marg.dx_mean[T:], marg.dx_cov[T:])):
        var = np.diagonal(S, axis1=1, axis2=2)
        mc_mean = Zs.mean(axis=0)
        assert np.all(np.abs(mc_mean - mu) < 5 * np.sqrt(var / N))
        centered = Zs - mc_mean
        mc_cov = np.einsum("nti,ntj->tij", centered, centered) / (N - 1)
        se = np.sqrt((var[:, :, None] * var[:, None, :] + S**2) / N)
        assert np.all(np.abs(mc_cov - S) < 5 * se)
    # Without the dynamics noise the prediction must be measurably wrong (the test has power).
    no_F = ctrl.marginals(A, B, m0, S0)
    var_T = np.diagonal(no_F.dx_cov[T])
    assert np.any(np.abs(np.var(dX[:, T], axis=0) - var_T) > 5 * np.sqrt(2 * var_T**2 / N))


def test_controller_log_prob_sampling_and_arrays() -> None:
    rng = np.random.default_rng(5)
    T, n, m = 6, 3, 2
    X_ref = rng.standard_normal((T + 1, n))
    U_ref = rng.standard_normal((T, m))
    K = rng.standard_normal((T, m, n))
    k = rng.standard_normal((T, m))
    L = np.tril(rng.standard_normal((T, m, m)))
    L[:, np.arange(m), np.arange(m)] = 0.5 + np.abs(L[:, np.arange(m), np.arange(m)])
    ctrl = LinearGaussianController(X_ref, U_ref, K, k, L)
    assert isinstance(ctrl, FeedbackPolicy)
    x = rng.standard_normal((4, n))
    u = rng.standard_normal((4, m))
    t = 3
    mean = U_ref[t] + k[t] + (x - X_ref[t]) @ K[t].T
    np.testing.assert_allclose(ctrl.mean(t, x), mean)
    w = rng.standard_normal((4, m))
    np.testing.assert_allclose(ctrl.act(t, x, w), mean + w @ L[t].T)
    cov = L[t] @ L[t].T
    diff = u - mean
    expected = -0.5 * np.einsum("ni,ij,nj->n", diff, np.linalg.inv(cov), diff) - 0.5 * np.log(
        np.linalg.det(2 * np.pi * cov)
    )
    np.testing.assert_allclose(ctrl.log_prob(t, x, u), expected, rtol=1e-10)
    Xs = rng.standard_normal((5, T + 1, n))
    Us = rng.standard_normal((5, T, m))
    lp = ctrl.trajectory_log_prob(Xs, Us)
    assert lp.shape == (5, T)
    np.testing.assert_allclose(lp[:, t], ctrl.log_prob(t, Xs[:, t], Us[:, t]), rtol=1e-10)
    back = LinearGaussianController.from_arrays(ctrl.to_arrays())
    np.testing.assert_array_equal(back.cov, ctrl.cov)
    np.testing.assert_array_equal(back.act(t, x, w), ctrl.act(t, x, w))
    again = LinearGaussianController.from_covariance(X_ref, U_ref, K, k, ctrl.cov)
    np.testing.assert_allclose(again.chol, L, atol=1e-12)
    with pytest.raises(ValueError, match="K must have shape"):
        LinearGaussianController(X_ref, U_ref, K[:, :1], k, L)
    with pytest.raises(ValueError, match="ndx"):
        LinearGaussianController(X_ref, U_ref, K[:, :, :2], k, L)
    with pytest.raises(ValueError, match="nx"):
        ctrl.act(0, np.zeros(n + 1))
    with pytest.raises(ValueError, match="singular"):
        LinearGaussianController(X_ref, U_ref, K).log_prob(0, x, u)


# ---------------------------------------------------------------------------------------------- nonlinear
def test_unclipped_actions_are_the_draws_that_act_clipped() -> None:
    rng = np.random.default_rng(6)
    T, n, m = 5, 3, 2
    X_ref = rng.standard_normal((T + 1, n))
    U_ref = 2.0 * rng.standard_normal((T, m))  # far beyond the bounds at some steps
    K = rng.standard_normal((T, m, n))
    L = np.tril(rng.standard_normal((T, m, m)))
    L[:, np.arange(m), np.arange(m)] = 0.5 + np.abs(L[:, np.arange(m), np.arange(m)])
    bounded = LinearGaussianController(X_ref, U_ref, K, None, L, control_bounds=(-np.ones(m), np.ones(m)))
    free = LinearGaussianController(X_ref, U_ref, K, None, L)
    X = rng.standard_normal((4, T + 1, n))
    noise = rng.standard_normal((4, T, m))
    draws = bounded.trajectory_unclipped_actions(X, noise)
    for t in range(T):
        np.testing.assert_allclose(draws[:, t], free.act(t, X[:, t], noise[:, t]), rtol=1e-12)
        np.testing.assert_allclose(np.clip(draws[:, t], -1.0, 1.0), bounded.act(t, X[:, t], noise[:, t]), rtol=1e-12)
    assert np.any(np.abs(draws) > 1.0)
    with pytest.raises(ValueError, match="noise must have shape"):
        bounded.trajectory_unclipped_actions(X, noise[:, :-1])


def test_pendulum_swing_up() -> None:
    dyn = PendulumDynamics()
    res = ILQG(dyn, pendulum_cost()).solve(np.zeros(2), np.zeros((100, 1)), max_iter=200)
    assert res.converged, res.message
    assert abs(res.X[-1, 0] - np.pi) < 0.05 and abs(res.X[-1, 1]) < 0.1
    assert np.all(np.diff(res.costs) < 0)
    assert res.cost < 0.1 * res.costs[0]
    assert res.timing.total > 0 and res.timing.backward > 0 and res.timing.line_search > 0


def test_control_bounds_respected_on_pendulum() -> None:
    dyn = PendulumDynamics(max_torque=3.0)
    res = ILQG(dyn, pendulum_cost()).solve(np.zeros(2), np.full((100, 1), 10.0), max_iter=200)
    assert np.all(np.abs(res.U) <= 3.0)
    assert np.any(np.abs(res.U) == 3.0)  # the limits are active in a swing-up
    assert res.controller is not None
    X, U = dyn.rollout_feedback(np.zeros(2), res.controller, np.full((8, 100, 1), 3.0))
    assert np.all(np.abs(U) <= 3.0)  # the controller clips its samples too


def test_box_constrained_lq_satisfies_kkt() -> None:
    rng = np.random.default_rng(6)
    T, n, m = 25, 4, 2
    A = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    B = rng.standard_normal((n, m))
    lo, hi = np.array([-0.3, -0.5]), np.array([0.4, 0.2])
    dyn = LinearDynamics(A, B, control_bounds=(lo, hi))
    cost = QuadCost(np.eye(n), 0.1 * np.eye(m), Qf=10 * np.eye(n), x_goal=np.array([2.0, -1.0, 1.0, 0.5]))
    x0, U0 = np.zeros(n), np.zeros((T, m))
    res = ILQG(dyn, cost).solve(x0, U0, max_iter=100)
    assert res.converged, res.message
    assert np.all(res.U >= lo) and np.all(res.U <= hi)
    at_lo, at_hi = np.isclose(res.U, lo, atol=1e-9), np.isclose(res.U, hi, atol=1e-9)
    assert at_lo.any() or at_hi.any()
    # KKT for the (convex) box-constrained LQ problem: zero gradient on free controls, gradient pointing
    # out of the box on clamped ones.
    g = control_gradient(dyn, cost, res.X, res.U)
    tol = 1e-4 * np.abs(control_gradient(dyn, cost, dyn.rollout(x0, U0), U0)).max()
    free = ~(at_lo | at_hi)
    assert np.all(np.abs(g[free]) < tol)
    assert np.all(g[at_lo] > -tol) and np.all(g[at_hi] < tol)
    # The clamp-and-zero approximation also respects the bounds, but (known weakness, Tassa 2014) it
    # stalls above the constrained optimum.
    approx = ILQG(dyn, cost, box_qp=False).solve(x0, U0, max_iter=100)
    assert np.all(approx.U >= lo) and np.all(approx.U <= hi)
    assert res.cost <= approx.cost < approx.costs[0]


def test_box_qp_matches_active_set_enumeration() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        n = 3
        M = rng.standard_normal((n, n))
        H = M @ M.T + 0.1 * np.eye(n)
        g = 3 * rng.standard_normal(n)
        lo, hi = -rng.uniform(0.1, 1, n), rng.uniform(0.1, 1, n)
        best = np.inf
        for pattern in itertools.product((0, 1, 2), repeat=n):  # 0 free, 1 at lower, 2 at upper
            x = np.where(np.array(pattern) == 1, lo, hi)
            free = np.array(pattern) == 0
            if free.any():
                rhs = -(g[free] + H[np.ix_(free, ~free)] @ x[~free])
                x[free] = np.linalg.solve(H[np.ix_(free, free)], rhs)
            if np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12):
                best = min(best, x @ g + 0.5 * x @ H @ x)
        res = box_qp(H, g, lo, hi)
        assert res.status >= 1
        assert res.x @ g + 0.5 * res.x @ H @ res.x == pytest.approx(best, abs=1e-9)


def test_nan_dynamics_do_not_break_the_optimizer() -> None:
    cost = pendulum_cost()
    x0 = np.zeros(2)
    for dyn in (NaNPendulum(u_nan=1.5), NaNPendulum(t_nan=20, v_nan=1.0)):
        U0 = np.zeros((60, 1))
        res = ILQG(dyn, cost).solve(x0, U0, max_iter=30)
        assert np.all(np.isfinite(res.X)) and np.all(np.isfinite(res.U))
        assert np.all(np.isfinite(res.costs)) and np.all(np.diff(res.costs) < 0)
        assert res.cost < res.costs[0]
        assert sum(s.invalid_candidates for s in res.iterations) > 0  # the fault was actually hit
        # The accepted trajectory really avoids the NaN region.
        assert np.all(np.isfinite(dyn.rollout(x0, res.U)))


def test_line_search_that_never_succeeds_stops_at_mu_max() -> None:
    class AlwaysNaN(PendulumDynamics):
        def rollout_feedback(
            self, x0: Array, policy: FeedbackPolicy, noise: Array | None = None
        ) -> tuple[Array, Array]:
            X, U = super().rollout_feedback(x0, policy, noise)
            return np.full_like(X, np.nan), U

    dyn = AlwaysNaN()
    U0 = np.zeros((20, 1))
    res = ILQG(dyn, pendulum_cost(), mu_max=1e3).solve(np.zeros(2), U0, max_iter=100)
    assert not res.converged and "mu_max" in res.message
    assert res.mu > 1e3
    np.testing.assert_array_equal(res.U, U0)
    assert np.all(np.isfinite(res.X)) and res.controller is not None


def test_non_convex_control_cost_raises_mu() -> None:
    class DoubleWell:
        """``l = 1/4 u^4 - 1/2 u^2 + 1/2 |x|^2``: ``l_uu = -1`` at ``u = 0``."""

        def value(self, X: Array, U: Array) -> Array:
            u = U[..., 0]
            run = 0.25 * u**4 - 0.5 * u**2 + 0.5 * np.sum(X[..., :-1, :] ** 2, axis=-1)
            return np.concatenate([run, 0.5 * np.sum(X[..., -1:, :] ** 2, axis=-1)], axis=-1)

        def evaluate(self, X: Array, U: Array) -> CostDerivatives:
            T = U.shape[0]
            u = U[:, 0]
            return CostDerivatives(
                self.value(X, U),
                X.copy(),
                (u**3 - u)[:, None],
                np.broadcast_to(np.eye(1), (T + 1, 1, 1)).copy(),
                (3 * u**2 - 1)[:, None, None],
                np.zeros((T, 1, 1)),
            )

    dyn = LinearDynamics(np.eye(1) * 0.9, np.eye(1) * 0.1)
    opt = ILQG(dyn, DoubleWell(), mu_init=0.0)
    U0 = np.zeros((10, 1))
    A, B, d = opt.expand(dyn.rollout(np.zeros(1), U0), U0)
    assert opt.backward_pass(A, B, d, mu=0.0) is None  # Q_uu = -1 + 0.01 V_xx < 0
    res = opt.solve(np.array([0.5]), U0, max_iter=50)
    assert res.iterations[0].backward_failures > 0 and res.iterations[0].mu > 0
    assert res.converged and np.all(np.isfinite(res.U))
    assert res.cost < res.costs[0]
    assert np.all(np.abs(np.abs(res.U) - 1.0) < 0.2)  # near the wells at |u| = 1


def test_line_search_rolls_out_candidates_batched() -> None:
    calls: list[tuple[int, ...]] = []

    class Recording(PendulumDynamics):
        def rollout_feedback(
            self, x0: Array, policy: FeedbackPolicy, noise: Array | None = None
        ) -> tuple[Array, Array]:
            calls.append(np.shape(x0))
            return super().rollout_feedback(x0, policy, noise)

    res = ILQG(Recording(), pendulum_cost(), line_search_batch=4).solve(
        np.zeros(2), np.zeros((50, 1)), max_iter=5, compute_controller=False
    )
    n_line_searches = sum(1 for s in res.iterations if s.candidates > 0)
    assert len(calls) >= n_line_searches > 0
    assert all(shape in ((4, 2), (7, 2)) for shape in calls)
    assert sum(s.candidates for s in res.iterations) == sum(shape[0] for shape in calls)


def test_bad_input_raises() -> None:
    dyn = PendulumDynamics()
    opt = ILQG(dyn, pendulum_cost())
    with pytest.raises(ValueError, match="x0"):
        opt.solve(np.zeros(3), np.zeros((5, 1)))
    with pytest.raises(ValueError, match="U_init"):
        opt.solve(np.zeros(2), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        ILQG(NaNPendulum(u_nan=1.0), pendulum_cost()).solve(np.zeros(2), np.full((5, 1), 2.0))
    with pytest.raises(ValueError, match="delta_0"):
        ILQG(dyn, pendulum_cost(), delta_0=1.0)
    with pytest.raises(TypeError):
        MPC(dyn, pendulum_cost(), not_an_option=1)


# ---------------------------------------------------------------------------------------------- MPC
def test_mpc_swings_up_the_pendulum() -> None:
    dyn = PendulumDynamics()
    mpc = MPC(dyn, pendulum_cost(), horizon=60, iterations_per_step=2, initial_iterations=50)
    res = mpc.run(np.zeros(2), 140)
    assert res.X.shape == (141, 2) and res.U.shape == (140, 1)
    assert np.all(np.abs(res.U) <= 3.0)
    # Upright (cos theta = -1) and nearly at rest for the last second.
    assert np.all(np.cos(res.X[-20:, 0]) < -0.99)
    assert np.all(np.abs(res.X[-20:, 1]) < 0.3)
    np.testing.assert_allclose(res.costs, pendulum_cost().value(res.X, res.U))
    # The executed trajectory is what the dynamics produce from the executed controls.
    np.testing.assert_allclose(dyn.rollout(np.zeros(2), res.U), res.X, atol=1e-10)


# ------------------------------------------------------------------------------- MPC with replan_every
def test_mpc_replan_every_one_is_the_every_step_loop() -> None:
    """``replan_every=1`` (the default) is bit for bit the loop MPC ran before it had the option: replan at
    every step from the previous plan shifted by one, act with its first control."""
    dyn = PendulumDynamics()
    cost = pendulum_cost()
    mpc = MPC(dyn, cost, horizon=30, iterations_per_step=3, initial_iterations=20)
    assert mpc.replan_every == 1
    res = mpc.run(np.zeros(2), 40)
    opt = ILQG(dyn, cost)
    plan, x, U = np.zeros((30, 1)), np.zeros(2), []
    for t in range(40):
        sol = opt.solve(x, plan, max_iter=20 if t == 0 else 3, compute_controller=False)
        plan = np.concatenate([sol.U[1:], sol.U[-1:]], axis=0)
        U.append(sol.U[0])
        x = dyn.step(x, sol.U[0])
    assert np.array_equal(res.U, np.array(U))
    assert np.all(res.iterations > 0)


def _lq_regulator() -> tuple[LinearDynamics, QuadCost, Array]:
    """A double integrator with an LQR cost whose final weight is the infinite-horizon Riccati solution, so
    that every window's optimal policy is the same stationary ``u = -K x`` whatever its horizon."""
    from scipy.linalg import solve_discrete_are

    dt = 0.1
    A = np.array([[1.0, dt, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, dt], [0.0, 0.0, 0.0, 1.0]])
    B = np.array([[0.0, 0.0], [dt, 0.0], [0.0, 0.0], [0.0, dt]])
    Q, R = np.eye(4), 0.1 * np.eye(2)
    P = solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return LinearDynamics(A, B), QuadCost(Q, R, Qf=P), K


def _drive(mpc: MPC, x0: Array, W: Array) -> tuple[Array, Array]:
    """Act with a fresh MPC policy along ``x_{t+1} = f(x_t, u_t) + w_t`` (disturbances the plans do not
    foresee); the visited states and controls."""
    policy = mpc.policy(W.shape[0])
    X, U = [x0], []
    for t, w in enumerate(W):
        u = policy.act(t, X[-1])
        U.append(u)
        X.append(mpc.dynamics.step(X[-1], u) + w)
    return np.array(X), np.array(U)


def test_mpc_replan_every_acts_with_the_plans_feedback() -> None:
    """On exact linear dynamics with a quadratic cost (iLQG's first step is the exact LQR solution, and the
    windows' policy is the stationary LQR law), acting with the last plan's feedback between replans gives
    the trajectory of replanning at every step, also when disturbances push the state off each plan."""
    dyn, cost, K = _lq_regulator()
    settings = ILQGSettings(mu_init=0.0)
    x0 = np.array([1.0, 0.0, -0.5, 0.3])
    W = 0.05 * np.random.default_rng(0).standard_normal((24, 4))
    every = MPC(dyn, cost, horizon=12, iterations_per_step=3, initial_iterations=3, ilqg_settings=settings)
    X1, U1 = _drive(every, x0, W)
    np.testing.assert_allclose(U1, -np.einsum("ij,tj->ti", K, X1[:-1]), atol=1e-6)  # the known answer
    for r in (2, 4, 12):
        mpc = MPC(dyn, cost, horizon=12, iterations_per_step=3, initial_iterations=3, ilqg_settings=settings,
                  replan_every=r)
        Xr, Ur = _drive(mpc, x0, W)
        np.testing.assert_allclose(Ur, U1, atol=1e-6)
        np.testing.assert_allclose(Xr, X1, atol=1e-6)
    # The feedback is what does it: the first plan's open-loop controls differ from the replanned ones.
    res = ILQG(dyn, cost, settings).solve(x0, np.zeros((12, 2)), max_iter=3, compute_controller=False)
    assert np.max(np.abs(res.U[1:4] - U1[1:4])) > 1e-3
    # Replanning counts: only every r-th step runs iLQG.
    mpc4 = MPC(dyn, cost, horizon=12, iterations_per_step=3, initial_iterations=3, ilqg_settings=settings,
               replan_every=4)
    run = mpc4.run(x0, 24)
    assert np.flatnonzero(run.iterations).tolist() == list(range(0, 24, 4))


def test_mpc_replan_every_rejects_bad_values() -> None:
    dyn = PendulumDynamics()
    for bad in (0, -1, 2.5, 61, True):
        with pytest.raises(ValueError, match="replan_every"):
            MPC(dyn, pendulum_cost(), horizon=60, replan_every=bad)
    with pytest.raises(ValueError, match="warm_start_mu"):
        MPC(dyn, pendulum_cost(), horizon=60, warm_start_mu=-1.0)
    with pytest.raises(ValueError, match="fd_fresh_steps"):
        MPC(dyn, pendulum_cost(), horizon=60, fd_fresh_steps=61)


def test_mpc_fd_fresh_steps_reuses_window_jacobians() -> None:
    """With ``fd_fresh_steps`` only each window's head is linearized afresh; on linear dynamics (constant
    Jacobians) the reused ones are exact, so the run is that of full linearizations."""
    dyn, cost, _ = _lq_regulator()
    settings = ILQGSettings(mu_init=0.0)
    x0 = np.array([1.0, 0.0, -0.5, 0.3])
    kw = {"horizon": 12, "iterations_per_step": 3, "initial_iterations": 3, "ilqg_settings": settings,
          "replan_every": 2}
    full = MPC(dyn, cost, **kw).run(x0, 20)
    mpc = MPC(dyn, cost, fd_fresh_steps=3, **kw)
    cached = mpc.run(x0, 20)
    np.testing.assert_allclose(cached.U, full.U, atol=1e-9)
    cache = mpc.jacobian_cache
    assert cache is not None and cache.reused_rows > 0 and cache.fresh_rows < 10 * 12
