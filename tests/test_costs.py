"""Tests for sb3_gps.costs: derivatives vs finite differences of ``value``, algebra, shapes, env defaults."""

from __future__ import annotations

from collections.abc import Callable
from functools import cache

import gymnasium
import mujoco
import numpy as np
import pytest

from sb3_gps.costs import (
    BarrierTerm,
    BaseCost,
    Cost,
    CostDerivatives,
    GroundPenetrationCost,
    LocomotionCost,
    PhasedCost,
    QuadraticCost,
    ScaledCost,
    SumCost,
    default_cost,
    gym_health_ranges,
    qpos_tangent_indices,
)
from sb3_gps.costs.phased import PRANCING_WALKER_ID, prancing_walker_cost

Array = np.ndarray
Plus = Callable[[Array, Array], Array]
ENV_IDS = ["Swimmer-v5", "Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Humanoid-v5"]


# ----------------------------------------------------------------------------- helpers
@cache
def env_model(env_id: str) -> mujoco.MjModel:
    env = gymnasium.make(env_id)
    model = env.unwrapped.model
    env.close()
    return model


def euclidean_plus(x: Array, dx: Array) -> Array:
    return x + dx


def mujoco_plus(model: mujoco.MjModel) -> Plus:
    """``x ⊕ dx`` for MuJoCo states ``[qpos, qvel, act]``: qpos through mj_integratePos, the rest added."""
    nq, nv = model.nq, model.nv

    def plus(x: Array, dx: Array) -> Array:
        lead = np.broadcast_shapes(x.shape[:-1], dx.shape[:-1])
        xb = np.broadcast_to(x, lead + x.shape[-1:]).reshape(-1, x.shape[-1])
        dxb = np.broadcast_to(dx, lead + dx.shape[-1:]).reshape(-1, dx.shape[-1])
        out = xb.copy()
        out[:, nq:] += dxb[:, nv:]
        for k in range(out.shape[0]):
            qpos = out[k, :nq].copy()
            mujoco.mj_integratePos(model, qpos, dxb[k, :nv].copy(), 1.0)
            out[k, :nq] = qpos
        return out.reshape(lead + x.shape[-1:])

    return plus


def mujoco_diff(model: mujoco.MjModel) -> Callable[[Array, Array], Array]:
    """``x ⊖ x_ref`` for MuJoCo states, batched (a test stand-in for MujocoDynamics.state_diff)."""
    nq, nv = model.nq, model.nv

    def diff(x_ref: Array, x: Array) -> Array:
        x_ref, x = np.broadcast_arrays(x_ref, x)
        out = np.empty(x.shape[:-1] + (x.shape[-1] - nq + nv,))
        out[..., nv:] = x[..., nq:] - x_ref[..., nq:]
        ref_q = x_ref[..., :nq].reshape(-1, nq)
        cur_q = x[..., :nq].reshape(-1, nq)
        dq = np.empty((ref_q.shape[0], nv))
        for k in range(ref_q.shape[0]):
            mujoco.mj_differentiatePos(model, dq[k], 1.0, ref_q[k], cur_q[k])
        out[..., :nv] = dq.reshape(x.shape[:-1] + (nv,))
        return out

    return diff


def fd_derivatives(cost: Cost, X: Array, U: Array, ndx: int, plus: Plus, h: float = 1e-4) -> CostDerivatives:
    """Central finite differences of ``cost.value`` in tangent coordinates.

    ``l_t`` depends only on ``(x_t, u_t)``, so one batch of perturbed trajectories, every step perturbed
    along the same direction, gives the derivatives of all steps at once (and exercises batched ``value``).
    """
    T, nu = U.shape
    n = ndx + nu
    eye = np.eye(n)

    def values(D: Array) -> Array:
        """Per-step costs for perturbations ``D[m, n]`` applied to every step: ``[m, T + 1]``."""
        Xp = plus(
            np.broadcast_to(X, (len(D),) + X.shape), np.broadcast_to(D[:, None, :ndx], (len(D), T + 1, ndx))
        )
        Up = U[None] + D[:, None, ndx:]
        return cost.value(Xp, Up)

    g = values(np.concatenate([h * eye, -h * eye]))
    grad = (g[:n] - g[n:]) / (2 * h)  # [n, T + 1]
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    ei, ej = eye[i.ravel()], eye[j.ravel()]
    hv = values(np.concatenate([h * (ei + ej), h * (ei - ej), h * (-ei + ej), -h * (ei + ej)]))
    m = n * n
    hess = ((hv[:m] - hv[m : 2 * m] - hv[2 * m : 3 * m] + hv[3 * m :]) / (4 * h * h)).reshape(n, n, T + 1)
    hess = np.moveaxis(hess, -1, 0)  # [T + 1, n, n]
    return CostDerivatives(
        l=cost.value(X, U),
        lx=grad[:ndx].T,
        lu=grad[ndx:, :T].T,
        lxx=hess[:, :ndx, :ndx],
        luu=hess[:T, ndx:, ndx:],
        lux=hess[:T, ndx:, :ndx],
    )


