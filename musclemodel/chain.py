"""The patient's Pinocchio lumbar chain: pelvis base, L5..L1, upper body, arms.

See docs/architecture.md, "Multibody chain".

Frames and units
----------------
The CT landmarks are world RAS+ millimetres in the supine scan pose. The chain lives in the *standing world
frame* W of :func:`musclemodel.realignment.standing_realignment`: x anterior, y left, z superior (vertical, gravity
along -z), origin at the S1 superior endplate centre, metres. That conversion (``LumbarChain.realignment``)
is the single mm -> m boundary of the mechanics.

Topology (parents looked up by name, never by literal id)::

    universe --hip (revolute about the hip axis)--> pelvis
      --L5_S1 (spherical)--> L5 --L4_L5--> L4 --L3_L4--> L3 --L2_L3--> L2 --L1_L2--> L1
      --T12_L1--> upper_body --shoulder_left (revolute)--> arm_left
                             --shoulder_right (revolute)--> arm_right

Each body is attached to the joint that carries it and its body frame coincides with that joint's frame.
The reference configuration ``q_reference`` (all quaternions identity, all angles 0) is the realigned CT
pose: joint frame axes there are the landmark ``JointFrame.rotation`` columns (x anterior, y left, z along
the spine tangent) rotated into W. Spherical joints have nq = 4 (quaternion x, y, z, w) and nv = 3 (local
angular velocity in the child joint frame).

Anthropometric parts (fallback hip centres, default height below; arm geometry in ``musclemodel.arm``) are
named constants with their sources; every use of a fallback is recorded in ``LumbarChain.flags``.

T12 outside the field of view: the T12_L1 joint is put half an L1/L2 disc above the L1 superior endplate;
when L1 itself is cut by the field of view (``landmarks.alignment.cut_levels``; its "superior endplate" is
the cut surface), the joint is instead continued one motion segment up from L2_L3 -> L1_L2 along the spine's
curvature (exact for a constant-curvature lordosis). Transitional anatomy (L6, T13) is mapped onto these
names before the chain is built (``musclemodel.transitional``).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from lumbarload.landmarks.alignment import cut_levels
from lumbarload.landmarks.errors import BadInputError
from lumbarload.landmarks.labels import SPINE_ORDER
from lumbarload.landmarks.names import LandmarkName
from lumbarload.landmarks.types import SegmentMass, SegmentMasses, SpineLandmarks
from lumbarload.musclemodel.arm import (
    ARM_RADIUS_M,
    SHOULDER_ABOVE_HIP_PER_HEIGHT,
    SHOULDER_HALF_BREADTH_PER_HEIGHT,
    arm_com_and_grip_m,
)
from lumbarload.musclemodel.realignment import StandingRealignment, standing_realignment
from lumbarload.musclemodel.types import BODY_NAMES, SPINE_JOINT_NAMES, frozen_array

logger = logging.getLogger(__name__)

#: Standard gravity (m/s^2), the value OpenSim models use; the chain's gravity is -this along W's z.
STANDARD_GRAVITY_M_PER_S2 = 9.80665

#: Default body height when the masses carry none (flagged), m.
DEFAULT_HEIGHT_M = 1.75

# Fallback hip centres when the pelvis is not segmented (flagged): the hip-axis midpoint lies
# SACROFEMORAL_DISTANCE_MM from the S1 endplate centre, anterior-inferior at PELVIC_TILT_DEG from the
# vertical of the scan's model frame (mean pelvic tilt about 12 deg, Legaye et al. 1998, Eur Spine J 7:99);
# the distance (about 100 mm) and the hip-centre separation (about 170 mm) are typical adult values
# (assumptions, stated in the flag).
FALLBACK_SACROFEMORAL_DISTANCE_MM = 100.0
FALLBACK_PELVIC_TILT_DEG = 12.0
FALLBACK_HIP_SEPARATION_MM = 170.0

#: Joint names of the chain in kinematic order.
HIP_JOINT = "hip"
SHOULDER_JOINTS: tuple[str, str] = ("shoulder_left", "shoulder_right")
ARM_BODIES: tuple[str, str] = ("arm_left", "arm_right")
UPPER_BODY = "upper_body"
PELVIS = "pelvis"
JOINT_NAMES: tuple[str, ...] = (HIP_JOINT, *SPINE_JOINT_NAMES, *SHOULDER_JOINTS)

#: Body carried by each joint.
BODY_OF_JOINT: Mapping[str, str] = MappingProxyType(
    {
        HIP_JOINT: PELVIS,
        "L5_S1": "L5",
        "L4_L5": "L4",
        "L3_L4": "L3",
        "L2_L3": "L2",
        "L1_L2": "L1",
        "T12_L1": UPPER_BODY,
        "shoulder_left": "arm_left",
        "shoulder_right": "arm_right",
    }
)
JOINT_OF_BODY: Mapping[str, str] = MappingProxyType({b: j for j, b in BODY_OF_JOINT.items()})

#: Levels whose torso slab belongs to the upper body (T12 and everything above), plus the head and neck.
_LUMBAR_NAMES = ("L1", "L2", "L3", "L4", "L5")
UPPER_BODY_SEGMENTS: tuple[str, ...] = (
    *(lv.name for lv in SPINE_ORDER if lv.name.startswith(("C", "T"))),
    "head_neck",
)


class ChainInputError(BadInputError):
    """Landmarks or segment masses that cannot make a chain (missing lumbar level, degenerate frame...)."""


@dataclass(frozen=True, eq=False)
class RigidFrame:
    """A frame in the standing world frame W: ``origin_m`` (3,), ``rotation`` (3, 3) columns = local axes in W."""

    origin_m: NDArray[np.float64]
    rotation: NDArray[np.float64]

    def __post_init__(self) -> None:
        for name in ("origin_m", "rotation"):
            object.__setattr__(self, name, frozen_array(getattr(self, name)))


@dataclass(frozen=True, eq=False)
class LumbarChain:
    """The multibody chain of one patient (never holds a ``pin.Data``).

    Attributes
    ----------
    model
        Pinocchio model in W (SI units); gravity ``(0, 0, -STANDARD_GRAVITY_M_PER_S2)``.
    joint_names, body_names, spine_joint_names
        ``JOINT_NAMES``, ``BODY_NAMES`` and ``SPINE_JOINT_NAMES`` (superior order as in musclemodel.types).
    realignment
        The supine-CT -> standing-world transform (``world_from_ct``), see :class:`StandingRealignment`.
    joint_frames_ref, body_frames_ref
        Frames of every joint / body in W at the reference configuration (the realigned CT pose).
    disc_frames_ref
        Disc frame of every spine joint in W at the reference configuration: z = disc normal (bisector of
        the endplate normals), x anterior (orthogonalised), y = z x x (left).
    chest_point_local_m
        Most anterior chest-surface point in the upper-body frame (hand-load placement).
    hand_point_local_m
        Grip point at the end of the hanging arm in the arm frame, (0, 0, -shoulder-to-grip).
    height_m, body_mass_kg
        Anthropometric scale used for the arms.
    flags
        Every fallback used (pelvis landmarks, T12/L1 joint, arms, chest point, height).
    """

    model: pin.Model
    joint_names: tuple[str, ...]
    body_names: tuple[str, ...]
    spine_joint_names: tuple[str, ...]
    realignment: StandingRealignment
    joint_frames_ref: Mapping[str, RigidFrame]
    body_frames_ref: Mapping[str, RigidFrame]
    disc_frames_ref: Mapping[str, NDArray[np.float64]]
    chest_point_local_m: NDArray[np.float64]
    hand_point_local_m: NDArray[np.float64]
    height_m: float
    body_mass_kg: float
    flags: tuple[str, ...] = ()
    #: (njoints, nv) 1 where velocity index v moves joint i (its supporting joints); derived, not an input.
    support_mask_v: NDArray[np.float64] = field(init=False, repr=False)
    #: joint name -> (id, idx_q, nq, idx_v, nv), looked up by name once at construction; derived.
    joint_index: Mapping[str, tuple[int, int, int, int, int]] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "joint_frames_ref", MappingProxyType(dict(self.joint_frames_ref)))
        object.__setattr__(self, "body_frames_ref", MappingProxyType(dict(self.body_frames_ref)))
        discs = {k: frozen_array(v) for k, v in self.disc_frames_ref.items()}
        object.__setattr__(self, "disc_frames_ref", MappingProxyType(discs))
        for name in ("chest_point_local_m", "hand_point_local_m"):
            object.__setattr__(self, name, frozen_array(getattr(self, name)))
        mask = np.zeros((self.model.njoints, self.model.nv))
        for i in range(1, self.model.njoints):
            for k in self.model.supports[i]:
                if k > 0:
                    jm = self.model.joints[k]
                    mask[i, jm.idx_v : jm.idx_v + jm.nv] = 1.0
        mask.setflags(write=False)
        object.__setattr__(self, "support_mask_v", mask)
        index = {}
        for name in self.joint_names:
            jid = int(self.model.getJointId(name))
            if jid >= self.model.njoints:
                raise ChainInputError("LumbarChain", f"joint {name!r} not in the Pinocchio model", "build it with build_chain")
            jm = self.model.joints[jid]
            index[name] = (jid, int(jm.idx_q), int(jm.nq), int(jm.idx_v), int(jm.nv))
        object.__setattr__(self, "joint_index", MappingProxyType(index))

    @property
    def world_from_ct(self) -> StandingRealignment:
        """Alias of ``realignment`` (CT RAS mm -> standing world W m)."""
        return self.realignment

    def joint_id(self, name: str) -> int:
        """Pinocchio joint id of joint ``name``; raises KeyError naming the known joints."""
        try:
            return self.joint_index[name][0]
        except KeyError:
            raise KeyError(f"joint {name!r} not in the chain; have {self.joint_names}") from None

    def body_joint_id(self, body: str) -> int:
        """Pinocchio joint id carrying body ``body``."""
        if body not in JOINT_OF_BODY:
            raise KeyError(f"body {body!r} not in the chain; have {self.body_names}")
        return self.joint_id(JOINT_OF_BODY[body])

    def v_slice(self, joint: str) -> slice:
        """Slice of joint ``joint`` in the velocity / torque vector (nv,)."""
        _, _, _, iv, nv = self.joint_index[joint]
        return slice(iv, iv + nv)

    def q_slice(self, joint: str) -> slice:
        """Slice of joint ``joint`` in the configuration vector (nq,)."""
        _, iq, nq, _, _ = self.joint_index[joint]
        return slice(iq, iq + nq)

    def q_reference(self) -> NDArray[np.float64]:
        """Configuration of the realigned CT pose (identity quaternions, zero angles), (nq,)."""
        return pin.neutral(self.model)

    def subtree_joint_ids(self, joint: str) -> tuple[int, ...]:
        """Joint ids of the chain above (and including) ``joint``."""
        return tuple(int(i) for i in self.model.subtrees[self.joint_id(joint)])

    def body_mass_kg_of(self, body: str) -> float:
        """Mass of body ``body`` in kg."""
        return float(self.model.inertias[self.body_joint_id(body)].mass)


def _orthonormal(rotation: NDArray[np.float64], what: str) -> NDArray[np.float64]:
    """Nearest proper rotation to ``rotation`` (SVD); raises ChainInputError when degenerate or improper."""
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise ChainInputError(what, f"rotation must be a finite 3x3 matrix, got shape {r.shape}", "re-extract the landmarks")
    u, s, vt = np.linalg.svd(r)
    if s.min() < 0.5 or s.max() > 1.5 or np.linalg.det(u @ vt) < 0:
        raise ChainInputError(
            what,
            f"rotation is not a proper rotation (singular values {np.round(s, 3)}, det {np.linalg.det(r):.3f})",
            "columns must be unit local x (anterior), y (left), z (superior) axes in RAS",
        )
    return u @ vt


def _frame_from_axis_y(axis_y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation with local y along ``axis_y`` and local x as close as possible to W's x (anterior)."""
    y = axis_y / np.linalg.norm(axis_y)
    x = np.array([1.0, 0.0, 0.0]) - y[0] * y
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    return np.column_stack([x, y, z])


