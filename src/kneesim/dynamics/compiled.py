"""The simulator's right-hand side compiled with numba, for the compiled integrator (radau.py).

One job: evaluate ``dy/dt`` of the Stanmore simulator (y = [q (5), u (5)], units of machine.py)
without the Python interpreter: load profile (periodic cubic spline), restraint springs,
machine coordinates -> relative pose, equations of motion (the array form of
``generated/eom.py``, compiled unchanged) and the 5x5 solve. Everything a run needs is packed
into ONE flat float64 array (:func:`pack_run`) that the integrator passes as the ``data``
pointer of :data:`kneesim.dynamics.radau.RHS_SIG`.

Two right-hand sides share :func:`accelerations_core` (the only copy of the dynamics):

- :func:`make_compiled_rhs` (a numba ``cfunc``) for contact models with a compiled evaluator
  (``ContactModel.compiled_contact()``: ``contact_loads(pose (6,), data (k,), out (6,)) -> bool``,
  True = query inside the model's box; e.g. the Kriging surrogate): the whole step is compiled;
- :func:`python_contact_rhs` (a ``ctypes`` callback) for Python contact models (EF): the compiled
  parts run through numba dispatch and only ``model.loads(pose)`` is Python.

Contact loads depend on (t, q) only, so both cache the last pose's loads in the data array:
the velocity columns of the finite-difference Jacobian then cost no contact evaluation. The
per-call work vectors (profile inputs, pose, loads, applied, forcing) live in a scratch block of
the same array; only the 5x5 mass matrix and its pivots are allocated per call (a 2-D view of
the block is typed A-layout by numba and costs more than the allocation).

Layout of the data array (float64; offsets are stored in the header, read them, never assume):

======================  =====================================================================
slot / block            content
======================  =====================================================================
``H_LEN``               total length
``H_VERSION``           layout version (:data:`LAYOUT_VERSION`)
``H_PARAMS``            offset of the 20 machine parameters (``MachineParameters.vector()``)
``H_RESTRAINT``         offset of the restraint block ``RS_*``: [ap_anterior N/mm,
                        ap_posterior N/mm, ap_band mm, ie N·mm/deg, ie_band deg]
``H_PROFILE``           offset of the profile block ``PR_*``: [period s, n_knots k+1,
                        knots (k+1) %, coef (k*4*4)] (``LoadProfile.spline_coefficients()``)
``H_CONTACT``           offset of the contact model's own packed array
``H_CONTACT_LEN``       its length
``H_CACHE``             offset of the load cache ``CA_*``: [valid flag, t, pose (6), loads (6)]
``H_COUNT``             offset of [contact evaluations, out-of-box queries, failed queries]
                        (``C_*``)
``H_SCRATCH``           offset of the scratch block ``S_*`` (:data:`SCRATCH_LEN`; written by
                        every call)
======================  =====================================================================

These functions are the one implementation of the simulator's equations of motion: the
compiled integrator calls them through the right-hand sides below, and scipy's solvers and the
static solve through :class:`kneesim.dynamics.system._System` (a packed run without contact
data; see there for the two small formulas it keeps in numpy).
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import math
import sys

import numpy as np
from numba import cfunc, njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from kneesim.contact.base import as_contact_model
from kneesim.dynamics.generated import eom
from kneesim.dynamics.radau import RHS_SIG

LAYOUT_VERSION = 3.0
(H_LEN, H_VERSION, H_PARAMS, H_RESTRAINT, H_PROFILE, H_CONTACT, H_CONTACT_LEN, H_CACHE,
 H_COUNT, H_SCRATCH) = range(10)
HEADER = 16
N_STATE = 10
C_EVALS, C_OUT_OF_BOX, C_FAILED = range(3)
RS_AP_ANTERIOR, RS_AP_POSTERIOR, RS_AP_BAND, RS_IE, RS_IE_BAND = range(5)  # restraint block
PR_PERIOD, PR_N_KNOTS, PR_KNOTS = range(3)  # profile block: knots from PR_KNOTS, then coef
CA_VALID, CA_T, CA_POSE, CA_LOADS, CACHE_LEN = 0, 1, 2, 8, 14  # load cache block
# scratch block: profile inputs (6), pose (6), contact loads (6), applied (3), forcing (5),
# mass matrix (5 x 5): nothing is allocated per right-hand side
S_INPUTS, S_POSE, S_LOADS, S_APPLIED, S_FORCING, S_MASS = 0, 6, 12, 18, 21, 26
SCRATCH_LEN = 51

_mass_matrix_into = njit(cache=True, _nrt=False)(eom.mass_matrix_into)
_forcing_into = njit(cache=True, _nrt=False)(eom.forcing_into)


@intrinsic
def _view(typingctx, arr, offset, shape):
    """C-contiguous view of shape ``shape`` (a tuple of ints) of a 1-D float64 array or a
    ``float64*`` starting at ``arr[offset]``, with no reference counting (no meminfo): part of
    the run's data as a matrix without ``reshape``, which calls a C helper on every call (a
    visible share of a surrogate right-hand side; docs/performance.md), and without ``carray``,
    which an ``_nrt=False`` function cannot call. For the uncounted right-hand-side chain only;
    the caller keeps the memory alive and in bounds (not checked)."""
    pointer = isinstance(arr, types.CPointer) and arr.dtype == types.float64
    if not ((pointer or (isinstance(arr, types.Array) and arr.ndim == 1 and arr.dtype == types.float64))
            and isinstance(offset, types.Integer) and isinstance(shape, types.UniTuple)
            and isinstance(shape.dtype, types.Integer)):
        return None
    ndim = shape.count
    result = types.Array(types.float64, ndim, "C")

    def codegen(context, builder, signature, args):
        base = args[0] if pointer else context.make_array(signature.args[0])(context, builder, args[0]).data
        start = context.cast(builder, args[1], signature.args[1], types.intp)
        dims = [context.cast(builder, builder.extract_value(args[2], k), shape.dtype, types.intp)
                for k in range(ndim)]
        itemsize = context.get_constant(types.intp, 8)
        strides = [itemsize]
        for k in range(ndim - 1, 0, -1):
            strides.insert(0, builder.mul(strides[0], dims[k]))
        view = context.make_array(result)(context, builder)
        context.populate_array(view, data=builder.gep(base, [start]),
                               shape=cgutils.pack_array(builder, dims),
                               strides=cgutils.pack_array(builder, strides),
                               itemsize=itemsize, meminfo=None)
        return view._getvalue()

    return result(arr, offset, shape), codegen


@njit(cache=True, _nrt=False)
def solve_mass(M, f):
    """Solve ``M x = f`` in place in ``f`` (5,) for the symmetric positive definite mass matrix
    ``M`` (5, 5), whose lower triangle is overwritten by its LDL^T factors (L unit lower, D on the
    diagonal). Why LDL^T and not a pivoting LU: M is SPD (tests/test_dynamics.py), which needs
    no pivoting, half the work and no square roots; with the size fixed the loops unroll."""
    for j in range(5):
        d = M[j, j]
        for k in range(j):
            d -= M[j, k] * M[j, k] * M[k, k]
        M[j, j] = d
        inv = 1.0 / d
        for i in range(j + 1, 5):
            s = M[i, j]
            for k in range(j):
                s -= M[i, k] * M[j, k] * M[k, k]
            M[i, j] = s * inv
    for i in range(5):  # L z = f
        s = f[i]
        for k in range(i):
            s -= M[i, k] * f[k]
        f[i] = s
    for i in range(4, -1, -1):  # L^T x = D^-1 z
        s = f[i] / M[i, i]
        for k in range(i + 1, 5):
            s -= M[k, i] * f[k]
        f[i] = s


def pack_run(profile, machine, restraint, contact_data=None) -> np.ndarray:
    """The flat data array (layout in the module docstring) for one run.

    profile: a ``LoadProfile`` (anything with ``spline_coefficients()`` and ``period_s``);
    machine: ``MachineParameters``; restraint: ``Restraint``; contact_data: the compiled contact
    model's packed float64 array (None = empty)."""
    knots, coef = profile.spline_coefficients()
    knots = np.asarray(knots, dtype=float)
    coef = np.asarray(coef, dtype=float)
    if coef.shape != (knots.size - 1, 4, 4):
        raise ValueError(f"profile spline coefficients have shape {coef.shape}, expected "
                         f"{(knots.size - 1, 4, 4)} for {knots.size} knots")
    params = np.asarray(machine.vector(), dtype=float)
    rest = np.array([restraint.ap_anterior_N_per_mm, restraint.ap_posterior_N_per_mm,
                     restraint.ap_dead_band_mm, restraint.ie_Nmm_per_deg, restraint.ie_dead_band_deg],
                    dtype=float)
    prof = np.concatenate([[float(profile.period_s), float(knots.size)], knots, coef.ravel()])
    contact = np.zeros(0) if contact_data is None else np.asarray(contact_data, dtype=np.float64).ravel()
    blocks = [params, rest, prof, contact, np.zeros(CACHE_LEN), np.zeros(3), np.zeros(SCRATCH_LEN)]
    header = np.zeros(HEADER)
    offsets, pos = [], HEADER
    for b in blocks:
        offsets.append(pos)
        pos += b.size
    header[H_LEN], header[H_VERSION] = pos, LAYOUT_VERSION
    header[H_PARAMS], header[H_RESTRAINT], header[H_PROFILE] = offsets[:3]
    header[H_CONTACT], header[H_CONTACT_LEN] = offsets[3], contact.size
    header[H_CACHE], header[H_COUNT], header[H_SCRATCH] = offsets[4], offsets[5], offsets[6]
    return np.concatenate([header, *blocks])


