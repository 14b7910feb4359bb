"""Blank cells of a measurements file: a blank text column is refused naming the row and the column; a blank
study_id means the subject is the study; only an empty cell is blank ('NA' is text)."""

import pandas as pd
import pytest

from lumbarload.diagnosis.measurements import (
    FILL_FIX,
    MEASUREMENT_COLUMNS,
    MeasurementError,
    read_measurements,
    study_keys,
    validate_table,
)
from tests.diagnosis.test_measurement_input import HEADER, STANDING, _write
from tests.diagnosis.test_measurements import _row

pytestmark = pytest.mark.evidence("contract")


def test_a_blank_source_is_refused_naming_the_row_not_read_as_nan(tmp_path):
    """Old code: the empty cell was kept as the source NaN, accepted on its own (printed 'nan' in messages and
    the report), and two such rows of one trial were refused as 'the measurement of row 2 (..., source nan) again'."""
    p = _write(tmp_path, HEADER + STANDING + "s,flexion_10,L4_L5,compression_N,700,70,absolute,\n")
    with pytest.raises(MeasurementError) as exc:
        read_measurements(p)
    assert str(exc.value) == f"{p}: row 3: source is blank. Fix: {FILL_FIX['source']}"
    p = _write(tmp_path, HEADER + STANDING + "s,flexion_10,L4_L5,compression_N,700,70,absolute,  \n")
    with pytest.raises(MeasurementError, match=r": row 3: source is blank"):
        read_measurements(p)


@pytest.mark.parametrize("column", [c for c in MEASUREMENT_COLUMNS if c in FILL_FIX])
@pytest.mark.parametrize("blank", [None, float("nan"), "", " \t"])
def test_every_text_column_must_be_filled(column, blank):
    rows = [_row(), _row(**{"load_case": "flexion_10", "value": 700.0, column: blank})]
    with pytest.raises(MeasurementError) as exc:
        validate_table(pd.DataFrame(rows), "m.csv")
    assert str(exc.value) == f"m.csv: row 3: {column} is blank. Fix: {FILL_FIX[column]}"


def test_na_is_text_not_a_blank_cell(tmp_path):
    """pandas reads NA, n/a and nan as missing by default: a source 'n/a' or a subject 'NA' would have become 'nan'."""
    p = _write(tmp_path, HEADER + "NA,standing,L4_L5,compression_N,500,50,absolute,n/a\n"
               "NA,flexion_10,L4_L5,compression_N,700,70,absolute,NA\n")
    t = read_measurements(p).table
    assert list(t["subject_id"]) == ["NA", "NA"] and list(t["source"]) == ["n/a", "NA"]
    p = _write(tmp_path, HEADER + "s,standing,L4_L5,compression_N,NA,50,absolute,a\n")
    with pytest.raises(MeasurementError, match=r"row 2: value 'NA' / sd 50 not numbers"):
        read_measurements(p)


def test_a_blank_study_id_cell_falls_back_to_the_subject(tmp_path):
    p = _write(tmp_path, HEADER.replace("source\n", "source,study_id\n") + "s,standing,L4_L5,compression_N,500,50,absolute,a,S1\n"
               "t,flexion_10,L4_L5,compression_N,700,70,absolute,b,\n" "u,flexion_20,L4_L5,compression_N,800,80,absolute,c, \n")
    m = read_measurements(p)
    assert study_keys(m.table) == ("S1", "t", "u") and list(m.table["study_id"]) == ["S1", "t", "u"]
