"""MujocoDynamics reproduces env.step exactly and its Jacobians equal naive finite differences."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from sb3_gps.dynamics.mujoco import MujocoDynamics


def _env_trajectory(env_id: str, T: int, seed: int = 0, scale: float = 1.5):
    """Roll the real env with random (partly out-of-range) actions and record states and warmstarts."""
    env = gym.make(env_id)
    env.reset(seed=seed)
    d = env.unwrapped.data
    rng = np.random.default_rng(seed)
    X = [np.concatenate([d.qpos, d.qvel, d.act])]
    W = [d.qacc_warmstart.copy()]
    U = []
    for _ in range(T):
        u = rng.uniform(-scale, scale, env.action_space.shape)
        env.step(u)
        U.append(u)
        X.append(np.concatenate([d.qpos, d.qvel, d.act]))
        W.append(d.qacc_warmstart.copy())
    return env, np.array(X), np.array(U), np.array(W)


@pytest.fixture(scope="module")
def hopper():
    dyn = MujocoDynamics.from_env("Hopper-v5", n_threads=2)
    yield dyn
    dyn.close()


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Walker2d-v5", "Swimmer-v5"])
def test_step_and_rollout_equal_env_step_bitwise(env_id):
    env, X, U, W = _env_trajectory(env_id, T=80)
    dyn = MujocoDynamics.from_env(gym.make(env_id), n_threads=2)
    # One step at a time, continuing the env's warmstart.
    for t in range(len(U)):
        x_next, w_next = dyn.step_with_warmstart(X[t], U[t], W[t])
        np.testing.assert_array_equal(x_next, X[t + 1])
        np.testing.assert_array_equal(w_next, W[t + 1])
    # Batched over time, same thing.
    Xb, Wb = dyn.step_with_warmstart(X[:-1], U, W[:-1])
    np.testing.assert_array_equal(Xb, X[1:])
    # The first step after reset has a zero warmstart, which is what plain `step` uses.
    np.testing.assert_array_equal(dyn.step(X[0], U[0]), X[1])
    # Open-loop rollout carries the warmstart exactly like the env's persistent MjData.
    Xr, Wr = dyn.rollout(X[0], U, return_warmstart=True)
    np.testing.assert_array_equal(Xr, X)
    np.testing.assert_array_equal(Wr, W)
    dyn.close()


def test_rollout_feedback_matches_env(hopper):
    env, X, U, W = _env_trajectory("Hopper-v5", T=40, seed=3)

    class Replay:
        horizon = len(U)

        def act(self, t, x, noise=None):
            return np.broadcast_to(U[t], x.shape[:-1] + U[t].shape)

    Xf, Uf = hopper.rollout_feedback(X[0], Replay())
    np.testing.assert_array_equal(Xf, X)
    np.testing.assert_array_equal(Uf, U)
    # A batch of identical initial states gives identical trajectories.
    Xb, _ = hopper.rollout_feedback(np.stack([X[0]] * 5), Replay())
    np.testing.assert_array_equal(Xb, np.broadcast_to(X, (5,) + X.shape))


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_rollout_feedback_per_trajectory_policies_equal_single_rollouts(hopper, n):
    """Worker threads run blocks of rows over the whole horizon; every row must equal its own rollout."""
    _, X, U, _ = _env_trajectory("Hopper-v5", T=30, seed=4)
    rng = np.random.default_rng(n)
    gains = rng.normal(scale=0.05, size=(n, hopper.nu, hopper.nx))

    class Gain:
        horizon = len(U)

        def __init__(self, G):
            self.G = G

        def act(self, t, x, noise=None):
            return U[t] + (x - X[t]) @ self.G.T + (0.0 if noise is None else 0.1 * noise)

    x0s = X[0] + rng.normal(scale=0.01, size=(n, hopper.nx))
    noise = rng.normal(size=(n, len(U), hopper.nu))
    Xp, Up = hopper.rollout_feedback(x0s, [Gain(G) for G in gains], noise)
    for i in range(n):
        Xi, Ui = hopper.rollout_feedback(x0s[i], Gain(gains[i]), noise[i])
        np.testing.assert_array_equal(Xp[i], Xi)
        np.testing.assert_array_equal(Up[i], Ui)
    # One shared row-independent policy over the batch: blocks of rows give the same as one by one (up to
    # BLAS rounding: the policy's matmul over 2 rows and over 1 row may round differently).
    Xs, _ = hopper.rollout_feedback(x0s, Gain(gains[0]), noise)
    for i in range(n):
        Xi = hopper.rollout_feedback(x0s[i], Gain(gains[0]), noise[i])[0]
        np.testing.assert_allclose(Xs[i], Xi, rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="one policy per trajectory"):
        hopper.rollout_feedback(x0s[0], [Gain(G) for G in gains])


def _naive_jacobians(dyn: MujocoDynamics, x, u, w, eps, centered):
    """One perturbation at a time through MuJoCo's own mj_integratePos / mj_differentiatePos."""
    m = dyn.model
    nq, nv = dyn.nq, dyn.nv

    def nxt(xp, up):
        return dyn.step_with_warmstart(xp, up, w)[0]

    def perturb_state(i, s):
        q = x[:nq].copy()
        v = x[nq : nq + nv].copy()
        a = x[nq + nv :].copy()
        if i < nv:
            dq = np.zeros(nv)
            dq[i] = s * eps
            mujoco.mj_integratePos(m, q, dq, 1.0)
        elif i < 2 * nv:
            v[i - nv] += s * eps
        else:
            a[i - 2 * nv] += s * eps
        return np.concatenate([q, v, a])

    def diff(x_ref, x1):
        dq = np.zeros(nv)
        mujoco.mj_differentiatePos(m, dq, 1.0, x_ref[:nq], x1[:nq])
        return np.concatenate([dq, x1[nq:] - x_ref[nq:]])

    x0n = nxt(x, u)
    cols = []
    for i in range(dyn.ndx + dyn.nu):
        outs = []
        for s in (1.0, -1.0) if centered else (1.0,):
            if i < dyn.ndx:
                outs.append(diff(x0n, nxt(perturb_state(i, s), u)))
            else:
                up = u.copy()
                up[i - dyn.ndx] += s * eps
                outs.append(diff(x0n, nxt(x, up)))
        cols.append((outs[0] - outs[1]) / (2 * eps) if centered else outs[0] / eps)
    J = np.stack(cols, axis=1)
    return J[:, : dyn.ndx], J[:, dyn.ndx :]


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Walker2d-v5"])
@pytest.mark.parametrize("centered", [False, True])
def test_linearize_equals_naive_fd(env_id, centered):
    env, X, U, W = _env_trajectory(env_id, T=30, seed=1, scale=0.8)
    dyn = MujocoDynamics.from_env(env_id, n_threads=2)
    A, B = dyn.linearize(X, U, eps=1e-6, centered=centered, warmstart=W[:-1])
    assert A.shape == (30, dyn.ndx, dyn.ndx) and B.shape == (30, dyn.ndx, dyn.nu)
    for t in range(0, 30, 3):
        An, Bn = _naive_jacobians(dyn, X[t], U[t], W[t], 1e-6, centered)
        np.testing.assert_allclose(A[t], An, rtol=0, atol=1e-10)
        np.testing.assert_allclose(B[t], Bn, rtol=0, atol=1e-10)
    # The Jacobian is informative, not trivially zero.
    assert np.abs(A).max() > 1.0 and np.abs(B).max() > 1e-3
    dyn.close()


