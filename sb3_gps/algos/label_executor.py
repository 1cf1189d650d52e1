"""Where :class:`~sb3_gps.algos.mpc_guided.MPCGuidedGPS` runs its teacher: one task per condition's episode,
in this process (``"serial"``), in spawned worker processes (``"process"``) or as Ray tasks (``"ray"``).

A task is one labelled episode from one reset state: the replanning teacher labels every state the episode
visits (:func:`run_label_task`). Tasks are independent, so an iteration's labelling spreads over workers; the
policy fit stays in the driving process.

**Reproducibility.** A task is a pure function of its inputs: its :class:`LabelJob` (what every task of the
iteration shares: the env's spec, the cost, the teacher's settings, the policy, ``lambda``, ``beta``) and its
:class:`LabelTask` (the condition and its reset seed). Its random numbers (DAgger's coin, the exploration
noise) come from its own generator, :func:`label_generator`, seeded by ``(run seed, iteration, condition)``
and not from one stream consumed in order, so they do not depend on which worker runs which task, in which
order, or how often a task is retried. A worker rebuilds the env from its spec, checks that the compiled model
is the driving process's (:meth:`~sb3_gps.dynamics.mujoco.MujocoDynamics.model_digest`), and runs the
episode with single-threaded BLAS and torch. The results come back in condition order. So every backend gives
bit-identical labels, and hence the same policy, provided the driving process computes as the workers do:
on one machine (the same numpy, BLAS and MuJoCo kernels) and, for ``"serial"``, with one BLAS and torch thread
(``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1``; what the tests run with).

**Failures.** A worker that dies (killed, out of memory, a crash in native code) loses only the tasks it had:
the process backend sees the broken pool, starts a new one and resubmits every task that had not finished;
Ray retries the task itself (``max_retries``). A task that keeps killing its worker fails the iteration
after ``max_retries`` reruns, with an error naming its condition. Python exceptions raised by a task are not
retried (they would repeat): they propagate.

**Scaling.** With ``n`` conditions and ``w`` workers an iteration takes about ``ceil(n / w) * task time +
fit time`` (plus the unlabelled policy episodes, which run in the driving process and take a small
fraction of a labelled one). Measured on idle cores of this project's 2-core machine, Walker2d-v5: 2 worker
processes label 1.92x as fast as one (``benchmarks/bench_teacher.py --mode workers``, 60-step episodes); the
default teacher takes 0.262 s per label and 2.15 s for the first window, about 264 s per 1000-step episode;
a fit of the 64 x 64 policy about 0.17 ms per label, 33 s at the buffer's 200 000 labels. With 64 workers
and 64 conditions an iteration would take about ``1 * 264 s + 33 s`` plus 14 s of policy episodes,
5.2 minutes (10.6-12 minutes with the converged-window teacher of 1.5-1.7 labels/s per core). The derivation
and the measurements are in ``docs/algorithms/mpc_guided.md``.
"""

from __future__ import annotations

import logging
import os
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec

from sb3_gps.bench.processes import SINGLE_THREAD_ENV, single_threaded_pool
from sb3_gps.costs.base import Cost
from sb3_gps.dynamics.base import Array
from sb3_gps.dynamics.mujoco import MujocoDynamics
from sb3_gps.evaluation import forward_position_index
from sb3_gps.policies.gaussian_mlp import GaussianMlpPolicy
from sb3_gps.trajopt.teacher import ReplanningTeacher, TeacherSettings, TeacherTimings, guiding_penalty

__all__ = [
    "EXECUTOR_CHOICES",
    "Episode",
    "LabelContext",
    "LabelExecutor",
    "LabelJob",
    "LabelResult",
    "LabelTask",
    "ProcessLabelExecutor",
    "RayLabelExecutor",
    "SerialLabelExecutor",
    "label_generator",
    "make_label_executor",
    "run_episode",
    "run_label_task",
    "sum_timings",
]

logger = logging.getLogger(__name__)

EXECUTOR_CHOICES = ("serial", "process", "ray")
"""The names :func:`make_label_executor` (and ``MPCGuidedGPS(executor=...)``) accept."""


