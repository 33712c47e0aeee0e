"""Universal Kriging: interpolation, polynomial reproduction, closed-form LOO vs brute force,
agreement with OpenTURNS at fixed length scales, CV selection, serialisation, compiled
predictor, gradient of the likelihood, and input errors."""
import json
import math

import numpy as np
import pytest
from scipy.optimize import approx_fprime

from kneesim.surrogate import kriging as K
from kneesim.surrogate.kriging import CORRELATIONS, Kriging, select_by_cv, trend_exponents
from kneesim.surrogate.kriging_packed import KrigingStack

LOWER = np.array([-2.0, 0.0, 10.0])
UPPER = np.array([2.0, 5.0, 12.0])


def smooth(x):
    return np.sin(x[:, 0]) * x[:, 1] + np.cos(x[:, 2]) * x[:, 0] ** 2


def sample(n, seed, lower=LOWER, upper=UPPER):
    rng = np.random.default_rng(seed)
    return lower + rng.random((n, lower.size)) * (upper - lower)


def random_cubic(x, seed):
    """A random polynomial of total degree 3 in the raw inputs x (n, d)."""
    exps = trend_exponents(x.shape[1], 3)
    coef = np.random.default_rng(seed).normal(size=exps.shape[0])
    return np.prod(x[:, None, :] ** exps[None], axis=2) @ coef


def test_trend_exponents_count():
    assert trend_exponents(6, 3).shape == (84, 6)
    assert trend_exponents(6, 0).tolist() == [[0] * 6]
    assert K.n_trend_terms(6, 2) == trend_exponents(6, 2).shape[0] == 28


@pytest.mark.parametrize("correlation", CORRELATIONS)
def test_interpolates_training_data(correlation):
    x = sample(40, 0)
    y = smooth(x)
    model = Kriging(trend=2, correlation=correlation, n_starts=2).fit(x, y)
    span = np.ptp(y)
    np.testing.assert_allclose(model.predict(x), y, rtol=0, atol=1e-6 * span)
    # the residual is exactly nugget * alpha (see module docstring)
    np.testing.assert_allclose(y - model.predict(x), model.nugget_used_ * model.alpha_, atol=1e-9 * span)


@pytest.mark.parametrize("correlation", CORRELATIONS)
def test_reproduces_cubic_polynomial(correlation):
    x = sample(40, 1)
    y = random_cubic(x, 7)
    model = Kriging(trend=3, correlation=correlation, n_starts=1, extrapolation="kriging").fit(x, y)
    x_new = sample(25, 2, LOWER - 0.5, UPPER + 0.5)  # also slightly outside the box
    y_new = random_cubic(x_new, 7)
    np.testing.assert_allclose(model.predict(x_new), y_new, rtol=0, atol=1e-7 * np.ptp(y_new))
    assert np.max(np.abs(model.loo_residuals())) < 1e-7 * np.ptp(y)


@pytest.mark.parametrize("correlation", CORRELATIONS)
def test_linear_extrapolation_continues_from_the_box_face(correlation):
    x = sample(40, 1)
    y = random_cubic(x, 7)
    linear = Kriging(trend=3, correlation=correlation, n_starts=1).fit(x, y)
    raw = Kriging(trend=3, correlation=correlation, n_starts=1, extrapolation="kriging").fit(x, y)
    inside = sample(20, 3, linear.lower_, linear.upper_)
    assert np.array_equal(linear.predict(inside), raw.predict(inside))
    # along each input, past the upper and the lower face: value continuous at the face,
    # slope there = the cubic's derivative, then straight (equal increments)
    base = 0.5 * (linear.lower_ + linear.upper_)
    for j in range(3):
        for face, sign in ((linear.upper_[j], 1.0), (linear.lower_[j], -1.0)):
            width = linear.upper_[j] - linear.lower_[j]
            pts = np.tile(base, (4, 1))
            pts[:, j] = face + sign * width * np.array([0.0, 0.1, 0.2, 0.3])
            v = linear.predict(pts)
            exact = random_cubic(pts, 7)
            span = np.ptp(y)
            assert abs(v[0] - exact[0]) < 1e-7 * span
            steps = np.diff(v)
            np.testing.assert_allclose(steps, steps[0], rtol=1e-9, atol=1e-9 * span)
            h = 1e-6 * width
            probe = np.array([pts[0], pts[0]])
            probe[1, j] -= sign * h
            slope = sign * (random_cubic(probe, 7)[0] - random_cubic(probe, 7)[1]) / h
            np.testing.assert_allclose(steps[0] / (sign * 0.1 * width), slope, rtol=1e-3, atol=1e-6 * span / width)
            # the raw predictor follows the cubic trend out there instead
            np.testing.assert_allclose(raw.predict(pts), exact, rtol=0, atol=1e-6 * span)
    # a corner: both excesses add their slopes
    corner = linear.upper_ + 0.1 * (linear.upper_ - linear.lower_)
    c0 = linear.upper_.copy()
    parts = [linear.predict(c0[None])[0]]
    for j in range(3):
        p = c0.copy()
        p[j] = corner[j]
        parts.append(linear.predict(p[None])[0] - parts[0])
    np.testing.assert_allclose(linear.predict(corner[None])[0], sum(parts), rtol=1e-12, atol=1e-9 * np.ptp(y))
    with pytest.raises(ValueError, match="extrapolation must be one of"):
        Kriging(extrapolation="cubic")


