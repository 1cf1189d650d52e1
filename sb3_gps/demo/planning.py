"""``python -m sb3_gps.demo plan``: plan a locomotion trajectory distribution on a stock MuJoCo env.

Pipeline: the env's own initial state (no reset noise) -> short-horizon MPC finds a gait -> full-horizon
soft iLQG builds the linear-Gaussian distribution around it -> the actions are replayed through the
real ``env.step`` to read the env's own health verdict, velocity and stock reward.

Outputs in ``--out``: TensorBoard scalars (per-step velocity, height, pitch, cost; summary numbers), a
CSV of the same, a PNG plot and, when offscreen rendering works, a GIF of the motion.

Run: ``python -m sb3_gps.demo plan [--env Hopper-v5] [--T 500] [--out runs/demo-plan]``.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from stable_baselines3.common.logger import configure

from sb3_gps.costs import default_cost
from sb3_gps.costs.locomotion import gym_health_ranges
from sb3_gps.demo.rendering import render_states_gif
from sb3_gps.dynamics import MujocoDynamics
from sb3_gps.evaluation import EnvReplay, replay_in_env
from sb3_gps.trajopt.planner import PlannedTrajectory, TrajectoryPlanner

logger = logging.getLogger(__name__)


def _plot(path: Path, env_id: str, replay: EnvReplay, costs: np.ndarray, dt: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    health = gym_health_ranges(env_id)
    t = np.arange(replay.x_velocity.size) * dt
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    axes[0].plot(t, replay.x_velocity)
    axes[0].set_ylabel("forward velocity (m/s)")
    ts = np.arange(replay.states.shape[0]) * dt
    if health.z_qpos_index is not None and health.z_range is not None:
        axes[1].plot(ts, replay.states[:, health.z_qpos_index])
        for b in health.z_range:
            if np.isfinite(b):
                axes[1].axhline(b, color="r", ls="--")
        axes[1].set_ylabel("torso height (m)")
    if health.angle_qpos_index is not None and health.angle_range is not None:
        axes[2].plot(ts, replay.states[:, health.angle_qpos_index])
        for b in health.angle_range:
            if np.isfinite(b):
                axes[2].axhline(b, color="r", ls="--")
        axes[2].set_ylabel("torso pitch (rad)")
    axes[3].plot(ts[: costs.size], costs)
    axes[3].set_ylabel("cost per step")
    axes[3].set_xlabel("time (s)")
    fig.suptitle(f"{env_id}: MPC + soft iLQG (dashed: the env's health bounds)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def run_planning_demo(env_id: str, T: int, out: Path) -> dict[str, float]:
    """Plan, replay and log; returns the summary numbers.

    :param env_id: a Gymnasium MuJoCo env id with a default cost (:func:`~sb3_gps.costs.stock.default_cost`).
    :param T: horizon.
    :param out: output folder.
    """
    out.mkdir(parents=True, exist_ok=True)
    # Per-step scalars go to TensorBoard and CSV; the CLI prints the summary itself.
    sb3_logger = configure(str(out), ["csv", "tensorboard"])
    start = time.perf_counter()
    dyn = MujocoDynamics.from_env(env_id)
    cost = default_cost(env_id)
    x0 = dyn.nominal_initial_state()
    planner = TrajectoryPlanner.for_env(env_id, dyn, cost)
    plan: PlannedTrajectory = planner.plan(x0, T, planner.default_initial_guess())
    replay = replay_in_env(gym.make(env_id), x0, plan.U)
    wall = time.perf_counter() - start
    per_step = cost.value(plan.X, plan.U)

    health = gym_health_ranges(env_id)
    for t in range(T):
        sb3_logger.record("rollout/x_velocity", float(replay.x_velocity[t]))
        sb3_logger.record("rollout/cost", float(per_step[t]))
        sb3_logger.record("rollout/healthy", float(replay.healthy[t]))
        if health.z_qpos_index is not None:
            sb3_logger.record("rollout/height", float(replay.states[t + 1, health.z_qpos_index]))
        if health.angle_qpos_index is not None:
            sb3_logger.record("rollout/pitch", float(replay.states[t + 1, health.angle_qpos_index]))
        sb3_logger.dump(step=t)
    summary = {
        "mpc_cost": plan.mpc.total_cost,
        "refined_cost": plan.cost,
        "mean_x_velocity": replay.mean_velocity,
        "healthy_steps": float(replay.steps_healthy),
        "stock_return": replay.total_reward,
        "mpc_seconds": plan.mpc_seconds,
        "refine_seconds": plan.refine_seconds,
        "wall_seconds": wall,
        "max_replay_state_error": float(np.max(np.abs(replay.states - plan.X))),
    }
    for key, value in summary.items():
        sb3_logger.record(f"summary/{key}", value)
    sb3_logger.dump(step=T)
    sb3_logger.close()
    _plot(out / "trajectory.png", env_id, replay, per_step, dyn.dt)
    render_states_gif(out / "trajectory.gif", env_id, plan.X)
    np.savez(out / "trajectory.npz", X=plan.X, U=plan.U, x0=x0)
    dyn.close()
    return summary
