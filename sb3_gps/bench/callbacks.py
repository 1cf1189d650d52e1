"""The per-run callback: budget enforcement, periodic evaluation, TensorBoard and a progress bar.

TensorBoard layout (one run directory per (suite, env, algorithm, seed)): the evaluation scalars use the
same tags for every algorithm, ``eval/return``, ``eval/cost``, ``eval/fall_rate``, ``eval/velocity`` (and
``time/env_steps``, ``time/sim_steps``, ``time/wall_s``, ``time/iteration``), written four times, by four
writers in sibling folders of the run's ``tb/`` directory, each with its own x-axis as the TensorBoard step:

* ``tb/env_steps``: step = sample env steps (``num_timesteps``);
* ``tb/sim_steps``: step = all simulated steps (GPS' ``dynamics.simulated_steps``; = env steps for SB3);
* ``tb/wall_s``: step = wall-clock seconds since the run started (integer);
* ``tb/iteration``: step = GPS iterations / SB3 rollout-update phases.

``tensorboard --logdir OUT`` then shows every run; the run filter ``sim_steps$`` (or ``env_steps$``,
``wall_s$``, ``iteration$``) overlays all algorithms' curves of a tag on that one x-axis. The algorithm's own
SB3 logger writes to ``tb/train_1`` (its ``train/``, ``rollout/``, ``gps/`` and ``time/`` tags).
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from sb3_gps.bench.config import Budget, EvalSettings
from sb3_gps.bench.evaluation import EvalSummary, env_steps, evaluate_predictor, iterations, model_predictor, sim_steps

logger = logging.getLogger(__name__)

AXES = ("env_steps", "sim_steps", "wall_s", "iteration")
"""The x-axes of the evaluation curves, one TensorBoard writer (sub-folder of ``tb/``) each."""

EVAL_TAGS = {"return": "ret", "cost": "cost", "fall_rate": "fall_rate", "velocity": "velocity"}
"""TensorBoard tag suffix (``eval/<suffix>``) -> :class:`EvalSummary` field."""


@dataclass(frozen=True)
class EvalPoint:
    """One evaluation on the training curve.

    :param iteration: iterations so far.
    :param env_steps: sample env steps so far.
    :param sim_steps: simulated steps so far.
    :param wall_s: seconds since the run started.
    :param ret: mean stock return.
    :param cost: mean GPS cost.
    :param fall_rate: fall rate.
    :param velocity: mean forward velocity.
    :param episodes: episodes of the evaluation.
    """

    iteration: int
    env_steps: int
    sim_steps: int
    wall_s: float
    ret: float
    cost: float
    fall_rate: float
    velocity: float
    episodes: int


class EvalWriters:
    """The four TensorBoard writers of a run's evaluation curves (see the module docstring).

    :param tb_dir: the run's ``tb/`` directory.
    :param rebuild: first delete the axis folders ``tb_dir/<axis>/`` (and what they hold), so that what is
        written next replaces an earlier session's curves instead of adding to them (a resumed run rewrites
        its points from its checkpoint, and TensorBoard shows a point written twice twice).
    """

    def __init__(self, tb_dir: Path, rebuild: bool = False) -> None:
        from torch.utils.tensorboard import SummaryWriter

        if rebuild:
            clear_axes(tb_dir)
        self.writers = {axis: SummaryWriter(log_dir=str(tb_dir / axis)) for axis in AXES}

    def write(self, point: EvalPoint) -> None:
        """Write one evaluation against every axis.

        :param point: the evaluation.
        """
        self.write_scalars(
            {
                "env_steps": point.env_steps,
                "sim_steps": point.sim_steps,
                "wall_s": point.wall_s,
                "iteration": point.iteration,
            },
            {
                **{f"eval/{tag}": float(getattr(point, attr)) for tag, attr in EVAL_TAGS.items()},
                "time/env_steps": point.env_steps,
                "time/sim_steps": point.sim_steps,
                "time/wall_s": point.wall_s,
                "time/iteration": point.iteration,
            },
        )

    def write_scalars(self, axes: Mapping[str, float], scalars: Mapping[str, float]) -> None:
        """Write scalars at one point of the curves, against each axis of ``axes`` (a run that does not know
        a point's position on an axis leaves that axis out, and one that does not measure a tag leaves the
        tag out: nothing is made up).

        :param axes: the point's position on some of :data:`AXES` (``wall_s`` is rounded to whole seconds).
        :param scalars: tag -> value (``eval/*`` and ``time/*``).
        :raises KeyError: for an axis not in :data:`AXES`.
        """
        for axis, position in axes.items():
            w = self.writers[axis]
            step = int(round(position)) if axis == "wall_s" else int(position)
            for tag, value in scalars.items():
                w.add_scalar(tag, float(value), global_step=step)
            w.flush()

    def close(self) -> None:
        """Close the writers."""
        for w in self.writers.values():
            w.close()


def clear_axes(tb_dir: Path) -> None:
    """Delete the evaluation curves' axis folders ``tb_dir/<axis>/`` (the algorithm's own logs stay).

    :param tb_dir: a run's ``tb/`` directory.
    """
    for axis in AXES:
        shutil.rmtree(tb_dir / axis, ignore_errors=True)


class BenchCallback(BaseCallback):
    """Stops training at the budget, evaluates periodically and shows the run's progress.

    Budget: ``on_step`` returns ``False`` once the wall-clock seconds since ``start_time``, the simulated
    steps (:func:`~sb3_gps.bench.evaluation.sim_steps`) or the iterations reach their limit. SB3 algorithms
    check at every env step; the GPS classes call ``on_step`` after each iteration, so a GPS run stops after
    the iteration that crosses a limit (and its initial trajectory planning cannot be interrupted).

    Periodic evaluation: at the end of a collection phase (``on_rollout_end``), when the training wall-clock,
    env steps or iterations have grown by ``settings.periodic_every_seconds`` / ``_steps`` / ``_iterations``
    since the last evaluation, ``settings.periodic_episodes`` episodes (the first held-out seeds) are run,
    written (:class:`EvalWriters`) and kept in :attr:`history`. The time spent evaluating is excluded from
    :meth:`elapsed`, so it counts neither in the wall-clock budget nor on the ``wall_s`` axis.

    :param env_id: the env evaluated.
    :param budget: the run's budget.
    :param settings: evaluation settings.
    :param writers: TensorBoard writers, or ``None``.
    :param start_time: ``time.perf_counter()`` at the run's start.
    :param progress: show a tqdm bar over the budget.
    :param description: the bar's label.
    :param verbose: SB3's verbosity.
    """

    def __init__(
        self,
        env_id: str,
        budget: Budget,
        settings: EvalSettings,
        writers: EvalWriters | None,
        start_time: float,
        progress: bool = False,
        description: str = "",
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose=verbose)
        self.env_id = env_id
        self.budget = budget
        self.settings = settings
        self.writers = writers
        self.start_time = start_time
        self.progress = progress
        self.description = description
        self.rollouts = 0
        self.history: list[EvalPoint] = []
        self.stopped_by: str | None = None
        self.eval_seconds = 0.0
        #: Training seconds of the run's earlier sessions (a resumed run's, :mod:`sb3_gps.bench.checkpoint`).
        self.spent_before = 0.0
        #: Periodic-evaluation seconds of the earlier sessions (:attr:`eval_seconds` counts this session's).
        self.eval_seconds_before = 0.0
        self._last_eval = (0.0, 0, 0)
        self._calls = 0
        self._bar: Any = None

    # ------------------------------------------------------------------ counters
    def elapsed(self) -> float:
        """Training seconds since the run started (evaluation time excluded; earlier sessions included)."""
        # A GPS model that loaded its initial plans from a cache is charged the seconds they took to plan,
        # so that the cache buys no training time in an equal-wall-clock comparison.
        reused = float(getattr(getattr(self, "model", None), "reused_planning_seconds", 0.0))
        return self.spent_before + time.perf_counter() - self.start_time - self.eval_seconds + reused

    def fraction(self) -> float:
        """The largest fraction of a budget limit used so far (1 = done)."""
        b, fr = self.budget, [0.0]
        if b.wall_seconds is not None:
            fr.append(self.elapsed() / b.wall_seconds)
        if b.sim_steps is not None:
            fr.append(sim_steps(self.model) / b.sim_steps)
        if b.max_iterations is not None:
            fr.append(iterations(self.model, self.rollouts) / b.max_iterations)
        return min(1.0, max(fr))

    def exhausted(self) -> str | None:
        """The name of the limit reached, or ``None``."""
        b = self.budget
        if b.wall_seconds is not None and self.elapsed() >= b.wall_seconds:
            return "wall_minutes"
        if b.sim_steps is not None and sim_steps(self.model) >= b.sim_steps:
            return "sim_steps"
        if b.max_iterations is not None and iterations(self.model, self.rollouts) >= b.max_iterations:
            return "max_iterations"
        return None

    # ------------------------------------------------------------------ evaluation
    def record(self, summary: EvalSummary) -> EvalPoint:
        """Add an evaluation at the current counters to :attr:`history` and TensorBoard.

        :param summary: the evaluation.
        :return: the point recorded.
        """
        point = EvalPoint(
            iteration=iterations(self.model, self.rollouts),
            env_steps=env_steps(self.model),
            sim_steps=sim_steps(self.model),
            wall_s=self.elapsed(),
            ret=summary.ret,
            cost=summary.cost,
            fall_rate=summary.fall_rate,
            velocity=summary.velocity,
            episodes=len(summary.episodes),
        )
        self.history.append(point)
        if self.writers is not None:
            self.writers.write(point)
        logger.info(
            "%s: iteration %d, %d env / %d sim steps, %.0f s: return %.2f, cost %.4g, fall rate %.2f",
            self.description,
            point.iteration,
            point.env_steps,
            point.sim_steps,
            point.wall_s,
            point.ret,
            point.cost,
            point.fall_rate,
        )
        return point

    def evaluate_now(self, n_episodes: int | None) -> EvalSummary:
        """Evaluate the current policy (``None``: on all held-out seeds) and record it.

        :param n_episodes: episodes, or ``None`` for every seed of the settings.
        """
        t0 = time.perf_counter()
        summary = evaluate_predictor(model_predictor(self.model), self.env_id, self.settings, n_episodes)
        self.record(summary)
        self.eval_seconds += time.perf_counter() - t0
        self._last_eval = (self.elapsed(), env_steps(self.model), iterations(self.model, self.rollouts))
        return summary

    def eval_due(self) -> bool:
        """Whether a periodic evaluation is due (see the class docstring)."""
        s = self.settings
        if s.periodic_episodes == 0:
            return False
        wall, steps, its = self._last_eval
        return (
            (s.periodic_every_seconds is not None and self.elapsed() - wall >= s.periodic_every_seconds)
            or (s.periodic_every_steps is not None and env_steps(self.model) - steps >= s.periodic_every_steps)
            or (
                s.periodic_every_iterations is not None
                and iterations(self.model, self.rollouts) - its >= s.periodic_every_iterations
            )
        )

    # ------------------------------------------------------------------ SB3 hooks
    def _on_training_start(self) -> None:
        if self.progress:
            from tqdm.auto import tqdm

            self._bar = tqdm(
                total=100.0,
                desc=self.description,
                leave=False,
                unit="% budget",
                position=1,
                bar_format="{l_bar}{bar}| {n:.1f}/{total:.0f}% of budget [{elapsed}<{remaining}{postfix}]",
            )

    def _on_rollout_end(self) -> None:
        self.rollouts += 1
        if self.eval_due():
            self.evaluate_now(self.settings.periodic_episodes)
        self._update_bar()

    def _update_bar(self) -> None:
        if self._bar is not None:
            n = round(100.0 * self.fraction(), 1)
            if n > self._bar.n:
                self._bar.update(n - self._bar.n)
            self._bar.set_postfix(env=env_steps(self.model), sim=sim_steps(self.model), refresh=False)

    def _on_step(self) -> bool:
        self._calls += 1
        if self._calls % 64 == 0:
            self._update_bar()
        reason = self.exhausted()
        if reason is not None:
            self.stopped_by = reason
            return False
        return True

    def _on_training_end(self) -> None:
        self._update_bar()
        if self._bar is not None:
            self._bar.close()
            self._bar = None
