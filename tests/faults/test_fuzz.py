"""Fuzz run of the file loaders: hypothesis-generated NIfTI headers and bytes, records, load-case files,
manifests and DICOM folders. Every call must return or raise a documented error (``BadInputError``), within
``HANG_LIMIT_S``; anything else (MemoryError, numpy type errors, a hang) is a finding.

The default run tries ``FUZZ_EXAMPLES`` cases per loader (derandomised: the same cases every run); the
``slow`` variants try ``FUZZ_EXAMPLES_SLOW``. ``bench/bench_fuzz.py`` runs longer budgets and reports the
statistics.
"""

from __future__ import annotations

import contextlib
import gzip
import signal
import struct
import tempfile
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lumbarload.landmarks.errors import BadInputError

FUZZ_EXAMPLES = 40
FUZZ_EXAMPLES_SLOW = 600
#: A loader call taking longer than this on a tiny file counts as a hang.
HANG_LIMIT_S = 20

_SETTINGS = {"deadline": None, "derandomize": True, "database": None,
             "suppress_health_check": [HealthCheck.too_slow, HealthCheck.filter_too_much]}

# --- the NIfTI-1 header layout (offsets in bytes, nifti1.h) --------------------------------------------------
_OFF_DIM, _OFF_DATATYPE, _OFF_BITPIX, _OFF_PIXDIM = 40, 70, 72, 76
_OFF_VOX_OFFSET, _OFF_SCL_SLOPE, _OFF_SCL_INTER = 108, 112, 116
_OFF_QFORM_CODE, _OFF_SFORM_CODE, _OFF_QUATERN, _OFF_SROW = 252, 254, 256, 280
#: Datatype codes: every NIfTI-1 code plus some that do not exist.
_DATATYPES = (2, 4, 8, 16, 32, 64, 128, 256, 512, 768, 1024, 1280, 1536, 1792, 2048, 2304, 0, 7, 999, -4)
#: Per-axis sizes: small, zero, negative, or the int16 maximum (declared sizes far beyond the file).
_SMALL_DIMS = st.integers(-1, 8)
_BIG = 32767


class LoaderHangError(AssertionError):
    """A loader did not return within HANG_LIMIT_S."""


