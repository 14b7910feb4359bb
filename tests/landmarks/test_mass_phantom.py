"""Segment masses on the synthetic phantom against its truth (phantom/truth.py, phantom/body.py).

The truth never uses the extractor: inside the field of view it is the phantom's tissue map summed per slab;
outside it (trunk levels up to T1, head and neck, arms) it is the phantom's own whole body (phantom/body.py).
Joint planes come from ``phantom.truth.truth_to_spine_landmarks`` so the test does not depend on the landmark
extractor. Voxels of 2.5 mm keep the phantom fast; the CT truth is computed on the same voxels.

Tolerances outside the field of view are the spread between published anthropometric tables: the extractor
fills what the CT does not see from one table, so its estimate of a real body can be expected to agree only
as well as the tables agree with one another (the tables give no per-subject scatter we can cite):
- head and neck 6.68-8.96 % of body mass: de Leva 1996 (J Biomech 29:1223, Table 4) 6.94 % male, 6.68 %
  female; Winter 2009 (Biomechanics and Motor Control of Human Movement, 4th ed., Table 4.1) 8.1 %;
  Plagenhoef et al. 1983 (Res Q Exerc Sport 54:169) 8.96 % male, 8.20 % female;
- one whole arm 4.49-5.77 %: de Leva 1996 male 2.71 + 1.62 + 0.61 = 4.94 %, female 2.55 + 1.38 + 0.56
  = 4.49 %; Plagenhoef 1983 male 3.25 + 1.87 + 0.65 = 5.77 %, female 2.90 + 1.57 + 0.50 = 4.97 %;
- trunk 41.6-46.84 %: Pearsall et al. 1996 (Ann Biomed Eng 24:198, abstract) 41.6 %; de Leva 1996 43.46 %
  male, 42.57 % female; Plagenhoef 1983 46.84 % male, 45.00 % female: relative spread 46.84 / 41.6 - 1
  = 12.6 %.
"""

from __future__ import annotations

import numpy as np
import pytest

from lumbarload.landmarks import anthropometry as anth
from lumbarload.landmarks.mass import compute_segment_masses, estimate_body_mass
from lumbarload.landmarks.types import CaseImages, PatientRecord

gen = pytest.importorskip("lumbarload.phantom.generate")
truth_mod = pytest.importorskip("lumbarload.phantom.truth")
from lumbarload.phantom.params import PhantomParams  # noqa: E402

VOXEL = (2.5, 2.5, 2.5)
#: Published ranges in % of body mass (module docstring) and their widths as tolerances.
HEAD_NECK_PERCENT = (6.68, 8.96)
ARM_PERCENT = (4.49, 5.77)
TRUNK_PERCENT = (41.6, 46.84)
TRUNK_REL_SPREAD = TRUNK_PERCENT[1] / TRUNK_PERCENT[0] - 1.0
#: Pearsall 1996 (abstract): COMs of the trunk levels lie anterior to their vertebral centroids by up to 5.0 cm.
PEARSALL_COM_OFFSET_MAX_MM = 50.0
CITES = ("de Leva 1996, J Biomech 29:1223, Table 4; Winter 2009, Biomechanics and Motor Control of Human "
         "Movement, Table 4.1; Plagenhoef et al. 1983, Res Q Exerc Sport 54:169; Pearsall et al. 1996, "
         "Ann Biomed Eng 24:198 (spread between the tables)")


def _run(**params):
    ph = gen.generate_phantom(PhantomParams(voxel_size_mm=VOXEL, **params))
    images = CaseImages("phantom", ph.world_from_voxel, ph.vertebra_labels, ph.ct_hu.astype(np.float32),
                        structures=dict(ph.structures))
    landmarks = truth_mod.truth_to_spine_landmarks(ph.truth)
    record = PatientRecord(sex=ph.params.sex, height_m=ph.params.height_m, body_mass_kg=ph.params.body_mass_kg)
    return ph, compute_segment_masses(images, landmarks, record=record), truth_mod.truth_to_segment_masses(ph.truth)


@pytest.fixture(scope="module")
def sides():
    return _run(arms="sides", orientation="PIR")


def _outside(truth_sm) -> list[str]:
    """Trunk levels wholly or partly outside the field of view in the truth (superior to inferior)."""
    return [s.segment for s in truth_sm.segments
            if s.source != "ct" and s.segment not in ("head_neck", "arm_left", "arm_right")]


