"""Demonstrations for the §4.6 experiments: globally and locally optimal example paths.

* **Globally optimal** (§4.6, §4.6.1): solve a discretization of the task with finite-horizon value
  iteration (:class:`ValueIterationPlanner`), follow the greedy policy of the discrete value functions from
  the continuous initial state, then finetune that path with continuous trajectory optimization (iLQG).
  The discretization picks the basin of the global optimum; iLQG removes the discretization error. For
  arms with more than two links the grid is intractable (as for MaxEnt in §4.6.3), and
  :class:`RestartPlanner` takes the best of several iLQG runs (zero controls plus random initializations)
  instead; :func:`global_planner` chooses between the two (and adds a few restarts to value iteration).
* **Locally optimal** (§4.6.1): iLQG from one random control sequence per example
  (:func:`locally_optimal_examples`), which converges to whichever local optimum is nearest.

Value iteration uses the cost only through the batched :meth:`Cost.value`, so any learned cost can be
planned with (the evaluation of :mod:`sb3_gps.ioc.cost_loss` does so). With a grid of ``S`` points,
``A`` discrete actions and ``D`` state dimensions, the next states of all ``S A`` pairs are interpolated
once into a sparse ``[S A, S]`` matrix with ``2^D`` entries per row; each backward step is then one sparse
product ``Q = C + P V_{t+1}`` and a minimum over actions.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.costs.base import Array, Cost
from sb3_gps.dynamics.base import Dynamics
from sb3_gps.ioc.grid import StateGrid
from sb3_gps.trajopt import ILQG

logger = logging.getLogger(__name__)

Demo = tuple[Array, Array]
"""One example path ``(X[T + 1, nx], U[T, nu])``."""


@runtime_checkable
class IOCTask(Protocol):
    """What example generation and evaluation need from a task (:class:`~sb3_gps.envs.base.TroughPeaksEnv`)."""

    @property
    def horizon(self) -> int:
        """Steps per episode ``T``."""
        ...

    @property
    def value_iteration_feasible(self) -> bool:
        """Whether a value-iteration grid over the state is tractable."""
        ...

    @property
    def default_action_levels(self) -> int:
        """Discrete action levels per action dimension for value iteration."""
        ...

    def dynamics(self) -> Dynamics:
        """The exact model."""
        ...

    def true_cost(self) -> Cost:
        """The true cost."""
        ...

    def sample_initial_states(self, rng: np.random.Generator, n: int) -> Array:
        """Initial states ``[n, nx]`` from the start distribution."""
        ...

    def state_grid(self, num: ArrayLike | None = None) -> StateGrid:
        """A value-iteration grid over the state."""
        ...

    def action_grid(self, num: ArrayLike = 9) -> Array:
        """Discrete actions ``[A, nu]``."""
        ...


def task_of(env: Any) -> IOCTask:
    """The §4.6 task behind a (possibly wrapped) env.

    :param env: a :class:`~sb3_gps.envs.base.TroughPeaksEnv` (or another :class:`IOCTask`) or a Gymnasium
        wrapper around one.
    :return: the unwrapped task.
    :raises TypeError: if ``env`` is not such a task.
    """
    task = getattr(env, "unwrapped", env)
    if not isinstance(task, IOCTask):
        raise TypeError(
            f"expected a §4.6 env (sb3_gps/PlanarNavigation-v0 or sb3_gps/RobotArm-v0), got {type(task).__name__}"
        )
    return task


def trajectory_costs(cost: Cost, paths: Sequence[Demo]) -> Array:
    """Total cost of each path under ``cost``.

    :param cost: the cost.
    :param paths: ``(X, U)`` pairs.
    :return: totals ``[len(paths)]``.
    """
    return np.array([float(np.sum(cost.value(X, U))) for X, U in paths])


def _as_states(x0s: ArrayLike, nx: int) -> Array:
    """Check a batch of initial states.

    :param x0s: states ``[B, nx]`` (or one state ``[nx]``).
    :param nx: the state size.
    :return: ``[B, nx]`` float array.
    :raises ValueError: on a wrong shape or non-finite entries.
    """
    X0 = np.atleast_2d(np.asarray(x0s, dtype=np.float64))
    if X0.ndim != 2 or X0.shape[1] != nx or X0.shape[0] < 1:
        raise ValueError(f"initial states must have shape [B >= 1, nx={nx}], got {np.shape(x0s)}")
    if not np.all(np.isfinite(X0)):
        raise ValueError("initial states must be finite")
    return X0


@runtime_checkable
class Planner(Protocol):
    """Computes (approximately) globally optimal paths of a fixed horizon for any cost."""

    @property
    def horizon(self) -> int:
        """Number of actions ``T`` per path."""
        ...

    def plan(self, cost: Cost, x0s: ArrayLike) -> list[Demo]:
        """One optimal path per initial state: ``x0s[B, nx] -> [(X[T + 1, nx], U[T, nu])] * B``."""
        ...


# ---------------------------------------------------------------------------------------------- value iteration
class ValueIterationPlanner:
    """Finite-horizon value iteration on a state grid, greedy rollout, then iLQG finetuning.

    :param dynamics: the system (batched :meth:`~sb3_gps.dynamics.base.Dynamics.step`; iLQG also uses its
        Jacobians); grid coordinates are the raw state coordinates.
    :param grid: the state grid (one axis per state coordinate).
    :param actions: the discrete actions ``[A, nu]``.
    :param horizon: number of actions ``T`` per path.
    :param finetune: finetune each greedy path with iLQG (default ``True``).
    :param finetune_iter: iLQG iteration limit for finetuning (default 100).
    :param max_entries: refuse grids whose transition matrix would have more than this many nonzeros
        (default 3e7, about 360 MB), rather than exhaust memory.
    :raises ValueError: if the grid does not match the state size, the actions do not match the controls,
        ``horizon < 1`` or the discretization is too large.
    """

    def __init__(
        self,
        dynamics: Dynamics,
        grid: StateGrid,
        actions: ArrayLike,
        horizon: int,
        *,
        finetune: bool = True,
        finetune_iter: int = 100,
        max_entries: float = 3e7,
    ) -> None:
        acts = np.atleast_2d(np.asarray(actions, dtype=np.float64))
        if grid.ndim != dynamics.nx:
            raise ValueError(f"the grid has {grid.ndim} axes but the state has nx={dynamics.nx} coordinates")
        if acts.ndim != 2 or acts.shape[1] != dynamics.nu or acts.shape[0] < 1 or not np.all(np.isfinite(acts)):
            raise ValueError(f"actions must be finite with shape [A >= 1, nu={dynamics.nu}], got {np.shape(actions)}")
        if int(horizon) < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if finetune_iter < 0:
            raise ValueError(f"finetune_iter must be >= 0, got {finetune_iter}")
        entries = float(grid.size) * acts.shape[0] * 2**grid.ndim
        if entries > max_entries:
            raise ValueError(
                f"the discretization ({grid.size} states x {acts.shape[0]} actions x {2**grid.ndim} corners = "
                f"{entries:.3g} transition entries) exceeds max_entries={max_entries:.3g}; use a coarser grid or "
                "RestartPlanner"
            )
        self.dynamics = dynamics
        self.grid = grid
        self.actions = acts
        self._horizon = int(horizon)
        self.finetune = bool(finetune)
        self.finetune_iter = int(finetune_iter)
        S, A = grid.size, acts.shape[0]
        self._states = grid.points()
        # The next state of every (grid state, action) pair, [S, A, nx]: fixed for time-invariant dynamics.
        self._next = np.asarray(
            dynamics.step(np.repeat(self._states, A, axis=0), np.tile(acts, (S, 1))), dtype=np.float64
        ).reshape(S, A, -1)
        self._transitions = grid.transition_matrix(self._next.reshape(S * A, -1))
        logger.debug("value iteration: %d states x %d actions, %d transition entries", S, A, self._transitions.nnz)

    @property
    def horizon(self) -> int:
        """Number of actions ``T`` per path."""
        return self._horizon

    def cost_tables(self, cost: Cost) -> tuple[Array, Array]:
        """Running costs of every grid (state, action) pair and final costs of every grid state.

        :param cost: the cost.
        :return: ``C[S, A]`` with ``C[s, a] = l(x_s, u_a)`` and ``C_T[S]`` with ``C_T[s] = l_T(x_s)``.
        """
        S, A = self.grid.size, self.actions.shape[0]
        X = np.stack([np.repeat(self._states, A, axis=0), self._next.reshape(S * A, -1)], axis=1)
        U = np.tile(self.actions, (S, 1))[:, None, :]
        running = np.asarray(cost.value(X, U), dtype=np.float64)[:, 0].reshape(S, A)
        # A one-step trajectory's last entry is the final-state cost of its second state.
        Xf = np.stack([self._states, self._states], axis=1)
        final = np.asarray(cost.value(Xf, np.zeros((S, 1, self.dynamics.nu))), dtype=np.float64)[:, 1]
        return running, final

    def values(self, cost: Cost) -> Array:
        """Backward value iteration ``V_t(s) = min_a C[s, a] + sum_s' P(s' | s, a) V_{t+1}(s')``.

        :param cost: the cost.
        :return: value functions ``[T + 1, S]`` (``V_T = C_T``).
        :raises ValueError: if the cost is not finite on the grid.
        """
        C, CT = self.cost_tables(cost)
        if not (np.all(np.isfinite(C)) and np.all(np.isfinite(CT))):
            raise ValueError("the cost is not finite on every grid state and action")
        S, A = C.shape
        V = np.empty((self._horizon + 1, S))
        V[-1] = CT
        for t in range(self._horizon - 1, -1, -1):
            V[t] = np.min(C + (self._transitions @ V[t + 1]).reshape(S, A), axis=1)
        return V

    def greedy_paths(self, cost: Cost, x0s: ArrayLike, values: Array | None = None) -> tuple[Array, Array]:
        """Roll out the greedy policy of the discrete value functions from continuous initial states.

        At step ``t`` each state ``x`` takes the discrete action minimizing ``l(x, u) + V_{t+1}(f(x, u))``,
        with ``V_{t+1}`` interpolated at the continuous next state.

        :param cost: the cost.
        :param x0s: initial states ``[B, nx]``.
        :param values: value functions from :meth:`values`; ``None`` computes them.
        :return: states ``[B, T + 1, nx]`` and controls ``[B, T, nu]``.
        """
        X0 = _as_states(x0s, self.dynamics.nx)
        V = self.values(cost) if values is None else np.asarray(values, dtype=np.float64)
        if V.shape != (self._horizon + 1, self.grid.size):
            raise ValueError(f"values must have shape {(self._horizon + 1, self.grid.size)}, got {V.shape}")
        B, A = X0.shape[0], self.actions.shape[0]
        X = np.empty((B, self._horizon + 1, self.dynamics.nx))
        U = np.empty((B, self._horizon, self.dynamics.nu))
        X[:, 0] = X0
        acts = np.broadcast_to(self.actions, (B, A, self.dynamics.nu))
        for t in range(self._horizon):
            x = np.broadcast_to(X[:, t, None, :], (B, A, self.dynamics.nx))
            y = np.asarray(self.dynamics.step(x, acts), dtype=np.float64)
            step_cost = np.asarray(cost.value(np.stack([x, y], axis=2), acts[:, :, None, :]), dtype=np.float64)[..., 0]
            q = step_cost + self.grid.interpolate(V[t + 1], y.reshape(B * A, -1)).reshape(B, A)
            best = np.argmin(q, axis=1)
            U[:, t] = self.actions[best]
            X[:, t + 1] = y[np.arange(B), best]
        return X, U

    def plan(self, cost: Cost, x0s: ArrayLike) -> list[Demo]:
        """Globally optimal paths: value iteration, greedy rollouts, iLQG finetuning.

        :param cost: the cost.
        :param x0s: initial states ``[B, nx]``.
        :return: one ``(X, U)`` path per initial state.
        """
        X0 = _as_states(x0s, self.dynamics.nx)
        X, U = self.greedy_paths(cost, X0)
        paths = [(X[i], U[i]) for i in range(X0.shape[0])]
        if not self.finetune or self.finetune_iter == 0:
            return paths
        opt = ILQG(self.dynamics, cost)
        out = []
        for x0, (_, Ui) in zip(X0, paths, strict=True):
            res = opt.solve(x0, Ui, max_iter=self.finetune_iter, compute_controller=False)
            logger.debug("value iteration path: cost %.6g, finetuned %.6g (%s)", res.costs[0], res.cost, res.message)
            out.append((res.X, res.U))
        return out

    def __repr__(self) -> str:
        return f"ValueIterationPlanner({self.grid!r}, actions={self.actions.shape[0]}, T={self._horizon})"


# ---------------------------------------------------------------------------------------------- restarts
class RestartPlanner:
    """Best of several iLQG runs per initial state: zero controls plus random initializations.

    Random initializations are drawn from ``np.random.default_rng([seed, i])`` for the ``i``-th initial
    state of a :meth:`plan` call, so two costs planned from the same states get the same initializations.

    :param dynamics: the system.
    :param horizon: number of actions ``T`` per path.
    :param restarts: number of random initializations besides the zero one (default 8).
    :param init_scale: standard deviation of the random initial controls (default 0.3, clipped to the
        control bounds).
    :param max_iter: iLQG iteration limit per run (default 200).
    :param seed: seed of the initializations (default 0).
    :raises ValueError: on ``horizon < 1``, negative ``restarts`` or a non-positive ``init_scale``.
    """

    def __init__(
        self,
        dynamics: Dynamics,
        horizon: int,
        *,
        restarts: int = 8,
        init_scale: float = 0.3,
        max_iter: int = 200,
        seed: int = 0,
    ) -> None:
        if int(horizon) < 1 or restarts < 0 or not init_scale > 0.0 or max_iter < 1:
            raise ValueError(
                f"need horizon >= 1, restarts >= 0, init_scale > 0 and max_iter >= 1, got {horizon}, {restarts}, "
                f"{init_scale}, {max_iter}"
            )
        self.dynamics = dynamics
        self._horizon = int(horizon)
        self.restarts = int(restarts)
        self.init_scale = float(init_scale)
        self.max_iter = int(max_iter)
        self.seed = int(seed)

    @property
    def horizon(self) -> int:
        """Number of actions ``T`` per path."""
        return self._horizon

    def plan(self, cost: Cost, x0s: ArrayLike) -> list[Demo]:
        """The lowest-cost iLQG result per initial state.

        :param cost: the cost.
        :param x0s: initial states ``[B, nx]``.
        :return: one ``(X, U)`` path per initial state.
        """
        X0 = _as_states(x0s, self.dynamics.nx)
        opt = ILQG(self.dynamics, cost)
        shape = (self._horizon, self.dynamics.nu)
        out = []
        for i, x0 in enumerate(X0):
            rng = np.random.default_rng([self.seed, i])
            inits = [np.zeros(shape)] + [self.init_scale * rng.standard_normal(shape) for _ in range(self.restarts)]
            best = None
            for U0 in inits:
                res = opt.solve(x0, U0, max_iter=self.max_iter, compute_controller=False)
                if best is None or res.cost < best.cost:
                    best = res
            assert best is not None
            out.append((best.X, best.U))
        return out

    def __repr__(self) -> str:
        return f"RestartPlanner(T={self._horizon}, restarts={self.restarts}, init_scale={self.init_scale:g})"


class BestOfPlanner:
    """Runs several planners and keeps, per initial state, the path of lowest cost under the planned cost.

    :param planners: the planners (at least one, all with the same horizon).
    :raises ValueError: if ``planners`` is empty or the horizons differ.
    """

    def __init__(self, planners: Sequence[Planner]) -> None:
        self.planners = tuple(planners)
        if not self.planners:
            raise ValueError("BestOfPlanner needs at least one planner")
        horizons = {p.horizon for p in self.planners}
        if len(horizons) != 1:
            raise ValueError(f"all planners must share one horizon, got {sorted(horizons)}")
        self._horizon = horizons.pop()

    @property
    def horizon(self) -> int:
        """Number of actions ``T`` per path."""
        return self._horizon

    def plan(self, cost: Cost, x0s: ArrayLike) -> list[Demo]:
        """The lowest-cost path per initial state over all planners.

        :param cost: the cost.
        :param x0s: initial states ``[B, nx]``.
        :return: one ``(X, U)`` path per initial state.
        """
        candidates = [p.plan(cost, x0s) for p in self.planners]
        totals = np.stack([trajectory_costs(cost, paths) for paths in candidates])  # [planners, B]
        best = np.argmin(totals, axis=0)
        return [candidates[int(k)][i] for i, k in enumerate(best)]

    def __repr__(self) -> str:
        return "BestOfPlanner(" + ", ".join(repr(p) for p in self.planners) + ")"


def global_planner(
    env: Any,
    horizon: int | None = None,
    *,
    grid_shape: ArrayLike | None = None,
    action_levels: int | None = None,
    restarts: int = 8,
    vi_restarts: int = 2,
    seed: int = 0,
) -> Planner:
    """The globally optimal planner of §4.6 for a task.

    * navigation and the 2-link arm (``task.value_iteration_feasible``): the better, per initial state, of
      value iteration + iLQG finetuning and ``vi_restarts`` random iLQG restarts (the arm's coarse 4-D grid
      sometimes picks a slightly worse basin, which a few restarts catch);
    * longer arms: the best of ``restarts`` random iLQG restarts and the zero initialization (their grids
      are intractable, as the thesis found for MaxEnt).

    :param env: the task (possibly wrapped).
    :param horizon: actions per path; ``None`` uses the env's.
    :param grid_shape: value-iteration grid points per state axis; ``None`` uses the env's default.
    :param action_levels: discrete action levels per action dimension; ``None`` uses the env's default (9
        for navigation, 5 for the arm).
    :param restarts: random restarts where value iteration is infeasible.
    :param vi_restarts: random restarts added to value iteration (0 for value iteration alone).
    :param seed: seed of the restarts.
    :return: the planner.
    """
    task = task_of(env)
    T = task.horizon if horizon is None else int(horizon)
    if not task.value_iteration_feasible:
        return RestartPlanner(task.dynamics(), T, restarts=restarts, seed=seed)
    levels = task.default_action_levels if action_levels is None else int(action_levels)
    vi = ValueIterationPlanner(task.dynamics(), task.state_grid(grid_shape), task.action_grid(levels), T)
    if vi_restarts > 0:
        return BestOfPlanner([vi, RestartPlanner(task.dynamics(), T, restarts=vi_restarts, seed=seed)])
    return vi


# ---------------------------------------------------------------------------------------------- examples
def globally_optimal_examples(
    env: Any,
    n: int,
    T: int | None = None,
    rng: np.random.Generator | int | None = None,
    *,
    planner: Planner | None = None,
) -> list[Demo]:
    """Globally optimal examples of the true cost from random initial states (§4.6).

    :param env: the task (possibly wrapped).
    :param n: number of examples (at least 1).
    :param T: actions per example; ``None`` uses the env's horizon (ignored if ``planner`` is given).
    :param rng: generator or seed for the initial states.
    :param planner: the planner; ``None`` uses :func:`global_planner`.
    :return: ``n`` examples ``(X[T + 1, nx], U[T, nu])``.
    :raises ValueError: if ``n < 1``.
    """
    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    task = task_of(env)
    gen = np.random.default_rng(rng)
    planner = global_planner(task, T) if planner is None else planner
    return planner.plan(task.true_cost(), task.sample_initial_states(gen, int(n)))


def locally_optimal_examples(
    env: Any,
    n: int,
    T: int | None = None,
    rng: np.random.Generator | int | None = None,
    *,
    init_scale: float = 0.3,
    max_iter: int = 200,
) -> list[Demo]:
    """Locally optimal examples of the true cost: iLQG from one random initialization each (§4.6.1).

    :param env: the task (possibly wrapped).
    :param n: number of examples (at least 1).
    :param T: actions per example; ``None`` uses the env's horizon.
    :param rng: generator or seed for the initial states and initializations.
    :param init_scale: standard deviation of the random initial controls (clipped to the bounds).
    :param max_iter: iLQG iteration limit.
    :return: ``n`` examples ``(X[T + 1, nx], U[T, nu])``.
    :raises ValueError: if ``n < 1``, ``T < 1`` or ``init_scale <= 0``.
    """
    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not init_scale > 0.0:
        raise ValueError(f"init_scale must be positive, got {init_scale}")
    task = task_of(env)
    horizon = task.horizon if T is None else int(T)
    if horizon < 1:
        raise ValueError(f"T must be >= 1, got {T}")
    gen = np.random.default_rng(rng)
    dyn = task.dynamics()
    opt = ILQG(dyn, task.true_cost())
    out = []
    for x0 in task.sample_initial_states(gen, int(n)):
        U0 = init_scale * gen.standard_normal((horizon, dyn.nu))
        res = opt.solve(x0, U0, max_iter=max_iter, compute_controller=False)
        out.append((res.X, res.U))
    return out
