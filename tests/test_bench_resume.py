"""The benchmark's resumable runs (issue 38, point 4) and the ``vs-ppo-long`` suite: a run interrupted after a
checkpoint continues from it when run again; the budget counts across sessions; the evaluation curves hold
every point once; MPCGuidedGPS continues bit for bit. Tiny budgets (seconds)."""

from __future__ import annotations

import dataclasses
import json
import sys
import zipfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from _scripts import load_script
from stable_baselines3.common.callbacks import BaseCallback

from sb3_gps.bench import checkpoint as ckpt
from sb3_gps.bench.callbacks import AXES
from sb3_gps.bench.config import Budget, EvalSettings, GPSSettings, MPCSettings, RunSpec
from sb3_gps.bench.registry import ALGORITHMS, SUITES, Suite, register_suite
from sb3_gps.bench.runner import execute_run, load_result, plan_runs

ROOT = Path(__file__).resolve().parents[1]
FAST_EVAL = EvalSettings(
    seeds=(1000, 1001),
    max_steps=60,
    cost_horizon=30,
    periodic_episodes=1,
    periodic_every_seconds=None,
    periodic_every_iterations=1,
    keep_best_seeds=(2000,),
    keep_best_every_seconds=None,
)
"""Short episodes, one periodic evaluation per collection phase, one keep-best seed."""


class Interrupted(Exception):
    """The injected kill."""


class KillAfterFirstCheckpoint(BaseCallback):
    """Raise as soon as the run's checkpoint exists (it comes after the Checkpointer in the callback list): a
    session killed just after its first checkpoint, in the phase that follows it."""

    def __init__(self, run_dir: Path) -> None:
        super().__init__()
        self.path = run_dir / ckpt.CHECKPOINT_FILE

    def _on_rollout_start(self) -> None:
        if self.path.exists():
            raise Interrupted("injected kill")

    def _on_step(self) -> bool:
        return True


class RecordAtStart(BaseCallback):
    """What the resumed session starts from."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: dict[str, Any] = {}

    def _on_training_start(self) -> None:
        model = self.model
        self.seen["num_timesteps"] = model.num_timesteps
        buffer = getattr(model, "replay_buffer", None)
        if buffer is not None:
            self.seen["buffer_pos"] = buffer.pos
        venv = model.get_env()
        if hasattr(venv, "obs_rms"):
            self.seen["obs_count"] = venv.obs_rms.count  # type: ignore[union-attr]

    def _on_step(self) -> bool:
        return True


def spec_of(name: str, algo: str, env: str, budget: Budget, out: Path, **gps: Any) -> RunSpec:
    suite = register_suite(
        Suite(
            name=name,
            description="test",
            envs=(env,),
            algos=(algo,),
            budget=budget,
            evaluation=FAST_EVAL,
            gps=GPSSettings(**gps) if gps else GPSSettings(),
        )
    )
    (spec,) = plan_runs(suite, out, plan_cache=False)
    return replace(spec, threads=1, checkpoint_every_seconds=1e-6)


def eval_curves(run_dir: Path) -> dict[tuple[str, str], list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    curves = {}
    for axis in AXES:
        events = EventAccumulator(str(run_dir / "tb" / axis), size_guidance={"scalars": 0})
        events.Reload()
        for tag in events.Tags()["scalars"]:
            curves[axis, tag] = [(e.step, e.value) for e in events.Scalars(tag)]
    return curves


def interrupt(spec: RunSpec) -> ckpt.BenchCheckpoint:
    """Run ``spec`` until just after its first checkpoint; return that checkpoint."""
    with pytest.raises(Interrupted):
        execute_run(spec, callbacks=[KillAfterFirstCheckpoint(spec.run_dir)])
    assert load_result(spec) is None
    return ckpt.BenchCheckpoint.read(spec.run_dir / ckpt.CHECKPOINT_FILE)


# ---------------------------------------------------------------------- the suite
def test_vs_ppo_long_has_the_long_runs_settings(tmp_path: Path) -> None:
    """vs-ppo-long: Walker2d-v5, mpcgps/PPO/SAC, 1 seed, 180 minutes, the 20 held-out seeds, and the mpcgps
    settings the Walker2d-v5 long run's checkpoint records."""
    suite = SUITES["vs-ppo-long"]
    assert suite.envs == ("Walker2d-v5",) and suite.algos == ("mpcgps", "ppo", "sac") and suite.seeds == 1
    assert suite.budget == Budget(wall_minutes=180.0)
    assert suite.evaluation.seeds == tuple(range(1000, 1020))
    assert [s.key for s in plan_runs(suite, tmp_path)] == [
        "vs-ppo-long/Walker2d-v5/mpcgps/seed0",
        "vs-ppo-long/Walker2d-v5/ppo/seed0",
        "vs-ppo-long/Walker2d-v5/sac/seed0",
    ]
    assert all(ALGORITHMS[a].resumable for a in suite.algos)
    path = ROOT / "benchmarks" / "results" / "gps" / "walker2d_long_seed0" / "checkpoint.zip"
    if path.is_file():
        with zipfile.ZipFile(path) as archive:  # read only
            long_run = json.loads(archive.read("state.json"))["settings"]
        g, m = suite.gps, suite.gps.mpc
        ours = {
            "env": suite.envs[0],
            "seed": 0,
            "conditions": g.n_conditions,
            "horizon": g.horizon,
            "teacher_horizon": m.teacher_horizon,
            "iterations_per_replan": m.iterations_per_replan,
            "teacher_tolerance": m.teacher_tolerance,
            "teacher_warm_start_mu": m.warm_start_mu,
            "replan_every": m.replan_every,
            "initial_iterations": m.initial_iterations,
            "exploration_std": m.exploration_std,
            "beta_decay": m.beta_decay,
            "dual_step_size": m.dual_step_size,
            "hidden": list(g.hidden),
            "policy_fit_iterations": g.policy_fit_iterations,
            "selection_steps": suite.evaluation.max_steps,
        }
        assert ours == long_run
    assert (suite.gps.mpc.executor, suite.gps.mpc.workers) == ("process", 2)


