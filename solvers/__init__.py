"""Certified convex static optimisation of muscle forces (docs/architecture.md, "Solvers").

A leaf package on plain numpy arrays (it imports nothing else from lumbarload): moment-arm matrix A (rows:
joint axes such as ``"L4_L5/flexion"``; columns: fascicles; metres), required moments tau (N m), PCSA
(mm2) and Fmax (N) in; muscle forces (N) out, with status, objective, max activation, equilibrium
residual, KKT residuals, timing and, when infeasible, a Farkas certificate and the rows that cannot be
balanced.

    opt = StaticOptimizer(pcsa_mm2, max_force_n, n_rows=12, row_names=names)  # once per patient model
    sol = opt.solve(A, tau)                      # raises MuscleForceInfeasibleError when infeasible
    sols = opt.solve_batch(A_b, tau_b)           # (B, m, n), (B, m): one vectorised fast solve
    sol = opt.solve(A, tau, reserve=True)        # reserve actuators when the muscles cannot balance tau

``method="auto"`` (default) uses the dual-Newton fast path for the power criteria and verifies every
answer (KKT residuals <= ``SolverSettings.kkt_tol``); unverified cases are re-solved by cvxpy + Clarabel
(``method="reference"``). ``Criterion.minmax()`` always takes the reference path.
"""

from lumbarload.solvers.criteria import Criterion
from lumbarload.solvers.errors import MuscleForceInfeasibleError, SolverInputError
from lumbarload.solvers.optimizer import StaticOptimizer
from lumbarload.solvers.types import (
    FarkasCertificate,
    KKTResiduals,
    MuscleForceSolution,
    RowShortfall,
    SolverSettings,
)

__all__ = [
    "Criterion",
    "FarkasCertificate",
    "KKTResiduals",
    "MuscleForceInfeasibleError",
    "MuscleForceSolution",
    "RowShortfall",
    "SolverInputError",
    "SolverSettings",
    "StaticOptimizer",
]
