"""Judge trajectories by the env itself: replay actions through ``env.step`` and read its own verdicts, run
policy episodes, and read env-specific quantities for the logs (the forward velocity of a walker).

:func:`evaluate_from_state` re-checks a saved result: it resets the env, sets a recorded training start
(``qpos``, ``qvel``) and runs the deterministic policy from it, one episode per motor-noise seed (the reset
seed, which seeds the env's generator and so the thesis models' motor noise). :func:`rollout_in_env` is the
closed-loop stepping under it, shared with the benchmark's evaluation (:mod:`sb3_gps.bench.evaluation`).

The algorithms are generic over MuJoCo envs; what a state coordinate *means* (which one is the forward
position) is knowledge about the env and lives here.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import mujoco
import numpy as np

from sb3_gps.dynamics.base import Array

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm

    from sb3_gps.costs.base import Cost
    from sb3_gps.dynamics.mujoco import MujocoDynamics

NDArrayBool = np.ndarray[Any, np.dtype[np.bool_]]


@dataclass
class EnvReplay:
    """What the real env reports for a replayed action sequence.

    :param states: states ``[T + 1, nx]`` read back from the env's ``data``.
    :param rewards: stock rewards ``[T]``.
    :param healthy: the env's own ``is_healthy`` after each step ``[T]`` (without one: not
        terminating).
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


def _healthy(env: Any, terminated: bool) -> bool:
    """The env's ``is_healthy`` after a step; an env without one (the pendulums: their termination is their
    health check) is healthy while it does not terminate."""
    return bool(getattr(env, "is_healthy", not terminated))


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
        _, r, term, _, info = u.step(a)
        rewards.append(r)
        healthy.append(_healthy(u, term))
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

    Health is the env's own ``is_healthy`` (for envs without one, such as the pendulums, not terminating); the episode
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
                if healthy_steps is None and not _healthy(u, terminated):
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


ActionFunction = Callable[[int, Array, Array], Array]
"""``act(t, observation, state) -> action``: what :func:`rollout_in_env` asks for at step ``t`` (a policy uses
the observation, a time-varying linear-Gaussian controller the state ``[qpos, qvel, act]``)."""


@dataclass
class EnvRollout:
    """One closed-loop rollout in the real env (:func:`rollout_in_env`), every step recorded.

    :param states: states ``[n + 1, nx]`` (``[qpos, qvel, act]``) read back from the env's ``data``.
    :param actions: the commanded actions ``[n, nu]``, clipped to the action space (the env's motor noise is
        added after them, inside ``env.step``).
    :param rewards: stock rewards ``[n]``.
    :param healthy: the env's own ``is_healthy`` after each step ``[n]`` (without one: not
        terminating).
    :param terminated: the env's termination flag of each step ``[n]``.
    :param x_velocity: the env's reported forward velocity per step ``[n]`` (NaN where it reports none).
    :param torques: commanded torques ``[n, nu]``: the actions times the actuators' gear (``actuator_gear[:, 0]``).
    """

    states: Array
    actions: Array
    rewards: Array
    healthy: NDArrayBool
    terminated: NDArrayBool
    x_velocity: Array
    torques: Array

    @property
    def steps_healthy(self) -> int:
        """Steps before the first unhealthy one (all of them if none was)."""
        bad = np.flatnonzero(~self.healthy)
        return int(bad[0]) if bad.size else int(self.healthy.size)

    @property
    def length(self) -> int:
        """Steps of the gym episode: up to and including the first terminating step, else all of them."""
        ended = np.flatnonzero(self.terminated)
        return int(ended[0]) + 1 if ended.size else int(self.terminated.size)


