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
