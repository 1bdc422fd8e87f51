"""Rate-distortion-optimised quantisation (RDOQ): cheaper integers where a frame's own error allows.

The bound is on world positions (or shell vertices), not on each channel, and a decoded frame
is a pure function of that frame's integers (prediction changes how they are coded, not what
they decode to). So after the verified gain search each frame may take, per stream, an integer
within one of its own that the entropy coder codes in fewer bits, as long as the frame decoded
from all of its integers stays within the bound: checked exactly, with the decoder's maths.

One thread per frame; frames of one parity at a time (:func:`rdoq_pass`), the other parity
fixed, for :data:`ROUNDS` rounds (on the CPU a pass is split over cores by frame range). A
thread reads its neighbours from ``q_in`` and writes only its own row of ``q_out``:

1. per stream, the integer in ``{q - 1, q, q + 1}`` whose estimated bits are fewest (the first
   of equals in that order): the residuals it touches (its frame's and the next three frames',
   under the predictor the predict stage chose for the stream's segment) and the contexts of
   the two after. Two estimates (``kind``): :data:`UNITS`, the predictor choice's
   ``log2(1 + 2|r|)`` (``kernels.predict.cost_units``: zstd's kind of cost), and
   :data:`CONTEXT`, ctx's kind: the magnitude class ``min(bitlen |r|, 15)`` priced in the
   context of the larger class of the two previous residuals (capped at 7) from the clip's own
   class statistics (:func:`class_counts`), plus the class's raw low bits;
2. the frame takes all of them if its decoded error is within ``limit``;
3. otherwise each change alone is measured (only its joint's subtree is rebuilt: joints are
   topological, so a joint's subtree lies in ``[j, sub_end[j])``), the passing changes are
   ranked by bits saved per unit of error (exact integer ratios, :func:`error_units`; ties:
   the lower stream first) and the frame keeps the longest prefix of that ranking that
   passes, found by bisection.

A segment's first frame (its integers are stored as they are) is left as it is. Frames are
rebuilt the way ``kernels.quantize`` rebuilds them (its Warp functions; the twin its numpy
twins), so a frame left alone has the error the search measured and the kernel and its numpy
twin :func:`rdoq_numpy` take the same decisions. :func:`measure` gives the errors of the
result. Flat layout: ``kernels.quantize`` (its :class:`~mocap_archive.kernels.quantize.QuantizeArrays`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from mocap_archive.kernels.geometry import (
    direction_reference,
    direction_rotation,
    direction_rotation_numpy,
    rotvec_to_quat,
    spherical_to_unit,
    spherical_to_unit_numpy,
)
from mocap_archive.kernels.launch import cpu_parts, launch
from mocap_archive.kernels.predict import (
    COST_UNIT,
    cost_table,
    cost_units,
    predicted_delta,
    predicted_delta_numpy,
    residual_units,
)
from mocap_archive.kernels.quantize import (
    DIRECTION,
    FIXED,
    LOCAL,
    DeviceQuantizeBatch,
    QuantizeArrays,
    QuantizeBatch,
    clip_tables,
    depth_levels,
    level_positions,
    level_start,
    not_nan,
    point_errors,
    shell_error,
)
from mocap_archive.rotations import quat_mul as quat_mul_numpy
from mocap_archive.rotations import rotvec_to_quat as rotvec_to_quat_numpy

__all__ = [
    "UNITS", "CONTEXT", "ROUNDS", "CLASSES", "CONTEXTS", "RdoqTables", "rdoq_tables", "class_counts",
    "class_counts_numpy", "context_costs", "rdoq_pass", "rdoq", "rdoq_numpy", "measure", "measure_numpy",
]

#: bit estimates: the predictor choice's log2(1 + 2|r|), or ctx's magnitude classes in context
UNITS, CONTEXT = 0, 1
#: rounds of the two parities
ROUNDS = 3
#: magnitude classes ``min(bitlen |r|, 15)`` and contexts ``min(max of the two previous, 7)``
CLASSES, CONTEXTS = 16, 8
_TABLE = CLASSES * CONTEXTS
#: a pass's values per CPU launch part (``kernels.launch.cpu_parts``): a few milliseconds of work
PASS_GRAIN = 20_000
#: a passing error is ranked in units of limit / ERROR_UNITS (:func:`error_units`)
ERROR_UNITS = 1 << 20
_W_ERROR_UNITS = wp.constant(wp.float64(ERROR_UNITS))


@dataclass(frozen=True, eq=False)
class RdoqTables:
    """What a pass needs beside the quantize batch, numpy (host) arrays.

    Attributes:
        seg_first, seg_end: int32 ``(total_frames,)``: the clip-local first and end frame of each
            frame's segment.
        pred_base: int32 ``(total_frames,)``: where the predictor ids of that segment's streams
            start in ``predictors``.
        predictors: int32 ``(total segment streams,)``: the predict stage's ids.
        stream_joint: int32 ``(total_streams,)``: the clip-local joint each stream rebuilds.
        sub_end: int32 ``(total_joints,)``: one past the last clip-local joint of each joint's subtree.
        active: int32 ``(C,)``: clips to refine.
        costs: int64 ``(C * CONTEXTS * CLASSES,)``: each clip's context cost table (zeros for UNITS).
    """

    seg_first: np.ndarray
    seg_end: np.ndarray
    pred_base: np.ndarray
    predictors: np.ndarray
    stream_joint: np.ndarray
    sub_end: np.ndarray
    active: np.ndarray
    costs: np.ndarray


def rdoq_tables(batch: QuantizeBatch, clip: np.ndarray, frame0: np.ndarray, frames: np.ndarray,
                stream_start: np.ndarray, predictors: np.ndarray, active: np.ndarray,
                costs: np.ndarray | None = None) -> RdoqTables:
    """Tables of a batch whose segments are ``clip``, ``frame0`` and ``frames`` (flat, clip-major,
    in frame order, as ``codec.segments.SegmentTable``) with their streams' predictor ids at
    ``predictors[stream_start[g]:]``; ``costs`` from :func:`context_costs` (None: UNITS)."""
    frames = np.asarray(frames, np.int64)  # segments lie in global frame order: one repeat each
    seg_first = np.repeat(frame0, frames).astype(np.int32)
    seg_end = np.repeat(np.asarray(frame0) + frames, frames).astype(np.int32)
    pred_base = np.repeat(np.asarray(stream_start)[: len(frames)], frames).astype(np.int32)
    joint_clip = np.repeat(np.arange(batch.num_clips), np.diff(batch.joint_start))
    local = np.arange(len(batch.parents)) - batch.joint_start[joint_clip]
    stream_joint = np.zeros(batch.num_streams, np.int32)
    first = batch.stream_start[joint_clip]
    rot = np.flatnonzero(np.isin(batch.rot_mode, (LOCAL, DIRECTION)))
    for k in range(3):
        stream_joint[first[rot] + batch.rot_col[rot] + k] = local[rot]
    jj, axes = np.nonzero(batch.trans_col >= 0)
    stream_joint[first[jj] + batch.trans_col[jj, axes]] = local[jj]
    sub_end = (local + 1).astype(np.int32)  # children close their parents' subtrees, a level a sweep
    child = np.flatnonzero(batch.parents >= 0)
    parent = batch.joint_start[joint_clip[child]] + batch.parents[child]
    while (sub_end[child] > sub_end[parent]).any():
        np.maximum.at(sub_end, parent, sub_end[child])
    costs = np.zeros(batch.num_clips * _TABLE, np.int64) if costs is None else np.asarray(costs, np.int64).ravel()
    return RdoqTables(seg_first, seg_end, pred_base, np.asarray(predictors, np.int32), stream_joint, sub_end,
                      np.asarray(active, np.int32), costs)


# ---- bit estimates ----------------------------------------------------------------------


@wp.func
def magnitude_class(r: wp.int64) -> int:
    """``min(bitlen |r|, 15)``: ctx's magnitude class of a residual (a binary search)."""
    v = wp.abs(r)
    if v >= wp.int64(32768):
        return 15
    k = int(0)
    if v >= wp.int64(256):
        v = v >> wp.int64(8)
        k += 8
    if v >= wp.int64(16):
        v = v >> wp.int64(4)
        k += 4
    if v >= wp.int64(4):
        v = v >> wp.int64(2)
        k += 2
    if v >= wp.int64(2):
        v = v >> wp.int64(1)
        k += 1
    if v >= wp.int64(1):
        k += 1
    return k


