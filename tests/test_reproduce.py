"""A reduced study end to end (small grid, few samples): report structure, tracking, resume."""

import json

import numpy as np
import pytest

from kneesim.cli.main import main
from kneesim.contact.spec import ContactSpec
from kneesim.dynamics.compare import COMPARED
from kneesim.study.reproduce import StudySettings, reproduce

SMALL = StudySettings(
    contact=ContactSpec(grid=(31, 17)),
    # per-output kernels, as when the bounds below were set: with one kernel per stage (the
    # default since issue 12) this ~130-point study's translation RMSE was 0.44 mm
    build={"n_candidates": 1500, "n_initial": 200, "trends": (1, 2), "correlations": ("gaussian", "matern52"),
           "n_starts": 1, "kernel_sharing": "none",
           # no EF-fallback infill run (its Python-callback EF cycle was a third of this study's
           # time, twice: here and in the resumed build); the real-implant study below keeps it
           "refine": {"fallback_points": 0}},
)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    report = reproduce(out, SMALL, workers=1, progress=False)
    return out, report


def test_report_has_the_documented_structure(study):
    out, report = study
    on_disk = json.loads((out / "report.json").read_text())
    for key in ("rmse", "mae", "cpu_s", "speedup", "sampling", "seed_bounds", "settings", "versions"):
        assert key in on_disk, key
    assert set(on_disk["rmse"]) == set(COMPARED) == set(on_disk["mae"])
    assert set(on_disk["cpu_s"]) == {"ef_simulation", "surrogate_simulation", "surrogate_build"}
    assert on_disk["speedup"] == pytest.approx(on_disk["cpu_s"]["ef_simulation"] / on_disk["cpu_s"]["surrogate_simulation"])
    assert set(on_disk["sampling"]) == {"n_candidates", "n_initial", "n_screened_kept", "n_accepted", "n_failed"}
    assert on_disk["sampling"]["n_candidates"] == 1500 and on_disk["sampling"]["n_initial"] == 200
    check = on_disk["seed_bounds"]["check"]
    assert set(check["rmse"]) == {"translation_mm", "rotation_deg", "force_N", "torque_Nmm"}
    assert isinstance(check["all_met"], bool)
    assert on_disk["settings"]["contact"]["grid"] == [31, 17]
    assert on_disk["versions"]["kneesim"]
    for name in ("report.md", "figure1.png", "ef_simulation/trajectory.csv", "surrogate_simulation/trajectory.csv",
                 "surrogate_model/model.json"):
        assert (out / name).stat().st_size > 0, name
    md = (out / "report.md").read_text()
    assert "| Fy_N |" in md and "study" in md
    # the refined build's "auto" pipeline is the direct one, and the report says so
    assert on_disk["surrogate_pipeline"] == "direct" and "Surrogate load pipeline: direct" in md
    sens = on_disk["ef_sensitivity"]  # every load offset once, the worst named in report.md
    assert sens["fraction"] == 0.1 and list(sens["per_load"]) == ["Fx", "Fy", "Fz", "Tx", "Ty", "Tz"]
    assert sens["worst"]["ratio"] == max(r["worst_ratio"] for r in sens["per_load"].values())
    assert json.loads((out / "ef_sensitivity" / "sensitivity.json").read_text()) == sens
    assert "## How sensitive the EF baseline is" in md and sens["worst"]["figure"] in md
    assert sens["grid"]["grid"] == [44, 24] and len(sens["grid"]["figure_ratios"]) == 24  # 2x the elements
    assert "44x24 elements per compartment" in md and "| EF on a finer grid, same column |" in md
    phys = on_disk["physical_checks"]  # the built-in baseline is physical: every check passes, tabulated
    rows = len((out / "ef_simulation" / "trajectory.csv").read_text().splitlines()) - 1
    assert phys["ok"] and phys["n_rows"] == rows  # every output row of the EF baseline
    assert set(phys["checks"]) == {"peak_pressure_MPa", "layer_squeeze", "edge_contact_share", "min_compartment_share"}
    assert 5.0 < phys["checks"]["peak_pressure_MPa"]["value"] < 60.0
    assert "## Physical checks of the EF baseline" in md and "CHECK" not in md
    assert (out / "ef_sensitivity" / "sensitivity.png").stat().st_size > 0 and "ef_sensitivity/sensitivity.png" in md


