"""IOC features of a planar point of the state, through point maps with exact derivatives (thesis §4.6).

Both §4.6 tasks put their cost on a planar point: the navigating point itself (:class:`CoordinatePoint`),
or the end effector of the robot arm (:class:`~sb3_gps.envs.arm.PlanarArmKinematics`). A :class:`PointMap`
gives that point ``p(x)`` with its exact Jacobian and Hessian w.r.t. the state, so features of ``p``
(Gaussian bumps, the coordinates themselves) have exact state derivatives by the chain rule::

    d f / dx     = f_p J
    d^2 f / dx^2 = J^T f_pp J + sum_i f_{p_i} H_i
"""

from __future__ import annotations

from abc import abstractmethod
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.costs.base import Array, check_trajectory
from sb3_gps.ioc.features import BaseFeature, FeatureDerivatives, gaussian_bumps


# ---------------------------------------------------------------------------------------------- point maps
@runtime_checkable
class PointMap(Protocol):
    """A smooth map from states to a point in the plane, with exact derivatives."""

    @property
    def nx(self) -> int:
        """State size the map reads."""
        ...

    def points(self, X: Array) -> Array:
        """The points, batched: ``X[..., nx] -> P[..., 2]``."""
        ...

    def derivatives(self, X: Array) -> tuple[Array, Array, Array]:
        """Points, Jacobians and Hessians: ``X[N, nx] -> P[N, 2], J[N, 2, nx], H[N, 2, nx, nx]``."""
        ...


def check_states(X: ArrayLike, nx: int) -> Array:
    """Convert states and check their trailing size.

    :param X: states ``[..., nx]``.
    :param nx: the expected size.
    :return: ``X`` as a float array.
    :raises ValueError: on a wrong trailing size.
    """
    Xa = np.asarray(X, dtype=np.float64)
    if Xa.ndim < 1 or Xa.shape[-1] != nx:
        raise ValueError(f"expected states [..., nx={nx}], got shape {Xa.shape}")
    return Xa


class CoordinatePoint:
    """The point formed by two state coordinates, ``p = (x[i], x[j])`` (the navigation task's position).

    :param nx: state size.
    :param indices: the two coordinates, default ``(0, 1)``.
    :raises ValueError: if the indices are not two distinct coordinates of the state.
    """

    def __init__(self, nx: int, indices: tuple[int, int] = (0, 1)) -> None:
        if len(indices) != 2 or len(set(indices)) != 2 or min(indices) < 0 or max(indices) >= nx:
            raise ValueError(f"need two distinct coordinates in [0, nx={nx}), got {indices}")
        self._nx = int(nx)
        self._indices = (int(indices[0]), int(indices[1]))

    @property
    def nx(self) -> int:
        """State size."""
        return self._nx

    @property
    def indices(self) -> tuple[int, int]:
        """The two coordinates."""
        return self._indices

    def points(self, X: Array) -> Array:
        """The selected coordinates, batched.

        :param X: states ``[..., nx]``.
        :return: points ``[..., 2]``.
        """
        return np.array(check_states(X, self._nx)[..., list(self._indices)])

    def derivatives(self, X: Array) -> tuple[Array, Array, Array]:
        """Points, unit Jacobians and zero Hessians.

        :param X: states ``[N, nx]``.
        :return: ``P[N, 2]``, ``J[N, 2, nx]``, ``H[N, 2, nx, nx]``.
        """
        Xa = check_states(X, self._nx)
        N = Xa.shape[0]
        J = np.zeros((N, 2, self._nx))
        J[:, 0, self._indices[0]] = 1.0
        J[:, 1, self._indices[1]] = 1.0
        return self.points(Xa), J, np.zeros((N, 2, self._nx, self._nx))

    def __repr__(self) -> str:
        return f"CoordinatePoint(nx={self._nx}, indices={self._indices})"


# ---------------------------------------------------------------------------------------------- features
class _PointFeature(BaseFeature):
    """Shared chain rule for features ``g(p(x))`` of a point map (no control dependence).

    :param point_map: the map ``x -> p``.
    """

    def __init__(self, point_map: PointMap) -> None:
        if not isinstance(point_map, PointMap):
            raise ValueError(f"{point_map!r} does not follow the PointMap protocol (nx, points, derivatives)")
        self._map = point_map

    @property
    def point_map(self) -> PointMap:
        """The point map."""
        return self._map

    @abstractmethod
    def _point_values(self, P: Array) -> Array:
        """Feature values at points ``[..., 2] -> [..., k]``."""

    @abstractmethod
    def _point_derivatives(self, P: Array) -> tuple[Array, Array, Array]:
        """Values ``[N, k]``, point gradients ``[N, k, 2]`` and point Hessians ``[N, k, 2, 2]``."""

    def value(self, X: Array, U: Array) -> Array:
        """Feature values, batched.

        :param X: states ``[..., T + 1, nx]``.
        :param U: controls ``[..., T, nu]`` (unused).
        :return: values ``[..., T + 1, k]``.
        """
        Xa, _ = check_trajectory(X, U, nx=self._map.nx)
        return self._point_values(self._map.points(Xa))

    def evaluate(self, X: Array, U: Array) -> FeatureDerivatives:
        """Values and exact state derivatives through the point map.

        :param X: states ``[T + 1, nx]``.
        :param U: controls ``[T, nu]``.
        :return: the derivative block (zero control derivatives).
        """
        Xa, Ua = check_trajectory(X, U, nx=self._map.nx, batched=False)
        T, nu = Ua.shape
        nx = Xa.shape[1]
        P, J, H = self._map.derivatives(Xa)
        f, g, h = self._point_derivatives(P)
        k = f.shape[1]
        fx = np.einsum("tki,tid->tkd", g, J)
        fxx = np.einsum("tid,tkij,tje->tkde", J, h, J) + np.einsum("tki,tide->tkde", g, H)
        return FeatureDerivatives(
            f=f,
            fx=fx,
            fu=np.zeros((T, k, nu)),
            fxx=fxx,
            fuu=np.zeros((T, k, nu, nu)),
            fux=np.zeros((T, k, nu, nx)),
        )


