"""Soft-tissue restraint springs on the tibial carriage, as ISO 14243-1 specifies them.

A load-controlled knee simulator replaces the missing ligaments by springs acting on the tibial
carriage: an anterior-posterior (AP) spring on its AP translation and an internal-external (IE)
spring on its rotation about the SI axis, each optionally with a dead band (a free zone around
the neutral position where the spring exerts nothing). Outside the dead band the restoring load
grows linearly from zero at the dead-band edge.

Sign conventions (frames of docs/conventions.md, right knee):

- ``tibial_ap_mm``: displacement of the tibial carriage from its neutral position along the
  insert's +x axis, mm; > 0 = **anterior** tibial displacement.
- ``tibial_ie_deg``: rotation of the tibial carriage from neutral about the insert's +y axis,
  deg; > 0 = tibial **internal** rotation.
- The returned force (N, along +x) and torque (N·mm, about +y) act on the tibial carriage and
  oppose the displacement, with the same signs as the profile's ``ap_force_N`` and
  ``ie_torque_Nm`` (kneesim.dynamics.profile).

With the femur's AP and IE position fixed, anterior tibial displacement ``d`` moves the femur
posteriorly on the insert (pose ``xt`` changes by ``-d``) and internal tibial rotation ``a``
changes the pose's ``yr`` by ``-a``; mapping carriage to pose is the simulator's job.

Sources and status of each preset's numbers: docs/loading.md (section "Restraints").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Restraint:
    """Piecewise-linear AP and IE restraint springs with dead bands.

    ap_anterior_N_per_mm: N/mm, stiffness against anterior tibial displacement (x > band).
    ap_posterior_N_per_mm: N/mm, stiffness against posterior tibial displacement (x < -band).
    ap_dead_band_mm: mm, half-width of the AP free zone (0 = none): no force for |x| <= band.
    ie_Nmm_per_deg: N·mm/deg, IE stiffness (same both ways).
    ie_dead_band_deg: deg, half-width of the IE free zone (0 = none).
    name: short name for the command line and outputs. source: where the numbers come from and
        whether they were verified against the standard's text.
    """

    ap_anterior_N_per_mm: float
    ap_posterior_N_per_mm: float
    ap_dead_band_mm: float
    ie_Nmm_per_deg: float
    ie_dead_band_deg: float
    name: str
    source: str

    def __post_init__(self):
        for f in ("ap_anterior_N_per_mm", "ap_posterior_N_per_mm", "ap_dead_band_mm",
                  "ie_Nmm_per_deg", "ie_dead_band_deg"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"restraint {self.name!r}: {f} must be a finite number >= 0, got {v!r}")

    def ap_force_N(self, tibial_ap_mm):
        """Restoring AP force (N, on the tibial carriage along +x) for AP displacement
        ``tibial_ap_mm`` (mm, > 0 anterior); scalar or array (same shape back)."""
        if isinstance(tibial_ap_mm, (int, float)):  # scalar fast path (one call per ODE right-hand side)
            x = float(tibial_ap_mm)
            k = self.ap_anterior_N_per_mm if x > 0.0 else self.ap_posterior_N_per_mm
            return -k * math.copysign(max(abs(x) - self.ap_dead_band_mm, 0.0), x)
        x = np.asarray(tibial_ap_mm, dtype=float)
        k = np.where(x > 0.0, self.ap_anterior_N_per_mm, self.ap_posterior_N_per_mm)
        return _shaped(-k * _beyond(x, self.ap_dead_band_mm))

    def ie_torque_Nmm(self, tibial_ie_deg):
        """Restoring IE torque (N·mm, on the tibial carriage about +y) for IE rotation
        ``tibial_ie_deg`` (deg, > 0 internal); scalar or array (same shape back)."""
        if isinstance(tibial_ie_deg, (int, float)):
            a = float(tibial_ie_deg)
            return -self.ie_Nmm_per_deg * math.copysign(max(abs(a) - self.ie_dead_band_deg, 0.0), a)
        a = np.asarray(tibial_ie_deg, dtype=float)
        return _shaped(-self.ie_Nmm_per_deg * _beyond(a, self.ie_dead_band_deg))

    def ap_stiffness_N_per_mm(self, tibial_ap_mm):
        """Local stiffness ``-d(ap_force_N)/dx`` (N/mm, >= 0; 0 inside the dead band), for Jacobians."""
        x = np.asarray(tibial_ap_mm, dtype=float)
        k = np.where(x > 0.0, self.ap_anterior_N_per_mm, self.ap_posterior_N_per_mm)
        return _shaped(np.where(np.abs(x) > self.ap_dead_band_mm, k, 0.0))

    def ie_stiffness_Nmm_per_deg(self, tibial_ie_deg):
        """Local stiffness ``-d(ie_torque_Nmm)/da`` (N·mm/deg, >= 0; 0 inside the dead band)."""
        a = np.asarray(tibial_ie_deg, dtype=float)
        return _shaped(np.where(np.abs(a) > self.ie_dead_band_deg, self.ie_Nmm_per_deg, 0.0))

    def describe(self) -> dict:
        """JSON-able record of every parameter (for summary.json and reports)."""
        return {
            "name": self.name,
            "ap_anterior_N_per_mm": self.ap_anterior_N_per_mm,
            "ap_posterior_N_per_mm": self.ap_posterior_N_per_mm,
            "ap_dead_band_mm": self.ap_dead_band_mm,
            "ie_Nmm_per_deg": self.ie_Nmm_per_deg,
            "ie_dead_band_deg": self.ie_dead_band_deg,
            "source": self.source,
        }


def _beyond(x: np.ndarray, band: float) -> np.ndarray:
    """Signed distance of ``x`` past the dead band ``[-band, band]`` (0 inside)."""
    return np.sign(x) * np.maximum(np.abs(x) - band, 0.0)


def _shaped(a: np.ndarray):
    return float(a) if np.ndim(a) == 0 else a


ISO_14243_1_2009_CR = Restraint(
    ap_anterior_N_per_mm=9.3,
    ap_posterior_N_per_mm=44.0,
    ap_dead_band_mm=2.5,
    ie_Nmm_per_deg=360.0,
    ie_dead_band_deg=6.0,
    name="iso2009-cr",
    source=(
        "ISO 14243-1:2009, cruciate-retaining set-up, as described secondarily: 44 N/mm posterior "
        "and 9.3 N/mm anterior tibial displacement, IE free within +/-6 deg (values quoted in "
        "kneesim issue 3, not checked against the standard's text); the AP dead band +/-2.5 mm "
        "and the IE stiffness 0.36 N·m/deg outside +/-6 deg are kneesim's reconstruction, "
        "not verified (see docs/loading.md)"
    ),
)

ISO_14243_1_2002 = Restraint(
    ap_anterior_N_per_mm=30.0,
    ap_posterior_N_per_mm=30.0,
    ap_dead_band_mm=0.0,
    ie_Nmm_per_deg=600.0,
    ie_dead_band_deg=0.0,
    name="iso2002",
    source=(
        "ISO 14243-1:2002 (first edition) as described secondarily: linear 30 N/mm AP and "
        "0.6 N·m/deg IE, no dead band (values quoted in kneesim issue 3, not checked against "
        "the standard's text)"
    ),
)

NONE = Restraint(
    ap_anterior_N_per_mm=0.0,
    ap_posterior_N_per_mm=0.0,
    ap_dead_band_mm=0.0,
    ie_Nmm_per_deg=0.0,
    ie_dead_band_deg=0.0,
    name="none",
    source="no restraint springs",
)

RESTRAINTS = {r.name: r for r in (ISO_14243_1_2009_CR, ISO_14243_1_2002, NONE)}
_ALIASES = {
    "iso_14243_1_2009_cr": "iso2009-cr", "iso2009cr": "iso2009-cr", "iso2009": "iso2009-cr",
    "iso_14243_1_2002": "iso2002", "iso-2002": "iso2002",
}


def restraint_by_name(name: str) -> Restraint:
    """The preset called ``name``: ``iso2009-cr``, ``iso2002`` or ``none`` (case-insensitive;
    the constant names such as ``ISO_14243_1_2009_CR`` work too). Unknown names raise
    ValueError listing the known ones."""
    key = str(name).strip().lower()
    key = _ALIASES.get(key, key)
    try:
        return RESTRAINTS[key]
    except KeyError:
        raise ValueError(
            f"unknown restraint {name!r}; known: {', '.join(RESTRAINTS)}"
        ) from None
