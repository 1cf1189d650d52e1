"""Checkpoints of a benchmark run, so that a run longer than a session (``vs-ppo-long``'s 3 hours) resumes.

A resumable algorithm's run (:attr:`~sb3_gps.bench.registry.AlgoSpec.resumable`: PPO, A2C, SAC and MPCGuidedGPS)
replaces ``checkpoint.zip`` in its directory between collection phases (``on_rollout_start``: the previous
phase, its update and its evaluations are done, the next has not begun): a GPS run after every iteration, an
SB3 run once :attr:`~sb3_gps.bench.config.RunSpec.checkpoint_every_seconds` of training have passed since the
last. The file is written beside the old one, flushed to disk and renamed over it, so a run killed at any
moment leaves the previous checkpoint whole. ``sb3-gps-bench run`` then continues an interrupted run from its
checkpoint (:func:`read_checkpoint`; a run without one, or with one of other settings, starts again) and
deletes the checkpoint once ``result.json`` is written.

What a checkpoint holds (:class:`BenchCheckpoint`): the model (``model.save``: the policy and its optimizer,
``num_timesteps``, the learning-rate schedule's progress; a GPS model's iteration, labels, lambda and its
per-episode generators' root seed), a ``VecNormalize``'s statistics, SAC's replay buffer
(``save_replay_buffer``), a GPS model's simulated-step count, the random states (the algorithm's, the env's and
the action space's generators where the model has them, numpy's, Python's and torch's global ones), the
budget spent (training seconds over all sessions; periodic evaluations excluded, as in the budget), the
periodic evaluations (:class:`~sb3_gps.bench.callbacks.EvalPoint`) and the KeepBestPolicy's scores and best
policy so far.

What a resume preserves. MPCGuidedGPS continues bit for bit: the same policy and labels as a run never
interrupted (its phases draw only from the restored generators; ``tests/test_bench_resume.py``). The SB3
algorithms do not: their env is mid-episode at a checkpoint, and the resumed run starts new episodes from a
fresh ``reset`` (the episode in progress is cut; a SAC buffer keeps its transitions), the episode-statistics
window (``rollout/ep_rew_mean``) starts empty and the last update's ``train/*`` values, not yet dumped, are not
logged. Weights, optimizer state, normalization statistics, step counters, the replay buffer and the schedule
continue. The budget counts across sessions (the time of a phase lost to a kill is not charged), the
TensorBoard curves continue: the evaluation curves (``tb/<axis>/``) are rebuilt from the checkpoint's points
so that a point written after it does not appear twice, and SB3's own run continues in ``tb/train_1``, its
``time/time_elapsed`` from the budget spent.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import os
import pickle
import random
import time
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

from sb3_gps.bench.config import RunSpec

if TYPE_CHECKING:
    from sb3_gps.bench.callbacks import BenchCallback
    from sb3_gps.callbacks import KeepBestPolicy

logger = logging.getLogger(__name__)

CHECKPOINT_FILE = "checkpoint.zip"
"""A run's checkpoint, in its directory."""
CHECKPOINT_FORMAT = 1
"""Version of :class:`BenchCheckpoint`'s layout; a checkpoint of another version is not resumed."""
VARIABLE_SPEC_FIELDS = ("out", "threads", "budget", "progress", "checkpoint_every_seconds", "plan_cache")
"""Fields of a :class:`~sb3_gps.bench.config.RunSpec` that may differ between the sessions of a run (how and
how long it trains, not what): the others must match the checkpoint's."""


# ---------------------------------------------------------------------------------------------- random states
def to_json(value: Any) -> Any:
    """A random state as JSON values: arrays become ``{"ndarray": list, "dtype": name}``, tuples lists.

    :param value: a generator's state, numpy's or Python's global state.
    :return: JSON values (:func:`from_json` undoes it).
    """
    if isinstance(value, np.ndarray):
        return {"ndarray": value.tolist(), "dtype": value.dtype.str}
    if isinstance(value, dict):
        return {k: to_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_json(v) for v in value]
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


