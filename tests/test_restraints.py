"""Restraint springs: dead bands, asymmetric AP stiffness and signs, the linear 2002 preset."""

from __future__ import annotations

import numpy as np
import pytest

from kneesim.dynamics.restraints import (
    ISO_14243_1_2002,
    ISO_14243_1_2009_CR,
    NONE,
    Restraint,
    restraint_by_name,
)


def test_2009_cr_dead_bands_are_free():
    r = ISO_14243_1_2009_CR
    x = np.linspace(-r.ap_dead_band_mm, r.ap_dead_band_mm, 41)
    a = np.linspace(-r.ie_dead_band_deg, r.ie_dead_band_deg, 41)
    assert np.all(r.ap_force_N(x) == 0.0)
    assert np.all(r.ie_torque_Nmm(a) == 0.0)
    assert r.ie_dead_band_deg == 6.0


def test_2009_cr_asymmetric_ap_restoring():
    r = ISO_14243_1_2009_CR
    band = r.ap_dead_band_mm
    # anterior tibial displacement 1 mm past the band: 9.3 N pulling posteriorly
    assert r.ap_force_N(band + 1.0) == pytest.approx(-9.3)
    # posterior tibial displacement 1 mm past the band: 44 N pushing anteriorly
    assert r.ap_force_N(-band - 1.0) == pytest.approx(44.0)
    # linear outside, measured from the dead-band edge
    x = band + np.array([0.5, 2.0, 7.0])
    np.testing.assert_allclose(r.ap_force_N(x), -9.3 * (x - band))
    np.testing.assert_allclose(r.ap_force_N(-x), 44.0 * (x - band))
    # continuous at the band edges
    assert abs(r.ap_force_N(band + 1e-9)) < 1e-6 and abs(r.ap_force_N(-band - 1e-9)) < 1e-6


def test_ie_restoring_and_symmetric():
    r = ISO_14243_1_2009_CR
    a = np.array([7.0, 10.0, 20.0])
    t = r.ie_torque_Nmm(a)
    assert np.all(t < 0)
    np.testing.assert_allclose(r.ie_torque_Nmm(-a), -t)
    np.testing.assert_allclose(t, -r.ie_Nmm_per_deg * (a - 6.0))


def test_2002_linear_no_dead_band():
    r = ISO_14243_1_2002
    x = np.linspace(-5, 5, 11)
    np.testing.assert_allclose(r.ap_force_N(x), -30.0 * x)
    np.testing.assert_allclose(r.ie_torque_Nmm(x), -600.0 * x)  # 0.6 N·m/deg
    assert r.ap_force_N(1e-6) == pytest.approx(-30e-6)


def test_stiffness_is_the_slope():
    for r in (ISO_14243_1_2009_CR, ISO_14243_1_2002):
        x = np.array([-9.0, -3.1, -1.0, 0.5, 3.3, 8.0])
        h = 1e-6
        np.testing.assert_allclose(r.ap_stiffness_N_per_mm(x),
                                   -(r.ap_force_N(x + h) - r.ap_force_N(x - h)) / (2 * h), rtol=1e-6)
        a = np.array([-12.0, -3.0, 0.2, 6.5, 15.0])
        np.testing.assert_allclose(r.ie_stiffness_Nmm_per_deg(a),
                                   -(r.ie_torque_Nmm(a + h) - r.ie_torque_Nmm(a - h)) / (2 * h), rtol=1e-6)


def test_none_and_lookup():
    assert NONE.ap_force_N(10.0) == 0.0 and NONE.ie_torque_Nmm(-30.0) == 0.0
    assert restraint_by_name("ISO2009-CR") is ISO_14243_1_2009_CR
    assert restraint_by_name("ISO_14243_1_2009_CR") is ISO_14243_1_2009_CR
    assert restraint_by_name("iso2002") is ISO_14243_1_2002
    assert restraint_by_name("none") is NONE
    with pytest.raises(ValueError, match="iso2009-cr"):
        restraint_by_name("iso1999")


def test_scalar_in_scalar_out_and_validation():
    r = ISO_14243_1_2009_CR
    assert isinstance(r.ap_force_N(4.0), float)
    x = np.array([-7.0, -2.5, -1.0, 0.0, 2.0, 2.6, 9.0])
    np.testing.assert_allclose([r.ap_force_N(float(v)) for v in x], r.ap_force_N(x))  # fast path
    np.testing.assert_allclose([r.ie_torque_Nmm(float(v)) for v in 3 * x], r.ie_torque_Nmm(3 * x))
    assert ISO_14243_1_2009_CR.ap_force_N(np.zeros((2, 3))).shape == (2, 3)
    with pytest.raises(ValueError, match="ap_dead_band_mm"):
        Restraint(1.0, 1.0, -1.0, 1.0, 0.0, name="bad", source="test")
    assert "reconstruction" in ISO_14243_1_2009_CR.source
