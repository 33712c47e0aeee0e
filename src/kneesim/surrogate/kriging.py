"""Universal Kriging: polynomial trend + stationary anisotropic correlation, fitted by maximum
profile likelihood, with closed-form leave-one-out residuals and a compiled one-point predictor.

Why by hand: the study needs a polynomial trend up to cubic order (84 terms in 6-D),
anisotropic Gaussian/exponential/Matérn-5/2 correlation, generalised-least-squares trend and
maximum-likelihood length scales, fitted for 8 outputs in well under two minutes, and then
evaluated ~10^5 times per dynamic simulation at a few µs per output. SMT's KRG has at most a
quadratic trend; scikit-learn's GaussianProcessRegressor has no polynomial trend at all;
OpenTURNS has everything but fits slowly (~21 s per output, as reported in issue 4) and ~20 µs per
call. The maths is in docs/kriging.md; OpenTURNS is the reference in the tests.

Conventions (all in the unit box, see docs/kriging.md):
- Inputs are scaled to u = (x - lower) / (upper - lower), with the box from the training data
  (or ``bounds=``). Length scales ``theta`` (d,) are in these scaled units (dimensionless; a
  physical length scale is theta * (upper - lower) in the input's units).
- Correlations, h = u - u':
    gaussian     R = exp(-1/2 sum_j (h_j / theta_j)^2)            (OpenTURNS SquaredExponential)
    exponential  R = exp(-sum_j |h_j| / theta_j)                   (OpenTURNS AbsoluteExponential)
    matern52     r = sqrt(sum_j (h_j / theta_j)^2),
                 R = (1 + sqrt5 r + 5 r^2 / 3) exp(-sqrt5 r)        (OpenTURNS MaternModel nu=2.5)
- Trend: all monomials of total degree <= ``trend`` in c = 2 u - 1 (centred, in [-1, 1] for
  conditioning). The span equals that of monomials in the raw inputs, so the predictor does not
  depend on this choice.
- Outputs are standardised (mean 0, std 1) during fitting only, for a well-scaled likelihood;
  the stored trend coefficients ``beta`` and weights ``alpha`` are in the output's own units.
- Nugget: ``nugget`` (default 1e-12, as OpenTURNS' default nugget factor) is added to the
  diagonal of the correlation matrix (relative to the process variance) so that the Cholesky
  factorisation succeeds; if it fails at the final length scales, the nugget is raised tenfold
  up to 1e-6 and the value used is stored (``nugget_used``). The training residual is exactly
  y_i - yhat(x_i) = nugget_used * alpha_i: measured 2e-8 relative to the output range for a
  cubic+Gaussian fit at n = 600 in 6-D (1e-10 gave 2e-6 there, with no gain in robustness).
"""
from __future__ import annotations

import contextlib
import itertools
import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

try:  # limits OpenBLAS threads during fitting (see Kriging's blas_threads)
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover - optional: fitting still works, only slower here
    threadpool_limits = None

__all__ = [
    "CORRELATIONS",
    "Kriging",
    "KrigingStack",
    "fast_expneg",
    "n_trend_terms",
    "pack_kriging",
    "predict_record",
    "record_scratch_size",
    "select_by_cv",
    "trend_exponents",
]

CORRELATIONS = ("gaussian", "exponential", "matern52")
EXTRAPOLATIONS = ("linear", "kriging")
_CODE = {"gaussian": 0, "exponential": 1, "matern52": 2}
_SQRT5 = math.sqrt(5.0)
_FORMAT = "kneesim.kriging"
_FORMAT_VERSION = 1
_MAX_NUGGET = 1e-6
# Objective value returned where the correlation matrix is numerically not positive definite;
# finite so that L-BFGS-B backtracks instead of aborting.
_PENALTY = 1e20


def trend_exponents(d: int, order: int) -> np.ndarray:
    """Exponents (p, d), int64, of all monomials of total degree <= ``order`` in d variables,
    by increasing degree (row 0 is the constant). p = C(d + order, order); 84 for d=6, order=3."""
    if order not in (0, 1, 2, 3):
        raise ValueError(f"trend order must be 0, 1, 2 or 3, got {order!r}")
    rows = []
    for degree in range(order + 1):
        for combo in itertools.combinations_with_replacement(range(d), degree):
            row = np.zeros(d, dtype=np.int64)
            for j in combo:
                row[j] += 1
            rows.append(row)
    return np.array(rows, dtype=np.int64).reshape(-1, d)


def n_trend_terms(d: int, order: int) -> int:
    """Number of trend terms C(d + order, order)."""
    return math.comb(d + order, order)


def _trend_matrix(c: np.ndarray, exponents: np.ndarray) -> np.ndarray:
    """Trend basis (m, p) at centred coordinates c (m, d)."""
    max_degree = int(exponents.max(initial=0))
    powers = c[:, :, None] ** np.arange(max_degree + 1)  # (m, d, max_degree + 1)
    basis = np.ones((c.shape[0], exponents.shape[0]))
    for j in range(c.shape[1]):
        basis *= powers[:, j, exponents[:, j]]
    return basis


