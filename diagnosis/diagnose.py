"""``diagnose``: localisation, ranking, greedy combination, the real-model check of the chosen combination and the
verdict (``diagnosis.attribution.Adequacy``); ``write_report`` writes gap_report.md, gap_report.json and figures."""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lumbarload.atomic import strict_json, write_text_atomic
from lumbarload.diagnosis import attribution, model
from lumbarload.diagnosis.attribution import NOISE_SD_SENSITIVITY, Adequacy, EffectFit, GapShare, rmse
from lumbarload.diagnosis.effects import Effect
from lumbarload.diagnosis.localise import Localisation, case_features, format_level, localise, plot_features
from lumbarload.diagnosis.measurements import DiagnosisError, Measurements
from lumbarload.diagnosis.model import Variant, observations, predict, prediction_vector, relative_residuals
from lumbarload.pipeline.figures import pyplot, save_png

log = logging.getLogger(__name__)

#: A diagnosis is invalid when the baseline model leaves more than this share of the measured load cases unsolved
#: (the gap would be judged on a minority of the data).
MAX_UNSOLVED_FRACTION = 0.5
UNSOLVED_FIX = ("let the model solve them: posture compliance (--posture-compliance-deg), a higher maximal muscle "
                "stress (--sigma-max-mpa), or reserve actuators; or measure cases the model can carry")
#: What a structural mismatch is, as the report says it.
MISMATCH = "the model differs from these data in a way no effect of the library explains"


class UnsolvedCasesError(DiagnosisError):
    """More than half of the measured load cases are not solved by the baseline model."""


def n_surviving(checks) -> int:
    """How many greedy steps, from the first, keep their evidence beside the model discrepancy."""
    return next((k for k, c in enumerate(checks) if not attribution.survives_discrepancy(c)), len(checks))


