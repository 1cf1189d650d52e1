"""Tests for sb3_gps.ioc.gp: the GP cost (§4.5), its derivatives, the joint objective's exact gradient, and
learning a cost that the given features cannot express linearly."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from sb3_gps.costs import Cost
from sb3_gps.dynamics.analytic import LinearDynamics, PendulumDynamics
from sb3_gps.ioc.features import ActionSquared, BaseFeature, FeatureDerivatives, LinearState, QuadraticSetpoint, RBFGrid
from sb3_gps.ioc.gp import GPCost, GPLikelihood, select_inducing
from sb3_gps.ioc.likelihood import log_likelihood
from sb3_gps.ioc.linear import LinearFeatureCost
from sb3_gps.ioc.local_ioc import DummyRegularizer, LocalIOC
from sb3_gps.trajopt import ILQG

EPS = 1e-5
# Input noise of the random problems: squared feature units, or units of each input's variance (a larger
# value there, since the variances are of order 0.1 and a near-singular K would leave the objective undefined).
NOISE, NOISE_RELATIVE = 0.05, 1.0


def random_gp_problem(
    seed: int = 0, output_scale: float = 1.0, relative_noise: bool = False, inducing_selection: str = "even"
):
    rng = np.random.default_rng(seed)
    dyn = PendulumDynamics(max_torque=None)
    demos = []
    for T in (6, 6, 4):
        U = 0.5 * rng.normal(size=(T, 1))
        demos.append((dyn.rollout(0.5 * rng.normal(size=2), U), U))
    gp_feats = [LinearState([0, 1]), ActionSquared()]
    lin_feats = [ActionSquared(), QuadraticSetpoint([1]), DummyRegularizer()]
    lik = GPLikelihood(
        dyn,
        gp_feats,
        lin_feats,
        demos,
        max_inducing=10,
        noise=NOISE_RELATIVE if relative_noise else NOISE,
        output_scale=output_scale,
        relative_noise=relative_noise,
        inducing_selection=inducing_selection,
    )
    z = lik.initial_point([1.0, 0.5, 2.0])
    n = lik.inducing.shape[0]
    z[:n] = 0.3 * rng.normal(size=n)
    z[n : n + 3] += 0.2 * rng.normal(size=3)  # log lambda (2) and log beta
    z[n + 3] = 0.3
    return dyn, demos, gp_feats, lin_feats, lik, z


def test_gp_cost_derivatives_match_finite_differences() -> None:
    dyn, demos, gp_feats, lin_feats, lik, z = random_gp_problem()
    cost = lik.cost(z, linear_features=lin_feats[:2])
    assert isinstance(cost, Cost) and isinstance(cost, GPCost)
    X, U = demos[0]
    d = cost.evaluate(X, U)
    np.testing.assert_allclose(d.l, cost.value(X, U), rtol=1e-12)
    T = U.shape[0]
    for j in range(2):
        Xp, Xm = X.copy(), X.copy()
        Xp[:, j] += EPS
        Xm[:, j] -= EPS
        fd = (cost.value(Xp, U) - cost.value(Xm, U)) / (2 * EPS)
        np.testing.assert_allclose(d.lx[:, j], fd, rtol=1e-6, atol=1e-8)
        fd_x = (cost.evaluate(Xp, U).lx - cost.evaluate(Xm, U).lx) / (2 * EPS)
        np.testing.assert_allclose(d.lxx[:, :, j], fd_x, rtol=1e-6, atol=1e-8)
        fd_u = (cost.evaluate(Xp, U).lu - cost.evaluate(Xm, U).lu) / (2 * EPS)
        np.testing.assert_allclose(d.lux[:, :, j], fd_u, rtol=1e-6, atol=1e-8)
    Up, Um = U + EPS, U - EPS
    np.testing.assert_allclose(d.lu[:, 0], ((cost.value(X, Up) - cost.value(X, Um)) / (2 * EPS))[:T], rtol=1e-6)
    np.testing.assert_allclose(
        d.luu[:, :, 0], (cost.evaluate(X, Up).lu - cost.evaluate(X, Um).lu) / (2 * EPS), rtol=1e-6, atol=1e-8
    )
    batched = cost.value(np.stack([X, X + 0.1]), np.stack([U, U]))
    np.testing.assert_allclose(batched[1], cost.value(X + 0.1, U), rtol=1e-13)


def dense_gp_prior(
    F: np.ndarray, y: np.ndarray, lam: np.ndarray, beta: float, noise: float | np.ndarray, output_scale: float = 1.0
) -> float:
    s2 = np.broadcast_to(np.asarray(noise, dtype=float), (F.shape[1],))
    n = F.shape[0]
    K = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            K[i, j] = beta * math.exp(
                -0.5 * sum(lam[k] * ((F[i, k] - F[j, k]) ** 2 + (s2[k] if i != j else 0.0)) for k in range(F.shape[1]))
            )
    K_inv = np.linalg.inv(K)
    return float(
        -0.5 * y @ K_inv @ y / output_scale**2
        - 0.5 * np.linalg.slogdet(K)[1]
        - 0.5 * np.trace(K_inv @ K_inv)
        - np.sum(np.log(lam + 1.0))
    )


@pytest.mark.parametrize(("output_scale", "relative_noise"), [(1.0, False), (7.0, False), (1.0, True)])
def test_objective_is_ioc_likelihood_plus_gp_prior(output_scale: float, relative_noise: bool) -> None:
    dyn, demos, gp_feats, lin_feats, lik, z = random_gp_problem(1, output_scale, relative_noise)
    ioc, prior = lik.parts(z)
    # The IOC part is the generic eq. 4.4 likelihood of the GP cost (regularizer included as a feature).
    assert ioc == pytest.approx(log_likelihood(dyn, lik.cost(z, linear_features=lin_feats), demos), rel=1e-12)
    p = lik.unpack(z)
    # Relative noise: s2 in units of each GP input's variance over the inducing points.
    s2 = NOISE_RELATIVE * np.var(lik.inducing, axis=0) if relative_noise else NOISE
    assert prior == pytest.approx(dense_gp_prior(lik.inducing, p.y, p.lam, p.beta, s2, output_scale), rel=1e-10)
    assert lik.value(z) == pytest.approx(ioc + prior, rel=1e-14)
    assert lik.inducing.shape == (10, 3)


@pytest.mark.parametrize(
    ("seed", "output_scale", "relative_noise", "inducing_selection"),
    [
        (0, 1.0, False, "even"),
        (1, 1.0, False, "even"),
        (1, 0.2, False, "even"),
        (0, 3.0, True, "even"),
        (2, 1.0, True, "even"),
        (2, 1.0, True, "farthest"),
    ],
)
def test_objective_gradient_matches_finite_differences(
    seed: int, output_scale: float, relative_noise: bool, inducing_selection: str
) -> None:
    # Every parameter: GP outputs y, log lambda, log beta and the linear weights (regularizer included).
    _, _, _, _, lik, z = random_gp_problem(seed, output_scale, relative_noise, inducing_selection)
    value, grad = lik.value_and_grad(z)
    assert grad is not None and value == pytest.approx(lik.value(z), rel=1e-13)
    fd = np.empty_like(z)
    for i in range(z.size):
        e = np.zeros_like(z)
        e[i] = EPS
        fd[i] = (lik.value(z + e) - lik.value(z - e)) / (2 * EPS)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-5 * np.max(np.abs(fd)))


class ScaledState(BaseFeature):
    """``c x_j``: a GP input with the units of :class:`LinearState` times ``c``."""

    def __init__(self, indices: list[int], c: float) -> None:
        self._inner, self._c = LinearState(indices), c

    @property
    def size(self) -> int:
        return self._inner.size

    @property
    def labels(self) -> tuple[str, ...]:
        return self._inner.labels

    def evaluate(self, X: np.ndarray, U: np.ndarray) -> FeatureDerivatives:
        d = self._inner.evaluate(X, U)
        return FeatureDerivatives(d.f * self._c, d.fx * self._c, d.fu, d.fxx, d.fuu, d.fux)

    def value(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        return self._inner.value(X, U) * self._c


@pytest.mark.parametrize("relative_noise", [False, True])
def test_relative_noise_keeps_the_gp_alive_on_inputs_of_tiny_scale(relative_noise: bool) -> None:
    # The driving GP's failure: one input in units 1e-3 of the others (a squared heading) gets an initial
    # lambda ~ 1e6 times larger, and with absolute noise exp(-1/2 s2 sum lambda) underflows, so every
    # covariance between distinct points is 0 and the objective has no gradient in y. Relative noise makes
    # the initial kernel, and so the IOC likelihood and its y-gradient, independent of the inputs' units.
    dyn, demos, _, _, _, _ = random_gp_problem(0)
    lin = [ActionSquared(), QuadraticSetpoint([1]), DummyRegularizer()]
    w = [1.0, 0.5, 2.0]
    grads, iocs = [], []
    for c in (1.0, 1e-3):
        lik = GPLikelihood(
            dyn, [ScaledState([0, 1], c)], lin, demos, max_inducing=10, noise=3.0, relative_noise=relative_noise
        )
        z = lik.initial_point(w)
        n = lik.inducing.shape[0]
        off_diagonal = lik._kernel(lik.unpack(z))[~np.eye(n, dtype=bool)]
        _, grad = lik.value_and_grad(z)
        assert grad is not None
        grads.append(grad[:n])
        iocs.append(lik.parts(z)[0])
        if relative_noise or c == 1.0:
            assert off_diagonal.min() > 1e-6
        else:
            assert off_diagonal.max() < 1e-100
    assert iocs[0] == pytest.approx(iocs[1], rel=1e-12)  # y = 0: the linear part alone
    if relative_noise:
        np.testing.assert_allclose(grads[1], grads[0], rtol=1e-8, atol=1e-10 * np.max(np.abs(grads[0])))
    else:
        assert np.max(np.abs(grads[1])) < 1e-100 < 1e-3 * np.max(np.abs(grads[0]))


# ----------------------------------------------------------------------------- learning
NAV = LinearDynamics(np.eye(2), np.eye(2))  # planar navigation: the action is the step
TROUGH = [RBFGrid(indices=(0, 1), lower=0.0, upper=0.0, num=1, width=1.0), ActionSquared()]
TRUE_NAV = LinearFeatureCost(TROUGH, [-20.0, 5.0])  # a Gaussian trough at the origin plus an action penalty
T_NAV = 10


@cache
def nav_demos(seed: int, n: int) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """Locally optimal demos: one sample of each start's soft-optimal iLQG controller."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        x0 = rng.uniform(-1.5, 1.5, size=2)
        ctrl = ILQG(NAV, TRUE_NAV, temperature=1.0).solve(x0, np.zeros((T_NAV, 2))).controller
        assert ctrl is not None
        X, U = NAV.rollout_feedback(x0, ctrl, ctrl.sample_noise(rng))
        out.append((X, U))
    return tuple(out)


