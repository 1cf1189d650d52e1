"""Planar navigation (thesis §4.6): a point takes bounded continuous steps over a trough-and-peaks cost.

Dynamics: ``x_{t+1} = x_t + max_step * sat(u_t)`` with the position ``x`` in the plane and the normalized
step ``u`` saturated at ``[-1, 1]^2``. The true cost (constants of :class:`PlanarNavigationEnv`)::

    l(x, u) = -exp(-|x|^2 / (2 s^2)) + sum_{c in {±0.5}^2} exp(-|x - c|^2 / (2 s^2)) + w_u |u|^2

with ``s = 0.3`` and ``w_u = 4``: a trough in the centre of the domain ``[-1, 1]^2`` and four peaks on the diagonals
between the centre and the corners. Episodes start uniformly in the domain.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_gps.dynamics.analytic import LinearDynamics
from sb3_gps.dynamics.base import Array
from sb3_gps.envs.base import TroughPeaksEnv
from sb3_gps.envs.point_features import CoordinatePoint
from sb3_gps.envs.trough_peaks import TroughPeaksLayout
from sb3_gps.ioc.features import Feature, LinearState, RBFGrid


class NavigationDynamics(LinearDynamics):
    """``x_{t+1} = x_t + max_step * sat(u_t)`` on the plane, ``sat`` clipping each step coordinate to ``[-1, 1]``.

    :param max_step: the largest displacement per coordinate and step (positive).
    :raises ValueError: if ``max_step`` is not positive.
    """

    def __init__(self, max_step: float) -> None:
        if not np.isfinite(max_step) or max_step <= 0.0:
            raise ValueError(f"max_step must be positive and finite, got {max_step}")
        super().__init__(np.eye(2), max_step * np.eye(2), control_bounds=(-1.0, 1.0))
        self.max_step = float(max_step)

    def __repr__(self) -> str:
        return f"NavigationDynamics(max_step={self.max_step:g})"


class PlanarNavigationEnv(TroughPeaksEnv):
    """The §4.6 planar navigation task (``sb3_gps/PlanarNavigation-v0``).

    State and observation: the position ``[2]``. Action: the normalized step ``[2]`` in ``[-1, 1]``.

    :param horizon: steps per episode, default 20 (enough to cross the domain around a peak).
    :param max_step: displacement per coordinate at ``|u_i| = 1``, default 0.5.
    :param action_weight: weight ``w_u`` of ``|u|^2``, default 4; with it the globally optimal steps stay
        near half the bound (``|u_i| <= 0.52`` over random starts), so optima are interior, as the Laplace
        approximation of §4.2 assumes.
    :param domain: half-width of the square ``[-domain, domain]^2`` starts are drawn from, default 1.
    :raises ValueError: on non-positive constants.
    """

    def __init__(
        self,
        horizon: int = 20,
        max_step: float = 0.5,
        action_weight: float = 4.0,
        domain: float = 1.0,
    ) -> None:
        if not np.isfinite(domain) or domain <= 0.0:
            raise ValueError(f"domain must be positive and finite, got {domain}")
        # Layout constants of the module docstring: the trough and peaks on the 5x5 grid over the domain.
        layout = TroughPeaksLayout(center=(0.0, 0.0), spacing=0.5 * domain, width=0.3 * domain)
        super().__init__(NavigationDynamics(max_step), CoordinatePoint(2), layout, action_weight, horizon)
        self.domain = float(domain)
        self.max_step = float(max_step)

    def _grid_feature(self) -> Feature:
        lay = self.layout
        return RBFGrid(indices=(0, 1), lower=lay.grid_lower, upper=lay.grid_upper, num=5, width=lay.width)

    def _position_feature(self) -> Feature:
        return LinearState((0, 1))

    def state_bounds(self) -> tuple[Array, Array, np.ndarray[Any, np.dtype[np.bool_]]]:
        """The start domain with a margin of one step on each side (paths never need to go further out).

        :return: ``(lower[2], upper[2], periodic[2])``.
        """
        half = self.domain + self.max_step
        return np.full(2, -half), np.full(2, half), np.zeros(2, dtype=bool)

    @property
    def value_iteration_feasible(self) -> bool:
        """A 2-D grid is always tractable."""
        return True

    @property
    def default_action_levels(self) -> int:
        """9 levels per axis: steps an eighth of the bound apart."""
        return 9

    def default_grid_shape(self) -> tuple[int, ...]:
        """61 x 61 points (spacing 0.05 with the default domain and step: a tenth of a full step).

        :return: ``(61, 61)``.
        """
        return (61, 61)

    def sample_initial_states(self, rng: np.random.Generator, n: int) -> Array:
        """Uniform starts in ``[-domain, domain]^2``.

        :param rng: the random generator.
        :param n: number of states.
        :return: states ``[n, 2]``.
        """
        return rng.uniform(-self.domain, self.domain, size=(int(n), 2))