def test_the_mpcgps_builder_passes_the_typed_settings(tmp_path: Path) -> None:
    mpc = MPCSettings(
        teacher_horizon=12,
        iterations_per_replan=3,
        replan_every=4,
        initial_iterations=7,
        teacher_tolerance=1e-3,
        warm_start_mu=1e-2,
        exploration_std=0.1,
        beta_decay=0.25,
        dual_step_size=0.1,
    )
    spec = spec_of("test-mpc-settings", "mpcgps", "Hopper-v5", Budget(max_iterations=1), tmp_path, mpc=mpc)
    model: Any = ALGORITHMS["mpcgps"].build(spec, None)
    try:
        t = model.teacher_settings
        assert (t.horizon, t.iterations_per_replan, t.replan_every, t.initial_iterations) == (12, 3, 4, 7)
        assert (t.ilqg_settings.tol_rel_cost, t.warm_start_mu) == (1e-3, 1e-2)
        assert (model.exploration_std, model.mixing.decay, model.dual_step_size) == (0.1, 0.25, 0.1)
    finally:
        model.close_executor()
    # The defaults keep what the benchmark's mpcgps planned with before (ILQGSettings() windows).
    default: Any = ALGORITHMS["mpcgps"].build(replace(spec, gps=GPSSettings()), None)
    assert default.teacher_settings.ilqg_settings == default.ilqg_settings
    default.close_executor()


def test_the_long_run_script_builds_its_teacher_through_the_benchmarks_settings() -> None:
    """train_mpc_gps.py's settings map onto MPCSettings field by field, so both build the same teacher."""
    script = load_script("train_mpc_gps", "train_mpc_gps_teacher")
    settings = script.TrainingSettings(
        teacher_horizon=12,
        iterations_per_replan=3,
        teacher_tolerance=1e-3,
        teacher_warm_start_mu=1e-2,
        replan_every=4,
        initial_iterations=7,
        exploration_std=0.1,
        beta_decay=0.25,
        beta_minimum=0.2,
        dual_step_size=0.3,
    )
    mpc = settings.mpc_settings()
    assert mpc == MPCSettings(
        teacher_horizon=12,
        iterations_per_replan=3,
        replan_every=4,
        initial_iterations=7,
        teacher_tolerance=1e-3,
        warm_start_mu=1e-2,
        exploration_std=0.1,
        beta_decay=0.25,
        beta_minimum=0.2,
        dual_step_size=0.3,
    )
    t = mpc.teacher_settings()
    assert (t.horizon, t.iterations_per_replan, t.replan_every, t.initial_iterations) == (12, 3, 4, 7)
    assert (t.ilqg_settings.tol_rel_cost, t.warm_start_mu) == (1e-3, 1e-2)
    assert (mpc.mixing().decay, mpc.mixing().minimum, mpc.mixing().beta(10)) == (0.25, 0.2, 0.2)
    # A checkpoint written before the mixing floor existed resumes as a run without one.
    old = settings.to_json()
    del old["beta_minimum"]
    assert script.TrainingSettings.from_json(old) == dataclasses.replace(settings, beta_minimum=0.0)


