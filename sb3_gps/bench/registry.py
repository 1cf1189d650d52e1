"""Typed registries of the benchmark's algorithms and suites.

An algorithm is one :class:`AlgoSpec` (a name, a family and a builder that makes the model for a run); a
suite is one :class:`Suite`. Later baselines (PolicyGradient, DAgger, CostWeighted, TBDP) and the
``fig5.4``/``fig5.5`` suites are one :func:`register_algorithm` / :func:`register_suite` call each.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Literal, TypeVar

from stable_baselines3 import A2C, PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from sb3_gps.algos import (
    ISGPS,
    TBDP,
    ConstrainedGPS,
    CostWeighted,
    DAgger,
    MPCGuidedGPS,
    PolicyGradient,
    VariationalGPS,
)
from sb3_gps.bench.config import (
    A2CHyperparams,
    Budget,
    EvalSettings,
    GPSSettings,
    MPCSettings,
    PPOHyperparams,
    RunSpec,
    SACHyperparams,
)
from sb3_gps.bench.wrappers import GPSCostReward
from sb3_gps.bench.zoo import A2C_ZOO, PPO_ZOO, SAC_ZOO

logger = logging.getLogger(__name__)

Builder = Callable[[RunSpec, str | None], BaseAlgorithm]
"""``(run, tensorboard_log) -> model``: makes a run's model, not yet trained."""


@dataclass(frozen=True)
class AlgoSpec:
    """A registered algorithm.

    :param name: the CLI name.
    :param family: ``"gps"`` (counts its own simulated steps) or ``"sb3"`` (model-free: sim steps = env steps).
    :param description: one line for ``list``.
    :param build: makes the model of a run.
    :param resumable: its runs checkpoint between collection phases and an interrupted run resumes from its
        checkpoint (:mod:`sb3_gps.bench.checkpoint`: the model's ``save``/``load`` keeps all it trains on);
        otherwise an interrupted run starts again.
    """

    name: str
    family: Literal["gps", "sb3"]
    description: str
    build: Builder
    resumable: bool = False


@dataclass(frozen=True)
class ThesisBar:
    """A pass mark that a suite's thesis runs must reach (issue 35), checked by ``sb3-gps-bench report`` from
    each run's ``extra.thesis`` (:func:`sb3_gps.bench.runner.thesis_record`).

    A run passes when its deterministic policy, in the episodes from the training start that differ only by the
    motor noise, passes the env's health check at every step in at least ``min_healthy_fraction`` of them and
    its mean cost is at most ``max_cost_ratio`` times the reference's.

    :param algos: the registered algorithms the mark binds (the others are reported without a verdict).
    :param reference: ``"initial_example"`` (the DDP nominal's cost) or ``"guiding_samples"`` (the mean cost
        of the guiding distribution's samples in the env).
    :param max_cost_ratio: the largest mean cost, as a multiple of the reference's.
    :param min_healthy_fraction: the smallest fraction of episodes healthy at every step.
    :raises ValueError: for a non-positive ratio or a fraction outside ``[0, 1]``.
    """

    algos: tuple[str, ...]
    reference: Literal["initial_example", "guiding_samples"]
    max_cost_ratio: float
    min_healthy_fraction: float = 0.9

    def __post_init__(self) -> None:
        if not self.max_cost_ratio > 0.0:
            raise ValueError(f"max_cost_ratio must be positive, got {self.max_cost_ratio}")
        if not 0.0 <= self.min_healthy_fraction <= 1.0:
            raise ValueError(f"min_healthy_fraction must be in [0, 1], got {self.min_healthy_fraction}")


@dataclass(frozen=True)
class EnvSettings:
    """One env's settings where they differ from its suite's (:attr:`Suite.per_env`): Reacher's 50-step and
    Pusher's 100-step episodes beside the pendulums' 1000 in one suite, for instance.

    :param env_id: the env.
    :param gps: the GPS constructor settings of the env's runs in place of :attr:`Suite.gps`, or ``None`` for
        the suite's.
    :param evaluation: the evaluation settings of the env's runs in place of :attr:`Suite.evaluation`, or
        ``None`` for the suite's.
    """

    env_id: str
    gps: GPSSettings | None = None
    evaluation: EvalSettings | None = None


