"""What a person checks first in an EF run: are its pressures, its contact and its loads physical?

One job: :func:`physical_checks` evaluates the EF model's element state at the poses of a run
(the EF baseline of a study) and returns verdicts a report shows beside the seed figures. A run
can meet every seed figure against a baseline that is itself unphysical - meshes in the wrong
frame or units, a layer far too stiff or thin, a femur riding on the rim - and the figures would
still say "ok" (the shared DM meshes were once used with x pointing posterior). These checks are
what an engineer reads off the pressure map and the trajectory:

- **peak contact pressure** (MPa) over the run against ``pressure_limit_mpa`` (60 by default):
  UHMWPE yields at about 20-25 MPa in uniaxial tension and compression (Kurtz, *UHMWPE
  Biomaterials Handbook*, 2nd ed., 2009), and computed peak contact pressures of total knees
  under gait loads are tens of MPa (this project's EF: ~24 MPa on the Grand Challenge DM implant,
  ~31 MPa on the built-in one); above ~60 MPa the linear layer is far outside what the material
  carries and the usual cause is the input (units, frame, modulus, thickness), not the design;
- **layer squeeze**: the largest element penetration over the layer thickness, d/h, against
  ``penetration_limit`` (0.5): the elastic-foundation law is a small-strain model;
- **contact at the edge of the element grid**: a loaded element within one element pitch of
  its compartment grid's boundary, carrying at least ``edge_load_fraction`` (5 %) of the
  compartment's load: the contact reaches the edge of the modelled articular surface (the femur
  on the insert's rim, or a grid too small for the design), where the EF loads are truncated;
- **both compartments loaded** where the axial load is high (rows above half its peak): the
  smaller compartment's share of the axial force against ``min_compartment_share`` (5 %): in a
  knee simulator under ISO 14243-1 loading both condyles stay in contact in stance, so a lifted
  condyle there usually means a mirrored (left/right) or mis-seated implant.

Thresholds are parameters (:class:`PlausibilityLimits`); each verdict carries the value, the
limit, where it happened and what to check. Nothing here changes a run: the checks are reported.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from kneesim.contact.ef import LATERAL, MEDIAL

__all__ = ["PlausibilityLimits", "failed_check_lines", "physical_checks"]


@dataclass(frozen=True)
class PlausibilityLimits:
    """pressure_limit_mpa: largest plausible element pressure (MPa). penetration_limit: largest
    plausible d/h (-). edge_load_fraction: share (-) of a compartment's axial force within one
    element pitch of its grid's boundary that counts as edge contact. min_compartment_share:
    smallest plausible share (-) of the axial force on either compartment at rows whose axial
    force is at least ``loaded_fraction`` (-) of the run's peak."""

    pressure_limit_mpa: float = 60.0
    penetration_limit: float = 0.5
    edge_load_fraction: float = 0.05
    min_compartment_share: float = 0.05
    loaded_fraction: float = 0.5

    def __post_init__(self):
        for key, value in asdict(self).items():
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"PlausibilityLimits.{key} must be > 0, got {value!r}")
        for key in ("edge_load_fraction", "min_compartment_share", "loaded_fraction"):
            if getattr(self, key) >= 1:
                raise ValueError(f"PlausibilityLimits.{key} is a fraction (< 1), got {getattr(self, key)!r}")


def _edge_mask(grid) -> np.ndarray:
    """(n,) bool: elements within one element pitch of their compartment grid's x or z bounds."""
    edge = np.zeros(grid.n_elements, dtype=bool)
    n_ap, n_ml = grid.shape
    for code in (MEDIAL, LATERAL):
        sel = np.asarray(grid.compartment) == code
        if not sel.any():
            continue
        x, z = grid.centers[sel, 0], grid.centers[sel, 2]
        px = (x.max() - x.min()) / max(n_ap - 1, 1)
        pz = (z.max() - z.min()) / max(n_ml - 1, 1)
        edge[sel] = ((x < x.min() + 0.99 * px) | (x > x.max() - 0.99 * px)
                     | (z < z.min() + 0.99 * pz) | (z > z.max() - 0.99 * pz))
    return edge


