"""``report DIR``: a markdown table, CSV/JSON summaries and figures from the finished runs under ``DIR``.

Per (suite, env, algorithm) the final evaluation's metrics are summarized over seeds by their median and
interquartile range (IQR = q75 - q25). Figures (one PNG per suite and env): mean stock return and GPS cost of
the periodic evaluations against iterations, simulated steps and wall-clock, one line per run (one colour per
algorithm), and the final evaluation as a star.

Runs with the thesis' measure (``extra.thesis``, :func:`sb3_gps.bench.runner.thesis_record`) get more, in the
layout of the thesis' Figs. 5.4-5.5: ``thesis_SUITE_ENV.png`` with the cost per iteration (the mean of the
samples from the training start) of every method, the initial example's cost as a dashed line and the guiding
samples' ±2σ band, beside the torque panel of Fig. 5.4 (mean ``|torque|`` per step of each method's policy, the
DDP nominal and the guiding samples' ±2σ band); a GIF of each run's policy from the training start
(``gifs/``, :func:`write_gifs`); and a table of every run against its suite's pass marks
(:class:`~sb3_gps.bench.registry.ThesisBar`) in ``report.md`` and ``thesis.csv``.
"""

from __future__ import annotations

import csv
import json
import logging
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_gps.dynamics.base import Array

if TYPE_CHECKING:
    from sb3_gps.bench.registry import ThesisBar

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


def find_runs(root: Path) -> list[tuple[Path, dict[str, Any]]]:
    """Every finished run under ``root`` as ``(its directory, its result)`` (sorted by path).

    :param root: the benchmark's output directory.
    """
    out = []
    for p in sorted(Path(root).rglob("result.json")):
        try:
            out.append((p.parent, json.loads(p.read_text())))
        except json.JSONDecodeError:
            logger.warning("skipping unreadable %s", p)
    return out


def find_results(root: Path) -> list[dict[str, Any]]:
    """Every ``result.json`` under ``root`` (sorted by path).

    :param root: the benchmark's output directory.
    """
    return [result for _, result in find_runs(root)]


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


# ---------------------------------------------------------------------- the thesis' figures and bars
def _thesis(result: dict[str, Any]) -> dict[str, Any] | None:
    thesis: dict[str, Any] | None = result.get("extra", {}).get("thesis")
    return thesis


def _file_name(*parts: str) -> str:
    # Namespaced ids (sb3_gps/ThesisHopper-v0) must not become folders.
    return "_".join(p.replace("/", "_") for p in parts)


@dataclass(frozen=True)
class ThesisRow:
    """One run against the thesis' measures and its suite's pass mark.

    :param suite: suite.
    :param env: env id.
    :param algo: the run's label.
    :param seed: the run's seed.
    :param healthy: episodes from the training start healthy at every step.
    :param episodes: episodes from the training start.
    :param cost: their mean cost.
    :param example_cost: the initial example's cost, or NaN.
    :param guiding_cost: the guiding samples' mean cost, or NaN.
    :param guiding_std: the guiding samples' cost standard deviation, or NaN.
    :param held_out_fall_rate: the fall rate from the held-out reset states.
    :param verdict: ``"pass"``, ``"fail: ..."`` (why), or ``""`` where no pass mark binds the algorithm.
    """

    suite: str
    env: str
    algo: str
    seed: int
    healthy: int
    episodes: int
    cost: float
    example_cost: float
    guiding_cost: float
    guiding_std: float
    held_out_fall_rate: float
    verdict: str

    @property
    def ratio_example(self) -> float:
        """``cost / example_cost`` (NaN without the example)."""
        return self.cost / self.example_cost if self.example_cost > 0 else float("nan")

    @property
    def ratio_guiding(self) -> float:
        """``cost / guiding_cost`` (NaN without guiding samples)."""
        return self.cost / self.guiding_cost if self.guiding_cost > 0 else float("nan")


def bar_verdict(result: dict[str, Any], bars: Sequence[ThesisBar]) -> str:
    """The run's verdict against the first of ``bars`` that binds its algorithm.

    :param result: a loaded result with ``extra.thesis``.
    :param bars: the suite's pass marks.
    :return: ``"pass"``, ``"fail: <why>"``, or ``""`` if no mark binds the run's algorithm.
    """
    thesis = _thesis(result)
    bar = next((b for b in bars if result["spec"]["algo"] in b.algos), None)
    if bar is None or thesis is None:
        return ""
    policy = thesis["policy"]
    key = "cost_ratio_initial_example" if bar.reference == "initial_example" else "cost_ratio_guiding"
    ratio = thesis.get(key)
    why = []
    if policy["healthy_episodes"] < bar.min_healthy_fraction * policy["episodes"]:
        why.append(f"healthy {policy['healthy_episodes']}/{policy['episodes']} < {bar.min_healthy_fraction:.0%}")
    if ratio is None:
        why.append(f"no {bar.reference.replace('_', ' ')} cost")
    elif not ratio <= bar.max_cost_ratio:
        why.append(f"cost {ratio:.3g}x the {bar.reference.replace('_', ' ')} > {bar.max_cost_ratio:g}x")
    return "fail: " + "; ".join(why) if why else "pass"