def rollout_in_env(
    env: gym.Env[Any, Any],
    act: ActionFunction,
    seed: int,
    horizon: int,
    max_steps: int | None = None,
    start_state: Array | None = None,
) -> EnvRollout:
    """Reset ``env`` with ``seed``, optionally set ``start_state``, and step its unwrapped env with ``act``.

    The unwrapped env is stepped, so a time limit does not apply and the physics goes on after a termination:
    the first ``horizon`` steps are always simulated (GPS judges whole trajectories); after them the rollout
    continues up to ``max_steps`` steps until the env first terminates (the stock gym episode).

    :param env: a made MuJoCo env (wrappers allowed).
    :param act: ``act(t, observation, state) -> action``; the action is clipped to the action space.
    :param seed: the reset seed; it also seeds the env's generator, so it is the thesis models' motor-noise seed.
    :param horizon: steps always simulated (at least 1).
    :param max_steps: the longest rollout (default ``horizon``).
    :param start_state: ``[qpos, qvel]`` (or ``[qpos, qvel, act]``) to start from instead of the reset's state,
        set after the reset (the env's generator stays seeded by ``seed``), or ``None``.
    :return: the rollout.
    :raises ValueError: for ``horizon < 1``, ``max_steps < horizon`` or a start state of the wrong length.
    """
    max_steps = horizon if max_steps is None else int(max_steps)
    if horizon < 1 or max_steps < horizon:
        raise ValueError(f"need 1 <= horizon <= max_steps, got horizon={horizon}, max_steps={max_steps}")
    u: Any = env.unwrapped
    nq, nv, na = int(u.model.nq), int(u.model.nv), int(u.model.na)
    if start_state is not None and np.shape(start_state) not in ((nq + nv,), (nq + nv + na,)):
        raise ValueError(
            f"start_state must be [qpos, qvel] of length nq + nv = {nq + nv} for this env, got {np.shape(start_state)}"
        )
    obs, _ = env.reset(seed=seed)
    if start_state is not None:
        u.set_state(start_state[:nq], start_state[nq : nq + nv])
        if na and np.shape(start_state)[0] == nq + nv + na:
            u.data.act[:] = start_state[nq + nv :]
        obs = u._get_obs()
    low, high = env.action_space.low, env.action_space.high  # type: ignore[attr-defined]
    gear = np.asarray(u.model.actuator_gear[:, 0], dtype=np.float64)
    d = u.data
    states = [np.concatenate([d.qpos, d.qvel, d.act]).astype(np.float64)]
    actions, rewards, healthy, terminated, velocity = [], [], [], [], []
    ended = False
    for t in range(max_steps):
        a = np.clip(np.asarray(act(t, obs, states[-1]), dtype=np.float64).reshape(low.shape), low, high)
        obs, r, term, _, info = u.step(a)
        actions.append(a)
        rewards.append(float(r))
        healthy.append(_healthy(u, term))
        terminated.append(bool(term))
        velocity.append(float(info.get("x_velocity", np.nan)))
        states.append(np.concatenate([d.qpos, d.qvel, d.act]).astype(np.float64))
        ended = ended or bool(term)
        if ended and t >= horizon - 1:
            break
    A = np.array(actions)
    return EnvRollout(
        states=np.array(states),
        actions=A,
        rewards=np.array(rewards),
        healthy=np.array(healthy, dtype=bool),
        terminated=np.array(terminated, dtype=bool),
        x_velocity=np.array(velocity),
        torques=A * gear,
    )


@dataclass(frozen=True)
class StartStateEpisode:
    """One deterministic episode of a policy from a recorded start (:func:`evaluate_from_state`).

    :param noise_seed: the reset seed, i.e. the seed of the env's generator and so of its motor noise.
    :param horizon: the steps simulated (termination ignored).
    :param healthy_steps: steps before the env's own health check first failed (``horizon`` if it never did).
    :param cost: the total cost of the ``horizon`` steps (running costs and the final state's cost) under the
        given cost, infinite where it is not finite, or ``None`` without a cost.
    :param total_reward: the stock return of the gym episode: rewards up to and including the first
        terminating step (all ``horizon`` steps if the env never terminated).
    :param mean_velocity: the mean forward velocity the env reports over the same steps.
    :param mean_abs_torque: the mean ``|torque|`` over the ``horizon`` steps and the actuators (commanded
        torques, :attr:`EnvRollout.torques`).
    :param length: the gym episode's steps (those of ``total_reward``).
    :param rollout: every step of the episode.
    """

    noise_seed: int
    horizon: int
    healthy_steps: int
    cost: float | None
    total_reward: float
    mean_velocity: float
    mean_abs_torque: float
    length: int
    rollout: EnvRollout = field(repr=False, compare=False)

    @property
    def all_healthy(self) -> bool:
        """Whether the health check passed at every one of the ``horizon`` steps."""
        return self.healthy_steps >= self.horizon


def summarize_rollout(rollout: EnvRollout, seed: int, horizon: int, cost: Cost | None = None) -> StartStateEpisode:
    """The per-episode quantities of :class:`StartStateEpisode` from a rollout's first ``horizon`` steps.

    :param rollout: the rollout (at least ``horizon`` steps).
    :param seed: its reset seed.
    :param horizon: the steps judged for health, cost and torque.
    :param cost: the cost to total, or ``None``.
    :return: the episode.
    """
    n = rollout.length
    total_reward = 0.0
    for r in rollout.rewards[:n]:  # in order, as an episode accumulates it (np.sum's pairwise sum differs)
        total_reward += float(r)
    c: float | None = None
    if cost is not None:
        with np.errstate(all="ignore"):
            total = float(np.sum(cost.value(rollout.states[: horizon + 1], rollout.actions[:horizon])))
        c = total if np.isfinite(total) else float("inf")
    return StartStateEpisode(
        noise_seed=int(seed),
        horizon=int(horizon),
        healthy_steps=min(rollout.steps_healthy, int(horizon)),
        cost=c,
        total_reward=total_reward,
        mean_velocity=float(np.mean(rollout.x_velocity[:n])),
        mean_abs_torque=float(np.mean(np.abs(rollout.torques[:horizon]))),
        length=n,
        rollout=rollout,
    )


