"""Frozen per-load-case results of one patient, as the writers in ``pipeline.outputs`` consume them.

Frames and signs: every vector of a joint is expressed in that joint's disc frame (DESIGN 4.5): x anterior,
y left, z along the disc normal (bisector of the adjacent endplate normals, superior). SI units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from musclemodel.types import LoadCase


def _vec3(a) -> NDArray[np.float64]:
    arr = np.array(a, dtype=np.float64, copy=True).reshape(3)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class JointLoad:
    """Loads of one intervertebral joint in one load case (disc frame, SI).

    ``net_moment_n_m``: moment about the joint centre of gravity and external loads acting on the chain
    above (+y = flexing forward, +x = bending to the right, +z = twisting to the left).
    ``muscle_moment_n_m`` / ``ligament_moment_n_m`` / ``disc_moment_n_m``: moments those tissues exert on the
    upper body about the joint centre; in equilibrium they sum to ``-net_moment_n_m``.
    ``compression_n`` > 0 compressive; ``ap_shear_n`` > 0 the upper vertebra pushed anteriorly;
    ``lateral_shear_n`` > 0 the upper vertebra pushed to the left.
    """

    level: str
    compression_n: float
    ap_shear_n: float
    lateral_shear_n: float
    net_moment_n_m: NDArray[np.float64]
    muscle_moment_n_m: NDArray[np.float64]
    ligament_moment_n_m: NDArray[np.float64]
    disc_moment_n_m: NDArray[np.float64]
    muscle_force_sum_n: float = 0.0
    ligament_force_sum_n: float = 0.0

    def __post_init__(self) -> None:
        for name in ("net_moment_n_m", "muscle_moment_n_m", "ligament_moment_n_m", "disc_moment_n_m"):
            object.__setattr__(self, name, _vec3(getattr(self, name)))

    def share(self, tissue: str) -> float:
        """Share of the required moment carried by ``tissue`` (``muscle``, ``ligament``, ``disc``).

        ``share = (M_tissue . M_req) / |M_req|^2`` with ``M_req = -net_moment``; the three shares sum to one
        in equilibrium. NaN when the required moment is below 1e-9 N m.
        """
        req = -self.net_moment_n_m
        norm2 = float(req @ req)
        if norm2 < 1e-18:
            return float("nan")
        m = getattr(self, f"{tissue}_moment_n_m")
        return float(m @ req) / norm2


@dataclass(frozen=True)
class MuscleResult:
    """Force of one fascicle in one load case."""

    name: str
    group: str
    side: str
    force_n: float
    activation: float
    max_force_n: float
    pcsa_mm2: float


@dataclass(frozen=True)
class LigamentResult:
    """Force of one ligament in one load case; ``failure_fraction`` = force / failure force."""

    name: str
    ligament_type: str
    level: str
    length_m: float
    strain: float
    force_n: float
    failure_force_n: float

    @property
    def failure_fraction(self) -> float:
        """Force as a fraction of the failure force (NaN when the failure force is unknown)."""
        return self.force_n / self.failure_force_n if self.failure_force_n > 0 else float("nan")


@dataclass(frozen=True)
class LoadCaseResult:
    """Everything computed for one load case; ``status`` is the solver status or ``failed:<ErrorClass>``."""

    load_case: LoadCase
    status: str
    max_activation: float
    equilibrium_residual_n_m: float
    joints: tuple[JointLoad, ...] = ()
    muscles: tuple[MuscleResult, ...] = ()
    ligaments: tuple[LigamentResult, ...] = ()
    message: str = ""

    @property
    def ok(self) -> bool:
        """True when the case produced joint loads."""
        return bool(self.joints)
