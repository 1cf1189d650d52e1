"""Teacher throughput: against the issue's baseline configuration (``--mode lanes``, the default), or of
MPCGuidedGPS's parallel labelling with 1, 2, ... workers (``--mode workers``), measured in the same run.

``--mode lanes``: two :class:`~sb3_gps.trajopt.teacher.ReplanningTeacher` configurations label the states of
their own stock env, in lock-step (one label and one ``env.step`` each, alternately), from the same reset seed
with the same exploration noise, so machine noise hits both alike. Only ``label`` time counts (the first
window of each episode, planned by ``reset``, is excluded). A teacher whose env terminates restarts from the
next seed. Reported: labelled states per second of wall time for each configuration (lower bounds on a shared
machine), and the ratio ``new / baseline`` in wall time and in process CPU time.

* baseline (the issue's probe): ``H = 80``, ``k = 2`` iterations per replanning with the extra
  linearization of ``compute_controller=True`` (``final_linearization``), replanning every ``r = 2`` steps;
* new: the settings given on the command line (default ``H = 80, k = 1, r = 2``, no extra linearization).

``--mode workers``: one labelling of ``--conditions`` pure-teacher episodes of ``--episode-steps`` steps
(:meth:`~sb3_gps.algos.mpc_guided.MPCGuidedGPS.label_conditions`, the new settings above), once per worker
count of ``--workers`` (default 1 and 2) on ``--executor`` (``process`` or ``ray``), with the workers started
before the clock runs. Reported: labelled states per second of wall time, the speedup over the first worker
count, the mean task (episode) time, and whether every run gave the same labels bit for bit. The tasks of
one run are the same episodes whatever the worker count, so the speedup is the executor's alone (up to the
machine's other load; the issue's goal is 2 workers >= 1.8x one).

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_teacher.py --env Walker2d-v5 --steps 100
--threads 2``, or ``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_teacher.py
--mode workers --env Walker2d-v5 --conditions 4 --episode-steps 20 --workers 1 2``.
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
        space: Any = self.env.action_space  # a Box (MuJoCo envs)
        half = 0.5 * (space.high - space.low)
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


def bench_workers(args: argparse.Namespace, settings: Any) -> dict[str, Any]:
    """``--mode workers``: one labelling per worker count; returns the rows and the speedups."""
    from sb3_gps import MPCGuidedGPS
    from sb3_gps.algos.label_executor import RayLabelExecutor

    rows: dict[str, Any] = {}
    reference: list[np.ndarray] | None = None
    identical = True
    for workers in args.workers:
        executor: Any = RayLabelExecutor(n_workers=workers) if args.executor == "ray" else "process"
        model = MPCGuidedGPS(
            "MlpPolicy",
            args.env,
            teacher_settings=settings,
            n_conditions=args.conditions,
            horizon=args.episode_steps,
            condition_seed=args.seed,
            temperature=1.0,  # no calibration: only the labelling is timed
            seed=args.seed,
            n_threads=1,
            executor=executor,
            n_workers=None if args.executor == "ray" else workers,
        )
        try:
            model.label_executor.start()  # worker start-up is not labelling
            batch = model.label_conditions(0, beta=1.0)
        finally:
            model.close_executor()
            if args.executor == "ray":
                import ray

                ray.shutdown()  # the next worker count starts its own local Ray
        labels = [np.concatenate([getattr(ep, f) for ep in batch.episodes]) for f in ("obs", "mean", "precision")]
        if reference is None:
            reference = labels
        else:
            identical &= all(np.array_equal(a, b) for a, b in zip(reference, labels, strict=True))
        rows[str(workers)] = {
            "workers": workers,
            "labels": batch.labels,
            "wall_s": batch.wall_s,
            "states_per_second": batch.labels / batch.wall_s,
            "task_s": batch.task_seconds,
            "mean_task_s": float(np.mean(batch.task_seconds)),
            # The share of workers x wall the tasks kept busy: 1 unless the executor idles (contention on the
            # machine slows the tasks themselves instead, which the mean task time shows).
            "occupancy": sum(batch.task_seconds) / (workers * batch.wall_s),
            "label_s_per_state": batch.timings.label_s / max(batch.timings.steps, 1),
            "initial_plan_s": batch.timings.initial_s / max(batch.timings.initial_plans, 1),
            "episode_steps": [ep.steps for ep in batch.episodes],
        }
        row = rows[str(workers)]
        print(
            f"{workers:3d} worker(s) {args.env}: {row['states_per_second']:.2f} labelled states/s "
            f"(wall; {batch.labels} labels in {batch.wall_s:.1f} s), mean task {row['mean_task_s']:.1f} s "
            f"(first window {row['initial_plan_s']:.2f} s, {row['label_s_per_state']:.3f} s per label), "
            f"occupancy {row['occupancy']:.2f}, episode steps {row['episode_steps']}"
        )
    first = rows[str(args.workers[0])]["states_per_second"]
    speedups = {w: row["states_per_second"] / first for w, row in rows.items()}
    print(
        f"speedup over {args.workers[0]} worker(s): "
        + ", ".join(f"{w} workers {v:.2f}x" for w, v in speedups.items())
        + f"; labels identical across worker counts: {identical} ({args.executor} executor)"
    )
    return {"rows": rows, "speedups": speedups, "labels_identical": identical}


def main() -> None:
    from sb3_gps.trajopt.ilqg import ILQGSettings
    from sb3_gps.trajopt.teacher import ReplanningTeacher, TeacherSettings

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mode", choices=("lanes", "workers"), default="lanes")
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
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="--mode workers: worker counts")
    p.add_argument("--conditions", type=int, default=4, help="--mode workers: episodes (tasks) per labelling")
    p.add_argument("--episode-steps", type=int, default=20, help="--mode workers: the longest episode")
    p.add_argument("--executor", choices=("process", "ray"), default="process", help="--mode workers")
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
    if args.mode == "workers":
        result = bench_workers(args, new)
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "out"}
            args.out.write_text(json.dumps({"config": config, **result}, indent=2))
        return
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
