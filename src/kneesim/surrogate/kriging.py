"""Universal Kriging: polynomial trend + stationary anisotropic correlation, fitted by maximum
profile likelihood, with closed-form leave-one-out residuals and model selection by them
(:func:`select_by_cv`). The compiled one-point predictor of fitted models is in
:mod:`kneesim.surrogate.kriging_packed` (packed records; its exp in
:mod:`kneesim.surrogate.fast_exp`); ``Kriging.predict`` here is the numpy one, its independent
reference in the tests.

Why by hand: the study needs a polynomial trend up to cubic order (84 terms in 6-D),
anisotropic Gaussian/exponential/Matérn-5/2 correlation, generalised-least-squares trend and
maximum-likelihood length scales, fitted for 8 outputs in well under two minutes, and then
evaluated ~10^5 times per dynamic simulation at a few µs per output. SMT's KRG has at most a
quadratic trend; scikit-learn's GaussianProcessRegressor has no polynomial trend at all;
OpenTURNS has everything but fits and predicts far more slowly (docs/kriging.md). The maths is in
docs/kriging.md; OpenTURNS is the reference in the tests.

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
  y_i - yhat(x_i) = nugget_used * alpha_i (its size, and why not a larger default:
  docs/kriging.md).
- Noise: with ``noise_bounds=(lo, hi)`` the nugget is instead a noise variance (relative to the
  process variance) estimated by maximum likelihood together with the length scales, within
  those bounds: the model then regresses rather than interpolates, for outputs whose training
  values carry noise of their own (EF loads on a faceted mesh: near-duplicate points with
  values a few N apart otherwise force a wiggling interpolant; docs/kriging.md, "Noise").
  ``predict`` and ``predict_sd`` are those of the latent (noise-free) function.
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

try:  # limits OpenBLAS threads during fitting (see Kriging's blas_threads)
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover - optional: fitting still works, only slower here
    threadpool_limits = None

__all__ = [
    "CORRELATIONS",
    "Kriging",
    "compress_shared",
    "fit_shared",
    "n_trend_terms",
    "select_by_cv",
    "trend_exponents",
]

CORRELATIONS = ("gaussian", "exponential", "matern52")
EXTRAPOLATIONS = ("linear", "kriging")
_CODE = {"gaussian": 0, "exponential": 1, "matern52": 2}
_SQRT5 = math.sqrt(5.0)
_FORMAT = "kneesim.kriging"
_FORMAT_VERSION = 3  # 2: "support" (None, or how a compressed model was made: compress_shared);
# 3: "noise_bounds" (None: the nugget was fixed, as in every older file)
_MAX_NUGGET = 1e-6
# Continuation modes per input past the box (Kriging._continuation_codes; packed records carry
# them): the gradient as it is, slope 0 (the value at the face), at least as steep as a limit.
CONTINUATION_LINEAR, CONTINUATION_CONSTANT, CONTINUATION_AT_LEAST = 0.0, 2.0, 3.0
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
    alpha: np.ndarray  # (n,) R^-1 (y - F beta) (standardised output); (n, K) for K outputs
    sigma2: float  # ML process variance (standardised output); (K,) for K outputs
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
    alpha = scipy.linalg.solve_triangular(chol, r_t, lower=True, trans=1, check_finite=False)
    log_det_half = float(np.sum(np.log(np.diag(chol))))
    if ys.ndim == 2:  # K outputs sharing R: the sum of their objectives (Kriging.shared_theta)
        sigma2 = np.maximum(np.einsum("ik,ik->k", r_t, r_t) / n, np.finfo(float).tiny)
        objective = 0.5 * n * float(np.sum(np.log(sigma2))) + ys.shape[1] * log_det_half
        return _Factorisation(chol, q, g, beta, alpha, sigma2, objective, corr)
    sigma2 = max(float(r_t @ r_t) / n, np.finfo(float).tiny)
    objective = 0.5 * n * math.log(sigma2) + log_det_half
    return _Factorisation(chol, q, g, beta, alpha, sigma2, objective, corr)


def _cho_inverse(chol: np.ndarray) -> np.ndarray:
    """(L L^T)^-1 (n, n) from the lower Cholesky factor, by LAPACK potri (n^3/3 flops)."""
    inv, info = scipy.linalg.lapack.dpotri(chol, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"dpotri failed with info={info}")
    inv = np.tril(inv)
    return inv + np.tril(inv, -1).T


class _Objective:
    """Negative profile log-likelihood and its analytic gradient in log(theta), and with
    ``noise`` in log(nugget) as a last parameter.

    J = n/2 log(sigma2) + 1/2 log det R, and with alpha = R^-1 (y - F beta),
    dJ/dlog(theta_k) = 1/2 sum_ij (R^-1 - alpha alpha^T / sigma2)_ij dR_ij/dlog(theta_k)
    (the GLS beta is stationary, so it does not contribute: envelope theorem); R's diagonal
    carries the nugget nu, so dJ/dlog(nu) = nu/2 tr(R^-1 - alpha alpha^T / sigma2).
    """

    def __init__(self, code, dist_pow, f, ys, nugget, noise: bool = False):
        self.code, self.dist_pow, self.f, self.ys, self.nugget = code, dist_pow, f, ys, nugget
        self.noise = noise
        self.d = dist_pow.shape[0]
        self.flat = dist_pow.reshape(self.d, -1)
        self.power = 1 if code == 1 else 2
        self.best = (math.inf, None)
        self.evaluations = 0

    def value(self, log_params) -> float:
        """J alone (no gradient: skips the n^3 inverse)."""
        return self._factor(np.exp(log_params))[0]

    def _factor(self, params):
        theta = params[: self.d]
        nugget = params[self.d] if self.noise else self.nugget
        scale = theta ** (-self.power)  # (d,)
        s = np.tensordot(scale, self.dist_pow, axes=1)
        fac = _factorise(self.code, s, self.f, self.ys, nugget)
        self.evaluations += 1
        if fac is None:
            return _PENALTY, None, s, scale
        if fac.objective < self.best[0]:
            self.best = (fac.objective, params.copy())
        return fac.objective, fac, s, scale

    def __call__(self, log_params):
        """(J, dJ/dlog(params) (d,) or (d + 1,) with noise)."""
        params = np.exp(log_params)
        _, fac, s, scale = self._factor(params)
        if fac is None:
            # push toward shorter length scales (and a larger nugget), where R is better conditioned
            grad = np.full(log_params.shape[0], float(self.ys.shape[0]))
            if self.noise:
                grad[self.d] = -grad[self.d]
            return _PENALTY, grad
        w = _cho_inverse(fac.chol)
        if self.ys.ndim == 2:  # sum over the K outputs: K R^-1 - sum_k alpha_k alpha_k^T / sigma2_k
            w *= self.ys.shape[1]
            w -= (fac.alpha / fac.sigma2) @ fac.alpha.T
        else:
            w -= np.outer(fac.alpha, fac.alpha) / fac.sigma2
        noise_grad = 0.5 * params[self.d] * float(np.trace(w)) if self.noise else None
        if self.code == 2:
            r = np.sqrt(s)
            dfac = (5.0 / 3.0) * (1.0 + _SQRT5 * r) * np.exp(-_SQRT5 * r)
        else:
            dfac = fac.corr
        w *= dfac
        grad = 0.5 * (self.flat @ w.ravel()) * scale
        if self.noise:
            grad = np.append(grad, noise_grad)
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
    noise_bounds : None (default: the nugget above, only for conditioning), or (min, max) of a
        noise variance relative to the process variance, estimated by maximum likelihood with
        the length scales (module docstring, "Noise"); with ``theta`` given, ``nugget`` is then
        that estimate, used as it is.
    theta_bounds : (min, max) length scale in unit-box units for the optimisation.
    theta : (d,) fixed length scales: no optimisation (used for comparisons and LOO checks).
    theta_start : (d,) length scales (unit-box units) where the optimisation's start 0 sits,
        instead of the best isotropic theta (whose 1-D search is then skipped); with
        ``noise_bounds``, ``nugget`` is the start's noise level. For a refit on more data of
        the same function, a previous fit's optimum (warm start: it is near the new one, and
        a few L-BFGS-B iterations reach it). None: the isotropic search.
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
        Multi-threaded OpenBLAS was much slower than one thread on small machines for these
        matrix sizes (docs/kriging.md), and parallel static analyses want the cores.

    Attributes after ``fit``: ``theta_`` (d,), ``beta_`` (p,), ``alpha_`` (n,), ``sigma2_``
    (output units²), ``nugget_used_``, ``neg_log_likelihood_``, ``lower_``, ``upper_``, ``X_``,
    ``y_``, ``exponents_`` (p, d), ``fit_s_``, ``n_evaluations_``, ``support_`` (None; for a
    model made by :func:`compress_shared`, how: its ``X_`` are then the kept points only, and
    the Kriging variance and leave-one-out formulas do not apply to it).
    """

    def __init__(
        self,
        trend: int = 3,
        correlation: str = "gaussian",
        n_starts: int = 4,
        seed: int = 0,
        nugget: float = 1e-12,
        noise_bounds=None,
        theta_bounds: tuple[float, float] = (1e-2, 1e1),
        theta=None,
        bounds=None,
        maxiter: int = 100,
        theta_start=None,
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
        if noise_bounds is not None:
            noise_bounds = tuple(float(v) for v in noise_bounds)
            if len(noise_bounds) != 2 or not (0.0 < noise_bounds[0] < noise_bounds[1] < 1.0):
                raise ValueError(f"Kriging: noise_bounds must be (min, max) with 0 < min < max < 1, got {noise_bounds!r}")
        max_nugget = _MAX_NUGGET if noise_bounds is None else noise_bounds[1]
        if not (0.0 <= nugget <= max_nugget):
            raise ValueError(f"Kriging: nugget must be in [0, {max_nugget}], got {nugget!r}")
        lo, hi = (float(v) for v in theta_bounds)
        if not (0.0 < lo < hi < math.inf):
            raise ValueError(f"Kriging: theta_bounds must satisfy 0 < min < max, got {theta_bounds!r}")
        self.trend = int(trend)
        self.correlation = correlation
        self.n_starts = int(n_starts)
        self.seed = int(seed)
        self.nugget = float(nugget)
        self.noise_bounds = noise_bounds
        self.theta_bounds = (lo, hi)
        self.theta = None if theta is None else np.asarray(theta, dtype=np.float64)
        self.theta_start = None if theta_start is None else np.asarray(theta_start, dtype=np.float64)
        if self.theta_start is not None and (self.theta_start.ndim != 1 or np.any(~(self.theta_start > 0))):
            raise ValueError(f"Kriging: theta_start must be positive length scales (d,), got {theta_start!r}")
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
        X, y, lower, upper = self._checked(X, _check_matrix("y", y, 1))
        with self._blas_limit():
            return self._fit(X, y, lower, upper)

    def shared_theta(self, X, Y) -> np.ndarray:
        """Length scales (d,) shared by K outputs Y (n, K) of the same inputs X (n, d): those
        that minimise the sum of the K negative profile log-likelihoods, each output with its
        own GLS trend (this model's order) and process variance but one correlation matrix
        (the likelihood of K independent processes with a common correlation; as each
        output's term is n/2 log sigma_k^2 + 1/2 log det R, the sum does not depend on the
        outputs' units). With ``theta`` given, that. Used by :func:`fit_shared`."""
        X, Y, lower, upper = self._checked(X, _check_matrix("Y", Y, 2))
        self.shared_nugget_ = self.nugget
        if self.theta is not None:
            return self.theta.copy()
        self.lower_, self.upper_ = lower, upper
        code = _CODE[self.correlation]
        u = self._scaled(X)
        f = _trend_matrix(2.0 * u - 1.0, trend_exponents(X.shape[1], self.trend))
        std = Y.std(axis=0)
        ys = (Y - Y.mean(axis=0)) / np.where(std > 0, std, 1.0)
        diff = np.abs(u.T[:, :, None] - u.T[:, None, :])
        dist_pow = diff if code == 1 else diff * diff
        del diff
        with self._blas_limit():
            theta, self.shared_nugget_ = self._optimise(code, dist_pow, f, ys, X.shape[1])
        return theta

    def _checked(self, X, y):
        """(X, y, lower, upper) after the checks of ``fit`` (y: (n,) or (n, K))."""
        X = _check_matrix("X", X, 2)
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
        return X, y, lower, upper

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
        nugget = self.nugget
        if self.theta is not None:
            theta = self.theta.copy()
        else:
            theta, nugget = self._optimise(code, dist_pow, f, ys, d)
        power = 1 if code == 1 else 2
        s = np.tensordot(theta ** (-power), dist_pow, axes=1)
        fac = _factorise(code, s, f, ys, nugget)
        cap = _MAX_NUGGET if self.noise_bounds is None else self.noise_bounds[1]
        while fac is None and nugget < cap:
            # capped, so that the stored nugget_used is a valid nugget when the model is refactorised
            nugget = min(max(10.0 * nugget, 1e-12), cap)
            fac = _factorise(code, s, f, ys, nugget)
        if fac is None:
            raise ValueError(
                f"Kriging: correlation matrix not positive definite even with nugget {nugget:g} "
                f"(duplicate training points, or trend terms that the points cannot separate?)"
            )
        self.theta_ = theta
        self.support_ = None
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

    def _optimise(self, code, dist_pow, f, ys, d) -> tuple[np.ndarray, float]:
        """(theta (d,), nugget) by multi-start L-BFGS-B in log(theta) (and log(nugget) with
        ``noise_bounds``). Start 0 is ``theta_start`` if given, else the best isotropic theta (a bounded 1-D search, no
        gradients; with noise, the best of three nugget levels); the other starts perturb it
        log-normally (sd 0.7, seeded). Starting near the isotropic optimum keeps L-BFGS-B away
        from the flat plateau at small theta (R ~ I), where independent random starts were seen
        to stall at once."""
        noise = self.noise_bounds is not None
        log_lo, log_hi = math.log(self.theta_bounds[0]), math.log(self.theta_bounds[1])
        bounds = [(log_lo, log_hi)] * d
        if noise:
            bounds.append(tuple(math.log(v) for v in self.noise_bounds))
            # the isotropic search at a quarter, half and three quarters of the nugget's log
            # range: from a small nugget alone, short length scales that fit the noise are a
            # local optimum L-BFGS-B does not leave
            levels = [bounds[-1][0] + q * (bounds[-1][1] - bounds[-1][0]) for q in (0.25, 0.5, 0.75)]
        else:
            levels = [None]
        objective = _Objective(code, dist_pow, f, ys, self.nugget, noise)
        if self.theta_start is not None:
            if self.theta_start.shape != (d,):
                raise ValueError(f"Kriging: theta_start must have {d} entries, got {self.theta_start.shape}")
            tail = [math.log(min(max(self.nugget, self.noise_bounds[0]), self.noise_bounds[1]))] if noise else []
            first = np.concatenate([np.log(self.theta_start), tail])
        else:
            best_iso = None
            for level in levels:
                tail = [] if level is None else [level]
                iso = scipy.optimize.minimize_scalar(
                    lambda t: objective.value(np.array([t] * d + tail)),
                    bounds=(log_lo, log_hi), method="bounded", options={"xatol": 0.05},
                )
                if best_iso is None or iso.fun < best_iso[0]:
                    best_iso = (iso.fun, np.array([iso.x] * d + tail))
            first = best_iso[1]
        rng = np.random.default_rng(self.seed)
        starts = [first] + [first + rng.normal(0.0, 0.7, len(first)) for _ in range(self.n_starts - 1)]
        lo, hi = np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds])
        for x0 in starts:
            scipy.optimize.minimize(
                objective,
                np.clip(x0, lo, hi),
                jac=True,
                method="L-BFGS-B",
                bounds=bounds,
                options={"maxiter": self.maxiter},
            )
        self.n_evaluations_ = objective.evaluations
        if objective.best[1] is None:
            raise ValueError(
                "Kriging: no length scales in theta_bounds gave a positive definite correlation "
                "matrix; raise nugget or lower theta_bounds"
            )
        best = objective.best[1]
        if noise:  # exp(log(bound)) can land an ulp outside the bound
            return best[:d].copy(), float(np.clip(best[d], *self.noise_bounds))
        return best.copy(), self.nugget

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
                grad = np.where(mode == CONTINUATION_CONSTANT, 0.0, grad)
                steep = mode == CONTINUATION_AT_LEAST
                grad = np.where(steep & (limit < 0.0), np.minimum(grad, limit), grad)
                grad = np.where(steep & (limit > 0.0), np.maximum(grad, limit), grad)
            out[out_rows] = value + np.einsum("md,md->m", grad, excess[out_rows])
        return out

    def _continuation_codes(self) -> tuple[np.ndarray, np.ndarray]:
        """(mode (d,), slope limit (d,) in output units per unit-box unit) of ``continuation``:
        CONTINUATION_LINEAR, CONTINUATION_CONSTANT, CONTINUATION_AT_LEAST (the limit)."""
        d = self.lower_.shape[0]
        mode, limit = np.full(d, CONTINUATION_LINEAR), np.zeros(d)
        for j, c in enumerate(self.continuation):
            if c == "constant":
                mode[j] = CONTINUATION_CONSTANT
            elif not isinstance(c, str):
                mode[j], limit[j] = CONTINUATION_AT_LEAST, c * (self.upper_[j] - self.lower_[j])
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

    def predict_sd(self, X) -> np.ndarray:
        """Kriging standard deviation (m,) in output units at X (m, d) in input units: the
        square root of the universal-Kriging mean squared error at the fitted parameters,
        sigma2 [1 - r' R^-1 r + v' (F' R^-1 F)^-1 v], v = F' R^-1 r - f(x) (docs/kriging.md).
        0 at a training point (up to the nugget); grows towards the process sd (and past it
        through the trend term) away from the data, also outside the input box, where
        ``predict`` continues linearly: it then says how far the query is from what the model
        saw, not the error of that continuation."""
        self._require_fitted()
        X = _check_matrix("X", X, 2)
        fac = self._factorisation()
        u = self._scaled(X)
        u_train = self._scaled(self.X_)
        code = _CODE[self.correlation]
        sigma2 = fac.sigma2 * self._y_std**2
        out = np.empty(u.shape[0])
        chunk = max(1, 2_000_000 // max(1, u_train.shape[0]))
        with self._blas_limit():
            for start in range(0, u.shape[0], chunk):
                uc = u[start : start + chunk]
                r = _correlation(code, uc, u_train, self.theta_)  # (m, n)
                r_t = scipy.linalg.solve_triangular(fac.chol, r.T, lower=True, check_finite=False)  # L^-1 r
                f = _trend_matrix(2.0 * uc - 1.0, self.exponents_)  # (m, p)
                # F' R^-1 r = G' Q' r_t and F' R^-1 F = G' G, so v' (G'G)^-1 v = |Q' r_t - G^-T f|^2
                w = fac.q.T @ r_t - scipy.linalg.solve_triangular(fac.g, f.T, trans=1, check_finite=False)
                mse = 1.0 - np.einsum("nm,nm->m", r_t, r_t) + np.einsum("pm,pm->m", w, w)
                out[start : start + chunk] = np.sqrt(np.maximum(mse, 0.0) * sigma2)
        return out

    def predict_one(self, x) -> float:
        """Prediction (output units) at one point x (d,) in input units, by the compiled
        predictor (see KrigingStack)."""
        if self._stack is None:
            from kneesim.surrogate.kriging_packed import KrigingStack

            self._require_fitted()
            self._stack = KrigingStack([self])
        return float(self._stack.predict_one(x)[0])

    def loo_residuals(self) -> np.ndarray:
        """Closed-form leave-one-out residuals y_i - yhat_{-i}(x_i), (n,) in output units, at
        the fitted length scales and nugget (trend re-estimated without point i; Dubrule 1983):
        e_i = alpha_i / P_ii with P = R^-1 - R^-1 F (F^T R^-1 F)^-1 F^T R^-1."""
        fac, p_diag = self._loo_p_diag()
        return fac.alpha * self._y_std / p_diag

    def _loo_p_diag(self):
        """(factorisation, P_ii (n,)) of the closed-form leave-one-out formulas."""
        self._require_fitted()
        fac = self._factorisation()
        with self._blas_limit():
            rinv_diag = np.diag(_cho_inverse(fac.chol))
            lq = scipy.linalg.solve_triangular(fac.chol, fac.q, lower=True, trans=1, check_finite=False)
        return fac, rinv_diag - np.einsum("ij,ij->i", lq, lq)

    def loo_sd_scale(self) -> float:
        """RMS of the leave-one-out residuals in units of their own Kriging sd (closed form:
        residual e_i = alpha_i / P_ii, variance sigma2 / P_ii; Dubrule 1983), (-): 1 for a
        calibrated sd, > 1 where ``predict_sd`` is over-confident at the training points (the
        surrogate calibrates on EF checks instead: docs/surrogate.md, "The error estimate")."""
        fac, p_diag = self._loo_p_diag()
        z = fac.alpha / np.sqrt(np.maximum(p_diag, np.finfo(float).tiny) * fac.sigma2)
        return float(np.sqrt(np.mean(z * z)))

    def _factorisation(self) -> _Factorisation:
        if self.support_ is not None:
            raise ValueError("Kriging: a compressed model (compress_shared) has no Kriging variance or "
                             "leave-one-out residuals: its weights are a least-squares fit, not the interpolant")
        if getattr(self, "_fac", None) is None:
            # a model loaded by from_dict: refactorise at the stored parameters
            refit = Kriging(
                trend=self.trend, correlation=self.correlation, nugget=self.nugget_used_,
                noise_bounds=self.noise_bounds, theta=self.theta_, bounds=(self.lower_, self.upper_),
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
            "noise_bounds": None if self.noise_bounds is None else list(self.noise_bounds),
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
            "support": None if self.support_ is None else dict(self.support_),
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
        if int(data["format_version"]) >= 3 and "noise_bounds" not in data:
            raise ValueError("Kriging.from_dict: missing key(s) ['noise_bounds']")
        noise_bounds = data.get("noise_bounds")  # before format 3 the nugget was always fixed
        model = cls(
            trend=int(data["trend"]), correlation=str(data["correlation"]),
            n_starts=int(data.get("n_starts", 4)), seed=int(data.get("seed", 0)),
            nugget=float(data["nugget"]), noise_bounds=noise_bounds, theta_bounds=tuple(data.get("theta_bounds", (1e-2, 1e1))),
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
        support = data.get("support")  # format 1 had none: every model was the full interpolant
        if support is not None and not (isinstance(support, dict) and set(support) == set(_SUPPORT_KEYS)):
            raise ValueError(f"Kriging.from_dict: 'support' must be null or have the keys {list(_SUPPORT_KEYS)}, "
                             f"got {support!r}")
        model.support_ = None if support is None else {k: support[k] for k in _SUPPORT_KEYS}
        model.sigma2_ = float(data.get("sigma2", math.nan))
        model.neg_log_likelihood_ = float(data.get("neg_log_likelihood", math.nan))
        model._fac = None
        return model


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


# -------------------------------------------------------- outputs sharing one correlation
def fit_shared(X, Y, trend: int = 3, correlation: str = "gaussian", trends=None, continuations=None,
               lead: int | None = None, **kw):
    """K models of the outputs Y (n, K) of the same inputs X (n, d) with one correlation and
    one set of length scales (:meth:`Kriging.shared_theta`, fitted with a trend of order
    ``trend``), each with its own GLS trend, process variance and weights, so that one kernel
    vector r(x) serves all K predictions (the packed group record,
    :func:`kneesim.surrogate.kriging_packed.pack_kriging_group`).

    ``trends``: each output's trend order is then chosen among these by its leave-one-out
    RMSE at the shared length scales (None: ``trend`` for all). ``continuations``: K
    ``continuation`` arguments of ``Kriging``, one per output (None: none); it only changes
    predictions outside the box, not the fit. ``lead``: only the first ``lead`` outputs' summed
    likelihood sets the length scales (and nugget), which the others then share (None: all K),
    e.g. the stiff loads whose accuracy the dynamics need most. ``kw`` goes to ``Kriging``.
    Returns (models [K], rows [K]): rows as :func:`select_by_cv`'s, plus ``shared_trend``
    (the order the length scales were fitted with) and ``shared_neg_log_likelihood``.
    """
    X = _check_matrix("X", X, 2)
    Y = _check_matrix("Y", Y, 2)
    kw = dict(kw)
    kw.pop("theta", None)
    kw.pop("continuation", None)
    if continuations is not None and len(continuations) != Y.shape[1]:
        raise ValueError(f"fit_shared: {len(continuations)} continuations for {Y.shape[1]} outputs")
    if lead is not None and not (1 <= int(lead) <= Y.shape[1]):
        raise ValueError(f"fit_shared: lead must be in 1..{Y.shape[1]} or None, got {lead!r}")
    start = time.perf_counter()
    joint = Kriging(trend=trend, correlation=correlation, **kw)
    theta = joint.shared_theta(X, Y if lead is None else Y[:, : int(lead)])
    bounds = (joint.lower_, joint.upper_)
    kw["bounds"] = bounds
    kw["nugget"] = joint.shared_nugget_  # estimated with theta when noise_bounds is given
    models, rows = [], []
    for k in range(Y.shape[1]):
        best = None
        for t in (trend,) if trends is None else tuple(trends):
            if X.shape[0] <= n_trend_terms(X.shape[1], t):
                continue
            cont = None if continuations is None else continuations[k]
            model = Kriging(trend=t, correlation=correlation, theta=theta, continuation=cont, **kw).fit(X, Y[:, k])
            loo = model.loo_residuals()
            rmse = float(np.sqrt(np.mean(loo**2)))
            if best is None or rmse < best[1]:
                best = (model, rmse, float(np.max(np.abs(loo))))
        if best is None:
            raise ValueError(f"fit_shared: no trend order could be fitted with n = {X.shape[0]}")
        model, rmse, max_abs = best
        models.append(model)
        rows.append({"trend": int(model.trend), "correlation": correlation, "loo_rmse": rmse,
                     "loo_max_abs": max_abs, "neg_log_likelihood": float(model.neg_log_likelihood_),
                     "theta": theta.tolist(), "nugget_used": float(model.nugget_used_),
                     "shared_trend": int(trend), "shared_lead": None if lead is None else int(lead),
                     "fit_s": time.perf_counter() - start})
    return models, rows


_SUPPORT_KEYS = ("method", "n_data", "tolerance", "regularisation")


def compress_shared(models, tolerance: float = 1e-4, regularisation: float = 1e-8) -> list:
    """K fitted models sharing one kernel (:func:`fit_shared`) re-expressed on a subset of their
    training points, so that a prediction costs r kernel evaluations instead of n.

    The subset is chosen by pivoted Cholesky of the shared correlation matrix (LAPACK
    ``dpstrf``): points are taken while the largest conditional variance of a remaining
    point's kernel function given the chosen ones exceeds ``tolerance`` (relative to the
    process variance; 1e-4: every training point's correlation function is reproduced by the
    kept ones to ~1 % in sd). Each output's trend and weights are then refitted on *all* n
    points by regularised least squares (the subset-of-regressors predictor, Rasmussen &
    Williams 2006, section 8.3.1): minimise |y - F b - R_nr w|^2 + lambda w' R_rr w over the
    trend coefficients b and weights w, lambda = ``regularisation`` in the standardised output
    (it only steadies the solve). The predictor has the fitted model's form - trend plus
    weighted kernel functions - so the packed evaluator runs it unchanged.

    It is not the interpolant: the result misses the training values by up to the part of
    the data the kept kernels cannot represent, and has no Kriging variance or leave-one-out
    residuals (``support_`` records how it was made; those methods raise). Use it where a
    smooth fit is what matters, e.g. a change of coordinates.
    Returns K new models (the inputs are untouched): ``X_`` the r kept points (in training
    order), ``alpha_`` (r,) the weights, ``beta_`` the refitted trend, ``y_`` the predictions
    at the kept points."""
    models = list(models)
    if not models:
        raise ValueError("compress_shared: needs at least one fitted model")
    if not (0.0 < tolerance < 1.0):
        raise ValueError(f"compress_shared: tolerance must be in (0, 1), got {tolerance!r}")
    if not (0.0 < regularisation < 1.0):
        raise ValueError(f"compress_shared: regularisation must be in (0, 1), got {regularisation!r}")
    from kneesim.surrogate.kriging_packed import shares_kernel  # it imports this module

    first = models[0]
    for k, m in enumerate(models):
        m._require_fitted()
        if m.support_ is not None:
            raise ValueError(f"compress_shared: model {k} is already compressed")
        if not shares_kernel(first, m):
            raise ValueError(f"compress_shared: model {k} does not share model 0's kernel (training inputs, "
                             "box, correlation, length scales and extrapolation must be equal)")
    n = first.X_.shape[0]
    u = first._scaled(first.X_)
    corr = _correlation(_CODE[first.correlation], u, u, first.theta_)
    with first._blas_limit():
        _, piv, rank, info = scipy.linalg.lapack.dpstrf(corr, tol=tolerance, lower=1)
    if info < 0:
        raise ValueError(f"compress_shared: LAPACK dpstrf failed (info {info})")
    keep = np.sort(piv[: max(int(rank), 1)] - 1)  # 1-based pivots; kept in training order
    r_nk = corr[:, keep]
    chol = np.linalg.cholesky(corr[np.ix_(keep, keep)] + 1e-12 * np.eye(keep.size))
    out = []
    for m in models:
        f = _trend_matrix(2.0 * u - 1.0, m.exponents_)
        p = f.shape[1]
        y_mean = float(m.y_.mean())
        y_std = float(m.y_.std()) or 1.0
        a = np.block([[f, r_nk], [np.zeros((keep.size, p)), math.sqrt(regularisation) * chol.T]])
        b = np.r_[(m.y_ - y_mean) / y_std, np.zeros(keep.size)]
        with m._blas_limit():
            sol = np.linalg.lstsq(a, b, rcond=None)[0]
        c = Kriging(trend=m.trend, correlation=m.correlation, n_starts=m.n_starts, seed=m.seed, nugget=m.nugget,
                    noise_bounds=m.noise_bounds, theta_bounds=m.theta_bounds, theta=m.theta_, bounds=(m.lower_, m.upper_), maxiter=m.maxiter,
                    extrapolation=m.extrapolation, continuation=m.continuation, blas_threads=m.blas_threads)
        c.lower_, c.upper_, c.exponents_, c.theta_ = m.lower_.copy(), m.upper_.copy(), m.exponents_.copy(), m.theta_.copy()
        c.nugget_used_, c.sigma2_, c.neg_log_likelihood_ = m.nugget_used_, m.sigma2_, math.nan
        c.beta_ = sol[:p] * y_std
        c.beta_[0] += y_mean
        c.alpha_ = sol[p:] * y_std
        c.X_ = m.X_[keep].copy()
        c.support_ = {"method": "subset of regressors (pivoted Cholesky)", "n_data": int(n),
                      "tolerance": float(tolerance), "regularisation": float(regularisation)}
        c._fac, c._stack, c.fit_s_, c.n_evaluations_ = None, None, 0.0, 0
        c.y_ = c.predict(c.X_)
        out.append(c)
    return out


# Moved by job (compiled predictor, fast exp); still importable from here for older code. Lazy,
# because kriging_packed imports this module.
_MOVED = {"KrigingStack": "kriging_packed", "pack_kriging": "kriging_packed",
          "predict_record": "kriging_packed", "record_scratch_size": "kriging_packed",
          "fast_expneg": "fast_exp"}


def __getattr__(name):
    if name in _MOVED:
        import importlib

        return getattr(importlib.import_module(f"kneesim.surrogate.{_MOVED[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