@wp.kernel
def class_counts_kernel(
    q: wp.array(dtype=wp.int64),
    start: wp.array(dtype=wp.int32),
    length: wp.array(dtype=wp.int32),
    stride: wp.array(dtype=wp.int32),
    stream_clip: wp.array(dtype=wp.int32),
    counts: wp.array(dtype=wp.int32),
):
    """One thread per integer stream: the (context, class) pairs of its frame-to-frame
    differences added to its clip's counts."""
    i = wp.tid()
    base = stream_clip[i] * _TABLE
    c1 = int(0)
    c2 = int(0)
    prev = wp.int64(0)
    for n in range(length[i]):
        x = q[start[i] + n * stride[i]]
        if n > 0:
            k = magnitude_class(x - prev)
            wp.atomic_add(counts, base + wp.min(wp.max(c1, c2), CONTEXTS - 1) * CLASSES + k, 1)
            c2 = c1
            c1 = k
        prev = x


def _classes(r: np.ndarray) -> np.ndarray:
    """:func:`magnitude_class` of int64 residuals."""
    return np.minimum(np.frexp(np.abs(r).astype(np.float64))[1], 15).astype(np.int64)  # exact below 2**53


def class_counts(q: wp.array, start, length, stride, stream_clip, num_clips: int) -> np.ndarray:
    """int64 ``(C, CONTEXTS, CLASSES)``: per clip, how often each magnitude class follows each
    context among the frame-to-frame differences of the integer streams ``(start, length,
    stride)`` of ``q`` (a segment's streams each), on ``q``'s device. The differences, not the
    predicted residuals: on the ACL clips their statistics priced the changes better."""
    dev = q.device
    counts = wp.zeros(num_clips * _TABLE, dtype=wp.int32, device=dev)
    arrays = [wp.array(np.asarray(a, np.int32), dtype=wp.int32, device=dev)
              for a in (start, length, stride, stream_clip)]
    if len(start):
        wp.launch(class_counts_kernel, dim=len(start), inputs=[q, *arrays], outputs=[counts], device=dev)
    return counts.numpy().astype(np.int64).reshape(num_clips, CONTEXTS, CLASSES)