def thesis_rows(results: list[dict[str, Any]]) -> list[ThesisRow]:
    """One row per run with ``extra.thesis``, verdicts against its registered suite's ``bars``.

    :param results: loaded result dicts.
    :return: rows sorted by suite, env, algorithm, seed.
    """
    from sb3_gps.bench.registry import SUITES

    rows = []
    for r in results:
        thesis = _thesis(r)
        if thesis is None:
            continue
        spec = r["spec"]
        suite = SUITES.get(spec["suite"])
        example, guiding = thesis.get("initial_example"), thesis.get("guiding_samples")
        rows.append(
            ThesisRow(
                suite=spec["suite"],
                env=spec["env_id"],
                algo=_label(r),
                seed=int(spec["seed"]),
                healthy=int(thesis["policy"]["healthy_episodes"]),
                episodes=int(thesis["policy"]["episodes"]),
                cost=float(thesis["policy"]["cost_mean"]),
                example_cost=float("nan") if example is None else float(example["cost"]),
                guiding_cost=float("nan") if guiding is None else float(guiding["cost_mean"]),
                guiding_std=float("nan") if guiding is None else float(guiding["cost_std"]),
                held_out_fall_rate=float(thesis["held_out"]["fall_rate"]),
                verdict=bar_verdict(r, () if suite is None else suite.bars),
            )
        )
    return sorted(rows, key=lambda t: (t.suite, t.env, t.algo, t.seed))


def thesis_table(rows: list[ThesisRow]) -> str:
    """The markdown table of :func:`thesis_rows`, one row per run (``suite/env/algo/seedN``).

    :param rows: the rows.
    """
    head = (
        "| run | healthy from training start | mean cost | / initial example | / guiding samples | "
        "guiding cost (±2σ) | held-out fall rate | bar |"
    )
    lines = [head, "|" + "---|" * 8]
    for t in rows:
        lines.append(
            f"| {t.suite}/{t.env}/{t.algo}/seed{t.seed} | {t.healthy}/{t.episodes} | {t.cost:.4g} | "
            f"{t.ratio_example:.3g} | {t.ratio_guiding:.3g} | {t.guiding_cost:.4g} (±{2 * t.guiding_std:.2g}) | "
            f"{t.held_out_fall_rate:.2f} | {t.verdict} |"
        )
    return "\n".join(lines) + "\n"


def _mean_curve(curves: list[list[dict[str, Any]]]) -> tuple[Array, Array]:
    """Iterations and the mean cost over the runs that reached each."""
    by_iteration: dict[int, list[float]] = defaultdict(list)
    for curve in curves:
        for p in curve:
            by_iteration[int(p["iteration"])].append(float(p["cost_mean"]))
    its = sorted(by_iteration)
    return np.array(its), np.array([np.mean(by_iteration[i]) for i in its])


