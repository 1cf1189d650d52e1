"""Train MPCGuidedGPS on a stock MuJoCo env within a wall-clock budget and judge it as the hopping/walking
issue asks; a long run checkpoints after every iteration and continues bit for bit with ``--resume``.

Training stops before the iteration that would overrun ``--budget-minutes`` (planning included; the last
iteration's duration is the estimate of the next one's), or after ``--max-iterations`` iterations; the policy
kept is the best by held-out return on seeds 2000-2004 (:class:`~sb3_gps.callbacks.KeepBestPolicy`), which
are disjoint from the training reset seeds (``0 .. iterations * conditions``) and from the evaluation seeds.

Evaluation: the deterministic policy from reset seeds ``--eval-seed .. +19`` (default 1000-1019) in a fresh
stock env, 1000 steps, termination respected: how many episodes stay healthy for all 1000 steps (the env's
own check), the mean forward velocity, the mean stock return; and the benchmark CLI's evaluation
(:func:`sb3_gps.bench.evaluation.evaluate_predictor`, GPS cost over 500 steps included).

Each iteration's wall time (teacher: finite differences, backward passes, line searches; policy fit;
policy evaluation), label count, lambda, beta and the process' resident memory go to ``iterations.csv``, so
the memory of a 45-minute run can be checked to stay flat.

Checkpoints. After the initialization and after every iteration, ``checkpoint.zip`` in the output folder is
replaced atomically (written beside it, then renamed over it: a run killed at any moment leaves the previous
iteration's checkpoint whole). It holds the model (policy, label buffer, lambda, the iteration and step
counters that also place beta on its schedule, the root seed of the per-episode generators), every other
random state (the algorithm's generator, the env's, the action space's, numpy's and Python's global ones,
torch's), the budget spent, the simulated-step count, KeepBestPolicy's scores and best policy so far and the
CSV rows written so far. ``--resume DIR`` continues the run in ``DIR`` (``--out``, if given too, must be
``DIR``) from its last checkpoint: the same command line plus ``--resume`` gives the same policy and labels,
bit for bit, as a run never interrupted; a killed run loses at most the iteration it was in. The budget
counts across resumes: the resumed run stops when the budget spent by all of them reaches
``--budget-minutes`` (the time of a lost iteration is not charged). The CSV's rows (``wall_s`` counts every
session) and the TensorBoard run (``tb/mpcgps_1``, against the env-step count and ``time/time_elapsed``)
continue where the checkpoint left them. The settings that shape training must match the checkpoint's (a
clear error names any that differ); ``--budget-minutes``, ``--max-iterations``, ``--threads``,
``--executor``, ``--workers``, ``--verbose`` and the evaluation's settings may change.

TensorBoard. Beside SB3's own run (``tb/mpcgps_1``), the run writes the benchmark CLI's shared evaluation
curves (:class:`sb3_gps.bench.callbacks.EvalWriters`): ``eval/return``, ``eval/fall_rate``, ``eval/velocity``
and ``time/env_steps``, ``time/sim_steps``, ``time/wall_s``, ``time/iteration``, in ``tb/<axis>/`` against
each of the axes ``env_steps``, ``sim_steps``, ``wall_s``, ``iteration``, so that ``tensorboard --logdir``
over this folder and a benchmark run's overlays them (run filter ``sim_steps$``, ``wall_s$``, ...). A point
is KeepBestPolicy's evaluation after a phase (the deterministic policy on seeds 2000-2004, 1000 steps,
termination respected: the CSV's ``best/eval_return``, ``best/eval_fall_rate``, ``best/eval_velocity``, at
its ``env_steps``, ``sim_steps``, ``wall_s``, ``iteration``); those episodes end at termination, so the GPS
cost (which the benchmark sums over 500 steps stepping on) is not measured and ``eval/cost`` is written only
for the final evaluation (``evaluation.json``'s benchmark evaluation on ``--eval-seed ..``, one more point
at the final counters, as a benchmark run's). The benchmark's periodic evaluations use its held-out seeds
1000-1002 instead: the same measures, other starts. Each session first rebuilds the axis folders from the
checkpoint's rows, so a resumed run shows every iteration once. ``--export-tensorboard DIR`` only rebuilds
them from ``DIR``'s ``iterations.csv`` and ``evaluation.json`` (idempotent): for a run trained before this
version, whose rows lack the counters and the fall rate and velocity, the counters come from SB3's events
(iteration 0 then has no ``sim_steps`` point: SB3 did not log it), and only ``eval/return`` is written.

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/train_mpc_gps.py --env Hopper-v5 --seed 0``,
continued after an interruption by the same command with ``--resume runs/mpcgps/Hopper-v5_seed0``.
Writes ``model.zip``, ``evaluation.json``, ``iterations.csv``, ``checkpoint.zip`` and TensorBoard logs to
``--out`` (default ``runs/mpcgps/<env>_seed<seed>``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import logging
import os
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_gps.bench.checkpoint import RestoreRandomStates, capture_random_states

if TYPE_CHECKING:
    from sb3_gps import MPCGuidedGPS
    from sb3_gps.bench.callbacks import EvalWriters
    from sb3_gps.bench.config import MPCSettings
    from sb3_gps.callbacks import KeepBestPolicy

CHECKPOINT_FILE = "checkpoint.zip"
"""The checkpoint's name in the run's output folder."""
CHECKPOINT_FORMAT = 1
"""Version of the checkpoint's layout; a checkpoint of another version is refused."""
TB_RUN_NAME = "mpcgps"
"""TensorBoard run name (SB3 writes to ``tb/mpcgps_1``; a resumed run continues there)."""
SELECTION_SEEDS = tuple(range(2000, 2005))
"""KeepBestPolicy's held-out reset seeds."""
CSV_KEYS = (
    "gps/beta",
    "gps/lambda",
    "gps/kl_mean",
    "gps/labels",
    "gps/labels_per_s",
    "gps/teacher_fallbacks",
    "gps/rollout_return",
    "gps/rollout_steps",
    "gps/policy_return",
    "gps/policy_steps",
    "gps/policy_forward_velocity",
    "best/eval_return",
    "time/trajopt_s",
    "time/fd_s",
    "time/backward_s",
    "time/line_search_s",
    "time/policy_fit_s",
    "time/policy_eval_s",
)
"""The logged values copied into each CSV row."""
EVAL_COLUMNS = {
    "best/eval_return": "eval/return",
    "best/eval_fall_rate": "eval/fall_rate",
    "best/eval_velocity": "eval/velocity",
}
"""CSV column of KeepBestPolicy's held-out evaluation -> the benchmark's shared TensorBoard tag."""
INTEGER_COLUMNS = ("iteration", "env_steps", "sim_steps")
"""CSV columns of integers (the others are floats)."""


