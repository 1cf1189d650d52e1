"""Trajectory-based dynamic programming by nearest-neighbour lookup over DDP controllers (thesis §5.5.3).

The thesis' "simplest possible TBDP-style approach" (Atkeson and Stephens, 2008): the local DDP policies
(here the initial trajectory distributions every GPS class plans, one per condition) are aggregated, and
the policy acts with the feedback law of the nearest stored state
(:class:`~sb3_gps.policies.nearest.NearestControllerTable`). No trajectories are added and no value function
is built, as in the thesis, so nothing is learned after the start: an iteration only rolls the lookup policy
out from every condition (counted as env steps) and logs its cost. :meth:`TBDP.predict` acts with the table;
the class keeps the shared base's (unused) Gaussian MLP ``policy`` only for the SB3 plumbing.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.type_aliases import GymEnv

from sb3_gps.algos.base import GuidedPolicySearch, IterationTimes
from sb3_gps.dynamics.base import Array
from sb3_gps.policies.gaussian_mlp import GaussianMlpPolicy
from sb3_gps.policies.nearest import NearestControllerTable

TABLE_GROUP = "table_"
"""Prefix of the lookup table's arrays in :attr:`~sb3_gps.algos.base.GuidedPolicySearch.gps_state`."""


class _TableOnStates:
    """The lookup policy as a :class:`~sb3_gps.dynamics.base.FeedbackPolicy` on states (deterministic).

    :param table: the lookup table.
    :param obs: maps states ``[..., nx]`` to observations (the dynamics' ``obs``).
    :param horizon: steps to act for.
    """

    def __init__(self, table: NearestControllerTable, obs: Callable[[Array], Array], horizon: int) -> None:
        self._table, self._obs, self._horizon = table, obs, int(horizon)

    @property
    def horizon(self) -> int:
        """Number of steps ``T``."""
        return self._horizon

    def act(self, t: int, x: Array, noise: Array | None = None) -> Array:
        """The nearest point's feedback action at states ``x[..., nx]`` (``t`` and ``noise`` unused)."""
        return self._table.act(self._obs(np.asarray(x, dtype=np.float64)))


class TBDP(GuidedPolicySearch):
    """Nearest-neighbour TBDP over the DDP controllers of the conditions (see the module docstring).

    :param policy: ``"MlpPolicy"`` (unused by the lookup; kept for the SB3 plumbing).
    :param env: a Gymnasium MuJoCo env or id (``None`` only when ``load`` builds the model).
    :param kwargs: the shared settings of :class:`~sb3_gps.algos.base.GuidedPolicySearch` (``n_conditions``,
        ``horizon``, ``demonstrations``, ``temperature``, ``seed``, ...).
    """

    def __init__(self, policy: str | type[GaussianMlpPolicy], env: GymEnv | str | None, **kwargs: Any) -> None:
        self.table: NearestControllerTable | None = None
        super().__init__(policy, env, **kwargs)

    @property
    def steps_per_iteration(self) -> int:
        """Sample env steps of one iteration: one rollout per condition."""
        return len(self.conditions) * self.horizon

    def _require_table(self) -> NearestControllerTable:
        if self.table is None:
            raise RuntimeError("TBDP has no controllers yet: call learn() first (or load a trained model)")
        return self.table

    def _initialize(self) -> None:
        """The initial trajectory distributions and the lookup table over their controllers."""
        self._start_from_distributions()
        self.table = NearestControllerTable.from_controllers(self.controllers, self._dyn())

    def rollout_lookup(self) -> tuple[Array, Array]:
        """One deterministic rollout of the lookup policy from every condition: ``[C, T + 1, nx]``, ``[C, T, nu]``."""
        dyn = self._dyn()
        X, U = dyn.rollout_feedback(
            self.conditions.copy(),
            _TableOnStates(self._require_table(), dyn.obs, self.horizon),
            motor_noise=dyn.draw_motor_noise(self.rng, len(self.conditions), self.horizon),
        )
        self._pending_steps += len(self.conditions) * self.horizon
        return np.asarray(X), np.asarray(U)

    def _train_iteration(self) -> IterationTimes:
        times = IterationTimes()
        t0 = time.perf_counter()
        X, U = self.rollout_lookup()
        times.sampling = time.perf_counter() - t0
        self.logger.record("gps/policy_cost", float(np.mean(self.trajectory_costs(X, U))))
        self.logger.record("gps/trajectory_cost", float(np.mean(self.nominal_trajectory_costs())))
        self.logger.record("train/table_size", int(self._require_table().obs_ref.shape[0]))
        return times

    def predict(
        self,
        observation: Any,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """The lookup policy's action, clipped to the action space (it is deterministic either way).

        :param observation: one observation ``[nobs]`` or a batch ``[N, nobs]``.
        :param state: unused (no recurrent state).
        :param episode_start: unused.
        :param deterministic: unused (the lookup has no noise).
        :return: actions and ``None``.
        """
        u = self._require_table().act(np.asarray(observation, dtype=np.float64))
        low, high = self.action_space.low, self.action_space.high  # type: ignore[attr-defined]
        return np.clip(u, low, high).astype(np.float32), None

    # ------------------------------------------------------------------ persistence
    def _save_state(self) -> None:
        for i, q in enumerate(self.controllers):
            self._controller_to_store(i, q)
        self.gps_state.put_group(TABLE_GROUP, self._require_table().to_arrays())

    def _restore_state(self) -> None:
        self.controllers = [self._controller_from_store(i) for i in range(len(self.conditions))]

    def set_parameters(
        self, load_path_or_dict: Any, exact_match: bool = True, device: th.device | str = "auto"
    ) -> None:
        """The base's loading, then the lookup table (also for a model loaded without an env).

        :param load_path_or_dict: a saved file or a dict of state dicts.
        :param exact_match: require every saved module.
        :param device: torch device.
        """
        super().set_parameters(load_path_or_dict, exact_match=exact_match, device=device)
        arrays = self.gps_state.get_group(TABLE_GROUP)
        if arrays:
            self.table = NearestControllerTable.from_arrays(arrays)

    def _excluded_save_params(self) -> list[str]:
        """The table travels in :attr:`gps_state` (tensors), not in the pickle."""
        return [*super()._excluded_save_params(), "table"]
