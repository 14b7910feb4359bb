"""Which effect closes the gap, and how far: response surfaces, held-out fits, bootstrap, greedy combinations,
identifiability and the adequacy verdict.

Fits interpolate the real model's predictions between grid magnitudes (``response_surfaces``) and minimise the
generalised sum z^2 (noise + subject-variability covariance) in the measurement's normalisation (``_Model``); an
effect wanted only at an implausible magnitude is ranked, never attributed. Held-out scoring leaves one load case
out (and one study, with several); the gap is the RMSE of the relative residuals (percent) less the
measurement noise (``noise_removed_rms``). Combinations assume the effects' changes add
(``greedy_combination``); one removing less than most of the excess chi^2 (``judge_combination``) may be a
part of the gap (``attributed_as_part``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2 as chi2_dist
from scipy.stats import norm

from lumbarload.diagnosis.effects import Effect
from lumbarload.diagnosis.model import (
    Observations,
    Predictions,
    Variant,
    predict,
    prediction_vector,
    residual_scale,
)
from lumbarload.jobs import TaskLog, gather, submit_all

#: Points of the dense magnitude grid a fit searches between the surface's grid points.
FIT_POINTS = 121
#: An objective whose range over the grid is below this (sum z^2 units) is flat: not identifiable.
FLAT_CHI2 = 1.0
#: Two effects whose standardised sensitivity vectors have |cosine| above this are collinear.
COLLINEAR_COS = 0.95
#: Attribution: held-out and in-sample generalised sum z^2 both drop by >= MIN_DELTA_CHI2 (a likelihood-ratio test
#: at about p = 0.003 for one parameter) and the held-out RMSE shrinks by >= MIN_SHRINK.
MIN_SHRINK = 0.10
MIN_DELTA_CHI2 = 9.0
#: The fitted change must be a 5-sigma signal: change^T C^-1 change >= this, C the residual covariance (the same
#: criterion defines the blind check's detectability threshold).
MIN_SIGNAL_CHI2 = 25.0
#: A fit is credible when its magnitude or 68% interval meets the literature range widened by this fraction of its
#: width on each side (the model is never the subject's: a blind co-contraction of 4.8% fits at 5.1%).
CREDIBLE_MARGIN = 0.10
#: The gap report gives the gap shrink also for a stated sd this fraction smaller and larger.
NOISE_SD_SENSITIVITY = 0.2
#: Penalty (sum z^2) per observation a magnitude leaves unsolved that the baseline solved: a 3-sigma miss, not a
#: hard bound (the diagnosed subject's muscles may be weaker than the measured subject's).
UNSOLVED_PENALTY = 9.0
#: Grid points per task of a parallel ``response_surfaces`` (the model is pickled once per task).
POINTS_PER_TASK = 8
#: Significance level of the adequacy verdict (held-out chi^2 and, via ``sidak_bound``, the worst observation); 1%:
#: a held-out chi^2 is only approximately chi^2(n), a little inflated even for the truth.
ADEQUACY_ALPHA = 0.01
#: A combination explains most of the gap when its held-out predictions remove at least this share of the baseline's
#: excess generalised chi^2 (chi^2 - n); else it is a part (``attributed_as_part``) or a candidate. A majority.
MIN_EXPLAINED_SHARE = 0.5
#: A part of the gap is named only when it takes at least this share of the noise-removed held-out gap
#: (``EffectFit.gap_shrink``): beside a structural mismatch an effect unrelated to it absorbs some of the mismatch by
#: projection. Set on the blind check's development seed (20261225, docs/blindcheck_second_world.md): there the
#: pure-structure cases' parts took 0.13-0.24 of the gap, the true effects' parts above the detection limit more.
MIN_PART_GAP_SHRINK = 0.25


@dataclass(frozen=True, eq=False)
class ResponseSurface:
    """Real-model predictions of one effect at each grid magnitude (``predictions[k]`` at ``grid[k]``)."""

    effect: Effect
    grid: NDArray[np.float64]
    predictions: tuple  # Predictions per grid point

    def matrix(self, obs: Observations) -> NDArray[np.float64]:
        """(n_grid, n_obs) predictions in the measurement normalisation."""
        return np.stack([prediction_vector(p, obs) for p in self.predictions])


def _predict_at(base: Variant, points: tuple[tuple[Effect, float], ...]) -> list[Predictions]:
    return [predict(effect.apply(base, value)) for effect, value in points]


def start_response_surfaces(base: Variant, effects: Sequence[Effect], pool=None) -> list:
    """Start the real-model runs of every effect's non-neutral grid points on ``pool``'s processes
    (``lumbarload.jobs.submit_all``; None: computed later by ``response_surfaces``)."""
    points = [(e, float(g)) for e in effects for g in e.grid if float(g) != float(e.neutral)]
    # the workers need the model, not the images it was built from
    sent = base if pool is None else dataclasses.replace(base, pm=dataclasses.replace(base.pm, images=None))
    chunks = [tuple(points[k:k + POINTS_PER_TASK]) for k in range(0, len(points), POINTS_PER_TASK)]
    return submit_all(pool, functools.partial(_predict_at, sent), chunks)


def response_surfaces(base: Variant, effects: Sequence[Effect], *, baseline: Predictions | None = None,
                      progress=None, pool=None, tally: TaskLog | None = None, started: list | None = None,
                      ) -> dict[str, ResponseSurface]:
    """Every effect on its grid with the real model (the neutral point reuses the baseline); ``pool``: worker
    processes, ``started``: the runs ``start_response_surfaces`` started, ``tally``: where their warnings go."""
    started = start_response_surfaces(base, effects, pool) if started is None else started
    baseline = predict(base) if baseline is None else baseline
    found = iter([p for chunk in gather(started, tally) for p in chunk])
    out = {}
    for e in effects:
        preds = tuple(baseline if float(g) == float(e.neutral) else next(found) for g in e.grid)
        out[e.name] = ResponseSurface(e, np.array(e.grid, dtype=np.float64), preds)
        if progress is not None:
            progress(f"[diagnose] response surface of {e.name}: {len(e.grid)} magnitudes")
    return out


def interp_rows(grid: NDArray, mat: NDArray, thetas: NDArray) -> NDArray:
    """Linear interpolation of each column of ``mat`` (n_grid, n) at ``thetas`` (t,) -> (t, n)."""
    idx = np.clip(np.searchsorted(grid, thetas, side="right") - 1, 0, len(grid) - 2)
    w = ((thetas - grid[idx]) / (grid[idx + 1] - grid[idx]))[:, None]
    lo, hi = mat[idx], mat[idx + 1]
    # at a grid point the neighbour's value does not matter (an unsolved neighbour must not give NaN)
    return np.where(w == 1.0, hi, np.where(w == 0.0, lo, lo * (1 - w) + hi * w))


#: Inverse covariances per observation set (by identity) and row subset, asked for hundreds of times per
#: diagnosis by fits, folds and bootstraps; cleared per set beyond ``_WEIGHTS_MAX``.
_WEIGHTS_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_WEIGHTS_MAX = 512


def residual_weights(obs: Observations, rows: NDArray) -> NDArray:
    """Inverse residual covariance of ``rows``: diag(sd^2) (+ anatomy @ anatomy.T when given); read-only."""
    rows = np.asarray(rows)
    per = _WEIGHTS_CACHE.setdefault(obs, {})
    key = (rows.dtype.str, rows.shape, rows.tobytes())
    w = per.get(key)
    if w is None:
        cov = np.diag(obs.sd[rows] ** 2)
        if obs.anatomy is not None:
            u = obs.anatomy[rows]
            cov = cov + u @ u.T  # one buffer: numpy takes its symmetric product (syrk); keep it so
        w = np.linalg.inv(cov)
        w.setflags(write=False)
        if len(per) >= _WEIGHTS_MAX:
            per.clear()
        per[key] = w
    return w


def _objective(pred: NDArray, obs: Observations, penalty: NDArray, rows: NDArray, w: NDArray | None = None) -> NDArray:
    """Generalised sum z^2 over ``rows`` for each prediction row (t, n), plus ``penalty`` for unsolved rows."""
    w = residual_weights(obs, rows) if w is None else w
    r = pred[:, rows] - obs.value[rows]
    bad = ~np.isfinite(r)
    r = np.where(bad, 0.0, r)
    return ((r @ w) * r).sum(axis=1) + (bad * penalty[rows]).sum(axis=1)


def _scored(heldout: NDArray, base_vec: NDArray) -> NDArray:
    """Held-out predictions as scored: a row they leave unsolved (not finite) keeps the baseline's."""
    return np.where(np.isfinite(heldout), heldout, base_vec)


