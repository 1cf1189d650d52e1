"""Tests for sb3_gps.ioc.examples (value iteration, restarts, example generation) and sb3_gps.ioc.cost_loss."""

from __future__ import annotations

import itertools
from functools import cache

import numpy as np
import pytest

from sb3_gps.envs import CoordinatePoint, PlanarNavigationEnv, RobotArmEnv, TroughPeaksCost, TroughPeaksLayout
from sb3_gps.ioc.cost_loss import CostLossEvaluator, control_curvature, cost_loss, evaluation_states
from sb3_gps.ioc.examples import (
    BestOfPlanner,
    RestartPlanner,
    ValueIterationPlanner,
    global_planner,
    globally_optimal_examples,
    locally_optimal_examples,
    task_of,
    trajectory_costs,
)
from sb3_gps.ioc.local_ioc import LocalIOC
from sb3_gps.trajopt import ILQG

NAV = PlanarNavigationEnv()
# Corner starts from which iLQG from small random controls mostly (with the seed below: always) converges to a
# local optimum that walks away from the peaks instead of around them into the trough.
HARD_STARTS = np.array([[0.9, 0.9], [0.95, -0.95], [-0.8, -0.9]])


@cache
def nav_planner() -> ValueIterationPlanner:
    """A coarse but adequate planner for the tests: 31 x 31 states (spacing 0.1), 9 x 9 actions."""
    return ValueIterationPlanner(NAV.dynamics(), NAV.state_grid(31), NAV.action_grid(9), NAV.horizon)


@cache
def nav_evaluator() -> CostLossEvaluator:
    return CostLossEvaluator(NAV, n_states=8, planner=nav_planner())


# ----------------------------------------------------------------------------- value iteration
def test_value_iteration_matches_brute_force_on_grid_aligned_steps() -> None:
    # Steps of 0.25 (5 levels over [-1, 1] times max_step 0.5) are 5 grid spacings: next states land on grid
    # points, interpolation is exact, and V_0 must equal the minimum over all action sequences.
    T = 2
    planner = ValueIterationPlanner(NAV.dynamics(), NAV.state_grid(61), NAV.action_grid(5), T, finetune=False)
    cost = NAV.true_cost()
    V = planner.values(cost)
    pts = planner.grid.points()
    rng = np.random.default_rng(0)
    inner = np.flatnonzero(np.all(np.abs(pts) <= 1.0 + 1e-9, axis=1))
    acts = planner.actions
    for s in rng.choice(inner, size=5, replace=False):
        best = np.inf
        for a1, a2 in itertools.product(range(len(acts)), repeat=2):
            U = acts[[a1, a2]]
            X = NAV.dynamics().rollout(pts[s], U)
            best = min(best, float(np.sum(cost.value(X, U))))
        assert V[0, s] == pytest.approx(best, abs=1e-9)
    np.testing.assert_allclose(V[-1], planner.cost_tables(cost)[1])


def test_value_iteration_paths_beat_random_trajopt() -> None:
    cost = NAV.true_cost()
    planner = nav_planner()
    X0 = np.vstack([HARD_STARTS, NAV.sample_initial_states(np.random.default_rng(1), 4)])
    Xg, Ug = planner.greedy_paths(cost, X0)
    greedy = trajectory_costs(cost, list(zip(Xg, Ug, strict=True)))
    tuned = trajectory_costs(cost, planner.plan(cost, X0))
    opt = ILQG(NAV.dynamics(), cost)
    rng = np.random.default_rng(2)
    local = np.array(
        [opt.solve(x0, 0.3 * rng.standard_normal((NAV.horizon, 2)), compute_controller=False).cost for x0 in X0]
    )
    assert np.all(tuned <= greedy + 1e-9)  # finetuning only improves
    assert np.all(tuned <= local + 1e-6)  # the global plan is never worse than a local optimum ...
    assert np.all(tuned[: len(HARD_STARTS)] < local[: len(HARD_STARTS)] - 1.0)  # ... and much better here
    # The greedy paths are rollouts of the model.
    np.testing.assert_allclose(Xg[0], NAV.dynamics().rollout(X0[0], Ug[0]))


