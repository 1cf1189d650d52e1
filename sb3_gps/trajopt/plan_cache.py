"""An opt-in on-disk cache of planned initial trajectory distributions.

Planning one locomotion condition (MPC + full-horizon soft iLQG, :class:`~sb3_gps.trajopt.planner.TrajectoryPlanner`)
takes minutes to a quarter of an hour, and every GPS-family run of a benchmark suite plans the same conditions
again. :class:`PlanCache` stores each planned :class:`~sb3_gps.trajopt.controller.LinearGaussianController`
as an ``.npz`` file named by the SHA-256 of a :class:`PlanKey`, which holds everything that determines the
plan: the env id and make kwargs, a digest of the compiled MuJoCo model (time step, contacts, actuators),
the frame skip, the condition's state bytes, the horizon, the cost (type, repr and its values on a fixed
probe, since a repr need not show every weight), the planner's settings (including the temperature and the
iLQG constants of both stages and the first window's initial guess) and the package version.

Files are written atomically (a temporary file in the same folder, then ``os.replace``) and read with
``allow_pickle=False``. A file that cannot be read, that was written for another key, or whose arrays do not
fit the request is treated as a **miss with a warning** (counted in :attr:`PlanCache.rejected`), not an
error: the cache only saves time, replanning gives the right answer, and the fresh plan overwrites the bad
file; a suite of hour-long runs should not die on a truncated cache file.

Each file also records what its planning cost (wall seconds, simulated steps), so that a run that loads a
plan can be charged for it and equal-budget comparisons stay fair (see ``GuidedPolicySearch.plan_cache``).

Runs in parallel processes may plan the same condition at once (there is no lock); both write the same
content and the last ``os.replace`` wins.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sb3_gps.costs.base import Cost
from sb3_gps.dynamics.base import Array
from sb3_gps.trajopt.controller import LinearGaussianController, StateDiff

logger = logging.getLogger(__name__)

_KEY_ARRAY = "__plan_key__"
_SECONDS_ARRAY = "__plan_seconds__"
_SIM_STEPS_ARRAY = "__plan_sim_steps__"
_PROBE_SEED = 20141  # any fixed seed: the probe only has to be the same for every key


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def cost_fingerprint(cost: Cost, nx: int, nu: int, x0: Array) -> str:
    """A digest of a cost's type, repr and per-step values on a fixed random probe around ``x0``.

    :param cost: the cost.
    :param nx: state dimension.
    :param nu: control dimension.
    :param x0: a state the probe is centred on (so barrier terms see realistic states).
    :return: a hex digest that changes when any weight that affects the cost's values changes.
    """
    gen = np.random.default_rng(_PROBE_SEED)
    T = 8
    X = np.asarray(x0, dtype=np.float64)[None] + 0.1 * gen.standard_normal((T + 1, nx))
    U = 0.5 * gen.standard_normal((T, nu))
    values = np.ascontiguousarray(np.asarray(cost.value(X, U), dtype=np.float64))
    return _digest(f"{type(cost).__module__}.{type(cost).__qualname__}|{cost!r}|".encode() + values.tobytes())


@dataclass(frozen=True)
class PlanKey:
    """Everything that determines one planned initial controller.

    :param env_id: the env's registered id (or ``""``).
    :param env_kwargs: the env's make kwargs as canonical JSON.
    :param model_digest: SHA-256 of the compiled MuJoCo model (``mj_saveModel``).
    :param frame_skip: simulation steps per env step.
    :param control_differences: how the dynamics difference a control at its upper bound, ``"inward"`` or
        ``"clamped"`` (:class:`~sb3_gps.dynamics.mujoco.MujocoDynamics`): the planned gait depends on it.
    :param x0_digest: SHA-256 of the condition's state bytes (float64).
    :param horizon: the trajectory length ``T``.
    :param cost: :func:`cost_fingerprint` of the cost.
    :param planner: the planner's settings as canonical JSON
        (:meth:`~sb3_gps.trajopt.planner.TrajectoryPlanner.fingerprint`).
    :param version: the sb3-gps version.
    """

    env_id: str
    env_kwargs: str
    model_digest: str
    frame_skip: int
    control_differences: str
    x0_digest: str
    horizon: int
    cost: str
    planner: str
    version: str

    def to_json(self) -> str:
        """The key as canonical JSON (sorted keys)."""
        return json.dumps(asdict(self), sort_keys=True)

    def digest(self) -> str:
        """SHA-256 of :meth:`to_json`: the cache file's name."""
        return _digest(self.to_json().encode())


def canonical_json(obj: Any) -> str:
    """``obj`` as sorted-key JSON; values JSON cannot hold (arrays, callables, objects) by their repr.

    :param obj: the value.
    """
    return json.dumps(obj, sort_keys=True, default=repr)


