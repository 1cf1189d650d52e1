"""The benchmark's thesis suites (fig5.4, fig5.5): the registered baselines and ISGPS variants build the right
models, the hidden-unit sweep axis, the thesis' training-start evaluation, and a cut-down fig5.4 run."""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

from sb3_gps import ISGPS, TBDP, CostWeighted, DAgger, PolicyGradient
from sb3_gps.bench.cli import main
from sb3_gps.bench.config import Budget, EvalSettings, RunSpec
from sb3_gps.bench.evaluation import evaluate_training_start
from sb3_gps.bench.registry import ALGORITHMS, SUITES, register_suite
from sb3_gps.bench.runner import load_result, plan_runs

NEW = {
    "pg": PolicyGradient,
    "dagger": DAgger,
    "dagger-weighted": DAgger,
    "cost-weighted": CostWeighted,
    "tbdp": TBDP,
    "isgps-unregularized": ISGPS,
    "isgps-nonguided": ISGPS,
    "isgps-restart": ISGPS,
    "single-example": ISGPS,
    "isgps-adapted": ISGPS,
}


def test_list_shows_the_baselines_and_thesis_suites(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in (*NEW, "fig5.4", "fig5.5", "sb3_gps/ThesisHopper-v0", "hidden units swept over 5, 10, 20, 50, 100"):
        assert name in out, name


def test_thesis_suites_plan_the_issues_settings_and_the_hidden_sweep(tmp_path):
    f54, f55 = SUITES["fig5.4"], SUITES["fig5.5"]
    assert set(f54.algos) == {
        "isgps",
        "isgps-unregularized",
        "isgps-nonguided",
        "isgps-restart",
        "single-example",
        "pg",
        "dagger",
    }
    assert set(f55.algos) == {"cgps", "vgps", "isgps", "isgps-adapted", "cost-weighted", "dagger-weighted"}
    for s in (f54, f55):
        assert all(e.startswith("sb3_gps/Thesis") for e in s.envs) and s.gps.horizon == 500
        assert s.gps.rollouts == 10 and s.gps.n_samples == 40 and s.evaluation.training_start_samples == 10
    assert f55.gps.cost_weighted_rollouts == 1000
    runs = plan_runs(f55, tmp_path, envs=["sb3_gps/ThesisSwimmer-v0"], algos=["cgps"], seeds=1)
    assert [r.gps.hidden for r in runs] == [(5,), (10,), (20,), (50,), (100,)]
    assert [r.label for r in runs] == ["cgps-h5", "cgps-h10", "cgps-h20", "cgps-h50", "cgps-h100"]
    assert len({r.run_dir for r in runs}) == 5
    assert [r.label for r in plan_runs(f54, tmp_path, algos=["pg"], seeds=1)] == ["pg"] * 3


@pytest.mark.parametrize("name", sorted(NEW))
def test_registered_baselines_build_their_class_with_the_suite_settings(name):
    gps = replace(SUITES["fig5.4"].gps, hidden=(7,))
    run = RunSpec(suite="t", env_id="sb3_gps/ThesisSwimmer-v0", algo=name, seed=3, budget=Budget(), gps=gps, threads=1)
    model = ALGORITHMS[name].build(run, None)
    assert type(model) is NEW[name] and model.horizon == 500 and model.n_conditions == 1 and model.seed == 3
    assert model.policy.net_arch == [7]
    flags = {
        "pg": {"n_rollouts": 10},
        "dagger": {"n_rollouts": 10, "n_guiding_samples": 40, "weighted": False},
        "dagger-weighted": {"weighted": True},
        "cost-weighted": {"n_rollouts": 1000},
        "isgps-unregularized": {"regularized": False, "guided": True, "pretraining": "guiding"},
        "isgps-nonguided": {
            "adaptive_guiding": False,
            "guided": False,
            "pretraining": "guiding",
            "policy_rollouts": 10,
            "n_samples": 40,
        },
        "isgps-restart": {"restart_distribution": True, "guided": True},
        "single-example": {"guided": False, "pretraining": "example"},
        "isgps-adapted": {"adaptive_guiding": True, "regularized": True, "adaptive_samples": 10, "n_samples": 40},
        "tbdp": {},
    }[name]
    for k, v in flags.items():
        assert getattr(model, k) == v, k


@pytest.mark.parametrize(("cap", "anneal"), [(40, 20), (150, 50), (None, 50), (1, 1)])
def test_vgps_is_built_with_the_bench_policy_std_and_anneals_by_half_an_iteration_cap(cap, anneal):
    from sb3_gps import VariationalGPS
    from sb3_gps.bench.registry import VGPS_POLICY_ACTION_STD, VGPS_POLICY_FIT_ITERATIONS

    budget = Budget(wall_minutes=30.0, max_iterations=cap)
    gps = SUITES["fig5.5"].gps
    run = RunSpec(suite="t", env_id="sb3_gps/ThesisSwimmer-v0", algo="vgps", seed=3, budget=budget, gps=gps)
    model = ALGORITHMS["vgps"].build(run, None)
    assert type(model) is VariationalGPS and model.horizon == 500 and model.n_training_states == 5
    assert model.policy_action_std == VGPS_POLICY_ACTION_STD and not model.learn_policy_covariance
    assert model.anneal_iterations == anneal and model.marginals_with_motor_noise
    assert model.policy_fit_iterations == max(gps.policy_fit_iterations, VGPS_POLICY_FIT_ITERATIONS) == 300
    assert model.alpha(anneal) == pytest.approx(0.1) and model.alpha(0) == pytest.approx(1.0)


def test_training_start_evaluation_starts_every_sample_at_the_training_state_with_its_own_noise():
    settings = EvalSettings(seeds=(1000,), max_steps=40, cost_horizon=40, training_start_samples=3)
    env = gym.make("sb3_gps/ThesisHopper-v0")
    obs0, _ = env.reset(seed=0)
    seen = []

    def zero(obs):
        seen.append(np.array(obs))
        return np.zeros(3)

    noisy = evaluate_training_start(zero, "sb3_gps/ThesisHopper-v0", settings)
    # Every episode runs its 40 steps (the physics continues after a fall), so episode k starts at call 40 k.
    assert len(seen) == 3 * 40
    for k in range(3):
        np.testing.assert_array_equal(seen[40 * k], obs0)
    costs = [e.cost for e in noisy.episodes]
    assert [e.seed for e in noisy.episodes] == [5000, 5001, 5002] and len(set(costs)) == 3  # motor noise differs
    quiet = [e.cost for e in evaluate_training_start(lambda o: np.zeros(3), "Hopper-v5", settings).episodes]
    assert quiet[0] == quiet[1] == quiet[2]  # no noise in the stock env: the same episode
    with pytest.raises(ValueError, match="training_start_samples is 0"):
        evaluate_training_start(zero, "Hopper-v5", replace(settings, training_start_samples=0))


def test_cut_down_fig54_run_of_the_policy_gradient_reports_the_training_start(tmp_path):
    fig = SUITES["fig5.4"]
    suite = register_suite(
        replace(
            fig,
            name="test-fig5.4",
            envs=("sb3_gps/ThesisSwimmer-v0",),
            algos=("pg",),
            seeds=1,
            budget=Budget(wall_minutes=2.0, max_iterations=1),
            evaluation=replace(
                fig.evaluation,
                seeds=(1000,),
                max_steps=30,
                cost_horizon=30,
                training_start_samples=2,
                periodic_episodes=0,
            ),
            gps=replace(fig.gps, horizon=30, rollouts=3),
        )
    )
    # --hidden makes the hidden units a sweep axis of any suite (here one point).
    assert main(["run", "test-fig5.4", "--out", str(tmp_path), "--no-progress", "--hidden", "4"]) == 0
    (spec,) = plan_runs(replace(suite, hidden_sweep=(4,)), tmp_path)
    assert spec.label == "pg-h4" and spec.gps.hidden == (4,)
    result = load_result(spec)
    assert result is not None and result["iterations"] == 1 and result["spec"]["gps"]["hidden"] == [4]
    assert result["env_steps"] == 30 * (1 + 3) == result["sim_steps"]
    assert "guiding_cost" not in result["extra"]
    start, last = result["extra"]["training_start"], result["extra"]["training_start_last"]
    assert len(start["episodes"]) == 2 and np.isfinite(start["cost"])
    assert len(last["episodes"]) == 2 and np.isfinite(last["cost"])
    assert [e["seed"] for e in last["episodes"]] == [e["seed"] for e in start["episodes"]]  # the same noise
    if result["policy_kept"]["position"] == result["iterations"]:  # the kept policy is the last one
        assert last["cost"] == start["cost"]
    assert main(["report", str(tmp_path)]) == 0
    md = (tmp_path / "report" / "report.md").read_text()
    assert "cost from training start | last policy from training start |" in md
    (row,) = [line for line in md.splitlines() if line.startswith("| test-fig5.4 | sb3_gps/ThesisSwimmer-v0 | pg-h4 |")]
    assert row.rstrip(" |").endswith(f"{start['cost']:.3g} (0) | {last['cost']:.3g} (0)")
    assert (tmp_path / "report" / "test-fig5.4_sb3_gps_ThesisSwimmer-v0.png").is_file()
