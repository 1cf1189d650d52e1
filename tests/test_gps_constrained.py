"""ConstrainedGPS as an SB3 algorithm: inputs, determinism, save/load/resume, callbacks and logging.

The runs here are short (horizon 30, demonstrations instead of MPC) so that they test the plumbing; the
learning behaviour on full 500-step tasks is shown by ``benchmarks/train_gps.py`` (numbers in the notes).
"""

from __future__ import annotations

import csv

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor

from sb3_gps.algos import ConstrainedGPS

T = 30  # GPS_TEST_HORIZON of conftest.py, which builds the demos


def _model(demos, **kw):
    kw.setdefault("seed", 3)
    return ConstrainedGPS("MlpPolicy", "Hopper-v5", horizon=T, demonstrations=demos, n_training_states=2, **kw)


def _steps(model, iterations):
    # One policy rollout and one guiding rollout per condition and iteration.
    assert model.steps_per_iteration == 2 * len(model.conditions) * T
    return iterations * model.steps_per_iteration


def test_bad_inputs_raise_clear_errors(demos):
    with pytest.raises(TypeError, match="Box action space"):
        ConstrainedGPS("MlpPolicy", "CartPole-v1")
    with pytest.raises(TypeError, match="not a Gymnasium MuJoCo env"):
        ConstrainedGPS("MlpPolicy", "Pendulum-v1")
    with pytest.raises(ValueError, match="n_conditions"):
        ConstrainedGPS("MlpPolicy", "Hopper-v5", n_conditions=0)
    X, U = demos[0]
    with pytest.raises(ValueError, match="demonstration 0 must be"):
        ConstrainedGPS("MlpPolicy", "Hopper-v5", horizon=T, demonstrations=[(X[:-2], U)])
    with pytest.raises(ValueError, match="non-finite"):
        ConstrainedGPS("MlpPolicy", "Hopper-v5", horizon=T, demonstrations=[(X * np.nan, U)])
    with pytest.raises(ValueError, match="conditions must have shape"):
        ConstrainedGPS("MlpPolicy", "Hopper-v5", conditions=np.zeros((2, 3)))


class _Snapshot(BaseCallback):
    """Copies of the policy parameters, the controllers' nominal controls and the duals after every iteration."""

    def __init__(self) -> None:
        super().__init__()
        self.at: dict[int, tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]] = {}

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        m = self.model
        self.at[m.iteration] = (
            m.policy.get_numpy().copy(),
            [q.U_ref.copy() for q in m.controllers],
            [np.array(d, copy=True) for d in m.duals],
        )


@pytest.fixture(scope="module")
def four_iterations(demos, tmp_path_factory):
    """One logged 4-iteration run (seed 3) and its per-iteration snapshots, shared by the learning test and the
    resume test: the resumed and the second same-seed runs are compared against this uninterrupted one."""
    log_dir = tmp_path_factory.mktemp("cgps_log")
    model = _model(demos)
    model.set_logger(configure(str(log_dir), ["csv", "tensorboard"]))
    snap = _Snapshot()
    model.learn(_steps(model, 4), tb_log_name="cgps", callback=snap)
    return model, snap, log_dir


def test_learning_counts_steps_logs_and_improves_the_policy(four_iterations):
    model, _, tmp_path = four_iterations
    assert model.iteration == 4
    assert model.num_timesteps == _steps(model, 4)
    # FD perturbations and line searches are simulated too, and counted separately.
    assert model.dynamics.simulated_steps > 10 * model.num_timesteps
    rows = list(csv.DictReader(open(next(tmp_path.rglob("progress.csv")))))
    keys = set(rows[-1])
    for key in (
        "gps/policy_cost",
        "gps/sample_cost",
        "gps/trajectory_cost",
        "gps/kl_mean",
        "gps/lambda_mean",
        "gps/lambda_max",
        "gps/temperature",
        "time/fd_s",
        "time/trajopt_s",
        "time/policy_fit_s",
        "time/sim_steps",
    ):
        assert key in keys or key in set(rows[0]), key
    assert list(tmp_path.rglob("events.out.tfevents.*"))
    kl = [float(r["gps/kl_mean"]) for r in rows if r.get("gps/kl_mean")]
    lam = [float(r["gps/lambda_mean"]) for r in rows if r.get("gps/lambda_mean")]
    # Dual ascent on a non-negative KL: the duals only grow; the policy is pulled onto the distributions.
    assert all(b >= a for a, b in zip(lam, lam[1:], strict=False))
    assert kl[-1] < kl[0]
    traj = [float(r["gps/trajectory_cost"]) for r in rows if r.get("gps/trajectory_cost")]
    pol = [float(r["gps/policy_cost"]) for r in rows if r.get("gps/policy_cost")]
    assert abs(pol[-1] - traj[-1]) < abs(pol[0] - traj[0]) + 0.05 * abs(traj[-1])
    for q in model.controllers:
        assert np.all(np.linalg.eigvalsh(q.cov) > 0)
        assert np.all(np.isfinite(q.K))


