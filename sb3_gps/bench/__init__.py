"""Benchmark suites: GPS against model-free baselines at equal budgets (issue 13).

Modules: :mod:`~sb3_gps.bench.config` (typed settings, :class:`RunSpec`), :mod:`~sb3_gps.bench.zoo`
(rl-zoo3 hyperparameters), :mod:`~sb3_gps.bench.registry` (algorithms and suites),
:mod:`~sb3_gps.bench.evaluation` (the one evaluation), :mod:`~sb3_gps.bench.callbacks` (budget, periodic
evaluation, TensorBoard), :mod:`~sb3_gps.bench.runner` (resumable runs, process pool),
:mod:`~sb3_gps.bench.checkpoint` (checkpoints of a run, to continue an interrupted one),
:mod:`~sb3_gps.bench.ray_executor`, :mod:`~sb3_gps.bench.report` and :mod:`~sb3_gps.bench.cli`.
:mod:`~sb3_gps.bench.ioc_driving` is the local IOC driving experiment of thesis §4.6.4 (issue 14),
``sb3-gps-bench ioc-driving``.
"""

from sb3_gps.bench.config import (
    A2CHyperparams,
    Budget,
    EvalSettings,
    GPSSettings,
    MPCSettings,
    PPOHyperparams,
    RunSpec,
    SACHyperparams,
)

__all__ = [
    "A2CHyperparams",
    "Budget",
    "EvalSettings",
    "GPSSettings",
    "MPCSettings",
    "PPOHyperparams",
    "RunSpec",
    "SACHyperparams",
]
