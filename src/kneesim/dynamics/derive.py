"""Derive the Stanmore-simulator equations of motion with Kane's method and write them as Python.

Run ``python -m kneesim.dynamics.derive`` to regenerate ``kneesim/dynamics/generated/eom.py``
(committed, so that importing kneesim never needs sympy and the expressions can be reviewed).
Each expression set is written once, as a function filling a preallocated array
(``mass_matrix_into``, ``forcing_into``), which Python callers (``kneesim.dynamics.equations``)
run as it is and ``kneesim.dynamics.compiled`` compiles unchanged with numba;
``tests/test_dynamics.py`` checks that regenerating gives the same expressions.

Model (docs/dynamics.md): ground frame N (x anterior, y superior, z lateral).
- Tibial carriage B: origin at ``(a, 0, m)`` (AP ``a``, ML ``m``, mm), rotated ``psi`` (rad) about
  N.y. Its frame is the insert frame.
- Femoral assembly F: origin at ``(0, s, 0)`` (SI ``s``, mm), rotated ``phi`` (rad, varus-valgus)
  about N.x, then the prescribed flexion ``theta(t)`` (rad) about the rotated z axis. Its frame
  is the femoral-component frame.
Free coordinates ``q = [a, m, psi, s, phi]``, speeds ``u = dq/dt``.

Units are consistent: mm, s, tonne (1 t = 1000 kg), N, N*mm, rad; 1 t*mm/s^2 = 1 N.

Loads (all as inputs of the generated functions):
- contact ``[Fx, Fy, Fz, Tx, Ty, Tz]`` (N, N*mm): insert on femur, insert (B) frame, torque about
  the insert origin; applied to the femur at its origin with torque ``T - p x F`` (p = femoral
  origin in B) and the opposite wrench on the tibia;
- axial force ``f_ax`` (N, compressive > 0) on the femur along -N.y through its origin;
- AP force ``f_ap`` (N) on the tibia along +N.x, IE torque ``t_ie`` (N*mm) on the tibia about +N.y
  (restraint springs are added to these by the caller);
- gravity ``g`` (mm/s^2) along -N.y on both centres of mass; viscous damping ``c_*`` on each
  free coordinate.
"""

from __future__ import annotations

import pathlib

import sympy as sm
import sympy.physics.mechanics as me
from sympy.printing.pycode import PythonCodePrinter

GENERATED = pathlib.Path(__file__).with_name("generated") / "eom.py"

Q_NAMES = ("a", "m", "psi", "s", "phi")
PARAM_NAMES = (
    "mt", "rtx", "rty", "rtz", "Itx", "Ity", "Itz",
    "mf", "rfx", "rfy", "rfz", "Ifx", "Ify", "Ifz",
    "g", "c_a", "c_m", "c_psi", "c_s", "c_phi",
)
LOAD_NAMES = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
APPLIED_NAMES = ("f_ax", "f_ap", "t_ie")


def derive() -> dict:
    """Return the symbols and the mass matrix ``M`` (5, 5) and forcing ``f`` (5,) of
    ``M(q, theta) du/dt = f(q, u, theta, theta', theta'', loads, applied)``."""
    t = me.dynamicsymbols._t
    q = me.dynamicsymbols("a m psi s phi")
    u = me.dynamicsymbols("u_a u_m u_psi u_s u_phi")
    theta = me.dynamicsymbols("theta")
    a, m, psi, s, phi = q
    p = dict(zip(PARAM_NAMES, sm.symbols(PARAM_NAMES, real=True)))
    Fx, Fy, Fz, Tx, Ty, Tz = sm.symbols(LOAD_NAMES, real=True)
    f_ax, f_ap, t_ie = sm.symbols(APPLIED_NAMES, real=True)

    N = me.ReferenceFrame("N")
    B = N.orientnew("B", "Axis", [psi, N.y])
    V = N.orientnew("V", "Axis", [phi, N.x])
    F = V.orientnew("F", "Axis", [theta, V.z])
    O = me.Point("O")
    O.set_vel(N, 0)
    Ot = O.locatenew("Ot", a * N.x + m * N.z)
    Of = O.locatenew("Of", s * N.y)
    Ct = Ot.locatenew("Ct", p["rtx"] * B.x + p["rty"] * B.y + p["rtz"] * B.z)
    Cf = Of.locatenew("Cf", p["rfx"] * F.x + p["rfy"] * F.y + p["rfz"] * F.z)
    for pt in (Ot, Of, Ct, Cf):
        pt.set_vel(N, pt.pos_from(O).dt(N))

    tib = me.RigidBody("tibia", Ct, B, p["mt"], (me.inertia(B, p["Itx"], p["Ity"], p["Itz"]), Ct))
    fem = me.RigidBody("femur", Cf, F, p["mf"], (me.inertia(F, p["Ifx"], p["Ify"], p["Ifz"]), Cf))

    Fc = Fx * B.x + Fy * B.y + Fz * B.z
    Tc = Tx * B.x + Ty * B.y + Tz * B.z
    Tf = Tc - Of.pos_from(Ot).cross(Fc)  # contact torque about the femoral origin
    loads = [
        (Of, Fc - f_ax * N.y - p["c_s"] * u[3] * N.y),
        (F, Tf - p["c_phi"] * u[4] * N.x),
        (Ot, -Fc + f_ap * N.x - p["c_a"] * u[0] * N.x - p["c_m"] * u[1] * N.z),
        (B, -Tc + t_ie * N.y - p["c_psi"] * u[2] * N.y),
        (Cf, -p["mf"] * p["g"] * N.y),
        (Ct, -p["mt"] * p["g"] * N.y),
    ]
    kane = me.KanesMethod(N, q_ind=q, u_ind=u, kd_eqs=[qi.diff(t) - ui for qi, ui in zip(q, u)])
    kane.kanes_equations([tib, fem], loads)

    qs = sm.symbols("q_a q_m q_psi q_s q_phi", real=True)
    us = sm.symbols("u_a u_m u_psi u_s u_phi", real=True)
    th, thd, thdd = sm.symbols("th thd thdd", real=True)
    subs = {theta.diff(t, 2): thdd, theta.diff(t): thd}
    subs2 = dict(zip(q, qs)) | dict(zip(u, us)) | {theta: th}
    M = sm.simplify(kane.mass_matrix.subs(subs).subs(subs2))
    f = kane.forcing.subs(kane.kindiffdict()).subs(subs).subs(subs2)
    f = sm.Matrix([sm.expand(sm.trigsimp(fi)) for fi in f])
    return {
        "M": M, "f": f, "q": qs, "u": us, "theta": (th, thd, thdd), "params": tuple(p.values()),
        "loads": (Fx, Fy, Fz, Tx, Ty, Tz), "applied": (f_ax, f_ap, t_ie),
    }


