"""The linear cost of local IOC, ``l = sum_i w_i f_i`` (thesis §4.4), and its summed log-likelihood.

:class:`LinearFeatureCost` weights feature blocks (:mod:`sb3_gps.ioc.features`) and follows the Cost
protocol. :class:`LinearLikelihood` is eq. 4.4 summed over the demos as a function of the weights, with
its exact gradient; :class:`~sb3_gps.ioc.local_ioc.LocalIOC` maximizes it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.costs.base import Array, BaseCost, CostDerivatives, check_trajectory
from sb3_gps.dynamics.base import Dynamics
from sb3_gps.ioc.features import Feature, FeatureBatch, evaluate_features, feature_labels, stack_features
from sb3_gps.ioc.likelihood import CostExpansion, laplace_pass, laplace_vjp, prepare_demos


# ---------------------------------------------------------------------------------------------- the cost
class LinearFeatureCost(BaseCost):
    """A cost linear in features, ``l(x_t, u_t) = sum_i w_i f_i(x_t, u_t)``, following the Cost protocol.

    :param features: the feature blocks; their scalar features are weighted in order.
    :param weights: one weight per scalar feature (``sum of the blocks' sizes``).
    :raises ValueError: if there are no features, the number of weights is wrong, or a weight is not finite.
    """

    def __init__(self, features: Sequence[Feature], weights: ArrayLike) -> None:
        feats = list(features)
        if not feats:
            raise ValueError("LinearFeatureCost needs at least one feature")
        for feat in feats:
            if not isinstance(feat, Feature):
                raise ValueError(f"{feat!r} does not follow the Feature protocol (size, labels, evaluate, value)")
        w = np.asarray(weights, dtype=np.float64)
        size = sum(int(f.size) for f in feats)
        if w.shape != (size,):
            raise ValueError(f"need one weight per scalar feature: {size} weights, got shape {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ValueError(f"weights must be finite, got {w}")
        self._features = tuple(feats)
        self._weights = w.copy()
        self._splits = np.cumsum([int(f.size) for f in feats])[:-1]

    @property
    def features(self) -> tuple[Feature, ...]:
        """The feature blocks."""
        return self._features

    @property
    def weights(self) -> Array:
        """The weights, one per scalar feature."""
        return self._weights.copy()

    @property
    def labels(self) -> tuple[str, ...]:
        """``"<block>:<label>"`` per weight."""
        return feature_labels(self._features)

    def evaluate(self, X: Array, U: Array) -> CostDerivatives:
        """Weighted sums of the feature values and derivatives.

        :param X: states ``[T + 1, nx]``.
        :param U: controls ``[T, nu]``.
        :return: the cost derivatives.
        :raises ValueError: on bad shapes or malformed feature output.
        """
        Xa, Ua = check_trajectory(X, U, batched=False)
        F = evaluate_features(self._features, Xa, Ua)
        w = self._weights
        return CostDerivatives(
            l=F.f @ w,
            lx=np.einsum("tkd,k->td", F.fx, w),
            lu=np.einsum("tkd,k->td", F.fu, w),
            lxx=np.einsum("tkij,k->tij", F.fxx, w),
            luu=np.einsum("tkij,k->tij", F.fuu, w),
            lux=np.einsum("tkij,k->tij", F.fux, w),
        )

    def value(self, X: Array, U: Array) -> Array:
        """Per-step costs, batched: ``[..., T + 1]``.

        :param X: states ``[..., T + 1, nx]``.
        :param U: controls ``[..., T, nu]``.
        :return: per-step costs ``[..., T + 1]``.
        """
        total: Array | None = None
        for feat, w in zip(self._features, np.split(self._weights, self._splits), strict=True):
            term = np.asarray(feat.value(X, U), dtype=np.float64) @ w
            total = term if total is None else total + term
        assert total is not None
        return total

    def __repr__(self) -> str:
        terms = ", ".join(f"{lab}={w:.4g}" for lab, w in zip(self.labels, self._weights, strict=True))
        return f"LinearFeatureCost({terms})"


# ---------------------------------------------------------------------------------------------- objective
class LinearLikelihood:
    """The summed local log-likelihood of a linear-in-features cost and its exact weight gradient.

    The feature derivatives along the demos are computed once; each evaluation is a weighted sum, one
    batched backward pass (:func:`~sb3_gps.ioc.likelihood.laplace_pass`) per demo length, and one reverse
    sweep (:func:`~sb3_gps.ioc.likelihood.laplace_vjp`) contracted with the feature derivatives.

    :param dynamics: the system, linearized along each demo.
    :param features: the feature blocks (include a :class:`~sb3_gps.ioc.local_ioc.DummyRegularizer` to weight it).
    :param demos: ``(X[T + 1, nx], U[T, nu])`` pairs.
    :raises ValueError: on bad demos or malformed feature output.
    """

    def __init__(self, dynamics: Dynamics, features: Sequence[Feature], demos: Sequence[tuple[Array, Array]]) -> None:
        feats = list(features)
        if not feats:
            raise ValueError("need at least one feature")
        self._batches = [stack_features(feats, b) for b in prepare_demos(dynamics, demos)]
        self._size = sum(int(f.size) for f in feats)
        self._steps = sum(fb.batch.size * fb.batch.horizon for fb in self._batches)

    @property
    def size(self) -> int:
        """Number of weights."""
        return self._size

    @property
    def num_steps(self) -> int:
        """Total number of demo actions ``n``."""
        return self._steps

    def _expansion(self, fb: FeatureBatch, w: Array) -> CostExpansion:
        return CostExpansion(
            lx=np.einsum("ntkd,k->ntd", fb.fx, w),
            lu=np.einsum("ntkd,k->ntd", fb.fu, w),
            lxx=np.einsum("ntkij,k->ntij", fb.fxx, w),
            luu=np.einsum("ntkij,k->ntij", fb.fuu, w),
            lux=np.einsum("ntkij,k->ntij", fb.fux, w),
        )

    def positive_definite(self, weights: ArrayLike) -> bool:
        """Whether every ``Q_uu`` of every demo is positive definite under these weights.

        :param weights: one weight per scalar feature.
        :return: ``True`` if the likelihood is defined.
        """
        w = np.asarray(weights, dtype=np.float64)
        return all(
            laplace_pass(fb.batch.A, fb.batch.B, self._expansion(fb, w)).positive_definite for fb in self._batches
        )

    def value(self, weights: ArrayLike) -> float:
        """The summed log-likelihood (``-inf`` where some ``Q_uu`` is not positive definite).

        :param weights: one weight per scalar feature.
        :return: ``sum_demos log p(demo | w)``.
        """
        w = np.asarray(weights, dtype=np.float64)
        total = 0.0
        for fb in self._batches:
            res = laplace_pass(fb.batch.A, fb.batch.B, self._expansion(fb, w))
            if not res.positive_definite:
                return -math.inf
            total += res.log_likelihood
        return total

    def value_and_grad(self, weights: ArrayLike) -> tuple[float, Array | None]:
        """The summed log-likelihood and its gradient w.r.t. the weights.

        :param weights: one weight per scalar feature.
        :return: ``(log-likelihood, gradient [K])``, or ``(-inf, None)`` where undefined.
        :raises ValueError: if the number of weights is wrong.
        """
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (self._size,):
            raise ValueError(f"expected {self._size} weights, got shape {w.shape}")
        total = 0.0
        grad = np.zeros(self._size)
        for fb in self._batches:
            A, B = fb.batch.A, fb.batch.B
            res = laplace_pass(A, B, self._expansion(fb, w))
            if not res.positive_definite:
                return -math.inf, None
            total += res.log_likelihood
            G = laplace_vjp(A, B, res)
            # The cost expansion is linear in w, so d/dw_k is the adjoint contracted with feature k.
            grad += (
                np.einsum("ntd,ntkd->k", G.lx, fb.fx)
                + np.einsum("ntd,ntkd->k", G.lu, fb.fu)
                + np.einsum("ntij,ntkij->k", G.lxx, fb.fxx)
                + np.einsum("ntij,ntkij->k", G.luu, fb.fuu)
                + np.einsum("ntij,ntkij->k", G.lux, fb.fux)
            )
        return total, grad