def noise_removed_rms(rms_pct: float, noise_rms_pct: float) -> float:
    """sqrt(max(RMS^2 - noise RMS^2, 0)): on held-out rows the noise is independent of the fit, so E[RMS^2] =
    gap^2 + noise^2; the RMS itself without a noise estimate (NaN)."""
    if not math.isfinite(noise_rms_pct):
        return rms_pct
    return math.sqrt(max(rms_pct**2 - noise_rms_pct**2, 0.0))


@dataclass(frozen=True, eq=False)
class EffectFit:
    """Everything the report says about one effect (or combination): fit, uncertainty, held-out gap (percent of
    each measurement's scale, sum z^2 in generalised units)."""

    names: tuple[str, ...]
    magnitude: tuple[float, ...]
    magnitude_ci: tuple[tuple[float, float], ...]
    magnitude_sd: tuple[float, ...]
    plausible: tuple[bool, ...]
    chi2_baseline: float
    chi2_fit: float
    identifiable: tuple[bool, ...]
    flat: tuple[bool, ...]
    heldout_rmse_before_pct: float
    heldout_rmse_after_pct: float
    heldout_maxdev_before_pct: float
    heldout_maxdev_after_pct: float
    heldout_per_case_pct: Mapping[str, tuple[float, float]]  # case -> (before, after) mean relative residual
    study_heldout_rmse_after_pct: float  # leave one study out (NaN with one study)
    study_heldout_maxdev_after_pct: float  # leave-one-study-out maximal |deviation|
    heldout_magnitudes: Mapping[str, tuple[float, ...]]  # case -> the magnitudes fitted without it
    heldout_prediction: NDArray[np.float64]  # (n_obs,) leave-one-case-out predictions
    heldout_unsolved: int  # held-out rows the fitted magnitude leaves unsolved (scored at their baseline)
    heldout_chi2_before: float  # generalised sum z^2 of the baseline residuals (all rows)
    heldout_chi2_after: float  # the same of the leave-one-case-out residuals
    signal_chi2: float  # generalised size of the fitted change of the predictions
    credible: tuple[bool, ...]  # per effect: magnitude or 68% interval meets the range (CREDIBLE_MARGIN)
    heldout_noise_rms_pct: float  # RMS of Observations.measurement_sd over the scored rows

    @property
    def shrink(self) -> float:
        """Held-out RMSE reduction 1 - after/before (fraction), the measurement noise included."""
        before = self.heldout_rmse_before_pct
        return 1.0 - self.heldout_rmse_after_pct / before if before > 0 else 0.0

    @property
    def heldout_gap_before_pct(self) -> float:
        return noise_removed_rms(self.heldout_rmse_before_pct, self.heldout_noise_rms_pct)

    @property
    def heldout_gap_after_pct(self) -> float:
        return noise_removed_rms(self.heldout_rmse_after_pct, self.heldout_noise_rms_pct)

    @property
    def gap_shrink(self) -> float:
        """1 - gap after / gap before of the noise-removed held-out gaps; NaN when the baseline is within the noise."""
        return self.gap_shrink_if_noise_were(1.0)

    @property
    def gap_shrink_sd_smaller_larger(self) -> tuple[float, float]:
        return tuple(self.gap_shrink_if_noise_were(1.0 + s) for s in (-NOISE_SD_SENSITIVITY, NOISE_SD_SENSITIVITY))

    def gap_shrink_if_noise_were(self, factor: float) -> float:
        """``gap_shrink`` had the measurements' stated sd been ``factor`` times what it is."""
        noise = factor * self.heldout_noise_rms_pct
        before = noise_removed_rms(self.heldout_rmse_before_pct, noise)
        return 1.0 - noise_removed_rms(self.heldout_rmse_after_pct, noise) / before if before > 0 else math.nan

    @property
    def heldout_chi2_drop(self) -> float:
        return self.heldout_chi2_before - self.heldout_chi2_after

    @property
    def attributed(self) -> bool:
        """The attribution rule (``passes_rule`` at evidence scale 1)."""
        return self.passes_rule()

    def passes_rule(self, scale: float = 1.0, *, rmse_shrink: bool = True) -> bool:
        """The attribution rule (``MIN_DELTA_CHI2``, ``MIN_SIGNAL_CHI2``, ``MIN_SHRINK``, identifiable) on
        evidence / ``scale``, the RMSE shrink only if ``rmse_shrink`` (the selection checks credibility)."""
        return (self.heldout_chi2_drop / scale >= MIN_DELTA_CHI2
                and (self.chi2_baseline - self.chi2_fit) / scale >= MIN_DELTA_CHI2
                and (not rmse_shrink or self.shrink >= MIN_SHRINK) and self.signal_chi2 / scale >= MIN_SIGNAL_CHI2
                and all(self.identifiable))

    def to_dict(self, *, in_combination: bool = False) -> dict:
        """JSON row; ``passes_rule`` is ``attributed``, ``in_combination`` as the caller states."""
        return {
            "effects": list(self.names), "magnitude": list(self.magnitude),
            "magnitude_ci68": [list(c) for c in self.magnitude_ci], "magnitude_sd": list(self.magnitude_sd),
            "plausible": list(self.plausible), "identifiable": list(self.identifiable), "flat_objective": list(self.flat),
            "chi2_baseline": self.chi2_baseline, "chi2_fit": self.chi2_fit,
            "heldout_rmse_before_pct": self.heldout_rmse_before_pct, "heldout_rmse_after_pct": self.heldout_rmse_after_pct,
            "heldout_maxdev_before_pct": self.heldout_maxdev_before_pct, "heldout_maxdev_after_pct": self.heldout_maxdev_after_pct,
            "heldout_shrink": self.shrink, "heldout_noise_rms_pct": self.heldout_noise_rms_pct,
            "heldout_gap_before_pct": self.heldout_gap_before_pct, "heldout_gap_after_pct": self.heldout_gap_after_pct,
            "heldout_gap_shrink": self.gap_shrink,
            "heldout_gap_shrink_sd_smaller_larger": list(self.gap_shrink_sd_smaller_larger),
            "passes_rule": self.attributed, "in_combination": bool(in_combination),
            "heldout_unsolved": self.heldout_unsolved,
            "heldout_chi2_before": self.heldout_chi2_before, "heldout_chi2_after": self.heldout_chi2_after,
            "signal_chi2": self.signal_chi2, "credible": list(self.credible),
            "study_heldout_rmse_after_pct": self.study_heldout_rmse_after_pct,
            "study_heldout_maxdev_after_pct": self.study_heldout_maxdev_after_pct,
            "heldout_per_case_pct": {k: list(v) for k, v in self.heldout_per_case_pct.items()},
            "heldout_magnitudes": {k: list(v) for k, v in self.heldout_magnitudes.items()},
        }


