"""Run a :class:`~sb3_gps.policies.gaussian_mlp.GaussianMlpPolicy` as a time-indexed feedback policy on states."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from sb3_gps.policies.gaussian_mlp import Array, GaussianMlpPolicy


class ObservationModel(Protocol):
    """What the adapter needs from the dynamics: the env's observation of a state."""

    def obs(self, x: Array) -> Array:
        """Observations ``[..., nobs]`` of states ``[..., nx]``."""
        ...


class PolicyOnStates:
    """A :class:`~sb3_gps.dynamics.base.FeedbackPolicy` ``u_t = mu(obs(x_t)) + std * noise_t``.

    The network is stationary; ``horizon`` only says how long rollouts last. Rows are independent, so
    multithreaded dynamics may call :meth:`act` on blocks of rows from several threads.

    :param policy: the policy.
    :param observations: maps states to the env's observations (e.g. ``MujocoDynamics``).
    :param horizon: number of steps to act for.
    """

    def __init__(self, policy: GaussianMlpPolicy, observations: ObservationModel, horizon: int) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self._policy = policy
        self._observations = observations
        self._horizon = int(horizon)
        self._std = policy.action_std()

    @property
    def horizon(self) -> int:
        """Number of steps ``T``."""
        return self._horizon

    def act(self, t: int, x: Array, noise: Array | None = None) -> Array:
        """Mean action at ``obs(x)``, plus ``std * noise`` if noise is given.

        :param t: time step (unused: the policy is stationary).
        :param x: states ``[..., nx]``.
        :param noise: standard-normal noise ``[..., nu]`` or ``None``.
        :return: actions ``[..., nu]`` (unclipped; the simulator clamps).
        """
        u = self._policy.mean_numpy(self._observations.obs(np.asarray(x, dtype=np.float64)))
        if noise is not None:
            u = u + self._std * np.asarray(noise, dtype=np.float64)
        return u
