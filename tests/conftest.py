"""Fixtures shared by the GPS algorithm tests."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_gps.dynamics import MujocoDynamics

GPS_TEST_HORIZON = 30
"""Horizon of the short GPS runs: long enough for contacts, short enough for plumbing tests."""


@pytest.fixture(scope="session")
def demos():
    """Two Hopper-v5 "demonstrations" of ``GPS_TEST_HORIZON`` steps (open-loop sines from reset seeds 0, 1):
    they replace MPC so the GPS tests start in seconds."""
    dyn = MujocoDynamics.from_env("Hopper-v5", n_threads=1)
    out = []
    for seed in (0, 1):
        x0 = dyn.initial_state(seed=seed)
        T = GPS_TEST_HORIZON
        U = 0.1 * np.sin(np.arange(T)[:, None] * 0.3 + np.arange(dyn.nu)[None])
        out.append((dyn.rollout(x0, U), U))
    dyn.close()
    return out
