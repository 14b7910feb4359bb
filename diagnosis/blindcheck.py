"""Withheld-effect check: measurements generated with a hidden effect on a subject the diagnosis does not
know, the truth sealed in a file the diagnosis never reads, then diagnosed and scored.

Per blind case: an effect (or none, or two together) at a magnitude drawn uniformly from its literature
range; a subject from a pool of generated phantoms (other lordosis, size, mass, fat; muscle strengths
perturbed per group, lognormal sd ``STRENGTH_SD``) that differs from the diagnosis subject (the reference
phantom); measurement noise (relative sd ``NOISE_REL``) on compression normalised to standing at
``BLIND_LEVELS`` and on erector-spinae (longissimus) activation as an EMG stand-in, for ``blind_cases()``. The real model is run at every hidden magnitude; the diagnosis
uses the reference subject's response surfaces only.

Detectability threshold of an effect (stated in the summary): the smallest departure from the neutral
value at which the effect changes the reference subject's predictions by sum (change / sd)^2 >=
``DETECT_CHI2`` (a 5-sigma signal at this noise). Scores over single-effect cases above the threshold:
top-1 / top-2 identification (ranking of held-out shrinkage, top-1 also requiring attribution), magnitude
error |fitted - true| / |true - neutral| (median), held-out gap shrinkage of the attributed model (median);
false-positive rate: no-effect cases attributed to any effect.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from pathlib import Path

import numpy as np

from diagnosis.attribution import MIN_SIGNAL_CHI2, response_surfaces
from diagnosis.diagnose import diagnose
from diagnosis.effects import Effect
from diagnosis.measurements import (
    ACTIVATION_PREFIX,
    MEASUREMENT_COLUMNS,
    STANDING_CASE,
    MeasurementError,
    validate_table,
)
from diagnosis.model import Variant, observations, predict, prediction_vector, residual_scale, with_anatomy

log = logging.getLogger(__name__)

NOISE_REL = 0.03
STRENGTH_SD = 0.10
DETECT_CHI2 = MIN_SIGNAL_CHI2
BLIND_LEVELS: tuple[str, ...] = ("L5_S1", "L4_L5", "L3_L4", "L2_L3")
#: Erector spinae EMG (normalised activation of longissimus) per case, sd max(EMG_SD_MIN, 9% of the value).
EMG_GROUP = "longissimus"
EMG_SD_MIN = 0.01
P_NONE = 0.15
P_PAIR = 0.15


def blind_cases():
    """The load cases of the blind check (moderate loads every subject's muscles can carry at 1 MPa)."""
    from musclemodel.types import LoadCase
    from pipeline.loadcases import select_load_cases

    cat = select_load_cases("standing,flexion_10,flexion_20,standing_10kg,flexion_10_10kg,arms_elevated,axial_rotation_20")
    extra = (
        LoadCase("flexion_5", trunk_flexion_deg=5.0),
        LoadCase("chest_5kg_20cm", hand_load_kg=5.0, hand_load_distance_cm=20.0, arm_elevation_deg=60.0),
        LoadCase("flexion_15_5kg_chest", trunk_flexion_deg=15.0, hand_load_kg=5.0, hand_load_distance_cm=10.0,
                 arm_elevation_deg=45.0),
        LoadCase("lateral_bending_10", lateral_bending_deg=10.0),
    )
    return tuple(cat) + extra


def subject_params(k: int, *, voxel_mm: float):
    """Phantom parameters of pool subject ``k`` (k = -1: the diagnosis/reference subject)."""
    from pipeline.generic import scaled_params

    base = scaled_params(sex="male", height_m=1.75, body_mass_kg=70.0, voxel_mm=voxel_mm)
    if k < 0:
        return base
    rng = np.random.default_rng(1000 + k)
    h = float(rng.uniform(1.62, 1.88))
    return base.replace(lordosis_deg=float(rng.uniform(25, 55)), height_m=h, vertebra_scale=float(np.clip(h / 1.75, 0.7, 1.3)),
                        body_mass_kg=float(rng.uniform(60, 88)), fat_fraction=float(rng.uniform(0.12, 0.32)),
                        sex="male" if k % 2 == 0 else "female", seed=20240601 + k)


def build_subject(k: int, cache_dir: Path, *, voxel_mm: float, options):
    """Patient model of subject ``k`` (phantom written once into ``cache_dir``; muscle strengths perturbed)."""
    from phantom import generate_phantom, write_phantom
    from pipeline.run import _inputs_from_phantom_files, build_patient_model

    d = Path(cache_dir) / ("reference" if k < 0 else f"subject_{k:02d}")
    files = write_phantom(generate_phantom(subject_params(k, voxel_mm=voxel_mm)), d)
    pm = build_patient_model(_inputs_from_phantom_files(files, d.name), options, timings={})
    if k >= 0:
        rng = np.random.default_rng(2000 + k)
        groups = sorted({m.group for m in pm.model.muscles})
        f = dict(zip(groups, np.exp(rng.normal(0.0, STRENGTH_SD, len(groups))), strict=True))
        muscles = tuple(dataclasses.replace(m, pcsa_mm2=m.pcsa_mm2 * f[m.group], max_force_n=m.max_force_n * f[m.group])
                        for m in pm.model.muscles)
        pm = dataclasses.replace(pm, model=dataclasses.replace(pm.model, muscles=muscles))
    return pm


def synthetic_measurements(pred, cases, noise_rel: float, rng, subject_id: str):
    """Measurements (ratio to standing of compression) from predictions, with relative Gaussian noise."""
    import pandas as pd

    rows = []
    for c in cases:
        for lv in BLIND_LEVELS:
            p = pred.get((c.name, lv, "compression_N"), math.nan)
            s = pred.get((STANDING_CASE, lv, "compression_N"), math.nan)
            if not (np.isfinite(p) and np.isfinite(s)):
                continue
            ratio = 1.0 if c.name == STANDING_CASE else p / s * (1.0 + noise_rel * rng.standard_normal())
            rows.append({"subject_id": subject_id, "load_case": c.name, "level": lv, "quantity": "ratio_to_standing",
                         "value": ratio, "sd": noise_rel * max(ratio, 1e-6), "normalisation": "standing",
                         "source": "blindcheck synthetic"})
        a = pred.get((c.name, "all", ACTIVATION_PREFIX + EMG_GROUP), math.nan)
        if np.isfinite(a):
            sd = max(EMG_SD_MIN, NOISE_REL * 3 * a)
            rows.append({"subject_id": subject_id, "load_case": c.name, "level": "all",
                         "quantity": ACTIVATION_PREFIX + EMG_GROUP, "value": a + sd * rng.standard_normal(), "sd": sd,
                         "normalisation": "absolute", "source": "blindcheck synthetic EMG"})
    return validate_table(pd.DataFrame(rows, columns=list(MEASUREMENT_COLUMNS)), f"blindcheck {subject_id}")


def detectability(surfaces, base_vec, obs_like) -> dict[str, float]:
    """Per effect the departure from neutral at which sum (change / sd)^2 reaches DETECT_CHI2 (inf: never)."""
    out = {}
    for name, s in surfaces.items():
        e = s.effect
        mat = s.matrix(obs_like)
        lo, hi = e.literature_range
        direction = 1.0 if hi - e.neutral >= e.neutral - lo else -1.0
        dense = np.linspace(e.neutral, hi if direction > 0 else lo, 101)
        if e.discrete:
            dense = np.array([g for g in s.grid if (g - e.neutral) * direction >= 0])
            dense.sort()
            if direction < 0:
                dense = dense[::-1]
        from diagnosis.attribution import _interp_rows

        vals = _interp_rows(s.grid, mat, np.sort(dense))
        if direction < 0:
            vals = vals[::-1]
        from diagnosis.attribution import _weights

        dv = np.where(np.isfinite(vals - base_vec[None]), vals - base_vec[None], 0.0)
        w = _weights(obs_like, np.arange(len(obs_like)))
        chi = np.einsum("ti,ij,tj->t", dv, w, dv)
        hit = np.flatnonzero(chi >= DETECT_CHI2)
        out[name] = float(abs(dense[hit[0]] - e.neutral)) if hit.size else math.inf
    return out


#: Pool subjects of the diagnosis (subject-variability covariance) are numbered from here: never blind subjects.
ANATOMY_POOL_OFFSET = 100


def run_blindcheck(n_cases: int, seed: int, out_dir, *, effects: tuple[Effect, ...] | None = None, n_subjects: int = 3,
                   n_anatomy: int = 4, voxel_mm: float = 3.0, n_bootstrap: int = 20, progress=None) -> dict:
    """Run ``n_cases`` blind cases; writes sealed/, cases.csv, summary.json, confusion.csv/png into ``out_dir``."""
    from diagnosis.effects import select_effects
    from lumbarload.atomic import write_text_atomic
    from pipeline.run import RunOptions

    out = Path(out_dir)
    (out / "sealed").mkdir(parents=True, exist_ok=True)
    effects = select_effects(None) if effects is None else effects
    options = RunOptions(individualise_muscles=False, figures=False, reserve_actuators=False)
    cases = blind_cases()
    ref = build_subject(-1, out / "subjects", voxel_mm=voxel_mm, options=options)
    ref_base = Variant(ref, cases, options)
    ref_pred = predict(ref_base)
    surfaces = response_surfaces(ref_base, effects, baseline=ref_pred, progress=progress)
    pool = [Variant(build_subject(k, out / "subjects", voxel_mm=voxel_mm, options=options), cases, options)
            for k in range(n_subjects)]
    pool_pred = [predict(v) for v in pool]
    anatomy_pred = [predict(Variant(build_subject(ANATOMY_POOL_OFFSET + k, out / "subjects", voxel_mm=voxel_mm,
                                                  options=options), cases, options)) for k in range(n_anatomy)]
    if progress is not None:
        progress(f"[blindcheck] reference + {n_subjects} subjects built; {len(effects)} effects")
    # detectability on the reference subject's noise-free measurements
    ref_meas = synthetic_measurements(ref_pred, cases, NOISE_REL, np.random.default_rng(0), "reference")
    obs_ref = observations(ref_meas)
    ref_vec = prediction_vector(ref_pred, obs_ref)
    obs_ref = with_anatomy(obs_ref, ref_vec, [prediction_vector(p, obs_ref) for p in anatomy_pred])
    thresholds = detectability(surfaces, ref_vec, obs_ref)
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n_cases):
        u = rng.uniform()
        k = int(rng.integers(0, n_subjects))
        if u < P_NONE:
            chosen = []
        elif u < P_NONE + P_PAIR:
            chosen = list(rng.choice(len(effects), 2, replace=False))
        else:
            chosen = [int(rng.integers(0, len(effects)))]
        truth = []
        v = pool[k]
        for j in chosen:
            e = effects[j]
            lo, hi = e.literature_range
            m = float(rng.choice([g for g in e.grid if g != e.neutral])) if e.discrete else float(rng.uniform(lo, hi))
            truth.append({"effect": e.name, "magnitude": m})
            v = e.apply(v, m)
        pred = pool_pred[k] if not chosen else predict(v)
        try:
            meas = synthetic_measurements(pred, cases, NOISE_REL, rng, f"blind_{i:04d}")
        except MeasurementError:  # the subject cannot stand with this effect: no data to diagnose
            rows.append({"case": i, "subject": k, "true_effects": "+".join(t["effect"] for t in truth) or "none",
                         "true_magnitudes": "+".join(f"{t['magnitude']:.4g}" for t in truth), "predicted": "unsolvable",
                         "above_threshold": False, "top1": False, "top2": False, "magnitude_error": math.nan,
                         "gap_shrink": math.nan})
            continue
        sealed = out / "sealed" / f"case_{i:04d}.json"
        write_text_atomic(sealed, json.dumps({"subject": k, "effects": truth}) + "\n")
        del truth  # the diagnosis below sees only ``meas``
        d = diagnose(meas, ref_base, effects, surfaces=surfaces, baseline=ref_pred, pool_predictions=anatomy_pred,
                     n_bootstrap=n_bootstrap,
                     seed=seed + i, verify=False)
        truth = json.loads(sealed.read_text(encoding="utf-8"))["effects"]  # unseal
        row = _score(i, k, truth, d, effects, thresholds)
        obs = observations(meas)
        row["effect_gap_closed"] = _effect_gap_closed(d, obs, prediction_vector(ref_pred, obs),
                                                      prediction_vector(pool_pred[k], obs)) if chosen else math.nan
        rows.append(row)
        if progress is not None and (i + 1) % 25 == 0:
            progress(f"[blindcheck] {i + 1}/{n_cases} cases")
    summary = summarise(rows, effects, thresholds)
    summary.update({"n_cases": n_cases, "seed": seed, "n_subjects": n_subjects, "n_anatomy_pool": n_anatomy, "voxel_mm": voxel_mm,
                    "noise_rel": NOISE_REL, "strength_sd": STRENGTH_SD, "detect_chi2": DETECT_CHI2,
                    "load_cases": [c.name for c in cases], "levels": list(BLIND_LEVELS)})
    import pandas as pd

    table = pd.DataFrame(rows)
    write_text_atomic(out / "cases.csv", table.to_csv(index=False))
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2, default=str) + "\n")
    _write_confusion(table, effects, out)
    return summary


