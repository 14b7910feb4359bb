"""Frozen result and settings dataclasses of the solvers package.

Units: forces in N, moments in N m, moment arms in m, PCSA in mm2, stresses in MPa (N/mm2).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

#: Statuses of :class:`MuscleForceSolution`.
STATUS_OPTIMAL = "optimal"
STATUS_OPTIMAL_INACCURATE = "optimal_inaccurate"
STATUS_INFEASIBLE = "infeasible"
STATUS_INFEASIBLE_RESERVE = "infeasible_reserve"
STATUS_FAILED = "solver_failed"


def _frozen_array(x: object) -> NDArray[np.float64]:
    a = np.array(x, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class SolverSettings:
    """Tolerances and limits of the fast and reference paths.

    Clarabel (reference path): ``clarabel_tol`` is passed as ``tol_gap_abs``, ``tol_gap_rel`` and
    ``tol_feas``; its defaults (1e-8) leave force errors of 1e-5 to 5e-4, 1e-10 gives about 1e-6.
    Fast path: dual Newton stops when max|A F - tau| <= ``fast_tol_rel`` * max(1 N m, max|tau|).
    Verification (both paths): a solution is ``optimal`` when its relative KKT residuals are all below
    ``kkt_tol``; a fast solution that fails it is re-solved on the reference path.
    Reserve actuators (OpenSim style): cost (r_j / ``reserve_optimal_moment_n_m``)^p per row, a heavy penalty
    against muscle stresses in MPa, only at the rows the minimal-reserve LP needs; that restricted problem is
    nearly an LP (the extensors saturated), so its Newton polish may take up to ``reserve_max_iter`` steps.
    """

    clarabel_tol: float = 1e-10
    clarabel_max_iter: int = 200
    fast_tol_rel: float = 1e-11
    fast_max_iter: int = 80
    kkt_tol: float = 1e-8
    reference_kkt_tol: float = 1e-6
    feasibility_tol_n_m: float = 1e-7
    reserve_optimal_moment_n_m: float = 1.0
    reserve_max_iter: int = 400
    minmax_slack_rel: float = 1e-7


class RowShortfall(NamedTuple):
    """A moment-arm row (joint axis) that the muscles cannot balance.

    ``shortfall_n_m``: the reserve moment this row needs in the minimal-total-reserve (L1) solution, signed
    like the required moment; ``lower_n_m``/``upper_n_m``: the range the muscles reach on this row alone.
    """

    row: str
    shortfall_n_m: float
    required_n_m: float
    lower_n_m: float
    upper_n_m: float


@dataclass(frozen=True, eq=False)
class FarkasCertificate:
    """Proof that A F = tau has no solution with 0 <= F <= Fmax.

    For every F in the box, ``y @ A @ F <= achievable_n_m = sum_i Fmax_i max(0, (A^T y)_i)``, while
    ``y @ tau = required_n_m > achievable_n_m``. ``margin_n_m = required - achievable`` > 0; with
    ``max|y| = 1`` (the L1-reserve dual) it equals the minimal total reserve moment sum_j |r_j|.
    """

    y: NDArray[np.float64]
    required_n_m: float
    achievable_n_m: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "y", _frozen_array(self.y))

    @property
    def margin_n_m(self) -> float:
        """How far tau lies beyond what the muscles can reach along ``y`` (positive = infeasible)."""
        return self.required_n_m - self.achievable_n_m


@dataclass(frozen=True)
class KKTResiduals:
    """Relative KKT residuals of a solution (all dimensionless, 0 at an exact optimum).

    With g = grad f(F) - A^T lambda and the implied bound multipliers mu_lo = max(g, 0) on fascicles at
    F = 0 and mu_hi = max(-g, 0) at F = Fmax (within ``active_tol`` * Fmax):
    ``stationarity`` = max|g - mu_lo + mu_hi| / scale, ``complementarity`` = max(mu_lo F + mu_hi (Fmax - F))
    / (scale * max Fmax), ``primal_feasibility`` = max|A F - tau| / max(1 N m, max|tau|),
    ``bound_violation`` = max(0, -F, F - Fmax) / max Fmax, with scale = max(max|grad f|, max|A^T lambda|).
    """

    stationarity: float
    complementarity: float
    primal_feasibility: float
    bound_violation: float

    @property
    def max(self) -> float:
        """The largest of the four residuals."""
        return max(self.stationarity, self.complementarity, self.primal_feasibility, self.bound_violation)


@dataclass(frozen=True, eq=False)
class MuscleForceSolution:
    """Muscle forces of one load case and how they were certified.

    ``force_n`` (n,) in N (NaN when infeasible without reserves); ``activation`` = F / Fmax;
    ``objective`` the criterion value (sum (F/PCSA)^p, or the max activation for min-max);
    ``equilibrium_residual_n_m`` = max|A F - tau|, the moment the muscles leave unbalanced: ~0 for an optimum,
    ~max|r| for ``infeasible_reserve`` (the reserve solve itself meets A F + r = tau, see ``kkt``), the LP's
    least reserve for ``infeasible``; ``multipliers`` the equality multipliers lambda
    (m,) (d objective / d tau); ``reserve_n_m`` the reserve moments per row when reserves were used, else
    None; ``infeasible_rows`` the rows that cannot be balanced with their shortfall; ``certificate`` the
    Farkas proof of infeasibility (None when feasible). ``solve_time_s`` is wall time of this case
    (amortised over the batch for ``solve_batch``).
    """

    force_n: NDArray[np.float64]
    activation: NDArray[np.float64]
    status: str
    method_used: str
    criterion: str
    objective: float
    max_activation: float
    equilibrium_residual_n_m: float
    kkt: KKTResiduals | None
    solve_time_s: float
    iterations: int
    multipliers: NDArray[np.float64] | None = None
    reserve_n_m: NDArray[np.float64] | None = None
    infeasible_rows: tuple[RowShortfall, ...] = ()
    certificate: FarkasCertificate | None = None
    row_names: tuple[str, ...] = ()
    message: str = ""

    def __post_init__(self) -> None:
        for name in ("force_n", "activation", "multipliers", "reserve_n_m"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, _frozen_array(v))

    @property
    def is_optimal(self) -> bool:
        """True for a certified optimum of the muscle-only problem."""
        return self.status == STATUS_OPTIMAL

    @property
    def has_forces(self) -> bool:
        """True when ``force_n`` holds usable forces (optimal, inaccurate or with reserves)."""
        return self.status in (STATUS_OPTIMAL, STATUS_OPTIMAL_INACCURATE, STATUS_INFEASIBLE_RESERVE)
