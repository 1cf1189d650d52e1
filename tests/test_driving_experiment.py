"""Smoke test of the driving experiment (``benchmarks/ioc_experiments.py driving``) at toy sizes."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import sys
from pathlib import Path
from types import ModuleType

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "ioc_experiments.py"


def _load() -> ModuleType:
    spec = importlib.util.spec_from_file_location("ioc_experiments_driving_test", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_driving_subcommand_writes_its_outputs(tmp_path: Path) -> None:
    out = tmp_path / "driving"
    args = ["driving", "--n-train", "2", "--n-holdout", "1", "--horizon", "20", "--models", "linear", "gp", "--quick"]
    args += ["--out", str(out)]
    assert _load().main(args) == []
    results = json.loads((out / "results.json").read_text())
    assert set(results["styles"]) == {"aggressive", "evasive", "tailgater"}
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
        f"{s}_{k}.npz" for s in ("aggressive", "evasive", "tailgater") for k in ("train", "holdout")
    )
    gifs = sorted(p.name for p in out.glob("*.gif"))
    assert gifs == ["aggressive.gif", "evasive.gif", "tailgater.gif"]
    # A second run reads the demos back instead of driving them again, and gives the same table.
    first = (out / "table.md").read_text()
    _load().main([*args, "--no-gif"])
    assert (out / "table.md").read_text() == first
    # --report-only rebuilds the checks and tables from results.json alone.
    (out / "table.md").unlink()
    _load().main(["driving", "--report-only", "--out", str(out)])
    assert (out / "table.md").read_text() == first


def test_unknown_style_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown driving style 'calm'"):
        _load().main(["driving", "--styles", "calm", "--out", str(tmp_path)])
    assert not any(tmp_path.iterdir())
