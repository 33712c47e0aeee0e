"""The elastic-foundation (EF) contact model: pose in, element penetrations, pressures and loads out.

The insert carries a thin elastic layer discretised into elements (an :class:`ElementGrid`: centre
``c_i``, unit outward normal ``n_i``, area ``A_i``, insert frame, mm). At a pose, each element's
penetration ``d_i`` is measured along its normal into the rigid femoral surface by ray casting: a
ray starts at ``c_i - L n_i`` (``L`` = look-back distance, default the layer thickness ``h``) and
runs along ``+n_i``; its first hit on the femoral mesh at distance ``t`` gives ``d_i = L - t``
(``t > L``, or no hit: the femur is clear of that element). Pressure ``p_i`` follows from a law in
:mod:`kneesim.contact.laws` - by default integrated over the element (``quadrature="linear"``:
the penetration varies linearly across it, with the slope from the femoral surface normal at the
hit and a curvature correction from both surfaces; see :func:`_linear_hits`, docs/contact.md),
or taken at its centre (``quadrature="centre"``) - and acts along the element normal on the
femur: ``F_i = p_i A_i n_i``
(N), so compressive contact on a flat insert (``n = +y``) gives ``Fy > 0``. Torques are taken about
the insert-frame origin, ``T = sum c_i x F_i`` (N mm). The physical contact point is
``c_i - d_i n_i`` (on the femoral surface), but that differs from ``c_i`` only along ``F_i``, so
the torque is identical for either choice.

By default (``EFParameters.surface="smooth"``) both meshes are read as the smooth surfaces their
facets sample: each hit on a flat femoral facet is moved along its ray to the facet's Phong
surface, and the insert's element centres lie on its own (:mod:`kneesim.geometry.phong`;
docs/contact.md, "Meshes read as smooth surfaces").

Ray casting uses embreex directly (one scene built once in the femoral frame; rays are moved into
it each call with the inverse pose). trimesh's ``RayMeshIntersector`` wraps the same library but
has no maximum ray distance and copies/rescales the rays each call; limiting each ray to
``t <= L`` lets Embree reject far elements early (timings in docs/contact.md). Hit distances are recomputed in float64 from the hit triangle's plane, since Embree
works in float32.

A ray that meets the femoral surface from behind (its origin is already inside the femur: the
penetration exceeds ``L``) is counted in :attr:`ContactState.n_past_lookback` and given ``d = L``
(a lower bound). The femoral mesh's face normals must point out of the component (toward the
insert); the geometry loaders guarantee that.

Past the look-back distance: where the femoral surface has gone below an element's ray origin
(the bottom of the layer for ``L = h``), the forward ray cannot see it - pushed far enough, no
ray sees anything and the loads would fall to zero. A second ray from the origin along ``-n_i``
finds it (:meth:`EFContactModel._below_origins`): ``d = L + t``, counted in
``n_past_lookback``. It is cast only for elements whose origin lies above the femur's lowest
point (the minimum over its convex hull's vertices, by branch and bound: a few µs) - in
contact poses a band of rim elements - and a hit counts only where the femoral point found
lies below the articular surface (the nearest element's tangent plane) by at least half the
look-back depth, so that a ray that leaves the insert through another articular region (a
steep eminence) is not mistaken for penetration. ``loads`` refuses a pose with ``max d / h >= 1``
(:class:`kneesim.contact.base.LayerPenetrationError`): the layer law does not hold there, and
loads that fell as the femur went deeper would mislead a solver or a person.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from numba import njit
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh
from scipy.spatial import ConvexHull, QhullError, cKDTree

from kneesim.contact.base import ContactModel, LayerPenetrationError
from kneesim.contact.laws import (
    DEFAULT_THICKNESS_MM,
    UHMWPE_MODULUS_MPA,
    UHMWPE_POISSON,
    check_law,
    element_pressure_mpa,
    foundation_modulus_mpa,
    pressure_mpa,
)
from kneesim.geometry.grid import LATERAL, MEDIAL, ElementGrid, lattice_spacing, worn_grid
from kneesim.geometry.phong import (crease_weights, facet_frames, facet_point_normal, normal_gradients,
                                    phong_bulge, phong_ray_distance, phong_shift)
from kneesim.geometry.pose import pose_to_transform


QUADRATURES = ("linear", "centre")
# How the meshes are read: "smooth" (their Phong surfaces, EFParameters.surface) or the flat
# "facets" (before session 9; kept to reproduce older results).
SURFACES = ("smooth", "facets")
# Linear quadrature: rays run REACH_SLOPE x (element half-diagonal) past L, so an element whose
# centre is clear is still found while a corner touches, where the femur's slope relative to the
# element is below it. Steeper, an element enters with a small jump (~ REACH_SLOPE x edge / 8
# of mean penetration). Every extra hit costs ray time, and conforming inserts have wide bands of
# near-contact, hence not larger.
REACH_SLOPE = 0.25


@dataclass(frozen=True)
class EFParameters:
    """Material and discretisation parameters of the EF layer.

    modulus_mpa: Young's modulus E (MPa). poisson: Poisson's ratio nu (-).
    thickness_mm: layer thickness h (mm). law: ``"linear"`` or ``"nonlinear"``.
    lookback_mm: how far below each element its ray starts (mm); None = ``thickness_mm``.
    Penetrations beyond it are found by a second ray (module docstring), at the element centre.
    quadrature: how an element's pressure is integrated. ``"linear"`` (default): the pressure
    law is integrated over the element with the penetration varying linearly across it, its
    slope taken from the hit femoral facet (see the module docstring); loads are then smooth in
    the pose as the patch edge sweeps over elements. ``"centre"``: the law at the element centre
    (classic midpoint EF).
    surface: how the meshes are read. ``"smooth"`` (default): as samples of smooth surfaces
    (:mod:`kneesim.geometry.phong`) - each ray's hit on a flat femoral facet is moved to the
    facet's Phong surface, the linear quadrature's curvature term uses per-vertex normal
    gradients (the area-weighted mean of the vertex's facets', interpolated like the normal),
    and :meth:`from_implant` puts the element centres on the insert's Phong surface.
    ``"facets"``: the flat facets, each facet's own normal gradient, centres on the insert's
    facets. A flat chord lies inside a curved surface by up to ``h^2 / 8R`` (~4 µm for DM's
    0.85 mm facets), a fifth of a light-load penetration: as the femur rolled, facet edges
    passing the elements at ~100 Hz drove a varus-valgus ringing of ~200 N·mm in swing, and the
    per-facet gradient made the element mean jump at every facet edge (docs/contact.md).
    """

    modulus_mpa: float = UHMWPE_MODULUS_MPA
    poisson: float = UHMWPE_POISSON
    thickness_mm: float = DEFAULT_THICKNESS_MM
    law: str = "linear"
    lookback_mm: float | None = None
    quadrature: str = "linear"
    surface: str = "smooth"

    def __post_init__(self):
        foundation_modulus_mpa(self.modulus_mpa, self.poisson)  # validates E and nu
        if not (np.isfinite(self.thickness_mm) and self.thickness_mm > 0):
            raise ValueError(f"EF layer thickness_mm must be > 0, got {self.thickness_mm!r}")
        check_law(self.law)
        if self.lookback_mm is not None and not (
            np.isfinite(self.lookback_mm) and self.lookback_mm > 0
        ):
            raise ValueError(f"EF lookback_mm must be > 0 or None, got {self.lookback_mm!r}")
        if self.quadrature not in QUADRATURES:
            raise ValueError(f"EF quadrature must be one of {', '.join(QUADRATURES)}; got {self.quadrature!r}")
        if self.surface not in SURFACES:
            raise ValueError(f"EF surface must be one of {', '.join(SURFACES)}; got {self.surface!r}")

    @property
    def foundation_modulus_mpa(self) -> float:
        """K = (1 - nu) E / ((1 + nu)(1 - 2 nu)) (MPa)."""
        return foundation_modulus_mpa(self.modulus_mpa, self.poisson)

    @property
    def lookback(self) -> float:
        """Look-back distance L (mm) actually used."""
        return float(self.thickness_mm if self.lookback_mm is None else self.lookback_mm)


@dataclass(frozen=True, eq=False)
class ContactState:
    """Everything the EF model computes at one pose (insert frame, mm, N, N mm, MPa).

    loads: (6,) [Fx, Fy, Fz N, Tx, Ty, Tz N mm], insert on femur, torque about insert origin.
    pressure_mpa: (n,) element pressures (the element mean for the linear quadrature).
    penetration_mm: (n,) element centre penetrations (0 if clear).
    n_in_contact: elements with p > 0. max_pressure_mpa: largest element pressure.
    compartment_loads: (2, 6) loads carried by the medial (row 0) and lateral (row 1) elements;
    they sum to ``loads``.
    max_penetration_ratio: largest d / h (-); >= 1 means the femur went through the layer (see
    :meth:`EFContactModel.max_penetration_ratio` for why it is a reliable alarm).
    n_past_lookback: elements whose penetration exceeds the look-back distance L: their ray met
    the femoral surface from behind (d set to L), or the femoral surface lies below their ray
    origin (d = L + its depth below it; module docstring).

    With ``max_penetration_ratio >= 1`` the loads are not physical (the layer law does not hold
    past the layer); :meth:`EFContactModel.loads` refuses such a pose.
    """

    loads: np.ndarray
    pressure_mpa: np.ndarray
    penetration_mm: np.ndarray
    n_in_contact: int
    max_pressure_mpa: float
    compartment_loads: np.ndarray
    max_penetration_ratio: float
    n_past_lookback: int


COMPARTMENTS = ("medial", "lateral")  # row order of per-compartment arrays (MEDIAL, LATERAL)


def compartment_summary(grid: ElementGrid, state: ContactState) -> dict:
    """Per-compartment figures of one :class:`ContactState` on ``grid``: ``{"medial": {...},
    "lateral": {...}}``, each with ``Fy_N`` (axial force the compartment carries, N),
    ``elements_in_contact``, ``max_pressure_MPa``, ``area_mm2`` (area of the elements in
    contact) and ``center_of_pressure_mm`` ([x, z], insert frame: the pressure-weighted mean of
    the element centres; NaN without contact). The two ``Fy_N`` sum to ``state.loads[1]``."""
    p = np.asarray(state.pressure_mpa)
    out = {}
    for code, name in ((MEDIAL, "medial"), (LATERAL, "lateral")):
        sel = (np.asarray(grid.compartment) == code) & (p > 0)
        w = p[sel] * grid.areas[sel]
        cop = (w @ grid.centers[sel][:, [0, 2]] / w.sum()) if w.sum() > 0 else np.full(2, np.nan)
        out[name] = {
            "Fy_N": float(state.compartment_loads[code, 1]),
            "elements_in_contact": int(sel.sum()),
            "max_pressure_MPa": float(p[sel].max()) if sel.any() else 0.0,
            "area_mm2": float(grid.areas[sel].sum()),
            "center_of_pressure_mm": [float(cop[0]), float(cop[1])],
        }
    return out


def compartment_vector(grid: ElementGrid, state: ContactState) -> np.ndarray:
    """(6,) medial Fy, lateral Fy (N), medial centre of pressure x, z, lateral x, z (mm, insert
    frame): the trajectory's ``COMPARTMENT_COLUMNS`` from :func:`compartment_summary`."""
    c = compartment_summary(grid, state)
    m, lat = c["medial"], c["lateral"]
    return np.array([m["Fy_N"], lat["Fy_N"], *m["center_of_pressure_mm"], *lat["center_of_pressure_mm"]])


