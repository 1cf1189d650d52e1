"""MPCGuidedGPS: the DAgger schedule, the aggregated labels, the fit's closed forms, the dual step, the
safeguards, exact resume, bad input and, on InvertedPendulum-v5, behaviour from held-out starts."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sb3_gps import MPCGuidedGPS
from sb3_gps.algos.label_buffer import LabelBuffer, cap_precision
from sb3_gps.algos.mpc_guided import MixingSchedule
from sb3_gps.callbacks import StopTrainingOnIterations
from sb3_gps.costs.quadratic import QuadraticCost
from sb3_gps.evaluation import evaluate_policy_episodes
from sb3_gps.trajopt.teacher import TeacherLabel, TeacherSettings

PENDULUM = "InvertedPendulum-v5"


def pendulum_cost() -> QuadraticCost:
    """Cart at 0, pole upright, cheap force: a cost whose short-horizon plan balances the pole."""
    Q = np.diag([1.0, 10.0, 0.1, 0.1])
    return QuadraticCost(Q=Q, R=np.array([[0.1]]), Qf=Q)


def small_model(**kwargs: object) -> MPCGuidedGPS:
    settings = TeacherSettings(horizon=10, iterations_per_replan=1, replan_every=1, initial_iterations=5)
    defaults: dict[str, object] = dict(
        cost=pendulum_cost(),
        teacher_settings=settings,
        n_conditions=1,
        horizon=15,
        seed=3,
        n_threads=1,
        policy_kwargs={"net_arch": [8]},
        policy_fit_iterations=10,
    )
    defaults.update(kwargs)
    return MPCGuidedGPS("MlpPolicy", PENDULUM, **defaults)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------- pieces
def test_mixing_schedule_is_dagger_geometric_decay_with_floor() -> None:
    s = MixingSchedule(initial=1.0, decay=0.5, minimum=0.1)
    assert [s.beta(k) for k in range(5)] == [1.0, 0.5, 0.25, 0.125, 0.1]
    with pytest.raises(ValueError, match="minimum"):
        MixingSchedule(initial=0.2, minimum=0.5)
    with pytest.raises(ValueError):
        MixingSchedule(decay=1.5)


def test_label_buffer_drops_bad_rows_and_keeps_the_newest() -> None:
    buf = LabelBuffer(obs_dim=2, action_dim=2, capacity=5)
    obs = np.arange(8.0).reshape(4, 2)
    mean = np.ones((4, 2))
    prec = np.broadcast_to(np.eye(2), (4, 2, 2)).copy()
    mean[1, 0] = np.nan  # not finite
    prec[2] = np.diag([1.0, -1.0])  # indefinite
    assert buf.add(obs, mean, prec, iteration=0) == 2
    assert len(buf) == 2
    np.testing.assert_array_equal(buf.obs, obs[[0, 3]])
    more = np.full((4, 2), 7.0)
    assert buf.add(more, np.zeros((4, 2)), np.broadcast_to(np.eye(2), (4, 2, 2)), iteration=1) == 0
    assert len(buf) == 5  # capacity: the oldest row went
    np.testing.assert_array_equal(buf.obs[0], obs[3])
    np.testing.assert_array_equal(buf.iteration, [0, 1, 1, 1, 1])
    copy = LabelBuffer(2, 2, 5)
    copy.load_arrays(buf.to_arrays())
    np.testing.assert_array_equal(copy.precision, buf.precision)
    with pytest.raises(ValueError, match="labels must be"):
        buf.add(np.zeros((3, 2)), np.zeros((2, 2)), np.zeros((3, 2, 2)), iteration=2)


def test_bad_input_is_named() -> None:
    with pytest.raises(TypeError, match="Box"):
        MPCGuidedGPS("MlpPolicy", "CartPole-v1")
    with pytest.raises(ValueError, match="demonstrations"):
        small_model(demonstrations=[(np.zeros((16, 4)), np.zeros((15, 1)))])
    with pytest.raises(ValueError, match="exploration_std"):
        small_model(exploration_std=-0.1)
    with pytest.raises(ValueError, match="lambda"):
        small_model(lambda_init=2.0, lambda_max=1.0)
    with pytest.raises(ValueError, match="kl_target"):
        small_model(kl_target=0.0)
    with pytest.raises(ValueError, match="guiding_std_floor"):
        small_model(guiding_std_floor=-0.1)


def test_the_guiding_term_floors_a_collapsed_policy_std_and_the_labels_stay_bounded() -> None:
    """A policy std of 1e-6 would make ``-lambda log pi`` 1e12 times more curved than a unit cost: the floor
    caps the term's precision at ``1 / (floor * half range)^2``, and so the teacher's label precisions."""
    model = small_model(lambda_init=1.0, lambda_max=1.0)
    model.learn(1)
    half = model._half_control_range()  # InvertedPendulum: [-3, 3]
    wide = 0.5 * half
    model.policy.set_action_std(wide)
    np.testing.assert_allclose(model.guiding_precision(), np.diag(1.0 / wide**2))  # above the floor: the policy's
    model.policy.set_action_std(1e-6)
    np.testing.assert_allclose(model.guiding_precision(), np.diag(1.0 / (0.05 * half) ** 2))
    np.testing.assert_array_equal(model._label_job(1, 0.0).penalty_precision, model.guiding_precision())
    floored = model.label_episodes([1000], iteration=1, beta=0.0).episodes[0].precision
    model.guiding_std_floor = 0.0
    np.testing.assert_allclose(model.guiding_precision(), np.diag([1e12]))
    unfloored = model.label_episodes([1000], iteration=1, beta=0.0).episodes[0].precision
    # The cost's own curvature over the temperature plus at most lambda / (0.05 * 3)^2 = 44.4, against 1e12.
    assert np.max(floored) < 1e6 < 1e10 < np.min(unfloored)


# ---------------------------------------------------------------------------------------------- the iteration
def test_fit_covariance_and_dual_step_follow_their_closed_forms(monkeypatch: pytest.MonkeyPatch) -> None:
    model = small_model(lambda_init=0.6, dual_step_size=1.0, kl_target=0.5, lambda_max=1.0)
    model.learn(1)  # initialization only: one pure-teacher episode, the first fit
    assert model.labels is not None
    P = model.labels.precision[:, 0, 0]  # one action: the precision is its own eigenvalue
    P = np.minimum(P, 100.0 * np.median(P))  # label_precision_cap's default
    # sigma_j^2 = N / sum_n (P_n)_jj minimizes sum_n tr(Sigma P_n) - log|Sigma| over diagonal Sigma.
    np.testing.assert_allclose(model.policy.action_std() ** 2, 1.0 / np.mean(P))
    lam_before = model.lam
    kl = iter([3.0, 0.05, 500.0])
    monkeypatch.setattr(model, "_policy_kl", lambda episodes: next(kl))
    expected = []
    for k in (3.0, 0.05, 500.0):  # log2 lambda moves by clip(log10(KL / 0.5), -1, 1)
        lam_before = min(lam_before * 2.0 ** float(np.clip(np.log10(k / 0.5), -1, 1)), 1.0)
        expected.append(lam_before)
    seen = []
    for _ in range(3):
        model.learn(1, reset_num_timesteps=False, callback=StopTrainingOnIterations(model.iteration + 1))
        seen.append(model.lam)
    np.testing.assert_allclose(seen, expected)
    assert expected == [1.0, 0.5, 1.0]  # capped, halved, capped


def test_cap_precision_clips_only_the_outlying_eigenvalues() -> None:
    rng = np.random.default_rng(0)
    V = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    ordinary = V @ np.diag([1.0, 2.0, 3.0]) @ V.T
    outlier = V @ np.diag([1.0, 2.0, 1e9]) @ V.T
    broken = np.full((3, 3), np.nan)
    capped = cap_precision(np.stack([ordinary, outlier, broken]), ceiling=50.0)
    np.testing.assert_array_equal(capped[0], ordinary)
    # Each eigenvector of the outlier keeps its eigenvalue, the largest one clipped at the ceiling.
    np.testing.assert_allclose(capped[1] @ V, V * np.array([1.0, 2.0, 50.0]), atol=1e-9)
    assert np.all(np.isnan(capped[2]))
    buf = LabelBuffer(obs_dim=1, action_dim=3, capacity=10)
    buf.add(np.zeros((2, 1)), np.zeros((2, 3)), np.stack([ordinary, outlier]), iteration=0)
    # The median of the six eigenvalues 1, 1, 2, 2, 3, 1e9 is 2.
    assert buf.precision_ceiling(10.0) == pytest.approx(20.0)
    assert buf.precision_ceiling(None) == np.inf
    with pytest.raises(ValueError, match="ceiling"):
        cap_precision(np.stack([ordinary]), ceiling=0.0)


def test_one_near_deterministic_label_neither_collapses_the_policy_std_nor_owns_the_fit() -> None:
    """The Walker2d-v5 long run's failure: one label with a precision 10^8 times the others' took nearly all the
    fit's weight and set the closed-form std to 1e-4."""
    model = small_model(policy_fit_iterations=200)
    model.learn(1)
    assert model.labels is not None
    n = 400
    obs = np.random.default_rng(1).normal(size=(n, model.labels.obs_dim))
    targets = np.full((n, 1), 0.5)
    targets[0] = -2.0  # the outlier's label disagrees with the other 399
    precision = np.ones((n, 1, 1))
    precision[0] = 1e10
    theta0 = model.policy.get_numpy()
    stds, errors = {}, {}
    for cap in (100.0, None):
        model.policy.set_from_numpy(theta0)
        model.label_precision_cap = cap
        model.labels = LabelBuffer(model.labels.obs_dim, 1, n)
        model.labels.add(obs, targets, precision, iteration=0)
        model._fit_policy()
        stds[cap] = float(model.policy.action_std()[0])
        errors[cap] = float(np.median(np.abs(model.policy.mean_numpy(obs[1:]) - 0.5)))
    # Capped at 100 x the median precision: sigma^2 = 400 / (399 + 100). Raw: 400 / (399 + 1e10).
    assert stds[100.0] == pytest.approx(np.sqrt(400.0 / 499.0))
    assert stds[None] == pytest.approx(np.sqrt(400.0 / (399.0 + 1e10)))
    # Capped, the outlier weighs as much as 100 ordinary labels: the fit stays near the 399 agreeing ones (a
    # constant would miss them by 0.5). Raw, it weighs 10^10 and drags them most of the way to its -2.
    assert errors[100.0] < 0.5
    assert errors[None] > 1.0
    with pytest.raises(ValueError, match="label_precision_cap"):
        small_model(label_precision_cap=0.5)