def _correlation(code: int, u_a: np.ndarray, u_b: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Correlation matrix (m_a, m_b) between scaled points u_a (m_a, d) and u_b (m_b, d)."""
    s = np.zeros((u_a.shape[0], u_b.shape[0]))
    for j in range(u_a.shape[1]):
        h = (u_a[:, j, None] - u_b[None, :, j]) / theta[j]
        s += np.abs(h) if code == 1 else h * h
    return _correlation_from_s(code, s)


def _correlation_from_s(code: int, s: np.ndarray) -> np.ndarray:
    """R from the scaled distance sum s (squared for gaussian/matern52, L1 for exponential)."""
    if code == 0:
        return np.exp(-0.5 * s)
    if code == 1:
        return np.exp(-s)
    r = np.sqrt(s)
    return (1.0 + _SQRT5 * r + (5.0 / 3.0) * s) * np.exp(-_SQRT5 * r)


def _trend_gradient(c: np.ndarray, exponents: np.ndarray, j: int) -> np.ndarray:
    """d basis / d c_j (m, p) at centred coordinates c (m, d)."""
    e = exponents[:, j]
    lowered = exponents.copy()
    lowered[:, j] = np.maximum(e - 1, 0)
    return _trend_matrix(c, lowered) * e


def _correlation_gradient(code: int, u: np.ndarray, u_train: np.ndarray, theta: np.ndarray):
    """R (m, n) and dR/du_j (d, m, n) between scaled points u (m, d) and u_train (n, d)."""
    h = (u[:, None, :] - u_train[None, :, :]) / theta  # (m, n, d), h_j / theta_j
    if code == 1:
        R = np.exp(-np.abs(h).sum(axis=2))
        return R, np.moveaxis(-np.sign(h) / theta * R[:, :, None], 2, 0)
    s = (h * h).sum(axis=2)
    if code == 0:
        R = np.exp(-0.5 * s)
        factor = R  # dR/du_j = -h_j/theta_j^2 R
    else:
        q = _SQRT5 * np.sqrt(s)
        e = np.exp(-q)
        R = (1.0 + q + q * q / 3.0) * e
        factor = (5.0 / 3.0) * (1.0 + q) * e  # dR/du_j = -(5/3)(1 + q) e^-q h_j/theta_j^2
    return R, np.moveaxis(-(h / theta) * factor[:, :, None], 2, 0)


@dataclass(frozen=True)
class _Factorisation:
    """Everything at one set of length scales that fit, LOO and the gradient need."""

    chol: np.ndarray  # (n, n) lower Cholesky factor of R + nugget I
    q: np.ndarray  # (n, p) orthonormal factor of L^-1 F
    g: np.ndarray  # (p, p) upper-triangular factor of L^-1 F
    beta: np.ndarray  # (p,) GLS trend coefficients (standardised output)
    alpha: np.ndarray  # (n,) R^-1 (y - F beta) (standardised output)
    sigma2: float  # ML process variance (standardised output)
    objective: float  # negative profile log-likelihood, constants dropped
    corr: np.ndarray  # (n, n) R without nugget


def _factorise(code, s, f, ys, nugget) -> _Factorisation | None:
    """GLS fit at fixed correlation; None if R + nugget I is not numerically SPD."""
    n = ys.shape[0]
    corr = _correlation_from_s(code, s)
    mat = corr.copy()
    mat.flat[:: n + 1] += nugget
    try:
        chol = scipy.linalg.cholesky(mat, lower=True, check_finite=False)
    except np.linalg.LinAlgError:
        return None
    f_t = scipy.linalg.solve_triangular(chol, f, lower=True, check_finite=False)
    y_t = scipy.linalg.solve_triangular(chol, ys, lower=True, check_finite=False)
    q, g = np.linalg.qr(f_t)
    diag = np.abs(np.diag(g))
    if diag.min() <= 1e-12 * diag.max():
        return None  # trend columns numerically dependent at these points
    beta = scipy.linalg.solve_triangular(g, q.T @ y_t, check_finite=False)
    r_t = y_t - f_t @ beta
    sigma2 = max(float(r_t @ r_t) / n, np.finfo(float).tiny)
    alpha = scipy.linalg.solve_triangular(chol, r_t, lower=True, trans=1, check_finite=False)
    objective = 0.5 * n * math.log(sigma2) + float(np.sum(np.log(np.diag(chol))))
    return _Factorisation(chol, q, g, beta, alpha, sigma2, objective, corr)


def _cho_inverse(chol: np.ndarray) -> np.ndarray:
    """(L L^T)^-1 (n, n) from the lower Cholesky factor, by LAPACK potri (n^3/3 flops)."""
    inv, info = scipy.linalg.lapack.dpotri(chol, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"dpotri failed with info={info}")
    inv = np.tril(inv)
    return inv + np.tril(inv, -1).T


class _Objective:
    """Negative profile log-likelihood and its analytic gradient in log(theta).

    J = n/2 log(sigma2) + 1/2 log det R, and with alpha = R^-1 (y - F beta),
    dJ/dlog(theta_k) = 1/2 sum_ij (R^-1 - alpha alpha^T / sigma2)_ij dR_ij/dlog(theta_k)
    (the GLS beta is stationary, so it does not contribute: envelope theorem).
    """

    def __init__(self, code, dist_pow, f, ys, nugget):
        self.code, self.dist_pow, self.f, self.ys, self.nugget = code, dist_pow, f, ys, nugget
        self.d = dist_pow.shape[0]
        self.flat = dist_pow.reshape(self.d, -1)
        self.power = 1 if code == 1 else 2
        self.best = (math.inf, None)
        self.evaluations = 0

    def value(self, log_theta) -> float:
        """J alone (no gradient: skips the n^3 inverse)."""
        return self._factor(np.exp(log_theta))[0]

    def _factor(self, theta):
        scale = theta ** (-self.power)  # (d,)
        s = np.tensordot(scale, self.dist_pow, axes=1)
        fac = _factorise(self.code, s, self.f, self.ys, self.nugget)
        self.evaluations += 1
        if fac is None:
            return _PENALTY, None, s, scale
        if fac.objective < self.best[0]:
            self.best = (fac.objective, theta.copy())
        return fac.objective, fac, s, scale

    def __call__(self, log_theta):
        """(J, dJ/dlog(theta) (d,))."""
        _, fac, s, scale = self._factor(np.exp(log_theta))
        if fac is None:
            # push toward shorter length scales, where R is better conditioned
            return _PENALTY, np.full(self.d, float(self.ys.shape[0]))
        w = _cho_inverse(fac.chol)
        w -= np.outer(fac.alpha, fac.alpha) / fac.sigma2
        if self.code == 2:
            r = np.sqrt(s)
            dfac = (5.0 / 3.0) * (1.0 + _SQRT5 * r) * np.exp(-_SQRT5 * r)
        else:
            dfac = fac.corr
        w *= dfac
        grad = 0.5 * (self.flat @ w.ravel()) * scale
        return fac.objective, grad


def _check_matrix(name: str, a: np.ndarray, ndim: int) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != ndim:
        want = "(n, d)" if ndim == 2 else "(n,)"
        raise ValueError(f"Kriging: {name} must have shape {want}, got {a.shape}")
    bad = ~np.isfinite(a)
    if bad.any():
        rows = np.unique(np.nonzero(bad)[0])[:10].tolist()
        raise ValueError(f"Kriging: {name} contains NaN or inf (rows {rows})")
    return a


class Kriging:
    """Universal Kriging regressor (scikit-learn-like).

    Parameters
    ----------
    trend : total polynomial order of the trend, 0..3.
    correlation : "gaussian", "exponential" or "matern52" (definitions in the module docstring).
    n_starts : number of L-BFGS-B starts in log(theta) (start 0 at the best isotropic theta,
        the others log-normal perturbations of it, seeded by ``seed``).
    seed : seed of the start points.
    nugget : added to the correlation matrix diagonal (relative to the process variance).
    theta_bounds : (min, max) length scale in unit-box units for the optimisation.
    theta : (d,) fixed length scales: no optimisation (used for comparisons and LOO checks).
    bounds : optional (lower (d,), upper (d,)) input box in input units; default: the training
        data's min/max per column.
    maxiter : L-BFGS-B iteration limit per start.
    extrapolation : "linear" (default) or "kriging": what ``predict`` gives outside the input
        box. "linear": the value at the nearest box point plus its gradient there times the
        distance past the face (the predictor continued linearly from the box face);
        "kriging": the raw predictor, which outside the data reverts to the polynomial trend
        (a cubic trend then grows cubically). Inside the box both are identical.
    continuation : optional (d,) entries, how the linear continuation treats each input past
        the box: "linear" (the gradient as it is), "constant" (slope 0: the value at the face),
        or a number s (output units per input unit): at least as steep as s in its direction,
        i.e. slope min(gradient, s) for s < 0, max(gradient, s) for s > 0. For a load known to
        fall or rise steeply past the data (the axial load as the femur lifts), so that a wiggle
        or a flat spot of the fit at a face cannot extrapolate into a runaway. None: all
        "linear".
    blas_threads : BLAS threads while fitting (default 1; None leaves the library default).
        On the 2-core machine here, multi-threaded OpenBLAS made 600x600 Cholesky/QR 4-20x
        slower than one thread (65 ms vs 2.9 ms), and parallel static analyses want the cores.

    Attributes after ``fit``: ``theta_`` (d,), ``beta_`` (p,), ``alpha_`` (n,), ``sigma2_``
    (output units²), ``nugget_used_``, ``neg_log_likelihood_``, ``lower_``, ``upper_``, ``X_``,
    ``y_``, ``exponents_`` (p, d), ``fit_s_``, ``n_evaluations_``.
    """

    def __init__(
        self,
        trend: int = 3,
        correlation: str = "gaussian",
        n_starts: int = 4,
        seed: int = 0,
        nugget: float = 1e-12,
        theta_bounds: tuple[float, float] = (1e-2, 1e1),
        theta=None,
        bounds=None,
        maxiter: int = 100,
        extrapolation: str = "linear",
        continuation=None,
        blas_threads: int | None = 1,
    ):
        if trend not in (0, 1, 2, 3):
            raise ValueError(f"Kriging: trend must be 0, 1, 2 or 3, got {trend!r}")
        if correlation not in _CODE:
            raise ValueError(f"Kriging: correlation must be one of {CORRELATIONS}, got {correlation!r}")
        if int(n_starts) != n_starts or n_starts < 1:
            raise ValueError(f"Kriging: n_starts must be a positive integer, got {n_starts!r}")
        if not (0.0 <= nugget <= _MAX_NUGGET):
            raise ValueError(f"Kriging: nugget must be in [0, {_MAX_NUGGET}], got {nugget!r}")
        lo, hi = (float(v) for v in theta_bounds)
        if not (0.0 < lo < hi < math.inf):
            raise ValueError(f"Kriging: theta_bounds must satisfy 0 < min < max, got {theta_bounds!r}")
        self.trend = int(trend)
        self.correlation = correlation
        self.n_starts = int(n_starts)
        self.seed = int(seed)
        self.nugget = float(nugget)
        self.theta_bounds = (lo, hi)
        self.theta = None if theta is None else np.asarray(theta, dtype=np.float64)
        self.bounds = bounds
        if extrapolation not in EXTRAPOLATIONS:
            raise ValueError(f"Kriging: extrapolation must be one of {EXTRAPOLATIONS}, got {extrapolation!r}")
        self.maxiter = int(maxiter)
        self.extrapolation = extrapolation
        if continuation is not None:
            continuation = tuple(c if isinstance(c, str) else float(c) for c in continuation)
            bad = [c for c in continuation
                   if (isinstance(c, str) and c not in ("linear", "constant"))
                   or (not isinstance(c, str) and not (math.isfinite(c) and c != 0.0))]
            if bad:
                raise ValueError(f"Kriging: continuation entries must be 'linear', 'constant' or a finite "
                                 f"non-zero slope, got {bad}")
        self.continuation = continuation
        self.blas_threads = blas_threads
        self._stack = None

    def _blas_limit(self):
        if self.blas_threads is None or threadpool_limits is None:
            return contextlib.nullcontext()
        return threadpool_limits(limits=int(self.blas_threads), user_api="blas")

    # ------------------------------------------------------------------ fitting
    def _scaled(self, x: np.ndarray) -> np.ndarray:
        return (x - self.lower_) / (self.upper_ - self.lower_)

    def fit(self, X, y) -> "Kriging":
        """Fit to X (n, d) in input units and y (n,) in output units; returns self."""
        X = _check_matrix("X", X, 2)
        y = _check_matrix("y", y, 1)
        n, d = X.shape
        if y.shape[0] != n:
            raise ValueError(f"Kriging: X has {n} rows but y has {y.shape[0]} values")
        p = n_trend_terms(d, self.trend)
        if n <= p:
            raise ValueError(
                f"Kriging: n = {n} training points must exceed the {p} terms of a trend of order "
                f"{self.trend} in {d}-D"
            )
        if self.bounds is None:
            lower, upper = X.min(axis=0), X.max(axis=0)
        else:
            lower = np.asarray(self.bounds[0], dtype=np.float64)
            upper = np.asarray(self.bounds[1], dtype=np.float64)
            if lower.shape != (d,) or upper.shape != (d,):
                raise ValueError(f"Kriging: bounds must be two arrays of shape ({d},)")
        flat = np.flatnonzero(~(upper > lower))
        if flat.size:
            raise ValueError(
                f"Kriging: input column(s) {flat.tolist()} have an empty range "
                f"(lower={lower[flat]}, upper={upper[flat]}); pass bounds= or drop the column"
            )
        if self.continuation is not None and len(self.continuation) != d:
            raise ValueError(f"Kriging: continuation must have {d} entries, got {len(self.continuation)}")
        if self.theta is not None and (self.theta.shape != (d,) or np.any(~(self.theta > 0))):
            raise ValueError(f"Kriging: theta must be {d} positive length scales, got {self.theta}")

        with self._blas_limit():
            return self._fit(X, y, lower, upper)

    def _fit(self, X, y, lower, upper) -> "Kriging":
        n, d = X.shape
        start = time.perf_counter()
        code = _CODE[self.correlation]
        self.lower_, self.upper_, self.X_, self.y_ = lower, upper, X, y
        self.exponents_ = trend_exponents(d, self.trend)
        u = self._scaled(X)
        f = _trend_matrix(2.0 * u - 1.0, self.exponents_)
        y_mean = float(y.mean())
        y_std = float(y.std()) or 1.0
        ys = (y - y_mean) / y_std
        diff = np.abs(u.T[:, :, None] - u.T[:, None, :])  # (d, n, n)
        dist_pow = diff if code == 1 else diff * diff
        del diff

        self.n_evaluations_ = 0
        if self.theta is not None:
            theta = self.theta.copy()
        else:
            theta = self._optimise(code, dist_pow, f, ys, d)
        power = 1 if code == 1 else 2
        s = np.tensordot(theta ** (-power), dist_pow, axes=1)
        nugget = self.nugget
        fac = _factorise(code, s, f, ys, nugget)
        while fac is None and nugget < _MAX_NUGGET:
            nugget = max(10.0 * nugget, 1e-12)
            fac = _factorise(code, s, f, ys, nugget)
        if fac is None:
            raise ValueError(
                f"Kriging: correlation matrix not positive definite even with nugget {nugget:g} "
                f"(duplicate training points, or trend terms that the points cannot separate?)"
            )
        self.theta_ = theta
        self.nugget_used_ = nugget
        self.beta_ = fac.beta * y_std
        self.beta_[0] += y_mean  # row 0 of the exponents is the constant term
        self.alpha_ = fac.alpha * y_std
        self.sigma2_ = fac.sigma2 * y_std**2
        self.neg_log_likelihood_ = fac.objective + 0.5 * n * math.log(y_std**2)
        self._fac = fac
        self._y_std = y_std
        self._stack = None
        self.fit_s_ = time.perf_counter() - start
        return self

    def _optimise(self, code, dist_pow, f, ys, d) -> np.ndarray:
        """Multi-start L-BFGS-B in log(theta). Start 0 is the best isotropic theta (a bounded
        1-D search, no gradients); the other starts perturb it log-normally (sd 0.7, seeded).
        Starting near the isotropic optimum keeps L-BFGS-B away from the flat plateau at small
        theta (R ~ I), where independent random starts were seen to stall at once."""
        objective = _Objective(code, dist_pow, f, ys, self.nugget)
        log_lo, log_hi = math.log(self.theta_bounds[0]), math.log(self.theta_bounds[1])
        iso = scipy.optimize.minimize_scalar(
            lambda t: objective.value(np.full(d, t)),
            bounds=(log_lo, log_hi), method="bounded", options={"xatol": 0.05},
        )
        rng = np.random.default_rng(self.seed)
        starts = [np.full(d, iso.x)]
        starts += [iso.x + rng.normal(0.0, 0.7, d) for _ in range(self.n_starts - 1)]
        for x0 in starts:
            scipy.optimize.minimize(
                objective,
                np.clip(x0, log_lo, log_hi),
                jac=True,
                method="L-BFGS-B",
                bounds=[(log_lo, log_hi)] * d,
                options={"maxiter": self.maxiter},
            )
        self.n_evaluations_ = objective.evaluations
        if objective.best[1] is None:
            raise ValueError(
                "Kriging: no length scales in theta_bounds gave a positive definite correlation "
                "matrix; raise nugget or lower theta_bounds"
            )
        return objective.best[1]

    # --------------------------------------------------------------- prediction
    def _require_fitted(self):
        if not hasattr(self, "theta_"):
            raise ValueError("Kriging: the model is not fitted; call fit(X, y) first")

    def predict(self, X) -> np.ndarray:
        """Predictions (m,) in output units at X (m, d) in input units (numpy, chunked).
        Outside the input box: see ``extrapolation``."""
        self._require_fitted()
        X = _check_matrix("X", X, 2)
        d = self.lower_.shape[0]
        if X.shape[1] != d:
            raise ValueError(f"Kriging: X must have {d} columns, got {X.shape[1]}")
        u = self._scaled(X)
        if self.extrapolation == "kriging":
            return self._predict_unit(u)
        c = np.clip(u, 0.0, 1.0)
        excess = u - c  # signed distance past the face, per input (0 inside)
        out_rows = np.flatnonzero(np.any(excess != 0.0, axis=1))
        out = self._predict_unit(c)
        if out_rows.size:
            value, grad = self._predict_unit_gradient(c[out_rows])
            if self.continuation is not None:
                mode, limit = self._continuation_codes()
                grad = np.where(mode == 2.0, 0.0, grad)
                grad = np.where((mode == 3.0) & (limit < 0.0), np.minimum(grad, limit), grad)
                grad = np.where((mode == 3.0) & (limit > 0.0), np.maximum(grad, limit), grad)
            out[out_rows] = value + np.einsum("md,md->m", grad, excess[out_rows])
        return out

    def _continuation_codes(self) -> tuple[np.ndarray, np.ndarray]:
        """(mode (d,), slope limit (d,) in output units per unit-box unit) of ``continuation``:
        mode 0 linear, 2 constant, 3 at least as steep as the limit."""
        d = self.lower_.shape[0]
        mode, limit = np.zeros(d), np.zeros(d)
        for j, c in enumerate(self.continuation):
            if c == "constant":
                mode[j] = 2.0
            elif not isinstance(c, str):
                mode[j], limit[j] = 3.0, c * (self.upper_[j] - self.lower_[j])
        return mode, limit

    def _predict_unit_gradient(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The predictor (m,) and its gradient (m, d) with respect to u at points u (m, d) in
        unit-box coordinates (analytic; used for the linear continuation)."""
        u_train = self._scaled(self.X_)
        R, dR = _correlation_gradient(_CODE[self.correlation], u, u_train, self.theta_)
        c = 2.0 * u - 1.0
        value = _trend_matrix(c, self.exponents_) @ self.beta_ + R @ self.alpha_
        grad = np.column_stack([2.0 * (_trend_gradient(c, self.exponents_, j) @ self.beta_) + dR[j] @ self.alpha_
                                for j in range(u.shape[1])])
        return value, grad

    def _predict_unit(self, u: np.ndarray) -> np.ndarray:
        """The Kriging predictor (m,) at points u (m, d) in the unit box coordinates."""
        u_train = self._scaled(self.X_)
        code = _CODE[self.correlation]
        out = np.empty(u.shape[0])
        chunk = max(1, 2_000_000 // max(1, u_train.shape[0]))
        for start in range(0, u.shape[0], chunk):
            uc = u[start : start + chunk]
            r = _correlation(code, uc, u_train, self.theta_)
            out[start : start + chunk] = _trend_matrix(2.0 * uc - 1.0, self.exponents_) @ self.beta_ + r @ self.alpha_
        return out

    def predict_one(self, x) -> float:
        """Prediction (output units) at one point x (d,) in input units, by the compiled
        predictor (see KrigingStack)."""
        if self._stack is None:
            self._require_fitted()
            self._stack = KrigingStack([self])
        return float(self._stack.predict_one(x)[0])

    def loo_residuals(self) -> np.ndarray:
        """Closed-form leave-one-out residuals y_i - yhat_{-i}(x_i), (n,) in output units, at
        the fitted length scales and nugget (trend re-estimated without point i; Dubrule 1983):
        e_i = alpha_i / P_ii with P = R^-1 - R^-1 F (F^T R^-1 F)^-1 F^T R^-1."""
        self._require_fitted()
        fac = self._factorisation()
        with self._blas_limit():
            rinv_diag = np.diag(_cho_inverse(fac.chol))
            lq = scipy.linalg.solve_triangular(fac.chol, fac.q, lower=True, trans=1, check_finite=False)
        p_diag = rinv_diag - np.einsum("ij,ij->i", lq, lq)
        return fac.alpha * self._y_std / p_diag

    def _factorisation(self) -> _Factorisation:
        if getattr(self, "_fac", None) is None:
            # a model loaded by from_dict: refactorise at the stored parameters
            refit = Kriging(
                trend=self.trend, correlation=self.correlation, nugget=self.nugget_used_,
                theta=self.theta_, bounds=(self.lower_, self.upper_),
            ).fit(self.X_, self.y_)
            self._fac, self._y_std = refit._fac, refit._y_std
        return self._fac

    # ------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        """Plain numpy arrays and JSON-able scalars: everything needed to predict."""
        self._require_fitted()
        return {
            "format": _FORMAT,
            "format_version": _FORMAT_VERSION,
            "trend": self.trend,
            "correlation": self.correlation,
            "n_starts": self.n_starts,
            "seed": self.seed,
            "nugget": self.nugget,
            "nugget_used": float(self.nugget_used_),
            "theta_bounds": list(self.theta_bounds),
            "maxiter": self.maxiter,
            "extrapolation": self.extrapolation,
            "continuation": None if self.continuation is None else list(self.continuation),
            "neg_log_likelihood": float(self.neg_log_likelihood_),
            "sigma2": float(self.sigma2_),
            "theta": self.theta_.copy(),
            "lower": self.lower_.copy(),
            "upper": self.upper_.copy(),
            "X": self.X_.copy(),
            "y": self.y_.copy(),
            "exponents": self.exponents_.copy(),
            "beta": self.beta_.copy(),
            "alpha": self.alpha_.copy(),
        }

    @classmethod
    def from_dict(cls, data: dict) -> "Kriging":
        """Inverse of to_dict; ValueError naming the key for a missing or inconsistent field."""
        required = ("format", "format_version", "trend", "correlation", "nugget", "nugget_used",
                    "theta", "lower", "upper", "X", "y", "exponents", "beta", "alpha")
        missing = [k for k in required if k not in data]
        if missing:
            raise ValueError(f"Kriging.from_dict: missing key(s) {missing}")
        if data["format"] != _FORMAT:
            raise ValueError(f"Kriging.from_dict: format is {data['format']!r}, expected {_FORMAT!r}")
        if int(data["format_version"]) > _FORMAT_VERSION:
            raise ValueError(
                f"Kriging.from_dict: format_version {data['format_version']} is newer than this "
                f"kneesim reads ({_FORMAT_VERSION})"
            )
        model = cls(
            trend=int(data["trend"]), correlation=str(data["correlation"]),
            n_starts=int(data.get("n_starts", 4)), seed=int(data.get("seed", 0)),
            nugget=float(data["nugget"]), theta_bounds=tuple(data.get("theta_bounds", (1e-2, 1e1))),
            maxiter=int(data.get("maxiter", 100)),
            # files written before linear extrapolation existed keep the predictor they had
            extrapolation=str(data.get("extrapolation", "kriging")),
            continuation=data.get("continuation"),
        )
        X = np.asarray(data["X"], dtype=np.float64)
        n, d = X.shape if X.ndim == 2 else (None, None)
        p = n_trend_terms(d, model.trend) if d else None
        shapes = {"X": (n, d), "y": (n,), "theta": (d,), "lower": (d,), "upper": (d,),
                  "exponents": (p, d), "beta": (p,), "alpha": (n,)}
        for key, shape in shapes.items():
            if np.shape(data[key]) != shape or n is None:
                raise ValueError(f"Kriging.from_dict: {key!r} has shape {np.shape(data[key])}, expected {shape}")
        model.X_ = X
        model.y_ = np.asarray(data["y"], dtype=np.float64)
        model.theta_ = np.asarray(data["theta"], dtype=np.float64)
        model.lower_ = np.asarray(data["lower"], dtype=np.float64)
        model.upper_ = np.asarray(data["upper"], dtype=np.float64)
        model.exponents_ = np.asarray(data["exponents"], dtype=np.int64)
        model.beta_ = np.asarray(data["beta"], dtype=np.float64)
        model.alpha_ = np.asarray(data["alpha"], dtype=np.float64)
        model.nugget_used_ = float(data["nugget_used"])
        model.sigma2_ = float(data.get("sigma2", math.nan))
        model.neg_log_likelihood_ = float(data.get("neg_log_likelihood", math.nan))
        model._fac = None
        return model


# ----------------------------------------------------------------- compiled predictor
# Why exp is written by hand: the one-point predictor costs one exp per training point
# (n ~ 600 per output, ~3700 per surrogate load evaluation). numba calls libm's scalar exp,
# which LLVM cannot vectorise, and the llvmlite build here has no SVML (Intel's vector maths
# library) to substitute, so a loop of math.exp ran ~5-8 µs per output at n = 622, d = 6. The
# exp below is plain arithmetic on arrays (Cody-Waite range reduction, a degree-12 Taylor
# polynomial, 2^k assembled in the exponent bits), which LLVM vectorises (AVX2/AVX-512): ~1-2
# µs per output. Max relative error vs np.exp ~3e-16 over [-700, 0] (tested to <= 1e-14).
_LOG2E = 1.4426950408889634  # 1 / ln 2
# ln 2 split so that k * _LN2_HI is exact for |k| < 2^11 (fdlibm's constants)
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
# Adding 1.5 * 2^52 rounds a double |v| < 2^51 to the nearest integer k, which then sits in
# the low mantissa bits: bits(v + M) - bits(M) = k.
_ROUND_MAGIC = 6755399441055744.0
_ROUND_MAGIC_BITS = 0x4338000000000000  # bits of _ROUND_MAGIC, as int64
_EXP_MAX_ARG = 700.0  # clamp of exp(-x): exp(-700) ~ 1e-304 is normal, 2^k representable
# 1/j! for j = 12 .. 0 (Horner order); the remainder r^13/13! < 2e-16 for |r| <= ln2/2.
_EXP_TAYLOR = tuple(1.0 / math.factorial(j) for j in range(12, -1, -1))
_C12, _C11, _C10, _C9, _C8, _C7, _C6, _C5, _C4, _C3, _C2, _C1, _C0 = _EXP_TAYLOR

# Fast-math flags: reassoc/contract let LLVM vectorise the reductions and fuse multiply-adds.
# _expneg must NOT get reassoc: it would fold (v + M) - M into v and break the rounding. Flags
# are per instruction in LLVM, so _expneg keeps its own when inlined into a reassoc loop.
_FASTMATH = {"reassoc", "contract", "arcp", "nsz"}
_FASTMATH_EXP = {"contract", "nsz"}


@intrinsic
def _float_bits(typingctx, value):
    """The int64 with the same 64 bits as the float64 ``value`` (LLVM bitcast: vectorisable,
    unlike a round trip through a one-element array view)."""
    if value != types.float64:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))

    return types.int64(types.float64), codegen


