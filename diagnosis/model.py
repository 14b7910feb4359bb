"""The model side of a diagnosis: a ``Variant`` (what an effect changes: patient model, load cases, options,
mechanics hooks), its predictions (always ``pipeline.mechanics.solve_load_cases``, never a correction of outputs),
and the measurements mapped onto them in the measurement's own normalisation."""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from lumbarload.diagnosis.measurements import (
    ACTIVATION_PREFIX,
    ALL_LEVELS,
    STANDING_CASE,
    MeasurementError,
    Measurements,
    study_keys,
    validate_table,
)
from lumbarload.landmarks.names import LandmarkName
from lumbarload.pipeline.loadcases import LoadCaseError, select_load_cases
from lumbarload.pipeline.mechanics import solve_load_cases

log = logging.getLogger(__name__)

#: Model quantity compared with each measured quantity (IDP and implant force are proportional to disc
#: compression: Nachemson 1960; Rohlmann 2008 vertebral body replacement).
MODEL_QUANTITY = {
    "compression_N": "compression_N", "ap_shear_N": "ap_shear_N", "lateral_shear_N": "lateral_shear_N",
    "idp_MPa": "compression_N", "implant_force_N": "compression_N", "ratio_to_standing": "compression_N",
}
#: Disc compression from intradiscal pressure: F = IDP_FORCE_FACTOR x IDP x A, A the disc's cross-sectional area.
#: Nachemson 1960 (Acta Orthop Scand Suppl 43): nucleus pressure about 1.5 x the compressive load per disc area,
#: IDP = 1.5 F / A; Dreischarf et al. 2013 (Med Eng Phys 35:1385, finite elements): near linear, a factor of this
#: order varying with the posture. (As the literature reports them; neither is in shared/data: verify.)
IDP_FORCE_FACTOR = 1.0 / 1.5
#: Relative sd of F / (IDP A) common to every absolute IDP of one subject and level (one covariance column): the
#: factor (about 15%) and the diagnosed model's disc area standing in for the measured subject's (an ellipse through
#: the endplate corners and the body's lateral points; adult L4/L5 areas scatter by about 20%):
#: sqrt(0.15^2 + 0.20^2) = 0.25. Assumption, recorded in the report.
IDP_CONVERSION_SHARED_REL = 0.25
#: Relative sd of the factor's posture dependence (Dreischarf et al. 2013), independent per load case. Assumption.
IDP_CONVERSION_CASE_REL = 0.10


@dataclass(frozen=True, eq=False)
class Variant:
    """A model state to evaluate: patient model, load cases (catalogue order), options, mechanics hooks."""

    pm: object  # pipeline.run.PatientModel
    cases: tuple  # musclemodel.types.LoadCase
    options: object  # pipeline.run.RunOptions
    #: ``pipeline.hooks.MechanicsHook`` objects passed to ``solve_load_cases`` (``diagnosis.effects`` modifiers).
    modifiers: tuple = ()
    #: Per-load-case model changes, applied in order at solve time: ``(pm, model, case) -> SpineModel`` (``model``
    #: itself when the case is unchanged).
    case_transforms: tuple = ()

    def with_cases(self, cases) -> Variant:
        return dataclasses.replace(self, cases=tuple(cases))


def solve_variant(v: Variant):
    """``pipeline.mechanics.solve_load_cases`` for a variant, with its hooks, each case on its model after the
    ``case_transforms`` (cases on the same model solved together); results in case order."""
    groups: dict[int, tuple[object, list[int]]] = {}
    for i, c in enumerate(v.cases):
        model = v.pm.model
        for t in v.case_transforms:
            model = t(v.pm, model, c)
        groups.setdefault(id(model), (model, []))[1].append(i)
    out: list = [None] * len(v.cases)
    for model, idx in groups.values():
        pm = v.pm if model is v.pm.model else dataclasses.replace(v.pm, model=model)
        for i, res in zip(idx, solve_load_cases(pm, [v.cases[i] for i in idx], v.options, modifiers=v.modifiers), strict=True):
            out[i] = res
    return tuple(out)


