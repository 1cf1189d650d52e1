"""Callbacks for the GPS algorithms, in Stable-Baselines3's callback protocol."""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_gps.evaluation import PolicyEpisode, deterministic_predictor, evaluate_policy_episodes

logger = logging.getLogger(__name__)


class StopTrainingOnIterations(BaseCallback):
    """Stop ``learn`` once the model has run ``max_iterations`` GPS iterations in total.

    ``total_timesteps`` is a budget of sample env steps, and a GPS iteration does not always draw the same
    number: ISGPS draws extra policy samples when it resamples ``pi_theta*`` after failed iterations. A
    benchmark that compares algorithms at equal iteration counts passes this callback and a generous
    ``total_timesteps``. GPS calls ``on_step`` after each iteration, so training stops after the iteration
    that reaches the count.

    :param max_iterations: the model's ``iteration`` at which to stop (counts iterations of earlier
        ``learn`` calls too).
    :param verbose: SB3's verbosity.
    :raises ValueError: if ``max_iterations < 0``.
    """

    def __init__(self, max_iterations: int, verbose: int = 0) -> None:
        super().__init__(verbose=verbose)
        if max_iterations < 0:
            raise ValueError(f"max_iterations must be >= 0, got {max_iterations}")
        self.max_iterations = int(max_iterations)

    def _on_step(self) -> bool:
        iteration = int(getattr(self.model, "iteration", 0))
        return iteration < self.max_iterations


@dataclass(frozen=True)
class HeldOutEvaluation:
    """One evaluation of :class:`KeepBestPolicy`: its episodes and their means.

    :param position: where training was (GPS iteration, or SB3 ``num_timesteps``).
    :param episodes: one episode per held-out seed.
    """

    position: int
    episodes: tuple[PolicyEpisode, ...]

    @property
    def ret(self) -> float:
        """The mean stock return (the score that selects the best policy)."""
        return float(np.mean([e.total_reward for e in self.episodes]))

    @property
    def fall_rate(self) -> float:
        """The fraction of episodes in which the env's health check failed before the episode ended (as
        :func:`sb3_gps.bench.evaluation.episode_result` counts a fall; 0 for envs without a health check)."""
        return float(np.mean([e.healthy_steps < e.length for e in self.episodes]))

    @property
    def velocity(self) -> float:
        """The mean over episodes of the mean reported forward velocity before termination."""
        return float(np.mean([e.mean_velocity for e in self.episodes]))