# ---------------------------------------------------------------------- SB3
def test_an_interrupted_ppo_run_resumes_from_its_checkpoint(tmp_path: Path) -> None:
    budget = Budget(wall_minutes=None, sim_steps=3 * 4096)  # Swimmer's PPO: 4 envs x 1024 steps a rollout
    spec = spec_of("test-resume-ppo", "ppo", "Swimmer-v5", budget, tmp_path)
    first = interrupt(spec)
    # The first checkpoint: between the first rollout's update and the second rollout.
    assert first.sessions == 1 and first.rollouts == 1 and first.spent_s > 0.0
    assert first.vec_normalize is not None and first.replay_buffer is None
    assert [p["env_steps"] for p in first.history] == [4096]
    start = RecordAtStart()
    result = execute_run(spec, callbacks=[start])
    assert start.seen["num_timesteps"] == 4096
    assert start.seen["obs_count"] > 4096  # the normalization statistics came back (not a fresh VecNormalize)
    assert result["sessions"] == 2 and result["stopped_by"] == "sim_steps"
    assert result["env_steps"] == 3 * 4096
    assert result["train_wall_s"] > first.spent_s  # the first session's training counts
    history = result["history"]
    assert [p["env_steps"] for p in history] == [4096, 8192, 12288]  # the last: the final evaluation
    assert history[0] == first.history[0]
    assert [p["wall_s"] for p in history] == sorted(p["wall_s"] for p in history)
    # Every point once on the curves, though the first session wrote its first point too.
    curves = eval_curves(spec.run_dir)
    assert [s for s, _ in curves["env_steps", "eval/return"]] == [p["env_steps"] for p in history]
    assert [s for s, _ in curves["wall_s", "eval/return"]] == [round(p["wall_s"]) for p in history]
    # SB3's own run continues (no train_2), and the checkpoint is gone with the result written.
    assert sorted(p.name for p in (spec.run_dir / "tb").glob("train_*")) == ["train_1"]
    assert not (spec.run_dir / ckpt.CHECKPOINT_FILE).exists()
    assert execute_run(spec)["skipped"]


def test_the_budget_counts_across_sessions(tmp_path: Path) -> None:
    """A resumed run whose checkpoint has spent its wall-clock budget already trains no further."""
    spec = spec_of("test-resume-budget", "ppo", "Swimmer-v5", Budget(wall_minutes=10.0), tmp_path)
    first = interrupt(spec)
    spent_minutes = first.spent_s / 60.0
    result = execute_run(replace(spec, budget=Budget(wall_minutes=spent_minutes)))
    assert result["stopped_by"] == "wall_minutes" and result["sessions"] == 2
    # One vector step at most: the budget callback stops at the first step it sees.
    assert 4096 < result["env_steps"] <= 4096 + 4
    assert result["train_wall_s"] >= first.spent_s


def test_an_interrupted_sac_run_keeps_its_replay_buffer(tmp_path: Path) -> None:
    spec = spec_of("test-resume-sac", "sac", "Swimmer-v5", Budget(wall_minutes=None, sim_steps=400), tmp_path)
    # A SAC phase is one env step: checkpoints, evaluations and keep-best evaluations less often than that.
    evaluation = replace(
        FAST_EVAL, periodic_every_iterations=None, periodic_every_steps=100, keep_best_every_seconds=1.0
    )
    spec = replace(spec, checkpoint_every_seconds=0.05, evaluation=evaluation)
    first = interrupt(spec)
    assert first.replay_buffer is not None and first.vec_normalize is None
    start = RecordAtStart()
    result = execute_run(spec, callbacks=[start])
    assert start.seen["buffer_pos"] == start.seen["num_timesteps"] > 0  # every transition of session 1
    assert result["env_steps"] == 400 and result["sessions"] == 2
    assert result["train_wall_s"] > first.spent_s


# ---------------------------------------------------------------------- MPCGuidedGPS
TINY_MPC = {
    "n_conditions": 1,
    "horizon": 15,
    "hidden": (8,),
    "policy_fit_iterations": 10,
    "mpc": MPCSettings(teacher_horizon=10, iterations_per_replan=1, replan_every=1, initial_iterations=5),
}


