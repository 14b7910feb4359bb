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


# --- one observation per trial; study key from study_id / subject, never the row's source ---------------------


def test_bundled_wilke_data_are_four_trials_of_one_study():
    """The IDP from Wilke 1999's text and the ratio read from Wilke 2001's figure of the same trial are one
    observation (the more precise reading is kept); the single volunteer is one study."""
    m = bundled_measurements()
    obs = observations(m)
    assert sorted(obs.case) == sorted(["standing_flexed_40", "lifting_20kg_round_back", "standing_20kg_20cm",
                                       "standing_20kg_55cm"])
    assert len(set(obs.key)) == len(obs)
    assert len(obs.twins_dropped) == 2
    i = obs.case.index("standing_flexed_40")
    assert obs.rows["quantity"][i] == "idp_MPa" and obs.sd[i] == pytest.approx(0.05 / 0.5)
    assert m.studies == ("wilke1999_volunteer",) and obs.n_studies == 1


def test_study_id_column_is_the_study_key_and_blank_falls_back_to_the_subject():
    rows = [_row(load_case="flexion_10", source="a, fig 1", study_id="S1"),
            _row(load_case="flexion_20", source="a, fig 2", study_id="S1"),
            _row(load_case="flexion_5", subject_id="t", source="b", study_id="")]
    m = validate_table(pd.DataFrame(rows))
    assert m.study_keys == ("S1", "S1", "t")
    assert observations(m).study == ("S1", "S1", "t")
    assert validate_table(pd.DataFrame([_row(source="x"), _row(load_case="flexion_5", source="y")])).studies == ("s",)


def _fake_fit(obs):
    """A linear effect theta in [0, 2]: flexion_10 = 800 + 100 theta (wants 2), flexion_20 = 1000 + 100 theta
    (wants 0); measured 1000 N each, sd 10 N."""
    import numpy as np

    from diagnosis.attribution import ResponseSurface, fit_effects
    from diagnosis.effects import Effect
    from diagnosis.model import prediction_vector

    eff = Effect(name="fake", parameter="theta", neutral=0.0, literature_range=(0.0, 2.0), grid=(0.0, 1.0, 2.0))
    preds = tuple({("flexion_10", "L4_L5", "compression_N"): 800.0 + 100.0 * t,
                   ("flexion_20", "L4_L5", "compression_N"): 1000.0 + 100.0 * t} for t in eff.grid)
    surf = ResponseSurface(eff, np.array(eff.grid), preds)
    return fit_effects([surf], obs, prediction_vector(preds[0], obs), n_bootstrap=3, seed=0)


def test_leave_one_study_out_holds_out_the_twin_with_its_trial():
    """flexion_10 of study S1 measured twice (text and figure of one trial, different source strings), flexion_20 by
    study S2. Held out with its twin, each study is predicted from the other's theta (0 or 2): residuals of 20%,
    RMSE 20% = leave-one-case-out. Keyed by source with the twin kept (the old behaviour), the twin stays in
    training (theta 1 predicts the held-out flexion_10 within 10%), RMSE sqrt((10^2 + 10^2 + 20^2)/3) = 14.1%:
    the leak flatters the score."""
    import dataclasses

    import numpy as np

    rows = [_row(load_case="flexion_10", value=1000.0, sd=10.0, source="S1 text", study_id="S1"),
            _row(load_case="flexion_10", value=1000.0, sd=10.0, source="S1 figure 3", study_id="S1"),
            _row(load_case="flexion_20", value=1000.0, sd=10.0, source="S2", subject_id="u", study_id="S2")]
    m = validate_table(pd.DataFrame(rows))
    obs = observations(m)
    assert len(obs) == 2 and obs.study == ("S1", "S2")
    fit = _fake_fit(obs)
    assert fit.study_heldout_rmse_after_pct == pytest.approx(20.0, abs=0.5)
    assert fit.study_heldout_rmse_after_pct == pytest.approx(fit.heldout_rmse_after_pct, abs=1e-6)
    # the old keying: every row its own 'study', twins kept
    t = m.table
    leaky = dataclasses.replace(obs, rows=t, value=np.full(3, 1000.0), sd=np.full(3, 10.0),
                                key=tuple(("flexion_10" if c == "flexion_10" else "flexion_20", "L4_L5", "compression_N")
                                          for c in t["load_case"]),
                                normalised=np.zeros(3, bool), case=tuple(t["load_case"]), study=tuple(t["source"]))
    old = _fake_fit(leaky)
    assert old.study_heldout_rmse_after_pct == pytest.approx(np.sqrt((100 + 100 + 400) / 3), abs=0.5)
    assert old.study_heldout_rmse_after_pct < fit.study_heldout_rmse_after_pct - 5


def test_one_study_gives_no_leave_one_study_out_score():
    import math

    rows = [_row(load_case="flexion_10", value=1000.0, sd=10.0, source="fig 1"),
            _row(load_case="flexion_20", value=1000.0, sd=10.0, source="fig 2")]
    obs = observations(validate_table(pd.DataFrame(rows)))
    assert obs.n_studies == 1
    assert math.isnan(_fake_fit(obs).study_heldout_rmse_after_pct)
