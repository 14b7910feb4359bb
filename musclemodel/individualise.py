"""Patient-specific strength of erector spinae and psoas from the CT muscle masks (beyond Lerchl 2022).

When ``images.structures`` holds TotalSegmentator's ``autochthon_left/right`` and ``iliopsoas_left/right``,
the muscle's cross-section is measured in the plane through a joint centre normal to the joint's superior
axis (``JointFrame.frame.rotation[:, 2]``; default joint L3/L4, or the mean over several joints):
``CSA = (voxels in a slab of thickness h around the plane) * voxel volume / h`` (world RAS mm, exact on
average for any slab orientation). With a CT the fat fraction is the share of slab voxels between -190 and
-30 HU (the fat range of docs/architecture.md, "Segment masses") and the lean CSA is
``CSA * (1 - fat_fraction)``. The PCSA of the multifidus, longissimus and iliocostalis fascicles
(autochthon) and of the psoas fascicles (iliopsoas) of that side is multiplied by ``lean CSA / (reference CSA * (1 - reference fat fraction))``, the reference from
``data/reference_muscle_csa.csv`` (cited there). Bruno et al. 2017 showed that such subject-specific muscle
size changes predicted spinal loads. Every factor is returned in an ``IndividualisationReport`` and
recorded in each fascicle's ``attachment`` text.
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lumbarload.landmarks.errors import BadInputError
from lumbarload.landmarks.frames import world_to_voxel
from lumbarload.landmarks.types import CaseImages, SpineLandmarks

log = logging.getLogger(__name__)

REFERENCE_CSA_PATH = Path(__file__).parent / "data" / "reference_muscle_csa.csv"
#: HU range of fat (docs/architecture.md, "Segment masses").
FAT_HU_RANGE: tuple[float, float] = (-190.0, -30.0)
#: Only mask voxels within this distance (per axis, mm) of the joint centre are considered: a lumbar muscle's
#: cross-section lies well within it, and the rest of a long mask (the whole autochthon) is skipped.
CROP_RADIUS_MM = 100.0
#: Slab thickness as a multiple of the largest voxel spacing (at least 2 voxel layers in any direction).
SLAB_SPACINGS = 2.0
#: Scale factors outside this range are clipped (segmentation errors) and flagged.
SCALE_LIMITS: tuple[float, float] = (0.25, 4.0)
STRUCTURE_SIDES: tuple[str, ...] = ("left", "right")


@dataclass(frozen=True)
class ScaleFactor:
    """PCSA factor of one muscle group and side, with the measurement it came from."""

    group: str
    side: str
    structure: str
    joints: tuple[str, ...]
    csa_mm2: float
    fat_fraction: float
    lean_csa_mm2: float
    reference_csa_mm2: float
    scale: float
    note: str


@dataclass(frozen=True)
class IndividualisationReport:
    """What the individualisation did: ``applied`` False with a ``reason`` when the masks were absent."""

    applied: bool
    factors: tuple[ScaleFactor, ...] = ()
    reason: str = ""


def load_reference_csa(
    path: Path = REFERENCE_CSA_PATH,
) -> dict[tuple[str, str], tuple[float, float, tuple[str, ...]]]:
    """``(structure, joint) -> (csa_mm2, fat_fraction, groups)`` from the reference CSV."""
    with open(path, encoding="utf-8") as fh:
        rows = list(csv.DictReader(line for line in fh if not line.startswith("#")))
    out = {}
    for r in rows:
        try:
            out[(r["structure"], r["joint"])] = (
                float(r["csa_mm2"]),
                float(r["fat_fraction"]),
                tuple(r["groups"].split(";")),
            )
        except (KeyError, ValueError) as err:
            raise BadInputError(str(path), f"bad row {r} ({err})", "fix the reference CSA file") from err
    return out


def cross_section_mm2(
    mask: np.ndarray,
    world_from_voxel: np.ndarray,
    origin_mm: np.ndarray,
    normal: np.ndarray,
    *,
    ct_hu: np.ndarray | None = None,
    slab_mm: float | None = None,
) -> tuple[float, float]:
    """Cross-section (mm2) of a boolean mask in the plane through ``origin_mm`` with unit ``normal`` (RAS),
    within ``CROP_RADIUS_MM`` of ``origin_mm``.

    Returns ``(csa_mm2, fat_fraction)``; the fat fraction is NaN without a CT.
    """
    spacing = np.linalg.norm(world_from_voxel[:3, :3], axis=0)
    h = float(slab_mm) if slab_mm is not None else SLAB_SPACINGS * float(spacing.max())
    # only the block within CROP_RADIUS_MM of the plane's origin can hold the section (speed)
    centre_vox = world_to_voxel(world_from_voxel, origin_mm)
    half = np.ceil(CROP_RADIUS_MM / spacing).astype(int)
    lo = np.clip(np.floor(centre_vox).astype(int) - half, 0, None)
    hi = np.minimum(np.ceil(centre_vox).astype(int) + half + 1, mask.shape)
    if np.any(hi <= lo):
        return 0.0, float("nan")
    block = mask[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    # signed distance to the plane is separable in the voxel indices: d = a_i + b_j + c_k
    lin = world_from_voxel[:3, :3].T @ n  # d per unit step along i, j, k
    d0 = (world_from_voxel[:3, 3] - np.asarray(origin_mm, dtype=np.float64)) @ n
    a = (d0 + lin[0] * np.arange(lo[0], hi[0])).astype(np.float32)
    b = (lin[1] * np.arange(lo[1], hi[1])).astype(np.float32)
    c = (lin[2] * np.arange(lo[2], hi[2])).astype(np.float32)
    dist = a[:, None, None] + b[None, :, None] + c[None, None, :]
    inside_block = block & (np.abs(dist) <= h / 2)
    voxel_mm3 = float(abs(np.linalg.det(world_from_voxel[:3, :3])))
    count = int(inside_block.sum())
    csa = count * voxel_mm3 / h
    if ct_hu is None or count == 0:
        return csa, float("nan")
    idx = np.argwhere(inside_block) + lo
    inside = np.ones(len(idx), dtype=bool)
    sel = idx[inside]
    hu = ct_hu[sel[:, 0], sel[:, 1], sel[:, 2]]
    fat = float(np.mean((hu >= FAT_HU_RANGE[0]) & (hu <= FAT_HU_RANGE[1])))
    return csa, fat


def individualise_pcsa(
    landmarks: SpineLandmarks,
    images: CaseImages,
    *,
    joints: tuple[str, ...] = ("L3_L4",),
    fat_correction: bool = True,
    reference_path: Path = REFERENCE_CSA_PATH,
) -> IndividualisationReport:
    """PCSA scale factors per muscle group and side from the autochthon and iliopsoas masks.

    Returns a report with ``applied=False`` (and the reason) when any of the four masks is absent or empty.
    """
    reference = load_reference_csa(reference_path)
    needed = [f"{s}_{side}" for s in ("autochthon", "iliopsoas") for side in STRUCTURE_SIDES]
    absent = [n for n in needed if n not in images.structures or not images.structures[n].any()]
    if absent:
        return IndividualisationReport(False, (), f"masks absent or empty: {absent}")
    factors = []
    for structure in ("autochthon", "iliopsoas"):
        for side in STRUCTURE_SIDES:
            mask = images.structures[f"{structure}_{side}"]
            csas, fats, refs, ref_lean = [], [], [], []
            groups: tuple[str, ...] = ()
            for jn in joints:
                if (structure, jn) not in reference:
                    raise BadInputError(
                        str(reference_path),
                        f"no reference CSA for {structure} at {jn}",
                        f"add a row or use joints among {sorted({j for _, j in reference})}",
                    )
                ref_csa, ref_fat, groups = reference[(structure, jn)]
                jf = landmarks.joint(jn).frame
                csa, fat = cross_section_mm2(
                    mask,
                    images.world_from_voxel,
                    jf.origin_mm,
                    jf.rotation[:, 2],
                    ct_hu=images.ct_hu if fat_correction else None,
                )
                csas.append(csa)
                fats.append(0.0 if np.isnan(fat) else fat)
                refs.append(ref_csa)
                ref_lean.append(ref_csa * (1.0 - ref_fat))
            csa_m = float(np.mean(csas))
            fat_m = float(np.mean(fats))
            lean = float(np.mean([c * (1 - f) for c, f in zip(csas, fats, strict=True)]))
            scale = lean / float(np.mean(ref_lean))
            clipped = float(np.clip(scale, *SCALE_LIMITS))
            note = (
                f"pcsa x{clipped:.3f}: {structure}_{side} lean CSA {lean:.0f} mm2 (CSA {csa_m:.0f} mm2, "
                f"fat {fat_m:.1%}) at {'+'.join(joints)} / reference {np.mean(ref_lean):.0f} mm2"
            )
            if clipped != scale:
                note += f" (clipped from x{scale:.3f})"
                log.warning("%s: %s", landmarks.case_id, note)
            for g in groups:
                factors.append(
                    ScaleFactor(
                        g,
                        side,
                        f"{structure}_{side}",
                        tuple(joints),
                        csa_m,
                        fat_m,
                        lean,
                        float(np.mean(refs)),
                        clipped,
                        note,
                    )
                )
    return IndividualisationReport(True, tuple(factors), "")
