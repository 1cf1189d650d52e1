"""A replanning soft-iLQG teacher: local Gaussian action labels at the states a rollout actually visits.

The fixed guiding distributions of the thesis (one linear-Gaussian controller per condition, around a
nominal planned once) do not keep a stock walker healthy from held-out starts. This teacher rebuilds the
guiding distribution along the rollout instead, as PLATO's adaptive MPC teacher (Kahn et al. 2017) and
MPC-guided policy search (Zhang et al. 2016) do:

* every ``replan_every`` steps it replans an ``horizon``-step window from the visited state with
  ``iterations_per_replan`` iLQG iterations, warm-started from the previous plan shifted to the new start
  (its last control repeated), under the window cost ``l`` plus, optionally, the adaptive guiding term
  ``-lambda log pi_theta(u | x)`` of the thesis (§5.2), given as a
  :class:`~sb3_gps.trajopt.policy_kl.PolicyKLPenalty`;
* between replans it acts with the plan's feedback law ``U_j + K_j (x ⊖ X_j)`` (as MuJoCo MPC's iLQG
  policy does), ``j`` steps into the plan;
* at every visited state it returns the soft-optimal local Gaussian ``N(mean, temperature * Q_uu_j^{-1})``
  (thesis §3.4) as a :class:`TeacherLabel`.

The feedback gains and ``Q_uu`` come from the last backward pass of each replanning, which MuJoCo MPC's
iLQG also pairs with the line search's new nominal: one linearization per iteration, none extra for the
controller (``TeacherSettings.final_linearization`` switches the extra one back on).

Safeguard: a replanning whose result is not finite, whose backward pass fails (no positive-definite
``Q~_uu`` below ``mu_max``), whose ``Q_uu`` cannot be factorized, or whose warm start cannot be rolled out,
is discarded with a warning; the previous plan's feedback keeps acting (``fell_back=True``, counted in
:attr:`TeacherTimings.fallbacks`) and the next step tries to replan again. Labels are always finite.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.costs.base import Cost, CostDerivatives
from sb3_gps.dynamics.base import Array, Dynamics
from sb3_gps.trajopt.backward_pass import positive_definite_steps, symmetrize
from sb3_gps.trajopt.ilqg import ILQG, ILQGResult, ILQGSettings
from sb3_gps.trajopt.mpc import WindowJacobianCache, plan_feedback, shifted_plan
from sb3_gps.trajopt.policy_kl import PolicyKLPenalty, PolicyMean, PolicyMeanJacobian, StateAdd

__all__ = [
    "GuidingPenalty",
    "WindowJacobianCache",
    "guiding_penalty",
    "label_curvature",
    "ReplanningTeacher",
    "TeacherLabel",
    "TeacherSettings",
    "TeacherTimings",
]

logger = logging.getLogger(__name__)


def _window_ilqg_settings() -> ILQGSettings:
    # A warm-started window is nearly converged: stop iterating once a step gains less than 1 %, so the
    # second iteration (a second linearization) is only paid for when the first one moved the plan. This is
    # what benchmarks/teacher_robustness.py ran with on Hopper-v5 and Walker2d-v5.
    return ILQGSettings(tol_rel_cost=1e-2)


@runtime_checkable
class GuidingPenalty(Protocol):
    """What the teacher needs of the guiding term added to every window's cost.

    :class:`~sb3_gps.trajopt.policy_kl.PolicyKLPenalty` with ``lam = lambda * ones(H)`` and
    ``precision = Sigma_pi^{-1}`` (broadcast to ``[H, nu, nu]``) is ``-lambda log pi_theta(u | x)`` up to a
    constant; any cost with a fixed :attr:`horizon` equal to the window works.
    """

    @property
    def horizon(self) -> int:
        """Number of penalized steps (must equal :attr:`TeacherSettings.horizon`)."""
        ...

    def evaluate(self, X: Array, U: Array) -> CostDerivatives:
        """Values and derivatives along one window."""
        ...

    def value(self, X: Array, U: Array) -> Array:
        """Per-step values, batched."""
        ...


def guiding_penalty(
    lam: float,
    policy_precision: ArrayLike,
    mean: PolicyMean,
    mean_and_jacobian: PolicyMeanJacobian,
    state_add: StateAdd,
    horizon: int,
) -> PolicyKLPenalty:
    """The adaptive guiding term ``-lambda log pi_theta(u | x)`` (thesis §5.2) of a Gaussian policy, up to a
    constant, for every step of a window: ``lambda / 2 (u - mu_pi(x))^T Sigma_pi^{-1} (u - mu_pi(x))``.

    :param lam: the weight ``lambda >= 0`` (the caller's dual variable).
    :param policy_precision: ``Sigma_pi^{-1}`` ``[nu, nu]`` (state-independent policy covariance).
    :param mean: the policy mean at a batch of states, ``X[..., nx] -> [..., nu]``.
    :param mean_and_jacobian: the mean and its tangent-space Jacobian at a flat batch of states.
    :param state_add: the dynamics' ``x ⊕ dx``.
    :param horizon: the teacher's window ``H``.
    :return: the penalty, to pass as ``policy_penalty`` to :meth:`ReplanningTeacher.label`.
    :raises ValueError: on a negative or non-finite ``lam`` or a precision that is not ``[nu, nu]``.
    """
    P = np.asarray(policy_precision, dtype=np.float64)
    if P.ndim != 2 or P.shape[0] != P.shape[1]:
        raise ValueError(f"policy_precision must have shape [nu, nu], got {P.shape}")
    if not (math.isfinite(lam) and lam >= 0.0):
        raise ValueError(f"lam must be finite and >= 0, got {lam}")
    return PolicyKLPenalty(
        np.full(int(horizon), float(lam)), np.broadcast_to(P, (int(horizon),) + P.shape), mean, mean_and_jacobian,
        state_add,
    )


@dataclass(frozen=True)
class TeacherSettings:
    """Constants of :class:`ReplanningTeacher`.

    :param horizon: window ``H`` in steps. 80 steps is 0.64 s on Hopper/Walker2d (dt 0.008): the window
        must see the landing after a push-off (the issue's probes fell with ``H = 50``).
    :param iterations_per_replan: iLQG iterations ``k`` per replanning (at most; the window's
        ``ilqg_settings.tol_rel_cost`` may stop earlier).
    :param replan_every: ``r``: replan every ``r`` steps; in between act with the plan's feedback
        ``U_j + K_j (x ⊖ X_j)``. 1 replans at every step.
    :param initial_iterations: iLQG iterations of the first window, planned by :meth:`ReplanningTeacher.reset`
        from the initial guess rather than from a previous plan.
    :param temperature: cost scale of the soft-optimal covariance ``temperature * Q_uu^{-1}`` (thesis §3.4);
        must be positive, so that the label's precision exists.
    :param ilqg_settings: the constants of every window's iLQG solve (default: ``ILQGSettings`` with
        ``tol_rel_cost = 1e-2``: a replanning stops after an iteration that gained less than 1 %).
    :param final_linearization: linearize once more at each replanning's final trajectory and take the
        gains and ``Q_uu`` from a backward pass there (``ILQG.solve(..., compute_controller=True)``); the
        default ``False`` uses the last iteration's backward pass, saving one linearization per replanning.
    :param warm_start_mu: the regularization ``mu`` of the first backward pass of every replanned window
        (default 1e-3; the first window, planned by :meth:`ReplanningTeacher.reset` from the initial guess,
        starts at ``ilqg_settings.mu_init``). A replanned window starts from the previous plan, near its
        optimum. From Tassa's ``mu = 1`` its first iterations only descend the regularization schedule
        (1, 0.5, 0.125, 0.016, ...), and with a few iterations per replanning the window stays far from
        converged. On Walker2d-v5 (seed 1004, k = 8, r = 4, sigma 0.05) the window cost then rose from about
        20 to 1000-2500 before the walker fell at step 271; from 1e-3 its median was 10 and the walker stayed
        up (measured, ``benchmarks/results/teacher/README.md``). It does not make the walker robust by itself:
        other seeds still fall.
    :param fd_fresh_steps: ``None`` (default) linearizes every step of every window. An integer ``F``
        linearizes only the window's first ``F`` steps afresh and, for later steps, reuses the Jacobians last
        computed for the same global step by an earlier linearization (a window's new last steps, never
        linearized before, are computed too). The window's head, which the label comes from, is always
        exact; the tail's Jacobians are up to ``(H - F) / r`` replannings old. A departure from MuJoCo MPC's
        iLQG, for speed; the line search still rolls out the true dynamics.
    :raises ValueError: if a constant is out of range.
    """

    horizon: int = 80
    iterations_per_replan: int = 2
    replan_every: int = 2
    initial_iterations: int = 50
    temperature: float = 1.0
    ilqg_settings: ILQGSettings = field(default_factory=_window_ilqg_settings)
    final_linearization: bool = False
    warm_start_mu: float = 1e-3
    fd_fresh_steps: int | None = None

    def __post_init__(self) -> None:
        if self.fd_fresh_steps is not None:
            f = self.fd_fresh_steps
            if isinstance(f, bool) or int(f) != f or not 1 <= f <= self.horizon:
                raise ValueError(f"TeacherSettings.fd_fresh_steps must be None or in [1, horizon], got {f!r}")
            object.__setattr__(self, "fd_fresh_steps", int(f))
        for name in ("horizon", "iterations_per_replan", "replan_every", "initial_iterations"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"TeacherSettings.{name} must be an integer >= 1, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.replan_every > self.horizon:
            raise ValueError(
                f"TeacherSettings.replan_every={self.replan_every} exceeds the horizon {self.horizon}: the plan "
                "would run out before the next replanning"
            )
        if not (math.isfinite(self.warm_start_mu) and self.warm_start_mu >= 0.0):
            raise ValueError(f"TeacherSettings.warm_start_mu must be finite and >= 0, got {self.warm_start_mu}")
        object.__setattr__(self, "warm_start_mu", float(self.warm_start_mu))
        if not (math.isfinite(self.temperature) and self.temperature > 0.0):
            raise ValueError(f"TeacherSettings.temperature must be finite and > 0, got {self.temperature}")
        if not isinstance(self.ilqg_settings, ILQGSettings):
            raise TypeError(f"TeacherSettings.ilqg_settings must be an ILQGSettings, got {type(self.ilqg_settings)}")


@dataclass
class TeacherLabel:
    """The teacher's local Gaussian at one visited state.

    :param mean: ``[nu]`` the teacher's action at the visited state: the plan's feedback law applied
        there, ``clip(U_j + K_j (x ⊖ X_j))``.
    :param covariance: ``[nu, nu]`` the soft-optimal local covariance ``temperature * Q_uu_j^{-1}``.
    :param precision: ``[nu, nu]`` its inverse, ``Q_uu_j / temperature``.
    :param replanned: whether this step ran iLQG.
    :param fell_back: whether a replanning at this step was discarded (not finite, failed factorization)
        and the previous plan's feedback was used instead.
    """

    mean: Array
    covariance: Array
    precision: Array
    replanned: bool
    fell_back: bool


@dataclass
class TeacherTimings:
    """Where the teacher's time went, summed over every :meth:`ReplanningTeacher.label` call since the last
    :meth:`ReplanningTeacher.reset_timings` (the first window, planned by ``reset``, is counted apart).

    :param fd_s: seconds linearizing the dynamics and expanding the cost (finite differences).
    :param backward_s: seconds in backward passes.
    :param line_search_s: seconds in line-search rollouts and their costs.
    :param other_s: every other second of ``label`` (warm-start rollouts, labels, bookkeeping).
    :param replans: replannings run by ``label``.
    :param fallbacks: replannings discarded by the safeguard.
    :param steps: labels returned.
    :param initial_s: seconds of the first windows planned by ``reset``.
    :param initial_plans: windows planned by ``reset``.
    """

    fd_s: float = 0.0
    backward_s: float = 0.0
    line_search_s: float = 0.0
    other_s: float = 0.0
    replans: int = 0
    fallbacks: int = 0
    steps: int = 0
    initial_s: float = 0.0
    initial_plans: int = 0

    @property
    def label_s(self) -> float:
        """Seconds of all ``label`` calls."""
        return self.fd_s + self.backward_s + self.line_search_s + self.other_s

    @property
    def states_per_second(self) -> float:
        """Labels per second of ``label`` time (``nan`` before the first label)."""
        return self.steps / self.label_s if self.label_s > 0.0 else float("nan")

    def per_replan(self) -> dict[str, float]:
        """Mean seconds per replanning: ``fd``, ``backward``, ``line_search``, ``other`` (``nan`` if none)."""
        n = self.replans
        if n == 0:
            return {k: float("nan") for k in ("fd", "backward", "line_search", "other")}
        return {
            "fd": self.fd_s / n,
            "backward": self.backward_s / n,
            "line_search": self.line_search_s / n,
            "other": self.other_s / n,
        }


def label_curvature(Quu: Array, Quu_reg: Array) -> Array | None:
    """The ``Q_uu [T, nu, nu]`` whose inverse is each step's label covariance: the unregularized one where it
    is positive definite, and the regularized one (which the gains were computed with) only at the steps
    where it is not; ``None`` if some step has neither.

    Taking the regularized one at every step of a pass that needed ``mu > 0`` would add ``mu`` (which the
    line search can drive to 1e6 and more) to the curvature of steps that never needed it, and give their
    labels precisions many orders above the rest.

    :param Quu: the backward pass' unregularized ``Q_uu`` ``[T, nu, nu]``.
    :param Quu_reg: its regularized ``Q~_uu`` ``[T, nu, nu]``.
    """
    raw, reg = symmetrize(Quu), symmetrize(Quu_reg)
    use_raw = positive_definite_steps(raw)
    if not np.all(use_raw | positive_definite_steps(reg)):
        return None
    return np.where(use_raw[:, None, None], raw, reg)


@dataclass
class _Plan:
    """One window's plan: nominal ``X[H + 1]``, ``U[H]``, gains ``K[H]``, unregularized ``Q_uu[H]`` (PD),
    and the global step at which it starts."""

    start: int
    X: Array
    U: Array
    K: Array
    Quu: Array


class ReplanningTeacher:
    """Soft iLQG replanned along a rollout (see the module docstring).

    Use: ``reset(x0)`` at the rollout's first state, then ``label(t, x_t)`` at every visited state in order
    (``t = 0, 1, ...``); each label's ``mean`` is the teacher's action there.

    :param dynamics: the model the windows are planned on.
    :param cost: the window cost; evaluated on ``H``-step windows, so it must accept any ``T`` (be
        time-invariant); its final-state term applies at each window's end.
    :param settings: the teacher's constants; ``None`` means ``TeacherSettings()``.
    :raises TypeError: if ``settings`` is not a :class:`TeacherSettings`.
    """

    def __init__(self, dynamics: Dynamics, cost: Cost, settings: TeacherSettings | None = None) -> None:
        settings = TeacherSettings() if settings is None else settings
        if not isinstance(settings, TeacherSettings):
            raise TypeError(f"settings must be a TeacherSettings, got {type(settings).__name__}")
        self.dynamics = dynamics
        self.cost = cost
        self.settings = settings
        fresh = settings.fd_fresh_steps
        self._cache = None if fresh is None else WindowJacobianCache(dynamics, fresh)
        planning_dynamics: Dynamics = dynamics if self._cache is None else self._cache
        self._ilqg = ILQG(planning_dynamics, cost, settings.ilqg_settings, temperature=settings.temperature)
        self._plan: _Plan | None = None
        self._last_t = -1
        self._timings = TeacherTimings()

    # ------------------------------------------------------------------ construction
    @classmethod
    def for_env(
        cls,
        env_or_id: Any,
        settings: TeacherSettings | None = None,
        *,
        n_threads: int = 1,
        cost: Cost | None = None,
        **cost_overrides: float,
    ) -> ReplanningTeacher:
        """A teacher on a Gymnasium MuJoCo env's exact dynamics with its locomotion cost.

        :param env_or_id: an env id such as ``"Walker2d-v5"`` or a made env (its model is planned on).
        :param settings: the teacher's constants; ``None`` means ``TeacherSettings()``.
        :param n_threads: simulation threads of the dynamics (default 1).
        :param cost: the window cost; ``None`` means ``LocomotionCost.for_env(env_or_id, **cost_overrides)``.
        :param cost_overrides: keyword overrides of :meth:`~sb3_gps.costs.locomotion.LocomotionCost.for_env`
            (e.g. ``target_velocity=2.0``); only without ``cost``.
        :return: the teacher.
        :raises ValueError: if both ``cost`` and ``cost_overrides`` are given.
        """
        from sb3_gps.costs.locomotion import LocomotionCost
        from sb3_gps.dynamics.mujoco import MujocoDynamics

        dyn = MujocoDynamics.from_env(env_or_id, n_threads=n_threads)
        if cost is not None and cost_overrides:
            raise ValueError("pass either a cost or LocomotionCost.for_env overrides, not both")
        window_cost = LocomotionCost.for_env(dyn.env, **cost_overrides) if cost is None else cost
        return cls(dyn, window_cost, settings)

    # ------------------------------------------------------------------ state
    @property
    def timings(self) -> TeacherTimings:
        """Where the time went (see :class:`TeacherTimings`)."""
        return self._timings

    def reset_timings(self) -> None:
        """Zero :attr:`timings`."""
        self._timings = TeacherTimings()

    @property
    def plan_start(self) -> int:
        """Global step at which the current plan starts.

        :raises RuntimeError: before :meth:`reset`.
        """
        return self._require_plan().start

    @property
    def plan(self) -> tuple[Array, Array, Array]:
        """Copies of the current plan's nominal ``X[H + 1, nx]``, ``U[H, nu]`` and gains ``K[H, nu, ndx]``.

        :raises RuntimeError: before :meth:`reset`.
        """
        p = self._require_plan()
        return p.X.copy(), p.U.copy(), p.K.copy()

    def _require_plan(self) -> _Plan:
        if self._plan is None:
            raise RuntimeError("ReplanningTeacher: call reset(x0) before label()")
        return self._plan

    # ------------------------------------------------------------------ argument checks
    def _check_state(self, x: ArrayLike, what: str) -> Array:
        nx = self.dynamics.nx
        xa = np.asarray(x, dtype=np.float64)
        if xa.shape != (nx,):
            raise ValueError(f"{what} must have shape [nx={nx}], got {xa.shape}")
        if not np.all(np.isfinite(xa)):
            raise ValueError(f"{what} is not finite: {xa}")
        return xa

    def _check_penalty(self, penalty: GuidingPenalty | None) -> GuidingPenalty | None:
        if penalty is None:
            return None
        if not isinstance(penalty, GuidingPenalty):
            raise TypeError(
                "policy_penalty must be a cost with a `horizon` (e.g. PolicyKLPenalty), "
                f"got {type(penalty).__name__}"
            )
        if int(penalty.horizon) != self.settings.horizon:
            raise ValueError(
                f"policy_penalty has horizon {penalty.horizon}, the teacher's window is {self.settings.horizon}"
            )
        return penalty

    def _window_guess(self, U_init: ArrayLike | None) -> Array:
        H, nu = self.settings.horizon, self.dynamics.nu
        if U_init is None:
            return np.zeros((H, nu))
        U0 = np.asarray(U_init, dtype=np.float64)
        if U0.ndim != 2 or U0.shape[1] != nu or U0.shape[0] < 1:
            raise ValueError(f"U_init must have shape [T >= 1, nu={nu}], got {U0.shape}")
        if not np.all(np.isfinite(U0)):
            raise ValueError("U_init is not finite")
        pad = np.repeat(U0[-1:], max(H - U0.shape[0], 0), axis=0)
        return np.concatenate([U0[:H], pad], axis=0)

    # ------------------------------------------------------------------ planning
    def _solve(
        self,
        t: int,
        x: Array,
        U_guess: Array,
        iterations: int,
        penalty: GuidingPenalty | None,
        mu_init: float | None = None,
    ) -> ILQGResult | None:
        """The iLQG solve of the window starting at step ``t`` (from ``mu_init``, ``None`` for the iLQG
        settings' own), or ``None`` if it could not even start (non-finite warm start)."""
        if self._cache is not None:
            self._cache.window_start = t
        try:
            return self._ilqg.solve(
                x,
                U_guess,
                extra_cost=penalty,
                max_iter=iterations,
                compute_controller=self.settings.final_linearization,
                mu_init=mu_init,
            )
        except (ValueError, np.linalg.LinAlgError) as err:
            logger.warning("ReplanningTeacher: window solve failed (%s)", err)
            return None

    def _accept(self, res: ILQGResult | None, start: int) -> _Plan | None:
        """The plan of a solve, or ``None`` (with the reason logged) if the safeguard rejects it."""
        if res is None:
            return None
        bp = res.backward
        if bp is None:
            logger.warning("ReplanningTeacher: no backward pass succeeded (%s)", res.message)
            return None
        X, U, K = res.X, res.U, bp.K
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(U)) and np.all(np.isfinite(K))):
            logger.warning("ReplanningTeacher: plan is not finite")
            return None
        Quu = label_curvature(bp.Quu, bp.Quu_reg)
        if Quu is None:
            logger.warning("ReplanningTeacher: Q_uu of the plan cannot be factorized")
            return None
        return _Plan(start, np.array(X), np.array(U), np.array(K), Quu)

    def _record(self, res: ILQGResult | None) -> None:
        if res is None:
            return
        tm = self._timings
        tm.fd_s += res.timing.fd
        tm.backward_s += res.timing.backward
        tm.line_search_s += res.timing.line_search

    def reset(
        self, x0: ArrayLike, U_init: ArrayLike | None = None, policy_penalty: GuidingPenalty | None = None
    ) -> None:
        """Start a rollout at ``x0``: plan its first window with ``initial_iterations`` iterations.

        If that plan fails the safeguard, the teacher starts from the initial guess itself, open loop
        (zero gains, unit ``Q_uu``), with a warning and a fallback counted; the next label replans.

        :param x0: the rollout's first state ``[nx]``.
        :param U_init: initial guess ``[>= 1, nu]`` (truncated, or padded with its last control, to ``H``),
            or ``None`` for zeros; e.g. the previous rollout's first plan.
        :param policy_penalty: the guiding term of the first window, or ``None`` (see :meth:`label`).
        :raises ValueError: on a wrong or non-finite ``x0`` or ``U_init``, or a penalty of another horizon.
        """
        t0 = time.perf_counter()
        x = self._check_state(x0, "x0")
        penalty = self._check_penalty(policy_penalty)
        guess = self._window_guess(U_init)
        bounds = self.dynamics.control_bounds
        if bounds is not None:
            guess = np.clip(guess, bounds[0], bounds[1])
        if self._cache is not None:
            self._cache.clear()
        res = self._solve(0, x, guess, self.settings.initial_iterations, penalty)
        plan = self._accept(res, 0)
        if plan is None:
            logger.warning("ReplanningTeacher: the first window failed; acting open loop on the initial guess")
            self._timings.fallbacks += 1
            H, nu, ndx = self.settings.horizon, self.dynamics.nu, self.dynamics.ndx
            X = np.full((H + 1, self.dynamics.nx), np.nan)
            X[0] = x
            plan = _Plan(0, X, guess, np.zeros((H, nu, ndx)), np.broadcast_to(np.eye(nu), (H, nu, nu)).copy())
        self._plan = plan
        self._last_t = -1
        self._timings.initial_plans += 1
        self._timings.initial_s += time.perf_counter() - t0

    def _replan(self, t: int, x: Array, penalty: GuidingPenalty | None) -> bool:
        """Replan the window starting at step ``t`` from ``x``; ``False`` if the safeguard rejected it."""
        old = self._require_plan()
        guess = shifted_plan(old.U, t - old.start)
        res = self._solve(t, x, guess, self.settings.iterations_per_replan, penalty, self.settings.warm_start_mu)
        self._record(res)
        self._timings.replans += 1
        plan = self._accept(res, t)
        if plan is None:
            self._timings.fallbacks += 1
            logger.warning("ReplanningTeacher: replanning at step %d discarded; acting on the previous plan", t)
            return False
        self._plan = plan
        return True

    def label(self, t: int, x: ArrayLike, policy_penalty: GuidingPenalty | None = None) -> TeacherLabel:
        """The teacher's local Gaussian at the visited state ``x`` of step ``t``.

        Replans first if the current plan started ``replan_every`` or more steps before ``t`` (or a previous
        replanning fell back).

        :param t: the global step index; non-decreasing across calls since :meth:`reset`, from 0.
        :param x: the visited state ``[nx]``.
        :param policy_penalty: the guiding term ``-lambda log pi_theta(u | x)`` added to the window cost, e.g.
            a :class:`~sb3_gps.trajopt.policy_kl.PolicyKLPenalty` of horizon ``H`` with ``lam = lambda *
            ones(H)`` and the policy's precision; ``None`` for the plain cost. It enters at replannings (a
            step acting on an existing plan uses the plan as it was made).
        :return: the label (always finite).
        :raises RuntimeError: before :meth:`reset`.
        :raises ValueError: on a wrong or non-finite ``x``, a decreasing ``t``, or a penalty of another
            horizon.
        """
        t_start = time.perf_counter()
        plan = self._require_plan()
        xa = self._check_state(x, "x")
        penalty = self._check_penalty(policy_penalty)
        if isinstance(t, bool) or int(t) != t or t < 0:
            raise ValueError(f"t must be a non-negative integer, got {t!r}")
        t = int(t)
        if t < self._last_t:
            raise ValueError(f"label: steps must not decrease (got t={t} after t={self._last_t}); call reset()")
        if t < plan.start:
            raise ValueError(f"label: step {t} precedes the current plan's start {plan.start}")
        tm = self._timings
        phases_before = tm.fd_s + tm.backward_s + tm.line_search_s
        replanned = fell_back = False
        if t - plan.start >= self.settings.replan_every:
            replanned = True
            fell_back = not self._replan(t, xa, penalty)
            plan = self._require_plan()
        label = self._label_from(plan, t, xa)
        label.replanned, label.fell_back = replanned, fell_back
        self._last_t = t
        tm.steps += 1
        phases = tm.fd_s + tm.backward_s + tm.line_search_s - phases_before
        tm.other_s += time.perf_counter() - t_start - phases
        return label

    def _label_from(self, plan: _Plan, t: int, x: Array) -> TeacherLabel:
        """The plan's feedback law and soft covariance at ``x``, ``j = t - start`` steps in (the last step
        of the window if a run of fallbacks has outlived it)."""
        j = min(t - plan.start, self.settings.horizon - 1)
        u = plan_feedback(self.dynamics, plan.X[j], plan.U[j], plan.K[j], x)
        temp = self.settings.temperature
        precision = plan.Quu[j] / temp
        covariance = symmetrize(temp * np.linalg.inv(plan.Quu[j]))
        return TeacherLabel(mean=u, covariance=covariance, precision=precision.copy(), replanned=False, fell_back=False)
