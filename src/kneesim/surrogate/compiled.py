"""The surrogate's load pipeline: a whole Kriging surrogate contact model packed into one flat
float64 array, and the compiled (numba) evaluation of its six loads from that array alone.

This is the one implementation of the pipeline (reduced pose -> forward models Fy, Tx ->
lift-off -> load-ratio clip -> inverse models Fx, Fz, Ty, Tz -> box check; or, for a model of
the *direct* pipeline, reduced pose -> forward models of all six loads -> lift-off -> clip ->
box check):
``SurrogateContactModel.loads`` calls :func:`surrogate_loads_packed` on its own packed array,
and the compiled simulator calls it from its right-hand side (``compiled_contact()``). The
numpy ``Kriging.predict`` of the models is its independent reference in the tests.

Why one flat array: a compiled ODE right-hand side (a numba ``cfunc`` taking ``float64* data``)
cannot hold Python objects, so everything the evaluation needs - both training boxes and the
six fitted Kriging models - lives in one contiguous array that it can view with
``numba.carray(ptr, size)`` and hand to :func:`surrogate_loads_packed`.

Layout of ``data = pack_surrogate(model)`` (float64; integers stored as exact floats; header
slots by name, ``data[P_...]``):

======================  ===================================================================
``P_MAGIC``             ``PACK_MAGIC`` (7040627.0, "kns"), checked on every call
``P_VERSION``           ``PACK_VERSION`` (7.0)
``P_SCRATCH``           ``s0``: offset of the scratch area (= payload length)
``P_SCRATCH_LEN``       scratch length (S_PREDICT + the largest ``record_scratch_size``)
``P_LEN``               total length ``len(data)``
``P_FORWARD_BOX``       offset of the forward box: lower (6), upper (6) [xt, yt, zt mm, xr, yr, zr deg]
``P_INVERSE_BOX``       offset of the inverse box: lower (6), upper (6) [Fy N, Tx N·mm, xt, zt mm, yr, zr deg]
                        (0 for the direct pipeline: no load is a function of those inputs)
``P_FORWARD``           offset of the stage block of the forward models Fy, Tx (functions of the
                        pose), or, direct pipeline, of Fy, Tx, Fx, Fz, Ty, Tz (:data:`DIRECT_OUTPUTS`)
``P_LOADS``             offset of the stage block of Fx, Fz, Ty, Tz (functions of the inverse
                        inputs); 0 for the direct pipeline
``P_REF_LOAD``          offset of the reference load (Fy_ref N, Tx_ref N·mm), 0 if the model has none
``P_REF``               offset of the stage block of yt, xr (inverse models giving the
                        reference-load pose; 0 if no reference load)
``P_RATIO_BOX``         offset of the load-ratio box: lower (6), upper (6) of the loads per unit
                        Fy (``SurrogateContactModel.load_ratio_box``), 0 if the model has none
``P_WINDOWS``           offset of the window block of a windowed direct stage (0: none; then the
                        stage block at ``P_FORWARD`` gives the six loads):
                        ``[n_w, input j, blend b, edges (n_w - 1), stage block offsets (n_w),
                        sd ratios (n_w x 6)]``: window k's stage block alone for
                        ``edges[k-1] + b <= x_j <= edges[k] - b``, the two neighbours blended by
                        a C2 smoothstep within ``b`` of an edge (``SurrogateContactModel.windows``);
                        sd ratios: each window's process sd per output over the global model's
                        (the fast error estimate, :func:`surrogate_load_variance_packed`)
``P_REF_WINDOWS``       offset of the reference stage's window block (the same layout, K = 2,
                        sd ratios 1), 0 if none: then ``P_REF`` gives yt, xr
stage blocks            ``[m, offset_1 .. offset_m]``: the stage's records, evaluated in order,
                        each giving the next K of the stage's outputs (K = its ``REC_K``).
                        Consecutive models that share one kernel (``kriging_packed.shares_kernel``:
                        fitted by ``kriging.fit_shared``) are one group record, so one kernel
                        vector serves them all; others one record each
records                 as :func:`kneesim.surrogate.kriging_packed.pack_kriging_group`
                        (its ``record[REC_LEN]`` is its own length; the layout is documented
                        there: header, lower, inv_range, w, trend recursion, training points
                        transposed and scaled, then per output beta, alpha)
``data[s0+S_Z:+6]``     scratch: the inverse inputs z = (Fy, Tx, xt, zt, yr, zr) of this call
``data[s0+S_W:+6]``     scratch: the forward models' input (the reduced pose, see
                        :meth:`SurrogateContactModel.reduced_pose`)
``data[s0+S_OUT:+6]``   scratch: one stage's outputs
``data[s0+S_OUT2:+6]`` scratch: the second window's outputs where two are blended
``data[s0+S_REF:+7]``   the last reference-stage result: [valid (1.0), its inputs xt, zt mm, yr,
                        zr deg, yt_ref mm, xr_ref deg] (:func:`_reduce_pose`: a call at the same
                        four inputs - the Jacobian's yt and xr columns - reuses it; 0.0 = none)
``data[s0+S_PREDICT:]`` scratch for :func:`~kneesim.surrogate.kriging_packed.predict_record_into`
======================  ===================================================================

The scratch area is written by every call (so that nothing is allocated per call): ``data``
must be writable, and one array must not be evaluated from several threads at once (give each
thread its own copy). The payload ``data[:s0]`` is never written.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from kneesim.geometry.pose import validate_pose
from kneesim.surrogate.kriging_packed import (REC_K, REC_LEN, local_variance_record, pack_kriging_group,
                                              predict_record_into, record_scratch_size, shares_kernel)
from kneesim.surrogate.windows import WINDOW_INPUT

__all__ = ["DIRECT_OUTPUTS", "PACK_MAGIC", "PACK_VERSION", "PackedSurrogate", "pack_surrogate", "reduced_pose_packed",
           "surrogate_load_variance_packed", "surrogate_loads_packed"]

FORWARD_OUTPUTS = ("Fy", "Tx")  # functions of the pose (xt, yt, zt, xr, yr, zr)
LOAD_OUTPUTS = ("Fx", "Fz", "Ty", "Tz")  # functions of SAMPLE_NAMES, used by loads()
DIRECT_OUTPUTS = FORWARD_OUTPUTS + LOAD_OUTPUTS  # the direct pipeline: all six of the pose
REFERENCE_OUTPUTS = ("yt", "xr")  # give the reference-load pose

PACK_MAGIC = 7040627.0  # 0x6B6E73, "kns"
PACK_VERSION = 7.0  # 7: S_REF scratch; 6: P_WINDOWS; 5: P_LOADS 0 for the direct pipeline; 4: stage blocks of (group) records
(P_MAGIC, P_VERSION, P_SCRATCH, P_SCRATCH_LEN, P_LEN, P_FORWARD_BOX, P_INVERSE_BOX, P_FORWARD, P_LOADS,
 P_REF_LOAD, P_REF, P_RATIO_BOX, P_WINDOWS, P_REF_WINDOWS) = range(14)
_HEADER = 14
BOX_UPPER = 6  # a box block is lower (6), then upper (6): upper[j] at offset BOX_UPPER + j
# scratch offsets: z (6), w (6), stage outputs (6), a second window's outputs (6), predictor's
S_Z, S_W, S_OUT, S_OUT2, S_REF, S_PREDICT = 0, 6, 12, 18, 24, 31
W_COUNT, W_INPUT, W_BLEND, W_EDGES = 0, 1, 2, 3  # window block slots (module docstring)
_D = 6


def _stage_records(models) -> list:
    """The records of one stage: runs of consecutive models sharing one kernel as one group
    record each (``pack_kriging_group``), in the stage's output order."""
    groups: list = []
    for m in models:
        if groups and shares_kernel(groups[-1][0], m):
            groups[-1].append(m)
        else:
            groups.append([m])
    return [pack_kriging_group(g) for g in groups]


