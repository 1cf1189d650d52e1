"""Thesis §4.6.4 / Table 4.1 / Fig. 4.7: local IOC of three driving styles on ``sb3_gps/Driving-v0``.

One command, with the same options everywhere (:func:`build_parser`)::

    sb3-gps-bench ioc-driving [options]          # installed: pip install sb3-gps[bench]
    python -m sb3_gps.bench ioc-driving [options]
    benchmarks/ioc_experiments.py driving [options]  # in a checkout; or benchmarks/ioc_driving.py [options]

Per style (aggressive, evasive, tailgater):

1. the style's synthetic driver (:class:`~sb3_gps.envs.driving.StyleDemonstrator`, a hidden cost that is not a
   weighting of the learner's features, small action noise) drives 16 training and 16 holdout examples of
   13 s (130 steps of 0.1 s) from random starts in one fixed traffic scenario;
2. local IOC learns a linear cost (§4.4) and a GP cost (§4.5: a GP over the state features plus all features
   linearly, a residual GP on the linear solution, which stays fixed; :func:`make_learner`) from the training
   examples alone; the GP's input noise is chosen among ``--gp-noise`` by cross-validation on the training
   examples (:func:`select_gp_noise`);
3. paths optimal under each learned cost (best iLQG optimum of the same cost-free initializations the
   demonstrator uses) are planned from the holdout starts and compared with the holdout demos by the
   Table 4.1 statistics (:mod:`sb3_gps.envs.driving.evaluation`);
4. a style check classifies each learned cost's paths by the nearest holdout statistics.

Outputs in ``--out`` (default ``benchmarks/results/ioc/driving/``, relative to the working directory):
``table.md`` (Table 4.1 layout plus the acceptance checks), ``stats.csv`` (one row per style and path set),
``results.json`` (statistics, checks, learned weights, timings, settings), ``fig47_<model>.png`` (top-down
maps of each learned cost around the other cars), ``<style>.gif`` (one learned GP path per style) and
``demos/<style>_{train,holdout}.npz``.
The table is also printed. The figures and GIFs need matplotlib and imageio (the ``bench`` extra).

``--jobs N`` runs the independent pieces of each style (its two demo sets, the cross-validation's folds and
fold x candidate fits, the holdout paths) in ``N`` single-threaded processes
(:class:`~sb3_gps.bench.processes.Workers`); every number is the same as with one.
"""

# The docstring above is also the experiment's --help text (experiment.build_parser, sb3_gps.bench.cli). The
# pieces, one concept a module, each public name also importable from here: demos (the demos and their cache),
# learners (the two cost models' learners and their settings), cross_validation (the GP noise's choice), results
# (the checks, tables and results.json), figures (Fig. 4.7 and the GIFs), files (atomic writes) and experiment
# (run, the options and the command).

from __future__ import annotations

from sb3_gps.bench.ioc_driving.cross_validation import (
    CV_BASES,
    GP_NOISE_CANDIDATES,
    GP_NOISE_FOLDS,
    select_gp_noise,
)
from sb3_gps.bench.ioc_driving.demos import get_demos
from sb3_gps.bench.ioc_driving.experiment import DEFAULT_OUT, build_parser, execute, main, run
from sb3_gps.bench.ioc_driving.figures import cost_map, plot_cost_maps, require_bench_extra, write_gif
from sb3_gps.bench.ioc_driving.learners import (
    GP_FTOL,
    GP_GTOL,
    GP_INDUCING,
    GP_MAX_ITER,
    GP_MAX_RESTARTS,
    GP_MAX_ROUNDS,
    GP_NOISE,
    GP_REG_INIT_WARM,
    GP_REG_TOL,
    MODELS,
    LinearBase,
    make_learner,
    off_road_weights,
    per_step_cost_scale,
)
from sb3_gps.bench.ioc_driving.learners import _fit_or_none as _fit_or_none  # a recorded script uses it
from sb3_gps.bench.ioc_driving.results import MODEL_LABELS, markdown_table, report, report_only, without_timings

# Names of sb3_gps.envs.driving and sb3_gps.ioc that this module (one file before the split) also offered, and
# that tests and the recorded scripts in benchmarks/results/ioc/driving still use through it.
from sb3_gps.envs.driving import (
    DrivingDemos,
    DrivingDynamics,
    PathStats,
    Scenario,
    driving_action_features,
    driving_state_features,
    path_stats,
    plan_path,
    sample_initial_states,
    tolerance_ratios,
    within_tolerance,
)
from sb3_gps.ioc import LocalIOC

__all__ = [
    "CV_BASES",
    "DEFAULT_OUT",
    "GP_FTOL",
    "GP_GTOL",
    "GP_INDUCING",
    "GP_MAX_ITER",
    "GP_MAX_RESTARTS",
    "GP_MAX_ROUNDS",
    "GP_NOISE",
    "GP_NOISE_CANDIDATES",
    "GP_NOISE_FOLDS",
    "GP_REG_INIT_WARM",
    "GP_REG_TOL",
    "MODELS",
    "MODEL_LABELS",
    "DrivingDemos",
    "DrivingDynamics",
    "LinearBase",
    "LocalIOC",
    "PathStats",
    "Scenario",
    "build_parser",
    "cost_map",
    "driving_action_features",
    "driving_state_features",
    "execute",
    "get_demos",
    "main",
    "make_learner",
    "markdown_table",
    "off_road_weights",
    "path_stats",
    "per_step_cost_scale",
    "plan_path",
    "plot_cost_maps",
    "report",
    "report_only",
    "require_bench_extra",
    "run",
    "sample_initial_states",
    "select_gp_noise",
    "tolerance_ratios",
    "within_tolerance",
    "without_timings",
    "write_gif",
]
