"""The trough-and-peaks task of thesis §4.6: its layout and its true cost.

The true cost (:class:`TroughPeaksCost`) is a Gaussian trough surrounded by four Gaussian peaks at the
corners of a square (:class:`TroughPeaksLayout`), plus the squared action magnitude, all evaluated at a
planar point of the state (a :class:`~sb3_gps.envs.point_features.PointMap`: the navigating point, or the
arm's end effector). The layout's Gaussians sit on the centres of the 5x5 feature grid the thesis gives the
IOC algorithms and share its width, so those features are an exact linear basis for the true cost (the
premise of §4.6.1's "the features form a good linear basis").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.costs.base import Array
from sb3_gps.envs.point_features import PointMap, PointRBF, grid_centers
from sb3_gps.ioc.features import ActionSquared, BaseFeature, gaussian_bumps
from sb3_gps.ioc.linear import LinearFeatureCost


@dataclass(frozen=True)
class TroughPeaksLayout:
    """A Gaussian trough with four Gaussian peaks around it, all of one width (thesis §4.6).

    The trough sits at ``center``; the peaks at ``center + spacing * (±1, ±1)``. The matching IOC feature
    grid has 5x5 centres ``spacing`` apart over ``center ± 2 spacing`` (:attr:`grid_lower`,
    :attr:`grid_upper`), so the trough is its middle centre and the peaks are four of its centres.

    :param center: trough position.
    :param spacing: offset of the peaks along each axis, and the feature grid's spacing.
    :param width: standard deviation of every Gaussian (the trough's and the peaks').
    :param trough_depth: depth of the trough (its Gaussian's weight is ``-trough_depth``).
    :param peak_height: height of each peak.
    """

    center: tuple[float, float] = (0.0, 0.0)
    spacing: float = 0.5
    width: float = 0.3
    trough_depth: float = 1.0
    peak_height: float = 1.0

    def __post_init__(self) -> None:
        if len(self.center) != 2 or not np.all(np.isfinite(self.center)):
            raise ValueError(f"center must be a finite planar point, got {self.center!r}")
        if not (self.spacing > 0.0 and self.width > 0.0 and np.isfinite(self.spacing) and np.isfinite(self.width)):
            raise ValueError(f"spacing and width must be positive, got {self.spacing}, {self.width}")
        if not (np.isfinite(self.trough_depth) and np.isfinite(self.peak_height)):
            raise ValueError("trough_depth and peak_height must be finite")

    @property
    def centers(self) -> Array:
        """The trough, then the four peaks: ``[5, 2]``."""
        c = np.asarray(self.center, dtype=np.float64)
        offsets = self.spacing * np.array([[0.0, 0.0], [-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0]])
        return c + offsets

    @property
    def weights(self) -> Array:
        """Weights of the five Gaussians: ``-trough_depth`` then ``peak_height`` four times."""
        return np.array([-self.trough_depth] + [self.peak_height] * 4)

    @property
    def grid_lower(self) -> Array:
        """Lower corner of the matching 5x5 feature grid."""
        return np.asarray(self.center, dtype=np.float64) - 2.0 * self.spacing

    @property
    def grid_upper(self) -> Array:
        """Upper corner of the matching 5x5 feature grid."""
        return np.asarray(self.center, dtype=np.float64) + 2.0 * self.spacing

    def grid_weights(self) -> Array:
        """The weights on the 25 grid features (:func:`grid_centers` order) that reproduce the layout.

        :return: weights ``[25]``.
        """
        grid = grid_centers(self.grid_lower, self.grid_upper, 5)
        w = np.zeros(grid.shape[0])
        for c, weight in zip(self.centers, self.weights, strict=True):
            w[int(np.argmin(np.sum((grid - c) ** 2, axis=1)))] += weight
        return w

    def height(self, P: ArrayLike) -> Array:
        """The layout's height (trough and peaks, no action term) at planar points.

        :param P: points ``[..., 2]``.
        :return: heights ``[...]``.
        """
        f, _, _ = gaussian_bumps(np.asarray(P, dtype=np.float64), self.centers, 1.0 / self.width**2)
        return f @ self.weights


class TroughPeaksCost(LinearFeatureCost):
    """The §4.6 true cost: ``l(x, u) = sum_j a_j exp(-|p(x) - c_j|^2 / (2 s^2)) + action_weight |u|^2``.

    ``p`` is the position (navigation) or the end effector (arm); ``c_j, a_j, s`` come from the layout. The
    final state gets the Gaussian terms only. Derivatives are exact (through the point map).

    :param point_map: the map ``x -> p``.
    :param layout: trough and peaks.
    :param action_weight: weight of the squared action magnitude (non-negative).
    :raises ValueError: if ``action_weight`` is negative or not finite.
    """

    def __init__(self, point_map: PointMap, layout: TroughPeaksLayout, action_weight: float) -> None:
        if not np.isfinite(action_weight) or action_weight < 0.0:
            raise ValueError(f"action_weight must be finite and >= 0, got {action_weight}")
        feats: Sequence[BaseFeature] = [PointRBF(point_map, layout.centers, layout.width), ActionSquared()]
        super().__init__(feats, np.append(layout.weights, action_weight))
        self._layout = layout
        self._action_weight = float(action_weight)

    @property
    def layout(self) -> TroughPeaksLayout:
        """The trough and peaks."""
        return self._layout

    @property
    def action_weight(self) -> float:
        """Weight of ``|u|^2``."""
        return self._action_weight

    def __repr__(self) -> str:
        return f"TroughPeaksCost({self.features[0]!r}, {self._layout!r}, action_weight={self._action_weight:g})"