def test_an_interrupted_mpcgps_run_resumes_bit_for_bit(tmp_path: Path) -> None:
    from sb3_gps import MPCGuidedGPS

    budget = Budget(wall_minutes=None, max_iterations=3)
    reference = spec_of("test-resume-mpc", "mpcgps", "Hopper-v5", budget, tmp_path / "reference", **TINY_MPC)
    spec = replace(reference, out=tmp_path / "interrupted")
    expected = execute_run(reference)
    first = interrupt(spec)
    assert first.rollouts == 1 and first.sim_steps is not None and first.sim_steps > 0  # after the initialization
    result = execute_run(spec)
    assert result["sessions"] == 2 and expected["sessions"] == 1
    assert result["iterations"] == expected["iterations"] == 3
    assert (result["env_steps"], result["sim_steps"]) == (expected["env_steps"], expected["sim_steps"])
    assert result["policy_kept"] == expected["policy_kept"]
    assert result["final"] == expected["final"]
    # Loaded with an env: the labels come back with the model's dynamics.
    a: Any = MPCGuidedGPS.load(reference.run_dir / "model.zip", env=gym.make("Hopper-v5"), n_threads=1)
    b: Any = MPCGuidedGPS.load(spec.run_dir / "model.zip", env=gym.make("Hopper-v5"), n_threads=1)
    for name, value in a.policy.state_dict().items():
        assert th.equal(value, b.policy.state_dict()[name]), name
    for name in ("obs", "mean", "precision", "iteration"):
        np.testing.assert_array_equal(getattr(a.labels, name), getattr(b.labels, name), err_msg=name)
    assert (a.lam, a.iteration) == (b.lam, b.iteration)
    key = ("iteration", "eval/return")
    assert eval_curves(spec.run_dir)[key] == eval_curves(reference.run_dir)[key]
    assert [p["iteration"] for p in result["history"]] == [p["iteration"] for p in expected["history"]]


def test_a_checkpoint_of_other_settings_is_not_resumed(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    budget = Budget(wall_minutes=None, max_iterations=1)
    spec = spec_of("test-resume-other", "mpcgps", "Hopper-v5", budget, tmp_path, **TINY_MPC)
    interrupt(spec)
    other = replace(spec, gps=replace(spec.gps, policy_fit_iterations=11))
    assert ckpt.read_checkpoint(other) is None
    assert "other settings (gps)" in caplog.text
    (spec.run_dir / ckpt.CHECKPOINT_FILE).write_bytes(b"not a zip")
    assert ckpt.read_checkpoint(spec) is None
    assert "not a benchmark checkpoint" in caplog.text
    result = execute_run(spec)  # started again
    assert result["sessions"] == 1


def test_a_checkpoint_write_that_dies_leaves_the_last_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / ckpt.CHECKPOINT_FILE
    ckpt.write_zip_atomic(path, {"a.bin": b"first"})
    real = zipfile.ZipFile.writestr

    def dies(self: zipfile.ZipFile, name: Any, data: Any, *args: Any, **kwargs: Any) -> None:
        real(self, name, data[:2], *args, **kwargs)
        raise KeyboardInterrupt("killed while writing")

    monkeypatch.setattr(zipfile.ZipFile, "writestr", dies)
    with pytest.raises(KeyboardInterrupt):
        ckpt.write_zip_atomic(path, {"a.bin": b"second"})
    monkeypatch.undo()
    with zipfile.ZipFile(path) as archive:
        assert archive.read("a.bin") == b"first"
    assert sorted(p.name for p in tmp_path.iterdir()) == [ckpt.CHECKPOINT_FILE]


@pytest.mark.slow
def test_a_run_killed_by_sigkill_continues_when_the_command_runs_again(tmp_path: Path) -> None:
    """``sb3-gps-bench run`` killed with SIGKILL once its PPO run's checkpoint exists, then the same command:
    the run continues from the checkpoint (two sessions) instead of starting again."""
    import os
    import signal
    import subprocess
    import time

    out = tmp_path / "bench"
    command = [
        sys.executable,
        *("-m", "sb3_gps.bench", "run", "smoke", "--algos", "ppo", "--budget-steps", str(3 * 4096)),
        *("--out", str(out), "--no-progress", "--checkpoint-minutes", "0.0001"),
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    (spec,) = plan_runs(SUITES["smoke"], out, algos=["ppo"], budget=Budget(wall_minutes=None, sim_steps=3 * 4096))
    path = spec.run_dir / ckpt.CHECKPOINT_FILE
    process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300.0
    try:
        while process.poll() is None and time.monotonic() < deadline and not path.exists():
            time.sleep(0.01)
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    assert path.exists() and load_result(spec) is None, "the run ended before it could be killed"
    killed = ckpt.BenchCheckpoint.read(path)
    again = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert "1 to continue from a checkpoint" in again.stdout
    result = load_result(spec)
    assert result is not None and result["sessions"] == 2 and result["env_steps"] == 3 * 4096
    assert result["train_wall_s"] > killed.spent_s
    assert result["history"][: len(killed.history)] == killed.history
    assert not path.exists()
