"""The compiled Radau IIA integrator (kneesim.dynamics.radau) on problems with known solutions:
exact linear stiff system, Van der Pol against scipy, order of accuracy, tolerance
proportionality, dense output, resumable chunks, bounds and failure exits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numba import carray, cfunc
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from kneesim.dynamics import radau

# data[0] = n, then the problem's parameters


@cfunc(radau.RHS_SIG, cache=True)
def _linear(t, yp, dyp, dp):
    """dy/dt = A y, A (2, 2) row-major in data[1:5]."""
    d = carray(dp, (5,))
    y = carray(yp, (2,))
    dy = carray(dyp, (2,))
    dy[0] = d[1] * y[0] + d[2] * y[1]
    dy[1] = d[3] * y[0] + d[4] * y[1]


@cfunc(radau.RHS_SIG, cache=True)
def _vdp(t, yp, dyp, dp):
    """Van der Pol in Hairer's stiff scaling: y1' = y2, y2' = ((1 - y1^2) y2 - y1) / eps."""
    d = carray(dp, (2,))
    y = carray(yp, (2,))
    dy = carray(dyp, (2,))
    dy[0] = y[1]
    dy[1] = ((1.0 - y[0] ** 2) * y[1] - y[0]) / d[1]


@cfunc(radau.RHS_SIG, cache=True)
def _oscillators(t, yp, dyp, dp):
    """Two coupled damped oscillators in first-order form y = [q (2), u (2)]: q' = u,
    u' = -K q - C u, K and C (2, 2) row-major in data[1:5] and data[5:9]."""
    d = carray(dp, (9,))
    y = carray(yp, (4,))
    dy = carray(dyp, (4,))
    dy[0] = y[2]
    dy[1] = y[3]
    dy[2] = -(d[1] * y[0] + d[2] * y[1]) - (d[5] * y[2] + d[6] * y[3])
    dy[3] = -(d[3] * y[0] + d[4] * y[1]) - (d[7] * y[2] + d[8] * y[3])


@cfunc(radau.RHS_SIG, cache=True)
def _prothero_robinson(t, yp, dyp, dp):
    """y' = lam (y - cos t) - sin t, exact y = cos t for y(0) = 1; lam = data[1]; NaN for
    t > data[2] (to test failure exits)."""
    d = carray(dp, (3,))
    y = carray(yp, (1,))
    dy = carray(dyp, (1,))
    dy[0] = d[1] * (y[0] - math.cos(t)) - math.sin(t)
    if t > d[2]:
        dy[0] = math.nan


def _vdp_scipy(t, y, eps):
    return [y[1], ((1 - y[0] ** 2) * y[1] - y[0]) / eps]


STIFF_A = np.array([[-1.0, 1.0], [0.0, -1e4]])  # eigenvalues -1 and -1e4


def _run(rhs, data, y0, t_end, rtol, atol, t_out, h0=0.0, **kw):
    st = radau.new_state(0.0, y0, h0)
    y_out = np.zeros((t_out.size, len(y0)))
    status = radau.integrate(rhs, data, st, t_end, t_end, rtol, atol, t_out=t_out, y_out=y_out, **kw)
    return status, st, y_out


def test_method_coefficients_match_the_closed_forms():
    k = radau.method_coefficients()
    s6 = math.sqrt(6.0)
    np.testing.assert_allclose(k["c"], [(4 - s6) / 10, (4 + s6) / 10, 1.0])
    np.testing.assert_allclose(k["A"][2], [(16 - s6) / 36, (16 + s6) / 36, 1 / 9])  # b
    lam = k["TI"] @ np.linalg.inv(k["A"]) @ k["T"]
    expected = np.array([[k["gamma"], 0, 0], [0, k["alpha"], -k["beta"]], [0, k["beta"], k["alpha"]]])
    np.testing.assert_allclose(lam, expected, atol=1e-12)
    # RADAU5's constants
    cbrt81, cbrt9 = 81 ** (1 / 3), 9 ** (1 / 3)
    assert k["gamma"] == pytest.approx(30 / (6 + cbrt81 - cbrt9), rel=1e-12)
    np.testing.assert_allclose(k["dd"], [-(13 + 7 * s6) / 3, (-13 + 7 * s6) / 3, -1 / 3], rtol=1e-12)


def test_linear_stiff_system_matches_the_exponential():
    data = np.r_[5.0, STIFF_A.ravel()]
    t_out = np.linspace(0.0, 5.0, 51)
    y0 = np.array([1.0, 1.0])
    status, st, y = _run(_linear, data, y0, 5.0, 1e-8, 1e-10, t_out)
    assert status == radau.FINISHED and st.t == 5.0
    exact = np.array([expm(STIFF_A * t) @ y0 for t in t_out])
    assert np.max(np.abs(y - exact)) < 1e-7
    # stiff: the step count is set by the slow mode, not by 1e-4 s fast-mode stability
    assert st.counters()["n_steps"] < 400


