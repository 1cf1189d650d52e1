"""Callbacks for the GPS algorithms, in Stable-Baselines3's callback protocol."""

from __future__ import annotations

from stable_baselines3.common.callbacks import BaseCallback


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
