"""The whole study in one call: EF simulation -> surrogate build -> surrogate simulation ->
comparison, report and figure. Each stage lands in its own sub-folder of the output folder with
a ``stage.json`` recording the settings that made it; a second run with the same settings reuses
finished stages (and says so), so an interrupted study resumes. The surrogate build resumes
from its own store of static analyses.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from kneesim._output_dir import staged_output
from kneesim.contact.spec import ContactSpec, ImplantSpec, build_contact_model
from kneesim.study.bounds import SEED_BOUNDS, check_against_seed, figure_ratios
from kneesim.dynamics.compare import compare
from kneesim.study.error_estimate import surrogate_ef_check, write_ef_check
from kneesim.study.figure import plot_figure1
from kneesim.study.plausibility import physical_checks
from kneesim.study.report import write_report_json, write_report_md
from kneesim.study.timing import simulation_cpu
from kneesim.surrogate.fallback import DEFAULT_BLEND, fallback_blend
from kneesim.surrogate.targets import LOAD_NAMES
from kneesim.versions import package_versions

STAGES = ("ef_simulation", "surrogate_build", "surrogate_simulation")
TIMING_ROUNDS = 3  # rounds of kneesim.study.timing.simulation_cpu


@dataclass(frozen=True)
class StudySettings:
    """Everything that defines a study (parallelism excluded: it does not change results).

    contact: the EF model (implant, EF parameters, grid). profile_csv: a load-profile CSV or None
    for the built-in ISO 14243-1-like approximation. restraint: ``iso2009`` | ``iso2002`` |
    ``none``. simulation: keyword arguments of :func:`kneesim.dynamics.simulate.simulate`
    (solver, tolerances, samples per cycle). build: fields of
    :class:`kneesim.surrogate.build.BuildSettings`. fallback_tolerance: None (default), or run a
    further surrogate simulation with the EF fallback (:class:`kneesim.surrogate.fallback.FallbackContactModel`)
    at this factor (-) on half the seed max-error bound per load (:func:`kneesim.surrogate.fallback.fallback_tolerance`),
    reported beside the plain one; fallback_blend: where that run starts blending EF into the
    surrogate's loads, as a fraction (-) of the tolerance (0.5; 1: a hard switch).
    sensitivity_fraction: rerun the EF baseline with each load
    offset by this fraction of its seed RMSE bound and report how much of each seed bound that
    alone uses (:mod:`kneesim.study.baseline_sensitivity`: six more EF cycles); None: skip.
    sensitivity_grid_factor: with it, also rerun the baseline with the EF grid's elements per
    compartment multiplied by about this factor (2: 63x35 -> 89x49) - the EF model's own
    discretisation error in the seed's figures; None: not.
    """

    contact: ContactSpec = field(default_factory=ContactSpec)
    profile_csv: str | None = None
    restraint: str = "iso2009"
    cycles: int = 1
    simulation: dict = field(default_factory=dict)
    build: dict = field(default_factory=dict)
    fallback_tolerance: float | None = None
    fallback_blend: float = DEFAULT_BLEND
    sensitivity_fraction: float | None = 0.1
    sensitivity_grid_factor: float | None = 2.0

    def __post_init__(self):
        fallback_blend(self.fallback_blend)
        f = self.sensitivity_fraction
        if f is not None and not (0.0 < f < 1.0):
            raise ValueError(f"StudySettings.sensitivity_fraction must be in (0, 1) or None, got {f!r}")
        g = self.sensitivity_grid_factor
        if g is not None and not (np.isfinite(g) and g > 1.0):
            raise ValueError(f"StudySettings.sensitivity_grid_factor must be > 1 or None, got {g!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["contact"] = self.contact.to_dict()
        return d

    def stage_key(self, stage: str) -> str:
        """A hash of the settings a stage depends on (later stages depend on earlier ones)."""
        from kneesim.surrogate.build import BuildSettings

        d = self.to_dict()
        # the build as it resolves (defaults filled in): a changed default rebuilds, not reuses
        d["build"] = BuildSettings(**self.build).to_dict()
        parts = {"ef_simulation": ["contact", "profile_csv", "restraint", "cycles", "simulation"]}
        parts["surrogate_build"] = parts["ef_simulation"] + ["build"]
        parts["surrogate_simulation"] = parts["surrogate_build"]
        parts["fallback_simulation"] = parts["surrogate_build"] + ["fallback_tolerance", "fallback_blend"]
        parts["ef_sensitivity"] = parts["ef_simulation"] + ["sensitivity_fraction", "sensitivity_grid_factor"]
        blob = json.dumps({k: d[k] for k in parts[stage]}, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _log(msg: str, progress: bool) -> None:
    if progress:
        print(f"[kneesim reproduce] {msg}", flush=True)


def _stage_done(stage_dir: Path, key: str) -> bool:
    marker = stage_dir / "stage.json"
    if not marker.exists():
        return False
    try:
        info = json.loads(marker.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return info.get("key") == key and info.get("status") == "done"


def _write_json(path: Path, doc: dict) -> None:
    """``doc`` to ``path`` whole or not at all (written beside it, then renamed)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(path)