@dataclass(frozen=True, eq=False)
class Diagnosis:
    """Result of one diagnosis (see ``write_report`` for the files)."""

    localisation: Localisation
    ranking: tuple[EffectFit, ...]
    #: the greedy steps attributed (empty when nothing passes the rule, or when they explain less than most of the
    #: gap and their first effect fails ``attribution.attributed_as_part``)
    combination: tuple[EffectFit, ...]
    collinear: tuple[tuple[str, str, float], ...]
    baseline_rmse_pct: float
    baseline_maxdev_pct: float
    verified: dict = field(default_factory=dict)  # real-model run at the combination's fitted magnitudes
    effects: tuple[Effect, ...] = ()
    not_solved_cases: tuple[str, ...] = ()
    measured_cases: tuple[str, ...] = ()
    n_studies: int = 1
    twins_dropped: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()  # what the comparison assumed (absolute IDP through the disc area)
    #: goodness of fit of the baseline model and of each accepted greedy step (``attribution.Adequacy``)
    baseline_adequacy: Adequacy | None = None
    step_adequacy: tuple[Adequacy, ...] = ()
    #: per measured case the muscles alone do not carry: the reserve moment (N m) per level it needs
    reserves_n_m: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    candidates: tuple[EffectFit, ...] = ()  # the steps greedy selection accepted (``combination`` if attributed)
    explained: GapShare | None = None  # the share of the gap the last candidate explains (``judge_combination``)
    #: each candidate step refitted beside the model discrepancy (``attribution.discrepancy_refit``) and its sd
    discrepancy_checks: tuple[EffectFit, ...] = ()
    discrepancy_sd: float = 0.0

    def solved_text(self) -> str:
        """How many measured cases the muscles alone carry, and the reserve moments the others need."""
        n, unsolved = len(self.measured_cases), self.not_solved_cases
        text = f"Solved by the muscles alone: {n - len(unsolved)} of {n} measured load cases"
        if not unsolved:
            return text + "."
        need = [f"{c} ({', '.join(f'{lv} {m:.0f} N m' for lv, m in self.reserves_n_m.get(c, {}).items()) or 'reserve not computed'})"
                for c in unsolved]
        return (text + "; left out of the gap, with the reserve moment per level the model needs to carry them: "
                + "; ".join(need) + ".")

    @property
    def invalid_reason(self) -> str:
        """Why the diagnosis must not be used ('' when it may): too many measured cases unsolved."""
        n = len(self.measured_cases)
        if n and len(self.not_solved_cases) > MAX_UNSOLVED_FRACTION * n:
            return (f"{len(self.not_solved_cases)} of {n} measured load cases are not solved by the baseline model "
                    f"({', '.join(self.not_solved_cases)}): {UNSOLVED_FIX}")
        return ""

    @property
    def valid(self) -> bool:
        return not self.invalid_reason

    def raise_if_invalid(self, source: str = "diagnose") -> None:
        """Raise ``UnsolvedCasesError`` (CLI exit code 2) when the diagnosis is invalid."""
        if not self.valid:
            raise UnsolvedCasesError(source, f"{len(self.not_solved_cases)} of {len(self.measured_cases)} measured "
                                     f"load cases not solved by the baseline model ({', '.join(self.not_solved_cases)})",
                                     UNSOLVED_FIX)

    @property
    def attributed(self) -> tuple[str, ...]:
        """Effects of the accepted combination (empty: no effect explains the gap)."""
        return self.combination[-1].names if self.combination else ()

    def in_combination(self, fit: EffectFit) -> bool:
        return bool(self.attributed) and all(n in self.attributed for n in fit.names)

    @property
    def combination_adequacy(self) -> Adequacy | None:
        """Adequacy of the attributed combination's held-out predictions (None: nothing attributed)."""
        return self.step_adequacy[len(self.combination) - 1] if self.step_adequacy and self.combination else None

    def discrepancy_sentence(self) -> str:
        """Why the first candidate step left out for the model discrepancy is left out ('' when none is)."""
        n = n_surviving(self.discrepancy_checks)
        if not self.discrepancy_checks or n >= len(self.candidates):  # not checked, or every step holds
            return ""
        c = self.discrepancy_checks[n]
        scale = attribution.residual_scale_factor(c)
        return (f"{self.candidates[n].names[-1]} is not attributed: its evidence does not hold beside a structural error "
                f"of the model (model discrepancy, sd {100 * self.discrepancy_sd:.0f}% of each case's muscle demand; "
                f"refitted there its held-out chi2 drop is {c.heldout_chi2_drop:.1f} and its signal {c.signal_chi2:.1f}, "
                f"divided by the dispersion {scale:.2f} of what it leaves; the rule asks {attribution.MIN_DELTA_CHI2:g} "
                f"and {attribution.MIN_SIGNAL_CHI2:g}{'' if all(c.credible) else ', and a credible magnitude'})")

    @property
    def held_back(self) -> bool:
        """The first candidate step fails beside the model discrepancy, so nothing is attributed for that reason."""
        return bool(self.candidates) and bool(self.discrepancy_checks) and n_surviving(self.discrepancy_checks) == 0

    @property
    def rejected(self) -> bool:
        """Greedy candidates exist but are not attributed (less than most of the gap, not even as a part)."""
        return bool(self.candidates) and not self.combination

    @property
    def part_only(self) -> bool:
        """The attributed combination removes less than most of the gap (``attribution.attributed_as_part``)."""
        return bool(self.combination) and self.explained is not None and not self.explained.passes

    @property
    def structural_mismatch(self) -> bool:
        """The candidates were rejected, or the best account of the data (the attributed combination, else the
        baseline) misses them: the model differs from the data in a way no effect of the library explains."""
        best = self.combination_adequacy if self.combination else self.baseline_adequacy
        return self.rejected or (best is not None and best.n > 0 and not best.adequate)

    @property
    def verdict(self) -> str:
        """The verdict of the attributed combination, the rejected candidates or the baseline ('': not assessed)."""
        a, b = self.combination_adequacy, self.baseline_adequacy
        if a is not None:
            if a.adequate:
                return "explains the gap"
            return "explains part of the gap" if self.part_only else "explains most of the gap"
        if self.rejected:
            return "structural mismatch"
        if self.combination or b is None or b.n == 0:
            return ""  # not assessed
        return "the model is consistent with the data" if b.adequate else "the gap is unexplained"

    @property
    def verdict_sentence(self) -> str:
        """The verdict as one sentence with its numbers (chi2, n, p, the worst observation against the bound)."""
        a, b = self.combination_adequacy, self.baseline_adequacy
        if not self.verdict:
            return ""
        base = f"baseline {b.describe()}" if b is not None else ""
        if self.rejected:
            c = self.step_adequacy[-1] if self.step_adequacy else None
            if self.held_back:
                why = self.discrepancy_sentence()
            else:
                why = self.explained.describe() if self.explained is not None else "not assessed"
            return (f"The best combination of the library, {' + '.join(self.candidates[-1].names)}, is a candidate, not "
                    f"an attribution: {why} ({c.describe() if c is not None else 'not assessed'}); {MISMATCH} ({base}).")
        if a is None:
            if b.adequate:
                return f"The baseline model is consistent with the data ({base}); no effect is attributed."
            return (f"No effect of the library is attributed and the baseline model misses the data ({base}): the gap "
                    "is unexplained.")
        names = " + ".join(self.attributed)
        real, v = "", self.verified
        if v and np.isfinite(v.get("max_abs_z", math.nan)):
            within = v["max_abs_z"] <= v["z_bound_sidak"]
            real = (f" The real-model run at the fitted magnitudes has its largest |z| {v['max_abs_z']:.1f} at "
                    f"{' '.join(v['worst_observation'].values())} ({'within' if within else 'beyond'} the bound).")
        if a.adequate:
            return f"{names} explains the gap up to the stated uncertainty: {a.describe()}.{real}"
        if self.part_only:
            return (f"{names} explains part of the gap ({self.explained.describe()}; it passes the attribution rule on "
                    f"evidence divided by the dispersion of what it leaves); the rest is a structural mismatch: "
                    f"{MISMATCH} ({a.describe()}).{real}")
        start = f"chi2 falls from {b.chi2:.1f} (baseline) to the " if b is not None and b.n else "the "
        share = f" ({self.explained.describe()})" if self.explained is not None else ""
        return (f"{names} explains most of the gap{share}: {start}{a.describe()}; what remains exceeds the stated "
                f"uncertainty (a structural mismatch beside it).{real}")

    @property
    def noise_rms_pct(self) -> float:
        """RMS of the measurements' stated uncertainty over the scored rows (percent; NaN without a ranked effect)."""
        return self.ranking[0].heldout_noise_rms_pct if self.ranking else math.nan

    @property
    def baseline_gap_pct(self) -> float:
        """The baseline's RMSE with the measurement noise taken out (``noise_removed_rms``)."""
        return attribution.noise_removed_rms(self.baseline_rmse_pct, self.noise_rms_pct)

    @property
    def answer(self) -> tuple[str, str, str]:
        """The report's first three sentences: where the gap lies, which effect (or a structural mismatch), how far
        it shrinks."""
        return self._where(), self._which(), self._how_far()

    def _where(self) -> str:
        res = self.localisation.residuals
        ok = res[np.isfinite(res["z"])]
        if ok.empty:
            return "No measured case is solved by the baseline model, so the gap cannot be located."
        worst = ok.iloc[int(np.argmax(np.abs(ok["z"].to_numpy(float))))]
        level, at = max(self.localisation.levels.items(), key=lambda kv: abs(kv[1]["mean_residual_pct"]))
        trends = [(f, i) for f, i in self.localisation.features.items() if i["testable"]
                  and np.prod(np.sign(i["slope_ci68"])) > 0]  # 68% interval excludes 0
        trend = ""
        if trends:
            f, i = max(trends, key=lambda fi: abs(fi[1]["pearson_r"]))
            trend = f", and it follows {f} ({i['slope_pct_per_unit']:+.2f}% per unit, r {i['pearson_r']:+.2f})"
        return (f"The gap lies at {level} (mean residual {at['mean_residual_pct']:+.0f}%), largest "
                f"in {worst.load_case} ({worst.quantity}: predicted {_fmt(worst.predicted, '.3g')} against measured "
                f"{worst.measured:.3g}, {worst.residual_pct:+.0f}%, z {worst.z:+.1f} on the measurement's sd){trend}; "
                f"over all compared observations the baseline misses by {_fmt(self.baseline_gap_pct, '.0f')}% RMS "
                f"above the measurement noise ({_fmt(self.noise_rms_pct, '.0f')}% RMS).")

    def _which(self) -> str:
        if self.combination:
            twins = [o for n in self.attributed for o, _ in self.inseparable(n)]
            part = f", beside a structural mismatch ({MISMATCH})" if self.part_only else ""
            return (f"It is attributed{' in part' if self.part_only else ''} to {_magnitudes(self.combination[-1])}"
                    + (f", which these data cannot separate from {', '.join(twins)}" if twins else "") + part
                    + f"; verdict: {self.verdict or 'not assessed'}.")
        b = self.baseline_adequacy
        if self.rejected:
            if self.held_back:
                why = "its evidence does not hold beside the model's own structural uncertainty"
            else:
                why = "the best combination leaves most of the gap" + (
                    f": {self.explained.describe()}" if self.explained is not None else "")
            return (f"It is a structural mismatch: {MISMATCH} ({why}); "
                    f"candidates, not attributed: {_magnitudes(self.candidates[-1])}.")
        if b is not None and b.n and b.adequate:
            return "The baseline model is consistent with the data up to the stated uncertainty: no effect is needed."
        best = self.ranking[0].names[0] if self.ranking else ""
        nearest = f" (the best-ranked effect, {best}, does not pass the attribution rule)" if best else ""
        return ("No effect of the library explains it" + nearest + ": the model differs from these data in a way "
                "the library does not describe (a structural mismatch, or an effect the library lacks).")

    def _how_far(self) -> str:
        gap = _fmt(self.baseline_gap_pct, '.0f')
        if self.combination:
            f = self.combination[-1]
            lo, hi = f.gap_shrink_sd_smaller_larger
            return (f"Held out (leave one load case out), the gap above the noise shrinks from "
                    f"{_fmt(f.heldout_gap_before_pct, '.0f')}% to {_fmt(f.heldout_gap_after_pct, '.0f')}% "
                    f"(shrink {_pct(f.gap_shrink)}; {_pct(lo)} / {_pct(hi)} had the stated sd been "
                    f"{100 * NOISE_SD_SENSITIVITY:.0f}% smaller / larger).")
        if not self.ranking:
            return "Nothing was fitted, so the gap does not shrink."
        if self.rejected:
            f = self.candidates[-1]
            return (f"Nothing is attributed, so the gap stays at {gap}%; the candidates would shrink it held out to "
                    f"{_fmt(f.heldout_gap_after_pct, '.0f')}% (shrink {_pct(f.gap_shrink)}), which a structural "
                    "difference of the model may do as well.")
        f = self.ranking[0]
        e = next((e for e in self.effects if e.name == f.names[0]), None)
        outside = (f", outside its literature range {e.literature_range[0]:g}-{e.literature_range[1]:g}"
                   if e is not None and not all(f.credible) else "")
        return (f"Nothing is attributed, so the gap stays at {gap}%; the best single effect, {f.names[0]} at "
                f"{f.magnitude[0]:.3g} (68% CI {f.magnitude_ci[0][0]:.3g}-{f.magnitude_ci[0][1]:.3g}{outside}), would "
                f"shrink it held out by {_pct(f.gap_shrink)}.")

    def inseparable(self, name: str) -> tuple[tuple[str, float], ...]:
        """Effects the data cannot separate from ``name`` (``collinear``), with the cosine."""
        return tuple((b if a == name else a, c) for a, b, c in self.collinear if name in (a, b))

    def to_dict(self) -> dict:
        adequacy = {"alpha": attribution.ADEQUACY_ALPHA, "verdict": self.verdict, "sentence": self.verdict_sentence,
                    "baseline": self.baseline_adequacy.to_dict() if self.baseline_adequacy else None,
                    "combination": self.combination_adequacy.to_dict() if self.combination_adequacy else None,
                    "steps": [a.to_dict() for a in self.step_adequacy]}
        return {
            "valid": self.valid, "invalid_reason": self.invalid_reason, "answer": list(self.answer),
            "baseline": {"rmse_pct": self.baseline_rmse_pct, "max_abs_deviation_pct": self.baseline_maxdev_pct,
                         "noise_rms_pct": self.noise_rms_pct, "gap_pct": self.baseline_gap_pct},
            "localisation": self.localisation.to_dict(),
            "ranking": [f.to_dict(in_combination=self.in_combination(f)) for f in self.ranking],
            "combination": [f.to_dict(in_combination=self.in_combination(f)) for f in self.combination],
            "attributed": list(self.attributed), "structural_mismatch": self.structural_mismatch,
            "explained_share": self.explained.to_dict() if self.explained is not None else None,
            "candidates": [f.to_dict() for f in self.candidates],
            "candidate_effects": list(self.candidates[-1].names) if self.candidates else [],
            "model_discrepancy": {"sd": self.discrepancy_sd, "steps_surviving": n_surviving(self.discrepancy_checks),
                                  "refits": [c.to_dict() for c in self.discrepancy_checks],
                                  "sentence": self.discrepancy_sentence()},
            "collinear": [list(c) for c in self.collinear],
            "not_separable_from_attributed": {n: [[o, c] for o, c in self.inseparable(n)] for n in self.attributed},
            "verified_combination": self.verified, "adequacy": adequacy,
            "effects": [e.describe() for e in self.effects], "not_solved_cases": list(self.not_solved_cases),
            "reserve_moments_n_m": {c: dict(r) for c, r in self.reserves_n_m.items()},
            "measured_cases": list(self.measured_cases), "n_studies": self.n_studies,
            "leave_one_study_out": "applicable" if self.n_studies > 1 else "one study: leave-one-study-out not applicable",
            "measurements_left_out_as_twins": list(self.twins_dropped), "comparison_notes": list(self.notes),
        }


