"""Running a suite: one deterministic directory and one atomic result per run, resumable, in parallel.

A run's directory is ``OUT/suite/env/algo/seedN`` (:attr:`RunSpec.run_dir`): the final ``model.zip``
(:func:`load_run_model` loads it back), TensorBoard logs and ``result.json``, which records the training start's
``qpos``/``qvel`` so that the policy can be re-evaluated from it (:func:`sb3_gps.evaluation.evaluate_from_state`).
In suites with the thesis' measure (``EvalSettings.training_start_samples``) a GPS run also records what the
thesis' figures and bars need (``extra.thesis``, :class:`TrainingStartCurve`). ``result.json`` is written
once, at the end, to a temporary file that is then ``os.replace``-d into place, so a result is either
complete or absent. A run with a result is never run again; one without (interrupted) resumes from its
``checkpoint.zip`` if its algorithm writes one (PPO, A2C, SAC, MPCGuidedGPS: :mod:`sb3_gps.bench.checkpoint`),
and is otherwise cleared and run from the start. Executors: in-process (``jobs=1``), a ``spawn`` process
pool (``jobs>1``, each worker single-threaded) and Ray (:mod:`sb3_gps.bench.ray_executor`).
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
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

from sb3_gps.bench.config import Budget, GPSSettings, RunSpec
from sb3_gps.bench.evaluation import (
    InitialExample,
    StartSamples,
    env_steps,
    episode_result,
    evaluate_start_episodes,
    iterations,
    model_predictor,
    sample_guiding_distribution,
    sim_steps,
    summarize,
    training_start_state,
)
from sb3_gps.bench.hyperparameters import constructor_settings
from sb3_gps.bench.processes import SINGLE_THREAD_ENV, single_threaded_pool
from sb3_gps.bench.registry import ALGORITHMS, Suite
from sb3_gps.dynamics.base import Array
from sb3_gps.evaluation import StartStateEpisode

if TYPE_CHECKING:
    from sb3_gps.bench.callbacks import BenchCallback
    from sb3_gps.bench.evaluation import EvalSummary

logger = logging.getLogger(__name__)

RESULT_VERSION = 2
"""Version of the ``result.json`` layout (2: ``training_start``, ``conditions``, ``model`` and ``extra.thesis``)."""

MODEL_FILE = "model.zip"
"""The run's final model, beside its ``result.json``."""

EPISODE_FILE = "training_start_episode.npz"
"""A thesis run's first training-start episode of its final policy (``states``, ``actions``, ``noise_seed``),
beside its ``result.json``: what the report's GIF shows."""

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
    train_gps_on_stock_cost: bool = False,
    progress: bool = False,
    plan_cache: bool = True,
    checkpoint_every_seconds: float | None = RunSpec.checkpoint_every_seconds,
) -> list[RunSpec]:
    """The runs of a suite, in order env, algo, sweep point (``Suite.hidden_sweep``), seed; each env's runs get
    its GPS and evaluation settings (:meth:`~sb3_gps.bench.registry.Suite.gps_for`,
    :meth:`~sb3_gps.bench.registry.Suite.evaluation_for`).

    :param suite: the suite.
    :param out: the benchmark's root directory.
    :param envs: a subset of envs (default: the suite's; others are allowed).
    :param algos: a subset of registered algorithms (default: the suite's).
    :param seeds: number of seeds (default: the suite's).
    :param budget: the budget of every run (default: the suite's).
    :param train_on_gps_cost: train the SB3 baselines on ``-(GPS cost)`` (GPS runs are unaffected).
    :param train_gps_on_stock_cost: train the GPS-family runs on minus the stock reward (SB3 runs are
        unaffected; :attr:`RunSpec.train_gps_on_stock_cost`).
    :param progress: show a per-run progress bar (in-process runs).
    :param plan_cache: share planned initial distributions between the GPS-family runs under ``out``
        (:attr:`RunSpec.plan_cache`).
    :param checkpoint_every_seconds: least training seconds between two checkpoints of a resumable SB3 run,
        or ``None`` for no checkpoints (:attr:`RunSpec.checkpoint_every_seconds`).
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

    def points(env: str) -> list[tuple[GPSSettings, str]]:
        """The sweep axis: one (settings, label suffix) per point, or the env's settings alone."""
        gps = suite.gps_for(env)
        return [(replace(gps, hidden=(h,)), f"h{h}") for h in suite.hidden_sweep] or [(gps, "")]

    return [
        RunSpec(
            suite=suite.name,
            env_id=env,
            algo=algo,
            seed=seed,
            budget=budget,
            evaluation=suite.evaluation_for(env),
            gps=gps,
            train_on_gps_cost=train_on_gps_cost and ALGORITHMS[algo].family == "sb3",
            train_gps_on_stock_cost=train_gps_on_stock_cost and ALGORITHMS[algo].family == "gps",
            out=Path(out),
            progress=progress,
            variant=variant,
            plan_cache=plan_cache,
            checkpoint_every_seconds=checkpoint_every_seconds,
        )
        for env in (tuple(envs) if envs else suite.envs)
        for algo in algos
        for gps, variant in points(env)
        for seed in range(suite.seeds if seeds is None else seeds)
    ]


