"""Typed configuration of the benchmark: budgets, evaluation, per-algorithm settings and one run.

Every setting is a field of a frozen dataclass with its default visible here; there are no untyped dict
configs. Everything a run needs travels in one :class:`RunSpec`, which pickles, so the same run function
works in-process, in a ``spawn`` worker process and as a Ray task.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from sb3_gps.algos.mpc_guided import MixingSchedule
    from sb3_gps.trajopt.teacher import TeacherSettings


@dataclass(frozen=True)
class Budget:
    """When a run stops: the first of its limits reached.

    ``sim_steps`` counts *all* simulated env transitions: for the GPS classes ``model.dynamics.simulated_steps``
    (sample rollouts, finite-difference perturbations, line-search candidates, MPC planning), for the SB3
    baselines their env steps (``num_timesteps``), which are all they simulate. This is the "equal simulated-step
    budget" of issue 13. The periodic evaluation episodes are not counted in any budget.

    :param wall_minutes: wall-clock limit of training (initial trajectory planning included, periodic
        evaluations excluded), or ``None``.
    :param sim_steps: simulated-step limit, or ``None``.
    :param max_iterations: iteration limit, or ``None``: GPS iterations (``model.iteration``), for SB3
        baselines their collection phases (``on_rollout_end`` calls: one PPO rollout + update; but only 5 env
        steps of A2C and one of SAC, so an iteration limit is meaningless for those two). The ``smoke`` suite
        uses it to keep GPS and PPO short.
    :raises ValueError: if no limit is set or a limit is not positive.
    """

    wall_minutes: float | None = 45.0
    sim_steps: int | None = None
    max_iterations: int | None = None

    def __post_init__(self) -> None:
        if self.wall_minutes is None and self.sim_steps is None and self.max_iterations is None:
            raise ValueError("a budget needs at least one of wall_minutes, sim_steps, max_iterations")
        for name in ("wall_minutes", "sim_steps", "max_iterations"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"{name} must be positive, got {v}")

    @property
    def wall_seconds(self) -> float | None:
        """The wall-clock limit in seconds, or ``None``."""
        return None if self.wall_minutes is None else 60.0 * self.wall_minutes


@dataclass(frozen=True)
class EvalSettings:
    """The one evaluation every method gets (:mod:`sb3_gps.bench.evaluation`).

    :param seeds: held-out reset seeds of the final evaluation (default 1000..1019; the GPS training
        conditions use seeds 0..n_conditions-1).
    :param max_steps: episode length of the stock return (gymnasium's limit, 1000).
    :param cost_horizon: steps over which the GPS cost is summed (the thesis' T = 500).
    :param periodic_episodes: episodes of each periodic evaluation during training (the first of ``seeds``);
        0 turns periodic evaluation off.
    :param periodic_every_seconds: evaluate when this much training wall-clock has passed since the last
        evaluation (the default: equally dense curves on the wall-clock axis for every method), or ``None``.
    :param periodic_every_steps: evaluate when the env steps have grown by this much, or ``None``.
    :param periodic_every_iterations: evaluate when the iterations (GPS iterations, SB3 rollout phases) have
        grown by this much, or ``None``.
    :param training_start_samples: the thesis' measure beside the held-out seeds: "the average cost of 10
        samples" of the deterministic policy from the training start (0, the default, skips it). The
        episodes start from reset seed ``training_start_seed``'s state (the GPS classes' first condition)
        and differ only by the env's own noise (a thesis model's motor noise), drawn with the reset seeds
        ``training_start_noise_seed, training_start_noise_seed + 1, ...``. With a keep-best rule it is measured
        for the last policy too (``result.json``: ``extra.training_start_last``), before the kept one replaces
        it: the thesis plots each iteration's own policy.
    :param training_start_seed: the reset seed of the training start (0, the GPS classes' default).
    :param training_start_noise_seed: first reset seed of those episodes' noise.
    :param keep_best_seeds: reset seeds on which every method's policy is judged during training to keep its
        best one (:class:`~sb3_gps.callbacks.KeepBestPolicy`; default 2000..2004, apart from the training
        conditions and ``seeds``); empty to evaluate the last policy. Its evaluations count as training time
        and are made at most every ``keep_best_every_seconds`` (and at the end).
    :param keep_best_every_seconds: least wall-clock between two best-policy evaluations, or ``None`` for
        every collection phase.

    Periodic evaluations happen at the end of a collection phase (``on_rollout_end``: after a GPS iteration,
    after an SB3 rollout), when any of the set criteria is met. Their time is not counted as training time.
    """

    seeds: tuple[int, ...] = tuple(range(1000, 1020))
    max_steps: int = 1000
    cost_horizon: int = 500
    periodic_episodes: int = 3
    periodic_every_seconds: float | None = 120.0
    periodic_every_steps: int | None = None
    periodic_every_iterations: int | None = None
    training_start_samples: int = 0
    training_start_seed: int = 0
    training_start_noise_seed: int = 5000
    keep_best_seeds: tuple[int, ...] = tuple(range(2000, 2005))
    keep_best_every_seconds: float | None = 120.0

    def __post_init__(self) -> None:
        if self.training_start_samples < 0:
            raise ValueError(f"training_start_samples must be >= 0, got {self.training_start_samples}")
        if not self.seeds:
            raise ValueError("EvalSettings.seeds is empty")
        if self.cost_horizon > self.max_steps or self.cost_horizon < 1:
            raise ValueError(f"cost_horizon must be in [1, max_steps], got {self.cost_horizon}")
        if self.periodic_episodes < 0:
            raise ValueError(f"periodic_episodes must be >= 0, got {self.periodic_episodes}")
        if set(self.keep_best_seeds) & set(self.seeds):
            raise ValueError("keep_best_seeds overlap the evaluation seeds: the selection would leak into the result")
        for name in (
            "periodic_every_seconds",
            "periodic_every_steps",
            "periodic_every_iterations",
            "keep_best_every_seconds",
        ):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"{name} must be positive or None, got {v}")


@dataclass(frozen=True)
class MPCSettings:
    """MPCGuidedGPS' own settings (:class:`~sb3_gps.algos.mpc_guided.MPCGuidedGPS` and its replanning teacher,
    :class:`~sb3_gps.trajopt.teacher.TeacherSettings`); the defaults are the classes'.

    :param teacher_horizon: the teacher's window ``H``, in steps.
    :param iterations_per_replan: iLQG iterations per replanning.
    :param replan_every: replan every this many steps.
    :param initial_iterations: iLQG iterations of each episode's first window.
    :param teacher_tolerance: relative cost decrease that ends a replanning's iterations (the window iLQG's
        ``tol_rel_cost``), or ``None`` for the run's ``ILQGSettings()`` (what MPCGuidedGPS plans its windows
        with when given no teacher settings, as the benchmark's ``mpcgps`` did before these settings existed).
    :param warm_start_mu: the first ``mu`` of every replanning after an episode's first.
    :param exploration_std: exploration noise, as a fraction of half the control range.
    :param beta_decay: DAgger's mixing decay per iteration.
    :param beta_minimum: the floor of DAgger's mixing probability (0: the policy eventually drives alone).
    :param dual_step_size: the largest change of ``log2 lambda`` per iteration.
    :param executor: where the labelled episodes run (the same labels on each).
    :param workers: worker processes or Ray CPUs of a parallel executor, or ``None`` for its default.
    """

    teacher_horizon: int = 80
    iterations_per_replan: int = 2
    replan_every: int = 2
    initial_iterations: int = 50
    teacher_tolerance: float | None = None
    warm_start_mu: float = 1e-3
    exploration_std: float = 0.05
    beta_decay: float = 0.5
    beta_minimum: float = 0.0
    dual_step_size: float = 1.0
    executor: Literal["serial", "process", "ray"] = "serial"
    workers: int | None = None

    def teacher_settings(self) -> TeacherSettings:
        """The replanning teacher these settings describe.

        :return: the teacher's settings, for ``MPCGuidedGPS(teacher_settings=...)``.
        """
        from sb3_gps.trajopt.ilqg import ILQGSettings
        from sb3_gps.trajopt.teacher import TeacherSettings

        # Without a tolerance the windows keep the iLQG defaults MPCGuidedGPS plans with when given no teacher.
        ilqg = ILQGSettings() if self.teacher_tolerance is None else ILQGSettings(tol_rel_cost=self.teacher_tolerance)
        return TeacherSettings(
            horizon=self.teacher_horizon,
            iterations_per_replan=self.iterations_per_replan,
            ilqg_settings=ilqg,
            warm_start_mu=self.warm_start_mu,
            replan_every=self.replan_every,
            initial_iterations=self.initial_iterations,
        )

    def mixing(self) -> MixingSchedule:
        """DAgger's mixing schedule these settings describe (``MPCGuidedGPS(mixing=...)``)."""
        from sb3_gps.algos.mpc_guided import MixingSchedule

        return MixingSchedule(decay=self.beta_decay, minimum=self.beta_minimum)


