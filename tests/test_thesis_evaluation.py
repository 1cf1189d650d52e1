"""Re-checkable thesis results (issue 35, points 3, 6 and 8): evaluating a policy from a recorded training start
(``sb3_gps.evaluation.evaluate_from_state``), the guiding distribution's samples and the initial example in the
env, and a tiny thesis-suite run whose ``result.json`` and ``model.zip`` reproduce its own evaluation."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import sb3_gps  # noqa: F401  (registers the thesis models)
from sb3_gps import ISGPS
from sb3_gps.bench.cli import main
from sb3_gps.bench.config import Budget, EvalSettings
from sb3_gps.bench.evaluation import (
    InitialExample,
    StartSamples,
    evaluate_start_episodes,
    evaluate_training_start,
    sample_guiding_distribution,
    training_start_state,
)
from sb3_gps.bench.registry import SUITES, register_suite
from sb3_gps.bench.runner import EPISODE_FILE, MODEL_FILE, load_run_model, plan_runs
from sb3_gps.costs.locomotion import LocomotionCost
from sb3_gps.evaluation import evaluate_from_state, rollout_in_env
from sb3_gps.trajopt.controller import LinearGaussianController

HOPPER = "sb3_gps/ThesisHopper-v0"


def _linear_policy(nu: int, nobs: int, scale: float = 0.2):
    W = scale * np.random.default_rng(0).standard_normal((nu, nobs))
    return lambda obs: np.tanh(W @ obs)


def _hopper_start() -> tuple[np.ndarray, np.ndarray]:
    env = gym.make(HOPPER)
    env.reset(seed=7)
    d = env.unwrapped.data
    qpos, qvel = d.qpos.copy(), d.qvel.copy()
    env.close()
    return qpos, qvel


def test_evaluate_from_state_is_the_env_stepped_by_hand():
    """Each episode: reset with the noise seed, set the recorded state, step the policy; healthy steps are the
    env's own check, the return stops at termination, the cost covers all T steps, torque = gear * action."""
    qpos, qvel = _hopper_start()
    predict = _linear_policy(3, 11)
    cost = LocomotionCost.for_env(HOPPER)
    T = 60
    (ep,) = evaluate_from_state(predict, HOPPER, qpos, qvel, [11], horizon=T, cost=cost)

    env = gym.make(HOPPER)
    env.reset(seed=11)
    u = env.unwrapped
    u.set_state(qpos, qvel)
    obs = u._get_obs()
    X, U, healthy, rewards, terminated = [np.concatenate([u.data.qpos, u.data.qvel])], [], [], [], []
    for _ in range(T):
        a = np.clip(predict(obs), -1.0, 1.0)
        obs, r, term, _, _ = u.step(a)
        U.append(a)
        X.append(np.concatenate([u.data.qpos, u.data.qvel]))
        healthy.append(u.is_healthy)
        rewards.append(r)
        terminated.append(term)
    gear = u.model.actuator_gear[:, 0]
    env.close()
    first_bad = healthy.index(False) if False in healthy else T
    length = terminated.index(True) + 1 if True in terminated else T
    assert ep.healthy_steps == first_bad and ep.all_healthy == (first_bad == T)
    assert ep.length == length
    assert ep.total_reward == pytest.approx(sum(rewards[:length]), rel=1e-12)
    assert ep.cost == pytest.approx(float(np.sum(cost.value(np.array(X), np.array(U)))), rel=1e-12)
    assert ep.mean_abs_torque == pytest.approx(float(np.mean(np.abs(np.array(U) * gear))), rel=1e-12)
    # Another noise seed: the same start, other motor noise.
    (other,) = evaluate_from_state(predict, HOPPER, qpos, qvel, [12], horizon=T, cost=cost)
    assert other.cost != ep.cost
    np.testing.assert_array_equal(other.rollout.states[0], ep.rollout.states[0])


def test_evaluate_from_state_names_bad_input():
    qpos, qvel = _hopper_start()
    predict = _linear_policy(3, 11)
    with pytest.raises(ValueError, match=r"qpos must have length nq = 6 for sb3_gps/ThesisHopper-v0"):
        evaluate_from_state(predict, HOPPER, qpos[:-1], qvel, [0])
    with pytest.raises(ValueError, match=r"qvel must have length nv = 6"):
        evaluate_from_state(predict, HOPPER, qpos, np.zeros(7), [0])
    with pytest.raises(ValueError, match="finite"):
        evaluate_from_state(predict, HOPPER, np.full(6, np.nan), qvel, [0])
    with pytest.raises(ValueError, match="noise_seeds is empty"):
        evaluate_from_state(predict, HOPPER, qpos, qvel, [])
    with pytest.raises(ValueError, match="needs model_class"):
        evaluate_from_state("model.zip", HOPPER, qpos, qvel, [0])
    with pytest.raises(TypeError, match="policy must be"):
        evaluate_from_state(3, HOPPER, qpos, qvel, [0])  # type: ignore[arg-type]
    env = gym.make(HOPPER)
    with pytest.raises(ValueError, match="start_state must be"):
        rollout_in_env(env, lambda t, o, x: np.zeros(3), 0, 5, start_state=np.zeros(5))
    with pytest.raises(ValueError, match="horizon <= max_steps"):
        rollout_in_env(env, lambda t, o, x: np.zeros(3), 0, 5, max_steps=4)
    env.close()