def _combine_segments(
    masses: SegmentMasses, names: tuple[str, ...], realignment: StandingRealignment
) -> tuple[float, NDArray[np.float64], NDArray[np.float64], tuple[str, ...]]:
    """Total mass (kg), COM in W (m) and inertia about the COM in W axes (kg m^2) of the named segments."""
    have = {s.segment: s for s in masses.segments}
    used = tuple(n for n in names if n in have)
    total = sum(float(have[n].mass_kg) for n in used)
    rot = realignment.rotation_standing_from_ras
    coms = {n: realignment.standing_m_from_ras_mm(have[n].com_mm) for n in used}
    if total <= 0.0:
        centre = np.mean([coms[n] for n in used], axis=0) if used else np.zeros(3)
        return 0.0, centre, np.zeros((3, 3)), used
    com = sum(float(have[n].mass_kg) * coms[n] for n in used) / total
    inertia = np.zeros((3, 3))
    for n in used:
        s = have[n]
        d = coms[n] - com
        inertia += rot @ np.asarray(s.inertia_about_com_kg_m2) @ rot.T
        inertia += float(s.mass_kg) * (float(d @ d) * np.eye(3) - np.outer(d, d))
    return total, com, 0.5 * (inertia + inertia.T), used


def _hip_centres_mm(landmarks: SpineLandmarks, flags: list[str]) -> tuple[NDArray, NDArray]:
    """Left and right hip centres in RAS mm: landmarks, else the documented fallback (flagged)."""
    try:
        left = landmarks.position_mm("pelvis", LandmarkName.HIP_CENTER_LEFT)
        right = landmarks.position_mm("pelvis", LandmarkName.HIP_CENTER_RIGHT)
        lm = landmarks.get("pelvis", LandmarkName.HIP_CENTER_LEFT)
        if lm.is_fallback:
            flags.append(f"hip centres are landmark fallbacks ({lm.method})")
        return np.asarray(left, float), np.asarray(right, float)
    except KeyError:
        pass
    s1 = landmarks.position_mm("S1", LandmarkName.SUPERIOR_ENDPLATE_CENTER)
    tilt = np.radians(FALLBACK_PELVIC_TILT_DEG)
    # RAS: +y anterior, +z superior, +x right
    mid = s1 + FALLBACK_SACROFEMORAL_DISTANCE_MM * np.array([0.0, np.sin(tilt), -np.cos(tilt)])
    half = 0.5 * FALLBACK_HIP_SEPARATION_MM * np.array([1.0, 0.0, 0.0])
    flags.append(
        "hip centres not segmented: hip axis placed "
        f"{FALLBACK_SACROFEMORAL_DISTANCE_MM:.0f} mm from the S1 endplate centre at {FALLBACK_PELVIC_TILT_DEG:.0f} deg "
        f"pelvic tilt (Legaye 1998), hips {FALLBACK_HIP_SEPARATION_MM:.0f} mm apart (assumption)"
    )
    return mid - half, mid + half


