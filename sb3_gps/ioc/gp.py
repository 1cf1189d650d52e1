"""Local IOC with a Gaussian-process cost (thesis §4.5).

The cost is the posterior mean of a GP over cost features plus a linear part::

    l(x_t, u_t) = k_t alpha + w^T f_l(x_t, u_t),          alpha = K^{-1} y,

where ``k_t[i] = k(f(x_t, u_t), f^i)`` is the covariance between the step's feature vector and inducing
point ``f^i`` under the ARD kernel with input noise ``s2`` (``1_{i != j}``: the noise applies between
distinct points, so also between a step and any inducing point)::

    k(f^i, f^j) = beta exp(-1/2 sum_k lambda_k [(f^i_k - f^j_k)^2 + 1_{i != j} s2]).

The inducing points are feature vectors of demo steps (at most ``max_inducing``, evenly spaced in time or
spread over the inputs by farthest-point sampling: :func:`select_inducing`), and ``y`` (the GP outputs
there), ``lambda``, ``beta`` and ``w`` (which includes the dummy regularizer of §4.4, driven to zero by the
augmented Lagrangian) are learned jointly by maximizing the local IOC log-likelihood (eq. 4.4) plus the GP
log-prior::

    log p(y, lambda, beta | F) = -1/2 y^T K^{-1} y / sigma_y^2 - 1/2 log|K| - 1/2 tr(K^{-2}) - sum_k log(lambda_k + 1).

``sigma_y`` (``output_scale``, default 1 as in the thesis) is the GP outputs' prior scale in cost units. The
hyperprior terms hold ``beta`` near 1, so with ``sigma_y = 1`` the prior keeps ``|y|`` of order 1: right for
costs of order 1, but a linear part whose weights are in the hundreds (the driving costs) then leaves the GP
term no room. Setting ``sigma_y`` to the linear cost's own scale makes the prior invariant to the cost units.

``lambda`` and ``beta`` are optimized through their logarithms (they must stay positive). Note that
``beta`` cancels in the cost (``k_t`` and ``K`` both scale with it) and only acts through the prior.

Gradients are exact: the IOC part by the reverse sweep of :func:`~sb3_gps.ioc.likelihood.laplace_vjp`,
chained through the cost's feature-space gradient ``g_t = d c / d f`` and Hessian ``H_t = d^2 c / d f^2``
(``l_x = f_x^T g``, ``l_xx = f_x^T H f_x + sum_k g_k f_xx,k``, likewise for ``u`` and ``ux``), then
through ``alpha = K^{-1} y`` to ``y`` and the kernel parameters.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import cho_factor, cho_solve

from sb3_gps.costs.base import Array, BaseCost, CostDerivatives, check_trajectory
from sb3_gps.dynamics.base import Dynamics
from sb3_gps.ioc.features import Feature, FeatureBatch, evaluate_features, feature_labels, stack_features
from sb3_gps.ioc.likelihood import CostExpansion, DemoBatch, laplace_pass, laplace_vjp, prepare_demos


def _kernel_to(P: Array, F: Array, lam: Array, beta: float, noise: float | Array) -> tuple[Array, Array]:
    """Covariances between points and inducing points (always "distinct", so the noise applies).

    :param P: points ``[..., m]``.
    :param F: inducing points ``[n, m]``.
    :param lam: ARD weights ``[m]``.
    :param beta: kernel scale.
    :param noise: input noise ``s2``, one value or one per feature ``[m]``.
    :return: ``k[..., n]`` and the differences ``P - F``, ``[..., n, m]``.
    """
    diff = P[..., None, :] - F
    return beta * np.exp(-0.5 * np.sum(lam * (diff**2 + noise), axis=-1)), diff


def _kernel_values_to(P: Array, F: Array, lam: Array, beta: float, noise: float | Array) -> Array:
    """The covariances of :func:`_kernel_to` without the differences, by one matrix product.

    Expanding ``sum_k lam_k (p_k - f_k)^2 = p.lam p - 2 (lam p).f + f.lam f`` replaces the ``[..., n, m]``
    differences by a GEMM: value iteration scores millions of (state, action) pairs (about 25x faster
    on the arm's grid, and no memory blow-up).

    :param P: points ``[..., m]``.
    :param F: inducing points ``[n, m]``.
    :param lam: ARD weights ``[m]``.
    :param beta: kernel scale.
    :param noise: input noise ``s2``, one value or one per feature ``[m]``.
    :return: ``k[..., n]``.
    """
    sq = (P**2) @ lam
    d2 = sq[..., None] - 2.0 * ((P * lam) @ F.T) + ((F**2) @ lam)
    # Rounding can push tiny squared distances below zero.
    np.maximum(d2, 0.0, out=d2)
    return beta * np.exp(-0.5 * (d2 + np.sum(lam * noise)))


def _sandwich(F: Array, H: Array, G: Array) -> Array:
    """``F^T H G`` over leading dims: ``F[..., m, a], H[..., m, m], G[..., m, b] -> [..., a, b]``."""
    return np.swapaxes(F, -1, -2) @ H @ G


def _feature_space_derivatives(kalpha: Array, diff: Array, lam: Array) -> tuple[Array, Array]:
    """Gradient and Hessian of ``c(f) = sum_i alpha_i k_i(f)`` w.r.t. the feature vector.

    :param kalpha: ``alpha_i k_i(f)`` ``[..., n]``.
    :param diff: ``f - F_i`` ``[..., n, m]``.
    :param lam: ARD weights ``[m]``.
    :return: ``g[..., m]`` and ``H[..., m, m]``.
    """
    D = diff * lam  # d/df of the exponent's negative
    # Matrix products rather than einsum: these run for every step of every demo in each likelihood
    # evaluation, and numpy's multi-operand einsum does not use BLAS.
    g = -(kalpha[..., None, :] @ D)[..., 0, :]
    H = np.swapaxes(D * kalpha[..., None], -1, -2) @ D - np.sum(kalpha, axis=-1)[..., None, None] * np.diag(lam)
    return g, H


INDUCING_SELECTIONS = ("even", "farthest")
"""The ways :func:`select_inducing` chooses inducing points among the demo steps."""
DEFAULT_INDUCING_SELECTION = "even"
"""The default of every ``inducing_selection`` parameter (:func:`select_inducing`)."""


def select_inducing(points: ArrayLike, count: int, selection: str = DEFAULT_INDUCING_SELECTION) -> NDArray[np.intp]:
    """Indices of at most ``count`` inducing points among the demo steps' GP inputs (thesis §4.5: points on the paths).

    ``"even"`` takes every ``len / count``-th step in order. On a task where the informative states are rare
    (the few steps next to another car, among many of free driving), that leaves them almost without inducing
    points. ``"farthest"`` is greedy farthest-point sampling in the inputs standardized per dimension: it starts
    at the step nearest the inputs' mean and repeatedly adds the step farthest from every point chosen so far,
    so the points cover the region the demos visit whatever fraction of the time they spend in each part.

    :param points: GP inputs of all demo steps ``[N, m]``.
    :param count: at most this many (positive).
    :param selection: one of :data:`INDUCING_SELECTIONS`.
    :return: sorted, distinct indices into ``points``.
    :raises ValueError: on an unknown selection, a non-positive count, or non-finite points.
    """
    P = np.asarray(points, dtype=np.float64)
    if selection not in INDUCING_SELECTIONS:
        raise ValueError(f"unknown inducing_selection {selection!r}; available: {', '.join(INDUCING_SELECTIONS)}")
    if count < 1 or P.ndim != 2 or P.shape[0] < 1 or not np.all(np.isfinite(P)):
        raise ValueError(f"need a positive count and finite points [N >= 1, m], got {count} and shape {P.shape}")
    N = P.shape[0]
    if selection == "even" or count >= N:
        return np.unique(np.round(np.linspace(0, N - 1, min(count, N))).astype(np.intp))
    std = P.std(axis=0)
    Z = (P - P.mean(axis=0)) / np.where(std > 1e-12, std, 1.0)
    chosen = [int(np.argmin(np.einsum("ij,ij->i", Z, Z)))]
    nearest = np.einsum("ij,ij->i", Z - Z[chosen[0]], Z - Z[chosen[0]])
    for _ in range(count - 1):
        k = int(np.argmax(nearest))
        if nearest[k] <= 0.0:  # every remaining step duplicates a chosen one
            break
        chosen.append(k)
        d = Z - Z[k]
        nearest = np.minimum(nearest, np.einsum("ij,ij->i", d, d))
    return np.array(sorted(chosen), dtype=np.intp)


# ---------------------------------------------------------------------------------------------- the cost
class GPCost(BaseCost):
    """The learned GP cost ``l = k(f(x, u), F) alpha + w^T f_l(x, u)`` (see the module docstring).

    :param gp_features: the feature blocks whose stacked values are the GP inputs (``m`` in total).
    :param inducing: inducing feature points ``[n, m]``.
    :param alpha: ``K^{-1} y`` ``[n]``.
    :param lam: ARD weights ``[m]`` (positive).
    :param beta: kernel scale (positive).
    :param noise: input noise ``s2`` (non-negative): one value, or one per GP input ``[m]``.
    :param linear_features: extra linearly weighted feature blocks (may be empty).
    :param weights: their weights.
    :raises ValueError: on inconsistent shapes or invalid parameters.
    """

    def __init__(
        self,
        gp_features: Sequence[Feature],
        inducing: ArrayLike,
        alpha: ArrayLike,
        lam: ArrayLike,
        beta: float,
        noise: float | ArrayLike,
        linear_features: Sequence[Feature] = (),
        weights: ArrayLike = (),
    ) -> None:
        self._gp_features = tuple(gp_features)
        self._linear = tuple(linear_features)
        if not self._gp_features:
            raise ValueError("GPCost needs at least one GP feature")
        m = sum(int(f.size) for f in self._gp_features)
        F = np.asarray(inducing, dtype=np.float64)
        a = np.asarray(alpha, dtype=np.float64)
        la = np.asarray(lam, dtype=np.float64)
        w = np.asarray(weights, dtype=np.float64)
        s2 = np.asarray(noise, dtype=np.float64)
        if F.ndim != 2 or F.shape[1] != m or F.shape[0] < 1:
            raise ValueError(f"inducing must have shape [n >= 1, m={m}], got {F.shape}")
        if a.shape != (F.shape[0],):
            raise ValueError(f"alpha must have shape [n={F.shape[0]}], got {a.shape}")
        if la.shape != (m,) or np.any(la <= 0.0) or beta <= 0.0 or s2.shape not in ((), (m,)) or np.any(s2 < 0.0):
            raise ValueError(
                f"need lam[{m}] > 0, beta > 0, noise >= 0 (one value or {m}); got lam={la}, beta={beta}, noise={s2}"
            )
        k_lin = sum(int(f.size) for f in self._linear)
        if w.shape != (k_lin,):
            raise ValueError(f"need one weight per linear scalar feature ({k_lin}), got shape {w.shape}")
        for name, arr in (("inducing", F), ("alpha", a), ("lam", la), ("noise", s2), ("weights", w)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} has non-finite entries")
        self._F, self._alpha, self._lam = F, a, la
        self._beta = float(beta)
        self._noise: float | Array = float(s2) if s2.ndim == 0 else s2
        self._w = w
        self._splits = np.cumsum([int(f.size) for f in self._linear])[:-1] if self._linear else np.array([], int)

    @property
    def inducing(self) -> Array:
        """Inducing feature points ``[n, m]``."""
        return self._F.copy()

    @property
    def alpha(self) -> Array:
        """``K^{-1} y`` ``[n]``."""
        return self._alpha.copy()

    @property
    def lam(self) -> Array:
        """ARD weights ``[m]``."""
        return self._lam.copy()

    @property
    def beta(self) -> float:
        """Kernel scale."""
        return self._beta

    @property
    def noise(self) -> float | Array:
        """Input noise ``s2``: one value, or one per GP input."""
        return self._noise if isinstance(self._noise, float) else self._noise.copy()

    @property
    def weights(self) -> Array:
        """Weights of the linear features."""
        return self._w.copy()

    @property
    def labels(self) -> tuple[str, ...]:
        """Labels of the linear features."""
        return feature_labels(self._linear)

    def _gp_values(self, X: Array, U: Array) -> Array:
        return np.concatenate([np.asarray(f.value(X, U), dtype=np.float64) for f in self._gp_features], axis=-1)

    def value(self, X: Array, U: Array) -> Array:
        """Per-step costs, batched: ``[..., T + 1]``.

        :param X: states ``[..., T + 1, nx]``.
        :param U: controls ``[..., T, nu]``.
        :return: per-step costs ``[..., T + 1]``.
        """
        k = _kernel_values_to(self._gp_values(X, U), self._F, self._lam, self._beta, self._noise)
        total = k @ self._alpha
        for feat, w in zip(self._linear, np.split(self._w, self._splits), strict=True):
            total = total + np.asarray(feat.value(X, U), dtype=np.float64) @ w
        return total

    def evaluate(self, X: Array, U: Array) -> CostDerivatives:
        """Values and exact derivatives (chain rule through the feature derivatives).

        :param X: states ``[T + 1, nx]``.
        :param U: controls ``[T, nu]``.
        :return: the cost derivatives.
        """
        Xa, Ua = check_trajectory(X, U, batched=False)
        T = Ua.shape[0]
        G = evaluate_features(self._gp_features, Xa, Ua)
        k, diff = _kernel_to(G.f, self._F, self._lam, self._beta, self._noise)
        g, H = _feature_space_derivatives(k * self._alpha, diff, self._lam)
        d = CostDerivatives(
            l=k @ self._alpha,
            lx=np.einsum("tkd,tk->td", G.fx, g),
            lu=np.einsum("tkd,tk->td", G.fu, g[:T]),
            lxx=np.einsum("tka,tkl,tlb->tab", G.fx, H, G.fx) + np.einsum("tk,tkab->tab", g, G.fxx),
            luu=np.einsum("tka,tkl,tlb->tab", G.fu, H[:T], G.fu) + np.einsum("tk,tkab->tab", g[:T], G.fuu),
            lux=np.einsum("tka,tkl,tlb->tab", G.fu, H[:T], G.fx[:T]) + np.einsum("tk,tkab->tab", g[:T], G.fux),
        )
        if self._linear:
            ndx = G.fx.shape[-1]
            L = evaluate_features(self._linear, Xa, Ua, ndx, Ua.shape[1])
            w = self._w
            d = d + CostDerivatives(
                l=L.f @ w,
                lx=np.einsum("tkd,k->td", L.fx, w),
                lu=np.einsum("tkd,k->td", L.fu, w),
                lxx=np.einsum("tkij,k->tij", L.fxx, w),
                luu=np.einsum("tkij,k->tij", L.fuu, w),
                lux=np.einsum("tkij,k->tij", L.fux, w),
            )
        return d

    def __repr__(self) -> str:
        return (
            f"GPCost(inducing={self._F.shape[0]}, m={self._F.shape[1]}, lam={np.round(self._lam, 4).tolist()}, "
            f"beta={self._beta:.4g}, linear={len(self._w)})"
        )


# ---------------------------------------------------------------------------------------------- objective
@dataclass
class GPParams:
    """The GP cost's learned parameters (:meth:`GPLikelihood.unpack`).

    :param y: GP outputs at the inducing points ``[n]``.
    :param lam: ARD weights ``[m]``.
    :param beta: kernel scale.
    :param weights: linear weights (the regularizer's last) ``[K]``.
    """

    y: Array
    lam: Array
    beta: float
    weights: Array


@dataclass
class _GPBatch:
    """GP-feature derivatives along one demo batch (feature axis after time) plus the linear features."""

    batch: DemoBatch
    f: Array  # [N, T + 1, m]
    fx: Array  # [N, T + 1, m, ndx]
    fu: Array  # [N, T, m, nu]
    fxx: Array  # [N, T + 1, m, ndx, ndx]
    fuu: Array  # [N, T, m, nu, nu]
    fux: Array  # [N, T, m, nu, ndx]
    linear: FeatureBatch


class GPLikelihood:
    """IOC log-likelihood plus GP log-prior of a GP cost, with its exact gradient (see the module docstring).

    The parameter vector is ``z = [y (n), log lambda (m), log beta, w (K)]``, where ``w`` weights
    ``linear_features`` in order (put the dummy regularizer last to drive it with the augmented Lagrangian).

    :param dynamics: the system, linearized along each demo.
    :param gp_features: feature blocks whose stacked values are the GP inputs.
    :param linear_features: linearly weighted feature blocks (at least one: the regularizer).
    :param demos: ``(X[T + 1, nx], U[T, nu])`` pairs.
    :param max_inducing: at most this many inducing points, chosen among all demo steps by
        ``inducing_selection``.
    :param noise: kernel input noise ``s2``, in squared feature units (default 0.1, for features of order 1;
        much smaller values let the GP put sharp curvature exactly at the demo states and overfit).
    :param output_scale: prior scale ``sigma_y`` of the GP outputs, in cost units (positive; default 1).
    :param relative_noise: read ``noise`` in units of each GP input's variance over the inducing points, i.e.
        ``s2_k = noise var_k``, as if the inputs were standardized. The initial ``lambda_k = 1 / (m var_k)``
        then makes the noise factor ``exp(-noise / 2)`` whatever the inputs' scales. With absolute noise, one
        input that barely varies (``var_k`` ~ 1e-6, e.g. a squared heading) gets a ``lambda_k`` so large that
        ``exp(-1/2 s2 sum_k lambda_k)`` underflows: every covariance between distinct points is 0 and the GP
        term vanishes.
    :param inducing_selection: how the inducing points are chosen among the demo steps
        (:func:`select_inducing`): ``"even"`` (default) evenly in time, ``"farthest"`` by farthest-point sampling
        in the standardized GP inputs.
    :raises ValueError: on bad demos, features, or constants.
    """

    def __init__(
        self,
        dynamics: Dynamics,
        gp_features: Sequence[Feature],
        linear_features: Sequence[Feature],
        demos: Sequence[tuple[Array, Array]],
        max_inducing: int = 200,
        noise: float = 0.1,
        output_scale: float = 1.0,
        relative_noise: bool = False,
        inducing_selection: str = DEFAULT_INDUCING_SELECTION,
    ) -> None:
        gp_feats, lin_feats = list(gp_features), list(linear_features)
        if not gp_feats or not lin_feats:
            raise ValueError("GPLikelihood needs at least one GP feature and one linear feature")
        if max_inducing < 1 or noise < 0.0 or not math.isfinite(noise):
            raise ValueError(f"need max_inducing >= 1 and a finite noise >= 0, got {max_inducing}, {noise}")
        if not (math.isfinite(output_scale) and output_scale > 0.0):
            raise ValueError(f"output_scale must be a finite positive number, got {output_scale}")
        self._gp_features, self._linear = gp_feats, lin_feats
        self._inv_var_y = 1.0 / float(output_scale) ** 2
        self._batches: list[_GPBatch] = []
        for b in prepare_demos(dynamics, demos):
            ndx, nu = b.A.shape[-1], b.B.shape[-1]
            per = [evaluate_features(gp_feats, b.X[n], b.U[n], ndx, nu) for n in range(b.size)]
            self._batches.append(
                _GPBatch(
                    batch=b,
                    f=np.stack([p.f for p in per]),
                    fx=np.stack([p.fx for p in per]),
                    fu=np.stack([p.fu for p in per]),
                    fxx=np.stack([p.fxx for p in per]),
                    fuu=np.stack([p.fuu for p in per]),
                    fux=np.stack([p.fux for p in per]),
                    linear=stack_features(lin_feats, b),
                )
            )
        points = np.concatenate([gb.f.reshape(-1, gb.f.shape[-1]) for gb in self._batches])
        self._F = points[select_inducing(points, max_inducing, inducing_selection)]
        self._n, self._m = self._F.shape
        self._noise: float | Array = float(noise)
        if relative_noise:
            var = np.var(self._F, axis=0)
            self._noise = float(noise) * np.where(var > 1e-12, var, 1.0)
        self._K_lin = sum(int(f.size) for f in lin_feats)
        # Squared differences between inducing points and the mask of distinct pairs (noise applies there).
        self._Dsq = (self._F[:, None, :] - self._F[None, :, :]) ** 2
        self._offdiag = 1.0 - np.eye(self._n)
        self._steps = sum(gb.batch.size * gb.batch.horizon for gb in self._batches)

    # ------------------------------------------------------------------ layout
    @property
    def size(self) -> int:
        """Length of the parameter vector ``z``."""
        return self._n + self._m + 1 + self._K_lin

    @property
    def num_steps(self) -> int:
        """Total number of demo actions."""
        return self._steps

    @property
    def inducing(self) -> Array:
        """Inducing feature points ``[n, m]``."""
        return self._F.copy()

    def unpack(self, z: ArrayLike) -> GPParams:
        """Split a parameter vector.

        :param z: ``[y, log lambda, log beta, w]``.
        :return: the parameters.
        :raises ValueError: on a wrong length.
        """
        za = np.asarray(z, dtype=np.float64)
        if za.shape != (self.size,):
            raise ValueError(f"expected {self.size} parameters, got shape {za.shape}")
        n, m = self._n, self._m
        # A line search may probe log-parameters so large that exp overflows; the result is inf, which
        # _defined() turns into an undefined objective rather than a warning and a NaN downstream.
        with np.errstate(over="ignore"):
            return GPParams(y=za[:n], lam=np.exp(za[n : n + m]), beta=float(np.exp(za[n + m])), weights=za[n + m + 1 :])

    @staticmethod
    def _defined(p: GPParams) -> bool:
        """Whether the parameters are finite and the kernel's ARD weights and scale positive."""
        return bool(
            np.all(np.isfinite(p.y))
            and np.all(np.isfinite(p.lam))
            and np.all(p.lam > 0.0)
            and math.isfinite(p.beta)
            and p.beta > 0.0
            and np.all(np.isfinite(p.weights))
        )

    def initial_point(self, weights: ArrayLike) -> Array:
        """``y = 0``, ``lambda_k = 1 / (m var(F_k))`` (``1 / m`` for constant features), ``beta = 1`` and the
        given weights.

        The ``1 / m`` makes the initial squared distance between two typical inducing points about 2 whatever
        the number ``m`` of features, so the initial GP correlates neighbouring points. With ``1 / var`` alone
        it is about ``2 m``: on the 25 grid features of navigation the initial ``K`` is nearly diagonal, and
        L-BFGS often ended in the degenerate optimum where the sparsity prior has switched off all but one
        ``lambda_k`` and the GP part vanishes (log-likelihood 187 vs 571 from this start on one example set).

        :param weights: initial linear weights ``[K]``.
        :return: the parameter vector.
        """
        var = np.var(self._F, axis=0)
        lam = np.where(var > 1e-12, 1.0 / np.maximum(var, 1e-12), 1.0) / self._m
        return np.concatenate([np.zeros(self._n), np.log(lam), [0.0], np.asarray(weights, dtype=np.float64)])

    def cost_scale(self, z: ArrayLike) -> float:
        """The learned cost's magnitude, ``max(|w_lin|, |y|)`` without the regularizer (for the stopping test).

        :param z: parameters.
        :return: the scale.
        """
        p = self.unpack(z)
        return float(max(np.max(np.abs(p.weights[:-1]), initial=0.0), np.max(np.abs(p.y), initial=0.0)))

    # ------------------------------------------------------------------ pieces
    def _kernel(self, p: GPParams) -> Array:
        return p.beta * np.exp(-0.5 * np.einsum("ijk,k->ij", self._Dsq + self._noise * self._offdiag[..., None], p.lam))

    def cost(self, z: ArrayLike, linear_features: Sequence[Feature] | None = None) -> GPCost:
        """The GP cost for parameters ``z``.

        :param z: parameters.
        :param linear_features: the linear blocks to include with their weights; ``None`` means all but the
            last (the regularizer), i.e. the learned cost.
        :return: the cost.
        :raises ValueError: if ``K`` is not numerically positive definite.
        """
        p = self.unpack(z)
        K = self._kernel(p)
        try:
            alpha = cho_solve(cho_factor(K, lower=True), p.y)
        except np.linalg.LinAlgError as err:
            raise ValueError("the GP covariance K is not numerically positive definite") from err
        lin = self._linear[:-1] if linear_features is None else list(linear_features)
        k_lin = sum(int(f.size) for f in lin)
        return GPCost(self._gp_features, self._F, alpha, p.lam, p.beta, self._noise, lin, p.weights[:k_lin])

    def _expansion(self, gb: _GPBatch, p: GPParams, alpha: Array) -> tuple[CostExpansion, Array, Array, Array]:
        """The cost expansion along a batch, with the kernel quantities the gradient needs."""
        k, diff = _kernel_to(gb.f, self._F, p.lam, p.beta, self._noise)  # [N, T+1, n], [N, T+1, n, m]
        g, H = _feature_space_derivatives(k * alpha, diff, p.lam)
        T = gb.batch.horizon
        lb, w = gb.linear, p.weights
        exp = CostExpansion(
            lx=np.einsum("ntkd,ntk->ntd", gb.fx, g) + np.einsum("ntkd,k->ntd", lb.fx, w),
            lu=np.einsum("ntkd,ntk->ntd", gb.fu, g[:, :T]) + np.einsum("ntkd,k->ntd", lb.fu, w),
            lxx=_sandwich(gb.fx, H, gb.fx)
            + np.einsum("ntk,ntkab->ntab", g, gb.fxx)
            + np.einsum("ntkij,k->ntij", lb.fxx, w),
            luu=_sandwich(gb.fu, H[:, :T], gb.fu)
            + np.einsum("ntk,ntkab->ntab", g[:, :T], gb.fuu)
            + np.einsum("ntkij,k->ntij", lb.fuu, w),
            lux=_sandwich(gb.fu, H[:, :T], gb.fx[:, :T])
            + np.einsum("ntk,ntkab->ntab", g[:, :T], gb.fux)
            + np.einsum("ntkij,k->ntij", lb.fux, w),
        )
        return exp, k, diff, g

    # ------------------------------------------------------------------ objective
    def parts(self, z: ArrayLike) -> tuple[float, float]:
        """The IOC log-likelihood and the GP log-prior separately.

        :param z: parameters.
        :return: ``(IOC log-likelihood, GP log-prior)``; the first is ``-inf`` where some ``Q_uu`` is not
            positive definite, both are ``-inf`` where ``K`` is not.
        """
        p = self.unpack(z)
        if not self._defined(p):
            return -math.inf, -math.inf
        K = self._kernel(p)
        try:
            cho = cho_factor(K, lower=True)
        except (np.linalg.LinAlgError, ValueError):  # not PD, or not finite (ValueError from check_finite)
            return -math.inf, -math.inf
        alpha = cho_solve(cho, p.y)
        K_inv = cho_solve(cho, np.eye(self._n))
        prior = self._log_prior(p, alpha, K_inv, cho[0])
        ioc = 0.0
        for gb in self._batches:
            res = laplace_pass(gb.batch.A, gb.batch.B, self._expansion(gb, p, alpha)[0])
            if not res.positive_definite:
                return -math.inf, prior
            ioc += res.log_likelihood
        return ioc, prior

    def _log_prior(self, p: GPParams, alpha: Array, K_inv: Array, chol: Array) -> float:
        log_det = 2.0 * float(np.sum(np.log(np.abs(np.diag(chol)))))
        return float(
            -0.5 * self._inv_var_y * (p.y @ alpha)
            - 0.5 * log_det
            - 0.5 * np.sum(K_inv * K_inv)
            - np.sum(np.log1p(p.lam))
        )

    def positive_definite(self, z: ArrayLike) -> bool:
        """Whether the objective is defined (``K`` and every ``Q_uu`` positive definite).

        :param z: parameters.
        :return: ``True`` if defined.
        """
        return math.isfinite(self.parts(z)[0])

    def value(self, z: ArrayLike) -> float:
        """IOC log-likelihood plus GP log-prior (``-inf`` where undefined).

        :param z: parameters.
        :return: the objective.
        """
        ioc, prior = self.parts(z)
        return ioc + prior

    def value_and_grad(self, z: ArrayLike) -> tuple[float, Array | None]:
        """The objective and its exact gradient w.r.t. ``z``.

        :param z: parameters ``[y, log lambda, log beta, w]``.
        :return: ``(objective, gradient)``, or ``(-inf, None)`` where undefined.
        """
        p = self.unpack(z)
        n, m = self._n, self._m
        if not self._defined(p):
            return -math.inf, None
        K = self._kernel(p)
        try:
            cho = cho_factor(K, lower=True)
        except (np.linalg.LinAlgError, ValueError):  # not PD, or not finite (ValueError from check_finite)
            return -math.inf, None
        alpha = cho_solve(cho, p.y)
        K_inv = cho_solve(cho, np.eye(n))
        total = self._log_prior(p, alpha, K_inv, cho[0])
        lam = p.lam
        a = np.zeros(n)  # d(IOC) / d alpha
        g_lam = np.zeros(m)  # d(IOC) / d lambda at fixed alpha
        J = 0.0  # d(IOC) / d log(kernel scale) at fixed alpha (the GP part is linear in k)
        g_w = np.zeros(self._K_lin)
        for gb in self._batches:
            A, B = gb.batch.A, gb.batch.B
            T = gb.batch.horizon
            exp, k, diff, _ = self._expansion(gb, p, alpha)
            res = laplace_pass(A, B, exp)
            if not res.positive_definite:
                return -math.inf, None
            total += res.log_likelihood
            G = laplace_vjp(A, B, res)
            lb = gb.linear
            g_w += (
                np.einsum("ntd,ntkd->k", G.lx, lb.fx)
                + np.einsum("ntd,ntkd->k", G.lu, lb.fu)
                + np.einsum("ntij,ntkij->k", G.lxx, lb.fxx)
                + np.einsum("ntij,ntkij->k", G.luu, lb.fuu)
                + np.einsum("ntij,ntkij->k", G.lux, lb.fux)
            )
            # Adjoints of the feature-space gradient g_t [N, T+1, m] and Hessian H_t [N, T+1, m, m].
            g_bar = (
                np.einsum("ntd,ntkd->ntk", G.lx, gb.fx)
                + np.einsum("ntij,ntkij->ntk", G.lxx, gb.fxx)
                + np.pad(
                    np.einsum("ntd,ntkd->ntk", G.lu, gb.fu)
                    + np.einsum("ntij,ntkij->ntk", G.luu, gb.fuu)
                    + np.einsum("ntij,ntkij->ntk", G.lux, gb.fux),
                    ((0, 0), (0, 1), (0, 0)),
                )
            )
            H_bar = gb.fx @ G.lxx @ np.swapaxes(gb.fx, -1, -2)
            H_bar[:, :T] += gb.fu @ G.luu @ np.swapaxes(gb.fu, -1, -2) + gb.fu @ G.lux @ np.swapaxes(
                gb.fx[:, :T], -1, -2
            )
            H_bar = 0.5 * (H_bar + np.swapaxes(H_bar, -1, -2))
            D = diff * lam  # [N, T+1, n, m]
            HD = D @ H_bar  # H_bar is symmetric: HD[i] = H_bar D_i
            diag_bar = np.einsum("ntkk->ntk", H_bar)
            # e[t, i]: d(IOC) / d(alpha_i k_ti), from g = -sum_i alpha_i k_i D_i and
            # H = sum_i alpha_i k_i (D_i D_i^T - diag(lambda)).
            e = -(D @ g_bar[..., None])[..., 0] + np.sum(D * HD, axis=-1) - (diag_bar @ lam)[..., None]
            ka = k * alpha
            a += np.einsum("nti,nti->i", k, e)
            J += float(np.sum(ka * e))
            # lambda enters through k (dk/dlambda_k = -1/2 (diff_k^2 + s2) k) and through D and diag(lambda).
            kae = (ka * e).reshape(-1)
            g_lam += -0.5 * (kae @ (diff**2 + self._noise).reshape(kae.shape[0], -1))
            g_lam += ka.reshape(-1) @ (diff * (2.0 * HD - g_bar[:, :, None, :])).reshape(kae.shape[0], -1)
            g_lam -= np.einsum("nt,ntk->k", np.sum(ka, axis=-1), diag_bar)
        # alpha = K^{-1} y: d alpha = K^{-1} (dy - dK alpha).
        Ka = K_inv @ a
        g_y = Ka - self._inv_var_y * alpha  # IOC part, then the prior's -1/2 y^T K^{-1} y / sigma_y^2
        K_bar = (
            -np.outer(Ka, alpha) + 0.5 * self._inv_var_y * np.outer(alpha, alpha) - 0.5 * K_inv + K_inv @ K_inv @ K_inv
        )
        K_bar = 0.5 * (K_bar + K_bar.T)
        # dK / dlambda_k = -1/2 K (Dsq_k + s2 [i != j]); dK / dbeta = K / beta.
        g_lam += -0.5 * np.einsum("ij,ijk->k", K_bar * K, self._Dsq + self._noise * self._offdiag[..., None])
        g_lam -= 1.0 / (1.0 + lam)
        g_logbeta = J + float(np.sum(K_bar * K))
        grad = np.concatenate([g_y, g_lam * lam, [g_logbeta], g_w])
        return float(total), grad

    def __repr__(self) -> str:
        return f"GPLikelihood(inducing={self._n}, m={self._m}, linear={self._K_lin}, steps={self._steps})"
