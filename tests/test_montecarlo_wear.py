"""``kneesim montecarlo --wear``: the per-sample wear rate is the Archard wear of the sample's own
poses (relative to the insert) on the EF model, in samples.csv, the sensitivity analysis, the EF
check and summary.json; the study's fingerprint includes it. The dynamics run on the closed-form
two-sphere model (a few ms a cycle); the wear's EF model is the built-in implant on a coarse grid."""

import csv

import numpy as np
import pytest

from kneesim.cli.main import main
from kneesim.contact.analytic import TwoSphereFoundation
from kneesim.contact.spec import ContactSpec, build_contact_model
from kneesim.dynamics.mounting import InsertMounting, insert_frame
from kneesim.dynamics.output import read_trajectory_csv
from kneesim.geometry.pose import POSE_COLUMNS
from kneesim.study.archard import cycle_wear
from kneesim.study.montecarlo import WEAR_OUTPUT, MonteCarloError, MonteCarloSettings, run_montecarlo
from kneesim.study.variables import Variation

MODEL = TwoSphereFoundation()
EF = ContactSpec(grid=(21, 12))
FAST = {"samples_per_cycle": 101}
VARY = (Variation("axial_force", 0.9, 1.1), Variation("ml_offset_mm", 0.0, 2.0))  # ml: the insert is mounted


def _settings(**kw):
    return MonteCarloSettings(**{"variations": VARY, "n": 8, "seed": 0, "contact": EF, "simulation": FAST,
                                 "wear": True, "wear_samples": 51, **kw})


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _direct_rate(poses_carriage, ml_offset_mm, k=1e-7):
    """cycle_wear on every second of the 101 poses (51), relative to the insert."""
    poses, _ = insert_frame(poses_carriage, np.zeros_like(poses_carriage), InsertMounting(ml_offset_mm=ml_offset_mm))
    ef = build_contact_model(EF)
    return cycle_wear(ef, poses[::2], k).volume_mm3(ef.grid.areas) * 1e6


@pytest.fixture(scope="module")
def wear_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("mcwear")
    s = _settings(ef_check=1)
    return out, s, run_montecarlo(out, s, model=MODEL, workers=1, progress=False, figures=False)


def test_each_sample_rate_is_the_archard_wear_of_its_own_insert_frame_poses(wear_study):
    out, s, summary = wear_study
    rows = _rows(out / "samples.csv")
    assert summary["n_ok"] == 8 and all(float(r[WEAR_OUTPUT]) > 0 for r in rows)
    with np.load(out / "trajectories.npz") as z:
        pose = np.stack([z[c] for c in POSE_COLUMNS], axis=-1)
        X = z["inputs"]
    for i in (0, 5, int(np.argmax(X[:, 1]))):
        direct = _direct_rate(pose[i], X[i, 1])
        assert float(rows[i][WEAR_OUTPUT]) == pytest.approx(direct, rel=1e-10)
    # the carriage-frame poses (what samples.csv's motion columns are) would give another rate
    ef = build_contact_model(EF)
    carriage = cycle_wear(ef, pose[i][::2], 1e-7).volume_mm3(ef.grid.areas) * 1e6
    assert X[i, 1] > 1.0 and abs(carriage - direct) > 1e-3 * direct
    # the nominal EF run (centre of the variation: the insert 1 mm lateral) the same way
    nominal = read_trajectory_csv(out / "ef_baselines" / "b00" / "trajectory.csv")
    w = summary["wear"]
    assert w["nominal_ef"][WEAR_OUTPUT] == pytest.approx(_direct_rate(nominal.pose, 1.0), rel=1e-10)
    assert w["wear_samples"] == 51 and w["wear_coefficient_mm3_per_Nm"] == 1e-7 and "Fregly" in w["wear_coefficient_source"]
    rates = [float(r[WEAR_OUTPUT]) for r in rows]
    assert w["min"] == pytest.approx(min(rates), rel=1e-11) and w["n"] == 8