def _state_record(env_id: str, x: Array) -> dict[str, list[float]]:
    """``{"qpos": [...], "qvel": [...]}`` of a state ``[qpos, qvel, ...]`` of ``env_id``."""
    env = gym.make(env_id)
    nq, nv = int(env.unwrapped.model.nq), int(env.unwrapped.model.nv)  # type: ignore[attr-defined]
    env.close()
    return {"qpos": [float(v) for v in x[:nq]], "qvel": [float(v) for v in x[nq : nq + nv]]}


def training_start(model: BaseAlgorithm, spec: RunSpec) -> tuple[Array, dict[str, Any]]:
    """The run's training start ``[qpos, qvel]`` and its ``result.json`` record.

    A GPS-family run starts where its class planned its first condition (``model.conditions[0]``); the other
    runs at the reset state of ``EvalSettings.training_start_seed``, the GPS classes' default first condition.

    :param model: the run's model.
    :param spec: the run.
    :return: the state and ``{"qpos", "qvel", "source", "reset_seed"}``.
    """
    if ALGORITHMS[spec.algo].family == "gps":
        x = np.asarray(model.conditions[0], dtype=np.float64)  # type: ignore[attr-defined]
        source = "the GPS class' first condition (model.conditions[0])"
    else:
        x = training_start_state(spec.env_id, spec.evaluation)
        source = "the env's reset state of training_start_seed"
    record = {**_state_record(spec.env_id, x), "source": source, "reset_seed": spec.evaluation.training_start_seed}
    return np.concatenate([record["qpos"], record["qvel"]]), record


class TrainingStartCurve(BaseCallback):
    """The thesis' figures' per-iteration record of a GPS run (Figs. 5.4-5.5: the cost of each iteration's policy).

    At the end of every collection phase (the initialization, then each iteration) the current deterministic
    policy runs its ``settings.training_start_samples`` episodes from the training start
    (:func:`~sb3_gps.bench.evaluation.evaluate_start_episodes`), one point of ``points``. At the first, the
    first condition's initial trajectory distribution (before any GPS class adapts it) gives the initial
    example (:class:`~sb3_gps.bench.evaluation.InitialExample`) and ``guiding_samples`` guiding samples in the
    env (:func:`~sb3_gps.bench.evaluation.sample_guiding_distribution`, the same noise seeds as the policy's
    episodes first). Their wall time is added to the bench callback's ``eval_seconds``, so that it counts
    neither in the budget nor on the ``wall_s`` axis.

    :param spec: the run.
    :param start_state: the training start ``[qpos, qvel]``.
    :param bench: the run's :class:`~sb3_gps.bench.callbacks.BenchCallback` (its clock and evaluation time).
    :param guiding_samples: how many guiding samples to run (0: none).
    """

    def __init__(self, spec: RunSpec, start_state: Array, bench: BenchCallback, guiding_samples: int) -> None:
        super().__init__(verbose=0)
        self.spec = spec
        self.start_state = np.asarray(start_state, dtype=np.float64)
        self.bench = bench
        self.guiding_samples = int(guiding_samples)
        self.points: list[dict[str, Any]] = []
        self.initial_example: InitialExample | None = None
        self.guiding: StartSamples | None = None

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        t0 = time.perf_counter()
        settings, env_id = self.spec.evaluation, self.spec.env_id
        if not self.points:
            controllers = list(getattr(self.model, "controllers", []))  # the baselines without distributions: none
            if controllers:
                self.initial_example = InitialExample.of(controllers[0], env_id)
                if self.guiding_samples > 0:
                    first = settings.training_start_noise_seed
                    seeds = list(range(first, first + self.guiding_samples))
                    self.guiding = sample_guiding_distribution(controllers[0], env_id, self.start_state, seeds)
        episodes = evaluate_start_episodes(model_predictor(self.model), env_id, settings, self.start_state)
        self.points.append(
            {
                "iteration": iterations(self.model, self.bench.rollouts),
                "env_steps": env_steps(self.model),
                "sim_steps": sim_steps(self.model),
                "wall_s": self.bench.elapsed(),
                **StartSamples.of(episodes).summary(),
            }
        )
        self.bench.eval_seconds += time.perf_counter() - t0


