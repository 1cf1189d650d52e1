"""Initial trajectory distributions over long horizons: short-horizon MPC, then full-horizon soft iLQG.

A plain full-horizon iLQG from zero controls fails on legged systems: gradients through contacts over
hundreds of steps are chaotic and the line search rejects every step. Receding-horizon MPC only ever
optimizes a short window, where the linearization is informative, and so finds a gait. Full-horizon soft
iLQG then refines that run and builds the linear-Gaussian distribution ``q(u_t | x_t)`` around it, which is
what the GPS algorithms start from.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.costs.base import Cost
from sb3_gps.costs.phased import WindowedCost
from sb3_gps.costs.stock import default_cost
from sb3_gps.dynamics.base import Array, Dynamics
from sb3_gps.trajopt.controller import LinearGaussianController
from sb3_gps.trajopt.ilqg import ILQG, ILQGResult, ILQGSettings
from sb3_gps.trajopt.mpc import MPC, MPCResult
from sb3_gps.trajopt.plan_cache import array_digest

logger = logging.getLogger(__name__)

THESIS_WALKER_SETTINGS: dict[str, Any] = {
    "mpc_horizon": 80,
    "mpc_replan_every": 2,
    "mpc_iterations": 3,
    "mpc_warm_start_mu": 1e-3,
    "refine_iterations": 5,
}
""":meth:`TrajectoryPlanner.for_env`'s settings for ``sb3_gps/ThesisWalker2d-v0`` (see there)."""


@dataclass
class PlannedTrajectory:
    """Output of :meth:`TrajectoryPlanner.plan`.

    :param X: nominal states ``[T + 1, nx]``.
    :param U: nominal controls ``[T, nu]``.
    :param controller: the soft-optimal linear-Gaussian controller around ``(X, U)``.
    :param cost: total cost of the nominal trajectory.
    :param mpc: the MPC run that found the motion.
    :param refinement: the full-horizon soft iLQG result.
    :param mpc_seconds: wall time of the MPC stage.
    :param refine_seconds: wall time of the soft iLQG stage.
    """

    X: Array
    U: Array
    controller: LinearGaussianController
    cost: float
    mpc: MPCResult
    refinement: ILQGResult
    mpc_seconds: float
    refine_seconds: float


