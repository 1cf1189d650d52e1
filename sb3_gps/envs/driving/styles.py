"""Synthetic drivers standing in for the thesis' human demonstrations (§4.6.4), and the planner they share.

Each style has a *hidden* cost (:class:`StyleCost`) that is deliberately **not** a weighting of the learner's
features (:mod:`sb3_gps.envs.driving.features`):

* the speed term is a pseudo-Huber function ``sigma^2 (sqrt(1 + ((v - v*) / sigma)^2) - 1)`` (linear tails,
  its own curvature), not a quadratic;
* lane keeping is a pseudo-Huber of the distance to the nearest lane centre (the learner has a cosine of
  it), plus a heading penalty ``theta^2`` (the one term the learner's
  :class:`~sb3_gps.envs.driving.features.HeadingSquared` matches exactly);
* leaving the road costs a cubic, not a quadratic;
* the gas pedal also costs a quartic (the learner only has squared actions);
* the car-proximity terms are Cauchy (``1 / (1 + q)``) or flat-topped quartic (``1 / (1 + q^2)``) bumps of
  other sizes and offsets than the learner's Gaussians.

The styles:

* ``aggressive``: fast (158 km/h), rewarded for being just in front of another car (cutting in), with a
  collision penalty;
* ``evasive``: fast (150 km/h) with a wide repulsive zone around every car (keeps clearance);
* ``tailgater``: attracted to the spot a car length behind other cars, with a weak speed preference.

:class:`StyleDemonstrator` optimizes the hidden cost with iLQG (best of the cost-free initializations of
:func:`heuristic_inits`, searched as :class:`PathSearch` says) and then drives the optimized path's feedback
controller with small Gaussian action noise, so examples are locally optimal and a little suboptimal, as a
person's are.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.costs.base import Array, BaseCost, Cost, CostDerivatives, check_trajectory
from sb3_gps.envs.driving.dynamics import GAS, OMEGA, PY, STEER, THETA, TIME, DrivingDynamics, V
from sb3_gps.envs.driving.features import _ZONE_IDX, car_zone_q, profile_of_q
from sb3_gps.envs.driving.scenario import CAR_LENGTH, Scenario
from sb3_gps.trajopt.ilqg import ILQG

logger = logging.getLogger(__name__)

STYLES = ("aggressive", "evasive", "tailgater")
"""The three driving styles of Table 4.1."""


@dataclass(frozen=True)
class HiddenZone:
    """A proximity term ``weight * sum_j b((q_j))`` of a hidden style cost.

    :param dx: longitudinal offset from the other car's centre [m].
    :param dy: lateral offset [m].
    :param ax: longitudinal axis [m].
    :param ay: lateral axis [m].
    :param weight: weight (negative: attractive).
    :param profile: ``"cauchy"`` or ``"quartic"`` (:func:`~sb3_gps.envs.driving.features.profile_of_q`).
    """

    dx: float
    dy: float
    ax: float
    ay: float
    weight: float
    profile: str = "cauchy"


@dataclass(frozen=True)
class StyleParams:
    """The constants of a hidden style cost (module docstring).

    :param v_target: preferred speed [m/s].
    :param v_sigma: speed scale of the pseudo-Huber [m/s].
    :param w_speed: weight of the speed term.
    :param w_lane: weight of the lane term.
    :param lane_delta: scale of the lane pseudo-Huber [m].
    :param w_heading: weight of ``theta^2``.
    :param w_offroad: weight of the cubic off-road term.
    :param w_gas: weight of ``gas^2``.
    :param w_steer: weight of ``steer^2``.
    :param w_gas4: weight of ``gas^4`` (a person's reluctance to floor the pedals; keeps optima inside the
        action limits).
    :param zones: the proximity terms.
    """

    v_target: float
    v_sigma: float
    w_speed: float
    w_lane: float
    lane_delta: float
    w_heading: float
    w_offroad: float
    w_gas: float
    w_steer: float
    w_gas4: float = 2.0
    zones: tuple[HiddenZone, ...] = field(default_factory=tuple)


L = CAR_LENGTH
_COLLISION = HiddenZone(0.0, 0.0, 4.5, 1.6, 6.0, "quartic")
STYLE_PARAMS: dict[str, StyleParams] = {
    "aggressive": StyleParams(
        v_target=44.0,
        v_sigma=3.0,
        w_speed=0.5,
        w_lane=0.4,
        lane_delta=0.5,
        w_heading=4.0,
        w_offroad=20.0,
        w_gas=0.3,
        w_steer=0.4,
        zones=(_COLLISION, HiddenZone(1.6 * L, 0.0, 4.0, 1.5, -2.5, "cauchy")),
    ),
    "evasive": StyleParams(
        v_target=41.7,
        v_sigma=3.0,
        w_speed=0.5,
        w_lane=0.4,
        lane_delta=0.5,
        w_heading=4.0,
        w_offroad=20.0,
        w_gas=0.3,
        w_steer=0.4,
        zones=(_COLLISION, HiddenZone(0.0, 0.0, 16.0, 3.0, 2.5, "cauchy")),
    ),
    "tailgater": StyleParams(
        v_target=36.0,
        v_sigma=6.0,
        w_speed=0.15,
        w_lane=0.4,
        lane_delta=0.5,
        w_heading=4.0,
        w_offroad=20.0,
        w_gas=0.3,
        w_steer=0.4,
        zones=(
            _COLLISION,
            HiddenZone(-1.6 * L, 0.0, 3.5, 1.3, -3.0, "quartic"),
            HiddenZone(-6.0 * L, 0.0, 30.0, 1.6, -1.0, "cauchy"),
        ),
    ),
}
"""The hidden costs' constants per style."""