@pytest.mark.slow
def test_humanoid_tangent_jacobians_agree_with_mj_integratepos():
    env, X, U, W = _env_trajectory("Humanoid-v5", T=6, seed=2, scale=0.3)
    dyn = MujocoDynamics.from_env("Humanoid-v5", n_threads=2)
    assert dyn.nx == dyn.nq + dyn.nv and dyn.ndx == 2 * dyn.nv and dyn.nq == dyn.nv + 1
    A, B = dyn.linearize(X, U, eps=1e-6, warmstart=W[:-1])
    for t in (0, 3, 5):
        An, Bn = _naive_jacobians(dyn, X[t], U[t], W[t], 1e-6, False)
        # Our vectorized quaternion arithmetic differs from MuJoCo's in the last bit, and contact
        # dynamics amplify that; agreement to ~1e-9 of the Jacobian's scale shows the same tangent map.
        scale = np.abs(An).max()
        np.testing.assert_allclose(A[t], An, rtol=0, atol=1e-7 * scale)
        np.testing.assert_allclose(B[t], Bn, rtol=0, atol=1e-7 * np.abs(Bn).max())
    dyn.close()


def test_vectorized_tangent_ops_match_mujoco():
    dyn = MujocoDynamics.from_env("Humanoid-v5", n_threads=1)
    m = dyn.model
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = dyn.initial_state(seed=int(rng.integers(1000)))[: dyn.nq]
        v = rng.normal(size=dyn.nv) * rng.choice([1e-6, 1e-2, 1.0])
        q_mj = q.copy()
        mujoco.mj_integratePos(m, q_mj, v, 1.0)
        np.testing.assert_allclose(dyn.layout.integrate(q, v), q_mj, rtol=0, atol=1e-14)
        dq_mj = np.zeros(dyn.nv)
        mujoco.mj_differentiatePos(m, dq_mj, 1.0, q, q_mj)
        np.testing.assert_allclose(dyn.layout.difference(q, q_mj), dq_mj, rtol=0, atol=1e-12)
        np.testing.assert_allclose(dq_mj, v, rtol=0, atol=1e-9)
    dyn.close()