def reserve_moments_n_m(v: Variant, names: Sequence[str]) -> dict[str, dict[str, float]]:
    """Per load case ``names`` of ``v`` (those the muscles cannot carry): the reserve moment (N m) per level the
    model needs with reserve actuators (levels without one left out)."""
    cases = tuple(c for c in v.cases if c.name in set(names))
    with_reserves = dataclasses.replace(v, cases=cases, options=dataclasses.replace(v.options, reserve_actuators=True))
    return {r.load_case.name: {jl.level: float(jl.reserve_moment_n_m) for jl in r.joints if jl.reserve_moment_n_m > 0}
            for r in solve_variant(with_reserves)}


Predictions = dict  # (load_case, level, model_quantity) -> float (NaN: case not solved)


def predict(v: Variant) -> Predictions:
    """Per load case (by name): compression/AP/lateral shear per level (N), per-group mean activation (level 'all')."""
    out: Predictions = {}
    for res in solve_variant(v):
        name = res.load_case.name
        for jl in res.joints:
            out[(name, jl.level, "compression_N")] = float(jl.compression_n)
            out[(name, jl.level, "ap_shear_N")] = float(jl.ap_shear_n)
            out[(name, jl.level, "lateral_shear_N")] = float(jl.lateral_shear_n)
        groups: dict[str, list[float]] = {}
        for m in res.muscles:
            g = groups.setdefault(m.group, [0.0, 0.0])
            g[0] += m.force_n
            g[1] += m.max_force_n
        for g, (f, fmax) in groups.items():
            out[(name, ALL_LEVELS, ACTIVATION_PREFIX + g)] = f / fmax if fmax > 0 else math.nan
        if not res.ok:
            out[(name, "_status", "")] = math.nan
    return out


@dataclass(frozen=True, eq=False)
class Observations:
    """Measurement rows compared with the model (``observations``): ``value``/``sd`` in the measurement's
    normalisation; ``key`` the model entry (load_case, level, model quantity); ``normalised``: divided by the
    standing prediction; ``study`` the study key of each row; ``twins_dropped`` the second readings left out."""

    rows: object  # pandas DataFrame of the rows used
    value: NDArray[np.float64]
    sd: NDArray[np.float64]
    key: tuple
    normalised: NDArray[np.bool_]
    case: tuple[str, ...]
    study: tuple[str, ...]
    #: (n, K) extra covariance columns (residual covariance diag(sd^2) + anatomy @ anatomy.T): first the
    #: ``n_measurement_columns`` measurement errors shared by several rows, then the pool's (``with_anatomy``).
    anatomy: NDArray[np.float64] | None = None
    twins_dropped: tuple[str, ...] = ()
    #: per row, the factor from the model quantity to the measured one (MPa per N for an absolute IDP); None: 1.
    model_scale: NDArray[np.float64] | None = None
    n_measurement_columns: int = 0
    #: disc area (mm2) per level used to compare absolute IDPs
    disc_area_mm2: Mapping[str, float] | None = None

    @property
    def n_studies(self) -> int:
        return len(set(self.study))

    def __len__(self) -> int:
        return len(self.value)

    @property
    def cases(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(self.case))

    @property
    def measurement_sd(self) -> NDArray[np.float64]:
        """Per row, the sd of the measurement with its shared parts (subject variability not included)."""
        if self.anatomy is None or self.n_measurement_columns == 0:
            return self.sd.copy()
        u = self.anatomy[:, : self.n_measurement_columns]
        return np.sqrt(self.sd**2 + np.sum(u**2, axis=1))


def disc_areas_mm2(pm) -> dict[str, float]:
    """Cross-sectional area (mm2) of each disc of the model (``model_landmarks``): the mean over the two endplates
    facing it (one where the other lacks the landmarks, e.g. the sacrum) of ``_endplate_area_mm2``."""
    lm = pm.model_landmarks
    out = {}
    for jf in lm.joints:
        upper, _, lower = jf.name.partition("_")
        areas = [x for x in (_endplate_area_mm2(lm, upper, (LandmarkName.ANTERIOR_INFERIOR_CORNER, LandmarkName.POSTERIOR_INFERIOR_CORNER)),
                             _endplate_area_mm2(lm, lower, (LandmarkName.ANTERIOR_SUPERIOR_CORNER, LandmarkName.POSTERIOR_SUPERIOR_CORNER))) if x]
        if areas:
            out[jf.name] = float(np.mean(areas))
    return out