def counts(data: np.ndarray) -> dict:
    """Counters of a packed run: ``contact_evaluations``, ``out_of_box`` and ``failed`` queries."""
    o = int(data[H_COUNT])
    return {"contact_evaluations": int(data[o + C_EVALS]), "out_of_box": int(data[o + C_OUT_OF_BOX]),
            "failed": int(data[o + C_FAILED])}


def reset_counts(data: np.ndarray) -> None:
    """Zero the counters and invalidate the load cache (in place)."""
    data[int(data[H_COUNT]):int(data[H_COUNT]) + 3] = 0.0
    data[int(data[H_CACHE]) + CA_VALID] = 0.0


@njit(cache=True, _nrt=False)
def profile_inputs(t, data, out):
    """Profile at ``t`` s into ``out`` (6,): flexion (rad, rad/s, rad/s^2), axial N, AP N,
    IE N·mm - the same piecewise cubics as ``LoadProfile.at`` / ``flexion``."""
    o = int(data[H_PROFILE])
    period = data[o + PR_PERIOD]
    nk = int(data[o + PR_N_KNOTS])
    k0 = o + PR_KNOTS
    knots = data[k0:k0 + nk]
    coef = _view(data, k0 + nk, (nk - 1, 4, 4))
    p = (t / period) % 1.0 * 100.0
    i = min(np.searchsorted(knots, p, side="right") - 1, nk - 2)
    d = p - knots[i]
    rate = 100.0 / period
    c0, c1, c2, c3 = coef[i, 0, 0], coef[i, 0, 1], coef[i, 0, 2], coef[i, 0, 3]
    deg2rad = math.pi / 180.0
    out[0] = (((c0 * d + c1) * d + c2) * d + c3) * deg2rad
    out[1] = ((3.0 * c0 * d + 2.0 * c1) * d + c2) * rate * deg2rad
    out[2] = (6.0 * c0 * d + 2.0 * c1) * rate * rate * deg2rad
    for k in range(1, 4):
        a0, a1, a2, a3 = coef[i, k, 0], coef[i, k, 1], coef[i, k, 2], coef[i, k, 3]
        out[2 + k] = ((a0 * d + a1) * d + a2) * d + a3
    out[5] *= 1e3  # N·m -> N·mm


