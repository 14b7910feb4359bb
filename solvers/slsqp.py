"""Cross-check path: scipy SLSQP from many random starts (Lerchl 2022 used MATLAB GlobalSearch).

For tests and benchmarks only; the pipeline uses :class:`solvers.StaticOptimizer`. The variable is the
activation x = F / Fmax in [0, 1]; the objective sum ((Fmax x) / PCSA)^p is scaled by its value at the first
start so SLSQP's ftol is relative.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

try:  # optional: SLSQP's small dense solves run ~25x slower with multithreaded OpenBLAS on a loaded machine
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover - threadpoolctl is not a declared dependency
    threadpool_limits = None


def _single_threaded_blas():
    return threadpool_limits(limits=1, user_api="blas") if threadpool_limits else contextlib.nullcontext()


@dataclass(frozen=True, eq=False)
class MultistartResult:
    """Best SLSQP solution over the starts; per-start objectives (inf when a start failed or was infeasible).

    ``objective`` is sum (F/PCSA)^p of ``force_n``; ``equilibrium_residual_n_m`` its max|A F - tau|.
    """

    force_n: NDArray[np.float64]
    objective: float
    equilibrium_residual_n_m: float
    objectives: NDArray[np.float64]
    residuals_n_m: NDArray[np.float64]
    n_success: int
    solve_time_s: float


def _scaled_objective(x: NDArray[np.float64], sigma: NDArray[np.float64], p: float, ref_obj: float) -> float:
    """sum (sigma x)^p / ref_obj for activations x (n,), sigma = Fmax / PCSA (N/mm2)."""
    xp = np.maximum(x, 0.0)
    return float(np.sum((sigma * xp) ** p)) / ref_obj


def _scaled_objective_gradient(
    x: NDArray[np.float64], sigma: NDArray[np.float64], p: float, ref_obj: float
) -> NDArray[np.float64]:
    """Gradient (n,) of :func:`_scaled_objective`."""
    xp = np.maximum(x, 0.0)
    return p * sigma**p * xp ** (p - 1.0) / ref_obj


def _equilibrium_residual(
    x: NDArray[np.float64], arms_scaled: NDArray[np.float64], tau: NDArray[np.float64]
) -> NDArray[np.float64]:
    """(A Fmax) x - tau (m,), N m."""
    return arms_scaled @ x - tau


def _equilibrium_jacobian(
    x: NDArray[np.float64], arms_scaled: NDArray[np.float64], tau: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Jacobian (m, n) of :func:`_equilibrium_residual`: the scaled moment arms A Fmax (m)."""
    return arms_scaled


def solve_slsqp_multistart(
    moment_arms_m: NDArray[np.float64],
    required_moment_n_m: NDArray[np.float64],
    pcsa_mm2: NDArray[np.float64],
    max_force_n: NDArray[np.float64],
    *,
    p: float = 3.0,
    n_starts: int = 20,
    seed: int = 20240601,
    ftol: float = 1e-12,
    max_iter: int = 500,
    feasibility_tol_n_m: float = 1e-6,
) -> MultistartResult:
    """Minimise sum (F/PCSA)^p s.t. A F = tau, 0 <= F <= Fmax by SLSQP from ``n_starts`` random starts.

    Starts are uniform activations in [0, 1] (seeded). A start counts when SLSQP reports success and
    max|A F - tau| <= ``feasibility_tol_n_m``; the best such start is returned (NaN forces if none).
    """
    t0 = time.perf_counter()
    A = np.asarray(moment_arms_m, dtype=np.float64)
    tau = np.asarray(required_moment_n_m, dtype=np.float64)
    pcsa = np.asarray(pcsa_mm2, dtype=np.float64)
    fmax = np.asarray(max_force_n, dtype=np.float64)
    n = pcsa.size
    sigma = fmax / pcsa
    arms_scaled = A * fmax[None, :]
    rng = np.random.default_rng(seed)
    starts = rng.uniform(0.0, 1.0, size=(n_starts, n))
    ref_obj = max(float(np.sum((sigma * 0.1) ** p)), 1e-300)
    cons = {"type": "eq", "fun": _equilibrium_residual, "jac": _equilibrium_jacobian, "args": (arms_scaled, tau)}
    bounds = [(0.0, 1.0)] * n
    objectives = np.full(n_starts, np.inf)
    residuals = np.full(n_starts, np.inf)
    best_x = None
    n_success = 0
    for k in range(n_starts):
        with _single_threaded_blas():
            res = minimize(_scaled_objective, starts[k], args=(sigma, p, ref_obj), jac=_scaled_objective_gradient,
                           method="SLSQP", bounds=bounds, constraints=[cons], options={"ftol": ftol, "maxiter": max_iter})
        x = np.clip(res.x, 0.0, 1.0)
        resid = float(np.abs(arms_scaled @ x - tau).max())
        residuals[k] = resid
        if res.success and resid <= feasibility_tol_n_m:
            n_success += 1
            objectives[k] = float(np.sum((sigma * x) ** p))
            if best_x is None or objectives[k] < np.min(objectives[:k], initial=np.inf):
                best_x = x
    if best_x is None:
        force = np.full(n, np.nan)
        obj = float("nan")
        resid = float("nan")
    else:
        force = best_x * fmax
        obj = float(np.sum((force / pcsa) ** p))
        resid = float(np.abs(A @ force - tau).max())
    return MultistartResult(force, obj, resid, objectives, residuals, n_success, time.perf_counter() - t0)