def _continue_joint_upward(
    upper: tuple[NDArray, NDArray, NDArray], lower: tuple[NDArray, NDArray, NDArray]
) -> tuple[NDArray, NDArray, NDArray]:
    """The next joint above ``upper`` on the constant-curvature continuation of ``lower`` -> ``upper``.

    Each is (origin RAS mm, rotation columns in RAS, disc normal). On a circular arc the chord to the next
    joint is the chord from ``lower`` reflected about the tangent at ``upper`` (its frame z), and the frame
    turns by the same rotation again; exact for constant curvature, a one-segment extrapolation otherwise.
    """
    o_up, r_up, _ = upper
    o_lo, r_lo, _ = lower
    chord = o_up - o_lo
    length = float(np.linalg.norm(chord))
    d = chord / length
    t = r_up[:, 2]
    origin = o_up + length * (2.0 * float(t @ d) * t - d)
    rot = _orthonormal(r_up @ r_lo.T @ r_up, "extrapolated T12_L1 joint frame")
    return origin, rot, rot[:, 2].copy()


def _joint_frames_ras(landmarks: SpineLandmarks, flags: list[str]) -> dict[str, tuple[NDArray, NDArray, NDArray]]:
    """Per spine joint: origin (RAS mm), rotation (columns in RAS), disc normal (RAS)."""
    out: dict[str, tuple[NDArray, NDArray, NDArray]] = {}
    have = {j.name: j for j in landmarks.joints}
    for name in SPINE_JOINT_NAMES:
        if name in have:
            jf = have[name]
            rot = _orthonormal(jf.frame.rotation, f"landmarks joint {name}")
            normal = np.asarray(jf.disc_normal, float)
            nn = np.linalg.norm(normal)
            if not np.isfinite(nn) or nn < 1e-9:
                raise ChainInputError(f"landmarks joint {name}", "disc normal is zero or not finite", "re-extract the landmarks")
            out[name] = (np.asarray(jf.frame.origin_mm, float), rot, normal / nn)
            continue
        if name != "T12_L1":
            raise ChainInputError(
                "landmarks.joints",
                f"joint {name} is missing (have {sorted(have)})",
                "L1-L5 and the sacrum must be segmented and their joints extracted",
            )
        if "L1" in cut_levels(landmarks) and "L2_L3" in have and "L1_L2" in have:
            out[name] = _continue_joint_upward(out["L1_L2"], out["L2_L3"])
            step_mm = float(np.linalg.norm(out["L1_L2"][0] - out["L2_L3"][0]))
            flags.append(
                "T12_L1 joint not in landmarks and L1 cut by the field of view (its superior endplate unseen): "
                f"placed one L2 motion-segment height ({step_mm:.1f} mm) above the L1_L2 joint, continuing the "
                "curvature of L2_L3 -> L1_L2"
            )
            continue
        # T12 not in the field of view: put the joint on the L1 superior endplate, half an L1/L2 disc above it.
        try:
            sup = landmarks.position_mm("L1", LandmarkName.SUPERIOR_ENDPLATE_CENTER)
            frame = landmarks.vertebra_frames["L1"]
        except KeyError as exc:
            raise ChainInputError("landmarks", f"no T12_L1 joint and no L1 superior endplate/frame ({exc})", "segment L1") from exc
        rot = _orthonormal(frame.rotation, "landmarks vertebra frame L1")
        half_disc = 0.5 * float(have["L1_L2"].disc_height_mm)
        out[name] = (np.asarray(sup, float) + half_disc * rot[:, 2], rot, rot[:, 2].copy())
        flags.append("T12_L1 joint not in landmarks (T12 outside the field of view): placed half an L1/L2 disc above the L1 endplate")
    return out


