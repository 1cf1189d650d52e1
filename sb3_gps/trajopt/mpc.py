"""Receding-horizon iLQG (model-predictive control) for long trajectories.

Every ``replan_every`` steps (``r``, default 1: every step) the :class:`MPCPolicy` replans a short horizon
from the current state with a few iLQG iterations, warm-started from the previous plan shifted to the new
start (its last control repeated), and applies the plan's first control. In between it acts with the plan's
time-varying feedback law ``U_j + K_j (x ⊖ X_j)``, ``j`` steps into the plan (as MuJoCo MPC's iLQG policy
and :class:`~sb3_gps.trajopt.teacher.ReplanningTeacher` do; the gains come from the plan's last backward
pass, so no linearization is added). The regularization ``mu`` restarts from ``mu_init`` (or
``warm_start_mu``) at every replanning (each is a fresh :meth:`ILQG.solve`), as in Tassa, Erez & Todorov
(2012). The cost is evaluated on each short-horizon window, so its final-state term applies at the end of
every window.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.costs.base import Cost
from sb3_gps.dynamics.base import Array, Dynamics
from sb3_gps.trajopt.ilqg import ILQG, ILQGSettings

logger = logging.getLogger(__name__)


def shifted_plan(U: Array, shift: int) -> Array:
    """A window's controls ``U[H]`` shifted ``shift`` steps ahead, the last control repeated: the warm start
    of the window that starts ``shift`` steps later (all of it the last control if ``shift >= H``).

    :param U: the plan's controls ``[H, nu]``.
    :param shift: steps between the two windows' starts (``>= 0``).
    :return: ``[H, nu]``.
    """
    s = min(int(shift), U.shape[0])
    return np.concatenate([U[s:], np.repeat(U[-1:], s, axis=0)], axis=0)


def plan_feedback(dynamics: Dynamics, X_j: Array, U_j: Array, K_j: Array, x: Array) -> Array:
    """A plan's feedback law at one step, ``clip(U_j + K_j (x ⊖ X_j))`` (``⊖`` the dynamics'
    ``state_diff``), clipped to the control bounds; the nominal ``U_j`` when ``X_j`` or the result is not
    finite (a plan without a nominal state, or an extreme ``x`` far from it).

    :param dynamics: the system (its ``state_diff`` and ``control_bounds``).
    :param X_j: the plan's state at the step ``[nx]``.
    :param U_j: its control ``[nu]``.
    :param K_j: its gain ``[nu, ndx]``.
    :param x: the visited state ``[nx]``.
    :return: the control ``[nu]`` (a new array).
    """
    if np.all(np.isfinite(X_j)):
        dx = np.asarray(dynamics.state_diff(X_j, x), dtype=np.float64)
        u = U_j + K_j @ dx
    else:
        u = U_j.copy()
    bounds = dynamics.control_bounds
    if bounds is not None:
        u = np.clip(u, bounds[0], bounds[1])
    if not np.all(np.isfinite(u)):
        logger.warning("plan feedback is not finite; using the nominal control")
        u = U_j.copy()
    return np.asarray(u)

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
    :param plan_costs: total cost of the short-horizon plan that acted at each step, ``[T]``.
    :param iterations: iLQG iterations taken at each step, ``[T]`` (0 at steps that act on the feedback of an
        earlier plan).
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


class WindowJacobianCache:
    """A :class:`~sb3_gps.dynamics.base.Dynamics` that linearizes only a window's head afresh (see
    :attr:`~sb3_gps.trajopt.teacher.TeacherSettings.fd_fresh_steps` and :class:`MPC`'s ``fd_fresh_steps``)
    and delegates everything else to the wrapped dynamics.

    :param dynamics: the wrapped dynamics.
    :param fresh_steps: steps at the start of every window that are always linearized.
    """

    def __init__(self, dynamics: Dynamics, fresh_steps: int) -> None:
        self.inner = dynamics
        self.fresh_steps = int(fresh_steps)
        #: Global step at which the window being planned starts; the teacher sets it before each solve.
        self.window_start = 0
        self._A: dict[int, Array] = {}
        self._B: dict[int, Array] = {}
        #: Steps linearized by the wrapped dynamics, and steps served from the cache, so far.
        self.fresh_rows = 0
        self.reused_rows = 0

    def clear(self) -> None:
        """Forget every cached Jacobian (a new rollout)."""
        self._A.clear()
        self._B.clear()

    @property
    def nx(self) -> int:
        """The wrapped dynamics' ``nx``."""
        return self.inner.nx

    @property
    def ndx(self) -> int:
        """The wrapped dynamics' ``ndx``."""
        return self.inner.ndx

    @property
    def nu(self) -> int:
        """The wrapped dynamics' ``nu``."""
        return self.inner.nu

    @property
    def control_bounds(self) -> tuple[Array, Array] | None:
        """The wrapped dynamics' control bounds."""
        return self.inner.control_bounds

    def step(self, x: Array, u: Array) -> Array:
        """The wrapped dynamics' ``step``."""
        return self.inner.step(x, u)

    def rollout(self, x0: Array, U: Array) -> Array:
        """The wrapped dynamics' ``rollout``."""
        return self.inner.rollout(x0, U)

    def rollout_feedback(self, x0: Array, policy: Any, noise: Array | None = None) -> tuple[Array, Array]:
        """The wrapped dynamics' ``rollout_feedback``."""
        return self.inner.rollout_feedback(x0, policy, noise)

    def state_diff(self, x_ref: Array, x: Array) -> Array:
        """The wrapped dynamics' ``state_diff``."""
        return self.inner.state_diff(x_ref, x)

    def state_add(self, x: Array, dx: Array) -> Array:
        """The wrapped dynamics' ``state_add``."""
        return self.inner.state_add(x, dx)

    def linearize(self, X: Array, U: Array, eps: float = 1e-6, centered: bool = False) -> tuple[Array, Array]:
        """Jacobians along the window ``X[T(+1)], U[T]`` that starts at :attr:`window_start`: the head and
        never-linearized steps from the wrapped dynamics, the rest from the cache.

        :param X: states ``[T + 1, nx]`` or ``[T, nx]``.
        :param U: controls ``[T, nu]``.
        :param eps: finite-difference step, passed on.
        :param centered: central differences, passed on.
        :return: ``A[T, ndx, ndx]``, ``B[T, ndx, nu]``.
        """
        U = np.asarray(U, dtype=np.float64)
        X = np.asarray(X, dtype=np.float64)
        T = U.shape[0]
        s = self.window_start
        for old in [g for g in self._A if g < s]:
            del self._A[old], self._B[old]
        fresh = [j for j in range(T) if j < self.fresh_steps or (s + j) not in self._A]
        A = np.empty((T, self.ndx, self.ndx))
        B = np.empty((T, self.ndx, self.nu))
        if fresh:
            idx = np.asarray(fresh)
            A_f, B_f = self.inner.linearize(X[idx], U[idx], eps=eps, centered=centered)
            A[idx], B[idx] = A_f, B_f
            for j in fresh:
                self._A[s + j], self._B[s + j] = A[j].copy(), B[j].copy()
        recomputed = set(fresh)
        for j in range(T):
            if j not in recomputed:
                A[j], B[j] = self._A[s + j], self._B[s + j]
        self.fresh_rows += len(fresh)
        self.reused_rows += T - len(fresh)
        return A, B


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
        self._plan = np.array(plan)  # the next window's warm start while no plan has been made
        # The last window's plan: its start, nominal X[H + 1], U[H] and gains K[H] (None before the first).
        self._window: tuple[int, Array, Array, Array] | None = None
        self.plan_costs = np.zeros(self._steps)
        self.iterations = np.zeros(self._steps, dtype=int)
        if mpc.jacobian_cache is not None:
            mpc.jacobian_cache.clear()

    @property
    def horizon(self) -> int:
        """Number of steps the policy acts for."""
        return self._steps

    def act(self, t: int, x: Array, noise: Array | None = None) -> Array:
        """Replan from ``x`` and return the plan's first control (every ``replan_every`` steps), or act with
        the last plan's feedback law at ``x`` (the steps in between).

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
        xs = xa.reshape(nx)
        window = self._window
        if window is not None and t - window[0] < mpc.replan_every:
            start, X, U, K = window
            j = t - start
            self.plan_costs[t] = self.plan_costs[start]
            u = plan_feedback(mpc.dynamics, X[j], U[j], K[j], xs)
            return u.reshape(xa.shape[:-1] + u.shape)
        # Warm start: the previous plan shifted to this step, its last control repeated.
        guess = self._plan if window is None else shifted_plan(window[2], t - window[0])
        optimizer = mpc.optimizer_for(t)
        if mpc.jacobian_cache is not None:
            mpc.jacobian_cache.window_start = t
        iters = mpc.initial_iterations if t == 0 else mpc.iterations_per_step
        mu = None if t == 0 else mpc.warm_start_mu
        res = optimizer.solve(xs, guess, max_iter=iters, compute_controller=False, mu_init=mu)
        self.plan_costs[t] = res.cost
        self.iterations[t] = len(res.iterations)
        if mpc.replan_every > 1:
            # The gains of the last backward pass, paired with the line search's new nominal (no extra
            # linearization); open loop if no backward pass succeeded.
            bp = res.backward
            K = np.zeros((res.U.shape[0], mpc.dynamics.nu, mpc.dynamics.ndx)) if bp is None else bp.K
            self._window = (t, np.array(res.X), np.array(res.U), np.array(K))
        else:
            self._window = (t, res.X, res.U, np.zeros((0,)))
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
    :param replan_every: ``r``: replan every ``r`` steps (default 1, every step); in between act with the
        last plan's feedback ``U_j + K_j (x ⊖ X_j)``. At most ``horizon``.
    :param warm_start_mu: the first backward pass's ``mu`` of every replanning after the first (``None``,
        the default, keeps ``ilqg_settings.mu_init``); see
        :attr:`~sb3_gps.trajopt.teacher.TeacherSettings.warm_start_mu`.
    :param fd_fresh_steps: ``None`` (default) linearizes every step of every window. An integer ``F``
        linearizes only each window's first ``F`` steps afresh and reuses, for later steps, the Jacobians
        last computed for the same global step (:class:`WindowJacobianCache`, as
        :attr:`~sb3_gps.trajopt.teacher.TeacherSettings.fd_fresh_steps`); the line search still rolls out
        the true dynamics.
    :raises ValueError: on a non-positive horizon or iteration count, a ``replan_every`` outside
        ``[1, horizon]``, a negative ``warm_start_mu`` or an ``fd_fresh_steps`` outside ``[1, horizon]``.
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
        replan_every: int = 1,
        warm_start_mu: float | None = None,
        fd_fresh_steps: int | None = None,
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
        if isinstance(replan_every, bool) or int(replan_every) != replan_every or not 1 <= replan_every <= horizon:
            raise ValueError(f"replan_every must be an integer in [1, horizon={horizon}], got {replan_every!r}")
        self.replan_every = int(replan_every)
        if warm_start_mu is not None and not (np.isfinite(warm_start_mu) and warm_start_mu >= 0.0):
            raise ValueError(f"warm_start_mu must be None or finite and >= 0, got {warm_start_mu}")
        self.warm_start_mu = None if warm_start_mu is None else float(warm_start_mu)
        self.cost_for_window = cost_for_window
        self.ilqg_settings = ILQGSettings() if ilqg_settings is None else ilqg_settings
        if fd_fresh_steps is not None:
            f = fd_fresh_steps
            if isinstance(f, bool) or int(f) != f or not 1 <= f <= horizon:
                raise ValueError(f"fd_fresh_steps must be None or an integer in [1, horizon={horizon}], got {f!r}")
        self.fd_fresh_steps = None if fd_fresh_steps is None else int(fd_fresh_steps)
        self.jacobian_cache = None if fd_fresh_steps is None else WindowJacobianCache(dynamics, int(fd_fresh_steps))
        """The windows' :class:`WindowJacobianCache` (``None`` without ``fd_fresh_steps``)."""
        self._planning_dynamics: Dynamics = dynamics if self.jacobian_cache is None else self.jacobian_cache
        self._optimizer = ILQG(self._planning_dynamics, cost, self.ilqg_settings)

    def optimizer_for(self, t: int) -> ILQG:
        """The iLQG instance that plans the window starting at step ``t``.

        :param t: time step.
        :return: the optimizer (a new one per window if ``cost_for_window`` is set).
        """
        if self.cost_for_window is None:
            return self._optimizer
        return ILQG(self._planning_dynamics, self.cost_for_window(t, self.horizon), self.ilqg_settings)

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
