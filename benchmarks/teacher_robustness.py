"""Does the replanning teacher keep a stock MuJoCo walker healthy from held-out starts, and how fast is it?

The teacher (:class:`~sb3_gps.trajopt.teacher.ReplanningTeacher`) acts on the TRUE env: each step its label's
mean action plus Gaussian exploration noise of std ``--sigma`` times half the control range goes through
``env.step`` (the stock env, with its own health check ending the episode via ``terminated``), and the
teacher labels the state the env actually reached. Per reset seed (held-out seeds 1000, 1001, ...) it
reports the healthy steps, the mean forward velocity ``v_x`` (the env's ``info['x_velocity']``), the stock
return, the labelled states per second, and the teacher's time per replanning split into FD
(linearization and cost expansion), backward pass, line search and the rest.

Results are written after every seed to ``--out`` (JSON), so a long run can be committed as it goes.

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/teacher_robustness.py --env Walker2d-v5
--seeds 1000 1019 --steps 1000 --sigma 0.1 --out benchmarks/results/teacher/Walker2d-v5.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np


def make_env(env_id: str, steps: int, contacts: Sequence[float] | None) -> gym.Env[Any, Any]:
    """The env, with ``contacts`` (solref and solimp, 7 numbers) set on every geom if given."""
    env = gym.make(env_id, max_episode_steps=steps)
    if contacts is not None:
        from sb3_gps.envs.thesis_models import ContactSmoothing

        ContactSmoothing.from_values(contacts).apply(env.unwrapped.model)  # type: ignore[attr-defined]
    return env


def run_seed(
    env_id: str, seed: int, steps: int, sigma: float, teacher: Any, contacts: Sequence[float] | None = None
) -> dict[str, Any]:
    """One episode of the teacher on the true env from reset seed ``seed``.

    :param env_id: the env id.
    :param seed: the env's reset seed (also seeds the exploration noise).
    :param steps: episode length limit.
    :param sigma: exploration noise std as a fraction of half the control range.
    :param teacher: a :class:`~sb3_gps.trajopt.teacher.ReplanningTeacher` for this env.
    :param contacts: the contact parameters the teacher plans with, set on the true env too (``None``: the
        model's).
    :return: the episode's statistics.
    """
    env = make_env(env_id, steps, contacts)
    env.reset(seed=seed)
    d = env.unwrapped.data  # type: ignore[attr-defined]
    lo, hi = env.action_space.low, env.action_space.high
    half = 0.5 * (hi - lo)
    rng = np.random.default_rng(seed)
    teacher.reset_timings()
    t0 = time.perf_counter()
    teacher.reset(np.concatenate([d.qpos, d.qvel, d.act]))
    initial_s = time.perf_counter() - t0
    ret, vx, healthy, terminated = 0.0, [], 0, False
    t1 = time.perf_counter()
    for t in range(steps):
        x = np.concatenate([d.qpos, d.qvel, d.act])
        lab = teacher.label(t, x)
        u = lab.mean + sigma * half * rng.standard_normal(half.shape)
        _, r, terminated, truncated, info = env.step(u)
        ret += float(r)
        vx.append(float(info["x_velocity"]))
        if terminated:
            break
        healthy += 1
        if truncated:
            break
        if (t + 1) % 100 == 0:
            print(
                f"  seed {seed} step {t + 1}: v_x {np.mean(vx[-100:]):.2f} m/s, "
                f"{(t + 1) / (time.perf_counter() - t1):.2f} states/s",
                flush=True,
            )
    label_wall = time.perf_counter() - t1
    # Why an episode ended: the env's health check reads qpos[1] (height) and qpos[2] (pitch) on the planar
    # walkers, and every entry of state_vector()[2:] on Hopper.
    final = {
        "height": float(d.qpos[1]),
        "pitch": float(d.qpos[2]),
        "max_abs_state": float(np.max(np.abs(np.concatenate([d.qpos[2:], d.qvel])))),
    }
    env.close()
    tm = teacher.timings
    per = tm.per_replan()
    return {
        "seed": seed,
        "healthy_steps": healthy,
        "healthy": bool(healthy >= steps),
        "v_x": float(np.mean(vx)) if vx else 0.0,
        "stock_return": ret,
        "terminated": bool(terminated),
        "final_state": final,
        "labelled_states": tm.steps,
        "states_per_second": tm.steps / label_wall if label_wall > 0 else float("nan"),
        "initial_plan_s": initial_s,
        "replans": tm.replans,
        "fallbacks": tm.fallbacks,
        "per_replan_s": per,
        "per_replan_total_s": float(sum(per.values())) if tm.replans else float("nan"),
    }


def summarize(rows: list[dict[str, Any]], steps: int) -> dict[str, Any]:
    """Counts and means over the seeds run so far."""
    keys = ("fd", "backward", "line_search", "other")
    replans = sum(r["replans"] for r in rows)

    def weighted(k: str) -> float:
        return float(sum(r["per_replan_s"][k] * r["replans"] for r in rows if r["replans"]) / max(replans, 1))

    return {
        "seeds_run": len(rows),
        "healthy": int(sum(r["healthy"] for r in rows)),
        "mean_healthy_steps": float(np.mean([r["healthy_steps"] for r in rows])),
        "mean_v_x": float(np.mean([r["v_x"] for r in rows])),
        "mean_stock_return": float(np.mean([r["stock_return"] for r in rows])),
        "mean_states_per_second": float(np.mean([r["states_per_second"] for r in rows])),
        "fallbacks": int(sum(r["fallbacks"] for r in rows)),
        "per_replan_s": {k: weighted(k) for k in keys},
        "steps": steps,
    }


def main() -> None:
    from sb3_gps.costs import LocomotionCost
    from sb3_gps.costs.ground import GroundPenetrationCost
    from sb3_gps.trajopt.ilqg import ILQGSettings
    from sb3_gps.trajopt.teacher import ReplanningTeacher, TeacherSettings

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="Walker2d-v5")
    p.add_argument("--seeds", type=int, nargs=2, default=(1000, 1019), metavar=("FIRST", "LAST"))
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--sigma", type=float, default=0.1, help="exploration noise std / half control range")
    p.add_argument("--horizon", type=int, default=80)
    p.add_argument("--iterations", type=int, default=2, help="iLQG iterations per replanning")
    p.add_argument("--replan-every", type=int, default=2)
    p.add_argument("--initial-iterations", type=int, default=50)
    p.add_argument("--tol", type=float, default=1e-2, help="tol_rel_cost of each window's iLQG")
    p.add_argument("--final-linearization", action="store_true")
    p.add_argument(
        "--warm-start-mu",
        type=float,
        default=TeacherSettings.warm_start_mu,
        help="TeacherSettings.warm_start_mu: mu of each replanned window's first backward pass",
    )
    p.add_argument("--threads", type=int, default=1, help="MuJoCo simulation threads of the teacher")
    p.add_argument(
        "--cost",
        nargs="*",
        default=[],
        metavar="NAME=VALUE",
        help="LocomotionCost.for_env overrides, e.g. target_velocity=2",
    )
    p.add_argument("--fd-fresh-steps", type=int, default=None, help="TeacherSettings.fd_fresh_steps")
    p.add_argument(
        "--contacts",
        type=float,
        nargs=7,
        default=None,
        metavar="X",
        help="solref (2) and solimp (5) set on every geom of the teacher's model and the true env",
    )
    p.add_argument(
        "--ground",
        type=float,
        nargs=3,
        default=None,
        metavar=("WEIGHT", "ALLOWANCE", "BOUND"),
        help="add a GroundPenetrationCost with these parameters to the teacher's cost",
    )
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")

    overrides = {k: float(v) for k, v in (item.split("=", 1) for item in args.cost)}
    settings = TeacherSettings(
        horizon=args.horizon,
        iterations_per_replan=args.iterations,
        replan_every=args.replan_every,
        initial_iterations=args.initial_iterations,
        ilqg_settings=ILQGSettings(tol_rel_cost=args.tol),
        final_linearization=args.final_linearization,
        warm_start_mu=args.warm_start_mu,
        fd_fresh_steps=args.fd_fresh_steps,
    )
    planned = make_env(args.env, args.steps, args.contacts)
    cost: Any = LocomotionCost.for_env(args.env, **overrides)
    if args.ground is not None:
        weight, allowance, bound = args.ground
        model = planned.unwrapped.model  # type: ignore[attr-defined]
        cost = cost + GroundPenetrationCost(model, weight=weight, allowance=allowance, bound=bound)
    teacher = ReplanningTeacher.for_env(planned, settings, n_threads=args.threads, cost=cost)
    config = {
        "env": args.env,
        "sigma": args.sigma,
        "steps": args.steps,
        "threads": args.threads,
        "settings": {
            "horizon": settings.horizon,
            "iterations_per_replan": settings.iterations_per_replan,
            "replan_every": settings.replan_every,
            "initial_iterations": settings.initial_iterations,
            "tol_rel_cost": args.tol,
            "final_linearization": settings.final_linearization,
            "warm_start_mu": settings.warm_start_mu,
            "fd_fresh_steps": settings.fd_fresh_steps,
        },
        "cost": repr(teacher.cost),
        "inward_control_differences": teacher.dynamics.inward_control_differences,
        "cost_overrides": overrides,
        "contacts": args.contacts,
        "ground": args.ground,
        "machine": f"{platform.node()} (shared by other agents: timings are lower bounds on speed)",
    }
    rows: list[dict[str, Any]] = []
    for seed in range(args.seeds[0], args.seeds[1] + 1):
        row = run_seed(args.env, seed, args.steps, args.sigma, teacher, args.contacts)
        rows.append(row)
        pr = row["per_replan_s"]
        print(
            f"{args.env} seed {seed}: healthy {row['healthy_steps']}/{args.steps}, v_x {row['v_x']:.2f} m/s, "
            f"return {row['stock_return']:.0f}, {row['states_per_second']:.1f} states/s, "
            f"per replan FD {pr['fd']:.3f} s, backward {pr['backward']:.3f} s, line search "
            f"{pr['line_search']:.3f} s, other {pr['other']:.3f} s, fallbacks {row['fallbacks']}; final state "
            f"{row['final_state']}",
            flush=True,
        )
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            result = {"config": config, "summary": summarize(rows, args.steps), "seeds": rows}
            args.out.write_text(json.dumps(result, indent=2))
    s = summarize(rows, args.steps)
    print(
        f"{args.env}: {s['healthy']}/{s['seeds_run']} healthy for {args.steps} steps, mean v_x {s['mean_v_x']:.2f}, "
        f"mean return {s['mean_stock_return']:.0f}, {s['mean_states_per_second']:.1f} states/s, "
        f"per replan {s['per_replan_s']}"
    )


if __name__ == "__main__":
    main()
