"""Bounding boxes of masks on a voxel grid (voxel index slices), shared by the readers and the geometry."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def mask_bbox(mask: NDArray) -> tuple[slice, ...] | None:
    """Bounding box (slices) of the nonzero voxels, or None when empty (axis projections: fast in any memory
    order)."""
    out = []
    for ax in range(mask.ndim):
        other = tuple(a for a in range(mask.ndim) if a != ax)
        idx = np.flatnonzero(mask.any(axis=other))
        if len(idx) == 0:
            return None
        out.append(slice(int(idx[0]), int(idx[-1]) + 1))
    return tuple(out)