def class_counts_numpy(q: np.ndarray, start, length, stride, stream_clip, num_clips: int) -> np.ndarray:
    """The numpy twin of :func:`class_counts`."""
    counts = np.zeros((num_clips, CONTEXTS, CLASSES), np.int64)
    for s0, n, st, c in zip(start, length, stride, stream_clip):
        k = _classes(np.diff(q[s0 : s0 + n * st : st]))
        ctx = np.zeros(len(k), np.int64)
        ctx[1:] = k[:-1]
        ctx[2:] = np.maximum(ctx[2:], k[:-2])
        np.add.at(counts[c], (np.minimum(ctx, CONTEXTS - 1), k), 1)
    return counts


def context_costs(counts: np.ndarray) -> np.ndarray:
    """int64 ``(C, CONTEXTS, CLASSES)`` in ``COST_UNIT`` a bit: ``-log2`` of each class's share
    in its context (one pseudo-count each), plus the class's ``k`` raw bits (sign and low bits)."""
    p = (counts + 1.0) / (counts + 1.0).sum(axis=2, keepdims=True)
    return np.rint(-np.log2(p) * COST_UNIT).astype(np.int64) + np.arange(CLASSES) * COST_UNIT


# ---- the pass -----------------------------------------------------------------------------


#: a stream's integers at frames ``f - 5 .. f + 5``: all that the residuals frame ``f`` touches read
window11 = wp.types.vector(length=11, dtype=wp.int64)
#: frames after ``f`` whose estimated bits its integer changes: its own residual and the next
#: three (a predictor reads three integers back), then two whose contexts hold those residuals
_AFTER = 6


@wp.func
def stream_window(q: wp.array(dtype=wp.int64), row0: int, streams: int, s: int, f: int, a: int, e: int) -> window11:
    """Stream ``s``'s integers at frames ``f - 5 .. f + 5`` (0 outside the segment ``[a, e)``)."""
    x = window11()
    for k in range(11):
        g = f - 5 + k
        if g >= a and g < e:
            x[k] = q[row0 + g * streams + s]
    return x


@wp.func
def window_at(x: window11, v: wp.int64, i: int) -> wp.int64:
    """Entry ``i`` of the window, frame ``f`` (entry 5) taking ``v``."""
    if i == 5:
        return v
    return x[i]


@wp.func
def residual_at(x: window11, v: wp.int64, f: int, g: int, a: int, e: int, predictor: int) -> wp.int64:
    """Residual of clip-local frame ``g`` (``f - 2 .. f + 5``) from the window ``x`` around
    frame ``f``, with frame ``f`` at ``v`` (0 outside the segment ``[a, e)`` and at its first
    frame, stored as it is)."""
    if g <= a or g >= e:
        return wp.int64(0)
    i = g - f + 5
    x1 = window_at(x, v, i - 1)
    d = window_at(x, v, i) - x1
    if g == a + 1:
        return d
    x2 = window_at(x, v, i - 2)
    d2 = wp.int64(0)
    if g >= a + 3:
        d2 = x2 - window_at(x, v, i - 3)
    return d - predicted_delta(predictor, x1 - x2, d2)


@wp.func
def window_bits(x: window11, f: int, v: wp.int64, a: int, e: int, predictor: int, kind: int,
                costs: wp.array(dtype=wp.int64), cost_base: int, unit_table: wp.array(dtype=wp.int64)) -> wp.int64:
    """Estimated bits (``COST_UNIT`` units) of the residuals of frames ``f .. f + 5`` with frame
    ``f`` at ``v``: all that its integer changes."""
    c2 = magnitude_class(residual_at(x, v, f, f - 2, a, e, predictor))
    c1 = magnitude_class(residual_at(x, v, f, f - 1, a, e, predictor))
    total = wp.int64(0)
    for k in range(_AFTER):
        r = residual_at(x, v, f, f + k, a, e, predictor)
        c = magnitude_class(r)
        if f + k < e:
            if kind == UNITS:
                total += cost_units(r, unit_table)
            else:
                total += costs[cost_base + wp.min(wp.max(c1, c2), CONTEXTS - 1) * CLASSES + c]
        c2 = c1
        c1 = c
    return total


