"""Machinery of the GPS algorithms whose policy step matches Gaussian trajectory distributions (§5.3, §5.4).

Variational GPS (Algorithm 2) and constrained GPS (Algorithm 3) share one structure:

* one linear-Gaussian trajectory distribution ``q_i(u_t | x_t) = N(U_t + K_t (x_t ⊖ X_t), A_t)`` per condition,
  with its Laplace state marginals ``q_i(x_t) = N(X_t, S_t)``;
* a trajectory step that optimizes each ``q_i`` against the cost plus a policy term, with the policy's
  mean and Jacobian averaged over states drawn from ``q_i(x_t)`` (the sample-averaged policy terms both
  sections describe);
* a policy step that fits the policy mean, by weighted least squares, to ``q_i``'s conditional means at
  training states ``x_ti ~ q_i(x_t)``; only the weights and the covariance update differ.

:class:`DistributionMatchingGPS` owns these pieces and the iteration that runs them; subclasses supply one
condition's trajectory step (:meth:`DistributionMatchingGPS._update_condition`), what follows the policy
step (:meth:`DistributionMatchingGPS._finish_iteration`: the dual step, the algorithm's own logs), the
per-step weights of the fit (:meth:`DistributionMatchingGPS._target_weights`) and the policy covariance
update (:meth:`DistributionMatchingGPS._update_policy_covariance`).

Departures from the thesis shared by both algorithms, each for a stated reason:

* The training states are drawn from the Laplace marginals ``N(X_t, S_t)`` rather than by rolling ``q_i``
  out on the simulator (:meth:`DistributionMatchingGPS._marginal_states`).
* With ``train_on_policy_states``, the policy is also fitted at the states of its own latest deterministic
  rollouts while they stay inside ``q_i``'s state marginal (by default its 99.9 % Mahalanobis region of
  ``S_t``; ``policy_states_quantile=None`` uses every finite step, as DAgger would), with ``q_i``'s conditional
  mean as the target. The thesis trains on samples of q only; on Hopper-v5 that policy drifts off the gait, at
  states q's samples never cover.
* Policy inputs are standardized with the first samples' observation mean and std (a fixed affine layer in
  the policy), which the thesis does not mention; L-BFGS on raw MuJoCo observations converges poorly.
* With ``temperature=None`` the cost scale is chosen so that the initial distributions have a given
  action spread (``initial_action_std``); the thesis leaves the scale of the locomotion costs to the user.
"""

from __future__ import annotations

import logging
import math
import time
from abc import abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from scipy.stats import chi2
from stable_baselines3.common.type_aliases import GymEnv

from sb3_gps.algos.base import GuidedPolicySearch, IterationTimes
from sb3_gps.dynamics.base import Array
from sb3_gps.evaluation import mean_forward_velocity
from sb3_gps.policies.gaussian_mlp import GaussianMlpPolicy
from sb3_gps.trajopt.controller import LinearGaussianController
from sb3_gps.trajopt.ilqg import ILQG, ILQGResult
from sb3_gps.trajopt.policy_kl import gaussian_kl

logger = logging.getLogger(__name__)


@dataclass
class PolicyPhase:
    """What :meth:`DistributionMatchingGPS._sample_and_fit` did, for the iteration's logs.

    :param fit: ``(initial loss, final loss, accepted)`` of the policy fit.
    :param bad_conditions: conditions whose new training states were not finite (old ones kept).
    :param guiding: one rollout ``(X, U)`` of each ``q_i``.
    :param X: deterministic policy rollouts from the conditions ``[C, T + 1, nx]``.
    :param U: their actions ``[C, T, nu]``.
    """

    fit: tuple[float, float, bool]
    bad_conditions: int
    guiding: list[tuple[Array, Array]]
    X: Array
    U: Array


@dataclass
class ConditionUpdate:
    """What one condition's trajectory step (:meth:`DistributionMatchingGPS._update_condition`) produced.

    :param controller: the new ``q_i``, or ``None`` if the step failed.
    :param state_cov: its state marginal covariances ``S_t`` ``[T + 1, ndx, ndx]``, or ``None``.
    :param solve: the step's iLQG run (for the debug log: iterations, message, objective).
    :param fd_seconds: the step's finite-difference time, the solve's included.
    :param regularized_steps: time steps at which the step regularized a matrix to keep it positive definite.
    """

    controller: LinearGaussianController | None
    state_cov: Array | None
    solve: ILQGResult
    fd_seconds: float
    regularized_steps: int = 0


