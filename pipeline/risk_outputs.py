"""The factor-of-risk outputs of one run (``risk.patient_risk``): risk.csv, bmd_calibration.csv and risk.png.

The bone is measured on the patient's own CT; a ``--generic`` run (the default phantom's bone scaled to the
patient) and a run without CT intensities write the tables without rows and say so in a flag.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from lumbarload.landmarks.types import PatientRecord
from lumbarload.pipeline.figure_worker import FigureQueue
from lumbarload.pipeline.figures import plot_risk
from lumbarload.pipeline.outputs import write_risk_tables
from lumbarload.pipeline.results import LoadCaseResult
from lumbarload.risk.factor import patient_risk
from lumbarload.risk.report import risk_rows

#: Flag of a run whose bone is not the patient's (``--generic``) or whose CT has no intensities.
NO_BONE_FLAG = "factor of risk: not computed (no bone density of the patient's own CT in this run)"


def compressions_by_case(results: Sequence[LoadCaseResult]) -> dict[str, dict[str, float]]:
    """``case -> disc level -> compression N`` of the solved cases (empty for an unsolved case)."""
    return {r.load_case.name: ({j.level: j.compression_n for j in r.joints} if r.ok else {}) for r in results}


def write_risk_outputs(out_dir: Path, patient_id: str, pm, results: Sequence[LoadCaseResult],
                       disc_levels: Sequence[str], record: PatientRecord | None, *, figures: bool,
                       generic: bool, figure_queue: FigureQueue) -> tuple[str, ...]:
    """Compute the patient's factor of risk and write its tables into ``out_dir``; returns the run's risk flags.

    risk.png (``figures``) is queued in ``figure_queue`` and written by its ``write_to``.
    """
    images = pm.images
    if generic or pm.landmarks is None or getattr(images, "ct_hu", None) is None:
        write_risk_tables(out_dir, patient_id, None)
        return (NO_BONE_FLAG,)
    risk = patient_risk(images, pm.landmarks, compressions_by_case(results), disc_levels=disc_levels,
                        record=record)
    write_risk_tables(out_dir, patient_id, risk)
    if figures:
        figure_queue.submit("risk.png", plot_risk, risk_rows(patient_id, risk), patient_id=patient_id)
    return risk.flags