def _endplate_area_mm2(lm, level: str, corners: tuple) -> float | None:
    """Ellipse area (mm2) pi/4 x depth (between the endplate's ``corners``) x width (the body's lateral points) of
    one endplate of ``level``; None without those landmarks."""
    try:
        a, p = (np.asarray(lm.position_mm(level, n), float) for n in corners)
        left, right = (np.asarray(lm.position_mm(level, n), float) for n in (LandmarkName.BODY_LATERAL_LEFT, LandmarkName.BODY_LATERAL_RIGHT))
    except KeyError:
        return None
    return math.pi / 4.0 * float(np.linalg.norm(a - p)) * float(np.linalg.norm(left - right))


def observations(m: Measurements, *, pm=None) -> Observations:
    """Measured values in their own normalisation, one observation per trial, with their covariance
    (docs/diagnosis.md, "How the measurements are compared"); ``pm``: the model, for the disc areas of absolute
    IDPs."""
    t = m.table
    compared = check_comparable(m)
    absolute_idp = t[(t["normalisation"] == "absolute") & (t["quantity"] == "idp_MPa")]
    if len(absolute_idp) and pm is None:
        r = absolute_idp.iloc[0]
        raise MeasurementError(m.origin, f"idp_MPa of {r['load_case']} at {r['level']} is absolute and no "
                               "model was given for the disc area",
                               "pass the patient model (observations(m, pm=...)) or normalise it to standing")
    areas = disc_areas_mm2(pm) if len(absolute_idp) else None
    studies = study_keys(t)
    readings = [_reading(m, r, i, studies[pos], areas) for pos, (i, r) in enumerate(t.iterrows())
                if compared[pos]]
    best: dict[tuple, _Reading] = {}  # per trial
    for r in readings:
        j = best.setdefault((r.subject, r.key), r)
        if r.preference > j.preference:
            best[(r.subject, r.key)] = r
    chosen, twins = [], []
    for r in readings:
        if best[(r.subject, r.key)] is r:
            chosen.append(r)
        else:
            twins.append(f"{r.key[0]} {r.key[1]} {t.loc[r.row, 'quantity']} of {r.subject} (second reading "
                           f"of the trial; source {t.loc[r.row, 'source']})")
            log.info("measurement %s left out: %s", r.row, twins[-1])
    # the shared covariance columns in first-use order; a standing reading's only when a chosen ratio was
    # formed with it, else its sd goes back on the diagonal
    ratio_groups = {g for r in chosen if r.normalised for g in r.shared if g[0] == "standing_reading"}
    groups: list[tuple] = []
    for r in chosen:
        for g in list(r.shared):
            if g[0] == "standing_reading" and g not in ratio_groups:
                r.sd = math.hypot(r.sd, r.shared.pop(g))
            elif g not in groups:
                groups.append(g)
    cols = np.zeros((len(chosen), len(groups)))
    for row, r in enumerate(chosen):
        for g, c in r.shared.items():
            cols[row, groups.index(g)] = c
    rows = t.loc[[r.row for r in chosen]].reset_index(drop=True)
    scales = np.array([r.scale for r in chosen])
    return Observations(rows, np.array([r.value for r in chosen]), np.array([r.sd for r in chosen]),
                        tuple(r.key for r in chosen), np.array([r.normalised for r in chosen], dtype=bool),
                        tuple(rows["load_case"]), tuple(r.study for r in chosen), twins_dropped=tuple(twins),
                        anatomy=cols if groups else None, n_measurement_columns=len(groups),
                        model_scale=None if np.all(scales == 1.0) else scales, disc_area_mm2=areas)


def check_comparable(m: Measurements) -> NDArray[np.bool_]:
    """The rows ``observations`` compares (all but the standing references of ratios); refused without one."""
    t = m.table
    compared = ((t["normalisation"] == "absolute") | (t["load_case"] != STANDING_CASE)).to_numpy(bool)
    if not compared.any():
        raise MeasurementError(m.origin, "no row to compare (only standing rows of standing-normalised data)",
                               "add measurements of other load cases")
    return compared


