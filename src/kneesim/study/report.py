"""Write the study's report: ``report.json`` (machine-readable) and ``report.md`` (for people)."""

from __future__ import annotations

import json
from pathlib import Path

from kneesim.study.bounds import SEED_BOUNDS
from kneesim.dynamics.compare import COMPARED

# The study's own sampling figures (seed abstract), shown beside ours.
SEED_SAMPLING = {"n_candidates": 5000, "n_initial": 500, "n_screened_kept": 675, "n_accepted": 622}


def write_report_json(report: dict, out_dir: Path) -> Path:
    path = Path(out_dir) / "report.json"
    path.write_text(json.dumps(report, indent=2, sort_keys=False) + "\n")
    return path


def _fmt(v: float) -> str:
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def _speedup_text(speedup) -> str:
    return "not measured (surrogate run incomplete)" if speedup is None else f"{speedup:.1f}x"


def _incomplete_note(report: dict) -> list[str]:
    """A warning paragraph when the surrogate simulation stopped before the end of the run."""
    sim = report.get("surrogate_simulation") or {}
    if sim.get("complete", True):
        return []
    t0, t1 = report.get("compared_t_span_s", ["?", "?"])
    return [f"**The surrogate simulation did not complete** ({sim.get('status')}: {sim.get('message')}). "
            f"The errors below cover t = {t0:g} to {t1:g} s only; no figure counts as met.", ""]


_PIPELINE_TEXT = {
    "two-stage": "two-stage, the study's (Fy, Tx of the pose; then Fx, Fz, Ty, Tz of Fy, Tx, xt, zt, yr, zr)",
    "direct": "direct (all six loads of the pose, one shared Kriging kernel; docs/surrogate.md, \"Pipelines\")",
}


def _ef_check_lines(report: dict) -> list[str]:
    """The refinement rounds and the EF check at the surrogate's own states, as Markdown."""
    lines = []
    ref = report.get("refinement")
    if ref:
        chosen = ref.get("chosen_round")
        lines += ["", "## Refinement (infill where the surrogate's simulation goes)", "",
                  f"Stopped: {ref.get('stop')}; model kept: round {chosen}; training points after: "
                  f"{report.get('n_training')}. The figures column is each round's surrogate run against the "
                  "EF baseline (seed figures met, and the worst one / its bound): part of the stop test, so the "
                  "study's figures are not out of sample; the EF check below is.", ""]
        if ref.get("rounds"):
            lines += ["| round | states checked | added (from fallback) | fallback run: EF queries | figures met (worst / bound) | "
                      + " | ".join(f"RMSE {n}" for n in _LOADS) + " |",
                      "| --- | --- | --- | --- | --- | " + " | ".join("---" for _ in _LOADS) + " |"]
            for r in ref["rounds"]:
                fb = r.get("fallback_run")
                fb_text = f"{fb['fallbacks']} of {fb['queries']}" if fb else "-"
                fig = r.get("figures")
                fig_text = "-" if not fig else (f"{fig['n_met']}/{fig['of']} ({fig['worst']:.2f}, {fig['worst_figure']})"
                                                if fig["of"] else "run did not finish")
                lines.append(f"| {r['round']} | {r['n_states']} | {r.get('n_added', 0)} ({r.get('n_added_from_fallback', 0)}) | "
                             f"{fb_text} | {fig_text} | "
                             + " | ".join(_fmt(r["rmse"][n]) if r["rmse"][n] is not None else "-" for n in _LOADS) + " |")
    check = report.get("ef_check_at_surrogate_states")
    if check:
        lines += ["", "## EF check at the surrogate simulation's own states", "",
                  f"EF loads at each of the {check['n_states']} output states of the surrogate run vs the "
                  f"surrogate's loads there, and how often the error lies within twice the surrogate's error "
                  f"estimate (calibration: {check['sd_calibration']}). Drawn in error_estimate.png; rows in "
                  "ef_check.csv.", "",
                  "| load | RMSE | max error | within 2 sd |", "| --- | --- | --- | --- |"]
        for n in _LOADS:
            s = check["per_load"][n]
            lines.append(f"| {n} | {_fmt(s['rmse'])} | {_fmt(s['max_abs'])} | {100 * s['within_2sd']:.0f} % |")
        fast = check.get("fast_estimate")
        if fast:
            per = fast["per_load"]
            lines += ["", f"The EF fallback decides on a fast local estimate (the {fast['neighbours']} nearest "
                          f"training points; calibrated: {'yes' if fast['calibrated'] else 'no, conservative'}). "
                          f"At {fast['states_above_tolerance']} of {check['n_states']} states it exceeds the "
                          "fallback tolerance: those queries would have gone to EF.", "",
                      "| load | tolerance (sd) | states above | within 2 fast sd |", "| --- | --- | --- | --- |"]
            for n in _LOADS:
                w = per[n]["within_2sd"]
                lines.append(f"| {n} | {_fmt(per[n]['tolerance'])} | {per[n]['states_above_tolerance']} | "
                             f"{'-' if w is None else f'{100 * w:.0f} %'} |")
        lines += ["", "![error estimate](error_estimate.png)"]
    fb = report.get("fallback")
    if fb:
        st = fb.get("statistics") or {}
        frac = fb.get("fallback_fraction")
        lines += ["", "## Surrogate simulation with the EF fallback", "",
                  f"Each query whose fast error estimate exceeded its tolerance (Fx..Tz: "
                  f"{', '.join(_fmt(v) for v in fb['tolerance_N_Nmm'].values())} N / N·mm), or that fell outside the "
                  f"training box, went to EF: {st.get('fallbacks', 0)} of {st.get('queries', 0)} queries"
                  f"{'' if frac is None else f' ({100 * frac:.1f} %)'} "
                  f"({st.get('fallbacks_above_tolerance', 0)} above tolerance, {st.get('fallbacks_outside_box', 0)} "
                  f"outside the box); {st.get('blended', 0)} more, whose estimate lay between "
                  f"{_fmt(fb.get('blend', 1.0))} x the tolerance and it, got a smoothstep blend of the two. "
                  f"Status: {fb['status']}. CPU {fb['cpu_s']:.3f} s, speed-up "
                  f"{_speedup_text(fb.get('speedup'))}; {fb['figures_met']} of {fb['figures_total']} seed "
                  "figures (per column) met against the EF run.", "",
                  "| quantity | RMSE | max abs error |", "| --- | --- | --- |"]
        for col in COMPARED:
            lines.append(f"| {col} | {_fmt(fb['rmse'][col])} | {_fmt(fb['mae'][col])} |")
    return lines