@intrinsic
def _bits_float(typingctx, bits):
    """The float64 with the same 64 bits as the int64 ``bits``."""
    if bits != types.int64:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return types.float64(types.int64), codegen


@njit(cache=True, fastmath=_FASTMATH_EXP)
def _expneg(x):
    """exp(-x) for float64 x, branch-free so that loops calling it vectorise: with
    a = -min(x, 700) = k ln2 + r, |r| <= ln2/2, exp(a) = 2^k e^r; 2^k is built in the exponent
    bits. x > 700 gives exp(-700) (~1e-304, where the clamp keeps 2^k normal); NaN gives NaN."""
    a = -min(x, _EXP_MAX_ARG)
    t = a * _LOG2E + _ROUND_MAGIC
    kf = t - _ROUND_MAGIC  # k = round(a / ln2), exactly
    r = (a - kf * _LN2_HI) - kf * _LN2_LO
    p = _C12
    p = p * r + _C11
    p = p * r + _C10
    p = p * r + _C9
    p = p * r + _C8
    p = p * r + _C7
    p = p * r + _C6
    p = p * r + _C5
    p = p * r + _C4
    p = p * r + _C3
    p = p * r + _C2
    p = p * r + _C1
    p = p * r + _C0
    # bits(t) - bits(M) = k; 2^k has the biased exponent k + 1023 and a zero mantissa
    return p * _bits_float((_float_bits(t) - (_ROUND_MAGIC_BITS - 1023)) << 52)


