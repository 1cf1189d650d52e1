"""Every GPS class at its defaults (no ``cost=``) on every Gymnasium MuJoCo v5 env: construct, two iterations, predict.

Tiny settings (``horizon=10``, one condition, one simulation thread, an 8-unit policy; MPCGuidedGPS with a
10-step teacher window) so that all 44 pairs run in about 20 minutes on 2 cores; it checks that the defaults
work, not that anything learns. One pair per process, so one crash does not hide the others:

    for e in Reacher InvertedPendulum InvertedDoublePendulum Pusher Swimmer Hopper Walker2d HalfCheetah Ant \
             Humanoid HumanoidStandup; do
      for a in ConstrainedGPS ISGPS VariationalGPS MPCGuidedGPS; do
        OMP_NUM_THREADS=1 timeout 300 .venv/bin/python benchmarks/default_costs_smoke.py $e-v5 $a | grep RESULT
      done
    done

Each pair prints one ``RESULT env algo ok|FAIL ...`` line (``benchmarks/results/defaults/summary.txt``).
"""

from __future__ import annotations

import argparse
import time
import traceback

import numpy as np


def main() -> None:
    import sb3_gps
    from sb3_gps.callbacks import StopTrainingOnIterations
    from sb3_gps.trajopt.teacher import TeacherSettings

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("env_id")
    parser.add_argument("algo", choices=["ConstrainedGPS", "ISGPS", "VariationalGPS", "MPCGuidedGPS"])
    args = parser.parse_args()
    kwargs: dict[str, object] = {}
    if args.algo == "MPCGuidedGPS":
        kwargs["teacher_settings"] = TeacherSettings(
            horizon=10, iterations_per_replan=1, replan_every=1, initial_iterations=5
        )
    start = time.perf_counter()
    try:
        model = getattr(sb3_gps, args.algo)(
            "MlpPolicy",
            args.env_id,
            horizon=10,
            n_conditions=1,
            n_threads=1,
            seed=0,
            policy_kwargs={"net_arch": [8]},
            policy_fit_iterations=5,
            **kwargs,
        )
        model.learn(10**6, callback=StopTrainingOnIterations(2))
        action, _ = model.predict(model.env.reset(), deterministic=True)
        status = f"ok it={model.iteration} finite={np.all(np.isfinite(action))}"
    except Exception as exc:  # a smoke check reports every failure instead of stopping at the first
        status = f"FAIL {type(exc).__name__}: {str(exc)[:150]}"
        traceback.print_exc()
    print(f"RESULT {args.env_id} {args.algo} {status} {time.perf_counter() - start:.0f}s", flush=True)


if __name__ == "__main__":
    main()
