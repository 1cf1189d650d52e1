"""A cost whose task changes at a fixed time: one cost before a switch step, another from it on.

The thesis' prancing walker (§5.5.1) is "a walking example that switched to a prancing gait after 2.5 s":
the switch depends only on time, not on the state, so a stationary policy cannot recreate it from the
state, which is what the adaptive variant of importance-sampled GPS is tested on. A time-varying cost is
how trajectory optimization builds such an example.

Costs in this package evaluate a trajectory from its own step 0. A whole trajectory starts at the episode's
step 0, so :class:`PhasedCost` evaluates it as it is. A receding-horizon window starting at episode step
``t`` needs the switch moved ``t`` steps earlier: :meth:`PhasedCost.for_window` gives that cost, and
:class:`~sb3_gps.trajopt.planner.TrajectoryPlanner` hands it to its MPC for every window.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from sb3_gps.costs.base import Array, BaseCost, Cost, CostDerivatives, check_trajectory
from sb3_gps.costs.locomotion import LocomotionCost

PRANCING_WALKER_ID = "sb3_gps/ThesisWalker2dPrancing-v0"
"""The thesis walker whose default cost (:func:`prancing_walker_cost`) switches to prancing after 2.5 s."""
PRANCE_SWITCH_TIME = 2.5
"""Seconds of walking before the prance (thesis §5.5.1)."""
PRANCE_VELOCITY = 1.0
"""``v*`` of the prance (m/s): under half the walk's, so that the two gaits differ in stride."""
PRANCE_HEIGHT = 1.35
"""``h*`` of the prance (m): 10 cm above the standing torso height of 1.25 m, which extended legs alone do
not reach, so the prance has to spring off its toes."""
PRANCE_HEIGHT_WEIGHT = 30.0
"""``w_h`` of the prance: three times the walk's, so that the height, not the speed, shapes the gait."""


@runtime_checkable
class WindowedCost(Protocol):
    """A cost that depends on the time step, and so must be told where a window of it starts."""

    def for_window(self, start: int, horizon: int) -> Cost:
        """The cost of the ``horizon``-step window that starts at the episode's step ``start``."""
        ...


class PhasedCost(BaseCost):
    """``before`` at the steps ``t < switch_step``, ``after`` at the steps ``t >= switch_step`` and at the
    final state of a trajectory that reaches the switch.

    Both costs must accept the same states and controls. Each step's value and derivatives are exactly one of
    the two costs' (nothing is blended), so derivatives stay exact.

    :param before: the cost of the first phase.
    :param after: the cost of the second phase.
    :param switch_step: the first step of the second phase (``0``: ``after`` everywhere; any step at or
        beyond a trajectory's length: ``before`` everywhere, its final state included).
    :raises TypeError: if a term does not follow the :class:`~sb3_gps.costs.base.Cost` protocol.
    :raises ValueError: if ``switch_step`` is negative.
    """

    def __init__(self, before: Cost, after: Cost, switch_step: int) -> None:
        for name, term in (("before", before), ("after", after)):
            if not isinstance(term, Cost):
                raise TypeError(f"PhasedCost's {name} must follow the Cost protocol, got {type(term).__name__}")
        if int(switch_step) != switch_step or switch_step < 0:
            raise ValueError(f"switch_step must be an integer >= 0, got {switch_step}")
        self._before = before
        self._after = after
        self._switch = int(switch_step)

    @property
    def before(self) -> Cost:
        """The first phase's cost."""
        return self._before

    @property
    def after(self) -> Cost:
        """The second phase's cost."""
        return self._after

    @property
    def switch_step(self) -> int:
        """The first step of the second phase."""
        return self._switch

    def for_window(self, start: int, horizon: int) -> PhasedCost:
        """The cost of a window that starts at the episode's step ``start``: the switch ``start`` steps earlier.

        :param start: the window's first step in the episode (>= 0).
        :param horizon: the window's length (unused: the switch does not depend on it).
        :return: the shifted cost.
        :raises ValueError: if ``start`` is negative.
        """
        if start < 0:
            raise ValueError(f"a window starts at step >= 0, got {start}")
        return PhasedCost(self._before, self._after, max(self._switch - int(start), 0))

    def _second_phase(self, T: int) -> NDArray[np.bool_]:
        """``[T + 1]`` booleans: which steps (the final state last) take ``after``."""
        return np.arange(T + 1) >= self._switch

    def value(self, X: Array, U: Array) -> Array:
        """Per-step costs, batched: each step's from the phase it falls in.

        :param X: states ``[..., T + 1, nx]``.
        :param U: controls ``[..., T, nu]``.
        :return: per-step costs ``[..., T + 1]``.
        """
        Xa, Ua = check_trajectory(X, U)
        late = self._second_phase(Ua.shape[-2])
        if not np.any(late):
            return np.asarray(self._before.value(Xa, Ua), dtype=np.float64)
        if np.all(late):
            return np.asarray(self._after.value(Xa, Ua), dtype=np.float64)
        return np.where(late, self._after.value(Xa, Ua), self._before.value(Xa, Ua))

    def evaluate(self, X: Array, U: Array) -> CostDerivatives:
        """Values and derivatives, each step's from the phase it falls in.

        :param X: states ``[T + 1, nx]``.
        :param U: controls ``[T, nu]``.
        :return: the per-step values and derivatives.
        """
        Xa, Ua = check_trajectory(X, U, batched=False)
        late = self._second_phase(Ua.shape[0])
        if not np.any(late):
            return self._before.evaluate(Xa, Ua)
        if np.all(late):
            return self._after.evaluate(Xa, Ua)
        a, b = self._before.evaluate(Xa, Ua), self._after.evaluate(Xa, Ua)
        states, controls = late, late[:-1]

        def pick(first: Array, second: Array, rows: NDArray[np.bool_]) -> Array:
            return np.where(rows.reshape((-1,) + (1,) * (first.ndim - 1)), second, first)

        return CostDerivatives(
            l=pick(a.l, b.l, states),
            lx=pick(a.lx, b.lx, states),
            lu=pick(a.lu, b.lu, controls),
            lxx=pick(a.lxx, b.lxx, states),
            luu=pick(a.luu, b.luu, controls),
            lux=pick(a.lux, b.lux, controls),
        )

    def __repr__(self) -> str:
        return f"PhasedCost({self._before!r} until step {self._switch}, then {self._after!r})"


