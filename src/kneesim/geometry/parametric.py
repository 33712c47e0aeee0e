"""The built-in implant: a parametric generic cruciate-retaining (CR) total knee replacement.

One job: turn a :class:`ParametricImplant` (radii, spacing, sizes in mm/deg) into an
:class:`~kneesim.geometry.implant.Implant` whose two triangle meshes are generated directly in
the frames of docs/conventions.md, so pose zero is the seated reference at full extension.

Femoral frame: origin ON the flexion axis (the centre line of the posterior condylar arcs),
x anterior, y superior, z lateral. Each condyle (centre plane z = -/+ spacing/2) has a sagittal
"J-curve": a distal arc of radius ``Rd`` joined tangent-continuously to a posterior arc of radius
``Rp`` centred on the flexion axis, at the normal angle ``theta_j``. The curve is swept with the
frontal radius ``Rf`` (each arc gives an exact torus section). A curve point is parametrised by
its outward normal angle ``theta``: the normal is ``(-sin theta, -cos theta, 0)``, which is the
point touching a flat insert at flexion ``zr = theta``.

Insert frame: the femoral origin at the seated pose. The articular surface is a height field
``y = y_low + s(x - x_low) + f(|z|)``: a sagittal circle ``Rs`` about each dish bottom and a
frontal circle ``Rfi`` about each compartment centre, continued by its tangent beyond
``insert_frontal_circle_halfwidth_mm`` and rounded by a cap of radius ``eminence_radius_mm`` over
the mid-plane (the raised central region). ``(x_low, y_low)`` is the femur's lowest point, so the
lowest femoral points touch the lowest dish points at pose zero (zero load; load for yt < 0).

Exact left-right symmetry: the medial half of each mesh is generated and mirrored (z -> -z, face
winding reversed) to make the lateral half - except for an insert whose lateral dish has its own
sagittal radius (``lateral_insert_sagittal_radius_mm``, the medial-pivot variant), generated as
one lattice over both halves. Meshes are generated here by hand (not by a trimesh
primitive) because no primitive gives a trimmed torus patch or this height field with vertex rows
exactly on the lowest points.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import trimesh

from kneesim.geometry.implant import Implant
from kneesim.geometry.mesh_io import export_implant_stl  # noqa: F401  (re-exported: STL export)

__all__ = [
    "ParametricImplant",
    "builtin_implant",
    "femoral_mesh",
    "insert_mesh",
    "femoral_signed_distance_mm",
    "insert_height_mm",
    "export_implant_stl",
    "VARIANTS",
    "variant",
]


def _eminence_tangent_mm(p: "ParametricImplant") -> float:
    """|z| (mm) where the central cap meets the straight frontal flank."""
    slope = _frontal_slope(p)
    return p.eminence_radius_mm * slope / math.sqrt(1.0 + slope * slope)


def _frontal_slope(p: "ParametricImplant") -> float:
    r, u = p.insert_frontal_radius_mm, p.insert_frontal_circle_halfwidth_mm
    return u / math.sqrt(r * r - u * u)


@dataclass(frozen=True)
class ParametricImplant:
    """Parameters of the built-in generic CR implant (mm, deg). Sources in docs/geometry.md.

    Femoral component:
      femoral_distal_radius_mm: sagittal radius of the distal arc (Rd; measured 38.3-38.5 on the
        shared real CR implant).
      femoral_posterior_radius_mm: sagittal radius of the posterior arc, centred on the flexion
        axis (Rp; ~20.6 measured).
      femoral_junction_angle_deg: normal angle (= flexion angle of contact on a flat insert) where
        the distal arc hands over to the posterior arc (~40 measured).
      femoral_frontal_radius_mm: frontal (coronal) radius of each condyle (Rf; chosen, typical).
      condyle_spacing_mm: ML distance between the condyle centre planes (~51-52 measured).
      condyle_width_mm: ML width of each condylar surface patch.
      femoral_arc_min_deg / femoral_arc_max_deg: range of normal angles covered (hyperextension
        to deep flexion, with margin for the dish slope and AP translation).
    Insert:
      insert_sagittal_radius_mm: sagittal dish radius (Rs; ~55-57 measured).
      insert_frontal_radius_mm: frontal dish radius (Rfi > Rf gives frontal conformity; chosen).
      insert_frontal_circle_halfwidth_mm: ML half-width of the frontal circle about each
        compartment centre; beyond it the profile continues along its tangent.
      eminence_radius_mm: radius of the cap rounding the raised central region at z = 0.
      insert_width_ml_mm, insert_depth_ap_mm: insert footprint (ML x AP), centred in AP on the
        dish bottoms and in ML on the mid-plane.
      lateral_insert_sagittal_radius_mm: sagittal dish radius of the lateral compartment (z > 0)
        when it differs from the medial one (an asymmetric, medial-pivot-like insert: a
        conforming medial dish and a flatter lateral one); None = ``insert_sagittal_radius_mm``
        (symmetric). Across the raised central region the two sagittal curves blend smoothly.
    Meshing:
      femoral_spacing_mm, insert_spacing_mm: target edge length of the generated meshes.
    """

    femoral_distal_radius_mm: float = 38.0
    femoral_posterior_radius_mm: float = 21.0
    femoral_junction_angle_deg: float = 40.0
    femoral_frontal_radius_mm: float = 24.0
    condyle_spacing_mm: float = 52.0
    condyle_width_mm: float = 24.0
    femoral_arc_min_deg: float = -25.0
    femoral_arc_max_deg: float = 115.0
    insert_sagittal_radius_mm: float = 57.0
    insert_frontal_radius_mm: float = 30.0
    insert_frontal_circle_halfwidth_mm: float = 12.0
    eminence_radius_mm: float = 5.0
    insert_width_ml_mm: float = 80.0
    insert_depth_ap_mm: float = 53.0
    femoral_spacing_mm: float = 0.3
    insert_spacing_mm: float = 0.3
    lateral_insert_sagittal_radius_mm: float | None = None
    name: str = "builtin-cr"

    def __post_init__(self):
        for key, value in asdict(self).items():
            if key == "name" or (key == "lateral_insert_sagittal_radius_mm" and value is None):
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f"ParametricImplant.{key} must be a finite number, got {value!r}")
            if key.endswith("_mm") and value <= 0:
                raise ValueError(f"ParametricImplant.{key} must be > 0 mm, got {value}")
        rd, rp, rf = self.femoral_distal_radius_mm, self.femoral_posterior_radius_mm, self.femoral_frontal_radius_mm
        if rd <= rp:
            raise ValueError(f"femoral_distal_radius_mm ({rd}) must exceed femoral_posterior_radius_mm ({rp})")
        if not (self.femoral_arc_min_deg < 0.0 < self.femoral_junction_angle_deg < self.femoral_arc_max_deg < 180.0):
            raise ValueError(
                "need femoral_arc_min_deg < 0 < femoral_junction_angle_deg < femoral_arc_max_deg < 180, got "
                f"{self.femoral_arc_min_deg}, {self.femoral_junction_angle_deg}, {self.femoral_arc_max_deg}"
            )
        half = 0.5 * self.condyle_width_mm
        if half >= rf:
            raise ValueError(f"condyle_width_mm/2 ({half}) must be below femoral_frontal_radius_mm ({rf})")
        if rp - rf + math.sqrt(rf * rf - half * half) <= 0.0:
            raise ValueError("posterior condyle torus self-intersects: reduce condyle_width_mm or the frontal radius")
        if self.condyle_width_mm >= self.condyle_spacing_mm:
            raise ValueError(f"condyle_width_mm ({self.condyle_width_mm}) must be below condyle_spacing_mm")
        rs, rfi, ut = self.insert_sagittal_radius_mm, self.insert_frontal_radius_mm, self.insert_frontal_circle_halfwidth_mm
        for label, radius in (("insert_sagittal_radius_mm", rs),
                              ("lateral_insert_sagittal_radius_mm", self.lateral_insert_sagittal_radius_mm)):
            if radius is not None and 0.5 * self.insert_depth_ap_mm >= radius:
                raise ValueError(f"insert_depth_ap_mm/2 ({0.5 * self.insert_depth_ap_mm}) must be below {label} ({radius})")
        if ut >= rfi:
            raise ValueError(f"insert_frontal_circle_halfwidth_mm ({ut}) must be below insert_frontal_radius_mm ({rfi})")
        zc = 0.5 * self.condyle_spacing_mm
        if 0.5 * self.insert_width_ml_mm <= zc + ut:
            raise ValueError("insert_width_ml_mm too small for condyle_spacing_mm + the frontal circle")
        if _eminence_tangent_mm(self) >= zc - ut:
            raise ValueError("eminence_radius_mm too large: the cap would reach the frontal circle")

    # --- derived geometry (femoral frame, sagittal plane) ---------------------------------
    @property
    def distal_centre_mm(self) -> np.ndarray:
        """(2,) x, y of the distal arc's centre; tangent continuity puts it on the line from the
        flexion axis through the junction point, at Rd - Rp from the axis."""
        return (self.femoral_posterior_radius_mm - self.femoral_distal_radius_mm) * _normal2(
            math.radians(self.femoral_junction_angle_deg)
        )

    @property
    def lowest_point_mm(self) -> np.ndarray:
        """(2,) x, y of the femur's lowest point at full extension (normal angle 0)."""
        return _sagittal_point(self, np.array([0.0]))[0]