@njit(cache=True, fastmath=_FASTMATH)
def fast_expneg(arg, out):
    """out[i] = exp(-arg[i]) for arg (n,) float64 (see _expneg: args > 700 give exp(-700)).
    The predictors call the scalar form inline; this array form is what the tests check."""
    for i in range(arg.shape[0]):
        out[i] = _expneg(arg[i])


# One model packed in one float64 record (everything as floats, so that a whole surrogate
# fits in one flat array that a compiled ODE right-hand side can take as a raw pointer):
#   [0] correlation code  [1] d  [2] n  [3] p (trend terms)  [4] record length
#   [5] extrapolation (1: linear, 0: raw Kriging predictor)  [6] 1 if a continuation block
#   (d modes, then d slope limits: Kriging._continuation_codes) ends the record  [7] 0
#   then, from _REC_HEADER: lower (d), inv_range (d), w (d), beta (p), parent (p), var (p),
#   ut (d, n) row-major, alpha (n).
# w and ut carry the length scales and the correlation's constant: ut[j, i] = w_j u_ij with
# w_j = c / theta_j, c = sqrt(1/2) (gaussian), 1 (exponential), sqrt(5) (matern52), so that the
# correlation argument is sum_j (w_j u_j - ut[j, i])^2 (|.| for exponential) with no further
# scaling. Trend basis: b_0 = 1, b_t = b_parent[t] * c_var[t] (monomials by increasing degree,
# c = 2u - 1): p multiplies instead of p*d.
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


