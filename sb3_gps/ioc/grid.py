"""Regular state grids with multilinear interpolation, and action grids, for the discretized baselines.

Value iteration (:mod:`sb3_gps.ioc.examples`) and MaxEnt IRL (:mod:`sb3_gps.ioc.baselines`) solve the
§4.6 tasks on a tensor-product grid over the state. A continuous point ``p`` is represented on the grid
by the ``2^D`` corners of its grid cell with multilinear weights: interpolating a value function there is
``sum_c w_c V[c]``, and the same weights serve as the transition probabilities of the discretized MDP
(the standard "interpolated" discretization, which keeps small steps from being rounded away).

Axes can be periodic (joint angles): their points are ``lower + i (upper - lower) / num`` for
``i < num`` (``upper`` is the same point as ``lower``) and cells wrap around. Non-periodic axes hold
``linspace(lower, upper, num)`` and points beyond them are clamped to the boundary.
"""

from __future__ import annotations

import itertools

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from sb3_gps.dynamics.base import Array

IntArray = NDArray[np.int64]


class StateGrid:
    """A regular tensor-product grid over a box of ``D`` state coordinates.

    :param lower: lowest coordinate per axis (scalar or ``[D]``).
    :param upper: highest coordinate per axis (scalar or ``[D]``); for periodic axes the period's end.
    :param num: number of points per axis (int or ``[D]``), at least 2 each.
    :param periodic: per-axis flags (bool or ``[D]``) for axes that wrap around; default none.
    :raises ValueError: on inconsistent sizes, ``lower >= upper``, non-finite bounds or ``num < 2``.
    """

    def __init__(
        self,
        lower: ArrayLike,
        upper: ArrayLike,
        num: ArrayLike,
        periodic: ArrayLike = False,
    ) -> None:
        lo = np.atleast_1d(np.asarray(lower, dtype=np.float64))
        hi = np.atleast_1d(np.asarray(upper, dtype=np.float64))
        n = np.atleast_1d(np.asarray(num))
        D = max(lo.size, hi.size, n.size, np.atleast_1d(np.asarray(periodic)).size)
        try:
            lo = np.broadcast_to(lo, (D,)).copy()
            hi = np.broadcast_to(hi, (D,)).copy()
            n = np.broadcast_to(n, (D,)).astype(np.int64)
            per = np.broadcast_to(np.asarray(periodic, dtype=bool), (D,)).copy()
        except ValueError:
            raise ValueError(
                f"lower, upper, num and periodic must be scalars or have one common length, got "
                f"{np.shape(lower)}, {np.shape(upper)}, {np.shape(num)}, {np.shape(periodic)}"
            ) from None
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo >= hi):
            raise ValueError(f"StateGrid needs finite lower < upper on every axis, got lower={lo}, upper={hi}")
        if np.any(n < 2):
            raise ValueError(f"StateGrid needs at least 2 points per axis, got num={n}")
        self._lower, self._upper, self._num, self._periodic = lo, hi, n, per
        # Spacing: a periodic axis spreads num points over one period, the others include both ends.
        self._spacing = np.where(per, (hi - lo) / n, (hi - lo) / np.maximum(n - 1, 1))
        # Row-major strides of the flat index (last axis fastest, as np.ravel_multi_index).
        self._strides = np.array([int(np.prod(n[d + 1 :])) for d in range(D)], dtype=np.int64)
        self._corners = np.array(list(itertools.product((0, 1), repeat=D)), dtype=np.int64)  # [2^D, D]

    @property
    def ndim(self) -> int:
        """Number of axes ``D``."""
        return int(self._num.size)

    @property
    def shape(self) -> tuple[int, ...]:
        """Points per axis."""
        return tuple(int(k) for k in self._num)

    @property
    def size(self) -> int:
        """Total number of grid points ``S``."""
        return int(np.prod(self._num))

    @property
    def lower(self) -> Array:
        """Lowest coordinate per axis."""
        return self._lower.copy()

    @property
    def upper(self) -> Array:
        """Highest coordinate per axis."""
        return self._upper.copy()

    @property
    def periodic(self) -> NDArray[np.bool_]:
        """Per-axis periodicity flags."""
        return self._periodic.copy()

    @property
    def spacing(self) -> Array:
        """Distance between neighbouring points per axis."""
        return self._spacing.copy()

    def axes(self) -> list[Array]:
        """The coordinates of the points along each axis.

        :return: one ``[num_d]`` array per axis.
        """
        return [self._lower[d] + self._spacing[d] * np.arange(self._num[d]) for d in range(self.ndim)]

    def points(self) -> Array:
        """All grid points in flat-index order (last axis fastest).

        :return: points ``[S, D]``.
        """
        mesh = np.meshgrid(*self.axes(), indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=-1)

    def interpolation(self, P: ArrayLike) -> tuple[IntArray, Array]:
        """Cell corners and multilinear weights of continuous points.

        :param P: points ``[M, D]``.
        :return: flat corner indices ``[M, 2^D]`` and weights ``[M, 2^D]`` (non-negative, summing to 1 per
            point).
        :raises ValueError: if ``P`` is not ``[M, D]`` or not finite.
        """
        Pa = np.asarray(P, dtype=np.float64)
        if Pa.ndim != 2 or Pa.shape[1] != self.ndim:
            raise ValueError(f"points must have shape [M, D={self.ndim}], got {Pa.shape}")
        if not np.all(np.isfinite(Pa)):
            raise ValueError("points must be finite")
        s = (Pa - self._lower) / self._spacing  # continuous index along each axis
        n = self._num
        per = self._periodic
        # Non-periodic axes: clamp into [0, n - 1] and use the last full cell at the upper end.
        s = np.where(per, s, np.clip(s, 0.0, (n - 1).astype(np.float64)))
        base = np.floor(s).astype(np.int64)
        base = np.where(per, base, np.minimum(base, n - 2))
        frac = s - base  # in [0, 1]
        lo_idx = np.where(per, np.mod(base, n), base)
        hi_idx = np.where(per, np.mod(base + 1, n), base + 1)
        # Per-axis contributions to the flat index and weight of the lower and upper cell corner.
        lo_flat, hi_flat = lo_idx * self._strides, hi_idx * self._strides
        lo_w, hi_w = 1.0 - frac, frac
        M, D = Pa.shape
        idx = np.empty((M, self._corners.shape[0]), dtype=np.int64)
        w = np.empty((M, self._corners.shape[0]))
        # Loop over the 2^D corners (at most 256 for the grids used here) with [M]-sized vector operations.
        for c, corner in enumerate(self._corners):
            idx[:, c] = np.sum(np.where(corner == 1, hi_flat, lo_flat), axis=1)
            w[:, c] = np.prod(np.where(corner == 1, hi_w, lo_w), axis=1)
        return idx, w

    def interpolate(self, values: ArrayLike, P: ArrayLike) -> Array:
        """Multilinear interpolation of grid values at continuous points.

        :param values: values at the grid points ``[..., S]``.
        :param P: points ``[M, D]``.
        :return: interpolated values ``[..., M]``.
        :raises ValueError: if ``values`` does not have ``S`` entries in its last axis.
        """
        V = np.asarray(values, dtype=np.float64)
        if V.shape[-1] != self.size:
            raise ValueError(f"values must have {self.size} grid entries in the last axis, got {V.shape}")
        idx, w = self.interpolation(P)
        return np.sum(V[..., idx] * w, axis=-1)

    def transition_matrix(self, P: ArrayLike) -> sp.csr_matrix:
        """The sparse interpolation matrix of a batch of points: row ``m`` spreads point ``m`` over its corners.

        :param P: points ``[M, D]``.
        :return: CSR matrix ``[M, S]`` with ``2^D`` entries per row that sum to 1.
        """
        idx, w = self.interpolation(P)
        M, C = idx.shape
        indptr = np.arange(0, M * C + 1, C, dtype=np.int64)
        # The two corners of every axis are distinct grid points (non-periodic cells stop at n - 2, periodic
        # axes have n >= 2 points), so no entries need merging.
        return sp.csr_matrix((w.ravel(), idx.ravel(), indptr), shape=(M, self.size))

    def __repr__(self) -> str:
        return (
            f"StateGrid(shape={self.shape}, lower={self._lower.tolist()}, upper={self._upper.tolist()}, "
            f"periodic={self._periodic.tolist()})"
        )


