"""The main job of ``make demo``: train a ConstrainedGPS policy on Swimmer-v5 and judge it as a user would.

Pipeline: MPC + soft iLQG plan the guiding distributions of ``n_conditions`` reset states ->
``model.learn`` runs the GPS iterations with SB3's progress bar, keeping the policy that scores best on
selection seeds 2000-2004 (:class:`~sb3_gps.callbacks.KeepBestPolicy`) -> the deterministic policy runs
1000-step episodes from held-out reset seeds 1000-1019 -> its mean stock return is printed beside the
score of rl-baselines3-zoo's PPO agent trained for 1M steps (:data:`sb3_gps.bench.zoo.PUBLISHED_SCORES`).

Why these settings: on 2 cores, two 500-step conditions plan in about 3 minutes and a ConstrainedGPS
iteration takes about 5 s; the held-out return passes 290 after about 8 iterations
(``benchmarks/results/demo/``). Two conditions are enough on Swimmer, whose reset noise is small.

Outputs in ``out``: ``model.zip``, ``evaluation.json``, the TensorBoard logs in ``tensorboard/`` and
``policy.gif`` (when offscreen rendering works).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sb3_gps.algos.constrained import ConstrainedGPS
from sb3_gps.bench.evaluation import sim_steps
from sb3_gps.bench.zoo import PUBLISHED_SCORES
from sb3_gps.callbacks import KeepBestPolicy, StopTrainingOnIterations
from sb3_gps.demo.rendering import render_policy_gif
from sb3_gps.evaluation import deterministic_predictor, evaluate_policy_episodes

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainingDemoSettings:
    """What the training demo runs; the defaults are ``make demo``'s.

    :param env_id: a registered MuJoCo env with a :meth:`~sb3_gps.costs.LocomotionCost.for_env` default.
    :param n_conditions: training reset states (seeds ``0 .. n_conditions - 1``).
    :param horizon: trajectory length of the guiding distributions.
    :param iterations: GPS iterations after the initial planning.
    :param selection_seeds: reset seeds on which :class:`~sb3_gps.callbacks.KeepBestPolicy` picks the policy.
    :param eval_seeds: held-out reset seeds of the final evaluation (apart from both of the above).
    :param eval_steps: episode length of the evaluation (gymnasium's stock limit).
    :param seed: seed of the model.
    :param progress_bar: show SB3's progress bar during ``learn``.
    :param gif_steps: steps of the rendered episode (from the first evaluation seed).
    """

    env_id: str = "Swimmer-v5"
    n_conditions: int = 2
    horizon: int = 500
    iterations: int = 30
    selection_seeds: tuple[int, ...] = tuple(range(2000, 2005))
    eval_seeds: tuple[int, ...] = tuple(range(1000, 1020))
    eval_steps: int = 1000
    seed: int = 0
    progress_bar: bool = True
    gif_steps: int = 500

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.n_conditions < 1 or self.eval_steps < 1:
            raise ValueError(
                f"need iterations, n_conditions and eval_steps >= 1, got {self.iterations}, {self.n_conditions}, "
                f"{self.eval_steps}"
            )
        overlap = set(self.eval_seeds) & (set(self.selection_seeds) | set(range(self.n_conditions)))
        if not self.eval_seeds or overlap:
            raise ValueError(
                f"eval_seeds must be non-empty and held out from the training and selection seeds; shared: "
                f"{sorted(overlap)}"
            )


def run_training_demo(settings: TrainingDemoSettings, out: Path) -> dict[str, Any]:
    """Train, evaluate, save and render; returns what ``evaluation.json`` holds.

    :param settings: the run's settings.
    :param out: output folder (created).
    :return: the evaluation record.
    """
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    model = ConstrainedGPS(
        "MlpPolicy",
        settings.env_id,
        n_conditions=settings.n_conditions,
        horizon=settings.horizon,
        tensorboard_log=str(out / "tensorboard"),
        seed=settings.seed,
    )
    keep_best = KeepBestPolicy(settings.env_id, seeds=settings.selection_seeds, max_steps=settings.eval_steps)
    model.learn(
        settings.iterations * model.steps_per_iteration,
        callback=[keep_best, StopTrainingOnIterations(settings.iterations)],
        tb_log_name="ConstrainedGPS",
        progress_bar=settings.progress_bar,
    )
    train_seconds = time.perf_counter() - start
    model.save(out / "model.zip")

    predict = deterministic_predictor(model)
    episodes = evaluate_policy_episodes(
        predict, settings.env_id, list(settings.eval_seeds), horizon=settings.horizon, max_steps=settings.eval_steps
    )
    returns = np.array([e.total_reward for e in episodes])
    reference = PUBLISHED_SCORES.get(("ppo", settings.env_id))
    gif_written = render_policy_gif(
        out / "policy.gif", settings.env_id, predict, settings.eval_seeds[0], settings.gif_steps
    )
    record: dict[str, Any] = {
        "settings": asdict(settings),
        "algorithm": "ConstrainedGPS",
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "fraction_healthy": float(np.mean([e.healthy_steps >= min(settings.horizon, e.length) for e in episodes])),
        "mean_velocity": float(np.mean([e.mean_velocity for e in episodes])),
        "episodes": [asdict(e) for e in episodes],
        "kept_iteration": keep_best.best_iteration,
        "selection_return": keep_best.best_return,
        "selection_evaluations": keep_best.evaluations,
        "train_seconds": train_seconds,
        "total_seconds": time.perf_counter() - start,
        "env_steps": int(model.num_timesteps),
        "simulated_steps": sim_steps(model),
        "reference": None if reference is None else asdict(reference),
        "gif": gif_written,
    }
    (out / "evaluation.json").write_text(json.dumps(record, indent=2) + "\n")
    if model.dynamics is not None:
        model.dynamics.close()
    return record


def summary_lines(record: dict[str, Any], out: Path) -> list[str]:
    """The demo's closing report, a line each.

    :param record: what :func:`run_training_demo` returned.
    :param out: its output folder.
    """
    s = record["settings"]
    lines = [
        f"{s['env_id']}: ConstrainedGPS, {s['n_conditions']} condition(s) x {s['horizon']} steps, "
        f"{s['iterations']} iterations, {record['train_seconds'] / 60:.1f} min of training "
        f"(policy of iteration {record['kept_iteration']} kept)",
        f"  held-out reset seeds {s['eval_seeds'][0]}-{s['eval_seeds'][-1]}, {s['eval_steps']} steps: "
        f"stock return {record['mean_return']:.1f} +- {record['std_return']:.1f}, "
        f"v_x {record['mean_velocity']:.3f} m/s",
    ]
    ref = record["reference"]
    if ref is not None:
        lines.append(
            f"  rl-zoo3 {ref['algo'].upper()} after {ref['n_timesteps'] / 1e6:.0f}M env steps ({ref['zoo_env_id']}): "
            f"{ref['mean_reward']:.1f} +- {ref['std_reward']:.1f}; this run used {record['env_steps'] / 1e6:.2f}M "
            f"sample env steps ({record['simulated_steps'] / 1e6:.1f}M simulated, FD and planning included)"
        )
    lines.append(
        f"  model.zip, evaluation.json, tensorboard/{' and policy.gif' if record['gif'] else ''} in {out}/ "
        f"(tensorboard --logdir {out / 'tensorboard'})"
    )
    return lines
