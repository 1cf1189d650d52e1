"""Cost features for inverse optimal control (thesis §4.4, §4.6), evaluated along whole trajectories.

A feature object produces ``k`` scalar features ``f_i(x_t, u_t)`` at every step of a trajectory with
``T`` actions and ``T + 1`` states, together with their first and second derivatives w.r.t. the tangent
state deviation (size ``ndx``, see :mod:`sb3_gps.dynamics.base`) and the controls, vectorized over time:

=========  ========================  =====================================================
array      shape                     meaning
=========  ========================  =====================================================
``f``      ``[T + 1, k]``            values; row ``T`` is the final state (no control)
``fx``     ``[T + 1, k, ndx]``       state gradients
``fu``     ``[T, k, nu]``            control gradients
``fxx``    ``[T + 1, k, ndx, ndx]``  state Hessians
``fuu``    ``[T, k, nu, nu]``        control Hessians
``fux``    ``[T, k, nu, ndx]``       mixed Hessians ``d^2 f / du dx``
=========  ========================  =====================================================

At the final state a feature is evaluated with its control-dependent part left out (e.g. the action
penalty is zero there), matching the final-state convention of :mod:`sb3_gps.costs.base`.

Features that read individual state coordinates take ``indices`` into the state representation ``x``
(size ``nx``) and, for systems whose tangent space differs from it (MuJoCo quaternions), the matching
``tangent_indices`` into ``dx`` and the tangent size ``ndx``; both default to the Euclidean case
(``tangent_indices = indices``, ``ndx = nx``). Coordinates that are parts of a quaternion cannot be used:
their derivative is not a single tangent component.

:func:`stack_features` evaluates feature blocks along every demo of a
:class:`~sb3_gps.ioc.likelihood.DemoBatch` at once (:class:`FeatureBatch`), the input of the linear and GP
likelihoods (:mod:`sb3_gps.ioc.linear`, :mod:`sb3_gps.ioc.gp`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.costs.base import Array, check_trajectory
from sb3_gps.ioc.likelihood import DemoBatch


@dataclass
class FeatureDerivatives:
    """Values and derivatives of ``k`` features along a trajectory (shapes in the module docstring).

    :param f: values ``[T + 1, k]``.
    :param fx: state gradients ``[T + 1, k, ndx]``.
    :param fu: control gradients ``[T, k, nu]``.
    :param fxx: state Hessians ``[T + 1, k, ndx, ndx]``.
    :param fuu: control Hessians ``[T, k, nu, nu]``.
    :param fux: mixed Hessians ``[T, k, nu, ndx]``.
    """

    f: Array
    fx: Array
    fu: Array
    fxx: Array
    fuu: Array
    fux: Array

    @property
    def size(self) -> int:
        """Number of features ``k``."""
        return int(self.f.shape[1])

    @staticmethod
    def concatenate(parts: Sequence[FeatureDerivatives]) -> FeatureDerivatives:
        """Stack several feature blocks along the feature axis.

        :param parts: the blocks (same ``T``, ``ndx``, ``nu``), at least one.
        :return: one block with ``k = sum of the parts' k``.
        :raises ValueError: if ``parts`` is empty.
        """
        if not parts:
            raise ValueError("need at least one FeatureDerivatives block to concatenate")
        return FeatureDerivatives(
            f=np.concatenate([p.f for p in parts], axis=1),
            fx=np.concatenate([p.fx for p in parts], axis=1),
            fu=np.concatenate([p.fu for p in parts], axis=1),
            fxx=np.concatenate([p.fxx for p in parts], axis=1),
            fuu=np.concatenate([p.fuu for p in parts], axis=1),
            fux=np.concatenate([p.fux for p in parts], axis=1),
        )


@runtime_checkable
class Feature(Protocol):
    """A block of ``size`` scalar cost features, evaluated along whole trajectories."""

    @property
    def size(self) -> int:
        """Number of scalar features ``k`` this object produces."""
        ...

    @property
    def labels(self) -> tuple[str, ...]:
        """One human-readable name per scalar feature (``size`` entries)."""
        ...

    def evaluate(self, X: Array, U: Array) -> FeatureDerivatives:
        """Values and derivatives for ``X[T + 1, nx]``, ``U[T, nu]`` (shapes in the module docstring)."""
        ...

    def value(self, X: Array, U: Array) -> Array:
        """Values only, batched: ``X[..., T + 1, nx], U[..., T, nu] -> [..., T + 1, k]``."""
        ...


def check_feature_output(
    feature: object, out: FeatureDerivatives, T: int, ndx: int, nu: int, size: int | None = None
) -> FeatureDerivatives:
    """Check that a feature's output has the documented shapes and finite entries.

    :param feature: the feature that produced ``out`` (named in error messages).
    :param out: its output.
    :param T: number of actions of the trajectory it was evaluated on.
    :param ndx: tangent state size.
    :param nu: control size.
    :param size: expected number of features ``k``; ``None`` takes it from ``feature.size`` if present,
        else from ``out.f``.
    :return: ``out`` unchanged.
    :raises ValueError: naming the feature and the first bad array (wrong type, shape, or non-finite).
    """
    name = repr(feature)
    if not isinstance(out, FeatureDerivatives):
        raise ValueError(f"feature {name} returned {type(out).__name__}, expected FeatureDerivatives")
    if size is None:
        size = getattr(feature, "size", None)
    if size is None:
        size = int(np.shape(out.f)[1]) if np.ndim(out.f) == 2 else -1
    k = int(size)
    expected = {
        "f": (T + 1, k),
        "fx": (T + 1, k, ndx),
        "fu": (T, k, nu),
        "fxx": (T + 1, k, ndx, ndx),
        "fuu": (T, k, nu, nu),
        "fux": (T, k, nu, ndx),
    }
    for attr, shape in expected.items():
        arr = getattr(out, attr)
        if not isinstance(arr, np.ndarray):
            raise ValueError(f"feature {name}: {attr} is a {type(arr).__name__}, expected a numpy array")
        if arr.shape != shape:
            raise ValueError(
                f"feature {name}: {attr} has shape {arr.shape}, expected {shape} (T={T}, k={k}, ndx={ndx}, nu={nu})"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"feature {name}: {attr} has {int(np.sum(~np.isfinite(arr)))} non-finite entries")
    return out


# ---------------------------------------------------------------------------------------------- helpers
def _as_indices(name: str, values: ArrayLike) -> tuple[int, ...]:
    """Validate a sequence of non-negative integer indices.

    :param name: parameter name for error messages.
    :param values: the indices (an int or a sequence of ints).
    :return: the indices as a tuple.
    :raises ValueError: if empty, negative or not integral.
    """
    arr = np.atleast_1d(np.asarray(values))
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D sequence of indices, got {values!r}")
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must contain integers, got {values!r}")
    if np.any(arr < 0):
        raise ValueError(f"{name} must be non-negative, got {values!r}")
    return tuple(int(i) for i in arr)


class _StateIndexed:
    """Bookkeeping for features that read state coordinates ``x[indices]`` (derivatives at ``tangent_indices``).

    :param indices: indices into the state representation.
    :param tangent_indices: the matching tangent indices; ``None`` means ``indices``.
    :param ndx: tangent size; ``None`` means ``nx`` (Euclidean states).
    :raises ValueError: on invalid or mismatched indices.
    """

    def __init__(self, indices: ArrayLike, tangent_indices: ArrayLike | None, ndx: int | None) -> None:
        self._indices = _as_indices("indices", indices)
        self._tangent = self._indices if tangent_indices is None else _as_indices("tangent_indices", tangent_indices)
        if len(self._tangent) != len(self._indices):
            raise ValueError(f"tangent_indices {self._tangent} must match indices {self._indices} one to one")
        if ndx is not None and (ndx < 1 or max(self._tangent) >= ndx):
            raise ValueError(f"tangent_indices {self._tangent} out of range for ndx={ndx}")
        self._ndx = ndx

    @property
    def indices(self) -> tuple[int, ...]:
        """Indices into the state representation."""
        return self._indices

    @property
    def tangent_indices(self) -> tuple[int, ...]:
        """Indices into the tangent deviation."""
        return self._tangent

    def _dims(self, X: Array, U: Array) -> tuple[Array, Array, int, int, int]:
        """Check an unbatched trajectory; return ``(X, U, T, ndx, nu)``."""
        Xa, Ua = check_trajectory(X, U, batched=False)
        self._check_nx(Xa.shape[-1])
        ndx = Xa.shape[-1] if self._ndx is None else self._ndx
        return Xa, Ua, Ua.shape[0], ndx, Ua.shape[1]

    def _check_nx(self, nx: int) -> None:
        if max(self._indices) >= nx:
            raise ValueError(f"{self!r}: state indices {self._indices} out of range for nx={nx}")
        if self._ndx is None and max(self._tangent) >= nx:
            raise ValueError(f"{self!r}: tangent indices {self._tangent} out of range for ndx=nx={nx}")


def _zeros(T: int, k: int, ndx: int, nu: int) -> FeatureDerivatives:
    """An all-zero derivative block."""
    return FeatureDerivatives(
        f=np.zeros((T + 1, k)),
        fx=np.zeros((T + 1, k, ndx)),
        fu=np.zeros((T, k, nu)),
        fxx=np.zeros((T + 1, k, ndx, ndx)),
        fuu=np.zeros((T, k, nu, nu)),
        fux=np.zeros((T, k, nu, ndx)),
    )


def gaussian_bumps(P: Array, C: Array, inv_var: Array | float) -> tuple[Array, Array, Array]:
    """Gaussian bumps ``exp(-1/2 sum_d (p_d - c_d)^2 / s_d^2)`` with their point derivatives.

    :param P: points ``[..., D]``.
    :param C: centers ``[..., m, D]`` broadcasting against ``P[..., None, :]``.
    :param inv_var: ``1 / s_d^2``, ``[D]`` or broadcastable to ``[..., m, D]``.
    :return: values ``[..., m]``, gradients ``[..., m, D]`` and Hessians ``[..., m, D, D]`` w.r.t. ``p``.
    """
    diff = P[..., None, :] - C
    z = diff * inv_var  # d/dp of the exponent's negative: (p - c) / s^2
    f = np.exp(-0.5 * np.sum(diff * z, axis=-1))
    grad = -f[..., None] * z
    eye = np.eye(P.shape[-1])
    hess = f[..., None, None] * (
        z[..., :, None] * z[..., None, :] - eye * np.broadcast_to(inv_var, z.shape)[..., None, :]
    )
    return f, grad, hess


# ---------------------------------------------------------------------------------------------- features
class BaseFeature(ABC):
    """Base class for the built-in features (see :class:`Feature`)."""

    @property
    @abstractmethod
    def size(self) -> int:
        """Number of scalar features ``k``."""

    @property
    @abstractmethod
    def labels(self) -> tuple[str, ...]:
        """One name per scalar feature."""

    @abstractmethod
    def evaluate(self, X: Array, U: Array) -> FeatureDerivatives:
        """Values and derivatives along ``X[T + 1, nx]``, ``U[T, nu]``.

        :param X: states ``[T + 1, nx]``.
        :param U: controls ``[T, nu]``.
        :return: the derivative block (shapes in the module docstring).
        """

    @abstractmethod
    def value(self, X: Array, U: Array) -> Array:
        """Values only, batched.

        :param X: states ``[..., T + 1, nx]``.
        :param U: controls ``[..., T, nu]``.
        :return: values ``[..., T + 1, k]``.
        """


class _GaussianBumps(_StateIndexed, BaseFeature):
    """Gaussian bumps of the point ``p = x[indices]``: values and exact derivatives, shared by the bump features.

    ``f_j(x_t) = exp(-1/2 sum_d (p_d - c_{t,j,d})^2 / s_{j,d}^2)`` (:func:`gaussian_bumps`). Subclasses place
    the centres ``c`` (:meth:`_bump_centers`: fixed, or per step) and the widths ``s`` (:meth:`_set_width`,
    ``[D]`` or ``[m, D]``). No control dependence.
    """

    _width: Array
    _inv_var: Array

    def _set_width(self, width: Array) -> None:
        """Check and store the standard deviations ``s`` (``[D]`` or ``[m, D]``) and ``1 / s^2``.

        :param width: the standard deviations.
        :raises ValueError: if one is not positive and finite.
        """
        if np.any(~np.isfinite(width)) or np.any(width <= 0.0):
            raise ValueError(f"{type(self).__name__} width must be positive and finite, got {width}")
        self._width = width
        self._inv_var = 1.0 / width**2

    @abstractmethod
    def _bump_centers(self, T: int) -> Array:
        """Centres for a trajectory with ``T`` actions: ``[m, D]`` (every step) or ``[T + 1, m, D]`` (per step)."""

    def value(self, X: Array, U: Array) -> Array:
        """Bump values, batched: ``[..., T + 1, k]``.

        :param X: states ``[..., T + 1, nx]``.
        :param U: controls ``[..., T, nu]`` (only their number of steps is used).
        :return: values ``[..., T + 1, k]``.
        """
        Xa, Ua = check_trajectory(X, U)
        self._check_nx(Xa.shape[-1])
        f, _, _ = gaussian_bumps(Xa[..., list(self._indices)], self._bump_centers(Ua.shape[-2]), self._inv_var)
        return f

    def evaluate(self, X: Array, U: Array) -> FeatureDerivatives:
        """Bump values and exact derivatives.

        :param X: states ``[T + 1, nx]``.
        :param U: controls ``[T, nu]``.
        :return: the derivative block (no control dependence).
        """
        Xa, _, T, ndx, nu = self._dims(X, U)
        out = _zeros(T, self.size, ndx, nu)
        f, grad, hess = gaussian_bumps(Xa[:, list(self._indices)], self._bump_centers(T), self._inv_var)
        ti = np.array(self._tangent)
        out.f[:] = f
        out.fx[:, :, ti] = grad
        out.fxx[:, :, ti[:, None], ti[None, :]] = hess
        return out


class RBFGrid(_GaussianBumps):
    """Gaussian radial basis functions on a regular grid over a point ``p = x[indices]`` (thesis §4.6).

    ``f_c(x) = exp(-1/2 sum_d (p_d - c_d)^2 / width_d^2)`` for every grid center ``c``; the thesis uses a
    5x5 grid over the planar position. Centers are ordered with the last axis fastest (``np.meshgrid``
    with ``indexing="ij"``).

    :param indices: the state coordinates forming the point (e.g. ``(0, 1)`` for a planar position).
    :param lower: lowest grid coordinate per axis (scalar or ``[D]``).
    :param upper: highest grid coordinate per axis (scalar or ``[D]``).
    :param num: number of centers per axis (int or ``[D]``), default 5.
    :param width: Gaussian standard deviation per axis (scalar or ``[D]``); ``None`` uses the grid spacing
        (``(upper - lower) / (num - 1)``, or ``upper - lower`` for a single center, or 1 if that is 0).
    :param tangent_indices: tangent indices of the coordinates; ``None`` means ``indices``.
    :param ndx: tangent size; ``None`` means ``nx``.
    :raises ValueError: on inconsistent sizes, ``lower > upper``, ``num < 1`` or a non-positive width.
    """

    def __init__(
        self,
        indices: ArrayLike = (0, 1),
        lower: ArrayLike = -1.0,
        upper: ArrayLike = 1.0,
        num: ArrayLike = 5,
        width: ArrayLike | None = None,
        tangent_indices: ArrayLike | None = None,
        ndx: int | None = None,
    ) -> None:
        super().__init__(indices, tangent_indices, ndx)
        D = len(self._indices)
        lo = np.broadcast_to(np.asarray(lower, dtype=np.float64), (D,)).copy()
        hi = np.broadcast_to(np.asarray(upper, dtype=np.float64), (D,)).copy()
        n = np.broadcast_to(np.asarray(num), (D,)).astype(int)
        if np.any(~np.isfinite(lo)) or np.any(~np.isfinite(hi)) or np.any(lo > hi):
            raise ValueError(f"RBFGrid needs finite lower <= upper, got lower={lo}, upper={hi}")
        if np.any(n < 1):
            raise ValueError(f"RBFGrid needs num >= 1 per axis, got {n}")
        axes = [np.linspace(lo[d], hi[d], n[d]) for d in range(D)]
        grids = np.meshgrid(*axes, indexing="ij")
        self._centers = np.stack([g.ravel() for g in grids], axis=-1)  # [m, D]
        if width is None:
            span = hi - lo
            w = np.where(n > 1, span / np.maximum(n - 1, 1), span)
            w = np.where(w > 0.0, w, 1.0)
        else:
            w = np.broadcast_to(np.asarray(width, dtype=np.float64), (D,)).copy()
        self._set_width(w)

    @property
    def size(self) -> int:
        """Number of grid centers."""
        return int(self._centers.shape[0])

    @property
    def centers(self) -> Array:
        """Grid centers ``[k, D]``."""
        return self._centers.copy()

    @property
    def width(self) -> Array:
        """Gaussian standard deviation per axis ``[D]``."""
        return self._width.copy()

    @property
    def labels(self) -> tuple[str, ...]:
        """``rbf(c_0, c_1, ...)`` per center."""
        return tuple("rbf(" + ", ".join(f"{c:.3g}" for c in center) + ")" for center in self._centers)

    def _bump_centers(self, T: int) -> Array:
        """The grid centres ``[k, D]``, the same at every step."""
        return self._centers

    def __repr__(self) -> str:
        return f"RBFGrid(indices={self._indices}, k={self.size}, width={self._width.tolist()})"


class MovingGaussian(_GaussianBumps):
    """Gaussian bumps centered on objects that move along known paths (the driving features of §4.6.4).

    ``f_j(x_t) = exp(-1/2 sum_d (p_d - c_{t,j,d})^2 / width_{j,d}^2)`` with ``p = x[indices]`` and the
    center of object ``j`` at step ``t`` given in ``positions``. To place bumps in front of, behind or
    beside objects, pass shifted positions. Trajectories start at step 0 of ``positions``.

    :param indices: the state coordinates forming the point (e.g. the car's planar position).
    :param positions: object centers per step ``[T_max + 1, m, D]`` (or ``[T_max + 1, D]`` for one object).
    :param width: standard deviation, scalar, ``[D]`` (shared) or ``[m, D]`` (per object).
    :param tangent_indices: tangent indices of the coordinates; ``None`` means ``indices``.
    :param ndx: tangent size; ``None`` means ``nx``.
    :raises ValueError: on inconsistent shapes, non-finite positions or non-positive widths.
    """

    def __init__(
        self,
        indices: ArrayLike,
        positions: ArrayLike,
        width: ArrayLike = 1.0,
        tangent_indices: ArrayLike | None = None,
        ndx: int | None = None,
    ) -> None:
        super().__init__(indices, tangent_indices, ndx)
        D = len(self._indices)
        pos = np.asarray(positions, dtype=np.float64)
        if pos.ndim == 2:
            pos = pos[:, None, :]
        if pos.ndim != 3 or pos.shape[2] != D or pos.shape[0] < 1 or pos.shape[1] < 1:
            raise ValueError(f"positions must have shape [T_max + 1, m, D={D}] or [T_max + 1, D], got {pos.shape}")
        if not np.all(np.isfinite(pos)):
            raise ValueError("positions has non-finite entries")
        m = pos.shape[1]
        w = np.asarray(width, dtype=np.float64)
        try:
            w = np.broadcast_to(w, (m, D)).copy()
        except ValueError:
            raise ValueError(f"width must be a scalar, [D={D}] or [m={m}, D={D}], got shape {w.shape}") from None
        self._set_width(w)
        self._positions = pos

    @property
    def size(self) -> int:
        """Number of objects ``m``."""
        return int(self._positions.shape[1])

    @property
    def horizon(self) -> int:
        """Longest trajectory (number of actions ``T``) the positions cover."""
        return int(self._positions.shape[0] - 1)

    @property
    def labels(self) -> tuple[str, ...]:
        """``gauss(object j)`` per object."""
        return tuple(f"gauss(object {j})" for j in range(self.size))

    def _bump_centers(self, T: int) -> Array:
        """The objects' centres at steps ``0..T``, ``[T + 1, m, D]``; ``T`` may not exceed :attr:`horizon`."""
        if T > self.horizon:
            raise ValueError(f"{self!r}: positions cover T <= {self.horizon} steps, got a trajectory with T={T}")
        return self._positions[: T + 1]

    def __repr__(self) -> str:
        return f"MovingGaussian(indices={self._indices}, objects={self.size}, T_max={self.horizon})"


class ActionSquared(BaseFeature):
    """Squared action magnitude: ``||u||^2`` (one feature) or ``u_i^2`` per control (``nu`` features).

    Zero at the final state. The per-dimension variant lets the cost prefer some actuators over others
    (the per-joint torque penalties of §4.6.5).

    :param per_dimension: one feature per control dimension instead of the total.
    :param nu: number of controls; required for ``per_dimension`` (it fixes ``size``), optional otherwise.
    :param ndx: tangent size; ``None`` means ``nx``.
    :raises ValueError: if ``per_dimension`` is set without ``nu``, or on non-positive sizes.
    """

    def __init__(self, per_dimension: bool = False, nu: int | None = None, ndx: int | None = None) -> None:
        if per_dimension and nu is None:
            raise ValueError("ActionSquared(per_dimension=True) needs nu (it sets the number of features)")
        if nu is not None and nu < 1:
            raise ValueError(f"nu must be >= 1, got {nu}")
        if ndx is not None and ndx < 1:
            raise ValueError(f"ndx must be >= 1, got {ndx}")
        self._per_dim = bool(per_dimension)
        self._nu = nu
        self._ndx = ndx

    @property
    def per_dimension(self) -> bool:
        """Whether there is one feature per control dimension."""
        return self._per_dim

    @property
    def size(self) -> int:
        """``nu`` for the per-dimension variant, else 1."""
        return int(self._nu) if self._per_dim and self._nu is not None else 1

    @property
    def labels(self) -> tuple[str, ...]:
        """``u_i^2`` per dimension, or ``|u|^2``."""
        return tuple(f"u{i}^2" for i in range(self.size)) if self._per_dim else ("|u|^2",)

    def _check_nu(self, nu: int) -> None:
        if self._nu is not None and nu != self._nu:
            raise ValueError(f"{self!r} was built for nu={self._nu}, got controls of size {nu}")

    def value(self, X: Array, U: Array) -> Array:
        """Squared actions, batched: ``[..., T + 1, k]`` (zero in the final row).

        :param X: states ``[..., T + 1, nx]``.
        :param U: controls ``[..., T, nu]``.
        :return: values ``[..., T + 1, k]``.
        """
        Xa, Ua = check_trajectory(X, U)
        self._check_nu(Ua.shape[-1])
        sq = Ua**2 if self._per_dim else np.sum(Ua**2, axis=-1, keepdims=True)
        batch = np.broadcast_shapes(Xa.shape[:-2], Ua.shape[:-2])
        out = np.zeros(batch + (Ua.shape[-2] + 1, self.size))
        out[..., :-1, :] = sq
        return out

    def evaluate(self, X: Array, U: Array) -> FeatureDerivatives:
        """Squared actions and exact derivatives (``2 u``, ``2 I`` or ``2 e_i e_i^T``).

        :param X: states ``[T + 1, nx]``.
        :param U: controls ``[T, nu]``.
        :return: the derivative block (no state dependence).
        """
        Xa, Ua = check_trajectory(X, U, batched=False)
        self._check_nu(Ua.shape[1])
        T, nu = Ua.shape
        ndx = Xa.shape[1] if self._ndx is None else self._ndx
        out = _zeros(T, self.size, ndx, nu)
        if self._per_dim:
            idx = np.arange(nu)
            out.f[:T] = Ua**2
            out.fu[:, idx, idx] = 2.0 * Ua
            out.fuu[:, idx, idx, idx] = 2.0
        else:
            out.f[:T, 0] = np.sum(Ua**2, axis=1)
            out.fu[:, 0, :] = 2.0 * Ua
            out.fuu[:, 0] = 2.0 * np.eye(nu)
        return out

    def __repr__(self) -> str:
        return f"ActionSquared(per_dimension={self._per_dim}, nu={self._nu})"


class QuadraticSetpoint(_StateIndexed, BaseFeature):
    """Quadratic deviations ``1/2 (x_j - x_j*)^2`` from setpoints, one feature per index (eq. 4.5).

    :param indices: state coordinates ``j``.
    :param setpoints: the targets ``x_j*`` (scalar or one per index), default 0.
    :param tangent_indices: tangent indices of the coordinates; ``None`` means ``indices``.
    :param ndx: tangent size; ``None`` means ``nx``.
    :raises ValueError: on mismatched sizes or non-finite setpoints.
    """

    def __init__(
        self,
        indices: ArrayLike,
        setpoints: ArrayLike = 0.0,
        tangent_indices: ArrayLike | None = None,
        ndx: int | None = None,
    ) -> None:
        super().__init__(indices, tangent_indices, ndx)
        k = len(self._indices)
        sp = np.asarray(setpoints, dtype=np.float64)
        try:
            sp = np.broadcast_to(sp, (k,)).copy()
        except ValueError:
            raise ValueError(f"setpoints must be a scalar or have {k} entries, got shape {sp.shape}") from None
        if not np.all(np.isfinite(sp)):
            raise ValueError(f"setpoints must be finite, got {sp}")
        self._setpoints = sp

    @property
    def setpoints(self) -> Array:
        """The targets ``x_j*``."""
        return self._setpoints.copy()

    @property
    def size(self) -> int:
        """One feature per index."""
        return len(self._indices)

    @property
    def labels(self) -> tuple[str, ...]:
        """``(x_j - s)^2/2`` per index."""
        return tuple(f"(x{j} - {s:.3g})^2/2" for j, s in zip(self._indices, self._setpoints, strict=True))

    def value(self, X: Array, U: Array) -> Array:
        """Deviations, batched: ``[..., T + 1, k]``.

        :param X: states ``[..., T + 1, nx]``.
        :param U: controls ``[..., T, nu]`` (unused).
        :return: values ``[..., T + 1, k]``.
        """
        Xa, _ = check_trajectory(X, U)
        self._check_nx(Xa.shape[-1])
        return 0.5 * (Xa[..., list(self._indices)] - self._setpoints) ** 2

    def evaluate(self, X: Array, U: Array) -> FeatureDerivatives:
        """Deviations and exact derivatives (``x_j - x_j*`` and ``1`` on the diagonal).

        :param X: states ``[T + 1, nx]``.
        :param U: controls ``[T, nu]``.
        :return: the derivative block.
        """
        Xa, _, T, ndx, nu = self._dims(X, U)
        out = _zeros(T, self.size, ndx, nu)
        feat = np.arange(self.size)
        ti = np.array(self._tangent)
        dev = Xa[:, list(self._indices)] - self._setpoints
        out.f[:] = 0.5 * dev**2
        out.fx[:, feat, ti] = dev
        out.fxx[:, feat, ti, ti] = 1.0
        return out

    def __repr__(self) -> str:
        return f"QuadraticSetpoint(indices={self._indices}, setpoints={self._setpoints.tolist()})"


class LinearState(_StateIndexed, BaseFeature):
    """Linear state features ``x_j``, one per index (paired with quadratic ones they learn a setpoint).

    :param indices: state coordinates ``j``.
    :param tangent_indices: tangent indices of the coordinates; ``None`` means ``indices``.
    :param ndx: tangent size; ``None`` means ``nx``.
    :raises ValueError: on invalid indices.
    """

    def __init__(self, indices: ArrayLike, tangent_indices: ArrayLike | None = None, ndx: int | None = None) -> None:
        super().__init__(indices, tangent_indices, ndx)

    @property
    def size(self) -> int:
        """One feature per index."""
        return len(self._indices)

    @property
    def labels(self) -> tuple[str, ...]:
        """``x_j`` per index."""
        return tuple(f"x{j}" for j in self._indices)

    def value(self, X: Array, U: Array) -> Array:
        """The selected coordinates, batched: ``[..., T + 1, k]``.

        :param X: states ``[..., T + 1, nx]``.
        :param U: controls ``[..., T, nu]`` (unused).
        :return: values ``[..., T + 1, k]``.
        """
        Xa, _ = check_trajectory(X, U)
        self._check_nx(Xa.shape[-1])
        return np.array(Xa[..., list(self._indices)])

    def evaluate(self, X: Array, U: Array) -> FeatureDerivatives:
        """Coordinates and their (unit) gradients; all Hessians are zero.

        :param X: states ``[T + 1, nx]``.
        :param U: controls ``[T, nu]``.
        :return: the derivative block.
        """
        Xa, _, T, ndx, nu = self._dims(X, U)
        out = _zeros(T, self.size, ndx, nu)
        out.f[:] = Xa[:, list(self._indices)]
        out.fx[:, np.arange(self.size), np.array(self._tangent)] = 1.0
        return out

    def __repr__(self) -> str:
        return f"LinearState(indices={self._indices})"


def evaluate_features(
    features: Sequence[Feature], X: Array, U: Array, ndx: int | None = None, nu: int | None = None
) -> FeatureDerivatives:
    """Evaluate and validate several feature blocks and stack them along the feature axis.

    :param features: the feature objects (at least one).
    :param X: states ``[T + 1, nx]``.
    :param U: controls ``[T, nu]``.
    :param ndx: tangent state size the derivatives must have; ``None`` takes it from the first block's
        ``fx`` (every other block must agree).
    :param nu: control size; ``None`` takes it from ``U``.
    :return: the stacked block with ``k = sum of the sizes``.
    :raises ValueError: if ``features`` is empty or a feature returns malformed output.
    """
    if len(features) == 0:
        raise ValueError("need at least one feature")
    T, nu_U = np.shape(U)[0], np.shape(U)[-1]
    nu = nu_U if nu is None else nu
    parts = []
    for feat in features:
        out = feat.evaluate(X, U)
        if ndx is None:
            fx = out.fx if isinstance(out, FeatureDerivatives) else None
            ndx = int(fx.shape[-1]) if isinstance(fx, np.ndarray) and fx.ndim == 3 else int(np.shape(X)[-1])
        parts.append(check_feature_output(feat, out, T, ndx, nu))
    return FeatureDerivatives.concatenate(parts)


def feature_labels(features: Sequence[Feature]) -> tuple[str, ...]:
    """All scalar feature labels, in weight order, each prefixed by its block's index.

    :param features: the feature objects.
    :return: ``"<block>:<label>"`` per scalar feature.
    """
    return tuple(f"{i}:{label}" for i, feat in enumerate(features) for label in feat.labels)


# ---------------------------------------------------------------------------------------------- demo batches
@dataclass
class FeatureBatch:
    """Feature derivatives along one :class:`~sb3_gps.ioc.likelihood.DemoBatch`, feature axis after time.

    Laid out like the tangents of :func:`~sb3_gps.ioc.likelihood.laplace_jvp`, so for a linear cost the
    Appendix A directions of the weights are exactly these arrays.

    :param batch: the demos.
    :param fx: state gradients ``[N, T + 1, K, ndx]``.
    :param fu: control gradients ``[N, T, K, nu]``.
    :param fxx: state Hessians ``[N, T + 1, K, ndx, ndx]``.
    :param fuu: control Hessians ``[N, T, K, nu, nu]``.
    :param fux: mixed Hessians ``[N, T, K, nu, ndx]``.
    """

    batch: DemoBatch
    fx: Array
    fu: Array
    fxx: Array
    fuu: Array
    fux: Array


def stack_features(features: Sequence[Feature], batch: DemoBatch) -> FeatureBatch:
    """Evaluate feature blocks along every demo of a batch and stack them.

    :param features: the feature blocks.
    :param batch: the demos.
    :return: the stacked derivatives.
    """
    ndx, nu = batch.A.shape[-1], batch.B.shape[-1]
    per_demo = [evaluate_features(features, batch.X[n], batch.U[n], ndx, nu) for n in range(batch.size)]
    return FeatureBatch(
        batch=batch,
        fx=np.stack([d.fx for d in per_demo]),
        fu=np.stack([d.fu for d in per_demo]),
        fxx=np.stack([d.fxx for d in per_demo]),
        fuu=np.stack([d.fuu for d in per_demo]),
        fux=np.stack([d.fux for d in per_demo]),
    )
