"""The Kriging surrogate contact model, and its on-disk format (no pickle).

``SurrogateContactModel.loads(pose)`` follows the study: first ``Fy`` and ``Tx`` from the six pose
parameters ``(xt, yt, zt, xr, yr, zr)``, then ``Fx, Fz, Ty, Tz`` from the sample inputs
``(Fy, Tx, xt, zt, yr, zr)`` - the same column order the inverse models were trained with
(:data:`kneesim.surrogate.static.SAMPLE_NAMES`). That is the *two-stage* pipeline. A model of
the *direct* pipeline (``pipeline``, :class:`kneesim.surrogate.build.BuildSettings`) instead
has forward models of all six loads, functions of the same (reduced) pose, sharing one kernel:
one Kriging stage per call instead of two (docs/surrogate.md, "Pipelines"); its inverse models
are only ``yt`` and ``xr`` (the reference-load pose, static starts). Either is evaluated by
the one implementation of the pipeline, :func:`kneesim.surrogate.compiled.surrogate_loads_packed`, on the model's own
packed array - the same call the compiled simulator makes.

Reference-load pose (``reference_load``): ``Fy`` is a very stiff function of ``yt`` (tens of kN
per mm) along a ridge whose height moves by millimetres with flexion and AP position (4 mm over
the cycle for the built-in implant, whose femoral origin is on the posterior-condyle axis),
while the load itself moves ``yt`` by only ~0.1 mm. Kriging in raw pose coordinates must then
resolve a 0.1 mm feature sliding across a 4 mm box, and does so badly (leave-one-out RMSE of
``Fy`` ~240 N, ``Tx`` ~480 N·mm in the default study). So the forward models take the pose
measured from the *reference-load pose*: ``yt - yt_ref`` and ``xr - xr_ref``, where
``(yt_ref, xr_ref)`` are the inverse models' ``yt`` and ``xr`` at ``(Fy_ref, Tx_ref, xt, zt, yr,
zr)`` - the femoral height and varus-valgus angle at which the contact would carry the reference
load at this (xt, zt, yr, zr). That is a fixed, smooth change of coordinates built from the same
static analyses; ``Fy`` and ``Tx`` remain functions of the six pose parameters, now nearly
one-dimensional load-deflection curves (LOO RMSE ~11 N and ~130 N·mm). It costs one more
two-output Kriging evaluation per call.

Outside the training box the Kriging models continue linearly from the box face (see
:class:`kneesim.surrogate.kriging.Kriging`'s ``extrapolation``), and, when the model has a
``load_ratio_box`` (every build since format version 3), the loads are kept physical: no load at
all where the predicted ``Fy <= 0`` (the femur has lifted off: a contact cannot pull), and each
other load per unit axial load (``Fx/Fy``, ``Tx/Fy`` [mm], ...) clipped to the range the
training set spans, padded by a fraction of it. Inside the training data's envelope this
changes nothing; outside it, it stops an extrapolated shear force or torque from growing
without the axial load that carries it (on the shared real implant, a surrogate simulation ran
away at the end of swing, 170 N axial load, with ``Fx`` extrapolated to 5000 N). Queries
outside the training box (the forward models' pose box, or the inverse models' input box) are
counted, not warned about per call: ``out_of_box_count`` / ``query_count``, reset by
``reset_counters()``; a simulation reports them at its end.

On disk, a model is a directory ``MODEL/``:

- ``model.json``: ``format`` ("kneesim.surrogate"), ``format_version``, ``kneesim_version``,
  ``build_settings``, ``design_space``, ``contact`` (the ContactSpec it was built from, or
  null), ``cv_table``, ``chosen``, ``baseline_equilibrium_machine_q``, ``reference_load``,
  ``load_ratio_box``, ``models`` (per output: role, input names, every Kriging scalar and the
  names of its arrays), ``training`` (array names), ``arrays_file``, ``arrays_sha256``
  (SHA-256 of ``arrays.npz``) and ``checksums``: the SHA-256 of every other key's canonical
  JSON (one per model under ``models``), so any edit - including to ``arrays_sha256``, hence
  to the arrays - is caught and named.
- ``arrays.npz``: every Kriging array (``<output>.<key>``) and the training data
  (``train.indices``, ``train.inputs``, ``train.poses``, ``train.loads``), read with
  ``np.load(allow_pickle=False)``. It is written by hand with fixed zip timestamps, because
  ``np.savez`` stamps the current time into the archive: then the same build gives a
  byte-identical file and checksum.

A corrupt or truncated file, a checksum mismatch, a missing key, one of the wrong type, or an
older or newer ``format_version`` raises :class:`SurrogateFileError` naming the file and the
key; no stored setting is ever defaulted.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np

from kneesim.contact.base import ContactModel
from kneesim.geometry.pose import validate_pose
from kneesim.surrogate.compiled import (
    DIRECT_OUTPUTS,
    FORWARD_OUTPUTS,
    LOAD_OUTPUTS,
    REFERENCE_OUTPUTS,
    pack_surrogate,
    reduced_pose_packed,
    surrogate_load_variance_packed,
    surrogate_loads_packed,
)
from kneesim.surrogate.static import OUTPUT_NAMES, SAMPLE_NAMES
from kneesim.surrogate.windows import FlexionWindows

FORMAT = "kneesim.surrogate"
# 2: "reference_load"; 3: "load_ratio_box"; 4: "checksums" over every key, every setting stored;
# 5: the reference-stage models ("yt_ref", "xr_ref", role "reference") stored apart from the
# inverse ones, and each model's "support" (older files are refused: what they lack would have
# to be defaulted); 6: each model's "noise_bounds" (Kriging format 3: a nugget estimated as noise);
# 7: "pipeline" ("two-stage" or "direct": forward models of all six loads); 8: "windows" (null, or
# the flexion windows' edges and blend; their models "<load>@w<k>", role "window", and, with a
# reference load, "yt_ref@w<k>", "xr_ref@w<k>", role "reference_window")
FORMAT_VERSION = 8
PIPELINES = ("two-stage", "direct")
INVERSE_OUTPUTS = OUTPUT_NAMES  # Fx, Fz, Ty, Tz, yt, xr
POSE_INPUTS = ("xt", "yt", "zt", "xr", "yr", "zr")
LOAD_NAMES_6 = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")  # the columns of loads()
REFERENCE_SUFFIX = "_ref"  # file names of the reference-stage models: yt_ref, xr_ref
WINDOW_TAG = "@w"  # file names of the flexion windows' models: Fy@w0, ..., Tz@w<n-1>
LOCAL_SD_NEIGHBOURS = 32  # loads_with_sd: 1.0-1.2x the full sd median on built-in and DM (docs/surrogate.md)
MODEL_JSON, ARRAYS_NPZ = "model.json", "arrays.npz"
_TRAIN_KEYS = ("indices", "inputs", "poses", "loads")


class SurrogateFileError(ValueError):
    """A surrogate model directory that cannot be read: the message names the file."""


def _kriging_module():
    from kneesim.surrogate import kriging

    return kriging


class SurrogateContactModel(ContactModel):
    """Kriging surrogate of a contact model (a :class:`kneesim.contact.base.ContactModel` offering
    ``compiled_contact`` and ``static_guess``).

    forward: {"Fy", "Tx"} -> fitted Kriging of the pose (6,) [xt, yt, zt mm, xr, yr, zr deg];
    with {"Fx", "Fz", "Ty", "Tz"} too, the model is of the direct pipeline (:attr:`pipeline`).
    inverse: {"Fx", "Fz", "Ty", "Tz"} (required for the two-stage pipeline, absent for the
    direct one) and optionally {"yt", "xr"} -> fitted Kriging of the sample inputs (6,)
    [Fy N, Tx N·mm, xt mm, zt mm, yr deg, zr deg].
    meta: JSON-able build record (settings, design space, contact spec, CV table, chosen).
    training: {"indices" (n,), "inputs" (n, 6), "poses" (n, 6), "loads" (n, 6)} arrays.
    reference_load: ``(Fy_ref N, Tx_ref N·mm)``: the forward models take
    :meth:`reduced_pose` (pose measured from the reference-load pose); None: they take the raw
    pose.
    reference: {"yt", "xr"} -> fitted Kriging of the sample inputs that give the reference-load
    pose (e.g. the inverse ones compressed by ``kriging.compress_shared``: a smooth change of
    coordinates needs far fewer points than the inverse models); None: the inverse "yt" and
    "xr" themselves. Only with ``reference_load``.
    load_ratio_box: ``(lower (6,), upper (6,))`` bounds of the loads per unit ``Fy``
    ``[Fx/Fy, 1, Fz/Fy, Tx/Fy mm, Ty/Fy mm, Tz/Fy mm]`` (:func:`load_ratio_box`); with it,
    ``loads`` returns zeros where ``Fy <= 0`` and clips the ratios (module docstring). None: the
    Kriging predictions as they are.
    windows: :class:`kneesim.surrogate.windows.FlexionWindows` (direct pipeline only): the six
    loads are then evaluated from the flexion windows' local models, blended at their edges
    (``forward`` stays the global fit they were made with: its box is theirs); None: from
    ``forward``. reference_windows: with ``windows`` and a ``reference_load`` (optional), the
    reference stage's yt, xr in the same windows (outputs ``("yt", "xr")``), which then give
    the reduced pose instead of ``reference``.

    ``loads`` writes the scratch area of the model's packed array: one instance is not meant to
    be called from several threads at once (processes are fine: it pickles).
    """

    def __init__(self, forward: dict, inverse: dict, meta: dict | None = None, training: dict | None = None,
                 reference_load=None, load_ratio_box=None, reference: dict | None = None,
                 windows: FlexionWindows | None = None, reference_windows: FlexionWindows | None = None):
        direct = [n for n in LOAD_OUTPUTS if n in forward]
        if direct and len(direct) < len(LOAD_OUTPUTS):
            raise ValueError(f"SurrogateContactModel: forward models of {direct} but not of all of {list(LOAD_OUTPUTS)} "
                             "(the direct pipeline has forward models of all six loads)")
        stray = [n for n in LOAD_OUTPUTS if n in inverse] if direct else []
        if stray:
            raise ValueError(f"SurrogateContactModel: {stray} given as both forward and inverse models")
        self.pipeline = "direct" if direct else "two-stage"
        outputs = DIRECT_OUTPUTS if direct else FORWARD_OUTPUTS
        missing = [n for n in outputs if n not in forward] + [n for n in LOAD_OUTPUTS if n not in inverse and not direct]
        if reference_load is not None:
            missing += [n for n in REFERENCE_OUTPUTS if n not in (inverse if reference is None else reference)]
        elif reference is not None:
            raise ValueError("SurrogateContactModel: reference models given without a reference_load")
        if missing:
            raise ValueError(f"SurrogateContactModel: missing Kriging model(s) for {missing}")
        self.forward = {n: forward[n] for n in outputs}
        self.inverse = {n: inverse[n] for n in INVERSE_OUTPUTS if n in inverse}
        self.reference = None
        if reference_load is not None:
            source = self.inverse if reference is None else reference
            self.reference = {n: source[n] for n in REFERENCE_OUTPUTS}
        self.meta = dict(meta or {})
        self.training = {k: np.asarray(v) for k, v in (training or {}).items()}
        for m in (*self.forward.values(), *self.inverse.values(), *(self.reference or {}).values()):
            m._require_fitted()
        self.reference_load = None
        if reference_load is not None:
            ref = np.asarray(reference_load, dtype=float)
            if ref.shape != (2,) or not np.isfinite(ref).all():
                raise ValueError(f"reference_load must be two finite numbers (Fy N, Tx N·mm), got {reference_load!r}")
            self.reference_load = (float(ref[0]), float(ref[1]))
        self.load_ratio_box = None
        if load_ratio_box is not None:
            lo, hi = (np.array(b, dtype=np.float64) for b in load_ratio_box)
            if lo.shape != (6,) or hi.shape != (6,) or not (np.isfinite(lo).all() and np.isfinite(hi).all()) \
                    or np.any(lo > hi):
                raise ValueError(f"load_ratio_box must be (lower (6,), upper (6,)) finite with lower <= upper, "
                                 f"got {load_ratio_box!r}")
            self.load_ratio_box = (lo, hi)
        # Training boxes (input units): the models' own scaling boxes.
        self.forward_box = (np.max([m.lower_ for m in self.forward.values()], axis=0),
                            np.min([m.upper_ for m in self.forward.values()], axis=0))
        # the box of the inputs the inverse models were fitted on (direct pipeline: those of yt,
        # xr; None if it has none): the two-stage pipeline's second stage checks it
        inv = list(self.inverse.values()) if direct else [self.inverse[n] for n in LOAD_OUTPUTS]
        self.inverse_box = (np.max([m.lower_ for m in inv], axis=0), np.min([m.upper_ for m in inv], axis=0)) \
            if inv else None
        if windows is not None:
            if self.pipeline != "direct":
                raise ValueError("SurrogateContactModel: flexion windows are for the direct pipeline only")
            _check_window_boxes(windows, self.forward, "window", "the global forward model")
        if reference_windows is not None:
            _check_window_boxes(reference_windows, self.reference or self.inverse, "reference window",
                                "the global reference model")
        if reference_windows is not None and (windows is None or self.reference_load is None):
            raise ValueError("SurrogateContactModel: reference_windows need windows and a reference_load, got "
                             f"windows={windows is not None}, reference_load={self.reference_load}")
        if reference_windows is not None and (reference_windows.edges != windows.edges
                                              or reference_windows.blend != windows.blend
                                              or reference_windows.outputs != REFERENCE_OUTPUTS):
            raise ValueError("SurrogateContactModel: reference_windows must have the windows' edges and blend and the "
                             f"outputs {REFERENCE_OUTPUTS}")
        self.windows = windows
        self.reference_windows = reference_windows
        self._packed = pack_surrogate(self)  # what loads() and the compiled simulator evaluate
        self._process_sd = np.sqrt([(self.forward.get(n) or self.inverse[n]).sigma2_ for n in LOAD_NAMES_6])
        self.query_count = 0
        self.out_of_box_count = 0

    def reset_counters(self) -> None:
        """Set ``query_count`` and ``out_of_box_count`` to zero."""
        self.query_count = 0
        self.out_of_box_count = 0

    def compiled_contact(self):
        """``(surrogate_loads_packed, packed array)``: the evaluation :meth:`loads` uses
        (:mod:`kneesim.surrogate.compiled`) and a new copy of this model's packed array."""
        return surrogate_loads_packed, self._packed.copy()

    def static_guess(self):
        """Machine coordinates (5,) [a mm, m mm, psi rad, s mm, phi rad] of the EF baseline's
        static start (recorded at build time), where a simulation's static-equilibrium search
        should begin: the surrogate is only valid inside its training box. None if unknown."""
        q = self.meta.get("baseline_equilibrium_machine_q")
        return None if q is None else np.asarray(q, dtype=float)

    def reduced_pose(self, pose) -> np.ndarray:
        """The forward models' input (6,): ``pose`` with ``yt`` and ``xr`` measured from the
        reference-load pose (mm, deg; see the module docstring). The pose itself when the model
        has no reference load."""
        q = np.asarray(pose, dtype=np.float64)
        if q.shape != (6,) or not np.isfinite(q).all():
            q = validate_pose(pose)  # raises PoseError with the documented message
        w = np.empty(6)
        reduced_pose_packed(q, self._packed, w)
        return w

    def reduced_poses(self, poses) -> np.ndarray:
        """:meth:`reduced_pose` of many poses (m, 6) at once (vectorised predict)."""
        return reduce_poses(poses, self.reference, self.reference_load, self.reference_windows)

    def loads(self, pose) -> np.ndarray:
        """Loads (6,) [Fx, Fy, Fz N, Tx, Ty, Tz N·mm] at ``pose`` (6,) [xt, yt, zt mm, xr, yr, zr deg]."""
        q = np.asarray(pose, dtype=np.float64)
        if q.shape != (6,) or not np.isfinite(q).all():
            q = validate_pose(pose)  # raises PoseError with the documented message
        out = np.empty(6)
        inside = surrogate_loads_packed(q, self._packed, out)
        self.query_count += 1
        self.out_of_box_count += not inside  # outside a box, or lifted off (module docstring)
        return out

    def load_sd(self, poses, loads=None, calibrated: bool = True, include_noise: bool = True) -> np.ndarray:
        """The error estimate (m, 6) [Fx, Fy, Fz N, Tx, Ty, Tz N·mm] of :meth:`loads` at
        ``poses`` (m, 6) [mm, deg]: from each load's Kriging standard deviation
        (:meth:`kneesim.surrogate.kriging.Kriging.predict_sd`) - Fy, Tx from the forward models
        at the reduced pose, Fx, Fz, Ty, Tz from the inverse models at (Fy, Tx, xt, zt, yr, zr)
        with the predicted Fy, Tx (direct pipeline: all six from the forward models) - through
        the model's calibrated error model (:meth:`calibrated_sd`: sqrt(noise^2 + (sd_scale x sd)^2), fitted to EF checks at its own
        trajectory when it was refined; see :attr:`sd_calibration`). ``loads``: the loads at
        ``poses`` if already known (m, 6), else computed. ``calibrated=False``: the raw Kriging
        sd; ``include_noise=False``: without the noise floor (the interpolation part only). Not
        used inside a simulation (O(n^2) per query): for reports and checks."""
        P = np.atleast_2d(np.asarray(poses, dtype=np.float64))
        L = np.array([self.loads(p) for p in P]) if loads is None else np.atleast_2d(np.asarray(loads, float))
        W = self.reduced_poses(P)
        Z = np.column_stack([L[:, 1], L[:, 3], P[:, 0], P[:, 2], P[:, 4], P[:, 5]])
        sd = np.empty((len(P), 6))
        for col, name in enumerate(LOAD_NAMES_6):
            if self.windows is not None:  # each pose's window(s), blended as loads() blends them
                sd[:, col] = self.windows.predict_sd(name, W)
            elif name in self.forward:
                sd[:, col] = self.forward[name].predict_sd(W)
            else:
                sd[:, col] = self.inverse[name].predict_sd(Z)
        return self.calibrated_sd(sd, include_noise=include_noise) if calibrated else sd

    def calibrated_sd(self, sd_raw, include_noise: bool = True, fast: bool = False) -> np.ndarray:
        """The calibrated estimate (..., 6) [N, N·mm] from raw Kriging sds (..., 6):
        sqrt(noise^2 + (scale x sd_raw)^2) per load with the full estimate's (``sd_scale``,
        ``sd_noise``) or, ``fast``, the fast one's (``fast_sd_scale``, ``fast_sd_noise``)
        calibration; scale 1, noise 0 where the model has none."""
        prefix = "fast_sd" if fast else "sd"
        scale = self.meta.get(f"{prefix}_scale") or {}
        noise = self.meta.get(f"{prefix}_noise") or {}
        sd = np.asarray(sd_raw, dtype=float) * np.array([float(scale.get(n, 1.0)) for n in LOAD_NAMES_6])
        if not include_noise:
            return sd
        return np.sqrt(sd * sd + np.array([float(noise.get(n, 0.0)) for n in LOAD_NAMES_6]) ** 2)

    def loads_with_sd(self, pose, neighbours: int | None = None, calibrated: bool = True,
                      include_noise: bool = True) -> tuple[np.ndarray, np.ndarray, bool]:
        """(loads (6,), fast error estimate (6,), inside) [Fx, Fy, Fz N, Tx, Ty, Tz N·mm] at ``pose``
        (6,) [mm, deg]: :meth:`loads`, whether the query was inside the training boxes (False also
        at a lift-off, as :func:`~kneesim.surrogate.compiled.surrogate_loads_packed`) and, per load,
        the simple-Kriging sd of its model conditioned on the ``neighbours`` training points most
        correlated with the query (:func:`kneesim.surrogate.kriging_packed.local_variance_record`;
        None: the count the model was calibrated with, else ``LOCAL_SD_NEIGHBOURS``) through its
        own calibrated error model (:meth:`calibrated_sd` with ``fast``; applied only for the
        calibrated count and when ``calibrated``; ``include_noise=False``: the interpolation
        part only, on which the EF fallback decides). Conditioning on fewer points can only raise
        the simple-Kriging variance, so the raw estimate is an upper estimate of the full one
        (:meth:`load_sd`), and it is cheap enough for every query of a simulation (the EF
        fallback, :class:`kneesim.surrogate.fallback.FallbackContactModel`). Counted like
        :meth:`loads`."""
        q = np.asarray(pose, dtype=np.float64)
        if q.shape != (6,) or not np.isfinite(q).all():
            q = validate_pose(pose)  # raises PoseError with the documented message
        stored = self.meta.get("fast_sd_scale") or {}
        count = int(stored.get("neighbours", LOCAL_SD_NEIGHBOURS)) if neighbours is None else neighbours
        if not (isinstance(count, (int, np.integer)) and count >= 1):
            raise ValueError(f"neighbours must be an integer >= 1, got {neighbours!r}")
        out, var = np.empty(6), np.empty(6)
        inside = surrogate_load_variance_packed(q, self._packed, int(count), out, var)
        self.query_count += 1
        self.out_of_box_count += not inside
        sd = self._process_sd * np.sqrt(var)
        if calibrated and stored and int(stored.get("neighbours", -1)) == count:
            sd = self.calibrated_sd(sd, include_noise=include_noise, fast=True)
        return out, sd, bool(inside)

    @property
    def fast_sd_scale(self) -> dict:
        """{load name: factor (-)} of the fast estimate's calibration (:meth:`loads_with_sd`; 1
        for a model not refined: the raw, conservative estimate), plus ``neighbours``: the
        count it was calibrated with."""
        stored = self.meta.get("fast_sd_scale") or {}
        return {"neighbours": int(stored.get("neighbours", LOCAL_SD_NEIGHBOURS)),
                **{n: float(stored.get(n, 1.0)) for n in LOAD_NAMES_6}}

    @property
    def sd_scale(self) -> dict:
        """{load name: factor (-)} applied to the Kriging sd in :meth:`load_sd`."""
        stored = self.meta.get("sd_scale") or {}
        return {n: float(stored.get(n, 1.0)) for n in LOAD_NAMES_6}

    @property
    def sd_noise(self) -> dict:
        """{load name: N or N·mm}: the noise floor of :meth:`load_sd`'s error model (the EF
        model's own roughness between nearby poses; 0 for a model not refined)."""
        stored = self.meta.get("sd_noise") or {}
        return {n: float(stored.get(n, 0.0)) for n in LOAD_NAMES_6}

    @property
    def sd_calibration(self) -> str:
        """How :meth:`load_sd` is scaled: "ef-check" (error model fitted to EF checks at the
        model's own trajectory when it was refined) or "none" (the raw Kriging sd)."""
        return "ef-check" if self.meta.get("sd_scale") else "none"

    def predict_outputs(self, inputs) -> np.ndarray:
        """Inverse-model predictions (m, k) for sample inputs (m, 6) [Fy, Tx, xt, zt, yr, zr];
        columns are ``list(self.inverse)`` (Fx, Fz, Ty, Tz[, yt, xr])."""
        X = np.atleast_2d(np.asarray(inputs, dtype=float))
        return np.column_stack([m.predict(X) for m in self.inverse.values()])

    def __reduce__(self):
        def parts(w):
            return None if w is None else (w.edges, w.blend, [_parts(m) for m in w.models], w.outputs)

        return (_from_parts, (_parts(self.forward), _parts(self.inverse), self.meta, self.training,
                              self.reference_load, self.load_ratio_box,
                              None if self.reference is None else _parts(self.reference), parts(self.windows),
                              parts(self.reference_windows)))


