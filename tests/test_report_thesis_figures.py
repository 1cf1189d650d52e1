"""``sb3-gps-bench report`` on thesis runs (issue 35, point 7 and the bars of points 3-4): the thesis-layout
figure, the GIFs, and the table of every run against its suite's pass mark, from synthetic results."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

import sb3_gps  # noqa: F401  (registers the thesis models)
from sb3_gps.bench.registry import SUITES, ThesisBar, register_suite
from sb3_gps.bench.report import bar_verdict, plot_thesis_figures, thesis_rows, write_report
from sb3_gps.bench.runner import EPISODE_FILE, write_json_atomic

HOPPER = "sb3_gps/ThesisHopper-v0"
T = 12


def _thesis(healthy: int, cost: float, example: float | None, guiding: float | None, iterations: int) -> dict:
    torque = [1.0 + 0.1 * t for t in range(T)]
    samples = {"torque_mean": torque, "torque_std": [0.2] * T, "cost_std": 5.0, "episodes": 10}
    return {
        "horizon": T,
        "policy": {**samples, "healthy_episodes": healthy, "cost_mean": cost, "costs": [cost] * 10},
        "held_out": {"seeds": list(range(1000, 1010)), "episodes": 10, "falls": 3, "fall_rate": 0.3},
        "initial_example": None if example is None else {"cost": example, "torque": torque},
        "guiding_samples": None if guiding is None else {**samples, "cost_mean": guiding, "healthy_episodes": 8},
        "cost_ratio_initial_example": None if example is None else cost / example,
        "cost_ratio_guiding": None if guiding is None else cost / guiding,
        "curve": [{"iteration": i, "cost_mean": 3 * cost / (i + 1), "episodes": 10} for i in range(iterations + 1)],
        "episode_file": EPISODE_FILE,
    }


def _result(suite: str, algo: str, seed: int, thesis: dict | None) -> dict:
    return {
        "spec": {"suite": suite, "env_id": HOPPER, "algo": algo, "seed": seed, "label": algo},
        "final": {"ret": 1.0, "cost": 2.0, "fall_rate": 0.3, "velocity": 0.5},
        "env_steps": 100,
        "sim_steps": 1000,
        "train_wall_s": 3.0,
        "iterations": 3,
        "history": [
            {
                "iteration": 3,
                "env_steps": 100,
                "sim_steps": 1000,
                "wall_s": 3.0,
                "ret": 1.0,
                "cost": 2.0,
                "fall_rate": 0.3,
                "velocity": 0.5,
                "episodes": 10,
            }
        ],
        "extra": {} if thesis is None else {"thesis": thesis},
    }


def _hopper_states() -> np.ndarray:
    env = gym.make(HOPPER)
    env.reset(seed=0)
    u = env.unwrapped
    states = [np.concatenate([u.data.qpos, u.data.qvel])]
    for _ in range(T):
        u.step(np.zeros(3))
        states.append(np.concatenate([u.data.qpos, u.data.qvel]))
    env.close()
    return np.array(states)


@pytest.fixture
def bar_suite():
    return register_suite(replace(SUITES["fig5.4"], name="test-thesis-report"))


def _write_runs(root: Path, suite: str) -> list[dict]:
    results = [
        _result(suite, "isgps", 0, _thesis(10, 105.0, 100.0, 90.0, 3)),  # passes: 10/10, 1.05x
        _result(suite, "isgps", 1, _thesis(8, 120.0, 100.0, 90.0, 2)),  # fails both
        _result(suite, "pg", 0, _thesis(2, 400.0, None, None, 3)),  # no mark binds pg, no distributions
    ]
    states = _hopper_states()
    for r in results:
        run_dir = root / suite / HOPPER / r["spec"]["algo"] / f"seed{r['spec']['seed']}"
        write_json_atomic(run_dir / "result.json", r)
        np.savez_compressed(run_dir / EPISODE_FILE, states=states, actions=np.zeros((T, 3)), noise_seed=5000)
    return results


def test_report_draws_the_thesis_figure_gifs_and_checks_the_bars(tmp_path, bar_suite, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "egl")  # headless MuJoCo rendering (osmesa fails on this machine)
    _write_runs(tmp_path, bar_suite.name)
    written = write_report(tmp_path)
    name = f"thesis_{bar_suite.name}_sb3_gps_ThesisHopper-v0.png"
    assert written[f"fig:{name}"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    gifs = sorted(k for k in written if k.startswith("gif:"))
    assert gifs == [
        f"gif:{bar_suite.name}_sb3_gps_ThesisHopper-v0_isgps_seed0.gif",
        f"gif:{bar_suite.name}_sb3_gps_ThesisHopper-v0_isgps_seed1.gif",
        f"gif:{bar_suite.name}_sb3_gps_ThesisHopper-v0_pg_seed0.gif",
    ]
    with Image.open(written[gifs[0]]) as gif:
        assert gif.n_frames == len(range(0, T + 1, 5))  # every 5th of the T + 1 states
    md = written["report.md"].read_text()
    assert "## The thesis' measures" in md
    key = f"| {bar_suite.name}/{HOPPER}/"
    rows = {line.split(" | ")[0][len(key) :]: line for line in md.splitlines() if line.startswith(key)}
    assert rows["isgps/seed0"].endswith("| 10/10 | 105 | 1.05 | 1.17 | 90 (±10) | 0.30 | pass |")
    assert rows["isgps/seed1"].endswith("| fail: healthy 8/10 < 90%; cost 1.2x the initial example > 1.1x |")
    assert rows["pg/seed0"].endswith("| 2/10 | 400 | nan | nan | nan (±nan) | 0.30 |  |")
    with written["thesis.csv"].open() as f:
        lines = list(csv.DictReader(f))
    assert [(r["algo"], r["seed"], r["verdict"]) for r in lines][0] == ("isgps", "0", "pass")
    assert float(lines[0]["ratio_guiding"]) == pytest.approx(105.0 / 90.0)


def test_bar_verdicts_against_the_guiding_samples_and_without_a_reference():
    bars = (ThesisBar(("cgps", "vgps"), "guiding_samples", 1.2),)
    ok = _result("s", "cgps", 0, _thesis(9, 107.0, 100.0, 90.0, 1))  # 9/10 is enough; 1.19x the guiding
    assert bar_verdict(ok, bars) == "pass"
    missing = _result("s", "vgps", 0, _thesis(10, 100.0, 100.0, None, 1))
    assert bar_verdict(missing, bars) == "fail: no guiding samples cost"
    assert bar_verdict(_result("s", "isgps", 0, _thesis(0, 1e9, 1.0, 1.0, 1)), bars) == ""
    with pytest.raises(ValueError, match="max_cost_ratio"):
        ThesisBar(("isgps",), "initial_example", 0.0)
    with pytest.raises(ValueError, match="min_healthy_fraction"):
        ThesisBar(("isgps",), "initial_example", 1.1, min_healthy_fraction=1.5)


def test_the_thesis_suites_carry_the_issues_bars():
    (b54,) = SUITES["fig5.4"].bars
    (b55,) = SUITES["fig5.5"].bars
    assert (b54.algos, b54.reference, b54.max_cost_ratio, b54.min_healthy_fraction) == (
        ("isgps",),
        "initial_example",
        1.1,
        0.9,
    )
    assert (b55.algos, b55.reference, b55.max_cost_ratio) == (("cgps", "vgps"), "guiding_samples", 1.2)


def test_runs_without_the_thesis_measure_get_no_thesis_figure(tmp_path):
    results = [_result("plain", "ppo", 0, None)]
    assert plot_thesis_figures(results, tmp_path) == [] and thesis_rows(results) == []
    write_json_atomic(tmp_path / "plain" / HOPPER / "ppo" / "seed0" / "result.json", results[0])
    written = write_report(tmp_path)
    assert "thesis.csv" not in written and not any(k.startswith(("gif:", "fig:thesis_")) for k in written)
    assert "## The thesis' measures" not in written["report.md"].read_text()


def test_a_hidden_unit_sweep_gets_a_figure_per_size_and_the_sweep_figure(tmp_path):
    results = []
    for h in (5, 50):
        for algo in ("cgps", "vgps"):
            r = _result("sweep", f"{algo}-h{h}", 0, _thesis(10, 100.0 + h, 100.0, 90.0, 2))
            r["spec"].update(algo=algo, variant=f"h{h}")
            results.append(r)
    paths = sorted(p.name for p in plot_thesis_figures(results, tmp_path))
    assert paths == [
        "thesis_sweep_sb3_gps_ThesisHopper-v0_h5.png",
        "thesis_sweep_sb3_gps_ThesisHopper-v0_h50.png",
        "thesis_sweep_sb3_gps_ThesisHopper-v0_hidden.png",
    ]
    assert all((tmp_path / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in paths)
