"""Numerical safeguards of the GPS algorithms: a failed trajectory update, a diverging policy fit and a
simulator NaN in the samples are each caught, logged as a warning, and the run goes on with finite state.

The failures are injected (a factorization that raises, an optimizer that returns NaN, a simulator that
returns NaN), since a short healthy run never produces them."""

from __future__ import annotations

import csv
import logging

import numpy as np
import pytest
from scipy.optimize import OptimizeResult
from stable_baselines3.common.logger import configure

import sb3_gps.algos.base as base_module
import sb3_gps.algos.constrained as constrained_module
import sb3_gps.algos.importance as importance_module
from sb3_gps import ISGPS, ConstrainedGPS, VariationalGPS
from sb3_gps.policies.feedback import PolicyOnStates

T = 30  # GPS_TEST_HORIZON of conftest.py, which builds the demos


def _model(cls, demos, **kw):
    kw.setdefault("seed", 5)
    if cls is ISGPS:
        kw.setdefault("policy_rollouts", 2)
        kw.setdefault("is_iterations", 10)
    kw["n_samples" if cls is ISGPS else "n_training_states"] = 2
    return cls("MlpPolicy", "Hopper-v5", horizon=T, demonstrations=demos, **kw)


def _learn_one(model, tmp_path=None):
    if tmp_path is not None:
        model.set_logger(configure(str(tmp_path), ["csv"]))
    first = model.iteration == 0
    model.learn((model.initial_steps if first else 0) + model.steps_per_iteration, reset_num_timesteps=first)


def _last_row(tmp_path):
    rows = list(csv.DictReader(open(next(tmp_path.rglob("progress.csv")))))
    return rows[-1]


def _nan_optimizer(fun, x0, *args, **kwargs):
    return OptimizeResult(x=np.full_like(np.asarray(x0, dtype=float), np.nan), fun=np.nan, success=False)


def test_failed_covariance_pass_keeps_the_old_distribution(demos, monkeypatch, caplog, tmp_path):
    model = _model(ConstrainedGPS, demos)
    _learn_one(model)
    before = [(q.X_ref.copy(), q.K.copy(), q.cov.copy()) for q in model.controllers]

    def singular(*args, **kwargs):
        raise np.linalg.LinAlgError("Singular matrix")

    monkeypatch.setattr(constrained_module, "covariance_pass", singular)
    with caplog.at_level(logging.WARNING, logger="sb3_gps"):
        _learn_one(model, tmp_path)
    assert model.iteration == 2
    for q, (X, K, cov) in zip(model.controllers, before, strict=True):
        np.testing.assert_array_equal(q.X_ref, X)
        np.testing.assert_array_equal(q.K, K)
        np.testing.assert_array_equal(q.cov, cov)
    assert caplog.text.count("kept the old one") == len(model.conditions)
    assert int(float(_last_row(tmp_path)["gps/rejected_updates"])) >= len(model.conditions)


@pytest.mark.parametrize("cls", [ConstrainedGPS, VariationalGPS])
def test_diverging_policy_fit_is_rejected(cls, demos, monkeypatch, caplog, tmp_path):
    model = _model(cls, demos)
    _learn_one(model)
    theta = model.policy.get_numpy(include_log_std=False).copy()
    monkeypatch.setattr(base_module, "minimize", _nan_optimizer)
    with caplog.at_level(logging.WARNING, logger="sb3_gps"):
        _learn_one(model, tmp_path)
    np.testing.assert_array_equal(model.policy.get_numpy(include_log_std=False), theta)
    assert "policy fit rejected" in caplog.text
    assert float(_last_row(tmp_path)["gps/policy_fit_accepted"]) == 0.0


def test_diverging_isgps_objective_rejects_the_iteration(demos, monkeypatch, caplog, tmp_path):
    model = _model(ISGPS, demos)
    _learn_one(model)
    best = model.best_theta.copy()
    monkeypatch.setattr(importance_module, "minimize", _nan_optimizer)
    with caplog.at_level(logging.WARNING, logger="sb3_gps"):
        _learn_one(model, tmp_path)
    np.testing.assert_array_equal(model.best_theta, best)
    assert np.all(np.isfinite(model.policy.get_numpy()))
    assert "iteration rejected" in caplog.text
    assert float(_last_row(tmp_path)["gps/rejected_updates"]) >= 1.0


def _nan_policy_rollouts(model, monkeypatch, from_step=10):
    """Make the simulator return NaN states from ``from_step`` on in every rollout of the policy."""
    dyn = model.dynamics
    real = dyn.rollout_feedback

    def rollout_feedback(x0, policy, noise=None, motor_noise=None):
        X, U = real(x0, policy, noise, motor_noise=motor_noise)
        if isinstance(policy, PolicyOnStates):
            X = X.copy()
            X[..., from_step:, :] = np.nan
        return X, U

    monkeypatch.setattr(dyn, "rollout_feedback", rollout_feedback)


@pytest.mark.parametrize("cls", [ConstrainedGPS, VariationalGPS, ISGPS])
def test_nan_in_the_policy_samples_is_contained(cls, demos, monkeypatch, caplog, tmp_path):
    model = _model(cls, demos)
    _learn_one(model)
    _nan_policy_rollouts(model, monkeypatch)
    with caplog.at_level(logging.WARNING, logger="sb3_gps"):
        for _ in range(2):  # the second iteration fits on (CGPS/VGPS) or weighs (ISGPS) the corrupted samples
            _learn_one(model, tmp_path)
    assert np.all(np.isfinite(model.policy.get_numpy()))
    for q in model.controllers:
        assert all(np.all(np.isfinite(a)) for a in (q.X_ref, q.U_ref, q.K, q.cov))
    # The corrupted rollouts cost +inf in the logs, not NaN.
    assert float(_last_row(tmp_path)["gps/policy_cost"]) == np.inf
    if cls is ISGPS:
        # The corrupted samples never enter the sample sets (whose importance weights they would poison).
        assert "non-finite samples" in caplog.text
        assert all(np.all(np.isfinite(s.X)) for s in model.sample_sets)
    else:
        # Only the finite leading steps of the policy's own rollout are used as training states.
        assert all(model._steps_inside_marginal(i, X) <= 10 for i, X in enumerate(model.policy_states))
