"""benchmarks/train_mpc_gps.py's checkpoints: a run stopped after k iterations, or killed during iteration
k + 1, and resumed gives the uninterrupted run's policy, labels, random states and logs bit for bit; the
wall-clock budget counts across resumes; a checkpoint is replaced atomically; bad ``--resume`` folders are
named.

The runs are tiny (Hopper-v5, one condition, 15-step episodes, 10-step teacher windows). Their budget is
measured with a fake clock that advances 25 s per collection phase, so that where the budget stops a run is
exact."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import random
import signal
import subprocess
import sys
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from _scripts import load_script
from stable_baselines3.common.callbacks import BaseCallback

from sb3_gps import MPCGuidedGPS
from sb3_gps.bench import checkpoint as checkpoint_module

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "train_mpc_gps.py"
ENV = "Hopper-v5"
PHASE_S = 25.0
"""Seconds the fake clock advances per collection phase."""
BUDGET_MINUTES = 100.0 / 60.0
"""100 s: the initialization and three iterations (the fourth phase would end at 125 s)."""
TIMING_COLUMNS = {"wall_s", "phase_s", "rss_mb", "gps/labels_per_s"}
"""CSV columns that measure the machine, not the run."""


script = load_script(SCRIPT)

TINY = script.TrainingSettings(
    env=ENV,
    seed=3,
    conditions=1,
    horizon=15,
    teacher_horizon=10,
    iterations_per_replan=1,
    replan_every=1,
    initial_iterations=5,
    hidden=(8,),
    policy_fit_iterations=10,
    selection_steps=40,
)
TINY_FLAGS = [
    *("--env", ENV, "--seed", "3", "--conditions", "1", "--horizon", "15", "--teacher-horizon", "10"),
    *("--iterations-per-replan", "1", "--replan-every", "1", "--initial-iterations", "5", "--hidden", "8"),
    *("--policy-fit-iterations", "10", "--selection-steps", "40", "--threads", "1", "--verbose", "0"),
]


class FakeClock:
    """A clock that stands still within a collection phase and advances ``PHASE_S`` at the start of each."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class AdvanceClock(BaseCallback):
    """Each collection phase takes ``PHASE_S`` seconds on the fake clock."""

    def __init__(self, clock: FakeClock) -> None:
        super().__init__()
        self.clock = clock

    def _on_rollout_start(self) -> None:
        self.clock.now += PHASE_S

    def _on_step(self) -> bool:
        return True


class CrashDuringIteration(BaseCallback):
    """Raise once iteration ``iteration``'s work is done but before its checkpoint is written (GPS calls
    ``on_step`` there): a crash in the middle of that iteration, as far as the checkpoint is concerned."""

    def __init__(self, iteration: int) -> None:
        super().__init__()
        self.iteration = iteration

    def _on_step(self) -> bool:
        if self.model.iteration == self.iteration:  # type: ignore[attr-defined]
            raise KeyboardInterrupt("injected crash")
        return True


class DrawFromEveryGenerator(BaseCallback):
    """Draw from every generator the checkpoint captures at the start of each phase, as code that trains may:
    a resumed session matches the uninterrupted one only if the checkpoint restores them all."""

    def _on_rollout_start(self) -> None:
        for generator in checkpoint_module.generators(self.model).values():
            generator.random()
        np.random.random()  # noqa: NPY002
        random.random()
        th.rand(1)

    def _on_step(self) -> bool:
        return True


def train(
    out: Path,
    *,
    resume: bool = False,
    max_iterations: int | None = None,
    crash_at: int | None = None,
    draw: bool = False,
    executor: str = "serial",
) -> Any:
    """A tiny training session on a fresh fake clock (each session's clock starts at 0, as a new process').

    :param crash_at: raise during this iteration (:class:`CrashDuringIteration`).
    :param draw: draw from every generator in each phase (:class:`DrawFromEveryGenerator`).
    :param executor: the label executor (one worker if parallel).
    """
    clock = FakeClock()
    callbacks: list[BaseCallback] = [AdvanceClock(clock)]
    if crash_at is not None:
        callbacks.append(CrashDuringIteration(crash_at))
    if draw:
        callbacks.append(DrawFromEveryGenerator())
    return script.train(
        TINY,
        out,
        BUDGET_MINUTES,
        max_iterations=max_iterations,
        resume=resume,
        resources=script.Resources(threads=1, executor=executor, workers=None if executor == "serial" else 1),
        verbose=0,
        callbacks=callbacks,
        clock=clock,
    )


