"""Monte Carlo studies on the closed-form two-sphere contact model (compiled: a few ms a cycle):
determinism, resume after SIGKILL, failed samples, sensitivity indices with a known answer, the
EF-check wiring, the outputs' structure, and the command line's errors."""

import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from kneesim.cli.main import main
from kneesim.contact.analytic import TwoSphereFoundation
from kneesim.study.cycle_summary import TABLE_COLUMNS
from kneesim.study.bounds import SEED_BOUNDS
from kneesim.dynamics.compare import COMPARED, compare
from kneesim.study.cycle_summary import OUTPUT_NAMES
from kneesim.study.montecarlo import MonteCarloSettings, run_montecarlo
from kneesim.study.variables import Variation

MODEL = TwoSphereFoundation()
FAST = {"samples_per_cycle": 101}
LOADS = (Variation("axial_force", 0.8, 1.2), Variation("ie_torque", 0.5, 1.5))


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def sobol_study(tmp_path_factory):
    """128 simulations (Saltelli design, 32 base points, D = 2), 2 EF checks against a stiffer
    layer: the reference model differs, so the check's errors are not zero."""
    out = tmp_path_factory.mktemp("mc")
    s = MonteCarloSettings(variations=LOADS, n=128, seed=1, contact=TwoSphereFoundation(modulus_mpa=600.0),
                           simulation=FAST, ef_check=2)
    return out, s, run_montecarlo(out, s, model=MODEL, workers=1, chunk_size=16, progress=False)


def test_outputs_have_the_documented_structure(sobol_study):
    out, s, summary = sobol_study
    for name in ("samples.csv", "trajectories.npz", "summary.json", "envelopes.png", "sensitivity.png"):
        assert (out / name).stat().st_size > 0, name
    on_disk = json.loads((out / "summary.json").read_text())
    for key in ("n", "n_ok", "n_failed", "wall_s", "simulations_per_s", "cpu_s_per_simulation", "ef_check",
                "sensitivity", "settings", "versions", "files_sha256"):
        assert key in on_disk, key
    assert on_disk["n"] == 128 and on_disk["n_ok"] + on_disk["n_failed"] == 128
    assert on_disk["versions"]["SALib"] and on_disk["settings"]["variations"][0]["name"] == "axial_force"
    rows = _rows(out / "samples.csv")
    assert len(rows) == 128 and set(OUTPUT_NAMES) <= set(rows[0]) and {"axial_force", "ie_torque", "status"} <= set(rows[0])
    with np.load(out / "trajectories.npz", allow_pickle=False) as z:
        assert str(z["format"]) == "kneesim.montecarlo"
        assert z["Fy_N"].shape == (128, 101) and z["time_s"].shape == (101,)
        assert set(TABLE_COLUMNS) <= set(z.files)
        np.testing.assert_allclose(z["inputs"][:, 0], [float(r["axial_force"]) for r in rows], rtol=1e-11)
        assert float(rows[5]["peak_Fy_N"]) == pytest.approx(np.nanmax(z["Fy_N"][5]), rel=1e-11)
    for name, sha in on_disk["files_sha256"].items():
        import hashlib

        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == sha


def test_sensitivity_of_an_output_linear_in_one_scale_factor(sobol_study):
    """Peak Fy balances the peak axial load: linear in the axial scale factor and independent of
    the IE torque scale, so its Sobol' indices are S1 = ST = 1 (axial) and 0 (IE)."""
    out, _, summary = sobol_study
    rows = [r for r in _rows(out / "samples.csv") if r["status"] == "ok"]
    x = np.array([float(r["axial_force"]) for r in rows])
    y = np.array([float(r["peak_Fy_N"]) for r in rows])
    fit = np.polyfit(x, y, 1)
    assert 1.0 - np.var(y - np.polyval(fit, x)) / np.var(y) > 0.9999  # linear in the axial scale
    assert fit[0] == pytest.approx(2600.0, rel=0.03)  # N per unit scale: the profile's peak
    S = summary["sensitivity"]["outputs"]["peak_Fy_N"]
    assert S["S1"]["axial_force"] == pytest.approx(1.0, abs=0.05)
    assert S["ST"]["axial_force"] == pytest.approx(1.0, abs=0.05)
    assert abs(S["S1"]["ie_torque"]) < 0.01 and abs(S["ST"]["ie_torque"]) < 0.01
    assert "Sobol" in summary["sensitivity"]["method"]
    # and an output the IE torque drives: the tibial rotation
    S = summary["sensitivity"]["outputs"]["ie_range_deg"]
    assert S["ST"]["ie_torque"] > 0.5 > S["ST"]["axial_force"]
    # the prescribed flexion does not vary: no indices, said so
    assert summary["sensitivity"]["outputs"]["range_zr_deg"]["note"] == "constant"


