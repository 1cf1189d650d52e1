"""Importance-sampled guided policy search (thesis §5.2, Algorithm 1).

Per condition ``c`` (initial state) the algorithm keeps a sample set ``S_c`` of trajectories, each drawn
from one of the condition's *sampling distributions*: guiding DDP solutions ``pi_G`` (linear-Gaussian,
soft-optimal, §5.2.2) and the policies ``pi_theta_k`` of earlier iterations. The policy minimizes::

    Phi(theta) = sum_c sum_t [ 1/Z_ct sum_i w_cit l(x_t^i, u_t^i) - w_r log Z_ct ]              (eq. 5.3)

with ``w_cit = pi_theta(tau_{i,1:t}) / q_c(tau_{i,1:t})`` and ``Z_ct = 1/m sum_i w_cit``, where ``q_c`` is the
fused distribution of the condition's samplers (the balance heuristic: weights proportional to how many of
the samples in the set each drew). Its gradient is the Appendix B one, computed by autograd through the
same expression.

Algorithm 1, line by line:

* 1-2: Guiding distributions from MPC + soft iLQG (or demonstrations) per condition; ``n_samples`` guiding
  samples (rollouts) each.
* 3: Pretraining: ``theta* = argmax sum_i log pi_theta(tau_i)`` over the guiding samples (L-BFGS on the
  mean and log-std), on their applied actions (see the departures).
* 4: ``S`` = guiding samples plus ``policy_rollouts`` samples of ``pi_theta*``.
* 6: ``S_k`` = the guiding samples plus the ``max_active_samples`` others with the highest importance weights
  under ``pi_theta*``.
* 7: L-BFGS on ``Phi`` twice: from ``theta*``, and from the parameters that maximize the log-likelihood of
  the lowest-cost sample (started at ``theta*``); the lower ``Phi`` wins.
* 8: ``policy_rollouts`` samples of ``pi_theta_k`` are added.
* 9: Optionally (``adaptive_guiding``) the guiding distributions are re-optimized by soft DDP on
  ``l - log pi_theta_k`` from the previous solution, and new guiding samples are drawn from them.
* 10-17: ``J(theta_k)`` and ``J(theta*)`` are estimated by eq. 5.2 on ``S_k`` plus the new samples. If
  ``theta_k`` is better it becomes ``theta*`` and ``w_r`` is divided by 10, else ``w_r`` is multiplied by
  10 (clamped to ``[w_r_min, w_r_max] = [1e-6, 1e-2]``), and after ``resample_after`` (4) consecutive
  failures new samples of ``pi_theta*`` are drawn.
* 19: The model's policy is ``pi_theta*`` after every iteration.

Ablations (used by the benchmark issue): ``regularized=False`` sets ``w_r = 0`` (eq. 5.2, the estimator of
prior work); ``guided=False`` keeps the guiding samples out of the objective (no pretraining; the policy
starts from its initialization and learns from its own samples only); ``restart_distribution=True``
replaces the guiding samples by rollouts of the policy started from states along the guiding samples
(uniformly random times), the restart-distribution baseline. ``pretraining`` says what line 3 fits:
the guiding samples (``"guiding"``, the default with ``guided=True``), the single initial example, the
nominal trajectory of each guiding distribution (``"example"``: with ``guided=False`` the thesis' "single
example" prior method), or nothing (``"none"``, the default with ``guided=False``). The thesis' "non-guided"
variant, which "does not use the guiding samples during the policy search, but does include them in the
supervised initialization", is ``guided=False, pretraining="guiding"``.

Departures, each for a stated reason:

* The weights are importance weights of the *unclipped* Gaussian draws: a guiding sample stores the draw of
  its controller before the clipping to the control range, as a policy sample stores its policy's draw
  (the simulator clamps both), and every sampling distribution and the policy evaluate those draws under
  their Gaussians. The trajectory is a function of the draws, so the weights are exact. (Before 2026-12-22
  the *clipped* actions were evaluated: where a guiding controller's mean lies beyond a bound its density at
  the bound is almost zero while the policy fitted to the clipped values gives them an ordinary one, so the
  guiding samples' log weights came out hundreds to tens of thousands of nats too high, and ISGPS stalled at
  its pretrained policy. Models saved before then resume with the clipped actions they stored.) Every
  sample is costed on its applied, clipped actions.
* The supervised fits (line 3's pretraining, line 7's best-sample start) fit the *applied* actions: every
  draw beyond a bound gives the trajectory the bound. A guiding sample that falls off its nominal draws
  wild actions from its feedback law (up to 171 on the thesis walker, whose control range is ``[-1, 1]``),
  and fitted unclipped they set the pretrained policy: its action std came out at 0.75-3.7 there, and its
  deterministic mean fell after 23-24 steps (with the applied actions: 0.24-0.27, and 173-201 steps; 2026-12-25).
* The stored sample set is capped (``max_stored_samples`` per condition, lowest weights under
  ``pi_theta*`` dropped first, guiding samples never), and a sampling distribution with no samples left is
  forgotten, so memory stays flat over a long run; the thesis does not say how large its set grew.
* The final state's cost is added to the last step's, since the last action decides it.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
import torch as th
from numpy.typing import NDArray
from scipy.optimize import minimize
from stable_baselines3.common.type_aliases import GymEnv

from sb3_gps.algos.base import GuidedPolicySearch, IterationTimes
from sb3_gps.dynamics.base import Array
from sb3_gps.policies.gaussian_mlp import GaussianMlpPolicy
from sb3_gps.trajopt.controller import LinearGaussianController, StateDiff
from sb3_gps.trajopt.ilqg import ILQG
from sb3_gps.trajopt.policy_kl import PolicyKLPenalty

logger = logging.getLogger(__name__)


def _with_parameters(policy: GaussianMlpPolicy, theta: Array, fn: Any) -> Any:
    """``fn()`` evaluated with the policy's parameters temporarily set to ``theta``."""
    saved = policy.get_numpy()
    policy.set_from_numpy(theta)
    try:
        return fn()
    finally:
        policy.set_from_numpy(saved)


