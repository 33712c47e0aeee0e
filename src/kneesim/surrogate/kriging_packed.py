"""Fitted Kriging models packed into flat float64 records, and the compiled predictors that
evaluate them.

One job: :func:`pack_kriging` turns a fitted :class:`kneesim.surrogate.kriging.Kriging` into one
record (layout below), :func:`pack_kriging_group` several models that share one kernel
(``kriging.fit_shared``) into one group record, :func:`predict_record_into` /
:func:`predict_record` evaluate a record at one point with no allocation (so that they run
inside a numba ``cfunc`` on raw pointers: the surrogate's packed loads,
:mod:`kneesim.surrogate.compiled`), and :class:`KrigingStack` evaluates several records at one
point in one call. ``Kriging.predict`` (numpy) is the independent reference in the tests.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from kneesim.surrogate.fast_exp import _FASTMATH, _expneg
from kneesim.surrogate.kriging import (_CODE, _SQRT5, CONTINUATION_AT_LEAST, CONTINUATION_CONSTANT, Kriging,
                                      trend_exponents)

__all__ = ["KrigingStack", "local_variance_record", "pack_kriging", "pack_kriging_group", "predict_record", "predict_record_into",
           "record_scratch_size", "shares_kernel"]


# K >= 1 models sharing one kernel (same training inputs, input box, correlation and length
# scales: ``kriging.fit_shared``), or one model (K = 1), packed in one float64 record
# (everything as floats, so that a whole surrogate fits in one flat array that a compiled ODE
# right-hand side can take as a raw pointer):
#   header slots REC_CODE correlation code (kriging._CODE), REC_D d, REC_N n, REC_P p (trend
#   terms of the highest order of the K), REC_LEN record length, REC_LINEAR extrapolation (1:
#   linear, 0: raw Kriging predictor), REC_CONTINUATION 1 if a continuation block (per output:
#   d modes, then d slope limits: Kriging._continuation_codes) ends the record, REC_K K;
#   then, from _REC_HEADER: lower (d), inv_range (d), w (d), parent (p), var (p), plen (K: each
#   output's own trend terms, <= p), ut (d, n) row-major, and per output k: beta_k (p; zeros past
#   its own trend's plen[k] terms, which the group sums skip), alpha_k (n).
# w and ut carry the length scales and the correlation's constant: ut[j, i] = w_j u_ij with
# w_j = c / theta_j, c = sqrt(1/2) (gaussian), 1 (exponential), sqrt(5) (matern52), so that the
# correlation argument is sum_j (w_j u_j - ut[j, i])^2 (|.| for exponential) with no further
# scaling. Trend basis: b_0 = 1, b_t = b_parent[t] * c_var[t] (monomials by increasing degree,
# c = 2u - 1): p multiplies instead of p*d; a lower order's monomials are the first terms of a
# higher one's, so the K outputs share one basis. One kernel vector r(x) then serves K outputs
# (the exp per training point, the dominant cost, is shared).
REC_CODE, REC_D, REC_N, REC_P, REC_LEN, REC_LINEAR, REC_CONTINUATION, REC_K = range(8)
_REC_HEADER = 8
_CORR_SCALE = (math.sqrt(0.5), 1.0, _SQRT5)


def _trend_recursion(exponents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(parent (p,), var (p,)) with monomial t = monomial parent[t] * c[var[t]] (t >= 1)."""
    index = {tuple(row): t for t, row in enumerate(exponents.tolist())}
    parent = np.zeros(exponents.shape[0])
    var = np.zeros(exponents.shape[0])
    for t, row in enumerate(exponents.tolist()):
        if t == 0:
            continue
        j = next(i for i, e in enumerate(row) if e > 0)
        lower = list(row)
        lower[j] -= 1
        parent[t], var[t] = index[tuple(lower)], j
    return parent, var


def shares_kernel(a: "Kriging", b: "Kriging") -> bool:
    """True if two fitted models have the same kernel vector r(x) at every x: the same training
    inputs, input box, correlation and length scales (as :func:`kneesim.surrogate.kriging.fit_shared`
    makes them), so that one group record can hold both."""
    return (a.correlation == b.correlation and a.extrapolation == b.extrapolation
            and np.array_equal(a.X_, b.X_) and np.array_equal(a.lower_, b.lower_)
            and np.array_equal(a.upper_, b.upper_) and np.array_equal(a.theta_, b.theta_))


