"""Tests for driving demonstrations: the synthetic drivers, demo files, trajectories and the Table 4.1 statistics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sb3_gps.envs.driving import (
    CAR_LENGTH,
    CarSpec,
    DemoFileError,
    DrivingDemos,
    DrivingDynamics,
    PathSearch,
    PathStats,
    Scenario,
    StyleCost,
    StyleDemonstrator,
    TrajectoryLike,
    classify_style,
    heuristic_inits,
    path_stats,
    plan_path,
    sample_initial_states,
    tolerance_ratios,
    within_tolerance,
)


def _demos(n: int = 3, T: int = 12) -> DrivingDemos:
    sc = Scenario.from_seed(1)
    dyn = DrivingDynamics()
    rng = np.random.default_rng(0)
    pairs = []
    for x0 in sample_initial_states(sc, rng, n):
        U = np.clip(0.3 * rng.standard_normal((T, 2)), -1, 1)
        pairs.append((dyn.rollout(x0, U), U))
    return DrivingDemos.from_pairs(pairs, sc, "aggressive", dyn.dt)


def test_npz_round_trip(tmp_path: Path) -> None:
    demos = _demos()
    path = demos.save(tmp_path / "d.npz")
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]  # no temporary file left behind
    with np.load(path, allow_pickle=False) as data:  # readable without pickle
        assert str(data["format"]) == "sb3_gps.driving.demos"
    back = DrivingDemos.load(path)
    np.testing.assert_array_equal(back.obs, demos.obs)
    np.testing.assert_array_equal(back.acts, demos.acts)
    assert back.scenario == demos.scenario and back.style == "aggressive" and back.dt == demos.dt


def test_trajectory_round_trip() -> None:
    demos = _demos()
    trajs = demos.to_trajectories()
    assert len(trajs) == len(demos)
    assert all(t.obs.shape == (13, 6) and t.acts.shape == (12, 2) for t in trajs)
    back = DrivingDemos.from_trajectories(trajs, demos.scenario, demos.style, demos.dt)
    np.testing.assert_array_equal(back.obs, demos.obs)
    # TrajectoryLike objects are accepted too (whether or not imitation is installed).
    like = [TrajectoryLike(t.obs, t.acts) for t in trajs]
    np.testing.assert_array_equal(DrivingDemos.from_trajectories(like, demos.scenario, "x", 0.1).acts, demos.acts)
    with pytest.raises(ValueError, match="no obs/acts"):
        DrivingDemos.from_trajectories([object()], demos.scenario, "x", 0.1)


def test_bad_demonstrations_are_rejected() -> None:
    demos = _demos()
    obs, acts = demos.obs.copy(), demos.acts.copy()
    with pytest.raises(ValueError, match="shape"):
        DrivingDemos(obs[:, :, :5], acts, demos.scenario, "x", 0.1)
    with pytest.raises(ValueError, match="actions must have shape"):
        DrivingDemos(obs, acts[:, :-1], demos.scenario, "x", 0.1)
    obs[1, 3, 2] = np.nan
    with pytest.raises(ValueError, match=r"NaN or inf \(demos \[1\]\)"):
        DrivingDemos(obs, acts, demos.scenario, "x", 0.1)
    with pytest.raises(ValueError, match="share one shape"):
        DrivingDemos.from_pairs(
            [(demos.obs[0], demos.acts[0]), (demos.obs[1, :5], demos.acts[1, :4])], demos.scenario, "x", 0.1
        )


def test_foreign_and_damaged_files_are_rejected(tmp_path: Path) -> None:
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, obs=np.zeros((1, 3, 6)), acts=np.zeros((1, 2, 2)))
    with pytest.raises(DemoFileError, match="not an sb3_gps driving demo file"):
        DrivingDemos.load(foreign)
    text = tmp_path / "notes.npz"
    text.write_text("hello")
    with pytest.raises(DemoFileError, match="not a readable"):
        DrivingDemos.load(text)
    with pytest.raises(DemoFileError):
        DrivingDemos.load(tmp_path / "missing.npz")
    # A failed save leaves nothing behind (here: the arrays are fine, the target is a directory).
    (tmp_path / "dir.npz").mkdir()
    with pytest.raises(OSError):
        _demos().save(tmp_path / "dir.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir.npz", "foreign.npz", "notes.npz"]


def test_demonstrator_is_locally_optimal_and_noisy() -> None:
    sc = Scenario(3, 4.0, (CarSpec(1, 40.0, 25.0),))
    dem = StyleDemonstrator("evasive", sc, noise_std=0.02, search=PathSearch((0.0,), max_iter=50))
    x0 = np.array([[0.0, 4.0, 0.0, 30.0, 0.0, 0.0]])
    ((X, U),) = dem.demonstrate(x0, 40, np.random.default_rng(0))
    assert X.shape == (41, 6) and U.shape == (40, 2)
    np.testing.assert_allclose(X, DrivingDynamics().rollout(x0[0], U), atol=1e-9)
    # Better than doing nothing under its own cost, and it accelerates towards its preferred speed.
    cost = StyleCost("evasive", sc)
    idle = DrivingDynamics().rollout(x0[0], np.zeros((40, 2)))
    assert cost.value(X, U).sum() < cost.value(idle, np.zeros((40, 2))).sum()
    assert X[-1, 3] > x0[0, 3] + 3.0
    # Noise makes two demonstrations from the same state differ.
    ((X2, _),) = dem.demonstrate(x0, 40, np.random.default_rng(1))
    assert np.max(np.abs(X2 - X)) > 1e-3


def test_heuristic_inits_track_every_lane_at_every_speed() -> None:
    sc = Scenario(3, 4.0, (CarSpec(1, 60.0, 25.0),))
    dyn = DrivingDynamics()
    x0 = np.array([0.0, 4.0, 0.0, 30.0, 0.0, 0.0])
    inits = heuristic_inits(dyn, sc, x0, 120, (-4.0, 0.0, 4.0))
    assert len(inits) == 1 + 3 * 3 and not np.any(inits[0])
    for k, dv in enumerate((-4.0, 0.0, 4.0)):
        for j, y in enumerate(sc.lane_centers):
            X = dyn.rollout(x0, inits[1 + 3 * k + j])
            assert X[-1, 1] == pytest.approx(y, abs=0.5) and X[-1, 3] == pytest.approx(30.0 + dv, abs=0.5)


def test_plan_path_is_the_best_ilqg_solve_over_the_initializations() -> None:
    from sb3_gps.trajopt.ilqg import ILQG

    sc = Scenario(3, 4.0, (CarSpec(1, 30.0, 28.0), CarSpec(0, 70.0, 30.0)))
    dyn, cost, T = DrivingDynamics(), StyleCost("aggressive", sc), 40
    x0 = np.array([0.0, 4.0, 0.0, 30.0, 0.0, 0.0])
    opt = ILQG(dyn, cost)
    inits = heuristic_inits(dyn, sc, x0, T, (0.0, 4.0))
    full = [opt.solve(x0, U0, max_iter=30, compute_controller=False) for U0 in inits]
    best = int(np.argmin([r.cost for r in full]))
    p = plan_path(dyn, cost, sc, x0, T, PathSearch((0.0, 4.0), max_iter=30))
    assert p.init == best and p.cost == pytest.approx(float(full[best].cost), rel=1e-12)
    np.testing.assert_allclose(p.U, full[best].U, atol=1e-12)
    np.testing.assert_allclose(dyn.rollout(x0, p.U), p.X, atol=1e-9)
    assert cost.value(p.X, p.U).sum() == pytest.approx(p.cost, rel=1e-9)
    # More speeds can only find a cost at least as low: their initializations include the fewer speeds' ones.
    assert p.cost <= plan_path(dyn, cost, sc, x0, T, PathSearch((0.0,), max_iter=30)).cost + 1e-9


@pytest.mark.parametrize("kwargs", [{"speed_offsets": ()}, {"speed_offsets": (np.nan,)}, {"max_iter": 0}])
def test_bad_path_search_is_rejected(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError, match="speed_offsets|max_iter"):
        PathSearch(**kwargs)  # type: ignore[arg-type]


def test_path_stats_and_style_check() -> None:
    sc = Scenario(3, 4.0, (CarSpec(1, 0.0, 20.0),))
    T, dt = 10, 0.1
    t = dt * np.arange(T + 1)
    # Two car lengths (centre distance 2 L) behind the car, at its speed, in its lane.
    behind = np.stack([20.0 * t - 2 * CAR_LENGTH, np.full(T + 1, 4.0), 0 * t, np.full(T + 1, 20.0), 0 * t, t], axis=1)
    front = behind.copy()
    front[:, 0] += 4 * CAR_LENGTH
    far = behind.copy()
    far[:, 1] = 0.0  # another lane
    U = np.zeros((T, 2))
    s = path_stats([(behind, U), (front, U), (far, U)], sc, dt)
    assert s.time_behind == pytest.approx(1.0) and s.time_front == pytest.approx(1.0)
    assert s.speed_kmh == pytest.approx(72.0)
    refs = {
        "a": PathStats(150.0, 2.0, 15.0, 16),
        "b": PathStats(150.0, 4.0, 3.0, 16),
        "c": PathStats(100.0, 100.0, 1.0, 16),
    }
    assert classify_style(PathStats(140.0, 3.0, 12.0, 16), refs) == "a"
    assert classify_style(PathStats(110.0, 80.0, 0.0, 16), refs) == "c"
    ok = within_tolerance(PathStats(143.0, 5.0, 2.0, 16), refs["b"])
    assert ok == {"speed": True, "time_behind": True, "time_front": True}
    assert not within_tolerance(PathStats(142.0, 5.6, 4.6, 16), refs["b"])["speed"]
    assert not within_tolerance(PathStats(150.0, 5.6, 3.0, 16), refs["b"])["time_behind"]
    # The ratios behind the check: 7.5 km/h is 5 % of 150, and 1.5 s is the time tolerance below 6 s.
    ratios = tolerance_ratios(PathStats(157.5, 4.75, 0.0, 16), refs["b"])
    assert ratios == pytest.approx({"speed": 1.0, "time_behind": 0.5, "time_front": 2.0})
    assert tolerance_ratios(PathStats(0.0, 20.0, 3.0, 16), refs["c"])["time_behind"] == pytest.approx(3.2)
    with pytest.raises(ValueError):
        path_stats([], sc, dt)
