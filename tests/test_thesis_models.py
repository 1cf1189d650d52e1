"""The thesis models (sb3_gps/Thesis*-v0): registered, valid Gymnasium envs with the thesis' time steps,
T = 500, smoothed contacts, and motor noise of the stated scale applied to the commanded action."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sb3_gps  # noqa: F401  (registers the ids)
from sb3_gps.dynamics import MujocoDynamics
from sb3_gps.envs.thesis_models import SMOOTH_CONTACTS, WALKER_CONTACTS, ContactSmoothing, MotorNoise

MODELS = {
    "sb3_gps/ThesisSwimmer-v0": ("Swimmer-v5", 0.05, None),
    "sb3_gps/ThesisHopper-v0": ("Hopper-v5", 0.02, SMOOTH_CONTACTS),
    "sb3_gps/ThesisWalker2d-v0": ("Walker2d-v5", 0.01, WALKER_CONTACTS),
}


@pytest.mark.parametrize("env_id", sorted(MODELS))
def test_thesis_model_makes_passes_check_env_and_has_the_thesis_step_horizon_and_contacts(env_id):
    stock_id, dt, contacts = MODELS[env_id]
    env = gym.make(env_id)
    assert env.spec is not None and env.spec.max_episode_steps == 500
    u = env.unwrapped
    assert u.dt == pytest.approx(dt, abs=1e-12)
    stock = gym.make(stock_id).unwrapped
    assert u.model.opt.timestep == stock.model.opt.timestep  # same integrator step, longer control step
    assert env.observation_space == stock.observation_space and env.action_space == stock.action_space
    if contacts is not None:
        np.testing.assert_array_equal(u.model.geom_solref, np.tile(contacts.solref, (u.model.ngeom, 1)))
        np.testing.assert_array_equal(u.model.geom_solimp, np.tile(contacts.solimp, (u.model.ngeom, 1)))
        assert not np.array_equal(stock.model.geom_solref, u.model.geom_solref)
        rough = gym.make(env_id, smooth_contacts=False).unwrapped
        np.testing.assert_array_equal(rough.model.geom_solref, stock.model.geom_solref)
        np.testing.assert_array_equal(rough.model.geom_solimp, stock.model.geom_solimp)
    else:
        np.testing.assert_array_equal(u.model.geom_solref, stock.model.geom_solref)
    check_env(gym.make(env_id).unwrapped, skip_render_check=True)
    # The GPS dynamics of the model see its step and contacts: without noise, a transition is one env.step.
    quiet = gym.make(env_id, motor_noise=0.0)
    dyn = MujocoDynamics.from_env(gym.make(env_id, motor_noise=0.0), n_threads=1)
    assert dyn.dt == pytest.approx(dt, abs=1e-12)
    quiet.reset(seed=3)
    x0 = dyn.initial_state(seed=3)
    a = 0.3 * np.ones(quiet.action_space.shape)
    quiet.unwrapped.step(a)
    d = quiet.unwrapped.data
    np.testing.assert_allclose(dyn.step(x0, a), np.concatenate([d.qpos, d.qvel, d.act]), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("env_id", sorted(MODELS))
def test_motor_noise_is_added_to_the_commanded_action(env_id):
    noisy, quiet = gym.make(env_id, motor_noise=0.1).unwrapped, gym.make(env_id, motor_noise=0.0).unwrapped
    noisy.reset(seed=5)
    quiet.reset(seed=5)
    a = 0.2 * np.ones(noisy.action_space.shape)
    for _ in range(3):
        o_noisy = noisy.step(a)[0]
        eps = noisy.last_motor_noise
        assert np.all(eps != 0.0)
        o_quiet = quiet.step(a + eps)[0]  # the same action plus that noise, on the noise-free model
        np.testing.assert_array_equal(o_noisy, o_quiet)
    assert np.all(quiet.last_motor_noise == 0.0)
    # Default scale: 10 % of the average control: the model's gait average where it declares one, else half
    # the range (+-1).
    declared = type(noisy).gait_average_control
    np.testing.assert_allclose(noisy.motor.std, 0.1 * (0.5 if declared is None else np.asarray(declared)))


def test_motor_noise_scale_and_seeding():
    m = MotorNoise(0.1, [0.4, 2.0], 2)
    np.testing.assert_allclose(m.std, [0.04, 0.2])
    rng = np.random.default_rng(1)
    draws = np.stack([m.draw(rng) for _ in range(20000)])
    np.testing.assert_allclose(draws.std(axis=0), [0.04, 0.2], rtol=0.03)
    env = gym.make("sb3_gps/ThesisHopper-v0", average_control=[0.2, 0.4, 0.6]).unwrapped
    np.testing.assert_allclose(env.motor.std, [0.02, 0.04, 0.06])
    # The noise comes from the env's generator: the same reset seed gives the same noise.
    noises = []
    for _ in range(2):
        env.reset(seed=9)
        env.step(np.zeros(3))
        noises.append(env.last_motor_noise.copy())
    np.testing.assert_array_equal(noises[0], noises[1])
    with pytest.raises(ValueError, match="motor_noise >= 0"):
        MotorNoise(-0.1, 1.0, 2)


def test_thesis_walker_cost_aims_above_the_thesis_velocity():
    from sb3_gps.costs import LocomotionCost
    from sb3_gps.costs.locomotion import THESIS_WALKER_TARGET_VELOCITY

    assert THESIS_WALKER_TARGET_VELOCITY > 2.1  # the thesis' v*; a squared error settles below its target
    assert LocomotionCost.for_env("sb3_gps/ThesisWalker2d-v0").target_velocity == THESIS_WALKER_TARGET_VELOCITY
    env = gym.make("sb3_gps/ThesisWalker2d-v0")
    assert LocomotionCost.for_env(env).target_velocity == THESIS_WALKER_TARGET_VELOCITY
    env.close()
    assert LocomotionCost.for_env("Walker2d-v5").target_velocity == 1.8
    assert LocomotionCost.for_env("sb3_gps/ThesisWalker2d-v0", target_velocity=2.0).target_velocity == 2.0


def test_contact_parameters_from_a_command_lines_seven_numbers():
    """solref (2) then solimp (5), as the benchmarks' --contacts take them; a wrong count is refused."""
    values = [*SMOOTH_CONTACTS.solref, *SMOOTH_CONTACTS.solimp]
    assert ContactSmoothing.from_values(values) == SMOOTH_CONTACTS
    with pytest.raises(ValueError, match="7 numbers, got 6"):
        ContactSmoothing.from_values(values[:6])


