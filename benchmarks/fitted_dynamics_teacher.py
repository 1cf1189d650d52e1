"""Route 2 of the hopping-and-walking issue, measured: a guiding distribution trained on fitted dynamics.

Route 1 (the replanning teacher, ``benchmarks/teacher_robustness.py``) linearizes the exact dynamics by
finite differences at every replanning, which is what makes it slow. Route 2 is the one of Levine &
Abbeel (2014, "Learning neural network policies with guided policy search under unknown dynamics"):
one time-varying linear-Gaussian controller ``p(u | x, t) = N(U_t + k_t + K_t (x - X_t), S_t)`` per
condition, improved from its own samples on the true dynamics, so that its feedback is fitted to the
spread of states it actually visits (reset noise, action noise, contact timing) and not to one
deterministic nominal. Each iteration:

1. **samples**: ``--samples`` rollouts of ``p`` on the env's exact dynamics from training reset seeds
   (drawn from 0-999; the evaluation seeds 1000-1019 are never trained on);
2. **fit**: per time step, a linear-Gaussian model ``x_{t+1} ~ N(x_bar_{t+1} + F_t [dx; du], Sigma_t)``
   through the healthy samples' means, by least squares with a matrix-normal prior centred on the
   *exact* finite-difference Jacobians at the sample mean (``--prior-strength`` pseudo-samples), so that a
   few samples suffice in 24 dimensions;
3. **KL-bounded update**: the soft LQR of ``l / eta - log p_old`` under the fitted model, with the dual
   variable ``eta`` set by bisection so that the total ``KL(p_new || p_old)`` at the predicted state
   marginals is ``--kl-step`` per time step; the step grows or shrinks with the ratio of the actual to
   the predicted cost improvement (Levine & Abbeel's rule).

The controller starts from the replanning teacher's own executed trajectory on the nominal start (its
labels' means and its plans' gains, ``--init-*``), so route 2 starts where route 1 is.

What it reports, per iteration: the samples' healthy fraction and cost, the KL and ``eta`` of the step,
and the time of sampling, FD, fitting and the LQR; and **the evaluation of route 1's point 1**: the
controller's mean plus Gaussian exploration noise of std ``--sigma`` times half the control range, on the
stock ``env.step`` from held-out reset seeds 1000-1019 for ``--T`` steps (healthy steps, v_x, stock
return).

Run (the measurement in ``benchmarks/results/teacher/README.md``): ``OPENBLAS_NUM_THREADS=1 .venv/bin/python
benchmarks/fitted_dynamics_teacher.py --env Walker2d-v5 --sample-marginals --start-horizon 100 --extend-by 50
--init-load benchmarks/results/teacher/route2/walker2d_init_teacher_k24_r4_seed0.npz --iterations 20 --out
route2_walker2d.json`` (without ``--init-load`` the initial trajectory is planned first, about 7 minutes).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

Array = np.ndarray


@dataclass
class FittedModel:
    """Time-varying linear-Gaussian dynamics through the sample means.

    :param X_bar: mean states ``[T + 1, nx]``.
    :param U_bar: mean applied controls ``[T, nu]``.
    :param A: state Jacobians ``[T, ndx, ndx]``.
    :param B: control Jacobians ``[T, ndx, nu]``.
    :param noise: residual covariances ``[T, ndx, ndx]``.
    :param S0: covariance of the initial deviations ``[ndx, ndx]``.
    :param counts: healthy samples that entered each step's fit ``[T]``.
    :param state_cov: the healthy samples' covariance of the deviations at each step ``[T + 1, ndx, ndx]``.
    """

    X_bar: Array
    U_bar: Array
    A: Array
    B: Array
    noise: Array
    S0: Array
    counts: Array
    state_cov: Array


def fit_dynamics(
    dyn: Any, X: Array, U: Array, alive: Array, prior_strength: float, fd_eps: float
) -> tuple[FittedModel, float]:
    """Fit the per-step dynamics to samples, with the exact FD Jacobians at the sample mean as the prior.

    :param dyn: the env's :class:`~sb3_gps.dynamics.mujoco.MujocoDynamics`.
    :param X: sampled states ``[N, T + 1, nx]``.
    :param U: applied controls ``[N, T, nu]``.
    :param alive: ``[N, T + 1]``: sample ``i`` was healthy at every step up to ``t``.
    :param prior_strength: pseudo-samples of the FD prior (0: plain least squares, where it is defined).
    :param fd_eps: FD step of the prior's linearization.
    :return: the fitted model and the FD time in seconds.
    """
    N, T1, nx = X.shape
    T = T1 - 1
    ndx, nu = dyn.ndx, dyn.nu
    # Steps where fewer than two samples are still up: keep the last mean (the fit falls back to the prior).
    w = alive.astype(np.float64)
    X_bar = np.empty((T + 1, nx))
    U_bar = np.empty((T, nu))
    for t in range(T + 1):
        ws = w[:, t] if w[:, t].sum() >= 2 else np.ones(N)
        X_bar[t] = ws @ X[:, t] / ws.sum()
        if t < T:
            U_bar[t] = ws @ U[:, t] / ws.sum()
    t0 = time.perf_counter()
    A_fd, B_fd = dyn.linearize(X_bar, U_bar, eps=fd_eps)
    fd_s = time.perf_counter() - t0
    dX = dyn.state_diff(X_bar[None], X)  # [N, T + 1, ndx]
    dU = U - U_bar[None]
    Z = np.concatenate([dX[:, :-1], dU], axis=-1).transpose(1, 0, 2)  # [T, N, ndx + nu]
    Y = dX[:, 1:].transpose(1, 0, 2)  # [T, N, ndx]
    wt = np.minimum(w[:, :-1], w[:, 1:]).T  # [T, N]: healthy before and after the step
    Zw = Z * wt[..., None]
    ZZ = np.einsum("tni,tnj->tij", Zw, Z)
    YZ = np.einsum("tni,tnj->tij", Y * wt[..., None], Z)
    counts = wt.sum(axis=1)
    # The prior's covariance of z: the samples' own, floored, so the prior constrains the directions they
    # do not span (fewer samples than dimensions) as well as the ones they do.
    C = ZZ / np.maximum(counts, 1.0)[:, None, None]
    floor = 1e-6 * np.maximum(np.trace(C, axis1=1, axis2=2) / C.shape[-1], 1e-12)
    C = C + floor[:, None, None] * np.eye(C.shape[-1])
    F_fd = np.concatenate([A_fd, B_fd], axis=-1)  # [T, ndx, ndx + nu]
    m = prior_strength
    lhs = ZZ + m * C  # symmetric positive definite
    rhs = YZ + m * F_fd @ C
    F = np.linalg.solve(lhs, np.swapaxes(rhs, 1, 2)).swapaxes(1, 2)
    R = Y - np.einsum("tij,tnj->tni", F, Z)
    noise = np.einsum("tni,tnj->tij", R * wt[..., None], R) / np.maximum(counts, 1.0)[:, None, None]
    noise = 0.5 * (noise + np.swapaxes(noise, 1, 2)) + 1e-8 * np.eye(ndx)
    S0 = np.cov(dX[:, 0].T, bias=True) + 1e-10 * np.eye(ndx)
    wx = np.where((w.sum(axis=0) >= 2)[:, None], w.T, 1.0)  # [T + 1, N], as for the means
    Dw = dX.transpose(1, 0, 2)
    state_cov = np.einsum("tn,tni,tnj->tij", wx, Dw, Dw) / wx.sum(axis=1)[:, None, None] + 1e-10 * np.eye(ndx)
    model = FittedModel(X_bar, U_bar, F[..., :ndx], F[..., ndx:], noise, S0, counts, state_cov)
    return model, fd_s


def old_controller_terms(p_old: Any, model: FittedModel, dyn: Any) -> tuple[Array, Array, Array]:
    """The old controller in the model's deviation coordinates: ``u = c_t + K_t dx``, precision ``P_t``.

    :return: ``c [T, nu]``, ``K [T, nu, ndx]``, ``P [T, nu, nu]``.
    """
    dref = dyn.state_diff(p_old.X_ref[: p_old.horizon], model.X_bar[:-1])
    c = p_old.U_ref + p_old.k + np.einsum("tij,tj->ti", p_old.K, dref)
    Linv = np.linalg.inv(p_old.chol)
    P = np.swapaxes(Linv, 1, 2) @ Linv
    return c, p_old.K, P


def kl_step(
    eta: float, model: FittedModel, cost_d: Any, c_old: Array, K_old: Array, P_old: Array, sample_marginals: bool
) -> tuple[float, Any, Array, float] | None:
    """One soft LQR of ``l / eta - log p_old`` on the fitted model, and its KL to ``p_old``.

    With ``sample_marginals`` the KL and the expected cost are taken at the samples' own state
    distribution at each step (mean deviation 0, their covariance) instead of the model's propagated one.

    :return: ``(KL, backward pass, new covariances [T, nu, nu], predicted expected cost)``, or ``None`` if
        ``Q_uu`` is not positive definite (``eta`` too small).
    """
    from sb3_gps.trajopt import backward_pass

    T, nu = model.U_bar.shape
    r = model.U_bar - c_old  # the mean control's offset from the old controller's mean
    Pr = np.einsum("tij,tj->ti", P_old, r)
    KtP = np.swapaxes(K_old, 1, 2) @ P_old
    lx = cost_d.lx / eta
    lx[:T] -= np.einsum("tji,tj->ti", K_old, Pr)
    lxx = cost_d.lxx / eta
    lxx[:T] += KtP @ K_old
    lu = cost_d.lu / eta + Pr
    luu = cost_d.luu / eta + P_old
    lux = cost_d.lux / eta - P_old @ K_old
    bp = backward_pass(model.A, model.B, lx, lu, lxx, luu, lux, mu=0.0, bounds=None)
    if bp is None:
        return None
    Quu = 0.5 * (bp.Quu + np.swapaxes(bp.Quu, 1, 2))
    try:
        np.linalg.cholesky(Quu)
    except np.linalg.LinAlgError:
        return None
    cov = np.linalg.inv(Quu)
    # State marginals of the new controller under the fitted model, and the KL of its conditionals.
    ndx = model.A.shape[1]
    mu = np.zeros(ndx)
    S = model.S0.copy()
    kl = 0.0
    exp_cost = 0.0
    logdet_old = -np.linalg.slogdet(P_old)[1]
    logdet_new = np.linalg.slogdet(cov)[1]
    for t in range(T):
        if sample_marginals:
            mu, S = np.zeros(ndx), model.state_cov[t]
        du_mean = bp.k[t] + bp.K[t] @ mu
        d = bp.k[t] + r[t]  # new mean minus old mean at dx = 0: (U_bar + k) - c
        D = bp.K[t] - K_old[t]
        e = d + D @ mu
        kl += 0.5 * (
            np.trace(P_old[t] @ cov[t]) - nu + logdet_old[t] - logdet_new[t] + e @ P_old[t] @ e
            + np.trace(D.T @ P_old[t] @ D @ S)
        )
        # Quadratic model of the expected cost at this step.
        Suu = cov[t] + bp.K[t] @ S @ bp.K[t].T
        exp_cost += (
            cost_d.l[t] + cost_d.lx[t] @ mu + cost_d.lu[t] @ du_mean
            + 0.5 * (mu @ cost_d.lxx[t] @ mu + np.trace(cost_d.lxx[t] @ S))
            + 0.5 * (du_mean @ cost_d.luu[t] @ du_mean + np.trace(cost_d.luu[t] @ Suu))
            + du_mean @ cost_d.lux[t] @ mu + np.trace(cost_d.lux[t] @ S @ bp.K[t].T)
        )
        Acl = model.A[t] + model.B[t] @ bp.K[t]
        mu = model.A[t] @ mu + model.B[t] @ du_mean
        S = Acl @ S @ Acl.T + model.B[t] @ cov[t] @ model.B[t].T + model.noise[t]
        S = 0.5 * (S + S.T)
    if sample_marginals:
        mu, S = np.zeros(ndx), model.state_cov[T]
    exp_cost += cost_d.l[T] + cost_d.lx[T] @ mu + 0.5 * (mu @ cost_d.lxx[T] @ mu + np.trace(cost_d.lxx[T] @ S))
    return float(kl), bp, cov, float(exp_cost)


def kl_bounded_update(
    model: FittedModel, cost_d: Any, old_terms: tuple[Array, Array, Array], p_old: Any, dyn: Any,
    kl_target: float, sample_marginals: bool
) -> tuple[Any, dict[str, float]]:
    """The controller minimizing the fitted model's expected cost within ``KL <= kl_target`` of ``p_old``.

    ``cost_d`` is the cost expanded at the model's mean trajectory, ``old_terms`` :func:`old_controller_terms`.
    """
    from sb3_gps.trajopt.controller import LinearGaussianController

    c_old, K_old, P_old = old_terms
    lo, hi = np.log(1e-6), np.log(1e8)
    best = None
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        out = kl_step(float(np.exp(mid)), model, cost_d, c_old, K_old, P_old, sample_marginals)
        if out is None or out[0] > kl_target:
            lo = mid  # too far from p_old (or not positive definite): a larger eta stays closer
        else:
            best = (float(np.exp(mid)), out)
            hi = mid
        if best is not None and out is not None and abs(out[0] - kl_target) < 0.1 * kl_target:
            break
    if best is None:
        # Even the largest eta is too far: stay at p_old's mean (a zero step).
        return p_old, {"eta": float("inf"), "kl": 0.0, "predicted_cost": float("nan")}
    eta, (kl, bp, cov, pred) = best
    chol = np.linalg.cholesky(cov)
    p_new = LinearGaussianController(
        model.X_bar, model.U_bar, bp.K, bp.k, chol, state_diff=dyn.state_diff, control_bounds=dyn.control_bounds
    )
    return p_new, {"eta": eta, "kl": kl, "predicted_cost": pred}


def truncated(p: Any, horizon: int) -> Any:
    """The first ``horizon`` steps of a linear-Gaussian controller."""
    from sb3_gps.trajopt.controller import LinearGaussianController

    a = p.to_arrays()
    cut = {k: (v[: horizon + 1] if k == "X_ref" else v[:horizon]) if k in ("X_ref", "U_ref", "K", "k", "chol") else v
           for k, v in a.items()}
    return LinearGaussianController.from_arrays(cut, state_diff=p.state_diff)


def spliced(head: Any, full: Any, dyn: Any) -> Any:
    """``head`` for its horizon, then ``full`` for the rest of ``full``'s."""
    from sb3_gps.trajopt.controller import LinearGaussianController

    H = head.horizon
    X_ref = np.concatenate([head.X_ref[:H], full.X_ref[H:]])
    cat = [np.concatenate([getattr(head, n)[:H], getattr(full, n)[H:]]) for n in ("U_ref", "K", "k", "chol")]
    return LinearGaussianController(X_ref, *cat, state_diff=dyn.state_diff, control_bounds=dyn.control_bounds)


