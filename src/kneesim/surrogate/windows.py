"""Flexion windows: the direct stage's six loads, and the reference stage's yt, xr, as local
Kriging models, one per window of flexion, blended where windows meet.

One job: choose the windows from a training set (:func:`window_edges`, :func:`window_masks`)
and hold their models (:class:`FlexionWindows`; fitted by the refinement's refit,
:mod:`kneesim.surrogate.refine`, one shared-kernel group per window and stage), which
:class:`kneesim.surrogate.model.SurrogateContactModel` evaluates (packed:
:mod:`kneesim.surrogate.compiled`).

Why: a global model's query sums over every training point (the kernel's length scales span the
box, so none can be skipped), and that sum is the surrogate simulation's cost (issue 12,
docs/performance.md); on DM and the flat design the reference stage (the reduced pose's change
of coordinates) keeps most of the points too (1311 of 1471, 1008 of 1660). A gait cycle's loads change most with flexion (the shortest length scale
of the fitted kernels), so a model of the points within a window of flexion, fitted with its own
length scales and trends, predicts as well inside it and sums over a fraction of the points.
Between windows the two neighbours' predictions are blended by a C2 smoothstep over
``2 blend`` degrees of flexion, so the loads stay twice differentiable for the integrator; each
window is fitted on the points within ``2 blend`` of its edges too, so that both neighbours are
supported where they are blended.

No library offers this: a mixture of local Kriging experts over a partition chosen by the
training points is a few lines on top of :func:`kneesim.surrogate.kriging.fit_shared`.
Settings and their measured effect: docs/surrogate.md, "Flexion windows".
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FlexionWindows", "WINDOW_INPUT", "blend_weight", "window_edges", "window_masks", "window_of"]

# the window coordinate: flexion zr (deg), input 5 of both the reduced pose (forward stage) and
# the sample inputs (Fy, Tx, xt, zt, yr, zr) (reference stage)
WINDOW_INPUT = 5


@dataclass(frozen=True)
class FlexionWindows:
    """Local models of one stage.

    edges: (n_w - 1,) increasing window edges in flexion zr (deg); blend: half-width (deg) of
    the band around each edge where the two neighbours are blended (> 0); models: n_w dicts
    {output name: fitted Kriging}, each with every name of ``outputs`` (the direct stage's six
    loads of the reduced pose, or the reference stage's yt, xr of the sample inputs), each
    window's models sharing one kernel (``kriging.fit_shared``); input ``WINDOW_INPUT`` is
    flexion zr (deg) in both."""

    edges: tuple
    blend: float
    models: tuple
    outputs: tuple = ("Fy", "Tx", "Fx", "Fz", "Ty", "Tz")

    def __post_init__(self):
        edges = tuple(float(e) for e in self.edges)
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "blend", float(self.blend))
        object.__setattr__(self, "models", tuple(dict(m) for m in self.models))
        object.__setattr__(self, "outputs", tuple(self.outputs))
        if len(self.models) != len(edges) + 1:
            raise ValueError(f"FlexionWindows: {len(self.models)} windows need {len(self.models) - 1} edges, "
                             f"got {len(edges)}")
        if not (np.isfinite(self.blend) and self.blend > 0):
            raise ValueError(f"FlexionWindows: blend must be > 0 deg, got {self.blend!r}")
        if any(not np.isfinite(e) for e in edges) or any(b - a < 2 * self.blend for a, b in zip(edges, edges[1:])):
            raise ValueError(f"FlexionWindows: edges {edges} must be finite and at least 2 x blend = "
                             f"{2 * self.blend} deg apart (blend bands may not overlap)")
        for k, m in enumerate(self.models):
            missing = [n for n in self.outputs if n not in m]
            if missing:
                raise ValueError(f"FlexionWindows: window {k} has no model of {missing}")

    @property
    def n_windows(self) -> int:
        return len(self.models)

    def weights(self, zr) -> list:
        """[(window index, weight)] at flexion ``zr`` (deg): one window with weight 1, or two
        neighbours whose weights sum to 1 (the compiled evaluation's rule, :func:`window_of`)."""
        k, s = window_of(float(zr), self.edges, self.blend)
        if s <= 0.0:
            return [(k, 1.0)]
        if s >= 1.0:
            return [(k + 1, 1.0)]
        return [(k, 1.0 - s), (k + 1, s)]

    def predict(self, name: str, X) -> np.ndarray:
        """Output ``name``'s blended prediction (m,) at inputs X (m, d) (numpy ``Kriging.predict``
        of the window(s) at each row's flexion ``X[:, WINDOW_INPUT]``; the compiled evaluation's
        reference)."""
        return self._blend(X, lambda k, rows: self.models[k][name].predict(rows))

    def predict_sd(self, name: str, X) -> np.ndarray:
        """Output ``name``'s Kriging sd (m,) at X (m, d), the windows' own blended with the
        weights :meth:`predict` blends their predictions with."""
        return self._blend(X, lambda k, rows: self.models[k][name].predict_sd(rows))

    def _blend(self, X, evaluate) -> np.ndarray:
        """sum_k weight_k(row) evaluate(k, rows of window k) per row of X (m, d)."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        weight = np.zeros((len(X), self.n_windows))
        for i, zr in enumerate(X[:, WINDOW_INPUT]):
            for k, w in self.weights(zr):
                weight[i, k] = w
        out = np.zeros(len(X))
        for k in range(self.n_windows):
            rows = weight[:, k] > 0
            if rows.any():
                out[rows] += weight[rows, k] * evaluate(k, X[rows])
        return out


def blend_weight(s: float) -> float:
    """C2 smoothstep 6s^5 - 15s^4 + 10s^3 of s clipped to [0, 1]: 0 and 1 with zero first and
    second derivatives at the ends."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (s * (6.0 * s - 15.0) + 10.0)


def window_of(zr: float, edges, blend: float) -> tuple[int, float]:
    """(k, s): window k, blended with window k + 1 by weight s (0: window k alone) at flexion
    ``zr`` (deg). Mirrors ``compiled._window_weight`` (tested equal)."""
    for k, e in enumerate(edges):
        if zr < e - blend:
            return k, 0.0
        if zr <= e + blend:
            return k, blend_weight((zr - (e - blend)) / (2.0 * blend))
    return len(edges), 0.0


def window_edges(zr, points_per_window: int, blend: float) -> tuple:
    """Edges (deg) of about ``len(zr) / points_per_window`` windows of equal training counts in
    flexion ``zr`` (n,) (deg), at midpoints between neighbouring training values, dropping any
    closer than ``2 blend`` (a model's domain must hold its blend bands) or within
    ``2 blend`` of the data's ends. () when one window is all there is."""
    zr = np.sort(np.asarray(zr, dtype=float))
    n_w = int(round(len(zr) / max(int(points_per_window), 1)))
    edges: list = []
    for k in range(1, n_w):
        i = int(round(k * len(zr) / n_w))
        e = 0.5 * (zr[i - 1] + zr[i])
        if e - zr[0] < 2 * blend or zr[-1] - e < 2 * blend or (edges and e - edges[-1] < 2 * blend):
            continue
        edges.append(float(e))
    return tuple(edges)


def window_masks(zr, edges, blend: float) -> list:
    """Training points (bool (n,) each) of every window: those within ``2 blend`` deg of it in
    flexion ``zr`` (n,) (deg), so that both neighbours are supported where they are blended."""
    zr = np.asarray(zr, dtype=float)
    lo = (-np.inf,) + tuple(edges)
    hi = tuple(edges) + (np.inf,)
    return [(zr >= a - 2 * blend) & (zr <= b + 2 * blend) for a, b in zip(lo, hi)]
