"""MPCGuidedGPS's label executors: the same seed gives bit-identical labels and policy in this process, in
worker processes and on Ray, whatever the order the tasks run in; a killed worker's task reruns and the
iteration completes; bad input is named."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch as th

from sb3_gps import MPCGuidedGPS
from sb3_gps.algos.label_executor import (
    LabelContext,
    LabelExecutor,
    LabelJob,
    LabelResult,
    LabelTask,
    ProcessLabelExecutor,
    RayLabelExecutor,
    _CrashOnFirstAttempt,
    label_generator,
    run_label_task,
)
from sb3_gps.callbacks import StopTrainingOnIterations
from sb3_gps.costs.quadratic import QuadraticCost
from sb3_gps.trajopt.teacher import TeacherSettings

PENDULUM = "InvertedPendulum-v5"
CONDITIONS = 3  # more tasks than the 2 workers, so that one worker runs two


def small_model(**kwargs: object) -> MPCGuidedGPS:
    """The tiny pendulum of tests/test_mpc_guided.py, with three conditions."""
    Q = np.diag([1.0, 10.0, 0.1, 0.1])
    settings = TeacherSettings(horizon=10, iterations_per_replan=1, replan_every=1, initial_iterations=5)
    defaults: dict[str, object] = dict(
        cost=QuadraticCost(Q=Q, R=np.array([[0.1]]), Qf=Q),
        teacher_settings=settings,
        n_conditions=CONDITIONS,
        horizon=15,
        seed=3,
        n_threads=1,
        policy_kwargs={"net_arch": [8]},
        policy_fit_iterations=10,
    )
    defaults.update(kwargs)
    return MPCGuidedGPS("MlpPolicy", PENDULUM, **defaults)  # type: ignore[arg-type]


@dataclass
class Outcome:
    """What a run must reproduce exactly."""

    obs: np.ndarray
    mean: np.ndarray
    precision: np.ndarray
    params: list[th.Tensor]
    lam: float
    num_timesteps: int
    simulated_steps: int


def train(model: MPCGuidedGPS) -> Outcome:
    """The initialization and one mixed iteration (beta = 0.5: both the coin and the noise are drawn)."""
    try:
        model.learn(10**6, callback=StopTrainingOnIterations(1))
    finally:
        model.close_executor()
    assert model.labels is not None and model.dynamics is not None
    return Outcome(
        obs=model.labels.obs.copy(),
        mean=model.labels.mean.copy(),
        precision=model.labels.precision.copy(),
        params=[p.detach().clone() for p in model.policy.parameters()],
        lam=model.lam,
        num_timesteps=model.num_timesteps,
        simulated_steps=model.dynamics.simulated_steps,
    )


def assert_identical(a: Outcome, b: Outcome) -> None:
    assert a.obs.shape[0] == 2 * CONDITIONS * 15  # every episode labelled all 15 steps
    assert np.array_equal(a.obs, b.obs)
    assert np.array_equal(a.mean, b.mean)
    assert np.array_equal(a.precision, b.precision)
    assert len(a.params) == len(b.params)
    assert all(th.equal(p, q) for p, q in zip(a.params, b.params, strict=True))
    assert a.lam == b.lam
    assert a.num_timesteps == b.num_timesteps
    assert a.simulated_steps == b.simulated_steps


@pytest.fixture(scope="module")
def serial_outcome() -> Outcome:
    return train(small_model())


class ReversedSerialExecutor(LabelExecutor):
    """In this process, the last condition first: the labels must not depend on the order."""

    name = "reversed"

    def __init__(self) -> None:
        super().__init__(1)

    def run(self, job: LabelJob, tasks: Sequence[LabelTask], local: LabelContext) -> list[LabelResult]:
        results = [run_label_task(local, job, task) for task in reversed(tasks)]
        return results[::-1]


# ---------------------------------------------------------------------------------------------- bad input
def test_bad_executor_settings_are_named(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValueError, match="unknown executor 'threads'"):
        small_model(executor="threads")
    with pytest.raises(ValueError, match="n_workers=2 needs executor='process' or 'ray'"):
        small_model(n_workers=2)
    with pytest.raises(TypeError, match="executor must be"):
        small_model(executor=4)
    with pytest.raises(ValueError, match="n_workers is set on the LabelExecutor"):
        small_model(executor=ProcessLabelExecutor(2), n_workers=2)
    with pytest.raises(ValueError, match="n_workers must be an integer >= 1"):
        small_model(executor="process", n_workers=0)
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    with pytest.raises(ImportError, match="executor='ray' needs Ray, which is not installed"):
        small_model(executor="ray")


def test_a_worker_refuses_an_env_without_a_spec() -> None:
    model = small_model()
    job = model._label_job(0, 1.0)
    with pytest.raises(ValueError, match="has none"):
        LabelContext.from_job(LabelJob(**{**job.__dict__, "env_spec": None}))


# ---------------------------------------------------------------------------------------------- reproducibility
def test_task_generators_are_keyed_by_iteration_and_condition() -> None:
    draws = {(k, i): label_generator(3, k, i).standard_normal(4) for k in range(2) for i in range(2)}
    assert np.array_equal(draws[(1, 0)], label_generator(3, 1, 0).standard_normal(4))
    assert len({d.tobytes() for d in draws.values()}) == 4
    assert not np.array_equal(draws[(0, 0)], label_generator(4, 0, 0).standard_normal(4))


def test_the_order_the_tasks_run_in_does_not_change_labels_or_policy(serial_outcome: Outcome) -> None:
    assert_identical(serial_outcome, train(small_model(executor=ReversedSerialExecutor())))


def test_worker_processes_give_bit_identical_labels_and_policy(serial_outcome: Outcome) -> None:
    assert_identical(serial_outcome, train(small_model(executor="process", n_workers=2)))


def test_a_killed_worker_process_task_reruns_and_the_iteration_completes(
    serial_outcome: Outcome, tmp_path: Path
) -> None:
    marker = tmp_path / "crashed"
    executor = ProcessLabelExecutor(2, _crash=_CrashOnFirstAttempt(str(marker), condition=1))
    outcome = train(small_model(executor=executor))
    assert marker.exists()  # the worker did die (at the initialization's condition 1)
    assert executor.restarts == 1
    assert_identical(serial_outcome, outcome)


@pytest.mark.slow
def test_ray_gives_bit_identical_labels_and_reruns_a_killed_workers_task(
    serial_outcome: Outcome, tmp_path: Path
) -> None:
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        marker = tmp_path / "crashed"
        executor = RayLabelExecutor(_crash=_CrashOnFirstAttempt(str(marker), condition=2))
        outcome = train(small_model(executor=executor))
        assert marker.exists()  # a Ray worker died, and Ray reran its task
        assert_identical(serial_outcome, outcome)
    finally:
        ray.shutdown()


def test_save_keeps_an_executor_name_and_drops_an_executor_object(tmp_path: Path) -> None:
    import gymnasium as gym

    by_name = small_model(executor="process", n_workers=2)
    by_name.save(tmp_path / "by_name.zip")
    loaded = MPCGuidedGPS.load(tmp_path / "by_name.zip", env=gym.make(PENDULUM))
    assert loaded.executor == "process" and isinstance(loaded.label_executor, ProcessLabelExecutor)
    assert loaded.label_executor.n_workers == 2 and loaded.label_seed == by_name.label_seed == 3
    serial = MPCGuidedGPS.load(tmp_path / "by_name.zip", env=gym.make(PENDULUM), executor="serial")
    assert serial.label_executor.name == "serial"
    by_object = small_model(executor=ReversedSerialExecutor(), seed=None)
    by_object.save(tmp_path / "by_object.zip")
    loaded = MPCGuidedGPS.load(tmp_path / "by_object.zip", env=gym.make(PENDULUM))
    assert loaded.executor == "serial" and loaded.label_seed == by_object.label_seed
