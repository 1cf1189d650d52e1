"""The thesis' baselines (PolicyGradient, CostWeighted, DAgger, TBDP): their math against independent
computations, save/load with exact resume, bad inputs, and short runs (Swimmer-v5 without planning; Hopper-v5
from the conftest demonstrations where a baseline needs DDP controllers)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from scipy.stats import multivariate_normal
from stable_baselines3.common.callbacks import BaseCallback

from sb3_gps import TBDP, CostWeighted, DAgger, PolicyGradient
from sb3_gps.algos.cost_weighted import cost_weights, weighted_action_std
from sb3_gps.algos.dagger import prefix_weights
from sb3_gps.algos.policy_gradient import gpomdp_advantages, gpomdp_surrogate
from sb3_gps.policies.gaussian_mlp import GaussianMlpPolicy

T_DEMO = 30  # GPS_TEST_HORIZON of conftest.py


def _linear_policy(w: float, b: float, log_std: float) -> GaussianMlpPolicy:
    box = spaces.Box(-np.inf, np.inf, (1,), dtype=np.float64)
    pol = GaussianMlpPolicy(box, box, net_arch=[], dtype=th.float64)
    pol.set_from_numpy(np.array([w, b, log_std]))
    return pol


# ---------------------------------------------------------------------- PolicyGradient
A_LQ, B_LQ, Q_LQ, R_LQ, X0_LQ, T_LQ = 0.9, 0.5, 1.0, 0.3, 1.0, 4


def _exact_lq_cost(theta: th.Tensor) -> th.Tensor:
    """E[sum_t q x_t^2 + r u_t^2] of u = w x + b + sigma eps on x' = a x + beta u, by moment propagation."""
    w, b, s = theta[0], theta[1], theta[2]
    var_u_noise = th.exp(2 * s)
    m, v = th.tensor(X0_LQ, dtype=th.float64), th.tensor(0.0, dtype=th.float64)
    J = th.tensor(0.0, dtype=th.float64)
    for _ in range(T_LQ):
        J = J + Q_LQ * (m**2 + v) + R_LQ * ((w * m + b) ** 2 + w**2 * v + var_u_noise)
        m, v = (A_LQ + B_LQ * w) * m + B_LQ * b, (A_LQ + B_LQ * w) ** 2 * v + B_LQ**2 * var_u_noise
    return J


