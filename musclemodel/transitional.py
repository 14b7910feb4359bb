"""Transitional anatomy (six lumbar vertebrae, thirteen thoracic): the patient's levels on the model's names.

The multibody model (``musclemodel.chain``), its ~100 fascicles (``musclemodel/data/lumbar_fascicles.csv``)
and its ligaments are defined for the usual column: five mobile lumbar bodies L1..L5 between the pelvis
(sacrum) and the upper body, the upper body starting at T12, and the six joints T12_L1 ... L5_S1. A spine
with a sixth lumbar vertebra (L6) or a thirteenth thoracic one (T13) has one more presacral vertebra.

What is done (the physics)
--------------------------
Model names are assigned **counting up from the sacrum**: the patient's most caudal presacral vertebra
plays the model's L5, the next one up L4, and so on, through the thoracic column. The lumbosacral joint,
the most loaded and the one the muscle set is built around (multifidus, erector and psoas origins on the
sacrum and pelvis), is therefore always the model's L5_S1, and the five mobile lumbar bodies are the five
most caudal presacral vertebrae.

- L6 (six lumbar vertebrae): the model's L5..L1 are the patient's L6..L2; the patient's L1 plays the
  model's T12, i.e. it is the lowest level of the rigid upper body, and the patient's T12_L1 joint is not
  mobile (its segment mass joins the upper body). The five lumbar joints carrying loads are the patient's
  L1_L2 ... L6_S1.
- T13 (thirteen thoracic vertebrae, five lumbar): the lumbar bodies keep their names; the patient's T13
  plays the model's T12, so the thoracolumbar joint T12_L1 of the model is the patient's T13_L1.
- A sacralised L5 keeps the usual names (the fusion is partial in the masks and L5 stays a mobile body);
  the landmark stage flags it.

Vertebrae above the model's column (a cervical level with both L6 and T13, never in a lumbar CT) are left
out of the landmarks and their masses join the most cranial model segment, so the upper body's total
mass is unchanged. The chain is built from the renamed landmarks and masses; the pipeline renames the
joint levels back (``LevelMap.patient_joint``), so loads.csv and ligaments.csv report the patient's real
levels (L5_L6, L6_S1, ...). Muscle names (``Ps_L1_VB_r``), body names and model.urdf / model.osim keep the
model's names; the flag says so.

All positions stay world RAS mm (only names change); pure functions on frozen dataclasses.
"""

from __future__ import annotations

import dataclasses
import itertools
import re
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from lumbarload.landmarks.labels import SPINE_ORDER, VertebraLevel
from lumbarload.landmarks.types import SegmentMass, SegmentMasses, SpineLandmarks

#: Presacral vertebrae of the model's column, cranial to caudal (C1..T12, L1..L5).
MODEL_COLUMN: tuple[str, ...] = tuple(
    lv.name for lv in SPINE_ORDER if lv not in (VertebraLevel.T13, VertebraLevel.L6, VertebraLevel.S1)
)
#: Transitional vertebrae that, when present, take a place in the patient's column.
TRANSITIONAL_LEVELS: tuple[str, ...] = (VertebraLevel.T13.name, VertebraLevel.L6.name)
SACRUM = VertebraLevel.S1.name

_NAME_TOKEN = re.compile(r"(?<![A-Za-z0-9])(?:C[1-7]|T1[0-3]|T[1-9]|L[1-6]|S1)(?:_(?:C[1-7]|T1[0-3]|T[1-9]|L[1-6]|S1))?(?![A-Za-z0-9])")


