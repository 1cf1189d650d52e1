"""Tracking feedback for guiding distributions (:mod:`sb3_gps.trajopt.tracking`): the weights' layout, the
LQR gains against an independent Riccati recursion, and how a model's declaration reaches the GPS classes."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sb3_gps  # noqa: F401  (registers the thesis models)
from sb3_gps.algos import ISGPS, ConstrainedGPS, PolicyGradient
from sb3_gps.envs.thesis_models import WALKER_GAIT_AVERAGE_CONTROL, WALKER_GUIDING
from sb3_gps.trajopt import GuidingDefaults, LinearGaussianController, PlanarTrackingFeedback, declared_guiding

WALKER = "sb3_gps/ThesisWalker2d-v0"


def test_the_tracking_groups_weight_a_planar_models_coordinates() -> None:
    law = PlanarTrackingFeedback(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, control=1.0)
    w = law.weights(nq=9, nv=9, ndx=18)  # the walker: qpos = (x, z, pitch, 6 joints), qvel alike
    assert w.tolist() == [1.0, 2.0, 2.0] + [3.0] * 6 + [4.0, 5.0, 5.0] + [6.0] * 6
    with pytest.raises(ValueError, match="planar"):
        law.weights(nq=15, nv=14, ndx=28)  # a free joint
    with pytest.raises(ValueError, match=">= 0"):
        PlanarTrackingFeedback(forward=-1.0)
    with pytest.raises(ValueError, match="control weight"):
        PlanarTrackingFeedback(control=0.0)


def test_the_tracking_gains_are_the_riccati_gains_of_the_tracking_cost() -> None:
    """Unbounded controls: the gains equal an independent finite-horizon discrete Riccati recursion."""
    rng = np.random.default_rng(0)
    T, nq, nu = 30, 3, 2
    ndx = 2 * nq
    A = np.eye(ndx) + 0.05 * rng.standard_normal((T, ndx, ndx))
    B = 0.1 * rng.standard_normal((T, ndx, nu))
    law = PlanarTrackingFeedback(0.5, 2.0, 0.1, 1.0, 0.3, 0.7, control=0.3)
    K = law.gains(A, B, np.zeros((T, nu)), nq, nq, None)
    Q, R = np.diag([0.5, 2.0, 2.0, 1.0, 0.3, 0.3]), 0.3 * np.eye(nu)
    P = Q.copy()
    expected = np.empty((T, nu, ndx))
    for t in reversed(range(T)):
        expected[t] = -np.linalg.solve(R + B[t].T @ P @ B[t], B[t].T @ P @ A[t])
        closed = A[t] + B[t] @ expected[t]
        P = Q + expected[t].T @ R @ expected[t] + closed.T @ P @ closed
    np.testing.assert_allclose(K, expected, rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="A\\[T, ndx, ndx\\]"):
        law.gains(A[:-1], B, np.zeros((T, nu)), nq, nq, None)


def test_the_thesis_walker_declares_its_guiding_distributions_and_the_gps_classes_use_them() -> None:
    env = gym.make(WALKER)
    assert declared_guiding(env) == WALKER_GUIDING
    assert declared_guiding(gym.make("sb3_gps/ThesisHopper-v0")) == GuidingDefaults()
    assert declared_guiding(None) == GuidingDefaults()
    # The thesis' motor noise: 10 % of the gait's average |u| on each joint.
    np.testing.assert_allclose(env.unwrapped.motor.std, 0.1 * np.asarray(WALKER_GAIT_AVERAGE_CONTROL))

    model = ISGPS("MlpPolicy", WALKER, n_conditions=1, horizon=10, n_threads=1)
    assert model.guiding_feedback == WALKER_GUIDING.feedback
    assert model.initial_action_std == WALKER_GUIDING.action_std
    explicit = ConstrainedGPS("MlpPolicy", WALKER, n_conditions=1, horizon=10, n_threads=1, initial_action_std=0.1)
    assert explicit.initial_action_std == 0.1 and explicit.guiding_feedback == WALKER_GUIDING.feedback
    soft = ISGPS("MlpPolicy", WALKER, n_conditions=1, horizon=10, n_threads=1, guiding_feedback="soft")
    assert soft.guiding_feedback is None
    # Baselines without guiding distributions keep their own exploration noise.
    assert PolicyGradient("MlpPolicy", WALKER, n_conditions=1, horizon=10, n_threads=1).initial_action_std == 0.1
    stock = ISGPS("MlpPolicy", "Walker2d-v5", n_conditions=1, horizon=10, n_threads=1)
    assert stock.guiding_feedback is None and stock.initial_action_std == 0.1
    with pytest.raises(ValueError, match="guiding_feedback"):
        ISGPS("MlpPolicy", WALKER, n_conditions=1, horizon=10, guiding_feedback="tracking")


def test_the_guiding_feedback_replaces_the_gains_along_the_reference_and_keeps_the_rest() -> None:
    model = ISGPS("MlpPolicy", WALKER, n_conditions=1, horizon=8, n_threads=1)
    dyn = model._dyn()
    rng = np.random.default_rng(3)
    T, x0 = 8, dyn.initial_state(seed=0)
    U = 0.2 * rng.standard_normal((T, dyn.nu))
    X = dyn.rollout(x0, U)
    soft = LinearGaussianController(
        X,
        U,
        rng.standard_normal((T, dyn.nu, dyn.ndx)),
        np.zeros((T, dyn.nu)),
        0.05 * np.broadcast_to(np.eye(dyn.nu), (T, dyn.nu, dyn.nu)),
        dyn.state_diff,
        dyn.control_bounds,
    )
    guided = model._with_guiding_feedback(soft)
    A, B = dyn.linearize(X, U, eps=model.ilqg_settings.fd_eps, centered=model.ilqg_settings.fd_centered)
    law = WALKER_GUIDING.feedback
    assert law is not None
    np.testing.assert_array_equal(guided.K, law.gains(A, B, U, dyn.nq, dyn.nv, dyn.control_bounds))
    assert not np.allclose(guided.K, soft.K)
    np.testing.assert_array_equal(guided.chol, soft.chol)
    np.testing.assert_array_equal(guided.X_ref, soft.X_ref)
    # With k = 0 the noise-free mean of the new law is still the reference.
    Xm, Um = dyn.rollout_feedback(x0, guided)
    np.testing.assert_allclose(Xm, X, atol=1e-9)
    np.testing.assert_allclose(Um, U, atol=1e-12)
    kept = ISGPS("MlpPolicy", WALKER, horizon=8, n_threads=1, guiding_feedback="soft")
    assert kept._with_guiding_feedback(soft) is soft
