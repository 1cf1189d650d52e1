"""One evaluation for every method, and the three budget counters.

Every algorithm of the benchmark is judged by :func:`evaluate_predictor`: deterministic episodes of the
policy from the same held-out reset seeds in a fresh stock env, reporting

* ``return``: the stock gym return over at most ``max_steps`` (1000) steps, termination respected. The
  unwrapped env is stepped, so gymnasium's time limit does not apply: ``max_steps`` is the stock episode
  only where it is the env's own limit (Reacher's is 50 steps, Pusher's 100; see ``vs-ppo-model``);
* ``cost``: the GPS cost (:func:`benchmark_cost`: the GPS classes' default cost, ``LocomotionCost.for_env``
  on the locomotion envs, minus the stock reward on Reacher, Pusher and the pendulums) of the first
  ``cost_horizon`` (500) steps: running costs of steps ``0 .. H-1`` and the final cost of state ``H``. The
  physics is stepped on after a termination (the unwrapped env's ``step``), as GPS judges whole trajectories;
* ``fall_rate``: the fraction of episodes in which the env's own health check failed (``is_healthy``, which
  is what terminates Hopper and Walker2d) within ``max_steps`` steps; 0 for envs without one (Swimmer, and
  the pendulums, whose health check is inline in their ``step``: their falls show as a short ``length``);
* ``velocity``: the mean forward velocity the env reports (``info["x_velocity"]``) over the episode's
  steps before termination.

Beside the held-out seeds, :func:`evaluate_training_start` reports the thesis' own measure (§5.5.1: "the
average cost of 10 samples", the policy's noise removed) when ``EvalSettings.training_start_samples`` is set:
episodes from the training start (the state of reset seed ``training_start_seed``, the GPS classes' first
condition) that differ only by the env's noise, a thesis model's motor noise. For the thesis' figures and bars
(:mod:`sb3_gps.bench.report`), :func:`evaluate_start_episodes` keeps those episodes' health, costs and torques
(:class:`StartSamples`), :func:`sample_guiding_distribution` runs a guiding distribution's samples in the env
from the same start, and :class:`InitialExample` is the cost and torques of its nominal trajectory. All are
stepped by :func:`sb3_gps.evaluation.rollout_in_env`.

The policy is any ``predict(obs) -> action`` callable: :func:`model_predictor` builds it for an SB3 model
(observation normalization of a ``VecNormalize`` applied) or a GPS model.

Budgets are counted by :func:`env_steps` (sample rollout steps, SB3's ``num_timesteps``) and
:func:`sim_steps` (every simulated transition: GPS' ``dynamics.simulated_steps``; equal to the env steps for
model-free baselines, which simulate nothing else).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_gps.bench.config import EvalSettings
from sb3_gps.costs.base import BaseCost
from sb3_gps.costs.stock import default_cost
from sb3_gps.dynamics.base import Array
from sb3_gps.evaluation import (
    StartStateEpisode,
    deterministic_predictor,
    evaluate_from_state,
    rollout_in_env,
    summarize_rollout,
)
from sb3_gps.trajopt.controller import LinearGaussianController

logger = logging.getLogger(__name__)

Predictor = Callable[[Array], Array]
"""Maps one observation to one action."""


def benchmark_cost(env_id: str) -> BaseCost:
    """The GPS cost the benchmark reports for ``env_id``: the cost a GPS class optimizes there by default
    (:func:`sb3_gps.costs.stock.default_cost`), single-threaded.

    That is ``LocomotionCost.for_env(env_id)`` on Swimmer, Hopper, Walker2d, HalfCheetah, Humanoid and the
    thesis models, and minus the stock reward (:class:`~sb3_gps.costs.stock.StockRewardCost`) on Ant,
    HumanoidStandup, InvertedPendulum, InvertedDoublePendulum, Pusher and Reacher, which have no locomotion cost.

    :param env_id: the env id.
    :return: the cost.
    :raises ValueError: for an env that has no default cost.
    """
    return default_cost(env_id, n_threads=1)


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


def evaluate_episode(
    predict: Predictor,
    env: gym.Env[Any, Any],
    cost: BaseCost,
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
    return episode_result(_policy_episode(predict, env, cost, seed, settings, start_state))


def _policy_episode(
    predict: Predictor,
    env: gym.Env[Any, Any],
    cost: BaseCost,
    seed: int,
    settings: EvalSettings,
    start_state: Array | None = None,
) -> StartStateEpisode:
    """The episode of :func:`evaluate_episode` with every step kept."""

    def act(t: int, obs: Array, x: Array) -> Array:
        return predict(obs)

    H = settings.cost_horizon
    rollout = rollout_in_env(env, act, seed, H, settings.max_steps, start_state)
    return summarize_rollout(rollout, seed, H, cost)


def episode_result(episode: StartStateEpisode) -> EpisodeResult:
    """The benchmark's record of an episode of :func:`sb3_gps.evaluation.rollout_in_env`.

    :param episode: the episode (its ``cost`` computed).
    :return: its result; ``fell`` is whether the health check failed within the gym episode's steps.
    """
    r = episode.rollout
    return EpisodeResult(
        seed=episode.noise_seed,
        ret=episode.total_reward,
        cost=float("inf") if episode.cost is None else episode.cost,
        fell=r.steps_healthy < episode.length,
        velocity=episode.mean_velocity,
        length=episode.length,
    )


def evaluate_predictor(
    predict: Predictor, env_id: str, settings: EvalSettings, n_episodes: int | None = None
) -> EvalSummary:
    """Evaluate a policy on the first ``n_episodes`` of ``settings.seeds`` (all of them by default).

    :param predict: the policy (deterministic).
    :param env_id: a MuJoCo env id with a :func:`benchmark_cost`.
    :param settings: seeds, episode length, cost horizon.
    :param n_episodes: how many seeds to use, or ``None`` for all.
    :return: the means and the episodes.
    """
    seeds = settings.seeds if n_episodes is None else settings.seeds[:n_episodes]
    env = gym.make(env_id)
    try:
        cost = benchmark_cost(env_id)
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


def training_start_state(env_id: str, settings: EvalSettings) -> Array:
    """``[qpos, qvel]`` of the env's reset with seed ``settings.training_start_seed`` (the GPS classes' first
    condition, :attr:`~sb3_gps.algos.base.GuidedPolicySearch.conditions`, with their default seeds).

    :param env_id: the env id.
    :param settings: ``training_start_seed``.
    :return: the state ``[nq + nv]``.
    """
    env = gym.make(env_id)
    try:
        env.reset(seed=settings.training_start_seed)
        d: Any = env.unwrapped.data  # type: ignore[attr-defined]
        return np.concatenate([d.qpos, d.qvel]).astype(np.float64)
    finally:
        env.close()


@dataclass(frozen=True)
class StartSamples:
    """Samples from the training start under the env's motor noise: a policy's deterministic episodes or a
    guiding distribution's samples, each judged over ``horizon`` steps (termination ignored).

    :param horizon: steps per sample.
    :param seeds: each sample's reset seed (its motor noise).
    :param costs: each sample's total GPS cost.
    :param healthy_steps: each sample's steps before the env's health check first failed (``horizon`` if never).
    :param torque_mean: per step, the mean over the samples of the mean ``|torque|`` over the actuators
        (commanded torques, :attr:`sb3_gps.evaluation.EnvRollout.torques`) ``[horizon]``.
    :param torque_std: per step, the standard deviation over the samples of the same ``[horizon]``.
    """

    horizon: int
    seeds: tuple[int, ...]
    costs: tuple[float, ...]
    healthy_steps: tuple[int, ...]
    torque_mean: tuple[float, ...]
    torque_std: tuple[float, ...]

    @classmethod
    def of(cls, episodes: Sequence[StartStateEpisode]) -> StartSamples:
        """The samples of episodes of :func:`sb3_gps.evaluation.summarize_rollout` (their costs computed).

        :param episodes: at least one episode, all of the same horizon.
        :raises ValueError: for no episodes, mixed horizons or an episode without a cost.
        """
        if not episodes:
            raise ValueError("no episodes")
        horizon = episodes[0].horizon
        if any(e.horizon != horizon for e in episodes) or any(e.cost is None for e in episodes):
            raise ValueError("the episodes need one horizon and a cost each")
        per_step = np.stack([np.mean(np.abs(e.rollout.torques[:horizon]), axis=-1) for e in episodes])
        return cls(
            horizon=int(horizon),
            seeds=tuple(int(e.noise_seed) for e in episodes),
            costs=tuple(float(e.cost) for e in episodes),  # type: ignore[arg-type]
            healthy_steps=tuple(int(e.healthy_steps) for e in episodes),
            torque_mean=tuple(float(v) for v in per_step.mean(axis=0)),
            torque_std=tuple(float(v) for v in per_step.std(axis=0)),
        )

    @property
    def healthy_episodes(self) -> int:
        """Samples that passed the health check at all ``horizon`` steps."""
        return int(sum(h >= self.horizon for h in self.healthy_steps))

    @property
    def cost_mean(self) -> float:
        """Mean cost."""
        return float(np.mean(self.costs))

    @property
    def cost_std(self) -> float:
        """Standard deviation of the cost over the samples (0 for one sample)."""
        return float(np.std(self.costs))

    @property
    def mean_abs_torque(self) -> float:
        """Mean ``|torque|`` over the samples, steps and actuators."""
        return float(np.mean(self.torque_mean))

    def summary(self) -> dict[str, Any]:
        """The scalars (no per-step arrays): ``episodes``, ``healthy_episodes``, ``cost_mean``, ``cost_std``,
        ``mean_abs_torque``."""
        return {
            "episodes": len(self.costs),
            "healthy_episodes": self.healthy_episodes,
            "cost_mean": self.cost_mean,
            "cost_std": self.cost_std,
            "mean_abs_torque": self.mean_abs_torque,
        }

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the fields and :meth:`summary`."""
        return {**asdict(self), **self.summary()}


