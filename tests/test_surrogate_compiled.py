"""Packed surrogate evaluation (surrogate_loads_packed) and the vectorised exp of the compiled
Kriging predictor: against numpy predict() and np.exp, in-box flag, raw-pointer (cfunc) use."""

import ctypes

import numpy as np
from conftest import numpy_pipeline_loads
import pytest
from numba import carray, cfunc, types

from kneesim.surrogate.compiled import PackedSurrogate, pack_surrogate, surrogate_loads_packed
from kneesim.surrogate.fast_exp import fast_expneg
from kneesim.surrogate.kriging import CORRELATIONS, Kriging
from kneesim.surrogate.model import SurrogateContactModel

LO = np.array([-4.0, -1.5, -3.0, -2.0, -5.0, -6.0])  # xt, yt, zt mm, xr, yr, zr deg
HI = np.array([4.0, 0.5, 3.0, 2.0, 5.0, 6.0])
N = 100  # > 84 cubic trend terms in 6-D
# (trend, correlation) per output: every correlation, trends 0..3
SPEC = {"Fy": (3, "gaussian"), "Tx": (2, "matern52"), "Fx": (1, "exponential"),
        "Fz": (3, "matern52"), "Ty": (0, "gaussian"), "Tz": (2, "exponential")}


def _unit(x):
    return (x - LO) / (HI - LO)


def _true_loads(poses):
    """Smooth synthetic loads (n, 6) [Fx, Fy, Fz, Tx, Ty, Tz] of poses (n, 6)."""
    u = 2 * _unit(poses) - 1
    fy = -1500 * np.exp(0.8 * u[:, 1]) * (1 + 0.1 * u[:, 3] ** 2)
    tx = 2000 * u[:, 3] + 300 * u[:, 1] * u[:, 3]
    fx = -50 * u[:, 0] + 5 * np.sin(2 * u[:, 4])
    fz = -40 * u[:, 2] * (1 + 0.2 * u[:, 5])
    ty = 800 * np.tanh(u[:, 5]) + 50 * u[:, 0]
    tz = 100 * u[:, 4] - 30 * u[:, 2] * u[:, 0]
    return np.column_stack([fx, fy, fz, tx, ty, tz])


def _fit(name, x, y):
    trend, corr = SPEC[name]
    theta = np.linspace(0.4, 0.9, 6)[::-1 if name in ("Tx", "Fz") else 1]
    return Kriging(trend=trend, correlation=corr, theta=theta).fit(x, y)


@pytest.fixture(scope="module")
def model():
    poses = LO + (HI - LO) * np.random.default_rng(0).random((N, 6))
    loads = _true_loads(poses)
    z = np.column_stack([loads[:, 1], loads[:, 3], poses[:, [0, 2, 4, 5]]])  # Fy, Tx, xt, zt, yr, zr
    forward = {"Fy": _fit("Fy", poses, loads[:, 1]), "Tx": _fit("Tx", poses, loads[:, 3])}
    inverse = {n: _fit(n, z, loads[:, col]) for n, col in (("Fx", 0), ("Fz", 2), ("Ty", 4), ("Tz", 5))}
    return SurrogateContactModel(forward, inverse)


def _numpy_loads(model, poses):
    """The study's two-step evaluation with the numpy predictor (independent of the packing)."""
    fy = model.forward["Fy"].predict(poses)
    tx = model.forward["Tx"].predict(poses)
    z = np.column_stack([fy, tx, poses[:, [0, 2, 4, 5]]])
    inv = {n: model.inverse[n].predict(z) for n in ("Fx", "Fz", "Ty", "Tz")}
    return np.column_stack([inv["Fx"], fy, inv["Fz"], tx, inv["Ty"], inv["Tz"]])


def _queries(n, seed, margin=0.15):
    """Poses in the box widened by ``margin`` of its size each side: some fall outside."""
    lo, hi = LO - margin * (HI - LO), HI + margin * (HI - LO)
    return lo + (hi - lo) * np.random.default_rng(seed).random((n, 6))


def test_packed_loads_equal_model_loads_and_numpy(model):
    poses = _queries(200, 1)
    packed = PackedSurrogate(model)
    got = np.array([packed.loads(q) for q in poses])
    ref = np.array([model.loads(q) for q in poses])
    independent = _numpy_loads(model, poses)
    scale = np.abs(independent).max(axis=0)
    for j in range(6):  # per load: their scales differ by orders of magnitude
        np.testing.assert_allclose(got[:, j], ref[:, j], rtol=1e-10, atol=1e-12 * scale[j])
        np.testing.assert_allclose(got[:, j], independent[:, j], rtol=1e-10, atol=1e-10 * scale[j])
    assert (packed.query_count, packed.out_of_box_count) == (model.query_count, model.out_of_box_count)
    assert 0 < packed.out_of_box_count < packed.query_count  # both branches exercised


