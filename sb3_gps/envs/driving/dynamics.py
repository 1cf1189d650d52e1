"""The ego car: a continuous second-order system with 6 states and 2 actions (thesis §4.6.4).

State ``x = [px, py, theta, v, omega, t]`` (SI units): planar position [m] (``px`` along the road, ``py``
across it), heading [rad] from the road direction, speed [m/s], yaw rate [rad/s] and time [s]. Actions
``u = [gas, steer]``, normalized to ``[-1, 1]`` and saturated there: ``gas`` accelerates (positive) or
brakes (negative) at up to ``accel`` [m/s^2], ``steer`` drives the yaw rate towards
``steer_rate * steer`` [rad/s] with time constant ``1 / yaw_damping``. Semi-implicit Euler with step
``dt`` [s]::

    v'     = v + dt * accel * sat(gas)
    omega' = (1 - dt * yaw_damping) * omega + dt * yaw_damping * steer_rate * sat(steer)
    theta' = theta + dt * omega'
    px'    = px + dt * v' * cos(theta')
    py'    = py + dt * v' * sin(theta')
    t'     = t + dt

Angles are not wrapped (the state space is Euclidean). :meth:`DrivingDynamics.linearize` returns the exact
Jacobians of this transition (the control columns are zero where a control lies strictly outside its
limits, as in :mod:`sb3_gps.dynamics.analytic`).
"""

from __future__ import annotations

import numpy as np

from sb3_gps.dynamics.base import Array, EuclideanStateMixin, StepRolloutMixin

PX, PY, THETA, V, OMEGA, TIME = range(6)
"""Indices of the state coordinates."""
GAS, STEER = range(2)
"""Indices of the action coordinates."""
STATE_LABELS = ("px [m]", "py [m]", "theta [rad]", "v [m/s]", "omega [rad/s]", "t [s]")
ACTION_LABELS = ("gas/brake [-1, 1]", "steer [-1, 1]")