def physical_checks(ef_model, time_s, poses, limits: PlausibilityLimits = PlausibilityLimits()) -> dict:
    """Verdicts on the EF model's contact at the rows of a run.

    ef_model: an EF contact model (it must declare ``element_state``; its element ``grid`` is
    read); time_s (n,) s and poses (n, 6) [mm, deg]: the run's rows.
    Returns ``{"ok": bool, "checks": {name: {"ok", "value", "limit", "time_s", "what", "hint"}},
    "limits": {...}, "n_rows": n}``; a check with nothing to judge (no loaded rows) is ok with
    value None.
    """
    time_s = np.asarray(time_s, dtype=float)
    poses = np.asarray(poses, dtype=float).reshape(-1, 6)
    if poses.shape[0] != time_s.shape[0]:
        raise ValueError(f"physical_checks: {time_s.shape[0]} times but {poses.shape[0]} poses")
    grid = ef_model.grid
    edge = _edge_mask(grid)
    comp = np.asarray(grid.compartment)
    peak_p = np.zeros(len(poses))
    ratio = np.zeros(len(poses))
    edge_share = np.zeros(len(poses))
    fy = np.zeros((len(poses), 2))
    for i, pose in enumerate(poses):
        state = ef_model.element_state(pose)
        if state is None:
            raise ValueError("physical_checks needs a contact model that declares element_state (the EF model)")
        p = np.asarray(state.pressure_mpa)
        peak_p[i] = state.max_pressure_mpa
        ratio[i] = float(state.max_penetration_ratio)
        fy[i] = state.compartment_loads[[MEDIAL, LATERAL], 1]
        force = p * grid.areas  # element contact force (N), zero out of contact
        load = np.bincount(comp, force, minlength=2)
        on_edge = np.bincount(comp[edge], force[edge], minlength=2)
        edge_share[i] = float(np.max(np.divide(on_edge, load, out=np.zeros(2), where=load > 0)))
    total = fy.sum(axis=1)
    loaded = total >= limits.loaded_fraction * max(float(total.max()), 1e-12)
    share = np.where(loaded, fy.min(axis=1) / np.maximum(total, 1e-12), np.inf)

    def verdict(values, limit, above_is_bad, what, hint):
        i = int(np.argmax(values) if above_is_bad else np.argmin(values))
        v = values[i]
        if not np.isfinite(v):
            return {"ok": True, "value": None, "limit": limit, "time_s": None, "what": what, "hint": hint}
        ok = bool(v <= limit) if above_is_bad else bool(v >= limit)
        return {"ok": ok, "value": float(v), "limit": limit, "time_s": float(time_s[i]), "what": what, "hint": hint}

    checks = {
        "peak_pressure_MPa": verdict(
            peak_p, limits.pressure_limit_mpa, True, "largest element contact pressure over the run (MPa)",
            "UHMWPE yields at ~20-25 MPa and total-knee contact pressures are tens of MPa: check the mesh units "
            "(--units), the axes (--axes, kneesim inspect) and the layer's modulus and thickness"),
        "layer_squeeze": verdict(
            ratio, limits.penetration_limit, True, "largest element penetration / layer thickness (-)",
            "the elastic-foundation law is a small-strain model: check the layer thickness and modulus, and "
            "that the meshes are seated (--seat)"),
        "edge_contact_share": verdict(
            edge_share, limits.edge_load_fraction, True,
            "largest share of a compartment's contact force within one element of its grid's edge (-)",
            "the contact reaches the edge of the modelled surface, where the EF loads are truncated: the femur "
            "overhangs the insert's edge or rides on its rim (edge loading: the design's own where its ML or AP "
            "motion is free), or the element grid is too small; else check the axes, the seating and the insert mesh"),
        "min_compartment_share": verdict(
            share, limits.min_compartment_share, False,
            "smallest share of the axial force on either compartment where the axial force is high (-)",
            "a condyle lifts off under stance loads: check the laterality (--mirror), the axes and the seating"),
    }
    return {"ok": all(c["ok"] for c in checks.values()), "checks": checks, "limits": asdict(limits),
            "n_rows": int(len(poses))}


def failed_check_lines(result: dict) -> list[str]:
    """One console line per failed check of a :func:`physical_checks` result (none if all pass)."""
    return [f"check the EF run: {name} {c['value']:.3g} at t = {c['time_s']:.3f} s (limit {c['limit']:g}): {c['hint']}"
            for name, c in (result or {}).get("checks", {}).items() if not c["ok"]]
