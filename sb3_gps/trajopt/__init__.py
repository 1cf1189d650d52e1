"""Trajectory optimization: iLQG with control limits, soft-optimal linear-Gaussian controllers, and MPC."""

from sb3_gps.trajopt.backward_pass import BackwardPassResult, backward_pass
from sb3_gps.trajopt.box_qp import BoxQPResult, box_qp
from sb3_gps.trajopt.controller import LinearGaussianController, TrajectoryMarginals
from sb3_gps.trajopt.covariance_pass import CovariancePassResult, covariance_pass, solve_covariance_care
from sb3_gps.trajopt.ilqg import ILQG, ILQGIteration, ILQGResult, ILQGSettings, ILQGTiming
from sb3_gps.trajopt.line_search import LineSearchResult, line_search
from sb3_gps.trajopt.mpc import MPC, MPCPolicy, MPCResult
from sb3_gps.trajopt.policy_kl import PolicyKLPenalty, gaussian_kl
from sb3_gps.trajopt.teacher import (
    ReplanningTeacher,
    TeacherLabel,
    TeacherSettings,
    TeacherTimings,
    guiding_penalty,
)
from sb3_gps.trajopt.tracking import GuidingDefaults, GuidingPreference, PlanarTrackingFeedback, declared_guiding

__all__ = [
    "ILQG",
    "MPC",
    "BackwardPassResult",
    "BoxQPResult",
    "CovariancePassResult",
    "GuidingDefaults",
    "GuidingPreference",
    "ILQGIteration",
    "ILQGResult",
    "ILQGSettings",
    "ILQGTiming",
    "LineSearchResult",
    "LinearGaussianController",
    "MPCPolicy",
    "MPCResult",
    "PlanarTrackingFeedback",
    "PolicyKLPenalty",
    "ReplanningTeacher",
    "TeacherLabel",
    "TeacherSettings",
    "TeacherTimings",
    "TrajectoryMarginals",
    "backward_pass",
    "box_qp",
    "declared_guiding",
    "covariance_pass",
    "gaussian_kl",
    "guiding_penalty",
    "line_search",
    "solve_covariance_care",
]
