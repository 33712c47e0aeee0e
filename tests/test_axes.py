"""Mesh axes, the orientation check, the flexion axis, seating under load on any design, and the
medial/lateral outputs (issue: implant meshes as users have them)."""

import json
import warnings

import numpy as np
import pytest
import trimesh

from kneesim.contact.ef import EFContactModel, compartment_summary
from kneesim.contact.spec import ContactSpec, ImplantSpec, build_contact_model, build_implant
from kneesim.geometry.axes import AxesError, format_axes, parse_axes, proper_axes_specs
from kneesim.geometry.grid import LATERAL, MEDIAL
from kneesim.geometry.landmarks import estimate_flexion_axis
from kneesim.geometry.mesh_io import export_stl, load_implant
from kneesim.geometry.parametric import builtin_implant, variant

COARSE = {"femoral_spacing_mm": 1.0, "insert_spacing_mm": 1.0}


@pytest.fixture(scope="module")
def coarse():
    return builtin_implant(variant("cr", **COARSE))


def _write_in_file_axes(implant, spec, directory, shift=(0.0, 0.0, 0.0)):
    """The implant's meshes written as a CAD export in file axes ``spec`` would hold them
    (p_file = A^T p_kneesim), the femur displaced by ``shift`` (kneesim axes, mm)."""
    A = parse_axes(spec)
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for mesh, name, d in ((implant.femoral, "f.stl", shift), (implant.insert, "i.stl", (0.0, 0.0, 0.0))):
        m = trimesh.Trimesh((np.asarray(mesh.vertices) + d) @ A, mesh.faces, process=False)
        out.append(export_stl(m, directory / name))
    return out


def test_spec_parsing_and_errors():
    assert format_axes(parse_axes("-x,+y,-z")) == "-x,+y,-z"
    assert format_axes(parse_axes(" y, z ,x")) == "+y,+z,+x"
    np.testing.assert_array_equal(parse_axes(None), np.eye(3))
    specs = proper_axes_specs()
    assert len(specs) == len(set(specs)) == 24
    assert all(np.linalg.det(parse_axes(s)) == pytest.approx(1.0) for s in specs)
    for bad, what in (("x,y", "three"), ("x,y,w", "item 3"), ("x,x,z", "used twice"), ("+x,+y,-z", "reflection"),
                      ("++x,y,z", "item 1")):
        with pytest.raises(AxesError, match=what):
            parse_axes(bad)
    with pytest.raises(AxesError, match="--mirror"):
        parse_axes("-x,+y,+z")


def test_orientation_detected_in_all_24_axis_permutations(coarse, tmp_path):
    """Each permutation without --axes is refused with the SPEC that fits proposed; with it, the
    meshes come back exactly into kneesim's axes."""
    ref = load_implant(*_write_in_file_axes(coarse, "+x,+y,+z", tmp_path / "ref"), units="mm", flexion_axis="file")
    for k, spec in enumerate(proper_axes_specs()):
        f, i = _write_in_file_axes(coarse, spec, tmp_path / str(k))
        if spec != "+x,+y,+z":
            with pytest.raises(AxesError, match=f"--axes {spec.replace('+', '[+]')}"):
                load_implant(f, i, units="mm", flexion_axis="file")
        imp = load_implant(f, i, units="mm", axes=spec, flexion_axis="file")
        np.testing.assert_array_equal(imp.femoral.vertices, ref.femoral.vertices)
        np.testing.assert_array_equal(imp.insert.faces, ref.insert.faces)
        np.testing.assert_array_equal(imp.insert.vertices, ref.insert.vertices)
        assert imp.provenance["axes"]["detected"] == spec
        assert imp.provenance["axes"]["orientation_check"] == "passed"


def test_axes_leaving_the_insert_facing_down_are_refused_even_when_skipping(coarse, tmp_path):
    f, i = _write_in_file_axes(coarse, "+x,+y,+z", tmp_path)
    with pytest.raises(AxesError, match="faces down"):
        load_implant(f, i, units="mm", axes="+x,-y,-z", check_orientation=False)
    # skipping the check lets a contradicting (but upright) SPEC through, and records it
    imp = load_implant(f, i, units="mm", axes="-x,+y,-z", check_orientation=False, flexion_axis="file")
    assert imp.provenance["axes"]["orientation_check"] == "skipped"


