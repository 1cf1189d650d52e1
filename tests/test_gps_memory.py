"""Memory stays flat across GPS iterations: the state a run keeps (and saves) does not grow with iterations."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_gps import ISGPS, ConstrainedGPS, VariationalGPS

T = 30  # GPS_TEST_HORIZON of conftest.py, which builds the demos


def _state_bytes(model) -> int:
    model.gps_state.clear()
    model._save_state()
    return sum(int(np.asarray(model.gps_state.get(name)).nbytes) for name in model.gps_state._buffers)


@pytest.mark.parametrize("cls", [ConstrainedGPS, VariationalGPS])
def test_run_state_does_not_grow_with_iterations(demos, cls):
    model = cls("MlpPolicy", "Hopper-v5", horizon=T, demonstrations=demos, n_training_states=2, seed=1)
    model.learn(3 * model.steps_per_iteration)
    after_3 = _state_bytes(model)
    model.learn(4 * model.steps_per_iteration, reset_num_timesteps=False)
    assert model.iteration == 7
    assert _state_bytes(model) == after_3


def test_isgps_sample_sets_stop_growing_at_their_cap(demos):
    model = ISGPS(
        "MlpPolicy",
        "Hopper-v5",
        horizon=T,
        demonstrations=demos,
        n_samples=2,
        seed=1,
        policy_rollouts=2,
        max_active_samples=2,
        max_stored_samples=3,
        is_iterations=10,
    )
    sizes = []
    for _ in range(6):
        model.learn(
            model.steps_per_iteration + (0 if model.initialized else model.initial_steps), reset_num_timesteps=False
        )
        for s in model.sample_sets:
            # Guiding samples (2) plus at most max_stored_samples others; every kept sampler still owns a sample.
            assert s.size <= 2 + 3 and len(s.samplers) <= 1 + 3
        sizes.append(_state_bytes(model))
    assert model.iteration == 6
    # Full from the first iteration on: the saved state only varies by how many distinct earlier policies
    # (one parameter vector each) the kept samples came from, not with the number of iterations.
    theta_bytes = model.policy.get_numpy().nbytes
    assert max(sizes) - min(sizes) <= 2 * len(model.conditions) * theta_bytes
