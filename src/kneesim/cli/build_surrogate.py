"""``kneesim build-surrogate``: build a Kriging surrogate contact model from an EF simulation folder.

The contact model is the one recorded in ``SIMDIR/summary.json`` (``settings.contact`` or
``contact_spec``, a ContactSpec dict), unless implant/EF options are given; if the summary records none, options (or
``--builtin``) must say which model the simulation used.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from kneesim.cli.main import CliError
from kneesim.cli.options import add_implant_arguments, contact_spec_from_args, given_implant_options
from kneesim.cli.outputs import check_out, out_path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "build-surrogate",
        help="build a Kriging surrogate contact model from an EF dynamic simulation",
        description=(
            "Sample the design space of an EF simulation (Hammersley), run static analyses, screen "
            "with the reasonable-design-space test, fit Kriging models with cross-validation, and "
            "write MODEL/model.json, MODEL/arrays.npz and MODEL/build_report.json. An interrupted "
            "build resumes from MODEL/static_store.jsonl."
        ),
    )
    p.add_argument("--from", dest="sim_dir", required=True, type=Path,
                   help="simulation folder (trajectory.csv, summary.json) of the EF baseline")
    p.add_argument("--out", required=True, type=out_path, help="model folder to write")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: all cores; 1 = this process)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address (e.g. tcp://127.0.0.1:8786)")
    p.add_argument("--candidates", type=int, default=5000, help="Hammersley candidate points (default 5000)")
    p.add_argument("--initial", type=int, default=500, help="initial static analyses (default 500)")
    p.add_argument("--margin", type=float, default=0.15, help="screening margin, fraction of each baseline range (default 0.15)")
    p.add_argument("--seed", type=int, default=0, help="Kriging multi-start seed (default 0)")
    p.add_argument("--pipeline", choices=("two-stage", "direct"), default=None,
                   help="the surrogate's load pipeline: 'two-stage' (the study's) or 'direct' (all six loads of "
                        "the pose, one Kriging stage per evaluation; docs/surrogate.md, 'Pipelines'); default: "
                        "two-stage (this command does not refine, and the direct pipeline needs the refinement's "
                        "points near the path)")
    p.add_argument("--builtin", action="store_true",
                   help="use the built-in implant (with the EF options) when summary.json records no contact model")
    add_implant_arguments(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def _options_given(args) -> bool:
    return args.builtin or bool(given_implant_options(args))


def recorded_contact(summary: dict) -> dict | None:
    """The ContactSpec dict a simulation summary records: ``settings.contact``, or the top-level
    ``contact_spec`` (or ``contact`` when it is a dict); None if it records none."""
    settings = summary.get("settings") if isinstance(summary.get("settings"), dict) else {}
    for value in (settings.get("contact"), summary.get("contact_spec"), summary.get("contact")):
        if isinstance(value, dict):
            return value
    return None


def resolve_contact(args, summary: dict, summary_path: Path):
    """The ContactSpec to build from: explicit options, else summary.json's settings.contact."""
    from kneesim.contact.spec import ContactSpec

    recorded = recorded_contact(summary)
    if _options_given(args):
        spec = contact_spec_from_args(args)
        if recorded is not None and ContactSpec.from_dict(recorded).key() != spec.key():
            print(f"kneesim: warning: the implant/EF options differ from the contact model recorded in {summary_path}")
        return spec
    if recorded is None:
        raise CliError(f"{summary_path} does not record the contact model (settings.contact); give the "
                       "implant/EF options the simulation used, or --builtin for the built-in implant")
    try:
        return ContactSpec.from_dict(recorded)
    except ValueError as exc:
        raise CliError(f"{summary_path}: settings.contact: {exc}") from exc


def run(args) -> int:
    if args.workers is not None and args.scheduler:
        raise CliError("--workers is for local processes; with --scheduler the Dask cluster's workers run "
                       "the analyses, so it would be ignored: leave it out")
    if args.builtin and args.femoral is not None:
        raise CliError("--builtin (the built-in implant) and --femoral/--insert name two implants; with the "
                       "files given --builtin would be ignored: leave one out")
    check_out(args.out)  # before the imports below: ~2 s of numerical stack
    from kneesim.dynamics.run_folder import RunFolderError, read_run
    from kneesim.surrogate.build import BuildSettings, build_surrogate
    from kneesim.surrogate.executors import make_executor

    sim_dir = Path(args.sim_dir)
    try:
        settings = BuildSettings(n_candidates=args.candidates, n_initial=args.initial, margin=args.margin,
                                 seed=args.seed, workers=args.workers,
                                 **({} if args.pipeline is None else {"pipeline": args.pipeline}))
        baseline, summary = read_run(sim_dir)  # only a finished run (status ok) is a baseline
    except RunFolderError as exc:
        raise CliError(f"--from: {exc}") from None
    except ValueError as exc:
        raise CliError(str(exc)) from None
    spec = resolve_contact(args, summary, sim_dir / "summary.json")
    try:
        with make_executor(args.workers, args.scheduler) as executor:
            _, report = build_surrogate(baseline, spec, args.out, settings=settings, executor=executor,
                                        progress=not args.quiet)
    except (ValueError, RuntimeError, ConnectionError) as exc:
        raise CliError(str(exc)) from exc
    except KeyboardInterrupt:
        print(f"\nkneesim: the finished static analyses are kept in {Path(args.out) / 'static_store.jsonl'}; "
              "the same command resumes from them", file=sys.stderr)
        raise
    keys = ("n_candidates", "n_initial", "n_screened_kept", "n_accepted", "n_failed", "build_s", "static_analyses_s")
    print(json.dumps({k: report[k] for k in keys} | {"chosen": report["chosen"]}, indent=2))
    print(f"model: {args.out}")
    return 0