def check_style(style: str) -> str:
    """Validate a style name.

    :param style: the name.
    :return: it.
    :raises ValueError: if it is not one of :data:`STYLES`.
    """
    if style not in STYLE_PARAMS:
        raise ValueError(f"unknown driving style {style!r}; available: {', '.join(STYLES)}")
    return style


def _pseudo_huber(z: Array) -> tuple[Array, Array, Array]:
    """``sqrt(1 + z^2) - 1`` with its first and second derivatives."""
    r = np.sqrt(1.0 + z**2)
    return r - 1.0, z / r, 1.0 / r**3


class StyleCost(BaseCost):
    """A hidden style cost (module docstring), with exact derivatives.

    :param style: one of :data:`STYLES`, or ``None`` with ``params``.
    :param scenario: the traffic and road.
    :param params: explicit constants (override ``style``).
    :raises ValueError: on an unknown style or neither a style nor params.
    """

    def __init__(self, style: str | None, scenario: Scenario, params: StyleParams | None = None) -> None:
        if params is None:
            if style is None:
                raise ValueError("StyleCost needs a style or params")
            params = STYLE_PARAMS[check_style(style)]
        self.style = style
        self.params = params
        self.scenario = scenario

    def _state_terms(self, X: Array, derivatives: bool) -> tuple[Array, Array | None, Array | None]:
        """State part per state: values ``[...]``, gradients ``[..., 6]``, Hessians ``[..., 6, 6]``."""
        p, sc = self.params, self.scenario
        W = sc.lane_width
        zs = (X[..., V] - p.v_target) / p.v_sigma
        rs, drs, ddrs = _pseudo_huber(zs)
        y = X[..., PY]
        d = y - W * np.round(y / W)
        zl = d / p.lane_delta
        rl, drl, ddrl = _pseudo_huber(zl)
        y_min, y_max = float(sc.lane_centers[0]), float(sc.lane_centers[-1])
        hi = np.maximum(y - y_max, 0.0) / W
        lo = np.maximum(y_min - y, 0.0) / W
        th = X[..., THETA]
        ls = p.w_speed * p.v_sigma**2 * rs
        ll = p.w_lane * p.lane_delta**2 * rl
        lo_ = p.w_offroad * (hi**3 + lo**3)
        l = ls + ll + lo_ + p.w_heading * th**2
        g = np.zeros(X.shape[:-1] + (6,)) if derivatives else None
        H = np.zeros(X.shape[:-1] + (6, 6)) if derivatives else None
        if g is not None and H is not None:
            g[..., V] = p.w_speed * p.v_sigma * drs
            H[..., V, V] = p.w_speed * ddrs
            g[..., PY] = p.w_lane * p.lane_delta * drl + p.w_offroad * 3.0 * (hi**2 - lo**2) / W
            H[..., PY, PY] = p.w_lane * ddrl + p.w_offroad * 6.0 * (hi + lo) / W**2
            g[..., THETA] = 2.0 * p.w_heading * th
            H[..., THETA, THETA] = 2.0 * p.w_heading
        if sc.num_cars:
            ii = _ZONE_IDX
            for zone in p.zones:
                q, qg, qH = car_zone_q(X, sc, zone.dx, zone.dy, zone.ax, zone.ay, derivatives)
                b, bg, bH = profile_of_q(q, qg, qH, zone.profile)
                l = l + zone.weight * np.sum(b, axis=-1)
                if g is not None and H is not None and bg is not None and bH is not None:
                    g[..., ii] += zone.weight * np.sum(bg, axis=-2)
                    H[..., ii[:, None], ii[None, :]] += zone.weight * np.sum(bH, axis=-3)
        return l, g, H

    def value(self, X: Array, U: Array) -> Array:
        """Per-step cost, batched: ``[..., T + 1]`` (the final state has no action term).

        :param X: states ``[..., T + 1, 6]``.
        :param U: actions ``[..., T, 2]``.
        :return: per-step costs.
        """
        Xa, Ua = check_trajectory(X, U, nx=6, nu=2)
        l, _, _ = self._state_terms(Xa, False)
        p = self.params
        act = p.w_gas * Ua[..., GAS] ** 2 + p.w_gas4 * Ua[..., GAS] ** 4 + p.w_steer * Ua[..., STEER] ** 2
        batch = np.broadcast_shapes(l.shape[:-1], act.shape[:-1])
        out = np.array(np.broadcast_to(l, batch + l.shape[-1:]))
        out[..., :-1] += act
        return out

    def evaluate(self, X: Array, U: Array) -> CostDerivatives:
        """Values and exact derivatives along ``X[T + 1, 6]``, ``U[T, 2]``.

        :param X: states.
        :param U: actions.
        :return: the derivatives.
        """
        Xa, Ua = check_trajectory(X, U, nx=6, nu=2, batched=False)
        T = Ua.shape[0]
        l, g, H = self._state_terms(Xa, True)
        assert g is not None and H is not None
        wu = np.array([self.params.w_gas, self.params.w_steer])
        w4 = self.params.w_gas4
        gas = Ua[:, GAS]
        l = l.copy()
        l[:T] += Ua**2 @ wu + w4 * gas**4
        lu = 2.0 * Ua * wu
        lu[:, GAS] += 4.0 * w4 * gas**3
        luu = np.broadcast_to(2.0 * np.diag(wu), (T, 2, 2)).copy()
        luu[:, GAS, GAS] += 12.0 * w4 * gas**2
        return CostDerivatives(l=l, lx=g, lu=lu, lxx=H, luu=luu, lux=np.zeros((T, 2, 6)))

    def __repr__(self) -> str:
        return f"StyleCost({self.style!r}, cars={self.scenario.num_cars})"