_LOADS = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")


def _sensitivity_lines(report: dict) -> list[str]:
    """How much of the seed bounds a small constant load error alone uses, as Markdown."""
    sens = report.get("ef_sensitivity")
    if not sens:
        return []
    from kneesim.study.baseline_sensitivity import offset_label

    worst = sens["worst"]
    lines = ["", "## How sensitive the EF baseline is", "",
             f"The EF baseline rerun with one load offset by a constant {sens['fraction']:g} x its seed RMSE bound, "
             "compared with the baseline itself (error / seed bound; 1 uses the whole bound; mae = maximum "
             "error). The largest: "
             f"{worst['ratio']:.2f} of {worst['figure']} from "
             f"{offset_label(worst['load'], sens['per_load'][worst['load']]['offset'])}. A surrogate whose loads are off by that much "
             "at the wrong moment cannot do better than this, however accurate it is elsewhere.", "",
             "![sensitivity of the EF baseline](ef_sensitivity/sensitivity.png)", "",
             "| offset load | offset | status | worst figure | error / bound |", "| --- | --- | --- | --- | --- |"]
    for name, row in sens["per_load"].items():
        lines.append(f"| {name} | {offset_label(name, row['offset']).split(' ', 1)[1]} | {row['status']} | "
                     f"{row['worst_figure']} | {row['worst_ratio']:.2f} |")
    grid = sens.get("grid")
    if grid:
        size = "x".join(str(v) for v in grid["grid"]) if grid["grid"] else "a finer grid"
        lines += ["", f"The EF model on a finer grid ({size} elements per compartment) against the baseline: "
                      f"{grid['figures_met']} of {len(grid['figure_ratios'])} figures within the seed bounds, the worst "
                      f"{grid['worst_ratio']:.2f} of its bound ({grid['worst_figure']}; status {grid['status']}). "
                      "Where this misses a bound, the bound is finer than the EF model's own discretisation error "
                      "at the study's grid: the reference the surrogate is measured against is not that exact."]
    return lines


def _physical_lines(report: dict) -> list[str]:
    """The EF baseline's physical checks (kneesim.study.plausibility) as a table with hints."""
    phys = report.get("physical_checks")
    if not phys:
        return []
    lines = ["## Physical checks of the EF baseline", "",
             "What a person reads off the pressure map and the trajectory before trusting any figure "
             "(kneesim.study.plausibility; limits are parameters).", "",
             "| check | value | limit | at t (s) | verdict |", "| --- | --- | --- | --- | --- |"]
    for name, c in phys["checks"].items():
        bound = ("> " if name == "min_compartment_share" else "<= ") + _fmt(c["limit"])
        value = "-" if c["value"] is None else _fmt(c["value"])
        at = "-" if c["time_s"] is None else f"{c['time_s']:.3f}"
        lines.append(f"| {c['what']} | {value} | {bound} | {at} | {'ok' if c['ok'] else 'CHECK'} |")
    lines.append("")
    for name, c in phys["checks"].items():
        if not c["ok"]:
            lines += [f"**{name}**: {c['hint']}.", ""]
    return lines


