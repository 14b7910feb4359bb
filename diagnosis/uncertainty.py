"""The model-uncertainty pool ``diagnose`` and the blind check share: strength draws of the diagnosed model (the
prior of the strengths nobody measured), each carrying the CT-extraction error of one generated pool phantom (its
ground-truth model minus the model the pipeline builds from its CT and masks), and the subjects it is sampled on."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.util
import json
import logging
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from lumbarload.atomic import write_text_atomic
from lumbarload.diagnosis.measurements import ACTIVATION_PREFIX
from lumbarload.diagnosis.model import Variant, predict
from lumbarload.jobs import gather, submit_all
from lumbarload.phantom import generate_phantom, write_phantom
from lumbarload.phantom.truth import load_truth, truth_to_segment_masses, truth_to_spine_landmarks
from lumbarload.pipeline.generic import scaled_params
from lumbarload.pipeline.inputs import inputs_from_phantom_files
from lumbarload.pipeline.mechanics import build_patient_spine_model
from lumbarload.pipeline.run import build_patient_model

log = logging.getLogger(__name__)

#: Voxel size of the pool phantoms (and of the blind check's subjects), mm: the resolution of TotalSegmentator's
#: default ``total`` task, the masks our users bring. Extraction error per blind observation (sigma RMS, phantoms
#: 100-103 and subjects 1-2): 0.68 at 3 mm, 0.43 at 2 mm, 0.34 at 1.5 mm; 1.5 mm builds a subject in 10-20 s.
POOL_VOXEL_MM = 1.5
#: Lognormal sd of each muscle group's strength about the model's nominal one (the prior of the unknown strengths).
STRENGTH_SD = 0.10


def subject_params(k: int, *, voxel_mm: float):
    """Phantom parameters of pool subject ``k`` (k = -1: the diagnosis/reference subject)."""
    base = scaled_params(sex="male", height_m=1.75, body_mass_kg=70.0, voxel_mm=voxel_mm)
    if k < 0:
        return base
    rng = np.random.default_rng(1000 + k)
    h = float(rng.uniform(1.62, 1.88))
    return base.replace(lordosis_deg=float(rng.uniform(25, 55)), height_m=h, vertebra_scale=float(np.clip(h / 1.75, 0.7, 1.3)),
                        body_mass_kg=float(rng.uniform(60, 88)), fat_fraction=float(rng.uniform(0.12, 0.32)),
                        sex="male" if k % 2 == 0 else "female", seed=20240601 + k)


def perturb_strengths(pm, seed: int):
    """``pm`` with each muscle group's PCSA and maximal force times a lognormal factor (``STRENGTH_SD``)."""
    rng = np.random.default_rng(seed)
    groups = sorted({m.group for m in pm.model.muscles})
    f = dict(zip(groups, np.exp(rng.normal(0.0, STRENGTH_SD, len(groups))), strict=True))
    muscles = tuple(dataclasses.replace(m, pcsa_mm2=m.pcsa_mm2 * f[m.group], max_force_n=m.max_force_n * f[m.group])
                    for m in pm.model.muscles)
    return dataclasses.replace(pm, model=dataclasses.replace(pm.model, muscles=muscles))


def _phantom(k: int, cache_dir: Path, voxel_mm: float):
    """Phantom ``k`` generated, its files written into ``cache_dir``'s subject folder ``d``: (phantom, files, d)."""
    d = Path(cache_dir) / ("reference" if k < 0 else f"subject_{k:02d}")
    ph = generate_phantom(subject_params(k, voxel_mm=voxel_mm))
    return ph, write_phantom(ph, d), d


def strength_seed(k: int) -> int:
    """Seed of subject ``k``'s strength draw, shared by its CT-built and ground-truth models."""
    return 2000 + k


def subject_model(files, patient_id: str, options, **kw):
    """The pipeline's patient model of a generated subject from what its segmentation gives:
    TotalSegmentator's folder with SPINEPS subregions, the usual pair for a lumbar CT (without hip and rib
    masks the pelvis landmarks are 30-50 mm off); no registration check (a phantom's CT and masks are
    registered by construction)."""
    inputs = inputs_from_phantom_files(files, patient_id, convention="totalseg_folder")
    inputs = dataclasses.replace(inputs, subregions=Path(files.verse_subregions))
    options = dataclasses.replace(options, registration_check=False)
    return build_patient_model(inputs, options, timings={}, **kw)


