"""The torque-controlled planar robot arm of thesis §4.6 with ``n`` links (state dimension ``2 n``).

Dynamics (:class:`ArmDynamics`): a simplified, decoupled arm in the horizontal plane (no gravity), where
each joint is a damped double integrator driven by its own torque, stepped with semi-implicit Euler::

    omega_{t+1} = (1 - dt * damping) * omega_t + dt * gain * sat(u_t)
    q_{t+1}     = q_t + dt * omega_{t+1}

``q`` are the relative joint angles (not wrapped), ``omega`` their velocities and ``gain`` the angular
acceleration of a joint at full normalized torque ``|u_i| = 1``. The joint-space dynamics are linear; all of
the task's nonlinearity is in the forward kinematics the cost is evaluated through
(:class:`PlanarArmKinematics`): ``n`` equal links of total length 1 with the base
at the origin. The true cost is the trough-and-peaks layout at the end effector plus ``w_u |u|^2``::

    trough at (0.5, 0), peaks at (0.5 ± 0.25, ± 0.25), every Gaussian with standard deviation 0.15

which the 5x5 end-effector grid over ``[0, 1] x [-0.5, 0.5]`` represents exactly. Episodes start at rest
with joint angles uniform in ``[-pi, pi)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.dynamics.analytic import LinearDynamics
from sb3_gps.dynamics.base import Array
from sb3_gps.envs.base import TroughPeaksEnv
from sb3_gps.envs.point_features import EndEffectorPosition, EndEffectorRBF, check_states
from sb3_gps.envs.trough_peaks import TroughPeaksLayout
from sb3_gps.ioc.features import Feature


class PlanarArmKinematics:
    """Forward kinematics of a planar serial arm whose relative joint angles are the first ``n`` state entries.

    Link ``i`` has absolute angle ``phi_i = q_0 + ... + q_i`` and the end effector is
    ``p = base + sum_i l_i (cos phi_i, sin phi_i)``. Since ``phi_i`` depends on ``q_j`` for ``j <= i``::

        dp / dq_j         = sum_{i >= j} l_i (-sin phi_i, cos phi_i)
        d^2p / dq_j dq_k  = -sum_{i >= max(j, k)} l_i (cos phi_i, sin phi_i)

    Entries of the state after the angles (velocities) do not move the end effector.

    :param link_lengths: the ``n`` link lengths (positive).
    :param nx: state size (at least ``n``); default ``2 n`` (angles and velocities).
    :param base: position of the first joint, default the origin.
    :raises ValueError: on non-positive lengths or a state too small for the angles.
    """

    def __init__(self, link_lengths: ArrayLike, nx: int | None = None, base: ArrayLike = (0.0, 0.0)) -> None:
        lengths = np.atleast_1d(np.asarray(link_lengths, dtype=np.float64))
        if lengths.ndim != 1 or lengths.size < 1 or np.any(~np.isfinite(lengths)) or np.any(lengths <= 0.0):
            raise ValueError(f"link_lengths must be positive and finite, got {link_lengths!r}")
        n = lengths.size
        nx = 2 * n if nx is None else int(nx)
        if nx < n:
            raise ValueError(f"the state (nx={nx}) must hold the {n} joint angles")
        b = np.asarray(base, dtype=np.float64)
        if b.shape != (2,) or not np.all(np.isfinite(b)):
            raise ValueError(f"base must be a finite planar point, got {base!r}")
        self._lengths = lengths
        self._nx = nx
        self._base = b

    @property
    def nx(self) -> int:
        """State size."""
        return self._nx

    @property
    def n_links(self) -> int:
        """Number of links (and joint angles)."""
        return int(self._lengths.size)

    @property
    def link_lengths(self) -> Array:
        """Link lengths ``[n]``."""
        return self._lengths.copy()

    @property
    def reach(self) -> float:
        """Distance from the base to the fully stretched end effector."""
        return float(np.sum(self._lengths))

    def joint_positions(self, X: Array) -> Array:
        """Positions of the base, every joint and the end effector, batched.

        :param X: states ``[..., nx]``.
        :return: points ``[..., n + 1, 2]`` (base first, end effector last).
        """
        phi = np.cumsum(check_states(X, self._nx)[..., : self.n_links], axis=-1)
        seg = self._lengths * np.stack([np.cos(phi), np.sin(phi)], axis=-1).swapaxes(-1, -2)  # [..., 2, n]
        cum = np.cumsum(seg, axis=-1).swapaxes(-1, -2)  # [..., n, 2]
        start = np.broadcast_to(np.zeros(2), cum.shape[:-2] + (1, 2))
        return self._base + np.concatenate([start, cum], axis=-2)

    def points(self, X: Array) -> Array:
        """End-effector positions, batched.

        :param X: states ``[..., nx]``.
        :return: points ``[..., 2]``.
        """
        phi = np.cumsum(check_states(X, self._nx)[..., : self.n_links], axis=-1)
        return self._base + np.stack([np.cos(phi) @ self._lengths, np.sin(phi) @ self._lengths], axis=-1)

    def derivatives(self, X: Array) -> tuple[Array, Array, Array]:
        """End-effector positions with exact Jacobians and Hessians w.r.t. the state.

        :param X: states ``[N, nx]``.
        :return: ``P[N, 2]``, ``J[N, 2, nx]``, ``H[N, 2, nx, nx]``.
        """
        Xa = check_states(X, self._nx)
        N, n = Xa.shape[0], self.n_links
        phi = np.cumsum(Xa[:, :n], axis=1)
        c, s = self._lengths * np.cos(phi), self._lengths * np.sin(phi)  # per-link contributions [N, n]
        # Tail sums over links i >= j: reverse cumulative sums.
        c_tail = np.cumsum(c[:, ::-1], axis=1)[:, ::-1]
        s_tail = np.cumsum(s[:, ::-1], axis=1)[:, ::-1]
        J = np.zeros((N, 2, self._nx))
        J[:, 0, :n] = -s_tail
        J[:, 1, :n] = c_tail
        jk = np.maximum.outer(np.arange(n), np.arange(n))  # the tail starts at max(j, k)
        H = np.zeros((N, 2, self._nx, self._nx))
        H[:, 0, :n, :n] = -c_tail[:, jk]
        H[:, 1, :n, :n] = -s_tail[:, jk]
        P = self._base + np.stack([np.sum(c, axis=1), np.sum(s, axis=1)], axis=-1)
        return P, J, H

    def __repr__(self) -> str:
        return f"PlanarArmKinematics(link_lengths={self._lengths.tolist()}, nx={self._nx}, base={self._base.tolist()})"


class ArmDynamics(LinearDynamics):
    """Decoupled damped double integrators per joint (module docstring), state ``[q_0..q_{n-1}, omega_0..]``.

    :param n_links: number of joints ``n`` (at least 1).
    :param dt: time step [s] (positive).
    :param gain: angular acceleration at full normalized torque [rad/s^2] (positive).
    :param damping: viscous damping rate [1/s], with ``0 <= dt * damping < 1``.
    :raises ValueError: on out-of-range constants.
    """

    def __init__(self, n_links: int, dt: float, gain: float, damping: float) -> None:
        n = int(n_links)
        if n < 1:
            raise ValueError(f"n_links must be >= 1, got {n_links}")
        if not (dt > 0.0 and gain > 0.0 and damping >= 0.0 and dt * damping < 1.0):
            raise ValueError(f"need dt > 0, gain > 0 and 0 <= dt * damping < 1, got {dt}, {gain}, {damping}")
        keep = 1.0 - dt * damping
        eye = np.eye(n)
        A = np.block([[eye, dt * keep * eye], [np.zeros((n, n)), keep * eye]])
        B = np.vstack([dt * dt * gain * eye, dt * gain * eye])
        super().__init__(A, B, control_bounds=(-1.0, 1.0))
        self.n_links, self.dt, self.gain, self.damping = n, float(dt), float(gain), float(damping)

    def __repr__(self) -> str:
        return f"ArmDynamics(n_links={self.n_links}, dt={self.dt:g}, gain={self.gain:g}, damping={self.damping:g})"


class RobotArmEnv(TroughPeaksEnv):
    """The §4.6 ``n``-link robot arm reaching task (``sb3_gps/RobotArm-v0``).

    State and observation: ``[q (n), omega (n)]``. Action: normalized joint torques ``[n]`` in ``[-1, 1]``.

    :param n_links: number of links, 2 to 8 (the range of §4.6.3).
    :param horizon: steps per episode, default 25.
    :param dt: time step [s], default 0.1.
    :param gain: angular acceleration at full torque [rad/s^2], default 40.
    :param damping: joint damping rate [1/s], default 2.
    :param action_weight: weight ``w_u`` of ``|u|^2``, default 3; with it (and ``gain``) the optimal reaching
        torques stay near or below half the limit, so optima are interior (as §4.2's Laplace approximation
        assumes).
    :param max_velocity: half-width of the joint-velocity range the discretized methods cover [rad/s],
        default 6 (optimal reaches peak at about 5).
    :raises ValueError: if ``n_links`` is outside 2..8 or a constant is out of range.
    """

    def __init__(
        self,
        n_links: int = 2,
        horizon: int = 25,
        dt: float = 0.1,
        gain: float = 40.0,
        damping: float = 2.0,
        action_weight: float = 3.0,
        max_velocity: float = 6.0,
    ) -> None:
        if not 2 <= int(n_links) <= 8:
            raise ValueError(f"n_links must be between 2 and 8, got {n_links}")
        if not np.isfinite(max_velocity) or max_velocity <= 0.0:
            raise ValueError(f"max_velocity must be positive and finite, got {max_velocity}")
        n = int(n_links)
        kinematics = PlanarArmKinematics(np.full(n, 1.0 / n), nx=2 * n)
        layout = TroughPeaksLayout(center=(0.5, 0.0), spacing=0.25, width=0.15)
        super().__init__(ArmDynamics(n, dt, gain, damping), kinematics, layout, action_weight, horizon)
        self.n_links = n
        self.kinematics = kinematics
        self.max_velocity = float(max_velocity)

    def _grid_feature(self) -> Feature:
        lay = self.layout
        return EndEffectorRBF(self.kinematics, lay.grid_lower, lay.grid_upper, num=5, width=lay.width)

    def _position_feature(self) -> Feature:
        return EndEffectorPosition(self.kinematics)

    def state_bounds(self) -> tuple[Array, Array, np.ndarray[Any, np.dtype[np.bool_]]]:
        """Periodic joint angles over ``[-pi, pi)`` and velocities in ``[-max_velocity, max_velocity]``.

        :return: ``(lower[2n], upper[2n], periodic[2n])``.
        """
        n = self.n_links
        lower = np.concatenate([np.full(n, -np.pi), np.full(n, -self.max_velocity)])
        upper = np.concatenate([np.full(n, np.pi), np.full(n, self.max_velocity)])
        return lower, upper, np.concatenate([np.ones(n, dtype=bool), np.zeros(n, dtype=bool)])

    @property
    def value_iteration_feasible(self) -> bool:
        """Only for 2 links: a grid over the ``2 n``-dimensional state grows as ``(24 * 9)^n``."""
        return self.n_links <= 2

    @property
    def default_action_levels(self) -> int:
        """5 torque levels per joint (``-1, -0.5, 0, 0.5, 1``)."""
        return 5

    def default_grid_shape(self) -> tuple[int, ...]:
        """24 angles (15 degrees apart) and 9 velocities per joint.

        :return: ``(24,) * n + (9,) * n``.
        """
        return (24,) * self.n_links + (9,) * self.n_links

    def sample_initial_states(self, rng: np.random.Generator, n: int) -> Array:
        """Starts at rest with joint angles uniform in ``[-pi, pi)``.

        :param rng: the random generator.
        :param n: number of states.
        :return: states ``[n, 2 n_links]``.
        """
        q = rng.uniform(-np.pi, np.pi, size=(int(n), self.n_links))
        return np.concatenate([q, np.zeros_like(q)], axis=1)