class ResumeError(ValueError):
    """A ``--resume`` folder that cannot be continued (missing, not this script's, or another run's settings),
    or a fresh run pointed at a folder that already holds a checkpoint."""


def resident_mb() -> float:
    """This process' resident memory (MiB), from /proc (Linux)."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


# ---------------------------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class TrainingSettings:
    """Everything that shapes the training run: a resumed run must have the same values as its checkpoint.

    :param env: the registered MuJoCo env id.
    :param seed: the run's seed (numpy, torch, the exploration noise and mixing draws).
    :param conditions: episodes per iteration.
    :param horizon: the longest training episode, in steps.
    :param teacher_horizon: the teacher's window ``H``, in steps.
    :param iterations_per_replan: iLQG iterations per replanning.
    :param teacher_tolerance: relative cost decrease that ends a replanning's iterations (the teacher's
        ``ilqg_settings.tol_rel_cost``).
    :param teacher_warm_start_mu: the first ``mu`` of every replanning after an episode's first.
    :param replan_every: replan every this many steps.
    :param initial_iterations: iLQG iterations of each episode's first window.
    :param exploration_std: exploration noise, as a fraction of half the control range.
    :param beta_decay: DAgger's mixing decay per iteration.
    :param beta_minimum: the floor of DAgger's mixing probability (0: the policy eventually drives alone; a
        floor keeps the teacher in every episode, so that episodes reach the states after the policy's falls).
    :param dual_step_size: the largest change of ``log2 lambda`` per iteration.
    :param hidden: the policy's hidden layer sizes.
    :param policy_fit_iterations: L-BFGS iterations per policy fit.
    :param selection_steps: episode length of KeepBestPolicy's held-out evaluations.
    """

    env: str = "Hopper-v5"
    seed: int = 0
    conditions: int = 4
    horizon: int = 1000
    teacher_horizon: int = 80
    iterations_per_replan: int = 2
    teacher_tolerance: float = 1e-2
    teacher_warm_start_mu: float = 1e-3
    replan_every: int = 2
    initial_iterations: int = 50
    exploration_std: float = 0.05
    beta_decay: float = 0.5
    beta_minimum: float = 0.0
    dual_step_size: float = 0.1
    hidden: tuple[int, ...] = (64, 64)
    policy_fit_iterations: int = 100
    selection_steps: int = 1000

    def mpc_settings(self) -> MPCSettings:
        """The teacher and DAgger settings in the benchmark's own type, which builds the teacher."""
        from sb3_gps.bench.config import MPCSettings

        return MPCSettings(
            teacher_horizon=self.teacher_horizon,
            iterations_per_replan=self.iterations_per_replan,
            replan_every=self.replan_every,
            initial_iterations=self.initial_iterations,
            teacher_tolerance=self.teacher_tolerance,
            warm_start_mu=self.teacher_warm_start_mu,
            exploration_std=self.exploration_std,
            beta_decay=self.beta_decay,
            beta_minimum=self.beta_minimum,
            dual_step_size=self.dual_step_size,
        )

    def to_json(self) -> dict[str, Any]:
        """The settings as JSON values (``hidden`` as a list)."""
        return {**asdict(self), "hidden": list(self.hidden)}

    @classmethod
    def from_json(cls, values: dict[str, Any]) -> TrainingSettings:
        """The settings :meth:`to_json` wrote.

        :param values: the JSON object.
        :return: the settings.
        :raises ResumeError: if a setting is missing or unknown.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        # Checkpoints written before the mixing floor existed ran without one.
        values = {"beta_minimum": 0.0, **values}
        if set(values) != names:
            raise ResumeError(
                f"the checkpoint's settings {sorted(values)} are not this script's {sorted(names)} (another version?)"
            )
        return cls(**{**values, "hidden": tuple(values["hidden"])})

    def differences(self, other: TrainingSettings) -> list[str]:
        """The settings in which ``other`` differs, as ``--flag checkpoint's value (not other's)``.

        :param other: the settings asked for now.
        :return: one line per differing setting (empty if none differs).
        """
        out = []
        for f in dataclasses.fields(self):
            mine, theirs = getattr(self, f.name), getattr(other, f.name)
            if mine != theirs:
                out.append(f"--{f.name.replace('_', '-')} {mine!r} (this run asks for {theirs!r})")
        return out


@dataclass
class BudgetProgress:
    """The wall-clock budget spent by every session of a run, and the last iteration's duration.

    :param spent_s: seconds of training spent so far (all sessions, up to the last checkpoint).
    :param last_phase_s: the last collection phase's duration: the estimate of the next one's.
    :param sessions: processes that have trained this run (1 for a run never resumed).
    """

    spent_s: float = 0.0
    last_phase_s: float = 0.0
    sessions: int = 1

    def next_phase_overruns(self, budget_s: float) -> bool:
        """Whether another phase as long as the last one would end past ``budget_s``.

        :param budget_s: the run's budget in seconds.
        """
        return self.spent_s + self.last_phase_s > budget_s


# ---------------------------------------------------------------------------------------------- the checkpoint
@dataclass
class KeepBestState:
    """What :class:`~sb3_gps.callbacks.KeepBestPolicy` knows after some evaluations.

    :param best_return: the best mean held-out return so far.
    :param best_iteration: the iteration of that policy.
    :param evaluations: ``(iteration, mean held-out return)`` of every evaluation.
    :param best_policy: that policy's state dict, ``torch.save``'d, or ``None`` before the first evaluation.
    """

    best_return: float = -np.inf
    best_iteration: int = -1
    evaluations: list[tuple[int, float]] = field(default_factory=list)
    best_policy: bytes | None = None

    def follow(self, keep: KeepBestPolicy, iteration: int, policy: th.nn.Module) -> None:
        """Take the callback's scores after its evaluation of iteration ``iteration``, and the policy's
        parameters if that evaluation was a new best (KeepBestPolicy keeps its copy private).

        :param keep: the callback, after its ``on_rollout_end``.
        :param iteration: the model's iteration.
        :param policy: the model's policy (the one just evaluated).
        """
        if keep.best_iteration == iteration and self.best_iteration != iteration:
            buffer = io.BytesIO()
            th.save({k: v.detach().clone() for k, v in policy.state_dict().items()}, buffer)
            self.best_policy = buffer.getvalue()
        self.best_return = float(keep.best_return)
        self.best_iteration = int(keep.best_iteration)
        self.evaluations = [(int(i), float(s)) for i, s in keep.evaluations]

    def best_state_dict(self) -> dict[str, th.Tensor] | None:
        """The best policy's state dict, or ``None``."""
        if self.best_policy is None:
            return None
        state: dict[str, th.Tensor] = th.load(io.BytesIO(self.best_policy), weights_only=True)
        return state

    def restore_into(self, keep: KeepBestPolicy) -> None:
        """Give the callback these scores back (before training continues), so that it keeps a policy only
        when it beats this state's best; the best parameters stay here (see :meth:`follow`).

        :param keep: a fresh callback with the same seeds, which does not restore its best at the end.
        """
        keep.best_return = self.best_return
        keep.best_iteration = self.best_iteration
        keep.evaluations = [(int(i), float(s)) for i, s in self.evaluations]


