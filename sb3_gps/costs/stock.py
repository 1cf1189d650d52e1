"""The stock Gymnasium MuJoCo envs' own per-step reward, as a cost: ``l(x_t, u_t) = -r(x_t, u_t) + barrier(x_t)``.

:class:`StockRewardCost` reproduces ``env.step``'s reward for the 11 MuJoCo v5 envs of Gymnasium. Most of
these rewards read the simulation *after* the step: the forward velocity is ``(x_after - x_before) / dt``,
Reacher and Pusher read body positions, Humanoid, HumanoidStandup and Ant the contact forces ``cfrc_ext``.
The cost therefore simulates the step itself, exactly as ``env.step`` does it (``data.ctrl = u``,
``mj_step(nstep=frame_skip)``, ``mj_rnePostConstraint``, on an ``MjData`` of its own with the solver
warmstart zero, as right after ``env.reset``), and reads the same ``MjData`` fields the env reads. Note
that after ``mj_step`` MuJoCo's kinematic fields (``xpos``, ``xipos``, ``site_xpos``) are those of the last
physics substep's *start*; the cost reads them there too, as the env does.

One quantity is not a function of ``(x_t, u_t)`` in the env: Ant and Humanoid read their position *before*
the step from ``data.xpos`` / ``data.xipos``, which after an earlier ``env.step`` are a substep stale. The
cost uses the kinematics of ``x_t`` itself, which is what the env reads right after ``reset`` or
``set_state``.

Derivatives. The reward is ``r = rho(z) - w_u ||u||^2`` where ``z(x, u)`` is a short vector of read-outs
(positions before and after the step, contact forces, velocities) and ``rho`` an analytic function (linear
velocity terms, squared and clipped contact forces, distances, alive indicators). The control term and the
barriers have exact derivatives. The Jacobian ``J = dz / d(dx, du)`` is taken by finite differences through
the exact simulation, batched over time; gradients are ``-grad rho(z) J``, Hessians Gauss-Newton
``J^T (-hess rho(z)) J``: exact in ``rho``, without the simulation's own second derivatives (which iLQG
drops for the dynamics too). ``-hess rho`` is positive semi-definite for every env, so are the Hessians.
The contact-force terms' curvature is left out by default (see ``contact_hessian``).
Alive/healthy indicators are piecewise constant: their value is included, their derivatives are zero, and
the barriers carry the gradient that keeps a trajectory healthy.

State layout (as :class:`sb3_gps.dynamics.mujoco.MujocoDynamics`): ``x = [qpos, qvel, act]``, tangent
deviations ``[dqpos (nv), dqvel (nv), dact (na)]``.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from sb3_gps.costs.base import Array, BaseCost, CostDerivatives, check_trajectory
from sb3_gps.costs.ground import GroundPenetrationCost
from sb3_gps.costs.locomotion import HealthRanges, LocomotionCost, gym_health_ranges, qpos_tangent_indices
from sb3_gps.costs.phased import PRANCING_WALKER_ID, PhasedCost, prancing_walker_cost

if TYPE_CHECKING:
    import gymnasium
    import mujoco

STOCK_ENVS: tuple[str, ...] = (
    "Ant",
    "HalfCheetah",
    "Hopper",
    "Humanoid",
    "HumanoidStandup",
    "InvertedDoublePendulum",
    "InvertedPendulum",
    "Pusher",
    "Reacher",
    "Swimmer",
    "Walker2d",
)
"""The Gymnasium MuJoCo v5 envs whose reward :class:`StockRewardCost` implements."""

LOCOMOTION_ENVS: tuple[str, ...] = ("HalfCheetah", "Hopper", "Humanoid", "Swimmer", "Walker2d")
"""The stock envs whose default cost (:func:`default_cost`) is the locomotion cost; the others get the stock reward."""

COST_CHOICES: tuple[str, ...] = ("locomotion", "stock")
"""The names :func:`default_cost` accepts."""

_TIME_ORIGIN = 1.0  # simulations start here; a diverged (reset) simulation shows as time < origin


def stock_env_family(env: gymnasium.Env[Any, Any]) -> str | None:
    """Which stock v5 env ``env`` is (``"Hopper"``, ``"Reacher"``, ...), or ``None`` for any other env.

    The test is the exact class of ``env.unwrapped``: a subclass may change the reward, so it is not
    recognized.

    :param env: a made env (wrappers allowed).
    :return: the family name from :data:`STOCK_ENVS`, or ``None``.
    """
    cls = type(env.unwrapped)
    module = cls.__module__
    if not (module.startswith("gymnasium.envs.mujoco.") and module.endswith("_v5")):
        return None
    name = cls.__name__.removesuffix("Env")
    return name if name in STOCK_ENVS else None


def default_cost(
    env: str | gymnasium.Env[Any, Any], choice: str | None = None, *, n_threads: int | None = None
) -> BaseCost:
    """The cost a GPS algorithm uses when given ``cost=None``, ``"locomotion"`` or ``"stock"``.

    ``None`` means :meth:`LocomotionCost.for_env <sb3_gps.costs.locomotion.LocomotionCost.for_env>` for
    Swimmer, Hopper, Walker2d, HalfCheetah and Humanoid (:data:`LOCOMOTION_ENVS`) and for any env that is not
    one of the 11 stock v5 envs (the thesis models, for instance; an unsupported model raises its error), but
    :func:`~sb3_gps.costs.phased.prancing_walker_cost` for ``sb3_gps/ThesisWalker2dPrancing-v0``, and
    :class:`StockRewardCost` for Ant, HumanoidStandup, InvertedPendulum, InvertedDoublePendulum, Pusher and
    Reacher. A locomotion cost gains the :class:`~sb3_gps.costs.ground.GroundPenetrationCost` that an env
    declares for its contacts (:class:`~sb3_gps.costs.ground.GroundPenaltyPreference`; the thesis walkers do,
    :mod:`sb3_gps.envs.thesis_models`).

    The stock costs are :class:`StockRewardCost`'s defaults except the pendulums'. InvertedPendulum's reward (an
    alive bonus) is flat wherever the pole is healthy, so that a short-horizon planner sees nothing of where the
    episode is heading (measured with MPCGuidedGPS' replanning teacher, reset seeds 1000-1004, exploration
    0.05: under the plain stock cost the pole fell within 80 steps with 20-step windows, within 25 with
    80-step ones, although no window's backward pass failed). It gets three additions, none changing the
    reward (:meth:`StockRewardCost.reward`) itself:

    * ``barrier_margin=0.2``, the whole half-width of the healthy ``|angle| < 0.2``: the barrier is then the
      quadratic ``250 angle^2`` from upright on (with the default margin 0.1 it is zero, and the cost flat,
      while ``|angle| < 0.1``, and the plan only reacts once the pole is halfway out);
    * a barrier on the cart's rail, ``|qpos[0]| < 1`` (the limited ``slider`` joint) with margin 1, i.e.
      ``10 x^2``: nothing in the reward stops the cart drifting while it balances, and at the rail's end
      the cart stops and the pole falls (measured: the cart reached it after 300 steps);
    * ``control_regularization=0.1`` (:data:`PENDULUM_CONTROL_REGULARIZATION`): the reward has no control
      cost, and with 0.01 the plans were bang-bang enough that one seed in five fell within 1000 steps.

    With these and a teacher window of 20 steps (the ``vs-ppo-model`` suite's setting; 80 steps still
    fail) the teacher keeps the pole up for all 1000 steps from seeds 1000-1004.

    InvertedDoublePendulum's cost gets the same rail barrier, as ``x^2`` (:data:`DOUBLE_PENDULUM_RAIL_WEIGHT`,
    the weight of its only barrier): its distance penalty pulls the tip up but nothing keeps the cart off the
    rail's ends. With it, 20-step windows and no noise the teacher kept the pole up for 300 of 300 steps from
    seeds 1000-1001 (without it: 195 and 38); under exploration noise it is not yet robust (the measurements
    are in :data:`sb3_gps.bench.registry.MODEL_ALGOS`). A weight of 10 or 100 was worse.

    :param env: an env id or a made env (then its registered id, if any, gives the locomotion cost, as
        ``LocomotionCost.for_env(env_id)``).
    :param choice: ``None``, ``"locomotion"`` or ``"stock"``.
    :param n_threads: simulation threads of a :class:`StockRewardCost`.
    :return: the cost.
    :raises ValueError: for an unknown ``choice``, or an env that has no cost of that kind.
    :raises TypeError: for an env that is not a Gymnasium MuJoCo env.
    """
    import gymnasium
    import mujoco

    if choice is not None and choice not in COST_CHOICES:
        raise ValueError(f"the cost must be a Cost, None or one of {COST_CHOICES}, got {choice!r}")
    made = gymnasium.make(env) if isinstance(env, str) else env
    try:
        if not isinstance(getattr(made.unwrapped, "model", None), mujoco.MjModel):
            raise TypeError(f"{type(made.unwrapped).__name__} is not a Gymnasium MuJoCo env: it has no default cost")
        if choice is None:
            family = stock_env_family(made)
            choice = "stock" if family is not None and family not in LOCOMOTION_ENVS else "locomotion"
        if choice == "stock":
            return StockRewardCost(made, n_threads=n_threads, **_default_stock_settings(made))
        spec = made.unwrapped.spec
        motion: BaseCost
        if spec is not None and spec.id == PRANCING_WALKER_ID:
            motion = prancing_walker_cost(made)
        else:
            motion = LocomotionCost.for_env(made if spec is None else spec.id)
        return _with_ground_penalty(motion, GroundPenetrationCost.declared_by(made))
    finally:
        if isinstance(env, str):
            made.close()


def _with_ground_penalty(cost: BaseCost, ground: GroundPenetrationCost | None) -> BaseCost:
    """``cost`` plus an env's declared ground penalty; inside each phase of a :class:`PhasedCost`, so that the sum
    stays phased and every MPC window sees the switch."""
    if ground is None:
        return cost
    if isinstance(cost, PhasedCost):
        return PhasedCost(cost.before + ground, cost.after + ground, cost.switch_step)
    return cost + ground


PENDULUM_CONTROL_REGULARIZATION = 0.1
"""``control_regularization`` of InvertedPendulum's default cost (see :func:`default_cost`)."""
DOUBLE_PENDULUM_RAIL_WEIGHT = 1.0
"""``barrier_weight`` of InvertedDoublePendulum's default cost, whose only barrier is the cart's rail (see
:func:`default_cost`)."""


