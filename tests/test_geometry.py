"""Geometry: parametric implant, STL loading/repair, seating, element grids."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from kneesim.geometry.grid import LATERAL, MEDIAL, build_grid, flat_grid
from kneesim.geometry.mesh_io import (
    MeshError,
    MeshRepairWarning,
    export_implant_stl,
    export_stl,
    load_implant,
    load_mesh,
)
from kneesim.geometry.parametric import (
    ParametricImplant,
    builtin_implant,
    femoral_signed_distance_mm,
    insert_height_mm,
)
from kneesim.geometry.pose import pose_rotation
from kneesim.geometry.seating import seat_implant

P = ParametricImplant()


@pytest.fixture(scope="module")
def implant():
    return builtin_implant(P)


def _sorted_rows(v):
    return v[np.lexsort(v.T[::-1])]


def _vertical_gap(femoral, insert, x, z):
    """Femur-bottom minus insert-top height (mm) at (x, z); NaN where either ray misses."""
    up = np.tile([0.0, 1.0, 0.0], (len(x), 1))
    below = np.stack([x, np.full(len(x), -1e3), z], 1)
    above = np.stack([x, np.full(len(x), 1e3), z], 1)
    hf = np.full(len(x), np.nan)
    hi = np.full(len(x), np.nan)
    loc, ray, _ = femoral.ray.intersects_location(below, up, multiple_hits=False)
    hf[ray] = loc[:, 1]
    loc, ray, _ = insert.ray.intersects_location(above, -up, multiple_hits=False)
    hi[ray] = loc[:, 1]
    return hf - hi


def _random_surface_points(mesh, rng):
    w = rng.dirichlet([1.0, 1.0, 1.0], size=len(mesh.faces))
    return np.einsum("fv,fvc->fc", w, mesh.triangles)


# --- parametric implant ---------------------------------------------------------------------


def test_builtin_is_exactly_mirror_symmetric(implant):
    for mesh in (implant.femoral, implant.insert):
        v = np.asarray(mesh.vertices)
        np.testing.assert_array_equal(_sorted_rows(v), _sorted_rows(v * [1.0, 1.0, -1.0]))
        # each triangle's mirror image is a triangle of the mesh, with the mirrored normal
        c, n = mesh.triangles_center, mesh.face_normals
        dist, idx = cKDTree(c).query(c * [1.0, 1.0, -1.0])
        assert dist.max() < 1e-12
        np.testing.assert_allclose(n[idx], n * [1.0, 1.0, -1.0], atol=1e-12)


def test_builtin_seated_at_pose_zero(implant):
    f, i = implant.femoral, implant.insert
    low = P.lowest_point_mm
    for side in (-1.0, 1.0):
        fv = f.vertices[np.sign(f.vertices[:, 2]) == side]
        iv = i.vertices[np.sign(i.vertices[:, 2]) == side]
        fl, il = fv[np.argmin(fv[:, 1])], iv[np.argmin(iv[:, 1])]
        np.testing.assert_array_equal(fl, il)  # lowest femoral point IS the lowest dish point
        np.testing.assert_allclose(fl, [low[0], low[1], side * 0.5 * P.condyle_spacing_mm], atol=1e-12)
    # nowhere below the insert: vertical gaps over both condyles are >= 0, ~0 near the bottoms
    x, z = np.meshgrid(np.linspace(-15, 37, 131), np.linspace(-40, 40, 201), indexing="ij")
    gap = _vertical_gap(f, i, x.ravel(), z.ravel())
    ok = ~np.isnan(gap)
    assert ok.sum() > 0.2 * gap.size
    assert gap[ok].min() >= -1e-9
    for side in (-1.0, 1.0):
        assert gap[ok & (np.sign(z.ravel()) == side)].min() < 2e-3


def test_builtin_dimensions_match_parameters(implant):
    f, i = implant.femoral, implant.insert
    # every femoral vertex is on the analytic condyle surfaces
    assert np.abs(femoral_signed_distance_mm(P, f.vertices)).max() < 1e-9
    # posterior arc is centred on the flexion axis (the femoral origin): on the centre planes
    centre_plane = np.isclose(np.abs(f.vertices[:, 2]), 0.5 * P.condyle_spacing_mm)
    v = f.vertices[centre_plane]
    theta = np.degrees(np.arctan2(-v[:, 0], -v[:, 1]))
    post = theta > P.femoral_junction_angle_deg + 1
    np.testing.assert_allclose(np.hypot(v[post, 0], v[post, 1]), P.femoral_posterior_radius_mm, rtol=1e-12)
    # distal arc: circle fit through centre-plane vertices near the bottom
    dist = (np.hypot(v[:, 0] - P.distal_centre_mm[0], v[:, 1] - P.distal_centre_mm[1]))
    near = v[:, 1] < P.lowest_point_mm[1] + 3.0
    np.testing.assert_allclose(dist[near], P.femoral_distal_radius_mm, rtol=1e-12)
    # condyle width and frontal radius
    assert f.extents[2] == pytest.approx(P.condyle_spacing_mm + P.condyle_width_mm, rel=1e-9)
    frontal = f.vertices[np.isclose(f.vertices[:, 0], P.lowest_point_mm[0]) & (f.vertices[:, 2] < 0)]
    r = np.hypot(frontal[:, 1] - (P.lowest_point_mm[1] + P.femoral_frontal_radius_mm),
                 frontal[:, 2] + 0.5 * P.condyle_spacing_mm)
    np.testing.assert_allclose(r, P.femoral_frontal_radius_mm, rtol=1e-9)
    # insert footprint and dish radii
    assert i.extents[0] == pytest.approx(P.insert_depth_ap_mm, rel=1e-12)
    assert i.extents[2] == pytest.approx(P.insert_width_ml_mm, rel=1e-12)
    x0, y0 = P.lowest_point_mm
    dx = 10.0
    rise = float(insert_height_mm(P, x0 + dx, -26.0) - y0)
    assert (dx * dx + rise * rise) / (2 * rise) == pytest.approx(P.insert_sagittal_radius_mm, rel=1e-9)
    dz = 5.0
    rise = float(insert_height_mm(P, x0, -26.0 + dz) - y0)
    assert (dz * dz + rise * rise) / (2 * rise) == pytest.approx(P.insert_frontal_radius_mm, rel=1e-9)
    # every insert vertex is on the analytic height field
    np.testing.assert_allclose(i.vertices[:, 1], insert_height_mm(P, i.vertices[:, 0], i.vertices[:, 2]), atol=1e-12)


def test_faceting_error_far_below_10_microns(implant):
    rng = np.random.default_rng(1)
    q = _random_surface_points(implant.femoral, rng)
    ang = np.degrees(np.arctan2(-q[:, 0], -q[:, 1]))
    contact = (ang > -15) & (ang < 105)
    err_f = np.abs(femoral_signed_distance_mm(P, q[contact])).max()
    q = _random_surface_points(implant.insert, rng)
    dish = np.abs(np.abs(q[:, 2]) - 0.5 * P.condyle_spacing_mm) < P.condyle_width_mm / 2
    err_i = np.abs(q[dish, 1] - insert_height_mm(P, q[dish, 0], q[dish, 2])).max()
    assert 0 < err_f < 2e-3  # measured 1.0e-3 mm at 0.3 mm spacing
    assert 0 < err_i < 2e-3  # measured 0.75e-3 mm
    # and it is faceting: halving the spacing divides it by ~4
    fine = ParametricImplant(femoral_spacing_mm=0.6)
    q = _random_surface_points(builtin_implant(fine).femoral, rng)
    ang = np.degrees(np.arctan2(-q[:, 0], -q[:, 1]))
    coarse_err = np.abs(femoral_signed_distance_mm(fine, q[(ang > -15) & (ang < 105)])).max()
    assert 3.0 < coarse_err / err_f < 5.0


def test_builtin_normals_outward(implant):
    f = implant.femoral
    c, n = f.triangles_center, f.face_normals
    grad = (femoral_signed_distance_mm(P, c + 1e-4 * n) - femoral_signed_distance_mm(P, c - 1e-4 * n)) / 2e-4
    assert grad.min() > 0.999  # face normals point out of the femoral material
    assert implant.insert.face_normals[:, 1].min() > 0.0  # insert faces up toward the femur
    assert f.is_winding_consistent and implant.insert.is_winding_consistent


@pytest.mark.parametrize("zr", [-5.0, 0.0, 30.0, 60.0, 90.0])
def test_femur_covers_hyperextension_to_90_deg(implant, zr):
    # flexed by zr, the lowest femoral point is where the J-curve's normal points straight down
    v = implant.femoral.vertices @ pose_rotation(0.0, 0.0, zr).T
    if zr >= P.femoral_junction_angle_deg:
        expected = -P.femoral_posterior_radius_mm  # posterior arc is centred on the flexion axis
    else:
        cd = pose_rotation(0.0, 0.0, zr)[:2, :2] @ P.distal_centre_mm
        expected = cd[1] - P.femoral_distal_radius_mm
    assert v[:, 1].min() == pytest.approx(expected, abs=2e-3)


def test_parameters_are_validated():
    with pytest.raises(ValueError, match="femoral_distal_radius_mm"):
        ParametricImplant(femoral_distal_radius_mm=15.0)
    with pytest.raises(ValueError, match="insert_width_ml_mm"):
        ParametricImplant(insert_width_ml_mm=-1.0)
    with pytest.raises(ValueError, match="condyle_width_mm"):
        ParametricImplant(condyle_width_mm=60.0)


# --- STL I/O ----------------------------------------------------------------------------------


def test_stl_round_trip(implant, tmp_path):
    fpath, ipath = export_implant_stl(implant, tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", MeshRepairWarning)  # nothing to repair
        loaded = load_implant(fpath, ipath, units="mm")
    np.testing.assert_allclose(loaded.femoral.bounds, implant.femoral.bounds, atol=1e-5)
    np.testing.assert_allclose(loaded.insert.bounds, implant.insert.bounds, atol=1e-5)
    assert len(loaded.femoral.faces) == len(implant.femoral.faces)
    assert loaded.split_z_mm is None and np.all(loaded.seat_offset_mm == 0)
    # metres in, mm out
    m = implant.insert.copy()
    m.apply_scale(1e-3)
    export_stl(m, tmp_path / "ins_m.stl")
    np.testing.assert_allclose(load_mesh(tmp_path / "ins_m.stl", "m", "insert").bounds, implant.insert.bounds, atol=1e-4)


def test_mirror_of_symmetric_implant_is_itself(implant, tmp_path):
    fpath, ipath = export_implant_stl(implant, tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", MeshRepairWarning)
        mirrored = load_implant(fpath, ipath, units="mm", mirror=True)
    for a, b in ((mirrored.femoral, implant.femoral), (mirrored.insert, implant.insert)):
        assert len(a.vertices) == len(b.vertices)
        assert cKDTree(b.vertices).query(a.vertices)[0].max() < 1e-5  # STL stores float32
    assert mirrored.insert.face_normals[:, 1].min() > 0


def test_missing_garbage_and_empty_files(tmp_path):
    with pytest.raises(MeshError, match="does not exist"):
        load_mesh(tmp_path / "nope.stl", "mm", "femoral")
    (tmp_path / "garbage.stl").write_bytes(b"\x00\x17 definitely not a mesh " * 40)
    with pytest.raises(MeshError, match="garbage.stl.*not an STL"):
        load_mesh(tmp_path / "garbage.stl", "mm", "femoral")
    (tmp_path / "zero.stl").write_bytes(b"")
    with pytest.raises(MeshError, match="empty"):
        load_mesh(tmp_path / "zero.stl", "mm", "insert")
    (tmp_path / "nofaces.stl").write_text("solid empty\nendsolid empty\n")
    with pytest.raises(MeshError, match="nofaces.stl.*no triangles"):
        load_mesh(tmp_path / "nofaces.stl", "mm", "insert")
    with pytest.raises(MeshError, match="units"):
        load_mesh(tmp_path / "nofaces.stl", "inch", "insert")


def _write(tmp_path, name, vertices, faces):
    path = tmp_path / name
    trimesh.Trimesh(vertices, faces, process=False).export(str(path))
    return path


def test_nan_vertex_rejected(implant, tmp_path):
    v = implant.insert.vertices.copy()
    v[100] = np.nan
    path = _write(tmp_path, "nan.stl", v, implant.insert.faces)
    with pytest.raises(MeshError, match="nan.stl.*NaN"):
        load_mesh(path, "mm", "insert")


def test_inverted_normals_repaired_mixed_rejected(implant, tmp_path):
    f = implant.femoral
    path = _write(tmp_path, "inv.stl", f.vertices, f.faces[:, ::-1])
    with pytest.warns(MeshRepairWarning, match="inverted"):
        m = load_mesh(path, "mm", "femoral")
    low = m.triangles_center[:, 1] < m.bounds[0, 1] + 2.0
    assert (m.face_normals[low, 1] < 0).all()
    assert any("inverted" in note for note in m.metadata["kneesim_repairs"])
    # one condyle flipped: each body consistent, orientation mixed
    faces = f.faces.copy()
    medial = f.vertices[faces[:, 0], 2] < 0
    faces[medial] = faces[medial][:, ::-1]
    with pytest.raises(MeshError, match="mixed normal orientation"):
        load_mesh(_write(tmp_path, "mixed.stl", f.vertices, faces), "mm", "femoral")
    # a patch flipped inside one sheet: winding inconsistent
    faces = implant.insert.faces.copy()
    patch = np.abs(implant.insert.triangles_center[:, 0] - 10.0) < 3.0
    faces[patch] = faces[patch][:, ::-1]
    with pytest.raises(MeshError, match="winding is inconsistent"):
        load_mesh(_write(tmp_path, "patch.stl", implant.insert.vertices, faces), "mm", "insert")
    # inverted insert sheet is repaired to face +y
    with pytest.warns(MeshRepairWarning):
        m = load_mesh(_write(tmp_path, "inv_ins.stl", implant.insert.vertices, implant.insert.faces[:, ::-1]), "mm", "insert")
    assert m.face_normals[:, 1].min() > 0


def test_degenerate_faces_removed_or_rejected(implant, tmp_path):
    i = implant.insert
    n = len(i.vertices)
    extra = np.array([[5, 5, 6]])  # repeated corner: zero area
    line = np.array([[n, n + 1, n + 2]])  # three collinear new vertices
    v = np.concatenate([i.vertices, [[0, -20, 0], [1, -20, 0], [2, -20, 0]]])
    faces = np.concatenate([i.faces, np.repeat(extra, 3, 0), line])
    with pytest.warns(MeshRepairWarning, match="degenerate"):
        m = load_mesh(_write(tmp_path, "degen.stl", v, faces), "mm", "insert")
    assert len(m.faces) == len(i.faces)
    bad = np.concatenate([i.faces[:100], np.repeat(extra, 50, 0)])
    with pytest.raises(MeshError, match="degenerate"):
        load_mesh(_write(tmp_path, "mostly_degen.stl", i.vertices, bad), "mm", "insert")


def test_ascii_stl_with_a_non_utf8_name_reads(implant, tmp_path):
    """Issue 11: an ASCII STL whose solid name is Latin-1 failed with "No module named
    'charset_normalizer'" (trimesh's encoding guess); the geometry is ASCII and reads the same."""
    text = trimesh.exchange.stl.export_stl_ascii(implant.femoral)
    utf8 = tmp_path / "plain.stl"
    utf8.write_text(text, encoding="ascii")
    latin = tmp_path / "latin1.stl"
    latin.write_bytes(text.replace("solid", "solid fémur côté droit", 1).encode("latin-1"))
    a, b = load_mesh(utf8, "mm", "femoral"), load_mesh(latin, "mm", "femoral")
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)


