"""The on-disk cache of planned initial distributions (:mod:`sb3_gps.trajopt.plan_cache`).

Planning is replaced by a counting stand-in that returns a random controller per call: what is tested is that
a second model with the same settings loads instead of planning and gets the planned arrays bit for bit, and
that any change of a key field plans again. (A real Swimmer-v5 plan of two conditions at T = 10 takes about a
minute on the loaded test machine; the numbers are in the benchinfra report.)
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from sb3_gps.algos import ConstrainedGPS, base
from sb3_gps.costs import LocomotionCost
from sb3_gps.trajopt import ILQGSettings
from sb3_gps.trajopt.controller import LinearGaussianController
from sb3_gps.trajopt.plan_cache import PlanCache, PlanKey
from sb3_gps.trajopt.planner import TrajectoryPlanner

ENV = "Swimmer-v5"
T = 6


@pytest.fixture
def planner_calls(monkeypatch: pytest.MonkeyPatch) -> list[np.ndarray]:
    """Replace planning by a stand-in; the list collects the start state of every plan."""
    calls: list[np.ndarray] = []

    def fake_plan(self: TrajectoryPlanner, x0: Any, horizon: int, U_init: Any = None) -> SimpleNamespace:
        x0 = np.asarray(x0, dtype=np.float64)
        calls.append(x0.copy())
        self.dynamics.simulated_steps += 1000 + len(calls)  # what real planning would have simulated
        gen = np.random.default_rng(len(calls))
        nx, nu = x0.shape[0], self.dynamics.nu
        X = np.vstack([x0, gen.standard_normal((horizon, nx))])
        chol = np.tril(gen.standard_normal((horizon, nu, nu))) + 3.0 * np.eye(nu)
        controller = LinearGaussianController(
            X,
            gen.standard_normal((horizon, nu)),
            gen.standard_normal((horizon, nu, nx)),
            gen.standard_normal((horizon, nu)),
            chol,
            control_bounds=self.dynamics.control_bounds,
        )
        return SimpleNamespace(controller=controller)

    monkeypatch.setattr(TrajectoryPlanner, "plan", fake_plan)
    return calls


def _model(cache: PlanCache | str | Path, env: str | gym.Env = ENV, **kwargs: Any) -> ConstrainedGPS:
    settings: dict[str, Any] = {"horizon": T, "n_conditions": 2, "n_threads": 1, "seed": 0, **kwargs}
    return ConstrainedGPS("MlpPolicy", env, plan_cache=cache, **settings)


def _same(a: list[LinearGaussianController], b: list[LinearGaussianController]) -> bool:
    return len(a) == len(b) and all(
        x.to_arrays().keys() == y.to_arrays().keys()
        and all(np.array_equal(x.to_arrays()[k], y.to_arrays()[k]) for k in x.to_arrays())
        for x, y in zip(a, b, strict=True)
    )


def test_second_model_loads_bit_identical_controllers(tmp_path: Path, planner_calls: list[np.ndarray]) -> None:
    first = _model(tmp_path)
    planned = first._initial_controllers()
    assert len(planner_calls) == 2
    assert len(list(tmp_path.glob("*.npz"))) == 2
    # Another seed and another algorithm's settings do not change the plans; a path string works too.
    second = _model(str(tmp_path), seed=7)
    loaded = second._initial_controllers()
    assert len(planner_calls) == 2, "the second model planned instead of loading"
    assert second.plan_cache is not None and second.plan_cache.hits == 2
    assert _same(planned, loaded)
    # The loaded plans are charged as if planned: the same simulated steps, and their planning seconds.
    assert second._dyn().simulated_steps == first._dyn().simulated_steps == 1001 + 1002
    assert first.reused_planning_seconds == 0.0 and second.reused_planning_seconds > 0.0
    # The loaded controllers keep the dynamics' deviation function and the control bounds.
    assert loaded[0].control_bounds is not None
    # No cache: plans every time.
    _model(None)._initial_controllers()  # type: ignore[arg-type]
    assert len(planner_calls) == 4


@pytest.mark.parametrize(
    ("label", "change"),
    [
        ("horizon", {"horizon": T + 1}),
        ("condition state", {"condition_seed": 5}),
        ("cost weight", {"cost": LocomotionCost.for_env(ENV, control_weight=0.123)}),
        ("temperature", {"temperature": 0.5}),
        ("ilqg settings", {"ilqg_settings": ILQGSettings(mu_init=0.5)}),
    ],
)
def test_a_changed_setting_misses(
    label: str, change: dict[str, Any], tmp_path: Path, planner_calls: list[np.ndarray]
) -> None:
    _model(tmp_path)._initial_controllers()
    n = len(planner_calls)
    changed = _model(tmp_path, **change)
    changed._initial_controllers()
    assert len(planner_calls) == n + 2, f"a changed {label} reused a cached plan"
    assert changed.plan_cache is not None and changed.plan_cache.hits == 0


def test_one_shared_condition_is_reused(tmp_path: Path, planner_calls: list[np.ndarray]) -> None:
    _model(tmp_path)._initial_controllers()  # seeds 0, 1
    _model(tmp_path, condition_seed=1)._initial_controllers()  # seeds 1, 2: only 2 is new
    assert len(planner_calls) == 3
    np.testing.assert_array_equal(planner_calls[-1], _model(tmp_path, condition_seed=2).conditions[0])


def test_env_model_kwargs_and_version_miss(
    tmp_path: Path, planner_calls: list[np.ndarray], monkeypatch: pytest.MonkeyPatch
) -> None:
    _model(tmp_path)._initial_controllers()
    n = len(planner_calls)
    # A make kwarg that leaves the physics alone still misses (it is part of the key, conservatively) ...
    _model(tmp_path, env=gym.make(ENV, ctrl_cost_weight=0.5))._initial_controllers()
    assert len(planner_calls) == n + 2
    # ... and a changed model (the time step) misses even when the conditions are the same states.
    env = gym.make(ENV)
    env.unwrapped.model.opt.timestep *= 0.5  # type: ignore[attr-defined]
    _model(tmp_path, env=env)._initial_controllers()
    assert len(planner_calls) == n + 4
    # The version the plan key holds (sb3_gps.algos.base reads it from sb3_gps._version, not from sb3_gps).
    monkeypatch.setattr(base, "__version__", base.__version__ + ".post-test")
    _model(tmp_path)._initial_controllers()
    assert len(planner_calls) == n + 6


def test_the_control_difference_at_the_bounds_is_part_of_the_key(
    tmp_path: Path, planner_calls: list[np.ndarray]
) -> None:
    """The same model and states, differenced at a clamped control with the zero column instead of inward (an env
    that declares it, as the thesis models do), plan again: the planned gait depends on it."""
    _model(tmp_path)._initial_controllers()
    n = len(planner_calls)
    env = gym.make(ENV)
    env.unwrapped.inward_control_differences = False  # type: ignore[attr-defined]
    clamped = _model(tmp_path, env=env)
    assert clamped._dyn().inward_control_differences is False
    clamped._initial_controllers()
    assert len(planner_calls) == n + 2
    assert clamped.plan_cache is not None and clamped.plan_cache.hits == 0
    assert len(list(tmp_path.glob("*.npz"))) == 4


def test_corrupted_or_foreign_files_are_misses_with_a_warning(
    tmp_path: Path, planner_calls: list[np.ndarray], caplog: pytest.LogCaptureFixture
) -> None:
    model = _model(tmp_path)
    planned = model._initial_controllers()
    files = sorted(tmp_path.glob("*.npz"), key=lambda p: p.stat().st_mtime_ns)
    assert len(files) == 2
    files[0].write_bytes(b"not an npz archive")  # truncated / overwritten
    # A valid archive written for another key, renamed into this key's place.
    with np.load(files[1], allow_pickle=False) as archive:
        arrays = {k: archive[k] for k in archive.files}
    arrays["__plan_key__"] = np.array('{"foreign": true}')
    with files[1].open("wb") as f:
        np.savez(f, **arrays)
    n = len(planner_calls)
    again = _model(tmp_path)
    with caplog.at_level(logging.WARNING, logger="sb3_gps.trajopt.plan_cache"):
        replanned = again._initial_controllers()
    assert len(planner_calls) == n + 2
    assert again.plan_cache is not None and again.plan_cache.rejected == 2
    assert sum("plan cache: ignoring" in r.getMessage() for r in caplog.records) == 2
    assert not _same(planned, replanned)  # the stand-in draws new arrays per call
    # The fresh plans replaced the bad files: a third model loads them.
    third = _model(tmp_path)
    assert _same(replanned, third._initial_controllers())
    assert len(planner_calls) == n + 2


def test_wrong_shapes_and_non_finite_arrays_are_rejected(tmp_path: Path, planner_calls: list[np.ndarray]) -> None:
    model = _model(tmp_path, n_conditions=1)
    model._initial_controllers()
    (path,) = tmp_path.glob("*.npz")
    with np.load(path, allow_pickle=False) as archive:
        arrays = {k: archive[k] for k in archive.files}
    arrays["k"] = arrays["k"].copy()
    arrays["k"][0, 0] = np.nan
    with path.open("wb") as f:
        np.savez(f, **arrays)
    again = _model(tmp_path, n_conditions=1)
    again._initial_controllers()
    assert again.plan_cache is not None and again.plan_cache.rejected == 1
    assert len(planner_calls) == 2


def test_bad_cache_argument_and_no_pickle(tmp_path: Path) -> None:
    with pytest.raises(TypeError, match="plan_cache must be"):
        PlanCache.coerce(3)  # type: ignore[arg-type]
    key_fields = {f.name: "x" for f in dataclasses.fields(PlanKey)}
    key = PlanKey(**{**key_fields, "frame_skip": 1, "horizon": 2})
    cache = PlanCache(tmp_path)
    # An object array would need pickle to load; the cache refuses it instead of unpickling.
    with cache.path(key).open("wb") as f:
        np.savez(f, X_ref=np.array([object()], dtype=object), __plan_key__=np.array(key.to_json()))
    assert cache.load(key, nx=1, nu=1) is None
    assert cache.rejected == 1
