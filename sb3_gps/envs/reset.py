"""The reset rule the package's envs share: start from ``options["state"]`` if given, else from a sampled state."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_gps.dynamics.base import Array


def initial_state(options: dict[str, Any] | None, nx: int, sample: Callable[[], Array]) -> Array:
    """The state an episode starts from.

    :param options: ``reset``'s options; ``{"state": x0}`` starts from ``x0``.
    :param nx: the state dimension ``x0`` must have.
    :param sample: draws a state when ``options`` gives none (called only then, so the env's generator is
        not advanced for an explicit start).
    :return: a fresh ``[nx]`` float64 array.
    :raises ValueError: if ``options["state"]`` has the wrong shape or is not finite.
    """
    if options is None or "state" not in options:
        return np.array(sample(), dtype=np.float64)
    x0 = np.array(options["state"], dtype=np.float64)
    if x0.shape != (nx,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"options['state'] must be a finite [nx={nx}] state, got {options['state']!r}")
    return x0
