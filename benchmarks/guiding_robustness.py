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
(:func:`~sb3_gps.trajopt.backward_pass.backward_pass` with ``feedforward=False``). ``--tracking`` adds
TVLQR tracking gains (:class:`~sb3_gps.trajopt.tracking.PlanarTrackingFeedback`): the same free-set recursion
on a diagonal cost of every state deviation, the classic way to hold a nominal trajectory; ``--tracking-groups``
weights a planar model's coordinate groups separately, the forward position included, so that a lagging
sample is pulled back into step with the nominal's foot contacts. A model that declares its guiding feedback
(:class:`~sb3_gps.trajopt.tracking.GuidingPreference`, the thesis walkers) adds it as the law ``declared``,
the gains the GPS classes sample with there; ``--action-std`` then should be its declared action std too.

On the thesis models (``sb3_gps/ThesisHopper-v0``, ``sb3_gps/ThesisWalker2d-v0``) the samples also carry
the env's motor noise (``MujocoDynamics.draw_motor_noise``, as the GPS classes' sample rollouts; off with
``--no-motor-noise``), and every sample's total cost is reported beside its health: the mean and the
``+-2 sigma`` band over the samples, and the nominal's own cost (the "initial example"); ``--motor-scale``
scales that noise for a sweep, and ``--contacts`` sets every geom's contact parameters as ``bench_planning.py``
does. ``--ground`` adds
:class:`~sb3_gps.costs.ground.GroundPenetrationCost` to the cost and ``--cost`` overrides
``LocomotionCost.for_env``'s arguments, as in ``bench_planning.py``, whose ``--save`` file ``--load-plan``
reads (its soft controller, at the planner's temperature, is scaled here as the GPS classes scale it).

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/guiding_robustness.py --env Hopper-v5``
(``--load``/``--save`` a planned q as ``.npz`` to skip the few minutes of planning).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any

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
    from sb3_gps.trajopt.tracking import PlanarTrackingFeedback, declared_guiding

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--T", type=int, default=500)
    p.add_argument("--seed", type=int, default=0, help="reset seed of the planned condition")
    p.add_argument("--action-std", type=float, default=0.1)
    p.add_argument("--samples", type=int, default=20)
    p.add_argument(
        "--scales",
        type=float,
        nargs="+",
        default=[1.0, 0.3, 0.1],
        help="scales of q's noise std to sample at (0: the motor noise alone)",
    )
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
    p.add_argument("--cost", nargs="*", default=[], metavar="NAME=VALUE", help="LocomotionCost.for_env overrides")
    p.add_argument(
        "--ground",
        type=float,
        nargs=3,
        default=None,
        metavar=("WEIGHT", "ALLOWANCE", "BOUND"),
        help="add a GroundPenetrationCost with these parameters",
    )
    p.add_argument("--no-motor-noise", action="store_true", help="samples without the env's motor noise")
    p.add_argument(
        "--average-control",
        type=float,
        nargs="+",
        default=None,
        help="the thesis models' average |u| (scalar or per actuator) that scales the motor noise",
    )
    p.add_argument("--load-plan", type=Path, default=None, help="a bench_planning.py --save file (unscaled q)")
    p.add_argument("--gain-scale", type=float, default=1.0, help="multiply both feedback laws' gains by this")
    p.add_argument(
        "--tracking",
        type=float,
        nargs=3,
        action="append",
        default=[],
        metavar=("W_POS", "W_VEL", "R"),
        help="also sample with TVLQR tracking gains of the nominal: the free-set LQR of the cost "
        "W_POS |dq|^2 + W_VEL |dv|^2 + R |du|^2 on the nominal's linearization (forward position free); "
        "repeatable",
    )
    p.add_argument(
        "--tracking-groups",
        type=float,
        nargs=7,
        action="append",
        default=[],
        metavar=("W_X", "W_ROOT", "W_JOINT", "W_VX", "W_VROOT", "W_VJOINT", "R"),
        help="like --tracking, with a weight per group of a planar model's coordinates: the forward position, "
        "the root's height and pitch, the joint angles, and their velocities; repeatable",
    )
    p.add_argument(
        "--contacts",
        type=float,
        nargs=7,
        default=None,
        metavar="X",
        help="solref (2) and solimp (5) set on every geom, as bench_planning.py --contacts",
    )
    p.add_argument(
        "--motor-scale", type=float, default=1.0, help="multiply the samples' motor noise by this (a noise sweep)"
    )
    p.add_argument("--load", type=Path, default=None)
    p.add_argument("--save", type=Path, default=None)
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    env_kwargs = {} if args.average_control is None else {"average_control": args.average_control}
    env = gym.make(args.env, **env_kwargs)
    if args.soften_contacts is not None:
        timeconst, width = args.soften_contacts
        model = env.unwrapped.model  # type: ignore[attr-defined]
        model.geom_solref[:, 0] = timeconst
        # solimp = (d0, dwidth, width, ...): impedance rises from 0 to 0.95 over `width` of penetration.
        model.geom_solimp[:, 0] = 0.0
        model.geom_solimp[:, 1] = 0.95
        model.geom_solimp[:, 2] = width
    if args.contacts is not None:
        from sb3_gps.envs.thesis_models import ContactSmoothing

        ContactSmoothing.from_values(args.contacts).apply(env.unwrapped.model)  # type: ignore[attr-defined]
    dyn = MujocoDynamics.from_env(env)
    overrides = {k: float(v) for k, v in (item.split("=", 1) for item in args.cost)}
    if args.target_velocity is not None:
        overrides["target_velocity"] = args.target_velocity
    if args.control_weight is not None:
        overrides["control_weight"] = args.control_weight
    cost: Any = LocomotionCost.for_env(args.env, **overrides)
    from sb3_gps.costs.ground import GroundPenetrationCost

    if args.ground is not None:  # replaces the penalty that the env declares for its contacts, if any
        weight, allowance, bound = args.ground
        cost = cost + GroundPenetrationCost(env.unwrapped.model, weight=weight, allowance=allowance, bound=bound)  # type: ignore[attr-defined]
    elif (declared := GroundPenetrationCost.declared_by(env)) is not None:
        cost = cost + declared
    health = gym_health_ranges(args.env)
    T = args.T
    x0 = dyn.initial_state(seed=args.seed)
    lo, hi = dyn.control_bounds if dyn.control_bounds is not None else (-np.ones(dyn.nu), np.ones(dyn.nu))
    half_range = 0.5 * (hi - lo)
    t0 = time.perf_counter()
    if args.load is not None:
        q = LinearGaussianController.from_arrays(dict(np.load(args.load)), dyn.state_diff)
    else:
        if args.load_plan is not None:
            saved = dict(np.load(args.load_plan))
            if not np.allclose(saved["x0"], x0):
                raise ValueError(f"{args.load_plan} was planned from another start than reset seed {args.seed}")
            if "K" in saved:
                c = LinearGaussianController.from_arrays(saved, dyn.state_diff)
            else:  # a nominal only: the soft controller at it (one linearization and backward pass)
                solved = ILQG(dyn, cost).solve(x0, saved["U"], max_iter=0)
                if solved.controller is None:
                    raise RuntimeError(f"no soft controller at the nominal of {args.load_plan}")
                c = solved.controller
        else:
            c = TrajectoryPlanner.for_env(args.env, dyn, cost).plan(x0, T).controller
        # The GPS algorithms' automatic temperature: scale the covariance (the temperature) so that the median
        # action std is action_std of half the control range.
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
    feedback_laws: list[tuple[str, np.ndarray]] = [
        ("box_qp", args.gain_scale * q.K),
        ("free_set", args.gain_scale * K_free),
    ]

    def tracking_gains(law: PlanarTrackingFeedback) -> np.ndarray:
        return law.gains(A, B, q.U_ref, dyn.nq, dyn.nv, dyn.control_bounds)

    for w_pos, w_vel, r in args.tracking:  # every coordinate alike but the forward position, which the gait changes
        law = PlanarTrackingFeedback(0.0, w_pos, w_pos, w_vel, w_vel, w_vel, r)
        feedback_laws.append((f"tracking_{w_pos:g}_{w_vel:g}_{r:g}", tracking_gains(law)))
    for *groups, r in args.tracking_groups:
        law = PlanarTrackingFeedback(*groups, control=r)
        feedback_laws.append(("tracking_" + "_".join(f"{w:g}" for w in (*groups, r)), tracking_gains(law)))
    if (declared := declared_guiding(env).feedback) is not None:  # what the GPS classes use on this model
        feedback_laws.append(("declared", tracking_gains(declared)))

    rng = np.random.default_rng(0)
    noise = rng.standard_normal((args.samples, T, dyn.nu))
    motor = None if args.no_motor_noise else dyn.draw_motor_noise(np.random.default_rng(1), args.samples, T)
    if motor is not None:
        motor = args.motor_scale * motor

    def cost_stats(X: np.ndarray, U: np.ndarray, healthy: np.ndarray) -> dict[str, float]:
        totals = np.sum(cost.value(X, U), axis=-1)
        mean, std = float(np.mean(totals)), float(np.std(totals))
        # A fall's health barrier dwarfs a gait's cost, so the healthy samples' own mean is shown beside.
        kept = float(np.mean(totals[healthy])) if np.any(healthy) else float("nan")
        return {
            "cost_mean": mean,
            "cost_minus_2sd": mean - 2 * std,
            "cost_plus_2sd": mean + 2 * std,
            "healthy_cost_mean": kept,
        }

    starts = np.stack([dyn.initial_state(seed=1000 + i) for i in range(args.starts)])
    nominal = healthy_steps(q.X_ref)
    result: dict[str, object] = {
        "env": args.env,
        "soften_contacts": args.soften_contacts,
        "contacts": args.contacts,
        "motor_scale": args.motor_scale,
        "T": T,
        "plan_seconds": plan_s,
        "nominal_healthy_steps": int(nominal),
        "nominal_cost": float(np.sum(cost.value(q.X_ref, q.U_ref))),
        "motor_noise_std": None if motor is None else dyn.motor_noise_std.tolist(),  # type: ignore[union-attr]
        "cost": repr(cost),
        "nominal_velocity": float((q.X_ref[-1, 0] - q.X_ref[0, 0]) / (T * dyn.dt)),
        "saturated_fraction": float(np.mean(np.abs(q.U_ref - 0.5 * (hi + lo)) >= half_range - 1e-9)),
        "zero_feedback_rows_box_qp": np.all(q.K == 0.0, axis=2).mean(axis=0).tolist(),
        "max_gain_box_qp": float(np.linalg.norm(q.K, axis=(1, 2)).max()),
        "max_gain_free_set": float(np.linalg.norm(K_free, axis=(1, 2)).max()),
        "gain_scale": args.gain_scale,
        "max_gain_tracking": {name: float(np.linalg.norm(K, axis=(1, 2)).max()) for name, K in feedback_laws[2:]},
    }
    for name, K in feedback_laws:
        for s in args.scales:
            c = LinearGaussianController(q.X_ref, q.U_ref, K, q.k, q.chol * s, dyn.state_diff, dyn.control_bounds)
            X, U = dyn.rollout_feedback(np.broadcast_to(x0, (args.samples, dyn.nx)).copy(), c, noise, motor)
            h = healthy_steps(X)
            result[f"{name}_noise_{s}"] = {
                "healthy_all": float(np.mean(h >= T)),
                "median_steps": float(np.median(h)),
                **cost_stats(X, U, h >= T),
            }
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
        if isinstance(value, dict) and "healthy_all" in value:
            band = (
                f", cost {value['cost_mean']:.1f} [{value['cost_minus_2sd']:.1f}, {value['cost_plus_2sd']:.1f}]"
                f", healthy samples' {value['healthy_cost_mean']:.1f}"
                if "cost_mean" in value
                else ""
            )
            print(
                f"{key:28s} healthy for all {T} steps: {value['healthy_all']:.2f}, median {value['median_steps']:.0f}"
                + band
            )
        else:
            print(f"{key:28s} {value}")


if __name__ == "__main__":
    main()