@wp.func
def rebuild_joint(b: QuantizeArrays, step: wp.array(dtype=wp.float64), row: wp.array(dtype=wp.int64), vb: int, sb: int,
                  over: int, over_v: wp.int64, joint_base: int, sample_base: int, j: int, lo: int,
                  base_pos: wp.array(dtype=wp.vec3d), base_rot: wp.array(dtype=wp.quatd),
                  gpos: wp.array(dtype=wp.vec3d), grot: wp.array(dtype=wp.quatd), shell: wp.float64) -> wp.float64:
    """Rebuild clip-local joint ``j`` of a frame from integers ``row[vb + s]`` (stream ``over``
    taking ``over_v`` instead), as ``kernels.quantize`` does; parents at or after ``lo`` are read
    from ``gpos``/``grot`` (where this writes), earlier ones from ``base_*``. Returns the
    joint's bounded error (NaN counts as infinite)."""
    jj = joint_base + j
    i = sample_base + j
    p = b.parents[jj]
    zero = wp.float64(0.0)
    parent_rot = wp.quatd(zero, zero, zero, wp.float64(1.0))
    parent_pos = wp.vec3d(zero, zero, zero)
    if p >= lo:
        parent_rot = grot[sample_base + p]
        parent_pos = gpos[sample_base + p]
    elif p >= 0:
        parent_rot = base_rot[sample_base + p]
        parent_pos = base_pos[sample_base + p]
    mode = b.rot_mode[jj]
    col = b.rot_col[jj]
    lrot = wp.quatd(zero, zero, zero, wp.float64(1.0))
    x = wp.vec3d(zero, zero, zero)
    if mode == LOCAL or mode == DIRECTION:
        for k in range(3):
            qk = row[vb + col + k]
            if col + k == over:
                qk = over_v
            x[k] = wp.float64(qk) * step[sb + col + k]
    if mode == FIXED:
        lrot = b.fixed_rot[jj]
    elif mode == LOCAL:
        lrot = rotvec_to_quat(x)
    world = lrot
    if p >= 0:
        world = parent_rot * lrot
    if mode == DIRECTION:
        u = spherical_to_unit(x[0], x[1], b.pole_frame[jj])
        world = direction_rotation(direction_reference(parent_rot, b.rest_axis[jj], u), u, x[2])
    lpos = b.base_trans[jj]
    for a in range(3):
        tc = b.trans_col[jj, a]
        if tc >= 0:
            qt = row[vb + tc]
            if tc == over:
                qt = over_v
            lpos[a] = wp.float64(qt) * step[sb + tc]
    pos = lpos
    if p >= 0:
        pos = parent_pos + wp.quat_rotate(parent_rot, lpos)
    grot[i] = world
    gpos[i] = pos
    dp = pos - b.true_pos[i]
    if shell > zero:
        return shell_error(dp, world, b.true_rot[i], shell)
    return not_nan(wp.length(dp))


@wp.func
def frame_error(b: QuantizeArrays, step: wp.array(dtype=wp.float64), row: wp.array(dtype=wp.int64), vb: int, sb: int,
                joint_base: int, sample_base: int, joints: int, gpos: wp.array(dtype=wp.vec3d),
                grot: wp.array(dtype=wp.quatd), shell: wp.float64, limit: wp.float64) -> wp.float64:
    """The frame's largest bounded error from integers ``row[vb:]``, stopping past ``limit``."""
    err = wp.float64(0.0)
    for j in range(joints):
        err = wp.max(err, rebuild_joint(b, step, row, vb, sb, -1, wp.int64(0), joint_base, sample_base, j, 0,
                                        gpos, grot, gpos, grot, shell))
        if err > limit:
            break
    return err


@wp.func
def error_units(err: wp.float64, limit: wp.float64) -> wp.int64:
    """A passing error as a whole number of ``limit / ERROR_UNITS`` (at least 1), so that changes
    are ranked by exact integer ratios: float errors of two devices differ in their last bits,
    and many changes of a frame tie (they leave its largest error where it was)."""
    return wp.max(wp.int64(wp.ceil(err / limit * _W_ERROR_UNITS)), wp.int64(1))


