"""Benchmark: a Monte Carlo study of the default variation (issue 14) and its parallel scaling.

Usage:
    python benchmarks/bench_montecarlo.py [--out DIR] [--n 1000] [--workers 2] [--ef-check 5]
                                          [--efficiency] [--efficiency-n 400]
                                          [--wear] [--wear-n 200] [--surrogate MODEL]

1. The study: N simulations with the axial force scaled 0.9-1.1, the AP force 0.8-1.2 and the
   IE torque 0.8-1.2 (Sobol' design), ``--workers`` local processes, the surrogate built by the
   study (EF baselines at the centre and the 8 corners, then the build; reused if ``--out``
   already holds it - delete the folder for a timing that includes the build). Prints the
   simulation phase's simulations/s, the total wall time (build included when it ran), CPU per
   simulation, and the worst EF-check RMSE per kind against the seed's bounds.
2. ``--efficiency``: the same surrogate, ``--efficiency-n`` simulations on local processes and on
   a Dask LocalCluster, with 1 and with 2 workers each (chunks re-simulated every time);
   parallel efficiency = rate(2) / (2 rate(1)).
3. ``--wear``: the same surrogate, ``--wear-n`` simulations with and without the per-sample wear
   rate (``--wear``: EF pressures at 101 poses per sample), ``--workers`` local processes:
   simulations/s of each and the wear's CPU per simulation.

``--surrogate MODEL`` skips the study (1) and uses MODEL for (2) and (3) instead of the one the
study built in OUT (a model of another variation: the study warns, the timing stands).

Timings on a shared 2-core machine move with the other jobs on it: run it more than once.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

VARIATION = (("axial_force", 0.9, 1.1), ("ap_force", 0.8, 1.2), ("ie_torque", 0.8, 1.2))


def _settings(n: int, ef_check: int, wear: bool = False):
    from kneesim.study.montecarlo import MonteCarloSettings
    from kneesim.study.variables import Variation

    return MonteCarloSettings(variations=tuple(Variation(*v) for v in VARIATION), n=n, ef_check=ef_check, wear=wear)


def _rate(out: Path, settings, model, **kw) -> dict:
    from kneesim.study.montecarlo import run_montecarlo

    shutil.rmtree(out / "chunks", ignore_errors=True)
    s = run_montecarlo(out, settings, model=model, progress=False, figures=False, **kw)
    return {"simulations_per_s": s["simulations_per_s"], "simulation_phase_s": s["simulation_phase_s"],
            "cpu_s_per_simulation": s["cpu_s_per_simulation"], "worker_start_s": s["worker_start_s"],
            "wear_cpu_s_per_simulation": (s["wear"] or {}).get("cpu_s_per_simulation"), "n": s["n"],
            "wear_median": (s["wear"] or {}).get("median")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results-montecarlo-bench"))
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--ef-check", type=int, default=5)
    ap.add_argument("--resimulate", action="store_true",
                    help="simulate every sample again (delete OUT/chunks first; a built surrogate is reused)")
    ap.add_argument("--efficiency", action="store_true", help="also measure parallel efficiency")
    ap.add_argument("--efficiency-n", type=int, default=400)
    ap.add_argument("--wear", action="store_true", help="also measure simulations/s with the per-sample wear rate")
    ap.add_argument("--wear-n", type=int, default=200)
    ap.add_argument("--surrogate", type=Path, default=None,
                    help="skip the study; use this surrogate for --efficiency and --wear")
    args = ap.parse_args()
    if args.surrogate is None:
        _study(args)
    model = args.surrogate or args.out / "surrogate_model"
    if args.wear:
        _wear(args, model)
    if args.efficiency:
        _efficiency(args, model)


def _copy_nominal(src: Path, dirs) -> None:
    """The study's nominal EF run into each folder of ``dirs`` (reused there, not re-run)."""
    for d in dirs:
        if (src / "ef_baselines" / "b00").is_dir() and not (d / "ef_baselines" / "b00").is_dir():
            shutil.copytree(src / "ef_baselines" / "b00", d / "ef_baselines" / "b00")


