"""The effect library: named, physically modelled changes to the model that static optimisation leaves out.

Each ``Effect`` has one parameter (unit in the name), its ``neutral`` (off) value, a literature range and citation,
the grid on which a diagnosis evaluates the real model, and a change of model *inputs*, never of outputs: load
cases, masses, strengths, the criterion, mechanics hooks (``pipeline.hooks.MechanicsHook`` in ``Variant.modifiers``)
or per-case geometry (``Variant.case_transforms``)."""

from __future__ import annotations

import dataclasses
import functools
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lumbarload.diagnosis.measurements import DiagnosisError
from lumbarload.diagnosis.model import Variant
from lumbarload.musclemodel.chain import UPPER_BODY_SEGMENTS, build_chain
from lumbarload.musclemodel.dynamics import joint_loads_required
from lumbarload.musclemodel.geometry import carried_via_points, joint_placements, vertebrae_crossed
from lumbarload.musclemodel.model import with_chain
from lumbarload.musclemodel.posture import pose
from lumbarload.pipeline.hooks import NoChange

#: Abdominal (antagonist in extension tasks) muscle groups of musclemodel.
ABDOMINAL_GROUPS: tuple[str, ...] = ("rectus_abdominis", "internal_oblique", "external_oblique")
#: Area of the diaphragm / pelvic-floor "piston" the intra-abdominal pressure acts on, m2 (assumed transverse
#: abdominal cross-section of an adult, the order of the piston models cited by Arjmand & Shirazi-Adl 2006).
IAP_AREA_M2 = 0.03
#: Anterior offset of the IAP force's line of action from the T12/L1 joint centre, m (assumption).
IAP_LEVER_M = 0.05
#: Reference lever of the hand-load moment scaling (per 100 N m of external flexion moment at L4/L5).
MOMENT_SCALE_N_M = 100.0
HAND_MOMENT_LEVEL = "L4_L5"
#: Muscle stress at maximal voluntary contraction the literature's %MVC ranges refer to, MPa (Lerchl 2022): a floor
#: a_min is the force a_min x REFERENCE_STRESS_MPA x PCSA whatever sigma_max a run uses (not a_min x Fmax).
REFERENCE_STRESS_MPA = 1.0
#: Joint whose frame gives the upper body's anterior direction (landmarks joint frame: x anterior).
COM_SHIFT_JOINT = "T12_L1"
#: Erector spinae groups whose long fascicles follow the spine's curvature in flexion (curved_muscle_paths).
ERECTOR_GROUPS: tuple[str, ...] = ("longissimus", "iliocostalis")
#: Inferior shift of the centre of rotation per unit posterior shift (assumed; Pearcy & Bogduk 1988 find the
#: flexion ICRs of L1-S1 spread posteriorly *and* inferiorly, near the upper endplate of the lower vertebra).
COR_INFERIOR_PER_POSTERIOR = 0.5


def _grid(lo: float, hi: float, n: int) -> tuple[float, ...]:
    """``n`` evenly spaced points from ``lo`` to ``hi``, rounded so that the neutral value is hit exactly (the
    grids of data/effects.toml reach beyond the literature range; interpolation error <= ~1.2 measurement sd)."""
    return tuple(round(float(x), 10) for x in np.linspace(lo, hi, n))


@functools.lru_cache(maxsize=4096)
def _flexion_required_n_m(model, case) -> float:
    """Required L4/L5 flexion moment of ``case`` (N m, joint frame; cached per model object and case)."""
    req = joint_loads_required(model.chain, pose(model.chain, model.neutral, case), case)
    return float(req.moment_vector_n_m([f"{HAND_MOMENT_LEVEL}/flexion"])[0])


def hand_load_moment_n_m(model, case) -> float:
    """External flexion moment of the hand load about L4/L5 (N m, positive flexing): the required extensor moment of
    the case minus that of the same posture without the load (``pin.rnea``)."""
    if case.hand_load_kg <= 0:
        return 0.0
    without = _flexion_required_n_m(model, dataclasses.replace(case, hand_load_kg=0.0))
    return -(_flexion_required_n_m(model, case) - without)