@wp.kernel
def rdoq_pass_kernel(
    task0: int,
    b: QuantizeArrays,
    step: wp.array(dtype=wp.float64),
    parity: int,
    limit: wp.float64,
    shell: wp.float64,
    kind: int,
    unit_table: wp.array(dtype=wp.int64),
    costs: wp.array(dtype=wp.int64),
    seg_first: wp.array(dtype=wp.int32),
    seg_end: wp.array(dtype=wp.int32),
    pred_base: wp.array(dtype=wp.int32),
    predictors: wp.array(dtype=wp.int32),
    stream_joint: wp.array(dtype=wp.int32),
    sub_end: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    q_in: wp.array(dtype=wp.int64),
    # scratch, per value and per sample
    cand: wp.array(dtype=wp.int64),
    saved: wp.array(dtype=wp.int64),
    err_units: wp.array(dtype=wp.int64),
    order: wp.array(dtype=wp.int32),
    err_before: wp.array(dtype=wp.float64),
    err_after: wp.array(dtype=wp.float64),
    base_pos: wp.array(dtype=wp.vec3d),
    base_rot: wp.array(dtype=wp.quatd),
    trial_pos: wp.array(dtype=wp.vec3d),
    trial_rot: wp.array(dtype=wp.quatd),
    # output: rows of this parity (the others must hold q_in's)
    q_out: wp.array(dtype=wp.int64),
):
    """One thread per frame (from frame ``task0``); see the module docstring."""
    t = task0 + wp.tid()
    c = b.frame_clip[t]
    if active[c] == 0:
        return
    f = t - b.frame_start[c]
    a = seg_first[t]
    if f % 2 != parity or f == a:
        return
    e = seg_end[t]
    joint_base = b.joint_start[c]
    joints = b.joint_start[c + 1] - joint_base
    sample_base = b.sample_start[c] + f * joints
    sb = b.stream_start[c]
    streams = b.stream_start[c + 1] - sb
    row0 = b.value_start[c]
    vb = row0 + f * streams
    cost_base = c * _TABLE
    changed = int(0)
    for s in range(streams):
        pred = predictors[pred_base[t] + s]
        x = stream_window(q_in, row0, streams, s, f, a, e)
        v0 = x[5]
        bits0 = window_bits(x, f, v0, a, e, pred, kind, costs, cost_base, unit_table)
        best = v0
        best_bits = bits0
        for k in range(2):
            v = v0 + wp.int64(2 * k - 1)
            bits = window_bits(x, f, v, a, e, pred, kind, costs, cost_base, unit_table)
            if bits < best_bits:
                best = v
                best_bits = bits
        cand[vb + s] = best
        saved[vb + s] = bits0 - best_bits
        if best != v0:
            changed += 1
    if changed == 0:
        return
    if frame_error(b, step, cand, vb, sb, joint_base, sample_base, joints, trial_pos, trial_rot, shell, limit) <= limit:
        for s in range(streams):
            q_out[vb + s] = cand[vb + s]
        return
    # each change alone, on its joint's subtree over the frame as it was
    before = wp.float64(0.0)  # the frame as it was: each joint's error, prefix and suffix maxima
    for j in range(joints):
        e_j = rebuild_joint(b, step, q_in, vb, sb, -1, wp.int64(0), joint_base, sample_base, j, 0,
                            base_pos, base_rot, base_pos, base_rot, shell)
        err_before[sample_base + j] = before
        err_after[sample_base + j] = e_j
        before = wp.max(before, e_j)
    after = wp.float64(0.0)
    for jr in range(joints):
        j = joints - 1 - jr
        after = wp.max(after, err_after[sample_base + j])
        err_after[sample_base + j] = after
    passing = int(0)
    for s in range(streams):
        units = wp.int64(0)  # 0: unchanged, or fails alone
        if cand[vb + s] != q_in[vb + s]:
            j0 = stream_joint[sb + s]
            j1 = sub_end[joint_base + j0]
            err = err_before[sample_base + j0]  # the joints outside the subtree are as they were
            if j1 < joints:
                err = wp.max(err, err_after[sample_base + j1])
            for j in range(j0, j1):
                if err <= limit:
                    err = wp.max(err, rebuild_joint(b, step, q_in, vb, sb, s, cand[vb + s], joint_base, sample_base,
                                                    j, j0, base_pos, base_rot, trial_pos, trial_rot, shell))
            if err <= limit:
                units = error_units(err, limit)
                passing += 1
        err_units[vb + s] = units
    # the passing changes in ``order[vb : vb + passing]``, most bits saved per error first (exact
    # integer ratios; ties: the lower stream first), inserted as they come in stream order: a
    # frame's few dozen passing changes, not a count over all pairs of its streams (S**2: that
    # took an eighth of a pass on the 105 streams of a CMU clip)
    n = int(0)
    for s in range(streams):
        if err_units[vb + s] > wp.int64(0):
            i = n
            while i > 0:
                k = order[vb + i - 1]
                if saved[vb + s] * err_units[vb + k] > saved[vb + k] * err_units[vb + s]:
                    order[vb + i] = k
                    i -= 1
                else:
                    break
            order[vb + i] = s
            n += 1
    lo = int(0)
    hi = passing
    while lo < hi:  # the longest passing prefix of the ranking
        mid = (lo + hi + 1) // 2
        for s in range(streams):
            q_out[vb + s] = q_in[vb + s]
        for i in range(mid):
            s = order[vb + i]
            q_out[vb + s] = cand[vb + s]
        if frame_error(b, step, q_out, vb, sb, joint_base, sample_base, joints, trial_pos, trial_rot, shell,
                       limit) <= limit:
            lo = mid
        else:
            hi = mid - 1
    for s in range(streams):
        q_out[vb + s] = q_in[vb + s]
    for i in range(lo):
        s = order[vb + i]
        q_out[vb + s] = cand[vb + s]


class _Scratch:
    """A pass's per-value and per-sample work arrays, allocated once for all passes."""

    def __init__(self, batch: DeviceQuantizeBatch) -> None:
        d = batch.device
        self.cand = wp.empty(batch.num_values, dtype=wp.int64, device=d)
        self.saved = wp.empty(batch.num_values, dtype=wp.int64, device=d)
        self.err_units = wp.empty(batch.num_values, dtype=wp.int64, device=d)
        self.order = wp.empty(batch.num_values, dtype=wp.int32, device=d)
        self.err_before = wp.empty(batch.num_samples, dtype=wp.float64, device=d)
        self.err_after = wp.empty(batch.num_samples, dtype=wp.float64, device=d)
        self.pos = [wp.empty(batch.num_samples, dtype=wp.vec3d, device=d) for _ in range(2)]
        self.rot = [wp.empty(batch.num_samples, dtype=wp.quatd, device=d) for _ in range(2)]


