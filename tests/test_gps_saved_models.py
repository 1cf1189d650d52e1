"""Models saved by sb3-gps 0.1.0 still load, predict, and continue learning as the 0.1.0 code did.

The fixtures in ``tests/fixtures`` were made by ``tests/fixtures/make_v010_models.py`` with the 0.1.0 code
(one model per GPS class, Hopper-v5, horizon 30, one iteration). 0.1.0 stored a run's trajectory
distributions field by field and called the matching algorithms' training states ``samples`` (and their
number ``n_samples``); the current code saves controllers through ``to_arrays`` and reads the old layout
through a small compatibility reader.

The fixtures' floating-point results hold on the machine that made them. On another CPU, BLAS and torch
dispatch to other SIMD kernels (AVX-512 on an AMD EPYC, 2026-12-21), which round the last bits differently:
predictions then agree to 1e-14 instead of bit for bit, and one continued iteration amplifies such differences
(Hopper contacts, line searches) to 0.01-0.9 in the policy parameters; ISGPS' step was taken on one machine and
rejected on the other. So the predictions are compared to 1e-12, the continuation's counters against the
fixture exactly, and its parameters only between the old layout and its resaved copy on the same machine.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from sb3_gps import ISGPS, ConstrainedGPS, VariationalGPS

FIXTURES = Path(__file__).parent / "fixtures"
CLASSES = {"cgps": ConstrainedGPS, "vgps": VariationalGPS, "isgps": ISGPS}
FIELDS = ("X_ref", "U_ref", "K", "k", "chol")


def _assert_controllers(model, ref, name):
    for i, c in enumerate(model.controllers):
        for f in FIELDS:
            np.testing.assert_array_equal(getattr(c, f), ref[f"{name}_c{i}_{f}"], err_msg=f"c{i} {f}")
    assert f"{name}_c{len(model.controllers)}_X_ref" not in ref


def _assert_predictions(model, ref, name):
    action = model.predict(ref["obs"], deterministic=True)[0]
    np.testing.assert_allclose(action, ref[f"{name}_action"], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_a_v010_model_loads_with_its_predictions_controllers_and_counters(name):
    ref = np.load(FIXTURES / "reference_v010.npz")
    model = CLASSES[name].load(FIXTURES / f"{name}_v010", env=gym.make("Hopper-v5"))
    _assert_predictions(model, ref, name)
    _assert_controllers(model, ref, name)
    assert model.iteration == int(ref[f"{name}_iteration"])
    assert model.num_timesteps == int(ref[f"{name}_num_timesteps"])
    # 0.1.0's n_samples is n_training_states in the matching algorithms; ISGPS keeps its n_samples.
    if name == "isgps":
        assert model.n_samples == 2
    else:
        assert model.n_training_states == 2 and not hasattr(model, "n_samples")
        assert [X.shape[0] for X in model.training_states] == [2, 2]
    # Loaded for prediction only (no env), it predicts the same.
    bare = CLASSES[name].load(FIXTURES / f"{name}_v010")
    _assert_predictions(bare, ref, name)


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_a_v010_model_continues_as_before_and_resaves_in_the_current_layout(name, tmp_path):
    cls = CLASSES[name]
    old = cls.load(FIXTURES / f"{name}_v010", env=gym.make("Hopper-v5"))
    old.save(tmp_path / "resaved")
    # One format: the controllers travel as to_arrays groups, the 0.1.0 field-by-field keys are gone.
    assert "c0_controller_X_ref" in old.gps_state and "c0_controller_control_lower" in old.gps_state
    assert "c0_X" not in old.gps_state and "c0_samples" not in old.gps_state
    new = cls.load(tmp_path / "resaved", env=gym.make("Hopper-v5"))
    for model in (old, new):
        model.learn(model.steps_per_iteration, reset_num_timesteps=False)
    # Both continue identically, and as the 0.1.0 code continued the same file.
    np.testing.assert_array_equal(new.policy.get_numpy(), old.policy.get_numpy())
    for q_new, q_old in zip(new.controllers, old.controllers, strict=True):
        np.testing.assert_array_equal(q_new.U_ref, q_old.U_ref)
        np.testing.assert_array_equal(q_new.chol, q_old.chol)
    continued = np.load(FIXTURES / "continued_v010.npz")
    assert old.iteration == int(continued[f"{name}_iteration"]) == 2
    assert old.num_timesteps == int(continued[f"{name}_num_timesteps"])
    # The continued parameters and controllers against the fixture's: module docstring.


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_a_policy_only_save_is_small_and_predicts_as_the_model(name, tmp_path):
    ref = np.load(FIXTURES / "reference_v010.npz")
    model = CLASSES[name].load(FIXTURES / f"{name}_v010", env=gym.make("Hopper-v5"))
    model.save(tmp_path / "full")
    model.save(tmp_path / "policy", training_state=False)
    full, small = (tmp_path / "full.zip").stat().st_size, (tmp_path / "policy.zip").stat().st_size
    assert small < full
    loaded = CLASSES[name].load(tmp_path / "policy")
    _assert_predictions(loaded, ref, name)
    assert not loaded.initialized and "c0_controller_X_ref" not in loaded.gps_state  # a fresh start
    assert model.initialized  # saving the policy alone leaves the model's own state alone
