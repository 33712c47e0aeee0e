"""Element grids on the insert's articular surface for the elastic-foundation model.

The study used a 63 x 35 element grid on EACH of the medial and lateral sides of the insert.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kneesim.geometry import phong

MEDIAL, LATERAL = 0, 1  # compartment codes; right knee, z lateral, so medial is z < split


@dataclass(frozen=True, eq=False)
class ElementGrid:
    """Elements on the insert surface, all in the insert frame.

    centers: (n, 3) mm, element centres on the articular surface.
    normals: (n, 3) unit outward normals of the insert surface (pointing toward the femur).
    areas: (n,) mm^2, element areas projected on the articular surface.
    compartment: (n,) int, ``MEDIAL`` (0) or ``LATERAL`` (1).
    shape: (N, M) elements per compartment (AP x ML).
    """

    centers: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    compartment: np.ndarray
    shape: tuple[int, int]

    @property
    def n_elements(self) -> int:
        return int(self.areas.shape[0])


# --- builders -----------------------------------------------------------------------------
# Element order (both builders): medial compartment first, then lateral; within a compartment
# row-major over the (N, M) lattice: AP index i (x increasing) outer, ML index j (z increasing)
# inner; elements whose vertical ray misses the surface are dropped, the rest keep this order.

MIN_NORMAL_Y = 0.17  # |n_y| below this (surface steeper than ~80 deg): area footprint/|n_y| ill-posed
# Elements per compartment (N x M), checked before anything is allocated: 113 x the study's
# 63 x 35, ~0.1 GB of grid and EF arrays for both compartments.
MAX_ELEMENTS_PER_COMPARTMENT = 250_000


def _lattice(x0: float, x1: float, z0: float, z1: float, shape: tuple[int, int]):
    """Cell centres (N*M, 2) x, z and the cell footprint area (mm^2) of an N x M lattice."""
    n, m = shape
    dx, dz = (x1 - x0) / n, (z1 - z0) / m
    x = x0 + dx * (np.arange(n) + 0.5)
    z = z0 + dz * (np.arange(m) + 0.5)
    X, Z = np.meshgrid(x, z, indexing="ij")
    return np.stack([X.ravel(), Z.ravel()], axis=1), dx * dz


def _check_shape(shape) -> tuple[int, int]:
    try:
        n, m = (int(v) for v in shape)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"grid shape must be two positive integers (N AP, M ML), got {shape!r}") from exc
    if n < 1 or m < 1 or (n, m) != tuple(shape):
        raise ValueError(f"grid shape must be two positive integers (N AP, M ML), got {shape!r}")
    if n * m > MAX_ELEMENTS_PER_COMPARTMENT:
        raise ValueError(f"grid shape {n} x {m} = {n * m} elements per compartment is more than the limit of "
                         f"{MAX_ELEMENTS_PER_COMPARTMENT}")
    return n, m


def build_grid(insert, shape=(63, 35), split_z_mm: float | None = None, margin_mm: float = 0.0,
               smooth: bool = True) -> ElementGrid:
    """An N x M element grid on EACH compartment of ``insert`` (a trimesh.Trimesh, insert frame,
    mm, articular surface facing +y).

    Each compartment's footprint is the x-z bounding rectangle of the insert on its side of
    ``split_z_mm`` (None: the ML mid-plane, the midpoint of the insert's z bounds), inset by
    ``margin_mm``; it is divided into N (AP, x) x M (ML, z) equal cells. Each cell centre is
    projected vertically onto the articular surface (embree ray cast downward, first hit); the
    normal is the barycentric interpolation of the mesh's vertex normals there (unit, pointing
    up); the area is the cell footprint / n_y, i.e. the surface area of the cell. Elements whose
    ray misses, or where the surface is steeper than ~80 deg (n_y < ``MIN_NORMAL_Y``), are
    dropped. Order: see the comment above. smooth: the centre is put on the mesh's Phong
    surface above or below the facet hit (:mod:`kneesim.geometry.phong`), the smooth surface
    the facets sample; False: on the flat facet.
    """
    import trimesh  # local: keeps the dataclass importable without the mesh stack

    n, m = _check_shape(shape)
    (x0, y0, z0), (x1, y1, z1) = np.asarray(insert.bounds, dtype=float)
    split = 0.5 * (z0 + z1) if split_z_mm is None else float(split_z_mm)
    if not z0 < split < z1:
        raise ValueError(f"split_z_mm={split} is outside the insert's z range [{z0:.3f}, {z1:.3f}] mm")
    mg = float(margin_mm)
    boxes = ((MEDIAL, z0 + mg, split - mg), (LATERAL, split + mg, z1 - mg))
    if smooth:
        faces = np.asarray(insert.faces, dtype=np.int64)
        vert_p = np.asarray(insert.vertices, dtype=float)
        vert_n = np.asarray(insert.vertex_normals, dtype=float)
        tri_v0, tri_n, tri_e, gram_inv, _ = phong.facet_frames(vert_p, faces)
        vert_c = phong.crease_weights(faces, vert_n, tri_n)
    parts = []
    for code, za, zb in boxes:
        if x1 - x0 <= 2 * mg or zb <= za:
            raise ValueError(f"margin_mm={mg} leaves no footprint on the insert")
        xz, cell_area = _lattice(x0 + mg, x1 - mg, za, zb, (n, m))
        origins = np.stack([xz[:, 0], np.full(len(xz), y1 + 1.0), xz[:, 1]], axis=1)
        dirs = np.tile([0.0, -1.0, 0.0], (len(xz), 1))
        loc, ray, tri = insert.ray.intersects_location(origins, dirs, multiple_hits=False)
        order = np.argsort(ray)  # keep lattice order
        loc, ray, tri = loc[order], ray[order], tri[order]
        if smooth and len(loc):
            t = phong.phong_ray_distance(origins[ray], dirs[ray], origins[ray, 1] - loc[:, 1], tri.astype(np.int64),
                                         tri_v0, tri_e, gram_inv, faces, vert_p, vert_n, vert_c)
            loc = loc.copy()
            loc[:, 1] = origins[ray, 1] - t
        bary = trimesh.triangles.points_to_barycentric(insert.triangles[tri], loc)
        vn = insert.vertex_normals[insert.faces[tri]]  # (k, 3, 3)
        nrm = np.einsum("kv,kvc->kc", bary, vn)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        keep = nrm[:, 1] >= MIN_NORMAL_Y
        parts.append((loc[keep], nrm[keep], cell_area / nrm[keep, 1], np.full(int(keep.sum()), code)))
    centers, normals, areas, comp = (np.concatenate(p) for p in zip(*parts))
    return ElementGrid(centers=centers, normals=normals, areas=areas, compartment=comp.astype(int), shape=(n, m))


def flat_grid(size_x_mm: float, size_z_mm: float, shape, y_mm: float = 0.0, center=(0.0, 0.0)) -> ElementGrid:
    """A flat element layer at height ``y_mm``: a ``size_x_mm`` x ``size_z_mm`` rectangle centred
    at ``center`` = (x, z) mm, normals +y, split at z = center[1] into a medial (z < split) and a
    lateral half, each with ``shape`` = (N, M) cells; for analytic contact tests."""
    n, m = _check_shape(shape)
    cx, cz = (float(c) for c in center)
    parts = []
    for code, za, zb in ((MEDIAL, cz - 0.5 * size_z_mm, cz), (LATERAL, cz, cz + 0.5 * size_z_mm)):
        xz, cell_area = _lattice(cx - 0.5 * size_x_mm, cx + 0.5 * size_x_mm, za, zb, (n, m))
        c = np.stack([xz[:, 0], np.full(len(xz), float(y_mm)), xz[:, 1]], axis=1)
        parts.append((c, np.tile([0.0, 1.0, 0.0], (len(c), 1)), np.full(len(c), cell_area), np.full(len(c), code)))
    centers, normals, areas, comp = (np.concatenate(p) for p in zip(*parts))
    return ElementGrid(centers=centers, normals=normals, areas=areas, compartment=comp.astype(int), shape=(n, m))


# --- lattices and wear ----------------------------------------------------------------------


def lattice_spacing(values: np.ndarray) -> float | None:
    """Spacing (mm) of the lattice coordinates ``values`` (k,), or None if not a lattice."""
    u = np.unique(np.round(values, 9))
    if u.size < 2:
        return None
    step = float(np.min(np.diff(u)))
    return step if np.allclose(np.diff(u) / step, np.round(np.diff(u) / step), rtol=0, atol=1e-6) else None


def compartment_lattice(grid: ElementGrid, code: int):
    """``(elements (k,), i (k,), j (k,), dx, dz)``: the elements of compartment ``code`` and
    their AP (x) and ML (z) lattice indices (from 0) and spacings (mm), if their centres lie on
    an x-z lattice whose cell footprint is ``area x n_y`` (grids of :func:`build_grid`,
    :func:`flat_grid`, :func:`worn_grid`); else None."""
    sel = np.flatnonzero(np.asarray(grid.compartment) == code)
    if sel.size == 0:
        return None
    x, z = grid.centers[sel, 0], grid.centers[sel, 2]
    dx, dz = lattice_spacing(x), lattice_spacing(z)
    if dx is None or dz is None or not np.allclose(grid.areas[sel] * grid.normals[sel, 1], dx * dz, rtol=1e-6):
        return None
    i = np.rint((x - x.min()) / dx).astype(int)
    j = np.rint((z - z.min()) / dz).astype(int)
    return sel, i, j, dx, dz


def _lattice_slopes(values: np.ndarray, i: np.ndarray, j: np.ndarray, dx: float, dz: float):
    """d(values)/dx, d(values)/dz (k,) on a lattice with holes: central differences, one-sided
    where a neighbour is missing, 0 where both are."""
    where = np.full((i.max() + 3, j.max() + 3), -1)
    where[i + 1, j + 1] = np.arange(i.size)
    out = []
    for di, dj, h in ((1, 0, dx), (0, 1, dz)):
        up, down = where[i + 1 + di, j + 1 + dj], where[i + 1 - di, j + 1 - dj]
        v_up = np.where(up >= 0, values[np.maximum(up, 0)], values)
        v_down = np.where(down >= 0, values[np.maximum(down, 0)], values)
        steps = (up >= 0).astype(float) + (down >= 0)
        out.append(np.where(steps > 0, (v_up - v_down) / (np.maximum(steps, 1.0) * h), 0.0))
    return out[0], out[1]


def worn_grid(grid: ElementGrid, depth_mm) -> ElementGrid:
    """The elements of ``grid``'s surface worn by ``depth_mm`` (n,) mm (along each element's
    normal, >= 0).

    On a compartment lattice (:func:`compartment_lattice`) each element keeps its x-z footprint:
    its centre drops vertically by ``delta = w / n_y`` (so depth x area = drop x footprint: the
    worn volume is ``sum(w A)`` either way), its normal follows the slope of the worn height
    ``f - delta`` (``n' ~ (n_x/n_y + d delta/dx, 1, n_z/n_y + d delta/dz)``, the slopes by
    central differences on the lattice, one-sided at its edges and holes) and its area is the
    footprint over ``n'_y``: the grid :func:`build_grid` would give on the worn surface, to
    second order in the depth. Elements not on a lattice are lowered along their normals with
    normals and areas unchanged.
    """
    w = np.asarray(depth_mm, dtype=float)
    if w.shape != (grid.n_elements,):
        raise ValueError(f"depth_mm must have one depth per element, shape ({grid.n_elements},); got shape {w.shape}")
    if not (np.all(np.isfinite(w)) and np.all(w >= 0)):
        raise ValueError(f"depth_mm must be finite and >= 0 mm; got min {np.min(w)!r}")
    centers = grid.centers - w[:, None] * grid.normals
    normals = grid.normals.copy()
    areas = grid.areas.copy()
    for code in (MEDIAL, LATERAL):
        lat = compartment_lattice(grid, code)
        if lat is None:
            continue
        sel, i, j, dx, dz = lat
        n = grid.normals[sel]
        drop = w[sel] / n[:, 1]
        sx, sz = _lattice_slopes(drop, i, j, dx, dz)
        nn = np.stack([n[:, 0] / n[:, 1] + sx, np.ones(sel.size), n[:, 2] / n[:, 1] + sz], axis=1)
        nn /= np.linalg.norm(nn, axis=1, keepdims=True)
        centers[sel] = grid.centers[sel] - drop[:, None] * np.array([0.0, 1.0, 0.0])
        normals[sel] = nn
        areas[sel] = grid.areas[sel] * n[:, 1] / nn[:, 1]
    return ElementGrid(centers=centers, normals=normals, areas=areas, compartment=grid.compartment, shape=grid.shape)
