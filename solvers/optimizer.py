"""``StaticOptimizer``: one interface over the fast dual-Newton path and the cvxpy + Clarabel reference path.

Built once per patient model (PCSA, Fmax, number of rows, criterion); ``solve`` / ``solve_batch`` take the
moment-arm matrix A (rows: joint axes, m; columns: fascicles, N per N m... i.e. moment arms in m) and the
required moments tau (N m) of each load case. Every returned optimum is verified by its KKT residuals;
a fast-path solution that fails verification is re-solved on the reference path (``method="auto"``).
Infeasible load cases are certified (Farkas vector), analysed row by row (minimal reserve LP) and either
raise :class:`~solvers.errors.MuscleForceInfeasibleError`, come back with status ``"infeasible"``, or are
solved with heavily penalised reserve actuators (``reserve=True``, status ``"infeasible_reserve"``).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from lumbarload.solvers.criteria import Criterion
from lumbarload.solvers.dual_newton import solve_dual_newton
from lumbarload.solvers.errors import MuscleForceInfeasibleError, SolverInputError
from lumbarload.solvers.feasibility import analyse_feasibility, describe_rows, make_certificate
from lumbarload.solvers.kkt import kkt_residuals_batch
from lumbarload.solvers.reference import ReferenceProblem
from lumbarload.solvers.types import (
    STATUS_FAILED,
    STATUS_INFEASIBLE,
    STATUS_INFEASIBLE_RESERVE,
    STATUS_OPTIMAL,
    STATUS_OPTIMAL_INACCURATE,
    KKTResiduals,
    MuscleForceSolution,
    SolverSettings,
)

logger = logging.getLogger(__name__)

Method = Literal["auto", "fast", "reference"]
OnInfeasible = Literal["raise", "return"]
_METHODS = ("auto", "fast", "reference")


class StaticOptimizer:
    """Static optimisation of muscle forces for one model.

    Parameters
    ----------
    pcsa_mm2 : (n,) physiological cross-sectional areas, mm2 (> 0).
    max_force_n : (n,) maximal forces, N (> 0), usually sigma_max * PCSA with sigma_max in N/mm2.
    n_rows : number of moment-arm rows m (joint axes).
    criterion : :class:`Criterion` (default cubic stress sum, Lerchl 2022).
    row_names : m names like ``"L4_L5/flexion"`` used in messages (default ``"row0"`` ...).
    settings : :class:`SolverSettings`.
    """

    def __init__(
        self,
        pcsa_mm2: NDArray[np.float64],
        max_force_n: NDArray[np.float64],
        *,
        n_rows: int,
        criterion: Criterion | None = None,
        row_names: Sequence[str] | None = None,
        settings: SolverSettings | None = None,
    ) -> None:
        self.criterion = Criterion.cubic() if criterion is None else criterion
        self.settings = SolverSettings() if settings is None else settings
        pcsa = np.array(pcsa_mm2, dtype=np.float64).reshape(-1)
        fmax = np.array(max_force_n, dtype=np.float64).reshape(-1)
        if pcsa.size == 0 or pcsa.shape != fmax.shape:
            raise SolverInputError(
                f"pcsa_mm2 and max_force_n must be non-empty and of equal length, got {pcsa.shape} and {fmax.shape}"
            )
        if not (np.all(np.isfinite(pcsa)) and np.all(pcsa > 0)):
            raise SolverInputError("pcsa_mm2 must be finite and > 0 for every fascicle")
        if not (np.all(np.isfinite(fmax)) and np.all(fmax > 0)):
            raise SolverInputError("max_force_n must be finite and > 0 for every fascicle")
        if int(n_rows) < 1:
            raise SolverInputError(f"n_rows must be >= 1, got {n_rows}")
        self.n_rows = int(n_rows)
        self.n_fascicles = pcsa.size
        names = tuple(f"row{j}" for j in range(self.n_rows)) if row_names is None else tuple(map(str, row_names))
        if len(names) != self.n_rows:
            raise SolverInputError(f"row_names has {len(names)} names for {self.n_rows} rows")
        pcsa.setflags(write=False)
        fmax.setflags(write=False)
        self.pcsa_mm2 = pcsa
        self.max_force_n = fmax
        self.row_names = names
        self.p = self.criterion.exponent
        # Objective weights of sum c_i F_i^p, and the (lazily compiled) reference problems.
        self._c = pcsa ** (-self.p)
        self._reference = ReferenceProblem(pcsa, fmax, self.n_rows, self.criterion, self.settings)
        self._reference_reserve: ReferenceProblem | None = None
        self._tiebreak: ReferenceProblem | None = None

    # ------------------------------------------------------------------ public API
    @property
    def reference_problem(self):
        """The cvxpy ``Problem`` of the reference path (DPP; Parameters set per load case)."""
        return self._reference.problem

    def solve(
        self,
        moment_arms_m: NDArray[np.float64],
        required_moment_n_m: NDArray[np.float64],
        *,
        method: Method = "auto",
        reserve: bool = False,
        on_infeasible: OnInfeasible = "raise",
    ) -> MuscleForceSolution:
        """Muscle forces for one load case: A (m, n) in m, tau (m,) in N m.

        Raises :class:`MuscleForceInfeasibleError` when the moments cannot be balanced, ``reserve`` is
        False and ``on_infeasible == "raise"``.
        """
        A = np.asarray(moment_arms_m, dtype=np.float64)
        tau = np.asarray(required_moment_n_m, dtype=np.float64)
        if A.ndim != 2 or tau.ndim != 1:
            raise SolverInputError(f"solve expects A (m, n) and tau (m,), got {A.shape} and {tau.shape}")
        return self.solve_batch(A[None], tau[None], method=method, reserve=reserve, on_infeasible=on_infeasible)[0]

    def solve_batch(
        self,
        moment_arms_m: NDArray[np.float64],
        required_moment_n_m: NDArray[np.float64],
        *,
        method: Method = "auto",
        reserve: bool = False,
        on_infeasible: OnInfeasible = "return",
    ) -> list[MuscleForceSolution]:
        """Muscle forces for B load cases: A (B, m, n) in m, tau (B, m) in N m; one vectorised fast solve.

        Infeasible cases come back with status ``"infeasible"`` (``on_infeasible="return"``, the default
        here so one bad case does not discard the batch) or raise for the first one (``"raise"``).
        ``reserve=True``: cases the muscles cannot balance are solved with reserve moments r (cost
        (r / R_opt)^p, ``settings.reserve_optimal_moment_n_m``), status ``"infeasible_reserve"``; feasible
        cases keep the muscle-only optimum with ``reserve_n_m`` all zero.
        """
        A, tau = self._check_inputs(moment_arms_m, required_moment_n_m)
        if method not in _METHODS:
            raise SolverInputError(f"method must be one of {_METHODS}, got {method!r}")
        if on_infeasible not in ("raise", "return"):
            raise SolverInputError(f"on_infeasible must be 'raise' or 'return', got {on_infeasible!r}")
        if not self.criterion.is_power and method == "fast":
            raise SolverInputError("the min-max criterion has no fast path; use method='reference' or 'auto'")
        B = A.shape[0]
        results: list[MuscleForceSolution | None] = [None] * B
        if self.criterion.is_power and method in ("auto", "fast"):
            self._fast_batch(A, tau, results, method, reserve)
        for b in range(B):
            if results[b] is None:
                results[b] = self._reference_case(A[b], tau[b], reserve)
        if reserve:
            # Reserves are engaged only where the muscles cannot balance tau; elsewhere they are zero.
            results = [r if r.reserve_n_m is not None else dataclasses.replace(r, reserve_n_m=np.zeros(self.n_rows))
                       for r in results]
        if on_infeasible == "raise":
            for b, sol in enumerate(results):
                if sol.status == STATUS_INFEASIBLE:
                    prefix = "" if B == 1 else f"load case {b}: "
                    raise MuscleForceInfeasibleError(prefix + sol.message, sol)
        return results  # type: ignore[return-value]

    # ------------------------------------------------------------------ internals
    def _check_inputs(self, moment_arms_m, required_moment_n_m):
        A = np.asarray(moment_arms_m, dtype=np.float64)
        tau = np.asarray(required_moment_n_m, dtype=np.float64)
        m, n = self.n_rows, self.n_fascicles
        if A.ndim != 3 or A.shape[1:] != (m, n):
            raise SolverInputError(f"moment_arms_m must have shape (B, {m}, {n}), got {A.shape}")
        if tau.shape != (A.shape[0], m):
            raise SolverInputError(f"required_moment_n_m must have shape ({A.shape[0]}, {m}), got {tau.shape}")
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(tau))):
            raise SolverInputError("moment_arms_m and required_moment_n_m must be finite (NaN or inf found)")
        return A, tau

    def _fast_batch(self, A, tau, results, method, reserve) -> None:
        s = self.settings
        B = A.shape[0]
        t0 = time.perf_counter()
        raw = solve_dual_newton(A, tau, self._c, self.max_force_n, self.p,
                                tol_rel=s.fast_tol_rel, max_iter=s.fast_max_iter)
        kkt = kkt_residuals_batch(A, tau, raw.force_n, raw.multipliers, self._c, self.max_force_n, self.p)
        per_case = (time.perf_counter() - t0) / B
        verified = raw.converged & (kkt.max(axis=1) <= s.kkt_tol)
        for b in np.flatnonzero(verified):
            results[b] = self._solution(
                raw.force_n[b], STATUS_OPTIMAL, "fast", A[b], tau[b], kkt[b], per_case,
                int(raw.iterations[b]), raw.multipliers[b],
            )
        for b in np.flatnonzero(raw.farkas):
            cert = make_certificate(A[b], tau[b], self.max_force_n, raw.farkas_y[b])
            results[b] = self._infeasible_case(A[b], tau[b], reserve, "fast", per_case, int(raw.iterations[b]), cert)
        for b in np.flatnonzero(~verified & ~raw.farkas):
            logger.info("fast path unverified for case %d (residual %.3g N m, KKT %.3g)", b,
                        raw.residual_n_m[b], kkt[b].max())
            if method == "fast":
                status = STATUS_OPTIMAL_INACCURATE if raw.converged[b] else STATUS_FAILED
                results[b] = self._solution(
                    raw.force_n[b], status, "fast", A[b], tau[b], kkt[b], per_case,
                    int(raw.iterations[b]), raw.multipliers[b],
                    message="fast path did not verify; use method='auto' to fall back to the reference path",
                )

    def _reference_case(self, A, tau, reserve) -> MuscleForceSolution:
        t0 = time.perf_counter()
        res = self._reference.solve(A, tau)
        if res.force_n is None:
            # Infeasible (or failed): the LP decides and certifies.
            return self._infeasible_case(A, tau, reserve, "reference", time.perf_counter() - t0, res.iterations,
                                         None, solver_status=res.status)
        if self.criterion.kind == "minmax":
            return self._minmax_tiebreak(A, tau, res, t0)
        kkt = kkt_residuals_batch(A[None], tau[None], res.force_n[None], res.multipliers[None], self._c,
                                  self.max_force_n, self.p)[0]
        status = STATUS_OPTIMAL if kkt.max() <= self.settings.reference_kkt_tol else STATUS_OPTIMAL_INACCURATE
        if kkt[2] * max(1.0, np.abs(tau).max()) > self.settings.feasibility_tol_n_m * 1e3:
            # Clarabel returned forces that do not balance the moments: check feasibility exactly.
            report = analyse_feasibility(A, tau, self.max_force_n, self.row_names,
                                         tol_n_m=self.settings.feasibility_tol_n_m)
            if report.total_shortfall_n_m > self.settings.feasibility_tol_n_m:
                return self._infeasible_case(A, tau, reserve, "reference", time.perf_counter() - t0,
                                             res.iterations, report.certificate, report=report)
        return self._solution(res.force_n, status, "reference", A, tau, kkt, time.perf_counter() - t0,
                              res.iterations, res.multipliers)

    def _minmax_tiebreak(self, A, tau, res, t0) -> MuscleForceSolution:
        """Among forces with max activation <= t* (1 + slack), minimise the cubic stress sum.

        The tie-break is an ordinary cubic problem with tighter bounds: fast path, reference fallback.
        """
        t_star = res.max_activation
        s = self.settings
        cap = min(1.0, t_star * (1.0 + s.minmax_slack_rel) + 1e-12)
        upper = cap * self.max_force_n
        c3 = self.pcsa_mm2 ** -3.0
        raw = solve_dual_newton(A[None], tau[None], c3, upper, 3.0, tol_rel=s.fast_tol_rel, max_iter=s.fast_max_iter)
        kkt = kkt_residuals_batch(A[None], tau[None], raw.force_n, raw.multipliers, c3, upper, 3.0)[0]
        iters = res.iterations + int(raw.iterations[0])
        if raw.converged[0] and kkt.max() <= s.kkt_tol:
            return self._solution(raw.force_n[0], STATUS_OPTIMAL, "reference", A, tau, kkt,
                                  time.perf_counter() - t0, iters, raw.multipliers[0], objective_override=t_star)
        if self._tiebreak is None:
            self._tiebreak = ReferenceProblem(self.pcsa_mm2, self.max_force_n, self.n_rows, Criterion.cubic(), s)
        tb = self._tiebreak.solve(A, tau, x_max=np.full(self.n_fascicles, cap))
        iters += tb.iterations
        if tb.force_n is None:
            return self._solution(res.force_n, STATUS_OPTIMAL_INACCURATE, "reference", A, tau, None,
                                  time.perf_counter() - t0, iters, None, objective_override=t_star,
                                  message="min-max optimum without the cubic tie-break (tie-break failed)")
        kkt = kkt_residuals_batch(A[None], tau[None], tb.force_n[None], tb.multipliers[None], c3, upper, 3.0)[0]
        status = STATUS_OPTIMAL if kkt.max() <= s.reference_kkt_tol else STATUS_OPTIMAL_INACCURATE
        return self._solution(tb.force_n, status, "reference", A, tau, kkt, time.perf_counter() - t0, iters,
                              tb.multipliers, objective_override=t_star)

    def _infeasible_case(self, A, tau, reserve, method, elapsed, iters, certificate, *, solver_status="",
                         report=None) -> MuscleForceSolution:
        t0 = time.perf_counter()
        s = self.settings
        if report is None:
            report = analyse_feasibility(A, tau, self.max_force_n, self.row_names, tol_n_m=s.feasibility_tol_n_m)
        if report.total_shortfall_n_m <= s.feasibility_tol_n_m:
            # The LP finds the moments reachable after all: a numerical failure upstream, not infeasibility.
            logger.warning("case reported infeasible by %s (%s) but the LP reaches tau; marking failed",
                           method, solver_status)
            return self._solution(report.force_n, STATUS_FAILED, method, A, tau, None, elapsed, iters, None,
                                  message=f"solver failed ({solver_status or 'no convergence'}) on a feasible case")
        # Prefer the LP certificate: with max|y| = 1 its margin is the minimal total reserve moment.
        if report.certificate is not None or certificate is None or certificate.margin_n_m <= 0:
            certificate = report.certificate
        rows = report.rows
        message = (describe_rows(rows) + "; fix: check the load case (hand load, posture) and the model "
                   "(PCSA, sigma_max, moment arms), or solve with reserve=True to add reserve actuators")
        if not reserve:
            return self._no_forces(tau, method, report, certificate, elapsed + time.perf_counter() - t0, iters, message)
        sol = self._solve_with_reserve(A, tau, report.reserve_n_m)
        if sol.status == STATUS_FAILED or not np.all(np.isfinite(sol.force_n)):
            # the reserve-actuator solve itself failed: the case stays infeasible, without forces
            logger.warning("reserve-actuator solve failed on an infeasible case; reporting it infeasible")
            return self._no_forces(
                tau, method, report, certificate, elapsed + time.perf_counter() - t0, iters + sol.iterations,
                describe_rows(rows) + "; the reserve-actuator solve failed too, so no forces are reported",
            )
        return MuscleForceSolution(
            force_n=sol.force_n, activation=sol.activation, status=STATUS_INFEASIBLE_RESERVE,
            method_used=sol.method_used, criterion=self.criterion.label, objective=sol.objective,
            max_activation=sol.max_activation,
            # what the muscles leave unbalanced (= the reserve), not the reserve solve's own residual
            equilibrium_residual_n_m=float(np.abs(A @ sol.force_n - tau).max()),
            kkt=sol.kkt, solve_time_s=elapsed + time.perf_counter() - t0, iterations=iters + sol.iterations,
            multipliers=sol.multipliers, reserve_n_m=sol.reserve_n_m, infeasible_rows=rows,
            certificate=certificate, row_names=self.row_names,
            message=describe_rows(rows) + "; balanced with reserve actuators",
        )

    def _no_forces(self, tau, method, report, certificate, solve_time_s, iterations, why) -> MuscleForceSolution:
        """An infeasible case reported without forces; its residual is the LP's minimal reserve (N m)."""
        return MuscleForceSolution(
            force_n=np.full(self.n_fascicles, np.nan), activation=np.full(self.n_fascicles, np.nan),
            status=STATUS_INFEASIBLE, method_used=method, criterion=self.criterion.label,
            objective=float("nan"), max_activation=float("nan"),
            equilibrium_residual_n_m=float(np.abs(report.reserve_n_m).max()) if len(tau) else float("nan"),
            kkt=None, solve_time_s=solve_time_s, iterations=iterations,
            infeasible_rows=report.rows, certificate=certificate, row_names=self.row_names, message=why,
        )

    def _solve_with_reserve(self, A, tau, reserve_guess) -> MuscleForceSolution:
        """Muscles plus reserve moments r_j (cost (r_j / R_opt)^p) so that A F + r = tau is always reachable.

        ``reserve_guess`` (m,): the minimal-L1 reserve of the LP (``analyse_feasibility``). Reserves are then
        allowed only at its rows (where the muscles cannot balance): with a reserve on every row the cubic
        reserve cost makes it cheaper to spread them (an opposite reserve at the joint next door, small
        lateral reserves), i.e. actuators doing work where the muscles could balance, and an ill-conditioned
        optimum that turns millimetre left/right asymmetries of a CT-built model into lateral shears of ~90 N.
        The LP's forces prove the restricted problem feasible. Without a guess, or if that solve fails, every
        row gets a reserve.
        """
        s = self.settings
        m, n = A.shape
        p = self.p if self.criterion.is_power else 3.0
        c_res = np.full(2 * m, s.reserve_optimal_moment_n_m ** (-p))
        A_aug = np.hstack([A, np.eye(m), -np.eye(m)])
        c_aug = np.concatenate([self.pcsa_mm2 ** (-p), c_res])
        u_aug = np.concatenate([self.max_force_n, np.full(2 * m, np.inf)])
        # The heavy penalty makes the dual nearly an LP dual (multipliers ~1e6, many muscles saturated), where
        # a cold-started Newton stalls on the kinks: Clarabel first, then a warm-started Newton polish.
        t0 = time.perf_counter()
        if self._reference_reserve is None:
            crit = self.criterion if self.criterion.is_power else Criterion.cubic()
            self._reference_reserve = ReferenceProblem(self.pcsa_mm2, self.max_force_n, self.n_rows, crit,
                                                       self.settings, reserve=True)
        iters = 0
        needed = None
        if reserve_guess is not None:
            needed = np.abs(np.asarray(reserve_guess, dtype=np.float64)) > s.feasibility_tol_n_m
            if not needed.any() or needed.all():
                needed = None
        if needed is not None:
            res = self._reference_reserve.solve(A, tau, reserve_guess_n_m=reserve_guess, reserve_rows=needed)
            iters += res.iterations
            if res.force_n is not None:
                u_rows = np.where(needed, np.inf, 0.0)
                sol, iters = self._polish_reserve(
                    A, tau, A_aug, c_aug, np.concatenate([self.max_force_n, u_rows, u_rows]), p, res,
                    s.reserve_max_iter, "reserves only at the rows the muscles cannot balance", iters, t0,
                )
                if sol is not None:
                    return sol
            logger.warning("reserve solve restricted to the LP's rows failed; reserves on every row")
        res = self._reference_reserve.solve(A, tau, reserve_guess_n_m=reserve_guess)
        iters += res.iterations
        if res.force_n is None:
            return self._solution(np.full(n, np.nan), STATUS_FAILED, "reference", A, tau, None,
                                  time.perf_counter() - t0, iters, None, reserve=np.full(m, np.nan))
        sol, iters = self._polish_reserve(
            A, tau, A_aug, c_aug, u_aug, p, res, s.fast_max_iter, "Clarabel solution polished by dual Newton", iters, t0
        )
        if sol is not None:
            return sol
        x = np.concatenate([res.force_n, np.maximum(res.reserve_n_m, 0), np.maximum(-res.reserve_n_m, 0)])
        kkt = kkt_residuals_batch(A_aug[None], tau[None], x[None], res.multipliers[None], c_aug, u_aug, p)[0]
        status = STATUS_OPTIMAL if kkt.max() <= s.reference_kkt_tol else STATUS_OPTIMAL_INACCURATE
        return self._solution(res.force_n, status, "reference", A, tau - res.reserve_n_m, kkt,
                              time.perf_counter() - t0, iters, res.multipliers, reserve=res.reserve_n_m)

    def _polish_reserve(
        self, A, tau, A_aug, c_aug, u_aug, p, res, max_iter: int, message: str, iters: int, t0: float
    ) -> tuple[MuscleForceSolution | None, int]:
        """Newton on the reserve problem's dual (A_aug = [A, I, -I], weights c_aug, bounds u_aug) warm-started at
        Clarabel's multipliers ``res``.

        It converges where a cold start stalls and fixes muscle forces that the interior point leaves
        undetermined (their cost is ~1e-10 of the reserve cost, below its relative gap tolerance). Returns the
        KKT-verified solution (or None) and ``iters`` plus the Newton iterations.
        """
        s = self.settings
        m, n = A.shape
        raw = solve_dual_newton(A_aug[None], tau[None], c_aug, u_aug, p, tol_rel=s.fast_tol_rel, max_iter=max_iter,
                                lambda0=res.multipliers[None])
        kkt = kkt_residuals_batch(A_aug[None], tau[None], raw.force_n, raw.multipliers, c_aug, u_aug, p)[0]
        iters += int(raw.iterations[0])
        if not (raw.converged[0] and kkt.max() <= s.kkt_tol):
            return None, iters
        x = raw.force_n[0]
        r = x[n:n + m] - x[n + m:]
        sol = self._solution(x[:n], STATUS_OPTIMAL, "reference", A, tau - r, kkt, time.perf_counter() - t0,
                             iters, raw.multipliers[0], reserve=r, message=message)
        return sol, iters

    def _solution(self, force, status, method, A, tau, kkt, elapsed, iters, multipliers, *, reserve=None,
                  message="", objective_override=None) -> MuscleForceSolution:
        """Assemble a solution; ``tau`` is what the muscles must balance (the required moment minus reserves)."""
        force = np.asarray(force, dtype=np.float64)
        activation = force / self.max_force_n
        if objective_override is not None:
            obj = float(objective_override)
        elif self.criterion.is_power:
            obj = float(np.sum((np.maximum(force, 0.0) / self.pcsa_mm2) ** self.p))
        else:
            obj = float(np.max(activation))
        kkt_obj = None if kkt is None else KKTResiduals(*(float(v) for v in kkt))
        return MuscleForceSolution(
            force_n=force, activation=activation, status=status, method_used=method,
            criterion=self.criterion.label, objective=obj, max_activation=float(np.max(activation)),
            equilibrium_residual_n_m=float(np.abs(A @ force - tau).max()), kkt=kkt_obj, solve_time_s=elapsed,
            iterations=iters, multipliers=multipliers, reserve_n_m=reserve, row_names=self.row_names,
            message=message,
        )
