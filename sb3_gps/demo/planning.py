"""The main job of ``make demo``: plan a locomotion trajectory distribution on a stock MuJoCo env.

Pipeline: the env's own initial state (no reset noise) -> short-horizon MPC finds a gait -> full-horizon
soft iLQG builds the linear-Gaussian distribution around it -> the actions are replayed through the
real ``env.step`` to read the env's own health verdict, velocity and stock reward.

Outputs in ``--out``: TensorBoard scalars (per-step velocity, height, pitch, cost; summary numbers), a
CSV of the same, a PNG plot and, when offscreen rendering works, a GIF of the motion.

Run: ``python -m sb3_gps.demo [--env Hopper-v5] [--T 500] [--out runs/demo]``.
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.logger import configure

from sb3_gps.costs import LocomotionCost
from sb3_gps.costs.locomotion import gym_health_ranges
from sb3_gps.dynamics import MujocoDynamics
from sb3_gps.evaluation import EnvReplay, replay_in_env
from sb3_gps.trajopt.planner import PlannedTrajectory, TrajectoryPlanner

logger = logging.getLogger("sb3_gps.demo")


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


def _render_gif(path: Path, env_id: str, states: np.ndarray, every: int = 5) -> bool:
    """Render every ``every``-th state offscreen; returns False where no GL context is available."""
    try:
        import mujoco
        from PIL import Image

        env: Any = gym.make(env_id, render_mode="rgb_array", width=320, height=240)
        env.reset(seed=0)
        u = env.unwrapped
        frames = []
        for x in states[::every]:
            u.set_state(x[: u.model.nq], x[u.model.nq : u.model.nq + u.model.nv])
            mujoco.mj_forward(u.model, u.data)
            frames.append(Image.fromarray(env.render()))
        env.close()
        frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 * u.dt * every), loop=0)
        return True
    except Exception as exc:  # rendering is a nicety: a headless machine without EGL must not fail the demo
        logger.warning("rendering skipped (%s: %s)", type(exc).__name__, exc)
        return False


def run_demo(env_id: str, T: int, out: Path) -> dict[str, float]:
    """Plan, replay and log; returns the summary numbers.

    :param env_id: a Gymnasium MuJoCo env id with a :meth:`LocomotionCost.for_env` default.
    :param T: horizon.
    :param out: output folder.
    """
    out.mkdir(parents=True, exist_ok=True)
    # Per-step scalars go to TensorBoard and CSV; the CLI prints the summary itself.
    sb3_logger = configure(str(out), ["csv", "tensorboard"])
    start = time.perf_counter()
    dyn = MujocoDynamics.from_env(env_id)
    cost = LocomotionCost.for_env(env_id)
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
    _render_gif(out / "trajectory.gif", env_id, plan.X)
    np.savez(out / "trajectory.npz", X=plan.X, U=plan.U, x0=x0)
    dyn.close()
    return summary


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point.

    :param argv: arguments (defaults to ``sys.argv``).
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--T", type=int, default=500)
    parser.add_argument("--out", type=Path, default=Path("runs/demo"))
    args = parser.parse_args(argv)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    s = run_demo(args.env, args.T, args.out)
    ok = s["healthy_steps"] == args.T
    print(
        f"\n{args.env}, T={args.T}, from the env's initial state:\n"
        f"  cost: MPC {s['mpc_cost']:.2f} -> soft iLQG {s['refined_cost']:.2f}\n"
        f"  mean forward velocity {s['mean_x_velocity']:.3f} m/s, stock return {s['stock_return']:.1f}\n"
        f"  env health checks: {int(s['healthy_steps'])}/{args.T} steps healthy ({'PASS' if ok else 'FAIL'})\n"
        f"  wall time: MPC {s['mpc_seconds']:.1f} s, soft iLQG {s['refine_seconds']:.1f} s, "
        f"total {s['wall_seconds']:.1f} s\n"
        f"  replay through env.step matches the planned states to {s['max_replay_state_error']:.1e}\n"
        f"  TensorBoard logs, trajectory.png and trajectory.gif in {args.out}/"
    )


if __name__ == "__main__":
    main()
