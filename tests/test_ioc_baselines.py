"""Tests for sb3_gps.ioc.baselines: MaxEnt IRL on a state-action grid and OptV with adapted value bases."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from sb3_gps.costs import Cost
from sb3_gps.envs import PlanarNavigationEnv, RobotArmEnv
from sb3_gps.ioc.baselines import (
    GaussianValueBases,
    MaxEntIRL,
    OptV,
    OptVCost,
    farthest_point_centers,
)
from sb3_gps.ioc.examples import ValueIterationPlanner, globally_optimal_examples
from sb3_gps.ioc.features import ActionSquared, RBFGrid
from sb3_gps.ioc.linear import LinearFeatureCost

NAV = PlanarNavigationEnv(horizon=12)
EPS = 1e-6
# Probe points of the navigation cost: the trough, the four peaks, and four far-out points.
TROUGH = np.array([[0.0, 0.0]])
PEAKS = np.array([[0.5, 0.5], [-0.5, 0.5], [0.5, -0.5], [-0.5, -0.5]])
FAR = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])


@cache
def nav_demos() -> list[tuple[np.ndarray, np.ndarray]]:
    """Eight globally optimal navigation examples (coarse value iteration + finetuning)."""
    planner = ValueIterationPlanner(NAV.dynamics(), NAV.state_grid(31), NAV.action_grid(9), NAV.horizon)
    return globally_optimal_examples(NAV, 8, rng=3, planner=planner)


def state_cost(cost: Cost, P: np.ndarray) -> np.ndarray:
    """The final-state (state-only) part of a cost at planar points."""
    return cost.value(np.stack([P, P], axis=1), np.zeros((P.shape[0], 1, 2)))[:, 1]


# ----------------------------------------------------------------------------- MaxEnt
def small_maxent(**kwargs: float) -> MaxEntIRL:
    features = [RBFGrid((0, 1), -1.0, 1.0, num=3), ActionSquared()]
    return MaxEntIRL(NAV.dynamics(), features, NAV.state_grid(9), NAV.action_grid(3), **kwargs)


def test_maxent_objective_gradient_matches_finite_differences() -> None:
    irl = small_maxent(l2=0.1)
    demos = nav_demos()[:3] + [(nav_demos()[3][0][:7], nav_demos()[3][1][:6])]  # two lengths
    w = np.random.default_rng(0).normal(size=10) * 0.5
    value, grad = irl.objective(w, demos)
    fd = np.array(
        [(irl.objective(w + e, demos)[0] - irl.objective(w - e, demos)[0]) / (2 * EPS) for e in EPS * np.eye(10)]
    )
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7)
    assert np.isfinite(value)


def test_maxent_soft_values_with_zero_cost_are_uniform() -> None:
    irl = small_maxent()
    V, pi = irl._soft_values(np.zeros(10), 4)
    A = irl.actions.shape[0]
    np.testing.assert_allclose(V, -np.log(A) * np.arange(5)[:, None] * np.ones_like(V))
    np.testing.assert_allclose(pi[1:], 1.0 / A)


def test_maxent_prefers_the_demo_region() -> None:
    irl = MaxEntIRL(NAV.dynamics(), NAV.ioc_features(), NAV.state_grid(15), NAV.action_grid(5))
    cost = irl.fit(nav_demos())
    assert isinstance(cost, LinearFeatureCost) and isinstance(cost, Cost)
    assert irl.result_ is not None and irl.result_.converged
    c_trough, c_peaks, c_far = state_cost(cost, TROUGH), state_cost(cost, PEAKS), state_cost(cost, FAR)
    assert c_trough[0] < c_peaks.min() and c_trough[0] < c_far.min()
    assert cost.weights[-1] > 0.0  # actions are penalized


def test_maxent_on_the_two_link_arm_runs() -> None:
    arm = RobotArmEnv(2, horizon=8)
    rng = np.random.default_rng(0)
    demos = []
    for x0 in arm.sample_initial_states(rng, 2):
        U = 0.2 * rng.standard_normal((8, 2))
        demos.append((arm.dynamics().rollout(x0, U), U))
    irl = MaxEntIRL(arm.dynamics(), arm.ioc_features(), arm.state_grid((8, 8, 3, 3)), arm.action_grid(3), max_iter=20)
    cost = irl.fit(demos)
    assert np.all(np.isfinite(cost.weights)) and cost.weights.shape == (26,)


def test_maxent_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="at least one feature"):
        MaxEntIRL(NAV.dynamics(), [], NAV.state_grid(5), NAV.action_grid(3))
    with pytest.raises(ValueError, match="axes"):
        MaxEntIRL(NAV.dynamics(), NAV.ioc_features(), RobotArmEnv(2).state_grid(3), NAV.action_grid(3))
    with pytest.raises(ValueError, match="actions"):
        MaxEntIRL(NAV.dynamics(), NAV.ioc_features(), NAV.state_grid(5), np.zeros((2, 5)))
    with pytest.raises(ValueError, match="l2"):
        MaxEntIRL(NAV.dynamics(), NAV.ioc_features(), NAV.state_grid(5), NAV.action_grid(3), l2=-1.0)
    with pytest.raises(ValueError, match="max_entries"):
        MaxEntIRL(NAV.dynamics(), NAV.ioc_features(), NAV.state_grid(200), NAV.action_grid(9), max_entries=1e5)
    with pytest.raises(ValueError, match="no demonstrations"):
        small_maxent().fit([])
    with pytest.raises(ValueError, match="demo 0"):
        small_maxent().fit([(np.zeros((3, 2)), np.zeros((3, 2)))])


# ----------------------------------------------------------------------------- OptV
def test_value_bases_derivatives_match_finite_differences() -> None:
    rng = np.random.default_rng(0)
    bases = GaussianValueBases(rng.normal(size=(5, 3)), rng.uniform(0.5, 1.5, size=(5, 3)), [True, False, True])
    theta = rng.normal(size=5)
    Y = rng.normal(size=(4, 3))
    v, vx, vxx = bases.value_derivatives(Y, theta)
    np.testing.assert_allclose(v, bases.values(Y) @ theta, atol=1e-12)
    E = EPS * np.eye(3)
    fd_x = np.stack([(bases.values(Y + e) - bases.values(Y - e)) @ theta / (2 * EPS) for e in E], axis=-1)
    fd_xx = np.stack(
        [(bases.value_derivatives(Y + e, theta)[1] - bases.value_derivatives(Y - e, theta)[1]) / (2 * EPS) for e in E],
        -1,
    )
    np.testing.assert_allclose(vx, fd_x, atol=1e-8)
    np.testing.assert_allclose(vxx, fd_xx, atol=1e-8)
    # Periodic axes wrap with period 2 pi.
    np.testing.assert_allclose(bases.values(Y + [2 * np.pi, 0.0, -2 * np.pi]), bases.values(Y), atol=1e-12)
    # Gradients w.r.t. weights, centres and log widths of sum_m coef_m v(y_m).
    coef = rng.normal(size=4)
    d_th, d_c, d_lw = bases.parameter_gradients(Y, theta, coef)

    def total(C: np.ndarray, W: np.ndarray, th: np.ndarray) -> float:
        return float(coef @ (GaussianValueBases(C, W, bases.periodic).values(Y) @ th))

    C0, W0 = bases.centers, bases.widths
    fd_c, fd_lw = np.zeros_like(C0), np.zeros_like(W0)
    for j in range(5):
        for d in range(3):
            D = np.zeros_like(C0)
            D[j, d] = EPS
            fd_c[j, d] = (total(C0 + D, W0, theta) - total(C0 - D, W0, theta)) / (2 * EPS)
            fd_lw[j, d] = (total(C0, W0 * np.exp(D), theta) - total(C0, W0 * np.exp(-D), theta)) / (2 * EPS)
    np.testing.assert_allclose(d_th, bases.values(Y).T @ coef, atol=1e-12)
    np.testing.assert_allclose(d_c, fd_c, atol=1e-8)
    np.testing.assert_allclose(d_lw, fd_lw, atol=1e-8)


def test_optv_cost_derivatives_match_finite_differences_on_the_arm() -> None:
    arm = RobotArmEnv(2, horizon=6)
    rng = np.random.default_rng(1)
    bases = GaussianValueBases(rng.normal(size=(6, 4)), rng.uniform(0.8, 2.0, size=(6, 4)), arm.state_bounds()[2])
    cost = OptVCost(arm.dynamics(), bases, rng.normal(size=6), arm.action_grid(3), arm.action_weight)
    x0 = arm.sample_initial_states(rng, 1)[0]
    U = 0.3 * rng.standard_normal((6, 2))
    X = arm.dynamics().rollout(x0, U)
    d = cost.evaluate(X, U)
    np.testing.assert_allclose(d.l, cost.value(X, U), atol=1e-12)
    E = EPS * np.eye(4)
    fd_x = np.stack([(cost.value(X + e, U) - cost.value(X - e, U)) / (2 * EPS) for e in E], axis=-1)
    fd_xx = np.stack([(cost.evaluate(X + e, U).lx - cost.evaluate(X - e, U).lx) / (2 * EPS) for e in E], axis=-1)
    np.testing.assert_allclose(d.lx, fd_x, atol=1e-7)
    np.testing.assert_allclose(d.lxx, fd_xx, atol=1e-6)
    np.testing.assert_allclose(d.lu, 2 * arm.action_weight * U)
    assert cost.value(X[None].repeat(2, 0), U).shape == (2, 7)


def test_optv_state_cost_of_repeated_states_equals_each_state_alone() -> None:
    # Value iteration asks for many (state, action) pairs that share states; the cost computes each distinct
    # state once and must give every row its own state's value.
    arm = RobotArmEnv(2, horizon=6)
    rng = np.random.default_rng(2)
    bases = GaussianValueBases(rng.normal(size=(6, 4)), rng.uniform(0.8, 2.0, size=(6, 4)), arm.state_bounds()[2])
    cost = OptVCost(arm.dynamics(), bases, rng.normal(size=6), arm.action_grid(3), arm.action_weight)
    states = rng.normal(size=(5, 4))
    X = states[rng.integers(5, size=(7, 3))]  # [7, 3, nx] with repeats
    q = cost.state_cost(X)
    alone = np.array([[cost.state_cost(x[None])[0] for x in row] for row in X])
    np.testing.assert_allclose(q, alone, rtol=0, atol=1e-12)


def test_optv_likelihood_gradient_and_fit_improve_the_likelihood() -> None:
    optv = OptV(NAV.dynamics(), NAV.action_grid(5), NAV.action_weight, n_bases=9, adapt=False)
    demos = nav_demos()
    x_next, alt = optv._transitions(demos)
    bases = optv._initial_bases(demos)
    theta = np.random.default_rng(0).normal(size=9)
    value, coef, pts = optv._nll(bases, theta, x_next, alt)
    grad = bases.values(pts).T @ coef
    fd = np.array(
        [
            (optv._nll(bases, theta + e, x_next, alt)[0] - optv._nll(bases, theta - e, x_next, alt)[0]) / (2 * EPS)
            for e in EPS * np.eye(9)
        ]
    )
    np.testing.assert_allclose(grad, fd, atol=1e-8)
    cost = optv.fit(demos)
    assert optv.result_ is not None and optv.result_.converged
    assert optv._nll(cost.bases, cost.theta, x_next, alt)[0] < optv._nll(bases, np.zeros(9), x_next, alt)[0]


@pytest.mark.parametrize("adapt", [False, True])
def test_optv_prefers_the_demo_region(adapt: bool) -> None:
    optv = OptV(NAV.dynamics(), NAV.action_grid(5), NAV.action_weight, adapt=adapt, adapt_iter=30)
    cost = optv.fit(nav_demos())
    assert isinstance(cost, OptVCost) and isinstance(cost, Cost)
    q_trough = cost.state_cost(TROUGH)[0]
    assert q_trough < cost.state_cost(PEAKS).min()
    assert q_trough < cost.state_cost(FAR).mean()
    np.testing.assert_allclose(state_cost(cost, FAR), cost.state_cost(FAR))


def test_optv_on_the_two_link_arm_runs() -> None:
    arm = RobotArmEnv(2, horizon=8)
    rng = np.random.default_rng(0)
    demos = []
    for x0 in arm.sample_initial_states(rng, 2):
        U = 0.2 * rng.standard_normal((8, 2))
        demos.append((arm.dynamics().rollout(x0, U), U))
    optv = OptV(
        arm.dynamics(), arm.action_grid(3), arm.action_weight, n_bases=6, periodic=arm.state_bounds()[2], adapt_iter=5
    )
    cost = optv.fit(demos)
    assert np.all(np.isfinite(cost.value(*demos[0])))


def test_farthest_point_centers_spread_out() -> None:
    P = np.array([[0.0, 0.0], [0.01, 0.0], [1.0, 1.0], [0.0, 1.0], [0.02, 0.01]])
    C = farthest_point_centers(P, 3, [False, False], [1.0, 1.0])
    np.testing.assert_array_equal(C, P[[0, 2, 3]])
    assert farthest_point_centers(P, 10, [False, False], [1.0, 1.0]).shape == (5, 2)


def test_optv_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="actions"):
        OptV(NAV.dynamics(), np.zeros((1, 2)), 1.0)
    with pytest.raises(ValueError, match="action_weight"):
        OptV(NAV.dynamics(), NAV.action_grid(3), -1.0)
    with pytest.raises(ValueError, match="n_bases"):
        OptV(NAV.dynamics(), NAV.action_grid(3), 1.0, n_bases=0)
    with pytest.raises(ValueError, match="adapt_iter"):
        OptV(NAV.dynamics(), NAV.action_grid(3), 1.0, adapt_iter=0)
    with pytest.raises(ValueError, match="widths"):
        GaussianValueBases(np.zeros((2, 2)), -np.ones((2, 2)), False)
    with pytest.raises(ValueError, match="no demonstrations"):
        OptV(NAV.dynamics(), NAV.action_grid(3), 1.0).fit([])