def evaluate_start_episodes(
    predict: Predictor, env_id: str, settings: EvalSettings, start_state: Array | None = None
) -> list[StartStateEpisode]:
    """The thesis' measure: ``settings.training_start_samples`` deterministic episodes from the training start.

    The episodes are :func:`sb3_gps.evaluation.evaluate_from_state`'s (one per noise seed
    ``training_start_noise_seed, training_start_noise_seed + 1, ...``, ``cost_horizon`` steps, the stock return
    over at most ``max_steps``), so a saved model re-evaluated from a result's recorded start with the same
    seeds gives the same numbers. :func:`episode_result` and :func:`summarize` make the benchmark's summary of
    them, :meth:`StartSamples.of` the thesis' figures' record.

    :param predict: the policy (deterministic).
    :param env_id: the env id.
    :param settings: ``training_start_samples``, ``training_start_seed``, ``training_start_noise_seed``,
        episode length and cost horizon.
    :param start_state: ``[qpos, qvel]`` of the training start, or ``None`` for the state of reset seed
        ``training_start_seed`` (:func:`training_start_state`).
    :return: the episodes, in the noise seeds' order.
    :raises ValueError: if ``training_start_samples`` is 0.
    """
    n = settings.training_start_samples
    if n < 1:
        raise ValueError("training_start_samples is 0: no training-start evaluation was asked for")
    start = training_start_state(env_id, settings) if start_state is None else np.asarray(start_state)
    env = gym.make(env_id)
    nq = int(env.unwrapped.model.nq)  # type: ignore[attr-defined]
    env.close()
    return evaluate_from_state(
        predict,
        env_id,
        start[:nq],
        start[nq:],
        list(range(settings.training_start_noise_seed, settings.training_start_noise_seed + n)),
        horizon=settings.cost_horizon,
        cost=benchmark_cost(env_id),
        max_steps=settings.max_steps,
    )