def test_wrong_units_scale_detected(implant, tmp_path):
    m = implant.femoral.copy()
    m.apply_scale(1e-3)  # metres...
    path = export_stl(m, tmp_path / "fem_m.stl")
    with pytest.raises(MeshError, match="units='m'"):
        load_mesh(path, "mm", "femoral")  # ...declared as mm
    path = export_stl(implant.femoral, tmp_path / "fem_mm.stl")
    with pytest.raises(MeshError, match="units='mm'"):
        load_mesh(path, "m", "femoral")


# --- seating ----------------------------------------------------------------------------------


def test_seating_recovers_a_known_offset(implant, tmp_path):
    t = np.array([3.3, 12.1, -1.7])
    f = implant.femoral.copy()
    f.apply_translation(-t)  # femoral file frame displaced from the seated one
    res = seat_implant(f, implant.insert)
    np.testing.assert_allclose(res.offset_mm[[0, 2]], t[[0, 2]], atol=0.1)
    assert res.offset_mm[1] == pytest.approx(t[1], abs=1e-3)
    assert res.gap_mm.min() == 0.0 and res.gap_mm.max() < 1e-3  # symmetric: both sides touch
    assert res.contact_points_mm[MEDIAL, 2] < 0 < res.contact_points_mm[LATERAL, 2]
    # through load_implant: the insert is moved, the femur stays in its file frame
    fp = export_stl(f, tmp_path / "f.stl")
    ip = export_stl(implant.insert, tmp_path / "i.stl")
    seated = load_implant(fp, ip, units="mm", seat=True, split_z_mm=0.0, flexion_axis="file")
    np.testing.assert_allclose(seated.femoral.bounds, f.bounds, atol=1e-5)
    np.testing.assert_allclose(seated.insert.bounds, implant.insert.bounds - seated.seat_offset_mm, atol=1e-5)
    assert seated.split_z_mm == pytest.approx(-seated.seat_offset_mm[2])
    assert "seating" in seated.provenance
    # the default flexion axis (centre of the posterior condylar arcs) finds the built-in's origin
    auto = load_implant(fp, ip, units="mm")
    np.testing.assert_allclose(auto.femoral.bounds, implant.femoral.bounds, atol=0.02)
    assert auto.provenance["flexion_axis"]["source"] == "estimated"