def _normal2(theta_rad):
    """Outward sagittal normal(s) (x, y) of normal angle theta (rad): (-sin, -cos)."""
    t = np.asarray(theta_rad, dtype=float)
    return np.stack([-np.sin(t), -np.cos(t)], axis=-1)


def _sagittal_point(p: ParametricImplant, theta_deg: np.ndarray) -> np.ndarray:
    """(n, 2) J-curve points (x, y mm) at normal angles theta (deg)."""
    theta = np.radians(np.asarray(theta_deg, dtype=float))
    distal = theta <= math.radians(p.femoral_junction_angle_deg)
    centre = np.where(distal[:, None], p.distal_centre_mm[None, :], 0.0)
    radius = np.where(distal, p.femoral_distal_radius_mm, p.femoral_posterior_radius_mm)
    return centre + radius[:, None] * _normal2(theta)


def _samples(breaks, length_per_unit, spacing):
    """1-D samples through every breakpoint (kept exactly), about ``spacing`` mm apart, where a
    unit of the parameter spans ``length_per_unit[k]`` mm on segment k."""
    out = [np.array([breaks[0]], dtype=float)]
    for k in range(len(breaks) - 1):
        a, b = breaks[k], breaks[k + 1]
        n = max(1, math.ceil(abs(b - a) * length_per_unit[k] / spacing))
        seg = np.linspace(a, b, n + 1)[1:]
        seg[-1] = b
        out.append(seg)
    return np.concatenate(out)


