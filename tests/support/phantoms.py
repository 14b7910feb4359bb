"""Random phantoms and the pipeline property they must satisfy, shared by ``tests/faults`` and ``bench/``.

``check_one_phantom`` runs one phantom through ``run_patient``: it succeeds with every muscle-only load case
in equilibrium within ``MAX_RESIDUAL_N_M`` (and the residual of a reserve case equal to its reserve moment),
or stops with a documented bad-input error (exit code 2, a class named in docs/errors.md).
"""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import nibabel as nib
import numpy as np
import pandas as pd
from hypothesis import strategies as st

from lumbarload import phantom
from lumbarload.pipeline.inputs import PatientInputs
from lumbarload.pipeline.mechanics import FORCE_STATUSES, RESERVE_STATUS
from lumbarload.pipeline.run import RunOptions, run_patient
from lumbarload.pipeline.stages import PatientFailure

MAX_RESIDUAL_N_M = 1e-6
#: Load cases every property phantom is solved for.
PROPERTY_LOAD_CASES = "standing,flexion_20"
DOCS = Path(__file__).resolve().parents[2] / "docs" / "errors.md"

#: All 48 orientations: one code of each axis pair, in any order.
ORIENTATIONS = tuple("".join(p) for axes in itertools.product("RL", "AP", "SI")
                     for p in itertools.permutations(axes))
#: Transitional anatomies drawn.
TRANSITIONAL = ("none", "L6", "T13", "sacralized_L5")


def documented_errors() -> set[str]:
    """Error class names the catalogue documents (``...Error`` words in docs/errors.md)."""
    return set(re.findall(r"\b([A-Z][A-Za-z]+Error)\b", DOCS.read_text(encoding="utf-8")))


@st.composite
def phantom_params(draw):
    """Random ``PhantomParams``: voxel size, orientation, lordosis, Cobb angle, body, field of view, anatomy."""
    fov = draw(st.sampled_from(("abdomen", "abdomen", "trunk")))
    top = draw(st.sampled_from((None, "T8", "T11", "T12"))) if fov == "abdomen" else None
    return phantom.PhantomParams(
        voxel_size_mm=tuple(draw(st.sampled_from((2.0, 2.5, 3.0))) for _ in range(3)),
        orientation=draw(st.sampled_from(ORIENTATIONS)),
        lordosis_deg=draw(st.floats(10.0, 70.0)),
        cobb_deg=draw(st.sampled_from((0.0, draw(st.floats(0.0, 30.0))))),
        vertebra_scale=draw(st.floats(0.8, 1.2)),
        body_mass_kg=draw(st.floats(45.0, 130.0)),
        height_m=draw(st.floats(1.5, 2.0)),
        sex=draw(st.sampled_from(("male", "female"))),
        fat_fraction=draw(st.floats(0.1, 0.45)),
        field_of_view=fov,
        top_vertebra=top,
        arms=draw(st.sampled_from(("sides", "raised"))),
        transitional=draw(st.sampled_from(TRANSITIONAL)),
        noise_hu=draw(st.sampled_from((0.0, 20.0))),
        seed=draw(st.integers(0, 2**31 - 1)),
    )


def write_minimal_inputs(ph, folder: Path):
    """CT, VerSe vertebra and subregion masks (uncompressed, fast) and the record of a phantom."""
    folder.mkdir(parents=True, exist_ok=True)
    aff = np.asarray(ph.world_from_voxel, dtype=np.float64)
    paths = {}
    for name, arr, dtype in (("ct", ph.ct_hu, np.int16), ("vert", ph.vertebra_labels, np.uint8),
                             ("subreg", ph.subregion_labels, np.uint8)):
        img = nib.Nifti1Image(np.asarray(arr, dtype=dtype), aff)
        img.set_qform(aff, code=1)
        img.set_sform(aff, code=1)
        paths[name] = folder / f"{name}.nii"
        nib.save(img, str(paths[name]))
    p = ph.params
    record = folder / "record.toml"
    record.write_text(f'sex = "{p.sex}"\nheight_m = {p.height_m}\nbody_mass_kg = {p.body_mass_kg}\nage = {p.age}\n')
    return PatientInputs(patient_id="prop", ct=paths["ct"], masks=paths["vert"], subregions=paths["subreg"],
                         record=record)


def check_one_phantom(params, folder: Path) -> str:
    """Run one phantom; returns the outcome ("ok", "ok+reserve" (a case needed reserve moments), "ok+unsolved"
    or "refused:<ErrorClass>") or fails."""
    inputs = write_minimal_inputs(phantom.generate_phantom(params), folder / "input")
    out = folder / "out"
    try:
        run_patient(inputs, out, options=RunOptions(load_cases=PROPERTY_LOAD_CASES, figures=False))
    except PatientFailure as exc:
        assert exc.exit_code == 2, f"{params}: not a bad-input error: stage {exc.stage}: {exc}"
        assert exc.error_class in documented_errors(), f"{exc.error_class} is not in docs/errors.md: {exc}"
        assert not out.exists()
        return f"refused:{exc.error_class}"
    loads = pd.read_csv(out / "loads.csv", comment="#")
    solved = loads[loads["solver_status"].isin(FORCE_STATUSES)]
    # the residual counts tissues only: ~0 where the muscles balance alone, the reserve itself otherwise
    muscle_only = solved[solved["solver_status"] != RESERVE_STATUS]
    assert (muscle_only["equilibrium_residual_Nm"] <= MAX_RESIDUAL_N_M).all(), \
        f"{params}: residual {muscle_only['equilibrium_residual_Nm'].max():.3g} N m"
    by_case = solved.groupby("load_case")
    np.testing.assert_allclose(by_case["equilibrium_residual_Nm"].max(), by_case["reserve_moment_Nm"].max(),
                               rtol=1e-3, atol=1e-4, err_msg=f"{params}: residual is not the reserve")
    assert np.isfinite(solved["compression_N"]).all()
    unsolved = loads[~loads["solver_status"].isin(FORCE_STATUSES)]
    assert unsolved["compression_N"].isna().all()
    if not unsolved.empty:
        return "ok+unsolved"
    return "ok+reserve" if (loads["solver_status"] == RESERVE_STATUS).any() else "ok"
