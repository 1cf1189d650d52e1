"""Shared machinery of the baselines that learn from their own policy's samples only (thesis §5.5.1-5.5.2).

:class:`~sb3_gps.algos.policy_gradient.PolicyGradient` and :class:`~sb3_gps.algos.cost_weighted.CostWeighted`
plan no trajectory distributions: an iteration draws ``n_rollouts`` stochastic rollouts of the current policy
from every condition on the true dynamics and updates the policy from them. :class:`PolicySamplingSearch`
replaces the trajectory-distribution initialization of
:class:`~sb3_gps.algos.base.GuidedPolicySearch` by the policy's own start: its action noise set to
``initial_action_std`` of half the control range and its inputs standardized with the observations of one
deterministic rollout per condition (counted as sample env steps, as every rollout is). Everything else (the
SB3 ``learn`` loop, callbacks, ``time/sim_steps``, ``save``/``load`` with exact resume) is the base's.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from stable_baselines3.common.type_aliases import GymEnv

from sb3_gps.algos.base import DEFAULT_ACTION_STD, GuidedPolicySearch
from sb3_gps.dynamics.base import Array
from sb3_gps.evaluation import mean_forward_velocity
from sb3_gps.policies.gaussian_mlp import GaussianMlpPolicy

logger = logging.getLogger(__name__)


@dataclass
class PolicySamples:
    """One iteration's finite rollouts of the policy, flattened over conditions.

    :param X: states ``[N, T + 1, nx]``.
    :param U: applied actions ``[N, T, nu]``.
    :param obs: observations ``[N, T, nobs]``.
    :param cost: per-step costs ``[N, T]`` (final state's cost on the last step).
    :param dropped: rollouts dropped for non-finite states or costs.
    """

    X: Array
    U: Array
    obs: Array
    cost: Array
    dropped: int

    @property
    def total_cost(self) -> Array:
        """Each rollout's total cost ``[N]``."""
        return np.asarray(self.cost.sum(axis=1))


class PolicySamplingSearch(GuidedPolicySearch):
    """Base of the baselines that need no trajectory distributions (see the module docstring).

    :param policy: ``"MlpPolicy"`` or a GaussianMlpPolicy class.
    :param env: a Gymnasium MuJoCo env or id (``None`` only when ``load`` builds the model).
    :param n_rollouts: stochastic policy rollouts per condition and iteration.
    :param kwargs: the shared settings of :class:`~sb3_gps.algos.base.GuidedPolicySearch`; its
        ``initial_action_std`` sets the initial policy noise here (fraction of half the control range; ``None``
        means 0.1: an env's declared action std is its guiding distributions', which these baselines lack).
    :raises ValueError: for ``n_rollouts < 2``.
    """

    def __init__(
        self, policy: str | type[GaussianMlpPolicy], env: GymEnv | str | None, *, n_rollouts: int, **kwargs: Any
    ) -> None:
        if n_rollouts < 2:
            raise ValueError(f"n_rollouts must be >= 2 (the update compares rollouts), got {n_rollouts}")
        self.n_rollouts = int(n_rollouts)
        self.started = False
        self.dropped_samples = 0
        if kwargs.get("initial_action_std") is None:
            kwargs["initial_action_std"] = DEFAULT_ACTION_STD
        super().__init__(policy, env, **kwargs)

    @property
    def initialized(self) -> bool:
        """Whether the policy's start (noise, input standardization) has been set."""
        return self.started

    @property
    def steps_per_iteration(self) -> int:
        """Sample env steps of one iteration: ``n_rollouts`` per condition."""
        return len(self.conditions) * self.n_rollouts * self.horizon

    @property
    def initial_steps(self) -> int:
        """Sample env steps of the start: one deterministic rollout per condition."""
        return len(self.conditions) * self.horizon

    def _initialize(self) -> None:
        """No trajectory distributions: the policy's exploration noise and input standardization, from one
        deterministic rollout per condition."""
        self.policy.set_action_std(self.initial_action_std * self._half_control_range())
        X, _ = self._policy_rollouts(self.conditions, 1, deterministic=True)
        finite = X[np.all(np.isfinite(X), axis=(-1, -2))]
        if finite.size == 0:
            raise RuntimeError("every initial policy rollout diverged; the policy's inputs cannot be standardized")
        self._set_input_normalization(finite[:, : self.horizon])
        self.started = True

    def _draw_samples(self) -> PolicySamples:
        """``n_rollouts`` stochastic rollouts per condition; non-finite ones are dropped (warning, counter)."""
        dyn, T = self._dyn(), self.horizon
        X, U = self._policy_rollouts(self.conditions, self.n_rollouts)
        X, U = X.reshape(-1, T + 1, dyn.nx), U.reshape(-1, T, dyn.nu)
        with np.errstate(all="ignore"):
            cost = self.step_costs(X, U)
        ok = np.all(np.isfinite(X), axis=(1, 2)) & np.all(np.isfinite(cost), axis=1)
        dropped = int(np.sum(~ok))
        if dropped:
            self.dropped_samples += dropped
            logger.warning("%s: dropped %d non-finite rollouts", type(self).__name__, dropped)
        X, U, cost = X[ok], U[ok], cost[ok]
        obs = dyn.obs(X[:, :T].reshape(-1, dyn.nx)).reshape(X.shape[0], T, -1) if X.shape[0] else np.zeros((0, T, 1))
        return PolicySamples(X=X, U=U, obs=obs, cost=cost, dropped=dropped)

    def _record_samples(self, samples: PolicySamples) -> None:
        """The logs every sample-based baseline writes: its samples' cost, noise and dropped rollouts."""
        rec = self.logger.record
        costs = samples.total_cost
        rec("gps/policy_cost", float(np.mean(costs)) if costs.size else float("inf"))
        rec("gps/policy_cost_min", float(np.min(costs)) if costs.size else float("inf"))
        rec("gps/policy_std_mean", float(np.mean(self.policy.action_std())))
        rec("gps/dropped_samples", self.dropped_samples)
        velocity = mean_forward_velocity(self._dyn(), samples.X) if samples.X.shape[0] else None
        if velocity is not None:
            rec("gps/policy_forward_velocity", velocity)

    def _save_state(self) -> None:
        """Nothing beyond the pickled attributes and the policy."""

    def _restore_state(self) -> None:
        """Nothing beyond the pickled attributes and the policy."""