def _wear(args, model: Path) -> None:
    out = args.out / "wear"
    _copy_nominal(args.out, [out / "off", out / "on"])
    print(f"\nwear rate per sample, {args.wear_n} requested simulations, {args.workers} workers, surrogate {model}")
    for label, wear in (("without --wear", False), ("with --wear", True)):
        r = _rate(out / ("on" if wear else "off"), _settings(args.wear_n, 0, wear), model, workers=args.workers)
        line = (f"  {label}: {r['n']} simulations in {r['simulation_phase_s']:.1f} s -> "
                f"{r['simulations_per_s']:.1f} simulations/s (after {r['worker_start_s']:.1f} s of worker start), "
                f"{r['cpu_s_per_simulation'] * 1e3:.1f} ms CPU each for the simulation")
        if wear:
            line += (f", {r['wear_cpu_s_per_simulation'] * 1e3:.1f} ms for the wear "
                     f"(median rate {r['wear_median']:.3f} mm^3/Mc)")
        print(line)


def _study(args) -> None:
    from kneesim.study.montecarlo import run_montecarlo

    if args.resimulate:
        shutil.rmtree(args.out / "chunks", ignore_errors=True)
    t0 = time.perf_counter()
    s = run_montecarlo(args.out, _settings(args.n, args.ef_check), workers=args.workers, progress=True)
    total = time.perf_counter() - t0
    print(f"\nN = {s['n']} simulations, {args.workers} workers (local processes)")
    print(f"  surrogate: {'reused' if s['model'].get('reused') else 'built in this run'}; stage wall s: "
          f"{ {k: round(v, 1) for k, v in s['stage_wall_s'].items()} }")
    if s["simulations_per_s"] is None:
        print("  every sample was already simulated (use --resimulate to time the simulation phase)")
    else:
        print(f"  simulation phase: {s['simulation_phase_s']:.1f} s -> {s['simulations_per_s']:.1f} simulations/s "
              f"(target >= 30/s, 1000 in <= 35 s), after {s['worker_start_s']:.1f} s of worker start")
    print(f"  CPU per simulation (worker, incl. static start and set-up): {s['cpu_s_per_simulation'] * 1e3:.1f} ms; "
          f"integration alone {s['integration_cpu_s_per_simulation'] * 1e3:.1f} ms")
    print(f"  total wall including the build: {total:.1f} s")
    b = s["ef_check_bounds"]
    if b:
        print(f"  EF check ({len(s['ef_check'])} samples), worst RMSE vs the seed's bounds:")
        for kind, v in b.items():
            if kind != "all_met":
                print(f"    {kind:15s} {v['worst']:.4g} ({v['worst_column']}, sample {v['worst_index']}) "
                      f"< {v['seed_bound']}: {'yes' if v['meets'] else 'NO'}")


def _efficiency(args, model: Path) -> None:
    from dask.distributed import LocalCluster

    settings = _settings(args.efficiency_n, 0)
    eff = args.out / "efficiency"
    _copy_nominal(args.out, [eff, eff / "warm"])  # the nominal EF run: reuse the study's
    print(f"\nparallel efficiency, {settings.n} simulations, given surrogate {model}")
    for label in ("local processes", "Dask LocalCluster"):
        rates = {}
        for w in (1, 2):
            if label == "local processes":
                rates[w] = _rate(eff, settings, model, workers=w)
            else:
                with LocalCluster(n_workers=w, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
                    # warm every worker first (the study itself sends one warm-up task to a cluster)
                    _rate(eff / "warm", _settings(8 * w, 0), model, scheduler=cl.scheduler_address, chunk_size=1)
                    rates[w] = _rate(eff, settings, model, scheduler=cl.scheduler_address)
            r = rates[w]
            # cores the workers had: worker CPU over the phase's wall time (the rest went to other jobs)
            cores = r["simulations_per_s"] * r["cpu_s_per_simulation"]
            print(f"  {label}, {w} worker(s): {r['simulations_per_s']:.1f} simulations/s "
                  f"({r['simulation_phase_s']:.1f} s after {r['worker_start_s']:.1f} s of worker "
                  f"start, {r['cpu_s_per_simulation'] * 1e3:.1f} ms CPU each, {cores:.2f} cores busy)")
        print(f"  {label}: parallel efficiency {rates[2]['simulations_per_s'] / (2 * rates[1]['simulations_per_s']):.2f}; "
              f"CPU per simulation 2 vs 1 worker(s): "
              f"{rates[2]['cpu_s_per_simulation'] / rates[1]['cpu_s_per_simulation']:.2f}")


if __name__ == "__main__":
    main()