def _mark_done(stage_dir: Path, key: str, extra: dict) -> None:
    info = {"key": key, "status": "done", "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S"), **extra}
    _write_json(stage_dir / "stage.json", info)


def _simulation_stage(label: str, stage_dir: Path, key: str, contact_model, run: dict,
                      progress: bool, extra_summary: dict, reused: list, must_finish: bool = True):
    """Run one simulation stage (``run``: :func:`_simulation_run_kwargs`) into ``stage_dir`` - or
    reuse its finished run - and return (SimulationResult, summary dict). Surrogate query counts
    (from the compiled right-hand side) go into the summary (the simulator warns about out-of-box
    queries once, at its end). A run that stops early (diverged, solver failure) raises if
    ``must_finish`` (the EF baseline: without it there is no study); otherwise its outputs up to
    the stop are kept, the stage counts as done (the run is deterministic) and the caller reports
    the stop."""
    from kneesim.dynamics.run_folder import read_run, write_run
    from kneesim.dynamics.simulate import simulate

    # the baseline must have finished; a stopped surrogate run is a result the report states
    accept = ("ok",) if must_finish else ("ok", "diverged")
    if _stage_done(stage_dir, key):
        _log(f"{label}: reusing the finished run in {stage_dir}", progress)
        reused.append(stage_dir.name)
        return read_run(stage_dir, accept)
    _log(label, progress)
    result = simulate(contact_model, progress=progress, **run)
    counts = {"out_of_box_queries": result.settings.get("surrogate_out_of_box"),
              "surrogate_queries": result.settings.get("surrogate_queries")}
    (stage_dir / "stage.json").unlink(missing_ok=True)  # the folder no longer holds that finished run
    write_run(result, stage_dir, extra_summary={**extra_summary, **counts})
    if result.status != "ok" and must_finish:
        raise RuntimeError(f"simulation in {stage_dir} did not finish: {result.message}")
    if result.status != "ok":
        _log(f"{label} stopped early: {result.message}", progress)
    _mark_done(stage_dir, key, {"cpu_s": result.cpu_s, "simulation_status": result.status})
    # Go on with the result as written (12 significant digits), exactly as a resumed run reads
    # it: the baseline defines the design space, which the static-analysis store's fingerprint
    # includes, so a build interrupted in a first run must see the same numbers in the second.
    return read_run(stage_dir, accept)


def _simulation_run_kwargs(settings: StudySettings) -> dict:
    """Keyword arguments of :func:`kneesim.dynamics.simulate.simulate` for ``settings`` (the
    load profile read here, once per study)."""
    from kneesim.dynamics.profile import builtin_profile, load_profile_csv
    from kneesim.dynamics.restraints import restraint_by_name

    profile = load_profile_csv(settings.profile_csv) if settings.profile_csv else builtin_profile()
    return dict(profile=profile, restraint=restraint_by_name(settings.restraint),
                cycles=settings.cycles, **settings.simulation)