def external_flexion_moment_n_m(model, case) -> float:
    """External (gravity + hand load) flexion moment about L4/L5 in the case's posture, N m (positive flexing)."""
    return -_flexion_required_n_m(model, case)


@dataclass(frozen=True)
class Effect:
    """One effect of the library: ``apply(variant, value)`` is ``change(variant, value)``, left out at the
    neutral value unless ``change_at_neutral``."""

    name: str = ""
    parameter: str = ""
    neutral: float = 0.0
    literature_range: tuple[float, float] = (0.0, 1.0)
    grid: tuple[float, ...] = ()
    citation: str = ""
    description: str = ""
    discrete: bool = False
    change: Callable[[Variant, float], Variant] | None = field(default=None, compare=False, repr=False)
    change_at_neutral: bool = False

    def apply(self, v: Variant, value: float) -> Variant:
        if self.change is None:
            raise NotImplementedError(f"effect {self.name!r} has no change")
        return self.change(v, float(value)) if self.change_at_neutral or float(value) != self.neutral else v

    def in_range(self, value: float) -> bool:
        return self.literature_range[0] <= value <= self.literature_range[1]

    def describe(self) -> dict:
        return {"name": self.name, "parameter": self.parameter, "neutral": self.neutral,
                "literature_range": list(self.literature_range), "grid": list(self.grid),
                "citation": self.citation, "description": self.description, "discrete": self.discrete}


def _appended(name: str, make: Callable, v: Variant, value: float) -> Variant:
    """``v`` with ``make(value)`` added to its ``modifiers`` or ``case_transforms`` (``name``)."""
    return dataclasses.replace(v, **{name: (*getattr(v, name), make(value))})


def _hook(make: Callable, name: str = "modifiers") -> Callable[[Variant, float], Variant]:
    """The change ``_appended`` makes with ``make`` (a partial: effects are pickled with their change)."""
    return functools.partial(_appended, name, make)


# --- load-case, strength, criterion and mass changes --------------------------------------------------------
def _lean_back(v: Variant, deg_per_10_n_m: float) -> Variant:
    """The trunk extended by ``deg_per_10_n_m`` per 10 N m of the hand load's flexion moment about L4/L5."""
    cases = []
    for c in v.cases:
        m = hand_load_moment_n_m(v.pm.model, c)
        if m > 0:
            c = dataclasses.replace(c, trunk_flexion_deg=max(-30.0, c.trunk_flexion_deg - deg_per_10_n_m * m / 10.0))
        cases.append(c)
    return v.with_cases(cases)


def _pelvis_share(v: Variant, share: float) -> Variant:
    return v.with_cases(dataclasses.replace(c, pelvis_share=share) if c.hip_flexion_deg is None else c for c in v.cases)


def _sigma_max(v: Variant, mpa: float) -> Variant:
    """Every fascicle's max force = ``mpa`` x PCSA."""
    f = mpa / float(v.options.sigma_max_mpa)
    muscles = tuple(dataclasses.replace(m, max_force_n=m.max_force_n * f) for m in v.pm.model.muscles)
    model = dataclasses.replace(v.pm.model, muscles=muscles)
    return dataclasses.replace(v, pm=dataclasses.replace(v.pm, model=model),
                               options=dataclasses.replace(v.options, sigma_max_mpa=mpa))


def _criterion(v: Variant, exponent: float) -> Variant:
    name = {2.0: "squares", 3.0: "cubic"}.get(exponent)
    if name is None:
        raise DiagnosisError("criterion", f"exponent {exponent} not offered by pipeline.mechanics", "use 2 or 3")
    return dataclasses.replace(v, options=dataclasses.replace(v.options, criterion=name))


def _upper_body_mass(v: Variant, scale: float) -> Variant:
    """Upper-body (T12 and above, head-neck, arms) mass and inertia times ``scale``, COM positions unchanged."""
    upper = {*UPPER_BODY_SEGMENTS, "arm_left", "arm_right"}
    pm = v.pm.with_segment_masses(upper, lambda s: dataclasses.replace(
        s, mass_kg=s.mass_kg * scale, inertia_about_com_kg_m2=s.inertia_about_com_kg_m2 * scale))
    return dataclasses.replace(v, pm=pm)


