"""Trajectory costs: the :class:`Cost` protocol, sums/scaling, quadratic, locomotion, ground-penetration,
stock-reward and phased (time-switched) costs."""

from sb3_gps.costs.base import BaseCost, Cost, CostDerivatives, ScaledCost, SumCost, check_trajectory
from sb3_gps.costs.ground import GroundPenalty, GroundPenaltyPreference, GroundPenetrationCost
from sb3_gps.costs.locomotion import (
    BarrierTerm,
    HealthRanges,
    LocomotionCost,
    PostureTerm,
    gym_health_ranges,
    qpos_tangent_indices,
)
from sb3_gps.costs.phased import PhasedCost, WindowedCost
from sb3_gps.costs.quadratic import QuadraticCost, StateDiff
from sb3_gps.costs.stock import (
    COST_CHOICES,
    LOCOMOTION_ENVS,
    STOCK_ENVS,
    StockRewardCost,
    default_cost,
    stock_env_family,
)

__all__ = [
    "BarrierTerm",
    "BaseCost",
    "COST_CHOICES",
    "Cost",
    "CostDerivatives",
    "GroundPenalty",
    "GroundPenaltyPreference",
    "GroundPenetrationCost",
    "HealthRanges",
    "LOCOMOTION_ENVS",
    "LocomotionCost",
    "PhasedCost",
    "PostureTerm",
    "QuadraticCost",
    "STOCK_ENVS",
    "ScaledCost",
    "StateDiff",
    "StockRewardCost",
    "SumCost",
    "WindowedCost",
    "check_trajectory",
    "default_cost",
    "gym_health_ranges",
    "qpos_tangent_indices",
    "stock_env_family",
]
