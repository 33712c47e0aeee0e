"""The surrogate with an EF fallback: where the surrogate's own error estimate says it is
wrong, the query goes to the model it replaces.

One job: :class:`FallbackContactModel`, a :class:`kneesim.contact.base.ContactModel` that
answers each query with the surrogate's loads, unless

- the query is outside the surrogate's training boxes (or the surrogate says lift-off), or
- any load's fast interpolation-error estimate (:meth:`SurrogateContactModel.loads_with_sd`
  without its noise floor: the local simple-Kriging sd, calibrated on the refinement's EF
  check) exceeds its tolerance,

in which case it returns the fallback model's loads (EF) for that query, exactly; between
``blend`` x the tolerance and the tolerance it returns a smoothstep blend of the two (the
switch made continuous). It counts queries, fallbacks by reason and blends
(:meth:`FallbackContactModel.statistics`), which a simulation reports. The idea is Halloran et al. 2009's adaptive surrogate (FE called where the surrogate
had no data, 5 % of steps there).

Default tolerance: half the seed's maximum-error bound per load (7.5 N, 125 N·mm), i.e. a
query falls back where twice the estimate (~95 % of errors) would pass the study's max-error
bound. The noise floor is left out of the decision: it is the EF model's own roughness
between nearby poses, which EF at the query would not remove.

Why a blend band (default from half the tolerance): a hard switch puts a step in the load the
integrator sees wherever the estimate crosses the tolerance, as large as the surrogate's error
there (~the tolerance); on the stiffest baselines (the ultracongruent design's EF Fy moves ~9 N
per µm) that step alone moved a seed figure past its bound (measured on the family:
docs/surrogate.md, "The fast estimate and the EF fallback"). ``blend=1`` is the hard switch.

It has no compiled path (the EF model has none): the simulator calls it back from the compiled
integrator, so a run costs Python per query even where nothing falls back.
"""
from __future__ import annotations

import numpy as np

from kneesim.contact.base import ContactModel, as_contact_model
from kneesim.surrogate.targets import LOAD_NAMES, SEED_MAX_BOUND

__all__ = ["DEFAULT_BLEND", "FallbackContactModel", "fallback_blend", "fallback_tolerance"]

DEFAULT_BLEND = 0.5  # where blending starts, a fraction of the tolerance (module docstring: why)


def fallback_tolerance(tolerance) -> np.ndarray:
    """Per load tolerance (6,) [Fx, Fy, Fz N, Tx, Ty, Tz N·mm] on the error estimate from
    ``tolerance``: a factor (-) on half the seed's maximum-error bound per load (1: 7.5 N,
    125 N·mm), or {load name: N or N·mm} (missing loads: never)."""
    if isinstance(tolerance, dict):
        bad = sorted(set(tolerance) - set(LOAD_NAMES))
        if bad:
            raise ValueError(f"fallback tolerance: unknown load(s) {bad}; loads are {list(LOAD_NAMES)}")
        tol = np.array([float(tolerance.get(n, np.inf)) for n in LOAD_NAMES])
    else:
        factor = float(tolerance)
        if not factor > 0:
            raise ValueError(f"fallback tolerance factor must be > 0 (x half the seed max-error bound), "
                             f"got {tolerance!r}")
        tol = factor * 0.5 * np.array([SEED_MAX_BOUND[n] for n in LOAD_NAMES])
    if np.any(~(tol > 0)):
        raise ValueError(f"fallback tolerances must be > 0 (N, N·mm), got {tol.tolist()}")
    return tol


def fallback_blend(blend) -> float:
    """``blend`` (-) as a float after checking it: where blending starts, as a fraction of the
    tolerance, in (0, 1] (1: a hard switch)."""
    value = float(blend)
    if not 0.0 < value <= 1.0:
        raise ValueError(f"fallback blend must be in (0, 1] (a fraction of the tolerance; 1: a hard switch), "
                         f"got {blend!r}")
    return value