@dataclass(eq=False)
class _Reading:
    """One compared measurement (table index ``row``) in the comparison's normalisation."""

    row: object
    value: float
    sd: float
    key: tuple  # (load_case, level, model quantity)
    normalised: bool  # divided by the standing reading
    study: str
    subject: str
    scale: float  # from the model quantity to the measured one (MPa per N for an absolute IDP)
    shared: dict  # covariance columns shared with other readings: group -> entry

    @property
    def preference(self) -> tuple[bool, float]:
        """Rank among the readings of one trial: an absolute reading first, else the smallest relative sd with
        its shared parts."""
        total_sd = math.sqrt(self.sd ** 2 + sum(c * c for c in self.shared.values()))
        return not self.normalised, -total_sd / max(abs(self.value), 1e-300)


def _reading(m: Measurements, r, row, study: str, areas) -> _Reading:
    """Table row ``r`` (index ``row``) in the comparison's normalisation, with its shared columns."""
    t, q, subject, level = m.table, r["quantity"], str(r["subject_id"]), r["level"]
    key = (r["load_case"], level, q if q.startswith(ACTIVATION_PREFIX) else MODEL_QUANTITY[q])
    v, s, scale, shared = r["value"], r["sd"], 1.0, {}
    if r["normalisation"] == "absolute" and q == "idp_MPa":
        if level not in areas:
            raise MeasurementError(m.origin, f"absolute idp_MPa at {level}: the model has no endplate "
                                   "landmarks there for the disc area", "normalise it to standing")
        scale = 1.0 / (IDP_FORCE_FACTOR * areas[level])
        s = math.hypot(s, IDP_CONVERSION_CASE_REL * v)
        shared[("idp_conversion", subject, level)] = IDP_CONVERSION_SHARED_REL * abs(v)
        if r["load_case"] == STANDING_CASE:
            shared[("standing_reading", subject, level, q)] = float(r["sd"])
            s = IDP_CONVERSION_CASE_REL * abs(v)  # its reading error is in the column above
    elif r["normalisation"] == "standing" and q != "ratio_to_standing":
        sel = t[(t["subject_id"] == r["subject_id"]) & (t["level"] == level) & (t["quantity"] == q)
                & (t["load_case"] == STANDING_CASE)]
        ref, ref_sd = float(sel["value"].iloc[0]), float(sel["sd"].iloc[0])  # not 0: validate_table
        v, s = r["value"] / ref, r["sd"] / abs(ref)
        shared[("standing_reading", subject, level, q)] = -v * ref_sd / abs(ref)
    normalised = r["normalisation"] == "standing"
    return _Reading(row, float(v), float(s), key, normalised, study, subject, scale, shared)


#: Share of the pool's per-observation variance added once more as independent (diagonal) variance in
#: ``with_anatomy``: K pool draws span at most K of the n directions, the diagnosed subject's deviation all of them.
#: Calibrated by ``python -m bench diagnosis_calibration`` (each pool phantom as the patient, 8 x 25 no-effect data
#: sets): rejected at ADEQUACY_ALPHA 0.01 in 31% / 5% / 1.5% / 0% for 0 / 0.25 / 0.5 / 1; 0.5 rejects about alpha.
POOL_INDEPENDENT_VARIANCE = 0.5


def with_anatomy(obs: Observations, base_vec: NDArray, pool_vecs: Sequence[NDArray],
                 independent: float = POOL_INDEPENDENT_VARIANCE) -> Observations:
    """``obs`` with the pool's deviations from ``base_vec`` over sqrt(K) as covariance columns, plus ``independent``
    x their per-observation variance on the diagonal (docs/diagnosis.md)."""
    if not pool_vecs:
        return obs
    u = np.stack([np.asarray(p, dtype=np.float64) - base_vec for p in pool_vecs], axis=1) / math.sqrt(len(pool_vecs))
    u = np.where(np.isfinite(u), u, 0.0)
    if independent > 0:
        u = np.hstack([u, np.diag(np.sqrt(independent * np.sum(u**2, axis=1)))])
    if obs.anatomy is not None:  # measurement columns first, then subject variability
        u = np.hstack([obs.anatomy, u])
    return dataclasses.replace(obs, anatomy=u)


