"""Guided policy search algorithms as Stable-Baselines3 classes."""

from sb3_gps.algos.base import GuidedPolicySearch, IterationTimes
from sb3_gps.algos.constrained import ConstrainedGPS
from sb3_gps.algos.importance import ISGPS
from sb3_gps.algos.matching import DistributionMatchingGPS
from sb3_gps.algos.mpc_guided import MixingSchedule, MPCGuidedGPS
from sb3_gps.algos.variational import VariationalGPS

__all__ = [
    "ConstrainedGPS",
    "DistributionMatchingGPS",
    "GuidedPolicySearch",
    "ISGPS",
    "IterationTimes",
    "MPCGuidedGPS",
    "MixingSchedule",
    "VariationalGPS",
]
