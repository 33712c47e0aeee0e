"""Equations of motion of the Stanmore simulator: generated code vs an independent Newton-Euler
evaluation, regeneration, kinematics and parameters."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from kneesim.dynamics import equations
from kneesim.dynamics.generated import eom
from kneesim.dynamics.machine import MachineParameters, machine_coordinates, relative_pose
from kneesim.geometry.pose import matrix_to_pose


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


X, Y, Z = np.eye(3)


def _bodies(q, u, qdd, th, thd, thdd):
    """Hand-written rigid-body kinematics (ground frame): for tibia and femur, the origin, its
    velocity and acceleration, rotation, angular velocity and acceleration."""
    a, m, psi, s, phi = q
    ua, um, upsi, us, uphi = u
    aa, am, apsi, as_, aphi = qdd
    Rt = _ry(psi)
    tib = dict(o=np.array([a, 0, m]), v=np.array([ua, 0, um]), acc=np.array([aa, 0, am]),
               R=Rt, w=upsi * Y, alpha=apsi * Y)
    Rv = _rx(phi)
    zf = Rv @ Z  # flexion axis after varus-valgus
    w = uphi * X + thd * zf
    alpha = aphi * X + thdd * zf + thd * np.cross(uphi * X, zf)
    fem = dict(o=np.array([0, s, 0]), v=np.array([0, us, 0]), acc=np.array([0, as_, 0]),
               R=Rv @ _rz(th), w=w, alpha=alpha)
    return tib, fem


def _newton_euler_residual(q, u, qdd, flex, loads, applied, mp: MachineParameters):
    """Kane's equations assembled from Newton-Euler terms of each body (independent of sympy):
    sum over bodies of (F - m a_G) . dv_G/du_r + (M_G - I alpha - w x I w) . dw/du_r, (5,)."""
    th, thd, thdd = flex
    p = dict(zip(eom.PARAM_NAMES, mp.vector()))
    F_c, T_c = np.asarray(loads[:3]), np.asarray(loads[3:])
    f_ax, f_ap, t_ie = applied
    tib, fem = _bodies(q, u, qdd, th, thd, thdd)
    r_t = tib["R"] @ np.array([p["rtx"], p["rty"], p["rtz"]])
    r_f = fem["R"] @ np.array([p["rfx"], p["rfy"], p["rfz"]])
    Fg = tib["R"] @ F_c  # contact force on the femur, ground frame
    p_rel = tib["R"].T @ (fem["o"] - tib["o"])
    Tf = tib["R"] @ (T_c - np.cross(p_rel, F_c))  # about the femoral origin
    g = p["g"]
    # femur: forces through its origin, couples, gravity at its centre of mass
    F_fo = Fg - f_ax * Y - p["c_s"] * u[3] * Y
    F_f = F_fo - p["mf"] * g * Y
    M_f = Tf - p["c_phi"] * u[4] * X + np.cross(-r_f, F_fo)
    F_to = -Fg + f_ap * X - p["c_a"] * u[0] * X - p["c_m"] * u[1] * Z
    F_t = F_to - p["mt"] * g * Y
    M_t = -tib["R"] @ T_c + t_ie * Y - p["c_psi"] * u[2] * Y + np.cross(-r_t, F_to)

    def com_kin(b, r):
        v = b["v"] + np.cross(b["w"], r)
        acc = b["acc"] + np.cross(b["alpha"], r) + np.cross(b["w"], np.cross(b["w"], r))
        return v, acc

    res = np.zeros(5)
    for body, r, F, M, mass, I_body in (
        ("tib", r_t, F_t, M_t, p["mt"], np.diag([p["Itx"], p["Ity"], p["Itz"]])),
        ("fem", r_f, F_f, M_f, p["mf"], np.diag([p["Ifx"], p["Ify"], p["Ifz"]])),
    ):
        b = tib if body == "tib" else fem
        _, acc = com_kin(b, r)
        I = b["R"] @ I_body @ b["R"].T
        F_star = F - mass * acc
        M_star = M - I @ b["alpha"] - np.cross(b["w"], I @ b["w"])
        for k in range(5):  # partial velocities: velocities are linear in u, so difference exactly
            du = np.zeros(5)
            du[k] = 1.0
            tb1, fb1 = _bodies(q, u + du, qdd, th, thd, thdd)
            tb0, fb0 = _bodies(q, u, qdd, th, thd, thdd)
            b1, b0 = (tb1, tb0) if body == "tib" else (fb1, fb0)
            dv = com_kin(b1, r)[0] - com_kin(b0, r)[0]
            dw = b1["w"] - b0["w"]
            res[k] += F_star @ dv + M_star @ dw
    return res


def _random_case(rng):
    mp = MachineParameters(
        tibial_mass_kg=rng.uniform(2, 6), tibial_com_mm=tuple(rng.uniform(-50, 50, 3)),
        tibial_inertia_kgmm2=tuple(rng.uniform(5e3, 3e4, 3)),
        femoral_mass_kg=rng.uniform(4, 10), femoral_com_mm=tuple(rng.uniform(-50, 50, 3)),
        femoral_inertia_kgmm2=tuple(rng.uniform(5e3, 3e4, 3)), gravity_mm_s2=rng.uniform(0, 9810),
        ap_damping_Ns_per_mm=rng.uniform(0, 2), ml_damping_Ns_per_mm=rng.uniform(0, 2),
        ie_damping_Nmms_per_rad=rng.uniform(0, 500), si_damping_Ns_per_mm=rng.uniform(0, 5),
        vv_damping_Nmms_per_rad=rng.uniform(0, 5e3),
    )
    q = np.r_[rng.uniform(-5, 5, 2), rng.uniform(-0.3, 0.3), rng.uniform(-5, 5), rng.uniform(-0.3, 0.3)]
    u = rng.uniform(-50, 50, 5) * np.array([1, 1, 0.05, 1, 0.05])
    flex = (rng.uniform(0, 1.2), rng.uniform(-5, 5), rng.uniform(-100, 100))
    loads = np.r_[rng.uniform(-300, 300), rng.uniform(0, 3000), rng.uniform(-100, 100),
                  rng.uniform(-2e4, 2e4, 3)]
    applied = (rng.uniform(0, 3000), rng.uniform(-300, 300), rng.uniform(-6e3, 6e3))
    return mp, q, u, flex, loads, applied


@pytest.mark.parametrize("seed", range(8))
def test_generated_equations_match_newton_euler(seed):
    rng = np.random.default_rng(seed)
    mp, q, u, flex, loads, applied = _random_case(rng)
    qdd = equations.accelerations(q, u, flex, loads, applied, mp.vector())
    res = _newton_euler_residual(q, u, qdd, flex, loads, applied, mp)
    scale = np.array([300, 300, 2e4, 3000, 2e4])  # N, N mm: size of the terms balanced
    assert np.max(np.abs(res) / scale) < 1e-9, res
    # and the check can fail: a wrong acceleration leaves a residual
    wrong = _newton_euler_residual(q, u, qdd * 1.01 + 1.0, flex, loads, applied, mp)
    assert np.max(np.abs(wrong) / scale) > 1e-6


def test_mass_matrix_symmetric_positive_definite():
    rng = np.random.default_rng(11)
    for _ in range(5):
        mp, q, _, flex, _, _ = _random_case(rng)
        M = equations.mass_matrix(q, flex[0], mp.vector())
        assert np.allclose(M, M.T)
        assert np.all(np.linalg.eigvalsh(M) > 0)


def test_regenerating_gives_the_committed_equations():
    sympy = pytest.importorskip("sympy")
    from kneesim.dynamics import derive

    source = derive.generate_source()
    committed = derive.GENERATED.read_text()
    version = re.search(r"sympy ([^)]+)\)", committed).group(1)
    if version == sympy.__version__:
        assert source == committed, "generated/eom.py is stale: run python -m kneesim.dynamics.derive"
    # whatever the sympy version, the expressions must agree numerically
    ns: dict = {}
    exec(compile(source, "<regenerated eom>", "exec"), ns)
    rng = np.random.default_rng(3)
    for _ in range(5):
        mp, q, u, flex, loads, applied = _random_case(rng)
        p = mp.vector()
        q, u, loads, applied, p = (np.asarray(v, dtype=float) for v in (q, u, loads, applied, p))
        m_new, m_old, f_new, f_old = np.empty((5, 5)), np.empty((5, 5)), np.empty(5), np.empty(5)
        ns["mass_matrix_into"](q, flex[0], p, m_new)
        eom.mass_matrix_into(q, flex[0], p, m_old)
        ns["forcing_into"](q, u, *flex, loads, applied, p, f_new)
        eom.forcing_into(q, u, *flex, loads, applied, p, f_old)
        np.testing.assert_allclose(m_new, m_old, rtol=1e-12)
        np.testing.assert_allclose(f_new, f_old, rtol=1e-10, atol=1e-9)


def test_relative_pose_is_tibia_inverse_times_femur():
    rng = np.random.default_rng(5)
    for _ in range(10):
        a, m, s = rng.uniform(-10, 10, 3)
        psi, phi, th = rng.uniform(-0.5, 0.5, 2).tolist() + [rng.uniform(0, 1.5)]
        Tt, Tf = np.eye(4), np.eye(4)
        Tt[:3, :3], Tt[:3, 3] = _ry(psi), (a, 0, m)
        Tf[:3, :3], Tf[:3, 3] = _rx(phi) @ _rz(th), (0, s, 0)
        expected = matrix_to_pose(np.linalg.inv(Tt) @ Tf)
        pose = relative_pose([a, m, psi, s, phi], th)
        np.testing.assert_allclose(pose, expected, atol=1e-10)
        np.testing.assert_allclose(
            machine_coordinates(pose), [a, m, np.degrees(psi), s, np.degrees(phi), np.degrees(th)], atol=1e-10
        )
    # zero coordinates = pose zero
    np.testing.assert_array_equal(relative_pose(np.zeros(5), 0.0), np.zeros(6))


def test_machine_parameters_reject_nonsense():
    with pytest.raises(ValueError, match="femoral_mass_kg"):
        MachineParameters(femoral_mass_kg=0.0)
    with pytest.raises(ValueError, match="tibial_inertia_kgmm2"):
        MachineParameters(tibial_inertia_kgmm2=(1.0, -1.0, 1.0))
    with pytest.raises(ValueError, match="si_damping"):
        MachineParameters(si_damping_Ns_per_mm=-1.0)
    d = MachineParameters().as_dict()
    assert set(d) == {f.name for f in dataclasses.fields(MachineParameters)}