def pack_surrogate(model) -> np.ndarray:
    """The flat, C-contiguous float64 array (layout in the module docstring) that
    :func:`surrogate_loads_packed` evaluates; a new array, independent of ``model`` (a
    :class:`kneesim.surrogate.model.SurrogateContactModel`: its ``forward``, ``inverse``,
    ``pipeline``, ``reference``, ``forward_box``, ``inverse_box``, ``reference_load`` and
    ``load_ratio_box``)."""
    direct = model.pipeline == "direct"
    if direct:
        stages = [(P_FORWARD, DIRECT_OUTPUTS, [model.forward[n] for n in DIRECT_OUTPUTS])]
    else:
        stages = [(P_FORWARD, FORWARD_OUTPUTS, [model.forward[n] for n in FORWARD_OUTPUTS]),
                  (P_LOADS, LOAD_OUTPUTS, [model.inverse[n] for n in LOAD_OUTPUTS])]
    if model.reference_load is not None:
        stages.append((P_REF, REFERENCE_OUTPUTS, [model.reference[n] for n in REFERENCE_OUTPUTS]))
    for _, names, models in stages:
        for name, m in zip(names, models):
            if m.lower_.shape != (_D,):
                raise ValueError(f"pack_surrogate: model {name!r} has {m.lower_.shape[0]} inputs, expected {_D}")
    blocks: list = []  # (header slot or None, array)
    boxes = ((P_FORWARD_BOX, model.forward_box),) if direct else \
        ((P_FORWARD_BOX, model.forward_box), (P_INVERSE_BOX, model.inverse_box))
    for slot, lo_hi in boxes:
        blocks.append((slot, np.concatenate([np.asarray(b, dtype=float) for b in lo_hi])))
    if model.reference_load is not None:
        blocks.append((P_REF_LOAD, np.asarray(model.reference_load, dtype=float)))
    if model.load_ratio_box is not None:
        blocks.append((P_RATIO_BOX, np.concatenate([np.asarray(b, dtype=float) for b in model.load_ratio_box])))
    stage_records = [(slot, _stage_records(models)) for slot, _, models in stages]
    # offsets: header, the small blocks, then per stage its index block and its records
    pos = _HEADER + sum(b.size for _, b in blocks)
    for slot, records in stage_records:
        index, pos = _stage_block(records, pos)
        blocks.append((slot, index))
        blocks += [(None, rec) for rec in records]
    all_records = [rec for _, recs in stage_records for rec in recs]
    windows = model.windows
    if windows is not None:
        if not direct:
            raise ValueError("pack_surrogate: flexion windows are for the direct pipeline only")
        process_sd = np.sqrt([model.forward[n].sigma2_ for n in DIRECT_OUTPUTS])
        pos, placed, window_records = _pack_windows(P_WINDOWS, windows, DIRECT_OUTPUTS, process_sd, pos)
        blocks += placed
        all_records += window_records
    if model.reference_windows is not None:  # a change of coordinates: no error estimate, ratios 1
        pos, placed, window_records = _pack_windows(P_REF_WINDOWS, model.reference_windows, REFERENCE_OUTPUTS,
                                                    None, pos)
        blocks += placed
        all_records += window_records
    s0 = pos
    scratch = S_PREDICT + max(record_scratch_size(rec) for rec in all_records)
    header = np.zeros(_HEADER)
    header[P_MAGIC], header[P_VERSION] = PACK_MAGIC, PACK_VERSION
    header[P_SCRATCH], header[P_SCRATCH_LEN], header[P_LEN] = s0, scratch, s0 + scratch
    out = [header]
    offset = _HEADER
    for slot, b in blocks:  # in the order the offsets above were counted
        if slot is not None:
            header[slot] = offset
        out.append(b)
        offset += b.size
    data = np.concatenate(out + [np.zeros(scratch)])
    assert data.size == s0 + scratch and offset == s0
    return data