def _index(names, seq: str) -> str:
    """One indexed read per name: works on arrays inside numba (no tuple unpacking of arrays)."""
    return "".join(f"    {n} = {seq}[{i}]\n" for i, n in enumerate(names))


def _body(exprs, out_shape: tuple[int, ...]) -> str:
    """Python source computing ``exprs`` (flat list) with common subexpressions shared, written
    into the preallocated array ``out`` of ``out_shape``."""
    repl, reduced = sm.cse(exprs, symbols=sm.numbered_symbols("x"), optimizations="basic")
    printer = PythonCodePrinter({"fully_qualified_modules": False})
    lines = [f"    {sym} = {printer.doprint(ex)}\n" for sym, ex in repl]
    vals = [printer.doprint(ex) for ex in reduced]
    if len(out_shape) == 2:
        idx = [f"{i}, {j}" for i in range(out_shape[0]) for j in range(out_shape[1])]
    else:
        idx = [str(i) for i in range(out_shape[0])]
    lines += [f"    out[{k}] = {v}\n" for k, v in zip(idx, vals)]
    return "".join(lines)


def generate_source() -> str:
    """The text of ``generated/eom.py`` (deterministic for a given sympy version)."""
    d = derive()
    M, f = d["M"], d["f"]
    head = (
        '"""GENERATED by kneesim.dynamics.derive (sympy ' + sm.__version__ + ') - do not edit.\n\n'
        "Stanmore-simulator equations of motion M(q, theta) du/dt = f(...), units mm, s, t, N, rad\n"
        "(see kneesim/dynamics/derive.py and docs/dynamics.md). q = [a, m, psi, s, phi].\n"
        '"""\n\n'
        "from math import cos, sin\n\n"
        f"PARAM_NAMES = {PARAM_NAMES!r}\n\n\n"
    )
    mass_into = (
        "def mass_matrix_into(q, th, p, out):\n"
        '    """M (t, t*mm, t*mm^2) at coordinates q and flexion th (rad), written into the (5, 5)\n'
        "    float array ``out``; q, p: float arrays. Array-only (indexed reads and writes), so\n"
        '    numba compiles it unchanged (kneesim.dynamics.compiled)."""\n'
        + _index(d["q"], "q") + _index(d["params"], "p") + _body(list(M), (5, 5))
    )
    forcing_into = (
        "\n\ndef forcing_into(q, u, th, thd, thdd, loads, applied, p, out):\n"
        '    """f (N and N*mm): generalized active minus velocity-dependent inertia forces, written\n'
        '    into the (5,) float array ``out``. loads: [Fx, Fy, Fz N, Tx, Ty, Tz N*mm] insert on femur\n'
        '    (insert frame, about its origin); applied: [f_ax N (compressive > 0), f_ap N (+x on\n'
        '    tibia), t_ie N*mm (+y on tibia)]. All inputs float arrays; array-only, numba-compilable."""\n'
        + _index(d["q"], "q") + _index(d["u"], "u") + _index(d["loads"], "loads")
        + _index(d["applied"], "applied") + _index(d["params"], "p")
        + _body(list(f), (5,))
    )
    return head + mass_into + forcing_into


def main() -> None:
    GENERATED.parent.mkdir(exist_ok=True)
    GENERATED.write_text(generate_source())
    print(f"wrote {GENERATED}")


if __name__ == "__main__":
    main()
