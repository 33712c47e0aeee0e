"""The study's Figure 1: six motions and six loads over the cycle, EF and surrogate overlaid,
plus an EF pressure-map snapshot of both compartments at the peak axial load."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from kneesim.dynamics.result import SimulationResult  # noqa: E402
from kneesim.geometry.grid import LATERAL, MEDIAL, ElementGrid  # noqa: E402
from kneesim.geometry.pose import LOAD_NAMES, LOAD_UNITS, POSE_NAMES, POSE_UNITS  # noqa: E402

_STYLE = {0: dict(color="k", lw=2.0), 1: dict(color="tab:red", lw=1.3, ls="--")}
_UNIT_LABEL = {"mm": "mm", "deg": "deg", "N": "N", "Nmm": "N·mm"}
_LONG = {
    "xt": "xt (AP)", "yt": "yt (SI)", "zt": "zt (ML)", "xr": "xr (VV)", "yr": "yr (IE)",
    "zr": "zr (flexion)", "Fx": "Fx (AP)", "Fy": "Fy (SI)", "Fz": "Fz (ML)", "Tx": "Tx (VV)",
    "Ty": "Ty (IE)", "Tz": "Tz (FE)",
}


def _percent(result: SimulationResult, period_s: float) -> np.ndarray:
    t = np.asarray(result.time_s) - result.time_s[0]
    return 100.0 * t / period_s


def _pressure_summary(ax, grid: ElementGrid, p: np.ndarray) -> None:
    """Per-compartment figures of the pressure map as text: axial force (N, from pressure x
    area x the normal's y part), contact area (mm^2), peak pressure (MPa)."""
    ax.axis("off")
    lines = ["At peak axial load (EF):", ""]
    for comp, label in ((MEDIAL, "medial"), (LATERAL, "lateral")):
        sel = (grid.compartment == comp) & (p > 0)
        fy = float(np.sum(p[sel] * grid.areas[sel] * grid.normals[sel, 1]))
        area = float(np.sum(grid.areas[sel]))
        peak = float(p[sel].max()) if sel.any() else 0.0
        lines += [f"{label}:  {fy:,.0f} N on {area:,.0f} mm²", f"    peak {peak:.1f} MPa", ""]
    ax.text(0.0, 0.9, "\n".join(lines), va="top", ha="left", fontsize=11, family="monospace",
            transform=ax.transAxes)


def plot_figure1(
    results: dict[str, SimulationResult],
    path: Path,
    period_s: float = 1.0,
    pressure: tuple[ElementGrid, np.ndarray, float] | None = None,
    title: str = "",
) -> Path:
    """Write the comparison figure to ``path`` (PNG).

    results: label -> simulation (first one drawn solid black, as the reference).
    pressure: optional ``(grid, pressure_MPa (n,), time_s)``: the EF pressure map drawn below.
    """
    rows = 5 if pressure is not None else 4
    heights = [1.0] * 4 + ([1.5] if pressure is not None else [])
    fig = plt.figure(figsize=(13, 3.0 * sum(heights)), constrained_layout=True)
    gs = fig.add_gridspec(rows, 3, height_ratios=heights)
    names = list(POSE_NAMES) + list(LOAD_NAMES)
    units = list(POSE_UNITS) + list(LOAD_UNITS)
    percent = {label: _percent(res, period_s) for label, res in results.items()}
    x_max = 100 * max(1, round((results[next(iter(results))].time_s[-1]) / period_s))
    for k, (name, unit) in enumerate(zip(names, units)):
        ax = fig.add_subplot(gs[k // 3, k % 3])
        for i, (label, res) in enumerate(results.items()):
            data = res.pose[:, k] if k < 6 else res.loads[:, k - 6]
            ax.plot(percent[label], data, label=label, **_STYLE.get(i, {}))
        ax.set_title(_LONG[name], fontsize=10)
        ax.set_ylabel(_UNIT_LABEL[unit])
        ax.set_xlabel("gait cycle (%)")
        ax.set_xlim(0, x_max)
        ax.grid(alpha=0.3)
        if k == 0:
            ax.legend(fontsize=9)
    if pressure is not None:
        grid, p, t = pressure
        ax = fig.add_subplot(gs[4, :2])
        ax.set_anchor("W")
        vmax = max(float(np.max(p)), 1e-9)
        sc = None
        for comp in (MEDIAL, LATERAL):
            sel = grid.compartment == comp
            c = grid.centers[sel]
            # view from above, ML (z) horizontal and AP (x) vertical; each compartment is
            # triangulated on its own so that no triangle bridges the gap between them
            sc = ax.tripcolor(c[:, 2], c[:, 0], p[sel], shading="gouraud", cmap="inferno",
                              vmin=0.0, vmax=vmax)
        ax.set_aspect("equal")
        ax.set_xlabel("z, medial(-) to lateral(+) (mm)")
        ax.set_ylabel("x, posterior to anterior (mm)")
        ax.set_title(f"EF contact pressure at peak axial load (t = {t:.3f} s), both compartments")
        fig.colorbar(sc, ax=ax, label="pressure (MPa)", shrink=0.9)
        _pressure_summary(fig.add_subplot(gs[4, 2]), grid, p)
    if title:
        fig.suptitle(title)
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
