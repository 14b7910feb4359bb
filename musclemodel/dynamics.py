"""Inverse dynamics of a static posture: required joint moments and net joint forces.

See docs/architecture.md, "Multibody chain" and "Joint loads".

For each spine joint j, ``pin.rnea(model, data, q, 0, 0, f_ext)`` leaves in ``data.f[j]`` the spatial force
that the lower body must transmit through j to hold the chain above against gravity and the external hand
loads, expressed in j's local (posed) frame about the joint centre. Its angular part is the *required*
moment (what muscles, ligaments and discs crossing j must supply to the upper chain); its linear part the
required net force. The moment and force that gravity and the hand loads themselves exert on the chain
above are their negatives (``external_*``). Rows for the muscle solver use the axis convention of
:mod:`musclemodel.geometry` (flexion = joint +y, lateral bending = joint -x, axial rotation = joint +z), so
``moment_arm_matrix @ forces = required.moment_vector_n_m(rows)``.

Hand loads are external forces ``-(m/2) g`` at each hand point of the posture (W), converted once into the
carrying joint's local frame (Pinocchio's ``f_ext`` convention).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from lumbarload.landmarks.errors import BadInputError
from lumbarload.musclemodel.chain import LumbarChain
from lumbarload.musclemodel.posture import Posture
from lumbarload.musclemodel.types import LoadCase, frozen_array

#: Axis names of moment rows and their direction in the joint frame (positive = flexion, left bending, left rotation).
AXIS_DIRECTIONS: Mapping[str, NDArray[np.float64]] = MappingProxyType(
    {
        "flexion": np.array([0.0, 1.0, 0.0]),
        "lateral_bending": np.array([-1.0, 0.0, 0.0]),
        "axial_rotation": np.array([0.0, 0.0, 1.0]),
    }
)


class PostureMismatchError(BadInputError):
    """A posture that does not fit the chain or the load case it is used with."""


@dataclass(frozen=True, eq=False)
class ExternalLoad:
    """An external force ``force_world_n`` (W) applied to ``body`` at ``point_world_m`` (W, posed)."""

    body: str
    point_world_m: NDArray[np.float64]
    force_world_n: NDArray[np.float64]

    def __post_init__(self) -> None:
        object.__setattr__(self, "point_world_m", frozen_array(self.point_world_m))
        object.__setattr__(self, "force_world_n", frozen_array(self.force_world_n))


@dataclass(frozen=True, eq=False)
class RequiredLoads:
    """Per spine joint (``joint_names`` order) the loads of gravity and external forces on the chain above.

    Attributes
    ----------
    required_moment_local_n_m, required_force_local_n
        (n, 3): moment (about the joint centre) and force the tissues crossing the joint must exert on the
        chain above for static equilibrium, in the posed joint frame (``data.f[j]`` of ``pin.rnea``).
    external_moment_local_n_m, external_force_local_n
        (n, 3): the moment and net force that gravity and the hand loads exert on the chain above
        (= minus the required ones).
    required_moment_world_n_m, required_force_world_n, external_moment_world_n_m, external_force_world_n
        The same in the standing world frame W.
    joint_origin_world_m, joint_rotation_world
        (n, 3) and (n, 3, 3): posed joint centres and frames (columns = joint axes in W).
    tau_n_m
        (nv,) generalized joint torques of ``pin.rnea``.
    external_loads
        The hand loads applied.
    """

    load_case: str
    joint_names: tuple[str, ...]
    required_moment_local_n_m: NDArray[np.float64]
    required_force_local_n: NDArray[np.float64]
    required_moment_world_n_m: NDArray[np.float64]
    required_force_world_n: NDArray[np.float64]
    joint_origin_world_m: NDArray[np.float64]
    joint_rotation_world: NDArray[np.float64]
    tau_n_m: NDArray[np.float64]
    external_loads: tuple[ExternalLoad, ...] = ()

    def __post_init__(self) -> None:
        for name in (
            "required_moment_local_n_m",
            "required_force_local_n",
            "required_moment_world_n_m",
            "required_force_world_n",
            "joint_origin_world_m",
            "joint_rotation_world",
            "tau_n_m",
        ):
            object.__setattr__(self, name, frozen_array(getattr(self, name)))

    @property
    def external_moment_local_n_m(self) -> NDArray[np.float64]:
        """Moment of gravity and hand loads on the chain above, joint frame, (n, 3)."""
        return -self.required_moment_local_n_m

    @property
    def external_force_local_n(self) -> NDArray[np.float64]:
        """Net force of gravity and hand loads on the chain above, joint frame, (n, 3)."""
        return -self.required_force_local_n

    @property
    def external_moment_world_n_m(self) -> NDArray[np.float64]:
        """Moment of gravity and hand loads on the chain above, W, (n, 3)."""
        return -self.required_moment_world_n_m

    @property
    def external_force_world_n(self) -> NDArray[np.float64]:
        """Net force of gravity and hand loads on the chain above, W, (n, 3)."""
        return -self.required_force_world_n

    def index(self, joint: str) -> int:
        """Row of ``joint`` in the (n, 3) arrays."""
        try:
            return self.joint_names.index(joint)
        except ValueError:
            raise KeyError(f"joint {joint!r} not in {self.joint_names}") from None

    def moment_vector_n_m(self, row_names: Sequence[str]) -> NDArray[np.float64]:
        """Required moments for rows named ``"L4_L5/flexion"`` etc. (moment-arm convention), (rows,)."""
        out = np.empty(len(row_names))
        for k, row in enumerate(row_names):
            joint, _, axis = row.partition("/")
            if axis not in AXIS_DIRECTIONS:
                raise KeyError(f"row {row!r}: axis must be one of {tuple(AXIS_DIRECTIONS)}")
            out[k] = self.required_moment_local_n_m[self.index(joint)] @ AXIS_DIRECTIONS[axis]
        return out


def hand_loads(chain: LumbarChain, posture: Posture, load_case: LoadCase) -> tuple[ExternalLoad, ...]:
    """External hand loads of a posture: half of ``load_case.hand_load_kg`` times gravity at each hand point."""
    if load_case.hand_load_kg <= 0 or not posture.hand_loads:
        return ()
    g = np.asarray(chain.model.gravity.linear, dtype=np.float64)
    share = load_case.hand_load_kg / len(posture.hand_loads)
    return tuple(ExternalLoad(h.body, h.point_world_m, share * g) for h in posture.hand_loads)


def external_forces_local(
    chain: LumbarChain, data: pin.Data, loads: Sequence[ExternalLoad]
) -> pin.StdVec_Force:
    """Pinocchio ``f_ext`` (njoints) in each joint's local frame; needs ``data.oMi`` at the posture."""
    fext = pin.StdVec_Force()
    for _ in range(chain.model.njoints):
        fext.append(pin.Force.Zero())
    for load in loads:
        jid = chain.body_joint_id(load.body)
        p, f = load.point_world_m, load.force_world_n
        torque = np.array([p[1] * f[2] - p[2] * f[1], p[2] * f[0] - p[0] * f[2], p[0] * f[1] - p[1] * f[0]])
        f_world = pin.Force(f, torque)
        fext[jid] = fext[jid] + data.oMi[jid].actInv(f_world)
    return fext