def build_subject(k: int, cache_dir: Path, *, voxel_mm: float, options, perturb: bool = True):
    """Patient model of subject ``k`` built by the pipeline from its phantom's CT and masks (written into
    ``cache_dir``); pool subjects (k >= 0) get perturbed strengths unless ``perturb`` is False."""
    _, files, d = _phantom(k, cache_dir, voxel_mm)
    pm = subject_model(files, d.name, options)
    return perturb_strengths(pm, strength_seed(k)) if k >= 0 and perturb else pm


def build_truth_subject(k: int, cache_dir: Path, *, voxel_mm: float, options, ct_pm=None):
    """Ground-truth model of pool subject ``k``: the phantom's analytic landmarks and masses, strengths perturbed as
    in ``build_subject``; ``ct_pm``: its CT-built model (the images are reused)."""
    d = Path(cache_dir) / f"subject_{k:02d}"
    if ct_pm is not None and (d / "truth.json").exists():  # written with the CT by ``build_subject``
        truth = load_truth(d / "truth.json")
    else:
        ph, files, d = _phantom(k, cache_dir, voxel_mm)
        truth = ph.truth
        ct_pm = subject_model(files, d.name, options, with_model=False)
    lm = truth_to_spine_landmarks(truth, case_id=d.name)
    masses = truth_to_segment_masses(truth)
    model = build_patient_spine_model(ct_pm.images, lm, masses, options)
    pm = dataclasses.replace(ct_pm, landmarks=lm, masses=masses, model=model, extras={})
    return perturb_strengths(pm, strength_seed(k))


#: Size of the uncertainty pool: 8 draws, a rank-8 covariance beside the measurements' own sd; building their
#: 8 phantoms x 2 models, when not stored, costs about a minute per diagnosis side.
N_UNCERTAINTY_POOL = 8
#: Pool subjects are numbered from here: never blind subjects.
ANATOMY_POOL_OFFSET = 100
#: Seeds of the pool's strength draws (never a blind subject's own draw, ``strength_seed``).
UNCERTAINTY_SEED = 50_000
#: Environment variable naming the folder where extraction-error samples are kept between runs (default
#: ``~/.cache/lumbarload``; ``diagnose --no-cache`` keeps nothing).
CACHE_ENV = "LUMBARLOAD_CACHE_DIR"
#: The packages and modules whose code and data an extraction-error sample depends on (a change to any of their
#: files: a new key); not the rest of the diagnosis, which never enters a sample.
CODE_PACKAGES: tuple[str, ...] = ("lumbarload", "lumbarload.landmarks", "lumbarload.phantom", "lumbarload.musclemodel",
                                  "lumbarload.solvers", "lumbarload.pipeline")
CODE_MODULES: tuple[str, ...] = ("lumbarload.diagnosis.model", "lumbarload.diagnosis.measurements",
                                 "lumbarload.diagnosis.uncertainty")
_CODE_SUFFIXES = (".py", ".csv", ".toml", ".json")
#: Extraction-error samples shipped for ``diagnose``'s defaults (``tools/pool_data.py``), keyed like the cache.
PACKAGED_SAMPLES = Path(__file__).parent / "data" / "pool_extraction_errors.json"


def cache_dir() -> Path:
    """Where ``diagnose`` keeps extraction-error samples between runs (``CACHE_ENV``, else ~/.cache/lumbarload)."""
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "lumbarload")