# ---------------------------------------------------------------------------------------------- planning
def lane_tracking_controls(
    dynamics: DrivingDynamics, x0: Array, T: int, lane_y: float, v_target: float
) -> tuple[Array, Array]:
    """Rollout of a simple lane-and-speed tracking controller (an initialization for iLQG).

    :param dynamics: the ego dynamics.
    :param x0: initial state ``[6]``.
    :param T: number of steps.
    :param lane_y: lateral position to track [m].
    :param v_target: speed to track [m/s].
    :return: states ``[T + 1, 6]`` and actions ``[T, 2]``.
    """
    X = np.empty((T + 1, 6))
    U = np.empty((T, 2))
    X[0] = x0
    for t in range(T):
        x = X[t]
        heading_ref = np.clip(0.03 * (lane_y - x[PY]), -0.06, 0.06)
        yaw_ref = 1.5 * (heading_ref - x[THETA]) - 0.3 * x[OMEGA]
        U[t, STEER] = np.clip(yaw_ref / dynamics.steer_rate, -0.8, 0.8)
        U[t, GAS] = np.clip(0.3 * (v_target - x[V]), -0.8, 0.8)
        X[t + 1] = dynamics.step(x, U[t])
    return X, U


@dataclass(frozen=True)
class PathSearch:
    """How :func:`plan_path` searches for the best path: iLQG from every cost-free initialization.

    The discrete choices of a driving path (which lane, pass a car or follow it) are set by the basin iLQG
    starts in, so the search is multi-start. Tracking each lane at the initial speed alone misses basins
    that both the demonstrators and the learned costs prefer: on the seed-0 training starts, adding the
    speeds 4 m/s below and above found lower hidden costs on 4 of 16 tailgater and 8 of 16 aggressive
    paths, and higher on none, for 2.5 times the planning time. Screening all ten starts with 10 or 15
    iterations and refining only the cheapest few lost some of those basins (higher costs than the four starts
    on 6 and 1 of the 16 tailgater paths); screening with 25 saved little time.

    :param speed_offsets: offsets [m/s] of the tracked speed from the initial speed; each lane is tracked at
        each of them.
    :param max_iter: iLQG iteration limit per initialization.
    :raises ValueError: on an empty ``speed_offsets``, non-finite offsets, or ``max_iter`` below 1.
    """

    speed_offsets: tuple[float, ...] = (-4.0, 0.0, 4.0)
    max_iter: int = 100

    def __post_init__(self) -> None:
        if len(self.speed_offsets) == 0 or not np.all(np.isfinite(self.speed_offsets)):
            raise ValueError(f"speed_offsets must be a non-empty tuple of finite speeds, got {self.speed_offsets}")
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {self.max_iter}")


