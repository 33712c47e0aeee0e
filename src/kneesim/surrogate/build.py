"""Build a Kriging surrogate contact model from an EF baseline simulation, as the study did.

Steps (every count is a :class:`BuildSettings` field; the study's values are the defaults):

1. Design space: baseline ranges of ``Fy, Tx, xt, zt, yr, zr`` and of every output, from the EF
   dynamic simulation (:class:`DesignSpace`; sampling box = the baseline ranges, ``sample_pad``
   widens it).
2. ``n_candidates`` (5000) Hammersley points in that box, columns in the order
   :data:`SAMPLE_NAMES`. The nested-prefix variant (``hammersley_nested``) is used so that the
   first ``n_initial`` points are themselves spread over the whole box (the classic set's
   first column, k/n, would confine them to the bottom tenth of the Fy range).
3.-4. Static analyses of the first ``n_initial`` (500) points; initial Kriging models of the six
   outputs ``Fx, Fz, Ty, Tz, yt, xr`` as functions of the sample inputs, with the study's trend
   and correlation (``initial_trend`` cubic, ``initial_correlation`` Gaussian; the trend order
   is lowered if there are too few points for it). The initial forward models ``Fy, Tx(pose)``
   are not fitted by default (``fit_initial_forward``): screening does not use them - at a
   candidate they would only reproduce the candidate's own sampled Fy and Tx.
5. Screening: every candidate whose predicted output lies more than ``margin`` (15 %) of its
   baseline range outside that range is discarded (the study kept 675 of 5000). The initial
   points are candidates too; as Kriging interpolates, their prediction is their own result.
6. Static analyses of the kept points not already analysed (kept initial points are reused,
   not rerun), started from the initial models' predicted ``(yt, xr)``; each result is checked
   against the same reasonable design space (the study accepted 622 of 675). Final models on
   the accepted points: ``Fy, Tx`` of the pose and ``Fx, Fz, Ty, Tz, yt, xr`` of the sample
   inputs, each with the (trend, correlation) of lowest leave-one-out RMSE over ``trends`` x
   ``correlations`` (``select_by_cv``). Initial points rejected by the screening are not used,
   as in the study.

Every static analysis is appended to ``OUT/static_store.jsonl`` as it finishes, so a killed
build resumes where it stopped; the Kriging fits are deterministic (seeded), so a resumed
build gives the same model as an uninterrupted one. Static analyses and Kriging fits run on the
given executor (local processes or Dask).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path

import numpy as np

from kneesim.dynamics.result import SimulationResult
from kneesim.surrogate.compiled import DIRECT_OUTPUTS, FORWARD_OUTPUTS, LOAD_OUTPUTS, REFERENCE_OUTPUTS
from kneesim.surrogate.design_space import DesignSpace
from kneesim.surrogate.model import PIPELINES  # the pipelines a model can have
from kneesim.surrogate.refine import RefineSettings, refine_surrogate
from kneesim.surrogate.static import OUTPUT_NAMES, SAMPLE_NAMES, StaticSettings, run_static_batch
from kneesim.surrogate.store import STORE_NAME, StaticStore
from kneesim.versions import package_versions

REPORT_NAME = "build_report.json"
ALL_CORRELATIONS = ("gaussian", "exponential", "matern52")
# Default CV candidates of the final models: the smooth correlations. The exponential kernel's
# interpolant is only C0 (a kink at every training point): in the default study CV picked it
# for Fy (raw pose), and the stiff integrator then needed 1682 steps against 508 for EF; with
# the reference-load pose it ranks last for all eight outputs (LOO table in docs/surrogate.md)
# while costing 1/6 of the fitting time. It stays available: BuildSettings(correlations=...).
SMOOTH_CORRELATIONS = ("gaussian", "matern52")
# The forward models' inputs (the pose, yt and xr possibly reduced): which are sampled directly.
FORWARD_COLUMNS = ("xt", None, "zt", None, "yr", "zr")
# Sizes checked before anything is allocated or run: Hammersley candidates (each kept one costs
# a static analysis, ~20 ms of EF), and the points of one Kriging model, whose fit factorises
# an n x n matrix (0.8 GB at the limit, per fit running at once).
MAX_CANDIDATES = 100_000
MAX_TRAINING_POINTS = 10_000
# BuildSettings fields that change neither which static analyses run nor their start points.
_NOT_IN_FINGERPRINT = ("workers", "chunk_size", "trends", "correlations", "reference_load", "load_ratio_pad",
                       "fit_initial_forward", "refine", "kernel_sharing", "max_fit_points", "reference_tolerance",
                       "noise_bounds", "pipeline", "direct_kernel")
METHODS = ("refined", "seed")
TUBE_STORE = "tube_store.jsonl"
KERNEL_SHARING = ("none", "stage")
# With kernel_sharing="stage", the outputs of one stage of the load pipeline that share one
# kernel (kriging.fit_shared): one kernel vector per stage and call instead of one per output.
# The direct pipeline's six forward models are one group (first: groups are taken in this order
# and never overlap).
DIRECT_GROUP = DIRECT_OUTPUTS
SHARED_GROUPS = (DIRECT_GROUP, FORWARD_OUTPUTS, LOAD_OUTPUTS, REFERENCE_OUTPUTS)
DIRECT_KERNELS = ("stiff", "all")
PIPELINE_CHOICES = ("auto",) + PIPELINES  # BuildSettings.pipeline; "auto": resolve_pipeline
# The seed method (the study's pipeline exactly): every accepted point, no refinement, the
# interpolating Kriging, the two-stage evaluation. BuildSettings fields, as StudySettings.build
# takes them (BuildSettings.for_method, kneesim reproduce --method seed, bench_implants).
SEED_METHOD_FIELDS = {"refine": {"rounds": 0}, "max_fit_points": None, "noise_bounds": None, "pipeline": "two-stage"}
INVERSE_OF_DIRECT = REFERENCE_OUTPUTS  # the direct pipeline's inverse models: the reference-load pose, static starts


@dataclass(frozen=True)
class BuildSettings:
    """Everything that determines a surrogate build (see the module docstring for each step).

    n_candidates: Hammersley points (5000). n_initial: points of the initial stage (500).
    margin: screening margin, fraction of each baseline range (0.15). sample_pad: sampling box
    padding, fraction of each input range per side (0: the study). hammersley_nested: use the
    nested-prefix Hammersley variant. seed: Kriging multi-start seed. trends, correlations: the
    CV candidates of the final models. initial_trend, initial_correlation: the initial models'
    choice (the study's cubic + Gaussian). fit_initial_forward: also fit initial Fy, Tx models.
    n_starts, nugget: Kriging options. noise_bounds: None (default: the final models
    interpolate, as the study's), or (min, max): their nugget is a noise variance estimated by
    maximum likelihood within these bounds, relative to each process variance
    (:class:`kneesim.surrogate.kriging.Kriging`), for EF loads that carry noise of their own
    (what it did on the implant family: docs/surrogate.md, "Noise"). static: :class:`StaticSettings` of the solver.
    reference_load: fit the forward Fy, Tx models on the pose measured from the reference-load
    pose (mid-range Fy and Tx of the baseline; see :mod:`kneesim.surrogate.model`) - True by
    default because raw-pose forward models are ~20x less accurate; False: the raw pose.
    reference_tolerance: the reference-load pose is a smooth change of coordinates, not a
    prediction anyone reads, so its models (``yt``, ``xr`` at the reference load) are the
    inverse ones compressed to the few points that span their kernel
    (:func:`kneesim.surrogate.kriging.compress_shared` at this pivot tolerance; the forward
    models are then fitted on the poses it reduces): a third of every load evaluation before,
    a few percent after (docs/surrogate.md, "Reference stage"). None: the inverse models
    themselves (the form of every build before).
    load_ratio_pad: keep the surrogate's loads physical outside its training data (no load at
    ``Fy <= 0``; loads per unit Fy clipped to the training set's range widened by this fraction
    of it; :func:`kneesim.surrogate.model.load_ratio_box`); None: no such limits.
    refine: :class:`kneesim.surrogate.refine.RefineSettings`: infill rounds at the states the
    surrogate's own simulations of the baseline's runs visit, checked against EF there (when
    ``build_surrogate`` is given those runs; ``rounds=0``: the study's pipeline alone,
    :meth:`for_method` "seed").
    kernel_sharing: "none" (the study: every final model has its own correlation and length
    scales, chosen per output by CV) or "stage": the models of one pipeline stage (``Fy, Tx``;
    ``Fx, Fz, Ty, Tz``; the reference pose's ``yt, xr``) share one correlation and one set of
    length scales (maximum summed likelihood, :func:`kneesim.surrogate.kriging.fit_shared`),
    each with its own trend (chosen per output among ``trends`` by LOO), variance and weights;
    (trend, correlation) of the shared fit chosen by the smallest product of the outputs' LOO
    RMSEs. One kernel vector then serves a stage: 3 per load evaluation instead of 8.
    pipeline: "direct": forward models of all six loads of the (reduced) pose, one Kriging
    stage per load evaluation instead of two (the inverse models then are only yt, xr); or
    "two-stage" (the study's, and the seed method's: Fy, Tx of the pose, then Fx, Fz, Ty, Tz
    of (Fy, Tx, xt, zt, yr, zr)); or "auto" (default, :func:`resolve_pipeline`): direct when
    the build refines (a tube and infill rounds around the baseline's path), two-stage when it
    does not - on a sparse box-filling set alone the direct models' simulations ran away where
    the two-stage ones finished (docs/surrogate.md, "Pipelines").
    direct_kernel: with kernel_sharing "stage", what sets the direct pipeline's one shared
    kernel: "all" (default: the six loads' summed likelihood and LOO score; on DM it chose
    length scales ~20x longer than Fy and Tx alone, and the surrogate cycle took 2555 contact
    evaluations instead of 3822) or "stiff" (Fy and Tx alone, the stiff loads the dynamics
    follow most closely: then they are the two-stage build's forward models on the same data,
    and the four others take their kernel); docs/surrogate.md, "Pipelines".
    max_fit_points: at most this many accepted points enter the final fits - those of lowest
    Hammersley index, a space-filling prefix of the nested design - because a fit costs O(n^3)
    (a flat-on-flat design kept 1870 of 5000 candidates, and its CV fits ran past 10 minutes
    on 2 cores); None: all (the study accepted 622).
    chunk_size: static analyses per executor task. workers: local processes when no executor is
    given (None = all cores); does not change the result.
    """

    n_candidates: int = 5000
    n_initial: int = 500
    margin: float = 0.15
    sample_pad: float = 0.0
    hammersley_nested: bool = True
    seed: int = 0
    trends: tuple = (0, 1, 2, 3)
    correlations: tuple = SMOOTH_CORRELATIONS
    initial_trend: int = 3
    initial_correlation: str = "gaussian"
    fit_initial_forward: bool = False
    n_starts: int = 4
    nugget: float = 1e-10
    noise_bounds: tuple | None = None
    reference_load: bool = True
    load_ratio_pad: float | None = 0.1
    static: StaticSettings = field(default_factory=StaticSettings)
    refine: RefineSettings = field(default_factory=RefineSettings)
    max_fit_points: int | None = 1200
    reference_tolerance: float | None = 1e-4
    kernel_sharing: str = "stage"
    pipeline: str = "auto"
    direct_kernel: str = "all"
    chunk_size: int = 4
    workers: int | None = None

    def __post_init__(self):
        if isinstance(self.static, dict):
            object.__setattr__(self, "static", StaticSettings(**self.static))
        if isinstance(self.refine, dict):
            object.__setattr__(self, "refine", RefineSettings(**self.refine))
        if self.max_fit_points is not None and (int(self.max_fit_points) != self.max_fit_points or self.max_fit_points < 2):
            raise ValueError(f"BuildSettings.max_fit_points must be an integer >= 2 or None, got {self.max_fit_points!r}")
        object.__setattr__(self, "trends", tuple(int(t) for t in self.trends))
        if self.noise_bounds is not None:
            nb = tuple(float(v) for v in self.noise_bounds)
            if len(nb) != 2 or not (0.0 < nb[0] < nb[1] < 1.0):
                raise ValueError(f"BuildSettings.noise_bounds must be None or (min, max) with 0 < min < max < 1, "
                                 f"got {self.noise_bounds!r}")
            object.__setattr__(self, "noise_bounds", nb)
        object.__setattr__(self, "correlations", tuple(str(c) for c in self.correlations))
        if not (1 <= self.n_initial <= self.n_candidates):
            raise ValueError(f"BuildSettings: need 1 <= n_initial ({self.n_initial}) <= n_candidates ({self.n_candidates})")
        if self.n_candidates > MAX_CANDIDATES:
            raise ValueError(f"BuildSettings: n_candidates {self.n_candidates} is more than the limit of "
                             f"{MAX_CANDIDATES} (the study used 5000)")
        if self.n_initial > MAX_TRAINING_POINTS:
            raise ValueError(f"BuildSettings: n_initial {self.n_initial} is more than the limit of "
                             f"{MAX_TRAINING_POINTS} points per Kriging model (the study used 500)")
        if self.load_ratio_pad is not None and not (np.isfinite(self.load_ratio_pad) and self.load_ratio_pad >= 0):
            raise ValueError(f"BuildSettings.load_ratio_pad must be >= 0 or None, got {self.load_ratio_pad!r}")
        if self.reference_tolerance is not None and not (0.0 < self.reference_tolerance < 1.0):
            raise ValueError(f"BuildSettings.reference_tolerance must be in (0, 1) or None, got "
                             f"{self.reference_tolerance!r}")
        if not (np.isfinite(self.margin) and self.margin >= 0):
            raise ValueError(f"BuildSettings.margin must be >= 0, got {self.margin!r}")
        bad = [t for t in self.trends if t not in (0, 1, 2, 3)]
        if bad or not self.trends:
            raise ValueError(f"BuildSettings.trends must be a non-empty subset of 0..3, got {self.trends}")
        if self.direct_kernel not in DIRECT_KERNELS:
            raise ValueError(f"BuildSettings.direct_kernel must be one of {DIRECT_KERNELS}, got {self.direct_kernel!r}")
        if self.pipeline not in PIPELINE_CHOICES:
            raise ValueError(f"BuildSettings.pipeline must be one of {PIPELINE_CHOICES}, got {self.pipeline!r}")
        if self.kernel_sharing not in KERNEL_SHARING:
            raise ValueError(f"BuildSettings.kernel_sharing must be one of {KERNEL_SHARING}, got {self.kernel_sharing!r}")
        bad = [c for c in self.correlations + (self.initial_correlation,) if c not in ALL_CORRELATIONS]
        if bad or not self.correlations:
            raise ValueError(f"BuildSettings: unknown correlation(s) {bad}; choose from {ALL_CORRELATIONS}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["trends"], d["correlations"] = list(self.trends), list(self.correlations)
        d["noise_bounds"] = None if self.noise_bounds is None else list(self.noise_bounds)
        return d

    @classmethod
    def for_method(cls, method: str, **fields_) -> "BuildSettings":
        """Settings of a build method: "refined" (the default: the study's pipeline, then
        infill rounds where the surrogate's simulations go) or "seed" (the study's pipeline
        exactly: every accepted point, no refinement)."""
        if method not in METHODS:
            raise ValueError(f"unknown surrogate build method {method!r}; choose from {METHODS}")
        if method == "seed":  # every accepted point, no refinement
            seed = SEED_METHOD_FIELDS
            fields_["refine"] = {**RefineSettings().to_dict(), **(fields_.get("refine") or {}), **seed["refine"]}
            fields_.setdefault("max_fit_points", seed["max_fit_points"])
            fields_.setdefault("noise_bounds", seed["noise_bounds"])
            fields_["pipeline"] = seed["pipeline"]
        return cls(**fields_)

    @classmethod
    def from_dict(cls, d: dict) -> "BuildSettings":
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"BuildSettings: unknown field(s) {unknown}")
        return cls(**d)


def resolve_pipeline(settings: BuildSettings, refines: bool) -> str:
    """The pipeline a build with ``settings`` makes: ``settings.pipeline``, or for "auto"
    "direct" if the build refines (``refines``: baseline runs given and ``refine.rounds > 0``),
    else "two-stage"."""
    if settings.pipeline != "auto":
        return settings.pipeline
    return "direct" if refines else "two-stage"


def describe_source(source) -> dict:
    """JSON-able description of a contact source (recorded in the model, used in the store's
    fingerprint): a ContactSpec's dict, a dataclass model's fields, else its type name."""
    from kneesim.contact.spec import ContactSpec

    if isinstance(source, ContactSpec):
        return {"kind": "ef", "spec": source.to_dict()}
    if is_dataclass(source) and not isinstance(source, type):
        return {"kind": type(source).__module__ + "." + type(source).__qualname__, "params": asdict(source)}
    return {"kind": getattr(source, "__qualname__", type(source).__qualname__)}


def candidates(space: DesignSpace, settings: BuildSettings) -> np.ndarray:
    """The (n_candidates, 6) Hammersley design [Fy N, Tx N·mm, xt mm, zt mm, yr deg, zr deg]."""
    from kneesim.surrogate.hammersley import hammersley, scale_to_box

    lo, hi = space.sample_box
    u = hammersley(settings.n_candidates, len(SAMPLE_NAMES), nested=settings.hammersley_nested)
    return scale_to_box(u, lo, hi)


def _fit_pair(X, y, trend: int, correlation: str, kw: dict):
    """Worker task: fit one (trend, correlation) pair; (Kriging dict or None, CV row)."""
    from kneesim.surrogate.kriging import n_trend_terms, select_by_cv

    row = {"trend": int(trend), "correlation": correlation}
    if X.shape[0] <= n_trend_terms(X.shape[1], trend):
        row["skipped"] = f"n = {X.shape[0]} <= {n_trend_terms(X.shape[1], trend)} trend terms"
        return None, row
    model, table = select_by_cv(X, y, trends=(trend,), correlations=(correlation,), **kw)
    return model.to_dict(), table[0]


def _fit_group(X, Y, trend: int, correlation: str, trends, continuations, kw: dict, lead=None):
    """Worker task: one shared fit of a stage's outputs (``kriging.fit_shared``, ``lead`` its
    outputs that set the kernel); (Kriging dicts or None, CV rows)."""
    from kneesim.surrogate.kriging import fit_shared, n_trend_terms

    if X.shape[0] <= n_trend_terms(X.shape[1], trend):
        row = {"trend": int(trend), "correlation": correlation, "shared_trend": int(trend),
               "skipped": f"n = {X.shape[0]} <= {n_trend_terms(X.shape[1], trend)} trend terms"}
        return None, [dict(row) for _ in range(Y.shape[1])]
    models, rows = fit_shared(X, Y, trend, correlation, trends=trends, continuations=continuations, lead=lead, **kw)
    return [m.to_dict() for m in models], rows


def _fit_shared_outputs(jobs: dict, pairs, trends, executor, kw: dict, progress: bool, desc: str,
                        leads: dict | None = None):
    """As :func:`_fit_outputs`, for ``kernel_sharing="stage"``: the outputs of each of
    :data:`SHARED_GROUPS` present in ``jobs`` (same X and options but ``continuation``) fitted
    together per (trend, correlation) pair; the pair with the smallest sum of log LOO RMSEs
    wins (ties: first pair). ``leads`` {group: k}: only the group's first k outputs set its
    kernel and are scored. Outputs in no group are fitted alone."""
    import math

    from tqdm.auto import tqdm

    from kneesim.surrogate.kriging import Kriging

    groups: list = []
    for g in SHARED_GROUPS:  # the first group that fits takes its outputs
        if all(n in jobs for n in g) and not any(n in h for h in groups for n in g):
            groups.append(g)
    alone = {n: job for n, job in jobs.items() if not any(n in g for g in groups)}
    models, tables, chosen = _fit_outputs(alone, pairs, executor, kw, progress, desc) if alone else ({}, {}, {})
    futs = {}
    for g in groups:
        X = jobs[g[0]][0]
        Y = np.column_stack([jobs[n][1] for n in g])
        options = {k: v for k, v in jobs[g[0]][2].items() if k != "continuation"}
        conts = [jobs[n][2].get("continuation") for n in g]
        lead = (leads or {}).get(g)
        for t, c in pairs:
            futs[(g, t, c)] = executor.submit(_fit_group, X, Y, t, c, trends, conts, {**kw, **options}, lead)
    done = {}
    with tqdm(total=len(futs), desc=desc + " (shared)", disable=not progress or not futs, unit="fit") as bar:
        for key, fut in futs.items():  # collected in submission order: deterministic
            done[key] = fut.result()
            bar.update(1)
    for g in groups:
        best = None
        for t, c in pairs:
            dicts, rows = done[(g, t, c)]
            for name, row in zip(g, rows):
                tables.setdefault(name, []).append(row)
            if dicts is None:
                continue
            score = sum(math.log(max(r["loo_rmse"], 1e-300)) for r in rows[: (leads or {}).get(g) or len(rows)])
            if best is None or score < best[0]:
                best = (score, dicts, rows)
        if best is None:
            raise ValueError(f"no shared Kriging model of {g} could be fitted: {[tables[n] for n in g]}")
        for name, d, row in zip(g, best[1], best[2]):
            models[name] = Kriging.from_dict(d)
            chosen[name] = {**{k: row[k] for k in ("trend", "correlation", "loo_rmse", "shared_trend", "shared_lead")},
                            "shared_with": list(g)}
    return models, tables, chosen


def reference_models(inverse: dict, tolerance: float | None) -> dict | None:
    """The reference-stage models {"yt", "xr"} from the fitted inverse ones
    (``BuildSettings.reference_tolerance``): compressed together where they share one kernel,
    each alone otherwise; None (tolerance None): the inverse models serve."""
    if tolerance is None:
        return None
    from kneesim.surrogate.kriging import compress_shared
    from kneesim.surrogate.kriging_packed import shares_kernel

    yt, xr = inverse["yt"], inverse["xr"]
    if shares_kernel(yt, xr):
        yt, xr = compress_shared([yt, xr], tolerance)
    else:
        yt, xr = compress_shared([yt], tolerance)[0], compress_shared([xr], tolerance)[0]
    return {"yt": yt, "xr": xr}


def _input_box(X: np.ndarray, space: DesignSpace, columns) -> tuple[np.ndarray, np.ndarray]:
    """The Kriging input box of training inputs X (n, d): for the columns named in ``columns``
    (None: not sampled directly, e.g. the reduced yt, xr of the forward models) the data's own
    range; for sampled ones the sampling box joined with the data's range (achieved loads may
    pass the sampled ones by the solver tolerance). Boxing the models to the sampling box - the
    baseline's ranges - keeps a simulation that follows the baseline inside the box, where the
    models need no continuation (docs/surrogate.md); in the default study 14 % of the queries
    lay between the data's range and the sampling box before."""
    lower, upper = X.min(axis=0).copy(), X.max(axis=0).copy()
    box_lo, box_hi = space.sample_box
    for j, name in enumerate(columns):
        if name is not None:
            k = SAMPLE_NAMES.index(name)
            lower[j], upper[j] = min(lower[j], box_lo[k]), max(upper[j], box_hi[k])
    return lower, upper


def _stiff_continuation(X: np.ndarray, y: np.ndarray, column: int) -> tuple:
    """Kriging ``continuation`` of a forward model past its data: along its stiff input
    ``column`` (Fy: yt, Tx: xr) linear and at least as steep as the data's least-squares linear
    stiffness (Fy falls as the femur rises, by at least the mean N/mm of the training set);
    along the others constant. A surrogate queried far outside its data then still unloads as
    the femur lifts and restores as it tilts, and nothing else extrapolates: on the real implant
    a free continuation raised Fy to 16 kN as the femur flew off, and a merely sign-limited one
    held 500 N (more than the applied load) on a femur 40 mm above the insert."""
    A = np.column_stack([np.ones(len(X)), X])
    coef = np.linalg.lstsq(A, y, rcond=None)[0][1:]
    out: list = ["constant"] * X.shape[1]
    out[column] = float(coef[column])
    return tuple(out)


def _forward_jobs(poses: np.ndarray, loads: np.ndarray, space: DesignSpace, direct: bool = False) -> dict:
    """Fit jobs of the forward models Fy, Tx of the (reduced) pose (``direct``: and Fx, Fz, Ty,
    Tz): boxed as :func:`_input_box`; Fy, Tx continued as :func:`_stiff_continuation` (stiff
    input: yt, xr), the others linearly (as the inverse models: the load-ratio box bounds them
    by Fy outside the data)."""
    bounds = _input_box(poses, space, FORWARD_COLUMNS)
    jobs = {name: (poses, loads[:, col],
                   {"bounds": bounds, "continuation": _stiff_continuation(poses, loads[:, col], stiff)})
            for name, col, stiff in (("Fy", 1, 1), ("Tx", 3, 3))}
    if direct:
        jobs.update({name: (poses, loads[:, col], {"bounds": bounds})
                     for name, col in (("Fx", 0), ("Fz", 2), ("Ty", 4), ("Tz", 5))})
    return jobs


def _inverse_jobs(tr: dict, space: DesignSpace, names=OUTPUT_NAMES) -> dict:
    """Fit jobs of the inverse models ``names`` (of OUTPUT_NAMES: functions of the sample
    inputs), boxed as :func:`_input_box`; ``tr``: :func:`_training`."""
    options = {"bounds": _input_box(tr["inputs"], space, SAMPLE_NAMES)}
    return {name: (tr["inputs"], tr["outputs"][:, j], options) for j, name in enumerate(OUTPUT_NAMES)
            if name in names}


def _fit_outputs(jobs: dict, pairs, executor, kw: dict, progress: bool, desc: str):
    """Fit each output of ``jobs`` {name: (X, y, options)} over ``pairs``; ``options``: extra
    Kriging keywords (bounds, continuation). Pick the lowest LOO RMSE (ties: first pair).
    Returns ({name: Kriging}, {name: table}, {name: chosen row})."""
    from tqdm.auto import tqdm

    from kneesim.surrogate.kriging import Kriging

    futs = {(name, t, c): executor.submit(_fit_pair, X, y, t, c, {**kw, **options})
            for name, (X, y, options) in jobs.items() for t, c in pairs}
    done = {}
    with tqdm(total=len(futs), desc=desc, disable=not progress, unit="fit") as bar:
        for key, fut in futs.items():  # collected in submission order: deterministic
            done[key] = fut.result()
            bar.update(1)
    models, tables, chosen = {}, {}, {}
    for name in jobs:
        rows, best = [], None
        for t, c in pairs:
            d, row = done[(name, t, c)]
            rows.append(row)
            if d is not None and (best is None or row["loo_rmse"] < best[1]["loo_rmse"]):
                best = (d, row)
        if best is None:
            raise ValueError(f"no Kriging model of {name} could be fitted: {rows}")
        models[name] = Kriging.from_dict(best[0])
        tables[name] = rows
        chosen[name] = {k: best[1][k] for k in ("trend", "correlation", "loo_rmse")}
    return models, tables, chosen


def _training(results: dict, idx) -> dict:
    idx = np.asarray(sorted(int(i) for i in idx), dtype=np.int64)
    rs = [results[int(i)] for i in idx]
    poses = np.array([r.pose for r in rs]).reshape(-1, 6)
    loads = np.array([r.loads for r in rs]).reshape(-1, 6)
    # Inverse-model inputs: the achieved Fy, Tx (within the solver tolerance of the targets).
    inputs = np.array([r.inputs for r in rs]).reshape(-1, 6).copy()
    inputs[:, 0], inputs[:, 1] = loads[:, 1], loads[:, 3]
    outputs = np.array([r.outputs for r in rs]).reshape(-1, 6)
    return {"indices": idx, "inputs": inputs, "poses": poses, "loads": loads, "outputs": outputs}


def build_surrogate(baseline, contact, out_dir, settings: BuildSettings = BuildSettings(), executor=None,
                    progress: bool = True, runs=None):
    """Build (or resume building) the surrogate of ``contact`` over the baseline's design space.

    baseline: :class:`kneesim.dynamics.result.SimulationResult` of an EF dynamic simulation, or a
    sequence of them (the design space spans them all, :meth:`DesignSpace.from_results`; the
    first one's static start is recorded for the model's simulations).
    contact: a :class:`kneesim.contact.spec.ContactSpec` (EF model rebuilt in each worker), a
    picklable contact model, or a picklable zero-argument factory.
    out_dir: the model directory; gets model.json, arrays.npz, build_report.json and the
    static-analysis store. executor: a concurrent.futures Executor (None: ``make_executor
    (settings.workers)``). runs: keyword arguments of :func:`kneesim.dynamics.simulate.simulate`
    (profile, restraint, solver settings) of the baseline simulation(s), one dict per run: the
    refinement (``settings.refine``) simulates them with the surrogate and checks it against
    the EF model at the states they visit; None: no refinement (the report says so).
    Returns (SurrogateContactModel, report dict).
    """
    from kneesim.surrogate.executors import make_executor

    baselines = [baseline] if isinstance(baseline, SimulationResult) else list(baseline)
    for k, b in enumerate(baselines):
        if b.status != "ok":
            raise ValueError(f"baseline simulation {k} did not finish (status {b.status!r}: {b.message}); "
                             "a surrogate is built from complete EF runs")
    if executor is None:
        with make_executor(settings.workers) as ex:
            return build_surrogate(baselines, contact, out_dir, settings, ex, progress, runs)

    from kneesim.surrogate.kriging import n_trend_terms
    from kneesim.surrogate.model import SurrogateContactModel, load_ratio_box, reduce_poses, save_surrogate

    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    baseline = baselines[0]
    space = DesignSpace.from_results(baselines, pad=settings.sample_pad)
    cand = candidates(space, settings)
    source_desc = describe_source(contact)
    # The store holds static analyses: settings that only change the final fits (not which
    # analyses run, nor where they start) stay out of its fingerprint, so a build that changes
    # them alone reuses every analysis.
    result_settings = {k: v for k, v in settings.to_dict().items() if k not in _NOT_IN_FINGERPRINT}
    fingerprint = hashlib.sha256(json.dumps(
        {"contact": source_desc, "design_space": space.to_dict(), "settings": result_settings,
         "candidates": hashlib.sha256(cand.tobytes()).hexdigest()}, sort_keys=True).encode()).hexdigest()
    kw = {"n_starts": settings.n_starts, "seed": settings.seed, "nugget": settings.nugget}
    guess0 = np.array([np.mean(space.ranges["yt"]), np.mean(space.ranges["xr"])])
    static_s = 0.0
    with StaticStore(out_dir / STORE_NAME, fingerprint) as store:
        n_resumed = len(store.done)
        # Stage 1: the first n_initial points.
        init_idx = np.arange(settings.n_initial)
        t = time.perf_counter()
        results = run_static_batch(contact, cand[init_idx], init_idx, store, executor,
                                   guesses=np.tile(guess0, (len(init_idx), 1)), stage="initial",
                                   settings=settings.static, chunk_size=settings.chunk_size,
                                   progress=progress, desc="static analyses (initial)")
        static_s += time.perf_counter() - t
        ok_init = [i for i in init_idx if results[int(i)].ok]
        if len(ok_init) < 2:
            raise RuntimeError(f"only {len(ok_init)} of {settings.n_initial} initial static analyses succeeded; "
                               f"reasons: {_reasons(results)}")
        tr = _training(results, ok_init)
        trend = settings.initial_trend
        while trend > 0 and len(ok_init) <= n_trend_terms(6, trend):
            trend -= 1
        jobs = _inverse_jobs(tr, space)
        if settings.fit_initial_forward:
            jobs.update(_forward_jobs(tr["poses"], tr["loads"], space))
        init_models, _, _ = _fit_outputs(jobs, [(trend, settings.initial_correlation)], executor, kw,
                                         progress, "Kriging fits (initial)")
        # Screening of all candidates with the initial inverse models.
        pred = np.column_stack([init_models[n].predict(cand) for n in OUTPUT_NAMES])
        kept = ~space.outside_margin(OUTPUT_NAMES, pred, settings.margin)
        kept_idx = np.flatnonzero(kept)
        if kept_idx.size > MAX_TRAINING_POINTS:
            raise ValueError(f"the screening kept {kept_idx.size} of {settings.n_candidates} candidates, more than "
                             f"the limit of {MAX_TRAINING_POINTS} points per Kriging model; use fewer candidates")
        # Stage 2: static analyses of the kept points (those already done are reused).
        t = time.perf_counter()
        results.update(run_static_batch(contact, cand[kept_idx], kept_idx, store, executor,
                                        guesses=pred[kept_idx][:, 4:6], stage="final",
                                        settings=settings.static, chunk_size=settings.chunk_size,
                                        progress=progress, desc="static analyses (screened)"))
        static_s += time.perf_counter() - t
        all_done = {i: r for i, (_, r) in store.done.items()}
    ok_kept = [i for i in kept_idx if results[int(i)].ok]
    outs = np.array([results[int(i)].outputs for i in ok_kept]).reshape(-1, 6)
    in_rds = ~space.outside_margin(OUTPUT_NAMES, outs, settings.margin)
    accepted = [i for i, good in zip(ok_kept, in_rds) if good]
    if len(accepted) < 2:
        raise RuntimeError(f"only {len(accepted)} points accepted after screening; reasons: {_reasons(results)}")
    n_accepted = len(accepted)
    if settings.max_fit_points is not None and n_accepted > settings.max_fit_points:
        # the accepted points of lowest Hammersley index: the nested design's prefix, so still
        # spread over the box (kept ones are sorted by index already)
        accepted = sorted(int(i) for i in accepted)[: settings.max_fit_points]
    tr = _training(results, accepted)
    pairs = [(t, c) for c in settings.correlations for t in settings.trends]
    # Inverse models first: their yt, xr give the reference-load pose the forward models use.
    if settings.kernel_sharing == "stage":
        leads = {DIRECT_GROUP: len(FORWARD_OUTPUTS)} if settings.direct_kernel == "stiff" else None

        def final_fit(jobs, pairs, executor, kw, progress, desc):
            return _fit_shared_outputs(jobs, pairs, settings.trends, executor, kw, progress, desc, leads)
    else:
        final_fit = _fit_outputs
    pipeline = resolve_pipeline(settings, bool(runs) and settings.refine.rounds > 0)
    direct = pipeline == "direct"
    jobs = _inverse_jobs(tr, space, INVERSE_OF_DIRECT if direct else OUTPUT_NAMES)
    kw = {**kw, "noise_bounds": settings.noise_bounds}  # the final models (the initial ones are the study's)
    models, cv_table, chosen = final_fit(jobs, pairs, executor, kw, progress, "Kriging fits (final inverse, CV)")
    reference, ref_models = None, None
    if settings.reference_load:
        reference = (float(np.mean(space.ranges["Fy"])), float(np.mean(space.ranges["Tx"])))
        ref_models = reference_models(models, settings.reference_tolerance)
    reduced = reduce_poses(tr["poses"], ref_models or models, reference)
    jobs = _forward_jobs(reduced, tr["loads"], space, direct)
    fwd, fwd_table, fwd_chosen = final_fit(jobs, pairs, executor, kw, progress, "Kriging fits (final forward, CV)")
    models.update(fwd)
    cv_table = {**fwd_table, **cv_table}
    chosen = {**fwd_chosen, **chosen}
    meta = {
        "build_settings": settings.to_dict(), "design_space": space.to_dict(),
        "contact": source_desc["spec"] if source_desc["kind"] == "ef" else None, "contact_source": source_desc,
        # Timings stay out of the model file (build_report.json has them): same build, same file.
        "cv_table": {n: [{k: v for k, v in row.items() if k != "fit_s"} for row in rows] for n, rows in cv_table.items()},
        "chosen": chosen,
        # where simulations with this surrogate start their static-equilibrium search
        "baseline_equilibrium_machine_q": (baseline.settings or {}).get("equilibrium_machine_q"),
    }
    training = {k: tr[k] for k in ("indices", "inputs", "poses", "loads")}
    ratios = None if settings.load_ratio_pad is None else load_ratio_box(tr["loads"], settings.load_ratio_pad)
    model = SurrogateContactModel({n: fwd[n] for n in jobs},
                                  {n: models[n] for n in OUTPUT_NAMES if n not in fwd}, meta, training,
                                  reference_load=reference, load_ratio_box=ratios, reference=ref_models)
    refinement = {"stop": "not run: no baseline runs given to simulate", "rounds": []}
    if runs and settings.refine.rounds > 0:
        from kneesim.surrogate.executors import resolve_model

        tube = _tube(baselines, contact, space, settings, out_dir, executor, fingerprint, progress)
        model, refinement = refine_surrogate(model, resolve_model(contact), list(runs), space, settings.refine,
                                             out_dir, kw, runs_key=_runs_key(runs), progress=progress,
                                             baselines=baselines, executor=executor, tube=tube)
        refinement["n_tube_analyses"] = int(len(tube["all"]))
        refinement["n_tube_failed"] = int(sum(not r.ok for r in tube["all"]))
    elif settings.refine.rounds == 0:
        refinement["stop"] = "not asked (rounds = 0: the study's pipeline)"
    save_surrogate(model, out_dir)
    failed = [r for r in all_done.values() if not r.ok]
    report = {
        "n_candidates": settings.n_candidates, "n_initial": settings.n_initial,
        "n_initial_ok": len(ok_init), "initial_trend": trend, "initial_correlation": settings.initial_correlation,
        "n_screened_kept": int(len(kept_idx)),
        "n_kept_from_initial": int(np.count_nonzero(kept_idx < settings.n_initial)),
        "n_static_analyses": len(all_done), "n_resumed_from_store": n_resumed,
        "n_rejected_rds": int(np.count_nonzero(~in_rds)),
        "n_failed_kept": int(len(kept_idx) - len(ok_kept)),
        "n_accepted": n_accepted, "n_fitted": len(accepted), "n_failed": len(failed),
        "failed_by_reason": _reasons(all_done),
        "cv_table": cv_table, "chosen": chosen, "pipeline": model.pipeline, "refinement": refinement,
        "n_training": int(len(model.training["poses"])),
        "build_s": time.perf_counter() - t0, "static_analyses_s": static_s,
        "mean_evaluations_per_analysis": float(np.mean([r.n_evaluations for r in all_done.values()])),
        "settings": settings.to_dict(), "design_space": space.to_dict(), "contact": source_desc,
        "versions": package_versions(),
    }
    tmp = out_dir / (REPORT_NAME + ".tmp")  # written whole, then renamed: never half a report
    tmp.write_text(json.dumps(report, indent=1, allow_nan=True))
    os.replace(tmp, out_dir / REPORT_NAME)
    return model, report


def _tube(baselines, contact, space, settings: BuildSettings, out_dir: Path, executor, fingerprint: str,
          progress: bool) -> dict:
    """The refinement's tube of static analyses around the baselines (``refine.tube_*``), run
    on ``executor`` into their own resumable store (``OUT/tube_store.jsonl``, fingerprinted by
    the build and the tube's inputs): {"poses", "ef" (loads)} of the solved ones, "all" results."""
    from kneesim.surrogate.refine import tube_inputs

    inputs, guesses = tube_inputs(baselines, space, settings.refine)
    key = hashlib.sha256((fingerprint + hashlib.sha256(inputs.tobytes()).hexdigest()).encode()).hexdigest()
    with StaticStore(out_dir / TUBE_STORE, key) as store:
        results = run_static_batch(contact, inputs, np.arange(len(inputs)), store, executor, guesses=guesses,
                                   stage="tube", settings=settings.static, chunk_size=settings.chunk_size,
                                   progress=progress, desc="static analyses (tube around the baseline)")
    ok = [results[i] for i in range(len(inputs)) if results[i].ok]
    return {"poses": np.array([r.pose for r in ok]).reshape(-1, 6), "ef": np.array([r.loads for r in ok]).reshape(-1, 6),
            "all": list(results.values())}


def _runs_key(runs) -> str:
    """A stable text of the refinement runs' settings (the resume store's fingerprint)."""
    def describe(v):
        if isinstance(v, np.ndarray):
            return hashlib.sha256(np.ascontiguousarray(v).tobytes()).hexdigest()
        if is_dataclass(v) and not isinstance(v, type):
            return {f.name: describe(getattr(v, f.name)) for f in fields(v)}
        if isinstance(v, dict):
            return {str(k): describe(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [describe(x) for x in v]
        return v if isinstance(v, (int, float, str, bool, type(None))) else repr(v)

    return json.dumps([describe(dict(run)) for run in runs], sort_keys=True)


def _reasons(results: dict) -> dict:
    out: dict[str, int] = {}
    for r in results.values():
        if not r.ok:
            out[r.reason] = out.get(r.reason, 0) + 1
    return out