def test_real_implant_loads_and_seats(dm_dir):
    from conftest import DM_AXES

    with warnings.catch_warnings():
        warnings.simplefilter("error", MeshRepairWarning)
        f = load_mesh(dm_dir / "femoral_component_contact.stl", "m", "femoral", axes=DM_AXES)
        i = load_mesh(dm_dir / "tibial_insert_contact.stl", "m", "insert", axes=DM_AXES)
    assert 60 < f.extents[2] < 90 and 60 < i.extents[2] < 90  # mm
    res = seat_implant(f, i)
    assert np.all(np.isfinite(res.offset_mm))
    assert res.gap_mm.min() == 0.0
    assert res.gap_mm.max() < 0.05  # resting on both compartments (measured ~0.003 mm)
    assert res.contact_points_mm[MEDIAL, 2] < res.report["split_z_mm"] < res.contact_points_mm[LATERAL, 2]
    with pytest.raises(MeshError, match="units='m'"):
        load_mesh(dm_dir / "femoral_component_contact.stl", "mm", "femoral")
    # seated implant: at pose zero no vertical overlap, touching on both sides
    imp = load_implant(dm_dir / "femoral_component_contact.stl", dm_dir / "tibial_insert_contact.stl", units="m",
                       seat=True, axes=DM_AXES, flexion_axis="file")
    np.testing.assert_allclose(imp.seat_offset_mm, res.offset_mm)
    g = build_grid(imp.insert, (40, 20))
    gap = _vertical_gap(imp.femoral, imp.insert, g.centers[:, 0], g.centers[:, 2])
    ok = ~np.isnan(gap)
    assert gap[ok].min() > -1e-3
    for k in (MEDIAL, LATERAL):
        assert gap[ok & (g.compartment == k)].min() < 0.1