def evaluate_training_start(
    predict: Predictor, env_id: str, settings: EvalSettings, start_state: Array | None = None
) -> EvalSummary:
    """The benchmark's summary of :func:`evaluate_start_episodes` (the thesis' measure).

    :param predict: the policy (deterministic).
    :param env_id: the env id.
    :param settings: as :func:`evaluate_start_episodes`.
    :param start_state: as :func:`evaluate_start_episodes`.
    :return: the means and the episodes (their ``seed`` is the noise seed).
    :raises ValueError: if ``training_start_samples`` is 0.
    """
    episodes = evaluate_start_episodes(predict, env_id, settings, start_state)
    return summarize(tuple(episode_result(e) for e in episodes))


GUIDING_NOISE_STREAM = 1
"""Second entropy word of a guiding sample's action-noise generator, ``default_rng((seed, 1))``: the env seeds its
own generator (the motor noise) with the bare ``seed``, which would otherwise draw the very same numbers."""


def sample_guiding_distribution(
    controller: LinearGaussianController, env_id: str, start_state: Array, seeds: Sequence[int]
) -> StartSamples:
    """Samples of a trajectory distribution (a GPS class' guiding distribution) run in the real env from the
    training start, with its own action noise and the env's motor noise, over the distribution's horizon.

    Sample ``k`` resets the env with ``seeds[k]`` (its motor noise) and draws the distribution's standard-normal
    action noise from ``default_rng((seeds[k], GUIDING_NOISE_STREAM))``.

    :param controller: the distribution (its states in the env's ``[qpos, qvel, act]`` convention).
    :param env_id: the env id.
    :param start_state: ``[qpos, qvel]`` of the training start.
    :param seeds: one reset seed per sample.
    :return: the samples, costed with :func:`benchmark_cost`.
    :raises ValueError: for no seeds.
    """
    if len(seeds) == 0:
        raise ValueError("seeds is empty: give one seed per guiding sample")
    T = controller.horizon
    cost = benchmark_cost(env_id)
    env = gym.make(env_id)
    episodes = []
    try:
        for seed in seeds:
            noise = controller.sample_noise(np.random.default_rng((int(seed), GUIDING_NOISE_STREAM)))

            def act(t: int, obs: Array, x: Array, noise: Array = noise) -> Array:
                return controller.act(t, x, noise[t])

            rollout = rollout_in_env(env, act, int(seed), T, start_state=np.asarray(start_state))
            episodes.append(summarize_rollout(rollout, int(seed), T, cost))
    finally:
        env.close()
    return StartSamples.of(episodes)