def _check_window_boxes(windows: FlexionWindows, glob: dict, what: str, whose: str) -> None:
    """ValueError unless every window model is fitted and scales its inputs to the box of its
    output's model in ``glob`` (so that a query's in-box flag is the same for both)."""
    for k, group in enumerate(windows.models):
        for n, m in group.items():
            m._require_fitted()
            if not (np.array_equal(m.lower_, glob[n].lower_) and np.array_equal(m.upper_, glob[n].upper_)):
                raise ValueError(f"SurrogateContactModel: {what} {k}'s model of {n} has another input box than "
                                 f"{whose} (windows scale their inputs to the global box)")


def load_ratio_box(loads, pad: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Bounds (lower (6,), upper (6,)) of the loads per unit axial load over ``loads`` (n, 6)
    [Fx, Fy, Fz N, Tx, Ty, Tz N·mm] (all ``Fy > 0``): ``[Fx/Fy, 1, Fz/Fy, Tx/Fy mm, Ty/Fy mm,
    Tz/Fy mm]``, each range widened by ``pad`` (fraction of it) on both sides."""
    L = np.asarray(loads, dtype=np.float64)
    if L.ndim != 2 or L.shape[1] != 6 or L.shape[0] < 1:
        raise ValueError(f"load_ratio_box: loads must be (n, 6), got shape {L.shape}")
    if not np.all(L[:, 1] > 0):
        raise ValueError("load_ratio_box: every training load needs Fy > 0")
    if not (np.isfinite(pad) and pad >= 0):
        raise ValueError(f"load_ratio_box: pad must be >= 0, got {pad!r}")
    ratios = L / L[:, 1:2]
    lo, hi = ratios.min(axis=0), ratios.max(axis=0)
    widen = pad * (hi - lo)
    lo, hi = lo - widen, hi + widen
    lo[1] = hi[1] = 1.0
    return lo, hi


def reduce_poses(poses, reference: dict, reference_load, windows: FlexionWindows | None = None) -> np.ndarray:
    """Poses (m, 6) [mm, deg] with ``yt`` and ``xr`` measured from the reference-load pose:
    ``reference["yt"]`` and ``reference["xr"]`` (fitted Kriging of the sample inputs) evaluated
    at ``(Fy_ref, Tx_ref, xt, zt, yr, zr)``, or, given ``windows`` (the reference stage's), their
    blend (``FlexionWindows.predict``). ``reference_load`` None: the poses unchanged (a copy)."""
    P = np.array(np.atleast_2d(poses), dtype=np.float64)
    if reference_load is None:
        return P
    Z = np.column_stack([np.full(len(P), reference_load[0]), np.full(len(P), reference_load[1]),
                         P[:, 0], P[:, 2], P[:, 4], P[:, 5]])
    if windows is not None:
        P[:, 1] -= windows.predict("yt", Z)
        P[:, 3] -= windows.predict("xr", Z)
        return P
    P[:, 1] -= reference["yt"].predict(Z)
    P[:, 3] -= reference["xr"].predict(Z)
    return P


def _parts(models: dict) -> dict:
    return {n: m.to_dict() for n, m in models.items()}


def _from_parts(forward: dict, inverse: dict, meta: dict, training: dict, reference_load=None,
                load_ratio_box=None, reference=None, windows=None, reference_windows=None) -> SurrogateContactModel:
    K = _kriging_module().Kriging

    def made(w):
        if w is None:
            return None
        edges, blend, groups, outputs = w
        return FlexionWindows(edges, blend, tuple({n: K.from_dict(d) for n, d in g.items()} for g in groups), outputs)

    return SurrogateContactModel({n: K.from_dict(d) for n, d in forward.items()},
                                 {n: K.from_dict(d) for n, d in inverse.items()}, meta, training, reference_load,
                                 load_ratio_box,
                                 None if reference is None else {n: K.from_dict(d) for n, d in reference.items()},
                                 made(windows), made(reference_windows))


# ------------------------------------------------------------------------ file format
def _write_npz(path: Path, arrays: dict) -> None:
    """A standard .npz (readable by np.load) with fixed timestamps and sorted members."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as zf:
        for key in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _canonical(value) -> bytes:
    """The JSON text a value is checksummed by (sorted keys, no spaces; floats round-trip)."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=True).encode("utf-8")


def content_checksums(doc: dict) -> dict:
    """SHA-256 of every entry of a model.json document except ``checksums`` itself: one per
    top-level key, and one per model under ``models`` (``"models.Fy"``), so that an edit is
    reported by the key it touched. ``arrays_sha256`` is one of them: the arrays are covered too."""
    out = {}
    for key, value in doc.items():
        if key == "checksums":
            continue
        if key == "models" and isinstance(value, dict):
            for name, entry in value.items():
                out[f"models.{name}"] = hashlib.sha256(_canonical(entry)).hexdigest()
        else:
            out[key] = hashlib.sha256(_canonical(value)).hexdigest()
    return out


def save_surrogate(model: SurrogateContactModel, path) -> Path:
    """Write ``model`` to the directory ``path`` (created) as model.json + arrays.npz; returns it.

    Each file is written to a temporary name and renamed, so a killed save leaves no half file.
    """
    from kneesim import __version__

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    arrays, models = {}, {}
    reference = {n + REFERENCE_SUFFIX: m for n, m in (model.reference or {}).items()}
    windows = {f"{n}{WINDOW_TAG}{k}": m for k, group in enumerate(model.windows.models if model.windows else ())
               for n, m in group.items()}
    ref_windows = {f"{n}{REFERENCE_SUFFIX}{WINDOW_TAG}{k}": m
                   for k, group in enumerate(model.reference_windows.models if model.reference_windows else ())
                   for n, m in group.items()}
    for role, group, inputs in (("forward", model.forward, POSE_INPUTS), ("inverse", model.inverse, SAMPLE_NAMES),
                                ("reference", reference, SAMPLE_NAMES), ("window", windows, POSE_INPUTS),
                                ("reference_window", ref_windows, SAMPLE_NAMES)):
        for name, m in group.items():
            d = m.to_dict()
            scal = {k: v for k, v in d.items() if not isinstance(v, np.ndarray)}
            keys = sorted(k for k, v in d.items() if isinstance(v, np.ndarray))
            for k in keys:
                arrays[f"{name}.{k}"] = d[k]
            models[name] = {"role": role, "inputs": list(inputs), "scalars": scal, "arrays": keys}
    for k in _TRAIN_KEYS:
        if k in model.training:
            arrays[f"train.{k}"] = model.training[k]
    tmp = path / (ARRAYS_NPZ + ".tmp")
    _write_npz(tmp, arrays)
    digest = _sha256(tmp)
    os.replace(tmp, path / ARRAYS_NPZ)
    meta = {k: v for k, v in model.meta.items() if k not in _RESERVED}
    q = model.meta.get("baseline_equilibrium_machine_q")
    doc = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "kneesim_version": __version__,
        **meta,
        # read by static_guess(): always stored, null when unknown
        "baseline_equilibrium_machine_q": None if q is None else [float(v) for v in q],
        "pipeline": model.pipeline,
        "reference_load": None if model.reference_load is None else list(model.reference_load),
        "load_ratio_box": None if model.load_ratio_box is None else [b.tolist() for b in model.load_ratio_box],
        "windows": None if model.windows is None else {"edges": list(model.windows.edges), "blend": model.windows.blend,
                                                       "reference": model.reference_windows is not None},
        "models": models,
        "training": sorted(k for k in _TRAIN_KEYS if k in model.training),
        "arrays_file": ARRAYS_NPZ, "arrays_sha256": digest,
    }
    doc["checksums"] = content_checksums(doc)
    tmp = path / (MODEL_JSON + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True, allow_nan=True))
    os.replace(tmp, path / MODEL_JSON)
    return path


# ------------------------------------------------------------------ reading, strictly
# Keys of model.json that are not build metadata (``meta``).
_RESERVED = ("format", "format_version", "kneesim_version", "pipeline", "reference_load", "load_ratio_box", "windows",
             "models",
             "training", "arrays_file", "arrays_sha256", "checksums", "baseline_equilibrium_machine_q")
# Every scalar that Kriging.to_dict stores, and its JSON type (numbers: int or float, not bool).
KRIGING_SCALARS = {
    "format": str, "format_version": int, "trend": int, "correlation": str, "n_starts": int, "seed": int,
    "nugget": float, "nugget_used": float, "theta_bounds": list, "maxiter": int, "extrapolation": str,
    "continuation": (list, type(None)), "neg_log_likelihood": float, "sigma2": float,
    "support": (dict, type(None)), "noise_bounds": (list, type(None)),
}
KRIGING_ARRAYS = ("X", "alpha", "beta", "exponents", "lower", "theta", "upper", "y")


def _is(value, kind) -> bool:
    """JSON type test: ``float`` accepts any non-bool number, ``int`` only integers."""
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(value, bool):
        return bool in kinds
    return any(isinstance(value, int) if k is int else isinstance(value, (int, float)) if k is float
               else isinstance(value, k) for k in kinds)


def _numbers(value, n: int) -> bool:
    return isinstance(value, list) and len(value) == n and all(_is(v, float) for v in value)


def _type_name(value) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null",
            int: "a number", float: "a number"}.get(type(value), type(value).__name__)


def _check_document(doc: dict, jpath: Path) -> None:
    """Every key that loading reads is present with its type (SurrogateFileError naming it)."""
    def bad(key: str, what: str, value) -> SurrogateFileError:
        got = repr(value) if isinstance(value, str) and len(value) < 40 else _type_name(value)
        return SurrogateFileError(f"{jpath}: {key!r} must be {what}, got {got}")

    for key in _RESERVED:
        if key not in doc:
            raise SurrogateFileError(f"{jpath}: missing key {key!r}")
    checks = (
        ("kneesim_version", lambda v: isinstance(v, str), "a string"),
        ("pipeline", lambda v: v in PIPELINES, f"one of {list(PIPELINES)}"),
        ("baseline_equilibrium_machine_q", lambda v: v is None or _numbers(v, 5), "null or 5 numbers"),
        ("reference_load", lambda v: v is None or _numbers(v, 2), "null or 2 numbers [Fy N, Tx N·mm]"),
        ("load_ratio_box", lambda v: v is None or (isinstance(v, list) and len(v) == 2
                                                   and all(_numbers(b, 6) for b in v)),
         "null or [lower (6 numbers), upper (6 numbers)]"),
        ("training", lambda v: isinstance(v, list) and all(k in _TRAIN_KEYS for k in v),
         f"a list of names from {list(_TRAIN_KEYS)}"),
        ("arrays_file", lambda v: v == ARRAYS_NPZ, repr(ARRAYS_NPZ)),
        ("arrays_sha256", lambda v: isinstance(v, str), "a string"),
        ("checksums", lambda v: isinstance(v, dict), "an object"),
        ("models", lambda v: isinstance(v, dict), "an object of Kriging models by output name"),
        ("windows", lambda v: v is None or (isinstance(v, dict) and sorted(v) == ["blend", "edges", "reference"]
                                            and isinstance(v["edges"], list) and _numbers(v["edges"], len(v["edges"]))
                                            and len(v["edges"]) >= 1 and _is(v["blend"], float)
                                            and isinstance(v["reference"], bool)),
         'null or {"edges": [numbers, deg], "blend": number, deg, "reference": true|false}'),
    )
    for key, ok, what in checks:
        if not ok(doc[key]):
            raise bad(key, what, doc[key])
    models = doc["models"]
    direct = doc["pipeline"] == "direct"
    forward_outputs = DIRECT_OUTPUTS if direct else FORWARD_OUTPUTS
    inverse_outputs = REFERENCE_OUTPUTS if direct else INVERSE_OUTPUTS
    n_windows = 0 if doc["windows"] is None else len(doc["windows"]["edges"]) + 1
    if n_windows and not direct:
        raise SurrogateFileError(f"{jpath}: 'windows' given for the {doc['pipeline']} pipeline (direct only)")
    windowed = tuple(f"{n}{WINDOW_TAG}{k}" for k in range(n_windows) for n in DIRECT_OUTPUTS)
    ref_windowed = tuple(f"{n}{REFERENCE_SUFFIX}{WINDOW_TAG}{k}" for k in range(n_windows) for n in REFERENCE_OUTPUTS) \
        if n_windows and doc["windows"]["reference"] else ()
    if ref_windowed and doc["reference_load"] is None:
        raise SurrogateFileError(f"{jpath}: 'windows.reference' is true without a reference_load")
    role_of = ({n: "forward" for n in forward_outputs} | {n: "inverse" for n in inverse_outputs}
               | {n + REFERENCE_SUFFIX: "reference" for n in REFERENCE_OUTPUTS} | {n: "window" for n in windowed}
               | {n: "reference_window" for n in ref_windowed})
    referenced = tuple(n + REFERENCE_SUFFIX for n in REFERENCE_OUTPUTS) if doc["reference_load"] is not None else ()
    required = forward_outputs + (() if direct else LOAD_OUTPUTS) + referenced + windowed + ref_windowed
    stray = [n for n in models if role_of.get(n) == "reference" and not referenced]
    if stray:
        raise SurrogateFileError(f"{jpath}: unexpected key 'models.{stray[0]}' (a reference model without a reference_load)")
    for name in required:
        if name not in models:
            raise SurrogateFileError(f"{jpath}: missing key 'models.{name}' (the {role_of[name]} Kriging model of {name})")
    for name, entry in models.items():
        where = f"models.{name}"
        if name not in role_of:
            why = (f"'windows' has {n_windows} windows" if WINDOW_TAG in name
                   else f"no such output of the {doc['pipeline']} pipeline")
            raise SurrogateFileError(f"{jpath}: unexpected key {where!r} ({why})")
        if not isinstance(entry, dict):
            raise bad(where, "an object", entry)
        for key in ("role", "inputs", "scalars", "arrays"):
            if key not in entry:
                raise SurrogateFileError(f"{jpath}: missing key '{where}.{key}'")
        inputs = list(POSE_INPUTS if role_of[name] in ("forward", "window") else SAMPLE_NAMES)
        for key, ok, what in (("role", entry["role"] == role_of[name], repr(role_of[name])),
                              ("inputs", entry["inputs"] == inputs, str(inputs)),
                              ("arrays", isinstance(entry["arrays"], list) and sorted(map(str, entry["arrays"]))
                               == sorted(KRIGING_ARRAYS), f"the names {list(KRIGING_ARRAYS)}"),
                              ("scalars", isinstance(entry["scalars"], dict), "an object")):
            if not ok:
                raise bad(f"{where}.{key}", what, entry[key])
        scal = entry["scalars"]
        for key, kind in KRIGING_SCALARS.items():
            if key not in scal:
                raise SurrogateFileError(f"{jpath}: missing key '{where}.scalars.{key}' (no default is assumed)")
            if not _is(scal[key], kind):
                raise SurrogateFileError(f"{jpath}: '{where}.scalars.{key}' has the wrong type ({_type_name(scal[key])})")
        extra = sorted(set(scal) - set(KRIGING_SCALARS))
        if extra:
            raise SurrogateFileError(f"{jpath}: unexpected key '{where}.scalars.{extra[0]}'")


def _check_checksums(doc: dict, jpath: Path) -> None:
    stored, actual = doc["checksums"], content_checksums(doc)
    for key in sorted(set(stored) | set(actual)):
        if key not in actual:
            raise SurrogateFileError(f"{jpath}: missing key {key!r} (the file was written with it)")
        if key not in stored:
            raise SurrogateFileError(f"{jpath}: unexpected key {key!r} (added after the file was written)")
        if stored[key] != actual[key]:
            raise SurrogateFileError(f"{jpath}: {key!r} was changed after the file was written (its SHA-256 "
                                     "differs from the one in 'checksums'); rebuild the model or restore the file")


def load_surrogate(path) -> SurrogateContactModel:
    """Read a model directory written by :func:`save_surrogate` (no pickle involved).

    Raises :class:`SurrogateFileError` naming the file and the key for a missing, corrupt or
    truncated file, an older or newer ``format_version``, a missing key or one of the wrong
    type, and any edit after writing (``checksums``: a SHA-256 per key of model.json, one of
    them over arrays.npz). Nothing stored falls back to a default.
    """
    path = Path(path)
    jpath, apath = path / MODEL_JSON, path / ARRAYS_NPZ
    if not jpath.is_file():
        raise SurrogateFileError(f"{jpath}: not found (is {path} a surrogate model directory?)")
    try:
        doc = json.loads(jpath.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SurrogateFileError(f"{jpath}: corrupt or truncated JSON ({exc})") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise SurrogateFileError(f"{jpath}: not a kneesim surrogate model (format {doc.get('format') if isinstance(doc, dict) else None!r})")
    if "format_version" not in doc:
        raise SurrogateFileError(f"{jpath}: missing key 'format_version'")
    version = doc["format_version"]
    if not _is(version, int):
        raise SurrogateFileError(f"{jpath}: format_version {version!r} is not an integer")
    if version > FORMAT_VERSION:
        raise SurrogateFileError(f"{jpath}: format_version {version} is newer than this kneesim reads ({FORMAT_VERSION}); upgrade kneesim")
    if version < FORMAT_VERSION:
        raise SurrogateFileError(f"{jpath}: format_version {version} is older than {FORMAT_VERSION}, the only one "
                                 "this kneesim reads (older files lack content it would have to default: see "
                                 "docs/surrogate.md, 'Files'); rebuild the model (kneesim build-surrogate)")
    _check_document(doc, jpath)
    _check_checksums(doc, jpath)
    if not apath.is_file():
        raise SurrogateFileError(f"{apath}: not found")
    if _sha256(apath) != doc["arrays_sha256"]:
        raise SurrogateFileError(f"{apath}: checksum mismatch (SHA-256 differs from {jpath.name}); the file is corrupt, truncated or from another model")
    try:
        with np.load(apath, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        raise SurrogateFileError(f"{apath}: cannot be read ({exc})") from exc
    K = _kriging_module().Kriging
    forward, inverse, reference = {}, {}, {}
    groups = [{} for _ in range(0 if doc["windows"] is None else len(doc["windows"]["edges"]) + 1)]
    ref_groups = [{} for _ in groups]
    for name, entry in doc["models"].items():
        d = dict(entry["scalars"])
        for k in entry["arrays"]:
            a = arrays.get(f"{name}.{k}")
            if a is None:
                raise SurrogateFileError(f"{apath}: missing array '{name}.{k}'")
            if a.dtype.kind not in "fi":
                raise SurrogateFileError(f"{apath}: array '{name}.{k}' is {a.dtype}, not numbers")
            d[k] = a
        try:
            m = K.from_dict(d)
        except (ValueError, TypeError) as exc:
            raise SurrogateFileError(f"{apath}: model {name!r}: {exc}") from exc
        if entry["role"] == "reference":
            reference[name[: -len(REFERENCE_SUFFIX)]] = m
        elif entry["role"] == "window":
            load, k = name.split(WINDOW_TAG)
            groups[int(k)][load] = m
        elif entry["role"] == "reference_window":
            out, k = name.split(WINDOW_TAG)
            ref_groups[int(k)][out[: -len(REFERENCE_SUFFIX)]] = m
        else:
            (forward if entry["role"] == "forward" else inverse)[name] = m
    training = {}
    for k in doc["training"]:
        if f"train.{k}" not in arrays:
            raise SurrogateFileError(f"{apath}: missing training array 'train.{k}'")
        training[k] = arrays[f"train.{k}"]
    meta = {k: v for k, v in doc.items() if k not in _RESERVED or k == "baseline_equilibrium_machine_q"}
    meta.update(format=doc["format"], format_version=version, kneesim_version=doc["kneesim_version"])
    try:
        windows = ref_windows = None
        if doc["windows"] is not None:
            windows = FlexionWindows(doc["windows"]["edges"], doc["windows"]["blend"], tuple(groups))
            if doc["windows"]["reference"]:
                ref_windows = FlexionWindows(doc["windows"]["edges"], doc["windows"]["blend"], tuple(ref_groups),
                                             REFERENCE_OUTPUTS)
        return SurrogateContactModel(forward, inverse, meta, training, doc["reference_load"], doc["load_ratio_box"],
                                     reference or None, windows, ref_windows)
    except ValueError as exc:
        raise SurrogateFileError(f"{jpath}: {exc}") from exc
