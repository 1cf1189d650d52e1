"""The locomotion cost of Levine's thesis (2014, §5.5), with posture and health-margin terms.

The thesis cost is ``l(x, u) = w_u ||u||^2 + w_v (v_x - v_x*)^2 + w_h (p_y - p_y*)^2``: cheap controls,
track a forward velocity, hold the torso height. On the Gymnasium MuJoCo envs this cost alone is not
enough: a trajectory optimizer quickly finds that pitching the torso forward buys a little velocity, and
leans until gym's own health check ends the episode (Hopper-v5 is only healthy while the torso angle is
within ``(-0.2, 0.2)`` rad and its height above 0.7 m; Walker2d-v5 needs ``0.8 < z < 2.0`` and
``|angle| < 1``; Humanoid-v5 needs ``1.0 < z < 2.0``). :class:`LocomotionCost` therefore adds

* *posture* terms ``w (q_i - q_i*)^2`` on hinge/slide coordinates (e.g. keep the torso pitch near 0),
* *health-margin barriers*: a one-sided squared hinge that is exactly zero well inside a range and grows
  once a coordinate gets within ``margin`` of a bound (continuously differentiable, convex, with exact
  derivatives; its curvature jumps at the activation point, which Newton-type solvers handle fine),
* an optional *upright* term for a free-joint torso written on its up-vector, with exact derivatives in
  the local rotation vector (so quaternion components are never differentiated),

and :meth:`LocomotionCost.for_env` derives the barrier ranges from the env instance itself (see
:func:`gym_health_ranges`), so they are not hard-coded twice.

State layout (as :class:`sb3_gps.dynamics.mujoco.MujocoDynamics`): ``x = [qpos (nq), qvel (nv), act (na)]``;
tangent deviations ``dx = [dqpos (nv, as mj_differentiatePos), dqvel (nv), dact (na)]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sb3_gps.costs.base import Array, BaseCost, CostDerivatives, check_trajectory

if TYPE_CHECKING:
    import gymnasium
    import mujoco


class PostureTerm(NamedTuple):
    """A quadratic posture term ``weight * (qpos[qpos_index] - target)^2``.

    :param qpos_index: index into ``qpos`` of a hinge or slide coordinate (or a free joint's position).
    :param target: the desired value.
    :param weight: the (non-negative) weight.
    """

    qpos_index: int
    target: float
    weight: float


class BarrierTerm(NamedTuple):
    """A health-margin barrier on one ``qpos`` coordinate ``q``.

    The penalty is ``weight * (max(0, q - (upper - margin))^2 + max(0, (lower + margin) - q)^2) / margin^2``:
    zero while ``q`` stays ``margin`` away from both bounds, and exactly ``weight`` when ``q`` reaches a bound
    (it keeps growing quadratically beyond it). So ``weight`` reads as "the per-step cost of touching the
    bound", which is how the defaults are chosen.

    :param qpos_index: index into ``qpos`` of a hinge or slide coordinate (or a free joint's position).
    :param lower: lower bound (``-inf`` for none).
    :param upper: upper bound (``inf`` for none).
    :param margin: distance from a bound at which the penalty starts (``> 0``).
    :param weight: the penalty at the bound (``>= 0``).
    """

    qpos_index: int
    lower: float
    upper: float
    margin: float
    weight: float


class HealthRanges(NamedTuple):
    """A Gymnasium MuJoCo env's own health check, read from the env instance.

    :param z_range: healthy torso-height range ``(low, high)``, or ``None`` if the env has no height check.
    :param angle_range: healthy torso-pitch range, or ``None`` if the env has no angle check.
    :param state_range: healthy range of every entry of ``state_vector()[2:]`` (Hopper only), or ``None``.
    :param z_qpos_index: index into ``qpos`` of the height the check reads, or ``None``.
    :param angle_qpos_index: index into ``qpos`` of the angle the check reads, or ``None``.
    """

    z_range: tuple[float, float] | None
    angle_range: tuple[float, float] | None
    state_range: tuple[float, float] | None
    z_qpos_index: int | None
    angle_qpos_index: int | None

    def healthy(self, X: ArrayLike, nq: int, nv: int) -> NDArray[np.bool_]:
        """The env's own health check, vectorized over states.

        The comparisons are strict, as in the gymnasium source, so a NaN in an entry the env checks fails the
        check, and one in an entry it does not check passes, as it does in the env.

        :param X: states ``[..., nx]`` laid out as ``[qpos, qvel, act]``
            (:class:`~sb3_gps.dynamics.mujoco.MujocoDynamics`' representation).
        :param nq: number of ``qpos`` entries.
        :param nv: number of ``qvel`` entries.
        :return: ``[...]``: whether each state passes the check.
        :raises ValueError: if ``X`` has fewer than ``nq + nv`` entries in its last axis.
        """
        Xa = np.asarray(X, dtype=np.float64)
        if Xa.ndim < 1 or Xa.shape[-1] < nq + nv:
            raise ValueError(f"states need at least nq + nv = {nq + nv} entries, got shape {Xa.shape}")
        with np.errstate(invalid="ignore"):
            ok = np.ones(Xa.shape[:-1], dtype=bool)
            if self.z_range is not None and self.z_qpos_index is not None:
                z = Xa[..., self.z_qpos_index]
                ok &= (z > self.z_range[0]) & (z < self.z_range[1])
            if self.angle_range is not None and self.angle_qpos_index is not None:
                a = Xa[..., self.angle_qpos_index]
                ok &= (a > self.angle_range[0]) & (a < self.angle_range[1])
            if self.state_range is not None:
                s = Xa[..., 2 : nq + nv]
                ok &= np.all((s > self.state_range[0]) & (s < self.state_range[1]), axis=-1)
        return np.asarray(ok, dtype=bool)


def qpos_tangent_indices(model: mujoco.MjModel) -> NDArray[np.int64]:
    """For every ``qpos`` entry, the tangent (dof) index it moves linearly, or ``-1`` for quaternion entries.

    Hinge and slide joints map ``jnt_qposadr[j] -> jnt_dofadr[j]``; a free joint's three position entries
    map to its first three dofs (``mj_integratePos`` adds them); quaternion entries (free-joint rotation,
    ball joints) have no single tangent direction and map to ``-1``.

    :param model: the MuJoCo model.
    :return: ``[nq]`` integer array.
    """
    import mujoco

    out = np.full(model.nq, -1, dtype=np.int64)
    for j in range(model.njnt):
        qadr, dadr, jtype = int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j]), int(model.jnt_type[j])
        if jtype == mujoco.mjtJoint.mjJNT_FREE:
            out[qadr : qadr + 3] = np.arange(dadr, dadr + 3)
        elif jtype in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            out[qadr] = dadr
    return out


def _joint_qpos(model: mujoco.MjModel, name: str) -> int | None:
    """``qpos`` address of the named joint, or ``None`` if the model has no such joint."""
    import mujoco

    j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    return None if j < 0 else int(model.jnt_qposadr[j])


def _free_joint(model: mujoco.MjModel) -> int | None:
    """Index of the first free joint, or ``None``."""
    import mujoco

    for j in range(model.njnt):
        if int(model.jnt_type[j]) == mujoco.mjtJoint.mjJNT_FREE:
            return j
    return None


def _range(value: tuple[float, float] | None) -> tuple[float, float] | None:
    if value is None:
        return None
    return float(value[0]), float(value[1])


def gym_health_ranges(env: str | gymnasium.Env) -> HealthRanges:
    """The healthy height / angle ranges that a Gymnasium MuJoCo env checks, read from the env instance.

    Reads the private attributes ``_healthy_z_range``, ``_healthy_angle_range`` and ``_healthy_state_range``
    that Hopper-v5, Walker2d-v5 and Humanoid-v5 set in their constructors (Swimmer and HalfCheetah have
    none and give all ``None``). The indices follow ``is_healthy`` in the gymnasium source: planar walkers
    read ``z, angle = qpos[1:3]`` (joints ``rootz``, ``rooty``), Humanoid reads its free joint's
    ``qpos[2]``; here they are looked up by joint name so a changed model layout is noticed.

    :param env: an env id (the env is made with default arguments and closed again) or an env instance
        (then its own, possibly non-default, ranges are read).
    :return: the env's health ranges.
    """
    if isinstance(env, str):
        import gymnasium

        made = gymnasium.make(env)
        try:
            return gym_health_ranges(made)
        finally:
            made.close()
    base = env.unwrapped
    model = base.model  # type: ignore[attr-defined]
    z_range = _range(getattr(base, "_healthy_z_range", None))
    angle_range = _range(getattr(base, "_healthy_angle_range", None))
    state_range = _range(getattr(base, "_healthy_state_range", None))
    z_index: int | None = None
    if z_range is not None:
        z_index = _joint_qpos(model, "rootz")
        if z_index is None:
            free = _free_joint(model)
            z_index = None if free is None else int(model.jnt_qposadr[free]) + 2
    angle_index = _joint_qpos(model, "rooty") if angle_range is not None else None
    return HealthRanges(z_range, angle_range, state_range, z_index, angle_index)


def _family(model: mujoco.MjModel) -> str:
    """Which of the supported Gymnasium locomotion models this is, from its joint names."""
    import mujoco

    names = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)}
    if {"slider1", "slider2", "free_body_rot"} <= names:
        return "Swimmer"
    if {"abdomen_z", "right_knee"} <= names and _free_joint(model) is not None:
        return "Humanoid"
    if {"bthigh", "fthigh"} <= names:
        return "HalfCheetah"
    if {"thigh_left_joint", "leg_left_joint"} <= names:
        return "Walker2d"
    if {"rootx", "rootz", "rooty", "thigh_joint", "leg_joint", "foot_joint"} <= names:
        return "Hopper"
    raise ValueError(
        "LocomotionCost.for_env: unrecognized model (supported: Swimmer, Hopper, Walker2d, HalfCheetah, "
        f"Humanoid); joints are {sorted(n for n in names if n)}"
    )


def _barrier_from_range(
    qpos_index: int | None, bounds: tuple[float, float] | None, margin: float, weight: float
) -> list[BarrierTerm]:
    if qpos_index is None or bounds is None or weight == 0.0:
        return []
    return [BarrierTerm(qpos_index, bounds[0], bounds[1], margin, weight)]


def _check_finite(name: str, value: float, nonneg: bool = True) -> float:
    value = float(value)
    if not np.isfinite(value) or (nonneg and value < 0.0):
        raise ValueError(f"{name} must be a finite{' non-negative' if nonneg else ''} number, got {value}")
    return value


THESIS_WALKER_TARGET_VELOCITY = 2.3
"""``v*`` of the thesis walker's cost (``sb3_gps/ThesisWalker2d-v0``), above the thesis' 2.1 m/s (see
:meth:`LocomotionCost.for_env`)."""


def _is_thesis_model(env: Any) -> bool:
    """Whether ``env`` (an id or an env; never a bare ``MjModel``) is one of the thesis models."""
    if isinstance(env, str):
        return "Thesis" in env
    from sb3_gps.envs.thesis_models import _ThesisModel

    return isinstance(getattr(env, "unwrapped", env), _ThesisModel)


class LocomotionCost(BaseCost):
    """Thesis locomotion cost plus posture, health-margin and upright terms (see the module docstring).

    Per-state cost ``s(x)``::

        s(x) = w_v (qvel[v] - v*)^2 + w_h (qpos[h] - h*)^2 + sum_posture w_i (qpos[i] - q_i*)^2
               + sum_barriers b_k(qpos[k]) + w_up (1 - up_z) + w_o max(0, qvel[v] - v_max)^2

    where ``up_z`` is the world-z component of the free-joint body's up-vector (1 when upright). The
    running cost is ``l_t = s(x_t) + sum_j w_u[j] u_t[j]^2`` and the final cost ``l_T = final_weight *
    s(x_T)``: the same state terms without control (there is no final control), scaled so that the last
    state can be weighted more (a larger ``final_weight`` asks for a good state to continue from).

    Every term is either linear in a tangent coordinate (the qpos entries allowed here move linearly
    with their dof) or written in the local rotation vector, so all derivatives are exact.

    :param nq: number of generalized positions.
    :param nv: number of dofs.
    :param nu: number of controls.
    :param na: number of actuator activations (appended to the state).
    :param velocity_index: index into ``qvel`` of the forward velocity (``qvel[0]`` for the root slide
        ``rootx`` of the planar envs and for Humanoid's free joint, whose linear velocity is in world axes).
    :param target_velocity: desired forward velocity ``v*`` in m/s.
    :param velocity_weight: ``w_v``.
    :param control_weight: ``w_u``, a scalar or one weight per control.
    :param height_index: index into ``qpos`` of the torso height, or ``None`` for no height term.
    :param target_height: desired height ``h*`` (same units and origin as ``qpos[height_index]``).
    :param height_weight: ``w_h``.
    :param posture: posture terms ``(qpos_index, target, weight)``; :class:`PostureTerm` or plain tuples.
    :param barriers: barrier terms ``(qpos_index, lower, upper, margin, weight)``; :class:`BarrierTerm` or
        plain tuples.
    :param upright_weight: ``w_up``; needs ``upright_quat_index`` and ``upright_tangent_index``.
    :param upright_quat_index: ``qpos`` address of the body's quaternion ``(w, x, y, z)`` (a free joint's
        ``jnt_qposadr + 3``).
    :param upright_tangent_index: tangent index of its first rotational dof (a free joint's
        ``jnt_dofadr + 3``); rotations are local, i.e. ``q ⊕ e = q ⊗ exp(e)`` as in ``mj_integratePos``.
    :param max_velocity: ``v_max``, the forward velocity above which the one-sided over-speed penalty starts,
        or ``None`` for none. Meant for short-window planners that run ever faster until they fall (the
        replanning teacher on Hopper-v5 at ``v* = 1.3`` reached 2.5 m/s, measured). Measured so far it holds the
        mean speed down, but on Hopper-v5 (``v_max = 1.6``) the teacher fell sooner than without it
        (``benchmarks/results/teacher/README.md``), so it is off by default.
    :param overspeed_weight: ``w_o`` (needs ``max_velocity``).
    :param final_weight: scale of the final-state term.
    :param qpos_tangent_index: for every qpos entry its tangent index or ``-1`` (see
        :func:`qpos_tangent_indices`); ``None`` means the identity, valid when ``nq == nv`` and all
        joints are hinges or slides.
    :raises ValueError: on out-of-range indices, a term on a quaternion entry, or invalid weights.
    """

    def __init__(
        self,
        *,
        nq: int,
        nv: int,
        nu: int,
        na: int = 0,
        velocity_index: int,
        target_velocity: float,
        velocity_weight: float = 1.0,
        control_weight: float | ArrayLike = 1e-3,
        height_index: int | None = None,
        target_height: float = 0.0,
        height_weight: float = 0.0,
        posture: Sequence[tuple[int, float, float]] = (),
        barriers: Sequence[tuple[int, float, float, float, float]] = (),
        upright_weight: float = 0.0,
        upright_quat_index: int | None = None,
        upright_tangent_index: int | None = None,
        max_velocity: float | None = None,
        overspeed_weight: float = 0.0,
        final_weight: float = 1.0,
        qpos_tangent_index: Sequence[int] | NDArray[np.int64] | None = None,
    ) -> None:
        if min(nq, nv, nu) < 1 or na < 0:
            raise ValueError(f"need nq, nv, nu >= 1 and na >= 0, got nq={nq}, nv={nv}, nu={nu}, na={na}")
        self._nq, self._nv, self._na, self._nu = int(nq), int(nv), int(na), int(nu)
        nx, ndx = nq + nv + na, 2 * nv + na
        if qpos_tangent_index is None:
            if nq != nv:
                raise ValueError(
                    f"nq={nq} != nv={nv}: pass qpos_tangent_index (see qpos_tangent_indices(model))"
                )
            q2t = np.arange(nq, dtype=np.int64)
        else:
            q2t = np.asarray(qpos_tangent_index, dtype=np.int64)
            if q2t.shape != (nq,) or np.any(q2t >= nv) or np.any(q2t < -1):
                raise ValueError(f"qpos_tangent_index must have {nq} entries in [-1, {nv}), got {q2t}")

        def qpos_term(what: str, i: int) -> tuple[int, int]:
            """``(state index, tangent index)`` of a qpos entry that moves linearly with one dof."""
            if not 0 <= i < nq:
                raise ValueError(f"{what}: qpos index {i} out of range [0, {nq})")
            if q2t[i] < 0:
                raise ValueError(
                    f"{what}: qpos[{i}] is a quaternion component; use the upright term for orientations"
                )
            return int(i), int(q2t[i])

        # Tracking terms w (x[xi] - target)^2, stored as parallel arrays so value() is one vector op.
        track_x: list[int] = []
        track_t: list[int] = []
        track_tgt: list[float] = []
        track_w: list[float] = []
        if not 0 <= velocity_index < nv:
            raise ValueError(f"velocity_index {velocity_index} out of range [0, {nv})")
        track_x.append(nq + int(velocity_index))
        track_t.append(nv + int(velocity_index))
        track_tgt.append(_check_finite("target_velocity", target_velocity, nonneg=False))
        track_w.append(_check_finite("velocity_weight", velocity_weight))
        if height_index is not None:
            xi, ti = qpos_term("height_index", height_index)
            track_x.append(xi)
            track_t.append(ti)
            track_tgt.append(_check_finite("target_height", target_height, nonneg=False))
            track_w.append(_check_finite("height_weight", height_weight))
        self._posture = tuple(PostureTerm(int(p[0]), float(p[1]), float(p[2])) for p in posture)
        for k, p in enumerate(self._posture):
            xi, ti = qpos_term(f"posture[{k}]", p.qpos_index)
            track_x.append(xi)
            track_t.append(ti)
            track_tgt.append(_check_finite(f"posture[{k}].target", p.target, nonneg=False))
            track_w.append(_check_finite(f"posture[{k}].weight", p.weight))
        self._track_x = np.array(track_x, dtype=np.int64)
        self._track_tgt = np.array(track_tgt)
        self._track_w = np.array(track_w)
        self._track_S = np.zeros((len(track_t), ndx))
        self._track_S[np.arange(len(track_t)), track_t] = 1.0
        # The tracking Hessian is the same at every state.
        self._track_H = self._track_S.T @ (2.0 * self._track_w[:, None] * self._track_S)

        self._barriers = tuple(
            BarrierTerm(int(b[0]), float(b[1]), float(b[2]), float(b[3]), float(b[4])) for b in barriers
        )
        bar_x, bar_t = [], []
        for k, b in enumerate(self._barriers):
            xi, ti = qpos_term(f"barriers[{k}]", b.qpos_index)
            if not (b.margin > 0.0 and np.isfinite(b.margin)):
                raise ValueError(f"barriers[{k}]: margin must be finite and > 0, got {b.margin}")
            if not b.lower < b.upper or np.isnan(b.lower) or np.isnan(b.upper):
                raise ValueError(f"barriers[{k}]: need lower < upper, got ({b.lower}, {b.upper})")
            _check_finite(f"barriers[{k}].weight", b.weight)
            bar_x.append(xi)
            bar_t.append(ti)
        self._bar_x = np.array(bar_x, dtype=np.int64)
        self._bar_hi = np.array([b.upper - b.margin for b in self._barriers])
        self._bar_lo = np.array([b.lower + b.margin for b in self._barriers])
        self._bar_inv_margin = np.array([1.0 / b.margin for b in self._barriers])
        self._bar_w = np.array([b.weight for b in self._barriers])
        self._bar_S = np.zeros((len(bar_t), ndx))
        self._bar_S[np.arange(len(bar_t)), bar_t] = 1.0

        self._upright_weight = _check_finite("upright_weight", upright_weight)
        self._upright_q: int | None = None
        self._upright_t: int | None = None
        if upright_quat_index is not None or upright_tangent_index is not None or self._upright_weight > 0:
            if upright_quat_index is None or upright_tangent_index is None:
                raise ValueError("the upright term needs both upright_quat_index and upright_tangent_index")
            if not 0 <= upright_quat_index <= nq - 4:
                raise ValueError(
                    f"upright_quat_index {upright_quat_index} leaves no room for 4 entries in qpos[{nq}]"
                )
            if np.any(q2t[upright_quat_index : upright_quat_index + 4] >= 0):
                raise ValueError(f"qpos[{upright_quat_index}:{upright_quat_index + 4}] is not a quaternion")
            if not 0 <= upright_tangent_index <= nv - 3:
                raise ValueError(f"upright_tangent_index {upright_tangent_index} leaves no room for 3 dofs")
            self._upright_q, self._upright_t = int(upright_quat_index), int(upright_tangent_index)

        w_u = np.asarray(control_weight, dtype=np.float64)
        if w_u.ndim == 0:
            w_u = np.full(nu, float(w_u))
        if w_u.shape != (nu,) or not np.all(np.isfinite(w_u)) or np.any(w_u < 0):
            raise ValueError(f"control_weight must be a non-negative scalar or have {nu} entries, got {w_u}")
        self._w_u = w_u
        self._final_weight = _check_finite("final_weight", final_weight)
        self._overspeed_weight = _check_finite("overspeed_weight", overspeed_weight)
        if self._overspeed_weight > 0.0 and max_velocity is None:
            raise ValueError("overspeed_weight > 0 needs max_velocity")
        self._max_velocity = None if max_velocity is None else _check_finite("max_velocity", max_velocity, False)

        self._velocity_index = int(velocity_index)
        self._target_velocity = float(target_velocity)
        self._velocity_weight = float(velocity_weight)
        self._height_index = None if height_index is None else int(height_index)
        self._target_height = float(target_height)
        self._height_weight = float(height_weight)
        self._nx, self._ndx = nx, ndx

    # ------------------------------------------------------------------ properties
    @property
    def nx(self) -> int:
        """Size of the state ``[qpos, qvel, act]``."""
        return self._nx

    @property
    def ndx(self) -> int:
        """Size of the tangent space ``2 nv + na``."""
        return self._ndx

    @property
    def nu(self) -> int:
        """Number of controls."""
        return self._nu

    @property
    def target_velocity(self) -> float:
        """Desired forward velocity ``v*``."""
        return self._target_velocity

    @property
    def velocity_weight(self) -> float:
        """``w_v``."""
        return self._velocity_weight

    @property
    def velocity_index(self) -> int:
        """Index into ``qvel`` of the forward velocity."""
        return self._velocity_index

    @property
    def height_index(self) -> int | None:
        """Index into ``qpos`` of the height, or ``None``."""
        return self._height_index

    @property
    def target_height(self) -> float:
        """Desired height ``h*``."""
        return self._target_height

    @property
    def height_weight(self) -> float:
        """``w_h``."""
        return self._height_weight

    @property
    def control_weight(self) -> Array:
        """Per-control ``w_u`` ``[nu]``."""
        return self._w_u.copy()

    @property
    def posture(self) -> tuple[PostureTerm, ...]:
        """The posture terms."""
        return self._posture

    @property
    def barriers(self) -> tuple[BarrierTerm, ...]:
        """The health-margin barrier terms."""
        return self._barriers

    @property
    def upright_weight(self) -> float:
        """``w_up``."""
        return self._upright_weight

    @property
    def max_velocity(self) -> float | None:
        """``v_max`` of the over-speed penalty, or ``None``."""
        return self._max_velocity

    @property
    def overspeed_weight(self) -> float:
        """``w_o``."""
        return self._overspeed_weight

    @property
    def final_weight(self) -> float:
        """Scale of the final-state term."""
        return self._final_weight

    # ------------------------------------------------------------------ evaluation
    def _upright_axis(self, X: Array) -> Array:
        """World up-vector in body coordinates, ``a = R^T e_z`` ``[..., 3]`` (quaternion normalized)."""
        assert self._upright_q is not None
        quat = X[..., self._upright_q : self._upright_q + 4]
        w, x, y, z = np.moveaxis(quat, -1, 0)
        n2 = w * w + x * x + y * y + z * z
        return (
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1)
            / n2[..., None]
        )

    def _state_cost(self, X: Array) -> Array:
        """``s(x)`` for ``X[..., nx] -> [...]``."""
        d = X[..., self._track_x] - self._track_tgt
        s = (d * d) @ self._track_w
        if self._barriers:
            q = X[..., self._bar_x]
            hi = np.maximum(q - self._bar_hi, 0.0) * self._bar_inv_margin
            lo = np.maximum(self._bar_lo - q, 0.0) * self._bar_inv_margin
            s = s + (hi * hi + lo * lo) @ self._bar_w
        if self._upright_q is not None:
            s = s + self._upright_weight * (1.0 - self._upright_axis(X)[..., 2])
        if self._max_velocity is not None and self._overspeed_weight > 0.0:
            over = np.maximum(X[..., self._nq + self._velocity_index] - self._max_velocity, 0.0)
            s = s + self._overspeed_weight * over * over
        return np.asarray(s)

    def value(self, X: Array, U: Array) -> Array:
        """Per-step costs, batched over leading dims (no derivatives).

        :param X: states ``[..., T + 1, nx]``.
        :param U: controls ``[..., T, nu]``.
        :return: per-step costs ``[..., T + 1]``; entry ``T`` is ``final_weight * s(x_T)``.
        :raises ValueError: on inconsistent shapes.
        """
        Xa, Ua = check_trajectory(X, U, nx=self._nx, nu=self._nu, batched=True)
        T = Ua.shape[-2]
        s = self._state_cost(Xa)
        ctrl = (Ua * Ua) @ self._w_u
        batch = np.broadcast_shapes(s.shape[:-1], ctrl.shape[:-1])
        out = np.empty(batch + (T + 1,))
        out[..., :T] = s[..., :T] + ctrl
        out[..., T] = self._final_weight * s[..., T]
        return out

    def evaluate(self, X: Array, U: Array) -> CostDerivatives:
        """Values and exact tangent-space derivatives, vectorized over time.

        :param X: states ``[T + 1, nx]``.
        :param U: controls ``[T, nu]``.
        :return: the per-step values and derivatives.
        :raises ValueError: on inconsistent shapes.
        """
        Xa, Ua = check_trajectory(X, U, nx=self._nx, nu=self._nu, batched=False)
        T = Ua.shape[0]
        d = Xa[:, self._track_x] - self._track_tgt
        lx = (2.0 * self._track_w * d) @ self._track_S
        lxx = np.broadcast_to(self._track_H, (T + 1, self._ndx, self._ndx)).copy()
        if self._barriers:
            q = Xa[:, self._bar_x]
            hi = np.maximum(q - self._bar_hi, 0.0) * self._bar_inv_margin
            lo = np.maximum(self._bar_lo - q, 0.0) * self._bar_inv_margin
            grad = 2.0 * self._bar_w * (hi - lo) * self._bar_inv_margin
            # Curvature 2 w / margin^2 on whichever side is active (the hinge's second derivative).
            active = (hi > 0.0).astype(np.float64) + (lo > 0.0)
            curv = 2.0 * self._bar_w * active * self._bar_inv_margin**2
            lx += grad @ self._bar_S
            lxx += np.einsum("tk,ki,kj->tij", curv, self._bar_S, self._bar_S)
        if self._upright_q is not None and self._upright_t is not None:
            # cost = w (1 - e_z^T R exp([e]) e_z) = w (1 - a^T exp([e]) e_z) with a = R^T e_z. Expanding
            # exp([e]) = I + [e] + [e]^2 / 2 + O(e^3): gradient w (a_y, -a_x, 0) and Hessian
            # w (a_z I - (a e_z^T + e_z a^T) / 2), both exact at e = 0.
            a = self._upright_axis(Xa)
            w = self._upright_weight
            r = slice(self._upright_t, self._upright_t + 3)
            lx[:, r] += w * np.stack([a[:, 1], -a[:, 0], np.zeros(T + 1)], -1)
            ez = np.array([0.0, 0.0, 1.0])
            sym = 0.5 * (a[:, :, None] * ez[None, None, :] + ez[None, :, None] * a[:, None, :])
            lxx[:, r, r] += w * (a[:, 2, None, None] * np.eye(3) - sym)
        if self._max_velocity is not None and self._overspeed_weight > 0.0:
            # One-sided squared hinge on the forward velocity (a tangent coordinate): exact derivatives
            # away from its kink.
            iv = self._nv + self._velocity_index
            over = np.maximum(Xa[:, self._nq + self._velocity_index] - self._max_velocity, 0.0)
            lx[:, iv] += 2.0 * self._overspeed_weight * over
            lxx[:, iv, iv] += 2.0 * self._overspeed_weight * (over > 0.0)
        lx[T] *= self._final_weight
        lxx[T] *= self._final_weight
        return CostDerivatives(
            l=self.value(Xa, Ua),
            lx=lx,
            lu=2.0 * self._w_u * Ua,
            lxx=lxx,
            luu=np.broadcast_to(np.diag(2.0 * self._w_u), (T, self._nu, self._nu)).copy(),
            lux=np.zeros((T, self._nu, self._ndx)),
        )

    def __setstate__(self, state: dict[str, object]) -> None:
        """Unpickle, giving costs pickled before the over-speed term existed (sb3-gps 0.1.0 models) that term
        switched off."""
        self.__dict__.update({"_max_velocity": None, "_overspeed_weight": 0.0, **state})

    def __repr__(self) -> str:
        return (
            f"LocomotionCost(v*={self._target_velocity}, w_v={self._velocity_weight}, "
            f"h*={self._target_height}, w_h={self._height_weight}, posture={len(self._posture)}, "
            f"barriers={len(self._barriers)}, w_up={self._upright_weight}, v_max={self._max_velocity}, "
            f"w_o={self._overspeed_weight}, final={self._final_weight})"
        )

    # ------------------------------------------------------------------ env defaults
    @classmethod
    def for_env(
        cls,
        env: str | gymnasium.Env | mujoco.MjModel,
        *,
        target_velocity: float | None = None,
        velocity_weight: float | None = None,
        control_weight: float | None = None,
        target_height: float | None = None,
        height_weight: float | None = None,
        posture_weight: float | None = None,
        barrier_weight: float | None = None,
        upright_weight: float | None = None,
        max_velocity: float | None = None,
        overspeed_weight: float | None = None,
        final_weight: float | None = None,
    ) -> LocomotionCost:
        """The default locomotion cost for Swimmer, Hopper, Walker2d, HalfCheetah or Humanoid (v5).

        Indices are looked up from the model's joints; barrier ranges come from the env's own health
        check (:func:`gym_health_ranges`). Every ``None`` argument takes the documented default:

        ============  ======  ====  ======  ======  =====  =======  ==============================================
        env           v*      w_v   w_u     h*      w_h    posture  barriers (margin)
        ============  ======  ====  ======  ======  =====  =======  ==============================================
        Swimmer       1.0     1     1e-4    --      --     0.1      --  (posture = heading)
        Hopper        1.5     1     1e-3    1.25    1      1        ``z > 0.7 (0.2), |pitch| < 0.2 (0.1)``
        Walker2d      1.8     1     0.1     1.25    10     3        ``0.8 < z < 2 (0.2), |pitch| < 1 (0.5)``
        ThesisWalker  2.3     1     0.1     1.25    10     3        as Walker2d (``sb3_gps/ThesisWalker2d-v0``)
        HalfCheetah   3.0     1     0.1     --      --     --       ``|pitch| < 1 (0.5)`` (our own, no gym check)
        Humanoid      1.0     1     0.1     1.4     1      --       1 < z < 2 (0.2); upright w_up = 10
        ============  ======  ====  ======  ======  =====  =======  ==============================================

        Why: ``v*`` sits a little above each task's goal (Swimmer >= 0.3, Hopper >= 1.2, Walker2d >= 1.5
        m/s) because a squared velocity error settles slightly below its target. Swimmer's is far above
        it (1.0): its viscous gait is found by long full-horizon iLQG runs, and with ``v* = 0.4`` the
        gradient ``2 (v - v*)`` near the achievable speed is too weak to push past 0.25 m/s in 150
        iterations (1.0 reached 0.32 m/s, measured). Swimmer's posture term holds the heading at 0.
        The thesis walker (``sb3_gps/ThesisWalker2d-v0``, an id or an env; a bare ``MjModel`` cannot be told
        from the stock one) aims at the thesis' 2.1 m/s: its ``v* = 2.3`` sits above it for the same reason;
        planned from reset seed 0 (``benchmarks/bench_planning.py``) the nominal walks at 2.19 m/s, healthy for
        all 500 steps, where ``v* = 1.8`` gave 1.63 m/s.
        Walker2d's weights follow MuJoCo MPC's walker task (height 10, torso rotation 3, speed 1, control
        0.1): with Hopper-like weights (``w_u = 1e-3``, ``w_h = 1``, posture 1, ``v* = 2``) MPC ran at
        2-4 m/s with a flailing, pitching torso and fell within 230-370 steps in every variant we tried;
        with these it walks at 1.6-1.8 m/s, torso pitch within 0.2 rad, for all 500 steps (measured).
        Elsewhere ``w_u`` is gym's own ``ctrl_cost_weight`` (controls are in the actuator ctrlrange, so it
        has the same meaning). ``h*`` is the initial standing torso height; for Hopper ``w_h = 1`` keeps
        the torso up without fighting the
        vertical bobbing that hopping and walking need (falling is the barriers' job). The posture weight
        is a mild pull of the torso pitch towards 0 (at 0.1 rad it costs 0.01). The default barrier
        weight -- the per-step cost of *touching* a health bound -- is ``max(10, 2 w_v v*^2)``: at least
        twice the velocity penalty of standing still, so leaning into a health bound can never pay for
        itself with speed. HalfCheetah has no health check, but without one optimizers flip it onto its
        back, so it gets a pitch range of its own. Humanoid's upright term ``w_up (1 - cos tilt)`` keeps
        the free-joint torso vertical (1.3 per step at 30 degrees). ``final_weight`` is 1 for all: the
        final state gets the same state terms as the others.

        :param env: an env id such as ``"Hopper-v5"``, an env instance, or a ``mujoco.MjModel`` of one of
            these envs (the health ranges are then read from a default instance of the matching env).
        :param target_velocity: overrides ``v*``.
        :param velocity_weight: overrides ``w_v``.
        :param control_weight: overrides ``w_u``.
        :param target_height: overrides ``h*`` (envs with a height term).
        :param height_weight: overrides ``w_h`` (envs with a height term).
        :param posture_weight: overrides the torso-pitch posture weight (planar walkers).
        :param barrier_weight: overrides every barrier's weight (0 removes the barriers).
        :param upright_weight: overrides ``w_up`` (Humanoid).
        :param max_velocity: ``v_max`` of the over-speed penalty (default ``None``: no penalty).
        :param overspeed_weight: ``w_o`` of the over-speed penalty (default 10 when ``max_velocity`` is given).
        :param final_weight: overrides the final-state scale.
        :return: the cost.
        :raises ValueError: if the model is not one of the supported envs.
        """
        import mujoco

        if isinstance(env, mujoco.MjModel):
            model = env
            family = _family(model)
            health = gym_health_ranges(f"{family}-v5")
        else:
            if isinstance(env, str):
                import gymnasium

                made = gymnasium.make(env)
                try:
                    model = made.unwrapped.model  # type: ignore[attr-defined]
                    health = gym_health_ranges(made)
                finally:
                    made.close()
            else:
                model = env.unwrapped.model  # type: ignore[attr-defined,union-attr]
                health = gym_health_ranges(env)
            family = _family(model)

        q2t = qpos_tangent_indices(model)

        def pick(value: float | None, default: float) -> float:
            return default if value is None else float(value)

        # Shared by all five envs: the root's forward velocity is qvel[0] (slide "rootx" / "slider1" for the
        # planar models, the free joint's world-frame x velocity for Humanoid).
        if family == "Swimmer":
            v_star, w_u, h_star, w_h, w_post = 1.0, 1e-4, 0.0, 0.0, 0.1
        elif family == "Hopper":
            v_star, w_u, h_star, w_h, w_post = 1.5, 1e-3, 1.25, 1.0, 1.0
        elif family == "Walker2d":
            v_star, w_u, h_star, w_h, w_post = 1.8, 0.1, 1.25, 10.0, 3.0
        elif family == "HalfCheetah":
            v_star, w_u, h_star, w_h, w_post = 3.0, 0.1, 0.0, 0.0, 0.0
        else:  # Humanoid
            v_star, w_u, h_star, w_h, w_post = 1.0, 0.1, 1.4, 1.0, 0.0
        if family == "Walker2d" and _is_thesis_model(env):
            v_star = THESIS_WALKER_TARGET_VELOCITY
        v_star = pick(target_velocity, v_star)
        w_v = pick(velocity_weight, 1.0)
        w_bar = pick(barrier_weight, max(10.0, 2.0 * w_v * v_star**2))

        height_index: int | None = None
        if family in ("Hopper", "Walker2d", "Humanoid"):
            height_index = health.z_qpos_index
        pitch_index = _joint_qpos(model, "rooty")
        # Swimmer has no pitch; its posture term holds the heading, since a swimmer that turns away from +x
        # loses forward velocity (and optimizers readily let it drift into a circle).
        posture_index = _joint_qpos(model, "free_body_rot") if family == "Swimmer" else pitch_index

        barriers: list[BarrierTerm] = []
        barriers += _barrier_from_range(health.z_qpos_index, health.z_range, 0.2, w_bar)
        if family == "Hopper":
            barriers += _barrier_from_range(health.angle_qpos_index, health.angle_range, 0.1, w_bar)
        elif family == "Walker2d":
            barriers += _barrier_from_range(health.angle_qpos_index, health.angle_range, 0.5, w_bar)
        elif family == "HalfCheetah":
            barriers += _barrier_from_range(pitch_index, (-1.0, 1.0), 0.5, w_bar)

        posture: list[PostureTerm] = []
        w_post = pick(posture_weight, w_post)
        if posture_index is not None and w_post > 0.0:
            posture.append(PostureTerm(posture_index, 0.0, w_post))

        quat_index = tangent_index = None
        w_up = 0.0
        if family == "Humanoid":
            free = _free_joint(model)
            assert free is not None
            quat_index, tangent_index = int(model.jnt_qposadr[free]) + 3, int(model.jnt_dofadr[free]) + 3
            w_up = pick(upright_weight, 10.0)

        return cls(
            nq=int(model.nq),
            nv=int(model.nv),
            na=int(model.na),
            nu=int(model.nu),
            velocity_index=0,
            target_velocity=v_star,
            velocity_weight=w_v,
            control_weight=pick(control_weight, w_u),
            height_index=height_index,
            target_height=pick(target_height, h_star),
            height_weight=pick(height_weight, w_h) if height_index is not None else 0.0,
            posture=posture,
            barriers=barriers,
            upright_weight=w_up,
            upright_quat_index=quat_index,
            upright_tangent_index=tangent_index,
            max_velocity=max_velocity,
            overspeed_weight=pick(overspeed_weight, 10.0) if max_velocity is not None else 0.0,
            final_weight=pick(final_weight, 1.0),
            qpos_tangent_index=q2t,
        )