def pack_kriging(model: "Kriging") -> np.ndarray:
    """One fitted model as a flat float64 record (layout above); evaluated by
    :func:`predict_record`. Needs ``record_scratch_size(record)`` floats of scratch."""
    model._require_fitted()
    code = _CODE[model.correlation]
    n, d = model.X_.shape
    p = model.beta_.shape[0]
    if model.exponents_[0].any():
        raise ValueError("pack_kriging: row 0 of the trend exponents must be the constant term")
    w = _CORR_SCALE[code] / model.theta_
    ut = (model._scaled(model.X_) * w).T
    parent, var = _trend_recursion(model.exponents_)
    body = [model.lower_, 1.0 / (model.upper_ - model.lower_), w, model.beta_, parent, var, ut.ravel(), model.alpha_]
    length = _REC_HEADER + sum(b.size for b in body)
    linear = 1.0 if model.extrapolation == "linear" else 0.0
    if model.continuation is not None:
        body += list(model._continuation_codes())
        length += 2 * d
    header = np.array([code, d, n, p, length, linear, float(model.continuation is not None), 0], dtype=np.float64)
    return np.concatenate([header] + [np.asarray(b, dtype=np.float64).ravel() for b in body])


def record_scratch_size(record: np.ndarray) -> int:
    """Floats of scratch that :func:`predict_record` needs for ``record``: n + 2 p + 4 d."""
    return int(record[2] + 2 * record[3] + 4 * record[1])