def _stage_block(records, pos: int):
    """(the stage block ``[m, offset_1 .. offset_m]`` of ``records`` placed at offset ``pos``,
    each record right after it, in order; the next free offset)."""
    index = np.zeros(1 + len(records))
    index[0] = len(records)
    pos += index.size
    for r, rec in enumerate(records):
        index[1 + r] = pos
        pos += rec.size
    return index, pos


def _pack_windows(slot: int, windows, names, process_sd, pos: int):
    """(next free offset, [(header slot or None, array)] the window block (for header ``slot``),
    then each window's stage block and records, in placement order from offset ``pos``, [the
    records]) for ``windows`` (:class:`~kneesim.surrogate.windows.FlexionWindows` of the
    outputs ``names``, K of them); process_sd (K,): the global stage's process sds, over which
    the block's sd ratios are taken (module docstring); None: ratios 1 (a stage with no error
    estimate)."""
    n_w, n_k = windows.n_windows, len(names)
    block = np.zeros(W_EDGES + (n_w - 1) + n_w + n_k * n_w)
    pos += block.size
    placed, all_records = [(slot, block)], []
    block[W_COUNT], block[W_INPUT], block[W_BLEND] = n_w, WINDOW_INPUT, windows.blend
    block[W_EDGES : W_EDGES + n_w - 1] = windows.edges
    for k, models in enumerate(windows.models):
        records = _stage_records([models[n] for n in names])
        block[W_EDGES + n_w - 1 + k] = pos
        index, pos = _stage_block(records, pos)
        placed += [(None, index)] + [(None, rec) for rec in records]
        all_records += records
        ratio = 1.0 if process_sd is None else np.sqrt([models[n].sigma2_ for n in names]) / process_sd
        block[W_EDGES + 2 * n_w - 1 + n_k * k : W_EDGES + 2 * n_w - 1 + n_k * (k + 1)] = ratio
    return pos, placed, all_records


