"""One evaluation for every method, and the three budget counters.

Every algorithm of the benchmark is judged by :func:`evaluate_predictor`: deterministic episodes of the
policy from the same held-out reset seeds in a fresh stock env, reporting

* ``return``: the stock gym return over at most ``max_steps`` (1000) steps, termination respected;
* ``cost``: the GPS cost (``LocomotionCost.for_env``) of the first ``cost_horizon`` (500) steps: running
  costs of steps ``0 .. H-1`` and the final cost of state ``H``. The physics is stepped on after a
  termination (the unwrapped env's ``step``), as GPS judges whole trajectories;
* ``fall_rate``: the fraction of episodes in which the env's own health check failed (``is_healthy``, which
  is what terminates Hopper and Walker2d) within ``max_steps`` steps; 0 for envs without one (Swimmer);
* ``velocity``: the mean forward velocity the env reports (``info["x_velocity"]``) over the episode's
  steps before termination.

Beside the held-out seeds, :func:`evaluate_training_start` reports the thesis' own measure (§5.5.1: "the
average cost of 10 samples", the policy's noise removed) when ``EvalSettings.training_start_samples`` is set:
episodes from the training start (the state of reset seed ``training_start_seed``, the GPS classes' first
condition) that differ only by the env's noise, a thesis model's motor noise.

The policy is any ``predict(obs) -> action`` callable: :func:`model_predictor` builds it for an SB3 model
(observation normalization of a ``VecNormalize`` applied) or a GPS model.

Budgets are counted by :func:`env_steps` (sample rollout steps, SB3's ``num_timesteps``) and
:func:`sim_steps` (every simulated transition: GPS' ``dynamics.simulated_steps``; equal to the env steps for
model-free baselines, which simulate nothing else).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_gps.bench.config import EvalSettings
from sb3_gps.costs.locomotion import LocomotionCost
from sb3_gps.dynamics.base import Array
from sb3_gps.evaluation import deterministic_predictor

logger = logging.getLogger(__name__)

Predictor = Callable[[Array], Array]
"""Maps one observation to one action."""


@dataclass(frozen=True)
class EpisodeResult:
    """One deterministic evaluation episode.

    :param seed: the reset seed.
    :param ret: stock return (termination respected, at most ``max_steps`` steps).
    :param cost: GPS cost of the first ``cost_horizon`` steps.
    :param fell: whether the env's health check failed within ``max_steps`` steps.
    :param velocity: mean reported forward velocity before termination.
    :param length: steps before termination (at most ``max_steps``).
    """

    seed: int
    ret: float
    cost: float
    fell: bool
    velocity: float
    length: int


@dataclass(frozen=True)
class EvalSummary:
    """Means over the episodes of one evaluation.

    :param ret: mean stock return.
    :param cost: mean GPS cost.
    :param fall_rate: fraction of episodes that fell.
    :param velocity: mean forward velocity.
    :param length: mean episode length.
    :param episodes: the episodes.
    """

    ret: float
    cost: float
    fall_rate: float
    velocity: float
    length: float
    episodes: tuple[EpisodeResult, ...]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (episodes as dicts)."""
        d = asdict(self)
        d["episodes"] = [asdict(e) for e in self.episodes]
        return d


def _state(u: Any) -> Array:
    d = u.data
    return np.concatenate([d.qpos, d.qvel, d.act]).astype(np.float64)


def evaluate_episode(
    predict: Predictor,
    env: gym.Env[Any, Any],
    cost: LocomotionCost,
    seed: int,
    settings: EvalSettings,
    start_state: Array | None = None,
) -> EpisodeResult:
    """One deterministic episode from reset seed ``seed`` (see the module docstring for the quantities).

    :param predict: the policy.
    :param env: a made stock MuJoCo env (its unwrapped env is stepped).
    :param cost: the GPS cost of the env.
    :param seed: reset seed (of the start state and of the env's generator).
    :param settings: ``max_steps`` and ``cost_horizon``.
    :param start_state: ``concatenate(qpos, qvel)`` to start from instead of the reset's state (the env's
        generator is still seeded with ``seed``), or ``None``.
    :return: the episode's result.
    """
    obs, _ = env.reset(seed=seed)
    u: Any = env.unwrapped
    if start_state is not None:
        nq = u.model.nq
        u.set_state(start_state[:nq], start_state[nq : nq + u.model.nv])
        obs = u._get_obs()
    low, high = env.action_space.low, env.action_space.high  # type: ignore[attr-defined]
    H = settings.cost_horizon
    states, actions = [_state(u)], []
    ret, length, done, fell, vel = 0.0, 0, False, False, []
    for t in range(max(settings.max_steps, H)):
        a = np.clip(np.asarray(predict(obs), dtype=np.float64).reshape(low.shape), low, high)
        obs, r, terminated, _, info = u.step(a)
        if t < H:
            actions.append(a)
            states.append(_state(u))
        if not done and t < settings.max_steps:
            ret += float(r)
            length += 1
            vel.append(float(info.get("x_velocity", np.nan)))
            fell = fell or not bool(getattr(u, "is_healthy", True))
            done = bool(terminated)
        if done and t >= H - 1:
            break
    with np.errstate(all="ignore"):
        c = float(np.sum(cost.value(np.array(states), np.array(actions))))
    return EpisodeResult(
        seed=int(seed),
        ret=ret,
        cost=c if np.isfinite(c) else float("inf"),
        fell=fell,
        velocity=float(np.mean(vel)) if vel else float("nan"),
        length=length,
    )