def pack_kriging(model: "Kriging") -> np.ndarray:
    """One fitted model as a flat float64 record (layout above, K = 1); evaluated by
    :func:`predict_record`. Needs ``record_scratch_size(record)`` floats of scratch."""
    return pack_kriging_group([model])


def pack_kriging_group(models) -> np.ndarray:
    """K fitted models that share one kernel (:func:`shares_kernel`; e.g. from
    ``kriging.fit_shared``) as one record (layout above); evaluated by
    :func:`predict_record_into` (output k = models[k]). ValueError if they do not share it."""
    models = list(models)
    if not models:
        raise ValueError("pack_kriging_group: needs at least one fitted model")
    for m in models:
        m._require_fitted()
        if m.exponents_[0].any():
            raise ValueError("pack_kriging: row 0 of the trend exponents must be the constant term")
    first = models[0]
    for k, m in enumerate(models[1:], start=1):
        if not shares_kernel(first, m):
            raise ValueError(f"pack_kriging_group: model {k} does not share model 0's kernel (training "
                             "inputs, box, correlation, length scales and extrapolation must be equal)")
    code = _CODE[first.correlation]
    n, d = first.X_.shape
    exponents = max((m.exponents_ for m in models), key=len)
    for k, m in enumerate(models):
        if not np.array_equal(m.exponents_, exponents[: len(m.exponents_)]):
            raise ValueError(f"pack_kriging_group: model {k}'s trend monomials are not a prefix of the highest order's")
    p = exponents.shape[0]
    if d == 6 and not any(np.array_equal(exponents, trend_exponents(6, order)) for order in range(4)):
        raise ValueError("pack_kriging_group: a d = 6 trend must be trend_exponents(6, order) in its order "
                         "(the predictor forms its monomials by that order: _basis6)")
    w = _CORR_SCALE[code] / first.theta_
    ut = (first._scaled(first.X_) * w).T
    parent, var = _trend_recursion(exponents)
    plen = np.array([m.beta_.shape[0] for m in models], dtype=float)
    body = [first.lower_, 1.0 / (first.upper_ - first.lower_), w, parent, var, plen, ut.ravel()]
    for m in models:
        beta = np.zeros(p)
        beta[: m.beta_.shape[0]] = m.beta_
        body += [beta, m.alpha_]
    continued = [m.continuation is not None for m in models]
    if any(continued):
        for m in models:
            mode_limit = m._continuation_codes() if m.continuation is not None else (np.zeros(d), np.zeros(d))
            body += list(mode_limit)
    length = _REC_HEADER + sum(np.asarray(b).size for b in body)
    header = np.zeros(_REC_HEADER)
    header[REC_CODE], header[REC_D], header[REC_N], header[REC_P], header[REC_LEN] = code, d, n, p, length
    header[REC_LINEAR] = 1.0 if first.extrapolation == "linear" else 0.0
    header[REC_CONTINUATION], header[REC_K] = float(any(continued)), len(models)
    return np.concatenate([header] + [np.asarray(b, dtype=np.float64).ravel() for b in body])


def record_scratch_size(record: np.ndarray) -> int:
    """Floats of scratch that :func:`predict_record` / :func:`predict_record_into` need for
    ``record``: n + 2 p + 4 d + K."""
    return int(record[REC_N] + 2 * record[REC_P] + 4 * record[REC_D] + record[REC_K])


@njit(cache=True, _nrt=False, fastmath=_FASTMATH)
def _distance_term(code, h):
    """One input's share of the correlation argument: |h| (exponential) or h^2."""
    return abs(h) if code == 1 else h * h


@njit(cache=True, _nrt=False, fastmath=_FASTMATH)
def _correlation_value(code, s):
    """R from the argument s = sum_j _distance_term(w_j u_j - ut[j, i]) (record layout: the
    constants are in w, so gaussian/exponential are exp(-s) and matern52 has q = sqrt(5) r)."""
    if code == 2:
        q = math.sqrt(s)
        return (1.0 + q + s * (1.0 / 3.0)) * _expneg(q)
    return _expneg(s)


@njit(cache=True, _nrt=False, fastmath=_FASTMATH)
def _argument6(code, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i):
    """Correlation argument of point i for d = 6: sum_j _distance_term(u_j - r_j[i])."""
    return (_distance_term(code, u0 - r0[i]) + _distance_term(code, u1 - r1[i])
            + _distance_term(code, u2 - r2[i]) + _distance_term(code, u3 - r3[i])
            + _distance_term(code, u4 - r4[i]) + _distance_term(code, u5 - r5[i]))