def test_in_box_flag_matches_both_boxes(model):
    packed = PackedSurrogate(model)
    flo, fhi = model.forward_box
    ilo, ihi = model.inverse_box
    centre = 0.5 * (flo + fhi)
    out, inside = packed.evaluate(centre)
    z = np.array([out[1], out[3], centre[0], centre[2], centre[4], centre[5]])
    assert inside == bool(np.all((z >= ilo) & (z <= ihi)))
    for j in range(6):
        for step in (-1e-9, 1e-9):
            q = centre.copy()
            q[j] = (flo if step < 0 else fhi)[j] + step  # just outside the forward box
            assert packed.evaluate(q)[1] is False
    flags = []
    for q in _queries(100, 2):
        out, inside = packed.evaluate(q)
        z = np.array([out[1], out[3], q[0], q[2], q[4], q[5]])
        expect = bool(np.all((q >= flo) & (q <= fhi)) and np.all((z >= ilo) & (z <= ihi)))
        assert inside == expect
        flags.append(inside)
    assert any(flags) and not all(flags)


def test_nan_pose_and_foreign_array():
    out = np.zeros(6)
    assert not surrogate_loads_packed(np.zeros(6), np.zeros(40), out)  # not a packed surrogate
    assert np.isnan(out).all()


def test_nan_pose_is_out_of_box(model):
    data = pack_surrogate(model)
    out = np.zeros(6)
    q = 0.5 * (model.forward_box[0] + model.forward_box[1])
    q[2] = np.nan
    assert not surrogate_loads_packed(q, data, out)


def test_works_from_a_raw_pointer_in_a_cfunc(model):
    """As the compiled ODE right-hand side uses it: numba.carray views of raw pointers."""
    sig = types.void(types.CPointer(types.float64), types.CPointer(types.float64), types.int64,
                     types.CPointer(types.float64))

    @cfunc(sig)
    def rhs_like(pose_ptr, data_ptr, size, out_ptr):
        pose = carray(pose_ptr, 6)
        data = carray(data_ptr, size)
        out = carray(out_ptr, 7)
        out[6] = 1.0 if surrogate_loads_packed(pose, data, out[:6]) else 0.0

    data = pack_surrogate(model)
    ptr = ctypes.POINTER(ctypes.c_double)
    for q in _queries(20, 3):
        out = np.zeros(7)
        rhs_like.ctypes(q.ctypes.data_as(ptr), data.ctypes.data_as(ptr), data.size, out.ctypes.data_as(ptr))
        expect, inside = PackedSurrogate(model).evaluate(q)
        np.testing.assert_array_equal(out[:6], expect)
        assert out[6] == float(inside)


def test_payload_is_not_written(model):
    data = pack_surrogate(model)
    payload = data[: int(data[2])].copy()
    for q in _queries(10, 4):
        surrogate_loads_packed(q, data, np.empty(6))
    np.testing.assert_array_equal(data[: int(data[2])], payload)
    assert data.size == int(data[4]) == int(data[2]) + int(data[3])


def test_fast_exp_matches_numpy():
    x = np.concatenate([np.linspace(0.0, 700.0, 400_001), np.geomspace(1e-300, 1.0, 2001),
                        np.random.default_rng(5).uniform(0.0, 700.0, 100_000)])
    out = np.empty_like(x)
    fast_expneg(x, out)
    ref = np.exp(-x)
    assert np.max(np.abs(out / ref - 1.0)) <= 1e-15  # ~4e-16 (fast_exp); a degree-10 Taylor form: 2e-13
    special = np.array([0.0, 750.0, 1e308, np.inf, np.nan])
    fast_expneg(special, out[:5])
    assert out[0] == 1.0
    np.testing.assert_allclose(out[1:4], np.exp(-700.0), rtol=1e-14)  # clamped, documented
    assert np.isnan(out[4])


@pytest.mark.parametrize("correlation", CORRELATIONS)
@pytest.mark.parametrize("trend", [0, 3])
def test_predict_one_equals_predict_in_6d(correlation, trend):
    rng = np.random.default_rng(6)
    x = LO + (HI - LO) * rng.random((N, 6))
    y = _true_loads(x)[:, 1]
    m = Kriging(trend=trend, correlation=correlation, theta=np.linspace(0.3, 1.0, 6)).fit(x, y)
    q = _queries(30, 7, margin=0.3)
    ref = m.predict(q)
    got = np.array([m.predict_one(p) for p in q])
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())