def _device_tables(tables: RdoqTables, device: wp.Device) -> list[wp.array]:
    arrays = [wp.array(tables.costs, dtype=wp.int64, device=device)]
    for name in ("seg_first", "seg_end", "pred_base", "predictors", "stream_joint", "sub_end", "active"):
        arrays.append(wp.array(getattr(tables, name), dtype=wp.int32, device=device))
    return arrays


def rdoq_pass(batch: DeviceQuantizeBatch, step: wp.array, parity: int, limit: float, shell: float, kind: int,
              tables: list[wp.array], q_in: wp.array, q_out: wp.array, scratch: _Scratch) -> None:
    """One pass over the frames of ``parity``: ``q_out`` (a copy of ``q_in``) gets their rows."""
    dev = batch.device
    s = scratch
    launch(
        rdoq_pass_kernel,
        dim=batch.num_frames,
        parts=cpu_parts(dev, batch.num_values, PASS_GRAIN, batch.num_frames),
        inputs=[0, batch.arrays, step, int(parity), wp.float64(limit), wp.float64(shell), int(kind), cost_table(dev),
                *tables, q_in, s.cand, s.saved, s.err_units, s.order, s.err_before, s.err_after, s.pos[0], s.rot[0],
                s.pos[1], s.rot[1]],
        outputs=[q_out],
        device=dev,
    )


def rdoq(batch: DeviceQuantizeBatch, step: np.ndarray, q: wp.array, tables: RdoqTables, limit: float, shell: float,
         kind: int, rounds: int = ROUNDS) -> wp.array:
    """:data:`ROUNDS` rounds of both parities over the active clips of ``batch``, from integers
    ``q`` (every frame within ``limit``); returns the new integers (a new array on its device)."""
    dev = batch.device
    steps = wp.array(np.asarray(step, np.float64), dtype=wp.float64, device=dev)
    arrays = _device_tables(tables, dev)
    scratch = _Scratch(batch)
    cur, nxt = wp.clone(q), wp.empty_like(q)
    for parity in [0, 1] * rounds:
        wp.copy(nxt, cur)
        rdoq_pass(batch, steps, parity, limit, shell, kind, arrays, cur, nxt, scratch)
        cur, nxt = nxt, cur
    return cur


# ---- measuring the result -----------------------------------------------------------------


@wp.kernel
def measure_kernel(
    b: QuantizeArrays,
    step: wp.array(dtype=wp.float64),
    q: wp.array(dtype=wp.int64),
    shell: wp.float64,
    gpos: wp.array(dtype=wp.vec3d),
    grot: wp.array(dtype=wp.quatd),
    frame_pos_max: wp.array(dtype=wp.float64),
    frame_pos_sum: wp.array(dtype=wp.float64),
    clip_err: wp.array(dtype=wp.float64),
):
    """One thread per frame: its clip's largest bounded error (atomic) and the frame's joint
    position errors, from its integers."""
    t = wp.tid()
    c = b.frame_clip[t]
    f = t - b.frame_start[c]
    joint_base = b.joint_start[c]
    joints = b.joint_start[c + 1] - joint_base
    sample_base = b.sample_start[c] + f * joints
    sb = b.stream_start[c]
    vb = b.value_start[c] + f * (b.stream_start[c + 1] - sb)
    err = wp.float64(0.0)
    pos_max = wp.float64(0.0)
    pos_sum = wp.float64(0.0)
    for j in range(joints):
        err = wp.max(err, rebuild_joint(b, step, q, vb, sb, -1, wp.int64(0), joint_base, sample_base, j, 0,
                                        gpos, grot, gpos, grot, shell))
        d = not_nan(wp.length(gpos[sample_base + j] - b.true_pos[sample_base + j]))
        pos_max = wp.max(pos_max, d)
        pos_sum += d
    frame_pos_max[t] = pos_max
    frame_pos_sum[t] = pos_sum
    wp.atomic_max(clip_err, c, err)


def measure(batch: DeviceQuantizeBatch, step: np.ndarray, q: wp.array, shell: float) -> tuple[np.ndarray, ...]:
    """Per clip the largest bounded error of integers ``q``, per frame the largest and summed
    joint position errors (host arrays)."""
    dev = batch.device
    outs = [wp.empty(batch.num_samples, dtype=wp.vec3d, device=dev),
            wp.empty(batch.num_samples, dtype=wp.quatd, device=dev)]
    frame = [wp.zeros(batch.num_frames, dtype=wp.float64, device=dev) for _ in range(2)]
    clip_err = wp.zeros(batch.num_clips, dtype=wp.float64, device=dev)
    if batch.num_frames:
        wp.launch(measure_kernel, dim=batch.num_frames,
                  inputs=[batch.arrays, wp.array(np.asarray(step, np.float64), dtype=wp.float64, device=dev), q,
                          wp.float64(shell)], outputs=[*outs, *frame, clip_err], device=dev)
    return clip_err.numpy(), frame[0].numpy(), frame[1].numpy()