class _Model:
    """Additive prediction model of a set of effects (one magnitude each), linear between real-model grid points.
    A 1-D fit searches a dense grid (``FIT_POINTS`` plus the grid points), then the closed-form minima between
    the best point's neighbours (``_interval_minima``); several effects: coordinate descent of such fits."""

    def __init__(self, surfaces: Sequence[ResponseSurface], obs: Observations, base_vec: NDArray) -> None:
        self.surfaces = list(surfaces)
        self.base = base_vec
        self.mats = [s.matrix(obs) for s in self.surfaces]
        self.dense, self.delta = [], []  # delta: (t_e, n) change from the baseline at each dense magnitude
        for s, mat in zip(self.surfaces, self.mats, strict=True):
            d = s.grid.copy() if s.effect.discrete else np.union1d(np.linspace(s.grid[0], s.grid[-1], FIT_POINTS), s.grid)
            self.dense.append(d)
            self.delta.append((mat if s.effect.discrete else interp_rows(s.grid, mat, d)) - base_vec[None, :])
        self.neutral = [float(s.effect.neutral) for s in self.surfaces]

    def delta_at(self, e: int, value: float) -> NDArray:
        """Change of the predictions from the baseline with effect ``e`` at ``value`` (the others off)."""
        s = self.surfaces[e]
        if s.effect.discrete:
            return self.mats[e][int(np.argmin(np.abs(s.grid - value)))] - self.base
        return interp_rows(s.grid, self.mats[e], np.array([float(value)]))[0] - self.base

    def predict(self, values: Sequence[float]) -> NDArray:
        out = self.base.copy()
        for e, v in enumerate(values):
            out = out + self.delta_at(e, v)
        return out

    def _others(self, e: int, values: Sequence[float]) -> NDArray:
        """Predictions with the other effects at ``values`` and effect ``e`` at its neutral value."""
        return self.predict([v if j != e else self.neutral[e] for j, v in enumerate(values)])

    def profile(self, e: int, values: Sequence[float]) -> NDArray:
        """(t_e, n) predictions along effect ``e``'s dense grid with the other effects at ``values``."""
        return self._others(e, values)[None, :] + self.delta[e] - self.delta_at(e, self.neutral[e])[None, :]

    def fit(self, obs: Observations, rows: NDArray, penalty: NDArray) -> tuple[tuple[float, ...], float]:
        """Magnitudes minimising the generalised sum z^2 over ``rows`` (see the class docstring)."""
        values = list(self.neutral)
        w = residual_weights(obs, rows)
        best = math.inf
        for _ in range(3 if len(self.surfaces) > 1 else 1):
            for e in range(len(self.surfaces)):
                obj = _objective(self.profile(e, values), obs, penalty, rows, w)
                k, d = int(np.nanargmin(obj)), self.dense[e]
                values[e], best = float(d[k]), float(obj[k])
                lo, hi = float(d[max(k - 1, 0)]), float(d[min(k + 1, len(d) - 1)])
                if self.surfaces[e].effect.discrete or hi <= lo:
                    continue
                rest = self._others(e, values) - self.delta_at(e, self.neutral[e])
                for t in self._interval_minima(e, rest, obs, rows, w, lo, hi):
                    f = float(_objective((rest + self.delta_at(e, t))[None], obs, penalty, rows, w)[0])
                    if np.isfinite(f) and f < best:
                        values[e], best = t, f
        return tuple(float(v) for v in values), best

    def _interval_minima(self, e: int, rest: NDArray, obs: Observations, rows: NDArray, w: NDArray, lo: float,
                         hi: float) -> list[float]:
        """Per grid interval of effect ``e`` meeting [lo, hi], the minimiser of the generalised sum z^2 with the
        others' contribution ``rest``: p(t) = rest + (mat_i - base) + (t - g_i) slope_i, so the minimum of the
        quadratic is at -(slope^T W r0) / (slope^T W slope) from g_i (clipped to the interval)."""
        g, mat = self.surfaces[e].grid, self.mats[e]
        out = []
        for i in range(len(g) - 1):
            a, b = max(lo, float(g[i])), min(hi, float(g[i + 1]))
            if b <= a:
                continue
            slope = ((mat[i + 1] - mat[i]) / (g[i + 1] - g[i]))[rows]
            r0 = (rest + mat[i] - self.base)[rows] - obs.value[rows]
            ok = np.isfinite(r0) & np.isfinite(slope)  # rows unsolved inside the interval: a constant penalty
            r0, slope = np.where(ok, r0, 0.0), np.where(ok, slope, 0.0)
            ws = w @ slope
            curvature = float(slope @ ws)
            t = float(g[i]) - float(r0 @ ws) / curvature if curvature > 0 else a
            out.append(min(max(t, a), b))
        return out