# ---------------------------------------------------------------------------------------------- what a task is
@dataclass
class Episode:
    """One episode of :func:`run_episode`.

    :param obs: observations at the labelled states ``[n, nobs]`` (none for an unlabelled episode).
    :param mean: the teacher's mean actions there ``[n, nu]``.
    :param precision: the teacher's precisions ``[n, nu, nu]``.
    :param stock_return: the env's own return over the episode.
    :param steps: steps taken.
    :param terminated: whether the env ended the episode (its health check).
    :param forward_distance: the change of the forward position (m), or NaN for envs without one.
    :param teacher_steps: steps on which the teacher's action was executed.
    """

    obs: Array
    mean: Array
    precision: Array
    stock_return: float
    steps: int
    terminated: bool
    forward_distance: float
    teacher_steps: int


@dataclass(frozen=True)
class LabelJob:
    """What every labelling task of one iteration shares (sent once per task, or once per iteration to Ray).

    :param env_spec: the env's Gymnasium spec, from which a worker makes its own env (``None`` for an env
        not made by ``gymnasium.make``: then only the serial executor can run the job).
    :param model_digest: :meth:`~sb3_gps.dynamics.mujoco.MujocoDynamics.model_digest` of the driving
        process's model; a worker whose env compiles to another model refuses the task.
    :param cost: the teacher's window cost.
    :param teacher_settings: the teacher's settings (its ``temperature`` included).
    :param policy: the current policy (the guiding term's mean and covariance, and the mixed-in actions).
    :param penalty_weight: ``temperature * lambda``, the weight of the guiding term in the unscaled cost the
        teacher plans (:func:`~sb3_gps.trajopt.teacher.guiding_penalty`).
    :param penalty_precision: the guiding term's ``Sigma_pi^{-1}`` ``[nu, nu]``: the policy's, with its std
        floored by the algorithm (:attr:`MPCGuidedGPS.guiding_std_floor <sb3_gps.algos.mpc_guided.MPCGuidedGPS>`).
    :param beta: the probability of executing the teacher's action (else the policy's).
    :param noise_scale: std of the exploration noise added to every executed action ``[nu]``.
    :param horizon: the longest episode, in steps.
    :param root_seed: the run's seed of the per-task generators (:func:`label_generator`).
    :param iteration: the iteration (0 is the initialization).
    """

    env_spec: EnvSpec | None
    model_digest: str
    cost: Cost
    teacher_settings: TeacherSettings
    policy: GaussianMlpPolicy
    penalty_weight: float
    penalty_precision: Array
    beta: float
    noise_scale: Array
    horizon: int
    root_seed: int
    iteration: int


@dataclass(frozen=True)
class LabelTask:
    """One condition's labelled episode.

    :param condition: the condition's index in the iteration (seeds its generator).
    :param reset_seed: the env's reset seed of its first state.
    """

    condition: int
    reset_seed: int


@dataclass
class LabelResult:
    """What a task returns.

    :param episode: the labelled episode.
    :param timings: the teacher's time in it (its first window included, as ``initial_s``).
    :param simulated_steps: env transitions the task simulated (the teacher's finite differences, line
        searches and rollouts, and the episode's own steps).
    :param seconds: wall seconds of the task where it ran.
    """

    episode: Episode
    timings: TeacherTimings
    simulated_steps: int
    seconds: float


@dataclass
class LabelContext:
    """The live objects a task runs on: the driving process's own (serial), or a worker's, made from the job.

    :param dynamics: the env's dynamics (its env runs the episode).
    :param teacher: the replanning teacher on ``dynamics`` (the job's cost and settings).
    """

    dynamics: MujocoDynamics
    teacher: ReplanningTeacher

    @classmethod
    def from_job(cls, job: LabelJob) -> LabelContext:
        """A fresh context for ``job``: its env made from the spec, single-threaded dynamics and its teacher.

        :param job: the iteration's job.
        :return: the context (close it with :meth:`close`).
        :raises ValueError: if the job has no env spec, or the env made from it compiles to another model than
            the driving process's (e.g. one changed after ``gymnasium.make``).
        """
        if job.env_spec is None:
            raise ValueError(
                "this executor makes each worker's env from the env's Gymnasium spec, and this env has none "
                "(it was not made by gymnasium.make); use executor='serial'"
            )
        dynamics = MujocoDynamics.from_env(gym.make(job.env_spec), n_threads=1)
        if dynamics.model_digest() != job.model_digest:
            dynamics.close()
            raise ValueError(
                f"the env made from its spec {job.env_spec.id!r} in a worker compiles to another MuJoCo model "
                "than the model's env (was the env changed after gymnasium.make?); use executor='serial'"
            )
        return cls(dynamics, ReplanningTeacher(dynamics, job.cost, job.teacher_settings))

    def close(self) -> None:
        """Stop the dynamics' threads and close the env."""
        self.dynamics.close()
        self.dynamics.env.close()


