"""Thoracic spinous tips above the field of view (musclemodel.muscles.extrapolated_spinous_tips_mm).

A scan ending at T12 shows no T11 spinous process, where Lerchl 2022's thoracic multifidus fascicles end. The tip
is the tip below moved by one level pitch (a joint-centre-to-joint-centre vector), so those fascicles stay in the
model: with them the field-of-view-at-T12 entry of the realism matrix is 6.8% from the clean phantom (8.5% on the
real bone shapes); without them it is 11%.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lumbarload.landmarks.names import LandmarkName
from lumbarload.musclemodel.muscles import (
    EXTRAPOLATED_SPINOUS_NOTE,
    build_muscles,
    extrapolated_spinous_tips_mm,
)

TIP = LandmarkName.SPINOUS_PROCESS_TIP
#: The thoracic multifidus fascicles of added_fascicles.csv that end on T11's spinous process.
T11_FASCICLES = {f"MF_T11_L{k}_{s}" for k in (1, 2, 3) for s in ("r", "l")}


@pytest.fixture(scope="module")
def truth_landmarks():
    from lumbarload.phantom import default_params, generate_phantom
    from lumbarload.phantom.truth import truth_to_spine_landmarks

    return truth_to_spine_landmarks(generate_phantom(default_params().replace(voxel_size_mm=(3.0,) * 3)).truth)


def _without_tips(landmarks, levels):
    return dataclasses.replace(landmarks, points=tuple(
        p for p in landmarks.points if not (p.name == TIP and p.level in levels)))


def _scan_ending_at_t12(landmarks):
    """The landmarks as a scan ending at T12 gives them: no T11 or T10 tips, no joints above T12/L1."""
    cut = _without_tips(landmarks, ("T11", "T10"))
    return dataclasses.replace(cut, joints=tuple(j for j in cut.joints if j.upper not in ("T10", "T11")))


@pytest.mark.evidence("analytic")
def test_missing_tips_are_the_tip_below_moved_by_one_level_pitch(truth_landmarks):
    """A scan ending at T12: T11's tip = T12's + L1's pitch (T12/L1 minus L1/L2 joint centre), T10's = T11's + the
    same; tips the scan shows are not replaced. Against the phantom's own T11 and T10 tips (its 40 deg kyphosis
    turns the pitch, its T12 spinous process is shorter) within a tenth of the pitch per level extrapolated
    (3.4 and 6.8 mm; measured 1.7 and 5.0 mm)."""
    got = extrapolated_spinous_tips_mm(_scan_ending_at_t12(truth_landmarks))
    assert set(got) == {"T11", "T10"}
    pitch = truth_landmarks.joint("T12_L1").frame.origin_mm - truth_landmarks.joint("L1_L2").frame.origin_mm
    np.testing.assert_allclose(got["T11"], truth_landmarks.position_mm("T12", TIP) + pitch, atol=1e-9)
    np.testing.assert_allclose(got["T10"], got["T11"] + pitch, atol=1e-9)
    for lv, n_levels in (("T11", 1), ("T10", 2)):
        err = np.linalg.norm(got[lv] - truth_landmarks.position_mm(lv, TIP))
        assert err <= 0.1 * n_levels * np.linalg.norm(pitch), (lv, err)
    assert extrapolated_spinous_tips_mm(truth_landmarks) == {}


@pytest.mark.evidence("contract")
def test_thoracic_multifidus_stays_in_the_model_when_the_scan_ends_at_t12(truth_landmarks):
    """Without T11's tip the six T11 multifidus fascicles are kept, their T11 end on the extrapolated tip and said
    so in ``attachment``; with the tip no fascicle says it."""
    full = {m.name: m for m in build_muscles(truth_landmarks)}
    cut = {m.name: m for m in build_muscles(_scan_ending_at_t12(truth_landmarks))}
    assert T11_FASCICLES <= set(full) and set(cut) == set(full)
    assert {n for n, m in cut.items() if EXTRAPOLATED_SPINOUS_NOTE in m.attachment} == T11_FASCICLES
    assert not any(EXTRAPOLATED_SPINOUS_NOTE in m.attachment for m in full.values())
    extrapolated_t11 = extrapolated_spinous_tips_mm(_scan_ending_at_t12(truth_landmarks))["T11"]
    for name in T11_FASCICLES:
        np.testing.assert_allclose(cut[name].points[-1].position_mm, extrapolated_t11, atol=1e-9)