def from_json(value: Any) -> Any:
    """Undo :func:`to_json` (lists stay lists; callers turn them into the tuples their API needs).

    :param value: JSON values.
    :return: the state.
    """
    if isinstance(value, dict):
        if set(value) == {"ndarray", "dtype"}:
            return np.asarray(value["ndarray"], dtype=np.dtype(value["dtype"]))
        return {k: from_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [from_json(v) for v in value]
    return value


def generators(model: BaseAlgorithm) -> dict[str, np.random.Generator]:
    """The numpy generators a run draws from, by name: a GPS model's own (``algorithm``: mixing and exploration
    noise) and its env's (``env``: reset noise; every episode reseeds it, but SB3 and gymnasium draw from it
    too), and the action space's (``action_space``: SB3 seeds it; SAC's first random actions draw from it).

    :param model: the model being trained.
    :return: the generators it has.
    :raises RuntimeError: for a GPS model without dynamics (loaded without an env).
    """
    out: dict[str, np.random.Generator] = {}
    if hasattr(model, "dynamics"):
        dynamics = model.dynamics
        if dynamics is None:
            raise RuntimeError("the model has no dynamics (loaded without an env)")
        rng = getattr(model, "rng", None)
        if isinstance(rng, np.random.Generator):
            out["algorithm"] = rng
        out["env"] = dynamics.env.unwrapped.np_random
    out["action_space"] = model.action_space.np_random
    return out


def capture_random_states(model: BaseAlgorithm) -> tuple[dict[str, Any], bytes]:
    """Every random state the run's next phase could read.

    :param model: the model being trained.
    :return: the numpy generators', numpy's global and Python's states as JSON values, and torch's state.
    """
    states = {name: to_json(gen.bit_generator.state) for name, gen in generators(model).items()}
    # The legacy global generator: SB3's set_random_seed seeds it, and libraries may draw from it.
    states["numpy_global"] = to_json(np.random.get_state())  # noqa: NPY002
    states["python"] = to_json(random.getstate())
    return states, th.get_rng_state().numpy().tobytes()


def restore_random_states(model: BaseAlgorithm, states: dict[str, Any], torch_state: bytes) -> None:
    """Set every random state :func:`capture_random_states` captured.

    :param model: the loaded model.
    :param states: the JSON states.
    :param torch_state: torch's state.
    """
    for name, gen in generators(model).items():
        if name in states:
            gen.bit_generator.state = from_json(states[name])
    kind, keys, pos, has_gauss, cached = from_json(states["numpy_global"])
    np.random.set_state((kind, keys, pos, has_gauss, cached))  # noqa: NPY002
    version, internal, gauss_next = states["python"]
    random.setstate((version, tuple(internal), gauss_next))
    th.set_rng_state(th.frombuffer(bytearray(torch_state), dtype=th.uint8).clone())


class RestoreRandomStates(BaseCallback):
    """Set a checkpoint's random states when a resumed ``learn`` starts (after SB3's setup, which reseeds
    and resets the env); first in the callback list, before anything draws.

    :param states: the numpy generators', numpy's global and Python's states.
    :param torch_state: torch's state.
    """

    def __init__(self, states: dict[str, Any], torch_state: bytes) -> None:
        super().__init__()
        self.states = states
        self.torch_state = torch_state

    def _on_training_start(self) -> None:
        restore_random_states(self.model, self.states, self.torch_state)

    def _on_step(self) -> bool:
        return True


def write_zip_atomic(path: Path, entries: dict[str, bytes]) -> None:
    """Replace ``path`` by a zip of ``entries`` atomically: written beside it, flushed to disk, renamed over it.

    :param path: the file.
    :param entries: name -> bytes (stored, not deflated: models and buffers are large, and compressed already
        or barely compressible).
    """
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_STORED) as archive:
                for name, data in entries.items():
                    archive.writestr(name, data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------------------------------------- the checkpoint
def spec_identity(spec: RunSpec) -> dict[str, Any]:
    """What a run's sessions must agree on: its spec without :data:`VARIABLE_SPEC_FIELDS`, as JSON values.

    :param spec: the run.
    """
    d = asdict(spec)
    for name in VARIABLE_SPEC_FIELDS:
        d.pop(name, None)
    identity: dict[str, Any] = json.loads(json.dumps(d))  # tuples as lists, as read back from the file
    return identity


@dataclass
class BenchCheckpoint:
    """One checkpoint of a benchmark run (see the module docstring).

    :param identity: :func:`spec_identity` of the run.
    :param model_zip: ``model.save``'s bytes.
    :param spent_s: training seconds spent by every session (:meth:`BenchCallback.elapsed`).
    :param eval_seconds: seconds of periodic evaluation in every session (not in ``spent_s``).
    :param rollouts: collection phases so far.
    :param last_eval: ``(elapsed, env steps, iterations)`` at the last periodic evaluation.
    :param history: the periodic evaluations (``EvalPoint`` fields).
    :param sessions: sessions that have trained the run, this checkpoint's included.
    :param sim_steps: a GPS model's simulated-step count (not saved with the model), or ``None``.
    :param keep_best: KeepBestPolicy's ``best_return``, ``best_iteration``, ``evaluations``, or ``None``.
    :param best_policy: the best policy's state dict (``torch.save``), or ``None``.
    :param best_obs_rms: the normalization statistics it was judged with (pickled), or ``None``.
    :param vec_normalize: the training env's ``VecNormalize`` (pickled, without its envs), or ``None``.
    :param replay_buffer: an off-policy model's replay buffer (``save_replay_buffer``), or ``None``.
    :param random_states: :func:`capture_random_states`' JSON states.
    :param torch_random_state: torch's state.
    :param created: seconds since the epoch when it was written.
    """

    identity: dict[str, Any]
    model_zip: bytes
    spent_s: float
    eval_seconds: float
    rollouts: int
    last_eval: tuple[float, int, int]
    history: list[dict[str, Any]]
    sessions: int
    sim_steps: int | None
    keep_best: dict[str, Any] | None
    best_policy: bytes | None
    best_obs_rms: bytes | None
    vec_normalize: bytes | None
    replay_buffer: bytes | None
    random_states: dict[str, Any]
    torch_random_state: bytes
    created: float = field(default_factory=time.time)

    BLOBS = ("model_zip", "best_policy", "best_obs_rms", "vec_normalize", "replay_buffer", "torch_random_state")
    """The fields stored as zip entries of their own (``<name>.bin``); the others go to ``state.json``."""

    def write(self, path: Path) -> None:
        """Replace ``path`` atomically (:func:`write_zip_atomic`).

        :param path: the checkpoint's path.
        """
        state = {k: v for k, v in asdict(self).items() if k not in self.BLOBS}
        entries = {"state.json": json.dumps({"format": CHECKPOINT_FORMAT, **state}).encode()}
        for name in self.BLOBS:
            data = getattr(self, name)
            if data is not None:
                entries[f"{name}.bin"] = data
        write_zip_atomic(path, entries)

    @classmethod
    def read(cls, path: Path) -> BenchCheckpoint:
        """The checkpoint :meth:`write` wrote.

        :param path: the checkpoint's path.
        :return: the checkpoint.
        :raises ValueError: if it is not a checkpoint of this format.
        """
        try:
            with zipfile.ZipFile(path) as archive:
                state = json.loads(archive.read("state.json"))
                names = set(archive.namelist())
                blobs: dict[str, Any] = {
                    n: archive.read(f"{n}.bin") if f"{n}.bin" in names else None for n in cls.BLOBS
                }
        except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, OSError) as e:
            raise ValueError(f"{path} is not a benchmark checkpoint: {e}") from e
        if state.pop("format", None) != CHECKPOINT_FORMAT:
            raise ValueError(f"{path} is not a checkpoint of format {CHECKPOINT_FORMAT}")
        if blobs["model_zip"] is None or blobs["torch_random_state"] is None:
            raise ValueError(f"{path} lacks the model or torch's random state")
        names = {f.name for f in dataclasses.fields(cls)}
        if set(state) | set(blobs) != names:
            raise ValueError(f"{path} has fields {sorted(set(state) | set(blobs))}, not {sorted(names)}")
        state["last_eval"] = tuple(state["last_eval"])
        return cls(**state, **blobs)


