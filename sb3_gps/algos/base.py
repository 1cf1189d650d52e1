"""Machinery shared by the guided policy search algorithms: an SB3 ``BaseAlgorithm`` over MuJoCo dynamics.

A GPS run has ``n_conditions`` initial states, one Gaussian trajectory distribution ``q_i`` per condition
(a :class:`~sb3_gps.trajopt.controller.LinearGaussianController`), a parametric policy and an iteration that
alternates trajectory optimization with policy optimization. This class owns what does not depend on the
algorithm: building the dynamics from the env, conditions, initial trajectory distributions (MPC + soft
iLQG, or demonstrations; the automatic temperature; recentring on their mean trajectories), the policy
terms and scaled cost the trajectory steps use, sampling, the weighted policy fit, the SB3 ``learn`` loop
with callbacks and logging, and persistence (``save``/``load``). A subclass supplies its start
(:meth:`GuidedPolicySearch._initialize`; those guided by fixed distributions begin it with
:meth:`GuidedPolicySearch._start_from_distributions`) and one iteration
(:meth:`GuidedPolicySearch._train_iteration`).

Counting. ``num_timesteps`` counts env steps of *sample rollouts* (trajectory-distribution and policy
samples), the quantity SB3 algorithms count. Finite-difference perturbations, line-search candidates and
MPC planning are simulation too; they are logged as ``time/sim_steps`` (every env transition the dynamics
simulated, samples included) so that benchmarks can compare total simulation effort honestly.
"""

from __future__ import annotations

import logging
import time
from abc import abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from gymnasium.envs.mujoco import MujocoEnv
from scipy.optimize import minimize
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback

from sb3_gps._version import __version__
from sb3_gps.algos.array_store import ArrayStore
from sb3_gps.algos.temperature import half_control_range, temperature_factor_for_action_std
from sb3_gps.algos.v010_compat import CONTROLLER_GROUP, rename_attributes, upgrade_store
from sb3_gps.costs.base import Cost, ScaledCost
from sb3_gps.costs.stock import COST_CHOICES, default_cost
from sb3_gps.dynamics.base import Array
from sb3_gps.dynamics.mujoco import MujocoDynamics
from sb3_gps.policies.feedback import PolicyOnStates
from sb3_gps.policies.gaussian_mlp import GaussianMlpPolicy
from sb3_gps.trajopt.controller import LinearGaussianController
from sb3_gps.trajopt.ilqg import ILQG, ILQGSettings
from sb3_gps.trajopt.plan_cache import PlanCache, PlanKey, array_digest, canonical_json, cost_fingerprint
from sb3_gps.trajopt.planner import TrajectoryPlanner
from sb3_gps.trajopt.tracking import PlanarTrackingFeedback, declared_guiding

logger = logging.getLogger(__name__)

DEFAULT_ACTION_STD = 0.1
"""``initial_action_std`` where neither the caller nor the env chooses one (a fraction of half the range)."""
GUIDING_FEEDBACK_CHOICES = ("auto", "soft")
"""The names ``guiding_feedback`` accepts besides a :class:`~sb3_gps.trajopt.tracking.PlanarTrackingFeedback`."""

SelfGPS = TypeVar("SelfGPS", bound="GuidedPolicySearch")

Demonstration = tuple[Array, Array]
"""``(X[T + 1, nx], U[T, nu])``: states and actions of one demonstration."""


@dataclass
class IterationTimes:
    """Wall time of one GPS iteration by phase (seconds)."""

    trajopt: float = 0.0
    fd: float = 0.0
    sampling: float = 0.0
    policy_fit: float = 0.0
    extra: dict[str, float] = field(default_factory=dict)


def _mujoco_env(env: gym.Env[Any, Any] | str) -> gym.Env[Any, Any]:
    """The env, made if an id, after checking that GPS can run on it (clear errors otherwise)."""
    made = gym.make(env) if isinstance(env, str) else env
    if not isinstance(made, gym.Env):
        raise TypeError(f"GPS needs a Gymnasium env or env id, got {type(made).__name__}")
    if not isinstance(made.action_space, spaces.Box):
        raise TypeError(f"GPS needs a continuous Box action space, got {made.action_space!r}")
    if not isinstance(made.unwrapped, MujocoEnv):
        raise TypeError(
            f"GPS linearizes MuJoCo dynamics; {type(made.unwrapped).__name__} is not a Gymnasium MuJoCo env"
        )
    return made


