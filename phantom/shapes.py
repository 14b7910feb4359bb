"""Solid primitives as implicit functions of world RAS mm, with analytic extreme points and bounding boxes.

Every primitive answers ``contains(points_mm) -> bool array`` for points of shape ``(..., 3)`` in world RAS
mm, ``bounds_mm() -> (lo, hi)`` (an axis-aligned box enclosing the solid) and, where a landmark needs it,
``extreme_point_mm(direction)``: the point of the solid maximising ``direction . p`` (unique for the
directions used by the truth definitions).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lumbarload.landmarks.vectors import unit


@dataclass(frozen=True, eq=False)
class EllipticCapsule:
    """Capsule with elliptic cross-section: points within unit scaled distance of a segment.

    The solid is ``{p : min_t |S (p - p0 - t (p1 - p0))| <= 1}`` with ``S = diag(1/radii) @ axes.T``;
    ``axes`` columns are world unit vectors along which ``radii`` (mm) apply. With equal radii it is an
    ordinary capsule (cylinder with hemispherical caps).
    """

    p0_mm: NDArray[np.float64]
    p1_mm: NDArray[np.float64]
    axes: NDArray[np.float64]
    radii_mm: NDArray[np.float64]

    @property
    def _s(self) -> NDArray:
        return np.diag(1.0 / np.asarray(self.radii_mm, dtype=np.float64)) @ np.asarray(self.axes).T

    def contains(self, pts: NDArray) -> NDArray[np.bool_]:
        """Inside test for world RAS mm points ``(..., 3)``."""
        s = self._s
        q = (pts - self.p0_mm) @ s.T
        e = s @ (np.asarray(self.p1_mm) - self.p0_mm)
        t = np.clip(q @ e / float(e @ e), 0.0, 1.0)
        d = q - t[..., None] * e
        return np.einsum("...i,...i->...", d, d) <= 1.0

    def extreme_point_mm(self, direction: NDArray) -> NDArray[np.float64]:
        """Point of the solid furthest along ``direction`` (world RAS)."""
        s = self._s
        s_inv = np.linalg.inv(s)
        w = s_inv.T @ unit(direction)
        e = s @ (np.asarray(self.p1_mm) - self.p0_mm)
        q_end = e if float(w @ e) > 0 else np.zeros(3)
        q = q_end + w / np.linalg.norm(w)
        return np.asarray(self.p0_mm) + s_inv @ q

    def bounds_mm(self) -> tuple[NDArray, NDArray]:
        """Axis-aligned world box enclosing the solid."""
        half = np.abs(np.asarray(self.axes)) @ np.asarray(self.radii_mm)
        lo = np.minimum(self.p0_mm, self.p1_mm) - half
        hi = np.maximum(self.p0_mm, self.p1_mm) + half
        return lo, hi


def capsule(p0_mm: NDArray, p1_mm: NDArray, radius_mm: float) -> EllipticCapsule:
    """Round capsule of ``radius_mm`` from ``p0_mm`` to ``p1_mm`` (world RAS mm)."""
    return EllipticCapsule(np.asarray(p0_mm, float), np.asarray(p1_mm, float), np.eye(3),
                           np.full(3, float(radius_mm)))


@dataclass(frozen=True, eq=False)
class Box:
    """Rectangular box: centre, rotation (columns = box axes in world RAS) and half extents in mm."""

    center_mm: NDArray[np.float64]
    rotation: NDArray[np.float64]
    half_mm: NDArray[np.float64]

    def local(self, pts: NDArray) -> NDArray:
        """Box-local coordinates of world points."""
        return (pts - self.center_mm) @ np.asarray(self.rotation)

    def contains(self, pts: NDArray) -> NDArray[np.bool_]:
        """Inside test for world RAS mm points ``(..., 3)``."""
        q = np.abs(self.local(pts))
        h = self.half_mm
        return (q[..., 0] <= h[0]) & (q[..., 1] <= h[1]) & (q[..., 2] <= h[2])

    def point_mm(self, local_mm: NDArray) -> NDArray[np.float64]:
        """World position of a box-local point."""
        return np.asarray(self.center_mm) + np.asarray(self.rotation) @ np.asarray(local_mm, float)

    def bounds_mm(self) -> tuple[NDArray, NDArray]:
        """Axis-aligned world box enclosing the solid."""
        half = np.abs(np.asarray(self.rotation)) @ np.asarray(self.half_mm)
        return self.center_mm - half, self.center_mm + half


@dataclass(frozen=True, eq=False)
class RoundedBox:
    """Box with rounded edges: points within ``radius_mm`` of an inner box (half extents ``inner_half_mm``).

    The outer half extents are ``inner_half_mm + radius_mm``. ``rotation`` columns are the box axes in
    world RAS. Its extreme point along a direction is unique wherever the direction has no zero
    component in the box frame, and otherwise (a zero component) the centre of the extreme edge or face.
    """

    center_mm: NDArray[np.float64]
    rotation: NDArray[np.float64]
    inner_half_mm: NDArray[np.float64]
    radius_mm: float

    def local(self, pts: NDArray) -> NDArray:
        """Box-local coordinates of world points."""
        return (pts - self.center_mm) @ np.asarray(self.rotation)

    def contains(self, pts: NDArray) -> NDArray[np.bool_]:
        """Inside test for world RAS mm points ``(..., 3)``."""
        q = np.maximum(np.abs(self.local(pts)) - self.inner_half_mm, 0.0)
        return np.einsum("...i,...i->...", q, q) <= self.radius_mm**2

    def extreme_point_mm(self, direction: NDArray) -> NDArray[np.float64]:
        """Point furthest along ``direction``: the inner box's extreme vertex (edge/face centre) + r u."""
        u = unit(direction)
        d = np.asarray(self.rotation).T @ u
        corner = np.sign(np.where(np.abs(d) < 1e-12, 0.0, d)) * self.inner_half_mm
        return np.asarray(self.center_mm) + np.asarray(self.rotation) @ corner + self.radius_mm * u

    def point_mm(self, local_mm: NDArray) -> NDArray[np.float64]:
        """World position of a box-local point."""
        return np.asarray(self.center_mm) + np.asarray(self.rotation) @ np.asarray(local_mm, float)

    @property
    def half_mm(self) -> NDArray[np.float64]:
        """Outer half extents."""
        return np.asarray(self.inner_half_mm) + self.radius_mm

    def bounds_mm(self) -> tuple[NDArray, NDArray]:
        """Axis-aligned world box enclosing the solid."""
        half = np.abs(np.asarray(self.rotation)) @ self.half_mm
        return self.center_mm - half, self.center_mm + half