def _rel(pred: NDArray, obs: Observations) -> NDArray:
    """Residuals in percent of each measurement's own scale (``diagnosis.model.residual_scale``)."""
    return 100.0 * (pred - obs.value) / residual_scale(obs)


def _finite(x: NDArray, stat) -> float:
    """``stat`` of the finite entries of ``x`` (NaN when there are none)."""
    x = x[np.isfinite(x)]
    return float(stat(x)) if x.size else math.nan


def rmse(x: NDArray) -> float:
    """RMS of the finite entries of ``x`` (NaN: none)."""
    return _finite(x, lambda y: np.sqrt(np.mean(y**2)))


def max_abs(x: NDArray) -> float:
    """Largest |entry| of the finite entries of ``x`` (NaN: none)."""
    return _finite(x, lambda y: np.max(np.abs(y)))


def _credible(effect: Effect, magnitude: float, ci: tuple[float, float]) -> bool:
    """The magnitude or its 68% interval meets the literature range widened by ``CREDIBLE_MARGIN`` on each side."""
    lo, hi = effect.literature_range
    pad = CREDIBLE_MARGIN * (hi - lo)
    return bool(lo - pad <= magnitude <= hi + pad or (ci[0] <= hi + pad and ci[1] >= lo - pad))


def fit_effects(surfaces: Sequence[ResponseSurface], obs: Observations, base_vec: NDArray, *,
                n_bootstrap: int = 100, seed: int = 0) -> EffectFit:
    """Fit one effect or an additive combination; held-out (leave-one-case-out) gap; bootstrap magnitudes."""
    model = _Model(surfaces, obs, base_vec)
    all_rows = np.arange(len(obs))
    zb = ((base_vec - obs.value) / obs.sd) ** 2
    # an unsolved row costs at least the baseline's own z^2 there (and UNSOLVED_PENALTY); none where it is unsolved
    penalty = np.where(np.isfinite(zb), np.maximum(UNSOLVED_PENALTY, zb), 0.0)
    mags, chi2 = model.fit(obs, all_rows, penalty)
    flat = [bool(np.nanmax(o) - np.nanmin(o) < FLAT_CHI2)
            for o in (_objective(model.profile(e, mags), obs, penalty, all_rows) for e in range(len(surfaces)))]
    cases = np.array(obs.case)
    # leave one load case out; a held-out case left unsolved keeps its baseline residual (and counts as unsolved)
    held_pred, held_mags = _held_out(model, obs, penalty, obs.case)
    unsolved = int(np.sum(np.isin(cases, list(held_mags)) & ~np.isfinite(held_pred) & np.isfinite(base_vec)))
    before, after = _rel(base_vec, obs), _rel(_scored(held_pred, base_vec), obs)
    study_rmse = study_maxdev = math.nan  # leave one study out, with several
    if obs.n_studies > 1:
        after_s = _rel(_scored(_held_out(model, obs, penalty, obs.study)[0], base_vec), obs)
        study_rmse, study_maxdev = rmse(after_s), max_abs(after_s)
    noise = 100.0 * obs.measurement_sd / residual_scale(obs)
    ci, sd = _bootstrap_magnitudes(model, obs, penalty, mags, n_bootstrap, seed)
    return EffectFit(
        names=tuple(s.effect.name for s in surfaces), magnitude=mags, magnitude_ci=ci, magnitude_sd=sd,
        plausible=tuple(s.effect.in_range(m) for s, m in zip(surfaces, mags, strict=True)),
        chi2_baseline=float(_objective(base_vec[None], obs, penalty, all_rows)[0]), chi2_fit=chi2,
        identifiable=tuple(not f for f in flat), flat=tuple(flat),
        heldout_rmse_before_pct=rmse(before), heldout_rmse_after_pct=rmse(after),
        heldout_maxdev_before_pct=max_abs(before), heldout_maxdev_after_pct=max_abs(after),
        heldout_per_case_pct={str(c): (_finite(before[cases == c], np.mean), _finite(after[cases == c], np.mean))
                              for c in obs.cases},
        study_heldout_rmse_after_pct=study_rmse, study_heldout_maxdev_after_pct=study_maxdev,
        heldout_magnitudes=held_mags, heldout_prediction=held_pred, heldout_unsolved=unsolved,
        heldout_chi2_before=generalised_chi2(base_vec - obs.value, obs),
        heldout_chi2_after=generalised_chi2(_scored(held_pred, base_vec) - obs.value, obs),
        signal_chi2=generalised_chi2(model.predict(mags) - base_vec, obs),
        credible=tuple(_credible(s.effect, m, c) for s, m, c in zip(surfaces, mags, ci, strict=True)),
        heldout_noise_rms_pct=rmse(np.where(np.isfinite(before), noise, np.nan)),
    )


