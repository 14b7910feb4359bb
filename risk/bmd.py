"""Per vertebra: trabecular and integral volumetric BMD and the body's cross-sectional area at mid-height.

The vertebral body is the subregion mask's corpus (50) and corpus border (49), given or derived from the whole
vertebra (``landmarks.subregions.derive_subregions``, on the crop around the vertebrae, whose box comes from
their landmarks plus ``BOX_MARGIN_MM``: nothing scans the whole volume). The trabecular core is the corpus without the voxels
within ``CORE_EROSION_MM`` of its surface: the cortical shell and endplates (a few tenths of a mm, thinner than a
voxel) are then outside the core together with their partial-volume rim. Trabecular vBMD is the calibrated mean
HU of the core; integral vBMD the calibrated mean HU of the whole body (corpus and border). Mid-height area:
the body's voxels within a slab of ``slab_mm = max(MIN_SLAB_MM, 2 x largest voxel edge)`` about the body's
mid-height along the vertebra's superior axis (``SpineLandmarks.vertebra_frames``), volume / slab thickness.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from lumbarload.landmarks.boxes import mask_bbox
from lumbarload.landmarks.labels import Subregion, VertebraLevel
from lumbarload.landmarks.subregions import derive_subregions
from lumbarload.landmarks.types import CaseImages, SpineLandmarks
from lumbarload.risk.calibration import Calibration

#: Depth of the corpus surface layer left out of the trabecular core, mm.
CORE_EROSION_MM = 2.0
#: Thinnest slab for the mid-height cross-section, mm.
MIN_SLAB_MM = 3.0
#: Fewest trabecular-core voxels for a vBMD (fewer: NaN and a flag).
MIN_CORE_VOXELS = 20
#: Margin around a vertebra's landmarks of the voxel box searched for its body, mm.
BOX_MARGIN_MM = 15.0


@dataclass(frozen=True)
class VertebraDensity:
    """One vertebra's density and geometry (NaN where it could not be measured, with a flag)."""

    level: str
    trabecular_hu: float
    trabecular_bmd_mg_per_cm3: float
    integral_bmd_mg_per_cm3: float
    core_voxels: int
    mid_csa_mm2: float
    flags: tuple[str, ...] = ()


def _mid_csa_mm2(body_ijk, images: CaseImages, superior: np.ndarray, origin_mm: np.ndarray) -> float:
    pts = body_ijk @ images.world_from_voxel[:3, :3].T + images.world_from_voxel[:3, 3]
    w = (pts - origin_mm) @ superior
    mid = 0.5 * (w.min() + w.max())
    slab = max(MIN_SLAB_MM, 2.0 * float(images.spacing_mm.max()))
    n = int(np.count_nonzero(np.abs(w - mid) <= 0.5 * slab))
    return n * images.voxel_volume_mm3 / slab


def _level_box(images: CaseImages, landmarks: SpineLandmarks, level: str) -> tuple[slice, ...] | None:
    """Voxel box holding the vertebra: its landmarks' extent plus ``BOX_MARGIN_MM`` (no scan of the volume)."""
    pts = np.array([p.position_mm for p in landmarks.points if p.level == level], dtype=float).reshape(-1, 3)
    if len(pts) == 0:
        return None
    lo, hi = pts.min(axis=0) - BOX_MARGIN_MM, pts.max(axis=0) + BOX_MARGIN_MM
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    inv = np.linalg.inv(images.world_from_voxel)
    ijk = corners @ inv[:3, :3].T + inv[:3, 3]
    start = np.clip(np.floor(ijk.min(axis=0)).astype(int), 0, None)
    stop = np.minimum(np.ceil(ijk.max(axis=0)).astype(int) + 1, images.shape)
    if np.any(stop <= start):
        return None
    return tuple(slice(int(a), int(b)) for a, b in zip(start, stop, strict=True))


def _depth_mm(mask: np.ndarray, spacing_mm) -> np.ndarray:
    """``ndimage.distance_transform_edt(mask, sampling=spacing_mm)``, computed on the mask's bounding box grown
    by one voxel when that lies within the array (its rim is then background, and every voxel's nearest
    background voxel lies in it: the same distances), 0 outside it; the corpus fills a fifth of its search box."""
    box = mask_bbox(mask)
    grown = None if box is None else tuple(slice(b.start - 1, b.stop + 1) for b in box)
    if grown is None or any(g.start < 0 or g.stop > n for g, n in zip(grown, mask.shape, strict=True)):
        return ndimage.distance_transform_edt(mask, sampling=spacing_mm)
    out = np.zeros(mask.shape, dtype=np.float64)
    out[grown] = ndimage.distance_transform_edt(mask[grown], sampling=spacing_mm)
    return out


def measure_vertebrae(images: CaseImages, landmarks: SpineLandmarks, calibration: Calibration, *,
                      levels: Sequence[str]) -> tuple[VertebraDensity, ...]:
    """Density and mid-height area of each vertebra of ``levels`` present in the images."""
    boxes = {lv: b for lv in levels if (b := _level_box(images, landmarks, lv)) is not None}
    derived = None
    if images.subregion_labels is None and boxes:
        # derive on the crop holding the measured vertebrae and their neighbours (their centroids set the axis)
        around = [b for lv in landmarks.levels if (b := _level_box(images, landmarks, lv)) is not None]
        start = np.min([[s.start for s in b] for b in around], axis=0)
        stop = np.max([[s.stop for s in b] for b in around], axis=0)
        union = tuple(slice(int(a), int(b)) for a, b in zip(start, stop, strict=True))
        shifted = images.world_from_voxel.copy()
        shifted[:3, 3] = images.world_from_voxel[:3, :3] @ start + images.world_from_voxel[:3, 3]
        derived = (start, derive_subregions(images.vertebra_labels[union], shifted))
    out = []
    for level in levels:
        label = int(VertebraLevel[level])
        box = boxes.get(level)
        if box is None or not np.any(images.vertebra_labels[box] == label):
            continue
        vert = images.vertebra_labels[box] == label
        if derived is None:
            sub = images.subregion_labels[box]
        else:
            offset, sub_crop = derived
            sub = sub_crop[tuple(slice(s.start - o, s.stop - o) for s, o in zip(box, offset, strict=True))]
        corpus = vert & (sub == int(Subregion.VERTEBRAL_BODY))
        body = corpus | (vert & (sub == int(Subregion.VERTEBRAL_BODY_BORDER)))
        ct = images.ct_hu[box]
        flags = []
        core = _depth_mm(corpus, images.spacing_mm) >= CORE_EROSION_MM
        n_core = int(np.count_nonzero(core))
        if n_core < MIN_CORE_VOXELS:
            flags.append(f"{level}: trabecular core of {n_core} voxels (< {MIN_CORE_VOXELS}): no vBMD")
            hu = math.nan
        else:
            hu = float(ct[core].mean())
        integral = float(calibration.bmd_mg_per_cm3(float(ct[body].mean()))) if body.any() else math.nan
        frame = landmarks.vertebra_frames.get(level)
        if frame is None or not body.any():
            csa = math.nan
            flags.append(f"{level}: no vertebra frame or body: no mid-height area")
        else:
            ijk = np.argwhere(body) + np.array([s.start for s in box])
            csa = _mid_csa_mm2(ijk, images, np.asarray(frame.rotation)[:, 2], np.asarray(frame.origin_mm))
        out.append(VertebraDensity(level, hu, float(calibration.bmd_mg_per_cm3(hu)), integral, n_core, csa,
                                   tuple(flags)))
    return tuple(out)
