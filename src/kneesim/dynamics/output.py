"""Write (and read back) the files of one simulation: trajectory CSV, summary JSON, OpenSim
motion file and a plot of motions and loads over the cycle.

Everything here takes a :class:`kneesim.dynamics.result.SimulationResult`. The plot uses
matplotlib's object API with the Agg canvas (no pyplot, no display, no global state).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

import kneesim
from kneesim.dynamics.result import COMPARTMENT_COLUMNS, SimulationResult
from kneesim.geometry.pose import LOAD_COLUMNS, LOAD_NAMES, LOAD_UNITS, POSE_COLUMNS, POSE_NAMES, POSE_UNITS
from kneesim.versions import VERSION_PACKAGES, package_versions  # noqa: F401 - old import path

APPLIED_COLUMNS = ("axial_force_N", "ap_force_N", "ie_torque_Nm")
TRAJECTORY_COLUMNS = ("time_s",) + POSE_COLUMNS + LOAD_COLUMNS + APPLIED_COLUMNS
WRITTEN_COLUMNS = TRAJECTORY_COLUMNS + COMPARTMENT_COLUMNS  # the last six optional on reading
MOT_COLUMNS = ("time",) + tuple(f"knee_{n}" for n in POSE_NAMES)
OUTPUT_FILES = {"trajectory": "trajectory.csv", "summary": "summary.json",
                "motion": "motion.mot", "plot": "trajectory.png"}


class OutputError(ValueError):
    """A trajectory or motion file that cannot be read; the message names file, row and column."""


# ---------------------------------------------------------------------------------------------
# trajectory.csv


def _result_table(result: SimulationResult) -> np.ndarray:
    """(n, 22) table in WRITTEN_COLUMNS order (compartment columns NaN where not recorded)."""
    t = np.asarray(result.time_s, dtype=float).reshape(-1, 1)
    parts = [t]
    for name, arr, width in (("pose", result.pose, 6), ("loads", result.loads, 6), ("applied", result.applied, 3)):
        a = np.asarray(arr, dtype=float).reshape(-1, width) if np.size(arr) else np.empty((0, width))
        if a.shape[0] != t.shape[0]:
            raise ValueError(f"SimulationResult.{name} has {a.shape[0]} rows, time_s has {t.shape[0]}")
        parts.append(a)
    comp = np.asarray(result.compartments, dtype=float).reshape(-1, len(COMPARTMENT_COLUMNS))
    if comp.shape[0] == 0:
        comp = np.full((t.shape[0], len(COMPARTMENT_COLUMNS)), np.nan)
    elif comp.shape[0] != t.shape[0]:
        raise ValueError(f"SimulationResult.compartments has {comp.shape[0]} rows, time_s has {t.shape[0]}")
    parts.append(comp)
    return np.hstack(parts)


def write_trajectory_csv(result: SimulationResult, path) -> Path:
    """Write ``path`` with a header of exactly WRITTEN_COLUMNS (``time_s, xt_mm, ..., Tz_Nmm,
    axial_force_N, ap_force_N, ie_torque_Nm, medial_Fy_N, ..., lateral_cop_z_mm``) and one row
    per sample, 12 significant digits (``nan`` where a compartment figure is not available).
    Units are in the column names; pose/load conventions in docs/conventions.md."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    table = _result_table(result)
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(WRITTEN_COLUMNS)
        for row in table:
            w.writerow([f"{v:.12g}" for v in row])
    return path