def _held_out(model: _Model, obs: Observations, penalty: NDArray, groups: tuple[str, ...]):
    """Predictions of each group of rows (``groups``: the load case or study of each row) by the fit without it, and
    that fit's magnitudes per group; a group without other rows to fit on stays NaN (and has no magnitudes)."""
    labels = np.array(groups)
    pred, mags = np.full(len(obs), np.nan), {}
    for g in dict.fromkeys(groups):
        test = labels == g
        if test.all():
            continue
        k, _ = model.fit(obs, np.flatnonzero(~test), penalty)
        pred[test], mags[str(g)] = model.predict(k)[test], k
    return pred, mags


def _bootstrap_magnitudes(model: _Model, obs: Observations, penalty: NDArray, mags, n_bootstrap: int, seed: int):
    """68% intervals (16th-84th percentile) and sd of the fitted magnitudes over ``n_bootstrap`` seeded resamples of
    the observations; without resamples the fit ``mags`` itself."""
    rng = np.random.default_rng(seed)
    boot = np.array([model.fit(obs, rng.integers(0, len(obs), len(obs)), penalty)[0] for _ in range(n_bootstrap)]
                    if n_bootstrap > 0 else np.array(mags)[None])
    ci = tuple((float(np.percentile(b, 16)), float(np.percentile(b, 84))) for b in boot.T)
    return ci, tuple(float(np.std(b)) for b in boot.T)


