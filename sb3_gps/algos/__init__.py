"""Guided policy search algorithms and the thesis' baselines as Stable-Baselines3 classes."""

from sb3_gps.algos.base import GuidedPolicySearch, IterationTimes
from sb3_gps.algos.constrained import ConstrainedGPS
from sb3_gps.algos.cost_weighted import CostWeighted
from sb3_gps.algos.dagger import DAgger
from sb3_gps.algos.importance import ISGPS
from sb3_gps.algos.matching import DistributionMatchingGPS
from sb3_gps.algos.mpc_guided import MixingSchedule, MPCGuidedGPS
from sb3_gps.algos.policy_gradient import PolicyGradient
from sb3_gps.algos.policy_sampling import PolicySamplingSearch
from sb3_gps.algos.tbdp import TBDP
from sb3_gps.algos.variational import VariationalGPS

__all__ = [
    "TBDP",
    "ConstrainedGPS",
    "CostWeighted",
    "DAgger",
    "DistributionMatchingGPS",
    "GuidedPolicySearch",
    "ISGPS",
    "IterationTimes",
    "MPCGuidedGPS",
    "MixingSchedule",
    "PolicyGradient",
    "PolicySamplingSearch",
    "VariationalGPS",
]
