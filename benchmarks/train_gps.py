"""Train a GPS algorithm on a stock MuJoCo env and evaluate it as the GPS issue asks.

Evaluation: deterministic policy episodes from ``--eval-episodes`` held-out reset seeds (starting at
``--eval-seed``, disjoint from the training conditions' seeds ``0 .. n_conditions-1``):

* (a) the fraction of episodes passing the env's own health checks for the first ``horizon`` steps;
* (b) mean forward velocity over those steps, against the guiding (trajectory-distribution mean) velocity;
* (c) the stock return over a full 1000-step episode (termination respected).

and, under ``"benchmark"``, the evaluation every method of the benchmark CLI gets
(:func:`sb3_gps.bench.evaluation.evaluate_predictor`: stock return over 1000 steps, GPS cost over 500, fall
rate, velocity, on the same held-out seeds).

The policy evaluated is the best one of the run by held-out return on reset seeds 2000-2004 (disjoint from
the training conditions and the evaluation seeds; :class:`~sb3_gps.callbacks.KeepBestPolicy`): a GPS
iteration can make the policy worse, so the last iteration's policy is a lottery. ``--last-policy``
evaluates the last iteration's instead; ``evaluation.json`` records which iteration was kept.

Also the policy's cost against the guiding distributions' (the thesis' "within 20 %" comparison): the task
cost of deterministic policy rollouts from the training conditions, and of the trajectory distributions'
mean trajectories, both over the training horizon.

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/train_gps.py --env Hopper-v5 --iterations 40``.
Writes TensorBoard logs, ``model.zip`` and ``evaluation.json`` to ``--out`` (default ``runs/gps/<algo>_<env>``).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np


def main() -> None:
    from sb3_gps.algos import ISGPS, ConstrainedGPS, VariationalGPS
    from sb3_gps.bench.config import EvalSettings
    from sb3_gps.bench.evaluation import evaluate_predictor, model_predictor
    from sb3_gps.callbacks import KeepBestPolicy, StopTrainingOnIterations
    from sb3_gps.evaluation import evaluate_policy_episodes, mean_forward_velocity

    algos = {"cgps": ConstrainedGPS, "isgps": ISGPS, "vgps": VariationalGPS}
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algo", choices=sorted(algos), default="cgps")
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--iterations", type=int, default=40)
    p.add_argument("--conditions", type=int, default=4)
    p.add_argument(
        "--samples",
        type=int,
        default=5,
        help="cgps/vgps: training states per step and condition (n_training_states); isgps: guiding samples "
        "per condition (n_samples)",
    )
    p.add_argument("--horizon", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--initial-action-std",
        type=float,
        default=0.1,
        help="median action std of the first initial distribution, as a fraction of half the control range "
        "(sets the temperature)",
    )
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--eval-seed", type=int, default=1000)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument(
        "--no-policy-states",
        action="store_true",
        help="cgps/vgps: fit the policy at the trajectory distributions' marginal states only",
    )
    p.add_argument("--dual-step-size", type=float, default=None, help="cgps: eta of eq. 5.8 (default: the class')")
    p.add_argument(
        "--policy-action-std",
        type=float,
        default=None,
        help="vgps: fixed policy action std as a fraction of half the control range (default: the class')",
    )
    p.add_argument("--alpha-final", type=float, default=None, help="vgps: alpha_K (default: the class')")
    p.add_argument("--fit-iterations", type=int, default=None, help="L-BFGS iterations per policy fit (default 100)")
    p.add_argument("--hidden", type=int, nargs="+", default=None, help="policy hidden layer sizes (default: 50)")
    p.add_argument(
        "--last-policy",
        action="store_true",
        help="evaluate the last iteration's policy, not the best one by held-out return on seeds 2000-2004",
    )
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    out = args.out or Path("runs/gps") / f"{args.algo}_{args.env}"
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    extra: dict[str, object] = {"train_on_policy_states": False} if args.no_policy_states else {}
    extra["n_samples" if args.algo == "isgps" else "n_training_states"] = args.samples
    if args.dual_step_size is not None:
        extra["dual_step_size"] = args.dual_step_size
    if args.fit_iterations is not None:
        extra["policy_fit_iterations"] = args.fit_iterations
    if args.hidden is not None:
        extra["policy_kwargs"] = {"net_arch": list(args.hidden)}
    if args.alpha_final is not None:
        extra["alpha_final"] = args.alpha_final
    if args.policy_action_std is not None:
        extra["policy_action_std"] = args.policy_action_std
    model = algos[args.algo](
        "MlpPolicy",
        args.env,
        n_conditions=args.conditions,
        horizon=args.horizon,
        seed=args.seed,
        initial_action_std=args.initial_action_std,
        tensorboard_log=str(out / "tb"),
        verbose=1,
        **extra,
    )
    # A generous step budget; the callback stops at the iteration count (ISGPS's resampling draws extra steps).
    budget = model.initial_steps + 2 * args.iterations * model.steps_per_iteration
    keep = KeepBestPolicy(args.env, seeds=range(2000, 2005), restore_at_end=not args.last_policy)
    model.learn(budget, callback=[keep, StopTrainingOnIterations(args.iterations)], tb_log_name=args.algo)
    train_s = time.perf_counter() - start
    model.save(out / "model")
    dyn = model.dynamics
    Xp, Up = model.rollout_policy(deterministic=True)
    policy_cost = float(np.mean(model.trajectory_costs(Xp, Up)))
    guiding_cost = float(np.mean(model.nominal_trajectory_costs()))
    guiding_v = mean_forward_velocity(dyn, np.stack([q.X_ref for q in model.controllers]))  # None: no walker
    episodes = evaluate_policy_episodes(
        lambda o: model.predict(o, deterministic=True)[0],
        args.env,
        list(range(args.eval_seed, args.eval_seed + args.eval_episodes)),
        horizon=args.horizon,
    )
    eval_seeds = tuple(range(args.eval_seed, args.eval_seed + args.eval_episodes))
    bench_eval = evaluate_predictor(model_predictor(model), args.env, EvalSettings(seeds=eval_seeds))
    healthy = np.mean([e.healthy_steps >= args.horizon for e in episodes])
    vel = float(np.mean([e.mean_velocity for e in episodes]))
    summary = {
        "env": args.env,
        "algo": args.algo,
        "iterations": model.iteration,
        "policy_kept": "last" if args.last_policy else "best",
        "best_iteration": keep.best_iteration,
        "selection_returns": keep.evaluations,
        "train_seconds": train_s,
        "num_timesteps": model.num_timesteps,
        "sim_steps": dyn.simulated_steps,
        "temperature": model.temperature,
        "healthy_fraction": float(healthy),
        "policy_velocity": vel,
        "guiding_velocity": guiding_v,
        "velocity_ratio": vel / guiding_v if guiding_v else float("nan"),
        "policy_cost_training_conditions": policy_cost,
        "guiding_cost": guiding_cost,
        "cost_ratio": policy_cost / guiding_cost if guiding_cost else float("nan"),
        "mean_return_1000": float(np.mean([e.total_reward for e in episodes])),
        "mean_length_1000": float(np.mean([e.length for e in episodes])),
        "episodes": [asdict(e) for e in episodes],
        "benchmark": {k: v for k, v in bench_eval.to_dict().items() if k != "episodes"},
    }
    (out / "evaluation.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: v for k, v in summary.items() if k != "episodes"}, indent=2))  # the script's output


if __name__ == "__main__":
    main()