def _ratio(value: float, reference: float | None) -> float | None:
    """``value / reference``, or ``None`` without a positive finite reference."""
    if reference is None or not np.isfinite(reference) or reference <= 0.0:
        return None
    return float(value / reference)


def thesis_record(
    spec: RunSpec,
    episodes: list[StartStateEpisode],
    final: EvalSummary,
    curve: TrainingStartCurve | None,
) -> dict[str, Any]:
    """``extra.thesis`` of a run: what the thesis' figures and the issue's bars need.

    :param spec: the run.
    :param episodes: the final policy's training-start episodes (:class:`~sb3_gps.evaluation.StartStateEpisode`).
    :param final: the final evaluation on the held-out reset seeds (:class:`~sb3_gps.bench.evaluation.EvalSummary`).
    :param curve: the run's per-iteration record, or ``None`` (runs outside the GPS family).
    :return: ``{"horizon", "policy", "held_out", "initial_example", "guiding_samples",
        "cost_ratio_initial_example", "cost_ratio_guiding", "curve", "episode_file"}`` (see
        ``docs/guides/benchmark_cli.md``).
    """
    policy = StartSamples.of(episodes)
    example = None if curve is None else curve.initial_example
    guiding = None if curve is None else curve.guiding
    return {
        "horizon": spec.evaluation.cost_horizon,
        "policy": policy.to_dict(),
        "held_out": {
            "seeds": list(spec.evaluation.seeds),
            "episodes": len(final.episodes),
            "falls": int(sum(e.fell for e in final.episodes)),
            "fall_rate": float(final.fall_rate),
        },
        "initial_example": None if example is None else example.to_dict(),
        "guiding_samples": None if guiding is None else guiding.to_dict(),
        "cost_ratio_initial_example": _ratio(policy.cost_mean, None if example is None else example.cost),
        "cost_ratio_guiding": _ratio(policy.cost_mean, None if guiding is None else guiding.cost_mean),
        "curve": [] if curve is None else curve.points,
        "episode_file": EPISODE_FILE,
    }


def load_run_model(run_dir: Path | str) -> BaseAlgorithm:
    """The final model of a finished run, loaded by the class its ``result.json`` records (``model.class``).

    A normalized SB3 baseline gets its ``vecnormalize.pkl`` statistics back (frozen), so that
    :func:`sb3_gps.evaluation.deterministic_predictor` applies them.

    :param run_dir: the run's directory (:attr:`RunSpec.run_dir`).
    :return: the model.
    :raises FileNotFoundError: if the run has no result or no model.
    :raises ValueError: for a result written before the model's class was recorded (version 1).
    """
    import importlib

    run_dir = Path(run_dir)
    result_path = run_dir / "result.json"
    if not result_path.is_file():
        raise FileNotFoundError(f"{run_dir} has no result.json: the run has not finished")
    result = json.loads(result_path.read_text())
    if "model" not in result:
        raise ValueError(f"{result_path} (version {result.get('version')}) does not record the model's class")
    module, _, name = result["model"]["class"].rpartition(".")
    cls = getattr(importlib.import_module(module), name)
    path = run_dir / result["model"]["file"]
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing")
    norm = run_dir / "vecnormalize.pkl"
    if not norm.is_file():
        model: BaseAlgorithm = cls.load(path, device="cpu")
        return model
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    env_id = result["spec"]["env_id"]
    venv = VecNormalize.load(str(norm), DummyVecEnv([lambda: gym.make(env_id)]))
    venv.training, venv.norm_reward = False, False
    model = cls.load(path, env=venv, device="cpu")
    return model