def test_the_ef_check_at_the_surrogate_states_is_what_its_files_say(study):
    """report.json's EF check is recomputed from ef_check.csv, whose EF loads are the EF model's
    at the surrogate run's own states; the error estimate brackets most errors (calibrated)."""
    import csv

    from kneesim.contact.spec import build_contact_model
    from kneesim.dynamics.run_folder import read_run

    out, report = study
    check = report["ef_check_at_surrogate_states"]
    assert (out / "error_estimate.png").stat().st_size > 0
    rows = list(csv.DictReader(open(out / "ef_check.csv")))
    sur, _ = read_run(out / "surrogate_simulation", ("ok",))
    assert len(rows) == check["n_states"] == len(sur.time_s)
    ef = np.array([[float(r[f"{n}_ef_{u}"]) for n, u in zip(("Fx", "Fy", "Fz", "Tx", "Ty", "Tz"), ("N",) * 3 + ("Nmm",) * 3)]
                   for r in rows])
    sd = np.array([[float(r[f"{n}_sd_{u}"]) for n, u in zip(("Fx", "Fy", "Fz", "Tx", "Ty", "Tz"), ("N",) * 3 + ("Nmm",) * 3)]
                   for r in rows])
    model = build_contact_model(SMALL.contact)
    for k in (0, len(rows) // 2, len(rows) - 1):
        np.testing.assert_allclose(ef[k], model.loads(sur.pose[k]), rtol=1e-6, atol=1e-6)
    fy = np.array([float(r["Fy_surrogate_N"]) for r in rows])
    assert check["per_load"]["Fy"]["rmse"] == pytest.approx(np.sqrt(np.mean((ef[:, 1] - fy) ** 2)), rel=1e-6)
    assert check["sd_calibration"] == "ef-check"
    assert np.all(sd > 0)
    assert check["within_2sd_all"] > 0.6  # calibrated on the refinement's own check
    ref = report["refinement"]
    assert ref["rounds"] and ref["n_training_after"] == report["n_training"] > report["sampling"]["n_accepted"]
    # every round's run was scored by the seed figures against the baseline; the chosen round's
    # run is the study's surrogate simulation, so its worst figure is the report's
    from kneesim.study.bounds import figure_ratios

    assert all(r["figures"]["of"] == 24 or r["figures"]["worst"] == float("inf") for r in ref["rounds"])
    chosen = ref["rounds"][ref["chosen_round"]]["figures"]
    assert chosen["worst"] == pytest.approx(max(figure_ratios(report).values()), rel=1e-6)


def test_cli_method_seed_is_the_studys_pipeline(monkeypatch, tmp_path):
    import kneesim.study.reproduce as rp

    seen = {}

    def fake(out, settings, **kw):
        seen["build"] = settings.build
        raise ValueError("stop here")

    monkeypatch.setattr(rp, "reproduce", fake)
    assert main(["reproduce", "--out", str(tmp_path / "o"), "--method", "seed"]) == 2
    assert seen["build"] == {"refine": {"rounds": 0}, "max_fit_points": None, "noise_bounds": None,
                             "pipeline": "two-stage"}
    assert main(["reproduce", "--out", str(tmp_path / "o"), "--refine-rounds", "5"]) == 2
    assert seen["build"] == {"refine": {"rounds": 5}}
    assert main(["reproduce", "--out", str(tmp_path / "o"), "--pipeline", "direct"]) == 2
    assert seen["build"] == {"pipeline": "direct"}
    seen.clear()
    assert main(["reproduce", "--out", str(tmp_path / "o"), "--method", "seed", "--refine-rounds", "2"]) == 2
    assert main(["reproduce", "--out", str(tmp_path / "o"), "--method", "seed", "--pipeline", "direct"]) == 2
    assert not seen  # both refused before the study starts


def test_surrogate_tracks_ef_even_in_a_reduced_study(study):
    _, report = study
    rmse, mae = report["rmse"], report["mae"]
    # zr is prescribed: identical in both runs
    assert mae["zr_deg"] < 1e-9
    # ~130 training points instead of ~500: motions within a few tenths of a mm and ~2 deg,
    # Fy within 1 % of its 2600 N peak (the full study's figures are far tighter: README)
    assert max(rmse[c] for c in ("xt_mm", "yt_mm", "zt_mm")) < 0.4
    assert max(rmse[c] for c in ("xr_deg", "yr_deg")) < 2.5
    assert rmse["Fy_N"] < 26.0
    assert report["cpu_s"]["surrogate_simulation"] > 0 and report["cpu_s"]["ef_simulation"] > 0


def test_second_run_reuses_every_stage_and_says_so(study, capsys):
    out, first = study
    again = reproduce(out, SMALL, workers=1, progress=True)
    printed = capsys.readouterr().out
    assert again["reused_stages"] == ["ef_simulation", "ef_sensitivity", "surrogate_build", "surrogate_simulation"]
    assert printed.count("reusing") == 4
    # reused stages are read back from their CSV files (12 significant digits)
    assert again["rmse"] == pytest.approx(first["rmse"], rel=1e-9, abs=1e-9)


def test_an_interrupted_build_resumes_from_its_store(study, tmp_path):
    """A build cut off in a first run (its stage not marked done) resumes from the store in the
    second: the baseline it sees is the same (read back from the CSV in both runs)."""
    import shutil

    out, first = study
    copy = tmp_path / "study"
    shutil.copytree(out, copy)
    (copy / "surrogate_model" / "stage.json").unlink()
    shutil.rmtree(copy / "surrogate_simulation")
    again = reproduce(copy, SMALL, workers=1, progress=False)
    assert again["reused_stages"] == ["ef_simulation", "ef_sensitivity"]
    build = json.loads((copy / "surrogate_model" / "build_report.json").read_text())
    assert build["n_resumed_from_store"] == build["n_static_analyses"] > 0
    assert again["rmse"] == first["rmse"]


def test_changed_settings_rerun_the_stages_that_depend_on_them():
    changed = StudySettings(contact=SMALL.contact, build={**SMALL.build, "margin": 0.2})
    assert changed.stage_key("ef_simulation") == SMALL.stage_key("ef_simulation")
    assert changed.stage_key("surrogate_build") != SMALL.stage_key("surrogate_build")
    assert changed.stage_key("surrogate_simulation") != SMALL.stage_key("surrogate_simulation")


def test_cli_reports_a_missing_profile_file(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path / "o"), "--profile", str(tmp_path / "nope.csv")]) == 2
    assert "nope.csv" in capsys.readouterr().err