class TrajectoryPlanner:
    """MPC followed by full-horizon soft iLQG.

    The planner builds both of its solvers from its arguments: :attr:`mpc` and :attr:`refiner` (the
    full-horizon soft iLQG) share ``ilqg_settings``, except for the two constants each stage sets itself,
    the MPC windows' ``tol_rel_cost`` (``mpc_tolerance``) and the refinement's ``mu_init``.

    :param dynamics: the system.
    :param cost: the trajectory cost. MPC evaluates it on sliding windows, so it is time-invariant, or a
        :class:`~sb3_gps.costs.phased.WindowedCost` (such as :class:`~sb3_gps.costs.phased.PhasedCost`), whose
        ``for_window`` gives each window its own cost.
    :param mpc_horizon: MPC planning window in steps. 80 steps is 0.64 s on Hopper/Walker2d, more than
        one hop: long enough to see the landing that follows a push-off (40 and 60 steps let Hopper-v5
        fall within 250 steps), short enough for the linearization to stay informative.
    :param mpc_iterations: at most this many iLQG iterations per MPC step. The shifted warm start is
        usually converged after one or two; when a window suddenly predicts a fall, a fixed budget of two
        cannot repair the plan (this is how Walker2d-v5 fell in our runs), so each step iterates until
        the relative cost decrease drops below ``mpc_tolerance``.
    :param mpc_tolerance: relative cost decrease that ends an MPC step's iterations.
    :param mpc_initial_iterations: iLQG iterations for the first MPC window.
    :param refine_iterations: full-horizon soft iLQG iterations after MPC.
    :param temperature: cost scale of the soft controller, ``cov = temperature * Q_uu^{-1}``.
    :param mu_init: initial iLQG regularization for the refinement; ``None`` keeps ``ilqg_settings``'
        (1 by default). A large value keeps the first full-horizon steps close to the MPC run.
    :param ilqg_settings: the iLQG constants of both stages (see above); ``None`` means ``ILQGSettings()``.
    :param mpc_replan_every: MPC replans every this many steps and acts with the plan's feedback in between
        (default 1: every step; see :class:`~sb3_gps.trajopt.mpc.MPC`).
    :param mpc_warm_start_mu: the ``mu`` that each MPC replanning after the first starts from; ``None``
        keeps ``ilqg_settings``' ``mu_init``.
    :param mpc_fd_fresh_steps: linearize only the first this many steps of each MPC window afresh (``None``,
        the default: all; see :class:`~sb3_gps.trajopt.mpc.MPC`).
    :param refine_tolerance: the refinement's ``tol_rel_cost``; ``None`` keeps ``ilqg_settings``'.
    """

    def __init__(
        self,
        dynamics: Dynamics,
        cost: Cost,
        *,
        mpc_horizon: int = 80,
        mpc_iterations: int = 8,
        mpc_tolerance: float = 1e-3,
        mpc_initial_iterations: int = 20,
        refine_iterations: int = 10,
        temperature: float = 1.0,
        mu_init: float | None = None,
        ilqg_settings: ILQGSettings | None = None,
        mpc_replan_every: int = 1,
        mpc_warm_start_mu: float | None = None,
        mpc_fd_fresh_steps: int | None = None,
        refine_tolerance: float | None = None,
    ) -> None:
        self.dynamics = dynamics
        self.cost = cost
        settings = ILQGSettings() if ilqg_settings is None else ilqg_settings
        self.mpc = MPC(
            dynamics,
            cost,
            horizon=mpc_horizon,
            iterations_per_step=mpc_iterations,
            initial_iterations=mpc_initial_iterations,
            ilqg_settings=replace(settings, tol_rel_cost=mpc_tolerance),
            replan_every=mpc_replan_every,
            warm_start_mu=mpc_warm_start_mu,
            fd_fresh_steps=mpc_fd_fresh_steps,
            cost_for_window=cost.for_window if isinstance(cost, WindowedCost) else None,
        )
        refine_settings = settings if refine_tolerance is None else replace(settings, tol_rel_cost=refine_tolerance)
        self._refiner = ILQG(dynamics, cost, refine_settings, temperature=temperature, mu_init=mu_init)
        self.refine_iterations = int(refine_iterations)
        self.initial_guess: Array | None = None

    @property
    def refiner(self) -> ILQG:
        """The full-horizon soft iLQG stage, built from the constructor's settings (read-only: a caller that
        needs other constants passes ``temperature``, ``mu_init`` or ``ilqg_settings`` instead)."""
        return self._refiner

    @classmethod
    def for_env(
        cls,
        env_id: str,
        dynamics: Dynamics,
        cost: Cost | None = None,
        *,
        temperature: float = 1.0,
        ilqg_settings: ILQGSettings | None = None,
    ) -> TrajectoryPlanner:
        """A planner with the settings measured to work on a stock env (see ``benchmarks/plan_locomotion.py``).

        * Hopper-v5, Walker2d-v5: the defaults (every-step replanning).
        * Swimmer-v5: has no contacts, so full-horizon iLQG is well behaved and does most of the work: 100
          refinement iterations, and the first MPC window starts from a travelling wave (at rest, the
          gradient of forward velocity w.r.t. symmetric joint torques vanishes, so zeros are a poor start).
        * ``sb3_gps/ThesisWalker2d-v0`` (:data:`THESIS_WALKER_SETTINGS`): MPC replans its 80-step window
          (0.8 s) every 2 steps with at most 3 iLQG iterations, each replanning from ``mu = 1e-3``, and acts
          with the plan's feedback in between, then refines with 5 full-horizon iterations. Every-step
          replanning with up to 8 iterations took 500-700 full-horizon linearizations' worth of time for a
          T = 500 plan; these settings take about 140 on one thread and,
          on the walker's contacts and default cost (:mod:`sb3_gps.envs.thesis_models`), the nominal walks
          at 2.11 m/s (cost ``v* = 2.3``), healthy for all 500 steps and within 2.3 cm of the floor (reset
          seed 0, ``benchmarks/bench_planning.py``). Replanning every 4 steps took about 75 but fell within
          109-124 steps on these contacts.
        * ``sb3_gps/ThesisHopper-v0``: the defaults, which plan a T = 500 condition healthy for all 500 steps at
          1.49 m/s but take about 640 full-horizon linearizations' worth of time. No faster setting we
          measured keeps it healthy: replanning every 2 or 4 steps (windows of 30-80 steps, 3-8 iterations,
          with or without Jacobian reuse, several cost variants) let the hopper crouch below the health
          check's 0.7 m at a landing within 27-299 steps (``benchmarks/results/planning/README.md``).

        :param env_id: the env id, e.g. ``"Hopper-v5"``.
        :param dynamics: the env's dynamics.
        :param cost: the cost; the env's default (:func:`~sb3_gps.costs.stock.default_cost`) if omitted.
        :param temperature: cost scale of the soft controller (see :class:`TrajectoryPlanner`).
        :param ilqg_settings: the iLQG constants of both stages (see :class:`TrajectoryPlanner`).
        """
        cost = default_cost(env_id) if cost is None else cost
        settings = cls.env_settings(env_id)
        planner = cls(dynamics, cost, temperature=temperature, ilqg_settings=ilqg_settings, **settings)
        if "Swimmer" in env_id:  # the stock id and sb3_gps/ThesisSwimmer-v0
            H = planner.mpc.horizon
            t = np.arange(H)[:, None] * float(getattr(dynamics, "dt", 0.04))
            phase = np.arange(dynamics.nu)[None] * (np.pi / 2)
            # A 0.6 Hz wave, the second joint lagging by 90 degrees. Held open loop, waves like it swim at
            # about 0.15 m/s (our sweep over frequency and phase); it is only a start for the optimizer.
            planner.initial_guess = np.sin(2 * np.pi * 0.6 * t - phase)
        return planner

    @staticmethod
    def env_settings(env_id: str) -> dict[str, Any]:
        """The constructor arguments that :meth:`for_env` sets for ``env_id`` (besides the initial guess),
        beyond the defaults; see :meth:`for_env` for why.

        :param env_id: the env id.
        :return: keyword arguments of :class:`TrajectoryPlanner`.
        """
        if "Swimmer" in env_id:
            return {"refine_iterations": 100}
        if "ThesisWalker2d" in env_id:
            return dict(THESIS_WALKER_SETTINGS)
        return {}

    def fingerprint(self) -> dict[str, Any]:
        """The settings that determine :meth:`plan`'s result, as JSON-able values (for
        :class:`~sb3_gps.trajopt.plan_cache.PlanKey`): both stages' constants, the refinement's temperature and
        the digest of the first window's initial guess."""
        mpc = self.mpc
        return {
            "mpc": {
                "horizon": mpc.horizon,
                "iterations_per_step": mpc.iterations_per_step,
                "initial_iterations": mpc.initial_iterations,
                "replan_every": mpc.replan_every,
                "warm_start_mu": mpc.warm_start_mu,
                "fd_fresh_steps": mpc.fd_fresh_steps,
                "cost_for_window": None if mpc.cost_for_window is None else repr(mpc.cost_for_window),
                "ilqg": repr(mpc.ilqg_settings),
            },
            "refine": {
                "iterations": self.refine_iterations,
                "temperature": self._refiner.temperature,
                "ilqg": repr(self._refiner.settings),
            },
            "initial_guess": array_digest(self.initial_guess),
        }

    def default_initial_guess(self) -> Array | None:
        """The initial guess for the first MPC window that :meth:`for_env` chose, or ``None`` (zeros)."""
        return self.initial_guess

    def plan(self, x0: ArrayLike, T: int, U_init: ArrayLike | None = None) -> PlannedTrajectory:
        """Plan ``T`` steps from ``x0``.

        :param x0: initial state ``[nx]``.
        :param T: horizon.
        :param U_init: initial guess for the first MPC window, or ``None`` for zeros.
        :raises RuntimeError: if no soft controller can be formed (no positive-definite ``Q_uu``).
        """
        t0 = time.perf_counter()
        mpc = self.mpc.run(x0, T, U_init)
        t1 = time.perf_counter()
        refined = self._refiner.solve(x0, mpc.U, max_iter=self.refine_iterations)
        t2 = time.perf_counter()
        if refined.controller is None:
            raise RuntimeError(
                "soft iLQG found no positive-definite Q_uu at the planned trajectory; increase the "
                "cost's control weight or the refinement's mu_init."
            )
        logger.info(
            "planned T=%d: MPC cost %.4g (%.1fs), refined cost %.4g (%.1fs, %s)",
            T,
            mpc.total_cost,
            t1 - t0,
            refined.cost,
            t2 - t1,
            refined.message,
        )
        return PlannedTrajectory(
            X=refined.X,
            U=refined.U,
            controller=refined.controller,
            cost=float(np.sum(self.cost.value(refined.X, refined.U))),
            mpc=mpc,
            refinement=refined,
            mpc_seconds=t1 - t0,
            refine_seconds=t2 - t1,
        )
