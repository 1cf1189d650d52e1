"""Keyboard driving in a pygame window, recorded as demonstrations (``python -m sb3_gps.envs.driving record``).

Keys (held down): ``Up`` gas, ``Down`` brake, ``Left``/``Right`` steer towards the top/bottom of the window
(the car drives to the right), ``Escape`` or closing the window stops. Each episode lasts the env's horizon
(13 s by default) from a random start; finished episodes are written to one demo file
(:class:`~sb3_gps.envs.driving.demos.DrivingDemos`, the format of the synthetic demos). An episode that is
interrupted is dropped; if none finished, nothing is written.

The key state is tracked from ``KEYDOWN``/``KEYUP`` events (not ``pygame.key.get_pressed``), so the
recorder can be driven by events posted to pygame's queue, e.g. in tests with ``SDL_VIDEODRIVER=offscreen``
(see ``on_step``).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from sb3_gps.envs.driving.demos import DrivingDemos
from sb3_gps.envs.driving.env import DrivingEnv
from sb3_gps.envs.driving.render import HighwayRenderer

logger = logging.getLogger(__name__)

GAS_LEVEL = 0.6
"""Gas (and brake) command while ``Up`` (``Down``) is held."""
STEER_LEVEL = 0.5
"""Steering command while ``Left`` or ``Right`` is held."""


def keys_to_action(pressed: set[int]) -> np.ndarray:
    """The action for a set of held keys (module docstring).

    :param pressed: pygame key codes held down.
    :return: ``[gas, steer]``.
    """
    import pygame

    gas = GAS_LEVEL * ((pygame.K_UP in pressed) - (pygame.K_DOWN in pressed))
    steer = STEER_LEVEL * ((pygame.K_RIGHT in pressed) - (pygame.K_LEFT in pressed))
    return np.array([gas, steer], dtype=np.float64)


def record(
    out: str | os.PathLike[str],
    episodes: int = 1,
    scenario_seed: int = 0,
    horizon: int = 130,
    style: str = "human",
    seed: int | None = None,
    realtime: bool = True,
    on_step: Callable[[int, int], None] | None = None,
) -> DrivingDemos | None:
    """Drive ``episodes`` episodes with the keyboard and save them.

    :param out: the demo file to write (``.npz``).
    :param episodes: number of episodes (at least 1).
    :param scenario_seed: seed of the traffic (:meth:`~sb3_gps.envs.driving.scenario.Scenario.from_seed`).
    :param horizon: steps per episode.
    :param style: the style label stored in the file.
    :param seed: seed of the random starts.
    :param realtime: pace the loop at the env's time step (off for tests).
    :param on_step: called as ``on_step(episode, t)`` before the events of each step are read (tests post
        key events to pygame's queue here).
    :return: the recorded demos, or ``None`` if no episode finished.
    :raises ValueError: if ``episodes < 1``.
    """
    if int(episodes) < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    import pygame

    env = DrivingEnv(scenario_seed=scenario_seed, horizon=horizon)
    renderer = HighwayRenderer(env.scenario)
    pygame.init()
    finished: list[tuple[np.ndarray, np.ndarray]] = []
    try:
        screen = pygame.display.set_mode((renderer.width, renderer.height))
        pygame.display.set_caption("sb3_gps driving: arrows drive, Esc stops")
        clock = pygame.time.Clock()
        rng = np.random.default_rng(seed)
        stop = False
        for ep in range(int(episodes)):
            obs, _ = env.reset(options={"state": env.sample_initial_states(rng, 1)[0]})
            X, U = [obs], []
            pressed: set[int] = set()
            for t in range(env.horizon):
                if on_step is not None:
                    on_step(ep, t)
                for event in pygame.event.get():
                    if event.type == pygame.QUIT or (event.type == pygame.KEYDOWN and event.key == pygame.K_ESCAPE):
                        stop = True
                    elif event.type == pygame.KEYDOWN:
                        pressed.add(event.key)
                    elif event.type == pygame.KEYUP:
                        pressed.discard(event.key)
                if stop:
                    break
                u = keys_to_action(pressed)
                obs, _, _, _, _ = env.step(u)
                X.append(obs)
                U.append(u)
                frame = renderer.frame(obs)
                screen.blit(pygame.surfarray.make_surface(np.ascontiguousarray(frame.swapaxes(0, 1))), (0, 0))
                pygame.display.flip()
                if realtime:
                    clock.tick(round(1.0 / env.dt))
            if stop:
                logger.info("recording stopped during episode %d; it is dropped", ep)
                break
            finished.append((np.stack(X), np.stack(U)))
            logger.info("episode %d recorded", ep)
    finally:
        renderer.close()
        pygame.quit()
    if not finished:
        logger.warning("no episode finished; nothing written")
        return None
    demos = DrivingDemos.from_pairs(finished, env.scenario, style, env.dt)
    demos.save(Path(out))
    logger.info("wrote %d episodes to %s", len(demos), out)
    return demos