@njit(cache=True, _nrt=False)
def _eval_stage(x, data, slot, scratch, out):
    """The outputs of the stage whose block offset is in data[slot] at x (6,), into out."""
    _eval_block(x, data, int(data[slot]), scratch, out)


@njit(cache=True, _nrt=False)
def _eval_block(x, data, b, scratch, out):
    """The outputs of the stage block at offset b at x (6,), into out."""
    pos = 0
    for r in range(int(data[b])):
        o = int(data[b + 1 + r])
        rec = data[o : o + int(data[o + REC_LEN])]
        k = int(rec[REC_K])
        predict_record_into(x, rec, scratch, out[pos : pos + k])
        pos += k


@njit(cache=True, _nrt=False)
def _window_weight(data, wb, x):
    """(k, s) at x (6,) for the window block at offset wb: window k, blended with window k + 1
    by the C2 smoothstep weight s (0: window k alone; windows.window_of is the same rule)."""
    n_w = int(data[wb + W_COUNT])
    v = x[int(data[wb + W_INPUT])]
    b = data[wb + W_BLEND]
    for k in range(n_w - 1):
        e = data[wb + W_EDGES + k]
        if v < e - b:
            return k, 0.0
        if v <= e + b:
            s = min(max((v - (e - b)) / (2.0 * b), 0.0), 1.0)
            return k, s * s * s * (s * (6.0 * s - 15.0) + 10.0)
    return n_w - 1, 0.0