#: Parent joint of each joint (None: attached to the universe).
PARENT_JOINT: Mapping[str, str | None] = MappingProxyType(
    {
        HIP_JOINT: None,
        "L5_S1": HIP_JOINT,
        "L4_L5": "L5_S1",
        "L3_L4": "L4_L5",
        "L2_L3": "L3_L4",
        "L1_L2": "L2_L3",
        "T12_L1": "L1_L2",
        "shoulder_left": "T12_L1",
        "shoulder_right": "T12_L1",
    }
)

#: (mass kg, COM in W m, inertia about the COM in W axes kg m^2) of one body.
BodyInertiaW = tuple[float, NDArray[np.float64], NDArray[np.float64]]


def _checked_masses(masses: SegmentMasses) -> dict[str, SegmentMass]:
    """Segment name -> segment; raises ChainInputError on an invalid mass / COM or a missing lumbar slab."""
    have_masses = {s.segment: s for s in masses.segments}
    for s in masses.segments:
        if not np.isfinite(s.mass_kg) or s.mass_kg < 0 or not np.all(np.isfinite(s.com_mm)):
            raise ChainInputError(f"segment masses: {s.segment}", f"mass {s.mass_kg} kg / COM {s.com_mm} not valid", "recompute the masses")
    for lv in _LUMBAR_NAMES:
        if lv not in have_masses:
            raise ChainInputError("segment masses", f"segment {lv} is missing", "compute the masses of every lumbar slab")
    return have_masses