@dataclass
class RunCheckpoint:
    """One checkpoint of a run: everything its next iteration reads.

    :param settings: the run's training settings.
    :param model_zip: the model, as ``model.save`` writes it (policy, labels, lambda, counters, generator).
    :param progress: the budget spent.
    :param rows: the CSV rows written so far.
    :param random_states: the numpy generators' and Python's states (JSON values, see :func:`capture_random_states`).
    :param torch_random_state: ``torch.get_rng_state()``'s bytes.
    :param simulated_steps: the dynamics' count of simulated env transitions (not saved with the model).
    :param keep_best: KeepBestPolicy's state.
    :param iteration: the model's iteration (also in the model; here to be read without loading it).
    """

    settings: TrainingSettings
    model_zip: bytes
    progress: BudgetProgress
    rows: list[dict[str, Any]]
    random_states: dict[str, Any]
    torch_random_state: bytes
    simulated_steps: int
    keep_best: KeepBestState
    iteration: int

    def write(self, path: Path) -> None:
        """Replace ``path`` atomically: write a temporary file beside it, flush it to disk, rename it over it.

        :param path: the checkpoint's path.
        """
        state = {
            "format": CHECKPOINT_FORMAT,
            "settings": self.settings.to_json(),
            "progress": asdict(self.progress),
            "rows": self.rows,
            "random_states": self.random_states,
            "simulated_steps": self.simulated_steps,
            "keep_best": {
                "best_return": self.keep_best.best_return,
                "best_iteration": self.keep_best.best_iteration,
                "evaluations": self.keep_best.evaluations,
            },
            "iteration": self.iteration,
        }
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            # Stored, not deflated: the model zip is compressed already, and a long run's labels are large.
            with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_STORED) as archive:
                archive.writestr("state.json", json.dumps(state))
                archive.writestr("model.zip", self.model_zip)
                archive.writestr("torch_rng_state.bin", self.torch_random_state)
                if self.keep_best.best_policy is not None:
                    archive.writestr("best_policy.pt", self.keep_best.best_policy)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    @classmethod
    def read(cls, path: Path) -> RunCheckpoint:
        """The checkpoint :meth:`write` wrote.

        :param path: the checkpoint's path.
        :return: the checkpoint.
        :raises ResumeError: if it is missing or not a checkpoint of this script's format.
        """
        if not path.is_file():
            raise ResumeError(f"no checkpoint to resume: {path} does not exist")
        try:
            with zipfile.ZipFile(path) as archive:
                state = json.loads(archive.read("state.json"))
                model_zip = archive.read("model.zip")
                torch_state = archive.read("torch_rng_state.bin")
                names = archive.namelist()
                best_policy = archive.read("best_policy.pt") if "best_policy.pt" in names else None
        except (zipfile.BadZipFile, KeyError, json.JSONDecodeError) as e:
            raise ResumeError(f"{path} is not a checkpoint of train_mpc_gps.py: {e}") from e
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ResumeError(
                f"{path} has checkpoint format {state.get('format')!r}; this script reads {CHECKPOINT_FORMAT}"
            )
        keep = state["keep_best"]
        return cls(
            settings=TrainingSettings.from_json(state["settings"]),
            model_zip=model_zip,
            progress=BudgetProgress(**state["progress"]),
            rows=list(state["rows"]),
            random_states=state["random_states"],
            torch_random_state=torch_state,
            simulated_steps=int(state["simulated_steps"]),
            keep_best=KeepBestState(
                float(keep["best_return"]),
                int(keep["best_iteration"]),
                [(int(i), float(s)) for i, s in keep["evaluations"]],
                best_policy,
            ),
            iteration=int(state["iteration"]),
        )