@njit(cache=True, _nrt=False)
def restraint_loads(q, data):
    """(AP force N, IE torque N·mm) of the restraint springs at machine coordinates q."""
    o = int(data[H_RESTRAINT])
    x = q[0]
    k = data[o + RS_AP_ANTERIOR] if x > 0.0 else data[o + RS_AP_POSTERIOR]
    f_ap = -k * math.copysign(max(abs(x) - data[o + RS_AP_BAND], 0.0), x)
    a = q[2] * 180.0 / math.pi
    t_ie = -data[o + RS_IE] * math.copysign(max(abs(a) - data[o + RS_IE_BAND], 0.0), a)
    return f_ap, t_ie


@njit(cache=True, _nrt=False)
def relative_pose_into(q, theta, pose):
    """``machine.relative_pose`` into ``pose`` (6,) [mm, deg]."""
    a, m, psi, s, phi = q[0], q[1], q[2], q[3], q[4]
    c, sn = math.cos(psi), math.sin(psi)
    pose[0] = -c * a + sn * m
    pose[1] = s
    pose[2] = -sn * a - c * m
    pose[3] = phi * 180.0 / math.pi
    pose[4] = -psi * 180.0 / math.pi
    pose[5] = theta * 180.0 / math.pi


@njit(cache=True, inline="always")  # inlined: an _nrt=False function cannot return a view
def scratch(data, offset, n):
    """View (n,) of the scratch block at ``offset`` (one of the ``S_*`` constants)."""
    o = int(data[H_SCRATCH]) + offset
    return data[o:o + n]


