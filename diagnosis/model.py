"""The model side of a diagnosis: a model variant (patient model + load cases + options + modifiers), its
predictions, and the measurements mapped onto them in the measurement's own normalisation.

A ``Variant`` is what an effect changes (``diagnosis.effects``): the ``PatientModel`` of ``pipeline.run``
(its ``SpineModel`` elements and masses), the ``LoadCase`` fields, ``RunOptions`` (criterion). Predictions
always come from ``pipeline.mechanics.solve_load_cases``: the real model, never a correction of outputs.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from diagnosis.measurements import (
    ACTIVATION_PREFIX,
    ALL_LEVELS,
    STANDING_CASE,
    MeasurementError,
    Measurements,
    study_keys,
)

log = logging.getLogger(__name__)

#: Model quantity compared with each measured quantity (IDP and implant force are proportional to disc
#: compression: Nachemson 1960; Rohlmann 2008 vertebral body replacement).
MODEL_QUANTITY = {
    "compression_N": "compression_N", "ap_shear_N": "ap_shear_N", "lateral_shear_N": "lateral_shear_N",
    "idp_MPa": "compression_N", "implant_force_N": "compression_N", "ratio_to_standing": "compression_N",
}
#: Quantities that may be compared in absolute units.
ABSOLUTE_OK = ("compression_N", "ap_shear_N", "lateral_shear_N", "implant_force_N")


@dataclass(frozen=True, eq=False)
class Variant:
    """A model state to evaluate: patient model, load cases (catalogue order), options, mechanics modifiers."""

    pm: object  # pipeline.run.PatientModel
    cases: tuple  # musclemodel.types.LoadCase
    options: object  # pipeline.run.RunOptions
    modifiers: tuple = ()
    label: str = "baseline"
    #: Per-load-case model changes, applied in order at solve time: callables ``(pm, model, case) -> SpineModel``
    #: (posture-dependent geometry: centre-of-rotation shift, curved muscle paths; ``diagnosis.effects``). A
    #: transform returns ``model`` itself when it leaves the case unchanged.
    case_transforms: tuple = ()

    def with_cases(self, cases) -> Variant:
        return dataclasses.replace(self, cases=tuple(cases))

    def with_model(self, model) -> Variant:
        return dataclasses.replace(self, pm=dataclasses.replace(self.pm, model=model))


def _solve(pm, cases, options, modifiers):
    from pipeline.mechanics import solve_load_cases

    if modifiers:
        return solve_load_cases(pm, cases, options, modifiers=modifiers)
    return solve_load_cases(pm, cases, options)


def solve_variant(v: Variant):
    """``pipeline.mechanics.solve_load_cases`` for a variant (modifiers passed when there are any).

    With ``case_transforms`` every case is solved with its own transformed model (cases a transform leaves
    unchanged share the variant's model and are solved together); results come back in case order.
    """
    if not v.case_transforms:
        return _solve(v.pm, v.cases, v.options, v.modifiers)
    groups: dict[int, tuple[object, list[int]]] = {}
    for i, c in enumerate(v.cases):
        model = v.pm.model
        for t in v.case_transforms:
            model = t(v.pm, model, c)
        groups.setdefault(id(model), (model, []))[1].append(i)
    out: list = [None] * len(v.cases)
    for model, idx in groups.values():
        pm = v.pm if model is v.pm.model else dataclasses.replace(v.pm, model=model)
        for i, res in zip(idx, _solve(pm, [v.cases[i] for i in idx], v.options, v.modifiers), strict=True):
            out[i] = res
    return tuple(out)


Predictions = dict  # (load_case, level, model_quantity) -> float (NaN: case not solved)


def predict(v: Variant) -> Predictions:
    """Per load case: compression/AP/lateral shear per level (N) and per-group mean activation (level 'all').

    Case names are the *original* names of the variant's cases (effects keep names), so measurements match.
    """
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
    """Measurement rows compared with the model (standing rows of standing-normalised data dropped; one row
    per trial, see ``observations``).

    ``value``/``sd`` in the measurement's normalisation (ratios for 'standing'); ``key`` the model entry
    (load_case, level, model quantity); ``normalised`` whether to divide by the standing prediction;
    ``study`` the study key of each row (``diagnosis.measurements.study_keys``: study_id, else subject_id);
    ``twins_dropped`` the rows left out as second readings of a trial already compared.
    """

    rows: object  # pandas DataFrame of the rows used
    value: NDArray[np.float64]
    sd: NDArray[np.float64]
    key: tuple
    normalised: NDArray[np.bool_]
    case: tuple[str, ...]
    study: tuple[str, ...]
    anatomy: NDArray[np.float64] | None = None  # (n, K): subject-variability directions (see with_anatomy)
    twins_dropped: tuple[str, ...] = ()

    @property
    def n_studies(self) -> int:
        """Number of distinct studies (leave-one-study-out needs at least two)."""
        return len(set(self.study))

    def __len__(self) -> int:
        return len(self.value)

    @property
    def cases(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(self.case))


def observations(m: Measurements) -> Observations:
    """Measured values in their own normalisation, one entry per trial.

    Rows of one subject with the same load case, level, model quantity and normalisation are readings of one
    trial (e.g. an intradiscal pressure from a paper's text and the ratio read from a figure of the same
    trial): the model predicts one number for them and they are not independent, so only the most precise
    reading (smallest sd relative to the value) is compared; the others are listed in ``twins_dropped``.
    """
    t = m.table
    studies_all = study_keys(t)
    keep, vals, sds, keys, norm, study = [], [], [], [], [], []
    for pos, (i, r) in enumerate(t.iterrows()):
        q = r["quantity"]
        mq = q if q.startswith(ACTIVATION_PREFIX) else MODEL_QUANTITY[q]
        if r["normalisation"] == "absolute":
            if not (q in ABSOLUTE_OK or q.startswith(ACTIVATION_PREFIX)):
                raise MeasurementError(m.origin, f"{q} cannot be compared in absolute units (no disc area in the model)",
                                       "normalise it to standing")
            v, s, n = r["value"], r["sd"], False
        else:
            if r["load_case"] == STANDING_CASE:
                continue  # the normalisation reference itself (ratio 1 by construction)
            if q == "ratio_to_standing":
                v, s = r["value"], r["sd"]
            else:
                sel = t[(t["subject_id"] == r["subject_id"]) & (t["level"] == r["level"]) & (t["quantity"] == q)
                        & (t["load_case"] == STANDING_CASE)]
                ref = float(sel["value"].iloc[0])
                if ref == 0:
                    raise MeasurementError(m.origin, f"standing {q} at {r['level']} is 0", "fix the standing row")
                v, s = r["value"] / ref, r["sd"] / abs(ref)
            n = True
        keep.append(i)
        vals.append(float(v))
        sds.append(float(s))
        keys.append((r["load_case"], r["level"], mq))
        norm.append(n)
        study.append((studies_all[pos], str(r["subject_id"])))
    if not keep:
        raise MeasurementError(m.origin, "no row to compare (only standing rows of standing-normalised data)",
                               "add measurements of other load cases")
    best: dict[tuple, int] = {}
    for k in range(len(keep)):
        trial = (study[k][1], keys[k], norm[k])
        j = best.get(trial)
        if j is None or sds[k] / max(abs(vals[k]), 1e-300) < sds[j] / max(abs(vals[j]), 1e-300):
            best[trial] = k
    chosen = sorted(best.values())
    dropped = []
    for k in sorted(set(range(len(keep))) - set(chosen)):
        dropped.append(f"{keys[k][0]} {keys[k][1]} {t.loc[keep[k], 'quantity']} of {study[k][1]} "
                       f"(second reading of the trial; source {t.loc[keep[k], 'source']})")
        log.info("measurement %s left out: %s", keep[k], dropped[-1])
    rows = t.loc[[keep[k] for k in chosen]].reset_index(drop=True)
    return Observations(rows, np.array([vals[k] for k in chosen]), np.array([sds[k] for k in chosen]),
                        tuple(keys[k] for k in chosen), np.array([norm[k] for k in chosen], dtype=bool),
                        tuple(rows["load_case"]), tuple(study[k][0] for k in chosen), twins_dropped=tuple(dropped))


def with_anatomy(obs: Observations, base_vec: NDArray, pool_vecs: Sequence[NDArray]) -> Observations:
    """Observations whose model uncertainty includes subject variability: ``anatomy`` columns are the
    deviations of other subjects' predictions (in the measurement normalisation) from the diagnosed subject's,
    over sqrt(K), so that the residual covariance is ``diag(sd^2) + anatomy @ anatomy.T`` (fits are then
    generalised least squares: directions in which subjects differ count less)."""
    if not pool_vecs:
        return obs
    u = np.stack([np.asarray(p, dtype=np.float64) - base_vec for p in pool_vecs], axis=1) / math.sqrt(len(pool_vecs))
    u = np.where(np.isfinite(u), u, 0.0)
    return dataclasses.replace(obs, anatomy=u)


def prediction_vector(pred: Predictions, obs: Observations) -> NDArray[np.float64]:
    """Model values matching ``obs`` (NaN where the case was not solved or the entry is missing)."""
    out = np.empty(len(obs))
    for k, (key, n) in enumerate(zip(obs.key, obs.normalised, strict=True)):
        p = pred.get(key, math.nan)
        if n:
            s = pred.get((STANDING_CASE, key[1], key[2]), math.nan)
            p = p / s if s and math.isfinite(s) else math.nan
        out[k] = p
    return out


def residual_scale(obs: Observations) -> NDArray[np.float64]:
    """Scale of each observation's residual: |measured| for forces, pressures and ratios (relative residual),
    1 for activations (residual in units of maximal activation: x 100 = percentage points of MVC)."""
    act = np.array([k[2].startswith(ACTIVATION_PREFIX) for k in obs.key], dtype=bool)
    return np.where(act, 1.0, np.abs(obs.value))


def relative_residuals(pred_vec: NDArray, obs: Observations) -> NDArray[np.float64]:
    """(prediction - measured) / scale per observation (fraction; ``residual_scale``)."""
    return (pred_vec - obs.value) / residual_scale(obs)


def required_cases(m: Measurements, names: Sequence[str] | None = None):
    """The catalogue ``LoadCase`` objects the measurements need (standing first), from ``pipeline.loadcases``."""
    from pipeline.loadcases import LoadCaseError, select_load_cases

    wanted = list(m.load_cases) if names is None else list(names)
    if STANDING_CASE not in wanted:
        wanted.insert(0, STANDING_CASE)
    try:
        return select_load_cases(",".join(wanted))
    except LoadCaseError as exc:
        raise MeasurementError(m.origin, f"load case(s) not in the catalogue: {exc.problem}",
                               "name catalogue cases (`lumbarload loadcases`)") from None