#: Model discrepancy (Kennedy & O'Hagan 2001, J R Stat Soc B 63:425): relative sd of one factor common to every load
#: case's muscle demand, the share of each observation a structural error of the model scales (moment arms, load
#: sharing). A priori, from the published L4/L5 erector spinae moment arms, 5.0-7.0 cm (pipeline/data/
#: published_model_values.csv), read as mean +- 2 sd: 6.0 +- 0.5 cm, sd 1/12 of the arm; compression and activation
#: beyond standing scale with 1 / arm. Without such a term an effect of the library absorbs a structural mismatch
#: that resembles it and is named with false confidence (Brynjarsdottir & O'Hagan 2014, Inverse Problems 30:114007).
MODEL_DISCREPANCY_SD = 1.0 / 12.0


def discrepancy_column(obs: Observations, base_vec: NDArray, sd: float = MODEL_DISCREPANCY_SD) -> NDArray[np.float64]:
    """(n,) covariance column of ``MODEL_DISCREPANCY_SD``: sd x what a common demand factor scales in each row, the
    baseline's excess over standing for a ratio to standing (standing itself: 0), the whole baseline value for an
    absolute force, pressure or activation (0 where the baseline did not solve the row)."""
    part = np.where(obs.normalised, base_vec - 1.0, base_vec)
    return sd * np.where(np.isfinite(part), part, 0.0)


def with_discrepancy(obs: Observations, base_vec: NDArray, sd: float = MODEL_DISCREPANCY_SD) -> Observations:
    """``obs`` with ``discrepancy_column`` added to its covariance columns (``obs`` itself for sd 0)."""
    if sd <= 0:
        return obs
    col = discrepancy_column(obs, base_vec, sd)[:, None]
    return dataclasses.replace(obs, anatomy=col if obs.anatomy is None else np.hstack([obs.anatomy, col]))


def prediction_vector(pred: Predictions, obs: Observations) -> NDArray[np.float64]:
    """Model values matching ``obs`` (NaN where the case was not solved or the entry is missing)."""
    out = np.empty(len(obs))
    for k, (key, n) in enumerate(zip(obs.key, obs.normalised, strict=True)):
        p = pred.get(key, math.nan)
        if n:
            s = pred.get((STANDING_CASE, key[1], key[2]), math.nan)
            p = p / s if s and math.isfinite(s) else math.nan
        out[k] = p
    if obs.model_scale is not None:
        out = out * obs.model_scale
    return out


def residual_scale(obs: Observations) -> NDArray[np.float64]:
    """Scale of each observation's residual: |measured| (relative residual), 1 for activations (units of MVC)."""
    act = np.array([k[2].startswith(ACTIVATION_PREFIX) for k in obs.key], dtype=bool)
    return np.where(act, 1.0, np.abs(obs.value))


def relative_residuals(pred_vec: NDArray, obs: Observations) -> NDArray[np.float64]:
    """(prediction - measured) / scale per observation (fraction; ``residual_scale``)."""
    return (pred_vec - obs.value) / residual_scale(obs)


def required_cases(m: Measurements):
    """The catalogue ``LoadCase`` objects the measurements need (standing first), from ``pipeline.loadcases``."""
    try:
        return select_load_cases(",".join(dict.fromkeys((STANDING_CASE, *m.table["load_case"]))))
    except LoadCaseError as exc:
        raise MeasurementError(m.origin, f"load case(s) not in the catalogue: {exc.problem}",
                               "name catalogue cases (`lumbarload loadcases`)") from None


def with_absolute_readings(m: Measurements, which: str) -> Measurements:
    """``diagnose --absolute-idp``: ``m`` with its standing-normalised ``idp_MPa`` readings (``which``: all,
    standing or none) compared in MPa as well: the standing reading is added as an absolute row (and stays the
    ratios' denominator), another case's row turns absolute; unchanged when there is nothing to compare."""
    t = m.table
    pick = (t["quantity"] == "idp_MPa") & (t["normalisation"] == "standing")
    if which == "standing":
        pick &= t["load_case"] == STANDING_CASE
    if which == "none" or not pick.any():
        return m
    out = t.copy()
    out.loc[pick, "source"] += " [compared absolute]"
    out.loc[pick & (t["load_case"] != STANDING_CASE), "normalisation"] = "absolute"
    added = out[pick & (t["load_case"] == STANDING_CASE)].assign(normalisation="absolute")
    return validate_table(pd.concat([out, added], ignore_index=True), m.origin)
