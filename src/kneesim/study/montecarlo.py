"""Monte Carlo and sensitivity studies: thousands of simulations with the surrogate.

``run_montecarlo(out_dir, settings, model=None)`` runs one study into a folder:

1. The design (:mod:`kneesim.study.sampling`): ``settings.n`` samples of the varied inputs
   (:mod:`kneesim.study.variables`), deterministic for ``settings.seed``.
2. The model. ``model=None``: a surrogate whose design space spans the variation is built here
   (and reused on a re-run): EF baselines at the centre and the extremes of the variation
   (:func:`kneesim.study.sampling.baseline_plan`), as Lin et al. built theirs from 11 EF
   simulations with large variations, then :func:`kneesim.surrogate.build.build_surrogate` over
   the union of their ranges. ``model`` a path: that surrogate; the study checks (by running the
   plan's points with it) whether the variation leaves its design space, and warns. ``model``
   any other picklable contact model (e.g. the closed-form one in tests): used as it is.
3. The EF simulation at the centre of the variation (the nominal curve of envelopes.png).
4. The simulations, in chunks of samples per task on local processes or a Dask cluster
   (``kneesim.surrogate.executors``). A worker loads the model and the base profile once (per
   process, cached), then runs its chunk; each finished chunk is written to ``chunks/`` at once
   (temporary file, then rename), so an interrupted study continues from the finished chunks.
   A sample that fails (no static start, divergence) is recorded with its reason.
   With ``settings.wear``, each successful sample's wear rate is computed there too: the
   Archard wear of one cycle on the unworn insert (:func:`kneesim.study.archard.cycle_wear`, the
   wear study's), the EF model of ``settings.contact`` (built once per process) evaluated at
   ``wear_samples`` of the sample's poses relative to the insert (what the contact model saw).
5. ``ef_check`` samples re-run with EF and compared with the surrogate's (RMSE per column; and
   the wear rate of the EF run's motion beside the sample's, with ``wear``).
6. The outputs, each written complete or not at all: samples.csv, trajectories.npz,
   summary.json, envelopes.png, sensitivity.png (docs/montecarlo.md).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kneesim.contact.spec import ContactSpec
from kneesim.study.archard import DEFAULT_WEAR_COEFFICIENT_MM3_PER_NM, WEAR_COEFFICIENT_SOURCE, wear_rate_mm3_per_Mc
from kneesim.study.cycle_summary import OUTPUT_NAMES, TABLE_COLUMNS, summarize, trajectory_table
from kneesim.study.sampling import SAMPLINGS, baseline_plan, n_simulations, sample
from kneesim.geometry.pose import POSE_COLUMNS
from kneesim.study.variables import VARIABLES, check_variations, mounts_insert, sample_setup

FORMAT = "kneesim.montecarlo"
FORMAT_VERSION = 1
STUDY_JSON = "study.json"
CHUNKS, BASELINES, MODEL_DIR, EF_CHECK = "chunks", "ef_baselines", "surrogate_model", "ef_check"
OUTPUT_FILES = ("samples.csv", "trajectories.npz", "summary.json", "envelopes.png", "sensitivity.png")
SIMULATION_KEYS = ("rtol", "samples_per_cycle", "solver", "max_step_s", "jac_theta")
# a plan point's trajectory may leave the model's design space by this fraction of a channel's
# width, or by the seed's maximum-error bound of the channel's unit if larger, before the study
# warns: a surrogate simulation strays from its EF baseline by up to its own error
DESIGN_SPACE_TOLERANCE = 0.02
WEAR_OUTPUT = "wear_rate_mm3_per_Mc"
# poses per cycle at which a sample's wear is evaluated: every second of the default 201 samples;
# on the built-in implant the rate is 0.5 % below that of 401 poses there, 0.05 % with 201
# (docs/montecarlo.md)
DEFAULT_WEAR_SAMPLES = 101


class MonteCarloError(RuntimeError):
    """A study that cannot run as asked; the message names the setting and the likely fix."""


@dataclass(frozen=True)
class MonteCarloSettings:
    """Everything that defines a study (parallelism and chunking excluded: they do not change
    results).

    variations: :class:`kneesim.study.variables.Variation` s. n: samples requested (``sobol``
    rounds down to a multiple of D + 2). seed: of the design. sampling: ``sobol`` | ``lhs`` |
    ``random``. contact: the EF model (a ContactSpec; or a picklable contact model, for tests)
    of the baselines, the nominal curve, the EF check and the wear. profile_csv: a load-profile
    CSV or None (the built-in ISO 14243-1-like approximation). restraint: preset name.
    simulation: keywords of :func:`kneesim.dynamics.simulate.simulate` (``SIMULATION_KEYS``).
    build: fields of :class:`kneesim.surrogate.build.BuildSettings` for a surrogate built here.
    ef_check: samples re-run with EF. wear: add each sample's wear rate (``WEAR_OUTPUT``, mm^3
    per million cycles; ``contact`` must then be an EF model). wear_samples: poses per cycle at
    which it is evaluated (>= 2; all of the cycle's if it has fewer). wear_coefficient_mm3_per_Nm:
    Archard k (mm^3/(N m)).
    """

    variations: tuple
    n: int = 1000
    seed: int = 0
    sampling: str = "sobol"
    contact: object = field(default_factory=ContactSpec)
    profile_csv: str | None = None
    restraint: str = "iso2009"
    simulation: dict = field(default_factory=dict)
    build: dict = field(default_factory=dict)
    ef_check: int = 0
    wear: bool = False
    wear_samples: int = DEFAULT_WEAR_SAMPLES
    wear_coefficient_mm3_per_Nm: float = DEFAULT_WEAR_COEFFICIENT_MM3_PER_NM

    def __post_init__(self):
        try:
            object.__setattr__(self, "variations", check_variations(self.variations))
        except ValueError as exc:
            raise MonteCarloError(str(exc)) from None
        if self.sampling not in SAMPLINGS:
            raise MonteCarloError(f"sampling must be one of {', '.join(SAMPLINGS)}, got {self.sampling!r}")
        if not (isinstance(self.n, int) and self.n >= 1):
            raise MonteCarloError(f"n must be an integer >= 1, got {self.n!r}")
        if not (isinstance(self.ef_check, int) and self.ef_check >= 0):
            raise MonteCarloError(f"ef_check must be an integer >= 0, got {self.ef_check!r}")
        if not isinstance(self.wear, bool):
            raise MonteCarloError(f"wear must be True or False, got {self.wear!r}")
        if not (isinstance(self.wear_samples, int) and self.wear_samples >= 2):
            raise MonteCarloError(f"wear_samples must be an integer >= 2 (poses per cycle), got {self.wear_samples!r}")
        k = self.wear_coefficient_mm3_per_Nm
        if not (isinstance(k, (int, float)) and math.isfinite(k) and k >= 0):
            raise MonteCarloError(f"wear coefficient must be a finite number >= 0 mm^3/(N m), got {k!r}")
        unknown = sorted(set(self.simulation) - set(SIMULATION_KEYS))
        if unknown:
            raise MonteCarloError(f"simulation settings {unknown} not supported; use {', '.join(SIMULATION_KEYS)}")

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.variations]

    def to_dict(self) -> dict:
        from kneesim.surrogate.build import describe_source

        return {"variations": [v.to_dict() for v in self.variations], "n": self.n, "seed": self.seed,
                "sampling": self.sampling, "contact": describe_source(self.contact),
                "profile_csv": self.profile_csv, "profile_sha256": _file_sha(self.profile_csv),
                "restraint": self.restraint, "simulation": dict(self.simulation), "build": dict(self.build),
                "ef_check": self.ef_check, "wear": self.wear, "wear_samples": self.wear_samples,
                "wear_coefficient_mm3_per_Nm": self.wear_coefficient_mm3_per_Nm}

    def wear_key(self) -> dict | None:
        """What defines the wear outputs (None without wear): part of the study's fingerprint."""
        return ({"samples": self.wear_samples, "k_mm3_per_Nm": float(self.wear_coefficient_mm3_per_Nm)}
                if self.wear else None)


def _file_sha(path) -> str | None:
    return None if path is None else hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _log(msg: str, progress: bool) -> None:
    if progress:
        print(f"[kneesim montecarlo] {msg}", flush=True)


def _warn(msg: str) -> None:
    print(f"kneesim: warning: {msg}", flush=True)


def _describe_values(values: dict) -> str:
    return ", ".join(f"{k}={v:g}" for k, v in values.items())


# --------------------------------------------------------------------------- worker side
@functools.lru_cache(maxsize=4)
def _base_setup(profile_csv, restraint: str):
    """(LoadProfile, Restraint) of a study, once per process."""
    from kneesim.dynamics.profile import builtin_profile, load_profile_csv
    from kneesim.dynamics.restraints import restraint_by_name

    profile = load_profile_csv(profile_csv) if profile_csv else builtin_profile()
    return profile, restraint_by_name(restraint)


@functools.lru_cache(maxsize=4)
def _load_surrogate_cached(path: str, sha: str):
    from kneesim.surrogate.model import load_surrogate

    model = load_surrogate(path)
    if model.meta.get("arrays_sha256", sha) != sha:  # pragma: no cover - rebuilt under a running study
        raise MonteCarloError(f"surrogate {path} changed while the study ran")
    return model


def _model(recipe):
    """(contact model, static guess) of a task's model recipe: ``("surrogate", path, sha)`` (a
    model directory, loaded once per process) or ``("source", ContactSpec | model)``."""
    if recipe[0] == "surrogate":
        model = _load_surrogate_cached(recipe[1], recipe[2])
        return model, model.static_guess()
    from kneesim.surrogate.executors import resolve_model

    return resolve_model(recipe[1]), None


def _mounting_of(names, values):
    """The :class:`kneesim.dynamics.mounting.InsertMounting` of a sample's inputs."""
    from kneesim.dynamics.mounting import InsertMounting

    return InsertMounting(**{n: float(v) for n, v in zip(names, values) if VARIABLES[n].target == "mounting"})


def contact_poses(pose, names, values, mounted: bool) -> np.ndarray:
    """A sample's poses (n, 6) [mm, deg] as its contact model saw them: relative to the insert
    (``pose`` is relative to the carriage; the same when the study mounts nothing)."""
    if not mounted:
        return np.asarray(pose, dtype=float)
    from kneesim.dynamics.mounting import insert_frame

    pose = np.asarray(pose, dtype=float)
    return insert_frame(pose, np.zeros_like(pose), _mounting_of(names, values))[0]


def wear_poses(poses, n_samples: int) -> np.ndarray:
    """``n_samples`` of a cycle's poses (m, 6), evenly spaced in index (rounded to the nearest
    sample; the first and the last included): every second of 201 for 101; all if m <= n."""
    poses = np.asarray(poses, dtype=float)
    idx = np.unique(np.round(np.linspace(0, len(poses) - 1, min(int(n_samples), len(poses)))).astype(int))
    return poses[idx]


def sample_wear_rate(model, poses, wear: dict) -> float:
    """Wear rate (mm^3 per million cycles) of one cycle of contact ``poses`` (m, 6) on the EF
    ``model``, at ``wear["samples"]`` of them, with ``wear["k_mm3_per_Nm"]``."""
    return wear_rate_mm3_per_Mc(model, wear_poses(poses, wear["samples"]), wear["k_mm3_per_Nm"])


def _wear_model(source):
    """The EF model of a study's ``contact`` (a ContactSpec: built once per process)."""
    from kneesim.contact.ef import EFContactModel
    from kneesim.surrogate.executors import resolve_model

    model = resolve_model(source)
    if not isinstance(model, EFContactModel):
        raise MonteCarloError(f"--wear needs an EF contact model for the element pressures; the study's contact "
                              f"model is a {type(model).__name__}")
    return model


def _run_sample(model, guess, base, names, values, mounted: bool, sim: dict):
    """One simulation: (status, reason, SimulationResult or None, cpu s). Failures are returned,
    never raised: a study goes on past a sample that cannot run."""
    from kneesim.dynamics.mounting import MountedContact
    from kneesim.dynamics.simulate import SimulationError, simulate

    c0 = time.process_time()
    try:
        profile, restraint, mounting = sample_setup(base[0], base[1], dict(zip(names, map(float, values))))
        contact = MountedContact(model, mounting, guess) if mounted else model
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # out-of-box queries are counted, not warned per sample
            result = simulate(contact, profile=profile, restraint=restraint, progress=False, **sim)
    except SimulationError as exc:
        return "failed", str(exc), None, time.process_time() - c0
    except (ValueError, ArithmeticError) as exc:
        return "failed", f"{type(exc).__name__}: {exc}", None, time.process_time() - c0
    return result.status, result.message, result, time.process_time() - c0


def _simulate_chunk(task: dict) -> dict:
    """Worker task: the samples of one chunk; compact arrays (tables NaN-padded to ``n_t`` rows)."""
    model, guess = _model(task["model"])
    base = _base_setup(task["profile_csv"], task["restraint"])
    n_t, X = task["n_t"], np.asarray(task["X"], dtype=float)
    k = len(X)
    out = {"indices": np.asarray(task["indices"], dtype=np.int64), "status": [], "reason": [],
           "tables": np.full((k, n_t, len(TABLE_COLUMNS)), np.nan), "outputs": np.full((k, len(OUTPUT_NAMES)), np.nan),
           "cpu_s": np.zeros(k), "sim_cpu_s": np.full(k, np.nan), "queries": np.zeros(k), "out_of_box": np.zeros(k),
           "wear_mm3_per_Mc": np.full(k, np.nan), "wear_cpu_s": np.zeros(k)}
    wear = task.get("wear")
    wear_model = _wear_model(task["contact"]) if wear else None
    pose_idx = [TABLE_COLUMNS.index(c) for c in POSE_COLUMNS]
    for j, values in enumerate(X):
        status, reason, result, cpu = _run_sample(model, guess, base, task["names"], values, task["mounted"], task["sim"])
        out["status"].append(status)
        out["reason"].append(reason)
        out["cpu_s"][j] = cpu
        if result is None:
            continue
        table = trajectory_table(result)[:n_t]
        out["tables"][j, :len(table)] = table
        out["sim_cpu_s"][j] = result.cpu_s
        out["queries"][j] = result.settings.get("surrogate_queries") or result.settings["contact_evaluations"]["rhs"]
        out["out_of_box"][j] = result.settings.get("surrogate_out_of_box") or 0
        if status == "ok":
            out["outputs"][j] = summarize(table)
            if wear:
                c0 = time.process_time()
                poses = contact_poses(table[:, pose_idx], task["names"], values, task["mounted"])
                out["wear_mm3_per_Mc"][j] = sample_wear_rate(wear_model, poses, wear)
                out["wear_cpu_s"][j] = time.process_time() - c0
    return out


WARM_UP_WAIT_S = 60.0


def _warm_up(task: dict) -> None:
    """Worker task: load the model and run one sample, then wait until ``task["slots"]`` such
    tasks have got that far (files in ``task["barrier"]``, a folder every worker sees)."""
    _simulate_chunk(task)
    if task["barrier"] is None:
        return
    import uuid

    barrier = Path(task["barrier"])
    barrier.mkdir(parents=True, exist_ok=True)
    (barrier / uuid.uuid4().hex).touch()
    deadline = time.monotonic() + WARM_UP_WAIT_S
    while sum(1 for _ in barrier.iterdir()) < task["slots"] and time.monotonic() < deadline:
        time.sleep(0.005)


def _simulate_one(task: dict):
    """Worker task: one full simulation (EF baseline, EF check): (status, reason, result)."""
    model, guess = _model(task["model"])
    base = _base_setup(task["profile_csv"], task["restraint"])
    status, reason, result, _ = _run_sample(model, guess, base, task["names"], task["values"], task["mounted"],
                                            task["sim"])
    return status, reason, result


# --------------------------------------------------------------------------- driver side
def _completed(executor, fn, tasks: dict, window: int):
    """Yield ``(key, fn(task))`` for ``tasks`` {key: task} in completion order, with at most
    ``window`` submitted and unfinished at a time, so that each result can be checkpointed as it
    comes (an executor that runs a task at submission, the serial one, needs a window of 1)."""
    from concurrent.futures import FIRST_COMPLETED, wait

    todo = iter(tasks.items())
    running = {}

    def submit_next():
        item = next(todo, None)
        if item is not None:
            running[executor.submit(fn, item[1])] = item[0]

    for _ in range(max(1, window)):
        submit_next()
    while running:
        done, _ = wait(running, return_when=FIRST_COMPLETED)
        for fut in done:
            key = running.pop(fut)
            yield key, fut.result()
            submit_next()


class _Study:
    """State of one run: settings, folder, executor and what the stages produced."""

    def __init__(self, out_dir: Path, settings: MonteCarloSettings, executor, progress: bool, window: int = 1):
        self.out = out_dir
        self.s = settings
        self.ex = executor
        self.window = window  # tasks in flight at once (see _completed)
        self.progress = progress
        self.names = settings.names
        self.mounted = mounts_insert(self.names)
        self.base_task = {"profile_csv": settings.profile_csv, "restraint": settings.restraint,
                          "names": self.names, "mounted": self.mounted, "sim": dict(settings.simulation),
                          "contact": settings.contact, "wear": settings.wear_key()}
        d = settings.to_dict()
        self.base_key = {k: d[k] for k in ("contact", "profile_sha256", "restraint", "simulation")}
        self.base_key["mounted"] = self.mounted
        self.base_key["names"] = self.names
        self.timings: dict = {}

    # ---- EF simulations (baselines, nominal, EF check), each in its own folder, reused
    def ef_runs(self, folder: str, points: list[dict], labels: list[str], desc: str) -> list:
        """EF simulations at ``points`` ({name: value}) into OUT/folder/<label>/ (trajectory.csv,
        summary.json), reusing finished ones; results as read back from the CSV (a resumed run
        must see the same numbers). Entries are (status, reason, SimulationResult or None)."""
        from tqdm.auto import tqdm

        from kneesim.dynamics.output import read_trajectory_csv, write_summary_json, write_trajectory_csv
        from kneesim.study.reproduce import _mark_done, _stage_done

        dirs = [self.out / folder / label for label in labels]
        keys = [_hash({**self.base_key, "values": p}) for p in points]
        results: dict[int, tuple] = {}
        tasks = {}
        for k, (d, key, p) in enumerate(zip(dirs, keys, points)):
            if _stage_done(d, key):
                info = json.loads((d / "stage.json").read_text())
                if info.get("simulation_status") == "ok":
                    results[k] = ("ok", "", read_trajectory_csv(d / "trajectory.csv", d / "summary.json"))
                else:
                    results[k] = (info.get("simulation_status"), info.get("reason", ""), None)
                continue
            tasks[k] = {**self.base_task, "model": ("source", self.s.contact), "values": [p[n] for n in self.names]}
        if tasks:
            _log(f"{desc}: {len(tasks)} EF simulation(s)" + (f" ({len(points) - len(tasks)} reused)"
                                                            if len(points) > len(tasks) else ""), self.progress)
        else:
            _log(f"{desc}: reusing {len(points)} finished EF simulation(s) in {self.out / folder}", self.progress)
        with tqdm(total=len(tasks), desc=desc, disable=not (self.progress and tasks), unit="sim") as bar:
            for k, (status, reason, result) in _completed(self.ex, _simulate_one, tasks, self.window):
                d = dirs[k]
                d.mkdir(parents=True, exist_ok=True)
                if result is not None:
                    write_trajectory_csv(result, d / "trajectory.csv")
                    write_summary_json(result, d / "summary.json",
                                       extra={"values": points[k], "contact": self.base_key["contact"]})
                _mark_done(d, keys[k], {"simulation_status": status, "reason": reason, "values": points[k]})
                if status == "ok":
                    result = read_trajectory_csv(d / "trajectory.csv", d / "summary.json")
                results[k] = (status, reason, result if status == "ok" else None)
                bar.update(1)
        return [results[k] for k in range(len(points))]

    # ---- the model
    def built_surrogate(self):
        """Build (or reuse) the surrogate spanning the variation: (recipe, info)."""
        from kneesim.surrogate.build import BuildSettings, build_surrogate
        from kneesim.study.reproduce import _mark_done, _stage_done

        plan = baseline_plan(self.s.variations)
        model_dir = self.out / MODEL_DIR
        key = _hash({**self.base_key, "plan": plan, "build": self.s.build})
        how = ("the centre and the 2^D corners of the varied inputs" if len(plan) == 2 ** len(self.names) + 1 else
               "the centre, each input at its low and high end, and the all-low and all-high corners")
        if _stage_done(model_dir, key):
            _log(f"surrogate: reusing the one built for this variation in {model_dir}", self.progress)
            return self._recipe(model_dir), {"source": "built", "reused": True, "path": str(model_dir),
                                             "baseline_plan": plan}
        _log(f"surrogate: building one whose design space spans the variation, from EF baselines at {how} "
             f"({len(plan)} EF simulations), then the surrogate build", self.progress)
        t0 = time.perf_counter()
        runs = self.ef_runs(BASELINES, plan, [f"b{k:02d}" for k in range(len(plan))], "EF baselines")
        bad = [(p, r) for p, r in zip(plan, runs) if r[0] != "ok"]
        if bad:
            p, r = bad[0]
            raise MonteCarloError(f"the EF baseline at {_describe_values(p)} did not finish ({r[0]}: {r[1]}); "
                                  "the variation is too wide for this implant and loading: narrow it")
        self.timings["ef_baselines_s"] = time.perf_counter() - t0
        baselines = [self._insert_frame(r[2], p) for p, r in zip(plan, runs)]
        t0 = time.perf_counter()
        try:
            _, report = build_surrogate(baselines, self.s.contact, model_dir, settings=BuildSettings(**self.s.build),
                                        executor=self.ex, progress=self.progress)
        except (ValueError, RuntimeError) as exc:
            raise MonteCarloError(f"surrogate build failed: {exc}") from exc
        self.timings["surrogate_build_s"] = time.perf_counter() - t0
        _mark_done(model_dir, key, {"build_s": report.get("build_s"), "baseline_plan": plan})
        return self._recipe(model_dir), {"source": "built", "reused": False, "path": str(model_dir),
                                         "baseline_plan": plan, "build_s": report.get("build_s"),
                                         "n_accepted": report.get("n_accepted")}

    @staticmethod
    def _recipe(model_dir: Path):
        doc = json.loads((Path(model_dir) / "model.json").read_text())
        return ("surrogate", str(Path(model_dir).resolve()), doc["arrays_sha256"])

    def _insert_frame(self, result, values: dict):
        """``result`` with pose and loads relative to the insert (what the contact model saw) when
        the study mounts the insert with a malalignment; ``values``: the run's {name: value}."""
        if not self.mounted:
            return result
        import dataclasses

        from kneesim.dynamics.mounting import insert_frame

        pose, loads = insert_frame(result.pose, result.loads, _mounting_of(list(values), list(values.values())))
        return dataclasses.replace(result, pose=pose, loads=loads)

    # ---- simulations in chunks
    def warm_up(self, recipe, X, n_t: int, slots: int) -> float:
        """Start every worker before the timed phase: ``slots`` tasks that each load the model and
        run one sample (imports, numba cache loads), held until all run at once so that each
        pool slot gets one (at most :data:`WARM_UP_WAIT_S`). Returns the wall time (s)."""
        import uuid

        t0 = time.perf_counter()
        barrier = self.out / CHUNKS / f".warm_up_{uuid.uuid4().hex}" if slots > 1 else None
        task = {**self.base_task, "model": recipe, "indices": [0], "X": X[:1], "n_t": n_t,
                "barrier": None if barrier is None else str(barrier), "slots": slots}
        try:
            for fut in [self.ex.submit(_warm_up, task) for _ in range(slots)]:
                fut.result()
        finally:
            if barrier is not None and barrier.is_dir():
                for f in barrier.glob("*"):
                    f.unlink()
                barrier.rmdir()
        return time.perf_counter() - t0

    def run_chunks(self, recipe, X, n_t: int, chunk: int, fingerprint: str, slots: int = 1) -> dict:
        """Simulate every sample of ``X`` not in a finished chunk (after :meth:`warm_up` with
        ``slots``); returns timing figures."""
        from tqdm.auto import tqdm

        folder = self.out / CHUNKS
        folder.mkdir(parents=True, exist_ok=True)
        m = len(X)
        spans = [(k, k * chunk, min(m, (k + 1) * chunk)) for k in range(math.ceil(m / chunk))]
        todo = [s for s in spans if _read_chunk(folder, s, fingerprint) is None]
        n_todo = sum(b - a for _, a, b in todo)
        if n_todo < m:
            _log(f"resuming: {m - n_todo} of {m} samples already simulated (in {folder})", self.progress)
        start_s = self.warm_up(recipe, X, n_t, slots) if todo else 0.0
        t0 = time.perf_counter()
        tasks = {(k, a, b): {**self.base_task, "model": recipe, "indices": list(range(a, b)), "X": X[a:b], "n_t": n_t}
                 for k, a, b in todo}
        with tqdm(total=m, initial=m - n_todo, desc="simulations", unit="sim", disable=not self.progress,
                  smoothing=0.1) as bar:
            for span, data in _completed(self.ex, _simulate_chunk, tasks, self.window):
                _write_chunk(folder, span, fingerprint, data)
                bar.update(span[2] - span[1])
        wall = time.perf_counter() - t0
        return {"n_simulated": n_todo, "n_resumed": m - n_todo, "simulation_phase_s": wall, "worker_start_s": start_s,
                "simulations_per_s": n_todo / wall if n_todo and wall > 0 else None}


def _chunk_path(folder: Path, k: int) -> Path:
    return folder / f"chunk_{k:05d}.npz"


def _write_chunk(folder: Path, span, fingerprint: str, data: dict) -> None:
    k, a, b = span
    arrays = {key: np.asarray(v) for key, v in data.items()}
    arrays["status"] = np.asarray(data["status"], dtype=str)
    arrays["reason"] = np.asarray(data["reason"], dtype=str)
    arrays["fingerprint"] = np.asarray(fingerprint)
    arrays["format"] = np.asarray(FORMAT)
    arrays["format_version"] = np.asarray(FORMAT_VERSION)
    tmp = folder / f".chunk_{k:05d}.tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, _chunk_path(folder, k))


def _read_chunk(folder: Path, span, fingerprint: str) -> dict | None:
    """The finished chunk ``span`` = (k, first, end) of this study, or None (absent, from
    another study, unreadable: simulated again)."""
    k, a, b = span
    path = _chunk_path(folder, k)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {key: z[key] for key in z.files}
    except (OSError, ValueError, EOFError) as exc:
        _warn(f"{path}: unreadable ({exc}); simulating its samples again")
        return None
    if str(data.get("fingerprint")) != fingerprint or not np.array_equal(data.get("indices"), np.arange(a, b)):
        return None
    return data


def _atomic(path: Path, write) -> Path:
    """Call ``write(tmp_path)`` then rename onto ``path`` (complete or absent, never half)."""
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    write(tmp)
    os.replace(tmp, path)
    return path


def _sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _column_of(name: str) -> str:
    """samples.csv / npz column of a variable: its name, with its unit appended unless the name
    carries it already (``phase`` -> ``phase_s``; scale factors are unitless)."""
    unit = VARIABLES[name].unit
    if unit == "-" or name.endswith(unit.replace("·", "").replace("/", "_per_")) or name.endswith(f"_{unit}"):
        return name
    return f"{name}_{unit}"


def _result_of_table(table):
    """SimulationResult of a trajectory table (finite rows), for the comparison with EF."""
    from kneesim.dynamics.output import APPLIED_COLUMNS
    from kneesim.dynamics.result import SimulationResult
    from kneesim.geometry.pose import LOAD_COLUMNS, POSE_COLUMNS

    idx = {c: j for j, c in enumerate(TABLE_COLUMNS)}
    T = np.asarray(table, dtype=float)
    T = T[np.isfinite(T[:, idx["time_s"]])]
    return SimulationResult(time_s=T[:, idx["time_s"]], pose=T[:, [idx[c] for c in POSE_COLUMNS]],
                            loads=T[:, [idx[c] for c in LOAD_COLUMNS]], applied=T[:, [idx[c] for c in APPLIED_COLUMNS]])


def _default_values(names, restraint) -> dict:
    """The value each variable has when it is not varied: scale 1, shift 0, the restraint
    preset's own stiffness or dead band, no malalignment."""
    out = {}
    for n in names:
        var = VARIABLES[n]
        out[n] = float(getattr(restraint, n)) if var.target == "restraint" else float(var.default)
    return out


def _design_space_check(study: _Study, recipe, n_t: int) -> dict:
    """Simulate the baseline plan's points with the model and compare the ranges of its sampled
    inputs (Fy, Tx, xt, zt, yr, zr, relative to the insert) with the model's design space.

    A channel's excess at a point is how far (fraction of the design space's width) its range
    leaves the design space, less how far the model's own run at the default inputs (its
    baseline's loading, if it was built for the study's profile) already does: a surrogate run
    overshoots its EF baseline's sharp peaks by its own error (Tx by ~5 % on the built-in
    implant), which is not the variation leaving the design space."""
    from kneesim.geometry.pose import LOAD_NAMES, POSE_NAMES
    from kneesim.surrogate.design_space import DesignSpace
    from kneesim.surrogate.static import SAMPLE_NAMES

    model, _ = _model(recipe)
    space = DesignSpace.from_dict(model.meta["design_space"])
    lo, hi = space.sample_box
    plan = baseline_plan(study.s.variations)
    default = _default_values(study.names, _base_setup(study.s.profile_csv, study.s.restraint)[1])
    points = [default] + plan
    X = np.array([[p[n] for n in study.names] for p in points])
    task = {**study.base_task, "model": recipe, "indices": list(range(len(points))), "X": X, "n_t": n_t}
    data = study.ex.submit(_simulate_chunk, task).result()

    def outside(j):
        r = study._insert_frame(_result_of_table(data["tables"][j]), points[j])
        series = {**{n: r.pose[:, k] for k, n in enumerate(POSE_NAMES)},
                  **{n: r.loads[:, k] for k, n in enumerate(LOAD_NAMES)}}
        out = {}
        for c, name in enumerate(SAMPLE_NAMES):
            v, w = series[name], hi[c] - lo[c]
            below, above = (lo[c] - v.min()) / w, (v.max() - hi[c]) / w
            out[name] = (max(below, above, 0.0), float(v.min() if below > above else v.max()))
        return out

    from kneesim.study.bounds import SEED_BOUNDS, kind_of

    unit = {"Fy": "_N", "Tx": "_Nmm", "xt": "_mm", "zt": "_mm", "yr": "_deg", "zr": "_deg"}
    tol = {n: max(DESIGN_SPACE_TOLERANCE, SEED_BOUNDS["mae"][kind_of(n + unit[n])] / (hi[c] - lo[c]))
           for c, n in enumerate(SAMPLE_NAMES)}
    ref = outside(0) if data["status"][0] == "ok" else {n: (0.0, None) for n in SAMPLE_NAMES}
    worst = {n: {"excess": 0.0, "tolerance": float(tol[n]), "default_outside_fraction": float(ref[n][0])}
             for n in SAMPLE_NAMES}
    failed = []
    for j, p in enumerate(points[1:], start=1):
        if data["status"][j] != "ok":
            failed.append({"at": p, "status": str(data["status"][j]), "reason": str(data["reason"][j])})
            continue
        for name, (frac, value) in outside(j).items():
            excess = frac - ref[name][0]
            if excess > worst[name]["excess"]:
                c = SAMPLE_NAMES.index(name)
                worst[name].update(excess=float(excess), outside_fraction=float(frac), value=value,
                                   design_space=[float(lo[c]), float(hi[c])], at=p)
    leaves = bool(failed) or any(w["excess"] > w["tolerance"] for w in worst.values())
    return {"tolerance": DESIGN_SPACE_TOLERANCE, "points": len(plan), "default_point": default,
            "worst": worst, "failed": failed, "leaves_design_space": leaves}


def _design_space_message(check: dict) -> str:
    parts = []
    for name, w in check["worst"].items():
        if w["excess"] > w["tolerance"]:
            lo, hi = w["design_space"]
            parts.append(f"{name} reaches {w['value']:.4g} at {_describe_values(w['at'])}, "
                         f"{100 * w['outside_fraction']:.1f} % of its range outside the model's {lo:.4g}..{hi:.4g}"
                         + (f" (its run at the default inputs: {100 * w['default_outside_fraction']:.1f} %)"
                            if w["default_outside_fraction"] > 0.005 else ""))
    for f in check["failed"]:
        parts.append(f"the simulation at {_describe_values(f['at'])} failed ({f['status']}: {f['reason'][:160]})")
    return "; ".join(parts)


def _ef_check(study: _Study, X, status, tables, wear_model=None, wear_rates=None) -> list:
    """EF re-runs of ``settings.ef_check`` successful samples (evenly spread over them): RMSE and
    maximum error per trajectory column of the model's run against EF's; with ``wear_model``,
    the wear rate of the EF run's motion beside the sample's (``wear_rates``)."""
    from kneesim.dynamics.compare import compare

    ok = np.flatnonzero(np.asarray(status) == "ok")
    k = min(study.s.ef_check, ok.size)
    if k == 0:
        return []
    idx = ok[np.unique(np.round(np.linspace(0, ok.size - 1, k)).astype(int))]
    points = [dict(zip(study.names, map(float, X[i]))) for i in idx]
    runs = study.ef_runs(EF_CHECK, points, [f"sample_{i:06d}" for i in idx], "EF check")
    out = []
    for i, (st, reason, ef) in zip(idx, runs):
        if st != "ok":
            out.append({"index": int(i), "status": st, "reason": reason, "rmse": None, "mae": None})
            continue
        err = compare(ef, _result_of_table(tables[i]))
        entry = {"index": int(i), "status": "ok", "rmse": err["rmse"], "mae": err["mae"]}
        if wear_model is not None:
            rate_ef = sample_wear_rate(wear_model, contact_poses(ef.pose, study.names, X[i], study.mounted),
                                       study.s.wear_key())
            rate = float(wear_rates[i])
            entry[WEAR_OUTPUT] = {"ef": rate_ef, "model": rate, "relative_difference": (rate - rate_ef) / rate_ef
                                  if rate_ef > 0 else None}
        out.append(entry)
    return out


def _wear_summary(s: MonteCarloSettings, rates, ok, nominal, nominal_rate, cpu) -> dict:
    """summary.json's ``wear``: settings, the distribution of the successful samples' rates and
    the rate of the nominal EF run (the motion at the centre of the variation)."""
    r = np.asarray(rates)[np.asarray(ok) & np.isfinite(rates)]
    q = np.percentile(r, [5, 50, 95]).tolist() if r.size else [None] * 3
    return {"output": WEAR_OUTPUT, "unit": "mm^3 per million cycles",
            "method": "Archard wear of one cycle on the unworn insert (kneesim.study.archard.cycle_wear) x 1e6, "
                      "EF element pressures at the sample's poses relative to the insert",
            "wear_coefficient_mm3_per_Nm": s.wear_coefficient_mm3_per_Nm,
            "wear_coefficient_source": (WEAR_COEFFICIENT_SOURCE if s.wear_coefficient_mm3_per_Nm ==
                                        DEFAULT_WEAR_COEFFICIENT_MM3_PER_NM else "given"),
            "wear_samples": s.wear_samples, "n": int(r.size),
            "min": float(r.min()) if r.size else None, "p5": q[0], "median": q[1], "p95": q[2],
            "max": float(r.max()) if r.size else None,
            "nominal_ef": {"values": nominal, WEAR_OUTPUT: nominal_rate},
            "cpu_s_per_simulation": float(np.mean(np.asarray(cpu)[np.asarray(ok)])) if np.any(ok) else None}


def ef_check_bounds(entries: list) -> dict:
    """Worst EF-check RMSE per kind (translation, rotation, force, torque) against the seed's
    bounds (kneesim.study.bounds)."""
    from kneesim.study.bounds import SEED_BOUNDS, kind_of

    out = {}
    for kind, bound in SEED_BOUNDS["rmse"].items():
        worst = None
        for e in entries:
            for col, v in (e["rmse"] or {}).items():
                if kind_of(col) == kind and (worst is None or v > worst[0]):
                    worst = (v, col, e["index"])
        out[kind] = {"seed_bound": bound, "worst": None if worst is None else worst[0],
                     "worst_column": None if worst is None else worst[1],
                     "worst_index": None if worst is None else worst[2],
                     "meets": worst is not None and worst[0] < bound}
    out["all_met"] = bool(entries) and all(e["status"] == "ok" for e in entries) and all(
        v["meets"] for k, v in out.items() if k != "all_met")
    return out


def _default_chunk(m: int) -> int:
    """Samples per task: 1/16 of the study, at most 50 (~1.5 s of surrogate simulations: little
    lost to an interruption, little overhead per task). Independent of the worker count, so a
    study resumed with other ``--workers`` finds its chunks."""
    return max(1, min(50, math.ceil(m / 16)))


def run_montecarlo(out_dir, settings: MonteCarloSettings, model=None, workers: int | None = None,
                   scheduler: str | None = None, chunk_size: int | None = None, progress: bool = True,
                   figures: bool = True) -> dict:
    """Run (or resume) the study ``settings`` into ``out_dir``; returns summary.json's dict.

    model: None (build a surrogate spanning the variation, or reuse the one built before), a
    surrogate model directory (str or Path), or a picklable contact model used as it is.
    workers: local processes (None = all cores, <= 1 = this process); scheduler: a Dask
    scheduler address instead (its workers must see ``out_dir`` and the model: a shared file
    system). chunk_size: samples per task (default :func:`_default_chunk`; a resumed study
    must use the same). figures: write envelopes.png and sensitivity.png (tests skip them: ~2-5 s each).
    Raises :class:`MonteCarloError` for a study that cannot run."""
    from kneesim.surrogate.build import describe_source
    from kneesim.surrogate.executors import make_executor

    t_start, cpu_start = time.perf_counter(), time.process_time()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    s = settings
    d = len(s.variations)
    m = n_simulations(s.n, s.sampling, d)
    try:
        X = sample(s.variations, s.n, s.sampling, s.seed)
    except ValueError as exc:
        raise MonteCarloError(str(exc)) from None
    if m != s.n:
        _log(f"sobol sampling: {s.n} requested -> {m // (d + 2)} base points x (D + 2 = {d + 2}) = {m} simulations",
             progress)
    n_t = int(s.simulation.get("samples_per_cycle", 201))
    chunk = chunk_size or _default_chunk(m)
    # before anything is built: a wear study needs the EF model's element pressures
    wear_model = _wear_model(s.contact) if s.wear else None
    # pool slots: local processes start on demand, and each is warmed before the timed phase; a
    # Dask cluster's size is not known here (one warm-up task, every chunk submitted at once)
    slots = 1 if scheduler else ((os.cpu_count() or 1) if workers is None else max(1, int(workers)))
    with make_executor(workers, scheduler) as ex:
        from kneesim.surrogate.executors import SerialExecutor

        window = 1 if isinstance(ex, SerialExecutor) else (math.ceil(m / chunk) + 16 if scheduler else 2 * slots)
        study = _Study(out, s, ex, progress, window)
        # 1. the model
        if model is None:
            recipe, model_info = study.built_surrogate()
        elif isinstance(model, (str, os.PathLike)):
            from kneesim.surrogate.model import SurrogateFileError, load_surrogate

            try:
                load_surrogate(model)
            except SurrogateFileError as exc:
                raise MonteCarloError(f"--surrogate: {exc}") from None
            recipe = study._recipe(Path(model))
            model_info = {"source": "given", "path": str(Path(model).resolve())}
            _log(f"surrogate: using {model}", progress)
        else:
            recipe = ("source", model)
            model_info = {"source": "contact model", "model": describe_source(model)}
        identity = recipe[2] if recipe[0] == "surrogate" else describe_source(recipe[1])
        model_info["identity"] = identity
        fingerprint = _hash({**study.base_key, "variations": [v.to_dict() for v in s.variations], "n": s.n,
                             "seed": s.seed, "sampling": s.sampling, "model": identity,
                             # only with wear: studies without it keep the fingerprint they had
                             **({"wear": s.wear_key()} if s.wear else {})})
        _claim(out, fingerprint, s)
        # 2. the design space the model covers
        ds_check = None
        if model_info["source"] == "given":
            ds_check = _design_space_check(study, recipe, n_t)
            if ds_check["leaves_design_space"]:
                _warn(f"the variation leaves the surrogate's design space: {_design_space_message(ds_check)}; "
                      "the surrogate extrapolates there; run without --surrogate to build one that spans "
                      "the variation")
            else:
                _log(f"design space: the model's simulations at the {ds_check['points']} points of the "
                     f"variation's baseline plan stay inside its design space (tolerance: "
                     f"{100 * DESIGN_SPACE_TOLERANCE:g} % of each range, or the seed's maximum error)", progress)
        # 3. the nominal EF curve (the centre of the variation; a baseline if the study built one)
        centre = {v.name: v.centre for v in s.variations}
        nominal = study.ef_runs(BASELINES, [centre], ["b00"], "EF at the centre")[0]
        if nominal[0] != "ok":
            _warn(f"the EF simulation at the centre of the variation did not finish ({nominal[0]}: {nominal[1]})")
        # 4. the simulations
        _log(f"{m} simulations ({s.sampling} design of {', '.join(study.names)}), chunks of {chunk}", progress)
        timing = study.run_chunks(recipe, X, n_t, chunk, fingerprint, slots)
        folder = out / CHUNKS
        spans = [(k, k * chunk, min(m, (k + 1) * chunk)) for k in range(math.ceil(m / chunk))]
        parts = [_read_chunk(folder, sp, fingerprint) for sp in spans]
        status = np.concatenate([p["status"] for p in parts]).astype(str)
        reason = np.concatenate([p["reason"] for p in parts]).astype(str)
        tables = np.concatenate([p["tables"] for p in parts])
        outputs = np.concatenate([p["outputs"] for p in parts])
        cpu = np.concatenate([p["cpu_s"] for p in parts])
        sim_cpu = np.concatenate([p["sim_cpu_s"] for p in parts])
        queries = np.concatenate([p["queries"] for p in parts])
        oob = np.concatenate([p["out_of_box"] for p in parts])
        wear_rates = np.concatenate([p["wear_mm3_per_Mc"] for p in parts]) if s.wear else None
        # 5. EF check
        t0 = time.perf_counter()
        ef_entries = _ef_check(study, X, status, tables, wear_model, wear_rates)
        study.timings["ef_check_s"] = time.perf_counter() - t0
    ok = status == "ok"
    output_names = OUTPUT_NAMES + ((WEAR_OUTPUT,) if s.wear else ())
    if s.wear:
        outputs = np.column_stack([outputs, wear_rates])
        nominal_rate = None
        if nominal[0] == "ok":
            nominal_rate = sample_wear_rate(wear_model, contact_poses(nominal[2].pose, study.names,
                                                                      [centre[n] for n in study.names], study.mounted),
                                            s.wear_key())
        wear_info = _wear_summary(s, wear_rates, ok, centre, nominal_rate,
                                  np.concatenate([p["wear_cpu_s"] for p in parts]))
    # 6. outputs
    from kneesim.study.sensitivity import sensitivity_indices

    _log("sensitivity indices (SALib) and figures", progress)
    sens = sensitivity_indices(s.variations, s.sampling, X, {n: outputs[:, j] for j, n in enumerate(output_names)},
                               ok, seed=s.seed)
    columns = [_column_of(n) for n in study.names]
    period = float(_base_setup(s.profile_csv, s.restraint)[0].period_s)
    files = {}
    files["samples.csv"] = _atomic(out / "samples.csv", lambda p: _write_samples_csv(
        p, columns, X, status, reason, cpu, queries, oob, outputs, output_names))
    files["trajectories.npz"] = _atomic(out / "trajectories.npz", lambda p: _write_trajectories(
        p, TABLE_COLUMNS, tables, columns, X, status, s))
    from kneesim.study.montecarlo_plots import CURVES, plot_envelopes, plot_sensitivity

    tcol = {c: j for j, c in enumerate(TABLE_COLUMNS)}
    time_s = tables[ok][0][:, tcol["time_s"]] if ok.any() else np.linspace(0.0, period, n_t)
    nominal_curves = None
    if nominal[0] == "ok":
        nt = trajectory_table(nominal[2])
        nominal_curves = {c: nt[:, tcol[c]] for c in CURVES}
    title = f"kneesim montecarlo: {int(ok.sum())} of {m} samples, {s.sampling} design of {', '.join(study.names)}"
    if figures:
        files["envelopes.png"] = _atomic(out / "envelopes.png", lambda p: plot_envelopes(
            p, 100.0 * time_s / period, {c: tables[ok][:, :, tcol[c]] for c in CURVES}, nominal_curves,
            int(ok.sum()), title))
        files["sensitivity.png"] = _atomic(out / "sensitivity.png", lambda p: plot_sensitivity(
            p, sens, study.names, title))
    else:  # none left from an earlier run: they would not show these samples
        for name in ("envelopes.png", "sensitivity.png"):
            (out / name).unlink(missing_ok=True)
    n_done = timing["n_simulated"]
    summary = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "n": m, "n_requested": s.n, "n_ok": int(ok.sum()), "n_failed": int((~ok).sum()),
        "failed_by_status": {str(st): int(np.sum(status == st)) for st in sorted(set(status)) if st != "ok"},
        "failures": [{"index": int(i), "status": str(status[i]), "reason": str(reason[i])}
                     for i in np.flatnonzero(~ok)[:100]],
        "wall_s": time.perf_counter() - t_start,
        "simulation_phase_s": timing["simulation_phase_s"],
        "worker_start_s": timing["worker_start_s"],
        "simulations_per_s": timing["simulations_per_s"],
        "n_simulated_this_run": n_done, "n_resumed": timing["n_resumed"],
        "cpu_s_per_simulation": float(np.mean(cpu)) if cpu.size else None,
        "integration_cpu_s_per_simulation": float(np.nanmean(sim_cpu)) if np.isfinite(sim_cpu).any() else None,
        "driver_cpu_s": time.process_time() - cpu_start,
        "workers": workers, "scheduler": scheduler, "chunk_size": chunk,
        "stage_wall_s": study.timings,
        "out_of_box_fraction": float(oob.sum() / queries.sum()) if queries.sum() else None,
        "model": model_info,
        "design_space_check": ds_check,
        "nominal_ef": {"status": nominal[0], "message": nominal[1], "values": centre},
        "ef_check": ef_entries,
        "ef_check_bounds": ef_check_bounds(ef_entries) if ef_entries else None,
        "wear": wear_info if s.wear else None,
        "sensitivity": sens,
        "outputs": list(output_names),
        "input_columns": dict(zip(study.names, columns)),
        "settings": s.to_dict(),
        "versions": _versions(),
        "files_sha256": {name: _sha(path) for name, path in files.items()},
    }
    _atomic(out / "summary.json", lambda p: p.write_text(json.dumps(summary, indent=1, allow_nan=True, default=str)))
    return summary