def reproduce(
    out_dir: Path,
    settings: StudySettings = StudySettings(),
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
) -> dict:
    """Run (or resume) the study into ``out_dir``; return the report dict (also written to
    ``out_dir/report.json``, ``report.md`` and ``figure1.png``)."""
    from kneesim.surrogate.build import BuildSettings, build_surrogate
    from kneesim.surrogate.executors import make_executor
    from kneesim.surrogate.model import load_surrogate

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "settings.json").write_text(json.dumps(settings.to_dict(), indent=2, default=str))
    reused: list[str] = []
    t_start = time.perf_counter()
    ef_model = build_contact_model(settings.contact)
    run = _simulation_run_kwargs(settings)
    summary_extra = {"contact": settings.contact.to_dict()}

    # 1. EF dynamic simulation (the baseline; it also defines the design space)
    ef_result, ef_summary = _simulation_stage(
        "stage 1/4 EF simulation", out_dir / "ef_simulation", settings.stage_key("ef_simulation"),
        ef_model, run, progress, {**summary_extra, "contact_model": "ef"}, reused)

    # 1b. how much of each seed bound a small load error alone uses on this implant
    sensitivity = None
    if settings.sensitivity_fraction is not None:
        sensitivity = _sensitivity_stage(out_dir / "ef_sensitivity", settings, ef_model, ef_result, run, progress,
                                         reused)

    # 2. surrogate build
    model_dir, key = out_dir / "surrogate_model", settings.stage_key("surrogate_build")
    if _stage_done(model_dir, key):
        _log("stage 2/4 surrogate build: reusing the finished model in " + str(model_dir), progress)
        surrogate = load_surrogate(model_dir)
        build_report = json.loads((model_dir / "build_report.json").read_text())
        reused.append("surrogate_build")
    else:
        _log("stage 2/4 surrogate build (static analyses, screening, Kriging)", progress)
        build_settings = BuildSettings(**settings.build)
        with make_executor(workers, scheduler) as executor:
            surrogate, build_report = build_surrogate(
                ef_result, settings.contact, model_dir, settings=build_settings,
                executor=executor, progress=progress, runs=[run],
            )
        _mark_done(model_dir, key, {"build_s": build_report.get("build_s")})

    # 3. surrogate dynamic simulation, same profile and solver settings
    sur_result, sur_summary = _simulation_stage(
        "stage 3/4 surrogate simulation", out_dir / "surrogate_simulation",
        settings.stage_key("surrogate_simulation"), surrogate, run, progress,
        {**summary_extra, "contact_model": "surrogate"}, reused, must_finish=False)
    complete = sur_result.status == "ok"
    fallback = None
    if settings.fallback_tolerance is not None:
        from kneesim.surrogate.fallback import FallbackContactModel

        fallback = FallbackContactModel(surrogate, ef_model, settings.fallback_tolerance, blend=settings.fallback_blend)
        fb_result, fb_summary = _simulation_stage(
            "stage 3b/4 surrogate simulation with the EF fallback", out_dir / "fallback_simulation",
            settings.stage_key("fallback_simulation"), fallback, run, progress,
            {**summary_extra, "contact_model": "surrogate+EF fallback"}, reused, must_finish=False)

    # 4. comparison, report, figure
    _log("stage 4/4 comparison, report and figure", progress)
    errors = compare(ef_result, sur_result)
    # An incomplete surrogate run is compared over the span it covers; its CPU time is that of
    # a part of the cycle, so no speed-up is claimed from it.
    timed = {"ef_simulation": ef_model, **({"surrogate_simulation": surrogate} if complete else {})}
    if fallback is not None and fb_result.status == "ok":
        timed["fallback_simulation"] = fallback
    _log(f"timing the {' and the '.join(n.replace('_', ' ') for n in timed)} ({TIMING_ROUNDS} rounds, in turns)",
         progress)
    timing = simulation_cpu(timed, run, rounds=TIMING_ROUNDS)
    cpu = {
        "ef_simulation": timing["ef_simulation"]["best"],
        "surrogate_simulation": (timing["surrogate_simulation"]["best"] if complete
                                 else float(sur_summary["cpu_s"])),
        "surrogate_build": float(build_report.get("build_s", float("nan"))),
    }
    speedup = cpu["ef_simulation"] / max(cpu["surrogate_simulation"], 1e-12) if complete else None
    period_s = float(run["profile"].period_s)
    check = surrogate_ef_check(surrogate, ef_model, sur_result, settings.fallback_tolerance or 1.0)
    peak = int(np.argmax(ef_result.applied[:, 0]))
    state = ef_model.evaluate(ef_result.pose[peak])
    physical = physical_checks(ef_model, ef_result.time_s, ef_result.pose)
    figure = dict(
        period_s=period_s, pressure=(ef_model.grid, state.pressure_mpa, float(ef_result.time_s[peak])),
        title=f"kneesim: EF vs Kriging surrogate ({_implant_label(settings.contact.implant)})",
    )
    report = {
        "implant": _implant_label(settings.contact.implant),
        "rmse": errors["rmse"],
        "mae": errors["mae"],
        "compared_samples": errors["n_samples"],
        "compared_t_span_s": errors["t_span_s"],
        "surrogate_simulation": {"status": sur_result.status, "message": sur_result.message,
                                 "complete": complete},
        "cpu_s": cpu,
        "speedup": speedup,
        "cpu_timing": {"method": f"best of {TIMING_ROUNDS} rounds in which each model in turn runs a block of "
                                 "simulations (~0.25 s; kneesim.study.timing), after the stages; integration + "
                                 "output recording (JIT set-up and static start excluded)",
                       "runs_s": {k: v["runs"] for k, v in timing.items()},
                       "median_s": {k: v["median"] for k, v in timing.items()},
                       "stage_runs_s": {"ef_simulation": float(ef_summary["cpu_s"]),
                                        "surrogate_simulation": float(sur_summary["cpu_s"])}},
        "rhs_evaluations": {"ef_simulation": ef_summary.get("rhs_evaluations"),
                            "surrogate_simulation": sur_summary.get("rhs_evaluations")},
        "sampling": {k: build_report.get(k) for k in
                     ("n_candidates", "n_initial", "n_screened_kept", "n_accepted", "n_failed")},
        "chosen": build_report.get("chosen"),
        "seed_bounds": {**SEED_BOUNDS, "check": check_against_seed(errors, speedup, complete)},
        "ef_check_at_surrogate_states": check["summary"],
        "refinement": _refinement_summary(build_report.get("refinement")),
        "n_training": build_report.get("n_training", build_report.get("n_accepted")),
        "surrogate_pipeline": surrogate.pipeline,
        "fallback": None if fallback is None else _fallback_summary(ef_result, fb_result, fb_summary, timing, cpu, fallback),
        "ef_sensitivity": sensitivity,
        "out_of_box_queries": sur_summary.get("out_of_box_queries"),
        "surrogate_queries": sur_summary.get("surrogate_queries"),
        "physical_checks": physical,
        "peak_axial_load": {"time_s": float(ef_result.time_s[peak]),
                            "max_pressure_MPa": state.max_pressure_mpa,
                            "elements_in_contact": state.n_in_contact},
        "reused_stages": reused,
        "wall_s": time.perf_counter() - t_start,
        "settings": settings.to_dict(),
        "versions": package_versions(),
    }
    # report.md reads the per-figure verdicts under seed_bounds; all three files appear at once
    with staged_output(out_dir) as stage:
        plot_figure1({"EF": ef_result, "surrogate": sur_result}, stage / "figure1.png", **figure)
        write_ef_check(check, stage)
        write_report_json(report, stage)
        write_report_md({**report, "seed_bounds": report["seed_bounds"]["check"]}, stage)
    return report