@njit(cache=True, _nrt=False, fastmath=_FASTMATH)
def predict_record(x, rec, scratch):
    """Prediction (output units) of a one-model record (``pack_kriging``; of a group record:
    its output 0) at x (d,) in input units: :func:`predict_record_into` with its out in the
    last K floats of scratch."""
    k = int(rec[REC_K])
    size = scratch.shape[0]
    out = scratch[size - k : size]
    predict_record_into(x, rec, scratch[: size - k], out)
    return out[0]


@njit(cache=True, _nrt=False, fastmath=_FASTMATH)
def predict_record_into(x, rec, scratch, out):
    """Predictions (output units) of the K models of ``rec`` (``pack_kriging_group``) at x (d,)
    in input units, written to out (K,).

    rec: the record (a slice of a larger array is fine); scratch: >= n + 2p + 4d float64,
    overwritten. Allocates nothing, so it can run inside a numba cfunc on raw-pointer arrays.
    Outside the input box a record with linear extrapolation (``rec[REC_LINEAR]``) is
    continued linearly from the nearest box point along each model's analytic gradient there,
    as ``Kriging.predict`` (one evaluation with its gradient per model instead of a plain one)."""
    d = int(rec[REC_D])
    n = int(rec[REC_N])
    p = int(rec[REC_P])
    n_out = int(rec[REC_K])
    o = _REC_HEADER
    lower, inv_range = rec[o : o + d], rec[o + d : o + 2 * d]
    u = scratch[n + p + d : n + p + 2 * d]
    outside = False
    for j in range(d):
        u[j] = (x[j] - lower[j]) * inv_range[j]
        outside = outside or not (0.0 <= u[j] <= 1.0)
    if not outside or rec[REC_LINEAR] == 0.0:
        _predict_scaled(u, rec, scratch, out)
        return
    v = scratch[n + p + 2 * d : n + p + 3 * d]
    for j in range(d):
        v[j] = min(max(u[j], 0.0), 1.0)
    grad = scratch[n + p + 3 * d : n + p + 4 * d]
    for k in range(n_out):
        value = _predict_scaled_gradient(v, u, rec, scratch, grad, k)
        cont = int(rec[REC_LEN]) - 2 * d * (n_out - k)  # output k's continuation, if any
        for j in range(d):
            if u[j] != v[j]:
                slope = grad[j]
                if rec[REC_CONTINUATION] != 0.0:
                    mode, limit = rec[cont + j], rec[cont + d + j]
                    if mode == CONTINUATION_CONSTANT:
                        slope = 0.0
                    elif mode == CONTINUATION_AT_LEAST:
                        slope = min(slope, limit) if limit < 0.0 else max(slope, limit)
                value += slope * (u[j] - v[j])
        out[k] = value


@njit(cache=True, _nrt=False, fastmath=_FASTMATH)
def _sign(a):
    return 1.0 if a > 0.0 else (-1.0 if a < 0.0 else 0.0)