def test_femur_without_posterior_condyles_is_refused_clearly(coarse, tmp_path):
    # distal condyles only (normals up to 35 deg from down): no posterior condyles, no flange
    distal = builtin_implant(variant("cr", femoral_junction_angle_deg=30.0, femoral_arc_max_deg=35.0, **COARSE))
    f = export_stl(distal.femoral, tmp_path / "distal.stl")
    i = export_stl(coarse.insert, tmp_path / "i.stl")
    with pytest.raises(AxesError, match="cannot tell anterior"):
        load_implant(f, i, units="mm")


def test_loads_invariant_under_a_rotation_of_the_files_with_matching_axes(coarse, tmp_path):
    shift = (2.0, 9.0, -1.5)
    ref_f, ref_i = _write_in_file_axes(coarse, "+x,+y,+z", tmp_path / "ref", shift)
    # from the built-in implant's EF cycle: full extension, 20 and 43 deg of flexion
    poses = np.array([[0, -0.08, 0, 0, 0, 0], [4.0, -3.03, -0.02, 0.0, -0.16, 19.9], [4.5, -3.44, -0.06, -0.48, -2.66, 43.1]])

    def loads(f, i, spec):
        implant = ImplantSpec(kind="files", femoral=str(f), insert=str(i), units="mm", seat=True, axes=spec)
        model = build_contact_model(ContactSpec(implant=implant, grid=(31, 17)))
        return np.array([model.loads(p) for p in poses])

    ref = loads(ref_f, ref_i, None)
    assert np.all(ref[:, 1] > 50.0)  # loaded poses
    for spec in ("-x,+y,-z", "+y,+z,+x"):
        f, i = _write_in_file_axes(coarse, spec, tmp_path / spec.replace(",", "_"), shift)
        got = loads(f, i, spec)
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_flexion_axis_estimated_on_the_builtin_implant(coarse):
    fa = estimate_flexion_axis(builtin_implant().femoral)
    np.testing.assert_allclose(fa.point_mm, 0.0, atol=1e-6)  # generated on the axis
    t = np.array([4.0, -7.0, 1.0])
    moved = coarse.femoral.copy()
    moved.apply_translation(t)
    np.testing.assert_allclose(estimate_flexion_axis(moved).point_mm, t, atol=1e-6)


def test_flexion_axis_given_by_the_user(coarse, tmp_path):
    f, i = _write_in_file_axes(coarse, "+x,+y,+z", tmp_path)
    imp = load_implant(f, i, units="mm", flexion_axis=(1.0, 2.0))
    np.testing.assert_allclose(imp.femoral.bounds[:, :2], coarse.femoral.bounds[:, :2] - [1.0, 2.0], atol=1e-5)
    assert imp.provenance["flexion_axis"]["source"] == "given"


@pytest.mark.parametrize("name", ["cr", "ultracongruent", "flat", "medial-pivot"])
def test_seating_under_load_on_any_design(name, tmp_path):
    """Femur displaced in its file; seated: both compartments loaded, no net AP/ML force, and the
    femoral origin back on the design's flexion axis over the dish bottoms."""
    implant = builtin_implant(variant(name, **COARSE))
    f, i = _write_in_file_axes(implant, "+x,+y,+z", tmp_path, shift=(3.0, 10.0, -2.0))
    spec = ContactSpec(implant=ImplantSpec(kind="files", femoral=str(f), insert=str(i), units="mm", seat=True),
                       grid=(41, 23))
    seated = build_implant(spec)
    rest = seated.provenance["seating_under_load"]
    fy = rest["compartment_Fy_N"]
    assert min(fy.values()) == pytest.approx(rest["seat_load_n"], rel=1e-3)
    if name != "medial-pivot":
        assert max(fy.values()) < 2.0 * rest["seat_load_n"]  # symmetric designs: balanced
    loads = build_contact_model(spec).loads(np.zeros(6))
    assert abs(loads[0]) < 0.01 * loads[1] and abs(loads[2]) < 0.01 * loads[1]  # no net AP/ML force
    # the design's own seated frame is recovered (its insert frame = femoral frame at the rest)
    np.testing.assert_allclose(seated.insert.bounds, implant.insert.bounds, atol=0.1)  # flat: zt free


