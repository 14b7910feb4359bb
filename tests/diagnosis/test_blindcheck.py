"""Small fixed-seed blind check with the benchmark's scoring; the truth is sealed before the diagnosis."""

import json

import numpy as np

from diagnosis.blindcheck import run_blindcheck, summarise


def test_small_blindcheck_runs_and_scores(blind_dir):
    out = blind_dir / "run"
    s = run_blindcheck(6, 11, out, n_subjects=1, n_anatomy=1, n_bootstrap=5)
    for key in ("top1_accuracy", "top2_accuracy", "magnitude_error_median", "gap_shrink_median", "false_positive_rate",
                "per_effect", "detectability_thresholds"):
        assert key in s
    sealed = sorted((out / "sealed").glob("case_*.json"))
    assert len(sealed) == 6
    assert all("effects" in json.loads(p.read_text()) for p in sealed)
    assert (out / "confusion.csv").exists() and (out / "summary.json").exists()
    thr = s["detectability_thresholds"]
    assert all(v > 0 for v in thr.values())  # no effect is detectable at an infinitesimal magnitude
    assert s["n_anatomy_pool"] == 1
    rows = (out / "cases.csv").read_text().splitlines()
    assert len(rows) == 7  # header + one row per blind case, whether diagnosable or not


def test_summary_scoring_counts():
    rows = [
        {"true_effects": "a", "above_threshold": True, "top1": True, "top2": True, "magnitude_error": 0.1, "gap_shrink": 0.9,
         "predicted": "a"},
        {"true_effects": "a", "above_threshold": True, "top1": False, "top2": True, "magnitude_error": 0.3, "gap_shrink": 0.5,
         "predicted": "none"},
        {"true_effects": "a", "above_threshold": False, "top1": False, "top2": False, "magnitude_error": 5.0,
         "gap_shrink": 0.0, "predicted": "none"},
        {"true_effects": "none", "above_threshold": False, "top1": False, "top2": False, "magnitude_error": np.nan,
         "gap_shrink": 0.0, "predicted": "a"},
        {"true_effects": "none", "above_threshold": False, "top1": False, "top2": False, "magnitude_error": np.nan,
         "gap_shrink": 0.0, "predicted": "none"},
    ]

    class _E:
        name = "a"

    s = summarise(rows, (_E(),), {"a": 0.1})
    assert s["top1_accuracy"] == 0.5 and s["top2_accuracy"] == 1.0
    assert s["magnitude_error_median"] == 0.2 and s["gap_shrink_median"] == 0.7
    assert s["false_positive_rate"] == 0.5 and s["n_above_threshold"] == 2
