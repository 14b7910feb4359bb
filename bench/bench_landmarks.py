"""Benchmark of the landmark stage on a 512 x 512 x 400 CT at 0.8 mm (T12-L5 and sacrum, phantom).

The case is made by ``phantom.generate_phantom`` at 0.8 mm (top vertebra T11, cut by the field of view, so
T12 is whole), cropped / padded to 512 x 512 x 400 around the spine (air -1000 HU, labels 0 in the pad)
and written as NIfTI by a child process, so that the generator's memory does not count towards this
process's peak. Then, in this process: ``load`` (landmarks.io.load_inputs with the VerSe masks and the
subregion mask), ``extract`` (extract_landmarks with the given subregions), ``derive_subregions``
(landmarks.subregions on the whole-vertebra labels), ``extract_derived`` (extract_landmarks without the
subregion mask, derivation included) and ``masses`` (compute_segment_masses). Targets: extract + masses
<= 8 s and peak memory <= 2 GB. ``quick`` uses 1.6 mm voxels and a 256 x 256 x 200 grid.

``load_memory_comparison`` measures, in the same run, the peak RSS of ``load_inputs`` alone in a fresh
process as the code is and with a copying variant patched in (``CaseImages`` copying every array, and
``validate.present_labels`` casting the whole label volume to int64 in one ``np.bincount``), as a ratio.
"""

from __future__ import annotations

import multiprocessing as mp
import tempfile
import time
from pathlib import Path

import nibabel as nib
import numpy as np

from bench.harness import peak_rss_mb
from lumbarload import phantom
from lumbarload.landmarks import io, types, validate
from lumbarload.landmarks.extract import extract_landmarks
from lumbarload.landmarks.io import load_inputs
from lumbarload.landmarks.labels import TOTALSEG_VERTEBRA_NAMES, VertebraLevel
from lumbarload.landmarks.mass import compute_segment_masses
from lumbarload.landmarks.record import load_record
from lumbarload.landmarks.subregions import derive_subregions

TARGET_S = 8.0
TARGET_PEAK_MB = 2048.0


