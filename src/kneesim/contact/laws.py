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