@dataclass(frozen=True)
class LevelMap:
    """How the patient's vertebrae and joints are named in the model (identity for the usual anatomy).

    Attributes
    ----------
    vertebra_to_model
        Patient vertebra name -> model vertebra name, for every presacral level of the patient's column
        that has a model place (``"L6" -> "L5"``, ``"L1" -> "T12"`` for six lumbar vertebrae); ``"S1"``
        maps to itself.
    rigid_patient_joints
        Patient joints that lie inside a model body and are not mobile (``("T12_L1",)`` with L6).
    flags
        What was done, in words (empty for the usual anatomy).
    """

    vertebra_to_model: Mapping[str, str]
    rigid_patient_joints: tuple[str, ...] = ()
    flags: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "vertebra_to_model", MappingProxyType(dict(self.vertebra_to_model)))

    @property
    def vertebra_to_patient(self) -> Mapping[str, str]:
        """Model vertebra name -> patient vertebra name."""
        return MappingProxyType({m: p for p, m in self.vertebra_to_model.items()})

    @property
    def is_identity(self) -> bool:
        """True when every name is kept (no transitional vertebra)."""
        return all(p == m for p, m in self.vertebra_to_model.items())

    def patient_joint(self, model_joint: str) -> str:
        """Patient name of a model joint (``"L5_S1" -> "L6_S1"`` with L6); other names are returned as given."""
        to_patient = self.vertebra_to_patient
        parts = model_joint.split("_")
        if len(parts) == 2 and all(p in to_patient for p in parts):
            return f"{to_patient[parts[0]]}_{to_patient[parts[1]]}"
        return to_patient.get(model_joint, model_joint)

    def model_joint(self, patient_joint: str) -> str:
        """Model name of a patient joint (``"L6_S1" -> "L5_S1"``); other names are returned as given."""
        parts = patient_joint.split("_")
        if len(parts) == 2 and all(p in self.vertebra_to_model for p in parts):
            return f"{self.vertebra_to_model[parts[0]]}_{self.vertebra_to_model[parts[1]]}"
        return self.vertebra_to_model.get(patient_joint, patient_joint)

    def patient_text(self, text: str) -> str:
        """``text`` (a model flag or name) with every vertebra or joint name translated to the patient's."""
        if self.is_identity:
            return text
        return _NAME_TOKEN.sub(lambda m: self.patient_joint(m.group(0)), text)


def patient_column(levels: tuple[str, ...] | list[str] | set[str]) -> tuple[str, ...]:
    """The patient's presacral column, cranial to caudal: the usual levels plus the transitional ones in ``levels``."""
    present = set(levels)
    return tuple(
        lv.name for lv in SPINE_ORDER
        if lv is not VertebraLevel.S1 and (lv.name not in TRANSITIONAL_LEVELS or lv.name in present)
    )


def level_map(names: tuple[str, ...] | list[str] | set[str]) -> LevelMap:
    """The ``LevelMap`` of a patient whose vertebrae (landmark levels, mass segments) are ``names``.

    The patient's column is read caudal to cranial and paired with the model's column read the same way
    (module docstring). Positions of absent levels do not matter: a gap in the masks (T11 missing) does not
    shift the names of the levels above it.
    """
    column = patient_column(names)
    pairs = dict(zip(reversed(column), reversed(MODEL_COLUMN), strict=False))
    pairs[SACRUM] = SACRUM
    present = [lv for lv in TRANSITIONAL_LEVELS if lv in set(names)]
    if not present:
        return LevelMap(pairs)
    to_patient = {m: p for p, m in pairs.items()}
    lumbar = [to_patient[f"L{i}"] for i in range(1, 6)]
    model_t12 = to_patient["T12"]
    rigid = []
    upper_flag = f"the patient's {model_t12} is the lowest level of the rigid upper body (the model's T12)"
    if VertebraLevel.L6.name in present:
        above = column[column.index(model_t12) - 1]
        rigid.append(f"{above}_{model_t12}")
        upper_flag += f", its {above}_{model_t12} joint is not mobile"
    joints = [f"{to_patient['T12']}_{lumbar[0]}", *(f"{a}_{b}" for a, b in itertools.pairwise(lumbar)),
              f"{lumbar[-1]}_{SACRUM}"]
    flags = (
        f"transitional anatomy ({', '.join(present)}): model levels counted up from the sacrum; the five mobile "
        f"lumbar bodies are the patient's {lumbar[0]}-{lumbar[-1]}; {upper_flag}; loads.csv and ligaments.csv "
        f"report the patient's joints {', '.join(joints)}; muscle and body names (muscles.csv, model.urdf, "
        f"model.osim) keep the model's names ("
        + ", ".join(f"model {m} = patient {p}" for m, p in sorted(to_patient.items(), key=_order) if m != p
                    and (m.startswith("L") or m == "T12"))
        + ")",
    )
    return LevelMap(pairs, tuple(rigid), flags)


def _order(item: tuple[str, str]) -> int:
    names = [*MODEL_COLUMN, SACRUM]
    return names.index(item[0]) if item[0] in names else len(names)


