"""How much of each seed bound a small, known contact-load error already uses on this implant.

The seed's bounds compare two dynamic simulations, so they measure the surrogate's load errors
through the machine's dynamics, which may amplify them: a free varus-valgus or a soft IE
restraint turns a small load error into a shifted motion, and a shifted fast transient into a
large maximum error. How much depends on the implant and the loading, not on the surrogate.
This check measures it with the EF model itself: the EF baseline is rerun with one load
offset by a small constant (by default a tenth of its seed RMSE bound: 0.3 N or 11 N·mm) and
compared with the unperturbed baseline by the same 24 figures. A ratio near 1 says that a
surrogate with errors of that size, however accurate otherwise, cannot meet that bound; the
report then states the error level the bounds really ask for (docs/surrogate.md, "How
sensitive the baseline is").

Why a constant offset: it is the simplest error a surrogate makes (a bias) and needs no model
of its own; the response is measured, not linearised, because the maximum-error figures come
from fast transients where the dynamics are far from linear.

With ``refined_model`` (the same EF model on a finer grid) the baseline is also rerun with it
and compared the same way: the EF model's own discretisation error at the study's grid, in the
seed's figures. Where that misses a bound, the bound is finer than the reference the surrogate
is measured against.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kneesim.contact.base import ContactModel
from kneesim.study.bounds import figure_ratios
from kneesim.dynamics.compare import compare
from kneesim.surrogate.targets import LOAD_NAMES, SEED_RMSE_BOUND


class OffsetContact(ContactModel):
    """``model``'s loads plus a constant ``offset`` (6,) [Fx, Fy, Fz N, Tx, Ty, Tz N·mm] at every
    pose; its static guess is the model's own."""

    __slots__ = ("model", "offset")

    def __init__(self, model: ContactModel, offset):
        self.model = model
        self.offset = np.asarray(offset, dtype=float).reshape(6)

    def loads(self, pose) -> np.ndarray:
        return self.model.loads(pose) + self.offset

    def static_guess(self):
        return self.model.static_guess()


def offset_label(name: str, value: float) -> str:
    """``"Fz 0.3 N"``, ``"Ty 11 N·mm"``: an offset load with its value and unit."""
    return f"{name} {value:g} {'N' if name.startswith('F') else 'N·mm'}"


def offsets(fraction: float) -> dict:
    """{load name: offset (6,)} - one load at a time, ``fraction`` x its seed RMSE bound."""
    out = {}
    for k, name in enumerate(LOAD_NAMES):
        v = np.zeros(6)
        v[k] = fraction * SEED_RMSE_BOUND[name]
        out[name] = v
    return out


def _rerun(model, ef_result, run: dict) -> dict:
    from kneesim.dynamics.simulate import simulate

    result = simulate(model, progress=False, **run)
    ratios = figure_ratios(compare(ef_result, result))
    worst = max(ratios, key=ratios.get)
    return {"status": result.status, "figure_ratios": ratios, "worst_figure": worst,
            "worst_ratio": float(ratios[worst]), "figures_met": sum(r < 1 for r in ratios.values())}


def baseline_sensitivity(ef_model, ef_result, run: dict, fraction: float = 0.1, loads=LOAD_NAMES,
                         refined_model=None, refined_grid=None) -> dict:
    """Rerun the EF baseline ``ef_result`` (its run: ``run``, keyword arguments of
    :func:`kneesim.dynamics.simulate.simulate`) once per load with that load offset by
    ``fraction`` x its seed RMSE bound, and compare each with the baseline (``loads``: which of
    Fx..Tz, one run each; default all six).

    Returns {"fraction", "per_load": {name: {"offset" (N or N·mm), "status", "figure_ratios"
    {figure: error / seed bound}, "worst_figure", "worst_ratio"}}, "worst": {"load", "figure",
    "ratio"}}: the largest share of any bound that one such offset used; with ``refined_model``
    also "grid": {"grid" (``refined_grid``, elements per compartment), "status",
    "figure_ratios", "worst_figure", "worst_ratio", "figures_met"}. A run that did not finish
    has status "diverged" (its figures are then over the part it covered)."""
    if not (0.0 < fraction < 1.0):
        raise ValueError(f"baseline_sensitivity: fraction must be in (0, 1), got {fraction!r}")
    unknown = sorted(set(loads) - set(LOAD_NAMES))
    if unknown or not loads:
        raise ValueError(f"baseline_sensitivity: loads must be some of {LOAD_NAMES}, got {tuple(loads)}")
    per_load = {}
    for name, offset in offsets(fraction).items():
        if name not in loads:
            continue
        per_load[name] = {"offset": float(offset[LOAD_NAMES.index(name)]),
                          **_rerun(OffsetContact(ef_model, offset), ef_result, run)}
    load = max(per_load, key=lambda n: per_load[n]["worst_ratio"])
    out = {"fraction": float(fraction), "per_load": per_load,
           "worst": {"load": load, "figure": per_load[load]["worst_figure"], "ratio": per_load[load]["worst_ratio"]}}
    if refined_model is not None:
        out["grid"] = {"grid": None if refined_grid is None else [int(v) for v in refined_grid],
                       **_rerun(refined_model, ef_result, run)}
    return out


def plot_sensitivity(sensitivity: dict, path) -> Path:
    """``sensitivity`` (:func:`baseline_sensitivity`'s result) as a PNG at ``path``: one row per
    rerun (each offset load, then the finer grid), one column per seed figure, the colour the
    error / seed bound (capped at 3), cells at or over 1 outlined and labelled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(offset_label(name, row["offset"]), row["figure_ratios"])
            for name, row in sensitivity["per_load"].items()]
    if sensitivity.get("grid"):
        g = sensitivity["grid"]
        rows.append((f"EF grid {'x'.join(str(v) for v in g['grid']) if g['grid'] else 'finer'}", g["figure_ratios"]))
    figures = list(rows[0][1])
    values = np.array([[r[f] for f in figures] for _, r in rows])
    fig, ax = plt.subplots(figsize=(14, 1.2 + 0.45 * len(rows)), constrained_layout=True)
    image = ax.imshow(np.minimum(values, 3.0), cmap="Reds", vmin=0.0, vmax=3.0, aspect="auto")
    for i, j in zip(*np.nonzero(values >= 1.0)):
        ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, lw=1.5, color="black"))
        ax.text(j, i, f"{values[i, j]:.1f}", ha="center", va="center", fontsize=7,
                color="white" if values[i, j] > 2.0 else "black")  # readable on the dark cells
    ax.set_xticks(range(len(figures)), [f.replace("mae:", "max ").replace("rmse:", "RMSE ") for f in figures],
                  rotation=90, fontsize=8)
    ax.set_yticks(range(len(rows)), [label for label, _ in rows], fontsize=8)
    fig.colorbar(image, ax=ax, label="error / seed bound (1 uses the whole bound)")
    ax.set_title("The EF baseline rerun with one small load offset (rows) or on a finer grid, against itself: "
                 "how much of each seed bound that alone uses", fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
