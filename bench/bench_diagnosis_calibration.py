"""Calibration of the patient-mode residual covariance (issue 8): is ``diag(sd^2) + pool`` the size of what a
no-effect subject's data actually scatter by?

The blind check's patient mode builds the diagnosis's uncertainty from ``N_UNCERTAINTY_POOL`` strength draws of the
CT-built model, each carrying one pool phantom's extraction error, plus ``POOL_INDEPENDENT_VARIANCE`` x their
per-observation variance on the diagonal (``diagnosis.model.with_anatomy``). If that covariance is right, the
no-effect baseline's generalised chi^2 follows chi^2(n): chi^2 / n near 1 and the adequacy check
(``ADEQUACY_ALPHA``) rejecting about alpha of the no-effect subjects.

Checked on the pool phantoms themselves, never on the blind subjects: leave one pool phantom out, treat it as the
patient (its ground-truth model with its own strength draw makes the data, with the blind check's measurement noise;
its CT-built model with nominal strengths is diagnosed), and build its covariance from the other pool phantoms'
extraction errors, exactly as ``diagnosis_side`` does for a blind subject (one pool member fewer). Per weight of the
diagonal term (``WEIGHTS``): median and mean chi^2 / n, the share rejected by the generalised chi^2 and by the Sidak
max-|z| bound. Quick: 3 phantoms, 5 noise draws.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

WEIGHTS: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
N_NOISE_DRAWS = 25
VOXEL_MM = 3.0


def _predictions(m: int, sdir: Path, cases, options, n_draws: int):
    """Pool phantom ``m``: predictions of its CT-built model (nominal, own strength draw, ``n_draws`` uncertainty
    draws) and of its ground-truth model."""
    from diagnosis.blindcheck import (
        UNCERTAINTY_SEED,
        build_subject,
        build_truth_subject,
        perturb_strengths,
        strength_seed,
    )
    from diagnosis.model import Variant, predict

    ct = build_subject(m, sdir, voxel_mm=VOXEL_MM, options=options, perturb=False)
    truth = build_truth_subject(m, sdir, voxel_mm=VOXEL_MM, options=options, ct_pm=ct)
    return {
        "nominal": predict(Variant(ct, cases, options)),
        "own": predict(Variant(perturb_strengths(ct, strength_seed(m)), cases, options)),
        "truth": predict(Variant(truth, cases, options)),
        "draws": [predict(Variant(perturb_strengths(ct, UNCERTAINTY_SEED + 100 * m + j), cases, options))
                  for j in range(n_draws)],
    }


def run(quick: bool) -> dict:
    from diagnosis.attribution import ADEQUACY_ALPHA, baseline_adequacy
    from diagnosis.blindcheck import (
        ANATOMY_POOL_OFFSET,
        N_UNCERTAINTY_POOL,
        NOISE_REL,
        blind_cases,
        blind_options,
        synthetic_measurements,
        with_extraction_error,
    )
    from diagnosis.model import POOL_INDEPENDENT_VARIANCE, observations, prediction_vector, with_anatomy

    t0 = time.perf_counter()
    n_pool = 3 if quick else N_UNCERTAINTY_POOL
    n_noise = 5 if quick else N_NOISE_DRAWS
    cases, options = tuple(blind_cases("deep")), blind_options("deep")
    base = Path(os.environ.get("LUMBARLOAD_BENCH_DIR") or tempfile.mkdtemp(prefix="bench_calibration_"))
    phantoms = [ANATOMY_POOL_OFFSET + j for j in range(n_pool)]
    preds = {m: _predictions(m, base / "subjects", cases, options, n_pool - 1) for m in phantoms}
    rng = np.random.default_rng(20261218)
    rows = []
    for m in phantoms:
        others = [o for o in phantoms if o != m]
        p = preds[m]
        pool = [with_extraction_error(d, preds[o]["own"], preds[o]["truth"]) for d, o in zip(p["draws"], others, strict=True)]
        for r in range(n_noise):
            meas = synthetic_measurements(p["truth"], cases, NOISE_REL, rng, f"pool_{m}_{r}")
            obs = observations(meas)
            vec = prediction_vector(p["nominal"], obs)
            pool_vecs = [prediction_vector(q, obs) for q in pool]
            for w in WEIGHTS:
                a = baseline_adequacy(with_anatomy(obs, vec, pool_vecs, independent=w), vec)
                rows.append({"phantom": m, "draw": r, "weight": w, "chi2": a.chi2, "n": a.n, "p_value": a.p_value,
                             "max_abs_z": a.max_abs_z, "z_bound": a.z_bound})
    per_weight = {}
    for w in WEIGHTS:
        sel = [x for x in rows if x["weight"] == w]
        ratio = np.array([x["chi2"] / x["n"] for x in sel])
        per_weight[f"{w:g}"] = {
            "chi2_per_n_median": float(np.median(ratio)), "chi2_per_n_mean": float(np.mean(ratio)),
            "chi2_per_n_by_phantom": {str(m): float(np.median([x["chi2"] / x["n"] for x in sel if x["phantom"] == m]))
                                      for m in phantoms},
            "rejected_chi2": float(np.mean([x["p_value"] < ADEQUACY_ALPHA for x in sel])),
            "rejected_max_z": float(np.mean([x["max_abs_z"] > x["z_bound"] for x in sel])),
        }
    return {"pool_phantoms": phantoms, "covariance_pool_size": n_pool - 1, "noise_draws": n_noise,
            "weights": list(WEIGHTS), "current_weight": POOL_INDEPENDENT_VARIANCE, "alpha": ADEQUACY_ALPHA,
            "per_weight": per_weight, "out_dir": str(base), "wall_s": time.perf_counter() - t0}