def read_checkpoint(spec: RunSpec) -> BenchCheckpoint | None:
    """The checkpoint of an interrupted run to resume, or ``None`` (none, unreadable, or of other settings:
    the run starts again; a warning says why).

    :param spec: the run.
    """
    path = spec.run_dir / CHECKPOINT_FILE
    if not path.is_file():
        return None
    try:
        checkpoint = BenchCheckpoint.read(path)
    except ValueError as e:
        logger.warning("%s: not resumed, starting again: %s", spec.key, e)
        return None
    if checkpoint.identity != spec_identity(spec):
        differing = sorted(
            k
            for k in set(checkpoint.identity) | set(spec_identity(spec))
            if checkpoint.identity.get(k) != spec_identity(spec).get(k)
        )
        logger.warning("%s: the checkpoint has other settings (%s); starting again", spec.key, ", ".join(differing))
        return None
    return checkpoint


def _pickle_or_none(value: object | None) -> bytes | None:
    return None if value is None else pickle.dumps(value)


def capture(
    spec: RunSpec, model: BaseAlgorithm, bench: BenchCallback, keep: KeepBestPolicy | None, sessions: int
) -> BenchCheckpoint:
    """The run's checkpoint now (between two collection phases).

    :param spec: the run.
    :param model: its model.
    :param bench: its budget and evaluation callback.
    :param keep: its KeepBestPolicy, or ``None``.
    :param sessions: sessions that have trained the run, this one included.
    :return: the checkpoint.
    """
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
    from stable_baselines3.common.vec_env import VecNormalize

    buffer = io.BytesIO()
    model.save(buffer)
    venv = model.get_env()
    replay: bytes | None = None
    if isinstance(model, OffPolicyAlgorithm) and model.replay_buffer is not None:
        replay_bytes = io.BytesIO()
        model.save_replay_buffer(replay_bytes)
        replay = replay_bytes.getvalue()
    best_policy: bytes | None = None
    keep_state: dict[str, Any] | None = None
    if keep is not None:
        keep_state = {
            "best_return": float(keep.best_return),
            "best_iteration": int(keep.best_iteration),
            "evaluations": [[int(i), float(s)] for i, s in keep.evaluations],
        }
        if keep._best_state is not None:
            policy_bytes = io.BytesIO()
            th.save(keep._best_state, policy_bytes)
            best_policy = policy_bytes.getvalue()
    dynamics = getattr(model, "dynamics", None)
    states, torch_state = capture_random_states(model)
    return BenchCheckpoint(
        identity=spec_identity(spec),
        model_zip=buffer.getvalue(),
        spent_s=bench.elapsed(),
        eval_seconds=bench.eval_seconds_before + bench.eval_seconds,
        rollouts=bench.rollouts,
        last_eval=bench._last_eval,
        history=[asdict(p) for p in bench.history],
        sessions=sessions,
        sim_steps=None if dynamics is None else int(dynamics.simulated_steps),
        keep_best=keep_state,
        best_policy=best_policy,
        best_obs_rms=_pickle_or_none(None if keep is None else keep._best_obs_rms),
        vec_normalize=pickle.dumps(venv) if isinstance(venv, VecNormalize) else None,
        replay_buffer=replay,
        random_states=states,
        torch_random_state=torch_state,
    )