def _make_case(out_dir: str, voxel_mm: float, shape: tuple[int, int, int]) -> None:
    """Child process: generate, crop/pad to ``shape`` around the spine, write ct / vert / subreg NIfTI."""
    params = phantom.default_params().replace(voxel_size_mm=(voxel_mm,) * 3, top_vertebra="T11")
    ph = phantom.generate_phantom(params)
    vert = np.asarray(ph.vertebra_labels)
    spine = np.argwhere(vert > 0)
    lo, hi = spine.min(axis=0), spine.max(axis=0)
    centre = (lo + hi) // 2
    # keep the top of the spine, crop below if the volume is shorter than the spine + pelvis
    start = np.array([c - n // 2 for c, n in zip(centre, shape, strict=True)])
    start[2] = hi[2] + 8 - shape[2]
    src_lo = np.maximum(start, 0)
    src_hi = np.minimum(start + np.array(shape), np.array(vert.shape))
    dst_lo = src_lo - start
    dst_hi = dst_lo + (src_hi - src_lo)
    src = tuple(slice(int(a), int(b)) for a, b in zip(src_lo, src_hi, strict=True))
    dst = tuple(slice(int(a), int(b)) for a, b in zip(dst_lo, dst_hi, strict=True))
    aff = np.asarray(ph.world_from_voxel).copy()
    aff[:3, 3] = aff[:3, :3] @ start.astype(float) + aff[:3, 3]
    out = Path(out_dir)
    for name, arr, fill, dtype in (
        ("ct.nii.gz", ph.ct_hu, -1000, np.int16),
        ("vert.nii.gz", ph.vertebra_labels, 0, np.int16),
        ("subreg.nii.gz", ph.subregion_labels, 0, np.int16),
    ):
        full = np.full(shape, fill, dtype=dtype)
        full[dst] = np.asarray(arr)[src]
        nib.save(nib.Nifti1Image(full, aff), out / name)
    # the same case as a TotalSegmentator per-class folder (vertebrae, sacrum and the phantom's structures)
    ts = out / "totalseg"
    ts.mkdir()
    cropped_vert = np.zeros(shape, dtype=np.int16)
    cropped_vert[dst] = vert[src]
    for lvl in sorted({int(v) for v in np.unique(cropped_vert) if v > 0}):
        name = "sacrum" if lvl == int(VertebraLevel.S1) else TOTALSEG_VERTEBRA_NAMES[VertebraLevel(lvl)]
        nib.save(nib.Nifti1Image((cropped_vert == lvl).astype(np.uint8), aff), ts / f"{name}.nii.gz")
    for name, m in ph.structures.items():
        full = np.zeros(shape, dtype=np.uint8)
        full[dst] = np.asarray(m)[src]
        if full.any():
            nib.save(nib.Nifti1Image(full, aff), ts / f"{name}.nii.gz")
    levels = sorted({int(v) for v in np.unique(vert[src]) if v > 0})
    (out / "levels.txt").write_text(" ".join(map(str, levels)))
    (out / "record.toml").write_text('sex = "male"\nheight_m = 1.75\nbody_mass_kg = 70.0\n')


def _legacy_present_labels(labels):
    """Copying-variant ``present_labels``: one bincount over the whole volume (cast to int64: 8 bytes a voxel)."""
    if labels.size and np.issubdtype(labels.dtype, np.integer):
        lo, hi = int(labels.min()), int(labels.max())
        if lo >= 0 and hi < 1 << 16:
            return np.flatnonzero(np.bincount(labels.ravel(), minlength=hi + 1)).astype(np.int64)
    return np.unique(labels).astype(np.int64)


def _legacy_frozen(a, dtype=None):
    """Copying-variant ``CaseImages`` freeze: always a copy."""
    if a is None:
        return None
    arr = np.array(a, dtype=dtype, copy=True)
    arr.setflags(write=False)
    return arr


def _vm_hwm_mb() -> float:
    """This process's own peak resident memory (VmHWM, MB). Unlike ``ru_maxrss`` it is not inherited from
    the parent across fork + exec, so a spawned child measures itself only."""
    with open("/proc/self/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    raise RuntimeError("no VmHWM in /proc/self/status")


def _load_peak_child(case_dir: str, legacy: bool, conn, totalseg: bool = False) -> None:
    """Child process: peak RSS (MB) of one ``load_inputs`` call, with the copying variant when ``legacy``
    (VerSe masks + subregions), or of the TotalSegmentator folder with ``totalseg``."""
    if legacy:
        validate.present_labels = _legacy_present_labels
        types._frozen = _legacy_frozen
    d = Path(case_dir)
    before = _vm_hwm_mb()
    t = time.perf_counter()
    if totalseg:
        images = io.load_inputs(d / "ct.nii.gz", d / "totalseg", case_id="bench")
        n_structures = len(images.structures)
    else:
        io.load_inputs(d / "ct.nii.gz", d / "vert.nii.gz", subregions=d / "subreg.nii.gz", case_id="bench")
        n_structures = 0
    conn.send({"load_s": time.perf_counter() - t, "peak_rss_mb": _vm_hwm_mb(), "rss_before_mb": before,
               "n_structures": n_structures})
    conn.close()


def totalseg_load_peak(case_dir: str) -> dict:
    """Peak RSS of ``load_inputs`` on the TotalSegmentator-folder version of the case (fresh process).

    The structures are stored cropped to their bounding boxes (``BoxedMasks``); as full-grid bool arrays
    (copied) the same structures take 3339 MB.
    """
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_load_peak_child, args=(case_dir, False, child, True))
    proc.start()
    res = parent.recv()
    proc.join()
    return {"totalseg_folder_load_peak_rss_mb": res["peak_rss_mb"], "totalseg_folder_load_s": res["load_s"],
            "totalseg_folder_n_structures": res["n_structures"]}


def load_memory_comparison(case_dir: str, repeats: int = 1) -> dict:
    """Peak RSS of ``load_inputs`` as it is (``now``) and with the copying variant (``legacy``: copying
    ``CaseImages`` freeze, one-pass bincount), each in a fresh process, interleaved; ratio legacy / now.
    The result keys name the copying variant ``session1``."""
    ctx = mp.get_context("spawn")
    out: dict[str, list[dict]] = {"now": [], "legacy": []}
    for _ in range(repeats):
        for key in ("legacy", "now"):
            parent, child = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_load_peak_child, args=(case_dir, key == "legacy", child))
            proc.start()
            res = parent.recv()
            proc.join()
            out[key].append(res)
    now = min(r["peak_rss_mb"] for r in out["now"])
    legacy = min(r["peak_rss_mb"] for r in out["legacy"])
    return {"load_peak_rss_mb_now": now, "load_peak_rss_mb_session1": legacy,
            "load_peak_rss_ratio_session1_over_now": legacy / now, "load_runs": out}


def run(quick: bool) -> dict:
    """Per-stage times (s) and peak memory (MB); see the module docstring."""
    voxel, shape = (1.6, (256, 256, 200)) if quick else (0.8, (512, 512, 400))
    with tempfile.TemporaryDirectory(prefix="bench_landmarks_") as tmp:
        ctx = mp.get_context("spawn")
        proc = ctx.Process(target=_make_case, args=(tmp, voxel, shape))
        t0 = time.perf_counter()
        proc.start()
        proc.join()
        if proc.exitcode != 0:
            raise RuntimeError(f"phantom generation failed (exit {proc.exitcode})")
        make_s = time.perf_counter() - t0
        d = Path(tmp)
        levels = [VertebraLevel(int(v)).name for v in (d / "levels.txt").read_text().split()]
        comparison = load_memory_comparison(tmp)
        comparison.update(totalseg_load_peak(tmp))
        rss_before = peak_rss_mb()
        times: dict[str, float] = {}
        peaks: dict[str, float] = {}  # ru_maxrss is monotonic: the stage that raises it is the culprit

        t = time.perf_counter()
        images = load_inputs(d / "ct.nii.gz", d / "vert.nii.gz", subregions=d / "subreg.nii.gz", case_id="bench")
        record = load_record(d / "record.toml")
        times["load_s"] = time.perf_counter() - t
        peaks["peak_rss_mb_after_load"] = peak_rss_mb()

        t, c = time.perf_counter(), time.process_time()
        lm = extract_landmarks(images)
        times["extract_s"] = time.perf_counter() - t
        times["extract_cpu_s"] = time.process_time() - c
        peaks["peak_rss_mb_after_extract"] = peak_rss_mb()

        t = time.perf_counter()
        derive_subregions(images.vertebra_labels, images.world_from_voxel)
        times["derive_subregions_s"] = time.perf_counter() - t
        peaks["peak_rss_mb_after_derive_subregions"] = peak_rss_mb()

        t = time.perf_counter()
        extract_landmarks(images.__class__(images.case_id, images.world_from_voxel, images.vertebra_labels, ct_hu=None))
        times["extract_with_derived_subregions_s"] = time.perf_counter() - t
        peaks["peak_rss_mb_after_extract_with_derived_subregions"] = peak_rss_mb()

        t, c = time.perf_counter(), time.process_time()
        masses = compute_segment_masses(images, lm, record=record, density_model="lerchl")
        times["masses_s"] = time.perf_counter() - t
        times["masses_cpu_s"] = time.process_time() - c
        peaks["peak_rss_mb_after_masses"] = peak_rss_mb()

        peak = peak_rss_mb()
    total = times["extract_s"] + times["masses_s"]
    return {
        "grid_shape": list(shape),
        "voxel_mm": voxel,
        "levels_in_volume": levels,
        "n_landmarks": len(lm.points),
        "n_segments": len(masses.segments),
        "make_case_s (child process, not timed against the target)": make_s,
        **times,
        "extract_plus_masses_s": total,
        "extract_plus_masses_cpu_s (process CPU time: the shared machine's wall clock is loaded)":
            times["extract_cpu_s"] + times["masses_cpu_s"],
        "extract_derived_plus_masses_s": times["extract_with_derived_subregions_s"] + times["masses_s"],
        "target_extract_plus_masses_s": TARGET_S,
        "meets_time_target": bool(total <= TARGET_S),
        "peak_rss_mb_before_load": rss_before,
        **peaks,
        "peak_rss_mb": peak,
        "target_peak_rss_mb": TARGET_PEAK_MB,
        "meets_memory_target": bool(peak <= TARGET_PEAK_MB),
        **comparison,
    }