@dataclass(frozen=True)
class GPSSettings:
    """Constructor settings shared by the GPS classes in a suite.

    :param n_conditions: training initial states (reset seeds ``0 .. n_conditions-1``).
    :param horizon: trajectory length ``T``.
    :param n_training_states: ConstrainedGPS/VariationalGPS: training states per step and condition.
    :param n_samples: ISGPS and DAgger: guiding samples per condition.
    :param rollouts: policy samples per condition and iteration: ISGPS' ``policy_rollouts``, the
        ``n_rollouts`` of PolicyGradient and DAgger.
    :param cost_weighted_rollouts: CostWeighted's samples per condition and iteration (the thesis: 1000).
    :param hidden: hidden layer sizes of the policy.
    :param policy_fit_iterations: L-BFGS iterations per policy fit.
    :param initial_action_std: sets the temperature (see :class:`~sb3_gps.algos.base.GuidedPolicySearch`),
        and the initial policy noise of the baselines without trajectory distributions; ``None`` (default):
        the classes' own default (the env's declared guiding action std, else 0.1).
    :param mpc: MPCGuidedGPS' own settings (``mpcgps`` runs only).
    """

    n_conditions: int = 4
    horizon: int = 500
    n_training_states: int = 5
    n_samples: int = 5
    rollouts: int = 5
    cost_weighted_rollouts: int = 1000
    hidden: tuple[int, ...] = (50,)
    policy_fit_iterations: int = 100
    initial_action_std: float | None = None
    mpc: MPCSettings = field(default_factory=MPCSettings)


