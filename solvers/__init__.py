"""Certified convex static optimisation of muscle forces (issue 4, DESIGN.md section 5).

A leaf package on plain numpy arrays: moment-arm matrix A (joint axes x fascicles, m), required moments
tau (N m), PCSA (mm2) and Fmax (N) in; muscle forces (N) with status, objective, KKT residuals and, when
infeasible, a Farkas certificate and the rows that cannot be balanced out.

>>> opt = StaticOptimizer(pcsa_mm2, max_force_n, n_rows=12, row_names=names)   # doctest: +SKIP
>>> sol = opt.solve(A, tau)                                                      # doctest: +SKIP
"""

from solvers.criteria import Criterion
from solvers.errors import MuscleForceInfeasibleError, SolverInputError
from solvers.optimizer import StaticOptimizer
from solvers.types import (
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