@functools.cache
def code_digest() -> str:
    """sha256 over the files of ``CODE_PACKAGES`` and ``CODE_MODULES``."""
    h = hashlib.sha256()
    for name in CODE_PACKAGES:
        root = Path(importlib.util.find_spec(name).submodule_search_locations[0])
        for f in sorted(p for p in root.rglob("*") if p.suffix in _CODE_SUFFIXES and "__pycache__" not in p.parts):
            h.update(f"{name}/{f.relative_to(root).as_posix()}\n".encode())
            h.update(f.read_bytes())
    for name in CODE_MODULES:
        h.update(f"{name}\n".encode())
        h.update(Path(importlib.util.find_spec(name).origin).read_bytes())
    return h.hexdigest()


def sample_key(j: int, cases, options, voxel_mm: float) -> str:
    """Key of extraction-error sample ``j`` for these cases, options and voxel size, with this code."""
    key = json.dumps({"sample": j, "cases": [repr(c) for c in cases], "options": repr(options),
                      "voxel_mm": float(voxel_mm), "code": code_digest()}, sort_keys=True)
    return hashlib.sha256(key.encode()).hexdigest()


def sample_cache_path(cache: Path, j: int, cases, options, voxel_mm: float) -> Path:
    """The cache file of extraction-error sample ``j`` (``sample_key``)."""
    return Path(cache) / "extraction_error" / f"{sample_key(j, cases, options, voxel_mm)}.json"


@functools.cache
def packaged_samples() -> dict:
    """The shipped samples (``PACKAGED_SAMPLES``) by key; empty when the file is absent."""
    if not PACKAGED_SAMPLES.is_file():
        return {}
    return json.loads(PACKAGED_SAMPLES.read_text(encoding="utf-8"))["samples"]


def stored_sample(j: int, cases, options, voxel_mm: float, cache: Path | None,
                  packaged: bool = True) -> tuple[dict, dict] | None:
    """Sample ``j`` from ``cache`` (a damaged entry counts as absent), else (``packaged``) from the shipped samples;
    None when neither holds it for this code, these cases and options."""
    if cache is not None:
        path = sample_cache_path(cache, j, cases, options, voxel_mm)
        if path.is_file():
            try:
                ct_rows, truth_rows = json.loads(path.read_text(encoding="utf-8"))
                return _from_json(ct_rows), _from_json(truth_rows)
            except (ValueError, TypeError, OSError) as exc:  # a damaged entry is computed afresh and replaced
                log.info("extraction-error cache %s unreadable (%s): recomputed", path, exc)
    shipped = packaged_samples().get(sample_key(j, cases, options, voxel_mm)) if packaged else None
    return None if shipped is None else (_from_json(shipped[0]), _from_json(shipped[1]))


def _to_json(pred: dict) -> list:
    return [[*k, v] for k, v in pred.items()]


def _from_json(rows: list) -> dict:
    return {tuple(r[:-1]): float(r[-1]) for r in rows}


def extraction_error(j: int, *, subjects_dir: Path, cases, options, voxel_mm: float,
                     cache: Path | None = None, packaged: bool = True) -> tuple[dict, dict]:
    """One sample of the pipeline's extraction error: the predictions of pool phantom ``ANATOMY_POOL_OFFSET + j``'s
    CT-built and ground-truth models with the same perturbed strengths. Read from ``cache`` (``sample_cache_path``)
    or, with ``packaged``, the shipped samples when stored there, else computed and written into ``cache``."""
    stored = stored_sample(j, cases, options, voxel_mm, cache, packaged)
    if stored is not None:
        return stored
    m = ANATOMY_POOL_OFFSET + j
    ct = build_subject(m, subjects_dir, voxel_mm=voxel_mm, options=options, perturb=False)
    truth = build_truth_subject(m, subjects_dir, voxel_mm=voxel_mm, options=options, ct_pm=ct)
    out = predict(Variant(perturb_strengths(ct, strength_seed(m)), cases, options)), predict(Variant(truth, cases, options))
    if cache is not None:
        path = sample_cache_path(cache, j, cases, options, voxel_mm)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, json.dumps([_to_json(out[0]), _to_json(out[1])]) + "\n")
    return out


