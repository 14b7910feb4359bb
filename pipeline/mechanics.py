"""Mechanics of one patient: the model, then per load case pose -> inverse dynamics -> passive moments ->
muscle forces -> joint loads, adapting the musclemodel and solvers APIs to ``pipeline.results``.

Per load case (all SI, standing world frame W of ``musclemodel.chain``):

1. ``posture = pose(chain, neutral, case)``; ``required = joint_loads_required(chain, posture, case)``
   (``pin.rnea`` with the hand loads): the moment the tissues crossing each joint must exert on the chain
   above.
2. Passive moments: ligament tensions from Lerchl 2022 eq. 1 at the posed lengths (rest lengths from the
   neutral standing posture and the pre-strains), disc restoring moments (Schmidt 1998 linear) for the
   joint angles relative to the neutral posture; ``passive_joint_moments_n_m`` projects them on the rows.
3. Rows ``<joint>/<axis>`` for every spine joint and the axes ``SOLVED_AXES`` (flexion-extension and
   lateral bending, as Lerchl 2022); ``A`` = muscle moment arms ``-dL/dv``; ``tau`` = required - passive.
   One ``StaticOptimizer`` per patient; all load cases in one ``solve_batch`` call.
4. ``joint_contact_loads``: compression / AP / lateral shear in the posed disc frame, and the moment check
   (cross products, independent of the Jacobian moment arms) whose largest component on the solved axes is
   ``equilibrium_residual_n_m``.

A case the muscles cannot carry is reported with the solver status (``infeasible``) and NaN loads; the
other cases go on.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from landmarks.labels import LUMBAR_JOINTS
from pipeline.results import JointLoad, LigamentResult, LoadCaseResult, MuscleResult

log = logging.getLogger(__name__)

#: Levels written to loads.csv, superior to inferior.
LEVELS: tuple[str, ...] = LUMBAR_JOINTS
#: Moment axes balanced by the muscles (Lerchl 2022: flexion-extension and lateral bending).
SOLVED_AXES: tuple[str, ...] = ("flexion", "lateral_bending")
#: Disc law (musclemodel.passive): Schmidt et al. 1998 linear stiffness.
DISC_LAW = "schmidt1998_linear"
#: Index of each row axis in a joint-frame vector, and the sign of the row direction along it
#: (musclemodel.dynamics.AXIS_DIRECTIONS: flexion = +y, lateral_bending = -x, axial_rotation = +z).
_AXIS_COMPONENT = {"flexion": (1, 1.0), "lateral_bending": (0, -1.0), "axial_rotation": (2, 1.0)}
_CRITERIA = ("cubic", "squares", "minmax")
#: Solver statuses of a muscle-only optimum (``solvers.types``).
SOLVED_STATUSES: tuple[str, ...] = ("optimal", "optimal_inaccurate")
#: Status of a case the muscles alone cannot balance, solved with heavily penalised reserve moments
#: (OpenSim-style reserve actuators, ``RunOptions.reserve_actuators``); its reserve moment per level is
#: reported in loads.csv (``reserve_moment_Nm``) and the loads are those of the muscles, ligaments and discs.
RESERVE_STATUS = "infeasible_reserve"
#: Statuses whose forces are reported; any other status gives NaN loads.
FORCE_STATUSES: tuple[str, ...] = (*SOLVED_STATUSES, RESERVE_STATUS)


def build_patient_spine_model(images, landmarks, masses, options):
    """Muscles (``sigma_max_mpa``, CT individualisation), ligaments and the multibody model of one patient."""
    from musclemodel.model import build_model
    from musclemodel.muscles import build_muscles
    from musclemodel.passive import build_ligaments

    muscles = build_muscles(
        landmarks, images=images, sigma_max_mpa=options.sigma_max_mpa, individualise=options.individualise_muscles
    )
    ligaments = build_ligaments(landmarks)
    return build_model(landmarks, masses, muscles=muscles, ligaments=ligaments)


def _criterion(name: str):
    from landmarks.errors import BadInputError
    from solvers import Criterion

    if name not in _CRITERIA:
        raise BadInputError("criterion", f"unknown criterion {name!r}", f"use one of {', '.join(_CRITERIA)}")
    return getattr(Criterion, name)()


@dataclass(frozen=True, eq=False)
class _Case:
    posture: object
    required: object
    arms_m: NDArray[np.float64]
    tau_n_m: NDArray[np.float64]
    ligament_forces_n: NDArray[np.float64]
    ligament_lengths_m: NDArray[np.float64]
    disc_moments_local: dict
    force_floor_n: NDArray[np.float64] | None = None


def _joint_vector(components: NDArray[np.float64]) -> NDArray[np.float64]:
    """Disc law components (flexion, lateral, axial), signs of musclemodel.types -> joint-frame vector."""
    flex, lat, rot = components
    return np.array([-lat, flex, rot])


#: Below this required moment (N m, on the solved axes) the moment shares are not defined (NaN).
MIN_SHARE_MOMENT_N_M = 1.0


def _shares(req: NDArray, parts: Sequence[NDArray], mask: NDArray) -> list[float]:
    r = req * mask
    n2 = float(r @ r)
    if n2 < MIN_SHARE_MOMENT_N_M**2:
        return [float("nan")] * len(parts)
    return [float((p * mask) @ r) / n2 for p in parts]


def _reserve_local(reserve_n_m, rows: Sequence[str], joints: Sequence[str]) -> dict[str, NDArray[np.float64]]:
    """Reserve moments per solver row ``joint/axis`` -> joint-frame vectors (zero without reserves)."""
    out = {j: np.zeros(3) for j in joints}
    if reserve_n_m is None:
        return out
    for row, value in zip(rows, np.asarray(reserve_n_m, dtype=np.float64), strict=True):
        joint, axis = row.split("/")
        component, sign = _AXIS_COMPONENT[axis]
        out[joint][component] += sign * value
    return out


def solve_load_cases(pm, cases, options, *, progress=None, modifiers=()) -> tuple[LoadCaseResult, ...]:
    """Every load case of one patient -> ``LoadCaseResult`` (infeasible cases recorded, not raised).

    ``modifiers`` (default none: today's computation) change the per-case computation at named points; each
    may define any of ``ligament_laws(laws) -> laws``, ``required_loads(pm, case, posture, required) ->
    RequiredLoads`` (e.g. an added external force), ``disc_moments(disc) -> disc`` and
    ``muscle_force_floor_n(pm, case, posture) -> (n_muscles,)`` (forces imposed on the muscles: their moments
    are taken off the required moment and they are added to the solved forces). Used by ``diagnosis.effects``.
    """
    from musclemodel.contact import joint_contact_loads
    from musclemodel.dynamics import joint_loads_required
    from musclemodel.geometry import element_lengths_m, moment_arm_matrix_m, row_names
    from musclemodel.passive import (
        disc_moments_n_m,
        ligament_forces_n,
        ligament_laws,
        load_disc_laws,
        passive_joint_moments_n_m,
    )
    from musclemodel.posture import pose
    from solvers import StaticOptimizer

    model = pm.model
    chain = model.chain
    joints = tuple(chain.spine_joint_names)
    rows = row_names(joints, SOLVED_AXES)
    mask = np.zeros(3)
    for a in SOLVED_AXES:
        mask[_AXIS_COMPONENT[a][0]] = 1.0
    laws = ligament_laws(model.ligaments, element_lengths_m(chain, model.neutral.q, model.ligament_paths))
    laws = _apply_hooks(modifiers, "ligament_laws", laws)
    disc_laws = load_disc_laws(joints, law=DISC_LAW)
    pcsa = np.array([m.pcsa_mm2 for m in model.muscles])
    fmax = np.array([m.max_force_n for m in model.muscles])
    optimizer = StaticOptimizer(pcsa, fmax, n_rows=len(rows), criterion=_criterion(options.criterion), row_names=rows)

    prepared: list[_Case] = []
    for case in cases:
        posture = pose(chain, model.neutral, case)
        required = joint_loads_required(chain, posture, case)
        for mod in modifiers:
            if hasattr(mod, "required_loads"):
                required = mod.required_loads(pm, case, posture, required)
        arms = moment_arm_matrix_m(chain, posture.q, model.muscle_paths, axes=SOLVED_AXES).matrix_m
        lig_len = element_lengths_m(chain, posture.q, model.ligament_paths)
        f_lig = ligament_forces_n(laws, lig_len)
        lig_arms = moment_arm_matrix_m(chain, posture.q, model.ligament_paths, axes=SOLVED_AXES).matrix_m
        angles = {j: np.radians(posture.angles.spine_deg.get(j, (0.0, 0.0, 0.0))) for j in joints}
        disc = _apply_hooks(modifiers, "disc_moments", disc_moments_n_m(disc_laws, angles))
        # passive_joint_moments_n_m reads rows "joint/axis"; its lateral axis is the row's lateral_bending
        passive = passive_joint_moments_n_m(f_lig, lig_arms, disc, rows)
        tau = required.moment_vector_n_m(rows) - passive
        floor = None
        for mod in modifiers:
            if hasattr(mod, "muscle_force_floor_n"):
                f = np.asarray(mod.muscle_force_floor_n(pm, case, posture), dtype=np.float64)
                floor = f if floor is None else floor + f
        if floor is not None:
            tau = tau - arms @ floor
        prepared.append(_Case(posture, required, arms, tau, f_lig, lig_len, {j: _joint_vector(disc[j]) for j in joints},
                              floor))

    if progress is not None:
        progress(f"[load_cases] solving {len(prepared)} cases x {len(rows)} moment rows x {len(pcsa)} fascicles")
    solutions = optimizer.solve_batch(
        np.stack([c.arms_m for c in prepared]), np.stack([c.tau_n_m for c in prepared]),
        reserve=options.reserve_actuators, on_infeasible="return",
    )

    results = []
    for case, prep, sol in zip(cases, prepared, solutions, strict=True):
        if sol.status not in FORCE_STATUSES or not np.all(np.isfinite(sol.force_n)):
            # no tissue loads, but the inverse-dynamics moments are known: report them (disc frame)
            frames = joint_contact_loads(
                chain, prep.posture, prep.required, model.elements, np.zeros(len(model.muscles)),
                np.zeros(len(model.ligaments)),
            )
            nan = float("nan")
            joint_rows = [
                JointLoad(jl.joint, nan, nan, nan,
                          jl.disc_frame_world.T @ prep.required.joint_rotation_world[k]
                          @ (-prep.required.required_moment_local_n_m[k]),
                          muscle_force_resultant_n=nan, ligament_force_resultant_n=nan, residual_n_m=nan)
                for k, jl in enumerate(frames)
            ]
            results.append(
                LoadCaseResult(case, sol.status, nan, nan, tuple(joint_rows), message=sol.message or sol.status,
                               solved=False)
            )
            if progress is not None:
                progress(f"[load_cases] {case.name}: {sol.status}: {sol.message}")
            continue
        force_n = sol.force_n if prep.force_floor_n is None else sol.force_n + prep.force_floor_n
        activation = sol.activation if prep.force_floor_n is None else force_n / fmax
        loads = joint_contact_loads(
            chain, prep.posture, prep.required, model.elements, force_n, prep.ligament_forces_n,
            disc_moments_n_m=prep.disc_moments_local,
        )
        reserve_local = _reserve_local(sol.reserve_n_m, rows, joints)
        joint_rows = []
        residual = 0.0
        for k, jl in enumerate(loads):
            req_local = prep.required.required_moment_local_n_m[k]
            disc_local = prep.disc_moments_local[jl.joint]
            # the tissues plus the reserve moment (zero for a muscle-only optimum) balance the required moment
            res_local = (jl.residual_moment_local_n_m + reserve_local[jl.joint]) * mask
            residual = max(residual, float(np.max(np.abs(res_local))))
            # net external moment (= -required) from the joint frame into the posed disc frame
            to_disc = jl.disc_frame_world.T @ prep.required.joint_rotation_world[k]
            s_mus, s_lig, s_disc = _shares(
                req_local, (jl.muscle_moment_local_n_m, jl.ligament_moment_local_n_m, disc_local), mask
            )
            joint_rows.append(
                JointLoad(
                    level=jl.joint,
                    compression_n=jl.compression_n,
                    ap_shear_n=jl.ap_shear_n,
                    lateral_shear_n=jl.lateral_shear_n,
                    net_moment_n_m=to_disc @ (-req_local),
                    muscle_moment_share=s_mus,
                    ligament_moment_share=s_lig,
                    disc_moment_share=s_disc,
                    muscle_force_resultant_n=float(np.linalg.norm(jl.muscle_force_world_n)),
                    ligament_force_resultant_n=float(np.linalg.norm(jl.ligament_force_world_n)),
                    residual_n_m=float(np.max(np.abs(res_local))),
                    reserve_moment_n_m=float(np.linalg.norm(reserve_local[jl.joint])),
                )
            )
        muscles = tuple(
            MuscleResult(m.name, m.group, m.side, float(f), float(a), float(m.max_force_n), float(m.pcsa_mm2))
            for m, f, a in zip(model.muscles, force_n, activation, strict=True)
        )
        ligaments = tuple(
            LigamentResult(g.name, g.group, g.level, float(length), float((length - w.l0_m) / w.l0_m), float(f),
                           float(w.f_b_n))
            for g, w, length, f in zip(model.ligaments, laws, prep.ligament_lengths_m, prep.ligament_forces_n,
                                       strict=True)
        )
        results.append(
            LoadCaseResult(
                case, sol.status, float(sol.max_activation), max(residual, float(sol.equilibrium_residual_n_m)),
                tuple(joint_rows), muscles, ligaments, message=sol.message,
            )
        )
    return tuple(results)


def _apply_hooks(modifiers, name: str, value):
    """``value`` passed through every modifier's ``name`` method (those that have one), in order."""
    for mod in modifiers:
        hook = getattr(mod, name, None)
        if hook is not None:
            value = hook(value)
    return value


def write_model_files(out_dir: str | Path, pm) -> list[str]:
    """model.urdf and model.osim into ``out_dir``; returns flags for files that could not be written."""
    flags = []
    try:
        from musclemodel import export
    except ModuleNotFoundError as exc:
        return [f"model.urdf/model.osim not written: {exc}"]
    for name, fn in (("model.urdf", "write_urdf"), ("model.osim", "write_osim")):
        writer = getattr(export, fn, None)
        if writer is None:
            flags.append(f"{name} not written: musclemodel.export.{fn} missing")
            continue
        writer(pm.model, Path(out_dir) / name)
    return flags


def posture_geometries(pm, results: Sequence[LoadCaseResult]) -> list[dict]:
    """Model-frame geometry (W, m) of each load case's posture for ``figures.plot_postures``."""
    import pinocchio as pin

    from musclemodel.geometry import path_points_world_m
    from musclemodel.posture import pose

    model = pm.model
    chain = model.chain
    out = []
    for res in results:
        posture = pose(chain, model.neutral, res.load_case)
        data = chain.model.createData()
        pin.forwardKinematics(chain.model, data, posture.q)
        joints = np.array([data.oMi[chain.joint_id(j)].translation for j in ("hip", *chain.spine_joint_names)])
        bodies = {}
        for b in chain.body_names:
            jid = chain.body_joint_id(b)
            bodies[b] = data.oMi[jid].act(chain.model.inertias[jid].lever)
        lines = {}
        for key, paths in (("muscles_m", model.muscle_paths), ("ligaments_m", model.ligament_paths)):
            pts, p = path_points_world_m(chain, posture.q, paths)
            lines[key] = [pts[p.point_element == e] for e in range(p.n_elements)]
        load = None
        if posture.hand_loads:
            load = np.mean([h.point_world_m for h in posture.hand_loads], axis=0)
        out.append({"name": res.load_case.name, "joints_m": joints, "bodies_m": bodies, "load_m": load, **lines})
    return out
