"""The batched backtracking line search of iLQG (Tassa, Erez & Todorov 2012, "Synthesis and stabilization of
complex behaviors through online trajectory optimization", IROS, §II-D).

After a backward pass, the candidate trajectories ::

    u_t = clip(U_t + alpha k_t + K_t (x_t ⊖ X_t))

for the step sizes ``alphas`` (largest first) are rolled out *batched*: one call of
``dynamics.rollout_feedback`` per chunk of ``batch`` alphas, the next chunk only if none in the chunk is
accepted, and one policy per candidate, so that multithreaded dynamics simulate each candidate start to
finish on one thread. A chunk is costed with one batched ``cost.value`` call, and the largest alpha whose
ratio ::

    z = (J - J_new) / -dV(alpha),      dV(alpha) = alpha sum_t k^T Q_u + alpha^2 / 2 sum_t k^T Q_uu k

exceeds ``c1`` is accepted. Candidates with non-finite states, controls or cost are rejected: a simulator
blowing up on a too-long step is an ordinary event here, not an error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sb3_gps.costs.base import Cost
from sb3_gps.dynamics.base import Array, Dynamics
from sb3_gps.trajopt.backward_pass import BackwardPassResult
from sb3_gps.trajopt.controller import StateDiff


@dataclass
class LineSearchResult:
    """Output of :func:`line_search`.

    :param index: index into ``alphas`` of the accepted step size, ``None`` if none was accepted.
    :param X: the accepted candidate's states ``[T + 1, nx]`` (the nominal's if none was accepted).
    :param U: the accepted candidate's controls ``[T, nu]`` (the nominal's if none was accepted).
    :param costs: total cost of each alpha's candidate ``[len(alphas)]``; ``inf`` for invalid candidates
        and for alphas that were not rolled out.
    :param rolled_out: number of candidates rolled out.
    :param invalid: number of candidates rejected for non-finite states, controls or cost.
    """

    index: int | None
    X: Array
    U: Array
    costs: Array
    rolled_out: int
    invalid: int


class CandidatePolicy:
    """Line-search policy for one step size: ``U_t + alpha k_t + K_t (x ⊖ X_t)``, clipped to the bounds.

    :param X: nominal states ``[T + 1, nx]``.
    :param U: nominal controls ``[T, nu]``.
    :param K: feedback gains ``[T, nu, ndx]``.
    :param k: feedforward steps ``[T, nu]``.
    :param alpha: the step size.
    :param state_diff: the dynamics' ``state_diff``.
    :param bounds: control bounds ``(lower, upper)``, or ``None``.
    """

    def __init__(
        self,
        X: Array,
        U: Array,
        K: Array,
        k: Array,
        alpha: float,
        state_diff: StateDiff,
        bounds: tuple[Array, Array] | None,
    ) -> None:
        self._X, self._K = X, K
        # The feedforward part U_t + alpha k_t for all t at once.
        self._u_ff = U + alpha * k
        self._state_diff = state_diff
        self._bounds = bounds

    @property
    def horizon(self) -> int:
        """Number of steps ``T``."""
        return self._u_ff.shape[0]

    def act(self, t: int, x: Array, noise: Array | None = None) -> Array:
        """The candidate's control at step ``t`` (``noise`` is ignored: candidates are deterministic).

        :param t: time step.
        :param x: state(s) ``[..., nx]``.
        :param noise: unused.
        :return: control(s) ``[..., nu]``.
        """
        dx = self._state_diff(self._X[t], x)
        u = self._u_ff[t] + dx @ self._K[t].T
        if self._bounds is not None:
            u = np.clip(u, self._bounds[0], self._bounds[1])
        return u


def acceptance_ratio(J: float, J_new: float, expected: float) -> float:
    """Tassa's ``z = (J - J_new) / expected``; without a predicted decrease (``expected <= 0``), the sign
    of the actual decrease, so that any actual decrease is accepted (as Tassa's implementation does).

    :param J: cost of the nominal.
    :param J_new: cost of the candidate.
    :param expected: predicted decrease ``-dV(alpha)``.
    :return: the ratio.
    """
    return float((J - J_new) / expected if expected > 0.0 else np.sign(J - J_new))


def alpha_batches(n_alpha: int, first: int, batch: int) -> list[list[int]]:
    """The order in which the alphas are rolled out: ``batch`` alphas from ``first`` on, then the others in
    chunks of ``batch``, largest first.

    :param n_alpha: number of alphas (sorted largest first).
    :param first: index of the first alpha tried (clipped into range).
    :param batch: alphas per batch.
    :return: lists of alpha indices, one per ``rollout_feedback`` call.
    """
    first = min(max(int(first), 0), n_alpha - 1)
    head = list(range(first, min(n_alpha, first + batch)))
    rest = [i for i in range(n_alpha) if i not in head]
    return [head] + [rest[j : j + batch] for j in range(0, len(rest), batch)]


def line_search(
    dynamics: Dynamics,
    cost: Cost,
    x0: Array,
    X: Array,
    U: Array,
    J: float,
    bp: BackwardPassResult,
    alphas: Array,
    *,
    batch: int,
    first_index: int = 0,
    c1: float = 0.0,
) -> LineSearchResult:
    """Batched line search along the backward pass's step (see the module docstring).

    :param dynamics: the system (``rollout_feedback``, ``state_diff`` and ``control_bounds`` are used).
    :param cost: the total cost of the candidates.
    :param x0: initial state ``[nx]``.
    :param X: nominal states ``[T + 1, nx]``.
    :param U: nominal controls ``[T, nu]``.
    :param J: total cost of the nominal.
    :param bp: the backward pass at the nominal.
    :param alphas: step sizes, sorted largest first.
    :param batch: alphas rolled out per ``rollout_feedback`` call.
    :param first_index: index into ``alphas`` where the first batch starts (0: Tassa's order).
    :param c1: acceptance threshold on ``z``.
    :return: the accepted candidate (or the nominal) and the line search's statistics.
    """
    nx = x0.shape[0]
    bounds = dynamics.control_bounds
    state_diff = dynamics.state_diff
    all_costs = np.full(alphas.size, np.inf)
    n_rolled = 0
    n_invalid = 0
    for chunk_indices in alpha_batches(alphas.size, first_index, batch):
        if not chunk_indices:
            continue
        idx = np.asarray(chunk_indices)
        chunk = alphas[idx]
        # One policy per candidate, so that multithreaded dynamics can run each over the whole horizon.
        policies = [CandidatePolicy(X, U, bp.K, bp.k, float(a), state_diff, bounds) for a in chunk]
        x0s = np.broadcast_to(x0, (chunk.size, nx)).copy()
        # Diverging candidates are expected (they are rejected), so silence their overflow warnings.
        with np.errstate(all="ignore"):
            Xc, Uc = dynamics.rollout_feedback(x0s, policies)
            Xc = np.asarray(Xc, dtype=np.float64)
            Uc = np.asarray(Uc, dtype=np.float64)
            valid = np.all(np.isfinite(Xc), axis=(1, 2)) & np.all(np.isfinite(Uc), axis=(1, 2))
            # Cost only finite candidates: a cost may not cope with NaN states.
            Jc = np.full(chunk.size, np.inf)
            if valid.any():
                Jc[valid] = np.sum(cost.value(Xc[valid], Uc[valid]), axis=-1)
        Jc[~np.isfinite(Jc)] = np.inf
        n_rolled += chunk.size
        n_invalid += int(np.sum(~np.isfinite(Jc)))
        all_costs[idx] = Jc
        for i, alpha in enumerate(chunk):
            if not np.isfinite(Jc[i]):
                continue
            expected = -float(bp.expected_change(float(alpha)))
            if acceptance_ratio(J, Jc[i], expected) > c1:
                return LineSearchResult(int(idx[i]), Xc[i].copy(), Uc[i].copy(), all_costs, n_rolled, n_invalid)
    return LineSearchResult(None, X, U, all_costs, n_rolled, n_invalid)