def _as_predictor(
    policy: BaseAlgorithm | Callable[[Array], Array] | str | os.PathLike[str],
    model_class: type[BaseAlgorithm] | None,
) -> Callable[[Array], Array]:
    """``predict(obs) -> action`` of a model, a saved model (loaded with ``model_class``) or a callable."""
    from stable_baselines3.common.base_class import BaseAlgorithm

    if isinstance(policy, str | os.PathLike):
        if model_class is None:
            raise ValueError(f"a saved model ({os.fspath(policy)!r}) needs model_class, the class that saved it")
        policy = model_class.load(os.fspath(policy), device="cpu")
    if isinstance(policy, BaseAlgorithm):
        predict: Callable[[Array], Array] = deterministic_predictor(policy)
        return predict
    if not callable(policy):
        raise TypeError(f"policy must be a model, a saved model's path or predict(obs) -> action, got {policy!r}")
    return policy


def evaluate_from_state(
    policy: BaseAlgorithm | Callable[[Array], Array] | str | os.PathLike[str],
    env_id: str,
    qpos: Sequence[float] | Array,
    qvel: Sequence[float] | Array,
    noise_seeds: Sequence[int],
    horizon: int = 500,
    cost: Cost | None = None,
    model_class: type[BaseAlgorithm] | None = None,
    max_steps: int | None = None,
) -> list[StartStateEpisode]:
    """Run a deterministic policy from a recorded start, one episode per motor-noise seed.

    For each seed: a fresh reset of ``env_id`` with that seed, the state set to ``(qpos, qvel)``, then
    ``horizon`` steps of the policy's mean action (termination ignored; see :func:`rollout_in_env`). On the
    thesis models (:mod:`sb3_gps.envs.thesis_models`) the episodes differ only by the motor noise. A
    benchmark run records its training start in ``result.json`` (``training_start.qpos``/``qvel``) and
    evaluates it with this function, so the same seeds give the same numbers
    (:func:`sb3_gps.bench.evaluation.evaluate_training_start`).

    :param policy: an SB3 or GPS model (``VecNormalize`` statistics applied, :func:`deterministic_predictor`),
        the path of a saved model (then ``model_class`` loads it), or ``predict(obs) -> action``.
    :param env_id: a registered MuJoCo env id.
    :param qpos: the start's positions ``[nq]``.
    :param qvel: the start's velocities ``[nv]``.
    :param noise_seeds: one reset seed per episode.
    :param horizon: steps per episode (the thesis' T = 500).
    :param cost: the cost to total over the ``horizon`` steps (e.g.
        :meth:`LocomotionCost.for_env(env_id) <sb3_gps.costs.locomotion.LocomotionCost.for_env>`), or ``None``.
    :param model_class: the class that saved ``policy`` when it is a path (e.g. :class:`sb3_gps.ISGPS`).
    :param max_steps: continue after ``horizon`` up to this many steps until the env terminates (the stock
        return's episode; default ``horizon``).
    :return: one episode per seed, in the seeds' order.
    :raises ValueError: for ``qpos``/``qvel`` of the wrong length or non-finite, no seeds, ``horizon < 1``, or a
        path without ``model_class``.
    """
    q = np.asarray(qpos, dtype=np.float64)
    v = np.asarray(qvel, dtype=np.float64)
    if len(noise_seeds) == 0:
        raise ValueError("noise_seeds is empty: give one seed per episode")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    env = gym.make(env_id)
    try:
        model = env.unwrapped.model  # type: ignore[attr-defined]
        if q.shape != (model.nq,):
            raise ValueError(f"qpos must have length nq = {model.nq} for {env_id}, got shape {q.shape}")
        if v.shape != (model.nv,):
            raise ValueError(f"qvel must have length nv = {model.nv} for {env_id}, got shape {v.shape}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
            raise ValueError("qpos and qvel must be finite")
        predict = _as_predictor(policy, model_class)
        start = np.concatenate([q, v])

        def act(t: int, obs: Array, x: Array) -> Array:
            return predict(obs)

        return [
            summarize_rollout(rollout_in_env(env, act, int(s), horizon, max_steps, start), int(s), horizon, cost)
            for s in noise_seeds
        ]
    finally:
        env.close()