def cost_loss(cost: Cost, x0s: np.ndarray) -> float:
    """§4.6's metric: true cost along the learned cost's optimal path minus the true optimum's."""
    loss = []
    for x0 in x0s:
        ref = ILQG(NAV, TRUE_NAV).solve(x0, np.zeros((T_NAV, 2)))
        got = ILQG(NAV, cost).solve(x0, np.zeros((T_NAV, 2)))
        loss.append(np.sum(TRUE_NAV.value(got.X, got.U)) - np.sum(TRUE_NAV.value(ref.X, ref.U)))
    return float(np.mean(loss))


def test_gp_learns_a_cost_the_features_cannot_express_linearly() -> None:
    demos = list(nav_demos(0, 10))
    held_out = list(nav_demos(1, 20))
    # The GP only sees the raw position; a linear cost in it has no curvature and cannot make a trough.
    ioc = LocalIOC(
        NAV,
        [LinearState([0, 1])],
        cost_model="gp",
        linear_features=[ActionSquared()],
        max_inducing=50,
        gtol=1e-6,
        ftol=1e-10,
    )
    gp = ioc.fit(demos)
    res = ioc.result_
    assert isinstance(gp, GPCost) and res is not None and res.converged and res.gp is not None
    assert res.reg_weight <= 1e-5 * max(np.max(np.abs(res.weights)), np.max(np.abs(res.gp.y)))
    assert gp.inducing.shape == (50, 2)
    linear = LocalIOC(NAV, [LinearState([0, 1]), ActionSquared()], min_decrease=0.5).fit(demos)
    steps = len(held_out) * T_NAV * 2
    ll_true = log_likelihood(NAV, TRUE_NAV, held_out) / steps
    ll_gp = log_likelihood(NAV, gp, held_out) / steps
    ll_lin = log_likelihood(NAV, linear, held_out) / steps
    # Held-out log-likelihood per action dimension: the GP is close to the true cost, far above the linear one.
    assert ll_gp > ll_true - 0.1
    assert ll_gp > ll_lin + 0.3
    x0s = np.random.default_rng(9).uniform(-1.5, 1.5, size=(5, 2))
    loss_gp, loss_lin = cost_loss(gp, x0s), cost_loss(linear, x0s)
    assert loss_gp < 1.0 < 20.0 < loss_lin