def assert_derivatives_match(cost: Cost, X: Array, U: Array, ndx: int, plus: Plus, tol: float = 1e-5) -> None:
    an = cost.evaluate(X, U)
    fd = fd_derivatives(cost, X, U, ndx, plus)
    T, nu = U.shape
    shapes = {"l": (T + 1,), "lx": (T + 1, ndx), "lu": (T, nu), "lxx": (T + 1, ndx, ndx)}
    shapes |= {"luu": (T, nu, nu), "lux": (T, nu, ndx)}
    for name, shape in shapes.items():
        a, f = getattr(an, name), getattr(fd, name)
        assert a.shape == shape, f"{name}: shape {a.shape} != {shape}"
        scale = max(1.0, float(np.max(np.abs(f))))
        np.testing.assert_allclose(a, f, atol=tol * scale, rtol=0, err_msg=f"{name} disagrees with FD")


def random_quadratic(
    rng: np.random.Generator, ndx: int, nu: int, T: int | None, x_ref: Array | None = None, **kw: object
) -> QuadraticCost:
    lead = () if T is None else (T,)

    def psd(k: int) -> Array:
        A = rng.normal(size=lead + (k, k))
        return A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(k)

    return QuadraticCost(
        Q=psd(ndx) + rng.normal(size=lead + (ndx, ndx)) * 0.1,  # asymmetric on purpose: only Q + Q^T matters
        R=psd(nu),
        N=rng.normal(size=lead + (nu, ndx)),
        q=rng.normal(size=lead + (ndx,)),
        r=rng.normal(size=lead + (nu,)),
        c=rng.normal(size=lead) if T is not None else 0.3,
        Qf=psd(ndx)[0] if T is not None else psd(ndx),
        qf=rng.normal(size=ndx),
        cf=0.7,
        x_ref=x_ref,
        u_ref=rng.normal(size=lead + (nu,)),
        **kw,  # type: ignore[arg-type]
    )


def random_state(model: mujoco.MjModel, rng: np.random.Generator, base: Array) -> Array:
    """A state near ``base`` ([qpos, qvel, act]); quaternions are perturbed through mj_integratePos."""
    qpos = base[: model.nq].copy()
    mujoco.mj_integratePos(model, qpos, 0.3 * rng.normal(size=model.nv), 1.0)
    qvel = rng.normal(size=model.nv)
    return np.concatenate([qpos, qvel, rng.normal(size=model.na)])


def mujoco_trajectory(model: mujoco.MjModel, rng: np.random.Generator, T: int) -> tuple[Array, Array]:
    base = np.concatenate([model.qpos0, np.zeros(model.nv + model.na)])
    X = np.stack([random_state(model, rng, base) for _ in range(T + 1)])
    U = rng.uniform(-1, 1, size=(T, model.nu))
    return X, U


# ----------------------------------------------------------------------------- QuadraticCost
@pytest.mark.parametrize("time_varying", [False, True])
def test_quadratic_matches_finite_differences(time_varying: bool) -> None:
    rng = np.random.default_rng(0)
    ndx, nu, T = 4, 2, 5
    x_ref = rng.normal(size=(T + 1, ndx)) if time_varying else rng.normal(size=ndx)
    cost = random_quadratic(rng, ndx, nu, T if time_varying else None, x_ref=x_ref)
    X, U = rng.normal(size=(T + 1, ndx)), rng.normal(size=(T, nu))
    assert_derivatives_match(cost, X, U, ndx, euclidean_plus)
    assert cost.horizon == (T if time_varying else None)


def test_quadratic_value_formula() -> None:
    """Against a direct per-step loop of the documented formula (catches a consistent error in both paths)."""
    rng = np.random.default_rng(1)
    ndx, nu, T = 3, 2, 4
    Q, R = rng.normal(size=(T, ndx, ndx)), rng.normal(size=(T, nu, nu))
    N, q, r = rng.normal(size=(T, nu, ndx)), rng.normal(size=(T, ndx)), rng.normal(size=(T, nu))
    Qf, qf = rng.normal(size=(ndx, ndx)), rng.normal(size=ndx)
    x_ref, u_ref = rng.normal(size=(T + 1, ndx)), rng.normal(size=nu)
    cost = QuadraticCost(Q, R, N=N, q=q, r=r, Qf=Qf, qf=qf, cf=2.0, x_ref=x_ref, u_ref=u_ref)
    X, U = rng.normal(size=(T + 1, ndx)), rng.normal(size=(T, nu))
    expected = []
    for t in range(T):
        dx, du = X[t] - x_ref[t], U[t] - u_ref
        expected.append(0.5 * dx @ Q[t] @ dx + 0.5 * du @ R[t] @ du + du @ N[t] @ dx + q[t] @ dx + r[t] @ du)
    dx = X[T] - x_ref[T]
    expected.append(0.5 * dx @ Qf @ dx + qf @ dx + 2.0)
    np.testing.assert_allclose(cost.value(X, U), expected, rtol=1e-12)
    d = cost.evaluate(X, U)
    np.testing.assert_allclose(d.lxx[0], 0.5 * (Q[0] + Q[0].T))
    np.testing.assert_allclose(d.lux, N)


