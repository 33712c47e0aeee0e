"""Outputs sharing one Kriging kernel (kriging.fit_shared) and their packed group records
(kriging_packed.pack_kriging_group, the surrogate's stage blocks): the summed likelihood and
its gradient, the shared fit against independent fits, and the compiled group predictor and
packed surrogate against numpy ``Kriging.predict`` (the oracle), inside and outside the box."""

import numpy as np
from conftest import numpy_pipeline_loads
import pytest
from scipy.optimize import approx_fprime

from kneesim.surrogate import kriging as K
from kneesim.surrogate.compiled import P_FORWARD, P_LOADS, P_REF, PackedSurrogate, pack_surrogate
from kneesim.surrogate.kriging import CORRELATIONS, Kriging, fit_shared, trend_exponents
from kneesim.surrogate.kriging_packed import (pack_kriging, pack_kriging_group, predict_record,
                                              predict_record_into, record_scratch_size)
from kneesim.surrogate.model import SurrogateContactModel, reduce_poses


def _sample(n, d, seed):
    return np.random.default_rng(seed).random((n, d)) * np.arange(1.0, d + 1.0)


def _outputs(x):
    """Three smooth outputs of very different scales (n, 3)."""
    return np.column_stack([np.sin(x[:, 0]) * x[:, 1], 1e3 * np.cos(x[:, -1]) + x[:, 0] ** 2,
                            1e-3 * (x[:, 1] - x[:, 0] * x[:, -1])])


@pytest.mark.parametrize("correlation", CORRELATIONS)
def test_summed_likelihood_gradient_matches_finite_differences(correlation):
    x = _sample(40, 3, 1)
    Y = _outputs(x)
    code = K._CODE[correlation]
    u = (x - x.min(0)) / (x.max(0) - x.min(0))
    diff = np.abs(u.T[:, :, None] - u.T[:, None, :])
    dist_pow = diff if code == 1 else diff**2
    f = K._trend_matrix(2 * u - 1, trend_exponents(3, 1))
    ys = (Y - Y.mean(0)) / Y.std(0)
    joint = K._Objective(code, dist_pow, f, ys, 1e-10)
    log_theta = np.log([0.3, 0.7, 0.2])
    value, analytic = joint(log_theta)
    numeric = approx_fprime(log_theta, joint.value, 1e-6)
    np.testing.assert_allclose(analytic, numeric, rtol=1e-4, atol=1e-4 * np.abs(numeric).max())
    # the joint objective is the sum of the single-output objectives at the same theta
    singles = [K._Objective(code, dist_pow, f, ys[:, k], 1e-10)(log_theta) for k in range(3)]
    assert value == pytest.approx(sum(s[0] for s in singles), rel=1e-10)
    np.testing.assert_allclose(analytic, sum(s[1] for s in singles), rtol=1e-8)


def test_one_output_shared_theta_is_the_ordinary_fit_and_units_do_not_matter():
    x = _sample(50, 3, 2)
    Y = _outputs(x)
    # same objective and optimiser: the same optimum, to the optimiser's tolerance (rounding
    # differs between a vector and a one-column matrix, and L-BFGS-B's path with it)
    alone = Kriging(trend=1, n_starts=2).fit(x, Y[:, 0])
    theta1 = Kriging(trend=1, n_starts=2).shared_theta(x, Y[:, :1])
    np.testing.assert_allclose(theta1, alone.theta_, rtol=1e-3)
    at = Kriging(trend=1, theta=theta1).fit(x, Y[:, 0])
    # at the optimum the likelihood is stationary: a 1e-3 difference in theta moves it by ~1e-5
    # nats (5e-5 seen with numpy 2.4 / scipy 1.17, where L-BFGS-B stops at a slightly other point)
    assert at.neg_log_likelihood_ == pytest.approx(alone.neg_log_likelihood_, abs=1e-3)
    theta = Kriging(trend=1, n_starts=2).shared_theta(x, Y)
    scaled = Kriging(trend=1, n_starts=2).shared_theta(x, Y * np.array([1e3, 1e-2, 7.0]))
    np.testing.assert_allclose(scaled, theta, rtol=1e-3)
    # three outputs do not give the first one's length scales
    assert np.max(np.abs(np.log(theta / alone.theta_))) > 0.05


