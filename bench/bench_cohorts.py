"""Cohort throughput: N default phantoms, all catalogue load cases, 1 and 2 workers, local pool and Dask.

Reports, per executor (local pool, Dask LocalCluster) and worker count: patients per minute end to end
(executor start-up and aggregation included) and in the steady state (first patient start to last patient
end), the speed-up of 2 workers over 1 (target >= 1.7) and the scaling efficiency (speed-up / 2), a
per-stage timing breakdown, the CPU time per patient (user + sys of the worker processes from
``getrusage(RUSAGE_CHILDREN)``, and per patient from the outcomes) and the projected wall time of 1000
patients on 2 cores (target <= 4 h), both as measured and CPU-bound (what an idle 2-core machine gives).

The machine is shared with other engineers' test runs, so the runs are interleaved (1, 2, 2, 1 workers per
repeat, alternating the executors), the 1-minute load average is recorded before and after every run and
a warning is added when the machine was busy; a calibration kernel (pure CPU, no I/O) run in 1 and in 2
processes at the start and the end gives the speed-up this machine allowed at that moment.

Every run starts from an empty output folder (no resume). The N manifest rows point to one written default
phantom (the patients are identical, so the per-patient cost is the same; the fingerprint still hashes
every patient's inputs); phantom generation is outside the timed region.

Environment:
``LUMBARLOAD_BENCH_COHORT_N`` overrides N (default 100, quick 8);
``LUMBARLOAD_BENCH_COHORT_REPEATS`` the interleaved repeats (default 1, quick 2);
``LUMBARLOAD_BENCH_COHORT_CONFIGS`` runs only some configurations (comma-separated of ``pool_w1``,
``pool_w2``, ``dask_local_w1``, ``dask_local_w2``): with ``LUMBARLOAD_BENCH_COHORT_RESUME=1`` the runs already
in ``bench/results/cohorts.partial-n<N>.json`` are reused, so the 100-patient benchmark can be run
in chunks (each finished run is saved there at once);
``LUMBARLOAD_BENCH_COHORT_FIGURES=1`` keeps the per-patient PNG figures (default off, as for a cohort).
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from lumbarload.cohorts.manifest import read_manifest
from lumbarload.cohorts.runner import run_cohort
from lumbarload.pipeline.run import RunOptions, default_inputs

logger = logging.getLogger(__name__)

PROJECTED_PATIENTS = 1000
TARGET_SPEEDUP = 1.7
TARGET_HOURS = 4.0
CORES = 2
#: A 1-minute load average above this at the start of a run means other work shared the machine.
BUSY_LOAD_AVERAGE = 0.5
#: Iterations of the calibration kernel (about 0.4 s of one core).
CALIBRATION_ITERATIONS = 6_000_000
CONFIGS: dict[str, tuple[str | None, int]] = {
    "pool_w1": (None, 1),
    "pool_w2": (None, 2),
    "dask_local_w1": ("local", 1),
    "dask_local_w2": ("local", 2),
}
EXECUTORS = ("pool", "dask_local")
RESULTS_DIR = Path(__file__).parent / "results"


def _write_manifest(root: Path, n: int) -> Path:
    inputs = default_inputs(root / "phantom", patient_id="default")
    cols = ["patient_id", "ct", "masks", "subregions", "record"]
    lines = [",".join(cols)]
    for i in range(n):
        cells = [f"p{i:04d}", inputs.ct, inputs.masks, inputs.subregions or "", inputs.record or ""]
        lines.append(",".join(str(c) for c in cells))
    path = root / "manifest.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def _cpu_kernel(iterations: int) -> float:
    """Pure-Python integer loop; returns its wall time in seconds."""
    t0 = time.perf_counter()
    acc = 0
    for i in range(iterations):
        acc += i * i % 7
    return time.perf_counter() - t0


def calibrate(iterations: int = CALIBRATION_ITERATIONS, repeats: int = 3) -> dict:
    """The speed-up this machine gives now: the kernel once in 1 process vs twice in 2 processes at once."""
    ctx = multiprocessing.get_context("spawn")
    ratios = []
    with ctx.Pool(2) as pool:
        pool.map(_cpu_kernel, [iterations // 10] * 2)  # start both processes
        for _ in range(repeats):
            t0 = time.perf_counter()
            pool.map(_cpu_kernel, [iterations])
            one = time.perf_counter() - t0
            t0 = time.perf_counter()
            pool.map(_cpu_kernel, [iterations] * 2, chunksize=1)
            two = time.perf_counter() - t0
            ratios.append(2.0 * one / two)
    return {
        "speedup_2_processes": statistics.median(ratios),
        "ratios": ratios,
        "load_average_1min": os.getloadavg()[0],
    }


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _self_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _median(values):
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def measure_run(manifest, out: Path, dask: str | None, workers: int, options, progress: bool) -> dict:
    """One cohort run from an empty folder: wall times, start-up, steady throughput, CPU, stage breakdown."""
    shutil.rmtree(out, ignore_errors=True)
    n = len(manifest.entries)
    load_before = os.getloadavg()[0]
    children0, self0 = _children_cpu_s(), _self_cpu_s()
    t0 = time.perf_counter()
    res = run_cohort(manifest, out, workers=workers, dask=dask, options=options, progress=progress)
    total = time.perf_counter() - t0
    children_cpu = _children_cpu_s() - children0
    parent_cpu = _self_cpu_s() - self0
    done = [o for o in res.outcomes if o.status == "done"]
    first_start = min((o.started_unix_s for o in done), default=res.started_unix_s)
    last_end = max((o.finished_unix_s for o in done), default=res.started_unix_s)
    steady = max(last_end - first_start, 1e-9)
    stages = sorted({k for o in done for k, _ in o.timings_s})
    busy = sum(o.duration_s for o in done)
    patients_cpu = sum(o.cpu_s for o in res.outcomes)
    shutil.rmtree(out, ignore_errors=True)
    return {
        "n_patients": n,
        "n_done": len(done),
        "n_failed": res.n_failed,
        "load_average_1min_before": load_before,
        "load_average_1min_after": os.getloadavg()[0],
        "total_s": total,
        "patients_wall_s": res.wall_time_s,
        "aggregate_s": res.aggregate_s,
        "startup_s": first_start - res.started_unix_s,
        "steady_s": steady,
        "patients_per_min": 60.0 * n / total,
        "patients_per_min_steady": 60.0 * len(done) / steady,
        "worker_utilisation": busy / (workers * res.wall_time_s) if res.wall_time_s > 0 else None,
        "median_patient_s": _median(o.duration_s for o in done),
        "median_patient_cpu_s": _median(o.cpu_s for o in done),
        "workers_cpu_s_per_patient": children_cpu / n,
        # what the workers spent outside patients (start-up: interpreter, warm imports), per worker
        "worker_startup_cpu_s": max(children_cpu - patients_cpu, 0.0) / workers,
        "parent_cpu_s": parent_cpu,
        "median_stage_s": {s: _median(o.timings().get(s) for o in done) for s in stages},
    }


def _schedule(repeats: int, wanted: list[str]) -> list[str]:
    """Interleaved order: per repeat 1, 2, 2, 1 workers, the executors alternating (pool first on even repeats)."""
    order = []
    for r in range(repeats):
        ex = EXECUTORS if r % 2 == 0 else EXECUTORS[::-1]
        seq = [f"{ex[0]}_w1", f"{ex[0]}_w2", f"{ex[1]}_w2", f"{ex[1]}_w1"]
        order += [c for c in seq if c in wanted]
    return order


def partial_file(n: int) -> Path:
    """Where the finished runs of an N-patient benchmark are saved as they finish."""
    return RESULTS_DIR / f"cohorts.partial-n{n}.json"


def _load_partial(n: int) -> dict[str, list[dict]]:
    try:
        doc = json.loads(partial_file(n).read_text())
    except (OSError, ValueError):
        return {}
    return doc.get("runs", {}) if doc.get("n_patients") == n else {}


def _save_partial(n: int, runs: dict[str, list[dict]]) -> None:
    path = partial_file(n)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"n_patients": n, "runs": runs}, indent=2, default=float))
    os.replace(tmp, path)


def summarise(runs: dict[str, list[dict]], n: int) -> dict:
    """Speed-ups, efficiencies and the 1000-patient projections from the runs of each configuration."""
    out: dict = {}
    for name in EXECUTORS:
        w1, w2 = runs.get(f"{name}_w1"), runs.get(f"{name}_w2")
        if not w1 or not w2:
            continue
        ppm1 = _median(r["patients_per_min"] for r in w1)
        ppm2 = _median(r["patients_per_min"] for r in w2)
        st1 = _median(r["patients_per_min_steady"] for r in w1)
        st2 = _median(r["patients_per_min_steady"] for r in w2)
        speedup = ppm2 / ppm1
        # 1000 patients on 2 workers: start-up and aggregation as measured (aggregation scaled with N),
        # the patients at the measured steady rate.
        startup = _median(r["startup_s"] for r in w2)
        agg_per_patient = _median(r["aggregate_s"] for r in w2) / n
        hours = (startup + PROJECTED_PATIENTS * (60.0 / st2 + agg_per_patient)) / 3600.0
        # CPU-bound: a patient's CPU time with 1 worker (no contention between workers) on 2 otherwise idle
        # cores, plus each worker's start-up CPU and the parent's serial CPU (aggregation, scheduling),
        # the latter scaled linearly with N (conservative: the figures are mostly a fixed cost).
        cpu1 = _median(r["median_patient_cpu_s"] for r in w1)
        cpu2 = _median(r["median_patient_cpu_s"] for r in w2)
        startup_cpu = _median(r["worker_startup_cpu_s"] for r in w2)
        parent_per_patient = _median(r["parent_cpu_s"] for r in w2) / n
        cpu_hours = (startup_cpu + PROJECTED_PATIENTS * (cpu1 / CORES + parent_per_patient)) / 3600.0
        out[name] = {
            "patients_per_min_w1": ppm1,
            "patients_per_min_w2": ppm2,
            "speedup_2_workers": speedup,
            "scaling_efficiency": speedup / 2.0,
            "speedup_2_workers_steady": st2 / st1,
            "scaling_efficiency_steady": st2 / st1 / 2.0,
            "median_patient_cpu_s_w1": cpu1,
            "median_patient_cpu_s_w2": cpu2,
            "cpu_per_patient_ratio_w2_over_w1": cpu2 / cpu1,
            "worker_startup_cpu_s": startup_cpu,
            "parent_cpu_s_per_patient": parent_per_patient,
            "speedup_2_workers_cpu_bound": 2.0 * cpu1 / cpu2,
            f"projected_hours_{PROJECTED_PATIENTS}_patients_2_cores_measured": hours,
            f"projected_hours_{PROJECTED_PATIENTS}_patients_2_cores_cpu_bound": cpu_hours,
            f"meets_speedup_target_{TARGET_SPEEDUP}": speedup >= TARGET_SPEEDUP,
            f"meets_speedup_target_{TARGET_SPEEDUP}_steady": st2 / st1 >= TARGET_SPEEDUP,
            f"meets_time_target_{TARGET_HOURS}h": hours <= TARGET_HOURS,
        }
    return out


def run(quick: bool) -> dict:
    """Time the cohort runs; returns the runs, the speed-ups and the 1000-patient projections."""
    n = int(os.environ.get("LUMBARLOAD_BENCH_COHORT_N", 8 if quick else 100))
    repeats = int(os.environ.get("LUMBARLOAD_BENCH_COHORT_REPEATS", 2 if quick else 1))
    wanted_env = os.environ.get("LUMBARLOAD_BENCH_COHORT_CONFIGS", "")
    wanted = [c.strip() for c in wanted_env.split(",") if c.strip()] or list(CONFIGS)
    unknown = sorted(set(wanted) - set(CONFIGS))
    if unknown:
        raise ValueError(f"LUMBARLOAD_BENCH_COHORT_CONFIGS: unknown {unknown}; choose from {list(CONFIGS)}")
    resume = os.environ.get("LUMBARLOAD_BENCH_COHORT_RESUME", "0") == "1"
    figures = os.environ.get("LUMBARLOAD_BENCH_COHORT_FIGURES", "0") == "1"
    options = RunOptions(figures=figures)
    progress = not quick
    runs: dict[str, list[dict]] = _load_partial(n) if resume else {}
    results: dict = {
        "n_patients": n,
        "repeats": repeats,
        "load_cases": "all (catalogue)",
        "patient_figures": figures,
        "load_average_1min_at_start": os.getloadavg()[0],
        "calibration_at_start": calibrate(),
    }
    root = Path(tempfile.mkdtemp(prefix="bench_cohorts_"))
    try:
        manifest = read_manifest(_write_manifest(root, n))
        todo = []
        already = {key: len(rs) for key, rs in runs.items()}  # saved runs (resume) count against the schedule
        for key in _schedule(repeats, wanted):
            if already.get(key, 0) > 0:
                already[key] -= 1
            else:
                todo.append(key)
        t_bench = time.perf_counter()
        for i, key in enumerate(todo):
            dask, workers = CONFIGS[key]
            print(f"bench cohorts: run {i + 1}/{len(todo)}: {key}, {n} patients", file=sys.stderr, flush=True)
            r = measure_run(manifest, root / f"out_{key}", dask, workers, options, progress)
            runs.setdefault(key, []).append(r)
            _save_partial(n, runs)
            elapsed = time.perf_counter() - t_bench
            print(
                f"bench cohorts: {key}: {r['patients_per_min']:.1f} patients/min "
                f"({r['patients_per_min_steady']:.1f} steady), load {r['load_average_1min_before']:.2f}->"
                f"{r['load_average_1min_after']:.2f}; {elapsed / 60:.1f} min so far, about "
                f"{elapsed / (i + 1) * (len(todo) - i - 1) / 60:.1f} min to go",
                file=sys.stderr,
                flush=True,
            )
    finally:
        shutil.rmtree(root, ignore_errors=True)
    results["runs"] = runs
    results["summary"] = summarise(runs, n)
    results["calibration_at_end"] = calibrate()
    results["load_average_1min_at_end"] = os.getloadavg()[0]
    loads = [r["load_average_1min_before"] for rs in runs.values() for r in rs]
    busy = max(loads, default=0.0) > BUSY_LOAD_AVERAGE
    ceiling = min(
        results["calibration_at_start"]["speedup_2_processes"],
        results["calibration_at_end"]["speedup_2_processes"],
    )
    results["machine_busy"] = busy
    if busy or ceiling < TARGET_SPEEDUP:
        results["warning"] = (
            f"the machine was busy (1-min load average up to {max(loads, default=0.0):.2f} before a run; "
            f"calibration kernel speed-up with 2 processes {ceiling:.2f}): wall-clock speed-ups understate an "
            "idle machine; see the CPU-bound projection and cpu_per_patient_ratio_w2_over_w1"
        )
        print(f"bench cohorts: WARNING: {results['warning']}", file=sys.stderr, flush=True)
    return results