@njit(cache=True, _nrt=False, fastmath=_FASTMATH)
def _correlation_gradient6(code, u, w, ut, alpha, n, grad):
    """d = 6: sum_i alpha_i R_i and its gradient (written to grad (6,)) in one fused pass, one
    loop per code with six accumulators, so that it vectorises like the plain predictor."""
    u0, u1, u2, u3, u4, u5 = u[0] * w[0], u[1] * w[1], u[2] * w[2], u[3] * w[3], u[4] * w[4], u[5] * w[5]
    r0, r1, r2 = ut[0:n], ut[n : 2 * n], ut[2 * n : 3 * n]
    r3, r4, r5 = ut[3 * n : 4 * n], ut[4 * n : 5 * n], ut[5 * n : 6 * n]
    value = g0 = g1 = g2 = g3 = g4 = g5 = 0.0
    if code == 0:  # dR/du_j = -2 a_j w_j R
        for i in range(n):
            a0, a1, a2, a3, a4, a5 = u0 - r0[i], u1 - r1[i], u2 - r2[i], u3 - r3[i], u4 - r4[i], u5 - r5[i]
            f = alpha[i] * _expneg(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3 + a4 * a4 + a5 * a5)
            value += f
            g0 += f * a0
            g1 += f * a1
            g2 += f * a2
            g3 += f * a3
            g4 += f * a4
            g5 += f * a5
        scale = -2.0
    elif code == 1:  # dR/du_j = -sign(a_j) w_j R
        for i in range(n):
            a0, a1, a2, a3, a4, a5 = u0 - r0[i], u1 - r1[i], u2 - r2[i], u3 - r3[i], u4 - r4[i], u5 - r5[i]
            f = alpha[i] * _expneg(abs(a0) + abs(a1) + abs(a2) + abs(a3) + abs(a4) + abs(a5))
            value += f
            g0 += f * _sign(a0)
            g1 += f * _sign(a1)
            g2 += f * _sign(a2)
            g3 += f * _sign(a3)
            g4 += f * _sign(a4)
            g5 += f * _sign(a5)
        scale = -1.0
    else:  # R = (1 + q + q^2/3) e^-q; dR/du_j = -(1 + q)/3 e^-q a_j w_j
        for i in range(n):
            a0, a1, a2, a3, a4, a5 = u0 - r0[i], u1 - r1[i], u2 - r2[i], u3 - r3[i], u4 - r4[i], u5 - r5[i]
            sq = a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3 + a4 * a4 + a5 * a5
            q = math.sqrt(sq)
            e = alpha[i] * _expneg(q)
            value += (1.0 + q + sq * (1.0 / 3.0)) * e
            f = (1.0 + q) * e
            g0 += f * a0
            g1 += f * a1
            g2 += f * a2
            g3 += f * a3
            g4 += f * a4
            g5 += f * a5
        scale = -1.0 / 3.0
    grad[0], grad[1], grad[2] = scale * w[0] * g0, scale * w[1] * g1, scale * w[2] * g2
    grad[3], grad[4], grad[5] = scale * w[3] * g3, scale * w[4] * g4, scale * w[5] * g5
    return value


@njit(cache=True, _nrt=False)
def _predict_scaled_gradient(u, query, rec, scratch, grad, k):
    """Model k of ``rec`` at u (d,) in unit-box coordinates, and its gradient with respect
    to u written to grad (d,) (analytic, as ``Kriging._predict_unit_gradient``), for the
    linear continuation outside the box: d = 6 in one fused pass (_correlation_gradient6),
    other d in a plain loop. The trend's share of grad[j] is formed only where query[j] !=
    u[j] (the inputs past the box; elsewhere grad[j] is not needed and left partial). Uses
    scratch[n:n + p + d] and scratch[n + p + 4d : n + 2p + 4d]."""
    code = int(rec[REC_CODE])
    d = int(rec[REC_D])
    n = int(rec[REC_N])
    p = int(rec[REC_P])
    o = _REC_HEADER
    w = rec[o + 2 * d : o + 3 * d]
    o += 3 * d
    parent, var = rec[o : o + p], rec[o + p : o + 2 * p]
    o += 2 * p + int(rec[REC_K])
    ut = rec[o : o + d * n]
    o += d * n + k * (p + n)
    beta = rec[o : o + p]
    alpha = rec[o + p : o + p + n]
    basis = scratch[n : n + p]
    c = scratch[n + p : n + p + d]
    db = scratch[n + p + 4 * d : n + 2 * p + 4 * d]
    if d == 6:
        value = _correlation_gradient6(code, u, w, ut, alpha, n, grad)
    else:
        value = _correlation_gradient_general(code, u, w, ut, alpha, n, d, grad)
    for j in range(d):
        c[j] = 2.0 * u[j] - 1.0
    value += _trend_value(c, beta, parent, var, basis)
    for j in range(d):  # d basis / d c_j by the same recursion; d c / d u = 2
        if query[j] == u[j]:
            continue
        db[0] = 0.0
        g = 0.0
        for m in range(1, p):
            k = int(parent[m])
            db[m] = db[k] * c[int(var[m])] + (basis[k] if int(var[m]) == j else 0.0)
            g += beta[m] * db[m]
        grad[j] += 2.0 * g
    return value


