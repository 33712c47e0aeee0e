"""Forward dynamic simulation of the Stanmore knee simulator with any contact model.

One job: integrate the five free machine coordinates (tibial AP, ML, IE; femoral SI, VV) under a
load profile, with flexion prescribed, from static equilibrium at t = 0, with a stiff
integrator, and return a :class:`kneesim.dynamics.result.SimulationResult` sampled on an even
time grid. Model, parameters and the solver choice: docs/dynamics.md.

Default solver ``"radau5"``: the compiled Radau IIA integrator (kneesim.dynamics.radau) with the
compiled right-hand side (kneesim.dynamics.compiled), for every contact model. A
*compiled-capable* contact model (its ``compiled_contact()`` returns a numba evaluator and its
packed data, :class:`kneesim.contact.base.ContactModel`: e.g. the Kriging surrogate) runs
entirely compiled; any other model (EF) is called back from the compiled integrator for its
loads only. The run is split into chunks between which Python updates the progress bar, checks
the output samples for divergence and sees Ctrl-C: the first a tenth of a cycle, each later one
as long as ~``_CHUNK_CPU_S`` of CPU at the speed so far (a fast surrogate run is then two
chunks, not ten: each chunk's Python was ~0.1 ms of a ~11 ms cycle; an EF run still ~10 a
cycle). Chunks do not cut steps (the integrator steps past a chunk's end), so the results do
not depend on them.

scipy's ``"Radau"``, ``"BDF"`` and ``"LSODA"`` remain available: their ``OdeSolver`` classes are
stepped by hand (rather than through ``solve_ivp``) so that every accepted step can be checked
for divergence and shown on the progress bar, and a diverged run still returns the samples
computed so far. They integrate the same compiled equations, through the Python callables of
:mod:`kneesim.dynamics.system`; the static start is :mod:`kneesim.dynamics.equilibrium`.

CPU time: ``cpu_s`` covers the integration and the output recording only - after the static
equilibrium (``settings["equilibrium_cpu_s"]``) and after one-time JIT compilation / numba
cache loading (``settings["setup_cpu_s"]``), for every solver alike.

Jacobian: the contact model is the only expensive part of the right-hand side (for EF),
and the contact loads depend on the coordinates only (never on the speeds). The default
``jacobian="contact"`` therefore differences the contact loads in the 5 coordinates (5 contact
evaluations) and differences the cheap remainder of the equations (mass matrix, restraints,
damping) with the contact loads linearised, instead of the 10 full evaluations of a plain
finite-difference Jacobian (``jacobian="fd"``, scipy's own).
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from dataclasses import dataclass

import numpy as np
from scipy import integrate


from kneesim.contact.base import as_contact_model, model_name
from kneesim.dynamics import radau
from kneesim.dynamics.equilibrium import _solve_static, static_equilibrium  # noqa: F401 - also old import path
from kneesim.dynamics.machine import MachineParameters
from kneesim.dynamics.result import MAX_OUTPUT_SAMPLES, SimulationResult
from kneesim.dynamics.system import (  # noqa: F401 - also old import paths
    _FD_STEP,
    _Q_SCALE,
    _RESIDUAL_SCALE,
    SimulationError,
    _Counter,
    _Diverged,
    _resampled,
    _System,
    packable_profile,
)

SOLVERS = {"BDF": integrate.BDF, "Radau": integrate.Radau, "LSODA": integrate.LSODA}
ALL_SOLVERS = ("radau5", *SOLVERS)
_FIRST_CHUNK_CYCLES = 0.1  # radau5: the first chunk's length (cycles), then chunks of ~_CHUNK_CPU_S
_CHUNK_CPU_S = 0.2
JACOBIANS = ("contact", "fd")


class OutOfBoxWarning(UserWarning):
    """A surrogate contact model was queried outside its training box during a simulation."""


@dataclass(frozen=True)
class DivergenceLimits:
    """When a run counts as diverged (checked at each accepted step and output sample).

    no_contact_s: s of zero contact force while the axial load is compressive.
    max_translation_mm: |a|, |m|, |s| beyond this (mm) = runaway.
    max_rotation_deg: |psi|, |phi| beyond this (deg) = runaway.
    max_penetration_ratio: element penetration / layer thickness at which the femur has gone
        through the layer (checked on output samples of models offering ``element_state``).
    """

    no_contact_s: float = 0.02
    max_translation_mm: float = 40.0
    max_rotation_deg: float = 45.0
    max_penetration_ratio: float = 1.0


def default_atol() -> np.ndarray:
    """Absolute tolerances (10,): 1e-4 mm and 2e-6 rad on coordinates, 1e-2 mm/s and
    2e-4 rad/s on speeds."""
    return np.concatenate([1e-4 * _Q_SCALE, 1e-2 * _Q_SCALE])


def _describe(obj):
    """The settings record of a profile or restraint: its ``describe()``, else its repr."""
    from kneesim.dynamics.profile import LoadProfile
    from kneesim.dynamics.restraints import Restraint

    return obj.describe() if isinstance(obj, (LoadProfile, Restraint)) else repr(obj)


def _format_state(t, y, pose) -> str:
    return (
        f"t={t:.6g} s, pose [xt, yt, zt mm, xr, yr, zr deg] = {np.round(pose, 4).tolist()}, "
        f"machine speeds [mm/s, mm/s, rad/s, mm/s, rad/s] = {np.round(y[5:], 4).tolist()}"
    )


class _Radau5Run:
    """One radau5 run: packed data, right-hand side (compiled or Python callback), integrator
    state. Construction does all one-time work (packing, cfunc build / JIT or numba-cache load,
    a zero-length warm-up integration); :meth:`run` integrates in chunks."""

    def __init__(self, model, profile, machine, restraint, y0, t_end, rtol, atol, max_step,
                 limits, jac_theta):
        from kneesim.dynamics import compiled

        profile, self.profile_packing = packable_profile(profile)
        cc = compiled.compiled_contact(model)
        self.compiled = cc is not None
        self.data = compiled.pack_run(profile, machine, restraint, None if cc is None else cc[1])
        self._recorder = None
        if cc is not None:
            self.rhs = compiled.make_compiled_rhs(cc[0])
            self._recorder = compiled.make_compiled_recorder(cc[0])
            self._py = None
        else:
            self._py = compiled.python_contact_rhs(model, self.data)
            self.rhs = self._py.callback
        lim_t, lim_r = limits.max_translation_mm, math.radians(limits.max_rotation_deg)
        self.ybound = np.r_[lim_t, lim_t, lim_r, lim_t, lim_r, np.full(5, np.inf)]
        self.fd_min = np.r_[_FD_STEP, _FD_STEP]
        self.args = (float(t_end), float(rtol), np.asarray(atol, float), float(max_step))
        self.jac_theta = float(jac_theta)
        # the state is [q (5), u (5)] with dq/dt = u exactly (compiled.accelerations_from_applied):
        # radau5 solves its linear systems at half size
        self.second_order = True
        self.y0 = np.asarray(y0, float)
        # warm-up: compiles (or loads from numba's cache) this right-hand side's integrator
        warm = radau.new_state(0.0, self.y0)
        with self._keeping_interrupts():
            radau.integrate(self.rhs, self.data, warm, 0.0, self.args[0], self.args[1], self.args[2],
                            self.args[3], self.fd_min, self.ybound, jac_theta=self.jac_theta,
                            second_order=self.second_order)
        if self._py is not None:
            self._py.raise_interrupt()  # Ctrl-C during the warm-up
        if self._recorder is not None:  # compile the recorder now too (set-up, not run time)
            z1, z6, z3 = np.zeros(1), np.zeros((1, 6)), np.zeros((1, 3))
            self._recorder(z1, self.y0[None, :], 0, 1, self.data, z6, z6.copy(), z3)
        compiled.reset_counts(self.data)
        if self._py is not None:
            self._py.error = None
        self.state = radau.new_state(0.0, self.y0)
        self.status = radau.RUNNING
        self.integrator_cpu_s = 0.0  # CPU inside radau.integrate (the rest of cpu_s: recording)
        self._compiled = compiled

    def counts(self) -> dict:
        return self._compiled.counts(self.data)

    def _keeping_interrupts(self):
        """The Python callback's :meth:`PythonContactRHS.keeping_interrupts` (nothing for a
        compiled contact model, whose integration runs no Python)."""
        return self._py.keeping_interrupts() if self._py is not None else contextlib.nullcontext()

    def contact_evaluations(self) -> int:
        return self.counts()["contact_evaluations"]

    def run(self, t_out, record, bar, first_chunk_s, record_block=None):
        """Integrate to the end in chunks (module docstring: the first ``first_chunk_s`` long,
        in simulated s), calling ``record(t, y)`` for every
        output sample after t = 0 as it is computed; for a compiled contact model the rows'
        poses, loads and applied inputs are computed in compiled code per chunk and handed over
        a chunk at a time: ``record_block(ts (k,), ys (k, 10), (poses (k, 6), loads (k, 6),
        applied (k, 3)))``. Raises _Diverged on failure."""
        t_end, rtol, atol, max_step = self.args
        y_out = np.zeros((t_out.size, 10))
        if self._recorder is not None:
            rows = (np.zeros((t_out.size, 6)), np.zeros((t_out.size, 6)), np.zeros((t_out.size, 3)))
        st = self.state
        k_rec = 1  # t_out[0] = 0 is recorded by the caller
        st.iwork[radau.I_NOUT] = 1
        t_start, cpu_start = st.t, time.process_time()
        while True:
            t_prev = st.t
            cpu_so_far = time.process_time() - cpu_start
            span = first_chunk_s if t_prev <= t_start or cpu_so_far <= 0.0 else \
                (t_prev - t_start) / cpu_so_far * _CHUNK_CPU_S
            t_stop = min(t_end, t_prev + span)
            c0 = time.process_time()
            with self._keeping_interrupts():
                self.status = radau.integrate(self.rhs, self.data, st, t_stop, t_end, rtol, atol,
                                              max_step, self.fd_min, self.ybound, t_out, y_out,
                                              self.jac_theta, second_order=self.second_order)
            self.integrator_cpu_s += time.process_time() - c0
            if self._py is not None:
                self._py.raise_interrupt()  # Ctrl-C inside the contact callback: not a divergence
            n_out = int(st.iwork[radau.I_NOUT])
            if self._recorder is not None:
                self._recorder(t_out, y_out, k_rec, n_out, self.data, *rows)
                record_block(t_out[k_rec:n_out], y_out[k_rec:n_out], tuple(r[k_rec:n_out] for r in rows))
            else:
                for i in range(k_rec, n_out):
                    record(t_out[i], y_out[i])
            k_rec = n_out
            bar.update(st.t - t_prev)
            if self._py is not None and self._py.error is not None:
                err = self._py.error
                raise _Diverged(f"{err or type(err).__name__} (at t={st.t:.6g} s)")
            if self.status < 0:
                y = st.y
                pose = _System.pose(y[:5], math.radians(self._flexion_deg(st.t)))
                if self.status == radau.OUT_OF_BOUNDS:
                    raise _Diverged(
                        f"the machine ran away (beyond {self.ybound[0]} mm / "
                        f"{math.degrees(self.ybound[2]):.6g} deg) at {_format_state(st.t, y, pose)}")
                raise _Diverged(f"the integrator failed ({radau.STATUS_TEXT[self.status]}) at "
                                f"{_format_state(st.t, y, pose)}")
            if self.status == radau.FINISHED:
                break
        if k_rec < t_out.size:  # cannot happen unless the integrator stopped early
            raise _Diverged(f"the integrator stopped at t={st.t:.6g} s before the last sample")

    def _flexion_deg(self, t):
        out = np.empty(6)
        self._compiled.profile_inputs(t, self.data, out)
        return math.degrees(out[0])


class _NoBar:
    """The progress bar of a run without one (a disabled tqdm still costs ~0.15 ms to make: a
    visible share of a ~11 ms surrogate cycle)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def update(self, n):
        pass


