"""``kneesim reproduce``: the whole study (EF simulation, surrogate build, surrogate simulation,
comparison) into one folder."""

from __future__ import annotations

import json
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "reproduce",
        help="run the study: EF vs Kriging surrogate, side by side, with report and figure",
        description=(
            "Run the whole study of the seed: an EF dynamic simulation of one cycle (the baseline), "
            "the surrogate build (Hammersley sampling, static analyses, reasonable-design-space "
            "screening, Kriging with cross-validation), the surrogate dynamic simulation, and the "
            "comparison. Writes DIR/report.json, DIR/report.md and DIR/figure1.png. Re-running "
            "with the same settings reuses finished stages."
        ),
    )
    p.add_argument("--out", required=True, type=Path, help="output folder")
    add_implant_arguments(p)
    p.add_argument("--profile", type=Path, default=None, help="load-profile CSV (default: built-in ISO 14243-1-like approximation)")
    p.add_argument("--restraint", default="iso2009", choices=("iso2009", "iso2002", "none"))
    p.add_argument("--cycles", type=int, default=1)
    p.add_argument("--candidates", type=int, default=None, help="Hammersley candidate points (default 5000)")
    p.add_argument("--initial", type=int, default=None, help="initial static analyses (default 500)")
    p.add_argument("--margin", type=float, default=None, help="reasonable-design-space margin (default 0.15)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: all cores)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address (e.g. tcp://host:8786)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def add_implant_arguments(p) -> None:
    """Implant and EF options shared by the sub-commands that build an EF model."""
    g = p.add_argument_group("implant and EF contact (default: built-in implant, UHMWPE)")
    g.add_argument("--femoral", type=Path, help="femoral-component surface STL")
    g.add_argument("--insert", type=Path, help="tibial-insert articular-surface STL")
    g.add_argument("--units", choices=("mm", "m"), help="units of the STL files (required with them)")
    g.add_argument("--seat", action="store_true", help="seat the femoral component on the insert at full extension and use that as pose zero")
    g.add_argument("--mirror", action="store_true", help="mirror a left implant to a right one (z -> -z)")
    g.add_argument("--grid", default="63x35", help="EF elements per compartment, AP x ML (default 63x35)")
    g.add_argument("--modulus-mpa", type=float, default=None, help="insert elastic modulus E (MPa, default 463)")
    g.add_argument("--poisson", type=float, default=None, help="insert Poisson ratio (default 0.46)")
    g.add_argument("--thickness-mm", type=float, default=None, help="elastic layer thickness h (mm)")
    g.add_argument("--law", choices=("linear", "nonlinear"), default=None, help="EF pressure law")


def contact_spec_from_args(args):
    """The :class:`kneesim.contact.spec.ContactSpec` the implant/EF options describe."""
    from kneesim.cli.main import CliError
    from kneesim.contact.spec import ContactSpec, ImplantSpec

    if (args.femoral is None) != (args.insert is None):
        raise CliError("--femoral and --insert must be given together")
    if args.femoral is not None:
        if args.units is None:
            raise CliError("--units mm|m is required with --femoral/--insert (no unit is guessed)")
        for opt, path in (("--femoral", args.femoral), ("--insert", args.insert)):
            if not Path(path).is_file():
                raise CliError(f"{opt}: file not found: {path}")
        implant = ImplantSpec(kind="files", femoral=str(Path(args.femoral).resolve()),
                              insert=str(Path(args.insert).resolve()), units=args.units,
                              seat=args.seat, mirror=args.mirror)
    else:
        implant = ImplantSpec()
    try:
        n, m = (int(v) for v in str(args.grid).lower().split("x"))
        if n < 1 or m < 1:
            raise ValueError
    except ValueError:
        raise CliError(f"--grid must look like 63x35 (elements AP x ML per compartment), got {args.grid!r}") from None
    ef = {k: v for k, v in (("modulus_mpa", args.modulus_mpa), ("poisson", args.poisson),
                            ("thickness_mm", args.thickness_mm), ("law", args.law)) if v is not None}
    return ContactSpec(implant=implant, ef=ef, grid=(n, m))


def run(args) -> int:
    from kneesim.cli.main import CliError
    from kneesim.study.reproduce import StudySettings, reproduce

    if args.profile is not None and not args.profile.is_file():
        raise CliError(f"--profile: file not found: {args.profile}")
    build = {k: v for k, v in (("n_candidates", args.candidates), ("n_initial", args.initial),
                               ("margin", args.margin), ("seed", args.seed)) if v is not None}
    settings = StudySettings(
        contact=contact_spec_from_args(args),
        profile_csv=str(args.profile.resolve()) if args.profile else None,
        restraint=args.restraint,
        cycles=args.cycles,
        build=build,
    )
    try:
        report = reproduce(args.out, settings, workers=args.workers, scheduler=args.scheduler,
                           progress=not args.quiet)
    except (ValueError, RuntimeError) as exc:
        raise CliError(str(exc)) from exc
    check = report["seed_bounds"]["check"]
    print(json.dumps({"rmse": report["rmse"], "mae": report["mae"], "cpu_s": report["cpu_s"],
                      "speedup": round(report["speedup"], 1), "all_seed_bounds_met": check["all_met"]},
                     indent=2))
    print(f"report: {Path(args.out) / 'report.md'}  figure: {Path(args.out) / 'figure1.png'}")
    return 0
