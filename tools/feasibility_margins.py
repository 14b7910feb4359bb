"""How far each load case of a patient is from being solvable by the muscles alone (no reserve actuators).

Run from the repository root::

    .venv/bin/python tools/feasibility_margins.py [--input DIR] [--cases standing,flexion_30,...]

``DIR`` is a folder written by ``lumbarload phantom`` / ``lumbarload validate`` (``ct.nii.gz``, ``verse/``,
``record.toml``); without it the default phantom is written to a temporary folder. For every case, with the
same per-case computation as ``pipeline.mechanics.solve_load_cases`` (posture, inverse dynamics, ligament
and disc moments subtracted):

* ``scale``: the largest fraction of the required muscle moments (all rows together) that the muscles can
  carry within 0 <= F <= sigma_max PCSA (``solvers.feasibility.max_feasible_scale``); >= 1 is solvable;
* the minimal L1 reserve moment per flexion row (``solvers.feasibility.analyse_feasibility``), i.e. the joints
  that bind;
* the fascicles at their maximal force in the max-scale solution (right side).

It prints, it does not write files; its numbers are the ones quoted in the issue-6 notes.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from lumbarload.musclemodel.dynamics import joint_loads_required
from lumbarload.musclemodel.geometry import element_lengths_m, moment_arm_matrix_m, row_names
from lumbarload.musclemodel.passive import (
    disc_moments_n_m,
    ligament_forces_n,
    ligament_laws,
    load_disc_laws,
    passive_joint_moments_n_m,
)
from lumbarload.musclemodel.posture import pose
from lumbarload.pipeline.loadcases import select_load_cases
from lumbarload.pipeline.mechanics import DISC_LAW, SOLVED_AXES
from lumbarload.pipeline.run import (
    PatientInputs,
    RunOptions,
    build_patient_model,
    default_inputs,
)
from lumbarload.pipeline.validate import (
    RATIO_MEASURE,
    load_reference,
    validation_case_names,
    write_reference_subject,
)
from lumbarload.solvers.feasibility import analyse_feasibility, max_feasible_scale


def _inputs(folder: Path):
    verse = folder / "verse"
    masks = [p for p in verse.iterdir() if "subreg" not in p.name]
    subreg = [p for p in verse.iterdir() if "subreg" in p.name]
    return PatientInputs(
        patient_id=folder.name,
        ct=folder / "ct.nii.gz",
        masks=masks[0],
        subregions=subreg[0] if subreg else None,
        record=folder / "record.toml" if (folder / "record.toml").exists() else None,
    )


def validation_subject(folder: Path | None):
    """(PatientModel, measured % of standing per validation case, the validation load cases) of the subject in
    ``folder`` (the layout above), or of the validation reference subject written to a temporary folder."""
    with tempfile.TemporaryDirectory() as tmp:
        inputs = write_reference_subject(Path(tmp) / "input") if folder is None else _inputs(folder)
        pm = build_patient_model(inputs, RunOptions(), timings={})
    ref = load_reference()
    ref = ref[ref["measure"] == RATIO_MEASURE].drop_duplicates("load_case").set_index("load_case")["value"]
    return pm, ref, select_load_cases(",".join(validation_case_names()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--input", type=Path, default=None)
    ap.add_argument("--cases", default=None, help="comma-separated case names (default: the whole catalogue)")
    ap.add_argument("--sigma-max-mpa", type=float, default=1.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        inputs = default_inputs(Path(tmp) / "input") if args.input is None else _inputs(args.input)
        pm = build_patient_model(inputs, RunOptions(sigma_max_mpa=args.sigma_max_mpa), timings={})
    model = pm.model
    chain = model.chain
    joints = tuple(chain.spine_joint_names)
    rows = row_names(joints, SOLVED_AXES)
    laws = ligament_laws(model.ligaments, element_lengths_m(chain, model.neutral.q, model.ligament_paths))
    discs = load_disc_laws(joints, law=DISC_LAW)
    fmax = np.array([m.max_force_n for m in model.muscles])
    names = [m.name for m in model.muscles]
    for case in select_load_cases(args.cases):
        posture = pose(chain, model.neutral, case)
        required = joint_loads_required(chain, posture, case)
        arms = moment_arm_matrix_m(chain, posture.q, model.muscle_paths, axes=SOLVED_AXES).matrix_m
        f_lig = ligament_forces_n(laws, element_lengths_m(chain, posture.q, model.ligament_paths))
        lig_arms = moment_arm_matrix_m(chain, posture.q, model.ligament_paths, axes=SOLVED_AXES).matrix_m
        angles = {j: np.radians(posture.angles.spine_deg.get(j, (0.0, 0.0, 0.0))) for j in joints}
        passive = passive_joint_moments_n_m(f_lig, lig_arms, disc_moments_n_m(discs, angles), rows)
        tau_req = required.moment_vector_n_m(rows)
        tau = tau_req - passive
        scale, force = max_feasible_scale(arms, tau, fmax)
        report = analyse_feasibility(arms, tau, fmax, rows)
        print(f"{case.name}: max feasible scale {scale:.3f}, total minimal reserve {report.total_shortfall_n_m:.2f} N m")
        for k, row in enumerate(rows):
            if row.endswith("/flexion"):
                print(f"    {row:16s} required {tau_req[k]:8.1f}  passive {passive[k]:7.1f}  muscles {tau[k]:8.1f}"
                      f"  reserve {report.reserve_n_m[k]:7.2f} N m")
        if np.isfinite(scale):
            sat = [n for n, f, u in zip(names, force, fmax, strict=True) if f >= 0.999 * u and n.endswith("_r")]
            print(f"    at max force in the max-scale solution (right side): {', '.join(sat) or '-'}")


if __name__ == "__main__":
    main()