def array_digest(a: Array | None) -> str:
    """SHA-256 of a float64 array's shape and bytes (``"none"`` for ``None``).

    :param a: the array or ``None``.
    """
    if a is None:
        return "none"
    arr = np.ascontiguousarray(np.asarray(a, dtype=np.float64))
    return _digest(repr(arr.shape).encode() + arr.tobytes())


@dataclass(frozen=True)
class CachedPlan:
    """A controller loaded from a :class:`PlanCache`, with what planning it had cost.

    :param controller: the planned controller.
    :param seconds: wall-clock seconds the planning took when it ran.
    :param sim_steps: env transitions the planning simulated (MPC, line searches, finite differences).
    """

    controller: LinearGaussianController
    seconds: float
    sim_steps: int


class PlanCache:
    """A folder of planned initial controllers, one ``<key digest>.npz`` each.

    :param directory: the folder (created on the first store).
    """

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        #: Loads that found a valid file.
        self.hits = 0
        #: Lookups that found no file.
        self.misses = 0
        #: Files that existed but were rejected (unreadable, another key, wrong shapes); also misses.
        self.rejected = 0

    @classmethod
    def coerce(cls, cache: PlanCache | str | Path | None) -> PlanCache | None:
        """A :class:`PlanCache` from a cache, a folder path, or ``None`` (no cache).

        :param cache: the cache or its folder.
        :raises TypeError: for any other type.
        """
        if cache is None or isinstance(cache, PlanCache):
            return cache
        if isinstance(cache, (str, os.PathLike)):
            return cls(cache)
        raise TypeError(f"plan_cache must be a PlanCache, a folder path or None, got {type(cache).__name__}")

    def path(self, key: PlanKey) -> Path:
        """The file that holds ``key``'s controller."""
        return self.directory / f"{key.digest()}.npz"

    def load(
        self, key: PlanKey, nx: int, nu: int, ndx: int | None = None, state_diff: StateDiff | None = None
    ) -> CachedPlan | None:
        """The cached plan of ``key``, or ``None`` on a miss (a rejected file logs a warning).

        :param key: the key.
        :param nx: expected state dimension.
        :param nu: expected control dimension.
        :param ndx: expected dimension of state deviations (the gains' columns); ``None`` means ``nx``.
        :param state_diff: the controller's deviation function (not stored).
        """
        path = self.path(key)
        if not path.is_file():
            self.misses += 1
            return None
        try:
            with np.load(path, allow_pickle=False) as archive:
                arrays = {name: archive[name] for name in archive.files}
            stored_key = str(arrays.pop(_KEY_ARRAY))
            seconds = float(arrays.pop(_SECONDS_ARRAY))
            sim_steps = int(arrays.pop(_SIM_STEPS_ARRAY))
            if stored_key != key.to_json():
                raise ValueError(f"it was written for another key: {stored_key}")
            T = key.horizon
            nd = nx if ndx is None else ndx
            expected = {"X_ref": (T + 1, nx), "U_ref": (T, nu), "K": (T, nu, nd), "k": (T, nu), "chol": (T, nu, nu)}
            for name, shape in expected.items():
                if arrays[name].shape != shape or arrays[name].dtype != np.float64:
                    raise ValueError(f"{name} has shape {arrays[name].shape} {arrays[name].dtype}, expected {shape}")
                if not np.all(np.isfinite(arrays[name])):
                    raise ValueError(f"{name} has non-finite entries")
            controller = LinearGaussianController.from_arrays(arrays, state_diff=state_diff)
        except Exception as exc:  # noqa: BLE001 — any unreadable file is a miss (module docstring)
            self.rejected += 1
            self.misses += 1
            logger.warning("plan cache: ignoring %s and replanning (%s: %s)", path, type(exc).__name__, exc)
            return None
        self.hits += 1
        return CachedPlan(controller, seconds, sim_steps)

    def store(self, key: PlanKey, controller: LinearGaussianController, seconds: float, sim_steps: int) -> Path:
        """Write ``controller`` for ``key`` atomically.

        :param key: the key.
        :param controller: the planned controller.
        :param seconds: wall-clock seconds the planning took.
        :param sim_steps: env transitions the planning simulated.
        :return: the file written.
        """
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.path(key)
        # Any-typed: numpy's stub of savez types ``**kwds`` against its keyword-only flags.
        arrays: dict[str, Any] = {
            **controller.to_arrays(),
            _KEY_ARRAY: np.array(key.to_json()),
            _SECONDS_ARRAY: np.array(float(seconds)),
            _SIM_STEPS_ARRAY: np.array(int(sim_steps), dtype=np.int64),
        }
        fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=f".{path.stem}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **arrays)
            os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide the plans from other users of a shared folder
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path