@njit(cache=True, fastmath=_FASTMATH)
def _distance_term(code, h):
    """One input's share of the correlation argument: |h| (exponential) or h^2."""
    return abs(h) if code == 1 else h * h


@njit(cache=True, fastmath=_FASTMATH)
def _correlation_value(code, s):
    """R from the argument s = sum_j _distance_term(w_j u_j - ut[j, i]) (record layout: the
    constants are in w, so gaussian/exponential are exp(-s) and matern52 has q = sqrt(5) r)."""
    if code == 2:
        q = math.sqrt(s)
        return (1.0 + q + s * (1.0 / 3.0)) * _expneg(q)
    return _expneg(s)


@njit(cache=True, fastmath=_FASTMATH)
def _argument6(code, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i):
    """Correlation argument of point i for d = 6: sum_j _distance_term(u_j - r_j[i])."""
    return (_distance_term(code, u0 - r0[i]) + _distance_term(code, u1 - r1[i])
            + _distance_term(code, u2 - r2[i]) + _distance_term(code, u3 - r3[i])
            + _distance_term(code, u4 - r4[i]) + _distance_term(code, u5 - r5[i]))


@njit(cache=True, fastmath=_FASTMATH)
def predict_record(x, rec, scratch):
    """Prediction (output units) of one packed model (``pack_kriging``) at x (d,) in input units.

    rec: the model's record (a slice of a larger array is fine); scratch: >=
    ``record_scratch_size(rec)`` float64, overwritten. Allocates nothing, so it can run inside a
    numba cfunc on raw-pointer arrays. Outside the input box a record with linear extrapolation
    (``rec[5]``) is continued linearly from the nearest box point along the analytic gradient
    there, as ``Kriging.predict`` (one evaluation with its gradient instead of a plain one)."""
    d = int(rec[1])
    n = int(rec[2])
    p = int(rec[3])
    o = _REC_HEADER
    lower, inv_range = rec[o : o + d], rec[o + d : o + 2 * d]
    u = scratch[n + p + d : n + p + 2 * d]
    outside = False
    for j in range(d):
        u[j] = (x[j] - lower[j]) * inv_range[j]
        outside = outside or not (0.0 <= u[j] <= 1.0)
    if not outside or rec[5] == 0.0:
        return _predict_scaled(u, rec, scratch)
    v = scratch[n + p + 2 * d : n + p + 3 * d]
    for j in range(d):
        v[j] = min(max(u[j], 0.0), 1.0)
    grad = scratch[n + p + 3 * d : n + p + 4 * d]
    value = _predict_scaled_gradient(v, u, rec, scratch, grad)
    cont = int(rec[4]) - 2 * d  # the continuation block, if any, ends the record
    for j in range(d):
        if u[j] != v[j]:
            slope = grad[j]
            if rec[6] != 0.0:
                mode, limit = rec[cont + j], rec[cont + d + j]
                if mode == 2.0:
                    slope = 0.0
                elif mode == 3.0:
                    slope = min(slope, limit) if limit < 0.0 else max(slope, limit)
            value += slope * (u[j] - v[j])
    return value