@dataclass
class GuidingSampler:
    """A guiding DDP distribution ``pi_G`` as a sampler of the fused distribution.

    :param controller: the linear-Gaussian controller.
    """

    controller: LinearGaussianController
    kind_code: ClassVar[int] = 0
    """How a save records this kind of sampler."""

    def step_log_probs(self, X: Array, U: Array, obs: Array, policy: GaussianMlpPolicy) -> Array:
        """``log pi_G(u_t | x_t)`` ``[N, T]`` (``obs`` and ``policy`` unused)."""
        return np.asarray(self.controller.trajectory_log_prob(X, U), dtype=np.float64)

    def to_arrays(self) -> dict[str, Array]:
        """The sampler as plain arrays: its controller's :meth:`~LinearGaussianController.to_arrays`."""
        return self.controller.to_arrays()

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Array], state_diff: StateDiff) -> GuidingSampler:
        """Rebuild a sampler saved with :meth:`to_arrays`.

        :param arrays: the arrays.
        :param state_diff: the dynamics' state difference (not stored).
        """
        return cls(LinearGaussianController.from_arrays(arrays, state_diff))


@dataclass
class PolicySampler:
    """An earlier policy ``pi_theta_k`` as a sampler of the fused distribution.

    :param theta: its flat parameters (mean network and log-std).
    """

    theta: Array
    kind_code: ClassVar[int] = 1
    """How a save records this kind of sampler."""

    def step_log_probs(self, X: Array, U: Array, obs: Array, policy: GaussianMlpPolicy) -> Array:
        """``log pi_theta_k(u_t | o_t)`` ``[N, T]``, evaluated with ``policy``'s architecture."""
        return np.asarray(_with_parameters(policy, self.theta, lambda: policy.log_prob_numpy(obs, U)))

    def to_arrays(self) -> dict[str, Array]:
        """The sampler as plain arrays: ``theta``."""
        return {"theta": self.theta}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Array], state_diff: StateDiff) -> PolicySampler:
        """Rebuild a sampler saved with :meth:`to_arrays`.

        :param arrays: the arrays.
        :param state_diff: unused (the signature of :meth:`GuidingSampler.from_arrays`).
        """
        return cls(arrays["theta"])


Sampler = GuidingSampler | PolicySampler
SAMPLER_TYPES: dict[int, type[GuidingSampler] | type[PolicySampler]] = {
    cls.kind_code: cls for cls in (GuidingSampler, PolicySampler)
}
"""The sampler classes by the kind code a save records."""
Indices = NDArray[Any]
"""Integer (or boolean) index arrays into a sample set."""


@dataclass
class SampleSet:
    """One condition's trajectories, their costs, and their per-step log-densities under every sampler.

    :param X: states ``[N, T + 1, nx]``.
    :param U: applied actions ``[N, T, nu]``.
    :param obs: observations ``[N, T, nobs]``.
    :param cost: per-step costs ``[N, T]`` (the final state's cost added to the last step).
    :param source: index into ``samplers`` of the distribution each sample was drawn from ``[N]``.
    :param guiding: whether each sample is a guiding sample ``[N]``.
    :param log_p: ``log p_j(u_t | x_t)`` of every sample under every sampler ``[J, N, T]``.
    :param samplers: the sampling distributions: linear-Gaussian controllers or policy parameter vectors.
    """

    X: Array
    U: Array
    obs: Array
    cost: Array
    source: Indices
    guiding: Indices
    log_p: Array
    samplers: list[Sampler] = field(default_factory=list)

    @property
    def size(self) -> int:
        """Number of samples."""
        return int(self.X.shape[0])


