"""Constrained guided policy search (thesis §5.4, Algorithms 3 and 4).

Each iteration, for every condition ``i``:

1. **Mean pass** (Algorithm 4 lines 1-10): iLQG on ``cost / temperature`` plus the policy penalty
   ``lambda_t / 2 |u_t - m_t(x_t)|^2_{A_t^{-1}}`` (:class:`~sb3_gps.trajopt.constrained.PolicyKLPenalty`),
   which reproduces eqs. 5.9-5.11, from the current mean, with line search.
2. **Covariance pass** (lines 11-21): re-linearize at the new mean and update ``K_t`` (eq. 5.13) and ``A_t``
   (the CARE of eq. 5.14) with :func:`~sb3_gps.trajopt.constrained.covariance_pass`.

The policy terms ``m_t``, ``M_t`` are averaged over ``policy_samples`` states drawn from ``q_i(x_t)`` (the
approximation the thesis used, §5.4.1, instead of Appendix C's exact gradients). Then:

3. ``n_samples`` rollouts of each ``q_i`` on the true dynamics give the training states ``x_ti``.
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
* The policy is also fitted at the states of its own latest deterministic rollouts, as long as they stay
  inside q_i's state marginal (99.9 % Mahalanobis region of ``S_t``), with q_i's conditional mean as the
  target (``train_on_policy_states``). The thesis trains on samples of q only; on Hopper-v5 that policy
  drifts off the gait: small fitting errors compound in its own rollouts, at states q's samples never
  cover. The extra points are where the policy actually goes, labelled by the same local feedback law.
* Policy inputs are standardized with the first samples' observation mean and std (a fixed affine layer in
  the policy), which the thesis does not mention; L-BFGS on raw MuJoCo observations converges poorly.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
from scipy.stats import chi2

from sb3_gps.algos.base import GuidedPolicySearch, IterationTimes
from sb3_gps.costs.base import Cost, ScaledCost
from sb3_gps.dynamics.base import Array
from sb3_gps.trajopt.constrained import PolicyKLPenalty, covariance_pass, gaussian_kl
from sb3_gps.trajopt.controller import LinearGaussianController
from sb3_gps.trajopt.ilqg import ILQG

logger = logging.getLogger(__name__)


def _psd_sqrt(S: Array) -> Array:
    """Symmetric square roots of PSD matrices ``[..., n, n]`` (robust to tiny negative eigenvalues)."""
    w, V = np.linalg.eigh(0.5 * (S + np.swapaxes(S, -1, -2)))
    return (V * np.sqrt(np.maximum(w, 0.0))[..., None, :]) @ np.swapaxes(V, -1, -2)


class ConstrainedGPS(GuidedPolicySearch):
    """Constrained guided policy search (Algorithms 3 and 4 of the thesis), as an SB3 algorithm.

    ``model = ConstrainedGPS("MlpPolicy", "Hopper-v5", n_conditions=4); model.learn(100_000)``.

    :param policy: ``"MlpPolicy"`` or a GaussianMlpPolicy class.
    :param env: a Gymnasium MuJoCo env or id.
    :param lambda_init: initial dual variables (default 1e-2: the first trajectory update is nearly
        unconstrained, and the first policy fit only needs the relative weights).
    :param dual_step_size: ``eta`` of eq. 5.8 (default 1).
    :param lambda_max: cap of the duals (default 1e4, see the module docstring).
    :param trajopt_iterations: iLQG iterations of the mean pass per GPS iteration (default 3: "a few
        iterations of the trajectory optimization algorithm").
    :param policy_samples: states per time step for the sample-averaged policy terms (default 4; 0
        linearizes the policy at the mean).
    :param covariance_sweeps: forward/backward sweeps of the covariance pass (default 2, as the thesis).
    :param covariance_inner_iterations: ``K``/``A`` iterations per step (default 5, as the thesis).
    :param initial_action_std: with ``temperature=None``, the temperature is chosen so that the first
        condition's initial distribution has this median action standard deviation, as a fraction of half
        the control range (default 0.1).
    :param temperature: cost scale (``cost / temperature``); ``None`` chooses it as above.
    :param train_on_policy_states: also fit the policy at the states of its own latest rollouts, while they
        stay inside q_i's state marginal, to q_i's feedback law there (default ``True``; see the module
        docstring).
    :param clip_targets: clip the policy's targets (and the KL's q means) to the control bounds, where the
        simulator clamps actions anyway (default ``False``: it did not help on Hopper-v5, and the Swimmer-v5
        result in the notes was obtained without it).
    :param kwargs: the shared settings of :class:`~sb3_gps.algos.base.GuidedPolicySearch` (``n_conditions``,
        ``conditions``, ``horizon``, ``cost``, ``demonstrations``, ``n_samples``, ``policy_kwargs``,
        ``tensorboard_log``, ``verbose``, ``seed``, ...).
    :raises ValueError: on out-of-range settings.
    """

    def __init__(
        self,
        policy: Any,
        env: Any,
        *,
        lambda_init: float = 1e-2,
        dual_step_size: float = 1.0,
        lambda_max: float = 1e4,
        trajopt_iterations: int = 3,
        policy_samples: int = 4,
        covariance_sweeps: int = 2,
        covariance_inner_iterations: int = 5,
        initial_action_std: float = 0.1,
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
        if trajopt_iterations < 1 or policy_samples < 0 or covariance_sweeps < 1 or covariance_inner_iterations < 1:
            raise ValueError("trajopt_iterations, covariance_sweeps and covariance_inner_iterations must be >= 1")
        if not 0.0 < initial_action_std:
            raise ValueError(f"initial_action_std must be positive, got {initial_action_std}")
        self.lambda_init = float(lambda_init)
        self.dual_step_size = float(dual_step_size)
        self.lambda_max = float(lambda_max)
        self.trajopt_iterations = int(trajopt_iterations)
        self.policy_samples = int(policy_samples)
        self.covariance_sweeps = int(covariance_sweeps)
        self.covariance_inner_iterations = int(covariance_inner_iterations)
        self.initial_action_std = float(initial_action_std)
        self.auto_temperature = temperature is None
        self.duals: list[Array] = []
        self.state_covs: list[Array] = []
        self.samples: list[Array] = []
        self.policy_states: list[Array] = []
        self.train_on_policy_states = bool(train_on_policy_states)
        self.clip_targets = bool(clip_targets)
        super().__init__(policy, env, temperature=1.0 if temperature is None else temperature, **kwargs)

    @property
    def steps_per_iteration(self) -> int:
        """Sample env steps one iteration adds to ``num_timesteps``: a policy rollout and a rollout of q_i per
        condition (the training states are drawn from q_i's Gaussian marginals, which costs no env steps)."""
        return 2 * len(self.conditions) * self.horizon

    # ------------------------------------------------------------------ helpers
    def _scaled_cost(self) -> Cost:
        # ScaledCost, not ``cost * factor``: the Cost protocol promises no arithmetic.
        return ScaledCost(self._cost(), 1.0 / self.temperature)

    def _policy_fns(self) -> tuple[Any, Any]:
        dyn = self._dyn()
        pol = self.policy

        def mean(X: Array) -> Array:
            return pol.mean_numpy(dyn.obs(X))

        def mean_and_jacobian(X: Array) -> tuple[Array, Array]:
            return pol.mean_and_state_jacobian(dyn, X)

        return mean, mean_and_jacobian

    def _offsets(self, S: Array) -> Array | None:
        """Zero-mean tangent samples ``[T, M, ndx]`` from ``N(0, S_t)`` for the sample-averaged policy terms."""
        if self.policy_samples == 0:
            return None
        T = self.horizon
        z = self.rng.standard_normal((T, self.policy_samples, S.shape[-1]))
        if self.policy_samples > 1:
            z -= z.mean(axis=1, keepdims=True)
        return np.einsum("tij,tmj->tmi", _psd_sqrt(S[:T]), z)

    def _marginal_states(self, i: int) -> Array:
        """``n_samples`` training states per step from q_i's Gaussian state marginals: ``[N, T, nx]``.

        §5.4.2 trains on ``x_ti ~ q(x_t)``. These are drawn from the Laplace marginals ``N(X_t, S_t)``
        rather than by rolling ``q_i`` out on the simulator: on contact-rich gaits even 0.5 % action noise
        makes a 500-step rollout of the linear-Gaussian controller fall (Hopper: 4 of 10), and a fallen
        sample's targets ``U_t + K_t dx`` are meaningless extrapolations of the local feedback.
        """
        dyn, q, T = self._dyn(), self.controllers[i], self.horizon
        z = self.rng.standard_normal((self.n_samples, T, dyn.ndx))
        dx = np.einsum("tij,ntj->nti", _psd_sqrt(self.state_covs[i][:T]), z)
        return np.asarray(dyn.state_add(np.broadcast_to(q.X_ref[:T], dx.shape[:2] + (dyn.nx,)), dx))

    def _steps_inside_marginal(self, i: int, X: Array) -> int:
        """How many leading steps of a policy rollout ``X[T + 1, nx]`` stay inside q_i's state marginal.

        Inside means a squared Mahalanobis distance under ``S_t`` (plus a small floor) within the 99.9 %
        chi-square quantile; the rollout is cut at the first step outside, where q_i's linear feedback stops
        being a meaningful target.
        """
        dyn, q, T = self._dyn(), self.controllers[i], self.horizon
        if not np.all(np.isfinite(X[:T])):
            finite = np.all(np.isfinite(X[:T]), axis=1)
            T = int(np.argmin(finite)) if not finite.all() else T
        dx = dyn.state_diff(q.X_ref[:T], X[:T])
        S = self.state_covs[i][:T] + 1e-8 * np.eye(dyn.ndx)
        m2 = np.einsum("ti,ti->t", dx, np.linalg.solve(S, dx[..., None])[..., 0])
        outside = np.flatnonzero(m2 > chi2.ppf(0.999, dyn.ndx))
        return int(outside[0]) if outside.size else T

    def _policy_targets(self, i: int, Xs: Array, steps: int | None = None) -> tuple[Array, Array]:
        """Observations ``[N*T, nobs]`` and q_i's conditional means ``[N*T, nu]`` at states ``Xs[N, T, nx]``.

        ``steps`` (default ``horizon``) says how many leading steps ``Xs`` covers.
        """
        dyn, q = self._dyn(), self.controllers[i]
        T = self.horizon if steps is None else int(steps)
        Xs = Xs[:, :T]
        dx = dyn.state_diff(np.broadcast_to(q.X_ref[:T], Xs.shape), Xs)
        mu_q = q.U_ref[None, :T] + q.k[None, :T] + np.einsum("tij,ntj->nti", q.K[:T], dx)
        if self.clip_targets and dyn.control_bounds is not None:
            # The simulator clamps every action to ctrlrange; fitting the unclamped feedback extrapolation
            # (|K dx| reaches several times the range) spends the policy's capacity on actions never applied.
            mu_q = np.clip(mu_q, dyn.control_bounds[0], dyn.control_bounds[1])
        obs = dyn.obs(Xs.reshape(-1, dyn.nx))
        return obs, mu_q.reshape(-1, dyn.nu)

    # ------------------------------------------------------------------ initialization
    def _initialize(self) -> None:
        dyn, T = self._dyn(), self.horizon
        t0 = time.perf_counter()
        controllers = self._initial_controllers()
        if self.auto_temperature:
            lo, hi = dyn.control_bounds if dyn.control_bounds is not None else (-np.ones(dyn.nu), np.ones(dyn.nu))
            half_range = 0.5 * np.where(np.isfinite(hi - lo), hi - lo, 2.0)
            std = np.sqrt(np.diagonal(controllers[0].cov, axis1=1, axis2=2)) / half_range
            self.temperature = float((self.initial_action_std / np.median(std)) ** 2) * self.temperature
            scale = np.sqrt(self.temperature)
            controllers = [
                LinearGaussianController(c.X_ref, c.U_ref, c.K, c.k, c.chol * scale, dyn.state_diff, dyn.control_bounds)
                for c in controllers
            ]
            logger.info(
                "ConstrainedGPS: temperature %.3g (median initial action std %.3g of half range)",
                self.temperature,
                self.initial_action_std,
            )
        self.controllers = [self._recenter(c) for c in controllers]
        self.duals = [np.full(T, self.lambda_init) for _ in self.controllers]
        cost = self._scaled_cost()
        solver = ILQG(dyn, cost)
        self.state_covs = []
        for q in self.controllers:
            Ad, Bd, _ = solver.expand(q.X_ref, q.U_ref, cost)
            m = q.marginals(Ad, Bd, np.zeros(dyn.ndx), np.zeros((dyn.ndx, dyn.ndx)))
            self.state_covs.append(m.dx_cov)
        t1 = time.perf_counter()
        self.samples = [self._marginal_states(i) for i in range(len(self.controllers))]
        self._set_input_normalization(np.concatenate(self.samples))
        self._policy_step()
        self.logger.record("time/initial_trajectories_s", t1 - t0)
        self.logger.record("gps/temperature", self.temperature)
        costs = [float(self.trajectory_costs(q.X_ref, q.U_ref)) for q in self.controllers]
        self.logger.record("gps/initial_trajectory_cost", float(np.mean(costs)))

    # ------------------------------------------------------------------ one iteration
    def _train_iteration(self) -> IterationTimes:
        dyn = self._dyn()
        times = IterationTimes()
        cost = self._scaled_cost()
        mean_fn, jac_fn = self._policy_fns()
        Sig_pi = self.policy.action_covariance()
        rejected = 0
        regularized = 0
        for i, x0 in enumerate(self.conditions):
            t0 = time.perf_counter()
            q, lam = self.controllers[i], self.duals[i]
            precision = np.linalg.inv(q.cov)
            penalty = PolicyKLPenalty(lam, precision, mean_fn, jac_fn, dyn.state_add, self._offsets(self.state_covs[i]))
            solver = ILQG(dyn, cost)
            res = solver.solve(
                x0, q.U_ref, extra_cost=penalty, max_iter=self.trajopt_iterations, compute_controller=False
            )
            times.fd += res.timing.fd
            t_fd = time.perf_counter()
            Ad, Bd, derivs = solver.expand(res.X, res.U, cost)
            times.fd += time.perf_counter() - t_fd
            m, Mj = penalty.linearization(res.X)
            cp = covariance_pass(
                Ad,
                Bd,
                derivs,
                res.U - m,
                Mj,
                Sig_pi,
                lam,
                q.K,
                q.cov,
                np.zeros((dyn.ndx, dyn.ndx)),
                sweeps=self.covariance_sweeps,
                inner_iterations=self.covariance_inner_iterations,
            )
            regularized += cp.regularized_steps
            finite = all(np.all(np.isfinite(a)) for a in (res.X, res.U, cp.K, cp.cov, cp.state_cov))
            try:
                new_q = (
                    LinearGaussianController.from_covariance(
                        res.X, res.U, cp.K, None, cp.cov, dyn.state_diff, dyn.control_bounds
                    )
                    if finite
                    else None
                )
            except ValueError:
                new_q = None
            if new_q is None:
                rejected += 1
                logger.warning("ConstrainedGPS: condition %d's trajectory update is not finite/PD; kept the old one", i)
            else:
                self.controllers[i] = new_q
                self.state_covs[i] = cp.state_cov
            times.trajopt += time.perf_counter() - t0
            logger.debug(
                "condition %d: mean pass %d iterations (%s), cost %.4g, %.2fs total",
                i, len(res.iterations), res.message, res.cost, time.perf_counter() - t0,
            )
        t0 = time.perf_counter()
        bad = []
        for i in range(len(self.controllers)):
            states = self._marginal_states(i)
            bad.append(not np.all(np.isfinite(states)))
            if bad[-1]:
                logger.warning("ConstrainedGPS: non-finite training states for condition %d; reusing the last", i)
            else:
                self.samples[i] = states
        # One real rollout of each q_i, for the guiding-sample cost in the logs.
        guiding = [self._sample(q, x0, 1) for q, x0 in zip(self.controllers, self.conditions, strict=True)]
        times.sampling = time.perf_counter() - t0
        t0 = time.perf_counter()
        fit = self._policy_step()
        times.policy_fit = time.perf_counter() - t0
        kl = self._dual_step()
        t0 = time.perf_counter()
        Xp, Up = self._policy_rollouts(deterministic=True)
        self.policy_states = [Xp[i] for i in range(Xp.shape[0])]
        times.sampling += time.perf_counter() - t0
        self._log_iteration(kl, fit, rejected + sum(bad), regularized, Xp, Up, guiding)
        return times

    def _policy_step(self) -> tuple[float, float, bool]:
        """§5.4.2: weighted least squares on the mean, closed-form diagonal covariance."""
        obs, targets, weights = [], [], []
        lam_sum, prec_sum = 0.0, np.zeros(self._dyn().nu)
        for i, X in enumerate(self.samples):
            o, a = self._policy_targets(i, X)
            q, lam = self.controllers[i], self.duals[i]
            P = np.linalg.inv(q.cov)
            W = lam[:, None, None] * P  # [T, nu, nu]
            n = X.shape[0]
            obs.append(o)
            targets.append(a)
            weights.append(np.broadcast_to(W[None], (n,) + W.shape).reshape(-1, *W.shape[1:]))
            lam_sum += float(np.sum(lam))
            prec_sum += np.einsum("t,tjj->j", lam, P)
            if self.train_on_policy_states and self.policy_states:
                t_in = self._steps_inside_marginal(i, self.policy_states[i])
                if t_in > 0:
                    o_p, a_p = self._policy_targets(i, self.policy_states[i][None, :t_in], steps=t_in)
                    obs.append(o_p)
                    targets.append(a_p)
                    weights.append(W[:t_in])
        Wall = np.concatenate(weights)
        # Scaling the weights does not move the minimizer; normalizing keeps L-BFGS' tolerances meaningful
        # as the duals grow.
        Wall = Wall / np.mean(np.trace(Wall, axis1=1, axis2=2))
        fit = self._fit_policy_mean(np.concatenate(obs), np.concatenate(targets), Wall)
        self.policy.set_action_std(np.sqrt(lam_sum / prec_sum))
        return fit

    def _constraint_kl(self) -> list[Array]:
        """``KL_t`` of eq. 5.8 per condition: mean over the samples of KL(pi(u|x) || q(u|x))."""
        dyn, T = self._dyn(), self.horizon
        Sig = self.policy.action_covariance()
        out = []
        for i, X in enumerate(self.samples):
            obs, mu_q = self._policy_targets(i, X)
            n = X.shape[0]
            mu_pi = self.policy.mean_numpy(obs).reshape(n, T, dyn.nu)
            kl = gaussian_kl(mu_pi, Sig, mu_q.reshape(n, T, dyn.nu), self.controllers[i].cov[None])
            out.append(kl.mean(axis=0))
        return out

    def _dual_step(self) -> list[Array]:
        kl = self._constraint_kl()
        for i, k in enumerate(kl):
            self.duals[i] = np.clip(self.duals[i] + self.dual_step_size * k, 0.0, self.lambda_max)
        return kl

    def _log_iteration(
        self,
        kl: list[Array],
        fit: tuple[float, float, bool],
        rejected: int,
        regularized: int,
        Xp: Array,
        Up: Array,
        guiding: list[tuple[Array, Array]],
    ) -> None:
        rec = self.logger.record
        traj_costs = [float(self.trajectory_costs(q.X_ref, q.U_ref)) for q in self.controllers]
        sample_costs = np.concatenate([self.trajectory_costs(X, U) for X, U in guiding])
        policy_costs = self.trajectory_costs(Xp, Up)
        lam = np.concatenate(self.duals)
        klc = np.concatenate(kl)
        rec("gps/trajectory_cost", float(np.mean(traj_costs)))
        rec("gps/sample_cost", float(np.mean(sample_costs)))
        rec("gps/policy_cost", float(np.mean(policy_costs)))
        rec("gps/policy_cost_max", float(np.max(policy_costs)))
        rec("gps/kl_mean", float(np.mean(klc)))
        rec("gps/kl_max", float(np.max(klc)))
        rec("gps/lambda_mean", float(np.mean(lam)))
        rec("gps/lambda_min", float(np.min(lam)))
        rec("gps/lambda_max", float(np.max(lam)))
        rec("gps/policy_std_mean", float(np.mean(self.policy.action_std())))
        rec("gps/policy_fit_loss", fit[1])
        rec("gps/policy_fit_accepted", int(fit[2]))
        rec("gps/rejected_updates", rejected)
        rec("gps/qa_regularized_steps", regularized)
        if self._dyn().simulated_steps:
            rec(
                "gps/policy_forward_velocity",
                float(np.mean((Xp[:, -1, 0] - Xp[:, 0, 0]) / (self.horizon * self._dyn().dt))),
            )

    # ------------------------------------------------------------------ persistence
    def _save_state(self) -> None:
        for i, q in enumerate(self.controllers):
            self._controller_to_store(i, q)
            self._put("lambda", i, self.duals[i])
            self._put("S", i, self.state_covs[i])
            self._put("samples", i, self.samples[i])
            if self.policy_states:
                self._put("policy_states", i, self.policy_states[i])

    def _restore_state(self) -> None:
        n = len(self.conditions)
        self.controllers = [self._controller_from_store(i) for i in range(n)]
        self.duals = [self._get("lambda", i) for i in range(n)]
        self.state_covs = [self._get("S", i) for i in range(n)]
        self.samples = [self._get("samples", i) for i in range(n)]
        has_policy_states = "c0_policy_states" in self.gps_state
        self.policy_states = [self._get("policy_states", i) for i in range(n)] if has_policy_states else []

    def _excluded_save_params(self) -> list[str]:
        """The duals, covariances and samples travel in :attr:`gps_state` (tensors), not in the pickle."""
        return [*super()._excluded_save_params(), "duals", "state_covs", "samples", "policy_states"]