def refined_grid(grid, factor: float) -> tuple[int, int]:
    """Elements per compartment (AP, ML) with about ``factor`` x ``grid``'s count, the aspect kept."""
    scale = float(factor) ** 0.5
    return int(round(grid[0] * scale)), int(round(grid[1] * scale))


def _sensitivity_stage(stage_dir: Path, settings: StudySettings, ef_model, ef_result, run: dict,
                       progress: bool, reused: list) -> dict:
    """:func:`kneesim.study.baseline_sensitivity.baseline_sensitivity` into
    ``stage_dir/sensitivity.json`` (deterministic: reused when its settings match)."""
    from dataclasses import replace

    from kneesim.study.baseline_sensitivity import baseline_sensitivity, plot_sensitivity

    key, fraction = settings.stage_key("ef_sensitivity"), settings.sensitivity_fraction
    path = stage_dir / "sensitivity.json"
    if _stage_done(stage_dir, key) and path.exists():
        _log(f"EF baseline sensitivity: reusing {path}", progress)
        reused.append(stage_dir.name)
        return json.loads(path.read_text())
    _log(f"EF baseline sensitivity (six EF runs, each with one load offset by {fraction:g} of its seed RMSE bound"
         f"{'' if settings.sensitivity_grid_factor is None else ', and one on a finer grid'})", progress)
    grid, refined = None, None
    if settings.sensitivity_grid_factor is not None:
        grid = refined_grid(settings.contact.grid, settings.sensitivity_grid_factor)
        refined = build_contact_model(replace(settings.contact, grid=grid))
    result = baseline_sensitivity(ef_model, ef_result, run, fraction, refined_model=refined, refined_grid=grid)
    stage_dir.mkdir(parents=True, exist_ok=True)
    (stage_dir / "stage.json").unlink(missing_ok=True)
    plot_sensitivity(result, stage_dir / "sensitivity.png")
    _write_json(path, result)
    _mark_done(stage_dir, key, {"worst": result["worst"]})
    return result