def test_the_policy_fit_does_not_depend_on_the_scale_of_its_weights() -> None:
    """Scaling every weight of a loss below 1 by 1e-9 moves neither the minimizer nor the fit. Before the loss was
    normalized, L-BFGS-B's absolute stopping tests for a small loss ended such a fit at its start."""
    model = small_model(policy_fit_iterations=60)
    model.learn(1)
    assert model.labels is not None
    rng = np.random.default_rng(2)
    obs = rng.normal(size=(50, model.labels.obs_dim))
    targets = np.tanh(obs[:, :1] - obs[:, 1:2])
    theta0 = model.policy.get_numpy(include_log_std=False)
    fitted = {}
    for scale in (1e-3, 1e-12):
        model.policy.set_from_numpy(theta0, include_log_std=False)
        f0, f1, accepted = model._fit_policy_mean(obs, targets, np.full((50, 1, 1), scale))
        assert f0 < 1.0  # the case this is about: a loss below 1
        assert accepted and f1 < 0.2 * f0
        fitted[scale] = model.policy.get_numpy(include_log_std=False)
    np.testing.assert_allclose(fitted[1e-12], fitted[1e-3], rtol=1e-6, atol=1e-8)


def test_fit_labelled_policy_continues_the_iteration_fit_with_more_iterations_and_keeps_the_setting() -> None:
    """The public refit (benchmarks/refit_mpc_gps.py): the same capped, precision-weighted fit as an iteration's,
    with the given L-BFGS budget for this call only."""
    model = small_model(policy_fit_iterations=5)
    with pytest.raises(ValueError, match="no labels"):
        model.fit_labelled_policy()
    model.learn(1)
    assert model.labels is not None
    n = 300
    rng = np.random.default_rng(4)
    obs = rng.normal(size=(n, model.labels.obs_dim))
    targets = np.tanh(obs[:, :1] - obs[:, 1:2])
    precision = np.ones((n, 1, 1))
    precision[0] = 1e8  # capped to 100 x the median by both the refit and capped_label_precisions
    model.labels = LabelBuffer(model.labels.obs_dim, 1, n)
    model.labels.add(obs, targets, precision, iteration=0)
    np.testing.assert_allclose(model.capped_label_precisions()[0], [[100.0]])
    np.testing.assert_allclose(model.capped_label_precisions()[1:], precision[1:])
    theta0 = model.policy.get_numpy()
    short = model.fit_labelled_policy()
    assert model.policy_fit_iterations == 5
    model.policy.set_from_numpy(theta0)
    long = model.fit_labelled_policy(300)
    assert model.policy_fit_iterations == 5
    assert short[0] == pytest.approx(long[0])  # the same loss from the same start
    assert long[2] and long[1] < short[1]
    # The closed-form std of the capped precisions: sigma^2 = N / sum(P).
    assert float(model.policy.action_std()[0]) == pytest.approx(np.sqrt(n / (n - 1 + 100.0)))
    with pytest.raises(ValueError, match="iterations"):
        model.fit_labelled_policy(0)