def test_fit_shared_models_are_ordinary_models_at_the_shared_theta():
    x = _sample(60, 3, 3)
    Y = _outputs(x)
    models, rows = fit_shared(x, Y, trend=1, correlation="matern52", trends=(0, 1, 2), n_starts=1)
    assert len(models) == len(rows) == 3
    for k, (m, row) in enumerate(zip(models, rows)):
        np.testing.assert_array_equal(m.theta_, models[0].theta_)
        assert m.correlation == "matern52" and row["shared_trend"] == 1 and row["trend"] == m.trend
        # each one is the fixed-theta fit of its output, its trend the best LOO of the three
        loo = {t: np.sqrt(np.mean(Kriging(trend=t, correlation="matern52", theta=m.theta_,
                                          bounds=(m.lower_, m.upper_)).fit(x, Y[:, k]).loo_residuals() ** 2))
               for t in (0, 1, 2)}
        assert m.trend == min(loo, key=loo.get)
        assert row["loo_rmse"] == pytest.approx(loo[m.trend], rel=1e-12)
        # the shared model still interpolates its data
        np.testing.assert_allclose(m.predict(x), Y[:, k], atol=1e-6 * np.abs(Y[:, k]).max())


def _group_outputs(x, k):
    """k smooth outputs (n, k): the three of _outputs, then combinations of them."""
    Y = _outputs(x)
    extra = [Y[:, 0] + 1e-3 * Y[:, 1], Y[:, 2] * 1e3 - Y[:, 0], np.cos(x[:, 0] + x[:, -1]),
             10.0 * Y[:, 0] * Y[:, 2] * 1e3, Y[:, 1] * 1e-2 + x[:, 1]]
    return np.column_stack([Y] + extra)[:, :k]


@pytest.mark.parametrize("d, k", [(6, 3), (6, 2), (6, 6), (6, 8), (3, 3)])  # the fused d = 6
# passes (two outputs, padded up to six), the kernel vector past six outputs, the general d
@pytest.mark.parametrize("correlation", CORRELATIONS)
def test_group_record_equals_numpy_predict_inside_and_outside(d, k, correlation):
    x = _sample(90, d, 4)
    Y = _group_outputs(x, k)
    conts = ([None, ["constant"] * d, [-50.0] + ["linear"] * (d - 1)] * 3)[:k]
    models, _ = fit_shared(x, Y, trend=2, correlation=correlation, trends=(0, 2, 3) if d == 3 else (0, 2),
                           continuations=conts, n_starts=1)
    assert len({m.trend for m in models}) >= 1
    rec = pack_kriging_group(models)
    scratch = np.empty(record_scratch_size(rec))
    lo, hi = models[0].lower_, models[0].upper_
    q = lo - 0.2 * (hi - lo) + 1.4 * (hi - lo) * np.random.default_rng(5).random((60, d))
    outside = np.any((q < lo) | (q > hi), axis=1)
    assert outside.any() and not outside.all()
    out = np.empty(k)
    got = np.array([(predict_record_into(p, rec, scratch, out), out.copy())[1] for p in q])
    for k, m in enumerate(models):
        ref = m.predict(q)
        # rounding of the kernel sum: up to eps * sum |alpha_i| (large where the Gaussian
        # correlation matrix is ill-conditioned), as for a one-model record
        np.testing.assert_allclose(got[:, k], ref, rtol=1e-10,
                                   atol=1e-11 * np.abs(ref).max() + 1e-13 * np.abs(m.alpha_).sum())
    # output 0 through the one-output entry point; a single record gives the same values
    single = pack_kriging(models[1])
    np.testing.assert_allclose([predict_record(p, single, np.empty(record_scratch_size(single))) for p in q],
                               got[:, 1], rtol=1e-11,
                               atol=1e-12 * np.abs(got[:, 1]).max() + 1e-13 * np.abs(models[1].alpha_).sum())
    assert predict_record(q[0], rec, scratch) == pytest.approx(got[0, 0], rel=1e-12)


