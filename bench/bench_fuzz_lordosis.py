"""Finding P4 (issue 9): muscle effort and reserve moments against lumbar lordosis, default phantom at 3 mm.

For each lordosis of the sweep: the measured L1-S1 lordosis, per load case the solver status, the largest
activation and the summed reserve moment (N m, 0 for a muscle-only optimum), and the standing net
flexion moment per joint (disc frame y, N m, T12_L1 ... L5_S1); once with the prescribed per-level flexion
(the default) and once with the per-level flexion free to settle within +-2 deg (posture compliance). Reproduces the table of docs/errors.md (P4):
``python -m bench fuzz_lordosis`` (``--quick``: three lordoses).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from lumbarload import phantom
from lumbarload.pipeline.loadcases import select_load_cases
from lumbarload.pipeline.mechanics import solve_load_cases
from lumbarload.pipeline.run import RunOptions, build_patient_model
from tests.support.phantoms import write_minimal_inputs

LORDOSES_DEG = {"quick": (20.0, 45.0, 70.0), "full": (20.0, 30.0, 40.0, 50.0, 55.0, 60.0, 65.0, 70.0)}
CASES = "standing,flexion_10,flexion_20,flexion_30"
VOXEL_MM = 3.0
#: Posture compliance (``RunOptions.posture_compliance_deg``): 0 = prescribed per-level flexion (the default).
COMPLIANCE_DEG = (0.0, 2.0)


def run(quick: bool) -> dict:
    """The sweep (see the module docstring)."""
    cases = select_load_cases(CASES)
    rows = []
    t0 = time.perf_counter()
    for lordosis in LORDOSES_DEG["quick" if quick else "full"]:
        params = phantom.default_params().replace(voxel_size_mm=(VOXEL_MM,) * 3, lordosis_deg=lordosis)
        with tempfile.TemporaryDirectory() as d:
            inputs = write_minimal_inputs(phantom.generate_phantom(params), Path(d))
            pm = build_patient_model(inputs, RunOptions(figures=False), timings={})
        row = {"lordosis_set_deg": lordosis,
               "lordosis_measured_deg": round(float(pm.landmarks.alignment.lordosis_l1_s1_deg), 1)}
        for compliance in COMPLIANCE_DEG:
            results = solve_load_cases(pm, cases, RunOptions(posture_compliance_deg=compliance))
            row[f"compliance_{compliance:g}_deg"] = {
                r.load_case.name: {"status": r.status, "max_activation": round(float(r.max_activation), 3),
                                   "reserve_sum_n_m": round(sum(j.reserve_moment_n_m for j in r.joints), 2)}
                for r in results}
            if compliance == 0.0:
                row["standing_net_flexion_n_m"] = {j.level: round(float(j.net_moment_n_m[1]), 2)
                                                   for j in results[0].joints}
        rows.append(row)
    return {"voxel_mm": VOXEL_MM, "load_cases": CASES, "sweep": rows, "time_s": time.perf_counter() - t0}