def test_examples_are_model_rollouts_and_global_ones_are_no_worse() -> None:
    glob = globally_optimal_examples(NAV, 4, rng=5, planner=nav_planner())
    loc = locally_optimal_examples(NAV, 4, rng=5)
    dyn = NAV.dynamics()
    for X, U in glob + loc:
        assert X.shape == (NAV.horizon + 1, 2) and U.shape == (NAV.horizon, 2)
        np.testing.assert_allclose(X, dyn.rollout(X[0], U), atol=1e-12)
        assert np.all(np.abs(U) <= 1.0)
    # Same seed, same starts.
    np.testing.assert_array_equal([X[0] for X, _ in glob], [X[0] for X, _ in loc])
    cost = NAV.true_cost()
    assert np.all(trajectory_costs(cost, glob) <= trajectory_costs(cost, loc) + 1e-6)
    short = locally_optimal_examples(NAV, 2, T=5, rng=0)
    assert short[0][1].shape == (5, 2)


def test_arm_planners_2_and_3_links() -> None:
    arm = RobotArmEnv(2, horizon=15)
    vi = ValueIterationPlanner(arm.dynamics(), arm.state_grid((12, 12, 5, 5)), arm.action_grid(3), arm.horizon)
    best = BestOfPlanner([vi, RestartPlanner(arm.dynamics(), arm.horizon, restarts=1)])
    X0 = arm.sample_initial_states(np.random.default_rng(0), 3)
    cost = arm.true_cost()
    paths = best.plan(cost, X0)
    totals = trajectory_costs(cost, paths)
    for planner in best.planners:
        assert np.all(totals <= trajectory_costs(cost, planner.plan(cost, X0)) + 1e-9)
    assert isinstance(global_planner(arm, grid_shape=(6, 6, 3, 3)), BestOfPlanner)
    assert isinstance(global_planner(arm, grid_shape=(6, 6, 3, 3), vi_restarts=0), ValueIterationPlanner)
    arm3 = RobotArmEnv(3, horizon=10)
    planner3 = global_planner(arm3, restarts=1)
    assert isinstance(planner3, RestartPlanner)
    ex = globally_optimal_examples(arm3, 2, rng=0, planner=planner3)
    assert ex[0][0].shape == (11, 6) and ex[0][1].shape == (10, 3)
    result = cost_loss(arm3, arm3.true_cost(), n_states=2, planner=planner3)
    assert result.loss == pytest.approx(0.0, abs=1e-12)


# ----------------------------------------------------------------------------- cost loss
def test_cost_loss_of_the_true_cost_is_zero_and_of_a_wrong_cost_large() -> None:
    ev = nav_evaluator()
    assert ev.initial_states.shape == (8, 2)
    truth = ev.evaluate(NAV.true_cost())
    assert truth.loss == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(truth.learned_path_costs, truth.optimal_path_costs)
    # Scaling a cost does not change its optimal paths.
    assert abs(ev.evaluate(2.5 * NAV.true_cost()).loss) < 0.05
    # Swapping trough and peaks sends every path onto the peaks.
    inverted = TroughPeaksCost(CoordinatePoint(2), TroughPeaksLayout(trough_depth=-1.0, peak_height=-1.0), 4.0)
    wrong = ev.evaluate(inverted)
    assert wrong.loss > 5.0
    assert np.all(wrong.losses > -1e-6)
    assert len(wrong.learned_paths) == 8 and wrong.initial_states.shape == (8, 2)


