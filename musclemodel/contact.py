"""Joint contact loads: disc compression, AP shear and lateral shear once muscle forces are known.

See docs/architecture.md, "Joint loads".

For spine joint j, equilibrium of the chain above j (all forces on it, W):
``F_contact + F_external + sum(muscle tensions) + sum(ligament tensions) = 0``, where F_external is the net
force of gravity and hand loads on the chain above (``RequiredLoads.external_force_world_n``) and each
tension acts along the element's segment(s) crossing j, pulling the upper body toward the lower one. So
``F_contact = -(F_external + F_muscles + F_ligaments)`` is the force of the lower segment on the upper
vertebra through the joint centre.

The *joint load* ``L = -F_contact`` is the force the upper vertebra transmits into the disc; it is
reported in the disc frame (z = disc normal, the bisector of the adjacent endplate normals pointing
superior; x anterior; y = z x x, left) posed with half the joint rotation (the bisector of the two
endplates stays the bisector): ``compression_n = -L_z`` (positive when compressive), ``ap_shear_n = L_x``
(positive when the upper vertebra is pushed anteriorly relative to the lower one), ``lateral_shear_n =
L_y`` (positive to the left).

Moment check: the contact force passes through the joint centre, so the moments of muscles, ligaments and
discs about it must equal the required moment: ``residual = M_muscles + M_ligaments + M_discs -
M_required`` (joint frame, N m), which vanishes on every axis the muscle solver balanced.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from lumbarload.landmarks.errors import BadInputError
from lumbarload.landmarks.types import JointFrame
from lumbarload.musclemodel.chain import LumbarChain
from lumbarload.musclemodel.dynamics import RequiredLoads
from lumbarload.musclemodel.geometry import (
    BodyFixedPaths,
    body_fixed_paths,
    crossing_segments,
    path_points_world_m,
)
from lumbarload.musclemodel.posture import Posture
from lumbarload.musclemodel.types import PathElement, frozen_array


class ContactInputError(BadInputError):
    """Forces that do not match the elements (count, sign, finiteness) or unknown joints."""


@dataclass(frozen=True, eq=False)
class JointLoad:
    """Loads of one spine joint in one posture.

    ``compression_n``, ``ap_shear_n``, ``lateral_shear_n``: module docstring signs. ``joint_load_disc_n`` (3,)
    the transmitted load L in the disc frame; ``contact_force_world_n`` (3,) F_contact on the upper vertebra
    in W; ``disc_frame_world`` (3, 3) the posed disc frame (columns x, y, z in W); ``external_force_world_n``,
    ``muscle_force_world_n``, ``ligament_force_world_n`` (3,) the force parts on the chain above;
    ``residual_moment_local_n_m`` (3,) the moment check in the joint frame; ``muscle_moment_local_n_m`` and
    ``ligament_moment_local_n_m`` (3,) their moments about the joint centre, joint frame.
    """

    joint: str
    compression_n: float
    ap_shear_n: float
    lateral_shear_n: float
    joint_load_disc_n: NDArray[np.float64]
    contact_force_world_n: NDArray[np.float64]
    disc_frame_world: NDArray[np.float64]
    external_force_world_n: NDArray[np.float64]
    muscle_force_world_n: NDArray[np.float64]
    ligament_force_world_n: NDArray[np.float64]
    muscle_moment_local_n_m: NDArray[np.float64]
    ligament_moment_local_n_m: NDArray[np.float64]
    residual_moment_local_n_m: NDArray[np.float64]

    def __post_init__(self) -> None:
        for name in (
            "joint_load_disc_n",
            "contact_force_world_n",
            "disc_frame_world",
            "external_force_world_n",
            "muscle_force_world_n",
            "ligament_force_world_n",
            "muscle_moment_local_n_m",
            "ligament_moment_local_n_m",
            "residual_moment_local_n_m",
        ):
            object.__setattr__(self, name, frozen_array(getattr(self, name)))


def _disc_frames_reference(
    chain: LumbarChain, joints_disc_frames: Mapping[str, ArrayLike] | Sequence[JointFrame] | None
) -> dict[str, NDArray[np.float64]]:
    """Disc frames in W at the reference pose: the chain's, a mapping joint -> 3x3 (W), or landmark JointFrames."""
    if joints_disc_frames is None:
        return {k: np.asarray(v) for k, v in chain.disc_frames_ref.items()}
    if isinstance(joints_disc_frames, Mapping):
        return {k: np.asarray(v, dtype=np.float64) for k, v in joints_disc_frames.items()}
    out = {}
    r_w = chain.realignment.rotation_standing_from_ras
    for jf in joints_disc_frames:
        z = r_w @ np.asarray(jf.disc_normal, dtype=np.float64)
        z /= np.linalg.norm(z)
        x = r_w @ np.asarray(jf.frame.rotation)[:, 0]
        x = x - (x @ z) * z
        x /= np.linalg.norm(x)
        out[jf.name] = np.column_stack([x, np.cross(z, x), z])
    return out


def posed_disc_frame(
    chain: LumbarChain,
    q: NDArray[np.float64],
    joint: str,
    disc_ref: NDArray[np.float64],
    *,
    data: pin.Data | None = None,
) -> NDArray[np.float64]:
    """Disc frame (3, 3) in W at ``q``: fixed to the lower body, turned by half the joint rotation.

    ``data``: optional scratch; when given it must already hold the forward kinematics of ``q``.
    """
    model = chain.model
    if data is None:
        data = model.createData()
        pin.forwardKinematics(model, data, q)
    jid = chain.joint_id(joint)
    parent = int(model.parents[jid])
    j_ref = chain.joint_frames_ref[joint].rotation
    parent_name = model.names[parent]
    p_ref = chain.joint_frames_ref[parent_name].rotation if parent_name in chain.joint_frames_ref else np.eye(3)
    p_now = data.oMi[parent].rotation
    r_joint = pin.Quaternion(np.asarray(q[chain.q_slice(joint)])).normalized().toRotationMatrix()
    half = pin.exp3(0.5 * pin.log3(r_joint))
    return p_now @ p_ref.T @ j_ref @ half @ j_ref.T @ disc_ref