@dataclass(frozen=True)
class Suite:
    """A registered benchmark suite: the runs are ``envs x algos x seeds``.

    :param name: the CLI name.
    :param description: one line for ``list``.
    :param envs: env ids.
    :param algos: registered algorithm names.
    :param seeds: default number of seeds (``0 .. seeds-1``).
    :param budget: default budget of each run.
    :param evaluation: the evaluation settings.
    :param gps: GPS constructor settings.
    :param hidden_sweep: a sweep axis over the policy's hidden units: each size is a run of its own
        (``gps.hidden = (h,)``, label suffix ``-hH``); empty (default) for no sweep.
    :param bars: the pass marks its runs are checked against in the report (:class:`ThesisBar`); empty
        (default) for none.
    :param per_env: settings of single envs that replace ``gps`` or ``evaluation`` for that env's runs
        (:class:`EnvSettings`, at most one per env); empty (default) for the suite's everywhere. The
        hidden-unit sweep applies on top of an env's own GPS settings.
    :raises ValueError: if ``per_env`` names an env twice.
    """

    name: str
    description: str
    envs: tuple[str, ...]
    algos: tuple[str, ...]
    seeds: int = 1
    budget: Budget = field(default_factory=Budget)
    evaluation: EvalSettings = field(default_factory=EvalSettings)
    gps: GPSSettings = field(default_factory=GPSSettings)
    hidden_sweep: tuple[int, ...] = ()
    bars: tuple[ThesisBar, ...] = ()
    per_env: tuple[EnvSettings, ...] = ()

    def __post_init__(self) -> None:
        ids = [e.env_id for e in self.per_env]
        if len(set(ids)) != len(ids):
            raise ValueError(f"suite {self.name!r}: per_env names an env more than once: {ids}")

    def _override(self, env_id: str) -> EnvSettings | None:
        return next((e for e in self.per_env if e.env_id == env_id), None)

    def gps_for(self, env_id: str) -> GPSSettings:
        """The GPS settings of ``env_id``'s runs: its :attr:`per_env` entry's, else :attr:`gps`.

        :param env_id: the env.
        """
        o = self._override(env_id)
        return self.gps if o is None or o.gps is None else o.gps

    def evaluation_for(self, env_id: str) -> EvalSettings:
        """The evaluation settings of ``env_id``'s runs: its :attr:`per_env` entry's, else :attr:`evaluation`.

        :param env_id: the env.
        """
        o = self._override(env_id)
        return self.evaluation if o is None or o.evaluation is None else o.evaluation


ALGORITHMS: dict[str, AlgoSpec] = {}
"""Registered algorithms by name."""

SUITES: dict[str, Suite] = {}
"""Registered suites by name."""


def register_algorithm(spec: AlgoSpec) -> AlgoSpec:
    """Add an algorithm (replacing one of the same name).

    :param spec: the algorithm.
    :return: ``spec``.
    """
    ALGORITHMS[spec.name] = spec
    return spec


def register_suite(suite: Suite) -> Suite:
    """Add a suite (replacing one of the same name) after checking its algorithms exist.

    :param suite: the suite.
    :return: ``suite``.
    :raises KeyError: for an unregistered algorithm.
    """
    missing = [a for a in suite.algos if a not in ALGORITHMS]
    if missing:
        raise KeyError(f"suite {suite.name!r} names unregistered algorithms {missing}")
    SUITES[suite.name] = suite
    return suite


# ---------------------------------------------------------------------- GPS and baseline builders
def _common(run: RunSpec, tensorboard_log: str | None) -> dict[str, Any]:
    """The :class:`~sb3_gps.algos.base.GuidedPolicySearch` settings every GPS class and baseline takes."""
    g = run.gps
    return {
        "n_conditions": g.n_conditions,
        "horizon": g.horizon,
        "seed": run.seed,
        "initial_action_std": g.initial_action_std,
        "policy_fit_iterations": g.policy_fit_iterations,
        "policy_kwargs": {"net_arch": list(g.hidden)},
        "tensorboard_log": tensorboard_log,
        "n_threads": run.threads,
        "plan_cache": run.plan_cache_dir,
        # None: the class' default cost (the locomotion cost where one exists, the stock reward elsewhere).
        "cost": "stock" if run.train_gps_on_stock_cost else None,
    }


def _build_cgps(run: RunSpec, tensorboard_log: str | None) -> BaseAlgorithm:
    return ConstrainedGPS(
        "MlpPolicy", run.env_id, n_training_states=run.gps.n_training_states, **_common(run, tensorboard_log)
    )


