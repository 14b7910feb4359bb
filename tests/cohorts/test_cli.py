"""The ``lumbarload cohort*`` subcommands: argument wiring and exit codes."""

from __future__ import annotations

from lumbarload.cli import build_parser, main


def test_cohort_subcommands_registered():
    parser = build_parser()
    args = parser.parse_args(
        ["cohort", "m.csv", "--out", "o", "--workers", "2", "--dask", "local", "--load-cases", "standing"]
    )
    assert (args.workers, args.dask, args.load_cases) == (2, "local", "standing")
    args = parser.parse_args(["cohort-one", "m.csv", "p01", "--out", "o"])
    assert args.patient_id == "p01"


def test_bad_manifest_exits_2_listing_every_problem(tmp_path, capsys):
    (tmp_path / "m.csv").write_text("patient_id,ct,masks\nok,,missing.nii\nok,,also_missing.nii\n")
    code = main(["cohort", str(tmp_path / "m.csv"), "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2
    assert "missing.nii" in err and "also_missing.nii" in err and "duplicate patient_id" in err
    assert not (tmp_path / "out").exists()  # nothing ran