def _claim(out: Path, fingerprint: str, settings: MonteCarloSettings) -> None:
    """Record which study ``out`` holds (study.json); a folder holding another study's samples
    gets a warning, and its chunks are simulated anew."""
    path = out / STUDY_JSON
    if path.is_file():
        try:
            old = json.loads(path.read_text()).get("fingerprint")
        except (OSError, json.JSONDecodeError):
            old = None
        if old != fingerprint and (out / CHUNKS).is_dir():
            _warn(f"{out} holds samples of a different study (other settings or model); they are replaced")
            for f in (out / CHUNKS).glob("chunk_*.npz"):
                f.unlink()
    _atomic(path, lambda p: p.write_text(json.dumps(
        {"format": FORMAT, "format_version": FORMAT_VERSION, "fingerprint": fingerprint,
         "settings": settings.to_dict()}, indent=1, default=str)))


def _write_samples_csv(path, columns, X, status, reason, cpu, queries, oob, outputs, output_names) -> None:
    import csv

    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["index", *columns, "status", "reason", "cpu_s", "contact_queries", "out_of_box_queries",
                    *output_names])
        for i in range(len(X)):
            w.writerow([i, *(f"{v:.12g}" for v in X[i]), status[i], " ".join(str(reason[i]).split()),
                        f"{cpu[i]:.6g}", int(queries[i]), int(oob[i]),
                        *("" if not np.isfinite(v) else f"{v:.12g}" for v in outputs[i])])


def _write_trajectories(path, traj_columns, tables, columns, X, status, settings) -> None:
    """All trajectories, one (m, n_t) array per trajectory.csv column (NaN after a divergence
    and for a sample that did not start), plus the inputs; readable with
    ``np.load(allow_pickle=False)``."""
    arrays = {"format": np.asarray(FORMAT), "format_version": np.asarray(FORMAT_VERSION),
              "settings_json": np.asarray(json.dumps(settings.to_dict(), default=str)),
              "status": np.asarray(status, dtype=str), "input_names": np.asarray(columns, dtype=str),
              "inputs": np.asarray(X, dtype=float), "sample_index": np.arange(len(X))}
    ok = np.asarray(status) == "ok"
    j_t = list(traj_columns).index("time_s")
    arrays["time_s"] = tables[ok][0][:, j_t] if ok.any() else tables[0][:, j_t]
    for j, c in enumerate(traj_columns):
        if c != "time_s":
            arrays[c] = tables[:, :, j]
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def _versions() -> dict:
    from importlib import metadata

    from kneesim.dynamics.output import package_versions

    out = package_versions()
    for name in ("numba", "SALib", "dask", "distributed"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out