def read_columns(path, where: str, required, optional=(), finite: bool = False, hint: str = ""):
    """``(table (rows, k), columns)``: the numeric columns ``required`` and those of ``optional``
    present, found by name (order free, extra columns ignored), from the CSV ``path``. Raises
    :class:`OutputError` starting with ``where``, naming the data row (1-based after the header)
    and the column; ``finite``: NaN/inf cells are errors too; ``hint`` ends the missing-column
    message."""
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise OutputError(f"{where}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise OutputError(f"{where}: cannot be read ({exc})") from None
    rows = [r for r in csv.reader(lines) if any(c.strip() for c in r)]
    if not rows:
        raise OutputError(f"{where}: empty file (a header is required{hint})")
    header = [c.strip() for c in rows[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise OutputError(f"{where}: missing column(s) {', '.join(missing)}{hint}")
    columns = tuple(required) + tuple(c for c in optional if c in header)
    idx = [header.index(c) for c in columns]
    table = np.empty((len(rows) - 1, len(columns)))
    for r, cells in enumerate(rows[1:]):
        for j, (c, i) in enumerate(zip(columns, idx)):
            cell = cells[i].strip() if i < len(cells) else ""
            try:
                table[r, j] = float(cell)
            except ValueError:
                raise OutputError(f"{where}: data row {r + 1}, column {c}: not a number: {cell!r}") from None
            if finite and not np.isfinite(table[r, j]):
                raise OutputError(f"{where}: data row {r + 1}, column {c}: not finite: {cell!r}")
    return table, columns


def read_trajectory_csv(path, summary_path=None) -> SimulationResult:
    """Read a file written by :func:`write_trajectory_csv` back into a SimulationResult.

    Columns are found by name (order free, extra columns ignored). ``summary_path`` (optional, a
    summary.json from :func:`write_summary_json`) restores status, message, timings, solver and
    settings; without it those keep their defaults. Raises :class:`OutputError` naming the
    file, the data row (1-based after the header) and the column."""
    path = Path(path)
    where = f"trajectory CSV {str(path)!r}"
    table, columns = read_columns(path, where, TRAJECTORY_COLUMNS, optional=COMPARTMENT_COLUMNS)
    meta = {}
    if summary_path is not None:
        s = json.loads(Path(summary_path).read_text(encoding="utf-8"))
        meta = {k: s[k] for k in ("status", "message", "cpu_s", "wall_s", "rhs_evaluations", "solver", "settings")
                if k in s}
    comp = table[:, 16:] if len(columns) == len(WRITTEN_COLUMNS) else np.empty((0, 6))
    return SimulationResult(time_s=table[:, 0], pose=table[:, 1:7], loads=table[:, 7:13],
                            applied=table[:, 13:16], compartments=comp, **meta)


# ---------------------------------------------------------------------------------------------
# summary.json


def _jsonable(obj):
    """json.dump ``default``: numpy scalars/arrays and paths (settings often hold them)."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    from kneesim.dynamics.mounting import InsertMounting, MountedContact
    from kneesim.dynamics.profile import LoadProfile
    from kneesim.dynamics.restraints import Restraint

    if isinstance(obj, (LoadProfile, Restraint, InsertMounting, MountedContact)):  # the settings' objects
        return obj.describe()
    raise TypeError(f"summary value of type {type(obj).__name__} is not JSON-serialisable: {obj!r}")


def summary_dict(result: SimulationResult, extra: dict | None = None) -> dict:
    """The summary of :func:`write_summary_json` as a dict."""
    t = np.asarray(result.time_s, dtype=float)
    out = {
        "status": result.status,
        "message": result.message,
        "cpu_s": float(result.cpu_s),
        "wall_s": float(result.wall_s),
        "rhs_evaluations": int(result.rhs_evaluations),
        "solver": result.solver,
        "n_samples": int(t.size),
        "t_start_s": float(t[0]) if t.size else None,
        "t_end_s": float(t[-1]) if t.size else None,
        "settings": result.settings,
        "kneesim_version": kneesim.__version__,
        "versions": package_versions(),
    }
    for key, value in (extra or {}).items():
        if key in out:
            raise ValueError(f"extra summary key {key!r} would overwrite a standard key")
        out[key] = value
    return out


def write_summary_json(result: SimulationResult, path, extra: dict | None = None) -> Path:
    """Write ``path``: ``status, message, cpu_s, wall_s, rhs_evaluations, solver, n_samples,
    t_start_s, t_end_s, settings, kneesim_version, versions`` (kneesim, python, numpy, scipy,
    sympy, trimesh, matplotlib), plus the keys of ``extra`` (which may not overwrite these)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(summary_dict(result, extra), indent=2, default=_jsonable, allow_nan=True)
    path.write_text(text + "\n", encoding="utf-8")
    return path


# ---------------------------------------------------------------------------------------------
# OpenSim motion file


def write_mot(result: SimulationResult, path, name: str = "kneesim_knee_motion") -> Path:
    """Write an OpenSim motion file (Storage ``.mot``, version 1) of the six pose coordinates.

    Header: ``name``, ``version=1``, ``nRows=``, ``nColumns=`` (time included), ``inDegrees=yes``,
    OpenSim's usual units note, ``endheader``; then tab-separated columns ``time, knee_xt,
    knee_yt, knee_zt, knee_xr, knee_yr, knee_zr``. As OpenSim expects, translations are in
    **metres** (SI) and rotations in degrees (``inDegrees`` applies to rotations only); the
    coordinates are the pose of docs/conventions.md (femoral component relative to the insert).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    t = np.asarray(result.time_s, dtype=float).reshape(-1, 1)
    pose = np.asarray(result.pose, dtype=float).reshape(-1, 6) if np.size(result.pose) else np.empty((0, 6))
    data = np.hstack([t, pose[:, :3] * 1e-3, pose[:, 3:]])
    lines = [
        " ".join(name.split()) or "kneesim_knee_motion",
        "version=1",
        f"nRows={data.shape[0]}",
        f"nColumns={data.shape[1]}",
        "inDegrees=yes",
        "",
        "Units are S.I. units (second, meters, Newtons, ...)",
        "Coordinates: pose of the femoral component relative to the tibial insert (kneesim docs/conventions.md)",
        "endheader",
        "\t".join(MOT_COLUMNS),
    ]
    lines += ["\t".join(f"{v:.10g}" for v in row) for row in data]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def read_mot(path) -> tuple[dict, tuple[str, ...], np.ndarray]:
    """Parse an OpenSim Storage ``.mot``/``.sto`` file: ``(header, column names, data (nRows, nColumns))``.

    ``header`` holds the name (``"name"``) and every ``key=value`` line before ``endheader``.
    Raises :class:`OutputError` if ``endheader`` is missing or the sizes disagree with the header."""
    path = Path(path)
    where = f"motion file {str(path)!r}"
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise OutputError(f"{where}: file not found") from None
    try:
        end = next(i for i, ln in enumerate(lines) if ln.strip() == "endheader")
    except StopIteration:
        raise OutputError(f"{where}: no 'endheader' line") from None
    header: dict = {"name": lines[0].strip() if end > 0 else ""}
    for ln in lines[1:end]:
        key, sep, value = ln.partition("=")
        if sep:
            header[key.strip()] = value.strip()
    columns = tuple(lines[end + 1].split("\t")) if len(lines) > end + 1 else ()
    body = [ln for ln in lines[end + 2:] if ln.strip()]
    data = np.array([[float(v) for v in ln.split("\t")] for ln in body]).reshape(len(body), len(columns))
    if "nRows" in header and int(header["nRows"]) != data.shape[0]:
        raise OutputError(f"{where}: nRows={header['nRows']} but {data.shape[0]} data rows")
    if "nColumns" in header and int(header["nColumns"]) != len(columns):
        raise OutputError(f"{where}: nColumns={header['nColumns']} but {len(columns)} column names")
    return header, columns, data


# ---------------------------------------------------------------------------------------------
# plot


_AXIS_LABELS = tuple(f"{n} ({u})" for n, u in zip(POSE_NAMES, POSE_UNITS)) + tuple(
    f"{n} ({u.replace('Nmm', 'N·mm')})" for n, u in zip(LOAD_NAMES, LOAD_UNITS)
)


def plot_trajectory_png(results, path, title: str = "kneesim simulation", period_s: float | None = None,
                        show_applied: bool = True, dpi: int = 110) -> Path:
    """Plot the six pose components and six contact loads over percent of cycle, 4 x 3 panels
    (rows: translations, rotations, forces, torques), every axis with its unit.

    results: one SimulationResult or ``{label: SimulationResult}`` (overlaid, with a legend;
        e.g. EF and surrogate). period_s: s per cycle for the percent axis; default
        ``settings["period_s"]`` of the first result, else 1.0. show_applied: also draw the
        first result's applied axial force (dashed) on the Fy panel, the load Fy balances.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if isinstance(results, SimulationResult):
        results = {"simulation": results}
    if not results:
        raise ValueError("plot_trajectory_png: no results to plot")
    first = next(iter(results.values()))
    if period_s is None:
        period_s = float(first.settings.get("period_s", 1.0)) if isinstance(first.settings, dict) else 1.0
    if not (math.isfinite(period_s) and period_s > 0):
        raise ValueError(f"plot_trajectory_png: period_s must be > 0 s, got {period_s}")

    tables = {label: _result_table(res) for label, res in results.items()}
    with_parts = any(np.isfinite(tb[:, 16:]).any() for tb in tables.values())
    fig = Figure(figsize=(13, 13.5 if with_parts else 11), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.subplots(5 if with_parts else 4, 3, sharex=True)
    axes = grid[:4]
    for label, table in tables.items():
        pct = table[:, 0] / period_s * 100.0
        for k, ax in enumerate(axes.flat):
            ax.plot(pct, table[:, 1 + k], lw=1.4, label=label)
    if with_parts:
        # medial / lateral: axial force and centre of pressure (x AP, z ML), the split knee
        # studies compare with in-vivo data
        panels = ((0, 1, "compartment Fy (N)"), (2, 4, "centre of pressure x (mm)"), (3, 5, "centre of pressure z (mm)"))
        for ax, (jm, jl, ylabel) in zip(grid[4], panels):
            for label, table in tables.items():
                if not np.isfinite(table[:, 16:]).any():
                    continue
                pct = table[:, 0] / period_s * 100.0
                ax.plot(pct, table[:, 16 + jm], lw=1.2, color="tab:blue", label=f"{label} medial")
                ax.plot(pct, table[:, 16 + jl], lw=1.2, color="tab:red", ls="--", label=f"{label} lateral")
            ax.set_ylabel(ylabel)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7, loc="best")
    if show_applied and np.size(first.applied):
        table = _result_table(first)
        axes[2, 1].plot(table[:, 0] / period_s * 100.0, table[:, 13], "k--", lw=0.9,
                        label="applied axial force")
    for k, ax in enumerate(axes.flat):
        ax.set_ylabel(_AXIS_LABELS[k])
        ax.grid(True, alpha=0.3)
        ax.ticklabel_format(axis="y", useOffset=False)
    for ax in grid[-1]:
        ax.set_xlabel("cycle (%)")
    handles, labels = axes[2, 1].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=max(1, len(labels)))
    fig.suptitle(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


# ---------------------------------------------------------------------------------------------


def write_simulation_outputs(result: SimulationResult, out_dir, extra_summary: dict | None = None,
                             title: str | None = None) -> dict[str, Path]:
    """Write all outputs of one simulation into ``out_dir`` (created if needed).

    Returns ``{"trajectory": .../trajectory.csv, "summary": .../summary.json,
    "motion": .../motion.mot, "plot": .../trajectory.png}``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {key: out_dir / name for key, name in OUTPUT_FILES.items()}
    write_trajectory_csv(result, paths["trajectory"])
    write_summary_json(result, paths["summary"], extra=extra_summary)
    write_mot(result, paths["motion"])
    if title is None:
        title = f"kneesim simulation ({result.solver or 'solver ?'}, status {result.status})"
    plot_trajectory_png(result, paths["plot"], title=title)
    return paths
