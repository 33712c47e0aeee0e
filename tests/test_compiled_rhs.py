"""The compiled simulator right-hand side (kneesim.dynamics.compiled) against the Python one:
profile, restraints, relative pose, whole dy/dt (compiled and Python-callback paths), load
cache, out-of-box counting, and radau5 simulations against scipy's Radau."""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass

import numpy as np
import pytest
from numba import njit

from kneesim.contact.base import ContactModel
from kneesim.dynamics import compiled, equations, radau
from kneesim.dynamics.machine import MachineParameters, relative_pose
from kneesim.dynamics.profile import builtin_profile
from kneesim.dynamics.restraints import ISO_14243_1_2002, ISO_14243_1_2009_CR
from kneesim.dynamics.simulate import _Counter, _System, simulate

# a coupled linear contact (N, N mm per mm, deg): SI stiff, the rest softer, some coupling
K = np.diag([150.0, 2500.0, 120.0, 4e4, 3e3, 2e3])
K[0, 1] = K[1, 0] = 30.0
K[3, 2] = 800.0
K[4, 0] = 400.0


@dataclass(frozen=True)
class PySpring(ContactModel):
    """Python linear contact: loads = -K @ pose."""

    K: np.ndarray

    def loads(self, pose):
        return -self.K @ np.asarray(pose, dtype=float)


@dataclass(frozen=True)
class CompiledSpring(PySpring):
    """The same contact, compiled-capable (``compiled_contact``), with a box for out-of-box counts."""

    box: tuple = (np.inf,) * 6

    def compiled_contact(self):
        return compiled.linear_spring_loads_packed, compiled.pack_linear_spring(self.K, box=self.box)


def _ptr(a):
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


def _call(fn, t, y, data):
    dy = np.zeros(10)
    fn(t, _ptr(y), _ptr(dy), _ptr(data))
    return dy


def _random_states(rng, n):
    for _ in range(n):
        y = np.r_[rng.uniform(-6, 6, 2), rng.uniform(-0.2, 0.2), rng.uniform(-3, 3), rng.uniform(-0.1, 0.1),
                  rng.uniform(-50, 50, 5) * np.array([1, 1, 0.05, 1, 0.05])]
        yield rng.uniform(0.0, 3.0), y