def test_quadratic_hopper_layout_with_state_diff() -> None:
    """Hopper states (all hinge/slide) with a MuJoCo state_diff: derivatives exact everywhere."""
    model = env_model("Hopper-v5")
    rng = np.random.default_rng(2)
    ndx, T = 2 * model.nv + model.na, 3
    X, U = mujoco_trajectory(model, rng, T)
    X_ref, _ = mujoco_trajectory(model, rng, T)
    cost = random_quadratic(rng, ndx, model.nu, T, x_ref=X_ref, state_diff=mujoco_diff(model))
    assert cost.nx == model.nq + model.nv and cost.ndx == ndx
    assert_derivatives_match(cost, X, U, ndx, mujoco_plus(model))


def test_quadratic_humanoid_layout_at_reference() -> None:
    """Humanoid (free joint): at x == x_ref the tangent derivatives are exact (see quadratic.py docstring)."""
    model = env_model("Humanoid-v5")
    rng = np.random.default_rng(3)
    ndx, T = 2 * model.nv + model.na, 1
    X, U = mujoco_trajectory(model, rng, T)
    cost = random_quadratic(rng, ndx, model.nu, T, x_ref=X, state_diff=mujoco_diff(model))
    assert cost.nx == model.nq + model.nv
    assert_derivatives_match(cost, X, U, ndx, mujoco_plus(model))


# ----------------------------------------------------------------------------- LocomotionCost
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_locomotion_matches_finite_differences(env_id: str) -> None:
    model = env_model(env_id)
    cost = LocomotionCost.for_env(model, final_weight=2.5)  # non-default so the final scaling is tested
    rng = np.random.default_rng(4)
    T = 2
    X, U = mujoco_trajectory(model, rng, T)
    # Put every barrier clearly inside its active region on some steps and clearly inactive on others
    # (FD of a squared hinge is only exact away from its kink).
    for b in cost.barriers:
        above = b.upper - 0.63 * b.margin if np.isfinite(b.upper) else None  # past the upper threshold
        below = b.lower + 0.59 * b.margin if np.isfinite(b.lower) else None  # past the lower threshold
        inside = 0.5 * (b.lower + b.upper) if above is not None and below is not None else None
        if inside is None:
            inside = b.lower + 2 * b.margin if below is not None else b.upper - 2 * b.margin
        X[0, b.qpos_index] = inside
        X[1, b.qpos_index] = above if above is not None else below
        X[2, b.qpos_index] = below if below is not None else above
    ndx = 2 * model.nv + model.na
    assert_derivatives_match(cost, X, U, ndx, mujoco_plus(model))
    d = cost.evaluate(X, U)
    if cost.barriers:
        # The test must actually exercise active barriers.
        assert np.any(np.abs(d.lxx[1:, : model.nv, : model.nv]) > 1.0)


def test_locomotion_upright_term_exact_for_large_tilts() -> None:
    """Only the upright term on a strongly rotated free joint, checked against FD in the rotation vector."""
    model = env_model("Humanoid-v5")
    cost = LocomotionCost(
        nq=model.nq,
        nv=model.nv,
        nu=model.nu,
        velocity_index=0,
        target_velocity=0.0,
        velocity_weight=0.0,
        control_weight=0.0,
        upright_weight=3.0,
        upright_quat_index=3,
        upright_tangent_index=3,
        qpos_tangent_index=qpos_tangent_indices(model),
    )
    rng = np.random.default_rng(5)
    X, U = mujoco_trajectory(model, rng, 2)
    for t in range(3):
        qpos = X[t, : model.nq].copy()
        mujoco.mj_integratePos(
            model, qpos, np.r_[0, 0, 0, rng.normal(size=3) * 1.5, np.zeros(model.nv - 6)], 1.0
        )
        X[t, : model.nq] = qpos
    up_z = 1.0 - cost.value(X, U) / 3.0
    assert np.min(up_z) < 0.8  # really tilted
    assert_derivatives_match(cost, X, U, 2 * model.nv, mujoco_plus(model))


def test_locomotion_thesis_terms_by_hand() -> None:
    """l = w_u |u|^2 + w_v (v - v*)^2 + w_h (z - z*)^2 on a tiny made-up layout (nq = nv = 2)."""
    cost = LocomotionCost(
        nq=2,
        nv=2,
        nu=1,
        velocity_index=0,
        target_velocity=1.5,
        velocity_weight=2.0,
        control_weight=0.1,
        height_index=1,
        target_height=1.0,
        height_weight=3.0,
        final_weight=5.0,
    )
    X = np.array([[0.0, 1.2, 0.5, 9.0], [0.0, 0.8, 1.0, 9.0]])  # [qpos0, qpos1 (height), qvel0 (v), qvel1]
    U = np.array([[2.0]])
    l0 = 0.1 * 4.0 + 2.0 * (0.5 - 1.5) ** 2 + 3.0 * (1.2 - 1.0) ** 2
    l1 = 5.0 * (2.0 * (1.0 - 1.5) ** 2 + 3.0 * (0.8 - 1.0) ** 2)
    np.testing.assert_allclose(cost.value(X, U), [l0, l1])