def test_continuation_modes_per_input():
    # y = -x0 + 0.3 sin(9 x0) + x1 on [0, 1]^2: the true x0-slope is +1.7 at x0 = 0 (against the
    # falling trend, as a fit's wiggle at a face can be) and -3.5 at x0 = 1; the x1-slope is 1
    x = np.column_stack([np.linspace(0.0, 1.0, 40), np.random.default_rng(9).random(40)])
    y = -x[:, 0] + 0.3 * np.sin(9.0 * x[:, 0]) + x[:, 1]
    kw = dict(trend=1, correlation="gaussian", theta=np.array([0.15, 1.0]))
    free = Kriging(**kw).fit(x, y)
    ruled = Kriging(**kw, continuation=[-2.0, "constant"]).fit(x, y)
    inside = np.random.default_rng(10).random((10, 2))
    assert np.array_equal(ruled.predict(inside), free.predict(inside))

    def slope(m, point, j, step):
        pts = np.array([point, point])
        pts[1, j] += step
        for model in (free, ruled):  # compiled and numpy agree
            np.testing.assert_allclose([model.predict_one(q) for q in pts], model.predict(pts), rtol=1e-12,
                                       atol=1e-12)
        return float(np.diff(m.predict(pts))[0] / step)

    at0, at1 = np.array([0.0, 0.5]), np.array([1.0, 0.5])
    assert slope(free, at0, 0, -0.5) == pytest.approx(1.7, abs=0.1)
    assert slope(ruled, at0, 0, -0.5) == pytest.approx(-2.0, rel=1e-9)  # rising: replaced by -2
    assert slope(free, at1, 0, 0.5) == pytest.approx(-3.4, abs=0.2)
    assert slope(ruled, at1, 0, 0.5) == pytest.approx(slope(free, at1, 0, 0.5), rel=1e-9)  # steeper: kept
    top = np.array([0.5, 1.0])
    assert slope(free, top, 1, 0.5) == pytest.approx(1.0, abs=0.05)
    assert abs(slope(ruled, top, 1, 0.5)) < 1e-12  # "constant"
    restored = Kriging.from_dict(ruled.to_dict())
    assert restored.continuation == (-2.0, "constant")
    with pytest.raises(ValueError, match="continuation entries must be"):
        Kriging(continuation=["down", "linear"])
    with pytest.raises(ValueError, match="continuation entries must be"):
        Kriging(continuation=[0.0, "linear"])
    with pytest.raises(ValueError, match="continuation must have 2 entries"):
        Kriging(continuation=["linear"] * 3, theta=np.ones(2)).fit(x, y)


@pytest.mark.parametrize("correlation", CORRELATIONS)
def test_predictor_gradient_matches_finite_differences(correlation):
    x = sample(40, 5)
    y = smooth(x)
    model = Kriging(trend=3, correlation=correlation, theta=np.array([0.4, 0.6, 0.9])).fit(x, y)
    u = np.random.default_rng(6).random((5, 3)) * 0.8 + 0.1
    value, grad = model._predict_unit_gradient(u)
    np.testing.assert_allclose(value, model._predict_unit(u), rtol=1e-12, atol=1e-12)
    h = 1e-6
    for j in range(3):
        step = np.zeros(3)
        step[j] = h
        fd = (model._predict_unit(u + step) - model._predict_unit(u - step)) / (2 * h)
        np.testing.assert_allclose(grad[:, j], fd, rtol=1e-5, atol=1e-6 * np.abs(grad).max())


