"""ISGPS (Algorithm 1): the fused importance weights and eq. 5.3 against independent computations, its
autograd gradient against finite differences, the w_r schedule, sample-subset selection and the memory
cap, ablations, and the SB3 plumbing. Short runs (horizon 30, demonstrations instead of MPC)."""

from __future__ import annotations

import csv
import math

import gymnasium as gym
import numpy as np
import pytest
from scipy.special import logsumexp
from stable_baselines3.common.logger import configure

from sb3_gps import ISGPS
from sb3_gps.callbacks import StopTrainingOnIterations

T = 30  # GPS_TEST_HORIZON of conftest.py, which builds the demos


def _model(demos, **kw):
    kw.setdefault("seed", 3)
    kw.setdefault("n_samples", 3)
    kw.setdefault("policy_rollouts", 2)
    kw.setdefault("is_iterations", 20)
    return ISGPS("MlpPolicy", "Hopper-v5", horizon=T, demonstrations=demos, **kw)


@pytest.fixture(scope="module")
def trained(demos):
    model = _model(demos, max_active_samples=3, max_stored_samples=4)
    model.learn(model.initial_steps + 5 * model.steps_per_iteration)
    return model


def test_bad_settings_raise_clear_errors():
    with pytest.raises(ValueError, match="w_r_min <= w_r_init <= w_r_max"):
        ISGPS("MlpPolicy", "Hopper-v5", w_r_init=1.0)
    with pytest.raises(ValueError, match="max_stored_samples >= max_active_samples"):
        ISGPS("MlpPolicy", "Hopper-v5", max_active_samples=10, max_stored_samples=5)
    with pytest.raises(ValueError, match="restart_distribution needs guided=True"):
        ISGPS("MlpPolicy", "Hopper-v5", guided=False, restart_distribution=True)
    with pytest.raises(TypeError, match="Box action space"):
        ISGPS("MlpPolicy", "CartPole-v1")


def _independent_log_q(s, idx):
    """The fused density by its definition: sum_j (n_j / n) prod_t p_j(u_t | x_t), in logs."""
    src = s.source[idx]
    terms = []
    for j in np.unique(src):
        frac = np.mean(src == j)
        terms.append(math.log(frac) + np.cumsum(s.log_p[j][idx], axis=-1))
    return logsumexp(np.stack(terms), axis=0)


def test_fused_density_and_objective_equal_their_definitions(trained):
    model = trained
    active = model._active_sets(model.best_theta)
    for s, (idx, log_q) in zip(model.sample_sets, active, strict=True):
        np.testing.assert_allclose(log_q, _independent_log_q(s, idx), rtol=1e-12, atol=1e-9)
        # Each stored log-density is its sampler's own evaluation of the sample.
        j = int(s.source[idx[0]])
        np.testing.assert_allclose(
            s.log_p[j][idx[0]], model._log_p(s.samplers[j], s.X[idx[:1]], s.U[idx[:1]], s.obs[idx[:1]])[0]
        )
    # Eq. 5.3 in plain numpy: normalized weights of the prefix probabilities, minus w_r log Z_t.
    w_r = 1e-3
    expected = 0.0
    pol = model.policy
    for s, (idx, log_q) in zip(model.sample_sets, active, strict=True):
        log_pi = np.cumsum(pol.log_prob_numpy(s.obs[idx], s.U[idx]), axis=-1)
        log_w = log_pi - log_q
        w = np.exp(log_w - log_w.max(axis=0))
        expected += float(np.sum(w / w.sum(axis=0) * s.cost[idx]))
        expected -= w_r * float(np.sum(logsumexp(log_w, axis=0) - math.log(idx.size)))
    assert float(model._objective(pol, active, w_r).detach()) == pytest.approx(expected, rel=1e-10)


