"""Tests for keyboard recording with injected pygame key events (no human, no display)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

pygame = pytest.importorskip("pygame")

from sb3_gps.envs.driving import DrivingDemos  # noqa: E402
from sb3_gps.envs.driving.__main__ import main  # noqa: E402
from sb3_gps.envs.driving.record import GAS_LEVEL, STEER_LEVEL, record  # noqa: E402


def _post(kind: int, key: int) -> None:
    pygame.event.post(pygame.event.Event(kind, key=key))


def test_record_with_injected_keys(tmp_path: Path) -> None:
    T = 20

    def script(ep: int, t: int) -> None:
        if t == 2:
            _post(pygame.KEYDOWN, pygame.K_UP)
        if t == 8:
            _post(pygame.KEYUP, pygame.K_UP)
            _post(pygame.KEYDOWN, pygame.K_LEFT)
        if t == 12:
            _post(pygame.KEYUP, pygame.K_LEFT)
            _post(pygame.KEYDOWN, pygame.K_DOWN)

    out = tmp_path / "rec.npz"
    demos = record(out, episodes=2, horizon=T, seed=0, realtime=False, on_step=script)
    assert demos is not None and len(demos) == 2
    loaded = DrivingDemos.load(out)
    assert loaded.style == "human" and loaded.obs.shape == (2, T + 1, 6)
    U = loaded.acts[0]
    np.testing.assert_allclose(U[:2], 0.0)
    np.testing.assert_allclose(U[2:8], [[GAS_LEVEL, 0.0]] * 6)
    np.testing.assert_allclose(U[8:12], [[0.0, -STEER_LEVEL]] * 4)
    np.testing.assert_allclose(U[12:], [[-GAS_LEVEL, 0.0]] * (T - 12))
    # The car sped up, then steered towards the top of the screen (-py), then braked.
    X = loaded.obs[0]
    assert X[8, 3] > X[2, 3] and X[12, 4] < 0.0 and X[-1, 3] < X[12, 3]


def test_escape_drops_the_unfinished_episode(tmp_path: Path) -> None:
    def script(ep: int, t: int) -> None:
        if ep == 1 and t == 3:
            _post(pygame.KEYDOWN, pygame.K_ESCAPE)

    out = tmp_path / "rec.npz"
    demos = record(out, episodes=3, horizon=6, realtime=False, on_step=script)
    assert demos is not None and len(demos) == 1
    assert len(DrivingDemos.load(out)) == 1

    def stop_at_once(ep: int, t: int) -> None:
        pygame.event.post(pygame.event.Event(pygame.QUIT))

    out2 = tmp_path / "none.npz"
    assert record(out2, episodes=1, horizon=5, realtime=False, on_step=stop_at_once) is None
    assert not out2.exists()


def test_cli_parses(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []

    def fake_record(*args: object) -> None:
        calls.append(args)

    monkeypatch.setattr("sb3_gps.envs.driving.record.record", fake_record)
    assert main(["record", "--out", str(tmp_path / "x.npz"), "--episodes", "2", "--horizon", "7"]) == 1
    assert calls and calls[0][1] == 2 and calls[0][3] == 7