class GuidedPolicySearch(BaseAlgorithm):
    """Base class of :class:`~sb3_gps.algos.constrained.ConstrainedGPS` and the other GPS algorithms.

    :param policy: ``"MlpPolicy"`` or a :class:`~sb3_gps.policies.gaussian_mlp.GaussianMlpPolicy` subclass.
    :param env: a Gymnasium MuJoCo env or registered id (one env; GPS simulates its own dynamics).
    :param n_conditions: number of initial states, drawn from the env's reset distribution with seeds
        ``condition_seed, condition_seed + 1, ...`` (ignored when ``conditions`` or ``demonstrations`` give
        the initial states).
    :param conditions: explicit initial states ``[n, nx]``, or ``None``.
    :param condition_seed: first reset seed of the conditions (default 0; evaluate on other seeds).
    :param horizon: trajectory length ``T`` (default 500, as the thesis).
    :param cost: the trajectory cost: any :class:`~sb3_gps.costs.base.Cost` (e.g. one learned by
        :class:`~sb3_gps.ioc.LocalIOC`), ``"locomotion"`` (``LocomotionCost.for_env(env id)``), ``"stock"``
        (:class:`~sb3_gps.costs.stock.StockRewardCost`, minus the env's own reward), or ``None`` (default):
        the locomotion cost on Swimmer, Hopper, Walker2d, HalfCheetah, Humanoid and the envs
        ``LocomotionCost.for_env`` recognizes, the stock-reward cost on the other stock v5 envs (Ant,
        HumanoidStandup, InvertedPendulum, InvertedDoublePendulum, Pusher, Reacher); see
        :func:`~sb3_gps.costs.stock.default_cost`.
    :param demonstrations: optional ``(X[T + 1, nx], U[T, nu])`` per condition to start from instead of
        MPC (their first states become the conditions).
    :param temperature: cost scale: the trajectory objectives use ``cost / temperature``, so the soft
        trajectory distributions have covariance ``temperature * Q_uu^{-1}``; ``None`` (default) chooses it
        from ``initial_action_std`` (:mod:`sb3_gps.algos.temperature`).
    :param initial_action_std: with ``temperature=None``, the temperature is chosen so that the first
        condition's initial distribution has this median action standard deviation, as a fraction of half
        the control range; ``None`` (default): the env's declared one
        (:class:`~sb3_gps.trajopt.tracking.GuidingPreference`; 0.02 on the thesis walkers), else 0.1.
    :param guiding_feedback: the gains of the initial distributions: a
        :class:`~sb3_gps.trajopt.tracking.PlanarTrackingFeedback` (TVLQR gains that hold each nominal, on its
        linearization, in place of the soft-optimal ones; the covariance is kept), ``"soft"`` (the soft-optimal
        gains of the planned distribution), or ``"auto"`` (default): the env's declared feedback
        (:class:`~sb3_gps.trajopt.tracking.GuidingPreference`; the thesis walkers declare tracking gains),
        else ``"soft"``.
    :param initial_refine_iterations: soft iLQG iterations from each demonstration (default 20).
    :param ilqg_settings: the iLQG constants of every trajectory optimization of the run (MPC planning,
        full-horizon refinement, the per-iteration trajectory updates); ``None`` means ``ILQGSettings()``.
    :param policy_fit_iterations: L-BFGS iterations per policy fit (default 100).
    :param policy_kwargs: keyword arguments of the policy; ``dtype`` defaults to ``torch.float64`` (for
        L-BFGS) unless given.
    :param n_threads: simulation threads; ``None`` means the number of cores.
    :param plan_cache: a :class:`~sb3_gps.trajopt.plan_cache.PlanCache` or its folder: planned initial
        distributions are loaded from it when every setting that determines them matches, and stored in it
        after planning; ``None`` (default) always plans. A loaded plan's simulated steps are added to
        ``time/sim_steps`` and its planning seconds to :attr:`reused_planning_seconds`. Not used with
        demonstrations, not saved with the model.
    :param tensorboard_log: TensorBoard log folder, or ``None``.
    :param verbose: 0 none, 1 info, 2 debug (SB3's convention).
    :param seed: seed of numpy, torch and the samples.
    :param device: torch device (default ``"cpu"``: the policies are small).
    :param _init_setup_model: build the model now (SB3 internals; ``load`` passes ``False``).
    :raises TypeError: for a non-MuJoCo env or a non-Box action space.
    :raises ValueError: for ``n_conditions < 1``, demonstrations of the wrong shape, or bad settings.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": GaussianMlpPolicy}
    policy: GaussianMlpPolicy
    # Not saved with the model (a folder on the machine that trained it); a loaded model has none.
    plan_cache: PlanCache | None = None
    reused_planning_seconds: float = 0.0
    renamed_since_v010: ClassVar[dict[str, str]] = {}
    """Names changed since sb3-gps 0.1.0, old -> new, of pickled attributes and of per-condition arrays of
    :attr:`gps_state`; ``load`` moves a 0.1.0 model's values to the new names (:mod:`sb3_gps.algos.v010_compat`)."""

    def __init__(
        self,
        policy: str | type[GaussianMlpPolicy],
        env: GymEnv | str | None,
        *,
        n_conditions: int = 4,
        conditions: Array | None = None,
        condition_seed: int = 0,
        horizon: int = 500,
        cost: Cost | str | None = None,
        demonstrations: Sequence[Demonstration] | None = None,
        temperature: float | None = None,
        initial_action_std: float | None = None,
        guiding_feedback: PlanarTrackingFeedback | str = "auto",
        initial_refine_iterations: int = 20,
        ilqg_settings: ILQGSettings | None = None,
        policy_fit_iterations: int = 100,
        policy_kwargs: dict[str, Any] | None = None,
        n_threads: int | None = None,
        plan_cache: PlanCache | str | Path | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        _init_setup_model: bool = True,
    ) -> None:
        if n_conditions < 1:
            raise ValueError(f"n_conditions must be >= 1, got {n_conditions}")
        if horizon < 2:
            raise ValueError(f"horizon must be >= 2, got {horizon}")
        if isinstance(cost, str) and cost not in COST_CHOICES:
            raise ValueError(f"cost must be a Cost, None or one of {COST_CHOICES}, got {cost!r}")
        if cost is not None and not isinstance(cost, (str, Cost)):
            raise TypeError(f"cost must follow the Cost protocol, got {type(cost).__name__}")
        if temperature is not None and not (temperature > 0.0 and np.isfinite(temperature)):
            raise ValueError(f"temperature must be positive and finite, got {temperature}")
        if initial_action_std is not None and not 0.0 < initial_action_std:
            raise ValueError(f"initial_action_std must be positive, got {initial_action_std}")
        if not isinstance(guiding_feedback, (str, PlanarTrackingFeedback)) or (
            isinstance(guiding_feedback, str) and guiding_feedback not in GUIDING_FEEDBACK_CHOICES
        ):
            raise ValueError(
                f"guiding_feedback must be a PlanarTrackingFeedback or one of {GUIDING_FEEDBACK_CHOICES}, "
                f"got {guiding_feedback!r}"
            )
        if env is not None and not hasattr(env, "num_envs"):
            env = _mujoco_env(env)  # type: ignore[arg-type]
        # What the env declares for its guiding distributions fills the settings left to it ("auto", None).
        declared = declared_guiding(getattr(env, "envs", [env])[0])
        # float64 unless the caller says otherwise: L-BFGS' line searches need it, and passing only net_arch
        # must not silently switch the policy to float32.
        kwargs = {"dtype": th.float64, **(policy_kwargs or {})}
        super().__init__(
            policy,
            env,
            learning_rate=0.0,
            policy_kwargs=kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=False,
            seed=seed,
            supported_action_spaces=(spaces.Box,),
        )
        self.n_conditions = int(n_conditions)
        self.condition_seed = int(condition_seed)
        self.horizon = int(horizon)
        self.cost: Cost | str | None = cost
        self.auto_temperature = temperature is None
        self.temperature = 1.0 if temperature is None else float(temperature)
        if initial_action_std is None:
            initial_action_std = DEFAULT_ACTION_STD if declared.action_std is None else declared.action_std
        self.initial_action_std = float(initial_action_std)
        #: The gains that replace the soft-optimal ones of the initial distributions, or ``None`` for none.
        self.guiding_feedback: PlanarTrackingFeedback | None
        if isinstance(guiding_feedback, PlanarTrackingFeedback):
            self.guiding_feedback = guiding_feedback
        else:
            self.guiding_feedback = declared.feedback if guiding_feedback == "auto" else None
        self.initial_refine_iterations = int(initial_refine_iterations)
        self.ilqg_settings = ILQGSettings() if ilqg_settings is None else ilqg_settings
        self.policy_fit_iterations = int(policy_fit_iterations)
        self.n_threads = n_threads
        self.plan_cache = PlanCache.coerce(plan_cache)
        #: Wall seconds that the plans loaded from :attr:`plan_cache` took when they were planned; the
        #: benchmark adds them to a run's wall clock so that a cache hit buys no extra training time.
        self.reused_planning_seconds = 0.0
        self._explicit_conditions = None if conditions is None else np.array(conditions, dtype=np.float64)
        self._demonstrations = (
            None
            if demonstrations is None
            else [(np.array(X, dtype=np.float64), np.array(U, dtype=np.float64)) for X, U in demonstrations]
        )
        self.iteration = 0
        # Created here, not in _setup_model: a loaded run gets its saved generator back (SB3 restores the
        # attributes before calling _setup_model) and so continues the same sample sequence.
        self.rng = np.random.default_rng(seed)
        self.dynamics: MujocoDynamics | None = None
        self.gps_state = ArrayStore()
        self.controllers: list[LinearGaussianController] = []
        # Sample env steps drawn since the last count, added to num_timesteps (with on_step calls) by learn.
        self._pending_steps = 0
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup
    def _setup_model(self) -> None:
        """Build the policy, the dynamics, the cost and the conditions (SB3 hook, also called by ``load``)."""
        # ``load`` restores the saved attributes, under their names then, before it calls _setup_model.
        rename_attributes(self.__dict__, self.renamed_since_v010)
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, **self.policy_kwargs
        ).to(self.device)
        if not isinstance(self.policy, GaussianMlpPolicy):
            raise TypeError(f"GPS needs a GaussianMlpPolicy, got {type(self.policy).__name__}")
        if self.env is None:
            return  # loaded for prediction only
        gym_env = self.env.envs[0] if hasattr(self.env, "envs") else None  # type: ignore[attr-defined]
        if gym_env is None:
            raise TypeError("GPS needs a DummyVecEnv-wrapped env (a plain env or env id is wrapped so)")
        self.dynamics = MujocoDynamics.from_env(gym_env, n_threads=self.n_threads)
        env_id = gym_env.unwrapped.spec.id if gym_env.unwrapped.spec is not None else None
        if self.cost is None or isinstance(self.cost, str):
            self.cost = default_cost(gym_env, self.cost, n_threads=self.n_threads)
        self.env_id = env_id
        self.conditions = self._make_conditions()

    def _make_conditions(self) -> Array:
        dyn = self._dyn()
        if self._demonstrations is not None:
            T = self.horizon
            for i, (X, U) in enumerate(self._demonstrations):
                if X.shape != (T + 1, dyn.nx) or U.shape != (T, dyn.nu):
                    raise ValueError(
                        f"demonstration {i} must be X[T+1={T + 1}, nx={dyn.nx}], U[T={T}, nu={dyn.nu}]; "
                        f"got {X.shape}, {U.shape}"
                    )
                if not (np.all(np.isfinite(X)) and np.all(np.isfinite(U))):
                    raise ValueError(f"demonstration {i} has non-finite entries")
            if not self._demonstrations:
                raise ValueError("demonstrations is empty")
            return np.stack([X[0] for X, _ in self._demonstrations])
        if self._explicit_conditions is not None:
            c = self._explicit_conditions
            if c.ndim != 2 or c.shape[1] != dyn.nx or c.shape[0] < 1:
                raise ValueError(f"conditions must have shape [n >= 1, nx={dyn.nx}], got {c.shape}")
            return c.copy()
        return np.stack([dyn.initial_state(seed=self.condition_seed + i) for i in range(self.n_conditions)])

    def _dyn(self) -> MujocoDynamics:
        if self.dynamics is None:
            raise RuntimeError("this model has no env (loaded for prediction only); pass env= to load() to train")
        return self.dynamics

    def _cost(self) -> Cost:
        if self.cost is None or isinstance(self.cost, str):
            raise RuntimeError("the model has no cost")
        return self.cost

    # ------------------------------------------------------------------ trajectory distributions
    def _initial_controllers(self) -> list[LinearGaussianController]:
        """Soft-optimal linear-Gaussian distributions around an initial trajectory per condition.

        From demonstrations: soft iLQG started at each demonstration's actions. Otherwise every condition is
        planned by MPC + soft iLQG (:class:`~sb3_gps.trajopt.planner.TrajectoryPlanner`), a few minutes
        each on the locomotion envs. (Reusing one condition's plan is not enough: on Hopper-v5 neither its
        open-loop actions nor its linear feedback, run from another reset state, keep the gait for 500
        steps, and iLQG cannot recover a fallen start.)
        """
        dyn, cost, T = self._dyn(), self._cost(), self.horizon
        out: list[LinearGaussianController] = []
        if self._demonstrations is not None:
            refiner = ILQG(dyn, cost, self.ilqg_settings, temperature=self.temperature)
            for x0, (_, U) in zip(self.conditions, self._demonstrations, strict=True):
                res = refiner.solve(x0, U, max_iter=self.initial_refine_iterations)
                out.append(self._require_controller(res.controller))
            return out
        if self.env_id is not None:
            planner = TrajectoryPlanner.for_env(
                self.env_id, dyn, cost, temperature=self.temperature, ilqg_settings=self.ilqg_settings
            )
        else:
            planner = TrajectoryPlanner(dyn, cost, temperature=self.temperature, ilqg_settings=self.ilqg_settings)
        cache = self.plan_cache
        for x0 in self.conditions:
            if cache is None:
                out.append(planner.plan(x0, T, planner.default_initial_guess()).controller)
                continue
            key = self._plan_key(x0, planner)
            cached = cache.load(key, dyn.nx, dyn.nu, dyn.ndx, dyn.state_diff)
            if cached is None:
                t0, steps0 = time.perf_counter(), dyn.simulated_steps
                controller = planner.plan(x0, T, planner.default_initial_guess()).controller
                cache.store(key, controller, time.perf_counter() - t0, dyn.simulated_steps - steps0)
                out.append(controller)
                continue
            logger.info("%s: initial distribution loaded from %s", type(self).__name__, cache.path(key))
            # Charged as if planned here: sim-step budgets and time/sim_steps stay those of an uncached run.
            dyn.simulated_steps += cached.sim_steps
            self.reused_planning_seconds += cached.seconds
            out.append(cached.controller)
        return out

    def _plan_key(self, x0: Array, planner: TrajectoryPlanner) -> PlanKey:
        """Everything that determines the planned initial distribution from ``x0`` (see :class:`PlanKey`)."""
        dyn, cost = self._dyn(), self._cost()
        spec = dyn.env.unwrapped.spec
        return PlanKey(
            env_id=self.env_id or "",
            env_kwargs=canonical_json({} if spec is None else dict(spec.kwargs)),
            model_digest=dyn.model_digest(),
            frame_skip=dyn.frame_skip,
            control_differences="inward" if dyn.inward_control_differences else "clamped",
            x0_digest=array_digest(x0),
            horizon=self.horizon,
            cost=cost_fingerprint(cost, dyn.nx, dyn.nu, x0),
            planner=canonical_json(planner.fingerprint()),
            version=__version__,
        )

    def initial_controllers(self) -> list[LinearGaussianController]:
        """Plan the initial trajectory distribution of every condition (or read it from the plan cache) and
        return it, without installing it or calibrating the temperature (what ``learn`` does first).

        :return: one controller per condition.
        """
        return self._initial_controllers()

    def _calibrate_temperature(self, controllers: list[LinearGaussianController]) -> list[LinearGaussianController]:
        """Choose :attr:`temperature` so that the first distribution's median action std is
        :attr:`initial_action_std` (a fraction of half the control range), and rescale every distribution's
        covariance accordingly (:mod:`sb3_gps.algos.temperature`)."""
        factor = temperature_factor_for_action_std(controllers[0], self.initial_action_std, self._half_control_range())
        self.temperature *= factor
        logger.info(
            "%s: temperature %.3g (median initial action std %.3g of half range)",
            type(self).__name__,
            self.temperature,
            self.initial_action_std,
        )
        return [c.scaled(factor) for c in controllers]

    def _half_control_range(self) -> Array:
        """Half the width of each control's range (1 for unbounded controls): the unit of action std settings."""
        dyn = self._dyn()
        return half_control_range(dyn.control_bounds, dyn.nu)

    @property
    def initial_steps(self) -> int:
        """Sample env steps the initialization adds to ``num_timesteps`` (0 unless it draws samples)."""
        return 0

    @staticmethod
    def _require_controller(c: LinearGaussianController | None) -> LinearGaussianController:
        if c is None:
            raise RuntimeError("soft iLQG found no positive-definite Q_uu; raise the cost's control weight")
        return c

    def _recenter(self, c: LinearGaussianController) -> LinearGaussianController:
        """The same distribution with ``k = 0``: its mean trajectory on the true dynamics becomes the reference."""
        X, U = self._dyn().rollout_feedback(c.X_ref[0], c)  # no noise: the controller's (clipped) mean
        return c.recentered(X, U)

    def _with_guiding_feedback(self, c: LinearGaussianController) -> LinearGaussianController:
        """``c`` with :attr:`guiding_feedback`'s gains along its reference (one linearization), or ``c``.

        The covariance is kept, so the samples' spread is the temperature's; only how they are pulled back to
        the nominal changes. With ``k = 0`` (a recentred ``c``) the noise-free mean is still the reference."""
        if self.guiding_feedback is None:
            return c
        dyn = self._dyn()
        eps, centered = self.ilqg_settings.fd_eps, self.ilqg_settings.fd_centered
        A, B = dyn.linearize(c.X_ref, c.U_ref, eps=eps, centered=centered)
        K = self.guiding_feedback.gains(A, B, c.U_ref, dyn.nq, dyn.nv, dyn.control_bounds)
        return LinearGaussianController(c.X_ref, c.U_ref, K, c.k, c.chol, c.state_diff, c.control_bounds)

    # ------------------------------------------------------------------ what the trajectory steps optimize
    def _scaled_cost(self, factor: float = 1.0) -> Cost:
        """``factor * cost / temperature`` (ScaledCost: the Cost protocol promises no arithmetic)."""
        return ScaledCost(self._cost(), factor / self.temperature)

    def _policy_fns(self) -> tuple[Callable[[Array], Array], Callable[[Array], tuple[Array, Array]]]:
        """The policy mean at states and its mean with the tangent-space Jacobian (for the policy penalties)."""
        dyn = self._dyn()
        pol = self.policy

        def mean(X: Array) -> Array:
            return pol.mean_numpy(dyn.obs(X))

        def mean_and_jacobian(X: Array) -> tuple[Array, Array]:
            return pol.mean_and_state_jacobian(dyn, X)

        return mean, mean_and_jacobian

    # ------------------------------------------------------------------ sampling
    def _sample(
        self, controller: LinearGaussianController, x0: Array, n: int, unclipped: bool = False
    ) -> tuple[Array, Array]:
        """``n`` rollouts of a trajectory distribution on the true dynamics (counted in ``num_timesteps``), with
        the env's motor noise if it has any (:meth:`~sb3_gps.dynamics.mujoco.MujocoDynamics.draw_motor_noise`).

        :param controller: the distribution.
        :param x0: the start ``[nx]``.
        :param n: number of rollouts.
        :param unclipped: return the Gaussian's draws before the controller clipped them to the control range
            (:meth:`~sb3_gps.trajopt.controller.LinearGaussianController.trajectory_unclipped_actions`), the
            actions at which densities of the samples are exact, instead of the applied actions.
        :return: states ``[n, T + 1, nx]`` and actions ``[n, T, nu]``.
        """
        dyn = self._dyn()
        noise = controller.sample_noise(self.rng, (n,))
        motor = dyn.draw_motor_noise(self.rng, n, self.horizon)
        X, U = dyn.rollout_feedback(np.broadcast_to(x0, (n, x0.shape[0])).copy(), controller, noise, motor_noise=motor)
        self._pending_steps += n * self.horizon
        if unclipped:
            U = controller.trajectory_unclipped_actions(X, noise)
        return np.asarray(X), np.asarray(U)

    def rollout_policy(self, deterministic: bool = True) -> tuple[Array, Array]:
        """Roll the policy out once from every training condition, on the true dynamics.

        During ``learn`` the rollouts' env steps count toward ``num_timesteps``; a stochastic rollout draws its
        noise from the run's generator (so it changes the samples of a later ``learn``).

        :param deterministic: roll out the policy's mean (default) instead of sampling its actions.
        :return: states ``[C, T + 1, nx]`` and actions ``[C, T, nu]``.
        """
        X, U = self._policy_rollouts(self.conditions.copy(), 1, deterministic=deterministic)
        return X[:, 0], U[:, 0]

    def _policy_rollouts(self, starts: Array, n: int, deterministic: bool = False) -> tuple[Array, Array]:
        """``n`` rollouts of the policy (its current parameters) from each row of ``starts [C, nx]``, batched
        on the true dynamics and counted in ``num_timesteps``; stochastic ones draw their noise from the run's
        generator.

        :param starts: initial states ``[C, nx]``.
        :param n: rollouts per initial state.
        :param deterministic: roll out the mean instead of sampling.
        :return: states ``[C, n, T + 1, nx]`` and applied actions ``[C, n, T, nu]``.
        """
        dyn, T = self._dyn(), self.horizon
        x0 = np.repeat(np.asarray(starts, dtype=np.float64), n, axis=0)
        noise = None if deterministic else self.rng.standard_normal((x0.shape[0], T, dyn.nu))
        motor = dyn.draw_motor_noise(self.rng, x0.shape[0], T)  # the env's noise even for the policy's mean
        X, U = dyn.rollout_feedback(x0, PolicyOnStates(self.policy, dyn, T), noise, motor_noise=motor)
        self._pending_steps += x0.shape[0] * T
        C = starts.shape[0]
        return np.asarray(X).reshape(C, n, T + 1, -1), np.asarray(U).reshape(C, n, T, -1)

    def trajectory_costs(self, X: Array, U: Array) -> Array:
        """Total cost of trajectories ``X[..., T + 1, nx], U[..., T, nu]`` under the task cost (NaN -> inf)."""
        with np.errstate(all="ignore"):
            c = np.sum(np.asarray(self._cost().value(X, U), dtype=np.float64), axis=-1)
        return np.where(np.isfinite(c), c, np.inf)

    def step_costs(self, X: Array, U: Array) -> Array:
        """Per-step task costs ``[..., T]`` of trajectories ``X[..., T + 1, nx], U[..., T, nu]``, the final
        state's cost added to the last step's (the last action decides it)."""
        c = np.asarray(self._cost().value(X, U), dtype=np.float64)
        out = c[..., :-1].copy()
        out[..., -1] += c[..., -1]
        return out

    def nominal_trajectory_costs(self) -> list[float]:
        """The task cost of each trajectory distribution's nominal trajectory ``(X_ref, U_ref)``, per condition."""
        return [float(self.trajectory_costs(q.X_ref, q.U_ref)) for q in self.controllers]

    # ------------------------------------------------------------------ policy fit
    def _fit_policy_mean(self, obs: Array, targets: Array, weights: Array) -> tuple[float, float, bool]:
        """Weighted least squares on the policy mean: ``min 1/2 mean_n (a_n - mu(o_n))^T W_n (a_n - mu(o_n))``.

        L-BFGS from the current parameters (``policy_fit_iterations`` iterations). A loss that starts below 1
        is divided by its starting value: L-BFGS-B stops when a step gains less than ``ftol * max(|f|, 1)``,
        an absolute test for a loss below 1, and a loss that started at 2e-5 (label weights dominated by a
        few large ones) stopped the fit after one iteration on every iteration of the Walker2d-v5 long runs.
        A loss of 1 or more keeps its scale, where the test is relative already. A fit that ends with a
        non-finite loss or a worse one than it started with is rejected (parameters restored, warning).

        :param obs: observations ``[N, nobs]``.
        :param targets: target actions ``[N, nu]``.
        :param weights: weight matrices ``[N, nu, nu]``.
        :return: ``(initial loss, final loss, accepted)``.
        """
        pol = self.policy
        o = th.as_tensor(obs, dtype=pol.dtype)
        a = th.as_tensor(targets, dtype=pol.dtype)
        W = th.as_tensor(weights, dtype=pol.dtype)

        def loss_fn(p: GaussianMlpPolicy) -> th.Tensor:
            r = a - p.mean_actions(o)
            return 0.5 * th.einsum("ni,nij,nj->n", r, W, r).mean()

        theta0 = pol.get_numpy(include_log_std=False)
        f0, _ = pol.loss_and_flat_grad(theta0, loss_fn, include_log_std=False)

        scale = 1.0 / f0 if 0.0 < f0 < 1.0 else 1.0

        def fun(theta: Array) -> tuple[float, Array]:
            f, g = pol.loss_and_flat_grad(theta, loss_fn, include_log_std=False)
            return scale * f, scale * g

        res = minimize(fun, theta0, jac=True, method="L-BFGS-B", options={"maxiter": self.policy_fit_iterations})
        f1 = float(res.fun) / scale
        if not np.isfinite(f1) or not np.all(np.isfinite(res.x)) or f1 > f0:
            logger.warning("policy fit rejected (loss %.4g -> %.4g); keeping the previous parameters", f0, f1)
            pol.set_from_numpy(theta0, include_log_std=False)
            return f0, f0, False
        pol.set_from_numpy(res.x, include_log_std=False)
        return f0, f1, True

    def _set_input_normalization(self, X: Array) -> None:
        """Standardize the policy's inputs with the observations of states ``X[..., nx]`` (done once)."""
        obs = self._dyn().obs(X.reshape(-1, X.shape[-1]))
        self.policy.set_input_normalization(obs.mean(axis=0), obs.std(axis=0))

    # ------------------------------------------------------------------ the SB3 loop
    @abstractmethod
    def _initialize(self) -> None:
        """The first ``learn``'s start, before the first iteration. Algorithms guided by fixed trajectory
        distributions begin it with :meth:`_start_from_distributions`."""

    def _start_from_distributions(self) -> None:
        """Plan the initial trajectory distributions (calibrated with ``temperature=None``, recentred on
        their mean trajectories) into :attr:`controllers`, and log their temperature and cost."""
        t0 = time.perf_counter()
        controllers = self._initial_controllers()
        if self.auto_temperature:
            controllers = self._calibrate_temperature(controllers)
        self.controllers = [self._with_guiding_feedback(self._recenter(c)) for c in controllers]
        self.logger.record("time/initial_trajectories_s", time.perf_counter() - t0)
        self.logger.record("gps/temperature", self.temperature)
        self.logger.record("gps/initial_trajectory_cost", float(np.mean(self.nominal_trajectory_costs())))

    @abstractmethod
    def _train_iteration(self) -> IterationTimes:
        """One GPS iteration; records its statistics in ``self.logger``."""

    @abstractmethod
    def _save_state(self) -> None:
        """Copy the run's state into :attr:`gps_state` (before ``save``)."""

    @abstractmethod
    def _restore_state(self) -> None:
        """Rebuild the run's state from :attr:`gps_state` (after ``load``)."""

    @property
    def initialized(self) -> bool:
        """Whether the trajectory distributions exist (after the first ``learn`` or a ``load``)."""
        return bool(self.controllers)

    def learn(
        self: SelfGPS,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "GPS",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfGPS:
        """Run GPS iterations until ``num_timesteps`` (sample env steps) reaches ``total_timesteps``.

        The callbacks' ``on_step`` is called once per sample env step, after each iteration (so
        ``EvalCallback(eval_freq=...)`` and ``CheckpointCallback(save_freq=...)`` count env steps as usual);
        returning ``False`` stops training after the current iteration.

        :param total_timesteps: sample env steps to train for.
        :param callback: SB3 callback(s).
        :param log_interval: dump the logger every this many iterations.
        :param tb_log_name: TensorBoard run name.
        :param reset_num_timesteps: start counting from zero (``False`` continues a loaded run's count).
        :param progress_bar: show SB3's progress bar.
        :return: this model.
        """
        dyn = self._dyn()
        # Named as OnPolicyAlgorithm.learn names them: callbacks read ``total_timesteps`` from these locals.
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        self._pending_steps = 0
        keep_going = True
        if not self.initialized:
            # The initialization samples too (ISGPS' guiding samples): one more collection phase.
            callback.on_rollout_start()
            t0 = time.perf_counter()
            self._initialize()
            self.logger.record("time/initialization_s", time.perf_counter() - t0)
            keep_going = self._end_collection(callback, total_timesteps)
        while keep_going and self.num_timesteps < total_timesteps:
            self._pending_steps = 0
            callback.on_rollout_start()
            t0 = time.perf_counter()
            times = self._train_iteration()
            self.iteration += 1
            self._n_updates += 1
            self.logger.record("gps/iteration", self.iteration)
            self.logger.record("time/iteration_s", time.perf_counter() - t0)
            self.logger.record("time/trajopt_s", times.trajopt)
            self.logger.record("time/fd_s", times.fd)
            self.logger.record("time/sampling_s", times.sampling)
            self.logger.record("time/policy_fit_s", times.policy_fit)
            for k, v in times.extra.items():
                self.logger.record(f"time/{k}", v)
            keep_going = self._end_collection(callback, total_timesteps)
            self.logger.record("time/sim_steps", dyn.simulated_steps)
            self.logger.record("time/total_timesteps", self.num_timesteps)
            self.logger.record("time/time_elapsed", (time.time_ns() - self.start_time) / 1e9)
            if log_interval > 0 and self.iteration % log_interval == 0:
                self.logger.dump(step=self.num_timesteps)
        callback.on_training_end()
        return self

    def _end_collection(self, callback: BaseCallback, total_timesteps: int) -> bool:
        """Close a collection phase as ``OnPolicyAlgorithm`` closes a rollout: count its sample env steps
        (one ``on_step`` call each), call ``on_rollout_end`` and update the remaining progress.

        :return: ``False`` if a callback asked to stop.
        """
        keep_going = self._advance(callback, self._pending_steps)
        callback.on_rollout_end()
        if total_timesteps > 0:
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
        return keep_going

    def _advance(self, callback: BaseCallback, steps: int) -> bool:
        """Count ``steps`` sample env steps, calling the callback's ``on_step`` once each."""
        keep_going = True
        for _ in range(int(steps)):
            self.num_timesteps += 1
            if not callback.on_step():
                keep_going = False
        return keep_going

    # ------------------------------------------------------------------ persistence
    def _excluded_save_params(self) -> list[str]:
        """Live objects rebuilt by ``_setup_model`` or kept in :attr:`gps_state`, and the plan cache (a folder
        of the machine that trained), are not pickled."""
        excluded = ["dynamics", "controllers", "gps_state", "_pending_steps", "plan_cache"]
        return [*super()._excluded_save_params(), *excluded]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        """The policy and the run's arrays, both as state dicts (loaded with ``weights_only=True``)."""
        return ["policy", "gps_state"], []

    def save(self, path: Any, exclude: Any = None, include: Any = None, *, training_state: bool = True) -> None:
        """Save everything needed to continue learning: policy, trajectory distributions, duals, samples.

        :param path: file path (``.zip`` appended if missing) or file-like object.
        :param exclude: extra attribute names not to save.
        :param include: attribute names to save although excluded by default.
        :param training_state: also save the run's state (:attr:`gps_state`: distributions, samples, duals;
            default). ``False`` saves the policy and the settings only, a file of kilobytes instead of
            megabytes: the loaded model predicts as the saved one, and its next ``learn`` starts the GPS
            iterations afresh from that policy (it plans its distributions again).
        """
        self.gps_state.clear()
        if self.initialized and training_state:
            self._save_state()
        super().save(path, exclude=exclude, include=include)

    def set_parameters(
        self, load_path_or_dict: Any, exact_match: bool = True, device: th.device | str = "auto"
    ) -> None:
        """SB3's parameter loading, then the run's state is rebuilt from :attr:`gps_state`.

        :param load_path_or_dict: a saved file or a dict of state dicts.
        :param exact_match: require every saved module.
        :param device: torch device.
        """
        super().set_parameters(load_path_or_dict, exact_match=exact_match, device=device)
        if self.dynamics is not None and len(self.gps_state._buffers) > 0:
            upgrade_store(self.gps_state, len(self.conditions), self._dyn().control_bounds, self.renamed_since_v010)
            self._restore_state()

    def state_arrays(self, name: str, i: int) -> Array:
        """A stored array of condition ``i`` (after ``save``/``load``; for tests and inspection)."""
        return self.gps_state.get(f"c{i}_{name}")

    def _put(self, name: str, i: int, value: Any) -> None:
        self.gps_state.put(f"c{i}_{name}", value)

    def _get(self, name: str, i: int) -> Array:
        return self.gps_state.get(f"c{i}_{name}")

    def _put_group(self, name: str, i: int, arrays: dict[str, Array]) -> None:
        self.gps_state.put_group(f"c{i}_{name}_", arrays)

    def _get_group(self, name: str, i: int) -> dict[str, Array]:
        return self.gps_state.get_group(f"c{i}_{name}_")

    def _controller_from_store(self, i: int) -> LinearGaussianController:
        """Condition ``i``'s trajectory distribution, as :meth:`_controller_to_store` stored it."""
        return LinearGaussianController.from_arrays(self._get_group(CONTROLLER_GROUP, i), self._dyn().state_diff)

    def _controller_to_store(self, i: int, c: LinearGaussianController) -> None:
        self._put_group(CONTROLLER_GROUP, i, c.to_arrays())
