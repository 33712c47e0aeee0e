"""Physical checks of an EF run (kneesim.study.plausibility): plausible on the built-in implant,
flagged where the input makes them implausible, and each rule on crafted element states."""
import numpy as np
import pytest

from kneesim.contact.ef import LATERAL, MEDIAL, ContactState
from kneesim.contact.spec import ContactSpec, build_contact_model
from kneesim.geometry.grid import ElementGrid
from kneesim.study.plausibility import PlausibilityLimits, failed_check_lines, physical_checks

POSES = np.array([[0.0, y, 0.0, 0.0, 0.0, 0.0] for y in (-0.02, -0.06, -0.12)])
TIMES = np.array([0.0, 0.1, 0.2])


def test_the_built_in_implant_is_plausible_and_a_ten_times_stiffer_layer_is_not():
    ef = build_contact_model(ContactSpec(grid=(31, 17)))
    ok = physical_checks(ef, TIMES, POSES)
    assert ok["ok"], ok
    peak = ok["checks"]["peak_pressure_MPa"]
    assert 1.0 < peak["value"] < 60.0 and peak["time_s"] == 0.2  # deepest pose, tens of MPa at most
    share = ok["checks"]["min_compartment_share"]["value"]
    assert share == pytest.approx(0.5, abs=0.02)  # symmetric design, neutral pose: half each
    stiff = build_contact_model(ContactSpec(grid=(31, 17), ef={"modulus_mpa": 4630.0}))
    bad = physical_checks(stiff, TIMES, POSES)
    # the linear law: pressure proportional to the modulus at the same penetration
    assert bad["checks"]["peak_pressure_MPa"]["value"] == pytest.approx(10 * peak["value"], rel=1e-9)
    assert not bad["ok"] and not bad["checks"]["peak_pressure_MPa"]["ok"]
    assert "units" in bad["checks"]["peak_pressure_MPa"]["hint"]


class _Crafted:
    """An EF-like model whose element states are given: a 5 x 4 lattice per compartment."""

    def __init__(self, pressures):
        xs, zs = np.linspace(0, 8, 5), np.linspace(1, 7, 4)
        X, Z = np.meshgrid(xs, zs, indexing="ij")
        med = np.column_stack([X.ravel(), np.zeros(20), -Z.ravel()])
        lat = np.column_stack([X.ravel(), np.zeros(20), Z.ravel()])
        self.grid = ElementGrid(centers=np.vstack([med, lat]), normals=np.tile([0.0, 1.0, 0.0], (40, 1)),
                                areas=np.ones(40), compartment=np.r_[np.full(20, MEDIAL), np.full(20, LATERAL)],
                                shape=(5, 4))
        self.pressures = pressures

    def element_state(self, pose):
        p = np.asarray(self.pressures[int(pose[0])], dtype=float)
        comp = np.zeros((2, 6))
        comp[MEDIAL, 1], comp[LATERAL, 1] = p[:20].sum(), p[20:].sum()
        return ContactState(loads=comp.sum(axis=0), pressure_mpa=p, penetration_mm=p * 1e-3,
                            n_in_contact=int((p > 0).sum()), max_pressure_mpa=float(p.max()),
                            compartment_loads=comp, max_penetration_ratio=float(p.max()) * 1e-3 / 8.0,
                            n_past_lookback=0)


def _centre_patch(scale_med=1.0, scale_lat=1.0):
    p = np.zeros(40)
    inner = [6, 9, 10, 13]  # lattice (1..3, 1..2): away from every edge
    p[inner] = 10.0 * scale_med
    p[[20 + i for i in inner]] = 10.0 * scale_lat
    return p


def test_edge_contact_and_a_lifted_condyle_are_flagged_with_where_they_happened():
    centred = _centre_patch()
    on_edge = centred.copy()
    on_edge[[20 + 19]] = 5.0  # the lateral compartment's last element: an anterior, outer corner
    lifted = _centre_patch(scale_med=2.0, scale_lat=0.02)  # lateral carries 1 %, under a high axial force
    model = _Crafted([centred, on_edge, lifted])
    poses = np.zeros((3, 6))
    poses[:, 0] = [0, 1, 2]
    res = physical_checks(model, np.array([0.0, 0.5, 0.9]), poses)
    edge = res["checks"]["edge_contact_share"]
    assert not edge["ok"] and edge["time_s"] == 0.5 and edge["value"] == pytest.approx(5 / 45)
    lift = res["checks"]["min_compartment_share"]
    assert not lift["ok"] and lift["time_s"] == 0.9 and lift["value"] == pytest.approx(0.8 / 80.8)
    assert res["checks"]["peak_pressure_MPa"]["ok"] and not res["ok"]
    lines = failed_check_lines(res)  # what the console says: the two failed checks, with when
    assert len(lines) == 2 and "edge_contact_share" in lines[0] and "t = 0.500 s" in lines[0]
    assert "min_compartment_share" in lines[1] and "--mirror" in lines[1]
    # the centred patch alone passes every check; rows under half the peak axial force are not
    # judged for lift-off (swing)
    light = _centre_patch(0.1, 0.0)
    alone = physical_checks(_Crafted([centred, light]), np.array([0.0, 0.5]), np.array([[0.0] * 6, [1.0] + [0.0] * 5]))
    assert alone["ok"], alone
    assert failed_check_lines(alone) == [] and failed_check_lines(None) == []
    looser = physical_checks(model, np.array([0.0, 0.5, 0.9]), poses,
                             PlausibilityLimits(edge_load_fraction=0.2, min_compartment_share=0.005))
    assert looser["ok"]


def test_bad_limits_and_mismatched_rows_are_refused():
    with pytest.raises(ValueError, match="pressure_limit_mpa"):
        PlausibilityLimits(pressure_limit_mpa=0.0)
    with pytest.raises(ValueError, match="fraction"):
        PlausibilityLimits(min_compartment_share=1.5)
    with pytest.raises(ValueError, match="3 times but 2 poses"):
        physical_checks(_Crafted([_centre_patch()]), np.zeros(3), np.zeros((2, 6)))
