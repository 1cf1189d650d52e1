"""Gymnasium envs of the thesis' §4.6 IOC experiments: planar navigation and the n-link robot arm.

``import sb3_gps`` (which importing this package runs first) registers ``sb3_gps/PlanarNavigation-v0`` and
``sb3_gps/RobotArm-v0`` (kwarg ``n_links`` in 2..8). Each env exposes its exact model through
``env.unwrapped.dynamics()``, its true cost through ``env.unwrapped.true_cost()`` and the thesis' IOC
feature sets through ``env.unwrapped.ioc_features(kind)``. :class:`StateGrid` and :func:`action_grid`, the
discretization of the baselines, live in :mod:`sb3_gps.ioc.grid` and are re-exported here.
"""

from sb3_gps.envs.arm import ArmDynamics, PlanarArmKinematics, RobotArmEnv
from sb3_gps.envs.base import FeatureKind, TroughPeaksEnv
from sb3_gps.envs.navigation import NavigationDynamics, PlanarNavigationEnv
from sb3_gps.envs.point_features import (
    CoordinatePoint,
    EndEffectorPosition,
    EndEffectorRBF,
    PointMap,
    PointRBF,
    grid_centers,
)
from sb3_gps.envs.trough_peaks import TroughPeaksCost, TroughPeaksLayout
from sb3_gps.ioc.grid import StateGrid, action_grid

__all__ = [
    "ArmDynamics",
    "CoordinatePoint",
    "EndEffectorPosition",
    "EndEffectorRBF",
    "FeatureKind",
    "NavigationDynamics",
    "PlanarArmKinematics",
    "PlanarNavigationEnv",
    "PointMap",
    "PointRBF",
    "RobotArmEnv",
    "StateGrid",
    "TroughPeaksCost",
    "TroughPeaksEnv",
    "TroughPeaksLayout",
    "action_grid",
    "grid_centers",
]