def test_clamped_controls(hopper):
    lo, hi = hopper.control_bounds
    x = hopper.initial_state(seed=0)
    u_out = np.array([3.0, -2.0, 0.5])
    # MuJoCo clamps to ctrlrange, exactly as env.step does.
    np.testing.assert_array_equal(hopper.step(x, u_out), hopper.step(x, np.clip(u_out, lo, hi)))
    X = hopper.rollout(x, np.tile(u_out, (5, 1)))
    _, B = hopper.linearize(X, np.tile(u_out, (5, 1)), centered=True)
    # Saturated actuators have no influence; the free one does.
    assert np.abs(B[:, :, :2]).max() == 0.0
    assert np.abs(B[:, :, 2]).max() > 1e-3


def test_diverged_simulation_gives_nan_not_crash(hopper):
    x = hopper.initial_state(seed=0)
    bad = x.copy()
    bad[3] = np.nan
    out = hopper.step(np.stack([x, bad]), np.zeros((2, 3)))
    assert np.all(np.isfinite(out[0])) and np.all(np.isnan(out[1]))


def test_obs_and_its_jacobian(hopper):
    env = gym.make("Hopper-v5")
    obs0, _ = env.reset(seed=5)
    x = hopper.initial_state(seed=5)
    np.testing.assert_allclose(hopper.obs(x), obs0, rtol=0, atol=1e-12)
    o, J = hopper.obs_jacobian(np.stack([x, x]))
    assert o.shape == (2, 11) and J.shape == (2, 11, hopper.ndx)
    # Hopper observes qpos[1:] and clipped qvel: the Jacobian is a selection matrix.
    expected = np.zeros((11, hopper.ndx))
    expected[np.arange(5), np.arange(1, 6)] = 1.0
    expected[np.arange(5, 11), np.arange(6, 12)] = 1.0
    np.testing.assert_allclose(J[0], expected, atol=1e-8)


def test_initial_state_is_env_reset_distribution(hopper):
    env = gym.make("Hopper-v5")
    env.reset(seed=11)
    d = env.unwrapped.data
    np.testing.assert_array_equal(hopper.initial_state(seed=11), np.concatenate([d.qpos, d.qvel]))
    nominal = hopper.nominal_initial_state()
    np.testing.assert_array_equal(nominal[: hopper.nq], env.unwrapped.init_qpos)