def test_barrier_shape() -> None:
    """Zero inside the margin, exactly ``weight`` at the bound, C1 across the activation point."""
    cost = LocomotionCost(
        nq=1,
        nv=1,
        nu=1,
        velocity_index=0,
        target_velocity=0.0,
        velocity_weight=0.0,
        control_weight=0.0,
        barriers=[BarrierTerm(0, -0.2, 0.2, 0.1, 10.0)],
    )
    q = np.array([0.0, 0.099, 0.1, 0.2, -0.2, 0.3])
    X = np.stack([np.stack([q, np.zeros_like(q)], -1)] * 2, 1)  # [6, 2, 2]
    v = cost.value(X, np.zeros((6, 1, 1)))[:, 0]
    np.testing.assert_allclose(v, [0, 0, 0, 10, 10, 40], atol=1e-12)
    one_sided = LocomotionCost(
        nq=1,
        nv=1,
        nu=1,
        velocity_index=0,
        target_velocity=0.0,
        velocity_weight=0.0,
        barriers=[(0, 0.7, float("inf"), 0.2, 10.0)],
    )
    Xs = np.array([[[5.0, 0.0]] * 2, [[0.7, 0.0]] * 2])
    np.testing.assert_allclose(one_sided.value(Xs, np.zeros((2, 1, 1)))[:, 1], [0.0, 10.0])


# ----------------------------------------------------------------------------- value / evaluate consistency
Sampler = Callable[[np.random.Generator, int], tuple[Array, Array]]


def _consistency_case(name: str) -> tuple[Cost, Sampler]:
    if name == "quadratic":
        rng = np.random.default_rng(6)
        cost = random_quadratic(rng, 3, 2, None, x_ref=rng.normal(size=3))
        return cost, lambda g, T: (g.normal(size=(T + 1, 3)), g.normal(size=(T, 2)))
    model = env_model(name)
    return LocomotionCost.for_env(model), lambda g, T: mujoco_trajectory(model, g, T)