@dataclass(frozen=True, eq=False)
class WaistedBody:
    """Vertebral body: elliptic cylinder with a concave waist and flat endplates.

    In the local frame (``rotation`` columns x anterior, y left, z superior; origin = ``center_mm``) the
    solid is ``|z| <= half_height`` and ``(x/(a w))^2 + (y/(b w))^2 <= 1`` with the waist factor
    ``w(z) = 1 - waist (1 - (z/half_height)^2)``: full semi-axes ``a`` (AP), ``b`` (lateral) at the
    endplates, ``(1 - waist)`` of them at mid-height. Symmetric in x, y and z, so its centroid is
    ``center_mm`` exactly.
    """

    center_mm: NDArray[np.float64]
    rotation: NDArray[np.float64]
    a_mm: float
    b_mm: float
    half_height_mm: float
    waist: float

    def local(self, pts: NDArray) -> NDArray:
        """Body-local coordinates of world points."""
        return (pts - self.center_mm) @ np.asarray(self.rotation)

    def contains(self, pts: NDArray, *, inset_mm: float = 0.0) -> NDArray[np.bool_]:
        """Inside test; with ``inset_mm`` > 0 the solid shrunk by about that distance (cortical shell)."""
        q = self.local(pts)
        hh = self.half_height_mm - inset_mm
        w = 1.0 - self.waist * (1.0 - np.minimum((q[..., 2] / self.half_height_mm) ** 2, 1.0))
        a = self.a_mm * w - inset_mm
        b = self.b_mm * w - inset_mm
        return (np.abs(q[..., 2]) <= hh) & ((q[..., 0] / a) ** 2 + (q[..., 1] / b) ** 2 <= 1.0)

    def point_mm(self, local_mm: NDArray) -> NDArray[np.float64]:
        """World position of a body-local point."""
        return np.asarray(self.center_mm) + np.asarray(self.rotation) @ np.asarray(local_mm, float)

    def section_half_x_mm(self, y_mm: float, z_mm: float) -> float:
        """Half extent along local x of the section at local (y, z) (0 if outside)."""
        w = 1.0 - self.waist * (1.0 - (z_mm / self.half_height_mm) ** 2)
        a, b = self.a_mm * w, self.b_mm * w
        r = 1.0 - (y_mm / b) ** 2
        return float(a * np.sqrt(r)) if r > 0 else 0.0

    def bounds_mm(self) -> tuple[NDArray, NDArray]:
        """Axis-aligned world box enclosing the solid."""
        half = np.abs(np.asarray(self.rotation)) @ np.array([self.a_mm, self.b_mm, self.half_height_mm])
        return self.center_mm - half, self.center_mm + half


