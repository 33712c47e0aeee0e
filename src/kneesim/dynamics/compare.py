"""Errors of one simulation against another (surrogate vs EF) on the same time grid.

As in the study: RMSE over the cycle and MAE = *maximum* absolute error over the cycle.
"""

from __future__ import annotations

import numpy as np

from kneesim.dynamics.result import SimulationResult
from kneesim.geometry.pose import LOAD_COLUMNS, POSE_COLUMNS

COMPARED = POSE_COLUMNS + LOAD_COLUMNS  # xt_mm ... zr_deg, Fx_N ... Tz_Nmm


def _series(result: SimulationResult) -> np.ndarray:
    return np.hstack([result.pose, result.loads])  # (n, 12) in COMPARED order


def compare(reference: SimulationResult, other: SimulationResult) -> dict:
    """RMSE and max absolute error of ``other`` against ``reference``, per compared column.

    ``other`` is linearly interpolated onto the reference time grid (s) when the grids differ;
    only the time span both cover is compared. Returns ``{"rmse": {col: v}, "mae": {col: v},
    "n_samples": n, "t_span_s": [t0, t1]}`` in the columns' own units (mm, deg, N, N·mm).
    """
    t_ref = np.asarray(reference.time_s, dtype=float)
    t_oth = np.asarray(other.time_s, dtype=float)
    if t_ref.size < 2 or t_oth.size < 2:
        raise ValueError("compare needs at least two samples in each simulation")
    a = _series(reference)
    b = _series(other)
    same_grid = t_ref.shape == t_oth.shape and np.allclose(t_ref, t_oth, rtol=0, atol=1e-9)
    if not same_grid:
        keep = (t_ref >= t_oth[0] - 1e-12) & (t_ref <= t_oth[-1] + 1e-12)
        t_ref, a = t_ref[keep], a[keep]
        b = np.column_stack([np.interp(t_ref, t_oth, b[:, j]) for j in range(b.shape[1])])
    err = b - a
    rmse = np.sqrt(np.mean(err**2, axis=0))
    mae = np.max(np.abs(err), axis=0)
    return {
        "rmse": {c: float(v) for c, v in zip(COMPARED, rmse)},
        "mae": {c: float(v) for c, v in zip(COMPARED, mae)},
        "n_samples": int(t_ref.size),
        "t_span_s": [float(t_ref[0]), float(t_ref[-1])],
    }
