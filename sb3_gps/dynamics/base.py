"""The dynamics protocol shared by MuJoCo envs, analytic test systems and the IOC tasks.

States ``x`` live in a representation of size ``nx`` (for MuJoCo: qpos, qvel, act). Deviations,
Jacobians and every derivative the optimizers use live in the tangent space of size ``ndx``
(for MuJoCo: ``2*nv + na``; quaternions contribute 3 tangent dimensions). For Euclidean systems
``nx == ndx`` and :meth:`Dynamics.state_diff` is plain subtraction.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@runtime_checkable
class Dynamics(Protocol):
    """Deterministic discrete-time dynamics ``x_{t+1} = f(x_t, u_t)``.

    Every method is batched over leading dimensions unless stated otherwise.
    """

    @property
    def nx(self) -> int:
        """Size of the state representation."""
        ...

    @property
    def ndx(self) -> int:
        """Size of the tangent space in which deviations and Jacobians live."""
        ...

    @property
    def nu(self) -> int:
        """Number of controls."""
        ...

    @property
    def control_bounds(self) -> tuple[Array, Array] | None:
        """``(lower, upper)`` control limits, or ``None`` if the controls are unbounded."""
        ...

    def step(self, x: Array, u: Array) -> Array:
        """One transition, batched over leading dims: ``x[..., nx], u[..., nu] -> x_next[..., nx]``."""
        ...

    def rollout(self, x0: Array, U: Array) -> Array:
        """Open-loop rollout ``x0[nx], U[T, nu] -> X[T+1, nx]``."""
        ...

    def linearize(
        self, X: Array, U: Array, eps: float = 1e-6, centered: bool = False
    ) -> tuple[Array, Array]:
        """Jacobians along a trajectory: ``X[T+1 or T, nx], U[T, nu] -> A[T, ndx, ndx], B[T, ndx, nu]``."""
        ...

    def state_diff(self, x_ref: Array, x: Array) -> Array:
        """Tangent-space deviation ``x ⊖ x_ref`` (batched): ``[..., nx] -> [..., ndx]``."""
        ...

    def state_add(self, x: Array, dx: Array) -> Array:
        """Tangent-space retraction ``x ⊕ dx`` (batched): ``[..., nx], [..., ndx] -> [..., nx]``."""
        ...

    def rollout_feedback(
        self, x0: Array, policy: FeedbackPolicy | Sequence[FeedbackPolicy], noise: Array | None = None
    ) -> tuple[Array, Array]:
        """Closed-loop rollout of a feedback policy, batched over the leading dims of ``x0``.

        For ``t`` in ``range(policy.horizon)`` the policy is called for the batch (or for blocks of its
        rows, see :class:`FeedbackPolicy`), ``u_t = policy.act(t, X_t, noise_t)``, and the system steps
        with ``u_t``.

        :param x0: initial states ``[..., nx]``.
        :param policy: the :class:`FeedbackPolicy` to run, or one policy per trajectory of a flat batch
            ``x0[N, nx]`` (e.g. one line-search candidate each).
        :param noise: standard-normal action noise ``[..., T, nu]`` handed to the policy (``noise[..., t, :]``
            at step ``t``), or ``None``.
        :return: states ``X[..., T + 1, nx]`` and the commanded controls ``U[..., T, nu]``.
        """
        ...


@runtime_checkable
class NoisyMotors(Protocol):
    """An env whose actuators add noise to the commanded action (e.g. the thesis models,
    :mod:`sb3_gps.envs.thesis_models`); :class:`~sb3_gps.dynamics.mujoco.MujocoDynamics` reads it so that the
    GPS classes' sample rollouts see the same noise as ``env.step``."""

    @property
    def motor_noise_std(self) -> Array:
        """Standard deviation ``[nu]`` of the Gaussian noise added to each commanded action (control units)."""
        ...


@runtime_checkable
class ControlDifferencePreference(Protocol):
    """An env that chooses how finite differences treat a control at its clamped upper bound (e.g. the thesis
    models, :mod:`sb3_gps.envs.thesis_models`); :class:`~sb3_gps.dynamics.mujoco.MujocoDynamics` follows it
    unless its own ``inward_control_differences`` argument is given."""

    @property
    def inward_control_differences(self) -> bool:
        """``True``: difference a control at its upper bound into the box; ``False``: the clamped (zero)
        difference there."""
        ...