@dataclass(frozen=True, eq=False)
class Ellipsoid:
    """Ellipsoid: centre, rotation (columns = principal axes in world RAS) and semi-axes in mm."""

    center_mm: NDArray[np.float64]
    rotation: NDArray[np.float64]
    semi_mm: NDArray[np.float64]

    def contains(self, pts: NDArray) -> NDArray[np.bool_]:
        """Inside test for world RAS mm points ``(..., 3)``."""
        q = ((pts - self.center_mm) @ np.asarray(self.rotation)) / np.asarray(self.semi_mm)
        return np.einsum("...i,...i->...", q, q) <= 1.0

    def extreme_point_mm(self, direction: NDArray) -> NDArray[np.float64]:
        """Point of the ellipsoid furthest along ``direction``: ``c + M u / sqrt(u' M u)``."""
        r = np.asarray(self.rotation)
        m = r @ np.diag(np.asarray(self.semi_mm) ** 2) @ r.T
        u = unit(direction)
        return np.asarray(self.center_mm) + m @ u / np.sqrt(u @ m @ u)

    def bounds_mm(self) -> tuple[NDArray, NDArray]:
        """Axis-aligned world box enclosing the solid (exact for an ellipsoid)."""
        r = np.asarray(self.rotation)
        m = r @ np.diag(np.asarray(self.semi_mm) ** 2) @ r.T
        half = np.sqrt(np.diag(m))
        return self.center_mm - half, self.center_mm + half


@dataclass(frozen=True, eq=False)
class SphereShell:
    """Spherical shell between two radii, optionally only where ``(p - c) . axis >= cos_limit |p - c|``."""

    center_mm: NDArray[np.float64]
    inner_mm: float
    outer_mm: float
    axis: NDArray[np.float64]
    cos_limit: float = -1.0

    def contains(self, pts: NDArray) -> NDArray[np.bool_]:
        """Inside test for world RAS mm points ``(..., 3)``."""
        d = pts - self.center_mm
        r = np.sqrt(np.einsum("...i,...i->...", d, d))
        cone = d @ np.asarray(self.axis) >= self.cos_limit * r
        return (r >= self.inner_mm) & (r <= self.outer_mm) & cone

    def bounds_mm(self) -> tuple[NDArray, NDArray]:
        """Axis-aligned world box enclosing the solid."""
        return self.center_mm - self.outer_mm, self.center_mm + self.outer_mm


@dataclass(frozen=True, eq=False)
class Sphere:
    """Solid ball."""

    center_mm: NDArray[np.float64]
    radius_mm: float

    def contains(self, pts: NDArray) -> NDArray[np.bool_]:
        """Inside test for world RAS mm points ``(..., 3)``."""
        d = pts - self.center_mm
        return np.einsum("...i,...i->...", d, d) <= self.radius_mm**2

    def bounds_mm(self) -> tuple[NDArray, NDArray]:
        """Axis-aligned world box enclosing the solid."""
        return self.center_mm - self.radius_mm, self.center_mm + self.radius_mm


@dataclass(frozen=True, eq=False)
class HalfSpaceSlab:
    """Points between two planes (``n_lo . (p - c_lo) >= 0`` and ``n_hi . (p - c_hi) <= 0``) inside an
    elliptic cylinder about ``center_mm`` (axes = ``rotation`` columns x, y; semi-axes ``a``, ``b``).
    Used for intervertebral discs."""

    center_mm: NDArray[np.float64]
    rotation: NDArray[np.float64]
    a_mm: float
    b_mm: float
    lower_point_mm: NDArray[np.float64]
    lower_normal: NDArray[np.float64]
    upper_point_mm: NDArray[np.float64]
    upper_normal: NDArray[np.float64]
    half_height_mm: float

    def contains(self, pts: NDArray) -> NDArray[np.bool_]:
        """Inside test for world RAS mm points ``(..., 3)``."""
        q = (pts - self.center_mm) @ np.asarray(self.rotation)
        above = (pts - self.lower_point_mm) @ self.lower_normal > 0.0
        below = (pts - self.upper_point_mm) @ self.upper_normal < 0.0
        return above & below & ((q[..., 0] / self.a_mm) ** 2 + (q[..., 1] / self.b_mm) ** 2 <= 1.0)

    def bounds_mm(self) -> tuple[NDArray, NDArray]:
        """Axis-aligned world box enclosing the solid."""
        half = np.abs(np.asarray(self.rotation)) @ np.array([self.a_mm, self.b_mm, self.half_height_mm])
        return self.center_mm - half, self.center_mm + half


@dataclass(frozen=True, eq=False)
class Difference:
    """The points of ``solid`` outside every one of ``minus`` (e.g. a bony bridge that ends on another bone's
    surface without overlapping it)."""

    solid: object
    minus: tuple[object, ...]

    def contains(self, pts: NDArray) -> NDArray[np.bool_]:
        """Inside test for world RAS mm points ``(..., 3)``."""
        inside = self.solid.contains(pts)
        for m in self.minus:
            inside &= ~m.contains(pts)
        return inside

    def bounds_mm(self) -> tuple[NDArray, NDArray]:
        """Axis-aligned world box enclosing the solid."""
        return self.solid.bounds_mm()