@pytest.mark.parametrize("case", ["quadratic", "Hopper-v5", "Humanoid-v5"])
def test_value_equals_evaluate_and_batches(case: str) -> None:
    cost, sample = _consistency_case(case)
    rng = np.random.default_rng(7)
    T = 6
    trajs = [sample(rng, T) for _ in range(5)]
    for X, U in trajs:
        np.testing.assert_allclose(cost.value(X, U), cost.evaluate(X, U).l, rtol=1e-12, atol=1e-12)
    Xb = np.stack([X for X, _ in trajs])
    Ub = np.stack([U for _, U in trajs])
    batched = cost.value(Xb, Ub)
    assert batched.shape == (5, T + 1)
    for k, (X, U) in enumerate(trajs):
        np.testing.assert_allclose(batched[k], cost.value(X, U), rtol=1e-12, atol=1e-12)
    # Two batch dims, and one set of controls shared by all candidates (broadcasting).
    batched2 = cost.value(Xb.reshape((5, 1) + Xb.shape[1:]), Ub[0])
    assert batched2.shape == (5, 1, T + 1)
    for k in range(5):
        np.testing.assert_allclose(batched2[k, 0], cost.value(Xb[k], Ub[0]), rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------------- algebra
def _two_costs() -> tuple[QuadraticCost, QuadraticCost, QuadraticCost, Array, Array]:
    rng = np.random.default_rng(8)
    a = random_quadratic(rng, 3, 2, None)
    b = random_quadratic(rng, 3, 2, 4, x_ref=rng.normal(size=(5, 3)))
    c = random_quadratic(rng, 3, 2, None, x_ref=rng.normal(size=3))
    return a, b, c, rng.normal(size=(5, 3)), rng.normal(size=(4, 2))


def _assert_derivs_close(x: CostDerivatives, y: CostDerivatives) -> None:
    for name in ("l", "lx", "lu", "lxx", "luu", "lux"):
        np.testing.assert_allclose(getattr(x, name), getattr(y, name), rtol=1e-12, atol=1e-12, err_msg=name)


def test_sum_and_scaling() -> None:
    a, b, c, X, U = _two_costs()
    da, db, dc = a.evaluate(X, U), b.evaluate(X, U), c.evaluate(X, U)
    s = a + b
    assert isinstance(s, SumCost)
    _assert_derivs_close(s.evaluate(X, U), da + db)
    np.testing.assert_allclose(s.value(X, U), a.value(X, U) + b.value(X, U))
    for scaled in (2.5 * a, a * 2.5, a / 0.4):
        assert isinstance(scaled, ScaledCost)
        _assert_derivs_close(scaled.evaluate(X, U), da.scaled(2.5))
        np.testing.assert_allclose(scaled.value(X, U), 2.5 * a.value(X, U))
    combo = 2.0 * (a + b) + (-1.0) * c
    _assert_derivs_close(combo.evaluate(X, U), (da + db).scaled(2.0) + dc.scaled(-1.0))
    # Check the derivative identities against FD too, not just against each other.
    assert_derivatives_match(combo, X, U, 3, euclidean_plus)


def test_sum_flattens_and_scaling_collapses() -> None:
    a, b, c, X, U = _two_costs()
    nested = (a + b) + (c + a)
    assert isinstance(nested, SumCost) and nested.terms == (a, b, c, a)
    assert SumCost([SumCost([a, b]), c]).terms == (a, b, c)
    total = sum([a, b, c])
    assert isinstance(total, SumCost) and total.terms == (a, b, c)
    twice = 3.0 * (2.0 * a)
    assert isinstance(twice, ScaledCost) and twice.cost is a and twice.factor == 6.0
    assert isinstance(a, BaseCost) and isinstance(a, Cost) and isinstance(nested, Cost)
    with pytest.raises(ValueError, match="at least one term"):
        SumCost([])
    with pytest.raises(ValueError, match="finite"):
        ScaledCost(a, float("nan"))
    with pytest.raises(TypeError):
        _ = a + 1.0  # type: ignore[operator]


def test_sum_with_protocol_only_cost() -> None:
    """A cost that only follows the protocol (not a BaseCost) can be summed with ours."""
    a, _, _, X, U = _two_costs()

    class Constant:
        def evaluate(self, X: Array, U: Array) -> CostDerivatives:
            T, nu = U.shape
            n = X.shape[1]
            z = np.zeros
            return CostDerivatives(
                np.ones(T + 1), z((T + 1, n)), z((T, nu)), z((T + 1, n, n)), z((T, nu, nu)), z((T, nu, n))
            )

        def value(self, X: Array, U: Array) -> Array:
            return np.ones(X.shape[:-1])

    s = a + Constant()
    np.testing.assert_allclose(s.value(X, U), a.value(X, U) + 1.0)
    np.testing.assert_allclose((Constant() + a).evaluate(X, U).l, a.value(X, U) + 1.0)


# ----------------------------------------------------------------------------- shape errors
def test_quadratic_shape_errors() -> None:
    I3, I2 = np.eye(3), np.eye(2)
    with pytest.raises(ValueError, match="Q must have shape"):
        QuadraticCost(np.ones((3, 2)), I2)
    with pytest.raises(ValueError, match="R must have shape"):
        QuadraticCost(I3, np.ones(2))
    with pytest.raises(ValueError, match=r"N must have shape \[2, 3\] or \[T, 2, 3\]"):
        QuadraticCost(I3, I2, N=np.ones((3, 2)))
    with pytest.raises(ValueError, match="q must have shape"):
        QuadraticCost(I3, I2, q=np.ones(2))
    with pytest.raises(ValueError, match="Qf must have shape"):
        QuadraticCost(I3, I2, Qf=np.ones((4, 3, 3)))
    with pytest.raises(ValueError, match="disagree on the horizon"):
        QuadraticCost(np.stack([I3] * 4), I2, r=np.ones((5, 2)))
    with pytest.raises(ValueError, match="disagree on the horizon"):
        QuadraticCost(np.stack([I3] * 4), I2, x_ref=np.ones((4, 3)))  # needs T + 1 = 5 states
    with pytest.raises(ValueError, match="nx == ndx"):
        QuadraticCost(I3, I2, x_ref=np.ones(4))
    with pytest.raises(ValueError, match="x_ref is required"):
        QuadraticCost(I3, I2, state_diff=lambda a, b: b - a)
    with pytest.raises(ValueError, match="non-finite"):
        QuadraticCost(I3, I2, q=[0.0, np.nan, 0.0])

    cost = QuadraticCost(np.stack([I3] * 4), I2)
    X, U = np.zeros((5, 3)), np.zeros((4, 2))
    cost.evaluate(X, U)
    with pytest.raises(ValueError, match="T=4 steps"):
        cost.value(np.zeros((4, 3)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="one more time step"):
        cost.value(X, np.zeros((5, 2)))
    with pytest.raises(ValueError, match="nx=3"):
        cost.value(np.zeros((5, 4)), U)
    with pytest.raises(ValueError, match="nu=2"):
        cost.value(X, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="unbatched"):
        cost.evaluate(X[None], U[None])
    with pytest.raises(ValueError, match="do not broadcast"):
        cost.value(np.zeros((3, 5, 3)), np.zeros((2, 4, 2)))
    with pytest.raises(ValueError, match="at least 2 dims"):
        cost.value(np.zeros(3), U)


def test_locomotion_argument_errors() -> None:
    model = env_model("Humanoid-v5")
    q2t = qpos_tangent_indices(model)
    base = {"nq": model.nq, "nv": model.nv, "nu": model.nu, "velocity_index": 0, "target_velocity": 1.0}
    with pytest.raises(ValueError, match="pass qpos_tangent_index"):
        LocomotionCost(**base)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="quaternion component"):
        LocomotionCost(**base, qpos_tangent_index=q2t, posture=[(4, 0.0, 1.0)])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="out of range"):
        LocomotionCost(**base, qpos_tangent_index=q2t, height_index=model.nq)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="velocity_index"):
        LocomotionCost(**{**base, "velocity_index": model.nv}, qpos_tangent_index=q2t)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="margin"):
        LocomotionCost(**base, qpos_tangent_index=q2t, barriers=[(2, 1.0, 2.0, 0.0, 1.0)])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="lower < upper"):
        LocomotionCost(**base, qpos_tangent_index=q2t, barriers=[(2, 2.0, 1.0, 0.1, 1.0)])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="upright_tangent_index"):
        LocomotionCost(**base, qpos_tangent_index=q2t, upright_weight=1.0, upright_quat_index=3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="not a quaternion"):
        LocomotionCost(**base, qpos_tangent_index=q2t, upright_quat_index=5, upright_tangent_index=3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="control_weight"):
        LocomotionCost(**base, qpos_tangent_index=q2t, control_weight=np.ones(3))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="velocity_weight"):
        LocomotionCost(**base, qpos_tangent_index=q2t, velocity_weight=-1.0)  # type: ignore[arg-type]
    cost = LocomotionCost.for_env(model)
    with pytest.raises(ValueError, match=f"nx={model.nq + model.nv}"):
        cost.value(np.zeros((3, model.nq)), np.zeros((2, model.nu)))