def teacher_initial_controller(dyn: Any, cost: Any, T: int, seed: int, args: argparse.Namespace) -> Any:
    """The replanning teacher's executed trajectory from reset seed ``seed``, as a linear-Gaussian controller.

    The teacher acts on the exact dynamics without noise; its labels' means at the visited states and its
    plans' gains there make the controller's mean and feedback, with an isotropic covariance of std
    ``--init-std`` times half the control range.
    """
    from sb3_gps.trajopt.controller import LinearGaussianController
    from sb3_gps.trajopt.ilqg import ILQGSettings
    from sb3_gps.trajopt.teacher import ReplanningTeacher, TeacherSettings

    settings = TeacherSettings(iterations_per_replan=args.init_iterations, replan_every=args.init_replan_every,
                               ilqg_settings=ILQGSettings(tol_rel_cost=args.init_tol))
    teacher = ReplanningTeacher(dyn, cost, settings)
    x = dyn.initial_state(seed)
    teacher.reset(x)
    X, U, K = [x], [], []
    for t in range(T):
        lab = teacher.label(t, x)
        _, _, Kp = teacher.plan
        K.append(Kp[t - teacher.plan_start])
        U.append(lab.mean)
        x = dyn.step(x, lab.mean)
        X.append(x)
        if (t + 1) % 100 == 0:
            logging.info("init teacher step %d: height %.2f, x %.1f", t + 1, x[1], x[0])
    lo, hi = dyn.control_bounds
    half = 0.5 * (hi - lo)
    chol = np.broadcast_to(np.diag(args.init_std * half), (T, dyn.nu, dyn.nu)).copy()
    return LinearGaussianController(np.array(X), np.array(U), np.array(K), None, chol,
                                    state_diff=dyn.state_diff, control_bounds=dyn.control_bounds)