# --- element grids ----------------------------------------------------------------------------


def test_builtin_grid(implant):
    n, m = 63, 35
    g = build_grid(implant.insert, (n, m))
    assert g.n_elements == 2 * n * m and g.shape == (n, m)  # every ray hits the built-in insert
    assert (g.compartment[: n * m] == MEDIAL).all() and (g.compartment[n * m:] == LATERAL).all()
    assert g.centers[g.compartment == MEDIAL, 2].max() < 0 < g.centers[g.compartment == LATERAL, 2].min()
    np.testing.assert_allclose(np.linalg.norm(g.normals, axis=1), 1.0, atol=1e-12)
    assert g.normals[:, 1].min() > 0
    # centres on the analytic surface; normals match the height field's
    c = g.centers
    np.testing.assert_allclose(c[:, 1], insert_height_mm(P, c[:, 0], c[:, 2]), atol=2e-3)
    e = 1e-5
    hx = (insert_height_mm(P, c[:, 0] + e, c[:, 2]) - insert_height_mm(P, c[:, 0] - e, c[:, 2])) / (2 * e)
    hz = (insert_height_mm(P, c[:, 0], c[:, 2] + e) - insert_height_mm(P, c[:, 0], c[:, 2] - e)) / (2 * e)
    exact = np.stack([-hx, np.ones_like(hx), -hz], 1)
    exact /= np.linalg.norm(exact, axis=1, keepdims=True)
    dish = np.abs(np.abs(c[:, 2]) - 26.0) < 10.0
    assert np.degrees(np.arccos(np.clip((exact * g.normals).sum(1), -1, 1)))[dish].max() < 0.05
    # areas add up to the surface area (whole footprint covered)
    assert g.areas.sum() == pytest.approx(implant.insert.area, rel=2e-3)
    # lattice order: AP index outer, ML inner
    med = c[:n * m].reshape(n, m, 3)
    assert (np.diff(med[:, :, 0], axis=0) > 0).all() and (np.diff(med[:, :, 2], axis=1) > 0).all()
    # mirror symmetry of the two compartments' grids
    lat = c[n * m:].reshape(n, m, 3)[:, ::-1]
    np.testing.assert_allclose(lat * [1, 1, -1], med, atol=1e-9)