def heuristic_inits(
    dynamics: DrivingDynamics,
    scenario: Scenario,
    x0: Array,
    T: int,
    speed_offsets: Sequence[float],
) -> list[Array]:
    """iLQG initializations: zero actions, and tracking each lane at the initial speed plus each offset.

    They use no cost, so a learned cost and a hidden one are planned from the same initializations.

    :param dynamics: the ego dynamics.
    :param scenario: the road.
    :param x0: initial state ``[6]``.
    :param T: number of steps.
    :param speed_offsets: offsets [m/s] of the tracked speed from the initial one (speeds are kept >= 0).
    :return: action sequences ``[T, 2]``: zeros, then the lanes at the first offset, at the second, ...
    """
    inits = [np.zeros((T, 2))]
    for dv in speed_offsets:
        v_target = max(float(x0[V]) + float(dv), 0.0)
        for y in scenario.lane_centers:
            inits.append(lane_tracking_controls(dynamics, x0, T, float(y), v_target)[1])
    return inits


@dataclass
class PlannedPath:
    """A planned path.

    :param X: states ``[T + 1, 6]``.
    :param U: actions ``[T, 2]``.
    :param cost: its total cost under the planning cost.
    :param init: index of the winning initialization (in :func:`heuristic_inits`' order).
    """

    X: Array
    U: Array
    cost: float
    init: int


def plan_path(
    dynamics: DrivingDynamics,
    cost: Cost,
    scenario: Scenario,
    x0: ArrayLike,
    T: int,
    search: PathSearch | None = None,
) -> PlannedPath:
    """The best iLQG optimum of ``cost`` found by ``search`` (:class:`PathSearch`) from :func:`heuristic_inits`.

    :param dynamics: the ego dynamics.
    :param cost: the cost.
    :param scenario: the road (for the initializations).
    :param x0: initial state ``[6]``.
    :param T: number of steps.
    :param search: the search (default :class:`PathSearch` ``()``).
    :return: the best path.
    """
    s = PathSearch() if search is None else search
    x0a = np.asarray(x0, dtype=np.float64)
    opt = ILQG(dynamics, cost)
    best: PlannedPath | None = None
    for i, U0 in enumerate(heuristic_inits(dynamics, scenario, x0a, T, s.speed_offsets)):
        res = opt.solve(x0a, U0, max_iter=s.max_iter, compute_controller=False)
        if best is None or res.cost < best.cost:
            best = PlannedPath(res.X, res.U, float(res.cost), i)
    assert best is not None
    return best


