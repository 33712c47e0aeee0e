"""Radau IIA (3 stages, order 5) implicit Runge-Kutta integrator for stiff ODEs, compiled with numba.

One job: integrate ``dy/dt = f(t, y)`` where ``f`` is a compiled function pointer, so that a
whole simulation runs without the Python interpreter (scipy's ``Radau`` spends its time in
Python; with a few-µs surrogate contact model that overhead would *be* the cost; figures in
docs/performance.md). Written here because no compiled Radau IIA callable from numba exists: scipy's is
Python, and Hairer's RADAU5 (Fortran) cannot call a numba function without a Python round trip
per call.

Method (Hairer & Wanner, *Solving ODEs II*, section IV.8, and their code RADAU5):

- collocation at ``c = ((4 - sqrt6)/10, (4 + sqrt6)/10, 1)``; the stage increments ``Z`` solve
  ``(A^-1 / h) Z = F(t + c h, y + Z)`` by simplified Newton iterations, transformed with
  ``T^-1 A^-1 T = diag(gamma, [[alpha, -beta], [beta, alpha]])`` into one real ``(n, n)`` system
  ``(gamma/h I - J)`` and one complex system ``((alpha + i beta)/h I - J)``, each LU-factored
  once per step size (hand-written partial-pivoting LU below: factor once, solve many times;
  ``np.linalg.solve`` would refactor on every Newton iteration);
- for a second-order system in first-order form (``second_order``: ``y = [q, u]`` with
  ``dq/dt = u``, as RADAU5's ``M1 = M2 = n/2``), ``J = [[0, I], [J21, J22]]`` and each system
  reduces to half the size: ``(nu I - J22 - J21/nu) x1 = r1 + (r2 - J22 r1)/nu``,
  ``x2 = nu x1 - r1`` (``nu`` = gamma/h or (alpha + i beta)/h): an eighth of the LU work and
  about half of each solve, the same solution up to rounding;
- Jacobian by forward differences of ``f``, kept across steps while Newton converges fast
  (contraction ``theta <= jac_theta``) and the LU kept while ``h`` changes by less than 20 %;
- embedded order-3 error estimate (with RADAU5's refinement after a rejected first step),
  step-size control with Gustafsson's predictive controller, ``max_step``;
- dense output: the collocation polynomial (cubic) fills the requested output times and gives
  the Newton starting values of the next step.

Tolerances are used as given (``scale_i = atol_i + rtol |y_i|``, RMS norm), as scipy's Radau
does, not RADAU5's internal transformation.

Resumable: the integrator's whole state lives in the arrays of a :class:`RadauState`; each
:func:`integrate` call advances until ``t >= t_stop`` (or the end, or a failure) and returns a
status code, so a caller can split a run into a few chunks (progress bar, divergence checks).

The right-hand side signature is :data:`RHS_SIG`: ``void f(double t, double *y, double *dy,
double *data)``; ``data`` is the caller's float64 array, passed through untouched (it may
hold parameters and counters the function updates).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, types

RHS_SIG = types.void(
    types.float64, types.CPointer(types.float64), types.CPointer(types.float64),
    types.CPointer(types.float64),
)

# ---------------------------------------------------------------- method coefficients


def method_coefficients() -> dict:
    """Radau IIA coefficients derived numerically from their definitions (tested against the
    closed forms): nodes ``c`` (3,), matrix ``A`` (3, 3), transformation ``T``, ``TI = T^-1``,
    eigenvalues ``gamma`` (real) and ``alpha +- i beta`` of ``A^-1``, and the error weights ``dd``
    (3,) of the embedded estimate ``err = (gamma/h - J)^-1 (f(t, y) + sum_i dd_i Z_i / h)``."""
    s6 = math.sqrt(6.0)
    c = np.array([(4.0 - s6) / 10.0, (4.0 + s6) / 10.0, 1.0])
    A = np.empty((3, 3))
    for j in range(3):  # a_ij = integral_0^{c_i} of the Lagrange polynomial l_j
        lj = np.poly1d([1.0])
        for k in range(3):
            if k != j:
                lj = lj * np.poly1d([1.0, -c[k]]) / (c[j] - c[k])
        A[:, j] = lj.integ()(c)
    Ainv = np.linalg.inv(A)
    w, V = np.linalg.eig(Ainv)
    ir = int(np.argmin(np.abs(w.imag)))
    ic = int(np.argmax(w.imag))
    gamma, alpha, beta = w[ir].real, w[ic].real, w[ic].imag
    # columns: real eigenvector, Re v, -Im v  =>  T^-1 A^-1 T = [[g,0,0],[0,a,-b],[0,b,a]]
    T = np.column_stack([V[:, ir].real, V[:, ic].real, -V[:, ic].imag])
    TI = np.linalg.inv(T)
    # embedded method: y_hat - y = gamma0 h f(t, y) + e . Z with order-3 weights b_hat
    gamma0 = 1.0 / gamma
    M = np.vstack([np.ones(3), c, c**2])
    b_hat = np.linalg.solve(M, np.array([1.0 - gamma0, 0.5, 1.0 / 3.0]))
    b = A[2]  # stiffly accurate: b = last row of A
    e = (b_hat - b) @ Ainv
    dd = e / gamma0
    return {"c": c, "A": A, "T": T, "TI": TI, "gamma": gamma, "alpha": alpha, "beta": beta, "dd": dd}


_K = method_coefficients()
# module constants (numba freezes global floats into the compiled code)
C1, C2 = float(_K["c"][0]), float(_K["c"][1])
C1M1, C2M1, C1MC2 = C1 - 1.0, C2 - 1.0, C1 - C2
GAMMA, ALPHA, BETA = float(_K["gamma"]), float(_K["alpha"]), float(_K["beta"])
DD1, DD2, DD3 = (float(v) for v in _K["dd"])
T11, T12, T13, T21, T22, T23, T31, T32, T33 = (float(v) for v in _K["T"].ravel())
TI11, TI12, TI13, TI21, TI22, TI23, TI31, TI32, TI33 = (float(v) for v in _K["TI"].ravel())
del _K

EPS = float(np.finfo(float).eps)
MAX_NEWTON = 7  # Newton iterations per step (RADAU5's default)
MAX_FAILURES = 30  # consecutive failed step attempts (Newton or error) before giving up
SAFE = 0.9
FAC_MIN, FAC_MAX = 0.2, 8.0  # step-size ratio limits per step

# status codes returned by integrate()
RUNNING = 0  # reached t_stop, more to do
FINISHED = 1  # reached t_bound
STEP_TOO_SMALL = -1
NEWTON_FAILED = -2  # MAX_FAILURES step attempts in a row failed
OUT_OF_BOUNDS = -3  # |y_i| > ybound_i after an accepted step
NOT_FINITE = -4  # non-finite state or right-hand side
SINGULAR = -5  # iteration matrix singular at every step size tried
STATUS_TEXT = {
    RUNNING: "running", FINISHED: "finished", STEP_TOO_SMALL: "step size underflow",
    NEWTON_FAILED: f"{MAX_FAILURES} consecutive step attempts failed (Newton did not converge)",
    OUT_OF_BOUNDS: "the state left the given bounds", NOT_FINITE: "non-finite state",
    SINGULAR: "singular iteration matrix",
}

# rwork layout (float64): scalars, then y, f0 = f(t, y), dense-output coefficients (4 n),
# Jacobian (n, n), real LU (n, n)
R_T, R_H, R_HACC, R_ERRACC, R_FACCON, R_HLU, R_HCONT, R_THETA = range(8)
R_HEAD = 8
# iwork layout (int64): counters and flags, then the two pivot vectors
(I_NFEV, I_NJEV, I_NLU, I_NSTEP, I_NREJECT, I_STATUS, I_NOUT, I_FIRST, I_JAC_FRESH,
 I_NEED_JAC, I_LU_VALID, I_REJECTED, I_NFAIL, I_NNEWTON) = range(14)
I_HEAD = 14


@dataclass(frozen=True)
class RadauState:
    """The integrator's complete state (arrays updated in place by :func:`integrate`).

    rwork: float64 ``(8 + 7 n + 2 n^2)``; cwork: complex128 ``(n^2)`` (complex LU);
    iwork: int64 ``(14 + 2 n)``. Use :func:`new_state` to make one.
    """

    rwork: np.ndarray
    cwork: np.ndarray
    iwork: np.ndarray
    n: int

    @property
    def t(self) -> float:
        return float(self.rwork[R_T])

    @property
    def h(self) -> float:
        """The next step size to try (s, or the caller's time unit)."""
        return float(self.rwork[R_H])

    @property
    def y(self) -> np.ndarray:
        return self.rwork[R_HEAD:R_HEAD + self.n].copy()

    def counters(self) -> dict:
        """``nfev`` (all right-hand-side calls incl. Jacobian columns), ``njev`` (Jacobians),
        ``nlu`` (LU pairs), ``n_steps`` (accepted), ``n_rejected``, ``n_newton`` (iterations)."""
        iw = self.iwork
        return {"nfev": int(iw[I_NFEV]), "njev": int(iw[I_NJEV]), "nlu": int(iw[I_NLU]),
                "n_steps": int(iw[I_NSTEP]), "n_rejected": int(iw[I_NREJECT]),
                "n_newton": int(iw[I_NNEWTON])}


def new_state(t0: float, y0, h0: float = 0.0) -> RadauState:
    """State at ``t0`` with ``y0`` (n,); ``h0 <= 0`` = choose the first step automatically."""
    y0 = np.asarray(y0, dtype=float)
    if y0.ndim != 1 or not np.all(np.isfinite(y0)):
        raise ValueError(f"radau: y0 must be a 1-D array of finite numbers, got {y0!r}")
    n = y0.size
    rw = np.zeros(R_HEAD + 7 * n + 2 * n * n)
    rw[R_T], rw[R_H], rw[R_FACCON] = t0, h0, 1.0
    rw[R_HEAD:R_HEAD + n] = y0
    iw = np.zeros(I_HEAD + 2 * n, dtype=np.int64)
    iw[I_FIRST] = iw[I_NEED_JAC] = 1
    return RadauState(rw, np.zeros(n * n, dtype=np.complex128), iw, n)


def integrate(rhs, data, state: RadauState, t_stop: float, t_bound: float, rtol: float, atol,
              max_step: float = math.inf, fd_min=None, ybound=None, t_out=None, y_out=None,
              jac_theta: float = 0.1, second_order: bool = False) -> int:
    """Advance ``state`` until ``t >= t_stop`` (steps never pass ``t_bound``); returns a status
    code (:data:`RUNNING`, :data:`FINISHED` or a negative failure, :data:`STATUS_TEXT`).

    rhs: a numba ``cfunc`` of :data:`RHS_SIG` or a ``ctypes.CFUNCTYPE`` callback of the same C
        signature. data: float64 array passed to ``rhs``.
    rtol: relative tolerance (-); atol: (n,) or scalar absolute tolerance (units of y).
    max_step: largest step (time units). fd_min: (n,) smallest finite-difference increment per
        component for the Jacobian (default ``1e-8``; larger for a noisy ``rhs``).
    ybound: (n,) limits on ``|y_i|`` (inf = none): leaving them stops with OUT_OF_BOUNDS.
    t_out, y_out: output times (m,), increasing, and the (m, n) array they fill by dense output
        as the integration passes them; ``state.iwork[I_NOUT]`` counts the rows filled.
    jac_theta: keep the Jacobian while the Newton contraction rate stays below this (RADAU5's
        ``THET``; 0.001 there, larger = fewer Jacobians).
    second_order: the right-hand side has ``dy[:n/2] = y[n/2:]`` exactly (n even; not
        checked): the linear systems are solved at half size (module docstring). Keep it the
        same for every call on one state (the stored LU's size depends on it).
    """
    n = state.n
    atol = np.broadcast_to(np.asarray(atol, dtype=float), (n,)).copy()
    fd_min = np.full(n, 1e-8) if fd_min is None else np.broadcast_to(np.asarray(fd_min, float), (n,)).copy()
    ybound = np.full(n, np.inf) if ybound is None else np.broadcast_to(np.asarray(ybound, float), (n,)).copy()
    if t_out is None:
        t_out, y_out = np.zeros(0), np.zeros((0, n))
    if not (rtol > 0 and np.all(atol > 0)):
        raise ValueError(f"radau: rtol and atol must be > 0, got rtol={rtol}, atol={atol}")
    if y_out.shape != (t_out.size, n):
        raise ValueError(f"radau: y_out must have shape {(t_out.size, n)}, got {y_out.shape}")
    if second_order and n % 2:
        raise ValueError(f"radau: second_order needs an even number of components, got {n}")
    return int(integrate_core(rhs, data, state.rwork, state.cwork, state.iwork, float(t_stop),
                              float(t_bound), float(rtol), atol, float(max_step), fd_min, ybound,
                              t_out, y_out, float(jac_theta), n // 2 if second_order else 0))


# ---------------------------------------------------------------- linear algebra


@njit(cache=True, _nrt=False)
def lu_factor(a, piv):
    """In-place LU with partial pivoting of the square (n, n) ``a`` (float or complex); row
    interchanges in ``piv`` (n,). Returns False if ``a`` is singular."""
    n = a.shape[0]
    for k in range(n):
        p = k
        amax = abs(a[k, k])
        for i in range(k + 1, n):
            if abs(a[i, k]) > amax:
                amax = abs(a[i, k])
                p = i
        piv[k] = p
        if amax == 0.0:
            return False
        if p != k:
            for j in range(n):
                tmp = a[k, j]
                a[k, j] = a[p, j]
                a[p, j] = tmp
        inv = 1.0 / a[k, k]
        for i in range(k + 1, n):
            lik = a[i, k] * inv
            a[i, k] = lik
            if lik != 0.0:
                for j in range(k + 1, n):
                    a[i, j] -= lik * a[k, j]
    return True


@njit(cache=True, _nrt=False)
def lu_solve(a, piv, b):
    """Solve ``A x = b`` in place in ``b`` (n,) with the factors from :func:`lu_factor`."""
    n = a.shape[0]
    for k in range(n):
        p = piv[k]
        if p != k:
            tmp = b[k]
            b[k] = b[p]
            b[p] = tmp
    for i in range(n):
        s = b[i]
        for j in range(i):
            s -= a[i, j] * b[j]
        b[i] = s
    for i in range(n - 1, -1, -1):
        s = b[i]
        for j in range(i + 1, n):
            s -= a[i, j] * b[j]
        b[i] = s / a[i, i]


@njit(cache=True, _nrt=False)
def _solve_iteration(LU, piv, J, nu, m, b, tmp):
    """Solve ``(nu I - J) x = b`` in place in ``b`` (n,), real or complex alike, with the LU
    factors of ``nu I - J`` (m = 0) or, for a second-order system (m = n/2, ``J = [[0, I],
    [J21, J22]]``), of ``nu I - J22 - J21/nu`` (m, m); tmp: (m,) of b's type."""
    if m == 0:
        lu_solve(LU, piv, b)
        return
    inv = 1.0 / nu
    for i in range(m):
        s = b[m + i]
        for k in range(m):
            s -= J[m + i, m + k] * b[k]
        tmp[i] = b[i] + s * inv
    lu_solve(LU, piv, tmp)
    for i in range(m):
        b[m + i] = nu * tmp[i] - b[i]
        b[i] = tmp[i]


@njit(cache=True, _nrt=False)
def _iteration_matrix(J, nu, m, out):
    """``nu I - J`` (n, n) into out (m = 0), or for a second-order system (m = n/2) the reduced
    ``nu I - J22 - J21/nu`` (m, m); nu real or complex as out."""
    if m == 0:
        n = J.shape[0]
        for i in range(n):
            for j in range(n):
                out[i, j] = -J[i, j]
            out[i, i] += nu
        return
    inv = 1.0 / nu
    for i in range(m):
        for j in range(m):
            out[i, j] = -J[m + i, m + j] - J[m + i, j] * inv
        out[i, i] += nu


# ---------------------------------------------------------------- the integrator


@njit(cache=True, _nrt=False)
def _rms(v, scal):
    s = 0.0
    for i in range(v.size):
        s += (v[i] / scal[i]) ** 2
    return math.sqrt(s / v.size)


@njit(cache=True)
def _initial_step(f, data, t, y, f0, scal, max_step, t_bound, iw):
    """Hairer-Norsett-Wanner's starting step (Solving ODEs I, II.4) for an order-3 estimate."""
    n = y.size
    d0 = _rms(y, scal)
    d1 = _rms(f0, scal)
    h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1
    h0 = min(h0, max_step, t_bound - t)
    y1 = np.empty(n)
    f1 = np.empty(n)
    for i in range(n):
        y1[i] = y[i] + h0 * f0[i]
    f(t + h0, y1.ctypes, f1.ctypes, data.ctypes)
    iw[I_NFEV] += 1
    for i in range(n):
        f1[i] -= f0[i]
    d2 = _rms(f1, scal) / h0
    dm = max(d1, d2)
    h1 = max(1e-6, h0 * 1e-3) if dm <= 1e-15 else (0.01 / dm) ** 0.25
    return min(100.0 * h0, h1, max_step)


@njit(cache=True)
def integrate_core(f, data, rw, cw, iw, t_stop, t_bound, rtol, atol, max_step, fd_min, ybound,
                   t_out, y_out, jac_theta, m):
    """Compiled body of :func:`integrate` (same arguments, the state as its three arrays;
    m = n/2 for a second-order system, else 0)."""
    n = atol.size
    y = rw[R_HEAD:R_HEAD + n]
    f0 = rw[R_HEAD + n:R_HEAD + 2 * n]
    cont = rw[R_HEAD + 2 * n:R_HEAD + 6 * n].reshape((4, n))
    J = rw[R_HEAD + 6 * n:R_HEAD + 6 * n + n * n].reshape((n, n))
    nl = n if m == 0 else m  # size of the factored systems
    LU = rw[R_HEAD + 6 * n + n * n:R_HEAD + 6 * n + n * n + nl * nl].reshape((nl, nl))
    LUC = cw[:nl * nl].reshape((nl, nl))
    piv = iw[I_HEAD:I_HEAD + n]
    pivc = iw[I_HEAD + n:I_HEAD + 2 * n]

    Z = np.zeros((3, n))
    W = np.zeros((3, n))
    F = np.zeros((3, n))
    ytmp = np.empty(n)
    dy = np.empty(n)
    scal = np.empty(n)
    r1 = np.empty(n)
    r2 = np.empty(n, dtype=np.complex128)
    t1 = np.empty(max(m, 1))
    t2 = np.empty(max(m, 1), dtype=np.complex128)
    fnewt = max(10.0 * EPS / rtol, min(0.03, math.sqrt(rtol)))

    t = rw[R_T]
    h = rw[R_H]
    status = RUNNING
    if iw[I_FIRST] == 1 and iw[I_NSTEP] == 0 and iw[I_NFEV] == 0:
        f(t, y.ctypes, f0.ctypes, data.ctypes)
        iw[I_NFEV] += 1
        for i in range(n):
            if not math.isfinite(f0[i]):
                status = NOT_FINITE
        while iw[I_NOUT] < t_out.size and t_out[iw[I_NOUT]] <= t:
            y_out[iw[I_NOUT], :] = y
            iw[I_NOUT] += 1
        if h <= 0.0 and status == RUNNING:
            for i in range(n):
                scal[i] = atol[i] + rtol * abs(y[i])
            h = _initial_step(f, data, t, y, f0, scal, max_step, t_bound, iw)

    while status == RUNNING:
        if t >= t_bound:
            status = FINISHED
            break
        if t >= t_stop:
            break
        h = min(h, max_step)
        if t + h >= t_bound or t + 1.01 * h > t_bound:  # land on t_bound, no sliver step after
            h = t_bound - t
        if h <= 10.0 * EPS * max(abs(t), 1.0):
            status = STEP_TOO_SMALL
            break
        for i in range(n):
            scal[i] = atol[i] + rtol * abs(y[i])

        if iw[I_NEED_JAC] == 1:  # forward differences at (t, y), f0 = f(t, y)
            # last column first: a right-hand side that caches work on the leading components
            # (the simulator's contact loads depend on q = y[:5] only) then reuses f0's cache
            # for the trailing columns before the leading ones perturb it
            for j in range(n - 1, -1, -1):
                for i in range(n):
                    ytmp[i] = y[i]
                delta = max(fd_min[j], math.sqrt(EPS) * abs(y[j]))
                ytmp[j] = y[j] + delta
                f(t, ytmp.ctypes, dy.ctypes, data.ctypes)
                for i in range(n):
                    J[i, j] = (dy[i] - f0[i]) / delta
            iw[I_NFEV] += n
            iw[I_NJEV] += 1
            iw[I_NEED_JAC] = 0
            iw[I_JAC_FRESH] = 1
            iw[I_LU_VALID] = 0
        fr = GAMMA / h
        fc = complex(ALPHA / h, BETA / h)
        if iw[I_LU_VALID] == 0 or h != rw[R_HLU]:
            _iteration_matrix(J, fr, m, LU)
            _iteration_matrix(J, fc, m, LUC)
            ok = lu_factor(LU, piv[:nl]) and lu_factor(LUC, pivc[:nl])
            iw[I_NLU] += 1
            rw[R_HLU] = h
            iw[I_LU_VALID] = 1
            if not ok:
                iw[I_LU_VALID] = 0
                iw[I_NFAIL] += 1
                if iw[I_NFAIL] > MAX_FAILURES:
                    status = SINGULAR
                    break
                h *= 0.5
                continue

        # starting values: the last step's collocation polynomial, extrapolated
        if iw[I_FIRST] == 0:
            q = h / rw[R_HCONT]
            for k in range(3):
                ck = (C1, C2, 1.0)[k] * q
                for i in range(n):
                    Z[k, i] = ck * (cont[1, i] + (ck - C2M1) * (cont[2, i] + (ck - C1M1) * cont[3, i]))
        else:
            Z[:, :] = 0.0
        for i in range(n):
            W[0, i] = TI11 * Z[0, i] + TI12 * Z[1, i] + TI13 * Z[2, i]
            W[1, i] = TI21 * Z[0, i] + TI22 * Z[1, i] + TI23 * Z[2, i]
            W[2, i] = TI31 * Z[0, i] + TI32 * Z[1, i] + TI33 * Z[2, i]

        # simplified Newton iterations
        faccon = max(rw[R_FACCON], EPS) ** 0.8
        theta = jac_theta
        converged = False
        diverged = False  # False + not converged = predicted too slow: h already reduced
        dyno_old = 1.0
        thq_old = 1.0
        newt = 0
        hr = GAMMA / h
        ha, hb = ALPHA / h, BETA / h
        while True:
            if newt >= MAX_NEWTON:
                diverged = True
                break
            for k in range(3):
                for i in range(n):
                    ytmp[i] = y[i] + Z[k, i]
                f(t + (C1, C2, 1.0)[k] * h, ytmp.ctypes, dy.ctypes, data.ctypes)
                F[k, :] = dy
            iw[I_NFEV] += 3
            iw[I_NNEWTON] += 1
            finite = True
            for i in range(n):
                g1 = TI11 * F[0, i] + TI12 * F[1, i] + TI13 * F[2, i]
                g2 = TI21 * F[0, i] + TI22 * F[1, i] + TI23 * F[2, i]
                g3 = TI31 * F[0, i] + TI32 * F[1, i] + TI33 * F[2, i]
                if not (math.isfinite(g1) and math.isfinite(g2) and math.isfinite(g3)):
                    finite = False
                r1[i] = g1 - hr * W[0, i]
                r2[i] = complex(g2 - ha * W[1, i] + hb * W[2, i], g3 - hb * W[1, i] - ha * W[2, i])
            if not finite:
                diverged = True
                break
            _solve_iteration(LU, piv, J, fr, m, r1, t1)
            _solve_iteration(LUC, pivc, J, fc, m, r2, t2)
            newt += 1
            s = 0.0
            for i in range(n):
                s += (r1[i] / scal[i]) ** 2 + (r2[i].real / scal[i]) ** 2 + (r2[i].imag / scal[i]) ** 2
            dyno = math.sqrt(s / (3 * n))
            if newt > 1 and newt < MAX_NEWTON:
                thq = dyno / dyno_old
                theta = thq if newt == 2 else math.sqrt(thq * thq_old)
                thq_old = thq
                if theta < 0.99:
                    faccon = theta / (1.0 - theta)
                    dyth = faccon * dyno * theta ** (MAX_NEWTON - 1 - newt) / fnewt
                    if dyth >= 1.0:  # will not converge in time: smaller step, same Jacobian
                        qnewt = max(1e-4, min(20.0, dyth))
                        h *= 0.8 * qnewt ** (-1.0 / (4.0 + MAX_NEWTON - 1 - newt))
                        break
                else:
                    diverged = True
                    break
            dyno_old = max(dyno, EPS)
            for i in range(n):
                W[0, i] += r1[i]
                W[1, i] += r2[i].real
                W[2, i] += r2[i].imag
                Z[0, i] = T11 * W[0, i] + T12 * W[1, i] + T13 * W[2, i]
                Z[1, i] = T21 * W[0, i] + T22 * W[1, i] + T23 * W[2, i]
                Z[2, i] = T31 * W[0, i] + T32 * W[1, i] + T33 * W[2, i]
            if faccon * dyno <= fnewt:
                converged = True
                break
        rw[R_FACCON] = faccon

        if not converged:
            iw[I_NFAIL] += 1
            if iw[I_NFAIL] > MAX_FAILURES:
                status = NEWTON_FAILED
                break
            if diverged:
                h *= 0.5
            iw[I_REJECTED] = 1
            if iw[I_JAC_FRESH] == 0:
                iw[I_NEED_JAC] = 1
            continue

        # embedded error estimate
        for i in range(n):
            r1[i] = f0[i] + (DD1 * Z[0, i] + DD2 * Z[1, i] + DD3 * Z[2, i]) / h
        _solve_iteration(LU, piv, J, fr, m, r1, t1)
        err = _rms(r1, scal)
        if err >= 1.0 and (iw[I_FIRST] == 1 or iw[I_REJECTED] == 1):
            # RADAU5's refinement: one more application of the iteration matrix, through f
            for i in range(n):
                ytmp[i] = y[i] + r1[i]
            f(t, ytmp.ctypes, dy.ctypes, data.ctypes)
            iw[I_NFEV] += 1
            for i in range(n):
                r1[i] = dy[i] + (DD1 * Z[0, i] + DD2 * Z[1, i] + DD3 * Z[2, i]) / h
            _solve_iteration(LU, piv, J, fr, m, r1, t1)
            err = _rms(r1, scal)
        if not math.isfinite(err):
            err = 1e10
        err = max(err, 1e-10)
        fac = min(SAFE, SAFE * (2 * MAX_NEWTON + 1) / (newt + 2 * MAX_NEWTON))
        quot = max(1.0 / FAC_MAX, min(1.0 / FAC_MIN, err ** 0.25 / fac))
        h_new = h / quot

        if err < 1.0:  # accept
            if iw[I_NSTEP] > 0:  # Gustafsson's predictive controller
                facgus = (rw[R_HACC] / h) * (err * err / rw[R_ERRACC]) ** 0.25 / SAFE
                facgus = max(1.0 / FAC_MAX, min(1.0 / FAC_MIN, facgus))
                quot = max(quot, facgus)
                h_new = h / quot
            rw[R_HACC] = h
            rw[R_ERRACC] = max(1e-2, err)
            t_old = t
            t = t + h
            for i in range(n):
                z1, z2, z3 = Z[0, i], Z[1, i], Z[2, i]
                y[i] = y[i] + z3
                cont[0, i] = y[i]
                cont[1, i] = (z2 - z3) / C2M1
                ak = (z1 - z2) / C1MC2
                acont3 = (ak - z1 / C1) / C2
                cont[2, i] = (ak - cont[1, i]) / C1M1
                cont[3, i] = cont[2, i] - acont3
            rw[R_HCONT] = h
            iw[I_NSTEP] += 1
            iw[I_FIRST] = 0
            iw[I_NFAIL] = 0
            iw[I_JAC_FRESH] = 0
            while iw[I_NOUT] < t_out.size and t_out[iw[I_NOUT]] <= t:
                sv = (t_out[iw[I_NOUT]] - t) / h
                for i in range(n):
                    y_out[iw[I_NOUT], i] = cont[0, i] + sv * (
                        cont[1, i] + (sv - C2M1) * (cont[2, i] + (sv - C1M1) * cont[3, i]))
                iw[I_NOUT] += 1
            for i in range(n):
                if not math.isfinite(y[i]):
                    status = NOT_FINITE
                elif abs(y[i]) > ybound[i]:
                    status = OUT_OF_BOUNDS
            if status != RUNNING:
                break
            f(t, y.ctypes, f0.ctypes, data.ctypes)
            iw[I_NFEV] += 1
            if iw[I_REJECTED] == 1:
                h_new = min(h_new, h)
            iw[I_REJECTED] = 0
            qt = h_new / h
            if theta <= jac_theta:
                if not (1.0 <= qt <= 1.2):  # keep h (and the LU) for small changes
                    h = h_new
            else:
                h = h_new
                iw[I_NEED_JAC] = 1
            _ = t_old
        else:  # reject
            iw[I_REJECTED] = 1
            iw[I_NFAIL] += 1
            if iw[I_NFAIL] > MAX_FAILURES:
                status = NEWTON_FAILED
                break
            if iw[I_NSTEP] > 0:
                iw[I_NREJECT] += 1
            h = 0.1 * h if iw[I_FIRST] == 1 else h_new
            if iw[I_JAC_FRESH] == 0:
                iw[I_NEED_JAC] = 1
    rw[R_T] = t
    rw[R_H] = h
    iw[I_STATUS] = status
    return status
