"""Elastic-foundation pressure laws: penetration (mm) of a thin layer to contact pressure (MPa).

A thin elastic layer of thickness ``h`` (mm) on a rigid backing, Young's modulus ``E`` (MPa) and
Poisson's ratio ``nu``, compressed by ``d`` (mm) at a point, carries the local pressure

- linear (small strain):     ``p = K d / h``
- nonlinear (large strain):  ``p = -K ln(1 - d / h)``

with the foundation (constrained, oedometric) modulus ``K = (1 - nu) E / ((1 + nu)(1 - 2 nu))``
(MPa). Both laws agree to first order in ``d / h``. ``d <= 0`` (no contact) gives ``p = 0``.

Past the layer (``d >= h``) the nonlinear law is infinite. The laws never raise inside a
simulation: the strain ratio ``d / h`` is capped at :data:`MAX_STRAIN_RATIO` for the nonlinear
law (``p = -K ln(1 - 0.999) ~ 6.9 K``), and callers report the uncapped maximum ratio
(:attr:`kneesim.contact.ef.ContactState.max_penetration_ratio`) so that a simulation can stop with a
clear message when it exceeds 1. The linear law is used as is for any ``d``.

Defaults (UHMWPE): ``E = 463 MPa``, ``nu = 0.46`` as in the Fregly group's elastic-foundation
total-knee models (e.g. Bei & Fregly 2004, Med Eng Phys 26:777-789); layer thickness ``h = 8 mm``.
See docs/contact.md for the sources and what could not be verified.
"""

from __future__ import annotations

import numpy as np

UHMWPE_MODULUS_MPA = 463.0
UHMWPE_POISSON = 0.46
DEFAULT_THICKNESS_MM = 8.0
LAWS = ("linear", "nonlinear")
MAX_STRAIN_RATIO = 0.999  # nonlinear law: d/h is capped here, finite p (~6.9 K)


def foundation_modulus_mpa(E_mpa: float, nu: float) -> float:
    """Foundation modulus ``K = (1 - nu) E / ((1 + nu)(1 - 2 nu))`` (MPa) of a layer.

    E_mpa: Young's modulus (MPa, > 0). nu: Poisson's ratio, in [0, 0.5).
    Raises ValueError naming the bad value.
    """
    E = float(E_mpa)
    v = float(nu)
    if not np.isfinite(E) or E <= 0.0:
        raise ValueError(f"Young's modulus must be a finite positive number of MPa, got {E_mpa!r}")
    if not np.isfinite(v) or not (0.0 <= v < 0.5):
        raise ValueError(f"Poisson's ratio must be in [0, 0.5), got {nu!r}")
    return (1.0 - v) * E / ((1.0 + v) * (1.0 - 2.0 * v))


def check_law(law: str) -> str:
    """Return ``law`` if it names a pressure law (``linear`` or ``nonlinear``), else ValueError."""
    if law not in LAWS:
        raise ValueError(f"pressure law must be one of {', '.join(LAWS)}; got {law!r}")
    return law


def pressure_mpa(penetration_mm, K_mpa: float, thickness_mm: float, law: str = "linear") -> np.ndarray:
    """Contact pressure (MPa) of each penetration, same shape as ``penetration_mm``.

    penetration_mm: array (any shape) of layer compressions ``d`` (mm); ``d <= 0`` gives 0.
    K_mpa: foundation modulus (MPa, see :func:`foundation_modulus_mpa`).
    thickness_mm: layer thickness ``h`` (mm, > 0).
    law: ``"linear"`` (``K d / h``) or ``"nonlinear"`` (``-K ln(1 - d/h)``, ``d/h`` capped at
    :data:`MAX_STRAIN_RATIO`).
    """
    check_law(law)
    if not thickness_mm > 0.0:
        raise ValueError(f"layer thickness must be > 0 mm, got {thickness_mm!r}")
    ratio = np.maximum(np.asarray(penetration_mm, dtype=float), 0.0) / thickness_mm
    if law == "linear":
        return K_mpa * ratio
    return -K_mpa * np.log1p(-np.minimum(ratio, MAX_STRAIN_RATIO))


