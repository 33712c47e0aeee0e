"""The surrogate build pipeline on the closed-form two-sphere model: screening, held-out accuracy,
resume after SIGKILL, store robustness, and the process-pool and Dask executors."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from kneesim.contact.analytic import TwoSphereFoundation
from kneesim.surrogate.build import BuildSettings, build_surrogate, candidates
from kneesim.surrogate.design_space import DesignSpace
from kneesim.surrogate.executors import SerialExecutor, make_executor
from kneesim.surrogate.static import OUTPUT_NAMES, StaticSettings, run_static_batch, static_analysis
from kneesim.surrogate.store import STORE_NAME, StaticStore, StoreMismatchError
from kneesim.surrogate.synthetic import synthetic_baseline

MODEL = TwoSphereFoundation()
SMALL = BuildSettings(n_candidates=400, n_initial=60, trends=(1, 2), correlations=("gaussian",))


@pytest.fixture(scope="module")
def baseline():
    return synthetic_baseline(MODEL)


@pytest.fixture(scope="module")
def built(baseline, tmp_path_factory):
    out = tmp_path_factory.mktemp("surrogate")
    model, report = build_surrogate(baseline, MODEL, out, SMALL, executor=SerialExecutor(), progress=False)
    return out, model, report


def test_report_counts_are_consistent(built, baseline):
    out, model, report = built
    on_disk = json.loads((out / "build_report.json").read_text())
    for key in ("n_candidates", "n_initial", "n_screened_kept", "n_accepted", "n_failed", "cv_table",
                "chosen", "build_s", "static_analyses_s"):
        assert key in on_disk
    assert report["n_candidates"] == 400 and report["n_initial"] == 60
    assert report["n_accepted"] + report["n_rejected_rds"] + report["n_failed_kept"] == report["n_screened_kept"]
    # Every point analysed once: the initial ones plus the kept ones not among them.
    assert report["n_static_analyses"] == 60 + report["n_screened_kept"] - report["n_kept_from_initial"]
    assert len(model.training["indices"]) == report["n_accepted"]
    # The screening is the RDS test applied to the initial models' predictions: re-derive it.
    space = DesignSpace.from_dict(on_disk["design_space"])
    store = StaticStore(out / STORE_NAME, fingerprint=_fingerprint(out))
    kept_final = {i for i, (stage, _) in store.done.items() if stage == "final"}
    store.close()
    assert len(kept_final) == report["n_screened_kept"] - report["n_kept_from_initial"]
    assert all(i >= 60 for i in kept_final)
    # Accepted training outputs lie inside the reasonable design space.
    outs = np.column_stack([model.training["loads"][:, [0, 2, 4, 5]], model.training["poses"][:, [1, 3]]])
    assert not space.outside_margin(OUTPUT_NAMES, outs, SMALL.margin).any()
    # CV table: one row per (trend, correlation) pair for each output; a kernel-sharing group's
    # chosen pair has the smallest sum of log LOO RMSEs over the outputs that lead its kernel
    # (the direct pipeline's: Fy, Tx), and every output in it takes that pair's fit
    for name, rows in report["cv_table"].items():
        assert len(rows) == 2
        chosen = report["chosen"][name]
        group = chosen["shared_with"]
        lead = group[: chosen["shared_lead"] or len(group)]
        scores = [sum(np.log(report["cv_table"][n][k]["loo_rmse"]) for n in lead) for k in range(len(rows))]
        assert chosen["loo_rmse"] == rows[int(np.argmin(scores))]["loo_rmse"]
    assert set(report["chosen"]) == {"Fy", "Tx", "Fx", "Fz", "Ty", "Tz", "yt", "xr"}
    # the default pipeline "auto" of a build without refinement: the study's two-stage one
    assert SMALL.pipeline == "auto" and report["pipeline"] == model.pipeline == "two-stage"
    assert report["chosen"]["Fx"]["shared_with"] == ["Fx", "Fz", "Ty", "Tz"]


def _fingerprint(out):
    return json.loads((out / STORE_NAME).read_text().splitlines()[0])["fingerprint"]


def test_models_are_boxed_to_the_sampling_box(built):
    out, model, report = built
    space = DesignSpace.from_dict(json.loads((out / "build_report.json").read_text())["design_space"])
    lo, hi = space.sample_box
    for m in model.inverse.values():  # inputs Fy, Tx, xt, zt, yr, zr: all sampled
        assert np.all(m.lower_ <= lo) and np.all(m.upper_ >= hi)
        assert np.all(m.lower_ >= np.minimum(lo, m.X_.min(axis=0)))
    for m in model.forward.values():  # xt, zt, yr, zr sampled; reduced yt, xr: the data's range
        assert np.all(m.lower_[[0, 2, 4, 5]] <= lo[2:]) and np.all(m.upper_[[0, 2, 4, 5]] >= hi[2:])
        assert np.array_equal(m.lower_[[1, 3]], m.X_[:, [1, 3]].min(axis=0))
    # the forward models continue monotonically in their stiff direction: Fy falls as the
    # femur rises (yt), Tx has one sign along xr
    c = "constant"
    fy, tx = model.forward["Fy"].continuation, model.forward["Tx"].continuation
    assert fy[:1] + fy[2:] == (c,) * 5 and fy[1] < -1000.0  # N per mm of yt, falling
    assert tx[:3] + tx[4:] == (c,) * 5 and abs(tx[3]) > 1000.0  # N·mm per deg of xr
    # so a query at the sampling box's corner is "inside" for the inverse models
    corner = np.array(hi)
    assert np.all(model.inverse_box[1] >= corner)


def test_fit_only_settings_reuse_every_static_analysis(built, baseline, tmp_path):
    import shutil

    out, model, report = built
    shutil.copy(out / STORE_NAME, tmp_path / STORE_NAME)
    refit = BuildSettings(**{**SMALL.to_dict(), "trends": [2], "correlations": ["matern52"],
                             "load_ratio_pad": None})
    again, rep = build_surrogate(baseline, MODEL, tmp_path, refit, executor=SerialExecutor(), progress=False)
    assert rep["n_resumed_from_store"] == rep["n_static_analyses"] == report["n_static_analyses"]
    assert rep["n_accepted"] == report["n_accepted"]
    assert {c["trend"] for c in rep["chosen"].values()} == {2}
    assert again.load_ratio_box is None and model.load_ratio_box is not None
    # a setting that changes the analyses (the screening margin) is refused by the store
    with pytest.raises(StoreMismatchError):
        build_surrogate(baseline, MODEL, tmp_path, BuildSettings(**{**SMALL.to_dict(), "margin": 0.3}),
                        executor=SerialExecutor(), progress=False)


def test_kernel_sharing_shares_one_kernel_per_stage_and_none_gives_per_output_fits(built, baseline, tmp_path):
    import shutil

    from kneesim.surrogate.build import SHARED_GROUPS
    from kneesim.surrogate.compiled import P_FORWARD, P_LOADS, P_REF, pack_surrogate

    out, _, _ = built
    assert SMALL.kernel_sharing == "stage"  # the default
    shutil.copy(out / STORE_NAME, tmp_path / STORE_NAME)
    two = {**SMALL.to_dict(), "pipeline": "two-stage"}  # three stages, one kernel each
    (tmp_path / "shared").mkdir()
    shutil.copy(out / STORE_NAME, tmp_path / "shared" / STORE_NAME)
    model, report = build_surrogate(baseline, MODEL, tmp_path / "shared", BuildSettings(**two),
                                    executor=SerialExecutor(), progress=False)
    alone, rep = build_surrogate(baseline, MODEL, tmp_path, BuildSettings(**{**two, "kernel_sharing": "none"}),
                                 executor=SerialExecutor(), progress=False)
    assert rep["n_resumed_from_store"] == rep["n_static_analyses"]  # a fit-only setting
    for m, records in ((model, [1, 1, 1]), (alone, [2, 4, 2])):
        data = pack_surrogate(m)
        assert [int(data[int(data[slot])]) for slot in (P_FORWARD, P_LOADS, P_REF)] == records
    kriging = {**model.forward, **model.inverse}
    used = [g for g in SHARED_GROUPS if report["chosen"][g[0]]["shared_with"] == list(g)]
    assert used == list(SHARED_GROUPS[1:])  # the two-stage pipeline's three stages
    for group in used:
        first = kriging[group[0]]
        for name in group:
            np.testing.assert_array_equal(kriging[name].theta_, first.theta_)
            assert kriging[name].correlation == first.correlation
            assert report["chosen"][name]["shared_with"] == list(group)
            assert {"shared_trend", "trend"} <= set(report["cv_table"][name][0])
    separate = {**alone.forward, **alone.inverse}
    assert not np.array_equal(separate["Fx"].theta_, separate["Fz"].theta_)
    assert "shared_with" not in rep["chosen"]["Fx"]
    # both surrogates reproduce the training set's loads closely (shared: one kernel per stage)
    poses, loads = model.training["poses"], model.training["loads"]
    widths = loads.max(axis=0) - loads.min(axis=0)
    for m in (model, alone):
        got = np.array([m.loads(p) for p in poses])
        assert np.all(np.abs(got - loads).max(axis=0) < 0.02 * widths)


def test_direct_pipeline_is_one_stage_of_six_loads_and_as_accurate(built, baseline, tmp_path):
    import shutil

    from conftest import numpy_pipeline_loads

    from kneesim.surrogate.compiled import P_FORWARD, P_INVERSE_BOX, P_LOADS, P_REF, pack_surrogate
    from kneesim.surrogate.kriging_packed import REC_K
    from kneesim.surrogate.model import SurrogateContactModel, load_surrogate

    out, model, report = built
    assert model.pipeline == "two-stage"  # "auto" without refinement
    shutil.copy(out / STORE_NAME, tmp_path / STORE_NAME)
    settings = BuildSettings(**{**SMALL.to_dict(), "pipeline": "direct"})
    direct, rep = build_surrogate(baseline, MODEL, tmp_path, settings, executor=SerialExecutor(), progress=False)
    assert rep["n_resumed_from_store"] == rep["n_static_analyses"]  # a fit-only setting
    assert rep["pipeline"] == "direct"
    assert direct.pipeline == "direct" and model.pipeline == "two-stage"
    assert list(direct.forward) == ["Fy", "Tx", "Fx", "Fz", "Ty", "Tz"] and list(direct.inverse) == ["yt", "xr"]
    six = ["Fy", "Tx", "Fx", "Fz", "Ty", "Tz"]
    assert all(rep["chosen"][n]["shared_with"] == six for n in six)
    # direct_kernel "stiff": Fy and Tx set the kernel, so they are the two-stage model's own
    # forward models, and the four other loads take that kernel; "all" (the default): the six
    assert BuildSettings().direct_kernel == "all"
    (tmp_path / "stiff").mkdir()
    shutil.copy(out / STORE_NAME, tmp_path / "stiff" / STORE_NAME)
    stiff, _ = build_surrogate(baseline, MODEL, tmp_path / "stiff",
                               BuildSettings(**{**settings.to_dict(), "direct_kernel": "stiff"}),
                               executor=SerialExecutor(), progress=False)
    for n in ("Fy", "Tx"):
        np.testing.assert_array_equal(stiff.forward[n].theta_, model.forward[n].theta_)
        np.testing.assert_array_equal(stiff.forward[n].alpha_, model.forward[n].alpha_)
    np.testing.assert_array_equal(stiff.forward["Fx"].theta_, stiff.forward["Fy"].theta_)
    assert not np.array_equal(direct.forward["Fy"].theta_, model.forward["Fy"].theta_)
    np.testing.assert_array_equal(direct.forward["Fx"].theta_, direct.forward["Fy"].theta_)
    data = pack_surrogate(direct)
    assert int(data[P_LOADS]) == 0 and int(data[P_INVERSE_BOX]) == 0
    first = int(data[int(data[P_FORWARD]) + 1])
    assert int(data[int(data[P_FORWARD])]) == 1 and int(data[first + REC_K]) == 6  # one record, six outputs
    assert int(data[int(data[P_REF])]) == 1
    # the packed evaluation is the numpy one of its forward models at the reduced pose
    rng = np.random.default_rng(3)
    poses = direct.training["poses"][rng.choice(len(direct.training["poses"]), 30, replace=False)]
    poses = poses + rng.normal(0.0, 0.02, poses.shape)
    got = np.array([direct.loads(p) for p in poses])
    raw = SurrogateContactModel(direct.forward, direct.inverse, reference_load=direct.reference_load,
                                reference=direct.reference)  # no load-ratio box: the predictions as they are
    diff = np.array([raw.loads(p) for p in poses]) - numpy_pipeline_loads(direct, poses)
    assert np.all(np.abs(diff) <= 1e-8 * np.ptp(direct.training["loads"], axis=0))  # fast exp vs np.exp
    # as accurate as the two-stage model at held-out static analyses (midpoints of training inputs)
    inputs = model.training["inputs"]
    pairs = rng.integers(0, len(inputs), size=(30, 2))
    errs = {"two-stage": [], "direct": []}
    for x in 0.5 * (inputs[pairs[:, 0]] + inputs[pairs[:, 1]]):
        r = static_analysis(MODEL, x[:2], *x[2:])
        for name, m in (("two-stage", model), ("direct", direct)):
            errs[name].append(m.loads(r.pose) - MODEL.loads(r.pose))
    rms = {k: np.sqrt(np.mean(np.square(v), axis=0)) for k, v in errs.items()}
    widths = np.ptp(model.training["loads"], axis=0)
    assert np.all(rms["direct"] < 0.01 * widths), rms["direct"] / widths
    # error estimates for all six loads from the forward models; the file round trip is exact
    sd = direct.load_sd(poses[:5])
    assert sd.shape == (5, 6) and np.all(np.isfinite(sd)) and np.all(sd > 0)
    back = load_surrogate(tmp_path)
    assert back.pipeline == "direct"
    np.testing.assert_array_equal(np.array([back.loads(p) for p in poses]), got)
    np.testing.assert_array_equal(back.load_sd(poses[:5]), sd)
    assert json.loads((tmp_path / "model.json").read_text())["pipeline"] == "direct"
    assert json.loads((out / "model.json").read_text())["pipeline"] == "two-stage"


def test_seed_method_keeps_the_two_stage_pipeline_and_auto_refines_to_direct():
    from kneesim.surrogate.build import resolve_pipeline

    assert BuildSettings.for_method("seed", pipeline="direct").pipeline == "two-stage"
    auto = BuildSettings()
    assert auto.pipeline == "auto"
    assert resolve_pipeline(auto, refines=True) == "direct" and resolve_pipeline(auto, refines=False) == "two-stage"
    assert resolve_pipeline(BuildSettings(pipeline="two-stage"), refines=True) == "two-stage"
    assert resolve_pipeline(BuildSettings(pipeline="direct"), refines=False) == "direct"
    with pytest.raises(ValueError, match="pipeline"):
        BuildSettings(pipeline="one-stage")


def test_held_out_static_analyses_agree_with_surrogate(built):
    out, model, report = built
    rng = np.random.default_rng(1)
    inputs = model.training["inputs"]
    # Held-out samples: midpoints of random pairs of training samples (inside the training set's
    # region, never one of its points), solved with the contact model itself.
    pairs = rng.integers(0, len(inputs), size=(40, 2))
    samples = 0.5 * (inputs[pairs[:, 0]] + inputs[pairs[:, 1]])
    space = DesignSpace.from_dict(model.meta["design_space"])
    errors = []
    for s in samples:
        r = static_analysis(MODEL, s[:2], *s[2:])
        assert r.ok
        errors.append(model.loads(r.pose) - MODEL.loads(r.pose))
    errors = np.abs(np.array(errors))
    widths = np.diff(np.array([space.ranges[n] for n in ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")]), axis=1).ravel()
    # All six loads within 2 % of their baseline range (measured here: well under 1 %).
    assert np.all(errors.max(axis=0) < 0.02 * widths), errors.max(axis=0) / widths


def test_store_drops_truncated_last_line_and_refuses_other_builds(tmp_path):
    path = tmp_path / STORE_NAME
    rows = candidates(DesignSpace.from_result(synthetic_baseline(MODEL, n=21)), BuildSettings(n_candidates=5, n_initial=5))
    with StaticStore(path, "abc") as store:
        run_static_batch(MODEL, rows[:3], [0, 1, 2], store, SerialExecutor())
    with open(path, "a") as fh:
        fh.write('{"kind": "static", "stage": "final", "index": 3, "ok": tr')  # killed mid-write
    with StaticStore(path, "abc") as store:
        assert sorted(store.done) == [0, 1, 2] and store.n_dropped_partial == 1
        run_static_batch(MODEL, rows[3:], [3, 4], store, SerialExecutor())
    with StaticStore(path, "abc") as store:
        assert sorted(store.done) == [0, 1, 2, 3, 4]
    with pytest.raises(StoreMismatchError, match="different build"):
        StaticStore(path, "other")


_SLOW_MODULE = textwrap.dedent("""
    import time
    from dataclasses import dataclass
    from kneesim.contact.analytic import TwoSphereFoundation
    from kneesim.surrogate.synthetic import synthetic_baseline
    from kneesim.surrogate.build import BuildSettings, build_surrogate
    from kneesim.surrogate.executors import SerialExecutor

    @dataclass(frozen=True)
    class Slow(TwoSphereFoundation):
        delay_s: float = 0.0005  # makes a kill in the middle of the static analyses easy to hit
        def loads(self, pose):
            time.sleep(self.delay_s)
            return super().loads(pose)

    def run(out):
        s = BuildSettings(n_candidates=200, n_initial=40, trends=(1,), correlations=("gaussian",))
        build_surrogate(synthetic_baseline(TwoSphereFoundation(), n=41), Slow(), out, s,
                        executor=SerialExecutor(), progress=False)

    if __name__ == "__main__":
        import sys
        run(sys.argv[1])
