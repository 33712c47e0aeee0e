"""An implant: femoral-component surface and insert articular surface, each a triangle mesh.

Both meshes are in mm, ``femoral`` in the femoral frame and ``insert`` in the insert frame; a
pose (see :mod:`kneesim.geometry.pose`) places one relative to the other, rotating about the
femoral-frame origin.

Pose zero must be the reference the user asked for. Meshes read from files are used exactly as
they are in their files (after unit conversion). When seating is asked for, the seating
translation ``seat_offset_mm`` (the femoral origin's position in the *file* insert frame at the
seated pose) is subtracted from the insert mesh, so the insert frame is the file's insert frame
translated to put its origin on the seated femoral origin: then pose zero is seated, rotations
stay about the femoral origin (e.g. a flexion axis), and nothing is rotated. The built-in
implant is generated directly in such frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh


@dataclass(frozen=True, eq=False)
class Implant:
    """femoral: femoral-component surface (femoral frame, mm). insert: insert articular surface
    (insert frame, mm). seat_offset_mm: (3,) translation removed from the insert file frame by
    seating (zeros if none). split_z_mm: ML coordinate (insert frame, mm) where medial and
    lateral compartments split; None = the insert's ML mid-plane. provenance: how it was made
    (parameters, files, units), copied into reports."""

    femoral: trimesh.Trimesh
    insert: trimesh.Trimesh
    name: str = "implant"
    seat_offset_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    split_z_mm: float | None = None
    provenance: dict = field(default_factory=dict)