def diagnose(measurements: Measurements, base: Variant, effects: Sequence[Effect], *, surfaces=None,
             baseline=None, pool_predictions: Sequence = (), n_bootstrap: int = 100, seed: int = 0,
             verify: bool = True, progress=None, discrepancy_sd: float = model.MODEL_DISCREPANCY_SD) -> Diagnosis:
    """Diagnose the gap between ``base`` (the model) and ``measurements``; ``surfaces`` / ``baseline`` may be
    precomputed for the same ``base`` and cases; ``pool_predictions``: the uncertainty pool's predictions (same cases),
    whose spread enters the fits as covariance (``diagnosis.model.with_anatomy``)."""
    obs = observations(measurements, pm=base.pm)
    baseline = predict(base) if baseline is None else baseline
    if surfaces is None:
        surfaces = attribution.response_surfaces(base, effects, baseline=baseline, progress=progress)
    surfaces = {e.name: surfaces[e.name] for e in effects}
    base_vec = prediction_vector(baseline, obs)
    obs = model.with_anatomy(obs, base_vec, [prediction_vector(p, obs) for p in pool_predictions])
    loc = localise(obs, base_vec, case_features(base.pm.model, base.cases), n_bootstrap=n_bootstrap, seed=seed)
    rel = 100.0 * relative_residuals(base_vec, obs)
    # with no measured case solved by the baseline there is nothing to fit an effect to: no ranking, no combination
    ranking = attribution.rank_effects(surfaces, obs, base_vec, n_bootstrap=n_bootstrap, seed=seed) \
        if np.isfinite(base_vec).any() else []
    candidates = attribution.greedy_combination(surfaces, obs, base_vec, ranking, n_bootstrap=n_bootstrap, seed=seed)
    step_adequacy = tuple(attribution.fit_adequacy(f, obs, base_vec) for f in candidates)
    # the steps whose evidence holds beside the model discrepancy, from the first on
    obs_d = model.with_discrepancy(obs, base_vec, discrepancy_sd)
    checks = tuple(attribution.discrepancy_refit(f, surfaces, obs_d, base_vec) for f in candidates)
    n_kept = n_surviving(checks)
    kept = candidates[:n_kept]
    last = (n_kept or len(candidates)) - 1  # the share is judged on the kept steps (all of them if none is kept)
    explained = attribution.judge_combination(candidates[last], step_adequacy[last]) if candidates else None
    combo = kept if kept and (explained.passes or attribution.attributed_as_part(kept[0])) else []
    verified = _verified(base, surfaces, combo[-1], obs, base_vec) if verify and combo else {}
    not_solved = tuple(c for c in obs.cases if not np.all(np.isfinite(base_vec[np.array(obs.case) == c])))
    d = Diagnosis(loc, tuple(ranking), tuple(combo), tuple(attribution.collinear_pairs(surfaces, obs)), rmse(rel),
                  attribution.max_abs(rel), verified, tuple(effects), not_solved,
                  measured_cases=tuple(obs.cases), n_studies=obs.n_studies, twins_dropped=obs.twins_dropped,
                  notes=comparison_notes(obs), baseline_adequacy=attribution.baseline_adequacy(obs, base_vec),
                  step_adequacy=step_adequacy, reserves_n_m=model.reserve_moments_n_m(base, not_solved),
                  candidates=tuple(candidates), explained=explained, discrepancy_checks=checks,
                  discrepancy_sd=discrepancy_sd)
    if not d.valid:
        log.warning("diagnosis invalid: %s", d.invalid_reason)
    return d