# ----------------------------------------------------------------------------- env defaults
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_for_env_all_envs(env_id: str) -> None:
    env = gymnasium.make(env_id)
    model = env.unwrapped.model
    from_id = LocomotionCost.for_env(env_id)
    from_env = LocomotionCost.for_env(env)
    from_model = LocomotionCost.for_env(model)
    assert from_id.nx == model.nq + model.nv + model.na and from_id.ndx == 2 * model.nv + model.na
    assert from_id.nu == model.nu
    base = env.unwrapped
    x0 = np.concatenate([base.init_qpos, base.init_qvel, np.zeros(model.na)])
    X, U = np.stack([x0] * 4), np.zeros((3, model.nu))
    for cost in (from_env, from_model):
        np.testing.assert_allclose(cost.value(X, U), from_id.value(X, U))
    # At the noise-free initial state (standing still, upright, at the target height) only the velocity
    # error remains: no default barrier or posture term is active at the start.
    v = from_id.value(X, U)
    np.testing.assert_allclose(v, from_id.velocity_weight * from_id.target_velocity**2, rtol=1e-12)
    # Defaults reach the task goals (see the for_env docstring).
    goal = {"Swimmer-v5": 0.3, "Hopper-v5": 1.2, "Walker2d-v5": 1.5}.get(env_id, 0.0)
    assert from_id.target_velocity > goal
    # Overrides are honoured.
    tuned = LocomotionCost.for_env(env, target_velocity=0.9, control_weight=0.5, barrier_weight=0.0)
    assert tuned.target_velocity == 0.9 and np.all(tuned.control_weight == 0.5) and tuned.barriers == ()
    env.close()