def collinear_pairs(surfaces: Mapping[str, ResponseSurface], obs: Observations) -> list[tuple[str, str, float]]:
    """Effect pairs whose standardised sensitivities (prediction change across the grid / sd) are collinear (at
    least three common rows, |cos| > ``COLLINEAR_COS``)."""
    vecs = {}
    for name, s in surfaces.items():
        mat = s.matrix(obs)
        d = np.nan_to_num((mat[-1] - mat[0]) / obs.sd, nan=0.0, posinf=0.0, neginf=0.0)
        if np.linalg.norm(d) > 0:
            vecs[name] = d / np.linalg.norm(d)
    names = list(vecs)
    return [(a, b, float(vecs[a] @ vecs[b])) for i, a in enumerate(names) for b in names[i + 1:]
            if np.count_nonzero((vecs[a] != 0) & (vecs[b] != 0)) >= 3 and abs(float(vecs[a] @ vecs[b])) > COLLINEAR_COS]


def rank_effects(surfaces: Mapping[str, ResponseSurface], obs: Observations, base_vec: NDArray, *,
                 n_bootstrap: int = 100, seed: int = 0) -> list[EffectFit]:
    """Single-effect fits ranked by held-out evidence (chi^2 drop of the leave-one-case-out predictions)."""
    fits = [fit_effects([s], obs, base_vec, n_bootstrap=n_bootstrap, seed=seed) for s in surfaces.values()]
    return sorted(fits, key=lambda f: (-f.heldout_chi2_drop if np.isfinite(f.heldout_chi2_drop) else math.inf))


def marginal_signal_chi2(surfaces: Sequence[ResponseSurface], obs: Observations, base_vec: NDArray,
                         magnitudes: Sequence[float], e: int) -> float:
    """Generalised size of the change effect ``e`` alone makes at its fitted magnitude in an additive combination."""
    return generalised_chi2(_Model(surfaces, obs, base_vec).delta_at(e, float(magnitudes[e])), obs)


def accepts_addition(current: EffectFit, candidate: EffectFit, marginal_signal: float) -> bool:
    """A further effect joins a combination on the evidence an effect alone needs (chi^2 drops and signal, in units
    of ``residual_scale_factor``), every effect identifiable and credible; the held-out RMSE need not fall (it weighs
    imprecise rows like precise ones, which the generalised chi^2 discounts)."""
    scale = residual_scale_factor(candidate)
    return ((current.heldout_chi2_after - candidate.heldout_chi2_after) / scale >= MIN_DELTA_CHI2
            and (current.chi2_fit - candidate.chi2_fit) / scale >= MIN_DELTA_CHI2
            and marginal_signal / scale >= MIN_SIGNAL_CHI2 and all(candidate.identifiable) and all(candidate.credible))


def attributed_as_part(fit: EffectFit) -> bool:
    """The attribution rule with the evidence divided by ``residual_scale_factor`` (the quasi-likelihood dispersion,
    McCullagh & Nelder 1989 section 4.5), and at least ``MIN_PART_GAP_SHRINK`` of the noise-removed held-out gap
    taken: what an effect needs to be named one part of a gap whose rest no effect of the library explains."""
    return fit.passes_rule(residual_scale_factor(fit)) and fit.gap_shrink >= MIN_PART_GAP_SHRINK