#: VariationalGPS' fixed policy action std in the benchmark, as a fraction of half the control range. The class'
#: default, the bound's maximizer at the initial distributions (their mean action variance), is 0.23 on the thesis
#: swimmer against a median q_i action std of 0.12: the E-step's ``-log pi`` term is then too weak against the
#: cost to pull q_i toward what the policy reproduces, and the policy never tracked q_i
#: (``benchmarks/results/bench/fig5.5/README.md``).
VGPS_POLICY_ACTION_STD = 0.05
#: The thesis anneals ``alpha`` from 1 to 0.1 "by the 50th iteration" (§5.3.4).
VGPS_ANNEAL_ITERATIONS = 50
#: The fewest L-BFGS iterations of VariationalGPS' M-step in the benchmark. Its M-step is the whole policy update
#: (Algorithm 2 line 4, "standard nonlinear optimization"); at the suites' 100 the thesis swimmer's residual
#: ``|mu_pi - mu_q|`` fell by about 2 % an iteration and had not reached the 0.066 at which the policy first
#: tracked q_i, which 300 reached by iteration 8 (0.5 s per 100 iterations against 8 s of E-step).
VGPS_POLICY_FIT_ITERATIONS = 300


def _build_vgps(run: RunSpec, tensorboard_log: str | None) -> BaseAlgorithm:
    # A run capped below the thesis' 50 iterations (the reduced-scale fig5.5) reaches alpha_K at half its cap, so
    # that its last iterations fit the policy at the final, least risk-seeking cost scale.
    cap = run.budget.max_iterations
    anneal = VGPS_ANNEAL_ITERATIONS if cap is None else min(VGPS_ANNEAL_ITERATIONS, max(cap // 2, 1))
    common = _common(run, tensorboard_log)
    common["policy_fit_iterations"] = max(run.gps.policy_fit_iterations, VGPS_POLICY_FIT_ITERATIONS)
    return VariationalGPS(
        "MlpPolicy",
        run.env_id,
        n_training_states=run.gps.n_training_states,
        policy_action_std=VGPS_POLICY_ACTION_STD,
        anneal_iterations=anneal,
        marginals_with_motor_noise=True,
        **common,
    )


@dataclass(frozen=True)
class ISGPSVariant:
    """The ISGPS flags of one registered variant (the thesis' ablations and prior methods of Fig. 5.4).

    :param regularized: keep the ``-w_r log Z`` regularizer.
    :param guided: guiding samples in the objective.
    :param restart_distribution: the restart-distribution ablation.
    :param pretraining: what the start fits (see :class:`~sb3_gps.algos.importance.ISGPS`).
    :param adaptive_guiding: re-optimize the guiding distributions each iteration (adapted ISGPS).
    :param adaptive_samples: samples of each re-optimized guiding distribution (``None``: ``n_samples``).
    """

    regularized: bool = True
    guided: bool = True
    restart_distribution: bool = False
    pretraining: Literal["guiding", "example", "none"] | None = None
    adaptive_guiding: bool = False
    adaptive_samples: int | None = None


def _isgps_builder(variant: ISGPSVariant) -> Builder:
    def build(run: RunSpec, tensorboard_log: str | None) -> BaseAlgorithm:
        g = run.gps
        return ISGPS(
            "MlpPolicy",
            run.env_id,
            n_samples=g.n_samples,
            policy_rollouts=g.rollouts,
            **asdict(variant),  # the fields are ISGPS' parameter names
            **_common(run, tensorboard_log),
        )

    return build


def _build_pg(run: RunSpec, tensorboard_log: str | None) -> BaseAlgorithm:
    return PolicyGradient("MlpPolicy", run.env_id, n_rollouts=run.gps.rollouts, **_common(run, tensorboard_log))


def _build_cost_weighted(run: RunSpec, tensorboard_log: str | None) -> BaseAlgorithm:
    return CostWeighted(
        "MlpPolicy", run.env_id, n_rollouts=run.gps.cost_weighted_rollouts, **_common(run, tensorboard_log)
    )


def _dagger_builder(weighted: bool) -> Builder:
    def build(run: RunSpec, tensorboard_log: str | None) -> BaseAlgorithm:
        g = run.gps
        return DAgger(
            "MlpPolicy",
            run.env_id,
            n_guiding_samples=g.n_samples,
            n_rollouts=g.rollouts,
            weighted=weighted,
            **_common(run, tensorboard_log),
        )

    return build


def _build_tbdp(run: RunSpec, tensorboard_log: str | None) -> BaseAlgorithm:
    return TBDP("MlpPolicy", run.env_id, **_common(run, tensorboard_log))


# ---------------------------------------------------------------------- SB3 builders
H = TypeVar("H")


def _zoo(table: dict[str, H], env_id: str, default: H, name: str) -> H:
    """The rl-zoo3 entry of ``env_id``, or SB3's defaults (with a warning) for an env the table lacks."""
    if env_id not in table:
        logger.warning("no rl-zoo3 %s hyperparameters for %s in sb3_gps.bench.zoo; using SB3's defaults", name, env_id)
        return default
    return table[env_id]


def _vec_env(run: RunSpec, n_envs: int, normalize: bool, gamma: float) -> VecEnv:
    wrapper = GPSCostReward if run.train_on_gps_cost else None
    venv = make_vec_env(run.env_id, n_envs=n_envs, seed=run.seed, wrapper_class=wrapper)
    return VecNormalize(venv, gamma=gamma) if normalize else venv


def _build_ppo(run: RunSpec, tensorboard_log: str | None) -> BaseAlgorithm:
    import torch as th

    h = _zoo(PPO_ZOO, run.env_id, PPOHyperparams(), "PPO")
    policy_kwargs: dict[str, Any] = {"ortho_init": h.ortho_init}
    if h.log_std_init is not None:
        policy_kwargs["log_std_init"] = h.log_std_init
    if h.relu:
        policy_kwargs["activation_fn"] = th.nn.ReLU
    if h.net_arch is not None:
        policy_kwargs["net_arch"] = {"pi": list(h.net_arch), "vf": list(h.net_arch)}
    return PPO(
        "MlpPolicy",
        _vec_env(run, h.n_envs, h.normalize, h.gamma),
        n_steps=h.n_steps,
        batch_size=h.batch_size,
        gamma=h.gamma,
        learning_rate=h.learning_rate,
        ent_coef=h.ent_coef,
        clip_range=h.clip_range,
        n_epochs=h.n_epochs,
        gae_lambda=h.gae_lambda,
        max_grad_norm=h.max_grad_norm,
        vf_coef=h.vf_coef,
        policy_kwargs=policy_kwargs,
        tensorboard_log=tensorboard_log,
        seed=run.seed,
        device="cpu",
    )


def _build_a2c(run: RunSpec, tensorboard_log: str | None) -> BaseAlgorithm:
    h = _zoo(A2C_ZOO, run.env_id, A2CHyperparams(), "A2C")
    return A2C(
        "MlpPolicy",
        _vec_env(run, h.n_envs, h.normalize, h.gamma),
        n_steps=h.n_steps,
        gamma=h.gamma,
        learning_rate=h.learning_rate,
        tensorboard_log=tensorboard_log,
        seed=run.seed,
        device="cpu",
    )


def _build_sac(run: RunSpec, tensorboard_log: str | None) -> BaseAlgorithm:
    h = _zoo(SAC_ZOO, run.env_id, SACHyperparams(), "SAC")
    return SAC(
        "MlpPolicy",
        _vec_env(run, 1, False, h.gamma),
        learning_starts=h.learning_starts,
        gamma=h.gamma,
        learning_rate=h.learning_rate,
        buffer_size=h.buffer_size,
        batch_size=h.batch_size,
        tensorboard_log=tensorboard_log,
        seed=run.seed,
        device="cpu",
    )


def _build_mpcgps(run: RunSpec, tensorboard_log: str | None) -> BaseAlgorithm:
    m = run.gps.mpc
    return MPCGuidedGPS(
        "MlpPolicy",
        run.env_id,
        teacher_settings=m.teacher_settings(),
        exploration_std=m.exploration_std,
        mixing=m.mixing(),
        dual_step_size=m.dual_step_size,
        executor=m.executor,
        n_workers=m.workers,
        **_common(run, tensorboard_log),
    )


register_algorithm(AlgoSpec("cgps", "gps", "ConstrainedGPS (thesis §5.4)", _build_cgps))
register_algorithm(
    AlgoSpec(
        "mpcgps",
        "gps",
        "MPCGuidedGPS: DAgger on a replanning soft-iLQG teacher (§5.2 adaptive)",
        _build_mpcgps,
        resumable=True,
    )
)
register_algorithm(AlgoSpec("vgps", "gps", "VariationalGPS (thesis §5.3)", _build_vgps))
register_algorithm(
    AlgoSpec("isgps", "gps", "ISGPS, importance-sampled GPS (thesis §5.2)", _isgps_builder(ISGPSVariant()))
)
register_algorithm(
    AlgoSpec(
        "isgps-unregularized",
        "gps",
        "ISGPS without the -w_r log Z regularizer (Fig. 5.4 ablation)",
        _isgps_builder(ISGPSVariant(regularized=False)),
    )
)
register_algorithm(
    AlgoSpec(
        "isgps-nonguided",
        "gps",
        "ISGPS pretrained on the guiding samples, which then stay out of the objective (Fig. 5.4 ablation)",
        _isgps_builder(ISGPSVariant(guided=False, pretraining="guiding")),
    )
)
register_algorithm(
    AlgoSpec(
        "isgps-restart",
        "gps",
        "ISGPS with the guiding samples' states as restart distributions (Fig. 5.4 ablation)",
        _isgps_builder(ISGPSVariant(restart_distribution=True)),
    )
)
register_algorithm(
    AlgoSpec(
        "single-example",
        "gps",
        "policy fit to the single initial example, then importance sampling without guiding samples (Fig. 5.4)",
        _isgps_builder(ISGPSVariant(guided=False, pretraining="example")),
    )
)
register_algorithm(
    AlgoSpec(
        "isgps-adapted",
        "gps",
        "ISGPS with adaptive guiding distributions, 10 adaptive samples per iteration (Fig. 5.5)",
        _isgps_builder(ISGPSVariant(adaptive_guiding=True, adaptive_samples=10)),
    )
)
register_algorithm(AlgoSpec("pg", "gps", "PolicyGradient: GPOMDP with a baseline (Fig. 5.4)", _build_pg))
register_algorithm(AlgoSpec("dagger", "gps", "DAgger, the DDP controller as expert (Fig. 5.4)", _dagger_builder(False)))
register_algorithm(
    AlgoSpec(
        "dagger-weighted",
        "gps",
        "weighted DAgger: pairs weighted by their density under the guiding distribution (Fig. 5.5)",
        _dagger_builder(True),
    )
)
register_algorithm(
    AlgoSpec(
        "cost-weighted", "gps", "CostWeighted, PoWER-like reweighting by exp(-cost) (Fig. 5.5)", _build_cost_weighted
    )
)
register_algorithm(AlgoSpec("tbdp", "gps", "TBDP: nearest-neighbour lookup over the DDP controllers", _build_tbdp))
register_algorithm(AlgoSpec("ppo", "sb3", "SB3 PPO, rl-zoo3 hyperparameters", _build_ppo, resumable=True))
register_algorithm(AlgoSpec("a2c", "sb3", "SB3 A2C, rl-zoo3 hyperparameters", _build_a2c, resumable=True))
register_algorithm(AlgoSpec("sac", "sb3", "SB3 SAC, rl-zoo3 hyperparameters", _build_sac, resumable=True))

GPS_ALGOS = ("cgps", "vgps", "isgps")
STOCK_ENVS = ("Swimmer-v5", "Hopper-v5", "Walker2d-v5")

register_suite(
    Suite(
        name="smoke",
        description="every GPS algorithm and PPO for a few iterations on Swimmer-v5 (<= 10 min on 2 cores)",
        envs=("Swimmer-v5",),
        algos=(*GPS_ALGOS, "ppo"),
        seeds=1,
        budget=Budget(wall_minutes=2.5, max_iterations=3),
        evaluation=EvalSettings(seeds=tuple(range(1000, 1005)), periodic_episodes=2, periodic_every_iterations=1),
        gps=GPSSettings(n_conditions=1, horizon=100, n_training_states=3, n_samples=3, policy_fit_iterations=50),
    )
)
register_suite(
    Suite(
        name="vs-ppo",
        description="GPS vs SB3 PPO, SAC, A2C (rl-zoo3) and our policy gradient on stock envs, equal wall-clock "
        "budget (45 min a run)",
        envs=STOCK_ENVS,
        algos=(*GPS_ALGOS, "mpcgps", "ppo", "sac", "a2c", "pg"),
        seeds=1,
        budget=Budget(wall_minutes=45.0),
    )
)
VS_PPO_SIM_STEPS = 20_000_000
"""Simulated-step budget of ``vs-ppo-sim``. Provisional: a guess at what a 45-minute GPS run simulates
(MPC planning and finite differences dominate; the smoke suite's ISGPS simulates 0.6 M steps at 1 condition
and T = 100). Set it from the ``sim_steps`` the ``vs-ppo`` GPS runs report once they exist."""
register_suite(
    Suite(
        name="vs-ppo-sim",
        description=f"as vs-ppo at an equal simulated-step budget ({VS_PPO_SIM_STEPS:.0e} simulated steps a run)",
        envs=STOCK_ENVS,
        algos=(*GPS_ALGOS, "mpcgps", "ppo", "sac", "a2c", "pg"),
        seeds=1,
        budget=Budget(wall_minutes=None, sim_steps=VS_PPO_SIM_STEPS),
    )
)

MODEL_ENVS = ("Reacher-v5", "InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Pusher-v5")
"""The envs of the head-to-head where the model should win (issue 36): short episodes from reset states that
differ in what matters (Reacher's target and Pusher's object and goal are drawn at every reset; the pendulums
start near their unstable upright equilibrium) and exactly known MuJoCo dynamics. Reacher's and Pusher's stock
rewards are smooth distance and control terms; the pendulums' is an alive bonus, whose cost
(:class:`~sb3_gps.costs.stock.StockRewardCost`) has no gradient inside the healthy range but its barrier's."""
MODEL_ENV_SETTINGS = (
    # The stock episodes (gymnasium's TimeLimit): Reacher 50 steps, Pusher 100. MPCGuidedGPS' labelled
    # episodes run `horizon` steps on the unwrapped env, and the benchmark's evaluation steps the unwrapped
    # env up to `max_steps` (sb3_gps.evaluation.rollout_in_env), so neither would stop at the TimeLimit: both
    # are set to the stock episode here, so that training covers the states of the stock episode and the
    # "stock return" is the return of that episode. The pendulums keep the defaults (1000-step episodes,
    # MPCGuidedGPS' own default horizon; the GPS cost over the first 500 steps). InvertedPendulum's teacher
    # plans 20-step windows (0.8 s): with the default 80 (3.2 s, chosen for the walkers' landings) its plans
    # under the default cost drop the pole within 70 steps (see MODEL_ALGOS). InvertedDoublePendulum's
    # teacher plans 20-step windows too, replans every step with 5 iterations, and explores with 0.02 of the
    # half range: with the defaults (80 steps, 2 iterations every 2 steps, 0.05) it fell within 20 steps.
    EnvSettings("Reacher-v5", gps=GPSSettings(horizon=50), evaluation=EvalSettings(max_steps=50, cost_horizon=50)),
    EnvSettings("Pusher-v5", gps=GPSSettings(horizon=100), evaluation=EvalSettings(max_steps=100, cost_horizon=100)),
    EnvSettings("InvertedPendulum-v5", gps=GPSSettings(horizon=1000, mpc=MPCSettings(teacher_horizon=20))),
    EnvSettings(
        "InvertedDoublePendulum-v5",
        gps=GPSSettings(
            horizon=1000,
            mpc=MPCSettings(teacher_horizon=20, iterations_per_replan=5, replan_every=1, exploration_std=0.02),
        ),
    ),
)
"""Per-env settings of ``vs-ppo-model`` and ``vs-ppo-model-sim``: each env's GPS horizon and evaluated episode
are its stock episode."""
MODEL_ALGOS = ("mpcgps", "ppo", "sac", "a2c")
"""``vs-ppo-model``'s algorithms. The GPS class is MPCGuidedGPS on all four envs: their reset distributions
matter (a new target or goal and object position at every reset, or a random start near an unstable
equilibrium), and its replanning teacher labels the states the policy actually visits from any reset, while
the fixed guiding distributions of ConstrainedGPS, VariationalGPS and ISGPS cover only their few training
conditions' neighbourhoods.

Measured when the suite was added (2026-12-24, reset seeds 1000-1001, the class' default ``TeacherSettings``,
exploration noise 0.05): under the default cost the teacher alone scored -3.3 and -3.7 on Reacher (zero
actions: -11.8, -11.0) and -35.3 on Pusher (zero actions: -54.6), but dropped InvertedPendulum's pole after 10
and 14 steps and InvertedDoublePendulum's after 11 and 12 (zero actions: 27 and 22 steps, 11 and 11), while
the same teacher on InvertedPendulum with a quadratic cost (as in ``tests/test_mpc_guided.py``) balanced it for
all 1000 steps.

Why, and the fix (2026-12-24, measured with the suite's teacher, its ``ILQGSettings()`` windows, reset seeds
1000-1004 and noise 0.05 on the true env). (1) Numerical: a control the box QP put on its *upper* bound was
differenced with ``u + eps``, which MuJoCo clamps, so ``B`` had a zero column there; with no control cost
``Q~_uu = B^T (V_xx + mu I) B`` was then singular for every ``mu`` and the windows failed ("mu exceeded").
``MujocoDynamics.linearize`` and ``StockRewardCost.evaluate`` now difference such controls into the box
(:func:`~sb3_gps.dynamics.mujoco.control_fd_directions`); no backward pass fails any more, but alone this kept
the pole up for 25, 25, 16, 6 and 11 steps (37 to 77 with 20-step windows). (2) InvertedPendulum's
alive bonus is flat while the pole is healthy and says nothing about the cart's rail, so its default cost
(:func:`~sb3_gps.costs.stock.default_cost`) gets a barrier from upright on, a rail barrier and a control term,
and its teacher plans 20-step windows (:data:`MODEL_ENV_SETTINGS`). InvertedPendulum, steps kept up: before
6, 20, 8, 24, 15; with both changes 1000 on all five seeds (about 10 s an episode on one core); with the new
cost but 80-step windows 41, 30, 28, 65, 36. InvertedDoublePendulum (its default cost is unchanged): before 12,
11, 10, 15, 14 steps (returns 101, 91, 82, 128, 119), after 18, 15, 14, 8, 10 (156, 128, 119, 63, 82) with no
failed window; it is not solved: without noise, 20-step windows and a rail barrier ``x^2`` it stays up for
1000 steps (returns 9358 and 9359, seeds 1000-1001: the ceiling, about 9.36 a step), but with the noise it
falls within 50 steps at two iterations per replanning (144 steps on seed 1000 at 20 iterations). Reacher and
Pusher (seeds 1000-1001, stock episodes) are unchanged: Reacher -3.65 and -2.72 before and after, Pusher -33.9
and -36.5 before, -33.9 and -35.5 after.

InvertedDoublePendulum, second pass (2026-12-24, the same protocol, ad hoc script on one core, steps kept up
out of 300). Its reward's alive bonus is a step in the tip height, the cost's only gradient toward upright is
``(y - 2)^2``, and nothing keeps the cart off the rail's ends, where it stops and the pole falls (many falls
end with ``|x|`` near 1). Its default cost therefore gains the rail barrier ``x^2``
(:func:`~sb3_gps.costs.stock.default_cost`). With it and 20-step windows, seeds 1000-1001: noise 0, 2
iterations every step: 300 and 300; noise 0.05: 13 and 22 (5 iterations: 49 and 43); noise 0.02, 2
iterations: 119 and 184. Noise 0.02 and 5 iterations every step (the suite's setting), seeds 1000-1005: 300,
300, 16, 15, 271, 119, at about 7 labelled states a second. Worse on seeds 1000-1003, 150 or 300 steps: 40-step
windows (9 and 10 on seeds 1002-1003 even without noise), a rail weight of 10 or 100, replanning every 2
steps, barriers on the hinge angles, on the cart's velocity or on the hinge velocities (the last fell within
20 steps on all four), and a barrier on the tip height below 1.2 or 1.1 (weight 10 or 100: within 16 steps).
Control terms were no better: ``0.01 |u|^2`` gave 300, 12, 149, 144, and ``0.1 |u|^2`` 21, 300, 300, 169, 71, 18
on seeds 1000-1005. A trace of seed 1002 shows why the noise matters: the plans answer a 0.02 perturbation with
actions near the bounds (gear 500) and the hinges reach 5 rad/s within three steps, and every added
curvature toward upright made that sooner, not later; this is not understood. So the teacher is not solved
under exploration noise: it keeps the pole up for a whole window from about half the starts, and the
suite's row shows what a policy fit to its labels does."""

register_suite(
    Suite(
        name="vs-ppo-model",
        description="MPCGuidedGPS vs SB3 PPO, SAC, A2C (rl-zoo3) where the model should win: Reacher, Pusher and "
        "the inverted pendulums, equal wall-clock budget (15 min a run)",
        envs=MODEL_ENVS,
        algos=MODEL_ALGOS,
        seeds=2,
        budget=Budget(wall_minutes=15.0),
        per_env=MODEL_ENV_SETTINGS,
    )
)
VS_PPO_MODEL_SIM_STEPS = 5_000_000
"""Simulated-step budget of ``vs-ppo-model-sim``. Provisional: scaled from ``vs-ppo``'s MPCGuidedGPS on
Swimmer-v5, which simulated 13.3 M steps in its 46 minutes (about 4.3 M in 15), for want of a measurement on
these envs. Set it from the ``sim_steps`` the ``vs-ppo-model`` MPCGuidedGPS runs report once they exist."""
register_suite(
    Suite(
        name="vs-ppo-model-sim",
        description=f"as vs-ppo-model at an equal simulated-step budget ({VS_PPO_MODEL_SIM_STEPS:.0e} simulated "
        "steps a run)",
        envs=MODEL_ENVS,
        algos=MODEL_ALGOS,
        seeds=2,
        budget=Budget(wall_minutes=None, sim_steps=VS_PPO_MODEL_SIM_STEPS),
        per_env=MODEL_ENV_SETTINGS,
    )
)
LONG_RUN_MPC = MPCSettings(
    teacher_horizon=80,
    iterations_per_replan=24,
    replan_every=4,
    initial_iterations=50,
    teacher_tolerance=1e-3,
    warm_start_mu=1e-3,
    exploration_std=0.05,
    beta_decay=0.5,
    dual_step_size=0.1,
    executor="process",
    workers=2,
)
"""MPCGuidedGPS' settings of the Walker2d-v5 long run (``benchmarks/results/gps/walker2d_long_seed0``: its
command line, and ``benchmarks/train_mpc_gps.py``'s defaults for the rest)."""
register_suite(
    Suite(
        name="vs-ppo-long",
        description="MPCGuidedGPS with the long run's settings vs SB3 PPO and SAC (rl-zoo3) on Walker2d-v5, "
        "180 min a run (checkpointed: an interrupted run resumes)",
        envs=("Walker2d-v5",),
        algos=("mpcgps", "ppo", "sac"),
        seeds=1,
        budget=Budget(wall_minutes=180.0),
        gps=GPSSettings(n_conditions=2, horizon=1000, hidden=(64, 64), policy_fit_iterations=100, mpc=LONG_RUN_MPC),
    )
)

THESIS_ENVS = ("sb3_gps/ThesisSwimmer-v0", "sb3_gps/ThesisHopper-v0", "sb3_gps/ThesisWalker2d-v0")
"""The thesis models (:mod:`sb3_gps.envs.thesis_models`) of the fig5.4 and fig5.5 suites."""
THESIS_EVALUATION = EvalSettings(
    seeds=tuple(range(1000, 1010)),
    max_steps=500,
    cost_horizon=500,
    periodic_episodes=2,
    periodic_every_seconds=None,
    periodic_every_iterations=5,
    training_start_samples=10,
)
"""The thesis' evaluation (10 samples from the training start, noise of the policy removed, T = 500) beside
10 held-out reset seeds; the stock return is then over the same 500 steps."""
THESIS_BUDGET = Budget(wall_minutes=30.0, max_iterations=40)
"""Reduced scale of a fig5.4/fig5.5 run (the thesis plots up to ~100 iterations): 40 iterations or 30 minutes,
whichever comes first. The wall budget includes the initial DDP planning, which a run that loads its plans
from the cache is charged too (447 s on the thesis swimmer at T = 500, planned on one core). On that swimmer
(fig5.4, 2026-12-21) ISGPS iterations took about 10 s, so 40 iterations ended its runs after about 15 minutes;
DAgger's grow with its aggregated data (65 s at iteration 35), and the 30 minutes ended those first."""

register_suite(
    Suite(
        name="fig5.4",
        description="thesis Fig. 5.4: ISGPS, its ablations, single example, PG, DAgger on the thesis models "
        "(10 rollouts/iteration, 40 guiding samples)",
        envs=THESIS_ENVS,
        algos=("isgps", "isgps-unregularized", "isgps-nonguided", "isgps-restart", "single-example", "pg", "dagger"),
        seeds=2,
        budget=THESIS_BUDGET,
        evaluation=THESIS_EVALUATION,
        gps=GPSSettings(n_conditions=1, horizon=500, n_samples=40, rollouts=10, hidden=(50,)),
        # "ISGPS successfully learned each gait, matching the reward of the initial example" (issue 35, point 3)
        bars=(ThesisBar(("isgps",), "initial_example", 1.1),),
    )
)
register_suite(
    Suite(
        name="fig5.5",
        description="thesis Fig. 5.5: CGPS, VGPS, ISGPS, adapted ISGPS, cost-weighted (1000 samples/iteration), "
        "weighted DAgger on the thesis swimmer and walker, 5 to 100 hidden units",
        envs=("sb3_gps/ThesisSwimmer-v0", "sb3_gps/ThesisWalker2d-v0"),
        algos=(*GPS_ALGOS, "isgps-adapted", "cost-weighted", "dagger-weighted"),
        seeds=2,
        budget=THESIS_BUDGET,
        evaluation=THESIS_EVALUATION,
        gps=GPSSettings(n_conditions=1, horizon=500, n_samples=40, rollouts=10, cost_weighted_rollouts=1000),
        hidden_sweep=(5, 10, 20, 50, 100),
        # "the variational and constrained GPS algorithms could learn effective controllers" (issue 35, point 4)
        bars=(ThesisBar(("cgps", "vgps"), "guiding_samples", 1.2),),
    )
)