def joint_loads_required(
    chain: LumbarChain, posture: Posture, load_case: LoadCase, *, data: pin.Data | None = None
) -> RequiredLoads:
    """Required moments and forces at every spine joint of a static posture (``pin.rnea`` with hand loads).

    Parameters
    ----------
    chain
        The patient's chain.
    posture
        From :func:`musclemodel.posture.pose` (its ``q`` and hand-load points).
    load_case
        The load case (hand load mass).
    data
        Optional reusable scratch ``chain.model.createData()`` (creating one costs about 0.1 ms).

    Returns
    -------
    RequiredLoads
        In the posed joint frames and in W.
    """
    model = chain.model
    if data is None:
        data = model.createData()
    q = np.asarray(posture.q, dtype=np.float64)
    if q.shape != (model.nq,) or not np.all(np.isfinite(q)):
        raise PostureMismatchError(
            f"posture {posture.load_case!r}", f"q has shape {q.shape} (model nq = {model.nq}) or is not finite",
            "pose the load case with musclemodel.posture.pose on this chain",
        )
    pin.forwardKinematics(model, data, q)
    loads = hand_loads(chain, posture, load_case)
    fext = external_forces_local(chain, data, loads)
    zero = np.zeros(model.nv)
    tau = pin.rnea(model, data, q, zero, zero, fext)
    n = len(chain.spine_joint_names)
    m_loc = np.empty((n, 3))
    f_loc = np.empty((n, 3))
    m_w = np.empty((n, 3))
    f_w = np.empty((n, 3))
    org = np.empty((n, 3))
    rot = np.empty((n, 3, 3))
    for k, j in enumerate(chain.spine_joint_names):
        jid = chain.joint_id(j)
        f = data.f[jid]
        r = data.oMi[jid].rotation
        m_loc[k] = f.angular
        f_loc[k] = f.linear
        m_w[k] = r @ f.angular
        f_w[k] = r @ f.linear
        org[k] = data.oMi[jid].translation
        rot[k] = r
    return RequiredLoads(
        load_case=load_case.name,
        joint_names=chain.spine_joint_names,
        required_moment_local_n_m=m_loc,
        required_force_local_n=f_loc,
        required_moment_world_n_m=m_w,
        required_force_world_n=f_w,
        joint_origin_world_m=org,
        joint_rotation_world=rot,
        tau_n_m=np.array(tau, copy=True),
        external_loads=loads,
    )