def test_wear_rate_is_an_output_of_the_sensitivity_analysis_and_the_ef_check(wear_study):
    out, s, summary = wear_study
    assert WEAR_OUTPUT in summary["outputs"] and WEAR_OUTPUT in summary["sensitivity"]["outputs"]
    entry = summary["sensitivity"]["outputs"][WEAR_OUTPUT]
    assert "note" not in entry and entry["ST"]["axial_force"] is not None
    (check,) = summary["ef_check"]
    rows = _rows(out / "samples.csv")
    wear = check[WEAR_OUTPUT]
    assert wear["model"] == pytest.approx(float(rows[check["index"]][WEAR_OUTPUT]), rel=1e-11)
    ef = read_trajectory_csv(out / "ef_check" / f"sample_{check['index']:06d}" / "trajectory.csv")
    with np.load(out / "trajectories.npz") as z:
        ml = z["inputs"][check["index"], 1]
    assert wear["ef"] == pytest.approx(_direct_rate(ef.pose, ml), rel=1e-10)


def test_a_changed_wear_setting_is_simulated_anew_and_the_rate_is_linear_in_k(wear_study, tmp_path, capsys):
    """Same folder: without wear the chunks are replaced (no wear column); with another k again
    (pressures and sliding do not depend on k: the rates scale exactly); the same settings reuse all."""
    import shutil

    out, s, first = wear_study
    folder = tmp_path / "s"
    shutil.copytree(out, folder)  # its EF runs are reused, the chunks judged by their fingerprint
    same = run_montecarlo(folder, s, model=MODEL, workers=1, progress=False, figures=False)
    assert same["n_resumed"] == 8 and same["wear"]["median"] == first["wear"]["median"]
    off = run_montecarlo(folder, _settings(wear=False), model=MODEL, workers=1, progress=False, figures=False)
    assert "holds samples of a different study" in capsys.readouterr().out
    assert off["n_resumed"] == 0 and off["wear"] is None and WEAR_OUTPUT not in off["outputs"]
    assert WEAR_OUTPUT not in _rows(folder / "samples.csv")[0]
    doubled = run_montecarlo(folder, _settings(wear_coefficient_mm3_per_Nm=2e-7), model=MODEL, workers=1,
                             progress=False, figures=False)
    assert doubled["n_resumed"] == 0
    np.testing.assert_allclose([float(r[WEAR_OUTPUT]) for r in _rows(folder / "samples.csv")],
                               [2.0 * float(r[WEAR_OUTPUT]) for r in _rows(out / "samples.csv")], rtol=1e-10)
    again = run_montecarlo(folder, _settings(wear_coefficient_mm3_per_Nm=2e-7), model=MODEL, workers=1,
                           progress=False, figures=False)
    assert again["n_resumed"] == 8 and again["wear"]["median"] == doubled["wear"]["median"]


def test_wear_needs_an_ef_model_and_sane_settings(tmp_path):
    s = MonteCarloSettings(variations=VARY, n=8, contact=MODEL, simulation=FAST, wear=True)
    with pytest.raises(MonteCarloError, match="--wear needs an EF contact model"):
        run_montecarlo(tmp_path, s, model=MODEL, workers=1, progress=False, figures=False)
    assert not (tmp_path / "chunks").exists()
    with pytest.raises(MonteCarloError, match="wear_samples"):
        _settings(wear_samples=1)
    with pytest.raises(MonteCarloError, match="wear coefficient"):
        _settings(wear_coefficient_mm3_per_Nm=-1.0)


def test_cli_names_the_wear_options_with_units_and_refuses_them_without_wear(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["montecarlo", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for words in ("--wear", "wear_rate_mm3_per_Mc [mm^3 per million cycles]", "--wear-coefficient K",
                  "[mm^3/(N m)]", "--wear-samples N"):
        assert words in text, words
    for argv, message in ((["--wear-samples", "50"], "need --wear"), (["--wear", "--wear-samples", "1"], ">= 2"),
                          (["--wear", "--wear-coefficient", "-1"], ">= 0")):
        assert main(["montecarlo", "--out", str(tmp_path / "o"), "--vary", "axial_force=0.9:1.1", *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith("kneesim: error:") and message in err