def _greedy_farthest_reference(P: np.ndarray, count: int) -> list[int]:
    """Farthest-point sampling written out with a full distance matrix (the independent computation)."""
    std = P.std(axis=0)
    Z = (P - P.mean(axis=0)) / np.where(std > 1e-12, std, 1.0)
    D = np.sqrt(((Z[:, None, :] - Z[None, :, :]) ** 2).sum(-1))
    chosen = [int(np.argmin(np.linalg.norm(Z, axis=1)))]
    while len(chosen) < count:
        chosen.append(int(np.argmax(D[:, chosen].min(axis=1))))
    return sorted(chosen)


def test_select_inducing_even_and_farthest() -> None:
    rng = np.random.default_rng(0)
    # 2000 steps of "free driving" near the origin and 4 rare excursions: evenly in time, 10 points land
    # on at most one of the rare steps; farthest-point sampling takes all 4, plus 6 spread over the bulk.
    P = rng.normal(scale=0.1, size=(2004, 3))
    rare = np.array([3, 700, 1501, 1999])
    P[rare] = [[5.0, 0.0, 0.0], [0.0, -5.0, 0.0], [0.0, 0.0, 5.0], [4.0, 4.0, -4.0]]
    even = select_inducing(P, 10, "even")
    np.testing.assert_array_equal(even, np.unique(np.round(np.linspace(0, 2003, 10)).astype(int)))
    assert np.isin(rare, even).sum() <= 1
    farthest = select_inducing(P, 10, "farthest")
    assert farthest.size == 10 and np.all(np.isin(rare, farthest))
    np.testing.assert_array_equal(farthest, _greedy_farthest_reference(P, 10))
    # Inputs of very different scales are standardized first (the squared heading's variance is ~1e-6).
    Q = rng.normal(size=(300, 2)) * [1e-3, 1e3]
    np.testing.assert_array_equal(select_inducing(Q, 12, "farthest"), _greedy_farthest_reference(Q, 12))
    # At most as many as there are distinct steps; every step when the count exceeds them.
    np.testing.assert_array_equal(select_inducing(P[:5], 8, "farthest"), np.arange(5))
    assert select_inducing(np.zeros((6, 2)), 4, "farthest").size == 1
    # GPLikelihood's inducing points are the selected demo steps' GP inputs.
    *_, lik, _ = random_gp_problem(0, inducing_selection="farthest")
    *_, lik_even, _ = random_gp_problem(0)
    assert lik.inducing.shape == lik_even.inducing.shape == (10, 3)
    assert not np.allclose(lik.inducing, lik_even.inducing)
    with pytest.raises(ValueError, match="unknown inducing_selection"):
        select_inducing(P, 10, "nearest")
    with pytest.raises(ValueError, match="positive count"):
        select_inducing(P, 0, "farthest")
    with pytest.raises(ValueError, match="finite points"):
        select_inducing(np.full((3, 2), np.nan), 2, "even")


