"""The run / loadcases / validate subcommands, in-process."""

from __future__ import annotations

from lumbarload.cli import main


def test_loadcases_lists_every_case_with_assumptions(capsys):
    assert main(["loadcases"]) == 0
    out = capsys.readouterr().out
    for name in ("standing", "lifting_20kg_round_back", "axial_rotation_20", "flexion_30_10kg"):
        assert f"{name}:" in out
    assert "assumes: trunk flexion 65 deg" in out


def test_loadcases_bad_file_is_exit_2(tmp_path, capsys):
    p = tmp_path / "c.toml"
    p.write_text("[cases.x]\nhand_load_kg = -1.0\n")
    assert main(["loadcases", "--load-cases", str(p)]) == 2
    err = capsys.readouterr().err
    assert "negative mass" in err and "case 'x'" in err


def test_run_ct_without_masks_is_exit_2(tmp_path, capsys):
    assert main(["run", "--ct", str(tmp_path / "ct.nii.gz"), "--out", str(tmp_path / "o")]) == 2
    assert "--masks" in capsys.readouterr().err


def test_run_missing_masks_file_fails_in_load_inputs_with_exit_2(tmp_path, capsys):
    code = main(["run", "--masks", str(tmp_path / "nope.nii.gz"), "--out", str(tmp_path / "o"), "--quiet"])
    assert code == 2
    assert not (tmp_path / "o").exists()