@runtime_checkable
class FeedbackPolicy(Protocol):
    """A time-indexed feedback policy ``u_t = pi_t(x_t, noise_t)`` over a fixed number of steps.

    Batch rows are independent: the action of row ``i`` depends only on ``t``, ``x[i]`` and ``noise[i]``.
    Multithreaded dynamics rely on this and call :meth:`act` on blocks of rows, from several threads at
    once (on disjoint rows). A policy that acts on one state at a time (e.g. MPC) is only ever given a
    batch of one.
    """

    @property
    def horizon(self) -> int:
        """Number of time steps ``T`` the policy acts for."""
        ...

    def act(self, t: int, x: Array, noise: Array | None = None) -> Array:
        """The control at step ``t``, batched over leading dims: ``x[..., nx] -> u[..., nu]``.

        :param t: time step, ``0 <= t < horizon``.
        :param x: states ``[..., nx]``.
        :param noise: standard-normal noise ``[..., nu]`` for stochastic policies, or ``None`` for the mean.
        :return: controls ``[..., nu]``.
        """
        ...


def as_policy_list(policy: FeedbackPolicy | Sequence[FeedbackPolicy], x0: Array) -> tuple[list[FeedbackPolicy], bool]:
    """Normalize the ``policy`` argument of ``rollout_feedback``.

    :param policy: one policy for the whole batch, or a sequence of policies, one per trajectory.
    :param x0: the initial states ``[..., nx]`` it will run from.
    :return: ``(policies, per_trajectory)``: ``[policy], False`` or the list of per-trajectory policies and
        ``True``.
    :raises ValueError: if a sequence is empty, does not match a flat batch ``x0[N, nx]``, or mixes
        horizons.
    """
    if isinstance(policy, FeedbackPolicy):
        return [policy], False
    policies = list(policy)
    if not policies:
        raise ValueError("rollout_feedback got an empty sequence of policies")
    if x0.ndim != 2 or x0.shape[0] != len(policies):
        raise ValueError(
            f"one policy per trajectory needs x0 of shape [N={len(policies)}, nx], got {x0.shape}"
        )
    if len({int(p.horizon) for p in policies}) != 1:
        raise ValueError("per-trajectory policies must share one horizon")
    return policies, True


class _HasStep(Protocol):
    """What :class:`StepRolloutMixin` needs from the class it is mixed into."""

    @property
    def nu(self) -> int: ...

    def step(self, x: Array, u: Array) -> Array: ...

    def step_at(self, t: int, x: Array, u: Array) -> Array: ...


class EuclideanStateMixin:
    """``state_diff`` / ``state_add`` for Euclidean states (``nx == ndx``): plain subtraction and addition."""

    def state_diff(self, x_ref: Array, x: Array) -> Array:
        """``x - x_ref``, broadcast over leading dims.

        :param x_ref: reference states ``[..., nx]``.
        :param x: states ``[..., nx]``.
        :return: deviations ``[..., nx]``.
        """
        return np.asarray(x, dtype=np.float64) - np.asarray(x_ref, dtype=np.float64)

    def state_add(self, x: Array, dx: Array) -> Array:
        """``x + dx``, broadcast over leading dims.

        :param x: states ``[..., nx]``.
        :param dx: deviations ``[..., nx]``.
        :return: states ``[..., nx]``.
        """
        return np.asarray(x, dtype=np.float64) + np.asarray(dx, dtype=np.float64)