def _check_grid(grid: ElementGrid) -> None:
    n = grid.n_elements
    for name, arr, shape in (
        ("centers", grid.centers, (n, 3)),
        ("normals", grid.normals, (n, 3)),
        ("areas", grid.areas, (n,)),
        ("compartment", grid.compartment, (n,)),
    ):
        if np.shape(arr) != shape:
            raise ValueError(f"ElementGrid.{name} must have shape {shape}, got {np.shape(arr)}")
    if n == 0:
        raise ValueError("ElementGrid has no elements")
    if not (np.all(np.isfinite(grid.centers)) and np.all(np.isfinite(grid.normals))):
        raise ValueError("ElementGrid centers/normals contain non-finite values")
    if not np.all(np.isfinite(grid.areas)) or np.any(grid.areas <= 0):
        raise ValueError("ElementGrid.areas must be finite and > 0 mm^2")
    norms = np.linalg.norm(grid.normals, axis=1)
    if np.max(np.abs(norms - 1.0)) > 1e-6:
        raise ValueError("ElementGrid.normals must be unit vectors")


def _element_half_edges(grid: ElementGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Half-edge vectors (n, 3), (n, 3) mm of each element, in its tangent plane, and the insert
    curvature's correction (n,) mm to the element-mean penetration.

    Grids from :mod:`kneesim.geometry.grid` are x-z lattices per compartment whose cells were
    projected vertically onto the surface: the element is the tangent-plane parallelogram over
    its footprint ``dx x dz``, half-edges ``(dx/2)(1, -n_x/n_y, 0)`` and ``(dz/2)(0, -n_z/n_y, 1)``
    (its area is ``dx dz / n_y`` = ``A``). The insert surface departs from that plane by
    ``-(s . dn(s))/2`` along the normal at an in-plane offset ``s`` (``dn``: the change of the
    normal, by central differences of the lattice neighbours' normals, one-sided at a missing
    neighbour, none without either); over the element that raises the mean penetration by
    ``-sum_h (h . dn(h)) / 6``. Any other grid (no lattice, or footprints that do not match the
    areas): a square of area ``A`` in the tangent plane, no curvature correction.
    """
    n = grid.normals
    ha = np.zeros_like(n)
    hb = np.zeros_like(n)
    corr = np.zeros(len(n))
    todo = np.ones(len(n), dtype=bool)
    for code in (MEDIAL, LATERAL):
        sel = np.flatnonzero(np.asarray(grid.compartment) == code)
        if sel.size == 0 or np.any(n[sel, 1] < 0.05):
            continue
        x, z = grid.centers[sel, 0], grid.centers[sel, 2]
        dx, dz = lattice_spacing(x), lattice_spacing(z)
        if dx is None or dz is None or not np.allclose(grid.areas[sel] * n[sel, 1], dx * dz, rtol=1e-6):
            continue
        ny = n[sel, 1]
        ha[sel] = 0.5 * dx * np.stack([np.ones_like(ny), -n[sel, 0] / ny, np.zeros_like(ny)], axis=1)
        hb[sel] = 0.5 * dz * np.stack([np.zeros_like(ny), -n[sel, 2] / ny, np.ones_like(ny)], axis=1)
        todo[sel] = False
        # lattice (i, j) -> element, -1 where the element was dropped; padded by one each side
        i = np.rint((x - x.min()) / dx).astype(int) + 1
        j = np.rint((z - z.min()) / dz).astype(int) + 1
        where = np.full((i.max() + 2, j.max() + 2), -1)
        where[i, j] = sel
        for h, (di, dj) in ((ha, (1, 0)), (hb, (0, 1))):
            up, down = where[i + di, j + dj], where[i - di, j - dj]
            n_up = np.where((up >= 0)[:, None], n[up], n[sel])
            n_down = np.where((down >= 0)[:, None], n[down], n[sel])
            steps = (up >= 0).astype(float) + (down >= 0)
            dn = (n_up - n_down) * np.where(steps > 0, 0.5 / np.maximum(steps, 1.0), 0.0)[:, None]
            corr[sel] -= np.einsum("ij,ij->i", h[sel], dn) / 6.0  # dn is per half-edge h
    if np.any(todo):
        # any unit tangent pair: the cross product with the axis least aligned with n
        axis = np.eye(3)[np.argmin(np.abs(n[todo]), axis=1)]
        t1 = np.cross(n[todo], axis)
        t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
        half = 0.5 * np.sqrt(grid.areas[todo])[:, None]
        ha[todo] = half * t1
        hb[todo] = half * np.cross(n[todo], t1)
    return ha, hb, corr


@njit(cache=True)
def _linear_hits(R, q, idx, tri, origins, normals, half_a, half_b, insert_curv, tri_v0, tri_n, tri_e,
                 tri_gram_inv, vert_n, faces, normal_grad, smooth, vert_p, vert_c, L, keep, d, d_mean, a, b):
    """Per hit ray k (element ``idx[k]``, femoral facet ``tri[k]``): centre penetration d, its
    element mean d_mean and its half-ranges a, b (mm). The elements that may touch
    (``d_mean > -(|a| + |b|)``) are written, in order, to the front of the (k,) outputs, with
    their element in ``keep``. Returns (how many were written, how many rays met the surface
    from behind: d = L, no slope).

    Inputs as in :class:`EFContactModel` (insert frame element data, shifted femoral frame facet
    data, float64); ``normal_grad``: the femoral normal's gradient (3, 3) per vertex
    (``smooth``) or per facet, ``dN = G s`` for a move ``s`` (mm) along the surface; ``smooth``:
    also move each hit to the Phong surface (:func:`kneesim.geometry.phong.phong_shift`; ``vert_p`` the vertices,
    ``vert_c`` their crease weights);
    ``R``, ``q``: the pose's rotation and the shifted translation. A compiled
    loop because it is ~40 small vector operations on a few hundred hits, which numpy would
    spend more time on in call overhead alone than the ray cast takes.

    Moving the ray origin by s in the element plane moves the hit by about -(s . N)/(e . N)
    along the ray e (N: the femoral normal there, interpolated from the facet's vertex normals
    so that it is continuous across facet edges), so d changes by g(s) = (s . N)/(e . N); to
    second order d(xi s) = d_c + xi g + xi^2 g'/2 with g' the change of g along s (from
    ``dN = G s``, G interpolated like N where ``smooth``), whose element mean (g'/6 per edge
    pair) plus the insert's own curvature term gives d_mean.
    """
    n_back = 0
    n_out = 0
    o = np.empty(3)
    e = np.empty(3)
    hf = np.empty(3)
    nf = np.empty(3)
    dn = np.empty(3)
    G = np.empty((3, 3))
    for kk in range(idx.shape[0]):
        i, f = idx[kk], tri[kk]
        k = n_out  # write position; advanced only if the element may touch
        for j in range(3):
            o[j] = 0.0
            e[j] = 0.0
            for m in range(3):
                o[j] += (origins[i, m] - q[m]) * R[m, j]
                e[j] += normals[i, m] * R[m, j]
        denom = e[0] * tri_n[f, 0] + e[1] * tri_n[f, 1] + e[2] * tri_n[f, 2]
        a[k] = 0.0
        b[k] = 0.0
        if denom >= 0.0:  # ray meets the surface from inside the femur: deeper than L
            d[k] = L
            d_mean[k] = L
            keep[k] = i
            n_out += 1
            n_back += 1
            continue
        t = 0.0
        for j in range(3):
            t += (tri_v0[f, j] - o[j]) * tri_n[f, j]
        t /= denom
        for j in range(3):
            hf[j] = o[j] + t * e[j]  # the hit on the flat facet
        u, v = facet_point_normal(hf, f, tri_v0, tri_e, tri_gram_inv, faces, vert_n, nf)
        v0, v1, v2 = faces[f, 0], faces[f, 1], faces[f, 2]
        e_n = e[0] * nf[0] + e[1] * nf[1] + e[2] * nf[2]
        if smooth and e_n < 0.0:
            # the Phong surface lies dt nearer along the ray than the flat facet
            t += phong_shift(hf, 1.0 - u - v, u, v, v0, v1, v2, vert_p, vert_n, vert_c, nf) / e_n
        d[k] = min(L - t, L)
        d_mean[k] = d[k]
        if e_n >= 0.0:  # interpolated normal faces away: no usable slope, centre value
            if d[k] > 0.0:
                keep[k] = i
                n_out += 1
            continue
        dm = d[k] + insert_curv[i]
        if smooth:
            w0 = 1.0 - u - v
            for j in range(3):
                for m in range(3):
                    G[j, m] = w0 * normal_grad[v0, j, m] + u * normal_grad[v1, j, m] + v * normal_grad[v2, j, m]
        else:
            for j in range(3):
                for m in range(3):
                    G[j, m] = normal_grad[f, j, m]
        for which in range(2):
            h = half_a if which == 0 else half_b
            for j in range(3):
                hf[j] = h[i, 0] * R[0, j] + h[i, 1] * R[1, j] + h[i, 2] * R[2, j]
            g = 0.0
            for j in range(3):
                g += hf[j] * nf[j]
            g /= e_n
            h_dn = 0.0
            e_dn = 0.0
            for j in range(3):
                dn[j] = G[j, 0] * hf[0] + G[j, 1] * hf[1] + G[j, 2] * hf[2]
                h_dn += hf[j] * dn[j]
                e_dn += e[j] * dn[j]
            dm += (h_dn - g * e_dn) / e_n / 6.0
            if which == 0:
                a[k] = g
            else:
                b[k] = g
        d_mean[k] = dm
        if dm > -(abs(a[k]) + abs(b[k])):
            keep[k] = i
            n_out += 1
    return n_out, n_back


@njit(cache=True)
def _femoral_rays(R, q, origins, normals):
    """Every element's ray in the shifted femoral frame, as Embree takes them: origins
    ``(o - q) R`` and directions ``n R`` (k, 3) float32 from the insert-frame ``origins`` and
    ``normals`` (k, 3) float64 (``R``, ``q`` as in :func:`_linear_hits`), formed in float64 and
    rounded once; one compiled pass, since numpy's products and temporaries cost more than the
    arithmetic (docs/performance.md)."""
    k = origins.shape[0]
    o32 = np.empty((k, 3), dtype=np.float32)
    d32 = np.empty((k, 3), dtype=np.float32)
    for i in range(k):
        x0 = origins[i, 0] - q[0]
        x1 = origins[i, 1] - q[1]
        x2 = origins[i, 2] - q[2]
        n0, n1, n2 = normals[i, 0], normals[i, 1], normals[i, 2]
        for j in range(3):
            o32[i, j] = x0 * R[0, j] + x1 * R[1, j] + x2 * R[2, j]
            d32[i, j] = n0 * R[0, j] + n1 * R[1, j] + n2 * R[2, j]
    return o32, d32


def _support_cells(points: np.ndarray, cell_mm: float = 2.0):
    """``points`` (k, 3) grouped in cubic cells for :func:`_support_min`: (points sorted by
    cell (k, 3), cell start offsets (c + 1,), cell centres (c, 3), cell radii (c,)) mm."""
    key = np.floor((points - points.min(axis=0)) / cell_mm).astype(np.int64)
    _, cell = np.unique(key, axis=0, return_inverse=True)
    cell = cell.reshape(-1)
    order = np.argsort(cell, kind="stable")
    pts = np.ascontiguousarray(points[order], dtype=np.float64)
    counts = np.bincount(cell)
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    centres = np.array([pts[a:b].mean(axis=0) for a, b in zip(starts[:-1], starts[1:])])
    radii = np.array([np.linalg.norm(pts[a:b] - c, axis=1).max() for a, b, c in zip(starts[:-1], starts[1:], centres)])
    return pts, starts, centres, radii


@njit(cache=True)
def _support_min(u, pts, starts, centres, radii):
    """min over ``pts`` of ``u . p`` (mm; ``u`` (3,) a unit vector), by branch and bound over the
    cells of :func:`_support_cells`: a cell whose sphere lies wholly above the best value so far
    is skipped."""
    nc = centres.shape[0]
    bound = np.empty(nc)
    first = 0
    for k in range(nc):
        bound[k] = u[0] * centres[k, 0] + u[1] * centres[k, 1] + u[2] * centres[k, 2] - radii[k]
        if bound[k] < bound[first]:
            first = k
    best = np.inf
    for k in range(-1, nc):  # the most promising cell first, then every cell that may beat it
        c = first if k < 0 else k
        if bound[c] >= best or (k >= 0 and c == first):
            continue
        for i in range(starts[c], starts[c + 1]):
            v = u[0] * pts[i, 0] + u[1] * pts[i, 1] + u[2] * pts[i, 2]
            if v < best:
                best = v
    return best


@njit(cache=True)
def _deep_rays(cand, low, origins, normals, origins32, dirs32):
    """The rays of :meth:`EFContactModel._below_origins` for elements ``cand``: origins, the
    reversed directions (float32, shifted femoral frame) and their lengths (mm): a ray along
    ``-n`` descends at ``n_y`` per mm and no femoral point lies below ``low`` (insert-frame y),
    so it need not run past that height (non-descending rays run without limit)."""
    k = cand.shape[0]
    o = np.empty((k, 3), dtype=np.float32)
    d = np.empty((k, 3), dtype=np.float32)
    reach = np.empty(k, dtype=np.float32)
    for r in range(k):
        i = cand[r]
        for j in range(3):
            o[r, j] = origins32[i, j]
            d[r, j] = -dirs32[i, j]
        ny = normals[i, 1]
        reach[r] = (origins[i, 1] - low) / ny + 1e-3 if ny > 0.0 else np.inf
    return o, d, reach


class _FemoralSurface:
    """What an :class:`EFContactModel` derives from its femoral mesh alone (shifted femoral
    frame, mm): the Embree scene, the facets' barycentric frames, vertex normals and their
    gradients, the Phong crease weights and bulge, the hull's cells. Built once per mesh and
    surface reading (``smooth``) and shared by the model's worn copies (:meth:`EFContactModel.worn`),
    so that a wear update does not rebuild them: the hull and the scene dominate a model's
    construction."""

    FIELDS = ("shift", "faces", "vert_p", "tri_v0", "tri_n", "tri_e", "tri_gram_inv", "vert_n", "smooth",
              "normal_grad", "vert_c", "bulge", "hull_cells", "scene")

    def __init__(self, femoral: trimesh.Trimesh, smooth: bool):
        # Embree works in float32: shift the scene to the mesh's box centre to keep precision.
        verts = np.asarray(femoral.vertices, dtype=float)
        self.shift = 0.5 * (verts.min(axis=0) + verts.max(axis=0))
        # Barycentric data of each facet (hit point -> weights of its vertex normals), for the
        # penetration slope of the linear quadrature: interpolated normals make the slope
        # continuous across facet edges (facet normals would jump there, and so would loads).
        self.faces = np.ascontiguousarray(femoral.faces, dtype=np.int64)
        self.vert_p = verts - self.shift  # (nv, 3) float64, shifted femoral frame
        self.tri_v0, self.tri_n, self.tri_e, self.tri_gram_inv, twice_area = facet_frames(self.vert_p, self.faces)
        self.vert_n = np.asarray(femoral.vertex_normals, dtype=float)
        self.smooth = smooth
        self.normal_grad = normal_gradients(self.faces, self.vert_n, self.tri_e, self.tri_gram_inv,
                                            twice_area, self.smooth)
        self.vert_c = crease_weights(self.faces, self.vert_n, self.tri_n) if self.smooth else np.zeros(len(verts))
        # rays run this much further, so that a facet whose Phong surface reaches an element
        # while its flat chord does not yet is still found
        self.bulge = phong_bulge(self.faces, self.vert_p, self.vert_n, self.vert_c) if self.smooth else 0.0
        # Past the look-back (module docstring): the femur's hull vertices in cells, for its
        # lowest point.
        try:
            hull = verts[ConvexHull(verts).vertices]
        except (QhullError, ValueError):  # flat or degenerate surface: every vertex
            hull = verts
        self.hull_cells = _support_cells(hull)
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(
            scene=self.scene,
            vertices=(verts - self.shift).astype(np.float32),
            indices=np.asarray(femoral.faces, dtype=np.int32),
        )


class EFContactModel(ContactModel):
    """Elastic-foundation contact between a rigid femoral mesh and an EF layer on the insert.

    femoral: femoral-component surface (femoral frame, mm), faces pointing out of the component.
    grid: the insert's elements (insert frame, mm). params: :class:`EFParameters`.
    wear_depth_mm: (n,) mm worn off each element of ``grid`` along its normal (>= 0), or None
    (unworn): the model then works on :func:`kneesim.geometry.grid.worn_grid` of ``grid``
    (``surface_grid``: centres lowered, normals and areas following the worn slopes), while
    ``grid`` stays the unworn one the elements are numbered and mapped by.
    A :class:`kneesim.contact.base.ContactModel` offering ``max_penetration_ratio`` and
    ``element_state`` (:meth:`evaluate`) with ``compartment_vector``. Immutable after
    construction; safe to pickle (the Embree scene is rebuilt on unpickling).
    """

    def __init__(self, femoral: trimesh.Trimesh, grid: ElementGrid, params: EFParameters = EFParameters(),
                 wear_depth_mm=None, *, _femoral_surface=None):
        _check_grid(grid)
        if len(femoral.faces) == 0:
            raise ValueError("femoral mesh has no faces")
        self.femoral = femoral
        self.grid = grid
        self.params = params
        self.wear_depth_mm = None if wear_depth_mm is None else np.array(wear_depth_mm, dtype=float)
        self.surface_grid = grid if wear_depth_mm is None else worn_grid(grid, self.wear_depth_mm)
        if self.wear_depth_mm is not None:
            self.wear_depth_mm.flags.writeable = False
        grid = self.surface_grid
        self._K = params.foundation_modulus_mpa
        self._L = params.lookback
        centers = np.ascontiguousarray(grid.centers, dtype=float)
        normals = np.ascontiguousarray(grid.normals, dtype=float)
        self._normals = normals
        self._areas = np.ascontiguousarray(grid.areas, dtype=float)
        self._medial = np.asarray(grid.compartment) == MEDIAL
        self._origins = centers - self._L * normals  # ray origins, insert frame (mm)
        # Load of a unit pressure on each element: [A n, c x A n] (n, 6), N/MPa and N mm/MPa;
        # the loads are then one small product with the pressures of the elements in contact.
        an = self._areas[:, None] * normals
        self._unit_loads = np.hstack([an, np.cross(centers, an)])
        # the femur's own data (scene, facet frames, hull): shared by the worn models made from
        # this one, since wear changes only the insert
        surface = _femoral_surface if _femoral_surface is not None else _FemoralSurface(femoral, params.surface == "smooth")
        self._femoral_surface = surface
        for name in _FemoralSurface.FIELDS:
            setattr(self, "_" + name, getattr(surface, name))
        # Past the look-back: the elements by ray-origin height (those whose ray along -n does
        # not descend sort last: always cast), the articular surface by (x, z).
        height = np.where(normals[:, 1] > 0.0, self._origins[:, 1], np.inf)
        self._by_height = np.argsort(height, kind="stable")
        self._sorted_origin_y = height[self._by_height]
        self._surface_xz = cKDTree(centers[:, [0, 2]])
        self._linear_quadrature = params.quadrature == "linear"
        if self._linear_quadrature:
            self._half_a, self._half_b, self._insert_curv = _element_half_edges(grid)
            # Rays run a little past L, so that elements whose centre is clear but whose corner
            # touches are found, up to a relative slope of REACH_SLOPE (see there).
            reach = REACH_SLOPE * (np.linalg.norm(self._half_a, axis=1) + np.linalg.norm(self._half_b, axis=1))
            self._tfar = (self._L + reach + self._bulge).astype(np.float32)
        else:
            self._tfar = np.full(grid.n_elements, self._L + self._bulge, dtype=np.float32)

    @classmethod
    def from_implant(cls, implant, grid_shape: tuple[int, int] = (63, 35), params: EFParameters = EFParameters()):
        """EF model of an :class:`kneesim.geometry.implant.Implant` with a ``grid_shape`` (AP x ML)
        element grid on each compartment of its insert."""
        from kneesim.geometry.grid import build_grid  # geometry builds grids; imported lazily

        grid = build_grid(implant.insert, shape=tuple(grid_shape), split_z_mm=implant.split_z_mm,
                          smooth=params.surface == "smooth")
        return cls(implant.femoral, grid, params)

    def __reduce__(self):
        return (type(self), (self.femoral, self.grid, self.params, self.wear_depth_mm))

    def worn(self, wear_depth_mm) -> "EFContactModel":
        """The same model on ``grid`` worn by ``wear_depth_mm`` (n,) mm (from the unworn grid,
        not added to this model's wear)."""
        return type(self)(self.femoral, self.grid, self.params, wear_depth_mm, _femoral_surface=self._femoral_surface)

    @property
    def n_elements(self) -> int:
        return self.grid.n_elements

    def element_state(self, pose) -> ContactState:
        """The ContactModel capability: :meth:`evaluate`."""
        return self.evaluate(pose)

    def compartment_vector(self, state: ContactState) -> np.ndarray:
        """The ContactModel capability: :func:`compartment_vector` on this model's grid."""
        return compartment_vector(self.grid, state)

    def _penetrations(self, pose):
        """(idx (k,), d (k,), d_mean (k,), a (k,), b (k,) mm, n_back) of the elements that may be
        in contact: centre penetration ``d``; for the linear quadrature its element mean
        ``d_mean`` (curvature-corrected) and how much it changes from the centre to the middle
        of each pair of opposite edges (``a``, ``b``); ``d_mean = d``, ``a = b = 0`` otherwise."""
        R, p = pose_to_transform(pose)
        # femoral frame: x_f = R^T (x - p); as rows: (x - p) @ R; then shift to the scene centre.
        q = p + R @ self._shift
        origins32, dirs32 = _femoral_rays(R, q, self._origins, self._normals)
        tri = self._scene.run(origins32, dirs32, dists=self._tfar)
        idx = np.flatnonzero(tri >= 0)
        deep, d_deep = self._below_origins(R, p, q, origins32, dirs32)
        if idx.size == 0:
            z = np.zeros(deep.size)
            return deep, d_deep, d_deep, z, z, int(deep.size)
        tri = tri[idx]
        if self._linear_quadrature:
            d, d_mean, a, b = (np.empty(idx.size) for _ in range(4))
            keep = np.empty(idx.size, dtype=np.int64)
            n, n_back = _linear_hits(R, q, idx, tri, self._origins, self._normals, self._half_a, self._half_b,
                                     self._insert_curv, self._tri_v0, self._tri_n, self._tri_e, self._tri_gram_inv,
                                     self._vert_n, self._faces, self._normal_grad, self._smooth, self._vert_p,
                                     self._vert_c, self._L, keep, d, d_mean, a, b)
            out = keep[:n], d[:n], d_mean[:n], a[:n], b[:n]
        else:
            fn = self._tri_n[tri]
            origins = (self._origins[idx] - q) @ R  # float64, shifted femoral frame
            dirs = self._normals[idx] @ R
            denom = np.einsum("ij,ij->i", dirs, fn)
            t = np.einsum("ij,ij->i", self._tri_v0[tri] - origins, fn) / np.where(denom == 0, -1.0, denom)
            if self._smooth:
                t = phong_ray_distance(origins, dirs, t, tri, self._tri_v0, self._tri_e,
                                       self._tri_gram_inv, self._faces, self._vert_p, self._vert_n, self._vert_c)
            back = denom >= 0  # ray meets the surface from inside the femur: deeper than L
            d = np.where(back, self._L, np.minimum(self._L - t, self._L))
            keep = d > 0
            z = np.zeros(int(np.count_nonzero(keep)))
            out, n_back = (idx[keep], d[keep], d[keep], z, z), int(np.count_nonzero(back))
        if deep.size == 0:
            return (*out, n_back)
        # an element found below its origin: the deeper measure replaces its forward one
        mine = ~np.isin(out[0], deep)
        z = np.zeros(deep.size)
        parts = [np.concatenate([v[mine], w]) for v, w in zip(out, (deep, d_deep, d_deep, z, z))]
        n_back += int(deep.size) - int(np.count_nonzero(~mine & (out[1] >= self._L)))
        return (*parts, n_back)

    def _below_origins(self, R, p, q, origins32, dirs32):
        """Elements whose ray origin the femoral surface has passed, found by a ray from the
        origin along ``-n`` (module docstring): (elements (k,), penetration L + depth (k,) mm).
        ``origins32``, ``dirs32``: every element's ray (shifted femoral frame, float32)."""
        low = _support_min(np.ascontiguousarray(R[1]), *self._hull_cells) + float(p[1])  # femur's lowest y
        cand = self._by_height[np.searchsorted(self._sorted_origin_y, low):]
        if cand.size == 0:
            return cand, np.zeros(0)
        o32, d32, reach = _deep_rays(cand, low, self._origins, self._normals, origins32, dirs32)
        tri = self._scene.run(o32, d32, dists=reach)
        hit = tri >= 0
        if not hit.any():
            return cand[:0], np.zeros(0)
        cand, tri = cand[hit], tri[hit]
        fn = self._tri_n[tri]
        e = -(self._normals[cand] @ R)
        denom = np.einsum("ij,ij->i", e, fn)
        o = (self._origins[cand] - q) @ R  # float64, shifted femoral frame
        t = np.einsum("ij,ij->i", self._tri_v0[tri] - o, fn) / np.where(denom == 0, 1.0, denom)
        t = np.maximum(np.where(denom == 0, 0.0, t), 0.0)
        # the point found must lie below the articular surface (the nearest element's tangent
        # plane) by half the look-back depth: else the ray left the insert elsewhere
        h = self._origins[cand] - t[:, None] * self._normals[cand]  # insert frame
        j = self._surface_xz.query(h[:, [0, 2]])[1]
        c, n = self.grid.centers[j], self._normals[j]
        ok = np.einsum("ij,ij->i", c - h, n) >= 0.5 * self._L
        return cand[ok], self._L + t[ok]

    def _pressures(self, d, a, b):
        """Element pressures (k,) MPa from (element-mean) penetrations and half-ranges (mm)."""
        if not self._linear_quadrature:
            return pressure_mpa(d, self._K, self.params.thickness_mm, self.params.law)
        return element_pressure_mpa(d, a, b, self._K, self.params.thickness_mm, self.params.law)

    def loads(self, pose) -> np.ndarray:
        """Loads (6,) [Fx, Fy, Fz N, Tx, Ty, Tz N mm] of the insert on the femur at ``pose``
        (6,) [xt, yt, zt mm, xr, yr, zr deg]; insert frame, torque about the insert origin.
        Raises :class:`kneesim.geometry.pose.PoseError` for a bad pose and
        :class:`kneesim.contact.base.LayerPenetrationError` where the penetration reaches the
        layer thickness (:meth:`check_layer`)."""
        idx, d, d_mean, a, b, _ = self._penetrations(pose)
        if idx.size == 0:
            return np.zeros(6)
        self.check_layer(pose, float(d.max()) / self.params.thickness_mm)
        return self._pressures(d_mean, a, b) @ self._unit_loads[idx]

    def check_layer(self, pose, ratio: float) -> None:
        """Raise :class:`kneesim.contact.base.LayerPenetrationError` if ``ratio`` (the largest
        penetration / layer thickness at ``pose``, e.g. ``evaluate(pose).max_penetration_ratio``)
        is >= 1: the femur has reached the bottom of the layer, where the EF law does not hold."""
        if ratio >= 1.0:
            h = self.params.thickness_mm
            raise LayerPenetrationError(
                f"the femur went through the elastic layer at pose [xt, yt, zt mm, xr, yr, zr deg] = "
                f"{np.round(np.asarray(pose, dtype=float), 4).tolist()}: penetration {ratio:.4g} x the layer "
                f"thickness h = {h:g} mm (the EF model holds below 1); the pose is far deeper than a contact "
                f"under load (~0.1 mm), or the layer is too thin", ratio)

    def max_penetration_ratio(self, pose) -> float:
        """Largest element penetration over layer thickness, d / h (-), at ``pose`` (6,) [mm, deg].

        >= 1 means the femur went through the layer. Penetrations past the look-back distance L
        are measured by a second ray at the element centre (module docstring), so the ratio
        keeps growing however deep the femur goes.
        """
        d = self._penetrations(pose)[1]
        return float(max(d.max(), 0.0) / self.params.thickness_mm) if d.size else 0.0

    def evaluate(self, pose) -> ContactState:
        """Full :class:`ContactState` at ``pose`` (6,) [mm, deg]: loads, pressure map,
        penetrations, per-compartment loads and layer-overrun diagnostics."""
        idx, d, d_mean, a, b, n_back = self._penetrations(pose)
        n = self.n_elements
        pressure = np.zeros(n)
        penetration = np.zeros(n)
        comp = np.zeros((2, 6))
        total = np.zeros(6)
        if idx.size:
            p = self._pressures(d_mean, a, b)
            pressure[idx] = p
            penetration[idx] = np.maximum(d, 0.0)
            unit = self._unit_loads[idx]
            med = self._medial[idx]
            comp[MEDIAL] = p[med] @ unit[med]
            comp[LATERAL] = p[~med] @ unit[~med]
            total = p @ unit  # as in loads(), so the two agree bit for bit
        return ContactState(
            loads=total,
            pressure_mpa=pressure,
            penetration_mm=penetration,
            n_in_contact=int(np.count_nonzero(pressure > 0)),
            max_pressure_mpa=float(pressure.max()),
            compartment_loads=comp,
            max_penetration_ratio=float(penetration.max() / self.params.thickness_mm),
            n_past_lookback=n_back,
        )