def _body_height_m(masses: SegmentMasses, flags: list[str]) -> float:
    """Body height (m) of the masses, else ``DEFAULT_HEIGHT_M`` (flagged)."""
    height_m = float(masses.height_m) if masses.height_m else DEFAULT_HEIGHT_M
    if not masses.height_m:
        flags.append(f"no body height: arm geometry scaled to the default {DEFAULT_HEIGHT_M} m")
    return height_m


def _spine_frames_w(
    landmarks: SpineLandmarks, realign: StandingRealignment, flags: list[str]
) -> tuple[dict[str, RigidFrame], dict[str, NDArray[np.float64]]]:
    """Joint frames and disc frames (columns x, y, z in W) of the spine joints in W at the reference pose."""
    rot_w = realign.rotation_standing_from_ras
    joint_frames: dict[str, RigidFrame] = {}
    disc_frames: dict[str, NDArray[np.float64]] = {}
    for name, (origin_mm, rot_ras, normal_ras) in _joint_frames_ras(landmarks, flags).items():
        rot = rot_w @ rot_ras
        joint_frames[name] = RigidFrame(realign.standing_m_from_ras_mm(origin_mm), rot)
        z = rot_w @ normal_ras
        x = rot[:, 0] - (rot[:, 0] @ z) * z
        x /= np.linalg.norm(x)
        disc_frames[name] = np.column_stack([x, np.cross(z, x), z])
    return joint_frames, disc_frames