def alive_mask(X: Array, health: Any, nq: int, nv: int) -> Array:
    """``[..., T + 1]``: healthy at every step up to ``t`` (the env's own check, which runs after each step)."""
    ok = health.healthy(X, nq, nv)
    ok[..., 0] = True
    return np.cumprod(ok, axis=-1).astype(bool)


def evaluate(env_id: str, controller: Any, T: int, sigma: float, seeds: range) -> dict[str, Any]:
    """The controller's mean plus exploration noise on the stock ``env.step`` from held-out reset seeds."""
    rows = []
    for seed in seeds:
        env = gym.make(env_id, max_episode_steps=T)
        env.reset(seed=seed)
        d = env.unwrapped.data  # type: ignore[attr-defined]
        lo, hi = env.action_space.low, env.action_space.high
        half = 0.5 * (hi - lo)
        rng = np.random.default_rng(seed)
        ret, vx, healthy = 0.0, [], 0
        for t in range(T):
            x = np.concatenate([d.qpos, d.qvel, d.act])
            # Clipped as the actuators clip: the stock reward charges the action it is given.
            u = np.clip(controller.mean(t, x) + sigma * half * rng.standard_normal(half.shape), lo, hi)
            _, r, terminated, truncated, info = env.step(u)
            ret += float(r)
            vx.append(float(info["x_velocity"]))
            if terminated:
                break
            healthy += 1
            if truncated:
                break
        env.close()
        rows.append({"seed": seed, "healthy_steps": healthy, "v_x": float(np.mean(vx)), "return": ret})
    return {
        "healthy": int(sum(r["healthy_steps"] >= T for r in rows)),
        "episodes": len(rows),
        "mean_healthy_steps": float(np.mean([r["healthy_steps"] for r in rows])),
        "mean_v_x": float(np.mean([r["v_x"] for r in rows])),
        "mean_return": float(np.mean([r["return"] for r in rows])),
        "rows": rows,
    }