class FallbackContactModel(ContactModel):
    """Surrogate loads, EF loads where the surrogate's error estimate exceeds ``tolerance``.

    surrogate: a :class:`kneesim.surrogate.model.SurrogateContactModel`; fallback: the model it
    replaces (any :class:`ContactModel`, e.g. the EF model it was built from); tolerance: a
    factor (-) on half the seed max-error bound per load (1.0: 7.5 N, 125 N·mm) or {load: N or N·mm}
    (:func:`fallback_tolerance`); blend: where, as a fraction (-) of the tolerance, blending
    starts (0.5, default: with r = max over loads of estimate / tolerance, r <= blend gives the
    surrogate's loads, r >= 1 the fallback's exactly, between them (1 - w) surrogate + w
    fallback with w the C1 smoothstep of (r - blend) / (1 - blend); 1.0: a hard switch);
    neighbours: the local estimate's count (None: the one the surrogate was calibrated with);
    outside: also fall back for queries outside the training boxes or at a surrogate lift-off
    (default True); record: keep the pose and fallback loads of every query that evaluated the
    fallback, fallen back or blended (:meth:`recorded`: the refinement adds them as training
    points).

    ``loads(pose)``: (6,) [Fx, Fy, Fz N, Tx, Ty, Tz N·mm] at pose (6,) [mm, deg].
    ``statistics()``: running counts ``queries``, ``fallbacks`` (answered by the fallback
    alone), ``fallbacks_outside_box``, ``fallbacks_above_tolerance``, ``blended`` (answered by
    a blend: the fallback evaluated too) and per load ``above_tolerance_<name>``.
    """

    def __init__(self, surrogate, fallback, tolerance=1.0, neighbours: int | None = None, outside: bool = True,
                 record: bool = False, blend: float = DEFAULT_BLEND):
        self.surrogate = surrogate
        self.fallback = as_contact_model(fallback)
        self.tolerance = fallback_tolerance(tolerance)
        self.blend = fallback_blend(blend)
        self.neighbours = neighbours
        self.outside = bool(outside)
        self._recorded = [] if record else None
        self._counts = {"queries": 0, "fallbacks": 0, "fallbacks_outside_box": 0, "fallbacks_above_tolerance": 0,
                        "blended": 0, **{f"above_tolerance_{n}": 0 for n in LOAD_NAMES}}

    def decide(self, pose) -> tuple[np.ndarray, np.ndarray, bool, np.ndarray]:
        """(surrogate loads (6,), interpolation-error estimate (6,) N / N·mm, inside (bool),
        above (6,) bool): what :meth:`loads` decides on, without calling the fallback."""
        loads, sd, inside = self.surrogate.loads_with_sd(pose, self.neighbours, include_noise=False)
        return loads, sd, inside, sd > self.tolerance

    def weight(self, sd) -> float:
        """The fallback's weight (-) in the answer for interpolation-error estimates sd (6,)
        N / N·mm: 0 at or below ``blend`` x the tolerance, 1 at or above it, smoothstep between."""
        r = float(np.max(np.asarray(sd, dtype=float) / self.tolerance))
        if r <= self.blend:
            return 0.0
        if r >= 1.0:
            return 1.0
        u = (r - self.blend) / (1.0 - self.blend)
        return u * u * (3.0 - 2.0 * u)

    def loads(self, pose) -> np.ndarray:
        loads, sd, inside, above = self.decide(pose)
        c = self._counts
        c["queries"] += 1
        for name, a in zip(LOAD_NAMES, above):
            c[f"above_tolerance_{name}"] += bool(a)
        w = None  # None: the fallback alone
        if above.any():
            c["fallbacks_above_tolerance"] += 1
        elif self.outside and not inside:
            c["fallbacks_outside_box"] += 1
        else:
            w = self.weight(sd)
            if w == 0.0:
                return loads
        out = np.asarray(self.fallback.loads(pose), dtype=float)
        if self._recorded is not None:
            self._recorded.append((np.array(pose, dtype=float), out.copy()))
        if w is None:
            c["fallbacks"] += 1
            return out
        c["blended"] += 1
        return (1.0 - w) * np.asarray(loads, dtype=float) + w * out

    def recorded(self) -> tuple[np.ndarray, np.ndarray]:
        """(poses (m, 6) [mm, deg], fallback loads (m, 6) [N, N·mm]) of every query that fell
        back, in order (empty unless made with ``record=True``)."""
        rows = self._recorded or []
        return (np.array([p for p, _ in rows]).reshape(-1, 6), np.array([L for _, L in rows]).reshape(-1, 6))

    def statistics(self) -> dict:
        return dict(self._counts)

    def static_guess(self):
        return self.surrogate.static_guess()

    def __repr__(self) -> str:
        return (f"FallbackContactModel(tolerance={self.tolerance.tolist()} N / N·mm, blend={self.blend}, "
                f"outside={self.outside}, fallback={type(self.fallback).__name__})")
