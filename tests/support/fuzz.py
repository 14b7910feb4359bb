"""Hypothesis strategies and helpers of the loader fuzz runs, shared by ``tests/faults/test_fuzz.py`` and
``bench/bench_fuzz.py``.

A loader call must return or raise a documented error (``BadInputError`` with source, problem and fix) within
``HANG_LIMIT_S``; ``call_loader`` runs one call and names its outcome, ``fuzz_nifti_file``, ``fuzz_text_file``
and ``fuzz_dicom_folder`` write one generated input to a temporary folder and call the loaders on it.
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
from hypothesis import strategies as st

from lumbarload.landmarks.errors import BadInputError
from lumbarload.landmarks.io import load_inputs, read_ct

#: A loader call taking longer than this on a tiny file counts as a hang.
HANG_LIMIT_S = 20

# --- the NIfTI-1 header layout (offsets in bytes, nifti1.h) --------------------------------------------------
OFF_DIM, OFF_DATATYPE, OFF_BITPIX, OFF_PIXDIM = 40, 70, 72, 76
OFF_VOX_OFFSET, OFF_SCL_SLOPE, OFF_SCL_INTER = 108, 112, 116
OFF_QFORM_CODE, OFF_SFORM_CODE, OFF_QUATERN, OFF_SROW = 252, 254, 256, 280
#: Datatype codes: every NIfTI-1 code plus some that do not exist.
DATATYPES = (2, 4, 8, 16, 32, 64, 128, 256, 512, 768, 1024, 1280, 1536, 1792, 2048, 2304, 0, 7, 999, -4)
#: Per-axis sizes: small, zero, negative, or the int16 maximum (declared sizes far beyond the file).
SMALL_DIMS = st.integers(-1, 8)
BIG_DIM = 32767


class LoaderHangError(AssertionError):
    """A loader did not return within HANG_LIMIT_S."""


@contextlib.contextmanager
def hang_guard(seconds: int = HANG_LIMIT_S):
    """Raise ``LoaderHangError`` inside the block once it has run ``seconds`` (SIGALRM: main thread only)."""
    def on_alarm(signum, frame):
        raise LoaderHangError(f"loader still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def call_loader(fn, *args) -> str:
    """Run one loader call; returns "ok" or the BadInputError class name; anything else propagates."""
    with hang_guard():
        try:
            fn(*args)
        except BadInputError as exc:
            assert exc.source and exc.problem and exc.fix, f"{type(exc).__name__} without source/problem/fix"
            return type(exc).__name__
    return "ok"


def base_image() -> tuple[bytes, bytes]:
    """Header and voxel bytes of a small valid int16 NIfTI-1 volume (4 x 5 x 6, 2 mm)."""
    a = np.full((4, 5, 6), -1000, dtype=np.int16)
    a[1:3, 1:4, 2:5] = 400
    img = nib.Nifti1Image(a, np.diag([2.0, 2.0, 2.0, 1.0]))
    img.set_qform(img.affine, code=1)
    img.set_sform(img.affine, code=1)
    return bytes(img.header.binaryblock), a.tobytes(order="F")


HEADER, DATA = base_image()


@st.composite
def nifti_files(draw, *, allow_big=True) -> tuple[bytes, str]:
    """(file bytes, suffix): the valid header with hypothesis-chosen fields, data lengths and byte flips."""
    hdr = bytearray(HEADER)
    if draw(st.booleans()):
        layout = draw(st.sampled_from(("small", "one_big", "all_big") if allow_big else ("small",)))
        ndim = draw(st.integers(-1, 8))
        sizes = [draw(SMALL_DIMS) for _ in range(7)]
        if layout == "one_big":
            sizes[draw(st.integers(0, 2))] = BIG_DIM
        elif layout == "all_big":
            sizes[:3] = [BIG_DIM] * 3
        hdr[OFF_DIM:OFF_DIM + 16] = struct.pack("<8h", ndim, *sizes)
    if draw(st.booleans()):
        code = draw(st.sampled_from(DATATYPES))
        hdr[OFF_DATATYPE:OFF_DATATYPE + 2] = struct.pack("<h", code)
        hdr[OFF_BITPIX:OFF_BITPIX + 2] = struct.pack("<h", draw(st.sampled_from((0, 8, 16, 24, 32, 64, 128))))
    floats = st.floats(allow_nan=True, allow_infinity=True, width=32)
    if draw(st.booleans()):
        hdr[OFF_PIXDIM:OFF_PIXDIM + 32] = struct.pack("<8f", *[draw(floats) for _ in range(8)])
    if draw(st.booleans()):
        hdr[OFF_VOX_OFFSET:OFF_VOX_OFFSET + 4] = struct.pack("<f", draw(st.sampled_from(
            (0.0, 348.0, 352.0, 351.0, -352.0, 1e9, float("nan")))))
    if draw(st.booleans()):
        hdr[OFF_SCL_SLOPE:OFF_SCL_SLOPE + 8] = struct.pack("<2f", draw(floats), draw(floats))
    if draw(st.booleans()):
        hdr[OFF_QFORM_CODE:OFF_QFORM_CODE + 4] = struct.pack("<2h", draw(st.integers(-2, 5)),
                                                              draw(st.integers(-2, 5)))
    if draw(st.booleans()):
        hdr[OFF_QUATERN:OFF_QUATERN + 24] = struct.pack("<6f", *[draw(floats) for _ in range(6)])
    if draw(st.booleans()):
        hdr[OFF_SROW:OFF_SROW + 48] = struct.pack("<12f", *[draw(floats) for _ in range(12)])
    for pos, value in draw(st.lists(st.tuples(st.integers(0, 347), st.integers(0, 255)), max_size=4)):
        hdr[pos] = value
    data = DATA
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


KEYS = st.sampled_from(("sex", "height_m", "body_mass_kg", "age", "height_cm", "patient", "cases", "x",
                         "trunk_flexion_deg", "hand_load_kg", "hand_load_height", "include_builtin", ""))
TOML_SCALARS = st.one_of(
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
            key = draw(KEYS) or '""'
            lines.append(f"{key} = {draw(TOML_SCALARS)}")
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


def fuzz_nifti_file(blob_suffix: tuple[bytes, str]) -> str:
    """Write ``(bytes, suffix)`` as a file; outcomes of ``read_ct`` and ``load_inputs`` on it, ``|``-joined."""
    blob, suffix = blob_suffix
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"fuzz{suffix}"
        p.write_bytes(blob)
        return f"{call_loader(read_ct, p)}|{call_loader(load_inputs, None, p)}"


def fuzz_text_file(text: str, suffix: str, loader) -> str:
    """Write ``text`` (UTF-8, unencodable characters replaced) as ``fuzz<suffix>``; outcome of ``loader`` on it."""
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"fuzz{suffix}"
        p.write_bytes(text.encode("utf-8", errors="replace"))
        return call_loader(loader, p)


def fuzz_dicom_folder(blobs: list[bytes], preamble: bool) -> str:
    """Write ``blobs`` as ``.dcm`` files (behind a 128-byte preamble and ``DICM`` if ``preamble``); outcome of
    ``read_ct`` on the folder."""
    with tempfile.TemporaryDirectory() as d:
        for i, b in enumerate(blobs):
            head = bytes(128) + b"DICM" if preamble else b""
            (Path(d) / f"slice_{i:03d}.dcm").write_bytes(head + b)
        return call_loader(read_ct, Path(d))

