"""Generic (population-average) geometry scaled to a patient's height and mass, for ``run --generic``.

The generic subject is the default phantom (``phantom.default_params()``: lordosis 40 deg, no scoliosis,
average vertebra size at 1.75 m) with the patient's sex, height and body mass; the vertebra size scales
with height / 1.75 m (clipped to the phantom's 0.7-1.3 range). Comparing ``run`` and ``run --generic`` on
the same patient shows what the individual spine geometry and tissue distribution change.
"""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)

#: Height of the default phantom's vertebra size (``vertebra_scale = 1``), m.
REFERENCE_HEIGHT_M = 1.75
VERTEBRA_SCALE_RANGE = (0.7, 1.3)


def scaled_params(*, sex: str | None, height_m: float | None, body_mass_kg: float | None, voxel_mm: float | None = None):
    """Phantom parameters of the default phantom scaled to this sex, height and mass (None = default)."""
    from lumbarload.phantom import default_params

    p = default_params()
    changes: dict[str, object] = {}
    if sex is not None:
        changes["sex"] = sex
    if height_m is not None:
        changes["height_m"] = float(height_m)
        lo, hi = VERTEBRA_SCALE_RANGE
        changes["vertebra_scale"] = min(hi, max(lo, float(height_m) / REFERENCE_HEIGHT_M))
    if body_mass_kg is not None:
        changes["body_mass_kg"] = float(body_mass_kg)
    if voxel_mm is not None:
        changes["voxel_size_mm"] = (float(voxel_mm),) * 3
    return p.replace(**changes) if changes else p


def write_scaled_phantom(
    input_dir: str | Path,
    *,
    patient_id: str,
    sex: str | None,
    height_m: float | None,
    body_mass_kg: float | None,
    voxel_mm: float | None = None,
):
    """Write the scaled default phantom into ``input_dir``; returns its ``PatientInputs`` (VerSe masks)."""
    from lumbarload.pipeline.run import _inputs_from_phantom_files, _require

    params = scaled_params(sex=sex, height_m=height_m, body_mass_kg=body_mass_kg, voxel_mm=voxel_mm)
    generate_phantom = _require("lumbarload.phantom", "generate_phantom")
    write_phantom = _require("lumbarload.phantom", "write_phantom")
    files = write_phantom(generate_phantom(params), Path(input_dir))
    return _inputs_from_phantom_files(files, patient_id)


def generic_patient_model(inputs, options, *, timings: dict[str, float], progress=None):
    """The generic subject's ``PatientModel`` for a patient: its sex, height and mass on average geometry.

    Sex, height and mass come from the record and overrides; what is missing is taken from the patient's
    own CT (segment masses: body mass estimated from the visible torso), which costs one landmark and mass
    pass over the patient's images.
    """
    from dataclasses import replace

    from lumbarload.pipeline.run import PatientInputs, _stage, build_patient_model, resolve_record

    with _stage("load_inputs", timings, progress, "patient record for the generic geometry"):
        record = resolve_record(inputs)
    sex, height, mass = record.sex, record.height_m, record.body_mass_kg
    flags = []
    if height is None or mass is None:
        own = build_patient_model(inputs, options, timings=timings, progress=progress, with_model=False)
        height = height if height is not None else own.masses.height_m
        mass = mass if mass is not None else own.masses.body_mass_kg
        flags.append(f"generic: height/mass from the patient's CT ({own.masses.body_mass_source})")
    with tempfile.TemporaryDirectory(prefix="lumbarload_generic_") as tmp:
        with _stage("load_inputs", timings, progress, "writing the generic phantom"):
            g = write_scaled_phantom(tmp, patient_id=inputs.patient_id, sex=sex, height_m=height, body_mass_kg=mass,
                                     voxel_mm=options.generic_voxel_mm)
            g = PatientInputs(**{**g.__dict__, "sex": sex, "height_m": height, "body_mass_kg": mass})
        pm = build_patient_model(g, options, timings=timings, progress=progress)
    flags.append(
        f"generic geometry: default phantom scaled to sex={sex or 'default'}, height_m={height}, body_mass_kg={mass}"
    )
    return replace(pm, flags=(*pm.flags, *flags))
