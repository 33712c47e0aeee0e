"""The study's published figures (the seed abstract) as the surrogate layer needs them: the
per-load rows for the refinement's stop test and the EF fallback's tolerance, and the whole
table with :func:`figure_ratios` for the refinement's check of its runs against the EF baseline.
The surrogate layer may not import the study layer, so the table lives here;
``kneesim.study.bounds`` re-exports it beside the study's check of a run.

Results (seed abstract): RMSE of translations/rotations < 0.1 mm / 0.3 deg and maximum absolute
error < 0.3 mm / 1 deg; forces/torques RMSE < 3 N / 110 N·mm and maximum error < 15 N /
250 N·mm; CPU time 17 min (EF) vs < 20 s (surrogate), a factor of 51.
"""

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
    six load columns) that the per-implant tables count. ``errors``: ``{"rmse": {col: v},
    "mae": {col: v}}`` from :func:`kneesim.dynamics.compare.compare`."""
    ratios = {}
    for metric in ("rmse", "mae"):
        for col, v in errors[metric].items():
            k = kind_of(col)
            if k in SEED_BOUNDS[metric]:
                ratios[f"{metric}:{col}"] = v / SEED_BOUNDS[metric][k]
    return ratios


LOAD_NAMES = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
# The seed's bounds per load, from the table: RMSE 3 N, 110 N·mm; maximum error 15 N, 250 N·mm.
SEED_RMSE_BOUND = {n: SEED_BOUNDS["rmse"]["force_N" if n[0] == "F" else "torque_Nmm"] for n in LOAD_NAMES}
SEED_MAX_BOUND = {n: SEED_BOUNDS["mae"]["force_N" if n[0] == "F" else "torque_Nmm"] for n in LOAD_NAMES}
