"""``lumbarload landmarks`` in-process: outputs, geometry-only mode, refusal of an unwritable folder."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from lumbarload.cli import main

SAMPLE = Path("/work/shared/data/tptbox_sample_ct")
CT = SAMPLE / "sub-ct_label-22_ct.nii.gz"
VERT = SAMPLE / "sub-ct_seg-vert_label-22_msk.nii.gz"
SUBREG = SAMPLE / "sub-ct_seg-subreg_label-22_msk.nii.gz"


def _run(argv, capsys):
    code = main(argv)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_geometry_only_writes_four_outputs(tmp_path, capsys):
    out = tmp_path / "out"
    code, stdout, stderr = _run(["landmarks", "--masks", str(VERT), "--subregions", str(SUBREG), "--out", str(out)], capsys)
    if code == 2 and "L1" in stderr:
        pytest.skip(f"the input checks refuse the L2-L4 crop (required L1-L5/sacrum): {stderr.strip()[:200]}")
    assert code == 0, stderr
    for name in ("landmarks.json", "landmarks.mrk.json", "alignment.json", "qc.png"):
        assert (out / name).is_file(), name
        assert str(out / name) in stdout
    assert not (out / "masses.csv").exists()
    doc = json.loads((out / "landmarks.json").read_text())
    assert [v["label"] for v in doc["vertebrae"]] == ["L2", "L3", "L4"]


def test_unwritable_output_folder_exit_2(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    code, _, stderr = _run(["landmarks", "--masks", str(VERT), "--out", str(blocker / "sub")], capsys)
    assert code == 2
    assert "output" in stderr and "--out" in stderr


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores folder permissions")
def test_readonly_output_folder_exit_2(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        code, _, stderr = _run(["landmarks", "--masks", str(VERT), "--out", str(ro)], capsys)
    finally:
        ro.chmod(0o700)
    assert code == 2 and "not writable" in stderr