def _lq_rollouts(theta: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w, b, s = theta
    x = np.full(n, X0_LQ)
    X, U, C = np.zeros((n, T_LQ)), np.zeros((n, T_LQ)), np.zeros((n, T_LQ))
    for t in range(T_LQ):
        u = w * x + b + np.exp(s) * rng.standard_normal(n)
        X[:, t], U[:, t], C[:, t] = x, u, Q_LQ * x**2 + R_LQ * u**2
        x = A_LQ * x + B_LQ * u
    return X[..., None], U[..., None], C


def test_gpomdp_estimate_is_unbiased_for_the_exact_lq_gradient():
    theta = np.array([-0.4, 0.2, np.log(0.3)])
    t = th.tensor(theta, requires_grad=True)
    _exact_lq_cost(t).backward()
    exact = t.grad.numpy()
    pol = _linear_policy(*theta)
    rng = np.random.default_rng(0)
    # Batches of 4 rollouts: a baseline that included the rollout itself would shrink the mean by 1/4.
    n_batch, size = 4000, 4
    X, U, C = _lq_rollouts(theta, n_batch * size, rng)
    estimates = []
    for k in range(n_batch):
        sl = slice(k * size, (k + 1) * size)
        _, g = pol.loss_and_flat_grad(theta, lambda p, sl=sl: gpomdp_surrogate(p, X[sl], U[sl], C[sl]))
        estimates.append(g)
    est = np.array(estimates)
    mean, se = est.mean(axis=0), est.std(axis=0, ddof=1) / np.sqrt(n_batch)
    assert np.all(se < 0.1 * np.abs(exact)), (se, exact)  # precise enough to see a 25 % bias
    np.testing.assert_array_less(np.abs(mean - exact), 4 * se)


def test_gpomdp_surrogate_gradient_equals_the_explicit_score_function_sum():
    theta = np.array([0.7, -0.1, np.log(0.5)])
    pol = _linear_policy(*theta)
    X, U, C = _lq_rollouts(theta, 6, np.random.default_rng(1))
    _, g = pol.loss_and_flat_grad(theta, lambda p: gpomdp_surrogate(p, X, U, C))
    # Independent: the Gaussian score by hand, cost-to-go minus the mean of the other rollouts' cost-to-go.
    x, u = X[..., 0], U[..., 0]
    sig = np.exp(theta[2])
    z = (u - theta[0] * x - theta[1]) / sig
    score = np.stack([z * x / sig, z / sig, z**2 - 1.0], axis=-1)  # [N, T, 3]
    R = np.array([[C[i, t:].sum() for t in range(T_LQ)] for i in range(6)])
    A = np.array([[R[i, t] - np.mean([R[j, t] for j in range(6) if j != i]) for t in range(T_LQ)] for i in range(6)])
    np.testing.assert_allclose(g, np.einsum("ntk,nt->k", score, A) / 6, rtol=1e-10)
    np.testing.assert_allclose(gpomdp_advantages(C), A, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------- CostWeighted
def test_cost_weighted_m_step_is_the_weighted_maximum_likelihood_closed_form():
    model = CostWeighted(
        "MlpPolicy",
        "Swimmer-v5",
        n_conditions=1,
        horizon=20,
        n_rollouts=2,
        policy_fit_iterations=1000,
        policy_kwargs={"net_arch": []},
        n_threads=1,
        seed=0,
    )
    rng = np.random.default_rng(0)
    nobs, nu, M = model.policy.n_obs, model.policy.n_actions, 400
    obs = rng.standard_normal((M, nobs))
    actions = obs @ rng.standard_normal((nobs, nu)) + 0.3 + 0.2 * rng.standard_normal((M, nu))
    w = cost_weights(rng.gamma(2.0, 10.0, M), None)
    model.m_step(obs, actions, w)
    # Weighted least squares of the linear mean, then the weighted residual variance, in closed form.
    phi = np.hstack([obs, np.ones((M, 1))])
    sw = np.sqrt(w)[:, None]
    coef = np.linalg.lstsq(sw * phi, sw * actions, rcond=None)[0]
    mean = phi @ coef
    np.testing.assert_allclose(model.policy.mean_numpy(obs), mean, atol=1e-4)  # L-BFGS tolerance
    std = np.sqrt(np.sum(w[:, None] * (actions - mean) ** 2, axis=0) / w.sum())
    np.testing.assert_allclose(model.policy.action_std(), std, rtol=1e-4)


def test_cost_weights_and_std_floor():
    J = np.array([3.0, 1.0, 2.0, 7.0])
    np.testing.assert_allclose(cost_weights(J, 2.0), np.exp(-(J - 1.0) / 2.0))
    np.testing.assert_allclose(cost_weights(J, None), np.exp(-(J - 1.0) / np.std(J)))
    np.testing.assert_array_equal(cost_weights(np.ones(3), None), np.ones(3))
    np.testing.assert_allclose(weighted_action_std(np.zeros((3, 2)), np.ones(3), np.array([0.1, 0.2])), [0.1, 0.2])


# ---------------------------------------------------------------------- DAgger
@pytest.fixture(scope="module")
def dagger(demos):
    model = DAgger(
        "MlpPolicy",
        "Hopper-v5",
        horizon=T_DEMO,
        demonstrations=demos,
        n_guiding_samples=4,
        n_rollouts=2,
        weighted=True,
        weight_power=0.05,
        policy_fit_iterations=20,
        n_threads=1,
        seed=2,
    )
    model.learn(model.initial_steps + model.steps_per_iteration)
    return model


def test_dagger_labels_are_the_ddp_actions_and_weights_the_powered_prefix_density(dagger):
    model = dagger
    q = model.controllers[0]
    n = model.n_guiding_samples + model.n_rollouts
    assert model.data_obs[0].shape[:2] == (n, T_DEMO)
    # Rebuild the data of condition 0 independently: the rollouts are not stored, so redo the first sample.
    X, U = model._sample(q, model.conditions[0], 3)
    model._add_data(0, X, U)
    labels = model.data_labels[0][-3:]
    K, k, Xr, Ur, cov = q.K, q.k, q.X_ref, q.U_ref, q.cov
    expect = np.stack([[Ur[t] + k[t] + K[t] @ (X[i, t] - Xr[t]) for t in range(T_DEMO)] for i in range(3)])
    np.testing.assert_allclose(labels, expect, rtol=1e-10, atol=1e-12)
    logq = np.array(
        [[multivariate_normal(expect[i, t], cov[t]).logpdf(U[i, t]) for t in range(T_DEMO)] for i in range(3)]
    )
    np.testing.assert_allclose(model.data_log_q[0][-3:], np.cumsum(logq, axis=1), rtol=1e-9)
    lq = model.data_log_q[0]
    w = model.pair_weights(0)
    np.testing.assert_allclose(w, np.exp(0.05 * (lq - lq.max(axis=0))), rtol=1e-12)
    assert np.all(w.max(axis=0) == 1.0) and w.min() < 1.0
    model.weighted = False
    try:
        np.testing.assert_array_equal(model.pair_weights(0), np.ones_like(w))
    finally:
        model.weighted = True
    np.testing.assert_allclose(prefix_weights(np.array([[0.0, -np.inf]]), 1.0), [[1.0, 0.0]])


# ---------------------------------------------------------------------- TBDP
@pytest.fixture(scope="module")
def tbdp(demos):
    model = TBDP("MlpPolicy", "Hopper-v5", horizon=T_DEMO, demonstrations=demos, n_threads=1, seed=0)
    model.learn(model.steps_per_iteration)
    return model


def test_tbdp_returns_the_nearest_controllers_feedback_action(tbdp):
    model, dyn = tbdp, tbdp.dynamics
    table = model.table
    assert table.obs_ref.shape[0] == 2 * T_DEMO
    rng = np.random.default_rng(0)
    for c, t in ((0, 5), (1, 17), (0, 29)):
        q = model.controllers[c]
        x = q.X_ref[t].copy()
        # At the stored state: its own mean action, exactly.
        o = dyn.obs(x)
        np.testing.assert_allclose(model.table.act(o), q.U_ref[t] + q.k[t], rtol=0, atol=1e-12)
        # Nearby (a small joint-space deviation): the nearest point by brute force, and that point's feedback
        # law on the state deviation, which the observation determines for Hopper (all but the x position).
        dx = np.zeros(dyn.ndx)
        dx[2:] = 1e-3 * rng.standard_normal(dyn.ndx - 2)
        x2 = dyn.state_add(x, dx)
        o2 = dyn.obs(x2)
        d = np.sum(((o2 - table.obs_ref) / table.scale) ** 2, axis=1)
        m = int(np.argmin(d))
        cm, tm = divmod(m, T_DEMO)
        qm = model.controllers[cm]
        u_expect = (
            qm.U_ref[tm]
            + qm.k[tm]
            + qm.K[tm] @ dyn.state_diff(qm.X_ref[tm], x2)
            - qm.K[tm][:, 0] * (dyn.state_diff(qm.X_ref[tm], x2)[0])
        )
        np.testing.assert_allclose(model.table.act(o2), u_expect, rtol=1e-5, atol=1e-7)
        a, _ = model.predict(o2.astype(np.float32))
        np.testing.assert_allclose(a, np.clip(model.table.act(o2), -1, 1), atol=1e-5)


def test_tbdp_save_load_predicts_the_same_with_and_without_env(tbdp, tmp_path):
    o = tbdp.dynamics.obs(tbdp.controllers[1].X_ref[:10])
    tbdp.save(tmp_path / "tbdp")
    for env in (None, gym.make("Hopper-v5")):
        loaded = TBDP.load(tmp_path / "tbdp", env=env)
        np.testing.assert_array_equal(loaded.predict(o)[0], tbdp.predict(o)[0])


# ---------------------------------------------------------------------- shared API
def _swimmer(cls, **kw):
    kw.setdefault("n_conditions", 1)
    kw.setdefault("horizon", 25)
    kw.setdefault("n_threads", 1)
    kw.setdefault("seed", 4)
    return cls("MlpPolicy", "Swimmer-v5", **kw)


@pytest.mark.parametrize(
    "make",
    [
        lambda: _swimmer(PolicyGradient, n_rollouts=3),
        lambda: _swimmer(CostWeighted, n_rollouts=5, policy_fit_iterations=10),
    ],
    ids=["pg", "cost_weighted"],
)
def test_save_load_resumes_exactly(make, tmp_path):
    model = make()
    model.learn(model.initial_steps + model.steps_per_iteration)
    model.save(tmp_path / "m")
    loaded = type(model).load(tmp_path / "m", env=gym.make("Swimmer-v5"), n_threads=1)
    for m in (model, loaded):
        m.learn(2 * m.steps_per_iteration, reset_num_timesteps=False)
    np.testing.assert_array_equal(loaded.policy.get_numpy(), model.policy.get_numpy())
    assert loaded.iteration == model.iteration == 3 and loaded.num_timesteps == model.num_timesteps


def test_dagger_save_load_resumes_exactly(dagger, tmp_path):
    dagger.save(tmp_path / "d")
    loaded = DAgger.load(tmp_path / "d", env=gym.make("Hopper-v5"), n_threads=1)
    np.testing.assert_array_equal(loaded.data_log_q[1], dagger.data_log_q[1])
    for m in (dagger, loaded):
        m.learn(m.steps_per_iteration, reset_num_timesteps=False)
    np.testing.assert_array_equal(loaded.policy.get_numpy(), dagger.policy.get_numpy())
    assert loaded.num_timesteps == dagger.num_timesteps


class _Count(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.steps = 0
        self.rollouts = 0

    def _on_step(self) -> bool:
        self.steps += 1
        return True

    def _on_rollout_end(self) -> None:
        self.rollouts += 1


def test_short_learn_on_swimmer_counts_steps_logs_and_shows_a_progress_bar(tmp_path):
    model = _swimmer(PolicyGradient, n_rollouts=4, tensorboard_log=str(tmp_path))
    cb = _Count()
    model.learn(model.initial_steps + 2 * model.steps_per_iteration, callback=cb, progress_bar=True)
    assert model.iteration == 2 and cb.steps == model.num_timesteps == 25 * (1 + 2 * 4)
    assert cb.rollouts == 3  # the start and two iterations
    # Only sample rollouts were simulated: sim steps equal env steps for the model-free baselines.
    assert model.dynamics.simulated_steps == model.num_timesteps
    assert list(tmp_path.glob("GPS_1/events.out.tfevents.*"))
    assert np.all(np.isfinite(model.policy.get_numpy()))


def test_bad_inputs_raise_clear_errors():
    for cls in (PolicyGradient, CostWeighted, DAgger, TBDP):
        with pytest.raises(TypeError, match="Box action space"):
            cls("MlpPolicy", "CartPole-v1")
        with pytest.raises(TypeError, match="not a Gymnasium MuJoCo env"):
            cls("MlpPolicy", "Pendulum-v1")
    with pytest.raises(ValueError, match="n_rollouts must be >= 2"):
        PolicyGradient("MlpPolicy", "Swimmer-v5", n_rollouts=1)
    with pytest.raises(ValueError, match="step_size"):
        PolicyGradient("MlpPolicy", "Swimmer-v5", step_size=0.0)
    with pytest.raises(ValueError, match="eta"):
        CostWeighted("MlpPolicy", "Swimmer-v5", eta=-1.0)
    with pytest.raises(ValueError, match="weight_power"):
        DAgger("MlpPolicy", "Swimmer-v5", weight_power=0.0)
    with pytest.raises(RuntimeError, match="learn"):
        TBDP("MlpPolicy", "Swimmer-v5").predict(np.zeros(8))


# ---------------------------------------------------------------------- ISGPS' pretraining ablations
def test_isgps_pretraining_on_the_single_example_or_the_guiding_samples(demos):
    from sb3_gps import ISGPS

    def make(**kw):
        return ISGPS(
            "MlpPolicy",
            "Hopper-v5",
            horizon=T_DEMO,
            demonstrations=demos,
            n_samples=2,
            policy_rollouts=2,
            is_iterations=30,
            n_threads=1,
            seed=1,
            **kw,
        )

    with pytest.raises(ValueError, match="pretraining"):
        make(pretraining="everything")
    none = make(guided=False)
    assert none.pretraining == "none" and make().pretraining == "guiding"
    none.learn(none.initial_steps)
    example = make(guided=False, pretraining="example")
    example.learn(example.initial_steps)
    nonguided = make(guided=False, pretraining="guiding")
    nonguided.learn(nonguided.initial_steps)
    dyn = example.dynamics
    obs = np.concatenate([dyn.obs(q.X_ref[:T_DEMO]) for q in example.controllers])
    U = np.concatenate([q.U_ref for q in example.controllers])

    def err(m):
        return float(np.mean((m.policy.mean_numpy(obs) - U) ** 2))

    # The example fit matches the example better than no pretraining, and than the noisy guiding samples' fit.
    assert err(example) < 0.5 * err(none)
    assert err(example) <= err(nonguided)
    q_std = np.sqrt(np.mean([np.diagonal(q.cov, axis1=1, axis2=2).mean(axis=0) for q in example.controllers], 0))
    np.testing.assert_allclose(example.policy.action_std(), q_std, rtol=1e-6)
    np.testing.assert_array_equal(example.best_theta, example.policy.get_numpy())
    assert not np.array_equal(nonguided.best_theta, none.best_theta)


def test_isgps_adaptive_samples_sets_the_new_guiding_samples_per_iteration(demos):
    from sb3_gps import ISGPS

    model = ISGPS(
        "MlpPolicy",
        "Hopper-v5",
        horizon=T_DEMO,
        demonstrations=demos,
        n_samples=3,
        policy_rollouts=2,
        adaptive_guiding=True,
        adaptive_samples=1,
        trajopt_iterations=1,
        is_iterations=5,
        n_threads=1,
        seed=0,
    )
    assert model.adaptive_samples == 1 and model.steps_per_iteration == 2 * (2 + 1) * T_DEMO
    model.learn(model.initial_steps)
    guiding = [int(s.guiding.sum()) for s in model.sample_sets]
    model.learn(model.steps_per_iteration, reset_num_timesteps=False)
    assert [int(s.guiding.sum()) for s in model.sample_sets] == [g + 1 for g in guiding]
    assert ISGPS("MlpPolicy", "Hopper-v5", n_samples=4).adaptive_samples == 4
    with pytest.raises(ValueError, match="adaptive_samples"):
        ISGPS("MlpPolicy", "Hopper-v5", adaptive_samples=0)
