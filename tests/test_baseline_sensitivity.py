"""The EF baseline's sensitivity check: a constant load offset, rerun, compared by the seed figures."""
import json

import numpy as np
import pytest

from kneesim.contact.analytic import TwoSphereFoundation
from kneesim.dynamics.simulate import simulate
from kneesim.study.baseline_sensitivity import OffsetContact, baseline_sensitivity, offsets
from kneesim.surrogate.targets import LOAD_NAMES, SEED_RMSE_BOUND

MODEL = TwoSphereFoundation()


def test_offset_contact_adds_the_offset_and_keeps_the_guess():
    pose = np.array([0.5, -10.2, 0.3, 0.4, 1.0, 20.0])
    offset = np.array([0.3, -1.0, 0.2, 11.0, -5.0, 2.0])
    np.testing.assert_array_equal(OffsetContact(MODEL, offset).loads(pose), MODEL.loads(pose) + offset)
    assert OffsetContact(MODEL, offset).static_guess() is MODEL.static_guess()
    for name, v in offsets(0.1).items():  # one load at a time, a tenth of its RMSE bound
        k = LOAD_NAMES.index(name)
        assert v[k] == pytest.approx(0.1 * SEED_RMSE_BOUND[name]) and np.count_nonzero(v) == 1


@pytest.fixture(scope="module")
def runs():
    base = simulate(MODEL, progress=False)
    return {f: baseline_sensitivity(MODEL, base, {}, f, loads=("Fx", "Ty")) for f in (0.05, 0.1)}


def test_the_worst_is_the_largest_share_of_any_bound(runs):
    sens = runs[0.1]
    assert list(sens["per_load"]) == ["Fx", "Ty"] and sens["fraction"] == 0.1
    assert all(row["status"] == "ok" for row in sens["per_load"].values())
    assert sens["worst"]["ratio"] == max(row["worst_ratio"] for row in sens["per_load"].values()) > 0
    row = sens["per_load"][sens["worst"]["load"]]
    assert len(row["figure_ratios"]) == 24 and row["figure_ratios"][sens["worst"]["figure"]] == sens["worst"]["ratio"]
    assert row["offset"] == pytest.approx(0.1 * SEED_RMSE_BOUND[sens["worst"]["load"]])
    json.dumps(sens)  # plain JSON, as report.json stores it


def test_small_offsets_act_linearly(runs):
    """Half the offset, half the response (this contact and machine are smooth): the check
    measures the dynamics' gain on a load error. Figures under 5 % of their bound are left out
    (the integrator's own noise is ~0.5 % there)."""
    compared = 0
    for name in ("Fx", "Ty"):
        half, full = (runs[f]["per_load"][name]["figure_ratios"] for f in (0.05, 0.1))
        big = [k for k in full if full[k] > 0.05]
        np.testing.assert_allclose([half[k] / full[k] for k in big], 0.5, atol=0.1)
        compared += len(big)
    assert compared >= 8


def test_the_grid_check_of_the_same_model_is_exactly_the_baseline():
    base = simulate(MODEL, progress=False)
    sens = baseline_sensitivity(MODEL, base, {}, 0.1, loads=("Fx",), refined_model=MODEL, refined_grid=(9, 5))
    grid = sens["grid"]
    assert grid["grid"] == [9, 5] and grid["status"] == "ok"
    assert grid["figures_met"] == 24 and grid["worst_ratio"] == 0.0
    assert "grid" not in baseline_sensitivity(MODEL, base, {}, 0.1, loads=("Fx",))


def test_the_picture_has_a_row_per_rerun(runs, tmp_path):
    import matplotlib.image

    from kneesim.study.baseline_sensitivity import plot_sensitivity

    path = plot_sensitivity(runs[0.1], tmp_path / "s.png")
    height, width = matplotlib.image.imread(path).shape[:2]
    assert width > height > 100  # two rows (Fx, Ty), 24 figure columns


def test_refined_grid_doubles_the_elements_keeping_the_aspect():
    from kneesim.study.reproduce import refined_grid

    assert refined_grid((63, 35), 2.0) == (89, 49)
    assert refined_grid((31, 17), 2.0) == (44, 24)
    assert refined_grid((63, 35), 1.0) == (63, 35)


def test_bad_fractions_and_loads_are_refused():
    from kneesim.study.reproduce import StudySettings

    with pytest.raises(ValueError, match="sensitivity_fraction"):
        StudySettings(sensitivity_fraction=1.5)
    with pytest.raises(ValueError, match="sensitivity_grid_factor"):
        StudySettings(sensitivity_grid_factor=0.5)
    with pytest.raises(ValueError, match="fraction must be in"):
        baseline_sensitivity(MODEL, None, {}, 0.0)
    with pytest.raises(ValueError, match="loads must be some of"):
        baseline_sensitivity(MODEL, None, {}, 0.1, loads=("Fw",))