def test_rollout_runs_the_horizon_then_stops_at_the_first_termination():
    """Zero torques: the hopper falls within a few dozen steps; the physics goes on to the horizon, and past it
    only until the env has terminated."""
    env = gym.make(HOPPER)
    zero = lambda t, o, x: np.zeros(3)  # noqa: E731
    long = rollout_in_env(env, zero, 0, horizon=200, max_steps=400)
    assert long.actions.shape == (200, 3) and long.states.shape == (201, 12)
    assert long.length < 200 and long.steps_healthy < long.length
    short = rollout_in_env(env, zero, 0, horizon=5, max_steps=400)
    assert short.actions.shape[0] == short.length == long.length  # ran on to the termination, then stopped
    env.close()


def test_training_start_defaults_to_the_reset_state_and_accepts_a_recorded_one():
    settings = EvalSettings(seeds=(1000,), max_steps=30, cost_horizon=30, training_start_samples=2)
    predict = _linear_policy(3, 11)
    start = training_start_state(HOPPER, settings)
    default = evaluate_training_start(predict, HOPPER, settings)
    assert evaluate_training_start(predict, HOPPER, settings, start).to_dict() == default.to_dict()
    qpos, qvel = _hopper_start()
    other = evaluate_training_start(predict, HOPPER, settings, np.concatenate([qpos, qvel]))
    assert other.cost != default.cost
    episodes = evaluate_start_episodes(predict, HOPPER, settings, start)
    samples = StartSamples.of(episodes)
    assert samples.seeds == (5000, 5001) and samples.costs == tuple(e.cost for e in default.episodes)
    assert len(samples.torque_mean) == 30 and samples.healthy_episodes == sum(h >= 30 for h in samples.healthy_steps)
    assert json.loads(json.dumps(samples.to_dict()))["cost_mean"] == pytest.approx(default.cost)


def test_guiding_samples_and_initial_example_in_the_env():
    """A constant-action distribution: its nominal's cost and torques; its samples differ by their noise, are
    seeded, and a zero-covariance distribution is its own deterministic controller under the motor noise."""
    T = 25
    env = gym.make(HOPPER)
    env.reset(seed=0)
    x0 = np.concatenate([env.unwrapped.data.qpos, env.unwrapped.data.qvel])
    gear = env.unwrapped.model.actuator_gear[:, 0]
    env.close()
    U = np.tile([0.1, -0.2, 0.3], (T, 1))
    X = np.tile(x0, (T + 1, 1))
    chol = np.tile(0.05 * np.eye(3), (T, 1, 1))
    q = LinearGaussianController(X, U, np.zeros((T, 3, 12)), chol=chol, control_bounds=(-np.ones(3), np.ones(3)))
    example = InitialExample.of(q, HOPPER)
    assert example.horizon == T and example.torque == pytest.approx(tuple(np.full(T, np.mean(np.abs(U[0] * gear)))))
    assert example.cost == pytest.approx(float(np.sum(LocomotionCost.for_env(HOPPER).value(X, U))))
    samples = sample_guiding_distribution(q, HOPPER, x0, [3, 4, 5])
    assert samples.seeds == (3, 4, 5) and len(set(samples.costs)) == 3 and samples.horizon == T
    assert sample_guiding_distribution(q, HOPPER, x0, [3, 4, 5]) == samples
    quiet = LinearGaussianController(X, U, np.zeros((T, 3, 12)))
    (det,) = sample_guiding_distribution(quiet, HOPPER, x0, [3]).costs
    cost = LocomotionCost.for_env(HOPPER)
    (ep,) = evaluate_from_state(lambda o: U[0], HOPPER, x0[:6], x0[6:], [3], horizon=T, cost=cost)
    assert det == ep.cost
    with pytest.raises(ValueError, match="seeds is empty"):
        sample_guiding_distribution(q, HOPPER, x0, [])