@njit(cache=True, fastmath=_FASTMATH)
def _sign(a):
    return 1.0 if a > 0.0 else (-1.0 if a < 0.0 else 0.0)


@njit(cache=True, fastmath=_FASTMATH)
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


@njit(cache=True)
def _predict_scaled_gradient(u, query, rec, scratch, grad):
    """The predictor of ``rec`` at u (d,) in unit-box coordinates, and its gradient with respect
    to u written to grad (d,) (analytic, as ``Kriging._predict_unit_gradient``), for the
    linear continuation outside the box: d = 6 in one fused pass (_correlation_gradient6),
    other d in a plain loop. The trend's share of grad[j] is formed only where query[j] !=
    u[j] (the inputs past the box; elsewhere grad[j] is not needed and left partial). Uses
    scratch[n:n + p + d] and scratch[n + p + 4d : n + 2p + 4d]."""
    code = int(rec[0])
    d = int(rec[1])
    n = int(rec[2])
    p = int(rec[3])
    o = _REC_HEADER
    w = rec[o + 2 * d : o + 3 * d]
    o += 3 * d
    beta, parent, var = rec[o : o + p], rec[o + p : o + 2 * p], rec[o + 2 * p : o + 3 * p]
    o += 3 * p
    ut = rec[o : o + d * n]
    alpha = rec[o + d * n : o + d * n + n]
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