def test_gym_health_ranges_match_env_source() -> None:
    hopper = gym_health_ranges("Hopper-v5")
    assert hopper.z_range == (0.7, float("inf")) and hopper.angle_range == (-0.2, 0.2)
    assert (hopper.z_qpos_index, hopper.angle_qpos_index) == (1, 2)  # is_healthy: z, angle = qpos[1:3]
    walker = gym_health_ranges("Walker2d-v5")
    assert walker.z_range == (0.8, 2.0) and walker.angle_range == (-1.0, 1.0)
    assert (walker.z_qpos_index, walker.angle_qpos_index) == (1, 2)
    humanoid = gym_health_ranges("Humanoid-v5")
    assert humanoid.z_range == (1.0, 2.0) and humanoid.angle_range is None and humanoid.z_qpos_index == 2
    for env_id in ("Swimmer-v5", "HalfCheetah-v5"):
        r = gym_health_ranges(env_id)
        assert r.z_range is None and r.angle_range is None
    # Non-default env arguments are read from the instance, and for_env's barriers follow them.
    env = gymnasium.make("Hopper-v5", healthy_angle_range=(-0.3, 0.3))
    assert gym_health_ranges(env).angle_range == (-0.3, 0.3)
    cost = LocomotionCost.for_env(env)
    assert any(b.qpos_index == 2 and (b.lower, b.upper) == (-0.3, 0.3) for b in cost.barriers)
    env.close()


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Walker2d-v5", "Humanoid-v5", "Swimmer-v5"])
def test_health_ranges_healthy_agrees_with_the_envs_own_is_healthy(env_id: str) -> None:
    env = gymnasium.make(env_id)
    base = env.unwrapped
    env.reset(seed=0)
    nq, nv = base.model.nq, base.model.nv
    health = gym_health_ranges(env)
    rng = np.random.default_rng(0)
    x0 = np.concatenate([base.data.qpos, base.data.qvel])
    # Perturbations on the scale of every check's range, so that both verdicts occur often.
    X = x0 + rng.normal(scale=0.3, size=(400, nq + nv)) * rng.integers(0, 2, size=(400, nq + nv))
    X[::50, 3] = np.nan  # a checked entry on Hopper (state_vector()[2:]), an unchecked one on the others
    X = np.concatenate([X, np.zeros((400, base.model.na))], axis=1)
    expected = []
    for x in X:
        base.set_state(x[:nq], x[nq : nq + nv])
        expected.append(bool(getattr(base, "is_healthy", True)))
    got = health.healthy(X.reshape(20, 20, -1), nq, nv)
    assert got.shape == (20, 20)
    np.testing.assert_array_equal(got.ravel(), expected)
    if env_id != "Swimmer-v5":
        assert 0 < sum(expected) < len(expected)
    with pytest.raises(ValueError, match="nq \\+ nv"):
        health.healthy(np.zeros(nq), nq, nv)
    env.close()


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Walker2d-v5", "Humanoid-v5"])
def test_defaults_make_health_bounds_worse_than_standing_still(env_id: str) -> None:
    """Reaching the env's health bound at the target speed costs more than standing still upright.

    This is the property that stops an optimizer from trading torso lean (or crouching) for speed.
    """
    model = env_model(env_id)
    cost = LocomotionCost.for_env(env_id)
    health = gym_health_ranges(env_id)
    x_still = np.concatenate([model.qpos0, np.zeros(model.nv + model.na)])
    if cost.height_index is not None:
        x_still[cost.height_index] = cost.target_height
    candidates = []
    if health.angle_range is not None and health.angle_qpos_index is not None:
        for bound in health.angle_range:
            x = x_still.copy()
            x[health.angle_qpos_index] = bound
            candidates.append(x)
    assert health.z_range is not None and health.z_qpos_index is not None
    x = x_still.copy()
    x[health.z_qpos_index] = health.z_range[0]
    candidates.append(x)
    still = cost.value(np.stack([x_still] * 2), np.zeros((1, model.nu)))[0]
    for x in candidates:
        x = x.copy()
        x[model.nq + cost.velocity_index] = cost.target_velocity
        leaning = cost.value(np.stack([x] * 2), np.zeros((1, model.nu)))[0]
        assert leaning > still, (env_id, x[: model.nq], leaning, still)


def test_for_env_rejects_unknown_model() -> None:
    model = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><joint name='j' type='hinge'/><geom size='0.1'/></body></worldbody>"
        "<actuator><motor joint='j'/></actuator></mujoco>"
    )
    with pytest.raises(ValueError, match="unrecognized model"):
        LocomotionCost.for_env(model)


def test_qpos_tangent_indices() -> None:
    hum = qpos_tangent_indices(env_model("Humanoid-v5"))
    np.testing.assert_array_equal(hum[:7], [0, 1, 2, -1, -1, -1, -1])
    np.testing.assert_array_equal(hum[7:], np.arange(6, 23))
    np.testing.assert_array_equal(qpos_tangent_indices(env_model("Hopper-v5")), np.arange(6))


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Walker2d-v5"])
def test_overspeed_penalty_matches_finite_differences_and_formula(env_id: str) -> None:
    model = env_model(env_id)
    v_max, w_o = 1.4, 7.0
    cost = LocomotionCost.for_env(model, max_velocity=v_max, overspeed_weight=w_o, final_weight=2.0)
    plain = LocomotionCost.for_env(model, final_weight=2.0)
    rng = np.random.default_rng(5)
    X, U = mujoco_trajectory(model, rng, 2)
    # Over the limit on steps 0 and 2 (away from the kink), under it on step 1.
    X[:, model.nq] = [v_max + 0.8, v_max - 0.5, v_max + 0.3]
    ndx = 2 * model.nv + model.na
    assert_derivatives_match(cost, X, U, ndx, mujoco_plus(model))
    over = np.maximum(X[:, model.nq] - v_max, 0.0) ** 2 * w_o
    over[-1] *= 2.0
    np.testing.assert_allclose(cost.value(X, U) - plain.value(X, U), over, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="needs max_velocity"):
        LocomotionCost(nq=3, nv=3, nu=1, velocity_index=0, target_velocity=1.0, overspeed_weight=1.0)


