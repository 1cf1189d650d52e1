"""rl-zoo3's hyperparameters for every SB3 run of every suite, and the ``vs-ppo-model`` suites (issue 36, point 3):
Reacher-v5, InvertedPendulum-v5, InvertedDoublePendulum-v5 and Pusher-v5 against PPO, SAC and A2C."""

from __future__ import annotations

import logging
import warnings
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import VecNormalize

from sb3_gps.bench.cli import main
from sb3_gps.bench.config import Budget, EvalSettings, GPSSettings
from sb3_gps.bench.evaluation import benchmark_cost, evaluate_predictor
from sb3_gps.bench.registry import ALGORITHMS, MODEL_ENVS, SUITES, EnvSettings, Suite
from sb3_gps.bench.runner import load_result, plan_runs
from sb3_gps.bench.wrappers import GPSCostReward
from sb3_gps.bench.zoo import A2C_ZOO, PPO_ZOO, PUBLISHED_SCORES, SAC_ZOO, SB3_SAC_LEARNING_STARTS
from sb3_gps.costs.locomotion import LocomotionCost
from sb3_gps.costs.stock import StockRewardCost

TABLES = {"ppo": PPO_ZOO, "sac": SAC_ZOO, "a2c": A2C_ZOO}
MODEL_SUITES = ("vs-ppo-model", "vs-ppo-model-sim")


def test_every_suite_env_has_a_zoo_entry_for_each_of_its_sb3_algorithms() -> None:
    """No SB3 run of a registered suite falls back to SB3's defaults with only a warning."""
    missing = [
        (suite.name, algo, env)
        for suite in SUITES.values()
        for algo in suite.algos
        if algo in TABLES
        for env in suite.envs
        if env not in TABLES[algo]
    ]
    assert missing == []


def test_model_env_entries_are_rl_zoo3s() -> None:
    """Spot checks against ppo.yml's tuned -v2 entries and the files' ``default`` entry (see sb3_gps.bench.zoo)."""
    reacher = PPO_ZOO["Reacher-v5"]
    assert (reacher.gamma, reacher.n_steps, reacher.batch_size, reacher.gae_lambda) == (0.9, 512, 32, 1.0)
    assert reacher.normalize and reacher.learning_rate == 0.000104019 and reacher.vf_coef == 0.950368
    pendulum = PPO_ZOO["InvertedPendulum-v5"]
    assert (pendulum.n_steps, pendulum.batch_size, pendulum.clip_range, pendulum.max_grad_norm) == (32, 64, 0.4, 0.3)
    double = PPO_ZOO["InvertedDoublePendulum-v5"]
    assert (double.n_steps, double.batch_size, double.gamma, double.gae_lambda) == (128, 512, 0.98, 0.8)
    # ppo.yml has no Pusher entry; a2c.yml and sac.yml none of the four: rl-zoo3's "default" (no VecNormalize).
    assert not PPO_ZOO["Pusher-v5"].normalize and PPO_ZOO["Pusher-v5"].n_steps == 2048
    for env in MODEL_ENVS:
        assert not A2C_ZOO[env].normalize and A2C_ZOO[env].n_steps == 5
        assert SAC_ZOO[env].learning_starts == SB3_SAC_LEARNING_STARTS == 100
        # benchmark.md has no row for these MuJoCo envs.
        assert not any(key[1] == env for key in PUBLISHED_SCORES)


@pytest.mark.parametrize("env_id", MODEL_ENVS)
@pytest.mark.parametrize("algo", ["ppo", "sac", "a2c"])
def test_sb3_builders_construct_on_the_model_envs(env_id: str, algo: str, caplog: pytest.LogCaptureFixture) -> None:
    run = plan_runs(SUITES["vs-ppo-model"], Path("/tmp/unused"), envs=[env_id], algos=[algo], seeds=1)[0]
    with caplog.at_level(logging.WARNING, logger="sb3_gps.bench.registry"), warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        model = ALGORITHMS[algo].build(run, None)
    warnings_seen = [str(m.message) for m in w]
    assert "no rl-zoo3" not in caplog.text
    h = TABLES[algo][env_id]
    assert model.gamma == h.gamma
    assert isinstance(model.get_env(), VecNormalize) == (algo != "sac" and h.normalize)
    if algo == "sac":
        assert model.learning_starts == 100
    else:
        assert model.n_steps == h.n_steps  # type: ignore[attr-defined]
    if algo == "ppo":
        assert model.batch_size == h.batch_size  # type: ignore[attr-defined]
        # rl-zoo3's pendulum entries take minibatches larger than the rollout, which SB3 warns about.
        assert any("mini-batch" in w for w in warnings_seen) == (h.n_steps * h.n_envs < h.batch_size)


def test_vs_ppo_model_suites() -> None:
    wall, sim = SUITES["vs-ppo-model"], SUITES["vs-ppo-model-sim"]
    for suite in (wall, sim):
        assert suite.envs == MODEL_ENVS
        assert suite.algos == ("mpcgps", "ppo", "sac", "a2c")
        assert suite.seeds == 2
        assert suite.per_env == wall.per_env
    assert (wall.budget.wall_minutes, wall.budget.sim_steps) == (15.0, None)
    assert sim.budget.wall_minutes is None and sim.budget.sim_steps is not None
    for env_id in MODEL_ENVS:
        limit = gym.spec(env_id).max_episode_steps
        assert limit is not None
        gps, evaluation = wall.gps_for(env_id), wall.evaluation_for(env_id)
        # The GPS episodes and the evaluated episode are the stock episode (50, 1000, 1000, 100 steps).
        assert gps.horizon == limit
        assert evaluation.max_steps == limit
        assert evaluation.seeds == tuple(range(1000, 1020))
        runs = plan_runs(wall, Path("/tmp/unused"), envs=[env_id])
        assert len(runs) == 8 and {(r.gps, r.evaluation) for r in runs} == {(gps, evaluation)}