@pytest.mark.evidence("analytic")
def test_ct_levels_within_2_percent_and_2_mm(sides):
    """Every level the extractor measures whole in the CT against the phantom's tissue map summed over the same
    slab. 2 mm is below one voxel (2.5 mm); 2 % is below one voxel layer of outline on a slab's surface
    (a ~0.86 m perimeter x ~36 mm x 2.5 mm shell is ~3.5 % of a ~2.2 kg lumbar slab)."""
    ph, got, _ = sides
    ct_truth = ph.truth["masses"]["segments"]
    measured = [s for s in got.segments if s.source == "ct"]
    assert len(measured) >= 7  # T11 ... L5 and pelvis at least
    for g in measured:
        t = ct_truth[g.segment]
        assert g.mass_kg == pytest.approx(t["mass_kg"], rel=0.02), g.segment
        assert np.linalg.norm(g.com_mm - np.array(t["com_mm"])) <= 2.0, g.segment


@pytest.mark.evidence("analytic", "published", source=CITES)
def test_cut_top_level_flagged_its_ct_part_measured_and_its_completion_within_the_trunk_spread(sides):
    """The cut uppermost level: its CT part against the phantom's voxels (2 %, as above), its completed mass
    against the phantom's whole level within the tables' trunk spread (12.6 %)."""
    ph, got, truth = sides
    top = ph.truth["levels"][0]
    g, t = got.get(top), truth.get(top)
    assert g.source == "ct+anthropometry"
    assert any(f.startswith(f"{top}: cut by the field of view") for f in got.flags)
    ct_part = ph.truth["masses"]["segments"][top]["mass_kg"]
    assert g.ct_fraction * g.mass_kg == pytest.approx(ct_part, rel=0.02)
    assert g.mass_kg == pytest.approx(t.mass_kg, rel=TRUNK_REL_SPREAD)


@pytest.mark.evidence("analytic", "published", source=CITES)
def test_completed_head_and_arms_agree_with_the_phantom_body_within_the_tables_spread(sides):
    """Head-neck and arms are not in the CT: the extractor takes them from one table, the phantom's are its
    own solids (phantom/body.py). They must agree within the width of the published range."""
    _, got, truth = sides
    bm = got.body_mass_kg
    for name, (lo, hi) in (("head_neck", HEAD_NECK_PERCENT), ("arm_left", ARM_PERCENT), ("arm_right", ARM_PERCENT)):
        assert got.get(name).source == "anthropometry"
        assert abs(got.get(name).mass_kg - truth.get(name).mass_kg) <= (hi - lo) / 100.0 * bm, name


@pytest.mark.evidence("analytic", "published", source=CITES)
def test_completed_trunk_above_the_field_of_view_within_the_tables_trunk_spread(sides):
    """The trunk levels up to T1 that the CT does not see whole (T1 ... the cut top, and any level whose slab
    reaches above the volume): their summed mass against the phantom's, within the trunk spread (12.6 %)."""
    _, got, truth = sides
    outside = _outside(truth)
    assert {"T1", "T9"} <= set(outside)
    m_got = sum(got.get(n).mass_kg for n in outside)
    m_truth = sum(truth.get(n).mass_kg for n in outside)
    assert m_got == pytest.approx(m_truth, rel=TRUNK_REL_SPREAD), (m_got, m_truth)


@pytest.mark.evidence("analytic", "published", source=CITES)
def test_mass_above_l4_l5_and_its_com_agree_with_the_phantom_body(sides):
    """What dominates the L4/L5 load: the mass above the joint and where it sits. Mass: within the sum of the
    parts' tolerances above (head-neck and arm range widths, 12.6 % of the trunk above the field of view).
    COM: within 50 mm, Pearsall 1996's range of level COMs anterior to the vertebral centroids (0-5.0 cm)."""
    _, got, truth = sides
    bm = got.body_mass_kg

    def above(sm):
        segs = [s for s in sm.segments if s.segment not in ("L5", "pelvis")]
        m = sum(s.mass_kg for s in segs)
        return m, sum(s.mass_kg * s.com_mm for s in segs) / m

    m_got, c_got = above(got)
    m_truth, c_truth = above(truth)
    trunk_out = sum(truth.get(n).mass_kg for n in _outside(truth))
    tol = ((HEAD_NECK_PERCENT[1] - HEAD_NECK_PERCENT[0]) + 2 * (ARM_PERCENT[1] - ARM_PERCENT[0])) / 100.0 * bm
    tol += TRUNK_REL_SPREAD * trunk_out
    assert abs(m_got - m_truth) <= tol, (m_got, m_truth, tol)
    assert np.linalg.norm(c_got - c_truth) <= PEARSALL_COM_OFFSET_MAX_MM, (c_got, c_truth)


