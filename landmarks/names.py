"""Landmark names and their TPTBox ``Location`` ids (``TPTBox/core/vert_constants.py@f43f7fb``).

Positions are always world RAS millimetres. "Left"/"right" are the patient's. The mid-sagittal
rectangle is the rectangle fitted to the vertebral body in the vertebra's mid-sagittal section
(vertebra frame: x anterior, y left, z superior); corners and edge midpoints are projected onto the
body surface. The ``*_LEFT`` / ``*_RIGHT`` variants are the same points in the parasagittal sections
shifted to the left / right (TPTBox 109-124).
"""

from __future__ import annotations

from enum import StrEnum


class LandmarkName(StrEnum):
    """Named point on a vertebra, the sacrum, the pelvis or a rib (value = name used in JSON/CSV)."""

    BODY_CENTROID = "body_centroid"
    SUPERIOR_ENDPLATE_CENTER = "superior_endplate_center"
    INFERIOR_ENDPLATE_CENTER = "inferior_endplate_center"
    SPINAL_CANAL_CENTER = "spinal_canal_center"
    # mid-sagittal rectangle, median
    ANTERIOR_SUPERIOR_CORNER = "anterior_superior_corner"
    POSTERIOR_SUPERIOR_CORNER = "posterior_superior_corner"
    ANTERIOR_INFERIOR_CORNER = "anterior_inferior_corner"
    POSTERIOR_INFERIOR_CORNER = "posterior_inferior_corner"
    SUPERIOR_EDGE_MIDPOINT = "superior_edge_midpoint"
    POSTERIOR_EDGE_MIDPOINT = "posterior_edge_midpoint"
    INFERIOR_EDGE_MIDPOINT = "inferior_edge_midpoint"
    ANTERIOR_EDGE_MIDPOINT = "anterior_edge_midpoint"
    # shifted left
    ANTERIOR_SUPERIOR_CORNER_LEFT = "anterior_superior_corner_left"
    POSTERIOR_SUPERIOR_CORNER_LEFT = "posterior_superior_corner_left"
    ANTERIOR_INFERIOR_CORNER_LEFT = "anterior_inferior_corner_left"
    POSTERIOR_INFERIOR_CORNER_LEFT = "posterior_inferior_corner_left"
    SUPERIOR_EDGE_MIDPOINT_LEFT = "superior_edge_midpoint_left"
    POSTERIOR_EDGE_MIDPOINT_LEFT = "posterior_edge_midpoint_left"
    INFERIOR_EDGE_MIDPOINT_LEFT = "inferior_edge_midpoint_left"
    ANTERIOR_EDGE_MIDPOINT_LEFT = "anterior_edge_midpoint_left"
    # shifted right
    ANTERIOR_SUPERIOR_CORNER_RIGHT = "anterior_superior_corner_right"
    POSTERIOR_SUPERIOR_CORNER_RIGHT = "posterior_superior_corner_right"
    ANTERIOR_INFERIOR_CORNER_RIGHT = "anterior_inferior_corner_right"
    POSTERIOR_INFERIOR_CORNER_RIGHT = "posterior_inferior_corner_right"
    SUPERIOR_EDGE_MIDPOINT_RIGHT = "superior_edge_midpoint_right"
    POSTERIOR_EDGE_MIDPOINT_RIGHT = "posterior_edge_midpoint_right"
    INFERIOR_EDGE_MIDPOINT_RIGHT = "inferior_edge_midpoint_right"
    ANTERIOR_EDGE_MIDPOINT_RIGHT = "anterior_edge_midpoint_right"
    # lateral body points in the mid-horizontal section
    BODY_LATERAL_LEFT = "body_lateral_left"
    BODY_LATERAL_RIGHT = "body_lateral_right"
    # posterior elements, extreme points along the vertebra's own axes
    SPINOUS_PROCESS_TIP = "spinous_process_tip"
    TRANSVERSE_PROCESS_TIP_LEFT = "transverse_process_tip_left"
    TRANSVERSE_PROCESS_TIP_RIGHT = "transverse_process_tip_right"
    SUPERIOR_ARTICULAR_LEFT = "superior_articular_left"
    SUPERIOR_ARTICULAR_RIGHT = "superior_articular_right"
    INFERIOR_ARTICULAR_LEFT = "inferior_articular_left"
    INFERIOR_ARTICULAR_RIGHT = "inferior_articular_right"
    # ligamentum flavum attachments on the lamina
    FLAVUM_SUPERIOR = "flavum_superior"
    FLAVUM_INFERIOR = "flavum_inferior"
    FLAVUM_SUPERIOR_LEFT = "flavum_superior_left"
    FLAVUM_SUPERIOR_RIGHT = "flavum_superior_right"
    FLAVUM_INFERIOR_LEFT = "flavum_inferior_left"
    FLAVUM_INFERIOR_RIGHT = "flavum_inferior_right"
    # pelvis (level "pelvis")
    HIP_CENTER_LEFT = "hip_center_left"
    HIP_CENTER_RIGHT = "hip_center_right"
    ASIS_LEFT = "asis_left"
    ASIS_RIGHT = "asis_right"
    PSIS_LEFT = "psis_left"
    PSIS_RIGHT = "psis_right"
    ILIAC_CREST_TOP_LEFT = "iliac_crest_top_left"
    ILIAC_CREST_TOP_RIGHT = "iliac_crest_top_right"
    PUBIC_SYMPHYSIS = "pubic_symphysis"
    # ribs (level "rib12")
    RIB12_TIP_LEFT = "rib12_tip_left"
    RIB12_TIP_RIGHT = "rib12_tip_right"


