"""Is a trained MPCGuidedGPS policy limited by its optimizer's budget? Refit it on its own label buffer.

``diagnose_mpc_gps.py`` tells coverage from fit. When it says fit (the policy disagrees with the teacher on the
labels it was trained on), one cause is the optimizer: ``policy_fit_iterations`` L-BFGS iterations per
iteration of training may stop far from the least-squares minimum. This script loads a saved model (its
label buffer travels with it), continues the same precision-weighted fit (``MPCGuidedGPS.fit_labelled_policy``: the
capped precisions, then the closed-form std) for each ``--iterations`` in turn, and after each reports the
fit's loss, the error on the training labels (the diagnosis' measures) and the deterministic policy's
episodes from held-out reset seeds. Before refitting, it measures how much the teacher's actions differ between
nearest-neighbour labels (:func:`label_consistency`). A loss that falls while the episodes stay as they were
says the limit is not the optimizer's budget but what the labels ask of the policy class.

Run (the third long run's kept policy)::

    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 .venv/bin/python benchmarks/refit_mpc_gps.py \\
        --model benchmarks/results/gps/walker2d_long_capped_seed0/model.zip --env Walker2d-v5 \\
        --iterations 400 1600 --out benchmarks/results/gps/walker2d_long_capped_seed0/refit.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).parent))
from diagnose_mpc_gps import label_errors  # noqa: E402


def measure(model: Any, env_id: str, seeds: list[int], horizon: int) -> dict[str, Any]:
    """The policy's error on its training labels and its deterministic episodes from ``seeds``."""
    from sb3_gps.evaluation import evaluate_policy_episodes

    labels = model.labels
    precision = model.capped_label_precisions()
    errors = label_errors(model.policy.mean_numpy(labels.obs), labels.mean, precision)
    episodes = evaluate_policy_episodes(
        lambda o: model.predict(o, deterministic=True)[0], env_id, seeds, horizon=horizon, max_steps=horizon
    )
    return {
        "training_labels": errors,
        "healthy_steps": [e.healthy_steps for e in episodes],
        "mean_return": float(np.mean([e.total_reward for e in episodes])),
        "mean_velocity": float(np.mean([e.mean_velocity for e in episodes])),
    }


def label_consistency(model: Any, sample: int, seed: int = 0) -> list[dict[str, float]]:
    """How fast the teacher's actions vary between nearby labelled states, beside the policy's error there.

    Each of ``sample`` buffer labels is paired with its nearest other label (standardized observations); per
    band of that distance: the RMS difference of the two teacher actions, the fraction of pairs from the same
    iteration, and the policy's RMS error at the sampled labels. A policy error no larger than the pair
    difference at close pairs says the labels change faster between neighbours than the fit misses them by.
    """
    labels = model.labels
    z = (labels.obs - labels.obs.mean(0)) / (labels.obs.std(0) + 1e-8)
    idx = np.random.default_rng(seed).choice(len(z), min(sample, len(z)), replace=False)
    # The two nearest buffer labels of each sampled one: itself and its neighbour (a k-d tree, not the dense
    # [sample, N, d] differences).
    dists, hits = cKDTree(z).query(z[idx], k=2)
    own = hits[:, 0] == idx
    nearest = np.where(own, hits[:, 1], hits[:, 0])
    dist = np.where(own, dists[:, 1], dists[:, 0])
    pair_diff = labels.mean[idx] - labels.mean[nearest]
    policy_err = model.policy.mean_numpy(labels.obs[idx]) - labels.mean[idx]
    bands = []
    for lo, hi in ((0.0, 0.25), (0.25, 0.5), (0.5, 1.0), (1.0, np.inf)):
        s = (dist >= lo) & (dist < hi)
        if not np.any(s):
            continue
        bands.append({
            "distance_from": lo,
            "distance_to": None if np.isinf(hi) else float(hi),  # None: no upper bound (JSON has no inf)
            "labels": int(s.sum()),
            "teacher_pair_rms_difference": float(np.sqrt(np.mean(pair_diff[s] ** 2))),
            "same_iteration_fraction": float(np.mean(labels.iteration[idx][s] == labels.iteration[nearest][s])),
            "policy_rms_error": float(np.sqrt(np.mean(policy_err[s] ** 2))),
        })
    return bands


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, required=True, help="a saved MPCGuidedGPS model (with its label buffer)")
    p.add_argument("--env", required=True)
    p.add_argument("--iterations", type=int, nargs="+", default=[400, 1600], help="L-BFGS iterations of each refit")
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(1000, 1005)), help="held-out reset seeds")
    p.add_argument("--horizon", type=int, default=1000)
    p.add_argument("--consistency-sample", type=int, default=3000, help="labels paired with their nearest label")
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    args = p.parse_args(argv)

    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_gps import MPCGuidedGPS

    model = MPCGuidedGPS.load(
        args.model, env=DummyVecEnv([lambda: Monitor(gym.make(args.env))]), n_threads=1, verbose=0
    )
    if model.labels is None:
        raise SystemExit(f"{args.model} holds no label buffer to refit on")
    consistency = label_consistency(model, args.consistency_sample)
    for band in consistency:
        print(json.dumps(band), flush=True)
    rows = [{"refit_iterations": 0, "fit_seconds": 0.0, **measure(model, args.env, args.seeds, args.horizon)}]
    print(json.dumps(rows[-1]), flush=True)
    for k in args.iterations:
        t0 = time.perf_counter()
        loss_before, loss_after, accepted = model.fit_labelled_policy(k)
        rows.append({
            "refit_iterations": k,
            "fit_seconds": time.perf_counter() - t0,
            "loss_before": loss_before,
            "loss_after": loss_after,
            "accepted": accepted,
            **measure(model, args.env, args.seeds, args.horizon),
        })
        print(json.dumps(rows[-1]), flush=True)
    report = {"model": str(args.model), "env": args.env, "labels": int(model.labels.obs.shape[0]),
              "seeds": args.seeds, "horizon": args.horizon, "label_consistency": consistency, "rows": rows}
    if args.out is not None:
        args.out.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
