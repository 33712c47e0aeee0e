"""Summary outputs of one simulated cycle: the numbers a Monte Carlo study tabulates per sample.

One job: reduce a trajectory table (the columns of trajectory.csv,
``kneesim.dynamics.output.WRITTEN_COLUMNS``) to named scalars:

- ``peak_<col>``, ``min_<col>``, ``range_<col>`` (max, min, max - min over the cycle) of every
  motion and load column (``xt_mm`` ... ``zr_deg``, ``Fx_N`` ... ``Tz_Nmm``) and of every further
  column of the writer's table that :data:`TABLE_COLUMNS` names (per-compartment ``medial_*`` /
  ``lateral_*`` forces; NaN where a run has none);
- ``ap_excursion_mm``: range of the tibial carriage's AP translation (machine coordinate ``a``,
  mm), ``ie_range_deg``: range of its IE rotation (``psi``, deg) - what the simulator measures.

The applied inputs (axial force, AP force, IE torque) and time are not summarised: they are the
inputs, not results. The wear rate per sample (``kneesim montecarlo --wear``) is not computed
here: it needs the EF model's pressures, not only the table (``kneesim.study.montecarlo``).
"""

from __future__ import annotations

import numpy as np

from kneesim.dynamics.machine import machine_coordinates
from kneesim.dynamics.output import APPLIED_COLUMNS, WRITTEN_COLUMNS, _result_table
from kneesim.geometry.pose import POSE_COLUMNS

# The columns of trajectory_table(): the writer's table, in its order, per-compartment columns
# included (NaN for a surrogate run, which gives loads, not pressures).
TABLE_COLUMNS = WRITTEN_COLUMNS
CHANNELS = tuple(c for c in TABLE_COLUMNS if c != "time_s" and c not in APPLIED_COLUMNS)
OUTPUT_NAMES = tuple(f"{k}_{c}" for c in CHANNELS for k in ("peak", "min", "range")) + (
    "ap_excursion_mm", "ie_range_deg")
_POSE_IDX = [TABLE_COLUMNS.index(c) for c in POSE_COLUMNS]
_CHANNEL_IDX = [TABLE_COLUMNS.index(c) for c in CHANNELS]


def trajectory_table(result) -> np.ndarray:
    """(n, len(TABLE_COLUMNS)) table of a SimulationResult: the writer's own table (the
    trajectory.csv columns), its first ``len(TABLE_COLUMNS)`` columns."""
    return _result_table(result)[:, :len(TABLE_COLUMNS)]


def summarize(table) -> np.ndarray:
    """(len(OUTPUT_NAMES),) outputs of one cycle's ``table``. Rows past the end of a run (time
    NaN: padding after a divergence) are ignored; a column with no value in the run (e.g. a
    per-compartment figure a surrogate does not give) has NaN outputs."""
    T = np.asarray(table, dtype=float)
    T = T[np.isfinite(T[:, TABLE_COLUMNS.index("time_s")])]
    out = np.full(len(OUTPUT_NAMES), np.nan)
    if T.shape[0] == 0:
        return out
    for j, col in enumerate(_CHANNEL_IDX):
        v = T[:, col]
        v = v[np.isfinite(v)]
        if v.size:
            out[3 * j:3 * j + 3] = v.max(), v.min(), v.max() - v.min()
    mc = machine_coordinates(T[:, _POSE_IDX])
    out[-2:] = np.ptp(mc[:, 0]), np.ptp(mc[:, 2])
    return out