def test_group_record_refuses_models_that_do_not_share_a_kernel():
    x = _sample(40, 3, 6)
    a = Kriging(trend=1, theta=np.full(3, 0.5)).fit(x, x[:, 0])
    b = Kriging(trend=1, theta=np.full(3, 0.6)).fit(x, x[:, 1])
    with pytest.raises(ValueError, match="does not share model 0's kernel"):
        pack_kriging_group([a, b])


def _synthetic_surrogate(shared: bool):
    """A surrogate with a reference load whose stages share kernels (or not)."""
    rng = np.random.default_rng(7)
    n = 100
    poses = rng.random((n, 6)) * np.array([8, 2, 6, 4, 10, 12]) - np.array([4, 1.5, 3, 2, 5, 6])
    u = poses / 4
    loads = np.column_stack([-50 * u[:, 0], 1500 + 900 * u[:, 1] + 50 * u[:, 5] ** 2, -40 * u[:, 2],
                             2000 * u[:, 3], 800 * np.tanh(u[:, 5]), 100 * u[:, 4]])
    z = np.column_stack([loads[:, 1], loads[:, 3], poses[:, [0, 2, 4, 5]]])
    ref_load = (float(np.median(loads[:, 1])), 0.0)

    def fit(X, cols, names, conts=None):
        if shared:
            ms, _ = fit_shared(X, cols, trend=1, correlation="matern52", trends=(0, 1, 2), n_starts=1,
                               continuations=conts)
            return dict(zip(names, ms))
        return {nm: Kriging(trend=1, correlation="gaussian", n_starts=1,
                            continuation=None if conts is None else conts[k]).fit(X, cols[:, k])
                for k, nm in enumerate(names)}

    inverse = fit(z, loads[:, [0, 2, 4, 5]], ("Fx", "Fz", "Ty", "Tz"))
    inverse.update(fit(z, poses[:, [1, 3]], ("yt", "xr")))
    w = reduce_poses(poses, inverse, ref_load)
    forward = fit(w, loads[:, [1, 3]], ("Fy", "Tx"),
                  conts=[["constant", -900.0, "constant", "constant", "constant", "constant"],
                         ["constant", "constant", "constant", 1500.0, "constant", "constant"]])
    return SurrogateContactModel(forward, inverse, reference_load=ref_load), poses


@pytest.mark.parametrize("shared", [True, False])
def test_packed_surrogate_with_shared_stages_equals_the_numpy_pipeline(shared):
    m, poses = _synthetic_surrogate(shared)
    data = pack_surrogate(m)
    n_records = [int(data[int(data[slot])]) for slot in (P_FORWARD, P_LOADS, P_REF)]
    assert n_records == ([1, 1, 1] if shared else [2, 4, 2])  # one kernel vector per stage when shared
    lo, hi = poses.min(0), poses.max(0)
    q = lo - 0.1 * (hi - lo) + 1.2 * (hi - lo) * np.random.default_rng(8).random((150, 6))
    packed = PackedSurrogate(m)
    got = np.array([packed.loads(p) for p in q])
    oracle = numpy_pipeline_loads(m, q)
    scale = np.abs(oracle).max(axis=0)
    for j in range(6):
        np.testing.assert_allclose(got[:, j], oracle[:, j], rtol=1e-9, atol=1e-10 * scale[j])
    assert 0 < packed.out_of_box_count < packed.query_count  # both branches exercised
