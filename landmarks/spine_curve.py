"""Spline through the vertebral-body centroids (world RAS mm) and its tangents.

The spline is parameterised by cumulative chord length from the most inferior point to the most superior
one, so its derivative points superior. Degree ``min(3, n - 1)``; smoothing ``s = n * tol^2`` with the
per-point tolerance ``SPLINE_TOLERANCE_MM``. The default 0 makes it interpolating: a body centroid is the
mean of some 10^4 voxels and precise to about 0.1 mm, and on the phantom (exact centroids on a known
curve) any smoothing above 0.05 mm turns the tangents by 1-3 degrees, interpolation by at most 1 degree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import interpolate

from lumbarload.landmarks.vectors import unit

#: Per-point smoothing tolerance of the centroid spline, mm (0 = interpolating; see the module docstring).
SPLINE_TOLERANCE_MM = 0.0
#: Samples per mm of chord length used to locate the curve point nearest to a query point.
_SAMPLES_PER_MM = 4.0


@dataclass(frozen=True, eq=False)
class SpineCurve:
    """A parametric curve through points ordered inferior to superior (``points_mm`` (n, 3), world RAS).

    It is fitted to measured body centroids; the phantom's prescribed curve is the different
    ``phantom.anatomy.SampledSpineCurve``.
    """

    points_mm: NDArray[np.float64]
    tck: tuple | None
    length_mm: float

    def tangent_at(self, point_mm: ArrayLike) -> NDArray[np.float64]:
        """Unit tangent (pointing superior) at the curve point nearest to ``point_mm``."""
        if self.tck is None:
            return unit(self.points_mm[-1] - self.points_mm[0])
        u = self._nearest_parameter(np.asarray(point_mm, dtype=np.float64))
        d = np.asarray(interpolate.splev(u, self.tck, der=1), dtype=np.float64)
        return unit(d)

    def _nearest_parameter(self, p: NDArray[np.float64]) -> float:
        n = max(int(self.length_mm * _SAMPLES_PER_MM), 50)
        # extend slightly beyond the ends so endplates just past the last centroid still project inside
        u = np.linspace(-0.1, 1.1, n)
        xyz = np.asarray(interpolate.splev(u, self.tck), dtype=np.float64).T
        return float(u[np.argmin(np.linalg.norm(xyz - p, axis=1))])


def fit_spine_curve(points_inferior_to_superior_mm: ArrayLike) -> SpineCurve:
    """Fit the smoothing spline through ``points`` (n >= 2, ordered inferior to superior, world RAS mm)."""
    pts = np.asarray(points_inferior_to_superior_mm, dtype=np.float64)
    if len(pts) < 2:
        raise ValueError("a spine curve needs at least two points")
    chord = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    length = float(chord[-1])
    if len(pts) == 2:
        return SpineCurve(pts, None, length)
    u = chord / length
    k = min(3, len(pts) - 1)
    tck, _ = interpolate.splprep(pts.T, u=u, k=k, s=len(pts) * SPLINE_TOLERANCE_MM**2)
    return SpineCurve(pts, tck, length)