def plot_thesis_figures(results: list[dict[str, Any]], out_dir: Path) -> list[Path]:
    """One ``thesis_SUITE_ENV.png`` per (suite, env) with thesis runs: the thesis' Figs. 5.4-5.5 layout.

    Left, the cost per iteration: each method's mean over its seeds of the mean cost of the samples from the
    training start (thin lines: the seeds), the initial example's cost (dashed) and the guiding samples' mean
    cost ±2σ (grey band). Right, the torque panel of Fig. 5.4: the mean ``|torque|`` per time step of each
    method's final policy (mean over its samples and seeds), of the DDP nominal (dashed) and of the guiding
    samples (their mean ±2σ band).

    :param results: loaded result dicts (those without ``extra.thesis`` are skipped).
    :param out_dir: folder of the figures.
    :return: the files written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in results:
        if _thesis(r) is not None:
            groups[(r["spec"]["suite"], r["spec"]["env_id"], r["spec"].get("variant", ""))].append(r)
    written = []
    for (suite, env, variant), rs in sorted(groups.items()):
        fig, (ax_cost, ax_torque) = plt.subplots(1, 2, figsize=(13, 5))
        algos = sorted({_label(r) for r in rs})
        colours = {a: f"C{i % 10}" for i, a in enumerate(algos)}
        theses = [t for t in (_thesis(r) for r in rs) if t is not None]
        examples = [t["initial_example"] for t in theses if t.get("initial_example")]
        guidings = [t["guiding_samples"] for t in theses if t.get("guiding_samples")]
        # One plan per (env, condition) under the plan cache: the runs' examples and guiding samples coincide.
        plotted: list[float] = []
        for algo in algos:
            curves = [t["curve"] for r, t in zip(rs, theses, strict=True) if _label(r) == algo and t["curve"]]
            for curve in curves:
                ax_cost.plot(
                    [p["iteration"] for p in curve],
                    [p["cost_mean"] for p in curve],
                    "-",
                    lw=0.7,
                    alpha=0.4,
                    color=colours[algo],
                )
            if curves:
                its, mean = _mean_curve(curves)
                ax_cost.plot(its, mean, "-o", ms=3, lw=1.8, color=colours[algo], label=algo)
                plotted.extend(mean[np.isfinite(mean)].tolist())
            torques = [t["policy"]["torque_mean"] for r, t in zip(rs, theses, strict=True) if _label(r) == algo]
            ax_torque.plot(np.mean(np.array(torques), axis=0), lw=1.2, color=colours[algo], label=f"{algo} policy")
        if guidings:
            g_mean = float(np.mean([g["cost_mean"] for g in guidings]))
            g_std = float(np.mean([g["cost_std"] for g in guidings]))
            ax_cost.axhspan(g_mean - 2 * g_std, g_mean + 2 * g_std, color="0.6", alpha=0.3, label="guiding samples ±2σ")
            plotted.extend([g_mean - 2 * g_std, g_mean + 2 * g_std])
            tm = np.mean(np.array([g["torque_mean"] for g in guidings]), axis=0)
            ts = np.mean(np.array([g["torque_std"] for g in guidings]), axis=0)
            ax_torque.fill_between(
                np.arange(tm.size),
                np.maximum(tm - 2 * ts, 0.0),  # a magnitude's band stops at zero
                tm + 2 * ts,
                color="0.6",
                alpha=0.3,
                label="guiding samples ±2σ",
            )
        if examples:
            e_cost = float(np.median([e["cost"] for e in examples]))
            ax_cost.axhline(e_cost, color="k", ls="--", lw=1.2, label="initial example")
            plotted.append(e_cost)
            ax_torque.plot(
                np.mean(np.array([e["torque"] for e in examples]), axis=0), "k--", lw=1.2, label="DDP nominal"
            )
        positive = [v for v in plotted if v > 0]
        if positive and max(positive) / min(positive) > 30.0:  # a fallen policy's barrier costs dwarf the gaits'
            ax_cost.set_yscale("log")
        ax_cost.set_xlabel("iteration")
        ax_cost.set_ylabel(f"cost (mean of {theses[0]['policy']['episodes']} samples from the training start)")
        ax_torque.set_xlabel("time step")
        ax_torque.set_ylabel("mean |torque| over the joints (gear x action)")
        for ax in (ax_cost, ax_torque):
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        fig.suptitle(f"{suite}: {env}{f' ({variant})' if variant else ''}, thesis layout")
        fig.tight_layout()
        path = out_dir / f"thesis_{_file_name(suite, env, *([variant] if variant else []))}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    written.extend(_plot_hidden_sweeps(results, out_dir))
    return written


def _hidden_units(result: dict[str, Any]) -> int | None:
    """The hidden units of a run on a suite's sweep axis (``variant`` ``"h5"``), else ``None``."""
    variant = str(result["spec"].get("variant", ""))
    return int(variant[1:]) if variant.startswith("h") and variant[1:].isdigit() else None


