"""Tests for sb3_gps.ioc.likelihood: the DP log-likelihood (eq. 4.4) against the dense Laplace formula
(eq. 4.2) assembled from the block-triangular Jacobian of §4.3, and its gradients against finite differences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sb3_gps.costs import QuadraticCost
from sb3_gps.dynamics.analytic import LinearDynamics, PendulumDynamics
from sb3_gps.ioc.features import ActionSquared, LinearState, QuadraticSetpoint, RBFGrid
from sb3_gps.ioc.likelihood import (
    CostExpansion,
    expand_cost,
    laplace_jvp,
    laplace_pass,
    laplace_vjp,
    log_likelihood,
    prepare_demos,
    validate_demos,
)
from sb3_gps.ioc.linear import LinearFeatureCost, LinearLikelihood


# ----------------------------------------------------------------------------- the dense reference (eq. 4.2)
def dense_log_likelihood(A: np.ndarray, B: np.ndarray, d) -> tuple[float, bool]:
    """Eq. 4.2 for one demo, with g and H built explicitly (no dynamic programming).

    The trajectory is parameterized by its actions ``U = (u_0 .. u_{T-1})``; the states ``x_1 .. x_T`` are
    linear in them through ``J[t1, t2] = d x_t2 / d u_t1`` (``B_t1`` for ``t2 = t1 + 1``, then
    ``A_{t2-1} J[t1, t2-1]``). With the cost's gradient and block-diagonal Hessian in ``(X, U)``::

        g = l_U + J^T l_X          H = l_UU + J^T l_XX J + l_UX J + J^T l_XU

    (``x_0`` is given, so ``l_x0``, ``l_xx0`` and ``l_ux0`` drop out).

    :return: ``(log-likelihood, H positive definite)``.
    """
    T, ndx, nu = B.shape
    J = np.zeros((T * ndx, T * nu))  # rows: x_1..x_T; columns: u_0..u_{T-1}
    for t1 in range(T):
        block = B[t1]
        J[t1 * ndx : (t1 + 1) * ndx, t1 * nu : (t1 + 1) * nu] = block
        for t2 in range(t1 + 2, T + 1):
            block = A[t2 - 1] @ block
            J[(t2 - 1) * ndx : t2 * ndx, t1 * nu : (t1 + 1) * nu] = block
    lX = d.lx[1:].ravel()
    lU = d.lu.ravel()
    lXX = np.zeros((T * ndx, T * ndx))
    lUU = np.zeros((T * nu, T * nu))
    lUX = np.zeros((T * nu, T * ndx))
    for t in range(1, T + 1):
        lXX[(t - 1) * ndx : t * ndx, (t - 1) * ndx : t * ndx] = d.lxx[t]
    for t in range(T):
        lUU[t * nu : (t + 1) * nu, t * nu : (t + 1) * nu] = d.luu[t]
    for t in range(1, T):
        lUX[t * nu : (t + 1) * nu, (t - 1) * ndx : t * ndx] = d.lux[t]
    g = lU + J.T @ lX
    H = lUU + J.T @ lXX @ J + lUX @ J + J.T @ lUX.T
    H = 0.5 * (H + H.T)
    pd = bool(np.all(np.linalg.eigvalsh(H) > 0.0))
    sign, logdet = np.linalg.slogdet(H)
    value = -0.5 * g @ np.linalg.solve(H, g) + 0.5 * logdet - 0.5 * T * nu * math.log(2.0 * math.pi)
    return float(value), pd


# ----------------------------------------------------------------------------- random problems
def random_problem(seed: int, T: int, nx: int, nu: int, horizon: int | None = None):
    """Time-varying linear dynamics (for ``horizon`` steps, default ``T``), a random demo of ``T`` steps,
    and a convex quadratic-feature cost."""
    rng = np.random.default_rng(seed)
    H = T if horizon is None else horizon
    A = np.eye(nx) + 0.3 * rng.normal(size=(H, nx, nx))
    B = rng.normal(size=(H, nx, nu))
    dyn = LinearDynamics(A, B, c=0.1 * rng.normal(size=nx))
    U = rng.normal(size=(T, nu))
    X = dyn.rollout(rng.normal(size=nx), U)
    feats = [
        QuadraticSetpoint(list(range(nx)), rng.normal(size=nx)),
        ActionSquared(per_dimension=True, nu=nu),
        LinearState([0]),
        RBFGrid(indices=(0, nx - 1), lower=-1.0, upper=1.0, num=2),
    ]
    # Positive quadratic weights keep the cost convex in U (then H is positive definite); the RBF
    # weights are small so their non-convex Hessians do not break that.
    w = np.concatenate(
        [rng.uniform(0.5, 2.0, nx), rng.uniform(0.5, 2.0, nu), rng.normal(size=1), 0.05 * rng.normal(size=4)]
    )
    return dyn, (X, U), feats, w


def random_quadratic_cost(seed: int, nx: int, nu: int) -> QuadraticCost:
    """A QuadraticCost with cross terms (l_ux != 0) and a final-state term."""
    rng = np.random.default_rng(seed + 100)
    M = rng.normal(size=(nx + nu, nx + nu))
    W = M @ M.T + 0.5 * np.eye(nx + nu)
    return QuadraticCost(
        W[:nx, :nx],
        W[nx:, nx:],
        N=W[nx:, :nx],
        q=rng.normal(size=nx),
        r=rng.normal(size=nu),
        Qf=np.eye(nx),
        qf=rng.normal(size=nx),
        x_ref=rng.normal(size=nx),
    )


SIZES = [(5, 2, 1), (7, 3, 2), (10, 3, 1), (6, 2, 2)]


@pytest.mark.parametrize("seed", range(len(SIZES)))
def test_dp_equals_dense_laplace_formula(seed: int) -> None:
    T, nx, nu = SIZES[seed]
    dyn, (X, U), feats, w = random_problem(seed, T, nx, nu)
    A, B = dyn.linearize(X, U)
    for cost in (LinearFeatureCost(feats, w), random_quadratic_cost(seed, nx, nu)):
        d = cost.evaluate(X, U)
        dense, pd = dense_log_likelihood(A, B, d)
        assert pd
        dp = log_likelihood(dyn, cost, [(X, U)])
        assert dp == pytest.approx(dense, rel=1e-8)


def test_dense_reference_is_the_exact_gaussian_log_density() -> None:
    # Sanity of the reference itself: for a quadratic cost on linear dynamics the Laplace approximation is
    # exact, and eq. 4.2 is the log-density of the demo's actions under p(U) ∝ exp(-l(U)), a Gaussian with
    # precision H and mean U - H^{-1} g. Here g and H come from finite differences of the rolled-out total
    # cost (no J), and the density from scipy.
    from scipy.stats import multivariate_normal

    T, nx, nu = 4, 2, 1
    dyn, (X, U), _, _ = random_problem(11, T, nx, nu)
    cost = random_quadratic_cost(11, nx, nu)
    A, B = dyn.linearize(X, U)
    d = cost.evaluate(X, U)
    dense, _ = dense_log_likelihood(A, B, d)
    # Build g and H by finite differences of the true total cost in U (independent of J).
    x0 = X[0]

    def total(Uf: np.ndarray) -> float:
        Uv = Uf.reshape(T, nu)
        return float(np.sum(cost.value(dyn.rollout(x0, Uv), Uv)))

    u = U.ravel()
    n = u.size
    h = 1e-4
    g = np.array([(total(u + h * e) - total(u - h * e)) / (2 * h) for e in np.eye(n)])
    H = np.array(
        [
            [
                (total(u + h * (a + b)) - total(u + h * (a - b)) - total(u - h * (a - b)) + total(u - h * (a + b)))
                / (4 * h * h)
                for b in np.eye(n)
            ]
            for a in np.eye(n)
        ]
    )
    H = 0.5 * (H + H.T)
    density = multivariate_normal(mean=u - np.linalg.solve(H, g), cov=np.linalg.inv(H)).logpdf(u)
    assert dense == pytest.approx(density, rel=1e-6)


def test_dp_equals_dense_on_nonlinear_dynamics() -> None:
    # On nonlinear dynamics both use the linearization along the demo (§4.3 drops the second-order term).
    dyn = PendulumDynamics(max_torque=None)
    rng = np.random.default_rng(7)
    T = 8
    U = rng.normal(size=(T, 1))
    X = dyn.rollout(np.array([0.5, -0.3]), U)
    cost = LinearFeatureCost([QuadraticSetpoint([0, 1], [np.pi, 0.0]), ActionSquared()], [3.0, 0.5, 0.2])
    A, B = dyn.linearize(X, U)
    dense, pd = dense_log_likelihood(A, B, cost.evaluate(X, U))
    assert pd
    assert log_likelihood(dyn, cost, [(X, U)]) == pytest.approx(dense, rel=1e-8)


def test_demos_are_summed_across_lengths() -> None:
    dyn, demo0, feats, w = random_problem(1, 6, 3, 2, horizon=9)
    rng = np.random.default_rng(2)
    demos = [demo0]
    for T in (4, 6, 9):
        U = rng.normal(size=(T, 2))
        demos.append((dyn.rollout(rng.normal(size=3), U), U))
    cost = LinearFeatureCost(feats, w)
    batches = prepare_demos(dyn, demos)
    assert sorted(b.horizon for b in batches) == [4, 6, 9]
    assert sorted(np.concatenate([b.index for b in batches]).tolist()) == [0, 1, 2, 3]
    expected = 0.0
    for X, U in demos:
        A, B = dyn.linearize(X, U)
        expected += dense_log_likelihood(A, B, cost.evaluate(X, U))[0]
    assert log_likelihood(dyn, cost, demos) == pytest.approx(expected, rel=1e-8)


@pytest.mark.parametrize("seed", range(8))
def test_positive_definiteness_agrees_with_dense_hessian(seed: int) -> None:
    # H is positive definite exactly when every pivot Q_uu of the block elimination is.
    T, nx, nu = 5, 2, 2
    dyn, (X, U), feats, _ = random_problem(seed, T, nx, nu)
    rng = np.random.default_rng(seed + 50)
    # Weights that may be negative: with these seeds H is positive definite in 3 of the 8 cases.
    w = np.concatenate(
        [
            rng.uniform(-0.3, 1.0, size=nx),
            rng.uniform(-0.5, 1.5, size=nu),
            rng.normal(size=1),
            0.05 * rng.normal(size=4),
        ]
    )
    cost = LinearFeatureCost(feats, w)
    A, B = dyn.linearize(X, U)
    dense, pd = dense_log_likelihood(A, B, cost.evaluate(X, U))
    res = laplace_pass(A[None], B[None], CostExpansion.from_derivatives([cost.evaluate(X, U)]))
    assert res.positive_definite == pd
    if pd:
        assert res.log_likelihood == pytest.approx(dense, rel=1e-8)
    else:
        assert res.log_likelihood == -math.inf and res.failed_step is not None


# ----------------------------------------------------------------------------- gradients
def _fd_gradient(fun, w: np.ndarray) -> np.ndarray:
    grad = np.empty_like(w)
    for i in range(w.size):
        h = 1e-5 * max(1.0, abs(w[i]))
        e = np.zeros_like(w)
        e[i] = h
        grad[i] = (fun(w + e) - fun(w - e)) / (2.0 * h)
    return grad


def _demo_set(dyn, rng, lengths, nx, nu, pendulum=False):
    demos = []
    for T in lengths:
        U = rng.normal(size=(T, nu)) * (0.5 if pendulum else 1.0)
        demos.append((dyn.rollout(rng.normal(size=nx) * 0.5, U), U))
    return demos


@pytest.mark.parametrize("case", ["linear", "pendulum"])
def test_weight_gradient_matches_finite_differences(case: str) -> None:
    rng = np.random.default_rng(21)
    if case == "linear":
        dyn, _, feats, w = random_problem(3, 6, 3, 2, horizon=9)
        demos = _demo_set(dyn, rng, [6, 6, 9], 3, 2)
    else:
        dyn = PendulumDynamics(max_torque=None)
        feats = [
            QuadraticSetpoint([0, 1], [np.pi, 0.0]),
            ActionSquared(),
            RBFGrid(indices=(0, 1), lower=(-1.0, -2.0), upper=(1.0, 2.0), num=3),
            LinearState([1]),
        ]
        w = np.concatenate([[2.0, 0.5, 0.3], 0.1 * rng.normal(size=9), [0.2]])
        demos = _demo_set(dyn, rng, [7, 7, 5], 2, 1, pendulum=True)
    lik = LinearLikelihood(dyn, feats, demos)
    value, grad = lik.value_and_grad(w)
    assert grad is not None and math.isfinite(value)
    assert value == pytest.approx(sum(log_likelihood(dyn, LinearFeatureCost(feats, w), [d]) for d in demos), rel=1e-12)
    fd = _fd_gradient(lik.value, w)
    scale = np.max(np.abs(fd))
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-5 * scale)


def test_vjp_and_appendix_a_jvp_match_finite_differences_of_every_expansion_term() -> None:
    # Arbitrary (not feature-generated) expansions with cross terms, several demos batched together.
    rng = np.random.default_rng(8)
    N, T, ndx, nu = 3, 6, 3, 2
    A = np.eye(ndx) + 0.3 * rng.normal(size=(N, T, ndx, ndx))
    B = rng.normal(size=(N, T, ndx, nu))

    def spd(*shape: int) -> np.ndarray:
        M = rng.normal(size=shape + (shape[-1],))
        return M @ np.swapaxes(M, -1, -2) + np.eye(shape[-1])

    exp = CostExpansion(
        lx=rng.normal(size=(N, T + 1, ndx)),
        lu=rng.normal(size=(N, T, nu)),
        lxx=0.3 * spd(N, T + 1, ndx),
        luu=spd(N, T, nu),
        lux=0.2 * rng.normal(size=(N, T, nu, ndx)),
    )
    res = laplace_pass(A, B, exp)
    assert res.positive_definite
    G = laplace_vjp(A, B, res)
    names = ["lx", "lu", "lxx", "luu", "lux"]
    directions = {}
    for name in names:
        D = rng.normal(size=getattr(exp, name).shape)
        directions[name] = D + np.swapaxes(D, -1, -2) if name in ("lxx", "luu") else D
    # Forward mode: one tangent direction per expansion term, all at once (K = 5).
    zeros = {
        name: np.zeros(getattr(exp, name).shape[:2] + (len(names),) + getattr(exp, name).shape[2:]) for name in names
    }
    for k, name in enumerate(names):
        zeros[name][:, :, k] = directions[name]
    jvp = laplace_jvp(A, B, res, CostExpansion(**zeros))
    h = 1e-6
    for k, name in enumerate(names):
        D = directions[name]
        plus = CostExpansion(**{n: getattr(exp, n) + (h * D if n == name else 0.0) for n in names})
        minus = CostExpansion(**{n: getattr(exp, n) - (h * D if n == name else 0.0) for n in names})
        fd = (laplace_pass(A, B, plus).log_likelihood - laplace_pass(A, B, minus).log_likelihood) / (2 * h)
        vjp = float(np.sum(getattr(G, name) * D))
        assert vjp == pytest.approx(fd, rel=1e-6, abs=1e-8), name
        assert jvp[k] == pytest.approx(vjp, rel=1e-10, abs=1e-12), name


def test_appendix_a_recursion_gives_the_weight_gradient() -> None:
    # For a linear cost the Appendix A tangent of weight k is feature k's derivative block.
    dyn, (X, U), feats, w = random_problem(4, 7, 3, 2)
    lik = LinearLikelihood(dyn, feats, [(X, U)])
    _, grad = lik.value_and_grad(w)
    batch = prepare_demos(dyn, [(X, U)])[0]
    res = laplace_pass(batch.A, batch.B, expand_cost(LinearFeatureCost(feats, w), batch))
    from sb3_gps.ioc.features import stack_features

    fb = stack_features(feats, batch)
    tangent = CostExpansion(lx=fb.fx, lu=fb.fu, lxx=fb.fxx, luu=fb.fuu, lux=fb.fux)
    np.testing.assert_allclose(laplace_jvp(batch.A, batch.B, res, tangent), grad, rtol=1e-10, atol=1e-12)


def test_gradient_requires_positive_definite_pass() -> None:
    dyn, (X, U), feats, w = random_problem(0, 5, 2, 1)
    w = w.copy()
    w[2] = -5.0  # strongly negative action weight: Q_uu < 0
    batch = prepare_demos(dyn, [(X, U)])[0]
    res = laplace_pass(batch.A, batch.B, expand_cost(LinearFeatureCost(feats, w), batch))
    assert not res.positive_definite
    with pytest.raises(ValueError, match="not positive definite"):
        laplace_vjp(batch.A, batch.B, res)
    assert LinearLikelihood(dyn, feats, [(X, U)]).value_and_grad(w) == (-math.inf, None)


# ----------------------------------------------------------------------------- input validation
def test_validate_demos_errors() -> None:
    X, U = np.zeros((6, 2)), np.zeros((5, 1))
    with pytest.raises(ValueError, match="no demonstrations"):
        validate_demos([], 2, 1)
    with pytest.raises(ValueError, match="wrap a single demo"):
        validate_demos((X, U), 2, 1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"demo 1: X must have shape \[T \+ 1 = 6"):
        validate_demos([(X, U), (X[:-1], U)], 2, 1)
    with pytest.raises(ValueError, match="demo 0: U must have shape"):
        validate_demos([(X, np.zeros((5, 2)))], 2, 1)
    with pytest.raises(ValueError, match="nx=3"):
        validate_demos([(X, U)], 3, 1)
    Xn = X.copy()
    Xn[2, 1] = np.nan
    with pytest.raises(ValueError, match="demo 0: X has 1 NaN or inf"):
        validate_demos([(Xn, U)], 2, 1)
    Ui = U.copy()
    Ui[0, 0] = np.inf
    with pytest.raises(ValueError, match="demo 0: U has 1 NaN or inf"):
        validate_demos([(X, Ui)], 2, 1)
    with pytest.raises(ValueError, match=r"\(X, U\) pair"):
        validate_demos([X], 2, 1)


def test_expansion_shape_errors() -> None:
    exp = CostExpansion(
        np.zeros((1, 3, 2)), np.zeros((1, 2, 1)), np.zeros((1, 3, 2, 2)), np.ones((1, 2, 1, 1)), np.zeros((1, 2, 1, 3))
    )
    with pytest.raises(ValueError, match="lux has shape"):
        laplace_pass(np.zeros((1, 2, 2, 2)), np.zeros((1, 2, 2, 1)), exp)
    with pytest.raises(ValueError, match="expected A"):
        laplace_pass(np.zeros((2, 2, 2)), np.zeros((1, 2, 2, 1)), exp)