def test_gp_configuration_errors() -> None:
    with pytest.raises(ValueError, match="init_weights must be 1"):
        LocalIOC(
            NAV, [LinearState([0, 1])], cost_model="gp", linear_features=[ActionSquared()], init_weights=[1.0, 2.0]
        )
    with pytest.raises(ValueError, match="max_inducing"):
        LocalIOC(NAV, [LinearState([0, 1])], cost_model="gp", max_inducing=0)
    with pytest.raises(ValueError, match="gp_output_scale"):
        LocalIOC(NAV, [LinearState([0, 1])], cost_model="gp", gp_output_scale=0.0)
    with pytest.raises(ValueError, match="unknown gp_inducing_selection 'random'"):
        LocalIOC(NAV, [LinearState([0, 1])], cost_model="gp", gp_inducing_selection="random")
    with pytest.raises(ValueError, match="output_scale"):
        GPLikelihood(NAV, [LinearState([0, 1])], [DummyRegularizer()], list(nav_demos(0, 10)), output_scale=np.nan)
    with pytest.raises(ValueError, match="at least one GP feature"):
        GPLikelihood(NAV, [], [DummyRegularizer()], list(nav_demos(0, 10)))
    with pytest.raises(ValueError, match="inducing"):
        GPCost([LinearState([0, 1])], np.zeros((3, 1)), np.zeros(3), [1.0, 1.0], 1.0, 0.1)
    with pytest.raises(ValueError, match="lam"):
        GPCost([LinearState([0, 1])], np.zeros((3, 2)), np.zeros(3), [1.0, -1.0], 1.0, 0.1)


