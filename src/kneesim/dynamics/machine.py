"""The Stanmore knee simulator as a mechanism: its parameters and its coordinates.

Machine coordinates (ground frame: x anterior, y superior, z lateral; docs/dynamics.md):
- tibial carriage: AP translation ``a`` (mm, along x), ML translation ``m`` (mm, along z),
  internal-external rotation ``psi`` (about y; > 0 turns the tibia's anterior medially,
  i.e. tibial internal rotation of a right knee);
- femoral assembly: SI translation ``s`` (mm, along y), varus-valgus ``phi`` (about x) and the
  prescribed flexion ``theta`` (about the VV-rotated z axis).
``T_tib = Trans(a, 0, m) Ry(psi)`` and ``T_fem = Trans(0, s, 0) Rx(phi) Rz(theta)``; both frames are
the insert and femoral-component frames, coinciding at all-zero coordinates (pose zero). The
relative pose (femur in insert, docs/conventions.md) is therefore
``(xt, yt, zt) = Ry(-psi) (-a, s, -m)``, ``xr = phi``, ``yr = -psi``, ``zr = theta``.

Internally angles are rad and masses tonnes (consistent mm-s-t-N units); the public fields say
their units.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

MACHINE_COLUMNS = (
    "time_s", "tibial_ap_mm", "tibial_ml_mm", "tibial_ie_deg",
    "femoral_si_mm", "femoral_vv_deg", "femoral_flexion_deg",
)
KG_TO_T = 1e-3


@dataclass(frozen=True)
class MachineParameters:
    """Masses, inertias, gravity and damping of the simulator (defaults: docs/dynamics.md).

    Inertias are principal moments about each body's centre of mass along its body axes
    (kg*mm^2); centres of mass are in the body frame (mm). Damping is viscous on each free
    coordinate (fixture bearings and the contact's own hysteresis, lumped).
    """

    tibial_mass_kg: float = 4.0
    tibial_com_mm: tuple[float, float, float] = (0.0, -40.0, 0.0)
    tibial_inertia_kgmm2: tuple[float, float, float] = (9700.0, 17000.0, 9700.0)
    femoral_mass_kg: float = 8.0
    femoral_com_mm: tuple[float, float, float] = (0.0, 30.0, 0.0)
    femoral_inertia_kgmm2: tuple[float, float, float] = (24600.0, 16300.0, 21700.0)
    gravity_mm_s2: float = 0.0
    ap_damping_Ns_per_mm: float = 0.1
    ml_damping_Ns_per_mm: float = 0.1
    ie_damping_Nmms_per_rad: float = 200.0
    si_damping_Ns_per_mm: float = 2.0
    vv_damping_Nmms_per_rad: float = 5000.0

    def __post_init__(self):
        for name in ("tibial_mass_kg", "femoral_mass_kg"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MachineParameters.{name} must be > 0, got {getattr(self, name)}")
        for name in ("tibial_inertia_kgmm2", "femoral_inertia_kgmm2"):
            vals = getattr(self, name)
            if len(vals) != 3 or not all(v > 0 for v in vals):
                raise ValueError(f"MachineParameters.{name} must be 3 values > 0, got {vals}")
        for name in ("tibial_com_mm", "femoral_com_mm"):
            vals = getattr(self, name)
            if len(vals) != 3 or not all(np.isfinite(vals)):
                raise ValueError(f"MachineParameters.{name} must be 3 finite values, got {vals}")
        for name in (
            "ap_damping_Ns_per_mm", "ml_damping_Ns_per_mm", "ie_damping_Nmms_per_rad",
            "si_damping_Ns_per_mm", "vv_damping_Nmms_per_rad",
        ):
            if not getattr(self, name) >= 0:
                raise ValueError(f"MachineParameters.{name} must be >= 0, got {getattr(self, name)}")

    def vector(self) -> tuple[float, ...]:
        """The parameters in the order of ``generated.eom.PARAM_NAMES`` (mm, s, t, N, rad)."""
        return (
            self.tibial_mass_kg * KG_TO_T, *map(float, self.tibial_com_mm),
            *(v * KG_TO_T for v in self.tibial_inertia_kgmm2),
            self.femoral_mass_kg * KG_TO_T, *map(float, self.femoral_com_mm),
            *(v * KG_TO_T for v in self.femoral_inertia_kgmm2),
            float(self.gravity_mm_s2),
            float(self.ap_damping_Ns_per_mm), float(self.ml_damping_Ns_per_mm),
            float(self.ie_damping_Nmms_per_rad),
            float(self.si_damping_Ns_per_mm), float(self.vv_damping_Nmms_per_rad),
        )

    def as_dict(self) -> dict:
        """JSON-able copy of the fields."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def relative_pose(q, theta_rad: float) -> np.ndarray:
    """Pose (6,) [xt, yt, zt mm, xr, yr, zr deg] of the femur in the insert frame from machine
    coordinates ``q = [a mm, m mm, psi rad, s mm, phi rad]`` and flexion ``theta_rad``."""
    a, m, psi, s, phi = q
    c, sn = np.cos(psi), np.sin(psi)
    # Ry(-psi) @ (-a, s, -m)
    return np.array([
        -c * a + sn * m, s, -sn * a - c * m,
        np.degrees(phi), -np.degrees(psi), np.degrees(theta_rad),
    ])


def machine_coordinates(pose) -> np.ndarray:
    """Inverse of :func:`relative_pose` for poses (n, 6) or (6,) [mm, deg]: machine coordinates
    ``[a mm, m mm, psi deg, s mm, phi deg, theta deg]`` of the same shape."""
    pose = np.asarray(pose, dtype=float)
    x, y, z, xr, yr, zr = np.moveaxis(pose, -1, 0)
    psi = -np.radians(yr)
    c, sn = np.cos(psi), np.sin(psi)
    # (-a, s, -m) = Ry(psi) @ (x, y, z)
    a = -(c * x + sn * z)
    m = -(-sn * x + c * z)
    return np.stack([a, m, np.degrees(psi), y, xr, zr], axis=-1)