def _upper_body_com(v: Variant, anterior_mm: float) -> Variant:
    """The COM of every upper-body segment (T12 and above, head-neck; not the arms, whose COM follows their posture)
    moved anteriorly along the T12/L1 joint frame's x axis, mass unchanged; the neutral standing joint angles are
    kept (re-balancing the posture would hide most of the shift in a posture change)."""
    jf = next((j for j in v.pm.model_landmarks.joints if j.name == COM_SHIFT_JOINT), None)
    if jf is None:
        raise DiagnosisError("upper_body_com_shift", f"the model has no {COM_SHIFT_JOINT} joint", "use a model with T12/L1")
    shift_mm = anterior_mm * np.asarray(jf.frame.rotation, float)[:, 0]
    shifted = v.pm.with_segment_masses(set(UPPER_BODY_SEGMENTS), keep_neutral=True, change=lambda s: (
        dataclasses.replace(s, com_mm=np.asarray(s.com_mm, float) + shift_mm)))
    return dataclasses.replace(v, pm=shifted)


# --- mechanics hooks (``pipeline.hooks.MechanicsHook`` objects in ``Variant.modifiers``) ------------------------
@dataclass(frozen=True, eq=False)
class IAPModifier(NoChange):
    """Intra-abdominal pressure P = base + gain x (external L4/L5 flexion moment / 100 N m), kPa, acting on the
    diaphragm (``IAP_AREA_M2``) as an upward force on the upper body along its superior axis, ``IAP_LEVER_M``
    anterior of the T12/L1 joint centre; the pelvic-floor reaction acts on the pelvis, below every lumbar joint."""

    gain_kpa_per_100_n_m: float = 0.0
    base_kpa: float = 0.0

    def pressure_kpa(self, external_moment_n_m: float) -> float:
        return max(0.0, self.base_kpa + self.gain_kpa_per_100_n_m * max(0.0, external_moment_n_m) / MOMENT_SCALE_N_M)

    def required_loads(self, pm, case, posture, required):
        k_top = required.index("T12_L1")
        ext_flex = -float(required.moment_vector_n_m([f"{HAND_MOMENT_LEVEL}/flexion"])[0])
        p_pa = 1000.0 * self.pressure_kpa(ext_flex)
        if p_pa <= 0:
            return required
        rots, origins = required.joint_rotation_world, required.joint_origin_world_m
        force_w = p_pa * IAP_AREA_M2 * rots[k_top][:, 2]
        point_w = origins[k_top] + IAP_LEVER_M * rots[k_top][:, 0]
        m_w = required.required_moment_world_n_m - np.cross(point_w - origins, force_w)
        f_w = required.required_force_world_n - force_w
        return dataclasses.replace(required, required_moment_world_n_m=m_w, required_force_world_n=f_w,
                                   required_moment_local_n_m=np.einsum("kji,kj->ki", rots, m_w),
                                   required_force_local_n=np.einsum("kji,kj->ki", rots, f_w))


@dataclass(frozen=True, eq=False)
class CoContractionModifier(NoChange):
    """Minimum activation of the abdominal groups, as %MVC: their forces a_min x ``REFERENCE_STRESS_MPA`` x PCSA
    (N; at most Fmax) are imposed; the optimiser balances the rest."""

    min_activation: float = 0.0

    def muscle_force_floor_n(self, pm, case, posture):
        groups = np.array([m.group in ABDOMINAL_GROUPS for m in pm.model.muscles])
        pcsa_mm2 = np.array([m.pcsa_mm2 for m in pm.model.muscles])
        fmax = np.array([m.max_force_n for m in pm.model.muscles])
        return np.where(groups, np.minimum(self.min_activation * REFERENCE_STRESS_MPA * pcsa_mm2, fmax), 0.0)


@dataclass(frozen=True, eq=False)
class LoadRisingCoContractionModifier(NoChange):
    """Abdominal activation floor a_min = gain x max(0, external L4/L5 flexion moment) / ``MOMENT_SCALE_N_M`` in
    the case's prescribed posture, imposed as ``CoContractionModifier`` imposes its constant floor."""

    gain_per_100_n_m: float = 0.0

    def muscle_force_floor_n(self, pm, case, posture):
        a_min = self.gain_per_100_n_m * max(0.0, external_flexion_moment_n_m(pm.model, case)) / MOMENT_SCALE_N_M
        return CoContractionModifier(a_min).muscle_force_floor_n(pm, case, posture)


