"""A triangle mesh read as samples of a smooth surface: its Phong surface.

An STL export of a curved implant is a set of flat facets whose vertices lie on the true
surface. A flat facet's chord lies inside a convex surface by up to ``h^2 / 8R`` (``h`` the
edge, ``R`` the radius): 4 µm for 0.85 mm facets on a 20 mm radius, a fifth of an elastic
foundation's penetration at light load, and a chord's slope jumps at every edge. Phong
tessellation (Boubekeur & Alexa 2008, "Phong Tessellation", ACM TOG 27(5)) moves each point
``p`` of a facet to ``p - alpha sum_i w_i ((p - v_i) . n_i) n_i`` (``w_i`` its barycentric
weights, ``v_i, n_i`` the vertices and their normals): the blend of its projections onto the
vertices' tangent planes, the same on both sides of an edge. With ``alpha = 1/2`` the moved
point lies on any smooth surface through the vertices to second order (each projection
distance is the chord's sag plus the tangent plane's own, ``-2s`` in the mean; docs/contact.md),
where the visual ``3/4`` of the paper would overshoot.

Written here because no mesh library does it along rays (trimesh and Embree meet flat facets);
plain functions over arrays, compiled where a ray loop calls them per hit.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["PHONG_ALPHA", "CREASE_DEG", "facet_frames", "facet_point_normal", "normal_gradients", "crease_weights",
           "phong_bulge", "phong_shift", "phong_ray_distance"]

# Phong weight: 1/2 puts a flat facet's points on a smooth surface through its vertices (with
# their normals) to second order (docs/contact.md); Boubekeur & Alexa's visual 3/4 overshoots.
PHONG_ALPHA = 0.5
# A vertex whose normal is this far from one of its facets' normals is a crease (a sharp edge
# of the mesh, not a sampled smooth surface): its Phong term fades out between the two angles.
CREASE_DEG = (20.0, 40.0)


@njit(cache=True)
def phong_shift(p, w0, w1, w2, v0, v1, v2, vert_p, vert_n, vert_c, nf):
    """How far (mm, along ``nf``) the Phong surface lies outside the flat facet at its point
    ``p`` (3,) with barycentric weights ``w``: ``delta . nf`` for ``delta = -alpha sum_i w_i c_i
    ((p - v_i) . n_i) n_i`` (``c_i``: crease weights)."""
    shift = 0.0
    for c in range(3):
        vi, w = (v0, w0) if c == 0 else ((v1, w1) if c == 1 else (v2, w2))
        h = 0.0
        nn = 0.0
        for j in range(3):
            h += (p[j] - vert_p[vi, j]) * vert_n[vi, j]
            nn += vert_n[vi, j] * nf[j]
        shift -= w * vert_c[vi] * h * nn
    return PHONG_ALPHA * shift


@njit(cache=True)
def facet_point_normal(p, f, tri_v0, tri_e, tri_gram_inv, faces, vert_n, nf):
    """The barycentric coordinates ``(u, v)`` of the point ``p`` (3,) of facet ``f`` (weights
    ``(1 - u - v, u, v)``), and its interpolated vertex normal written into ``nf`` (3,)
    (not normalised; continuous across facet edges)."""
    r1 = 0.0
    r2 = 0.0
    for j in range(3):
        r1 += tri_e[f, 0, j] * (p[j] - tri_v0[f, j])
        r2 += tri_e[f, 1, j] * (p[j] - tri_v0[f, j])
    u = tri_gram_inv[f, 0, 0] * r1 + tri_gram_inv[f, 0, 1] * r2
    v = tri_gram_inv[f, 1, 0] * r1 + tri_gram_inv[f, 1, 1] * r2
    v0, v1, v2 = faces[f, 0], faces[f, 1], faces[f, 2]
    for j in range(3):
        nf[j] = vert_n[v0, j] + u * (vert_n[v1, j] - vert_n[v0, j]) + v * (vert_n[v2, j] - vert_n[v0, j])
    return u, v


@njit(cache=True)
def phong_ray_distance(origins, dirs, t, tri, tri_v0, tri_e, tri_gram_inv, faces, vert_p, vert_n, vert_c):
    """The ray distances (k,) mm to the Phong surface from those ``t`` (k,) to the flat facets
    ``tri`` (rays ``origins + t dirs``, shifted femoral frame); unchanged where the
    interpolated normal does not face the ray."""
    out = t.copy()
    p = np.empty(3)
    nf = np.empty(3)
    for k in range(t.shape[0]):
        f = tri[k]
        for j in range(3):
            p[j] = origins[k, j] + t[k] * dirs[k, j]
        u, v = facet_point_normal(p, f, tri_v0, tri_e, tri_gram_inv, faces, vert_n, nf)
        e_n = dirs[k, 0] * nf[0] + dirs[k, 1] * nf[1] + dirs[k, 2] * nf[2]
        if e_n < 0.0:
            out[k] += phong_shift(p, 1.0 - u - v, u, v, faces[f, 0], faces[f, 1], faces[f, 2], vert_p, vert_n,
                                  vert_c, nf) / e_n
    return out


def phong_bulge(faces, vert_p, vert_n, vert_c) -> float:
    """An upper bound (mm) of how far any facet's Phong surface lies outside its flat chord:
    ``alpha max |(v_j - v_i) . n_i| c_i`` over each facet's vertex pairs (the projection
    distance is linear over the facet, largest at a vertex)."""
    worst = 0.0
    for i in range(3):
        vi = faces[:, i]
        for j in range(3):
            if i != j:
                h = np.abs(np.einsum("ij,ij->i", vert_p[faces[:, j]] - vert_p[vi], vert_n[vi])) * vert_c[vi]
                worst = max(worst, float(h.max(initial=0.0)))
    return PHONG_ALPHA * worst


def crease_weights(faces, vert_n, face_n) -> np.ndarray:
    """Per vertex (nv,): 1 where its normal is within CREASE_DEG[0] of each of its facets'
    normals (a sampled smooth surface), 0 beyond CREASE_DEG[1] (a crease), linear between."""
    cos_min = np.ones(len(vert_n))
    for c in range(3):
        np.minimum.at(cos_min, faces[:, c], np.einsum("ij,ij->i", vert_n[faces[:, c]], face_n))
    lo, hi = np.cos(np.radians(CREASE_DEG[1])), np.cos(np.radians(CREASE_DEG[0]))
    return np.clip((cos_min - lo) / (hi - lo), 0.0, 1.0)


def facet_frames(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per facet of a mesh (``vertices`` (nv, 3) mm, ``faces`` (m, 3)): its first vertex (m, 3),
    unit normal (m, 3), edge vectors ``e1 = v1 - v0, e2 = v2 - v0`` (m, 2, 3) and the inverse of
    their Gram matrix (m, 2, 2) (a point ``p`` of the facet has barycentric weights
    ``(1 - u - v, u, v)``, ``(u, v) = M (e1 . (p - v0), e2 . (p - v0))``), and twice its area
    (m,) mm^2 (1 for a degenerate facet)."""
    tris = np.asarray(vertices, dtype=float)[np.asarray(faces)]
    e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    fn = np.cross(e1, e2)
    twice_area = np.linalg.norm(fn, axis=1)
    twice_area[twice_area == 0] = 1.0
    d00, d01, d11 = (np.einsum("ij,ij->i", u, v) for u, v in ((e1, e1), (e1, e2), (e2, e2)))
    det = d00 * d11 - d01 * d01
    det[det == 0] = 1.0
    gram_inv = np.stack([d11, -d01, -d01, d00], axis=1).reshape(-1, 2, 2) / det[:, None, None]
    return (np.ascontiguousarray(tris[:, 0, :]), fn / twice_area[:, None], np.stack([e1, e2], axis=1), gram_inv,
            twice_area)


