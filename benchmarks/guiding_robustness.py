"""Can a guiding distribution's time-varying linear feedback keep a stock MuJoCo walker on its feet?

GPS trains its policy to reproduce the guiding distributions ``q(u | x) = N(U_t + K_t (x - X_t), A_t)``
around each condition's nominal trajectory, so a policy that imitates q well is at most as robust as q's
own feedback. This benchmark plans one condition the way the GPS algorithms do (MPC + soft iLQG from the
env's reset state with seed ``--seed``, covariance scaled to a median action std of ``--action-std`` of half
the control range, as ``initial_action_std``), then measures on the true dynamics:

* **noisy samples**: rollouts of q with its covariance scaled by 1, 0.3 and 0.1 -- how many pass the env's
  own health check for all T steps, and the median number of healthy steps;
* **held-out starts**: q's deterministic feedback (and, for comparison, its open-loop actions) from
  ``--starts`` other reset states -- the evaluation protocol of the GPS policies.

Two feedback laws are compared: q's own ``K`` (the box-QP gains of the final soft iLQG backward pass, zero
for controls that the Newton step would push past a bound) and the *free-set* gains, an LQR recursion at
the nominal in which only controls that sit at a bound with the gradient pointing outward are clamped
(:func:`~sb3_gps.trajopt.backward_pass.backward_pass` with ``feedforward=False``).

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/guiding_robustness.py --env Hopper-v5``
(``--load``/``--save`` a planned q as ``.npz`` to skip the few minutes of planning).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import gymnasium as gym
import numpy as np


def main() -> None:
    from sb3_gps.algos.temperature import half_control_range, temperature_factor_for_action_std
    from sb3_gps.costs import LocomotionCost
    from sb3_gps.costs.locomotion import gym_health_ranges
    from sb3_gps.dynamics import MujocoDynamics
    from sb3_gps.trajopt import ILQG, backward_pass
    from sb3_gps.trajopt.controller import LinearGaussianController
    from sb3_gps.trajopt.planner import TrajectoryPlanner

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--T", type=int, default=500)
    p.add_argument("--seed", type=int, default=0, help="reset seed of the planned condition")
    p.add_argument("--action-std", type=float, default=0.1)
    p.add_argument("--samples", type=int, default=20)
    p.add_argument("--starts", type=int, default=20, help="held-out reset states (seeds 1000, 1001, ...)")
    p.add_argument("--target-velocity", type=float, default=None, help="override the cost's v*")
    p.add_argument("--control-weight", type=float, default=None, help="override the cost's w_u")
    p.add_argument(
        "--soften-contacts",
        type=float,
        nargs=2,
        metavar=("TIMECONST", "WIDTH"),
        default=None,
        help="plan and simulate with every geom's solref time constant and solimp width set to these (the "
        "thesis used smoothed contacts); the health check and cost stay the env's",
    )
    p.add_argument("--load", type=Path, default=None)
    p.add_argument("--save", type=Path, default=None)
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    env = gym.make(args.env)
    if args.soften_contacts is not None:
        timeconst, width = args.soften_contacts
        model = env.unwrapped.model  # type: ignore[attr-defined]
        model.geom_solref[:, 0] = timeconst
        # solimp = (d0, dwidth, width, ...): impedance rises from 0 to 0.95 over `width` of penetration.
        model.geom_solimp[:, 0] = 0.0
        model.geom_solimp[:, 1] = 0.95
        model.geom_solimp[:, 2] = width
    dyn = MujocoDynamics.from_env(env)
    cost = LocomotionCost.for_env(args.env, target_velocity=args.target_velocity, control_weight=args.control_weight)
    health = gym_health_ranges(args.env)
    T = args.T
    x0 = dyn.initial_state(seed=args.seed)
    lo, hi = dyn.control_bounds if dyn.control_bounds is not None else (-np.ones(dyn.nu), np.ones(dyn.nu))
    half_range = 0.5 * (hi - lo)
    t0 = time.perf_counter()
    if args.load is not None:
        q = LinearGaussianController.from_arrays(dict(np.load(args.load)), dyn.state_diff)
    else:
        plan = TrajectoryPlanner.for_env(args.env, dyn, cost).plan(x0, T)
        if plan.controller is None:
            raise RuntimeError("soft iLQG returned no controller")
        # The GPS algorithms' automatic temperature: scale the covariance (the temperature) so that the median
        # action std is action_std of half the control range.
        c = plan.controller
        q = c.scaled(
            temperature_factor_for_action_std(c, args.action_std, half_control_range(dyn.control_bounds, dyn.nu))
        )
    plan_s = time.perf_counter() - t0
    if args.save is not None:
        np.savez(args.save, **q.to_arrays())

    def healthy_steps(X: np.ndarray) -> np.ndarray:
        ok = health.healthy(X, dyn.nq, dyn.nv)[..., 1:]  # the health check runs after each step
        return np.where(ok.all(axis=-1), T, np.argmin(ok, axis=-1))

    # Free-set gains at the nominal (see the module docstring): the backward pass of a nominal held fixed.
    A, B, d = ILQG(dyn, cost).expand(q.X_ref, q.U_ref, cost)
    held = backward_pass(A, B, d.lx, d.lu, d.lxx, d.luu, d.lux, bounds=dyn.control_bounds, U=q.U_ref, feedforward=False)
    if held is None:
        raise RuntimeError("Q_uu is not positive definite at the nominal: no free-set gains")
    K_free = held.K

    rng = np.random.default_rng(0)
    noise = rng.standard_normal((args.samples, T, dyn.nu))
    starts = np.stack([dyn.initial_state(seed=1000 + i) for i in range(args.starts)])
    nominal = healthy_steps(q.X_ref)
    result: dict[str, object] = {
        "env": args.env,
        "soften_contacts": args.soften_contacts,
        "T": T,
        "plan_seconds": plan_s,
        "nominal_healthy_steps": int(nominal),
        "nominal_velocity": float((q.X_ref[-1, 0] - q.X_ref[0, 0]) / (T * dyn.dt)),
        "saturated_fraction": float(np.mean(np.abs(q.U_ref - 0.5 * (hi + lo)) >= half_range - 1e-9)),
        "zero_feedback_rows_box_qp": np.all(q.K == 0.0, axis=2).mean(axis=0).tolist(),
        "max_gain_box_qp": float(np.linalg.norm(q.K, axis=(1, 2)).max()),
        "max_gain_free_set": float(np.linalg.norm(K_free, axis=(1, 2)).max()),
    }
    for name, K in (("box_qp", q.K), ("free_set", K_free)):
        for s in (1.0, 0.3, 0.1):
            c = LinearGaussianController(q.X_ref, q.U_ref, K, q.k, q.chol * s, dyn.state_diff, dyn.control_bounds)
            X, _ = dyn.rollout_feedback(np.broadcast_to(x0, (args.samples, dyn.nx)).copy(), c, noise)
            h = healthy_steps(X)
            result[f"{name}_noise_{s}"] = {"healthy_all": float(np.mean(h >= T)), "median_steps": float(np.median(h))}
        c = LinearGaussianController(q.X_ref, q.U_ref, K, q.k, None, dyn.state_diff, dyn.control_bounds)
        X, _ = dyn.rollout_feedback(starts.copy(), c)
        h = healthy_steps(X)
        result[f"{name}_held_out_starts"] = {"healthy_all": float(np.mean(h >= T)), "median_steps": float(np.median(h))}
    c = LinearGaussianController(q.X_ref, q.U_ref, 0.0 * q.K, q.k, None, dyn.state_diff, dyn.control_bounds)
    X, _ = dyn.rollout_feedback(starts.copy(), c)
    h = healthy_steps(X)
    result["open_loop_held_out_starts"] = {"healthy_all": float(np.mean(h >= T)), "median_steps": float(np.median(h))}
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))
    for key, value in result.items():
        if isinstance(value, dict):
            print(
                f"{key:28s} healthy for all {T} steps: {value['healthy_all']:.2f}, median {value['median_steps']:.0f}"
            )
        else:
            print(f"{key:28s} {value}")


if __name__ == "__main__":
    main()
