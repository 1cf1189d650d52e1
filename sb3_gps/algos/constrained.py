"""Constrained guided policy search (thesis §5.4, Algorithms 3 and 4).

Each iteration, for every condition ``i``:

1. **Mean pass** (Algorithm 4 lines 1-10): iLQG on ``cost / temperature`` plus the policy penalty
   ``lambda_t / 2 |u_t - m_t(x_t)|^2_{A_t^{-1}}`` (:class:`~sb3_gps.trajopt.policy_kl.PolicyKLPenalty`),
   which reproduces eqs. 5.9-5.11, from the current mean, with line search.
2. **Covariance pass** (lines 11-21): re-linearize at the new mean and update ``K_t`` (eq. 5.13) and ``A_t``
   (the CARE of eq. 5.14) with :func:`~sb3_gps.trajopt.covariance_pass.covariance_pass`.

The policy terms ``m_t``, ``M_t`` are averaged over ``policy_samples`` states drawn from ``q_i(x_t)`` (the
approximation the thesis used, §5.4.1, instead of Appendix C's exact gradients). Then:

3. ``n_training_states`` training states ``x_ti`` per step are drawn from each ``q_i``'s Gaussian state marginals.
4. **Policy optimization** (§5.4.2): weighted least squares of the policy mean onto the targets
   ``U_t + K_t (x_ti ⊖ X_t)`` with weights ``lambda_t A_t^{-1}`` by L-BFGS; the state-independent diagonal
   policy covariance has the closed form ``sigma_j^2 = sum lambda_t / sum lambda_t (A_t^{-1})_jj`` (the
   minimizer of the covariance terms ``lambda_t/2 (tr(Sigma A_t^{-1}) - log|Sigma|)`` of the objective).
5. **Dual update** (eq. 5.8): ``lambda_t <- lambda_t + eta KL_t`` with ``KL_t`` the sample estimate of
   ``E_q(x_t) KL(pi(u | x_t) || q(u | x_t))``.

Departures from the thesis, each for a stated reason:

* ``lambda_t`` is capped at ``lambda_max`` (default 1e4): eq. 5.8 only ever increases ``lambda`` (the KL is
  non-negative), and an unbounded dual makes ``Q_uu + lambda A^{-1}`` ill-conditioned for no benefit once
  the policy matches.
* The dual step is scaled per time step by nothing but ``eta``; the thesis gives no value for ``eta``, the
  default 1 was chosen on Hopper.
* The training states, the optional training on the policy's own states, the input standardization and
  the automatic temperature are shared with variational GPS; see :mod:`sb3_gps.algos.matching`.
"""

from __future__ import annotations

import logging
import time
from typing import Any, ClassVar

import numpy as np
from stable_baselines3.common.type_aliases import GymEnv

from sb3_gps.algos.matching import ConditionUpdate, DistributionMatchingGPS
from sb3_gps.dynamics.base import Array
from sb3_gps.policies.gaussian_mlp import GaussianMlpPolicy
from sb3_gps.trajopt.controller import LinearGaussianController
from sb3_gps.trajopt.covariance_pass import covariance_pass
from sb3_gps.trajopt.ilqg import ILQG
from sb3_gps.trajopt.policy_kl import PolicyKLPenalty

logger = logging.getLogger(__name__)


