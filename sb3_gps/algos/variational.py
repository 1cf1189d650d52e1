"""Variational guided policy search (thesis §5.3, Algorithm 2).

The policy maximizes ``log p(O | theta)`` of eq. 5.4 by expectation maximization over one Gaussian
trajectory distribution ``q_i`` per condition:

* **E-step** (§5.3.2, Algorithm 2 line 6): soft DDP on ``alpha_k l(x, u) - log pi_theta(u | x)``. For the
  Gaussian policy ``-log pi = 1/2 |u - mu_pi(x)|^2_{Sigma_pi^{-1}} + const``, which is
  :class:`~sb3_gps.trajopt.policy_kl.PolicyKLPenalty` with unit weight and precision ``Sigma_pi^{-1}``,
  with the policy's mean and Jacobian averaged over states drawn from the current marginals ``q_i(x_t)``
  (the averaging §5.3.2 recommends against a jagged ``log pi``). iLQG with that extra cost runs a few
  iterations from the current mean; its soft-optimal controller ``N(U + K dx, Q_uu^{-1})`` is the new
  ``q_i``, and its marginals ``(mu_t, Sigma_t)`` are propagated through the same linearization (line 3).
* **M-step** (§5.3.3, line 4): the bound ``L(q, theta)`` with the action integral analytic for the
  Gaussian policy::

      L = 1/M sum_i sum_t -1/2 (mu_pi(x_ti) - mu_q(x_ti))^T Sigma_pi^{-1} (...) - 1/2 log|Sigma_pi|
                           - 1/2 tr(Sigma_pi^{-1} Sigma_q,t) + const,

  at states ``x_ti`` drawn from the marginals. The mean is fitted by L-BFGS (weighted least squares with
  weights ``Sigma_pi^{-1}``).
* **Annealing** (line 5): ``alpha_k = exp((K - k)/K log alpha_0 + k/K log alpha_K)`` for ``k <= K``, then
  ``alpha_K`` (defaults ``alpha_0 = 1``, ``alpha_K = 0.1``, ``K = 50``, as the thesis suggests).

The policy covariance. The thesis' policies have "a fixed covariance" (§5.3.3). Here it is fixed to the
mean over conditions and steps of the initial distributions' action variances (the diagonal of
``A_t = Q_uu^{-1}``), set once after the initial fit. ``learn_policy_covariance=True`` instead maximizes the
bound over a diagonal ``Sigma_pi`` too, ``sigma_j^2 = mean (mu_pi - mu_q)_j^2 + (Sigma_q)_jj``; note that this
EM fixed point contracts: the E-step's ``Q_uu + Sigma_pi^{-1}`` shrinks ``Sigma_q``, which shrinks
``Sigma_pi``, which is why the thesis keeps it fixed. The fixed value sets how hard the E-step pulls ``q_i``
toward the policy: on the thesis swimmer the default is 0.23 against a median ``q_i`` action std of 0.12, and
the policy never tracked ``q_i`` in 40 iterations; the benchmark sets ``policy_action_std=0.05``
(``sb3_gps.bench.registry.VGPS_POLICY_ACTION_STD``; measured in ``benchmarks/results/bench/fig5.5/README.md``).

Shared with constrained GPS (:mod:`sb3_gps.algos.matching`): conditions, initial distributions (MPC + soft
iLQG or demonstrations), training states from the Laplace marginals, the optional fit at the policy's own
states, input standardization and the automatic temperature.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from stable_baselines3.common.type_aliases import GymEnv

from sb3_gps.algos.matching import ConditionUpdate, DistributionMatchingGPS
from sb3_gps.dynamics.base import Array
from sb3_gps.policies.gaussian_mlp import GaussianMlpPolicy
from sb3_gps.trajopt.ilqg import ILQG
from sb3_gps.trajopt.policy_kl import PolicyKLPenalty


class VariationalGPS(DistributionMatchingGPS):
    """Variational guided policy search (Algorithm 2 of the thesis), as an SB3 algorithm.

    ``model = VariationalGPS("MlpPolicy", "Swimmer-v5", n_conditions=4); model.learn(100_000)``.

    :param policy: ``"MlpPolicy"`` or a GaussianMlpPolicy class.
    :param env: a Gymnasium MuJoCo env or id (``None`` only when ``load`` builds the model).
    :param alpha_initial: ``alpha_0`` of the annealing schedule (default 1).
    :param alpha_final: ``alpha_K`` (default 0.1).
    :param anneal_iterations: ``K``, the iteration at which ``alpha`` reaches ``alpha_final`` (default 50;
        0 keeps ``alpha_final`` from the first E-step).
    :param learn_policy_covariance: maximize the bound over a diagonal policy covariance too (default
        ``False``: fixed, as the thesis; see the module docstring).
    :param policy_action_std: the fixed policy action standard deviation, as a fraction of half the control
        range, or ``None`` (default) for the bound's maximizer at the initial distributions (the mean of
        their action variances). Ignored with ``learn_policy_covariance``.
    :param n_training_states: training states ``x_ti`` per time step and condition, drawn from q_i's state
        marginal every iteration (default 5).
    :param trajopt_iterations: iLQG iterations of each E-step (default 3).
    :param policy_samples: states per time step for the sample-averaged policy terms (default 4; 0
        linearizes the policy at the mean).
    :param initial_action_std: with ``temperature=None``, the temperature is chosen so that the first
        condition's initial distribution has this median action standard deviation, as a fraction of half
        the control range; ``None`` (default): the env's declared one, else 0.1
        (:class:`~sb3_gps.algos.base.GuidedPolicySearch`).
    :param temperature: cost scale (``alpha_k * cost / temperature`` is the E-step's ``alpha_k l``);
        ``None`` chooses it as above.
    :param train_on_policy_states: also fit the policy at the states of its own latest rollouts, while they
        stay inside q_i's state marginal (default ``True``; see :mod:`sb3_gps.algos.matching`).
    :param clip_targets: clip the policy's targets to the control bounds (default ``False``).
    :param kwargs: the settings of :class:`~sb3_gps.algos.matching.DistributionMatchingGPS`
        (``marginals_with_motor_noise``, ``policy_states_quantile``) and the shared settings of
        :class:`~sb3_gps.algos.base.GuidedPolicySearch` (``n_conditions``,
        ``conditions``, ``horizon``, ``cost``, ``demonstrations``, ``policy_kwargs``, ``tensorboard_log``,
        ``verbose``, ``seed``, ...).
    :raises ValueError: on out-of-range settings.
    """

    trajectory_step_name: ClassVar[str] = "E-step"

    def __init__(
        self,
        policy: str | type[GaussianMlpPolicy],
        env: GymEnv | str | None,
        *,
        alpha_initial: float = 1.0,
        alpha_final: float = 0.1,
        anneal_iterations: int = 50,
        learn_policy_covariance: bool = False,
        policy_action_std: float | None = None,
        n_training_states: int = 5,
        trajopt_iterations: int = 3,
        policy_samples: int = 4,
        initial_action_std: float | None = None,
        temperature: float | None = None,
        train_on_policy_states: bool = True,
        clip_targets: bool = False,
        **kwargs: Any,
    ) -> None:
        if not (alpha_initial > 0.0 and alpha_final > 0.0 and math.isfinite(alpha_initial * alpha_final)):
            raise ValueError(f"alpha_initial and alpha_final must be positive, got {alpha_initial}, {alpha_final}")
        if anneal_iterations < 0:
            raise ValueError(f"anneal_iterations must be >= 0, got {anneal_iterations}")
        self.alpha_initial = float(alpha_initial)
        self.alpha_final = float(alpha_final)
        self.anneal_iterations = int(anneal_iterations)
        if policy_action_std is not None and not (policy_action_std > 0.0 and math.isfinite(policy_action_std)):
            raise ValueError(f"policy_action_std must be positive and finite, got {policy_action_std}")
        self.learn_policy_covariance = bool(learn_policy_covariance)
        self.policy_action_std = None if policy_action_std is None else float(policy_action_std)
        self.policy_covariance_fixed = False
        super().__init__(
            policy,
            env,
            n_training_states=n_training_states,
            trajopt_iterations=trajopt_iterations,
            policy_samples=policy_samples,
            initial_action_std=initial_action_std,
            temperature=temperature,
            train_on_policy_states=train_on_policy_states,
            clip_targets=clip_targets,
            **kwargs,
        )

    def alpha(self, k: int) -> float:
        """The cost multiplier ``alpha_k`` of E-step ``k`` (1-based; Algorithm 2 line 5).

        :param k: the iteration.
        :return: ``exp((K - k)/K log alpha_0 + k/K log alpha_K)`` for ``k < K``, else ``alpha_K``.
        """
        K = self.anneal_iterations
        if K == 0 or k >= K:
            return self.alpha_final
        f = max(k, 0) / K
        return float(math.exp((1.0 - f) * math.log(self.alpha_initial) + f * math.log(self.alpha_final)))

    # ------------------------------------------------------------------ hooks of DistributionMatchingGPS
    def _target_weights(self, i: int) -> Array:
        """The bound's ``Sigma_pi^{-1}`` at every step (uniform over time: the policy covariance is shared)."""
        P = np.linalg.inv(self.policy.action_covariance())
        return np.broadcast_to(P, (self.horizon,) + P.shape)

    def _update_policy_covariance(self) -> None:
        """Fixed after the initial fit (the thesis), or the bound's diagonal maximizer if learned."""
        if self.policy_covariance_fixed:
            return
        nu = self._dyn().nu
        if self.policy_action_std is not None and not self.learn_policy_covariance:
            self.policy.set_action_std(self.policy_action_std * self._half_control_range())
            self.policy_covariance_fixed = True
            return
        var = np.zeros(nu)
        count = 0
        for i, q in enumerate(self.controllers):
            n = self.training_states[i].shape[0]
            var += np.sum(np.diagonal(q.cov[: self.horizon], axis1=1, axis2=2), axis=0) * n
            count += n * self.horizon
            if self.learn_policy_covariance:
                obs, mu_q = self._policy_targets(i, self.training_states[i])
                var += np.sum((self.policy.mean_numpy(obs) - mu_q) ** 2, axis=0)
        self.policy.set_action_std(np.sqrt(var / count))
        self.policy_covariance_fixed = not self.learn_policy_covariance

    # ------------------------------------------------------------------ one iteration
    def _update_condition(self, i: int, x0: Array) -> ConditionUpdate:
        """The E-step: soft iLQG on ``alpha_k cost / temperature - log pi`` from q_i's mean, and the new q_i's
        state marginal through the same linearization."""
        dyn = self._dyn()
        cost = self._scaled_cost(self.alpha(self.iteration + 1))
        mean_fn, jac_fn = self._policy_fns()
        precision = np.broadcast_to(np.linalg.inv(self.policy.action_covariance()), (self.horizon, dyn.nu, dyn.nu))
        # -log pi(u | x) up to a constant, sample-averaged over the current marginals.
        neg_log_pi = PolicyKLPenalty(
            np.ones(self.horizon), precision, mean_fn, jac_fn, dyn.state_add, self._offsets(self.state_covs[i])
        )
        solver = ILQG(dyn, cost, self.ilqg_settings)
        res = solver.solve(x0, self.controllers[i].U_ref, extra_cost=neg_log_pi, max_iter=self.trajopt_iterations)
        new_q, state_cov = res.controller, None
        if new_q is not None and res.jacobians is not None:
            state_cov = self._state_marginal(new_q, *res.jacobians)
        return ConditionUpdate(new_q, state_cov, res, res.timing.fd)

    def _finish_iteration(self, kl: list[Array], updates: list[ConditionUpdate]) -> None:
        """Log this iteration's ``alpha_k``."""
        self.logger.record("gps/alpha", self.alpha(self.iteration + 1))