def test_ef_check_compares_each_chosen_sample_with_its_reference_run(sobol_study):
    """Each EF-check entry is the comparison of the sample's run with the reference model's run of
    the same inputs, recomputed here independently."""
    from kneesim.dynamics.profile import builtin_profile
    from kneesim.dynamics.restraints import ISO_14243_1_2009_CR
    from kneesim.dynamics.simulate import simulate
    from kneesim.study.variables import sample_setup

    out, s, summary = sobol_study
    entries = summary["ef_check"]
    assert [e["index"] for e in entries] == [0, 127]  # spread over the successful samples
    with np.load(out / "trajectories.npz") as z:
        X = z["inputs"]  # exact (the CSV's 12 digits would move the adaptive steps)
    for e in entries:
        values = {v.name: float(X[e["index"], j]) for j, v in enumerate(LOADS)}
        profile, restraint, _ = sample_setup(builtin_profile(), ISO_14243_1_2009_CR, values)
        runs = [simulate(m, profile=profile, restraint=restraint, progress=False, **FAST)
                for m in (s.contact, MODEL)]
        expected = compare(*runs)["rmse"]
        assert set(e["rmse"]) == set(COMPARED)
        for col in COMPARED:
            assert e["rmse"][col] == pytest.approx(expected[col], rel=1e-6, abs=1e-9), col
        assert e["rmse"]["yt_mm"] > 1e-3  # the stiffer layer sinks less: a real difference
    bounds = summary["ef_check_bounds"]
    assert set(bounds) == set(SEED_BOUNDS["rmse"]) | {"all_met"}
    worst = max(e["rmse"]["Fy_N"] for e in entries)
    assert bounds["force_N"]["worst"] >= worst and bounds["force_N"]["seed_bound"] == 3.0


def test_same_seed_same_study_in_other_chunks_and_a_resumed_run_reuses_everything(sobol_study, tmp_path, capsys):
    out, s, first = sobol_study
    again = run_montecarlo(tmp_path / "b", s, model=MODEL, workers=1, chunk_size=50, progress=False, figures=False)
    with np.load(out / "trajectories.npz") as a, np.load(tmp_path / "b" / "trajectories.npz") as b:
        for key in ("inputs", "xt_mm", "Fy_N", "Tz_Nmm"):
            assert np.array_equal(a[key], b[key], equal_nan=True), key
    assert first["sensitivity"] == again["sensitivity"]
    other = run_montecarlo(tmp_path / "c", MonteCarloSettings(variations=LOADS, n=128, seed=2, simulation=FAST,
                                                              contact=MODEL), model=MODEL, workers=1, progress=False,
                          figures=False)
    assert other["sensitivity"] != first["sensitivity"]
    rerun = run_montecarlo(out, s, model=MODEL, workers=1, chunk_size=16, progress=True, figures=False)
    printed = capsys.readouterr().out
    assert rerun["n_resumed"] == 128 and rerun["n_simulated_this_run"] == 0
    assert "reusing 2 finished EF simulation(s)" in printed and "128 of 128 samples already simulated" in printed