def _default_stock_settings(env: gymnasium.Env[Any, Any]) -> dict[str, Any]:
    """The :class:`StockRewardCost` keyword arguments of :func:`default_cost` for ``env`` (none but for
    the two pendulums; see :func:`default_cost`)."""
    family = stock_env_family(env)
    if family not in ("InvertedPendulum", "InvertedDoublePendulum"):
        return {}
    import mujoco

    model: Any = env.unwrapped.model  # type: ignore[attr-defined]
    slider = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "slider"))
    if slider < 0 or not model.jnt_limited[slider]:
        raise ValueError(f"{family}'s default cost needs the model's limited joint 'slider'")
    lo, hi = (float(v) for v in model.jnt_range[slider])
    rail = ((int(model.jnt_qposadr[slider]), lo, hi, 0.5 * (hi - lo)),)
    if family == "InvertedDoublePendulum":
        # Its only barrier is the rail's, so the weight sets the rail's alone: x^2 per step.
        return {"barrier_weight": DOUBLE_PENDULUM_RAIL_WEIGHT, "extra_barriers": rail}
    return {
        "barrier_margin": 0.2,
        "control_regularization": PENDULUM_CONTROL_REGULARIZATION,
        "extra_barriers": rail,
    }


class _Barrier(NamedTuple):
    x_index: int
    tangent_index: int
    lower: float
    upper: float
    margin: float