def test_van_der_pol_matches_scipy_radau_at_tight_tolerance():
    eps = 1e-6
    t_out = np.linspace(0.0, 1.0, 11)
    ref = solve_ivp(_vdp_scipy, (0.0, 1.0), [2.0, -0.66], method="Radau", rtol=1e-10, atol=1e-10,
                    t_eval=t_out, args=(eps,))
    status, st, y = _run(_vdp, np.array([2.0, eps]), np.array([2.0, -0.66]), 1.0, 1e-8, 1e-8, t_out)
    assert status == radau.FINISHED
    np.testing.assert_allclose(y[:, 0], ref.y[0], atol=1e-6)
    np.testing.assert_allclose(y[:, 1], ref.y[1], atol=1e-5)


def test_second_order_systems_reduce_to_half_size():
    """The half-size solve of a second-order system's iteration matrices (nu I - J, J = [[0, I],
    [J21, J22]]) equals the full solve, for the real (gamma/h) and complex ((alpha + i beta)/h)
    systems."""
    rng = np.random.default_rng(4)
    m = 5
    J = np.zeros((2 * m, 2 * m))
    J[:m, m:] = np.eye(m)
    J[m:, :] = rng.normal(scale=1e3, size=(m, 2 * m))
    for nu in (radau.GAMMA / 1e-3, complex(radau.ALPHA, radau.BETA) / 1e-3):
        dtype = type(nu) if isinstance(nu, complex) else float
        b = rng.normal(size=2 * m).astype(np.complex128 if dtype is complex else np.float64)
        full = np.linalg.solve(nu * np.eye(2 * m) - J, b)
        lu = np.zeros((m, m), dtype=b.dtype)
        piv = np.zeros(m, dtype=np.int64)
        radau._iteration_matrix(J, nu, m, lu)
        assert radau.lu_factor(lu, piv)
        x, tmp = b.copy(), np.zeros(m, dtype=b.dtype)
        radau._solve_iteration(lu, piv, J, nu, m, x, tmp)
        np.testing.assert_allclose(x, full, rtol=1e-10, atol=1e-12 * np.abs(full).max())


def test_second_order_mode_matches_the_exponential_and_the_full_mode():
    """A stiff second-order linear system (oscillators of 1 and ~300 rad/s, one heavily damped)
    integrated with second_order=True: as accurate as the full-size linear algebra against the
    matrix exponential, and the same solution to within the tolerance (rounding only)."""
    K = np.array([[1.0, -0.5], [-0.5, 1e5]])
    C = np.array([[0.05, 0.0], [0.0, 2e3]])
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-K, -C]])
    data = np.r_[9.0, K.ravel(), C.ravel()]
    y0 = np.array([1.0, 0.01, 0.0, 0.0])
    t_out = np.linspace(0.0, 3.0, 31)
    exact = np.array([expm(A * t) @ y0 for t in t_out])
    runs = {flag: _run(_oscillators, data, y0, 3.0, 1e-7, 1e-9, t_out, second_order=flag) for flag in (False, True)}
    for flag, (status, st, y) in runs.items():
        assert status == radau.FINISHED, flag
        assert np.max(np.abs(y - exact)) < 2e-6, flag
        assert st.counters()["n_steps"] < 1000, flag  # stiff: not limited by the 300 rad/s mode
    np.testing.assert_allclose(runs[True][2], runs[False][2], rtol=0, atol=1e-7)
    with pytest.raises(ValueError, match="even number"):
        _run(_linear, np.r_[5.0, STIFF_A.ravel()], np.array([1.0, 1.0, 1.0]), 1.0, 1e-6, 1e-8, t_out, second_order=True)


def test_van_der_pol_second_order_mode_matches_scipy():
    eps = 1e-6
    t_out = np.linspace(0.0, 1.0, 11)
    ref = solve_ivp(_vdp_scipy, (0.0, 1.0), [2.0, -0.66], method="Radau", rtol=1e-10, atol=1e-10,
                    t_eval=t_out, args=(eps,))
    status, st, y = _run(_vdp, np.array([2.0, eps]), np.array([2.0, -0.66]), 1.0, 1e-8, 1e-8, t_out,
                         second_order=True)
    assert status == radau.FINISHED
    np.testing.assert_allclose(y[:, 0], ref.y[0], atol=1e-6)
    np.testing.assert_allclose(y[:, 1], ref.y[1], atol=1e-5)


