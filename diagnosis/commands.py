"""Subcommands ``diagnose`` and ``blindcheck`` of the ``lumbarload`` console script."""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from pathlib import Path


def register(subparsers) -> None:
    """Add ``diagnose`` and ``blindcheck``."""
    p = subparsers.add_parser(
        "diagnose", help="where the sim-to-real gap lies and which unmodelled effect explains it",
        description="Compare a subject's model with measurements (default: the bundled in-vivo data on the "
        "reference subject), localise the gap, fit each effect of the library with held-out scoring and write "
        "gap_report.md, gap_report.json and figures.")
    p.add_argument("--measurements", type=Path, help="measurements CSV (default: diagnosis/data/invivo_measurements.csv)")
    subject = p.add_mutually_exclusive_group()
    subject.add_argument("--patient", type=Path, metavar="DIR",
                         help="patient folder in the layout `lumbarload phantom` writes: ct.nii.gz, verse/*seg-vert_msk.nii.gz "
                         "(+ verse/*seg-subreg_msk.nii.gz) or totalseg/ or totalseg_multilabel.nii.gz, optional record.toml")
    subject.add_argument("--masks", type=Path, help="vertebra masks (VerSe/SPINEPS file, TotalSegmentator folder or file)")
    p.add_argument("--ct", type=Path, help="CT of --masks (NIfTI or DICOM folder; optional)")
    p.add_argument("--subregions", type=Path, help="SPINEPS/TPTBox subregion mask of --masks (optional)")
    p.add_argument("--record", type=Path, help="patient record CSV/TOML of --masks (optional)")
    p.add_argument("--effects", default="all", help="all or comma-separated effect names")
    p.add_argument("--absolute-idp", choices=ABSOLUTE_IDP_CHOICES, default="all",
                   help="standing-normalised idp_MPa rows compared in MPa as well, through the model's disc area: all "
                        "(default), standing (the standing reading only) or none (ratios only). A ratio cannot see a "
                        "model that inflates its standing load; the absolute standing IDP can")
    p.add_argument("--voxel-mm", type=float, default=3.0, help="voxel size of the reference phantom (default 3 mm)")
    p.add_argument("--sigma-max-mpa", type=float, default=1.0)
    p.add_argument("--posture-compliance-deg", type=float, default=0.0,
                   help="per-level flexion freedom of every model run (RunOptions.posture_compliance_deg; the blind check "
                   "validates the diagnosis at 3 deg); default 0 = prescribed kinematics")
    p.add_argument("--model-uncertainty", choices=MODEL_UNCERTAINTY_CHOICES, default="full",
                   help="what the model itself may get wrong, added to the measurements' sd in every fit and in the "
                   "verdict: full (default, as the blind check validates it) = --uncertainty-draws strength draws of the "
                   "subject's model, each with the CT-extraction error of one pool phantom (a few minutes: the phantoms "
                   "are built); strengths = the strength draws only; none = the measurements' sd only")
    p.add_argument("--uncertainty-draws", type=int, default=None,
                   help="size of the uncertainty pool (default 8, the blind check's)")
    p.add_argument("--bootstrap", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--no-figures", action="store_true")
    p.set_defaults(handler=_diagnose)

    p = subparsers.add_parser("blindcheck", help="withheld-effect check of the diagnosis on generated data")
    p.add_argument("--cases", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--subjects", type=int, default=3)
    p.add_argument("--effects", default="all")
    p.add_argument("--voxel-mm", type=float, default=None,
                   help="voxel size of the generated phantoms in mm (default: diagnosis.blindcheck.BLIND_VOXEL_MM, the "
                   "resolution TotalSegmentator's default task segments at)")
    p.add_argument("--mode", choices=("patient", "reference"), default="patient",
                   help="patient (default): data from each subject's ground-truth model, diagnosis on its CT-built model; "
                   "reference: diagnosis on the reference subject (stress test)")
    p.add_argument("--case-set", choices=("deep", "shallow"), default="deep",
                   help="deep (default): with the deeper flexion and hand-load cases and posture compliance; shallow: "
                   "flexion up to 20 deg, prescribed kinematics")
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(handler=_blindcheck)


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


#: Files of a patient folder (``--patient DIR``), as ``phantom.write.write_phantom`` lays them out.
CT_NAMES: tuple[str, ...] = ("ct.nii.gz", "ct.nii")
RECORD_NAMES: tuple[str, ...] = ("record.toml", "record.csv")
PATIENT_LAYOUT = ("ct.nii.gz; masks as verse/seg-vert_msk.nii.gz (subregions verse/seg-subreg_msk.nii.gz), "
                  "totalseg/<class>.nii.gz or totalseg_multilabel.nii.gz; optional record.toml")


def _one(folder: Path, stem: str) -> Path | None:
    """The single NIfTI file ``*<stem>.nii.gz`` / ``*<stem>.nii`` of ``folder`` (None: none; several: refused)."""
    from lumbarload.landmarks.errors import BadInputError

    found = sorted(f for ext in (".nii.gz", ".nii") for f in folder.glob(f"*{stem}{ext}")
                   if not f.name.startswith(".")) if folder.is_dir() else []
    if len(found) > 1:
        raise BadInputError(str(folder), f"{len(found)} files *{stem}.nii(.gz) ({', '.join(f.name for f in found)})",
                            "keep one patient's masks per folder, or give --masks")
    return found[0] if found else None


def patient_folder_inputs(folder: Path):
    """``PatientInputs`` of a patient folder in the ``lumbarload phantom`` layout (``PATIENT_LAYOUT``).

    The masks are picked as ``pipeline.run._inputs_from_phantom_files`` picks them for a written phantom: VerSe
    with its subregion mask (when present), else the TotalSegmentator folder, else the multilabel file; the
    record when present (else sex, height and mass come from the CT). Patient id: the folder's name.
    """
    from lumbarload.landmarks.errors import BadInputError
    from lumbarload.pipeline.run import PatientInputs

    fix = f"give a folder with {PATIENT_LAYOUT}, or --masks MASKS [--ct CT]"
    if not folder.is_dir():
        raise BadInputError(str(folder), "no such folder" if not folder.exists() else "not a folder", fix)
    ct = next((folder / n for n in CT_NAMES if (folder / n).is_file()), None)
    if ct is None:
        raise BadInputError(str(folder), f"no CT ({' or '.join(CT_NAMES)}) in the patient folder", fix)
    record = next((folder / n for n in RECORD_NAMES if (folder / n).is_file()), None)
    vertebrae = _one(folder / "verse", "seg-vert_msk")
    totalseg_dir = folder / "totalseg"
    multilabel = folder / "totalseg_multilabel.nii.gz"
    if vertebrae is not None:
        masks, subregions = vertebrae, _one(folder / "verse", "seg-subreg_msk")
    elif totalseg_dir.is_dir() and any(totalseg_dir.glob("*.nii*")):
        masks, subregions = totalseg_dir, None
    elif multilabel.is_file():
        masks, subregions = multilabel, None
    else:
        raise BadInputError(str(folder), "no vertebra masks (verse/*seg-vert_msk.nii.gz, totalseg/ or "
                            "totalseg_multilabel.nii.gz) in the patient folder", fix)
    return PatientInputs(patient_id=folder.resolve().name, ct=ct, masks=masks, subregions=subregions, record=record)


def _check_number(option: str, value: float, lo: float, hi: float, *, lo_open: bool = False, fix: str = "") -> None:
    """Refuse an option value outside [lo, hi] (``lo_open``: (lo, hi]) or not finite."""
    from lumbarload.landmarks.errors import BadInputError

    ok = math.isfinite(value) and (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        lo_s = f"({lo:g}" if lo_open else f"[{lo:g}"
        raise BadInputError(option, f"{value:g} is outside {lo_s}, {hi:g}]", fix or f"give a value in {lo_s}, {hi:g}]")


def _unique(effects) -> tuple:
    """Effects without repeats (``--effects a,a``), first-appearance order."""
    return tuple({e.name: e for e in effects}.values())


def diagnose_effects(spec: str, sigma_max_mpa: float) -> tuple:
    """The effects of ``--effects`` for a run at ``--sigma-max-mpa``.

    The ``sigma_max`` effect scales the muscles' strength about its neutral 1 MPa over its literature range: at
    another base stress its values would mean something else. Named explicitly it is refused; with ``all`` it is
    left out, and said so.
    """
    from lumbarload.diagnosis.effects import MaxMuscleStress, select_effects
    from lumbarload.landmarks.errors import BadInputError

    effects = _unique(select_effects(spec))
    if not effects:
        raise BadInputError("--effects", f"no effect named in {spec!r}", "give all or comma-separated effect names")
    neutral, (lo, hi) = MaxMuscleStress().neutral, MaxMuscleStress().literature_range
    if sigma_max_mpa != neutral and any(e.name == "sigma_max" for e in effects):
        if spec.strip() not in ("", "all"):
            raise BadInputError("--effects", f"sigma_max cannot be diagnosed at --sigma-max-mpa {sigma_max_mpa:g}: the "
                                f"effect varies the maximal muscle stress about {neutral:g} MPa over its literature range "
                                f"{lo:g}-{hi:g} MPa, which another base stress would shift",
                                f"drop sigma_max from --effects, or leave --sigma-max-mpa at {neutral:g}")
        effects = tuple(e for e in effects if e.name != "sigma_max")
        _progress(f"note: effect sigma_max left out (it is defined about {neutral:g} MPa; --sigma-max-mpa is "
                  f"{sigma_max_mpa:g})")
    return effects


def diagnose_subject(args: argparse.Namespace):
    """``PatientInputs`` of ``--patient`` or ``--masks`` (None: the reference subject, written later)."""
    from lumbarload.landmarks.errors import BadInputError
    from lumbarload.pipeline.run import PatientInputs

    given = [o for o, v in (("--ct", args.ct), ("--subregions", args.subregions), ("--record", args.record))
             if v is not None]
    if args.patient is not None:
        if given:
            raise BadInputError(", ".join(given), "given with --patient, which reads the CT, subregions and record "
                                "from its folder", "give either --patient DIR or --masks MASKS [--ct CT ...]")
        return patient_folder_inputs(args.patient)
    if args.masks is None:
        if given:
            raise BadInputError(", ".join(given), "given without --masks", "give --masks as well, or --patient DIR")
        return None
    return PatientInputs(patient_id=args.masks.name.split(".")[0], ct=args.ct, masks=args.masks,
                         subregions=args.subregions, record=args.record)


#: Files a diagnose output folder may hold (an earlier report there is replaced as a whole).
REPORT_FILES: tuple[str, ...] = ("gap_report.md", "gap_report.json", "residuals_vs_features.png", "effect_ranking.png",
                                 "input")


def check_report_folder(out: Path) -> None:
    """Refuse an ``--out`` that cannot be written, or that holds anything but an earlier diagnose report (it is
    replaced as a whole, so other files there would be lost)."""
    from lumbarload.pipeline.run import OutputFolderError, check_output_folder

    check_output_folder(out)
    if out.is_dir():
        other = sorted(p.name for p in out.iterdir() if p.name not in REPORT_FILES)
        if other:
            raise OutputFolderError(str(out), f"the folder holds files that are not a diagnose report "
                                    f"({', '.join(other[:3])}{', ...' if len(other) > 3 else ''}); diagnose replaces "
                                    "--out as a whole", "give a new or empty --out, or the folder of an earlier report")


#: ``diagnose --absolute-idp``: which standing-normalised idp_MPa readings are compared in MPa as well
#: (``diagnosis.model.with_absolute_idp``). Default all: on the bundled Wilke data the ratios alone attribute
#: co-contraction at 4.6%, which puts the standing IDP at 1.98 MPa against the measured 0.5 (bench diagnosis_wilke).
ABSOLUTE_IDP_CHOICES = ("all", "standing", "none")
#: ``diagnose --model-uncertainty``: the residual covariance beyond the measurements' sd (``model_uncertainty_pool``).
MODEL_UNCERTAINTY_CHOICES = ("full", "strengths", "none")


def with_absolute_readings(m, which: str):
    """``m`` with its standing-normalised IDP readings also compared in MPa (``ABSOLUTE_IDP_CHOICES``); unchanged
    when it has none (or ``which`` is none, or the standing reading is missing for ``standing``). What
    ``diagnose --absolute-idp`` does, and the three comparisons of ``python -m bench diagnosis_wilke``."""
    from lumbarload.diagnosis.measurements import STANDING_CASE
    from lumbarload.diagnosis.model import with_absolute_idp

    t = m.table
    idp = t[(t["quantity"] == "idp_MPa") & (t["normalisation"] == "standing")]
    if which == "none" or idp.empty or (which == "standing" and not (idp["load_case"] == STANDING_CASE).any()):
        return m
    return with_absolute_idp(m, (STANDING_CASE,) if which == "standing" else None)


def model_uncertainty_pool(pm, cases, options, kind: str, n: int, seed: int) -> tuple[dict, ...]:
    """The ``--model-uncertainty`` pool of ``diagnose`` (``diagnosis.blindcheck.uncertainty_pool``); the pool
    phantoms of ``full`` are built in a temporary folder that is removed afterwards."""
    import tempfile

    from lumbarload.diagnosis.blindcheck import UNCERTAINTY_SEED, uncertainty_pool

    if kind == "none":
        return ()
    if kind == "strengths":
        return uncertainty_pool(pm, cases, options, n=n, seed=UNCERTAINTY_SEED + seed)
    with tempfile.TemporaryDirectory(prefix="lumbarload_uncertainty_") as work:
        return uncertainty_pool(pm, cases, options, n=n, seed=UNCERTAINTY_SEED + seed, subjects_dir=Path(work))


def describe_model_uncertainty(kind: str, n_draws: int) -> tuple[dict, str]:
    """The ``--model-uncertainty`` a report carries: its JSON fields and the sentence of gap_report.md."""
    from lumbarload.diagnosis.blindcheck import STRENGTH_SD

    strengths = f"{n_draws} draws of the muscle strengths (lognormal sd {STRENGTH_SD:g} per group)"
    sentence = {"full": f"{strengths}, each with the CT-extraction error of one pool phantom", "strengths": strengths,
                "none": "none (the measurements' sd only)"}[kind]
    fields = {"kind": kind, "draws": n_draws, "strength_sd": STRENGTH_SD,
              "extraction_error_phantoms": n_draws if kind == "full" else 0}
    return fields, sentence


def _diagnose(args: argparse.Namespace) -> int:
    import shutil

    from lumbarload.diagnosis.blindcheck import N_UNCERTAINTY_POOL
    from lumbarload.diagnosis.diagnose import diagnose, write_report
    from lumbarload.diagnosis.measurements import (
        bundled_measurements,
        check_activation_groups,
        read_measurements,
    )
    from lumbarload.diagnosis.model import Variant, required_cases
    from lumbarload.musclemodel.muscles import MAX_PLAUSIBLE_SIGMA_MAX_MPA
    from lumbarload.pipeline.mechanics import MAX_POSTURE_COMPLIANCE_DEG
    from lumbarload.pipeline.run import (
        RunOptions,
        build_patient_model,
        remove_stale_temporaries,
        replace_dir,
        temporary_sibling,
    )
    from lumbarload.pipeline.stages import PatientFailure
    from lumbarload.pipeline.validate import write_reference_subject

    # what the arguments and the measurements alone decide is checked before anything is written or built
    _check_number("--sigma-max-mpa", args.sigma_max_mpa, 0.0, MAX_PLAUSIBLE_SIGMA_MAX_MPA, lo_open=True)
    _check_number("--posture-compliance-deg", args.posture_compliance_deg, 0.0, MAX_POSTURE_COMPLIANCE_DEG)
    _check_number("--bootstrap", args.bootstrap, 0, math.inf, fix="give a number of bootstrap resamples >= 0")
    n_draws = N_UNCERTAINTY_POOL if args.uncertainty_draws is None else args.uncertainty_draws
    if args.model_uncertainty != "none":
        _check_number("--uncertainty-draws", n_draws, 2, 64, fix="give 2-64 draws, or --model-uncertainty none")
    inputs = diagnose_subject(args)
    if inputs is None:
        _check_number("--voxel-mm", args.voxel_mm, 0.5, 3.0, fix="give the reference phantom's voxel size in mm, 0.5-3")
    effects = diagnose_effects(args.effects, args.sigma_max_mpa)
    m = bundled_measurements() if args.measurements is None else read_measurements(args.measurements)
    m = with_absolute_readings(m, args.absolute_idp)
    cases = tuple(required_cases(m))  # refuses load cases not in the catalogue
    # rows the model cannot be compared with are refused by diagnosis.model.observations, which needs the model
    # (absolute IDPs through its disc areas) and which diagnose() calls before any effect is run
    out = args.out.resolve()
    check_report_folder(out)
    remove_stale_temporaries(out)
    # a case the muscles cannot carry stays unsolved for the diagnosis (no reserve moments)
    options = RunOptions(sigma_max_mpa=args.sigma_max_mpa, figures=False, reserve_actuators=False,
                         posture_compliance_deg=args.posture_compliance_deg)
    # the report is assembled in a hidden sibling and renamed onto --out when complete: a refusal or failure
    # leaves --out as it was, and an earlier report's figures never outlive a --no-figures run
    tmp = temporary_sibling(out)
    try:
        tmp.mkdir(parents=True)
        if inputs is None:
            inputs = write_reference_subject(tmp / "input", voxel_mm=args.voxel_mm)
        try:
            pm = build_patient_model(inputs, options, timings={}, progress=_progress)
        except PatientFailure as exc:
            print(f"lumbarload diagnose: {inputs.patient_id} failed in stage {exc.stage}: {exc.error_class}: "
                  f"{exc.message}", file=sys.stderr)
            return exc.exit_code
        check_activation_groups(m, {mu.group for mu in pm.model.muscles})
        if args.model_uncertainty != "none":
            _progress(f"model uncertainty ({args.model_uncertainty}): {n_draws} draws")
        pool = model_uncertainty_pool(pm, cases, options, args.model_uncertainty, n_draws, args.seed)
        d = diagnose(m, Variant(pm, cases, options), effects, pool_predictions=pool, n_bootstrap=args.bootstrap,
                     seed=args.seed, progress=_progress)
        cmd = "lumbarload " + " ".join(shlex.quote(a) for a in sys.argv[1:])
        uncertainty, said = describe_model_uncertainty(args.model_uncertainty, len(pool))
        files = write_report(d, tmp, command=cmd, figures=not args.no_figures, uncertainty=said,
                             extra={"subject": inputs.patient_id, "measurements": m.origin,
                                    "model_uncertainty": uncertainty})
        replace_dir(tmp, out, kept=())  # the report is replaced as a whole
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    # an invalid diagnosis (most measured cases unsolved) keeps its report, marked INVALID, and exits 2
    d.raise_if_invalid(str(args.measurements or "the bundled measurements"))
    print(f"diagnose: attributed {', '.join(d.attributed) or 'no effect'}; report {out / Path(files['gap_report.md']).name}")
    return 0


def blindcheck_effects(spec: str) -> tuple:
    """The effects of ``blindcheck --effects``: at least two distinct ones (a blind case may draw a pair)."""
    from lumbarload.diagnosis.blindcheck import P_PAIR
    from lumbarload.diagnosis.effects import select_effects
    from lumbarload.landmarks.errors import BadInputError

    effects = _unique(select_effects(spec))
    if len(effects) < 2:
        named = ", ".join(e.name for e in effects) or "none"
        raise BadInputError("--effects", f"{len(effects)} effect{'' if len(effects) == 1 else 's'} ({named}): the blind check draws two effects together "
                            f"in {P_PAIR:.0%} of its cases and needs at least two to draw from",
                            "name two or more effects, or all")
    return effects


def _blindcheck(args: argparse.Namespace) -> int:
    from lumbarload.diagnosis.blindcheck import BLIND_VOXEL_MM, run_blindcheck
    from lumbarload.landmarks.errors import BadInputError
    from lumbarload.pipeline.run import check_output_folder

    for option, n in (("--cases", args.cases), ("--subjects", args.subjects)):
        if n < 1:
            raise BadInputError(option, f"{n} is not a positive count", f"give {option} 1 or more")
    voxel_mm = BLIND_VOXEL_MM if args.voxel_mm is None else args.voxel_mm
    _check_number("--voxel-mm", voxel_mm, 0.5, 3.0, fix="give the phantoms' voxel size in mm, 0.5-3")
    effects = blindcheck_effects(args.effects)
    check_output_folder(args.out)
    s = run_blindcheck(args.cases, args.seed, args.out, effects=effects, n_subjects=args.subjects,
                       voxel_mm=voxel_mm, mode=args.mode, case_set=args.case_set, cache_dir=args.out / "cache",
                       progress=_progress)
    print(f"blindcheck: top1 {s['top1_accuracy']:.2f}, top2 {s['top2_accuracy']:.2f}, magnitude error "
          f"{s['magnitude_error_median']:.2f}, gap shrink {s['gap_shrink_median']:.2f} (noise taken out; raw RMSE "
          f"{s['gap_shrink_raw_median']:.2f}), false positives "
          f"{s['false_positive_rate']:.2f}; {args.out / 'summary.json'}")
    return 0
