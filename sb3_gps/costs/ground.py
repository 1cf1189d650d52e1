"""A penalty on sinking into the floor, for models with soft (smoothed) ground contacts.

MuJoCo's contacts are soft: a geom may sink into the floor, and the constraint pushes back harder the deeper
it goes. Smoothing the contacts for trajectory optimization (``sb3_gps.envs.thesis_models``) makes them
softer still, and an optimizer then learns to stamp its feet into the floor, because a deep, soft contact
gives it a longer and smoother push: planned from reset seed 0, ``sb3_gps/ThesisWalker2d-v0``'s nominal gait
sank 20.9 cm into the floor and the hopper's 10 cm (``benchmarks/results/planning/README.md``). Stiffer
contacts with the stock, abrupt impedance cut that (3.7 cm at ``solref = (0.01, 1)``) but made the planned
walker fall within 214 steps. :class:`GroundPenetrationCost` makes deep contacts cost: a squared hinge on the
depth of every collision sphere below the floor. A model may declare one for its own contacts
(:class:`GroundPenaltyPreference`), and its default cost then adds it: the thesis walkers, whose contacts
are stiff but start smoothly, declare a penalty from 2 cm on, which keeps their fast default plan within
2.3 cm.

A capsule is a sphere swept along a segment, so its deepest point below a horizontal plane lies under one
of the segment's two end spheres (or under both, when the capsule lies flat); the term penalizes each end
sphere's depth separately, which keeps it smooth where the deeper end changes. A sphere is its own end.
"""

from __future__ import annotations

import copy
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from sb3_gps.costs.base import Array, BaseCost, CostDerivatives, check_trajectory


@dataclass(frozen=True)
class GroundPenalty:
    """The parameters of a :class:`GroundPenetrationCost` that a model declares for its own contacts.

    :param weight: the per-sphere penalty at ``bound``.
    :param allowance: depth (m) below which sinking costs nothing.
    :param bound: depth (m) at which the penalty equals ``weight``.
    """

    weight: float
    allowance: float
    bound: float


@runtime_checkable
class GroundPenaltyPreference(Protocol):
    """An env whose default cost penalizes sinking into its floor (e.g. ``sb3_gps/ThesisWalker2d-v0``,
    :mod:`sb3_gps.envs.thesis_models`): :func:`~sb3_gps.costs.stock.default_cost` adds the
    :class:`GroundPenetrationCost` it declares."""

    @property
    def ground_penalty(self) -> GroundPenalty | None:
        """The penalty, or ``None`` for none."""
        ...