def test_local_ioc_learns_a_zero_loss_cost_from_locally_optimal_examples() -> None:
    # End to end, as §4.6.1: the grid features are an exact basis, so four locally optimal examples suffice.
    demos = locally_optimal_examples(NAV, 4, rng=11)
    learned = LocalIOC(NAV.dynamics(), NAV.ioc_features()).fit(demos)
    result = nav_evaluator().evaluate(learned)
    assert result.loss < 0.1
    w = learned.weights / learned.weights[-1] * NAV.action_weight  # the overall scale is arbitrary
    np.testing.assert_allclose(w, NAV.true_feature_weights(), atol=0.4)


def test_evaluation_states_are_held_out_and_reproducible() -> None:
    a = evaluation_states(NAV, 32)
    np.testing.assert_array_equal(a, evaluation_states(NAV, 32))
    assert a.shape == (32, 2)
    examples_starts = NAV.sample_initial_states(np.random.default_rng(0), 32)
    assert not np.any(np.all(np.isclose(a[:, None], examples_starts[None]), axis=-1))


# ----------------------------------------------------------------------------- bad inputs
def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="n must be"):
        globally_optimal_examples(NAV, 0, planner=nav_planner())
    with pytest.raises(ValueError, match="n must be"):
        locally_optimal_examples(NAV, 0)
    with pytest.raises(ValueError, match="init_scale"):
        locally_optimal_examples(NAV, 1, init_scale=0.0)
    with pytest.raises(TypeError, match="§4.6 env"):
        task_of(object())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="initial states"):
        nav_planner().plan(NAV.true_cost(), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="axes"):
        ValueIterationPlanner(NAV.dynamics(), RobotArmEnv(2).state_grid(3), NAV.action_grid(3), 5)
    with pytest.raises(ValueError, match="actions"):
        ValueIterationPlanner(NAV.dynamics(), NAV.state_grid(5), np.zeros((3, 3)), 5)
    with pytest.raises(ValueError, match="max_entries"):
        ValueIterationPlanner(NAV.dynamics(), NAV.state_grid(101), NAV.action_grid(9), 5, max_entries=1e5)
    with pytest.raises(ValueError, match="values must have shape"):
        nav_planner().greedy_paths(NAV.true_cost(), np.zeros((1, 2)), values=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="at least one"):
        BestOfPlanner([])
    with pytest.raises(ValueError, match="horizon"):
        BestOfPlanner([RestartPlanner(NAV.dynamics(), 3), RestartPlanner(NAV.dynamics(), 4)])
    with pytest.raises(ValueError):
        RestartPlanner(NAV.dynamics(), 0)
    with pytest.raises(ValueError, match="n must be"):
        evaluation_states(NAV, 0)
    with pytest.raises(ValueError, match="initial_states"):
        CostLossEvaluator(NAV, np.zeros((2, 5)), planner=nav_planner())


def test_match_scale_plans_a_rescaled_cost_like_the_original() -> None:
    # A positive scale leaves a cost's optimal paths unchanged; the evaluator's rescaling must undo it so the
    # planner (absolute iLQG regularization) sees the true cost's units.
    arm3 = RobotArmEnv(3, horizon=10)
    planner = global_planner(arm3, restarts=1)
    true = arm3.true_cost()
    evaluator = CostLossEvaluator(arm3, n_states=2, planner=planner, match_scale=True)
    x0s = evaluator.initial_states
    # The action penalty w |u|^2 has curvature 2 w in every control direction.
    assert control_curvature(true, x0s, 10, 3) == pytest.approx(2.0 * arm3.action_weight, rel=1e-12)
    result = evaluator.evaluate(1e7 * true)
    assert result.scale == pytest.approx(1e-7, rel=1e-12)
    assert result.loss == pytest.approx(0.0, abs=1e-9)
    for (_, U), (_, Uo) in zip(result.learned_paths, evaluator.optimal_paths, strict=True):
        np.testing.assert_allclose(U, Uo, atol=1e-8)
    # Without matching, the unscaled path search is what gets scored (scale stays 1).
    assert CostLossEvaluator(arm3, n_states=2, planner=planner).evaluate(1e7 * true).scale == 1.0
