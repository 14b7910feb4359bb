"""Errors of the muscle-force solvers.

``solvers`` is a leaf package (plain numpy in, plain numpy out) and imports nothing from the rest of
lumbarload, so its input errors subclass ``ValueError`` directly (``landmarks.errors.BadInputError`` is a
``ValueError`` too, so callers that catch ``ValueError`` see both).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lumbarload.solvers.types import MuscleForceSolution


class SolverInputError(ValueError):
    """Arrays of the wrong shape, non-finite values, negative PCSA or bounds: a caller bug, not a solver failure."""


class MuscleForceInfeasibleError(RuntimeError):
    """The required moments cannot be produced by muscle forces within their bounds.

    The message names every row (joint and axis) that cannot be balanced, the required moment, the range
    the muscles reach on that row alone, and the minimal reserve moment needed. ``solution`` holds the
    infeasible :class:`~solvers.types.MuscleForceSolution` (with ``certificate`` and ``infeasible_rows``).
    """

    def __init__(self, message: str, solution: MuscleForceSolution | None = None) -> None:
        super().__init__(message)
        self.solution = solution
