"""The IOC features of the driving task (thesis §4.6.4), in the :mod:`sb3_gps.ioc` feature protocol.

* :class:`SpeedFeatures`: the normalized speed ``s = (v - v_ref) / v_scale`` and ``s^2`` (a linear cost
  needs both to express a preferred speed).
* :class:`LaneDeviation`: deviation from the nearest lane centre, ``(1 - cos(2 pi py / W)) / 2``: zero on
  every lane centre, one on the lane lines, smooth everywhere.
* :class:`OffRoad`: ``((py - y_max)_+ / W)^2 + ((y_min - py)_+ / W)^2``, zero between the outer lane centres.
* :class:`HeadingSquared`: ``theta^2``, the heading relative to the road (how sharply a lane change is taken).
* :class:`CarGaussians`: Gaussians in front of, behind and beside every other car, moving with it (its
  position is a function of the state's time coordinate, see :class:`~sb3_gps.envs.driving.scenario.Scenario`),
  each zone summed over the cars.
* action magnitudes: :class:`sb3_gps.ioc.ActionSquared` per dimension.

Derivatives are exact and taken w.r.t. the full state (positions, and time through the cars' motion).
The zone machinery (:func:`car_zone_q`) is shared with the demonstrators' hidden costs, which use other
profiles than Gaussians.
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sb3_gps.costs.base import Array, check_trajectory
from sb3_gps.envs.driving.dynamics import PX, PY, THETA, TIME, V
from sb3_gps.envs.driving.scenario import CAR_LENGTH, Scenario
from sb3_gps.ioc import ActionSquared, BaseFeature, Feature, FeatureDerivatives

_ZONE_IDX = np.array([PX, PY, TIME])


def _zeros(T: int, k: int, ndx: int = 6, nu: int = 2) -> FeatureDerivatives:
    """An all-zero derivative block.

    :param T: number of actions.
    :param k: number of features.
    :param ndx: tangent state size.
    :param nu: control size.
    :return: the block.
    """
    return FeatureDerivatives(
        f=np.zeros((T + 1, k)),
        fx=np.zeros((T + 1, k, ndx)),
        fu=np.zeros((T, k, nu)),
        fxx=np.zeros((T + 1, k, ndx, ndx)),
        fuu=np.zeros((T, k, nu, nu)),
        fux=np.zeros((T, k, nu, ndx)),
    )


def _check_states(X: Array, U: Array, batched: bool) -> tuple[Array, Array]:
    """Validate a driving trajectory (6 states, 2 actions).

    :param X: states ``[..., T + 1, 6]``.
    :param U: actions ``[..., T, 2]``.
    :param batched: whether leading batch dimensions are allowed.
    :return: both as float arrays.
    :raises ValueError: on wrong shapes.
    """
    Xa, Ua = check_trajectory(X, U, nx=6, nu=2, batched=batched)
    return Xa, Ua


@dataclass(frozen=True)
class Zone:
    """An elliptic zone relative to every other car: centre offset and axes.

    :param name: label.
    :param dx: longitudinal offset of the zone's centre from the car's centre [m] (positive: in front).
    :param dy: lateral offset [m]; with ``mirror`` the zone is the sum of the offsets ``+dy`` and ``-dy``.
    :param ax: longitudinal half-axis (standard deviation for Gaussians) [m].
    :param ay: lateral half-axis [m].
    :param mirror: add the zone mirrored across the car's axis (both sides).
    """

    name: str
    dx: float
    dy: float
    ax: float
    ay: float
    mirror: bool = False


def car_zone_q(
    X: Array, scenario: Scenario, dx: float, dy: float, ax: float, ay: float, derivatives: bool
) -> tuple[Array, Array | None, Array | None]:
    """Squared elliptic distances ``q = ((px - cx(t) - dx) / ax)^2 + ((py - cy(t) - dy) / ay)^2`` to every car.

    :param X: states ``[..., 6]``.
    :param scenario: the traffic.
    :param dx: longitudinal zone offset [m].
    :param dy: lateral zone offset [m].
    :param ax: longitudinal axis [m].
    :param ay: lateral axis [m].
    :param derivatives: also return the derivatives w.r.t. ``(px, py, t)``.
    :return: ``q[..., m]`` and, with ``derivatives``, its gradient ``[..., m, 3]`` and Hessian
        ``[..., m, 3, 3]`` w.r.t. ``(px, py, t)`` (else ``None``).
    """
    pos, vel, acc = scenario.car_states(X[..., TIME])  # [..., m, 2]
    inv = np.array([1.0 / ax**2, 1.0 / ay**2])
    d = np.stack([X[..., PX, None] - pos[..., 0] - dx, X[..., PY, None] - pos[..., 1] - dy], axis=-1)
    z = d * inv
    q = np.sum(d * z, axis=-1)
    if not derivatives:
        return q, None, None
    g = np.empty(q.shape + (3,))
    g[..., :2] = 2.0 * z
    g[..., 2] = -2.0 * np.sum(z * vel, axis=-1)
    H = np.zeros(q.shape + (3, 3))
    H[..., 0, 0] = 2.0 * inv[0]
    H[..., 1, 1] = 2.0 * inv[1]
    cross = -2.0 * vel * inv  # d^2 q / dp dt
    H[..., :2, 2] = cross
    H[..., 2, :2] = cross
    H[..., 2, 2] = 2.0 * np.sum(vel * vel * inv, axis=-1) - 2.0 * np.sum(z * acc, axis=-1)
    return q, g, H


def profile_of_q(q: Array, g: Array | None, H: Array | None, kind: str) -> tuple[Array, Array | None, Array | None]:
    """A bump ``b(q)`` of the squared distance and its chain-ruled derivatives.

    :param q: squared distances ``[...]``.
    :param g: their gradients ``[..., n]`` or ``None``.
    :param H: their Hessians ``[..., n, n]`` or ``None``.
    :param kind: ``"gauss"`` (``exp(-q / 2)``), ``"cauchy"`` (``1 / (1 + q)``) or ``"quartic"``
        (``1 / (1 + q^2)``, flat-topped with heavy tails).
    :return: ``b``, and with ``g``/``H`` the gradient and Hessian of ``b``.
    :raises ValueError: on an unknown kind.
    """
    if kind == "gauss":
        b = np.exp(-0.5 * q)
        db, ddb = -0.5 * b, 0.25 * b
    elif kind == "cauchy":
        b = 1.0 / (1.0 + q)
        db, ddb = -(b**2), 2.0 * b**3
    elif kind == "quartic":
        b = 1.0 / (1.0 + q**2)
        db = -2.0 * q * b**2
        ddb = -2.0 * b**2 + 8.0 * q**2 * b**3
    else:
        raise ValueError(f"unknown bump profile {kind!r}; available: 'gauss', 'cauchy', 'quartic'")
    if g is None or H is None:
        return b, None, None
    grad = db[..., None] * g
    hess = ddb[..., None, None] * g[..., :, None] * g[..., None, :] + db[..., None, None] * H
    return b, grad, hess


class _StateFeature(BaseFeature):
    """A feature block of the state only: subclasses give values, gradients and Hessians per state."""

    @abstractmethod
    def _per_state(self, X: Array, derivatives: bool) -> tuple[Array, Array | None, Array | None]:
        """Values ``[..., k]`` and (with ``derivatives``) gradients ``[..., k, 6]``, Hessians ``[..., k, 6, 6]``."""

    def value(self, X: Array, U: Array) -> Array:
        """Values, batched: ``X[..., T + 1, 6], U[..., T, 2] -> [..., T + 1, k]``.

        :param X: states.
        :param U: actions (unused).
        :return: values.
        """
        Xa, _ = _check_states(X, U, batched=True)
        return self._per_state(Xa, False)[0]

    def evaluate(self, X: Array, U: Array) -> FeatureDerivatives:
        """Values and exact state derivatives along ``X[T + 1, 6]``, ``U[T, 2]``.

        :param X: states.
        :param U: actions (unused).
        :return: the derivative block.
        """
        Xa, Ua = _check_states(X, U, batched=False)
        out = _zeros(Ua.shape[0], self.size)
        f, g, H = self._per_state(Xa, True)
        assert g is not None and H is not None
        out.f[:] = f
        out.fx[:] = g
        out.fxx[:] = H
        return out


class SpeedFeatures(_StateFeature):
    """``s = (v - v_ref) / v_scale`` and ``s^2``.

    :param v_ref: reference speed [m/s] (default 30).
    :param v_scale: speed scale [m/s] (default 10, positive).
    :raises ValueError: on a non-positive scale.
    """

    def __init__(self, v_ref: float = 30.0, v_scale: float = 10.0) -> None:
        if not (np.isfinite(v_ref) and np.isfinite(v_scale) and v_scale > 0.0):
            raise ValueError(f"need a finite v_ref and a positive v_scale, got {v_ref}, {v_scale}")
        self.v_ref, self.v_scale = float(v_ref), float(v_scale)

    @property
    def size(self) -> int:
        """2."""
        return 2

    @property
    def labels(self) -> tuple[str, ...]:
        """Speed and squared speed."""
        return ("speed", "speed^2")

    def _per_state(self, X: Array, derivatives: bool) -> tuple[Array, Array | None, Array | None]:
        s = (X[..., V] - self.v_ref) / self.v_scale
        f = np.stack([s, s**2], axis=-1)
        if not derivatives:
            return f, None, None
        g = np.zeros(f.shape + (6,))
        H = np.zeros(f.shape + (6, 6))
        g[..., 0, V] = 1.0 / self.v_scale
        g[..., 1, V] = 2.0 * s / self.v_scale
        H[..., 1, V, V] = 2.0 / self.v_scale**2
        return f, g, H

    def __repr__(self) -> str:
        return f"SpeedFeatures(v_ref={self.v_ref:g}, v_scale={self.v_scale:g})"


class LaneDeviation(_StateFeature):
    """``(1 - cos(2 pi py / W)) / 2``: zero on lane centres (``py = i W``), one on lane lines.

    :param lane_width: ``W`` [m] (positive).
    :raises ValueError: on a non-positive width.
    """

    def __init__(self, lane_width: float = 4.0) -> None:
        if not (np.isfinite(lane_width) and lane_width > 0.0):
            raise ValueError(f"lane_width must be positive, got {lane_width}")
        self.lane_width = float(lane_width)

    @property
    def size(self) -> int:
        """1."""
        return 1

    @property
    def labels(self) -> tuple[str, ...]:
        """The lane deviation."""
        return ("lane deviation",)

    def _per_state(self, X: Array, derivatives: bool) -> tuple[Array, Array | None, Array | None]:
        k = 2.0 * np.pi / self.lane_width
        phase = k * X[..., PY]
        f = (0.5 * (1.0 - np.cos(phase)))[..., None]
        if not derivatives:
            return f, None, None
        g = np.zeros(f.shape + (6,))
        H = np.zeros(f.shape + (6, 6))
        g[..., 0, PY] = 0.5 * k * np.sin(phase)
        H[..., 0, PY, PY] = 0.5 * k**2 * np.cos(phase)
        return f, g, H

    def __repr__(self) -> str:
        return f"LaneDeviation(lane_width={self.lane_width:g})"


class OffRoad(_StateFeature):
    """``((py - y_max)_+ / W)^2 + ((y_min - py)_+ / W)^2`` beyond the outer lane centres (C1).

    :param y_min: centre of the first lane [m].
    :param y_max: centre of the last lane [m].
    :param lane_width: ``W`` [m].
    :raises ValueError: on ``y_min > y_max`` or a non-positive width.
    """

    def __init__(self, y_min: float, y_max: float, lane_width: float) -> None:
        if not (y_min <= y_max and lane_width > 0.0):
            raise ValueError(f"need y_min <= y_max and lane_width > 0, got {y_min}, {y_max}, {lane_width}")
        self.y_min, self.y_max, self.lane_width = float(y_min), float(y_max), float(lane_width)

    @property
    def size(self) -> int:
        """1."""
        return 1

    @property
    def labels(self) -> tuple[str, ...]:
        """Off road."""
        return ("off road",)

    def _per_state(self, X: Array, derivatives: bool) -> tuple[Array, Array | None, Array | None]:
        W = self.lane_width
        hi = np.maximum(X[..., PY] - self.y_max, 0.0) / W
        lo = np.maximum(self.y_min - X[..., PY], 0.0) / W
        f = (hi**2 + lo**2)[..., None]
        if not derivatives:
            return f, None, None
        g = np.zeros(f.shape + (6,))
        H = np.zeros(f.shape + (6, 6))
        g[..., 0, PY] = 2.0 * (hi - lo) / W
        H[..., 0, PY, PY] = 2.0 * ((hi > 0.0) | (lo > 0.0)) / W**2
        return f, g, H

    def __repr__(self) -> str:
        return f"OffRoad(y_min={self.y_min:g}, y_max={self.y_max:g})"


class HeadingSquared(_StateFeature):
    """``theta^2`` [rad^2]: the heading relative to the road's direction.

    Without it a linear cost can price how sharply a lane change is taken only through the lane deviation and
    ``steer^2``. (On the driving experiment's demos the learned weights of this feature came out small or
    negative, not the hidden costs' ``+4 theta^2``: heading, lateral velocity and lane deviation are nearly
    collinear along a lane change; benchmarks/results/ioc/driving/README.md.)
    """

    @property
    def size(self) -> int:
        """1."""
        return 1

    @property
    def labels(self) -> tuple[str, ...]:
        """The squared heading."""
        return ("heading^2",)

    def _per_state(self, X: Array, derivatives: bool) -> tuple[Array, Array | None, Array | None]:
        f = (X[..., THETA] ** 2)[..., None]
        if not derivatives:
            return f, None, None
        g = np.zeros(f.shape + (6,))
        H = np.zeros(f.shape + (6, 6))
        g[..., 0, THETA] = 2.0 * X[..., THETA]
        H[..., 0, THETA, THETA] = 2.0
        return f, g, H

    def __repr__(self) -> str:
        return "HeadingSquared()"


L = CAR_LENGTH
DEFAULT_ZONES: tuple[Zone, ...] = (
    Zone("car", 0.0, 0.0, 3.0, 1.2),
    Zone("behind", -2.0 * L, 0.0, 4.0, 1.2),
    Zone("front", 2.0 * L, 0.0, 4.0, 1.2),
    Zone("far behind", -5.0 * L, 0.0, 8.0, 1.5),
    Zone("far front", 5.0 * L, 0.0, 8.0, 1.5),
    Zone("side", 0.0, 4.0, 6.0, 1.2, mirror=True),
    Zone("broad behind", -6.0 * L, 0.0, 20.0, 1.5),
    Zone("broad front", 6.0 * L, 0.0, 20.0, 1.5),
)
"""Default zones of :class:`CarGaussians` (car length ``L = 5`` m, lane width 4 m): the car itself, two car
lengths behind and in front, five car lengths behind and in front (wider), the neighbouring lanes, and broad
zones (20 m standard deviation) six car lengths behind and in front.