def _fallback_summary(ef_result, fb_result, fb_summary: dict, timing: dict, cpu: dict, fallback) -> dict:
    """The fallback run's block of the report: its tolerances, how many queries fell back (and
    why), its CPU time and speed-up, and its errors against the EF run with the seed verdicts."""
    complete = fb_result.status == "ok"
    stats = (fb_summary.get("settings") or {}).get("contact_model_statistics") or {}
    fb_cpu = timing["fallback_simulation"]["best"] if complete else float(fb_summary["cpu_s"])
    speedup = cpu["ef_simulation"] / max(fb_cpu, 1e-12) if complete else None
    errors = compare(ef_result, fb_result)
    verdicts = check_against_seed(errors, speedup, complete)
    ratios = figure_ratios(errors)
    queries = stats.get("queries", 0)
    return {"tolerance_N_Nmm": dict(zip(LOAD_NAMES, fallback.tolerance.tolist())), "blend": fallback.blend,
            "status": fb_result.status, "message": fb_result.message, "statistics": stats,
            "fallback_fraction": (stats.get("fallbacks", 0) / queries) if queries else None,
            "cpu_s": fb_cpu, "speedup": speedup, "rmse": errors["rmse"], "mae": errors["mae"],
            "figures_met": sum(r < 1 for r in ratios.values()) if complete else 0, "figures_total": len(ratios),
            "figure_ratios": ratios, "seed_bounds": verdicts}


def _refinement_summary(refinement: dict | None) -> dict | None:
    """The build's refinement record without its per-run notes' bulk: per round the EF check's
    RMSE per load, the run's seed figures against the baseline and the points added; the
    chosen round."""
    if refinement is None:
        return None
    rounds = [{"round": r["round"], "n_states": r["n_states"], "n_added": r.get("n_added", 0),
               "n_added_from_fallback": r.get("n_added_from_fallback", 0), "fallback_run": r.get("fallback_run"),
               "rmse": {n: v["rmse"] for n, v in r["check"].items()}, "figures": r.get("figures"), "runs": r["runs"]}
              for r in refinement.get("rounds", [])]
    return {"stop": refinement.get("stop"), "rounds": rounds, "chosen_round": refinement.get("chosen_round"),
            "n_training_after": refinement.get("n_training_after"),
            "refine_s": refinement.get("refine_s"), "settings": refinement.get("settings")}


def _implant_label(spec: ImplantSpec) -> str:
    if spec.kind == "builtin":
        name = (spec.params or {}).get("name")
        return "built-in parametric CR implant" if name in (None, "builtin-cr") else f"built-in parametric {name} variant"
    return f"{Path(spec.femoral).name} on {Path(spec.insert).name}"
