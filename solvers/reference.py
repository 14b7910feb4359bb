"""Reference path: cvxpy + Clarabel, built once per model with DPP Parameters, re-solved per load case.

The variable is the activation x = F / Fmax (in [0, 1]); the Parameters are
``arms_scaled`` = A diag(Fmax) (m, n, N m per unit activation), ``tau`` (m,), ``stress_weight`` =
w^(1/p) Fmax / PCSA (n,, nonneg; a product, never a division by a Parameter) and ``x_max`` (n,).
Minimising sum_i (stress_weight_i x_i)^p is w * sum_i (F_i / PCSA_i)^p. The scale w (about 1 / the optimal
objective, estimated per case from the weighted least-norm forces) matters: cubic stresses of a few
hundredths sum to ~1e-3, far below Clarabel's absolute gap tolerance, which leaves forces of inactive
fascicles undetermined at the 1e-4 level; with w the measured force errors drop to ~1e-8.
Powers use Clarabel's power cone (``approx=False``), measured here more accurate than the SOC rewriting.
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
from numpy.typing import NDArray

from lumbarload.solvers.criteria import Criterion
from lumbarload.solvers.types import SolverSettings

logger = logging.getLogger(__name__)

SOLVER = cp.CLARABEL
_INFEASIBLE = (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE)


@dataclass(frozen=True, eq=False)
class ReferenceResult:
    """One reference solve: forces (n,), multipliers lambda (m,) of A F = tau for the unscaled objective."""

    status: str
    force_n: NDArray[np.float64] | None
    reserve_n_m: NDArray[np.float64] | None
    multipliers: NDArray[np.float64] | None
    iterations: int
    solve_time_s: float
    max_activation: float = float("nan")


def objective_scale_estimate(moment_arms_m, tau_n_m, pcsa_mm2, max_force_n, p: float) -> float:
    """1 / sum (|F_ln| / PCSA)^p of the weighted least-norm F_ln = W A^T (A W A^T)^-1 tau, W = Fmax^2."""
    A = np.asarray(moment_arms_m)
    W = np.asarray(max_force_n) ** 2
    M = (A * W) @ A.T
    M = M + 1e-12 * max(float(np.trace(M)), 1e-300) * np.eye(len(M))
    f_ln = W * (A.T @ np.linalg.solve(M, tau_n_m))
    est = float(np.sum((np.minimum(np.abs(f_ln), max_force_n) / pcsa_mm2) ** p))
    return 1.0 / est if est > 1e-300 and np.isfinite(est) else 1.0


class ReferenceProblem:
    """The cvxpy problem of one model; ``solve`` only sets Parameter values and re-solves.

    ``reserve=True`` adds reserve moments r = r_pos - r_neg per row with cost (r / R_opt)^p (times w).
    ``criterion.kind == "minmax"`` builds the epigraph LP min t s.t. x <= t instead.
    """

    def __init__(
        self,
        pcsa_mm2: NDArray[np.float64],
        max_force_n: NDArray[np.float64],
        n_rows: int,
        criterion: Criterion,
        settings: SolverSettings,
        *,
        reserve: bool = False,
    ) -> None:
        self.pcsa_mm2 = np.asarray(pcsa_mm2, dtype=np.float64)
        self.max_force_n = np.asarray(max_force_n, dtype=np.float64)
        self.criterion = criterion
        self.settings = settings
        self.reserve = reserve
        n = len(self.pcsa_mm2)
        m = int(n_rows)
        self.p = criterion.exponent
        self.arms_scaled = cp.Parameter((m, n), name="arms_scaled")
        self.tau = cp.Parameter(m, name="required_moment_n_m")
        self.x = cp.Variable(n, name="activation")
        self.x_max = cp.Parameter(n, nonneg=True, name="x_max")
        self.x_max.value = np.ones(n)
        lhs = self.arms_scaled @ self.x
        cons = [self.x >= 0, self.x <= self.x_max]
        if criterion.kind == "minmax":
            self.t = cp.Variable(name="max_activation")
            cons.append(self.x <= self.t)
            objective = self.t
            self.r_pos = self.r_neg = None
        else:
            self.stress_weight = cp.Parameter(n, nonneg=True, name="stress_weight")
            objective = cp.sum(cp.power(cp.multiply(self.stress_weight, self.x), self.p, approx=False))
            if reserve:
                # Reserve moments r = reserve_map (rho_pos - rho_neg), rho of order 1 (map below).
                self.r_pos = cp.Variable(m, nonneg=True, name="reserve_pos")
                self.r_neg = cp.Variable(m, nonneg=True, name="reserve_neg")
                self.reserve_weight = cp.Parameter(nonneg=True, name="reserve_weight")
                objective = objective + cp.sum(
                    cp.power(self.reserve_weight * self.r_pos, self.p, approx=False)
                    + cp.power(self.reserve_weight * self.r_neg, self.p, approx=False)
                )
                # reserve_map = reserve_scale * diag(allowed rows): a row's reserve switched off leaves its
                # variables without effect (the cost takes them to 0) and keeps the interior non-empty.
                self.reserve_map = cp.Parameter((m, m), name="reserve_map_n_m")
                lhs = lhs + self.reserve_map @ (self.r_pos - self.r_neg)
            else:
                self.r_pos = self.r_neg = None
        self.equilibrium = lhs == self.tau
        self.problem = cp.Problem(cp.Minimize(objective), [self.equilibrium, *cons])
        if not self.problem.is_dcp(dpp=True):  # a programming error, never user input
            raise RuntimeError("reference static-optimisation problem is not DPP")

    def _solve_once(self):
        tol = self.settings.clarabel_tol
        with warnings.catch_warnings():
            # cvxpy warns on OPTIMAL_INACCURATE; the status is returned and handled as data.
            warnings.simplefilter("ignore", UserWarning)
            try:
                self.problem.solve(
                    solver=SOLVER, tol_gap_abs=tol, tol_gap_rel=tol, tol_feas=tol,
                    max_iter=self.settings.clarabel_max_iter,
                )
            except cp.error.SolverError as exc:
                # solve() retries once with a rescaled objective; it warns if the case stays unsolved
                logger.info("Clarabel failed: %s", exc)
                return "solver_error"
        return self.problem.status

    def solve(self, moment_arms_m, tau_n_m, *, x_max=None, reserve_guess_n_m=None,
              reserve_rows=None) -> ReferenceResult:
        """Solve one case; lambda is returned for the objective sum (F/PCSA)^p (+ reserve cost), unscaled.

        ``reserve_guess_n_m`` (m,): expected reserve moments (e.g. the minimal-L1 reserve) to scale the
        reserve variables and the objective; without it the muscle-only estimate is used.
        ``reserve_rows`` (m,) bool: the rows that may carry a reserve (default: all).
        """
        t0 = time.perf_counter()
        A = np.asarray(moment_arms_m, dtype=np.float64)
        tau = np.asarray(tau_n_m, dtype=np.float64)
        self.arms_scaled.value = A * self.max_force_n[None, :]
        self.tau.value = tau
        self.x_max.value = np.ones(len(self.max_force_n)) if x_max is None else np.asarray(x_max, dtype=float)
        if self.criterion.kind == "minmax":
            status = self._solve_once()
            iters = self._iterations()
            if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self.x.value is None:
                return ReferenceResult(status, None, None, None, iters, time.perf_counter() - t0)
            return ReferenceResult(status, self.x.value * self.max_force_n, None, None, iters,
                                   time.perf_counter() - t0, float(self.t.value))
        p = self.p
        w = objective_scale_estimate(A, tau, self.pcsa_mm2, self.max_force_n, p)
        self._r_scale = 1.0
        if self.reserve:
            guess = np.zeros(len(tau)) if reserve_guess_n_m is None else np.abs(reserve_guess_n_m)
            self._r_scale = max(float(guess.max()), 1.0)
            reserve_cost = float(np.sum((guess / self.settings.reserve_optimal_moment_n_m) ** p))
            w = 1.0 / (1.0 / w + reserve_cost)
            allowed = np.ones(len(tau), dtype=bool) if reserve_rows is None else np.asarray(reserve_rows, dtype=bool)
            self.reserve_map.value = self._r_scale * np.diag(allowed.astype(np.float64))
        iters = 0
        for attempt in range(2):
            self._set_weight(w)
            status = self._solve_once()
            iters += self._iterations()
            if status == cp.OPTIMAL or status in _INFEASIBLE or self.x.value is None:
                break
            # Inaccurate: rescale to the objective just found and solve once more.
            found = self._unscaled_objective()
            if attempt == 0 and np.isfinite(found) and found > 1e-300:
                w = 1.0 / found
            else:
                break
        elapsed = time.perf_counter() - t0
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self.x.value is None:
            if status not in _INFEASIBLE:
                logger.warning("Clarabel did not solve the case (status %s)", status)
            return ReferenceResult(status, None, None, None, iters, elapsed)
        force = np.clip(self.x.value, 0.0, None) * self.max_force_n
        reserve = None
        if self.reserve:
            reserve = self.reserve_map.value @ (self.r_pos.value - self.r_neg.value)
        # cvxpy's dual of (lhs == tau) is -lambda in  L = f - lambda^T (A F - tau); undo the scale w.
        lam = -np.asarray(self.equilibrium.dual_value, dtype=np.float64) / w
        return ReferenceResult(status, force, reserve, lam, iters, elapsed)

    def _set_weight(self, w: float) -> None:
        p = self.p
        self.stress_weight.value = w ** (1.0 / p) * self.max_force_n / self.pcsa_mm2
        if self.reserve:
            self.reserve_weight.value = w ** (1.0 / p) * self._r_scale / self.settings.reserve_optimal_moment_n_m

    def _unscaled_objective(self) -> float:
        f = np.clip(self.x.value, 0.0, None) * self.max_force_n
        total = float(np.sum((f / self.pcsa_mm2) ** self.p))
        if self.reserve and self.r_pos.value is not None:
            r = np.abs(self.reserve_map.value @ (self.r_pos.value - self.r_neg.value))
            total += float(np.sum((r / self.settings.reserve_optimal_moment_n_m) ** self.p))
        return total

    def _iterations(self) -> int:
        stats = self.problem.solver_stats
        return int(stats.num_iters) if stats is not None and stats.num_iters is not None else 0