The broad zones are what lets a cost prefer staying behind a car to passing it, a choice between paths far
apart that the narrow zones cannot express: without them the linear IOC of the tailgater's 16 training demos,
planned from those demos' own starts, spends 14.8 s in front of cars against the demos' 8.4 s; with them 7.6 s
(benchmarks/results/ioc/driving/README.md)."""


class CarGaussians(_StateFeature):
    """Gaussian zones around every other car, each zone summed over the cars (module docstring).

    ``f_z(x) = sum_j exp(-q_jz / 2)`` with ``q_jz`` of :func:`car_zone_q` (``ax``, ``ay`` are standard
    deviations); mirrored zones add both sides.

    :param scenario: the traffic.
    :param zones: the zones (default :data:`DEFAULT_ZONES`, scaled laterally to the scenario's lane width).
    :raises ValueError: without zones or with a non-positive axis.
    """

    def __init__(self, scenario: Scenario, zones: Sequence[Zone] | None = None) -> None:
        if zones is None:
            scale = scenario.lane_width / 4.0
            zones = [Zone(z.name, z.dx, z.dy * scale, z.ax, z.ay * scale, z.mirror) for z in DEFAULT_ZONES]
        if len(zones) == 0:
            raise ValueError("CarGaussians needs at least one zone")
        for z in zones:
            if not (z.ax > 0.0 and z.ay > 0.0):
                raise ValueError(f"zone {z.name!r} needs positive axes, got {z.ax}, {z.ay}")
        self.scenario = scenario
        self.zones = tuple(zones)

    @property
    def size(self) -> int:
        """One feature per zone."""
        return len(self.zones)

    @property
    def labels(self) -> tuple[str, ...]:
        """The zone names."""
        return tuple(z.name for z in self.zones)

    def _per_state(self, X: Array, derivatives: bool) -> tuple[Array, Array | None, Array | None]:
        batch = X.shape[:-1]
        f = np.zeros(batch + (self.size,))
        g = np.zeros(batch + (self.size, 6)) if derivatives else None
        H = np.zeros(batch + (self.size, 6, 6)) if derivatives else None
        if self.scenario.num_cars == 0:
            return f, g, H
        ii = _ZONE_IDX
        for k, z in enumerate(self.zones):
            for dy in (z.dy, -z.dy) if z.mirror else (z.dy,):
                q, qg, qH = car_zone_q(X, self.scenario, z.dx, dy, z.ax, z.ay, derivatives)
                b, bg, bH = profile_of_q(q, qg, qH, "gauss")
                f[..., k] += np.sum(b, axis=-1)
                if g is not None and H is not None and bg is not None and bH is not None:
                    g[..., k, ii] += np.sum(bg, axis=-2)
                    H[..., k, ii[:, None], ii[None, :]] += np.sum(bH, axis=-3)
        return f, g, H

    def __repr__(self) -> str:
        return f"CarGaussians(cars={self.scenario.num_cars}, zones={[z.name for z in self.zones]})"


def driving_state_features(scenario: Scenario, v_ref: float = 30.0, v_scale: float = 10.0) -> list[Feature]:
    """The state features of §4.6.4 (the GP's inputs): speed, lane deviation, off road, car zones, and the
    squared heading.

    :param scenario: the traffic and road.
    :param v_ref: reference speed of :class:`SpeedFeatures` [m/s].
    :param v_scale: its scale [m/s].
    :return: the feature blocks (``2 + 1 + 1 + 8 + 1 = 13`` scalar features with the default zones).
    """
    centers = scenario.lane_centers
    return [
        SpeedFeatures(v_ref, v_scale),
        LaneDeviation(scenario.lane_width),
        OffRoad(float(centers[0]), float(centers[-1]), scenario.lane_width),
        CarGaussians(scenario),
        HeadingSquared(),
    ]


def driving_action_features() -> list[Feature]:
    """The action magnitudes ``gas^2`` and ``steer^2`` (linear in every cost model).

    :return: one :class:`~sb3_gps.ioc.ActionSquared` block of 2 features.
    """
    return [ActionSquared(per_dimension=True, nu=2)]
