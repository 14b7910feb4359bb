"""Longer fuzz and property runs of issue 9 (tests/faults), reporting statistics instead of stopping.

For each file loader: hypothesis-generated inputs (the strategies of ``tests/faults/test_fuzz.py``,
derandomised), the number of cases tried, the time, the outcome counts (``ok`` or the ``BadInputError``
class) and the crashes (any other exception or a hang) with one example message each. Then random phantoms
(``tests/faults/test_property.py``): outcome counts (also per transitional anatomy and field of view), failures
of the property (residual above 1e-6 N m or an undocumented error) and the time per phantom.
"""

from __future__ import annotations

import gzip
import tempfile
import time
from collections import Counter
from functools import partial
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lumbarload.cohorts.manifest import read_manifest
from lumbarload.landmarks.record import load_record
from lumbarload.pipeline.loadcases import load_catalogue
from tests.support.fuzz import (
    csv_documents,
    fuzz_dicom_folder,
    fuzz_nifti_file,
    fuzz_text_file,
    nifti_files,
    toml_documents,
)
from tests.support.phantoms import check_one_phantom, phantom_params

FUZZ_CASES = {"quick": 200, "full": 2000}
PHANTOM_CASES = {"quick": 3, "full": 30}


def _collect(strategy, body, n: int) -> dict:
    """Run ``body`` on ``n`` generated values; count outcomes and crashes without stopping."""
    outcomes: Counter[str] = Counter()
    crashes: Counter[str] = Counter()
    examples: dict[str, str] = {}

    @settings(max_examples=n, derandomize=True, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(strategy)
    def run(value):
        try:
            outcomes[body(value)] += 1
        except Exception as exc:  # a benchmark counting crashes, not library code
            key = type(exc).__name__
            crashes[key] += 1
            examples.setdefault(key, str(exc)[:300])

    t0 = time.perf_counter()
    run()
    total = sum(outcomes.values()) + sum(crashes.values())
    return {"cases": total, "time_s": time.perf_counter() - t0, "outcomes": dict(outcomes),
            "crashes": dict(crashes), "crash_examples": examples}


def _dicom_body(blobs) -> str:
    """Outcome of ``read_ct`` on ``blobs`` as ``.dcm`` files behind a valid preamble."""
    return fuzz_dicom_folder(blobs, preamble=True)


def _phantoms(n: int) -> dict:
    outcomes: Counter[str] = Counter()
    by_anatomy: Counter[str] = Counter()
    failures: list[str] = []
    times: list[float] = []

    @settings(max_examples=n, derandomize=True, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(phantom_params())
    def run(params):
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as d:
            try:
                outcome = check_one_phantom(params, Path(d))
            except Exception as exc:  # counting property failures
                outcome = "FAILED"
                failures.append(f"{type(exc).__name__}: {str(exc)[:400]} ({params})")
        outcomes[outcome] += 1
        fov = params.field_of_view if params.top_vertebra is None else f"{params.field_of_view}-{params.top_vertebra}"
        by_anatomy[f"transitional={params.transitional}|fov={fov}|{outcome}"] += 1
        times.append(time.perf_counter() - t0)

    t0 = time.perf_counter()
    run()
    return {"cases": len(times), "time_s": time.perf_counter() - t0,
            "median_s_per_phantom": sorted(times)[len(times) // 2] if times else None,
            "outcomes": dict(outcomes), "by_anatomy": dict(sorted(by_anatomy.items())), "failures": failures}


def run(quick: bool) -> dict:
    """Fuzz statistics per loader and the random-phantom property statistics."""
    n = FUZZ_CASES["quick" if quick else "full"]
    out = {
        "nifti_headers": _collect(nifti_files(), fuzz_nifti_file, n),
        "nifti_arbitrary_bytes": _collect(
            st.tuples(st.binary(max_size=2048), st.booleans()).map(
                lambda bg: (gzip.compress(bg[0], mtime=0), ".nii.gz") if bg[1] else (bg[0], ".nii")),
            fuzz_nifti_file, n),
        "record_toml": _collect(toml_documents(), partial(fuzz_text_file, suffix=".toml", loader=load_record), n),
        "record_csv": _collect(csv_documents(), partial(fuzz_text_file, suffix=".csv", loader=load_record), n),
        "load_case_catalogue": _collect(toml_documents(), partial(fuzz_text_file, suffix=".toml", loader=load_catalogue), n),
        "cohort_manifest": _collect(csv_documents(), partial(fuzz_text_file, suffix=".csv", loader=read_manifest), n),
        "dicom_folder": _collect(st.lists(st.binary(max_size=600), min_size=1, max_size=3), _dicom_body,
                                 max(n // 10, 20)),
    }
    out["random_phantoms"] = _phantoms(PHANTOM_CASES["quick" if quick else "full"])
    return out
