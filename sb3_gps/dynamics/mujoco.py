"""Exact dynamics and finite-difference linearization of registered Gymnasium MuJoCo envs.

State representation
--------------------
``x = concatenate(qpos[nq], qvel[nv], act[na])`` with ``nx = nq + nv + na``. Simulation time, actuator
history and the constraint solver's warmstart are not part of ``x``: the stock envs' transitions do not
depend on time or history, and the warmstart only moves the solver's starting point (it changes results
at the level of the solver tolerance). Methods that must reproduce ``env.step`` bit for bit accept and
return warmstarts explicitly.

Deviations and Jacobians live in the tangent space, ``ndx = 2 * nv + na``, laid out as
``[dqpos (nv, as mj_differentiatePos), dqvel (nv), dact (na)]``; free and ball joints contribute a
3-dimensional rotation vector instead of 4 quaternion components.

One transition is exactly one ``env.step``: ``frame_skip`` calls of ``mj_step`` with ``data.ctrl`` set to
the raw action (MuJoCo itself clamps controls to ``ctrlrange`` for ctrl-limited actuators).
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from sb3_gps.dynamics.base import ControlDifferencePreference, NoisyMotors, as_policy_list
from sb3_gps.dynamics.tangent import Array, JointLayout

if TYPE_CHECKING:
    from sb3_gps.dynamics.base import FeedbackPolicy

logger = logging.getLogger(__name__)

_FULLPHYSICS = int(mujoco.mjtState.mjSTATE_FULLPHYSICS.value)
_TIME = int(mujoco.mjtState.mjSTATE_TIME.value)
_QPOS = int(mujoco.mjtState.mjSTATE_QPOS.value)
_QVEL = int(mujoco.mjtState.mjSTATE_QVEL.value)
_ACT = int(mujoco.mjtState.mjSTATE_ACT.value)
# What one env step reads from and writes to MjData (besides constants): in mjtState bit order, the
# vector is [time, qpos, qvel, act, qacc_warmstart, ctrl].
_STEP_STATE = (
    _TIME
    | _QPOS
    | _QVEL
    | _ACT
    | int(mujoco.mjtState.mjSTATE_WARMSTART.value)
    | int(mujoco.mjtState.mjSTATE_CTRL.value)
)
# Simulations start at this time: MuJoCo resets a diverged simulation (time back to 0) and carries on,
# so a final time below the origin reveals the reset. The stock envs' dynamics do not depend on time.
_TIME_ORIGIN = 1.0


def control_fd_directions(U: Array, bounds: tuple[Array, Array] | None, eps: float) -> Array:
    """Which way a one-sided finite difference in each control points: ``+1`` (``u + eps``) or ``-1``.

    MuJoCo clamps a ctrl-limited actuator's control to ``ctrlrange``, so a perturbation ``u + eps`` from a
    control at (or within ``eps`` of) its upper bound is clamped away and its difference is 0: a zero column
    of ``B = d x' / d u`` and of the cost's control gradient. Such a zero column is not the dynamics' slope
    where iLQG can move the control (the box QP only allows steps into the box, ``k <= upper - u``), and
    without a control cost it leaves ``Q_uu`` singular for every value-function regularization ``mu``
    (``B^T (V_xx + mu I) B`` has the same null space as ``B``), so every backward pass fails. At the upper
    bound the difference is therefore taken downward, ``u - eps``, the derivative from inside the box; at
    the lower bound ``u + eps`` already points inside.

    :param U: controls ``[..., nu]``.
    :param bounds: ``(lower [nu], upper [nu])`` (``±inf`` for unlimited actuators), or ``None``.
    :param eps: the perturbation size.
    :return: ``[..., nu]`` of ``+1.0`` and ``-1.0`` (``-1`` where ``u + eps`` leaves the box and ``u - eps``
        does not).
    """
    U = np.asarray(U, dtype=np.float64)
    signs = np.ones(U.shape)
    if bounds is not None:
        lower, upper = bounds
        signs[(U + eps > upper) & (U - eps >= lower)] = -1.0
    return signs


def control_bounds_of(model: mujoco.MjModel) -> tuple[Array, Array] | None:
    """The bounds to which MuJoCo clamps ``model``'s controls: ``(lower, upper)`` from ``actuator_ctrlrange``
    (``±inf`` for actuators that are not ctrl-limited), or ``None`` if no actuator is clamped (none is
    ctrl-limited, or the model disables clamping with ``mjDSBL_CLAMPCTRL``).

    :param model: the model.
    :return: the bounds, or ``None``.
    """
    if int(model.opt.disableflags) & int(mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL.value):
        return None
    limited = model.actuator_ctrllimited.astype(bool)
    if not limited.any():
        return None
    lower = np.where(limited, model.actuator_ctrlrange[:, 0], -np.inf)
    upper = np.where(limited, model.actuator_ctrlrange[:, 1], np.inf)
    return lower, upper


class MujocoDynamics:
    """The transition function of a Gymnasium MuJoCo env, with batched exact finite differences.

    Use :meth:`from_env` to build one from an env id or an already-made env.

    :param env: a made Gymnasium env (wrappers allowed) whose ``unwrapped`` is a MuJoCo env.
    :param n_threads: threads for batched simulation; defaults to the number of CPU cores.
    :param inward_control_differences: ``True`` differences a control at its clamped upper bound into the box
        (:func:`control_fd_directions`); ``False`` gives the clamped difference, a zero column of ``B`` there.
        ``None`` (the default) takes the env's own choice where its ``unwrapped`` declares one
        (:class:`~sb3_gps.dynamics.base.ControlDifferencePreference`), and ``True`` otherwise. The thesis
        models declare ``False``: their planner settings (``THESIS_WALKER_SETTINGS`` and the hopper's) were
        tuned under the clamped difference, and with the inward one the thesis walker's plan falls at step 255
        of 500 instead of walking all 500 (``benchmarks/bench_planning.py``,
        ``benchmarks/results/planning/README.md``). The stock envs take the inward difference, without which a
        planner with no control cost (InvertedPendulum) meets a singular ``Q_uu``.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        n_threads: int | None = None,
        *,
        inward_control_differences: bool | None = None,
    ) -> None:
        unwrapped = env.unwrapped
        model = getattr(unwrapped, "model", None)
        data = getattr(unwrapped, "data", None)
        if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
            raise TypeError(
                f"{type(unwrapped).__name__} is not a MuJoCo env: MujocoDynamics needs an env whose "
                "`unwrapped` has a mujoco.MjModel `model` and mujoco.MjData `data` "
                "(e.g. gymnasium's Hopper-v5)."
            )
        if not isinstance(env.action_space, gym.spaces.Box):
            raise TypeError(
                f"MujocoDynamics needs a continuous Box action space, got {env.action_space!r}."
            )
        if env.action_space.shape != (model.nu,):
            raise ValueError(
                f"action space shape {env.action_space.shape} does not match the model's nu={model.nu}."
            )
        self.env = env
        self.model: mujoco.MjModel = model
        self.frame_skip = int(getattr(unwrapped, "frame_skip", 1))
        self.dt = float(model.opt.timestep) * self.frame_skip
        self.layout = JointLayout.from_model(model)
        # Hinge and slide joints only, with qpos and dofs in the same order: x ⊖ x_ref is a subtraction.
        self._euclidean = bool(
            not self.layout.has_quaternions
            and self.layout.nq == self.layout.nv
            and np.array_equal(self.layout.scalar_qpos, self.layout.scalar_dof)
        )
        self.nq, self.nv, self.na = int(model.nq), int(model.nv), int(model.na)
        self._nu = int(model.nu)
        self.n_threads = int(n_threads or os.cpu_count() or 1)

        limited = model.actuator_ctrllimited.astype(bool)
        lower = np.where(limited, model.actuator_ctrlrange[:, 0], -np.inf)
        upper = np.where(limited, model.actuator_ctrlrange[:, 1], np.inf)
        self._bounds: tuple[Array, Array] | None = (lower, upper) if limited.any() else None
        if inward_control_differences is None:
            inward_control_differences = (
                bool(unwrapped.inward_control_differences)
                if isinstance(unwrapped, ControlDifferencePreference)
                else True
            )
        #: Whether a control at its clamped upper bound is differenced into the box (see the class docstring).
        self.inward_control_differences = bool(inward_control_differences)
        # Where MuJoCo actually clamps the controls (what linearize's differences must stay inside).
        self._clamp_bounds = control_bounds_of(model) if self.inward_control_differences else None
        std = np.asarray(unwrapped.motor_noise_std, dtype=np.float64) if isinstance(unwrapped, NoisyMotors) else None
        if std is not None and std.shape != (self._nu,):
            raise ValueError(f"the env's motor_noise_std must have shape [nu={self._nu}], got {std.shape}")
        #: The env's motor noise std ``[nu]`` (:class:`~sb3_gps.dynamics.base.NoisyMotors`), or ``None``:
        #: :meth:`draw_motor_noise` draws it for the sample rollouts; the other methods never add it.
        self.motor_noise_std: Array | None = std if std is not None and np.any(std > 0.0) else None

        # Offsets of qpos/qvel/act inside MuJoCo's full-physics state vector (its order is fixed by the
        # mjtState bit order: time, qpos, qvel, act, ...).
        self.nstate = int(mujoco.mj_stateSize(model, _FULLPHYSICS))
        self._qpos_at = int(mujoco.mj_stateSize(model, _TIME))
        self._qvel_at = int(mujoco.mj_stateSize(model, _TIME | _QPOS))
        self._act_at = int(mujoco.mj_stateSize(model, _TIME | _QPOS | _QVEL))
        template = mujoco.MjData(model)
        self._template_state = np.empty(self.nstate)
        mujoco.mj_getState(model, template, self._template_state, _FULLPHYSICS)
        self._template_state[0] = _TIME_ORIGIN

        self._rollout = mj_rollout.Rollout(nthread=self.n_threads)
        self._rollout_datas = [mujoco.MjData(model) for _ in range(self.n_threads)]
        # Separate data for per-step stepping, so a feedback policy that itself linearizes (MPC) can run
        # inside a closed-loop rollout.
        self._step_datas = [mujoco.MjData(model) for _ in range(self.n_threads)]
        # One mj_setState / mj_getState buffer per worker: a few C calls per step instead of a dozen
        # attribute accesses, which matters in closed-loop rollouts where Python runs every step.
        self._step_size = int(mujoco.mj_stateSize(model, _STEP_STATE))
        self._step_bufs = [np.zeros(self._step_size) for _ in range(self.n_threads)]
        self._pool = ThreadPoolExecutor(max_workers=self.n_threads - 1) if self.n_threads > 1 else None
        self._scratch: dict[tuple[int, int], Array] = {}
        #: Env transitions simulated so far by every method (steps, rollouts, line searches, finite
        #: differences), so that algorithms can report their total simulation effort honestly.
        self.simulated_steps = 0
        # obs() evaluates the env's own _get_obs on the env's single MjData; feedback policies may call it
        # from several rollout threads at once.
        self._obs_lock = threading.Lock()
        self._model_list: list[mujoco.MjModel] = []

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_env(
        cls,
        env_or_id: str | gym.Env[Any, Any],
        n_threads: int | None = None,
        *,
        inward_control_differences: bool | None = None,
        **make_kwargs: Any,
    ) -> MujocoDynamics:
        """Build the dynamics of a registered env id or of an already-made env.

        :param env_or_id: a Gymnasium env id such as ``"Hopper-v5"``, or a made env.
        :param n_threads: threads for batched simulation; defaults to the number of CPU cores.
        :param inward_control_differences: see :class:`MujocoDynamics`.
        :param make_kwargs: keyword arguments for ``gymnasium.make`` when an id is given.
        """
        if isinstance(env_or_id, str):
            env = gym.make(env_or_id, **make_kwargs)
        elif isinstance(env_or_id, gym.Env):
            if make_kwargs:
                raise ValueError("make_kwargs are only accepted together with an env id.")
            env = env_or_id
        else:
            raise TypeError(f"expected an env id or a gymnasium.Env, got {type(env_or_id).__name__}.")
        return cls(env, n_threads=n_threads, inward_control_differences=inward_control_differences)

    def draw_motor_noise(self, rng: np.random.Generator, n: int, T: int) -> Array | None:
        """Motor noise ``[n, T, nu]`` (control units) for ``n`` sample rollouts, or ``None`` if the env has
        none (then nothing is drawn, so the generator's sequence is that of a noise-free env).

        :param rng: the run's generator.
        :param n: rollouts.
        :param T: steps.
        """
        if self.motor_noise_std is None:
            return None
        return self.motor_noise_std * rng.standard_normal((n, T, self.nu))

    def model_digest(self) -> str:
        """SHA-256 of the compiled model (``mj_saveModel``): changes with any physics or contact setting."""
        buf = np.zeros(mujoco.mj_sizeModel(self.model), dtype=np.uint8)
        mujoco.mj_saveModel(self.model, None, buf)
        return hashlib.sha256(buf.tobytes()).hexdigest()

    def close(self) -> None:
        """Stop the worker threads."""
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None
        self._rollout.close()

    # ------------------------------------------------------------------ sizes
    @property
    def nx(self) -> int:
        """Size of the state representation ``nq + nv + na``."""
        return self.nq + self.nv + self.na

    @property
    def ndx(self) -> int:
        """Size of the tangent space ``2 * nv + na``."""
        return 2 * self.nv + self.na

    @property
    def nu(self) -> int:
        """Number of actuators."""
        return self._nu

    @property
    def control_bounds(self) -> tuple[Array, Array] | None:
        """``(lower, upper)`` from ``actuator_ctrlrange`` (``±inf`` for unlimited actuators)."""
        return self._bounds

    # ------------------------------------------------------------------ state helpers
    def split(self, x: Array) -> tuple[Array, Array, Array]:
        """Views ``(qpos, qvel, act)`` of states ``x[..., nx]``.

        :param x: states.
        """
        nq, nv = self.nq, self.nv
        return x[..., :nq], x[..., nq : nq + nv], x[..., nq + nv :]

    def state_diff(self, x_ref: Array, x: Array) -> Array:
        """``x ⊖ x_ref`` in the tangent space, batched.

        :param x_ref: reference states ``[..., nx]``.
        :param x: states ``[..., nx]``.
        """
        if self._euclidean:
            return np.asarray(x, dtype=np.float64) - np.asarray(x_ref, dtype=np.float64)
        q0, v0, a0 = self.split(np.asarray(x_ref, dtype=np.float64))
        q1, v1, a1 = self.split(np.asarray(x, dtype=np.float64))
        return np.concatenate([self.layout.difference(q0, q1), v1 - v0, a1 - a0], axis=-1)

    def state_add(self, x: Array, dx: Array) -> Array:
        """``x ⊕ dx``, batched.

        :param x: states ``[..., nx]``.
        :param dx: tangent deviations ``[..., ndx]``.
        """
        q, v, a = self.split(np.asarray(x, dtype=np.float64))
        nv = self.nv
        dx = np.asarray(dx, dtype=np.float64)
        return np.concatenate(
            [self.layout.integrate(q, dx[..., :nv]), v + dx[..., nv : 2 * nv], a + dx[..., 2 * nv :]],
            axis=-1,
        )

    def initial_state(self, seed: int | None = None) -> Array:
        """A state drawn from the env's own reset distribution.

        This calls ``reset`` on the env this object was built from.

        :param seed: seed for the env's reset.
        """
        unwrapped = self.env.unwrapped
        unwrapped.reset(seed=seed)
        d = unwrapped.data  # type: ignore[attr-defined]
        return np.concatenate([d.qpos, d.qvel, d.act]).astype(np.float64)

    def nominal_initial_state(self) -> Array:
        """The env's initial state without reset noise (``init_qpos``, ``init_qvel``, zero activations)."""
        unwrapped = self.env.unwrapped
        qpos = np.asarray(getattr(unwrapped, "init_qpos", self.model.qpos0), dtype=np.float64)
        qvel = np.asarray(getattr(unwrapped, "init_qvel", np.zeros(self.nv)), dtype=np.float64)
        return np.concatenate([qpos, qvel, np.zeros(self.na)])

    def full_physics_states(self, x: Array) -> Array:
        """MuJoCo full-physics states (``mjSTATE_FULLPHYSICS``, as ``mujoco.rollout`` takes them) at time 0.

        :param x: states ``[N, nx]``.
        :return: ``[N, nstate]``.
        """
        full = np.repeat(self._template_state[None], x.shape[0], axis=0)
        q, v, a = self.split(x)
        full[:, self._qpos_at : self._qpos_at + self.nq] = q
        full[:, self._qvel_at : self._qvel_at + self.nv] = v
        full[:, self._act_at : self._act_at + self.na] = a
        return full

    def _from_full(self, full: Array) -> Array:
        return np.concatenate(
            [
                full[..., self._qpos_at : self._qpos_at + self.nq],
                full[..., self._qvel_at : self._qvel_at + self.nv],
                full[..., self._act_at : self._act_at + self.na],
            ],
            axis=-1,
        )

    def _check_shapes(self, x: Array, u: Array | None = None) -> None:
        if x.shape[-1] != self.nx:
            raise ValueError(f"states must have last dimension nx={self.nx}, got shape {x.shape}.")
        if u is not None and u.shape[-1] != self.nu:
            raise ValueError(f"controls must have last dimension nu={self.nu}, got shape {u.shape}.")

    # ------------------------------------------------------------------ simulation
    def _step_items(
        self, x: Array, u: Array, warmstart: Array, out_x: Array, out_w: Array, worker: int, items: range
    ) -> None:
        """Step items ``items`` of a flat batch on worker ``worker``'s private MjData.

        ``out_w`` may be ``warmstart`` itself (each item's warmstart is read before it is overwritten).
        """
        d = self._step_datas[worker]
        m = self.model
        buf = self._step_bufs[worker]
        nx, nv = self.nx, self.nv
        x_at, w_at, u_at = 1, 1 + nx, 1 + nx + nv
        for i in items:
            buf[0] = _TIME_ORIGIN
            buf[x_at:w_at] = x[i]
            buf[w_at:u_at] = warmstart[i]
            buf[u_at:] = u[i]
            mujoco.mj_setState(m, d, buf, _STEP_STATE)
            mujoco.mj_step(m, d, nstep=self.frame_skip)
            # MuJoCo resets diverged simulations to qpos0 and carries on; the reset shows as lost time.
            if d.time < _TIME_ORIGIN:
                out_x[i] = np.nan
                out_w[i] = 0.0
                continue
            mujoco.mj_getState(m, d, buf, _STEP_STATE)
            out_x[i] = buf[x_at:w_at]
            out_w[i] = buf[w_at:u_at]

    def _parallel(self, n: int, work: Callable[[int, range], None], min_per_thread: int = 2) -> None:
        # Small batches are not worth a thread hand-off.
        if self._pool is None or n < min_per_thread * self.n_threads:
            work(0, range(n))
            return
        # The calling thread takes the first chunk itself: one hand-off fewer per time step, which is what
        # dominates closed-loop rollouts of a few line-search candidates.
        size = -(-n // self.n_threads)
        futures = [
            self._pool.submit(work, i, range(i * size, min(n, (i + 1) * size))) for i in range(1, self.n_threads)
        ]
        work(0, range(0, min(n, size)))
        for f in futures:
            f.result()

    def step_with_warmstart(
        self, x: Array, u: Array, warmstart: Array | None = None
    ) -> tuple[Array, Array]:
        """One env transition, returning the solver warmstart as ``env.step`` leaves it in ``data``.

        :param x: states ``[..., nx]``.
        :param u: raw actions ``[..., nu]`` (clamped by MuJoCo, as in ``env.step``).
        :param warmstart: ``qacc_warmstart`` per state ``[..., nv]``; zero (as after ``reset``) if omitted.
        :returns: next states ``[..., nx]`` (NaN where the simulation diverged) and warmstarts ``[..., nv]``.
        """
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        self._check_shapes(x, u)
        lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        xf = np.broadcast_to(x, lead + (self.nx,)).reshape(-1, self.nx)
        uf = np.broadcast_to(u, lead + (self.nu,)).reshape(-1, self.nu)
        n = xf.shape[0]
        wf = (
            np.zeros((n, self.nv))
            if warmstart is None
            else np.broadcast_to(np.asarray(warmstart, np.float64), lead + (self.nv,)).reshape(-1, self.nv)
        )
        out_x = np.empty((n, self.nx))
        self.simulated_steps += n
        out_w = np.empty((n, self.nv))
        self._parallel(n, lambda worker, items: self._step_items(xf, uf, wf, out_x, out_w, worker, items))
        return out_x.reshape(lead + (self.nx,)), out_w.reshape(lead + (self.nv,))

    def step(self, x: Array, u: Array) -> Array:
        """One env transition (``frame_skip`` physics steps), batched over leading dims.

        The solver warmstart is zero, as right after ``env.reset``; use :meth:`step_with_warmstart` to
        continue an env's warmstart and reproduce ``env.step`` bit for bit at any time step.

        :param x: states ``[..., nx]``.
        :param u: raw actions ``[..., nu]``.
        :returns: next states ``[..., nx]``; NaN where the simulation diverged.
        """
        return self.step_with_warmstart(x, u)[0]

    def rollout(
        self, x0: Array, U: Array, warmstart: Array | None = None, return_warmstart: bool = False
    ) -> Any:
        """Open-loop rollout, exactly as repeated ``env.step`` calls.

        :param x0: initial state ``[nx]`` or a batch ``[N, nx]``.
        :param U: actions ``[T, nu]`` or ``[N, T, nu]``.
        :param warmstart: initial ``qacc_warmstart`` (``[nv]`` or ``[N, nv]``); zero if omitted.
        :param return_warmstart: also return the warmstart before each step, ``[..., T + 1, nv]``.
        :returns: states ``[..., T + 1, nx]`` (NaN from the step where the simulation diverged on), and
            the warmstarts if requested.
        """
        x0 = np.asarray(x0, dtype=np.float64)
        U = np.asarray(U, dtype=np.float64)
        self._check_shapes(x0, U)
        single = x0.ndim == 1
        X0 = np.atleast_2d(x0)
        Ub = U[None] if U.ndim == 2 else U
        n = max(X0.shape[0], Ub.shape[0])
        T = Ub.shape[1]
        X0 = np.broadcast_to(X0, (n, self.nx))
        Ub = np.broadcast_to(Ub, (n, T, self.nu))
        fs = self.frame_skip
        self.simulated_steps += n * T
        # Each action is held for frame_skip physics steps; one rollout call carries the warmstart across
        # steps exactly as the env's persistent MjData does.
        controls = np.repeat(Ub, fs, axis=1)
        init = self.full_physics_states(X0)
        w0 = None if warmstart is None else np.broadcast_to(np.asarray(warmstart, np.float64), (n, self.nv))
        states, _ = self._rollout.rollout(
            self.model,
            self._rollout_datas,
            init,
            controls,
            nstep=T * fs,
            initial_warmstart=None if w0 is None else np.ascontiguousarray(w0),
        )
        per_step = states[:, fs - 1 :: fs]
        X = np.concatenate([X0[:, None], self._from_full(per_step)], axis=1)
        diverged = np.cumsum(per_step[:, :, 0] < _TIME_ORIGIN, axis=1) > 0
        if diverged.any():
            logger.warning("simulation diverged in %d of %d rollouts", int(diverged[:, -1].sum()), n)
            X[:, 1:][diverged] = np.nan
        if return_warmstart:
            # The rollout API does not report warmstarts; replay per step to get them only when asked.
            W = np.zeros((n, T + 1, self.nv))
            if w0 is not None:
                W[:, 0] = w0
            xw = X0
            for t in range(T):
                xw, W[:, t + 1] = self.step_with_warmstart(xw, Ub[:, t], W[:, t])
            return (X[0], W[0]) if single else (X, W)
        return X[0] if single else X

    def rollout_feedback(
        self,
        x0: Array,
        policy: FeedbackPolicy | Sequence[FeedbackPolicy],
        noise: Array | None = None,
        motor_noise: Array | None = None,
    ) -> tuple[Array, Array]:
        """Closed-loop rollout of a feedback policy, batched over leading dims of ``x0``.

        Each trajectory keeps its own solver warmstart, so a batch-of-one rollout reproduces ``env.step``.
        The batch is split into one block of rows per worker thread and each worker simulates its rows over
        the whole horizon: a thread hand-off per time step would cost more than the physics of a few
        trajectories (the line search's case).

        :param x0: initial states ``[..., nx]``.
        :param policy: a :class:`~sb3_gps.dynamics.base.FeedbackPolicy`, whose ``act(t, X_t, noise_t)`` is
            called once per time step for each worker's block of rows (possibly from several threads at
            once, on disjoint rows), or a sequence of policies, one per trajectory of a flat batch
            ``x0[N, nx]``.
        :param noise: standard-normal action noise ``[..., T, nu]`` passed to the policy, or ``None``.
        :param motor_noise: noise ``[n, T, nu]`` (control units, :meth:`draw_motor_noise`) added to the
            commanded actions before they are simulated, as noisy motors do; ``n`` is the flat batch size.
            The returned actions stay the commanded ones (what the policy chose).
        :returns: states ``[..., T + 1, nx]`` and the commanded actions ``[..., T, nu]``.
        :raises ValueError: on inconsistent shapes or horizons.
        """
        x0 = np.asarray(x0, dtype=np.float64)
        self._check_shapes(x0)
        policies, per_trajectory = as_policy_list(policy, x0)
        T = int(policies[0].horizon)
        lead = x0.shape[:-1]
        if noise is not None:
            noise = np.asarray(noise, dtype=np.float64)
            if noise.ndim < 2 or noise.shape[-2:] != (T, self.nu):
                raise ValueError(f"noise must have shape [..., T={T}, nu={self.nu}], got {noise.shape}")
            # Noise may carry the batch (many samples from one initial state).
            lead = np.broadcast_shapes(lead, noise.shape[:-2])
        n = int(np.prod(lead, dtype=int))
        X = np.empty((n, T + 1, self.nx))
        self.simulated_steps += n * T
        U = np.empty((n, T, self.nu))
        X[:, 0] = np.broadcast_to(x0, lead + (self.nx,)).reshape(n, self.nx)
        noise_f = None if noise is None else np.broadcast_to(noise, lead + (T, self.nu)).reshape(n, T, self.nu)
        warm = np.zeros((n, self.nv))
        if motor_noise is not None:
            motor_noise = np.asarray(motor_noise, dtype=np.float64)
            if motor_noise.shape != (n, T, self.nu):
                raise ValueError(f"motor_noise must have shape [n={n}, T={T}, nu={self.nu}], got {motor_noise.shape}")
        applied = np.empty((n, self.nu))  # this step's commanded actions plus motor noise

        def simulate(worker: int, rows: range) -> None:
            if not rows:
                return
            # One act() call per block of rows sharing a policy; one per row for per-trajectory policies.
            groups = (
                [(policies[i], slice(i, i + 1)) for i in rows]
                if per_trajectory
                else [(policies[0], slice(rows.start, rows.stop))]
            )
            for t in range(T):
                for pol, sl in groups:
                    u_t = pol.act(t, X[sl, t], None if noise_f is None else noise_f[sl, t])
                    U[sl, t] = np.broadcast_to(np.asarray(u_t, dtype=np.float64), (sl.stop - sl.start, self.nu))
                if motor_noise is None:
                    self._step_items(X[:, t], U[:, t], warm, X[:, t + 1], warm, worker, rows)
                else:
                    mine = slice(rows.start, rows.stop)
                    applied[mine] = U[mine, t] + motor_noise[mine, t]
                    self._step_items(X[:, t], applied, warm, X[:, t + 1], warm, worker, rows)

        self._parallel(n, simulate, min_per_thread=1)
        return X.reshape(lead + (T + 1, self.nx)), U.reshape(lead + (T, self.nu))

    # ------------------------------------------------------------------ derivatives
    def _buffer(self, key: tuple[int, int], shape: tuple[int, ...]) -> Array:
        buf = self._scratch.get(key)
        if buf is None or buf.shape != shape:
            buf = np.empty(shape)
            self._scratch[key] = buf
        return buf

    def linearize(
        self,
        X: Array,
        U: Array,
        eps: float = 1e-6,
        centered: bool = False,
        warmstart: Array | None = None,
    ) -> tuple[Array, Array]:
        """Finite-difference Jacobians of the env step along a trajectory.

        All ``T * (ndx + nu + 1)`` perturbed states (twice the perturbations when ``centered``) are
        simulated in one multithreaded ``mujoco.rollout`` call. Perturbations are applied in the tangent
        space (``mj_integratePos`` semantics for quaternions) and next-state differences are taken with
        ``mj_differentiatePos`` semantics. A control within ``eps`` of a bound that MuJoCo clamps it to is
        differenced into the box (:func:`control_fd_directions`; centered differences use the inner side alone),
        so ``B`` is the dynamics' slope where the control can move, not a clamped-away zero.

        :param X: states ``[T + 1, nx]`` or ``[T, nx]`` (only the first ``T`` are used).
        :param U: actions ``[T, nu]``.
        :param eps: perturbation size. Humanoid needs ``eps <= 1e-6``.
        :param centered: central differences (twice the cost, second-order accurate).
        :param warmstart: ``qacc_warmstart`` before each step ``[T, nv]`` (as :meth:`rollout` returns with
            ``return_warmstart=True``) so that the unperturbed rows reproduce ``env.step`` bit for bit;
            zero if omitted, which changes results only at the solver's tolerance.
        :returns: ``A[T, ndx, ndx]`` and ``B[T, ndx, nu]``. Columns whose perturbed simulation diverged
            are set to zero and a warning is logged.
        """
        X = np.asarray(X, dtype=np.float64)
        U = np.asarray(U, dtype=np.float64)
        self._check_shapes(X, U)
        if U.ndim != 2 or X.ndim != 2:
            raise ValueError(f"linearize takes one trajectory: X[T(+1), nx], U[T, nu]; got {X.shape}, {U.shape}.")
        T = U.shape[0]
        if X.shape[0] not in (T, T + 1):
            raise ValueError(f"X must have T or T + 1 = {T + 1} rows for T = {T} actions, got {X.shape[0]}.")
        X = X[:T]
        nq, nv, na, nu, ndx = self.nq, self.nv, self.na, self.nu, self.ndx
        npert = ndx + nu
        signs = (1.0, -1.0) if centered else (1.0,)
        P = 1 + npert * len(signs)
        self.simulated_steps += T * P

        # Perturbed full-physics states and controls, written straight into reused [T, P, ...] views of
        # the rollout's input buffers (row 0 of each step is the nominal): temporaries of this size would
        # be fresh allocations (page faults) on every call of a short-window planner.
        qpos, qvel, act = self.split(X)
        init = self._buffer((0, 0), (T * P, self.nstate))
        S = init.reshape(T, P, self.nstate)
        S[:] = self._template_state
        q_at, v_at, a_at = self._qpos_at, self._qvel_at, self._act_at
        S[:, :, q_at : q_at + nq] = qpos[:, None]
        S[:, :, v_at : v_at + nv] = qvel[:, None]
        if na:
            S[:, :, a_at : a_at + na] = act[:, None]
        # skip_checks avoids the wrapper's copies but also its tiling, so controls are tiled here.
        controls = self._buffer((2, 0), (T * P, self.frame_skip, nu))
        C = controls.reshape(T, P, self.frame_skip, nu)
        C[:] = U[:, None, None, :]
        eye_v = np.eye(nv) * eps
        rows_v, rows_a, rows_u = np.arange(nv), np.arange(na), np.arange(nu)
        # Controls whose perturbation the box would clamp: forward differences step into the box (u_signs),
        # centered ones keep both rows and use the inner one alone (near_upper, near_lower: the controls
        # within eps of their upper and of their lower bound, [T, nu]).
        u_signs: Array | None = None
        near_upper = near_lower = None
        bounds = self._clamp_bounds
        if bounds is not None:
            if centered:
                near_upper = (U + eps > bounds[1]) & (U - eps >= bounds[0])
                near_lower = (U - eps < bounds[0]) & (U + eps <= bounds[1])
            else:
                signs_u = control_fd_directions(U, bounds, eps)
                if (signs_u < 0.0).any():
                    u_signs = signs_u
        for s_i, s in enumerate(signs):
            base = 1 + s_i * npert
            S[:, base : base + nv, q_at : q_at + nq] = self.layout.integrate(qpos[:, None], s * eye_v[None])
            S[:, base + nv + rows_v, v_at + rows_v] += s * eps
            if na:
                S[:, base + 2 * nv + rows_a, a_at + rows_a] += s * eps
            C[:, base + ndx + rows_u, :, rows_u] += s * eps if u_signs is None else (s * eps) * u_signs.T[:, :, None]
        out = self._buffer((1, 0), (T * P, self.frame_skip, self.nstate))
        w = None
        if warmstart is not None:
            w = self._buffer((3, 0), (T * P, nv))
            w.reshape(T, P, nv)[:] = np.asarray(warmstart, np.float64)[:T, None]
        if len(self._model_list) != T * P:
            # The unchecked rollout path takes one model reference per batch entry.
            self._model_list = [self.model] * (T * P)
        self._rollout.rollout(
            self._model_list,
            self._rollout_datas,
            init,
            controls,
            nstep=self.frame_skip,
            initial_warmstart=w,
            state=out,
            skip_checks=True,
        )
        final = out[:, -1].reshape(T, P, self.nstate)
        nxt = self._from_full(final)
        lost_time = final[:, :, 0] < _TIME_ORIGIN
        dnext = self.state_diff(nxt[:, :1], nxt[:, 1:])  # [T, P-1, ndx]
        if lost_time.any():
            bad = lost_time[:, 1:] | lost_time[:, :1]
            logger.warning("linearize: %d perturbed simulations diverged; their columns are zeroed", bad.sum())
            dnext[bad] = 0.0
        if centered:
            J = (dnext[:, :npert] - dnext[:, npert:]) / (2.0 * eps)
        else:
            J = dnext / eps
        # Controls the box clamps on one side: the one-sided difference into the box (see
        # control_fd_directions), the only one that sees the dynamics there.
        J_u = J[:, ndx:]
        if u_signs is not None:
            J_u *= u_signs[:, :, None]
        if near_upper is not None and near_lower is not None:
            J_u[near_upper] = -dnext[:, npert + ndx :][near_upper] / eps
            J_u[near_lower] = dnext[:, ndx:npert][near_lower] / eps
        J = np.swapaxes(J, 1, 2)  # [T, ndx, npert]
        return np.ascontiguousarray(J[:, :, :ndx]), np.ascontiguousarray(J[:, :, ndx:])

    # ------------------------------------------------------------------ observations
    def obs(self, x: Array) -> Array:
        """The env's observation for states ``x[..., nx]`` (the env's own ``_get_obs``).

        The env's simulation state is saved and restored around the evaluation.

        :param x: states.
        """
        x = np.asarray(x, dtype=np.float64)
        self._check_shapes(x)
        with self._obs_lock:
            return self._obs_locked(x)

    def _obs_locked(self, x: Array) -> Array:
        unwrapped: Any = self.env.unwrapped
        d = unwrapped.data
        m = self.model
        spec = int(mujoco.mjtState.mjSTATE_INTEGRATION.value)
        saved = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, saved, spec)
        flat = x.reshape(-1, self.nx)
        outs = []
        try:
            for xi in flat:
                d.qpos[:] = xi[: self.nq]
                d.qvel[:] = xi[self.nq : self.nq + self.nv]
                if self.na:
                    d.act[:] = xi[self.nq + self.nv :]
                mujoco.mj_forward(m, d)
                # Some envs (Humanoid, Ant) observe contact forces, which only rnePostConstraint fills in.
                mujoco.mj_rnePostConstraint(m, d)
                outs.append(np.asarray(unwrapped._get_obs(), dtype=np.float64).copy())
        finally:
            mujoco.mj_setState(m, d, saved, spec)
            mujoco.mj_forward(m, d)
        obs = np.stack(outs)
        return obs.reshape(x.shape[:-1] + obs.shape[-1:])

    def obs_jacobian(self, x: Array, eps: float = 1e-6) -> tuple[Array, Array]:
        """Observation and its Jacobian w.r.t. the tangent-space state, by central differences.

        :param x: states ``[..., nx]``.
        :param eps: perturbation size.
        :returns: ``obs[..., nobs]`` and ``d obs / d dx`` ``[..., nobs, ndx]``.
        """
        x = np.asarray(x, dtype=np.float64)
        self._check_shapes(x)
        flat = x.reshape(-1, self.nx)
        eye = np.eye(self.ndx) * eps
        plus = self.state_add(flat[:, None], eye[None])
        minus = self.state_add(flat[:, None], -eye[None])
        o = self.obs(flat)
        op = self.obs(plus)
        om = self.obs(minus)
        J = np.swapaxes((op - om) / (2.0 * eps), -1, -2)
        lead = x.shape[:-1]
        return o.reshape(lead + o.shape[-1:]), J.reshape(lead + J.shape[-2:])