def _hip_frame_w(landmarks: SpineLandmarks, realign: StandingRealignment, flags: list[str]) -> RigidFrame:
    """Hip joint frame in W: origin at the hip-centre midpoint, local y along the hip axis (right -> left)."""
    left_mm, right_mm = _hip_centres_mm(landmarks, flags)
    left_m, right_m = realign.standing_m_from_ras_mm(left_mm), realign.standing_m_from_ras_mm(right_mm)
    axis = left_m - right_m
    if np.linalg.norm(axis) < 1e-3:
        raise ChainInputError("landmarks pelvis", "hip centres coincide", "check the hip segmentation")
    return RigidFrame(0.5 * (left_m + right_m), _frame_from_axis_y(axis))


def _arm_w(
    side: str,
    masses: SegmentMasses,
    realign: StandingRealignment,
    ub_com_m: NDArray[np.float64],
    hip_z_m: float,
    height_m: float,
    flags: list[str],
) -> tuple[BodyInertiaW, RigidFrame]:
    """Inertia (in W) and shoulder joint frame (W-aligned) of the ``side`` arm hanging in the reference pose.

    In the reference pose each arm hangs vertically, its COM d_com below the shoulder. Arms at the sides in
    the CT (COM below the upper-body COM) lie along the scan's superior axis: the shoulder is d_com up that
    axis from the CT arm COM (fixed to the thorax) and the arm then hangs vertically below it. Raised or
    missing arms get an anthropometric shoulder (flagged) and the inertia of a rod.
    """
    arm = f"arm_{side}"
    d_com, d_grip = arm_com_and_grip_m(height_m)
    m, com, inertia, used = _combine_segments(masses, (arm,), realign)
    sign = 1.0 if side == "left" else -1.0
    if used and com[2] < ub_com_m[2]:
        shoulder = com + d_com * realign.rotation_standing_from_ras[:, 2]
        com = shoulder - np.array([0.0, 0.0, d_com])
    else:
        shoulder = np.array(
            [ub_com_m[0], ub_com_m[1] + sign * SHOULDER_HALF_BREADTH_PER_HEIGHT * height_m, hip_z_m + SHOULDER_ABOVE_HIP_PER_HEIGHT * height_m]
        )
        com = shoulder - np.array([0.0, 0.0, d_com])
        length = d_grip
        rod = m * length**2 / 12.0
        inertia = np.diag([rod, rod, 0.5 * m * ARM_RADIUS_M**2])
        why = "no segment mass (massless arm)" if not used else "arm not at the side in the CT (raised)"
        flags.append(
            f"{arm}: {why}; shoulder from anthropometry ({SHOULDER_ABOVE_HIP_PER_HEIGHT} H above the hip axis, "
            f"{SHOULDER_HALF_BREADTH_PER_HEIGHT} H lateral; Drillis & Contini 1966), arm hanging below it"
        )
    return (m, com, inertia), RigidFrame(shoulder, np.eye(3))


