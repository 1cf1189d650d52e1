"""Smoke test of the driving experiment at toy sizes, through each of its entry points.

``sb3-gps-bench ioc-driving`` (:mod:`sb3_gps.bench.cli`), ``benchmarks/ioc_experiments.py driving`` and
``benchmarks/ioc_driving.py`` all run :mod:`sb3_gps.bench.ioc_driving`. One quick run through the CLI (a
module-scoped fixture) serves the tests of its outputs, of the script's rerun on its demos and of the thin
script's ``--report-only``.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
from _scripts import load_script

from sb3_gps.bench import cli, ioc_driving
from sb3_gps.bench.ioc_driving import cross_validation

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
STYLES = ("aggressive", "evasive", "tailgater")
# One GP noise: the choice between several (cross-validation) has its own test.
QUICK = "--n-train 2 --n-holdout 1 --horizon 20 --models linear gp --quick --gp-noise 1".split()


def _load(name: str) -> ModuleType:
    """A script of ``benchmarks/``, a fresh copy under its own name."""
    return load_script(name, f"{name}_driving_test")


def _via_cli(argv: list[str]) -> object:
    return cli.main(["ioc-driving", *argv])


def _via_experiments_script(argv: list[str]) -> object:
    return _load("ioc_experiments").main(["driving", *argv])


def _via_driving_script(argv: list[str]) -> object:
    return _load("ioc_driving").main(argv)


ENTRY_POINTS: dict[str, Callable[[list[str]], object]] = {
    "cli": _via_cli,
    "ioc_experiments.py": _via_experiments_script,
    "ioc_driving.py": _via_driving_script,
}


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The output folder of one quick run of ``sb3-gps-bench ioc-driving`` (all styles, both models)."""
    out = tmp_path_factory.mktemp("ioc-driving") / "driving"
    assert cli.main(["ioc-driving", *QUICK, "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_cli_subcommand_writes_its_outputs(quick_run: Path) -> None:
    out = quick_run
    results = json.loads((out / "results.json").read_text())
    assert set(results["styles"]) == set(STYLES)
    assert results["settings"]["n_train"] == 2 and results["settings"]["horizon_steps"] == 20
    gp_settings = results["settings"]["gp"]
    assert gp_settings["inducing_selection"] == "even" and gp_settings["input_noise_selection_base"] == "fold"
    for entry in results["styles"].values():
        model = entry["models"]["linear"]
        assert "error" not in entry["models"]["gp"]
        assert model["classified_as"] in results["styles"]
        assert set(model["within_tolerance"]) == {"speed", "time_behind", "time_front"}
        assert model["stats"]["n_paths"] == 1
    rows = list(csv.DictReader((out / "stats.csv").open()))
    assert len(rows) == 9  # holdout, linear and GP per style
    table = (out / "table.md").read_text()
    assert "| aggressive | learned (GP) |" in table and "|  | learned (linear) |" in table
    assert (out / "fig47_linear.png").stat().st_size > 1000 and (out / "fig47_gp.png").stat().st_size > 1000
    assert sorted(p.name for p in (out / "demos").iterdir()) == sorted(
        f"{s}_{k}.npz" for s in STYLES for k in ("train", "holdout")
    )
    assert sorted(p.name for p in out.glob("*.gif")) == [f"{s}.gif" for s in STYLES]


@pytest.mark.slow
def test_script_rerun_reads_the_demos_back_and_gives_the_same_table(
    quick_run: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "driving"
    shutil.copytree(quick_run / "demos", out / "demos")
    caplog.set_level(logging.INFO, logger=ioc_driving.__name__)
    assert _via_experiments_script([*QUICK, "--no-gif", "--out", str(out)]) == []
    read = [r.getMessage() for r in caplog.records if "demos read from" in r.getMessage()]
    assert len(read) == 2 * len(STYLES)  # training and holdout demos of each style, none driven again
    first = (quick_run / "table.md").read_text()
    assert (out / "table.md").read_text() == first
    assert first in capsys.readouterr().out
    assert not list(out.glob("*.gif"))


@pytest.mark.slow
def test_a_run_of_one_style_drives_the_same_demos_as_a_run_of_all(
    quick_run: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    out = tmp_path / "driving"
    (out / "demos").mkdir(parents=True)
    for name in ("tailgater_train.npz", "tailgater_holdout.npz"):
        shutil.copy(quick_run / "demos" / name, out / "demos" / name)
    caplog.set_level(logging.INFO, logger=ioc_driving.__name__)
    _via_cli([*QUICK, "--styles", "tailgater", "--models", "linear", "--no-gif", "--out", str(out)])
    messages = [r.getMessage() for r in caplog.records]
    # The cache is reused only if the demonstrator, driving again with the run's noise seed, gives its first demo.
    assert sum("demos read from" in m for m in messages) == 2
    assert not any("demos driven" in m or "another demonstrator" in m for m in messages)


@pytest.mark.slow
def test_report_only_rebuilds_the_table_from_results_json(quick_run: Path, tmp_path: Path) -> None:
    shutil.copy(quick_run / "results.json", tmp_path / "results.json")
    results = _via_driving_script(["--report-only", "--out", str(tmp_path)])
    assert isinstance(results, dict) and set(results["styles"]) == set(STYLES)
    assert (tmp_path / "table.md").read_text() == (quick_run / "table.md").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json", "stats.csv", "table.md"]


@pytest.mark.parametrize("entry", ENTRY_POINTS, ids=str)
def test_unknown_style_is_rejected(entry: str, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown driving style 'calm'"):
        ENTRY_POINTS[entry](["--styles", "calm", "--out", str(tmp_path)])
    assert not any(tmp_path.iterdir())


def test_missing_plotting_packages_name_the_bench_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "imageio", None)  # None in sys.modules: the import raises ImportError
    with pytest.raises(ModuleNotFoundError, match=r"needs imageio .*pip install sb3-gps\[bench\]"):
        _via_cli(["--styles", "evasive", "--out", str(tmp_path / "out")])
    assert not any(tmp_path.iterdir())
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(ModuleNotFoundError, match=r"needs matplotlib .*pip install sb3-gps\[bench\]"):
        _via_cli(["--no-gif", "--out", str(tmp_path / "out")])
    assert not any(tmp_path.iterdir())


def test_cli_subcommand_has_exactly_the_experiments_options(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["ioc-driving", "--help"])
    assert exc.value.code == 0
    help_text = " ".join(capsys.readouterr().out.split())  # argparse wraps the help lines
    options = {o for a in ioc_driving.build_parser()._actions for o in a.option_strings}
    assert {"--styles", "--models", "--quick", "--out", "--report-only"} <= options
    for option in options:
        assert option in help_text
    assert str(ioc_driving.DEFAULT_OUT) in help_text and "relative to the working directory" in help_text
    with pytest.raises(SystemExit) as exc:
        cli.main(["ioc-driving", "--no-such-option"])
    assert exc.value.code == 2


def test_list_mentions_the_driving_experiment(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["list"]) == 0
    assert "ioc-driving" in capsys.readouterr().out


@pytest.mark.slow
def test_gp_noise_is_chosen_by_cross_validation_on_the_training_demos(tmp_path: Path) -> None:
    out = tmp_path / "driving"
    argv = ["--styles", "tailgater", "--n-train", "4", "--n-holdout", "1", "--horizon", "20", "--quick"]
    _via_cli([*argv, "--gp-noise", "0.3", "10", "--no-gif", "--out", str(out)])
    results = json.loads((out / "results.json").read_text())
    assert results["settings"]["gp"]["input_noise_candidates"] == [0.3, 10.0]
    gp = results["styles"]["tailgater"]["models"]["gp"]
    records = gp["gp_input_noise_selection"]
    assert [r["input_noise"] for r in records] == [0.3, 10.0]
    # Recomputed here: each candidate's pooled validation paths against all 4 training demos.
    train = ioc_driving.DrivingDemos.load(out / "demos" / "tailgater_train.npz")
    reference = ioc_driving.path_stats(train.pairs(), train.scenario, train.dt)
    for r in records:
        assert not r["failed"] and r["stats"]["n_paths"] == 4
        ratios = ioc_driving.tolerance_ratios(ioc_driving.PathStats(**r["stats"]), reference)
        assert ratios == pytest.approx(r["tolerance_ratios"]) and r["score"] == pytest.approx(max(ratios.values()))
    best = min(records, key=lambda r: (r["score"], sum(r["tolerance_ratios"].values())))
    assert gp["gp_input_noise"] == best["input_noise"]


@pytest.mark.slow
def test_the_results_do_not_depend_on_the_number_of_jobs(tmp_path: Path) -> None:
    import numpy as np

    # Two candidates on fold bases: the demo sets, both folds' linear bases, the 2 x 2 fold fits and the holdout
    # paths all go through the pool.
    argv = ["--styles", "tailgater", "--n-train", "4", "--n-holdout", "2", "--horizon", "20", "--quick", "--no-gif"]
    runs = {}
    for jobs in (1, 2):
        _via_cli([*argv, "--gp-noise", "0.3", "10", "--jobs", str(jobs), "--out", str(tmp_path / f"jobs{jobs}")])
        runs[jobs] = json.loads((tmp_path / f"jobs{jobs}" / "results.json").read_text())
    assert runs[1]["settings"]["jobs"] == 1 and runs[2]["settings"]["jobs"] == 2
    gp = runs[2]["styles"]["tailgater"]["models"]["gp"]
    assert [r["input_noise"] for r in gp["gp_input_noise_selection"]] == [0.3, 10.0]
    assert all(not r["failed"] for r in gp["gp_input_noise_selection"])
    # Exactly: the same floats in every process.
    assert ioc_driving.without_timings(runs[2]) == ioc_driving.without_timings(runs[1])
    assert (tmp_path / "jobs2" / "table.md").read_text() == (tmp_path / "jobs1" / "table.md").read_text()
    for name in ("tailgater_train.npz", "tailgater_holdout.npz"):
        one, two = (ioc_driving.DrivingDemos.load(tmp_path / f"jobs{j}" / "demos" / name) for j in (1, 2))
        assert np.array_equal(one.obs, two.obs) and np.array_equal(one.acts, two.acts)


def test_bad_jobs_are_rejected_before_anything_is_written(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="--jobs must be positive"):
        _via_cli(["--jobs", "0", "--out", str(tmp_path)])
    assert not any(tmp_path.iterdir())


def test_bad_gp_noise_options_are_rejected_before_anything_is_written(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="--gp-noise values must be positive"):
        _via_cli(["--gp-noise", "1", "-2", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="needs --cv-folds and --n-train of at least 2"):
        _via_cli(["--gp-noise", "1", "3", "--cv-folds", "1", "--out", str(tmp_path)])
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
@pytest.mark.parametrize("with_base", [True, False], ids=["training-base", "fold-bases"])
def test_cross_validation_fits_the_folds_gps_on_the_base_it_is_given(
    with_base: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import numpy as np

    scenario, dyn = ioc_driving.Scenario.from_seed(0), ioc_driving.DrivingDynamics()
    x0s = ioc_driving.sample_initial_states(scenario, np.random.default_rng(0), 4)
    pairs = ioc_driving.get_demos("tailgater", scenario, x0s, 20, 0, tmp_path / "demos.npz", 0.03).pairs()
    features = [*ioc_driving.driving_state_features(scenario), *ioc_driving.driving_action_features()]
    n_linear = sum(f.size for f in features)
    base = ioc_driving.LinearBase(np.linspace(1.0, 2.0, n_linear), 7.0) if with_base else None
    made: list[dict[str, Any]] = []
    real = ioc_driving.make_learner

    def recording(model: str, *args: object, **kwargs: object) -> ioc_driving.LocalIOC:
        made.append({"model": model, **kwargs})
        return real(model, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(cross_validation, "make_learner", recording)  # where select_gp_noise looks it up
    s2, records = ioc_driving.select_gp_noise(
        "tailgater", pairs, scenario, dyn, [0.3, 10.0], 2, quick=True, base=base, inducing_selection="farthest"
    )
    linear = [m for m in made if m["model"] == "linear"]
    gps = [m for m in made if m["model"] == "gp"]
    assert len(linear) == (0 if with_base else 2)  # one refit per fold without a base
    assert len(gps) == 4 and all(m["inducing_selection"] == "farthest" for m in gps)
    if base is not None:
        assert all(np.array_equal(m["warm_start"], base.weights) and m["output_scale"] == 7.0 for m in gps)
    else:  # each fold's GP sits on that fold's linear fit, not on a common base
        assert not np.array_equal(gps[0]["warm_start"], gps[2]["warm_start"])
    assert s2 in (0.3, 10.0) and [r["input_noise"] for r in records] == [0.3, 10.0]


def test_demo_cache_is_reused_only_for_the_same_demonstrator(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    import numpy as np

    scenario = ioc_driving.Scenario.from_seed(0)
    x0s = ioc_driving.sample_initial_states(scenario, np.random.default_rng(0), 2)
    path = tmp_path / "demos.npz"
    caplog.set_level(logging.INFO, logger=ioc_driving.__name__)
    first = ioc_driving.get_demos("evasive", scenario, x0s, 15, 5, path, 0.03)
    again = ioc_driving.get_demos("evasive", scenario, x0s, 15, 5, path, 0.03)
    assert np.array_equal(again.acts, first.acts)
    assert sum("demos read from" in r.getMessage() for r in caplog.records) == 1
    # Another noise seed or level drives them again, and the file then holds the new demos.
    for seed, noise in ((6, 0.03), (6, 0.0)):
        caplog.clear()
        redriven = ioc_driving.get_demos("evasive", scenario, x0s, 15, seed, path, noise)
        assert any("driven by another demonstrator" in r.getMessage() for r in caplog.records)
        assert not np.array_equal(redriven.acts, first.acts)
        assert np.array_equal(ioc_driving.DrivingDemos.load(path).acts, redriven.acts)


def test_the_off_road_weight_is_held_nonnegative_in_both_models() -> None:
    from sb3_gps.ioc.features import feature_labels

    scenario, dyn = ioc_driving.Scenario.from_seed(0), ioc_driving.DrivingDynamics()
    features = [*ioc_driving.driving_state_features(scenario), *ioc_driving.driving_action_features()]
    labels = feature_labels(features)
    for model in ("linear", "gp"):
        ioc = ioc_driving.make_learner(model, dyn, scenario)
        assert [labels[i] for i in ioc.nonnegative_weights] == ["2:off road"]
