"""Tests for the analytic test systems and the rollout mixins of :mod:`sb3_gps.dynamics.base`."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_gps.dynamics.analytic import LinearDynamics, PendulumDynamics
from sb3_gps.dynamics.base import Array, Dynamics, FeedbackPolicy


def _central_jacobians(dyn: PendulumDynamics, x: Array, u: Array, eps: float = 1e-6) -> tuple[Array, Array]:
    """Central finite differences of ``dyn.step`` at one ``(x, u)``, independent of ``linearize``."""
    A = np.empty((2, 2))
    B = np.empty((2, 1))
    for i in range(2):
        e = np.zeros(2)
        e[i] = eps
        A[:, i] = (dyn.step(x + e, u) - dyn.step(x - e, u)) / (2 * eps)
    e_u = np.array([eps])
    B[:, 0] = (dyn.step(x, u + e_u) - dyn.step(x, u - e_u)) / (2 * eps)
    return A, B


class _AffinePolicy:
    """``u = G x + h_t + s * noise`` for rollout tests."""

    def __init__(self, G: Array, h: Array, scale: float = 1.0) -> None:
        self.G, self.h, self.scale = G, h, scale

    @property
    def horizon(self) -> int:
        return self.h.shape[0]

    def act(self, t: int, x: Array, noise: Array | None = None) -> Array:
        u = x @ self.G.T + self.h[t]
        return u if noise is None else u + self.scale * noise


def test_protocols_are_satisfied() -> None:
    assert isinstance(PendulumDynamics(), Dynamics)
    assert isinstance(LinearDynamics(np.eye(2), np.ones((2, 1))), Dynamics)
    assert isinstance(_AffinePolicy(np.zeros((1, 2)), np.zeros((3, 1))), FeedbackPolicy)


def test_pendulum_step_is_semi_implicit_euler() -> None:
    dyn = PendulumDynamics(mass=2.0, length=0.5, gravity=9.0, damping=0.3, dt=0.1, max_torque=None)
    x = np.array([0.4, -1.2])
    u = np.array([0.7])
    acc = (0.7 - 0.3 * -1.2) / (2.0 * 0.25) - 9.0 / 0.5 * np.sin(0.4)
    v = -1.2 + 0.1 * acc
    np.testing.assert_allclose(dyn.step(x, u), [0.4 + 0.1 * v, v], rtol=1e-14)


def test_pendulum_jacobians_match_finite_differences() -> None:
    dyn = PendulumDynamics()
    rng = np.random.default_rng(0)
    X = np.stack([rng.uniform(-4, 4, 20), rng.uniform(-5, 5, 20)], axis=1)
    U = rng.uniform(-2.5, 2.5, (20, 1))  # strictly inside the +-3 limits
    A, B = dyn.linearize(X, U)
    assert A.shape == (20, 2, 2) and B.shape == (20, 2, 1)
    for t in range(20):
        A_fd, B_fd = _central_jacobians(dyn, X[t], U[t])
        np.testing.assert_allclose(A[t], A_fd, atol=1e-8)
        np.testing.assert_allclose(B[t], B_fd, atol=1e-8)
    # Also accepts X with T + 1 rows.
    A2, _ = dyn.linearize(np.vstack([X, X[:1]]), U)
    np.testing.assert_array_equal(A, A2)


def test_pendulum_saturation_and_its_derivative() -> None:
    dyn = PendulumDynamics(max_torque=1.5)
    x = np.array([[0.3, 0.2], [0.3, 0.2]])
    np.testing.assert_array_equal(dyn.step(x, np.array([[10.0], [-10.0]])), dyn.step(x, [[1.5], [-1.5]]))
    _, B = dyn.linearize(x, np.array([[10.0], [0.5]]))
    np.testing.assert_array_equal(B[0], 0.0)  # the saturated transition does not depend on u
    assert np.all(B[1] != 0.0)
    lo, hi = dyn.control_bounds  # type: ignore[misc]
    np.testing.assert_array_equal(lo, [-1.5])
    np.testing.assert_array_equal(hi, [1.5])
    assert PendulumDynamics(max_torque=None).control_bounds is None


def test_pendulum_batched_step_broadcasts() -> None:
    dyn = PendulumDynamics()
    x = np.zeros((4, 3, 2))
    u = np.ones((3, 1))
    out = dyn.step(x, u)
    assert out.shape == (4, 3, 2)
    np.testing.assert_array_equal(out[0], dyn.step(np.zeros((3, 2)), u))


def test_bad_shapes_raise() -> None:
    dyn = PendulumDynamics()
    with pytest.raises(ValueError, match="states"):
        dyn.step(np.zeros(3), np.zeros(1))
    with pytest.raises(ValueError, match="controls"):
        dyn.step(np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="X must have shape"):
        dyn.linearize(np.zeros((5, 2)), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="A must have shape"):
        LinearDynamics(np.zeros((2, 3)), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="B must have shape"):
        LinearDynamics(np.eye(2), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="disagree"):
        LinearDynamics(np.zeros((4, 2, 2)), np.zeros((5, 2, 1)))
    with pytest.raises(ValueError, match="lower <= upper"):
        LinearDynamics(np.eye(2), np.ones((2, 1)), control_bounds=(1.0, -1.0))


def test_linear_time_invariant_rollout_and_linearize() -> None:
    rng = np.random.default_rng(1)
    A, B, c = rng.standard_normal((3, 3)) * 0.5, rng.standard_normal((3, 2)), rng.standard_normal(3)
    dyn = LinearDynamics(A, B, c)
    x0 = rng.standard_normal(3)
    U = rng.standard_normal((6, 2))
    X = dyn.rollout(x0, U)
    x = x0
    for t in range(6):
        x = A @ x + B @ U[t] + c
        np.testing.assert_allclose(X[t + 1], x, rtol=1e-12)
    Aj, Bj = dyn.linearize(X, U)
    np.testing.assert_array_equal(Aj, np.broadcast_to(A, (6, 3, 3)))
    np.testing.assert_array_equal(Bj, np.broadcast_to(B, (6, 3, 2)))
    # Batched rollout: a batch of initial states against one control sequence.
    Xb = dyn.rollout(np.stack([x0, 2 * x0]), U)
    assert Xb.shape == (2, 7, 3)
    np.testing.assert_allclose(Xb[0], X)


def test_linear_time_varying() -> None:
    rng = np.random.default_rng(2)
    T = 5
    A, B, c = rng.standard_normal((T, 2, 2)), rng.standard_normal((T, 2, 1)), rng.standard_normal((T, 2))
    dyn = LinearDynamics(A, B, c)
    assert dyn.horizon == T
    x0 = rng.standard_normal(2)
    U = rng.standard_normal((T, 1))
    X = dyn.rollout(x0, U)
    for t in range(T):
        np.testing.assert_allclose(X[t + 1], A[t] @ X[t] + B[t] @ U[t] + c[t], rtol=1e-12)
    Aj, Bj = dyn.linearize(X, U)
    np.testing.assert_array_equal(Aj, A)
    np.testing.assert_array_equal(Bj, B)
    with pytest.raises(ValueError, match="step_at"):
        dyn.step(x0, U[0])
    with pytest.raises(ValueError, match="horizon"):
        dyn.linearize(np.zeros((T + 2, 2)), np.zeros((T + 1, 1)))


def test_linear_saturation() -> None:
    dyn = LinearDynamics(np.eye(2), np.eye(2), control_bounds=(np.array([-1.0, -2.0]), np.array([1.0, 2.0])))
    np.testing.assert_array_equal(dyn.step(np.zeros(2), np.array([5.0, -5.0])), [1.0, -2.0])
    _, B = dyn.linearize(np.zeros((2, 2)), np.array([[5.0, 0.0]]))
    np.testing.assert_array_equal(B[0], [[0.0, 0.0], [0.0, 1.0]])


def test_rollout_feedback_matches_manual_loop_and_records_commands() -> None:
    rng = np.random.default_rng(3)
    A, B = np.eye(2) + 0.1 * rng.standard_normal((2, 2)), rng.standard_normal((2, 1))
    dyn = LinearDynamics(A, B, control_bounds=(-0.5, 0.5))
    G = rng.standard_normal((1, 2))
    h = rng.standard_normal((4, 1))
    policy = _AffinePolicy(G, h, scale=0.3)
    x0 = rng.standard_normal((3, 2))
    noise = rng.standard_normal((3, 4, 1))
    X, U = dyn.rollout_feedback(x0, policy, noise)
    assert X.shape == (3, 5, 2) and U.shape == (3, 4, 1)
    x = x0
    for t in range(4):
        u = x @ G.T + h[t] + 0.3 * noise[:, t]
        np.testing.assert_allclose(U[:, t], u)  # the commanded (unsaturated) control
        x = x @ A.T + np.clip(u, -0.5, 0.5) @ B.T
        np.testing.assert_allclose(X[:, t + 1], x)


def test_rollout_feedback_per_trajectory_policies_step_in_lockstep() -> None:
    rng = np.random.default_rng(5)
    dyn = PendulumDynamics()
    policies = [_AffinePolicy(rng.standard_normal((1, 2)), rng.standard_normal((6, 1)), scale=0.2) for _ in range(3)]
    x0 = rng.standard_normal((3, 2))
    noise = rng.standard_normal((3, 6, 1))
    X, U = dyn.rollout_feedback(x0, policies, noise)
    for i, p in enumerate(policies):
        Xi, Ui = dyn.rollout_feedback(x0[i], p, noise[i])
        np.testing.assert_allclose(X[i], Xi, rtol=0, atol=1e-14)
        np.testing.assert_allclose(U[i], Ui, rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match="empty"):
        dyn.rollout_feedback(x0, [])
    with pytest.raises(ValueError, match="horizon"):
        dyn.rollout_feedback(x0[:2], [policies[0], _AffinePolicy(np.zeros((1, 2)), np.zeros((2, 1)))])


def test_rollout_feedback_noise_carries_the_batch() -> None:
    dyn = PendulumDynamics()
    policy = _AffinePolicy(np.zeros((1, 2)), np.zeros((3, 1)))
    X, U = dyn.rollout_feedback(np.zeros(2), policy, np.ones((5, 3, 1)))
    assert X.shape == (5, 4, 2) and U.shape == (5, 3, 1)
    with pytest.raises(ValueError, match="noise"):
        dyn.rollout_feedback(np.zeros(2), policy, np.ones((5, 2, 1)))


def test_euclidean_state_diff_add() -> None:
    dyn = PendulumDynamics()
    x_ref = np.array([1.0, 2.0])
    x = np.array([[3.0, -1.0], [0.0, 0.0]])
    dx = dyn.state_diff(x_ref, x)
    np.testing.assert_array_equal(dx, x - x_ref)
    np.testing.assert_array_equal(dyn.state_add(x_ref, dx), x)
