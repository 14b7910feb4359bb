"""Subcommand ``diagnose`` of the ``lumbarload`` console script: the parser, what its arguments resolve to (the
subject's ``PatientInputs``, the effects, the model-uncertainty pool) and the handler."""

from __future__ import annotations

import argparse
import contextlib
import math
import shlex
import sys
import tempfile
import time
from pathlib import Path

from lumbarload.errors import check_number
from lumbarload.jobs import TaskLog, gather, report_warnings, single_threaded, tallied_warnings, worker_pool
from lumbarload.landmarks.errors import BadInputError
from lumbarload.landmarks.limits import add_max_image_option
from lumbarload.outdir import (
    DEFAULT_OUTPUT,
    FORCE_HELP,
    commit_output,
    output_path,
    prepare_output,
    remove_stale_temporaries,
    staged_output,
)
from lumbarload.pipeline.inputs import PatientInputs, patient_folder_inputs

#: Default number of worker processes of ``diagnose`` (the CI machine's cores).
JOBS_DEFAULT = 2
#: Modules a worker of ``diagnose`` imports as it starts (the model and solver stack), while the caller builds
#: the subject (``lumbarload.jobs.worker_pool``).
WORKER_IMPORTS: tuple[str, ...] = ("lumbarload.diagnosis.uncertainty", "lumbarload.diagnosis.attribution")
#: ``command`` in the marker of a diagnose report folder (``lumbarload.outdir``).
DIAGNOSE_COMMAND = "diagnose"
#: Report folder under ``DEFAULT_OUTPUT`` when ``--out`` is not given (``default_report_folder``).
DEFAULT_REPORT_FOLDER = "diagnosis"
#: ``--absolute-idp``: which standing-normalised idp_MPa readings are compared in MPa as well
#: (``diagnosis.model.with_absolute_readings``). Default all: on the bundled Wilke data the ratios alone attribute
#: co-contraction at 4.6%, which puts the standing IDP at 1.98 MPa against the measured 0.5 (bench diagnosis_wilke).
ABSOLUTE_IDP_CHOICES = ("all", "standing", "none")
#: ``--model-uncertainty``: the residual covariance beyond the measurements' sd
#: (``diagnosis.uncertainty.model_uncertainty_pool``).
MODEL_UNCERTAINTY_CHOICES = ("full", "strengths", "none")


def progress(msg: str) -> None:
    """A progress line of the diagnose and blindcheck commands (stderr)."""
    print(msg, file=sys.stderr, flush=True)


def register(subparsers) -> None:
    """Add ``diagnose``."""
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
    p.add_argument("--out", type=output_path,
                   help=f"report folder (default: ./{DEFAULT_OUTPUT}/{DEFAULT_REPORT_FOLDER}, or "
                   f"./{DEFAULT_OUTPUT}/{DEFAULT_REPORT_FOLDER}-<patient-id> with --patient or --masks); an existing one "
                   "must be empty or an earlier report of this subject")
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--jobs", type=int, default=JOBS_DEFAULT,
                   help=f"worker processes for the model runs (pool phantoms, response surfaces; default {JOBS_DEFAULT}); "
                   "1 = all in this process. The report's numbers do not depend on it")
    p.add_argument("--no-cache", action="store_true",
                   help="build the pool phantoms of --model-uncertainty full afresh and keep nothing: by default their "
                   "extraction errors are read from the samples shipped for the default options "
                   "(diagnosis/data/pool_extraction_errors.json) or kept in $LUMBARLOAD_CACHE_DIR (default "
                   "~/.cache/lumbarload), keyed by the cases, options and a digest of the model code, and reused")
    add_max_image_option(p)
    p.set_defaults(handler=_diagnose)


def default_report_folder(inputs: PatientInputs | None) -> Path:
    """The report folder when ``--out`` is not given: ``diagnosis`` for the reference subject, ``diagnosis-<id>``
    for a patient's, under ``DEFAULT_OUTPUT``."""
    name = DEFAULT_REPORT_FOLDER if inputs is None else f"{DEFAULT_REPORT_FOLDER}-{inputs.patient_id}"
    return DEFAULT_OUTPUT / name


def diagnose_options(args: argparse.Namespace):
    """The ``RunOptions`` of every model run of ``diagnose``: a case the muscles cannot carry stays unsolved for the
    diagnosis (no reserve moments)."""
    # deferred: CLI start-up (the pipeline loads the model stack)
    from lumbarload.pipeline.run import RunOptions

    return RunOptions(sigma_max_mpa=args.sigma_max_mpa, figures=False, reserve_actuators=False,
                      posture_compliance_deg=args.posture_compliance_deg, max_image_gib=args.max_image_gib)


