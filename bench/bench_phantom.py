"""Phantom generation time and size on disk: the default phantom (1.5 mm) and the same anatomy at 1.0 mm.

Targets (issue 2, item 4): default phantom under 5 s to generate and under 20 MB on disk.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

from bench.harness import median_time_s, peak_rss_mb
from lumbarload.phantom import default_params, generate_phantom, write_phantom


def _size_mb(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6


def _case(params, repeats: int) -> dict:
    timing = median_time_s(lambda: generate_phantom(params), repeats=repeats, warmup=0)
    ph = generate_phantom(params)
    out = Path(tempfile.mkdtemp(prefix="bench_phantom_"))
    try:
        t0 = time.perf_counter()
        write_phantom(ph, out)
        write_s = time.perf_counter() - t0
        size = _size_mb(out)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return {
        "shape": list(ph.shape),
        "n_voxels": int(ph.ct_hu.size),
        "generate_median_s": timing["median_s"],
        "generate_min_s": timing["min_s"],
        "write_s": write_s,
        "size_on_disk_mb": size,
    }


def run(quick: bool) -> dict:
    """Generation and write times (s) and size on disk (MB) at 1.5 mm (default) and 1.0 mm."""
    base = default_params()
    results = {"default_1p5mm": _case(base, repeats=1 if quick else 3)}
    results["default_1p5mm"]["target_generate_s"] = 5.0
    results["default_1p5mm"]["target_size_mb"] = 20.0
    results["iso_1p0mm"] = _case(base.replace(voxel_size_mm=(1.0, 1.0, 1.0)), repeats=1)
    results["peak_rss_mb"] = peak_rss_mb()
    return results
