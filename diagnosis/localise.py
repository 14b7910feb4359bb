"""Where the gap lies: residuals per load case, level and quantity, and the load-case features they follow.

Per feature of a load case (``FEATURES``): the least-squares slope of the relative residual (percent), Pearson r
and a bootstrap 68% interval of the slope; per level: the mean relative residual with a bootstrap 68% interval,
and the RMSE. Both bootstraps resample load cases: a case's observations share its posture, load and muscle
solution, so resampling them one by one would narrow the intervals (300 synthetic data sets of 40 cases with six
observations each: the slope's 68% interval covered the true slope in 0.27 of them; resampling cases, 0.63).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from lumbarload.diagnosis.effects import hand_load_moment_n_m
from lumbarload.diagnosis.model import Observations, relative_residuals
from lumbarload.pipeline.figures import pyplot, save_png

FEATURES: tuple[str, ...] = (
    "trunk_flexion_deg", "hand_moment_L4_L5_n_m", "hand_load_distance_cm", "hand_load_kg", "arm_elevation_deg",
    "lateral_bending_deg", "axial_rotation_deg",
)


def case_features(model, cases) -> dict[str, dict[str, float]]:
    """``case name -> feature -> value`` (deg, N m, cm, kg) for the given ``LoadCase`` objects on ``model`` (a
    SpineModel)."""
    return {c.name: {
        "trunk_flexion_deg": c.trunk_flexion_deg, "hand_moment_L4_L5_n_m": hand_load_moment_n_m(model, c),
        "hand_load_distance_cm": c.hand_load_distance_cm if c.hand_load_kg > 0 else 0.0,
        "hand_load_kg": c.hand_load_kg, "arm_elevation_deg": c.arm_elevation_deg,
        "lateral_bending_deg": abs(c.lateral_bending_deg), "axial_rotation_deg": abs(c.axial_rotation_deg),
    } for c in cases}


@dataclass(frozen=True, eq=False)
class Localisation:
    """Residual table (pandas) and per-feature / per-level summaries."""

    residuals: object  # DataFrame: load_case, level, quantity, measured, predicted, residual_pct, z, features...
    features: dict  # feature -> {slope_pct_per_unit, slope_ci68, pearson_r, n_distinct, testable}
    levels: dict  # level -> {mean_residual_pct, mean_residual_ci68, rmse_pct, n, n_cases}

    def to_dict(self) -> dict:
        return {"features": self.features, "levels": self.levels, "residuals": self.residuals.to_dict("records")}


def localise(obs: Observations, pred_vec, features: dict, *, n_bootstrap: int = 200, seed: int = 0) -> Localisation:
    """Residuals of the baseline prediction ``pred_vec`` against ``obs`` (``z`` on ``Observations.measurement_sd``),
    their feature trends and level summaries; one generator seeded with ``seed`` draws the features' bootstraps
    (in ``FEATURES`` order), then the levels'."""
    rel = 100.0 * relative_residuals(pred_vec, obs)
    df = pd.DataFrame({
        "load_case": list(obs.case), "level": [k[1] for k in obs.key], "quantity": list(obs.rows["quantity"]),
        "measured": obs.value, "predicted": pred_vec, "residual_pct": rel,
        "z": (pred_vec - obs.value) / obs.measurement_sd,
    })
    for f in FEATURES:
        df[f] = [features.get(c, {}).get(f, math.nan) for c in obs.case]
    ok = df[np.isfinite(df["residual_pct"])]
    rng = np.random.default_rng(seed)
    case, y = ok["load_case"].to_numpy(str), ok["residual_pct"].to_numpy(float)
    feats = {f: feature_trend(ok[f].to_numpy(float), y, case, rng, n_bootstrap) for f in FEATURES}
    return Localisation(df, feats, level_summaries(ok, rng, n_bootstrap))


def case_counts(rng: np.random.Generator, n_cases: int, n_bootstrap: int) -> np.ndarray:
    """(n_bootstrap, n_cases): how often each load case is drawn in each resample of the cases with replacement."""
    draw = rng.integers(0, n_cases, (n_bootstrap, n_cases))
    counts = np.bincount((draw + n_cases * np.arange(n_bootstrap)[:, None]).ravel(), minlength=n_bootstrap * n_cases)
    return counts.reshape(n_bootstrap, n_cases).astype(float)


