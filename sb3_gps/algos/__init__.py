"""Guided policy search algorithms as Stable-Baselines3 classes."""

from sb3_gps.algos.base import GuidedPolicySearch, IterationTimes
from sb3_gps.algos.constrained import ConstrainedGPS

__all__ = ["ConstrainedGPS", "GuidedPolicySearch", "IterationTimes"]
