"""Benchmark: one-cycle EF simulation of the built-in implant (2 x 63 x 35 elements) per solver.

Prints CPU seconds, contact (right-hand-side) evaluations incl. Jacobian ones, steps, and the
largest deviation of each run's motions from a tight-tolerance reference (so a fast setting that
is inaccurate shows). Usage:

    python benchmarks/bench_ef_simulation.py [--grid 63x35] [--quick]

``--quick`` runs only the default solver settings.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from kneesim.contact.spec import ContactSpec, build_contact_model
from kneesim.dynamics.simulate import simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", default="63x35")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    grid = tuple(int(v) for v in args.grid.split("x"))
    t0 = time.perf_counter()
    model = build_contact_model(ContactSpec(grid=grid))
    print(f"EF model of the built-in implant, 2 x {grid[0]} x {grid[1]} = {model.n_elements} elements "
          f"(built in {time.perf_counter() - t0:.2f} s)")
    pose = np.array([0.0, -0.1, 0.0, 0.0, 0.0, 10.0])
    n = 300
    t0 = time.process_time()
    for _ in range(n):
        model.loads(pose)
    print(f"one loads() call: {(time.process_time() - t0) / n * 1e3:.3f} ms CPU")

    ref = simulate(model, rtol=1e-8, progress=False)
    print(f"reference (BDF, rtol 1e-8): {ref.cpu_s:.2f} s CPU, {ref.rhs_evaluations} evaluations")
    runs = [("BDF", "contact", 1e-6)] if args.quick else [
        (solver, jac, rtol)
        for solver in ("BDF", "Radau", "LSODA")
        for jac in ("contact", "fd")
        for rtol in (1e-4, 1e-6)
    ]
    print(f"{'solver':7s} {'jacobian':8s} {'rtol':>6s} {'cpu_s':>7s} {'evals':>7s} {'jac_evals':>9s} "
          f"{'steps':>6s} {'max|dpose| mm/deg':>18s} {'max|Fy-ref| N':>14s}")
    for solver, jac, rtol in runs:
        r = simulate(model, solver=solver, jacobian=jac, rtol=rtol, progress=False)
        dpose = np.max(np.abs(r.pose - ref.pose)) if r.status == "ok" else float("nan")
        dfy = np.max(np.abs(r.loads[:, 1] - ref.loads[:, 1])) if r.status == "ok" else float("nan")
        c = r.settings["contact_evaluations"]
        jac_evals = c["jacobian"] if jac == "contact" else "in evals"
        print(f"{solver:7s} {jac:8s} {rtol:6.0e} {r.cpu_s:7.2f} {r.rhs_evaluations:7d} {jac_evals!s:>9s} "
              f"{r.settings['n_steps']:6d} {dpose:18.4f} {dfy:14.1f}  {r.status}", flush=True)


if __name__ == "__main__":
    main()