# ---- the numpy twin -----------------------------------------------------------------------


class _ClipFrames:
    """Clip ``c`` of a numpy :class:`QuantizeBatch`: any of its frames rebuilt from integers
    ``(n, S)``, as :func:`rebuild_joint` does, one depth level at a time."""

    def __init__(self, batch: QuantizeBatch, c: int, step: np.ndarray, shell: float) -> None:
        s0, s1 = batch.sample_start[c], batch.sample_start[c + 1]
        self.t = clip_tables(batch, c)
        frames, self.joints = batch.frame_start[c + 1] - batch.frame_start[c], len(self.t.parents)
        self.true_pos = batch.true_pos[s0:s1].reshape(frames, self.joints, 3)
        self.true_rot = batch.true_rot[s0:s1].reshape(frames, self.joints, 4)
        self.step, self.shell = step, shell
        self.levels = depth_levels(self.t.parents)

    def errors(self, q: np.ndarray, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per frame of ``frames`` with integers ``q (n, S)``: the bounded error and the position
        error of each joint, ``(n, J)`` each."""
        t, x = self.t, q * self.step[None, :]
        gpos, grot = np.zeros((len(frames), self.joints, 3)), np.zeros((len(frames), self.joints, 4))
        for at in self.levels:
            root, parent_rot, parent_pos, lrot = level_start(t, at, gpos, grot)
            mode, col = t.rot_mode[at], t.rot_col[at]
            local = np.flatnonzero(mode == LOCAL)
            if len(local):
                lrot[:, local] = rotvec_to_quat_numpy(x[:, col[local, None] + np.arange(3)])
            world = np.where(root[None, :, None], lrot, quat_mul_numpy(parent_rot, lrot))
            direction = np.flatnonzero(mode == DIRECTION)
            if len(direction):
                d = col[direction]
                frame = t.pole_frame[at[direction]]
                u = spherical_to_unit_numpy(x[:, d], x[:, d + 1], frame[:, 0], frame[:, 1], frame[:, 2])
                world[:, direction] = direction_rotation_numpy(parent_rot[:, direction], t.rest_axis[at[direction]],
                                                               u, x[:, d + 2])
            grot[:, at], gpos[:, at] = world, level_positions(t, at, x, root, parent_pos, parent_rot)
        return point_errors(gpos, grot, self.true_pos[frames], self.true_rot[frames], self.shell)

    def frame_error(self, q: np.ndarray, frames: np.ndarray) -> np.ndarray:
        return self.errors(q, frames)[0].max(axis=1, initial=0.0)


def _residuals(q: np.ndarray, f: np.ndarray, v: np.ndarray, g: np.ndarray, a: np.ndarray, e: np.ndarray,
               pred: np.ndarray) -> np.ndarray:
    """:func:`residual_at` for frames ``f (n,)`` set to ``v (n, S)``: residuals of frames ``g``."""
    last = len(q) - 1

    def row(h: np.ndarray) -> np.ndarray:
        return np.where((h == f)[:, None], v, q[np.clip(h, 0, last)])

    x0, x1, x2, x3 = row(g), row(g - 1), row(g - 2), row(g - 3)
    d2 = np.where((g >= a + 3)[:, None], x2 - x3, 0)
    r = (x0 - x1) - predicted_delta_numpy(pred, x1 - x2, d2)
    r = np.where((g == a + 1)[:, None], x0 - x1, r)
    return np.where(((g > a) & (g < e))[:, None], r, 0)


def _window_bits(q, f, v, a, e, pred, kind: int, table: np.ndarray) -> np.ndarray:
    """:func:`window_bits` of frames ``f`` at ``v (n, S)``."""
    r2, r1 = _residuals(q, f, v, f - 2, a, e, pred), _residuals(q, f, v, f - 1, a, e, pred)
    total = np.zeros(v.shape, np.int64)
    for k in range(_AFTER):
        r = _residuals(q, f, v, f + k, a, e, pred)
        if kind == UNITS:
            term = residual_units(r)
        else:
            term = table[np.minimum(np.maximum(_classes(r1), _classes(r2)), CONTEXTS - 1), _classes(r)]
        total += np.where((f + k < e)[:, None], term, 0)
        r2, r1 = r1, r
    return total


def _ranks(saved: np.ndarray, units: np.ndarray, chunk: int = 64) -> np.ndarray:
    """Each frame's passing changes (``units > 0``) ranked as the kernel orders them, by exact
    integer ratios ``saved / units`` (larger first, then the lower stream); others rank ``S``."""
    n, streams = saved.shape
    rank = np.full((n, streams), streams, np.int64)
    order = np.arange(streams)
    for i in range(0, n, chunk):
        sv, un = saved[i : i + chunk], units[i : i + chunk]
        lhs = sv[:, None, :] * un[:, :, None]  # [frame, s, k]: saved[k] * units[s]
        rhs = sv[:, :, None] * un[:, None, :]  # saved[s] * units[k]
        ahead = (lhs > rhs) | ((lhs == rhs) & (order[None, :] < order[:, None])[None])
        r = (ahead & (un > 0)[:, None, :]).sum(axis=2)
        rank[i : i + chunk] = np.where(un > 0, r, streams)
    return rank


def _refine_clip(q0: np.ndarray, frames: _ClipFrames, a: np.ndarray, e: np.ndarray, pred: np.ndarray, kind: int,
                 table: np.ndarray, limit: float, rounds: int) -> np.ndarray:
    """One clip of :func:`rdoq_numpy`: integers ``(F, S)`` -> refined ones. ``a``, ``e``: each
    frame's segment; ``pred``: int ``(F, S)``, each frame's predictor ids."""
    q = q0.copy()
    streams = q.shape[1]
    for parity in [0, 1] * rounds:
        f = np.flatnonzero((np.arange(len(q)) % 2 == parity) & (np.arange(len(q)) != a))
        if not len(f):
            continue
        fa, fe, fp = a[f], e[f], pred[f]
        base = q[f].copy()
        bits0 = _window_bits(q, f, base, fa, fe, fp, kind, table)
        best, best_bits = base.copy(), bits0.copy()
        for dv in (-1, 1):
            bits = _window_bits(q, f, base + dv, fa, fe, fp, kind, table)
            better = bits < best_bits
            best, best_bits = np.where(better, base + dv, best), np.where(better, bits, best_bits)
        changed = best != base
        rows = np.flatnonzero(changed.any(axis=1))
        if not len(rows):
            continue
        new = q.copy()
        ok = frames.frame_error(best[rows], f[rows]) <= limit
        new[f[rows[ok]]] = best[rows[ok]]
        bad = rows[~ok]
        if len(bad):
            fi, ci = np.nonzero(changed[bad])  # each change of a failing frame alone
            single = base[bad][fi]
            single[np.arange(len(fi)), ci] = best[bad][fi, ci]
            err = frames.frame_error(single, f[bad][fi])
            units = np.zeros(changed[bad].shape, np.int64)
            units[fi, ci] = np.where(err <= limit, np.maximum(np.ceil(err / limit * ERROR_UNITS), 1), 0)
            rank = _ranks((bits0 - best_bits)[bad], units)
            lo, hi = np.zeros(len(bad), np.int64), (units > 0).sum(axis=1)
            while (lo < hi).any():
                act = np.flatnonzero(lo < hi)
                mid = (lo[act] + hi[act] + 1) // 2
                trial = np.where(rank[act] < mid[:, None], best[bad][act], base[bad][act])
                passed = frames.frame_error(trial, f[bad][act]) <= limit
                lo[act] = np.where(passed, mid, lo[act])
                hi[act] = np.where(passed, hi[act], mid - 1)
            new[f[bad]] = np.where(rank < lo[:, None], best[bad], base[bad])
        q = new
    return q


def rdoq_numpy(batch: QuantizeBatch, step: np.ndarray, q: np.ndarray, tables: RdoqTables, limit: float, shell: float,
               kind: int, rounds: int = ROUNDS) -> np.ndarray:
    """The numpy twin of :func:`rdoq` (frames of one parity of a clip at once)."""
    out = q.copy()
    blocks = batch.split_values(out)
    costs = tables.costs.reshape(-1, CONTEXTS, CLASSES)
    for c in np.flatnonzero(tables.active):
        f0, f1 = batch.frame_start[c], batch.frame_start[c + 1]
        s0, s1 = batch.stream_start[c], batch.stream_start[c + 1]
        if f1 - f0 < 2 or s1 == s0:
            continue
        pred = tables.predictors[tables.pred_base[f0:f1, None] + np.arange(s1 - s0)]
        frames = _ClipFrames(batch, c, step[s0:s1], shell)
        blocks[c][:] = _refine_clip(blocks[c], frames, tables.seg_first[f0:f1], tables.seg_end[f0:f1], pred, kind,
                                    costs[c], limit, rounds)
    return out


def measure_numpy(batch: QuantizeBatch, step: np.ndarray, q: np.ndarray, shell: float) -> tuple[np.ndarray, ...]:
    """The numpy twin of :func:`measure`."""
    clip_err = np.zeros(batch.num_clips)
    pos_max, pos_sum = np.zeros(batch.num_frames), np.zeros(batch.num_frames)
    for c, block in enumerate(batch.split_values(q)):
        f0, f1 = batch.frame_start[c], batch.frame_start[c + 1]
        if f1 == f0:
            continue
        s0, s1 = batch.stream_start[c], batch.stream_start[c + 1]
        err, d = _ClipFrames(batch, c, step[s0:s1], shell).errors(block, np.arange(f1 - f0))
        clip_err[c] = err.max(initial=0.0)
        pos_max[f0:f1], pos_sum[f0:f1] = d.max(axis=1, initial=0.0), d.sum(axis=1)
    return clip_err, pos_max, pos_sum
