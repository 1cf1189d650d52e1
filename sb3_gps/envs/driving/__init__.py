"""Continuous highway driving for local IOC (thesis §4.6.4): ``sb3_gps/Driving-v0``.

* :mod:`~sb3_gps.envs.driving.scenario`: the straight multi-lane road and the other cars' fixed schedules.
* :mod:`~sb3_gps.envs.driving.dynamics`: the ego car (6 states, 2 actions) with analytic Jacobians.
* :mod:`~sb3_gps.envs.driving.features`: the IOC features (speed, lane deviation, off road, Gaussians
  around the other cars; actions).
* :mod:`~sb3_gps.envs.driving.styles`: hidden-cost synthetic drivers (aggressive, evasive, tailgater).
* :mod:`~sb3_gps.envs.driving.demos`: demo files (``.npz``) and imitation-style trajectories.
* :mod:`~sb3_gps.envs.driving.evaluation`: the Table 4.1 statistics and the style check.
* :mod:`~sb3_gps.envs.driving.env`: the Gymnasium env; :mod:`~sb3_gps.envs.driving.record`: keyboard
  recording (``python -m sb3_gps.envs.driving record``).
"""

from sb3_gps.envs.driving.demos import DemoFileError, DrivingDemos, TrajectoryLike
from sb3_gps.envs.driving.dynamics import DrivingDynamics
from sb3_gps.envs.driving.env import DrivingEnv
from sb3_gps.envs.driving.evaluation import (
    PathStats,
    classify_style,
    path_stats,
    tolerance_ratios,
    within_tolerance,
)
from sb3_gps.envs.driving.features import (
    CarGaussians,
    HeadingSquared,
    LaneDeviation,
    OffRoad,
    SpeedFeatures,
    Zone,
    driving_action_features,
    driving_state_features,
)
from sb3_gps.envs.driving.scenario import CAR_LENGTH, CAR_WIDTH, CarSpec, LaneChange, Scenario
from sb3_gps.envs.driving.styles import (
    STYLES,
    PathSearch,
    PlannedPath,
    StyleCost,
    StyleDemonstrator,
    check_style,
    heuristic_inits,
    plan_path,
    sample_initial_states,
)

__all__ = [
    "CAR_LENGTH",
    "CAR_WIDTH",
    "STYLES",
    "CarGaussians",
    "CarSpec",
    "DemoFileError",
    "DrivingDemos",
    "DrivingDynamics",
    "DrivingEnv",
    "LaneChange",
    "LaneDeviation",
    "HeadingSquared",
    "OffRoad",
    "PathSearch",
    "PathStats",
    "PlannedPath",
    "Scenario",
    "SpeedFeatures",
    "StyleCost",
    "StyleDemonstrator",
    "TrajectoryLike",
    "Zone",
    "check_style",
    "classify_style",
    "driving_action_features",
    "driving_state_features",
    "heuristic_inits",
    "path_stats",
    "plan_path",
    "sample_initial_states",
    "tolerance_ratios",
    "within_tolerance",
]
