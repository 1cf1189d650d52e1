"""DAgger with the DDP controller as the expert, and the thesis' "weighted DAgger" (§5.5.1-5.5.2).

DAgger (Ross et al., 2011) trains the policy by supervised learning on the states it visits itself, labelled
with the expert's actions. Here the expert of condition ``i`` is its guiding distribution ``q_i`` (the
linear-Gaussian DDP controller the GPS classes start from; its mean action ``U_t + K_t (x_t ⊖ X_t)`` is the
label), as in the thesis. The first iteration's data are ``n_guiding_samples`` rollouts of ``q_i`` (the
expert's own states: DAgger's ``beta_0 = 1``); every later iteration adds ``n_rollouts`` stochastic rollouts
of the policy per condition (``beta = 0``), and the policy mean is refitted by least squares to the labels
of the whole aggregated data set. The policy's noise is the guiding distributions' mean action variance
(the noise the expert's samples had).

``weighted=True`` is the thesis' improved variant, which "weights each sample by its probability under the
[initial] trajectory distribution": the pair at step ``t`` of rollout ``n`` gets the weight
``exp(p * (l_nt - max_m l_mt))`` with ``l_nt = sum_{s <= t} log q_i(u_s | x_s)`` its prefix's log-density
under ``q_i`` (the density ISGPS' importance weights use) and ``p = weight_power``. The maximum is over the
condition's data at the same step, so the most probable prefix gets weight 1. A whole 500-step prefix's
density spans hundreds of nats between samples; the power (``1 / T`` by default, our choice: the thesis
gives none) keeps the weights from selecting a single sample.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from stable_baselines3.common.type_aliases import GymEnv

from sb3_gps.algos.base import GuidedPolicySearch, IterationTimes
from sb3_gps.dynamics.base import Array
from sb3_gps.policies.gaussian_mlp import GaussianMlpPolicy


def prefix_weights(prefix_log_q: Array, power: float) -> Array:
    """Weighted DAgger's per-pair weights from the prefixes' cumulative log-densities.

    :param prefix_log_q: ``l_nt = sum_{s <= t} log q(u_s | x_s)`` ``[N, T]`` of one condition's rollouts.
    :param power: the exponent ``p`` applied to the density.
    :return: ``exp(p * (l_nt - max_m l_mt))`` ``[N, T]`` (non-finite log-densities get weight 0).
    """
    lq = np.where(np.isfinite(prefix_log_q), prefix_log_q, -np.inf)
    best = np.max(lq, axis=0, keepdims=True)
    best = np.where(np.isfinite(best), best, 0.0)
    return np.asarray(np.exp(power * (lq - best)))


class DAgger(GuidedPolicySearch):
    """DAgger with the DDP guiding distributions as experts; ``weighted=True`` is weighted DAgger.

    :param policy: ``"MlpPolicy"`` or a GaussianMlpPolicy class.
    :param env: a Gymnasium MuJoCo env or id (``None`` only when ``load`` builds the model).
    :param n_guiding_samples: expert rollouts per condition in the first data set (default 40, as Fig. 5.4).
    :param n_rollouts: policy rollouts per condition and iteration (default 10, as Fig. 5.4).
    :param weighted: weight the pairs by their prefix density under the guiding distribution (default
        ``False``).
    :param weight_power: the exponent of that density; ``None`` means ``1 / horizon``.
    :param kwargs: the shared settings of :class:`~sb3_gps.algos.base.GuidedPolicySearch` (``n_conditions``,
        ``horizon``, ``demonstrations``, ``temperature``, ``policy_fit_iterations``, ``seed``, ...).
    :raises ValueError: on out-of-range settings.
    """

    def __init__(
        self,
        policy: str | type[GaussianMlpPolicy],
        env: GymEnv | str | None,
        *,
        n_guiding_samples: int = 40,
        n_rollouts: int = 10,
        weighted: bool = False,
        weight_power: float | None = None,
        **kwargs: Any,
    ) -> None:
        if n_guiding_samples < 1 or n_rollouts < 1:
            raise ValueError(f"need n_guiding_samples >= 1 and n_rollouts >= 1, got {n_guiding_samples}, {n_rollouts}")
        if weight_power is not None and not (weight_power > 0.0 and np.isfinite(weight_power)):
            raise ValueError(f"weight_power must be positive and finite or None, got {weight_power}")
        self.n_guiding_samples = int(n_guiding_samples)
        self.n_rollouts = int(n_rollouts)
        self.weighted = bool(weighted)
        self._weight_power = weight_power
        # Per condition: the aggregated observations [N, T, nobs], labels [N, T, nu], prefix log-densities [N, T].
        self.data_obs: list[Array] = []
        self.data_labels: list[Array] = []
        self.data_log_q: list[Array] = []
        super().__init__(policy, env, **kwargs)

    @property
    def weight_power(self) -> float:
        """The exponent of weighted DAgger's densities."""
        return 1.0 / self.horizon if self._weight_power is None else float(self._weight_power)

    @property
    def steps_per_iteration(self) -> int:
        """Sample env steps of one iteration: ``n_rollouts`` per condition."""
        return len(self.conditions) * self.n_rollouts * self.horizon

    @property
    def initial_steps(self) -> int:
        """Sample env steps of the start: the expert rollouts."""
        return len(self.conditions) * self.n_guiding_samples * self.horizon

    # ------------------------------------------------------------------ data
    def _add_data(self, i: int, X: Array, U: Array) -> int:
        """Label rollouts ``X[N, T + 1, nx], U[N, T, nu]`` of condition ``i`` with q_i's mean actions and
        add them; non-finite rollouts are dropped. Returns how many were added."""
        dyn, q, T = self._dyn(), self.controllers[i], self.horizon
        ok = np.all(np.isfinite(X), axis=(1, 2)) & np.all(np.isfinite(U), axis=(1, 2))
        X, U = X[ok], U[ok]
        if X.shape[0] == 0:
            return 0
        obs = dyn.obs(X[:, :T].reshape(-1, dyn.nx)).reshape(X.shape[0], T, -1)
        labels = q.trajectory_mean(X)
        log_q = np.cumsum(q.trajectory_log_prob(X, U), axis=1)
        if len(self.data_obs) <= i:
            self.data_obs.append(obs)
            self.data_labels.append(labels)
            self.data_log_q.append(log_q)
        else:
            self.data_obs[i] = np.concatenate([self.data_obs[i], obs])
            self.data_labels[i] = np.concatenate([self.data_labels[i], labels])
            self.data_log_q[i] = np.concatenate([self.data_log_q[i], log_q])
        return int(X.shape[0])

    def pair_weights(self, i: int) -> Array:
        """The fit's weight of each pair of condition ``i``'s data ``[N, T]``: 1, or weighted DAgger's."""
        if not self.weighted:
            return np.ones(self.data_log_q[i].shape)
        return prefix_weights(self.data_log_q[i], self.weight_power)

    def _fit(self) -> tuple[float, float, bool]:
        """Weighted least squares of the policy mean on the aggregated data; noise = the experts'."""
        nu = self._dyn().nu
        obs = np.concatenate([o.reshape(-1, o.shape[-1]) for o in self.data_obs])
        labels = np.concatenate([a.reshape(-1, nu) for a in self.data_labels])
        w = np.concatenate([self.pair_weights(i).reshape(-1) for i in range(len(self.data_obs))])
        w = w / w.mean()
        fit = self._fit_policy_mean(obs, labels, w[:, None, None] * np.eye(nu))
        var = np.mean([np.diagonal(q.cov, axis1=1, axis2=2).mean(axis=0) for q in self.controllers], axis=0)
        self.policy.set_action_std(np.sqrt(var))
        return fit

    # ------------------------------------------------------------------ the algorithm
    def _initialize(self) -> None:
        """The experts (:meth:`_start_from_distributions`), their rollouts (which standardize the policy's
        inputs) and the first fit."""
        self._start_from_distributions()
        self.data_obs, self.data_labels, self.data_log_q = [], [], []
        rollouts = [
            self._sample(q, x0, self.n_guiding_samples) for q, x0 in zip(self.controllers, self.conditions, strict=True)
        ]
        self._set_input_normalization(np.concatenate([X[:, : self.horizon] for X, _ in rollouts]))
        for i, (X, U) in enumerate(rollouts):
            if self._add_data(i, X, U) == 0:
                raise RuntimeError(f"DAgger: every expert rollout of condition {i} diverged")
        self._fit()

    def _train_iteration(self) -> IterationTimes:
        times = IterationTimes()
        t0 = time.perf_counter()
        X, U = self._policy_rollouts(self.conditions, self.n_rollouts)
        costs = []
        for i in range(len(self.conditions)):
            self._add_data(i, X[i], U[i])
            with np.errstate(all="ignore"):
                costs.append(self.trajectory_costs(X[i], U[i]))
        times.sampling = time.perf_counter() - t0
        t0 = time.perf_counter()
        fit = self._fit()
        times.policy_fit = time.perf_counter() - t0
        rec = self.logger.record
        c = np.concatenate(costs)
        rec("gps/policy_cost", float(np.mean(c)))
        rec("gps/trajectory_cost", float(np.mean(self.nominal_trajectory_costs())))
        rec("gps/policy_fit_loss", fit[1])
        rec("gps/policy_fit_accepted", int(fit[2]))
        rec("train/dataset_rollouts", int(sum(o.shape[0] for o in self.data_obs)))
        if self.weighted:
            rec(
                "train/mean_pair_weight",
                float(np.mean(np.concatenate([self.pair_weights(i).ravel() for i in range(len(self.data_obs))]))),
            )
        return times

    # ------------------------------------------------------------------ persistence
    def _save_state(self) -> None:
        for i, q in enumerate(self.controllers):
            self._controller_to_store(i, q)
            self._put("data_obs", i, self.data_obs[i])
            self._put("data_labels", i, self.data_labels[i])
            self._put("data_log_q", i, self.data_log_q[i])

    def _restore_state(self) -> None:
        n = len(self.conditions)
        self.controllers = [self._controller_from_store(i) for i in range(n)]
        self.data_obs = [self._get("data_obs", i) for i in range(n)]
        self.data_labels = [self._get("data_labels", i) for i in range(n)]
        self.data_log_q = [self._get("data_log_q", i) for i in range(n)]

    def _excluded_save_params(self) -> list[str]:
        """The data set travels in :attr:`gps_state` (tensors), not in the pickle."""
        return [*super()._excluded_save_params(), "data_obs", "data_labels", "data_log_q"]
