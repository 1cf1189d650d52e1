"""The driving experiment's results: the acceptance checks, ``table.md``, ``stats.csv`` and ``results.json``.

Its own module because the checks and tables are computed from the statistics alone, so ``--report-only``
(:func:`report_only`) redoes them from an earlier run's ``results.json``, and :func:`without_timings` compares
two runs' results.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sb3_gps.bench.ioc_driving.files import _atomic_write
from sb3_gps.envs.driving import PathStats, classify_style, within_tolerance

MODEL_LABELS = {"gp": "learned (GP)", "linear": "learned (linear)", "holdout": "holdout demos"}


def markdown_table(stats: dict[str, dict[str, PathStats]], checks: dict[str, dict[str, Any]]) -> str:
    """Table 4.1's layout: per style the learned (GP, linear) and holdout statistics, plus the checks.

    :param stats: ``stats[style][kind]`` for kinds ``"gp"``, ``"linear"``, ``"holdout"``.
    :param checks: ``checks[style][model]`` with ``"within"`` (per-statistic booleans) and ``"classified"``.
    :return: markdown.
    """
    lines = [
        "| style | path | average speed | time behind | time in front | within tolerance | classified as |",
        "|---|---|---|---|---|---|---|",
    ]
    for style, by_kind in stats.items():
        first = True
        for kind in ("gp", "linear", "holdout"):
            if kind not in by_kind:
                continue
            s = by_kind[kind]
            if kind == "holdout":
                ok, cls = "", ""
            else:
                within = checks[style][kind]["within"]
                ok = "yes" if all(within.values()) else "no (" + ", ".join(k for k, v in within.items() if not v) + ")"
                cls = checks[style][kind]["classified"]
            lines.append(
                f"| {style if first else ''} | {MODEL_LABELS[kind]} | {s.speed_kmh:.1f} km/h | {s.time_behind:.1f} s | "
                f"{s.time_front:.1f} s | {ok} | {cls} |"
            )
            first = False
    return "\n".join(lines) + "\n"


def report(
    results: dict[str, Any],
    stats: dict[str, dict[str, PathStats]],
    styles: Sequence[str],
    models: Sequence[str],
    out: Path,
) -> str:
    """The acceptance checks, ``table.md``, ``stats.csv`` and ``results.json`` from the statistics.

    :param results: the results dict (its ``"styles"`` entries get the checks, and a ``"summary"`` is set).
    :param stats: ``stats[style][kind]`` for ``"holdout"`` and each fitted model.
    :param styles: the styles.
    :param models: the cost models.
    :param out: the output folder.
    :return: the table's markdown (with its header).
    """
    # Acceptance checks: tolerances against the style's own holdout, and nearest-holdout classification.
    refs = {s: stats[s]["holdout"] for s in styles}
    checks: dict[str, dict[str, Any]] = {s: {} for s in styles}
    for style in styles:
        for model in models:
            if model not in stats[style]:
                checks[style][model] = {"within": {"fit": False}, "classified": "-", "correct": False}
                continue
            within = within_tolerance(stats[style][model], refs[style])
            cls = classify_style(stats[style][model], refs)
            checks[style][model] = {"within": within, "classified": cls, "correct": cls == style}
            results["styles"][style]["models"][model]["within_tolerance"] = within
            results["styles"][style]["models"][model]["classified_as"] = cls
    results["summary"] = {
        model: {
            "all_within_tolerance": all(all(checks[s][model]["within"].values()) for s in styles),
            "all_classified_correctly": all(checks[s][model]["correct"] for s in styles),
        }
        for model in models
    }
    cfg = results["settings"]
    n, seconds = cfg["n_holdout"], cfg["horizon_steps"] * cfg["dt"]
    header = (
        f"Table 4.1 layout: {n} holdout starts per style, {seconds:g} s each; times are totals over the {n} paths, "
        "speeds their mean. Tolerance: speed within 5 %, times within 25 % or 1.5 s, whichever is larger.\n\n"
    )
    table = header + markdown_table(stats, checks)
    _atomic_write(out / "table.md", lambda fh: fh.write(table))
    rows = [
        {"style": s, "path": kind, **stats[s][kind].as_dict()}
        for s in styles
        for kind in ("holdout", *models)
        if kind in stats[s]
    ]

    def write_csv(fh: Any) -> None:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)

    _atomic_write(out / "stats.csv", write_csv)
    _atomic_write(out / "results.json", lambda fh: json.dump(results, fh, indent=1))
    return table


def report_only(out: Path) -> str:
    """Redo :func:`report` from an earlier run's ``results.json`` (no demos, fits or plans).

    :param out: the output folder of that run.
    :return: the table.
    :raises SystemExit: if there is no ``results.json``.
    """
    path = out / "results.json"
    if not path.exists():
        raise SystemExit(f"--report-only needs {path} from an earlier run")
    results = json.loads(path.read_text())
    styles = list(results["styles"])
    models = list(results["settings"]["models"])
    stats: dict[str, dict[str, PathStats]] = {}
    for style, entry in results["styles"].items():
        stats[style] = {"holdout": PathStats(**entry["holdout"])}
        for model, m in entry["models"].items():
            if "stats" in m:
                stats[style][model] = PathStats(**m["stats"])
    return report(results, stats, styles, models, out)


def without_timings(results: Any) -> Any:
    """``results`` (e.g. a ``results.json``) without what differs between two runs of the same computation:
    every ``*seconds*`` entry and the ``jobs`` setting. Two runs of the same options give equal dicts.

    :param results: the results, or any part of them.
    :return: a copy without those entries.
    """
    if isinstance(results, dict):
        return {k: without_timings(v) for k, v in results.items() if "seconds" not in k and k != "jobs"}
    if isinstance(results, list):
        return [without_timings(v) for v in results]
    return results
