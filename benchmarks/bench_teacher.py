"""Teacher throughput against the issue's baseline configuration, measured in the same run.

Two :class:`~sb3_gps.trajopt.teacher.ReplanningTeacher` configurations label the states of their own stock
env, in lock-step (one label and one ``env.step`` each, alternately), from the same reset seed with the
same exploration noise, so machine noise hits both alike. Only ``label`` time counts (the first window of
each episode, planned by ``reset``, is excluded). A teacher whose env terminates restarts from the next
seed. Reported: labelled states per second of wall time for each configuration (lower bounds on a shared
machine), and the ratio ``new / baseline`` in wall time and in process CPU time.

* baseline (the issue's probe): ``H = 80``, ``k = 2`` iterations per replanning with the extra
  linearization of ``compute_controller=True`` (``final_linearization``), replanning every ``r = 2`` steps;
* new: the settings given on the command line (default ``H = 80, k = 1, r = 2``, no extra linearization).

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_teacher.py --env Walker2d-v5 --steps 100
--threads 2``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np


class Lane:
    """One teacher driving its own env, with its label time accounted."""

    def __init__(self, env_id: str, teacher: Any, seed: int, sigma: float) -> None:
        self.env = gym.make(env_id)
        self.teacher = teacher
        self.sigma = sigma
        half = 0.5 * (self.env.action_space.high - self.env.action_space.low)
        self.half = np.asarray(half, dtype=np.float64)
        self.wall = 0.0
        self.cpu = 0.0
        self.labels = 0
        self.episodes = 0
        self.restart(seed)

    def state(self) -> np.ndarray:
        d = self.env.unwrapped.data  # type: ignore[attr-defined]
        return np.concatenate([d.qpos, d.qvel, d.act])

    def restart(self, seed: int) -> None:
        self.env.reset(seed=seed)
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.t = 0
        self.episodes += 1
        self.teacher.reset(self.state())

    def step(self) -> None:
        x = self.state()
        w0, c0 = time.perf_counter(), time.process_time()
        lab = self.teacher.label(self.t, x)
        self.wall += time.perf_counter() - w0
        self.cpu += time.process_time() - c0
        self.labels += 1
        u = lab.mean + self.sigma * self.half * self.rng.standard_normal(self.half.shape)
        _, _, terminated, truncated, _ = self.env.step(u)
        self.t += 1
        if terminated or truncated:
            self.restart(self.seed + 100)


def main() -> None:
    from sb3_gps.trajopt.ilqg import ILQGSettings
    from sb3_gps.trajopt.teacher import ReplanningTeacher, TeacherSettings

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="Walker2d-v5")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--steps", type=int, default=100, help="labels per configuration")
    p.add_argument("--sigma", type=float, default=0.1)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--horizon", type=int, default=80)
    p.add_argument("--iterations", type=int, default=1)
    p.add_argument("--replan-every", type=int, default=2)
    p.add_argument("--tol", type=float, default=1e-2)
    p.add_argument("--initial-iterations", type=int, default=30)
    p.add_argument("--fd-fresh-steps", type=int, default=None, help="TeacherSettings.fd_fresh_steps")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()

    baseline = TeacherSettings(
        horizon=80, iterations_per_replan=2, replan_every=2, initial_iterations=args.initial_iterations,
        ilqg_settings=ILQGSettings(tol_rel_cost=1e-7), final_linearization=True,
    )
    new = TeacherSettings(
        horizon=args.horizon, iterations_per_replan=args.iterations, replan_every=args.replan_every,
        initial_iterations=args.initial_iterations, ilqg_settings=ILQGSettings(tol_rel_cost=args.tol),
        fd_fresh_steps=args.fd_fresh_steps,
    )
    lanes = {
        name: Lane(args.env, ReplanningTeacher.for_env(args.env, s, n_threads=args.threads), args.seed, args.sigma)
        for name, s in (("baseline", baseline), ("new", new))
    }
    for _ in range(args.steps):
        for lane in lanes.values():
            lane.step()
    rows: dict[str, Any] = {}
    for name, lane in lanes.items():
        tm = lane.teacher.timings
        rows[name] = {
            "states_per_second": lane.labels / lane.wall,
            "cpu_s_per_state": lane.cpu / lane.labels,
            "replans": tm.replans,
            "per_replan_s": tm.per_replan(),
            "episodes": lane.episodes,
        }
        print(
            f"{name:9s} {args.env}: {rows[name]['states_per_second']:.2f} labelled states/s (wall), "
            f"{rows[name]['cpu_s_per_state']:.3f} CPU s per state, {tm.replans} replans, "
            f"{lane.episodes} episode(s), per replan {tm.per_replan()}"
        )
    speedup = rows["new"]["states_per_second"] / rows["baseline"]["states_per_second"]
    cpu_speedup = rows["baseline"]["cpu_s_per_state"] / rows["new"]["cpu_s_per_state"]
    print(f"new / baseline throughput: {speedup:.2f}x wall, {cpu_speedup:.2f}x CPU time ({args.threads} thread(s))")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        config = {k: v for k, v in vars(args).items() if k != "out"}
        result = {"config": config, "rows": rows, "speedup_wall": speedup, "speedup_cpu": cpu_speedup}
        args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
