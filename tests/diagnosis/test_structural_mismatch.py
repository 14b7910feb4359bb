"""Structural mismatch against an effect: a greedy combination explains most of the gap when its held-out predictions
remove most of the baseline's excess chi2 (``attribution.MIN_EXPLAINED_SHARE``); below that it is attributed as a
part of the gap only when its first effect passes the rule on evidence divided by the dispersion of what it leaves
and takes at least ``attribution.MIN_PART_GAP_SHRINK`` of the gap (``attribution.attributed_as_part``); otherwise the report answers "structural mismatch" and lists the effects as
candidates, not as the attribution."""

import dataclasses
import json

import numpy as np
import pytest

from lumbarload.diagnosis.attribution import (
    MIN_EXPLAINED_SHARE,
    MIN_PART_GAP_SHRINK,
    GapShare,
    baseline_adequacy,
    fit_adequacy,
    greedy_combination,
    judge_combination,
    rank_effects,
)
from lumbarload.diagnosis.diagnose import Diagnosis, format_report, write_report
from lumbarload.diagnosis.localise import localise
from tests.diagnosis.test_attribution import _obs, _surface

FEATURE = np.linspace(0, 1, 8)
SD = 0.01
BASE = 1.0 + 0.3 * FEATURE
#: Effect b's change per unit magnitude: the last three cases, rising.
BUMP = 0.6 * np.where(FEATURE > 0.6, FEATURE - 0.6, 0.0)
#: A structural difference no effect of the library has: alternate cases off by +-4 sd.
ALTERNATING = 4 * SD * (-1.0) ** np.arange(8)


def _library():
    """``a`` changes the predictions in proportion to the feature, ``b`` by ``BUMP``."""
    return {"a": _surface("a", np.linspace(0, 1, 5), lambda t: BASE + 0.15 * FEATURE * t),
            "b": _surface("b", np.linspace(0, 1, 5), lambda t: BASE + BUMP * t)}


def _diagnosis(meas):
    """What ``diagnose`` assembles, on the analytic library."""
    obs = _obs(meas, SD)
    lib = _library()
    ranking = rank_effects(lib, obs, BASE, n_bootstrap=5)
    steps = greedy_combination(lib, obs, BASE, ranking, n_bootstrap=5)
    adequacy = tuple(fit_adequacy(s, obs, BASE) for s in steps)
    explained = judge_combination(steps[-1], adequacy[-1]) if steps else None
    rel = 100 * (BASE - obs.value) / obs.value
    return Diagnosis(localise(obs, BASE, {}), tuple(ranking), tuple(steps) if explained is None or explained.passes else (),
                     (), float(np.sqrt(np.mean(rel**2))), float(np.max(np.abs(rel))),
                     effects=tuple(s.effect for s in lib.values()), baseline_adequacy=baseline_adequacy(obs, BASE),
                     step_adequacy=adequacy, candidates=tuple(steps), explained=explained)


@pytest.mark.evidence("hand")
def test_the_explained_share_is_the_removed_part_of_the_excess_chi2():
    g = GapShare(chi2_baseline=281.0, chi2_combination=131.0, n=81)
    assert g.share == pytest.approx(150.0 / 200.0) and g.passes
    assert not GapShare(281.0, 191.0, 81).passes  # 45% of the excess
    assert GapShare(70.0, 60.0, 81).share == 1.0  # no excess: nothing is left to explain


@pytest.mark.evidence("analytic", "contract")
def test_a_pure_structural_difference_is_a_structural_mismatch_with_the_effect_as_candidate(tmp_path):
    """Data with the alternating structural difference and a smaller part along effect ``a``: a passes the
    attribution rule but removes less than half of the excess chi2, so it is a candidate and the answer is a
    structural mismatch."""
    rng = np.random.default_rng(7)
    meas = BASE + ALTERNATING + 0.15 * FEATURE * 0.5 + SD * rng.standard_normal(8)
    d = _diagnosis(meas)
    assert [s.names for s in d.candidates] == [("a",)] and d.candidates[0].attributed  # the rule alone would name a
    assert d.explained.share < MIN_EXPLAINED_SHARE
    assert d.rejected and d.attributed == () and d.combination == () and d.structural_mismatch
    assert d.verdict == "structural mismatch"
    _where, which, how_far = d.answer
    assert which.startswith("It is a structural mismatch: the model differs from these data in a way no effect")
    assert "candidates, not attributed: a = " in which
    assert how_far.startswith(f"Nothing is attributed, so the gap stays at {d.baseline_gap_pct:.0f}%")
    text = format_report(d)
    assert "**Verdict: structural mismatch** (attributed: none; candidates, not attributed: a)" in text
    write_report(d, tmp_path, figures=False)
    doc = json.loads((tmp_path / "gap_report.json").read_text())
    assert doc["attributed"] == [] and doc["candidate_effects"] == ["a"] and doc["structural_mismatch"] is True
    assert doc["explained_share"]["passes"] is False and doc["explained_share"]["share"] == pytest.approx(d.explained.share)
    assert doc["adequacy"]["verdict"] == "structural mismatch" and doc["answer"][1] == which