@pytest.mark.parametrize("correlation", CORRELATIONS)
@pytest.mark.parametrize("trend", [0, 2])
def test_closed_form_loo_equals_brute_force(correlation, trend):
    x = sample(30, 3)
    y = smooth(x)
    theta = np.array([0.4, 0.7, 0.3])
    common = dict(trend=trend, correlation=correlation, theta=theta, bounds=(LOWER, UPPER), nugget=1e-10)
    loo = Kriging(**common).fit(x, y).loo_residuals()
    brute = np.empty_like(y)
    for i in range(y.size):
        keep = np.arange(y.size) != i
        brute[i] = y[i] - Kriging(**common).fit(x[keep], y[keep]).predict(x[i : i + 1])[0]
    np.testing.assert_allclose(loo, brute, rtol=0, atol=1e-6 * np.ptp(y))
    assert np.max(np.abs(loo)) > 1e-3 * np.ptp(y)  # a non-trivial comparison


def _openturns_prediction(ot, x, y, x_new, theta_physical, correlation, exponents):
    names = [f"x{j}" for j in range(x.shape[1])]
    monomials = [
        ot.SymbolicFunction(names, ["*".join(["1"] + [f"x{j}^{e}" for j, e in enumerate(row) if e])])
        for row in exponents
    ]
    model = {
        "gaussian": lambda: ot.SquaredExponential(theta_physical, [1.0]),
        "exponential": lambda: ot.AbsoluteExponential(theta_physical, [1.0]),
        "matern52": lambda: ot.MaternModel(theta_physical, [1.0], 2.5),
    }[correlation]()
    fitter = ot.GaussianProcessFitter(ot.Sample(x), ot.Sample(y[:, None]), model, ot.Basis(monomials))
    fitter.setOptimizeParameters(False)
    fitter.run()
    regression = ot.GaussianProcessRegression(fitter.getResult())
    regression.run()
    return np.array(regression.getResult().getMetaModel()(ot.Sample(x_new))).ravel()


@pytest.mark.parametrize("correlation", CORRELATIONS)
@pytest.mark.parametrize("trend", [0, 1, 3])
def test_matches_openturns_at_fixed_length_scales(correlation, trend):
    ot = pytest.importorskip("openturns", reason="openturns (test extra) is not installed")
    x = sample(50, 4)
    y = smooth(x)
    x_new = sample(20, 5)
    theta = np.array([0.4, 0.7, 0.3])  # unit-box length scales
    # OpenTURNS nugget factor default is 1e-12, as here; it works in raw input units, so its
    # scale is theta * (upper - lower), and its monomial basis is in raw inputs.
    model = Kriging(trend=trend, correlation=correlation, theta=theta, bounds=(LOWER, UPPER), nugget=1e-12)
    ours = model.fit(x, y).predict(x_new)
    theirs = _openturns_prediction(ot, x, y, x_new, (theta * (UPPER - LOWER)).tolist(), correlation, model.exponents_)
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-6 * np.max(np.abs(theirs)))


def test_select_by_cv_picks_cubic_for_cubic_data():
    lower, upper = np.zeros(2), np.array([3.0, 1.0])
    x = sample(40, 6, lower, upper)
    y = random_cubic(x, 11)
    best, table = select_by_cv(x, y, n_starts=1)
    assert best.trend == 3
    assert len(table) == 12
    assert {(row["trend"], row["correlation"]) for row in table} == {
        (t, c) for t in range(4) for c in CORRELATIONS
    }
    cubic = [r["loo_rmse"] for r in table if r["trend"] == 3]
    others = [r["loo_rmse"] for r in table if r["trend"] < 3]
    assert max(cubic) < 1e-3 * min(others)
    json.dumps(table)  # the table is JSON-able as it stands


def test_select_by_cv_skips_trends_with_too_few_points():
    x = sample(12, 7)
    best, table = select_by_cv(x, smooth(x), trends=(1, 3), correlations=("gaussian",), n_starts=1)
    assert best.trend == 1
    assert "skipped" in table[1] and "20 trend terms" in table[1]["skipped"]


def test_to_dict_from_dict_round_trip_exact():
    x = sample(40, 8)
    y = smooth(x)
    model = Kriging(trend=2, correlation="matern52", n_starts=1).fit(x, y)
    data = model.to_dict()
    scalars = {k: v for k, v in data.items() if not isinstance(v, np.ndarray)}
    json.dumps(scalars)
    restored = Kriging.from_dict({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in data.items()})
    x_new = sample(30, 9)
    assert np.array_equal(restored.predict(x_new), model.predict(x_new))
    assert restored.predict_one(x_new[0]) == model.predict_one(x_new[0])
    np.testing.assert_allclose(restored.loo_residuals(), model.loo_residuals(), rtol=1e-12, atol=0)
    for key, value in restored.to_dict().items():
        assert np.array_equal(value, data[key]) if isinstance(value, np.ndarray) else value == data[key]


