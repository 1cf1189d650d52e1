"""The prior IOC methods the thesis compares against in §4.6: MaxEnt IRL and OptV.

Both follow :class:`~sb3_gps.ioc.local_ioc.LocalIOC`'s interface, ``fit(demos) -> Cost``, and are meant for
the navigation task and the 2-link arm (their discretizations grow exponentially with the dimension).

**MaxEnt IRL** (Ziebart 2010; :class:`MaxEntIRL`) with a linear cost ``w^T f(x, u)`` on a state-action
grid. States are a :class:`~sb3_gps.ioc.grid.StateGrid` whose multilinear interpolation weights are the
transition probabilities of the discrete MDP, actions a finite set. With steps-to-go ``k`` (the dynamics and
cost are time-invariant) soft value iteration computes::

    V^0(s) = w^T f_T(s)
    Q^k(s, a) = w^T f(s, a) + sum_s' P(s' | s, a) V^{k-1}(s')
    V^k(s) = -log sum_a exp(-Q^k(s, a))             pi^k(a | s) = exp(V^k(s) - Q^k(s, a))

and the negative log-likelihood of a demo of ``T`` steps from ``x_0`` is ``w^T Phi(demo) - V^T(x_0)``
(``Phi``: summed features along the continuous demo, ``V^T(x_0)``: interpolated). Its gradient is the
feature-count mismatch ``Phi(demo) - E_pi[Phi]``, with the expectation from a forward pass of state
visitation from ``x_0``'s interpolation weights. The (convex) objective, averaged over demos, plus
``l2/2 |w|^2``, is minimized with L-BFGS. The learned cost is the continuous
:class:`~sb3_gps.ioc.linear.LinearFeatureCost` with those weights.

**OptV** (Dvijotham & Todorov 2010; :class:`OptV`) inverts a linearly solvable MDP whose passive dynamics
take the discrete actions ``a`` with probabilities ``p(a) ∝ exp(-w_u |a|^2)``: OptV cannot learn action
costs, so it is given the true action-penalty weight ``w_u``, as in the thesis. The optimal policy is
``pi(a | x) ∝ p(a) exp(-v(f(x, a)))`` for the value function ``v``, so a demo transition
``x_t -> x_{t+1}`` has negative log-likelihood (up to terms without ``v``)::

    v(x_{t+1}) + log sum_a p(a) exp(-v(f(x_t, a)))

The value function is a combination of Gaussian bases, ``v(x) = sum_j theta_j psi_j(x)``, placed on the demo
states (farthest-point sampling) and *adapted* as Dvijotham & Todorov describe: first the convex problem in
``theta`` is solved with the bases fixed, then ``theta``, the centres and per-basis log widths are
optimized jointly. The cost follows from the Bellman equation of the LMDP (average-cost form, constant
dropped)::

    l(x, u) = v(x) + log sum_a p(a) exp(-v(f(x, a))) + w_u |u|^2

with exact derivatives when the dynamics are affine in the state (both §4.6 tasks); otherwise the
dynamics' curvature is dropped from the Hessian.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike
from scipy.optimize import minimize
from scipy.special import logsumexp

from sb3_gps.costs.base import Array, BaseCost, CostDerivatives, check_trajectory
from sb3_gps.dynamics.base import Dynamics
from sb3_gps.ioc.features import Feature
from sb3_gps.ioc.grid import StateGrid
from sb3_gps.ioc.likelihood import validate_demos
from sb3_gps.ioc.linear import LinearFeatureCost

logger = logging.getLogger(__name__)


@dataclass
class BaselineResult:
    """Summary of a baseline fit.

    :param objective: final value of the minimized objective (per-demo negative log-likelihood plus the
        regularizer).
    :param iterations: L-BFGS iterations (summed over stages).
    :param converged: whether L-BFGS reported success (in every stage).
    :param message: L-BFGS' last message.
    """

    objective: float
    iterations: int
    converged: bool
    message: str


def _feature_values(features: Sequence[Feature], X: Array, U: Array) -> Array:
    """All feature values of a batch of trajectories, stacked: ``[..., T + 1, K]``.

    :param features: the feature blocks.
    :param X: states ``[..., T + 1, nx]``.
    :param U: controls ``[..., T, nu]``.
    :return: values ``[..., T + 1, K]``.
    """
    return np.concatenate([np.asarray(f.value(X, U), dtype=np.float64) for f in features], axis=-1)


# ---------------------------------------------------------------------------------------------- MaxEnt
class MaxEntIRL:
    """Maximum entropy IRL on a state-action grid with soft value iteration (module docstring).

    :param dynamics: the system (its batched ``step`` gives the grid transitions).
    :param features: the cost feature blocks (weighted linearly).
    :param grid: the state grid (one axis per state coordinate).
    :param actions: the discrete actions ``[A, nu]``.
    :param l2: weight of ``1/2 |w|^2`` added to the per-demo objective (default 1e-3); it keeps weights of
        features the demos never exercise finite.
    :param max_iter: L-BFGS iteration limit (default 500).
    :param max_entries: refuse discretizations whose transition matrix would exceed this many nonzeros
        (default 3e7).
    :raises ValueError: on mismatched sizes, no features, a negative ``l2`` or too large a discretization.
    """

    def __init__(
        self,
        dynamics: Dynamics,
        features: Sequence[Feature],
        grid: StateGrid,
        actions: ArrayLike,
        *,
        l2: float = 1e-3,
        max_iter: int = 500,
        max_entries: float = 3e7,
    ) -> None:
        feats = list(features)
        if not feats:
            raise ValueError("MaxEntIRL needs at least one feature")
        for feat in feats:
            if not isinstance(feat, Feature):
                raise ValueError(f"{feat!r} does not follow the Feature protocol")
        acts = np.atleast_2d(np.asarray(actions, dtype=np.float64))
        if grid.ndim != dynamics.nx:
            raise ValueError(f"the grid has {grid.ndim} axes but the state has nx={dynamics.nx} coordinates")
        if acts.ndim != 2 or acts.shape[1] != dynamics.nu or acts.shape[0] < 1 or not np.all(np.isfinite(acts)):
            raise ValueError(f"actions must be finite with shape [A >= 1, nu={dynamics.nu}], got {np.shape(actions)}")
        if not (l2 >= 0.0 and math.isfinite(l2)) or max_iter < 1:
            raise ValueError(f"need a finite l2 >= 0 and max_iter >= 1, got {l2}, {max_iter}")
        entries = float(grid.size) * acts.shape[0] * 2**grid.ndim
        if entries > max_entries:
            raise ValueError(
                f"the discretization needs {entries:.3g} transition entries (> max_entries={max_entries:.3g}); "
                "use a coarser grid or fewer actions"
            )
        self.dynamics = dynamics
        self.features = tuple(feats)
        self.grid = grid
        self.actions = acts
        self.l2 = float(l2)
        self.max_iter = int(max_iter)
        self.result_: BaselineResult | None = None
        self._tables: tuple[sp.csr_matrix, Array, Array] | None = None
        self._transposed: sp.csr_matrix | None = None

    def _discretization(self) -> tuple[sp.csr_matrix, Array, Array]:
        """Transition matrix ``[S A, S]``, running features ``[S, A, K]`` and final features ``[S, K]`` (cached)."""
        if self._tables is None:
            S, A, nu = self.grid.size, self.actions.shape[0], self.dynamics.nu
            states = self.grid.points()
            xs = np.repeat(states, A, axis=0)
            us = np.tile(self.actions, (S, 1))
            nxt = np.asarray(self.dynamics.step(xs, us), dtype=np.float64)
            P = self.grid.transition_matrix(nxt)
            F = _feature_values(self.features, np.stack([xs, nxt], axis=1), us[:, None, :])[:, 0].reshape(S, A, -1)
            FT = _feature_values(self.features, np.stack([states, states], axis=1), np.zeros((S, 1, nu)))[:, 1]
            self._tables = (P, F, FT)
        return self._tables

    def _soft_values(self, w: Array, horizon: int) -> tuple[Array, Array]:
        """Soft value iteration for ``k = 0..horizon`` steps to go.

        :param w: weights ``[K]``.
        :param horizon: the longest demo.
        :return: ``V[horizon + 1, S]`` and policies ``pi[horizon + 1, S, A]`` (``pi[0]`` unused, zeros).
        """
        P, F, FT = self._discretization()
        S, A = F.shape[0], F.shape[1]
        C = F @ w
        V = np.empty((horizon + 1, S))
        pi = np.zeros((horizon + 1, S, A))
        V[0] = FT @ w
        for k in range(1, horizon + 1):
            Q = C + (P @ V[k - 1]).reshape(S, A)
            V[k] = -logsumexp(-Q, axis=1)
            pi[k] = np.exp(V[k][:, None] - Q)
        return V, pi

    def _expected_features(self, pi: Array, rho: Array, T: int) -> Array:
        """Expected summed features of ``T``-step paths from the initial distribution ``rho``.

        :param pi: policies by steps to go ``[>= T + 1, S, A]``.
        :param rho: initial distribution (unnormalized mass) ``[S]``.
        :param T: path length.
        :return: expected features ``[K]`` (scaled by the mass of ``rho``).
        """
        P, F, FT = self._discretization()
        S, A = F.shape[0], F.shape[1]
        if self._transposed is None:
            self._transposed = P.T.tocsr()  # the forward pass pushes mass along transitions: P^T
        PT = self._transposed
        D = rho
        occupancy = np.zeros((S, A))
        for t in range(T):
            joint = D[:, None] * pi[T - t]  # state-action visitation at time t, steps to go T - t
            occupancy += joint
            D = PT @ joint.ravel()
        return np.einsum("sa,sak->k", occupancy, F) + D @ FT

    def objective(self, w: ArrayLike, demos: Sequence[tuple[ArrayLike, ArrayLike]]) -> tuple[float, Array]:
        """The per-demo negative log-likelihood plus ``l2/2 |w|^2``, and its gradient.

        :param w: weights ``[K]``.
        :param demos: ``(X, U)`` pairs.
        :return: ``(value, gradient[K])``.
        """
        demo_list = validate_demos(demos, self.dynamics.nx, self.dynamics.nu)
        groups = self._groups(demo_list)
        return self._objective(np.asarray(w, dtype=np.float64), groups, len(demo_list))

    def _groups(self, demos: list[tuple[Array, Array]]) -> dict[int, tuple[Array, Array, sp.csr_matrix]]:
        """Per demo length ``T``: summed demo features ``[K]``, initial distribution ``[S]`` and per-demo
        interpolation rows (for the values at the initial states)."""
        groups: dict[int, tuple[Array, Array, sp.csr_matrix]] = {}
        by_T: dict[int, list[tuple[Array, Array]]] = {}
        for X, U in demos:
            by_T.setdefault(U.shape[0], []).append((X, U))
        for T, ds in by_T.items():
            phi = sum(np.sum(_feature_values(self.features, X, U), axis=0) for X, U in ds)
            x0 = np.stack([X[0] for X, _ in ds])
            rows = self.grid.transition_matrix(x0)
            rho = np.asarray(rows.sum(axis=0)).ravel()
            groups[T] = (np.asarray(phi, dtype=np.float64), rho, rows)
        return groups

    def _objective(
        self, w: Array, groups: dict[int, tuple[Array, Array, sp.csr_matrix]], n: int
    ) -> tuple[float, Array]:
        """Objective and gradient from the per-length demo summaries of :meth:`_groups`.

        :param w: weights ``[K]``.
        :param groups: per demo length, the summed features, initial mass and initial interpolation rows.
        :param n: number of demos (the objective is their mean).
        :return: ``(value, gradient[K])``.
        """
        V, pi = self._soft_values(w, max(groups))
        value = 0.5 * self.l2 * float(w @ w)
        grad = self.l2 * w
        for T, (phi, rho, rows) in groups.items():
            value += (float(w @ phi) - float(np.sum(rows @ V[T]))) / n
            grad = grad + (phi - self._expected_features(pi, rho, T)) / n
        return value, grad

    def fit(self, demos: Sequence[tuple[ArrayLike, ArrayLike]]) -> LinearFeatureCost:
        """Learn the feature weights from demonstrations.

        :param demos: ``(X[T + 1, nx], U[T, nu])`` pairs (lengths may differ).
        :return: the learned linear cost; details in :attr:`result_`.
        :raises ValueError: on bad demos.
        """
        demo_list = validate_demos(demos, self.dynamics.nx, self.dynamics.nu)
        groups = self._groups(demo_list)
        K = sum(int(f.size) for f in self.features)
        res = minimize(
            self._objective,
            np.zeros(K),
            args=(groups, len(demo_list)),
            jac=True,
            method="L-BFGS-B",
            options={"maxiter": self.max_iter},
        )
        self.result_ = BaselineResult(float(res.fun), int(res.nit), bool(res.success), str(res.message))
        logger.info("MaxEnt IRL: objective %.6g after %d iterations (%s)", res.fun, res.nit, res.message)
        return LinearFeatureCost(self.features, res.x)

    def __repr__(self) -> str:
        return f"MaxEntIRL({self.grid!r}, actions={self.actions.shape[0]}, features={len(self.features)})"


# ---------------------------------------------------------------------------------------------- OptV
class GaussianValueBases:
    """Gaussian bases ``psi_j(x) = exp(-1/2 sum_d e_d(x_d - c_jd) / s_jd^2)`` over the state.

    ``e_d(z) = z^2`` on ordinary axes and ``2 (1 - cos z)`` on periodic ones (joint angles), which equals
    ``z^2`` to second order and wraps with period ``2 pi``.

    :param centers: centres ``[J, nx]``.
    :param widths: standard deviations ``[J, nx]`` (positive).
    :param periodic: per-coordinate flags ``[nx]`` (period ``2 pi``).
    :raises ValueError: on mismatched shapes or non-positive widths.
    """

    def __init__(self, centers: ArrayLike, widths: ArrayLike, periodic: ArrayLike) -> None:
        C = np.atleast_2d(np.asarray(centers, dtype=np.float64))
        W = np.broadcast_to(np.asarray(widths, dtype=np.float64), C.shape).copy()
        per = np.broadcast_to(np.asarray(periodic, dtype=bool), (C.shape[1],)).copy()
        if not (np.all(np.isfinite(C)) and np.all(np.isfinite(W))) or np.any(W <= 0.0):
            raise ValueError("centres must be finite and widths positive and finite")
        self.centers, self.widths, self.periodic = C, W, per

    @property
    def size(self) -> int:
        """Number of bases ``J``."""
        return int(self.centers.shape[0])

    def _parts(self, Y: Array) -> tuple[Array, Array, Array, Array]:
        """``psi [M, J]``, ``e / s^2 [M, J, nx]``, ``e' / s^2 [M, J, nx]`` and ``e'' / s^2 [M, J, nx]``."""
        diff = Y[:, None, :] - self.centers[None, :, :]
        inv = 1.0 / self.widths**2
        e = np.where(self.periodic, 2.0 * (1.0 - np.cos(diff)), diff**2)
        de = np.where(self.periodic, 2.0 * np.sin(diff), 2.0 * diff)
        dde = np.where(self.periodic, 2.0 * np.cos(diff), 2.0)
        r = e * inv
        psi = np.exp(-0.5 * np.sum(r, axis=-1))
        return psi, r, de * inv, dde * inv

    def values(self, Y: ArrayLike) -> Array:
        """Basis values at points.

        :param Y: points ``[M, nx]``.
        :return: ``psi [M, J]``.
        """
        # Expanded into matrix products (no [M, J, nx] temporaries): value iteration tabulates the OptV cost
        # at millions of points. Ordinary axes: (y - c)^2 = y^2 - 2 y c + c^2; periodic ones:
        # 2 (1 - cos(y - c)) = 2 - 2 cos y cos c - 2 sin y sin c.
        Ya = np.asarray(Y, dtype=np.float64)
        inv = 1.0 / self.widths**2  # [J, nx]
        per = self.periodic
        C = self.centers
        r = np.zeros((Ya.shape[0], C.shape[0]))
        if np.any(~per):
            y, c, w = Ya[:, ~per], C[:, ~per], inv[:, ~per]
            r += (y**2) @ w.T - 2.0 * y @ (c * w).T + np.sum(c**2 * w, axis=1)
        if np.any(per):
            y, c, w = Ya[:, per], C[:, per], inv[:, per]
            r += 2.0 * np.sum(w, axis=1) - 2.0 * (np.cos(y) @ (np.cos(c) * w).T + np.sin(y) @ (np.sin(c) * w).T)
        # Round-off can make the expanded squares slightly negative; clamp so psi <= 1.
        return np.exp(-0.5 * np.maximum(r, 0.0))

    def value_derivatives(self, Y: ArrayLike, theta: ArrayLike) -> tuple[Array, Array, Array]:
        """``v = theta^T psi`` with its gradient and Hessian w.r.t. the point.

        :param Y: points ``[M, nx]``.
        :param theta: weights ``[J]``.
        :return: ``v [M]``, ``v_x [M, nx]``, ``v_xx [M, nx, nx]``.
        """
        psi, _, d1, d2 = self._parts(np.asarray(Y, dtype=np.float64))
        th = np.asarray(theta, dtype=np.float64)
        g = -0.5 * d1  # d log psi / d y  [M, J, nx]
        wpsi = psi * th  # [M, J]
        v = wpsi.sum(axis=1)
        vx = np.einsum("mj,mjd->md", wpsi, g)
        # d^2 psi = psi (g g^T + diag(d g / dy)), with d g_d / dy_d = -1/2 e''_d / s^2.
        vxx = np.einsum("mj,mjd,mje->mde", wpsi, g, g)
        n = vxx.shape[-1]
        vxx[:, np.arange(n), np.arange(n)] += np.einsum("mj,mjd->md", wpsi, -0.5 * d2)
        return v, vx, vxx

    def parameter_gradients(self, Y: Array, theta: Array, coef: Array) -> tuple[Array, Array, Array]:
        """Gradients of ``sum_m coef_m v(y_m)`` w.r.t. ``theta``, the centres and the log widths.

        :param Y: points ``[M, nx]``.
        :param theta: weights ``[J]``.
        :param coef: per-point coefficients ``[M]``.
        :return: ``d theta [J]``, ``d centres [J, nx]``, ``d log widths [J, nx]``.
        """
        psi, r, d1, _ = self._parts(Y)
        cpsi = coef[:, None] * psi  # [M, J]
        d_theta = cpsi.sum(axis=0)
        # d psi / d c = psi * e' / (2 s^2); d psi / d log s = psi * e / s^2.
        d_c = theta[:, None] * np.einsum("mj,mjd->jd", cpsi, 0.5 * d1)
        d_logs = theta[:, None] * np.einsum("mj,mjd->jd", cpsi, r)
        return d_theta, d_c, d_logs