class ISGPS(GuidedPolicySearch):
    """Importance-sampled guided policy search (Algorithm 1 of the thesis), as an SB3 algorithm.

    ``model = ISGPS("MlpPolicy", "Swimmer-v5", n_conditions=4); model.learn(100_000)``.

    :param policy: ``"MlpPolicy"`` or a GaussianMlpPolicy class.
    :param env: a Gymnasium MuJoCo env or id (``None`` only when ``load`` builds the model).
    :param n_samples: guiding samples, rollouts of each guiding distribution per condition, drawn at the
        start and, unless ``adaptive_samples`` is given, after every adaptive guiding update (default 5).
    :param policy_rollouts: samples of the new policy per condition and iteration (default 5).
    :param max_active_samples: non-guiding samples per condition in the objective's subset ``S_k``
        (default 20).
    :param max_stored_samples: non-guiding samples kept per condition (default 60).
    :param w_r_init: initial regularizer weight (default 1e-2, the most regularized).
    :param w_r_min: lower clamp of ``w_r`` (default 1e-6, the thesis).
    :param w_r_max: upper clamp (default 1e-2, the thesis).
    :param resample_after: consecutive failed iterations before resampling ``pi_theta*`` (default 4).
    :param adaptive_samples: samples of each re-optimized guiding distribution per iteration with
        ``adaptive_guiding``; ``None`` (default) means ``n_samples`` (the thesis' adapted variant drew 10).
    :param adaptive_guiding: re-optimize the guiding distributions against ``l - log pi_theta`` each
        iteration (default ``False``: "many domains do not require adaptive samples").
    :param trajopt_iterations: soft iLQG iterations of each adaptive guiding update (default 3).
    :param regularized: include the ``-w_r log Z_t`` regularizer (default ``True``; ``False`` is the ablation).
    :param guided: include the guiding samples in the objective and pretrain on them (default ``True``).
    :param restart_distribution: the restart-distribution ablation (module docstring; default ``False``).
    :param pretraining: what line 3 fits by maximum likelihood: ``"guiding"`` samples, the single
        ``"example"`` (each guiding distribution's nominal trajectory) or ``"none"``; ``None`` (default)
        means ``"guiding"`` if ``guided`` else ``"none"``.
    :param is_iterations: L-BFGS iterations per objective optimization (default 100).
    :param initial_action_std: with ``temperature=None``, the temperature is chosen so that the first guiding
        distribution has this median action standard deviation, as a fraction of half the control range;
        ``None`` (default): the env's declared one, else 0.1 (:class:`~sb3_gps.algos.base.GuidedPolicySearch`).
    :param temperature: the guiding distributions' cost scale (``cost / temperature``); ``None`` chooses it
        as above.
    :param kwargs: the shared settings of :class:`~sb3_gps.algos.base.GuidedPolicySearch` (``n_conditions``,
        ``conditions``, ``horizon``, ``cost``, ``demonstrations``, ``policy_kwargs``, ``tensorboard_log``,
        ``verbose``, ``seed``, ...).
    :raises ValueError: on out-of-range settings.
    """

    def __init__(
        self,
        policy: str | type[GaussianMlpPolicy],
        env: GymEnv | str | None,
        *,
        n_samples: int = 5,
        policy_rollouts: int = 5,
        max_active_samples: int = 20,
        max_stored_samples: int = 60,
        w_r_init: float = 1e-2,
        w_r_min: float = 1e-6,
        w_r_max: float = 1e-2,
        resample_after: int = 4,
        adaptive_guiding: bool = False,
        adaptive_samples: int | None = None,
        trajopt_iterations: int = 3,
        regularized: bool = True,
        guided: bool = True,
        restart_distribution: bool = False,
        pretraining: Literal["guiding", "example", "none"] | None = None,
        is_iterations: int = 100,
        initial_action_std: float | None = None,
        temperature: float | None = None,
        **kwargs: Any,
    ) -> None:
        if n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {n_samples}")
        if policy_rollouts < 1 or max_active_samples < 1 or max_stored_samples < max_active_samples:
            raise ValueError(
                "need policy_rollouts >= 1, max_active_samples >= 1 and max_stored_samples >= max_active_samples; "
                f"got {policy_rollouts}, {max_active_samples}, {max_stored_samples}"
            )
        if not 0.0 < w_r_min <= w_r_init <= w_r_max:
            raise ValueError(f"need 0 < w_r_min <= w_r_init <= w_r_max, got {w_r_min}, {w_r_init}, {w_r_max}")
        if resample_after < 1 or trajopt_iterations < 1 or is_iterations < 1:
            raise ValueError("resample_after, trajopt_iterations and is_iterations must be >= 1")
        if restart_distribution and not guided:
            raise ValueError(
                "restart_distribution needs guided=True (its restart states come from the guiding samples)"
            )
        self.n_samples = int(n_samples)
        if adaptive_samples is not None and adaptive_samples < 1:
            raise ValueError(f"adaptive_samples must be >= 1 or None, got {adaptive_samples}")
        # Kept as given: a model saved before the setting existed loads with None, i.e. n_samples.
        self._adaptive_samples = None if adaptive_samples is None else int(adaptive_samples)
        self.policy_rollouts = int(policy_rollouts)
        self.max_active_samples = int(max_active_samples)
        self.max_stored_samples = int(max_stored_samples)
        self.w_r = float(w_r_init)
        self.w_r_min = float(w_r_min)
        self.w_r_max = float(w_r_max)
        self.resample_after = int(resample_after)
        self.adaptive_guiding = bool(adaptive_guiding)
        self.trajopt_iterations = int(trajopt_iterations)
        self.regularized = bool(regularized)
        self.guided = bool(guided)
        self.restart_distribution = bool(restart_distribution)
        if pretraining not in (None, "guiding", "example", "none"):
            raise ValueError(f"pretraining must be 'guiding', 'example', 'none' or None, got {pretraining!r}")
        self.pretraining: Literal["guiding", "example", "none"] = (
            pretraining if pretraining is not None else ("guiding" if guided else "none")
        )
        self.is_iterations = int(is_iterations)
        self.failures = 0
        self.sample_sets: list[SampleSet] = []
        self.best_theta: Array | None = None
        super().__init__(policy, env, temperature=temperature, initial_action_std=initial_action_std, **kwargs)

    @property
    def adaptive_samples(self) -> int:
        """Samples of each re-optimized guiding distribution per adaptive iteration."""
        return self.n_samples if self._adaptive_samples is None else self._adaptive_samples

    @property
    def steps_per_iteration(self) -> int:
        """Nominal sample env steps per iteration: the new policy's rollouts (plus adaptive guiding samples)."""
        per = self.policy_rollouts + (self.adaptive_samples if self.adaptive_guiding else 0)
        return len(self.conditions) * per * self.horizon

    @property
    def initial_steps(self) -> int:
        """Sample env steps of the initialization: the guiding samples and the pretrained policy's samples
        (``learn(initial_steps + k * steps_per_iteration)`` runs ``k`` iterations)."""
        return len(self.conditions) * (self.n_samples + self.policy_rollouts) * self.horizon

    # ------------------------------------------------------------------ sample bookkeeping
    def _log_p(self, sampler: Sampler, X: Array, U: Array, obs: Array) -> Array:
        """Per-step action log-densities ``[N, T]`` of samples under one sampler."""
        return sampler.step_log_probs(X, U, obs, self.policy)

    def _add_samples(self, c: int, sampler: Sampler, X: Array, U: Array, guiding: bool) -> int:
        """Add trajectories drawn from ``sampler`` to condition ``c``'s set; non-finite ones are dropped.

        ``U`` are the sampler's unclipped draws (module docstring): stored for the densities, and costed as
        the simulator applied them, clipped to the control range.
        """
        ok = np.all(np.isfinite(X), axis=(1, 2)) & np.all(np.isfinite(U), axis=(1, 2))
        cost = self.step_costs(X[ok], self._applied(U[ok])) if ok.any() else np.zeros((0, self.horizon))
        ok_idx = np.flatnonzero(ok)
        finite_cost = np.all(np.isfinite(cost), axis=1)
        keep = ok_idx[finite_cost]
        if keep.size < X.shape[0]:
            logger.warning("ISGPS: dropped %d non-finite samples of condition %d", X.shape[0] - keep.size, c)
        if keep.size == 0:
            return 0
        X, U, cost = X[keep], U[keep], cost[finite_cost]
        dyn, T = self._dyn(), self.horizon
        obs = dyn.obs(X[:, :T].reshape(-1, dyn.nx)).reshape(X.shape[0], T, -1)
        s = self.sample_sets[c]
        s.samplers.append(sampler)
        j_new = len(s.samplers) - 1
        # Existing samples under the new sampler, and the new samples under every sampler.
        old_under_new = self._log_p(sampler, s.X, s.U, s.obs)[None] if s.size else np.zeros((1, 0, T))
        new_under_all = np.stack([self._log_p(q, X, U, obs) for q in s.samplers])
        s.log_p = np.concatenate([np.concatenate([s.log_p, old_under_new], axis=0), new_under_all], axis=1)
        s.X = np.concatenate([s.X, X])
        s.U = np.concatenate([s.U, U])
        s.obs = np.concatenate([s.obs, obs])
        s.cost = np.concatenate([s.cost, cost])
        s.source = np.concatenate([s.source, np.full(X.shape[0], j_new)])
        s.guiding = np.concatenate([s.guiding, np.full(X.shape[0], guiding)])
        return int(keep.size)

    def _applied(self, U: Array) -> Array:
        """Actions as the simulator applies them: clipped to the dynamics' control range, if it has one."""
        bounds = self._dyn().control_bounds
        return U if bounds is None else np.clip(U, bounds[0], bounds[1])

    def _empty_set(self, obs_dim: int) -> SampleSet:
        dyn, T = self._dyn(), self.horizon
        return SampleSet(
            X=np.zeros((0, T + 1, dyn.nx)),
            U=np.zeros((0, T, dyn.nu)),
            obs=np.zeros((0, T, obs_dim)),
            cost=np.zeros((0, T)),
            source=np.zeros(0, dtype=np.int64),
            guiding=np.zeros(0, dtype=bool),
            log_p=np.zeros((0, 0, T)),
        )

    @staticmethod
    def _log_fused(s: SampleSet, idx: Indices) -> Array:
        """Cumulative log-density ``log q(tau_{i,1:t})`` ``[n, T]`` of the fused sampler of samples ``idx``.

        The fused distribution mixes the samplers that drew the samples in ``idx`` with weights proportional
        to their counts there (the balance heuristic).
        """
        src = s.source[idx]
        used, counts = np.unique(src, return_counts=True)
        cum = np.cumsum(s.log_p[used][:, idx], axis=-1)  # [J, n, T]
        log_w = np.log(counts / counts.sum())[:, None, None]
        m = np.max(cum + log_w, axis=0)
        return m + np.log(np.sum(np.exp(cum + log_w - m), axis=0))

    def _prune(self, s: SampleSet, log_w_best: Array) -> None:
        """Keep all guiding samples and the ``max_stored_samples`` others with the highest weights."""
        others = np.flatnonzero(~s.guiding)
        if others.size <= self.max_stored_samples:
            return
        order = others[np.argsort(-log_w_best[others], kind="stable")]
        keep = np.sort(np.concatenate([np.flatnonzero(s.guiding), order[: self.max_stored_samples]]))
        used = np.unique(s.source[keep])
        remap = -np.ones(len(s.samplers), dtype=np.int64)
        remap[used] = np.arange(used.size)
        s.X, s.U, s.obs, s.cost = s.X[keep], s.U[keep], s.obs[keep], s.cost[keep]
        s.guiding, s.source = s.guiding[keep], remap[s.source[keep]]
        s.log_p = s.log_p[used][:, keep]
        s.samplers = [s.samplers[j] for j in used]

    # ------------------------------------------------------------------ objective (eqs. 5.2 and 5.3)
    def _log_pi(self, pol: GaussianMlpPolicy, s: SampleSet, idx: Indices) -> th.Tensor:
        lp = pol.log_prob(th.as_tensor(s.obs[idx], dtype=pol.dtype), th.as_tensor(s.U[idx], dtype=pol.dtype))
        return th.cumsum(lp, dim=-1)

    def _objective(self, pol: GaussianMlpPolicy, active: list[tuple[Indices, Array]], w_r: float) -> th.Tensor:
        """``Phi(theta)`` of eq. 5.3 (``w_r = 0``: the normalized estimator of eq. 5.2)."""
        total = th.zeros((), dtype=pol.dtype)
        for s, (idx, log_q) in zip(self.sample_sets, active, strict=True):
            log_w = self._log_pi(pol, s, idx) - th.as_tensor(log_q, dtype=pol.dtype)  # [n, T]
            weights = th.softmax(log_w, dim=0)
            total = total + (weights * th.as_tensor(s.cost[idx], dtype=pol.dtype)).sum()
            if w_r > 0.0:
                log_z = th.logsumexp(log_w, dim=0) - math.log(idx.size)
                total = total - w_r * log_z.sum()
        return total

    def _active_sets(self, theta_ref: Array) -> list[tuple[Indices, Array]]:
        """Line 6: per condition, the guiding samples plus the ``max_active_samples`` others with the highest
        full-trajectory importance weights under ``theta_ref``, with their fused log-densities."""
        out = []
        for s in self.sample_sets:
            everything = np.arange(s.size)
            log_w = self._log_weights(theta_ref, s, everything)
            pool = np.flatnonzero(~s.guiding)
            order = pool[np.argsort(-log_w[pool], kind="stable")][: self.max_active_samples]
            # The ablations keep the guiding samples out of the objective (restart: they only supply states).
            use_guiding = self.guided and not self.restart_distribution
            guiding = np.flatnonzero(s.guiding) if use_guiding else np.zeros(0, dtype=np.int64)
            idx = np.unique(np.concatenate([guiding, order]).astype(np.int64))
            out.append((idx, self._log_fused(s, idx)))
        return out

    def _log_weights(self, theta: Array, s: SampleSet, idx: Indices) -> Array:
        """Full-trajectory ``log pi_theta(tau) - log q(tau)`` of samples ``idx`` under the fused sampler of
        the whole set."""
        pol = self.policy

        def final_log_pi() -> Array:
            with th.no_grad():
                return self._log_pi(pol, s, idx)[:, -1].cpu().numpy()

        lp = _with_parameters(pol, theta, final_log_pi)
        return lp - self._log_fused(s, np.arange(s.size))[idx, -1]

    def _estimate(self, theta: Array, active: list[tuple[Indices, Array]]) -> float:
        """Eq. 5.2: the normalized importance-sampled cost of ``pi_theta`` on the active sets."""
        pol = self.policy

        def estimate() -> float:
            with th.no_grad():
                return float(self._objective(pol, active, 0.0))

        return float(_with_parameters(pol, theta, estimate))

    def _minimize(self, theta0: Array, loss_fn: Any) -> tuple[Array, float]:
        pol = self.policy

        def fun(theta: Array) -> tuple[float, Array]:
            f, g = pol.loss_and_flat_grad(theta, loss_fn)
            if not (math.isfinite(f) and np.all(np.isfinite(g))):
                return math.inf, np.zeros_like(theta)
            return f, g

        res = minimize(fun, theta0, jac=True, method="L-BFGS-B", options={"maxiter": self.is_iterations})
        return np.asarray(res.x), float(res.fun)

    def _max_likelihood(self, theta0: Array, obs: Array, U: Array) -> Array:
        """Parameters maximizing ``sum log pi_theta(u | o)`` over pairs (L-BFGS from ``theta0``), with the
        actions ``U`` as the simulator applies them (clipped to the control range; module docstring)."""
        o = th.as_tensor(obs, dtype=self.policy.dtype)
        # Every draw beyond a bound gives the same trajectory. Fitted unclipped, the wild draws of a guiding
        # sample whose feedback law is far off its nominal (after a fall) would set the policy's mean and std.
        a = th.as_tensor(self._applied(U), dtype=self.policy.dtype)

        def nll(p: GaussianMlpPolicy) -> th.Tensor:
            return -p.log_prob(o, a).mean()

        theta, f = self._minimize(theta0, nll)
        return theta if math.isfinite(f) else theta0

    def _optimize_policy(self, active: list[tuple[Indices, Array]]) -> tuple[Array, float]:
        """Line 7: L-BFGS on ``Phi`` from ``theta*`` and from the best-sample initialization."""
        assert self.best_theta is not None
        w_r = self.w_r if self.regularized else 0.0

        def phi(p: GaussianMlpPolicy) -> th.Tensor:
            return self._objective(p, active, w_r)

        candidates = [self._minimize(self.best_theta, phi)]
        # The lowest-cost active sample over all conditions.
        best = min(
            (
                (float(s.cost[idx].sum(axis=1).min()), c, int(idx[np.argmin(s.cost[idx].sum(axis=1))]))
                for c, (s, (idx, _)) in enumerate(zip(self.sample_sets, active, strict=True))
            ),
        )
        s = self.sample_sets[best[1]]
        theta_b = self._max_likelihood(self.best_theta, s.obs[best[2]], s.U[best[2]])
        candidates.append(self._minimize(theta_b, phi))
        theta, f = min(candidates, key=lambda c: c[1])
        self.policy.set_from_numpy(self.best_theta)
        return theta, f

    # ------------------------------------------------------------------ rollouts
    def _rollouts(self, theta: Array, starts: Array, n: int) -> tuple[Array, Array]:
        """``n`` stochastic rollouts of ``pi_theta`` from each row of ``starts`` ``[C, nx]``: ``[C, n, ...]``."""
        rollouts: tuple[Array, Array] = _with_parameters(self.policy, theta, lambda: self._policy_rollouts(starts, n))
        return rollouts

    def _restart_states(self) -> Array:
        """Per condition, one state along a random guiding sample at a random time (restart ablation)."""
        out = []
        for s in self.sample_sets:
            g = np.flatnonzero(s.guiding)
            i = g[self.rng.integers(g.size)]
            out.append(s.X[i, self.rng.integers(self.horizon)])
        return np.stack(out)

    def _add_policy_samples(self, theta: Array) -> None:
        starts = self._restart_states() if self.restart_distribution else self.conditions
        X, U = self._rollouts(theta, starts, self.policy_rollouts)
        for c in range(len(self.conditions)):
            self._add_samples(c, PolicySampler(theta.copy()), X[c], U[c], guiding=False)

    # ------------------------------------------------------------------ Algorithm 1
    def _initialize(self) -> None:
        """Lines 1-4: the guiding distributions (:meth:`_start_from_distributions`), guiding samples,
        pretraining on them, and the first samples of the pretrained policy."""
        self._start_from_distributions()
        dyn = self._dyn()
        obs_dim = int(np.prod(self.observation_space.shape or (1,)))
        self.sample_sets = [self._empty_set(obs_dim) for _ in self.conditions]
        for c, (q, x0) in enumerate(zip(self.controllers, self.conditions, strict=True)):
            X, U = self._sample(q, x0, self.n_samples, unclipped=True)
            self._add_samples(c, GuidingSampler(q), X, U, guiding=True)
        guiding_X = np.concatenate([s.X[s.guiding] for s in self.sample_sets])
        self._set_input_normalization(guiding_X[:, : self.horizon])
        theta = self.policy.get_numpy()
        if self.pretraining == "guiding":
            obs = np.concatenate([s.obs[s.guiding].reshape(-1, s.obs.shape[-1]) for s in self.sample_sets])
            U = np.concatenate([s.U[s.guiding].reshape(-1, dyn.nu) for s in self.sample_sets])
            theta = self._max_likelihood(theta, obs, U)  # line 3
        elif self.pretraining == "example":
            T = self.horizon
            obs = np.concatenate([dyn.obs(q.X_ref[:T]) for q in self.controllers])
            U = np.concatenate([q.U_ref for q in self.controllers])
            # One noiseless trajectory says nothing about the noise, and its likelihood grows without bound as
            # the std shrinks: keep the mean's fit and give the policy the guiding distributions' action noise.
            self.policy.set_from_numpy(self._max_likelihood(theta, obs, U))
            var = np.mean([np.diagonal(q.cov, axis1=1, axis2=2).mean(axis=0) for q in self.controllers], axis=0)
            self.policy.set_action_std(np.sqrt(var))
            theta = self.policy.get_numpy()
        self.best_theta = theta
        self.policy.set_from_numpy(theta)
        self._add_policy_samples(theta)  # line 4

    def _adapt_guiding(self, theta: Array, times: IterationTimes) -> int:
        """Line 9: soft DDP on ``cost / temperature - log pi_theta`` from each guiding solution, new samples."""
        dyn, T = self._dyn(), self.horizon
        pol = self.policy
        pol.set_from_numpy(theta)
        cost = self._scaled_cost()
        precision = np.broadcast_to(np.linalg.inv(pol.action_covariance()), (T, dyn.nu, dyn.nu))
        mean, mean_and_jacobian = self._policy_fns()
        rejected = 0
        try:
            for c, x0 in enumerate(self.conditions):
                t0 = time.perf_counter()
                neg_log_pi = PolicyKLPenalty(np.ones(T), precision, mean, mean_and_jacobian, dyn.state_add)
                res = ILQG(dyn, cost, self.ilqg_settings).solve(  # cov = Q_uu^{-1} of cost / temperature - log pi
                    x0, self.controllers[c].U_ref, extra_cost=neg_log_pi, max_iter=self.trajopt_iterations
                )
                times.fd += res.timing.fd
                times.trajopt += time.perf_counter() - t0
                if res.controller is None:
                    rejected += 1
                    logger.warning("ISGPS: no adaptive guiding distribution for condition %d; kept the old one", c)
                    continue
                self.controllers[c] = res.controller
                X, U = self._sample(res.controller, x0, self.adaptive_samples, unclipped=True)
                self._add_samples(c, GuidingSampler(res.controller), X, U, guiding=True)
        finally:
            pol.set_from_numpy(self.best_theta if self.best_theta is not None else theta)
        return rejected

    def _train_iteration(self) -> IterationTimes:
        times = IterationTimes()
        assert self.best_theta is not None
        t0 = time.perf_counter()
        active = self._active_sets(self.best_theta)
        theta_k, phi_k = self._optimize_policy(active)
        times.policy_fit = time.perf_counter() - t0
        t0 = time.perf_counter()
        finite = math.isfinite(phi_k) and bool(np.all(np.isfinite(theta_k)))
        if not finite:
            logger.warning("ISGPS: the policy optimization diverged (Phi = %s); iteration rejected", phi_k)
            theta_k = self.best_theta.copy()
        sizes = [s.size for s in self.sample_sets]
        self._add_policy_samples(theta_k)  # line 8
        new_policy_costs = np.concatenate(
            [s.cost[n0:].sum(axis=1) for s, n0 in zip(self.sample_sets, sizes, strict=True)]
        )
        times.sampling = time.perf_counter() - t0
        rejected = 0 if finite else 1
        if self.adaptive_guiding:
            rejected += self._adapt_guiding(theta_k, times)
        # Line 10: estimates on S_k plus the new samples.
        extended = []
        for s, (idx, _), n0 in zip(self.sample_sets, active, sizes, strict=True):
            ext = np.concatenate([idx, np.arange(n0, s.size)])
            extended.append((ext, self._log_fused(s, ext)))
        j_new = self._estimate(theta_k, extended) if finite else math.inf
        j_best = self._estimate(self.best_theta, extended)
        improved = finite and j_new < j_best
        if improved:
            self.best_theta = theta_k
            self.w_r = max(self.w_r / 10.0, self.w_r_min)
            self.failures = 0
        else:
            self.w_r = min(self.w_r * 10.0, self.w_r_max)
            self.failures += 1
            if self.failures >= self.resample_after:
                self._add_policy_samples(self.best_theta)  # line 16
                self.failures = 0
        self.policy.set_from_numpy(self.best_theta)
        self._log_iteration(phi_k, j_new, j_best, improved, rejected, new_policy_costs, extended)
        # After logging, which still indexes the sets as they were before.
        for s in self.sample_sets:
            self._prune(s, self._log_weights(self.best_theta, s, np.arange(s.size)))
        return times

    def _log_iteration(
        self,
        phi: float,
        j_new: float,
        j_best: float,
        improved: bool,
        rejected: int,
        new_policy_costs: Array,
        active: list[tuple[Indices, Array]],
    ) -> None:
        rec = self.logger.record
        guiding_costs = np.concatenate([s.cost[s.guiding].sum(axis=1) for s in self.sample_sets])
        rec("gps/is_objective", phi)
        rec("gps/estimated_cost_new", j_new)
        rec("gps/estimated_cost_best", j_best)
        rec("gps/improved", int(improved))
        rec("gps/w_r", self.w_r)
        # No new policy sample survives only when the simulator returned non-finite states for all of them
        # (they are dropped): log that as an infinite cost, as the other algorithms do, not as NaN.
        rec("gps/policy_cost", float(np.mean(new_policy_costs)) if new_policy_costs.size else math.inf)
        rec("gps/sample_cost", float(np.mean(guiding_costs)))
        rec("gps/trajectory_cost", float(np.mean(self.nominal_trajectory_costs())))
        rec("gps/rejected_updates", rejected)
        rec("gps/samples_stored", int(sum(s.size for s in self.sample_sets)))
        # Effective sample size of the final-step weights, and KL(pi || pi_G) estimated on pi's samples.
        ess, kl = [], []
        for s, (idx, log_q) in zip(self.sample_sets, active, strict=True):
            lw = self._log_weights(self.best_theta, s, idx) if self.best_theta is not None else log_q[:, -1]
            w = np.exp(lw - lw.max())
            ess.append(float(w.sum() ** 2 / np.sum(w**2)))
            mine = np.flatnonzero(~s.guiding)
            if mine.size:
                with th.no_grad():
                    lp = self._log_pi(self.policy, s, mine)[:, -1].cpu().numpy()
                guide = s.samplers[int(s.source[np.flatnonzero(s.guiding)[-1]])]
                kl.append(
                    float(np.mean(lp - np.cumsum(self._log_p(guide, s.X[mine], s.U[mine], s.obs[mine]), -1)[:, -1]))
                )
        rec("gps/effective_sample_size", float(np.mean(ess)))
        if kl:
            rec("gps/kl_mean", float(np.mean(kl)) / self.horizon)

    # ------------------------------------------------------------------ persistence
    def _save_state(self) -> None:
        assert self.best_theta is not None
        self.gps_state.put("best_theta", self.best_theta)
        for c, (q, s) in enumerate(zip(self.controllers, self.sample_sets, strict=True)):
            self._controller_to_store(c, q)
            for name in ("X", "U", "obs", "cost", "source", "log_p"):
                self._put(f"set_{name}", c, getattr(s, name))
            self._put("set_guiding", c, s.guiding.astype(np.int64))
            for j, sampler in enumerate(s.samplers):
                self._put_group(f"sampler{j}", c, sampler.to_arrays())
            self._put("sampler_kinds", c, np.asarray([sampler.kind_code for sampler in s.samplers], dtype=np.int64))

    def _restore_state(self) -> None:
        state_diff = self._dyn().state_diff
        self.best_theta = self.gps_state.get("best_theta")
        self.controllers, self.sample_sets = [], []
        for c in range(len(self.conditions)):
            self.controllers.append(self._controller_from_store(c))
            samplers: list[Sampler] = [
                SAMPLER_TYPES[int(kind)].from_arrays(self._get_group(f"sampler{j}", c), state_diff)
                for j, kind in enumerate(self._get("sampler_kinds", c))
            ]
            self.sample_sets.append(
                SampleSet(
                    X=self._get("set_X", c),
                    U=self._get("set_U", c),
                    obs=self._get("set_obs", c),
                    cost=self._get("set_cost", c),
                    source=self._get("set_source", c).astype(np.int64),
                    guiding=self._get("set_guiding", c).astype(bool),
                    log_p=self._get("set_log_p", c),
                    samplers=samplers,
                )
            )

    def _excluded_save_params(self) -> list[str]:
        """The sample sets and the best parameters travel in :attr:`gps_state` (tensors), not in the pickle."""
        return [*super()._excluded_save_params(), "sample_sets", "best_theta"]
