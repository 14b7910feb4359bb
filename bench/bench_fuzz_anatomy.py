"""Every transitional anatomy x field of view x orientation through the issue-9 property (tests/faults).

The random phantoms of ``bench_fuzz`` are drawn by hypothesis and may miss a combination (a derandomised run
of 30 drew no T13); this grid runs each one: transitional ``none``/L6/T13/sacralised L5, abdomen (top at
T10, and cut through T12) or trunk field of view, RAS and PIR orientation, 2.5 mm voxels. Each phantom must
succeed with every solved case's residual <= 1e-6 N m or raise a documented error
(``tests.support.phantoms.check_one_phantom``). ``python -m bench fuzz_anatomy`` (``--quick``: RAS only).
"""

from __future__ import annotations

import itertools
import tempfile
import time
from collections import Counter
from pathlib import Path

from lumbarload import phantom
from tests.support.phantoms import check_one_phantom

TRANSITIONAL = ("none", "L6", "T13", "sacralized_L5")
FIELDS = (("abdomen", None), ("abdomen", "T12"), ("trunk", None))
ORIENTATIONS = {"quick": ("RAS",), "full": ("RAS", "PIR")}
VOXEL_MM = 2.5


def run(quick: bool) -> dict:
    """Outcome per combination, counts and the time (see the module docstring)."""
    outcomes: dict[str, str] = {}
    t0 = time.perf_counter()
    for transitional, (fov, top), orientation in itertools.product(
            TRANSITIONAL, FIELDS, ORIENTATIONS["quick" if quick else "full"]):
        params = phantom.default_params().replace(
            voxel_size_mm=(VOXEL_MM,) * 3, orientation=orientation, transitional=transitional,
            field_of_view=fov, top_vertebra=top)
        key = f"{transitional}|{fov}{'-' + top if top else ''}|{orientation}"
        with tempfile.TemporaryDirectory() as d:
            try:
                outcomes[key] = check_one_phantom(params, Path(d))
            except Exception as exc:  # a benchmark counting property failures
                outcomes[key] = f"FAILED: {type(exc).__name__}: {str(exc)[:300]}"
    return {"cases": len(outcomes), "time_s": time.perf_counter() - t0,
            "counts": dict(Counter(v.split(":")[0] for v in outcomes.values())), "outcomes": outcomes}