class StepRolloutMixin:
    """``rollout`` and ``rollout_feedback`` for simple systems, by looping over ``self.step_at``.

    ``step_at(t, x, u)`` defaults to ``self.step(x, u)``; time-varying systems override it (the rollouts
    pass the time index, :meth:`Dynamics.step` alone cannot know it).
    """

    def step_at(self: _HasStep, t: int, x: Array, u: Array) -> Array:
        """The transition at time ``t``; time-invariant systems ignore ``t``.

        :param t: time step.
        :param x: states ``[..., nx]``.
        :param u: controls ``[..., nu]``.
        :return: next states ``[..., nx]``.
        """
        return self.step(x, u)

    def rollout(self: _HasStep, x0: Array, U: Array) -> Array:
        """Open-loop rollout, batched: ``x0[..., nx], U[..., T, nu] -> X[..., T + 1, nx]``.

        :param x0: initial state(s) ``[..., nx]``.
        :param U: controls ``[..., T, nu]``; leading dims broadcast against those of ``x0``.
        :return: states ``[..., T + 1, nx]``.
        :raises ValueError: if ``U`` is not at least 2-D or has the wrong control size.
        """
        x0 = np.asarray(x0, dtype=np.float64)
        U = np.asarray(U, dtype=np.float64)
        if U.ndim < 2 or U.shape[-1] != self.nu:
            raise ValueError(f"U must have shape [..., T, nu={self.nu}], got {U.shape}")
        batch = np.broadcast_shapes(x0.shape[:-1], U.shape[:-2])
        x = np.broadcast_to(x0, batch + x0.shape[-1:])
        X = [x]
        for t in range(U.shape[-2]):
            x = self.step_at(t, x, U[..., t, :])
            X.append(x)
        return np.stack(X, axis=-2)

    def rollout_feedback(
        self: _HasStep, x0: Array, policy: FeedbackPolicy | Sequence[FeedbackPolicy], noise: Array | None = None
    ) -> tuple[Array, Array]:
        """Closed-loop rollout of ``policy`` (see :meth:`Dynamics.rollout_feedback`).

        :param x0: initial states ``[..., nx]``.
        :param policy: the policy, whose ``act(t, X_t, noise_t)`` is called once per step for the whole
            batch; or one policy per trajectory of a flat batch ``x0[N, nx]``.
        :param noise: standard-normal noise ``[..., T, nu]`` for the policy, or ``None``.
        :return: states ``[..., T + 1, nx]`` and commanded controls ``[..., T, nu]``.
        :raises ValueError: if ``noise`` does not have ``policy.horizon`` steps of size ``nu``, or the
            policies do not match the batch.
        """
        x0 = np.asarray(x0, dtype=np.float64)
        policies, per_trajectory = as_policy_list(policy, x0)
        if per_trajectory:
            return StepRolloutMixin._rollout_per_trajectory(self, x0, policies, noise)
        policy = policies[0]
        T = int(policy.horizon)
        batch = x0.shape[:-1]
        if noise is not None:
            noise = np.asarray(noise, dtype=np.float64)
            if noise.ndim < 2 or noise.shape[-2:] != (T, self.nu):
                raise ValueError(f"noise must have shape [..., T={T}, nu={self.nu}], got {noise.shape}")
            # Noise may carry the batch (e.g. many samples from one x0).
            batch = np.broadcast_shapes(batch, noise.shape[:-2])
        x = np.broadcast_to(x0, batch + x0.shape[-1:])
        X = [x]
        U = []
        for t in range(T):
            u = np.asarray(policy.act(t, x, None if noise is None else noise[..., t, :]), dtype=np.float64)
            u = np.broadcast_to(u, batch + (self.nu,))
            x = self.step_at(t, x, u)
            X.append(x)
            U.append(u)
        U_arr = np.stack(U, axis=-2) if U else np.zeros(batch + (0, self.nu))
        return np.stack(X, axis=-2), U_arr

    def _rollout_per_trajectory(
        self: _HasStep, x0: Array, policies: list[FeedbackPolicy], noise: Array | None
    ) -> tuple[Array, Array]:
        """Rollouts of ``x0[N, nx]`` with one policy per row, stepped in lockstep as one batch."""
        n = len(policies)
        T = int(policies[0].horizon)
        if noise is not None:
            noise = np.asarray(noise, dtype=np.float64)
            if noise.shape[-2:] != (T, self.nu) or noise.ndim not in (2, 3):
                raise ValueError(f"noise must have shape [N, T={T}, nu={self.nu}] or [T, nu], got {noise.shape}")
            noise = np.broadcast_to(noise, (n, T, self.nu))
        X = np.empty((n, T + 1, x0.shape[-1]))
        U = np.empty((n, T, self.nu))
        X[:, 0] = x0
        for t in range(T):
            for i, p in enumerate(policies):
                U[i, t] = p.act(t, X[i, t], None if noise is None else noise[i, t])
            X[:, t + 1] = self.step_at(t, X[:, t], U[:, t])
        return X, U