def discrepancy_refit(fit: EffectFit, surfaces: Mapping[str, ResponseSurface], obs_discrepancy: Observations,
                      base_vec: NDArray) -> EffectFit:
    """``fit``'s effects fitted again on observations whose covariance holds the model discrepancy
    (``diagnosis.model.with_discrepancy``), without bootstrap."""
    return fit_effects([surfaces[n] for n in fit.names], obs_discrepancy, base_vec, n_bootstrap=0)


def survives_discrepancy(refit: EffectFit) -> bool:
    """``passes_rule`` on evidence divided by ``residual_scale_factor`` still holds beside the model discrepancy,
    every magnitude credible: the effect does not rest on what a structural error of the model could make. The
    RMSE shrink is not asked: the discrepancy's share of the residual stays in it whatever the effect."""
    return refit.passes_rule(residual_scale_factor(refit), rmse_shrink=False) and all(refit.credible)


def residual_scale_factor(fit: EffectFit) -> float:
    """max(1, chi^2 / degrees of freedom) of a fit's in-sample residuals, dividing a combination's evidence so that a
    further effect is not taken for absorbing a few chi^2 of a mismatch the model cannot match."""
    dof = int(np.count_nonzero(np.isfinite(fit.heldout_prediction))) - len(fit.names)
    return max(1.0, fit.chi2_fit / dof) if dof > 0 else 1.0


def greedy_combination(surfaces: Mapping[str, ResponseSurface], obs: Observations, base_vec: NDArray,
                       ranking: Sequence[EffectFit], *, n_bootstrap: int = 50, seed: int = 0) -> list[EffectFit]:
    """Greedy forward selection (at most 3 effects) from the best-ranked credible effect if it passes the rule:
    each step adds the credible effect of lowest held-out chi^2 while ``accepts_addition`` holds. The accepted
    steps (may be empty)."""
    credible = [f for f in ranking if all(f.credible)]
    if not credible or not credible[0].attributed:
        return []
    steps = [credible[0]]
    while len(steps[-1].names) < 3:
        tried = [fit_effects([surfaces[n] for n in (*steps[-1].names, name)], obs, base_vec, n_bootstrap=0, seed=seed)
                 for name in surfaces if name not in steps[-1].names]
        tried = [f for f in tried if all(f.credible)]
        if not tried:
            break
        best = min(tried, key=lambda f: f.heldout_chi2_after)  # the first of equals, as in the order tried
        group = [surfaces[n] for n in best.names]
        if not accepts_addition(steps[-1], best, marginal_signal_chi2(group, obs, base_vec, best.magnitude, len(group) - 1)):
            break
        best = fit_effects(group, obs, base_vec, n_bootstrap=n_bootstrap, seed=seed)
        added = surfaces[best.names[-1]].effect
        if abs(best.magnitude[-1] - added.neutral) <= 1e-4 * (max(added.grid) - min(added.grid)):
            break  # the all-data fit leaves the added effect off: it explains nothing
        steps.append(best)
    return steps


def apply_combination(base: Variant, surfaces: Mapping[str, ResponseSurface], fit: EffectFit) -> Variant:
    """The base variant with every effect of ``fit`` applied at its fitted magnitude (real model)."""
    for name, m in zip(fit.names, fit.magnitude, strict=True):
        base = surfaces[name].effect.apply(base, m)
    return base


# --- adequacy: does an explanation account for the data up to the stated uncertainty? ---------------------------
def sidak_bound(n: int, alpha: float = ADEQUACY_ALPHA) -> float:
    """Bound on max |z| of ``n`` standard normal residuals at family-wise level ``alpha`` (Sidak, conservative for
    correlated ones): Phi^-1(1 - a/2), a = 1 - (1 - alpha)^(1/n)."""
    if n < 1:
        raise ValueError(f"sidak_bound needs at least one observation, got n = {n}")
    return float(norm.isf(-math.expm1(math.log1p(-alpha) / n) / 2.0))


@dataclass(frozen=True)
class Adequacy:
    """Goodness of fit of one explanation (the baseline, or a combination's held-out predictions) against the full
    covariance C: ``chi2`` = r^T C^-1 r over the ``n`` rows the baseline solves, the largest |z| = |r| / sqrt(C_ii)
    (``worst`` row) against the Sidak bound ``z_bound``."""

    label: str
    chi2: float
    n: int
    p_value: float
    max_abs_z: float
    worst: tuple[str, str, str]
    worst_z: float
    z_bound: float
    alpha: float = ADEQUACY_ALPHA
    heldout: bool = True

    @property
    def adequate(self) -> bool:
        return bool(self.p_value >= self.alpha and self.max_abs_z <= self.z_bound)

    def describe(self) -> str:
        kind = "held-out " if self.heldout else ""
        return (f"{kind}chi2 {self.chi2:.1f} for n = {self.n} (p = {self.p_value:.2g}), largest {kind}|z| "
                f"{abs(self.worst_z):.1f} at {' '.join(self.worst)} (z {self.worst_z:+.1f}; Sidak bound {self.z_bound:.2f} "
                f"at alpha {self.alpha:g})")

    def to_dict(self) -> dict:
        return {"label": self.label, "chi2": self.chi2, "n": self.n, "dof": self.n, "p_value": self.p_value,
                "max_abs_z": self.max_abs_z, "worst_z": self.worst_z,
                "worst_observation": dict(zip(("load_case", "level", "quantity"), self.worst, strict=True)),
                "z_bound_sidak": self.z_bound, "alpha": self.alpha, "heldout": self.heldout, "adequate": self.adequate}