def evaluate_predictor(
    predict: Predictor, env_id: str, settings: EvalSettings, n_episodes: int | None = None
) -> EvalSummary:
    """Evaluate a policy on the first ``n_episodes`` of ``settings.seeds`` (all of them by default).

    :param predict: the policy (deterministic).
    :param env_id: a stock MuJoCo env id with a :meth:`LocomotionCost.for_env` default.
    :param settings: seeds, episode length, cost horizon.
    :param n_episodes: how many seeds to use, or ``None`` for all.
    :return: the means and the episodes.
    """
    seeds = settings.seeds if n_episodes is None else settings.seeds[:n_episodes]
    env = gym.make(env_id)
    try:
        cost = LocomotionCost.for_env(env_id)
        episodes = tuple(evaluate_episode(predict, env, cost, s, settings) for s in seeds)
    finally:
        env.close()
    return summarize(episodes)


def summarize(episodes: tuple[EpisodeResult, ...]) -> EvalSummary:
    """The means over episodes.

    :param episodes: the episodes (at least one).
    :return: their summary.
    """
    return EvalSummary(
        ret=float(np.mean([e.ret for e in episodes])),
        cost=float(np.mean([e.cost for e in episodes])),
        fall_rate=float(np.mean([e.fell for e in episodes])),
        velocity=float(np.mean([e.velocity for e in episodes])),
        length=float(np.mean([e.length for e in episodes])),
        episodes=episodes,
    )


def evaluate_training_start(predict: Predictor, env_id: str, settings: EvalSettings) -> EvalSummary:
    """The thesis' measure: ``settings.training_start_samples`` deterministic episodes from the training start.

    :param predict: the policy (deterministic).
    :param env_id: the env id.
    :param settings: ``training_start_samples``, ``training_start_seed``, ``training_start_noise_seed``,
        episode length and cost horizon.
    :return: the means and the episodes (their ``seed`` is the noise seed).
    :raises ValueError: if ``training_start_samples`` is 0.
    """
    n = settings.training_start_samples
    if n < 1:
        raise ValueError("training_start_samples is 0: no training-start evaluation was asked for")
    env = gym.make(env_id)
    try:
        env.reset(seed=settings.training_start_seed)
        d: Any = env.unwrapped.data  # type: ignore[attr-defined]
        start = np.concatenate([d.qpos, d.qvel]).astype(np.float64)
        cost = LocomotionCost.for_env(env_id)
        seeds = range(settings.training_start_noise_seed, settings.training_start_noise_seed + n)
        episodes = tuple(evaluate_episode(predict, env, cost, s, settings, start_state=start) for s in seeds)
    finally:
        env.close()
    return summarize(episodes)


def model_predictor(model: BaseAlgorithm) -> Predictor:
    """The deterministic policy of an SB3 or GPS model as a :data:`Predictor`
    (:func:`sb3_gps.evaluation.deterministic_predictor`: ``VecNormalize`` statistics applied).

    :param model: the model.
    """
    predict: Predictor = deterministic_predictor(model)
    return predict


def env_steps(model: BaseAlgorithm) -> int:
    """Env steps of sample rollouts: SB3's ``num_timesteps``, for every algorithm.

    :param model: the model.
    """
    return int(model.num_timesteps)


def sim_steps(model: BaseAlgorithm) -> int:
    """All simulated env transitions: GPS' ``dynamics.simulated_steps``, else :func:`env_steps`.

    :param model: the model.
    """
    dyn = getattr(model, "dynamics", None)
    if dyn is not None and hasattr(dyn, "simulated_steps"):
        return int(dyn.simulated_steps)
    return env_steps(model)


def iterations(model: BaseAlgorithm, rollouts: int) -> int:
    """The run's iteration count: GPS' ``iteration``, else the rollout/update phases counted by a callback.

    :param model: the model.
    :param rollouts: ``on_rollout_end`` calls so far (used for non-GPS models).
    """
    it = getattr(model, "iteration", None)
    return int(it) if it is not None else int(rollouts)
