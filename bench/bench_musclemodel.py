"""Benchmark of the mechanics core: model build time, inverse dynamics + moment arms for 20 load cases.

Targets (issue 5): building the model of the default phantom <= 1 s; pose + inverse dynamics + moment-arm
matrix for 20 load cases <= 50 ms. Input: the default phantom's truth (``phantom.truth``) with the project's
muscles and ligaments (``input`` in the result says so).
"""

from __future__ import annotations

import time

import numpy as np

from bench.harness import median_time_s
from lumbarload.musclemodel.dynamics import joint_loads_required
from lumbarload.musclemodel.geometry import moment_arm_matrix_m
from lumbarload.musclemodel.model import build_model
from lumbarload.musclemodel.posture import pose
from lumbarload.musclemodel.types import LoadCase
from lumbarload.phantom.generate import generate_phantom
from lumbarload.phantom.params import default_params
from lumbarload.phantom.truth import truth_to_segment_masses, truth_to_spine_landmarks

#: 20 load cases spanning the catalogue's range (flexion, bending, rotation, arms, hand loads).
LOAD_CASES: tuple[LoadCase, ...] = tuple(
    LoadCase(
        f"bench_{i}",
        trunk_flexion_deg=float(5 * (i % 7)),
        lateral_bending_deg=float(5 * ((i % 3) - 1)),
        axial_rotation_deg=float(4 * ((i % 5) - 2)),
        arm_elevation_deg=float(30 * (i % 4)),
        hand_load_kg=float(5 * (i % 3)),
        hand_load_distance_cm=float(20 + 10 * (i % 4)),
        hand_load_height="chest" if i % 2 else "hanging",
    )
    for i in range(20)
)


def _inputs():
    """(landmarks, masses, muscles, ligaments, description) of the default phantom truth; muscles and
    ligaments None: ``build_model`` builds the project's own."""
    truth = generate_phantom(default_params()).truth
    what = "default phantom truth, project muscles (build_muscles) and ligaments (build_ligaments)"
    return truth_to_spine_landmarks(truth), truth_to_segment_masses(truth), None, None, what


def run(quick: bool) -> dict:
    """Build time and per-20-load-case mechanics time (seconds, medians)."""
    lms, masses, muscles, ligaments, what = _inputs()
    repeats = 3 if quick else 7
    build = median_time_s(lambda: build_model(lms, masses, muscles=muscles, ligaments=ligaments), repeats=repeats)
    model = build_model(lms, masses, muscles=muscles, ligaments=ligaments)

    def mechanics() -> float:
        total = 0.0
        data = model.chain.model.createData()  # one scratch workspace per patient, reused per load case
        for case in LOAD_CASES:
            p = pose(model.chain, model.neutral, case, data=data)
            req = joint_loads_required(model.chain, p, case, data=data)
            arms = moment_arm_matrix_m(model.chain, p.q, model.muscle_paths, data=data)
            total += float(req.moment_vector_n_m(arms.row_names) @ np.ones(len(arms.row_names)))
        return total

    t0 = time.perf_counter()
    mechanics()
    first = time.perf_counter() - t0
    mech = median_time_s(mechanics, repeats=repeats * 3)
    return {
        "input": what,
        "n_muscles": len(model.muscles),
        "n_ligaments": len(model.ligaments),
        "n_load_cases": len(LOAD_CASES),
        "build_model_s": build,
        "build_model_target_s": 1.0,
        "mechanics_20_cases_s": mech,
        "mechanics_20_cases_first_call_s": first,
        "mechanics_20_cases_target_s": 0.050,
        "build_within_target": build["median_s"] <= 1.0,
        "mechanics_within_target": mech["median_s"] <= 0.050,
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(quick=True), indent=2, default=float))