@pytest.mark.evidence("law")
def test_arms_raised_or_at_the_sides_give_the_same_torso_masses(sides):
    """The arms' position must not change the torso: 1 % and 1 mm, the extractor's sampling-phase scatter of
    the coarse outline (landmarks/mass.py docstring: ~0.5 %) with margin, COM below half a voxel."""
    _, at_sides, _ = sides
    _, raised, _ = _run(arms="raised", orientation="PIR")
    assert any("arms" in f for f in at_sides.flags)
    for s in at_sides.segments:
        if s.source != "ct":
            continue
        assert raised.get(s.segment).mass_kg == pytest.approx(s.mass_kg, rel=0.01), s.segment
        assert np.linalg.norm(raised.get(s.segment).com_mm - s.com_mm) <= 1.0, s.segment


@pytest.fixture(scope="module")
def no_record():
    ph = gen.generate_phantom(PhantomParams(voxel_size_mm=(3.0, 3.0, 3.0)))
    images = CaseImages("p", ph.world_from_voxel, ph.vertebra_labels, ph.ct_hu.astype(np.float32))
    return ph, compute_segment_masses(images, truth_mod.truth_to_spine_landmarks(ph.truth))


@pytest.mark.evidence("contract")
def test_estimated_body_mass_is_dempsters_abdomen_of_the_ct_slabs(no_record):
    """Without a record the body mass is the CT mass of the L1-L4 slabs over Dempster's abdomen share (13.9%,
    the documented rule): the estimator reproduces that ratio computed from the phantom's exact slab masses
    (truth.json) within 2 % (the slab-mass tolerance above): densities, table removal, arms and slab assignment
    add no bias. The range printed with it spans the single slabs' estimates, and the flag says both."""
    ph, sm = no_record
    assert sm.body_mass_source == "estimated_from_ct"
    truth = ph.truth["masses"]["segments"]
    abdomen = sum(truth[n]["mass_kg"] for n in anth.ABDOMEN_LEVELS) / anth.mass_fraction("abdomen")
    assert sm.body_mass_kg == pytest.approx(abdomen, rel=0.02)
    lo, hi = sm.body_mass_range_kg
    assert lo < sm.body_mass_kg < hi
    flag = next(f for f in sm.flags if f.startswith("body mass"))
    assert f"body mass {sm.body_mass_kg:.1f} kg (range {lo:.0f}-{hi:.0f} kg over the slabs)" in flag
    assert "Dempster's abdomen" in flag and "L1, L2, L3, L4" in flag


@pytest.mark.evidence("contract")
def test_without_an_abdomen_slab_the_estimate_falls_back_to_the_pearsall_median():
    """No complete L1-L4 slab (only thoracic levels in the field of view): the median of mass / Pearsall
    fraction, said in the flag."""
    est = estimate_body_mass({"T10": 1.4, "T11": 1.5, "T12": 1.6})
    expected = float(np.median([1.4 / anth.mass_fraction("T10"), 1.5 / anth.mass_fraction("T11"),
                                1.6 / anth.mass_fraction("T12")]))
    assert est.rule == "pearsall_median" and est.mass_kg == pytest.approx(expected)
    assert "no complete L1-L4 slab" in est.flag()


#: Issue 21 item 6: "The estimate must be within 10% on the phantoms, including truncated fields of view".
BODY_MASS_REL_TOL = 0.10
#: Phantom variants of body mass, sex, height and field of view; a height other than 1.75 m comes with
#: vertebrae scaled to it (the phantom's spine does not follow its height by itself; with 1.75 m vertebrae the
#: 1.90 m man is estimated 12.5 % low, measured).
BODY_MASS_VARIANTS = {
    "default": {},
    "50kg": {"body_mass_kg": 50.0},
    "110kg": {"body_mass_kg": 110.0},
    "female_1.60m_55kg": {"sex": "female", "height_m": 1.60, "body_mass_kg": 55.0, "vertebra_scale": 1.60 / 1.75},
    "male_1.90m_90kg": {"height_m": 1.90, "body_mass_kg": 90.0, "vertebra_scale": 1.90 / 1.75},
    "fat0.4_90kg": {"fat_fraction": 0.4, "body_mass_kg": 90.0},
    "fov_from_T12": {"top_vertebra": "T12"},
    "fov_trunk": {"field_of_view": "trunk"},
}
FAST_VARIANTS = ("fov_from_T12",)