@pytest.fixture(scope="module")
def reference_model(model):
    """The same synthetic surrogate with inverse yt, xr models and a reference load: the forward
    models then take the pose measured from the reference-load pose."""
    poses = LO + (HI - LO) * np.random.default_rng(0).random((N, 6))
    loads = _true_loads(poses)
    z = np.column_stack([loads[:, 1], loads[:, 3], poses[:, [0, 2, 4, 5]]])
    inverse = dict(model.inverse)
    inverse["yt"] = Kriging(trend=2, correlation="gaussian", theta=np.full(6, 0.6)).fit(z, poses[:, 1])
    inverse["xr"] = Kriging(trend=2, correlation="matern52", theta=np.full(6, 0.7)).fit(z, poses[:, 3])
    return SurrogateContactModel(model.forward, inverse, reference_load=(np.median(loads[:, 1]), 0.0))


def test_packed_loads_follow_the_reference_load_pose(reference_model):
    m = reference_model
    poses = _queries(100, 3)
    packed = PackedSurrogate(m)
    got = np.array([packed.loads(q) for q in poses])
    ref = np.array([m.loads(q) for q in poses])
    independent = numpy_pipeline_loads(m, poses)  # numpy evaluation through the reduced poses
    scale = np.abs(independent).max(axis=0)
    for j in range(6):
        np.testing.assert_allclose(got[:, j], ref[:, j], rtol=1e-10, atol=1e-12 * scale[j])
        np.testing.assert_allclose(got[:, j], independent[:, j], rtol=1e-9, atol=1e-10 * scale[j])
    assert (packed.query_count, packed.out_of_box_count) == (m.query_count, m.out_of_box_count)
    # the reduced pose really differs from the pose (else this test would not test the reduction)
    w = m.reduced_poses(poses)
    assert np.abs(w[:, 1] - poses[:, 1]).max() > 0.1 * (HI[1] - LO[1])


def test_reference_stage_is_reused_only_at_the_same_four_inputs(reference_model):
    """A call whose xt, zt, yr, zr equal the previous call's (the Jacobian's yt and xr columns)
    reuses the cached reference-load pose (S_REF) and gives the loads of a fresh evaluation
    bit for bit; any other input change evaluates the stage again."""
    from kneesim.surrogate.compiled import P_SCRATCH, S_REF

    data = pack_surrogate(reference_model)
    s0 = int(data[P_SCRATCH])
    base = _queries(1, 11)[0]
    out, fresh = np.empty(6), np.empty(6)
    surrogate_loads_packed(base, data, out)
    np.testing.assert_array_equal(data[s0 + S_REF + 1 : s0 + S_REF + 5], base[[0, 2, 4, 5]])
    for j, step in ((1, 0.01), (3, 0.02), (0, 0.01), (2, -0.01), (4, 0.03), (5, 0.05)):
        q = base.copy()
        q[j] += step
        surrogate_loads_packed(q, data, out)
        surrogate_loads_packed(q, pack_surrogate(reference_model), fresh)
        np.testing.assert_array_equal(out, fresh)
        surrogate_loads_packed(base, data, out)  # back to the base pose for the next column
    # the hit really takes the cached value: tamper with it and a yt-only change follows it
    data[s0 + S_REF + 5] += 0.05  # yt_ref mm
    q = base.copy()
    q[1] += 0.01
    surrogate_loads_packed(q, data, out)
    surrogate_loads_packed(q, pack_surrogate(reference_model), fresh)
    assert np.abs(out - fresh).max() > 1e-6
    q[0] += 0.01  # a new xt: evaluated again, the tampered value gone
    surrogate_loads_packed(q, data, out)
    surrogate_loads_packed(q, pack_surrogate(reference_model), fresh)
    np.testing.assert_array_equal(out, fresh)