class _Unstable:
    """The closed-form two-sphere contact with a negative AP stiffness: the machine runs away
    within a few hundredths of a second (a contact model that cannot finish a cycle)."""

    def __init__(self):
        from kneesim.contact.analytic import TwoSphereFoundation

        self.model = TwoSphereFoundation()

    def loads(self, pose):
        out = self.model.loads(pose)
        out[0] += 500.0 * pose[0]  # N per mm of xt, destabilising
        return out


def test_a_simulation_stage_that_stops_early_is_kept_for_the_surrogate_and_refused_for_ef(tmp_path):
    from kneesim.study.reproduce import _simulation_run_kwargs, _simulation_stage

    run = _simulation_run_kwargs(StudySettings())
    with pytest.raises(RuntimeError, match="did not finish: simulation diverged"):
        _simulation_stage("ef", tmp_path / "ef", "k", _Unstable(), run, False, {}, [])
    result, summary = _simulation_stage("surrogate", tmp_path / "s", "k", _Unstable(), run, False, {}, [],
                                        must_finish=False)
    assert result.status == "diverged" and summary["status"] == "diverged"
    assert 0.0 < result.time_s[-1] < 0.5
    stage = json.loads((tmp_path / "s" / "stage.json").read_text())
    assert stage["status"] == "done" and stage["simulation_status"] == "diverged"
    reused = []
    again, _ = _simulation_stage("surrogate", tmp_path / "s", "k", _Unstable(), run, False, {}, reused,
                                 must_finish=False)
    assert reused == ["s"] and again.time_s[-1] == pytest.approx(result.time_s[-1], rel=1e-9)


