"""``sb3_gps/Driving-v0``: continuous highway driving (thesis §4.6.4) as a Gymnasium env.

State and observation (float64, SI units; see :mod:`sb3_gps.envs.driving.dynamics`)::

    [px [m], py [m], theta [rad], v [m/s], omega [rad/s], t [s]]

``px`` runs along the road (unbounded), ``py`` across it (lane ``i``'s centre at ``i * lane_width``),
``theta`` from the road direction, ``t`` from 0 to ``horizon * dt``. Actions ``[gas, steer]`` in
``[-1, 1]``: ``gas = 1`` accelerates at 5 m/s^2, ``-1`` brakes as hard, ``steer = +-1`` turns at up to
0.25 rad/s (towards ``+py`` for positive steer). The other cars follow the scenario's fixed schedules, so
the state's time determines where they are. Reports convert speeds to km/h.

The reward is minus :meth:`DrivingEnv.default_cost` (a fixed linear cost on the IOC features: cruise at
about 120 km/h near a lane centre, stay on the road, keep off other cars, small actions), so SB3's PPO can
train on the env too; the last step also subtracts the final-state term. Episodes last ``horizon`` steps
(``truncated``); nothing terminates.

``reset(options={"state": x0})`` starts from a given state.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.dynamics.base import Array
from sb3_gps.envs.driving.dynamics import DrivingDynamics
from sb3_gps.envs.driving.evaluation import proximity_masks
from sb3_gps.envs.driving.features import SpeedFeatures, driving_action_features, driving_state_features
from sb3_gps.envs.driving.scenario import Scenario
from sb3_gps.envs.driving.styles import sample_initial_states
from sb3_gps.envs.reset import initial_state
from sb3_gps.ioc import Feature, LinearFeatureCost

DEFAULT_COST_WEIGHTS: Mapping[str, float] = MappingProxyType(
    {"speed^2": 1.0, "lane deviation": 0.5, "off road": 10.0, "car": 5.0, "u0^2": 0.1, "u1^2": 0.1}
)
"""Weights of :meth:`DrivingEnv.default_cost` by feature label (speed normalized around 33 m/s by 10 m/s; ``u0``
is the gas, ``u1`` the steering); every other feature weighs 0. Keyed by label, so that a change to the feature
set (e.g. the car zones) cannot shift them onto other features."""


class DrivingEnv(gym.Env[Array, Array]):
    """The highway driving task (module docstring).

    :param scenario: a :class:`Scenario`, its spec (dict or JSON, :meth:`Scenario.from_spec`), or ``None``
        for :meth:`Scenario.from_seed` of ``scenario_seed``.
    :param scenario_seed: seed of the random traffic when ``scenario`` is ``None`` (default 0).
    :param horizon: steps per episode (default 130: 13 s at ``dt = 0.1``).
    :param dt: time step [s] (default 0.1).
    :param render_mode: ``None`` or ``"rgb_array"`` (highway-env's renderer).
    :raises ValueError: on a bad scenario, horizon or render mode.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenario: Scenario | dict[str, Any] | str | None = None,
        scenario_seed: int = 0,
        horizon: int = 130,
        dt: float = 0.1,
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if scenario is None:
            scenario = Scenario.from_seed(int(scenario_seed))
        elif not isinstance(scenario, Scenario):
            scenario = Scenario.from_spec(scenario)
        if int(horizon) < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.scenario = scenario
        self.horizon = int(horizon)
        self._dynamics = DrivingDynamics(dt=dt)
        self.dt = self._dynamics.dt
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float64)
        self._cost = self.default_cost()
        self._state = np.zeros(6)
        self._t = 0
        self._renderer: Any = None

    # ------------------------------------------------------------------ task description
    def dynamics(self) -> DrivingDynamics:
        """The exact model of :meth:`step` (Dynamics protocol, analytic Jacobians).

        :return: the dynamics (immutable, shared).
        """
        return self._dynamics

    def ioc_features(self) -> list[Feature]:
        """The §4.6.4 state features (speed, lane deviation, off road, car zones, squared heading).

        :return: the feature blocks (the GP's inputs; add :func:`driving_action_features` for the actions).
        """
        return driving_state_features(self.scenario)

    def default_cost(self) -> LinearFeatureCost:
        """The fixed cost whose negation is the reward (:data:`DEFAULT_COST_WEIGHTS`).

        :return: a linear cost on the IOC features (speed normalized around 33 m/s).
        """
        feats = driving_state_features(self.scenario)
        feats[0] = SpeedFeatures(v_ref=33.0, v_scale=10.0)
        blocks = [*feats, *driving_action_features()]
        weights = [DEFAULT_COST_WEIGHTS.get(label, 0.0) for block in blocks for label in block.labels]
        return LinearFeatureCost(blocks, weights)

    @property
    def state(self) -> Array:
        """The current state (a copy)."""
        return self._state.copy()

    def sample_initial_states(self, rng: np.random.Generator, n: int) -> Array:
        """Random starts (:func:`~sb3_gps.envs.driving.styles.sample_initial_states`).

        :param rng: the generator.
        :param n: number of states.
        :return: states ``[n, 6]``.
        """
        return sample_initial_states(self.scenario, rng, n)

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Array, dict[str, Any]]:
        """Start an episode from a random state, or from ``options["state"]``.

        :param seed: seed of the env's generator.
        :param options: ``{"state": x0}`` (finite ``[6]``).
        :return: the observation and an empty info dict.
        :raises ValueError: on a bad ``options["state"]``.
        """
        super().reset(seed=seed)
        x0 = initial_state(options, 6, lambda: self.sample_initial_states(self.np_random, 1)[0])
        self._state = x0
        self._t = 0
        return self._state.copy(), {}

    def step(self, action: ArrayLike) -> tuple[Array, float, bool, bool, dict[str, Any]]:
        """Apply one (saturated) action.

        :param action: ``[gas, steer]``.
        :return: observation, reward ``-l(x_t, u_t)`` (minus ``l_T`` on the last step), ``False``,
            ``truncated``, info with ``"cost"``, ``"behind"`` and ``"front"`` (within two car lengths).
        :raises ValueError: on a wrongly shaped or non-finite action.
        """
        u = np.asarray(action, dtype=np.float64)
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            raise ValueError(f"action must be a finite [2] array, got {action!r}")
        u = np.clip(u, -1.0, 1.0)
        x = self._state
        x_next = self._dynamics.step(x, u)
        running, final = self._cost.value(np.stack([x, x_next]), u[None, :])
        self._state = x_next
        self._t += 1
        truncated = self._t >= self.horizon
        behind, front = proximity_masks(x_next, self.scenario)
        info: dict[str, Any] = {"cost": float(running), "behind": bool(behind), "front": bool(front)}
        reward = -float(running)
        if truncated:
            info["final_cost"] = float(final)
            reward -= float(final)
        return x_next.copy(), reward, False, truncated, info

    def render(self) -> Array | None:  # type: ignore[override]
        """The current scene as an RGB array (``render_mode="rgb_array"``), else ``None``.

        :return: image ``[H, W, 3]`` or ``None``.
        """
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            from sb3_gps.envs.driving.render import HighwayRenderer

            self._renderer = HighwayRenderer(self.scenario)
        return self._renderer.frame(self._state)

    def close(self) -> None:
        """Close the renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()
