"""Seeded synthetic static-optimisation instances for tests and benchmarks (not used by the pipeline).

Realistic in size and scale: n fascicles crossing a contiguous run of the six lumbar joints
(T12/L1 ... L5/S1), moment arms 0-8 cm with mixed signs about flexion-extension, lateral bending and
(optionally) axial rotation, PCSA 50-1500 mm2, Fmax = sigma_max * PCSA (sigma_max 1.0 MPa = 1 N/mm2),
required moments up to about 100 N m, and a batch of load cases whose postures change the moment arms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

JOINTS: tuple[str, ...] = ("T12_L1", "L1_L2", "L2_L3", "L3_L4", "L4_L5", "L5_S1")
AXES: tuple[str, ...] = ("flexion", "lateral_bending", "axial_rotation")
MAX_MOMENT_ARM_M = 0.08
PCSA_RANGE_MM2 = (50.0, 1500.0)
SIGMA_MAX_N_PER_MM2 = 1.0
MAX_REQUIRED_MOMENT_N_M = 100.0


@dataclass(frozen=True, eq=False)
class SyntheticBatch:
    """A batch of load cases on one synthetic model; ``forces_used_n`` (B, n) produced the moments."""

    moment_arms_m: NDArray[np.float64]
    required_moment_n_m: NDArray[np.float64]
    pcsa_mm2: NDArray[np.float64]
    max_force_n: NDArray[np.float64]
    row_names: tuple[str, ...]
    forces_used_n: NDArray[np.float64]


def row_names(n_axes: int) -> tuple[str, ...]:
    """``"L4_L5/flexion"``-style names for 6 joints x ``n_axes`` axes (rows ordered joint-major)."""
    return tuple(f"{j}/{a}" for j in JOINTS for a in AXES[:n_axes])


def random_batch(
    rng: np.random.Generator,
    *,
    n_fascicles: int = 210,
    n_axes: int = 2,
    n_cases: int = 20,
    sigma_max_n_per_mm2: float = SIGMA_MAX_N_PER_MM2,
    max_load_fraction: float = 0.35,
    max_moment_n_m: float = MAX_REQUIRED_MOMENT_N_M,
) -> SyntheticBatch:
    """A feasible batch: tau_b = A_b F_b with F_b inside the box, scaled so max|tau| <= ``max_moment_n_m``.

    Posture b (flexion angle uniform in [-1, 1] of a range) shifts every moment arm linearly by up to
    +-2 cm; arms stay within +-8 cm.
    """
    n_joints = len(JOINTS)
    m = n_joints * n_axes
    n = n_fascicles
    pcsa = rng.uniform(*PCSA_RANGE_MM2, size=n)
    fmax = sigma_max_n_per_mm2 * pcsa
    # Each fascicle spans a contiguous run of joints.
    first = rng.integers(0, n_joints, size=n)
    span = rng.integers(1, n_joints + 1, size=n)
    crosses = np.zeros((n_joints, n), dtype=bool)
    for i in range(n):
        crosses[first[i] : min(n_joints, first[i] + span[i]), i] = True
    mask = np.repeat(crosses, n_axes, axis=0)
    base = rng.uniform(0.005, MAX_MOMENT_ARM_M, size=(m, n)) * rng.choice([-1.0, 1.0], size=(m, n))
    slope = rng.uniform(-0.02, 0.02, size=(m, n))
    posture = rng.uniform(-1.0, 1.0, size=n_cases)
    arms = np.clip(base[None] + posture[:, None, None] * slope[None], -MAX_MOMENT_ARM_M, MAX_MOMENT_ARM_M)
    arms = arms * mask[None]
    used = fmax[None] * rng.uniform(0.0, max_load_fraction, size=(n_cases, n)) ** 2
    tau = np.einsum("bmn,bn->bm", arms, used)
    scale = np.minimum(1.0, max_moment_n_m / np.abs(tau).max(axis=1))
    used = used * scale[:, None]
    tau = tau * scale[:, None]
    return SyntheticBatch(arms, tau, pcsa, fmax, row_names(n_axes), used)


def single_joint(pcsa_mm2, moment_arms_m, required_moment_n_m, sigma_max_n_per_mm2=SIGMA_MAX_N_PER_MM2):
    """One row: (A (1, n), tau (1,), pcsa, Fmax) for closed-form checks."""
    pcsa = np.asarray(pcsa_mm2, dtype=np.float64)
    a = np.asarray(moment_arms_m, dtype=np.float64)[None, :]
    return a, np.array([float(required_moment_n_m)]), pcsa, sigma_max_n_per_mm2 * pcsa
