"""Linearization cost against the physical limit, and the iLQG iteration breakdown.

1. ``MujocoDynamics.linearize`` at T = 500 divided by the time of the same number of raw physics steps
   (``T * (ndx + nu + 1)`` initial states, ``frame_skip`` steps each) through ``mujoco.rollout`` on the same
   threads, measured in the same run. Goal: <= 1.10. The same ratio for the short windows of the
   replanning teacher (``--short-T``, default H = 40, 80, 100 on Hopper-v5 and Walker2d-v5). Goal: <= 1.15.
   Each ratio is the median over ``--reps`` interleaved pairs (raw, linearize) of the pair's ratio, in wall
   time and in process CPU time (the CPU-time ratio is the one to trust on a machine shared with other
   jobs, where wall time also measures the neighbours).
2. The iterations of one iLQG solve on Walker2d-v5 split into FD / backward pass / line search; mean
   iteration time divided by the time of one FD expansion. Goal: <= 1.5.

Run: ``.venv/bin/python benchmarks/bench_linearize.py [--reps 5] [--threads N] [--out runs/bench]``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np


def _median_time(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def bench_linearize(env_id: str, T: int, reps: int, threads: int) -> dict[str, float]:
    import mujoco
    from mujoco import rollout as mj_rollout

    from sb3_gps.dynamics import MujocoDynamics

    dyn = MujocoDynamics.from_env(env_id, n_threads=threads)
    rng = np.random.default_rng(0)
    x0 = dyn.initial_state(seed=0)
    U = rng.uniform(-0.3, 0.3, (T, dyn.nu))
    X, W = dyn.rollout(x0, U, return_warmstart=True)
    P = dyn.ndx + dyn.nu + 1
    n = T * P
    # The baseline: the same batch of full-physics states and controls, simulated with nothing around it, by
    # a rollout object and per-thread data of its own (as many threads as the dynamics use).
    init = np.repeat(dyn.full_physics_states(X[:T]), P, axis=0)
    controls = np.repeat(np.repeat(U, P, axis=0)[:, None], dyn.frame_skip, axis=1)
    warm = np.repeat(W[:T], P, axis=0)
    out = np.empty((n, dyn.frame_skip, dyn.nstate))
    models = [dyn.model] * n
    raw_rollout = mj_rollout.Rollout(nthread=dyn.n_threads)
    raw_datas = [mujoco.MjData(dyn.model) for _ in range(dyn.n_threads)]

    def raw() -> None:
        raw_rollout.rollout(
            models, raw_datas, init, controls, nstep=dyn.frame_skip,
            initial_warmstart=warm, state=out, skip_checks=True,
        )

    def lin() -> None:
        dyn.linearize(X, U, warmstart=W[:T])

    lin()
    raw()  # warm up both
    wall: list[float] = []
    cpu: list[float] = []
    raw_wall: list[float] = []
    for _ in range(reps):  # interleaved pairs, so machine noise hits both alike
        w0, c0 = time.perf_counter(), time.process_time()
        raw()
        w1, c1 = time.perf_counter(), time.process_time()
        lin()
        w2, c2 = time.perf_counter(), time.process_time()
        wall.append((w2 - w1) / (w1 - w0))
        cpu.append((c2 - c1) / max(c1 - c0, 1e-9))
        raw_wall.append(w1 - w0)
    raw_rollout.close()
    dyn.close()
    r = float(np.median(raw_wall))
    return {
        "env": env_id,
        "T": T,
        "batch": n,
        "raw_s": r,
        "linearize_s": r * float(np.median(wall)),
        "ratio": float(np.median(wall)),
        "cpu_ratio": float(np.median(cpu)),
    }


def bench_ilqg_iteration(
    T: int, threads: int, iterations: int, init: Path | None, from_last: bool, batch: int
) -> dict[str, float]:
    """Time the iterations of one iLQG solve: expansion (FD), backward pass and batched line search.

    Starts from the controls saved in ``init`` (a refined walking run from ``plan_locomotion.py``, i.e.
    near convergence) or, without one, from zero controls (early iterations on a falling walker).
    """
    from sb3_gps.costs import LocomotionCost
    from sb3_gps.dynamics import MujocoDynamics
    from sb3_gps.trajopt import ILQG, ILQGSettings

    env_id = "Walker2d-v5"
    dyn = MujocoDynamics.from_env(env_id, n_threads=threads)
    cost = LocomotionCost.for_env(env_id)
    x0 = dyn.nominal_initial_state()
    U = np.zeros((T, dyn.nu))
    if init is not None and init.exists():
        saved = np.load(init)
        x0, U = saved["x0"], saved["U"][:T]
    solver = ILQG(dyn, cost, ILQGSettings(line_search_from_last=from_last, line_search_batch=batch))
    solver.solve(x0, U, max_iter=1, compute_controller=False)  # one-off allocations
    res = solver.solve(x0, U, max_iter=iterations, compute_controller=False)
    n_it = len(res.iterations)
    # FD time of one expansion, measured on its own on the final trajectory.
    X = dyn.rollout(x0, res.U)
    fd = _median_time(lambda: solver.expand(X, res.U), 3)
    tm = res.timing
    dyn.close()
    it = (tm.fd + tm.backward + tm.line_search) / n_it
    return {
        "env": env_id, "T": T, "iterations": n_it, "fd_s": fd, "backward_s": tm.backward / n_it,
        "line_search_s": tm.line_search / n_it, "iteration_s": it, "iteration_over_fd": it / fd,
        # An iteration that does expand: one FD plus the mean backward pass and line search.
        "full_iteration_over_fd": 1.0 + (tm.backward + tm.line_search) / n_it / fd,
        "line_search_rollouts": float(np.mean([i.candidates for i in res.iterations])),
        "accepted": int(sum(i.alpha is not None for i in res.iterations)),
        "start": str(init) if init is not None and init.exists() else "zero controls",
        "line_search": "from last alpha" if from_last else "Tassa order",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--T", type=int, default=500)
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--envs", nargs="*", default=["Hopper-v5", "Walker2d-v5", "Humanoid-v5"])
    parser.add_argument("--short-T", type=int, nargs="*", default=[40, 80, 100], help="teacher window lengths")
    parser.add_argument("--short-envs", nargs="+", default=["Hopper-v5", "Walker2d-v5"])
    parser.add_argument("--short-reps", type=int, default=15)
    parser.add_argument("--skip-ilqg", action="store_true")
    parser.add_argument("--ilqg-iterations", type=int, default=8)
    parser.add_argument("--line-search-batch", type=int, default=4)
    parser.add_argument(
        "--ilqg-init", type=Path, default=Path("runs/plan_locomotion/Walker2d-v5.npz"),
        help="saved x0/U to start the iLQG timing from (zero controls if missing)",
    )
    parser.add_argument("--out", type=Path, default=Path("runs/bench"))
    args = parser.parse_args()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

    results: dict[str, object] = {"threads": args.threads, "linearize": [], "short_windows": [], "ilqg": None}
    header = f"{'env':<14}{'T':>5}{'batch':>8}{'raw rollout s':>15}{'linearize s':>13}{'ratio':>8}{'cpu ratio':>11}"
    print(f"threads={args.threads}")
    print(header)

    def show(row: dict[str, float]) -> None:
        print(
            f"{row['env']:<14}{row['T']:>5}{row['batch']:>8}{row['raw_s']:>15.3f}{row['linearize_s']:>13.3f}"
            f"{row['ratio']:>8.3f}{row['cpu_ratio']:>11.3f}"
        )

    for env_id in args.envs:
        row = bench_linearize(env_id, args.T, args.reps, args.threads)
        results["linearize"].append(row)  # type: ignore[union-attr]
        show(row)
    for env_id in args.short_envs:
        for T in args.short_T:
            row = bench_linearize(env_id, T, args.short_reps, args.threads)
            results["short_windows"].append(row)  # type: ignore[union-attr]
            show(row)
    if not args.skip_ilqg:
        results["ilqg"] = []
        # Early iterations (from zero controls) accept a large step in the first candidate batch; near
        # convergence (from a refined walking plan) line searches fail more and roll out all 11 alphas.
        for init, from_last in ((None, False), (args.ilqg_init, False), (None, True), (args.ilqg_init, True)):
            row = bench_ilqg_iteration(
                args.T, args.threads, args.ilqg_iterations, init, from_last, args.line_search_batch
            )
            results["ilqg"].append(row)  # type: ignore[union-attr]
            print(
                f"iLQG on {row['env']} T={row['T']} from {row['start']} ({row['line_search']}): "
                f"FD {row['fd_s']:.3f} s, "
                f"backward {row['backward_s']:.3f} s, line search {row['line_search_s']:.3f} s, iteration "
                f"{row['iteration_s']:.3f} s, iteration/FD = {row['iteration_over_fd']:.3f} "
                f"(full iteration incl. one FD: {row['full_iteration_over_fd']:.3f}; "
                f"mean over {row['iterations']} iterations, {row['accepted']} accepted; "
                f"{row['line_search_rollouts']:.1f} candidate rollouts per line search)"
            )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_linearize.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