def start_extraction_errors(n: int, subjects_dir: Path, *, cases, options, voxel_mm: float, pool=None,
                            cache: Path | None = None, packaged: bool = True) -> list:
    """Start samples j = 0 .. n - 1 of ``extraction_error`` on ``pool``'s processes (None, or a stored sample: read
    or computed here by ``lumbarload.jobs.gather``, which collects them in order)."""
    one = functools.partial(extraction_error, subjects_dir=Path(subjects_dir), cases=tuple(cases), options=options,
                            voxel_mm=voxel_mm, cache=cache, packaged=packaged)
    cached = [n_stored(cache, [j], cases, options, voxel_mm, packaged) == 1 for j in range(n)]
    built = iter(submit_all(pool, one, [j for j in range(n) if not cached[j]]))
    return [functools.partial(one, j) if cached[j] else next(built) for j in range(n)]


def n_stored(cache: Path | None, samples, cases, options, voxel_mm: float, packaged: bool = True) -> int:
    """How many of ``samples`` (indices) the cache or (``packaged``) the shipped samples hold."""
    keys = packaged_samples() if packaged else {}
    return sum((cache is not None and sample_cache_path(cache, j, cases, options, voxel_mm).is_file())
               or sample_key(j, cases, options, voxel_mm) in keys for j in samples)


def with_extraction_error(pred: dict, ct_pred: dict, truth_pred: dict) -> dict:
    """``pred`` carrying another subject's extraction error: forces and pressures scaled by truth / CT-built,
    activations shifted by truth - CT-built; NaN where either model did not solve the entry."""
    out = {}
    for key, v in pred.items():
        c, t = ct_pred.get(key, math.nan), truth_pred.get(key, math.nan)
        if str(key[2]).startswith(ACTIVATION_PREFIX):
            out[key] = v + (t - c)
        else:
            out[key] = v * t / c if c and math.isfinite(c) else math.nan
    return out


def uncertainty_pool(pm, cases, options, *, n: int, seed: int, subjects_dir: Path | None = None,
                     voxel_mm: float = POOL_VOXEL_MM, errors=None) -> tuple[dict, ...]:
    """Predictions of ``pm``'s uncertainty pool: ``n`` strength draws (seeds ``seed`` ..), each carrying the
    extraction error of one pool phantom (``errors`` when the caller has them, else built in ``subjects_dir``);
    strength draws only without either."""
    draws = [predict(Variant(perturb_strengths(pm, seed + j), cases, options)) for j in range(n)]
    if subjects_dir is None and errors is None:
        return tuple(draws)
    if errors is None:
        errors = gather(start_extraction_errors(n, subjects_dir, cases=cases, options=options, voxel_mm=voxel_mm))
    return tuple(with_extraction_error(p, *e) for p, e in zip(draws, errors, strict=True))


def model_uncertainty_pool(pm, cases, options, kind: str, n: int, seed: int, errors=None) -> tuple[dict, ...]:
    """The pool of ``diagnose --model-uncertainty kind`` (``uncertainty_pool``); without the extraction errors
    (``errors``) ``full`` builds its pool phantoms in a temporary folder, removed afterwards."""
    if kind == "none":
        return ()
    seed = UNCERTAINTY_SEED + seed
    if kind == "strengths":
        return uncertainty_pool(pm, cases, options, n=n, seed=seed)
    if errors is not None:
        return uncertainty_pool(pm, cases, options, n=n, seed=seed, errors=errors)
    with tempfile.TemporaryDirectory(prefix="lumbarload_uncertainty_") as work:
        return uncertainty_pool(pm, cases, options, n=n, seed=seed, subjects_dir=Path(work))


def describe_model_uncertainty(kind: str, n_draws: int) -> tuple[dict, str]:
    """The ``--model-uncertainty`` a report carries: its JSON fields and the sentence of gap_report.md."""
    strengths = f"{n_draws} draws of the muscle strengths (lognormal sd {STRENGTH_SD:g} per group)"
    sentence = {"full": f"{strengths}, each with the CT-extraction error of one pool phantom",
                "strengths": strengths, "none": "none (the measurements' sd only)"}[kind]
    fields = {"kind": kind, "draws": n_draws, "strength_sd": STRENGTH_SD,
              "extraction_error_phantoms": n_draws if kind == "full" else 0}
    return fields, sentence
