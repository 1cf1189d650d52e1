"""GroundPenetrationCost: depths against MuJoCo's own contacts and a closed form, derivatives against finite
differences, and its errors."""

from __future__ import annotations

import pickle

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import sb3_gps  # noqa: F401  (registers the thesis models)
from sb3_gps.costs.ground import GroundPenetrationCost

BALL_XML = """
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1" pos="0 0 {floor}"/>
    <body name="ball" pos="0 0 1">
      <joint name="z" type="slide" axis="0 0 1"/>
      <geom name="ball" type="sphere" size="0.1" mass="1"/>
    </body>
    <body name="box" pos="1 0 1">
      <joint name="bz" type="slide" axis="0 0 1"/>
      <geom name="box" type="box" size="0.1 0.1 0.1" mass="1"/>
    </body>
  </worldbody>
  <actuator><motor joint="z"/></actuator>
</mujoco>
"""


def ball_model(floor: float = 0.0) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(BALL_XML.format(floor=floor))


def states(model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    return np.concatenate([qpos, np.zeros((len(qpos), model.nv))], axis=1)


def test_a_sphere_costs_nothing_above_the_allowance_and_the_weight_at_the_bound() -> None:
    m = ball_model(floor=0.2)
    cost = GroundPenetrationCost(m, ["ball"], allowance=0.01, bound=0.03, weight=7.0)
    # The ball's centre is at 1 + qpos[0]; its bottom at 0.9 + qpos[0]; the floor at 0.2.
    bottoms = np.array([0.25, 0.2 - 0.005, 0.2 - 0.03, 0.2 - 0.05])
    qpos = np.stack([bottoms - 0.9, np.zeros(4)], axis=1)
    X, U = states(m, qpos), np.zeros((3, 1))
    depth = 0.2 - bottoms
    expected = 7.0 * (np.maximum(0.0, depth - 0.01) / 0.02) ** 2
    np.testing.assert_allclose(cost.value(X, U), expected, rtol=1e-12, atol=1e-12)
    assert cost.value(X, U)[2] == pytest.approx(7.0)
    np.testing.assert_allclose(cost.evaluate(X, U).l, expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("env_id", ["sb3_gps/ThesisWalker2d-v0", "sb3_gps/ThesisHopper-v0"])
def test_the_depths_equal_mujocos_contact_distances(env_id: str) -> None:
    env = gym.make(env_id)
    m = env.unwrapped.model  # type: ignore[attr-defined]
    cost = GroundPenetrationCost(m, allowance=0.0, bound=0.03)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(3)
    compared = 0
    for _ in range(20):
        q = m.qpos0.copy()
        q[1] -= 0.02 + 0.1 * rng.random()
        q[2:] += 0.3 * rng.standard_normal(m.nq - 2)
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        deepest: dict[int, float] = {}
        for i in range(d.ncon):
            c = d.contact[i]
            geom = int(c.geom2 if c.geom1 == 0 else c.geom1)
            deepest[geom] = max(deepest.get(geom, 0.0), -float(c.dist))
        depth, _ = cost._depths(q[None], jacobians=False)
        for geom, mujoco_depth in deepest.items():
            ours = max(depth[0, e] for e in range(depth.shape[1]) if cost._end_geom[e] == geom)
            assert ours == pytest.approx(mujoco_depth, abs=1e-9)
            compared += 1
    env.close()
    assert compared >= 10


def penetrating_trajectory(env_id: str, T: int = 4) -> tuple[GroundPenetrationCost, np.ndarray, np.ndarray]:
    env = gym.make(env_id)
    m = env.unwrapped.model  # type: ignore[attr-defined]
    cost = GroundPenetrationCost(m, allowance=0.005, bound=0.03, weight=3.0)
    rng = np.random.default_rng(0)
    qpos = np.tile(m.qpos0, (T + 1, 1))
    qpos[:, 1] -= 0.12 + 0.04 * rng.random(T + 1)  # the standing feet touch the floor; sink them
    qpos[:, 2:] += 0.1 * rng.standard_normal((T + 1, m.nq - 2))
    X = np.concatenate([qpos, rng.standard_normal((T + 1, m.nv))], axis=1)
    env.close()
    return cost, X, rng.standard_normal((T, m.nu))


@pytest.mark.parametrize("env_id", ["sb3_gps/ThesisWalker2d-v0", "sb3_gps/ThesisHopper-v0"])
def test_the_gradient_equals_central_differences(env_id: str) -> None:
    cost, X, U = penetrating_trajectory(env_id)
    der = cost.evaluate(X, U)
    assert np.all(der.l > 0.0), "every state of the test trajectory should penetrate"
    nv, eps = cost.model.nv, 1e-6
    fd = np.zeros((X.shape[0], cost.ndx))
    for i in range(nv):  # planar models: qpos moves linearly with its dof
        step = np.zeros(X.shape[1])
        step[i] = eps
        fd[:, i] = (cost.value(X + step, U) - cost.value(X - step, U)) / (2 * eps)
    np.testing.assert_allclose(der.lx, fd, atol=1e-6 * max(1.0, np.abs(fd).max()))
    assert not np.any(der.lu) and not np.any(der.luu) and not np.any(der.lux)


def test_the_hessian_is_the_gauss_newton_one_from_differenced_depths() -> None:
    cost, X, U = penetrating_trajectory("sb3_gps/ThesisWalker2d-v0")
    der = cost.evaluate(X, U)
    nv, eps, s = cost.model.nv, 1e-6, 1.0 / (cost.bound - cost.allowance)
    Q = X[:, : cost.model.nq]
    depth, _ = cost._depths(Q, jacobians=False)
    J = np.zeros(depth.shape + (nv,))
    for i in range(nv):
        step = np.zeros(Q.shape[1])
        step[i] = eps
        J[..., i] = (cost._depths(Q + step, False)[0] - cost._depths(Q - step, False)[0]) / (2 * eps)
    active = (depth > cost.allowance).astype(float)
    expected = np.einsum("te,tei,tej->tij", 2 * cost.weight * s**2 * active, J, J)
    np.testing.assert_allclose(der.lxx[:, :nv, :nv], expected, atol=1e-5 * np.abs(expected).max())
    assert not np.any(der.lxx[:, nv:, :]) and not np.any(der.lxx[:, :, nv:])
    assert np.all(np.linalg.eigvalsh(der.lxx) > -1e-9)


def test_value_is_batched_and_survives_pickling() -> None:
    cost, X, U = penetrating_trajectory("sb3_gps/ThesisHopper-v0")
    batch = np.stack([X, X + 0.01])
    values = cost.value(batch, np.stack([U, U]))
    assert values.shape == (2, X.shape[0])
    np.testing.assert_array_equal(values[0], cost.value(X, U))
    clone = pickle.loads(pickle.dumps(cost))
    np.testing.assert_array_equal(clone.value(X, U), cost.value(X, U))


def test_bad_input_gets_a_clear_error() -> None:
    m = ball_model()
    with pytest.raises(ValueError, match="box"):
        GroundPenetrationCost(m, ["box"])
    with pytest.raises(ValueError, match="unknown geom"):
        GroundPenetrationCost(m, ["nothing"])
    with pytest.raises(ValueError, match="allowance < bound"):
        GroundPenetrationCost(m, allowance=0.05, bound=0.03)
    with pytest.raises(ValueError, match="weight"):
        GroundPenetrationCost(m, weight=-1.0)
    no_floor = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><joint type='slide'/><geom type='sphere' size='0.1'/></body></worldbody></mujoco>"
    )
    with pytest.raises(ValueError, match="ground plane"):
        GroundPenetrationCost(no_floor)
    with pytest.raises(TypeError, match="not a Gymnasium MuJoCo env"):
        GroundPenetrationCost.for_env("CartPole-v1")
    cost = GroundPenetrationCost(m, ["ball"])
    with pytest.raises(ValueError):
        cost.value(np.zeros((3, 5)), np.zeros((2, 1)))