@njit(cache=True, _nrt=False)
def _correlation_gradient_general(code, u, w, ut, alpha, n, d, grad):
    """Any d: sum_i alpha_i R_i, and its gradient written to grad (d,)."""
    value = 0.0
    for j in range(d):
        grad[j] = 0.0
    for i in range(n):
        s = 0.0
        for j in range(d):
            a = w[j] * u[j] - ut[j * n + i]
            s += abs(a) if code == 1 else a * a
        if code == 2:  # R = (1 + q + q^2/3) e^-q, dR/du_j = -(1 + q)/3 e^-q a_j w_j
            q = math.sqrt(s)
            e = _expneg(q)
            value += alpha[i] * (1.0 + q + s / 3.0) * e
            f = -alpha[i] * (1.0 + q) * e / 3.0
        else:  # R = e^-s; dR/du_j = -2 a_j w_j R (gaussian), -sign(a_j) w_j R (exponential)
            e = _expneg(s)
            value += alpha[i] * e
            f = -alpha[i] * e * (1.0 if code == 1 else 2.0)
        for j in range(d):
            a = w[j] * u[j] - ut[j * n + i]
            if code == 1:
                grad[j] += f * w[j] * _sign(a)
            else:
                grad[j] += f * a * w[j]
    return value


@njit(cache=True, fastmath=_FASTMATH)
def _kernel_vector6(code, u0, u1, u2, u3, u4, u5, ut, n, out):
    """The kernel vector r (n,) into out for d = 6, from the scaled point's w_j u_j: one loop
    per correlation code (the branch outside the loops, so that each vectorises)."""
    r0, r1, r2 = ut[0:n], ut[n : 2 * n], ut[2 * n : 3 * n]
    r3, r4, r5 = ut[3 * n : 4 * n], ut[4 * n : 5 * n], ut[5 * n : 6 * n]
    if code == 0:
        for i in range(n):
            out[i] = _correlation_value(0, _argument6(0, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i))
    elif code == 1:
        for i in range(n):
            out[i] = _correlation_value(1, _argument6(1, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i))
    else:
        for i in range(n):
            out[i] = _correlation_value(2, _argument6(2, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i))


@njit(cache=True, _nrt=False, fastmath=_FASTMATH)
def _group_sums2(code, u0, u1, u2, u3, u4, u5, ut, n, a0, a1, sums):
    """:func:`_group_sums6` for a group of two outputs (the reference stage's yt, xr)."""
    r0, r1, r2 = ut[0:n], ut[n : 2 * n], ut[2 * n : 3 * n]
    r3, r4, r5 = ut[3 * n : 4 * n], ut[4 * n : 5 * n], ut[5 * n : 6 * n]
    s0 = s1 = 0.0
    if code == 0:
        for i in range(n):
            e = _correlation_value(0, _argument6(0, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i))
            s0 += a0[i] * e
            s1 += a1[i] * e
    elif code == 1:
        for i in range(n):
            e = _correlation_value(1, _argument6(1, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i))
            s0 += a0[i] * e
            s1 += a1[i] * e
    else:
        for i in range(n):
            e = _correlation_value(2, _argument6(2, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i))
            s0 += a0[i] * e
            s1 += a1[i] * e
    sums[0], sums[1] = s0, s1


@njit(cache=True, _nrt=False, fastmath=_FASTMATH)
def _group_sums6(code, u0, u1, u2, u3, u4, u5, ut, n, a0, a1, a2, a3, a4, a5, sums):
    """d = 6, up to six outputs sharing one kernel: sums[k] = sum_i a_k[i] R_i (the weights
    a0..a5 (n,) each; pass one output's twice to pad a smaller group) in one pass over the
    points, each exp used six times and no kernel vector written and re-read (faster than the
    vector and K dot products: docs/performance.md). One loop per correlation code."""
    r0, r1, r2 = ut[0:n], ut[n : 2 * n], ut[2 * n : 3 * n]
    r3, r4, r5 = ut[3 * n : 4 * n], ut[4 * n : 5 * n], ut[5 * n : 6 * n]
    s0 = s1 = s2 = s3 = s4 = s5 = 0.0
    if code == 0:
        for i in range(n):
            e = _correlation_value(0, _argument6(0, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i))
            s0 += a0[i] * e
            s1 += a1[i] * e
            s2 += a2[i] * e
            s3 += a3[i] * e
            s4 += a4[i] * e
            s5 += a5[i] * e
    elif code == 1:
        for i in range(n):
            e = _correlation_value(1, _argument6(1, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i))
            s0 += a0[i] * e
            s1 += a1[i] * e
            s2 += a2[i] * e
            s3 += a3[i] * e
            s4 += a4[i] * e
            s5 += a5[i] * e
    else:
        for i in range(n):
            e = _correlation_value(2, _argument6(2, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i))
            s0 += a0[i] * e
            s1 += a1[i] * e
            s2 += a2[i] * e
            s3 += a3[i] * e
            s4 += a4[i] * e
            s5 += a5[i] * e
    sums[0], sums[1], sums[2], sums[3], sums[4], sums[5] = s0, s1, s2, s3, s4, s5


