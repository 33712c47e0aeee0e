"""Benchmark: one-cycle EF simulation of the built-in implant (2 x 63 x 35 elements) per solver,
and the cost of the compiled simulation path.

Prints, per solver: CPU seconds of the integration (``cpu_s``: after static equilibrium and
one-time JIT / numba-cache loading, which are printed separately), contact evaluations incl.
Jacobian ones, right-hand-side calls, steps, Jacobians, and the largest deviation of the motions
and Fy from a tight-tolerance radau5 reference (so a fast setting that is inaccurate shows).

Then the compiled path: the same cycle with a compiled contact model - the Kriging surrogate if
``--surrogate MODEL`` is given and ``kneesim.surrogate.compiled`` exists, else a stand-in linear
spring contact (``kneesim.dynamics.compiled.linear_spring_loads_packed``) - and the cost of one
compiled right-hand side without contact. Usage:

    python benchmarks/bench_ef_simulation.py [--grid 63x35] [--quick] [--repeat 3] [--surrogate MODEL]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from numba import njit

from kneesim.contact.spec import ContactSpec, build_contact_model
from kneesim.dynamics import compiled
from kneesim.dynamics.machine import MachineParameters
from kneesim.dynamics.profile import builtin_profile
from kneesim.dynamics.restraints import ISO_14243_1_2009_CR
from kneesim.dynamics.simulate import default_atol, simulate


class _StandInContact:
    """Linear spring about the EF equilibrium pose with the EF model's local stiffness:
    a compiled contact model of realistic stiffness for timing the compiled path."""

    def __init__(self, K, pose0, f0):
        self.K, self.pose0, self.f0 = K, pose0, f0

    def loads(self, pose):
        return self.f0 - self.K @ (np.asarray(pose) - self.pose0)

    def compiled_contact(self):
        return compiled.linear_spring_loads_packed, compiled.pack_linear_spring(self.K, self.pose0, self.f0)


def _stand_in(model, pose0):
    f0 = model.loads(pose0)
    K = np.empty((6, 6))
    steps = np.array([1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2])
    for j in range(6):
        p = pose0.copy()
        p[j] += steps[j]
        K[:, j] = -(model.loads(p) - f0) / steps[j]
    K[:, 5] = 0.0  # flexion is prescribed; keep the spring's force independent of it
    return _StandInContact(K, pose0, f0)


@njit  # not cached: it inlines kneesim code whose changes numba's cache would not see
def _rhs_loop(n, y, loads, data, dy):
    for k in range(n):
        y[0] = 1e-9 * k  # defeat hoisting
        compiled.accelerations_core(0.37, y, loads, data, dy)
    return dy[5]


def _row(name, r, ref):
    ok = r.status == "ok"
    dpose = np.max(np.abs(r.pose - ref.pose)) if ok else float("nan")
    dfy = np.max(np.abs(r.loads[:, 1] - ref.loads[:, 1])) if ok else float("nan")
    s = r.settings
    print(f"{name:22s} {r.cpu_s:7.3f} {r.rhs_evaluations:7d} {s['n_rhs_calls']:7d} {s['n_steps']:6d} "
          f"{s['n_jacobians']:5d} {s.get('setup_cpu_s', 0.0):7.3f} {dpose:10.5f} {dfy:9.2f}  {r.status}",
          flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", default="63x35")
    ap.add_argument("--quick", action="store_true", help="radau5 and scipy Radau only")
    ap.add_argument("--surrogate", default=None, help="surrogate model for the compiled path")
    ap.add_argument("--repeat", type=int, default=3, help="runs per setting; the fastest is shown")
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
    t_loads = (time.process_time() - t0) / n
    print(f"one loads() call: {t_loads * 1e3:.3f} ms CPU")

    ref = simulate(model, rtol=1e-6, atol=default_atol() / 100, progress=False)
    print(f"reference (radau5, rtol 1e-6, atol default / 100): {ref.cpu_s:.2f} s CPU, "
          f"{ref.rhs_evaluations} evaluations")
    runs = [("radau5", {}), ("Radau", {})]
    if not args.quick:
        runs += [("radau5", {"jac_theta": 0.001}), ("radau5", {"jac_theta": 0.3}),
                 ("BDF", {}), ("LSODA", {}), ("Radau", {"jacobian": "fd"})]
    print(f"{'solver (rtol 1e-4)':22s} {'cpu_s':>7s} {'contact':>7s} {'rhs':>7s} {'steps':>6s} {'jacs':>5s} "
          f"{'setup_s':>7s} {'max|dpose|':>10s} {'max|dFy|N':>9s}")
    results = {}
    for solver, kw in runs:
        # best of --repeat runs: the machine is shared, CPU time of one run varies by ~30 %
        r = min((simulate(model, solver=solver, progress=False, **kw) for _ in range(args.repeat)),
                key=lambda res: res.cpu_s)
        name = solver + "".join(f" {k}={v}" for k, v in kw.items())
        results[name] = r
        _row(name, r, ref)
    r5, rs = results["radau5"], results["Radau"]
    for name, r in (("radau5", r5), ("scipy Radau", rs)):
        overhead = r.cpu_s - r.rhs_evaluations * t_loads - r.time_s.size * t_loads
        print(f"{name}: {r.cpu_s:.3f} s = contact ~{(r.rhs_evaluations + r.time_s.size) * t_loads:.3f} s "
              f"+ integrator/Python ~{overhead:.3f} s ({overhead / r.settings['n_rhs_calls'] * 1e6:.1f} us "
              f"per right-hand side)")
    print(f"radau5 / scipy Radau CPU: {r5.cpu_s / rs.cpu_s:.2f}")

    # ---- compiled path
    q_pose = ref.pose[0].copy()
    fast_model, label = None, "stand-in linear-spring contact (EF stiffness at the start pose)"
    if args.surrogate:
        try:
            from kneesim.surrogate import compiled as _sc  # noqa: F401
            from kneesim.surrogate.model import load_surrogate

            fast_model, label = load_surrogate(args.surrogate), f"surrogate {args.surrogate}"
        except ImportError as exc:
            print(f"(surrogate path unavailable: {exc}; using the stand-in)")
    if fast_model is None:
        fast_model = _stand_in(model, q_pose)
    r = simulate(fast_model, progress=False)
    s = r.settings
    print(f"\ncompiled path, {label}: contact_path={s['contact_path']}, {r.cpu_s * 1e3:.1f} ms CPU per "
          f"cycle, {s['n_rhs_calls']} rhs calls, {s['n_steps']} steps, "
          f"of which {s['integrator_cpu_s'] * 1e3:.1f} ms in the integrator "
          f"({s['integrator_cpu_s'] / s['n_rhs_calls'] * 1e6:.2f} us per rhs call incl. integrator; "
          f"the rest is recording {r.time_s.size} output rows in Python), setup "
          f"{s['setup_cpu_s']:.2f} s, out of box {s.get('surrogate_out_of_box')}")
    data = compiled.pack_run(builtin_profile(), MachineParameters(), ISO_14243_1_2009_CR)
    y, dy, loads = np.zeros(10), np.zeros(10), np.array([0.0, 1000.0, 0.0, 0.0, 0.0, 0.0])
    _rhs_loop(10, y, loads, data, dy)
    m = 200_000
    t0 = time.process_time()
    _rhs_loop(m, y, loads, data, dy)
    print(f"compiled right-hand side without contact (profile, restraints, EOM, 5x5 solve): "
          f"{(time.process_time() - t0) / m * 1e9:.0f} ns per call")


if __name__ == "__main__":
    main()
