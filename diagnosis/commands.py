"""Subcommands ``diagnose`` and ``blindcheck`` of the ``lumbarload`` console script."""

from __future__ import annotations

import argparse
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
    p.add_argument("--patient", type=Path, help="patient folder with ct.nii.gz and masks (phantom layout)")
    p.add_argument("--ct", type=Path)
    p.add_argument("--masks", type=Path)
    p.add_argument("--effects", default="all", help="all or comma-separated effect names")
    p.add_argument("--voxel-mm", type=float, default=3.0, help="voxel size of the reference phantom (default 3 mm)")
    p.add_argument("--sigma-max-mpa", type=float, default=1.0)
    p.add_argument("--posture-compliance-deg", type=float, default=0.0,
                   help="per-level flexion freedom of every model run (RunOptions.posture_compliance_deg; the blind check "
                   "validates the diagnosis at 3 deg); default 0 = prescribed kinematics")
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
    p.add_argument("--voxel-mm", type=float, default=3.0)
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


def _diagnose(args: argparse.Namespace) -> int:
    from diagnosis.diagnose import diagnose, write_report
    from diagnosis.effects import MaxMuscleStress, select_effects
    from diagnosis.measurements import bundled_measurements, read_measurements
    from diagnosis.model import Variant, required_cases
    from landmarks.errors import BadInputError
    from pipeline.run import PatientInputs, RunOptions, build_patient_model, write_reference_subject

    m = bundled_measurements() if args.measurements is None else read_measurements(args.measurements)
    effects = select_effects(args.effects)
    if args.sigma_max_mpa != MaxMuscleStress().neutral:
        # the sigma_max effect is defined around the default 1 MPa; another base stress would shift its neutral
        effects = tuple(e for e in effects if e.name != "sigma_max")
    # a case the muscles cannot carry stays unsolved for the diagnosis (no reserve moments)
    options = RunOptions(sigma_max_mpa=args.sigma_max_mpa, figures=False, reserve_actuators=False,
                         posture_compliance_deg=args.posture_compliance_deg)
    if args.patient is not None:
        ct, masks = args.patient / "ct.nii.gz", args.patient / "masks"
        if not masks.exists():
            masks = args.patient / "vertebrae.nii.gz"
        inputs = PatientInputs(args.patient.name, ct if ct.exists() else None, masks)
    elif args.masks is not None:
        inputs = PatientInputs(args.masks.stem, args.ct, args.masks)
    else:
        inputs = write_reference_subject(args.out / "input", voxel_mm=args.voxel_mm)
    if args.ct is not None and args.masks is None:
        raise BadInputError("--ct", "a CT without --masks", "give --masks too")
    pm = build_patient_model(inputs, options, timings={}, progress=_progress)
    base = Variant(pm, tuple(required_cases(m)), options)
    d = diagnose(m, base, effects, n_bootstrap=args.bootstrap, seed=args.seed, progress=_progress)
    cmd = "lumbarload " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    files = write_report(d, args.out, command=cmd, figures=not args.no_figures,
                         extra={"subject": inputs.patient_id, "measurements": m.origin})
    # an invalid diagnosis (most measured cases unsolved) keeps its report, marked INVALID, and exits 2
    d.raise_if_invalid(args.measurements or "the bundled measurements")
    print(f"diagnose: attributed {', '.join(d.attributed) or 'no effect'}; report {files['gap_report.md']}")
    return 0


def _blindcheck(args: argparse.Namespace) -> int:
    from diagnosis.blindcheck import run_blindcheck
    from diagnosis.effects import select_effects

    s = run_blindcheck(args.cases, args.seed, args.out, effects=select_effects(args.effects), n_subjects=args.subjects,
                       voxel_mm=args.voxel_mm, mode=args.mode, case_set=args.case_set, cache_dir=args.out / "cache",
                       progress=_progress)
    print(f"blindcheck: top1 {s['top1_accuracy']:.2f}, top2 {s['top2_accuracy']:.2f}, magnitude error "
          f"{s['magnitude_error_median']:.2f}, gap shrink {s['gap_shrink_median']:.2f}, false positives "
          f"{s['false_positive_rate']:.2f}; {args.out / 'summary.json'}")
    return 0