def test_per_env_settings_replace_the_suites_and_are_unique() -> None:
    own = EnvSettings("Reacher-v5", gps=GPSSettings(horizon=50))
    suite = Suite("t", "", envs=("Reacher-v5", "Swimmer-v5"), algos=("mpcgps",), per_env=(own,), hidden_sweep=(5,))
    assert suite.gps_for("Reacher-v5").horizon == 50 and suite.gps_for("Swimmer-v5") == GPSSettings()
    assert suite.evaluation_for("Reacher-v5") == EvalSettings()  # no evaluation of its own
    runs = plan_runs(suite, Path("/tmp/unused"))
    assert [(r.env_id, r.gps.horizon, r.gps.hidden) for r in runs] == [
        ("Reacher-v5", 50, (5,)),
        ("Swimmer-v5", 500, (5,)),
    ]
    with pytest.raises(ValueError, match="more than once"):
        Suite("t", "", envs=("Reacher-v5",), algos=("mpcgps",), per_env=(own, own))


def test_the_cli_lists_the_model_suites(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in (*MODEL_SUITES, *MODEL_ENVS):
        assert name in out
    assert "Reacher-v5 GPS horizon 50, evaluated over 50 steps" in out


@pytest.mark.parametrize("env_id", MODEL_ENVS)
def test_mpcgps_builds_with_the_stock_episode_and_the_stock_reward_cost(env_id: str) -> None:
    run = plan_runs(SUITES["vs-ppo-model"], Path("/tmp/unused"), envs=[env_id], algos=["mpcgps"], seeds=1)[0]
    model = ALGORITHMS["mpcgps"].build(run, None)
    assert model.horizon == gym.spec(env_id).max_episode_steps  # type: ignore[attr-defined]
    assert isinstance(model.cost, StockRewardCost)  # type: ignore[attr-defined]


@pytest.mark.parametrize("env_id", MODEL_ENVS)
def test_the_evaluation_is_the_stock_episode(env_id: str) -> None:
    """The benchmark's return and length are those of gymnasium's own episode (its TimeLimit, its termination),
    and the GPS cost is the default one, minus the stock reward."""
    settings = SUITES["vs-ppo-model"].evaluation_for(env_id)
    env = gym.make(env_id)
    zero = np.zeros(env.action_space.shape)  # type: ignore[arg-type]
    summary = evaluate_predictor(lambda obs: zero, env_id, settings, n_episodes=2)
    for episode, seed in zip(summary.episodes, settings.seeds[:2], strict=True):
        env.reset(seed=seed)
        ret, steps, done = 0.0, 0, False
        while not done:
            _, r, terminated, truncated, _ = env.step(zero)
            ret, steps, done = ret + float(r), steps + 1, terminated or truncated
        assert (episode.ret, episode.length) == (pytest.approx(ret, rel=1e-12), steps)
        assert np.isfinite(episode.cost)
    env.close()
    assert isinstance(benchmark_cost(env_id), StockRewardCost)
    assert isinstance(benchmark_cost("Swimmer-v5"), LocomotionCost)


@pytest.mark.slow
def test_cut_down_vs_ppo_model_run_on_the_pendulum(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """vs-ppo-model cut down to InvertedPendulum-v5, MPCGuidedGPS (1 condition, 30 steps, 1 iteration) and PPO
    (1 rollout), end to end: the env's own settings reach the runs, and the evaluation's stock return and GPS
    cost (minus the stock reward) are written (about 10 s)."""
    fast = EvalSettings(seeds=(1000, 1001), max_steps=1000, cost_horizon=30, periodic_episodes=1, keep_best_seeds=())
    own = EnvSettings(
        "InvertedPendulum-v5",
        gps=GPSSettings(n_conditions=1, horizon=30, policy_fit_iterations=10, hidden=(8,)),
        evaluation=fast,
    )
    suite = replace(
        SUITES["vs-ppo-model"],
        name="test-vs-ppo-model",
        envs=("InvertedPendulum-v5",),
        algos=("mpcgps", "ppo"),
        seeds=1,
        budget=Budget(wall_minutes=5.0, max_iterations=1),
        per_env=(own,),
    )
    monkeypatch.setitem(SUITES, suite.name, suite)
    assert main(["run", suite.name, "--out", str(tmp_path), "--no-progress"]) == 0
    gps, ppo = (load_result(s) for s in plan_runs(suite, tmp_path))
    assert gps is not None and ppo is not None
    assert gps["iterations"] == 1 and gps["stopped_by"] == "max_iterations"
    assert gps["spec"]["gps"]["horizon"] == 30 and gps["spec"]["evaluation"]["cost_horizon"] == 30
    assert gps["sim_steps"] > gps["env_steps"] > 0
    for result in (gps, ppo):
        final = result["final"]
        # The pendulum's alive bonus is paid for every step but the terminating one.
        assert 0.0 <= final["ret"] < final["length"] <= 1000 and np.isfinite(final["cost"])


def test_gps_cost_reward_on_reacher_is_the_stock_reward() -> None:
    """``--train-on-gps-cost`` on an env whose default cost is minus the stock reward (Reacher has no health
    range, so no barrier): the reward it trains on is the stock reward."""
    env = GPSCostReward(gym.make("Reacher-v5"))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(5):
        _, r, _, _, info = env.step(rng.uniform(-1.0, 1.0, size=2))
        assert float(r) == pytest.approx(info["stock_reward"], rel=1e-9, abs=1e-12)
    env.close()
