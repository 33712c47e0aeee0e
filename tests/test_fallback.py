"""The surrogate's fast local error estimate and the EF fallback: the estimate against its
explicit formula (and as an upper estimate of the full simple-Kriging variance), and a fallback
that returns exactly the fallback model's loads where it triggers and the surrogate's elsewhere."""

import numpy as np
import pytest

from kneesim.contact.analytic import TwoSphereFoundation
from kneesim.surrogate.build import BuildSettings, build_surrogate
from kneesim.surrogate.executors import SerialExecutor
from kneesim.surrogate.fallback import FallbackContactModel, fallback_tolerance
from kneesim.surrogate.kriging import _CODE, Kriging, _correlation
from kneesim.surrogate.kriging_packed import local_variance_record, pack_kriging
from kneesim.surrogate.synthetic import synthetic_baseline

MODEL = TwoSphereFoundation()


def _explicit_local_variance(k, x, m):
    """1 - r_m' R_mm^-1 r_m over the m training points most correlated with x (numpy)."""
    code = _CODE[k.correlation]
    u, ut = k._scaled(np.atleast_2d(x)), k._scaled(k.X_)
    r = _correlation(code, u, ut, k.theta_)[0]
    idx = np.argsort(-r)[:m]
    R = _correlation(code, ut[idx], ut[idx], k.theta_)
    return 1.0 - r[idx] @ np.linalg.solve(R, r[idx]), 1.0 - r @ np.linalg.solve(_correlation(code, ut, ut, k.theta_), r)


@pytest.mark.parametrize("correlation", ["gaussian", "matern52", "exponential"])
def test_local_variance_is_the_simple_kriging_formula_on_the_nearest_points(correlation):
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 1, (60, 6))
    y = np.sin(3 * X[:, 0]) + X[:, 1] * X[:, 2]
    k = Kriging(trend=1, correlation=correlation, theta=[0.5, 0.7, 0.9, 1.1, 1.3, 1.5]).fit(X, y)
    rec = pack_kriging(k)
    for x in rng.uniform(-0.1, 1.1, (8, 6)):
        for m in (1, 5, 20):
            local, full = _explicit_local_variance(k, x, m)
            assert local_variance_record(x, rec, m) == pytest.approx(local, rel=1e-7, abs=1e-10)
            # conditioning on fewer points can only raise the simple-Kriging variance
            assert local_variance_record(x, rec, m) >= full - 1e-9
        assert local_variance_record(x, rec, 1000) == pytest.approx(full, rel=1e-6, abs=1e-9)  # all points
    # at a training point the variance vanishes (and a duplicate pivot is skipped, not fatal)
    assert local_variance_record(X[3], rec, 10) < 1e-8


@pytest.fixture(scope="module")
def surrogate(tmp_path_factory):
    baseline = synthetic_baseline(MODEL)
    settings = BuildSettings(n_candidates=400, n_initial=60, trends=(1,), correlations=("gaussian",))
    model, _ = build_surrogate(baseline, MODEL, tmp_path_factory.mktemp("fb"), settings,
                               executor=SerialExecutor(), progress=False)
    return baseline, model


def test_loads_with_sd_are_the_loads_and_the_scaled_local_sd(surrogate):
    baseline, model = surrogate
    rng = np.random.default_rng(1)
    P = baseline.pose[::25] + rng.normal(0, 0.05, (len(baseline.pose[::25]), 6))
    for p in P:
        loads, sd, inside = model.loads_with_sd(p)
        np.testing.assert_array_equal(loads, model.loads(p))
        w = model.reduced_pose(p)
        fy = model.forward["Fy"]
        local, _ = _explicit_local_variance(fy, w, 32)
        assert sd[1] == pytest.approx(np.sqrt(fy.sigma2_ * max(local, 0.0)), rel=1e-6, abs=1e-9)
    # a calibration for the count it was made with scales it; for another count it does not apply
    model.meta = {**model.meta, "fast_sd_scale": {"neighbours": 32, "Fy": 3.0}, "fast_sd_noise": {"Tx": 4.0}}
    try:
        _, scaled, _ = model.loads_with_sd(P[0])
        _, raw, _ = model.loads_with_sd(P[0], calibrated=False)
        _, interp, _ = model.loads_with_sd(P[0], include_noise=False)
        np.testing.assert_allclose(interp, raw * [1, 3, 1, 1, 1, 1])
        np.testing.assert_allclose(scaled, np.hypot(interp, [0, 0, 0, 4.0, 0, 0]))
        np.testing.assert_array_equal(model.loads_with_sd(P[0], neighbours=10)[1],
                                      model.loads_with_sd(P[0], neighbours=10, calibrated=False)[1])
    finally:
        model.meta = {k: v for k, v in model.meta.items() if k not in ("fast_sd_scale", "fast_sd_noise")}
    with pytest.raises(ValueError, match="neighbours"):
        model.loads_with_sd(P[0], neighbours=0)