def test_non_finite_teacher_labels_never_reach_the_fit(monkeypatch: pytest.MonkeyPatch) -> None:
    model = small_model(temperature=1.0)  # no calibration, which would rebuild the teacher
    teacher = model.teacher()
    real_label = teacher.label

    def every_other_label_broken(t: int, x: np.ndarray, penalty: object = None) -> TeacherLabel:
        lab = real_label(t, x, penalty)  # type: ignore[arg-type]
        if t % 2:
            lab = TeacherLabel(lab.mean, lab.covariance, np.full_like(lab.precision, np.nan), lab.replanned, True)
        return lab

    monkeypatch.setattr(teacher, "label", every_other_label_broken)
    model.learn(1)
    assert model.labels is not None
    # 15 steps of one episode (the pendulum stays up under the teacher), 7 broken labels.
    assert model.rejected_labels == 7
    assert len(model.labels) == 8
    assert np.all(np.isfinite(model.labels.precision))
    assert np.all(np.isfinite(model.policy.get_numpy()))


def test_save_load_resumes_bit_for_bit(tmp_path: object) -> None:
    path = f"{tmp_path}/mpcgps.zip"
    model = small_model()
    model.learn(10**6, callback=StopTrainingOnIterations(1))
    model.save(path)
    model.learn(10**6, reset_num_timesteps=False, callback=StopTrainingOnIterations(3))
    loaded = MPCGuidedGPS.load(path, env=gym.make(PENDULUM), n_threads=1)
    assert loaded.iteration == 1 and loaded.initialized
    loaded.learn(10**6, reset_num_timesteps=False, callback=StopTrainingOnIterations(3))
    assert loaded.iteration == model.iteration == 3
    np.testing.assert_array_equal(loaded.policy.get_numpy(), model.policy.get_numpy())
    assert loaded.labels is not None and model.labels is not None
    np.testing.assert_array_equal(loaded.labels.mean, model.labels.mean)
    assert loaded.lam == model.lam and loaded.num_timesteps == model.num_timesteps
    # A model loaded without an env predicts.
    bare = MPCGuidedGPS.load(path)
    obs = np.zeros(4)
    np.testing.assert_array_equal(
        bare.predict(obs, deterministic=True)[0], MPCGuidedGPS.load(path).predict(obs, deterministic=True)[0]
    )


