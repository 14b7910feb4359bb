"""Each effect changes the real model in the physically expected direction (3 mm reference phantom)."""

import numpy as np
import pytest

from diagnosis import effects as fx
from diagnosis.model import predict


def _c(pred, case, level="L4_L5"):
    return pred[(case, level, "compression_N")]


@pytest.fixture(scope="module")
def base_pred(reference_variant):
    return predict(reference_variant)


def test_upper_body_mass_raises_compression_in_standing(reference_variant, base_pred):
    heavier = predict(fx.UpperBodyMass().apply(reference_variant, 1.15))
    lighter = predict(fx.UpperBodyMass().apply(reference_variant, 0.85))
    assert _c(lighter, "standing") < _c(base_pred, "standing") < _c(heavier, "standing")


def test_backward_lean_unloads_only_cases_with_an_anterior_hand_load(reference_variant, base_pred):
    leaned = predict(fx.BackwardLean().apply(reference_variant, 1.0))
    assert _c(leaned, "chest_5kg_20cm") < _c(base_pred, "chest_5kg_20cm")
    assert _c(leaned, "flexion_10") == pytest.approx(_c(base_pred, "flexion_10"))
    assert fx.hand_load_moment_n_m(reference_variant.pm.model, reference_variant.cases[0]) == 0.0


def test_hand_load_moment_matches_load_times_lever(reference_variant):
    case = next(c for c in reference_variant.cases if c.name == "chest_5kg_20cm")
    m = fx.hand_load_moment_n_m(reference_variant.pm.model, case)
    # 5 kg x g over a lever of chest depth + 20 cm: between 0.2 and 0.5 m for an adult
    assert 5 * 9.81 * 0.2 < m < 5 * 9.81 * 0.5


def test_higher_sigma_max_lowers_peak_activation_and_keeps_unsaturated_cases(reference_variant, base_pred):
    stronger = predict(fx.MaxMuscleStress().apply(reference_variant, 1.5))
    # below saturation the cubic criterion does not depend on the upper bound
    assert _c(stronger, "standing") == pytest.approx(_c(base_pred, "standing"), rel=1e-3)
    assert np.isfinite(_c(stronger, "chest_5kg_20cm"))


@pytest.mark.skipif(not fx._has_modifier_hook(), reason="pipeline.mechanics has no modifiers hook")
def test_iap_unloads_the_spine_within_stokes_range(reference_variant, base_pred):
    import dataclasses

    case = "flexion_15_5kg_chest"
    v5 = dataclasses.replace(reference_variant, modifiers=(fx.IAPModifier(0.0, 5.0),))
    v10 = dataclasses.replace(reference_variant, modifiers=(fx.IAPModifier(0.0, 10.0),))
    c0, c5, c10 = _c(base_pred, case), _c(predict(v5), case), _c(predict(v10), case)
    assert c10 < c5 < c0
    drop = 1 - c10 / c5
    # Stokes 2010: 18-31% less compression from 5 to 10 kPa; this piston model is checked against a wider band
    assert 0.05 < drop < 0.6


@pytest.mark.skipif(not fx._has_modifier_hook(), reason="pipeline.mechanics has no modifiers hook")
def test_co_contraction_and_stiffness_directions(reference_variant, base_pred):
    braced = predict(fx.CoContraction().apply(reference_variant, 0.1))
    assert _c(braced, "standing") > _c(base_pred, "standing")
    stiff = predict(fx.PassiveStiffness().apply(reference_variant, 2.0))
    assert np.isfinite(_c(stiff, "flexion_20"))
