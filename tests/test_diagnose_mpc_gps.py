"""benchmarks/diagnose_mpc_gps.py (fit against coverage of an MPCGuidedGPS policy) and the
``MPCGuidedGPS.label_episodes`` it relies on."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from _scripts import load_script
from scipy.spatial.distance import cdist

from sb3_gps import MPCGuidedGPS
from sb3_gps.costs import QuadraticCost
from sb3_gps.trajopt.teacher import TeacherSettings

ROOT = Path(__file__).resolve().parents[1]
PENDULUM = "InvertedPendulum-v5"


script = load_script("diagnose_mpc_gps")


def small_model() -> MPCGuidedGPS:
    Q = np.diag([1.0, 10.0, 0.1, 0.1])
    return MPCGuidedGPS(
        "MlpPolicy",
        PENDULUM,
        cost=QuadraticCost(Q=Q, R=np.array([[0.1]]), Qf=Q),
        teacher_settings=TeacherSettings(horizon=10, iterations_per_replan=1, replan_every=1, initial_iterations=5),
        n_conditions=1,
        horizon=15,
        seed=3,
        n_threads=1,
        policy_kwargs={"net_arch": [8]},
        policy_fit_iterations=10,
    )


def test_label_errors_against_a_hand_computation() -> None:
    policy = np.array([[1.0, 0.0], [0.0, 0.0]])
    mean = np.array([[0.0, 0.0], [0.0, 2.0]])
    precision = np.stack([np.diag([2.0, 1.0]), np.diag([1.0, 3.0])])
    e = script.label_errors(policy, mean, precision)
    # (1, 0) diag(2, 1) (1, 0) = 2 and (0, -2) diag(1, 3) (0, -2) = 12
    assert e["labels"] == 2
    assert e["weighted_sq_error_mean"] == pytest.approx(7.0)
    assert e["weighted_sq_error_median"] == pytest.approx(7.0)
    assert e["rms_action_error"] == pytest.approx(np.sqrt((1.0 + 4.0) / 4.0))


def test_nearest_distances_equal_brute_force() -> None:
    rng = np.random.default_rng(0)
    points = rng.standard_normal((600, 5))
    queries = rng.standard_normal((300, 5))
    assert np.allclose(script.nearest_distances(queries, points), cdist(queries, points).min(axis=1))
    inside = cdist(points, points)
    np.fill_diagonal(inside, np.inf)
    assert np.allclose(script.nearest_distances(points, points, exclude_self=True), inside.min(axis=1))


def test_label_episodes_start_from_the_given_seeds_and_reject_none() -> None:
    model = small_model()
    model.learn(1)  # the initialization: a policy and a temperature
    batch = model.label_episodes([1000, 1001], iteration=7, beta=0.0)
    assert len(batch.episodes) == 2
    for seed, episode in zip([1000, 1001], batch.episodes, strict=True):
        env = gym.make(PENDULUM)
        obs, _ = env.reset(seed=seed)
        env.close()
        assert episode.obs.shape[0] > 0 and np.allclose(episode.obs[0], obs)
        assert episode.teacher_steps == 0  # beta = 0: the policy acted on every step
    # label_conditions is label_episodes on the iteration's own seeds
    a = model.label_conditions(3, 0.5).episodes[0]
    b = model.label_episodes(model._seeds(3), 3, 0.5).episodes[0]
    assert np.array_equal(a.obs, b.obs) and np.array_equal(a.mean, b.mean)
    with pytest.raises(ValueError, match="at least one reset seed"):
        model.label_episodes([], iteration=1, beta=0.0)


def test_the_script_diagnoses_a_saved_model(tmp_path: Path) -> None:
    model = small_model()
    model.learn(2)
    model.save(tmp_path / "model")
    out = tmp_path / "diagnosis.json"
    argv = ["--model", str(tmp_path / "model.zip"), "--env", PENDULUM, "--seeds", "1000", "--horizon", "6"]
    script.main([*argv, "--executor", "serial", "--out", str(out)])
    result = json.loads(out.read_text())
    assert model.labels is not None
    assert result["training_labels"]["labels"] == len(model.labels)
    held = result["held_out_episodes"][0]
    assert held["seed"] == 1000 and 0 < held["steps"] <= 6
    assert 0 < result["held_out_labels"]["labels"] <= 6
    for section in ("training_labels", "held_out_labels", "training_labels_last_5_iterations"):
        assert all(np.isfinite(v) for v in result[section].values())
    assert result["nearest_label_distance"]["held_out_median"] >= 0.0


def test_the_last_policy_of_a_run_folder_loads_from_its_checkpoint() -> None:
    """``--checkpoint``: the script imports train_mpc_gps.py to read the committed long run's checkpoint (its
    dataclasses need the module registered) and rebuilds the model with its label buffer."""
    import argparse

    source = ROOT / "benchmarks" / "results" / "gps" / "walker2d_long_seed0"
    if not (source / "checkpoint.zip").is_file():
        pytest.skip("no committed long run")
    args = argparse.Namespace(checkpoint=source, model=None, env="Walker2d-v5", executor="serial", workers=1)
    model = script.load_model(args)
    assert model.iteration >= 11
    assert model.labels is not None and len(model.labels) > 1000
    assert np.all(np.isfinite(model.policy.mean_numpy(model.labels.obs[:10])))
