"""The Table 4.1 statistics of driving paths and the nearest-style check.

For a path (states ``X[T + 1, 6]``, ``T`` actions of ``dt`` seconds) the statistics are, as in thesis
§4.6.4 (after Abbeel & Ng, 2004):

* the average speed [km/h] over its ``T + 1`` states;
* the time [s] spent within two car lengths *behind* another car: steps ``t < T`` at which some car of the
  same lane (lateral centre distance under half a lane width) is ahead with a centre distance of at most
  three car lengths (a bumper gap of at most two car lengths);
* the time [s] spent within two car lengths *in front of* another car, likewise.

Times are summed over a set of paths (Table 4.1 reports totals over its sample paths); speeds are averaged.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from sb3_gps.dynamics.base import Array
from sb3_gps.envs.driving.dynamics import PX, PY, TIME, V
from sb3_gps.envs.driving.scenario import CAR_LENGTH, Scenario

MS_TO_KMH = 3.6


@dataclass(frozen=True)
class PathStats:
    """Table 4.1 statistics of a set of paths.

    :param speed_kmh: average speed [km/h].
    :param time_behind: total seconds within two car lengths behind another car.
    :param time_front: total seconds within two car lengths in front of another car.
    :param n_paths: number of paths.
    """

    speed_kmh: float
    time_behind: float
    time_front: float
    n_paths: int

    def as_dict(self) -> dict[str, float]:
        """The statistics as a dict.

        :return: ``{"speed_kmh", "time_behind", "time_front", "n_paths"}``.
        """
        return asdict(self)


def proximity_masks(X: Array, scenario: Scenario) -> tuple[Array, Array]:
    """Per state, whether the ego car is within two car lengths behind / in front of another car.

    :param X: states ``[..., 6]``.
    :param scenario: the traffic.
    :return: boolean ``behind[...]`` and ``front[...]``.
    """
    Xa = np.asarray(X, dtype=np.float64)
    if scenario.num_cars == 0:
        z = np.zeros(Xa.shape[:-1], dtype=bool)
        return z, z.copy()
    cars = scenario.car_positions(Xa[..., TIME])  # [..., m, 2]
    dx = cars[..., 0] - Xa[..., PX, None]
    same_lane = np.abs(cars[..., 1] - Xa[..., PY, None]) < 0.5 * scenario.lane_width
    near = 3.0 * CAR_LENGTH
    behind = np.any(same_lane & (dx > 0.0) & (dx <= near), axis=-1)
    front = np.any(same_lane & (dx <= 0.0) & (dx >= -near), axis=-1)
    return behind, front


def path_stats(paths: Sequence[tuple[Array, Array]], scenario: Scenario, dt: float) -> PathStats:
    """Table 4.1 statistics of a set of paths (module docstring).

    :param paths: ``(X[T + 1, 6], U[T, 2])`` pairs.
    :param scenario: the traffic.
    :param dt: time step [s].
    :return: the statistics.
    :raises ValueError: on an empty set.
    """
    if len(paths) == 0:
        raise ValueError("path_stats needs at least one path")
    speeds: list[float] = []
    behind_s, front_s = 0, 0
    for X, U in paths:
        Xa = np.asarray(X, dtype=np.float64)
        T = np.shape(U)[0]
        speeds.append(float(np.mean(Xa[:, V])))
        behind, front = proximity_masks(Xa[:T], scenario)
        behind_s += int(np.sum(behind))
        front_s += int(np.sum(front))
    # Step counts times dt, rounded so that 51 steps are 5.1 s and not 5.1000000000000005 s.
    return PathStats(float(np.mean(speeds)) * MS_TO_KMH, round(behind_s * dt, 9), round(front_s * dt, 9), len(paths))


# The tolerances: speed within 5 %; each time within 25 % or 1.5 s, whichever is larger.
SPEED_TOLERANCE = 0.05
TIME_TOLERANCE = 0.25
TIME_TOLERANCE_S = 1.5


def tolerance_ratios(learned: PathStats, reference: PathStats) -> dict[str, float]:
    """Each statistic's error as a fraction of its tolerance (the error is within tolerance where this is <= 1).

    :param learned: statistics of the learned paths.
    :param reference: statistics of the demonstrations they are compared with.
    :return: ``{"speed", "time_behind", "time_front"}`` -> ``|learned - reference| / tolerance``.
    """
    speed_tol = SPEED_TOLERANCE * abs(reference.speed_kmh)
    speed_err = abs(learned.speed_kmh - reference.speed_kmh)
    # A zero reference speed has a zero tolerance: only an exact match is within it.
    speed = speed_err / speed_tol if speed_tol > 0.0 else (0.0 if speed_err == 0.0 else float("inf"))

    def time_ratio(a: float, b: float) -> float:
        return abs(a - b) / max(TIME_TOLERANCE * abs(b), TIME_TOLERANCE_S)

    return {
        "speed": speed,
        "time_behind": time_ratio(learned.time_behind, reference.time_behind),
        "time_front": time_ratio(learned.time_front, reference.time_front),
    }


def within_tolerance(learned: PathStats, reference: PathStats) -> dict[str, bool]:
    """The issue's acceptance test per statistic.

    Speed within 5 %; each time within 25 % or 1.5 s, whichever is larger (with a 1e-9 relative slack for the
    rounding of step counts times ``dt``).

    :param learned: statistics of the learned paths.
    :param reference: statistics of the holdout demonstrations.
    :return: ``{"speed", "time_behind", "time_front"}`` -> passed.
    """
    return {k: r <= 1.0 + 1e-9 for k, r in tolerance_ratios(learned, reference).items()}


def classify_style(stats: PathStats, references: Mapping[str, PathStats]) -> str:
    """The style whose holdout statistics are nearest to ``stats``.

    Each statistic is divided by its spread over the reference styles (the range, or 1 if they agree), so
    speeds and times weigh alike.

    :param stats: statistics of the paths to classify.
    :param references: holdout statistics per style (at least one).
    :return: the nearest style.
    :raises ValueError: without references.
    """
    if not references:
        raise ValueError("classify_style needs at least one reference style")
    names = list(references)
    ref = np.array([[r.speed_kmh, r.time_behind, r.time_front] for r in references.values()])
    spread = ref.max(axis=0) - ref.min(axis=0)
    spread = np.where(spread > 0.0, spread, 1.0)
    v = np.array([stats.speed_kmh, stats.time_behind, stats.time_front])
    dist = np.sum(((ref - v) / spread) ** 2, axis=1)
    return names[int(np.argmin(dist))]
