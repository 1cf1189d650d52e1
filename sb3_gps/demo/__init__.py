"""The demos of ``make demo``: ``train`` (ConstrainedGPS on Swimmer-v5, the default) and ``plan`` (one
MPC + soft iLQG trajectory distribution on Hopper-v5). Run ``python -m sb3_gps.demo --help``."""

from sb3_gps.demo.planning import run_planning_demo
from sb3_gps.demo.training import TrainingDemoSettings, run_training_demo

__all__ = ["TrainingDemoSettings", "run_planning_demo", "run_training_demo"]