# --- independent check: forward kinematics and moments by hand ---------------------------------------------


def _quat_matrix(q_xyzw: NDArray[np.float64]) -> NDArray[np.float64]:
    x, y, z, w = np.asarray(q_xyzw, dtype=np.float64) / np.linalg.norm(q_xyzw)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def joint_poses_by_hand(chain: LumbarChain, q: NDArray[np.float64]) -> dict[int, tuple[NDArray, NDArray]]:
    """World poses (rotation, origin) of every joint by composing placements and joint motions in NumPy.

    Independent of Pinocchio's algorithms (only the model's placements and joint types are read); handles
    the chain's spherical and RY joints.
    """
    model = chain.model
    poses: dict[int, tuple[NDArray, NDArray]] = {0: (np.eye(3), np.zeros(3))}
    for i in range(1, model.njoints):
        jm = model.joints[i]
        r_p, t_p = poses[int(model.parents[i])]
        pl = model.jointPlacements[i]
        r = r_p @ pl.rotation
        t = r_p @ pl.translation + t_p
        qi = q[jm.idx_q : jm.idx_q + jm.nq]
        kind = jm.shortname()
        if kind == "JointModelSpherical":
            r = r @ _quat_matrix(qi)
        elif kind == "JointModelRY":
            c, s = np.cos(qi[0]), np.sin(qi[0])
            r = r @ np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        else:
            raise NotImplementedError(f"joint type {kind} not handled by the hand computation")
        poses[i] = (r, t)
    return poses


def direct_sum_moments(
    chain: LumbarChain, posture: Posture, load_case: LoadCase
) -> dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Moment and net force of gravity and hand loads on the chain above each spine joint, by hand.

    Sum over every body above joint j of ``(c_k - o_j) x m_k g`` plus ``(p - o_j) x F`` of every hand load on
    those bodies, in W (an independent check of :func:`joint_loads_required`; equals ``external_*_world``).

    Returns
    -------
    dict
        joint -> (moment_world_n_m (3,), force_world_n (3,)).
    """
    model = chain.model
    q = np.asarray(posture.q, dtype=np.float64)
    poses = joint_poses_by_hand(chain, q)
    g = np.asarray(model.gravity.linear, dtype=np.float64)
    loads = hand_loads(chain, posture, load_case)
    out: dict[str, tuple[NDArray, NDArray]] = {}
    for j in chain.spine_joint_names:
        jid = chain.joint_id(j)
        origin = poses[jid][1]
        moment = np.zeros(3)
        force = np.zeros(3)
        above = set(chain.subtree_joint_ids(j))
        for k in above:
            r_k, t_k = poses[k]
            inertia = model.inertias[k]
            com = r_k @ np.asarray(inertia.lever) + t_k
            w = inertia.mass * g
            moment += np.cross(com - origin, w)
            force += w
        for load in loads:
            if chain.body_joint_id(load.body) in above:
                moment += np.cross(load.point_world_m - origin, load.force_world_n)
                force += load.force_world_n
        out[j] = (moment, force)
    return out


__all__ = [
    "AXIS_DIRECTIONS",
    "ExternalLoad",
    "PostureMismatchError",
    "RequiredLoads",
    "direct_sum_moments",
    "external_forces_local",
    "hand_loads",
    "joint_loads_required",
    "joint_poses_by_hand",
]
