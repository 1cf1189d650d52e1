"""The benchmark CLI (issue 13): entry points, the one evaluation, budgets, resumable atomic runs,
TensorBoard tags read back with TensorBoard's own reader, the report, the process pool and Ray."""

from __future__ import annotations

import configparser
import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from sb3_gps.bench.cli import main
from sb3_gps.bench.config import Budget, EvalSettings, GPSSettings
from sb3_gps.bench.evaluation import evaluate_predictor
from sb3_gps.bench.registry import ALGORITHMS, SUITES, Suite, register_suite
from sb3_gps.bench.report import Stat, summarize, write_report
from sb3_gps.bench.runner import execute_run, load_result, plan_runs, run_local, write_json_atomic
from sb3_gps.bench.wrappers import GPSCostReward
from sb3_gps.costs.locomotion import LocomotionCost
from sb3_gps.evaluation import replay_in_env

ROOT = Path(__file__).resolve().parents[1]
FAST_EVAL = EvalSettings(
    seeds=(1000, 1001),
    max_steps=200,
    cost_horizon=100,
    periodic_episodes=1,
    periodic_every_seconds=None,
    periodic_every_steps=1000,
)


def _tiny_suite(name: str, algos: tuple[str, ...], budget: Budget, gps: GPSSettings | None = None) -> Suite:
    return register_suite(
        Suite(
            name=name,
            description="test",
            envs=("Swimmer-v5",),
            algos=algos,
            seeds=1,
            budget=budget,
            evaluation=FAST_EVAL,
            gps=gps or GPSSettings(),
        )
    )


def _scalars(run_dir: Path, axis: str) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir / "tb" / axis))
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


# ---------------------------------------------------------------------- entry points
def test_setup_cfg_declares_console_script_and_ray_extra():
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    scripts = [s.strip() for s in cfg["options.entry_points"]["console_scripts"].strip().splitlines()]
    assert "sb3-gps-bench = sb3_gps.bench.cli:main" in scripts
    assert "ray" in cfg["options.extras_require"]["ray"]
    module, func = scripts[0].split("=")[1].strip().split(":")
    mod = __import__(module, fromlist=[func])
    assert getattr(mod, func) is main


