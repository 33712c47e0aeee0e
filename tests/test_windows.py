"""Flexion windows (surrogate/windows.py): the compiled blend against numpy, smoothness across
an edge, the error estimate per window, the file format, the choice of edges, and a refit that
makes them."""

import json
import pickle
import re
import shutil

import numpy as np
import pytest

from kneesim.surrogate.compiled import DIRECT_OUTPUTS
from kneesim.surrogate.kriging import Kriging
from kneesim.surrogate.model import MODEL_JSON, SurrogateContactModel, SurrogateFileError, load_surrogate, save_surrogate
from kneesim.surrogate.refine import RefineSettings
from kneesim.surrogate.windows import FlexionWindows, blend_weight, window_edges, window_masks, window_of

LO = np.array([-4.0, -1.5, -3.0, -2.0, -5.0, 0.0])  # xt, yt, zt mm, xr, yr, zr deg
HI = np.array([4.0, 0.5, 3.0, 2.0, 5.0, 60.0])
EDGES, BLEND = (20.0, 40.0), 2.0
LOAD_ORDER = [DIRECT_OUTPUTS.index(n) for n in ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")]  # direct -> loads() order


def _true(poses):
    """Smooth synthetic loads (n, 6) in DIRECT_OUTPUTS order (Fy, Tx, Fx, Fz, Ty, Tz)."""
    u = 2 * (poses - LO) / (HI - LO) - 1
    fy = -1500 * np.exp(0.8 * u[:, 1]) * (1 + 0.3 * np.sin(3 * u[:, 5]))
    tx = 2000 * u[:, 3] + 300 * u[:, 1] * u[:, 5]
    fx = -50 * u[:, 0] + 5 * np.sin(2 * u[:, 4] + u[:, 5])
    fz = -40 * u[:, 2] * (1 + 0.2 * u[:, 5])
    ty = 800 * np.tanh(u[:, 5]) + 50 * u[:, 0]
    tz = 100 * u[:, 4] - 30 * u[:, 2] * u[:, 0]
    return np.column_stack([fy, tx, fx, fz, ty, tz])


def _group(X, Y, seed):
    theta = np.linspace(0.5, 0.9, 6)[::-1 if seed % 2 else 1]
    return {n: Kriging(trend=1, correlation="matern52", theta=theta, bounds=(LO, HI)).fit(X, Y[:, j])
            for j, n in enumerate(DIRECT_OUTPUTS)}


@pytest.fixture(scope="module")
def pair():
    """(global direct model, the same with three flexion windows)."""
    X = LO + (HI - LO) * np.random.default_rng(3).random((240, 6))
    Y = _true(X)
    forward = _group(X, Y, 0)
    groups = tuple(_group(X[m], Y[m], k + 1) for k, m in enumerate(window_masks(X[:, 5], EDGES, BLEND)))
    windows = FlexionWindows(EDGES, BLEND, groups)
    return SurrogateContactModel(forward, {}), SurrogateContactModel(forward, {}, windows=windows)


def _numpy_blend(model, poses):
    """The windows' numpy predictions blended by FlexionWindows.weights, in loads() order."""
    out = np.zeros((len(poses), 6))
    for i, q in enumerate(poses):
        for k, weight in model.windows.weights(q[5]):
            out[i] += weight * np.array([model.windows.models[k][n].predict(q[None])[0] for n in DIRECT_OUTPUTS])
    return out[:, LOAD_ORDER]


def test_compiled_windowed_loads_are_the_numpy_blend(pair):
    _, model = pair
    poses = LO + (HI - LO) * np.random.default_rng(4).random((150, 6))
    poses[:50, 5] = np.linspace(17.0, 43.0, 50)  # many in the blend bands
    got = np.array([model.loads(q) for q in poses])
    ref = _numpy_blend(model, poses)
    scale = np.abs(ref).max(axis=0)
    for j in range(6):
        np.testing.assert_allclose(got[:, j], ref[:, j], rtol=1e-9, atol=1e-9 * scale[j])


def test_one_window_alone_away_from_the_edges(pair):
    glob, model = pair
    q = np.array([0.5, -0.5, 0.2, 0.1, 1.0, 30.0])  # window 1, 8 deg from both bands
    alone = SurrogateContactModel(model.windows.models[1], {})
    np.testing.assert_array_equal(model.loads(q), alone.loads(q))
    assert model.windows.weights(30.0) == [(1, 1.0)]
    assert not np.array_equal(model.loads(q), glob.loads(q))


def test_loads_are_smooth_across_an_edge(pair):
    """C1 through the band: the one-sided slopes agree at both band ends and no step in between."""
    _, model = pair
    base = np.array([0.5, -0.5, 0.2, 0.1, 1.0, 0.0])
    h = 1e-4
    for zr in (EDGES[0] - BLEND, EDGES[0] + BLEND, EDGES[1] - BLEND, EDGES[1] + BLEND):
        f = [model.loads(np.r_[base[:5], zr + d]) for d in (-2 * h, -h, 0.0, h, 2 * h)]
        left, right = (f[2] - f[0]) / (2 * h), (f[4] - f[2]) / (2 * h)
        np.testing.assert_allclose(left, right, rtol=1e-3, atol=1e-3 * (np.abs(left).max() + 1.0))
    sweep = np.array([model.loads(np.r_[base[:5], z]) for z in np.linspace(15.0, 25.0, 401)])
    steps = np.abs(np.diff(sweep, axis=0)).max(axis=0)
    spread = np.ptp(sweep, axis=0)
    assert np.all(steps <= 0.05 * spread + 1e-9)


def test_window_rule_matches_blend_weight():
    assert window_of(0.0, EDGES, BLEND) == (0, 0.0)
    assert window_of(EDGES[0] - BLEND, EDGES, BLEND) == (0, 0.0)
    assert window_of(EDGES[0], EDGES, BLEND) == (0, 0.5)
    assert window_of(EDGES[0] + BLEND, EDGES, BLEND) == (0, 1.0)
    assert window_of(50.0, EDGES, BLEND) == (2, 0.0)
    s = np.linspace(0, 1, 101)
    w = np.array([blend_weight(v) for v in s])
    assert w[0] == 0.0 and w[-1] == 1.0 and np.all(np.diff(w) >= 0)
    np.testing.assert_allclose(w + w[::-1], 1.0, atol=1e-15)  # symmetric: the weights sum to 1


def test_fast_error_estimate_is_the_windows_own(pair):
    _, model = pair
    q = np.array([0.5, -0.5, 0.2, 0.1, 1.0, 30.0])
    alone = SurrogateContactModel(model.windows.models[1], {})
    _, sd, _ = model.loads_with_sd(q)
    _, sd_alone, _ = alone.loads_with_sd(q)
    np.testing.assert_allclose(sd, sd_alone, rtol=1e-9)
    np.testing.assert_allclose(model.load_sd(q[None]), alone.load_sd(q[None]), rtol=1e-9)
    q[5] = EDGES[0]  # in a band: between the two windows' own estimates
    lo_hi = [SurrogateContactModel(model.windows.models[k], {}).loads_with_sd(q)[1] for k in (0, 1)]
    _, sd, _ = model.loads_with_sd(q)
    assert np.all(sd >= np.minimum(*lo_hi) - 1e-12) and np.all(sd <= np.maximum(*lo_hi) + 1e-12)


def test_windows_travel_with_the_file_and_pickle(pair, tmp_path):
    _, model = pair
    save_surrogate(model, tmp_path / "m")
    back = load_surrogate(tmp_path / "m")
    assert back.windows.edges == EDGES and back.windows.blend == BLEND
    poses = LO + (HI - LO) * np.random.default_rng(5).random((20, 6))
    for q in poses:
        np.testing.assert_array_equal(back.loads(q), model.loads(q))
        np.testing.assert_array_equal(pickle.loads(pickle.dumps(model)).loads(q), model.loads(q))


@pytest.mark.parametrize("edit, key", [
    (lambda d: d.pop("windows"), "missing key 'windows'"),
    (lambda d: d["windows"].update(blend=1.0), "'windows' was changed"),
    (lambda d: d["windows"].pop("reference"), "'windows' must be null or"),
    (lambda d: d["windows"].update(edges=[20.0]), "unexpected key 'models.Fx@w2' ('windows' has 2 windows)"),
    (lambda d: d["models"].pop("Tz@w1"), "missing key 'models.Tz@w1'"),
    (lambda d: d["models"]["Fx@w0"].update(role="forward"), "'models.Fx@w0.role' must be 'window'"),
])
def test_an_edited_window_is_named(pair, tmp_path, edit, key):
    _, model = pair
    d = save_surrogate(model, tmp_path / "m")
    doc = json.loads((d / MODEL_JSON).read_text())
    edit(doc)
    (d / MODEL_JSON).write_text(json.dumps(doc))
    with pytest.raises(SurrogateFileError, match=f"model.json: {re.escape(key)}"):
        load_surrogate(d)


def test_windows_need_the_global_box_and_apart_edges(pair):
    glob, model = pair
    X = LO + (HI - LO) * np.random.default_rng(6).random((60, 6))
    own_box = {n: Kriging(trend=0, theta=np.full(6, 0.5)).fit(X, _true(X)[:, j]) for j, n in enumerate(DIRECT_OUTPUTS)}
    with pytest.raises(ValueError, match="another input box"):
        SurrogateContactModel(glob.forward, {}, windows=FlexionWindows((30.0,), 1.0, (own_box, own_box)))
    with pytest.raises(ValueError, match="apart"):
        FlexionWindows((20.0, 22.0), 2.0, model.windows.models)
    with pytest.raises(ValueError, match="need 2 edges"):
        FlexionWindows((20.0,), 2.0, model.windows.models)


def test_edges_split_the_training_points_evenly():
    zr = np.random.default_rng(7).gamma(2.0, 10.0, 1000)  # crowded at low flexion, as a gait cycle's
    edges = window_edges(zr, 250, 1.0)
    assert len(edges) == 3
    counts = np.histogram(zr, bins=(-np.inf,) + edges + (np.inf,))[0]
    assert counts.min() >= 240 and counts.max() <= 260
    assert window_edges(zr, 800, 1.0) == ()  # one window
    masks = window_masks(zr, edges, 1.0)
    assert all(m.sum() > c for m, c in zip(masks, counts))  # each holds its neighbours' band points
    assert np.all(np.any(masks, axis=0))


def test_settings_are_checked():
    with pytest.raises(ValueError, match="window_points"):
        RefineSettings(window_points=10)
    with pytest.raises(ValueError, match="window_blend_deg"):
        RefineSettings(window_blend_deg=0.0)


def test_a_refit_makes_the_windows():
    """refine._fit_windowed: one shared-kernel group per window, fitted on the window's points
    in the global box with the global fit's correlation and candidate trends."""
    from kneesim.surrogate.refine import _fit_windowed

    X = LO + (HI - LO) * np.random.default_rng(8).random((150, 6))
    Y = _true(X)
    jobs = {n: (X, Y[:, j], {"bounds": (LO, HI)}) for j, n in enumerate(DIRECT_OUTPUTS)}
    forward = _group(X, Y, 0)
    edges = window_edges(X[:, 5], 50, 2.0)
    assert len(edges) == 2
    groups = _fit_windowed(jobs, DIRECT_OUTPUTS, forward, edges, 2.0, {"n_starts": 1, "maxiter": 20}, None, {})
    windows = FlexionWindows(edges, 2.0, tuple(groups))
    for group, mask in zip(windows.models, window_masks(X[:, 5], windows.edges, 2.0)):
        theta = group["Fy"].theta_
        for n, m in group.items():
            np.testing.assert_array_equal(m.X_, X[mask])
            np.testing.assert_array_equal(m.lower_, LO)
            np.testing.assert_array_equal(m.theta_, theta)  # one kernel per window
            assert m.correlation == "matern52" and m.trend == 1
    model = SurrogateContactModel(forward, {}, windows=windows)
    test = LO + (HI - LO) * np.random.default_rng(9).random((50, 6))
    err = np.abs(np.array([model.loads(q) for q in test]) - _true(test)[:, LOAD_ORDER]).max(axis=0)
    assert np.all(err < 0.1 * np.ptp(Y[:, LOAD_ORDER], axis=0))


SAMPLE_LO = np.array([-3000.0, -2000.0, -4.0, -3.0, -5.0, 0.0])  # Fy N, Tx N·mm, xt, zt mm, yr, zr deg
SAMPLE_HI = np.array([-100.0, 2000.0, 4.0, 3.0, 5.0, 60.0])


def _reference_truth(Z):
    """Smooth yt (mm), xr (deg) of sample inputs Z (m, 6)."""
    u = 2 * (Z - SAMPLE_LO) / (SAMPLE_HI - SAMPLE_LO) - 1
    return np.column_stack([-0.5 + 0.3 * u[:, 0] + 0.1 * np.sin(2 * u[:, 5]), 0.2 * u[:, 1] + 0.05 * u[:, 5] * u[:, 2]])


@pytest.fixture(scope="module")
def referenced(pair):
    """A windowed model with a reference load and a windowed reference stage."""
    glob, model = pair
    Z = SAMPLE_LO + (SAMPLE_HI - SAMPLE_LO) * np.random.default_rng(10).random((200, 6))
    R = _reference_truth(Z)

    def group(rows, seed):
        theta = np.linspace(0.6, 1.0, 6)[::-1 if seed % 2 else 1]
        return {n: Kriging(trend=1, correlation="gaussian", theta=theta, bounds=(SAMPLE_LO, SAMPLE_HI)).fit(Z[rows], R[rows, j])
                for j, n in enumerate(("yt", "xr"))}

    inverse = group(np.ones(len(Z), bool), 0)
    ref_windows = FlexionWindows(EDGES, BLEND, tuple(group(m, k + 1) for k, m in enumerate(window_masks(Z[:, 5], EDGES, BLEND))),
                                 ("yt", "xr"))
    return SurrogateContactModel(glob.forward, inverse, reference_load=(-1500.0, 100.0), windows=model.windows,
                                 reference_windows=ref_windows)


def test_windowed_reference_stage_gives_the_reduced_pose(referenced, tmp_path):
    model = referenced
    poses = LO + (HI - LO) * np.random.default_rng(11).random((60, 6))
    poses[:30, 5] = np.linspace(17.0, 43.0, 30)
    Z = np.column_stack([np.full(60, -1500.0), np.full(60, 100.0), poses[:, [0, 2, 4, 5]]])
    expect = poses.copy()
    expect[:, 1] -= model.reference_windows.predict("yt", Z)
    expect[:, 3] -= model.reference_windows.predict("xr", Z)
    got = np.array([model.reduced_pose(q) for q in poses])
    np.testing.assert_allclose(got, expect, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(model.reduced_poses(poses), expect, rtol=1e-12, atol=1e-12)
    loads = np.array([model.loads(q) for q in poses])
    ref = _numpy_blend(model, expect)  # the forward windows at the reduced pose
    scale = np.abs(ref).max(axis=0)
    for j in range(6):
        np.testing.assert_allclose(loads[:, j], ref[:, j], rtol=1e-9, atol=1e-9 * scale[j])
    save_surrogate(model, tmp_path / "m")
    back = load_surrogate(tmp_path / "m")
    for q in poses[:10]:
        np.testing.assert_array_equal(back.loads(q), model.loads(q))
        np.testing.assert_array_equal(pickle.loads(pickle.dumps(model)).loads(q), model.loads(q))
    with pytest.raises(ValueError, match="reference_windows need windows"):
        SurrogateContactModel(model.forward, model.inverse, reference_load=(-1500.0, 100.0),
                              reference_windows=model.reference_windows)
    plain = SurrogateContactModel(model.forward, model.inverse, reference_load=(-1500.0, 100.0), windows=model.windows)
    save_surrogate(plain, tmp_path / "plain")  # forward windows alone (the default) with a reference load
    back = load_surrogate(tmp_path / "plain")
    assert back.reference_windows is None and back.windows.n_windows == 3
    np.testing.assert_array_equal(back.loads(poses[0]), plain.loads(poses[0]))


def test_a_refit_windows_both_stages_of_a_direct_build(tmp_path):
    """refine._refit with window_points on a direct build with a reference load: the reference
    stage and the six loads in the same windows, the forward data in the windows' reduced pose,
    the training loads reproduced, the file round trip exact."""
    from kneesim.contact.analytic import TwoSphereFoundation
    from kneesim.surrogate.build import BuildSettings, build_surrogate
    from kneesim.surrogate.design_space import DesignSpace
    from kneesim.surrogate.executors import SerialExecutor
    from kneesim.surrogate.refine import _outputs, _refit
    from kneesim.surrogate.synthetic import synthetic_baseline

    contact = TwoSphereFoundation()
    settings = BuildSettings(n_candidates=300, n_initial=60, trends=(1,), correlations=("gaussian",), pipeline="direct")
    model, report = build_surrogate(synthetic_baseline(contact, n=41), contact, tmp_path / "b", settings,
                                    executor=SerialExecutor(), progress=False)
    assert model.pipeline == "direct" and model.reference_load is not None and model.windows is None
    training = {k: np.asarray(v) for k, v in model.training.items()}
    training["outputs"] = _outputs(training["poses"], training["loads"])
    space = DesignSpace.from_dict(report["design_space"])
    n = len(training["poses"])
    windowed = _refit(model, training, space, RefineSettings(window_points=n // 3, window_blend_deg=2.0,
                                                             window_reference=True),
                      {"n_starts": 1, "seed": 0, "nugget": 1e-10}, {})
    assert windowed.windows.n_windows == 3 and windowed.reference_windows.n_windows == 3
    assert windowed.reference_windows.edges == windowed.windows.edges
    P = training["poses"]
    Z = np.column_stack([np.full(n, windowed.reference_load[0]), np.full(n, windowed.reference_load[1]),
                         P[:, [0, 2, 4, 5]]])
    W = windowed.reduced_poses(P)
    np.testing.assert_allclose(W[:, 1], P[:, 1] - windowed.reference_windows.predict("yt", Z), atol=1e-12)
    for k, group in enumerate(windowed.windows.models):  # each window's data are in that reduced pose
        rows = np.flatnonzero(window_masks(P[:, 5], windowed.windows.edges, 2.0)[k])
        np.testing.assert_allclose(group["Fy"].X_, W[rows], atol=1e-9)
    got = np.array([windowed.loads(p) for p in P])
    scale = np.abs(training["loads"]).max(axis=0)
    np.testing.assert_allclose(got, training["loads"], atol=2e-3 * scale.max())  # interpolates its data
    save_surrogate(windowed, tmp_path / "w")
    back = load_surrogate(tmp_path / "w")
    for p in P[::7]:
        np.testing.assert_array_equal(back.loads(p), windowed.loads(p))
