"""Element grids on the insert's articular surface for the elastic-foundation model.

The study used a 63 x 35 element grid on EACH of the medial and lateral sides of the insert.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