def test_grid_on_tilted_plane_has_exact_areas():
    a, b = 0.3, -0.2  # y = a x + b z
    x, z = np.meshgrid(np.linspace(-20, 20, 9), np.linspace(-30, 30, 13), indexing="ij")
    v = np.stack([x, a * x + b * z, z], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(8), np.arange(12), indexing="ij")
    q = (i * 13 + j).ravel()
    faces = np.concatenate([np.stack([q, q + 1, q + 14], 1), np.stack([q, q + 14, q + 13], 1)])
    plane = trimesh.Trimesh(v, faces, process=False)
    assert plane.face_normals[:, 1].min() > 0
    g = build_grid(plane, (10, 6), split_z_mm=5.0)
    ny = 1 / math.sqrt(1 + a * a + b * b)
    np.testing.assert_allclose(g.normals, np.tile([-a * ny, ny, -b * ny], (g.n_elements, 1)), atol=1e-12)
    assert g.areas.sum() == pytest.approx(40 * 60 / ny, rel=1e-12)
    med = g.compartment == MEDIAL
    assert g.centers[med, 2].max() < 5.0 < g.centers[~med, 2].min()
    assert g.areas[med].sum() == pytest.approx(40 * 35 / ny, rel=1e-12)
    np.testing.assert_allclose(g.centers[:, 1], a * g.centers[:, 0] + b * g.centers[:, 2], atol=1e-9)
    with pytest.raises(ValueError, match="split_z_mm"):
        build_grid(plane, (4, 4), split_z_mm=99.0)
    with pytest.raises(ValueError, match="shape"):
        build_grid(plane, (0, 4))