@njit(cache=True, _nrt=False)
def contact_pose(theta, y, data, pose):
    """Relative pose (6,) of state ``y`` at flexion ``theta`` rad into ``pose``; True when it
    differs from the cached pose (the caller must then evaluate the contact and
    :func:`store_loads`)."""
    relative_pose_into(y, theta, pose)
    o = int(data[H_CACHE])
    if data[o + CA_VALID] == 0.0:
        return True
    for k in range(6):
        if pose[k] != data[o + CA_POSE + k]:
            return True
    return False


@njit(cache=True, _nrt=False)
def store_loads(data, t, pose, loads):
    """Put ``loads`` (6,) of ``pose`` in the cache and count one contact evaluation."""
    o = int(data[H_CACHE])
    data[o + CA_VALID] = 1.0
    data[o + CA_T] = t
    for k in range(6):
        data[o + CA_POSE + k] = pose[k]
        data[o + CA_LOADS + k] = loads[k]
    data[int(data[H_COUNT]) + C_EVALS] += 1.0


@njit(cache=True)
def cached_loads(data):
    """View (6,) of the cached contact loads (N, N·mm)."""
    o = int(data[H_CACHE]) + CA_LOADS
    return data[o:o + 6]


# Reference counting: the right-hand-side chain below (accelerations_*, scratch, the compiled
# rhs) is compiled with _nrt=False - it allocates nothing and only takes views of the run's
# data, and numba's incref/decref calls on them were a visible share of a surrogate cycle. A
# counted caller must not take a view returned by an _nrt=False function (it would decref what
# was never incref'd): cached_loads, which Python code calls, stays counted, and the compiled
# rhs uses _cached_loads_view, the same function uncounted.
_cached_loads_view = njit(cache=True, inline="always")(cached_loads.py_func)


@njit(cache=True, _nrt=False)
def accelerations_core(t, y, loads, data, dy):
    """``dy/dt`` (10,) of the simulator at ``t`` s, state ``y`` (10,), contact ``loads`` (6,),
    into ``dy``: [u, M^-1 f] with the profile, restraints and machine parameters of ``data``."""
    inp = scratch(data, S_INPUTS, 6)
    profile_inputs(t, data, inp)
    accelerations_from_inputs(inp, y, loads, data, dy)