@njit(cache=True, _nrt=False)
def _eval_windowed(x, data, slot, wslot, scratch, out, out2):
    """The K outputs of the stage at data[slot] at x (6,) into out; where data[wslot] holds a
    window block, those of the window(s) at x's flexion instead, blended (out2 (K,): scratch
    for the second window)."""
    wb = int(data[wslot])
    if wb == 0:
        _eval_stage(x, data, slot, scratch, out)
        return
    k, s = _window_weight(data, wb, x)
    first = wb + W_EDGES + int(data[wb + W_COUNT]) - 1  # the windows' stage block offsets
    if s >= 1.0:
        _eval_block(x, data, int(data[first + k + 1]), scratch, out)
        return
    _eval_block(x, data, int(data[first + k]), scratch, out)
    if s > 0.0:
        _eval_block(x, data, int(data[first + k + 1]), scratch, out2)
        for j in range(out.shape[0]):
            out[j] += s * (out2[j] - out[j])


@njit(cache=True, _nrt=False)
def _inside(x, box):
    """True if lower <= x <= upper for all 6 components (box = lower (6), upper (6)); NaN -> False."""
    for j in range(6):
        if not (box[j] <= x[j] <= box[BOX_UPPER + j]):
            return False
    return True


@njit(cache=True, _nrt=False)
def _within_ratio(value, fy, lo, hi):
    """value if lo <= value / fy <= hi (then its bits unchanged), else fy times the nearer
    bound (fy > 0)."""
    r = value / fy
    if r < lo:
        return fy * lo
    if r > hi:
        return fy * hi
    return value


@njit(cache=True, _nrt=False)
def _reduce_pose(pose, data, z, w, stage_out, scratch, out2, last):
    """The forward models' input w (6,): ``pose`` with yt and xr measured from the
    reference-load pose when the model has a reference load (z, stage_out, out2 are scratch;
    last (7,): the previous reference result, ``S_REF``, reused when its inputs are this
    pose's), else the pose."""
    for j in range(6):
        w[j] = pose[j]
    ref = int(data[P_REF_LOAD])
    if ref > 0:  # forward models take the pose measured from the reference-load pose
        if not (last[0] == 1.0 and last[1] == pose[0] and last[2] == pose[2] and last[3] == pose[4]
                and last[4] == pose[5]):
            z[0], z[1], z[2], z[3], z[4], z[5] = data[ref], data[ref + 1], pose[0], pose[2], pose[4], pose[5]
            _eval_windowed(z, data, P_REF, P_REF_WINDOWS, scratch, stage_out[:2], out2[:2])
            last[0], last[1], last[2], last[3], last[4] = 1.0, pose[0], pose[2], pose[4], pose[5]
            last[5], last[6] = stage_out[0], stage_out[1]
        w[1] -= last[5]
        w[3] -= last[6]


@njit(cache=True)
def _scratch(data):
    """(z, w, stage outputs, predictor scratch) views of the scratch area. Returns views, so it
    keeps numba's reference counting: call it from counted functions only (a function compiled
    with ``_nrt=False`` that calls a counted one taking arrays unbalances their counts)."""
    s0 = int(data[P_SCRATCH])
    return (data[s0 + S_Z : s0 + S_Z + 6], data[s0 + S_W : s0 + S_W + 6], data[s0 + S_OUT : s0 + S_OUT + 6],
            data[s0 + S_PREDICT : s0 + int(data[P_SCRATCH_LEN])])


@njit(cache=True, _nrt=False)
def reduced_pose_packed(pose, data, out):
    """Fill out (6,) with the forward models' input at pose (6,) [mm, deg] (see
    ``SurrogateContactModel.reduced_pose``); data as for :func:`surrogate_loads_packed`."""
    s0 = int(data[P_SCRATCH])  # the views of _scratch, made here (this function is not counted)
    z, stage_out = data[s0 + S_Z : s0 + S_Z + 6], data[s0 + S_OUT : s0 + S_OUT + 6]
    _reduce_pose(pose, data, z, out, stage_out, data[s0 + S_PREDICT : s0 + int(data[P_SCRATCH_LEN])],
                 data[s0 + S_OUT2 : s0 + S_OUT2 + 6], data[s0 + S_REF : s0 + S_REF + 7])