@pytest.mark.evidence("analytic", "contract")
def test_a_true_effect_is_attributed_and_explains_the_gap():
    rng = np.random.default_rng(8)
    d = _diagnosis(BASE + BUMP * 0.7 + SD * rng.standard_normal(8))
    assert d.attributed == ("b",) and d.explained.passes and not d.rejected and not d.structural_mismatch
    assert d.combination[-1].magnitude[0] == pytest.approx(0.7, abs=0.1)
    assert d.verdict == "explains the gap" and d.answer[1].startswith("It is attributed to b = ")


@pytest.mark.evidence("analytic")
def test_a_true_effect_beside_a_smaller_structural_difference_explains_most_of_the_gap():
    """Effect b with the alternating difference at a third of its size: b is attributed (it removes most of the
    excess), and the structural rest makes the verdict 'explains most of the gap'."""
    rng = np.random.default_rng(9)
    d = _diagnosis(BASE + BUMP * 0.9 + ALTERNATING / 3 + SD * rng.standard_normal(8))
    assert d.attributed == ("b",) and d.explained.share >= MIN_EXPLAINED_SHARE
    assert d.verdict == "explains most of the gap" and d.structural_mismatch
    assert "explains most of the gap" in d.verdict_sentence


def _wide(n: int = 40):
    """A 40-case library: ``b`` rises with the square of the feature; observations at sd ``SD``."""
    import pandas as pd

    from lumbarload.diagnosis.attribution import ResponseSurface
    from lumbarload.diagnosis.effects import Effect
    from lumbarload.diagnosis.model import Observations

    cases = tuple(f"w{i}" for i in range(n))
    f = np.linspace(0, 1, n)
    base = 1.0 + 0.3 * f
    grid = np.linspace(0, 1, 5)
    e = Effect(name="b", parameter="x", neutral=0.0, literature_range=(0.0, 1.0), grid=tuple(grid))
    surf = ResponseSurface(e, grid, tuple({(c, "L4_L5", "compression_N"): float(base[i] + 0.2 * f[i] ** 2 * g)
                                           for i, c in enumerate(cases)} for g in grid))

    def obs(values, sd=None):
        keys = tuple((c, "L4_L5", "compression_N") for c in cases)
        return Observations(pd.DataFrame({"quantity": ["ratio_to_standing"] * n}), np.asarray(values, float),
                            np.full(n, SD) if sd is None else np.asarray(sd, float), keys, np.zeros(n, bool), cases,
                            ("s",) * n)

    return f, base, {"b": surf}, obs


def _wide_diagnosis(values, sd=None):
    from lumbarload.diagnosis.attribution import attributed_as_part

    _, base, lib, obs_of = _wide()
    obs = obs_of(values, sd)
    ranking = rank_effects(lib, obs, base, n_bootstrap=5)
    steps = greedy_combination(lib, obs, base, ranking, n_bootstrap=5)
    adequacy = tuple(fit_adequacy(s, obs, base) for s in steps)
    explained = judge_combination(steps[-1], adequacy[-1]) if steps else None
    keep = steps and (explained.passes or attributed_as_part(steps[0]))
    rel = 100 * (base - obs.value) / obs.value
    return Diagnosis(localise(obs, base, {}), tuple(ranking), tuple(steps) if keep else (), (),
                     float(np.sqrt(np.mean(rel**2))), float(np.max(np.abs(rel))), effects=(lib["b"].effect,),
                     baseline_adequacy=baseline_adequacy(obs, base), step_adequacy=adequacy, candidates=tuple(steps),
                     explained=explained)


