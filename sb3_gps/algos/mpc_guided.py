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

Step 1's episodes are independent, one task each: ``executor="process"`` or ``"ray"`` runs them on parallel
workers (:mod:`sb3_gps.algos.label_executor`), with bit-identical labels and policy for the same seed,
because each episode draws its random numbers from its own generator, seeded by ``(seed, k, i)``.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from stable_baselines3.common.type_aliases import GymEnv

from sb3_gps.algos.base import GuidedPolicySearch, IterationTimes
from sb3_gps.algos.label_buffer import LabelBuffer, cap_precision
from sb3_gps.algos.label_executor import (
    Episode,
    LabelContext,
    LabelExecutor,
    LabelJob,
    LabelTask,
    make_label_executor,
    run_episode,
    sum_timings,
)
from sb3_gps.algos.temperature import temperature_factor_for_covariances
from sb3_gps.dynamics.base import Array
from sb3_gps.policies.gaussian_mlp import GaussianMlpPolicy
from sb3_gps.trajopt.policy_kl import gaussian_kl_to_precision
from sb3_gps.trajopt.teacher import ReplanningTeacher, TeacherSettings, TeacherTimings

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
class LabelBatch:
    """One iteration's labelled episodes (:meth:`MPCGuidedGPS.label_conditions`).

    :param episodes: the episodes, in condition order.
    :param timings: the teacher's time summed over them (worker-seconds: more than ``wall_s`` in parallel).
    :param task_seconds: each episode's wall seconds where it ran.
    :param wall_s: the wall seconds of the whole labelling.
    """

    episodes: list[Episode]
    timings: TeacherTimings
    task_seconds: list[float]
    wall_s: float

    @property
    def labels(self) -> int:
        """Labelled states, over every episode."""
        return sum(ep.obs.shape[0] for ep in self.episodes)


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
    :param guiding_std_floor: least policy std in the teacher's ``-lambda log pi`` term, as a fraction of half
        the control range (default 0.05, the exploration noise's). The policy's std is the closed form of its
        labels' precisions, and those include this term's curvature ``lambda / sigma^2``; without a floor the
        two feed each other (on the Walker2d-v5 long run sigma fell from 0.02 to 1e-4, and the term grew about
        10^3 times more curved than the cost, so that the teacher copied the policy). The policy itself keeps
        its fitted std. 0: no floor.
    :param label_precision_cap: the largest precision eigenvalue a label keeps in the fit, the policy's
        closed-form covariance and the KL of the dual step, as a multiple of the median eigenvalue over all
        labels (default 100; ``None``: no cap). A teacher's Gaussian is now and then almost deterministic in
        one direction (on the Walker2d-v5 long run traces up to 10^8 times the median), and one such label
        would otherwise carry nearly all the weight: the fit matched a handful of labels and the policy std
        collapsed to 1e-4 (see :func:`~sb3_gps.algos.label_buffer.cap_precision`).
    :param lambda_init: initial weight of ``-log pi`` in the teacher's cost (default 1e-3: the first mixed
        iteration's teacher is nearly the plain one).
    :param dual_step_size: ``eta``: the largest change of ``log2 lambda`` per iteration (default 1: at most a
        doubling or a halving).
    :param kl_target: the mean KL(pi || teacher) per visited state the dual ascent aims at, in nats (default 2).
    :param lambda_min: floor of ``lambda`` (default 1e-4).
    :param lambda_max: cap of ``lambda`` (default 1: ``-log pi`` never weighs more than ``cost / temperature``).
    :param max_labels: capacity of the aggregated data; the oldest labels are dropped beyond it (default
        200 000).
    :param executor: where each iteration's labelled episodes run, one task per condition: ``"serial"``
        (default: in this process, in condition order), ``"process"`` (spawned single-threaded worker
        processes) or ``"ray"`` (Ray tasks; joins the running Ray, else starts a local one with ``n_workers``
        CPUs), or a :class:`~sb3_gps.algos.label_executor.LabelExecutor` (e.g. a Ray executor with an
        ``address``). Every backend gives the same labels and policy for the same seed
        (:mod:`sb3_gps.algos.label_executor` says when bit for bit). The workers start at the first labelling
        and live until :meth:`close_executor`. ``load`` restores an executor given by name
        (``load(..., executor="serial")`` overrides it); one given as an object is not saved, and the loaded
        model is serial.
    :param n_workers: worker processes (``"process"``) or local Ray CPUs (``"ray"``); ``None`` (default):
        ``min(n_conditions, cores)`` processes, all cores for Ray. Only with ``"process"`` or ``"ray"``.
    :param kwargs: the shared settings of :class:`~sb3_gps.algos.base.GuidedPolicySearch` (``temperature``,
        ``initial_action_std``, ``cost``, ``ilqg_settings``, ``policy_fit_iterations``, ``policy_kwargs``,
        ``condition_seed``, ``n_threads``, ``tensorboard_log``, ``verbose``, ``seed``, ...).
    :raises ValueError: on out-of-range settings, for ``demonstrations`` / ``conditions`` (the teacher plans
        from reset states), an unknown ``executor`` name, or ``n_workers`` with the serial executor.
    :raises ImportError: for ``executor="ray"`` without Ray installed.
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
        guiding_std_floor: float = 0.05,
        label_precision_cap: float | None = 100.0,
        lambda_init: float = 1e-3,
        dual_step_size: float = 1.0,
        kl_target: float = 2.0,
        lambda_min: float = 1e-4,
        lambda_max: float = 1.0,
        max_labels: int = 200_000,
        executor: str | LabelExecutor = "serial",
        n_workers: int | None = None,
        **kwargs: Any,
    ) -> None:
        for name in ("demonstrations", "conditions"):
            if kwargs.get(name) is not None:
                raise ValueError(f"MPCGuidedGPS plans from the env's reset states; {name} is not supported")
        if exploration_std < 0.0 or not np.isfinite(exploration_std):
            raise ValueError(f"exploration_std must be finite and >= 0, got {exploration_std}")
        if guiding_std_floor < 0.0 or not np.isfinite(guiding_std_floor):
            raise ValueError(f"guiding_std_floor must be finite and >= 0, got {guiding_std_floor}")
        if label_precision_cap is not None and not (np.isfinite(label_precision_cap) and label_precision_cap >= 1.0):
            raise ValueError(f"label_precision_cap must be None or a finite multiple >= 1, got {label_precision_cap}")
        if not (0.0 < lambda_min <= lambda_init <= lambda_max) or dual_step_size < 0.0 or not kl_target > 0.0:
            raise ValueError(
                "need 0 < lambda_min <= lambda_init <= lambda_max, dual_step_size >= 0 and kl_target > 0; got "
                f"{lambda_min}, {lambda_init}, {lambda_max}, {dual_step_size}, {kl_target}"
            )
        if max_labels < 1:
            raise ValueError(f"max_labels must be >= 1, got {max_labels}")
        if executor == "serial" and n_workers not in (None, 1):
            raise ValueError(
                f"n_workers={n_workers} needs executor='process' or 'ray'; 'serial' runs one task at a time"
            )
        self.executor = executor
        self.n_workers = n_workers
        # Built by _setup_model (so a bad name, or Ray missing, fails at construction, and a loaded model's
        # comes from its restored settings), or at first use; never saved (it may hold live workers).
        self._label_executor: LabelExecutor | None = None
        # The root of the per-(iteration, condition) generators of the labelled episodes: the seed, or fresh
        # entropy without one (saved with the model, so that a loaded run continues the same draws).
        self.label_seed = int(np.random.SeedSequence(kwargs.get("seed")).entropy)  # type: ignore[arg-type]
        self.teacher_settings = teacher_settings
        self.resample_conditions = bool(resample_conditions)
        self.mixing = MixingSchedule() if mixing is None else mixing
        self.exploration_std = float(exploration_std)
        self.guiding_std_floor = float(guiding_std_floor)
        self.label_precision_cap = None if label_precision_cap is None else float(label_precision_cap)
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

    # ------------------------------------------------------------------ the executor
    def _setup_model(self) -> None:
        """The shared setup, then the label executor of a model that can train (SB3 hook, also called by
        ``load`` once the saved settings are back)."""
        super()._setup_model()
        self.close_executor()
        if self.dynamics is not None:
            self._label_executor = self._make_executor()

    def _make_executor(self) -> LabelExecutor:
        if isinstance(self.executor, LabelExecutor):
            if self.n_workers is not None:
                raise ValueError("n_workers is set on the LabelExecutor itself; pass it there, not to MPCGuidedGPS")
            return self.executor
        if not isinstance(self.executor, str):
            raise TypeError(
                f"executor must be 'serial', 'process', 'ray' or a LabelExecutor, got {type(self.executor).__name__}"
            )
        # A saved model's workers do not constrain ``load(..., executor="serial")``.
        workers = None if self.executor == "serial" else self.n_workers
        if self.executor == "process" and workers is None:
            workers = min(self.n_conditions, os.cpu_count() or 1)  # more workers than tasks would idle
        return make_label_executor(self.executor, workers)

    @property
    def label_executor(self) -> LabelExecutor:
        """Where the labelled episodes run (built from :attr:`executor` and :attr:`n_workers` at first use)."""
        if self._label_executor is None:
            self._label_executor = self._make_executor()
        return self._label_executor

    def close_executor(self) -> None:
        """Stop the label executor's workers, if any (the next labelling starts new ones)."""
        if self._label_executor is not None:
            self._label_executor.close()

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
        term is scaled by the temperature instead (the job's ``penalty_weight``), which gives the same labels as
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

    def _label_job(self, iteration: int, beta: float) -> LabelJob:
        """What every labelled episode of iteration ``iteration`` shares: the policy and ``lambda`` as they are."""
        dyn = self._dyn()
        return LabelJob(
            env_spec=dyn.env.unwrapped.spec,
            model_digest=dyn.model_digest(),
            cost=self._cost(),
            teacher_settings=self.teacher().settings,
            policy=self.policy,
            # -lambda log pi in the units of the unscaled cost the teacher plans (see teacher()).
            penalty_weight=self.lam * self.temperature,
            penalty_precision=self.guiding_precision(),
            beta=float(beta),
            noise_scale=self.exploration_std * self._half_control_range(),
            horizon=self.horizon,
            root_seed=self.label_seed,
            iteration=int(iteration),
        )

    def guiding_precision(self) -> np.ndarray:
        """The ``Sigma_pi^{-1}`` of the teacher's ``-lambda log pi`` term: the policy's diagonal covariance, its
        std floored at ``guiding_std_floor`` of half the control range.

        :return: ``[nu, nu]``.
        """
        std = np.maximum(self.policy.action_std(), self.guiding_std_floor * self._half_control_range())
        return np.diag(1.0 / std**2)

    def label_conditions(self, iteration: int, beta: float) -> LabelBatch:
        """Iteration ``iteration``'s labelled episodes, one task per condition on :attr:`label_executor`, with
        the current policy and ``lambda``. Changes nothing in the model but its dynamics' count of simulated
        steps (``learn`` calls it; exposed for benchmarks and inspection).

        :param iteration: the iteration, which gives the reset seeds and the episodes' generators (0 is the
            initialization).
        :param beta: the probability of executing the teacher's action (else the policy's).
        :return: the episodes, in condition order, and their times.
        """
        return self.label_episodes(self._seeds(iteration), iteration, beta)

    def label_episodes(self, seeds: Sequence[int], iteration: int, beta: float) -> LabelBatch:
        """Labelled episodes from the given reset seeds, one task per seed on :attr:`label_executor`, with the
        current policy and ``lambda``: :meth:`label_conditions` for any starts, e.g. held-out ones, to measure
        the teacher's disagreement with the policy where the policy itself goes. Changes nothing in the model
        but its dynamics' count of simulated steps.

        :param seeds: the reset seeds of the episodes' first states.
        :param iteration: seeds the episodes' generators (with each episode's index in ``seeds``).
        :param beta: the probability of executing the teacher's action (else the policy's).
        :return: the episodes, in the order of ``seeds``, and their times.
        :raises ValueError: if ``seeds`` is empty.
        """
        if len(seeds) == 0:
            raise ValueError("label_episodes needs at least one reset seed")
        dyn = self._dyn()
        job = self._label_job(iteration, beta)
        tasks = [LabelTask(condition=i, reset_seed=int(seed)) for i, seed in enumerate(seeds)]
        steps_before = dyn.simulated_steps
        t0 = time.perf_counter()
        results = self.label_executor.run(job, tasks, LabelContext(dyn, self.teacher()))
        wall = time.perf_counter() - t0
        # The same count on every backend: workers simulate on their own dynamics; the serial executor's steps
        # were counted here already, so this sets the value they left.
        dyn.simulated_steps = steps_before + sum(r.simulated_steps for r in results)
        return LabelBatch(
            episodes=[r.episode for r in results],
            timings=sum_timings([r.timings for r in results]),
            task_seconds=[r.seconds for r in results],
            wall_s=wall,
        )

    def _collect(self, iteration: int, beta: float) -> LabelBatch:
        """The iteration's labelled episodes, their env steps counted for ``learn``."""
        batch = self.label_conditions(iteration, beta)
        self._pending_steps += sum(ep.steps for ep in batch.episodes)
        return batch

    def _policy_episode(self, seed: int) -> Episode:
        """A noise-free episode of the policy's mean from reset seed ``seed`` (for the logs), in this process."""
        episode = run_episode(self._dyn(), self.policy, seed, self.horizon)
        self._pending_steps += episode.steps
        return episode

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

    def fit_labelled_policy(self, iterations: int | None = None) -> tuple[float, float, bool]:
        """Fit the policy on the whole label buffer as an iteration does: the precision-weighted least squares of
        its mean from the current parameters, with the capped precisions, then the closed-form std.

        For diagnosis (``benchmarks/refit_mpc_gps.py``): a fit continued with more iterations tells whether
        the optimizer's budget limits the policy.

        :param iterations: L-BFGS iterations (default: ``policy_fit_iterations``).
        :return: ``(initial loss, final loss, accepted)``.
        :raises ValueError: if there are no labels yet, or ``iterations < 1``.
        """
        if self.labels is None or self.labels.obs.shape[0] == 0:
            raise ValueError("MPCGuidedGPS.fit_labelled_policy: no labels to fit on (train or load a model first)")
        if iterations is None:
            return self._fit_policy()
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        kept = self.policy_fit_iterations
        self.policy_fit_iterations = int(iterations)
        try:
            return self._fit_policy()
        finally:
            self.policy_fit_iterations = kept

    def capped_label_precisions(self) -> Array:
        """The label buffer's precisions ``[N, nu, nu]`` as the fit and the dual step use them (eigenvalues
        clipped at ``label_precision_cap`` times the buffer's median).

        :raises ValueError: if there are no labels yet.
        """
        if self.labels is None:
            raise ValueError("MPCGuidedGPS.capped_label_precisions: no labels yet")
        return cap_precision(self.labels.precision, self._precision_ceiling())

    def _fit_policy(self) -> tuple[float, float, bool]:
        """Precision-weighted least squares of the policy mean on every label, then the closed-form covariance."""
        assert self.labels is not None
        P = cap_precision(self.labels.precision, self._precision_ceiling())
        # Scaling the weights does not move the minimizer; the median keeps a typical label's weight near 1.
        W = P / np.median(np.trace(P, axis1=1, axis2=2))
        fit = self._fit_policy_mean(self.labels.obs, self.labels.mean, W)
        self.policy.set_action_std(np.sqrt(1.0 / np.mean(np.diagonal(P, axis1=1, axis2=2), axis=0)))
        return fit

    def _precision_ceiling(self) -> float:
        """The largest label precision eigenvalue the fit and the dual step use (``inf`` without a cap)."""
        assert self.labels is not None
        return self.labels.precision_ceiling(self.label_precision_cap)

    def _policy_kl(self, episodes: list[Episode]) -> float:
        """Mean KL(pi(u | x) || teacher(u | x)) over the episodes' labelled states whose KL is finite, or NaN
        when none is (a collapsed policy std or a label precision too large to be definite in floating point;
        :meth:`_dual_step` then keeps lambda)."""
        obs = np.concatenate([ep.obs for ep in episodes])
        if obs.shape[0] == 0:
            return 0.0
        mean = np.concatenate([ep.mean for ep in episodes])
        precision = cap_precision(np.concatenate([ep.precision for ep in episodes]), self._precision_ceiling())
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
        batch = self._collect(0, beta=1.0)
        episodes, timings = batch.episodes, batch.timings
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
        batch = self._collect(k, beta)
        episodes, timings, wall = batch.episodes, batch.timings, batch.wall_s
        # Summed over the tasks: worker-seconds, which exceed the wall time when the tasks run in parallel.
        times.trajopt = timings.label_s + timings.initial_s
        times.fd = timings.fd_s
        times.sampling = sum(batch.task_seconds) - (timings.label_s + timings.initial_s)
        times.extra["label_wall_s"] = wall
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
        policy_episodes = [self._policy_episode(seed) for seed in self._seeds(k)]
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
        """The labels travel in :attr:`gps_state` (tensors); the teacher and the label executor (live
        workers) are rebuilt, the executor from its name; an executor object is not saved."""
        excluded = [*super()._excluded_save_params(), "labels", "_teacher", "_teacher_temperature", "_label_executor"]
        if not isinstance(self.executor, str):
            excluded.append("executor")
        return excluded