def test_grid_drops_misses_on_real_insert(dm_dir):
    i = load_mesh(dm_dir / "tibial_insert_contact.stl", "m", "insert")
    g = build_grid(i, (63, 35))
    assert 0.6 * 2 * 63 * 35 < g.n_elements < 2 * 63 * 35  # its outline is not a rectangle
    assert g.normals[:, 1].min() > 0
    assert g.areas.sum() == pytest.approx(i.area, rel=0.05)  # edges of the outline cut cells


def test_flat_grid():
    g = flat_grid(10.0, 20.0, (5, 4), y_mm=1.5, center=(2.0, -3.0))
    assert g.n_elements == 40 and g.shape == (5, 4)
    assert g.areas.sum() == pytest.approx(200.0)
    np.testing.assert_array_equal(g.normals, np.tile([0.0, 1.0, 0.0], (40, 1)))
    assert (g.centers[:, 1] == 1.5).all()
    assert g.centers[g.compartment == MEDIAL, 2].max() < -3.0 < g.centers[g.compartment == LATERAL, 2].min()
    np.testing.assert_allclose(g.centers[:, [0, 2]].mean(0), [2.0, -3.0])


def test_medial_pivot_variant_has_a_conforming_medial_and_a_flat_lateral_dish():
    from kneesim.geometry.parametric import insert_height_mm, insert_mesh, variant

    p = variant("medial-pivot", insert_spacing_mm=1.0)
    x0 = p.lowest_point_mm[0]
    zc = 0.5 * p.condyle_spacing_mm
    rise = {side: insert_height_mm(p, x0 + 20.0, side * zc) - insert_height_mm(p, x0, side * zc) for side in (-1, 1)}
    # closed forms of the two sagittal circles (medial z < 0)
    assert rise[-1] == pytest.approx(40.0 - np.sqrt(40.0**2 - 400.0), abs=1e-9)
    assert rise[1] == pytest.approx(120.0 - np.sqrt(120.0**2 - 400.0), abs=1e-9)
    mesh = insert_mesh(p)
    assert mesh.is_winding_consistent and mesh.face_normals[:, 1].min() > 0.0  # one sheet facing +y
    np.testing.assert_allclose(mesh.vertices[:, 1], insert_height_mm(p, mesh.vertices[:, 0], mesh.vertices[:, 2]))
    # the blend across the central region is continuous: no step between neighbouring columns
    z = np.unique(np.round(mesh.vertices[:, 2], 9))
    h = insert_height_mm(p, x0 + 20.0, z)
    assert np.max(np.abs(np.diff(h))) < 1.0


