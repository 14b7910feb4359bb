"""Orchestration of run_patient independent of the physics: fingerprint, resume, atomic folder swap, stage
failures. The stage functions are replaced by small doubles here; the physics is tested end to end in
test_end_to_end.py."""

from __future__ import annotations

import json

import numpy as np
import pytest

import lumbarload.pipeline.mechanics as mech
import lumbarload.pipeline.run as prun
from lumbarload.landmarks.errors import LabelError
from lumbarload.outdir import Marker, write_marker
from lumbarload.pipeline.inputs import PatientInputs
from lumbarload.pipeline.results import JointLoad, LoadCaseResult
from lumbarload.pipeline.run import RunOptions, input_fingerprint, is_complete, sha256_path
from lumbarload.pipeline.stages import PatientFailure, StageTimings, stage

pytestmark = pytest.mark.evidence("contract")


@pytest.fixture
def files(tmp_path):
    ct = tmp_path / "in" / "ct.nii.gz"
    ct.parent.mkdir()
    ct.write_bytes(b"ct-bytes")
    masks = tmp_path / "in" / "ts"
    masks.mkdir()
    (masks / "vertebrae_L1.nii.gz").write_bytes(b"l1")
    (masks / "sacrum.nii.gz").write_bytes(b"s")
    return PatientInputs(patient_id="p1", ct=ct, masks=masks)


def test_fingerprint_tracks_bytes_parameters_and_cases(files):
    opts = RunOptions(load_cases="standing,flexion_30")
    a = input_fingerprint(files, opts)
    assert a == input_fingerprint(files, opts)
    assert a["inputs"]["masks"]["sha256"] == sha256_path(files.masks)
    assert input_fingerprint(files, RunOptions(load_cases="standing")) != a
    assert input_fingerprint(files, RunOptions(load_cases="standing,flexion_30", sigma_max_mpa=0.6)) != a
    (files.masks / "sacrum.nii.gz").write_bytes(b"S")
    assert input_fingerprint(files, opts)["inputs"]["masks"] != a["inputs"]["masks"]
    assert input_fingerprint(files, opts)["inputs"]["ct"] == a["inputs"]["ct"]


def _fake_model(inputs, options, *, timings, progress=None, figures=None):
    timings["landmarks"] = 0.0
    return prun.PatientModel(images=None, landmarks=None, masses=None, model=None, flags=("fake",))


def _fake_solve(pm, cases, options, *, progress=None):
    out = []
    for k, c in enumerate(cases):
        j = tuple(JointLoad(lv, 100.0 + k, 0, 0, np.zeros(3))
                  for lv in mech.LEVELS)
        out.append(LoadCaseResult(c, "optimal", 0.1, 0.0, j))
    return tuple(out)


@pytest.fixture
def fake_stages(monkeypatch):
    monkeypatch.setattr(prun, "build_patient_model", _fake_model)
    monkeypatch.setattr(prun, "solve_load_cases", _fake_solve)


def test_run_swaps_folder_atomically_keeps_input_and_supports_resume(files, tmp_path, fake_stages):
    out = tmp_path / "out" / "p1"
    (out / "input").mkdir(parents=True)
    (out / "input" / "keep.txt").write_text("x")
    (out / "stale.csv").write_text("old")
    # an earlier run of p1 (its marker lists stale.csv) with the input/ lumbarload wrote (a marker of its own)
    write_marker(out, Marker("run", "p1", ("stale.csv",)))
    write_marker(out / "input", Marker("phantom", None, ("keep.txt",)))
    opts = RunOptions(load_cases="standing,flexion_30", figures=False)
    res = prun.run_patient(files, out, options=opts)
    assert res.statuses == {"standing": "optimal", "flexion_30": "optimal"}
    assert (out / "input" / "keep.txt").read_text() == "x"
    assert not (out / "stale.csv").exists()
    assert sorted(p.name for p in out.parent.iterdir()) == ["p1"], "temporary folders left behind"
    fp = input_fingerprint(files, opts)
    assert is_complete(out, fp)
    assert not is_complete(out, input_fingerprint(files, RunOptions(load_cases="standing")))
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["posture_assumptions"]["flexion_30"]
    timed = {"load_inputs", "load_cases", "write"}  # the stages run_patient times itself (model faked)
    assert timed <= set(res.cpu_s) <= set(res.timings_s)
    assert set(prov["cpu_s"]) == set(res.cpu_s)
    first = (out / "loads.csv").read_bytes()
    prun.run_patient(files, out, options=opts)
    assert (out / "loads.csv").read_bytes() == first


