"""Lerchl 2022's additions to the Christophy fascicle set (``musclemodel/data/added_fascicles.csv``).

Lerchl et al. 2022 (Front Bioeng Biotechnol 10:862804) added interspinales and multifidus fascicles attached to
the thoracic spine, 1 cm2 PCSA each (/work/shared/DESIGN.md section 4.3, issue 20 item 3). The attachments are
anatomical descriptions: interspinales between adjacent spinous processes; a multifidus fascicle from a spinous
process to the mamillary processes 2-4 levels below (Standring ed. 2016, Gray's Anatomy 41st ed.; the lumbar
pattern in Macintosh, Valencia & Bogduk 1986, Clin Biomech 1:196), the mamillary process on the posterior edge
of the superior articular process (Bogduk 2005, Clinical Anatomy of the Lumbar Spine and Sacrum, 4th ed.).

Placed on the default phantom's truth landmarks. Tolerances: positions compared exactly up to rounding (1e-9 mm:
both come from the same landmark arithmetic); moment-arm signs with a 1e-9 m floor under which a fascicle does
not cross a joint (musclemodel.geometry's own zero).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lumbarload.landmarks.names import LandmarkName
from lumbarload.musclemodel.geometry import moment_arm_matrix_m
from lumbarload.musclemodel.model import build_model
from lumbarload.musclemodel.muscles import (
    ADDED_FASCICLE_TABLE_PATH,
    EXTRAPOLATED_SPINOUS_NOTE,
    build_muscles,
    load_fascicle_table,
)
from lumbarload.musclemodel.passive import build_ligaments
from lumbarload.musclemodel.posture import pose
from lumbarload.musclemodel.types import SPINE_JOINT_NAMES, LoadCase

LERCHL_SOURCE = (
    "Lerchl et al. 2022, Front Bioeng Biotechnol 10:862804: interspinales and multifidus fascicles attached to "
    "the thoracic spine added at 1 cm2 PCSA each"
)
ANATOMY_SOURCE = (
    "multifidus from a spinous process to the mamillary processes 2-4 levels below: Standring (ed.) 2016, "
    "Gray's Anatomy 41st ed.; Macintosh, Valencia & Bogduk 1986, Clin Biomech 1:196; interspinales between "
    "adjacent spinous processes: Bogduk 2005, Clinical Anatomy of the Lumbar Spine and Sacrum, 4th ed."
)
#: Lerchl 2022's PCSA of every added fascicle, mm2 (1 cm2).
ADDED_PCSA_MM2 = 100.0
#: The spine's levels from the top, to count how many levels a fascicle spans.
LEVEL_ORDER = ("T11", "T12", "L1", "L2", "L3", "L4", "L5", "S1")
#: Below this |moment arm| (m) a fascicle does not cross the joint (the moment-arm matrix's zero).
NOT_CROSSING_M = 1e-9


@pytest.fixture(scope="module")
def phantom_landmarks(default_phantom):
    from lumbarload.phantom.truth import truth_to_segment_masses, truth_to_spine_landmarks

    return truth_to_spine_landmarks(default_phantom.truth), truth_to_segment_masses(default_phantom.truth)


@pytest.fixture(scope="module")
def phantom_model(phantom_landmarks):
    return build_model(*phantom_landmarks)


@pytest.mark.evidence("published", source=LERCHL_SOURCE)
def test_interspinales_at_every_level_including_l5_s1():
    rows = load_fascicle_table() + load_fascicle_table(ADDED_FASCICLE_TABLE_PATH)
    inter = [r for r in rows if r.group == "interspinales"]
    joints = sorted(f"{r.insertion.level}_{r.origin.level}" for r in inter)
    assert joints == sorted(SPINE_JOINT_NAMES)  # one per joint, T12/L1 ... L5/S1
    for r in inter:
        assert r.origin.attach == r.insertion.attach == LandmarkName.SPINOUS_PROCESS_TIP.value
        assert r.pcsa_mm2 == ADDED_PCSA_MM2 and "Lerchl" in r.source


@pytest.mark.evidence("published", source=LERCHL_SOURCE + "; " + ANATOMY_SOURCE)
def test_thoracic_multifidus_runs_from_thoracic_spinous_processes_to_mamillary_processes_2_to_4_below():
    rows = [r for r in load_fascicle_table(ADDED_FASCICLE_TABLE_PATH) if r.group == "multifidus"]
    assert {r.insertion.level for r in rows} == {"T11", "T12"}  # attached to the thoracic spine
    for r in rows:
        assert r.insertion.attach == LandmarkName.SPINOUS_PROCESS_TIP.value and r.bodies[-1] == "upper_body"
        assert r.origin.attach == f"superior_articular_{r.side}"  # the mamillary process, same side
        span = LEVEL_ORDER.index(r.origin.level) - LEVEL_ORDER.index(r.insertion.level)
        assert 2 <= span <= 4, r.name
        assert r.pcsa_mm2 == ADDED_PCSA_MM2 and "Lerchl" in r.source
    left = sorted(r.name[:-2] for r in rows if r.side == "left")
    assert left == sorted(r.name[:-2] for r in rows if r.side == "right")  # bilateral pairs


@pytest.mark.evidence("contract")
def test_interspinales_l5_s1_sacral_end_is_the_point_the_l5_s1_ligaments_use(phantom_landmarks):
    """The landmark set has no posterior sacral point; IS_L5_S1 ends on the same constructed S1 spinous point as
    the L5/S1 supraspinous ligament (musclemodel.passive.s1_fallback_points_mm) and says so."""
    lms, _ = phantom_landmarks
    muscles = {m.name: m for m in build_muscles(lms)}
    ssl = next(e for e in build_ligaments(lms) if e.name.startswith("SSL") and e.level == "L5_S1")
    m = muscles["IS_L5_S1"]
    assert m.bodies == ("pelvis", "L5") and "fallback" in m.attachment
    np.testing.assert_allclose(m.points[0].position_mm, ssl.points[0].position_mm, atol=1e-9)
    np.testing.assert_allclose(m.points[-1].position_mm, lms.position_mm("L5", LandmarkName.SPINOUS_PROCESS_TIP))


@pytest.mark.evidence("contract")
def test_a_missing_thoracic_spinous_tip_moves_only_its_fascicles_to_the_extrapolated_tip(phantom_landmarks):
    """T11 in the scan but its spinous tip not found: every fascicle stays; only the six T11 multifidus fascicles
    end elsewhere, on the tip extrapolated from T12's (musclemodel.muscles.extrapolated_spinous_tips_mm)."""
    lms, _ = phantom_landmarks
    full = {m.name: m for m in build_muscles(lms)}
    without = dataclasses.replace(
        lms, points=tuple(p for p in lms.points if not (p.level == "T11" and p.name == LandmarkName.SPINOUS_PROCESS_TIP))
    )
    cut = {m.name: m for m in build_muscles(without)}
    assert set(cut) == set(full)
    moved = {n for n in full if not all(np.array_equal(a.position_mm, b.position_mm)
                                        for a, b in zip(full[n].points, cut[n].points, strict=True))}
    assert moved == {n for n in full if n.startswith("MF_T11_")} and len(moved) == 6
    assert all(EXTRAPOLATED_SPINOUS_NOTE in cut[n].attachment for n in moved)


@pytest.mark.evidence("law")
@pytest.mark.parametrize("trunk_flexion_deg", [0.0, 40.0])
def test_added_fascicles_extend_every_joint_they_cross(phantom_model, trunk_flexion_deg):
    """Fascicles between posterior elements lie behind the joint centres, so tension extends each joint they
    cross (negative flexion arm), in standing and in 40 deg trunk flexion."""
    model = phantom_model
    p = pose(model.chain, model.neutral, LoadCase("case", trunk_flexion_deg=trunk_flexion_deg))
    arms = moment_arm_matrix_m(model.chain, p.q, model.muscle_paths, axes=("flexion",))
    added = {r.name for r in load_fascicle_table(ADDED_FASCICLE_TABLE_PATH)}
    idx = [i for i, m in enumerate(model.muscles) if m.name in added]
    assert len(idx) == len(added)  # all placed on the phantom
    crossed = 0
    for j in SPINE_JOINT_NAMES:
        a = arms.row(f"{j}/flexion")[idx]
        on = np.abs(a) > NOT_CROSSING_M
        crossed += int(on.sum())
        assert np.all(a[on] < 0.0), (j, [model.muscles[i].name for i, v in zip(idx, a, strict=True) if v > 0])
    assert crossed >= len(added)
