"""Elastic-foundation contact: closed forms, conservation, symmetry, convergence, bad input.

The "femur" of the analytic tests is an icosphere of radius R (subdivision 7, 327k faces): its
facets lie inside the true sphere by at most ~e^2/(8R) (e = edge), which lowers the force by
~0.05 % for R = 10 mm, d = 0.5 mm - far below the 1 % tolerances used here.
"""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import trimesh
from scipy.integrate import quad

from kneesim.contact.base import ContactModel
from kneesim.contact.ef import EFContactModel, EFParameters, _femoral_rays
from kneesim.contact.laws import foundation_modulus_mpa, pressure_mpa
from kneesim.geometry import grid as grid_module
from kneesim.geometry.grid import LATERAL, MEDIAL, ElementGrid
from kneesim.geometry.pose import PoseError, pose_rotation

R_MM = 10.0  # sphere radius
D_MM = 0.5  # penetration depth of the sphere's lowest point
PATCH_MM = 2.0 * np.sqrt(2.0 * R_MM * D_MM - D_MM**2)  # contact patch diameter (6.2 mm)


def flat_grid(size_mm: float, n: int) -> ElementGrid:
    """n x n square elements on the plane y = 0 (normals +y), centred on the origin; medial z < 0."""
    return grid_module.flat_grid(size_mm, size_mm, (n, n // 2))


@pytest.fixture(scope="module")
def sphere():
    # 0.6 mm edges: read as its Phong surface (the default) a sphere to ~1e-4 of the force
    return trimesh.creation.icosphere(subdivisions=5, radius=R_MM)


def k_n_per_mm3(params: EFParameters) -> float:
    return foundation_modulus_mpa(params.modulus_mpa, params.poisson) / params.thickness_mm


def sphere_force_linear(params: EFParameters, R: float, d: float) -> float:
    return np.pi * k_n_per_mm3(params) * (R * d**2 - d**3 / 3.0)


def sphere_force_quad(params: EFParameters, R: float, d: float) -> float:
    """Integral of p(d(r)) 2 pi r dr over the circular patch, d(r) = d - R + sqrt(R^2 - r^2)."""
    K = foundation_modulus_mpa(params.modulus_mpa, params.poisson)
    a = np.sqrt(2 * R * d - d * d)

    def integrand(r):
        dr = d - R + np.sqrt(R * R - r * r)
        return float(pressure_mpa(dr, K, params.thickness_mm, params.law)) * 2 * np.pi * r

    return quad(integrand, 0.0, a, epsabs=0, epsrel=1e-10)[0]


def test_foundation_modulus_and_laws():
    K = foundation_modulus_mpa(463.0, 0.46)
    assert K == pytest.approx(0.54 * 463.0 / (1.46 * 0.08))
    d = np.array([-1.0, 0.0, 0.4, 4.0])
    np.testing.assert_allclose(pressure_mpa(d, K, 8.0, "linear"), [0, 0, K * 0.05, K * 0.5])
    np.testing.assert_allclose(pressure_mpa(d, K, 8.0, "nonlinear"), [0, 0, -K * np.log(0.95), -K * np.log(0.5)])
    # past the layer: finite, capped, larger than anything inside it
    past = pressure_mpa(np.array([8.0, 20.0]), K, 8.0, "nonlinear")
    assert np.all(np.isfinite(past)) and np.all(past > -K * np.log(0.01))
    with pytest.raises(ValueError, match="Poisson"):
        foundation_modulus_mpa(463.0, 0.5)
    with pytest.raises(ValueError, match="law"):
        pressure_mpa(d, K, 8.0, "cubic")
    with pytest.raises(ValueError, match="thickness"):
        EFParameters(thickness_mm=0.0)


def test_sphere_linear_matches_closed_form(sphere):
    n = 20
    grid = flat_grid(8.0, n)
    assert PATCH_MM / (8.0 / n) >= 15  # the patch spans >= 15 elements
    params = EFParameters()
    model = EFContactModel(sphere, grid, params)
    assert isinstance(model, ContactModel)
    F = model.loads([0.0, R_MM - D_MM, 0.0, 0.0, 0.0, 0.0])
    expected = sphere_force_linear(params, R_MM, D_MM)
    assert F[1] == pytest.approx(expected, rel=0.01)
    # a flat layer pushes only along +y; a centred sphere gives no torque
    assert abs(F[0]) + abs(F[2]) < 1e-9 * F[1]
    assert np.all(np.abs(F[3:]) < 1e-6 * F[1] * 8.0)
    # the pressure next to the lowest point: K d / h averaged over the element [0, e]^2 (linear
    # quadrature; d ~ D - r^2 / 2R there) or at its centre (e/2, e/2) (centre quadrature)
    state = model.evaluate([0.0, R_MM - D_MM, 0.0, 0.0, 0.0, 0.0])
    e = 8.0 / n
    d_mean = D_MM - 2.0 * (e * e / 3.0) / (2.0 * R_MM)
    assert state.max_pressure_mpa == pytest.approx(params.foundation_modulus_mpa * d_mean / 8.0, rel=0.002)
    d_centre = D_MM - 2.0 * (e * e / 4.0) / (2.0 * R_MM)
    assert state.max_penetration_ratio == pytest.approx(d_centre / 8.0, rel=0.002)
    centre = EFContactModel(sphere, grid, EFParameters(quadrature="centre"))
    assert centre.evaluate([0.0, R_MM - D_MM, 0, 0, 0, 0]).max_pressure_mpa == pytest.approx(
        params.foundation_modulus_mpa * d_centre / 8.0, rel=0.002)
    np.testing.assert_array_equal(state.loads, F)


def test_sphere_nonlinear_matches_quadrature(sphere):
    # a thin layer so that d/h = 0.5 and the two laws differ by ~15 %
    params = EFParameters(thickness_mm=1.0, law="nonlinear")
    model = EFContactModel(sphere, flat_grid(8.0, 24), params)
    F = model.loads([0.0, R_MM - D_MM, 0.0, 0.0, 0.0, 0.0])[1]
    expected = sphere_force_quad(params, R_MM, D_MM)
    linear = sphere_force_linear(params, R_MM, D_MM)
    assert abs(expected / linear - 1) > 0.1  # the test can tell the laws apart
    assert F == pytest.approx(expected, rel=0.01)


def test_translation_in_plane_keeps_fy_and_torque_is_r_cross_f(sphere):
    model = EFContactModel(sphere, flat_grid(24.0, 72), EFParameters())
    F0 = model.loads([0.0, R_MM - D_MM, 0.0, 0.0, 0.0, 0.0])
    for x0, z0 in ((3.7, 0.0), (0.0, -5.2), (-6.1, 4.3)):
        F = model.loads([x0, R_MM - D_MM, z0, 0.0, 0.0, 0.0])
        assert F[1] == pytest.approx(F0[1], rel=0.005)
        expected_T = np.cross([x0, 0.0, z0], F[:3])  # force acts through the patch centre
        np.testing.assert_allclose(F[3:], expected_T, rtol=0, atol=0.002 * F[1] * np.hypot(x0, z0))


def test_rotation_about_femoral_origin(sphere):
    """A sphere whose centre is off the femoral origin, placed by a rotated pose, loads the layer
    exactly as the same sphere placed by translation alone."""
    centre_f = np.array([4.0, 20.0, -3.0])
    offset_sphere = sphere.copy()
    offset_sphere.apply_translation(centre_f)
    model = EFContactModel(offset_sphere, flat_grid(16.0, 48), EFParameters())
    target = np.array([1.5, R_MM - D_MM, -2.0])  # sphere centre in the insert frame
    rot = (7.0, -12.0, 25.0)
    p = target - pose_rotation(*rot) @ centre_f
    F_rot = model.loads([*p, *rot])
    F_tr = model.loads([*(target - centre_f), 0.0, 0.0, 0.0])
    np.testing.assert_allclose(F_rot, F_tr, rtol=0, atol=0.003 * F_tr[1] * 10.0)
    assert F_rot[1] == pytest.approx(sphere_force_linear(EFParameters(), R_MM, D_MM), rel=0.01)


def test_compartments_split_and_sum(sphere):
    model = EFContactModel(sphere, flat_grid(12.0, 36), EFParameters())
    centred = model.evaluate([0.0, R_MM - D_MM, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(centred.compartment_loads.sum(axis=0), centred.loads, atol=1e-9)
    assert centred.compartment_loads[MEDIAL, 1] == pytest.approx(centred.compartment_loads[LATERAL, 1], rel=1e-3)
    lateral = model.evaluate([0.0, R_MM - D_MM, 4.5, 0.0, 0.0, 0.0])  # patch radius 3.1 mm
    assert lateral.compartment_loads[MEDIAL, 1] == 0.0 and lateral.compartment_loads[LATERAL, 1] > 0


@pytest.mark.parametrize("quadrature", ["centre", "linear"])
def test_grid_refinement_converges(sphere, quadrature):
    """RMS error over random in-plane offsets (so patch/grid alignment does not decide) falls
    with every doubling of the grid, down to what is left of the mesh's own bias."""
    params = EFParameters(quadrature=quadrature)
    expected = sphere_force_linear(params, R_MM, D_MM)
    offsets = np.random.default_rng(1).uniform(-0.5, 0.5, (6, 2))
    errors = []
    for n in (4, 8, 16, 32):
        model = EFContactModel(sphere, flat_grid(8.0, n), params)
        e = [model.loads([ox, R_MM - D_MM, oz, 0, 0, 0])[1] / expected - 1 for ox, oz in offsets]
        errors.append(float(np.sqrt(np.mean(np.square(e)))))
    assert all(a > b or b < 1e-3 for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 0.002


def test_rays_in_the_femoral_frame_are_the_rotated_insert_rays():
    """The compiled ray transform is (o - q) R and n R in float64, rounded once to float32;
    and the rays it gives, mapped back by the pose, are the insert-frame rays."""
    rng = np.random.default_rng(3)
    origins = rng.uniform(-30.0, 30.0, (57, 3))
    normals = rng.normal(size=(57, 3))
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    R = pose_rotation(4.0, -7.0, 38.0)
    q = np.array([1.5, -2.0, 0.7])
    o32, d32 = _femoral_rays(R, q, origins, normals)
    assert o32.dtype == d32.dtype == np.float32 and o32.shape == d32.shape == (57, 3)
    np.testing.assert_array_equal(o32, ((origins - q) @ R).astype(np.float32))
    np.testing.assert_array_equal(d32, (normals @ R).astype(np.float32))
    np.testing.assert_allclose(o32.astype(float) @ R.T + q, origins, atol=1e-5)
    np.testing.assert_allclose(d32.astype(float) @ R.T, normals, atol=1e-6)


def test_no_contact_and_look_back(sphere):
    model = EFContactModel(sphere, flat_grid(8.0, 16), EFParameters())
    clear = model.evaluate([0.0, R_MM + 0.01, 0.0, 0.0, 0.0, 0.0])
    assert np.all(clear.loads == 0) and clear.n_in_contact == 0 and clear.max_pressure_mpa == 0
    # a short look-back: elements deeper than it are measured by the second ray (along -n from
    # the ray origin), so the ratio is the true D / h, and the loads hardly change
    short = EFContactModel(sphere, flat_grid(8.0, 32), EFParameters(lookback_mm=0.2))
    full = EFContactModel(sphere, flat_grid(8.0, 32), EFParameters())
    pose = [0.0, R_MM - D_MM, 0.0, 0.0, 0.0, 0.0]
    st = short.evaluate(pose)
    assert st.n_past_lookback > 0
    assert st.max_penetration_ratio == pytest.approx(D_MM / 8.0, rel=0.01)
    assert short.max_penetration_ratio(pose) == st.max_penetration_ratio
    np.testing.assert_allclose(short.loads(pose)[1], full.loads(pose)[1], rtol=0.01)


def test_past_look_back_is_flagged():
    """Penetration deeper than the look-back distance L is found by the second ray and flagged."""
    # An open cap (like a femoral contact surface) pushed 1.5 mm into a layer with L = 1 mm:
    # the central rays start above the cap and see nothing; the rays back from their origins
    # find it 0.5 mm below.
    cap = trimesh.creation.icosphere(subdivisions=5, radius=R_MM)
    cap.update_faces(cap.triangles_center[:, 1] < -R_MM + 3.0)  # lowest 3 mm of the sphere
    cap.remove_unreferenced_vertices()
    model = EFContactModel(cap, flat_grid(8.0, 32), EFParameters(lookback_mm=1.0))
    st = model.evaluate([0.0, R_MM - 1.5, 0.0, 0.0, 0.0, 0.0])
    assert st.n_past_lookback > 0
    assert st.max_penetration_ratio == pytest.approx(1.5 / 8.0, rel=0.01)
    # A closed body whose far side lies within L: rays from inside it meet a face from behind,
    # and the rays back find its bottom.
    small = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    tiny = EFContactModel(small, flat_grid(2.0, 20), EFParameters(lookback_mm=1.0))
    shallow = tiny.evaluate([0.0, 0.2, 0.0, 0.0, 0.0, 0.0])
    assert shallow.n_past_lookback == 0 and shallow.n_in_contact > 0
    deep = tiny.evaluate([0.0, -1.0, 0.0, 0.0, 0.0, 0.0])  # centre at the ray origins' depth
    assert deep.n_past_lookback > 0 and deep.max_penetration_ratio == pytest.approx(1.3 / 8.0, rel=0.02)


def test_loads_never_fall_as_the_femur_goes_deeper():
    """Issue 11: on the built-in implant (h = 8 mm) Fy was 2.7 MN at yt = -8, 26 kN at -20 and 0
    at -50, with the ratio 0.0000. Now Fy grows with depth until the layer is reached, and from
    there on every pose is refused with the ratio (which keeps growing) - for loads; evaluate
    reports it."""
    from kneesim.contact.base import LayerPenetrationError
    from kneesim.contact.spec import ContactSpec, build_contact_model

    model = build_contact_model(ContactSpec(grid=(15, 9)))
    fy, ratios, refused = [], [], []
    for yt in (0.0, -0.05, -0.1, -0.5, -2.0, -5.0, -7.0, -8.5, -12.0, -20.0, -50.0, -200.0):
        pose = [0.0, yt, 0.0, 0.0, 0.0, 0.0]
        ratios.append(model.evaluate(pose).max_penetration_ratio)
        try:
            fy.append(model.loads(pose)[1])
        except LayerPenetrationError as exc:
            refused.append(yt)
            assert exc.ratio == pytest.approx(ratios[-1]) and exc.ratio >= 1.0
            assert "through the elastic layer" in str(exc)
    assert np.all(np.diff(fy) > 0) and fy[0] >= 0.0
    assert np.all(np.diff(ratios) > 0)  # the ratio never drops back as it did (0.999, then 0)
    assert refused == [-8.5, -12.0, -20.0, -50.0, -200.0]
    assert ratios[-1] > 20.0  # 200 mm deep: the true depth, ~200 / 8
    # a layer too thin for any contact: refused, not 1.2e11 N with ratio 0
    thin = build_contact_model(ContactSpec(grid=(15, 9), ef={"thickness_mm": 1e-9}))
    with pytest.raises(LayerPenetrationError):
        thin.loads([0.0, -0.1, 0.0, 0.0, 0.0, 0.0])


@pytest.mark.parametrize(
    "pose, match",
    [
        ([0, 0, 0, 0, np.nan, 0], "yr"),
        ([0, 0, 0, 0, 0], r"shape \(5,\)"),
        (np.zeros((2, 6)), "shape"),
        ("abc", "6 numbers"),
        ([0, np.inf, 0, 0, 0, 0], "yt"),
    ],
)
def test_bad_pose_rejected(sphere, pose, match):
    model = EFContactModel(sphere, flat_grid(4.0, 4), EFParameters())
    with pytest.raises(PoseError, match=match):
        model.loads(pose)
    with pytest.raises(PoseError, match=match):
        model.evaluate(pose)


def test_bad_grid_rejected(sphere):
    g = flat_grid(4.0, 4)
    bad = ElementGrid(g.centers, 2 * g.normals, g.areas, g.compartment, g.shape)
    with pytest.raises(ValueError, match="unit"):
        EFContactModel(sphere, bad)
    bad = ElementGrid(g.centers, g.normals, -g.areas, g.compartment, g.shape)
    with pytest.raises(ValueError, match="areas"):
        EFContactModel(sphere, bad)


def test_pickle_round_trip(sphere):
    model = EFContactModel(sphere, flat_grid(8.0, 16), EFParameters(law="nonlinear"))
    clone = pickle.loads(pickle.dumps(model))
    pose = [0.3, R_MM - D_MM, -0.2, 1.0, 2.0, 3.0]
    np.testing.assert_array_equal(clone.loads(pose), model.loads(pose))


# --- implants (need the geometry package) -------------------------------------------------


@pytest.fixture(scope="module")
def builtin_model():
    from kneesim.geometry import parametric

    implant = parametric.builtin_implant()
    return EFContactModel.from_implant(implant, grid_shape=(63, 35))


def test_a_worn_copy_shares_the_femur_and_equals_a_model_built_worn(builtin_model):
    """worn() reuses the femur's scene and frames (wear changes only the insert) and gives the
    loads of a model built from scratch with the same wear, bit for bit; wear lowers them."""
    m = builtin_model
    depth = 0.02 * np.exp(-((m.grid.centers[:, 0] / 8.0) ** 2))  # mm, a worn band around x = 0
    worn = m.worn(depth)
    fresh = EFContactModel(m.femoral, m.grid, m.params, depth)
    assert worn._femoral_surface is m._femoral_surface
    assert fresh._femoral_surface is not m._femoral_surface
    for pose in ([0.3, -0.1, 0.1, 0.05, -1.0, 0.0], [5.3, -2.878, -0.34, 0.085, -3.0, 18.74]):
        np.testing.assert_array_equal(worn.loads(pose), fresh.loads(pose))
        assert worn.loads(pose)[1] < m.loads(pose)[1]
    assert pickle.loads(pickle.dumps(worn)).loads([0.0, -0.15, 0.0, 0.0, 0.0, 0.0])[1] == worn.loads(
        [0.0, -0.15, 0.0, 0.0, 0.0, 0.0])[1]


def test_builtin_pure_compression_symmetric(builtin_model):
    prev = 0.0
    for yt in (-0.05, -0.1, -0.2, -0.3):
        st = builtin_model.evaluate([0.0, yt, 0.0, 0.0, 0.0, 0.0])
        F = st.loads
        assert F[1] > prev  # Fy grows with compression
        prev = F[1]
        med, lat = st.compartment_loads[MEDIAL], st.compartment_loads[LATERAL]
        assert med[1] > 0 and lat[1] > 0
        assert med[1] == pytest.approx(lat[1], rel=0.01)
        assert abs(F[2]) < 0.005 * F[1]  # Fz
        arm = 25.0  # mm, of the order of the condyle half-spacing: torque scale
        assert abs(F[3]) < 0.005 * F[1] * arm  # Tx
        assert abs(F[4]) < 0.005 * F[1] * arm  # Ty
    assert builtin_model.loads(np.zeros(6))[1] < 0.02 * prev  # pose zero just touches


def test_real_implant_loads_and_seats(dm_dir):
    from conftest import DM_AXES
    from kneesim.geometry.mesh_io import load_implant

    implant = load_implant(
        dm_dir / "femoral_component_contact.stl", dm_dir / "tibial_insert_contact.stl", units="m", seat=True,
        axes=DM_AXES,
    )
    model = EFContactModel.from_implant(implant, grid_shape=(63, 35))
    assert model.loads(np.zeros(6))[1] < 100.0  # seated: (nearly) just touching
    st = model.evaluate([0.0, -0.05, 0.0, 0.0, 0.0, 0.0])  # a conforming insert: ~1.5 kN
    assert 100.0 < st.loads[1] < 5000.0, st.loads
    assert st.compartment_loads[MEDIAL, 1] > 0.1 * st.loads[1]
    assert st.compartment_loads[LATERAL, 1] > 0.1 * st.loads[1]



# --- element quadrature ----------------------------------------------------------------------


def test_element_pressure_is_the_exact_mean_of_a_linear_field():
    """Against a fine midpoint average over the element (any sign of the centre penetration)."""
    from kneesim.contact.laws import element_pressure_mpa

    K, h = 2000.0, 8.0
    xi = (np.arange(800) + 0.5) / 400.0 - 1.0
    X, Z = np.meshgrid(xi, xi)
    cases = [(0.1, 0.3, 0.2), (-0.1, 0.3, -0.2), (0.05, 0.3, 1e-9), (0.02, 0.0, 0.05), (0.6, 0.3, 0.2), (-0.6, 0.3, 0.2)]
    for dc, a, b in cases:
        d = np.maximum(dc + a * X + b * Z, 0.0)
        lin = element_pressure_mpa(np.array([dc]), np.array([a]), np.array([b]), K, h, "linear")[0]
        assert lin == pytest.approx(K * d.mean() / h, rel=1e-5, abs=1e-9)
        nonlin = element_pressure_mpa(np.array([dc]), np.array([a]), np.array([b]), K, h, "nonlinear")[0]
        expected = pressure_mpa(d, K, h, "nonlinear").mean()
        assert nonlin == pytest.approx(expected, rel=5e-4, abs=1e-9)  # exact to 2nd order in d/h
    # no slope: the centre value
    dc = np.array([-0.1, 0.0, 0.3])
    np.testing.assert_allclose(element_pressure_mpa(dc, 0 * dc, 0 * dc, K, h, "nonlinear"),
                               pressure_mpa(dc, K, h, "nonlinear"))


def test_linear_quadrature_is_more_accurate_on_a_coarse_grid(sphere):
    params = EFParameters()
    expected = sphere_force_linear(params, R_MM, D_MM)
    offsets = np.random.default_rng(2).uniform(-0.5, 0.5, (8, 2))
    rms = {}
    for quadrature in ("centre", "linear"):
        model = EFContactModel(sphere, flat_grid(8.0, 8), EFParameters(quadrature=quadrature))
        e = [model.loads([ox, R_MM - D_MM, oz, 0, 0, 0])[1] / expected - 1 for ox, oz in offsets]
        rms[quadrature] = float(np.sqrt(np.mean(np.square(e))))
    assert rms["linear"] < 0.3 * rms["centre"], rms


def _with_fy(model, pose, target_n):
    """``pose`` (6,) with yt (mm) set by bisection so that Fy = ``target_n`` (N)."""
    pose = np.array(pose, dtype=float)
    lo, hi = -5.0, 5.0
    for _ in range(40):
        pose[1] = 0.5 * (lo + hi)
        lo, hi = (pose[1], hi) if model.loads(pose)[1] > target_n else (lo, pose[1])
    return pose


@pytest.fixture(scope="module")
def builtin_pair():
    """Built-in implant at 63 x 35 with each quadrature."""
    from kneesim.geometry import parametric

    implant = parametric.builtin_implant()
    return {q: EFContactModel.from_implant(implant, (63, 35), EFParameters(quadrature=q)) for q in ("centre", "linear")}


def test_linear_quadrature_loads_are_smoother_along_a_path(builtin_pair):
    """Along fine loaded sweeps (ML shift; varus-valgus + flexion + AP), the grid noise - the
    deviation from a smooth fit, and the RMS second difference - of Tx and Fy drops."""
    base = _with_fy(builtin_pair["centre"], [0.5, 0.0, 0.2, 0.5, 2.0, 15.0], 2000.0)
    s = np.linspace(0.0, 1.0, 401)
    for step in ([0, 0, 1.0, 0, 0, 0], [0.5, 0, 0.2, 0.3, 1.0, 1.0]):
        path = base + np.outer(s, step)
        noise, d2 = {}, {}
        for q, model in builtin_pair.items():
            L = np.array([model.loads(p) for p in path])
            assert L[:, 1].min() > 500.0  # loaded all along
            noise[q] = [np.std(L[:, j] - np.polyval(np.polyfit(s, L[:, j], 5), s)) for j in (1, 3)]
            d2[q] = [np.sqrt(np.mean(np.diff(L[:, j], 2) ** 2)) for j in (1, 3)]
        for j in range(2):
            assert noise["linear"][j] < 0.4 * noise["centre"][j], (step, noise)
            assert d2["linear"][j] < 0.8 * d2["centre"][j], (step, d2)


def test_linear_quadrature_converges_faster_with_the_grid(builtin_pair):
    """63 x 35 against 127 x 71 (same quadrature) at random poses loaded to 2 kN."""
    from kneesim.geometry import parametric

    implant = parametric.builtin_implant()
    rng = np.random.default_rng(5)
    poses = np.column_stack([rng.uniform(-3, 3, 6), np.zeros(6), rng.uniform(-1, 1, 6),
                             rng.uniform(-1, 1, 6), rng.uniform(-5, 5, 6), rng.uniform(0, 40, 6)])
    err = {}
    for q, coarse in builtin_pair.items():
        fine = EFContactModel.from_implant(implant, (127, 71), EFParameters(quadrature=q))
        diff = np.array([coarse.loads(p) - fine.loads(p) for p in (_with_fy(fine, p, 2000.0) for p in poses)])
        err[q] = np.sqrt(np.mean(diff**2, axis=0))
    assert err["linear"][1] < 0.5 * err["centre"][1], err  # Fy (N)
    assert err["linear"][3] < 0.35 * err["centre"][3], err  # Tx (N mm)


def test_bad_quadrature_rejected():
    with pytest.raises(ValueError, match="quadrature"):
        EFParameters(quadrature="gauss")


def test_a_contact_recipe_holds_every_default_so_fingerprints_see_them():
    """ContactSpec.ef and a builtin ImplantSpec.params are resolved to every field: a recipe
    that names a default and one that leaves it out are the same recipe (same key, hence the
    same stores), and a different value is a different one."""
    from dataclasses import asdict

    from kneesim.contact.spec import ContactSpec, ImplantSpec
    from kneesim.geometry.parametric import ParametricImplant

    plain = ContactSpec()
    assert plain.ef == asdict(EFParameters()) and plain.implant.params == asdict(ParametricImplant())
    named = ContactSpec(ef={"modulus_mpa": EFParameters().modulus_mpa},
                        implant=ImplantSpec(params={"condyle_spacing_mm": ParametricImplant().condyle_spacing_mm}))
    assert named == plain and named.key() == plain.key()
    assert ContactSpec.from_dict(json.loads(plain.key())) == plain
    assert ContactSpec(ef={"thickness_mm": 7.0}).key() != plain.key()
    with pytest.raises(ValueError, match="ContactSpec.ef: .*modulus"):
        ContactSpec(ef={"modulus": 500.0})
    with pytest.raises(ValueError, match="ImplantSpec.params"):
        ImplantSpec(params={"spacing": 1.0})
    assert ImplantSpec(kind="files", femoral="f.stl", insert="i.stl").params == {}  # files: nothing to resolve


def _largest_jump(model, pose_at, s, component: int, candidates: int = 4) -> float:
    """The largest step of load ``component`` left after bisecting each of the ``candidates``
    largest changes along ``pose_at(s)`` down to a ~1e-13 mm interval: zero for loads continuous
    in the pose, the jump itself where they are not."""
    L = np.array([model.loads(pose_at(x))[component] for x in s])
    out = 0.0
    for k in np.argsort(-np.abs(np.diff(L)))[:candidates]:
        a, b, la, lb = s[k], s[k + 1], L[k], L[k + 1]
        for _ in range(45):
            c = 0.5 * (a + b)
            lc = model.loads(pose_at(c))[component]
            a, b, la, lb = (a, c, la, lc) if abs(lc - la) > abs(lc - lb) else (c, b, lc, lb)
        out = max(out, abs(lb - la))
    return out


def test_loads_are_continuous_as_rays_cross_femoral_facet_edges():
    """A coarse faceted sphere (1.5 mm edges, the scale of real STL exports) slid over a coarse
    grid: with per-vertex normal gradients no load jumps; with each facet's own (the
    pre-session-9 term) the element's mean penetration, hence Fy, steps at facet edges."""
    sph = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    grid = grid_module.flat_grid(12.0, 12.0, (8, 4))
    s = np.linspace(0.0, 1.5, 301)

    def pose_at(x):
        return [x, 9.9, 0.3 * x, 0.0, 0.0, 0.0]

    jump = {mode: _largest_jump(EFContactModel(sph, grid, EFParameters(surface=mode)), pose_at, s, 1)
            for mode in ("smooth", "facets")}
    assert jump["smooth"] < 1e-6, jump
    assert jump["facets"] > 0.05, jump  # the check sees a jump where there is one


def test_vertex_normal_gradient_is_the_sphere_curvature():
    """On a sphere the normal's gradient is (I - n n^T) / R: each vertex's G maps a tangent t
    to t / R (within the faceting error of a 1.5 mm-edge icosphere)."""
    from kneesim.geometry.phong import normal_gradients

    R = 10.0
    sph = trimesh.creation.icosphere(subdivisions=3, radius=R)
    model = EFContactModel(sph, flat_grid(4.0, 4), EFParameters())
    n = model._vert_n
    t = np.cross(n, np.random.default_rng(0).normal(size=n.shape))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    G = model._normal_grad
    assert G.shape == (len(n), 3, 3)
    err = np.linalg.norm(np.einsum("vjm,vm->vj", G, t) - t / R, axis=1) * R
    assert np.max(err) < 0.05, np.max(err)
    facet = normal_gradients(model._faces, n, model._tri_e, model._tri_gram_inv,
                              np.ones(len(model._faces)), per_vertex=False)
    assert facet.shape == (len(model._faces), 3, 3)


def test_bad_surface_rejected():
    with pytest.raises(ValueError, match="surface"):
        EFParameters(surface="phong")


def test_a_coarse_faceted_sphere_gives_the_smooth_sphere_closed_form():
    """An icosphere of 1.5 mm edges (R = 10 mm) 0.4 mm into the layer: the flat facets' chords
    lie up to h^2/8R = 0.03 mm inside the sphere and lose ~14 % of the force; their Phong
    surface (``surface="smooth"``) gives the closed form of the true sphere."""
    params = EFParameters()
    expected = sphere_force_linear(params, 10.0, 0.4)
    sph = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    grid = grid_module.flat_grid(12.0, 12.0, (48, 24))
    for quadrature in ("linear", "centre"):  # the two ray paths (compiled loop, numpy)
        got = {}
        for mode in ("smooth", "facets"):
            model = EFContactModel(sph, grid, EFParameters(surface=mode, quadrature=quadrature))
            got[mode] = np.array([model.loads([x, 9.6, 0.7 * x, 0, 0, 0])[1] for x in np.linspace(0, 1, 5)])
        assert np.max(np.abs(got["smooth"] / expected - 1)) < 0.003, (quadrature, got)
        assert np.mean(got["facets"]) < 0.9 * expected, (quadrature, got)
