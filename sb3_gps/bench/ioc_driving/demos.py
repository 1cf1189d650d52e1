"""The driving experiment's demonstrations: each style's demos, driven once and cached in ``--out/demos``.

Its own module because the cache's rule (reuse a file only if the demonstrator, driving again, gives its first
demo) is what makes reruns and runs of some styles use the same demos as a run of all.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from sb3_gps.costs.base import Array
from sb3_gps.envs.driving import DrivingDemos, Scenario, StyleDemonstrator

logger = logging.getLogger(__name__)


def get_demos(style: str, scenario: Scenario, x0s: Array, T: int, seed: int, path: Path, noise: float) -> DrivingDemos:
    """The style's demos from ``x0s``, read from ``path`` if they are what the demonstrator drives now, else driven
    and saved.

    A file is reused when it holds exactly these starts and its first demo is the one the demonstrator drives
    again from the first start with the same noise seed, so a file from another noise level, seed or
    demonstrator (e.g. another :class:`~sb3_gps.envs.driving.PathSearch`) is driven again, not reused.

    :param style: the style.
    :param scenario: the traffic.
    :param x0s: initial states ``[N, 6]``.
    :param T: steps.
    :param seed: seed of the action noise.
    :param path: the cache file.
    :param noise: action noise standard deviation.
    :return: the demos.
    """
    dem = StyleDemonstrator(style, scenario, noise_std=noise)
    if path.exists():
        demos = DrivingDemos.load(path)
        if (
            demos.scenario == scenario
            and demos.style == style
            and demos.horizon == T
            and demos.obs.shape[0] == x0s.shape[0]
            and np.allclose(demos.obs[:, 0], x0s)
        ):
            ((X, U),) = dem.demonstrate(x0s[:1], T, np.random.default_rng(seed))
            if np.allclose(demos.acts[0], U, rtol=0.0, atol=1e-9) and np.allclose(demos.obs[0], X, rtol=0.0, atol=1e-6):
                logger.info("%s: demos read from %s", style, path)
                return demos
            logger.info("%s: %s was driven by another demonstrator; driving the demos again", style, path)
    start = time.perf_counter()
    pairs = dem.demonstrate(x0s, T, np.random.default_rng(seed))
    logger.info("%s: %d demos driven in %.1fs", style, len(pairs), time.perf_counter() - start)
    demos = DrivingDemos.from_pairs(pairs, scenario, style, dem.dynamics.dt)
    demos.save(path)
    return demos