# ----------------------------------------------------------------------------- PhasedCost
def test_phased_cost_takes_each_step_from_its_phase_and_matches_finite_differences() -> None:
    rng = np.random.default_rng(7)
    ndx, nu, T = 3, 2, 6
    first, second = random_quadratic(rng, ndx, nu, None), random_quadratic(rng, ndx, nu, None)
    X, U = rng.normal(size=(T + 1, ndx)), rng.normal(size=(T, nu))
    a, b = first.evaluate(X, U), second.evaluate(X, U)
    for switch in (0, 1, 4, T, T + 3):
        cost = PhasedCost(first, second, switch)
        d = cost.evaluate(X, U)
        for t in range(T + 1):  # states, the final one included
            src = b if t >= switch else a
            np.testing.assert_array_equal(d.l[t], src.l[t])
            np.testing.assert_array_equal(d.lx[t], src.lx[t])
            np.testing.assert_array_equal(d.lxx[t], src.lxx[t])
        for t in range(T):
            src = b if t >= switch else a
            np.testing.assert_array_equal(d.lu[t], src.lu[t])
            np.testing.assert_array_equal(d.luu[t], src.luu[t])
            np.testing.assert_array_equal(d.lux[t], src.lux[t])
        batch_X, batch_U = np.stack([X, 2 * X]), np.stack([U, -U])
        np.testing.assert_allclose(cost.value(batch_X, batch_U)[0], d.l)
        np.testing.assert_allclose(cost.value(batch_X, batch_U)[1], cost.evaluate(2 * X, -U).l)
        assert_derivatives_match(cost, X, U, ndx, euclidean_plus)


def test_a_phased_cost_window_sees_the_switch_where_the_episode_does() -> None:
    rng = np.random.default_rng(8)
    ndx, nu, T, H = 2, 1, 12, 4
    cost = PhasedCost(random_quadratic(rng, ndx, nu, None), random_quadratic(rng, ndx, nu, None), switch_step=7)
    X, U = rng.normal(size=(T + 1, ndx)), rng.normal(size=(T, nu))
    whole = cost.value(X, U)
    for start in range(T - H + 1):
        window = cost.for_window(start, H).value(X[start : start + H + 1], U[start : start + H])
        # Every step of the window but its final state (a window's own terminal term) is the episode's.
        np.testing.assert_allclose(window[:H], whole[start : start + H])
    with pytest.raises(ValueError, match="switch_step"):
        PhasedCost(cost.before, cost.after, -1)
    with pytest.raises(TypeError, match="Cost protocol"):
        PhasedCost(cost.before, "walk", 3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="window starts"):
        cost.for_window(-1, H)


def test_mpc_plans_each_window_with_the_phase_it_falls_in() -> None:
    """A point mass told to sit at +1 for 15 steps and at -1 after: receding-horizon windows that see the
    switch coming move it over in time, and the planner hands MPC the windows' costs."""
    from sb3_gps.dynamics.analytic import LinearDynamics
    from sb3_gps.trajopt.mpc import MPC
    from sb3_gps.trajopt.planner import TrajectoryPlanner

    dyn = LinearDynamics(A=np.array([[1.0, 0.1], [0.0, 1.0]]), B=np.array([[0.0], [0.1]]))

    def hold(target: float) -> QuadraticCost:
        return QuadraticCost(Q=np.diag([10.0, 0.1]), R=np.array([[0.01]]), x_ref=np.array([target, 0.0]))

    cost = PhasedCost(hold(1.0), hold(-1.0), switch_step=15)
    mpc = MPC(dyn, cost, horizon=10, iterations_per_step=2, cost_for_window=cost.for_window)
    res = mpc.run(np.zeros(2), 30)
    assert np.all(np.abs(res.X[7:10, 0] - 1.0) < 0.05)  # held at +1 before the switch comes in view
    assert res.X[12, 0] < res.X[9, 0] - 0.2  # the windows see the switch coming and leave early
    assert np.all(np.abs(res.X[22:, 0] + 1.0) < 0.05)  # then at -1
    blind = MPC(dyn, cost, horizon=10, iterations_per_step=2).run(np.zeros(2), 30)
    assert np.all(np.abs(blind.X[7:, 0] - 1.0) < 0.05)  # without windowed costs every window is at step 0
    planner = TrajectoryPlanner(dyn, cost, mpc_horizon=10)
    assert planner.mpc.cost_for_window is not None
    assert TrajectoryPlanner(dyn, hold(1.0), mpc_horizon=10).mpc.cost_for_window is None


def test_the_prancing_walker_switches_to_its_prance_after_2_5_seconds() -> None:
    cost = default_cost(PRANCING_WALKER_ID)
    assert isinstance(cost, PhasedCost)
    assert cost.switch_step == 250  # 2.5 s at the thesis walker's 0.01 s
    walk, prance = cost.before, cost.after
    # Each phase carries the thesis walker's declared penetration penalty (its default cost's second term).
    assert isinstance(walk, SumCost) and isinstance(prance, SumCost)
    assert [type(t) for t in walk.terms] == [LocomotionCost, GroundPenetrationCost] == [type(t) for t in prance.terms]
    walk, prance = walk.terms[0], prance.terms[0]
    assert walk.target_velocity == LocomotionCost.for_env("sb3_gps/ThesisWalker2d-v0").target_velocity
    assert (prance.target_velocity, prance.target_height, prance.height_weight) == (1.0, 1.35, 30.0)
    assert [b.weight for b in prance.barriers] == [b.weight for b in walk.barriers]
    with pytest.raises(ValueError, match="walker"):
        prancing_walker_cost("Hopper-v5")
    with pytest.raises(ValueError, match="switch_time"):
        prancing_walker_cost(switch_time=0.0)