_SLOW_MODULE = textwrap.dedent('''
    """A Python (not compiled) two-sphere model: ~0.1-0.2 s a cycle, slow enough to be killed."""
    from kneesim.contact.analytic import TwoSphereFoundation
    from kneesim.study.montecarlo import MonteCarloSettings, run_montecarlo
    from kneesim.study.variables import Variation


    class PythonTwoSphere:
        def __init__(self):
            self.m = TwoSphereFoundation()

        def loads(self, pose):
            return self.m.loads(pose)


    def run(out):
        s = MonteCarloSettings(variations=(Variation("ap_force", 0.5, 1.5),), n=24, sampling="lhs", seed=5,
                               contact=TwoSphereFoundation(), simulation={"samples_per_cycle": 101})
        return run_montecarlo(out, s, model=PythonTwoSphere(), workers=1, chunk_size=2, progress=False,
                              figures=False)
''')


def test_resume_after_sigkill_gives_the_uninterrupted_study(tmp_path, monkeypatch):
    (tmp_path / "slow_mc.py").write_text(_SLOW_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    import slow_mc

    full, resumed = tmp_path / "full", tmp_path / "resumed"
    reference = slow_mc.run(full)
    cmd = [sys.executable, "-c", f"import sys; sys.path.insert(0, {str(tmp_path)!r}); "
           f"import slow_mc; slow_mc.run({str(resumed)!r})"]
    proc = subprocess.Popen(cmd)
    chunks = resumed / "chunks"
    deadline = time.time() + 120
    while (len(list(chunks.glob("chunk_*.npz"))) if chunks.is_dir() else 0) < 3 and proc.poll() is None \
            and time.time() < deadline:
        time.sleep(0.01)
    assert proc.poll() is None, "the study finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    n_killed = len(list(chunks.glob("chunk_*.npz")))
    assert 3 <= n_killed < 12 and not (resumed / "summary.json").exists()
    summary = slow_mc.run(resumed)
    assert summary["n_resumed"] == 2 * n_killed and summary["n_simulated_this_run"] == 24 - 2 * n_killed
    with np.load(full / "trajectories.npz") as a, np.load(resumed / "trajectories.npz") as b:
        for key in TABLE_COLUMNS:
            assert np.array_equal(a[key], b[key], equal_nan=True), key
    assert summary["sensitivity"] == reference["sensitivity"]
    ref_rows, rows = _rows(full / "samples.csv"), _rows(resumed / "samples.csv")
    assert [{k: v for k, v in r.items() if k != "cpu_s"} for r in rows] == \
           [{k: v for k, v in r.items() if k != "cpu_s"} for r in ref_rows]


def test_a_diverged_sample_is_recorded_with_its_reason_and_the_study_goes_on(tmp_path):
    """Without restraint springs, a large AP force pushes the tibia off the insert: those samples
    diverge (recorded with the simulator's message); the others finish."""
    s = MonteCarloSettings(variations=(Variation("ap_force", 0.0, 30.0),), n=12, sampling="random", seed=0,
                           contact=MODEL, restraint="none", simulation=FAST)
    summary = run_montecarlo(tmp_path, s, model=MODEL, workers=1, progress=False, figures=False)
    rows = _rows(tmp_path / "samples.csv")
    bad = [r for r in rows if r["status"] != "ok"]
    good = [r for r in rows if r["status"] == "ok"]
    assert bad and good and summary["n_failed"] == len(bad) and summary["n_ok"] == len(good)
    for r in bad:
        assert r["status"] == "diverged" and "ran away" in r["reason"] and r["peak_Fy_N"] == ""
    assert max(float(r["ap_force"]) for r in good) < min(float(r["ap_force"]) for r in bad)
    assert summary["failed_by_status"] == {"diverged": len(bad)}
    assert all(f["reason"] for f in summary["failures"])
    with np.load(tmp_path / "trajectories.npz") as z:
        i = int(bad[0]["index"])
        assert np.isnan(z["xt_mm"][i, -1]) and np.isfinite(z["xt_mm"][i, 0])  # kept up to the divergence
    # fewer than 300 given-data samples: first-order indices only, said so
    assert "RBD-FAST" in summary["sensitivity"]["method"]


@pytest.mark.parametrize("argv, message", [
    (["--n", "10"], "nothing to vary"),
    (["--vary", "bogus=0:1"], "unknown variable 'bogus'"),
    (["--vary", "axial_force=1.1:0.9"], "LOW must be below HIGH"),
    (["--vary", "axial_force=0.9:1.1", "--surrogate", "nowhere"], "model.json not found"),
    (["--vary", "axial_force=0.9:1.1", "--n", "2"], "--n >= 3"),
    (["--vary", "axial_force=0.9:1.1", "--profile", "nope.csv"], "nope.csv"),
])
def test_cli_user_errors_exit_2(argv, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["montecarlo", "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("kneesim: error:") and message in err


def test_cli_help_names_every_variable_with_its_unit(capsys):
    from kneesim.study.variables import VARIABLES

    with pytest.raises(SystemExit):
        main(["montecarlo", "--help"])
    text = capsys.readouterr().out
    for v in VARIABLES.values():
        assert v.name in text and f"[{v.unit}]" in text


SMALL_BUILD = {"n_candidates": 400, "n_initial": 60, "trends": (1, 2), "correlations": ("gaussian",), "n_starts": 1}


def test_without_a_model_the_study_builds_a_surrogate_spanning_the_variation_and_reuses_it(tmp_path, capsys):
    """The closed-form model as 'EF': baselines at the centre and the 4 corners, a surrogate over
    the union of their ranges, its simulations inside that design space; a re-run reuses it."""
    from kneesim.dynamics.output import read_trajectory_csv
    from kneesim.surrogate.design_space import DesignSpace
    from kneesim.surrogate.model import load_surrogate

    vs = (Variation("axial_force", 0.9, 1.1), Variation("ap_force", 0.8, 1.2))
    s = MonteCarloSettings(variations=vs, n=8, seed=0, contact=MODEL, simulation=FAST, build=SMALL_BUILD)
    first = run_montecarlo(tmp_path, s, workers=1, progress=True, figures=False)
    printed = capsys.readouterr().out
    assert "building one whose design space spans the variation" in printed and "(5 EF simulations)" in printed
    assert "warning" not in printed
    assert first["model"]["source"] == "built" and not first["model"]["reused"]
    baselines = [read_trajectory_csv(tmp_path / "ef_baselines" / f"b{k:02d}" / "trajectory.csv") for k in range(5)]
    model = load_surrogate(tmp_path / "surrogate_model")
    union = DesignSpace.from_results(baselines)
    assert model.meta["design_space"]["ranges"] == union.to_dict()["ranges"]
    nominal = DesignSpace.from_result(baselines[0])
    assert union.ranges["Fy"][1] > nominal.ranges["Fy"][1] * 1.05  # the corners widen the box
    assert first["n_ok"] == 8
    with np.load(tmp_path / "trajectories.npz") as z:  # the samples' runs stay in the design space
        for col, name in (("Fy_N", "Fy"), ("xt_mm", "xt"), ("yr_deg", "yr")):
            lo, hi = union.ranges[name]
            assert lo - 0.02 * (hi - lo) <= z[col].min() and z[col].max() <= hi + 0.02 * (hi - lo), col
    again = run_montecarlo(tmp_path, s, workers=1, progress=True, figures=False)
    printed = capsys.readouterr().out
    assert "reusing the one built for this variation" in printed and again["model"]["reused"]
    assert again["n_resumed"] == 8 and again["sensitivity"] == first["sensitivity"]


def test_cli_with_a_given_surrogate_warns_when_the_variation_leaves_its_design_space(tmp_path, capsys):
    """A surrogate built on a narrow baseline (the closed-form model's synthetic cycle, peak Fy
    2300 N) and a variation whose axial load reaches 2860 N: the study warns, and runs."""
    from kneesim.surrogate.synthetic import synthetic_baseline
    from kneesim.surrogate.build import BuildSettings, build_surrogate
    from kneesim.surrogate.executors import SerialExecutor

    build_surrogate(synthetic_baseline(MODEL), MODEL, tmp_path / "m", BuildSettings(**SMALL_BUILD),
                    executor=SerialExecutor(), progress=False)
    out = tmp_path / "o"
    code = main(["montecarlo", "--out", str(out), "--surrogate", str(tmp_path / "m"), "--n", "6",
                 "--vary", "axial_force=0.9:1.1", "--workers", "1", "--grid", "15x9", "--ef-check", "1", "--quiet"])
    printed = capsys.readouterr().out
    assert code == 0
    assert "warning: the variation leaves the surrogate's design space" in printed and "Fy reaches" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["model"]["source"] == "given" and summary["design_space_check"]["leaves_design_space"]
    assert summary["n"] == 6 and len(summary["ef_check"]) == min(1, summary["n_ok"])
    assert summary["settings"]["contact"]["spec"]["grid"] == [15, 9]
    assert (out / "envelopes.png").stat().st_size > 0


def test_an_insert_moved_along_ml_shifts_the_motion_and_leaves_the_loads(tmp_path):
    """The carriage is free along ML: an insert mounted ``ml_offset_mm`` laterally moves the
    whole motion by that much (zt seen from the carriage = zt seen from the insert + offset), up
    to the carriage's IE rotation, whose axis is then off the insert's centre; so min zt is driven
    by the offset (S1 ~ 1) and the peak axial contact force hardly."""
    s = MonteCarloSettings(variations=(Variation("axial_force", 0.9, 1.1), Variation("ml_offset_mm", 0.0, 2.0)),
                           n=64, seed=3, contact=MODEL, simulation=FAST)
    summary = run_montecarlo(tmp_path, s, model=MODEL, workers=1, progress=False, figures=False)
    assert summary["n_ok"] == 64
    with np.load(tmp_path / "trajectories.npz") as z:
        zt, ml, ax = z["zt_mm"], z["inputs"][:, 1], z["inputs"][:, 0]
    # Saltelli blocks [A, A with B's axial, A with B's offset, B]: rows 0 and 2 share the axial
    # scale and differ in the offset only, so their zt curves differ by the offsets' difference
    a, b = np.arange(0, 64, 4), np.arange(2, 64, 4)
    assert np.array_equal(ax[a], ax[b]) and np.all(ml[a] != ml[b])
    dev = np.abs((zt[b] - zt[a]) - (ml[b] - ml[a])[:, None])
    assert np.median(dev) < 2e-3 and dev.max() < 0.1  # mm: the offset, but for the IE pivot effect
    S = summary["sensitivity"]["outputs"]
    assert S["min_zt_mm"]["S1"]["ml_offset_mm"] > 0.95
    assert abs(S["peak_Fy_N"]["ST"]["ml_offset_mm"]) < 0.01 and S["peak_Fy_N"]["ST"]["axial_force"] > 0.95


def test_local_processes_and_a_dask_cluster_give_the_serial_study(sobol_study, tmp_path):
    import distributed

    out, s, first = sobol_study
    pool = run_montecarlo(tmp_path / "pool", s, model=MODEL, workers=2, chunk_size=16, progress=False, figures=False)
    # loopback TCP: tasks and results are really serialised
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        remote = run_montecarlo(tmp_path / "dask", s, model=MODEL, scheduler=cluster.scheduler_address, chunk_size=16,
                                progress=False, figures=False)
    for other in ("pool", "dask"):
        with np.load(out / "trajectories.npz") as a, np.load(tmp_path / other / "trajectories.npz") as b:
            for key in ("inputs", "xt_mm", "Fy_N", "Ty_Nmm"):
                assert np.array_equal(a[key], b[key], equal_nan=True), (other, key)
    assert pool["sensitivity"] == first["sensitivity"] == remote["sensitivity"]
    assert pool["ef_check"] == first["ef_check"] == remote["ef_check"]
