"""``validate`` on the reference subject and ``run --generic`` against the individual run."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from pipeline.mechanics import FORCE_STATUSES, RESERVE_STATUS
from pipeline.outputs import read_table
from pipeline.validate import load_reference, run_validation
from tests.pipeline.conftest import TEST_VOXEL_MM, run_fixture


@pytest.fixture(scope="session")
def validation(tmp_path_factory):
    out = tmp_path_factory.mktemp("validation")
    return out, run_validation(out, voxel_mm=TEST_VOXEL_MM, figures=True)


def test_validation_table_matches_reference_and_subject_loads(validation):
    out, res = validation
    ref = load_reference()
    ref = ref[ref.measure == "ratio_to_standing_pct"].set_index("load_case")
    table = res.table.set_index("load_case")
    assert set(table.index) == set(ref.index)
    np.testing.assert_allclose(table.loc[ref.index, "measured_pct"], ref["value"])
    loads = read_table(out / "subject" / "loads.csv")
    at = loads[loads.level == "L4_L5"].set_index("load_case")
    standing = at.loc["standing", "compression_N"]
    for case, row in table.iterrows():
        expect = 100.0 * at.loc[case, "compression_N"] / standing
        assert row.solver_status == at.loc[case, "solver_status"]
        if at.loc[case, "solver_status"] in FORCE_STATUSES:
            assert row.predicted_pct == pytest.approx(expect)
            assert (row.reserve_moment_Nm > 0) == (row.solver_status == RESERVE_STATUS)
        else:
            assert case in res.not_solved
    assert table.loc["standing", "predicted_pct"] == pytest.approx(100.0)
    prov = json.loads((out / "subject" / "provenance.json").read_text())
    assert prov["fingerprint"]["overrides"]["body_mass_kg"] is None  # the mass comes from the record
    record = (out / "input" / "record.toml").read_text()
    assert "body_mass_kg = 70.0" in record and 'sex = "male"' in record


def test_validation_writes_table_summary_and_figure(validation):
    out, res = validation
    csv = pd.read_csv(out / "validation.csv", comment="#")
    assert list(csv.columns[:6]) == ["load_case", "case_reference", "activity", "measured_pct", "predicted_pct",
                                     "deviation_pct"]
    summary = json.loads((out / "validation.json").read_text())
    assert summary["n_cases"] == len(res.table)
    assert (out / "validation.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_generic_geometry_removes_the_scoliosis(scoliotic_phantom, scoliotic_run, tmp_path):
    generic = run_fixture(scoliotic_phantom, tmp_path / "generic", patient_id="scol", load_cases="standing",
                          figures=False, generic=True, generic_voxel_mm=TEST_VOXEL_MM)
    g = generic.loads()
    own = scoliotic_run.loads()
    assert (g.solver_status == "optimal").all()
    g_ratio = (g.lateral_shear_N.abs() / g.compression_N).max()
    own_ratio = (own.lateral_shear_N.abs() / own.compression_N).max()
    assert g_ratio < 0.05 < own_ratio, (g_ratio, own_ratio)
    prov = json.loads((generic.out_dir / "provenance.json").read_text())
    assert prov["generic_geometry"] is True
    assert any("generic geometry" in f for f in prov["flags"])