@dataclass(frozen=True, eq=False)
class PassiveStiffnessModifier(NoChange):
    """Scale of the ligament force-length laws (eq. 1 stiffnesses) and of the disc moment-rotation laws."""

    scale: float = 1.0

    def ligament_laws(self, laws):
        return tuple(dataclasses.replace(w, k_nl_n_per_m_e=w.k_nl_n_per_m_e * self.scale,
                                         k_lin_n_per_m=w.k_lin_n_per_m * self.scale,
                                         f_a_n=w.f_a_n * self.scale, f_b_n=w.f_b_n * self.scale) for w in laws)

    def disc_moments(self, disc):
        return {j: np.asarray(m) * self.scale for j, m in disc.items()}


@dataclass(frozen=True, eq=False)
class LigamentPrestrainModifier(NoChange):
    """Every ligament's pre-strain raised by ``added_strain``: rest length l0 = neutral length / (1 + p + dp),
    transition and failure points at the same strains of the new l0, K_l kept and K_nl re-derived for continuity
    at A (``musclemodel.passive.law_from_parameters``)."""

    added_strain: float = 0.0

    def ligament_laws(self, laws):
        out = []
        for w in laws:
            p = float(w.prestrain)
            q = p + self.added_strain
            if not q > -1.0:
                raise DiagnosisError(w.name, f"pre-strain {q:g} (<= -1) has no rest length", "add a smaller slack")
            l0 = w.l0_m * (1.0 + p) / (1.0 + q)
            la, lb = l0 * (w.l_a_m / w.l0_m), l0 * (w.l_b_m / w.l0_m)
            k_nl = w.k_lin_n_per_m / (w.exponent * (la - l0) ** (w.exponent - 1.0))
            f_a = k_nl * (la - l0) ** w.exponent
            out.append(dataclasses.replace(w, l0_m=l0, l_a_m=la, l_b_m=lb, k_nl_n_per_m_e=k_nl, f_a_n=f_a,
                                           f_b_n=f_a + w.k_lin_n_per_m * (lb - la), prestrain=q))
        return tuple(out)


# --- posture-dependent geometry (a model per load case: ``Variant.case_transforms``) ----------------------------
def _relative_flexion_deg(model, case) -> dict[str, float]:
    """Segmental flexion of each spine joint in ``case`` relative to the neutral standing posture (deg)."""
    posture = pose(model.chain, model.neutral, case)
    return {j: float(posture.angles.spine_deg.get(j, (0.0, 0.0, 0.0))[0]) for j in model.chain.spine_joint_names}


@dataclass(frozen=True, eq=False)
class CoRShiftTransform:
    """Per load case: every lumbar joint centre moved posteriorly by ``mm_per_deg`` x its segmental flexion (deg,
    relative to neutral standing; extension does not shift) and inferiorly by ``COR_INFERIOR_PER_POSTERIOR`` of
    that, along the joint's own axes (x anterior, z superior); the chain is rebuilt on these centres, so moment
    arms, gravity levers and joint loads follow."""

    mm_per_deg: float = 0.0

    def __call__(self, pm, model, case):
        shift = {j: self.mm_per_deg * max(0.0, f) for j, f in _relative_flexion_deg(model, case).items()}
        if not any(v > 0 for v in shift.values()):
            return model
        lm, joints = pm.model_landmarks, []
        for jf in lm.joints:
            s = shift.get(jf.name, 0.0)
            if s > 0:
                rot = np.asarray(jf.frame.rotation, float)
                origin = np.asarray(jf.frame.origin_mm, float) - s * rot[:, 0] - COR_INFERIOR_PER_POSTERIOR * s * rot[:, 2]
                jf = dataclasses.replace(jf, frame=dataclasses.replace(jf.frame, origin_mm=origin))
            joints.append(jf)
        return with_chain(model, build_chain(dataclasses.replace(lm, joints=tuple(joints)), pm.model_masses))


