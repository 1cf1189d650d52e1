"""Receding-horizon iLQG (model-predictive control) for long trajectories.

At every step ``t`` the :class:`MPCPolicy` replans a short horizon from the current state with a few
iLQG iterations, warm-started from the previous plan shifted by one step (its last control repeated),
and applies the plan's first control. The regularization ``mu`` restarts from ``mu_init`` at every step
(each replanning is a fresh :meth:`ILQG.solve`), as in Tassa, Erez & Todorov (2012). The cost is
evaluated on each short-horizon window, so its final-state term applies at the end of every window.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.costs.base import Cost
from sb3_gps.dynamics.base import Array, Dynamics
from sb3_gps.trajopt.ilqg import ILQG, ILQGSettings

logger = logging.getLogger(__name__)

WindowCost = Callable[[int, int], Cost]
"""``cost_for_window(t, horizon) -> Cost`` for the window of ``horizon`` steps starting at step ``t``."""


@dataclass
class MPCResult:
    """Output of :meth:`MPC.run`.

    :param X: executed states ``[T + 1, nx]``.
    :param U: executed controls ``[T, nu]``.
    :param costs: per-step cost of the executed trajectory under the MPC's cost, ``[T + 1]`` (entry
        ``T`` is the final-state term); with a ``cost_for_window`` under ``cost_for_window(0, T)``.
    :param wall_time: seconds for the whole run.
    :param plan_costs: total cost of each step's short-horizon plan, ``[T]``.
    :param iterations: iLQG iterations taken at each step, ``[T]``.
    """

    X: Array
    U: Array
    costs: Array
    wall_time: float
    plan_costs: Array = field(default_factory=lambda: np.zeros(0))
    iterations: Array = field(default_factory=lambda: np.zeros(0, dtype=int))

    @property
    def total_cost(self) -> float:
        """Total cost of the executed trajectory."""
        return float(np.sum(self.costs))


class MPCPolicy:
    """The receding-horizon controller of one :meth:`MPC.run`, as a
    :class:`~sb3_gps.dynamics.base.FeedbackPolicy` for a batch of one.

    :param mpc: the MPC configuration.
    :param steps: number of steps ``T`` to act for (:attr:`horizon`).
    :param U_init: initial guess ``[>= 1, nu]`` for the first plan (truncated or padded with its last
        control to the planning horizon), or ``None`` for zeros.
    :raises ValueError: on a wrong ``U_init`` shape.
    """

    def __init__(self, mpc: MPC, steps: int, U_init: ArrayLike | None = None) -> None:
        nu = mpc.dynamics.nu
        H = mpc.horizon
        if U_init is None:
            plan = np.zeros((H, nu))
        else:
            U0 = np.asarray(U_init, dtype=np.float64)
            if U0.ndim != 2 or U0.shape[1] != nu or U0.shape[0] < 1:
                raise ValueError(f"U_init must have shape [T, nu={nu}], got {U0.shape}")
            pad = np.repeat(U0[-1:], max(H - U0.shape[0], 0), axis=0)
            plan = np.concatenate([U0[:H], pad], axis=0)
        self._mpc = mpc
        self._steps = int(steps)
        self._plan = np.array(plan)
        self.plan_costs = np.zeros(self._steps)
        self.iterations = np.zeros(self._steps, dtype=int)

    @property
    def horizon(self) -> int:
        """Number of steps the policy acts for."""
        return self._steps

    def act(self, t: int, x: Array, noise: Array | None = None) -> Array:
        """Replan from ``x`` and return the plan's first control.

        :param t: time step.
        :param x: the current state ``[nx]`` or ``[1, nx]``.
        :param noise: must be ``None`` (MPC is deterministic).
        :return: the control, ``[nu]`` or ``[1, nu]`` matching ``x``.
        :raises ValueError: for a batch of more than one state or if noise is given.
        """
        if noise is not None:
            raise ValueError("MPCPolicy is deterministic and takes no noise")
        mpc = self._mpc
        nx = mpc.dynamics.nx
        xa = np.asarray(x, dtype=np.float64)
        if xa.shape not in ((nx,), (1, nx)):
            raise ValueError(f"MPCPolicy only acts on one state [nx={nx}] (or [1, nx]), got {xa.shape}")
        optimizer = mpc.optimizer_for(t)
        iters = mpc.initial_iterations if t == 0 else mpc.iterations_per_step
        res = optimizer.solve(xa.reshape(nx), self._plan, max_iter=iters, compute_controller=False)
        self.plan_costs[t] = res.cost
        self.iterations[t] = len(res.iterations)
        # Warm start for the next step: the plan shifted by one, last control repeated.
        self._plan = np.concatenate([res.U[1:], res.U[-1:]], axis=0)
        u = res.U[0]
        return u.reshape(xa.shape[:-1] + u.shape)


class MPC:
    """Receding-horizon iLQG.

    :param dynamics: the system (time-invariant: every window starts its own time at 0).
    :param cost: the cost, evaluated on each ``horizon``-step window (so it must accept any ``T``, i.e.
        be time-invariant); its final-state term applies at each window's end.
    :param horizon: planning horizon ``H`` in steps (default 50).
    :param iterations_per_step: iLQG iterations per replanning (default 2: with a shifted warm start the
        plan is nearly converged already).
    :param initial_iterations: iterations for the very first plan, which starts from ``U_init`` rather
        than from a previous plan; ``None`` means 50.
    :param cost_for_window: optional ``(t, H) -> Cost`` giving the cost of the window starting at step
        ``t`` (for time-varying costs); overrides ``cost`` for planning.
    :param ilqg_settings: the constants of every window's iLQG solve; ``None`` means ``ILQGSettings()``.
        (No ``temperature``: MPC builds no soft controller.)
    :raises ValueError: on a non-positive horizon or iteration count.
    """

    def __init__(
        self,
        dynamics: Dynamics,
        cost: Cost,
        *,
        horizon: int = 50,
        iterations_per_step: int = 2,
        initial_iterations: int | None = None,
        cost_for_window: WindowCost | None = None,
        ilqg_settings: ILQGSettings | None = None,
    ) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if iterations_per_step < 1:
            raise ValueError(f"iterations_per_step must be >= 1, got {iterations_per_step}")
        self.dynamics = dynamics
        self.cost = cost
        self.horizon = int(horizon)
        self.iterations_per_step = int(iterations_per_step)
        self.initial_iterations = 50 if initial_iterations is None else int(initial_iterations)
        if self.initial_iterations < 1:
            raise ValueError(f"initial_iterations must be >= 1, got {initial_iterations}")
        self.cost_for_window = cost_for_window
        self.ilqg_settings = ILQGSettings() if ilqg_settings is None else ilqg_settings
        self._optimizer = ILQG(dynamics, cost, self.ilqg_settings)

    def optimizer_for(self, t: int) -> ILQG:
        """The iLQG instance that plans the window starting at step ``t``.

        :param t: time step.
        :return: the optimizer (a new one per window if ``cost_for_window`` is set).
        """
        if self.cost_for_window is None:
            return self._optimizer
        return ILQG(self.dynamics, self.cost_for_window(t, self.horizon), self.ilqg_settings)

    def policy(self, steps: int, U_init: ArrayLike | None = None) -> MPCPolicy:
        """A fresh receding-horizon policy for ``steps`` steps.

        :param steps: number of steps to act for.
        :param U_init: initial guess for the first plan, or ``None``.
        :return: the policy.
        """
        return MPCPolicy(self, steps, U_init)

    def run(self, x0: ArrayLike, T: int, U_init: ArrayLike | None = None) -> MPCResult:
        """Run MPC for ``T`` steps from ``x0`` with one ``dynamics.rollout_feedback`` call.

        :param x0: initial state ``[nx]``.
        :param T: number of steps.
        :param U_init: initial guess for the first plan ``[>= 1, nu]``, or ``None`` for zeros.
        :return: the executed trajectory and its costs.
        :raises ValueError: on a wrong ``x0`` shape or ``T < 1``.
        """
        x0_arr = np.asarray(x0, dtype=np.float64)
        if x0_arr.shape != (self.dynamics.nx,):
            raise ValueError(f"x0 must have shape [nx={self.dynamics.nx}], got {x0_arr.shape}")
        if T < 1:
            raise ValueError(f"T must be >= 1, got {T}")
        start = time.perf_counter()
        policy = self.policy(T, U_init)
        X, U = self.dynamics.rollout_feedback(x0_arr, policy)
        X = np.asarray(X, dtype=np.float64)
        U = np.asarray(U, dtype=np.float64)
        # The executed trajectory is costed as one window of T steps starting at 0.
        full_cost = self.cost if self.cost_for_window is None else self.cost_for_window(0, T)
        costs = np.asarray(full_cost.value(X, U), dtype=np.float64)
        wall = time.perf_counter() - start
        logger.info("MPC: %d steps in %.2fs, total cost %.4g", T, wall, float(np.sum(costs)))
        return MPCResult(X, U, costs, wall, policy.plan_costs, policy.iterations)