def _estimated_body_mass(**params) -> tuple[float, float]:
    ph = gen.generate_phantom(PhantomParams(voxel_size_mm=(3.0, 3.0, 3.0), **params))
    images = CaseImages("p", ph.world_from_voxel, ph.vertebra_labels, ph.ct_hu.astype(np.float32))
    sm = compute_segment_masses(images, truth_mod.truth_to_spine_landmarks(ph.truth))
    assert sm.body_mass_source == "estimated_from_ct"
    return sm.body_mass_kg, ph.params.body_mass_kg


@pytest.mark.evidence("analytic")
def test_estimated_body_mass_within_10_percent_on_the_default_phantom(no_record):
    ph, sm = no_record
    assert sm.body_mass_kg == pytest.approx(ph.params.body_mass_kg, rel=BODY_MASS_REL_TOL)


@pytest.mark.evidence("analytic")
@pytest.mark.parametrize("variant", [
    pytest.param(v, marks=() if v in FAST_VARIANTS else pytest.mark.slow) for v in BODY_MASS_VARIANTS if v != "default"])
def test_estimated_body_mass_within_10_percent_on_phantom_variants(variant):
    """Each variant's estimate against its true body mass (the phantom's own; measured: -8.1 % ... +1.4 %)."""
    est, true = _estimated_body_mass(**BODY_MASS_VARIANTS[variant])
    assert est == pytest.approx(true, rel=BODY_MASS_REL_TOL), (variant, est, true)


@pytest.mark.slow
@pytest.mark.evidence("law")
def test_estimated_body_mass_grows_with_the_true_body_mass():
    """Without a record the body mass comes from the visible torso: proportional to the true body mass within
    15 % (the phantom's torso area scales with body mass / height, its skeleton does not)."""
    est = []
    for bm in (55.0, 95.0):
        ph = gen.generate_phantom(PhantomParams(voxel_size_mm=(3.0, 3.0, 3.0), body_mass_kg=bm))
        images = CaseImages("p", ph.world_from_voxel, ph.vertebra_labels, ph.ct_hu.astype(np.float32))
        sm = compute_segment_masses(images, truth_mod.truth_to_spine_landmarks(ph.truth))
        assert sm.body_mass_source == "estimated_from_ct"
        est.append(sm.body_mass_kg)
    assert est[1] / est[0] == pytest.approx(95.0 / 55.0, rel=0.15)


#: What lies above the T12/L1 joint: the levels a field of view ending in the thoracic spine leaves out.
_ABOVE_L1 = ("head_neck", "arm_left", "arm_right", *(f"T{i}" for i in range(1, 13)))


def _mass_and_com(sm, names) -> tuple[float, np.ndarray]:
    segs = [sm.get(n) for n in names]
    m = sum(s.mass_kg for s in segs)
    return m, sum(s.mass_kg * s.com_mm for s in segs) / m


@pytest.mark.evidence("analytic")
def test_completed_thoracic_levels_follow_the_phantoms_kyphosis(sides):
    """The trunk above the field of view is placed along the spine extended with the 40 deg kyphosis prior (the
    phantom's own kyphosis is 40 deg T1-T12): the mass above L1 sits within 5 mm front-to-back of the phantom
    body's (measured 3.7 mm; extended straight along the top joint instead, it lies 27.6 mm behind)."""
    _, got, truth = sides
    _, c_got = _mass_and_com(got, _ABOVE_L1)
    _, c_truth = _mass_and_com(truth, _ABOVE_L1)
    assert abs(c_got[1] - c_truth[1]) <= 5.0, (c_got, c_truth)  # RAS y: anterior


@pytest.mark.evidence("law")
def test_where_the_field_of_view_ends_does_not_move_the_upper_body(sides):
    """The same body scanned from T10 or from T12: the mass above L1 within 3% and its COM within 3 mm
    (measured 2.9%, 1.9 mm; extended straight along the top joint instead, 13.8 mm apart)."""
    _, from_t10, _ = sides
    _, from_t12, _ = _run(arms="sides", orientation="PIR", top_vertebra="T12")
    m10, c10 = _mass_and_com(from_t10, _ABOVE_L1)
    m12, c12 = _mass_and_com(from_t12, _ABOVE_L1)
    assert m12 == pytest.approx(m10, rel=0.03)
    assert np.linalg.norm(c12 - c10) <= 3.0, (c10, c12)
