"""Env wrappers of the benchmark."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from sb3_gps.costs.stock import default_cost
from sb3_gps.dynamics.base import Array


def _state(env: gym.Env[Any, Any]) -> Array:
    d: Any = env.unwrapped.data  # type: ignore[attr-defined]
    return np.concatenate([d.qpos, d.qvel, d.act]).astype(np.float64)


class GPSCostReward(gym.Wrapper[Any, Any, Any, Any]):
    """Replace the stock reward by ``-l(x_t, u_t)``, the GPS running cost of the step (``--train-on-gps-cost``).

    ``l`` is the running cost of the env's default GPS cost (:func:`sb3_gps.costs.stock.default_cost`: the
    locomotion cost, or minus the stock reward on Reacher, Pusher and the pendulums) at the state before the
    step and the (clipped) action, so a model-free method trained on it optimizes the objective GPS optimizes
    (without the final-state term, which has no step of its own). The stock reward is kept in ``info["stock_reward"]``;
    the benchmark puts this wrapper outside SB3's ``Monitor``, so ``rollout/ep_rew_mean`` stays the stock return.

    :param env: a MuJoCo env with a default GPS cost.
    :raises ValueError: if the env has no registered id.
    """

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        super().__init__(env)
        spec = env.unwrapped.spec
        if spec is None:
            raise ValueError("GPSCostReward needs a registered env (spec.id)")
        self.cost = default_cost(spec.id, n_threads=1)
        self._x: Array | None = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset and remember the state.

        :param kwargs: passed to the env's ``reset``.
        """
        obs, info = self.env.reset(**kwargs)
        self._x = _state(self.env)
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step, returning ``-l(x_t, u_t)`` as the reward.

        :param action: the action.
        """
        x = _state(self.env) if self._x is None else self._x
        box: Any = self.action_space
        u = np.clip(np.asarray(action, dtype=np.float64), box.low, box.high)
        obs, r, terminated, truncated, info = self.env.step(action)
        x1 = _state(self.env)
        with np.errstate(all="ignore"):
            c = float(self.cost.value(np.stack([x, x1]), u[None])[0])
        self._x = x1
        info["stock_reward"] = float(r)
        return obs, -c if np.isfinite(c) else -1e6, terminated, truncated, info
