"""Cohort throughput: N default phantoms, all catalogue load cases, 1 and 2 workers, local pool and Dask.

Reports patients per minute per executor and worker count, the speed-up of 2 workers over 1 (target
>= 1.7) and the projected wall time of 1000 patients on 2 cores (target <= 4 h). Every run starts from an
empty output folder (no resume). The N manifest rows point to one written default phantom (the patients
are identical, so the per-patient cost is the same; the fingerprint still hashes every patient's inputs).

Environment: ``LUMBARLOAD_BENCH_COHORT_N`` overrides N (default 100, quick 6);
``LUMBARLOAD_BENCH_COHORT_FIGURES=1`` keeps the per-patient PNG figures (default off, as for a cohort).
"""

from __future__ import annotations

import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

# The machine is shared: the 1-minute load average is recorded with every run; with other work running, the
# speed-up of 2 workers over 1 understates what an idle 2-core machine gives.
PROJECTED_PATIENTS = 1000
TARGET_SPEEDUP = 1.7
TARGET_HOURS = 4.0


def _write_manifest(root: Path, n: int) -> Path:
    from pipeline.run import default_inputs

    inputs = default_inputs(root / "phantom", patient_id="default")
    cols = ["patient_id", "ct", "masks", "subregions", "record"]
    lines = [",".join(cols)]
    for i in range(n):
        cells = [f"p{i:04d}", inputs.ct, inputs.masks, inputs.subregions or "", inputs.record or ""]
        lines.append(",".join(str(c) for c in cells))
    path = root / "manifest.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def run(quick: bool) -> dict:
    """Time the cohort runs; returns patients/min, speed-ups and the 1000-patient projection."""
    from cohorts.manifest import read_manifest
    from cohorts.runner import run_cohort
    from pipeline.run import RunOptions

    n = int(os.environ.get("LUMBARLOAD_BENCH_COHORT_N", 6 if quick else 100))
    figures = os.environ.get("LUMBARLOAD_BENCH_COHORT_FIGURES", "0") == "1"
    options = RunOptions(figures=figures)
    root = Path(tempfile.mkdtemp(prefix="bench_cohorts_"))
    results: dict = {
        "n_patients": n,
        "load_cases": "all (catalogue)",
        "patient_figures": figures,
        "load_average_1min_at_start": os.getloadavg()[0],
    }
    try:
        manifest = read_manifest(_write_manifest(root, n))
        configs = [
            ("pool", None, 1),
            ("pool", None, 2),
            ("dask_local", "local", 1),
            ("dask_local", "local", 2),
        ]
        for name, dask, workers in configs:
            out = root / f"out_{name}_{workers}"
            t0 = time.perf_counter()
            res = run_cohort(manifest, out, workers=workers, dask=dask, options=options, progress=False)
            wall = time.perf_counter() - t0
            key = f"{name}_w{workers}"
            durations = [o.duration_s for o in res.outcomes if o.status == "done"]
            cpu = [o.cpu_s for o in res.outcomes if o.status == "done"]
            results[key] = {
                "load_average_1min_after": os.getloadavg()[0],
                "wall_s": wall,
                "patients_per_min": 60.0 * n / wall,
                "n_done": res.count("done"),
                "n_failed": res.n_failed,
                "median_patient_s": statistics.median(durations) if durations else None,
                "median_patient_cpu_s": statistics.median(cpu) if cpu else None,
                "aggregate_included": True,
            }
            shutil.rmtree(out, ignore_errors=True)
        for name in ("pool", "dask_local"):
            w1, w2 = results[f"{name}_w1"], results[f"{name}_w2"]
            speedup = w2["patients_per_min"] / w1["patients_per_min"]
            hours = PROJECTED_PATIENTS / w2["patients_per_min"] / 60.0
            results[f"{name}_speedup_2_workers"] = speedup
            results[f"{name}_scaling_efficiency"] = speedup / 2.0
            results[f"{name}_projected_hours_{PROJECTED_PATIENTS}_patients_2_cores"] = hours
            results[f"{name}_meets_speedup_target_{TARGET_SPEEDUP}"] = speedup >= TARGET_SPEEDUP
            results[f"{name}_meets_time_target_{TARGET_HOURS}h"] = hours <= TARGET_HOURS
        # What an idle 2-core machine gives: single-threaded workers need median_patient_cpu_s each.
        cpu_s = statistics.median(
            results[f"{name}_w1"]["median_patient_cpu_s"] for name in ("pool", "dask_local")
        )
        idle_ppm = 2 * 60.0 / cpu_s
        results["idle_2_core_projection"] = {
            "median_patient_cpu_s": cpu_s,
            "patients_per_min": idle_ppm,
            f"hours_{PROJECTED_PATIENTS}_patients": PROJECTED_PATIENTS / idle_ppm / 60.0,
            "note": "assumes 2 single-threaded workers each get a whole core (no other load); the measured "
            "wall-clock numbers above include whatever else ran on the machine",
        }
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return results
