"""Running a suite: one deterministic directory and one atomic result per run, resumable, in parallel.

A run's directory is ``OUT/suite/env/algo/seedN`` (:attr:`RunSpec.run_dir`). Its ``result.json`` is written
once, at the end, to a temporary file that is then ``os.replace``-d into place, so a result is either
complete or absent. A run with a result is never run again; one without (interrupted) is cleared and run
from the start. Executors: in-process (``jobs=1``), a ``spawn`` process pool (``jobs>1``, each worker
single-threaded) and Ray (:mod:`sb3_gps.bench.ray_executor`).
"""

from __future__ import annotations

import json
import logging
import os
import platform
import shutil
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import as_completed
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from sb3_gps.bench.config import Budget, RunSpec
from sb3_gps.bench.hyperparameters import constructor_settings
from sb3_gps.bench.processes import SINGLE_THREAD_ENV, single_threaded_pool
from sb3_gps.bench.registry import ALGORITHMS, Suite

logger = logging.getLogger(__name__)

RESULT_VERSION = 1
"""Version of the ``result.json`` layout."""

UNBOUNDED_TIMESTEPS = 10**12
"""``total_timesteps`` passed to ``learn`` when the budget callback, not SB3, stops the run."""


def write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` as JSON to ``path`` atomically (temp file in the same folder, then ``os.replace``).

    :param path: destination.
    :param data: JSON-serializable data.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2, allow_nan=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_result(spec: RunSpec) -> dict[str, Any] | None:
    """The finished result of a run, or ``None`` if it has not finished.

    :param spec: the run.
    """
    if not spec.result_path.is_file():
        return None
    data: dict[str, Any] = json.loads(spec.result_path.read_text())
    return data


def plan_runs(
    suite: Suite,
    out: Path,
    envs: Sequence[str] | None = None,
    algos: Sequence[str] | None = None,
    seeds: int | None = None,
    budget: Budget | None = None,
    train_on_gps_cost: bool = False,
    progress: bool = False,
    plan_cache: bool = True,
) -> list[RunSpec]:
    """The runs of a suite, in order env, algo, sweep point (``Suite.hidden_sweep``), seed.

    :param suite: the suite.
    :param out: the benchmark's root directory.
    :param envs: a subset of envs (default: the suite's; others are allowed).
    :param algos: a subset of registered algorithms (default: the suite's).
    :param seeds: number of seeds (default: the suite's).
    :param budget: the budget of every run (default: the suite's).
    :param train_on_gps_cost: train the SB3 baselines on ``-(GPS cost)`` (GPS runs are unaffected).
    :param progress: show a per-run progress bar (in-process runs).
    :param plan_cache: share planned initial distributions between the GPS-family runs under ``out``
        (:attr:`RunSpec.plan_cache`).
    :return: the run specs.
    :raises KeyError: for an unregistered algorithm.
    """
    algos = tuple(algos) if algos else suite.algos
    for a in algos:
        if a not in ALGORITHMS:
            raise KeyError(f"unknown algorithm {a!r}; registered: {sorted(ALGORITHMS)}")
    budget = budget or suite.budget
    tiny = [a for a in algos if a in ("a2c", "sac")]
    if budget.max_iterations is not None and tiny:
        logger.warning(
            "the budget's max_iterations=%d counts collection phases of %s (5 env steps for A2C, 1 for SAC)",
            budget.max_iterations,
            ", ".join(tiny),
        )
    # The sweep axis: one (settings, label suffix) per point, or the suite's settings alone.
    points = [(replace(suite.gps, hidden=(h,)), f"h{h}") for h in suite.hidden_sweep] or [(suite.gps, "")]
    return [
        RunSpec(
            suite=suite.name,
            env_id=env,
            algo=algo,
            seed=seed,
            budget=budget,
            evaluation=suite.evaluation,
            gps=gps,
            train_on_gps_cost=train_on_gps_cost and ALGORITHMS[algo].family == "sb3",
            out=Path(out),
            progress=progress,
            variant=variant,
            plan_cache=plan_cache,
        )
        for env in (tuple(envs) if envs else suite.envs)
        for algo in algos
        for gps, variant in points
        for seed in range(suite.seeds if seeds is None else seeds)
    ]


def _spec_dict(spec: RunSpec) -> dict[str, Any]:
    d = asdict(spec)
    d["out"] = str(spec.out)
    d["label"] = spec.label
    d.pop("progress")
    return d


def execute_run(spec: RunSpec) -> dict[str, Any]:
    """Run one benchmark run to its budget, evaluate it and write its result (or return the existing one).

    Writes under :attr:`RunSpec.run_dir`: ``tb/`` (TensorBoard: the evaluation curves, see
    :mod:`sb3_gps.bench.callbacks`, and the algorithm's own logs), ``model.zip`` (and ``vecnormalize.pkl``
    for normalized SB3 baselines) and, last and atomically, ``result.json`` (with the model's constructor
    settings under ``hyperparameters``, :func:`~sb3_gps.bench.hyperparameters.constructor_settings`).

    :param spec: the run.
    :return: the result (with ``"skipped": True`` when it had finished before).
    """
    done = load_result(spec)
    if done is not None:
        if done.get("spec", {}).get("budget") != asdict(spec.budget):
            logger.warning(
                "%s finished earlier with budget %s; not re-run", spec.key, done.get("spec", {}).get("budget")
            )
        return {**done, "skipped": True}
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_gps.bench.callbacks import BenchCallback, EvalWriters
    from sb3_gps.callbacks import KeepBestPolicy

    run_dir = spec.run_dir
    if run_dir.exists():
        logger.info("%s: clearing an interrupted run", spec.key)
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    if spec.threads is not None:
        th.set_num_threads(spec.threads)
    start = time.perf_counter()
    algo = ALGORITHMS[spec.algo]
    writers = EvalWriters(run_dir / "tb")
    try:
        model = algo.build(spec, str(run_dir / "tb"))
        hyperparameters = constructor_settings(model)
        cb = BenchCallback(
            spec.env_id, spec.budget, spec.evaluation, writers, start, progress=spec.progress, description=spec.key
        )
        total = UNBOUNDED_TIMESTEPS
        if algo.family == "sb3" and spec.budget.sim_steps is not None:
            total = spec.budget.sim_steps  # model-free: simulated steps are env steps
        callbacks: list[BaseCallback] = [cb]
        keep: KeepBestPolicy | None = None
        if spec.evaluation.keep_best_seeds:
            keep = KeepBestPolicy(
                spec.env_id,
                seeds=spec.evaluation.keep_best_seeds,
                max_steps=spec.evaluation.max_steps,
                min_interval_s=spec.evaluation.keep_best_every_seconds,
                restore_at_end=False,
            )
            callbacks.insert(0, keep)
        model.learn(total, callback=callbacks, tb_log_name="train")
        train_s = cb.elapsed()  # periodic evaluations excluded, as in the budget
        if cb.stopped_by is None:
            cb.stopped_by = "total_timesteps"
        from sb3_gps.bench.evaluation import (
            env_steps,
            evaluate_training_start,
            iterations,
            model_predictor,
            sim_steps,
        )

        extra: dict[str, Any] = {}
        if keep is not None:
            if spec.evaluation.training_start_samples > 0:
                # The thesis plots each iteration's own policy; with one training condition the kept policy
                # (chosen from other starts) can be the first one, so the last is measured too, before it goes.
                extra["training_start_last"] = evaluate_training_start(
                    model_predictor(model), spec.env_id, spec.evaluation
                ).to_dict()
            keep.restore_best()
        final = cb.evaluate_now(None)
        model.save(run_dir / "model")
        venv = model.get_env()
        if venv is not None and hasattr(venv, "obs_rms"):
            venv.save(str(run_dir / "vecnormalize.pkl"))  # type: ignore[attr-defined]
        if algo.family == "gps":
            guiding = model.nominal_trajectory_costs()  # type: ignore[attr-defined]
            if guiding:  # the baselines without trajectory distributions have none
                extra["guiding_cost"] = float(np.mean(guiding))
        if spec.evaluation.training_start_samples > 0:
            extra["training_start"] = evaluate_training_start(
                model_predictor(model), spec.env_id, spec.evaluation
            ).to_dict()

        result = {
            "version": RESULT_VERSION,
            "spec": _spec_dict(spec),
            "hyperparameters": hyperparameters,
            "family": algo.family,
            "stopped_by": cb.stopped_by,
            "train_wall_s": train_s,
            "periodic_eval_wall_s": cb.eval_seconds,
            "env_steps": env_steps(model),
            "sim_steps": sim_steps(model),
            "iterations": iterations(model, cb.rollouts),
            "final": final.to_dict(),
            "policy_kept": (
                {"rule": "last"}
                if keep is None
                else {"rule": "best", "position": keep.best_iteration, "selection_return": keep.best_return}
            ),
            "history": [asdict(p) for p in cb.history],
            "extra": extra,
            "host": platform.node(),
            "pid": os.getpid(),
            "threads": {"torch": th.get_num_threads(), **{k: os.environ.get(k) for k in SINGLE_THREAD_ENV}},
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
    finally:
        writers.close()
    write_json_atomic(spec.result_path, result)
    return {**result, "skipped": False}


def run_local(
    specs: Iterable[RunSpec], jobs: int = 1, on_result: Callable[[RunSpec, dict[str, Any]], None] | None = None
) -> list[dict[str, Any]]:
    """Run the specs in this process (``jobs=1``) or in ``jobs`` spawned single-threaded worker processes.

    Finished runs are skipped. In-process runs use every core (``RunSpec.threads``); with ``jobs > 1`` each
    worker runs with one thread and the per-run progress bars are off.

    :param specs: the runs.
    :param jobs: parallel processes.
    :param on_result: called with each run and its result as it finishes.
    :return: the results, in the order of ``specs``.
    :raises ValueError: if ``jobs < 1``.
    """
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    specs = list(specs)
    results: list[dict[str, Any] | None] = [None] * len(specs)
    if jobs == 1:
        for i, s in enumerate(specs):
            results[i] = execute_run(s)
            if on_result is not None:
                on_result(s, results[i])  # type: ignore[arg-type]
        return [r for r in results if r is not None]
    with single_threaded_pool(jobs) as pool:
        futures = {pool.submit(execute_run, replace(s, progress=False, threads=1)): i for i, s in enumerate(specs)}
        for fut in as_completed(futures):
            i = futures[fut]
            results[i] = fut.result()
            if on_result is not None:
                on_result(specs[i], results[i])  # type: ignore[arg-type]
    return [r for r in results if r is not None]
