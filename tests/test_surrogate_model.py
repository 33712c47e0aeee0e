"""SurrogateContactModel: loads order, out-of-box counting, file format errors, determinism."""

import json
import re
import shutil
from dataclasses import replace

import numpy as np
import pytest

from kneesim.contact.analytic import TwoSphereFoundation
from kneesim.surrogate.synthetic import synthetic_baseline
from kneesim.geometry.pose import PoseError
from kneesim.surrogate.build import BuildSettings, build_surrogate
from kneesim.surrogate.executors import SerialExecutor
from kneesim.surrogate.model import (
    ARRAYS_NPZ, FORMAT_VERSION, KRIGING_ARRAYS, KRIGING_SCALARS, MODEL_JSON, SurrogateFileError, content_checksums,
    load_surrogate, save_surrogate,
)

MODEL = TwoSphereFoundation()
TINY = BuildSettings(n_candidates=150, n_initial=40, trends=(1,), correlations=("gaussian",))


def _build(out):
    return build_surrogate(synthetic_baseline(MODEL, n=41), MODEL, out, TINY, executor=SerialExecutor(), progress=False)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("model")
    model, report = _build(out)
    return out, model


def _centre(model):
    return model.training["poses"][np.argsort(model.training["poses"][:, 1])[len(model.training["poses"]) // 2]]


@pytest.fixture(scope="module")
def direct(tmp_path_factory):
    out = tmp_path_factory.mktemp("direct")
    model, _ = build_surrogate(synthetic_baseline(MODEL, n=41), MODEL, out, replace(TINY, pipeline="direct"),
                               executor=SerialExecutor(), progress=False)
    return out, model


def test_loads_follow_the_studys_two_step_evaluation(built):
    out, model = built
    assert model.pipeline == "two-stage"  # "auto" without refinement
    q = _centre(model)
    L = model.loads(q)
    w = model.reduced_pose(q)[None]  # forward models take the pose from the reference-load pose
    Fy = model.forward["Fy"].predict(w)[0]
    Tx = model.forward["Tx"].predict(w)[0]
    z = np.array([[Fy, Tx, q[0], q[2], q[4], q[5]]])  # (Fy, Tx, xt, zt, yr, zr), the training order
    expect = [model.inverse["Fx"].predict(z)[0], Fy, model.inverse["Fz"].predict(z)[0], Tx,
              model.inverse["Ty"].predict(z)[0], model.inverse["Tz"].predict(z)[0]]
    np.testing.assert_allclose(L, expect, rtol=1e-8, atol=1e-8)  # compiled vs numpy sums
    np.testing.assert_allclose(L, MODEL.loads(q), rtol=1e-5, atol=5e-5 * np.abs(MODEL.loads(q)).max())


def test_loads_of_the_direct_pipeline_are_its_forward_models(direct):
    out, model = direct
    assert model.pipeline == "direct"
    q = _centre(model)
    L = model.loads(q)
    w = model.reduced_pose(q)[None]
    expect = [model.forward[n].predict(w)[0] for n in ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")]
    np.testing.assert_allclose(L, expect, rtol=1e-8, atol=1e-8)  # compiled vs numpy sums
    # At a training pose the surrogate reproduces the contact model (Kriging interpolates), up
    # to the nugget's residual nugget * alpha_i: with one kernel per stage (the default) the
    # shared length scales are longer for some outputs (here Tz: 1.7e-5 of the largest load;
    # per-output fits 2.8e-6).
    np.testing.assert_allclose(L, MODEL.loads(q), rtol=1e-5, atol=5e-5 * np.abs(MODEL.loads(q)).max())


def test_reduced_pose_is_measured_from_the_reference_load_pose(built):
    out, model = built
    assert model.reference_load is not None  # the default build uses it
    q = _centre(model)
    fy_ref, tx_ref = model.reference_load
    z = np.array([[fy_ref, tx_ref, q[0], q[2], q[4], q[5]]])
    ref = q.copy()
    ref[1] = model.reference["yt"].predict(z)[0]
    ref[3] = model.reference["xr"].predict(z)[0]
    # The reference stage is the inverse yt, xr compressed (BuildSettings.reference_tolerance):
    # fewer points, nearly the same function.
    for n, col in (("yt", 1), ("xr", 3)):
        full, small = model.inverse[n], model.reference[n]
        assert small.support_ is not None and small.X_.shape[0] < full.X_.shape[0]
        assert abs(small.predict(z)[0] - full.predict(z)[0]) < 1e-2 * np.ptp(model.training["poses"][:, col])
    w = model.reduced_pose(ref)
    np.testing.assert_allclose(w[[1, 3]], 0.0, atol=1e-9)  # compiled vs numpy sums
    np.testing.assert_allclose(np.delete(w, [1, 3]), np.delete(ref, [1, 3]))
    # The contact model itself carries ~the reference load there (the inverse models interpolate
    # its static analyses), and so does the surrogate.
    exact = MODEL.loads(ref)
    span = np.ptp(model.training["loads"], axis=0)
    assert abs(exact[1] - fy_ref) < 0.03 * span[1]
    assert abs(model.loads(ref)[1] - exact[1]) < 0.03 * span[1]
    # Vectorised and single-pose forms agree (numpy and compiled sums: ~1e-12 mm / deg).
    np.testing.assert_allclose(model.reduced_poses(np.vstack([q, ref])), np.vstack([model.reduced_pose(q), w]),
                               rtol=1e-12, atol=1e-10)


def test_out_of_box_queries_are_counted(built):
    out, model = built
    model.reset_counters()
    q = _centre(model)
    model.loads(q)
    far = q.copy()
    far[0] += 100.0  # 100 mm anterior: far outside the training box
    model.loads(far)
    model.loads(far)
    assert (model.query_count, model.out_of_box_count) == (3, 2)
    model.reset_counters()
    assert (model.query_count, model.out_of_box_count) == (0, 0)
    with pytest.raises(PoseError):
        model.loads([0.0, 1.0, np.nan, 0, 0, 0])


def test_save_load_round_trip(built, tmp_path):
    out, model = built
    back = load_surrogate(out)
    q = _centre(model)
    np.testing.assert_array_equal(back.loads(q), model.loads(q))
    for k in ("indices", "inputs", "poses", "loads"):
        np.testing.assert_array_equal(back.training[k], model.training[k])
    doc = json.loads((out / MODEL_JSON).read_text())
    for key in ("format_version", "build_settings", "design_space", "cv_table", "chosen", "arrays_sha256"):
        assert key in doc
    with np.load(out / ARRAYS_NPZ, allow_pickle=False) as npz:  # plain npz, no pickle
        assert "train.poses" in npz.files and "Fy.alpha" in npz.files
    save_surrogate(back, tmp_path / "again")  # re-saving gives the same bytes
    assert (tmp_path / "again" / ARRAYS_NPZ).read_bytes() == (out / ARRAYS_NPZ).read_bytes()
    # the load-ratio box (default build) and the static start travel with the file
    assert model.load_ratio_box is not None
    for a, b in zip(back.load_ratio_box, model.load_ratio_box):
        np.testing.assert_array_equal(a, b)
    assert back.reference_load == model.reference_load
    for n in ("yt", "xr"):  # the compressed reference stage travels with the file
        assert back.reference[n].support_ == model.reference[n].support_ is not None
        np.testing.assert_array_equal(back.reference[n].X_, model.reference[n].X_)
    # older formats (no checksums; settings they lack would be defaulted) are refused
    old = _copy(out, tmp_path / "v2")
    doc = json.loads((old / MODEL_JSON).read_text())
    del doc["load_ratio_box"], doc["checksums"]
    doc["format_version"] = 2
    (old / MODEL_JSON).write_text(json.dumps(doc))
    with pytest.raises(SurrogateFileError, match="format_version 2 is older.*rebuild"):
        load_surrogate(old)


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_corrupt_arrays_fail_the_checksum(built, tmp_path):
    d = _copy(built[0], tmp_path / "m")
    data = bytearray((d / ARRAYS_NPZ).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (d / ARRAYS_NPZ).write_bytes(bytes(data))
    with pytest.raises(SurrogateFileError, match="arrays.npz.*checksum"):
        load_surrogate(d)


def test_truncated_arrays_are_reported_even_with_a_matching_checksum(built, tmp_path):
    import hashlib

    d = _copy(built[0], tmp_path / "m")
    data = (d / ARRAYS_NPZ).read_bytes()[:1000]
    (d / ARRAYS_NPZ).write_bytes(data)
    with pytest.raises(SurrogateFileError, match="checksum"):
        load_surrogate(d)
    doc = json.loads((d / MODEL_JSON).read_text())
    doc["arrays_sha256"] = hashlib.sha256(data).hexdigest()
    (d / MODEL_JSON).write_text(json.dumps(doc))
    with pytest.raises(SurrogateFileError, match="'arrays_sha256' was changed"):  # model.json is sealed too
        load_surrogate(d)
    doc["checksums"] = content_checksums(doc)  # re-sealed on purpose: the truncated arrays still fail
    (d / MODEL_JSON).write_text(json.dumps(doc))
    with pytest.raises(SurrogateFileError, match="arrays.npz: cannot be read"):
        load_surrogate(d)


def test_truncated_json_missing_key_and_newer_version(built, tmp_path):
    d = _copy(built[0], tmp_path / "m")
    text = (d / MODEL_JSON).read_text()
    (d / MODEL_JSON).write_text(text[: len(text) // 2])
    with pytest.raises(SurrogateFileError, match="model.json: corrupt or truncated"):
        load_surrogate(d)
    doc = json.loads(text)
    for mutate, pattern in (
        (lambda x: x.pop("arrays_sha256"), "missing key 'arrays_sha256'"),
        (lambda x: x.update(format_version=FORMAT_VERSION + 1), "newer"),
        (lambda x: x["models"]["Fx"]["arrays"].append("nonexistent"), "models.Fx.arrays"),
    ):
        bad = json.loads(text)
        mutate(bad)
        (d / MODEL_JSON).write_text(json.dumps(bad))
        with pytest.raises(SurrogateFileError, match=pattern):
            load_surrogate(d)
    (d / MODEL_JSON).write_text(json.dumps(doc))
    (d / ARRAYS_NPZ).unlink()
    with pytest.raises(SurrogateFileError, match="arrays.npz: not found"):
        load_surrogate(d)
    with pytest.raises(SurrogateFileError, match="not found"):
        load_surrogate(tmp_path / "nothing")


def _edited(doc: dict, edit) -> dict:
    bad = json.loads(json.dumps(doc))
    edit(bad)
    return bad


@pytest.mark.parametrize("edit, key", [
    # issue 11: deleting reference_load ran "ok" and moved yt by 3.8 mm
    (lambda d: d.pop("reference_load"), "missing key 'reference_load'"),
    (lambda d: d.update(reference_load=[d["reference_load"][0] * 1.01, d["reference_load"][1]]),
     "'reference_load' was changed"),
    # a deleted Kriging scalar or format_version 0 silently fell back to a default
    (lambda d: d["models"]["Fy"]["scalars"].pop("maxiter"), "missing key 'models.Fy.scalars.maxiter'"),
    (lambda d: d["models"]["Tz"]["scalars"].pop("extrapolation"), "missing key 'models.Tz.scalars.extrapolation'"),
    (lambda d: d.update(format_version=0), "format_version 0 is older"),
    (lambda d: d.update(format_version="4"), "format_version '4' is not an integer"),
    # models as a list, scalars null: tracebacks before
    (lambda d: d.update(models=list(d["models"].values())), "'models' must be an object"),
    (lambda d: d["models"]["Fx"].update(scalars=None), "'models.Fx.scalars' must be an object, got null"),
    (lambda d: d["models"]["Fx"]["scalars"].update(trend=3.0), "'models.Fx.scalars.trend' has the wrong type"),
    (lambda d: d["models"]["Fx"]["scalars"].update(trend=2), "'models.Fx' was changed"),
    (lambda d: d["models"].pop("yt"), "missing key 'models.yt'"),
    # format 5: the (compressed) reference stage is stored apart from the inverse models
    (lambda d: d["models"].pop("xr_ref"), "missing key 'models.xr_ref'"),
    (lambda d: d["models"]["yt_ref"].update(role="inverse"), "'models.yt_ref.role' must be 'reference'"),
    (lambda d: d["models"]["yt_ref"]["scalars"].pop("support"), "missing key 'models.yt_ref.scalars.support'"),
    (lambda d: d["models"]["yt_ref"]["scalars"].update(support=None), "'models.yt_ref' was changed"),
    (lambda d: d.update(load_ratio_box=None), "'load_ratio_box' was changed"),
    (lambda d: d["cv_table"]["Fy"][0].update(loo_rmse=0.0), "'cv_table' was changed"),
    (lambda d: d.pop("design_space"), "missing key 'design_space'"),
    (lambda d: d.update(note="hand edit"), "unexpected key 'note'"),
    (lambda d: d.pop("checksums"), "missing key 'checksums'"),
    (lambda d: d.update(baseline_equilibrium_machine_q=[0, 0]), "'baseline_equilibrium_machine_q' must be"),
    # format 7: the pipeline says which models the loads come from
    (lambda d: d.pop("pipeline"), "missing key 'pipeline'"),
    (lambda d: d.update(pipeline="one-stage"), "'pipeline' must be one of"),
    (lambda d: d.update(pipeline="direct"), "'models.Fx.role' must be 'forward', got 'inverse'"),  # a two-stage model
])
def test_any_edit_of_model_json_is_named(built, tmp_path, edit, key):
    d = _copy(built[0], tmp_path / "m")
    doc = json.loads((d / MODEL_JSON).read_text())
    (d / MODEL_JSON).write_text(json.dumps(_edited(doc, edit)))
    with pytest.raises(SurrogateFileError, match=f"model.json: {re.escape(key)}"):
        load_surrogate(d)


def test_the_file_schema_is_what_kriging_stores(built):
    d = built[1].forward["Fy"].to_dict()
    assert set(KRIGING_SCALARS) == {k for k, v in d.items() if not isinstance(v, np.ndarray)}
    assert set(KRIGING_ARRAYS) == {k for k, v in d.items() if isinstance(v, np.ndarray)}


def test_same_inputs_and_seed_give_the_same_model(built, tmp_path):
    out, model = built
    _build(tmp_path / "second")
    assert (tmp_path / "second" / ARRAYS_NPZ).read_bytes() == (out / ARRAYS_NPZ).read_bytes()
    assert (tmp_path / "second" / MODEL_JSON).read_bytes() == (out / MODEL_JSON).read_bytes()


def test_pickles_for_worker_processes(built):
    import pickle

    out, model = built
    q = _centre(model)
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(model)).loads(q), model.loads(q))


def test_reference_stage_compressed_per_output_without_shared_kernels_or_not_at_all(tmp_path):
    """kernel_sharing "none": yt and xr have their own kernels and are compressed one by one;
    reference_tolerance None keeps the inverse models themselves as the reference stage."""

    baseline = synthetic_baseline(MODEL, n=41)
    per_output, _ = build_surrogate(baseline, MODEL, tmp_path / "none", replace(TINY, kernel_sharing="none"),
                                    executor=SerialExecutor(), progress=False)
    for n in ("yt", "xr"):
        assert per_output.reference[n].support_ is not None
        assert per_output.reference[n].X_.shape[0] < per_output.inverse[n].X_.shape[0]
    full, _ = build_surrogate(baseline, MODEL, tmp_path / "full", replace(TINY, reference_tolerance=None),
                              executor=SerialExecutor(), progress=False)
    assert all(full.reference[n] is full.inverse[n] for n in ("yt", "xr"))
    back = load_surrogate(tmp_path / "full")
    q = _centre(full)
    np.testing.assert_array_equal(back.loads(q), full.loads(q))
    with pytest.raises(ValueError, match="reference_tolerance"):
        replace(TINY, reference_tolerance=0.0)


def test_estimated_noise_is_within_its_bounds_stored_and_off_for_the_seed_method(tmp_path):
    """noise_bounds: the final models' nuggets are maximum-likelihood estimates inside the
    bounds, one per shared kernel; a saved model keeps them and its loads exactly; the seed
    method (the study's interpolating Kriging) and the default leave them fixed."""
    from dataclasses import replace

    bounds = (1e-10, 1e-3)
    model, _ = build_surrogate(synthetic_baseline(MODEL, n=41), MODEL, tmp_path / "m", replace(TINY, noise_bounds=bounds),
                               executor=SerialExecutor(), progress=False)
    kriging = {**model.forward, **model.inverse}
    for name, k in kriging.items():
        assert k.noise_bounds == bounds and bounds[0] <= k.nugget_used_ <= bounds[1], name
    assert kriging["Fx"].nugget_used_ == kriging["Tz"].nugget_used_  # one stage, one kernel, one nugget
    assert len({k.nugget_used_ for k in kriging.values()}) > 1  # estimated, not the fixed value
    back = load_surrogate(tmp_path / "m")
    assert {n: k.nugget_used_ for n, k in {**back.forward, **back.inverse}.items()} == \
        {n: k.nugget_used_ for n, k in kriging.items()}
    q = _centre(model)
    np.testing.assert_array_equal(back.loads(q), model.loads(q))
    assert BuildSettings().noise_bounds is None and BuildSettings.for_method("seed").noise_bounds is None
    with pytest.raises(ValueError, match="noise_bounds"):
        replace(TINY, noise_bounds=(1e-2, 1e-4))