def action_grid(lower: ArrayLike, upper: ArrayLike, num: ArrayLike) -> Array:
    """A tensor-product grid of discrete actions (last dimension fastest).

    :param lower: lowest action per dimension (scalar or ``[nu]``).
    :param upper: highest action per dimension (scalar or ``[nu]``).
    :param num: number of levels per dimension (int or ``[nu]``, at least 1); odd counts include the midpoint,
        which is the zero action for symmetric bounds.
    :return: actions ``[A, nu]``.
    :raises ValueError: on inconsistent sizes, ``lower > upper`` or ``num < 1``.
    """
    lo = np.atleast_1d(np.asarray(lower, dtype=np.float64))
    hi = np.atleast_1d(np.asarray(upper, dtype=np.float64))
    n = np.atleast_1d(np.asarray(num))
    nu = max(lo.size, hi.size, n.size)
    try:
        lo = np.broadcast_to(lo, (nu,))
        hi = np.broadcast_to(hi, (nu,))
        n = np.broadcast_to(n, (nu,)).astype(np.int64)
    except ValueError:
        raise ValueError(
            f"lower, upper and num must broadcast to one length, got {lower!r}, {upper!r}, {num!r}"
        ) from None
    if np.any(lo > hi) or np.any(n < 1):
        raise ValueError(f"action_grid needs lower <= upper and num >= 1, got {lo}, {hi}, {n}")
    levels = [np.linspace(lo[d], hi[d], n[d]) if n[d] > 1 else np.array([0.5 * (lo[d] + hi[d])]) for d in range(nu)]
    mesh = np.meshgrid(*levels, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=-1)