class StyleDemonstrator:
    """A scripted driver of one style (module docstring).

    :param style: one of :data:`STYLES`.
    :param scenario: the traffic.
    :param dynamics: the ego dynamics (default :class:`DrivingDynamics`).
    :param noise_std: standard deviation of the action noise (normalized units, default 0.03).
    :param search: how its paths are planned (default :class:`PathSearch` ``()``, the learned costs' search too).
    :raises ValueError: on an unknown style or a negative noise level.
    """

    def __init__(
        self,
        style: str,
        scenario: Scenario,
        dynamics: DrivingDynamics | None = None,
        noise_std: float = 0.03,
        search: PathSearch | None = None,
    ) -> None:
        check_style(style)
        if not (np.isfinite(noise_std) and noise_std >= 0.0):
            raise ValueError(f"noise_std must be finite and >= 0, got {noise_std}")
        self.style = style
        self.scenario = scenario
        self.dynamics = DrivingDynamics() if dynamics is None else dynamics
        self.cost = StyleCost(style, scenario)
        self.noise_std = float(noise_std)
        self.search = PathSearch() if search is None else search

    def demonstrate(self, x0s: ArrayLike, T: int, rng: np.random.Generator) -> list[tuple[Array, Array]]:
        """One noisy, locally optimal demonstration per initial state.

        :param x0s: initial states ``[N, 6]``.
        :param T: steps per demonstration.
        :param rng: generator of the action noise.
        :return: ``(X[T + 1, 6], U[T, 2])`` per initial state.
        """
        X0 = np.atleast_2d(np.asarray(x0s, dtype=np.float64))
        opt = ILQG(self.dynamics, self.cost)
        out = []
        for x0 in X0:
            path = plan_path(self.dynamics, self.cost, self.scenario, x0, T, self.search)
            res = opt.solve(x0, path.U, max_iter=0, compute_controller=True)
            X = np.empty((T + 1, 6))
            U = np.empty((T, 2))
            X[0] = x0
            for t in range(T):
                if res.controller is not None:
                    u = res.controller.act(t, X[t])
                else:
                    u = path.U[t]
                u = np.clip(u + self.noise_std * rng.standard_normal(2), -1.0, 1.0)
                U[t] = u
                X[t + 1] = self.dynamics.step(X[t], u)
            logger.debug("%s demo from %s: init %d, cost %.4g", self.style, np.round(x0, 2), path.init, path.cost)
            out.append((X, U))
        return out


def sample_initial_states(scenario: Scenario, rng: np.random.Generator, n: int) -> Array:
    """Random ego starts at ``t = 0``: a lane (off-centre by up to 0.5 m), ``px`` in ``[0, 60]`` m clear of
    other cars, heading within 0.02 rad, speed 30 to 42 m/s, no yaw rate.

    :param scenario: the traffic.
    :param rng: the generator.
    :param n: number of states.
    :return: states ``[n, 6]``.
    """
    out = np.zeros((int(n), 6))
    cars = scenario.car_positions(0.0)
    for i in range(int(n)):
        for _ in range(1000):
            lane = int(rng.integers(scenario.n_lanes))
            x = np.array(
                [
                    rng.uniform(0.0, 60.0),
                    lane * scenario.lane_width + rng.uniform(-0.5, 0.5),
                    rng.uniform(-0.02, 0.02),
                    rng.uniform(30.0, 42.0),
                    0.0,
                    0.0,
                ]
            )
            if cars.shape[0] == 0 or np.all(
                (np.abs(cars[:, 0] - x[0]) > 3.0 * CAR_LENGTH) | (np.abs(cars[:, 1] - x[1]) > scenario.lane_width / 2)
            ):
                break
        out[i] = x
    out[:, TIME] = 0.0
    return out


def as_states(x0s: Sequence[ArrayLike]) -> Array:
    """Stack initial states into ``[N, 6]``.

    :param x0s: the states.
    :return: the array.
    """
    return np.asarray(x0s, dtype=np.float64).reshape(-1, 6)