@pytest.mark.evidence("analytic", "contract")
def test_a_true_effect_behind_a_larger_structural_difference_is_attributed_as_a_part():
    """b at 0.8 (change 0.16 f^2 over 40 cases, sd ``SD``) beside a structural difference on the ten precise rows
    (sd SD / 4, alternately +-7 SD: sum z^2 about 7800): b removes less than half of the excess chi2 but more than
    ``MIN_PART_GAP_SHRINK`` of the noise-removed held-out gap, and divided by the dispersion of what it leaves its
    drops and signal still pass the rule: attributed as a part, the rest a structural mismatch, magnitude recovered
    within 0.1 (the structure pulls it by about 0.08)."""
    f, base, _, _ = _wide()
    n = len(f)
    precise = np.arange(n) % 4 == 1
    sd = np.where(precise, SD / 4, SD)
    structure = np.where(precise, 7 * SD * (-1.0) ** (np.arange(n) // 4), 0.0)
    rng = np.random.default_rng(11)
    d = _wide_diagnosis(base + 0.16 * f**2 + structure + sd * rng.standard_normal(n), sd)
    assert d.explained.share < MIN_EXPLAINED_SHARE and d.attributed == ("b",) and d.part_only
    assert d.combination[0].gap_shrink >= MIN_PART_GAP_SHRINK
    assert d.combination[-1].magnitude[0] == pytest.approx(0.8, abs=0.1)
    assert d.structural_mismatch and d.verdict == "explains part of the gap" and not d.rejected
    assert "explains part of the gap" in d.verdict_sentence and "structural mismatch" in d.verdict_sentence
    assert d.answer[1].startswith("It is attributed in part to b = ") and "beside a structural mismatch" in d.answer[1]
    assert "attributed as a part of the gap" in format_report(d)


@pytest.mark.evidence("analytic")
def test_a_part_that_takes_little_of_the_gap_is_a_candidate_not_an_attribution():
    """b at 0.8 beside alternating +-8 sd on every row (equal precision): b passes the part rule's chi2 tests (it
    removes about 40% of the excess chi2) but takes less than ``MIN_PART_GAP_SHRINK`` of the noise-removed held-out
    gap (about 0.15), as an effect unrelated to a mismatch can by projection: not named, listed as a candidate
    beside the structural mismatch."""
    from lumbarload.diagnosis.attribution import residual_scale_factor

    f, base, _, _ = _wide()
    rng = np.random.default_rng(11)
    alternating = 8 * SD * (-1.0) ** np.arange(len(f))
    d = _wide_diagnosis(base + 0.16 * f**2 + alternating + SD * rng.standard_normal(len(f)))
    first = d.candidates[0]
    assert first.names == ("b",) and first.passes_rule(residual_scale_factor(first))
    assert first.gap_shrink < MIN_PART_GAP_SHRINK and d.explained.share < MIN_EXPLAINED_SHARE
    assert d.attributed == () and d.rejected and d.structural_mismatch and d.verdict == "structural mismatch"


@pytest.mark.evidence("analytic")
def test_the_structural_difference_alone_is_not_attributed_as_a_part():
    """The same alternating difference with no effect: b is not attributed, not even as a part."""
    f, base, _, _ = _wide()
    rng = np.random.default_rng(12)
    d = _wide_diagnosis(base + 8 * SD * (-1.0) ** np.arange(len(f)) + SD * rng.standard_normal(len(f)))
    assert d.attributed == () and d.structural_mismatch and d.verdict in ("structural mismatch", "the gap is unexplained")


def _evidence(fit, names, held_out_drop):
    """``fit`` as a discrepancy refit of ``names`` with a chosen held-out chi2 drop (in-sample drop and signal
    large, a residual dispersion of 1)."""
    return dataclasses.replace(fit, names=names, magnitude=(0.5,) * len(names), magnitude_ci=((0.4, 0.6),) * len(names),
                               identifiable=(True,) * len(names), credible=(True,) * len(names),
                               chi2_baseline=500.0, chi2_fit=1.0, heldout_chi2_before=500.0,
                               heldout_chi2_after=500.0 - held_out_drop, signal_chi2=400.0)


@pytest.mark.evidence("contract")
def test_a_rejection_names_the_reason_of_its_first_step_not_of_a_later_one():
    """Two greedy steps: the first holds beside the model discrepancy but explains less than most of the gap, the
    second does not hold. The rejection's reason is the first step's share; the discrepancy sentence about the
    second stands in the combination section only. With the first step held back, it is the reason."""
    rng = np.random.default_rng(7)
    d = _diagnosis(BASE + ALTERNATING + 0.15 * FEATURE * 0.5 + SD * rng.standard_normal(8))
    a = d.candidates[0]
    ab = _evidence(a, ("a", "b"), 0.0)
    later = dataclasses.replace(d, candidates=(a, ab), step_adequacy=(*d.step_adequacy, d.step_adequacy[0]),
                                discrepancy_checks=(_evidence(a, ("a",), 400.0), ab), discrepancy_sd=1 / 12)
    assert later.rejected and not later.held_back
    assert later.discrepancy_sentence().startswith("b is not attributed: its evidence does not hold")
    assert later.explained.describe() in later.verdict_sentence
    assert "does not hold" not in later.verdict_sentence and "does not hold" not in later.answer[1]
    assert format_report(later).count(later.discrepancy_sentence()) == 1

    first = dataclasses.replace(d, discrepancy_checks=(_evidence(a, ("a",), 0.0),), discrepancy_sd=1 / 12)
    assert first.rejected and first.held_back
    assert first.discrepancy_sentence().startswith("a is not attributed: its evidence does not hold")
    assert first.discrepancy_sentence() in first.verdict_sentence
    assert "its evidence does not hold beside the model's own structural uncertainty" in first.answer[1]
    assert format_report(first).count(first.discrepancy_sentence()) == 1