@dataclass(frozen=True)
class PPOHyperparams:
    """``stable_baselines3.PPO`` settings (rl-zoo3 names; see :mod:`sb3_gps.bench.zoo` for the sources).

    :param n_envs: parallel envs (``DummyVecEnv``).
    :param normalize: wrap the envs in ``VecNormalize`` (observations and rewards), as rl-zoo3's ``normalize: true``.
    :param n_timesteps: rl-zoo3's training length; the learning schedule's horizon when the budget is wall-clock.
    :param n_steps: rollout length per env.
    :param batch_size: minibatch size.
    :param gamma: discount.
    :param learning_rate: Adam step size (constant).
    :param ent_coef: entropy bonus.
    :param clip_range: PPO clip.
    :param n_epochs: epochs per update.
    :param gae_lambda: GAE lambda.
    :param max_grad_norm: gradient clip.
    :param vf_coef: value loss weight.
    :param log_std_init: initial log std of the policy, or ``None`` for SB3's default.
    :param ortho_init: orthogonal initialisation.
    :param relu: ReLU activations instead of SB3's tanh.
    :param net_arch: hidden sizes of both the policy and the value network, or ``None`` for SB3's default.
    """

    n_envs: int = 1
    normalize: bool = True
    n_timesteps: int = 1_000_000
    n_steps: int = 2048
    batch_size: int = 64
    gamma: float = 0.99
    learning_rate: float = 3e-4
    ent_coef: float = 0.0
    clip_range: float = 0.2
    n_epochs: int = 10
    gae_lambda: float = 0.95
    max_grad_norm: float = 0.5
    vf_coef: float = 0.5
    log_std_init: float | None = None
    ortho_init: bool = True
    relu: bool = False
    net_arch: tuple[int, ...] | None = None


@dataclass(frozen=True)
class A2CHyperparams:
    """``stable_baselines3.A2C`` settings (rl-zoo3 names).

    :param n_envs: parallel envs.
    :param normalize: ``VecNormalize`` as rl-zoo3's ``normalize: true``.
    :param n_timesteps: rl-zoo3's training length.
    :param n_steps: rollout length per env.
    :param gamma: discount.
    :param learning_rate: RMSprop step size.
    """

    n_envs: int = 1
    normalize: bool = True
    n_timesteps: int = 1_000_000
    n_steps: int = 5
    gamma: float = 0.99
    learning_rate: float = 7e-4