def _plot_hidden_sweeps(results: list[dict[str, Any]], out_dir: Path) -> list[Path]:
    """Fig. 5.5's layout for suites with a hidden-unit sweep: ``thesis_SUITE_ENV_hidden.png``, each algorithm's
    final cost from the training start (mean over seeds) against the hidden units, with the initial example's
    cost (dashed) and the guiding samples' ±2σ band."""
    import matplotlib.pyplot as plt

    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in results:
        if _thesis(r) is not None and _hidden_units(r) is not None:
            groups[(r["spec"]["suite"], r["spec"]["env_id"])].append(r)
    written = []
    for (suite, env), rs in sorted(groups.items()):
        fig, ax = plt.subplots(figsize=(7, 5))
        by_algo: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
        for r in rs:
            by_algo[r["spec"]["algo"]][_hidden_units(r) or 0].append(float(r["extra"]["thesis"]["policy"]["cost_mean"]))
        for i, (algo, points) in enumerate(sorted(by_algo.items())):
            units = sorted(points)
            ax.plot(units, [np.mean(points[h]) for h in units], "-o", ms=4, color=f"C{i % 10}", label=algo)
        theses = [r["extra"]["thesis"] for r in rs]
        guidings = [t["guiding_samples"] for t in theses if t.get("guiding_samples")]
        examples = [t["initial_example"] for t in theses if t.get("initial_example")]
        if guidings:
            g_mean = float(np.mean([g["cost_mean"] for g in guidings]))
            g_std = float(np.mean([g["cost_std"] for g in guidings]))
            ax.axhspan(g_mean - 2 * g_std, g_mean + 2 * g_std, color="0.6", alpha=0.3, label="guiding samples ±2σ")
        if examples:
            ax.axhline(float(np.median([e["cost"] for e in examples])), color="k", ls="--", label="initial example")
        ax.set_xscale("log")
        swept = sorted({h for points in by_algo.values() for h in points})
        ax.set_xticks(swept, labels=[str(h) for h in swept])
        ax.minorticks_off()
        ax.set_xlabel("hidden units")
        ax.set_ylabel("final cost from the training start (mean over seeds)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        ax.set_title(f"{suite}: {env}, hidden-unit sweep")
        fig.tight_layout()
        path = out_dir / f"thesis_{_file_name(suite, env)}_hidden.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written


def write_gifs(runs: list[tuple[Path, dict[str, Any]]], out_dir: Path, every: int = 5) -> list[Path]:
    """A GIF per thesis run of its final policy's first episode from the training start (the run's
    :data:`~sb3_gps.bench.runner.EPISODE_FILE`), rendered offscreen by MuJoCo.

    Rendering needs a GL context: ``MUJOCO_GL=egl`` (the Makefile's default) works on a headless machine with
    a GPU driver's EGL; where none works the GIFs are skipped with a warning (the rest of the report is
    written).

    :param runs: ``(run directory, result)`` pairs (:func:`find_runs`); runs without the episode are skipped.
    :param out_dir: the report's folder (the GIFs go to ``out_dir / "gifs"``).
    :param every: frame stride (every ``every``-th step).
    :return: the files written.
    """
    from sb3_gps.demo.rendering import render_states_gif

    written = []
    for run_dir, r in runs:
        thesis = _thesis(r)
        if thesis is None or not (run_dir / thesis["episode_file"]).is_file():
            continue
        with np.load(run_dir / thesis["episode_file"]) as episode:
            states = np.array(episode["states"])
        spec = r["spec"]
        path = out_dir / "gifs" / f"{_file_name(spec['suite'], spec['env_id'], _label(r))}_seed{spec['seed']}.gif"
        path.parent.mkdir(parents=True, exist_ok=True)
        if render_states_gif(path, spec["env_id"], states, every=every):
            written.append(path)
    return written


def write_report(root: Path, out_dir: Path | None = None) -> dict[str, Path]:
    """Write ``report.md``, ``summary.csv``, ``summary.json`` and the figures for the runs under ``root``.

    :param root: the benchmark's output directory.
    :param out_dir: where to write (default ``root / "report"``).
    :return: name -> path of what was written (figures as ``fig:<name>``, GIFs as ``gif:<name>``).
    :raises FileNotFoundError: if there is no finished run under ``root``.
    """
    runs = find_runs(root)
    results = [r for _, r in runs]
    if not results:
        raise FileNotFoundError(f"no finished runs (result.json) under {root}")
    out_dir = Path(out_dir or Path(root) / "report")
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = summarize(results)
    table = markdown_table(rows)
    md = out_dir / "report.md"
    thesis = thesis_rows(results)
    thesis_md = ""
    if thesis:
        thesis_md = (
            "\n## The thesis' measures\n\nPer run: its final policy's deterministic episodes from the training "
            "start, which differ only by the motor noise (healthy: at every step of the horizon), their mean cost "
            "against the initial example's and the guiding samples' (run in the env from the same start), the fall "
            "rate from the held-out reset states, and the verdict against the suite's pass mark.\n\n"
            + thesis_table(thesis)
        )
    md.write_text(
        f"# Benchmark report\n\n{len(results)} finished runs under `{root}`. Final evaluation on the held-out "
        "reset seeds; cells are the median over seeds with the IQR in parentheses.\n\n" + table + thesis_md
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
    if thesis:
        thesis_csv = out_dir / "thesis.csv"
        with thesis_csv.open("w", newline="") as f:
            w = csv.writer(f)
            names = [f.name for f in fields(ThesisRow)]
            w.writerow([*names, "ratio_example", "ratio_guiding"])
            for t in thesis:
                w.writerow([*(getattr(t, n) for n in names), t.ratio_example, t.ratio_guiding])
        written["thesis.csv"] = thesis_csv
    for p in plot_curves(results, out_dir):
        written[f"fig:{p.name}"] = p
    for p in plot_thesis_figures(results, out_dir):
        written[f"fig:{p.name}"] = p
    for p in write_gifs(runs, out_dir):
        written[f"gif:{p.name}"] = p
    return written
