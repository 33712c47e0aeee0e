"""The check of a run against the study's published figures (the seed abstract). The table
itself (``SEED_BOUNDS``), ``kind_of`` and ``figure_ratios`` live in
:mod:`kneesim.surrogate.targets`, where the refinement needs them too; they are re-exported here.
"""

from __future__ import annotations

from kneesim.surrogate.targets import SEED_BOUNDS, figure_ratios, kind_of

__all__ = ["SEED_BOUNDS", "check_against_seed", "figure_ratios", "kind_of"]


def check_against_seed(errors: dict, speedup: float | None, complete: bool = True) -> dict:
    """Per seed figure: the study's bound, this run's worst value, and whether it meets it.

    ``errors``: ``{"rmse": {col: v}, "mae": {col: v}}`` from :func:`kneesim.dynamics.compare.compare`.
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
