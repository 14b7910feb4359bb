"""CLI: bad input exits 2 with the file named; an end-to-end diagnose on the 3 mm reference subject (slow)."""

import json

import pytest

from lumbarload.cli import main


def test_diagnose_bad_measurements_exit_2(tmp_path, capsys):
    bad = tmp_path / "m.csv"
    bad.write_text("subject_id,load_case\nx,standing\n")
    assert main(["diagnose", "--measurements", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "missing column" in capsys.readouterr().err


def test_diagnose_unknown_effect_exit_2(tmp_path, capsys):
    assert main(["diagnose", "--effects", "gremlins", "--out", str(tmp_path / "o")]) == 2
    assert "unknown effect" in capsys.readouterr().err


@pytest.mark.slow
def test_diagnose_end_to_end_writes_the_report(tmp_path, capsys):
    # at the default 1 MPa most bundled Wilke cases need reserves (which the diagnosis never uses): the report is
    # written, marked invalid, and the command exits 2 naming the fix
    invalid = tmp_path / "invalid"
    assert main(["diagnose", "--out", str(invalid), "--bootstrap", "10", "--effects", "backward_lean"]) == 2
    assert "INVALID" in (invalid / "gap_report.md").read_text()
    assert "--sigma-max-mpa" in capsys.readouterr().err
    out = tmp_path / "diag"
    assert main(["diagnose", "--out", str(out), "--bootstrap", "10", "--sigma-max-mpa", "3",
                 "--effects", "backward_lean,upper_body_mass"]) == 0
    doc = json.loads((out / "gap_report.json").read_text())
    assert {"baseline", "localisation", "ranking", "combination", "attributed"} <= set(doc)
    assert (out / "gap_report.md").read_text().startswith("# lumbarload gap report")
    assert (out / "residuals_vs_features.png").stat().st_size > 0
