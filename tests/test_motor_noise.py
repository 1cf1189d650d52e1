"""The thesis models' motor noise reaches the GPS classes' sample rollouts, and nothing else of the dynamics."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import sb3_gps  # noqa: F401  (registers the thesis models)
from sb3_gps.algos import ConstrainedGPS
from sb3_gps.dynamics import MujocoDynamics
from sb3_gps.trajopt.controller import LinearGaussianController

THESIS = "sb3_gps/ThesisSwimmer-v0"
STOCK = "Swimmer-v5"
T = 5


class _OpenLoop:
    """A feedback policy that ignores the state: fixed commanded actions ``U[n, T, nu]``."""

    def __init__(self, U: np.ndarray) -> None:
        self.U = U
        self.horizon = U.shape[1]

    def act(self, t: int, X_t: np.ndarray, noise_t: np.ndarray | None) -> np.ndarray:
        return self.U[: X_t.shape[0], t]


def test_dynamics_reads_the_env_noise_and_stock_envs_have_none() -> None:
    env = gym.make(THESIS)
    dyn = MujocoDynamics.from_env(env, n_threads=1)
    assert dyn.motor_noise_std is not None
    np.testing.assert_array_equal(dyn.motor_noise_std, env.unwrapped.motor.std)  # type: ignore[attr-defined]
    assert MujocoDynamics.from_env(STOCK, n_threads=1).motor_noise_std is None
    off = MujocoDynamics.from_env(gym.make(THESIS, motor_noise=0.0), n_threads=1)
    assert off.motor_noise_std is None
    rng = np.random.default_rng(0)
    assert off.draw_motor_noise(rng, 3, T) is None
    assert rng.bit_generator.state == np.random.default_rng(0).bit_generator.state  # nothing drawn


def test_motor_noise_is_applied_but_the_commanded_actions_are_returned() -> None:
    dyn = MujocoDynamics.from_env(THESIS, n_threads=1)
    gen = np.random.default_rng(1)
    n = 3
    x0 = np.stack([dyn.initial_state(seed=s) for s in range(n)])
    U = 0.3 * gen.standard_normal((n, T, dyn.nu))
    motor = dyn.draw_motor_noise(gen, n, T)
    assert motor is not None and motor.shape == (n, T, dyn.nu)
    # Empirical std of many draws matches the env's setting.
    big = dyn.draw_motor_noise(gen, 4000, 1)
    assert big is not None
    np.testing.assert_allclose(big.std(axis=(0, 1)), dyn.motor_noise_std, rtol=0.05)
    X, U_out = dyn.rollout_feedback(x0, _OpenLoop(U), motor_noise=motor)
    np.testing.assert_array_equal(U_out, U)
    # Independent check: the noise-free open-loop simulation of the applied (commanded + noise) actions.
    np.testing.assert_allclose(X, dyn.rollout(x0, U + motor), rtol=0, atol=1e-12)
    assert not np.allclose(X, dyn.rollout(x0, U))
    # Without motor noise the closed-loop rollout is the deterministic model (FD, line searches, MPC use it).
    X0, _ = dyn.rollout_feedback(x0, _OpenLoop(U))
    np.testing.assert_allclose(X0, dyn.rollout(x0, U), rtol=0, atol=1e-12)


def test_env_step_and_dynamics_agree_given_the_same_noise() -> None:
    env = gym.make(THESIS)
    dyn = MujocoDynamics.from_env(gym.make(THESIS), n_threads=1)
    env.reset(seed=4)
    x = dyn.initial_state(seed=4)
    a = np.full(dyn.nu, 0.2)
    X_env = [x]
    noise = []
    for _ in range(T):
        env.step(a)
        noise.append(env.unwrapped.last_motor_noise.copy())  # type: ignore[attr-defined]
        uw = env.unwrapped
        X_env.append(np.concatenate([uw.data.qpos, uw.data.qvel]))  # type: ignore[attr-defined]
    X, _ = dyn.rollout_feedback(x, _OpenLoop(np.broadcast_to(a, (1, T, dyn.nu))), motor_noise=np.array(noise)[None])
    np.testing.assert_allclose(X, np.array(X_env), atol=1e-10)


def test_gps_sample_rollouts_see_seeded_motor_noise() -> None:
    kw = {"horizon": T, "n_conditions": 1, "n_threads": 1}
    noisy = ConstrainedGPS("MlpPolicy", THESIS, seed=3, **kw)
    # The policy's mean from one state twice: motor noise makes the two rollouts differ ...
    X, U = noisy._policy_rollouts(noisy.conditions, 2, deterministic=True)
    # The same state, the same commanded action, up to the last bit: two rows of one batched forward pass can
    # round differently (seen with torch's AVX-512 kernels; ATEN_CPU_CAPABILITY=default makes them equal).
    np.testing.assert_allclose(U[0, 0, 0], U[0, 1, 0], rtol=0.0, atol=1e-12)
    assert not np.allclose(X[0, 0], X[0, 1])
    # ... and a model with the same seed reproduces them exactly (the noise comes from the run's generator).
    again = ConstrainedGPS("MlpPolicy", THESIS, seed=3, **kw)
    again.policy.load_state_dict(noisy.policy.state_dict())
    X2, _ = again._policy_rollouts(again.conditions, 2, deterministic=True)
    np.testing.assert_array_equal(X, X2)
    # Stock env: no motor noise, the mean's rollouts coincide.
    stock = ConstrainedGPS("MlpPolicy", STOCK, seed=3, **kw)
    Xs, _ = stock._policy_rollouts(stock.conditions, 2, deterministic=True)
    np.testing.assert_allclose(Xs[0, 0], Xs[0, 1], rtol=0.0, atol=1e-9)  # last-bit differences, as above


def test_distribution_matching_marginals_include_the_motor_noise() -> None:
    """With ``marginals_with_motor_noise`` the training-state marginals carry the thesis'
    ``F_t = B_t diag(sigma_m^2) B_t^T`` on a noisy model (an independent recursion of §5.3.2's formula) and none
    on a stock env; without it (the default) none on either."""
    kw = {"horizon": T, "n_conditions": 1, "n_threads": 1}
    rng = np.random.default_rng(4)
    for env_id, with_noise in ((THESIS, True), (STOCK, True), (THESIS, False)):
        model = ConstrainedGPS("MlpPolicy", env_id, seed=3, marginals_with_motor_noise=with_noise, **kw)
        dyn = model._dyn()
        nx, ndx, nu = dyn.nx, dyn.ndx, dyn.nu
        X = np.broadcast_to(model.conditions[0], (T + 1, nx)).copy()
        K = 0.3 * rng.normal(size=(T, nu, ndx))
        cov = np.stack([np.diag(rng.uniform(0.01, 0.05, nu)) for _ in range(T)])
        q = LinearGaussianController.from_covariance(X, np.zeros((T, nu)), K, None, cov, dyn.state_diff)
        A = np.eye(ndx) + 0.05 * rng.normal(size=(T, ndx, ndx))
        B = 0.2 * rng.normal(size=(T, ndx, nu))
        var = np.zeros(nu) if dyn.motor_noise_std is None or not with_noise else dyn.motor_noise_std**2
        S = np.zeros((ndx, ndx))
        expected = [S]
        for t in range(T):
            closed = A[t] + B[t] @ K[t]
            S = closed @ S @ closed.T + B[t] @ (cov[t] + np.diag(var)) @ B[t].T
            expected.append(S)
        np.testing.assert_allclose(model._state_marginal(q, A, B), np.array(expected), rtol=1e-10, atol=1e-14)
        assert (dyn.motor_noise_std is not None) == (env_id == THESIS)
