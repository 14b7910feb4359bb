"""Benchmark of the diagnosis on the bundled in-vivo data (issue 8): the Wilke 1999/2001 volunteer on the reference
subject, as ``lumbarload diagnose --sigma-max-mpa 3`` does it (3 MPa: the heavy Wilke cases are not carried at
1 MPa without reserve moments).

Results: baseline RMSE / maximal deviation, the attributed effects with fitted magnitudes, 68% intervals and
plausibility, the held-out (leave-one-case-out and leave-one-study-out) RMSE and maximal deviation after them
(goal: held-out maximal deviation <= 10%), the real-model check of the combination, the collinear pairs, the
wall time. Run twice: with the default prescribed kinematics (``posture_compliance_deg`` 0) and with the posture
compliance the blind check validates the diagnosis with (``diagnosis.blindcheck.POSTURE_COMPLIANCE_DEG``); the
first is the headline result (the pipeline's default model), the second is under ``with_posture_compliance``.
Quick: 20 bootstrap resamples instead of 200.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

SIGMA_MAX_MPA = 3.0
VOXEL_MM = 3.0


def _diagnose(quick: bool, out: Path, compliance_deg: float) -> dict:
    from diagnosis.diagnose import diagnose, write_report
    from diagnosis.effects import select_effects
    from diagnosis.measurements import bundled_measurements
    from diagnosis.model import Variant, required_cases
    from pipeline.run import RunOptions, build_patient_model, write_reference_subject

    t0 = time.perf_counter()
    m = bundled_measurements()
    effects = tuple(e for e in select_effects(None) if e.name != "sigma_max")  # defined around 1 MPa
    options = RunOptions(sigma_max_mpa=SIGMA_MAX_MPA, figures=False, reserve_actuators=False,
                         posture_compliance_deg=compliance_deg)
    inputs = write_reference_subject(out / "input", voxel_mm=VOXEL_MM)
    pm = build_patient_model(inputs, options, timings={})
    base = Variant(pm, tuple(required_cases(m)), options)
    d = diagnose(m, base, effects, n_bootstrap=20 if quick else 200, seed=0)
    write_report(d, out, command=f"bench diagnosis_wilke (sigma_max {SIGMA_MAX_MPA} MPa, posture compliance "
                 f"{compliance_deg:g} deg)", figures=False)
    wall = time.perf_counter() - t0
    last = d.combination[-1] if d.combination else None
    return {
        "sigma_max_mpa": SIGMA_MAX_MPA, "voxel_mm": VOXEL_MM, "posture_compliance_deg": compliance_deg,
        "wall_s": wall, "out_dir": str(out), "not_solved_cases": list(d.not_solved_cases),
        "baseline_rmse_pct": d.baseline_rmse_pct, "baseline_max_abs_deviation_pct": d.baseline_maxdev_pct,
        "attributed": list(d.attributed),
        "magnitudes": list(last.magnitude) if last else [],
        "magnitude_ci68": [list(c) for c in last.magnitude_ci] if last else [],
        "plausible": list(last.plausible) if last else [],
        "heldout_loco_rmse_pct": last.heldout_rmse_after_pct if last else d.baseline_rmse_pct,
        "heldout_loco_max_abs_deviation_pct": last.heldout_maxdev_after_pct if last else d.baseline_maxdev_pct,
        "heldout_study_rmse_pct": last.study_heldout_rmse_after_pct if last else float("nan"),
        "heldout_study_max_abs_deviation_pct": last.study_heldout_maxdev_after_pct if last else float("nan"),
        "verified_combination": d.verified,
        "localisation_levels": d.localisation.levels,
        "localisation_features": {k: {kk: v.get(kk) for kk in ("slope_pct_per_unit", "slope_ci68", "pearson_r", "testable")}
                                  for k, v in d.localisation.features.items()},
        "ranking": [{"effect": f.names[0], "magnitude": f.magnitude[0], "magnitude_ci68": list(f.magnitude_ci[0]),
                     "plausible": f.plausible[0], "heldout_rmse_after_pct": f.heldout_rmse_after_pct,
                     "heldout_maxdev_after_pct": f.heldout_maxdev_after_pct,
                     "study_heldout_maxdev_after_pct": f.study_heldout_maxdev_after_pct, "attributed": f.attributed}
                    for f in d.ranking],
        "collinear": [list(c) for c in d.collinear],
        "goal": {"heldout_max_abs_deviation_pct": "<= 10"},
    }


def run(quick: bool) -> dict:
    from diagnosis.blindcheck import POSTURE_COMPLIANCE_DEG

    out = Path(os.environ.get("LUMBARLOAD_BENCH_DIR") or tempfile.mkdtemp(prefix="bench_diagnosis_wilke_"))
    result = _diagnose(quick, out / "prescribed", 0.0)
    result["with_posture_compliance"] = _diagnose(quick, out / "compliance", POSTURE_COMPLIANCE_DEG)
    return result
