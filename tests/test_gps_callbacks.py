"""SB3's callback protocol in the GPS ``learn`` loop: rollout hooks, the remaining progress, the progress bar.

As ``OnPolicyAlgorithm`` does, every collection phase (the initialization, then each iteration) is bracketed
by ``on_rollout_start`` / ``on_rollout_end``, every counted sample env step calls ``on_step`` between them,
and ``_current_progress_remaining`` is updated after each phase, so callbacks that rely on them work.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.monitor import Monitor

from sb3_gps import ISGPS, ConstrainedGPS

T = 30  # GPS_TEST_HORIZON of conftest.py, which builds the demos


class RolloutRecorder(BaseCallback):
    """Counts the rollout hooks, checks that every ``on_step`` falls inside a rollout, and records the model's
    remaining progress at each rollout's start (as ``OnPolicyAlgorithm``, the model updates it after
    ``on_rollout_end``)."""

    def __init__(self) -> None:
        super().__init__()
        self.starts = 0
        self.ends = 0
        self.steps_outside = 0
        self.steps = 0
        self.progress: list[float] = []
        self.inside = False

    def _on_rollout_start(self) -> None:
        assert not self.inside
        self.starts += 1
        self.inside = True
        self.progress.append(self.model._current_progress_remaining)

    def _on_step(self) -> bool:
        self.steps += 1
        self.steps_outside += not self.inside
        return True

    def _on_rollout_end(self) -> None:
        assert self.inside
        self.ends += 1
        self.inside = False


def _model(cls, demos):
    kw = {"policy_rollouts": 2, "is_iterations": 10, "n_samples": 2} if cls is ISGPS else {"n_training_states": 2}
    return cls("MlpPolicy", "Hopper-v5", horizon=T, demonstrations=demos, seed=3, **kw)


@pytest.mark.parametrize("cls", [ConstrainedGPS, ISGPS])
def test_rollout_hooks_and_progress_remaining(cls, demos):
    model = _model(cls, demos)
    total = model.initial_steps + 2 * model.steps_per_iteration
    recorder = RolloutRecorder()
    model.learn(total, callback=recorder)
    assert model.iteration == 2
    # The initialization and the two iterations.
    assert recorder.starts == recorder.ends == 3
    assert recorder.steps == model.num_timesteps == total and recorder.steps_outside == 0
    # 1 before anything, then 1 - num_timesteps / total after each phase.
    counted = (0, model.initial_steps, model.initial_steps + model.steps_per_iteration, total)
    np.testing.assert_allclose(
        [*recorder.progress, model._current_progress_remaining], [1.0 - n / total for n in counted], atol=1e-12
    )
    # A continued run measures progress against its extended budget (SB3's reset_num_timesteps=False).
    again = RolloutRecorder()
    model.learn(2 * model.steps_per_iteration, callback=again, reset_num_timesteps=False)
    assert again.starts == again.ends == 2
    assert model._current_progress_remaining == pytest.approx(0.0, abs=1e-12)
    assert again.progress[1] == pytest.approx(
        1.0 - (total + model.steps_per_iteration) / (total + 2 * model.steps_per_iteration)
    )


def test_progress_bar_with_eval_and_checkpoint_callbacks(demos, tmp_path):
    model = _model(ConstrainedGPS, demos)
    steps = model.steps_per_iteration
    eval_env = Monitor(gym.make("Hopper-v5", max_episode_steps=T))
    evaluator = EvalCallback(eval_env, n_eval_episodes=1, eval_freq=steps, log_path=str(tmp_path / "eval"))
    ckpt = CheckpointCallback(save_freq=steps, save_path=str(tmp_path / "ckpt"), name_prefix="cgps")
    model.learn(2 * steps, callback=[evaluator, ckpt], progress_bar=True)
    assert model.iteration == 2
    assert np.load(tmp_path / "eval" / "evaluations.npz")["results"].shape == (2, 1)
    assert len(sorted((tmp_path / "ckpt").glob("cgps_*_steps.zip"))) == 2
