"""Judge trajectories by the env itself: replay actions through ``env.step`` and read its own verdicts, run
policy episodes, and read env-specific quantities for the logs (the forward velocity of a walker).

The algorithms are generic over MuJoCo envs; what a state coordinate *means* (which one is the forward
position) is knowledge about the env and lives here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import mujoco
import numpy as np

from sb3_gps.dynamics.base import Array

if TYPE_CHECKING:
    from sb3_gps.dynamics.mujoco import MujocoDynamics

NDArrayBool = np.ndarray[Any, np.dtype[np.bool_]]


@dataclass
class EnvReplay:
    """What the real env reports for a replayed action sequence.

    :param states: states ``[T + 1, nx]`` read back from the env's ``data``.
    :param rewards: stock rewards ``[T]``.
    :param healthy: the env's own ``is_healthy`` after each step ``[T]`` (all True for envs without one).
    :param x_velocity: the env's reported forward velocity per step ``[T]``.
    """

    states: Array
    rewards: Array
    healthy: NDArrayBool
    x_velocity: Array

    @property
    def steps_healthy(self) -> int:
        """Steps before the first unhealthy one."""
        bad = np.flatnonzero(~self.healthy)
        return int(bad[0]) if bad.size else int(self.healthy.size)

    @property
    def all_healthy(self) -> bool:
        """Whether the env's health checks passed at every step."""
        return bool(self.healthy.all())

    @property
    def mean_velocity(self) -> float:
        """Mean forward velocity over the replay."""
        return float(np.mean(self.x_velocity))

    @property
    def total_reward(self) -> float:
        """Stock return of the replay (ignoring termination)."""
        return float(np.sum(self.rewards))


def forward_position_index(model: mujoco.MjModel) -> int | None:
    """Index into the state ``x = [qpos, qvel, act]`` of the root's forward (world ``x``) position, or ``None``.

    The Gymnasium locomotion envs give their root body a slide joint along ``x`` (Hopper, Walker2d,
    HalfCheetah, Swimmer) or a free joint (Ant, Humanoid) as the first joint; either way ``qpos`` holds the
    root's ``x`` position at that joint's address. Envs whose first joint is neither (e.g. Reacher's hinge)
    have no forward position.

    :param model: the env's MuJoCo model.
    :return: the index, or ``None``.
    """
    if model.njnt == 0 or model.body_parentid[model.jnt_bodyid[0]] != 0:
        return None
    kind = model.jnt_type[0]
    along_x = kind == mujoco.mjtJoint.mjJNT_SLIDE and np.array_equal(model.jnt_axis[0], [1.0, 0.0, 0.0])
    if kind == mujoco.mjtJoint.mjJNT_FREE or along_x:
        return int(model.jnt_qposadr[0])
    return None


def mean_forward_velocity(dynamics: MujocoDynamics, X: Array) -> float | None:
    """Mean forward velocity of trajectories: the root's forward displacement over the trajectory's time.

    :param dynamics: the dynamics the trajectories were simulated with (their env's model and step ``dt``).
    :param X: states ``[..., T + 1, nx]``.
    :return: ``mean((x_T - x_0) / (T dt))`` over the leading dims of the forward position ``x``
        (:func:`forward_position_index`), or ``None`` for an env without one.
    """
    index = forward_position_index(dynamics.model)
    if index is None:
        return None
    T = X.shape[-2] - 1
    return float(np.mean((X[..., -1, index] - X[..., 0, index]) / (T * dynamics.dt)))


def set_env_state(env: gym.Env[Any, Any], x: Array) -> None:
    """Put a MuJoCo env into state ``x = [qpos, qvel, act]`` with a fresh solver warmstart.

    :param env: a MuJoCo env (wrappers allowed).
    :param x: the state.
    """
    u: Any = env.unwrapped
    nq, nv = u.model.nq, u.model.nv
    u.data.qacc_warmstart[:] = 0.0
    u.set_state(x[:nq], x[nq : nq + nv])
    if u.model.na:
        u.data.act[:] = x[nq + nv :]