def test_guiding_samples_keep_their_unclipped_draws_and_every_sample_is_costed_as_applied(trained):
    model = trained
    dyn = model._dyn()
    lo, hi = dyn.control_bounds
    outside = 0
    for s in model.sample_sets:
        # The costs are those of the applied (clipped) actions, for guiding and policy samples alike.
        np.testing.assert_allclose(s.cost, model.step_costs(s.X, np.clip(s.U, lo, hi)), rtol=1e-12)
        for i in np.flatnonzero(s.guiding):
            outside += int(np.sum((s.U[i] < lo) | (s.U[i] > hi)))
            # They are the draws behind the trajectory: the simulator, which clamps, replays it from them.
            np.testing.assert_allclose(dyn.rollout(s.X[i, 0], s.U[i]), s.X[i], atol=1e-8)
    # Guiding samples keep their controllers' draws (the applied actions never leave the range), and some draws
    # lie beyond it here, so the checks above see the clipping.
    assert outside > 0
    # The draws are the controller's Gaussian ones: the same generator state gives the same noise.
    q, x0 = model.controllers[0], model.conditions[0]
    state = model.rng.bit_generator.state
    X, applied = model._sample(q, x0, 2)
    model.rng.bit_generator.state = state
    X2, draws = model._sample(q, x0, 2, unclipped=True)
    np.testing.assert_array_equal(X2, X)
    np.testing.assert_allclose(np.clip(draws, lo, hi), applied, rtol=1e-12, atol=1e-14)
    model.rng.bit_generator.state = state
    np.testing.assert_allclose(draws, q.trajectory_unclipped_actions(X, q.sample_noise(model.rng, (2,))), rtol=1e-12)


def test_supervised_fits_use_the_applied_actions(demos):
    # A guiding sample that falls off its nominal draws wild actions from its feedback law; fitted as drawn,
    # they would set the pretrained policy's mean and std.
    model = _model(demos)
    model.learn(model.initial_steps)
    lo, hi = model._dyn().control_bounds
    s = model.sample_sets[0]
    obs = s.obs[s.guiding].reshape(-1, s.obs.shape[-1])
    wild = s.U[s.guiding].reshape(-1, s.U.shape[-1]).copy()
    wild[::5] = np.where(wild[::5] > 0, 100.0, -100.0)
    theta0 = model.policy.get_numpy()
    fitted = model._max_likelihood(theta0, obs, wild)
    np.testing.assert_array_equal(fitted, model._max_likelihood(theta0, obs, np.clip(wild, lo, hi)))
    model.policy.set_from_numpy(fitted)
    assert np.all(model.policy.action_std() < 0.5 * (hi - lo))
    assert np.all(np.abs(model.policy.mean_numpy(obs)) < 2.0 * np.maximum(np.abs(lo), np.abs(hi)))


def test_objective_gradient_equals_finite_differences(trained):
    model = trained
    active = model._active_sets(model.best_theta)
    pol = model.policy
    theta = model.best_theta.copy()

    def phi(p):
        return model._objective(p, active, 1e-3)

    _, grad = pol.loss_and_flat_grad(theta, phi)
    rng = np.random.default_rng(0)
    # Output-layer entries, hidden-layer entries and the log-std (the last nu entries).
    picks = np.concatenate([rng.choice(theta.size - 3, 6, replace=False), np.arange(theta.size - 3, theta.size)])
    for k in picks:
        e = np.zeros_like(theta)
        e[k] = 1e-6
        fp, _ = pol.loss_and_flat_grad(theta + e, phi)
        fm, _ = pol.loss_and_flat_grad(theta - e, phi)
        assert grad[k] == pytest.approx((fp - fm) / 2e-6, rel=1e-5, abs=1e-7)
    pol.set_from_numpy(theta)


