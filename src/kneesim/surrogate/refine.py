"""Infill of a built surrogate where its own simulations go, checked against the EF model there.

The study's surrogate is fitted once, on static analyses spread over the baseline's box. Where
its simulation then runs is decided by the surrogate itself, and a small error in a nearly free
direction (the medial-lateral one of a flat frontal profile) carries the motion to states the
box sampling saw little of. Refinement closes that loop (issue 10; the "infill at the states the
surrogate visits" of Eskinazi & Fregly 2015's domain sampling, on the EF model rather than FE):

0. add states of the EF baseline run(s) to the training data (their loads are known);
1. simulate each given run (load profile, restraint, solver: the baseline's) with the surrogate;
2. evaluate the EF model at ``samples_per_run`` of the states each run visited - one direct
   EF evaluation per state (pose in, six loads out: ~1 ms; no static analysis is needed, any
   loaded pose is a valid training point for both the forward models, pose -> Fy, Tx, and the
   inverse models, (Fy, Tx, xt, zt, yr, zr) -> Fx, Fz, Ty, Tz, yt, xr);
3. compare EF and surrogate loads there (the *EF check*: RMSE and largest error per load, and
   how many errors lie within 2 of the surrogate's error estimate, :meth:`SurrogateContactModel.
   load_sd`); stop when every load's RMSE is below ``tolerance`` x the seed's RMSE bound and,
   given one EF baseline per run, the run meets the seed's figures against it
   (``figure_tolerance``);
4. otherwise add those states to the training data and refit every model with the (trend,
   correlation) cross-validation chose at the build (``refit="optimise"``, the default: length
   scales by maximum likelihood again; ``"fixed"``: the physical length scales kept, one
   factorisation per model - faster, but on a small build it did not converge: the length
   scales of a box-filling design are too long for the dense tube), and go to 1.

The model returned is the round's that scored best in both tests together (worst load RMSE /
its stop bound, worst figure / its bound; a run that did not finish scores worst): a refit can
make the next run worse. Its error estimates
are calibrated on its own check (:func:`_calibration`: per load, error ~ N(0, noise^2 + (scale
x sd)^2) by maximum likelihood; ``sd_scale``, ``sd_noise`` for the full Kriging sd,
``fast_sd_scale``, ``fast_sd_noise`` for the fast local one, stored in the model):
out-of-sample errors at the states that matter (its check states were not its training points;
they lie midway between the baseline states added), not leave-one-out ones at the training
points. The final check, at the
states of the final model's own runs, is reported as the independent one (its states were not
training points).

Every round's EF evaluations are kept in ``OUT/refine_store.npz`` (written whole, then renamed)
with the fingerprint of the build they belong to, so a killed refinement resumes at its round.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from kneesim.contact.base import LayerPenetrationError
from kneesim.geometry.pose import POSE_NAMES
from kneesim.surrogate.model import LOCAL_SD_NEIGHBOURS
from kneesim.surrogate.static import OUTPUT_NAMES, SAMPLE_NAMES
from kneesim.surrogate.targets import LOAD_NAMES, SEED_MAX_BOUND, SEED_RMSE_BOUND, figure_ratios

__all__ = ["RefineSettings", "ef_check", "refine_surrogate"]

STORE_NAME = "refine_store.npz"
CALIBRATION_KEYS = ("sd_scale", "sd_noise", "fast_sd_scale", "fast_sd_noise")
REFITS = ("fixed", "optimise")


@dataclass(frozen=True)
class RefineSettings:
    """rounds: infill rounds at most (0: no refinement, the study's pipeline). baseline_states:
    states of each EF baseline run added to the training data first (evenly spread over its
    rows; their EF loads are the baseline's own, no evaluation needed): the tube around the EF
    trajectory, where the surrogate's simulation starts and, if it is right, stays. tube_states,
    tube_per_state, tube_width: the tube around it - at ``tube_states`` baseline states,
    ``tube_per_state`` static analyses each at sample inputs ``(Fy, Tx, xt, zt, yr)`` offset
    from the state's by up to ``tube_width`` x each one's baseline range (Fy: x its own value;
    zr, the prescribed flexion, kept), started from the state's own (yt, xr): how the contact
    answers a motion that leaves the EF path, which is what a simulation with the surrogate
    needs first (0: no tube). samples_per_run:
    states of each surrogate run evaluated with EF per round (evenly spread over its rows).
    tolerance: stop when every load's EF-check RMSE is below this fraction of the seed's RMSE
    bound (3 N, 110 N·mm). max_tolerance: also require its largest error below this fraction
    of the seed's maximum-error bound (15 N, 250 N·mm); None (default): the RMSE alone (why:
    docs/surrogate.md, the refinement's "stop" row - a check's largest error carries EF's own
    noise, and chasing it cost builds without changing the figures met). min_axial_n: states whose EF axial load is below this (N) are not
    added (lift-off, swing with almost no load: nothing to learn, and Fy <= 0 is no valid
    inverse-model input). state_margin: states with an input (Fy, Tx, xt, zt, yr, zr) or output
    (Fx, Fz, Ty, Tz, yt, xr) more than this fraction of its baseline range outside that range
    are not added (a run that diverged: its far states would only stretch the models' boxes).
    refit: "fixed" (length scales kept, in physical units) or "optimise". refit_starts: with
    "optimise", the L-BFGS-B starts of each refit, the first at the previous fit's length scales
    in the new box (warm start: adding a round's ~100 points moves the likelihood's optimum
    little, and from there a few iterations reach it - on DM's 1860 points the same optimum to
    3 digits as the build's 4 cold starts, in a quarter of the time; docs/surrogate.md); None:
    the build's ``n_starts`` from the isotropic search, as the first fit. The refit that adds
    the baseline states and the tube (the training set grows several-fold, and gathers near the
    trajectory) is always cold: warm-started from the initial fit it kept a worse optimum
    (flat: its first run 5.9x a bound instead of 0.21; DM then ran out of rounds); so is a
    refit after a round whose run did not finish (warm from that model's length scales, DM's
    rounds after its diverged round 2 stayed 5-17x a bound; cold, as before, round 3 met all). fallback_points: per
    round, also simulate each run with the EF fallback (:class:`kneesim.surrogate.fallback.FallbackContactModel`
    at ``fallback_tolerance``) and add up to this many of the states where it fell back, spread
    by farthest-point selection (their EF loads come with the run): where the model's own
    error estimate says it lacks data, on a path that EF keeps physical (0: off) - in the rounds
    whose plain run failed or checked worse than ``fallback_above`` x the seed RMSE bound (a run
    that far off visits states no simulation should; closer, the plain run's own states teach
    more per point, and on DM, whose EF is rough, the extra points made the surrogate rough:
    twice the integrator steps, build past 10 min). figure_tolerance: with EF baselines given
    one per run (the study: one), also require each round's surrogate runs to meet the seed's
    figures against their baselines - the RMSE and largest error of every pose and load column
    (:func:`kneesim.surrogate.targets.figure_ratios`) below this fraction of its bound (1: met) -
    before stopping, and keep the round lowest in both tests together: the EF check at 100
    states can pass while a hypersensitive design's run still misses a figure
    (docs/surrogate.md, "The figures in the stop test"). The figures are then no longer out of sample (the
    baseline's own states are training points already); the EF check at the final model's own
    states stays the independent one. None: the EF check alone. window_points: with the direct
    pipeline, every refit also fits the six loads as local models in windows of flexion of about
    this many training points each, blended over ``2 window_blend_deg`` (deg) at their edges
    (:mod:`kneesim.surrogate.windows`; what the rounds then simulate, check and keep): a query
    sums over a window's points instead of all (docs/surrogate.md, "Flexion windows": on the
    family 1.3-2.1x cheaper cycles, the same figures met); None: one global model. window_reference: the reference stage (yt, xr of the reduced pose) in the same
    windows too (off: on the built-in and ultracongruent designs the windowed change of
    coordinates made the rounds diverge and miss figures; docs/surrogate.md)."""

    rounds: int = 6
    baseline_states: int = 100
    tube_states: int = 60
    tube_per_state: int = 6
    tube_width: float = 0.1
    samples_per_run: int = 100
    tolerance: float = 0.5
    max_tolerance: float | None = None
    min_axial_n: float = 5.0
    state_margin: float = 0.5
    refit: str = "optimise"
    refit_starts: int | None = 1
    fallback_points: int = 100
    fallback_tolerance: float = 1.0
    fallback_above: float = 10.0
    figure_tolerance: float | None = 1.0
    window_points: int | None = 250
    window_blend_deg: float = 1.0
    window_reference: bool = False

    def __post_init__(self):
        if int(self.rounds) != self.rounds or self.rounds < 0:
            raise ValueError(f"RefineSettings: rounds must be an integer >= 0, got {self.rounds!r}")
        if int(self.baseline_states) != self.baseline_states or self.baseline_states < 0:
            raise ValueError(f"RefineSettings: baseline_states must be an integer >= 0, got {self.baseline_states!r}")
        for name in ("tube_states", "tube_per_state"):
            v = getattr(self, name)
            if int(v) != v or v < 0:
                raise ValueError(f"RefineSettings: {name} must be an integer >= 0, got {v!r}")
        if not (np.isfinite(self.tube_width) and self.tube_width > 0):
            raise ValueError(f"RefineSettings: tube_width must be > 0, got {self.tube_width!r}")
        if int(self.samples_per_run) != self.samples_per_run or self.samples_per_run < 2:
            raise ValueError(f"RefineSettings: samples_per_run must be an integer >= 2, got {self.samples_per_run!r}")
        if not (np.isfinite(self.tolerance) and self.tolerance > 0):
            raise ValueError(f"RefineSettings: tolerance must be > 0, got {self.tolerance!r}")
        if self.max_tolerance is not None and not (np.isfinite(self.max_tolerance) and self.max_tolerance > 0):
            raise ValueError(f"RefineSettings: max_tolerance must be > 0 or None, got {self.max_tolerance!r}")
        if int(self.fallback_points) != self.fallback_points or self.fallback_points < 0:
            raise ValueError(f"RefineSettings: fallback_points must be an integer >= 0, got {self.fallback_points!r}")
        if not (self.fallback_above >= 0):
            raise ValueError(f"RefineSettings: fallback_above must be >= 0, got {self.fallback_above!r}")
        if not (np.isfinite(self.fallback_tolerance) and self.fallback_tolerance > 0):
            raise ValueError(f"RefineSettings: fallback_tolerance must be > 0, got {self.fallback_tolerance!r}")
        if self.figure_tolerance is not None and not (np.isfinite(self.figure_tolerance) and self.figure_tolerance > 0):
            raise ValueError(f"RefineSettings: figure_tolerance must be > 0 or None, got {self.figure_tolerance!r}")
        if self.refit_starts is not None and (int(self.refit_starts) != self.refit_starts or self.refit_starts < 1):
            raise ValueError(f"RefineSettings: refit_starts must be an integer >= 1 or None, got {self.refit_starts!r}")
        if self.window_points is not None and (int(self.window_points) != self.window_points or self.window_points < 50):
            raise ValueError(f"RefineSettings: window_points must be an integer >= 50 or None, got {self.window_points!r}")
        if not (np.isfinite(self.window_blend_deg) and self.window_blend_deg > 0):
            raise ValueError(f"RefineSettings: window_blend_deg must be > 0 deg, got {self.window_blend_deg!r}")
        if self.refit not in REFITS:
            raise ValueError(f"RefineSettings: refit must be one of {REFITS}, got {self.refit!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def _rows(n_rows: int, k: int) -> np.ndarray:
    return np.unique(np.linspace(0, n_rows - 1, min(k, n_rows)).round().astype(int))


def ef_check(surrogate, ef_model, poses) -> dict:
    """EF loads vs the surrogate's at ``poses`` (m, 6) [mm, deg]: arrays ``ef`` and
    ``surrogate`` (m, 6) [Fx, Fy, Fz N, Tx, Ty, Tz N·mm], ``sd`` (m, 6) (the surrogate's
    calibrated error estimate) and per-load statistics ``stats[name]`` (:func:`_check_stats`).
    EF rows are NaN where the femur went through the layer (counted in the statistics as
    ``n_through_layer``, not in the errors)."""
    P = np.atleast_2d(np.asarray(poses, dtype=float))
    ef = _ef_loads(ef_model, P)
    sur = np.array([surrogate.loads(p) for p in P]).reshape(-1, 6)
    check = {"poses": P, "ef": ef, "surrogate": sur, "sd": surrogate.load_sd(P, sur)}
    return {**check, "stats": _check_stats(check)}


def tube_inputs(baselines, space, settings: RefineSettings) -> tuple[np.ndarray, np.ndarray]:
    """(inputs (m, 6) [Fy N, Tx N·mm, xt mm, zt mm, yr deg, zr deg], guesses (m, 2) [yt mm, xr
    deg]) of the tube's static analyses (see :class:`RefineSettings`): offsets by a
    Hammersley design in [-1, 1]^5 (deterministic), per baseline state."""
    from kneesim.surrogate.hammersley import hammersley

    if not (settings.tube_states and settings.tube_per_state):
        return np.empty((0, 6)), np.empty((0, 2))
    lo, hi = space.range_of(SAMPLE_NAMES)
    width = settings.tube_width * (hi - lo)
    inputs, guesses = [], []
    u = 2.0 * hammersley(settings.tube_per_state * settings.tube_states * len(baselines), 5, nested=True) - 1.0
    k = 0
    for b in baselines:
        for r in _rows(len(b.pose), settings.tube_states):
            P, L = b.pose[r], b.loads[r]
            base = np.array([L[1], L[3], P[0], P[2], P[4], P[5]])
            for _ in range(settings.tube_per_state):
                x = base.copy()
                x[0] = max(L[1] * (1.0 + settings.tube_width * u[k, 0]), settings.min_axial_n)
                x[1:5] += width[1:5] * u[k, 1:5]
                inputs.append(x)
                guesses.append((P[1], P[3]))
                k += 1
    return np.array(inputs).reshape(-1, 6), np.array(guesses).reshape(-1, 2)


def _ef_loads(ef_model, poses) -> np.ndarray:
    """EF loads (m, 6) at poses (m, 6); NaN rows where the femur went through the layer (a
    diverged surrogate run's far states: not training points)."""
    out = np.full((len(poses), 6), np.nan)
    for i, p in enumerate(poses):
        try:
            out[i] = ef_model.loads(p)
        except LayerPenetrationError:
            pass
    return out


def _simulate_runs(model, runs: list, progress: bool) -> tuple[list, list]:
    """Surrogate runs (SimulationResult or None where it could not start) and their notes."""
    from kneesim.dynamics.simulate import SimulationError, simulate

    results, notes = [], []
    for run in runs:
        try:
            r = simulate(model, progress=False, **run)
        except SimulationError as exc:  # no static start: nothing visited to learn from
            results.append(None)
            notes.append(f"could not start: {exc}")
            continue
        results.append(r)
        notes.append(r.status if r.status == "ok" else f"{r.status}: {r.message}")
    return results, notes


def _fallback_states(model, ef_model, runs: list, settings: RefineSettings, space) -> tuple[dict, dict]:
    """The states where ``model`` fell back to ``ef_model`` in runs with the EF fallback, as a
    check-like {poses, ef} of at most ``settings.fallback_points`` of them (farthest-point
    selection in the pose scaled by the design space's ranges), and notes {queries, fallbacks,
    runs}."""
    from kneesim.dynamics.simulate import SimulationError, simulate
    from kneesim.surrogate.fallback import FallbackContactModel

    poses, loads, notes = [], [], {"queries": 0, "fallbacks": 0, "runs": []}
    for run in runs:
        # a hard switch: these runs only collect EF states where the estimate passes the
        # tolerance (the refinement was measured with it; a blend would add its band's states too)
        fb = FallbackContactModel(model, ef_model, settings.fallback_tolerance, record=True, blend=1.0)
        try:
            r = simulate(fb, progress=False, **run)
            notes["runs"].append(r.status)
        except (SimulationError, LayerPenetrationError) as exc:
            notes["runs"].append(f"stopped: {exc}")
        P, L = fb.recorded()
        poses.append(P)
        loads.append(L)
        stats = fb.statistics()
        notes["queries"] += stats["queries"]
        notes["fallbacks"] += stats["fallbacks"]
    P, L = np.concatenate(poses), np.concatenate(loads)
    if len(P) > settings.fallback_points:
        ranges = np.array([max(space.ranges[n][1] - space.ranges[n][0], 1e-9) for n in POSE_NAMES])
        pick = _farthest_points(P / ranges, settings.fallback_points)
        P, L = P[pick], L[pick]
    return {"poses": P, "ef": L}, notes


def _farthest_points(X: np.ndarray, k: int) -> np.ndarray:
    """Indices of k rows of X (m, d) by greedy farthest-point selection, from row 0 (the
    fallbacks' many near-duplicates - Newton iterations, Jacobian columns - collapse to one)."""
    chosen = [0]
    d2 = np.sum((X - X[0]) ** 2, axis=1)
    for _ in range(1, min(k, len(X))):
        i = int(np.argmax(d2))
        chosen.append(i)
        d2 = np.minimum(d2, np.sum((X - X[i]) ** 2, axis=1))
    return np.array(chosen)


def _check_rows(n_rows: int, k: int) -> np.ndarray:
    """``k`` rows of an n-row run midway between those :func:`_rows` gives the baseline states
    (the surrogate run follows the baseline closely, so a check at the baseline states' own
    times would test the training points)."""
    r = _rows(n_rows, k + 1)
    return np.unique((r[:-1] + r[1:]) // 2) if len(r) > 1 else r


def _state_poses(results: list, k: int) -> np.ndarray:
    parts = [r.pose[_check_rows(len(r.pose), k)] for r in results if r is not None and len(r.pose) >= 2]
    return np.concatenate(parts) if parts else np.empty((0, 6))


def _new_points(check: dict, settings: RefineSettings, space) -> dict:
    """Training points {inputs, poses, loads, outputs} from the EF side of a check: loaded
    states inside the design space widened by ``settings.state_margin``."""
    P, L = check["poses"], check["ef"]
    inputs = np.column_stack([L[:, 1], L[:, 3], P[:, 0], P[:, 2], P[:, 4], P[:, 5]])
    outputs = _outputs(P, L)
    keep = (L[:, 1] >= settings.min_axial_n) & np.isfinite(L).all(axis=1)
    keep &= ~space.outside_margin(SAMPLE_NAMES, inputs, settings.state_margin)
    keep &= ~space.outside_margin(OUTPUT_NAMES, outputs, settings.state_margin)
    return {"inputs": inputs[keep], "poses": P[keep], "loads": L[keep], "outputs": outputs[keep]}


def _append(training: dict, new: dict) -> dict:
    """Training data with ``new`` points appended (indices continue after the largest)."""
    start = int(np.max(training["indices"])) + 1 if len(training["indices"]) else 0
    return {"indices": np.concatenate([training["indices"], start + np.arange(len(new["poses"]))]),
            **{key: np.concatenate([training[key], new[key]]) for key in ("inputs", "poses", "loads", "outputs")}}


def _outputs(poses, loads) -> np.ndarray:
    """The inverse models' outputs (n, 6) in OUTPUT_NAMES order (Fx, Fz, Ty, Tz, yt, xr)."""
    return np.column_stack([loads[:, 0], loads[:, 2], loads[:, 4], loads[:, 5], poses[:, 1], poses[:, 3]])


def _fit_task(X, y, options: dict) -> dict:
    """Worker task: one Kriging fit (``options``: every Kriging keyword); its to_dict()."""
    from kneesim.surrogate.kriging import Kriging

    return Kriging(**options).fit(X, y).to_dict()


def _group_task(X, Y, options: dict, shared: dict) -> list:
    """Worker task: the outputs Y (n, K) of one kernel-sharing group refitted together
    (:func:`kneesim.surrogate.kriging.fit_shared`); their to_dict()s."""
    from kneesim.surrogate.kriging import fit_shared

    models, _ = fit_shared(X, Y, **shared, **options)
    return [m.to_dict() for m in models]


def _theta_in_box(model, bounds) -> np.ndarray:
    """``model``'s length scales (unit-box units of its own box) in the unit box of ``bounds``
    (lower (d,), upper (d,) input units): the same physical length scales."""
    lower, upper = bounds
    return model.theta_ * (model.upper_ - model.lower_) / (np.asarray(upper) - np.asarray(lower))


def _warm_start(model, bounds, settings: RefineSettings) -> dict:
    """Kriging keywords of an "optimise" refit started at ``model``'s optimum (RefineSettings:
    refit_starts); {} when refit_starts is None. The length scales are clipped into
    theta_bounds (a box that grew can put an old scale past them)."""
    if settings.refit_starts is None:
        return {}
    lo, hi = model.theta_bounds
    return {"theta_start": np.clip(_theta_in_box(model, bounds), lo, hi), "n_starts": int(settings.refit_starts),
            "nugget": model.nugget_used_ if model.noise_bounds is not None else model.nugget}


def _fit_all(jobs: dict, old: dict, settings: RefineSettings, kw: dict, executor, chosen: dict) -> dict:
    """{name: Kriging} refitted on ``jobs`` {name: (X, y, options)} with each ``old`` model's
    trend and correlation (and, for refit "fixed", its physical length scales). Outputs the
    build fitted with one shared kernel (``chosen[name]["shared_with"]``) are refitted together
    again ("optimise"), or keep their common length scales ("fixed"), so they still share it."""
    from kneesim.surrogate.kriging import Kriging

    groups = []
    if settings.refit == "optimise":
        for name in jobs:
            g = tuple((chosen.get(name) or {}).get("shared_with") or ())
            if len(g) > 1 and all(n in jobs for n in g) and g not in groups:
                groups.append(g)
    grouped = {n for g in groups for n in g}
    group_tasks = {}
    for g in groups:
        X = jobs[g[0]][0]
        Y = np.column_stack([jobs[n][1] for n in g])
        options = {**kw, **{k: v for k, v in jobs[g[0]][2].items() if k != "continuation"}}
        shared = {"trend": int(chosen[g[0]].get("shared_trend", old[g[0]].trend)), "correlation": old[g[0]].correlation,
                  "trends": sorted({old[n].trend for n in g} | {int(chosen[g[0]].get("shared_trend", old[g[0]].trend))}),
                  "continuations": [jobs[n][2].get("continuation") for n in g],
                  "lead": chosen[g[0]].get("shared_lead")}
        options.update(_warm_start(old[g[0]], options["bounds"], settings))
        group_tasks[g] = (X, Y, options, shared)
    tasks = {}
    for name, (X, y, options) in jobs.items():
        if name in grouped:
            continue
        o = {"trend": old[name].trend, "correlation": old[name].correlation, **kw, **options}
        if settings.refit == "fixed":  # the same physical length scales in the new box
            o["theta"] = _theta_in_box(old[name], options["bounds"])
            o["nugget"] = old[name].nugget_used_  # and its noise estimate, if it has one
        else:
            o.update(_warm_start(old[name], options["bounds"], settings))
        tasks[name] = (X, y, o)
    if executor is None:
        out = {name: Kriging.from_dict(_fit_task(*t)) for name, t in tasks.items()}
        done = {g: _group_task(*t) for g, t in group_tasks.items()}
    else:
        futs = {name: executor.submit(_fit_task, *t) for name, t in tasks.items()}
        gfuts = {g: executor.submit(_group_task, *t) for g, t in group_tasks.items()}
        out = {name: Kriging.from_dict(f.result()) for name, f in futs.items()}  # submission order: deterministic
        done = {g: f.result() for g, f in gfuts.items()}
    for g, dicts in done.items():
        out.update({n: Kriging.from_dict(d) for n, d in zip(g, dicts)})
    return {name: out[name] for name in jobs}


def _refit(model, training: dict, space, settings: RefineSettings, kw: dict, extra_meta: dict, executor=None):
    """The surrogate refitted on ``training`` with each model's (trend, correlation) kept; with
    ``settings.window_points`` (direct pipeline), its flexion windows too: the reference
    stage's first (the reduced pose the forward models are fitted in is then theirs), then the
    six loads'."""
    from kneesim.surrogate.build import _forward_jobs, _inverse_jobs, reference_models
    from kneesim.surrogate.compiled import DIRECT_OUTPUTS, REFERENCE_OUTPUTS
    from kneesim.surrogate.model import SurrogateContactModel, load_ratio_box, reduce_poses
    from kneesim.surrogate.windows import WINDOW_INPUT, FlexionWindows, window_edges

    inv_jobs = {n: j for n, j in _inverse_jobs(training, space).items() if n in model.inverse}
    chosen = model.meta.get("chosen") or {}
    inverse = _fit_all(inv_jobs, model.inverse, settings, kw, executor, chosen)
    reference = None
    tolerance = model.meta["build_settings"]["reference_tolerance"]
    if model.reference_load is not None:
        reference = reference_models(inverse, tolerance)
    edges = ()
    if settings.window_points is not None and model.pipeline == "direct":
        edges = window_edges(training["poses"][:, WINDOW_INPUT], settings.window_points, settings.window_blend_deg)
    blend = float(settings.window_blend_deg)
    ref_windows = None
    if edges and model.reference_load is not None and settings.window_reference:
        groups = _fit_windowed(inv_jobs, REFERENCE_OUTPUTS, inverse, edges, blend, kw, executor, chosen)
        if tolerance is not None:
            groups = [reference_models(g, tolerance) for g in groups]
        ref_windows = FlexionWindows(edges, blend, tuple(groups), REFERENCE_OUTPUTS)
    reduced = reduce_poses(training["poses"], reference or inverse, model.reference_load, ref_windows)
    jobs = _forward_jobs(reduced, training["loads"], space, model.pipeline == "direct")
    forward = _fit_all(jobs, model.forward, settings, kw, executor, chosen)
    windows = None
    if edges:
        windows = FlexionWindows(edges, blend, tuple(_fit_windowed(jobs, DIRECT_OUTPUTS, forward, edges, blend, kw,
                                                                   executor, chosen)))
    ratios = None if model.load_ratio_box is None else load_ratio_box(
        training["loads"], model.meta["build_settings"].get("load_ratio_pad") or 0.0)
    meta = {**model.meta, **extra_meta}
    return SurrogateContactModel(forward, inverse, meta, {k: training[k] for k in ("indices", "inputs", "poses", "loads")},
                                 reference_load=model.reference_load, load_ratio_box=ratios, reference=reference,
                                 windows=windows, reference_windows=ref_windows)


def _fit_windowed(jobs: dict, names, fitted: dict, edges, blend: float, kw: dict, executor, chosen: dict) -> list:
    """[{name: Kriging}] per flexion window (:mod:`kneesim.surrogate.windows`): the outputs
    ``names`` of ``jobs`` {name: (X, y, options)} refitted together on each window's points
    (cold: their own length scales), with the global fit's (``fitted``) correlation, input box,
    continuations and candidate trends (as :func:`_fit_all`)."""
    from kneesim.surrogate.kriging import Kriging
    from kneesim.surrogate.windows import WINDOW_INPUT, window_masks

    lead = names[0]
    X = jobs[lead][0]
    Y = np.column_stack([jobs[n][1] for n in names])
    shared_trend = int((chosen.get(lead) or {}).get("shared_trend", fitted[lead].trend))
    shared = {"trend": shared_trend, "correlation": fitted[lead].correlation,
              "trends": sorted({fitted[n].trend for n in names} | {shared_trend}),
              "continuations": [jobs[n][2].get("continuation") for n in names],
              "lead": (chosen.get(lead) or {}).get("shared_lead")}
    options = {**kw, **{k: v for k, v in jobs[lead][2].items() if k != "continuation"}}
    tasks = [(X[mask], Y[mask], options, shared) for mask in window_masks(X[:, WINDOW_INPUT], edges, blend)]
    if executor is None:
        fitted_dicts = [_group_task(*t) for t in tasks]
    else:
        fitted_dicts = [f.result() for f in [executor.submit(_group_task, *t) for t in tasks]]
    return [{n: Kriging.from_dict(d) for n, d in zip(names, dicts)} for dicts in fitted_dicts]


def _fingerprint(model, runs_key: str, settings: RefineSettings) -> str:
    # the build's settings too: they decide the models, hence the states the rounds visit
    blob = json.dumps({"training": hashlib.sha256(np.ascontiguousarray(model.training["poses"]).tobytes()).hexdigest(),
                       "runs": runs_key, "settings": settings.to_dict(),
                       "build": model.meta.get("build_settings")}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def _load_store(path: Path, fingerprint: str) -> list:
    if not path.exists():
        return []
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["fingerprint"]) != fingerprint:
                return []
            n = int(z["n_rounds"])
            return [{"poses": z[f"poses{k}"], "ef": z[f"ef{k}"]} for k in range(n)]
    except (OSError, KeyError, ValueError):
        return []  # a cut-off or foreign file: redo the rounds (EF evaluations are cheap)


def _save_store(path: Path, fingerprint: str, rounds: list) -> None:
    arrays = {"fingerprint": np.array(fingerprint), "n_rounds": np.array(len(rounds))}
    for k, r in enumerate(rounds):
        arrays[f"poses{k}"], arrays[f"ef{k}"] = r["poses"], r["ef"]
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def _calibration(check: dict) -> dict:
    """The error model of an estimate fitted to a check of a model (its out-of-sample errors
    at the states its run visited): per load, error ~ N(0, noise^2 + (scale x sd_raw)^2), by
    maximum likelihood. ``noise`` (N, N·mm) is the part no training point removes: the EF
    model's own roughness between nearby poses (element-scale jumps), which an interpolating
    Kriging cannot know; ``scale`` (-) calibrates the Kriging sd. Returns {"scale": {load: -},
    "noise": {load: N or N·mm}} (scale 1, noise 0 where a load has no finite errors)."""
    from scipy.optimize import minimize

    scale, noise = {}, {}
    for j, name in enumerate(LOAD_NAMES):
        e = check["ef"][:, j] - check["surrogate"][:, j]
        sd = check["sd_raw"][:, j]
        ok = np.isfinite(e) & np.isfinite(sd)
        e, sd = e[ok], sd[ok]
        if not e.size or not np.any(e):
            scale[name], noise[name] = 1.0, 0.0
            continue
        spread = float(np.sqrt(np.mean(e * e)))
        floor = 1e-9 * spread  # keeps the variance positive where an error is exactly 0

        def nll(p):
            var = np.exp(2.0 * p[0]) + np.exp(2.0 * p[1]) * sd * sd + floor * floor
            return 0.5 * float(np.sum(np.log(var) + e * e / var))

        rms_z = float(np.sqrt(np.mean((e / np.maximum(sd, floor)) ** 2)))
        starts = ([math.log(0.5 * spread), math.log(max(rms_z, 1e-12))], [math.log(spread), 0.0])
        best = min((minimize(nll, x0, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-8})
                    for x0 in starts), key=lambda r: r.fun)
        noise[name], scale[name] = float(math.exp(best.x[0])), float(math.exp(best.x[1]))
    return {"scale": scale, "noise": noise}


def _calibration_meta(check: dict, fast_sd_raw=None) -> dict:
    """The model metadata of the calibrations of the full estimate (``sd_scale``, ``sd_noise``)
    and, given its raw values at the check's states, of the fast one (``fast_sd_scale`` with
    the neighbour count, ``fast_sd_noise``)."""
    full = _calibration(check)
    meta = {"sd_scale": full["scale"], "sd_noise": full["noise"]}
    if fast_sd_raw is not None:
        fast = _calibration({**check, "sd_raw": fast_sd_raw})
        meta.update({"fast_sd_scale": {"neighbours": LOCAL_SD_NEIGHBOURS, **fast["scale"]},
                     "fast_sd_noise": fast["noise"]})
    return meta


def refine_surrogate(model, ef_model, runs: list, space, settings: RefineSettings, out_dir, kw: dict,
                     runs_key: str = "", progress: bool = True, baselines=(), executor=None, tube=None):
    """Refine ``model`` (a :class:`kneesim.surrogate.model.SurrogateContactModel`) at the states of
    its own simulations of ``runs`` (keyword arguments of :func:`kneesim.dynamics.simulate.simulate`,
    e.g. the baseline's profile and restraint) against ``ef_model`` (module docstring).
    space: the build's :class:`~kneesim.surrogate.design_space.DesignSpace`; kw: Kriging keywords
    (n_starts, seed, nugget); runs_key: a string identifying ``runs`` for the resume store;
    baselines: the EF baseline results (SimulationResult) whose states are added first (one
    per run, in the same order: the runs' figures against them are checked too);
    executor: where the refits run (None: in this process); tube: the tube's solved static
    analyses as {"poses" (m, 6), "ef" (m, 6) loads} (:func:`tube_inputs`), added with the
    baseline states.
    Returns (refined model, report dict: per round the EF check's statistics, points added,
    notes of each run)."""
    from tqdm.auto import tqdm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fingerprint = _fingerprint(model, runs_key, settings)
    store = out_dir / STORE_NAME
    done = _load_store(store, fingerprint)
    training = {k: np.asarray(v) for k, v in model.training.items()}
    training.setdefault("indices", np.arange(len(training["poses"])))
    training["outputs"] = _outputs(training["poses"], training["loads"])
    base_meta = {k: v for k, v in model.meta.items() if k not in CALIBRATION_KEYS}
    model.meta = base_meta
    rounds, t0, best = [], time.perf_counter(), None
    n_base = 0
    n_tube = 0
    if settings.baseline_states and len(baselines):
        P = np.concatenate([b.pose[_rows(len(b.pose), settings.baseline_states)] for b in baselines])
        L = np.concatenate([b.loads[_rows(len(b.pose), settings.baseline_states)] for b in baselines])
        training = _append(training, _new_points({"poses": P, "ef": L}, settings, space))
        n_base = int(len(training["poses"]) - len(model.training["poses"]))
    if tube is not None and len(tube["poses"]):
        n0 = len(training["poses"])
        training = _append(training, _new_points(tube, settings, space))
        n_tube = int(len(training["poses"]) - n0)
    if n_base or n_tube:  # the data grows several-fold and gathers near the trajectory: a cold refit
        model = _refit(model, training, space, replace(settings, refit_starts=None), kw, {}, executor)
    bar = tqdm(total=settings.rounds, desc="refinement (surrogate runs, EF checks)", disable=not progress,
               unit="round")
    stop_reason = "rounds exhausted" if settings.rounds else "no refinement asked"
    use_figures = settings.figure_tolerance is not None and len(baselines) > 0 and len(baselines) == len(runs)
    for k in range(settings.rounds + 1):
        clock = time.perf_counter()
        results, notes = _simulate_runs(model, runs, progress)
        times = {"simulate": time.perf_counter() - clock}
        clock = time.perf_counter()
        poses = _state_poses(results, settings.samples_per_run)
        if k < len(done) and done[k]["poses"].shape == poses.shape and np.array_equal(done[k]["poses"], poses):
            ef = done[k]["ef"]  # resumed: the same states as before
        else:
            ef = _ef_loads(ef_model, poses)
            done = done[:k] + [{"poses": poses, "ef": ef}]
            _save_store(store, fingerprint, done)
        sur = np.array([model.loads(p) for p in poses]).reshape(-1, 6)
        sd_raw = model.load_sd(poses, sur, calibrated=False) if len(poses) else np.empty((0, 6))
        check = {"poses": poses, "ef": ef, "surrogate": sur, "sd_raw": sd_raw}
        stats = _check_stats({**check, "sd": model.calibrated_sd(sd_raw)})
        times["ef_check"] = time.perf_counter() - clock
        entry = {"round": k, "runs": notes, "n_states": int(len(poses)), "check": stats, "time_s": times}
        rounds.append(entry)
        score = _score(stats, results)
        met = _met(stats, results, settings)
        if use_figures:
            entry["figures"] = _figures(baselines, results)
            met = max(met, entry["figures"]["worst"] / settings.figure_tolerance)
        if best is None or met < best[0]:
            best = (met, k, model, check)
        if met < 1.0:
            stop_reason = f"every load's EF-check RMSE below {settings.tolerance} x the seed bound" + (
                "" if settings.max_tolerance is None else
                f" and its maximum error below {settings.max_tolerance} x the seed's") + (
                "" if not use_figures else
                f", and every seed figure of the runs against their EF baselines below {settings.figure_tolerance} x its bound")
            break
        if k == settings.rounds:
            break
        new = _new_points(check, settings, space)
        if settings.fallback_points and score >= settings.fallback_above:
            states, entry["fallback_run"] = _fallback_states(model, ef_model, runs, settings, space)
            extra = _new_points(states, settings, space)
            entry["n_added_from_fallback"] = int(len(extra["poses"]))
            new = {key: np.concatenate([new[key], extra[key]]) for key in new}
        entry["n_added"] = int(len(new["poses"]))
        if not len(new["poses"]):
            stop_reason = "no loaded state to add"
            break
        training = _append(training, new)
        clock = time.perf_counter()
        # warm only from a model whose runs finished: one whose run diverged came from length
        # scales that are suspect, and a refit started there stayed near them (DM, session 11)
        finished = all(r is not None and r.status == "ok" for r in results)
        model = _refit(model, training, space, settings if finished else replace(settings, refit_starts=None),
                       kw, _calibration_meta(check), executor)
        entry["refit_warm"] = bool(finished and settings.refit_starts is not None)
        times["refit"] = time.perf_counter() - clock
        bar.update(1)
    bar.close()
    # The round whose model checked best (a refit can make the next run worse: on DM, round 1's
    # run was), with its error estimate calibrated on its own check.
    _, chosen_round, model, check = best
    fast = np.array([model.loads_with_sd(p, calibrated=False)[1] for p in check["poses"]]).reshape(-1, 6)
    model.meta = {**model.meta, **_calibration_meta(check, fast)}
    report = {"settings": settings.to_dict(), "rounds": rounds, "stop": stop_reason, "chosen_round": chosen_round,
              "n_baseline_states_added": n_base, "n_tube_points_added": n_tube,
              "n_training_after": int(len(model.training["poses"])), "refine_s": time.perf_counter() - t0,
              "sd_calibration": model.sd_calibration}
    return model, report


def _met(stats: dict, results: list, settings: RefineSettings) -> float:
    """How far a check is from the stop test (< 1: met): the worst of each load's RMSE /
    (tolerance x seed RMSE bound) and, with ``max_tolerance``, max error / (max_tolerance x seed
    max-error bound); inf for a run that did not finish. The round kept is the one lowest in it."""
    worst = _score(stats, results) / settings.tolerance
    if settings.max_tolerance is not None and math.isfinite(worst):
        vals = [stats[n]["max_abs"] / SEED_MAX_BOUND[n] for n in LOAD_NAMES if stats[n]["max_abs"] is not None]
        worst = max(worst, max(vals) / settings.max_tolerance) if vals else math.inf
    return worst


def _score(stats: dict, results: list) -> float:
    """A check's worst RMSE / seed bound over the loads (inf for a run that did not finish or
    an empty check); the refinement stops when it is below the tolerance."""
    if not all(r is not None and r.status == "ok" for r in results):
        return float("inf")
    vals = [stats[n]["rmse"] / SEED_RMSE_BOUND[n] for n in LOAD_NAMES if stats[n]["rmse"] is not None]
    return max(vals) if vals else float("inf")


def _figures(baselines, results: list) -> dict:
    """The seed figures of each surrogate run against its EF baseline (same index):
    {"worst": the largest figure / bound over the runs (inf where a run did not finish),
    "worst_figure": its name, "n_met": figures below their bounds, "of": figures compared}."""
    from kneesim.dynamics.compare import compare

    worst, name, n_met, n_of = 0.0, None, 0, 0
    for b, r in zip(baselines, results):
        if r is None or r.status != "ok":
            return {"worst": math.inf, "worst_figure": "a run did not finish", "n_met": 0, "of": 0}
        ratios = figure_ratios(compare(b, r))
        n_met += sum(v < 1.0 for v in ratios.values())
        n_of += len(ratios)
        k = max(ratios, key=ratios.get)
        if ratios[k] >= worst:
            worst, name = float(ratios[k]), k
    return {"worst": worst, "worst_figure": name, "n_met": int(n_met), "of": int(n_of)}


def _check_stats(check: dict) -> dict:
    """Per load of an EF check {ef, surrogate, sd (m, 6)}: ``rmse``, ``max_abs`` (N or N·mm) of
    EF - surrogate, ``within_2sd`` (fraction of |EF - surrogate| <= 2 sd) and ``z_rms`` (RMS of
    error / sd: 1 for a calibrated estimate); None for an empty check."""
    ok = np.isfinite(check["ef"]).all(axis=1)
    err = check["ef"][ok] - check["surrogate"][ok]
    stats = {}
    for j, name in enumerate(LOAD_NAMES):
        e, s = err[:, j], np.maximum(check["sd"][ok, j], 1e-300)
        stats[name] = {"rmse": float(np.sqrt(np.mean(e * e))) if e.size else None,
                       "max_abs": float(np.max(np.abs(e))) if e.size else None,
                       "within_2sd": float(np.mean(np.abs(e) <= 2.0 * s)) if e.size else None,
                       "z_rms": float(np.sqrt(np.mean((e / s) ** 2))) if e.size else None,
                       "n_through_layer": int(np.count_nonzero(~ok))}
    return stats