def _effect_gap_closed(d, obs, ref_vec, subject_vec) -> float:
    """Share of the hidden effect's own change that the attributed model reproduces held out (truth-aware score):
    1 - RMSE(model change - true change) / RMSE(true change); model change = held-out prediction - reference
    baseline, true change = measured - the same subject without the effect (its anatomy part removed)."""
    if not d.combination or d.combination[-1].heldout_prediction is None:
        return 0.0
    scale = residual_scale(obs)
    true_change = (obs.value - subject_vec) / scale
    model_change = (d.combination[-1].heldout_prediction - ref_vec) / scale
    ok = np.isfinite(true_change) & np.isfinite(model_change)
    den = float(np.sqrt(np.mean(true_change[ok] ** 2))) if ok.any() else 0.0
    if den == 0:
        return math.nan
    return 1.0 - float(np.sqrt(np.mean((model_change[ok] - true_change[ok]) ** 2))) / den


def _score(i, k, truth, d, effects, thresholds) -> dict:
    neutral = {e.name: e.neutral for e in effects}
    names = [t["effect"] for t in truth]
    attributed = list(d.attributed)
    row = {"case": i, "subject": k, "true_effects": "+".join(names) or "none",
           "true_magnitudes": "+".join(f"{t['magnitude']:.4g}" for t in truth),
           "predicted": "+".join(attributed) or "none", "rank1": d.top[0] if d.top else "",
           "rank2": d.top[1] if len(d.top) > 1 else "", "above_threshold": False, "top1": False, "top2": False,
           "magnitude_error": math.nan, "gap_shrink": d.combination[-1].shrink if d.combination else 0.0,
           "baseline_rmse_pct": d.baseline_rmse_pct}
    if d.ranking:
        f = d.ranking[0]
        row.update({"rank1_shrink": f.shrink, "rank1_delta_chi2": f.chi2_baseline - f.chi2_fit,
                    "rank1_identifiable": all(f.identifiable), "rank1_magnitude": f.magnitude[0]})
    if len(truth) == 1:
        t = truth[0]
        row["above_threshold"] = bool(abs(t["magnitude"] - neutral[t["effect"]]) >= thresholds[t["effect"]])
        row["top1"] = bool(attributed[:1] == [t["effect"]])
        row["top2"] = t["effect"] in d.top[:2]
        fit = next(f for f in d.ranking if f.names[0] == t["effect"])
        dev = abs(t["magnitude"] - neutral[t["effect"]])
        row["magnitude_error"] = abs(fit.magnitude[0] - t["magnitude"]) / dev if dev > 0 else math.nan
        row["gap_shrink_true_effect"] = fit.shrink
    elif len(truth) == 2:
        row["top2"] = set(names) <= set(d.top[:2])
        row["top1"] = set(names) <= set(attributed)
    return row