#: TPTBox ``Location`` value of each landmark that has a TPTBox counterpart; absent names map to None.
TPTBOX_ID: dict[LandmarkName, int] = {
    LandmarkName.BODY_CENTROID: 50,
    LandmarkName.SPINAL_CANAL_CENTER: 61,
    LandmarkName.SPINOUS_PROCESS_TIP: 81,
    LandmarkName.TRANSVERSE_PROCESS_TIP_RIGHT: 82,
    LandmarkName.TRANSVERSE_PROCESS_TIP_LEFT: 83,
    LandmarkName.BODY_LATERAL_LEFT: 84,
    LandmarkName.BODY_LATERAL_RIGHT: 85,
    LandmarkName.INFERIOR_ARTICULAR_LEFT: 86,
    LandmarkName.INFERIOR_ARTICULAR_RIGHT: 87,
    LandmarkName.SUPERIOR_ARTICULAR_LEFT: 88,
    LandmarkName.SUPERIOR_ARTICULAR_RIGHT: 89,
    LandmarkName.ANTERIOR_SUPERIOR_CORNER: 101,
    LandmarkName.POSTERIOR_SUPERIOR_CORNER: 102,
    LandmarkName.ANTERIOR_INFERIOR_CORNER: 103,
    LandmarkName.POSTERIOR_INFERIOR_CORNER: 104,
    LandmarkName.SUPERIOR_EDGE_MIDPOINT: 105,
    LandmarkName.POSTERIOR_EDGE_MIDPOINT: 106,
    LandmarkName.INFERIOR_EDGE_MIDPOINT: 107,
    LandmarkName.ANTERIOR_EDGE_MIDPOINT: 108,
    LandmarkName.ANTERIOR_SUPERIOR_CORNER_LEFT: 109,
    LandmarkName.POSTERIOR_SUPERIOR_CORNER_LEFT: 110,
    LandmarkName.ANTERIOR_INFERIOR_CORNER_LEFT: 111,
    LandmarkName.POSTERIOR_INFERIOR_CORNER_LEFT: 112,
    LandmarkName.SUPERIOR_EDGE_MIDPOINT_LEFT: 113,
    LandmarkName.POSTERIOR_EDGE_MIDPOINT_LEFT: 114,
    LandmarkName.INFERIOR_EDGE_MIDPOINT_LEFT: 115,
    LandmarkName.ANTERIOR_EDGE_MIDPOINT_LEFT: 116,
    LandmarkName.ANTERIOR_SUPERIOR_CORNER_RIGHT: 117,
    LandmarkName.POSTERIOR_SUPERIOR_CORNER_RIGHT: 118,
    LandmarkName.ANTERIOR_INFERIOR_CORNER_RIGHT: 119,
    LandmarkName.POSTERIOR_INFERIOR_CORNER_RIGHT: 120,
    LandmarkName.SUPERIOR_EDGE_MIDPOINT_RIGHT: 121,
    LandmarkName.POSTERIOR_EDGE_MIDPOINT_RIGHT: 122,
    LandmarkName.INFERIOR_EDGE_MIDPOINT_RIGHT: 123,
    LandmarkName.ANTERIOR_EDGE_MIDPOINT_RIGHT: 124,
    LandmarkName.FLAVUM_SUPERIOR: 125,
    LandmarkName.FLAVUM_INFERIOR: 127,
}


def tptbox_id(name: LandmarkName) -> int | None:
    """TPTBox ``Location`` value of a landmark, or None where TPTBox has no counterpart."""
    return TPTBOX_ID.get(name)