def render_markdown(report: dict) -> str:
    """The report as Markdown: errors, CPU time and sampling, each beside the study's value."""
    seed = report["seed_bounds"]
    lines = [f"# kneesim study: EF vs Kriging surrogate ({report.get('implant', 'implant')})", ""]
    lines += [
        "Surrogate dynamic simulation compared with the EF dynamic simulation on the same time "
        "grid. MAE is the maximum absolute error over the cycle, as in the study.",
        "",
        *_incomplete_note(report),
        "## Errors per degree of freedom",
        "",
        "| quantity | RMSE | max abs error |",
        "| --- | --- | --- |",
    ]
    for col in COMPARED:
        lines.append(f"| {col} | {_fmt(report['rmse'][col])} | {_fmt(report['mae'][col])} |")
    # beside each figure, how far the EF model itself moves on a finer grid (same column), when measured
    grid = (report.get("ef_sensitivity") or {}).get("grid")
    lines += ["", "## Against the study's figures", "",
              "| figure | study | this run (worst column) | met |" + (" EF on a finer grid, same column |" if grid else ""),
              "| --- | --- | --- | --- |" + (" --- |" if grid else "")]
    for metric, label in (("rmse", "RMSE"), ("mae", "max error")):
        for kind, row in seed[metric].items():
            extra = ""
            if grid:
                ratio = grid["figure_ratios"].get(f"{metric}:{row['worst_column']}")
                extra = " - |" if ratio is None else f" {_fmt(ratio * row['seed_bound'])} |"
            lines.append(
                f"| {label} {kind.replace('_', ' (')}) | < {row['seed_bound']:g} | "
                f"{_fmt(row['this_run'])} ({row['worst_column']}) | {'yes' if row['meets'] else 'NO'} |" + extra
            )
    cpu = report["cpu_s"]
    lines += [
        f"| speed-up EF / surrogate simulation | {SEED_BOUNDS['speedup']:g}x (17 min vs 20 s) | "
        f"{_speedup_text(report.get('speedup'))} | {'yes' if seed['speedup']['meets'] else 'NO'} |" + (" - |" if grid else ""),
        "",
        *(["The last column: the EF model on a finer grid against the EF baseline, in the same column (\"How "
           "sensitive the EF baseline is\", below). Where it is larger than this run's error, the surrogate is "
           "closer to the baseline than the EF model is to itself on a finer grid.", ""] if grid else []),
        *_physical_lines(report),
        "## CPU time (s)",
        "",
        "| stage | study (Matlab, 3 GHz Xeon) | this run |",
        "| --- | --- | --- |",
        f"| EF dynamic simulation | {SEED_BOUNDS['cpu_s']['ef_simulation']:.0f} | {cpu['ef_simulation']:.3f} |",
        f"| surrogate dynamic simulation | < {SEED_BOUNDS['cpu_s']['surrogate_simulation']:.0f} | {cpu['surrogate_simulation']:.3f} |",
        f"| surrogate build (static analyses + Kriging) | not reported | {cpu['surrogate_build']:.1f} |",
        "",
        *([f"CPU timing: {report['cpu_timing']['method']}.", ""] if report.get("cpu_timing") else []),
        "## Sampling",
        "",
        "| count | study | this run |",
        "| --- | --- | --- |",
    ]
    for key, value in report["sampling"].items():
        lines.append(f"| {key} | {SEED_SAMPLING.get(key, '-')} | {value} |")
    if report.get("surrogate_pipeline"):
        lines += ["", f"Surrogate load pipeline: {_PIPELINE_TEXT.get(report['surrogate_pipeline'], report['surrogate_pipeline'])}."]
    lines += _ef_check_lines(report)
    lines += _sensitivity_lines(report)
    if report.get("out_of_box_queries") is not None:
        lines += ["", f"Surrogate queries outside its training box during the simulation: "
                      f"{report['out_of_box_queries']} of {report.get('surrogate_queries', '?')}."]
    if report.get("reused_stages"):
        lines += ["", "Stages reused from an earlier run: " + ", ".join(report["reused_stages"]) + "."]
    lines += ["", "![Figure 1](figure1.png)", ""]
    return "\n".join(lines)


def write_report_md(report: dict, out_dir: Path) -> Path:
    path = Path(out_dir) / "report.md"
    path.write_text(render_markdown(report))
    return path