def _split_forces(paths: BodyFixedPaths, forces_n: ArrayLike, ligament_forces_n: ArrayLike) -> NDArray[np.float64]:
    f_m = np.asarray(forces_n, dtype=np.float64).ravel()
    f_l = np.asarray(ligament_forces_n, dtype=np.float64).ravel()
    muscles = [k for k, kind in enumerate(paths.kinds) if kind != "ligament"]
    ligaments = [k for k, kind in enumerate(paths.kinds) if kind == "ligament"]
    if f_m.size != len(muscles) or f_l.size != len(ligaments):
        raise ContactInputError(
            "joint_contact_loads",
            f"{f_m.size} muscle and {f_l.size} ligament forces for {len(muscles)} muscles and {len(ligaments)} ligaments",
            "pass one force per element of each kind, in element order",
        )
    if not (np.all(np.isfinite(f_m)) and np.all(np.isfinite(f_l))):
        raise ContactInputError("joint_contact_loads", "forces are not finite", "check the solver status")
    tension = np.zeros(paths.n_elements)
    tension[muscles] = f_m
    tension[ligaments] = f_l
    return tension


def joint_contact_loads(
    chain: LumbarChain,
    posture: Posture,
    required: RequiredLoads,
    elements: Sequence[PathElement] | BodyFixedPaths,
    forces_n: ArrayLike,
    ligament_forces_n: ArrayLike = (),
    joints_disc_frames: Mapping[str, ArrayLike] | Sequence[JointFrame] | None = None,
    *,
    disc_moments_n_m: Mapping[str, ArrayLike] | None = None,
    data: pin.Data | None = None,
) -> tuple[JointLoad, ...]:
    """Contact force and its compression / AP / lateral shear at every spine joint.

    Parameters
    ----------
    chain, posture, required
        The chain, the posture and its :func:`musclemodel.dynamics.joint_loads_required` result.
    elements
        Muscles and ligaments (any order); tensions follow ``elements`` order per kind.
    forces_n
        Tension (N, >= 0 from the solver) of every muscle element (``kind != "ligament"``), in order.
    ligament_forces_n
        Tension of every ligament element, in order (empty when there are none).
    joints_disc_frames
        Disc frames: None (the chain's), a mapping joint -> 3x3 in W at the reference pose, or the landmark
        ``JointFrame``s (disc normal + anterior axis, RAS).
    disc_moments_n_m
        Optional passive disc moment on the upper vertebra per joint, joint frame (3,), for the moment check.
    data
        Optional reusable scratch ``chain.model.createData()``.

    Returns
    -------
    tuple[JointLoad, ...]
        In ``required.joint_names`` order.
    """
    paths = body_fixed_paths(chain, elements)
    tension = _split_forces(paths, forces_n, ligament_forces_n)
    is_lig = np.array([k == "ligament" for k in paths.kinds], dtype=bool)
    discs = _disc_frames_reference(chain, joints_disc_frames)
    q = np.asarray(posture.q, dtype=np.float64)
    if data is None:
        data = chain.model.createData()
    points, _ = path_points_world_m(chain, q, paths, data=data)  # leaves the forward kinematics of q in data
    out = []
    for k, joint in enumerate(required.joint_names):
        if joint not in discs:
            raise ContactInputError("joints_disc_frames", f"no disc frame for {joint}", "pass the landmark joints")
        origin = required.joint_origin_world_m[k]
        r_joint = required.joint_rotation_world[k]
        el, p_up, unit = crossing_segments(chain, points, paths, joint)
        f = tension[el][:, None] * unit
        m = np.cross(p_up - origin, f)
        lig = is_lig[el]
        f_mus, f_lig = f[~lig].sum(axis=0), f[lig].sum(axis=0)
        m_mus, m_lig = m[~lig].sum(axis=0), m[lig].sum(axis=0)
        f_ext = required.external_force_world_n[k]
        contact = -(f_ext + f_mus + f_lig)
        disc = posed_disc_frame(chain, q, joint, discs[joint], data=data)
        load_disc = disc.T @ (-contact)
        m_disc = np.zeros(3)
        if disc_moments_n_m is not None and joint in disc_moments_n_m:
            m_disc = np.asarray(disc_moments_n_m[joint], dtype=np.float64)
        residual = r_joint.T @ (m_mus + m_lig) + m_disc - required.required_moment_local_n_m[k]
        out.append(
            JointLoad(
                joint=joint,
                compression_n=float(-load_disc[2]),
                ap_shear_n=float(load_disc[0]),
                lateral_shear_n=float(load_disc[1]),
                joint_load_disc_n=load_disc,
                contact_force_world_n=contact,
                disc_frame_world=disc,
                external_force_world_n=f_ext,
                muscle_force_world_n=f_mus,
                ligament_force_world_n=f_lig,
                muscle_moment_local_n_m=r_joint.T @ m_mus,
                ligament_moment_local_n_m=r_joint.T @ m_lig,
                residual_moment_local_n_m=residual,
            )
        )
    return tuple(out)


__all__ = ["ContactInputError", "JointLoad", "joint_contact_loads", "posed_disc_frame"]
