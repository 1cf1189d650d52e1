"""Feedback gains that hold a nominal trajectory: TVLQR on a tracking cost, for guiding distributions.

A soft-optimal distribution's gains ``K`` come from the expansion of the task's cost. The locomotion cost is
flat in most of the state inside the health ranges (only velocity, height and pitch are penalized), so its
LQR has no reason to correct a leg's phase or a joint's drift until it shows in those terms, and on the
thesis walker a sample under motor noise drifts off its gait within about 100 steps. A tracking cost
penalizes every tangent coordinate's deviation from the nominal directly, the classic way to hold one.
Weighting the forward position keeps a time-indexed law in step with its nominal (a sample that lags behind
it meets its foot contacts late, which the law's time index cannot know), but a policy that sees neither that
position nor the time cannot copy such a pull, so the default leaves it free.

:class:`PlanarTrackingFeedback` weights a planar model's coordinate groups (``qpos = (x, z, pitch,
joints...)`` and ``qvel`` alike, the hopper's and walker's layout). The gains are the free-set LQR of that
cost on the nominal's own linearization (:func:`~sb3_gps.trajopt.backward_pass.backward_pass` with
``feedforward=False``, so controls that sit at a bound with the tracking pushing outward get no feedback).

:class:`GuidingPreference` is how a model declares the guiding distributions that suit its contacts; the
GPS classes read it with :func:`declared_guiding` when ``guiding_feedback="auto"`` and
``initial_action_std=None`` (``benchmarks/results/planning/README.md``, "Guiding distributions at the
thesis' motor noise").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from sb3_gps.trajopt.backward_pass import backward_pass

Array = NDArray[np.float64]


@dataclass(frozen=True)
class PlanarTrackingFeedback:
    """TVLQR gains of a diagonal tracking cost on a planar model's tangent state, by group of coordinates.

    The cost is ``sum_i w_i dx_i^2 + control |du|^2`` at every step, each ``w_i`` its coordinate's group weight.

    :param forward: weight of the forward position ``x``.
    :param root: of the root's height and pitch.
    :param joints: of the joint angles.
    :param forward_velocity: of the forward velocity.
    :param root_velocity: of the root's vertical and pitch velocities.
    :param joint_velocity: of the joint velocities.
    :param control: of the control deviation (``R = control * I``).
    :raises ValueError: for a negative weight or a control weight that is not positive.
    """

    forward: float = 0.0
    root: float = 3.0
    joints: float = 1.0
    forward_velocity: float = 1.0
    root_velocity: float = 0.3
    joint_velocity: float = 0.1
    control: float = 3.0

    def __post_init__(self) -> None:
        state = (self.forward, self.root, self.joints, self.forward_velocity, self.root_velocity, self.joint_velocity)
        if not all(w >= 0.0 and np.isfinite(w) for w in state):
            raise ValueError(f"tracking weights must be finite and >= 0, got {state}")
        if not (self.control > 0.0 and np.isfinite(self.control)):
            raise ValueError(f"the control weight must be positive and finite, got {self.control}")

    def weights(self, nq: int, nv: int, ndx: int) -> Array:
        """The tracking cost's diagonal on the tangent state.

        :param nq: position size.
        :param nv: velocity size.
        :param ndx: tangent size (``2 nv``: a planar model has no actuator activations).
        :return: the weights ``[ndx]``.
        :raises ValueError: for a model that is not planar (a free or ball joint, fewer than 3 root
            coordinates, or actuator activations).
        """
        if nq != nv or nq < 3 or ndx != 2 * nv:
            raise ValueError(
                f"planar tracking needs a planar model (nq == nv >= 3, no activations), got nq={nq}, nv={nv}, ndx={ndx}"
            )
        j = nq - 3
        pos = [self.forward, self.root, self.root, *([self.joints] * j)]
        vel = [self.forward_velocity, self.root_velocity, self.root_velocity, *([self.joint_velocity] * j)]
        return np.asarray(pos + vel, dtype=np.float64)

    def gains(
        self, A: Array, B: Array, U: Array, nq: int, nv: int, control_bounds: tuple[Array, Array] | None
    ) -> Array:
        """The TVLQR gains along a nominal, for ``u = U_t + K_t (x - X_t)``.

        :param A: state Jacobians ``[T, ndx, ndx]`` along the nominal.
        :param B: control Jacobians ``[T, ndx, nu]``.
        :param U: the nominal's controls ``[T, nu]`` (for the free set at the control bounds).
        :param nq: position size.
        :param nv: velocity size.
        :param control_bounds: ``(lower, upper)`` or ``None``.
        :return: the gains ``[T, nu, ndx]``.
        :raises ValueError: for a non-planar model or inconsistent shapes.
        """
        A, B, U = np.asarray(A, dtype=np.float64), np.asarray(B, dtype=np.float64), np.asarray(U, dtype=np.float64)
        T, ndx, nu = B.shape
        if A.shape != (T, ndx, ndx) or U.shape != (T, nu):
            raise ValueError(f"need A[T, ndx, ndx], B[T, ndx, nu], U[T, nu]; got {A.shape}, {B.shape}, {U.shape}")
        Q = np.diag(self.weights(nq, nv, ndx))
        held = backward_pass(
            A,
            B,
            np.zeros((T + 1, ndx)),
            np.zeros((T, nu)),
            np.broadcast_to(Q, (T + 1, ndx, ndx)).copy(),
            np.broadcast_to(self.control * np.eye(nu), (T, nu, nu)).copy(),
            np.zeros((T, nu, ndx)),
            bounds=control_bounds,
            U=U if control_bounds is not None else None,
            feedforward=False,
        )
        if held is None:  # cannot happen with R > 0 and Q >= 0; kept as a named failure, not a silent NaN
            raise RuntimeError("the tracking LQR's Q_uu is not positive definite")
        return np.asarray(held.K)


@dataclass(frozen=True)
class GuidingDefaults:
    """The guiding distributions that a model declares for its contacts (:class:`GuidingPreference`).

    :param feedback: gains that replace the soft-optimal ones of the initial distributions, or ``None`` to
        keep those.
    :param action_std: the GPS classes' ``initial_action_std`` (their temperature), or ``None`` for theirs.
    """

    feedback: PlanarTrackingFeedback | None = None
    action_std: float | None = None


@runtime_checkable
class GuidingPreference(Protocol):
    """An env that declares the guiding distributions that suit it (e.g. ``sb3_gps/ThesisWalker2d-v0``)."""

    @property
    def guiding_defaults(self) -> GuidingDefaults | None:
        """The declaration, or ``None`` for none."""
        ...


def declared_guiding(env: Any) -> GuidingDefaults:
    """What a made env declares (:class:`GuidingPreference`); an empty :class:`GuidingDefaults` if nothing.

    :param env: a made Gymnasium env (wrappers allowed), or ``None``.
    :return: the declaration.
    """
    unwrapped = getattr(env, "unwrapped", None)
    declared = unwrapped.guiding_defaults if isinstance(unwrapped, GuidingPreference) else None
    return GuidingDefaults() if declared is None else declared