@contextlib.contextmanager
def _hang_guard(seconds: int = HANG_LIMIT_S):
    def on_alarm(signum, frame):
        raise LoaderHangError(f"loader still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _call(fn, *args) -> str:
    """Run one loader call; returns "ok" or the BadInputError class name; anything else propagates."""
    with _hang_guard():
        try:
            fn(*args)
        except BadInputError as exc:
            assert exc.source and exc.problem and exc.fix, f"{type(exc).__name__} without source/problem/fix"
            return type(exc).__name__
    return "ok"


def _base_image() -> tuple[bytes, bytes]:
    """Header and voxel bytes of a small valid int16 NIfTI-1 volume (4 x 5 x 6, 2 mm)."""
    a = np.full((4, 5, 6), -1000, dtype=np.int16)
    a[1:3, 1:4, 2:5] = 400
    img = nib.Nifti1Image(a, np.diag([2.0, 2.0, 2.0, 1.0]))
    img.set_qform(img.affine, code=1)
    img.set_sform(img.affine, code=1)
    return bytes(img.header.binaryblock), a.tobytes(order="F")


_HEADER, _DATA = _base_image()


@st.composite
def nifti_files(draw, *, allow_big=True) -> tuple[bytes, str]:
    """(file bytes, suffix): the valid header with hypothesis-chosen fields, data lengths and byte flips."""
    hdr = bytearray(_HEADER)
    if draw(st.booleans()):
        layout = draw(st.sampled_from(("small", "one_big", "all_big") if allow_big else ("small",)))
        ndim = draw(st.integers(-1, 8))
        sizes = [draw(_SMALL_DIMS) for _ in range(7)]
        if layout == "one_big":
            sizes[draw(st.integers(0, 2))] = _BIG
        elif layout == "all_big":
            sizes[:3] = [_BIG] * 3
        hdr[_OFF_DIM:_OFF_DIM + 16] = struct.pack("<8h", ndim, *sizes)
    if draw(st.booleans()):
        code = draw(st.sampled_from(_DATATYPES))
        hdr[_OFF_DATATYPE:_OFF_DATATYPE + 2] = struct.pack("<h", code)
        hdr[_OFF_BITPIX:_OFF_BITPIX + 2] = struct.pack("<h", draw(st.sampled_from((0, 8, 16, 24, 32, 64, 128))))
    floats = st.floats(allow_nan=True, allow_infinity=True, width=32)
    if draw(st.booleans()):
        hdr[_OFF_PIXDIM:_OFF_PIXDIM + 32] = struct.pack("<8f", *[draw(floats) for _ in range(8)])
    if draw(st.booleans()):
        hdr[_OFF_VOX_OFFSET:_OFF_VOX_OFFSET + 4] = struct.pack("<f", draw(st.sampled_from(
            (0.0, 348.0, 352.0, 351.0, -352.0, 1e9, float("nan")))))
    if draw(st.booleans()):
        hdr[_OFF_SCL_SLOPE:_OFF_SCL_SLOPE + 8] = struct.pack("<2f", draw(floats), draw(floats))
    if draw(st.booleans()):
        hdr[_OFF_QFORM_CODE:_OFF_QFORM_CODE + 4] = struct.pack("<2h", draw(st.integers(-2, 5)),
                                                              draw(st.integers(-2, 5)))
    if draw(st.booleans()):
        hdr[_OFF_QUATERN:_OFF_QUATERN + 24] = struct.pack("<6f", *[draw(floats) for _ in range(6)])
    if draw(st.booleans()):
        hdr[_OFF_SROW:_OFF_SROW + 48] = struct.pack("<12f", *[draw(floats) for _ in range(12)])
    for pos, value in draw(st.lists(st.tuples(st.integers(0, 347), st.integers(0, 255)), max_size=4)):
        hdr[pos] = value
    data = _DATA
    cut = draw(st.sampled_from(("full", "short", "empty", "long")))
    if cut == "short":
        data = data[: draw(st.integers(0, len(data) - 1))]
    elif cut == "empty":
        data = b""
    elif cut == "long":
        data = data + bytes(draw(st.integers(1, 64)))
    raw = bytes(hdr) + b"\0\0\0\0" + data
    if draw(st.booleans()):
        return gzip.compress(raw, mtime=0), ".nii.gz"
    return raw, ".nii"


def _fuzz_nifti(blob_suffix) -> None:
    from lumbarload.landmarks.io import load_inputs, read_ct

    blob, suffix = blob_suffix
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"fuzz{suffix}"
        p.write_bytes(blob)
        _call(read_ct, p)
        _call(load_inputs, None, p)


def _nifti_strategy():
    return nifti_files()


@settings(max_examples=FUZZ_EXAMPLES, **_SETTINGS)
@given(blob_suffix=_nifti_strategy())
def test_fuzz_nifti_headers_and_bytes(blob_suffix):
    _fuzz_nifti(blob_suffix)


@pytest.mark.slow
@settings(max_examples=FUZZ_EXAMPLES_SLOW, **_SETTINGS)
@given(blob_suffix=_nifti_strategy())
def test_fuzz_nifti_headers_and_bytes_long(blob_suffix):
    _fuzz_nifti(blob_suffix)


@settings(max_examples=FUZZ_EXAMPLES, **_SETTINGS)
@given(blob=st.binary(max_size=2048), gz=st.booleans())
def test_fuzz_nifti_arbitrary_bytes(blob, gz):
    _fuzz_nifti((gzip.compress(blob, mtime=0) if gz else blob, ".nii.gz" if gz else ".nii"))


# --- text files: records, load-case catalogues, manifests ----------------------------------------------------

_KEYS = st.sampled_from(("sex", "height_m", "body_mass_kg", "age", "height_cm", "patient", "cases", "x",
                         "trunk_flexion_deg", "hand_load_kg", "hand_load_height", "include_builtin", ""))
_TOML_SCALARS = st.one_of(
    st.integers(-10**6, 10**6).map(str), st.floats(allow_nan=True, allow_infinity=True).map(
        lambda v: "nan" if v != v else ("inf" if v == float("inf") else ("-inf" if v == float("-inf") else repr(v)))),
    st.sampled_from(('"male"', '"F"', '"chest"', "true", "false", "[]", '["a", 1]', "{}", '""', "1979-05-27")),
)


@st.composite
def toml_documents(draw) -> str:
    """TOML-ish text: valid tables of known and unknown keys, or arbitrary text."""
    if draw(st.integers(0, 4)) == 0:
        return draw(st.text(max_size=200))
    lines = []
    for _ in range(draw(st.integers(0, 6))):
        if draw(st.booleans()):
            name = draw(st.sampled_from(("cases.a", "cases.b-1", "cases.\"bad name\"", "patient", "cases", "x.y")))
            lines.append(f"[{name}]")
        for _ in range(draw(st.integers(0, 4))):
            key = draw(_KEYS) or '""'
            lines.append(f"{key} = {draw(_TOML_SCALARS)}")
    return "\n".join(lines) + "\n"


@st.composite
def csv_documents(draw) -> str:
    """CSV-ish text with known and unknown columns and arbitrary cells."""
    if draw(st.integers(0, 4)) == 0:
        return draw(st.text(max_size=200))
    cols = draw(st.lists(st.sampled_from(("patient_id", "ct", "masks", "sex", "height_m", "body_mass_kg", "age",
                                          "subregions", "record", "convention", "heigth_m", "group", "")),
                         min_size=0, max_size=7))
    cell = st.one_of(st.sampled_from(("", "1.7", "175", "-3", "nan", "inf", "M", "female", "x", "sub-01", "a/b",
                                      "../x", "verse", "1e309")), st.text(max_size=8))
    rows = [",".join(cols)]
    for _ in range(draw(st.integers(0, 3))):
        rows.append(",".join(draw(cell).replace(",", ";").replace("\n", " ") for _ in cols))
    return "\n".join(rows) + "\n"


def _fuzz_text(text: str, suffix: str, fn) -> None:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"fuzz{suffix}"
        p.write_bytes(text.encode("utf-8", errors="replace"))
        _call(fn, p)


@settings(max_examples=FUZZ_EXAMPLES, **_SETTINGS)
@given(text=toml_documents())
def test_fuzz_record_toml(text):
    from lumbarload.landmarks.record import load_record

    _fuzz_text(text, ".toml", load_record)


@settings(max_examples=FUZZ_EXAMPLES, **_SETTINGS)
@given(text=csv_documents())
def test_fuzz_record_csv(text):
    from lumbarload.landmarks.record import load_record

    _fuzz_text(text, ".csv", load_record)


@settings(max_examples=FUZZ_EXAMPLES, **_SETTINGS)
@given(text=toml_documents())
def test_fuzz_load_case_catalogue(text):
    from lumbarload.pipeline.loadcases import load_catalogue

    _fuzz_text(text, ".toml", load_catalogue)


@settings(max_examples=FUZZ_EXAMPLES, **_SETTINGS)
@given(text=csv_documents())
def test_fuzz_cohort_manifest(text):
    from lumbarload.cohorts.manifest import read_manifest

    _fuzz_text(text, ".csv", read_manifest)


@settings(max_examples=max(FUZZ_EXAMPLES // 3, 10), **_SETTINGS)
@given(blobs=st.lists(st.binary(min_size=0, max_size=600), min_size=1, max_size=3),
       preamble=st.booleans())
def test_fuzz_dicom_folder(blobs, preamble):
    """Files named .dcm holding random bytes (optionally behind a valid 128-byte preamble + DICM magic)."""
    from lumbarload.landmarks.io import read_ct

    with tempfile.TemporaryDirectory() as d:
        for i, b in enumerate(blobs):
            head = bytes(128) + b"DICM" if preamble else b""
            (Path(d) / f"slice_{i:03d}.dcm").write_bytes(head + b)
        _call(read_ct, Path(d))


# --- findings of this fuzz run, one regression test each ------------------------------------------------------


def _header_with(dims=None, datatype=None, bitpix=None) -> bytes:
    hdr = bytearray(_HEADER)
    if dims is not None:
        hdr[_OFF_DIM:_OFF_DIM + 16] = struct.pack("<8h", len(dims), *dims, *([1] * (7 - len(dims))))
    if datatype is not None:
        hdr[_OFF_DATATYPE:_OFF_DATATYPE + 2] = struct.pack("<h", datatype)
        hdr[_OFF_BITPIX:_OFF_BITPIX + 2] = struct.pack("<h", bitpix)
    return bytes(hdr) + b"\0\0\0\0" + _DATA


@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
def test_header_declaring_more_voxels_than_the_file_holds_is_truncated(tmp_path, suffix):
    from lumbarload.landmarks.errors import UnreadableImageError
    from lumbarload.landmarks.io import read_ct

    raw = _header_with(dims=(_BIG, _BIG, _BIG))
    p = tmp_path / f"huge{suffix}"
    p.write_bytes(gzip.compress(raw) if suffix == ".nii.gz" else raw)
    with pytest.raises(UnreadableImageError, match="truncated"):
        read_ct(p)


@pytest.mark.parametrize(("datatype", "bitpix"), [(128, 24), (32, 64), (1792, 128), (2304, 32)])
def test_unsupported_voxel_type_is_refused(tmp_path, datatype, bitpix):
    from lumbarload.landmarks.errors import UnreadableImageError
    from lumbarload.landmarks.io import load_inputs, read_ct

    p = tmp_path / "typed.nii"
    p.write_bytes(_header_with(datatype=datatype, bitpix=bitpix))
    with pytest.raises(UnreadableImageError, match="data type"):
        read_ct(p)
    with pytest.raises(UnreadableImageError, match="data type"):
        load_inputs(None, p)


@pytest.mark.parametrize(("content", "suffix"), [(gzip.compress(b""), ".nii.gz"), (b"\x5c\x01" + bytes(100), ".nii"),
                                                 (_HEADER[:200], ".nii")])
def test_file_shorter_than_a_header_is_unreadable(tmp_path, content, suffix):
    from lumbarload.landmarks.errors import UnreadableImageError
    from lumbarload.landmarks.io import load_inputs, read_ct

    p = tmp_path / f"short{suffix}"
    p.write_bytes(content)
    with pytest.raises(UnreadableImageError, match=str(p)):
        read_ct(p)
    with pytest.raises(UnreadableImageError, match=str(p)):
        load_inputs(None, p)


def _header_with_offset(vox_offset: float) -> bytes:
    hdr = bytearray(_HEADER)
    hdr[_OFF_VOX_OFFSET:_OFF_VOX_OFFSET + 4] = struct.pack("<f", vox_offset)
    return bytes(hdr) + b"\0\0\0\0" + _DATA


@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
def test_absurd_data_offset_is_truncated(tmp_path, suffix):
    from lumbarload.landmarks.errors import UnreadableImageError
    from lumbarload.landmarks.io import load_inputs, read_ct

    raw = _header_with_offset(4.1556825e23)
    p = tmp_path / f"offset{suffix}"
    p.write_bytes(gzip.compress(raw) if suffix == ".nii.gz" else raw)
    for load in (read_ct, lambda q: load_inputs(None, q)):
        with pytest.raises(UnreadableImageError, match="truncated or corrupt"):
            load(p)


def test_image_without_voxels_is_refused(tmp_path):
    from lumbarload.landmarks.errors import UnreadableImageError
    from lumbarload.landmarks.io import load_inputs, read_ct

    p = tmp_path / "empty_grid.nii"
    p.write_bytes(_header_with(dims=(4, 0, 6)))
    for load in (read_ct, lambda q: load_inputs(None, q)):
        with pytest.raises(UnreadableImageError, match="no voxels"):
            load(p)


def test_manifest_path_of_an_unknown_user_is_a_listed_problem(tmp_path):
    from lumbarload.cohorts.manifest import ManifestError, read_manifest

    m = tmp_path / "cohort.csv"
    m.write_text("patient_id,ct,masks\np1,~nosuchuser_lumbarload/ct.nii.gz,masks.nii.gz\n")
    with pytest.raises(ManifestError, match="nosuchuser_lumbarload"):
        read_manifest(m)