class DrivingDynamics(EuclideanStateMixin, StepRolloutMixin):
    """The ego car's dynamics (module docstring); follows the :class:`~sb3_gps.dynamics.base.Dynamics` protocol.

    :param dt: time step [s], default 0.1.
    :param accel: acceleration at full gas or brake [m/s^2], default 5.
    :param steer_rate: steady yaw rate at full steering [rad/s], default 0.25.
    :param yaw_damping: yaw-rate response rate [1/s], default 4; needs ``dt * yaw_damping < 1``.
    :raises ValueError: on non-positive or inconsistent constants.
    """

    def __init__(self, dt: float = 0.1, accel: float = 5.0, steer_rate: float = 0.25, yaw_damping: float = 4.0) -> None:
        values = (dt, accel, steer_rate, yaw_damping)
        if not all(np.isfinite(v) and v > 0.0 for v in values) or dt * yaw_damping >= 1.0:
            raise ValueError(
                f"need positive finite dt, accel, steer_rate, yaw_damping with dt * yaw_damping < 1, got {values}"
            )
        self.dt, self.accel, self.steer_rate, self.yaw_damping = (float(v) for v in values)
        self._bounds = (-np.ones(2), np.ones(2))

    @property
    def nx(self) -> int:
        """6 states."""
        return 6

    @property
    def ndx(self) -> int:
        """6 (Euclidean)."""
        return 6

    @property
    def nu(self) -> int:
        """2 actions."""
        return 2

    @property
    def control_bounds(self) -> tuple[Array, Array]:
        """``([-1, -1], [1, 1])``: actions saturate there."""
        return self._bounds[0].copy(), self._bounds[1].copy()

    def step(self, x: Array, u: Array) -> Array:
        """One transition, batched: ``x[..., 6], u[..., 2] -> x'[..., 6]``.

        :param x: states.
        :param u: actions (saturated at ``[-1, 1]``).
        :return: next states.
        :raises ValueError: on wrong trailing sizes.
        """
        xa = np.asarray(x, dtype=np.float64)
        ua = np.asarray(u, dtype=np.float64)
        if xa.ndim < 1 or xa.shape[-1] != 6 or ua.ndim < 1 or ua.shape[-1] != 2:
            raise ValueError(f"expected x[..., 6] and u[..., 2], got {xa.shape} and {ua.shape}")
        us = np.clip(ua, -1.0, 1.0)
        dt = self.dt
        v1 = xa[..., V] + dt * self.accel * us[..., GAS]
        w1 = (1.0 - dt * self.yaw_damping) * xa[..., OMEGA] + dt * self.yaw_damping * self.steer_rate * us[..., STEER]
        th1 = xa[..., THETA] + dt * w1
        batch = np.broadcast_shapes(xa.shape[:-1], ua.shape[:-1])
        out = np.empty(batch + (6,))
        out[..., PX] = xa[..., PX] + dt * v1 * np.cos(th1)
        out[..., PY] = xa[..., PY] + dt * v1 * np.sin(th1)
        out[..., THETA] = th1
        out[..., V] = v1
        out[..., OMEGA] = w1
        out[..., TIME] = xa[..., TIME] + dt
        return out

    def linearize(self, X: Array, U: Array, eps: float = 1e-6, centered: bool = False) -> tuple[Array, Array]:
        """Exact Jacobians of :meth:`step` along a trajectory.

        :param X: states ``[T + 1, 6]`` or ``[T, 6]``.
        :param U: actions ``[T, 2]``.
        :param eps: ignored (no finite differences).
        :param centered: ignored.
        :return: ``A[T, 6, 6]`` and ``B[T, 6, 2]``.
        :raises ValueError: on inconsistent shapes.
        """
        Xa = np.asarray(X, dtype=np.float64)
        Ua = np.asarray(U, dtype=np.float64)
        if Ua.ndim != 2 or Ua.shape[1] != 2:
            raise ValueError(f"U must have shape [T, 2], got {Ua.shape}")
        T = Ua.shape[0]
        if Xa.ndim != 2 or Xa.shape[1] != 6 or Xa.shape[0] not in (T, T + 1):
            raise ValueError(f"X must have shape [T+1 or T, 6] with T={T}, got {Xa.shape}")
        Xa = Xa[:T]
        dt = self.dt
        keep = 1.0 - dt * self.yaw_damping
        active = (Ua >= -1.0) & (Ua <= 1.0)  # saturated controls strictly outside have no effect
        us = np.clip(Ua, -1.0, 1.0)
        dv_du = dt * self.accel * active[:, GAS]
        dw_du = dt * self.yaw_damping * self.steer_rate * active[:, STEER]
        v1 = Xa[:, V] + dt * self.accel * us[:, GAS]
        w1 = keep * Xa[:, OMEGA] + dt * self.yaw_damping * self.steer_rate * us[:, STEER]
        th1 = Xa[:, THETA] + dt * w1
        c, s = np.cos(th1), np.sin(th1)
        A = np.zeros((T, 6, 6))
        B = np.zeros((T, 6, 2))
        # v', omega', theta', t'
        A[:, V, V] = 1.0
        A[:, OMEGA, OMEGA] = keep
        A[:, THETA, THETA] = 1.0
        A[:, THETA, OMEGA] = dt * keep
        A[:, TIME, TIME] = 1.0
        B[:, V, GAS] = dv_du
        B[:, OMEGA, STEER] = dw_du
        B[:, THETA, STEER] = dt * dw_du
        # px' = px + dt v' cos(theta'), py' = py + dt v' sin(theta'); d theta' = d theta + dt d omega'
        for row, trig, dtrig in ((PX, c, -s), (PY, s, c)):
            A[:, row, row] = 1.0
            A[:, row, V] = dt * trig
            A[:, row, THETA] = dt * v1 * dtrig
            A[:, row, OMEGA] = dt * v1 * dtrig * dt * keep
            B[:, row, GAS] = dt * trig * dv_du
            B[:, row, STEER] = dt * v1 * dtrig * dt * dw_du
        return A, B

    def __repr__(self) -> str:
        return (
            f"DrivingDynamics(dt={self.dt:g}, accel={self.accel:g}, steer_rate={self.steer_rate:g}, "
            f"yaw_damping={self.yaw_damping:g})"
        )