def replay_in_env(env: gym.Env[Any, Any], x0: Array, U: Array, seed: int | None = 0) -> EnvReplay:
    """Reset ``env``, set its state to ``x0`` and step it through ``U``, ignoring termination.

    :param env: a made MuJoCo env; its unwrapped env's ``step`` is called, so the time limit is ignored.
    :param x0: initial state ``[nx]``.
    :param U: actions ``[T, nu]``.
    :param seed: seed for the reset that precedes setting the state.
    """
    u: Any = env.unwrapped
    u.reset(seed=seed)
    set_env_state(env, x0)
    d = u.data
    states = [np.concatenate([d.qpos, d.qvel, d.act])]
    rewards, healthy, vel = [], [], []
    for a in U:
        _, r, _, _, info = u.step(a)
        rewards.append(r)
        healthy.append(bool(getattr(u, "is_healthy", True)))
        vel.append(float(info.get("x_velocity", np.nan)))
        states.append(np.concatenate([d.qpos, d.qvel, d.act]))
    return EnvReplay(np.array(states), np.array(rewards), np.array(healthy, dtype=bool), np.array(vel))


@dataclass
class PolicyEpisode:
    """One deterministic episode of a policy in the real env.

    :param seed: the reset seed.
    :param healthy_steps: steps before the env's own health check first failed (or the episode ended).
    :param mean_velocity: mean reported forward velocity over the first ``horizon`` steps.
    :param total_reward: the stock return of the whole episode (termination respected).
    :param length: the episode's length.
    """

    seed: int
    healthy_steps: int
    mean_velocity: float
    total_reward: float
    length: int


def deterministic_predictor(model: Any) -> Any:
    """The deterministic policy of an SB3 or GPS model as ``predict(obs) -> action`` on raw env observations.

    A model trained in a ``VecNormalize`` sees its observations normalized with the running statistics,
    read at every call (so an evaluation during training uses the current ones); without that an SB3 model
    trained under ``normalize: true`` would be judged on inputs it never saw.

    :param model: an SB3 ``BaseAlgorithm`` (GPS classes included).
    :return: the predictor.
    """
    from stable_baselines3.common.vec_env import VecNormalize

    venv = model.get_env()
    norm = venv if isinstance(venv, VecNormalize) else None

    def predict(obs: Array) -> Array:
        o = norm.normalize_obs(obs) if norm is not None else obs
        action, _ = model.predict(o, deterministic=True)
        return np.asarray(action)

    return predict


def evaluate_policy_episodes(
    predict: Any, env_id: str, seeds: list[int], horizon: int = 500, max_steps: int = 1000
) -> list[PolicyEpisode]:
    """Run ``predict(obs) -> action`` deterministically from each reset seed in a fresh ``env_id`` env.

    Health is the env's own ``is_healthy`` (all steps count as healthy for envs without one); the episode
    ends on the env's termination or after ``max_steps`` steps (gymnasium's stock limit is 1000).

    :param predict: maps an observation to an action (e.g. ``lambda o: model.predict(o, deterministic=True)[0]``).
    :param env_id: a registered MuJoCo env id.
    :param seeds: reset seeds (use ones not used in training).
    :param horizon: steps over which health and velocity are judged (the training horizon).
    :param max_steps: episode length limit for the return.
    :return: one record per seed.
    """
    env = gym.make(env_id, max_episode_steps=max_steps)
    out = []
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            u: Any = env.unwrapped
            healthy_steps, vel, total, n = None, [], 0.0, 0
            for t in range(max_steps):
                obs, r, terminated, truncated, info = env.step(predict(obs))
                total += float(r)
                n += 1
                if t < horizon:
                    vel.append(float(info.get("x_velocity", np.nan)))
                if healthy_steps is None and not bool(getattr(u, "is_healthy", True)):
                    healthy_steps = t
                if terminated or truncated:
                    break
            out.append(
                PolicyEpisode(
                    seed=int(seed),
                    healthy_steps=int(n if healthy_steps is None else healthy_steps),
                    mean_velocity=float(np.mean(vel)) if vel else float("nan"),
                    total_reward=total,
                    length=n,
                )
            )
    finally:
        env.close()
    return out