def _floor_height(model: Any) -> float:
    """The height of the model's one horizontal ground plane.

    :raises ValueError: if the model has no plane geom, several, or a tilted one.
    """
    import mujoco

    planes = [g for g in range(model.ngeom) if int(model.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_PLANE)]
    if len(planes) != 1:
        raise ValueError(f"GroundPenetrationCost needs exactly one ground plane geom, the model has {len(planes)}")
    (plane,) = planes
    if model.geom_bodyid[plane] != 0:
        raise ValueError("the ground plane must be attached to the world body")
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    normal = data.geom_xmat[plane].reshape(3, 3)[:, 2]
    if not np.allclose(normal, [0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError(f"the ground plane must be horizontal (normal +z), its normal is {normal}")
    return float(data.geom_xpos[plane][2])


def _touches(model: Any, a: int, b: int) -> bool:
    """Whether MuJoCo's contype/conaffinity filter lets geoms ``a`` and ``b`` collide."""
    return bool(
        (model.geom_contype[a] & model.geom_conaffinity[b]) or (model.geom_contype[b] & model.geom_conaffinity[a])
    )


class GroundPenetrationCost(BaseCost):
    """Per-state cost ``sum_e weight * (max(0, depth_e - allowance) / (bound - allowance))^2`` over the end
    spheres ``e`` of the chosen sphere and capsule geoms (see the module docstring).

    ``depth_e = floor_z - (z_e - radius)`` is how far end sphere ``e`` reaches below the floor. The penalty
    is zero down to ``allowance`` and exactly ``weight`` per sphere at ``bound``, so ``weight`` reads as the
    per-step cost of sinking to the bound (as :class:`~sb3_gps.costs.locomotion.BarrierTerm`'s). The final
    state gets the same term; controls cost nothing.

    Derivatives are w.r.t. the tangent state ``[dqpos (nv), dqvel (nv), dact (na)]``. The gradient is exact
    (MuJoCo's geom Jacobians, ``mj_jacGeom``); the Hessian is the Gauss-Newton one, ``2 w / s^2 J^T J`` with
    ``J`` the depth's gradient, which drops the hinge times the depth's own curvature. It is positive
    semi-definite, which the backward pass needs, and exact at the hinge's activation.

    :param model: the MuJoCo model (copied: the cost keeps its own ``MjData``).
    :param geoms: geom ids or names to penalize; ``None`` means every sphere and capsule geom that can
        collide with the floor.
    :param allowance: depth (m) below which sinking costs nothing; MuJoCo's soft contacts need some.
    :param bound: depth (m) at which the penalty equals ``weight``.
    :param weight: the per-sphere penalty at ``bound``.
    :raises ValueError: without one horizontal ground plane, for a geom that is not a sphere or capsule, an
        unknown geom name, or ``not 0 <= allowance < bound`` or a negative weight.
    """

    def __init__(
        self,
        model: Any,
        geoms: Sequence[int | str] | None = None,
        *,
        allowance: float = 0.01,
        bound: float = 0.03,
        weight: float = 100.0,
    ) -> None:
        import mujoco

        if not (0.0 <= allowance < bound and np.isfinite(bound)):
            raise ValueError(f"need 0 <= allowance < bound, got allowance={allowance}, bound={bound}")
        if not (weight >= 0.0 and np.isfinite(weight)):
            raise ValueError(f"weight must be finite and >= 0, got {weight}")
        self.model = copy.deepcopy(model)
        self.floor_z = _floor_height(model)
        plane = next(g for g in range(model.ngeom) if int(model.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_PLANE))
        kinds = (int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_CAPSULE))
        if geoms is None:
            ids = [
                g for g in range(model.ngeom)
                if g != plane and int(model.geom_type[g]) in kinds and _touches(model, g, plane)
            ]
        else:
            ids = []
            for g in geoms:
                gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g) if isinstance(g, str) else int(g)
                if not 0 <= gid < model.ngeom:
                    raise ValueError(f"unknown geom {g!r}")
                if int(model.geom_type[gid]) not in kinds:
                    kind = mujoco.mjtGeom(int(model.geom_type[gid])).name
                    raise ValueError(f"GroundPenetrationCost handles sphere and capsule geoms; geom {g!r} is {kind}")
                ids.append(gid)
        if not ids:
            raise ValueError("no sphere or capsule geom can touch the floor")
        self.geoms = tuple(int(g) for g in ids)
        # End spheres: (geom, offset along the geom's z axis, radius); a sphere has one at its centre.
        ends: list[tuple[int, float, float]] = []
        for g in self.geoms:
            radius = float(model.geom_size[g][0])
            if int(model.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_CAPSULE):
                half = float(model.geom_size[g][1])
                ends += [(g, half, radius), (g, -half, radius)]
            else:
                ends.append((g, 0.0, radius))
        self._end_geom = np.array([e[0] for e in ends], dtype=np.int64)
        self._end_offset = np.array([e[1] for e in ends])
        self._end_radius = np.array([e[2] for e in ends])
        self.allowance, self.bound, self.weight = float(allowance), float(bound), float(weight)
        self._nq, self._nv, self._na, self._nu = int(model.nq), int(model.nv), int(model.na), int(model.nu)
        self._data = mujoco.MjData(self.model)
        self._lock = threading.Lock()

    @classmethod
    def for_env(cls, env: Any, **kwargs: Any) -> GroundPenetrationCost:
        """The cost for a made Gymnasium MuJoCo env or an env id.

        :param env: the env or its id.
        :param kwargs: :class:`GroundPenetrationCost`'s keyword arguments.
        :raises TypeError: for an env that is not a Gymnasium MuJoCo env.
        """
        import gymnasium
        import mujoco

        made = gymnasium.make(env) if isinstance(env, str) else env
        try:
            model = getattr(made.unwrapped, "model", None)
            if not isinstance(model, mujoco.MjModel):
                raise TypeError(f"{type(made.unwrapped).__name__} is not a Gymnasium MuJoCo env")
            return cls(model, **kwargs)
        finally:
            if isinstance(env, str):
                made.close()

    @classmethod
    def declared_by(cls, env: Any) -> GroundPenetrationCost | None:
        """The cost that a made env declares for its contacts (:class:`GroundPenaltyPreference`), or ``None``.

        :param env: a made Gymnasium MuJoCo env (wrappers allowed).
        :return: the declared cost, or ``None`` when the env declares none.
        """
        unwrapped = env.unwrapped
        penalty = unwrapped.ground_penalty if isinstance(unwrapped, GroundPenaltyPreference) else None
        if penalty is None:
            return None
        return cls(unwrapped.model, allowance=penalty.allowance, bound=penalty.bound, weight=penalty.weight)

    @property
    def nx(self) -> int:
        """State size ``nq + nv + na``."""
        return self._nq + self._nv + self._na

    @property
    def ndx(self) -> int:
        """Tangent size ``2 nv + na``."""
        return 2 * self._nv + self._na

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        del state["_data"], state["_lock"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        import mujoco

        self.__dict__.update(state)
        self._data = mujoco.MjData(self.model)
        self._lock = threading.Lock()

    def _depths(self, Q: Array, jacobians: bool) -> tuple[Array, Array | None]:
        """End-sphere depths ``[N, E]`` of the configurations ``Q[N, nq]``, and with ``jacobians`` their
        gradients w.r.t. the tangent positions, ``[N, E, nv]``."""
        import mujoco

        m, d = self.model, self._data
        N, E = Q.shape[0], self._end_geom.size
        depth = np.empty((N, E))
        grad = np.empty((N, E, self._nv)) if jacobians else None
        jacp, jacr = np.empty((3, self._nv)), np.empty((3, self._nv))
        with self._lock:
            for n in range(N):
                d.qpos[:] = Q[n]
                mujoco.mj_kinematics(m, d)
                if jacobians:
                    mujoco.mj_comPos(m, d)
                axis = d.geom_xmat[self._end_geom].reshape(E, 3, 3)[:, :, 2]
                z = d.geom_xpos[self._end_geom, 2] + self._end_offset * axis[:, 2]
                depth[n] = self.floor_z - (z - self._end_radius)
                if grad is None:
                    continue
                for e, g in enumerate(self._end_geom):
                    mujoco.mj_jacGeom(m, d, jacp, jacr, int(g))
                    # d(end)/dq = jacp + offset * (omega x axis), omega = jacr dq; its z row:
                    dz = jacp[2] + self._end_offset[e] * (axis[e, 1] * jacr[0] - axis[e, 0] * jacr[1])
                    grad[n, e] = -dz
        return depth, grad

    def _hinge(self, depth: Array) -> Array:
        return np.maximum(0.0, depth - self.allowance) / (self.bound - self.allowance)

    def value(self, X: Array, U: Array) -> Array:
        Xa, _ = check_trajectory(X, U, self.nx, self._nu)
        Q = Xa[..., : self._nq].reshape(-1, self._nq)
        depth, _ = self._depths(Q, jacobians=False)
        per_state = self.weight * np.sum(self._hinge(depth) ** 2, axis=-1)
        return per_state.reshape(Xa.shape[:-1])

    def evaluate(self, X: Array, U: Array) -> CostDerivatives:
        Xa, Ua = check_trajectory(X, U, self.nx, self._nu, batched=False)
        T, nu, nv = Ua.shape[0], Ua.shape[1], self._nv
        depth, grad = self._depths(Xa[:, : self._nq], jacobians=True)
        assert grad is not None
        scale = 1.0 / (self.bound - self.allowance)
        h = self._hinge(depth)  # [T + 1, E]
        active = (h > 0.0).astype(np.float64)
        l = self.weight * np.sum(h**2, axis=-1)
        lx = np.zeros((T + 1, self.ndx))
        lxx = np.zeros((T + 1, self.ndx, self.ndx))
        lx[:, :nv] = np.einsum("te,tei->ti", 2.0 * self.weight * scale * h, grad)
        lxx[:, :nv, :nv] = np.einsum("te,tei,tej->tij", 2.0 * self.weight * scale**2 * active, grad, grad)
        return CostDerivatives(l, lx, np.zeros((T, nu)), lxx, np.zeros((T, nu, nu)), np.zeros((T, nu, self.ndx)))

    def __repr__(self) -> str:
        return (
            f"GroundPenetrationCost(geoms={list(self.geoms)}, allowance={self.allowance}, bound={self.bound}, "
            f"weight={self.weight})"
        )
