"""The automatic temperature of the GPS algorithms: a cost scale chosen from the action spread it gives.

The trajectory objectives use ``cost / temperature``, so a soft-optimal distribution has action covariance
``temperature * Q_uu^{-1}``. The thesis leaves the scale of the locomotion costs to the user; with
``temperature=None`` the algorithms instead choose it so that the first initial distribution's median action
standard deviation is a given fraction of half the control range, and rescale every initial distribution's
covariance to match (:meth:`~sb3_gps.trajopt.controller.LinearGaussianController.scaled`: no second backward
pass). Benchmarks that plan a distribution outside an algorithm calibrate it with the same functions.
"""

from __future__ import annotations

import numpy as np

from sb3_gps.dynamics.base import Array
from sb3_gps.trajopt.controller import LinearGaussianController


def half_control_range(control_bounds: tuple[Array, Array] | None, nu: int) -> Array:
    """Half the width of each control's range, the unit of the action std settings.

    :param control_bounds: ``(lower[nu], upper[nu])`` or ``None`` (unbounded).
    :param nu: number of controls.
    :return: ``[nu]``; 1 for a control without a finite range.
    """
    lo, hi = control_bounds if control_bounds is not None else (-np.ones(nu), np.ones(nu))
    return np.asarray(0.5 * np.where(np.isfinite(hi - lo), hi - lo, 2.0), dtype=np.float64)


def temperature_factor_for_action_std(
    controller: LinearGaussianController, action_std: float, half_range: Array
) -> float:
    """The factor by which to multiply the temperature (and so the covariance) of a soft-optimal controller
    so that its median action standard deviation becomes ``action_std`` of half the control range.

    Scaling the temperature by ``s`` scales the covariance by ``s``, so the factor is
    ``(action_std / median_t,j(std_tj / half_range_j))^2``; pass it to
    :meth:`~sb3_gps.trajopt.controller.LinearGaussianController.scaled`.

    :param controller: the controller whose spread sets the scale.
    :param action_std: the wanted median action std, as a fraction of half the control range.
    :param half_range: half the control range ``[nu]`` (:func:`half_control_range`).
    :return: the factor.
    :raises ValueError: if ``action_std`` is not positive.
    """
    return temperature_factor_for_covariances(controller.cov, action_std, half_range)


def temperature_factor_for_covariances(cov: Array, action_std: float, half_range: Array) -> float:
    """:func:`temperature_factor_for_action_std` for action covariances ``[..., nu, nu]`` of any origin (e.g. a
    replanning teacher's local Gaussians at visited states).

    :param cov: action covariances, proportional to the temperature.
    :param action_std: the wanted median action std, as a fraction of half the control range.
    :param half_range: half the control range ``[nu]``.
    :return: the factor.
    :raises ValueError: if ``action_std`` is not positive or the covariances have no positive diagonal.
    """
    if not action_std > 0.0:
        raise ValueError(f"action_std must be positive, got {action_std}")
    std = np.sqrt(np.diagonal(np.asarray(cov, dtype=np.float64), axis1=-2, axis2=-1)) / half_range
    median = float(np.median(std))
    if not (median > 0.0 and np.isfinite(median)):
        raise ValueError(f"the covariances' median action std is {median}; cannot calibrate a temperature")
    return float((action_std / median) ** 2)