def prancing_walker_cost(
    env: str | Any = PRANCING_WALKER_ID,
    *,
    switch_time: float = PRANCE_SWITCH_TIME,
    prance_velocity: float = PRANCE_VELOCITY,
    prance_height: float = PRANCE_HEIGHT,
    prance_height_weight: float = PRANCE_HEIGHT_WEIGHT,
) -> PhasedCost:
    """The prancing walker's cost (thesis §5.5.1): the thesis walker's locomotion cost until ``switch_time``,
    then the same cost with a prance's targets.

    The thesis names the prance but does not define it; ours is a slower gait with the torso held higher, so
    a plan must change its stride and spring off its toes at the switch. Everything else (the control and
    posture weights, the health barriers) stays the walk's.

    :param env: the thesis walker, as an id or an env (its time step places the switch).
    :param switch_time: seconds of walking (default 2.5, the thesis').
    :param prance_velocity: ``v*`` after the switch (default :data:`PRANCE_VELOCITY`).
    :param prance_height: ``h*`` after the switch (default :data:`PRANCE_HEIGHT`).
    :param prance_height_weight: ``w_h`` after the switch (default :data:`PRANCE_HEIGHT_WEIGHT`).
    :return: the cost, switching at step ``round(switch_time / dt)``.
    :raises ValueError: for a model that is not a walker, or a non-positive ``switch_time``.
    """
    import gymnasium

    if not switch_time > 0.0:
        raise ValueError(f"switch_time must be > 0 s, got {switch_time}")
    made: Any = gymnasium.make(env) if isinstance(env, str) else env
    try:
        dt = float(made.unwrapped.dt)
        walk = LocomotionCost.for_env(made)
        if walk.height_index is None or "Walker2d" not in type(made.unwrapped).__name__:
            raise ValueError(f"the prancing cost is a walker's; got {type(made.unwrapped).__name__}")
        prance = LocomotionCost.for_env(
            made,
            target_velocity=prance_velocity,
            target_height=prance_height,
            height_weight=prance_height_weight,
            # The walk's barrier weight, which for_env would otherwise scale down with the lower v*.
            barrier_weight=max(10.0, 2.0 * walk.velocity_weight * walk.target_velocity**2),
        )
    finally:
        if isinstance(env, str):
            made.close()
    return PhasedCost(walk, prance, int(round(switch_time / dt)))
