"""Top-down rendering of driving scenes with highway-env's road and vehicle graphics.

Only highway-env's road network (:class:`highway_env.road.lane.StraightLane`), vehicles (as drawn
objects, never simulated) and its pygame viewer are used; the ego and the other cars are placed at the
positions this package computes. highway-env and pygame are imported lazily, on the first frame. Without
a display, set ``SDL_VIDEODRIVER=offscreen``.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from sb3_gps.dynamics.base import Array
from sb3_gps.envs.driving.dynamics import PX, PY, THETA, TIME, V
from sb3_gps.envs.driving.scenario import Scenario

EGO_COLOR = (50, 200, 0)
"""Colour of the ego car (highway-env's ego green)."""
OTHER_COLOR = (100, 200, 255)
"""Colour of the other cars (highway-env's blue)."""


class HighwayRenderer:
    """Renders ``(scenario, ego state)`` frames as RGB arrays through a headless highway-env viewer.

    :param scenario: the road and traffic.
    :param width: image width [px].
    :param height: image height [px] (default: the road's width plus margins).
    :param scaling: pixels per metre.
    :param road_length: length of the drawn road [m].
    """

    def __init__(
        self,
        scenario: Scenario,
        width: int = 600,
        height: int | None = None,
        scaling: float = 5.5,
        road_length: float = 5000.0,
    ) -> None:
        self.scenario = scenario
        self.width = int(width)
        lanes_px = scenario.n_lanes * scenario.lane_width * scaling
        self.height = int(height) if height is not None else int(lanes_px + 60)
        self.scaling = float(scaling)
        self.road_length = float(road_length)
        self._env: Any = None

    def _setup(self) -> None:
        """Create the headless highway-env viewer and replace its road by this scenario's lanes."""
        os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
        import gymnasium as gym
        import highway_env  # noqa: F401  (registers highway-v0)
        from highway_env.road.lane import LineType, StraightLane
        from highway_env.road.road import Road, RoadNetwork

        sc = self.scenario
        env: Any = gym.make(
            "highway-v0",
            render_mode="rgb_array",
            config={
                "lanes_count": sc.n_lanes,
                "vehicles_count": 0,
                "screen_width": self.width,
                "screen_height": self.height,
                "scaling": self.scaling,
                "centering_position": [0.3, 0.5],
                "offscreen_rendering": True,
            },
        ).unwrapped
        env.reset(seed=0)
        net = RoadNetwork()
        n = sc.n_lanes
        for i, y in enumerate(sc.lane_centers):
            lines = [
                LineType.CONTINUOUS_LINE if i == 0 else LineType.STRIPED,
                LineType.CONTINUOUS_LINE if i == n - 1 else LineType.NONE,
            ]
            lane = StraightLane([-200.0, y], [self.road_length, y], width=sc.lane_width, line_types=lines)
            net.add_lane("a", "b", lane)
        env.road = Road(network=net, np_random=env.np_random, record_history=False)
        self._env = env

    def frame(self, x: Array) -> Array:
        """One frame with the ego car at state ``x``, the other cars at time ``x[5]``.

        :param x: ego state ``[6]``.
        :return: RGB image ``[height, width, 3]`` (uint8).
        """
        if self._env is None:
            self._setup()
        from highway_env.vehicle.kinematics import Vehicle

        env = self._env
        road = env.road
        ego = Vehicle(road, [float(x[PX]), float(x[PY])], heading=float(x[THETA]), speed=float(x[V]))
        cars = self.scenario.car_positions(float(x[TIME]))
        headings = self.scenario.car_headings(float(x[TIME]))
        others = [
            Vehicle(road, [float(p[0]), float(p[1])], heading=float(h), speed=float(c.speed))
            for p, h, c in zip(cars, headings, self.scenario.cars, strict=True)
        ]
        ego.color = EGO_COLOR
        for car in others:
            car.color = OTHER_COLOR
        road.vehicles = [ego, *others]
        env.vehicle = ego
        img = env.render()
        return np.asarray(img, dtype=np.uint8)

    def close(self) -> None:
        """Close the viewer."""
        if self._env is not None:
            self._env.close()
            self._env = None
