"""Tests for sb3_gps/Driving-v0: registration, the env checker, scenarios, dynamics Jacobians, rendering."""

from __future__ import annotations

import importlib
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sb3_gps  # noqa: F401  (registration happens here, nothing else is needed)
from sb3_gps.dynamics.base import Dynamics
from sb3_gps.envs.driving import CarSpec, DrivingDynamics, DrivingEnv, LaneChange, Scenario

EPS = 1e-6


def _fd_jacobians(dyn: DrivingDynamics, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    A = np.zeros((U.shape[0], 6, 6))
    B = np.zeros((U.shape[0], 6, 2))
    for i in range(6):
        e = np.zeros(6)
        e[i] = EPS
        A[:, :, i] = (dyn.step(X[:-1] + e, U) - dyn.step(X[:-1] - e, U)) / (2 * EPS)
    for i in range(2):
        e = np.zeros(2)
        e[i] = EPS
        B[:, :, i] = (dyn.step(X[:-1], U + e) - dyn.step(X[:-1], U - e)) / (2 * EPS)
    return A, B


@pytest.mark.parametrize("env_id", ["sb3_gps/Driving-v0", "sb3_gps/PlanarNavigation-v0", "sb3_gps/RobotArm-v0"])
def test_import_sb3_gps_registers_envs(env_id: str) -> None:
    assert env_id in gym.registry
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    env.close()


def test_registration_is_idempotent() -> None:
    reg = importlib.import_module("sb3_gps._registration")
    reg.register_envs()
    reg.register_envs()
    assert gym.spec("sb3_gps/Driving-v0").entry_point == "sb3_gps.envs.driving.env:DrivingEnv"
    assert "sb3_gps" in sys.modules


def test_check_env_passes() -> None:
    env = DrivingEnv(render_mode="rgb_array")
    with pytest.warns(UserWarning):  # only the unbounded-Box warnings (px is unbounded by design)
        check_env(env)
    env.close()


def test_env_step_matches_dynamics_and_reward_is_minus_cost() -> None:
    env = DrivingEnv()
    obs, _ = env.reset(seed=3)
    dyn = env.dynamics()
    assert isinstance(dyn, Dynamics)
    total = 0.0
    X, U = [obs], []
    for t in range(env.horizon):
        u = np.array([0.2 * np.sin(t / 7.0), 0.3 * np.cos(t / 5.0)])
        obs, reward, terminated, truncated, info = env.step(u)
        X.append(obs)
        U.append(u)
        total += reward
        assert not terminated
        assert truncated == (t == env.horizon - 1)
    Xa, Ua = np.stack(X), np.stack(U)
    np.testing.assert_allclose(Xa, dyn.rollout(Xa[0], Ua), atol=1e-9)
    np.testing.assert_allclose(-total, env.default_cost().value(Xa, Ua).sum(), rtol=1e-10)
    np.testing.assert_allclose(Xa[-1, 5], env.horizon * env.dt)


def test_reset_from_state_and_bad_inputs() -> None:
    env = DrivingEnv()
    x0 = np.array([1.0, 4.0, 0.0, 30.0, 0.0, 0.0])
    obs, _ = env.reset(options={"state": x0})
    np.testing.assert_array_equal(obs, x0)
    with pytest.raises(ValueError, match="finite"):
        env.reset(options={"state": [np.nan] * 6})
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="render_mode"):
        DrivingEnv(render_mode="human")


def test_dynamics_jacobians_match_finite_differences() -> None:
    dyn = DrivingDynamics()
    rng = np.random.default_rng(0)
    U = np.clip(0.5 * rng.standard_normal((30, 2)), -0.95, 0.95)
    X = dyn.rollout(np.array([0.0, 4.0, 0.05, 30.0, 0.1, 0.0]), U)
    A, B = dyn.linearize(X, U)
    A_fd, B_fd = _fd_jacobians(dyn, X, U)
    np.testing.assert_allclose(A, A_fd, atol=1e-6)
    np.testing.assert_allclose(B, B_fd, atol=1e-6)
    # Saturated controls (strictly outside the limits) have no effect.
    U_sat = U.copy()
    U_sat[:, 0] = 1.5
    _, B_sat = dyn.linearize(dyn.rollout(X[0], U_sat), U_sat)
    assert np.all(B_sat[:, :, 0] == 0.0)
    assert np.any(B_sat[:, :, 1] != 0.0)