def simulated_steps(model: MPCGuidedGPS) -> int:
    """The model's count of simulated env transitions (``time/sim_steps``).

    :param model: a model that can train (one with dynamics).
    """
    if model.dynamics is None:
        raise RuntimeError("the model has no dynamics (loaded without an env)")
    return int(model.dynamics.simulated_steps)


# ---------------------------------------------------------------------------------------------- TensorBoard
Counters = dict[int, tuple[int, int | None]]
"""Iteration -> (sample env steps, simulated steps or ``None``)."""


def sb3_counters(tb_dir: Path) -> Counters:
    """The counters of each iteration as SB3's logger recorded them in the run's own TensorBoard run
    (``tb_dir/mpcgps_*``): for the CSV rows of runs that did not record ``env_steps`` and ``sim_steps``.

    The logger dumps every iteration at ``step = num_timesteps``: ``gps/iteration`` names the iteration
    of each dump, ``time/initialization_s`` marks the initialization's (iteration 0), ``time/sim_steps`` is
    the simulated-step count (a float32 there: exact below 2**24, within a few steps above; the
    initialization does not log it, so iteration 0 has none).

    :param tb_dir: the run's ``tb/`` folder.
    :return: the counters of every iteration found (empty without an SB3 run).
    """
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    counters: Counters = {}
    for run in sorted(tb_dir.glob(f"{TB_RUN_NAME}_*")):
        events = EventAccumulator(str(run), size_guidance={"scalars": 0})  # 0: keep every event
        events.Reload()
        tags = set(events.Tags()["scalars"])
        sim = (
            {e.step: int(round(e.value)) for e in events.Scalars("time/sim_steps")} if "time/sim_steps" in tags else {}
        )
        positions = (
            [(e.step, int(round(e.value))) for e in events.Scalars("gps/iteration")] if "gps/iteration" in tags else []
        )
        if "time/initialization_s" in tags:
            positions += [(e.step, 0) for e in events.Scalars("time/initialization_s")]
        for step, iteration in positions:
            counters[iteration] = (int(step), sim.get(step))  # a later session's dump of an iteration wins
    return counters


def write_eval_point(writers: EvalWriters, row: dict[str, Any], counters: Counters) -> bool:
    """Write one CSV row's held-out evaluation on the shared evaluation curves: ``eval/return`` (and
    ``eval/fall_rate``, ``eval/velocity`` where the row has them) and ``time/*``, against each axis whose
    position the row (or ``counters``, for rows without ``env_steps``) knows. The GPS cost is not measured
    on these episodes (they end at termination; the benchmark's cost steps on), so ``eval/cost`` is left out.

    :param writers: the run's writers.
    :param row: a CSV row.
    :param counters: counters for rows that lack them (:func:`sb3_counters`).
    :return: whether the row had an evaluation to write.
    """
    values = {tag: float(row[column]) for column, tag in EVAL_COLUMNS.items() if row.get(column) is not None}
    if "eval/return" not in values:
        return False
    iteration = int(row["iteration"])
    env, sim = row.get("env_steps"), row.get("sim_steps")
    if env is None and iteration in counters:
        env, sim = counters[iteration]
    axes: dict[str, float] = {"wall_s": float(row["wall_s"]), "iteration": iteration}
    if env is not None:
        axes["env_steps"] = values["time/env_steps"] = int(env)
    if sim is not None:
        axes["sim_steps"] = values["time/sim_steps"] = int(sim)
    values["time/wall_s"], values["time/iteration"] = float(row["wall_s"]), iteration
    writers.write_scalars(axes, values)
    return True


def write_final_point(writers: EvalWriters, summary: dict[str, Any]) -> None:
    """Write the final evaluation of ``evaluation.json`` (the kept policy on the held-out seeds, the
    benchmark's evaluation: the same tags as a benchmark run's final point, ``eval/cost`` included) at the
    run's final counters.

    :param writers: the run's writers.
    :param summary: ``evaluation.json``'s object.
    """
    bench = summary["benchmark"]
    values = {
        f"eval/{tag}": float(bench[key])
        for tag, key in (("return", "ret"), ("cost", "cost"), ("fall_rate", "fall_rate"), ("velocity", "velocity"))
    }
    axes: dict[str, float] = {"wall_s": float(summary["train_seconds"]), "iteration": int(summary["iterations"])}
    axes["env_steps"] = values["time/env_steps"] = int(summary["num_timesteps"])
    if summary.get("sim_steps") is not None:
        axes["sim_steps"] = values["time/sim_steps"] = int(summary["sim_steps"])
    values["time/wall_s"], values["time/iteration"] = axes["wall_s"], axes["iteration"]
    writers.write_scalars(axes, values)


