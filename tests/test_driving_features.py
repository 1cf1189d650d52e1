"""Tests for the driving IOC features and the hidden style costs: exact derivatives against finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_gps.envs.driving import (
    STYLES,
    CarGaussians,
    CarSpec,
    DrivingDynamics,
    HeadingSquared,
    LaneChange,
    LaneDeviation,
    OffRoad,
    Scenario,
    SpeedFeatures,
    StyleCost,
    check_style,
    driving_action_features,
    driving_state_features,
)
from sb3_gps.envs.driving.features import profile_of_q
from sb3_gps.ioc import Feature, check_feature_output, evaluate_features

EPS = 1e-5


def _scenario() -> Scenario:
    # One car changes lanes during the trajectory, so the time derivatives see a lateral car velocity.
    return Scenario(
        3,
        4.0,
        (CarSpec(1, 20.0, 27.0, (LaneChange(0.2, 2, 2.0),)), CarSpec(0, 35.0, 25.0), CarSpec(2, -5.0, 30.0)),
    )


def _trajectory(sc: Scenario, T: int = 25, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A trajectory that weaves near the cars (every zone gets non-negligible values)."""
    rng = np.random.default_rng(seed)
    U = np.clip(0.4 * rng.standard_normal((T, 2)), -0.9, 0.9)
    X = DrivingDynamics().rollout(np.array([5.0, 3.0, 0.02, 29.0, 0.0, 0.0]), U)
    X[:, 2] = rng.uniform(-0.2, 0.2, T + 1)  # headings of a lane change, for the heading feature
    cars = sc.car_positions(X[:, 5])
    X[:, 0] = cars[:, 0, 0] + rng.uniform(-15.0, 15.0, T + 1)
    X[:, 1] = rng.uniform(-2.0, 10.0, T + 1)
    return X, U


def _fd_state(value_fn, X: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Central differences of ``value_fn(X)[..., k]`` w.r.t. every state coordinate: ``[T + 1, k, 6]``."""
    cols = []
    for i in range(6):
        e = np.zeros(6)
        e[i] = EPS
        cols.append((value_fn(X + e) - value_fn(X - e)) / (2 * EPS))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize(
    "feature",
    [
        SpeedFeatures(),
        LaneDeviation(4.0),
        OffRoad(0.0, 8.0, 4.0),
        CarGaussians(_scenario()),
        HeadingSquared(),
    ],
    ids=lambda f: type(f).__name__,
)
def test_feature_derivatives_match_finite_differences(feature: Feature) -> None:
    sc = _scenario()
    X, U = _trajectory(sc)
    out = check_feature_output(feature, feature.evaluate(X, U), U.shape[0], 6, 2)
    np.testing.assert_allclose(out.f, feature.value(X, U), atol=1e-12)
    assert np.max(np.abs(out.f)) > 1e-3  # the trajectory exercises the feature
    np.testing.assert_allclose(out.fx, _fd_state(lambda Y: feature.value(Y, U), X), atol=1e-6)
    np.testing.assert_allclose(out.fxx, _fd_state(lambda Y: feature.evaluate(Y, U).fx, X), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out.fxx, np.swapaxes(out.fxx, -1, -2), atol=1e-12)
    # Batched values agree with the per-trajectory ones.
    np.testing.assert_allclose(feature.value(np.stack([X, X]), np.stack([U, U]))[1], out.f)


def test_car_gaussians_move_with_the_cars() -> None:
    sc = Scenario(3, 4.0, (CarSpec(1, 0.0, 30.0),))
    feat = CarGaussians(sc)
    labels = feat.labels
    # Two car lengths behind the car at t = 2 s (car at x = 60): the "behind" zone peaks at one.
    X = np.array([[50.0, 4.0, 0.0, 30.0, 0.0, 2.0], [70.0, 4.0, 0.0, 30.0, 0.0, 2.0]])
    f = feat.value(X, np.zeros((1, 2)))
    assert f[0, labels.index("behind")] == pytest.approx(1.0)
    assert f[1, labels.index("front")] == pytest.approx(1.0)
    assert f[0, labels.index("front")] < 1e-3


def test_feature_set_and_profiles() -> None:
    sc = _scenario()
    feats = driving_state_features(sc) + driving_action_features()
    X, U = _trajectory(sc)
    out = evaluate_features(feats, X, U)
    assert out.size == 2 + 1 + 1 + 8 + 1 + 2  # speed, lane, off road, zones, heading; actions
    # Action magnitudes: gas^2 and steer^2, zero in the final row.
    np.testing.assert_allclose(out.f[:-1, -2:], U**2)
    assert np.all(out.f[-1, -2:] == 0.0)
    q = np.linspace(0.0, 3.0, 7)
    for kind in ("gauss", "cauchy", "quartic"):
        b, _, _ = profile_of_q(q, None, None, kind)
        assert b[0] == pytest.approx(1.0) and np.all(np.diff(b) < 0)
    with pytest.raises(ValueError, match="unknown bump profile"):
        profile_of_q(q, None, None, "box")


@pytest.mark.parametrize("style", STYLES)
def test_style_cost_derivatives_match_finite_differences(style: str) -> None:
    sc = _scenario()
    X, U = _trajectory(sc, seed=1)
    cost = StyleCost(style, sc)
    d = cost.evaluate(X, U)
    np.testing.assert_allclose(d.l, cost.value(X, U), atol=1e-12)
    np.testing.assert_allclose(d.lx, _fd_state(lambda Y: cost.value(Y, U), X), atol=1e-6)
    np.testing.assert_allclose(d.lxx, _fd_state(lambda Y: cost.evaluate(Y, U).lx, X), rtol=1e-5, atol=1e-4)
    lu = []
    for i in range(2):
        e = np.zeros(2)
        e[i] = EPS
        lu.append((cost.value(X, U + e) - cost.value(X, U - e))[:-1] / (2 * EPS))
    np.testing.assert_allclose(d.lu, np.stack(lu, axis=-1), atol=1e-6)
    luu = []
    for i in range(2):
        e = np.zeros(2)
        e[i] = EPS
        luu.append((cost.evaluate(X, U + e).lu - cost.evaluate(X, U - e).lu) / (2 * EPS))
    np.testing.assert_allclose(d.luu, np.stack(luu, axis=-1), atol=1e-5)
    assert np.all(d.lux == 0.0)


def test_unknown_style_is_rejected() -> None:
    with pytest.raises(ValueError, match="unknown driving style 'reckless'"):
        check_style("reckless")
    with pytest.raises(ValueError, match="unknown driving style"):
        StyleCost("reckless", _scenario())