def test_rejects_non_mujoco_and_non_box():
    with pytest.raises(TypeError, match="not a MuJoCo env"):
        MujocoDynamics.from_env("CartPole-v1")

    class DiscreteActions(gym.ActionWrapper):
        def __init__(self, env):
            super().__init__(env)
            self.action_space = gym.spaces.Discrete(3)

        def action(self, action):
            return action

    with pytest.raises(TypeError, match="Box action space"):
        MujocoDynamics.from_env(DiscreteActions(gym.make("Hopper-v5")))
    with pytest.raises(ValueError, match="nx="):
        MujocoDynamics.from_env("Hopper-v5").step(np.zeros(5), np.zeros(3))


def _registered_mujoco_v5_ids() -> list[str]:
    ids = []
    for env_id, spec in gym.registry.items():
        entry = spec.entry_point if isinstance(spec.entry_point, str) else ""
        if entry.startswith("gymnasium.envs.mujoco") and env_id.endswith("-v5"):
            ids.append(env_id)
    return sorted(ids)


@pytest.mark.parametrize("env_id", _registered_mujoco_v5_ids())
def test_every_registered_mujoco_env_is_reproduced(env_id):
    env, X, U, W = _env_trajectory(env_id, T=5, seed=4, scale=0.5)
    dyn = MujocoDynamics.from_env(env_id, n_threads=2)
    np.testing.assert_array_equal(dyn.rollout(X[0], U, warmstart=W[0]), X)
    A, B = dyn.linearize(X, U, warmstart=W[:-1])
    assert A.shape == (5, dyn.ndx, dyn.ndx) and B.shape == (5, dyn.ndx, dyn.nu)
    assert np.all(np.isfinite(A)) and np.all(np.isfinite(B))
    assert dyn.frame_skip == env.unwrapped.frame_skip
    dyn.close()


def test_controls_at_a_bound_are_differenced_into_the_box():
    """A control at its upper bound: u + eps would be clamped (a zero column of B), so the difference steps
    down, into the box; at the lower bound u + eps already does. Centered differences use the inner row."""
    from sb3_gps.dynamics.mujoco import control_fd_directions

    dyn = MujocoDynamics.from_env("InvertedPendulum-v5", n_threads=1)
    lo, hi = dyn.control_bounds
    x = dyn.initial_state(seed=0)
    U = np.array([[hi[0]], [lo[0]], [0.5]])
    X = dyn.rollout(x, U)
    eps = 1e-6
    np.testing.assert_array_equal(control_fd_directions(U, dyn.control_bounds, eps), [[-1.0], [1.0], [1.0]])
    assert control_fd_directions(U, None, eps).tolist() == [[1.0]] * 3

    def one_sided(t: int, s: float) -> np.ndarray:
        return dyn.state_diff(dyn.step(X[t], U[t]), dyn.step(X[t], U[t] + s * eps)) / (s * eps)

    expected = np.stack([one_sided(0, -1.0), one_sided(1, 1.0), one_sided(2, 1.0)])[:, :, None]
    for centered in (False, True):
        _, B = dyn.linearize(X, U, eps=eps, centered=centered)
        assert np.abs(B[:, :, 0]).max(axis=1).min() > 1e-2  # no zero column, at either bound
        np.testing.assert_allclose(B[:2], expected[:2], rtol=0, atol=1e-6)
        if not centered:
            np.testing.assert_allclose(B[2], expected[2], rtol=0, atol=1e-6)
    # Still zero where even the inner perturbation is clamped (a control outside the box by more than eps).
    _, B_out = dyn.linearize(X[:1], U[:1] + 1.0)
    assert np.abs(B_out).max() == 0.0
    dyn.close()