def generalised_chi2(residual: NDArray, obs: Observations) -> float:
    """r^T C^-1 r over all rows (C the full residual covariance; a row with residual 0 takes no part)."""
    r = np.where(np.isfinite(residual), residual, 0.0)
    return float(r @ residual_weights(obs, np.arange(len(obs))) @ r)


def worst_observation(residual: NDArray, obs: Observations, rows: NDArray) -> tuple[float, tuple[str, str, str], float]:
    """(max |z|, its row's (load case, level, quantity as measured), its signed z) over the boolean ``rows``; z =
    residual / the full covariance's sd (measurement, shared columns, subject variability)."""
    sd = obs.sd if obs.anatomy is None else np.sqrt(obs.sd**2 + np.sum(obs.anatomy**2, axis=1))
    z = np.where(rows, residual / sd, 0.0)
    i = int(np.argmax(np.abs(z)))
    q = str(obs.rows["quantity"].iloc[i])
    if obs.normalised[i] and q != "ratio_to_standing":
        q += " (ratio to standing)"
    return float(abs(z[i])), (str(obs.case[i]), str(obs.key[i][1]), q), float(z[i])


def assess(residual: NDArray, obs: Observations, rows: NDArray, *, chi2: float | None = None, label: str,
           heldout: bool = True) -> Adequacy:
    """Adequacy of the residuals over the boolean ``rows`` (``chi2``: the caller's, else generalised)."""
    n = int(np.count_nonzero(rows))
    if n == 0:
        return Adequacy(label, math.nan, 0, math.nan, math.nan, ("", "", ""), math.nan, math.nan, heldout=heldout)
    r = np.where(rows, residual, 0.0)
    c2 = generalised_chi2(r, obs) if chi2 is None else float(chi2)
    zmax, worst, zw = worst_observation(r, obs, rows)
    return Adequacy(label, c2, n, float(chi2_dist.sf(c2, n)), zmax, worst, zw, sidak_bound(n), heldout=heldout)


def baseline_adequacy(obs: Observations, base_vec: NDArray) -> Adequacy:
    """Adequacy of the baseline model over the rows it solves (nothing fitted: chi^2(n) holds exactly)."""
    return assess(base_vec - obs.value, obs, np.isfinite(base_vec), label="baseline", heldout=False)


def fit_adequacy(fit: EffectFit, obs: Observations, base_vec: NDArray) -> Adequacy:
    """Adequacy of a fit's held-out predictions as scored (``_scored``) over the rows the baseline solves."""
    return assess(_scored(fit.heldout_prediction, base_vec) - obs.value, obs, np.isfinite(base_vec),
                  chi2=fit.heldout_chi2_after, label="+".join(fit.names))


@dataclass(frozen=True)
class GapShare:
    """How much of the baseline's excess held-out chi^2 a combination removes (``judge_combination``)."""

    chi2_baseline: float
    chi2_combination: float
    n: int

    @property
    def share(self) -> float:
        """(baseline chi^2 - combination chi^2) / (baseline chi^2 - n); 1 when the baseline has no excess."""
        excess = self.chi2_baseline - self.n
        return (self.chi2_baseline - self.chi2_combination) / excess if excess > 0 else 1.0

    @property
    def passes(self) -> bool:
        return bool(self.share >= MIN_EXPLAINED_SHARE)

    def describe(self) -> str:
        # rounded down, so that a share just short of the rule's never reads as meeting it
        return (f"held out it removes {math.floor(100 * self.share)}% of the baseline's excess chi2 (chi2 {self.chi2_baseline:.1f} "
                f"-> {self.chi2_combination:.1f} for n = {self.n}, n expected of a right model; the rule asks "
                f"{100 * MIN_EXPLAINED_SHARE:.0f}%)")

    def to_dict(self) -> dict:
        return {**dataclasses.asdict(self), "share": self.share, "min_share": MIN_EXPLAINED_SHARE,
                "passes": self.passes, "sentence": self.describe()}


def judge_combination(candidate: EffectFit, adequacy: Adequacy) -> GapShare:
    """The share of the gap the greedy combination ``candidate`` explains held out (n from its ``adequacy``)."""
    return GapShare(candidate.heldout_chi2_before, candidate.heldout_chi2_after, adequacy.n)
