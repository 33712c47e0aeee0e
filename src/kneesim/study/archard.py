"""Archard wear of the insert's EF elements over one sampled cycle of motion.

Archard's law: worn volume = k x normal load x sliding distance; per unit area of the insert,
worn depth = k x contact pressure x sliding distance (:func:`archard_depth_mm`). Over one cycle
sampled at poses ``q_0 .. q_m`` (time order), the depth of element ``i`` is

    ``w_i = k * sum_j pbar_ij * s_ij``,  ``pbar_ij = (p_i(q_j) + p_i(q_j+1)) / 2``,

with ``p_i`` the element's EF pressure at a pose (the EF model's own ``evaluate``, so a worn
model gives the pressures on the worn surface) and ``s_ij`` the distance the femoral surface
slides over the element between the two samples (:func:`sliding_mm`): the tangential (element
plane) part of the relative velocity of the femoral surface at the element, from the full
rigid-body relative motion (translation and rotation), times the interval. The femoral frame
moves from ``(R_j, p_j)`` to ``(R_j+1, p_j+1)`` (``x = R x_f + p``, docs/conventions.md); with
the rotation vector ``phi`` of ``R_j+1 R_j^T`` and ``dp = p_j+1 - p_j`` the femoral surface at a
fixed insert point ``x`` moves by ``phi x (x - (p_j + p_j+1)/2) + dp`` (the midpoint rule of a
constant twist: exact for a pure translation and for a rotation about a fixed axis). ``x`` is
the femoral surface point over the element: its (worn) centre lowered by the mean penetration
of the interval along its normal.

No library computes per-element Archard wear from an EF model, hence written here; the
rotation vector comes from scipy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from kneesim.geometry.grid import LATERAL, MEDIAL
from kneesim.geometry.pose import pose_to_transform

M_PER_MM = 1e-3
# Archard coefficient of conventional UHMWPE on CoCr used by default (mm^3/(N m)); its source and
# the rate it gives are in docs/wear.md.
DEFAULT_WEAR_COEFFICIENT_MM3_PER_NM = 1.0e-7
WEAR_COEFFICIENT_SOURCE = (
    "1e-7 mm^3/(N m): the low end of the 1e-7..5e-7 range of Archard coefficients for conventional "
    "UHMWPE used in EF + Archard TKR wear models (Fregly et al. 2005, J Biomech 38:305, and later; "
    "range not checked against the full texts); chosen so that the built-in implant's rate under "
    "the built-in ISO 14243-1-like profile lies in the range of ISO force-controlled simulator "
    "tests (docs/wear.md)")


def archard_depth_mm(k_mm3_per_Nm: float, pressure_mpa, sliding_mm):
    """Worn depth (mm) = k [mm^3/(N m)] x p [N/mm^2] x s [mm] x 1e-3 [m/mm] (any shapes)."""
    return k_mm3_per_Nm * np.asarray(pressure_mpa) * np.asarray(sliding_mm) * M_PER_MM


def sliding_mm(pose_a, pose_b, points_mm, normals) -> np.ndarray:
    """Distance (n,) mm the femoral surface slides over the insert points ``points_mm`` (n, 3)
    (insert frame) with unit normals ``normals`` (n, 3) as the pose goes from ``pose_a`` to
    ``pose_b`` (6,) [mm, deg]: the tangential part of the relative rigid motion (module
    docstring)."""
    Ra, pa = pose_to_transform(pose_a)
    Rb, pb = pose_to_transform(pose_b)
    phi = Rotation.from_matrix(Rb @ Ra.T).as_rotvec()  # rad, insert frame
    move = np.cross(phi, np.asarray(points_mm) - 0.5 * (pa + pb)) + (pb - pa)
    tangential = move - np.einsum("ij,ij->i", move, normals)[:, None] * normals
    return np.linalg.norm(tangential, axis=1)


@dataclass(frozen=True, eq=False)
class CycleWear:
    """Archard wear of one cycle on one (possibly worn) EF model.

    depth_mm: (n,) worn depth per element over the cycle (mm).
    sliding_mm: (n,) distance the femur slid over each element while it was loaded (mm).
    max_pressure_mpa: (n,) largest pressure of each element over the cycle (MPa).
    normal_force_n: (m,) total normal element force sum(p A) at each sample (N).
    contact_paths_mm: (m, 2, 2) pressure-weighted contact centre ``[x, z]`` (mm, insert frame) of
    the medial (row 0) and lateral (row 1) compartment at each sample; NaN where unloaded.
    contact_depth_mm: (m, 2) the cycle's depth averaged over each compartment's elements in
    contact at each sample, weighted by their areas (mm; NaN where unloaded): how far that
    contact sinks per cycle of this wear to carry the same load (exactly, for a linear layer
    and an unchanged contact area; :func:`kneesim.study.wear_mapping.sunk_poses`).
    """

    depth_mm: np.ndarray
    sliding_mm: np.ndarray
    max_pressure_mpa: np.ndarray
    normal_force_n: np.ndarray
    contact_paths_mm: np.ndarray
    contact_depth_mm: np.ndarray

    def volume_mm3(self, areas_mm2) -> float:
        """Worn volume (mm^3) = sum of depth x element area."""
        return float(self.depth_mm @ np.asarray(areas_mm2))


def cycle_wear(model, poses, k_mm3_per_Nm: float) -> CycleWear:
    """Archard wear of one cycle of ``poses`` (m, 6) [mm, deg] (time order, m >= 2) on the EF
    ``model`` (:class:`kneesim.contact.ef.EFContactModel`, worn or not: its ``surface_grid``
    gives the element centres and normals) with the wear coefficient ``k_mm3_per_Nm``
    (mm^3/(N m)). See the module docstring. The depths are along the element normals; the
    worn volume is ``depth @ model.grid.areas``."""
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 6 or poses.shape[0] < 2:
        raise ValueError(f"cycle_wear: poses must be (m >= 2, 6) [mm, deg], got shape {poses.shape}")
    if not (np.isfinite(k_mm3_per_Nm) and k_mm3_per_Nm >= 0):
        raise ValueError(f"wear coefficient must be finite and >= 0 mm^3/(N m), got {k_mm3_per_Nm!r}")
    grid = model.surface_grid  # the (worn) surface the pressures act on
    centers, normals, areas = grid.centers, grid.normals, grid.areas
    comp = np.asarray(grid.compartment)
    n, m = grid.n_elements, poses.shape[0]
    depth = np.zeros(n)
    slid = np.zeros(n)
    p_max = np.zeros(n)
    force = np.empty(m)
    paths = np.full((m, 2, 2), np.nan)
    carried = []  # per sample: (loaded elements, their areas mm^2)
    prev_p = prev_d = None
    for j, pose in enumerate(poses):
        state = model.evaluate(pose)
        p, d = state.pressure_mpa, state.penetration_mm
        pa = p * areas
        force[j] = pa.sum()
        on = np.flatnonzero(pa > 0)
        carried.append((on, areas[on]))
        for code in (MEDIAL, LATERAL):
            sel = comp == code
            w = pa[sel].sum()
            if w > 0:
                paths[j, code] = (pa[sel] @ centers[sel][:, [0, 2]]) / w
        np.maximum(p_max, p, out=p_max)
        if j > 0:
            loaded = np.flatnonzero((p > 0) | (prev_p > 0))
            if loaded.size:
                d_mid = 0.5 * (d[loaded] + prev_d[loaded])
                points = centers[loaded] - d_mid[:, None] * normals[loaded]
                s = sliding_mm(poses[j - 1], pose, points, normals[loaded])
                depth[loaded] += archard_depth_mm(k_mm3_per_Nm, 0.5 * (p[loaded] + prev_p[loaded]), s)
                slid[loaded] += s
        prev_p, prev_d = p, d
    contact_depth = np.full((m, 2), np.nan)
    for j, (on, f) in enumerate(carried):
        for code in (MEDIAL, LATERAL):
            sel = comp[on] == code
            if f[sel].sum() > 0:
                contact_depth[j, code] = (f[sel] @ depth[on[sel]]) / f[sel].sum()
    return CycleWear(depth_mm=depth, sliding_mm=slid, max_pressure_mpa=p_max, normal_force_n=force,
                     contact_paths_mm=paths, contact_depth_mm=contact_depth)


def wear_rate_mm3_per_Mc(model, poses, k_mm3_per_Nm: float) -> float:
    """Wear rate (mm^3 per million cycles) of one cycle of ``poses`` (m, 6) [mm, deg] on the EF
    ``model``: :func:`cycle_wear`'s volume on the model's grid areas x 1e6 (as
    :mod:`kneesim.study.wear` reports an update's rate)."""
    return cycle_wear(model, poses, k_mm3_per_Nm).volume_mm3(model.grid.areas) * 1e6
