"""Driving demonstrations: a validated container, ``.npz`` files, and imitation-style trajectories.

File format (``numpy.savez``, read with ``allow_pickle=False``; every entry is a plain array):

===============  ==================  ===============================================================
key              shape / dtype       meaning
===============  ==================  ===============================================================
``format``       ``str``             ``"sb3_gps.driving.demos"``
``version``      ``int``             ``1``
``obs``          ``[N, T + 1, 6]``   states ``[px, py, theta, v, omega, t]`` (SI units)
``acts``         ``[N, T, 2]``       actions ``[gas, steer]`` in ``[-1, 1]``
``style``        ``str``             the driving style (or ``"human"``)
``scenario``     ``str``             the traffic as JSON (:meth:`Scenario.to_json`)
``dt``           ``float``           time step [s]
===============  ==================  ===============================================================

Files are written atomically (to a temporary file in the same folder, then renamed), so a failed write
never leaves half a file. :meth:`DrivingDemos.to_trajectories` returns ``imitation``'s ``Trajectory``
objects when that package is installed and :class:`TrajectoryLike` otherwise; ``imitation`` is never
required (its gymnasium pin clashes with this project's).
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.dynamics.base import Array
from sb3_gps.envs.driving.scenario import Scenario

FORMAT = "sb3_gps.driving.demos"
VERSION = 1


class DemoFileError(ValueError):
    """A file that is not a driving demo file of this package (or is damaged)."""


@dataclass(frozen=True)
class TrajectoryLike:
    """The fields of ``imitation.data.types.Trajectory`` this package uses.

    :param obs: observations ``[T + 1, 6]``.
    :param acts: actions ``[T, 2]``.
    :param infos: per-step info dicts or ``None``.
    :param terminal: whether the episode ended (always ``True`` here).
    """

    obs: Array
    acts: Array
    infos: Any = None
    terminal: bool = True


def _check_arrays(obs: ArrayLike, acts: ArrayLike) -> tuple[Array, Array]:
    """Validate demonstration arrays.

    :param obs: states ``[N, T + 1, 6]``.
    :param acts: actions ``[N, T, 2]``.
    :return: both as float arrays.
    :raises ValueError: on wrong shapes, non-finite entries or actions outside ``[-1, 1]``.
    """
    O = np.asarray(obs, dtype=np.float64)
    A = np.asarray(acts, dtype=np.float64)
    if O.ndim != 3 or O.shape[2] != 6 or O.shape[0] < 1 or O.shape[1] < 2:
        raise ValueError(f"demonstration states must have shape [N >= 1, T + 1 >= 2, 6], got {O.shape}")
    if A.shape != (O.shape[0], O.shape[1] - 1, 2):
        raise ValueError(
            f"demonstration actions must have shape [N, T, 2] = {(O.shape[0], O.shape[1] - 1, 2)}, got {A.shape}"
        )
    for name, arr in (("states", O), ("actions", A)):
        bad = ~np.isfinite(arr)
        if np.any(bad):
            n = np.unique(np.nonzero(bad)[0])
            raise ValueError(f"demonstration {name} contain NaN or inf (demos {n.tolist()})")
    if np.any(np.abs(A) > 1.0 + 1e-9):
        raise ValueError("demonstration actions must lie in [-1, 1]")
    return O, A


class DrivingDemos:
    """A set of equally long driving demonstrations of one style on one scenario.

    :param obs: states ``[N, T + 1, 6]``.
    :param acts: actions ``[N, T, 2]``.
    :param scenario: the traffic they were driven in.
    :param style: the style name (e.g. ``"aggressive"`` or ``"human"``).
    :param dt: time step [s] (positive).
    :raises ValueError: on bad arrays (:func:`_check_arrays`), an empty style or a bad ``dt``.
    """

    def __init__(self, obs: ArrayLike, acts: ArrayLike, scenario: Scenario, style: str, dt: float) -> None:
        self.obs, self.acts = _check_arrays(obs, acts)
        if not isinstance(style, str) or not style:
            raise ValueError(f"style must be a non-empty string, got {style!r}")
        if not (np.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be positive, got {dt}")
        self.scenario = scenario
        self.style = style
        self.dt = float(dt)

    @classmethod
    def from_pairs(
        cls, pairs: Sequence[tuple[ArrayLike, ArrayLike]], scenario: Scenario, style: str, dt: float
    ) -> DrivingDemos:
        """Demos from ``(X, U)`` pairs of equal length.

        :param pairs: the demonstrations.
        :param scenario: the traffic.
        :param style: the style name.
        :param dt: time step [s].
        :return: the demos.
        :raises ValueError: if empty, of unequal lengths, or bad (:class:`DrivingDemos`).
        """
        if len(pairs) == 0:
            raise ValueError("need at least one demonstration")
        shapes = {(np.shape(X), np.shape(U)) for X, U in pairs}
        if len(shapes) != 1:
            raise ValueError(f"demonstrations must share one shape, got {sorted(shapes)}")
        return cls(
            np.stack([np.asarray(X) for X, _ in pairs]),
            np.stack([np.asarray(U) for _, U in pairs]),
            scenario,
            style,
            dt,
        )

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @property
    def horizon(self) -> int:
        """Actions per demonstration ``T``."""
        return int(self.acts.shape[1])

    def pairs(self) -> list[tuple[Array, Array]]:
        """The demos as ``(X[T + 1, 6], U[T, 2])`` pairs (copies), the input of :class:`~sb3_gps.ioc.LocalIOC`.

        :return: the pairs.
        """
        return [(self.obs[i].copy(), self.acts[i].copy()) for i in range(len(self))]

    # ------------------------------------------------------------------ trajectories
    def to_trajectories(self) -> list[Any]:
        """The demos as imitation-style trajectories (``obs``, ``acts``, ``infos``, ``terminal``).

        :return: ``imitation.data.types.Trajectory`` objects if ``imitation`` is importable, else
            :class:`TrajectoryLike`.
        """
        try:
            from imitation.data.types import Trajectory  # type: ignore[import-not-found]
        except ImportError:
            return [TrajectoryLike(self.obs[i].copy(), self.acts[i].copy()) for i in range(len(self))]
        return [
            Trajectory(obs=self.obs[i].copy(), acts=self.acts[i].copy(), infos=None, terminal=True)
            for i in range(len(self))
        ]

    @classmethod
    def from_trajectories(cls, trajectories: Sequence[Any], scenario: Scenario, style: str, dt: float) -> DrivingDemos:
        """Demos from objects with ``obs [T + 1, 6]`` and ``acts [T, 2]`` (``imitation``'s or :class:`TrajectoryLike`).

        :param trajectories: the trajectories.
        :param scenario: the traffic.
        :param style: the style name.
        :param dt: time step [s].
        :return: the demos.
        :raises ValueError: if an object lacks ``obs``/``acts`` or the arrays are bad.
        """
        pairs = []
        for i, traj in enumerate(trajectories):
            if not (hasattr(traj, "obs") and hasattr(traj, "acts")):
                raise ValueError(f"trajectory {i} ({type(traj).__name__}) has no obs/acts")
            pairs.append((np.asarray(traj.obs), np.asarray(traj.acts)))
        return cls.from_pairs(pairs, scenario, style, dt)

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the demos atomically (module docstring).

        :param path: target file (``.npz`` is appended by numpy if missing, so pass it).
        :return: the path written.
        """
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=target.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(
                    fh,
                    format=np.array(FORMAT),
                    version=np.array(VERSION),
                    obs=self.obs,
                    acts=self.acts,
                    style=np.array(self.style),
                    scenario=np.array(self.scenario.to_json()),
                    dt=np.array(self.dt),
                )
            os.chmod(tmp, 0o644)  # mkstemp creates 0600
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return target

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> DrivingDemos:
        """Read a demo file written by :meth:`save` (``allow_pickle=False``).

        :param path: the file.
        :return: the demos.
        :raises DemoFileError: if the file is not a (readable) driving demo file of this package.
        :raises ValueError: if its arrays are bad.
        """
        try:
            with np.load(path, allow_pickle=False) as data:
                keys = set(data.files)
                required = {"format", "version", "obs", "acts", "style", "scenario", "dt"}
                if "format" not in keys or str(data["format"]) != FORMAT:
                    raise DemoFileError(f"{path} is not an sb3_gps driving demo file (no format {FORMAT!r})")
                if not required <= keys:
                    raise DemoFileError(f"{path} lacks {sorted(required - keys)}")
                if int(data["version"]) != VERSION:
                    raise DemoFileError(f"{path} has version {int(data['version'])}, this reader knows {VERSION}")
                obs, acts = data["obs"], data["acts"]
                style, spec, dt = str(data["style"]), str(data["scenario"]), float(data["dt"])
        except DemoFileError:
            raise
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            raise DemoFileError(f"{path} is not a readable sb3_gps driving demo file: {exc}") from exc
        return cls(obs, acts, Scenario.from_spec(spec), style, dt)

    def __repr__(self) -> str:
        return f"DrivingDemos(style={self.style!r}, n={len(self)}, T={self.horizon}, dt={self.dt:g})"
