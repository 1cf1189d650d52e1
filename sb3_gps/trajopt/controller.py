"""Time-varying linear-Gaussian controllers and their state/action marginals (thesis §3.4, §5.3.2).

A :class:`LinearGaussianController` is the distribution

    q(u_t | x_t) = N(U_ref[t] + k[t] + K[t] (x_t ⊖ X_ref[t]),  chol[t] chol[t]^T)

around a reference trajectory. It is what iLQG returns as its soft-optimal policy (with
``cov = temperature * Q_uu^{-1}``) and what guided policy search samples from.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.dynamics.base import Array

StateDiff = Callable[[Array, Array], Array]
"""``state_diff(x_ref, x) -> x ⊖ x_ref``, batched over leading dims (as :meth:`Dynamics.state_diff`)."""


def _subtract(x_ref: Array, x: Array) -> Array:
    """Default :data:`StateDiff` for Euclidean states."""
    return x - x_ref


@dataclass
class TrajectoryMarginals:
    """Gaussian marginals of states and actions under a linear-Gaussian controller.

    All quantities are deviations from the controller's reference: ``dx_t = x_t ⊖ X_ref[t]`` (tangent
    space) and ``du_t = u_t - U_ref[t]``.

    :param dx_mean: state deviation means ``[T + 1, ndx]``.
    :param dx_cov: state deviation covariances ``[T + 1, ndx, ndx]``.
    :param du_mean: action deviation means ``[T, nu]``.
    :param du_cov: action covariances ``[T, nu, nu]``.
    :param dxdu_cov: state-action cross-covariances ``Cov(x_t, u_t) = Sigma_t K_t^T``, ``[T, ndx, nu]``.
    """

    dx_mean: Array
    dx_cov: Array
    du_mean: Array
    du_cov: Array
    dxdu_cov: Array

    @property
    def joint_cov(self) -> Array:
        """Joint covariances of ``[dx_t; du_t]``, ``[T, ndx + nu, ndx + nu]``."""
        T, ndx, nu = self.dxdu_cov.shape
        out = np.empty((T, ndx + nu, ndx + nu))
        out[:, :ndx, :ndx] = self.dx_cov[:T]
        out[:, :ndx, ndx:] = self.dxdu_cov
        out[:, ndx:, :ndx] = np.swapaxes(self.dxdu_cov, 1, 2)
        out[:, ndx:, ndx:] = self.du_cov
        return out


class LinearGaussianController:
    """Time-varying linear-Gaussian feedback controller (a :class:`~sb3_gps.dynamics.base.FeedbackPolicy`).

    Mean action ``U_ref[t] + k[t] + K[t] (x ⊖ X_ref[t])``; :meth:`act` adds ``chol[t] @ noise``. The
    covariance is stored through its lower Cholesky factors so sampling and log-densities need no
    factorization; :attr:`cov` rebuilds it.

    :param X_ref: reference states ``[T + 1, nx]`` (``[T, nx]`` is accepted too: the final state is never
        used for acting).
    :param U_ref: reference controls ``[T, nu]``.
    :param K: feedback gains ``[T, nu, ndx]`` acting on tangent deviations.
    :param k: feedforward offsets ``[T, nu]``; ``None`` means zero.
    :param chol: lower Cholesky factors of the action covariances ``[T, nu, nu]``; ``None`` means a
        deterministic controller (zero covariance; :meth:`log_prob` is then undefined).
    :param state_diff: ``state_diff(x_ref, x) -> x ⊖ x_ref``, batched; ``None`` means subtraction
        (then ``nx == ndx``).
    :param control_bounds: optional ``(lower[nu], upper[nu])``; if given, :meth:`act` clips its output
        (mean plus noise) to them, as the actuators would. :meth:`log_prob` and :meth:`marginals` ignore
        the clipping (they describe the unclipped Gaussian).
    :raises ValueError: on inconsistent shapes or non-finite parameters.
    """

    def __init__(
        self,
        X_ref: ArrayLike,
        U_ref: ArrayLike,
        K: ArrayLike,
        k: ArrayLike | None = None,
        chol: ArrayLike | None = None,
        state_diff: StateDiff | None = None,
        control_bounds: tuple[ArrayLike, ArrayLike] | None = None,
    ) -> None:
        U_arr = np.array(U_ref, dtype=np.float64)
        if U_arr.ndim != 2:
            raise ValueError(f"U_ref must have shape [T, nu], got {U_arr.shape}")
        T, nu = U_arr.shape
        X_arr = np.array(X_ref, dtype=np.float64)
        if X_arr.ndim != 2 or X_arr.shape[0] not in (T, T + 1):
            raise ValueError(f"X_ref must have shape [T+1, nx] (or [T, nx]) with T={T}, got {X_arr.shape}")
        K_arr = np.array(K, dtype=np.float64)
        if K_arr.ndim != 3 or K_arr.shape[:2] != (T, nu):
            raise ValueError(f"K must have shape [T={T}, nu={nu}, ndx], got {K_arr.shape}")
        ndx = K_arr.shape[2]
        if state_diff is None and X_arr.shape[1] != ndx:
            raise ValueError(
                f"with the default subtraction X_ref's state size ({X_arr.shape[1]}) must equal K's "
                f"ndx ({ndx}); pass state_diff for manifold states"
            )
        k_arr = np.zeros((T, nu)) if k is None else np.array(k, dtype=np.float64)
        if k_arr.shape != (T, nu):
            raise ValueError(f"k must have shape [T={T}, nu={nu}], got {k_arr.shape}")
        chol_arr = np.zeros((T, nu, nu)) if chol is None else np.array(chol, dtype=np.float64)
        if chol_arr.shape != (T, nu, nu):
            raise ValueError(f"chol must have shape [T={T}, nu={nu}, nu={nu}], got {chol_arr.shape}")
        for name, arr in (("X_ref", X_arr), ("U_ref", U_arr), ("K", K_arr), ("k", k_arr), ("chol", chol_arr)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} has non-finite entries")
        # Only the lower triangle is a Cholesky factor; dropping the rest makes ``chol @ chol.T == cov``.
        chol_arr = np.tril(chol_arr)
        bounds: tuple[Array, Array] | None = None
        if control_bounds is not None:
            lo = np.broadcast_to(np.asarray(control_bounds[0], dtype=np.float64), (nu,)).copy()
            hi = np.broadcast_to(np.asarray(control_bounds[1], dtype=np.float64), (nu,)).copy()
            if np.any(lo > hi):
                raise ValueError(f"control_bounds need lower <= upper, got {lo} and {hi}")
            bounds = (lo, hi)
        self._X_ref, self._U_ref, self._K, self._k, self._chol = X_arr, U_arr, K_arr, k_arr, chol_arr
        self._state_diff: StateDiff = _subtract if state_diff is None else state_diff
        self._bounds = bounds
        self._T, self._nu, self._ndx = T, nu, ndx
        self._chol_inv: Array | None = None

    @classmethod
    def from_covariance(
        cls,
        X_ref: ArrayLike,
        U_ref: ArrayLike,
        K: ArrayLike,
        k: ArrayLike | None,
        cov: ArrayLike,
        state_diff: StateDiff | None = None,
        control_bounds: tuple[ArrayLike, ArrayLike] | None = None,
    ) -> LinearGaussianController:
        """Build a controller from action covariances instead of their Cholesky factors.

        :param X_ref: reference states ``[T + 1, nx]``.
        :param U_ref: reference controls ``[T, nu]``.
        :param K: feedback gains ``[T, nu, ndx]``.
        :param k: feedforward offsets ``[T, nu]`` or ``None``.
        :param cov: positive-definite action covariances ``[T, nu, nu]`` (symmetrized first).
        :param state_diff: see the class docstring.
        :param control_bounds: see the class docstring.
        :return: the controller.
        :raises ValueError: if a covariance is not positive definite.
        """
        cov_arr = np.asarray(cov, dtype=np.float64)
        try:
            chol = np.linalg.cholesky(0.5 * (cov_arr + np.swapaxes(cov_arr, -1, -2)))
        except np.linalg.LinAlgError as err:
            raise ValueError("cov must be positive definite at every step") from err
        return cls(X_ref, U_ref, K, k, chol, state_diff=state_diff, control_bounds=control_bounds)

    def scaled(self, factor: float) -> LinearGaussianController:
        """The same controller with its action covariance multiplied by ``factor``.

        The Cholesky factors are multiplied by ``sqrt(factor)``. For a soft-optimal controller
        (``cov = temperature * Q_uu^{-1}``) this is the controller of ``factor`` times the temperature, without
        another backward pass.

        :param factor: the (non-negative, finite) covariance multiplier.
        :return: the new controller (same reference, gains, state difference and bounds).
        :raises ValueError: if ``factor`` is negative or not finite.
        """
        if not (factor >= 0.0 and math.isfinite(factor)):
            raise ValueError(f"factor must be non-negative and finite, got {factor}")
        return LinearGaussianController(
            self._X_ref, self._U_ref, self._K, self._k, self._chol * math.sqrt(factor), self._state_diff, self._bounds
        )

    def recentered(self, X_ref: ArrayLike, U_ref: ArrayLike) -> LinearGaussianController:
        """The controller around a new nominal ``(X_ref, U_ref)`` with ``k = 0``; gains and covariance are kept.

        Meant for a noise-free rollout of this controller (states and applied actions): along it the new
        mean action ``U_ref[t] + K[t] (x_t ⊖ X_ref[t]) = U_ref[t]`` is the action the old controller applied,
        so the feedforward ``k`` is absorbed into the nominal and the rollout becomes the reference.

        :param X_ref: the new reference states ``[T + 1, nx]``.
        :param U_ref: the new reference controls ``[T, nu]``.
        :return: the recentred controller (same state difference and bounds).
        :raises ValueError: on shapes that do not match the gains.
        """
        return LinearGaussianController(X_ref, U_ref, self._K, None, self._chol, self._state_diff, self._bounds)

    # ------------------------------------------------------------------ properties
    @property
    def horizon(self) -> int:
        """Number of steps ``T``."""
        return self._T

    @property
    def nu(self) -> int:
        """Number of controls."""
        return self._nu

    @property
    def ndx(self) -> int:
        """Size of the tangent space the gains act on."""
        return self._ndx

    @property
    def X_ref(self) -> Array:
        """Reference states ``[T + 1, nx]`` (or ``[T, nx]`` if built so)."""
        return self._X_ref

    @property
    def U_ref(self) -> Array:
        """Reference controls ``[T, nu]``."""
        return self._U_ref

    @property
    def K(self) -> Array:
        """Feedback gains ``[T, nu, ndx]``."""
        return self._K

    @property
    def k(self) -> Array:
        """Feedforward offsets ``[T, nu]``."""
        return self._k

    @property
    def chol(self) -> Array:
        """Lower Cholesky factors of the action covariances ``[T, nu, nu]``."""
        return self._chol

    @property
    def cov(self) -> Array:
        """Action covariances ``chol @ chol^T``, ``[T, nu, nu]``."""
        return self._chol @ np.swapaxes(self._chol, 1, 2)

    @property
    def control_bounds(self) -> tuple[Array, Array] | None:
        """The limits :meth:`act` clips to, or ``None``."""
        return self._bounds

    @property
    def state_diff(self) -> StateDiff:
        """The ``x ⊖ x_ref`` function used for deviations."""
        return self._state_diff

    # ------------------------------------------------------------------ acting
    def _deviation(self, x_ref: Array, x: Array) -> Array:
        dx = np.asarray(self._state_diff(np.broadcast_to(x_ref, x.shape), x), dtype=np.float64)
        if dx.shape != x.shape[:-1] + (self._ndx,):
            raise ValueError(f"state_diff returned shape {dx.shape}, expected {x.shape[:-1] + (self._ndx,)}")
        return dx

    def _check_state(self, x: ArrayLike) -> Array:
        xa = np.asarray(x, dtype=np.float64)
        if xa.ndim < 1 or xa.shape[-1] != self._X_ref.shape[1]:
            raise ValueError(f"expected states [..., nx={self._X_ref.shape[1]}], got shape {xa.shape}")
        return xa

    def _check_t(self, t: int) -> None:
        if not 0 <= t < self._T:
            raise ValueError(f"time step {t} outside the controller's horizon {self._T}")

    def mean(self, t: int, x: ArrayLike) -> Array:
        """Mean action at step ``t``, batched (not clipped).

        :param t: time step.
        :param x: states ``[..., nx]``.
        :return: ``U_ref[t] + k[t] + K[t] (x ⊖ X_ref[t])``, ``[..., nu]``.
        :raises ValueError: on a wrong state size or ``t`` out of range.
        """
        self._check_t(t)
        xa = self._check_state(x)
        dx = self._deviation(self._X_ref[t], xa)
        return self._U_ref[t] + self._k[t] + dx @ self._K[t].T

    def act(self, t: int, x: Array, noise: Array | None = None) -> Array:
        """Action at step ``t``: the mean plus ``chol[t] @ noise``, clipped to :attr:`control_bounds`.

        :param t: time step.
        :param x: states ``[..., nx]``.
        :param noise: standard-normal noise ``[..., nu]`` (broadcast against ``x``'s batch), or ``None``.
        :return: actions ``[..., nu]``.
        :raises ValueError: on wrong shapes or ``t`` out of range.
        """
        u = self.mean(t, x)
        if noise is not None:
            noise_arr = np.asarray(noise, dtype=np.float64)
            if noise_arr.ndim < 1 or noise_arr.shape[-1] != self._nu:
                raise ValueError(f"noise must have shape [..., nu={self._nu}], got {noise_arr.shape}")
            u = u + noise_arr @ self._chol[t].T
        if self._bounds is not None:
            u = np.clip(u, self._bounds[0], self._bounds[1])
        return u

    def sample(self, t: int, x: ArrayLike, rng: np.random.Generator) -> Array:
        """Sample actions at step ``t`` (clipped like :meth:`act`).

        :param t: time step.
        :param x: states ``[..., nx]``.
        :param rng: random generator.
        :return: actions ``[..., nu]``.
        """
        xa = self._check_state(x)
        return self.act(t, xa, rng.standard_normal(xa.shape[:-1] + (self._nu,)))

    def sample_noise(self, rng: np.random.Generator, batch_shape: tuple[int, ...] = ()) -> Array:
        """Standard-normal noise for a whole rollout, to pass to ``dynamics.rollout_feedback``.

        :param rng: random generator.
        :param batch_shape: leading batch dims (e.g. ``(n_samples,)``).
        :return: noise ``[*batch_shape, T, nu]``.
        """
        return rng.standard_normal(tuple(batch_shape) + (self._T, self._nu))

    # ------------------------------------------------------------------ densities
    def _inverse_chol(self) -> Array:
        if self._chol_inv is None:
            diag = np.diagonal(self._chol, axis1=1, axis2=2)
            if np.any(diag <= 0.0):
                raise ValueError("the controller's covariance is singular (deterministic controller)")
            chol_inv = np.asarray(np.linalg.inv(self._chol), dtype=np.float64)
            self._chol_inv = chol_inv
            return chol_inv
        return self._chol_inv

    def _gauss_log_prob(self, diff: Array, t_index: slice) -> Array:
        """``log N(diff; 0, cov[t])`` with ``diff[..., n_t, nu]`` aligned with ``t_index``."""
        L_inv = self._inverse_chol()[t_index]
        z = np.einsum("tij,...tj->...ti", L_inv, diff)
        log_det = np.sum(np.log(np.diagonal(self._chol[t_index], axis1=-2, axis2=-1)), axis=-1)
        return -0.5 * np.sum(z * z, axis=-1) - log_det - 0.5 * self._nu * math.log(2.0 * math.pi)

    def log_prob(self, t: int, x: ArrayLike, u: ArrayLike) -> Array:
        """Log-density of actions ``u`` at states ``x`` and step ``t`` (unclipped Gaussian), batched.

        :param t: time step.
        :param x: states ``[..., nx]``.
        :param u: actions ``[..., nu]``.
        :return: log-densities ``[...]``.
        :raises ValueError: if the covariance is singular or shapes are wrong.
        """
        ua = np.asarray(u, dtype=np.float64)
        if ua.ndim < 1 or ua.shape[-1] != self._nu:
            raise ValueError(f"u must have shape [..., nu={self._nu}], got {ua.shape}")
        diff = ua - self.mean(t, x)
        return self._gauss_log_prob(diff[..., None, :], slice(t, t + 1))[..., 0]

    def trajectory_mean(self, X: ArrayLike, steps: int | None = None) -> Array:
        """Mean actions along whole trajectories, vectorized over time (not clipped).

        :param X: states ``[..., T + 1, nx]`` or ``[..., T, nx]``; with ``steps``, ``[..., L, nx]`` with
            ``L >= steps``.
        :param steps: how many leading steps to evaluate (default: the horizon ``T``), e.g. the part of a
            rollout that stays where the controller's feedback is meaningful.
        :return: mean actions ``U_ref[t] + k[t] + K[t] (x_t ⊖ X_ref[t])``, ``[..., steps, nu]``.
        :raises ValueError: on wrong shapes or ``steps`` outside ``1 .. T``.
        """
        Xa = self._check_state(X)
        if steps is None:
            n = self._T
            if Xa.ndim < 2 or Xa.shape[-2] not in (self._T, self._T + 1):
                raise ValueError(f"X must have shape [..., T+1 or T, nx] with T={self._T}, got {Xa.shape}")
        else:
            n = int(steps)
            if not 1 <= n <= self._T:
                raise ValueError(f"steps must be in [1, T={self._T}], got {steps}")
            if Xa.ndim < 2 or Xa.shape[-2] < n:
                raise ValueError(f"X must have shape [..., >= {n}, nx] for steps={n}, got {Xa.shape}")
        dx = self._deviation(self._X_ref[:n], Xa[..., :n, :])
        return self._U_ref[:n] + self._k[:n] + np.einsum("tij,...tj->...ti", self._K[:n], dx)

    def trajectory_unclipped_actions(self, X: ArrayLike, noise: ArrayLike) -> Array:
        """The Gaussian draws behind a rollout, before :meth:`act` clipped them: ``mean + chol[t] @ noise[t]``.

        Densities of sampled trajectories (importance weights) must be evaluated at these draws: at a clipped
        action the Gaussian density is that of the bound, not of the point mass the clipping put there.

        :param X: the rollout's states ``[..., T + 1, nx]`` (or ``[..., T, nx]``).
        :param noise: the standard-normal noise it was driven with ``[..., T, nu]``.
        :return: actions ``[..., T, nu]``; where no clipping happened they equal the applied ones.
        :raises ValueError: on wrong shapes.
        """
        noise_arr = np.asarray(noise, dtype=np.float64)
        if noise_arr.ndim < 2 or noise_arr.shape[-2:] != (self._T, self._nu):
            raise ValueError(f"noise must have shape [..., T={self._T}, nu={self._nu}], got {noise_arr.shape}")
        return self.trajectory_mean(X) + np.einsum("tij,...tj->...ti", self._chol, noise_arr)

    def trajectory_log_prob(self, X: ArrayLike, U: ArrayLike) -> Array:
        """Per-step action log-densities along whole trajectories (unclipped Gaussian).

        :param X: states ``[..., T + 1, nx]`` or ``[..., T, nx]``.
        :param U: actions ``[..., T, nu]``.
        :return: ``log q(u_t | x_t)``, ``[..., T]``.
        :raises ValueError: if the covariance is singular or shapes are wrong.
        """
        Ua = np.asarray(U, dtype=np.float64)
        if Ua.ndim < 2 or Ua.shape[-2:] != (self._T, self._nu):
            raise ValueError(f"U must have shape [..., T={self._T}, nu={self._nu}], got {Ua.shape}")
        return self._gauss_log_prob(Ua - self.trajectory_mean(X), slice(None))

    # ------------------------------------------------------------------ marginals
    def marginals(
        self,
        A: ArrayLike,
        B: ArrayLike,
        x0_mean_dx: ArrayLike,
        x0_cov: ArrayLike,
        dynamics_cov: ArrayLike | None = None,
    ) -> TrajectoryMarginals:
        """Propagate Gaussian state/action marginals through linearized dynamics (thesis §5.3.2).

        In deviation coordinates around the reference, with ``S = Sigma_t`` and ``C = cov[t]``::

            mu_{t+1}    = [A B] [mu_t; k + K mu_t]
            Sigma_{t+1} = [A B] [[S, S K^T], [K S, C + K S K^T]] [A B]^T + F_t

        This is exact for linear(-ized) dynamics about a dynamically consistent reference
        (``X_ref[t+1] = f(X_ref[t], U_ref[t])``); the control clipping of :meth:`act` is ignored.

        :param A: state Jacobians ``[T, ndx, ndx]`` along the reference.
        :param B: control Jacobians ``[T, ndx, nu]``.
        :param x0_mean_dx: mean initial deviation ``[ndx]`` (``x_0 ⊖ X_ref[0]``).
        :param x0_cov: initial deviation covariance ``[ndx, ndx]``.
        :param dynamics_cov: dynamics noise covariance ``F`` as ``[ndx, ndx]`` or ``[T, ndx, ndx]``;
            ``None`` means deterministic dynamics.
        :return: the marginals of all ``T + 1`` states and ``T`` actions.
        :raises ValueError: on inconsistent shapes.
        """
        T, nu, ndx = self._T, self._nu, self._ndx
        A_arr = np.asarray(A, dtype=np.float64)
        B_arr = np.asarray(B, dtype=np.float64)
        if A_arr.shape != (T, ndx, ndx):
            raise ValueError(f"A must have shape [T={T}, ndx={ndx}, ndx={ndx}], got {A_arr.shape}")
        if B_arr.shape != (T, ndx, nu):
            raise ValueError(f"B must have shape [T={T}, ndx={ndx}, nu={nu}], got {B_arr.shape}")
        mu = np.asarray(x0_mean_dx, dtype=np.float64)
        S = np.asarray(x0_cov, dtype=np.float64)
        if mu.shape != (ndx,) or S.shape != (ndx, ndx):
            raise ValueError(f"x0_mean_dx must be [ndx={ndx}] and x0_cov [ndx, ndx], got {mu.shape} and {S.shape}")
        if dynamics_cov is None:
            F = np.zeros((T, ndx, ndx))
        else:
            F_arr = np.asarray(dynamics_cov, dtype=np.float64)
            if F_arr.shape not in ((ndx, ndx), (T, ndx, ndx)):
                raise ValueError(f"dynamics_cov must be [ndx, ndx] or [T, ndx, ndx], got {F_arr.shape}")
            F = np.broadcast_to(F_arr, (T, ndx, ndx))
        C = self.cov
        dx_mean = np.empty((T + 1, ndx))
        dx_cov = np.empty((T + 1, ndx, ndx))
        du_mean = np.empty((T, nu))
        du_cov = np.empty((T, nu, nu))
        dxdu_cov = np.empty((T, ndx, nu))
        dx_mean[0], dx_cov[0] = mu, S
        for t in range(T):
            K, At, Bt = self._K[t], A_arr[t], B_arr[t]
            mu_u = self._k[t] + K @ mu
            S_xu = S @ K.T
            S_uu = C[t] + K @ S_xu
            du_mean[t], du_cov[t], dxdu_cov[t] = mu_u, S_uu, S_xu
            mu = At @ mu + Bt @ mu_u
            AS_xuB = At @ S_xu @ Bt.T
            S = At @ S @ At.T + AS_xuB + AS_xuB.T + Bt @ S_uu @ Bt.T + F[t]
            # Symmetrize so round-off does not accumulate an antisymmetric part over long horizons.
            S = 0.5 * (S + S.T)
            dx_mean[t + 1], dx_cov[t + 1] = mu, S
        return TrajectoryMarginals(dx_mean, dx_cov, du_mean, du_cov, dxdu_cov)

    # ------------------------------------------------------------------ persistence
    def to_arrays(self) -> dict[str, Array]:
        """The controller as plain arrays (e.g. for ``np.savez``); the ``state_diff`` is not stored.

        :return: ``X_ref, U_ref, K, k, chol`` and, if set, ``control_lower, control_upper``.
        """
        out = {
            "X_ref": self._X_ref.copy(),
            "U_ref": self._U_ref.copy(),
            "K": self._K.copy(),
            "k": self._k.copy(),
            "chol": self._chol.copy(),
        }
        if self._bounds is not None:
            out["control_lower"] = self._bounds[0].copy()
            out["control_upper"] = self._bounds[1].copy()
        return out

    @classmethod
    def from_arrays(
        cls, arrays: Mapping[str, ArrayLike], state_diff: StateDiff | None = None
    ) -> LinearGaussianController:
        """Rebuild a controller saved with :meth:`to_arrays` (also accepts an ``np.load`` archive).

        :param arrays: the arrays, keyed as :meth:`to_arrays` writes them.
        :param state_diff: the deviation function (not stored); ``None`` means subtraction.
        :return: the controller.
        :raises KeyError: if a required array is missing.
        """
        missing = [name for name in ("X_ref", "U_ref", "K", "k", "chol") if name not in arrays]
        if missing:
            raise KeyError(f"controller arrays are missing {missing}")
        bounds = None
        if "control_lower" in arrays and "control_upper" in arrays:
            bounds = (arrays["control_lower"], arrays["control_upper"])
        return cls(
            arrays["X_ref"],
            arrays["U_ref"],
            arrays["K"],
            arrays["k"],
            arrays["chol"],
            state_diff=state_diff,
            control_bounds=bounds,
        )

    def __repr__(self) -> str:
        return f"LinearGaussianController(T={self._T}, nu={self._nu}, ndx={self._ndx})"
