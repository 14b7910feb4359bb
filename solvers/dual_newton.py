"""Fast path: batched Newton's method on the dual of the sum-of-powers static optimisation.

PROBLEM (per load case b, frames and units of the caller: A in m, F in N, tau in N m)
    minimise   f(F) = sum_i c_i F_i^p,   c_i = PCSA_i^-p,  p > 1
    subject to A F = tau,  0 <= F_i <= U_i  (U_i = Fmax_i, may be +inf for reserve actuators).

DUAL. With multipliers lambda (m,) and s = A^T lambda, the Lagrangian separates per fascicle and its
minimiser over the box is explicit:  F_i(s_i) = clip((max(s_i, 0) / (p c_i))^(1/(p-1)), 0, U_i).
The negated dual  phi(lambda) = sum_i h_i(s_i) - lambda^T tau,  h_i(s) = s F_i(s) - c_i F_i(s)^p,
is convex and continuously differentiable with  grad phi = A F(s) - tau  (the equilibrium residual) and
generalised Hessian  A diag(dF/ds) A^T,  dF_i/ds_i = F_i / ((p - 1) s_i) on 0 < F_i < U_i and 0 elsewhere.

SOLVING STRATEGY. Damped (Levenberg-regularised) Newton on phi with an Armijo line search whose trial
steps are all evaluated at once, vectorised over the whole batch. At the solution grad phi = 0 is primal
feasibility, and stationarity, bounds and complementarity hold by construction of F(s).

INFEASIBILITY. If tau is not reachable, phi is unbounded below and lambda runs off along a Farkas direction
y: y^T tau > sum_i U_i max(0, (A^T y)_i) >= y^T A F for every F in the box. Each iteration tests
y = lambda / max|lambda| and reports the certificate when the inequality holds with margin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

#: Armijo sufficient-decrease constant and the trial step lengths (all tried at once).
_ARMIJO_C = 1e-4
_STEPS = 0.3 ** np.arange(0, 14, dtype=np.float64)
#: Levenberg regularisation relative to the largest Hessian diagonal, raised when a line search fails.
_REG_REL_START = 1e-12
_REG_REL_MAX = 1e-2
#: A Farkas margin must exceed this multiple of the tolerance scale to count as a certificate.
_FARKAS_MARGIN_REL = 1e-8
#: First iteration at which the Farkas test runs.
_FARKAS_FIRST_ITER = 2
#: Relative rounding allowance of phi in the Armijo test.
_PHI_ROUNDING = 1e-14


@dataclass(frozen=True, eq=False)
class DualNewtonResult:
    """Raw batched result: forces (B, n), multipliers (B, m), per-case convergence and certificates.

    ``converged[b]``: max|A F - tau| <= tolerance; ``farkas[b]``: a certified infeasibility direction y
    (B, m) is in ``farkas_y[b]`` with margin ``farkas_margin[b]`` (N m, on the y scale max|y| = 1).
    """

    force_n: NDArray[np.float64]
    multipliers: NDArray[np.float64]
    residual_n_m: NDArray[np.float64]
    converged: NDArray[np.bool_]
    farkas: NDArray[np.bool_]
    farkas_y: NDArray[np.float64]
    farkas_margin_n_m: NDArray[np.float64]
    iterations: NDArray[np.int64]


def primal_from_dual(s: NDArray[np.float64], c: NDArray[np.float64], upper: NDArray[np.float64], p: float):
    """Box-constrained Lagrangian minimiser F(s) and its derivative dF/ds (elementwise, any shape).

    F_i = clip((max(s_i, 0) / (p c_i))^(1/(p-1)), 0, U_i); dF/ds = F / ((p-1) s) where 0 < F < U, else 0.
    """
    free = _free_force(s, c, p)
    force = np.minimum(free, upper)
    interior = (s > 0.0) & (free < upper)
    dfds = np.zeros_like(free)
    np.divide(free, (p - 1.0) * s, out=dfds, where=interior)
    return force, dfds


def _free_force(s, c, p):
    """Unbounded maximiser (max(s, 0) / (p c))^(1/(p-1))."""
    ratio = np.maximum(s, 0.0)
    ratio /= p * c
    if p == 3.0:
        return np.sqrt(ratio, out=ratio)
    if p == 2.0:
        return ratio
    return np.power(ratio, 1.0 / (p - 1.0), out=ratio)


def _force(s, c, upper, p):
    """F(s) only (no derivative), for line-search trials."""
    return np.minimum(_free_force(s, c, p), upper)


def _mv(a, x):
    """Batched A x: a (..., m, n), x (..., n) -> (..., m) (matmul, about 2x faster than einsum here)."""
    return (a @ x[..., None])[..., 0]


def _rmv(a, y):
    """Batched A^T y: a (..., m, n), y (..., m) -> (..., n)."""
    return (y[..., None, :] @ a)[..., 0, :]


def _power(x, p):
    """x**p with the common exponents as multiplications (x >= 0)."""
    if p == 3.0:
        return x * x * x
    if p == 2.0:
        return x * x
    return x**p


def _phi(s, force, c, p, lam, tau):
    """Negated dual value sum_i (s_i F_i - c_i F_i^p) - lambda^T tau over the last axes."""
    h = s * force - c * _power(force, p)
    return h.sum(axis=-1) - np.einsum("...m,...m->...", lam, tau)


def farkas_margin(moment_arms_m, tau_n_m, upper_n, y):
    """Margin y^T tau - sum_i U_i max(0, (A^T y)_i) for y (..., m); positive proves infeasibility.

    Fascicles with an infinite bound contribute +inf when (A^T y)_i > 0 and 0 otherwise.
    """
    s = _rmv(np.asarray(moment_arms_m), np.asarray(y))
    with np.errstate(invalid="ignore"):
        reach = np.where(s > 0.0, upper_n * s, 0.0).sum(axis=-1)
    return np.einsum("...m,...m->...", y, tau_n_m) - reach


def solve_dual_newton(
    moment_arms_m: NDArray[np.float64],
    tau_n_m: NDArray[np.float64],
    c: NDArray[np.float64],
    upper_n: NDArray[np.float64],
    p: float,
    *,
    tol_rel: float = 1e-11,
    max_iter: int = 80,
    lambda0: NDArray[np.float64] | None = None,
) -> DualNewtonResult:
    """Solve a batch of sum-of-powers problems by Newton on the dual.

    Parameters
    ----------
    moment_arms_m : (B, m, n) moment-arm matrices (rows: joint axes, columns: fascicles), m.
    tau_n_m : (B, m) required moments, N m.
    c : (n,) or (B, n) objective weights (PCSA^-p); upper_n : (n,) or (B, n) bounds (inf allowed).
    p : exponent > 1.
    tol_rel : stop when max|A F - tau| <= tol_rel * max(1, max|tau|) per case.
    lambda0 : optional (B, m) warm start.
    """
    # Trial steps of infeasible cases can overflow; they are rejected by the finiteness checks.
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _solve_dual_newton(moment_arms_m, tau_n_m, c, upper_n, p, tol_rel=tol_rel, max_iter=max_iter,
                                  lambda0=lambda0)


def _solve_dual_newton(
    moment_arms_m: NDArray[np.float64],
    tau_n_m: NDArray[np.float64],
    c: NDArray[np.float64],
    upper_n: NDArray[np.float64],
    p: float,
    *,
    tol_rel: float = 1e-11,
    max_iter: int = 80,
    lambda0: NDArray[np.float64] | None = None,
) -> DualNewtonResult:
    """Implementation of :func:`solve_dual_newton` (floating-point warnings silenced by the caller)."""
    A = np.asarray(moment_arms_m, dtype=np.float64)
    tau = np.asarray(tau_n_m, dtype=np.float64)
    B, m, n = A.shape
    # Contiguous per-case copies: ufuncs on stride-0 broadcast views are about 2x slower here.
    c = np.ascontiguousarray(np.broadcast_to(np.asarray(c, dtype=np.float64), (B, n)))
    U = np.ascontiguousarray(np.broadcast_to(np.asarray(upper_n, dtype=np.float64), (B, n)))
    tol = tol_rel * np.maximum(1.0, np.abs(tau).max(axis=1))
    bounded = bool(np.all(np.isfinite(U)))
    eye = np.eye(m)

    lam = _initial_multipliers(A, tau, c, U, p) if lambda0 is None else np.array(lambda0, dtype=np.float64)
    s = _rmv(A, lam)
    force, dfds = primal_from_dual(s, c, U, p)
    phi = _phi(s, force, c, p, lam, tau)
    grad = _mv(A, force) - tau

    reg_rel = np.full(B, _REG_REL_START)
    active = np.ones(B, dtype=bool)
    converged = np.zeros(B, dtype=bool)
    farkas = np.zeros(B, dtype=bool)
    farkas_y = np.zeros((B, m))
    farkas_m = np.full(B, -np.inf)
    iterations = np.zeros(B, dtype=np.int64)

    for it in range(max_iter + 1):
        res = np.abs(grad).max(axis=1)
        converged = res <= tol
        pending = ~(converged | farkas)
        if bounded and it >= _FARKAS_FIRST_ITER and pending.any():
            # Farkas test on the cases still iterating (feasible ones converge before this matters).
            _record_farkas(A, tau, U, lam, np.flatnonzero(pending), farkas, farkas_y, farkas_m)
        active = ~(converged | farkas)
        if not active.any():
            break
        # Views (no copies) while every case is still iterating, fancy indexing once some are done.
        sel = slice(None) if active.all() else np.flatnonzero(active)
        iterations[sel] += 1
        Ai, ci, Ui, lam_i, s_i, g_i, phi_i, tau_i = A[sel], c[sel], U[sel], lam[sel], s[sel], grad[sel], phi[sel], tau[sel]
        step = _newton_step(Ai, dfds[sel], g_i, reg_rel[sel], eye)
        slope = np.einsum("bm,bm->b", g_i, step)
        ds = _rmv(Ai, step)
        slack = _PHI_ROUNDING * np.abs(phi_i)
        # Full Newton step first for everyone; the shorter steps only for the cases that reject it.
        # Near the optimum the decrease of phi drowns in rounding, so a full step that halves the
        # equilibrium residual is accepted too.
        s_new = s_i + ds
        lam_new = lam_i + step
        f_new = _force(s_new, ci, Ui, p)
        phi_new = _phi(s_new, f_new, ci, p, lam_new, tau_i)
        g_new = _mv(Ai, f_new) - tau_i
        res_new = np.abs(g_new).max(axis=1)
        ok = (phi_new <= phi_i + slack + _ARMIJO_C * slope) | (res_new <= 0.5 * np.abs(g_i).max(axis=1))
        ok &= np.isfinite(phi_new) & np.isfinite(lam_new).all(axis=1)
        accepted = ok.copy()
        bad = np.flatnonzero(~ok)
        full = ok
        if bad.size:
            any_ok, s_short, lam_short, phi_short = _shorter_steps(
                s_i[bad], lam_i[bad], ds[bad], step[bad], ci[bad], Ui[bad], p, phi_i[bad], slack[bad], slope[bad],
                tau_i[bad],
            )
            good = bad[any_ok]
            s_new[good] = s_short
            lam_new[good] = lam_short
            phi_new[good] = phi_short
            accepted[good] = True
        # A failed line search means the quadratic model is poor: regularise more and stay put.
        reg_rel[sel] = np.where(accepted, np.maximum(reg_rel[sel] * 0.1, _REG_REL_START),
                                np.minimum(reg_rel[sel] * 1e3, _REG_REL_MAX))
        keep = ~accepted
        s_new[keep] = s_i[keep]
        lam_new[keep] = lam_i[keep]
        phi_new[keep] = phi_i[keep]
        f_acc, d_acc = primal_from_dual(s_new, ci, Ui, p)
        s[sel], lam[sel], phi[sel], force[sel], dfds[sel] = s_new, lam_new, phi_new, f_acc, d_acc
        # The full-step residual is already known; recompute only where a shorter step (or none) was taken.
        redo = np.flatnonzero(~full)
        if redo.size:
            g_new[redo] = _mv(Ai[redo], f_acc[redo]) - tau_i[redo]
        grad[sel] = g_new

    residual = np.abs(_mv(A, force) - tau).max(axis=1)
    converged = residual <= tol
    return DualNewtonResult(force, lam, residual, converged & ~farkas, farkas, farkas_y, farkas_m, iterations)


def _record_farkas(A, tau, U, lam, idx, farkas, farkas_y, farkas_m) -> None:
    """Farkas test of the cases ``idx`` at y = lambda / max|lambda|; marks the certified ones in place.

    ``farkas`` (B,) bool, ``farkas_y`` (B, m) the certificate direction, ``farkas_m`` (B,) its margin (N m).
    """
    y = lam[idx] / np.maximum(np.abs(lam[idx]).max(axis=1, keepdims=True), 1e-300)
    marg = farkas_margin(A[idx], tau[idx], U[idx], y)
    hit = marg > _FARKAS_MARGIN_REL * np.maximum(1.0, np.abs(tau[idx]).max(axis=1))
    farkas_y[idx[hit]] = y[hit]
    farkas_m[idx[hit]] = marg[hit]
    farkas[idx[hit]] = True


def _newton_step(A, dfds, grad, reg_rel, eye):
    """Newton direction (k, m) on the dual: solve (A diag(dF/ds) A^T + reg) step = -grad per case.

    The regularisation is ``reg_rel`` (k,) times the largest diagonal entry of the Hessian.
    """
    H = (A * dfds[:, None, :]) @ A.transpose(0, 2, 1)
    diag_max = np.maximum(np.einsum("bmm->bm", H).max(axis=1), 1e-300)
    H = H + (reg_rel * diag_max)[:, None, None] * eye
    return -np.linalg.solve(H, grad[..., None])[..., 0]


def _shorter_steps(s, lam, ds, step, c, U, p, phi, slack, slope, tau):
    """Backtracking over the step lengths ``_STEPS[1:]`` for cases (k,) whose full step was rejected.

    Returns ``any_ok`` (k,) and, for those cases, s, lambda and phi at the longest acceptable length
    (Armijo decrease within the rounding ``slack``, finite values).
    """
    t = _STEPS[1:]
    s_try = s[:, None, :] + t[None, :, None] * ds[:, None, :]
    lam_try = lam[:, None, :] + t[None, :, None] * step[:, None, :]
    f_try = _force(s_try, c[:, None, :], U[:, None, :], p)
    phi_try = _phi(s_try, f_try, c[:, None, :], p, lam_try, tau[:, None, :])
    ok_try = phi_try <= (phi + slack)[:, None] + _ARMIJO_C * t[None, :] * slope[:, None]
    ok_try &= np.isfinite(phi_try) & np.isfinite(lam_try).all(axis=2)
    any_ok = ok_try.any(axis=1)
    k = ok_try.argmax(axis=1)
    rows = np.flatnonzero(any_ok)
    return any_ok, s_try[rows, k[rows]], lam_try[rows, k[rows]], phi_try[rows, k[rows]]


def _initial_multipliers(A, tau, c, U, p):
    """A starting lambda: the direction of the unbounded weighted least-norm solution, best scale on a grid.

    The direction solves (A W A^T) v = tau with W = diag(Fmax^2) (what the p = 2 criterion would give
    without bounds); the scale alpha of lambda = alpha v minimising phi is picked from a log grid.
    """
    B, m, _n = A.shape
    finite_u = np.where(np.isfinite(U), U, np.nan)
    w_scale = np.nanmax(finite_u, axis=1, keepdims=True)
    w_scale = np.where(np.isfinite(w_scale), w_scale, 1.0)
    W = np.where(np.isfinite(U), U, w_scale) ** 2
    M = (A * W[:, None, :]) @ A.transpose(0, 2, 1)
    M = M + (1e-12 * np.maximum(np.einsum("bmm->bm", M).max(axis=1), 1e-300))[:, None, None] * np.eye(m)
    v = np.linalg.solve(M, tau[..., None])[..., 0]
    sv = _rmv(A, v)
    # Scale so that the largest fascicle sits near the middle of its range, then search a grid around it.
    with np.errstate(divide="ignore", invalid="ignore"):
        target = np.where(np.isfinite(U), 0.5 * U, w_scale)
        s_needed = p * c * target ** (p - 1.0)
        ratio = np.where(sv > 0, s_needed / sv, np.inf).min(axis=1)
    ratio = np.where(np.isfinite(ratio) & (ratio > 0), ratio, 1.0)
    alphas = ratio[:, None] * np.logspace(-6, 3, 10)[None, :]
    lam_try = alphas[..., None] * v[:, None, :]
    s_try = alphas[..., None] * sv[:, None, :]
    f_try, _ = primal_from_dual(s_try, c[:, None, :], U[:, None, :], p)
    phi_try = _phi(s_try, f_try, c[:, None, :], p, lam_try, tau[:, None, :])
    phi_try = np.where(np.isfinite(phi_try), phi_try, np.inf)
    best = phi_try.argmin(axis=1)
    return lam_try[np.arange(B), best]
