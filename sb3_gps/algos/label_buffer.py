"""The aggregated training data of a DAgger-style GPS run: observations labelled with a teacher's local Gaussian.

Each row is one visited state: the policy's observation there, the teacher's mean action and the precision
(inverse covariance) of its local Gaussian ``N(mean, precision^-1)``. Rows are aggregated over iterations,
as DAgger aggregates, up to a capacity beyond which the oldest rows are dropped (so a long run's memory
stays bounded).
"""

from __future__ import annotations

import numpy as np

from sb3_gps.dynamics.base import Array
from sb3_gps.trajopt.backward_pass import positive_definite_steps, symmetrize


class LabelBuffer:
    """Teacher-labelled observations, aggregated over iterations, oldest dropped beyond ``capacity``.

    :param obs_dim: observation size.
    :param action_dim: action size ``nu``.
    :param capacity: maximum number of rows kept.
    :raises ValueError: for non-positive sizes.
    """

    def __init__(self, obs_dim: int, action_dim: int, capacity: int) -> None:
        if obs_dim < 1 or action_dim < 1 or capacity < 1:
            raise ValueError(f"obs_dim, action_dim and capacity must be >= 1, got {obs_dim}, {action_dim}, {capacity}")
        self.obs_dim = int(obs_dim)
        self.action_dim = int(action_dim)
        self.capacity = int(capacity)
        self.obs = np.zeros((0, self.obs_dim))
        self.mean = np.zeros((0, self.action_dim))
        self.precision = np.zeros((0, self.action_dim, self.action_dim))
        self.iteration = np.zeros(0, dtype=np.int64)

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    def add(self, obs: Array, mean: Array, precision: Array, iteration: int) -> int:
        """Append rows, keeping only the finite ones with a symmetric positive-definite precision.

        :param obs: observations ``[N, obs_dim]``.
        :param mean: teacher mean actions ``[N, nu]``.
        :param precision: teacher precisions ``[N, nu, nu]``.
        :param iteration: the GPS iteration that collected them.
        :return: the number of rows rejected as non-finite or not positive definite.
        :raises ValueError: on inconsistent shapes.
        """
        obs = np.asarray(obs, dtype=np.float64)
        mean = np.asarray(mean, dtype=np.float64)
        precision = np.asarray(precision, dtype=np.float64)
        n = obs.shape[0] if obs.ndim == 2 else -1
        if (
            obs.shape != (n, self.obs_dim)
            or mean.shape != (n, self.action_dim)
            or precision.shape != (n, self.action_dim, self.action_dim)
        ):
            raise ValueError(
                f"labels must be obs [N, {self.obs_dim}], mean [N, {self.action_dim}], precision "
                f"[N, {self.action_dim}, {self.action_dim}]; got {obs.shape}, {mean.shape}, {precision.shape}"
            )
        # A target weighted by an indefinite matrix would reward moving away from it.
        sym = symmetrize(precision)
        ok = np.all(np.isfinite(obs), axis=1) & np.all(np.isfinite(mean), axis=1) & positive_definite_steps(sym)
        self.obs = np.concatenate([self.obs, obs[ok]])[-self.capacity :]
        self.mean = np.concatenate([self.mean, mean[ok]])[-self.capacity :]
        self.precision = np.concatenate([self.precision, sym[ok]])[-self.capacity :]
        self.iteration = np.concatenate([self.iteration, np.full(int(ok.sum()), int(iteration))])[-self.capacity :]
        return int(n - ok.sum())

    def precision_ceiling(self, ratio: float | None) -> float:
        """The largest precision eigenvalue a label keeps: ``ratio`` times the median eigenvalue over the buffer.

        :param ratio: the multiple of the median; ``None`` or ``inf``: no ceiling.
        :return: the ceiling (``inf`` without one or for an empty buffer).
        """
        if ratio is None or not np.isfinite(ratio) or len(self) == 0:
            return float("inf")
        return float(ratio * np.median(np.linalg.eigvalsh(self.precision)))

    def to_arrays(self) -> dict[str, Array]:
        """The rows as named arrays (for the model's saved state; the iterations as floats, as the store keeps
        every array)."""
        return {
            "obs": self.obs,
            "mean": self.mean,
            "precision": self.precision,
            "iteration": self.iteration.astype(np.float64),
        }

    def load_arrays(self, arrays: dict[str, Array]) -> None:
        """Replace the rows with ones saved by :meth:`to_arrays`.

        :param arrays: the saved arrays.
        :raises ValueError: if their shapes do not fit this buffer.
        """
        obs, mean, precision = arrays["obs"], arrays["mean"], arrays["precision"]
        n = obs.shape[0]
        if obs.shape[1:] != (self.obs_dim,) or mean.shape != (n, self.action_dim) or precision.shape[0] != n:
            raise ValueError("saved labels do not match this model's observation and action sizes")
        self.obs = np.asarray(obs, dtype=np.float64)
        self.mean = np.asarray(mean, dtype=np.float64)
        self.precision = np.asarray(precision, dtype=np.float64)
        self.iteration = np.asarray(arrays["iteration"], dtype=np.int64)


def cap_precision(precision: Array, ceiling: float) -> Array:
    """Symmetric precisions with their eigenvalues clipped at ``ceiling`` (eigenvectors kept).

    A replanning teacher's local Gaussian is now and then almost deterministic in one direction (on the
    Walker2d-v5 long run 18 of 3049 labels had a precision trace 100 to 10^8 times the median). Weighted by its raw
    precision, one such label outweighs all the others together, in the fit and in the closed-form policy
    covariance; clipping keeps the thesis' weighting for every ordinary label and bounds the outliers.

    :param precision: ``[N, nu, nu]`` symmetric; rows that are not finite are returned as they are (the
        callers drop them).
    :param ceiling: the largest eigenvalue kept (``inf``: returned unchanged).
    :return: the capped precisions, same shape.
    :raises ValueError: if ``ceiling`` is not positive.
    """
    if not ceiling > 0.0:
        raise ValueError(f"the precision ceiling must be > 0, got {ceiling}")
    if not np.isfinite(ceiling):
        return precision
    finite = np.all(np.isfinite(precision), axis=(1, 2))
    w, V = np.linalg.eigh(precision[finite])
    over = np.any(w > ceiling, axis=1)
    if not np.any(over):
        return precision
    capped = precision.copy()
    rows = np.flatnonzero(finite)[over]
    capped[rows] = np.einsum("nij,nj,nkj->nik", V[over], np.minimum(w[over], ceiling), V[over])
    return capped