def psd_sqrt(S: Array) -> Array:
    """Symmetric square roots of PSD matrices ``[..., n, n]`` (robust to tiny negative eigenvalues)."""
    w, V = np.linalg.eigh(0.5 * (S + np.swapaxes(S, -1, -2)))
    return (V * np.sqrt(np.maximum(w, 0.0))[..., None, :]) @ np.swapaxes(V, -1, -2)


class DistributionMatchingGPS(GuidedPolicySearch):
    """Base of :class:`~sb3_gps.algos.variational.VariationalGPS` and
    :class:`~sb3_gps.algos.constrained.ConstrainedGPS` (see the module docstring).

    :param policy: ``"MlpPolicy"`` or a GaussianMlpPolicy class.
    :param env: a Gymnasium MuJoCo env or id (``None`` only when ``load`` builds the model).
    :param n_training_states: training states ``x_ti`` per time step and condition, drawn from q_i's state
        marginal every iteration (default 5; they cost no env steps).
    :param trajopt_iterations: iLQG iterations of the trajectory step per GPS iteration (default 3: "a few
        iterations of the trajectory optimization algorithm").
    :param policy_samples: states per time step for the sample-averaged policy terms (default 4; 0
        linearizes the policy at the mean).
    :param train_on_policy_states: also fit the policy at the states of its own latest rollouts, while they
        stay inside q_i's state marginal, to q_i's feedback law there (default ``True``).
    :param clip_targets: clip the policy's targets (and the KL's q means) to the control bounds, where the
        simulator clamps actions anyway (default ``False``).
    :param marginals_with_motor_noise: on an env with motor noise (the thesis models), propagate q_i's state
        marginals with the thesis' dynamics noise ``F_t = B_t diag(sigma_m^2) B_t^T`` (§5.3.2), so that the
        training states spread as the noisy rollouts do (default ``False``: the marginals of q_i's own action
        noise, which the thesis swimmer's ConstrainedGPS results were measured with; see
        :meth:`_motor_noise_cov`). No effect on an env without motor noise.
    :param policy_states_quantile: with ``train_on_policy_states``, the chi-square quantile of q_i's state
        marginal inside which the policy's own states are trained on (default 0.999): the rollout is cut at its
        first step outside. ``None`` trains at every finite step of the rollout, with q_i's feedback law as
        the target however far the state is from q_i's mean: on the thesis swimmer a 5-unit policy leaves the
        marginal at step 1 and is otherwise never trained where it goes
        (``benchmarks/results/bench/fig5.5/README.md``).
    :param kwargs: the shared settings of :class:`~sb3_gps.algos.base.GuidedPolicySearch` (``temperature``,
        ``initial_action_std``, ...).
    :raises ValueError: on out-of-range settings.
    :raises TypeError: for ``n_samples``, which these algorithms do not have (see ``n_training_states``).
    """

    renamed_since_v010: ClassVar[dict[str, str]] = {"n_samples": "n_training_states", "samples": "training_states"}
    trajectory_step_name: ClassVar[str] = "trajectory step"
    """What the per-condition debug log calls :meth:`_update_condition`."""

    def __init__(
        self,
        policy: str | type[GaussianMlpPolicy],
        env: GymEnv | str | None,
        *,
        n_training_states: int = 5,
        trajopt_iterations: int = 3,
        policy_samples: int = 4,
        train_on_policy_states: bool = True,
        clip_targets: bool = False,
        marginals_with_motor_noise: bool = False,
        policy_states_quantile: float | None = 0.999,
        **kwargs: Any,
    ) -> None:
        if "n_samples" in kwargs:
            # 0.1.0 called the training states n_samples, a name that means trajectory samples in ISGPS.
            raise TypeError(
                f"{type(self).__name__} has no n_samples: its training states per step are n_training_states"
            )
        if n_training_states < 1:
            raise ValueError(f"n_training_states must be >= 1, got {n_training_states}")
        if trajopt_iterations < 1 or policy_samples < 0:
            raise ValueError(
                f"need trajopt_iterations >= 1 and policy_samples >= 0, got {trajopt_iterations}, {policy_samples}"
            )
        if policy_states_quantile is not None and not 0.0 < policy_states_quantile < 1.0:
            raise ValueError(f"policy_states_quantile must be in (0, 1) or None, got {policy_states_quantile}")
        self.n_training_states = int(n_training_states)
        self.trajopt_iterations = int(trajopt_iterations)
        self.policy_samples = int(policy_samples)
        self.state_covs: list[Array] = []
        self.training_states: list[Array] = []
        self.policy_states: list[Array] = []
        self.train_on_policy_states = bool(train_on_policy_states)
        self.clip_targets = bool(clip_targets)
        self.marginals_with_motor_noise = bool(marginals_with_motor_noise)
        self.policy_states_quantile = None if policy_states_quantile is None else float(policy_states_quantile)
        super().__init__(policy, env, **kwargs)

    @property
    def steps_per_iteration(self) -> int:
        """Sample env steps one iteration adds to ``num_timesteps``: a policy rollout and a rollout of q_i per
        condition (the training states are drawn from q_i's Gaussian marginals, which costs no env steps)."""
        return 2 * len(self.conditions) * self.horizon

    # ------------------------------------------------------------------ subclass hooks
    @abstractmethod
    def _update_condition(self, i: int, x0: Array) -> ConditionUpdate:
        """The trajectory step of condition ``i`` (initial state ``x0``): a new q_i and its state marginal,
        which the iteration installs if they are finite (:meth:`_accept_distribution`)."""

    def _finish_iteration(self, kl: list[Array], updates: list[ConditionUpdate]) -> None:
        """After the policy step: the algorithm's own updates and logs; nothing by default.

        :param kl: per condition, KL(pi || q_i) per step over the new training states (:meth:`_policy_kl`).
        :param updates: the iteration's trajectory steps, one per condition.
        """

    @abstractmethod
    def _target_weights(self, i: int) -> Array:
        """The fit's weight matrices ``[T, nu, nu]`` for condition ``i``'s targets at each step."""

    @abstractmethod
    def _update_policy_covariance(self) -> None:
        """Set the policy's action covariance after its mean was fitted."""

    def _init_algorithm_state(self) -> None:
        """Create the algorithm's own state (e.g. duals) before the first policy fit; nothing by default."""

    # ------------------------------------------------------------------ helpers
    def _offsets(self, S: Array) -> Array | None:
        """Zero-mean tangent samples ``[T, M, ndx]`` from ``N(0, S_t)`` for the sample-averaged policy terms."""
        if self.policy_samples == 0:
            return None
        T = self.horizon
        z = self.rng.standard_normal((T, self.policy_samples, S.shape[-1]))
        if self.policy_samples > 1:
            z -= z.mean(axis=1, keepdims=True)
        return np.einsum("tij,tmj->tmi", psd_sqrt(S[:T]), z)

    def _marginal_states(self, i: int) -> Array:
        """``n_training_states`` training states per step from q_i's Gaussian state marginals: ``[N, T, nx]``.

        The thesis trains on ``x_ti ~ q(x_t)``. These are drawn from the Laplace marginals ``N(X_t, S_t)``
        rather than by rolling ``q_i`` out on the simulator: on contact-rich gaits even 0.5 % action noise
        makes a 500-step rollout of the linear-Gaussian controller fall (Hopper: 4 of 10), and a fallen
        sample's targets ``U_t + K_t dx`` are meaningless extrapolations of the local feedback.
        """
        dyn, q, T = self._dyn(), self.controllers[i], self.horizon
        z = self.rng.standard_normal((self.n_training_states, T, dyn.ndx))
        dx = np.einsum("tij,ntj->nti", psd_sqrt(self.state_covs[i][:T]), z)
        return np.asarray(dyn.state_add(np.broadcast_to(q.X_ref[:T], dx.shape[:2] + (dyn.nx,)), dx))

    def _motor_noise_cov(self, B: Array) -> Array | None:
        """The dynamics noise ``F_t = B_t diag(sigma_m^2) B_t^T`` ``[T, ndx, ndx]`` of the env's motor noise
        (thesis §5.3.2's ``F_t``) with :attr:`marginals_with_motor_noise`, else (or for an env without motor
        noise) ``None``.

        The sample and policy rollouts add the motor noise to every commanded action, so states are spread by
        it about as much as by q_i's own action noise (on the thesis swimmer, motor noise of std 0.05 per actuator
        against a median q_i action std of 0.12 at the start, about 0.05 after VariationalGPS' E-step with the
        bench's policy std); marginals without it are narrower than the states the policy meets. Measured on
        the thesis swimmer (``benchmarks/results/bench/fig5.5/README.md``): in a probe with the bench's other
        VGPS settings, VariationalGPS'
        policy tracked q_i with it and not without; ConstrainedGPS with 50 hidden units did worse with it
        (held-out 747 and 396 against 282 and 289), its policy then fitting q_i's linear feedback over wider
        states. Noise on an action that the simulator clamps at ``ctrlrange`` is partly clipped, so this
        overstates it there.
        """
        std = self._dyn().motor_noise_std
        if std is None or not self.marginals_with_motor_noise:
            return None
        return np.einsum("tiu,u,tju->tij", B, np.asarray(std, dtype=np.float64) ** 2, B)

    def _state_marginal(self, q: LinearGaussianController, A: Array, B: Array) -> Array:
        """``S_t [T + 1, ndx, ndx]`` of ``q`` under the dynamics Jacobians ``A, B`` and the env's motor noise
        (:meth:`_motor_noise_cov`), from a known start."""
        ndx = self._dyn().ndx
        return q.marginals(A, B, np.zeros(ndx), np.zeros((ndx, ndx)), dynamics_cov=self._motor_noise_cov(B)).dx_cov

    def _steps_inside_marginal(self, i: int, X: Array) -> int:
        """How many leading steps of a policy rollout ``X[T + 1, nx]`` stay inside q_i's state marginal.

        Inside means a squared Mahalanobis distance under ``S_t`` (plus a small floor) within the
        :attr:`policy_states_quantile` chi-square quantile; the rollout is cut at the first step outside, where
        q_i's linear feedback stops being a meaningful target. A step whose ``S_t`` is not finite counts as
        outside. With ``policy_states_quantile=None``, every leading finite step counts.
        """
        dyn, q, T = self._dyn(), self.controllers[i], self.horizon
        if not np.all(np.isfinite(X[:T])):
            finite = np.all(np.isfinite(X[:T]), axis=1)
            T = int(np.argmin(finite)) if not finite.all() else T
        if self.policy_states_quantile is None:
            return T
        dx = dyn.state_diff(q.X_ref[:T], X[:T])
        m2 = np.full(T, np.inf)
        S = self.state_covs[i][:T]
        finite = np.all(np.isfinite(S), axis=(1, 2))
        if finite.any():
            eigvals, eigvecs = np.linalg.eigh(0.5 * (S[finite] + np.swapaxes(S[finite], 1, 2)))
            # The floor grows with each step's largest variance: a marginal grown huge along one direction (an
            # unstable linearization, seen on Swimmer-v5 under the stock-reward cost) swallows an absolute 1e-8 in
            # round-off and leaves S_t + 1e-8 I singular. 1e-14 of it stays above eigh's round-off (about 2e-16
            # of the largest eigenvalue).
            eigvals = np.maximum(eigvals, 0.0)
            floor = np.maximum(1e-8, 1e-14 * eigvals.max(axis=1, keepdims=True))
            proj = np.einsum("tji,tj->ti", eigvecs, dx[finite])
            m2[finite] = np.sum(proj**2 / (eigvals + floor), axis=1)
        outside = np.flatnonzero(m2 > chi2.ppf(self.policy_states_quantile, dyn.ndx))
        return int(outside[0]) if outside.size else T

    def _policy_targets(self, i: int, Xs: Array, steps: int | None = None) -> tuple[Array, Array]:
        """Observations ``[N*T, nobs]`` and q_i's conditional means ``[N*T, nu]`` at states ``Xs[N, T, nx]``.

        ``steps`` (default ``horizon``) says how many leading steps ``Xs`` covers.
        """
        dyn = self._dyn()
        T = self.horizon if steps is None else int(steps)
        Xs = Xs[:, :T]
        mu_q = self.controllers[i].trajectory_mean(Xs, steps=T)
        if self.clip_targets and dyn.control_bounds is not None:
            # The simulator clamps every action to ctrlrange; fitting the unclamped feedback extrapolation
            # (|K dx| reaches several times the range) spends the policy's capacity on actions never applied.
            mu_q = np.clip(mu_q, dyn.control_bounds[0], dyn.control_bounds[1])
        obs = dyn.obs(Xs.reshape(-1, dyn.nx))
        return obs, mu_q.reshape(-1, dyn.nu)

    def _policy_kl(self) -> list[Array]:
        """Per condition and step: the mean over the training states of KL(pi(u | x) || q_i(u | x)), ``[T]``."""
        dyn, T = self._dyn(), self.horizon
        Sig = self.policy.action_covariance()
        out = []
        for i, X in enumerate(self.training_states):
            obs, mu_q = self._policy_targets(i, X)
            n = X.shape[0]
            mu_pi = self.policy.mean_numpy(obs).reshape(n, T, dyn.nu)
            kl = gaussian_kl(mu_pi, Sig, mu_q.reshape(n, T, dyn.nu), self.controllers[i].cov[None])
            out.append(kl.mean(axis=0))
        return out

    def _policy_residual_rms(self) -> float:
        """RMS of ``mu_pi(x) - mu_q(x)`` over all training states: how closely the policy matches the q_i."""
        sq, count = 0.0, 0
        for i, X in enumerate(self.training_states):
            obs, mu_q = self._policy_targets(i, X)
            sq += float(np.sum((self.policy.mean_numpy(obs) - mu_q) ** 2))
            count += mu_q.size
        return math.sqrt(sq / count)

    # ------------------------------------------------------------------ initialization
    def _initialize(self) -> None:
        """The initial q_i (:meth:`_start_from_distributions`), their state marginals, the first training
        states (which also standardize the policy's inputs), the algorithm's own state, and the first fit."""
        self._start_from_distributions()
        dyn = self._dyn()
        cost = self._scaled_cost()
        solver = ILQG(dyn, cost, self.ilqg_settings)
        self.state_covs = []
        for q in self.controllers:
            Ad, Bd, _ = solver.expand(q.X_ref, q.U_ref, cost)
            self.state_covs.append(self._state_marginal(q, Ad, Bd))
        self.training_states = [self._marginal_states(i) for i in range(len(self.controllers))]
        self._set_input_normalization(np.concatenate(self.training_states))
        self._init_algorithm_state()
        self._policy_step()

    # ------------------------------------------------------------------ one iteration
    def _train_iteration(self) -> IterationTimes:
        """The trajectory step of every condition (:meth:`_update_condition`), new training states and the
        policy step (:meth:`_sample_and_fit`), the subclass' :meth:`_finish_iteration`, then the shared logs."""
        times = IterationTimes()
        updates: list[ConditionUpdate] = []
        rejected = 0
        for i, x0 in enumerate(self.conditions):
            t0 = time.perf_counter()
            update = self._update_condition(i, x0)
            times.fd += update.fd_seconds
            rejected += not self._accept_distribution(i, update.controller, update.state_cov)
            times.trajopt += time.perf_counter() - t0
            logger.debug(
                "%s: condition %d: %s, %d iterations (%s), objective %.4g, %.2fs",
                type(self).__name__,
                i,
                self.trajectory_step_name,
                len(update.solve.iterations),
                update.solve.message,
                update.solve.cost,
                time.perf_counter() - t0,
            )
            updates.append(update)
        phase = self._sample_and_fit(times)
        kl = self._policy_kl()
        self._finish_iteration(kl, updates)
        self._record_iteration(phase, kl, rejected + phase.bad_conditions)
        return times

    # ------------------------------------------------------------------ shared iteration pieces
    def _accept_distribution(self, i: int, new_q: LinearGaussianController | None, state_cov: Array | None) -> bool:
        """Install condition ``i``'s new distribution if it is finite and PD; else keep the old one (warning)."""
        ok = (
            new_q is not None
            and state_cov is not None
            and all(np.all(np.isfinite(a)) for a in (new_q.X_ref, new_q.U_ref, new_q.K, new_q.cov, state_cov))
        )
        if not ok:
            logger.warning(
                "%s: condition %d's trajectory update is not finite/PD; kept the old one", type(self).__name__, i
            )
            return False
        assert new_q is not None and state_cov is not None
        self.controllers[i] = new_q
        self.state_covs[i] = state_cov
        return True

    def _resample_training_states(self) -> int:
        """New training states from every q_i's marginals; returns how many conditions had to keep the old."""
        bad = 0
        for i in range(len(self.controllers)):
            states = self._marginal_states(i)
            if not np.all(np.isfinite(states)):
                bad += 1
                logger.warning(
                    "%s: non-finite training states for condition %d; reusing the last", type(self).__name__, i
                )
            else:
                self.training_states[i] = states
        return bad

    def _sample_and_fit(self, times: IterationTimes) -> PolicyPhase:
        """The iteration's second half after the trajectory step: new training states, one guiding rollout per
        condition (for the logs), the policy fit, and deterministic policy rollouts (for the logs and the
        next fit's policy states)."""
        t0 = time.perf_counter()
        bad = self._resample_training_states()
        guiding = [self._sample(q, x0, 1) for q, x0 in zip(self.controllers, self.conditions, strict=True)]
        times.sampling = time.perf_counter() - t0
        t0 = time.perf_counter()
        fit = self._policy_step()
        times.policy_fit = time.perf_counter() - t0
        t0 = time.perf_counter()
        Xp, Up = self.rollout_policy(deterministic=True)
        self.policy_states = [Xp[i] for i in range(Xp.shape[0])]
        times.sampling += time.perf_counter() - t0
        return PolicyPhase(fit=fit, bad_conditions=bad, guiding=guiding, X=Xp, U=Up)

    def _policy_step(self) -> tuple[float, float, bool]:
        """Weighted least squares of the policy mean onto q_i's conditional means, then its covariance."""
        obs, targets, weights = [], [], []
        for i, X in enumerate(self.training_states):
            o, a = self._policy_targets(i, X)
            W = self._target_weights(i)  # [T, nu, nu]
            n = X.shape[0]
            obs.append(o)
            targets.append(a)
            weights.append(np.broadcast_to(W[None], (n,) + W.shape).reshape(-1, *W.shape[1:]))
            if self.train_on_policy_states and self.policy_states:
                t_in = self._steps_inside_marginal(i, self.policy_states[i])
                if t_in > 0:
                    o_p, a_p = self._policy_targets(i, self.policy_states[i][None, :t_in], steps=t_in)
                    obs.append(o_p)
                    targets.append(a_p)
                    weights.append(W[:t_in])
        Wall = np.concatenate(weights)
        # Scaling the weights does not move the minimizer; normalizing keeps L-BFGS' tolerances meaningful
        # as the weights grow.
        Wall = Wall / np.mean(np.trace(Wall, axis1=1, axis2=2))
        fit = self._fit_policy_mean(np.concatenate(obs), np.concatenate(targets), Wall)
        self._update_policy_covariance()
        return fit

    def _record_iteration(self, phase: PolicyPhase, kl: list[Array], rejected: int) -> None:
        """Log the costs of the trajectory distributions, guiding samples and policy, KL(pi || q), the fit,
        rejected updates and, for a walker, the policy's forward velocity."""
        rec = self.logger.record
        traj_costs = self.nominal_trajectory_costs()
        sample_costs = np.concatenate([self.trajectory_costs(X, U) for X, U in phase.guiding])
        policy_costs = self.trajectory_costs(phase.X, phase.U)
        klc = np.concatenate(kl)
        rec("gps/trajectory_cost", float(np.mean(traj_costs)))
        rec("gps/sample_cost", float(np.mean(sample_costs)))
        rec("gps/policy_cost", float(np.mean(policy_costs)))
        rec("gps/policy_cost_max", float(np.max(policy_costs)))
        rec("gps/kl_mean", float(np.mean(klc)))
        rec("gps/kl_max", float(np.max(klc)))
        rec("gps/policy_std_mean", float(np.mean(self.policy.action_std())))
        rec("gps/policy_residual_rms", self._policy_residual_rms())
        rec("gps/policy_fit_loss", phase.fit[1])
        rec("gps/policy_fit_accepted", int(phase.fit[2]))
        rec("gps/rejected_updates", rejected)
        velocity = mean_forward_velocity(self._dyn(), phase.X)
        if velocity is not None:
            rec("gps/policy_forward_velocity", velocity)

    # ------------------------------------------------------------------ persistence
    def _save_state(self) -> None:
        for i, q in enumerate(self.controllers):
            self._controller_to_store(i, q)
            self._put("S", i, self.state_covs[i])
            self._put("training_states", i, self.training_states[i])
            if self.policy_states:
                self._put("policy_states", i, self.policy_states[i])

    def _restore_state(self) -> None:
        n = len(self.conditions)
        self.controllers = [self._controller_from_store(i) for i in range(n)]
        self.state_covs = [self._get("S", i) for i in range(n)]
        self.training_states = [self._get("training_states", i) for i in range(n)]
        has_policy_states = "c0_policy_states" in self.gps_state
        self.policy_states = [self._get("policy_states", i) for i in range(n)] if has_policy_states else []

    def _excluded_save_params(self) -> list[str]:
        """The covariances and training states travel in :attr:`gps_state` (tensors), not in the pickle."""
        return [*super()._excluded_save_params(), "state_covs", "training_states", "policy_states"]
