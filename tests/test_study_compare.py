"""Comparison metrics and the seed-bounds check of the study."""

import numpy as np
import pytest

from kneesim.dynamics.result import SimulationResult
from kneesim.study.bounds import SEED_BOUNDS, check_against_seed, kind_of
from kneesim.dynamics.compare import COMPARED, compare


def _result(t, pose, loads):
    return SimulationResult(time_s=t, pose=pose, loads=loads, applied=np.zeros((t.size, 3)))


def test_rmse_and_max_error_of_a_known_offset():
    t = np.linspace(0.0, 1.0, 201)
    rng = np.random.default_rng(1)
    pose, loads = rng.normal(size=(201, 6)), rng.normal(size=(201, 6)) * 100
    bump = np.sin(2 * np.pi * t)  # RMSE 1/sqrt(2), max 1
    other = _result(t, pose + 0.1 * bump[:, None], loads + 5.0 * bump[:, None])
    err = compare(_result(t, pose, loads), other)
    assert err["n_samples"] == 201
    for col in COMPARED[:6]:
        assert err["rmse"][col] == pytest.approx(0.1 / np.sqrt(2), rel=1e-2)
        assert err["mae"][col] == pytest.approx(0.1, rel=1e-3)
    for col in COMPARED[6:]:
        assert err["rmse"][col] == pytest.approx(5.0 / np.sqrt(2), rel=1e-2)
        assert err["mae"][col] == pytest.approx(5.0, rel=1e-3)


def test_compare_interpolates_onto_the_reference_grid():
    t = np.linspace(0.0, 1.0, 101)
    pose = np.outer(t, np.ones(6))  # linear in time: interpolation is exact
    t2 = np.linspace(0.0, 1.0, 37)
    err = compare(_result(t, pose, pose), _result(t2, np.outer(t2, np.ones(6)), np.outer(t2, np.ones(6))))
    assert max(err["mae"].values()) < 1e-12


def test_identical_runs_meet_every_seed_bound_only_with_enough_speedup():
    t = np.linspace(0, 1, 11)
    r = _result(t, np.zeros((11, 6)), np.zeros((11, 6)))
    err = compare(r, r)
    assert check_against_seed(err, speedup=60.0)["all_met"]
    slow = check_against_seed(err, speedup=10.0)
    assert not slow["all_met"] and not slow["speedup"]["meets"]


def test_a_large_torque_error_fails_the_torque_bound_and_names_the_column():
    t = np.linspace(0, 1, 11)
    ref = _result(t, np.zeros((11, 6)), np.zeros((11, 6)))
    loads = np.zeros((11, 6))
    loads[5, 4] = SEED_BOUNDS["mae"]["torque_Nmm"] * 2  # Ty spike
    check = check_against_seed(compare(ref, _result(t, np.zeros((11, 6)), loads)), speedup=100)
    assert not check["mae"]["torque_Nmm"]["meets"]
    assert check["mae"]["torque_Nmm"]["worst_column"] == "Ty_Nmm"
    assert check["mae"]["force_N"]["meets"]


def test_column_kinds_follow_the_unit_suffix():
    assert [kind_of(c) for c in ("xt_mm", "zr_deg", "Fy_N", "Tz_Nmm")] == [
        "translation_mm", "rotation_deg", "force_N", "torque_Nmm"]
    with pytest.raises(ValueError):
        kind_of("time_s")