def _penetration_moments(d_c, a, b):
    """Means of ``d+`` and ``(d+)^2`` (mm, mm^2) over an element on which the penetration varies
    linearly, ``d = d_c + xi a + zeta b`` with ``xi, zeta`` uniform on [-1, 1].

    d_c, a, b: (k,) mm (centre penetration, half-ranges along the element's two edges).
    Closed forms (written by hand: no library integrates a clipped linear field): fully in
    contact ``E[d] = d_c``, ``E[d^2] = d_c^2 + (a^2 + b^2)/3``; partly in contact, the 2-D
    divided difference of the twice-integrated ``(u+)^k`` over the four corners, or the 1-D one
    when one half-range is negligible (the 2-D form would cancel catastrophically).
    """
    d_c = np.asarray(d_c, dtype=float)
    a, b = np.abs(np.asarray(a, dtype=float)), np.abs(np.asarray(b, dtype=float))
    a, b = np.maximum(a, b), np.minimum(a, b)  # a >= b
    m1 = np.maximum(d_c, 0.0)
    m2 = m1 * m1 + (a * a + b * b) / 3.0 * (d_c >= a + b)
    part = np.flatnonzero(np.abs(d_c) < a + b)
    if part.size == 0:
        return m1, m2
    c, pa, pb = d_c[part], a[part], b[part]
    flat = pb < 1e-5 * pa  # 1-D: the neglected b smoothing is ~ (b/a)^2 relative, < 1e-10
    pb_safe = np.where(flat, 1.0, pb)
    pos = lambda u: np.maximum(u, 0.0)  # noqa: E731
    corners = (c + pa + pb, c + pa - pb, c - pa + pb, c - pa - pb)
    sign = (1.0, -1.0, -1.0, 1.0)
    two1 = sum(s * pos(u) ** 3 for s, u in zip(sign, corners)) / (24.0 * pa * pb_safe)
    two2 = sum(s * pos(u) ** 4 for s, u in zip(sign, corners)) / (48.0 * pa * pb_safe)
    one1 = (pos(c + pa) ** 2 - pos(c - pa) ** 2) / (4.0 * pa)
    one2 = (pos(c + pa) ** 3 - pos(c - pa) ** 3) / (6.0 * pa)
    m1[part] = np.where(flat, one1, two1)
    m2[part] = np.where(flat, one2, two2)
    return m1, m2


def element_pressure_mpa(d_centre_mm, half_range_a_mm, half_range_b_mm, K_mpa: float, thickness_mm: float,
                         law: str = "linear") -> np.ndarray:
    """Element-mean contact pressure (MPa), shape (k,), for penetrations varying linearly across
    each element: ``d = d_c + xi a + zeta b`` over the element, ``xi, zeta`` uniform on [-1, 1].

    d_centre_mm: (k,) centre penetration d_c (mm, may be < 0: clear centre, corner in contact).
    half_range_a_mm, half_range_b_mm: (k,) mm, how much d changes from the centre to the middle
    of each pair of opposite edges (0, 0: the centre value, :func:`pressure_mpa`).
    linear law: exact mean ``K E[d+] / h``. nonlinear law: ``p(d*) E[d+] / d*`` with
    ``d* = E[(d+)^2] / E[d+]`` (exact to second order in the half-ranges over h, and exact for
    the linear law), so both laws stay smooth as an element enters contact.
    """
    check_law(law)
    m1, m2 = _penetration_moments(d_centre_mm, half_range_a_mm, half_range_b_mm)
    if law == "linear":
        return pressure_mpa(m1, K_mpa, thickness_mm, law)
    pos = m1 > 0
    d_star = np.where(pos, m2 / np.where(pos, m1, 1.0), 0.0)
    return pressure_mpa(d_star, K_mpa, thickness_mm, law) * np.where(pos, m1 / np.where(pos, d_star, 1.0), 0.0)