class PointRBF(_PointFeature):
    """Isotropic Gaussian bumps ``exp(-|p(x) - c|^2 / (2 width^2))`` of a mapped point, one per centre.

    :param point_map: the map ``x -> p`` (a :class:`CoordinatePoint` or :class:`PlanarArmKinematics`).
    :param centers: bump centres ``[m, 2]``.
    :param width: the Gaussians' standard deviation (positive).
    :raises ValueError: on malformed centres or a non-positive width.
    """

    def __init__(self, point_map: PointMap, centers: ArrayLike, width: float) -> None:
        super().__init__(point_map)
        C = np.atleast_2d(np.asarray(centers, dtype=np.float64))
        if C.ndim != 2 or C.shape[1] != 2 or C.shape[0] < 1 or not np.all(np.isfinite(C)):
            raise ValueError(f"centers must be finite planar points [m, 2], got shape {np.shape(centers)}")
        if not np.isfinite(width) or width <= 0.0:
            raise ValueError(f"width must be positive and finite, got {width}")
        self._centers = C
        self._width = float(width)
        self._inv_var = 1.0 / self._width**2

    @property
    def size(self) -> int:
        """Number of centres."""
        return int(self._centers.shape[0])

    @property
    def centers(self) -> Array:
        """Bump centres ``[m, 2]``."""
        return self._centers.copy()

    @property
    def width(self) -> float:
        """The Gaussians' standard deviation."""
        return self._width

    @property
    def labels(self) -> tuple[str, ...]:
        """``rbf(cx, cy)`` per centre."""
        return tuple(f"rbf({c[0]:.3g}, {c[1]:.3g})" for c in self._centers)

    def _point_values(self, P: Array) -> Array:
        return gaussian_bumps(P, self._centers, self._inv_var)[0]

    def _point_derivatives(self, P: Array) -> tuple[Array, Array, Array]:
        return gaussian_bumps(P, self._centers, self._inv_var)

    def __repr__(self) -> str:
        return f"PointRBF({self._map!r}, k={self.size}, width={self._width:g})"


def grid_centers(lower: ArrayLike, upper: ArrayLike, num: int = 5) -> Array:
    """Centres of a regular ``num x num`` grid over a planar box (last axis fastest, as :class:`RBFGrid`).

    :param lower: lowest coordinate per axis (scalar or ``[2]``).
    :param upper: highest coordinate per axis (scalar or ``[2]``).
    :param num: points per axis (at least 1).
    :return: centres ``[num^2, 2]``.
    :raises ValueError: if ``num < 1`` or ``lower > upper``.
    """
    lo = np.broadcast_to(np.asarray(lower, dtype=np.float64), (2,))
    hi = np.broadcast_to(np.asarray(upper, dtype=np.float64), (2,))
    if num < 1 or np.any(lo > hi):
        raise ValueError(f"need num >= 1 and lower <= upper, got num={num}, lower={lo}, upper={hi}")
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], num), np.linspace(lo[1], hi[1], num), indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], axis=-1)


class EndEffectorRBF(PointRBF):
    """The thesis' grid of 25 Gaussian features, over the arm's end effector (or any mapped point).

    :param point_map: the map ``x -> p``, normally :class:`PlanarArmKinematics`.
    :param lower: lowest grid coordinate per axis (scalar or ``[2]``).
    :param upper: highest grid coordinate per axis (scalar or ``[2]``).
    :param num: centres per axis, default 5.
    :param width: standard deviation; ``None`` uses the grid spacing.
    :raises ValueError: on an invalid grid or width.
    """

    def __init__(
        self,
        point_map: PointMap,
        lower: ArrayLike,
        upper: ArrayLike,
        num: int = 5,
        width: float | None = None,
    ) -> None:
        centers = grid_centers(lower, upper, num)
        if width is None:
            span = float(np.max(np.broadcast_to(np.asarray(upper, float) - np.asarray(lower, float), (2,))))
            width = span / max(num - 1, 1) if span > 0.0 else 1.0
        super().__init__(point_map, centers, width)

    def __repr__(self) -> str:
        return f"EndEffectorRBF({self._map!r}, k={self.size}, width={self._width:g})"


class EndEffectorPosition(_PointFeature):
    """The Cartesian coordinates of the mapped point as two features (the §4.6.2 "simple" features).

    :param point_map: the map ``x -> p``, normally :class:`PlanarArmKinematics`.
    """

    @property
    def size(self) -> int:
        """Two features, ``p_x`` and ``p_y``."""
        return 2

    @property
    def labels(self) -> tuple[str, ...]:
        """``("p_x", "p_y")``."""
        return ("p_x", "p_y")

    def _point_values(self, P: Array) -> Array:
        return np.array(P)

    def _point_derivatives(self, P: Array) -> tuple[Array, Array, Array]:
        N = P.shape[0]
        return np.array(P), np.broadcast_to(np.eye(2), (N, 2, 2)).copy(), np.zeros((N, 2, 2, 2))

    def __repr__(self) -> str:
        return f"EndEffectorPosition({self._map!r})"
