"""World-frame positions of a posed model, for drawing it: joint centres, body centres of mass and the
polylines of the muscle and ligament paths (standing world frame W of ``musclemodel.chain``, metres)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from lumbarload.musclemodel.geometry import path_points_world_m
from lumbarload.musclemodel.model import SpineModel
from lumbarload.musclemodel.posture import Posture


@dataclass(frozen=True, eq=False)
class PostureDrawing:
    """Geometry of one posture in W, m: ``joints_m`` (k, 3) hip then spine joint centres (superior to inferior
    as ``chain.spine_joint_names``), ``bodies_m`` {body: (3,) centre of mass}, ``muscles_m`` and ``ligaments_m``
    one (p, 3) polyline per element."""

    joints_m: NDArray[np.float64]
    bodies_m: Mapping[str, NDArray[np.float64]]
    muscles_m: list[NDArray[np.float64]]
    ligaments_m: list[NDArray[np.float64]]


def _element_polylines_m(chain, q, paths) -> list[NDArray[np.float64]]:
    """One (p, 3) polyline in W per element of ``paths`` at configuration ``q``."""
    pts, p = path_points_world_m(chain, q, paths)
    return [pts[p.point_element == e] for e in range(p.n_elements)]


def posture_drawing(model: SpineModel, posture: Posture) -> PostureDrawing:
    """Joint centres, body centres of mass and tissue polylines of ``model`` in ``posture``, in W (m)."""
    chain = model.chain
    data = chain.model.createData()
    pin.forwardKinematics(chain.model, data, posture.q)
    joints = np.array([data.oMi[chain.joint_id(j)].translation for j in ("hip", *chain.spine_joint_names)])
    bodies = {}
    for b in chain.body_names:
        jid = chain.body_joint_id(b)
        bodies[b] = data.oMi[jid].act(chain.model.inertias[jid].lever)
    return PostureDrawing(
        joints_m=joints,
        bodies_m=bodies,
        muscles_m=_element_polylines_m(chain, posture.q, model.muscle_paths),
        ligaments_m=_element_polylines_m(chain, posture.q, model.ligament_paths),
    )