def _grid_faces(n_rows: int, n_cols: int, flip: bool) -> np.ndarray:
    """Two triangles per quad of an (n_rows x n_cols) vertex lattice, row-major vertex ids."""
    i, j = np.meshgrid(np.arange(n_rows - 1), np.arange(n_cols - 1), indexing="ij")
    a = (i * n_cols + j).ravel()
    b, c, d = a + n_cols, a + n_cols + 1, a + 1  # (i+1,j), (i+1,j+1), (i,j+1)
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return faces[:, ::-1].copy() if flip else faces


def _mirror_z(vertices: np.ndarray, faces: np.ndarray, seam: np.ndarray | None = None):
    """Append the z -> -z mirror image of a mesh half (winding reversed so normals mirror too).
    ``seam``: bool mask of vertices on z = 0, shared rather than duplicated."""
    n = len(vertices)
    keep = np.ones(n, bool) if seam is None else ~seam
    new_id = np.arange(n)
    new_id[keep] = n + np.arange(keep.sum())
    mirrored = vertices[keep] * np.array([1.0, 1.0, -1.0])
    verts = np.concatenate([vertices, mirrored])
    faces_m = new_id[faces][:, ::-1]
    return verts, np.concatenate([faces, faces_m])


def femoral_mesh(p: ParametricImplant = ParametricImplant()) -> trimesh.Trimesh:
    """Femoral condylar surfaces (femoral frame, mm), outward normals, medial at z < 0."""
    rf = p.femoral_frontal_radius_mm
    tj = p.femoral_junction_angle_deg
    theta = _samples(
        [p.femoral_arc_min_deg, 0.0, tj, p.femoral_arc_max_deg],
        [math.radians(1) * r for r in (p.femoral_distal_radius_mm, p.femoral_distal_radius_mm, p.femoral_posterior_radius_mm)],
        p.femoral_spacing_mm,
    )
    phi_max = math.degrees(math.asin(0.5 * p.condyle_width_mm / rf))
    phi = np.radians(_samples([-phi_max, 0.0, phi_max], [math.radians(1) * rf] * 2, p.femoral_spacing_mm))
    pts = _sagittal_point(p, theta)  # (nt, 2)
    nrm = _normal2(np.radians(theta))  # (nt, 2)
    # S = P + Rf (cos(phi) - 1) n + Rf sin(phi) e_z: exactly P on the centre plane (phi = 0).
    cphi = (np.cos(phi) - 1.0) * rf
    xy = pts[:, None, :] + cphi[None, :, None] * nrm[:, None, :]
    z = np.broadcast_to(-0.5 * p.condyle_spacing_mm + rf * np.sin(phi)[None, :], xy.shape[:2])
    verts = np.concatenate([xy, z[..., None]], axis=-1).reshape(-1, 3)
    # rows advance in theta (toward posterior), columns in +z: (d theta) x (d z) points inward,
    # so the lattice winding is flipped to make normals outward.
    faces = _grid_faces(len(theta), len(phi), flip=True)
    verts, faces = _mirror_z(verts, faces)
    return trimesh.Trimesh(verts, faces, process=False)


