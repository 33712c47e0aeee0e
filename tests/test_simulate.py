"""Dynamic simulations of the Stanmore simulator: free vibration, load tracking, symmetry,
divergence and set-up errors, and the ``kneesim simulate`` command."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass

import numpy as np
import pytest

from kneesim.cli.main import main
from kneesim.contact.base import ContactModel
from kneesim.dynamics import compiled
from kneesim.dynamics.machine import MachineParameters
from kneesim.dynamics.profile import LoadProfile, builtin_profile
from kneesim.dynamics.restraints import ISO_14243_1_2002, ISO_14243_1_2009_CR, NONE, Restraint
from kneesim.dynamics.simulate import SimulationError, simulate
from kneesim.geometry.pose import pose_to_transform


@dataclass(frozen=True)
class SphereDish:
    """Two spherical condyles (radius ``radius_mm``, centres at ``(ex, ey, +/-c)`` in the femoral
    frame) in two spherical dishes (radius ``dish_mm``) that just touch them at pose zero.
    Normal force ``k d^1.5`` along the line of centres (d = overlap, mm); left-right symmetric.
    A dish exists only within ``rim_mm`` of its centre (horizontal distance), so a femur pushed
    further falls off the insert."""

    radius_mm: float = 40.0
    dish_mm: float = 60.0
    c_mm: float = 26.0
    ex_mm: float = 5.0
    ey_mm: float = 8.0
    k: float = 14500.0
    depth_offset_mm: float = 0.0
    rim_mm: float = 1e9

    def loads(self, pose):
        R, p = pose_to_transform(pose)
        out = np.zeros(6)
        for side in (-1.0, 1.0):
            cf = R @ np.array([self.ex_mm, self.ey_mm, side * self.c_mm]) + p
            ci = np.array([self.ex_mm, self.ey_mm + self.dish_mm - self.radius_mm - self.depth_offset_mm,
                           side * self.c_mm])
            if math.hypot(cf[0] - ci[0], cf[2] - ci[2]) > self.rim_mm:
                continue
            v = ci - cf
            dist = np.linalg.norm(v)
            d = self.radius_mm + dist - self.dish_mm
            if d > 0:
                F = self.k * d**1.5 * v / dist
                out[:3] += F
                out[3:] += np.cross(cf, F)
        return out


@dataclass(frozen=True)
class LinearSpring(ContactModel):
    """Loads ``-K @ pose`` (N, N mm from mm, deg): a linear spring in place of contact.
    Compiled-capable: radau5 runs it without Python (kneesim.dynamics.compiled)."""

    K: np.ndarray

    def loads(self, pose):
        return -self.K @ np.asarray(pose, dtype=float)

    def compiled_contact(self):
        return compiled.linear_spring_loads_packed, compiled.pack_linear_spring(self.K)


@dataclass(frozen=True)
class ConstantProfile:
    """Constant inputs (flexion deg, axial N, AP N, IE N m) over a cycle of ``period_s``."""

    period_s: float = 1.0
    flexion_deg: float = 0.0
    axial_N: float = 0.0
    ap_N: float = 0.0
    ie_Nm: float = 0.0

    def at(self, t):
        return self.flexion_deg, self.axial_N, self.ap_N, self.ie_Nm

    def flexion(self, t):
        return self.flexion_deg, 0.0, 0.0


UNDAMPED = MachineParameters(
    ap_damping_Ns_per_mm=0.0, ml_damping_Ns_per_mm=0.0, ie_damping_Nmms_per_rad=0.0,
    si_damping_Ns_per_mm=0.0, vv_damping_Nmms_per_rad=0.0,
)


def _frequency_hz(t, x):
    """Mean frequency from the upward zero crossings of ``x`` (linear interpolation)."""
    i = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))
    tc = t[i] - x[i] * (t[i + 1] - t[i]) / (x[i + 1] - x[i])
    assert tc.size >= 4
    return (tc.size - 1) / (tc[-1] - tc[0])


@pytest.mark.parametrize("solver", ["radau5", "Radau"])
@pytest.mark.parametrize("dof", ["si", "ap", "ie"])
def test_free_vibration_matches_analytic_frequency(dof, solver):
    mp = UNDAMPED
    k_si = 2000.0  # N/mm
    K = np.zeros((6, 6))
    K[1, 1] = k_si
    restraint = NONE
    y0 = np.zeros(10)
    if dof == "si":  # femoral mass on the contact spring
        omega = math.sqrt(k_si / (mp.femoral_mass_kg * 1e-3))
        y0[3], col = -0.2, 1  # s; pose yt
    elif dof == "ap":  # tibial mass on the 2002 AP restraint spring (30 N/mm)
        restraint = ISO_14243_1_2002
        omega = math.sqrt(30.0 / (mp.tibial_mass_kg * 1e-3))
        y0[0], col = 0.5, 0  # a; pose xt = -a
    else:  # IE: 0.6 N m/deg on the tibial inertia about its SI axis through the carriage origin
        restraint = ISO_14243_1_2002
        I = (mp.tibial_inertia_kgmm2[1] + mp.tibial_mass_kg * (mp.tibial_com_mm[0] ** 2 + mp.tibial_com_mm[2] ** 2)) * 1e-3
        omega = math.sqrt(600.0 * 180 / math.pi / I)
        y0[2], col = 0.02, 4  # psi rad; pose yr = -psi
    f = omega / (2 * math.pi)
    period = 8.0 / f  # eight oscillations, sampled finely
    res = simulate(LinearSpring(K), profile=ConstantProfile(period_s=period), machine=mp, restraint=restraint,
                   initial_state=y0, samples_per_cycle=1601, rtol=1e-9, atol=1e-10, progress=False,
                   solver=solver)
    assert res.status == "ok", res.message
    if solver == "radau5":  # the compiled-capable spring runs without Python callbacks
        assert res.settings["contact_path"] == "compiled"
    else:
        assert res.solver == solver and "contact_path" not in res.settings
    x = res.pose[:, col]
    assert _frequency_hz(res.time_s, x) == pytest.approx(f, rel=2e-3)
    # undamped: the amplitude is kept
    assert np.max(np.abs(x[-200:])) == pytest.approx(np.max(np.abs(x[:200])), rel=1e-2)


def test_damping_gives_the_analytic_log_decrement():
    k, c = 2000.0, 0.5  # N/mm, N s/mm
    mp = MachineParameters(si_damping_Ns_per_mm=c)
    m = mp.femoral_mass_kg * 1e-3
    zeta = c / (2 * math.sqrt(k * m))
    omega_d = math.sqrt(k / m) * math.sqrt(1 - zeta**2)
    K = np.zeros((6, 6))
    K[1, 1] = k
    y0 = np.zeros(10)
    y0[3] = -0.2
    res = simulate(LinearSpring(K), profile=ConstantProfile(period_s=4 * 2 * math.pi / omega_d), machine=mp,
                   restraint=NONE, initial_state=y0, samples_per_cycle=4001, rtol=1e-9, atol=1e-11,
                   progress=False)
    x = res.pose[:, 1]
    peaks = np.flatnonzero((x[1:-1] > x[:-2]) & (x[1:-1] >= x[2:])) + 1
    ratios = x[peaks[1:]] / x[peaks[:-1]]
    assert ratios.size >= 2
    np.testing.assert_allclose(ratios, math.exp(-2 * math.pi * zeta / math.sqrt(1 - zeta**2)), rtol=5e-3)


def test_fy_tracks_axial_force_and_flexion_is_prescribed():
    profile = builtin_profile()
    # condyle centres 2-3 mm off the flexion axis: flexion moves the femur up and down, like
    # a J-curve femoral component
    res = simulate(SphereDish(ex_mm=2.0, ey_mm=3.0), profile=profile, progress=False)
    assert res.status == "ok", res.message
    assert res.time_s.size == 201 and np.allclose(np.diff(res.time_s), res.time_s[1])
    flex = np.array([profile.flexion(t)[0] for t in res.time_s])
    np.testing.assert_allclose(res.pose[:, 5], flex, atol=1e-9)
    axial = res.applied[:, 0]
    # Fy - axial = c_s dyt/dt + inertia: with the SI damping force taken out, what is left
    # (inertia) is within 1 % of the peak load; the damping force itself is a few % (docs/dynamics.md)
    c_s = MachineParameters().si_damping_Ns_per_mm
    vy = np.gradient(res.pose[:, 1], res.time_s)
    dev = res.loads[:, 1] - axial
    assert np.max(np.abs(dev - c_s * vy)) < 0.01 * axial.max()
    assert np.max(np.abs(dev)) < 0.03 * axial.max()
    # the static start balances the t = 0 loads (up to the inertia of the prescribed flexion)
    assert res.loads[0, 1] == pytest.approx(axial[0], rel=1e-3)
    assert res.rhs_evaluations > 0 and res.cpu_s > 0


def _zero_ap_ie(profile: LoadProfile) -> LoadProfile:
    return LoadProfile(
        percent_cycle=profile.percent_cycle, flexion_deg=profile.flexion_deg,
        axial_force_N=profile.axial_force_N, ap_force_N=np.zeros_like(profile.ap_force_N),
        ie_torque_Nm=np.zeros_like(profile.ie_torque_Nm), name="no AP/IE", source="test",
    )


@pytest.mark.parametrize("solver", ["radau5", "BDF", "Radau", "LSODA"])
def test_symmetric_contact_without_ap_ie_stays_symmetric(solver):
    res = simulate(SphereDish(), profile=_zero_ap_ie(builtin_profile()), solver=solver, progress=False)
    assert res.status == "ok", res.message
    assert np.max(np.abs(res.pose[:, [2, 3, 4]])) < 1e-6  # zt mm, xr, yr deg
    assert np.max(np.abs(res.pose[:, 0])) > 0.05  # while AP does move (flexion rolls the condyles)
    # with the IE torque the same model does leave the symmetric plane (the check can fail)
    res_ie = simulate(SphereDish(), profile=builtin_profile(), solver=solver, progress=False)
    assert np.max(np.abs(res_ie.pose[:, 4])) > 0.1


def test_solvers_and_jacobians_agree():
    base = simulate(SphereDish(), progress=False, rtol=1e-7)
    assert base.solver == "radau5" and base.settings["contact_path"] == "python-callback"
    for solver, jac in (("BDF", "fd"), ("Radau", "contact"), ("LSODA", "contact"), ("radau5", "fd")):
        res = simulate(SphereDish(), solver=solver, jacobian=jac, progress=False)
        assert res.status == "ok"
        np.testing.assert_allclose(res.pose[:, :5], base.pose[:, :5], atol=0.02)  # mm, deg


def test_out_of_contact_start_is_an_error():
    far = SphereDish(depth_offset_mm=100.0)  # insert 100 mm below the femur
    with pytest.raises(SimulationError, match="no static equilibrium"):
        simulate(far, progress=False)


def test_no_compressive_load_at_start_is_an_error():
    with pytest.raises(SimulationError, match="compressive"):
        simulate(SphereDish(), profile=ConstantProfile(axial_N=-10.0), progress=False)


def test_bad_settings_are_errors():
    with pytest.raises(SimulationError, match="solver"):
        simulate(SphereDish(), solver="RK45", progress=False)
    with pytest.raises(SimulationError, match="samples_per_cycle"):
        simulate(SphereDish(), samples_per_cycle=50, progress=False)


def test_femur_leaving_the_insert_diverges_with_a_message():
    # a shallow dish with a rim: the profile's AP force pushes the femur over the edge
    model = SphereDish(dish_mm=400.0, rim_mm=3.0)
    res = simulate(model, restraint=NONE, progress=False)
    assert res.status == "diverged"
    assert "t=" in res.message and "pose" in res.message
    assert 0 < res.time_s.size < 201 and res.pose.shape == (res.time_s.size, 6)
    assert res.time_s[-1] < 1.0


def _write_profile_csv(path, rows):
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["percent_cycle", "flexion_deg", "axial_force_N", "ap_force_N", "ie_torque_Nm"])
        w.writerows(rows)


def test_cli_bad_profile_csv_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    _write_profile_csv(bad, [[0, 0, 168, 0, 0], [50, 10, "abc", 0, 0], [90, 5, 168, 0, 0]])
    code = main(["simulate", "--profile", str(bad), "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "bad.csv" in err
    code = main(["simulate", "--profile", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "o")])
    assert code == 2 and "not found" in capsys.readouterr().err


def test_cli_surrogate_needs_a_model(tmp_path, capsys):
    code = main(["simulate", "--contact", "surrogate", "--out", str(tmp_path / "o"), "--quiet"])
    assert code == 2 and "--surrogate" in capsys.readouterr().err


def test_cli_ef_simulation_writes_outputs(tmp_path):
    out = tmp_path / "sim"
    code = main(["simulate", "--grid", "21x12", "--out", str(out), "--quiet", "--samples-per-cycle", "101"])
    assert code == 0
    for name in ("trajectory.csv", "summary.json", "motion.mot", "trajectory.png", "machine.csv"):
        assert (out / name).is_file()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["rhs_evaluations"] > 0
    phys = summary["physical_checks"]  # an EF run is checked for its physics at every output row
    assert phys["ok"] and phys["n_rows"] == 101 and 5 < phys["checks"]["peak_pressure_MPa"]["value"] < 60
    with open(out / "trajectory.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 101
    t = np.array([float(r["time_s"]) for r in rows])
    fy = np.array([float(r["Fy_N"]) for r in rows])
    axial = np.array([float(r["axial_force_N"]) for r in rows])
    vy = np.gradient(np.array([float(r["yt_mm"]) for r in rows]), t)
    # contact balances the axial load up to the SI damping force and a little inertia
    c_s = MachineParameters().si_damping_Ns_per_mm
    assert np.max(np.abs(fy - axial - c_s * vy)) < 0.02 * axial.max()
    # per-compartment columns of an EF run: medial + lateral = Fy, centres of pressure on their side
    med, lat = (np.array([float(r[f"{side}_Fy_N"]) for r in rows]) for side in ("medial", "lateral"))
    np.testing.assert_allclose(med + lat, fy, rtol=1e-9)
    assert np.all(med > 0) and np.all(lat > 0)
    assert all(float(r["medial_cop_z_mm"]) < 0 < float(r["lateral_cop_z_mm"]) for r in rows)
    assert summary["implant"]["kind"] == "parametric"
    with open(out / "machine.csv") as fh:
        machine = list(csv.DictReader(fh))
    assert len(machine) == 101
    np.testing.assert_allclose([float(r["femoral_si_mm"]) for r in machine], [float(r["yt_mm"]) for r in rows])