@njit(cache=True, _nrt=False)
def surrogate_loads_packed(pose, data, out):
    """Fill out (6,) with the surrogate loads [Fx, Fy, Fz N, Tx, Ty, Tz N·mm] at pose (6,)
    [xt, yt, zt mm, xr, yr, zr deg] (module docstring): Fy, Tx from the (reduced) pose, then
    Fx, Fz, Ty, Tz from z = (Fy, Tx, xt, zt, yr, zr) (direct pipeline: all six from the
    reduced pose at once); with a load-ratio box, zeros where Fy <= 0 (lifted off) and the loads
    per unit Fy clipped to the box.

    data: ``pack_surrogate(model)`` or a ``numba.carray`` view of it (its scratch area is
    written). Returns True if the (reduced) pose is inside the forward box and z inside the inverse box
    (direct pipeline: the forward box alone; False also for a NaN pose or a lift-off); out is
    filled either way. If data is not a
    packed surrogate (magic/version mismatch), out is all NaN and False is returned. No
    allocation.
    """
    if data[P_MAGIC] != PACK_MAGIC or data[P_VERSION] != PACK_VERSION:
        for j in range(6):
            out[j] = np.nan
        return False
    s0 = int(data[P_SCRATCH])  # the views of _scratch, made here (this function is not counted)
    z, w, stage_out = data[s0 + S_Z : s0 + S_Z + 6], data[s0 + S_W : s0 + S_W + 6], data[s0 + S_OUT : s0 + S_OUT + 6]
    scratch = data[s0 + S_PREDICT : s0 + int(data[P_SCRATCH_LEN])]
    out2 = data[s0 + S_OUT2 : s0 + S_OUT2 + 6]
    _reduce_pose(pose, data, z, w, stage_out, scratch, out2, data[s0 + S_REF : s0 + S_REF + 7])
    _eval_windowed(w, data, P_FORWARD, P_WINDOWS, scratch, stage_out, out2)
    fy, tx = stage_out[0], stage_out[1]
    rb = int(data[P_RATIO_BOX])
    if rb > 0:  # physical loads (SurrogateContactModel.loads): lift-off, ratios per unit Fy
        if not fy > 0.0:
            for j in range(6):
                out[j] = 0.0
            return False
        tx = _within_ratio(tx, fy, data[rb + 3], data[rb + BOX_UPPER + 3])
    z[0], z[1], z[2], z[3], z[4], z[5] = fy, tx, pose[0], pose[2], pose[4], pose[5]
    two_stage = int(data[P_LOADS]) > 0
    if two_stage:
        _eval_stage(z, data, P_LOADS, scratch, stage_out)
        out[0], out[2], out[4], out[5] = stage_out[0], stage_out[1], stage_out[2], stage_out[3]
    else:  # direct: the forward stage gave Fy, Tx, Fx, Fz, Ty, Tz
        out[0], out[2], out[4], out[5] = stage_out[2], stage_out[3], stage_out[4], stage_out[5]
    out[1], out[3] = fy, tx
    if rb > 0:
        for j in (0, 2, 4, 5):
            out[j] = _within_ratio(out[j], fy, data[rb + j], data[rb + BOX_UPPER + j])
    fwd = int(data[P_FORWARD_BOX])
    if not _inside(w, data[fwd : fwd + 12]):
        return False
    if not two_stage:
        return True
    inv = int(data[P_INVERSE_BOX])
    return _inside(z, data[inv : inv + 12])


@njit(cache=True)
def _stage_variance(x, data, slot, m, var):
    """:func:`local_variance_record` of each output of the stage in data[slot] at x (6,), into
    var (the outputs of one group record share one kernel, so one value serves them)."""
    _block_variance(x, data, int(data[slot]), m, var)