def _verified(base: Variant, surfaces, fit: EffectFit, obs, base_vec) -> dict:
    """The real model at the combination's fitted magnitudes: in-sample residuals (percent), and its largest |z|
    against the same Sidak bound as the held-out verdict."""
    vec = prediction_vector(predict(attribution.apply_combination(base, surfaces, fit)), obs)
    r = 100.0 * relative_residuals(vec, obs)
    solved = np.isfinite(vec) & np.isfinite(base_vec)
    real = attribution.assess(np.where(solved, vec - obs.value, 0.0), obs, solved, label="+".join(fit.names),
                              heldout=False).to_dict()
    return {"effects": list(fit.names), "magnitude": list(fit.magnitude), "in_sample_rmse_pct": rmse(r),
            "in_sample_max_abs_deviation_pct": attribution.max_abs(r),
            "per_case_residual_pct": {c: float(np.nanmean(r[np.array(obs.case) == c])) for c in obs.cases},
            **{k: real[k] for k in ("max_abs_z", "worst_z", "worst_observation", "z_bound_sidak")},
            "n_compared": real["n"], "unsolved": int(np.count_nonzero(np.isfinite(base_vec) & ~np.isfinite(vec)))}


def comparison_notes(obs) -> tuple[str, ...]:
    """What the comparison assumed (absolute IDPs through the disc area; ratios formed here)."""
    notes = []
    q = list(obs.rows["quantity"])
    absolute_idp = sorted({k[1] for k, n, qq in zip(obs.key, obs.normalised, q, strict=True) if qq == "idp_MPa" and not n})
    if absolute_idp:
        areas = ", ".join(f"{lv} {obs.disc_area_mm2[lv]:.0f} mm2" for lv in absolute_idp)
        notes.append(f"idp_MPa compared in absolute units: predicted IDP = disc compression / ({model.IDP_FORCE_FACTOR:.3f} "
                     f"x A) (Nachemson 1960; Dreischarf et al. 2013), A the model's disc area ({areas}; ellipse through "
                     f"the endplate corners and lateral body points); conversion sd "
                     f"{100 * model.IDP_CONVERSION_SHARED_REL:.0f}% shared by a subject's level and "
                     f"{100 * model.IDP_CONVERSION_CASE_REL:.0f}% per case (assumptions)")
    if any(n and qq != "ratio_to_standing" and not qq.startswith("activation:")
           for n, qq in zip(obs.normalised, q, strict=True)):
        notes.append("ratios to standing formed from the measurements carry their standing reading's error as one "
                     "covariance column shared by all ratios of that subject and level")
    return tuple(notes)