def farthest_point_centers(points: ArrayLike, n: int, periodic: ArrayLike, scale: ArrayLike) -> Array:
    """Pick ``n`` well-spread points by greedy farthest-point sampling (deterministic, starts at the first).

    :param points: candidates ``[M, nx]``.
    :param n: number to pick (at most ``M``).
    :param periodic: per-coordinate flags (wrapped distances with period ``2 pi``).
    :param scale: per-coordinate distance scale ``[nx]`` (positive).
    :return: centres ``[min(n, M), nx]``.
    """
    P = np.asarray(points, dtype=np.float64)
    per = np.asarray(periodic, dtype=bool)
    sc = np.asarray(scale, dtype=np.float64)

    def dist2(a: Array) -> Array:
        d = P - a
        d = np.where(per, np.angle(np.exp(1j * d)), d) / sc
        return np.sum(d**2, axis=-1)

    chosen = [0]
    best = dist2(P[0])
    for _ in range(1, min(int(n), P.shape[0])):
        k = int(np.argmax(best))
        chosen.append(k)
        best = np.minimum(best, dist2(P[k]))
    return P[chosen].copy()


class OptVCost(BaseCost):
    """The cost OptV recovers: ``l(x, u) = v(x) + log sum_a p(a) exp(-v(f(x, a))) + w_u |u|^2`` (module docstring).

    The final state gets the state part only.

    :param dynamics: the system of the LMDP's passive dynamics.
    :param bases: the value function's Gaussian bases.
    :param theta: the value function's weights ``[J]``.
    :param actions: the discrete passive actions ``[A, nu]``.
    :param action_weight: the (given) action-penalty weight ``w_u``.
    """

    def __init__(
        self, dynamics: Dynamics, bases: GaussianValueBases, theta: ArrayLike, actions: Array, action_weight: float
    ) -> None:
        self.dynamics = dynamics
        self.bases = bases
        self.theta = np.asarray(theta, dtype=np.float64).copy()
        self.actions = np.asarray(actions, dtype=np.float64)
        self.action_weight = float(action_weight)
        logp = -self.action_weight * np.sum(self.actions**2, axis=1)
        self._log_p = logp - logsumexp(logp)

    def state_cost(self, X: ArrayLike) -> Array:
        """``q(x) = v(x) + log sum_a p(a) exp(-v(f(x, a)))``, batched.

        :param X: states ``[..., nx]``.
        :return: ``q [...]``.
        """
        Xa = np.asarray(X, dtype=np.float64)
        batch = Xa.shape[:-1]
        flat = Xa.reshape(-1, Xa.shape[-1])
        # Value iteration asks for the cost of every (grid state, action) pair, so each state recurs once per
        # action and step; its soft-min over passive successors is computed once per distinct state.
        x, inverse = np.unique(flat, axis=0, return_inverse=True)
        out = np.empty(x.shape[0])
        A = self.actions.shape[0]
        # Chunks bound the [chunk A, J] temporaries when value iteration tabulates the cost on a grid.
        chunk = max(1, int(4e6 // (A * self.bases.size)))
        for i in range(0, x.shape[0], chunk):
            xc = x[i : i + chunk]
            y = np.asarray(
                self.dynamics.step(xc[:, None, :], np.broadcast_to(self.actions, (xc.shape[0], A, self.dynamics.nu)))
            )
            vy = (self.bases.values(y.reshape(-1, x.shape[1])) @ self.theta).reshape(xc.shape[0], A)
            out[i : i + chunk] = self.bases.values(xc) @ self.theta + logsumexp(self._log_p - vy, axis=1)
        return out[inverse.reshape(-1)].reshape(batch)

    def value(self, X: Array, U: Array) -> Array:
        """Per-step costs, batched.

        :param X: states ``[..., T + 1, nx]``.
        :param U: controls ``[..., T, nu]``.
        :return: costs ``[..., T + 1]``.
        """
        Xa, Ua = check_trajectory(X, U, nx=self.dynamics.nx, nu=self.dynamics.nu)
        q = self.state_cost(Xa)
        act = self.action_weight * np.sum(Ua**2, axis=-1)
        batch = np.broadcast_shapes(q.shape[:-1], act.shape[:-1])
        out = np.array(np.broadcast_to(q, batch + q.shape[-1:]))
        out[..., :-1] += act
        return out

    def evaluate(self, X: Array, U: Array) -> CostDerivatives:
        """Values and derivatives along one trajectory.

        :param X: states ``[T + 1, nx]``.
        :param U: controls ``[T, nu]``.
        :return: the cost derivatives (exact for affine dynamics).
        """
        Xa, Ua = check_trajectory(X, U, nx=self.dynamics.nx, nu=self.dynamics.nu, batched=False)
        T, nu = Ua.shape
        n = Xa.shape[1]
        A = self.actions.shape[0]
        v, vx, vxx = self.bases.value_derivatives(Xa, self.theta)
        xs = np.repeat(Xa, A, axis=0)
        us = np.tile(self.actions, (T + 1, 1))
        y = np.asarray(self.dynamics.step(xs, us), dtype=np.float64)
        # Jacobians df/dx at every (x_t, a); ``linearize`` takes them as one long trajectory of T+1 A steps.
        Fx, _ = self.dynamics.linearize(xs, us)
        Fx = np.asarray(Fx).reshape(T + 1, A, n, n)
        vy, vyx, vyxx = self.bases.value_derivatives(y, self.theta)
        vy, vyx, vyxx = vy.reshape(T + 1, A), vyx.reshape(T + 1, A, n), vyxx.reshape(T + 1, A, n, n)
        logits = self._log_p - vy
        lse = logsumexp(logits, axis=1)
        pi = np.exp(logits - lse[:, None])  # [T + 1, A]
        g = np.einsum("tayx,tay->tax", Fx, vyx)  # d v(f(x, a)) / dx
        gbar = np.einsum("ta,tax->tx", pi, g)
        Hy = np.einsum("tayx,tayz,tazw->taxw", Fx, vyxx, Fx)
        lse_xx = (
            -np.einsum("ta,taxw->txw", pi, Hy)
            + np.einsum("ta,tax,taw->txw", pi, g, g)
            - np.einsum("tx,tw->txw", gbar, gbar)
        )
        l = v + lse
        l[:T] += self.action_weight * np.sum(Ua**2, axis=1)
        return CostDerivatives(
            l=l,
            lx=vx - gbar,
            lu=2.0 * self.action_weight * Ua,
            lxx=vxx + lse_xx,
            luu=np.broadcast_to(2.0 * self.action_weight * np.eye(nu), (T, nu, nu)).copy(),
            lux=np.zeros((T, nu, n)),
        )

    def __repr__(self) -> str:
        return f"OptVCost(bases={self.bases.size}, actions={self.actions.shape[0]}, w_u={self.action_weight:g})"


class OptV:
    """OptV (Dvijotham & Todorov 2010) with discretized actions and adapted Gaussian value bases.

    :param dynamics: the system (its batched ``step`` gives the passive transitions).
    :param actions: the discrete passive actions ``[A, nu]``.
    :param action_weight: the true action-penalty weight ``w_u`` (``p(a) ∝ exp(-w_u |a|^2)``).
    :param n_bases: number of Gaussian value bases (default 25), placed on the demo states.
    :param periodic: per-coordinate flags of periodic (angle) coordinates; default none.
    :param width_scale: initial basis width as a multiple of the demo states' per-coordinate spread divided
        by ``n_bases^(1/nx)`` (default 1).
    :param adapt: optimize centres and widths after the convex fit (default ``True``).
    :param l2: weight of ``1/2 |theta|^2`` (and of ``1/2 |log s - log s_0|^2`` when adapting), added to the
        per-transition objective (default 1e-3).
    :param max_iter: L-BFGS iteration limit of the convex stage (default 500).
    :param adapt_iter: L-BFGS iteration limit of the adaptation stage (default 100; the joint problem is
        not convex, and long runs mostly shrink bases onto individual demo states).
    :raises ValueError: on mismatched sizes or out-of-range constants.
    """

    def __init__(
        self,
        dynamics: Dynamics,
        actions: ArrayLike,
        action_weight: float,
        *,
        n_bases: int = 25,
        periodic: ArrayLike = False,
        width_scale: float = 1.0,
        adapt: bool = True,
        l2: float = 1e-3,
        max_iter: int = 500,
        adapt_iter: int = 100,
    ) -> None:
        acts = np.atleast_2d(np.asarray(actions, dtype=np.float64))
        if acts.ndim != 2 or acts.shape[1] != dynamics.nu or acts.shape[0] < 2 or not np.all(np.isfinite(acts)):
            raise ValueError(f"actions must be finite with shape [A >= 2, nu={dynamics.nu}], got {np.shape(actions)}")
        if not (math.isfinite(action_weight) and action_weight >= 0.0):
            raise ValueError(f"action_weight must be finite and >= 0, got {action_weight}")
        if n_bases < 1 or not width_scale > 0.0 or not (l2 >= 0.0 and math.isfinite(l2)):
            raise ValueError(
                f"need n_bases >= 1, width_scale > 0 and a finite l2 >= 0, got {n_bases}, {width_scale}, {l2}"
            )
        if max_iter < 1 or adapt_iter < 1:
            raise ValueError(f"need max_iter >= 1 and adapt_iter >= 1, got {max_iter}, {adapt_iter}")
        self.dynamics = dynamics
        self.actions = acts
        self.action_weight = float(action_weight)
        self.n_bases = int(n_bases)
        self.periodic = np.broadcast_to(np.asarray(periodic, dtype=bool), (dynamics.nx,)).copy()
        self.width_scale = float(width_scale)
        self.adapt = bool(adapt)
        self.l2 = float(l2)
        self.max_iter = int(max_iter)
        self.adapt_iter = int(adapt_iter)
        self.result_: BaselineResult | None = None

    def _transitions(self, demos: list[tuple[Array, Array]]) -> tuple[Array, Array]:
        """Observed next states ``[N, nx]`` and passive alternatives ``f(x_t, a)`` ``[N, A, nx]``."""
        x = np.concatenate([X[:-1] for X, _ in demos])
        x_next = np.concatenate([X[1:] for X, _ in demos])
        A = self.actions.shape[0]
        alt = np.asarray(
            self.dynamics.step(x[:, None, :], np.broadcast_to(self.actions, (x.shape[0], A, self.dynamics.nu)))
        )
        return x_next, alt

    def _initial_bases(self, demos: list[tuple[Array, Array]]) -> GaussianValueBases:
        states = np.concatenate([X for X, _ in demos])
        spread = np.ptp(states, axis=0)
        spread = np.where(self.periodic, np.minimum(spread, 2.0 * np.pi), spread)
        spread = np.where(spread > 1e-6, spread, 1.0)
        width = self.width_scale * spread / self.n_bases ** (1.0 / states.shape[1])
        centers = farthest_point_centers(states, self.n_bases, self.periodic, spread)
        return GaussianValueBases(centers, np.broadcast_to(width, centers.shape), self.periodic)

    def _nll(self, bases: GaussianValueBases, theta: Array, x_next: Array, alt: Array) -> tuple[float, Array, Array]:
        """Per-transition negative log-likelihood, the per-point coefficients of its gradient, and the points.

        :return: ``(value, coef[M], points[M, nx])`` where ``d value = sum_m coef_m d v(points_m)``.
        """
        N, A, nx = alt.shape
        v_next = bases.values(x_next) @ theta
        v_alt = (bases.values(alt.reshape(N * A, nx)) @ theta).reshape(N, A)
        logp = -self.action_weight * np.sum(self.actions**2, axis=1)
        logp = logp - logsumexp(logp)
        logits = logp - v_alt
        lse = logsumexp(logits, axis=1)
        pi = np.exp(logits - lse[:, None])
        value = float(np.mean(v_next + lse))
        coef = np.concatenate([np.full(N, 1.0 / N), -pi.ravel() / N])
        return value, coef, np.concatenate([x_next, alt.reshape(N * A, nx)])

    def fit(self, demos: Sequence[tuple[ArrayLike, ArrayLike]]) -> OptVCost:
        """Learn the value function and hence the state cost.

        :param demos: ``(X[T + 1, nx], U[T, nu])`` pairs.
        :return: the recovered :class:`OptVCost`; details in :attr:`result_`.
        :raises ValueError: on bad demos.
        """
        demo_list = validate_demos(demos, self.dynamics.nx, self.dynamics.nu)
        x_next, alt = self._transitions(demo_list)
        bases = self._initial_bases(demo_list)
        J, nx = bases.centers.shape

        def convex(theta: Array) -> tuple[float, Array]:
            value, coef, pts = self._nll(bases, theta, x_next, alt)
            grad = bases.values(pts).T @ coef
            return value + 0.5 * self.l2 * float(theta @ theta), grad + self.l2 * theta

        res = minimize(convex, np.zeros(J), jac=True, method="L-BFGS-B", options={"maxiter": self.max_iter})
        theta = res.x
        iters, ok, message, objective = int(res.nit), bool(res.success), str(res.message), float(res.fun)
        if self.adapt:
            log_w0 = np.log(bases.widths)

            def unpack(z: Array) -> tuple[Array, GaussianValueBases]:
                th = z[:J]
                c = z[J : J + J * nx].reshape(J, nx)
                lw = z[J + J * nx :].reshape(J, nx)
                return th, GaussianValueBases(c, np.exp(lw), self.periodic)

            def joint(z: Array) -> tuple[float, Array]:
                th, b = unpack(z)
                value, coef, pts = self._nll(b, th, x_next, alt)
                d_th, d_c, d_lw = b.parameter_gradients(pts, th, coef)
                dlw = np.log(b.widths) - log_w0
                value += 0.5 * self.l2 * (float(th @ th) + float(np.sum(dlw**2)))
                return value, np.concatenate([d_th + self.l2 * th, d_c.ravel(), (d_lw + self.l2 * dlw).ravel()])

            z0 = np.concatenate([theta, bases.centers.ravel(), log_w0.ravel()])
            res2 = minimize(joint, z0, jac=True, method="L-BFGS-B", options={"maxiter": self.adapt_iter})
            theta, bases = unpack(res2.x)
            iters += int(res2.nit)
            # Hitting adapt_iter is the intended stopping rule of this stage, not a failure.
            ok = ok and (bool(res2.success) or int(res2.nit) >= self.adapt_iter)
            message, objective = str(res2.message), float(res2.fun)
        self.result_ = BaselineResult(objective, iters, ok, message)
        logger.info("OptV: objective %.6g after %d iterations (%s)", objective, iters, message)
        return OptVCost(self.dynamics, bases, theta, self.actions, self.action_weight)

    def __repr__(self) -> str:
        return f"OptV(actions={self.actions.shape[0]}, bases={self.n_bases}, adapt={self.adapt})"
