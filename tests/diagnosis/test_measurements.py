"""Measurements format: the bundled file is the conversion of pipeline/data/invivo_reference.csv; bad rows refused."""

import numpy as np
import pandas as pd
import pytest

from diagnosis.measurements import (
    MEASUREMENT_COLUMNS,
    MeasurementError,
    bundled_measurements,
    from_invivo_reference,
    read_measurements,
    validate_table,
    write_measurements,
)
from diagnosis.model import observations


def test_bundled_file_is_the_conversion_of_the_pipeline_reference():
    a = bundled_measurements().table
    b = from_invivo_reference().table
    pd.testing.assert_frame_equal(a.reset_index(drop=True), b.reset_index(drop=True), check_dtype=False)


def test_idp_rows_normalise_to_the_standing_idp():
    obs = observations(bundled_measurements())
    rows = obs.rows
    idp = obs.value[(rows["quantity"] == "idp_MPa").to_numpy() & (rows["load_case"] == "standing_flexed_40").to_numpy()]
    assert idp == pytest.approx([1.1 / 0.5])
    assert "standing" not in set(obs.case)  # the normalisation reference is not a comparison


def _row(**kw):
    r = {"subject_id": "s", "load_case": "standing", "level": "L4_L5", "quantity": "compression_N", "value": 500.0,
         "sd": 50.0, "normalisation": "absolute", "source": "test"}
    r.update(kw)
    return r


@pytest.mark.parametrize("bad", [
    {"quantity": "torque"}, {"sd": 0.0}, {"sd": -1.0}, {"value": float("nan")}, {"level": "C3_C4"},
    {"normalisation": "max"}, {"quantity": "ratio_to_standing", "normalisation": "absolute"},
])
def test_bad_rows_are_refused(bad):
    with pytest.raises(MeasurementError):
        validate_table(pd.DataFrame([_row(**bad)]))


def test_standing_normalisation_needs_a_standing_row():
    with pytest.raises(MeasurementError, match="standing"):
        validate_table(pd.DataFrame([_row(load_case="flexion_10", normalisation="standing")]))


def test_missing_column_and_file(tmp_path):
    with pytest.raises(MeasurementError, match="missing column"):
        validate_table(pd.DataFrame([{k: v for k, v in _row().items() if k != "sd"}]))
    with pytest.raises(MeasurementError, match="not found"):
        read_measurements(tmp_path / "nope.csv")


def test_round_trip(tmp_path):
    m = validate_table(pd.DataFrame([_row(), _row(load_case="flexion_10", value=700.0, level="L4-L5")]))
    p = write_measurements(m, tmp_path / "m.csv", header="test")
    back = read_measurements(p)
    assert list(back.table.columns) == list(MEASUREMENT_COLUMNS)
    assert np.allclose(back.table["value"], [500.0, 700.0])
    assert list(back.table["level"]) == ["L4_L5", "L4_L5"]