def test_an_incomplete_surrogate_run_meets_no_seed_figure_and_the_report_says_why(study):
    from kneesim.study.bounds import check_against_seed
    from kneesim.study.report import render_markdown

    _, report = study
    errors = {"rmse": {c: 0.0 for c in COMPARED}, "mae": {c: 0.0 for c in COMPARED}}
    check = check_against_seed(errors, None, complete=False)
    assert check["complete"] is False and check["all_met"] is False
    assert check["speedup"] == {"seed_value": 51.0, "this_run": None, "meets": False}
    assert not any(row["meets"] for m in ("rmse", "mae") for row in check[m].values())
    assert check_against_seed(errors, 60.0)["all_met"] is True
    incomplete = {**report, "speedup": None, "compared_t_span_s": [0.0, 0.42],
                  "surrogate_simulation": {"status": "diverged", "message": "ran away", "complete": False},
                  "seed_bounds": check}
    md = render_markdown(incomplete)
    assert "did not complete" in md and "t = 0 to 0.42 s" in md and "not measured" in md
    assert "did not complete" not in render_markdown({**report, "seed_bounds": report["seed_bounds"]["check"]})
    assert report["surrogate_simulation"]["complete"] is True


def test_reduced_study_on_the_real_implant_completes_the_cycle(dm_dir, tmp_path):
    """The shared real implant (Grand Challenge DM, in its right axes) end to end, reduced: the
    study runs through, its surrogate finishes the cycle and tracks the EF motions (the full
    study's figures: docs/surrogate.md, "The real implant")."""
    from conftest import DM_AXES
    from kneesim.contact.spec import ImplantSpec

    implant = ImplantSpec(kind="files", femoral=str(dm_dir / "femoral_component_contact.stl"),
                          insert=str(dm_dir / "tibial_insert_contact.stl"), units="m", seat=True,
                          axes=DM_AXES)
    # one refinement round (with none this small surrogate runs away at 53 % of the cycle; the
    # default's six cost ~3 minutes here; the full study: docs)
    settings = StudySettings(contact=ContactSpec(implant=implant, grid=(31, 17)),
                             build={**SMALL.build, "refine": {"rounds": 1, "fallback_points": 100}},
                             sensitivity_fraction=None)
    report = reproduce(tmp_path, settings, workers=1, progress=False)
    assert report["surrogate_simulation"] == {"status": "ok", "message": "", "complete": True}
    assert report["compared_t_span_s"] == [0.0, 1.0]
    assert report["implant"].startswith("femoral_component_contact.stl")
    assert report["speedup"] > 1.0
    for name in ("report.md", "figure1.png"):
        assert (tmp_path / name).stat().st_size > 0
    # measured at this size: RMSE Fy 10.4 N, xt 0.04 mm, zt 0.06 mm, yr 0.27 deg (the backwards
    # pair gave Fy 62 N, xt 1.0 mm); 2-3x margin
    assert report["rmse"]["Fy_N"] < 30.0
    assert max(report["rmse"][c] for c in ("xt_mm", "yt_mm", "zt_mm")) < 0.5
    assert max(report["rmse"][c] for c in ("xr_deg", "yr_deg")) < 0.6