@njit(cache=True, _nrt=False, fastmath=_FASTMATH)
def _kernel_vector(code, u, w, ut, n, d, out):
    """The kernel vector r (n,) into out for any d, at the unit-box point u (d,) (w: the
    record's length-scale weights), one input at a time."""
    for i in range(n):
        out[i] = 0.0
    for j in range(d):
        uw = u[j] * w[j]
        row = ut[j * n : (j + 1) * n]
        if code == 1:
            for i in range(n):
                out[i] += _distance_term(1, uw - row[i])
        else:
            for i in range(n):
                out[i] += _distance_term(0, uw - row[i])
    if code == 2:
        for i in range(n):
            out[i] = _correlation_value(2, out[i])
    else:
        for i in range(n):
            out[i] = _correlation_value(0, out[i])


@njit(cache=True, _nrt=False, fastmath=_FASTMATH)
def _predict_scaled(u, rec, scratch, out):
    """The K Kriging predictors of record ``rec`` at u (d,) in unit-box coordinates, into out
    (K,) (u is read, not written; scratch[:n + p + d] and scratch[n + p + 2d : n + p + 3d]
    are overwritten).

    d = 6 and K <= 6 (every stage of the surrogate): one fused pass over the points forms the
    distance, the exp and the K weighted sums, with no array written and re-read (faster:
    docs/performance.md). More models or other d: the kernel vector r (n) in one pass into
    scratch, then one dot product with each model's weights. All forms vectorise and share
    _distance_term / _correlation_value / _expneg."""
    code = int(rec[REC_CODE])
    d = int(rec[REC_D])
    n = int(rec[REC_N])
    p = int(rec[REC_P])
    n_out = int(rec[REC_K])
    # Sub-arrays as slices, indexed from 0 by range() counters: with rec[offset + i] numba's
    # negative-index wraparound check stays in the loop and blocks vectorisation.
    o = _REC_HEADER
    w = rec[o + 2 * d : o + 3 * d]  # after lower (d), inv_range (d): used by predict_record
    o += 3 * d
    parent, var = rec[o : o + p], rec[o + p : o + 2 * p]
    plen = rec[o + 2 * p : o + 2 * p + n_out]
    o += 2 * p + n_out
    ut = rec[o : o + d * n]
    o += d * n  # then per output: beta (p), alpha (n)
    s = scratch[:n]  # the kernel vector (groups, general d)
    basis = scratch[n : n + p]
    c = scratch[n + p : n + p + d]  # first the scaled point u, then the centred 2u - 1
    for j in range(d):
        c[j] = u[j]
    # One loop per correlation code (the branch outside the loops: LLVM did not unswitch it, and
    # with it inside, nothing vectorised); within each branch code is
    # known, so the helpers fold to one formula.
    if d == 6:
        u0, u1, u2, u3, u4, u5 = c[0] * w[0], c[1] * w[1], c[2] * w[2], c[3] * w[3], c[4] * w[4], c[5] * w[5]
        r0, r1, r2 = ut[0:n], ut[n : 2 * n], ut[2 * n : 3 * n]
        r3, r4, r5 = ut[3 * n : 4 * n], ut[4 * n : 5 * n], ut[5 * n : 6 * n]
        if n_out == 1:
            alpha = rec[o + p : o + p + n]
            acc = 0.0
            if code == 0:
                for i in range(n):
                    acc += alpha[i] * _correlation_value(0, _argument6(0, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i))
            elif code == 1:
                for i in range(n):
                    acc += alpha[i] * _correlation_value(1, _argument6(1, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i))
            else:
                for i in range(n):
                    acc += alpha[i] * _correlation_value(2, _argument6(2, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i))
            for j in range(d):
                c[j] = 2.0 * c[j] - 1.0
            out[0] = acc + _trend_value(c, rec[o : o + p], parent, var, basis)
            return
        if n_out <= 6:  # one fused pass for the group (padded with output 0's weights)
            step = p + n
            a0 = o + p
            last = n_out - 1
            sums = scratch[n + p + 2 * d : n + p + 3 * d]  # predict_record_into's v: unused on this path
            if n_out == 2:
                _group_sums2(code, u0, u1, u2, u3, u4, u5, ut, n, rec[a0 : a0 + n], rec[a0 + step : a0 + step + n], sums)
            else:
                _group_sums6(code, u0, u1, u2, u3, u4, u5, ut, n, rec[a0 : a0 + n],
                             rec[a0 + min(1, last) * step : a0 + min(1, last) * step + n],
                             rec[a0 + min(2, last) * step : a0 + min(2, last) * step + n],
                             rec[a0 + min(3, last) * step : a0 + min(3, last) * step + n],
                             rec[a0 + min(4, last) * step : a0 + min(4, last) * step + n],
                             rec[a0 + min(5, last) * step : a0 + min(5, last) * step + n], sums)
            for j in range(d):
                c[j] = 2.0 * c[j] - 1.0
            for k in range(n_out):
                beta = rec[o + k * step : o + k * step + p]
                if k == 0:
                    out[0] = sums[0] + _trend_value(c, beta, parent, var, basis)
                else:  # the basis is the one output 0's _trend_value wrote; beta is 0 past plen[k]
                    acc = sums[k]
                    for m in range(int(plen[k])):
                        acc += beta[m] * basis[m]
                    out[k] = acc
            return
        _kernel_vector6(code, u0, u1, u2, u3, u4, u5, ut, n, s)
    else:
        _kernel_vector(code, c, w, ut, n, d, s)
    for j in range(d):
        c[j] = 2.0 * c[j] - 1.0
    for k in range(n_out):
        beta = rec[o : o + p]
        alpha = rec[o + p : o + p + n]
        acc = 0.0
        for i in range(n):
            acc += alpha[i] * s[i]
        if k == 0:
            out[0] = acc + _trend_value(c, beta, parent, var, basis)
        else:  # the basis is the one output 0's _trend_value wrote
            for m in range(p):
                acc += beta[m] * basis[m]
            out[k] = acc
        o += p + n