def test_clamped_control_differences_give_the_zero_column_at_the_upper_bound_only():
    """``inward_control_differences=False``: the forward difference as MuJoCo clamps it, zero at the upper bound;
    inside the box and at the lower bound the same B as the default."""
    inward = MujocoDynamics.from_env("InvertedPendulum-v5", n_threads=1)
    clamped = MujocoDynamics.from_env("InvertedPendulum-v5", n_threads=1, inward_control_differences=False)
    lo, hi = inward.control_bounds
    U = np.array([[hi[0]], [lo[0]], [0.5]])
    X = inward.rollout(inward.initial_state(seed=0), U)
    _, B_in = inward.linearize(X, U)
    A_cl, B_cl = clamped.linearize(X, U)
    assert np.abs(B_cl[0]).max() == 0.0 and np.abs(B_in[0]).max() > 1e-2
    np.testing.assert_array_equal(B_cl[1:], B_in[1:])
    np.testing.assert_array_equal(A_cl, inward.linearize(X, U)[0])
    inward.close()
    clamped.close()


def test_the_env_chooses_the_control_difference_unless_the_caller_does():
    """The thesis models declare the clamped difference (their planner settings were tuned under it), the stock
    envs take the inward one, and an explicit argument overrides either; the choice shows in ``B`` at a control
    held at its upper bound."""
    import sb3_gps  # noqa: F401  (registers the thesis models)

    thesis = MujocoDynamics.from_env("sb3_gps/ThesisWalker2d-v0", n_threads=1)
    stock = MujocoDynamics.from_env("Walker2d-v5", n_threads=1)
    thesis_inward = MujocoDynamics.from_env("sb3_gps/ThesisWalker2d-v0", n_threads=1, inward_control_differences=True)
    stock_clamped = MujocoDynamics.from_env("Walker2d-v5", n_threads=1, inward_control_differences=False)
    assert (thesis.inward_control_differences, stock.inward_control_differences) == (False, True)
    assert (thesis_inward.inward_control_differences, stock_clamped.inward_control_differences) == (True, False)
    for clamped, inward in ((thesis, thesis_inward), (stock_clamped, stock)):
        lo, hi = clamped.control_bounds
        U = np.tile(0.5 * (lo + hi), (2, 1))
        U[:, 0] = hi[0]
        X = clamped.rollout(clamped.initial_state(seed=0), U)
        _, B_clamped = clamped.linearize(X, U)
        _, B_inward = inward.linearize(X, U)
        assert np.abs(B_clamped[:, :, 0]).max() == 0.0
        assert np.abs(B_inward[:, :, 0]).max() > 1e-3
        np.testing.assert_array_equal(B_clamped[:, :, 1:], B_inward[:, :, 1:])
    for dyn in (thesis, stock, thesis_inward, stock_clamped):
        dyn.close()


def test_backward_pass_without_control_cost_succeeds_at_a_clamped_control():
    """The failure this direction fixes: with ``l_uu = 0`` a zero column of B leaves ``Q~_uu = l_uu + B^T (V_xx +
    mu I) B`` singular for every ``mu``; with the inner difference the regularized pass succeeds."""
    from sb3_gps.trajopt.backward_pass import backward_pass

    dyn = MujocoDynamics.from_env("InvertedPendulum-v5", n_threads=1)
    lo, hi = dyn.control_bounds
    T = 5
    U = np.full((T, 1), hi[0])
    X = dyn.rollout(dyn.initial_state(seed=0), U)
    A, B = dyn.linearize(X, U)
    ndx = dyn.ndx
    lxx = np.broadcast_to(np.diag([1.0, 10.0, 0.1, 0.1]), (T + 1, ndx, ndx)).copy()
    lx = np.einsum("tij,tj->ti", lxx, X[:, :ndx])
    args = (lx, np.zeros((T, 1)), lxx, np.zeros((T, 1, 1)), np.zeros((T, 1, ndx)))
    kwargs = {"bounds": dyn.control_bounds, "U": U}
    assert backward_pass(A, B, *args, 1.0, **kwargs) is not None
    # With the outward (clamped) difference B would be zero, and no mu would help.
    for mu in (1.0, 1e6):
        assert backward_pass(A, np.zeros_like(B), *args, mu, **kwargs) is None
    dyn.close()