""")


def _lines(path):
    try:
        return path.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def test_resume_after_sigkill_gives_the_uninterrupted_model(tmp_path, monkeypatch):
    (tmp_path / "slow_resume_model.py").write_text(_SLOW_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    import slow_resume_model

    full, resumed = tmp_path / "full", tmp_path / "resumed"
    slow_resume_model.run(full)  # uninterrupted reference, in this process
    n_full = _lines(full / STORE_NAME)
    cmd = [sys.executable, "-c", f"import sys; sys.path.insert(0, {str(tmp_path)!r}); "
           f"import slow_resume_model as m; m.run({str(resumed)!r})"]
    proc = subprocess.Popen(cmd)
    store = resumed / STORE_NAME
    deadline = time.time() + 120
    # Kill in the second stage (after the 40 initial analyses, before the last one).
    while _lines(store) < 41 + (n_full - 41) // 2 and proc.poll() is None and time.time() < deadline:
        time.sleep(0.005)
    assert proc.poll() is None, "the build finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    n_killed = _lines(store)
    assert 41 < n_killed < n_full and not (resumed / "model.json").exists()
    subprocess.run(cmd, check=True, timeout=300)
    report = json.loads((resumed / "build_report.json").read_text())
    assert report["n_resumed_from_store"] >= n_killed - 1  # everything stored before the kill was reused
    assert _lines(store) == n_full
    assert (resumed / "arrays.npz").read_bytes() == (full / "arrays.npz").read_bytes()
    a, b = (json.loads((d / "model.json").read_text()) for d in (full, resumed))
    assert a == b


def test_process_pool_gives_the_serial_results(tmp_path):
    rows = candidates(DesignSpace.from_result(synthetic_baseline(MODEL, n=21)), BuildSettings(n_candidates=12, n_initial=12))
    with StaticStore(tmp_path / "serial.jsonl", "x") as s1:
        serial = run_static_batch(MODEL, rows, range(12), s1, SerialExecutor())
    with make_executor(workers=2) as ex, StaticStore(tmp_path / "pool.jsonl", "x") as s2:
        pooled = run_static_batch(MODEL, rows, range(12), s2, ex, chunk_size=3)
    for i in range(12):
        np.testing.assert_array_equal(serial[i].loads, pooled[i].loads)
        assert serial[i].yt_mm == pooled[i].yt_mm


def test_dask_local_cluster_gives_the_serial_results(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    rows = candidates(DesignSpace.from_result(synthetic_baseline(MODEL, n=21)), BuildSettings(n_candidates=12, n_initial=12))
    with StaticStore(tmp_path / "serial.jsonl", "x") as s1:
        serial = run_static_batch(MODEL, rows, range(12), s1, SerialExecutor())
    # Loopback TCP (tasks and results are really serialised), no dashboard.
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        with make_executor(scheduler=cluster.scheduler_address) as ex, StaticStore(tmp_path / "dask.jsonl", "x") as s2:
            remote = run_static_batch(MODEL, rows, range(12), s2, ex, chunk_size=5)
    for i in range(12):
        np.testing.assert_array_equal(serial[i].loads, remote[i].loads)
        assert serial[i].yt_mm == remote[i].yt_mm


def test_unreachable_scheduler_is_a_clear_error():
    with pytest.raises(ConnectionError, match="127.0.0.1:9"):
        with make_executor(scheduler="tcp://127.0.0.1:9", connect_timeout_s=2):
            pass


def test_bad_settings_are_rejected():
    with pytest.raises(ValueError, match="n_initial"):
        BuildSettings(n_candidates=10, n_initial=20)
    with pytest.raises(ValueError, match="correlation"):
        BuildSettings(correlations=("cubic",))
    with pytest.raises(ValueError, match="kernel_sharing must be one of"):
        BuildSettings(kernel_sharing="all")
    assert BuildSettings.from_dict(SMALL.to_dict()) == SMALL
    assert BuildSettings(static={"tol_fy_n": 0.1}).static == StaticSettings(tol_fy_n=0.1)