def test_w_r_schedule_subset_and_memory_cap(trained, tmp_path):
    model = trained
    # The active subset: every guiding sample plus the max_active_samples best-weighted others.
    for s, (idx, _) in zip(model.sample_sets, model._active_sets(model.best_theta), strict=True):
        assert set(np.flatnonzero(s.guiding)) <= set(idx)
        assert np.sum(~s.guiding[idx]) == min(3, np.sum(~s.guiding))
        # Memory stays flat: at most max_stored_samples non-guiding samples are kept.
        assert np.sum(~s.guiding) <= 4
        assert s.log_p.shape == (len(s.samplers), s.size, T)
        assert set(np.unique(s.source)) == set(range(len(s.samplers)))
    m = _model(_demos_of(model), w_r_init=1e-4)
    m.set_logger(configure(str(tmp_path), ["csv"]))
    m.learn(m.initial_steps + 5 * m.steps_per_iteration)
    rows = [r for r in csv.DictReader(open(tmp_path / "progress.csv")) if r.get("gps/w_r")]
    w_prev = 1e-4
    for r in rows:
        step = 0.1 if int(r["gps/improved"]) else 10.0
        assert float(r["gps/w_r"]) == pytest.approx(min(max(w_prev * step, 1e-6), 1e-2))
        w_prev = float(r["gps/w_r"])
    keys = ("gps/is_objective", "gps/policy_cost", "gps/sample_cost", "gps/effective_sample_size", "time/sim_steps")
    for key in keys:
        assert rows[-1].get(key), key


def _demos_of(model):
    return [(q.X_ref, q.U_ref) for q in model.controllers]


def test_resampling_after_failures_and_ablations(demos):
    m = _model(demos, resample_after=1)
    m.learn(m.initial_steps + m.steps_per_iteration)
    for _ in range(4):
        theta, steps = m.best_theta.copy(), m.num_timesteps
        m.learn(m.steps_per_iteration, reset_num_timesteps=False)  # SB3 adds num_timesteps when not resetting
        improved = not np.array_equal(theta, m.best_theta)
        # With resample_after=1 every failed iteration also draws fresh samples of pi_theta* (line 16).
        drawn = (m.num_timesteps - steps) // (T * len(m.conditions))
        assert drawn == m.policy_rollouts * (1 if improved else 2)
    unreg = _model(demos, regularized=False)
    unreg.learn(unreg.initial_steps + unreg.steps_per_iteration)
    assert np.all(np.isfinite(unreg.best_theta))
    blind = _model(demos, guided=False)
    blind.learn(blind.initial_steps + blind.steps_per_iteration)
    for s, (idx, _) in zip(blind.sample_sets, blind._active_sets(blind.best_theta), strict=True):
        assert not s.guiding[idx].any()
    restart = _model(demos, restart_distribution=True)
    restart.learn(restart.initial_steps + restart.steps_per_iteration)
    s = restart.sample_sets[0]
    starts = s.X[~s.guiding, 0]
    assert not np.allclose(starts, restart.conditions[0])
    for s, (idx, _) in zip(restart.sample_sets, restart._active_sets(restart.best_theta), strict=True):
        assert not s.guiding[idx].any()


def test_stop_on_iterations_runs_exactly_that_many_despite_resampling(demos):
    # resample_after=1 makes failed iterations draw twice the nominal steps, so a step budget of k
    # iterations would stop early; the callback counts iterations instead.
    m = _model(demos, resample_after=1)
    budget = m.initial_steps + 10 * m.steps_per_iteration
    m.learn(budget, callback=StopTrainingOnIterations(3))
    assert m.iteration == 3
    assert m.num_timesteps < budget
    m.learn(budget, callback=StopTrainingOnIterations(5), reset_num_timesteps=False)
    assert m.iteration == 5
    with pytest.raises(ValueError, match="max_iterations"):
        StopTrainingOnIterations(-1)


def test_same_seed_same_results_and_resume_continues_the_same_curve(demos, tmp_path):
    a = _model(demos)
    a.learn(a.initial_steps + 3 * a.steps_per_iteration)
    b = _model(demos)
    b.learn(b.initial_steps + 1 * b.steps_per_iteration)
    b.save(tmp_path / "part")
    c = ISGPS.load(tmp_path / "part", env=gym.make("Hopper-v5"))
    assert c.iteration == 1
    np.testing.assert_array_equal(c.best_theta, b.best_theta)
    c.learn(2 * c.steps_per_iteration, reset_num_timesteps=False)
    np.testing.assert_array_equal(c.best_theta, a.best_theta)
    np.testing.assert_array_equal(c.policy.get_numpy(), a.policy.get_numpy())
    for sa, sc in zip(a.sample_sets, c.sample_sets, strict=True):
        np.testing.assert_array_equal(sa.X, sc.X)
    assert c.w_r == a.w_r
