"""Command-line options shared by the sub-commands that build an EF contact model."""

from __future__ import annotations

from pathlib import Path

from kneesim.cli.main import CliError


def add_implant_arguments(p) -> None:
    """Implant and EF options shared by the sub-commands that build an EF model."""
    g = p.add_argument_group("implant and EF contact (default: built-in implant, UHMWPE)")
    g.add_argument("--variant", default=None, metavar="NAME", help=(
        "a built-in parametric design instead of the default CR one: cr, ultracongruent, flat (flat-on-flat) "
        "or medial-pivot (docs/geometry.md, 'Design variants')"))
    g.add_argument("--femoral", type=Path, help="femoral-component surface STL")
    g.add_argument("--insert", type=Path, help="tibial-insert articular-surface STL")
    g.add_argument("--units", choices=("mm", "m"), help="units of the STL files (required with them)")
    g.add_argument("--seat", action="store_true", help="seat the femoral component on the insert at full extension and use that as pose zero")
    g.add_argument("--mirror", action="store_true", help="mirror a left implant to a right one (z -> -z)")
    g.add_argument("--axes", metavar="SPEC", help=(
        "the files' axes: for kneesim's x (anterior), y (superior), z (lateral) in that order, the signed "
        "file axis it is, e.g. -x,+y,-z (the shared DM pair) or +y,+z,+x (a z-up export with x medial-lateral "
        "and y anterior); default: the files are in kneesim's axes. Checked against the meshes' anatomy"))
    g.add_argument("--skip-orientation-check", action="store_true", help=(
        "use --axes even where the meshes' anatomy seems to contradict them (an exotic design); recorded in the outputs"))
    g.add_argument("--flexion-axis-mm", metavar="X,Y", default=None, help=(
        "the femoral component's flexion axis (the simulator's), in kneesim's axes of the femoral file, mm; "
        "'auto' (default: the centre of the posterior condylar arcs) or 'file' (the file's origin)"))
    g.add_argument("--grid", default=None, help="EF elements per compartment, AP x ML (default 63x35)")
    g.add_argument("--modulus-mpa", type=float, default=None, help="insert elastic modulus E (MPa, default 463)")
    g.add_argument("--poisson", type=float, default=None, help="insert Poisson ratio (default 0.46)")
    g.add_argument("--thickness-mm", type=float, default=None, help="elastic layer thickness h (mm)")
    g.add_argument("--law", choices=("linear", "nonlinear"), default=None, help="EF pressure law")


