"""Mechanics of one patient: model building and the load-case loop (pose -> inverse dynamics -> passive
moments -> muscle forces -> joint loads), adapting the musclemodel and solvers APIs to ``pipeline.results``.
"""

from __future__ import annotations

from landmarks.labels import LUMBAR_JOINTS

#: Levels written to loads.csv, superior to inferior.
LEVELS: tuple[str, ...] = LUMBAR_JOINTS


def build_patient_spine_model(images, landmarks, masses, options):
    """Muscles, ligaments and the multibody model of one patient."""
    from pipeline.run import StageUnavailableError

    raise StageUnavailableError("musclemodel.model.build_model is not available yet")


def solve_load_cases(pm, cases, options, *, progress=None):
    """Every load case of one patient -> ``LoadCaseResult`` (infeasible cases recorded, not raised)."""
    from pipeline.run import StageUnavailableError

    raise StageUnavailableError("the load-case mechanics (musclemodel.posture/dynamics) are not available yet")


def write_model_files(out_dir, pm) -> list[str]:
    """model.urdf and model.osim; returns flags for files that could not be written."""
    return ["model.urdf/model.osim not written: musclemodel.export not available yet"]


def posture_geometries(pm, results) -> list[dict]:
    """Model-frame geometry of each solved posture for ``figures.plot_postures``."""
    return []