def test_list_names_suites_algorithms_and_envs(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in (*SUITES, *ALGORITHMS, "Hopper-v5", "Walker2d-v5"):
        assert name in out


def test_python_m_bench_runs_the_cli():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run(
        [sys.executable, "-m", "sb3_gps.bench", "list"], capture_output=True, text=True, env=env, timeout=120
    )
    assert p.returncode == 0, p.stderr
    assert "vs-ppo" in p.stdout and "isgps" in p.stdout
    bad = subprocess.run(
        [sys.executable, "-m", "sb3_gps.bench", "run", "no-such-suite"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert bad.returncode != 0


def test_budget_needs_a_limit_and_cli_rejects_two():
    with pytest.raises(ValueError):
        Budget(wall_minutes=None)
    with pytest.raises(ValueError):
        Budget(sim_steps=0)
    with pytest.raises(SystemExit):
        main(["run", "smoke", "--budget-minutes", "1", "--budget-steps", "10"])


def test_vs_ppo_suites_use_zoo_hyperparameters():
    from sb3_gps.bench.zoo import PPO_ZOO

    assert SUITES["vs-ppo"].budget.wall_minutes == 45.0
    assert SUITES["vs-ppo-sim"].budget.sim_steps is not None and SUITES["vs-ppo-sim"].budget.wall_minutes is None
    for s in ("vs-ppo", "vs-ppo-sim"):
        assert set(SUITES[s].envs) == {"Swimmer-v5", "Hopper-v5", "Walker2d-v5"}
        assert {"cgps", "vgps", "isgps", "mpcgps", "ppo", "sac", "a2c", "pg"} <= set(SUITES[s].algos)
    run = plan_runs(SUITES["vs-ppo"], Path("/tmp/unused"), envs=["Hopper-v5"], algos=["ppo"])[0]
    model = ALGORITHMS["ppo"].build(run, None)
    h = PPO_ZOO["Hopper-v5"]
    assert model.n_steps == h.n_steps == 512 and model.batch_size == 32 and model.gamma == 0.999
    assert model.policy.log_std.detach().numpy() == pytest.approx(-2.0)


def test_results_record_the_settings_the_builders_gave_the_models():
    """``result.json``'s ``hyperparameters``: what the registry's builders override is there, as built."""
    from sb3_gps.bench.hyperparameters import constructor_settings, jsonable
    from sb3_gps.bench.registry import VGPS_POLICY_ACTION_STD, VGPS_POLICY_FIT_ITERATIONS
    from sb3_gps.bench.zoo import PPO_ZOO

    ppo_run = plan_runs(SUITES["vs-ppo"], Path("/tmp/unused"), envs=["Hopper-v5"], algos=["ppo"])[0]
    ppo = constructor_settings(ALGORITHMS["ppo"].build(ppo_run, None))
    h = PPO_ZOO["Hopper-v5"]
    assert ppo["class"] == "stable_baselines3.ppo.ppo.PPO"
    assert (ppo["n_steps"], ppo["batch_size"], ppo["gamma"], ppo["ent_coef"]) == (
        h.n_steps,
        h.batch_size,
        h.gamma,
        h.ent_coef,
    )
    assert ppo["policy_kwargs"]["activation_fn"] == "torch.nn.modules.activation.ReLU"
    assert "ConstantSchedule(val=0.2)" in ppo["clip_range"]  # SB3 turned it into a schedule; its repr says which
    assert not {"env", "policy", "tensorboard_log", "verbose"} & set(ppo)
    vgps_run = plan_runs(SUITES["fig5.5"], Path("/tmp/unused"), envs=["sb3_gps/ThesisSwimmer-v0"], algos=["vgps"])[0]
    vgps = constructor_settings(ALGORITHMS["vgps"].build(vgps_run, None))
    assert vgps["class"] == "sb3_gps.algos.variational.VariationalGPS"
    assert vgps["policy_action_std"] == VGPS_POLICY_ACTION_STD  # the class default is None (fitted)
    assert vgps["policy_fit_iterations"] == max(vgps_run.gps.policy_fit_iterations, VGPS_POLICY_FIT_ITERATIONS)
    assert vgps["marginals_with_motor_noise"] is True
    assert vgps["policy_kwargs"]["net_arch"] == list(vgps_run.gps.hidden)
    assert json.loads(json.dumps(ppo)) == ppo and json.loads(json.dumps(vgps)) == vgps
    assert jsonable({1: (np.float32(0.5), np.arange(3), np.zeros((10, 10)), Path("a/b"))}) == {
        "1": [0.5, [0, 1, 2], "array of shape [10, 10]", "a/b"]
    }


def test_train_on_gps_cost_runs_get_their_own_directories_and_reward(tmp_path, caplog):
    specs = plan_runs(SUITES["vs-ppo"], tmp_path, envs=["Swimmer-v5"], algos=["cgps", "ppo"], train_on_gps_cost=True)
    assert [s.key for s in specs] == ["vs-ppo/Swimmer-v5/cgps/seed0", "vs-ppo/Swimmer-v5/ppo-gpscost/seed0"]
    stock = plan_runs(SUITES["vs-ppo"], tmp_path, envs=["Swimmer-v5"], algos=["ppo"])[0]
    assert stock.run_dir != specs[1].run_dir
    venv = ALGORITHMS["ppo"].build(specs[1], None).get_env()
    # VecNormalize -> DummyVecEnv -> GPSCostReward -> Monitor (which so logs the stock return in rollout/)
    assert isinstance(venv.venv.envs[0], GPSCostReward)
    with caplog.at_level("WARNING"):
        ALGORITHMS["a2c"].build(replace(stock, env_id="HalfCheetah-v5"), None)
    assert "no rl-zoo3 A2C hyperparameters for HalfCheetah-v5" in caplog.text


def test_gps_runs_on_the_stock_cost_get_their_own_directories_and_cost(tmp_path):
    """The mirror of --train-on-gps-cost (issue 36, point 4): GPS runs trained on minus the stock reward."""
    from sb3_gps.costs import LocomotionCost, StockRewardCost

    specs = plan_runs(
        SUITES["vs-ppo"], tmp_path, envs=["Swimmer-v5"], algos=["cgps", "mpcgps", "ppo"], train_gps_on_stock_cost=True
    )
    assert [s.key for s in specs] == [
        "vs-ppo/Swimmer-v5/cgps-stockcost/seed0",
        "vs-ppo/Swimmer-v5/mpcgps-stockcost/seed0",
        "vs-ppo/Swimmer-v5/ppo/seed0",
    ]
    default = plan_runs(SUITES["vs-ppo"], tmp_path, envs=["Swimmer-v5"], algos=["cgps"])[0]
    assert default.run_dir != specs[0].run_dir
    for spec, expected in ((specs[0], StockRewardCost), (specs[1], StockRewardCost), (default, LocomotionCost)):
        model = ALGORITHMS[spec.algo].build(spec, None)
        assert isinstance(model.cost, expected), (spec.key, type(model.cost))
    # SB3 runs are untouched by the flag: the stock reward, no wrapper
    venv = ALGORITHMS["ppo"].build(specs[2], None).get_env()
    assert not isinstance(venv.venv.envs[0], GPSCostReward)


# ---------------------------------------------------------------------- evaluation
def test_evaluation_matches_a_replay_of_the_same_actions():
    """Zero actions on Hopper: the evaluation's return, cost, fall and velocity agree with replaying the actions
    through the env by hand (evaluation.replay_in_env) and with the GPS cost of that trajectory."""
    settings = EvalSettings(seeds=(1000,), max_steps=300, cost_horizon=200)
    summary = evaluate_predictor(lambda o: np.zeros(3), "Hopper-v5", settings)
    ep = summary.episodes[0]
    env = gym.make("Hopper-v5")
    env.reset(seed=1000)
    u = env.unwrapped
    x0 = np.concatenate([u.data.qpos, u.data.qvel, u.data.act])
    rep = replay_in_env(env, x0, np.zeros((300, 3)), seed=1000)
    env.close()
    cost = LocomotionCost.for_env("Hopper-v5")
    expected_cost = float(np.sum(cost.value(rep.states[:201], np.zeros((200, 3)))))
    assert ep.cost == pytest.approx(expected_cost, rel=1e-9)
    assert not rep.all_healthy and ep.fell and summary.fall_rate == 1.0
    assert ep.length == rep.steps_healthy + 1  # the step that becomes unhealthy terminates the episode
    assert ep.ret == pytest.approx(float(np.sum(rep.rewards[: ep.length])))
    assert ep.velocity == pytest.approx(float(np.mean(rep.x_velocity[: ep.length])))


def test_a_pendulum_that_terminates_falls():
    """The pendulums have no ``is_healthy``: their termination is their health check, so a dropped pole is a
    fall (it used to count as healthy, and the fall rate read 0 for episodes of 10-40 steps)."""
    summary = evaluate_predictor(lambda o: np.array([1.0]), "InvertedDoublePendulum-v5", FAST_EVAL)
    assert summary.fall_rate == 1.0
    assert all(e.fell and e.length < 50 for e in summary.episodes), [e.length for e in summary.episodes]
    steady = evaluate_predictor(lambda o: np.zeros(2), "Reacher-v5", replace(FAST_EVAL, max_steps=50, cost_horizon=50))
    assert steady.fall_rate == 0.0 and all(e.length == 50 for e in steady.episodes)
    env = gym.make("InvertedDoublePendulum-v5")
    rep = replay_in_env(env, np.concatenate([env.unwrapped.init_qpos, env.unwrapped.init_qvel]), np.ones((60, 1)))
    env.close()
    assert not rep.all_healthy and rep.steps_healthy < 50


def test_swimmer_never_falls_and_gps_cost_reward_is_minus_the_running_cost():
    summary = evaluate_predictor(lambda o: np.array([0.5, -0.5]), "Swimmer-v5", FAST_EVAL)
    assert summary.fall_rate == 0.0 and all(e.length == 200 for e in summary.episodes)
    env = GPSCostReward(gym.make("Swimmer-v5"))
    env.reset(seed=3)
    u = env.unwrapped
    X = [np.concatenate([u.data.qpos, u.data.qvel, u.data.act])]
    U = np.random.default_rng(0).uniform(-1, 1, (20, 2))
    rewards = []
    for a in U:
        _, r, _, _, info = env.step(a)
        rewards.append(r)
        X.append(np.concatenate([u.data.qpos, u.data.qvel, u.data.act]))
        assert "stock_reward" in info and info["stock_reward"] != r
    running = LocomotionCost.for_env("Swimmer-v5").value(np.array(X), U)[:-1]
    np.testing.assert_allclose(rewards, -running, rtol=1e-12)


# ---------------------------------------------------------------------- runs
def test_atomic_write_leaves_old_file_and_no_temp_on_failure(tmp_path):
    path = tmp_path / "r" / "result.json"
    write_json_atomic(path, {"a": 1})
    with pytest.raises(TypeError):
        write_json_atomic(path, {"a": object()})
    assert json.loads(path.read_text()) == {"a": 1}
    assert sorted(p.name for p in path.parent.iterdir()) == ["result.json"]


def test_report_statistics_and_files(tmp_path):
    def result(seed: int, ret: float) -> dict:
        h = [
            {
                "iteration": i,
                "env_steps": 10 * i,
                "sim_steps": 100 * i,
                "wall_s": float(i),
                "ret": ret * i,
                "cost": 5.0 - i,
                "fall_rate": 0.0,
                "velocity": 0.1,
                "episodes": 2,
            }
            for i in range(3)
        ]
        return {
            "spec": {"suite": "s", "env_id": "Swimmer-v5", "algo": "ppo", "seed": seed},
            "final": {"ret": ret, "cost": 2.0 * ret, "fall_rate": 0.0, "velocity": 0.1},
            "env_steps": 100,
            "sim_steps": 100,
            "train_wall_s": 3.0,
            "iterations": 3,
            "history": h,
        }

    results = [result(0, 1.0), result(1, 2.0), result(2, 10.0)]
    for r in results:
        write_json_atomic(tmp_path / "s" / "Swimmer-v5" / "ppo" / f"seed{r['spec']['seed']}" / "result.json", r)
    (row,) = summarize(results)
    assert row.seeds == 3
    assert row.stats["return"] == Stat(2.0, 1.5, 6.0)  # numpy's linear percentiles of 1, 2, 10
    assert row.stats["cost"].median == 4.0
    written = write_report(tmp_path)
    md = written["report.md"].read_text()
    assert "| s | Swimmer-v5 | ppo | 3 | 2 (4.5) |" in md
    csv_lines = written["summary.csv"].read_text().splitlines()
    assert len(csv_lines) == 2 and csv_lines[1].startswith("s,Swimmer-v5,ppo,3,2.0,1.5,6.0")
    assert json.loads(written["summary.json"].read_text())[0]["stats"]["return"]["q75"] == 6.0
    png = written["fig:s_Swimmer-v5.png"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_run_writes_tensorboard_and_resumes_without_rerunning(tmp_path, capsys):
    _tiny_suite("test-ppo", ("ppo",), Budget(wall_minutes=None, sim_steps=9000))
    out = tmp_path / "bench"
    assert main(["run", "test-ppo", "--out", str(out), "--no-progress"]) == 0
    spec = plan_runs(SUITES["test-ppo"], out)[0]
    res = load_result(spec)
    assert res is not None and res["stopped_by"] == "sim_steps"
    assert res["hyperparameters"]["class"] == "stable_baselines3.ppo.ppo.PPO"
    assert res["env_steps"] == res["sim_steps"] == 9000  # 4 envs: 2 rollouts of 4096, then 202 vec steps
    # periodic evaluations at the ends of the rollouts (>= 1000 env steps apart), then the final one on both seeds
    hist = res["history"]
    assert [p["episodes"] for p in hist] == [1, 1, 2] and hist[-1]["ret"] == res["final"]["ret"]
    assert [p["env_steps"] for p in hist] == [4096, 8192, 9000] and [p["iteration"] for p in hist] == [1, 2, 2]
    for axis, key in (("env_steps", "env_steps"), ("sim_steps", "sim_steps"), ("iteration", "iteration")):
        scalars = _scalars(spec.run_dir, axis)
        for tag in ("eval/return", "eval/cost", "eval/fall_rate", "eval/velocity", "time/wall_s"):
            assert [s for s, _ in scalars[tag]] == [p[key] for p in hist], (axis, tag)
        np.testing.assert_allclose([v for _, v in scalars["eval/cost"]], [p["cost"] for p in hist], rtol=1e-6)
    wall = _scalars(spec.run_dir, "wall_s")["eval/return"]
    assert [s for s, _ in wall] == [round(p["wall_s"]) for p in hist]
    train_dirs = list((spec.run_dir / "tb").glob("train_*"))
    assert len(train_dirs) == 1  # the algorithm's own SB3 logs
    mtime = spec.result_path.stat().st_mtime_ns
    # an interrupted second seed: a partial directory without result.json is cleared and run
    partial = spec.run_dir.parent / "seed1"
    partial.mkdir()
    (partial / "junk").write_text("x")
    capsys.readouterr()
    assert main(["run", "test-ppo", "--out", str(out), "--seeds", "2", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "2 runs, 1 finished earlier" in printed and "done earlier" in printed
    assert spec.result_path.stat().st_mtime_ns == mtime
    assert not (partial / "junk").exists() and (partial / "result.json").is_file()


@pytest.mark.slow
def test_wall_clock_budget_stops_the_run(tmp_path):
    suite = _tiny_suite("test-wall", ("ppo",), Budget(wall_minutes=0.05))
    spec = replace(plan_runs(suite, tmp_path)[0], evaluation=replace(FAST_EVAL, periodic_episodes=0))
    res = execute_run(spec)
    assert res["stopped_by"] == "wall_minutes"
    assert 3.0 <= res["train_wall_s"] < 15.0


@pytest.mark.slow
def test_jobs_run_in_parallel_processes(tmp_path):
    suite = _tiny_suite("test-jobs", ("ppo",), Budget(wall_minutes=None, sim_steps=1200))
    specs = plan_runs(suite, tmp_path, seeds=2)
    results = run_local(specs, jobs=2)
    assert [r["spec"]["seed"] for r in results] == [0, 1]
    assert all(load_result(s) is not None for s in specs)
    assert all(not r["skipped"] and r["env_steps"] >= 1200 for r in results)
    # two worker processes, not this one, each with one torch and one BLAS thread
    assert len({r["pid"] for r in results}) == 2 and os.getpid() not in {r["pid"] for r in results}
    assert all(
        r["threads"] == {"torch": 1, "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        for r in results
    )
    assert all(r["skipped"] for r in run_local(specs, jobs=2))


@pytest.mark.slow
def test_cut_down_smoke_suite_with_gps_and_report(tmp_path):
    """smoke, cut down: ConstrainedGPS (1 condition, horizon 30, 1 iteration) and PPO (1 rollout), then report.

    The wall-clock limit is the whole smoke suite's documented bound (its description: <= 10 minutes on 2 cores
    for every GPS algorithm and PPO, 3 iterations at horizon 100), not a tighter one: a run that reaches it fails
    the ``stopped_by == "max_iterations"`` check below. A 2-minute limit was reached once on a machine shared
    with other jobs, although the cut-down run needs about 40 s alone."""
    smoke = SUITES["smoke"]
    suite = register_suite(
        replace(
            smoke,
            name="test-smoke",
            algos=("cgps", "ppo"),
            budget=Budget(wall_minutes=10.0, max_iterations=1),
            evaluation=FAST_EVAL,
            gps=replace(smoke.gps, horizon=30, policy_fit_iterations=20),
        )
    )
    assert main(["run", "test-smoke", "--out", str(tmp_path), "--no-progress"]) == 0
    gps, ppo = (load_result(s) for s in plan_runs(suite, tmp_path))
    assert gps is not None and ppo is not None
    assert gps["iterations"] == 1 and gps["stopped_by"] == "max_iterations"
    assert gps["sim_steps"] > gps["env_steps"] > 0  # MPC, finite differences and line searches simulate more
    assert np.isfinite(gps["extra"]["guiding_cost"])
    # one rollout of 4 envs x 1024 steps, and the first vec step of the next, at which the budget stops it
    assert ppo["sim_steps"] == ppo["env_steps"] == 4 * 1024 + 4 and ppo["iterations"] == 1
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (train,) = (tmp_path / suite.name / "Swimmer-v5" / "cgps" / "seed0" / "tb").glob("train_*")
    acc = EventAccumulator(str(train))
    acc.Reload()
    assert "gps/iteration" in acc.Tags()["scalars"] and "time/sim_steps" in acc.Tags()["scalars"]
    assert main(["report", str(tmp_path)]) == 0
    md = (tmp_path / "report" / "report.md").read_text()
    assert "| test-smoke | Swimmer-v5 | cgps | 1 |" in md and "| test-smoke | Swimmer-v5 | ppo | 1 |" in md
    assert (tmp_path / "report" / "test-smoke_Swimmer-v5.png").is_file()


@pytest.mark.slow
def test_ray_executor_on_a_local_cluster(tmp_path):
    ray = pytest.importorskip("ray")
    from sb3_gps.bench.ray_executor import run_ray

    suite = _tiny_suite("test-ray", ("ppo",), Budget(wall_minutes=None, sim_steps=1200))
    specs = plan_runs(suite, tmp_path, seeds=2)
    try:
        ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})
        results = run_ray(specs)
    finally:
        ray.shutdown()
    assert [r["spec"]["seed"] for r in results] == [0, 1]
    assert all(load_result(s) is not None and not r["skipped"] for s, r in zip(specs, results, strict=True))
