"""Policy gradient with a baseline (GPOMDP), the thesis' "policy gradient" baseline of Fig. 5.4.

Each iteration draws ``n_rollouts`` stochastic rollouts of the Gaussian MLP policy per condition on the
true dynamics and takes one Adam step along the GPOMDP estimate (Baxter and Bartlett, 2001; the thesis cites
it as "PGT or GPOMDP-type") of the gradient of the expected total cost,

    g = 1/N sum_i sum_t grad log pi(u_t^i | o_t^i) (R_t^i - b_t^i),   R_t^i = sum_{t' >= t} c_{t'}^i,

with the leave-one-out baseline ``b_t^i = mean_{j != i} R_t^j``: each rollout's baseline is independent of
it, so the estimate is unbiased (a baseline that included the rollout itself would scale its mean by
``1 - 1/N``). The mean network and the log standard deviations are both updated.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.type_aliases import GymEnv

from sb3_gps.algos.base import IterationTimes
from sb3_gps.algos.policy_sampling import PolicySamplingSearch
from sb3_gps.dynamics.base import Array
from sb3_gps.policies.gaussian_mlp import GaussianMlpPolicy

logger = logging.getLogger(__name__)


def gpomdp_advantages(costs: Array) -> Array:
    """Cost-to-go minus the leave-one-out baseline, per rollout and step.

    :param costs: per-step costs ``[N, T]`` of ``N >= 2`` rollouts.
    :return: ``R_t^i - mean_{j != i} R_t^j`` ``[N, T]``.
    :raises ValueError: for fewer than two rollouts.
    """
    c = np.asarray(costs, dtype=np.float64)
    if c.ndim != 2 or c.shape[0] < 2:
        raise ValueError(f"costs must be [N >= 2, T], got shape {c.shape}")
    R = np.cumsum(c[:, ::-1], axis=1)[:, ::-1]
    n = R.shape[0]
    baseline = (R.sum(axis=0, keepdims=True) - R) / (n - 1)
    return np.asarray(R - baseline)


def gpomdp_surrogate(policy: GaussianMlpPolicy, obs: Array, actions: Array, costs: Array) -> th.Tensor:
    """A scalar whose gradient in the policy's parameters is the GPOMDP estimate of the cost gradient.

    :param policy: the policy the actions were drawn from.
    :param obs: observations ``[N, T, nobs]``.
    :param actions: the actions taken ``[N, T, nu]``.
    :param costs: per-step costs ``[N, T]``.
    :return: ``1/N sum_i sum_t log pi(u_t^i | o_t^i) A_t^i`` with :func:`gpomdp_advantages` ``A``.
    """
    adv = th.as_tensor(gpomdp_advantages(costs), dtype=policy.dtype)
    lp = policy.log_prob(th.as_tensor(obs, dtype=policy.dtype), th.as_tensor(actions, dtype=policy.dtype))
    return (lp * adv).sum(dim=1).mean()


class PolicyGradient(PolicySamplingSearch):
    """GPOMDP policy gradient with a leave-one-out baseline (see the module docstring), as an SB3 algorithm.

    ``model = PolicyGradient("MlpPolicy", "Swimmer-v5", n_conditions=1); model.learn(100_000)``.

    :param policy: ``"MlpPolicy"`` or a GaussianMlpPolicy class.
    :param env: a Gymnasium MuJoCo env or id (``None`` only when ``load`` builds the model).
    :param n_rollouts: rollouts per condition and iteration (default 10, the thesis' 10 per iteration).
    :param step_size: Adam step size (default 3e-3: on the thesis swimmer, T = 100, 100 rollouts per iteration
        lowered the cost from 102 to 88 in 15 iterations, where 3e-2 with 10 rollouts raised it to 150).
    :param max_grad_norm: the gradient is scaled down to this norm before the step (default 10; ``None``
        never clips); large returns on a fallen walker otherwise make single steps destroy the policy.
    :param min_log_std: lower clamp of the policy's log standard deviations after each step (default -5),
        so that the noise, and with it the estimator, never collapses to a point.
    :param kwargs: the shared settings of :class:`~sb3_gps.algos.base.GuidedPolicySearch`
        (``n_conditions``, ``horizon``, ``cost``, ``initial_action_std``, ``seed``, ...).
    :raises ValueError: on out-of-range settings.
    """

    def __init__(
        self,
        policy: str | type[GaussianMlpPolicy],
        env: GymEnv | str | None,
        *,
        n_rollouts: int = 10,
        step_size: float = 3e-3,
        max_grad_norm: float | None = 10.0,
        min_log_std: float = -5.0,
        **kwargs: Any,
    ) -> None:
        if not (step_size > 0.0 and np.isfinite(step_size)):
            raise ValueError(f"step_size must be positive and finite, got {step_size}")
        if max_grad_norm is not None and not max_grad_norm > 0.0:
            raise ValueError(f"max_grad_norm must be positive or None, got {max_grad_norm}")
        self.step_size = float(step_size)
        self.max_grad_norm = None if max_grad_norm is None else float(max_grad_norm)
        self.min_log_std = float(min_log_std)
        self.rejected_updates = 0
        super().__init__(policy, env, n_rollouts=n_rollouts, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        self.pg_optimizer = th.optim.Adam(self.policy.parameters(), lr=self.step_size)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "pg_optimizer"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        """The policy, the run's arrays and Adam's moments (exact resume)."""
        return ["policy", "gps_state", "pg_optimizer"], []

    def _train_iteration(self) -> IterationTimes:
        times = IterationTimes()
        t0 = time.perf_counter()
        samples = self._draw_samples()
        times.sampling = time.perf_counter() - t0
        t0 = time.perf_counter()
        grad_norm = float("nan")
        if samples.X.shape[0] >= 2:
            self.pg_optimizer.zero_grad(set_to_none=True)
            loss = gpomdp_surrogate(self.policy, samples.obs, samples.U, samples.cost)
            loss.backward()
            grads = [p.grad for p in self.policy.parameters() if p.grad is not None]
            grad_norm = float(th.linalg.vector_norm(th.cat([g.reshape(-1) for g in grads])))
            if np.isfinite(grad_norm):
                if self.max_grad_norm is not None:
                    th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.pg_optimizer.step()
                with th.no_grad():
                    self.policy.log_std.clamp_(min=self.min_log_std)
            else:
                self.rejected_updates += 1
                logger.warning("PolicyGradient: non-finite gradient (norm %s); step skipped", grad_norm)
        times.policy_fit = time.perf_counter() - t0
        self._record_samples(samples)
        self.logger.record("train/grad_norm", grad_norm)
        self.logger.record("gps/rejected_updates", self.rejected_updates)
        return times
