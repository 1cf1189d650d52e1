"""The cost loss of thesis §4.6: how much worse the true cost is along a learned cost's optimal paths.

From held-out random initial states, globally optimal paths are computed under the learned cost and under
the true cost with the same planner (:func:`~sb3_gps.ioc.examples.global_planner`: value iteration plus
iLQG finetuning for navigation and the 2-link arm, the best of several iLQG restarts for longer arms).
The loss of a state is the true cost along the learned cost's path minus the true cost along the true
cost's path; :attr:`CostLossResult.loss` is its mean over the states. It is near zero when the learned
cost induces the true policy and large when its optimal paths visit regions where the true cost is high.

A learned cost is only determined up to a positive scale, which leaves its optimal paths unchanged, but
iLQG's regularization constants are absolute (``mu_init = 1``, ``mu_max = 1e10``): linear IOC on noise-free
examples returns weights of order 1e7, and iLQG restarts then search that landscape differently from the true
cost's. ``match_scale=True`` plans each learned cost rescaled to the true cost's control curvature
(:func:`control_curvature`), so the planner works in the same units on both.

Being measured on globally optimal paths, the loss judges the learned cost globally, whether the examples
were globally or locally optimal. It can be slightly negative where the planner misses the true cost's
global optimum but finds a better path for the learned cost.

:class:`CostLossEvaluator` plans the true-optimal paths once and scores any number of learned costs on
the same states.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.costs.base import Array, Cost, ScaledCost
from sb3_gps.ioc.examples import Demo, Planner, global_planner, task_of, trajectory_costs


@dataclass
class CostLossResult:
    """The cost loss of one learned cost.

    :param loss: mean per-path loss over the evaluation states.
    :param losses: per-state losses ``[n]``.
    :param learned_path_costs: true cost along the learned cost's optimal paths ``[n]``.
    :param optimal_path_costs: true cost along the true cost's optimal paths ``[n]``.
    :param initial_states: the evaluation states ``[n, nx]``.
    :param learned_paths: the learned cost's optimal paths.
    :param optimal_paths: the true cost's optimal paths.
    """

    loss: float
    losses: Array
    learned_path_costs: Array
    optimal_path_costs: Array
    initial_states: Array
    learned_paths: list[Demo]
    optimal_paths: list[Demo]
    scale: float = 1.0


def control_curvature(cost: Cost, initial_states: Array, horizon: int, nu: int) -> float:
    """Mean control curvature ``trace(l_uu) / nu`` of a cost at the given states with zero controls.

    The unit of a cost for iLQG's regularization, which is added to ``Q_uu``.

    :param cost: the cost.
    :param initial_states: states ``[n, nx]``; each is held for ``horizon`` steps.
    :param horizon: steps per evaluated path.
    :param nu: control size.
    :return: the mean curvature (may be non-positive for a cost that is not convex in the controls).
    """
    X = np.repeat(initial_states[:, None, :], horizon + 1, axis=1)
    U = np.zeros((len(initial_states), horizon, nu))
    traces = [np.trace(cost.evaluate(x, u).luu, axis1=1, axis2=2) for x, u in zip(X, U, strict=True)]
    return float(np.mean(traces)) / nu


def evaluation_states(
    env: Any,
    n: int = 32,
    rng: np.random.Generator | int = 4_600_032,
) -> Array:
    """Held-out initial states from the task's start distribution.

    :param env: the task (possibly wrapped).
    :param n: number of states (the thesis uses 32).
    :param rng: generator or seed; the default seed is fixed so every method is scored on the same states
        (draw training examples with other seeds).
    :return: states ``[n, nx]``.
    :raises ValueError: if ``n < 1``.
    """
    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    return task_of(env).sample_initial_states(np.random.default_rng(rng), int(n))


class CostLossEvaluator:
    """Scores learned costs by the §4.6 cost loss on fixed evaluation states.

    :param env: the task (possibly wrapped).
    :param initial_states: evaluation states ``[n, nx]``; ``None`` draws ``n_states`` with
        :func:`evaluation_states` and ``rng``.
    :param n_states: number of evaluation states when drawing them (default 32, as the thesis).
    :param rng: generator or seed for drawing them (see :func:`evaluation_states`).
    :param planner: the globally optimal planner; ``None`` uses :func:`global_planner` with the env's horizon.
    :param match_scale: plan each learned cost multiplied by the ratio of the true cost's
        :func:`control_curvature` to its own (see the module docstring; left unscaled where the learned
        curvature is not positive).
    :raises ValueError: if the states do not match the task's state size or are not finite.
    """

    def __init__(
        self,
        env: Any,
        initial_states: ArrayLike | None = None,
        *,
        n_states: int = 32,
        rng: np.random.Generator | int = 4_600_032,
        planner: Planner | None = None,
        match_scale: bool = False,
    ) -> None:
        self.task = task_of(env)
        nx = self.task.dynamics().nx
        if initial_states is None:
            X0 = evaluation_states(self.task, n_states, rng)
        else:
            X0 = np.atleast_2d(np.asarray(initial_states, dtype=np.float64))
            if X0.ndim != 2 or X0.shape[1] != nx or X0.shape[0] < 1 or not np.all(np.isfinite(X0)):
                raise ValueError(
                    f"initial_states must be finite with shape [n >= 1, nx={nx}], got {np.shape(initial_states)}"
                )
        self.initial_states = X0
        self.planner = global_planner(self.task) if planner is None else planner
        self.true_cost = self.task.true_cost()
        self.match_scale = bool(match_scale)
        self._nu = self.task.dynamics().nu
        # Constant per evaluator: every learned cost is matched to the same true-cost curvature.
        self._true_curvature = (
            control_curvature(self.true_cost, X0, self.planner.horizon, self._nu) if self.match_scale else 1.0
        )
        self.optimal_paths = self.planner.plan(self.true_cost, X0)
        self.optimal_path_costs = trajectory_costs(self.true_cost, self.optimal_paths)

    def evaluate(self, cost: Cost) -> CostLossResult:
        """The cost loss of a learned cost.

        :param cost: the learned cost (any :class:`~sb3_gps.costs.base.Cost`).
        :return: the loss and the paths behind it.
        """
        scale = self._scale_of(cost) if self.match_scale else 1.0
        paths = self.planner.plan(cost if scale == 1.0 else ScaledCost(cost, scale), self.initial_states)
        learned = trajectory_costs(self.true_cost, paths)
        losses = learned - self.optimal_path_costs
        return CostLossResult(
            loss=float(np.mean(losses)),
            losses=losses,
            learned_path_costs=learned,
            optimal_path_costs=self.optimal_path_costs.copy(),
            initial_states=self.initial_states.copy(),
            learned_paths=paths,
            optimal_paths=list(self.optimal_paths),
            scale=scale,
        )

    def _scale_of(self, cost: Cost) -> float:
        """The factor that gives ``cost`` the true cost's control curvature (1 if its curvature is not positive)."""
        learned = control_curvature(cost, self.initial_states, self.planner.horizon, self._nu)
        if not (np.isfinite(learned) and learned > 0.0):
            return 1.0
        return self._true_curvature / learned


def cost_loss(
    env: Any,
    cost: Cost,
    *,
    initial_states: ArrayLike | None = None,
    n_states: int = 32,
    rng: np.random.Generator | int = 4_600_032,
    planner: Planner | None = None,
) -> CostLossResult:
    """The §4.6 cost loss of one learned cost (plans the true-optimal paths too; see :class:`CostLossEvaluator`
    to score several costs on the same states).

    :param env: the task (possibly wrapped).
    :param cost: the learned cost.
    :param initial_states: evaluation states ``[n, nx]``; ``None`` draws ``n_states`` of them.
    :param n_states: number of evaluation states when drawing them (default 32).
    :param rng: generator or seed for drawing them.
    :param planner: the globally optimal planner; ``None`` uses :func:`global_planner`.
    :return: the loss and the paths behind it.
    """
    evaluator = CostLossEvaluator(env, initial_states, n_states=n_states, rng=rng, planner=planner)
    return evaluator.evaluate(cost)