def _spec_dict(spec: RunSpec) -> dict[str, Any]:
    d = asdict(spec)
    d["out"] = str(spec.out)
    d["label"] = spec.label
    d.pop("progress")
    return d


def execute_run(spec: RunSpec, callbacks: Sequence[BaseCallback] = ()) -> dict[str, Any]:
    """Run one benchmark run to its budget, evaluate it and write its result (or return the existing one).

    Writes under :attr:`RunSpec.run_dir`: ``tb/`` (TensorBoard: the evaluation curves, see
    :mod:`sb3_gps.bench.callbacks`, and the algorithm's own logs), ``model.zip`` (the kept policy: with the
    thesis' measure the policy and settings only, ``save(training_state=False)``; and ``vecnormalize.pkl`` for
    normalized SB3 baselines), in suites with the thesis' measure
    :data:`EPISODE_FILE`, and, last and atomically, ``result.json``: the model's constructor settings under
    ``hyperparameters`` (:func:`~sb3_gps.bench.hyperparameters.constructor_settings`), the training start
    (``training_start``: ``qpos``, ``qvel``, :func:`training_start`), a GPS run's ``conditions`` (``qpos``,
    ``qvel`` of each), ``model`` (its file and class, :func:`load_run_model`) and, with the thesis' measure,
    ``extra.training_start`` (the benchmark's summary of it), ``extra.training_start_last`` (of the last policy,
    under a keep-best rule) and ``extra.thesis`` (:func:`thesis_record`).

    A resumable algorithm's run (``AlgoSpec.resumable``, with ``spec.checkpoint_every_seconds`` set and
    without the thesis' measure, whose per-iteration record is not checkpointed) writes ``checkpoint.zip``
    between collection phases and continues from it when run again after an interruption
    (:mod:`sb3_gps.bench.checkpoint`); ``result.json`` then records ``sessions`` > 1. The checkpoint is
    deleted once the result is written. Any other interrupted run is cleared and run from the start.

    :param spec: the run.
    :param callbacks: more SB3 callbacks, called after the run's own (e.g. a test's fault injection).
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

    from sb3_gps.bench import checkpoint as ckpt
    from sb3_gps.bench.callbacks import BenchCallback, EvalWriters
    from sb3_gps.callbacks import KeepBestPolicy

    run_dir = spec.run_dir
    algo = ALGORITHMS[spec.algo]
    thesis = spec.evaluation.training_start_samples > 0
    resumable = algo.resumable and spec.checkpoint_every_seconds is not None and not thesis
    resumed = ckpt.read_checkpoint(spec) if resumable else None
    if resumed is None:
        if run_dir.exists():
            logger.info("%s: clearing an interrupted run", spec.key)
            shutil.rmtree(run_dir)
        run_dir.mkdir(parents=True)
    else:
        logger.info(
            "%s: resuming from its checkpoint (session %d, %.0f s of training spent)",
            spec.key,
            resumed.sessions + 1,
            resumed.spent_s,
        )
    sessions = 1 if resumed is None else resumed.sessions + 1
    if spec.threads is not None:
        th.set_num_threads(spec.threads)
    start = time.perf_counter()
    # A resumed run's curves are rebuilt from its checkpoint: points written after it must not appear twice.
    writers = EvalWriters(run_dir / "tb", rebuild=resumed is not None)
    model: BaseAlgorithm | None = None
    try:
        model = algo.build(spec, str(run_dir / "tb"))
        hyperparameters = constructor_settings(model)
        if resumed is not None:
            model = ckpt.restore_model(model, spec, resumed, str(run_dir / "tb"))
        cb = BenchCallback(
            spec.env_id, spec.budget, spec.evaluation, writers, start, progress=spec.progress, description=spec.key
        )
        total = UNBOUNDED_TIMESTEPS
        if algo.family == "sb3" and spec.budget.sim_steps is not None:
            # Model-free: simulated steps are env steps. A resumed learn adds its num_timesteps to the total.
            total = max(spec.budget.sim_steps - model.num_timesteps, 0)
        run_callbacks: list[BaseCallback] = [cb]
        start_state, start_record = training_start(model, spec)
        curve: TrainingStartCurve | None = None
        if thesis and algo.family == "gps":
            # GPS iterations only: an SB3 baseline's collection phases are a few env steps (A2C, SAC) to a rollout.
            curve = TrainingStartCurve(spec, start_state, cb, guiding_samples=spec.gps.n_samples)
            run_callbacks.append(curve)
        keep: KeepBestPolicy | None = None
        if spec.evaluation.keep_best_seeds:
            keep = KeepBestPolicy(
                spec.env_id,
                seeds=spec.evaluation.keep_best_seeds,
                max_steps=spec.evaluation.max_steps,
                min_interval_s=spec.evaluation.keep_best_every_seconds,
                restore_at_end=False,
            )
            run_callbacks.insert(0, keep)
        if resumed is not None:
            ckpt.restore_callbacks(resumed, model, cb, keep)
            for point in cb.history:
                writers.write(point)
            run_callbacks.insert(0, ckpt.RestoreRandomStates(resumed.random_states, resumed.torch_random_state))
        if resumable:
            every_s = float(spec.checkpoint_every_seconds)  # type: ignore[arg-type]
            run_callbacks.append(ckpt.Checkpointer(spec, cb, keep, every_s, sessions, resumed is not None))
        model.learn(
            total,
            callback=[*run_callbacks, *callbacks],
            tb_log_name="train",
            reset_num_timesteps=resumed is None,
        )
        train_s = cb.elapsed()  # periodic evaluations excluded, as in the budget
        if cb.stopped_by is None:
            cb.stopped_by = "total_timesteps"

        extra: dict[str, Any] = {}
        if keep is not None:
            if thesis:
                # The thesis plots each iteration's own policy; with one training condition the kept policy
                # (chosen from other starts) can be the first one, so the last is measured too, before it goes.
                last = evaluate_start_episodes(model_predictor(model), spec.env_id, spec.evaluation, start_state)
                extra["training_start_last"] = summarize(tuple(episode_result(e) for e in last)).to_dict()
            keep.restore_best()
        final = cb.evaluate_now(None)
        if thesis:  # the policy only: a thesis run is not resumed, and its stored samples are megabytes
            model.save(run_dir / MODEL_FILE, training_state=False)  # type: ignore[call-arg]
        else:
            model.save(run_dir / MODEL_FILE)
        venv = model.get_env()
        if venv is not None and hasattr(venv, "obs_rms"):
            venv.save(str(run_dir / "vecnormalize.pkl"))  # type: ignore[attr-defined]
        if algo.family == "gps":
            guiding = model.nominal_trajectory_costs()  # type: ignore[attr-defined]
            if guiding:  # the baselines without trajectory distributions have none
                extra["guiding_cost"] = float(np.mean(guiding))
        if thesis:
            episodes = evaluate_start_episodes(model_predictor(model), spec.env_id, spec.evaluation, start_state)
            extra["training_start"] = summarize(tuple(episode_result(e) for e in episodes)).to_dict()
            extra["thesis"] = thesis_record(spec, episodes, final, curve)
            first = episodes[0]
            np.savez_compressed(
                run_dir / EPISODE_FILE,
                states=first.rollout.states[: first.horizon + 1],
                actions=first.rollout.actions[: first.horizon],
                noise_seed=first.noise_seed,
            )
        conditions = (
            [_state_record(spec.env_id, x) for x in np.asarray(model.conditions)]  # type: ignore[attr-defined]
            if algo.family == "gps"
            else None
        )

        result = {
            "version": RESULT_VERSION,
            "spec": _spec_dict(spec),
            "hyperparameters": hyperparameters,
            "family": algo.family,
            "stopped_by": cb.stopped_by,
            "train_wall_s": train_s,
            "periodic_eval_wall_s": cb.eval_seconds_before + cb.eval_seconds,
            "sessions": sessions,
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
            "training_start": start_record,
            "conditions": conditions,
            "model": {"file": MODEL_FILE, "class": f"{type(model).__module__}.{type(model).__qualname__}"},
            "extra": extra,
            "host": platform.node(),
            "pid": os.getpid(),
            "threads": {"torch": th.get_num_threads(), **{k: os.environ.get(k) for k in SINGLE_THREAD_ENV}},
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
    finally:
        writers.close()
        close_executor = getattr(model, "close_executor", None)
        if close_executor is not None:
            close_executor()  # an MPCGuidedGPS' label workers, if any
    write_json_atomic(spec.result_path, result)
    (run_dir / ckpt.CHECKPOINT_FILE).unlink(missing_ok=True)  # the result supersedes it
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