def diagnose_subject(args: argparse.Namespace) -> PatientInputs | None:
    """``PatientInputs`` of ``--patient`` or ``--masks`` (None: the reference subject, written later)."""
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


def diagnose_effects(spec: str, sigma_max_mpa: float) -> tuple:
    """The effects of ``--effects`` for a run at ``--sigma-max-mpa``. ``sigma_max`` scales the strength about its
    neutral 1 MPa, so at another base stress it is refused when named and left out (said so) with ``all``."""
    # deferred: CLI start-up (the effects load the model stack)
    from lumbarload.diagnosis.effects import effect_by_name, select_effects

    effects = select_effects(spec)
    if not effects:
        raise BadInputError("--effects", f"no effect named in {spec!r}", "give all or comma-separated effect names")
    sigma = effect_by_name("sigma_max")
    neutral, (lo, hi) = sigma.neutral, sigma.literature_range
    if sigma_max_mpa != neutral and any(e.name == "sigma_max" for e in effects):
        if spec.strip() not in ("", "all"):
            raise BadInputError("--effects", f"sigma_max cannot be diagnosed at --sigma-max-mpa {sigma_max_mpa:g}: the "
                                f"effect varies the maximal muscle stress about {neutral:g} MPa over its literature range "
                                f"{lo:g}-{hi:g} MPa, which another base stress would shift",
                                f"drop sigma_max from --effects, or leave --sigma-max-mpa at {neutral:g}")
        effects = tuple(e for e in effects if e.name != "sigma_max")
        progress(f"note: effect sigma_max left out (it is defined about {neutral:g} MPa; --sigma-max-mpa is "
                 f"{sigma_max_mpa:g})")
    return effects


