"""Archard wear: closed forms on a flat layer, the worn EF surface, the update loop, resume,
outputs, the command line, the surrogate's first-order correction on a worn model, and EF- vs
surrogate-driven wear on a reduced run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from kneesim.cli.main import main
from kneesim.contact.analytic import TwoSphereFoundation
from kneesim.contact.ef import EFContactModel, EFParameters
from kneesim.dynamics.motion import read_motion_csv
from kneesim.dynamics.output import OutputError
from kneesim.geometry import grid as grid_module
from kneesim.geometry.grid import worn_grid
from kneesim.study.archard import cycle_wear, sliding_mm
from kneesim.geometry.pose import pose_to_transform
from kneesim.study.wear import (
    PrescribedMotion,
    ReseatedMotion,
    WearError,
    run_wear,
    update_schedule,
)
from kneesim.study.wear_mapping import CorrectedSurrogate, correction_along, sunk_poses

R_MM, D_MM = 10.0, 0.3
K = 1e-7  # mm^3/(N m)


@pytest.fixture(scope="module")
def sphere_model():
    """An icosphere (R 10 mm, 41k faces) over a flat 14 x 8 mm layer of 0.25 mm elements."""
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=R_MM)
    return EFContactModel(sphere, grid_module.flat_grid(14.0, 8.0, (56, 16)), EFParameters())


def translation(n=41, half_mm=2.0):
    """One cycle: the sphere pressed D_MM deep slides from x = -2 to +2 mm (pure translation)."""
    poses = np.zeros((n, 6))
    poses[:, 0] = np.linspace(-half_mm, half_mm, n)
    poses[:, 1] = R_MM - D_MM
    return PrescribedMotion(np.linspace(0.0, 1.0, n), poses)


def test_update_schedule():
    assert update_schedule(5_000_000, 500_000) == [(i * 500_000, (i + 1) * 500_000) for i in range(10)]
    assert update_schedule(10, 4) == [(0, 4), (4, 8), (8, 10)]
    assert update_schedule(7, 0) == [(0, 7)] == update_schedule(7, 100)
    for bad in ((0, 1), (5, -1), (2.5, 1)):
        with pytest.raises(ValueError):
            update_schedule(*bad)


def test_worn_grid_follows_a_linear_ramp():
    """Wear w = a (x - x0) on a flat layer: every centre drops by w, every normal tilts to
    (a, 1, 0)/|.| (the worn surface y = -w), areas grow by 1/n_y, the volume is sum(w A)."""
    g = grid_module.flat_grid(10.0, 6.0, (20, 6))
    a = 0.02
    w = a * (g.centers[:, 0] - g.centers[:, 0].min())
    worn = worn_grid(g, w)
    np.testing.assert_allclose(worn.centers[:, 1], -w, atol=1e-15)
    np.testing.assert_allclose(worn.centers[:, [0, 2]], g.centers[:, [0, 2]])
    expected = np.array([a, 1.0, 0.0]) / np.hypot(a, 1.0)
    np.testing.assert_allclose(worn.normals, np.tile(expected, (g.n_elements, 1)), atol=1e-12)
    np.testing.assert_allclose(worn.areas, g.areas * np.hypot(a, 1.0))
    assert worn_grid(g, np.zeros(g.n_elements)).normals == pytest.approx(g.normals)
    with pytest.raises(ValueError, match="one depth per element"):
        worn_grid(g, np.zeros(3))
    with pytest.raises(ValueError, match=">= 0"):
        worn_grid(g, -np.ones(g.n_elements))


def test_uniform_wear_is_a_lower_insert(sphere_model):
    """An insert worn evenly by w carries what the unworn one carries with the femur w higher."""
    w = 0.05
    worn = sphere_model.worn(np.full(sphere_model.n_elements, w))
    pose = np.array([0.4, R_MM - D_MM, -0.3, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(worn.loads(pose), sphere_model.loads(pose + [0, w, 0, 0, 0, 0]), rtol=1e-9, atol=1e-9)
    assert sphere_model.worn(np.zeros(sphere_model.n_elements)).loads(pose) == pytest.approx(sphere_model.loads(pose))


def test_sliding_of_rigid_motions():
    pts = np.array([[1.0, 0.0, 2.0], [-3.0, 0.0, 0.5]])
    up = np.tile([0.0, 1.0, 0.0], (2, 1))
    a = np.array([0.0, 5.0, 0.0, 0.0, 0.0, 0.0])
    # a translation slides every point by its tangential part
    np.testing.assert_allclose(sliding_mm(a, a + [0.3, 7.0, -0.4, 0, 0, 0], pts, up), [0.5, 0.5])
    # a rotation about the vertical axis through the origin: arc r * angle (not the chord)
    np.testing.assert_allclose(sliding_mm(a, a + [0, 0, 0, 0, 10.0, 0], pts, up),
                               np.hypot(pts[:, 0], pts[:, 2]) * np.radians(10.0), rtol=1e-12)


def test_archard_closed_form_sphere_sliding_in_translation(sphere_model, tmp_path):
    """Every element under the sphere slides the full L = 4 mm: V = k F L N, with F the EF normal
    force (exactly, to round-off) and the closed-form force of a sphere on a linear layer."""
    motion = translation()
    N = 1000
    doc = run_wear(tmp_path, sphere_model, motion, K, N, 0, progress=False)
    F = np.array([sphere_model.loads(p)[1] for p in motion.poses])
    L_m = 4.0e-3
    exact = K * N * L_m * 0.5 * (F[1:] + F[:-1]).mean()
    assert doc["volume_mm3"] == pytest.approx(exact, rel=1e-12)
    params = sphere_model.params
    k_layer = params.foundation_modulus_mpa / params.thickness_mm
    closed = np.pi * k_layer * (R_MM * D_MM**2 - D_MM**3 / 3.0)
    assert doc["volume_mm3"] == pytest.approx(K * closed * L_m * N, rel=0.02)
    assert doc["rate_mm3_per_million_cycles"] == pytest.approx(doc["volume_mm3"] / N * 1e6)


def test_zero_coefficient_and_linearity_without_updates(sphere_model, tmp_path):
    motion = translation(n=21)
    v = {(k, n): run_wear(tmp_path / f"{k}-{n}", sphere_model, motion, k, n, 0, progress=False)["volume_mm3"]
         for k, n in ((0.0, 10), (K, 10), (3 * K, 10), (K, 70))}
    assert v[(0.0, 10)] == 0.0
    assert v[(K, 10)] > 0
    assert v[(3 * K, 10)] == pytest.approx(3 * v[(K, 10)], rel=1e-12)
    assert v[(K, 70)] == pytest.approx(7 * v[(K, 10)], rel=1e-12)


def test_updates_under_prescribed_motion_wear_less(sphere_model, tmp_path):
    """Under displacement control a worn insert carries less load, so it wears more slowly."""
    motion = translation(n=21)
    N = 2_000_000
    once = run_wear(tmp_path / "once", sphere_model, motion, K, N, 0, progress=False)
    updated = run_wear(tmp_path / "updated", sphere_model, motion, K, N, 500_000, progress=False)
    assert updated["n_updates"] == 4
    rates = [r["rate_mm3_per_million_cycles"] for r in updated["updates"]]
    assert all(b < a for a, b in zip(rates, rates[1:]))
    assert updated["volume_mm3"] < 0.95 * once["volume_mm3"]
    assert updated["updates"][0]["rate_mm3_per_million_cycles"] == pytest.approx(once["rate_mm3_per_million_cycles"])


def test_rotation_only_sliding_matches_a_hand_computation(sphere_model):
    """The sphere turns about its own centre's z axis (flexion) by 30 deg: the femoral surface
    over element (x, z) is sqrt(R^2 - x^2 - z^2) below the axis, so it slides that times the
    angle (rad); depth = k x pressure x that."""
    n = 31
    poses = np.zeros((n, 6))
    poses[:, 1] = R_MM - D_MM
    poses[:, 5] = np.linspace(0.0, 30.0, n)
    cw = cycle_wear(sphere_model, poses, K)
    P = np.array([sphere_model.evaluate(p).pressure_mpa for p in poses])
    c = sphere_model.grid.centers
    lever = np.sqrt(R_MM**2 - c[:, 0] ** 2 - c[:, 2] ** 2)
    step = np.radians(1.0)
    hand = K * 1e-3 * (0.5 * (P[1:] + P[:-1])).sum(axis=0) * step * lever
    loaded = hand > 0
    assert loaded.sum() > 100
    # the rim elements, loaded by a corner while their centre is clear, take the femoral surface
    # at the centre (penetration 0) instead of a few µm above it: a lever off by < 0.5 %
    np.testing.assert_allclose(cw.depth_mm[loaded], hand[loaded], rtol=5e-3)
    assert cw.depth_mm @ sphere_model.grid.areas == pytest.approx(hand @ sphere_model.grid.areas, rel=2e-4)
    assert np.all(cw.depth_mm[~loaded] == 0)
    np.testing.assert_allclose(cw.sliding_mm[loaded], np.radians(30.0) * lever[loaded], rtol=5e-3)


class _Interrupting:
    """A motion source that raises on its ``after``-th call (an interrupted run)."""

    def __init__(self, motion, after):
        self.motion, self.after, self.calls = motion, after, 0

    def cycle(self, model, previous=None):
        self.calls += 1
        if self.calls == self.after:
            raise KeyboardInterrupt
        return self.motion.cycle(model, previous)


def test_resume_outputs_and_checkpoint_key(sphere_model, tmp_path):
    motion = translation(n=21)
    ref = run_wear(tmp_path / "ref", sphere_model, motion, K, 3_000_000, 1_000_000, record={"case": 1}, progress=False)
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        run_wear(out, sphere_model, _Interrupting(motion, 3), K, 3_000_000, 1_000_000, record={"case": 1},
                 progress=False)
    assert not (out / "wear.json").exists()  # no outputs of an unfinished run
    state = json.loads((out / "wear_checkpoint" / "state.json").read_text())
    assert state["completed_updates"] == 2
    again = _Interrupting(motion, 0)
    doc = run_wear(out, sphere_model, again, K, 3_000_000, 1_000_000, record={"case": 1}, progress=False)
    assert again.calls == 1  # only the last update ran
    assert doc["volume_mm3"] == pytest.approx(ref["volume_mm3"], rel=1e-12)
    # outputs: the documented fields, the depth table, checksums that match
    on_disk = json.loads((out / "wear.json").read_text())
    for key in ("volume_mm3", "rate_mm3_per_million_cycles", "max_depth_mm", "cycles", "wear_coefficient_mm3_per_Nm",
                "updates", "settings", "versions", "format_version", "files_sha256"):
        assert key in on_disk, key
    assert [r["update"] for r in on_disk["updates"]] == [1, 2, 3]
    import hashlib

    for name, digest in on_disk["files_sha256"].items():
        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == digest
    rows = (out / "wear_depth.csv").read_text().splitlines()
    assert rows[0].split(",")[:3] == ["element", "compartment", "x_mm"] and len(rows) == sphere_model.n_elements + 1
    depth = np.array([float(r.split(",")[9]) for r in rows[1:]])
    area = np.array([float(r.split(",")[8]) for r in rows[1:]])
    assert depth @ area == pytest.approx(on_disk["volume_mm3"], rel=1e-6)
    assert (out / "wear_map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # another run's checkpoint is refused, or discarded on request
    with pytest.raises(WearError, match="other settings"):
        run_wear(out, sphere_model, motion, 2 * K, 3_000_000, 1_000_000, record={"case": 1}, progress=False)
    fresh = run_wear(out, sphere_model, motion, 2 * K, 3_000_000, 1_000_000, record={"case": 1}, progress=False,
                     fresh=True)
    assert fresh["volume_mm3"] > ref["volume_mm3"]


def test_reseated_motion_carries_the_trajectory_loads():
    """Re-seating on an evenly worn layer lowers the femur by the wear and keeps Fy, Tx."""
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=R_MM)
    model = EFContactModel(sphere, grid_module.flat_grid(10.0, 8.0, (30, 12)), EFParameters())
    poses = np.array([[x, R_MM - D_MM, 0.0, 0.0, 0.0, 0.0] for x in (-1.0, 0.0, 1.0)])
    loads = np.array([model.loads(p) for p in poses])
    worn = model.worn(np.full(model.n_elements, 0.04))
    from kneesim.surrogate.static import StaticSettings

    tight = StaticSettings(tol_fy_n=0.05, tol_tx_nmm=0.5)
    _, seated, info = ReseatedMotion(np.arange(3.0), poses, loads, static=tight).cycle(worn)
    np.testing.assert_allclose(seated[:, 1], poses[:, 1] - 0.04, atol=2e-5)
    got = np.array([worn.loads(p) for p in seated])
    np.testing.assert_allclose(got[:, 1], loads[:, 1], atol=0.06)
    assert info["static_analyses"] == 3


def test_read_motion_csv_and_its_errors(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("time_s,xt_mm,yt_mm,zt_mm,xr_deg,yr_deg,zr_deg,extra\n0,1,2,3,4,5,6,x\n0.5,1,2,3,4,5,7,y\n")
    t, poses = read_motion_csv(path)
    assert t.tolist() == [0.0, 0.5] and poses[1].tolist() == [1, 2, 3, 4, 5, 7]
    for text, match in (("time_s,xt_mm\n0,1\n1,2\n", "missing column"),
                        ("time_s,xt_mm,yt_mm,zt_mm,xr_deg,yr_deg,zr_deg\n0,1,2,3,4,5,6\n1,1,a,3,4,5,6\n", "row 2, column yt_mm"),
                        ("time_s,xt_mm,yt_mm,zt_mm,xr_deg,yr_deg,zr_deg\n1,1,2,3,4,5,6\n1,1,2,3,4,5,6\n", "increase"),
                        ("time_s,xt_mm,yt_mm,zt_mm,xr_deg,yr_deg,zr_deg\n1,1,2,3,4,5,6\n", "at least 2")):
        path.write_text(text)
        with pytest.raises(OutputError, match=match):
            read_motion_csv(path)


def test_contact_depth_and_sunk_poses_restore_the_load(sphere_model):
    """The depth a cycle adds under each compartment's contact (area-weighted), times the
    cycles, lowers the femur back onto the worn insert: there it carries its unworn load again
    (the linear layer's load is its stiffness x the penetrated volume), where at the old poses it
    carries much less."""
    motion = translation(n=21)
    cw = cycle_wear(sphere_model, motion.poses, K)
    n_cycles = 6_000_000
    worn = sphere_model.worn(cw.depth_mm * n_cycles)
    # the weighted mean, by hand at one sample
    j = 10
    state = sphere_model.evaluate(motion.poses[j])
    a = sphere_model.grid.areas
    comp = np.asarray(sphere_model.grid.compartment)
    for code in (grid_module.MEDIAL, grid_module.LATERAL):
        sel = (comp == code) & (state.pressure_mpa > 0)
        assert cw.contact_depth_mm[j, code] == pytest.approx(a[sel] @ cw.depth_mm[sel] / a[sel].sum(), rel=1e-12)
    sunk = sunk_poses(motion.poses, cw.contact_depth_mm * n_cycles, cw.contact_paths_mm)
    np.testing.assert_array_equal(sunk[:, [0, 2, 4, 5]], motion.poses[:, [0, 2, 4, 5]])
    F0 = np.array([sphere_model.loads(p)[1] for p in motion.poses])
    F_old = np.array([worn.loads(p)[1] for p in motion.poses])
    F_sunk = np.array([worn.loads(p)[1] for p in sunk])
    inner = slice(2, -2)  # the ends slide onto unworn layer
    assert np.all(F_old[inner] < 0.8 * F0[inner])
    np.testing.assert_allclose(F_sunk[inner], F0[inner], rtol=0.03)  # the contact grows a little


def test_sunk_poses_lower_each_contact_by_its_depth():
    poses = np.tile([1.0, -2.0, 0.5, 0.1, 2.0, 10.0], (3, 1))
    paths = np.zeros((3, 2, 2))
    paths[:, 0] = [1.0, -20.0]  # medial contact centre [x, z] mm
    paths[:, 1] = [1.5, 22.0]
    sink = np.array([[0.1, 0.1], [0.05, 0.15], [np.nan, 0.08]])
    out = sunk_poses(poses, sink, paths)
    np.testing.assert_allclose(out[0], poses[0] - [0, 0.1, 0, 0, 0, 0], atol=1e-12)  # even: down, no tilt
    np.testing.assert_allclose(out[2], poses[2] - [0, 0.08, 0, 0, 0, 0], atol=1e-12)  # one side unloaded
    # uneven: the femoral surface over each contact centre drops by its depth (small tilt)
    R0, p0 = pose_to_transform(poses[1])
    R1, p1 = pose_to_transform(out[1])
    for code in (0, 1):
        x = np.array([paths[1, code, 0], -22.0, paths[1, code, 1]])  # on the condyle, below the origin
        moved = R1 @ (R0.T @ (x - p0)) + p1
        assert moved[1] - x[1] == pytest.approx(-sink[1, code], abs=2e-4)
    assert out[1, 3] > poses[1, 3]  # the lateral side (z > 0) wore more: xr > 0 lowers it


class _WornDish:
    """An analytic stand-in for a worn insert: the two-sphere contact lowered by ``w_mm`` and
    with a more conforming AP dish (a wear track: stiffer in-plane than the unworn one)."""

    def __init__(self, w_mm=0.05, guide_ap_mm=50.0):
        self.base = TwoSphereFoundation(guide_ap_mm=guide_ap_mm)
        self.w_mm = w_mm

    def loads(self, pose):
        q = np.array(pose, dtype=float)
        q[1] += self.w_mm
        return self.base.loads(q)


@pytest.fixture(scope="module")
def analytic_surrogate(tmp_path_factory):
    """A small Kriging surrogate of the unworn two-sphere contact, and its synthetic baseline."""
    from kneesim.surrogate.synthetic import synthetic_baseline
    from kneesim.surrogate.build import BuildSettings, build_surrogate
    from kneesim.surrogate.executors import SerialExecutor

    unworn = TwoSphereFoundation()
    baseline = synthetic_baseline(unworn, n=41)
    tiny = BuildSettings(n_candidates=150, n_initial=40, trends=(1,), correlations=("gaussian",))
    sur, _ = build_surrogate(baseline, unworn, tmp_path_factory.mktemp("surrogate"), tiny, executor=SerialExecutor(),
                             progress=False)
    return sur, baseline


def test_corrected_surrogate_is_the_worn_model_to_first_order(analytic_surrogate):
    """Along a trajectory the corrected surrogate gives the worn model's loads exactly; off it
    the error falls with the square of the distance (first order exact), while the plain
    surrogate is off by the whole wear."""
    sur, baseline = analytic_surrogate
    worn = _WornDish()
    poses = baseline.pose[1:-1:2]  # each sample once (a cycle's ends coincide)
    corr, counts = correction_along(sur, worn, poses, gradient_every=1)
    assert counts["ef_evaluations"] == 6 * len(poses)
    corrected = CorrectedSurrogate(sur, corr)
    np.testing.assert_allclose([corrected.loads(p) for p in poses], [worn.loads(p) for p in poses],
                               rtol=1e-9, atol=1e-6)
    i = int(np.argmax(corr.ef_loads[:, 1]))  # mid-stance
    assert corr.seated[i]
    u = np.array([1.0, 0.02, 0.5, 0.05, 1.0, 0.0])  # mm, deg: in-plane mostly, a little yt and xr
    err = [np.abs(corrected.loads(poses[i] + h * u) - worn.loads(poses[i] + h * u)).max() for h in (0.04, 0.02, 0.01)]
    assert err[0] / err[1] > 3 and err[1] / err[2] > 3
    plain = np.abs(sur.loads(poses[i] + 0.02 * u) - worn.loads(poses[i] + 0.02 * u)).max()
    assert err[1] < 0.01 * plain
    # between two samples (the middle of a segment) the correction still holds most of the way
    mid = 0.5 * (poses[i] + poses[i + 1])
    assert np.abs(corrected.loads(mid) - worn.loads(mid)).max() < 0.1 * np.abs(sur.loads(mid) - worn.loads(mid)).max()
    # the simulation's compiled path is the same function
    fn, data = corrected.compiled_contact()
    out = np.empty(6)
    fn(poses[i].copy(), data, out)
    np.testing.assert_array_equal(out, corrected.loads(poses[i]))


def _builtin_motion_csv(path, model):
    """A prescribed cycle on the built-in implant: the femur seated under 1000 N at a few
    flexion angles and AP positions (static analyses), written as a motion CSV."""
    from kneesim.surrogate.static import static_analysis

    rows = []
    for k, (xt, zr) in enumerate(zip((0.0, 1.0, 2.0, 1.0, 0.0), (0.0, 5.0, 10.0, 5.0, 0.0))):
        r = static_analysis(model, (1000.0, 0.0), xt, 0.0, 0.0, zr, guess=(-1.0, 0.0))
        assert r.ok, r.detail
        rows.append([0.25 * k, *r.pose])
    lines = ["time_s,xt_mm,yt_mm,zt_mm,xr_deg,yr_deg,zr_deg"] + [",".join(f"{v:.12g}" for v in row) for row in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_cli_wear_with_a_prescribed_motion(tmp_path, capsys):
    from kneesim.contact.spec import ContactSpec, build_contact_model

    model = build_contact_model(ContactSpec(grid=(21, 11)))
    csv_path = _builtin_motion_csv(tmp_path / "motion.csv", model)
    out = tmp_path / "out"
    args = ["wear", "--out", str(out), "--motion", str(csv_path), "--grid", "21x11", "--cycles", "1000000",
            "--update-every", "500000", "--quiet"]
    assert main(args) == 0
    doc = json.loads((out / "wear.json").read_text())
    assert doc["n_updates"] == 2 and doc["volume_mm3"] > 0
    assert doc["settings"]["kinematics"] == "motion" and doc["settings"]["input_sha256"]["motion_csv"]
    assert 10 < doc["updates"][0]["max_pressure_mpa"] < 100  # UHMWPE: tens of MPa
    assert "mm^3 per million cycles" in capsys.readouterr().out
    # a second run resumes the finished one: same figures
    assert main(args) == 0
    assert json.loads((out / "wear.json").read_text())["volume_mm3"] == doc["volume_mm3"]
    assert main(args[:-1] + ["--wear-coefficient", "2e-7", "--quiet"]) == 2
    assert "other settings" in capsys.readouterr().err
    for bad, match in ((["--contact", "surrogate"], "cannot be combined"), (["--wear-coefficient", "-1"], ">= 0"),
                       (["--update-every", "-5"], ">= 0"), (["--correction-iterations", "0"], ">= 1"),
                       (["--gradient-every", "0"], ">= 1")):
        assert main(args + bad) == 2
        assert match in capsys.readouterr().err
    csv_path.write_text("time_s,xt_mm\n0,1\n")
    assert main(args + ["--fresh"]) == 2
    err = capsys.readouterr().err
    assert "motion.csv" in err and "missing column" in err


@pytest.fixture(scope="module")
def dynamic_surrogate(tmp_path_factory):
    """A small Kriging surrogate of the unworn two-sphere contact built from its own dynamic
    simulation (so that the surrogate's simulation stays in its box), and that simulation."""
    from kneesim.dynamics.simulate import simulate
    from kneesim.surrogate.build import BuildSettings, build_surrogate
    from kneesim.surrogate.executors import SerialExecutor

    unworn = TwoSphereFoundation()
    baseline = simulate(unworn, progress=False, samples_per_cycle=101)
    small = BuildSettings(n_candidates=240, n_initial=60, trends=(1,), correlations=("gaussian",))
    sur, _ = build_surrogate(baseline, unworn, tmp_path_factory.mktemp("surrogate"), small, executor=SerialExecutor(),
                             progress=False)
    import warnings

    from kneesim.dynamics.simulate import OutOfBoxWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OutOfBoxWarning)
        own = simulate(sur, progress=False, samples_per_cycle=101)
    return sur, own


def _evenly_sunk(own, depth_mm):
    """The LastCycle of an update that wore both compartments evenly by depth_mm."""
    from kneesim.study.wear import LastCycle

    m = len(own.pose)
    paths = np.zeros((m, 2, 2))
    paths[:, 0, 1], paths[:, 1, 1] = -26.0, 26.0
    return LastCycle(poses=own.pose, contact_paths_mm=paths, sink_mm=np.full((m, 2), depth_mm))


def test_mapped_motion_follows_the_worn_model(dynamic_surrogate):
    """With the surrogate corrected on a worn model (lowered 0.05 mm, AP dish 5 % more
    conforming), the simulated motion converges to the worn model's own, in compiled code; the
    surrogate's unworn motion is several times further off."""
    from kneesim.dynamics.simulate import simulate
    from kneesim.study.wear_mapping import MappedMotion

    sur, own = dynamic_surrogate
    worn = _WornDish(w_mm=0.05, guide_ap_mm=57.0)
    ref = simulate(worn, progress=False, samples_per_cycle=101)
    motion = MappedMotion(sur, own.time_s, own.pose, own.loads, run={"samples_per_cycle": 101}, iterations=3)
    _, poses, info = motion.cycle(worn, _evenly_sunk(own, 0.05))
    assert not info["fallback"] and info["correction_iterations"] == 3
    assert info["contact_path"] == "compiled"
    assert info["trajectory_change"][-1] < 0.2 * info["trajectory_change"][0]
    plain = np.abs(own.pose - ref.pose).max(axis=0)
    got = np.abs(poses - ref.pose).max(axis=0)
    assert np.all(got[[0, 2, 4]] < 0.25 * plain[[0, 2, 4]])  # xt, zt, yr
    assert got[1] < 0.01  # yt: the femur sits in the wear


def test_mapped_motion_falls_back_when_the_correction_fails(dynamic_surrogate):
    """A worn model too far from the surrogate for one first-order step (AP dish 17 % more
    conforming): the rounds do not pass their checks, and the update re-seats its start (the
    last motion lowered into the wear) instead, saying so."""
    from kneesim.study.wear_mapping import MappedMotion

    sur, own = dynamic_surrogate
    worn = _WornDish(w_mm=0.05, guide_ap_mm=50.0)
    previous = _evenly_sunk(own, 0.05)
    motion = MappedMotion(sur, own.time_s, own.pose, own.loads, run={"samples_per_cycle": 101}, iterations=2)
    _, poses, info = motion.cycle(worn, previous)
    assert info["fallback"] and info["rejected"]
    start = sunk_poses(previous.poses, previous.sink_mm, previous.contact_paths_mm)
    _, reseated, _ = ReseatedMotion(own.time_s, start, own.loads).cycle(worn)
    np.testing.assert_allclose(poses, reseated, atol=1e-12)
    np.testing.assert_array_equal(poses[:, [0, 2, 4, 5]], own.pose[:, [0, 2, 4, 5]])
    with pytest.raises(ValueError, match="iterations"):
        MappedMotion(sur, own.time_s, own.pose, own.loads, run={}, iterations=0)


@pytest.mark.slow
def test_ef_and_surrogate_driven_wear_agree_on_a_reduced_run(tmp_path):
    """A reduced surrogate (coarse grid, few points) drives the wear of the built-in implant:
    on the unworn insert its re-seated wear rate is the EF one within 1 %; the corrected scheme
    either passes its checks or falls back to re-seating, update by update, and its volume stays
    within a few per cent of the EF-driven one (the benchmark measures the full run with the
    default study's surrogate: docs/wear.md)."""
    from kneesim.contact.spec import ContactSpec, build_contact_model
    from kneesim.dynamics.simulate import simulate
    from kneesim.study.wear import WearSettings, wear_study
    from kneesim.study.wear_mapping import DEFAULT_TOLERANCE
    from kneesim.surrogate.build import BuildSettings, build_surrogate

    spec = ContactSpec(grid=(25, 13))
    ef = build_contact_model(spec)
    baseline = simulate(ef, progress=False)
    # per-output kernels, as when the 1 % bound below was set: with one kernel per stage (the
    # default since issue 12) this reduced run's reseated surrogate wear was 3.9 % off EF
    build = BuildSettings(n_candidates=1200, n_initial=160, trends=(1, 2), correlations=("gaussian",), n_starts=1,
                          workers=1, kernel_sharing="none")
    build_surrogate(baseline, spec, tmp_path / "model", settings=build, progress=False)
    common = dict(contact=spec, cycles=2_000_000, update_every=1_000_000, simulation={"samples_per_cycle": 101})
    docs = {kin: wear_study(tmp_path / kin, WearSettings(kinematics=kin, **common,
                                                         surrogate=None if kin == "ef" else str(tmp_path / "model")),
                            progress=False, model=ef)
            for kin in ("ef", "surrogate", "surrogate-reseated")}
    first = {kin: d["updates"][0]["rate_mm3_per_million_cycles"] for kin, d in docs.items()}
    assert first["surrogate-reseated"] == pytest.approx(first["ef"], rel=0.01)
    for row in docs["surrogate"]["updates"]:
        assert row["fallback"] or row["axial_load_mismatch"][-1] <= DEFAULT_TOLERANCE
        if row["fallback"]:
            assert row["rejected"]
    assert docs["surrogate"]["volume_mm3"] == pytest.approx(docs["ef"]["volume_mm3"], rel=0.05)