@njit(cache=True, _nrt=False, fastmath=_FASTMATH)
def _basis6(c, p, basis):
    """The first p (1, 7, 28 or 84) monomials of ``trend_exponents(6, order)`` at c (6,) into
    basis, each the same product as the record's recursion (b_(i, rest) = b_rest c_i), with the
    indices in the code instead of read from parent/var: the indirect loads made the recursion
    3x slower (docs/performance.md)."""
    basis[0] = 1.0
    if p == 1:
        return
    for j in range(6):
        basis[1 + j] = c[j]
    if p == 7:
        return
    m = 7
    for i in range(6):
        for j in range(i, 6):
            basis[m] = c[j] * c[i]
            m += 1
    if p == 28:
        return
    for i in range(6):
        for j in range(i, 6):
            first = 7 + (j * (13 - j)) // 2 - j  # index of the degree-2 term (j, k) is first + k
            for k in range(j, 6):
                basis[m] = basis[first + k] * c[i]
                m += 1


@njit(cache=True, _nrt=False, fastmath=_FASTMATH)
def _trend_value(c, beta, parent, var, basis):
    """sum_m beta_m b_m(c) at centred coordinates c (d,), the monomials (b_0 = 1, b_m =
    b_parent[m] c_var[m]; for d = 6 by :func:`_basis6`, the same products) written to basis
    (p,) first, then one dot product (a separate loop, so that the sum vectorises instead of
    one serial chain of p additions)."""
    p = beta.shape[0]
    if c.shape[0] == 6:  # pack_kriging_group checked that a d = 6 record has the canonical order
        _basis6(c, p, basis)
    else:
        basis[0] = 1.0
        for m in range(1, p):
            basis[m] = basis[int(parent[m])] * c[int(var[m])]
    acc = 0.0
    for m in range(p):
        acc += beta[m] * basis[m]
    return acc


@njit(cache=True)
def _stack_predict_one(x, data, offsets, scratch, out):
    """Evaluate the k records data[offsets[m]:offsets[m+1]] at x (d,); writes out (k,)."""
    for m in range(out.shape[0]):
        out[m] = predict_record(x, data[offsets[m] : offsets[m + 1]], scratch)


