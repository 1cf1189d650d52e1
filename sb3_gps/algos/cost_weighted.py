"""The PoWER-like "cost-weighted" baseline of the thesis' Fig. 5.5 (Kober and Peters, 2009).

Thesis §5.5.2: PoWER "constructs the variational distribution q(tau) by taking samples from the current
policy and reweighting them by the exponential of their cost", with the analytic M-step of the linear
policy replaced by the nonlinear optimization of variational GPS' M-step. Each iteration here:

1. ``n_rollouts`` stochastic rollouts of the policy per condition (the thesis: 1000 samples per iteration);
2. weights ``w_i = exp(-(J_i - min_j J_j) / eta)`` from each rollout's total cost ``J_i`` (``eta`` given, or
   with ``eta=None`` the standard deviation of the batch's costs, which keeps the weights' spread
   independent of the cost's scale: our choice, the thesis gives none);
3. the M-step, weighted maximum likelihood of the Gaussian policy on every (observation, action) pair,
   each step of rollout ``i`` weighted by ``w_i``: the mean by weighted least squares (L-BFGS, the policy
   fit the GPS classes use) and the diagonal covariance in closed form, the weighted mean squared residual
   of each action dimension (:func:`weighted_action_std`).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from stable_baselines3.common.type_aliases import GymEnv

from sb3_gps.algos.base import IterationTimes
from sb3_gps.algos.policy_sampling import PolicySamplingSearch
from sb3_gps.dynamics.base import Array
from sb3_gps.policies.gaussian_mlp import GaussianMlpPolicy


def cost_weights(total_costs: Array, eta: float | None) -> Array:
    """PoWER's sample weights ``exp(-(J_i - min J) / eta)`` (maximum 1).

    :param total_costs: total cost of each rollout ``[N]``.
    :param eta: temperature; ``None`` uses the costs' standard deviation (1 if they are all equal).
    :return: weights ``[N]``.
    """
    J = np.asarray(total_costs, dtype=np.float64)
    scale = float(np.std(J)) if eta is None else float(eta)
    if not scale > 0.0:
        scale = 1.0
    return np.asarray(np.exp(-(J - J.min()) / scale))


def weighted_action_std(residuals: Array, weights: Array, min_std: Array) -> Array:
    """The closed-form M-step of a diagonal Gaussian's noise: ``sqrt(sum_n w_n r_n^2 / sum_n w_n)`` per dim.

    :param residuals: ``u_n - mu(o_n)`` ``[M, nu]``.
    :param weights: ``[M]`` (non-negative, not all zero).
    :param min_std: lower bound per dimension ``[nu]``, so the noise never collapses.
    :return: standard deviations ``[nu]``.
    """
    w = np.asarray(weights, dtype=np.float64)
    var = np.einsum("n,ni->i", w, np.asarray(residuals, dtype=np.float64) ** 2) / w.sum()
    return np.asarray(np.maximum(np.sqrt(var), min_std))


class CostWeighted(PolicySamplingSearch):
    """PoWER-like cost-weighted policy search (see the module docstring), as an SB3 algorithm.

    :param policy: ``"MlpPolicy"`` or a GaussianMlpPolicy class.
    :param env: a Gymnasium MuJoCo env or id (``None`` only when ``load`` builds the model).
    :param n_rollouts: rollouts per condition and iteration (default 1000, the thesis).
    :param eta: the weights' temperature, or ``None`` for the batch's cost standard deviation (default).
    :param min_action_std: floor of the policy's noise, a fraction of half the control range (default 1e-3).
    :param kwargs: the shared settings of :class:`~sb3_gps.algos.base.GuidedPolicySearch`
        (``n_conditions``, ``horizon``, ``initial_action_std``, ``policy_fit_iterations``, ``seed``, ...).
    :raises ValueError: on out-of-range settings.
    """

    def __init__(
        self,
        policy: str | type[GaussianMlpPolicy],
        env: GymEnv | str | None,
        *,
        n_rollouts: int = 1000,
        eta: float | None = None,
        min_action_std: float = 1e-3,
        **kwargs: Any,
    ) -> None:
        if eta is not None and not (eta > 0.0 and np.isfinite(eta)):
            raise ValueError(f"eta must be positive and finite or None, got {eta}")
        if not min_action_std > 0.0:
            raise ValueError(f"min_action_std must be positive, got {min_action_std}")
        self.eta = None if eta is None else float(eta)
        self.min_action_std = float(min_action_std)
        super().__init__(policy, env, n_rollouts=n_rollouts, **kwargs)

    def m_step(self, obs: Array, actions: Array, weights: Array) -> tuple[float, float, bool]:
        """Weighted maximum likelihood of the policy on pairs ``(obs[M, nobs], actions[M, nu])``.

        :param obs: observations.
        :param actions: actions.
        :param weights: one non-negative weight per pair ``[M]``.
        :return: the mean fit's ``(initial loss, final loss, accepted)``.
        """
        nu = actions.shape[-1]
        w = np.asarray(weights, dtype=np.float64)
        w = w / w.mean()
        fit = self._fit_policy_mean(obs, actions, w[:, None, None] * np.eye(nu))
        residuals = actions - self.policy.mean_numpy(obs)
        self.policy.set_action_std(weighted_action_std(residuals, w, self.min_action_std * self._half_control_range()))
        return fit

    def _train_iteration(self) -> IterationTimes:
        times = IterationTimes()
        t0 = time.perf_counter()
        samples = self._draw_samples()
        times.sampling = time.perf_counter() - t0
        self._record_samples(samples)  # the samples of the policy that drew them
        t0 = time.perf_counter()
        if samples.X.shape[0] >= 1:
            w = cost_weights(samples.total_cost, self.eta)
            T = self.horizon
            fit = self.m_step(
                samples.obs.reshape(-1, samples.obs.shape[-1]),
                samples.U.reshape(-1, samples.U.shape[-1]),
                np.repeat(w, T),
            )
            self.logger.record("gps/policy_fit_loss", fit[1])
            self.logger.record("gps/policy_fit_accepted", int(fit[2]))
            self.logger.record("train/effective_sample_size", float(w.sum() ** 2 / np.sum(w**2)))
        times.policy_fit = time.perf_counter() - t0
        return times