def test_profile_packing_equals_the_profile():
    prof = builtin_profile(period_s=1.3)
    data = compiled.pack_run(prof, MachineParameters(), ISO_14243_1_2009_CR)
    out = np.empty(6)
    for t in np.r_[np.linspace(0.0, 2.6, 263), 1.3 - 1e-12, 0.65]:
        compiled.profile_inputs(t, data, out)
        deg, rate, acc = prof.flexion(t)
        _, f_ax, f_ap, t_ie = prof.at(t)
        np.testing.assert_allclose(out, [math.radians(deg), math.radians(rate), math.radians(acc),
                                         f_ax, f_ap, 1e3 * t_ie], rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("restraint", [ISO_14243_1_2009_CR, ISO_14243_1_2002])
def test_restraints_and_pose_equal_the_python_ones(restraint):
    data = compiled.pack_run(builtin_profile(), MachineParameters(), restraint)
    pose = np.empty(6)
    for x in np.linspace(-8.0, 8.0, 33):
        q = np.array([x, 1.0, math.radians(x * 1.5), -0.5, 0.03])
        f_ap, t_ie = compiled.restraint_loads(q, data)
        assert f_ap == pytest.approx(restraint.ap_force_N(x), abs=1e-12)
        assert t_ie == pytest.approx(restraint.ie_torque_Nmm(math.degrees(q[2])), abs=1e-9)
        compiled.relative_pose_into(q, 0.4, pose)
        np.testing.assert_allclose(pose, relative_pose(q, 0.4), atol=1e-12)


def _numpy_rhs(model, prof, mp, rs, t, y):
    """dy/dt from the numpy pieces, independent of the compiled equations: ``LoadProfile.at`` /
    ``flexion``, ``Restraint.*``, ``machine.relative_pose``, ``equations.accelerations``."""
    q, u = y[:5], y[5:]
    deg, rate, acc = prof.flexion(t)
    fl = (math.radians(deg), math.radians(rate), math.radians(acc))
    _, f_ax, f_ap, t_ie = prof.at(t)
    applied = (f_ax, f_ap + rs.ap_force_N(float(q[0])), 1e3 * t_ie + rs.ie_torque_Nmm(math.degrees(q[2])))
    loads = model.loads(relative_pose(q, fl[0]))
    return np.concatenate([u, equations.accelerations(q, u, fl, loads, applied, mp.vector())])


@pytest.mark.parametrize("path", ["compiled", "python", "system"])
def test_rhs_equals_the_numpy_equations(path):
    """The compiled right-hand sides (compiled contact, Python callback, and the Python
    callables scipy's solvers use) against the numpy evaluation of the same equations."""
    prof, mp, rs = builtin_profile(), MachineParameters(gravity_mm_s2=9810.0), ISO_14243_1_2009_CR
    model = CompiledSpring(K)
    system = _System(_Counter(PySpring(K)), prof, mp, rs)
    if path == "compiled":
        data = compiled.pack_run(prof, mp, rs, model.compiled_contact()[1])
        fn = ctypes.cast(compiled.make_compiled_rhs(compiled.linear_spring_loads_packed).address,
                         compiled.RHS_CFUNC_TYPE)
    elif path == "python":
        data = compiled.pack_run(prof, mp, rs)
        rhs = compiled.python_contact_rhs(PySpring(K), data)
        fn = rhs.callback
    for t, y in _random_states(np.random.default_rng(1), 25):
        ref = _numpy_rhs(PySpring(K), prof, mp, rs, t, y)
        dy = system.rhs(t, y) if path == "system" else _call(fn, t, y, data)
        np.testing.assert_allclose(dy, ref, rtol=1e-10, atol=1e-10 * np.max(np.abs(ref)))
    if path == "system":
        assert system.counter.counts["rhs"] == 25
    else:
        assert compiled.counts(data)["contact_evaluations"] == 25


def test_mass_solve_equals_numpy_on_spd_matrices():
    """The simulator's LDL^T mass-matrix solve against numpy, on the machine's own mass matrix
    along the profile and on random SPD matrices up to condition ~1e8."""
    rng = np.random.default_rng(3)
    prof, mp = builtin_profile(), MachineParameters()
    mats = []
    for t in np.linspace(0.0, prof.period_s, 7):
        M = np.empty((5, 5))
        q = rng.normal(scale=[2.0, 2.0, 0.1, 3.0, 0.05])
        compiled._mass_matrix_into(q, prof.flexion(t)[0], np.asarray(mp.vector(), float), M)
        mats.append(M)
    for cond in (1e2, 1e5, 1e8):
        Q, _ = np.linalg.qr(rng.normal(size=(5, 5)))
        mats.append(Q @ np.diag(np.geomspace(1.0, cond, 5)) @ Q.T)
    for M in mats:
        f = rng.normal(size=5)
        ref = np.linalg.solve(M, f)
        x, A = f.copy(), M.copy()
        compiled.solve_mass(A, x)
        np.testing.assert_allclose(M @ x, f, rtol=0, atol=1e-12 * np.linalg.cond(M) * np.abs(f).max())
        np.testing.assert_allclose(x, ref, rtol=1e-12 * np.linalg.cond(M), atol=0)


def test_static_residual_equals_the_numpy_forcing_at_rest():
    from kneesim.dynamics.system import _RESIDUAL_SCALE

    prof, mp, rs = builtin_profile(), MachineParameters(gravity_mm_s2=9810.0), ISO_14243_1_2002
    system = _System(_Counter(PySpring(K)), prof, mp, rs)
    for t, y in _random_states(np.random.default_rng(2), 10):
        q = y[:5]
        deg, rate, acc = prof.flexion(t)
        fl = (math.radians(deg), math.radians(rate), math.radians(acc))
        _, f_ax, f_ap, t_ie = prof.at(t)
        applied = (f_ax, f_ap + rs.ap_force_N(float(q[0])), 1e3 * t_ie + rs.ie_torque_Nmm(math.degrees(q[2])))
        loads = PySpring(K).loads(relative_pose(q, fl[0]))
        ref = equations.forcing(q, np.zeros(5), fl, loads, applied, mp.vector()) / _RESIDUAL_SCALE
        np.testing.assert_allclose(system.static_residual(t, q), ref, rtol=1e-10, atol=1e-10 * np.max(np.abs(ref)))


def test_load_cache_skips_velocity_only_changes_and_counts_out_of_box():
    prof, mp, rs = builtin_profile(), MachineParameters(), ISO_14243_1_2009_CR
    model = CompiledSpring(K, box=(1.0,) * 6)
    data = compiled.pack_run(prof, mp, rs, model.compiled_contact()[1])
    fn = ctypes.cast(compiled.make_compiled_rhs(compiled.linear_spring_loads_packed).address,
                     compiled.RHS_CFUNC_TYPE)
    y = np.zeros(10)
    _call(fn, 0.0, y, data)
    y[5:] = 3.0  # speeds only: same pose, no new contact evaluation
    _call(fn, 0.0, y, data)
    assert compiled.counts(data) == {"contact_evaluations": 1, "out_of_box": 0, "failed": 0}
    y[3] = -2.0  # yt = -2 mm: outside the 1 mm box
    _call(fn, 0.0, y, data)
    assert compiled.counts(data) == {"contact_evaluations": 2, "out_of_box": 1, "failed": 0}
    compiled.reset_counts(data)
    assert compiled.counts(data)["contact_evaluations"] == 0


def test_python_contact_errors_are_kept_not_lost():
    class Broken:
        def loads(self, pose):
            return np.full(6, np.nan)

    data = compiled.pack_run(builtin_profile(), MachineParameters(), ISO_14243_1_2009_CR)
    rhs = compiled.python_contact_rhs(Broken(), data)
    dy = _call(rhs.callback, 0.1, np.zeros(10), data)
    assert np.all(np.isnan(dy)) and "loads" in str(rhs.error)


def _spring_case():
    # AP and IE restraint plus a contact spring: a lively, smooth trajectory over the cycle
    return CompiledSpring(K), PySpring(K)


def test_radau5_compiled_equals_scipy_radau():
    compiled_model, py_model = _spring_case()
    ref = simulate(py_model, solver="Radau", rtol=1e-8, atol=1e-9, progress=False)
    fast = simulate(compiled_model, solver="radau5", rtol=1e-8, atol=1e-9, progress=False)
    assert fast.status == ref.status == "ok"
    assert fast.settings["contact_path"] == "compiled"
    # tolerance-level agreement (mm, deg; N, N mm)
    np.testing.assert_allclose(fast.pose, ref.pose, atol=1e-5)
    np.testing.assert_allclose(fast.loads, ref.loads, atol=1e-2 * 1e-3 * np.abs(ref.loads).max() + 1e-3)
    assert fast.settings["surrogate_queries"] == fast.rhs_evaluations > 0
    assert fast.settings["surrogate_out_of_box"] == 0
    assert fast.settings["setup_cpu_s"] >= 0 and fast.cpu_s > 0
    # the Python-callback path integrates the same equations
    slow = simulate(py_model, solver="radau5", rtol=1e-8, atol=1e-9, progress=False)
    assert slow.settings["contact_path"] == "python-callback"
    np.testing.assert_allclose(slow.pose, fast.pose, atol=1e-9)


def test_compiled_output_rows_equal_the_python_evaluation():
    """Output rows of a compiled run are computed in compiled code: the same poses, loads and
    applied inputs as evaluating the model and the profile in Python."""
    compiled_model, py_model = _spring_case()
    fast = simulate(compiled_model, progress=False)
    np.testing.assert_allclose(fast.loads, np.array([py_model.loads(p) for p in fast.pose]), rtol=1e-12, atol=1e-9)
    from kneesim.dynamics.profile import builtin_profile

    prof = builtin_profile()
    expect = np.array([prof.at(t)[1:] for t in fast.time_s])
    np.testing.assert_allclose(fast.applied, expect, rtol=1e-10, atol=1e-9)
    assert fast.settings["contact_evaluations"]["output"] == fast.time_s.size


@dataclass(frozen=True)
class NarrowSpring(PySpring):
    """A contact defined only in a 0.1 mm window of yt around -10 mm (NaN elsewhere, as a model
    that refuses to extrapolate), with an optional static guess inside the window."""

    guess: tuple | None = None

    def loads(self, pose):
        pose = np.asarray(pose, dtype=float)
        if not -10.1 <= pose[1] <= -10.0:
            return np.full(6, np.nan)
        return -self.K @ (pose - np.array([0.0, -10.0, 0.0, 0.0, 0.0, 0.0]))

    def static_guess(self):
        return None if self.guess is None else np.asarray(self.guess)


def test_static_start_searches_from_the_models_guess():
    from kneesim.dynamics.simulate import SimulationError

    with pytest.raises(SimulationError, match="no static equilibrium"):
        simulate(NarrowSpring(K), progress=False)  # the scan from pose zero steps over the window
    from kneesim.dynamics.simulate import _Counter, _System, static_equilibrium
    from kneesim.dynamics.machine import MachineParameters
    from kneesim.dynamics.profile import builtin_profile
    from kneesim.dynamics.restraints import ISO_14243_1_2009_CR

    model = NarrowSpring(K, guess=(0.0, 0.0, 0.0, -10.05, 0.0))
    system = _System(_Counter(model), builtin_profile(), MachineParameters(), ISO_14243_1_2009_CR)
    q, residual = static_equilibrium(system, guess=model.static_guess())
    f_ax = builtin_profile().at(0.0)[1]
    assert -10.1 < q[3] < -10.0
    assert model.loads(relative_pose(q, 0.0))[1] == pytest.approx(f_ax, rel=1e-5)  # contact Fy carries the load
    assert residual < 1e-6 * f_ax


def test_out_of_box_queries_are_warned_about_once_at_the_end():
    from kneesim.dynamics.simulate import OutOfBoxWarning

    small_box = CompiledSpring(K, box=(0.05,) * 6)  # the trajectory leaves this box
    with pytest.warns(OutOfBoxWarning) as record:
        res = simulate(small_box, progress=False)
    assert len(record) == 1
    assert str(res.settings["surrogate_out_of_box"]) in str(record[0].message)
    assert res.settings["surrogate_out_of_box"] > 0


def test_capabilities_are_declared_not_sniffed():
    """A model offers capabilities by subclassing ContactModel: a look-alike with a
    ``compiled_contact`` attribute but no declaration runs on its ``loads`` alone, and an
    object without ``loads`` is refused by name."""
    from kneesim.contact.base import as_contact_model
    from kneesim.dynamics.simulate import simulate as run

    class LookAlike:
        def loads(self, pose):
            return PySpring(K).loads(pose)

        def compiled_contact(self):  # pragma: no cover - must not be called
            raise AssertionError("an undeclared capability was used")

    res = run(LookAlike(), progress=False, samples_per_cycle=101)
    assert res.status == "ok" and res.settings["contact_path"] == "python-callback"
    assert res.settings["contact_model"] == "LookAlike"
    assert as_contact_model(CompiledSpring(K)).compiled_contact() is not None
    with pytest.raises(TypeError, match="loads"):
        as_contact_model(object())


@njit
def _rimmed_spring_loads(pose, cdata, out):
    """The linear spring, with no contact at all past |xt| = 1 mm (a rim the femur slides off)."""
    inside = compiled.linear_spring_loads_packed(pose, cdata, out)
    if abs(pose[0]) > 1.0:
        out[:] = 0.0
    return inside


@dataclass(frozen=True)
class PyRimmedSpring(PySpring):
    def loads(self, pose):
        return np.zeros(6) if abs(pose[0]) > 1.0 else super().loads(pose)


@dataclass(frozen=True)
class CompiledRimmedSpring(PyRimmedSpring):
    def compiled_contact(self):
        return _rimmed_spring_loads, compiled.pack_linear_spring(self.K)


def test_losing_contact_is_recorded_alike_on_both_paths():
    """A femur that slides off the contact: the compiled run (rows handed over a chunk at a time)
    and the Python-callback run (row by row) record the same rows and stop alike."""
    fast = simulate(CompiledRimmedSpring(K), progress=False)
    slow = simulate(PyRimmedSpring(K), progress=False)
    assert fast.status == slow.status == "diverged"
    assert fast.message == slow.message
    assert 1 < fast.time_s.size < 201
    np.testing.assert_array_equal(fast.time_s, slow.time_s)
    np.testing.assert_allclose(fast.loads, slow.loads, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(fast.pose, slow.pose, rtol=1e-12, atol=1e-12)
    assert "the femur left the insert: no contact for" in fast.message


def test_a_compiled_rhs_writes_nothing_to_numba_s_disk_cache():
    """make_compiled_rhs's cfunc closes over the contact function, whose pickle (numba's cache
    key for a closure) differs in every process: a cached cfunc missed every time and added an
    entry (~350 kB) to dynamics/__pycache__. It is compiled per process instead."""
    from pathlib import Path

    cache_dir = Path(compiled.__file__).resolve().parent / "__pycache__"

    def entries():
        return {p.name: p.stat().st_mtime_ns for p in cache_dir.glob("compiled.make_compiled_rhs*")} \
            if cache_dir.is_dir() else {}

    before = entries()

    @njit
    def fresh_spring(pose, cdata, out):  # a contact function no earlier call has seen
        return compiled.linear_spring_loads_packed(pose, cdata, out)

    rhs = compiled.make_compiled_rhs(fresh_spring)
    data = compiled.pack_linear_spring(K)
    assert rhs.address and entries() == before
    assert compiled.make_compiled_rhs(fresh_spring) is rhs  # memoised in the process
    del data