def _frontal_profile(p: ParametricImplant, z: np.ndarray) -> np.ndarray:
    """Insert frontal rise (mm) above the dish bottom at ML coordinate(s) z (mm); even in z."""
    u = np.abs(np.asarray(z, dtype=float))
    r, ut = p.insert_frontal_radius_mm, p.insert_frontal_circle_halfwidth_mm
    d = u - 0.5 * p.condyle_spacing_mm  # from the compartment centre, + toward the periphery
    slope = _frontal_slope(p)
    rise_t = r - math.sqrt(r * r - ut * ut)
    circle = r - np.sqrt(np.maximum(r * r - d * d, 0.0))
    flank = rise_t + slope * (np.abs(d) - ut)
    out = np.where(np.abs(d) <= ut, circle, flank)
    # cap over the mid-plane, tangent to the inner flank at |z| = zf
    re, zf = p.eminence_radius_mm, _eminence_tangent_mm(p)
    flank_at_zf = rise_t + slope * (0.5 * p.condyle_spacing_mm - zf - ut)
    cap = flank_at_zf - re / math.sqrt(1.0 + slope * slope) + np.sqrt(np.maximum(re * re - u * u, 0.0))
    return np.where(u < zf, cap, out)


def _sagittal_rise(rs: float, dx: np.ndarray) -> np.ndarray:
    return rs - np.sqrt(rs * rs - dx * dx)


def insert_height_mm(p: ParametricImplant, x_mm, z_mm) -> np.ndarray:
    """Exact articular-surface height y (mm, insert frame) at x, z (mm), broadcast."""
    x0, y0 = p.lowest_point_mm
    rs = p.insert_sagittal_radius_mm
    dx = np.asarray(x_mm, dtype=float) - x0
    sagittal = _sagittal_rise(rs, dx)
    if p.lateral_insert_sagittal_radius_mm is not None:
        # medial (z < 0) and lateral dishes, blended by a C1 smoothstep across the cap's width
        zf = _eminence_tangent_mm(p)
        w = np.clip((np.asarray(z_mm, dtype=float) + zf) / (2.0 * zf), 0.0, 1.0)
        w = w * w * (3.0 - 2.0 * w)
        sagittal = (1.0 - w) * sagittal + w * _sagittal_rise(p.lateral_insert_sagittal_radius_mm, dx)
    return y0 + sagittal + _frontal_profile(p, z_mm)


def insert_mesh(p: ParametricImplant = ParametricImplant()) -> trimesh.Trimesh:
    """Insert articular surface (insert frame, mm), a height-field sheet with +y normals."""
    x0 = float(p.lowest_point_mm[0])
    hd = 0.5 * p.insert_depth_ap_mm
    x = _samples([x0 - hd, x0, x0 + hd], [1.0, 1.0], p.insert_spacing_mm)
    zc, ut, zf = 0.5 * p.condyle_spacing_mm, p.insert_frontal_circle_halfwidth_mm, _eminence_tangent_mm(p)
    z = _samples([-0.5 * p.insert_width_ml_mm, -zc - ut, -zc, -zc + ut, -zf, 0.0], [1.0] * 5, p.insert_spacing_mm)
    if p.lateral_insert_sagittal_radius_mm is not None:  # asymmetric: one lattice over both halves
        z = np.concatenate([z, -z[-2::-1]])
    X, Z = np.meshgrid(x, z, indexing="ij")
    verts = np.stack([X, insert_height_mm(p, X, Z), Z], axis=-1).reshape(-1, 3)
    # rows in +x, columns in +z: (d x) x (d z) points down, so flip for +y normals
    faces = _grid_faces(len(x), len(z), flip=True)
    if p.lateral_insert_sagittal_radius_mm is not None:
        return trimesh.Trimesh(verts, faces, process=False)
    seam = np.zeros(X.shape, bool)
    seam[:, -1] = True  # z = 0 column, shared by both halves
    verts, faces = _mirror_z(verts, faces, seam.ravel())
    return trimesh.Trimesh(verts, faces, process=False)