def _fmt(x, f=".1f") -> str:
    return "nan" if x is None or not np.isfinite(x) else format(x, f)


def _pct(fraction) -> str:
    """A fraction as a whole percentage; n/a when undefined (a gap shrink whose baseline is within the noise)."""
    return "n/a" if fraction is None or not np.isfinite(fraction) else f"{100 * fraction:.0f}%"


def _magnitudes(f: EffectFit, ci: str = " (68% CI {:.3g}-{:.3g})") -> str:
    """``name = magnitude`` and its 68% interval (in the format ``ci``; '': none) of each effect of ``f``."""
    return ", ".join(f"{n} = {m:.3g}" + ci.format(lo, hi)
                     for n, m, (lo, hi) in zip(f.names, f.magnitude, f.magnitude_ci, strict=True))


def format_report(d: Diagnosis, *, command: str = "", uncertainty: str = "", run: dict | None = None) -> str:
    """Markdown text of the report; ``uncertainty``: what the residual covariance holds beyond the measurements' sd;
    ``run``: ``write_report``'s (time per stage, the model runs' warnings)."""
    L = ["# lumbarload gap report", ""]
    if not d.valid:
        L += [f"**INVALID DIAGNOSIS**: {d.invalid_reason}. The ranking and attribution below rest on a minority of "
              "the measured cases and must not be used.", ""]
    L += [" ".join(d.answer), ""]
    if command:
        L += [f"Command: `{command}`", ""]
    if uncertainty:
        L += [f"Model uncertainty in every fit and in the verdict: {uncertainty}.", ""]
    if d.discrepancy_sd > 0:
        L += [f"Model discrepancy: an effect is attributed only if its evidence also holds beside one common error of "
              f"the muscle demand of every load case, sd {100 * d.discrepancy_sd:.0f}% (the spread of published erector "
              "spinae moment arms; Kennedy & O'Hagan 2001); a gap along that direction is a structural mismatch, not "
              "an effect.", ""]
    if d.verdict:
        att = _magnitudes(d.combination[-1], "") if d.combination else "none"
        cand = f"; candidates, not attributed: {' + '.join(d.candidates[-1].names)}" if d.rejected else ""
        L += [f"**Verdict: {d.verdict}** (attributed: {att}{cand}). {d.verdict_sentence}", ""]
    L += [d.solved_text(), "", "## Where the gap lies", "",
          f"Baseline (no effect): RMSE {_fmt(d.baseline_rmse_pct)}% and maximal |deviation| {_fmt(d.baseline_maxdev_pct)}% "
          "of the measured values, in each measurement's own normalisation"
          + (f"; the measurements' stated noise is {_fmt(d.noise_rms_pct)}% RMS, so the gap above the noise is "
             f"{_fmt(d.baseline_gap_pct)}% (sqrt(RMSE^2 - noise^2))."
             if np.isfinite(d.noise_rms_pct) else "."), ""]
    for note in d.notes:
        L += [f"Comparison: {note}.", ""]
    if d.twins_dropped:
        L += ["Second readings of a trial already compared (left out, one observation per trial): "
              + "; ".join(d.twins_dropped), ""]
    L += ["| load case | level | quantity | measured | predicted | residual % | z |", "|---|---|---|---|---|---|---|"]
    for r in d.localisation.residuals.itertuples(index=False):
        L.append(f"| {r.load_case} | {r.level} | {r.quantity} | {r.measured:.3g} | {_fmt(r.predicted, '.3g')} | "
                 f"{_fmt(r.residual_pct, '+.1f')} | {_fmt(r.z, '+.2f')} |")
    L += ["", "Feature trends (slope of the residual, percent per unit, bootstrap 68% interval):", "",
          "| feature | slope | 68% CI | Pearson r |", "|---|---|---|---|"]
    for f, info in d.localisation.features.items():
        if info["testable"]:
            L.append(f"| {f} | {info['slope_pct_per_unit']:+.3f} | [{info['slope_ci68'][0]:+.3f}, {info['slope_ci68'][1]:+.3f}] "
                     f"| {info['pearson_r']:+.2f} |")
        else:
            L.append(f"| {f} | not testable ({info['n_distinct']} distinct values) | | |")
    L += ["", "Per level (mean residual, bootstrap 68% interval over load cases): "
          + "; ".join(format_level(lv, v) for lv, v in d.localisation.levels.items()),
          "", "## Which effect", "",
          "Held-out = leave one load case out (fit on the others, score the held-out case); a held-out case the "
          "fitted magnitude leaves unsolved keeps its baseline residual.", "",
          "'passes rule': the attribution rule alone (evidence, shrink, signal, identifiable; credibility not checked); "
          "'chosen': a member of the accepted combination below.", "",
          "'RMSE shrink': 1 - held-out RMSE after / before, the measurement noise included (what the attribution rule "
          "asks >= 10% of); 'gap': the held-out RMSE with the measurement noise taken out (sqrt(RMSE^2 - noise RMS^2), "
          "noise RMS = the stated sd's), the sim-to-real gap proper; 'gap shrink' its reduction (n/a: the baseline is "
          "within the noise).", "",
          "| rank | effect | fitted | 68% CI | plausible | identifiable | held-out RMSE before -> after % | held-out gap before -> after % | held-out max dev after % | RMSE shrink | gap shrink | held-out chi2 drop | passes rule | chosen |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    by_name = {e.name: e for e in d.effects}
    for i, f in enumerate(d.ranking, 1):
        e = by_name.get(f.names[0])
        at_bound = e is not None and not e.discrete and f.magnitude[0] in (min(e.grid), max(e.grid))
        plaus = ("yes" if f.plausible[0] else "NO") + (" (at the grid bound)" if at_bound and f.magnitude[0] != e.neutral else "")
        L.append(f"| {i} | {f.names[0]} | {f.magnitude[0]:.3g} | [{f.magnitude_ci[0][0]:.3g}, {f.magnitude_ci[0][1]:.3g}] | "
                 f"{plaus} | {'yes' if f.identifiable[0] else 'no (flat objective)'} | "
                 f"{_fmt(f.heldout_rmse_before_pct)} -> {_fmt(f.heldout_rmse_after_pct)} | "
                 f"{_fmt(f.heldout_gap_before_pct)} -> {_fmt(f.heldout_gap_after_pct)} | {_fmt(f.heldout_maxdev_after_pct)} | "
                 f"{100 * f.shrink:.0f}% | {_pct(f.gap_shrink)} | {f.heldout_chi2_drop:.1f} | {'yes' if f.attributed else 'no'} | "
                 f"{'yes' if d.in_combination(f) else 'no'} |")
    if d.collinear:
        L += ["", "Collinear (the data cannot separate them): " + "; ".join(f"{a} ~ {b} (cos {c:+.2f})" for a, b, c in d.collinear)]
    L += ["", "## Combination (greedy forward selection, same held-out scoring)", ""]
    if d.n_studies <= 1:
        L += ["One study: leave-one-study-out not applicable (held-out scores leave one load case out).", ""]
    if (held := d.discrepancy_sentence()) and not d.held_back:  # held back, the verdict line says it
        L.append(held + ".")
    if d.rejected:
        L.append("Greedy selection accepted the steps below, but they are candidates, not an attribution: "
                 + (d.explained.describe() if d.explained is not None else "not assessed") + " (structural mismatch).")
    elif d.part_only:
        L.append(f"Share of the gap explained: {d.explained.describe()}; attributed as a part of the gap, its first "
                 "effect passing the rule on evidence divided by the dispersion of what it leaves (structural mismatch "
                 "beside it).")
    elif d.explained is not None:
        L.append(f"Share of the gap explained: {d.explained.describe()}.")
    elif not d.combination:
        L.append("No effect passes the attribution rule (held-out and in-sample generalised chi2 drops >= 9, held-out "
                 "RMSE shrink >= 10%, fitted change a 5-sigma signal, identifiable, fitted magnitude or its 68% interval in the "
                 "literature range): the gap is not attributed to any effect of the library.")
    for f in d.candidates:
        mags = _magnitudes(f, " [{:.3g}, {:.3g}]")
        study = (f"; leave-one-study-out RMSE {_fmt(f.study_heldout_rmse_after_pct)}%, max |dev| "
                 f"{_fmt(f.study_heldout_maxdev_after_pct)}%" if np.isfinite(f.study_heldout_rmse_after_pct) else "")
        fit_a = next((a for a in d.step_adequacy if a.label == "+".join(f.names)), None)
        chi2 = (f"; held-out chi2 {fit_a.chi2:.1f} for n = {fit_a.n} (p = {fit_a.p_value:.2g}), largest |z| "
                f"{fit_a.max_abs_z:.1f} at {' '.join(fit_a.worst)}" if fit_a is not None and fit_a.n else "")
        lo, hi = f.gap_shrink_sd_smaller_larger
        L.append(f"- {mags}: held-out RMSE {_fmt(f.heldout_rmse_after_pct)}% (gap without the noise "
                 f"{_fmt(f.heldout_gap_before_pct)}% -> {_fmt(f.heldout_gap_after_pct)}%, shrink {_pct(f.gap_shrink)}; "
                 f"{_pct(lo)} / {_pct(hi)} were the stated sd {100 * NOISE_SD_SENSITIVITY:.0f}% smaller / larger), held-out max |dev| "
                 f"{_fmt(f.heldout_maxdev_after_pct)}%{study}{chi2}")
    for n in d.attributed:
        others = d.inseparable(n)
        L.append(f"- {n}: the data cannot separate it from " + ", ".join(f"{o} (cos {c:+.2f})" for o, c in others)
                 + " (another effect of the same signature may be the cause)" if others else
                 f"- {n}: no effect of the library is collinear with it on these data (|cos| <= {attribution.COLLINEAR_COS:g})")
    if d.verified:
        v = d.verified
        L += ["", f"Real-model run with {', '.join(v['effects'])} at the fitted magnitudes: in-sample RMSE "
              f"{_fmt(v['in_sample_rmse_pct'])}%, max |dev| {_fmt(v['in_sample_max_abs_deviation_pct'])}%."]
    L += ["", "## Effect library", ""]
    for e in d.effects:
        L.append(f"- **{e.name}** ({e.parameter}, off at {e.neutral:g}, literature {e.literature_range[0]:g}-{e.literature_range[1]:g}): "
                 f"{e.description}. {e.citation}")
    if run:
        jobs = run.get("jobs", 1)
        L += ["", "## Run", "", f"Time per stage (wall, {f'{jobs} worker processes' if jobs > 1 else 'one process'}): "
              + ", ".join(f"{k} {v:.1f} s" for k, v in run.get("timings_s", {}).items())
              + ("; CPU " + ", ".join(f"{v:.1f} s in {k}" for k, v in run["cpu_s"].items()) if run.get("cpu_s") else "")
              + (f"; {run['pool_samples_from_cache']} pool phantoms' extraction errors stored (shipped with the package or cached)"
                 if run.get("pool_samples_from_cache") else "") + "."]
        warnings = run.get("model_run_warnings") or ["none"]
        L += ["", f"Warnings of the model runs (summarised): {'; '.join(warnings)}."]
    return "\n".join(L) + "\n"


def plot_ranking(d: Diagnosis, path) -> Path:
    """Figure: held-out RMSE before and after each ranked effect, with the measurement noise level."""
    fig, ax = pyplot().subplots(figsize=(8, 4))
    names = [f.names[0] for f in d.ranking]
    x = np.arange(len(names))
    ax.bar(x - 0.2, [f.heldout_rmse_before_pct for f in d.ranking], 0.4, label="before")
    ax.bar(x + 0.2, [f.heldout_rmse_after_pct for f in d.ranking], 0.4, label="after (held-out)")
    if np.isfinite(d.noise_rms_pct):  # the part of the RMSE no model removes
        ax.axhline(d.noise_rms_pct, color="0.3", ls="--", lw=1, label=f"measurement noise ({d.noise_rms_pct:.1f}% RMS)")
    ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("RMSE of residuals (%)")
    ax.legend()
    fig.tight_layout()
    return save_png(fig, path, dpi=90)


def write_report(d: Diagnosis, out_dir, *, command: str = "", figures: bool = True, extra: dict | None = None,
                 uncertainty: str = "", run: dict | None = None) -> dict[str, Path]:
    """gap_report.md, gap_report.json and (optionally) residuals_vs_features.png, effect_ranking.png;
    ``uncertainty``: ``format_report``'s sentence on the model uncertainty; ``run``: how the run went (``jobs``,
    ``timings_s`` per stage, ``model_run_warnings`` summarised), in both files."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = {**d.to_dict(), "command": command, **(extra or {}), **({"run": run} if run else {})}
    text = format_report(d, command=command, uncertainty=uncertainty, run=run)
    files = {"gap_report.md": write_text_atomic(out / "gap_report.md", text),
             "gap_report.json": write_text_atomic(out / "gap_report.json", strict_json(doc, default=_json))}
    if figures:
        files["residuals_vs_features.png"] = plot_features(d.localisation, out / "residuals_vs_features.png")
        files["effect_ranking.png"] = plot_ranking(d, out / "effect_ranking.png")
    return files


def _json(o):
    return o.tolist() if isinstance(o, np.generic | np.ndarray) else str(o)