def normal_gradients(faces, vert_n, tri_e, tri_gram_inv, twice_area, per_vertex: bool) -> np.ndarray:
    """A mesh's normal gradient ``G`` (3, 3) with ``dN = G s`` for a move ``s`` (mm) in a
    facet (1/mm): each facet's from its linearly interpolated vertex normals (``D M E``, ``D``
    the vertex-normal differences, ``M`` the inverse Gram matrix, ``E`` the edge vectors), or per
    vertex (``per_vertex``), the area-weighted mean of its facets' (continuous once
    interpolated). Returns (facets or vertices, 3, 3)."""
    D = np.stack([vert_n[faces[:, 1]] - vert_n[faces[:, 0]], vert_n[faces[:, 2]] - vert_n[faces[:, 0]]], axis=2)
    per_facet = np.einsum("fja,fab,fbm->fjm", D, tri_gram_inv, tri_e)
    if not per_vertex:
        return np.ascontiguousarray(per_facet)
    total = np.zeros((len(vert_n), 3, 3))
    weight = np.zeros(len(vert_n))
    for c in range(3):
        np.add.at(total, faces[:, c], twice_area[:, None, None] * per_facet)
        np.add.at(weight, faces[:, c], twice_area)
    return np.ascontiguousarray(total / np.maximum(weight, 1e-300)[:, None, None])