class KeepBestPolicy(BaseCallback):
    """Keep the policy that scored best on held-out reset seeds during training, as ``EvalCallback`` keeps its
    best model, and put it back into the model when training ends.

    A GPS iteration can make the policy worse (ConstrainedGPS' Swimmer-v5 cost jumps between 270 and
    310-420 from one iteration to the next), so the last iteration's policy is a lottery ticket. After every
    collection phase (the initialization and each iteration: GPS calls ``on_rollout_end`` there) the
    deterministic policy runs one episode from each of ``seeds`` in a fresh ``env_id`` env
    (:func:`~sb3_gps.evaluation.evaluate_policy_episodes`), and the parameters with the best mean stock return
    are kept. Choose ``seeds`` apart from both the training conditions and the seeds of the final evaluation,
    or the selection leaks into the reported number.

    :param env_id: the registered env to evaluate on.
    :param seeds: held-out reset seeds (default 2000-2004).
    :param max_steps: episode length (default 1000, gymnasium's stock limit).
    :param restore_at_end: load the best parameters into the model when training ends (default ``True``).
    :param best_model_save_path: also ``model.save`` here each time the best improves, or ``None``.
    :param min_interval_s: evaluate at most once per this many seconds of wall-clock (the first and the
        last collection phases are always evaluated), or ``None`` for every phase. An SB3 algorithm ends a
        rollout every few thousand steps, which is too often for 1000-step evaluations.
    :param verbose: SB3's verbosity.
    :raises ValueError: for no seeds, ``max_steps < 1`` or a negative ``min_interval_s``.
    """

    def __init__(
        self,
        env_id: str,
        seeds: Sequence[int] = tuple(range(2000, 2005)),
        max_steps: int = 1000,
        restore_at_end: bool = True,
        best_model_save_path: str | Path | None = None,
        min_interval_s: float | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose=verbose)
        if len(seeds) == 0 or max_steps < 1:
            raise ValueError(f"need at least one seed and max_steps >= 1, got {list(seeds)}, {max_steps}")
        if min_interval_s is not None and not min_interval_s >= 0.0:
            raise ValueError(f"min_interval_s must be >= 0, got {min_interval_s}")
        self.min_interval_s = min_interval_s
        self._last_eval: float | None = None
        self.env_id = env_id
        self.seeds = [int(s) for s in seeds]
        self.max_steps = int(max_steps)
        self.restore_at_end = bool(restore_at_end)
        self.best_model_save_path = None if best_model_save_path is None else Path(best_model_save_path)
        self.best_return = -np.inf
        #: The :meth:`_position` (GPS iteration, or SB3 ``num_timesteps``) of the best policy.
        self.best_iteration = -1
        #: ``(position, mean held-out return)`` of every evaluation.
        self.evaluations: list[tuple[int, float]] = []
        #: The latest evaluation's episodes (their fall rate and velocity too), or ``None`` before the first.
        self.last_evaluation: HeldOutEvaluation | None = None
        self._best_state: dict[str, th.Tensor] | None = None
        self._best_obs_rms: object | None = None

    def _on_step(self) -> bool:
        return True

    def _position(self) -> int:
        """Where training is: a GPS model's ``iteration``, an SB3 model's ``num_timesteps``."""
        return int(getattr(self.model, "iteration", self.model.num_timesteps))

    def _on_rollout_end(self) -> None:
        now = time.perf_counter()
        if (
            self.min_interval_s is not None
            and self._last_eval is not None
            and now - self._last_eval < self.min_interval_s
        ):
            return
        self._last_eval = now
        self._evaluate()

    def _evaluate(self) -> None:
        model = self.model
        # Through the model's VecNormalize statistics, if any: the policy is judged on what it was trained on.
        # horizon=max_steps: the velocity over the whole episode, as the benchmark's evaluation reports it (the
        # horizon changes neither the episodes nor their returns).
        episodes = evaluate_policy_episodes(
            deterministic_predictor(model), self.env_id, self.seeds, horizon=self.max_steps, max_steps=self.max_steps
        )
        score = float(np.mean([ep.total_reward for ep in episodes]))
        iteration = self._position()
        self.last_evaluation = HeldOutEvaluation(iteration, tuple(episodes))
        self.evaluations.append((iteration, score))
        self.logger.record("best/eval_return", score)
        if score > self.best_return:
            self.best_return, self.best_iteration = score, iteration
            self._best_state = {k: v.detach().clone() for k, v in model.policy.state_dict().items()}
            venv = model.get_env()
            # The normalization the best policy was judged with goes back with it (SB3's VecNormalize).
            self._best_obs_rms = copy.deepcopy(getattr(venv, "obs_rms", None))
            if self.best_model_save_path is not None:
                self.best_model_save_path.parent.mkdir(parents=True, exist_ok=True)
                model.save(self.best_model_save_path)
        self.logger.record("best/best_return", self.best_return)
        self.logger.record("best/best_iteration", self.best_iteration)

    def _on_training_end(self) -> None:
        if (
            self.min_interval_s is not None
            and self.evaluations
            and self.evaluations[-1][0] != getattr(self.model, "iteration", None)
        ):
            self._evaluate()  # the final policy competes too
        if self.restore_at_end:
            self.restore_best()

    def restore_best(self) -> bool:
        """Load the best policy's parameters (and the VecNormalize statistics it was judged with) into the
        model; with ``restore_at_end=False`` the caller does this after looking at the last policy.

        :return: whether there was an evaluated policy to restore.
        """
        if self._best_state is None:
            return False
        self.model.policy.load_state_dict(self._best_state)
        venv = self.model.get_env()
        if self._best_obs_rms is not None and venv is not None and hasattr(venv, "obs_rms"):
            venv.obs_rms = copy.deepcopy(self._best_obs_rms)  # type: ignore[attr-defined]
        if self.verbose:
            logger.info(
                "KeepBestPolicy: restored iteration %d's policy (held-out return %.1f)",
                self.best_iteration,
                self.best_return,
            )
        return True
