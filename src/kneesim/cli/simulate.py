"""``kneesim simulate``: one dynamic simulation of the Stanmore simulator into a folder.

Writes DIR/trajectory.csv, summary.json, motion.mot, trajectory.png (kneesim.dynamics.output)
and DIR/machine.csv (the machine coordinates of the same samples), all at once when they are
complete (kneesim.dynamics.run_folder): an interrupted run (Ctrl-C: exit 130) leaves DIR as it
was. A diverged run still writes its files (summary.json status "diverged"), prints the message
and exits 1; set-up errors exit 2, before any work.
"""

from __future__ import annotations

import csv
from pathlib import Path

from kneesim.cli.main import CliError
from kneesim.cli.options import (FALLBACK_BLEND_HELP, add_implant_arguments, check_fallback_factor, contact_spec_from_args,
                                 given_implant_options)
from kneesim.cli.outputs import check_out, out_path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="dynamic simulation of the Stanmore knee simulator (EF or surrogate contact)",
        description=(
            "Forward dynamic simulation of the implant in a Stanmore knee simulator under a load "
            "profile (default: the built-in ISO 14243-1-like approximation, not the standard's "
            "table), from static equilibrium, with a stiff integrator. Writes DIR/trajectory.csv, "
            "summary.json, motion.mot, trajectory.png and machine.csv."
        ),
    )
    p.add_argument("--out", required=True, type=out_path, help="output folder")
    p.add_argument("--contact", choices=("ef", "surrogate"), default="ef", help="contact model (default ef)")
    p.add_argument("--surrogate", type=Path, default=None, help="surrogate model file (with --contact surrogate)")
    add_implant_arguments(p)
    p.add_argument("--fallback", type=float, default=None, metavar="FACTOR",
                   help="with --contact surrogate: queries whose error estimate exceeds FACTOR x half the seed "
                        "max-error bound (1: 7.5 N, 125 N·mm), or outside its training box, go to the EF model "
                        "the surrogate was built from (rebuilt from MODEL's recorded recipe); summary.json counts them")
    p.add_argument("--fallback-blend", type=float, default=None, metavar="FRACTION", help=FALLBACK_BLEND_HELP)
    p.add_argument("--profile", type=Path, default=None,
                   help="load-profile CSV (percent_cycle, flexion_deg, axial_force_N, ap_force_N, ie_torque_Nm)")
    p.add_argument("--restraint", default="iso2009", choices=("iso2009", "iso2002", "none"),
                   help="restraint springs (default iso2009: ISO 14243-1:2009 CR)")
    p.add_argument("--cycles", type=int, default=1, help="gait cycles to simulate (default 1)")
    p.add_argument("--solver", choices=("radau5", "BDF", "Radau", "LSODA"), default="radau5",
                   help="stiff integrator (default radau5: compiled Radau IIA; others: scipy)")
    p.add_argument("--rtol", type=float, default=None, help="relative tolerance (default 1e-4)")
    p.add_argument("--samples-per-cycle", type=int, default=201, help="output rows per cycle (>= 101, default 201)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _contact_model(args):
    if args.contact == "surrogate":
        ignored = given_implant_options(args)
        if ignored:
            raise CliError(f"{', '.join(ignored)}: implant/EF option(s) of the EF contact model; with "
                           "--contact surrogate the contact model is the surrogate MODEL, built from the implant "
                           "and EF settings recorded in MODEL/model.json, so they would be ignored: leave them "
                           "out (or use them with --contact ef)")
        if args.surrogate is None:
            raise CliError("--contact surrogate needs --surrogate MODEL")
        if not args.surrogate.exists():
            raise CliError(f"--surrogate: not found: {args.surrogate}")
        try:
            from kneesim.surrogate.model import load_surrogate
        except ImportError as exc:
            raise CliError(f"the surrogate contact model is not available in this installation ({exc})") from exc
        try:
            surrogate = load_surrogate(args.surrogate)
        except (OSError, ValueError) as exc:
            raise CliError(f"--surrogate {args.surrogate}: {exc}") from exc
        info = {"contact": "surrogate", "surrogate": str(args.surrogate)}
        if args.fallback is None:
            check_fallback_factor(None, args.fallback_blend)
            return surrogate, info
        model = _with_fallback(surrogate, args)
        return model, {**info, "fallback_factor": args.fallback, "fallback_blend": model.blend}
    if args.fallback is not None:
        raise CliError("--fallback is only used with --contact surrogate (it falls back from the surrogate to EF)")
    check_fallback_factor(None, args.fallback_blend)  # --fallback-blend alone: refused
    if args.surrogate is not None:
        raise CliError("--surrogate is only used with --contact surrogate")
    from kneesim.contact.spec import build_contact_model, build_implant

    spec = contact_spec_from_args(args)
    try:
        # the implant's provenance: axes (and whether the orientation check ran), flexion axis, seating
        return build_contact_model(spec), {"contact": "ef", "contact_spec": spec.to_dict(),
                                           "implant": build_implant(spec).provenance}
    except (OSError, ValueError) as exc:
        raise CliError(str(exc)) from exc


def _with_fallback(surrogate, args):
    """The surrogate with the EF fallback, EF rebuilt from the contact recipe in its model.json."""
    from kneesim.contact.spec import ContactSpec, build_contact_model
    from kneesim.surrogate.fallback import FallbackContactModel

    blend = check_fallback_factor(args.fallback, args.fallback_blend)
    recipe = surrogate.meta.get("contact")
    if not recipe:
        raise CliError(f"--fallback: {args.surrogate} records no EF contact recipe to fall back to "
                       "(rebuild it with this version's kneesim reproduce or build-surrogate)")
    try:
        ef = build_contact_model(ContactSpec.from_dict(recipe))
    except (OSError, ValueError) as exc:
        raise CliError(f"--fallback: the EF model recorded in {args.surrogate} cannot be rebuilt ({exc}); are "
                       "its mesh files still where they were?") from exc
    return FallbackContactModel(surrogate, ef, args.fallback, blend=blend)


def write_machine_csv(result, path) -> Path:
    """Write the machine coordinates of ``result``'s samples (columns ``MACHINE_COLUMNS``)."""
    from kneesim.dynamics.machine import MACHINE_COLUMNS, machine_coordinates

    path = Path(path)
    mc = machine_coordinates(result.pose) if len(result.time_s) else []
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(MACHINE_COLUMNS)
        for t, row in zip(result.time_s, mc):
            w.writerow([f"{t:.12g}"] + [f"{v:.12g}" for v in row])
    return path


def run(args) -> int:
    from kneesim.dynamics.result import MAX_OUTPUT_SAMPLES

    if args.cycles < 1:
        raise CliError(f"--cycles must be >= 1, got {args.cycles}")
    if args.samples_per_cycle < 101:
        raise CliError(f"--samples-per-cycle must be >= 101, got {args.samples_per_cycle}")
    n_rows = args.cycles * (args.samples_per_cycle - 1) + 1
    if n_rows > MAX_OUTPUT_SAMPLES:
        raise CliError(f"--cycles {args.cycles} x --samples-per-cycle {args.samples_per_cycle} = {n_rows} output "
                       f"rows, more than the limit of {MAX_OUTPUT_SAMPLES} (its tables would take gigabytes); "
                       "ask for fewer cycles or samples")
    check_out(args.out)  # before the imports below: ~2 s of numerical stack
    from kneesim.dynamics.profile import ProfileError, builtin_profile, load_profile_csv
    from kneesim.dynamics.restraints import restraint_by_name
    from kneesim.dynamics.run_folder import write_run
    from kneesim.dynamics.simulate import SimulationError, simulate

    if args.profile is not None:
        if not args.profile.is_file():
            raise CliError(f"--profile: file not found: {args.profile}")
        try:
            profile = load_profile_csv(args.profile)
        except ProfileError as exc:
            raise CliError(str(exc)) from exc
    else:
        profile = builtin_profile()
    restraint = restraint_by_name(args.restraint)
    model, contact_info = _contact_model(args)
    kwargs = {} if args.rtol is None else {"rtol": args.rtol}
    try:
        result = simulate(model, profile=profile, restraint=restraint, cycles=args.cycles,
                          solver=args.solver, samples_per_cycle=args.samples_per_cycle,
                          progress=not args.quiet, **kwargs)
    except SimulationError as exc:
        raise CliError(str(exc)) from exc
    extra = {"command": "simulate", **contact_info,
             "profile_csv": str(args.profile) if args.profile else None}
    checks = None
    if contact_info.get("contact") == "ef":  # the EF run's own physics (a surrogate has no pressures)
        import numpy as np

        from kneesim.study.plausibility import physical_checks

        rows = np.isfinite(result.time_s) & np.all(np.isfinite(result.pose), axis=1)
        checks = extra["physical_checks"] = physical_checks(model, result.time_s[rows], result.pose[rows])
    paths = write_run(result, args.out, extra_summary=extra,
                      extra_files={"machine.csv": lambda path: write_machine_csv(result, path)})
    print(f"{result.status}: {len(result.time_s)} samples, {result.cpu_s:.2f} s CPU, "
          f"{result.rhs_evaluations} contact evaluations ({result.solver}); wrote {paths['trajectory'].parent}")
    stats = result.settings.get("contact_model_statistics")
    if stats and "fallbacks" in stats:
        print(f"EF fallback: {stats['fallbacks']} of {stats['queries']} queries went to EF "
              f"({stats['fallbacks_above_tolerance']} above the tolerance, {stats['fallbacks_outside_box']} outside the box), "
              f"{stats.get('blended', 0)} blended EF into the surrogate's loads")
    if checks is not None:
        from kneesim.study.plausibility import failed_check_lines

        for line in failed_check_lines(checks):
            print(f"kneesim: {line}")
    if result.status != "ok":
        print(f"kneesim: {result.message}")
        return 1
    return 0