def test_failed_write_leaves_old_run_untouched(files, tmp_path, fake_stages, monkeypatch):
    out = tmp_path / "out" / "p1"
    opts = RunOptions(load_cases="standing", figures=False)
    prun.run_patient(files, out, options=opts)
    before = (out / "loads.csv").read_bytes()

    def broken(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(prun, "write_result_tables", broken)
    with pytest.raises(PatientFailure) as info:
        prun.run_patient(files, out, options=RunOptions(load_cases="flexion_30", figures=False))
    assert info.value.stage == "write" and info.value.error_class == "OSError" and info.value.exit_code == 1
    assert (out / "loads.csv").read_bytes() == before
    assert sorted(p.name for p in out.parent.iterdir()) == ["p1"]


def test_bad_input_in_a_stage_is_exit_code_2_with_the_stage(files, tmp_path, monkeypatch):
    def bad(*a, **k):
        raise LabelError("masks", "label 99 unknown", "relabel")

    monkeypatch.setattr(prun, "load_inputs", bad)
    with pytest.raises(PatientFailure) as info:
        prun.run_patient(files, tmp_path / "o", options=RunOptions(load_cases="standing"))
    assert (info.value.stage, info.value.error_class, info.value.exit_code) == ("load_inputs", "LabelError", 2)
    assert "label 99" in info.value.message
    with pytest.raises(PatientFailure) as info:
        prun.run_patient(files, tmp_path / "o", options=RunOptions(load_cases="nosuch"))
    assert info.value.stage == "load_cases" and info.value.exit_code == 2


def test_missing_input_file_fails_in_load_inputs(tmp_path):
    inputs = PatientInputs(patient_id="p", ct=None, masks=tmp_path / "missing.nii.gz")
    with pytest.raises(PatientFailure) as info:
        prun.run_patient(inputs, tmp_path / "o", options=RunOptions(load_cases="standing"))
    assert info.value.stage == "load_inputs" and info.value.exit_code == 2
    assert not (tmp_path / "o").exists()


def test_stage_timings_record_wall_and_cpu_time_separately():
    """A sleeping stage costs wall time but no CPU; a busy stage costs both; repeated stages add up."""
    import time

    timings = StageTimings()
    with stage("load_inputs", timings, None, ""):
        time.sleep(0.2)
    c0 = time.process_time()
    with stage("landmarks", timings, None, ""):
        while time.process_time() - c0 < 0.2:
            pass
    with stage("landmarks", timings, None, ""):
        time.sleep(0.05)
    assert timings["load_inputs"] >= 0.2
    assert timings.cpu_s["load_inputs"] < 0.1
    assert timings.cpu_s["landmarks"] >= 0.19
    assert timings["landmarks"] >= 0.24  # 0.2 s busy on one thread, then 0.05 s asleep
    plain: dict[str, float] = {}  # callers passing a plain dict get wall times only
    with stage("model", plain, None, ""):
        pass
    assert set(plain) == {"model"}


def _hugepage_advice() -> bool:
    setter = np._core.multiarray._set_madvise_hugepage
    state = setter(True)
    setter(state)
    return state


def test_small_pages_is_scoped_to_the_run_and_respects_the_environment(monkeypatch):
    monkeypatch.delenv(prun._HUGEPAGE_ENV, raising=False)
    before = _hugepage_advice()
    with prun._small_pages():
        assert _hugepage_advice() is False
    assert _hugepage_advice() is before
    with pytest.raises(RuntimeError), prun._small_pages():  # restored after a failing stage too
        raise RuntimeError("stage failed")
    assert _hugepage_advice() is before
    monkeypatch.setenv(prun._HUGEPAGE_ENV, "1")  # the user's explicit choice wins
    with prun._small_pages():
        assert _hugepage_advice() is before