def test_dynamics_semantics() -> None:
    dyn = DrivingDynamics(dt=0.1)
    x = np.array([0.0, 0.0, 0.0, 20.0, 0.0, 2.0])
    x1 = dyn.step(x, np.array([1.0, 0.0]))
    np.testing.assert_allclose(x1, [0.1 * 20.5, 0.0, 0.0, 20.5, 0.0, 2.1])
    with pytest.raises(ValueError):
        DrivingDynamics(dt=0.5, yaw_damping=4.0)


def test_scenario_positions_and_lane_changes() -> None:
    sc = Scenario(3, 4.0, (CarSpec(0, 10.0, 20.0, (LaneChange(1.0, 2, 2.0),)), CarSpec(1, 50.0, 25.0)))
    pos, vel, acc = sc.car_states(np.array([0.0, 2.0, 5.0]))
    np.testing.assert_allclose(pos[:, 0, 0], [10.0, 50.0, 110.0])
    np.testing.assert_allclose(pos[:, 0, 1], [0.0, 4.0, 8.0])  # halfway through the move at t = 2
    np.testing.assert_allclose(pos[:, 1], [[50.0, 4.0], [100.0, 4.0], [175.0, 4.0]])
    # Time derivatives against finite differences.
    t = np.linspace(0.3, 3.7, 9)
    p_plus, v_plus, _ = sc.car_states(t + EPS)
    p_minus, v_minus, _ = sc.car_states(t - EPS)
    _, v, a = sc.car_states(t)
    np.testing.assert_allclose(v, (p_plus - p_minus) / (2 * EPS), atol=1e-6)
    np.testing.assert_allclose(a, (v_plus - v_minus) / (2 * EPS), atol=1e-5)


def test_scenario_from_seed_and_spec_round_trip() -> None:
    sc = Scenario.from_seed(5, lane_change_prob=0.5)
    assert sc.num_cars == 14
    assert sc.overlapping_pairs(0.0) == []
    again = Scenario.from_spec(sc.to_json())
    assert again == sc
    assert Scenario.from_seed(5, lane_change_prob=0.5) == sc


def test_scenario_bad_input() -> None:
    with pytest.raises(ValueError, match="overlap at t = 0"):
        Scenario(3, 4.0, (CarSpec(1, 10.0, 25.0), CarSpec(1, 12.0, 30.0)))
    with pytest.raises(ValueError, match="lane"):
        Scenario(2, 4.0, (CarSpec(2, 10.0, 25.0),))
    with pytest.raises(ValueError, match="malformed"):
        Scenario.from_spec({"cars": [{"lane": 0}]})
    with pytest.raises(ValueError, match="time order"):
        Scenario(3, 4.0, (CarSpec(0, 0.0, 20.0, (LaneChange(2.0, 1), LaneChange(3.0, 2))),))


def test_render_rgb_array() -> None:
    env = DrivingEnv(render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img is not None and img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
    assert img.std() > 0  # not a blank frame
    env.close()
    assert DrivingEnv().render() is None


@pytest.mark.slow
def test_import_sb3_gps_alone_registers_in_a_fresh_interpreter() -> None:
    import subprocess

    code = (
        "import sys, gymnasium as gym, sb3_gps\n"
        "assert 'sb3_gps.envs' not in sys.modules\n"
        "for name in ('sb3_gps/Driving-v0', 'sb3_gps/PlanarNavigation-v0', 'sb3_gps/RobotArm-v0'):\n"
        "    gym.make(name).reset(seed=0)\n"
        "print('ok')\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok"


def test_ppo_trains_on_the_reward() -> None:
    from stable_baselines3 import PPO

    env = gym.make("sb3_gps/Driving-v0", horizon=32)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=128)
    action, _ = model.predict(env.reset(seed=1)[0], deterministic=True)
    assert env.action_space.shape == np.shape(action)