def test_same_seed_same_results_and_resume_continues_the_same_curve(demos, four_iterations, tmp_path):
    a, snap, _ = four_iterations  # uninterrupted 4-iteration run, seed 3 (logging must not change it)
    b = _model(demos)
    b.learn(_steps(b, 2))
    # A second run with the same seed is identical (here: to the first one after 2 iterations).
    policy2, U_ref2, duals2 = snap.at[2]
    np.testing.assert_array_equal(b.policy.get_numpy(), policy2)
    for i in range(len(demos)):
        np.testing.assert_array_equal(b.controllers[i].U_ref, U_ref2[i])
        np.testing.assert_array_equal(b.duals[i], duals2[i])
    b.save(tmp_path / "half")
    c = ConstrainedGPS.load(tmp_path / "half", env=gym.make("Hopper-v5"))
    assert c.iteration == 2 and c.num_timesteps == b.num_timesteps
    np.testing.assert_array_equal(c.policy.get_numpy(), b.policy.get_numpy())
    for i in range(len(demos)):
        np.testing.assert_array_equal(c.controllers[i].K, b.controllers[i].K)
        np.testing.assert_array_equal(c.duals[i], b.duals[i])
        np.testing.assert_array_equal(c.training_states[i][0], b.training_states[i][0])
    c.learn(_steps(c, 2), reset_num_timesteps=False)
    assert c.iteration == 4
    # The resumed run is the uninterrupted one, bit for bit.
    np.testing.assert_array_equal(c.policy.get_numpy(), a.policy.get_numpy())
    for i in range(len(demos)):
        np.testing.assert_array_equal(c.controllers[i].U_ref, a.controllers[i].U_ref)
        np.testing.assert_array_equal(c.duals[i], a.duals[i])


def test_load_for_prediction_and_sb3_callbacks(demos, tmp_path):
    model = _model(demos)
    eval_env = Monitor(gym.make("Hopper-v5", max_episode_steps=T))
    evaluator = EvalCallback(eval_env, n_eval_episodes=2, eval_freq=_steps(model, 1), log_path=str(tmp_path / "eval"))
    ckpt = CheckpointCallback(save_freq=_steps(model, 1), save_path=str(tmp_path / "ckpt"), name_prefix="cgps")
    model.learn(_steps(model, 2), callback=[evaluator, ckpt])
    assert np.load(tmp_path / "eval" / "evaluations.npz")["results"].shape == (2, 2)
    saved = sorted((tmp_path / "ckpt").glob("cgps_*_steps.zip"))
    assert len(saved) == 2
    # Loading without an env gives a model that predicts (the policy and its input normalization).
    loaded = ConstrainedGPS.load(saved[-1])
    obs, _ = eval_env.reset(seed=5)
    a1, _ = loaded.predict(obs, deterministic=True)
    a2, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(a1, a2, rtol=0, atol=1e-12)
    with pytest.raises(RuntimeError, match="prediction only"):
        loaded.learn(10)


def test_policy_kwargs_keep_float64_unless_told(demos):
    model = _model(demos, policy_kwargs={"net_arch": [7]})
    assert model.policy.dtype == th.float64
    assert model.policy.mean_net[0].out_features == 7
    assert _model(demos, policy_kwargs={"dtype": th.float32}).policy.dtype == th.float32