def feature_trend(x, y, case, rng: np.random.Generator, n_bootstrap: int) -> dict:
    """``{testable, n_distinct, slope_pct_per_unit, slope_ci68, pearson_r}`` of residuals ``y`` (percent) against
    one feature ``x`` (rows with a finite ``x``; ``case`` the load case of each row); the interval over resamples
    of the cases (those holding a single feature value skipped). Not testable below three distinct values."""
    at = np.isfinite(x)
    x, y, case = x[at], y[at], case[at]
    nd = len(np.unique(x))
    if nd < 3:
        return {"testable": False, "n_distinct": nd, "slope_pct_per_unit": math.nan, "slope_ci68": [math.nan, math.nan],
                "pearson_r": math.nan}
    slope = float(np.polyfit(x, y, 1)[0])
    # per-case sums of the least-squares normal equations (x centred); a resample adds them with its case counts
    code = np.unique(case, return_inverse=True)[1]
    n_cases = int(code.max()) + 1
    xc = x - x.mean()
    sums = np.stack([np.bincount(code, weights=w, minlength=n_cases) for w in (np.ones_like(xc), xc, y, xc * xc, xc * y)], axis=1)
    x_min, x_max = pd.Series(x).groupby(code).agg(["min", "max"]).to_numpy().T
    counts = case_counts(rng, n_cases, n_bootstrap)
    n, sx, sy, sxx, sxy = (counts @ sums).T
    drawn = counts > 0
    spread = np.where(drawn, x_max, -np.inf).max(axis=1) > np.where(drawn, x_min, np.inf).min(axis=1)
    boots = ((n * sxy - sx * sy) / np.where(spread, n * sxx - sx**2, 1.0))[spread]
    ci = [float(np.percentile(boots, 16)), float(np.percentile(boots, 84))] if len(boots) else [math.nan, math.nan]
    r = float(np.corrcoef(x, y)[0, 1]) if np.std(y) > 0 else math.nan
    return {"testable": True, "n_distinct": nd, "slope_pct_per_unit": slope, "slope_ci68": ci, "pearson_r": r}


def level_summaries(residuals, rng: np.random.Generator, n_bootstrap: int) -> dict:
    """``level -> {mean_residual_pct, mean_residual_ci68, rmse_pct, n, n_cases}`` of a residual table (finite
    residuals); the interval over resamples of the level's cases (NaN below two cases)."""
    case_code = np.unique(residuals["load_case"].to_numpy(str), return_inverse=True)[1]
    level, res = residuals["level"].to_numpy(str), residuals["residual_pct"].to_numpy(float)
    out = {}
    for lv in np.unique(level):
        at = level == lv
        r = res[at]
        case_of_obs = np.unique(case_code[at], return_inverse=True)[1]
        case_sum, case_n = np.bincount(case_of_obs, weights=r), np.bincount(case_of_obs).astype(float)
        ci = [math.nan, math.nan]
        if len(case_sum) >= 2 and n_bootstrap > 0:
            counts = case_counts(rng, len(case_sum), n_bootstrap)
            means = (counts @ case_sum) / (counts @ case_n)
            ci = [float(np.percentile(means, 16)), float(np.percentile(means, 84))]
        out[str(lv)] = {"mean_residual_pct": float(np.mean(r)), "mean_residual_ci68": ci,
                        "rmse_pct": float(np.sqrt(np.mean(r**2))), "n": len(r), "n_cases": len(case_sum)}
    return out


def format_level(level: str, summary: dict) -> str:
    """One level of the report's "Per level:" line: mean residual, its 68% interval, observations and cases."""
    lo, hi = summary["mean_residual_ci68"]
    ci = f"68% CI [{lo:+.1f}, {hi:+.1f}]" if np.isfinite(lo) and np.isfinite(hi) else "no CI"
    return f"{level} mean {summary['mean_residual_pct']:+.1f}% ({ci}; n={summary['n']} in {summary['n_cases']} case{'s' if summary['n_cases'] != 1 else ''})"


def plot_features(loc: Localisation, path) -> Path:
    """Figure: relative residual (percent) against each feature, one panel per feature."""
    fig, axes = pyplot().subplots(2, 4, figsize=(14, 6.5))
    df = loc.residuals
    for ax, f in zip(axes.ravel(), FEATURES, strict=False):
        for lv, g in df.groupby("level"):
            ax.plot(g[f], g["residual_pct"], "o", label=str(lv), alpha=0.8)
        info = loc.features[f]
        title = f if not info["testable"] else f"{f}\nslope {info['slope_pct_per_unit']:+.2f} %/unit, r={info['pearson_r']:+.2f}"
        ax.set_title(title, fontsize=8)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_ylabel("residual (%)", fontsize=8)
    axes.ravel()[-1].axis("off")
    axes.ravel()[0].legend(fontsize=7)
    fig.tight_layout()
    return save_png(fig, path, dpi=90)