class KrigingStack:
    """Several fitted Kriging models with the same input dimension d, packed into one flat
    record array (``pack_kriging``) and evaluated together at one point by one compiled (numba,
    cached) call.

    ``predict_one(x)`` -> (k,) predictions in each model's output units, x (d,) in input units
    (each model applies its own input box). Attributes: ``d``, ``k``, ``data`` (concatenated
    records), ``offsets`` (k + 1,) int64 (record m is data[offsets[m]:offsets[m + 1]]),
    ``scratch`` (reused by every call: one stack is not for concurrent threads).
    """

    def __init__(self, models):
        models = list(models)
        if not models:
            raise ValueError("KrigingStack: needs at least one fitted model")
        for model in models:
            model._require_fitted()
        d = models[0].lower_.shape[0]
        dims = [m.lower_.shape[0] for m in models]
        if any(v != d for v in dims):
            raise ValueError(f"KrigingStack: all models must have the same input dimension, got {dims}")
        records = [pack_kriging(m) for m in models]
        self.d, self.k = d, len(models)
        self.data = np.concatenate(records)
        self.offsets = np.cumsum([0] + [r.size for r in records]).astype(np.int64)
        self.scratch = np.empty(max(record_scratch_size(r) for r in records))

    def predict_one(self, x, out=None) -> np.ndarray:
        """(k,) predictions at x (d,) in input units; ``out`` (k,) float64 may be reused."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.d,):
            raise ValueError(f"KrigingStack.predict_one: x must have shape ({self.d},), got {x.shape}")
        if out is None:
            out = np.empty(self.k)
        _stack_predict_one(x, self.data, self.offsets, self.scratch, out)
        return out


@njit(cache=True, fastmath=_FASTMATH)
def local_variance_record(x, rec, m):
    """Simple-Kriging variance factor (-) of record ``rec``'s kernel at x (d,) in input units,
    conditioned on the ``m`` training points most correlated with x: 1 - r_m' R_mm^-1 r_m,
    in [0, 1] (times an output's process variance sigma2: its error variance).

    Why local: the full Kriging variance costs O(n^2) per query (``Kriging.predict_sd``), far
    too slow for every evaluation of a simulation; conditioning on fewer points can only raise
    the simple-Kriging variance, so this is an upper estimate of the full one that costs one
    kernel pass and an m x m Cholesky. The factor is built incrementally in decreasing order of
    correlation; a point whose pivot is below 1e-10 (nearly a combination of those already
    taken: it adds no information) is skipped rather than failing the factorisation.
    Allocates its own (n + m^2 + 2m) scratch: call it from Python or njit code, not a cfunc."""
    code = int(rec[REC_CODE])
    d = int(rec[REC_D])
    n = int(rec[REC_N])
    p = int(rec[REC_P])
    o = _REC_HEADER
    lower, inv_range, w = rec[o : o + d], rec[o + d : o + 2 * d], rec[o + 2 * d : o + 3 * d]
    o += 3 * d + 2 * p + int(rec[REC_K])
    ut = rec[o : o + d * n]
    u = np.empty(d)
    for j in range(d):
        u[j] = (x[j] - lower[j]) * inv_range[j]
    r = np.empty(n)
    if d == 6:
        _kernel_vector6(code, u[0] * w[0], u[1] * w[1], u[2] * w[2], u[3] * w[3], u[4] * w[4], u[5] * w[5], ut, n, r)
    else:
        _kernel_vector(code, u, w, ut, n, d, r)
    m = min(m, n)
    # the m largest correlations, in decreasing order (a partition, then a sort of m)
    threshold = np.partition(r, n - m)[n - m]
    top = np.nonzero(r >= threshold)[0]
    order = top[np.argsort(-r[top])][:m]
    chol = np.zeros((m, m))  # lower Cholesky factor of R over the kept points
    kept_idx = np.empty(m, dtype=np.int64)
    v = np.zeros(m)  # L^-1 r over the kept points
    row = np.zeros(m)
    kept = 0
    factor = 1.0
    for c in range(m):
        ic = order[c]
        for k in range(kept):  # row = L^-1 R[kept, ic], forward substitution
            ik = kept_idx[k]
            s = 0.0
            for j in range(d):
                s += _distance_term(code, ut[j * n + ik] - ut[j * n + ic])
            s = _correlation_value(code, s)
            for q in range(k):
                s -= chol[k, q] * row[q]
            row[k] = s / chol[k, k]
        pivot = 1.0
        dot = 0.0
        for k in range(kept):
            pivot -= row[k] * row[k]
            dot += row[k] * v[k]
        if pivot <= 1e-10:
            continue
        diag = math.sqrt(pivot)
        for k in range(kept):
            chol[kept, k] = row[k]
        chol[kept, kept] = diag
        v[kept] = (r[ic] - dot) / diag
        factor -= v[kept] * v[kept]
        kept_idx[kept] = ic
        kept += 1
    return max(factor, 0.0)
