"""The common Gymnasium env behind the §4.6 tasks: known dynamics, a trough-and-peaks cost, IOC features.

An episode lasts :attr:`TroughPeaksEnv.horizon` steps (then ``truncated=True``; nothing terminates). The
reward of step ``t`` is ``-l(x_t, u_t)`` of :meth:`TroughPeaksEnv.true_cost`, and the last step's reward
also subtracts the final-state term ``l_T(x_T)``, so an episode's return is exactly minus the total cost
of its trajectory, as the trajectory optimizers see it. Actions are normalized to ``[-1, 1]`` per
dimension; :meth:`TroughPeaksEnv.step` uses :meth:`TroughPeaksEnv.dynamics` (which saturates actions at
those bounds), so the env and the model agree exactly.

``reset(options={"state": x0})`` starts from a given state instead of a sampled one.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.dynamics.analytic import LinearDynamics
from sb3_gps.dynamics.base import Array
from sb3_gps.envs.point_features import PointMap
from sb3_gps.envs.reset import initial_state
from sb3_gps.envs.trough_peaks import TroughPeaksCost, TroughPeaksLayout
from sb3_gps.ioc.features import ActionSquared, Feature
from sb3_gps.ioc.grid import StateGrid, action_grid

FeatureKind = Literal["grid", "position"]


class TroughPeaksEnv(gym.Env[Array, Array], ABC):
    """Base class of :class:`~sb3_gps.envs.navigation.PlanarNavigationEnv` and
    :class:`~sb3_gps.envs.arm.RobotArmEnv` (see the module docstring for the episode conventions).

    :param dynamics: the (linear, control-saturating) system; its controls must be bounded by ``[-1, 1]``.
    :param point_map: the planar point the cost is evaluated at.
    :param layout: the trough and peaks.
    :param action_weight: weight of the squared action magnitude in the true cost.
    :param horizon: steps per episode (at least 1).
    :raises ValueError: on a non-positive horizon, mismatched sizes, or control bounds other than ``[-1, 1]``.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        dynamics: LinearDynamics,
        point_map: PointMap,
        layout: TroughPeaksLayout,
        action_weight: float,
        horizon: int,
    ) -> None:
        super().__init__()
        if int(horizon) < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if point_map.nx != dynamics.nx:
            raise ValueError(f"point map reads nx={point_map.nx} but the dynamics have nx={dynamics.nx}")
        bounds = dynamics.control_bounds
        if bounds is None or not (np.all(bounds[0] == -1.0) and np.all(bounds[1] == 1.0)):
            raise ValueError("the dynamics must saturate controls at [-1, 1] (the env's normalized action space)")
        self._dynamics = dynamics
        self._point_map = point_map
        self._layout = layout
        self._cost = TroughPeaksCost(point_map, layout, action_weight)
        self._horizon = int(horizon)
        nx, nu = dynamics.nx, dynamics.nu
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(nx,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(nu,), dtype=np.float64)
        self._state = np.zeros(nx)
        self._t = 0

    # ------------------------------------------------------------------ task description
    @property
    def horizon(self) -> int:
        """Steps per episode ``T``."""
        return self._horizon

    @property
    def layout(self) -> TroughPeaksLayout:
        """The trough and peaks of the true cost."""
        return self._layout

    @property
    def point_map(self) -> PointMap:
        """The planar point the cost is evaluated at."""
        return self._point_map

    @property
    def action_weight(self) -> float:
        """Weight of ``|u|^2`` in the true cost."""
        return self._cost.action_weight

    @property
    def state(self) -> Array:
        """The current state (a copy)."""
        return self._state.copy()

    def dynamics(self) -> LinearDynamics:
        """The exact model of :meth:`step` (Dynamics protocol, analytic Jacobians).

        :return: the dynamics object (shared, not a copy: it is immutable).
        """
        return self._dynamics

    def true_cost(self) -> TroughPeaksCost:
        """The true cost (Cost protocol, exact derivatives); rewards are its negation.

        :return: the cost object.
        """
        return self._cost

    def ioc_features(self, kind: FeatureKind = "grid") -> list[Feature]:
        """The feature sets the thesis gives the IOC algorithms.

        :param kind: ``"grid"``: 25 Gaussians on a 5x5 grid over the cost's point plus ``|u|^2`` (§4.6, an
            exact linear basis for the true cost, see :meth:`true_feature_weights`); ``"position"``: the
            point's Cartesian coordinates plus ``|u|^2`` (§4.6.2, not a linear basis).
        :return: the feature blocks.
        :raises ValueError: on an unknown kind.
        """
        if kind == "grid":
            return [self._grid_feature(), ActionSquared()]
        if kind == "position":
            return [self._position_feature(), ActionSquared()]
        raise ValueError(f"unknown feature kind {kind!r}; available: 'grid', 'position'")

    def true_feature_weights(self) -> Array:
        """Weights on ``ioc_features("grid")`` under which the linear cost equals :meth:`true_cost`.

        :return: weights ``[26]`` (25 grid Gaussians, then the action penalty).
        """
        return np.append(self._layout.grid_weights(), self.action_weight)

    @abstractmethod
    def _grid_feature(self) -> Feature:
        """The 5x5 Gaussian grid over the cost's point."""

    @abstractmethod
    def _position_feature(self) -> Feature:
        """The point's Cartesian coordinates."""

    @abstractmethod
    def state_bounds(self) -> tuple[Array, Array, np.ndarray[Any, np.dtype[np.bool_]]]:
        """The state region the discretized methods cover.

        :return: ``(lower[nx], upper[nx], periodic[nx])``.
        """

    @property
    @abstractmethod
    def value_iteration_feasible(self) -> bool:
        """Whether a value-iteration grid over the whole state is tractable (navigation, 2-link arm)."""

    @property
    @abstractmethod
    def default_action_levels(self) -> int:
        """Discrete action levels per action dimension for value iteration."""

    @abstractmethod
    def default_grid_shape(self) -> tuple[int, ...]:
        """Points per state axis of the default value-iteration grid.

        :return: one count per state coordinate.
        """

    def state_grid(self, num: ArrayLike | None = None) -> StateGrid:
        """A regular grid over :meth:`state_bounds` for value iteration and MaxEnt IRL.

        :param num: points per axis (int or ``[nx]``); ``None`` uses :meth:`default_grid_shape`.
        :return: the grid.
        """
        lower, upper, periodic = self.state_bounds()
        return StateGrid(lower, upper, self.default_grid_shape() if num is None else num, periodic)

    def action_grid(self, num: ArrayLike = 9) -> Array:
        """Discrete actions over the normalized action box ``[-1, 1]^nu``.

        :param num: levels per action dimension (odd counts include the zero action).
        :return: actions ``[A, nu]``.
        """
        return action_grid(-1.0, 1.0, np.broadcast_to(np.asarray(num), (self._dynamics.nu,)))

    @abstractmethod
    def sample_initial_states(self, rng: np.random.Generator, n: int) -> Array:
        """Draw initial states from the task's start distribution.

        :param rng: the random generator.
        :param n: number of states.
        :return: states ``[n, nx]``.
        """

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Array, dict[str, Any]]:
        """Start an episode from a sampled initial state, or from ``options["state"]``.

        :param seed: seed for the env's random generator.
        :param options: ``{"state": x0}`` to start from ``x0`` (``[nx]``, finite).
        :return: the observation (the state) and an empty info dict.
        :raises ValueError: if ``options["state"]`` has the wrong shape or is not finite.
        """
        super().reset(seed=seed)
        x0 = initial_state(options, self._dynamics.nx, lambda: self.sample_initial_states(self.np_random, 1)[0])
        self._state = x0
        self._t = 0
        return self._state.copy(), {}

    def step(self, action: ArrayLike) -> tuple[Array, float, bool, bool, dict[str, Any]]:
        """Apply one (normalized, saturated) action.

        :param action: the action ``[nu]``.
        :return: observation, reward ``-l(x_t, u_t)`` (minus ``l_T(x_T)`` as well on the last step),
            ``terminated=False``, ``truncated`` (after :attr:`horizon` steps), and info with ``"cost"`` (the
            step's running cost), ``"point"`` (the cost point after the step) and, on the last step,
            ``"final_cost"``.
        :raises ValueError: on a wrongly shaped or non-finite action.
        """
        u = np.asarray(action, dtype=np.float64)
        if u.shape != (self._dynamics.nu,) or not np.all(np.isfinite(u)):
            raise ValueError(f"action must be a finite [nu={self._dynamics.nu}] array, got {action!r}")
        u = np.clip(u, -1.0, 1.0)
        x = self._state
        x_next = self._dynamics.step(x, u)
        # One call gives both the running cost at (x, u) and the final-state term at x_next.
        running, final = self._cost.value(np.stack([x, x_next]), u[None, :])
        self._state = x_next
        self._t += 1
        truncated = self._t >= self._horizon
        info: dict[str, Any] = {"cost": float(running), "point": self._point_map.points(x_next)}
        reward = -float(running)
        if truncated:
            info["final_cost"] = float(final)
            reward -= float(final)
        return x_next.copy(), reward, False, truncated, info