def restore_model(
    fresh: BaseAlgorithm, spec: RunSpec, checkpoint: BenchCheckpoint, tensorboard_log: str
) -> BaseAlgorithm:
    """The checkpoint's model, in the env of ``fresh`` (a just built model of the run: its env has the run's
    wrappers and seeds), with its normalization statistics, replay buffer and simulated-step count.

    :param fresh: the run's model as its builder makes it (discarded).
    :param spec: the run.
    :param checkpoint: the checkpoint.
    :param tensorboard_log: the run's ``tb/`` folder (SB3's run continues in it).
    :return: the model to go on training.
    """
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
    from stable_baselines3.common.vec_env import VecNormalize

    from sb3_gps.algos.mpc_guided import MPCGuidedGPS

    venv = fresh.get_env()
    kwargs: dict[str, Any] = {"tensorboard_log": tensorboard_log}
    if isinstance(fresh, MPCGuidedGPS):
        fresh.close_executor()
        kwargs.update(n_threads=spec.threads, executor=spec.gps.mpc.executor, n_workers=spec.gps.mpc.workers)
    else:
        kwargs["device"] = "cpu"
    model = type(fresh).load(io.BytesIO(checkpoint.model_zip), env=venv, **kwargs)
    if checkpoint.vec_normalize is not None and isinstance(venv, VecNormalize):
        saved = pickle.loads(checkpoint.vec_normalize)  # noqa: S301 (the run's own file)
        venv.obs_rms, venv.ret_rms = saved.obs_rms, saved.ret_rms
    if checkpoint.replay_buffer is not None and isinstance(model, OffPolicyAlgorithm):
        model.load_replay_buffer(io.BytesIO(checkpoint.replay_buffer))
    dynamics = getattr(model, "dynamics", None)
    if dynamics is not None and checkpoint.sim_steps is not None:
        dynamics.simulated_steps = checkpoint.sim_steps
    return model