def label_generator(root_seed: int, iteration: int, condition: int) -> np.random.Generator:
    """The generator of one task: a child of the run's seed, keyed by ``(iteration, condition)``.

    Deterministic per key, so a task draws the same numbers wherever, whenever and however often it runs.

    :param root_seed: the run's seed (non-negative).
    :param iteration: the iteration (0 is the initialization).
    :param condition: the condition's index in the iteration.
    :return: the generator.
    """
    return np.random.default_rng(np.random.SeedSequence(root_seed, spawn_key=(iteration, condition)))


def run_episode(
    dynamics: MujocoDynamics,
    policy: GaussianMlpPolicy,
    reset_seed: int,
    horizon: int,
    labelling: tuple[ReplanningTeacher, LabelJob, np.random.Generator] | None = None,
) -> Episode:
    """One episode on the env of ``dynamics`` from reset seed ``reset_seed``, stopping at its termination.

    Without ``labelling``: the policy's mean acts, noise-free (the logs' policy episodes). With it, the
    teacher replans along the episode and labels every visited state; the executed action is its mean with
    probability ``job.beta`` and the policy's mean otherwise, plus Gaussian noise of std ``job.noise_scale``,
    drawn from the generator.

    :param dynamics: the env's dynamics (its env is reset and stepped; its simulated steps are counted).
    :param policy: the policy.
    :param reset_seed: the env's reset seed.
    :param horizon: the longest episode, in steps.
    :param labelling: the teacher (on ``dynamics``), the job (its guiding term, ``beta`` and noise) and the
        task's generator; ``None`` for a policy episode.
    :return: the episode.
    """
    env: Any = dynamics.env.unwrapped
    x = dynamics.initial_state(seed=reset_seed)  # resets the env
    obs = np.asarray(env._get_obs(), dtype=np.float64)
    nu = dynamics.nu
    teacher, job, rng = labelling if labelling is not None else (None, None, None)
    penalty = None
    if teacher is not None and job is not None:

        def mean(X: Array) -> Array:
            return policy.mean_numpy(dynamics.obs(X))

        def mean_and_jacobian(X: Array) -> tuple[Array, Array]:
            return policy.mean_and_state_jacobian(dynamics, X)

        penalty = guiding_penalty(
            job.penalty_weight,
            job.penalty_precision,
            mean,
            mean_and_jacobian,
            dynamics.state_add,
            teacher.settings.horizon,
        )
        teacher.reset(x, policy_penalty=penalty)
    fwd = forward_position_index(dynamics.model)
    x_start = float(x[fwd]) if fwd is not None else float("nan")
    rows_obs, rows_mean, rows_prec = [], [], []
    total, steps, teacher_steps, terminated = 0.0, 0, 0, False
    for t in range(horizon):
        a_policy = policy.mean_numpy(obs[None])[0]
        if teacher is not None and job is not None and rng is not None:
            lab = teacher.label(t, x, penalty)
            rows_obs.append(obs)
            rows_mean.append(lab.mean)
            rows_prec.append(lab.precision)
            use_teacher = bool(rng.random() < job.beta)
            action = lab.mean if use_teacher else a_policy
            teacher_steps += use_teacher
            action = action + job.noise_scale * rng.standard_normal(nu)
        else:
            action = a_policy
        obs, reward, terminated, _, _ = env.step(action)
        obs = np.asarray(obs, dtype=np.float64)
        d = env.data
        x = np.concatenate([d.qpos, d.qvel, d.act]).astype(np.float64)
        total += float(reward)
        steps += 1
        if terminated or not np.all(np.isfinite(x)):
            terminated = True
            break
    dynamics.simulated_steps += steps
    nobs = obs.shape[0]
    return Episode(
        obs=np.asarray(rows_obs).reshape(-1, nobs),
        mean=np.asarray(rows_mean).reshape(-1, nu),
        precision=np.asarray(rows_prec).reshape(-1, nu, nu),
        stock_return=total,
        steps=steps,
        terminated=bool(terminated),
        forward_distance=float(x[fwd]) - x_start if fwd is not None else float("nan"),
        teacher_steps=teacher_steps,
    )


