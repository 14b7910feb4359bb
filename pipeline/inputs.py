"""``PatientInputs``: the files of one patient, and those of a written phantom."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lumbarload.phantom import PhantomFiles


@dataclass(frozen=True)
class PatientInputs:
    """Files of one patient and optional record overrides (None = take from the record or the CT)."""

    patient_id: str
    ct: Path | None
    masks: Path
    subregions: Path | None = None
    record: Path | None = None
    convention: str | None = None
    sex: str | None = None
    height_m: float | None = None
    body_mass_kg: float | None = None
    age: float | None = None


def inputs_from_phantom_files(files: PhantomFiles, patient_id: str, *, convention: str = "verse") -> PatientInputs:
    """``PatientInputs`` of a written phantom in one of its mask conventions."""
    masks = {
        "verse": files.verse_vertebrae,
        "totalseg_folder": files.totalseg_dir,
        "totalseg_multilabel": files.totalseg_multilabel,
    }[convention]
    return PatientInputs(
        patient_id=patient_id,
        ct=Path(files.ct),
        masks=Path(masks),
        subregions=Path(files.verse_subregions) if convention == "verse" else None,
        record=Path(files.record),
    )
