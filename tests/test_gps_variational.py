"""VariationalGPS (Algorithm 2): the annealing schedule, the M-step's covariance maximizer, learning, SB3 plumbing.

Short runs (horizon 30, demonstrations instead of MPC) that test the algorithm's pieces and plumbing; the
learning behaviour on full 500-step tasks is shown by ``benchmarks/train_gps.py --algo vgps``.
"""

from __future__ import annotations

import csv
import math

import gymnasium as gym
import numpy as np
import pytest
from scipy.optimize import minimize
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

from sb3_gps import VariationalGPS

T = 30  # GPS_TEST_HORIZON of conftest.py, which builds the demos


def _model(demos, **kw):
    kw.setdefault("seed", 3)
    return VariationalGPS("MlpPolicy", "Hopper-v5", horizon=T, demonstrations=demos, n_training_states=2, **kw)


def _steps(model, iterations):
    assert model.steps_per_iteration == 2 * len(model.conditions) * T
    return iterations * model.steps_per_iteration


def test_bad_settings_raise_clear_errors():
    with pytest.raises(ValueError, match="alpha_initial and alpha_final must be positive"):
        VariationalGPS("MlpPolicy", "Hopper-v5", alpha_final=0.0)
    with pytest.raises(ValueError, match="anneal_iterations"):
        VariationalGPS("MlpPolicy", "Hopper-v5", anneal_iterations=-1)
    with pytest.raises(TypeError, match="not a Gymnasium MuJoCo env"):
        VariationalGPS("MlpPolicy", "Pendulum-v1")
    with pytest.raises(ValueError, match="n_conditions"):
        VariationalGPS("MlpPolicy", "Hopper-v5", n_conditions=0)


def test_annealing_schedule_is_algorithm_2_line_5(demos):
    model = _model(demos, alpha_initial=2.0, alpha_final=0.05, anneal_iterations=40)
    K = 40
    for k in (0, 1, 7, 20, 39):
        expected = math.exp((K - k) / K * math.log(2.0) + k / K * math.log(0.05))
        assert model.alpha(k) == pytest.approx(expected, rel=1e-12)
    assert model.alpha(40) == model.alpha(41) == 0.05
    assert _model(demos, anneal_iterations=0).alpha(1) == 0.1


def _bound_covariance_terms(log_var, residuals, action_vars):
    """-L's sigma-dependent terms, mean over samples and steps (independent of the library's closed form)."""
    var = np.exp(log_var)
    return float(np.mean(np.sum(0.5 * (residuals**2 + action_vars) / var + 0.5 * np.log(var), axis=-1)))


def test_learned_policy_covariance_maximizes_the_bound(demos):
    model = _model(demos, learn_policy_covariance=True)
    model.learn(_steps(model, 1))
    residuals, action_vars = [], []
    for i, q in enumerate(model.controllers):
        obs, mu_q = model._policy_targets(i, model.training_states[i])
        n = model.training_states[i].shape[0]
        residuals.append((model.policy.mean_numpy(obs) - mu_q).reshape(n, T, -1))
        action_vars.append(np.broadcast_to(np.diagonal(q.cov[:T], axis1=1, axis2=2), residuals[-1].shape))
    r, v = np.concatenate(residuals), np.concatenate(action_vars)
    best = minimize(_bound_covariance_terms, np.zeros(r.shape[-1]), args=(r, v), method="BFGS", options={"gtol": 1e-12})
    np.testing.assert_allclose(model.policy.action_std() ** 2, np.exp(best.x), rtol=1e-5)


def test_fixed_policy_action_std_is_a_fraction_of_half_the_control_range(demos):
    with pytest.raises(ValueError, match="policy_action_std"):
        _model(demos, policy_action_std=0.0)
    model = _model(demos, policy_action_std=0.05)
    model.learn(_steps(model, 2))
    lo, hi = model.dynamics.control_bounds
    np.testing.assert_allclose(model.policy.action_std(), 0.05 * 0.5 * (hi - lo), rtol=1e-12)
    default = _model(demos)
    default.learn(_steps(default, 1))
    assert not np.allclose(default.policy.action_std(), model.policy.action_std())


class _Snapshot(BaseCallback):
    """Copies of the policy parameters and std and of the controllers' nominal controls and covariances after
    every iteration."""

    def __init__(self) -> None:
        super().__init__()
        self.at: dict[int, tuple[np.ndarray, np.ndarray, list[np.ndarray], list[np.ndarray]]] = {}

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        m = self.model
        self.at[m.iteration] = (
            m.policy.get_numpy().copy(),
            m.policy.action_std().copy(),
            [q.U_ref.copy() for q in m.controllers],
            [q.cov.copy() for q in m.controllers],
        )


@pytest.fixture(scope="module")
def four_iterations(demos, tmp_path_factory):
    """One logged, uninterrupted 4-iteration run (seed 3) and its per-iteration snapshots, shared by the
    learning test and the resume test (which compares a resumed run with this one after 3 iterations)."""
    log_dir = tmp_path_factory.mktemp("vgps_log")
    model = _model(demos)
    model.set_logger(configure(str(log_dir), ["csv"]))
    snap = _Snapshot()
    model.learn(_steps(model, 4), callback=snap)
    return model, snap, log_dir


def test_learning_logs_keeps_the_covariance_and_pulls_the_policy_onto_q(four_iterations):
    model, snap, tmp_path = four_iterations
    std = snap.at[1][1]  # after the first iteration
    assert model.iteration == 4 and model.num_timesteps == _steps(model, 4)
    # Fixed covariance, as the thesis: set once by the initial fit.
    np.testing.assert_array_equal(model.policy.action_std(), std)
    rows = list(csv.DictReader(open(next(tmp_path.rglob("progress.csv")))))
    for key in (
        "gps/alpha",
        "gps/kl_mean",
        "gps/policy_residual_rms",
        "gps/policy_cost",
        "gps/trajectory_cost",
        "time/fd_s",
        "time/sim_steps",
    ):
        assert any(r.get(key) for r in rows), key
    alphas = [float(r["gps/alpha"]) for r in rows if r.get("gps/alpha")]
    assert alphas == pytest.approx([model.alpha(k) for k in (1, 2, 3, 4)])
    # KL(pi || q) is dominated by the few steps where q is nearly deterministic; the residual of the
    # policy mean against q's conditional means at the training states shows the EM pulling them together.
    res = [float(r["gps/policy_residual_rms"]) for r in rows if r.get("gps/policy_residual_rms")]
    assert res[-1] < 0.7 * res[0]
    for q in model.controllers:
        assert np.all(np.isfinite(q.K))
        # q's action covariance is Q_uu^{-1} of the cost plus -log pi, whose Hessian alone is Sigma_pi^{-1}.
        assert np.all(np.linalg.eigvalsh(q.cov) > 0)


def test_same_seed_same_results_and_resume_continues_the_same_curve(demos, four_iterations, tmp_path):
    policy3, _, U_ref3, cov3 = four_iterations[1].at[3]  # the uninterrupted run after 3 iterations
    b = _model(demos)
    b.learn(_steps(b, 1))
    b.save(tmp_path / "part")
    c = VariationalGPS.load(tmp_path / "part", env=gym.make("Hopper-v5"))
    assert c.iteration == 1 and c.policy_covariance_fixed
    c.learn(_steps(c, 2), reset_num_timesteps=False)
    np.testing.assert_array_equal(c.policy.get_numpy(), policy3)
    for i in range(len(demos)):
        np.testing.assert_array_equal(c.controllers[i].U_ref, U_ref3[i])
        np.testing.assert_array_equal(c.controllers[i].cov, cov3[i])
