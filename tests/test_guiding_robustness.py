"""The tracking feedback laws of ``benchmarks/guiding_robustness.py``: the weights' layout and the LQR gains."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType, SimpleNamespace

import numpy as np
import pytest
from _scripts import load_script

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def script() -> ModuleType:
    return load_script("guiding_robustness", "guiding_robustness_script")


def test_the_tracking_groups_weight_a_planar_models_coordinates(script: ModuleType) -> None:
    walker = SimpleNamespace(nq=9, nv=9, ndx=18)  # qpos = (x, z, pitch, 6 joints), qvel alike
    w = script.tracking_weights(walker, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert w.tolist() == [1.0, 2.0, 2.0] + [3.0] * 6 + [4.0, 5.0, 5.0] + [6.0] * 6
    with pytest.raises(ValueError, match="planar"):
        script.tracking_weights(SimpleNamespace(nq=15, nv=14, ndx=28), 1, 1, 1, 1, 1, 1)  # a free joint


def test_the_tracking_gains_are_the_riccati_gains_of_the_tracking_cost(script: ModuleType) -> None:
    """Unbounded controls: the gains equal an independent finite-horizon discrete Riccati recursion."""
    rng = np.random.default_rng(0)
    T, ndx, nu = 30, 4, 2
    A = np.eye(ndx) + 0.05 * rng.standard_normal((T, ndx, ndx))
    B = 0.1 * rng.standard_normal((T, ndx, nu))
    weights, r = np.array([0.5, 2.0, 0.1, 1.0]), 0.3
    dyn = SimpleNamespace(ndx=ndx, nu=nu, control_bounds=None)
    K = script.tracking_gains(A, B, np.zeros((T, nu)), dyn, weights, r)
    Q, R = np.diag(weights), r * np.eye(nu)
    P = Q.copy()
    expected = np.empty((T, nu, ndx))
    for t in reversed(range(T)):
        expected[t] = -np.linalg.solve(R + B[t].T @ P @ B[t], B[t].T @ P @ A[t])
        closed = A[t] + B[t] @ expected[t]
        P = Q + expected[t].T @ R @ expected[t] + closed.T @ P @ closed
    np.testing.assert_allclose(K, expected, rtol=1e-9, atol=1e-12)
