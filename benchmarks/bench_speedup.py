"""Benchmark: CPU of a one-cycle EF simulation vs the same simulation with the surrogate, in one
run, same solver and settings (the study's speed-up; the seed: 17 min vs < 20 s, 51x).

Usage:
    python benchmarks/bench_speedup.py --model results/surrogate_model [--model results-dm/surrogate_model]
                                       [--repeats 3] [--solvers radau5,Radau]

``--model`` is a surrogate built by ``kneesim reproduce`` or ``kneesim build-surrogate``; the EF
model is rebuilt from the contact recipe recorded in it, so a model of a real implant (e.g. the
DM pair, built with ``--axes=-x,+y,-z --units m --seat``) benchmarks that implant: give
``--model`` once per implant. Prints, per model and solver, the CPU seconds of each
simulation (integration and output recording; one-time JIT/cache set-up and the static start
reported separately) as ``kneesim reproduce`` reports them (``kneesim.study.timing``: the best
of ``--repeats`` rounds in which the two models take turns), contact evaluations, steps, and the ratio; for the compiled solver
(radau5) also the surrogate's cost per contact evaluation, split into the Kriging pipeline
(``surrogate_loads_packed`` timed directly in a compiled loop over the poses of the
surrogate run, best of several rounds, times the run's evaluations) and the rest
(integrator arithmetic, right-hand side, output recording and Python between chunks:
the measured CPU minus the Kriging share); and the cycle split into the Kriging of the
integration, the dynamics (the compiled right-hand side timed alone with its load cache hit,
times the run's calls), the rest of the integrator's CPU (Radau's own arithmetic plus what the
Kriging and the dynamics cost more inside the run than alone in a loop: a sampling profile of
the run, docs/performance.md, puts Radau's own share at a few tenths of a ms and the rest on
caches), and the output recording with Python between chunks (the run's CPU outside the
integrator, of which the output rows' Kriging).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from numba import njit

from kneesim.surrogate.compiled import surrogate_loads_packed


@njit  # not cached: it inlines kneesim code whose changes numba's cache would not see
def _loop_packed(poses, data, reps):
    """reps calls of surrogate_loads_packed cycling through poses (m, 6), as the compiled
    right-hand side makes them; returns a checksum (so that nothing is optimised away)."""
    out = np.empty(6)
    acc = 0.0
    for r in range(reps):
        surrogate_loads_packed(poses[r % poses.shape[0]], data, out)
        acc += out[1]
    return acc


def kriging_call_s(surrogate, poses, reps: int = 20000, rounds: int = 7) -> float:
    """Best-of-``rounds`` CPU seconds of one ``surrogate_loads_packed`` call at ``poses``."""
    _, data = surrogate.compiled_contact()
    poses = np.ascontiguousarray(poses, dtype=np.float64)
    _loop_packed(poses, data, 10)
    times = []
    for _ in range(rounds):
        c0 = time.process_time()
        _loop_packed(poses, data, reps)
        times.append((time.process_time() - c0) / reps)
    return min(times)


@njit  # not cached, as _loop_packed
def _loop_rhs(f, data, y, reps):
    """reps calls of the compiled right-hand side f at one state (the load cache hit after the
    first: the dynamics alone, no contact evaluation); returns a checksum."""
    dy = np.empty(10)
    acc = 0.0
    for _ in range(reps):
        f(0.0, y.ctypes, dy.ctypes, data.ctypes)
        acc += dy[5]
    return acc


def dynamics_call_s(surrogate, y0, reps: int = 2000, rounds: int = 40) -> float:
    """Best-of-``rounds`` CPU seconds of one call of the simulator's compiled right-hand side
    when the contact loads come from its cache (the Jacobian's velocity columns): the profile,
    restraints, equations of motion and 5x5 solve, with the default profile and restraint."""
    from kneesim.dynamics import compiled
    from kneesim.dynamics.machine import MachineParameters
    from kneesim.dynamics.profile import builtin_profile
    from kneesim.dynamics.restraints import ISO_14243_1_2009_CR
    from kneesim.dynamics.system import packable_profile

    contact_loads, cdata = surrogate.compiled_contact()
    profile, _ = packable_profile(builtin_profile())
    data = compiled.pack_run(profile, MachineParameters(), ISO_14243_1_2009_CR, cdata)
    rhs = compiled.make_compiled_rhs(contact_loads)
    y = np.ascontiguousarray(y0, dtype=np.float64)
    _loop_rhs(rhs, data, y, 10)
    times = []
    for _ in range(rounds):
        c0 = time.process_time()
        _loop_rhs(rhs, data, y, reps)
        times.append((time.process_time() - c0) / reps)
    return min(times)


def bench_model(path: Path, solvers, repeats: int) -> None:
    from kneesim.contact.spec import ContactSpec, build_contact_model
    from kneesim.dynamics.simulate import simulate
    from kneesim.surrogate.model import load_surrogate

    surrogate = load_surrogate(path)
    if not surrogate.meta.get("contact"):
        raise SystemExit(f"{path}: the model records no EF contact recipe")
    spec = ContactSpec.from_dict(surrogate.meta["contact"])
    ef = build_contact_model(spec)
    implant = "built-in" if spec.implant.kind == "builtin" else Path(spec.implant.femoral).name
    sharing = surrogate.meta.get("build_settings", {}).get("kernel_sharing", "none")
    print(f"\n# {path} ({implant}; kernel_sharing {sharing})")
    print(f"{'solver':8s} {'model':10s} {'cpu s (best)':>15s} {'setup s':>8s} {'static s':>9s} "
          f"{'contact evals':>14s} {'steps':>6s}")
    from kneesim.study.timing import simulation_cpu

    for solver in solvers:
        models = {"EF": ef, "surrogate": surrogate}
        timing = simulation_cpu(models, {"solver": solver}, rounds=repeats)
        best = {name: t["best"] for name, t in timing.items()}
        last = {}
        for name, model in models.items():
            r = last[name] = simulate(model, solver=solver, progress=False)  # its counters and settings
            print(f"{solver:8s} {name:10s} {best[name]:15.4f} {r.settings['setup_cpu_s']:8.3f} "
                  f"{r.settings['equilibrium_cpu_s']:9.4f} {r.rhs_evaluations:14d} {r.settings['n_steps']:6d}")
        print(f"{solver:8s} speed-up EF / surrogate = {best['EF'] / best['surrogate']:.1f}x (seed: 51x)")
        if solver == "radau5":
            r = last["surrogate"]
            evals = r.rhs_evaluations
            call = kriging_call_s(surrogate, r.pose)
            total = best["surrogate"]
            integ = r.settings.get("integrator_cpu_s", float("nan"))
            dyn = dynamics_call_s(surrogate, r.settings["initial_machine_state"]) * r.settings["n_rhs_calls"]
            kriging = call * evals
            print(f"{solver:8s} surrogate per evaluation: {total / evals * 1e6:.2f} us = Kriging pipeline "
                  f"{call * 1e6:.2f} us ({100 * kriging / total:.0f} %) + integrator, rhs, recording and "
                  f"Python {(total - kriging) / evals * 1e6:.2f} us; of the last run's CPU ({r.cpu_s:.4f} s: the "
                  f"best above is another run's), {integ:.4f} s inside the integrator, "
                  f"{r.cpu_s - integ:.4f} s recording + Python")
            rows = r.settings["contact_evaluations"]["output"]
            print(f"{solver:8s} surrogate cycle split: Kriging {kriging * 1e3:.2f} ms, dynamics (rhs without "
                  f"contact, {r.settings['n_rhs_calls']} calls) {dyn * 1e3:.2f} ms, Radau arithmetic + in-run "
                  f"cache cost {(integ - kriging - dyn) * 1e3:.2f} ms, output recording + Python "
                  f"{(r.cpu_s - integ) * 1e3:.2f} ms (of which the {rows} output rows' Kriging "
                  f"{call * rows * 1e3:.2f} ms) (of the last run, {r.cpu_s * 1e3:.2f} ms; the Kriging and dynamics "
                  f"timed apart, best of rounds)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, required=True, action="append",
                    help="surrogate model folder (repeat for several implants)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--solvers", default="radau5,Radau", help="comma-separated simulate() solvers")
    args = ap.parse_args()
    for path in args.model:
        bench_model(path, args.solvers.split(","), args.repeats)


if __name__ == "__main__":
    main()