def summarise(rows, effects, thresholds) -> dict:
    """The summary numbers of the blind check (see the module docstring)."""
    def med(x):
        x = [v for v in x if np.isfinite(v)]
        return float(np.median(x)) if x else math.nan

    unsolvable = [r for r in rows if r["predicted"] == "unsolvable"]
    rows = [r for r in rows if r["predicted"] != "unsolvable"]
    singles = [r for r in rows if "+" not in r["true_effects"] and r["true_effects"] != "none"]
    above = [r for r in singles if r["above_threshold"]]
    nones = [r for r in rows if r["true_effects"] == "none"]
    pairs = [r for r in rows if "+" in r["true_effects"]]
    per = []
    for e in effects:
        rs = [r for r in above if r["true_effects"] == e.name]
        allr = [r for r in singles if r["true_effects"] == e.name]
        per.append({"effect": e.name, "detectability_threshold": thresholds[e.name], "n_single": len(allr),
                    "n_above_threshold": len(rs), "top1_accuracy": float(np.mean([r["top1"] for r in rs])) if rs else math.nan,
                    "top2_accuracy": float(np.mean([r["top2"] for r in rs])) if rs else math.nan,
                    "magnitude_error_median": med([r["magnitude_error"] for r in rs]),
                    "gap_shrink_median": med([r["gap_shrink"] for r in rs]),
                    "effect_gap_closed_median": med([r.get("effect_gap_closed", math.nan) for r in rs])})
    return {
        "top1_accuracy": float(np.mean([r["top1"] for r in above])) if above else math.nan,
        "top2_accuracy": float(np.mean([r["top2"] for r in above])) if above else math.nan,
        "magnitude_error_median": med([r["magnitude_error"] for r in above]),
        "gap_shrink_median": med([r["gap_shrink"] for r in above]),
        "effect_gap_closed_median": med([r.get("effect_gap_closed", math.nan) for r in above]),
        "false_positive_rate": float(np.mean([r["predicted"] != "none" for r in nones])) if nones else math.nan,
        "n_unsolvable": len(unsolvable), "n_above_threshold": len(above), "n_single": len(singles), "n_none": len(nones), "n_pairs": len(pairs),
        "pair_both_attributed_rate": float(np.mean([r["top1"] for r in pairs])) if pairs else math.nan,
        "pair_both_in_top2_rate": float(np.mean([r["top2"] for r in pairs])) if pairs else math.nan,
        "top1_accuracy_all_single": float(np.mean([r["top1"] for r in singles])) if singles else math.nan,
        "detectability_thresholds": thresholds,
        "per_effect": per,
    }


def _write_confusion(table, effects, out: Path) -> None:
    import pandas as pd

    from lumbarload.atomic import atomic_path, write_text_atomic

    single = table[~table["true_effects"].str.contains(r"\+")]
    labels = ["none", *[e.name for e in effects]]
    pred = single["predicted"].map(lambda p: p.split("+")[0])
    cm = pd.crosstab(pd.Categorical(single["true_effects"], labels), pd.Categorical(pred, labels), dropna=False)
    cm.index.name, cm.columns.name = "true", "predicted"
    write_text_atomic(out / "confusion.csv", cm.to_csv())
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 6))
    ax.imshow(cm.to_numpy(), cmap="Blues")
    ax.set_xticks(range(len(labels)), labels, rotation=45, ha="right", fontsize=7)
    ax.set_yticks(range(len(labels)), labels, fontsize=7)
    for (a, b), v in np.ndenumerate(cm.to_numpy()):
        ax.text(b, a, str(v), ha="center", va="center", fontsize=7)
    ax.set_xlabel("predicted (first attributed)")
    ax.set_ylabel("true (single-effect and none cases)")
    fig.tight_layout()
    with atomic_path(out / "confusion.png") as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