def _diagnose(args: argparse.Namespace) -> int:
    # deferred: CLI start-up (the diagnosis modules load the model and solver stack)
    from lumbarload.diagnosis import measurements, model, uncertainty
    from lumbarload.diagnosis.attribution import response_surfaces, start_response_surfaces
    from lumbarload.diagnosis.diagnose import diagnose, write_report
    from lumbarload.musclemodel.muscles import MAX_PLAUSIBLE_SIGMA_MAX_MPA, fascicle_groups
    from lumbarload.pipeline.mechanics import MAX_POSTURE_COMPLIANCE_DEG
    from lumbarload.pipeline.run import build_patient_model
    from lumbarload.pipeline.stages import PatientFailure
    from lumbarload.pipeline.validate import REFERENCE_PATIENT_ID, write_reference_subject

    # what the arguments and the measurements alone decide is checked before anything is written or built
    check_number("--sigma-max-mpa", args.sigma_max_mpa, 0.0, MAX_PLAUSIBLE_SIGMA_MAX_MPA, lo_open=True)
    check_number("--posture-compliance-deg", args.posture_compliance_deg, 0.0, MAX_POSTURE_COMPLIANCE_DEG)
    check_number("--bootstrap", args.bootstrap, 0, math.inf, fix="give a number of bootstrap resamples >= 0")
    check_number("--jobs", args.jobs, 1, 64, fix="give 1-64 worker processes")
    n_draws = uncertainty.N_UNCERTAINTY_POOL if args.uncertainty_draws is None else args.uncertainty_draws
    if args.model_uncertainty != "none":
        check_number("--uncertainty-draws", n_draws, 2, 64, fix="give 2-64 draws, or --model-uncertainty none")
    inputs = diagnose_subject(args)
    if inputs is None:
        check_number("--voxel-mm", args.voxel_mm, 0.5, 3.0, fix="give the reference phantom's voxel size in mm, 0.5-3")
    effects = diagnose_effects(args.effects, args.sigma_max_mpa)
    m = measurements.read_measurements(args.measurements) if args.measurements else measurements.bundled_measurements()
    m = model.with_absolute_readings(m, args.absolute_idp)
    cases = tuple(model.required_cases(m))  # refuses load cases not in the catalogue
    model.check_comparable(m)
    measurements.check_activation_groups(m, fascicle_groups())
    # what needs the model (a disc area for an absolute IDP, a group the model did not place) is checked once it
    # is built, before any effect is run
    out = (default_report_folder(inputs) if args.out is None else args.out).resolve()
    given = {"--measurements": args.measurements, "--patient": args.patient, "--masks": args.masks, "--ct": args.ct,
             "--subregions": args.subregions, "--record": args.record}
    owner = {"command": DIAGNOSE_COMMAND, "patient_id": REFERENCE_PATIENT_ID if inputs is None else inputs.patient_id,
             "inputs": given, "force": args.force}
    prepare_output(out, **owner)
    remove_stale_temporaries(out)
    options = diagnose_options(args)
    # the report is assembled in a hidden sibling and renamed onto --out when complete: a refusal or failure
    # leaves --out as it was, and an earlier report's figures never outlive a --no-figures run
    timings: dict[str, float] = {}
    tally = TaskLog()
    with staged_output(out, command=DIAGNOSE_COMMAND, patient_id=owner["patient_id"]) as tmp:
        with tallied_warnings(tally), single_threaded(), contextlib.ExitStack() as stack:
            t0 = t = time.perf_counter()
            cpu0 = time.process_time()
            if inputs is None:
                inputs = write_reference_subject(tmp / "input", voxel_mm=args.voxel_mm)
            try:
                pm = build_patient_model(inputs, options, timings={}, progress=progress)
            except PatientFailure as exc:
                print(f"lumbarload diagnose: {inputs.patient_id} failed in stage {exc.stage}: {exc.error_class}: "
                      f"{exc.message}", file=sys.stderr)
                return exc.exit_code
            measurements.check_activation_groups(m, {mu.group for mu in pm.model.muscles})
            model.observations(m, pm=pm)
            # the workers start once the subject stands (a refusal above spawns none): the pool phantoms first, then
            # the effects' grid points, while this process computes the baseline and the strength draws
            workers = stack.enter_context(worker_pool(args.jobs, WORKER_IMPORTS))
            errors, cached = None, 0
            if args.model_uncertainty == "full":
                work = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="lumbarload_uncertainty_")))
                cache, vox = None if args.no_cache else uncertainty.cache_dir(), uncertainty.POOL_VOXEL_MM
                cached = uncertainty.n_stored(cache, range(n_draws), cases, options, vox, packaged=not args.no_cache)
                errors = uncertainty.start_extraction_errors(n_draws, work, cases=cases, options=options, voxel_mm=vox,
                                                             pool=workers, cache=cache, packaged=not args.no_cache)
            base = model.Variant(pm, cases, options)
            grid_runs = start_response_surfaces(base, effects, workers)
            baseline = model.predict(base)
            timings["subject model"], t = time.perf_counter() - t, time.perf_counter()
            if args.model_uncertainty != "none":
                progress(f"model uncertainty ({args.model_uncertainty}): {n_draws} draws"
                         + (f"; {cached} of the pool phantoms' extraction errors stored (shipped or cached)" if cached else ""))
            pool = uncertainty.model_uncertainty_pool(pm, cases, options, args.model_uncertainty, n_draws, args.seed,
                                                      errors=None if errors is None else gather(errors, tally))
            timings["model uncertainty pool"], t = time.perf_counter() - t, time.perf_counter()
            surfaces = response_surfaces(base, effects, baseline=baseline, progress=progress, tally=tally,
                                         started=grid_runs)
            timings["response surfaces"], t = time.perf_counter() - t, time.perf_counter()
            d = diagnose(m, base, effects, surfaces=surfaces, baseline=baseline, pool_predictions=pool,
                         n_bootstrap=args.bootstrap, seed=args.seed, progress=progress)
            timings["attribution"] = time.perf_counter() - t
            timings["total"] = time.perf_counter() - t0
        cpu = {"this process": time.process_time() - cpu0, "worker processes": tally.worker_cpu_s}
        t = time.perf_counter()
        cmd = "lumbarload " + " ".join(shlex.quote(a) for a in sys.argv[1:])
        described, said = uncertainty.describe_model_uncertainty(args.model_uncertainty, len(pool))
        files = write_report(d, tmp, command=cmd, figures=not args.no_figures, uncertainty=said,
                             run={"jobs": args.jobs, "timings_s": timings, "cpu_s": cpu, "pool_samples_from_cache": cached,
                                  "model_run_warnings": tally.lines()},
                             extra={"subject": inputs.patient_id, "measurements": m.origin,
                                    "model_uncertainty": described})
        commit_output(tmp, out, **owner)  # an earlier report is replaced as a whole
        written_s = time.perf_counter() - t
    report_warnings(tally, progress, "diagnose")
    progress("[diagnose] time per stage: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items())
             + f"; then the report and figures {written_s:.1f} s (--jobs {args.jobs}; CPU {cpu['this process']:.1f} s here + {cpu['worker processes']:.1f} s in workers)")
    # an invalid diagnosis (most measured cases unsolved) keeps its report, marked INVALID, and exits 2
    d.raise_if_invalid(str(args.measurements or "the bundled measurements"))
    print(f"diagnose: attributed {', '.join(d.attributed) or 'no effect'}; report {out / Path(files['gap_report.md']).name}")
    return 0
