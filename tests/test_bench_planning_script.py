"""``benchmarks/bench_planning.py`` on the thesis walkers, whose default cost adds their declared ground penalty
(to each phase, on the prancing walker): the row reports the motion cost's targets and the cost it planned."""

from __future__ import annotations

import numpy as np
import pytest
from _scripts import load_script

import sb3_gps  # noqa: F401  (registers the ids)

TINY = {"mpc_horizon": 4, "mpc_iterations": 1, "mpc_initial_iterations": 1, "refine_iterations": 1}


@pytest.mark.filterwarnings("ignore:Mean of empty slice:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
def test_bench_planning_reports_the_targets_of_a_default_cost_with_a_declared_penalty():
    bench = load_script("bench_planning")
    walker = bench.bench_planning("sb3_gps/ThesisWalker2d-v0", 6, "seed", 0, 1, 1, dict(TINY), {})
    assert walker["cost_target_velocity"] == 2.3 and walker["healthy_steps"] == 6
    prancing = bench.bench_planning("sb3_gps/ThesisWalker2dPrancing-v0", 6, "seed", 0, 1, 1, dict(TINY), {})
    walk, prance = prancing["phases"]
    assert (walk["target_velocity"], walk["target_height"]) == (2.3, 1.25)
    assert (prance["target_velocity"], prance["target_height"]) == (1.0, 1.35)
    # A --cost override keeps the declared penalty; --ground replaces it (weight 0: the penalty is off).
    kept = bench.bench_planning("sb3_gps/ThesisWalker2d-v0", 6, "seed", 0, 1, 1, dict(TINY), {"target_velocity": 2.0})
    off = bench.bench_planning(
        "sb3_gps/ThesisWalker2d-v0", 6, "seed", 0, 1, 1, dict(TINY), {"target_velocity": 2.0},
        ground={"weight": 0.0, "allowance": 0.01, "bound": 0.03},
    )
    assert kept["cost_target_velocity"] == off["cost_target_velocity"] == 2.0
    assert np.isfinite(kept["cost"]) and np.isfinite(off["cost"])