@dataclass(frozen=True)
class InitialExample:
    """The initial example: a trajectory distribution's nominal trajectory ``(X_ref, U_ref)`` (after the GPS
    classes' recentring, the DDP controller's noise-free mean trajectory).

    :param horizon: its steps.
    :param cost: its total GPS cost (:func:`benchmark_cost`), as the policy's samples are costed.
    :param torque: per step, the mean ``|torque|`` over the actuators (``U_ref`` clipped to the action space
        times the actuators' gear) ``[horizon]``.
    """

    horizon: int
    cost: float
    torque: tuple[float, ...]

    @classmethod
    def of(cls, controller: LinearGaussianController, env_id: str) -> InitialExample:
        """The example of ``controller`` on ``env_id``.

        :param controller: the distribution.
        :param env_id: the env id (its cost, action space and actuator gear).
        """
        env = gym.make(env_id)
        try:
            u: Any = env.unwrapped
            low, high = env.action_space.low, env.action_space.high  # type: ignore[attr-defined]
            gear = np.asarray(u.model.actuator_gear[:, 0], dtype=np.float64)
        finally:
            env.close()
        T = controller.horizon
        X, U = controller.X_ref[: T + 1], controller.U_ref
        with np.errstate(all="ignore"):
            c = float(np.sum(benchmark_cost(env_id).value(X, U)))
        torque = np.mean(np.abs(np.clip(U, low, high) * gear), axis=-1)
        return cls(horizon=int(T), cost=c if np.isfinite(c) else float("inf"), torque=tuple(float(v) for v in torque))

    @property
    def mean_abs_torque(self) -> float:
        """Mean ``|torque|`` over the steps and actuators."""
        return float(np.mean(self.torque))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the fields and ``mean_abs_torque``."""
        return {**asdict(self), "mean_abs_torque": self.mean_abs_torque}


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