def run_label_task(context: LabelContext, job: LabelJob, task: LabelTask) -> LabelResult:
    """One task: the condition's labelled episode on ``context``, with the task's own generator.

    :param context: the dynamics and teacher to run on.
    :param job: the iteration's job.
    :param task: the condition.
    :return: the episode, the teacher's timings and the simulation effort.
    """
    t0 = time.perf_counter()
    steps_before = context.dynamics.simulated_steps
    context.teacher.reset_timings()
    rng = label_generator(job.root_seed, job.iteration, task.condition)
    episode = run_episode(context.dynamics, job.policy, task.reset_seed, job.horizon, (context.teacher, job, rng))
    return LabelResult(
        episode=episode,
        timings=context.teacher.timings,
        simulated_steps=context.dynamics.simulated_steps - steps_before,
        seconds=time.perf_counter() - t0,
    )


def sum_timings(timings: Sequence[TeacherTimings]) -> TeacherTimings:
    """The field-wise sum of several tasks' teacher timings (seconds are worker-seconds, not wall time).

    :param timings: the tasks' timings.
    :return: their sum.
    """
    total = TeacherTimings()
    for tm in timings:
        total.fd_s += tm.fd_s
        total.backward_s += tm.backward_s
        total.line_search_s += tm.line_search_s
        total.other_s += tm.other_s
        total.replans += tm.replans
        total.fallbacks += tm.fallbacks
        total.steps += tm.steps
        total.initial_s += tm.initial_s
        total.initial_plans += tm.initial_plans
    return total


# ---------------------------------------------------------------------------------------------- the test hook
@dataclass(frozen=True)
class _CrashOnFirstAttempt:
    """Test-only fault injection: the worker that first starts condition ``condition`` exits at once
    (``os._exit``, as a killed process), and later attempts run normally. "First" is an exclusive creation
    of the file ``marker``, so it holds across processes and retries. Never used by the serial executor.

    :param marker: a path that must not exist yet.
    :param condition: the condition whose first attempt dies.
    """

    marker: str
    condition: int

    def maybe_crash(self, task: LabelTask) -> None:
        if task.condition != self.condition:
            return
        try:
            fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return  # a later attempt
        os.close(fd)
        os._exit(17)


def _run_in_worker(job: LabelJob, task: LabelTask, crash: _CrashOnFirstAttempt | None) -> LabelResult:
    """A task in a worker: a fresh context from the job (nothing carries over between tasks, so a rerun
    after a crash computes the same), then the task."""
    if crash is not None:
        crash.maybe_crash(task)
    context = LabelContext.from_job(job)
    try:
        return run_label_task(context, job, task)
    finally:
        context.close()


def _worker_ready(delay_s: float) -> int:
    """A warm-up task: its worker has imported this module (and numpy, torch, MuJoCo) once it runs."""
    time.sleep(delay_s)
    return os.getpid()


# ---------------------------------------------------------------------------------------------- the executors
class LabelExecutor(ABC):
    """Runs an iteration's labelling tasks and returns their results in task order.

    :param n_workers: the number of tasks run at once (1 for the serial executor).
    """

    name: str = ""

    def __init__(self, n_workers: int) -> None:
        if isinstance(n_workers, bool) or int(n_workers) != n_workers or n_workers < 1:
            raise ValueError(f"n_workers must be an integer >= 1, got {n_workers!r}")
        self.n_workers = int(n_workers)

    @abstractmethod
    def run(self, job: LabelJob, tasks: Sequence[LabelTask], local: LabelContext) -> list[LabelResult]:
        """Run every task of ``job``.

        :param job: the iteration's job.
        :param tasks: its tasks.
        :param local: the driving process's own context (used by the serial executor; the others build
            their own from the job).
        :return: the results, in the order of ``tasks``.
        """

    def start(self) -> None:  # noqa: B027 - a no-op unless there are workers to start
        """Start the workers now rather than at the first :meth:`run` (e.g. to keep their start-up out of a
        measurement). A no-op where there are none."""

    def close(self) -> None:  # noqa: B027 - a no-op unless there are workers to stop
        """Stop the workers (a later :meth:`run` starts new ones)."""

    def __enter__(self) -> LabelExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SerialLabelExecutor(LabelExecutor):
    """Every task in this process, in order, on the model's own dynamics and teacher (the default)."""

    name = "serial"

    def __init__(self) -> None:
        super().__init__(1)

    def run(self, job: LabelJob, tasks: Sequence[LabelTask], local: LabelContext) -> list[LabelResult]:
        """See :meth:`LabelExecutor.run`.

        :param job: the iteration's job.
        :param tasks: its tasks.
        :param local: the context the tasks run on.
        :return: the results, in task order.
        """
        return [run_label_task(local, job, task) for task in tasks]


