"""What limits an MPCGuidedGPS policy: the policy fit, or the coverage of its labels?

A DAgger policy that falls can fall for two reasons. Either it does not reproduce the teacher even on the states
it was trained on (the **fit**), or it reproduces them but meets states that no label is near (the
**coverage**). This script measures both for a trained model (issue 38, point 3):

* **training labels**: the policy's disagreement with the teacher on every label in the model's buffer;
* **held-out labels**: episodes of the policy's own actions (``beta = 0``) from held-out reset seeds, every
  visited state labelled by the same replanning teacher (``MPCGuidedGPS.label_episodes``). None of these
  labels is trained on.

For both it reports the precision-weighted squared error ``(mu_pi - mu) P (mu - mu_pi)``, which is the
teacher's own scale of what matters, and the RMS action error. It also reports the distance from each
held-out labelled state to the nearest training label, in the buffer's standardized observation coordinates,
beside the same nearest-neighbour distance inside the buffer (each label to its nearest other one, on a
subsample). A held-out error far above the training error, on states far from every label, says coverage. A
training error as large as the held-out one says fit.

Run it on the long run's last policy (its checkpoint) or on the kept policy (``model.zip``)::

    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 .venv/bin/python benchmarks/diagnose_mpc_gps.py \\
        --checkpoint benchmarks/results/gps/walker2d_long_seed0 --env Walker2d-v5 --seeds 1000 1001 \\
        --horizon 300 --workers 2 --out benchmarks/results/gps/walker2d_long_seed0/diagnosis_last.json
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np


def label_errors(policy_mean: np.ndarray, mean: np.ndarray, precision: np.ndarray) -> dict[str, float]:
    """The policy's disagreement with teacher labels.

    :param policy_mean: the policy's mean actions ``[N, nu]`` at the labelled states.
    :param mean: the teacher's mean actions ``[N, nu]``.
    :param precision: the teacher's precisions ``[N, nu, nu]``.
    :return: the median and mean precision-weighted squared error, and the RMS action error.
    """
    err = policy_mean - mean
    weighted = np.einsum("ni,nij,nj->n", err, precision, err)
    return {
        "labels": int(err.shape[0]),
        "weighted_sq_error_median": float(np.median(weighted)),
        "weighted_sq_error_mean": float(np.mean(weighted)),
        "rms_action_error": float(np.sqrt(np.mean(err**2))),
    }


def nearest_distances(queries: np.ndarray, points: np.ndarray, exclude_self: bool = False) -> np.ndarray:
    """Euclidean distance from each query to its nearest point (in blocks, to bound memory).

    :param queries: ``[M, d]``.
    :param points: ``[N, d]``.
    :param exclude_self: the queries are rows of ``points`` at the same positions: leave the zero distance out.
    :return: ``[M]``.
    """
    out = np.empty(queries.shape[0])
    for start in range(0, queries.shape[0], 256):
        block = queries[start : start + 256]
        d2 = np.sum(block**2, axis=1)[:, None] - 2.0 * block @ points.T + np.sum(points**2, axis=1)[None, :]
        if exclude_self:
            rows = np.arange(block.shape[0])
            d2[rows, start + rows] = np.inf
        out[start : start + block.shape[0]] = np.sqrt(np.maximum(np.min(d2, axis=1), 0.0))
    return out


def load_model(args: argparse.Namespace) -> Any:
    """The model to diagnose: the last policy of a run's checkpoint, or a saved model (the kept policy)."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_gps import MPCGuidedGPS

    if args.checkpoint is not None:
        import importlib.util

        spec = importlib.util.spec_from_file_location("train_mpc_gps", Path(__file__).with_name("train_mpc_gps.py"))
        assert spec is not None and spec.loader is not None
        script = importlib.util.module_from_spec(spec)
        # dataclasses resolve the script's string annotations through sys.modules, so it must be registered.
        sys.modules[spec.name] = script
        spec.loader.exec_module(script)
        source: Any = io.BytesIO(script.RunCheckpoint.read(args.checkpoint / script.CHECKPOINT_FILE).model_zip)
    else:
        source = args.model
    return MPCGuidedGPS.load(
        source,
        env=DummyVecEnv([lambda: Monitor(gym.make(args.env))]),
        executor=args.executor,
        n_workers=args.workers,
        n_threads=1,
        verbose=0,
    )


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path, help="a train_mpc_gps.py run folder: its checkpoint's last policy")
    src.add_argument("--model", type=Path, help="a saved MPCGuidedGPS model (e.g. the run's model.zip)")
    p.add_argument("--env", required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001], help="held-out reset seeds")
    p.add_argument("--horizon", type=int, default=300, help="steps of each held-out episode (at most)")
    p.add_argument("--executor", choices=("serial", "process"), default="process")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--neighbour-sample", type=int, default=2000, help="buffer labels in the nearest-neighbour baseline")
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    args = p.parse_args(argv)

    model = load_model(args)
    assert model.labels is not None and len(model.labels) > 0, "the model has no labels"
    buffer = model.labels
    model.horizon = args.horizon  # the held-out episodes' length; nothing is trained after this
    t0 = time.perf_counter()
    batch = model.label_episodes(args.seeds, iteration=10**6, beta=0.0)
    label_s = time.perf_counter() - t0
    model.close_executor()
    held_obs = np.concatenate([ep.obs for ep in batch.episodes])
    held_mean = np.concatenate([ep.mean for ep in batch.episodes])
    held_precision = np.concatenate([ep.precision for ep in batch.episodes])

    scale = np.std(buffer.obs, axis=0)
    scale = np.where(scale > 1e-8, scale, 1.0)
    centre = np.mean(buffer.obs, axis=0)
    train_z = (buffer.obs - centre) / scale
    held_z = (held_obs - centre) / scale
    rng = np.random.default_rng(0)
    sample = rng.choice(len(buffer), size=min(args.neighbour_sample, len(buffer)), replace=False)
    inside = nearest_distances(train_z[sample], train_z[sample], exclude_self=True)
    held_nn = nearest_distances(held_z, train_z)

    iterations = buffer.iteration
    recent = iterations >= np.max(iterations) - 4
    result: dict[str, Any] = {
        "env": args.env,
        "source": str(args.checkpoint or args.model),
        "model_iteration": int(model.iteration),
        "held_out_seeds": args.seeds,
        "held_out_horizon": args.horizon,
        "held_out_episodes": [
            {"seed": s, "steps": ep.steps, "terminated": ep.terminated, "stock_return": ep.stock_return}
            for s, ep in zip(args.seeds, batch.episodes, strict=True)
        ],
        "held_out_label_seconds": label_s,
        "training_labels": label_errors(model.policy.mean_numpy(buffer.obs), buffer.mean, buffer.precision),
        "training_labels_last_5_iterations": label_errors(
            model.policy.mean_numpy(buffer.obs[recent]), buffer.mean[recent], buffer.precision[recent]
        ),
        "held_out_labels": label_errors(model.policy.mean_numpy(held_obs), held_mean, held_precision),
        "nearest_label_distance": {
            "held_out_median": float(np.median(held_nn)),
            "held_out_p90": float(np.quantile(held_nn, 0.9)),
            "within_buffer_median": float(np.median(inside)),
            "within_buffer_p90": float(np.quantile(inside, 0.9)),
            "units": "standardized observation (buffer mean and std), Euclidean",
        },
    }
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))  # the script's output


if __name__ == "__main__":
    main()