def test_grid_centres_lie_on_the_smooth_surface_the_facets_sample():
    """A spherical dish (R = 40 mm, the ultracongruent sagittal radius) meshed at 3 mm: element
    centres on its Phong surface (build_grid's default) are within a micrometre of the sphere;
    on the flat facets they sit up to h^2/8R above it (the dish is concave)."""
    R, h = 40.0, 3.0
    u = np.arange(-18.0, 18.0 + 1e-9, h)
    X, Z = np.meshgrid(u, u, indexing="ij")
    height = lambda x, z: R - np.sqrt(R * R - x * x - z * z)  # noqa: E731
    verts = np.stack([X, height(X, Z), Z], axis=-1).reshape(-1, 3)
    n = len(u)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
    dish = trimesh.Trimesh(verts, np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)]), process=False)
    assert np.all(dish.face_normals[:, 1] > 0)  # articular side up, as build_grid expects
    err = {}
    for smooth in (True, False):
        g = build_grid(dish, shape=(16, 8), split_z_mm=0.0, margin_mm=4.0, smooth=smooth)
        c = g.centers
        err[smooth] = np.abs(c[:, 1] - height(c[:, 0], c[:, 2]))
    assert err[True].max() < 0.001, err[True].max()  # measured 0.2 µm
    assert err[False].max() > 0.03, err[False].max()  # measured 78 µm (the 4.2 mm diagonals)