@dataclass
class RunState:
    """What a run's folder says about it: the last checkpoint, the model loaded from it, the CSV."""

    checkpoint: Any
    model: MPCGuidedGPS
    csv_rows: list[dict[str, str]]


def run_state(out: Path) -> RunState:
    checkpoint = script.RunCheckpoint.read(out / script.CHECKPOINT_FILE)
    model = MPCGuidedGPS.load(io.BytesIO(checkpoint.model_zip), env=gym.make(ENV), n_threads=1)
    with open(out / "iterations.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return RunState(checkpoint, model, rows)


def assert_same_parameters(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> None:
    assert list(a) == list(b)
    for name in a:
        assert th.equal(a[name], b[name]), name


def without_timing(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS and not k.startswith("time/")} for r in rows]


def assert_same_run(a: RunState, b: RunState) -> None:
    """Bit for bit: policy, labels, every random state, counters, KeepBestPolicy's state and the CSV rows."""
    ma, mb = a.model, b.model
    assert ma.iteration == mb.iteration
    assert_same_parameters(ma.policy.state_dict(), mb.policy.state_dict())
    assert ma.labels is not None and mb.labels is not None
    for name in ("obs", "mean", "precision", "iteration"):
        np.testing.assert_array_equal(getattr(ma.labels, name), getattr(mb.labels, name), err_msg=name)
    assert (ma.lam, ma.temperature, ma.num_timesteps) == (mb.lam, mb.temperature, mb.num_timesteps)
    ca, cb = a.checkpoint, b.checkpoint
    assert ca.random_states == cb.random_states
    assert ca.torch_random_state == cb.torch_random_state
    assert ca.simulated_steps == cb.simulated_steps
    ka, kb = ca.keep_best, cb.keep_best
    assert (ka.best_return, ka.best_iteration, ka.evaluations) == (kb.best_return, kb.best_iteration, kb.evaluations)
    assert_same_parameters(ka.best_state_dict(), kb.best_state_dict())
    assert without_timing(ca.rows) == without_timing(cb.rows)
    assert without_timing(a.csv_rows) == without_timing(b.csv_rows)


def tensorboard_scalars(out: Path, tag: str) -> list[tuple[int, float]]:
    """``(step, value)`` of every event of ``tag`` in the run's TensorBoard folder (all its event files)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    runs = sorted(p.name for p in (out / "tb").glob(f"{script.TB_RUN_NAME}_*"))
    assert runs == [f"{script.TB_RUN_NAME}_1"], runs  # one run, continued, not a second one
    events = EventAccumulator(str(out / "tb" / runs[0]))
    events.Reload()
    return [(e.step, e.value) for e in events.Scalars(tag)]


def eval_curves(out: Path) -> dict[tuple[str, str], list[tuple[int, float]]]:
    """``(axis, tag) -> [(step, value)]`` of the shared evaluation curves (``tb/<axis>/``, every event file)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from sb3_gps.bench.callbacks import AXES

    curves = {}
    for axis in AXES:
        assert len(list((out / "tb" / axis).iterdir())) == 1  # one event file: rebuilt, not appended to
        events = EventAccumulator(str(out / "tb" / axis), size_guidance={"scalars": 0})
        events.Reload()
        for tag in events.Tags()["scalars"]:
            curves[axis, tag] = [(e.step, e.value) for e in events.Scalars(tag)]
    return curves


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    """The reference: one session, stopped by the budget after the initialization and three iterations."""
    out = tmp_path_factory.mktemp("uninterrupted")
    outcome = train(out)
    return out, outcome


def test_the_reference_run_is_stopped_by_its_budget(uninterrupted: tuple[Path, Any]) -> None:
    out, outcome = uninterrupted
    assert outcome.model.iteration == 3
    assert outcome.progress.spent_s == 100.0 and outcome.progress.sessions == 1
    assert [int(r["iteration"]) for r in run_state(out).csv_rows] == [0, 1, 2, 3]


def test_a_stopped_run_resumes_bit_for_bit_and_its_budget_counts_across_sessions(
    uninterrupted: tuple[Path, Any], tmp_path: Path
) -> None:
    reference_out, reference = uninterrupted
    first = train(tmp_path, max_iterations=1)
    assert first.model.iteration == 1 and first.progress.spent_s == 2 * PHASE_S
    resumed = train(tmp_path, resume=True)
    # The second session's clock starts at 0 again: it stops where the whole run's 100 s end, after two more.
    assert resumed.model.iteration == 3
    assert resumed.progress.spent_s == 100.0 and resumed.progress.sessions == 2
    assert_same_run(run_state(reference_out), run_state(tmp_path))
    # The shared evaluation curves continue too (the fake clock makes even the wall-clock axis equal).
    assert eval_curves(tmp_path) == eval_curves(reference_out)
    # The kept (best) policy, which train leaves in the model, too.
    assert_same_parameters(reference.model.policy.state_dict(), resumed.model.policy.state_dict())
    # The CSV continues (rows appended, none repeated); TensorBoard continues the same run.
    assert [int(r["iteration"]) for r in run_state(tmp_path).csv_rows] == [0, 1, 2, 3]
    for tag in ("gps/lambda", "gps/temperature", "best/eval_return"):
        assert tensorboard_scalars(tmp_path, tag) == tensorboard_scalars(reference_out, tag), tag
    assert [step for step, _ in tensorboard_scalars(tmp_path, "gps/lambda")] == sorted(
        {int(step) for step, _ in tensorboard_scalars(tmp_path, "gps/lambda")}
    )
    # TensorBoard's wall-clock continues too: the second session's elapsed time starts at the budget spent.
    elapsed = [value for _, value in tensorboard_scalars(tmp_path, "time/time_elapsed")]
    assert [value >= 2 * PHASE_S for value in elapsed] == [False, True, True], elapsed
    # The budget is spent: a further resume trains nothing and leaves the run as it was.
    before = run_state(tmp_path)
    again = train(tmp_path, resume=True)
    assert again.model.iteration == 3 and again.progress.sessions == 2
    assert_same_run(before, run_state(tmp_path))
    assert_same_parameters(reference.model.policy.state_dict(), again.model.policy.state_dict())


def test_a_run_that_crashed_mid_iteration_loses_only_that_iteration(
    uninterrupted: tuple[Path, Any], tmp_path: Path
) -> None:
    reference_out, reference = uninterrupted
    # Iteration 1: the resume starts from the initialization's checkpoint.
    with pytest.raises(KeyboardInterrupt, match="injected crash"):
        train(tmp_path, crash_at=1)
    crashed = run_state(tmp_path)
    assert crashed.checkpoint.iteration == 0 and crashed.checkpoint.progress.spent_s == PHASE_S
    assert [int(r["iteration"]) for r in crashed.csv_rows] == [0]
    resumed = train(tmp_path, resume=True)
    assert resumed.model.iteration == 3 and resumed.progress.spent_s == 100.0
    assert_same_run(run_state(reference_out), run_state(tmp_path))
    assert_same_parameters(reference.model.policy.state_dict(), resumed.model.policy.state_dict())
    for tag in ("gps/lambda", "gps/temperature", "gps/teacher_return", "best/eval_return"):
        assert tensorboard_scalars(tmp_path, tag) == tensorboard_scalars(reference_out, tag), tag
    # No point twice: the resumed session rebuilt the curves from the checkpoint's rows.
    assert eval_curves(tmp_path) == eval_curves(reference_out)


def test_the_run_writes_the_shared_evaluation_curves(uninterrupted: tuple[Path, Any]) -> None:
    """eval/return, eval/fall_rate, eval/velocity and time/* of KeepBestPolicy's evaluation after every
    phase, against the four axes of the benchmark's EvalWriters; no eval/cost (not measured on those episodes)."""
    out, outcome = uninterrupted
    rows = run_state(out).checkpoint.rows
    curves = eval_curves(out)
    assert {tag for _, tag in curves} == {
        "eval/return",
        "eval/fall_rate",
        "eval/velocity",
        "time/env_steps",
        "time/sim_steps",
        "time/wall_s",
        "time/iteration",
    }
    returns = [pytest.approx(r["best/eval_return"], abs=1e-4) for r in rows]
    assert [v for _, v in curves["iteration", "eval/return"]] == returns
    assert [i for i, _ in outcome.keep_best.evaluations] == [s for s, _ in curves["iteration", "eval/return"]]
    for axis, column in (("iteration", "iteration"), ("env_steps", "env_steps"), ("sim_steps", "sim_steps")):
        assert [s for s, _ in curves[axis, "eval/return"]] == [r[column] for r in rows], axis
    assert [s for s, _ in curves["wall_s", "eval/return"]] == [round(r["wall_s"]) for r in rows]
    assert [r["env_steps"] for r in rows] == sorted({r["env_steps"] for r in rows})
    assert rows[-1]["sim_steps"] == run_state(out).checkpoint.simulated_steps
    assert all(0.0 <= v <= 1.0 for _, v in curves["env_steps", "eval/fall_rate"])
    # The SB3 logger's own run is untouched beside them.
    assert tensorboard_scalars(out, "best/eval_return") == [
        (r["env_steps"], pytest.approx(r["best/eval_return"], abs=1e-4)) for r in rows
    ]


def test_the_export_rebuilds_the_curves_idempotently(uninterrupted: tuple[Path, Any], tmp_path: Path) -> None:
    """--export-tensorboard writes the curves the training wrote, from iterations.csv; twice gives the same;
    rows of a run written before the curves existed (no counters) get theirs from the SB3 events."""
    import shutil

    reference_out, _ = uninterrupted
    out = tmp_path / "run"
    shutil.copytree(reference_out, out)
    written = eval_curves(reference_out)
    script.main(["--export-tensorboard", str(out)])
    assert eval_curves(out) == written
    assert script.export_tensorboard(out) == 4
    assert eval_curves(out) == written
    # The old CSV layout: no counters, no fall rate or velocity.
    with open(out / "iterations.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    dropped = ("env_steps", "sim_steps", "best/eval_fall_rate", "best/eval_velocity")
    with open(out / "iterations.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[k for k in rows[0] if k not in dropped])
        writer.writeheader()
        writer.writerows([{k: v for k, v in r.items() if k not in dropped} for r in rows])
    script.export_tensorboard(out)
    old = eval_curves(out)
    assert ("env_steps", "eval/fall_rate") not in old and ("env_steps", "eval/velocity") not in old
    for axis in ("env_steps", "wall_s", "iteration"):
        assert old[axis, "eval/return"] == written[axis, "eval/return"], axis
    # The initialization does not log time/sim_steps: its point is on the other axes only.
    assert old["sim_steps", "eval/return"] == written["sim_steps", "eval/return"][1:]
    # A finished run's final evaluation is one more point at the final counters, eval/cost included.
    (out / "evaluation.json").write_text(
        json.dumps(
            {
                "benchmark": {"ret": 12.5, "cost": 3.25, "fall_rate": 0.5, "velocity": 0.25, "length": 9.0},
                "train_seconds": 100.0,
                "iterations": 3,
                "num_timesteps": int(rows[-1]["env_steps"]),
                "sim_steps": int(rows[-1]["sim_steps"]),
            }
        )
    )
    assert script.export_tensorboard(out) == 5
    final = eval_curves(out)
    assert final["iteration", "eval/cost"] == [(3, 3.25)]
    assert final["sim_steps", "eval/return"][-1] == (int(rows[-1]["sim_steps"]), 12.5)
    assert final["wall_s", "eval/return"][:-1] == written["wall_s", "eval/return"]


def test_the_committed_long_run_checkpoint_still_loads_and_exports(tmp_path: Path) -> None:
    """The Walker2d-v5 long run's checkpoint (format 1, rows without counters), read from a copy: it loads,
    and its curves are rebuilt from its CSV and SB3 events."""
    import shutil

    source = ROOT / "benchmarks" / "results" / "gps" / "walker2d_long_seed0"
    if not (source / script.CHECKPOINT_FILE).is_file():
        pytest.skip("no committed long run")
    out = tmp_path / "run"
    shutil.copytree(source, out)
    checkpoint = script.RunCheckpoint.read(out / script.CHECKPOINT_FILE)
    assert checkpoint.settings.env == "Walker2d-v5" and checkpoint.iteration >= 11
    assert len(checkpoint.rows) == checkpoint.iteration + 1
    assert script.export_tensorboard(out) >= checkpoint.iteration + 1
    curves = eval_curves(out)
    assert [s for s, _ in curves["iteration", "eval/return"]][: checkpoint.iteration + 1] == list(
        range(checkpoint.iteration + 1)
    )
    assert len(curves["env_steps", "eval/return"]) == len(curves["iteration", "eval/return"])


@pytest.mark.slow
def test_a_run_killed_by_sigkill_resumes_bit_for_bit(uninterrupted: tuple[Path, Any], tmp_path: Path) -> None:
    """The command line, killed with SIGKILL as soon as iteration 1's checkpoint exists (during iteration 2,
    or while writing a checkpoint), then resumed by the same command line plus ``--resume``."""
    reference_out, reference = uninterrupted
    out = tmp_path / "run"
    command = [sys.executable, str(SCRIPT), *TINY_FLAGS, "--max-iterations", "3", "--eval-episodes", "1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    process = subprocess.Popen([*command, "--out", str(out)], env=env, stdout=subprocess.DEVNULL)
    checkpoint_path = out / script.CHECKPOINT_FILE
    deadline = time.monotonic() + 300.0
    try:
        while process.poll() is None and time.monotonic() < deadline:
            if checkpoint_path.exists() and script.RunCheckpoint.read(checkpoint_path).iteration >= 1:
                break
            time.sleep(0.01)
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    killed = script.RunCheckpoint.read(checkpoint_path)
    assert killed.iteration < 3, "the run ended before it could be killed; the test proves nothing"
    assert not (out / "model.zip").exists()
    resume = subprocess.run([*command, "--resume", str(out)], env=env, capture_output=True, text=True, timeout=600)
    assert resume.returncode == 0, resume.stderr
    assert_same_run(run_state(reference_out), run_state(out))
    final = MPCGuidedGPS.load(out / "model.zip")
    assert_same_parameters(reference.model.policy.state_dict(), final.policy.state_dict())
    summary = json.loads((out / "evaluation.json").read_text())
    assert summary["iterations"] == 3 and summary["sessions"] == 2
    # The shared curves: every iteration once (the kill's lost points gone), then the final evaluation.
    curves = eval_curves(out)
    assert [step for step, _ in curves["iteration", "eval/return"]] == [0, 1, 2, 3, 3]
    assert curves["iteration", "eval/cost"] == [(3, pytest.approx(summary["benchmark"]["cost"]))]


@pytest.mark.slow
def test_a_run_resumes_bit_for_bit_on_another_label_executor(uninterrupted: tuple[Path, Any], tmp_path: Path) -> None:
    """The executor is how a session computes, not what: a serial run resumed on worker processes."""
    reference_out, reference = uninterrupted
    train(tmp_path, max_iterations=1)
    resumed = train(tmp_path, resume=True, executor="process")
    assert resumed.model.iteration == 3
    assert_same_run(run_state(reference_out), run_state(tmp_path))
    assert_same_parameters(reference.model.policy.state_dict(), resumed.model.policy.state_dict())


def test_a_resumed_session_continues_every_random_state(tmp_path: Path) -> None:
    """Sessions that draw from the generators besides training (their draws change nothing the run computes
    here, so only the restored states can make the two runs' states agree)."""
    reference, interrupted = tmp_path / "reference", tmp_path / "interrupted"
    train(reference, max_iterations=2, draw=True)
    train(interrupted, max_iterations=1, draw=True)
    train(interrupted, max_iterations=2, draw=True, resume=True)
    a, b = run_state(reference), run_state(interrupted)
    assert a.checkpoint.iteration == b.checkpoint.iteration == 2
    assert_same_run(a, b)


def test_a_bad_resume_folder_is_named(uninterrupted: tuple[Path, Any], tmp_path: Path) -> None:
    reference_out, _ = uninterrupted
    with pytest.raises(script.ResumeError, match="no such folder"):
        script.train(TINY, tmp_path / "missing", 1.0, resume=True)
    with pytest.raises(script.ResumeError, match="checkpoint.zip does not exist"):
        script.train(TINY, tmp_path, 1.0, resume=True)
    (tmp_path / script.CHECKPOINT_FILE).write_text("not a zip")
    with pytest.raises(script.ResumeError, match="not a checkpoint of train_mpc_gps.py"):
        script.train(TINY, tmp_path, 1.0, resume=True)
    other = dataclasses.replace(TINY, env="Walker2d-v5", seed=4)
    with pytest.raises(script.ResumeError, match="other settings") as error:
        script.train(other, reference_out, 1.0, resume=True)
    message = str(error.value)
    assert "--env 'Hopper-v5' (this run asks for 'Walker2d-v5')" in message
    assert "--seed 3 (this run asks for 4)" in message
    assert "--horizon" not in message
    # A fresh run must not overwrite a run's checkpoint.
    with pytest.raises(script.ResumeError, match="--resume"):
        script.train(TINY, reference_out, 1.0)
    # On the command line: the message, no traceback.
    with pytest.raises(SystemExit, match="Walker2d-v5"):
        script.main([*TINY_FLAGS, "--env", "Walker2d-v5", "--resume", str(reference_out)])


def test_a_checkpoint_is_replaced_atomically(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A write that dies half way leaves the previous checkpoint whole, and the next write succeeds."""
    path = tmp_path / script.CHECKPOINT_FILE

    def checkpoint(iteration: int) -> Any:
        return script.RunCheckpoint(
            settings=TINY,
            model_zip=bytes([iteration]) * 1000,
            progress=script.BudgetProgress(spent_s=float(iteration)),
            rows=[{"iteration": i} for i in range(iteration + 1)],
            random_states={"algorithm": {"state": 2**100 + iteration}},
            torch_random_state=b"torch",
            simulated_steps=iteration,
            keep_best=script.KeepBestState(),
            iteration=iteration,
        )

    checkpoint(1).write(path)
    real_writestr = zipfile.ZipFile.writestr

    def dies_on_the_model(self: zipfile.ZipFile, name: Any, data: Any, *args: Any, **kwargs: Any) -> None:
        if name == "model.zip":
            real_writestr(self, name, data[:10], *args, **kwargs)
            raise KeyboardInterrupt("killed while writing")
        real_writestr(self, name, data, *args, **kwargs)

    monkeypatch.setattr(zipfile.ZipFile, "writestr", dies_on_the_model)
    with pytest.raises(KeyboardInterrupt):
        checkpoint(2).write(path)
    monkeypatch.undo()
    kept = script.RunCheckpoint.read(path)
    assert kept.iteration == 1 and kept.model_zip == bytes([1]) * 1000
    assert kept.random_states == {"algorithm": {"state": 2**100 + 1}}
    checkpoint(2).write(path)
    assert script.RunCheckpoint.read(path).model_zip == bytes([2]) * 1000
    assert sorted(p.name for p in tmp_path.iterdir()) == [script.CHECKPOINT_FILE]


def test_random_states_round_trip_exactly(tmp_path: Path) -> None:
    """Every generator the checkpoint captures, after JSON and back, draws what the original draws."""
    model = script.build_model(TINY, tmp_path, script.Resources(threads=1), verbose=0)
    model._dyn().initial_state(seed=0)  # the env's generator exists once it has been reset
    states, torch_state = checkpoint_module.capture_random_states(model)
    states = json.loads(json.dumps(states))
    generators = checkpoint_module.generators(model)
    expected = {name: gen.random(3) for name, gen in generators.items()}
    expected_global = (np.random.random(3), random.random(), th.rand(3))  # noqa: NPY002
    checkpoint_module.restore_random_states(model, states, torch_state)
    for name, gen in generators.items():
        np.testing.assert_array_equal(gen.random(3), expected[name], err_msg=name)
    np.testing.assert_array_equal(np.random.random(3), expected_global[0])  # noqa: NPY002
    assert random.random() == expected_global[1]
    assert th.equal(th.rand(3), expected_global[2])
