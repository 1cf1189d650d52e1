"""Do the model-free thesis baselines learn at all? PolicyGradient and CostWeighted on the thesis swimmer.

Each method starts from the same initial policy (seed 0, noise 0.3 of half the control range) on
``sb3_gps/ThesisSwimmer-v0`` with a short horizon and reports, per iteration, the mean cost of its stochastic
samples, and at the end the deterministic policy's cost from the training start next to the initial
deterministic policy's (the ratio is the figure of merit; both measured in the same run). It checks behaviour
in minutes on one core; the fig5.4/fig5.5 suites compare the methods.

Run: ``.venv/bin/python benchmarks/baselines_sanity.py [--T 100] [--out benchmarks/results/baselines]``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import time
from pathlib import Path
from typing import Any


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--T", type=int, default=100)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/baselines"))
    args = parser.parse_args()
    for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(k, "1")
    import torch as th
    from stable_baselines3.common.logger import configure

    from sb3_gps import CostWeighted, PolicyGradient

    th.set_num_threads(1)
    runs: list[tuple[str, Any, dict[str, Any], int]] = [
        ("pg-100rollouts-step3e-3", PolicyGradient, {"n_rollouts": 100, "step_size": 3e-3}, 15),
        ("pg-10rollouts-step3e-2", PolicyGradient, {"n_rollouts": 10, "step_size": 3e-2}, 30),
        ("cost-weighted-200rollouts", CostWeighted, {"n_rollouts": 200, "policy_fit_iterations": 50}, 8),
    ]
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for name, cls, kw, iterations in runs:
        t0 = time.perf_counter()
        model = cls(
            "MlpPolicy",
            "sb3_gps/ThesisSwimmer-v0",
            n_conditions=1,
            horizon=args.T,
            n_threads=1,
            seed=0,
            initial_action_std=0.3,
            **kw,
        )
        log_dir = args.out / "logs" / name
        model.set_logger(configure(str(log_dir), ["csv"]))
        model.learn(model.initial_steps)
        X, U = model.rollout_policy(deterministic=True)
        initial = float(model.trajectory_costs(X, U).mean())
        model.learn(iterations * model.steps_per_iteration, reset_num_timesteps=False)
        X, U = model.rollout_policy(deterministic=True)
        final = float(model.trajectory_costs(X, U).mean())
        with open(log_dir / "progress.csv") as f:
            sample_costs = [float(r["gps/policy_cost"]) for r in csv.DictReader(f) if r.get("gps/policy_cost")]
        row = {
            "name": name,
            "iterations": iterations,
            "settings": kw,
            "initial_deterministic_cost": initial,
            "final_deterministic_cost": final,
            "final_over_initial": final / initial,
            "sample_cost_per_iteration": sample_costs,
            "env_steps": int(model.num_timesteps),
            "sim_steps": int(model.dynamics.simulated_steps),
            "wall_s": time.perf_counter() - t0,
        }
        print(json.dumps({k: v for k, v in row.items() if k != "sample_cost_per_iteration"}), flush=True)
        results.append(row)
    (args.out / "sanity.json").write_text(
        json.dumps({"env": "sb3_gps/ThesisSwimmer-v0", "T": args.T, "runs": results}, indent=2)
    )


if __name__ == "__main__":
    main()