def test_the_walkers_default_cost_adds_the_penetration_penalty_it_declares():
    """The thesis walkers' default cost is their motion cost plus a GroundPenetrationCost with the declared
    parameters; the hopper, the swimmer and the stock walker declare none. The sum's value is checked against
    its two terms on a state with a foot 2.5 cm into the floor, where only the penalty's hinge is active."""
    from sb3_gps.costs import GroundPenetrationCost, LocomotionCost, PhasedCost, SumCost, default_cost
    from sb3_gps.envs.thesis_models import WALKER_GROUND_PENALTY

    walker = default_cost("sb3_gps/ThesisWalker2d-v0")
    prancing = default_cost("sb3_gps/ThesisWalker2dPrancing-v0")
    # The prancing walker's penalty sits inside each phase, so that the cost stays a PhasedCost (MPC windows).
    assert isinstance(prancing, PhasedCost)
    for cost in (walker, prancing.before, prancing.after):
        assert isinstance(cost, SumCost) and len(cost.terms) == 2
        motion, ground = cost.terms
        assert isinstance(motion, LocomotionCost) and isinstance(ground, GroundPenetrationCost)
        assert (ground.weight, ground.allowance, ground.bound) == (
            WALKER_GROUND_PENALTY.weight,
            WALKER_GROUND_PENALTY.allowance,
            WALKER_GROUND_PENALTY.bound,
        )
    for env_id in ("sb3_gps/ThesisHopper-v0", "sb3_gps/ThesisSwimmer-v0", "Walker2d-v5"):
        assert isinstance(default_cost(env_id), LocomotionCost), env_id
        assert GroundPenetrationCost.declared_by(gym.make(env_id)) is None

    env = gym.make("sb3_gps/ThesisWalker2d-v0", motor_noise=0.0)
    dyn = MujocoDynamics.from_env(env, n_threads=1)
    x = dyn.initial_state(seed=0)
    cost = default_cost(env)
    motion, ground = cost.terms
    # Lower the whole walker until its lowest end sphere is 2.5 cm deep: half-way along the hinge.
    X = np.repeat(x[None], 2, axis=0)
    depth0 = float(np.max(ground._depths(X[:, : env.unwrapped.model.nq], jacobians=False)[0]))
    U = np.zeros((1, dyn.nu))
    np.testing.assert_array_equal(ground.value(X, U), 0.0)  # the reset pose sits above the allowance
    X[:, 1] -= 0.025 - depth0
    total = cost.value(X, U)
    np.testing.assert_allclose(total, motion.value(X, U) + ground.value(X, U), rtol=1e-12)
    assert ground.value(X, U)[0] >= 10.0 * 0.5**2 - 1e-9  # at least one sphere half-way along: 10 * 0.5^2
