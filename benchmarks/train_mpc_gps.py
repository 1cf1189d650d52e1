"""Train MPCGuidedGPS on a stock MuJoCo env within a wall-clock budget and judge it as the hopping/walking
issue asks.

Training stops before the iteration that would overrun ``--budget-minutes`` (planning included); the policy
kept is the best by held-out return on seeds 2000-2004 (:class:`~sb3_gps.callbacks.KeepBestPolicy`), which
are disjoint from the training reset seeds (``0 .. iterations * conditions``) and from the evaluation seeds.

Evaluation: the deterministic policy from reset seeds ``--eval-seed .. +19`` (default 1000-1019) in a fresh
stock env, 1000 steps, termination respected: how many episodes stay healthy for all 1000 steps (the env's
own check), the mean forward velocity, the mean stock return; and the benchmark CLI's evaluation
(:func:`sb3_gps.bench.evaluation.evaluate_predictor`, GPS cost over 500 steps included).

Each iteration's wall time (teacher: finite differences, backward passes, line searches; policy fit;
policy evaluation), label count, lambda, beta and the process' resident memory go to ``iterations.csv``, so
the memory of a 45-minute run can be checked to stay flat.

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/train_mpc_gps.py --env Hopper-v5 --seed 0``.
Writes ``model.zip``, ``evaluation.json``, ``iterations.csv`` and TensorBoard logs to ``--out`` (default
``runs/mpcgps/<env>_seed<seed>``).
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback


def resident_mb() -> float:
    """This process' resident memory (MiB), from /proc (Linux)."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    import os

    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


class IterationLog(BaseCallback):
    """After every collection phase: one CSV row of the model's logged values, wall time and memory; stops
    training when the next iteration would overrun the budget (the last one's duration as the estimate)."""

    def __init__(self, path: Path, budget_s: float) -> None:
        super().__init__()
        self.path = path
        self.budget_s = budget_s
        self.start = time.perf_counter()
        self.last = self.start
        self.rows: list[dict[str, Any]] = []
        self.stop = False

    def _on_step(self) -> bool:
        return not self.stop

    def _on_rollout_end(self) -> None:
        now = time.perf_counter()
        logged = self.model.logger.name_to_value
        row: dict[str, Any] = {
            "iteration": int(getattr(self.model, "iteration", 0)),
            "wall_s": round(now - self.start, 2),
            "phase_s": round(now - self.last, 2),
            "rss_mb": round(resident_mb(), 1),
        }
        for key in (
            "gps/beta",
            "gps/lambda",
            "gps/kl_mean",
            "gps/labels",
            "gps/labels_per_s",
            "gps/teacher_fallbacks",
            "gps/rollout_return",
            "gps/rollout_steps",
            "gps/policy_return",
            "gps/policy_steps",
            "gps/policy_forward_velocity",
            "best/eval_return",
            "time/trajopt_s",
            "time/fd_s",
            "time/backward_s",
            "time/line_search_s",
            "time/policy_fit_s",
            "time/policy_eval_s",
        ):
            if key in logged:
                row[key] = round(float(logged[key]), 4)
        self.rows.append(row)
        keys = sorted({k for r in self.rows for k in r}, key=lambda k: (k not in row, k))
        with open(self.path, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=keys)
            writer.writeheader()
            writer.writerows(self.rows)
        if now - self.start + (now - self.last) > self.budget_s:
            self.stop = True
        self.last = now


def main() -> None:
    from sb3_gps import MPCGuidedGPS
    from sb3_gps.algos.mpc_guided import MixingSchedule
    from sb3_gps.bench.config import EvalSettings
    from sb3_gps.bench.evaluation import evaluate_predictor, model_predictor
    from sb3_gps.callbacks import KeepBestPolicy
    from sb3_gps.evaluation import evaluate_policy_episodes
    from sb3_gps.trajopt.teacher import TeacherSettings

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget-minutes", type=float, default=45.0)
    p.add_argument("--conditions", type=int, default=4, help="episodes per iteration")
    p.add_argument("--horizon", type=int, default=1000, help="longest training episode")
    p.add_argument("--teacher-horizon", type=int, default=80)
    p.add_argument("--iterations-per-replan", type=int, default=2)
    p.add_argument("--replan-every", type=int, default=2)
    p.add_argument("--exploration-std", type=float, default=0.05)
    p.add_argument("--beta-decay", type=float, default=0.5)
    p.add_argument("--dual-step-size", type=float, default=0.1)
    p.add_argument("--hidden", type=int, nargs="+", default=[64, 64])
    p.add_argument("--threads", type=int, default=None, help="simulation threads (default: all cores)")
    p.add_argument("--eval-seed", type=int, default=1000)
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    out = args.out or Path("runs/mpcgps") / f"{args.env}_seed{args.seed}"
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    settings = TeacherSettings(
        horizon=args.teacher_horizon,
        iterations_per_replan=args.iterations_per_replan,
        replan_every=args.replan_every,
    )
    model = MPCGuidedGPS(
        "MlpPolicy",
        args.env,
        teacher_settings=settings,
        n_conditions=args.conditions,
        horizon=args.horizon,
        exploration_std=args.exploration_std,
        mixing=MixingSchedule(decay=args.beta_decay),
        dual_step_size=args.dual_step_size,
        policy_kwargs={"net_arch": list(args.hidden)},
        n_threads=args.threads,
        seed=args.seed,
        tensorboard_log=str(out / "tb"),
        verbose=1,
    )
    keep = KeepBestPolicy(args.env, seeds=range(2000, 2005))
    log = IterationLog(out / "iterations.csv", args.budget_minutes * 60.0)
    model.learn(10**9, callback=[keep, log], tb_log_name="mpcgps")
    train_s = time.perf_counter() - start
    model.save(out / "model")
    seeds = list(range(args.eval_seed, args.eval_seed + args.eval_episodes))
    episodes = evaluate_policy_episodes(
        lambda o: model.predict(o, deterministic=True)[0], args.env, seeds, horizon=1000, max_steps=1000
    )
    bench_eval = evaluate_predictor(model_predictor(model), args.env, EvalSettings(seeds=tuple(seeds)))
    summary = {
        "env": args.env,
        "seed": args.seed,
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "iterations": model.iteration,
        "kept_iteration": keep.best_iteration,
        "kept_selection_return": keep.best_return,
        "train_seconds": train_s,
        "num_timesteps": model.num_timesteps,
        "sim_steps": model.dynamics.simulated_steps if model.dynamics is not None else None,
        "labels": len(model.labels) if model.labels is not None else 0,
        "temperature": model.temperature,
        "lambda": model.lam,
        "healthy_1000": int(sum(e.healthy_steps >= 1000 for e in episodes)),
        "episodes_evaluated": len(episodes),
        "mean_velocity": float(np.mean([e.mean_velocity for e in episodes])),
        "mean_return_1000": float(np.mean([e.total_reward for e in episodes])),
        "max_rss_mb": max(r["rss_mb"] for r in log.rows) if log.rows else None,
        "rss_mb_first_last": [log.rows[0]["rss_mb"], log.rows[-1]["rss_mb"]] if log.rows else None,
        "episodes": [asdict(e) for e in episodes],
        "benchmark": {k: v for k, v in bench_eval.to_dict().items() if k != "episodes"},
    }
    (out / "evaluation.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: v for k, v in summary.items() if k != "episodes"}, indent=2))  # the script's output


if __name__ == "__main__":
    main()
