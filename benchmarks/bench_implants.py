"""Benchmark: the default study (`kneesim reproduce`) on every implant family member (issue 10).

Usage:
    python benchmarks/bench_implants.py [--out DIR] [--implants builtin,dm,ultracongruent,flat,medial-pivot]
                                        [--method refined|seed] [--pipeline two-stage|direct]
                                        [--workers 2] [--fallback 1] [--window-points 250|none]
                                        [--window-blend-deg 2] [--reference-tolerance 1e-4]

For each implant: ``reproduce`` into OUT/<implant> (finished stages are reused: delete a folder
for a fresh timing), then one table row: the 24 seed figures as error / bound (< 1 meets it),
how many are met, the build's wall time, EF and surrogate cycle CPU and the speed-up (timed in
the same run, same solver), the EF check at the surrogate's own states, and how much of a seed
bound a constant load error of a tenth of an RMSE bound alone uses (the study's EF sensitivity
stage). Writes
OUT/implants.json and prints a Markdown table; with ``--fallback FACTOR`` also the run with the EF
fallback (figures met, queries sent to EF, speed-up). DM needs ../shared/data/grand_challenge_dm/.
Timings on a shared 2-core machine move with the other jobs on it.
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

DM = Path(__file__).resolve().parents[2] / "shared" / "data" / "grand_challenge_dm"


def _settings(name: str, method: str, fallback=None, pipeline=None, refine=None, reference_tolerance=None):
    from kneesim.contact.spec import ContactSpec, ImplantSpec
    from kneesim.geometry.parametric import VARIANTS
    from kneesim.study.reproduce import StudySettings

    from kneesim.surrogate.build import SEED_METHOD_FIELDS

    build = copy.deepcopy(SEED_METHOD_FIELDS) if method == "seed" else {}
    if pipeline is not None:
        build["pipeline"] = pipeline
    if refine:
        build["refine"] = {**(build.get("refine") or {}), **refine}
    if reference_tolerance is not None:
        build["reference_tolerance"] = reference_tolerance
    if name == "builtin":
        implant = ImplantSpec()
    elif name == "dm":
        implant = ImplantSpec(kind="files", femoral=str(DM / "femoral_component_contact.stl"),
                              insert=str(DM / "tibial_insert_contact.stl"), units="m", seat=True, axes="-x,+y,-z")
    else:
        implant = ImplantSpec(params=dict(VARIANTS[name]))
    return StudySettings(contact=ContactSpec(implant=implant), build=build, fallback_tolerance=fallback)


def _row(name: str, report: dict) -> dict:
    from kneesim.study.bounds import figure_ratios

    ratios = figure_ratios(report)
    check = report.get("ef_check_at_surrogate_states") or {}
    return {"implant": name, "ratios": ratios, "met": sum(r < 1 for r in ratios.values()), "of": len(ratios),
            "all_met": report["seed_bounds"]["check"]["all_met"], "build_s": report["cpu_s"]["surrogate_build"],
            "ef_cycle_s": report["cpu_s"]["ef_simulation"], "surrogate_cycle_s": report["cpu_s"]["surrogate_simulation"],
            "speedup": report["speedup"], "complete": report["surrogate_simulation"]["complete"],
            "n_training": report.get("n_training"),
            "ef_check_rmse": {n: s["rmse"] for n, s in (check.get("per_load") or {}).items()},
            "ef_check_within_2sd": check.get("within_2sd_all"),
            "ef_sensitivity": None if not report.get("ef_sensitivity") else {
                "worst": report["ef_sensitivity"]["worst"],
                "per_load": {n: {k: r[k] for k in ("worst_figure", "worst_ratio")}
                             for n, r in report["ef_sensitivity"]["per_load"].items()}},
            "fallback": None if not report.get("fallback") else {
                k: report["fallback"][k] for k in ("figures_met", "fallback_fraction", "speedup", "status")}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results-implants"))
    ap.add_argument("--implants", default="builtin,dm,ultracongruent,flat,medial-pivot")
    ap.add_argument("--method", choices=("refined", "seed"), default="refined")
    ap.add_argument("--pipeline", choices=("two-stage", "direct"), default=None,
                    help="the surrogate's load pipeline (default: the build's default)")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--fallback", type=float, default=None, help="also run with the EF fallback at this factor")
    ap.add_argument("--window-points", default=None,
                    help="RefineSettings.window_points: an integer, or 'none' for one global model (default: the build's)")
    ap.add_argument("--window-blend-deg", type=float, default=None, help="RefineSettings.window_blend_deg (deg)")
    ap.add_argument("--reference-tolerance", type=float, default=None, help="BuildSettings.reference_tolerance")
    args = ap.parse_args()
    refine = {}
    if args.window_points is not None:
        refine["window_points"] = None if args.window_points.lower() == "none" else int(args.window_points)
    if args.window_blend_deg is not None:
        refine["window_blend_deg"] = args.window_blend_deg
    from kneesim.study.reproduce import reproduce

    rows = []
    for name in args.implants.split(","):
        if name == "dm" and not DM.is_dir():
            print(f"skipping dm: {DM} not found")
            continue
        print(f"== {name}", flush=True)
        settings = _settings(name, args.method, args.fallback, args.pipeline, refine, args.reference_tolerance)
        report = reproduce(args.out / name, settings, workers=args.workers, progress=False)
        rows.append(_row(name, report))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "implants.json").write_text(json.dumps(rows, indent=1))
    cols = sorted({c for r in rows for c in r["ratios"]}, key=lambda c: (c.split(":")[0] != "rmse", c))
    print("\n| implant | met | build s | EF s | surrogate s | speed-up | points | with fallback: met, to EF, speed-up | "
          "EF sensitivity: worst share of a bound from 0.1 x an RMSE bound | "
          + " | ".join(cols) + " |")
    print("| --- " * (9 + len(cols)) + "|")
    for r in rows:
        sp = "-" if r["speedup"] is None else f"{r['speedup']:.0f}x"
        fb = r["fallback"]
        if fb is None:
            fb_text = "-"
        else:
            fb_sp = "-" if fb["speedup"] is None else f"{fb['speedup']:.1f}x"
            fb_text = f"{fb['figures_met']}/24, {100 * (fb['fallback_fraction'] or 0):.1f} %, {fb_sp}"
        sens = r["ef_sensitivity"]
        sens_text = "-" if sens is None else f"{sens['worst']['ratio']:.2f} ({sens['worst']['figure']}, {sens['worst']['load']} offset)"
        print(f"| {r['implant']} | {r['met']}/{r['of']} | {r['build_s']:.0f} | {r['ef_cycle_s']:.2f} | "
              f"{r['surrogate_cycle_s'] * 1e3:.1f} ms | {sp} | {r['n_training']} | {fb_text} | {sens_text} | "
              + " | ".join(f"{r['ratios'][c]:.2f}" for c in cols) + " |")


if __name__ == "__main__":
    main()
