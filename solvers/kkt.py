"""KKT residuals of sum-of-powers static optimisation, batched, independent of the solver that produced F.

Problem: minimise sum_i c_i F_i^p s.t. A F = tau, 0 <= F <= U (U may be +inf). Definitions in
:class:`solvers.types.KKTResiduals`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from lumbarload.solvers.types import KKTResiduals

#: A fascicle within this fraction of its range from a bound counts as at that bound.
ACTIVE_TOL_REL = 1e-7


def kkt_residuals_batch(
    moment_arms_m: NDArray[np.float64],
    tau_n_m: NDArray[np.float64],
    force_n: NDArray[np.float64],
    multipliers: NDArray[np.float64],
    c: NDArray[np.float64],
    upper_n: NDArray[np.float64],
    p: float,
) -> NDArray[np.float64]:
    """Residuals (B, 4): stationarity, complementarity, primal feasibility, bound violation.

    Shapes: A (B, m, n), tau (B, m), F (B, n), lambda (B, m), c and U (n,) or (B, n).
    """
    A = np.asarray(moment_arms_m, dtype=np.float64)
    F = np.asarray(force_n, dtype=np.float64)
    B, _m, n = A.shape
    c = np.broadcast_to(np.asarray(c, dtype=np.float64), (B, n))
    U = np.broadcast_to(np.asarray(upper_n, dtype=np.float64), (B, n))
    finite = np.isfinite(U)
    u_ref = np.where(finite, U, 0.0).max(axis=1)
    u_ref = np.where(u_ref > 0, u_ref, np.maximum(np.abs(F).max(axis=1), 1.0))
    u_scale = np.where(finite, U, u_ref[:, None])
    f_pos = np.maximum(F, 0.0)
    grad_f = p * c * f_pos ** (p - 1.0)
    s = np.einsum("bmn,bm->bn", A, multipliers)
    g = grad_f - s
    at_lo = F <= ACTIVE_TOL_REL * u_scale
    at_hi = finite & (F >= U - ACTIVE_TOL_REL * u_scale)
    mu_lo = np.where(at_lo, np.maximum(g, 0.0), 0.0)
    mu_hi = np.where(at_hi, np.maximum(-g, 0.0), 0.0)
    scale = np.maximum(np.maximum(np.abs(grad_f).max(axis=1), np.abs(s).max(axis=1)), 1e-300)
    stationarity = np.abs(g - mu_lo + mu_hi).max(axis=1) / scale
    gap_hi = np.where(finite, U - F, 0.0)
    complementarity = (mu_lo * f_pos + mu_hi * np.maximum(gap_hi, 0.0)).max(axis=1) / (scale * u_ref)
    tau = np.asarray(tau_n_m, dtype=np.float64)
    primal = np.abs(np.einsum("bmn,bn->bm", A, F) - tau).max(axis=1) / np.maximum(1.0, np.abs(tau).max(axis=1))
    over = np.where(finite, F - U, 0.0)
    bound = np.maximum(np.maximum(-F, over).max(axis=1), 0.0) / u_ref
    out = np.stack([stationarity, complementarity, primal, bound], axis=1)
    return np.where(np.isfinite(out), out, np.inf)


def kkt_residuals(moment_arms_m, tau_n_m, force_n, multipliers, c, upper_n, p) -> KKTResiduals:
    """KKT residuals of one case (A (m, n), tau (m,), F (n,), lambda (m,))."""
    r = kkt_residuals_batch(
        np.asarray(moment_arms_m)[None], np.asarray(tau_n_m)[None], np.asarray(force_n)[None],
        np.asarray(multipliers)[None], c, upper_n, p,
    )[0]
    return KKTResiduals(*(float(v) for v in r))


def objective(force_n, pcsa_mm2, p: float) -> float:
    """sum_i (F_i / PCSA_i)^p for F >= 0 (N, mm2)."""
    return float(np.sum((np.maximum(force_n, 0.0) / pcsa_mm2) ** p))