def restore_callbacks(
    checkpoint: BenchCheckpoint, model: BaseAlgorithm, bench: BenchCallback, keep: KeepBestPolicy | None
) -> None:
    """Give the run's callbacks their state back: the budget spent, the periodic evaluations, KeepBestPolicy's
    scores and best policy.

    :param checkpoint: the checkpoint.
    :param model: the restored model (its charge for cached plans is in ``spent_s`` already).
    :param bench: a fresh budget and evaluation callback.
    :param keep: a fresh KeepBestPolicy, or ``None``.
    """
    from sb3_gps.bench.callbacks import EvalPoint

    # elapsed() adds the model's charge for cached plans, which the spent seconds hold already.
    bench.spent_before = checkpoint.spent_s - float(getattr(model, "reused_planning_seconds", 0.0))
    bench.eval_seconds_before = checkpoint.eval_seconds
    bench.rollouts = checkpoint.rollouts
    bench._last_eval = (float(checkpoint.last_eval[0]), int(checkpoint.last_eval[1]), int(checkpoint.last_eval[2]))
    bench.history = [EvalPoint(**p) for p in checkpoint.history]
    if keep is not None and checkpoint.keep_best is not None:
        keep.best_return = float(checkpoint.keep_best["best_return"])
        keep.best_iteration = int(checkpoint.keep_best["best_iteration"])
        keep.evaluations = [(int(i), float(s)) for i, s in checkpoint.keep_best["evaluations"]]
        if checkpoint.best_policy is not None:
            keep._best_state = th.load(io.BytesIO(checkpoint.best_policy), weights_only=True)
        if checkpoint.best_obs_rms is not None:
            keep._best_obs_rms = pickle.loads(checkpoint.best_obs_rms)  # noqa: S301 (the run's own file)


class Checkpointer(BaseCallback):
    """Replace the run's checkpoint between collection phases (see the module docstring): a GPS run's after
    every phase, an SB3 run's once ``every_s`` training seconds have passed since the last. Put it after the
    run's other callbacks.

    :param spec: the run.
    :param bench: the run's budget and evaluation callback.
    :param keep: the run's KeepBestPolicy, or ``None``.
    :param every_s: least training seconds between two checkpoints of an SB3 run.
    :param sessions: sessions that have trained the run, this one included.
    :param resumed: whether this session continues a checkpoint (then SB3's ``time/time_elapsed`` continues).
    """

    def __init__(
        self,
        spec: RunSpec,
        bench: BenchCallback,
        keep: KeepBestPolicy | None,
        every_s: float,
        sessions: int,
        resumed: bool,
    ) -> None:
        super().__init__()
        self.spec = spec
        self.bench = bench
        self.keep = keep
        self.every_s = float(every_s)
        self.sessions = int(sessions)
        self.resumed = resumed
        self.path = spec.run_dir / CHECKPOINT_FILE
        self.written = 0
        self._last: float | None = None

    def _on_training_start(self) -> None:
        self._last = self.bench.elapsed()
        if self.resumed:
            # time/time_elapsed (SB3's logger) continues across sessions, as the budget does.
            self.model.start_time = time.time_ns() - int(self.bench.elapsed() * 1e9)

    def _on_rollout_start(self) -> None:
        if self.bench.rollouts == 0:
            return  # before the first phase: nothing to keep
        gps = hasattr(self.model, "dynamics")
        if not gps and self._last is not None and self.bench.elapsed() - self._last < self.every_s:
            return
        if gps and self.model.logger.name_to_value:
            # GPS' learn dumps after each iteration but not after the initialization: its values would be
            # lost to a resume from this checkpoint, so they go to disk first.
            self.model.logger.dump(step=self.model.num_timesteps)
        self.write()

    def write(self) -> None:
        """Replace the checkpoint with the run's state now."""
        capture(self.spec, self.model, self.bench, self.keep, self.sessions).write(self.path)
        self.written += 1
        self._last = self.bench.elapsed()
        logger.info("%s: checkpoint %d at %.0f s of training", self.spec.key, self.written, self._last)

    def _on_step(self) -> bool:
        return True
