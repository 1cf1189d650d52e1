"""ReplanningTeacher: labels against an independent finite-horizon Riccati solution, the guiding penalty,
the safeguard and the argument checks."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from sb3_gps.costs.base import CostDerivatives
from sb3_gps.costs.quadratic import QuadraticCost
from sb3_gps.dynamics.analytic import LinearDynamics
from sb3_gps.dynamics.base import Array
from sb3_gps.trajopt.ilqg import ILQGSettings
from sb3_gps.trajopt.policy_kl import PolicyKLPenalty
from sb3_gps.trajopt.teacher import ReplanningTeacher, TeacherSettings, guiding_penalty, label_curvature

NX, NU = 4, 2


def _system(seed: int = 0) -> tuple[Array, Array, Array, Array, Array]:
    rng = np.random.default_rng(seed)
    A = np.eye(NX) + 0.1 * rng.standard_normal((NX, NX))
    B = 0.5 * rng.standard_normal((NX, NU))
    L = rng.standard_normal((NX, NX))
    Q = L @ L.T / NX + 0.1 * np.eye(NX)
    R = np.diag([0.5, 2.0])
    Qf = 3.0 * Q
    return A, B, Q, R, Qf


def _riccati(
    A: Array, B: Array, C: Array, c: Array, Cf: Array, H: int
) -> tuple[list[Array], list[Array], list[Array]]:
    """Finite-horizon LQR for ``sum_t 1/2 z^T C z + c^T z + 1/2 x_H^T Cf x_H``, ``z = [x; u]``.

    :return: per step ``t`` (``H - t`` steps to go) the gain ``G_t``, offset ``g_t`` of the optimal law
        ``u = G_t x + g_t`` and ``S_t = R + B^T P_{t+1} B``.
    """
    n = A.shape[0]
    P, p = Cf.copy(), np.zeros(n)
    G: list[Array] = [np.zeros(0)] * H
    g: list[Array] = [np.zeros(0)] * H
    S: list[Array] = [np.zeros(0)] * H
    F = np.hstack([A, B])
    for t in range(H - 1, -1, -1):
        M = C + F.T @ P @ F
        m = c + F.T @ p
        Mxx, Mux, Muu = M[:n, :n], M[n:, :n], M[n:, n:]
        mx, mu = m[:n], m[n:]
        G[t] = -np.linalg.solve(Muu, Mux)
        g[t] = -np.linalg.solve(Muu, mu)
        S[t] = Muu
        P = Mxx + Mux.T @ G[t]
        P = 0.5 * (P + P.T)
        p = mx + Mux.T @ g[t]
    return G, g, S


def _lq_teacher(H: int = 12, r: int = 3, temperature: float = 0.5, dyn=None) -> tuple[ReplanningTeacher, tuple]:
    A, B, Q, R, Qf = _system()
    dyn = LinearDynamics(A, B) if dyn is None else dyn
    cost = QuadraticCost(Q, R, Qf=Qf)
    settings = TeacherSettings(
        horizon=H,
        replan_every=r,
        iterations_per_replan=3,
        initial_iterations=5,
        temperature=temperature,
        ilqg_settings=ILQGSettings(mu_init=0.0, tol_rel_cost=1e-12),
        warm_start_mu=0.0,  # exact Newton steps, so the labels equal the Riccati solution
    )
    return ReplanningTeacher(dyn, cost, settings), (A, B, Q, R, Qf)


def _block(Q: Array, R: Array) -> Array:
    C = np.zeros((NX + NU, NX + NU))
    C[:NX, :NX], C[NX:, NX:] = Q, R
    return C


def test_labels_equal_independent_riccati_feedback_between_and_at_replans():
    H, r, temp = 12, 3, 0.5
    teacher, (A, B, Q, R, Qf) = _lq_teacher(H, r, temp)
    G, g, S = _riccati(A, B, _block(Q, R), np.zeros(NX + NU), Qf, H)
    rng = np.random.default_rng(1)
    x = rng.standard_normal(NX)
    teacher.reset(x)
    start = 0
    for t in range(10):
        lab = teacher.label(t, x)
        assert lab.replanned == (t > 0 and t % r == 0)
        assert not lab.fell_back
        if lab.replanned:
            start = t
        j = t - start
        # The plan was optimal for the window that started at `start`; j steps in, its feedback law is
        # the time-varying LQR law with H - j steps to go, at any state.
        np.testing.assert_allclose(lab.mean, G[j] @ x + g[j], atol=1e-9)
        np.testing.assert_allclose(lab.precision, S[j] / temp, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(lab.covariance, temp * np.linalg.inv(S[j]), rtol=1e-9, atol=1e-12)
        # Off the nominal: move with the label's action plus a disturbance.
        x = A @ x + B @ lab.mean + 0.3 * rng.standard_normal(NX)
    tm = teacher.timings
    assert tm.steps == 10 and tm.replans == 3 and tm.fallbacks == 0 and tm.initial_plans == 1
    assert tm.fd_s > 0.0 and tm.backward_s > 0.0 and tm.label_s > 0.0


def test_final_linearization_gives_the_same_lq_labels():
    H, r = 10, 2
    teacher, (A, B, Q, R, Qf) = _lq_teacher(H, r)
    other = ReplanningTeacher(
        teacher.dynamics, teacher.cost, TeacherSettings(**{**teacher.settings.__dict__, "final_linearization": True})
    )
    x = np.array([1.0, -0.5, 0.2, 0.3])
    teacher.reset(x)
    other.reset(x)
    for t in range(5):
        a, b = teacher.label(t, x), other.label(t, x)
        np.testing.assert_allclose(a.mean, b.mean, atol=1e-9)
        np.testing.assert_allclose(a.precision, b.precision, rtol=1e-9)
        x = A @ x + B @ a.mean + 0.1


def test_policy_penalty_enters_the_window_cost():
    """With a linear policy pi(u|x) = N(M x + m, Sigma), the label solves the LQR of l - lam log pi."""
    H, temp, lam = 10, 2.0, 3.0
    teacher, (A, B, Q, R, Qf) = _lq_teacher(H, r=2, temperature=temp)
    rng = np.random.default_rng(4)
    M = 0.3 * rng.standard_normal((NU, NX))
    m = np.array([0.4, -0.2])
    Sigma = np.array([[0.5, 0.1], [0.1, 0.3]])
    P = np.linalg.inv(Sigma)

    def mean(X: Array) -> Array:
        return X @ M.T + m

    def mean_and_jacobian(X: Array) -> tuple[Array, Array]:
        return mean(X), np.broadcast_to(M, (X.shape[0], NU, NX)).copy()

    penalty = guiding_penalty(lam, P, mean, mean_and_jacobian, teacher.dynamics.state_add, H)
    # lam/2 (u - M x - m)^T P (u - M x - m) in z = [x; u]: quadratic block and linear term.
    E = np.hstack([-M, np.eye(NU)])
    C = _block(Q, R) + lam * E.T @ P @ E
    c = -lam * E.T @ P @ m
    G, g, S = _riccati(A, B, C, c, Qf, H)
    x = np.array([0.5, 1.0, -1.0, 0.2])
    teacher.reset(x, policy_penalty=penalty)
    lab0 = teacher.label(0, x, policy_penalty=penalty)
    np.testing.assert_allclose(lab0.mean, G[0] @ x + g[0], atol=1e-8)
    np.testing.assert_allclose(lab0.precision, S[0] / temp, rtol=1e-9)
    x1 = x + 0.2
    lab1 = teacher.label(1, x1, policy_penalty=penalty)
    np.testing.assert_allclose(lab1.mean, G[1] @ x1 + g[1], atol=1e-8)
    # The plain-cost teacher differs, so the comparison above can fail.
    plain, _ = _lq_teacher(H, r=2, temperature=temp)
    plain.reset(x)
    assert np.max(np.abs(plain.label(0, x).mean - lab0.mean)) > 1e-2


class _PoisonableDynamics(LinearDynamics):
    """Linear dynamics whose rollouts turn to NaN while :attr:`poisoned` is set."""

    poisoned = False

    def rollout(self, x0: Array, U: Array) -> Array:
        X = super().rollout(x0, U)
        return np.full_like(X, np.nan) if self.poisoned else X


def test_fallback_on_non_finite_plan_keeps_previous_feedback(caplog):
    A, B, Q, R, Qf = _system()
    dyn = _PoisonableDynamics(A, B)
    H, r = 12, 2
    teacher, _ = _lq_teacher(H, r, dyn=dyn)
    G, g, _ = _riccati(A, B, _block(Q, R), np.zeros(NX + NU), Qf, H)
    x = np.array([1.0, 0.0, -1.0, 0.5])
    teacher.reset(x)
    teacher.label(0, x)
    teacher.label(1, x)
    dyn.poisoned = True
    with caplog.at_level(logging.WARNING, logger="sb3_gps.trajopt.teacher"):
        for t in (2, 3):
            lab = teacher.label(t, x)
            assert lab.replanned and lab.fell_back
            assert np.all(np.isfinite(lab.mean)) and np.all(np.isfinite(lab.precision))
            # Still the first plan's law, t steps in.
            np.testing.assert_allclose(lab.mean, G[t] @ x + g[t], atol=1e-9)
    assert any("discarded" in rec.message for rec in caplog.records)
    assert teacher.timings.fallbacks == 2 and teacher.plan_start == 0
    dyn.poisoned = False
    lab = teacher.label(4, x)
    assert lab.replanned and not lab.fell_back and teacher.plan_start == 4
    np.testing.assert_allclose(lab.mean, G[0] @ x + g[0], atol=1e-9)


class _FlakyCost(QuadraticCost):
    """A quadratic cost whose control Hessian turns strongly negative while :attr:`broken` is set."""

    broken = False

    def evaluate(self, X: Array, U: Array) -> CostDerivatives:
        d = super().evaluate(X, U)
        if self.broken:
            d.luu = -1e3 * np.broadcast_to(np.eye(NU), d.luu.shape).copy()
        return d


def test_fallback_when_the_backward_pass_cannot_factorize():
    A, B, Q, R, Qf = _system()
    cost = _FlakyCost(Q, R, Qf=Qf)
    settings = TeacherSettings(
        horizon=8, replan_every=1, iterations_per_replan=2, initial_iterations=3,
        ilqg_settings=ILQGSettings(mu_init=0.0, mu_max=1e-3),
    )
    teacher = ReplanningTeacher(LinearDynamics(A, B), cost, settings)
    x = np.ones(NX)
    teacher.reset(x)
    before = teacher.label(0, x)
    cost.broken = True
    lab = teacher.label(1, x)
    assert lab.replanned and lab.fell_back and teacher.timings.fallbacks == 1
    assert np.all(np.isfinite(lab.mean)) and np.all(np.isfinite(lab.covariance))
    np.testing.assert_allclose(lab.covariance @ lab.precision, np.eye(NU), atol=1e-9)
    assert not np.allclose(lab.precision, before.precision)  # one step further into the same plan


def test_failed_first_window_starts_open_loop():
    A, B, Q, R, Qf = _system()
    dyn = _PoisonableDynamics(A, B)
    dyn.poisoned = True
    teacher, _ = _lq_teacher(dyn=dyn)
    U0 = np.array([[0.3, -0.1]])
    teacher.reset(np.ones(NX), U_init=U0)
    lab = teacher.label(0, np.ones(NX))
    np.testing.assert_allclose(lab.mean, U0[0])
    assert teacher.timings.fallbacks == 1 and np.all(np.isfinite(lab.precision))


def test_argument_errors():
    teacher, _ = _lq_teacher(H=6, r=2)
    with pytest.raises(RuntimeError, match="reset"):
        teacher.label(0, np.zeros(NX))
    with pytest.raises(ValueError, match="x0 must have shape"):
        teacher.reset(np.zeros(NX + 1))
    with pytest.raises(ValueError, match="not finite"):
        teacher.reset(np.full(NX, np.nan))
    with pytest.raises(ValueError, match="U_init"):
        teacher.reset(np.zeros(NX), U_init=np.zeros((3, NU + 1)))
    teacher.reset(np.zeros(NX))
    with pytest.raises(ValueError, match="shape"):
        teacher.label(0, np.zeros((1, NX)))
    teacher.label(3, np.zeros(NX))
    with pytest.raises(ValueError, match="must not decrease"):
        teacher.label(2, np.zeros(NX))
    with pytest.raises(ValueError, match="non-negative integer"):
        teacher.label(-1, np.zeros(NX))
    wrong = PolicyKLPenalty(
        np.ones(5), np.broadcast_to(np.eye(NU), (5, NU, NU)), lambda X: X[..., :NU],
        lambda X: (X[..., :NU], np.zeros((X.shape[0], NU, NX))), teacher.dynamics.state_add,
    )
    with pytest.raises(ValueError, match="horizon 5"):
        teacher.label(4, np.zeros(NX), policy_penalty=wrong)
    with pytest.raises(TypeError, match="policy_penalty"):
        teacher.label(4, np.zeros(NX), policy_penalty=object())  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"horizon": 0}, "horizon"),
        ({"replan_every": 0}, "replan_every"),
        ({"iterations_per_replan": 1.5}, "iterations_per_replan"),
        ({"horizon": 4, "replan_every": 5}, "exceeds the horizon"),
        ({"temperature": 0.0}, "temperature"),
        ({"temperature": float("nan")}, "temperature"),
        ({"horizon": 5, "fd_fresh_steps": 6}, "fd_fresh_steps"),
        ({"warm_start_mu": -1e-3}, "warm_start_mu"),
        ({"warm_start_mu": float("inf")}, "warm_start_mu"),
    ],
)
def test_settings_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TeacherSettings(**kwargs)


def test_replanned_windows_start_from_warm_start_mu_and_the_first_from_the_ilqg_settings():
    A, B, Q, R, Qf = _system()
    settings = TeacherSettings(
        horizon=8,
        replan_every=2,
        iterations_per_replan=2,
        initial_iterations=3,
        ilqg_settings=ILQGSettings(mu_init=0.5, tol_rel_cost=0.0, tol_grad=0.0),
        warm_start_mu=0.01,
    )
    teacher = ReplanningTeacher(LinearDynamics(A, B), QuadraticCost(Q, R, Qf=Qf), settings)
    first_mus: list[float] = []
    solve = teacher._ilqg.solve

    def recording_solve(*args, **kwargs):
        res = solve(*args, **kwargs)
        first_mus.append(res.iterations[0].mu)
        return res

    teacher._ilqg.solve = recording_solve  # type: ignore[method-assign]
    x = np.array([1.0, -0.5, 0.2, 0.3])
    teacher.reset(x)
    for t in range(5):
        x = A @ x + B @ teacher.label(t, x).mean
    # reset, then replans at t = 2 and 4; each records the regularization of its first backward pass.
    assert first_mus == [0.5, 0.01, 0.01]


def test_for_env_builds_a_mujoco_teacher_that_labels():
    teacher = ReplanningTeacher.for_env(
        "Hopper-v5", TeacherSettings(horizon=10, initial_iterations=2, iterations_per_replan=1), target_velocity=1.0
    )
    assert teacher.cost.target_velocity == 1.0  # type: ignore[attr-defined]
    x0 = teacher.dynamics.initial_state(seed=0)  # type: ignore[attr-defined]
    teacher.reset(x0)
    lab = teacher.label(0, x0)
    assert lab.mean.shape == (3,) and lab.precision.shape == (3, 3)
    lo, hi = teacher.dynamics.control_bounds  # type: ignore[misc]
    assert np.all(lab.mean >= lo) and np.all(lab.mean <= hi)
    with pytest.raises(ValueError, match="not both"):
        ReplanningTeacher.for_env("Hopper-v5", cost=teacher.cost, target_velocity=1.0)


class _CountingDynamics(LinearDynamics):
    """Linear dynamics that count the steps they were asked to linearize."""

    rows = 0

    def linearize(self, X: Array, U: Array, eps: float = 1e-6, centered: bool = False) -> tuple[Array, Array]:
        self.rows += np.asarray(U).shape[0]
        return super().linearize(X, U, eps, centered)


def test_tail_jacobian_reuse_gives_exact_lq_labels_with_fewer_linearized_steps():
    A, B, Q, R, Qf = _system()
    H, r, F = 12, 3, 4
    teachers = {}
    for fresh in (None, F):
        dyn = _CountingDynamics(A, B)
        base, _ = _lq_teacher(H, r, dyn=dyn)
        teachers[fresh] = ReplanningTeacher(
            dyn, base.cost, TeacherSettings(**{**base.settings.__dict__, "fd_fresh_steps": fresh})
        )
    rng = np.random.default_rng(3)
    x = rng.standard_normal(NX)
    for teacher in teachers.values():
        teacher.reset(x)
    for t in range(9):
        full, reused = teachers[None].label(t, x), teachers[F].label(t, x)
        # Linear dynamics: old Jacobians are the exact ones, so reuse must not change the labels.
        np.testing.assert_allclose(reused.mean, full.mean, atol=1e-10)
        np.testing.assert_allclose(reused.precision, full.precision, rtol=1e-10)
        x = A @ x + B @ full.mean + 0.2 * rng.standard_normal(NX)
    rows_full = teachers[None].dynamics.rows  # type: ignore[attr-defined]
    rows_reused = teachers[F].dynamics.rows  # type: ignore[attr-defined]
    # After the first window, each expansion linearizes the head F and the r new tail steps only.
    assert rows_reused < 0.75 * rows_full


def test_jacobian_cache_serves_old_steps_and_refreshes_the_head():
    A, B, *_ = _system()
    inner = _CountingDynamics(A, B)
    from sb3_gps.trajopt.teacher import WindowJacobianCache

    cache = WindowJacobianCache(inner, fresh_steps=2)
    X, U = np.zeros((7, NX)), np.zeros((6, NU))
    cache.linearize(X, U)
    assert inner.rows == 6
    cache.window_start = 3
    A_c, B_c = cache.linearize(X, U)
    # Head (2 steps) plus global steps 6..8, never linearized before.
    assert inner.rows == 6 + 2 + 3 and cache.reused_rows == 1
    np.testing.assert_array_equal(A_c, np.broadcast_to(A, A_c.shape))
    np.testing.assert_array_equal(B_c, np.broadcast_to(B, B_c.shape))


def test_label_curvature_regularizes_only_the_steps_that_need_it():
    rng = np.random.default_rng(3)
    L = rng.standard_normal((3, NU, NU))
    raw = L @ L.transpose(0, 2, 1) + 0.1 * np.eye(NU)
    raw[1] = np.diag([2.0, -0.5])  # indefinite: this step alone needed mu > 0
    reg = raw + 1e6 * np.eye(NU)
    out = label_curvature(raw, reg)
    assert out is not None
    np.testing.assert_array_equal(out[[0, 2]], raw[[0, 2]])
    np.testing.assert_array_equal(out[1], reg[1])
    raw[2] = np.nan  # a non-finite step also takes the regularized curvature
    out = label_curvature(raw, reg)
    assert out is not None
    np.testing.assert_array_equal(out[2], reg[2])
    reg[1] = np.diag([1.0, -1.0])  # neither is positive definite at step 1
    assert label_curvature(raw, reg) is None
