"""MPC-guided policy search: a replanning soft-iLQG teacher labels the states the policy visits.

The thesis' GPS algorithms train the policy on fixed guiding distributions around one nominal trajectory per
condition; on Hopper-v5 and Walker2d-v5 no such distribution's feedback keeps the walker up from held-out
starts, so neither can a policy that imitates it. This algorithm takes the allowed departure of the thesis'
adaptive guiding distributions (§5.2) to its end, as PLATO's adaptive MPC teacher (Kahn et al. 2017) and
MPC-guided policy search (Zhang et al. 2016) do: the guiding distribution is rebuilt *at the states actually
visited*, by short-horizon soft iLQG replanned along each rollout
(:class:`~sb3_gps.trajopt.teacher.ReplanningTeacher`).

Each iteration ``k``:

1. From each of ``n_conditions`` reset states (new reset seeds every iteration with
   ``resample_conditions=True``), run one episode of at most ``horizon`` steps on the env itself, stopping at
   its own termination. At every step the teacher replans (every ``replan_every`` steps; its plan's feedback
   in between) under ``cost / temperature - lambda log pi_theta(u | x)`` and labels the visited state with
   its local Gaussian ``N(mu_t, Sigma_t)``. The executed action is the teacher's mean with probability
   ``beta_k`` and the policy's mean otherwise (DAgger's mixture, :class:`MixingSchedule`; ``beta_0 = 1``),
   plus Gaussian exploration noise.
2. The labels join every earlier iteration's (DAgger's aggregation, :class:`~sb3_gps.algos.label_buffer.LabelBuffer`).
3. The policy mean is fitted by the thesis' precision-weighted least squares (§5.4.2) to all labels,
   ``min sum_n (mu_n - mu_theta(o_n))^T Sigma_n^{-1} (mu_n - mu_theta(o_n))``, and its state-independent diagonal
   covariance by the closed form ``sigma_j^2 = N / sum_n (Sigma_n^{-1})_jj`` (the minimizer of the KL terms).
4. ``lambda`` follows dual ascent on the mean KL(pi || teacher) at the iteration's visited states (eq. 5.8),
   in ``log lambda`` with a bounded step: ``log2 lambda += eta * clip(log10(KL / kl_target), -1, 1)``, within
   ``[lambda_min, lambda_max]``, so the teacher stays where the policy can follow it.

Departures from the thesis, each for a stated reason:

* The guiding distributions are the replanning teacher's, not fixed ones (see above; the project's decision on
  Hopper/Walker2d).
* One scalar ``lambda`` rather than one per time step: a receding-horizon teacher has no fixed time index.
* The dual step is taken on ``log lambda``, bounded to a factor of ``2 ** eta`` per iteration, towards a KL
  target, rather than eq. 5.8's additive ``lambda + eta KL``: the KL of a barely trained policy against the
  teacher's narrow Gaussians is 10^3-10^4 nats (measured on Hopper-v5), so the additive step saturates
  ``lambda`` at once and drags the teacher onto an untrained policy; and with a target ``lambda`` can fall
  again once the policy follows.
* The first iteration (the initialization) is pure teacher (``beta = 1``), as DAgger's; its labels also
  standardize the policy's inputs.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from stable_baselines3.common.type_aliases import GymEnv

from sb3_gps.algos.base import GuidedPolicySearch, IterationTimes
from sb3_gps.algos.label_buffer import LabelBuffer
from sb3_gps.algos.temperature import temperature_factor_for_covariances
from sb3_gps.dynamics.base import Array
from sb3_gps.evaluation import forward_position_index
from sb3_gps.policies.gaussian_mlp import GaussianMlpPolicy
from sb3_gps.trajopt.policy_kl import PolicyKLPenalty, gaussian_kl_to_precision
from sb3_gps.trajopt.teacher import ReplanningTeacher, TeacherSettings, TeacherTimings, guiding_penalty

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class MixingSchedule:
    """DAgger's probability of executing the teacher's action at iteration ``k``:
    ``beta_k = max(minimum, initial * decay ** k)``.

    :param initial: ``beta_0`` (default 1: the first iteration is pure teacher).
    :param decay: factor per iteration (default 0.5).
    :param minimum: floor (default 0: the policy eventually drives alone and the teacher only labels).
    :raises ValueError: unless ``0 <= minimum <= initial <= 1`` and ``0 <= decay <= 1``.
    """

    initial: float = 1.0
    decay: float = 0.5
    minimum: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.minimum <= self.initial <= 1.0 and 0.0 <= self.decay <= 1.0):
            raise ValueError(
                f"need 0 <= minimum <= initial <= 1 and 0 <= decay <= 1, got {self.minimum}, {self.initial}, "
                f"{self.decay}"
            )

    def beta(self, iteration: int) -> float:
        """``beta_k`` at iteration ``k`` (0 is the initialization).

        :param iteration: the iteration index.
        :return: the teacher's probability.
        """
        return float(max(self.minimum, self.initial * self.decay ** max(int(iteration), 0)))


@dataclass
class Episode:
    """One episode of :meth:`MPCGuidedGPS._run_episode`.

    :param obs: observations at the labelled states ``[n, nobs]``.
    :param mean: the teacher's mean actions there ``[n, nu]``.
    :param precision: the teacher's precisions ``[n, nu, nu]``.
    :param stock_return: the env's own return over the episode.
    :param steps: steps taken.
    :param terminated: whether the env ended the episode (its health check).
    :param forward_distance: the change of the forward position (m), or NaN for envs without one.
    :param teacher_steps: steps on which the teacher's action was executed.
    """

    obs: Array
    mean: Array
    precision: Array
    stock_return: float
    steps: int
    terminated: bool
    forward_distance: float
    teacher_steps: int


class MPCGuidedGPS(GuidedPolicySearch):
    """MPC-guided policy search: a DAgger-style GPS whose guiding distributions are a replanning soft-iLQG
    teacher's local Gaussians at the visited states (see the module docstring).

    ``model = MPCGuidedGPS("MlpPolicy", "Hopper-v5"); model.learn(100_000)``.

    :param policy: ``"MlpPolicy"`` or a GaussianMlpPolicy class.
    :param env: a Gymnasium MuJoCo env or id (``None`` only when ``load`` builds the model).
    :param teacher_settings: the teacher's window, replanning and iLQG settings; ``None`` means
        ``TeacherSettings()`` with this model's ``ilqg_settings``.
    :param n_conditions: episodes per iteration (default 4).
    :param horizon: the longest episode, in steps (default 1000, gymnasium's stock episode length).
    :param resample_conditions: draw new reset states every iteration (seeds ``condition_seed + k *
        n_conditions + i``; default ``True``) instead of reusing the first ``n_conditions``.
    :param mixing: DAgger's schedule of the teacher's probability ``beta_k``.
    :param exploration_std: std of the Gaussian noise added to every executed action, as a fraction of half
        the control range (default 0.05; the teacher's robustness is measured with the same noise).
    :param lambda_init: initial weight of ``-log pi`` in the teacher's cost (default 1e-3: the first mixed
        iteration's teacher is nearly the plain one).
    :param dual_step_size: ``eta``: the largest change of ``log2 lambda`` per iteration (default 1: at most a
        doubling or a halving).
    :param kl_target: the mean KL(pi || teacher) per visited state the dual ascent aims at, in nats (default 2).
    :param lambda_min: floor of ``lambda`` (default 1e-4).
    :param lambda_max: cap of ``lambda`` (default 1: ``-log pi`` never weighs more than ``cost / temperature``).
    :param max_labels: capacity of the aggregated data; the oldest labels are dropped beyond it (default
        200 000).
    :param kwargs: the shared settings of :class:`~sb3_gps.algos.base.GuidedPolicySearch` (``temperature``,
        ``initial_action_std``, ``cost``, ``ilqg_settings``, ``policy_fit_iterations``, ``policy_kwargs``,
        ``condition_seed``, ``n_threads``, ``tensorboard_log``, ``verbose``, ``seed``, ...).
    :raises ValueError: on out-of-range settings, or for ``demonstrations`` / ``conditions`` (the teacher plans
        from reset states).
    """

    def __init__(
        self,
        policy: str | type[GaussianMlpPolicy],
        env: GymEnv | str | None,
        *,
        teacher_settings: TeacherSettings | None = None,
        n_conditions: int = 4,
        horizon: int = 1000,
        resample_conditions: bool = True,
        mixing: MixingSchedule | None = None,
        exploration_std: float = 0.05,
        lambda_init: float = 1e-3,
        dual_step_size: float = 1.0,
        kl_target: float = 2.0,
        lambda_min: float = 1e-4,
        lambda_max: float = 1.0,
        max_labels: int = 200_000,
        **kwargs: Any,
    ) -> None:
        for name in ("demonstrations", "conditions"):
            if kwargs.get(name) is not None:
                raise ValueError(f"MPCGuidedGPS plans from the env's reset states; {name} is not supported")
        if exploration_std < 0.0 or not np.isfinite(exploration_std):
            raise ValueError(f"exploration_std must be finite and >= 0, got {exploration_std}")
        if not (0.0 < lambda_min <= lambda_init <= lambda_max) or dual_step_size < 0.0 or not kl_target > 0.0:
            raise ValueError(
                "need 0 < lambda_min <= lambda_init <= lambda_max, dual_step_size >= 0 and kl_target > 0; got "
                f"{lambda_min}, {lambda_init}, {lambda_max}, {dual_step_size}, {kl_target}"
            )
        if max_labels < 1:
            raise ValueError(f"max_labels must be >= 1, got {max_labels}")
        self.teacher_settings = teacher_settings
        self.resample_conditions = bool(resample_conditions)
        self.mixing = MixingSchedule() if mixing is None else mixing
        self.exploration_std = float(exploration_std)
        self.lam = float(lambda_init)
        self.dual_step_size = float(dual_step_size)
        self.kl_target = float(kl_target)
        self.lambda_min = float(lambda_min)
        self.lambda_max = float(lambda_max)
        self.max_labels = int(max_labels)
        self.labels: LabelBuffer | None = None
        self.rejected_labels = 0
        self.episodes_total = 0
        self._teacher: ReplanningTeacher | None = None
        self._teacher_temperature = float("nan")
        super().__init__(policy, env, n_conditions=n_conditions, horizon=horizon, **kwargs)

    # ------------------------------------------------------------------ pieces
    @property
    def initialized(self) -> bool:
        """Whether the first (pure-teacher) iteration has run (after the first ``learn`` or a ``load``)."""
        return self.labels is not None and len(self.labels) > 0

    def _settings(self) -> TeacherSettings:
        if self.teacher_settings is not None:
            return self.teacher_settings
        return TeacherSettings(ilqg_settings=self.ilqg_settings)

    def teacher(self) -> ReplanningTeacher:
        """The replanning teacher at this model's temperature (rebuilt when the temperature changes).

        It plans the unscaled cost, so that its iLQG behaves exactly as the teacher benchmark's (iLQG's
        regularization is not scale-free), and returns covariances ``temperature * Q_uu^{-1}``; the policy
        term is scaled by the temperature instead (:meth:`_policy_penalty`), which gives the same labels as
        planning ``cost / temperature - lambda log pi``.
        """
        if self._teacher is None or self._teacher_temperature != self.temperature:
            settings = dataclasses.replace(self._settings(), temperature=self.temperature)
            self._teacher = ReplanningTeacher(self._dyn(), self._cost(), settings)
            self._teacher_temperature = self.temperature
        return self._teacher

    def _seeds(self, iteration: int) -> list[int]:
        """Reset seeds of iteration ``iteration``'s episodes (0 is the initialization)."""
        n = self.n_conditions
        first = self.condition_seed + (iteration * n if self.resample_conditions else 0)
        return list(range(first, first + n))

    def _policy_penalty(self) -> PolicyKLPenalty:
        """``temperature * lambda / 2 |u - mu_theta(x)|^2_{Sigma_pi^-1}`` over the teacher's window: ``-lambda log pi``
        up to a constant, in the units of the unscaled cost the teacher plans."""
        mean_fn, jac_fn = self._policy_fns()
        return guiding_penalty(
            self.lam * self.temperature,
            np.linalg.inv(self.policy.action_covariance()),
            mean_fn,
            jac_fn,
            self._dyn().state_add,
            self.teacher().settings.horizon,
        )

    def _run_episode(self, seed: int, beta: float, label: bool) -> Episode:
        """One episode on the env itself from reset seed ``seed``, mixing teacher and policy actions.

        :param seed: the reset seed.
        :param beta: probability of executing the teacher's mean (else the policy's).
        :param label: ask the teacher at every visited state (``False`` with ``beta = 0``: a pure policy
            episode, noise-free, for the logs).
        :return: the episode.
        """
        dyn = self._dyn()
        env: Any = dyn.env.unwrapped
        x = dyn.initial_state(seed=seed)  # resets the env
        obs = np.asarray(env._get_obs(), dtype=np.float64)
        penalty = self._policy_penalty() if label else None
        teacher = self.teacher() if label else None
        if teacher is not None:
            teacher.reset(x, policy_penalty=penalty)
        noise_scale = self.exploration_std * self._half_control_range() if label else np.zeros(dyn.nu)
        fwd = forward_position_index(dyn.model)
        x_start = float(x[fwd]) if fwd is not None else float("nan")
        rows_obs, rows_mean, rows_prec = [], [], []
        total, steps, teacher_steps, terminated = 0.0, 0, 0, False
        for t in range(self.horizon):
            a_policy = self.policy.mean_numpy(obs[None])[0]
            if teacher is not None:
                lab = teacher.label(t, x, penalty)
                rows_obs.append(obs)
                rows_mean.append(lab.mean)
                rows_prec.append(lab.precision)
                use_teacher = bool(self.rng.random() < beta)
                action = lab.mean if use_teacher else a_policy
                teacher_steps += use_teacher
                action = action + noise_scale * self.rng.standard_normal(dyn.nu)
            else:
                action = a_policy
            obs, reward, terminated, _, _ = env.step(action)
            obs = np.asarray(obs, dtype=np.float64)
            d = env.data
            x = np.concatenate([d.qpos, d.qvel, d.act]).astype(np.float64)
            total += float(reward)
            steps += 1
            if terminated or not np.all(np.isfinite(x)):
                terminated = True
                break
        dyn.simulated_steps += steps
        self._pending_steps += steps
        nu, nobs = dyn.nu, obs.shape[0]
        return Episode(
            obs=np.asarray(rows_obs).reshape(-1, nobs),
            mean=np.asarray(rows_mean).reshape(-1, nu),
            precision=np.asarray(rows_prec).reshape(-1, nu, nu),
            stock_return=total,
            steps=steps,
            terminated=bool(terminated),
            forward_distance=float(x[fwd]) - x_start if fwd is not None else float("nan"),
            teacher_steps=teacher_steps,
        )

    def _collect(self, iteration: int, beta: float) -> tuple[list[Episode], TeacherTimings, float]:
        """The iteration's labelled episodes, the teacher's time in them and their wall time."""
        teacher = self.teacher()
        teacher.reset_timings()
        t0 = time.perf_counter()
        episodes = [self._run_episode(seed, beta, label=True) for seed in self._seeds(iteration)]
        return episodes, teacher.timings, time.perf_counter() - t0

    def _add_labels(self, episodes: list[Episode], iteration: int) -> int:
        if self.labels is None:
            self.labels = LabelBuffer(episodes[0].obs.shape[1], self._dyn().nu, self.max_labels)
        rejected = 0
        for ep in episodes:
            if ep.obs.shape[0]:
                rejected += self.labels.add(ep.obs, ep.mean, ep.precision, iteration)
        if rejected:
            logger.warning("MPCGuidedGPS: %d non-finite or indefinite teacher labels dropped", rejected)
        self.rejected_labels += rejected
        return rejected

    def _fit_policy(self) -> tuple[float, float, bool]:
        """Precision-weighted least squares of the policy mean on every label, then the closed-form covariance."""
        assert self.labels is not None
        P = self.labels.precision
        # Scaling the weights does not move the minimizer; normalizing keeps L-BFGS' tolerances meaningful.
        W = P / np.mean(np.trace(P, axis1=1, axis2=2))
        fit = self._fit_policy_mean(self.labels.obs, self.labels.mean, W)
        self.policy.set_action_std(np.sqrt(1.0 / np.mean(np.diagonal(P, axis1=1, axis2=2), axis=0)))
        return fit

    def _policy_kl(self, episodes: list[Episode]) -> float:
        """Mean KL(pi(u | x) || teacher(u | x)) over the episodes' labelled states whose KL is finite, or NaN
        when none is (a collapsed policy std or a label precision too large to be definite in floating point;
        :meth:`_dual_step` then keeps lambda)."""
        obs = np.concatenate([ep.obs for ep in episodes])
        if obs.shape[0] == 0:
            return 0.0
        mean = np.concatenate([ep.mean for ep in episodes])
        precision = np.concatenate([ep.precision for ep in episodes])
        mu_pi = self.policy.mean_numpy(obs)
        kl = gaussian_kl_to_precision(mu_pi, self.policy.action_covariance(), mean, precision)
        finite = np.isfinite(kl)
        if not np.all(finite):
            logger.warning("MPCGuidedGPS: %d of %d labels have no finite policy KL", int(np.sum(~finite)), kl.size)
        return float(np.mean(kl[finite])) if np.any(finite) else float("nan")

    def _dual_step(self, lam: float, kl: float) -> float:
        """Dual ascent on ``log lambda`` with a bounded step: ``log2 lambda += eta * clip(log10(KL / kl_target),
        -1, 1)``, within ``[lambda_min, lambda_max]`` (see the module docstring)."""
        if not np.isfinite(kl):
            return lam
        ratio = max(kl, 1e-12) / self.kl_target
        step = self.dual_step_size * float(np.clip(np.log10(ratio), -1.0, 1.0))
        return float(np.clip(lam * 2.0**step, self.lambda_min, self.lambda_max))

    def _calibrate(self) -> None:
        """With ``temperature=None``: the temperature at which the teacher's first plan from the first
        condition has a median action std of ``initial_action_std`` of half the control range."""
        if not self.auto_temperature:
            return
        self.temperature = 1.0
        teacher = self.teacher()
        x0 = self._dyn().initial_state(seed=self._seeds(0)[0])
        teacher.reset(x0)
        cov = teacher.label(0, x0, None).covariance
        self.temperature = temperature_factor_for_covariances(cov, self.initial_action_std, self._half_control_range())
        logger.info("MPCGuidedGPS: temperature %.3g", self.temperature)

    # ------------------------------------------------------------------ the template's hooks
    def _initialize(self) -> None:
        """Iteration 0: the temperature, one pure-teacher episode per condition, the policy's input
        standardization and the first fit."""
        t0 = time.perf_counter()
        self._calibrate()
        episodes, timings, _ = self._collect(0, beta=1.0)
        self._add_labels(episodes, 0)
        if not self.initialized:
            raise RuntimeError("the teacher produced no finite labels in the first iteration")
        assert self.labels is not None
        obs = self.labels.obs
        self.policy.set_input_normalization(obs.mean(axis=0), obs.std(axis=0))
        self._fit_policy()
        self.episodes_total += len(episodes)
        self.logger.record("time/initialization_teacher_s", (timings.label_s + timings.initial_s))
        self.logger.record("time/initial_trajectories_s", time.perf_counter() - t0)
        self.logger.record("gps/temperature", self.temperature)
        self._record_episodes("gps/teacher", episodes)

    def _train_iteration(self) -> IterationTimes:
        """One DAgger iteration: labelled mixed episodes, aggregation, the fit, the dual step and the logs."""
        k = self.iteration + 1  # the initialization was iteration 0
        beta = self.mixing.beta(k)
        times = IterationTimes()
        episodes, timings, wall = self._collect(k, beta)
        times.trajopt = timings.label_s + timings.initial_s
        times.fd = timings.fd_s
        times.sampling = wall - (timings.label_s + timings.initial_s)
        times.extra["backward_s"] = timings.backward_s
        times.extra["line_search_s"] = timings.line_search_s
        rejected = self._add_labels(episodes, k)
        t0 = time.perf_counter()
        fit = self._fit_policy()
        times.policy_fit = time.perf_counter() - t0
        kl = self._policy_kl(episodes)
        self.lam = self._dual_step(self.lam, kl)
        self.episodes_total += len(episodes)
        t0 = time.perf_counter()
        policy_episodes = [self._run_episode(seed, 0.0, label=False) for seed in self._seeds(k)]
        times.extra["policy_eval_s"] = time.perf_counter() - t0
        rec = self.logger.record
        rec("gps/beta", beta)
        rec("gps/lambda", self.lam)
        rec("gps/kl_mean", kl)
        rec("gps/labels", len(self.labels) if self.labels is not None else 0)
        rec("gps/rejected_labels", rejected)
        rec("gps/teacher_fallbacks", timings.fallbacks)
        rec("gps/teacher_replans", timings.replans)
        n_labelled = sum(ep.obs.shape[0] for ep in episodes)
        rec("gps/labels_per_s", n_labelled / wall if wall > 0 else 0.0)
        rec("gps/policy_fit_loss", fit[1])
        rec("gps/policy_fit_accepted", int(fit[2]))
        rec("gps/policy_std_mean", float(np.mean(self.policy.action_std())))
        self._record_episodes("gps/rollout", episodes)
        self._record_episodes("gps/policy", policy_episodes)
        return times

    def _record_episodes(self, prefix: str, episodes: list[Episode]) -> None:
        rec = self.logger.record
        rec(f"{prefix}_return", float(np.mean([ep.stock_return for ep in episodes])))
        rec(f"{prefix}_steps", float(np.mean([ep.steps for ep in episodes])))
        rec(f"{prefix}_fell", int(sum(ep.terminated for ep in episodes)))
        dt = self._dyn().dt
        velocities = [
            ep.forward_distance / (ep.steps * dt) for ep in episodes if ep.steps and np.isfinite(ep.forward_distance)
        ]
        if velocities:
            rec(f"{prefix}_forward_velocity", float(np.mean(velocities)))

    # ------------------------------------------------------------------ persistence
    def _save_state(self) -> None:
        assert self.labels is not None
        self.gps_state.put_group("labels_", self.labels.to_arrays())

    def _restore_state(self) -> None:
        arrays = self.gps_state.get_group("labels_")
        self.labels = LabelBuffer(arrays["obs"].shape[1], self._dyn().nu, self.max_labels)
        self.labels.load_arrays(arrays)

    def _excluded_save_params(self) -> list[str]:
        """The labels travel in :attr:`gps_state` (tensors); the teacher is rebuilt."""
        return [*super()._excluded_save_params(), "labels", "_teacher", "_teacher_temperature"]
