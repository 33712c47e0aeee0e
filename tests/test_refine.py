"""The surrogate's error estimate (Kriging sd, calibration) and the refinement's pieces: closed
forms, explicit leave-one-out, filters, refits that interpolate the added states, resume."""

import numpy as np
import pytest

from kneesim.contact.analytic import TwoSphereFoundation
from kneesim.surrogate.build import BuildSettings, build_surrogate
from kneesim.surrogate.design_space import DesignSpace
from kneesim.surrogate.executors import SerialExecutor
from kneesim.surrogate.kriging import Kriging, _correlation, _trend_matrix, _CODE
from kneesim.surrogate.refine import RefineSettings, _new_points, _refit, _append, _outputs, ef_check
from kneesim.surrogate.synthetic import synthetic_baseline

MODEL = TwoSphereFoundation()


def _toy(n=40, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(0, 1, (n, 2))
    return X, np.sin(3 * X[:, 0]) + X[:, 1] ** 2


@pytest.mark.parametrize("trend,correlation", [(0, "gaussian"), (2, "matern52"), (1, "exponential")])
def test_predict_sd_is_the_universal_kriging_mse(trend, correlation):
    X, y = _toy()
    k = Kriging(trend=trend, correlation=correlation, theta=[0.15, 0.2]).fit(X, y)
    Xq = np.random.default_rng(1).uniform(-0.2, 1.2, (7, 2))  # also outside the box
    u, uq = k._scaled(X), k._scaled(Xq)
    code = _CODE[correlation]
    R = _correlation(code, u, u, k.theta_) + k.nugget_used_ * np.eye(len(X))
    r = _correlation(code, uq, u, k.theta_)
    F, f = _trend_matrix(2 * u - 1, k.exponents_), _trend_matrix(2 * uq - 1, k.exponents_)
    Ri = np.linalg.inv(R)
    v = F.T @ Ri @ r.T - f.T
    mse = 1 - np.einsum("mn,nk,mk->m", r, Ri, r) + np.einsum("pm,pq,qm->m", v, np.linalg.inv(F.T @ Ri @ F), v)
    np.testing.assert_allclose(k.predict_sd(Xq), np.sqrt(mse * k.sigma2_), rtol=1e-8)
    # ~0 at the data (the nugget's size), far larger between and beyond it
    assert k.predict_sd(X).max() < 1e-3 * k.predict_sd(Xq).min()


def test_loo_sd_scale_equals_explicit_leave_one_out():
    X, y = _toy(30)
    k = Kriging(trend=1, correlation="gaussian", theta=[0.3, 0.4]).fit(X, y)
    z = []
    for i in range(len(X)):
        keep = np.arange(len(X)) != i
        ki = Kriging(trend=1, correlation="gaussian", theta=[0.3, 0.4], bounds=(k.lower_, k.upper_)).fit(X[keep], y[keep])
        # the LOO variance uses the full fit's process variance (Dubrule's closed form)
        sd = ki.predict_sd(X[i:i + 1])[0] * np.sqrt(k.sigma2_ / ki.sigma2_)
        z.append((y[i] - ki.predict(X[i:i + 1])[0]) / sd)
    assert k.loo_sd_scale() == pytest.approx(np.sqrt(np.mean(np.square(z))), rel=1e-5)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    baseline = synthetic_baseline(MODEL)
    out = tmp_path_factory.mktemp("refine")
    settings = BuildSettings(n_candidates=400, n_initial=60, trends=(1, 2), correlations=("gaussian",))
    model, report = build_surrogate(baseline, MODEL, out, settings, executor=SerialExecutor(), progress=False)
    return baseline, model, report, DesignSpace.from_dict(report["design_space"])


def test_a_build_without_runs_says_it_was_not_refined(built):
    _, model, report, _ = built
    assert report["refinement"]["stop"].startswith("not run")
    assert report["n_training"] == report["n_accepted"] == len(model.training["poses"])
    assert model.sd_calibration == "none"


def test_new_points_keep_only_loaded_states_inside_the_widened_design_space(built):
    baseline, model, _, space = built
    P = baseline.pose[::10].copy()
    L = baseline.loads[::10].copy()
    P[0, 0] += 10 * (space.ranges["xt"][1] - space.ranges["xt"][0])  # far outside in xt
    L[1, 1] = 1.0  # almost unloaded
    L[2] = np.nan  # the femur went through the layer
    new = _new_points({"poses": P, "ef": L}, RefineSettings(), space)
    assert len(new["poses"]) == len(P) - 3
    np.testing.assert_array_equal(new["poses"], P[3:])
    np.testing.assert_array_equal(new["inputs"][:, :2], L[3:][:, [1, 3]])
    np.testing.assert_array_equal(new["outputs"], _outputs(P[3:], L[3:]))


@pytest.mark.parametrize("refit", ["fixed", "optimise"])
def test_refit_interpolates_the_added_states_and_the_check_sees_it(built, refit):
    baseline, model, _, space = built
    rng = np.random.default_rng(3)
    # states off the baseline (the synthetic one is static: shift xt, zt a little)
    P = baseline.pose[5::20] + np.array([0.4, 0.0, 0.2, 0.0, 0.5, 0.0]) * rng.uniform(-1, 1, (len(baseline.pose[5::20]), 1))
    L = np.array([MODEL.loads(p) for p in P])
    before = ef_check(model, MODEL, P)
    training = {k: np.asarray(v) for k, v in model.training.items()}
    training["outputs"] = _outputs(training["poses"], training["loads"])
    new = _new_points({"poses": P, "ef": L}, RefineSettings(state_margin=5.0), space)
    assert len(new["poses"]) == len(P)
    refined = _refit(model, _append(training, new), space, RefineSettings(refit=refit),
                     {"n_starts": 1, "seed": 0, "nugget": 1e-10}, {"sd_scale": {"Fy": 2.0}, "sd_noise": {"Tx": 3.0}})
    assert len(refined.training["poses"]) == len(model.training["poses"]) + len(P)
    after = ef_check(refined, MODEL, P)
    # Kriging interpolates: at its new training states the surrogate now gives the EF loads
    assert after["stats"]["Fy"]["rmse"] < 1e-3 * max(before["stats"]["Fy"]["rmse"], 1e-3) + 1e-4
    assert after["stats"]["Tx"]["rmse"] < 1e-2
    # the stored calibration scales the sd
    assert refined.sd_scale["Fy"] == 2.0 and refined.sd_scale["Fx"] == 1.0 and refined.sd_calibration == "ef-check"
    raw = refined.load_sd(P, calibrated=False)
    np.testing.assert_allclose(refined.load_sd(P, include_noise=False), raw * [1, 2, 1, 1, 1, 1])
    np.testing.assert_allclose(refined.load_sd(P), np.hypot(raw * [1, 2, 1, 1, 1, 1], [0, 0, 0, 3.0, 0, 0]))
    assert refined.sd_noise["Tx"] == 3.0 and refined.sd_noise["Fy"] == 0.0


def test_an_optimising_refit_starts_at_the_previous_length_scales_in_the_new_box():
    from kneesim.surrogate.refine import _warm_start

    x = np.random.default_rng(5).random((30, 2)) * [2.0, 4.0]
    m = Kriging(trend=0, n_starts=1, theta_bounds=(1e-2, 10.0)).fit(x, np.sin(x[:, 0]) + x[:, 1])
    box = (m.lower_ - [0.0, 1.0], m.upper_ + [0.0, 1.0])  # the second input's range grew
    kw = _warm_start(m, box, RefineSettings())
    physical = m.theta_ * (m.upper_ - m.lower_)
    np.testing.assert_allclose(kw["theta_start"] * (box[1] - box[0]), physical)
    assert kw["n_starts"] == 1 and kw["nugget"] == m.nugget
    assert _warm_start(m, box, RefineSettings(refit_starts=None)) == {}  # cold: the build's starts
    far = _warm_start(m, (m.lower_, m.lower_ + 1e-6 * (m.upper_ - m.lower_)), RefineSettings(refit_starts=2))
    assert np.all(far["theta_start"] <= 10.0) and far["n_starts"] == 2  # clipped into theta_bounds


def test_ef_check_statistics_are_those_of_its_arrays(built):
    baseline, model, _, _ = built
    rng = np.random.default_rng(4)
    P = baseline.pose[::7] + rng.normal(0, 0.01, (len(baseline.pose[::7]), 6))
    c = ef_check(model, MODEL, P)
    e = c["ef"] - c["surrogate"]
    np.testing.assert_allclose(c["ef"], [MODEL.loads(p) for p in P])
    for j, name in enumerate(("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")):
        s = c["stats"][name]
        assert s["rmse"] == pytest.approx(np.sqrt(np.mean(e[:, j] ** 2)))
        assert s["max_abs"] == pytest.approx(np.max(np.abs(e[:, j])))
        assert s["within_2sd"] == pytest.approx(np.mean(np.abs(e[:, j]) <= 2 * c["sd"][:, j]))


def test_bad_refine_settings_are_refused():
    for bad in ({"rounds": -1}, {"samples_per_run": 1}, {"tolerance": 0.0}, {"refit": "sometimes"},
                {"baseline_states": 2.5}, {"fallback_points": -1}, {"fallback_tolerance": 0.0}, {"fallback_above": -1.0},
                {"refit_starts": 0}, {"refit_starts": 1.5}):
        with pytest.raises(ValueError, match="RefineSettings"):
            RefineSettings(**bad)
    with pytest.raises(ValueError, match="method"):
        BuildSettings.for_method("magic")
    assert BuildSettings.for_method("seed").refine.rounds == 0
    assert BuildSettings.for_method("refined").refine == RefineSettings()


def test_calibration_recovers_a_known_noise_floor_and_scale():
    """Errors drawn from N(0, noise^2 + (scale x sd)^2): the maximum-likelihood error model
    finds both, per load (a load without errors gets scale 1, noise 0)."""
    from kneesim.surrogate.refine import _calibration

    rng = np.random.default_rng(5)
    m = 4000
    sd = rng.lognormal(0.0, 1.0, (m, 6))
    noise = np.array([0.5, 2.0, 0.1, 3.0, 0.5, 0.0])  # each identifiable: scale x sd spans it
    scale = np.array([3.0, 1.0, 10.0, 2.0, 0.5, 1.0])
    e = rng.normal(0.0, 1.0, (m, 6)) * np.sqrt(noise**2 + (scale * sd) ** 2)
    e[:, 5] = 0.0
    cal = _calibration({"ef": e, "surrogate": np.zeros((m, 6)), "sd_raw": sd})
    for j, name in enumerate(("Fx", "Fy", "Fz", "Tx", "Ty")):
        assert cal["scale"][name] == pytest.approx(scale[j], rel=0.08), name
        assert cal["noise"][name] == pytest.approx(noise[j], rel=0.15, abs=0.02 * scale[j]), name
    assert cal["scale"]["Tz"] == 1.0 and cal["noise"]["Tz"] == 0.0


def test_the_stop_test_bounds_the_maximum_error_too():
    """With max_tolerance, an EF check whose RMSE is well inside half its bound but whose largest
    error reaches the bound does not stop the refinement (by default, the RMSE alone decides); a
    run that did not finish never does."""
    from kneesim.surrogate.refine import _met

    class Done:
        status = "ok"

    stats = {n: {"rmse": 0.3 * b, "max_abs": 0.3 * m} for n, b, m in
             (("Fx", 3, 15), ("Fy", 3, 15), ("Fz", 3, 15), ("Tx", 110, 250), ("Ty", 110, 250), ("Tz", 110, 250))}
    settings = RefineSettings(max_tolerance=0.5)
    assert _met(stats, [Done()], settings) == pytest.approx(0.6)  # 0.3 / 0.5, both measures
    stats["Fy"]["max_abs"] = 15.0  # at the seed's max-error bound: 2x the stop test
    assert _met(stats, [Done()], settings) == pytest.approx(2.0)
    assert _met(stats, [Done()], RefineSettings()) == pytest.approx(0.6)  # default: the RMSE alone
    assert _met(stats, [None], settings) == float("inf")
    with pytest.raises(ValueError, match="max_tolerance"):
        RefineSettings(max_tolerance=0.0)


def test_the_runs_figures_against_their_baselines_join_the_stop_test():
    """_figures: the seed figures of each surrogate run against its EF baseline - none off for a
    copy, the offset column named with its ratio, inf for a run that did not finish; a
    figure_tolerance must be positive or None (the EF check alone)."""
    import dataclasses

    from kneesim.surrogate.refine import _figures

    base = synthetic_baseline(n=51)
    same = _figures([base], [dataclasses.replace(base)])
    assert same == {"worst": 0.0, "worst_figure": same["worst_figure"], "n_met": 24, "of": 24}
    loads = base.loads.copy()
    loads[10, 3] += 500.0  # Tx: 2x its 250 N·mm maximum-error bound at one row
    off = _figures([base], [dataclasses.replace(base, loads=loads)])
    assert off["worst_figure"] == "mae:Tx_Nmm" and off["worst"] == pytest.approx(2.0)
    assert off["n_met"] == 23  # the RMSE of one 500 N·mm row in 51 is 70 N·mm: still met
    stopped = dataclasses.replace(base, status="diverged")
    assert _figures([base, base], [dataclasses.replace(base), stopped])["worst"] == float("inf")
    assert _figures([base], [None])["worst"] == float("inf")
    with pytest.raises(ValueError, match="figure_tolerance"):
        RefineSettings(figure_tolerance=0.0)
    assert RefineSettings(figure_tolerance=None).figure_tolerance is None
