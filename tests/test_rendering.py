"""GIF rendering survives a process whose EGL display another library has terminated."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

import sb3_gps  # noqa: F401  (registers the thesis models)
from sb3_gps.demo.rendering import render_states_gif


def test_states_gif_is_rendered_in_a_fresh_process_after_the_egl_display_was_terminated(tmp_path, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "egl")
    env = gym.make("sb3_gps/ThesisHopper-v0")
    env.reset(seed=0)
    u = env.unwrapped
    states = np.tile(np.concatenate([u.data.qpos, u.data.qvel]), (10, 1))  # type: ignore[attr-defined]
    states[:, 2] = np.linspace(-0.5, 0.5, 10)  # the torso pitches, so that no two frames are alike
    env.close()
    if not render_states_gif(tmp_path / "before.gif", "sb3_gps/ThesisHopper-v0", states, every=2):
        pytest.skip("no EGL rendering on this machine")
    import mujoco.egl
    from OpenGL import EGL

    # What some library did in the middle of our test suite: terminate the process' default EGL display.
    EGL.eglTerminate(mujoco.egl.EGL_DISPLAY)
    assert render_states_gif(tmp_path / "after.gif", "sb3_gps/ThesisHopper-v0", states, every=2)
    with Image.open(tmp_path / "after.gif") as gif:
        assert gif.n_frames == 5
