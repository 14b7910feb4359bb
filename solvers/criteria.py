"""Optimisation criteria of static optimisation: sum_i (F_i / PCSA_i)^p, or min-max activation."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from lumbarload.solvers.errors import SolverInputError

#: Lerchl et al. 2022 (after Crowninshield & Brand 1981): the cubic muscle-stress criterion.
CUBIC_EXPONENT = 3.0


@dataclass(frozen=True)
class Criterion:
    """A static-optimisation criterion.

    ``kind="power"``: minimise sum_i (F_i / PCSA_i)^exponent, exponent > 1 (F in N, PCSA in mm2, so the
    terms are stresses in MPa raised to the exponent). ``kind="minmax"``: minimise the largest activation
    F_i / Fmax_i (an LP in epigraph form, solved by cvxpy); its optimum is not unique, so among the minimisers
    the cubic stress sum is minimised (lexicographic tie-break, Rasmussen et al. 2001 style).
    """

    kind: Literal["power", "minmax"] = "power"
    exponent: float = CUBIC_EXPONENT

    def __post_init__(self) -> None:
        if self.kind not in ("power", "minmax"):
            raise SolverInputError(f"Criterion kind must be 'power' or 'minmax', got {self.kind!r}")
        if self.kind == "power" and not (math.isfinite(self.exponent) and self.exponent > 1.0):
            raise SolverInputError(
                f"Criterion exponent must be finite and > 1 (strictly convex), got {self.exponent!r}"
            )

    @classmethod
    def cubic(cls) -> Criterion:
        """Sum of cubed muscle stresses (the default, Lerchl 2022)."""
        return cls("power", CUBIC_EXPONENT)

    @classmethod
    def squares(cls) -> Criterion:
        """Sum of squared muscle stresses."""
        return cls("power", 2.0)

    @classmethod
    def power(cls, p: float) -> Criterion:
        """Sum of muscle stresses to the power ``p`` (> 1)."""
        return cls("power", float(p))

    @classmethod
    def minmax(cls) -> Criterion:
        """Minimise the maximal activation F_i / Fmax_i (ties broken by the cubic stress sum)."""
        return cls("minmax", CUBIC_EXPONENT)

    @property
    def is_power(self) -> bool:
        """True for the smooth sum-of-powers criteria that the fast dual Newton path solves."""
        return self.kind == "power"

    @property
    def label(self) -> str:
        """Short name for tables: ``"stress^3"``, ``"stress^2"``, ``"minmax"``."""
        return "minmax" if self.kind == "minmax" else f"stress^{self.exponent:g}"
