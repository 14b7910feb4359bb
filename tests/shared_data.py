"""Where the reference data lives: ``../shared/data`` beside the clone (as CI lays it), else /work/shared."""

from __future__ import annotations

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
_BESIDE = REPO_ROOT.parent / "shared" / "data"
SHARED_DATA = _BESIDE if _BESIDE.is_dir() else Path("/work/shared/data")
TPTBOX_SAMPLE = SHARED_DATA / "tptbox_sample_ct"
MUSCLE_REFERENCE = SHARED_DATA / "muscle_reference"
INVIVO = SHARED_DATA / "invivo"
