"""``ilqg_settings=`` reaches every trajectory optimization of a GPS run and of the planner."""

from __future__ import annotations

import dataclasses

import pytest

from sb3_gps.algos import ISGPS, ConstrainedGPS, VariationalGPS
from sb3_gps.costs import LocomotionCost
from sb3_gps.dynamics import MujocoDynamics
from sb3_gps.trajopt import ILQG, ILQGSettings
from sb3_gps.trajopt.planner import TrajectoryPlanner

T = 30  # GPS_TEST_HORIZON of conftest.py, which builds the demos
CUSTOM = ILQGSettings(mu_init=0.5, line_search_batch=3, tol_grad=2e-4)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("cls", "extra"),
    [
        (ConstrainedGPS, {"n_training_states": 2}),
        (VariationalGPS, {"n_training_states": 2}),
        (ISGPS, {"adaptive_guiding": True}),
    ],
)
def test_every_solver_of_a_gps_run_uses_the_given_settings(cls, extra, demos, monkeypatch) -> None:
    built: list[ILQGSettings] = []
    original = ILQG.__init__

    def recording_init(self, *args, **kwargs):
        original(self, *args, **kwargs)
        built.append(self.settings)

    monkeypatch.setattr(ILQG, "__init__", recording_init)
    model = cls("MlpPolicy", "Hopper-v5", horizon=T, demonstrations=demos, seed=3, ilqg_settings=CUSTOM, **extra)
    model.learn(model.initial_steps + model.steps_per_iteration)
    assert model.ilqg_settings is CUSTOM
    # The refinement of the demonstrations, then at least one trajectory update in the iteration.
    assert len(built) >= 2
    assert all(s == CUSTOM for s in built)


def test_planner_builds_both_stages_from_its_settings() -> None:
    dyn = MujocoDynamics.from_env("Hopper-v5", n_threads=1)
    planner = TrajectoryPlanner.for_env(
        "Hopper-v5", dyn, LocomotionCost.for_env("Hopper-v5"), temperature=0.3, ilqg_settings=CUSTOM
    )
    assert planner.refiner.settings == CUSTOM
    assert planner.refiner.temperature == 0.3
    # MPC shares the constants but stops each step at its own tolerance.
    assert planner.mpc.ilqg_settings == dataclasses.replace(CUSTOM, tol_rel_cost=1e-3)
    with pytest.raises(AttributeError):
        planner.refiner = ILQG(dyn, planner.cost)  # type: ignore[misc]
    dyn.close()