def test_seating_on_the_real_implant(dm_dir):
    from conftest import DM_AXES

    implant = ImplantSpec(kind="files", femoral=str(dm_dir / "femoral_component_contact.stl"),
                          insert=str(dm_dir / "tibial_insert_contact.stl"), units="m", seat=True, axes=DM_AXES)
    spec = ContactSpec(implant=implant)
    rest = build_implant(spec).provenance["seating_under_load"]
    assert min(rest["compartment_Fy_N"].values()) == pytest.approx(rest["seat_load_n"], rel=0.2)
    assert rest["balanced"]
    loads = build_contact_model(spec).loads(np.zeros(6))
    # flat frontal profiles: contact moves between regions as the femur is lifted, so the rest
    # is balanced to a few per cent of the small seated load (measured Fx 0.6 N, Fz 0.2 N of 21 N)
    assert abs(loads[0]) < 0.05 * loads[1] and abs(loads[2]) < 0.05 * loads[1]


def test_medial_plus_lateral_is_the_total():
    builtin_model = build_contact_model(ContactSpec())
    state = builtin_model.evaluate([3.7, -1.37, -0.69, 0.38, -4.13, 8.2])  # 45 % of the EF cycle
    parts = compartment_summary(builtin_model.grid, state)
    assert parts["medial"]["Fy_N"] + parts["lateral"]["Fy_N"] == pytest.approx(state.loads[1], rel=1e-12)
    assert parts["medial"]["elements_in_contact"] + parts["lateral"]["elements_in_contact"] == state.n_in_contact
    assert max(parts["medial"]["max_pressure_MPa"], parts["lateral"]["max_pressure_MPa"]) == state.max_pressure_mpa
    assert parts["medial"]["center_of_pressure_mm"][1] < 0 < parts["lateral"]["center_of_pressure_mm"][1]
    for p in parts.values():
        assert 0 < p["area_mm2"] < 2000 and 1 < p["max_pressure_MPa"] < 60  # UHMWPE: tens of MPa
    assert MEDIAL == 0 and LATERAL == 1


def test_cli_inspect_writes_its_files_and_refuses_bad_axes(tmp_path, capsys, coarse):
    from kneesim.cli.main import main

    f, i = _write_in_file_axes(coarse, "-x,+y,-z", tmp_path / "pair", shift=(1.0, 5.0, 0.0))
    out = tmp_path / "inspect"
    assert main(["inspect", "--out", str(out), "--femoral", str(f), "--insert", str(i), "--units", "mm",
                 "--axes=-x,+y,-z", "--seat", "--grid", "31x17"]) == 0
    report = json.loads((out / "inspect.json").read_text())
    assert report["axes"]["used"] == report["axes"]["detected"] == "-x,+y,-z"
    assert report["seating"]["under_load"]["balanced"]
    assert report["flexion_axis"]["source"] == "estimated"
    assert set(report["seated_pose_loads"]) >= {"loads", "medial", "lateral"}
    assert (out / "inspect.png").stat().st_size > 10_000
    capsys.readouterr()
    # without --axes: refused, proposing the SPEC
    assert main(["inspect", "--out", str(out), "--femoral", str(f), "--insert", str(i), "--units", "mm"]) == 2
    assert "--axes -x,+y,-z" in capsys.readouterr().err
    assert main(["loads", "--pose=0,0,0,0,0,0", "--femoral", str(f), "--insert", str(i), "--units", "mm",
                 "--axes", "x,y"]) == 2
    assert "--axes" in capsys.readouterr().err
    assert main(["loads", "--pose=0,0,0,0,0,0", "--axes=-x,+y,-z"]) == 2  # built-in: nothing to rotate
    assert "files" in capsys.readouterr().err


def test_cli_loads_json_has_medial_and_lateral(capsys):
    from kneesim.cli.main import main

    assert main(["loads", "--pose=0,-0.1,0,0,0,0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for side in ("medial", "lateral"):
        assert set(out[side]) == {"Fy_N", "elements_in_contact", "max_pressure_MPa", "area_mm2", "center_of_pressure_mm"}
    assert out["medial"]["Fy_N"] + out["lateral"]["Fy_N"] == pytest.approx(out["Fy_N"], rel=1e-9)
    assert 0 <= out["max_penetration_ratio"] < 1
