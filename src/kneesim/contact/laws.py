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
from numba import njit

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


@njit(cache=True)
def _moments_into(d_c, a_in, b_in, m1, m2):
    """Means of ``d+`` and ``(d+)^2`` (mm, mm^2) over each element on which the penetration
    varies linearly, ``d = d_c + xi a + zeta b`` with ``xi, zeta`` uniform on [-1, 1]; written
    into m1, m2 (k,). A compiled loop: a few hundred elements per call, where numpy's per-call
    overhead would dominate.

    Closed forms (by hand: no library integrates a clipped linear field): fully in contact
    ``E[d] = d_c``, ``E[d^2] = d_c^2 + (a^2 + b^2)/3``; partly in contact, the 2-D divided
    difference of the twice-integrated ``(u+)^k`` over the four corners, or the 1-D one when
    one half-range is negligible (the 2-D form would cancel catastrophically; the neglected
    smoothing is ~ (b/a)^2 < 1e-10 relative).
    """
    for k in range(d_c.shape[0]):
        c = d_c[k]
        a, b = abs(a_in[k]), abs(b_in[k])
        if b > a:
            a, b = b, a
        if c >= a + b:
            m1[k] = c
            m2[k] = c * c + (a * a + b * b) / 3.0
        elif c <= -(a + b):
            m1[k] = 0.0
            m2[k] = 0.0
        elif b < 1e-5 * a:
            hi, lo = c + a, max(c - a, 0.0)
            m1[k] = (hi * hi - lo * lo) / (4.0 * a)
            m2[k] = (hi * hi * hi - lo * lo * lo) / (6.0 * a)
        else:
            s1 = 0.0
            s2 = 0.0
            for u, sign in ((c + a + b, 1.0), (c + a - b, -1.0), (c - a + b, -1.0), (c - a - b, 1.0)):
                if u > 0.0:
                    s1 += sign * u * u * u
                    s2 += sign * u * u * u * u
            m1[k] = s1 / (24.0 * a * b)
            m2[k] = s2 / (48.0 * a * b)


def _penetration_moments(d_c, a, b):
    """(E[d+], E[(d+)^2]) (k,) mm, mm^2 of :func:`_moments_into` as new arrays."""
    d_c = np.ascontiguousarray(d_c, dtype=float)
    m1, m2 = np.empty_like(d_c), np.empty_like(d_c)
    _moments_into(d_c, np.ascontiguousarray(a, dtype=float), np.ascontiguousarray(b, dtype=float), m1, m2)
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
