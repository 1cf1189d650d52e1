"""The pieces the GPS algorithms share and benchmarks use: controllers that own their law, the array store,
the automatic temperature, the env-aware forward velocity, and the public policy rollouts."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sb3_gps import ConstrainedGPS, VariationalGPS
from sb3_gps.algos.array_store import ArrayStore
from sb3_gps.algos.temperature import half_control_range, temperature_factor_for_action_std
from sb3_gps.dynamics import MujocoDynamics
from sb3_gps.evaluation import forward_position_index, mean_forward_velocity, replay_in_env
from sb3_gps.trajopt.controller import LinearGaussianController

T = 30  # GPS_TEST_HORIZON of conftest.py, which builds the demos


def _controller(rng, T=6, nx=3, nu=2, bounds=None):
    chol = np.tril(rng.normal(size=(T, nu, nu))) + 3.0 * np.eye(nu)
    return LinearGaussianController(
        rng.normal(size=(T + 1, nx)),
        rng.normal(size=(T, nu)),
        rng.normal(size=(T, nu, nx)),
        rng.normal(size=(T, nu)),
        chol,
        control_bounds=bounds,
    )


def test_scaled_copy_multiplies_the_covariance_and_keeps_the_law():
    c = _controller(np.random.default_rng(0), bounds=(-np.ones(2), np.ones(2)))
    s = c.scaled(0.3)
    np.testing.assert_allclose(s.cov, 0.3 * c.cov, rtol=1e-12)
    for name in ("X_ref", "U_ref", "K", "k"):
        np.testing.assert_array_equal(getattr(s, name), getattr(c, name))
    np.testing.assert_array_equal(s.control_bounds[1], c.control_bounds[1])
    assert np.all(s.scaled(0.0).cov == 0.0)
    with pytest.raises(ValueError, match="factor"):
        c.scaled(-1.0)


def test_recentred_controller_applies_the_same_actions_along_its_mean_rollout():
    rng = np.random.default_rng(1)
    c = _controller(rng)
    A = 0.3 * rng.normal(size=(3, 3))
    B = rng.normal(size=(3, 2))
    # The controller's noise-free rollout on a linear system: its new nominal.
    X = np.empty((7, 3))
    U = np.empty((6, 2))
    X[0] = c.X_ref[0]
    for t in range(6):
        U[t] = c.mean(t, X[t])
        X[t + 1] = A @ X[t] + B @ U[t]
    r = c.recentered(X, U)
    np.testing.assert_array_equal(r.k, 0.0)
    np.testing.assert_array_equal(r.K, c.K)
    np.testing.assert_array_equal(r.chol, c.chol)
    np.testing.assert_allclose(r.trajectory_mean(X), c.trajectory_mean(X), rtol=1e-12, atol=1e-12)
    # Off the rollout, the new law is the old gains around the new nominal.
    x = rng.normal(size=(4, 3))
    np.testing.assert_allclose(r.mean(2, x), U[2] + (x - X[2]) @ c.K[2].T, rtol=1e-12)


def test_trajectory_mean_over_leading_steps_is_the_per_step_mean():
    c = _controller(np.random.default_rng(2))
    X = np.random.default_rng(3).normal(size=(5, 4, 3))  # 5 trajectories, their first 4 steps
    mu = c.trajectory_mean(X, steps=4)
    assert mu.shape == (5, 4, 2)
    for t in range(4):
        np.testing.assert_allclose(mu[:, t], c.mean(t, X[:, t]), rtol=1e-12)
    full = np.random.default_rng(4).normal(size=(2, 7, 3))
    np.testing.assert_array_equal(c.trajectory_mean(full, steps=6), c.trajectory_mean(full))
    with pytest.raises(ValueError, match="steps"):
        c.trajectory_mean(X, steps=0)
    with pytest.raises(ValueError, match="steps=5"):
        c.trajectory_mean(X, steps=5)


def test_array_store_groups_round_trip_a_controller():
    c = _controller(np.random.default_rng(5), bounds=(-np.ones(2), np.ones(2)))
    store = ArrayStore()
    store.put_group("c1_controller_", c.to_arrays())
    store.put_group("c11_controller_", {"X_ref": np.zeros(1)})
    store.put("c1_controllerless", np.zeros(2))
    restored = LinearGaussianController.from_arrays(store.get_group("c1_controller_"))
    for name in ("X_ref", "U_ref", "K", "k", "chol"):
        np.testing.assert_array_equal(getattr(restored, name), getattr(c, name))
    np.testing.assert_array_equal(restored.control_bounds[0], c.control_bounds[0])
    store.rename("c1_controllerless", "c1_other")
    assert "c1_controllerless" not in store and store.get("c1_other").shape == (2,)
    with pytest.raises(KeyError):
        store.rename("missing", "x")


def test_temperature_factor_gives_the_wanted_median_action_std():
    c = _controller(np.random.default_rng(6))
    half = half_control_range((np.array([-2.0, 0.0]), np.array([2.0, 1.0])), 2)
    np.testing.assert_array_equal(half, [2.0, 0.5])
    np.testing.assert_array_equal(half_control_range((np.array([-np.inf, 0.0]), np.array([np.inf, 4.0])), 2), [1, 2])
    np.testing.assert_array_equal(half_control_range(None, 3), np.ones(3))
    s = c.scaled(temperature_factor_for_action_std(c, 0.05, half))
    std = np.sqrt(np.diagonal(s.cov, axis1=1, axis2=2)) / half
    assert float(np.median(std)) == pytest.approx(0.05, rel=1e-12)
    with pytest.raises(ValueError, match="action_std"):
        temperature_factor_for_action_std(c, 0.0, half)


def test_forward_velocity_is_the_envs_own_on_walkers_and_absent_elsewhere():
    dyn = MujocoDynamics.from_env("Hopper-v5", n_threads=1)
    assert forward_position_index(dyn.model) == 0
    assert forward_position_index(gym.make("Ant-v5").unwrapped.model) == 0
    assert forward_position_index(gym.make("Reacher-v5").unwrapped.model) is None
    x0 = dyn.initial_state(seed=0)
    U = 0.2 * np.sin(np.arange(20)[:, None] * 0.4 + np.arange(dyn.nu)[None])
    X = dyn.rollout(x0, U)
    replay = replay_in_env(gym.make("Hopper-v5"), x0, U)
    # The env reports (x_after - x_before) / dt per step: its mean telescopes to the displacement over T dt.
    assert mean_forward_velocity(dyn, X) == pytest.approx(replay.mean_velocity, rel=1e-9)
    assert mean_forward_velocity(dyn, np.stack([X, X])) == pytest.approx(replay.mean_velocity, rel=1e-9)
    reacher = MujocoDynamics.from_env("Reacher-v5", n_threads=1)
    assert mean_forward_velocity(reacher, np.zeros((2, 5, reacher.nx))) is None
    dyn.close()
    reacher.close()


def test_rollout_policy_is_public_and_repeatable(demos):
    model = ConstrainedGPS("MlpPolicy", "Hopper-v5", horizon=T, demonstrations=demos, n_training_states=2, seed=0)
    X, U = model.rollout_policy()
    assert X.shape == (2, T + 1, model.dynamics.nx) and U.shape == (2, T, model.dynamics.nu)
    X2, _ = model.rollout_policy(deterministic=True)
    np.testing.assert_array_equal(X, X2)
    Xs, _ = model.rollout_policy(deterministic=False)
    assert not np.array_equal(Xs, X)


@pytest.mark.parametrize("cls", [ConstrainedGPS, VariationalGPS])
def test_matching_algorithms_name_their_training_states(cls, demos):
    with pytest.raises(TypeError, match="n_training_states"):
        cls("MlpPolicy", "Hopper-v5", horizon=T, demonstrations=demos, n_samples=2)
    with pytest.raises(ValueError, match="n_training_states must be >= 1"):
        cls("MlpPolicy", "Hopper-v5", horizon=T, demonstrations=demos, n_training_states=0)
    model = cls("MlpPolicy", "Hopper-v5", horizon=T, demonstrations=demos, n_training_states=3, seed=0)
    model.learn(model.steps_per_iteration)
    assert [X.shape for X in model.training_states] == [(3, T, model.dynamics.nx)] * 2


def test_policy_states_quantile_sets_where_the_policys_own_states_train_it(demos, monkeypatch):
    with pytest.raises(ValueError, match="policy_states_quantile"):
        ConstrainedGPS("MlpPolicy", "Hopper-v5", horizon=T, demonstrations=demos, policy_states_quantile=1.0)
    gated = ConstrainedGPS("MlpPolicy", "Hopper-v5", horizon=T, demonstrations=demos, n_training_states=2, seed=0)
    everywhere = ConstrainedGPS(
        "MlpPolicy",
        "Hopper-v5",
        horizon=T,
        demonstrations=demos,
        n_training_states=2,
        seed=0,
        policy_states_quantile=None,
    )
    for model in (gated, everywhere):
        model.learn(model.initial_steps + model.steps_per_iteration)
    # A rollout on q_0's mean that jumps 10 (far outside S_t) in every state coordinate from step 7 on.
    X = np.array(gated.controllers[0].X_ref)
    X[7:] += 10.0
    assert gated._steps_inside_marginal(0, X) == 7
    everywhere.controllers[0], everywhere.state_covs[0] = gated.controllers[0], gated.state_covs[0]
    assert everywhere._steps_inside_marginal(0, X) == T
    X[12:] = np.nan
    assert everywhere._steps_inside_marginal(0, X) == 12
    # A marginal grown to 1e20 along one direction from step 4 (an unstable linearization: S_t + 1e-8 I is singular
    # in float64) still gates the rollout, 1e9 along that direction is inside it, and a step whose marginal is not
    # finite is outside; neither raises.
    covs = gated.state_covs[0]
    v = np.ones(covs.shape[1]) / np.sqrt(covs.shape[1])
    grown = np.array(covs)
    grown[4:] += 1e20 * np.outer(v, v)
    grown[9] = np.inf
    gated.state_covs[0] = grown
    X = np.array(gated.controllers[0].X_ref)
    X[4:] += 1e9 * v
    assert gated._steps_inside_marginal(0, X) == 9
    X[6, 0] += 1e4  # off that direction: outside, since S_6 is not inflated there
    X[6, 1] -= 1e4
    assert gated._steps_inside_marginal(0, X) == 6
    gated.state_covs[0] = covs

    # The next fit sees the marginal samples plus every step of each condition's own rollout.
    seen = []
    real = type(everywhere)._fit_policy_mean

    def spy(self, obs, targets, weights):
        seen.append(obs.shape[0])
        return real(self, obs, targets, weights)

    monkeypatch.setattr(type(everywhere), "_fit_policy_mean", spy)
    everywhere._policy_step()
    n_conditions = len(everywhere.conditions)
    assert seen == [n_conditions * (everywhere.n_training_states + 1) * T]