def _flag_unused_segments(have_masses: Mapping[str, SegmentMass], flags: list[str]) -> None:
    """Flag every segment mass that belongs to no chain body (it is ignored)."""
    known = {"pelvis", "S1", *_LUMBAR_NAMES, *UPPER_BODY_SEGMENTS, *ARM_BODIES}
    for name in have_masses:
        if name not in known:
            flags.append(f"segment {name} not part of any chain body (mass {have_masses[name].mass_kg:.2f} kg ignored)")


def _trunk_inertias_w(masses: SegmentMasses, realign: StandingRealignment, flags: list[str]) -> dict[str, BodyInertiaW]:
    """Inertias (in W) of the pelvis (pelvis + S1; flagged when massless) and of L5 ... L1."""
    body_inertia: dict[str, BodyInertiaW] = {}
    pel = _combine_segments(masses, ("pelvis", "S1"), realign)
    if pel[0] <= 0:
        flags.append("pelvis: no mass given (the pelvis is the base; spine joint loads do not depend on it)")
    body_inertia[PELVIS] = pel[:3]
    for lv in _LUMBAR_NAMES:
        body_inertia[lv] = _combine_segments(masses, (lv,), realign)[:3]
    return body_inertia


def _pinocchio_model(
    case_id: str, joint_frames: Mapping[str, RigidFrame], body_inertia: Mapping[str, BodyInertiaW]
) -> tuple[pin.Model, dict[str, RigidFrame]]:
    """The Pinocchio model (SI, W) of the chain and the body frames in W (each equal to its joint's frame).

    Joint placements are relative to the parent joint frame; body inertias are expressed in the body frame.
    """
    model = pin.Model()
    model.name = f"lumbarload_{case_id}"
    model.gravity = pin.Motion(np.array([0.0, 0.0, -STANDARD_GRAVITY_M_PER_S2]), np.zeros(3))
    body_frames: dict[str, RigidFrame] = {}
    for jname in JOINT_NAMES:
        frame = joint_frames[jname]
        pname = PARENT_JOINT[jname]
        if pname is None:
            parent_id = 0
            placement = pin.SE3(frame.rotation, frame.origin_m)
        else:
            parent_id = int(model.getJointId(pname))
            pf = joint_frames[pname]
            placement = pin.SE3(pf.rotation.T @ frame.rotation, pf.rotation.T @ (frame.origin_m - pf.origin_m))
        if jname in SPINE_JOINT_NAMES:
            jmodel = pin.JointModelSpherical()
        else:
            jmodel = pin.JointModelRY()
        jid = model.addJoint(parent_id, jmodel, placement, jname)
        body = BODY_OF_JOINT[jname]
        m, com_w, inertia_w = body_inertia[body]
        com_local = frame.rotation.T @ (com_w - frame.origin_m)
        inertia_local = frame.rotation.T @ inertia_w @ frame.rotation
        model.appendBodyToJoint(jid, pin.Inertia(float(m), com_local, inertia_local), pin.SE3.Identity())
        joint_frame_id = model.addJointFrame(jid, -1)
        model.addBodyFrame(body, jid, pin.SE3.Identity(), int(joint_frame_id))
        body_frames[body] = frame
    return model, body_frames


def _chest_point_local_m(
    have_masses: Mapping[str, SegmentMass],
    ub_used: tuple[str, ...],
    ub_com_m: NDArray[np.float64],
    ub_frame: RigidFrame,
    realign: StandingRealignment,
    height_m: float,
    flags: list[str],
) -> NDArray[np.float64]:
    """Chest-surface point for hand loads in the upper-body frame (m).

    The anterior surface point of the upper-body slab whose COM is nearest the upper-body COM in height,
    moved laterally onto the upper-body COM; without one, 0.10 H anterior of the upper-body COM (flagged).
    """
    candidates = [
        (abs(realign.standing_m_from_ras_mm(have_masses[n].com_mm)[2] - ub_com_m[2]), n)
        for n in ub_used
        if have_masses[n].anterior_surface_mm is not None
    ]
    if candidates:
        _, best = min(candidates)
        chest_w = realign.standing_m_from_ras_mm(have_masses[best].anterior_surface_mm)
        chest_w = np.array([chest_w[0], ub_com_m[1], chest_w[2]])
    else:
        # 0.10 H anterior of the upper-body COM: about half the chest depth (assumption, flagged)
        chest_w = ub_com_m + np.array([0.10 * height_m, 0.0, 0.0])
        flags.append("no anterior chest surface in the masses: chest surface placed 0.10 x height anterior of the upper-body COM")
    return ub_frame.rotation.T @ (chest_w - ub_frame.origin_m)


