"""The surrogate's error estimate along its own simulated trajectory, and the EF check there.

At every output row of a surrogate simulation: the surrogate's loads, its error estimate
(:meth:`kneesim.surrogate.model.SurrogateContactModel.load_sd`, the calibrated Kriging sd) and
the EF model's loads at the same pose - an independent check of the contact model where the
surrogate's dynamics went (the comparison of the two dynamic simulations measures where each
model took its own motion). Written as ``ef_check.csv`` (one row per state) and
``error_estimate.png`` (per load: |EF - surrogate| and 2 sd over the cycle), summarised in the
report (per load RMSE, largest error, fraction within 2 sd). Also the fast local estimate
the EF fallback decides on (``SurrogateContactModel.loads_with_sd``) and how many states it puts
above the fallback tolerance (:func:`kneesim.surrogate.fallback.fallback_tolerance`, default
half the seed max-error bound per load): the queries a fallback run would have sent to EF.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from kneesim.surrogate.fallback import fallback_tolerance
from kneesim.surrogate.refine import LOAD_NAMES, ef_check

CSV_NAME, PNG_NAME = "ef_check.csv", "error_estimate.png"
_UNITS = {"Fx": "N", "Fy": "N", "Fz": "N", "Tx": "Nmm", "Ty": "Nmm", "Tz": "Nmm"}


def surrogate_ef_check(surrogate, ef_model, result, tolerance=1.0) -> dict:
    """EF check at every row of ``result`` (the surrogate's SimulationResult): {"time_s" (m,),
    the :func:`kneesim.surrogate.refine.ef_check` arrays, "fast_sd" (m, 6) the fallback's fast
    estimate, "summary": JSON-able per-load stats, the number of states, how the estimate is
    calibrated, and the states above the fallback ``tolerance`` (:func:`fallback_tolerance`)}."""
    check = ef_check(surrogate, ef_model, result.pose)
    raw = np.array([surrogate.loads_with_sd(p, calibrated=False)[1] for p in check["poses"]]).reshape(-1, 6)
    fast = surrogate.calibrated_sd(raw, fast=True)
    interp = surrogate.calibrated_sd(raw, include_noise=False, fast=True)
    tol = fallback_tolerance(tolerance)
    above = interp > tol  # what the fallback decides on
    ok = np.isfinite(check["ef"])
    err = np.abs(check["ef"] - check["surrogate"])
    fast_stats = {n: {"median_N_or_Nmm": float(np.median(fast[:, j])) if len(fast) else None,
                      "within_2sd": float(np.mean(err[ok[:, j], j] <= 2.0 * fast[ok[:, j], j])) if ok[:, j].any() else None,
                      "states_above_tolerance": int(np.count_nonzero(above[:, j])), "tolerance": float(tol[j])}
                  for j, n in enumerate(LOAD_NAMES)}
    summary = {"n_states": int(len(result.pose)), "sd_calibration": surrogate.sd_calibration,
               "what": "EF loads at the surrogate simulation's own states vs the surrogate's loads there",
               "per_load": check["stats"],
               "within_2sd_all": float(np.nanmean(np.where(ok, err <= 2.0 * check["sd"], np.nan))),
               "fast_estimate": {"what": "the EF fallback's local estimate (loads_with_sd) at the same states",
                                 "neighbours": surrogate.fast_sd_scale["neighbours"],
                                 "calibrated": bool(surrogate.meta.get("fast_sd_scale")),
                                 "states_above_tolerance": int(np.count_nonzero(above.any(axis=1))),
                                 "per_load": fast_stats}}
    return {**check, "fast_sd": fast, "time_s": np.asarray(result.time_s, dtype=float), "summary": summary}


def write_ef_check(check: dict, out_dir) -> tuple[Path, Path]:
    """``ef_check.csv`` and ``error_estimate.png`` in ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    header = ["time_s"] + [f"{n}_{s}_{_UNITS[n]}" for s in ("ef", "surrogate", "sd", "fast_sd") for n in LOAD_NAMES]
    with open(out_dir / CSV_NAME, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for k, t in enumerate(check["time_s"]):
            w.writerow([f"{t:.6g}"] + [f"{v:.9g}" for v in (*check["ef"][k], *check["surrogate"][k], *check["sd"][k],
                                                             *check["fast_sd"][k])])
    return out_dir / CSV_NAME, _plot(check, out_dir / PNG_NAME)


def _plot(check: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = check["time_s"]
    pct = 100.0 * (t - t[0]) / max(t[-1] - t[0], 1e-12)
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), constrained_layout=True)
    for j, (name, ax) in enumerate(zip(LOAD_NAMES, axes.ravel())):
        err = np.abs(check["ef"][:, j] - check["surrogate"][:, j])
        ax.fill_between(pct, 0, 2.0 * check["sd"][:, j], color="tab:blue", alpha=0.25, label="2 sd (estimate)")
        ax.plot(pct, 2.0 * check["fast_sd"][:, j], color="tab:orange", lw=0.9, ls="--",
                label="2 sd (fast local estimate, fallback)")
        tol = check["summary"]["fast_estimate"]["per_load"][name]["tolerance"]
        ax.axhline(2.0 * tol, color="tab:red", lw=0.8, ls=":", label="2 x fallback tolerance (its interpolation part)")
        ax.plot(pct, err, color="black", lw=1.0, label="|EF - surrogate| at the same pose")
        st = check["stats"][name]
        ax.set_title(f"{name}: RMSE {st['rmse']:.3g}, {100 * st['within_2sd']:.0f} % within 2 sd", fontsize=10)
        ax.set_ylabel(_UNITS[name].replace("Nmm", "N·mm"))
        ax.set_xlabel("gait cycle (%)")
        ax.set_xlim(0, 100)
        ax.grid(alpha=0.3)
        if j == 0:
            ax.legend(fontsize=8)
    fig.suptitle("Surrogate error estimate along its own trajectory, checked by EF at the same states")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