def test_fallback_returns_exactly_the_fallback_loads_where_it_triggers(surrogate):
    baseline, model = surrogate
    rng = np.random.default_rng(2)
    P = baseline.pose[::10] + rng.normal(0, 0.3, (len(baseline.pose[::10]), 6))
    sds = np.array([model.loads_with_sd(p, include_noise=False)[1][1] for p in P])
    tol = float(np.median(sds))  # half the queries above it (Fy), half below
    fb = FallbackContactModel(model, MODEL, tolerance={"Fy": tol}, outside=False, blend=1.0)  # a hard switch
    n_above = 0
    for p, s in zip(P, sds):
        got = fb.loads(p)
        if s > tol:
            n_above += 1
            np.testing.assert_array_equal(got, MODEL.loads(p))
        else:
            np.testing.assert_array_equal(got, model.loads(p))
    st = fb.statistics()
    assert 0 < n_above < len(P)
    assert st["queries"] == len(P) and st["fallbacks"] == st["fallbacks_above_tolerance"] == st["above_tolerance_Fy"] == n_above
    assert st["fallbacks_outside_box"] == 0 and st["above_tolerance_Fx"] == 0  # no tolerance on Fx: never
    # far outside the training box: falls back (counted as such) unless told not to
    far = baseline.pose[50] + np.array([0, 0, 0, 0, 0, 25.0])
    strict = FallbackContactModel(model, MODEL, tolerance=1e9)
    np.testing.assert_array_equal(strict.loads(far), MODEL.loads(far))
    assert strict.statistics()["fallbacks_outside_box"] == 1
    np.testing.assert_array_equal(FallbackContactModel(model, MODEL, 1e9, outside=False).loads(far), model.loads(far))


def test_the_blend_band_mixes_the_two_models_by_a_smoothstep_of_the_estimate(surrogate):
    baseline, model = surrogate
    rng = np.random.default_rng(3)
    P = baseline.pose[::5] + rng.normal(0, 0.3, (len(baseline.pose[::5]), 6))
    sds = np.array([model.loads_with_sd(p, include_noise=False)[1][1] for p in P])
    tol = float(np.quantile(sds, 0.8))  # ~20 % above, a band of queries between 0.5 tol and tol
    fb = FallbackContactModel(model, MODEL, tolerance={"Fy": tol}, outside=False)  # blend 0.5, the default
    n = {"surrogate": 0, "blend": 0, "ef": 0}
    for p, s in zip(P, sds):
        got, sur, ef = fb.loads(p), model.loads(p), MODEL.loads(p)
        r = s / tol
        if r > 1.0:
            n["ef"] += 1
            np.testing.assert_array_equal(got, ef)
        elif r <= 0.5:
            n["surrogate"] += 1
            np.testing.assert_array_equal(got, sur)
        else:
            n["blend"] += 1
            u = (r - 0.5) / 0.5
            w = 3 * u ** 2 - 2 * u ** 3
            np.testing.assert_allclose(got, (1 - w) * sur + w * ef, rtol=1e-12, atol=1e-9)
    assert min(n.values()) > 0, n
    st = fb.statistics()
    assert st["fallbacks"] == n["ef"] and st["blended"] == n["blend"] and st["queries"] == len(P)
    # the weight is continuous at both ends of the band and 1/2 in its middle
    assert fb.weight(np.r_[0, 0.5 * tol, 0, 0, 0, 0]) == 0.0
    assert fb.weight(np.r_[0, tol, 0, 0, 0, 0]) == 1.0
    assert abs(fb.weight(np.r_[0, 0.75 * tol, 0, 0, 0, 0]) - 0.5) < 1e-12
    assert abs(fb.weight(np.r_[0, (0.5 + 1e-9) * tol, 0, 0, 0, 0])) < 1e-12
    assert abs(fb.weight(np.r_[0, (1 - 1e-9) * tol, 0, 0, 0, 0]) - 1.0) < 1e-12
    for bad in (0.0, -0.5, 1.5, float("nan")):
        with pytest.raises(ValueError, match="blend"):
            FallbackContactModel(model, MODEL, blend=bad)


def test_fallback_tolerances_and_bad_values():
    np.testing.assert_array_equal(fallback_tolerance(1.0), [7.5, 7.5, 7.5, 125, 125, 125])
    np.testing.assert_array_equal(fallback_tolerance(0.4), [3, 3, 3, 50, 50, 50])
    assert np.isinf(fallback_tolerance({"Fy": 2.0})[0])
    for bad in (0.0, -1.0, float("nan"), {"Fy": 0.0}):
        with pytest.raises(ValueError, match="tolerance"):
            fallback_tolerance(bad)
    with pytest.raises(ValueError, match="unknown load"):
        fallback_tolerance({"Fq": 1.0})


def test_a_recording_fallback_keeps_what_it_sent_to_ef(surrogate):
    baseline, model = surrogate
    fb = FallbackContactModel(model, MODEL, tolerance=1e-12, record=True)  # everything falls back
    P = baseline.pose[::40]
    for p in P:
        fb.loads(p)
    poses, loads = fb.recorded()
    np.testing.assert_array_equal(poses, P)
    np.testing.assert_array_equal(loads, [MODEL.loads(p) for p in P])
    assert FallbackContactModel(model, MODEL).recorded()[0].shape == (0, 6)


def test_farthest_points_collapse_near_duplicates():
    from kneesim.surrogate.refine import _farthest_points

    rng = np.random.default_rng(3)
    centres = rng.uniform(0, 1, (5, 6))
    X = np.repeat(centres, 40, axis=0) + rng.normal(0, 1e-6, (200, 6))  # 5 clusters of 40
    pick = _farthest_points(X, 5)
    assert len(pick) == 5 and len(set(pick // 40)) == 5  # one per cluster
    assert len(_farthest_points(X, 500)) == 200
