"""``report DIR``: a markdown table, CSV/JSON summaries and figures from the finished runs under ``DIR``.

Per (suite, env, algorithm) the final evaluation's metrics are summarized over seeds by their median and
interquartile range (IQR = q75 - q25). Figures (one PNG per suite and env, in the style of the thesis'
Figs. 5.4-5.5): mean stock return and GPS cost of the periodic evaluations against iterations, simulated
steps and wall-clock, one line per run (one colour per algorithm), and the final evaluation as a star.
"""

from __future__ import annotations

import csv
import json
import logging
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

METRICS = (
    "return",
    "cost",
    "fall_rate",
    "velocity",
    "env_steps",
    "sim_steps",
    "train_wall_s",
    "iterations",
    "start_cost",
    "start_cost_last",
)
"""``start_cost``: the thesis' measure, the mean GPS cost of the samples from the training start
(``EvalSettings.training_start_samples``; absent, and so omitted, in suites that do not ask for it), of the
policy the run kept; ``start_cost_last``: the same of the last policy (the kept one under the rule "last"; absent
in results written before it was recorded)."""
"""Summarized quantities (final evaluation and budgets used)."""


@dataclass(frozen=True)
class Stat:
    """Median and quartiles over seeds.

    :param median: the median.
    :param q25: first quartile.
    :param q75: third quartile.
    """

    median: float
    q25: float
    q75: float

    @property
    def iqr(self) -> float:
        """``q75 - q25``."""
        return self.q75 - self.q25

    @classmethod
    def of(cls, values: list[float]) -> Stat:
        """The statistics of ``values`` (NaN for none).

        :param values: per-seed values.
        """
        if not values:
            return cls(float("nan"), float("nan"), float("nan"))
        a = np.asarray(values, dtype=np.float64)
        q25, med, q75 = np.percentile(a, [25, 50, 75])
        return cls(float(med), float(q25), float(q75))


@dataclass(frozen=True)
class Row:
    """One line of the table: an algorithm on an env of a suite.

    :param suite: suite.
    :param env: env id.
    :param algo: algorithm.
    :param seeds: number of finished seeds.
    :param stats: metric -> statistics over seeds.
    """

    suite: str
    env: str
    algo: str
    seeds: int
    stats: dict[str, Stat]


def find_results(root: Path) -> list[dict[str, Any]]:
    """Every ``result.json`` under ``root`` (sorted by path).

    :param root: the benchmark's output directory.
    """
    out = []
    for p in sorted(Path(root).rglob("result.json")):
        try:
            out.append(json.loads(p.read_text()))
        except json.JSONDecodeError:
            logger.warning("skipping unreadable %s", p)
    return out


def _label(result: dict[str, Any]) -> str:
    spec = result["spec"]
    return str(spec.get("label", spec["algo"]))


def _metric(result: dict[str, Any], name: str) -> float:
    final = result["final"]
    if name in ("start_cost", "start_cost_last"):
        extra = result.get("extra", {})
        kept_is_last = result.get("policy_kept", {}).get("rule") == "last"
        key = "training_start" if name == "start_cost" or kept_is_last else "training_start_last"
        start = extra.get(key)
        return float("nan") if start is None else float(start["cost"])
    if name in ("return", "cost", "fall_rate", "velocity"):
        return float(final["ret" if name == "return" else name])
    return float(result[name])


def _values(results: list[dict[str, Any]], name: str) -> list[float]:
    """A metric's per-seed values; for ``start_cost`` and ``start_cost_last`` only of the runs that measured it."""
    values = [_metric(r, name) for r in results]
    return [v for v in values if np.isfinite(v)] if name.startswith("start_cost") else values


def summarize(results: list[dict[str, Any]]) -> list[Row]:
    """Group results by (suite, env, algo) and summarize every metric.

    :param results: loaded result dicts.
    :return: rows sorted by suite, env, algo.
    """
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in results:
        s = r["spec"]
        groups[(s["suite"], s["env_id"], s.get("label", s["algo"]))].append(r)
    rows = []
    for (suite, env, algo), rs in sorted(groups.items()):
        stats = {m: Stat.of(_values(rs, m)) for m in METRICS}
        rows.append(Row(suite, env, algo, len(rs), stats))
    return rows


def _fmt(s: Stat, digits: int = 3) -> str:
    if not np.isfinite(s.median):
        return str(s.median)
    return f"{s.median:.{digits}g} ({s.iqr:.2g})"