def build_chain(landmarks: SpineLandmarks, masses: SegmentMasses) -> LumbarChain:
    """Build the patient's Pinocchio chain in the standing world frame W (SI units).

    Parameters
    ----------
    landmarks
        Landmarks in world RAS mm (supine CT pose); needs the joints L5_S1 ... L1_L2 (T12_L1 optional,
        completed when absent), the S1 endplate centre and the uppermost vertebra centroid.
    masses
        Segment masses (``"L1"`` ... ``"L5"`` required; ``"pelvis"``, thoracic levels, ``"head_neck"``,
        ``"arm_left"``/``"arm_right"`` when present) with COMs in world RAS mm and inertias in RAS axes.

    Returns
    -------
    LumbarChain
        Frozen chain; joint ids are looked up by name (``chain.joint_id("L4_L5")``).

    Raises
    ------
    ChainInputError
        A lumbar joint or segment is missing, a frame is degenerate, or a mass is negative / not finite.
    """
    flags: list[str] = []
    realign = standing_realignment(landmarks)
    have_masses = _checked_masses(masses)
    height_m = _body_height_m(masses, flags)

    joint_frames, disc_frames = _spine_frames_w(landmarks, realign, flags)
    joint_frames[HIP_JOINT] = _hip_frame_w(landmarks, realign, flags)

    ub_mass, ub_com, ub_inertia, ub_used = _combine_segments(masses, UPPER_BODY_SEGMENTS, realign)
    if not ub_used:
        raise ChainInputError("segment masses", "no segment for the upper body (T12 and above, head_neck)", "complete the upper body from anthropometry")
    hip_z = joint_frames[HIP_JOINT].origin_m[2]
    arm_inertia: dict[str, BodyInertiaW] = {}
    for side, arm, shoulder in zip(("left", "right"), ARM_BODIES, SHOULDER_JOINTS, strict=True):
        arm_inertia[arm], joint_frames[shoulder] = _arm_w(side, masses, realign, ub_com, hip_z, height_m, flags)
    if masses.flags:
        logger.debug("segment mass flags: %s", masses.flags)
    _flag_unused_segments(have_masses, flags)

    body_inertia = _trunk_inertias_w(masses, realign, flags)
    body_inertia[UPPER_BODY] = (ub_mass, ub_com, ub_inertia)
    body_inertia.update(arm_inertia)
    model, body_frames = _pinocchio_model(landmarks.case_id, joint_frames, body_inertia)

    chest_local = _chest_point_local_m(have_masses, ub_used, ub_com, joint_frames["T12_L1"], realign, height_m, flags)
    _, d_grip = arm_com_and_grip_m(height_m)
    return LumbarChain(
        model=model,
        joint_names=JOINT_NAMES,
        body_names=BODY_NAMES,
        spine_joint_names=SPINE_JOINT_NAMES,
        realignment=realign,
        joint_frames_ref=joint_frames,
        body_frames_ref=body_frames,
        disc_frames_ref=disc_frames,
        chest_point_local_m=chest_local,
        hand_point_local_m=np.array([0.0, 0.0, -d_grip]),
        height_m=height_m,
        body_mass_kg=float(masses.body_mass_kg),
        flags=tuple(flags) + tuple(realign.flags),
    )


__all__ = [
    "BODY_OF_JOINT",
    "JOINT_NAMES",
    "JOINT_OF_BODY",
    "STANDARD_GRAVITY_M_PER_S2",
    "ChainInputError",
    "LumbarChain",
    "RigidFrame",
    "build_chain",
]