def test_compiled_predictor_equals_predict():
    x = sample(50, 10)
    y = smooth(x)
    models = [
        Kriging(trend=t, correlation=c, theta=np.array([0.5, 0.3, 0.8])).fit(x, s * y)
        for t, c, s in [(3, "gaussian", 1.0), (0, "exponential", -2.0), (2, "matern52", 3.0), (1, "gaussian", 0.5)]
    ]
    x_new = sample(20, 11, LOWER - 0.2, UPPER + 0.2)
    stack = KrigingStack(models)
    stacked = np.array([stack.predict_one(p) for p in x_new])
    for i, model in enumerate(models):
        ref = model.predict(x_new)
        # some queries are outside the box: both continue along the analytic gradient
        np.testing.assert_allclose(stacked[:, i], ref, rtol=1e-11, atol=1e-12 * np.abs(ref).max())
        np.testing.assert_allclose([model.predict_one(p) for p in x_new], ref, rtol=1e-11,
                                   atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("correlation", CORRELATIONS)
def test_likelihood_gradient_matches_finite_differences(correlation):
    x = sample(40, 12)
    y = smooth(x)
    code = K._CODE[correlation]
    u = (x - LOWER) / (UPPER - LOWER)
    diff = np.abs(u.T[:, :, None] - u.T[:, None, :])
    dist_pow = diff if code == 1 else diff**2
    f = K._trend_matrix(2 * u - 1, trend_exponents(3, 1))
    objective = K._Objective(code, dist_pow, f, (y - y.mean()) / y.std(), 1e-10)
    log_theta = np.log([0.3, 0.7, 0.2])
    analytic = objective(log_theta)[1]
    numeric = approx_fprime(log_theta, objective.value, 1e-6)
    np.testing.assert_allclose(analytic, numeric, rtol=1e-4, atol=1e-4 * np.abs(numeric).max())


@pytest.mark.parametrize("correlation", ["gaussian", "matern52"])
def test_likelihood_gradient_in_the_noise_matches_finite_differences(correlation):
    x = sample(40, 14)
    y = smooth(x)
    code = K._CODE[correlation]
    u = (x - LOWER) / (UPPER - LOWER)
    dist_pow = (u.T[:, :, None] - u.T[:, None, :]) ** 2
    f = K._trend_matrix(2 * u - 1, trend_exponents(3, 1))
    objective = K._Objective(code, dist_pow, f, (y - y.mean()) / y.std(), 1e-10, noise=True)
    log_params = np.log([0.3, 0.7, 0.2, 1e-3])  # three length scales, then the nugget
    analytic = objective(log_params)[1]
    numeric = approx_fprime(log_params, objective.value, 1e-6)
    np.testing.assert_allclose(analytic, numeric, rtol=1e-4, atol=1e-4 * np.abs(numeric).max())
    assert abs(numeric[3]) > 1e-2  # the nugget's own derivative is compared, not a zero


@pytest.mark.parametrize("noise_sd", [0.01, 0.04])
def test_estimated_noise_recovers_the_data_noise_and_beats_interpolation(noise_sd):
    """Data with white noise of known sd: the maximum-likelihood nugget's noise sd
    sqrt(nugget x sigma2) is the true one within 25 %, and the regressing model predicts the
    noise-free function better than the interpolant of the noisy data."""
    x, x_test = sample(200, 21), sample(400, 22)
    truth = smooth(x)
    y = truth + noise_sd * np.ptp(truth) * np.random.default_rng(23).normal(size=truth.size)
    noisy = Kriging(trend=1, noise_bounds=(1e-10, 1e-1)).fit(x, y)
    plain = Kriging(trend=1).fit(x, y)
    estimate = math.sqrt(noisy.nugget_used_ * noisy.sigma2_)
    assert estimate == pytest.approx(noise_sd * np.ptp(truth), rel=0.25)
    error = {name: np.sqrt(np.mean((m.predict(x_test) - smooth(x_test)) ** 2)) for name, m in
             (("noisy", noisy), ("plain", plain))}
    assert error["noisy"] < 0.7 * error["plain"]
    # it regresses: the training residuals are of the noise's size, not the interpolant's zero
    assert np.std(y - noisy.predict(x)) > 0.5 * noise_sd * np.ptp(truth)
    again = Kriging.from_dict(json.loads(json.dumps(noisy.to_dict(), default=lambda a: a.tolist())))
    assert again.noise_bounds == (1e-10, 1e-1) and again.nugget_used_ == noisy.nugget_used_
    np.testing.assert_array_equal(again.predict(x_test), noisy.predict(x_test))


def test_noise_bounds_are_checked():
    with pytest.raises(ValueError, match="noise_bounds must be"):
        Kriging(noise_bounds=(1e-2, 1e-4))
    with pytest.raises(ValueError, match=r"nugget must be in \[0, 1e-06\]"):
        Kriging(nugget=1e-3)
    Kriging(nugget=1e-3, noise_bounds=(1e-10, 1e-2))  # an estimate, used as given with theta


def test_optimised_fit_beats_fixed_theta_in_likelihood():
    x = sample(40, 13)
    y = smooth(x)
    fitted = Kriging(trend=1, n_starts=2).fit(x, y)
    for theta in ([0.5, 0.5, 0.5], fitted.theta_ * 1.3, fitted.theta_ / 1.3):
        fixed = Kriging(trend=1, theta=np.asarray(theta)).fit(x, y)
        assert fitted.neg_log_likelihood_ <= fixed.neg_log_likelihood_ + 1e-9


@pytest.mark.parametrize("correlation", ["gaussian", "matern52"])
def test_warm_start_from_a_subset_fit_reaches_the_cold_optimum_in_fewer_evaluations(correlation):
    """A refit on more data started at the previous fit's length scales (one start) finds the
    optimum of the build's cold multi-start fit, with fewer likelihood evaluations."""
    x = sample(140, 21)
    y = smooth(x)
    box = (LOWER, UPPER)
    previous = Kriging(trend=1, correlation=correlation, n_starts=3, bounds=box).fit(x[:100], y[:100])
    cold = Kriging(trend=1, correlation=correlation, n_starts=3, bounds=box).fit(x, y)
    warm = Kriging(trend=1, correlation=correlation, n_starts=1, bounds=box, theta_start=previous.theta_).fit(x, y)
    assert warm.neg_log_likelihood_ <= cold.neg_log_likelihood_ + 1e-2  # L-BFGS-B tolerance
    np.testing.assert_allclose(warm.theta_, cold.theta_, rtol=2e-2)
    assert warm.n_evaluations_ < cold.n_evaluations_ / 2
    # and the start is where it says: one L-BFGS-B iteration from the optimum stays there
    # (its line search finds nothing better), while from the default start it does not get there
    again = Kriging(trend=1, correlation=correlation, n_starts=1, bounds=box, theta_start=cold.theta_,
                    maxiter=1).fit(x, y)
    np.testing.assert_allclose(again.theta_, cold.theta_, rtol=1e-9)
    assert again.neg_log_likelihood_ <= cold.neg_log_likelihood_ + 1e-6
    default = Kriging(trend=1, correlation=correlation, n_starts=1, bounds=box, maxiter=1).fit(x, y)
    assert np.max(np.abs(default.theta_ / cold.theta_ - 1.0)) > 1e-2
    with pytest.raises(ValueError, match="theta_start must be positive"):
        Kriging(theta_start=[1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="theta_start must have 3 entries"):
        Kriging(theta_start=[1.0, 1.0]).fit(x, y)


@pytest.mark.parametrize(
    "x_change, y_change, match",
    [
        (lambda x: np.where(np.arange(x.size).reshape(x.shape) == 4, np.nan, x), None, r"X contains NaN"),
        (None, lambda y: np.where(np.arange(y.size) == 2, np.inf, y), r"y contains NaN or inf \(rows \[2\]\)"),
        (None, lambda y: y[:-1], r"X has 40 rows but y has 39"),
        (lambda x: x[:, 0], None, r"X must have shape \(n, d\)"),
        (lambda x: x[:15], lambda y: y[:15], r"n = 15 training points must exceed the 20 terms"),
        (lambda x: np.column_stack([x, np.ones(len(x))]), None, r"column\(s\) \[3\] have an empty range"),
    ],
)
def test_bad_fit_inputs(x_change, y_change, match):
    x = sample(40, 14)
    y = smooth(x)
    x = x_change(x) if x_change else x
    y = y_change(y) if y_change else y
    with pytest.raises(ValueError, match=match):
        Kriging(trend=3, theta=np.full(x.shape[1] if x.ndim == 2 else 1, 0.5)).fit(x, y)


def test_bad_settings_and_queries():
    with pytest.raises(ValueError, match="correlation must be one of"):
        Kriging(correlation="cubic")
    with pytest.raises(ValueError, match="trend must be"):
        Kriging(trend=4)
    with pytest.raises(ValueError, match="not fitted"):
        Kriging().predict(np.zeros((1, 3)))
    x = sample(30, 15)
    model = Kriging(trend=1, theta=np.full(3, 0.5)).fit(x, smooth(x))
    with pytest.raises(ValueError, match="must have 3 columns"):
        model.predict(np.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"x must have shape \(3,\)"):
        model.predict_one(np.zeros(4))
    with pytest.raises(ValueError, match="theta must be 3 positive"):
        Kriging(theta=np.array([1.0, -1.0, 1.0]), trend=0).fit(x, smooth(x))
    data = model.to_dict()
    with pytest.raises(ValueError, match=r"missing key\(s\) \['alpha'\]"):
        Kriging.from_dict({k: v for k, v in data.items() if k != "alpha"})
    with pytest.raises(ValueError, match="newer"):
        Kriging.from_dict({**data, "format_version": 99})
    with pytest.raises(ValueError, match="'beta' has shape"):
        Kriging.from_dict({**data, "beta": data["beta"][:-1]})
    other = Kriging(trend=0, theta=np.full(2, 0.5)).fit(x[:, :2], smooth(x))
    with pytest.raises(ValueError, match="same input dimension"):
        KrigingStack([model, other])
    assert math.isfinite(model.predict_one(x[0]))


def _shared_pair(n=300, seed=3, correlation="gaussian"):
    X = sample(n, seed)
    Y = np.column_stack([smooth(X), np.exp(0.3 * X[:, 0]) + X[:, 1] * X[:, 2]])
    models, _ = K.fit_shared(X, Y, trend=2, correlation=correlation, n_starts=1)
    return X, Y, models


@pytest.mark.parametrize("correlation", ["gaussian", "matern52"])
def test_compressed_predictor_converges_to_the_interpolant(correlation):
    """compress_shared keeps fewer points as the tolerance grows and approaches the full
    predictor as it shrinks; each output keeps its own trend and weights, one subset for all."""
    X, Y, models = _shared_pair(correlation=correlation)
    test = sample(400, 99)
    full = np.column_stack([m.predict(test) for m in models])
    sizes, errors = [], []
    for tol in (1e-3, 1e-5, 1e-7):
        small = K.compress_shared(models, tolerance=tol)
        assert np.array_equal(small[0].X_, small[1].X_)  # one subset: still one kernel vector
        sizes.append(small[0].X_.shape[0])
        errors.append(np.max(np.abs(np.column_stack([m.predict(test) for m in small]) - full) / np.ptp(Y, axis=0)))
    assert sizes[0] < sizes[1] <= sizes[2] <= X.shape[0]
    assert sizes[0] < 0.5 * X.shape[0]
    assert errors[2] < errors[1] < errors[0] < 5e-2  # within 5 % of the range at the coarsest
    assert errors[2] < 5e-3


def test_compressed_model_round_trip_packed_and_what_it_refuses():
    X, Y, models = _shared_pair(n=200)
    small = K.compress_shared(models, tolerance=1e-4)[0]
    assert small.support_["n_data"] == 200 and small.support_["tolerance"] == 1e-4
    test = sample(50, 7)
    again = Kriging.from_dict(small.to_dict())
    assert again.support_ == small.support_
    np.testing.assert_array_equal(again.predict(test), small.predict(test))
    np.testing.assert_allclose([small.predict_one(x) for x in test], small.predict(test), rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="compressed model"):
        small.predict_sd(test)
    with pytest.raises(ValueError, match="compressed model"):
        small.loo_residuals()
    with pytest.raises(ValueError, match="already compressed"):
        K.compress_shared([small])
    other = Kriging(trend=1, theta=np.full(3, 0.5)).fit(X, Y[:, 0])
    with pytest.raises(ValueError, match="does not share"):
        K.compress_shared([models[0], other])
    with pytest.raises(ValueError, match="tolerance"):
        K.compress_shared(models, tolerance=0.0)
    bad = small.to_dict()
    bad["support"] = {"method": "x"}
    with pytest.raises(ValueError, match="support"):
        Kriging.from_dict(bad)
