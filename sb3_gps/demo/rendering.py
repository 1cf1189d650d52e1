"""GIFs for the demos: a list of states, or a policy's own episode, rendered offscreen.

Rendering is a nicety: a headless machine without a GL context must not fail a demo, so both functions
return ``False`` (and log why) instead of raising.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_gps.dynamics.base import Array

logger = logging.getLogger(__name__)

WIDTH, HEIGHT = 320, 240


def _save_gif(path: Path, frames: list[Array], frame_seconds: float) -> None:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 * frame_seconds), loop=0)


def _render_states_gif_here(path: Path, env_id: str, states: Array, every: int) -> None:
    """:func:`render_states_gif` in this process; raises whatever the rendering raises."""
    import mujoco

    import sb3_gps  # noqa: F401  (registers the sb3_gps/ envs in a fresh process)

    env: Any = gym.make(env_id, render_mode="rgb_array", width=WIDTH, height=HEIGHT)
    env.reset(seed=0)
    u = env.unwrapped
    frames = []
    for x in states[::every]:
        u.set_state(x[: u.model.nq], x[u.model.nq : u.model.nq + u.model.nv])
        mujoco.mj_forward(u.model, u.data)
        frames.append(env.render())
    env.close()
    _save_gif(path, frames, u.dt * every)


def render_states_gif(path: Path, env_id: str, states: Array, every: int = 5) -> bool:
    """Render every ``every``-th state ``[qpos, qvel, ...]`` of ``states`` to a GIF at ``path``.

    If rendering fails in this process it is tried once more in a fresh one: a library that shares the
    process' default EGL display can terminate it (our whole test suite did, somewhere among its SDL, Ray and
    process-pool tests), and every later MuJoCo context in the process then fails with
    ``EGL_NOT_INITIALIZED``; a new process has a display of its own.

    :param path: the GIF to write.
    :param env_id: the registered MuJoCo env the states belong to.
    :param states: ``[N, nx]`` states in the :class:`~sb3_gps.dynamics.MujocoDynamics` convention.
    :param every: frame stride.
    :return: whether the GIF was written.
    """
    try:
        _render_states_gif_here(path, env_id, states, every)
        return True
    except Exception as exc:  # see the module docstring
        logger.info("rendering in this process failed (%s: %s); trying a fresh process", type(exc).__name__, exc)
    try:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(1) as pool:
            pool.apply(_render_states_gif_here, (path, env_id, np.asarray(states), every))
        return True
    except Exception as exc:  # see the module docstring
        logger.warning("rendering skipped (%s: %s)", type(exc).__name__, exc)
        return False


def render_policy_gif(
    path: Path, env_id: str, predict: Callable[[Array], Array], seed: int, steps: int, every: int = 5
) -> bool:
    """Run ``predict(obs) -> action`` for up to ``steps`` steps from reset seed ``seed`` and write a GIF.

    :param path: the GIF to write.
    :param env_id: the registered env.
    :param predict: the (deterministic) policy on raw observations.
    :param seed: the reset seed.
    :param steps: episode length (the episode also ends on the env's termination).
    :param every: frame stride.
    :return: whether the GIF was written.
    """
    try:
        env: Any = gym.make(env_id, render_mode="rgb_array", width=WIDTH, height=HEIGHT)
        obs, _ = env.reset(seed=seed)
        frames = [env.render()]
        for t in range(steps):
            obs, _, terminated, truncated, _ = env.step(np.asarray(predict(obs)))
            if (t + 1) % every == 0:
                frames.append(env.render())
            if terminated or truncated:
                break
        dt = float(env.unwrapped.dt)
        env.close()
        _save_gif(path, frames, dt * every)
        return True
    except Exception as exc:  # see the module docstring
        logger.warning("rendering skipped (%s: %s)", type(exc).__name__, exc)
        return False
