"""The pieces iLQG is split into: :class:`ILQGSettings`, the pure :func:`backward_pass` and its fixed-nominal
variant, checked against independent computations (the finite-horizon Riccati recursion, a dense QP)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_trajopt import random_lq_problem, riccati

from sb3_gps.trajopt import ILQG, ILQGSettings, backward_pass


def test_pure_backward_pass_equals_riccati() -> None:
    dyn, cost, x0, U0 = random_lq_problem(1)
    T = U0.shape[0]
    X0 = dyn.rollout(x0, U0)
    A, B = dyn.linearize(X0, U0)
    d = cost.evaluate(X0, U0)
    bp = backward_pass(A, B, d.lx, d.lu, d.lxx, d.luu, d.lux, mu=0.0)
    assert bp is not None
    ref = riccati(dyn, cost, T)
    # In deviations around the nominal, u = U0 + k + K (x - X0) is Riccati's u = Kabs x + kabs.
    expected = {
        "K": ref["Kabs"],
        "k": np.einsum("tij,tj->ti", ref["Kabs"], X0[:T]) + ref["kabs"] - U0,
        "Vxx": ref["P"],
        "Quu": ref["Quu"],
    }
    for name, value in expected.items():
        np.testing.assert_allclose(getattr(bp, name), value, rtol=1e-8, atol=1e-8, err_msg=name)


def test_fixed_nominal_gains_equal_riccati_when_no_bound_is_active() -> None:
    # Wide bounds that no control touches: holding the nominal fixed leaves the LQR feedback unchanged.
    dyn, cost, x0, U0 = random_lq_problem(2)
    T, m = U0.shape
    X0 = dyn.rollout(x0, U0)
    A, B = dyn.linearize(X0, U0)
    d = cost.evaluate(X0, U0)
    bounds = (np.full(m, -1e6), np.full(m, 1e6))
    bp = backward_pass(A, B, d.lx, d.lu, d.lxx, d.luu, d.lux, bounds=bounds, U=U0, feedforward=False)
    assert bp is not None
    np.testing.assert_allclose(bp.K, riccati(dyn, cost, T)["Kabs"], rtol=1e-8, atol=1e-8)
    np.testing.assert_array_equal(bp.k, np.zeros((T, m)))


def test_fixed_nominal_clamps_controls_pushed_into_their_bound() -> None:
    dyn, cost, x0, U0 = random_lq_problem(3, m=2)
    T, m = U0.shape
    X0 = dyn.rollout(x0, U0)
    A, B = dyn.linearize(X0, U0)
    d = cost.evaluate(X0, U0)
    # Put control 0 on its upper bound everywhere and make its gradient push outward (Q_u < 0 there).
    lu = d.lu.copy()
    lu[:, 0] = -1e3
    U = U0.copy()
    hi = np.full(m, 1e6)
    hi[0] = 0.0
    U[:, 0] = 0.0
    bp = backward_pass(A, B, d.lx, lu, d.lxx, d.luu, d.lux, bounds=(np.full(m, -1e6), hi), U=U, feedforward=False)
    assert bp is not None
    np.testing.assert_array_equal(bp.K[:, 0], 0.0)
    assert np.all(np.abs(bp.K[:, 1]) > 0.0)


def test_backward_pass_rejects_wrong_shapes_and_bounds_without_nominal() -> None:
    dyn, cost, x0, U0 = random_lq_problem(4)
    X0 = dyn.rollout(x0, U0)
    A, B = dyn.linearize(X0, U0)
    d = cost.evaluate(X0, U0)
    with pytest.raises(ValueError, match="lxx must have shape"):
        backward_pass(A, B, d.lx, d.lu, d.lxx[:-1], d.luu, d.lux)
    with pytest.raises(ValueError, match="needs the nominal U"):
        backward_pass(A, B, d.lx, d.lu, d.lxx, d.luu, d.lux, bounds=(-np.ones(2), np.ones(2)))


def test_settings_object_and_keyword_overrides_give_the_same_solve() -> None:
    dyn, cost, x0, U0 = random_lq_problem(5)
    settings = ILQGSettings(mu_init=0.0, line_search_batch=2, delta_0=1.5)
    by_settings = ILQG(dyn, cost, settings).solve(x0, U0, max_iter=5)
    by_keywords = ILQG(dyn, cost, mu_init=0.0, line_search_batch=2, delta_0=1.5).solve(x0, U0, max_iter=5)
    np.testing.assert_array_equal(by_settings.U, by_keywords.U)
    np.testing.assert_array_equal(by_settings.X, by_keywords.X)
    # Keywords override the settings object they are given, field by field.
    solver = ILQG(dyn, cost, settings, line_search_batch=7)
    assert solver.settings == dataclasses.replace(settings, line_search_batch=7)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("delta_0", 1.0, "delta_0 must exceed 1"),
        ("line_search_batch", 0, "line_search_batch must be >= 1"),
        ("mu_min", 0.0, "mu_min > 0"),
        ("alphas", (), "alphas must be a non-empty"),
        ("box_qp_step_dec", 1.5, "box_qp_step_dec"),
    ],
)
def test_settings_reject_out_of_range_constants(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ILQGSettings(**{field: value})  # type: ignore[arg-type]


def test_settings_store_plain_scalars_and_alphas_largest_first() -> None:
    s = ILQGSettings(mu_init=np.float32(0.5), line_search_batch=np.int64(3), alphas=(0.1, 1.0, 0.5))
    assert type(s.mu_init) is float and type(s.line_search_batch) is int
    assert s.alphas == (1.0, 0.5, 0.1)