# ---------------------------------------------------------------------------------------------- behaviour
@pytest.mark.slow
def test_policy_balances_the_pendulum_from_held_out_starts() -> None:
    """DAgger on the replanning teacher's labels: the policy alone balances for 1000 steps from 10 held-out
    reset seeds (a policy that has not learned falls within about 50 steps)."""
    settings = TeacherSettings(horizon=20, iterations_per_replan=2, replan_every=1, initial_iterations=10)
    model = small_model(
        teacher_settings=settings,
        n_conditions=2,
        horizon=100,
        policy_kwargs={"net_arch": [32, 32]},
        policy_fit_iterations=50,
    )
    untrained = evaluate_policy_episodes(
        lambda o: model.predict(o, deterministic=True)[0], PENDULUM, list(range(1000, 1010)), max_steps=1000
    )
    model.learn(10**6, callback=StopTrainingOnIterations(2))
    episodes = evaluate_policy_episodes(
        lambda o: model.predict(o, deterministic=True)[0], PENDULUM, list(range(1000, 1010)), max_steps=1000
    )
    assert max(ep.length for ep in untrained) < 200
    assert sum(ep.length == 1000 for ep in episodes) >= 9, [ep.length for ep in episodes]


@pytest.mark.slow
@pytest.mark.parametrize(("env_id", "min_steps"), [(PENDULUM, 300), ("InvertedDoublePendulum-v5", 150)])
def test_suite_teacher_balances_the_pendulum_under_the_default_cost(env_id: str, min_steps: int) -> None:
    """The ``vs-ppo-model`` suite's teacher on each pendulum under the GPS default cost (no ``cost=``) keeps
    the pole up from a held-out reset seed, acting on the true env with the suite's exploration noise.
    (Under the plain stock cost with the default 80-step window InvertedPendulum fell after 10-14 steps: a zero
    column of ``B`` at controls on their upper bound failed every backward pass, and the alive bonus is flat;
    InvertedDoublePendulum fell within 20 steps with the default teacher. With the suite's it is not robust yet,
    so its bar is half the run: from two of seeds 1000-1003 it still falls within 20 steps, and this seed's
    run is chaotic in the last bits of the arithmetic, 300 steps in an ad hoc script against 227 here; see
    ``sb3_gps.bench.registry.MODEL_ALGOS``.)"""
    from sb3_gps.bench.registry import MODEL_ENV_SETTINGS
    from sb3_gps.trajopt.ilqg import ILQGSettings

    gps = next(e.gps for e in MODEL_ENV_SETTINGS if e.env_id == env_id)
    assert gps is not None
    m = gps.mpc
    settings = TeacherSettings(
        horizon=m.teacher_horizon,
        iterations_per_replan=m.iterations_per_replan,
        replan_every=m.replan_every,
        initial_iterations=m.initial_iterations,
        warm_start_mu=m.warm_start_mu,
        ilqg_settings=ILQGSettings() if m.teacher_tolerance is None else ILQGSettings(tol_rel_cost=m.teacher_tolerance),
    )
    model = MPCGuidedGPS("MlpPolicy", env_id, teacher_settings=settings, n_conditions=1, n_threads=1)
    teacher = model.teacher()
    env = gym.make(env_id)
    env.reset(seed=1000)
    d = env.unwrapped.data
    half = 0.5 * (env.action_space.high - env.action_space.low)
    rng = np.random.default_rng(1000)
    teacher.reset(np.concatenate([d.qpos, d.qvel, d.act]))
    steps = 0
    for t in range(300):
        label = teacher.label(t, np.concatenate([d.qpos, d.qvel, d.act]))
        _, _, terminated, _, _ = env.step(label.mean + m.exploration_std * half * rng.standard_normal(half.shape))
        if terminated:
            break
        steps += 1
    env.close()
    assert steps >= min_steps
    assert teacher.timings.fallbacks == 0