@dataclass(frozen=True)
class SACHyperparams:
    """``stable_baselines3.SAC`` settings (rl-zoo3 names).

    :param n_timesteps: rl-zoo3's training length.
    :param learning_starts: random steps before learning.
    :param gamma: discount.
    :param learning_rate: Adam step size.
    :param buffer_size: replay buffer size.
    :param batch_size: minibatch size.
    """

    n_timesteps: int = 1_000_000
    learning_starts: int = 10_000
    gamma: float = 0.99
    learning_rate: float = 3e-4
    buffer_size: int = 1_000_000
    batch_size: int = 256


@dataclass(frozen=True)
class RunSpec:
    """Everything one run needs; its directory is ``out / suite / env / label / f"seed{seed}"`` (:attr:`label`).

    :param suite: suite name.
    :param env_id: Gymnasium env id.
    :param algo: registered algorithm name (:data:`sb3_gps.bench.registry.ALGORITHMS`).
    :param seed: the run's seed.
    :param budget: when training stops.
    :param evaluation: the evaluation settings.
    :param gps: GPS constructor settings (ignored by the SB3 baselines).
    :param train_on_gps_cost: train an SB3 baseline on ``-(GPS cost)`` instead of the stock reward (its runs
        get their own directories, :attr:`label`); GPS runs leave it off.
    :param train_gps_on_stock_cost: train a GPS-family run on minus the stock reward
        (:class:`~sb3_gps.costs.stock.StockRewardCost`, ``cost="stock"``) instead of the GPS classes' default
        cost: the mirror of :attr:`train_on_gps_cost`, so that both families can be compared on either
        objective. Its runs get their own directories (``ALGO-stockcost``); SB3 runs leave it off. Its
        evaluation still reports the stock return and the default GPS cost.
    :param out: the benchmark's root directory.
    :param progress: show a progress bar over the run's budget (in-process runs).
    :param threads: torch and GPS simulation threads of the run; ``None`` (in-process runs) uses every core,
        the parallel executors set 1.
    :param variant: a point of the suite's sweep axis (e.g. ``"h5"`` for 5 hidden units), appended to the
        label; empty for suites without one.
    :param plan_cache: GPS-family runs load and store their planned initial distributions in
        :attr:`plan_cache_dir`, shared by every run under ``out`` (the cache's keys hold every setting that
        determines a plan, so sharing is safe); a loaded plan is charged its planning time and steps.
    :param checkpoint_every_seconds: a resumable algorithm's run (``AlgoSpec.resumable``) replaces its
        ``checkpoint.zip`` between collection phases once this many training seconds have passed since the
        last (a GPS run: after every iteration whatever this is), so that an interrupted run resumes
        (:mod:`sb3_gps.bench.checkpoint`); ``None``: no checkpoints (an interrupted run starts again).
    """

    suite: str
    env_id: str
    algo: str
    seed: int
    budget: Budget
    evaluation: EvalSettings = field(default_factory=EvalSettings)
    gps: GPSSettings = field(default_factory=GPSSettings)
    train_on_gps_cost: bool = False
    train_gps_on_stock_cost: bool = False
    out: Path = Path("runs/bench")
    progress: bool = False
    threads: int | None = None
    variant: str = ""
    plan_cache: bool = True
    checkpoint_every_seconds: float | None = 600.0

    @property
    def plan_cache_dir(self) -> Path | None:
        """The shared folder of planned initial distributions, or ``None`` without :attr:`plan_cache`."""
        return Path(self.out) / "plan_cache" if self.plan_cache else None

    @property
    def label(self) -> str:
        """The algorithm as reported: its name, with ``-gpscost`` when an SB3 run is trained on ``-(GPS cost)``,
        ``-stockcost`` when a GPS run is trained on minus the stock reward, and the sweep point (``-h5``) in a
        suite with a sweep axis."""
        label = self.algo
        if self.train_on_gps_cost:
            label += "-gpscost"
        if self.train_gps_on_stock_cost:
            label += "-stockcost"
        return f"{label}-{self.variant}" if self.variant else label

    @property
    def key(self) -> str:
        """``suite/env/label/seedN``: the run's identity and relative directory (:attr:`label`)."""
        return f"{self.suite}/{self.env_id}/{self.label}/seed{self.seed}"

    @property
    def run_dir(self) -> Path:
        """The run's deterministic directory."""
        return Path(self.out) / self.key

    @property
    def result_path(self) -> Path:
        """The result JSON, written atomically when the run has finished."""
        return self.run_dir / "result.json"