def test_residual_gp_starts_at_the_linear_cost() -> None:
    # The driving benchmark's residual GP: the GP features are also linear features. At y = 0 its cost, and
    # so its IOC log-likelihood, is exactly the linear cost's with the same weights.
    rng = np.random.default_rng(3)
    dyn = PendulumDynamics(max_torque=None)
    demos = []
    for T in (6, 5):
        U = 0.5 * rng.normal(size=(T, 1))
        demos.append((dyn.rollout(0.5 * rng.normal(size=2), U), U))
    gp_feats = [LinearState([0, 1]), QuadraticSetpoint([1])]
    lin_feats = [*gp_feats, ActionSquared(), DummyRegularizer()]
    w = np.array([0.3, -0.2, 1.5, 2.0, 0.0])
    lik = GPLikelihood(dyn, gp_feats, lin_feats, demos, max_inducing=8, noise=0.05)
    z = lik.initial_point(w)
    linear = LinearFeatureCost(lin_feats[:-1], w[:-1])
    gp = lik.cost(z)
    X, U = demos[0]
    np.testing.assert_allclose(gp.value(X, U), linear.value(X, U), rtol=1e-14, atol=1e-14)
    ioc, _ = lik.parts(z)
    assert ioc == pytest.approx(log_likelihood(dyn, linear, demos), rel=1e-12)
    # Away from y = 0 the GP adds to the linear part, and the gradient stays exact in every parameter.
    n = lik.inducing.shape[0]
    z[:n] = 0.3 * rng.normal(size=n)
    z[-1] = 0.2
    value, grad = lik.value_and_grad(z)
    assert grad is not None
    fd = np.array([(lik.value(z + e) - lik.value(z - e)) / (2 * EPS) for e in EPS * np.eye(z.size)])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-5 * np.max(np.abs(fd)))
    assert value == pytest.approx(lik.value(z), rel=1e-13)


def test_fixed_linear_part_learns_only_the_gp_term() -> None:
    # The residual GP on a fixed base: the linear weights stay exactly where they started (the linear IOC's
    # solution), and only the GP outputs, kernel and regularizer move. Jointly, the same fit moves them.
    demos = list(nav_demos(0, 10))
    linear = LocalIOC(NAV, [LinearState([0, 1]), ActionSquared()], min_decrease=0.5).fit(demos)
    w0 = linear.weights
    common = dict(linear_features=[LinearState([0, 1]), ActionSquared()], init_weights=w0, max_inducing=20)
    fixed = LocalIOC(NAV, [LinearState([0, 1])], "gp", gp_fixed_linear=True, max_iter=60, **common)
    joint = LocalIOC(NAV, [LinearState([0, 1])], "gp", max_iter=60, **common)
    fixed.fit(demos)
    joint.fit(demos)
    assert fixed.result_ is not None and joint.result_ is not None and fixed.result_.gp is not None
    np.testing.assert_array_equal(fixed.result_.weights, w0)
    assert np.max(np.abs(fixed.result_.gp.y)) > 1e-2  # the GP carries the trough the linear part cannot
    assert np.max(np.abs(joint.result_.weights - w0)) > 1e-3
    assert fixed.result_.log_likelihood > log_likelihood(NAV, linear, demos) + 10.0
