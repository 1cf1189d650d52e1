"""Planning time of one thesis-model condition against full-horizon linearizations, timed in the same run.

For each thesis model (``sb3_gps/ThesisHopper-v0``, ``sb3_gps/ThesisWalker2d-v0``): plan one ``T = 500``
condition with ``TrajectoryPlanner.for_env`` (MPC, then full-horizon soft iLQG) from the reset state of seed
``--seed`` (what the GPS classes plan from: ``GuidedPolicySearch`` draws its conditions from reset seeds
``condition_seed, condition_seed + 1, ...``) or, with ``--start nominal``, from the env's noise-free initial
state; then time one full-horizon ``MujocoDynamics.linearize`` at the planned nominal (median of
``--lin-reps``) on the same dynamics and threads. Reported per env: planning seconds, their ratio to one
linearization (goal: <= 150), the steps that pass the env's own health check when the nominal's actions are
replayed through ``env.step`` with the motor noise off (the planner's noise-free model; goal: all T), and the
mean forward velocity (the env's ``x_velocity``) against the cost's ``v*`` (goal: within 10 % of the
thesis' 1.5 and 2.1 m/s). The cost is the env's default (``sb3_gps.costs.default_cost``) unless ``--cost``
overrides its terms; for a phased one (``sb3_gps/ThesisWalker2dPrancing-v0``: walk, then prance) each phase's
mean velocity and torso height are reported against its targets.

Also reported: the deepest ground penetration of the replayed healthy steps. For experiments the planner's
settings (``--replan-every``, ``--horizon``, ``--iters``, ``--fresh``, ...), the cost (``--cost
name=value``) and the contacts (``--contacts``: solref and solimp on every geom) may be overridden; the
JSON records the overrides and the planner's fingerprint. ``benchmarks/results/planning/README.md`` has
the measured settings.

Run: ``.venv/bin/python benchmarks/bench_planning.py [--T 500] [--out benchmarks/results/planning]``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

THESIS_VSTAR = {"sb3_gps/ThesisHopper-v0": 1.5, "sb3_gps/ThesisWalker2d-v0": 2.1}
"""The thesis' target velocities (§5.5), which the goal is measured against."""


def ground_contact(env: Any, x0: np.ndarray, U: np.ndarray) -> tuple[float, float]:
    """Replay ``U`` from ``x0`` through ``env.step``: the deepest penetration of any contact (m) and the
    fraction of steps with a contact."""
    from sb3_gps.evaluation import set_env_state

    u = env.unwrapped
    u.reset(seed=0)
    set_env_state(env, x0)
    deepest, touching = 0.0, 0
    for a in U:
        u.step(a)
        dist = [float(u.data.contact[i].dist) for i in range(u.data.ncon)]
        if dist:
            touching += 1
            deepest = max(deepest, -min(dist))
    return deepest, touching / max(len(U), 1)