def _tiny_thesis_suite(name: str):
    fig = SUITES["fig5.4"]
    return register_suite(
        replace(
            fig,
            name=name,
            envs=("sb3_gps/ThesisSwimmer-v0",),
            algos=("isgps",),
            seeds=1,
            budget=Budget(wall_minutes=3.0, max_iterations=2),
            evaluation=replace(
                fig.evaluation,
                seeds=(1000, 1001),
                max_steps=20,
                cost_horizon=20,
                training_start_samples=3,
                periodic_episodes=0,
                keep_best_seeds=(2000,),
                keep_best_every_seconds=None,
            ),
            gps=replace(fig.gps, horizon=20, rollouts=2, n_samples=4, hidden=(8,), policy_fit_iterations=20),
        )
    )


@pytest.mark.slow
def test_a_saved_tiny_isgps_run_reevaluates_exactly_from_its_recorded_start(tmp_path: Path):
    """Point 8: result.json holds the training start (the condition ISGPS planned from) and model.zip the final
    policy; evaluate_from_state from them with the result's seeds gives the run's own numbers. Points 3, 6, 7: the
    thesis block holds the health count, the costs against the initial example and the guiding samples, the
    held-out falls and one point per iteration."""
    suite = _tiny_thesis_suite("test-thesis-reeval")
    assert main(["run", suite.name, "--out", str(tmp_path), "--no-progress"]) == 0
    (spec,) = plan_runs(suite, tmp_path)
    run_dir = spec.run_dir
    result = json.loads((run_dir / "result.json").read_text())
    assert (run_dir / MODEL_FILE).is_file() and result["model"] == {
        "file": MODEL_FILE,
        "class": "sb3_gps.algos.importance.ISGPS",
    }
    start = result["training_start"]
    assert result["conditions"] == [{"qpos": start["qpos"], "qvel": start["qvel"]}]
    model = load_run_model(run_dir)
    assert type(model) is ISGPS
    assert not model.initialized  # a thesis run's model.zip is the policy only (save(training_state=False))

    recorded = result["extra"]["training_start"]["episodes"]
    seeds = [e["seed"] for e in recorded]
    s = spec.evaluation
    again = evaluate_from_state(
        run_dir / MODEL_FILE,
        spec.env_id,
        start["qpos"],
        start["qvel"],
        seeds,
        horizon=s.cost_horizon,
        cost=LocomotionCost.for_env(spec.env_id),
        model_class=ISGPS,
        max_steps=s.max_steps,
    )
    assert [e.cost for e in again] == [e["cost"] for e in recorded]
    assert [e.total_reward for e in again] == [e["ret"] for e in recorded]
    assert [e.mean_velocity for e in again] == [e["velocity"] for e in recorded]
    assert [e.length for e in again] == [e["length"] for e in recorded]

    thesis = result["extra"]["thesis"]
    policy = thesis["policy"]
    assert policy["costs"] == [e["cost"] for e in recorded] and policy["seeds"] == seeds
    assert policy["healthy_episodes"] == 3  # the swimmer has no health check to fail
    assert policy["mean_abs_torque"] == pytest.approx(np.mean([e.mean_abs_torque for e in again]))
    assert len(policy["torque_mean"]) == len(policy["torque_std"]) == 20
    example, guiding = thesis["initial_example"], thesis["guiding_samples"]
    # ISGPS' guiding distribution stays as planned: its nominal is the initial example, costed alike.
    assert example["cost"] == pytest.approx(result["extra"]["guiding_cost"], rel=1e-9)
    assert len(example["torque"]) == 20 and guiding["seeds"] == list(range(5000, 5004))
    assert thesis["cost_ratio_initial_example"] == pytest.approx(policy["cost_mean"] / example["cost"])
    assert thesis["cost_ratio_guiding"] == pytest.approx(policy["cost_mean"] / guiding["cost_mean"])
    assert thesis["held_out"] == {"seeds": [1000, 1001], "episodes": 2, "falls": 0, "fall_rate": 0.0}
    curve = thesis["curve"]
    assert [p["iteration"] for p in curve] == list(range(result["iterations"] + 1))
    assert all(p["episodes"] == 3 and np.isfinite(p["cost_mean"]) for p in curve)
    if result["policy_kept"]["position"] == result["iterations"]:  # the kept policy is the last one
        assert curve[-1]["cost_mean"] == pytest.approx(policy["cost_mean"])
    with np.load(run_dir / EPISODE_FILE) as ep:
        assert ep["states"].shape == (21, 10) and int(ep["noise_seed"]) == seeds[0]
        np.testing.assert_array_equal(ep["states"], again[0].rollout.states)


def test_load_run_model_names_what_is_missing(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="has no result.json"):
        load_run_model(tmp_path)
    (tmp_path / "result.json").write_text(json.dumps({"version": 1}))
    with pytest.raises(ValueError, match="does not record the model's class"):
        load_run_model(tmp_path)
