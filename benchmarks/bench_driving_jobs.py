"""The driving experiment with one process against ``--jobs N``: wall times, their ratio, equal results.

Runs ``sb3_gps.bench.ioc_driving`` twice with the same options, in fresh output folders (so both drive their
demos), first with ``--jobs 1`` and then with ``--jobs N``. Prints and writes both wall times, their ratio and
whether the two ``results.json`` agree exactly once the seconds are taken out
(:func:`~sb3_gps.bench.ioc_driving.without_timings`). Set ``OMP_NUM_THREADS=1`` (the ``--jobs 1`` run's BLAS
threads) so that the two runs use the same arithmetic.

Usage: ``python benchmarks/bench_driving_jobs.py [--jobs 2] [--out F] [-- experiment options]``; the default
experiment is one style at quick IOC settings with four GP noise candidates.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
import time
from pathlib import Path

from sb3_gps.bench import ioc_driving

DEFAULT_EXPERIMENT = (
    "--styles tailgater --n-train 8 --n-holdout 8 --horizon 60 --quick --no-gif --gp-noise 0.3 1 3 10".split()
)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--jobs", type=int, default=2, help="processes of the second run")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/ioc/driving/jobs_speedup.json"))
    p.add_argument("experiment", nargs="*", default=DEFAULT_EXPERIMENT, help="the experiment's options (after --)")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    seconds, results = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for jobs in (1, args.jobs):
            options = [*args.experiment, "--jobs", str(jobs), "--out", str(Path(tmp) / f"jobs{jobs}")]
            start = time.perf_counter()
            results[jobs] = ioc_driving.execute(ioc_driving.build_parser().parse_args(options))
            seconds[jobs] = time.perf_counter() - start
    summary = {
        "experiment": args.experiment,
        "jobs": args.jobs,
        "cpus": os.cpu_count(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "one_process_s": seconds[1],
        "jobs_s": seconds[args.jobs],
        "speedup": seconds[1] / seconds[args.jobs],
        "identical_results": ioc_driving.without_timings(results[1]) == ioc_driving.without_timings(results[args.jobs]),
    }
    print(json.dumps(summary, indent=2))  # noqa: T201  (a benchmark script's output)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=2) + "\n")


if __name__ == "__main__":
    main()
