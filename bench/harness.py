"""Benchmark harness: machine facts, medians over repeats, interleaved comparisons, JSON results.

A benchmark module ``bench/bench_<name>.py`` defines ``run(quick: bool) -> dict`` returning its results
(numbers with units in the keys). ``python -m bench [NAME ...] [--quick]`` runs them and writes
``bench/results/<name>.json`` holding ``machine`` (cores, CPU model, library versions) and ``results``.
Comparisons of alternatives run them in the same process, interleaved, via ``interleaved()``, and report
ratios, because this machine is noisy.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import resource
import statistics
import time
from collections.abc import Callable, Mapping
from pathlib import Path

RESULTS_DIR = Path(__file__).parent / "results"
_LIBRARIES = ("numpy", "scipy", "nibabel", "SimpleITK", "scikit-image", "pin", "cvxpy", "clarabel",
              "pandas", "pyarrow", "dask", "distributed", "tptbox")


def machine_info() -> dict:
    """Cores, CPU model, Python and library versions of this machine."""
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = {}
    for lib in _LIBRARIES:
        try:
            versions[lib] = importlib.metadata.version(lib)
        except importlib.metadata.PackageNotFoundError:
            versions[lib] = None
    return {
        "cores": os.cpu_count(),
        "cpu_model": cpu,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "libraries": versions,
    }


def median_time_s(fn: Callable[[], object], *, repeats: int = 5, warmup: int = 1) -> dict:
    """Median, min and max wall time of ``fn()`` over ``repeats`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "repeats": repeats}


def interleaved(alternatives: Mapping[str, Callable[[], object]], *, repeats: int = 5, warmup: int = 1) -> dict:
    """Time several alternatives round-robin in one process; medians per alternative and ratios to the first.

    Returns ``{"median_s": {name: s}, "ratio_to_<first>": {name: median/median_first}}``.
    """
    names = list(alternatives)
    for _ in range(warmup):
        for n in names:
            alternatives[n]()
    times: dict[str, list[float]] = {n: [] for n in names}
    for _ in range(repeats):
        for n in names:
            t0 = time.perf_counter()
            alternatives[n]()
            times[n].append(time.perf_counter() - t0)
    med = {n: statistics.median(t) for n, t in times.items()}
    first = names[0]
    return {"median_s": med, f"ratio_to_{first}": {n: med[n] / med[first] for n in names}, "repeats": repeats}


def peak_rss_mb() -> float:
    """Peak resident memory of this process (and waited-for children excluded) in MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def write_result(name: str, results: dict) -> Path:
    """Write ``bench/results/<name>.json`` with machine info and a timestamp; returns the path."""
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    path = RESULTS_DIR / f"{name}.json"
    payload = {
        "benchmark": name,
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": machine_info(),
        "results": results,
    }
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(payload, indent=2, default=float))
    os.replace(tmp, path)
    return path