class ConstrainedGPS(DistributionMatchingGPS):
    """Constrained guided policy search (Algorithms 3 and 4 of the thesis), as an SB3 algorithm.

    ``model = ConstrainedGPS("MlpPolicy", "Hopper-v5", n_conditions=4); model.learn(100_000)``.

    :param policy: ``"MlpPolicy"`` or a GaussianMlpPolicy class.
    :param env: a Gymnasium MuJoCo env or id (``None`` only when ``load`` builds the model).
    :param lambda_init: initial dual variables (default 1e-2: the first trajectory update is nearly
        unconstrained, and the first policy fit only needs the relative weights).
    :param dual_step_size: ``eta`` of eq. 5.8 (default 1).
    :param lambda_max: cap of the duals (default 1e4, see the module docstring).
    :param n_training_states: training states ``x_ti`` per time step and condition, drawn from q_i's state
        marginal every iteration (default 5).
    :param trajopt_iterations: iLQG iterations of the mean pass per GPS iteration (default 3: "a few
        iterations of the trajectory optimization algorithm").
    :param policy_samples: states per time step for the sample-averaged policy terms (default 4; 0
        linearizes the policy at the mean).
    :param covariance_sweeps: forward/backward sweeps of the covariance pass (default 2, as the thesis).
    :param covariance_inner_iterations: ``K``/``A`` iterations per step (default 5, as the thesis).
    :param initial_action_std: with ``temperature=None``, the temperature is chosen so that the first
        condition's initial distribution has this median action standard deviation, as a fraction of half
        the control range; ``None`` (default): the env's declared one, else 0.1
        (:class:`~sb3_gps.algos.base.GuidedPolicySearch`).
    :param temperature: cost scale (``cost / temperature``); ``None`` chooses it as above.
    :param train_on_policy_states: also fit the policy at the states of its own latest rollouts, while they
        stay inside q_i's state marginal, to q_i's feedback law there (default ``True``; see the module
        docstring).
    :param clip_targets: clip the policy's targets (and the KL's q means) to the control bounds, where the
        simulator clamps actions anyway (default ``False``: it did not help on Hopper-v5, and the Swimmer-v5
        result in the notes was obtained without it).
    :param kwargs: the settings of :class:`~sb3_gps.algos.matching.DistributionMatchingGPS`
        (``marginals_with_motor_noise``, ``policy_states_quantile``) and the shared settings of
        :class:`~sb3_gps.algos.base.GuidedPolicySearch` (``n_conditions``,
        ``conditions``, ``horizon``, ``cost``, ``demonstrations``, ``policy_kwargs``, ``tensorboard_log``,
        ``verbose``, ``seed``, ...).
    :raises ValueError: on out-of-range settings.
    """

    trajectory_step_name: ClassVar[str] = "mean pass"

    def __init__(
        self,
        policy: str | type[GaussianMlpPolicy],
        env: GymEnv | str | None,
        *,
        lambda_init: float = 1e-2,
        dual_step_size: float = 1.0,
        lambda_max: float = 1e4,
        n_training_states: int = 5,
        trajopt_iterations: int = 3,
        policy_samples: int = 4,
        covariance_sweeps: int = 2,
        covariance_inner_iterations: int = 5,
        initial_action_std: float | None = None,
        temperature: float | None = None,
        train_on_policy_states: bool = True,
        clip_targets: bool = False,
        **kwargs: Any,
    ) -> None:
        if lambda_init <= 0.0 or dual_step_size < 0.0 or lambda_max < lambda_init:
            raise ValueError(
                f"need lambda_init > 0, dual_step_size >= 0 and lambda_max >= lambda_init; got {lambda_init}, "
                f"{dual_step_size}, {lambda_max}"
            )
        if covariance_sweeps < 1 or covariance_inner_iterations < 1:
            raise ValueError("covariance_sweeps and covariance_inner_iterations must be >= 1")
        self.lambda_init = float(lambda_init)
        self.dual_step_size = float(dual_step_size)
        self.lambda_max = float(lambda_max)
        self.covariance_sweeps = int(covariance_sweeps)
        self.covariance_inner_iterations = int(covariance_inner_iterations)
        self.duals: list[Array] = []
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

    # ------------------------------------------------------------------ hooks of DistributionMatchingGPS
    def _init_algorithm_state(self) -> None:
        self.duals = [np.full(self.horizon, self.lambda_init) for _ in self.controllers]

    def _target_weights(self, i: int) -> Array:
        """§5.4.2: ``lambda_t A_t^{-1}``."""
        return self.duals[i][:, None, None] * np.linalg.inv(self.controllers[i].cov)

    def _update_policy_covariance(self) -> None:
        """The closed-form diagonal ``sigma_j^2 = sum lambda_t / sum lambda_t (A_t^{-1})_jj`` over all conditions."""
        lam_sum, prec_sum = 0.0, np.zeros(self._dyn().nu)
        for q, lam in zip(self.controllers, self.duals, strict=True):
            lam_sum += float(np.sum(lam))
            prec_sum += np.einsum("t,tjj->j", lam, np.linalg.inv(q.cov))
        self.policy.set_action_std(np.sqrt(lam_sum / prec_sum))

    # ------------------------------------------------------------------ one iteration
    def _update_condition(self, i: int, x0: Array) -> ConditionUpdate:
        """Algorithm 4: the mean pass (iLQG with the policy penalty), then the covariance pass at the new mean."""
        dyn = self._dyn()
        cost = self._scaled_cost()
        mean_fn, jac_fn = self._policy_fns()
        q, lam = self.controllers[i], self.duals[i]
        precision = np.linalg.inv(q.cov)
        penalty = PolicyKLPenalty(lam, precision, mean_fn, jac_fn, dyn.state_add, self._offsets(self.state_covs[i]))
        solver = ILQG(dyn, cost, self.ilqg_settings)
        res = solver.solve(x0, q.U_ref, extra_cost=penalty, max_iter=self.trajopt_iterations, compute_controller=False)
        t_fd = time.perf_counter()
        Ad, Bd, derivs = solver.expand(res.X, res.U, cost)
        fd_seconds = res.timing.fd + time.perf_counter() - t_fd
        m, Mj = penalty.linearization(res.X)
        new_q, state_cov, regularized = None, None, 0
        try:
            cp = covariance_pass(
                Ad,
                Bd,
                derivs,
                res.U - m,
                Mj,
                self.policy.action_covariance(),
                lam,
                q.K,
                q.cov,
                np.zeros((dyn.ndx, dyn.ndx)),
                sweeps=self.covariance_sweeps,
                inner_iterations=self.covariance_inner_iterations,
                dynamics_cov=self._motor_noise_cov(Bd),
            )
            regularized = cp.regularized_steps
            state_cov = cp.state_cov
            if all(np.all(np.isfinite(a)) for a in (res.X, res.U, cp.K, cp.cov, cp.state_cov)):
                new_q = LinearGaussianController.from_covariance(
                    res.X, res.U, cp.K, None, cp.cov, dyn.state_diff, dyn.control_bounds
                )
        except (ValueError, np.linalg.LinAlgError) as err:
            # A failed factorization is numerical trouble of this condition's update, not of the run:
            # _accept_distribution keeps the old q_i and logs the rejection.
            logger.debug("condition %d: covariance pass failed (%s)", i, err)
        return ConditionUpdate(new_q, state_cov, res, fd_seconds, regularized)

    def _finish_iteration(self, kl: list[Array], updates: list[ConditionUpdate]) -> None:
        """The dual step of eq. 5.8 (``KL_t`` is the policy KL over the new training states), then its logs."""
        for i, k in enumerate(kl):
            self.duals[i] = np.clip(self.duals[i] + self.dual_step_size * k, 0.0, self.lambda_max)
        rec = self.logger.record
        lam = np.concatenate(self.duals)
        rec("gps/lambda_mean", float(np.mean(lam)))
        rec("gps/lambda_min", float(np.min(lam)))
        rec("gps/lambda_max", float(np.max(lam)))
        rec("gps/qa_regularized_steps", sum(u.regularized_steps for u in updates))

    # ------------------------------------------------------------------ persistence
    def _save_state(self) -> None:
        super()._save_state()
        for i, lam in enumerate(self.duals):
            self._put("lambda", i, lam)

    def _restore_state(self) -> None:
        super()._restore_state()
        self.duals = [self._get("lambda", i) for i in range(len(self.conditions))]

    def _excluded_save_params(self) -> list[str]:
        """The duals travel in :attr:`gps_state` (tensors), not in the pickle."""
        return [*super()._excluded_save_params(), "duals"]