@dataclass(frozen=True, eq=False)
class CurvedPathTransform:
    """Per load case: each long erector spinae fascicle (``ERECTOR_GROUPS``, two points, crossing vertebrae) gets a
    via point on every vertebra it passes. In standing it is where the straight line crosses the vertebra's
    mid-plane (standing is unchanged); in the case's posture it is ``fraction`` of the way from the posed straight
    line to that point carried with the vertebra (1: the muscle keeps its standing distance to each vertebra)."""

    fraction: float = 0.0

    def __call__(self, pm, model, case):
        if self.fraction == 0.0:
            return model
        chain = model.chain
        posture = pose(chain, model.neutral, case)
        if all(abs(a) < 1e-9 for ang in posture.angles.spine_deg.values() for a in ang):
            return model
        d_neu, d_case = joint_placements(chain, model.neutral.q), joint_placements(chain, posture.q)
        muscles, changed = [], False
        for el in model.muscles:
            between = vertebrae_crossed(el) if el.group in ERECTOR_GROUPS else []
            if between:
                p0, p1 = el.points
                el = dataclasses.replace(el, points=(p0, *carried_via_points(chain, d_neu, d_case, p0, p1, between,
                                                                              self.fraction), p1))
                changed = True
            muscles.append(el)
        return with_chain(model, chain, muscles) if changed else model


# --- the library (diagnosis/data/effects.toml: names, parameters, ranges, grids, citations) ----------------------
LIBRARY_FILE = Path(__file__).parent / "data" / "effects.toml"
#: Per library effect: the change it makes to the model (``Effect.change``) and whether it applies at the neutral
#: value too (where the change is not the identity there, e.g. a pelvic share the catalogue case does not have).
CHANGES: dict[str, tuple[Callable[[Variant, float], Variant], bool]] = {
    "intra_abdominal_pressure": (_hook(IAPModifier), False),
    "co_contraction": (_hook(CoContractionModifier), False),
    "backward_lean": (_lean_back, False),
    "passive_stiffness": (_hook(PassiveStiffnessModifier), False),
    "lumbopelvic_rhythm": (_pelvis_share, True),
    "upper_body_mass": (_upper_body_mass, False),
    "sigma_max": (_sigma_max, True),
    "criterion": (_criterion, True),
    "cor_posterior_shift": (_hook(CoRShiftTransform, "case_transforms"), False),
    "curved_muscle_paths": (_hook(CurvedPathTransform, "case_transforms"), False),
    "ligament_prestrain": (_hook(LigamentPrestrainModifier), False),
    "upper_body_com_shift": (_upper_body_com, False),
    "intra_abdominal_pressure@constant": (_hook(functools.partial(IAPModifier, 0.0)), False),
    "co_contraction@load_rising": (_hook(LoadRisingCoContractionModifier), False),
}


def _library() -> tuple[Effect, ...]:
    """The effects of ``LIBRARY_FILE`` in its order, each with its ``CHANGES`` entry."""
    rows = tomllib.loads(LIBRARY_FILE.read_text(encoding="utf-8"))["effect"]
    return tuple(Effect(r["name"], r["parameter"], float(r["neutral"]), tuple(float(x) for x in r["literature_range"]),
                        _grid(*r["grid"]), r["citation"], r["description"], r.get("discrete", False),
                        *CHANGES[r["name"]]) for r in rows)


LIBRARY: tuple[Effect, ...] = _library()


def effect_by_name(name: str) -> Effect:
    for e in LIBRARY:
        if e.name == name:
            return e
    raise DiagnosisError("--effects", f"unknown effect {name!r}", f"use all or names from {', '.join(e.name for e in LIBRARY)}")


def select_effects(spec: str | None) -> tuple[Effect, ...]:
    """``all`` / None: every effect of the library; else comma-separated names, each once in first-appearance order
    (``--effects a,a``; unknown ones refused)."""
    if spec is None or spec.strip() in ("", "all"):
        return LIBRARY
    return tuple(effect_by_name(n) for n in dict.fromkeys(s.strip() for s in spec.split(",") if s.strip()))