@njit(cache=True, _nrt=False)
def applied_into(inp, q, data, applied):
    """Applied inputs [axial N, AP N, IE N·mm] at machine coordinates ``q`` into ``applied``
    (3,): the profile's (``inp``, :func:`profile_inputs`) with the restraint springs added to
    the AP force and IE torque."""
    f_ap, t_ie = restraint_loads(q, data)
    applied[0] = inp[3]
    applied[1] = inp[4] + f_ap
    applied[2] = inp[5] + t_ie


@njit(cache=True, _nrt=False)
def forcing_from_applied(inp, y, loads, applied, data, f):
    """Right side f (5,) of ``M du/dt = f`` (generalized forces N, N·mm, minus the
    velocity-dependent inertia terms) at state ``y`` (10,) with contact ``loads`` (6,),
    ``applied`` (3,) (:func:`applied_into`) and the flexion of ``inp``; into ``f``. At rest
    (u = 0) it is the static residual."""
    q = y[:5]
    u = y[5:]
    o = int(data[H_PARAMS])
    p = data[o:o + 20]
    _forcing_into(q, u, inp[0], inp[1], inp[2], loads, applied, p, f)


@njit(cache=True, _nrt=False)
def accelerations_from_applied(inp, y, loads, applied, data, dy):
    """``dy/dt`` (10,) into ``dy``: [u, M^-1 f] with f from :func:`forcing_from_applied`."""
    q = y[:5]
    u = y[5:]
    o = int(data[H_PARAMS])
    p = data[o:o + 20]
    M = _view(data, int(data[H_SCRATCH]) + S_MASS, (5, 5))
    f = scratch(data, S_FORCING, 5)
    _mass_matrix_into(q, inp[0], p, M)
    forcing_from_applied(inp, y, loads, applied, data, f)
    solve_mass(M, f)
    for k in range(5):
        dy[k] = u[k]
        dy[5 + k] = f[k]


@njit(cache=True, _nrt=False)
def accelerations_from_inputs(inp, y, loads, data, dy):
    """:func:`accelerations_core` with the profile inputs ``inp`` (6,) of ``t`` already
    evaluated (:func:`profile_inputs`); the right-hand sides need them for the pose too."""
    applied = scratch(data, S_APPLIED, 3)
    applied_into(inp, y[:5], data, applied)
    accelerations_from_applied(inp, y, loads, applied, data, dy)


@functools.lru_cache(maxsize=None)
def make_compiled_rhs(contact_loads):
    """A ``cfunc`` right-hand side (:data:`RHS_SIG`) whose contact loads come from the numba
    function ``contact_loads(pose (6,), contact_data (k,), out (6,)) -> bool`` (False = the query
    was outside the model's box; counted in ``H_COUNT``). Non-finite loads make ``dy`` NaN, which
    the integrator reports as a failure. Memoised per ``contact_loads`` in the process (the
    compilation takes ~1.7 s). Not in numba's disk cache: its key hashes the closure's pickle,
    which holds ``contact_loads``'s per-process dispatcher ids, so every process missed it and
    added ~350 kB to the cache (unbounded growth of ``__pycache__``, and a longer index to read
    at every start)."""

    @cfunc(RHS_SIG, _nrt=False)
    def rhs(t, yp, dyp, dp):
        n = int(_view(dp, 0, (1,))[0])
        data = _view(dp, 0, (n,))
        y = _view(yp, 0, (N_STATE,))
        dy = _view(dyp, 0, (N_STATE,))
        inp = scratch(data, S_INPUTS, 6)
        profile_inputs(t, data, inp)
        pose = scratch(data, S_POSE, 6)
        loads = _cached_loads_view(data)
        if contact_pose(inp[0], y, data, pose):
            oc = int(data[H_CONTACT])
            out = scratch(data, S_LOADS, 6)
            inside = contact_loads(pose, data[oc:oc + int(data[H_CONTACT_LEN])], out)
            store_loads(data, t, pose, out)
            if not inside:
                data[int(data[H_COUNT]) + C_OUT_OF_BOX] += 1.0
        accelerations_from_inputs(inp, y, loads, data, dy)

    return rhs


