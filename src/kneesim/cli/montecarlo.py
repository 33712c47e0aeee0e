"""``kneesim montecarlo``: a Monte Carlo / sensitivity study of many simulations with the
surrogate (kneesim.study.montecarlo; docs/montecarlo.md)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from kneesim.cli.options import add_implant_arguments, contact_spec_from_args


def add_parser(subparsers) -> None:
    from kneesim.study.variables import help_table

    p = subparsers.add_parser(
        "montecarlo",
        help="Monte Carlo and sensitivity study: many surrogate simulations with varied inputs",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Run N simulations of the Stanmore simulator with the inputs given by --vary drawn\n"
            "uniformly from their ranges, with the Kriging surrogate contact model. Without\n"
            "--surrogate, a surrogate whose design space spans the variation is built first (EF\n"
            "baselines at the centre and extremes of the variation, then the surrogate build) and\n"
            "reused on a re-run. Writes DIR/samples.csv, trajectories.npz, summary.json (with\n"
            "first- and total-order sensitivity indices from SALib), envelopes.png and\n"
            "sensitivity.png. An interrupted study continues from its finished chunks of samples.\n"
            "With --wear, each sample's Archard wear rate of one cycle on the unworn insert\n"
            "(wear_rate_mm3_per_Mc, mm^3 per million cycles) is one more output: EF element pressures\n"
            "at --wear-samples of the sample's poses, wear coefficient --wear-coefficient."
        ),
        epilog="variables for --vary NAME=LOW:HIGH (unit in brackets):\n" + help_table() + (
            "\n\nsampling: sobol (default) = SALib's Saltelli/Sobol' design, N rounded down to a multiple\n"
            "of D + 2, Sobol' indices; lhs / random = given-data indices (enhanced HDMR from 300\n"
            "successful samples, else RBD-FAST first order only)."),
    )
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--n", type=int, default=1000, help="number of simulations (default 1000)")
    p.add_argument("--vary", action="append", default=[], metavar="NAME=LOW:HIGH",
                   help="a varied input and its range (repeat for several; names below)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sample design (default 0)")
    p.add_argument("--sampling", choices=("sobol", "lhs", "random"), default="sobol",
                   help="sample design (default sobol; see below)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None, help="local worker processes (default: all cores; 1 = this process)")
    where.add_argument("--scheduler", default=None,
                       help="Dask scheduler address (e.g. tcp://127.0.0.1:8786); its workers must see DIR")
    p.add_argument("--surrogate", type=Path, default=None,
                   help="use this surrogate model folder (warns if the variation leaves its design space)")
    p.add_argument("--ef-check", type=int, default=0, metavar="K",
                   help="re-run K samples with EF and report each one's RMSE per degree of freedom")
    p.add_argument("--wear", action="store_true",
                   help="add each sample's wear rate, wear_rate_mm3_per_Mc [mm^3 per million cycles]: Archard wear "
                        "of one cycle on the unworn insert from EF element pressures at the sample's poses")
    p.add_argument("--wear-coefficient", type=float, default=None, metavar="K",
                   help="with --wear: Archard wear coefficient K [mm^3/(N m)] (default 1e-7, docs/wear.md)")
    p.add_argument("--wear-samples", type=int, default=None, metavar="N",
                   help="with --wear: poses per cycle at which the EF pressures are evaluated (default 101: every "
                        "second of the 201 samples per cycle)")
    add_implant_arguments(p)
    p.add_argument("--profile", type=Path, default=None,
                   help="load-profile CSV (default: built-in ISO 14243-1-like approximation)")
    p.add_argument("--restraint", default="iso2009", choices=("iso2009", "iso2002", "none"),
                   help="restraint springs (default iso2009: ISO 14243-1:2009 CR)")
    p.add_argument("--candidates", type=int, default=None, help="surrogate build: Hammersley candidates (default 5000)")
    p.add_argument("--initial", type=int, default=None, help="surrogate build: initial static analyses (default 500)")
    p.add_argument("--chunk-size", type=int, default=None, help="samples per task (default: 1/16 of the samples, at most 50; keep it when resuming)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def _contact(args, surrogate_dir):
    """The EF ContactSpec: the options; with --surrogate and no implant options, the model's own."""
    from kneesim.cli.main import CliError
    from kneesim.contact.spec import ContactSpec

    spec = contact_spec_from_args(args)
    if surrogate_dir is None:
        return spec
    try:
        doc = json.loads((surrogate_dir / "model.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CliError(f"--surrogate {surrogate_dir}: cannot read model.json ({exc})") from None
    recorded = doc.get("contact") if isinstance(doc, dict) else None
    if not isinstance(recorded, dict):
        return spec
    recorded = ContactSpec.from_dict(recorded)
    if spec.key() == ContactSpec().key():
        return recorded
    if spec.key() != recorded.key():
        print(f"kneesim: warning: the implant/EF options differ from the contact model recorded in "
              f"{surrogate_dir / 'model.json'}; the EF check and nominal curve use the options")
    return spec


def run(args) -> int:
    from kneesim.cli.main import CliError
    from kneesim.study.montecarlo import MonteCarloError, MonteCarloSettings, run_montecarlo
    from kneesim.study.variables import Variation, VariationError

    if args.n < 1:
        raise CliError(f"--n must be >= 1, got {args.n}")
    if args.ef_check < 0:
        raise CliError(f"--ef-check must be >= 0, got {args.ef_check}")
    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers must be >= 1, got {args.workers}")
    if args.chunk_size is not None and args.chunk_size < 1:
        raise CliError(f"--chunk-size must be >= 1, got {args.chunk_size}")
    if not args.wear and (args.wear_coefficient is not None or args.wear_samples is not None):
        raise CliError("--wear-coefficient and --wear-samples need --wear")
    if args.wear_coefficient is not None and not (math.isfinite(args.wear_coefficient) and args.wear_coefficient >= 0):
        raise CliError(f"--wear-coefficient must be a finite number >= 0 mm^3/(N m), got {args.wear_coefficient}")
    if args.wear_samples is not None and args.wear_samples < 2:
        raise CliError(f"--wear-samples must be >= 2 (poses per cycle), got {args.wear_samples}")
    if args.profile is not None and not args.profile.is_file():
        raise CliError(f"--profile: file not found: {args.profile}")
    if args.surrogate is not None and not (args.surrogate / "model.json").is_file():
        raise CliError(f"--surrogate: {args.surrogate / 'model.json'} not found (is {args.surrogate} a model folder "
                       "written by kneesim build-surrogate or reproduce?)")
    if not args.vary:
        raise CliError("nothing to vary: give --vary NAME=LOW:HIGH at least once (kneesim montecarlo --help lists the names)")
    try:
        variations = tuple(Variation.parse(v) for v in args.vary)
    except VariationError as exc:
        raise CliError(str(exc)) from None
    if args.profile is not None:
        from kneesim.dynamics.profile import ProfileError, load_profile_csv

        try:
            load_profile_csv(args.profile)
        except ProfileError as exc:
            raise CliError(str(exc)) from None
    wear = {"wear": args.wear}
    if args.wear_coefficient is not None:
        wear["wear_coefficient_mm3_per_Nm"] = args.wear_coefficient
    if args.wear_samples is not None:
        wear["wear_samples"] = args.wear_samples
    build = {k: v for k, v in (("n_candidates", args.candidates), ("n_initial", args.initial)) if v is not None}
    if "n_candidates" in build and "n_initial" not in build:
        build["n_initial"] = min(500, build["n_candidates"])
    try:
        settings = MonteCarloSettings(
            variations=variations, n=args.n, seed=args.seed, sampling=args.sampling,
            contact=_contact(args, args.surrogate),
            profile_csv=str(args.profile.resolve()) if args.profile else None,
            restraint=args.restraint, build=build, ef_check=args.ef_check, **wear)
        summary = run_montecarlo(args.out, settings, model=args.surrogate, workers=args.workers,
                                 scheduler=args.scheduler, chunk_size=args.chunk_size, progress=not args.quiet)
    except (MonteCarloError, ValueError, ConnectionError) as exc:
        raise CliError(str(exc)) from None
    brief = {k: summary[k] for k in ("n", "n_ok", "n_failed", "wall_s", "simulation_phase_s", "simulations_per_s",
                                     "cpu_s_per_simulation")}
    bounds = summary.get("ef_check_bounds")
    if bounds:
        brief["ef_check_worst_rmse"] = {k: {"worst": v["worst"], "seed_bound": v["seed_bound"], "meets": v["meets"]}
                                        for k, v in bounds.items() if k != "all_met"}
        brief["ef_check_all_met"] = bounds["all_met"]
    if summary.get("wear"):
        w = summary["wear"]
        brief["wear_rate_mm3_per_Mc"] = {k: w[k] for k in ("median", "p5", "p95")}
        brief["wear_rate_mm3_per_Mc"]["nominal_ef"] = w["nominal_ef"]["wear_rate_mm3_per_Mc"]
    print(json.dumps(brief, indent=2))
    print(f"outputs: {args.out}/samples.csv, summary.json, trajectories.npz, envelopes.png, sensitivity.png")
    return 0
