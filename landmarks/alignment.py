"""Spinal alignment from the landmarks (degrees), measured as a radiologist would on the CT.

Endplate orientations come from the endplate normals when the caller has them (``landmarks.extract``
passes the plane fits to the endplate surfaces), else from the lines drawn clinically: in the sagittal plane the line from the posterior to the
anterior corner of the endplate (mid-sagittal rectangle corners), in the frontal plane the line from the
right to the left edge midpoint of the endplate (the shifted rectangles' superior/inferior edge
midpoints). Planes are the scanner's world planes: sagittal = (anterior, superior), frontal = (left,
superior); the supine CT keeps the patient's craniocaudal axis along world S, so "horizontal" is the world
anterior (sagittal) or left (frontal) axis.

- inclination of an endplate line: atan2(superior component, anterior component), positive when the
  anterior corner is higher;
- lordosis L1-S1 = inclination(L1 superior) - inclination(S1 superior) (positive = lordotic);
- kyphosis = inclination(T12 inferior) - inclination(uppermost visible T superior), when that vertebra is
  T4 or higher and not cut by the field of view (positive = kyphotic); :func:`kyphosis_levels` says which;
- sacral slope = -inclination(S1 superior) (the endplate falls anteriorly in normal anatomy);
- Cobb = largest difference of frontal inclinations over all endplates of the visible vertebrae and the
  S1 superior endplate, vertebrae cut by the field of view excluded (unsigned);
- pelvic incidence = angle in the sagittal plane between the S1 endplate's perpendicular (pointing into
  the sacrum) at its centre and the line from that centre to the midpoint of the hip centres; only when
  both hip centres come from segmented hips (not fallbacks).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from lumbarload.landmarks.labels import VertebraLevel
from lumbarload.landmarks.names import LandmarkName as LN  # noqa: N817
from lumbarload.landmarks.types import Alignment, SpineLandmarks

_A = np.array([0.0, 1.0, 0.0])
_S = np.array([0.0, 0.0, 1.0])
_L = np.array([-1.0, 0.0, 0.0])

_THORACIC = tuple(f"T{i}" for i in range(1, 14))
#: Flag text (after ``"<level>: "``) that marks a vertebral body cut by the field of view.
BODY_CUT_FLAG = "vertebral body cut by the field of view"
#: Kyphosis is measured from the uppermost visible thoracic vertebra when it is this level or higher
#: (the usual T4-T12 measure); otherwise it is not measurable from the field of view.
KYPHOSIS_LOWEST_TOP = "T4"


def cut_levels(lm: SpineLandmarks) -> set[str]:
    """Levels whose vertebral body is flagged as cut by the field of view."""
    return {f.split(":", 1)[0] for f in lm.flags if BODY_CUT_FLAG in f}


def _pos(lm: SpineLandmarks, level: str, name: LN) -> NDArray[np.float64] | None:
    try:
        return lm.position_mm(level, name)
    except KeyError:
        return None


def sagittal_inclination_deg(posterior_mm: NDArray[np.float64], anterior_mm: NDArray[np.float64]) -> float:
    """Inclination of the line posterior -> anterior corner in the world sagittal plane, deg (anterior up > 0)."""
    e = anterior_mm - posterior_mm
    return math.degrees(math.atan2(float(e @ _S), float(e @ _A)))


def frontal_inclination_deg(right_mm: NDArray[np.float64], left_mm: NDArray[np.float64]) -> float:
    """Inclination of the line right -> left point in the world frontal plane, deg (left up > 0)."""
    e = left_mm - right_mm
    return math.degrees(math.atan2(float(e @ _S), float(e @ _L)))


def _endplate_sagittal_lines(lm: SpineLandmarks, level: str, superior: bool) -> float | None:
    a = _pos(lm, level, LN.ANTERIOR_SUPERIOR_CORNER if superior else LN.ANTERIOR_INFERIOR_CORNER)
    p = _pos(lm, level, LN.POSTERIOR_SUPERIOR_CORNER if superior else LN.POSTERIOR_INFERIOR_CORNER)
    if a is None or p is None:
        return None
    return sagittal_inclination_deg(p, a)


def _endplate_frontal_lines(lm: SpineLandmarks, level: str, superior: bool) -> float | None:
    left = _pos(lm, level, LN.SUPERIOR_EDGE_MIDPOINT_LEFT if superior else LN.INFERIOR_EDGE_MIDPOINT_LEFT)
    right = _pos(lm, level, LN.SUPERIOR_EDGE_MIDPOINT_RIGHT if superior else LN.INFERIOR_EDGE_MIDPOINT_RIGHT)
    if left is None or right is None:
        return None
    return frontal_inclination_deg(right, left)


def kyphosis_levels(lm: SpineLandmarks) -> tuple[str, str] | None:
    """(upper, lower) vertebrae of the kyphosis measure: the uppermost uncut thoracic level if it is T4 or
    higher, and T12; None when not measurable."""
    if "T12" not in lm.levels:
        return None
    cut = cut_levels(lm)
    upper = [lv for lv in lm.levels if lv in _THORACIC and lv != "T13" and VertebraLevel[lv] < VertebraLevel.T12 and lv not in cut]
    if not upper or VertebraLevel[upper[0]] > VertebraLevel[KYPHOSIS_LOWEST_TOP]:
        return None
    return upper[0], "T12"


def _from_normal_sagittal(n: NDArray[np.float64]) -> float:
    """Inclination of the endplate with unit normal ``n`` (pointing superior), same sign as the corner line."""
    return -math.degrees(math.atan2(float(n @ _A), float(n @ _S)))


def _from_normal_frontal(n: NDArray[np.float64]) -> float:
    return -math.degrees(math.atan2(float(n @ _L), float(n @ _S)))


_EndplateNormals = Mapping[tuple[str, str], NDArray[np.float64]]


def _endplate_sagittal(lm: SpineLandmarks, normals: _EndplateNormals, level: str, superior: bool) -> float | None:
    """Sagittal inclination (deg) of an endplate: from its normal when given, else from its landmark lines."""
    n = normals.get((level, "superior" if superior else "inferior"))
    return _from_normal_sagittal(n) if n is not None else _endplate_sagittal_lines(lm, level, superior)


def _endplate_frontal(lm: SpineLandmarks, normals: _EndplateNormals, level: str, superior: bool) -> float | None:
    """Frontal inclination (deg) of an endplate: from its normal when given, else from its landmark lines."""
    n = normals.get((level, "superior" if superior else "inferior"))
    return _from_normal_frontal(n) if n is not None else _endplate_frontal_lines(lm, level, superior)


def compute_alignment(
    lm: SpineLandmarks, endplate_normals: Mapping[tuple[str, str], NDArray[np.float64]] | None = None
) -> Alignment:
    """Lordosis L1-S1, sacral slope, Cobb, kyphosis and pelvic incidence (deg; NaN/None when not measurable).

    ``endplate_normals`` maps (level, "superior" | "inferior") to the endplate's unit normal (world RAS,
    pointing superior), e.g. from plane fits to the endplate surfaces; where given it replaces the corner
    and edge-midpoint lines (less sensitive to the rim shape). Otherwise the landmark lines are used.
    """
    nan = float("nan")
    normals = dict(endplate_normals or {})
    l1 = _endplate_sagittal(lm, normals, "L1", True)
    s1 = _endplate_sagittal(lm, normals, "S1", True)
    lordosis = l1 - s1 if l1 is not None and s1 is not None else nan
    slope = -s1 if s1 is not None else nan
    kyph = None
    kl = kyphosis_levels(lm)
    if kl is not None:
        up = _endplate_sagittal(lm, normals, kl[0], True)
        lo = _endplate_sagittal(lm, normals, kl[1], False)
        if up is not None and lo is not None:
            kyph = lo - up
    cut = cut_levels(lm)
    frontal = [
        a
        for lv in lm.levels
        if lv not in cut
        for a in (_endplate_frontal(lm, normals, lv, True), _endplate_frontal(lm, normals, lv, False))
        if a is not None
    ]
    cobb = (max(frontal) - min(frontal)) if len(frontal) >= 2 else nan
    return Alignment(
        lordosis_l1_s1_deg=lordosis,
        sacral_slope_deg=slope,
        cobb_deg=cobb,
        kyphosis_deg=kyph,
        pelvic_incidence_deg=pelvic_incidence_deg(lm, normals.get(("S1", "superior"))),
    )


def pelvic_incidence_deg(lm: SpineLandmarks, s1_normal: NDArray[np.float64] | None = None) -> float | None:
    """Pelvic incidence (deg) from segmented hip centres and the S1 endplate (its normal if given), else None."""
    try:
        hl = lm.get("pelvis", LN.HIP_CENTER_LEFT)
        hr = lm.get("pelvis", LN.HIP_CENTER_RIGHT)
    except KeyError:
        return None
    if hl.is_fallback or hr.is_fallback:
        return None
    c = _pos(lm, "S1", LN.SUPERIOR_ENDPLATE_CENTER)
    if c is None:
        return None
    if s1_normal is not None:
        inward = -np.array([s1_normal @ _A, s1_normal @ _S])
    else:
        a = _pos(lm, "S1", LN.ANTERIOR_SUPERIOR_CORNER)
        p = _pos(lm, "S1", LN.POSTERIOR_SUPERIOR_CORNER)
        if a is None or p is None:
            return None
        e = a - p
        e2 = np.array([e @ _A, e @ _S])
        inward = np.array([e2[1], -e2[0]])  # e rotated by -90 deg: points into the sacrum (inferior side)
    h = 0.5 * (hl.position_mm + hr.position_mm) - c
    h2 = np.array([h @ _A, h @ _S])
    cosang = float(inward @ h2 / (np.linalg.norm(inward) * np.linalg.norm(h2)))
    return math.degrees(math.acos(max(-1.0, min(1.0, cosang))))


def _json_angle(v: float | None) -> float | None:
    """An angle for JSON: None when it is not measured (None or NaN)."""
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)


def alignment_report(lm: SpineLandmarks) -> dict:
    """Alignment measures with the levels used, for ``alignment.json``."""
    al = lm.alignment
    kl = kyphosis_levels(lm)
    return {
        "frame": "world sagittal (A,S) and frontal (L,S) planes of the CT; degrees",
        "lordosis_l1_s1_deg": _json_angle(al.lordosis_l1_s1_deg),
        "lordosis_levels": ["L1 superior endplate", "S1 superior endplate"],
        "sacral_slope_deg": _json_angle(al.sacral_slope_deg),
        "cobb_deg": _json_angle(al.cobb_deg),
        "cobb_levels": [lv for lv in lm.levels if lv not in cut_levels(lm)],
        "kyphosis_deg": _json_angle(al.kyphosis_deg),
        "kyphosis_levels": [f"{kl[0]} superior endplate", f"{kl[1]} inferior endplate"] if kl else None,
        "pelvic_incidence_deg": _json_angle(al.pelvic_incidence_deg),
    }