@functools.lru_cache(maxsize=None)
def make_compiled_recorder(contact_loads):
    """An njit ``record_rows(t_out (n,), y_out (n, 10), i0, i1, data, poses (n, 6), loads (n, 6),
    applied (n, 3))`` filling output rows ``i0:i1`` - relative pose (mm, deg), contact loads
    (N, N·mm) and the profile's [axial N, AP N, IE N·m] - for a compiled contact model, so that
    recording the output grid does not go through Python once per row (a sizeable share of a
    surrogate simulation; docs/performance.md). Output rows are not counted as contact evaluations
    of the integration."""

    @njit(_nrt=False)  # uncounted, as the rhs: per-row views cost incref/decref calls
    def record_rows(t_out, y_out, i0, i1, data, poses, loads, applied):
        oc = int(data[H_CONTACT])
        cdata = data[oc:oc + int(data[H_CONTACT_LEN])]
        inp = scratch(data, S_INPUTS, 6)  # the rhs's scratch: never in use between chunks
        for i in range(i0, i1):
            profile_inputs(t_out[i], data, inp)
            relative_pose_into(y_out[i], inp[0], poses[i])
            contact_loads(poses[i], cdata, loads[i])
            applied[i, 0] = inp[3]
            applied[i, 1] = inp[4]
            applied[i, 2] = inp[5] * 1e-3  # N·mm -> N·m, the profile's unit

    return record_rows


LS_K, LS_POSE0, LS_F0, LS_BOX = 0, 36, 42, 48  # linear spring's packed data


@njit(cache=True)
def linear_spring_loads_packed(pose, cdata, out):
    """Stand-in compiled contact model: ``loads = f0 - K @ (pose - pose0)`` with ``cdata`` =
    [K (36, row-major, N/mm, N/deg, N·mm/mm, N·mm/deg), pose0 (6), f0 (6), box half-widths (6)]
    (offsets ``LS_*``): True when ``|pose - pose0| <= box`` componentwise (inside)."""
    inside = True
    for i in range(6):
        s = cdata[LS_F0 + i]
        for j in range(6):
            s -= cdata[LS_K + 6 * i + j] * (pose[j] - cdata[LS_POSE0 + j])
        out[i] = s
        if abs(pose[i] - cdata[LS_POSE0 + i]) > cdata[LS_BOX + i]:
            inside = False
    return inside


def pack_linear_spring(K, pose0=None, f0=None, box=None) -> np.ndarray:
    """Packed data for :func:`linear_spring_loads_packed` (K (6, 6), pose0, f0, box (6,))."""
    K = np.asarray(K, dtype=float).reshape(6, 6)
    z = np.zeros(6)
    return np.concatenate([K.ravel(), z if pose0 is None else np.asarray(pose0, float),
                           z if f0 is None else np.asarray(f0, float),
                           np.full(6, np.inf) if box is None else np.asarray(box, float)])


RHS_CFUNC_TYPE = ctypes.CFUNCTYPE(None, ctypes.c_double, ctypes.POINTER(ctypes.c_double),
                                  ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double))


