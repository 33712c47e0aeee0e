"""The study's published figures (the seed abstract) and the check of a run against them.

Results (seed abstract): RMSE of translations/rotations < 0.1 mm / 0.3 deg and maximum absolute
error < 0.3 mm / 1 deg; forces/torques RMSE < 3 N / 110 N·mm and maximum error < 15 N /
250 N·mm; CPU time 17 min (EF) vs < 20 s (surrogate), a factor of 51.
"""

from __future__ import annotations

SEED_BOUNDS = {
    "rmse": {"translation_mm": 0.1, "rotation_deg": 0.3, "force_N": 3.0, "torque_Nmm": 110.0},
    "mae": {"translation_mm": 0.3, "rotation_deg": 1.0, "force_N": 15.0, "torque_Nmm": 250.0},
    "cpu_s": {"ef_simulation": 17 * 60.0, "surrogate_simulation": 20.0},
    "speedup": 51.0,
}

# Which bound applies to which compared column (the suffix carries the unit).
_KIND_OF_SUFFIX = {"_mm": "translation_mm", "_deg": "rotation_deg", "_N": "force_N", "_Nmm": "torque_Nmm"}


def kind_of(column: str) -> str:
    """``"xt_mm" -> "translation_mm"``, ``"Tx_Nmm" -> "torque_Nmm"`` and so on."""
    for suffix in ("_Nmm", "_mm", "_deg", "_N"):  # _Nmm before _mm and _N
        if column.endswith(suffix):
            return _KIND_OF_SUFFIX[suffix]
    raise ValueError(f"no seed bound for column {column!r}")


def figure_ratios(errors: dict) -> dict:
    """{"rmse:<column>" | "mae:<column>": error / the seed bound of its kind (-)} for every
    compared column with a bound (< 1 meets it): the per-column figures (24 for the six pose and
    six load columns) that the per-implant tables count."""
    ratios = {}
    for metric in ("rmse", "mae"):
        for col, v in errors[metric].items():
            k = kind_of(col)
            if k in SEED_BOUNDS[metric]:
                ratios[f"{metric}:{col}"] = v / SEED_BOUNDS[metric][k]
    return ratios


def check_against_seed(errors: dict, speedup: float | None, complete: bool = True) -> dict:
    """Per seed figure: the study's bound, this run's worst value, and whether it meets it.

    ``errors``: ``{"rmse": {col: v}, "mae": {col: v}}`` from :func:`kneesim.study.compare.compare`.
    The prescribed flexion ``zr`` is included (its error should be ~0). ``complete``: whether the
    surrogate simulation covered the whole run; if not, ``speedup`` is None (not measured) and
    nothing is met (``out["complete"]`` says so), whatever the errors over the part it covered.
    """
    out: dict = {}
    for metric in ("rmse", "mae"):
        worst: dict[str, tuple[float, str]] = {}
        for col, v in errors[metric].items():
            k = kind_of(col)
            if k not in worst or v > worst[k][0]:
                worst[k] = (v, col)
        out[metric] = {
            k: {
                "seed_bound": bound,
                "this_run": worst[k][0],
                "worst_column": worst[k][1],
                "meets": bool(worst[k][0] < bound),
            }
            for k, bound in SEED_BOUNDS[metric].items()
        }
    if not complete:
        for metric in ("rmse", "mae"):
            for row in out[metric].values():
                row["meets"] = False
    out["speedup"] = {
        "seed_value": SEED_BOUNDS["speedup"],
        "this_run": None if speedup is None else float(speedup),
        "meets": speedup is not None and bool(speedup > SEED_BOUNDS["speedup"]),
    }
    out["complete"] = bool(complete)
    out["all_met"] = complete and all(
        v["meets"] for m in ("rmse", "mae") for v in out[m].values()
    ) and out["speedup"]["meets"]
    return out