def femoral_signed_distance_mm(p: ParametricImplant, points_mm) -> np.ndarray:
    """Exact signed distance (mm; > 0 outside the femoral material) from femoral-frame points
    (n, 3) to the untrimmed condylar torus sections (each condyle: its own side of z = 0)."""
    q = np.asarray(points_mm, dtype=float)
    rf = p.femoral_frontal_radius_mm
    cd = p.distal_centre_mm
    nj = _normal2(math.radians(p.femoral_junction_angle_deg))
    # the line through the distal centre along the junction normal also passes through the
    # flexion axis: its side tells which arc a point belongs to
    rel = q[:, :2] - cd
    distal = (rel[:, 0] * nj[1] - rel[:, 1] * nj[0]) <= 0.0
    centre = np.where(distal[:, None], cd[None, :], 0.0)
    radius = np.where(distal, p.femoral_distal_radius_mm, p.femoral_posterior_radius_mm)
    rho = np.linalg.norm(q[:, :2] - centre, axis=1)
    dz = np.abs(q[:, 2]) - 0.5 * p.condyle_spacing_mm
    return np.hypot(rho - (radius - rf), dz) - rf


# Named design variants spanning what real inserts do (docs/geometry.md, "Design variants"): the
# built-in CR default, an ultracongruent insert (sagittal and frontal radii close to the
# femur's), a flat-on-flat one (flat frontal profiles on both sides, wide condyles over a
# narrower insert) and an asymmetric medial-pivot-like one (a conforming medial dish, a nearly
# flat lateral one: the lateral condyle rolls back about the medial). Each is a set of overrides of ParametricImplant's defaults.
VARIANTS = {
    "cr": {},
    "ultracongruent": {
        "insert_sagittal_radius_mm": 40.0,
        "insert_frontal_radius_mm": 25.0,
        "name": "ultracongruent",
    },
    "flat": {
        "femoral_frontal_radius_mm": 400.0,
        "condyle_width_mm": 28.0,
        "insert_frontal_radius_mm": 800.0,
        "insert_frontal_circle_halfwidth_mm": 6.0,
        "insert_width_ml_mm": 66.0,
        "name": "flat-on-flat",
    },
    "medial-pivot": {
        "insert_sagittal_radius_mm": 40.0,
        "insert_frontal_radius_mm": 25.0,
        "lateral_insert_sagittal_radius_mm": 120.0,
        "name": "medial-pivot",
    },
}


def variant(name: str, **overrides) -> ParametricImplant:
    """The :class:`ParametricImplant` of the named design variant (``VARIANTS``), with
    ``overrides`` on top (e.g. coarser meshing)."""
    if name not in VARIANTS:
        raise ValueError(f"unknown parametric variant {name!r}; choose one of {', '.join(VARIANTS)}")
    return ParametricImplant(**{**VARIANTS[name], **overrides})


def builtin_implant(params: ParametricImplant = ParametricImplant()) -> Implant:
    """The built-in implant (mm): meshes in the femoral and insert frames, pose zero seated."""
    low = params.lowest_point_mm
    return Implant(
        femoral=femoral_mesh(params),
        insert=insert_mesh(params),
        name=params.name,
        seat_offset_mm=np.zeros(3),
        split_z_mm=0.0,
        provenance={
            "kind": "parametric",
            "parameters": asdict(params),
            "lowest_point_mm": [float(low[0]), float(low[1])],
            "frames": "femoral origin on the flexion axis; insert frame = femoral frame at pose zero (seated, full extension)",
        },
    )