class PythonContactRHS:
    """A ``ctypes`` right-hand side for a Python contact model (``model.loads(pose) -> (6,)``).

    ``callback`` is the :data:`RHS_CFUNC_TYPE` object to hand to the integrator; it evaluates
    the contact only when the pose changed (cache in ``data``), then :func:`accelerations_core`.
    Python exceptions cannot cross the C boundary: the first one is kept in ``error`` (and
    ``dy`` set to NaN so the integrator stops); the caller re-raises or reports it. An
    interrupt (Ctrl-C's ``KeyboardInterrupt``, ``SystemExit``: not an ``Exception``) is no
    failure of the model: :meth:`raise_interrupt` re-raises it once the integrator has returned.
    """

    def __init__(self, model, data: np.ndarray):
        self.model = model
        self.data = data
        self.error: BaseException | None = None
        self._y = np.zeros(N_STATE)
        self._dy = np.zeros(N_STATE)
        self._pose = np.zeros(6)
        self._inp = np.zeros(6)
        nbytes = 8 * N_STATE
        y_addr, dy_addr = self._y.ctypes.data, self._dy.ctypes.data
        memmove = ctypes.memmove
        y_buf, dy_buf, pose_buf, inp_buf = self._y, self._dy, self._pose, self._inp
        nan = math.nan

        def rhs(t, yp, dyp, dp):
            memmove(y_addr, yp, nbytes)
            try:
                if self.error is None:
                    profile_inputs(t, data, inp_buf)
                    if contact_pose(inp_buf[0], y_buf, data, pose_buf):
                        loads = np.asarray(model.loads(pose_buf.copy()), dtype=float)
                        if loads.shape != (6,) or not np.all(np.isfinite(loads)):
                            raise FloatingPointError(
                                f"contact model returned loads {loads!r} at pose {np.round(pose_buf, 5)}")
                        store_loads(data, t, pose_buf, loads)
                    accelerations_from_inputs(inp_buf, y_buf, cached_loads(data), data, dy_buf)
                else:
                    dy_buf[:] = nan
            except BaseException as exc:  # noqa: BLE001 - must not cross the C boundary
                self.error = exc
                dy_buf[:] = nan
            try:
                memmove(dyp, dy_addr, nbytes)
            except BaseException as exc:  # noqa: BLE001 - an interrupt between the lines: dy is made
                self.error = self.error or exc
                memmove(dyp, dy_addr, nbytes)

        self.callback = RHS_CFUNC_TYPE(rhs)

    @contextlib.contextmanager
    def keeping_interrupts(self):
        """While the integrator runs: a Ctrl-C whose ``KeyboardInterrupt`` is raised as the
        callback is entered (before its ``try``) escapes it, and ``ctypes`` only reports it
        through ``sys.unraisablehook`` and carries on; this hook, in place for the ``with``
        block only, keeps such an interrupt in ``error`` instead, so that the next evaluation
        stops the integrator and :meth:`raise_interrupt` re-raises it. Anything else goes to the
        hook that was in place."""
        previous = sys.unraisablehook

        def hook(unraisable):
            if interrupt_in(unraisable.exc_value) is not None:
                if self.error is None:
                    self.error = unraisable.exc_value
                return
            previous(unraisable)

        sys.unraisablehook = hook
        try:
            yield self
        finally:
            sys.unraisablehook = previous

    def raise_interrupt(self) -> None:
        """Re-raise the kept ``error``'s interrupt (:func:`interrupt_in`) if it carries one: the
        integrator stopped because the user pressed Ctrl-C, not because it diverged."""
        interrupt = interrupt_in(self.error)
        if interrupt is not None:
            raise interrupt


def interrupt_in(exc: BaseException | None) -> BaseException | None:
    """The interrupt (``KeyboardInterrupt``, ``SystemExit``: a ``BaseException`` that is not an
    ``Exception``) that ``exc`` is or was caused by, else None. Ctrl-C arriving while a numba
    dispatcher runs Python code of its own (argument typing) can surface as a ``SystemError``
    ("... returned a result with an exception set") whose cause is the ``KeyboardInterrupt``:
    still an interrupt, not a failure of the model."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if not isinstance(exc, Exception):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def python_contact_rhs(model, data: np.ndarray) -> PythonContactRHS:
    """:class:`PythonContactRHS` for ``model`` and the packed run ``data``."""
    return PythonContactRHS(model, data)


def compiled_contact(model):
    """``(contact_loads njit function, packed contact data)`` if ``model`` (a
    :class:`kneesim.contact.base.ContactModel`) can run compiled, else None: its declared
    ``compiled_contact()``."""
    return as_contact_model(model).compiled_contact()