def test_the_fallback_run_reuses_the_study_and_counts_what_went_to_ef(study, tmp_path):
    """--fallback adds one stage (the others are reused) whose report block counts the queries
    that went to EF; the fast estimate in the EF check is calibrated by the refinement."""
    import shutil

    from kneesim.dynamics.run_folder import read_run

    out, first = study
    copy = tmp_path / "study"
    shutil.copytree(out, copy)
    settings = StudySettings(contact=SMALL.contact, build=SMALL.build, fallback_tolerance=0.5)
    assert settings.stage_key("surrogate_simulation") == SMALL.stage_key("surrogate_simulation")
    report = reproduce(copy, settings, workers=1, progress=False)
    assert report["reused_stages"] == ["ef_simulation", "ef_sensitivity", "surrogate_build", "surrogate_simulation"]
    fb = report["fallback"]
    st = fb["statistics"]
    assert st["queries"] > 0 and st["fallbacks"] == st["fallbacks_above_tolerance"] + st["fallbacks_outside_box"]
    assert fb["fallback_fraction"] == pytest.approx(st["fallbacks"] / st["queries"])
    assert fb["tolerance_N_Nmm"]["Fy"] == 3.75 and fb["tolerance_N_Nmm"]["Tx"] == 62.5 and fb["blend"] == 0.5
    assert st["blended"] >= 0
    run, summary = read_run(copy / "fallback_simulation", ("ok", "diverged"))
    assert summary["settings"]["contact_model_statistics"] == st
    assert summary["settings"]["contact_path"] == "python-callback"
    assert fb["figures_total"] == 24 and 0 <= fb["figures_met"] <= 24
    fast = report["ef_check_at_surrogate_states"]["fast_estimate"]
    assert fast["calibrated"] and fast["neighbours"] == 32
    assert 0 <= fast["states_above_tolerance"] <= report["ef_check_at_surrogate_states"]["n_states"]
    md = (copy / "report.md").read_text()
    assert "with the EF fallback" in md and f"{st['fallbacks']} of {st['queries']} queries" in md
    # without the option there is no fallback block
    assert first["fallback"] is None


def test_cli_refuses_a_non_positive_fallback_factor(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path / "x"), "--fallback", "0"]) == 2
    assert "--fallback" in capsys.readouterr().err
    assert main(["reproduce", "--out", str(tmp_path / "x"), "--fallback", "1", "--fallback-blend", "1.5"]) == 2
    assert "--fallback-blend 1.5" in capsys.readouterr().err
    assert main(["reproduce", "--out", str(tmp_path / "x"), "--fallback-blend", "0.8"]) == 2
    assert "only used with --fallback" in capsys.readouterr().err
    with pytest.raises(ValueError, match="blend"):
        StudySettings(fallback_blend=0.0)
    # the blend is part of the fallback stage's key: a stage run with another blend is not reused
    assert (StudySettings(fallback_tolerance=1.0).stage_key("fallback_simulation")
            != StudySettings(fallback_tolerance=1.0, fallback_blend=1.0).stage_key("fallback_simulation"))


def test_cli_simulate_with_the_ef_fallback_counts_it(study, tmp_path, capsys):
    out, _ = study
    code = main(["simulate", "--contact", "surrogate", "--surrogate", str(out / "surrogate_model"), "--fallback", "0.5",
                 "--out", str(tmp_path / "run"), "--quiet"])
    printed = capsys.readouterr().out
    assert code == 0
    stats = json.loads((tmp_path / "run" / "summary.json").read_text())["settings"]["contact_model_statistics"]
    assert stats["queries"] > 0 and f"EF fallback: {stats['fallbacks']} of {stats['queries']} queries" in printed
    assert main(["simulate", "--fallback", "1", "--out", str(tmp_path / "ef")]) == 2  # EF has nothing to fall back from
    assert "only used with --contact surrogate" in capsys.readouterr().err