def _stack(blocks, k: int, width):
    """Column ``k`` of the output blocks as one array ((m,) if width is None, else (m, width))."""
    shape = (0,) if width is None else (0, width)
    return np.concatenate([b[k] for b in blocks]) if blocks else np.zeros(shape)


def _progress_bar(t_end: float, progress: bool):
    if not progress:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=t_end, unit="s", desc="simulate",
                bar_format="{l_bar}{bar}| {n:.3f}/{total:.3f} s simulated [{elapsed}<{remaining}]")


def simulate(
    contact_model,
    profile=None,
    machine: MachineParameters = MachineParameters(),
    restraint=None,
    cycles: int = 1,
    solver: str = "radau5",
    rtol: float = 1e-4,
    atol=None,
    samples_per_cycle: int = 201,
    progress: bool = True,
    jacobian: str = "contact",
    max_step_s: float | None = None,
    limits: DivergenceLimits = DivergenceLimits(),
    initial_state=None,
    jac_theta: float = 0.1,
) -> SimulationResult:
    """Simulate ``cycles`` cycles of ``profile`` on the simulator with ``contact_model``.

    contact_model: any :class:`kneesim.contact.base.ContactModel` (its declared capabilities are
        used: ``compiled_contact``, ``static_guess``, ``element_state``), or any object with
        ``loads(pose)``.
    profile: a :class:`kneesim.dynamics.profile.LoadProfile` (or anything with ``at``,
        ``flexion`` and ``period_s``); None = the built-in ISO 14243-1-like approximation.
    machine: :class:`MachineParameters`. restraint: a
        :class:`kneesim.dynamics.restraints.Restraint`; None = ISO 14243-1:2009 CR preset.
    solver: ``"radau5"`` (default: the compiled Radau IIA, fastest in
        benchmarks/bench_ef_simulation.py), or scipy's ``"Radau"``, ``"BDF"``, ``"LSODA"``.
        rtol (-), atol (scalar or (10,) in state units; None = :func:`default_atol`).
    samples_per_cycle: output rows per cycle including both ends (>= 101); the grid is even.
    jacobian: scipy solvers: ``"contact"`` (5 contact evaluations per Jacobian) or ``"fd"``
        (scipy's, 10). radau5 always differences the full right-hand side, whose load cache
        makes that 5 contact evaluations too (settings["jacobian"] = "fd-cached").
    jac_theta: radau5 only: keep the Jacobian while Newton contracts faster than this.
    max_step_s: largest integrator step (s); None = period / 50.
    limits: :class:`DivergenceLimits`.
    initial_state: None = static equilibrium at t = 0; else (10,) ``[a mm, m mm, psi rad,
        s mm, phi rad]`` and their rates (for tests and restarts).

    Returns a result with ``status "ok"``, or ``"diverged"`` with a message naming the time and
    state and the samples computed up to then. Raises :class:`SimulationError` when the run
    cannot start (bad settings, no static equilibrium).
    """
    cpu0, wall0 = time.process_time(), time.perf_counter()
    if profile is None:
        from kneesim.dynamics.profile import builtin_profile

        profile = builtin_profile()
    if restraint is None:
        from kneesim.dynamics.restraints import ISO_14243_1_2009_CR

        restraint = ISO_14243_1_2009_CR
    if solver not in ALL_SOLVERS:
        raise SimulationError(f"solver must be one of {', '.join(ALL_SOLVERS)}, got {solver!r}")
    if jacobian not in JACOBIANS:
        raise SimulationError(f"jacobian must be one of {', '.join(JACOBIANS)}, got {jacobian!r}")
    if not (isinstance(cycles, int) and cycles >= 1):
        raise SimulationError(f"cycles must be an integer >= 1, got {cycles!r}")
    if not (isinstance(samples_per_cycle, int) and samples_per_cycle >= 101):
        raise SimulationError(f"samples_per_cycle must be an integer >= 101, got {samples_per_cycle!r}")
    if cycles * (samples_per_cycle - 1) + 1 > MAX_OUTPUT_SAMPLES:
        raise SimulationError(f"cycles={cycles} x samples_per_cycle={samples_per_cycle} gives "
                              f"{cycles * (samples_per_cycle - 1) + 1} output rows, more than the limit of "
                              f"{MAX_OUTPUT_SAMPLES}")
    if not (rtol > 0):
        raise SimulationError(f"rtol must be > 0, got {rtol!r}")
    atol = default_atol() if atol is None else np.broadcast_to(np.asarray(atol, float), (10,)).copy()
    period = float(profile.period_s)
    t_end = cycles * period
    max_step = period / 50 if max_step_s is None else float(max_step_s)
    t_out = np.linspace(0.0, t_end, cycles * (samples_per_cycle - 1) + 1)

    model_label = model_name(contact_model)
    contact_model = as_contact_model(contact_model)
    counter = _Counter(contact_model)
    system = _System(counter, profile, machine, restraint)
    stats0 = contact_model.statistics()
    if initial_state is None:
        q0, static_residual = static_equilibrium(system, guess=contact_model.static_guess())
        y0 = np.concatenate([q0, np.zeros(5)])
    else:
        static_residual = None
        y0 = np.asarray(initial_state, dtype=float)
        if y0.shape != (10,) or not np.all(np.isfinite(y0)):
            raise SimulationError(f"initial_state must be 10 finite numbers, got {initial_state!r}")
    equilibrium_q = y0[:5].copy()
    equilibrium_cpu_s = time.process_time() - cpu0

    settings = {
        "solver": solver, "rtol": rtol, "atol": atol.tolist(), "jacobian": jacobian,
        "max_step_s": max_step, "cycles": cycles, "samples_per_cycle": samples_per_cycle,
        "period_s": period, "machine": machine.as_dict(), "restraint": _describe(restraint),
        "profile": _describe(profile), "contact_model": model_label,
        "limits": {k: getattr(limits, k) for k in limits.__dataclass_fields__},
        "initial_machine_state": y0.tolist(),
        "initial_machine_state_units": "[a mm, m mm, psi rad, s mm, phi rad] and rates per s",
        "start": "static equilibrium at t=0" if initial_state is None else "given initial_state",
        "static_residual_N": static_residual,
        "gravity_note": "gravity_mm_s2 = 0 means the femoral assembly's weight is servo-compensated",
    }
    if solver == "radau5":
        settings["jacobian"] = "fd-cached"
        settings["jac_theta"] = jac_theta
        setup_cpu0 = time.process_time()
        run = _Radau5Run(contact_model, profile, machine, restraint, y0, t_end, rtol, atol,
                         max_step, limits, jac_theta)
        settings["setup_cpu_s"] = time.process_time() - setup_cpu0
        settings["profile_packing"] = run.profile_packing
        settings["contact_path"] = "compiled" if run.compiled else "python-callback"
    else:
        settings["setup_cpu_s"] = 0.0
        jac = system.jacobian if jacobian == "contact" else None
        ode = SOLVERS[solver](system.rhs, 0.0, y0, t_end, rtol=rtol, atol=atol, jac=jac,
                              max_step=max_step)
    settings["equilibrium_cpu_s"] = equilibrium_cpu_s
    cpu0 = time.process_time()

    # output rows in time order, as blocks (t (k,), pose (k, 6), loads (k, 6), applied (k, 3),
    # compartments (k, 6)): a compiled chunk is one block (no per-row Python objects)
    blocks = []
    no_parts = np.full(6, np.nan)
    status, message = "ok", ""
    no_contact_since = None
    k_next = 0

    def record(t, y, computed=None):
        """Append output row t; ``computed`` = (pose, loads, applied) already evaluated."""
        nonlocal no_contact_since
        if computed is not None:
            pose, L, (f_ax, f_ap, t_ie) = computed
            parts = no_parts
            counter.counts["output"] += 1
        else:
            pose, L, (f_ax, f_ap, t_ie), parts = evaluate_row(t, y)
        if not np.any(L) and f_ax > 0:
            no_contact_since = t if no_contact_since is None else no_contact_since
            if t - no_contact_since > limits.no_contact_s:
                raise _Diverged(
                    f"the femur left the insert: no contact for {t - no_contact_since:.3g} s "
                    f"under a compressive axial load of {f_ax:.6g} N at {_format_state(t, y, pose)}"
                )
        else:
            no_contact_since = None
        blocks.append((np.array([t], dtype=float), np.asarray(pose, dtype=float).reshape(1, 6),
                       np.asarray(L, dtype=float).reshape(1, 6), np.array([[f_ax, f_ap, t_ie]], dtype=float),
                       np.asarray(parts, dtype=float).reshape(1, 6)))

    def record_block(ts, ys, computed):
        """``record`` of the rows of a compiled run's chunk (``_Radau5Run.run``): one numpy
        test for contact over the chunk, because per-row Python was a visible share of a
        surrogate cycle (docs/performance.md); row by row only where the contact is or was lost."""
        P, L, A = computed
        if no_contact_since is not None or np.any(~L.any(axis=1) & (A[:, 0] > 0)):
            for i in range(ts.size):
                record(ts[i], ys[i], (P[i], L[i], A[i]))
            return
        counter.counts["output"] += ts.size
        blocks.append((np.array(ts, dtype=float), P, L, A, np.broadcast_to(no_parts, (ts.size, 6))))

    def evaluate_row(t, y):
        fl = system.flexion(t)
        pose = system.pose(y[:5], fl[0])
        state = contact_model.element_state(pose)
        if state is not None:  # e.g. EF: per-compartment figures and the layer check too
            counter.counts["output"] += 1
            L = np.asarray(state.loads, dtype=float)
            parts = contact_model.compartment_vector(state)
            ratio = float(state.max_penetration_ratio)
            if ratio >= limits.max_penetration_ratio:
                raise _Diverged(
                    f"the femur penetrated {ratio:.3g} x the layer thickness (limit "
                    f"{limits.max_penetration_ratio}) at {_format_state(t, y, pose)}"
                )
        else:
            L = counter.loads(pose, "output")
            parts = no_parts
        _, f_ax, f_ap, t_ie = profile.at(t)
        return pose, L, (f_ax, f_ap, t_ie), parts

    n_steps = 0
    with _progress_bar(t_end, progress) as bar:
        try:
            record(0.0, y0)
            k_next = 1
            if solver == "radau5":
                run.run(t_out, record, bar, period * _FIRST_CHUNK_CYCLES, record_block)
                k_next = t_out.size
            while k_next < t_out.size:
                t_prev = ode.t
                msg = ode.step()
                n_steps += 1
                if ode.status == "failed":
                    pose = system.pose(ode.y[:5], system.flexion(ode.t)[0])
                    raise _Diverged(f"the integrator failed ({msg}) at {_format_state(ode.t, ode.y, pose)}")
                y = ode.y
                lim_t = limits.max_translation_mm
                lim_r = math.radians(limits.max_rotation_deg)
                if not np.all(np.isfinite(y)) or np.any(np.abs(y[[0, 1, 3]]) > lim_t) or np.any(
                    np.abs(y[[2, 4]]) > lim_r
                ):
                    pose = system.pose(y[:5], system.flexion(ode.t)[0])
                    raise _Diverged(
                        f"the machine ran away (beyond {lim_t} mm / {limits.max_rotation_deg} deg) "
                        f"at {_format_state(ode.t, y, pose)}"
                    )
                if k_next < t_out.size and t_out[k_next] <= ode.t:
                    dense = ode.dense_output()
                    while k_next < t_out.size and t_out[k_next] <= ode.t:
                        record(t_out[k_next], dense(t_out[k_next]))
                        k_next += 1
                bar.update(ode.t - t_prev)
                if ode.status == "finished" and k_next < t_out.size:
                    record(t_out[k_next], ode.y)
                    k_next += 1
        except _Diverged as exc:
            status, message = "diverged", f"simulation diverged: {exc}"
    cpu_s, wall_s = time.process_time() - cpu0, time.perf_counter() - wall0
    if solver == "radau5":
        c = run.state.counters()
        n_steps = c["n_steps"]
        counter.counts["jacobian"] = 5 * c["njev"]  # q columns; the u columns hit the load cache
        counter.counts["rhs"] = run.contact_evaluations() - counter.counts["jacobian"]
        settings.update({"n_rhs_calls": c["nfev"], "n_jacobians": c["njev"], "n_lu": c["nlu"],
                         "n_rejected": c["n_rejected"], "n_newton": c["n_newton"],
                         "integrator_cpu_s": run.integrator_cpu_s,
                         "integrator_status": radau.STATUS_TEXT.get(run.status, str(run.status))})
        if run.compiled:
            box = run.counts()
            settings["surrogate_queries"] = box["contact_evaluations"]
            settings["surrogate_out_of_box"] = box["out_of_box"]
            if box["out_of_box"]:  # reported once, at the end (not per call)
                warnings.warn(
                    f"{box['out_of_box']} of {box['contact_evaluations']} contact-model queries were "
                    f"outside the surrogate's training box (extrapolated)", OutOfBoxWarning, stacklevel=2)
    else:
        settings.update({"n_rhs_calls": int(ode.nfev), "n_jacobians": int(ode.njev),
                         "n_lu": int(getattr(ode, "nlu", 0))})
    stats1 = contact_model.statistics()
    if stats1 is not None:  # this run's share of the model's running counters (static start included)
        settings["contact_model_statistics"] = {k: v - (stats0 or {}).get(k, 0) for k, v in stats1.items()}
    settings.update({
        "n_steps": n_steps,
        "contact_evaluations": dict(counter.counts),
        "equilibrium_machine_q": equilibrium_q.tolist(),
    })
    return SimulationResult(
        time_s=_stack(blocks, 0, None),
        pose=_stack(blocks, 1, 6),
        loads=_stack(blocks, 2, 6),
        applied=_stack(blocks, 3, 3),
        compartments=_stack(blocks, 4, 6),
        status=status,
        message=message,
        cpu_s=cpu_s,
        wall_s=wall_s,
        rhs_evaluations=counter.counts["rhs"] + counter.counts["jacobian"],
        solver=solver,
        settings=settings,
    )
