"""Planning the initial distributions against loading them from a :class:`~sb3_gps.trajopt.plan_cache.PlanCache`.

Two GPS models with the same settings (and different seeds) build their initial distributions into one
fresh cache folder: the first plans (a miss), the second loads (a hit). Prints and writes the two wall times,
their ratio, and whether the loaded controllers equal the planned ones bit for bit.

Usage: ``python benchmarks/bench_plan_cache.py [--env Swimmer-v5] [--horizon 10] [--conditions 2] [--out F]``
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from sb3_gps.algos import ConstrainedGPS


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="Swimmer-v5")
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--conditions", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/plan_cache.json"))
    args = p.parse_args()
    kw = {"horizon": args.horizon, "n_conditions": args.conditions, "n_threads": 1}
    with tempfile.TemporaryDirectory() as cache:
        times, plans = [], []
        for seed in (0, 1):
            model = ConstrainedGPS("MlpPolicy", args.env, seed=seed, plan_cache=cache, **kw)
            t0 = time.perf_counter()
            plans.append([c.to_arrays() for c in model.initial_controllers()])
            times.append(time.perf_counter() - t0)
        assert model.plan_cache is not None
        hits = model.plan_cache.hits
    identical = all(
        a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a) for a, b in zip(*plans, strict=True)
    )
    result = {
        "env": args.env,
        "horizon": args.horizon,
        "conditions": args.conditions,
        "miss_s": times[0],
        "hit_s": times[1],
        "speedup": times[0] / times[1],
        "second_model_hits": hits,
        "bit_identical": identical,
        "threads": 1,
    }
    print(json.dumps(result, indent=2))  # noqa: T201  (a benchmark script's output)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