def bench_planning(env_id: str, T: int, start: str, seed: int, lin_reps: int, threads: int | None,
                   overrides: dict[str, Any], cost_overrides: dict[str, float],
                   contacts: Any = None, ground: dict[str, float] | None = None,
                   inward_control_differences: bool | None = None) -> dict[str, Any]:
    import gymnasium as gym

    import sb3_gps  # noqa: F401  (registers the thesis models)
    from sb3_gps.costs import GroundPenetrationCost, LocomotionCost, PhasedCost, SumCost, default_cost
    from sb3_gps.dynamics import MujocoDynamics
    from sb3_gps.evaluation import replay_in_env
    from sb3_gps.trajopt.planner import TrajectoryPlanner

    made = gym.make(env_id)
    if contacts is not None:
        contacts.apply(made.unwrapped.model)  # type: ignore[attr-defined]
    dyn = MujocoDynamics.from_env(made, n_threads=threads, inward_control_differences=inward_control_differences)
    # The env's default cost (a phased one for the prancing walker) unless the command line overrides its terms.
    cost: Any = LocomotionCost.for_env(env_id, **cost_overrides) if cost_overrides else default_cost(made)
    if cost_overrides and (declared := GroundPenetrationCost.declared_by(made)) is not None:
        cost = cost + declared  # the env's own penetration term stays unless --ground replaces it

    def motion_term(c: Any) -> Any:
        """The locomotion (or phased) term that reports the targets: a default cost may add the env's ground
        penalty to it, and to each phase of a phased one."""
        parts = c.terms if isinstance(c, SumCost) else (c,)
        return next(t for t in parts if isinstance(t, (LocomotionCost, PhasedCost)))

    terms = cost.terms if isinstance(cost, SumCost) else (cost,)
    motion = motion_term(cost)
    phased = motion if isinstance(motion, PhasedCost) else None
    locomotion: Any = motion if phased is None else motion_term(phased.before)
    if ground:
        # --ground replaces the env's declared penetration term.
        cost = SumCost([t for t in terms if not isinstance(t, GroundPenetrationCost)] or [motion])
        cost = cost + GroundPenetrationCost(
            made.unwrapped.model,  # type: ignore[attr-defined]
            allowance=ground["allowance"],
            bound=ground["bound"],
            weight=ground["weight"],
        )
    if overrides:
        kwargs = dict(TrajectoryPlanner.env_settings(env_id))
        kwargs.update(overrides)
        planner = TrajectoryPlanner(dyn, cost, **kwargs)
    else:
        planner = TrajectoryPlanner.for_env(env_id, dyn, cost)
    x0 = dyn.nominal_initial_state() if start == "nominal" else dyn.initial_state(seed=seed)
    lin: list[float] = []

    def time_linearize(X: np.ndarray, U: np.ndarray) -> None:
        for _ in range(lin_reps):
            t1 = time.perf_counter()
            dyn.linearize(X, U)
            lin.append(time.perf_counter() - t1)

    # One full-horizon linearization, timed before planning (along a rollout of zero controls) and after it
    # (along the nominal), so that a change in the machine's load during the run hits both sides alike.
    U0 = np.zeros((T, dyn.nu))
    time_linearize(dyn.rollout(x0, U0), U0)
    steps0 = dyn.simulated_steps
    t0 = time.perf_counter()
    plan = planner.plan(x0, T, planner.default_initial_guess())
    plan_s = time.perf_counter() - t0
    sim_steps = dyn.simulated_steps - steps0
    time_linearize(plan.X, plan.U)
    lin_s = float(np.median(lin))
    env = gym.make(env_id, motor_noise=0.0)
    if contacts is not None:
        contacts.apply(env.unwrapped.model)  # type: ignore[attr-defined]
    mpc_replay = replay_in_env(env, x0, plan.mpc.U)
    replay = replay_in_env(env, x0, plan.U)
    healthy = replay.steps_healthy
    deepest, touching = ground_contact(env, x0, plan.U[:healthy])
    env.close()
    row = {
        "env": env_id,
        "T": T,
        "start": "nominal" if start == "nominal" else f"reset seed {seed}",
        "threads": dyn.n_threads,
        "planner": planner.fingerprint(),
        "inward_control_differences": dyn.inward_control_differences,
        "plan_seconds": plan_s,
        "mpc_seconds": plan.mpc_seconds,
        "refine_seconds": plan.refine_seconds,
        "mpc_replans": int(np.count_nonzero(plan.mpc.iterations)),
        "mpc_iterations": int(np.sum(plan.mpc.iterations)),
        "refine_iterations": len(plan.refinement.iterations),
        "simulated_steps": int(sim_steps),
        "linearize_seconds": lin_s,
        "linearize_samples": lin,
        "ratio": plan_s / lin_s,
        "healthy_steps": replay.steps_healthy,
        "mean_velocity": replay.mean_velocity,
        "deepest_penetration_m": deepest,
        "contact_fraction": touching,
        "mpc_healthy_steps": mpc_replay.steps_healthy,
        "mpc_mean_velocity": mpc_replay.mean_velocity,
        "cost_target_velocity": float(locomotion.target_velocity),
        "thesis_target_velocity": THESIS_VSTAR.get(env_id, float("nan")),
        "cost": plan.cost,
    }
    if phased is not None:
        # Each phase's gait on its own: the mean forward velocity and torso height (qpos[1]) before and after
        # the switch, against each phase's targets.
        k = phased.switch_step
        height = replay.states[1:, 1]
        row["phases"] = [
            {
                "steps": [0, k],
                "mean_velocity": float(np.mean(replay.x_velocity[:k])),
                "mean_height": float(np.mean(height[:k])),
                "target_velocity": float(motion_term(phased.before).target_velocity),
                "target_height": float(motion_term(phased.before).target_height),
            },
            {
                "steps": [k, T],
                "mean_velocity": float(np.mean(replay.x_velocity[k:])),
                "mean_height": float(np.mean(height[k:])),
                "target_velocity": float(motion_term(phased.after).target_velocity),
                "target_height": float(motion_term(phased.after).target_height),
            },
        ]
    dyn.close()
    row["_arrays"] = {"x0": x0, "X": plan.X, "U": plan.U, **plan.controller.to_arrays()}
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=list(THESIS_VSTAR))
    parser.add_argument("--T", type=int, default=500)
    parser.add_argument("--start", choices=["seed", "nominal"], default="seed")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--lin-reps", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="simulation threads (default: all cores)")
    parser.add_argument("--replan-every", type=int, default=None, dest="mpc_replan_every")
    parser.add_argument("--horizon", type=int, default=None, dest="mpc_horizon")
    parser.add_argument("--iters", type=int, default=None, dest="mpc_iterations")
    parser.add_argument("--tol", type=float, default=None, dest="mpc_tolerance")
    parser.add_argument("--warm-mu", type=float, default=None, dest="mpc_warm_start_mu")
    parser.add_argument("--fresh", type=int, default=None, dest="mpc_fd_fresh_steps")
    parser.add_argument("--refine-iters", type=int, default=None, dest="refine_iterations")
    parser.add_argument("--refine-tol", type=float, default=None, dest="refine_tolerance")
    parser.add_argument(
        "--cost", nargs="*", default=[], metavar="NAME=VALUE",
        help="LocomotionCost.for_env overrides, e.g. target_velocity=2.3",
    )
    parser.add_argument("--contacts", type=float, nargs=7, default=None, metavar="X",
                        help="solref (2) and solimp (5) set on every geom, instead of the model's")
    parser.add_argument("--ground", type=float, nargs=3, default=None, metavar=("WEIGHT", "ALLOWANCE", "BOUND"),
                        help="add a GroundPenetrationCost with these parameters")
    parser.add_argument("--control-fd", choices=("env", "inward", "clamped"), default="env",
                        help="the finite difference of a control at its upper bound: the env's own choice "
                        "(MujocoDynamics' default: clamped on the thesis models, inward elsewhere), inward, or "
                        "clamped (a zero column of B)")
    parser.add_argument("--clamped-control-fd", action="store_const", const="clamped", dest="control_fd",
                        help="the same as --control-fd clamped")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/planning"))
    parser.add_argument("--name", default="bench_planning")
    parser.add_argument(
        "--save", action="store_true",
        help="also save each plan's x0, X, U and soft controller as .npz under --out (guiding_robustness.py "
        "--load-plan reads it)",
    )
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if args.verbose:
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    keys = ("mpc_replan_every", "mpc_horizon", "mpc_iterations", "mpc_tolerance", "mpc_warm_start_mu",
            "mpc_fd_fresh_steps", "refine_iterations", "refine_tolerance")
    overrides = {k: getattr(args, k) for k in keys if getattr(args, k) is not None}
    if overrides.get("mpc_warm_start_mu", 0.0) < 0.0:  # a negative --warm-mu: the iLQG settings' mu_init
        overrides["mpc_warm_start_mu"] = None
    contacts = None
    if args.contacts is not None:
        from sb3_gps.envs.thesis_models import ContactSmoothing

        contacts = ContactSmoothing.from_values(args.contacts)
    cost_overrides = {k: float(v) for k, v in (item.split("=", 1) for item in args.cost)}
    print(f"{'env':<28}{'T':>5}{'plan s':>9}{'lin s':>8}{'ratio':>8}{'healthy':>9}{'v_x':>7}{'v*':>6}"
          f"{'(cost v*)':>10}{'MPC s':>7}{'refine s':>9}{'pen cm':>8}")
    rows = []
    for env_id in args.envs:
        row = bench_planning(
            env_id, args.T, args.start, args.seed, args.lin_reps, args.threads, overrides, cost_overrides, contacts,
            None if args.ground is None else dict(zip(("weight", "allowance", "bound"), args.ground, strict=True)),
            inward_control_differences={"env": None, "inward": True, "clamped": False}[args.control_fd],
        )
        arrays = row.pop("_arrays")
        if args.save:
            args.out.mkdir(parents=True, exist_ok=True)
            np.savez(args.out / f"{args.name}_{env_id.split('/')[-1]}.npz", **arrays)
        rows.append(row)
        print(
            f"{env_id:<28}{args.T:>5}{row['plan_seconds']:>9.1f}{row['linearize_seconds']:>8.3f}{row['ratio']:>8.1f}"
            f"{row['healthy_steps']:>5}/{args.T:<3}{row['mean_velocity']:>7.3f}{row['thesis_target_velocity']:>6.2f}"
            f"{row['cost_target_velocity']:>10.2f}{row['mpc_seconds']:>7.0f}{row['refine_seconds']:>9.0f}"
            f"{100 * row['deepest_penetration_m']:>8.1f}",
            flush=True,
        )
        for phase in row.get("phases", []):
            print(
                f"  steps {phase['steps'][0]}-{phase['steps'][1]}: v_x {phase['mean_velocity']:.2f} "
                f"(v* {phase['target_velocity']:.2f}), torso height {phase['mean_height']:.2f} "
                f"(h* {phase['target_height']:.2f})",
                flush=True,
            )
    args.out.mkdir(parents=True, exist_ok=True)
    report = {"overrides": overrides, "cost_overrides": cost_overrides, "ground": args.ground,
              "contacts": args.contacts, "rows": rows}
    (args.out / f"{args.name}.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