def contact_spec_from_args(args):
    """The :class:`kneesim.contact.spec.ContactSpec` the implant/EF options describe."""
    from kneesim.contact.spec import ContactSpec, ImplantSpec

    if (args.femoral is None) != (args.insert is None):
        raise CliError("--femoral and --insert must be given together")
    if args.variant is not None and args.femoral is not None:
        raise CliError("--variant names a built-in design; it cannot be combined with --femoral/--insert")
    if args.femoral is not None:
        if args.units is None:
            raise CliError("--units mm|m is required with --femoral/--insert (no unit is guessed)")
        for opt, path in (("--femoral", args.femoral), ("--insert", args.insert)):
            if not Path(path).is_file():
                raise CliError(f"{opt}: file not found: {path}")
        axes = args.axes
        if axes is not None:
            from kneesim.geometry.axes import AxesError, format_axes, parse_axes

            try:
                axes = format_axes(parse_axes(axes))
            except AxesError as exc:
                raise CliError(f"--axes: {exc}") from None
        implant = ImplantSpec(kind="files", femoral=str(Path(args.femoral).resolve()),
                              insert=str(Path(args.insert).resolve()), units=args.units,
                              seat=args.seat, mirror=args.mirror, axes=axes,
                              check_orientation=not args.skip_orientation_check,
                              flexion_axis=_flexion_axis_arg(args.flexion_axis_mm))
    else:
        for opt, given in (("--axes", args.axes is not None), ("--skip-orientation-check", args.skip_orientation_check),
                           ("--flexion-axis-mm", args.flexion_axis_mm is not None), ("--seat", args.seat),
                           ("--mirror", args.mirror)):
            if given:
                raise CliError(f"{opt} applies to meshes read from files (--femoral/--insert); the built-in "
                               "implant is generated in kneesim's axes, seated, with its origin on the flexion axis")
        implant = ImplantSpec()
        if args.variant is not None:
            from kneesim.geometry.parametric import VARIANTS

            if args.variant not in VARIANTS:
                raise CliError(f"--variant {args.variant!r}: unknown design; choose one of {', '.join(VARIANTS)}")
            implant = ImplantSpec(params=dict(VARIANTS[args.variant]))
    from kneesim.geometry.grid import MAX_ELEMENTS_PER_COMPARTMENT

    grid = "63x35" if args.grid is None else args.grid
    try:
        n, m = (int(v) for v in str(grid).lower().split("x"))
        if n < 1 or m < 1:
            raise ValueError
    except ValueError:
        raise CliError(f"--grid must look like 63x35 (elements AP x ML per compartment), got {grid!r}") from None
    if n * m > MAX_ELEMENTS_PER_COMPARTMENT:
        raise CliError(f"--grid {grid}: {n * m} elements per compartment, more than the limit of "
                       f"{MAX_ELEMENTS_PER_COMPARTMENT} (the study used 63x35 = 2205)")
    ef = {k: v for k, v in (("modulus_mpa", args.modulus_mpa), ("poisson", args.poisson),
                            ("thickness_mm", args.thickness_mm), ("law", args.law)) if v is not None}
    try:  # the recipe validates the EF parameters as it resolves them
        return ContactSpec(implant=implant, ef=ef, grid=(n, m))
    except ValueError as exc:
        raise CliError(f"EF material: {exc}") from None


def _flexion_axis_arg(text):
    """``--flexion-axis-mm`` -> "auto", "file" or (x, y) mm."""
    if text is None or str(text).strip().lower() in ("auto", "file"):
        return "auto" if text is None else str(text).strip().lower()
    parts = str(text).split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        x, y = (float(v) for v in parts)
        if not (abs(x) < 1e3 and abs(y) < 1e3):
            raise ValueError
    except ValueError:
        raise CliError(f"--flexion-axis-mm must be X,Y in mm (e.g. -10.7,-10.3), 'auto' or 'file'; got {text!r}") from None
    return (x, y)


# dest of every option add_implant_arguments adds (None / False when not given)
IMPLANT_OPTIONS = ("variant", "femoral", "insert", "units", "axes", "seat", "mirror", "skip_orientation_check",
                   "flexion_axis_mm", "grid", "modulus_mpa", "poisson", "thickness_mm", "law")


def given_implant_options(args) -> list[str]:
    """The implant/EF options given on the command line, as ``--flag`` names."""
    return ["--" + k.replace("_", "-") for k in IMPLANT_OPTIONS if getattr(args, k) not in (None, False)]


def check_fallback_factor(factor: float | None, blend: float | None = None) -> float | None:
    """CliError unless ``--fallback FACTOR`` is a valid tolerance factor and ``--fallback-blend``
    (None: not given) a valid blend given with it (:func:`kneesim.surrogate.fallback.fallback_tolerance`,
    ``fallback_blend``: one check for every command). Returns the blend to use (None without
    --fallback)."""
    if factor is None:
        if blend is not None:
            raise CliError("--fallback-blend is only used with --fallback")
        return None
    from kneesim.surrogate.fallback import DEFAULT_BLEND, fallback_blend, fallback_tolerance  # numpy: only when asked

    try:
        fallback_tolerance(factor)
    except ValueError as exc:
        raise CliError(f"--fallback {factor}: {exc} (e.g. 1)") from exc
    try:
        return fallback_blend(DEFAULT_BLEND if blend is None else blend)
    except ValueError as exc:
        raise CliError(f"--fallback-blend {blend}: {exc} (e.g. {DEFAULT_BLEND})") from exc


FALLBACK_BLEND_HELP = ("with --fallback: from this fraction of the tolerance up to it, EF's loads are blended into "
                       "the surrogate's by a smoothstep, so that the switch puts no step in the loads (default 0.5; "
                       "1: a hard switch)")