class ProcessLabelExecutor(LabelExecutor):
    """Tasks in ``n_workers`` spawned, single-threaded worker processes
    (:func:`~sb3_gps.bench.processes.single_threaded_pool`), started at the first :meth:`run` and kept until
    :meth:`close`. A broken pool (a worker died) is replaced and the unfinished tasks resubmitted. While the
    pool lives, this process's ``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS`` and ``MKL_NUM_THREADS`` are 1,
    so that workers started later inherit them (BLAS reads them before any initializer runs).

    :param n_workers: worker processes (default: the number of cores).
    :param max_retries: how many times a task may be resubmitted after worker deaths before the iteration
        fails (default 3).
    :param _crash: test only (:class:`_CrashOnFirstAttempt`): fault injection in the workers.
    :raises ValueError: if ``n_workers < 1`` or ``max_retries < 0``.
    """

    name = "process"

    def __init__(
        self, n_workers: int | None = None, max_retries: int = 3, _crash: _CrashOnFirstAttempt | None = None
    ) -> None:
        super().__init__((os.cpu_count() or 1) if n_workers is None else n_workers)
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries}")
        self.max_retries = int(max_retries)
        self._crash = _crash
        self._stack: ExitStack | None = None
        self._pool: ProcessPoolExecutor | None = None
        #: Pools replaced after a worker died, since this executor was made (for logs and tests).
        self.restarts = 0

    def _require_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            stack = ExitStack()
            self._pool = stack.enter_context(
                single_threaded_pool(self.n_workers, logging.getLogger().getEffectiveLevel())
            )
            self._stack = stack
        return self._pool

    def start(self) -> None:
        """Start the worker processes and wait until each has imported the task's modules."""
        pool = self._require_pool()
        # Sleeping tasks, one per worker: a worker busy with one cannot take another, so every worker starts.
        list(pool.map(_worker_ready, [0.5] * self.n_workers))

    def close(self) -> None:
        """Shut the pool down (a later :meth:`run` starts a new one)."""
        if self._stack is not None:
            self._stack.close()
        self._stack, self._pool = None, None

    def run(self, job: LabelJob, tasks: Sequence[LabelTask], local: LabelContext) -> list[LabelResult]:
        """See :meth:`LabelExecutor.run`.

        :param job: the iteration's job.
        :param tasks: its tasks.
        :param local: unused (the workers make their own contexts).
        :return: the results, in task order.
        :raises RuntimeError: if a task's workers died more than ``max_retries`` times.
        """
        results: list[LabelResult | None] = [None] * len(tasks)
        attempts = [0] * len(tasks)
        unfinished = list(range(len(tasks)))
        while unfinished:
            pool = self._require_pool()
            futures: dict[Future[LabelResult], int] = {
                pool.submit(_run_in_worker, job, tasks[i], self._crash): i for i in unfinished
            }
            for i in unfinished:
                attempts[i] += 1
            broken = False
            pending = set(futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    try:
                        results[futures[future]] = future.result()
                    except BrokenProcessPool:
                        broken = True
            unfinished = [i for i in unfinished if results[i] is None]
            if broken:
                logger.warning(
                    "label worker died; restarting the pool and rerunning conditions %s",
                    [tasks[i].condition for i in unfinished],
                )
                self.close()
                self.restarts += 1
                exhausted = [tasks[i].condition for i in unfinished if attempts[i] > self.max_retries]
                if exhausted:
                    raise RuntimeError(
                        f"label workers died on every one of {self.max_retries + 1} attempts while conditions "
                        f"{exhausted} of iteration {job.iteration} ran (workers are spawned: a script that "
                        "trains must guard its entry point with `if __name__ == '__main__':`)"
                    )
        return [r for r in results if r is not None]


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as e:
        raise ImportError(
            "executor='ray' needs Ray, which is not installed: pip install 'sb3-gps[ray]' (or pip install ray)"
        ) from e
    return ray


class RayLabelExecutor(LabelExecutor):
    """Tasks as Ray tasks, one CPU each and single-threaded; Ray reruns a task whose worker died.

    Joins the running Ray if it is initialized; else starts one (``address``, or a local one with
    ``n_workers`` CPUs). The env is made in each task from its spec, so it must be importable on every node.

    :param n_workers: CPUs of a local Ray started here (default: all cores); with a cluster, its CPUs decide.
    :param address: the cluster to join when Ray is not initialized (``None``: start a local one;
        ``"auto"``: the running cluster).
    :param max_retries: Ray's reruns of a task whose worker died (default 3; Python exceptions are not
        retried).
    :param _crash: test only (:class:`_CrashOnFirstAttempt`): fault injection in the workers.
    :raises ImportError: if Ray is not installed.
    :raises ValueError: if ``n_workers < 1`` or ``max_retries < 0``.
    """

    name = "ray"

    def __init__(
        self,
        n_workers: int | None = None,
        address: str | None = None,
        max_retries: int = 3,
        _crash: _CrashOnFirstAttempt | None = None,
    ) -> None:
        super().__init__((os.cpu_count() or 1) if n_workers is None else n_workers)
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries}")
        self._ray = _import_ray()  # fail at construction, not at the first iteration
        self._explicit_workers = n_workers is not None
        self.address = address
        self.max_retries = int(max_retries)
        self._crash = _crash

    def _remote(self, fn: Any) -> Any:
        """``fn`` as a Ray task of one CPU, single-threaded, rerun up to ``max_retries`` times if its worker dies."""
        remote = self._ray.remote(num_cpus=1, max_retries=self.max_retries, retry_exceptions=False)(fn)
        return remote.options(runtime_env={"env_vars": dict(SINGLE_THREAD_ENV)})

    def _init(self) -> None:
        ray = self._ray
        if not ray.is_initialized():
            if self.address is None:
                ray.init(num_cpus=self.n_workers if self._explicit_workers else None)
            else:
                ray.init(address=self.address)

    def start(self) -> None:
        """Initialize Ray if it is not (see the class docstring), and start ``n_workers`` workers of the
        tasks' runtime environment (Ray starts them at their first task otherwise)."""
        self._init()
        ready = self._remote(_worker_ready)
        self._ray.get([ready.remote(0.5) for _ in range(self.n_workers)])

    def run(self, job: LabelJob, tasks: Sequence[LabelTask], local: LabelContext) -> list[LabelResult]:
        """See :meth:`LabelExecutor.run`.

        :param job: the iteration's job (put in Ray's object store once).
        :param tasks: its tasks.
        :param local: unused (the tasks make their own contexts).
        :return: the results, in task order.
        """
        self._init()
        ray = self._ray
        if job.env_spec is None:
            LabelContext.from_job(job)  # raises the error that names the problem, here rather than remotely
        remote = self._remote(_run_in_worker)
        job_ref = ray.put(job)
        refs = [remote.remote(job_ref, task, self._crash) for task in tasks]
        return list(ray.get(refs))


def make_label_executor(name: str, n_workers: int | None = None) -> LabelExecutor:
    """The executor called ``name``.

    :param name: ``"serial"``, ``"process"`` or ``"ray"`` (:data:`EXECUTOR_CHOICES`).
    :param n_workers: worker processes (``"process"``) or local Ray CPUs (``"ray"``); ``None``: the number of
        cores. Must be ``None`` or 1 for ``"serial"``.
    :return: the executor.
    :raises ValueError: for an unknown name, or ``n_workers > 1`` with ``"serial"``.
    :raises ImportError: for ``"ray"`` without Ray installed.
    """
    if name == "serial":
        if n_workers not in (None, 1):
            raise ValueError(
                f"n_workers={n_workers} needs executor='process' or 'ray'; 'serial' runs one task at a time"
            )
        return SerialLabelExecutor()
    if name == "process":
        return ProcessLabelExecutor(n_workers)
    if name == "ray":
        return RayLabelExecutor(n_workers)
    raise ValueError(f"unknown executor {name!r}: expected one of {EXECUTOR_CHOICES}")