class StockRewardCost(BaseCost):
    """Minus a stock Gymnasium MuJoCo v5 env's own per-step reward, plus barriers on its health ranges.

    Per step ``l_t = -r(x_t, u_t) + b(x_t)``; the final state gets ``l_T = b(x_T)``. ``r`` is exactly
    ``env.step``'s reward (see the module docstring for how it is computed and differentiated); ``b`` is a
    one-sided squared hinge per health bound, zero while the coordinate stays ``margin`` inside the range
    and ``barrier_weight`` when it touches the bound, on the coordinates the env's termination checks. The
    weights are read from the env instance, so an env made with non-default reward weights gets its own.

    ======================  =================  =================================================================
    env                     barrier ranges     reward terms (``'``: after the step; ``c``: ``cfrc_ext``)
    ======================  =================  =================================================================
    Ant                     ``0.2 <= z <= 1``  ``w_f (x' - x) / dt`` (main body), ``h healthy'``,
                                               ``-w_c sum clip(c', -1, 1)^2``, ``-w_u |u|^2``
    HalfCheetah             --                 ``w_f (x' - x) / dt``, ``-w_u |u|^2``
    Hopper                  z, pitch, state    ``w_f (x' - x) / dt``, ``h healthy'``, ``-w_u |u|^2``
    Humanoid                ``1 < z < 2``      ``w_f (com_x' - com_x) / dt``, ``h healthy'``,
                                               ``-min(w_c sum c'^2, 10)``, ``-w_u |u|^2``
    HumanoidStandup         --                 ``z' / timestep + 1``, ``-min(w_c sum c'^2, 10)``, ``-w_u |u|^2``
    InvertedDoublePendulum  -- (see below)     ``10 [y' > 1] - 0.01 x'^2 - (y' - 2)^2`` (tip site),
                                               ``-1e-3 v1'^2 - 5e-3 v2'^2``
    InvertedPendulum        ``|angle| < 0.2``  ``[|angle'| <= 0.2 and finite]``
    Pusher                  --                 ``-w_n |obj' - tip'| - w_d |obj' - goal'|``, ``-w_u |u|^2``
    Reacher                 --                 ``-w_d |tip' - target'|``, ``-w_u |u|^2``
    Swimmer                 --                 ``w_f (x' - x) / dt``, ``-w_u |u|^2``
    Walker2d                z, pitch           ``w_f (x' - x) / dt``, ``h healthy'``, ``-w_u |u|^2``
    ======================  =================  =================================================================

    Health ranges are those of :func:`~sb3_gps.costs.locomotion.gym_health_ranges` (the env's own
    ``_healthy_*_range`` attributes); InvertedPendulum's ``|qpos[1]| <= 0.2`` is in its ``step`` source and
    taken from there. InvertedDoublePendulum terminates on the tip *site* height, not a state coordinate:
    its alive bonus is in the value, and its distance penalty ``(y - 2)^2`` already pulls the tip up, so it
    gets no barrier.

    The table is this class' default. The GPS classes' default cost (:func:`default_cost`) differs from it
    on the pendulums alone. InvertedPendulum's gets barrier margin 0.2 (the barrier is ``250 angle^2`` from
    upright), a barrier ``10 x^2`` on the cart's rail ``|x| < 1`` and ``control_regularization=0.1``, because
    its alive bonus gives a planner no gradient inside the healthy range; InvertedDoublePendulum's gets the
    rail barrier as ``x^2`` (see :func:`default_cost` for the measurements).

    :param env: an env id such as ``"Reacher-v5"`` (made with default arguments) or a made env instance.
    :param barrier_weight: cost of touching a health bound, per step; ``None`` means ``10 h`` with ``h``
        the env's healthy reward (1 for InvertedPendulum). 0 removes the barriers.
    :param barrier_margin: distance from a bound at which a barrier starts; ``None`` means
        ``min(0.2, width / 4)`` of each range.
    :param extra_barriers: more barriers of the same form, each ``(state index, lower, upper, margin)`` on
        ``x[index]`` (a ``qpos`` entry that is not a quaternion's, or a ``qvel`` one), with its own margin;
        e.g. the cart's rail ``|qpos[0]| < 1`` of the pendulums (:func:`default_cost`). Default none.
    :param control_regularization: ``c >= 0``: adds ``c |u|^2`` to every step's cost (default 0: the value is
        exactly minus the reward). InvertedPendulum and InvertedDoublePendulum have no control cost, so their
        ``l_uu`` is 0 and iLQG's ``Q_uu`` is ``B^T V_xx' B`` alone; a ``c > 0`` adds curvature in the controls
        (InvertedPendulum's default cost uses 0.1, see :func:`default_cost`). (At a ``ctrlrange`` bound, where
        MuJoCo clamps the control, the control derivatives are taken into the box, as
        :meth:`MujocoDynamics.linearize <sb3_gps.dynamics.mujoco.MujocoDynamics.linearize>` takes ``B``;
        see :func:`~sb3_gps.dynamics.mujoco.control_fd_directions`.)
    :param contact_hessian: include the contact-force terms' Gauss-Newton curvature ``2 w_c J_c^T J_c`` (Ant,
        Humanoid, HumanoidStandup) in the Hessians. Off by default: contact forces are stiff in the state
        (``J_c`` reaches 1e5-1e6 at touchdown), so that curvature reaches 1e9 and makes iLQG's ``Q_uu`` so
        ill-conditioned that MPCGuidedGPS's teacher labels turned numerically indefinite on Ant-v5 and
        HumanoidStandup-v5. The terms' values and gradients are always included.
    :param fd_eps: finite-difference step of the read-out Jacobians (tangent space and controls).
    :param fd_centered: central differences (twice the simulations, second-order accurate); forward ones
        otherwise, as :meth:`~sb3_gps.dynamics.mujoco.MujocoDynamics.linearize` by default.
    :param n_threads: threads simulating the steps; ``None`` means the number of CPU cores.
    :raises TypeError: if ``env`` is neither an id nor an env, or is not a Gymnasium MuJoCo env.
    :raises ValueError: if it is a MuJoCo env without a known reward (not one of the 11 v5 envs), or on
        invalid settings.
    """

    def __init__(
        self,
        env: str | gymnasium.Env[Any, Any],
        *,
        barrier_weight: float | None = None,
        barrier_margin: float | None = None,
        extra_barriers: Sequence[tuple[int, float, float, float]] = (),
        control_regularization: float = 0.0,
        contact_hessian: bool = False,
        fd_eps: float = 1e-6,
        fd_centered: bool = False,
        n_threads: int | None = None,
    ) -> None:
        import gymnasium
        import mujoco

        if isinstance(env, str):
            made = gymnasium.make(env)
            try:
                self._setup(made, barrier_weight, barrier_margin, extra_barriers)
            finally:
                made.close()
        elif isinstance(env, gymnasium.Env):
            self._setup(env, barrier_weight, barrier_margin, extra_barriers)
        else:
            raise TypeError(f"StockRewardCost needs an env id or a gymnasium.Env, got {type(env).__name__}")
        if not (np.isfinite(control_regularization) and control_regularization >= 0.0):
            raise ValueError(f"control_regularization must be finite and non-negative, got {control_regularization}")
        self.control_regularization = float(control_regularization)
        self.contact_hessian = bool(contact_hessian)
        if not (np.isfinite(fd_eps) and fd_eps > 0.0):
            raise ValueError(f"fd_eps must be a positive finite number, got {fd_eps}")
        if n_threads is not None and n_threads < 1:
            raise ValueError(f"n_threads must be >= 1, got {n_threads}")
        self.fd_eps = float(fd_eps)
        self.fd_centered = bool(fd_centered)
        self.n_threads = int(n_threads or os.cpu_count() or 1)
        self._template_size = int(mujoco.mj_stateSize(self.model, self._spec))
        self._datas: list[mujoco.MjData] = []
        self._pool: ThreadPoolExecutor | None = None
        # The MjData are shared by all callers: one batch at a time (callers may be rollout threads).
        self._lock = threading.Lock()

    @classmethod
    def for_env(cls, env: str | gymnasium.Env[Any, Any], **kwargs: Any) -> StockRewardCost:
        """The stock-reward cost of an env id or env instance (same as the constructor).

        :param env: an env id such as ``"Reacher-v5"`` or a made env.
        :param kwargs: the constructor's keyword arguments.
        :return: the cost.
        """
        return cls(env, **kwargs)

    # ------------------------------------------------------------------ setup
    def _setup(
        self,
        env: gymnasium.Env[Any, Any],
        barrier_weight: float | None,
        margin: float | None,
        extra: Sequence[tuple[int, float, float, float]],
    ) -> None:
        import mujoco

        base: Any = env.unwrapped
        model = getattr(base, "model", None)
        if not isinstance(model, mujoco.MjModel):
            raise TypeError(
                f"StockRewardCost needs a Gymnasium MuJoCo env; {type(base).__name__} has no mujoco.MjModel"
            )
        family = stock_env_family(env)
        if family is None:
            raise ValueError(
                f"StockRewardCost: unknown model {type(base).__module__}.{type(base).__name__}; the reward is "
                f"known for the Gymnasium MuJoCo v5 envs {', '.join(STOCK_ENVS)} (their exact classes)"
            )
        self.family = family
        self.env_id: str | None = None if base.spec is None else str(base.spec.id)
        self.model: mujoco.MjModel = model
        self.frame_skip = int(base.frame_skip)
        self.dt = float(model.opt.timestep) * self.frame_skip
        self.nq, self.nv, self.na, self.nu = int(model.nq), int(model.nv), int(model.na), int(model.nu)
        from sb3_gps.dynamics.tangent import JointLayout

        self._layout = JointLayout.from_model(model)
        from sb3_gps.dynamics.mujoco import control_bounds_of

        # Where MuJoCo clamps the controls: evaluate's control differences step into the box there.
        self._clamp_bounds = control_bounds_of(model)
        self._spec = int(
            mujoco.mjtState.mjSTATE_TIME.value
            | mujoco.mjtState.mjSTATE_QPOS.value
            | mujoco.mjtState.mjSTATE_QVEL.value
            | mujoco.mjtState.mjSTATE_ACT.value
            | mujoco.mjtState.mjSTATE_CTRL.value
        )
        # Reward constants, read from the instance (the names are those of the v5 sources).

        def g(name: str) -> float:
            return float(getattr(base, name, 0.0))

        self.healthy_reward = g("_healthy_reward")
        if family in ("Pusher", "Reacher"):
            self.control_weight = g("_reward_control_weight")
        elif family in ("InvertedPendulum", "InvertedDoublePendulum"):
            self.control_weight = 0.0
        else:
            self.control_weight = g("_ctrl_cost_weight")
        self.forward_weight = g("_forward_reward_weight")
        standup = family == "HumanoidStandup"
        self.contact_weight = g("_impact_cost_weight" if standup else "_contact_cost_weight")
        if family == "Ant":
            contact_range = base._contact_force_range
        else:
            contact_range = getattr(base, "_impact_cost_range" if standup else "_contact_cost_range", None)
        lo_c, hi_c = (-np.inf, np.inf) if contact_range is None else (float(v) for v in contact_range)
        self.contact_range: tuple[float, float] = (lo_c, hi_c)
        self.dist_weight = g("_reward_dist_weight")
        self.near_weight = g("_reward_near_weight")
        self.health: HealthRanges = gym_health_ranges(env)
        self._main_body = -1
        self._bodies: tuple[int, ...] = ()
        if family == "Ant":
            self._main_body = int(base.data.body(base._main_body).id)

        def name2id(name: str) -> int:
            body = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name))
            if body < 0:
                raise ValueError(f"StockRewardCost: the {family} model has no body {name!r}")
            return body

        if family == "Reacher":
            self._bodies = (name2id("fingertip"), name2id("target"))
        elif family == "Pusher":
            self._bodies = (name2id("object"), name2id("tips_arm"), name2id("goal"))
        self._mass = np.asarray(model.body_mass, dtype=np.float64) / float(np.sum(model.body_mass))
        self._nc = 6 * int(model.nbody) if family in ("Ant", "Humanoid", "HumanoidStandup") else 0
        self._m = {
            "Ant": 3 + self._nc,
            "Humanoid": 3 + self._nc,
            "HumanoidStandup": 1 + self._nc,
            "HalfCheetah": 2,
            "Swimmer": 2,
            "Hopper": 3,
            "Walker2d": 3,
            "Reacher": 3,
            "Pusher": 6,
            "InvertedPendulum": 1,
            "InvertedDoublePendulum": 5,
        }[family]

        # Barriers on the coordinates the termination checks.
        ranges: list[tuple[int, tuple[float, float]]] = []
        if self.health.z_range is not None and self.health.z_qpos_index is not None:
            ranges.append((self.health.z_qpos_index, self.health.z_range))
        if self.health.angle_range is not None and self.health.angle_qpos_index is not None:
            ranges.append((self.health.angle_qpos_index, self.health.angle_range))
        if self.health.state_range is not None:
            ranges += [(i, self.health.state_range) for i in range(2, self.nq + self.nv)]
        if family == "InvertedPendulum":
            ranges.append((1, (-0.2, 0.2)))
        weight = 10.0 * (self.healthy_reward if self.healthy_reward > 0.0 else 1.0)
        if barrier_weight is not None:
            weight = float(barrier_weight)
        if not (np.isfinite(weight) and weight >= 0.0):
            raise ValueError(f"barrier_weight must be a finite non-negative number, got {barrier_weight}")
        if margin is not None and not (np.isfinite(margin) and margin > 0.0):
            raise ValueError(f"barrier_margin must be a positive finite number, got {margin}")
        self.barrier_weight = weight
        q2t = qpos_tangent_indices(model)
        barriers: list[_Barrier] = []
        for x_index, (lo, hi) in ranges if weight > 0.0 else []:
            width = hi - lo
            mg = float(margin) if margin is not None else (0.2 if not np.isfinite(width) else min(0.2, width / 4))
            t_index = int(q2t[x_index]) if x_index < self.nq else self.nv + (x_index - self.nq)
            if t_index < 0:
                raise ValueError(f"health range on the quaternion entry qpos[{x_index}] is not supported")
            barriers.append(_Barrier(x_index, t_index, float(lo), float(hi), mg))
        for entry in extra if weight > 0.0 else []:
            x_index, lo, hi, mg = int(entry[0]), float(entry[1]), float(entry[2]), float(entry[3])
            if not (0 <= x_index < self.nq + self.nv and lo < hi and np.isfinite(mg) and mg > 0.0):
                raise ValueError(
                    f"extra_barriers entries are (state index < nx - na, lower < upper, margin > 0), got {entry}"
                )
            t_index = int(q2t[x_index]) if x_index < self.nq else self.nv + (x_index - self.nq)
            if t_index < 0:
                raise ValueError(f"a barrier on the quaternion entry qpos[{x_index}] is not supported")
            barriers.append(_Barrier(x_index, t_index, lo, hi, mg))
        self.barriers: tuple[_Barrier, ...] = tuple(barriers)
        self._bar_x = np.array([b.x_index for b in barriers], dtype=np.int64)
        self._bar_t = np.array([b.tangent_index for b in barriers], dtype=np.int64)
        self._bar_hi = np.array([b.upper - b.margin for b in barriers])
        self._bar_lo = np.array([b.lower + b.margin for b in barriers])
        self._bar_inv = np.array([1.0 / b.margin for b in barriers])

    @property
    def nx(self) -> int:
        """State size ``nq + nv + na``."""
        return self.nq + self.nv + self.na

    @property
    def ndx(self) -> int:
        """Tangent size ``2 nv + na``."""
        return 2 * self.nv + self.na

    # ------------------------------------------------------------------ pickling (no MjData, no threads)
    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_datas"] = []
        state["_pool"] = None
        del state["_lock"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()
        if "_clamp_bounds" not in state:  # pickled before the control bounds were kept
            from sb3_gps.dynamics.mujoco import control_bounds_of

            self._clamp_bounds = control_bounds_of(self.model)

    def close(self) -> None:
        """Stop the worker threads (they are restarted when needed)."""
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None

    # ------------------------------------------------------------------ simulation and read-outs
    def _readout_rows(self, X: Array, U: Array, Z: Array, worker: int, rows: range) -> None:
        """Read-outs ``z`` of rows ``rows`` of a flat batch, simulated on worker ``worker``'s MjData."""
        import mujoco

        m, d, fam = self.model, self._datas[worker], self.family
        nq, nv, nx = self.nq, self.nv, self.nx
        buf = np.empty(self._template_size)
        nc = self._nc
        for i in rows:
            buf[0] = _TIME_ORIGIN
            buf[1 : 1 + nx] = X[i]
            buf[1 + nx :] = U[i]
            mujoco.mj_setState(m, d, buf, self._spec)
            d.qacc_warmstart[:] = 0.0
            z = Z[i]
            if fam == "Ant":
                mujoco.mj_kinematics(m, d)
                z[0] = d.xpos[self._main_body, 0]
            elif fam == "Humanoid":
                mujoco.mj_kinematics(m, d)
                z[0] = self._mass @ d.xipos[:, 0]
            elif fam in ("HalfCheetah", "Swimmer", "Hopper", "Walker2d"):
                z[0] = X[i, 0]
            mujoco.mj_step(m, d, nstep=self.frame_skip)
            if nc:
                mujoco.mj_rnePostConstraint(m, d)
            if d.time < _TIME_ORIGIN or not np.isfinite(d.qpos).all():
                z[:] = np.nan
                continue
            qpos, qvel = d.qpos, d.qvel
            if fam in ("HalfCheetah", "Swimmer"):
                z[1] = qpos[0]
            elif fam in ("Hopper", "Walker2d"):
                z[1] = qpos[0]
                z[2] = float(self.health.healthy(np.concatenate([qpos, qvel]), nq, nv))
            elif fam == "Ant":
                z[1] = d.xpos[self._main_body, 0]
                lo, hi = self.health.z_range or (-np.inf, np.inf)
                z[2] = float(np.isfinite(qpos).all() and np.isfinite(qvel).all() and lo <= qpos[2] <= hi)
                z[3:] = d.cfrc_ext.ravel()
            elif fam == "Humanoid":
                z[1] = self._mass @ d.xipos[:, 0]
                lo, hi = self.health.z_range or (-np.inf, np.inf)
                z[2] = float(lo < qpos[2] < hi)
                z[3:] = d.cfrc_ext.ravel()
            elif fam == "HumanoidStandup":
                z[0] = qpos[2]
                z[1:] = d.cfrc_ext.ravel()
            elif fam == "Reacher":
                a, b = self._bodies
                z[:3] = d.xpos[a] - d.xpos[b]
            elif fam == "Pusher":
                obj, tip, goal = self._bodies
                z[:3] = d.xpos[obj] - d.xpos[tip]
                z[3:6] = d.xpos[obj] - d.xpos[goal]
            elif fam == "InvertedPendulum":
                z[0] = float(np.isfinite(qpos).all() and np.isfinite(qvel).all() and not abs(qpos[1]) > 0.2)
            else:  # InvertedDoublePendulum
                z[0], z[1] = d.site_xpos[0, 0], d.site_xpos[0, 2]
                z[2], z[3] = qvel[1], qvel[2]
                z[4] = float(not d.site_xpos[0, 2] <= 1.0)

    def _readouts(self, X: Array, U: Array) -> Array:
        """Read-outs ``z[N, m]`` of the steps from states ``X[N, nx]`` under controls ``U[N, nu]``."""
        with self._lock:
            return self._readouts_locked(X, U)

    def _readouts_locked(self, X: Array, U: Array) -> Array:
        import mujoco

        n = X.shape[0]
        Z = np.empty((n, self._m))
        threads = min(self.n_threads, max(1, n // 8))
        while len(self._datas) < threads:
            self._datas.append(mujoco.MjData(self.model))
        if threads == 1:
            self._readout_rows(X, U, Z, 0, range(n))
            return Z
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=self.n_threads - 1)
        size = -(-n // threads)
        futures = [
            self._pool.submit(self._readout_rows, X, U, Z, w, range(w * size, min(n, (w + 1) * size)))
            for w in range(1, threads)
        ]
        self._readout_rows(X, U, Z, 0, range(0, min(n, size)))
        for f in futures:
            f.result()
        return Z

    # ------------------------------------------------------------------ the reward as a function of z
    def _rho(self, Z: Array, derivatives: bool) -> tuple[Array, Array | None, Array | None]:
        """``rho(z)`` ``[N]`` and, if asked, its gradient ``[N, m]`` and Hessian ``[N, m, m]`` (alive and
        healthy indicators count in the value only)."""
        fam, dt = self.family, self.dt
        n, m = Z.shape
        G = np.zeros((n, m)) if derivatives else None
        H = np.zeros((n, m, m)) if derivatives else None
        if fam in ("HalfCheetah", "Swimmer", "Hopper", "Walker2d", "Ant", "Humanoid"):
            rho = self.forward_weight * (Z[:, 1] - Z[:, 0]) / dt
            if G is not None:
                G[:, 0], G[:, 1] = -self.forward_weight / dt, self.forward_weight / dt
            if fam != "HalfCheetah" and fam != "Swimmer":
                rho = rho + self.healthy_reward * Z[:, 2]
            if fam == "Ant":
                c = Z[:, 3:]
                lo, hi = self.contact_range
                rho = rho - self.contact_weight * np.sum(np.clip(c, lo, hi) ** 2, axis=1)
                if G is not None and H is not None:
                    inside = ((c > lo) & (c < hi)).astype(np.float64)
                    G[:, 3:] = -2.0 * self.contact_weight * c * inside
                    idx = np.arange(3, m)
                    H[:, idx, idx] = -2.0 * self.contact_weight * inside
            elif fam == "Humanoid":
                rho = rho - self._clipped_contact(Z[:, 3:], G, H, 3)
            return rho, G, H
        if fam == "HumanoidStandup":
            rho = Z[:, 0] / float(self.model.opt.timestep) + 1.0 - self._clipped_contact(Z[:, 1:], G, H, 1)
            if G is not None:
                G[:, 0] = 1.0 / float(self.model.opt.timestep)
            return rho, G, H
        if fam == "Reacher":
            return self._distance(Z[:, :3], -self.dist_weight, G, H, 0)
        if fam == "Pusher":
            near, _, _ = self._distance(Z[:, :3], -self.near_weight, G, H, 0)
            dist, _, _ = self._distance(Z[:, 3:6], -self.dist_weight, G, H, 3)
            return near + dist, G, H
        if fam == "InvertedPendulum":
            return Z[:, 0].copy(), G, H
        # InvertedDoublePendulum
        coef = np.array([0.01, 1.0, 1e-3, 5e-3])
        shifted = Z[:, :4] - np.array([0.0, 2.0, 0.0, 0.0])
        rho = self.healthy_reward * Z[:, 4] - (shifted**2) @ coef
        if G is not None and H is not None:
            G[:, :4] = -2.0 * coef * shifted
            H[:, np.arange(4), np.arange(4)] = -2.0 * coef
        return rho, G, H

    def _clipped_contact(self, c: Array, G: Array | None, H: Array | None, at: int) -> Array:
        """``clip(w sum c^2, lo, hi)`` (Humanoid, HumanoidStandup); fills ``-`` its derivatives into G, H."""
        lo, hi = self.contact_range
        raw = self.contact_weight * np.sum(c * c, axis=1)
        if G is not None and H is not None:
            inside = ((raw > lo) & (raw < hi)).astype(np.float64)
            G[:, at:] = -2.0 * self.contact_weight * c * inside[:, None]
            idx = np.arange(at, at + c.shape[1])
            H[:, idx, idx] = -2.0 * self.contact_weight * inside[:, None]
        return np.asarray(np.clip(raw, lo, hi))

    @staticmethod
    def _distance(
        d: Array, weight: float, G: Array | None, H: Array | None, at: int
    ) -> tuple[Array, Array | None, Array | None]:
        """``weight |d|`` and its derivatives (added into G, H at columns ``at : at + 3``)."""
        norm = np.linalg.norm(d, axis=1)
        if G is not None and H is not None:
            safe = np.maximum(norm, 1e-12)
            unit = d / safe[:, None]
            sl = slice(at, at + 3)
            G[:, sl] += weight * unit
            H[:, sl, sl] += weight * (np.eye(3) - unit[:, :, None] * unit[:, None, :]) / safe[:, None, None]
        return weight * norm, G, H

    # ------------------------------------------------------------------ barriers
    def _barrier(self, X: Array) -> Array:
        """Barrier values ``[...]`` of states ``X[..., nx]``."""
        if not self.barriers:
            return np.zeros(X.shape[:-1])
        q = X[..., self._bar_x]
        hi = np.maximum(q - self._bar_hi, 0.0) * self._bar_inv
        lo = np.maximum(self._bar_lo - q, 0.0) * self._bar_inv
        return np.asarray(self.barrier_weight * np.sum(hi * hi + lo * lo, axis=-1))

    # ------------------------------------------------------------------ Cost protocol
    def reward(self, X: Array, U: Array) -> Array:
        """The env's per-step reward ``r(x_t, u_t)`` ``[..., T]`` (no barrier), batched.

        :param X: states ``[..., T + 1, nx]`` (only the first ``T`` are read).
        :param U: controls ``[..., T, nu]``.
        :return: rewards ``[..., T]``; NaN where the simulation diverged.
        :raises ValueError: on inconsistent shapes.
        """
        Xa, Ua = check_trajectory(X, U, nx=self.nx, nu=self.nu, batched=True)
        T = Ua.shape[-2]
        lead = np.broadcast_shapes(Xa.shape[:-2], Ua.shape[:-2])
        Xf = np.broadcast_to(Xa[..., :T, :], lead + (T, self.nx)).reshape(-1, self.nx)
        Uf = np.broadcast_to(Ua, lead + (T, self.nu)).reshape(-1, self.nu)
        rho, _, _ = self._rho(self._readouts(Xf, Uf), derivatives=False)
        r = rho - self.control_weight * np.sum(Uf * Uf, axis=1)
        return r.reshape(lead + (T,))

    def value(self, X: Array, U: Array) -> Array:
        """Per-step costs ``-r(x_t, u_t) + b(x_t)`` and ``b(x_T)``, batched (no derivatives).

        :param X: states ``[..., T + 1, nx]``.
        :param U: controls ``[..., T, nu]``.
        :return: per-step costs ``[..., T + 1]``.
        :raises ValueError: on inconsistent shapes.
        """
        Xa, Ua = check_trajectory(X, U, nx=self.nx, nu=self.nu, batched=True)
        T = Ua.shape[-2]
        r = self.reward(Xa, Ua)
        b = self._barrier(Xa)
        out = np.empty(np.broadcast_shapes(r.shape[:-1], b.shape[:-1]) + (T + 1,))
        out[..., :T] = b[..., :T] - r
        if self.control_regularization > 0.0:
            out[..., :T] += self.control_regularization * np.sum(Ua * Ua, axis=-1)
        out[..., T] = b[..., T]
        return out

    def evaluate(self, X: Array, U: Array) -> CostDerivatives:
        """Values and tangent-space derivatives along one trajectory (read-out Jacobians by batched FD).

        :param X: states ``[T + 1, nx]``.
        :param U: controls ``[T, nu]``.
        :return: per-step values and derivatives (Gauss-Newton Hessians for the simulated terms).
        :raises ValueError: on inconsistent shapes.
        """
        from sb3_gps.dynamics.mujoco import control_fd_directions

        Xa, Ua = check_trajectory(X, U, nx=self.nx, nu=self.nu, batched=False)
        T = Ua.shape[0]
        nq, nv, nu, ndx, nx = self.nq, self.nv, self.nu, self.ndx, self.nx
        n = ndx + nu
        eps = self.fd_eps
        signs = (1.0, -1.0) if self.fd_centered else (1.0,)
        P = 1 + n * len(signs)
        layout = self._layout
        Xp = np.repeat(Xa[:T, None], P, axis=1)  # [T, P, nx]
        Up = np.repeat(Ua[:, None], P, axis=1)  # [T, P, nu]
        eye_v = np.eye(nv) * eps
        rows_v, rows_a, rows_u = np.arange(nv), np.arange(self.na), np.arange(nu)
        # MuJoCo clamps a control at its upper bound, so u + eps there would read a zero derivative: as
        # MujocoDynamics.linearize, the differences step into the box (control_fd_directions).
        clamp_bounds = self._clamp_bounds
        u_signs = None
        if clamp_bounds is not None and not self.fd_centered:
            u_signs = control_fd_directions(Ua, clamp_bounds, eps)
            if not (u_signs < 0.0).any():
                u_signs = None
        for k, s in enumerate(signs):
            base = 1 + k * n
            Xp[:, base : base + nv, :nq] = layout.integrate(Xa[:T, None, :nq], s * eye_v[None])
            Xp[:, base + nv + rows_v, nq + rows_v] += s * eps
            Xp[:, base + 2 * nv + rows_a, nq + nv + rows_a] += s * eps
            Up[:, base + ndx + rows_u, rows_u] += s * eps if u_signs is None else (s * eps) * u_signs
        Z = self._readouts(Xp.reshape(-1, nx), Up.reshape(-1, nu)).reshape(T, P, self._m)
        if self.fd_centered:
            J = (Z[:, 1 : 1 + n] - Z[:, 1 + n :]) / (2.0 * eps)
            if clamp_bounds is not None:
                # A control within eps of a bound: the one-sided difference into the box alone.
                c_lo, c_hi = clamp_bounds
                up = (Ua + eps > c_hi) & (Ua - eps >= c_lo)
                down = (Ua - eps < c_lo) & (Ua + eps <= c_hi)
                J_u = J[:, ndx:]
                J_u[up] = -(Z[:, 1 + n + ndx :] - Z[:, :1])[up] / eps
                J_u[down] = (Z[:, 1 + ndx : 1 + n] - Z[:, :1])[down] / eps
        else:
            J = (Z[:, 1:] - Z[:, :1]) / eps
            if u_signs is not None:
                J[:, ndx:] *= u_signs[:, :, None]
        J = np.nan_to_num(np.swapaxes(J, 1, 2), nan=0.0, posinf=0.0, neginf=0.0)  # [T, m, n]
        rho, G, H = self._rho(Z[:, 0], derivatives=True)
        assert G is not None and H is not None
        if self._nc and not self.contact_hessian:
            H[:, -self._nc :, -self._nc :] = 0.0  # the contact forces are the last read-outs
        grad = -np.einsum("tm,tmn->tn", G, J)
        hess = -np.einsum("tmi,tmk,tkj->tij", J, H, J)
        ctrl = self.control_weight + self.control_regularization
        l = np.empty(T + 1)
        b = self._barrier(Xa)
        l[:T] = b[:T] - rho + ctrl * np.sum(Ua * Ua, axis=1)
        l[T] = b[T]
        lx = np.zeros((T + 1, ndx))
        lxx = np.zeros((T + 1, ndx, ndx))
        lx[:T] = grad[:, :ndx]
        lxx[:T] = hess[:, :ndx, :ndx]
        if self.barriers:
            q = Xa[:, self._bar_x]
            hi = np.maximum(q - self._bar_hi, 0.0) * self._bar_inv
            lo = np.maximum(self._bar_lo - q, 0.0) * self._bar_inv
            w = self.barrier_weight
            gb = 2.0 * w * (hi - lo) * self._bar_inv
            cb = 2.0 * w * ((hi > 0.0).astype(np.float64) + (lo > 0.0)) * self._bar_inv**2
            S = np.zeros((len(self.barriers), ndx))
            S[np.arange(len(self.barriers)), self._bar_t] = 1.0
            lx += gb @ S
            lxx += np.einsum("tk,ki,kj->tij", cb, S, S)
        return CostDerivatives(
            l=l,
            lx=lx,
            lu=grad[:, ndx:] + 2.0 * ctrl * Ua,
            lxx=lxx,
            luu=hess[:, ndx:, ndx:] + 2.0 * ctrl * np.eye(nu),
            lux=hess[:, ndx:, :ndx],
        )

    def __repr__(self) -> str:
        return (
            f"StockRewardCost({self.env_id or self.family!r}, barrier_weight={self.barrier_weight}, "
            f"barriers={len(self.barriers)}, control_regularization={self.control_regularization}, "
            f"contact_hessian={self.contact_hessian}, "
            f"fd_eps={self.fd_eps}, fd_centered={self.fd_centered})"
        )