def _merge_segments(name: str, parts: list[SegmentMass]) -> SegmentMass:
    """One segment of the total mass, mass-weighted COM (world RAS mm) and inertia about it (RAS axes)."""
    if len(parts) == 1:
        return dataclasses.replace(parts[0], segment=name)
    masses = np.array([float(s.mass_kg) for s in parts])
    total = float(masses.sum())
    coms = np.array([np.asarray(s.com_mm, float) for s in parts])
    com = (masses @ coms) / total if total > 0 else coms.mean(axis=0)
    inertia = np.zeros((3, 3))
    for s, m, c in zip(parts, masses, coms, strict=True):
        d_m = (c - com) * 1e-3
        inertia += np.asarray(s.inertia_about_com_kg_m2, float) + m * (float(d_m @ d_m) * np.eye(3) - np.outer(d_m, d_m))
    ct = float(masses @ np.array([s.ct_fraction for s in parts]) / total) if total > 0 else 0.0
    sources = {s.source for s in parts}
    source = sources.pop() if len(sources) == 1 else "ct+anthropometry"
    surfaces = [s.anterior_surface_mm for s in parts if s.anterior_surface_mm is not None]
    return SegmentMass(name, total, com, inertia, source, ct, surfaces[0] if surfaces else None,
                       note=f"merged {', '.join(s.segment for s in parts)} (transitional anatomy)")


def model_masses(masses: SegmentMasses, lmap: LevelMap) -> SegmentMasses:
    """``masses`` with vertebra segments renamed to model names; segments without a model place are merged
    into the most cranial model segment present (the upper body's total mass is unchanged)."""
    if lmap.is_identity:
        return masses
    column = [*MODEL_COLUMN, SACRUM]
    renamed: dict[str, list[SegmentMass]] = {}
    orphans: list[SegmentMass] = []
    for s in masses.segments:
        if s.segment in lmap.vertebra_to_model:
            renamed.setdefault(lmap.vertebra_to_model[s.segment], []).append(s)
        elif s.segment in column or s.segment in TRANSITIONAL_LEVELS:
            orphans.append(s)
        else:
            renamed.setdefault(s.segment, []).append(s)
    if orphans:
        top = min((n for n in renamed if n in column), key=column.index, default=None)
        if top is None:
            renamed.update({s.segment: [s] for s in orphans})
        else:
            renamed[top] = [*orphans, *renamed[top]]
    segments = tuple(_merge_segments(name, parts) for name, parts in renamed.items())
    return dataclasses.replace(masses, segments=segments)


def model_landmarks(landmarks: SpineLandmarks, lmap: LevelMap) -> SpineLandmarks:
    """``landmarks`` with vertebra, frame and joint names renamed to the model's (positions unchanged).

    Levels without a model place are left out, and so are joints touching them. A rigid patient joint
    (``LevelMap.rigid_patient_joints``) keeps its frame under its model name (``T11_T12``), which the chain
    does not use.
    """
    if lmap.is_identity:
        return landmarks
    to_model = lmap.vertebra_to_model

    def keep(level: str) -> bool:
        return level in to_model or level not in (*MODEL_COLUMN, *TRANSITIONAL_LEVELS, SACRUM)

    def rename(level: str) -> str:
        return to_model.get(level, level)

    points = tuple(dataclasses.replace(p, level=rename(p.level)) for p in landmarks.points if keep(p.level))
    frames = {rename(k): v for k, v in landmarks.vertebra_frames.items() if keep(k)}
    joints = tuple(
        dataclasses.replace(j, name=f"{rename(j.upper)}_{rename(j.lower)}", upper=rename(j.upper), lower=rename(j.lower))
        for j in landmarks.joints if j.upper in to_model and j.lower in to_model
    )
    missing = tuple(
        f"{rename(m.split('/', 1)[0])}/{m.split('/', 1)[1]}" if "/" in m else m
        for m in landmarks.missing if keep(m.split("/", 1)[0])
    )
    # per-level flags ("L1: vertebral body cut by the field of view ...") follow their level
    flags = tuple(f"{rename(f.split(': ', 1)[0])}: {f.split(': ', 1)[1]}" if ": " in f else f for f in landmarks.flags)
    return dataclasses.replace(
        landmarks,
        flags=flags,
        levels=tuple(rename(lv) for lv in landmarks.levels if lv in to_model),
        points=points,
        vertebra_frames=frames,
        joints=joints,
        missing=missing,
    )


def model_anatomy(landmarks: SpineLandmarks, masses: SegmentMasses) -> tuple[SpineLandmarks, SegmentMasses, LevelMap]:
    """The landmarks and masses of a patient on the model's names, and the map back (module docstring)."""
    lmap = level_map({*landmarks.levels, *(s.segment for s in masses.segments)})
    return model_landmarks(landmarks, lmap), model_masses(masses, lmap), lmap


__all__ = [
    "MODEL_COLUMN",
    "LevelMap",
    "level_map",
    "model_anatomy",
    "model_landmarks",
    "model_masses",
    "patient_column",
]