def test_keep_best_policy_restores_the_best_evaluated_policy() -> None:
    from sb3_gps.callbacks import KeepBestPolicy

    model = small_model(horizon=10)
    keep = KeepBestPolicy(PENDULUM, seeds=[2000, 2001], max_steps=40)
    model.learn(10**6, callback=[keep, StopTrainingOnIterations(3)])
    scores = [score for _, score in keep.evaluations]
    assert len(scores) == 4  # the initialization and three iterations
    assert keep.best_return == max(scores)
    assert keep.best_iteration == keep.evaluations[int(np.argmax(scores))][0]
    again = evaluate_policy_episodes(
        lambda o: model.predict(o, deterministic=True)[0], PENDULUM, [2000, 2001], max_steps=40
    )
    assert np.mean([ep.total_reward for ep in again]) == keep.best_return


def test_keep_best_policy_can_leave_the_last_policy_until_asked() -> None:
    """``restore_at_end=False`` leaves the last policy in the model (the bench measures it first);
    ``restore_best`` then brings the best one back."""
    from sb3_gps.callbacks import KeepBestPolicy

    model = small_model(horizon=10)
    keep = KeepBestPolicy(PENDULUM, seeds=[2000, 2001], max_steps=40, restore_at_end=False)
    assert not keep.restore_best()  # nothing evaluated yet
    model.learn(10**6, callback=[keep, StopTrainingOnIterations(3)])

    def score() -> float:
        episodes = evaluate_policy_episodes(
            lambda o: model.predict(o, deterministic=True)[0], PENDULUM, [2000, 2001], max_steps=40
        )
        return float(np.mean([ep.total_reward for ep in episodes]))

    assert score() == keep.evaluations[-1][1]  # the last policy, as the final check scored it
    assert keep.restore_best()
    assert score() == keep.best_return


def test_keep_best_policy_judges_and_restores_sb3_models_through_their_vecnormalize() -> None:
    """An SB3 model trained under VecNormalize (rl-zoo3's ``normalize: true``) is judged on normalized
    observations, and its best policy comes back with the normalization it was judged with."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from sb3_gps.callbacks import KeepBestPolicy
    from sb3_gps.evaluation import deterministic_predictor

    seeds = [2000, 2001]
    venv = VecNormalize(make_vec_env("Swimmer-v5", n_envs=1, seed=0))
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=32, n_epochs=1, seed=0)
    keep = KeepBestPolicy("Swimmer-v5", seeds=seeds, max_steps=40, min_interval_s=None)
    model.learn(256, callback=keep)
    assert len(keep.evaluations) >= 3
    again = evaluate_policy_episodes(deterministic_predictor(model), "Swimmer-v5", seeds, max_steps=40)
    assert np.mean([ep.total_reward for ep in again]) == keep.best_return
    # Raw observations are not what the policy was judged on (the bug this guards against).
    raw = evaluate_policy_episodes(
        lambda o: model.predict(o, deterministic=True)[0], "Swimmer-v5", seeds, max_steps=40
    )
    assert np.mean([ep.total_reward for ep in raw]) != keep.best_return
