"""StockRewardCost: minus the stock v5 envs' own reward, its derivatives, barriers and errors; the GPS defaults."""

from __future__ import annotations

import pickle
from functools import cache

import gymnasium as gym
import numpy as np
import pytest

import sb3_gps
from sb3_gps.callbacks import StopTrainingOnIterations
from sb3_gps.costs import STOCK_ENVS, LocomotionCost, StockRewardCost, default_cost, stock_env_family
from sb3_gps.dynamics.mujoco import MujocoDynamics
from sb3_gps.trajopt.teacher import TeacherSettings

ENV_IDS = [f"{name}-v5" for name in STOCK_ENVS]


@cache
def dynamics(env_id: str) -> MujocoDynamics:
    return MujocoDynamics.from_env(env_id, n_threads=1)


def env_trajectory(env: gym.Env, T: int, seed: int, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random-action trajectory of ``env`` and ``env.step``'s rewards.

    Before each step the env's state is set to ``x_t`` (``set_state`` refreshes the kinematics) and its solver
    warmstart zeroed, so each reward is that of the transition from ``x_t`` alone, which is what the cost
    models (see the module docstring of :mod:`sb3_gps.costs.stock`).
    """
    base = env.unwrapped
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    nq, nv = base.model.nq, base.model.nv
    low, high = env.action_space.low, env.action_space.high
    U = scale * rng.uniform(low, high, (T, base.model.nu))
    X = np.empty((T + 1, nq + nv + base.model.na))
    R = np.empty(T)
    X[0] = np.concatenate([base.data.qpos, base.data.qvel, base.data.act])
    for t in range(T):
        base.set_state(X[t, :nq], X[t, nq : nq + nv])
        base.data.qacc_warmstart[:] = 0.0
        _, R[t], _, _, _ = env.step(U[t])
        X[t + 1] = np.concatenate([base.data.qpos, base.data.qvel, base.data.act])
    return X, U, R


# ------------------------------------------------------------------------------------------- values
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_value_is_minus_the_env_reward(env_id: str) -> None:
    env = gym.make(env_id)
    cost = StockRewardCost.for_env(env, n_threads=1)
    for seed in (0, 1):
        X, U, R = env_trajectory(env, 25, seed)
        np.testing.assert_allclose(cost.reward(X, U), R, rtol=0.0, atol=1e-6)
        barrier = cost.value(X, U)[:-1] + R
        assert np.all(barrier >= -1e-6)
    # Without barriers the value is exactly minus the reward; the final state costs nothing.
    plain = StockRewardCost.for_env(env, n_threads=1, barrier_weight=0.0)
    v = plain.value(X, U)
    np.testing.assert_allclose(v[:-1], -R, rtol=0.0, atol=1e-6)
    assert v[-1] == 0.0
    # Batched: leading dims broadcast, each trajectory as if alone.
    XB = np.stack([X, X])
    UB = np.stack([U, 0.5 * U])
    vb = cost.value(XB, UB)
    np.testing.assert_allclose(vb[0], cost.value(X, U), atol=1e-12)
    np.testing.assert_allclose(vb[1], cost.value(X, 0.5 * U), atol=1e-12)
    env.close()


STALE = ("Ant", "Humanoid", "HumanoidStandup")


@pytest.mark.parametrize("env_id", [e for e in ENV_IDS if e.split("-")[0] not in STALE])
def test_value_matches_a_plain_env_rollout(env_id: str) -> None:
    """Without resetting the state before each step: the same rewards, as these envs' rewards read nothing
    stale. (Ant and Humanoid read the position before the step from the kinematics that the previous
    ``env.step`` left, a substep old; HumanoidStandup's contact forces differ by the carried solver warmstart,
    about 1e-6.)"""
    env = gym.make(env_id)
    cost = StockRewardCost(env, n_threads=1)
    base = env.unwrapped
    env.reset(seed=5)
    rng = np.random.default_rng(5)
    T = 30
    U = rng.uniform(env.action_space.low, env.action_space.high, (T, cost.nu))
    X = np.empty((T + 1, cost.nx))
    R = np.empty(T)
    X[0] = np.concatenate([base.data.qpos, base.data.qvel, base.data.act])
    for t in range(T):
        _, R[t], _, _, _ = env.step(U[t])
        X[t + 1] = np.concatenate([base.data.qpos, base.data.qvel, base.data.act])
    np.testing.assert_allclose(cost.reward(X, U), R, rtol=0.0, atol=1e-6)
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gradients_match_central_differences_of_the_value(env_id: str) -> None:
    dyn = dynamics(env_id)
    cost = StockRewardCost(dyn.env, n_threads=1, fd_centered=True)
    rng = np.random.default_rng(3)
    T = 4
    U = 0.3 * rng.uniform(dyn.env.action_space.low, dyn.env.action_space.high, (T, dyn.nu))
    X = dyn.rollout(dyn.initial_state(seed=3), U)
    D = cost.evaluate(X, U)
    np.testing.assert_allclose(D.l, cost.value(X, U), atol=1e-12)
    h = cost.fd_eps
    gx = np.empty((T + 1, dyn.ndx))
    for i in range(dyn.ndx):
        e = np.zeros(dyn.ndx)
        e[i] = h
        gx[:, i] = (cost.value(dyn.state_add(X, e), U) - cost.value(dyn.state_add(X, -e), U)) / (2 * h)
    gu = np.empty((T, dyn.nu))
    for j in range(dyn.nu):
        e = np.zeros(dyn.nu)
        e[j] = h
        gu[:, j] = (cost.value(X, U + e)[:T] - cost.value(X, U - e)[:T]) / (2 * h)
    scale = max(1.0, np.abs(gx).max(), np.abs(gu).max())
    np.testing.assert_allclose(D.lx, gx, rtol=0.0, atol=1e-3 * scale)
    np.testing.assert_allclose(D.lu, gu, rtol=0.0, atol=1e-3 * scale)
    # Gauss-Newton Hessians: symmetric positive semi-definite.
    H = np.block([[D.lxx[:T], np.swapaxes(D.lux, 1, 2)], [D.lux, D.luu]])
    np.testing.assert_allclose(H, np.swapaxes(H, 1, 2), atol=1e-9 * max(1.0, np.abs(H).max()))
    assert np.linalg.eigvalsh(H).min() >= -1e-8 * max(1.0, np.abs(H).max())


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_reward_function_derivatives_are_exact(env_id: str) -> None:
    """``rho(z)``'s gradient and Hessian (what the Gauss-Newton terms are built from) against FD of ``rho``."""
    dyn = dynamics(env_id)
    cost = StockRewardCost(dyn.env, n_threads=1)
    rng = np.random.default_rng(4)
    U = 0.3 * rng.uniform(dyn.env.action_space.low, dyn.env.action_space.high, (3, dyn.nu))
    X = dyn.rollout(dyn.initial_state(seed=4), U)
    Z = cost._readouts(X[:3], U)
    _, G, H = cost._rho(Z, derivatives=True)
    assert G is not None and H is not None
    h = 1e-6
    for k in range(Z.shape[1]):
        e = np.zeros(Z.shape[1])
        e[k] = h
        rp, gp, _ = cost._rho(Z + e, derivatives=True)
        rm, gm, _ = cost._rho(Z - e, derivatives=True)
        assert gp is not None and gm is not None
        if np.allclose(rp - rm, 2 * h * G[:, k], atol=1e-6):
            np.testing.assert_allclose((gp - gm) / (2 * h), H[:, :, k], atol=1e-5)
        else:  # an alive/healthy indicator: counted in the value only
            np.testing.assert_array_equal(G[:, k], 0.0)


def test_barriers_follow_the_health_ranges() -> None:
    cost = StockRewardCost("Hopper-v5", n_threads=1, barrier_weight=7.0)
    x = np.concatenate([dynamics("Hopper-v5").nominal_initial_state()])
    z, angle = cost.health.z_qpos_index, cost.health.angle_qpos_index
    assert (z, angle) == (1, 2)
    X = np.stack([x] * 4)
    X[1, angle] = 0.2  # at the angle bound
    X[2, z] = 0.7  # at the height bound
    X[3, angle] = 0.05  # inside, but within the margin (0.1) of neither bound
    b = cost._barrier(X)
    np.testing.assert_allclose(b, [0.0, 7.0, 7.0, 0.0], atol=1e-12)
    # The final state's terms are the barrier alone, with exact derivatives.
    U = np.zeros((1, cost.nu))
    XT = np.stack([x, x])
    XT[1, angle] = 0.17
    D = cost.evaluate(XT, U)
    assert D.l[1] == pytest.approx(7.0 * (0.07 / 0.1) ** 2)
    assert D.lx[1, angle] == pytest.approx(2 * 7.0 * 0.07 / 0.1**2)
    assert D.lxx[1, angle, angle] == pytest.approx(2 * 7.0 / 0.1**2)
    assert StockRewardCost("HalfCheetah-v5", n_threads=1).barriers == ()
    pendulum = StockRewardCost("InvertedPendulum-v5", n_threads=1)
    assert [(b.x_index, b.lower, b.upper) for b in pendulum.barriers] == [(1, -0.2, 0.2)]


def test_control_regularization_adds_a_control_term() -> None:
    dyn = dynamics("InvertedDoublePendulum-v5")
    plain = StockRewardCost(dyn.env, n_threads=1)
    reg = StockRewardCost(dyn.env, n_threads=1, control_regularization=0.01)
    U = np.full((4, 1), 0.5)
    X = dyn.rollout(dyn.initial_state(seed=0), U)
    np.testing.assert_allclose(reg.value(X, U)[:4] - plain.value(X, U)[:4], 0.01 * 0.25, atol=1e-12)
    Dp, Dr = plain.evaluate(X, U), reg.evaluate(X, U)
    np.testing.assert_allclose(Dr.luu - Dp.luu, 0.02, atol=1e-12)
    np.testing.assert_allclose(Dr.lu - Dp.lu, 0.02 * U, atol=1e-12)


def test_non_default_reward_weights_are_read_from_the_env() -> None:
    env = gym.make("HalfCheetah-v5", forward_reward_weight=2.0, ctrl_cost_weight=0.5)
    cost = StockRewardCost(env, n_threads=1)
    X, U, R = env_trajectory(env, 10, 0)
    np.testing.assert_allclose(cost.reward(X, U), R, atol=1e-6)
    env.close()


def test_pickles_without_its_simulation_data() -> None:
    cost = StockRewardCost("Reacher-v5", n_threads=2)
    dyn = dynamics("Reacher-v5")
    U = np.full((5, 2), 0.1)
    X = dyn.rollout(dyn.initial_state(seed=0), U)
    before = cost.value(X, U)
    copy = pickle.loads(pickle.dumps(cost))
    np.testing.assert_array_equal(copy.value(X, U), before)
    assert "Reacher" in repr(copy)


# ------------------------------------------------------------------------------------------- errors
def test_clear_errors() -> None:
    with pytest.raises(TypeError, match="not|MuJoCo"):
        StockRewardCost("CartPole-v1")
    with pytest.raises(ValueError, match="unknown model"):
        StockRewardCost("sb3_gps/ThesisHopper-v0")
    with pytest.raises(TypeError, match="env id or a gymnasium.Env"):
        StockRewardCost(3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="barrier_weight"):
        StockRewardCost("Hopper-v5", barrier_weight=-1.0)
    with pytest.raises(ValueError, match="barrier_margin"):
        StockRewardCost("Hopper-v5", barrier_margin=0.0)
    with pytest.raises(ValueError, match="control_regularization"):
        StockRewardCost("Hopper-v5", control_regularization=-1.0)
    with pytest.raises(ValueError, match="fd_eps"):
        StockRewardCost("Hopper-v5", fd_eps=0.0)
    cost = StockRewardCost("Hopper-v5", n_threads=1)
    with pytest.raises(ValueError, match="nx"):
        cost.value(np.zeros((3, 5)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="one more time step"):
        cost.value(np.zeros((3, cost.nx)), np.zeros((3, 3)))
    assert stock_env_family(gym.make("Pusher-v5")) == "Pusher"
    assert stock_env_family(gym.make("sb3_gps/ThesisHopper-v0")) is None


# ------------------------------------------------------------------------------------------- GPS defaults
LOCOMOTION = {"HalfCheetah", "Hopper", "Humanoid", "Swimmer", "Walker2d"}


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gps_default_cost(env_id: str) -> None:
    model = sb3_gps.ConstrainedGPS("MlpPolicy", env_id, horizon=5, n_conditions=1, n_threads=1)
    expected = LocomotionCost if env_id.split("-")[0] in LOCOMOTION else StockRewardCost
    assert type(model.cost) is expected


def test_default_cost() -> None:
    assert isinstance(default_cost("Reacher-v5", n_threads=1), StockRewardCost)
    assert isinstance(default_cost("Hopper-v5"), LocomotionCost)
    assert isinstance(default_cost("Hopper-v5", "stock", n_threads=1), StockRewardCost)
    assert isinstance(default_cost(gym.make("sb3_gps/ThesisHopper-v0")), LocomotionCost)
    with pytest.raises(ValueError, match="one of"):
        default_cost("Hopper-v5", "reward")
    with pytest.raises(TypeError, match="not a Gymnasium MuJoCo env"):
        default_cost("CartPole-v1")
    with pytest.raises(ValueError, match="unrecognized model"):
        default_cost("Pusher-v5", "locomotion")


def test_gps_explicit_cost_choice() -> None:
    hopper = sb3_gps.ISGPS("MlpPolicy", "Hopper-v5", horizon=5, n_conditions=1, n_threads=1, cost="stock")
    assert isinstance(hopper.cost, StockRewardCost)
    reacher = sb3_gps.ISGPS("MlpPolicy", "Reacher-v5", horizon=5, n_conditions=1, n_threads=1, cost="stock")
    assert isinstance(reacher.cost, StockRewardCost)
    walker = sb3_gps.VariationalGPS("MlpPolicy", "Walker2d-v5", horizon=5, n_conditions=1, cost="locomotion")
    assert isinstance(walker.cost, LocomotionCost)
    with pytest.raises(ValueError, match="unrecognized model"):
        sb3_gps.ConstrainedGPS("MlpPolicy", "Reacher-v5", horizon=5, n_conditions=1, cost="locomotion")
    with pytest.raises(ValueError, match="one of"):
        sb3_gps.ConstrainedGPS("MlpPolicy", "Reacher-v5", horizon=5, cost="reward")


# One algorithm per env, each used two or three times: MPCGuidedGPS (a 10-step teacher) where the physics is
# dearest, the planner-started classes elsewhere. HumanoidStandup starts from a demonstration: planning it
# (MPC's 80-step windows, whatever the horizon) takes about 3 minutes on 2 cores.
LEARN_CASES = [
    ("Ant-v5", "MPCGuidedGPS"),
    ("HalfCheetah-v5", "ISGPS"),
    ("Hopper-v5", "VariationalGPS"),
    ("Humanoid-v5", "MPCGuidedGPS"),
    ("HumanoidStandup-v5", "ISGPS"),
    ("InvertedDoublePendulum-v5", "VariationalGPS"),
    ("InvertedPendulum-v5", "VariationalGPS"),
    ("Pusher-v5", "MPCGuidedGPS"),
    ("Reacher-v5", "ConstrainedGPS"),
    ("Swimmer-v5", "ConstrainedGPS"),
    ("Walker2d-v5", "ISGPS"),
]
SLOW = {"Ant-v5", "HalfCheetah-v5", "Hopper-v5", "Humanoid-v5", "Swimmer-v5", "Walker2d-v5"}


@pytest.mark.parametrize(
    ("env_id", "algo"),
    [pytest.param(e, a, marks=[pytest.mark.slow] if e in SLOW else []) for e, a in LEARN_CASES],
)
def test_gps_learns_with_the_default_cost(env_id: str, algo: str) -> None:
    """Two iterations at tiny settings with the default cost (no ``cost=``)."""
    kwargs: dict[str, object] = {}
    if algo == "MPCGuidedGPS":
        kwargs["teacher_settings"] = TeacherSettings(
            horizon=10, iterations_per_replan=1, replan_every=1, initial_iterations=5
        )
    if env_id == "HumanoidStandup-v5":
        dyn = dynamics(env_id)
        U = np.zeros((10, dyn.nu))
        kwargs["demonstrations"] = [(dyn.rollout(dyn.initial_state(seed=0), U), U)]
        kwargs["initial_refine_iterations"] = 2
    model = getattr(sb3_gps, algo)(
        "MlpPolicy",
        env_id,
        horizon=10,
        n_conditions=1,
        n_threads=1,
        seed=0,
        policy_kwargs={"net_arch": [8]},
        policy_fit_iterations=5,
        **kwargs,
    )
    assert isinstance(model.cost, LocomotionCost if env_id.split("-")[0] in LOCOMOTION else StockRewardCost)
    model.learn(10**6, callback=StopTrainingOnIterations(2))
    assert model.iteration == 2
    assert model.num_timesteps > 0
    obs = model.env.reset()
    action, _ = model.predict(obs, deterministic=True)
    assert np.all(np.isfinite(action))


def test_a_saved_model_keeps_its_stock_cost(tmp_path) -> None:
    model = sb3_gps.ConstrainedGPS(
        "MlpPolicy", "Reacher-v5", horizon=10, n_conditions=1, n_threads=1, seed=0, policy_kwargs={"net_arch": [8]}
    )
    model.learn(10**6, callback=StopTrainingOnIterations(1))
    model.save(tmp_path / "reacher")
    loaded = sb3_gps.ConstrainedGPS.load(tmp_path / "reacher", env=gym.make("Reacher-v5"))
    assert isinstance(loaded.cost, StockRewardCost)
    X, U = model.controllers[0].X_ref, model.controllers[0].U_ref
    np.testing.assert_array_equal(loaded.cost.value(X, U), model.cost.value(X, U))


@pytest.mark.parametrize("centered", [False, True])
def test_control_derivatives_at_a_bound_come_from_inside_the_box(centered: bool) -> None:
    # MuJoCo clamps a control at its bound: u + eps there reads nothing, so the cost differences, as
    # MujocoDynamics.linearize, step into the box and give the one-sided gradient from inside it.
    dyn = dynamics("Reacher-v5")
    cost = StockRewardCost(dyn.env, n_threads=1, fd_centered=centered)
    lo, hi = dyn.control_bounds
    U = np.array([[hi[0], lo[1]], [lo[0], hi[1]]])
    X = dyn.rollout(dyn.initial_state(seed=2), U)
    D = cost.evaluate(X, U)
    h = 1e-6
    inward = np.where(U >= hi, -1.0, 1.0)
    gu = np.empty((2, dyn.nu))
    for j in range(dyn.nu):
        e = np.zeros((2, dyn.nu))
        e[:, j] = h * inward[:, j]
        gu[:, j] = (cost.value(X, U + e)[:2] - cost.value(X, U)[:2]) / (h * inward[:, j])
    reward_part = gu - 2.0 * cost.control_weight * U  # the part the read-outs carry, zero if clamped away
    assert np.abs(reward_part).min() > 1e-3
    np.testing.assert_allclose(D.lu, gu, rtol=0.0, atol=1e-4)


def test_extra_barriers_and_their_errors() -> None:
    plain = StockRewardCost("InvertedPendulum-v5", n_threads=1)
    cost = StockRewardCost("InvertedPendulum-v5", n_threads=1, extra_barriers=[(0, -1.0, 1.0, 0.5)])
    assert [(b.x_index, b.lower, b.upper, b.margin) for b in cost.barriers][1:] == [(0, -1.0, 1.0, 0.5)]
    X = np.zeros((3, 4))
    X[1, 0], X[2, 0] = 0.7, -1.0
    np.testing.assert_allclose(cost._barrier(X) - plain._barrier(X), [0.0, 10.0 * 0.4**2, 10.0], atol=1e-12)
    assert StockRewardCost("InvertedPendulum-v5", barrier_weight=0.0, extra_barriers=[(0, -1, 1, 1)]).barriers == ()
    for bad in [(9, -1.0, 1.0, 0.5), (0, 1.0, -1.0, 0.5), (0, -1.0, 1.0, 0.0)]:
        with pytest.raises(ValueError, match="extra_barriers"):
            StockRewardCost("InvertedPendulum-v5", extra_barriers=[bad])


def test_default_cost_of_the_inverted_pendulum() -> None:
    # Its alive bonus is flat inside the healthy range: the GPS default adds a barrier from upright on, one
    # on the cart's rail and a control term (default_cost's docstring has the measurements). The class'
    # own default is untouched (test_barriers_follow_the_health_ranges), and so is every other env's.
    cost = default_cost("InvertedPendulum-v5", n_threads=1)
    assert isinstance(cost, StockRewardCost)
    assert [(b.x_index, b.lower, b.upper, b.margin) for b in cost.barriers] == [(1, -0.2, 0.2, 0.2), (0, -1, 1, 1)]
    assert cost.control_regularization == 0.1
    env = gym.make("InvertedPendulum-v5")
    X, U, R = env_trajectory(env, 10, seed=0)
    np.testing.assert_allclose(cost.reward(X, U), R, rtol=0.0, atol=1e-6)
    expected = -R + 250.0 * X[:10, 1] ** 2 + 10.0 * X[:10, 0] ** 2 + 0.1 * U[:, 0] ** 2
    np.testing.assert_allclose(cost.value(X, U)[:10], expected, rtol=0.0, atol=1e-9)
    env.close()


def test_default_cost_of_the_double_pendulum() -> None:
    # Its reward has no barrier and nothing on the cart's rail: the GPS default adds the rail's, as x^2.
    cost = default_cost("InvertedDoublePendulum-v5", n_threads=1)
    assert isinstance(cost, StockRewardCost) and cost.control_regularization == 0.0
    assert [(b.x_index, b.lower, b.upper, b.margin) for b in cost.barriers] == [(0, -1, 1, 1)]
    env = gym.make("InvertedDoublePendulum-v5")
    X, U, R = env_trajectory(env, 10, seed=0)
    np.testing.assert_allclose(cost.reward(X, U), R, rtol=0.0, atol=1e-6)
    np.testing.assert_allclose(cost.value(X, U)[:10], -R + X[:10, 0] ** 2, rtol=0.0, atol=1e-9)
    env.close()
    plain = StockRewardCost("InvertedDoublePendulum-v5", n_threads=1)
    assert plain.barriers == ()