def rebuild_eval_curves(
    out: Path, rows: Sequence[dict[str, Any]], summary: dict[str, Any] | None = None
) -> EvalWriters:
    """Delete the run's evaluation curves (``out/tb/<axis>/``) and write them again from its rows (and its
    final evaluation): the same points however many sessions wrote them.

    :param out: the run's output folder.
    :param rows: its CSV rows.
    :param summary: ``evaluation.json``'s object, or ``None`` (a run still training).
    :return: the writers, open (close them).
    """
    from sb3_gps.bench.callbacks import EvalWriters

    counters = sb3_counters(out / "tb") if any(r.get("env_steps") is None for r in rows) else {}
    writers = EvalWriters(out / "tb", rebuild=True)
    for row in rows:
        write_eval_point(writers, row, counters)
    if summary is not None:
        write_final_point(writers, summary)
    return writers


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of ``iterations.csv`` as numbers (an empty cell: no such value in that row).

    :param path: the CSV.
    :return: the rows.
    """
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return [
        {k: (int(float(v)) if k in INTEGER_COLUMNS else float(v)) for k, v in row.items() if v not in ("", None)}
        for row in rows
    ]


def export_tensorboard(out: Path) -> int:
    """Rebuild the evaluation curves of the run in ``out`` from ``iterations.csv`` (and ``evaluation.json``
    if the run has finished); idempotent, for runs written before the curves existed.

    :param out: the run's output folder.
    :return: the points written (rows with an evaluation, plus the final evaluation).
    :raises FileNotFoundError: without ``out/iterations.csv``.
    """
    path = out / "iterations.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: not a run of this script")
    rows = read_rows(path)
    summary_path = out / "evaluation.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else None
    rebuild_eval_curves(out, rows, summary).close()
    return sum(r.get("best/eval_return") is not None for r in rows) + (summary is not None)


# ---------------------------------------------------------------------------------------------- the callback
class IterationLog(BaseCallback):
    """After every collection phase: one CSV row of the model's logged values, wall time and memory, then a
    checkpoint; stops training when the next iteration would overrun the budget (the last one's duration as
    the estimate) or when ``max_iterations`` iterations have run.

    :param out: the run's output folder (``iterations.csv`` and ``checkpoint.zip`` go there).
    :param settings: the run's training settings (written into each checkpoint).
    :param keep: the run's KeepBestPolicy (its state goes into each checkpoint; it must come before this
        callback in the callback list, so that its evaluation of the phase is in the checkpoint).
    :param budget_s: the run's wall-clock budget in seconds, over all its sessions.
    :param max_iterations: stop after this many iterations in total, or ``None``.
    :param progress: the budget spent by earlier sessions (a resumed run's), or a fresh one.
    :param rows: the CSV rows of earlier sessions.
    :param keep_best: KeepBestPolicy's state after earlier sessions (with their best policy), or a fresh one.
    :param clock: the wall clock in seconds (a monotonic one; tests may pass a fake).
    :param tensorboard: write the benchmark's shared evaluation curves (``eval/*``, ``time/*`` against the four
        axes of :class:`~sb3_gps.bench.callbacks.EvalWriters`, in ``out/tb/<axis>/``): rebuilt from ``rows``
        first, then one point per phase. Call :meth:`close` at the end.
    """

    def __init__(
        self,
        out: Path,
        settings: TrainingSettings,
        keep: KeepBestPolicy,
        budget_s: float,
        max_iterations: int | None = None,
        progress: BudgetProgress | None = None,
        rows: Sequence[dict[str, Any]] = (),
        keep_best: KeepBestState | None = None,
        clock: Callable[[], float] = time.perf_counter,
        tensorboard: bool = True,
    ) -> None:
        super().__init__()
        # Rebuilt, not appended to: points an earlier session wrote after its last checkpoint must go.
        self.writers = rebuild_eval_curves(out, rows) if tensorboard else None
        self.csv_path = out / "iterations.csv"
        self.checkpoint_path = out / CHECKPOINT_FILE
        self.settings = settings
        self.keep = keep
        self.budget_s = float(budget_s)
        self.max_iterations = max_iterations
        self.progress = BudgetProgress() if progress is None else progress
        self.rows: list[dict[str, Any]] = [dict(r) for r in rows]
        self.keep_best = KeepBestState() if keep_best is None else keep_best
        self.clock = clock
        self.start = clock()
        self.spent_before = self.progress.spent_s
        self.last = self.start
        self.continue_after_phase: bool | None = None
        self.write_csv()

    def close(self) -> None:
        """Close the TensorBoard writers of the evaluation curves."""
        if self.writers is not None:
            self.writers.close()
            self.writers = None

    def spent_s(self, now: float) -> float:
        """The budget spent by the run at clock reading ``now`` (earlier sessions included).

        :param now: a reading of :attr:`clock`.
        """
        return self.spent_before + (now - self.start)

    def should_stop(self, spent_s: float, phase_s: float, iteration: int) -> bool:
        """Whether to stop after the phase that ended with ``iteration`` iterations and ``spent_s`` spent.

        :param spent_s: the budget spent.
        :param phase_s: the phase's duration (the estimate of the next one's).
        :param iteration: the model's iteration count.
        """
        if self.max_iterations is not None and iteration >= self.max_iterations:
            return True
        return spent_s + phase_s > self.budget_s

    def _on_training_start(self) -> None:
        # time/time_elapsed continues across sessions, so that TensorBoard's wall-clock axis does too.
        self.model.start_time = time.time_ns() - int(self.spent_before * 1e9)

    def _on_rollout_start(self) -> None:
        self.continue_after_phase = None

    def _on_step(self) -> bool:
        # GPS calls on_step after the phase's work and before on_rollout_end, and only on_step can stop
        # learn before the next iteration: decide on the first call of the phase.
        if self.continue_after_phase is None:
            now = self.clock()
            iteration = int(getattr(self.model, "iteration", 0))
            self.continue_after_phase = not self.should_stop(self.spent_s(now), now - self.last, iteration)
        return self.continue_after_phase

    def _on_rollout_end(self) -> None:
        now = self.clock()
        model = self.model
        logged = model.logger.name_to_value
        row: dict[str, Any] = {
            "iteration": int(getattr(model, "iteration", 0)),
            "wall_s": round(self.spent_s(now), 2),
            "phase_s": round(now - self.last, 2),
            "rss_mb": round(resident_mb(), 1),
        }
        for key in CSV_KEYS:
            if key in logged:
                row[key] = round(float(logged[key]), 4)
        # The counters of the shared evaluation curves' axes, and KeepBestPolicy's fall rate and velocity of the
        # same held-out episodes as best/eval_return (the eval/* tags of EvalWriters).
        row["env_steps"] = int(model.num_timesteps)
        row["sim_steps"] = simulated_steps(model)  # type: ignore[arg-type]
        held_out = self.keep.last_evaluation
        if held_out is not None and held_out.position == row["iteration"]:
            row["best/eval_fall_rate"] = round(held_out.fall_rate, 4)
            row["best/eval_velocity"] = round(held_out.velocity, 4)
        self.rows.append(row)
        self.write_csv()
        self.keep_best.follow(self.keep, row["iteration"], model.policy)
        self.progress.spent_s = self.spent_s(now)
        self.progress.last_phase_s = now - self.last
        if row["iteration"] == 0:
            # learn dumps the logger after each iteration, not after the initialization (whose values it would
            # fold into iteration 1's dump); dumping here puts them on disk before the checkpoint that a resume
            # would start from, which never logs them again.
            model.logger.dump(step=model.num_timesteps)
        self.write_checkpoint()
        if self.writers is not None:
            # After the checkpoint: a point is on the curves only once a resume would keep its iteration.
            write_eval_point(self.writers, row, {})
        self.last = now

    def write_csv(self) -> None:
        """Rewrite ``iterations.csv`` with every row so far (atomically: a resumed run's rows continue it)."""
        if not self.rows:
            return
        last = self.rows[-1]
        keys = sorted({k for r in self.rows for k in r}, key=lambda k: (k not in last, k))
        tmp = self.csv_path.with_name(self.csv_path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=keys)
            writer.writeheader()
            writer.writerows(self.rows)
        os.replace(tmp, self.csv_path)

    def write_checkpoint(self) -> None:
        """Replace the checkpoint with the model's and the run's state now."""
        model: MPCGuidedGPS = self.model  # type: ignore[assignment]
        buffer = io.BytesIO()
        model.save(buffer)
        states, torch_state = capture_random_states(model)
        RunCheckpoint(
            settings=self.settings,
            model_zip=buffer.getvalue(),
            progress=dataclasses.replace(self.progress),
            rows=[dict(r) for r in self.rows],
            random_states=states,
            torch_random_state=torch_state,
            simulated_steps=simulated_steps(model),
            keep_best=dataclasses.replace(self.keep_best, evaluations=list(self.keep_best.evaluations)),
            iteration=int(model.iteration),
        ).write(self.checkpoint_path)


# ---------------------------------------------------------------------------------------------- training
@dataclass
class TrainingOutcome:
    """A finished (or budget-exhausted) training session.

    :param model: the model, holding the best policy KeepBestPolicy found.
    :param keep_best: KeepBestPolicy's final state, with the best policy.
    :param rows: every CSV row of the run.
    :param progress: the budget spent by the whole run.
    """

    model: MPCGuidedGPS
    keep_best: KeepBestState
    rows: list[dict[str, Any]]
    progress: BudgetProgress


@dataclass(frozen=True)
class Resources:
    """How a session computes, which does not change what it computes: it may differ between the sessions
    of a run.

    :param threads: simulation threads, or ``None`` for every core.
    :param executor: where the labelled episodes run: ``"serial"``, ``"process"`` or ``"ray"`` (the same
        labels and policy on each; see :class:`~sb3_gps.algos.mpc_guided.MPCGuidedGPS`).
    :param workers: worker processes or Ray CPUs of a parallel executor, or ``None`` for its default.
    """

    threads: int | None = None
    executor: str = "serial"
    workers: int | None = None


def build_model(settings: TrainingSettings, out: Path, resources: Resources, verbose: int) -> MPCGuidedGPS:
    """A fresh model with the run's settings.

    :param settings: the training settings.
    :param out: the run's output folder (TensorBoard logs go to ``out/tb``).
    :param resources: threads and label executor.
    :param verbose: SB3's verbosity.
    :return: the model.
    """
    from sb3_gps import MPCGuidedGPS

    mpc = settings.mpc_settings()
    return MPCGuidedGPS(
        "MlpPolicy",
        settings.env,
        teacher_settings=mpc.teacher_settings(),
        n_conditions=settings.conditions,
        horizon=settings.horizon,
        exploration_std=mpc.exploration_std,
        mixing=mpc.mixing(),
        dual_step_size=mpc.dual_step_size,
        policy_kwargs={"net_arch": list(settings.hidden)},
        policy_fit_iterations=settings.policy_fit_iterations,
        n_threads=resources.threads,
        executor=resources.executor,
        n_workers=resources.workers,
        seed=settings.seed,
        tensorboard_log=str(out / "tb"),
        verbose=verbose,
    )


def load_checkpoint(out: Path, settings: TrainingSettings) -> RunCheckpoint:
    """The last checkpoint of the run in ``out``, checked against the settings asked for.

    :param out: the run's output folder.
    :param settings: the training settings of this session.
    :return: the checkpoint.
    :raises ResumeError: if the folder or its checkpoint is missing or unreadable, or the settings differ.
    """
    if not out.is_dir():
        raise ResumeError(f"cannot resume {out}: no such folder")
    checkpoint = RunCheckpoint.read(out / CHECKPOINT_FILE)
    differences = checkpoint.settings.differences(settings)
    if differences:
        raise ResumeError(
            f"cannot resume {out}: its checkpoint was trained with other settings: " + "; ".join(differences)
        )
    return checkpoint


def train(
    settings: TrainingSettings,
    out: Path,
    budget_minutes: float,
    *,
    max_iterations: int | None = None,
    resume: bool = False,
    resources: Resources | None = None,
    verbose: int = 1,
    callbacks: Sequence[BaseCallback] = (),
    clock: Callable[[], float] = time.perf_counter,
) -> TrainingOutcome:
    """Train (or continue training) the run in ``out`` until its budget or iteration count is reached.

    :param settings: the training settings.
    :param out: the run's output folder (created if needed).
    :param budget_minutes: the run's wall-clock budget, over all its sessions.
    :param max_iterations: stop after this many iterations in total, or ``None`` (the budget alone).
    :param resume: continue from ``out``'s checkpoint instead of starting afresh.
    :param resources: threads and label executor (default: ``Resources()``, every core, serial labelling).
    :param verbose: SB3's verbosity.
    :param callbacks: more SB3 callbacks, called after KeepBestPolicy and before the checkpoint (e.g. a
        test's fault injection).
    :param clock: the wall clock the budget is measured with (tests may pass a fake).
    :return: the outcome: the model with its best policy loaded, and the run's logs.
    :raises ResumeError: for a bad ``--resume`` folder, or a fresh run in a folder that holds a checkpoint.
    """
    import gymnasium as gym
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_gps import MPCGuidedGPS
    from sb3_gps.callbacks import KeepBestPolicy

    if max_iterations is not None and max_iterations < 0:
        raise ValueError(f"max_iterations must be >= 0, got {max_iterations}")
    resources = Resources() if resources is None else resources
    budget_s = budget_minutes * 60.0
    # The run keeps the best parameters itself (KeepBestState.follow), in the checkpoint across sessions.
    keep = KeepBestPolicy(settings.env, seeds=SELECTION_SEEDS, max_steps=settings.selection_steps, restore_at_end=False)
    pre_callbacks: list[BaseCallback] = []
    if resume:
        checkpoint = load_checkpoint(out, settings)
        model = MPCGuidedGPS.load(
            io.BytesIO(checkpoint.model_zip),
            # Wrapped as a fresh model wraps its env (SB3's load would say so on stdout, at the saved verbosity).
            env=DummyVecEnv([lambda: Monitor(gym.make(settings.env))]),
            n_threads=resources.threads,
            executor=resources.executor,
            n_workers=resources.workers,
            tensorboard_log=str(out / "tb"),
            verbose=verbose,
        )
        if model.dynamics is not None:  # (it has: it was loaded with an env)
            model.dynamics.simulated_steps = checkpoint.simulated_steps
        checkpoint.keep_best.restore_into(keep)
        rows, keep_best = checkpoint.rows, checkpoint.keep_best
        pre_callbacks.append(RestoreRandomStates(checkpoint.random_states, checkpoint.torch_random_state))
        progress = dataclasses.replace(checkpoint.progress)
        reached = max_iterations is not None and model.iteration >= max_iterations
        finished = reached or progress.next_phase_overruns(budget_s)
        if not finished:
            progress.sessions += 1
    else:
        if (out / CHECKPOINT_FILE).exists():
            raise ResumeError(
                f"{out} already holds a run's checkpoint: pass --resume {out} to continue it, or another --out"
            )
        out.mkdir(parents=True, exist_ok=True)
        model = build_model(settings, out, resources, verbose)
        progress, rows, keep_best, finished = BudgetProgress(), [], KeepBestState(), False
    log = IterationLog(out, settings, keep, budget_s, max_iterations, progress, rows, keep_best, clock)
    try:
        if not finished:  # (else the budget or the iteration count is reached already)
            model.learn(
                10**9,
                callback=[*pre_callbacks, keep, *callbacks, log],
                tb_log_name=TB_RUN_NAME,
                reset_num_timesteps=not resume,
            )
    finally:
        model.close_executor()  # its workers, if any: evaluation does not label
        log.close()
    best = log.keep_best.best_state_dict()
    if best is not None:
        model.policy.load_state_dict(best)  # as KeepBestPolicy restores it at the end of training
    return TrainingOutcome(model, log.keep_best, log.rows, log.progress)


# ---------------------------------------------------------------------------------------------- evaluation
def evaluate(
    outcome: TrainingOutcome, settings: TrainingSettings, eval_seed: int, eval_episodes: int, arguments: dict[str, Any]
) -> dict[str, Any]:
    """Judge the kept policy as the hopping/walking issue asks.

    :param outcome: the training's outcome.
    :param settings: the training settings.
    :param eval_seed: the first evaluation reset seed.
    :param eval_episodes: evaluation episodes (seeds ``eval_seed ..``).
    :param arguments: the command line's values, recorded in the summary.
    :return: the summary written to ``evaluation.json``.
    """
    from sb3_gps.bench.config import EvalSettings
    from sb3_gps.bench.evaluation import evaluate_predictor, model_predictor
    from sb3_gps.evaluation import evaluate_policy_episodes

    model, rows = outcome.model, outcome.rows
    seeds = list(range(eval_seed, eval_seed + eval_episodes))
    episodes = evaluate_policy_episodes(
        lambda o: model.predict(o, deterministic=True)[0], settings.env, seeds, horizon=1000, max_steps=1000
    )
    bench_eval = evaluate_predictor(model_predictor(model), settings.env, EvalSettings(seeds=tuple(seeds)))
    return {
        "env": settings.env,
        "seed": settings.seed,
        "args": arguments,
        "iterations": model.iteration,
        "kept_iteration": outcome.keep_best.best_iteration,
        "kept_selection_return": outcome.keep_best.best_return,
        "train_seconds": outcome.progress.spent_s,
        "sessions": outcome.progress.sessions,
        "num_timesteps": model.num_timesteps,
        "sim_steps": model.dynamics.simulated_steps if model.dynamics is not None else None,
        "labels": len(model.labels) if model.labels is not None else 0,
        "temperature": model.temperature,
        "lambda": model.lam,
        "healthy_1000": int(sum(e.healthy_steps >= 1000 for e in episodes)),
        "episodes_evaluated": len(episodes),
        "mean_velocity": float(np.mean([e.mean_velocity for e in episodes])),
        "mean_return_1000": float(np.mean([e.total_reward for e in episodes])),
        "max_rss_mb": max(r["rss_mb"] for r in rows) if rows else None,
        "rss_mb_first_last": [rows[0]["rss_mb"], rows[-1]["rss_mb"]] if rows else None,
        "episodes": [asdict(e) for e in episodes],
        "benchmark": {k: v for k, v in bench_eval.to_dict().items() if k != "episodes"},
    }


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line.

    :param argv: the arguments (``None``: ``sys.argv``).
    :return: the parsed values.
    """
    defaults = TrainingSettings()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default=defaults.env)
    p.add_argument("--seed", type=int, default=defaults.seed)
    p.add_argument("--budget-minutes", type=float, default=45.0, help="over all sessions of a resumed run")
    p.add_argument("--max-iterations", type=int, default=None, help="stop after this many iterations in total")
    p.add_argument("--conditions", type=int, default=defaults.conditions, help="episodes per iteration")
    p.add_argument("--horizon", type=int, default=defaults.horizon, help="longest training episode")
    p.add_argument("--teacher-horizon", type=int, default=defaults.teacher_horizon)
    p.add_argument("--iterations-per-replan", type=int, default=defaults.iterations_per_replan)
    p.add_argument("--teacher-tolerance", type=float, default=defaults.teacher_tolerance)
    p.add_argument("--teacher-warm-start-mu", type=float, default=defaults.teacher_warm_start_mu)
    p.add_argument("--replan-every", type=int, default=defaults.replan_every)
    p.add_argument("--initial-iterations", type=int, default=defaults.initial_iterations)
    p.add_argument("--exploration-std", type=float, default=defaults.exploration_std)
    p.add_argument("--beta-decay", type=float, default=defaults.beta_decay)
    p.add_argument("--beta-minimum", type=float, default=defaults.beta_minimum, help="floor of DAgger's beta")
    p.add_argument("--dual-step-size", type=float, default=defaults.dual_step_size)
    p.add_argument("--hidden", type=int, nargs="+", default=list(defaults.hidden))
    p.add_argument("--policy-fit-iterations", type=int, default=defaults.policy_fit_iterations)
    p.add_argument("--selection-steps", type=int, default=defaults.selection_steps, help="KeepBestPolicy's episodes")
    p.add_argument("--threads", type=int, default=None, help="simulation threads (default: all cores)")
    p.add_argument("--executor", choices=("serial", "process", "ray"), default="serial", help="labelling workers")
    p.add_argument("--workers", type=int, default=None, help="workers of --executor process or ray")
    p.add_argument("--eval-seed", type=int, default=1000)
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--resume", type=Path, default=None, metavar="DIR", help="continue the run in DIR")
    p.add_argument("--verbose", type=int, default=1, help="SB3's verbosity")
    p.add_argument(
        "--export-tensorboard",
        type=Path,
        default=None,
        metavar="DIR",
        help="only rebuild DIR/tb/<axis>/ (the shared eval/* and time/* curves) from DIR's iterations.csv and "
        "evaluation.json, then exit",
    )
    return p.parse_args(argv)


def settings_from_args(args: argparse.Namespace) -> TrainingSettings:
    """The training settings of the command line.

    :param args: the parsed command line.
    :return: the settings.
    """
    names = [f.name for f in dataclasses.fields(TrainingSettings)]
    values = {name: getattr(args, name) for name in names}
    return TrainingSettings(**{**values, "hidden": tuple(values["hidden"])})


def main(argv: Sequence[str] | None = None) -> None:
    """The command line (see the module docstring).

    :param argv: the arguments (``None``: ``sys.argv``).
    """
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    if args.export_tensorboard is not None:
        points = export_tensorboard(args.export_tensorboard)
        axes = "{env_steps,sim_steps,wall_s,iteration}"
        print(f"wrote {points} evaluation points to {args.export_tensorboard / 'tb'}/{axes}")  # the script's output
        return
    settings = settings_from_args(args)
    if args.resume is not None and args.out is not None and args.out.resolve() != args.resume.resolve():
        raise SystemExit(f"--out {args.out} and --resume {args.resume} differ: a resumed run writes where it was")
    out = args.resume or args.out or Path("runs/mpcgps") / f"{settings.env}_seed{settings.seed}"
    try:
        outcome = train(
            settings,
            out,
            args.budget_minutes,
            max_iterations=args.max_iterations,
            resume=args.resume is not None,
            resources=Resources(args.threads, args.executor, args.workers),
            verbose=args.verbose,
        )
    except ResumeError as e:
        raise SystemExit(f"train_mpc_gps.py: {e}") from e
    outcome.model.save(out / "model")
    arguments = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    summary = evaluate(outcome, settings, args.eval_seed, args.eval_episodes, arguments)
    (out / "evaluation.json").write_text(json.dumps(summary, indent=2))
    export_tensorboard(out)  # the curves again, with the final evaluation's point
    print(json.dumps({k: v for k, v in summary.items() if k != "episodes"}, indent=2))  # the script's output


if __name__ == "__main__":
    main()
