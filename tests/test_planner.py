"""End to end: MPC + soft iLQG on a stock MuJoCo env, judged by the env's own step and health checks."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sb3_gps.costs import LocomotionCost
from sb3_gps.dynamics import MujocoDynamics
from sb3_gps.evaluation import replay_in_env
from sb3_gps.trajopt.planner import TrajectoryPlanner


@pytest.mark.slow
def test_hopper_plan_hops_forward_and_stays_healthy():
    dyn = MujocoDynamics.from_env("Hopper-v5", n_threads=2)
    cost = LocomotionCost.for_env("Hopper-v5")
    x0 = dyn.nominal_initial_state()
    # One MPC window (80 steps, 0.64 s): MPC replans an 80-step window at every step whatever T is, so the
    # test's time grows linearly with T. At T = 80 the replayed plan averages 0.94 m/s and 1.09 m/s over its
    # last 40 steps, healthy throughout (measured); T = 120 took 1.5 times as long for the same checks.
    T = 80
    plan = TrajectoryPlanner(dyn, cost, refine_iterations=5).plan(x0, T)
    replay = replay_in_env(gym.make("Hopper-v5"), x0, plan.U)
    # The planned states are exactly what the real env does with these actions.
    np.testing.assert_array_equal(replay.states, plan.X)
    assert replay.all_healthy
    # From standing still, it must already be moving forward (the full 500-step run reaches > 1.2 m/s).
    assert replay.mean_velocity > 0.5
    assert replay.x_velocity[-40:].mean() > 1.0
    # Soft iLQG never makes the MPC run worse, and its controller is a proper Gaussian.
    assert plan.cost <= plan.mpc.total_cost + 1e-9
    cov = plan.controller.cov
    assert cov.shape == (T, 3, 3) and np.all(np.linalg.eigvalsh(cov) > 0)
    # The controller reproduces the nominal trajectory when run without noise.
    Xc, Uc = dyn.rollout_feedback(x0, plan.controller)
    np.testing.assert_allclose(Xc, plan.X, atol=1e-9)
    dyn.close()


@pytest.mark.slow
def test_demo_writes_logs_and_plot(tmp_path):
    from sb3_gps.demo import run_planning_demo

    summary = run_planning_demo("Hopper-v5", 30, tmp_path)
    assert summary["healthy_steps"] == 30
    assert list(tmp_path.glob("events.out.tfevents.*")), "no TensorBoard event file"
    assert (tmp_path / "trajectory.png").stat().st_size > 10_000
    assert (tmp_path / "progress.csv").exists()


def test_planner_settings_reach_the_solvers_and_the_fingerprint():
    from sb3_gps.dynamics.analytic import PendulumDynamics
    from sb3_gps.trajopt.planner import THESIS_WALKER_SETTINGS

    dyn = PendulumDynamics()
    cost = LocomotionCost.for_env("Hopper-v5")  # only carried, never evaluated here
    base = TrajectoryPlanner(dyn, cost)
    assert base.mpc.replan_every == 1 and base.mpc.warm_start_mu is None
    changed = {
        "mpc_replan_every": 4,
        "mpc_warm_start_mu": 1e-3,
        "refine_tolerance": 1e-2,
    }
    for name, value in changed.items():
        other = TrajectoryPlanner(dyn, cost, **{name: value})
        assert other.fingerprint() != base.fingerprint(), f"{name} is not in the plan cache key"
    p = TrajectoryPlanner(dyn, cost, **changed)
    assert p.mpc.replan_every == 4 and p.mpc.warm_start_mu == 1e-3
    assert p.refiner.settings.tol_rel_cost == 1e-2
    assert p.mpc.ilqg_settings.tol_rel_cost == 1e-3  # the MPC windows keep their own tolerance
    # for_env: the stock envs keep the defaults; the thesis models get theirs.
    assert TrajectoryPlanner.env_settings("Hopper-v5") == {}
    assert TrajectoryPlanner.env_settings("Walker2d-v5") == {}
    assert TrajectoryPlanner.env_settings("Swimmer-v5") == {"refine_iterations": 100}
    assert TrajectoryPlanner.env_settings("sb3_gps/ThesisHopper-v0") == {}
    assert TrajectoryPlanner.env_settings("sb3_gps/ThesisWalker2d-v0") == THESIS_WALKER_SETTINGS
    thesis = TrajectoryPlanner.for_env("sb3_gps/ThesisWalker2d-v0", dyn, cost)
    assert thesis.mpc.replan_every == THESIS_WALKER_SETTINGS["mpc_replan_every"] > 1
    assert thesis.mpc.iterations_per_step == THESIS_WALKER_SETTINGS["mpc_iterations"]
    assert thesis.mpc.horizon == THESIS_WALKER_SETTINGS["mpc_horizon"]
    assert thesis.mpc.warm_start_mu == THESIS_WALKER_SETTINGS["mpc_warm_start_mu"]