def test_error_is_proportional_to_the_tolerance():
    t_out = np.linspace(0.0, 1.0, 11)
    ref = solve_ivp(_vdp_scipy, (0.0, 1.0), [2.0, -0.66], method="Radau", rtol=1e-11, atol=1e-11,
                    t_eval=t_out, args=(1e-6,)).y.T
    errs = []
    for tol in (1e-4, 1e-6, 1e-8):
        status, _, y = _run(_vdp, np.array([2.0, 1e-6]), np.array([2.0, -0.66]), 1.0, tol, tol, t_out)
        assert status == radau.FINISHED
        errs.append(np.max(np.abs(y - ref) / (1e-3 + np.abs(ref))))
    # each 100x tighter tolerance gives a much smaller error (Radau5: roughly 100x)
    assert errs[1] < errs[0] / 20 and errs[2] < errs[1] / 20, errs
    assert errs[0] < 1e-2


def test_fifth_order_at_fixed_step():
    # loose tolerance: the step is always max_step; exact Jacobian (linear in y): global error
    # at the step points ~ C h^5
    data = np.array([3.0, -1.0, 1e9])
    errs = []
    for h in (0.2, 0.1, 0.05):
        t_out = np.array([2.0])
        status, st, y = _run(_prothero_robinson, data, np.array([1.0]), 2.0, 1e3, 1e3, t_out,
                             h0=h, max_step=h, fd_min=np.array([1e-3]))
        assert status == radau.FINISHED and st.counters()["n_steps"] == round(2.0 / h)
        errs.append(abs(y[0, 0] - math.cos(2.0)))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 4.5) & (orders < 5.5)), (errs, orders)


def test_dense_output_between_steps_is_accurate():
    data = np.r_[5.0, -1.0, 0.0, 0.0, -3.0]
    t_out = np.linspace(0.0, 4.0, 4001)  # ~100 outputs per step
    status, st, y = _run(_linear, data, np.array([1.0, 1.0]), 4.0, 1e-7, 1e-9, t_out)
    assert status == radau.FINISHED and st.counters()["n_steps"] < t_out.size / 10
    exact = np.column_stack([np.exp(-t_out), np.exp(-3 * t_out)])
    assert np.max(np.abs(y - exact)) < 2e-6
    # and the dense output is the collocation polynomial, not the step points repeated
    assert np.unique(np.round(y[:, 0], 12)).size > t_out.size / 2


def test_chunked_integration_equals_one_shot():
    data = np.array([2.0, 1e-6])
    t_out = np.linspace(0.0, 1.0, 21)
    _, st1, y1 = _run(_vdp, data, np.array([2.0, -0.66]), 1.0, 1e-6, 1e-6, t_out)
    st = radau.new_state(0.0, [2.0, -0.66])
    y = np.zeros_like(y1)
    for t_stop in np.linspace(0.1, 1.0, 10):
        status = radau.integrate(_vdp, data, st, t_stop, 1.0, 1e-6, 1e-6, t_out=t_out, y_out=y)
        assert st.t >= t_stop and status in (radau.RUNNING, radau.FINISHED)
    assert status == radau.FINISHED
    np.testing.assert_array_equal(y, y1)
    assert st.counters() == st1.counters()


def test_leaving_the_bounds_stops_with_a_status():
    data = np.r_[5.0, 1.0, 0.0, 0.0, 1.0]  # y = e^t
    t_out = np.linspace(0.0, 5.0, 51)
    status, st, y = _run(_linear, data, np.array([1.0, 1.0]), 5.0, 1e-6, 1e-8, t_out,
                         ybound=np.array([10.0, np.inf]))
    assert status == radau.OUT_OF_BOUNDS
    assert math.log(10.0) < st.t < 3.0 and abs(st.y[0]) > 10.0
    n_out = int(st.iwork[radau.I_NOUT])
    np.testing.assert_allclose(y[:n_out, 0], np.exp(t_out[:n_out]), rtol=1e-5)


def test_a_failing_right_hand_side_stops_with_a_negative_status():
    data = np.array([3.0, -1.0, 0.5])  # NaN from t = 0.5 s
    status, st, _ = _run(_prothero_robinson, data, np.array([1.0]), 2.0, 1e-6, 1e-8, np.zeros(0))
    assert status in (radau.NEWTON_FAILED, radau.STEP_TOO_SMALL, radau.NOT_FINITE)
    assert 0.4 < st.t <= 0.5 + 1e-9


def test_lu_solves_real_and_complex_systems():
    rng = np.random.default_rng(0)
    for dtype in (np.float64, np.complex128):
        a = rng.normal(size=(10, 10)) + (1j * rng.normal(size=(10, 10)) if dtype == np.complex128 else 0)
        a[0, 0] = 0.0  # forces a row interchange
        b = rng.normal(size=10).astype(dtype)
        lu, piv, x = a.astype(dtype).copy(), np.zeros(10, dtype=np.int64), b.copy()
        assert radau.lu_factor(lu, piv)
        radau.lu_solve(lu, piv, x)
        np.testing.assert_allclose(a @ x, b, atol=1e-10)
    assert not radau.lu_factor(np.zeros((3, 3)), np.zeros(3, dtype=np.int64))
