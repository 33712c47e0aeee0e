"""``kneesim reproduce``: the whole study (EF simulation, surrogate build, surrogate simulation,
comparison) into one folder."""

from __future__ import annotations

import copy
import json
from pathlib import Path

from kneesim.cli.main import CliError
from kneesim.cli.options import FALLBACK_BLEND_HELP, add_implant_arguments, check_fallback_factor, contact_spec_from_args
from kneesim.cli.outputs import check_out, out_path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "reproduce",
        help="run the study: EF vs Kriging surrogate, side by side, with report and figure",
        description=(
            "Run the whole study of the seed: an EF dynamic simulation of one cycle (the baseline), "
            "the surrogate build (Hammersley sampling, static analyses, reasonable-design-space "
            "screening, Kriging with cross-validation), the surrogate dynamic simulation, and the "
            "comparison, with an EF check at the surrogate run's own states and its error estimate, and how "
            "sensitive the EF baseline itself is (small load offsets, a finer grid). Writes "
            "DIR/report.json, DIR/report.md, DIR/figure1.png, DIR/ef_check.csv, DIR/error_estimate.png and "
            "DIR/ef_sensitivity/ (sensitivity.json, sensitivity.png). "
            "Re-running "
            "with the same settings reuses finished stages."
        ),
    )
    p.add_argument("--out", required=True, type=out_path, help="output folder")
    add_implant_arguments(p)
    p.add_argument("--profile", type=Path, default=None, help="load-profile CSV (default: built-in ISO 14243-1-like approximation)")
    p.add_argument("--restraint", default="iso2009", choices=("iso2009", "iso2002", "none"))
    p.add_argument("--cycles", type=int, default=1)
    p.add_argument("--candidates", type=int, default=None, help="Hammersley candidate points (default 5000)")
    p.add_argument("--initial", type=int, default=None, help="initial static analyses (default 500)")
    p.add_argument("--margin", type=float, default=None, help="reasonable-design-space margin (default 0.15)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--method", choices=("refined", "seed"), default="refined",
                   help="surrogate build: 'refined' (default: the study's pipeline, then infill rounds at the "
                        "states the surrogate's own simulation visits, checked by EF there; docs/surrogate.md) "
                        "or 'seed' (the study's pipeline exactly)")
    p.add_argument("--pipeline", choices=("two-stage", "direct"), default=None,
                   help="refined method: the surrogate's load pipeline: 'two-stage' (the study's: Fy, Tx of the "
                        "pose, then the other loads of Fy, Tx and the pose) or 'direct' (all six loads of the pose, "
                        "one Kriging stage per evaluation; docs/surrogate.md, 'Pipelines'); default: direct when "
                        "the build refines (--refine-rounds > 0), else two-stage")
    p.add_argument("--refine-rounds", type=int, default=None,
                   help="refined method: infill rounds at most (default 6; it stops earlier once the EF check meets half the seed bounds)")
    p.add_argument("--fallback", type=float, default=None, metavar="FACTOR",
                   help="also run the surrogate with the EF fallback: queries whose error estimate exceeds FACTOR x "
                        "half the seed max-error bound (1: 7.5 N, 125 N·mm), or outside the training box, go to "
                        "EF; the report says how many did (default: no fallback run)")
    p.add_argument("--fallback-blend", type=float, default=None, metavar="FRACTION", help=FALLBACK_BLEND_HELP)
    p.add_argument("--sensitivity", type=float, default=0.1, metavar="FRACTION",
                   help="rerun the EF baseline with each load offset by FRACTION of its seed RMSE bound (0.1: "
                        "0.3 N, 11 N·mm), and once on a finer EF grid, and report how much of each seed bound that "
                        "alone uses: seven more EF cycles (default 0.1; 0: skip)")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: all cores)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address (e.g. tcp://host:8786)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.workers is not None and args.scheduler:
        raise CliError("--workers is for local processes; with --scheduler the Dask cluster's workers run "
                       "the analyses, so it would be ignored: leave it out")
    check_out(args.out)  # before the imports below: ~2 s of numerical stack
    from kneesim.study.reproduce import StudySettings, reproduce

    if args.profile is not None and not args.profile.is_file():
        raise CliError(f"--profile: file not found: {args.profile}")
    build = {k: v for k, v in (("n_candidates", args.candidates), ("n_initial", args.initial),
                               ("margin", args.margin), ("seed", args.seed)) if v is not None}
    if args.refine_rounds is not None and (args.refine_rounds < 0 or args.method == "seed"):
        raise CliError(f"--refine-rounds {args.refine_rounds}: must be >= 0, and only with --method refined "
                       "(the seed method has no refinement)")
    if args.pipeline is not None:
        if args.method == "seed" and args.pipeline != "two-stage":
            raise CliError(f"--pipeline {args.pipeline}: the seed method is the study's two-stage pipeline; "
                           "use --method refined or leave --pipeline out")
        build["pipeline"] = args.pipeline
    if args.method == "seed":
        from kneesim.surrogate.build import SEED_METHOD_FIELDS

        build.update(copy.deepcopy(SEED_METHOD_FIELDS))
    elif args.refine_rounds is not None:
        build["refine"] = {"rounds": args.refine_rounds}
    blend = check_fallback_factor(args.fallback, args.fallback_blend)
    if not (0.0 <= args.sensitivity < 1.0):
        raise CliError(f"--sensitivity {args.sensitivity}: must be in [0, 1) (a fraction of the seed RMSE bounds; "
                       "0 skips the check)")
    settings = StudySettings(
        contact=contact_spec_from_args(args),
        profile_csv=str(args.profile.resolve()) if args.profile else None,
        restraint=args.restraint,
        cycles=args.cycles,
        build=build,
        fallback_tolerance=args.fallback,
        **({} if blend is None else {"fallback_blend": blend}),
        sensitivity_fraction=args.sensitivity or None,
    )
    try:
        report = reproduce(args.out, settings, workers=args.workers, scheduler=args.scheduler,
                           progress=not args.quiet)
    except (ValueError, RuntimeError) as exc:
        raise CliError(str(exc)) from exc
    check = report["seed_bounds"]["check"]
    print(json.dumps({"rmse": report["rmse"], "mae": report["mae"], "cpu_s": report["cpu_s"],
                      "speedup": None if report["speedup"] is None else round(report["speedup"], 1),
                      "surrogate_simulation": report["surrogate_simulation"],
                      "all_seed_bounds_met": check["all_met"],
                      **({} if report.get("ef_sensitivity") is None else {
                          "ef_sensitivity_worst": report["ef_sensitivity"]["worst"]}),
                      **({} if report.get("fallback") is None else {"fallback": {
                          k: report["fallback"][k] for k in ("statistics", "speedup", "figures_met")}})},
                     indent=2))
    from kneesim.study.plausibility import failed_check_lines

    for line in failed_check_lines(report.get("physical_checks")):
        print(f"kneesim: {line}")
    print(f"report: {Path(args.out) / 'report.md'}  figure: {Path(args.out) / 'figure1.png'}")
    return 0