def main() -> None:
    from sb3_gps.costs import LocomotionCost
    from sb3_gps.costs.locomotion import gym_health_ranges
    from sb3_gps.dynamics import MujocoDynamics
    from sb3_gps.trajopt.controller import LinearGaussianController

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="Walker2d-v5")
    p.add_argument("--T", type=int, default=1000)
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument("--samples", type=int, default=60, help="rollouts per iteration")
    p.add_argument("--prior-strength", type=float, default=1.0, help="pseudo-samples of the FD prior")
    p.add_argument("--kl-step", type=float, default=0.05, help="initial KL bound per time step")
    p.add_argument("--sigma", type=float, default=0.05, help="evaluation noise std / half control range")
    p.add_argument("--fd-eps", type=float, default=1e-6)
    p.add_argument("--init-seed", type=int, default=0)
    p.add_argument("--init-iterations", type=int, default=8)
    p.add_argument("--init-replan-every", type=int, default=4)
    p.add_argument("--init-tol", type=float, default=1e-3)
    p.add_argument("--init-std", type=float, default=0.05, help="initial controller std / half control range")
    p.add_argument("--init-load", type=Path, default=None,
                   help="load the initial controller (.npz); its covariance is replaced by --init-std's")
    p.add_argument("--init-save", type=Path, default=None, help="save the initial controller (.npz)")
    p.add_argument("--sample-marginals", action="store_true",
                   help="KL and expected cost at the samples' state distribution, not the model's propagated one")
    p.add_argument("--start-horizon", type=int, default=100, help="first training horizon")
    p.add_argument("--extend-by", type=int, default=50, help="horizon growth once the samples hold it")
    p.add_argument("--extend-at", type=float, default=0.9, help="healthy fraction of samples that extends it")
    p.add_argument("--eval-seeds", type=int, default=20, help="held-out seeds 1000, 1001, ...")
    p.add_argument("--seed", type=int, default=0, help="seed of the training resets and sample noise")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--cost", nargs="*", default=[], metavar="NAME=VALUE")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")

    dyn = MujocoDynamics.from_env(args.env, n_threads=args.threads)
    overrides = {k: float(v) for k, v in (kv.split("=", 1) for kv in args.cost)}
    cost = LocomotionCost.for_env(dyn.env, **overrides)
    health = gym_health_ranges(dyn.env)
    T = args.T
    t0 = time.perf_counter()
    if args.init_load is not None:
        with np.load(args.init_load, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
        # The loaded trajectory and gains, with the covariance of ``--init-std``.
        lo, hi = dyn.control_bounds
        arrays["chol"] = np.broadcast_to(np.diag(args.init_std * 0.5 * (hi - lo)), arrays["chol"].shape).copy()
        p_cur = LinearGaussianController.from_arrays(arrays, state_diff=dyn.state_diff)
    else:
        p_cur = teacher_initial_controller(dyn, cost, T, args.init_seed, args)
        if args.init_save is not None:
            np.savez_compressed(args.init_save, **p_cur.to_arrays())
    init_s = time.perf_counter() - t0
    seeds = range(1000, 1000 + args.eval_seeds)
    ev = evaluate(args.env, p_cur, T, args.sigma, seeds)
    logging.info("init (%.0f s): held-out healthy %d/%d, mean healthy steps %.0f, v_x %.2f, return %.0f",
                 init_s, ev["healthy"], ev["episodes"], ev["mean_healthy_steps"], ev["mean_v_x"], ev["mean_return"])
    result: dict[str, Any] = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
                              "init_s": init_s, "init_eval": ev, "iterations": []}
    rng = np.random.default_rng(args.seed)
    kl_per_step = args.kl_step
    prev_cost = None
    prev_pred = None
    horizon = min(args.start_horizon, T)
    for it in range(args.iterations):
        t_it = time.perf_counter()
        p_head = truncated(p_cur, horizon)
        x0 = np.stack([dyn.initial_state(int(s)) for s in rng.integers(0, 1000, args.samples)])
        noise = rng.standard_normal((args.samples, horizon, dyn.nu))
        Xs, Us = dyn.rollout_feedback(x0, p_head, noise)
        sample_s = time.perf_counter() - t_it
        alive = alive_mask(Xs, health, dyn.nq, dyn.nv)
        sample_cost = float(np.mean(np.sum(cost.value(Xs, Us), axis=-1)))
        healthy_frac = float(np.mean(alive[:, -1]))
        if prev_cost is not None and prev_pred is not None and np.isfinite(prev_pred[0] - prev_pred[1]):
            predicted = prev_pred[0] - prev_pred[1]
            actual = prev_cost - sample_cost
            ratio = predicted / (2.0 * max(predicted - actual, 1e-6)) if predicted > 0 else 0.5
            kl_per_step = float(np.clip(kl_per_step * np.clip(ratio, 0.1, 5.0), 1e-4, 1.0))
        t_fit = time.perf_counter()
        model, fd_s = fit_dynamics(dyn, Xs, Us, alive, args.prior_strength, args.fd_eps)
        fit_s = time.perf_counter() - t_fit - fd_s
        t_lqr = time.perf_counter()
        # The old controller's predicted cost under this model is the KL-0 end of the same update.
        cost_d = cost.evaluate(model.X_bar, model.U_bar)
        c_old, K_old, P_old = old_controller_terms(p_head, model, dyn)
        at_old = kl_step(1e12, model, cost_d, c_old, K_old, P_old, args.sample_marginals)
        pred_old = at_old[3] if at_old is not None else float("nan")
        p_new_head, info = kl_bounded_update(
            model, cost_d, (c_old, K_old, P_old), p_head, dyn, kl_per_step * horizon, args.sample_marginals
        )
        lqr_s = time.perf_counter() - t_lqr
        t_ev = time.perf_counter()
        ev_cur = evaluate(args.env, p_cur, T, args.sigma, seeds)
        eval_s = time.perf_counter() - t_ev
        row = {
            "iteration": it, "horizon": horizon, "sample_cost": sample_cost, "samples_healthy": healthy_frac,
            "samples_mean_healthy_steps": float(np.mean(alive.sum(axis=1) - 1)),
            "kl_per_step_target": kl_per_step, **info, "predicted_old": pred_old,
            "min_fit_count": float(model.counts.min()),
            "time_s": {"samples": sample_s, "fd": fd_s, "fit": fit_s, "lqr": lqr_s, "eval": eval_s},
            "eval_of_sampled_controller": {k: v for k, v in ev_cur.items() if k != "rows"},
            "eval_rows": ev_cur["rows"],
        }
        result["iterations"].append(row)
        logging.info(
            "it %d (H %d): samples healthy %.2f (mean %.0f steps), cost %.0f; held-out %d/%d (mean %.0f steps, "
            "v_x %.2f, return %.0f); KL %.1f (target %.1f), eta %.3g, pred %.0f -> %.0f; time samples %.1f "
            "fd %.1f fit %.2f lqr %.1f eval %.1f",
            it, horizon, healthy_frac, row["samples_mean_healthy_steps"], sample_cost, ev_cur["healthy"],
            ev_cur["episodes"], ev_cur["mean_healthy_steps"], ev_cur["mean_v_x"], ev_cur["mean_return"],
            info["kl"], kl_per_step * horizon, info["eta"], pred_old, info["predicted_cost"], sample_s, fd_s,
            fit_s, lqr_s, eval_s,
        )
        p_cur = spliced(p_new_head, p_cur, dyn)
        if healthy_frac >= args.extend_at and horizon < T:
            # The samples hold the current horizon: train on a longer one (the tail is still the initial plan).
            horizon = min(T, horizon + args.extend_by)
            prev_cost = prev_pred = None
        else:
            prev_cost, prev_pred = sample_cost, (pred_old, info["predicted_cost"])
        args.out.write_text(json.dumps(result, indent=1))
    ev = evaluate(args.env, p_cur, T, args.sigma, seeds)
    result["final_eval"] = ev
    logging.info("final: held-out healthy %d/%d, mean healthy steps %.0f, v_x %.2f, return %.0f",
                 ev["healthy"], ev["episodes"], ev["mean_healthy_steps"], ev["mean_v_x"], ev["mean_return"])
    args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
