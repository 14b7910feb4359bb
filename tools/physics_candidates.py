"""Issue 6: the validation table under each physics candidate, one change at a time (reproduces the note).

Run from the repository root::

    .venv/bin/python tools/physics_candidates.py [--input DIR]

``DIR`` is a ``lumbarload validate`` subject folder (``DIR/input`` of a validate run) or a phantom folder;
without it the validation reference subject is written to a temporary folder. The model is built once; every
candidate changes ONE thing (a mechanics modifier of ``pipeline.mechanics.solve_load_cases``, the neutral
posture, per-case geometry, or the posture assumption of one case) and re-solves the five Wilke cases with the
default options. Printed per candidate: L4/L5 compression in standing (N) and its largest activation, then per
case the % of standing and its deviation from the measured ratio, the solver status (``R`` = reserve moments
needed), Pearson r over the five cases and the largest |deviation|.

Candidates are sensitivities, not fits: each names the literature or model question it probes; none is the
default unless the note says so. It prints, it does not write files.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from feasibility_margins import validation_subject  # same folder-input convention

from lumbarload.diagnosis.effects import CurvedPathTransform
from lumbarload.musclemodel.posture import neutral_posture
from lumbarload.pipeline.mechanics import solve_load_cases
from lumbarload.pipeline.run import RunOptions
from lumbarload.pipeline.validate import STANDING_CASE

LEVEL = "L4_L5"


class _LigamentScale:
    """Ligament stiffness (toe and linear regions of Lerchl eq. 1) times ``factor``."""

    def __init__(self, factor: float) -> None:
        self.factor = factor

    def ligament_laws(self, laws):
        return [dataclasses.replace(w, k_nl_n_per_m_e=w.k_nl_n_per_m_e * self.factor,
                                    k_lin_n_per_m=w.k_lin_n_per_m * self.factor) for w in laws]


class _DiscScale:
    """Disc restoring moments times ``factor``."""

    def __init__(self, factor: float) -> None:
        self.factor = factor

    def disc_moments(self, disc):
        return {j: self.factor * np.asarray(v) for j, v in disc.items()}


class _ActivationFloor:
    """Minimum activation ``a`` of the muscles in ``groups`` (None = every muscle): forces a x Fmax imposed."""

    def __init__(self, a: float, groups=None) -> None:
        self.a, self.groups = a, groups

    def muscle_force_floor_n(self, pm, case, posture):
        fmax = np.array([m.max_force_n for m in pm.model.muscles])
        sel = np.array([self.groups is None or m.group in self.groups for m in pm.model.muscles])
        return np.where(sel, self.a * fmax, 0.0)


_ABDOMINALS = frozenset({"rectus_abdominis", "external_oblique", "internal_oblique"})


def candidates():
    """(label, kind, payload): kind is 'modifiers', 'neutral' (neutral_posture kwargs), 'curved' (fraction) or
    'cases' (case name -> LoadCase field changes)."""
    return [
        ("baseline (defaults)", "modifiers", ()),
        ("ligaments x0.5", "modifiers", (_LigamentScale(0.5),)),
        ("ligaments x2", "modifiers", (_LigamentScale(2.0),)),
        ("disc x1/0.3 (Schmidt 1998 whole-segment 1.8 N m/deg as disc)", "modifiers", (_DiscScale(1 / 0.3),)),
        ("pelvis share 0.30", "cases", {"*": {"pelvis_share": 0.30}}),
        ("pelvis share 0.50", "cases", {"*": {"pelvis_share": 0.50}}),
        ("curved erector paths, fraction 1 (diagnosis.effects)", "curved", 1.0),
        ("neutral: no compensation (realigned CT angles)", "neutral", {"limit_deg": 0.0}),
        ("neutral: Tikhonov 0.6 N m/deg", "neutral", {"angle_weight_n_m_per_deg": 0.6}),
        ("neutral: Tikhonov 1.8 N m/deg (Schmidt segment stiffness)", "neutral", {"angle_weight_n_m_per_deg": 1.8}),
        ("every case +2 deg trunk flexion (COM ~1 cm anterior)", "cases", {"*": {"trunk_flexion_deg": 2.0}}),
        ("every case +4 deg trunk flexion (COM ~2 cm anterior)", "cases", {"*": {"trunk_flexion_deg": 4.0}}),
        ("abdominal floor 0.016 (diagnosis co-contraction fit)", "modifiers", (_ActivationFloor(0.016, _ABDOMINALS),)),
        ("every-muscle floor 0.01", "modifiers", (_ActivationFloor(0.01),)),
        ("flexed forward at 30 deg trunk (AMMR Wilke model)", "cases", {"standing_flexed_40": {"trunk_flexion_deg": 30.0}}),
        ("crate: lean back 10 deg", "cases", {"standing_20kg_20cm": {"trunk_flexion_deg": -10.0}}),
        ("crate: lean back 10 deg, 15 cm", "cases",
         {"standing_20kg_20cm": {"trunk_flexion_deg": -10.0, "hand_load_distance_cm": 15.0}}),
    ]


def _cases_with(cases, changes):
    out = []
    for c in cases:
        ch = dict(changes.get(c.name, {}))
        for k, v in changes.get("*", {}).items():
            ch[k] = (getattr(c, k) + v) if k == "trunk_flexion_deg" else v
        if "pelvis_share" in ch and c.hip_flexion_deg is not None:
            ch.pop("pelvis_share")  # the hip angle is prescribed there
        out.append(dataclasses.replace(c, **ch))
    return out


def solve_candidate(pm, cases, kind, payload):
    opts = RunOptions()
    if kind == "modifiers":
        return solve_load_cases(pm, cases, opts, modifiers=payload)
    if kind == "cases":
        return solve_load_cases(pm, _cases_with(cases, payload), opts)
    if kind == "neutral":
        neutral = neutral_posture(pm.model.chain, **payload)
        return solve_load_cases(dataclasses.replace(pm, model=dataclasses.replace(pm.model, neutral=neutral)),
                                cases, opts)
    if kind == "curved":
        tr = CurvedPathTransform(payload)
        out = []
        for c in cases:
            out += solve_load_cases(dataclasses.replace(pm, model=tr(pm, pm.model, c)), [c], opts)
        return out
    raise ValueError(kind)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--input", type=Path, default=None)
    args = ap.parse_args()
    pm, ref, cases = validation_subject(args.input)
    names = [c.name for c in cases if c.name != STANDING_CASE]
    print(f"{LEVEL}: % of standing (deviation from measured); R = reserve moments needed")
    print(f"{'candidate':60s} {'standing':>14s} " + " ".join(f"{n[:22]:>24s}" for n in names) + "      r  max|dev|")
    for label, kind, payload in candidates():
        res = {r.load_case.name: r for r in solve_candidate(pm, cases, kind, payload)}
        comp = {n: {j.level: j.compression_n for j in r.joints}[LEVEL] for n, r in res.items()}
        st = comp[STANDING_CASE]
        cells, devs, meas, pred = [], [], [100.0], [100.0]
        for n in names:
            p = 100.0 * comp[n] / st
            d = 100.0 * (p - ref[n]) / ref[n]
            devs.append(abs(d))
            meas.append(float(ref[n]))
            pred.append(p)
            flag = "R" if res[n].status == "infeasible_reserve" else " "
            cells.append(f"{p:7.0f}% ({d:+5.0f}%) {flag}")
        r = float(np.corrcoef(meas, pred)[0, 1])
        print(f"{label:60s} {st:5.0f} N a{res[STANDING_CASE].max_activation:4.2f} " + " ".join(f"{c:>24s}" for c in cells)
              + f"  {r:5.3f}  {max(devs):6.1f}%")


if __name__ == "__main__":
    main()