@njit(cache=True)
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
def _predict_scaled(u, rec, scratch):
    """The Kriging predictor of record ``rec`` at u (d,) in unit-box coordinates (u is read,
    not written; scratch[:n + p + d] is overwritten).

    For d = 6 (every kneesim surrogate) one fused pass over the points forms the distance, the
    exp and the weighted sum, with no s array written and re-read (1.02 vs 1.19 us per output,
    6.4 vs 7.5 us per surrogate_loads_packed, n = 622, benchmarks/bench_kriging.py); other d
    accumulate s one input at a time over contiguous rows of ut, then one pass of exp. Both
    forms vectorise and share _distance_term / _correlation_value / _expneg."""
    code = int(rec[0])
    d = int(rec[1])
    n = int(rec[2])
    p = int(rec[3])
    # Sub-arrays as slices, indexed from 0 by range() counters: with rec[offset + i] numba's
    # negative-index wraparound check stays in the loop and blocks vectorisation (5x slower).
    o = _REC_HEADER
    w = rec[o + 2 * d : o + 3 * d]  # after lower (d), inv_range (d): used by predict_record
    o += 3 * d
    beta, parent, var = rec[o : o + p], rec[o + p : o + 2 * p], rec[o + 2 * p : o + 3 * p]
    o += 3 * p
    ut = rec[o : o + d * n]
    alpha = rec[o + d * n : o + d * n + n]
    s = scratch[:n]  # correlation argument (general d only)
    basis = scratch[n : n + p]
    c = scratch[n + p : n + p + d]  # first the scaled point u, then the centred 2u - 1
    for j in range(d):
        c[j] = u[j]
    acc = 0.0
    # One loop per correlation code (the branch outside the loops: LLVM did not unswitch it, and
    # with it inside, nothing vectorised: 5.2 vs 1.2 us per output); within each branch code is
    # known, so the helpers fold to one formula.
    if d == 6:
        u0, u1, u2, u3, u4, u5 = c[0] * w[0], c[1] * w[1], c[2] * w[2], c[3] * w[3], c[4] * w[4], c[5] * w[5]
        r0, r1, r2 = ut[0:n], ut[n : 2 * n], ut[2 * n : 3 * n]
        r3, r4, r5 = ut[3 * n : 4 * n], ut[4 * n : 5 * n], ut[5 * n : 6 * n]
        if code == 0:
            for i in range(n):
                acc += alpha[i] * _correlation_value(0, _argument6(0, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i))
        elif code == 1:
            for i in range(n):
                acc += alpha[i] * _correlation_value(1, _argument6(1, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i))
        else:
            for i in range(n):
                acc += alpha[i] * _correlation_value(2, _argument6(2, u0, u1, u2, u3, u4, u5, r0, r1, r2, r3, r4, r5, i))
    else:
        for i in range(n):
            s[i] = 0.0
        for j in range(d):
            uw = c[j] * w[j]
            row = ut[j * n : (j + 1) * n]
            if code == 1:
                for i in range(n):
                    s[i] += _distance_term(1, uw - row[i])
            else:
                for i in range(n):
                    s[i] += _distance_term(0, uw - row[i])
        if code == 2:
            for i in range(n):
                acc += alpha[i] * _correlation_value(2, s[i])
        else:
            for i in range(n):
                acc += alpha[i] * _correlation_value(0, s[i])
    for j in range(d):
        c[j] = 2.0 * c[j] - 1.0
    return acc + _trend_value(c, beta, parent, var, basis)


@njit(cache=True, fastmath=_FASTMATH)
def _trend_value(c, beta, parent, var, basis):
    """sum_m beta_m b_m(c) at centred coordinates c, the monomials by the record's recursion
    (b_0 = 1, b_m = b_parent[m] c_var[m]), written to basis (p,) on the way."""
    basis[0] = 1.0
    acc = beta[0]
    for m in range(1, beta.shape[0]):
        basis[m] = basis[int(parent[m])] * c[int(var[m])]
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


# -------------------------------------------------------------------- model selection
def select_by_cv(X, y, trends=(0, 1, 2, 3), correlations=CORRELATIONS, **kw):
    """Fit every (trend, correlation) pair and pick the lowest closed-form LOO RMSE.

    ``kw`` goes to ``Kriging`` (n_starts, seed, nugget, theta_bounds, bounds, maxiter).
    Returns (best fitted Kriging, table): table is a list of dicts, one per pair, with keys
    trend, correlation, loo_rmse, loo_max_abs (output units), neg_log_likelihood, theta (list),
    nugget_used, fit_s, and ``skipped`` (reason) for pairs that could not be fitted (too few
    points for the trend).
    """
    X = _check_matrix("X", X, 2)
    y = _check_matrix("y", y, 1)
    table, best, best_rmse = [], None, math.inf
    for correlation in correlations:
        for trend in trends:
            row = {"trend": int(trend), "correlation": correlation}
            p = n_trend_terms(X.shape[1], trend)
            if X.shape[0] <= p:
                row["skipped"] = f"n = {X.shape[0]} <= {p} trend terms"
                table.append(row)
                continue
            model = Kriging(trend=trend, correlation=correlation, **kw).fit(X, y)
            loo = model.loo_residuals()
            rmse = float(np.sqrt(np.mean(loo**2)))
            row.update(
                loo_rmse=rmse,
                loo_max_abs=float(np.max(np.abs(loo))),
                neg_log_likelihood=float(model.neg_log_likelihood_),
                theta=model.theta_.tolist(),
                nugget_used=float(model.nugget_used_),
                fit_s=float(model.fit_s_),
            )
            table.append(row)
            if rmse < best_rmse:
                best, best_rmse = model, rmse
    if best is None:
        raise ValueError(f"select_by_cv: no (trend, correlation) pair could be fitted with n = {X.shape[0]}")
    return best, table