@njit(cache=True)
def _block_variance(x, data, b, m, var):
    """:func:`_stage_variance` of the stage block at offset b."""
    pos = 0
    for r in range(int(data[b])):
        o = int(data[b + 1 + r])
        rec = data[o : o + int(data[o + REC_LEN])]
        f = local_variance_record(x, rec, m)
        for k in range(int(rec[REC_K])):
            var[pos + k] = f
        pos += int(rec[REC_K])


@njit(cache=True)
def surrogate_load_variance_packed(pose, data, m, out, var):
    """:func:`surrogate_loads_packed` (its loads into out (6,), its return value returned) and
    the local simple-Kriging variance factor of each load's model (-), into var (6,) in load
    order [Fx, Fy, Fz, Tx, Ty, Tz] (of a windowed model: the squared blend of the windows' sds
    over the global model's process sd, so that var times its variance is the estimate): Fy, Tx at the forward models' input, the others at
    z = (Fy, Tx, xt, zt, yr, zr) (direct pipeline: all at the forward input), each conditioned on its m most correlated training points
    (:func:`~kneesim.surrogate.kriging_packed.local_variance_record`). Allocates (not for a
    cfunc): the fast error estimate of ``SurrogateContactModel.loads_with_sd``."""
    inside = surrogate_loads_packed(pose, data, out)
    z, w, stage_out, _ = _scratch(data)
    wb = int(data[P_WINDOWS])
    if wb == 0:
        _stage_variance(w, data, P_FORWARD, m, stage_out)
    else:  # the blended windows' sds, relative to the global model's process sd
        k, s = _window_weight(data, wb, w)
        n_w = int(data[wb + W_COUNT])
        ratios = wb + W_EDGES + 2 * n_w - 1
        sd = np.zeros(6)
        f = np.empty(6)
        for kk, weight in ((k, 1.0 - s), (k + 1, s)):
            if weight > 0.0:
                _block_variance(w, data, int(data[wb + W_EDGES + n_w - 1 + kk]), m, f)
                for j in range(6):
                    sd[j] += weight * data[ratios + 6 * kk + j] * np.sqrt(f[j])
        for j in range(6):
            stage_out[j] = sd[j] * sd[j]
    var[1], var[3] = stage_out[0], stage_out[1]
    if int(data[P_LOADS]) > 0:
        _stage_variance(z, data, P_LOADS, m, stage_out)
        var[0], var[2], var[4], var[5] = stage_out[0], stage_out[1], stage_out[2], stage_out[3]
    else:
        var[0], var[2], var[4], var[5] = stage_out[2], stage_out[3], stage_out[4], stage_out[5]
    return inside


class PackedSurrogate:
    """Python convenience around :func:`surrogate_loads_packed` (tests, benchmarks).

    ``data``: the packed array; ``loads(pose)`` -> (6,) [Fx, Fy, Fz N, Tx, Ty, Tz N·mm] at
    pose (6,) [xt, yt, zt mm, xr, yr, zr deg], counting ``query_count`` and
    ``out_of_box_count`` like ``SurrogateContactModel``; ``evaluate(pose)`` -> (loads, inside).
    Not for concurrent threads (the scratch area in ``data`` is shared).
    """

    def __init__(self, model):
        self.data = pack_surrogate(model)
        self.query_count = 0
        self.out_of_box_count = 0

    def evaluate(self, pose) -> tuple[np.ndarray, bool]:
        q = np.asarray(pose, dtype=np.float64)
        if q.shape != (_D,) or not np.isfinite(q).all():
            q = validate_pose(pose)  # raises PoseError with the documented message
        out = np.empty(_D)
        inside = bool(surrogate_loads_packed(q, self.data, out))
        return out, inside

    def loads(self, pose) -> np.ndarray:
        out, inside = self.evaluate(pose)
        self.query_count += 1
        self.out_of_box_count += not inside
        return out