@pytest.fixture(scope="module")
def guarded_model():
    """The synthetic surrogate with compressive (positive) Fy and a load-ratio box from its
    training loads (pad 10 %)."""
    from kneesim.surrogate.model import load_ratio_box

    poses = LO + (HI - LO) * np.random.default_rng(0).random((N, 6))
    loads = _true_loads(poses)
    loads[:, 1] *= -1.0
    z = np.column_stack([loads[:, 1], loads[:, 3], poses[:, [0, 2, 4, 5]]])
    forward = {"Fy": _fit("Fy", poses, loads[:, 1]), "Tx": _fit("Tx", poses, loads[:, 3])}
    inverse = {n: _fit(n, z, loads[:, col]) for n, col in (("Fx", 0), ("Fz", 2), ("Ty", 4), ("Tz", 5))}
    plain = SurrogateContactModel(forward, inverse)
    guarded = SurrogateContactModel(forward, inverse, load_ratio_box=load_ratio_box(loads, 0.1))
    return plain, guarded, poses, loads


def test_load_ratio_box_bounds_the_loads_per_unit_axial_load(guarded_model):
    from kneesim.surrogate.model import load_ratio_box

    _, guarded, _, loads = guarded_model
    lo, hi = guarded.load_ratio_box
    ratios = loads / loads[:, 1:2]
    span = ratios.max(axis=0) - ratios.min(axis=0)
    np.testing.assert_allclose(lo, ratios.min(axis=0) - 0.1 * span)
    np.testing.assert_allclose(hi, ratios.max(axis=0) + 0.1 * span)
    assert lo[1] == hi[1] == 1.0
    with pytest.raises(ValueError, match="Fy > 0"):
        load_ratio_box(-loads)
    with pytest.raises(ValueError, match="lower <= upper"):
        SurrogateContactModel(guarded.forward, guarded.inverse, load_ratio_box=(hi, lo))


def _numpy_guarded_loads(model, poses):
    """The guarded pipeline (lift-off, loads per unit Fy clipped to the box) with the numpy
    predictor: the independent reference of the packed evaluation."""
    lo, hi = model.load_ratio_box

    def within(value, fy, j):
        r = value / fy
        return np.where(r < lo[j], fy * lo[j], np.where(r > hi[j], fy * hi[j], value))

    fy = model.forward["Fy"].predict(poses)
    live = fy > 0.0
    safe = np.where(live, fy, 1.0)
    tx = within(model.forward["Tx"].predict(poses), safe, 3)
    z = np.column_stack([fy, tx, poses[:, [0, 2, 4, 5]]])
    out = np.column_stack([model.inverse["Fx"].predict(z), fy, model.inverse["Fz"].predict(z), tx,
                           model.inverse["Ty"].predict(z), model.inverse["Tz"].predict(z)])
    for j in (0, 2, 4, 5):
        out[:, j] = within(out[:, j], safe, j)
    out[~live] = 0.0
    return out


def test_guarded_loads_are_unchanged_inside_clipped_outside_and_zero_at_lift_off(guarded_model):
    plain, guarded, poses, _ = guarded_model
    packed = PackedSurrogate(guarded)
    # at the training poses every ratio is inside the box: the same bits as without it
    for q in poses[:20]:
        assert np.array_equal(guarded.loads(q), plain.loads(q))
        assert np.array_equal(packed.loads(q), guarded.loads(q))
    # far outside: loads per unit Fy stay in the box; compiled and Python agree
    lo, hi = guarded.load_ratio_box
    far = _queries(300, 4, margin=1.0)
    got = np.array([guarded.loads(q) for q in far])
    pk = np.array([packed.loads(q) for q in far])
    lifted = got[:, 1] <= 0
    assert np.all(got[lifted] == 0.0) and np.all(pk[lifted] == 0.0)
    live = ~lifted
    assert live.sum() > 100
    r = got[live] / got[live, 1:2]
    assert np.all(r >= lo - 1e-12) and np.all(r <= hi + 1e-12)
    raw = np.array([plain.loads(q) for q in far[live]]) / got[live, 1:2]
    assert np.any((raw < lo - 1e-9) | (raw > hi + 1e-9))  # the guard did act
    scale = np.abs(got).max(axis=0) + 1e-300
    independent = _numpy_guarded_loads(guarded, far)
    for j in range(6):
        np.testing.assert_allclose(pk[:, j], got[:, j], rtol=1e-9, atol=1e-9 * scale[j])
        np.testing.assert_allclose(got[:, j], independent[:, j], rtol=1e-9, atol=1e-9 * scale[j])
    # lift-off: far below the training yt the linear continuation of Fy falls below zero
    up = 0.5 * (LO + HI)
    up[1] = LO[1] - 2.5 * (HI[1] - LO[1])
    assert plain.loads(up)[1] < 0.0
    assert np.all(guarded.loads(up) == 0.0) and np.all(packed.loads(up) == 0.0)
    out, inside = packed.evaluate(up)
    assert not inside
