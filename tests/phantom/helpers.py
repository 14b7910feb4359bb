"""Small independent helpers for the phantom tests (voxel centres, nearest mask voxels)."""

from __future__ import annotations

import numpy as np


def voxel_centres_mm(mask: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """World RAS mm centres (n, 3) of the True voxels of ``mask``."""
    ijk = np.argwhere(mask).astype(np.float64)
    return ijk @ affine[:3, :3].T + affine[:3, 3]


def nearest_distance_mm(mask: np.ndarray, affine: np.ndarray, point_mm, *, radius_mm: float = 15.0) -> float:
    """Distance from ``point_mm`` to the nearest True voxel centre of ``mask`` (searching a local box)."""
    inv = np.linalg.inv(affine)
    c = inv[:3, :3] @ np.asarray(point_mm, float) + inv[:3, 3]
    sp = np.linalg.norm(affine[:3, :3], axis=0)
    r = np.ceil(radius_mm / sp).astype(int)
    lo = np.maximum(np.floor(c).astype(int) - r, 0)
    hi = np.minimum(np.ceil(c).astype(int) + r + 1, mask.shape)
    sub = mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    ijk = np.argwhere(sub) + lo
    if len(ijk) == 0:
        return np.inf
    pts = ijk @ affine[:3, :3].T + affine[:3, 3]
    return float(np.min(np.linalg.norm(pts - np.asarray(point_mm, float), axis=1)))


def voxel_diagonal_mm(affine: np.ndarray) -> float:
    """Length of one voxel's space diagonal."""
    return float(np.linalg.norm(np.linalg.norm(affine[:3, :3], axis=0)))
