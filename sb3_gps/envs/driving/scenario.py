"""Highway scenarios: a straight multi-lane road and other cars that move as fixed functions of time.

Coordinates follow highway-env's straight road (``RoadNetwork.straight_road_network``): ``x`` [m] along
the road, ``y`` [m] across it with lane ``i``'s centre at ``y = i * lane_width`` (lane 0 at the top of the
rendered image), headings [rad] measured from the ``+x`` axis towards ``+y``.

Every other car drives at a constant speed along its lane; it may make scripted lane changes, each a
smooth (quintic smoothstep, C2) lateral move of one or more lanes over ``duration`` seconds. Its centre is
therefore a C2 function ``c(t)`` of time with exact first and second derivatives
(:meth:`Scenario.car_states`), which the time-dependent features and costs differentiate through.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.dynamics.base import Array

CAR_LENGTH = 5.0
"""Length of every car [m] (highway-env's ``Vehicle.LENGTH``)."""
CAR_WIDTH = 2.0
"""Width of every car [m] (highway-env's ``Vehicle.WIDTH``)."""


@dataclass(frozen=True)
class LaneChange:
    """A scripted lane change of another car.

    :param start: time the move starts [s].
    :param target_lane: lane index the car ends in.
    :param duration: duration of the lateral move [s] (positive).
    """

    start: float
    target_lane: int
    duration: float = 3.0


@dataclass(frozen=True)
class CarSpec:
    """One other car: lane, position at ``t = 0`` and constant speed, optionally lane changes.

    :param lane: lane index at ``t = 0``.
    :param x0: position along the road at ``t = 0`` [m].
    :param speed: constant speed [m/s] (non-negative).
    :param lane_changes: scripted lane changes, in time order and not overlapping.
    """

    lane: int
    x0: float
    speed: float
    lane_changes: tuple[LaneChange, ...] = ()


def _smoothstep(s: Array) -> tuple[Array, Array, Array]:
    """Quintic smoothstep ``6 s^5 - 15 s^4 + 10 s^3`` on ``[0, 1]`` (clamped), with two derivatives in ``s``."""
    inside = (s > 0.0) & (s < 1.0)
    sc = np.clip(s, 0.0, 1.0)
    h = sc**3 * (10.0 - 15.0 * sc + 6.0 * sc**2)
    dh = np.where(inside, 30.0 * sc**2 * (1.0 - sc) ** 2, 0.0)
    ddh = np.where(inside, 60.0 * sc * (1.0 - sc) * (1.0 - 2.0 * sc), 0.0)
    return h, dh, ddh


@dataclass(frozen=True)
class Scenario:
    """A straight highway and its traffic (module docstring).

    :param n_lanes: number of lanes (at least 1).
    :param lane_width: lane width [m] (positive).
    :param cars: the other cars.
    :param seed: the seed the scenario was drawn from, if any (informational).
    :raises ValueError: on bad sizes, lanes out of range, non-finite numbers, badly ordered lane changes, or
        cars that overlap at ``t = 0``.
    """

    n_lanes: int = 3
    lane_width: float = 4.0
    cars: tuple[CarSpec, ...] = field(default_factory=tuple)
    seed: int | None = None

    def __post_init__(self) -> None:
        if int(self.n_lanes) < 1:
            raise ValueError(f"n_lanes must be >= 1, got {self.n_lanes}")
        if not (np.isfinite(self.lane_width) and self.lane_width > 0.0):
            raise ValueError(f"lane_width must be positive and finite, got {self.lane_width}")
        for j, car in enumerate(self.cars):
            if not 0 <= car.lane < self.n_lanes:
                raise ValueError(f"car {j}: lane {car.lane} outside 0..{self.n_lanes - 1}")
            if not (np.isfinite(car.x0) and np.isfinite(car.speed) and car.speed >= 0.0):
                raise ValueError(f"car {j}: x0 and speed must be finite, speed >= 0; got {car.x0}, {car.speed}")
            end = -np.inf
            for change in car.lane_changes:
                if not 0 <= change.target_lane < self.n_lanes:
                    raise ValueError(f"car {j}: lane change to lane {change.target_lane} outside 0..{self.n_lanes - 1}")
                if not (np.isfinite(change.start) and np.isfinite(change.duration) and change.duration > 0.0):
                    raise ValueError(f"car {j}: lane change needs a finite start and a positive duration")
                if change.start < end:
                    raise ValueError(f"car {j}: lane changes must be in time order and must not overlap")
                end = change.start + change.duration
        overlaps = self.overlapping_pairs(0.0)
        if overlaps:
            raise ValueError(
                f"cars overlap at t = 0: pairs {overlaps} (car length {CAR_LENGTH} m, width {CAR_WIDTH} m)"
            )

    # ------------------------------------------------------------------ geometry
    @property
    def lane_centers(self) -> Array:
        """Lateral positions of the lane centres ``[n_lanes]`` [m]."""
        return self.lane_width * np.arange(self.n_lanes, dtype=np.float64)

    @property
    def road_edges(self) -> tuple[float, float]:
        """Lateral positions of the road's two edges [m]."""
        return -0.5 * self.lane_width, (self.n_lanes - 0.5) * self.lane_width

    @property
    def num_cars(self) -> int:
        """Number of other cars."""
        return len(self.cars)

    def car_states(self, t: ArrayLike) -> tuple[Array, Array, Array]:
        """Centres of all cars at times ``t`` with their first and second time derivatives.

        :param t: times ``[...]`` [s].
        :return: positions, velocities and accelerations, each ``[..., m, 2]`` (``m`` cars; ``[..., 0, 2]``
            without cars).
        """
        ta = np.asarray(t, dtype=np.float64)
        m = self.num_cars
        pos = np.zeros(ta.shape + (m, 2))
        vel = np.zeros_like(pos)
        acc = np.zeros_like(pos)
        w = self.lane_width
        for j, car in enumerate(self.cars):
            pos[..., j, 0] = car.x0 + car.speed * ta
            vel[..., j, 0] = car.speed
            y = np.full(ta.shape, car.lane * w)
            dy = np.zeros(ta.shape)
            ddy = np.zeros(ta.shape)
            lane = car.lane
            for change in car.lane_changes:
                h, dh, ddh = _smoothstep((ta - change.start) / change.duration)
                shift = (change.target_lane - lane) * w
                y = y + shift * h
                dy = dy + shift * dh / change.duration
                ddy = ddy + shift * ddh / change.duration**2
                lane = change.target_lane
            pos[..., j, 1] = y
            vel[..., j, 1] = dy
            acc[..., j, 1] = ddy
        return pos, vel, acc

    def car_positions(self, t: ArrayLike) -> Array:
        """Centres of all cars at times ``t``: ``[..., m, 2]``.

        :param t: times ``[...]`` [s].
        :return: positions.
        """
        return self.car_states(t)[0]

    def car_headings(self, t: ArrayLike) -> Array:
        """Headings of all cars at times ``t`` (from their velocity): ``[..., m]``.

        :param t: times ``[...]`` [s].
        :return: headings [rad].
        """
        _, vel, _ = self.car_states(t)
        return np.arctan2(vel[..., 1], np.maximum(vel[..., 0], 1e-9))

    def overlapping_pairs(self, t: float) -> list[tuple[int, int]]:
        """Pairs of cars whose bounding boxes (length x width) overlap at time ``t``.

        :param t: time [s].
        :return: the pairs ``(i, j)``, ``i < j``.
        """
        if self.num_cars < 2:
            return []
        p = self.car_positions(t)
        d = np.abs(p[:, None, :] - p[None, :, :])
        hit = (d[..., 0] < CAR_LENGTH) & (d[..., 1] < CAR_WIDTH)
        i, j = np.nonzero(np.triu(hit, k=1))
        return [(int(a), int(b)) for a, b in zip(i, j, strict=True)]

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_seed(
        cls,
        seed: int,
        n_lanes: int = 3,
        lane_width: float = 4.0,
        n_cars: int = 14,
        x_range: tuple[float, float] = (-40.0, 420.0),
        speed_range: tuple[float, float] = (24.0, 31.0),
        lane_change_prob: float = 0.0,
        horizon: float = 13.0,
    ) -> Scenario:
        """Random traffic: cars spread over ``x_range`` (at least 3 car lengths apart within a lane).

        :param seed: the random seed.
        :param n_lanes: number of lanes.
        :param lane_width: lane width [m].
        :param n_cars: number of other cars.
        :param x_range: range of the cars' positions at ``t = 0`` [m].
        :param speed_range: range of their constant speeds [m/s].
        :param lane_change_prob: probability that a car makes one lane change (to a neighbouring lane, at a
            time within ``[0, horizon - 3]``); a change that would bring it within two car lengths of another
            car of its target lane during the episode is dropped.
        :param horizon: the episode length the lane changes are checked over [s].
        :return: the scenario.
        :raises ValueError: if the cars do not fit into ``x_range`` or a parameter is out of range.
        """
        if n_cars < 0 or x_range[1] <= x_range[0] or speed_range[1] < speed_range[0] or speed_range[0] < 0.0:
            raise ValueError(f"bad traffic parameters: n_cars={n_cars}, x_range={x_range}, speed_range={speed_range}")
        rng = np.random.default_rng(seed)
        gap = 3.0 * CAR_LENGTH
        cars: list[CarSpec] = []
        per_lane: dict[int, list[float]] = {i: [] for i in range(n_lanes)}
        for _ in range(n_cars):
            for _attempt in range(200):
                lane = int(rng.integers(n_lanes))
                x0 = float(rng.uniform(*x_range))
                if all(abs(x0 - other) >= gap for other in per_lane[lane]):
                    break
            else:
                raise ValueError(f"cannot place {n_cars} cars {gap} m apart in {n_lanes} lanes over {x_range}")
            per_lane[lane].append(x0)
            speed = float(rng.uniform(*speed_range))
            cars.append(CarSpec(lane, x0, speed))
        # Cars of one lane must not run into each other within the horizon: the follower takes the leader's
        # speed if it would close the gap to under two car lengths.
        cars.sort(key=lambda c: (c.lane, c.x0))
        for i in range(len(cars) - 1, 0, -1):
            lead, fol = cars[i], cars[i - 1]
            if lead.lane == fol.lane:
                closing = (fol.speed - lead.speed) * horizon
                if lead.x0 - fol.x0 - closing < 2.0 * CAR_LENGTH:
                    cars[i - 1] = CarSpec(fol.lane, fol.x0, min(fol.speed, lead.speed))
        if lane_change_prob > 0.0:
            probe = cls(n_lanes, lane_width, tuple(cars), seed)
            times = np.linspace(0.0, horizon, int(horizon * 10) + 1)
            for j, car in enumerate(list(cars)):
                if rng.uniform() >= lane_change_prob:
                    continue
                targets = [ln for ln in (car.lane - 1, car.lane + 1) if 0 <= ln < n_lanes]
                change = LaneChange(float(rng.uniform(0.0, max(horizon - 3.0, 0.0))), int(rng.choice(targets)))
                trial = list(probe.cars)
                trial[j] = CarSpec(car.lane, car.x0, car.speed, (change,))
                candidate = cls(n_lanes, lane_width, tuple(trial), seed)
                if _min_clearance(candidate, times) >= 2.0 * CAR_LENGTH:
                    probe = candidate
            cars = list(probe.cars)
        return cls(n_lanes, lane_width, tuple(cars), seed)

    def to_json(self) -> str:
        """The scenario as a JSON string (for demo files).

        :return: JSON text.
        """
        return json.dumps(asdict(self))

    @classmethod
    def from_spec(cls, spec: dict[str, Any] | str) -> Scenario:
        """A scenario from a dict or JSON string as written by :meth:`to_json`.

        :param spec: ``{"n_lanes", "lane_width", "cars": [{"lane", "x0", "speed", "lane_changes": [...]}],
            "seed"}`` (missing keys take the defaults).
        :return: the scenario.
        :raises ValueError: on a malformed spec (or any check of the constructor).
        """
        data = json.loads(spec) if isinstance(spec, str) else dict(spec)
        try:
            cars = tuple(
                CarSpec(
                    int(c["lane"]),
                    float(c["x0"]),
                    float(c["speed"]),
                    tuple(
                        LaneChange(float(lc["start"]), int(lc["target_lane"]), float(lc.get("duration", 3.0)))
                        for lc in c.get("lane_changes", ())
                    ),
                )
                for c in data.get("cars", ())
            )
            seed = data.get("seed")
            return cls(
                int(data.get("n_lanes", 3)),
                float(data.get("lane_width", 4.0)),
                cars,
                None if seed is None else int(seed),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed scenario spec: {exc!r}") from exc


def _min_clearance(scenario: Scenario, times: ArrayLike) -> float:
    """Smallest longitudinal centre distance between two cars less than a car width apart laterally.

    :param scenario: the scenario.
    :param times: the times to check [s].
    :return: the distance [m] (``inf`` if no two cars ever share a lane).
    """
    p = scenario.car_positions(np.asarray(times))  # [n, m, 2]
    d = np.abs(p[:, :, None, :] - p[:, None, :, :])
    m = p.shape[1]
    mask = (d[..., 1] < CAR_WIDTH) & ~np.eye(m, dtype=bool)[None]
    return float(np.min(d[..., 0][mask])) if np.any(mask) else float("inf")
