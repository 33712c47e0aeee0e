"""Benchmark: CPU of a one-cycle EF simulation vs the same simulation with the surrogate, in one
run, same solver and settings (the study's speed-up; the seed: 17 min vs < 20 s, 51x).

Usage:
    python benchmarks/bench_speedup.py --model results/surrogate_model [--repeats 3]

``--model`` is a surrogate built by ``kneesim reproduce`` or ``kneesim build-surrogate``; the EF
model is rebuilt from the contact recipe recorded in it. Prints, per solver, the median CPU
seconds of each simulation (integration and output recording; one-time JIT/cache set-up and the
static start reported separately), contact evaluations, and the ratio.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, required=True, help="surrogate model folder")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--solvers", default="radau5,Radau", help="comma-separated simulate() solvers")
    args = ap.parse_args()

    from kneesim.contact.spec import ContactSpec, build_contact_model
    from kneesim.dynamics.simulate import simulate
    from kneesim.surrogate.model import load_surrogate

    surrogate = load_surrogate(args.model)
    if not surrogate.meta.get("contact"):
        raise SystemExit(f"{args.model}: the model records no EF contact recipe")
    ef = build_contact_model(ContactSpec.from_dict(surrogate.meta["contact"]))
    print(f"{'solver':8s} {'model':10s} {'cpu s (median)':>15s} {'setup s':>8s} {'static s':>9s} {'contact evals':>14s}")
    for solver in args.solvers.split(","):
        med = {}
        for name, model in (("EF", ef), ("surrogate", surrogate)):
            runs = [simulate(model, solver=solver, progress=False) for _ in range(args.repeats)]
            med[name] = statistics.median(r.cpu_s for r in runs)
            r = runs[-1]
            print(f"{solver:8s} {name:10s} {med[name]:15.4f} {r.settings['setup_cpu_s']:8.3f} "
                  f"{r.settings['equilibrium_cpu_s']:9.4f} {r.rhs_evaluations:14d}")
        print(f"{solver:8s} speed-up EF / surrogate = {med['EF'] / med['surrogate']:.1f}x (seed: 51x)")


if __name__ == "__main__":
    main()
