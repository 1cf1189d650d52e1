"""Smoke test of benchmarks/ioc_experiments.py: every subcommand end to end on a tiny configuration."""

from __future__ import annotations

import csv
import hashlib
import math
from pathlib import Path
from types import ModuleType
from typing import Any

import _scripts
import numpy as np
import pytest

from sb3_gps.ioc import IOCOptimizationError

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "ioc_experiments.py"


def load_script(fitted: dict[tuple[Any, ...], Any] | None = None) -> ModuleType:
    """Import the script as a module (benchmarks/ is not a package).

    :param fitted: if given, a cache of learned costs that the script's fits go through (see :func:`fitted`).
    """
    module = _scripts.load_script(SCRIPT)
    if fitted is not None:
        real = module.make_learner

        def make_learner(method: str, env: Any, features: str, quick: bool, gp_noise: float | None = None) -> Any:
            fit = real(method, env, features, quick, gp_noise)
            # Everything the fit depends on: the method, the dynamics and features it is built on, the
            # baselines' discretization (quick) and the GP's input noise (unused by the other methods).
            problem = (method, repr(env.dynamics()), repr(env.ioc_features(features)), quick)
            problem += (gp_noise if method == "gp" else None,)

            def cached_fit(demos: list[tuple[np.ndarray, np.ndarray]]) -> Any:
                key = (*problem, _digest(demos))
                if key not in fitted:
                    fitted[key] = fit(demos)
                return fitted[key]

            return cached_fit

        module.make_learner = make_learner
    return module


def _digest(demos: list[tuple[np.ndarray, np.ndarray]]) -> str:
    """SHA-256 of the demonstrations' shapes and values."""
    h = hashlib.sha256()
    for pair in demos:
        for a in pair:
            a = np.ascontiguousarray(a, dtype=np.float64)
            h.update(repr(a.shape).encode())
            h.update(a.tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def fitted() -> dict[tuple[Any, ...], Any]:
    """Costs learned in this module, by the fit's inputs. A fit is deterministic in them, and the tests repeat
    some with identical inputs (fig44's two settings in both slow tests; fig45's grid fit is fig46's 2-link
    fit, both on the same 2-link examples): each is fitted once, by the first test that needs it, and a test
    run alone fits everything it uses. A failed fit is not cached."""
    return {}


@pytest.mark.slow
def test_every_subcommand_writes_csv_plots_and_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], fitted: dict[tuple[Any, ...], Any]
) -> None:
    script = load_script(fitted)
    tiny = ["--quick", "--repeats", "1", "--eval-states", "4", "--methods", "linear"]
    commands = {
        "fig44": ["fig44", "--counts", "4", *tiny],
        "fig45": ["fig45", "--counts", "4", *tiny],
        "fig46": ["fig46", "--links", "2", "--n-examples", "4", *tiny],
    }
    expected_rows = {"fig44": 2, "fig45": 2, "fig46": 1}  # settings x counts x repeats x methods
    for name, argv in commands.items():
        out = tmp_path / name
        runs = script.main([*argv, "--out", str(out)])
        with (out / "runs.csv").open() as f:
            rows = list(csv.DictReader(f))
        assert len(rows) == len(runs) == expected_rows[name]
        for row in rows:
            assert row["method"] == "linear" and row["error"] == ""
            assert math.isfinite(float(row["cost_loss"])) and float(row["fit_seconds"]) > 0.0
        assert list(out.glob("*.png")), f"{name} wrote no plot"
        summary = (out / "summary.md").read_text()
        assert "LocalIOC (linear)" in summary and summary in capsys.readouterr().out


@pytest.mark.slow
def test_parallel_settings_merge_by_resume_without_refitting(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fitted: dict[tuple[Any, ...], Any]
) -> None:
    script = load_script(fitted)
    tiny = ["fig44", "--quick", "--counts", "4", "--repeats", "1", "--eval-states", "4", "--methods", "linear"]
    parts = {}
    for setting in ("global", "local"):
        runs = script.main([*tiny, "--settings", setting, "--out", str(tmp_path / setting)])
        assert {r.setting for r in runs} == {setting}
        parts[setting] = runs

    def no_fitting(*_: object) -> object:
        raise AssertionError("a resumed run was fitted again")

    monkeypatch.setattr(script, "make_learner", no_fitting)
    csvs = [str(tmp_path / s / "runs.csv") for s in parts]
    merged = script.main([*tiny, "--resume", *csvs, "--out", str(tmp_path / "merged")])
    assert [(r.setting, r.cost_loss) for r in merged] == [
        (r.setting, r.cost_loss) for r in parts["global"] + parts["local"]
    ]
    assert (tmp_path / "merged" / "fig44_cost_loss.png").exists()
    with pytest.raises(SystemExit):
        script.main(["fig45", "--quick", "--resume", csvs[0], "--out", str(tmp_path / "wrong")])
    # --first-repeat splits the repeats of one panel across processes.
    split = ["fig44", "--quick", "--counts", "4", "--eval-states", "4", "--methods", "linear", "--settings", "global"]
    tail = script.main([*split, "--repeats", "2", "--first-repeat", "1", "--out", str(tmp_path / "tail")])
    assert [(r.setting, r.repeat) for r in tail] == [("global", 1)]
    with pytest.raises(SystemExit):
        script.parse_config(["fig44", "--repeats", "2", "--first-repeat", "2"])


def test_a_failing_fit_is_recorded_not_raised(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    script = load_script()

    def broken(*_: object) -> object:
        raise IOCOptimizationError("no positive definite regularizer")

    monkeypatch.setattr(script, "make_learner", lambda *_: broken)
    runs = script.main(
        [
            "fig46",
            "--quick",
            "--links",
            "2",
            "--n-examples",
            "2",
            "--repeats",
            "1",
            "--eval-states",
            "2",
            "--methods",
            "linear",
            "--out",
            str(tmp_path),
        ]
    )
    assert len(runs) == 1 and runs[0].error.startswith("IOCOptimizationError")
    with (tmp_path / "runs.csv").open() as f:
        row = next(csv.DictReader(f))
    assert math.isnan(float(row["cost_loss"])) and "IOCOptimizationError" in row["error"]
    assert (tmp_path / "summary.md").read_text().count("– (1 failed)") == 2  # loss and time tables