def markdown_table(rows: list[Row]) -> str:
    """The table: median (IQR) over seeds per suite, env and algorithm.

    :param rows: the summary rows.
    """
    head = (
        "| suite | env | algo | seeds | return | GPS cost | fall rate | velocity | env steps | sim steps | wall s "
        "| cost from training start | last policy from training start |"
    )
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        s = r.stats
        lines.append(
            f"| {r.suite} | {r.env} | {r.algo} | {r.seeds} | {_fmt(s['return'])} | {_fmt(s['cost'])} | "
            f"{_fmt(s['fall_rate'], 2)} | {_fmt(s['velocity'])} | {_fmt(s['env_steps'])} | {_fmt(s['sim_steps'])} | "
            f"{_fmt(s['train_wall_s'])} | {_fmt(s['start_cost'])} | {_fmt(s['start_cost_last'])} |"
        )
    return "\n".join(lines) + "\n"


def plot_curves(results: list[dict[str, Any]], out_dir: Path) -> list[Path]:
    """One PNG per (suite, env): return and cost against iteration, simulated steps and wall-clock.

    :param results: loaded result dicts.
    :param out_dir: folder of the figures.
    :return: the files written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in results:
        groups[(r["spec"]["suite"], r["spec"]["env_id"])].append(r)
    written = []
    axes_x = (("iteration", "iteration"), ("sim_steps", "simulated steps"), ("wall_s", "wall-clock (s)"))
    for (suite, env), rs in sorted(groups.items()):
        fig, axs = plt.subplots(2, 3, figsize=(13, 7), squeeze=False)
        algos = sorted({_label(r) for r in rs})
        colours = {a: f"C{i % 10}" for i, a in enumerate(algos)}
        for r in rs:
            h = r["history"]
            if not h:
                continue
            algo = _label(r)
            for row, (key, label) in enumerate((("ret", "stock return"), ("cost", "GPS cost"))):
                y = [p[key] for p in h]
                for col, (xk, xl) in enumerate(axes_x):
                    ax = axs[row][col]
                    first = r is next(q for q in rs if _label(q) == algo and q["history"])
                    x = [p[xk] for p in h]
                    # periodic evaluations (few episodes) as a line, the final one (all seeds) as a star
                    ax.plot(x[:-1], y[:-1], "-o", ms=3, color=colours[algo], label=algo if first else None)
                    ax.plot(x[-1:], y[-1:], "*", ms=9, color=colours[algo])
                    ax.set_xlabel(xl)
                    ax.set_ylabel(label)
        for ax in axs.flat:
            ax.grid(alpha=0.3)
        axs[0][0].legend(fontsize=8)
        fig.suptitle(f"{suite}: {env}")
        fig.tight_layout()
        # Namespaced ids (sb3_gps/ThesisHopper-v0) must not become folders.
        path = out_dir / f"{suite}_{env.replace('/', '_')}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written


def write_report(root: Path, out_dir: Path | None = None) -> dict[str, Path]:
    """Write ``report.md``, ``summary.csv``, ``summary.json`` and the figures for the runs under ``root``.

    :param root: the benchmark's output directory.
    :param out_dir: where to write (default ``root / "report"``).
    :return: name -> path of what was written (figures as ``fig:<name>``).
    :raises FileNotFoundError: if there is no finished run under ``root``.
    """
    results = find_results(root)
    if not results:
        raise FileNotFoundError(f"no finished runs (result.json) under {root}")
    out_dir = Path(out_dir or Path(root) / "report")
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = summarize(results)
    table = markdown_table(rows)
    md = out_dir / "report.md"
    md.write_text(
        f"# Benchmark report\n\n{len(results)} finished runs under `{root}`. Final evaluation on the held-out "
        "reset seeds; cells are the median over seeds with the IQR in parentheses.\n\n" + table
    )
    csv_path = out_dir / "summary.csv"
    with csv_path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["suite", "env", "algo", "seeds"] + [f"{m}_{q}" for m in METRICS for q in ("median", "q25", "q75")])
        for r in rows:
            w.writerow(
                [r.suite, r.env, r.algo, r.seeds]
                + [v for m in METRICS for v in (r.stats[m].median, r.stats[m].q25, r.stats[m].q75)]
            )
    js = out_dir / "summary.json"
    js.write_text(
        json.dumps(
            [
                {
                    "suite": r.suite,
                    "env": r.env,
                    "algo": r.algo,
                    "seeds": r.seeds,
                    "stats": {m: asdict(s) for m, s in r.stats.items()},
                }
                for r in rows
            ],
            indent=2,
        )
    )
    written = {"report.md": md, "summary.csv": csv_path, "summary.json": js}
    for p in plot_curves(results, out_dir):
        written[f"fig:{p.name}"] = p
    return written
