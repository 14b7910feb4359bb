"""Synthetic box spine used by the io/validate/mass tests (no tests here).

A supine torso (elliptic cylinder of soft tissue, 40 HU, in air at -1000 HU) with L1-L5 as boxes (body
plus a posterior element) and a sacrum box, on a RAS grid with 2 mm voxels unless told otherwise. Every
size is in mm; the truth (centroids, volumes) follows from the boxes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import nibabel as nib
import numpy as np

from lumbarload.landmarks.labels import TOTALSEG_ID_BY_NAME, TOTALSEG_VERTEBRA_NAMES, VertebraLevel

SOFT_HU = 40.0
BONE_HU = 300.0
AIR_HU = -1000.0
FAT_HU = -100.0
LUNG_HU = -800.0

LUMBAR = (VertebraLevel.L1, VertebraLevel.L2, VertebraLevel.L3, VertebraLevel.L4, VertebraLevel.L5)


@dataclass
class BoxSpine:
    """Arrays of the synthetic case and its affine (voxel -> world RAS mm)."""

    ct_hu: np.ndarray
    labels: np.ndarray
    affine: np.ndarray
    structures: dict[str, np.ndarray] = field(default_factory=dict)
    #: truth tissue class per voxel: 0 outside the torso, 1 gas, 2 lung, 3 fat, 4 soft, 5 bone, 6 arm, 7 table
    tissue: np.ndarray | None = None
    #: world S (mm) of the mid-disc planes, superior to inferior, with their joint names
    joint_z_mm: tuple[tuple[str, str, str, float], ...] = ()

    def centroid_mm(self, level: int) -> np.ndarray:
        ijk = np.argwhere(self.labels == level).mean(axis=0)
        return self.affine[:3, :3] @ ijk + self.affine[:3, 3]


def make_box_spine(
    *,
    spacing_mm: float = 2.0,
    shape: tuple[int, int, int] = (80, 70, 130),
    levels: tuple[VertebraLevel, ...] = (VertebraLevel.T12, *LUMBAR),
    with_autochthon: bool = True,
    fat_mm: float = 0.0,
    arms: bool = False,
    table: bool = False,
    lung: bool = False,
    gas: bool = False,
    table_gap_mm: float = 0.0,
) -> BoxSpine:
    """Box spine in RAS (i = R, j = A, k = S), vertebrae stacked along S, sacrum at the bottom.

    Options add a subcutaneous fat layer (-100 HU), arms at the sides touching the torso (40 HU
    cylinders of 25 mm radius; use a grid at least 124 voxels wide), a 6 mm patient table (300 HU) touching the
    back or ``table_gap_mm`` below it (a foam cushion below -500 HU), a lung region (-800 HU)
    in the top level's slab and a bowel-gas pocket (-1000 HU) in the L3 slab.
    """
    affine = np.diag([spacing_mm, spacing_mm, spacing_mm, 1.0])
    affine[:3, 3] = -0.5 * spacing_mm * (np.asarray(shape) - 1)  # grid centred on the world origin
    ijk = np.indices(shape, dtype=np.float32)
    x = ijk[0] * spacing_mm + affine[0, 3]
    y = ijk[1] * spacing_mm + affine[1, 3]
    z = ijk[2] * spacing_mm + affine[2, 3]
    ct = np.full(shape, AIR_HU, dtype=np.float32)
    body = (x / 70.0) ** 2 + ((y - 10.0) / 50.0) ** 2 <= 1.0
    ct[body] = SOFT_HU
    tissue = np.zeros(shape, dtype=np.int8)
    tissue[body] = 4
    if fat_mm > 0:
        inner = (x / (70.0 - fat_mm)) ** 2 + ((y - 10.0) / (50.0 - fat_mm)) ** 2 <= 1.0
        ct[body & ~inner] = FAT_HU
        tissue[body & ~inner] = 3
    labels = np.zeros(shape, dtype=np.int16)
    height, gap = 24.0, 8.0
    z_top = z.max() - 10.0  # leave 10 mm of margin above the first vertebra
    for n, lvl in enumerate(levels):
        z1 = z_top - n * (height + gap)
        z0 = z1 - height
        vb = (np.abs(x) <= 20) & (y >= -5) & (y <= 25) & (z >= z0) & (z < z1)
        post = (np.abs(x) <= 5) & (y >= -35) & (y < -5) & (z >= z0 + 7) & (z < z1 - 7)
        labels[vb | post] = int(lvl)
    z1 = z_top - len(levels) * (height + gap)
    sac = (np.abs(x) <= 25) & (y >= -15) & (y <= 25) & (z >= z1 - 50) & (z < z1)
    labels[sac] = int(VertebraLevel.S1)
    ct[labels > 0] = BONE_HU
    tissue[labels > 0] = 5
    names = [lvl.name for lvl in levels] + ["S1"]
    joints = []
    for n in range(len(levels)):
        z_mid = z_top - n * (height + gap) - height - 0.5 * gap
        joints.append((f"{names[n]}_{names[n + 1]}", names[n], names[n + 1], z_mid))
    if lung:
        lung_m = body & ((x - 35.0) ** 2 + (y - 20.0) ** 2 <= 15.0**2) & (z > joints[0][3] + 2)
        ct[lung_m] = LUNG_HU
        tissue[lung_m] = 2
    if gas:
        z3 = next(j[3] for j in joints if j[1] == "L3")
        gas_m = body & ((x + 30.0) ** 2 + (y - 35.0) ** 2 + (z - z3 - 16.0) ** 2 <= 10.0**2)
        ct[gas_m] = AIR_HU
        tissue[gas_m] = 1
    if arms:
        for sgn in (-1.0, 1.0):
            arm = ((x - sgn * 95.0) ** 2 + (y - 10.0) ** 2 <= 25.0**2) & ~body
            ct[arm] = SOFT_HU
            tissue[arm] = 6
    if table:
        top = -40.0 - table_gap_mm  # the back of the ellipse is at y = -40 mm
        tab = (np.abs(x) <= 75.0) & (y >= top - 6.0) & (y < top) & ~body
        ct[tab] = BONE_HU
        tissue[tab] = 7
    structures = {}
    if with_autochthon:
        zc = (z < z_top) & (z > z1)
        # patient's left = world -R (lower x)
        structures["autochthon_left"] = zc & ((x + 25.0) ** 2 + (y + 25.0) ** 2 <= 12.0**2)
        structures["autochthon_right"] = zc & ((x - 25.0) ** 2 + (y + 25.0) ** 2 <= 12.0**2)
    return BoxSpine(ct_hu=ct, labels=labels, affine=affine, structures=structures, tissue=tissue,
                    joint_z_mm=tuple(joints))


def save(arr: np.ndarray, affine: np.ndarray, path: Path, dtype=None) -> Path:
    """Write ``arr`` as NIfTI (``dtype`` default: the array's)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    img = nib.Nifti1Image(np.asarray(arr, dtype=dtype or arr.dtype), affine)
    nib.save(img, str(path))
    return path


def write_verse(case: BoxSpine, out: Path) -> tuple[Path, Path]:
    """``ct.nii.gz`` and ``seg-vert_msk.nii.gz`` (uint8, as released VerSe/TPTBox masks are)."""
    ct = save(case.ct_hu.astype(np.int16), case.affine, out / "ct.nii.gz")
    msk = save(case.labels, case.affine, out / "sub-box_seg-vert_msk.nii.gz", dtype=np.uint8)
    return ct, msk


def write_totalseg_folder(case: BoxSpine, out: Path) -> Path:
    """TotalSegmentator per-class folder: one binary uint8 file per class, empty classes as zero files."""
    folder = out / "totalseg"
    for lvl, name in TOTALSEG_VERTEBRA_NAMES.items():
        save((case.labels == int(lvl)).astype(np.uint8), case.affine, folder / f"{name}.nii.gz")
    for name, m in case.structures.items():
        save(m.astype(np.uint8), case.affine, folder / f"{name}.nii.gz")
    return folder


def totalseg_multilabel_array(case: BoxSpine) -> np.ndarray:
    """The case in TotalSegmentator v2 ``total`` multilabel ids."""
    ml = np.zeros(case.labels.shape, dtype=np.uint8)
    for lvl, name in TOTALSEG_VERTEBRA_NAMES.items():
        ml[case.labels == int(lvl)] = TOTALSEG_ID_BY_NAME[name]
    for name, m in case.structures.items():
        ml[m] = TOTALSEG_ID_BY_NAME[name]
    return ml


def write_totalseg_multilabel(case: BoxSpine, out: Path, *, with_table: bool = False) -> Path:
    """TotalSegmentator ``--ml`` file, optionally with the CaretExtension label table in the header."""
    path = out / "totalseg_ml.nii.gz"
    img = nib.Nifti1Image(totalseg_multilabel_array(case), case.affine)
    if with_table:
        labels = "".join(
            f'<Label Key="{i}" Red="1" Green="0" Blue="0" Alpha="1"><![CDATA[{name}]]></Label>'
            for name, i in TOTALSEG_ID_BY_NAME.items()
        )
        xml = f'<?xml version="1.0"?><CaretExtension><LabelTable>{labels}</LabelTable></CaretExtension>'
        img.header.extensions.append(nib.nifti1.Nifti1Extension(0, xml.encode()))
    path.parent.mkdir(parents=True, exist_ok=True)
    nib.save(img, str(path))
    return path
