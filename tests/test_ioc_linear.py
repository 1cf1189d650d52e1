"""Tests for sb3_gps.ioc.linear: the linear-feature cost, the §4.4 optimization, and recovery of a known
LQ cost from demos sampled from its soft-optimal (MaxEnt) policy."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from sb3_gps.costs import Cost
from sb3_gps.dynamics.analytic import LinearDynamics
from sb3_gps.ioc.features import ActionSquared, LinearState, QuadraticSetpoint, RBFGrid
from sb3_gps.ioc.likelihood import log_likelihood
from sb3_gps.ioc.linear import LinearFeatureCost, LinearLikelihood
from sb3_gps.ioc.local_ioc import DummyRegularizer, IOCOptimizationError, LocalIOC
from sb3_gps.trajopt import ILQG

# A stable, fully actuated 2-D LQ system: every weight shapes the actions strongly, so a few thousand
# demo actions pin the weights down to about 1% (the overall cost scale can only be learned from the
# demos' spread around the optimum: its relative standard error is about sqrt(2 / (N T nu))).
DYN = LinearDynamics([[1.0, 0.2], [-0.1, 0.9]], [[1.0, 0.0], [0.3, 1.0]])
FEATURES = [QuadraticSetpoint([0, 1], [1.0, -0.5]), ActionSquared()]
W_TRUE = np.array([20.0, 10.0, 5.0])
T = 10


@cache
def soft_optimal_demos(n: int, seed: int) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """Demos sampled from the true cost's MaxEnt policy ``N(U + K (x - X), Q_uu^{-1})`` (iLQG, temperature 1).

    For LQ problems this affine policy is the exact soft-optimal policy at every state, so initial states
    are drawn widely around the nominal one to make the state weights identifiable.
    """
    true_cost = LinearFeatureCost(FEATURES, W_TRUE)
    sol = ILQG(DYN, true_cost, temperature=1.0, mu_init=0.0).solve(np.zeros(2), np.zeros((T, 2)))
    ctrl = sol.controller
    assert ctrl is not None and sol.converged
    rng = np.random.default_rng(seed)
    X, U = DYN.rollout_feedback(rng.normal(size=(n, 2)) * 5.0, ctrl, ctrl.sample_noise(rng, (n,)))
    return tuple((X[i], U[i]) for i in range(n))


# ----------------------------------------------------------------------------- the cost
def test_linear_feature_cost_is_the_weighted_feature_sum() -> None:
    rng = np.random.default_rng(0)
    X, U = rng.normal(size=(T + 1, 2)), rng.normal(size=(T, 2))
    feats = [QuadraticSetpoint([0, 1], [0.5, 0.0]), ActionSquared(per_dimension=True, nu=2), RBFGrid(num=2)]
    w = rng.normal(size=8)
    cost = LinearFeatureCost(feats, w)
    assert isinstance(cost, Cost)
    d = cost.evaluate(X, U)
    parts = [f.evaluate(X, U) for f in feats]
    fx = np.concatenate([p.fx for p in parts], axis=1)
    fuu = np.concatenate([p.fuu for p in parts], axis=1)
    np.testing.assert_allclose(d.lx, np.einsum("tkd,k->td", fx, w), rtol=1e-13)
    np.testing.assert_allclose(d.luu, np.einsum("tkij,k->tij", fuu, w), rtol=1e-13)
    np.testing.assert_allclose(d.l, cost.value(X, U), rtol=1e-13)
    batched = cost.value(np.stack([X, 2 * X]), np.stack([U, -U]))
    np.testing.assert_allclose(batched[1], cost.value(2 * X, -U), rtol=1e-13)
    assert len(cost.labels) == 8 and "0:" in repr(cost)
    with pytest.raises(ValueError, match="8 weights"):
        LinearFeatureCost(feats, w[:-1])
    with pytest.raises(ValueError, match="finite"):
        LinearFeatureCost(feats, np.full(8, np.nan))
    with pytest.raises(ValueError, match="at least one feature"):
        LinearFeatureCost([], [])
    with pytest.raises(ValueError, match="Feature protocol"):
        LinearFeatureCost([object()], [1.0])  # type: ignore[list-item]


def test_dummy_regularizer_has_zero_gradient_and_identity_hessian() -> None:
    X, U = np.random.default_rng(1).normal(size=(T + 1, 3)), np.ones((T, 2))
    d = DummyRegularizer().evaluate(X, U)
    assert np.all(d.f == 0.0) and np.all(d.fx == 0.0) and np.all(d.fu == 0.0) and np.all(d.fux == 0.0)
    np.testing.assert_array_equal(d.fxx[:, 0], np.broadcast_to(np.eye(3), (T + 1, 3, 3)))
    np.testing.assert_array_equal(d.fuu[:, 0], np.broadcast_to(np.eye(2), (T, 2, 2)))
    assert DummyRegularizer().value(X, U).shape == (T + 1, 1)


# ----------------------------------------------------------------------------- recovery
def test_recovers_true_lq_weights_from_soft_optimal_demos() -> None:
    demos = list(soft_optimal_demos(1000, 0))
    ioc = LocalIOC(DYN, FEATURES)
    learned = ioc.fit(demos)
    res = ioc.result_
    assert res is not None and res.converged
    np.testing.assert_allclose(learned.weights, W_TRUE, rtol=0.05)
    # The regularizer has been driven to zero (§4.4's termination criterion).
    assert res.reg_weight <= 1e-5 * np.max(np.abs(learned.weights))
    # The learned weights are a maximum of the likelihood: better than the truth on the training demos.
    assert res.log_likelihood == pytest.approx(log_likelihood(DYN, learned, demos), rel=1e-10)
    assert res.log_likelihood >= log_likelihood(DYN, LinearFeatureCost(FEATURES, W_TRUE), demos)
    # The learned cost drives iLQG to the true cost's optimal trajectory from a new initial state.
    x0 = np.array([-3.0, 2.0])
    ref = ILQG(DYN, LinearFeatureCost(FEATURES, W_TRUE), mu_init=0.0).solve(x0, np.zeros((T, 2)))
    got = ILQG(DYN, learned, mu_init=0.0).solve(x0, np.zeros((T, 2)))
    np.testing.assert_allclose(got.X, ref.X, atol=0.05 * np.max(np.abs(ref.X)))


def test_recovery_fails_with_the_wrong_features() -> None:
    # The recovery test can fail: with the setpoint on the wrong target, the weights are not recovered.
    demos = list(soft_optimal_demos(300, 1))
    wrong = [QuadraticSetpoint([0, 1], [0.0, 0.0]), ActionSquared()]
    learned = LocalIOC(DYN, wrong).fit(demos)
    assert np.max(np.abs(learned.weights / W_TRUE - 1.0)) > 0.05


def test_infeasible_start_is_recovered_by_doubling_and_restarts() -> None:
    demos = list(soft_optimal_demos(300, 1))
    good = LocalIOC(DYN, FEATURES).fit(demos)
    # Negative initial weights: Q_uu is indefinite until the regularizer is doubled, and the first
    # L-BFGS-B runs hit the undefined region.
    ioc = LocalIOC(DYN, FEATURES, init_weights=[-5.0, -5.0, -1.0])
    bad = ioc.fit(demos)
    res = ioc.result_
    assert res is not None
    assert res.reg_weight_init == 8.0  # 1 -> 2 -> 4 -> 8
    assert not LinearLikelihood(DYN, [*FEATURES, DummyRegularizer()], demos).positive_definite([-5.0, -5.0, -1.0, 4.0])
    assert sum(r.infeasible_evaluations for r in res.rounds) > 0
    np.testing.assert_allclose(bad.weights, good.weights, rtol=1e-4)


def test_augmented_lagrangian_schedule_follows_section_4_4() -> None:
    demos = list(soft_optimal_demos(100, 2))
    # A small start (w_r = 1e-3 is already positive definite here) and a small mu: w_r first grows, which
    # must raise mu, then decreases, which must leave it alone.
    ioc = LocalIOC(DYN, FEATURES, mu_init=1e-2, reg_init=1e-3)
    ioc.fit(demos)
    res = ioc.result_
    assert res is not None and res.converged and len(res.rounds) >= 3
    rounds = res.rounds
    assert res.reg_weight_init == 1e-3
    assert rounds[0].mu == 1e-2 and rounds[0].lam == 0.0
    prev = res.reg_weight_init
    raised = 0
    for r0, r1 in zip(rounds[:-1], rounds[1:], strict=True):
        assert r1.lam == pytest.approx(r0.lam - r0.mu * r0.reg_weight, rel=1e-12)
        increase = r0.reg_weight >= prev
        raised += increase
        assert r1.mu == pytest.approx(r0.mu * (10.0 if increase else 1.0), rel=1e-12)
        prev = r0.reg_weight
    assert raised >= 1 and any(r1.reg_weight < r0.reg_weight for r0, r1 in zip(rounds[:-1], rounds[1:], strict=True))
    assert rounds[-1].reg_weight <= 1e-5 * np.max(np.abs(res.weights))
    assert math.isfinite(res.log_likelihood)


def test_literal_rule_can_stall_and_min_decrease_fixes_it() -> None:
    demos = list(soft_optimal_demos(100, 2))
    # mu far below the curvature: w_r shrinks a little every round, so §4.4's rule never raises mu.
    literal = LocalIOC(DYN, FEATURES, mu_init=1e-3, reg_init=64.0, max_rounds=10)
    with pytest.raises(IOCOptimizationError):
        literal.fit(demos)
    assert literal.result_ is not None and {r.mu for r in literal.result_.rounds} == {1e-3}
    strict = LocalIOC(DYN, FEATURES, mu_init=1e-3, reg_init=64.0, max_rounds=10, min_decrease=0.5)
    learned = strict.fit(demos)
    assert strict.result_ is not None and strict.result_.converged
    reference = LocalIOC(DYN, FEATURES).fit(demos)
    np.testing.assert_allclose(learned.weights, reference.weights, rtol=1e-3)


# ----------------------------------------------------------------------------- errors
def test_bad_demos_raise_clear_errors() -> None:
    ioc = LocalIOC(DYN, FEATURES)
    X, U = soft_optimal_demos(100, 0)[0]
    with pytest.raises(ValueError, match="no demonstrations"):
        ioc.fit([])
    with pytest.raises(ValueError, match="wrap a single demo"):
        ioc.fit((X, U))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"demo 1: X must have shape \[T \+ 1 = 11"):
        ioc.fit([(X, U), (X[:-1], U)])
    with pytest.raises(ValueError, match="nu=2"):
        ioc.fit([(X, U[:, :1])])
    with pytest.raises(ValueError, match="nx=2"):
        ioc.fit([(np.hstack([X, X]), U)])
    Xn = X.copy()
    Xn[3, 0] = np.nan
    with pytest.raises(ValueError, match="demo 0: X has 1 NaN or inf"):
        ioc.fit([(Xn, U)])
    Ui = U.copy()
    Ui[0, 1] = -np.inf
    with pytest.raises(ValueError, match="demo 1: U has 1 NaN or inf"):
        ioc.fit([(X, U), (X, Ui)])


def test_bad_configuration_raises() -> None:
    with pytest.raises(ValueError, match="unknown cost_model"):
        LocalIOC(DYN, FEATURES, cost_model="quadratic")
    with pytest.raises(ValueError, match="at least one feature"):
        LocalIOC(DYN, [])
    with pytest.raises(ValueError, match="init_weights must be 3"):
        LocalIOC(DYN, FEATURES, init_weights=[1.0, 2.0])
    with pytest.raises(ValueError, match="reg_init"):
        LocalIOC(DYN, FEATURES, reg_init=0.0)
    with pytest.raises(ValueError, match="min_decrease"):
        LocalIOC(DYN, FEATURES, min_decrease=1.5)
    with pytest.raises(ValueError, match="Feature protocol"):
        LocalIOC(DYN, [LinearState([0]), "x0"])  # type: ignore[list-item]


def test_no_positive_definite_start_says_what_to_change() -> None:
    demos = list(soft_optimal_demos(100, 0))
    ioc = LocalIOC(DYN, FEATURES, init_weights=[-50.0, -50.0, -50.0], reg_max=16.0)
    with pytest.raises(IOCOptimizationError, match="increase reg_max.*init_weights"):
        ioc.fit(demos)


def test_unfinished_augmented_lagrangian_raises_but_keeps_result() -> None:
    demos = list(soft_optimal_demos(100, 0))
    ioc = LocalIOC(DYN, FEATURES, mu_init=1e-6, reg_init=64.0, max_rounds=1)
    with pytest.raises(IOCOptimizationError, match="increase max_rounds or mu_init"):
        ioc.fit(demos)
    assert ioc.result_ is not None and not ioc.result_.converged and len(ioc.result_.rounds) == 1
    assert math.isfinite(ioc.result_.log_likelihood_regularized)


def test_nonnegative_weights_hold_a_weight_at_zero_where_the_likelihood_wants_it_negative() -> None:
    # The true cost rewards large x0 (a negative weight on a linear term): unconstrained, local IOC recovers
    # that; held >= 0, the weight sits at the bound and the others are the fit without the feature.
    features = [*FEATURES, LinearState([0])]
    true_cost = LinearFeatureCost(features, [*W_TRUE, -4.0])
    sol = ILQG(DYN, true_cost, temperature=1.0, mu_init=0.0).solve(np.zeros(2), np.zeros((T, 2)))
    ctrl = sol.controller
    assert ctrl is not None
    rng = np.random.default_rng(3)
    X, U = DYN.rollout_feedback(rng.normal(size=(300, 2)) * 5.0, ctrl, ctrl.sample_noise(rng, (300,)))
    demos = [(X[i], U[i]) for i in range(300)]
    free = LocalIOC(DYN, features).fit(demos)
    assert free.weights[3] == pytest.approx(-4.0, rel=0.1)
    held = LocalIOC(DYN, features, nonnegative_weights=[3]).fit(demos)
    assert held.weights[3] == 0.0
    without = LocalIOC(DYN, FEATURES).fit(demos)
    np.testing.assert_allclose(held.weights[:3], without.weights, rtol=1e-4)
    with pytest.raises(ValueError, match="nonnegative_weights must index"):
        LocalIOC(DYN, features, nonnegative_weights=[4])
    with pytest.raises(ValueError, match="nonnegative_weights must index"):
        LocalIOC(DYN, features, init_weights=[1.0, 1.0, 1.0, -1.0], nonnegative_weights=[3])


def test_a_non_finite_gradient_is_treated_as_the_undefined_region(monkeypatch: pytest.MonkeyPatch) -> None:
    # The GP's gradient can overflow to NaN where its value is still finite. Such a point must be rejected
    # like a non-positive-definite one, not handed to L-BFGS-B (whose next iterate would then be NaN).
    demos = list(soft_optimal_demos(300, 1))
    good = LocalIOC(DYN, FEATURES).fit(demos)
    exact = LinearLikelihood.value_and_grad

    def nan_gradient_below(self: LinearLikelihood, z: np.ndarray) -> tuple[float, np.ndarray | None]:
        value, grad = exact(self, z)
        if grad is not None and np.asarray(z)[0] < 0.9 * good.weights[0]:
            grad = np.full_like(grad, np.nan)
        return value, grad

    monkeypatch.setattr(LinearLikelihood, "value_and_grad", nan_gradient_below)
    # Started above the optimum, the line searches overshoot into the poisoned region on the way down.
    ioc = LocalIOC(DYN, FEATURES, init_weights=[100.0, 10.0, 5.0])
    learned = ioc.fit(demos)
    assert ioc.result_ is not None and ioc.result_.converged
    assert sum(r.infeasible_evaluations for r in ioc.result_.rounds) > 0
    np.testing.assert_allclose(learned.weights, good.weights, rtol=1e-6)
