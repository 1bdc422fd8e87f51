"""The decoder's device stages: integer streams of a batch of clips to local and world transforms.

Two launches over a flat batch (C clips with their own skeletons, layouts and lengths):

1. :func:`integrate_clips` — each task integrates ``width`` consecutive streams of a clip with
   the temporal predictors of ``kernels.predict`` (first value + residuals -> integers) and
   writes their values ``q * step``, frame-major;
2. :func:`reconstruct` — each task rebuilds ``block`` consecutive output frames the way the
   numpy reference ``mocap_archive.codec.reconstruct.reconstruct`` does: LOCAL rotation vectors
   to quaternions, FIXED and NONE joints from their tables, coded position channels in place;
   then, for clips whose ``WORLD`` is set, DIRECTION joints from direction and twist against
   the decoded parent, and forward kinematics (``kernels.fk.fk_numpy``'s world transforms).

The same kernels run on the CPU (one core) and on CUDA; only the decomposition differs: on the
CPU a task takes 8 streams (a frame's 8 values fill a cache line) and 64 frames, on a GPU one
stream and one frame (parallelism). The inner loops are native snippets: Warp's array indexing
(negative-index wrap, a bounds-checked address a value) cost about 2.5x in them. Float64
throughout; on the CPU the result does not depend on the decomposition, and devices agree to
round-off (FMA contraction may differ in the last bits).

Flat layout (see :mod:`mocap_archive.kernels.batch` for the sample layout):

- residuals, the entropy stage's output, one of two kinds per stream (``rank``): int64 rows of
  ``res``, stream ``s`` of clip ``c`` at ``res[clip[RES_BASE] + s * clip[STREAM_LEN] + n]``
  (position 0 its first value, ``n >= 1`` the residual of frame ``n``), or the zstd coder's
  one-byte symbols with their escapes (``kernels.symbols``), the first value in ``first``.
  ``STREAM_LEN`` may stop short of the clip's frames: the recursion only needs the frames up
  to the last one decoded.
- ``vals`` float64, integration's output: frame ``n`` of clip ``c``'s stream ``s`` at
  ``vals[clip[Q_BASE] + n * clip[STREAMS] + s]`` (frame-major: a frame's values are contiguous).
- ``clip_frame_start`` int32 ``(C + 1,)``: clip c's output frames are global frames
  ``[clip_frame_start[c], clip_frame_start[c+1])``; output frame ``k`` of clip c is coded frame
  ``FRAME0 + k * FRAME_STEP`` (a ``frames=slice``).
- per stream (``clip[STREAM_START] + s``): ``predictor`` int32, ``step`` float64, ``stream_clip``;
- per joint (``clip[JOINT_START] + j``): ``joint_code`` (:data:`JointCode`) and the float tables
  of ``kernels.quantize.JointTables``;
- outputs, per sample (``clip[SAMPLE_START] + k * JOINTS + j``): ``lrot``, ``ltrans`` and, for
  clips with ``WORLD`` (DIRECTION joints need their parents' world rotations, so their clips
  always set it), ``grot``, ``gpos``.

Segments (a clip's streams restarting at segment boundaries, each with its own first value)
fit as integration tasks over frame ranges: a task's recursion starts at its segment's first
frame, the values layout stays as it is, and a window needs only the segments it touches.

Rotation vectors become quaternions without trigonometric calls (``kernels.geometry.
rotvec_to_quat``, the encoder's verification using the same code).
"""

from __future__ import annotations

import string
from dataclasses import dataclass

import numpy as np
import warp as wp

from mocap_archive.kernels.geometry import rotvec_c
from mocap_archive.kernels.launch import Launcher, cpu_parts, launch as plain_launch
from mocap_archive.kernels.predict import predicted_delta_c, taps_c
from mocap_archive.kernels.quantize import (
    DIRECTION,
    FIXED,
    LOCAL,
    JointTables,
    direction_reference,
    direction_rotation,
    spherical_to_unit,
)
from mocap_archive.kernels.symbols import ESC, SymbolArrays

__all__ = [
    "ClipInfo",
    "JointCode",
    "CLIP_FIELDS",
    "CPU_WIDTH",
    "CPU_BLOCK",
    "joint_codes",
    "DecodeArrays",
    "integrate_clips_kernel",
    "reconstruct_kernel",
    "integrate_clips",
    "reconstruct",
]

#: per-clip fields of :data:`ClipInfo`, in order
CLIP_FIELDS = ("FRAME0", "FRAME_STEP", "RES_BASE", "Q_BASE", "STREAM_LEN", "STREAM_START", "STREAMS",
               "JOINT_START", "JOINTS", "SAMPLE_START", "WORLD")
(FRAME0, FRAME_STEP, RES_BASE, Q_BASE, STREAM_LEN, STREAM_START, STREAMS, JOINT_START, JOINTS, SAMPLE_START,
 WORLD) = range(len(CLIP_FIELDS))
ClipInfo = wp.types.vector(length=len(CLIP_FIELDS), dtype=wp.int32)
#: per joint: rotation mode, parent (-1 root), first rotation stream (-1), translation stream x, y, z (-1)
JointCode = wp.types.vector(length=6, dtype=wp.int32)
#: task sizes on the CPU: streams an integration task takes, frames a reconstruction task takes
CPU_WIDTH, CPU_BLOCK = 8, 64
#: work (stream values; output samples) worth a core of its own on the CPU, about 2 ms: waking a
#: pool thread and waiting for it cost 0.4-0.5 ms on a 2-core VM (so one 1,950-frame clip stays on one)
INTEGRATE_GRAIN, RECONSTRUCT_GRAIN = 600_000, 200_000

# ---- native snippets -------------------------------------------------------------------------


_INTEGRATE_RUN = string.Template("""
// streams [s0, s0 + n) of one clip, up to 8 at a time held in registers; a stream's residuals
// are int64 rows of res (rank < 0) or zstd symbols in content, escapes from esc_value
$TAPS
double* v = vals.data + base;
for (int k0 = s0; k0 < s0 + n; k0 += 8) {
    const int w = (s0 + n - k0) < 8 ? (s0 + n - k0) : 8;
    unsigned long long val[8], d1[8], d2[8];
    const long long* rows[8];
    const unsigned char* syms[8];
    int p[8], cur[8];
    double sc[8];
    for (int k = 0; k < w; ++k) {
        const int s = sb + k0 + k, r = rank.data[s];
        rows[k] = res.data + res_base + (k0 + k) * length;
        syms[k] = r >= 0 ? content.data + sym_start.data[r] - 1 : content.data;  // symbol f - 1 is frame f's
        cur[k] = r >= 0 ? esc_start.data[r] : 0;
        val[k] = length > 0 ? (unsigned long long)(r >= 0 ? first.data[s] : rows[k][0]) : 0ull;
        if (r >= 0) rows[k] = 0;
        d1[k] = d2[k] = 0ull;
        p[k] = predictor.data[s];
        sc[k] = step.data[s];
        if (length > 0) v[k0 + k] = (double)(long long)val[k] * sc[k];
    }
    for (int f = 1; f < length; ++f) {
        double* row = v + f * streams;
        for (int k = 0; k < w; ++k) {
            unsigned long long x;
            if (rows[k]) {
                x = (unsigned long long)rows[k][f];
            } else {
                const unsigned long long b = syms[k][f];
                x = b == $ESC ? (unsigned long long)esc_value.data[cur[k]++] : (b >> 1) ^ (0ull - (b & 1ull));
            }
            // kernels.predict: frame 1 adds the residual to the previous value, later frames
            // the residual plus the delta predicted from the two before (ids.PREDICTOR_TAPS);
            // unsigned arithmetic wraps like numpy's int64 (a signed overflow would be undefined)
            if (f > 1) x += (unsigned long long)$DELTA;
            d2[k] = d1[k];
            d1[k] = x;
            val[k] += x;
            row[k0 + k] = (double)(long long)val[k] * sc[k];
        }
    }
}
""").substitute(ESC=ESC, TAPS=taps_c(), DELTA=predicted_delta_c("p[k]", "d1[k]", "d2[k]"))


@wp.func_native(_INTEGRATE_RUN)
def _integrate_run(
    res: wp.array(dtype=wp.int64), rank: wp.array(dtype=wp.int32), first: wp.array(dtype=wp.int64),
    content: wp.array(dtype=wp.uint8), sym_start: wp.array(dtype=wp.int32), esc_start: wp.array(dtype=wp.int32),
    esc_value: wp.array(dtype=wp.int64), vals: wp.array(dtype=wp.float64), predictor: wp.array(dtype=wp.int32),
    step: wp.array(dtype=wp.float64), res_base: int, base: int, length: int, streams: int, sb: int, s0: int, n: int,
): ...


_LOCAL_RUN = """
// output frames [k0, k0 + n) of one clip: LOCAL / FIXED / NONE rotations, every translation
const int* codes = (const int*)joint_code.data + 6 * jb;
const double* fixed = (const double*)fixed_rot.data + 4 * jb;
const double* offsets = (const double*)base_trans.data + 3 * jb;
for (int i = 0; i < n; ++i) {
    const double* row = vals.data + base + (frame0 + (k0 + i) * frame_step) * streams;
    double* lr = (double*)lrot.data + 4 * (ob + (k0 + i) * joints);
    double* lt = (double*)ltrans.data + 3 * (ob + (k0 + i) * joints);
    for (int j = 0; j < joints; ++j, lr += 4, lt += 3) {
        const int* code = codes + 6 * j;
        const int mode = code[0];
        if (mode == $LOCAL) {
            const double* x = row + code[2];
            $ROTVEC
        } else if (mode == $FIXED) {
            const double* f = fixed + 4 * j;
            lr[0] = f[0]; lr[1] = f[1]; lr[2] = f[2]; lr[3] = f[3];
        } else {  // NONE; DIRECTION joints are done by the world loop
            lr[0] = 0.0; lr[1] = 0.0; lr[2] = 0.0; lr[3] = 1.0;
        }
        const double* o = offsets + 3 * j;
        lt[0] = code[3] >= 0 ? row[code[3]] : o[0];
        lt[1] = code[4] >= 0 ? row[code[4]] : o[1];
        lt[2] = code[5] >= 0 ? row[code[5]] : o[2];
    }
}
"""


@wp.func_native(string.Template(_LOCAL_RUN).substitute(LOCAL=LOCAL, FIXED=FIXED, ROTVEC=rotvec_c("x[0]", "x[1]", "x[2]", "lr")))
def _local_run(
    vals: wp.array(dtype=wp.float64), base: int, streams: int, frame0: int, frame_step: int, k0: int, n: int,
    joint_code: wp.array(dtype=JointCode), fixed_rot: wp.array(dtype=wp.quatd), base_trans: wp.array(dtype=wp.vec3d),
    jb: int, joints: int, ob: int, lrot: wp.array(dtype=wp.quatd), ltrans: wp.array(dtype=wp.vec3d),
): ...


# ---- tables --------------------------------------------------------------------------------------


def joint_codes(tables: JointTables) -> np.ndarray:
    """int32 ``(J, 6)`` :data:`JointCode` rows of one clip's tables."""
    return np.concatenate(
        [np.stack([tables.rot_mode, tables.parents, tables.rot_col], axis=1), tables.trans_col], axis=1
    ).astype(np.int32)


@dataclass(frozen=True, eq=False)
class DecodeArrays:
    """The inputs of both launches on one device (see the module docstring for the layout).

    Arrays may be longer than the batch needs (the CPU decoder reuses them across calls); only
    ``num_clips`` clips, ``num_streams`` streams (``num_values`` values integrated) and
    ``num_frames`` output frames are read.
    """

    clip_frame_start: wp.array  # int32 (C + 1,)
    clip: wp.array  # ClipInfo (C,)
    stream_clip: wp.array  # int32 (streams,)
    predictor: wp.array  # int32 (streams,)
    step: wp.array  # float64 (streams,)
    joint_code: wp.array  # JointCode (joints,)
    fixed_rot: wp.array  # quatd (joints,)
    base_trans: wp.array  # vec3d (joints,)
    pole_frame: wp.array  # mat33d (joints,)
    rest_axis: wp.array  # vec3d (joints,)
    num_clips: int
    num_streams: int
    num_values: int
    num_frames: int

    @property
    def device(self) -> wp.Device:
        return self.clip.device


# ---- kernels -------------------------------------------------------------------------------------


@wp.kernel(enable_backward=False)
def integrate_clips_kernel(
    task0: int,
    clip: wp.array(dtype=ClipInfo),
    stream_clip: wp.array(dtype=wp.int32),
    predictor: wp.array(dtype=wp.int32),
    step: wp.array(dtype=wp.float64),
    num_streams: int,
    width: int,
    res: wp.array(dtype=wp.int64),
    rank: wp.array(dtype=wp.int32),
    first: wp.array(dtype=wp.int64),
    content: wp.array(dtype=wp.uint8),
    sym_start: wp.array(dtype=wp.int32),
    esc_start: wp.array(dtype=wp.int32),
    esc_value: wp.array(dtype=wp.int64),
    # outputs
    vals: wp.array(dtype=wp.float64),
):
    """Task ``t = task0 + tid`` integrates global streams ``[t * width, (t + 1) * width)`` (split by clip)."""
    s = (task0 + wp.tid()) * width
    end = wp.min(s + width, num_streams)
    while s < end:
        c = stream_clip[s]
        info = clip[c]
        sb = info[STREAM_START]
        n = wp.min(end, sb + info[STREAMS]) - s
        _integrate_run(res, rank, first, content, sym_start, esc_start, esc_value, vals, predictor, step,
                       info[RES_BASE], info[Q_BASE], info[STREAM_LEN], info[STREAMS], sb, s - sb, n)
        s += n


@wp.func
def _clip_of(clip_frame_start: wp.array(dtype=wp.int32), num_clips: int, t: int) -> int:
    """The clip whose output frames hold global frame ``t``: the last c with start <= t (so
    clips without frames are passed over)."""
    lo = int(0)
    hi = num_clips
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if clip_frame_start[mid] <= t:
            lo = mid
        else:
            hi = mid
    return lo


@wp.func
def _world_frame(
    vals: wp.array(dtype=wp.float64), row: int, jb: int, joints: int, ob: int,
    joint_code: wp.array(dtype=JointCode), pole_frame: wp.array(dtype=wp.mat33d), rest_axis: wp.array(dtype=wp.vec3d),
    lrot: wp.array(dtype=wp.quatd), ltrans: wp.array(dtype=wp.vec3d), grot: wp.array(dtype=wp.quatd), gpos: wp.array(dtype=wp.vec3d),
):
    """One frame's DIRECTION joints (from their decoded parents) and world transforms."""
    zero = wp.float64(0.0)
    for j in range(joints):
        jj = jb + j
        code = joint_code[jj]
        p = code[1]
        parent_rot = wp.quatd(zero, zero, zero, wp.float64(1.0))
        if p >= 0:
            parent_rot = grot[ob + p]
        local = lrot[ob + j]
        if code[0] == DIRECTION:
            col = row + code[2]
            u = spherical_to_unit(vals[col], vals[col + 1], pole_frame[jj])
            reference = direction_reference(parent_rot, rest_axis[jj], u)
            local = wp.quat_inverse(parent_rot) * direction_rotation(reference, u, vals[col + 2])
            lrot[ob + j] = local
        tr = ltrans[ob + j]
        if p >= 0:
            grot[ob + j] = parent_rot * local
            gpos[ob + j] = gpos[ob + p] + wp.quat_rotate(parent_rot, tr)
        else:
            grot[ob + j] = local
            gpos[ob + j] = tr


@wp.kernel(enable_backward=False)
def reconstruct_kernel(
    task0: int,
    clip_frame_start: wp.array(dtype=wp.int32),
    clip: wp.array(dtype=ClipInfo),
    num_clips: int,
    num_frames: int,
    block: int,
    vals: wp.array(dtype=wp.float64),
    joint_code: wp.array(dtype=JointCode),
    fixed_rot: wp.array(dtype=wp.quatd),
    base_trans: wp.array(dtype=wp.vec3d),
    pole_frame: wp.array(dtype=wp.mat33d),
    rest_axis: wp.array(dtype=wp.vec3d),
    # outputs
    lrot: wp.array(dtype=wp.quatd),
    ltrans: wp.array(dtype=wp.vec3d),
    grot: wp.array(dtype=wp.quatd),
    gpos: wp.array(dtype=wp.vec3d),
):
    """Task ``t = task0 + tid`` rebuilds global output frames ``[t * block, (t + 1) * block)`` (split by clip)."""
    g = (task0 + wp.tid()) * block
    end = wp.min(g + block, num_frames)
    while g < end:
        c = _clip_of(clip_frame_start, num_clips, g)
        info = clip[c]
        k0 = g - clip_frame_start[c]
        n = wp.min(end, clip_frame_start[c + 1]) - g
        base = info[Q_BASE]
        streams = info[STREAMS]
        jb = info[JOINT_START]
        joints = info[JOINTS]
        ob = info[SAMPLE_START]
        _local_run(vals, base, streams, info[FRAME0], info[FRAME_STEP], k0, n, joint_code, fixed_rot, base_trans,
                   jb, joints, ob, lrot, ltrans)
        if info[WORLD] != 0:
            for i in range(n):
                k = k0 + i
                _world_frame(vals, base + (info[FRAME0] + k * info[FRAME_STEP]) * streams, jb, joints, ob + k * joints,
                             joint_code, pole_frame, rest_axis, lrot, ltrans, grot, gpos)
        g += n


# ---- launches ------------------------------------------------------------------------------------


def _check(name: str, arr: wp.array, dtype, device: wp.Device) -> None:
    if arr.dtype != dtype or arr.device != device or (arr.size and not arr.is_contiguous):
        raise ValueError(
            f"{name}: expected a contiguous {dtype.__name__} array on {device}; "
            f"got {arr.dtype.__name__} {arr.shape} on {arr.device}"
        )


def integrate_clips(
    arrays: DecodeArrays, res: wp.array, rank: wp.array, first: wp.array, symbols: SymbolArrays, vals: wp.array,
    width: int | None = None, launch: Launcher = plain_launch,
) -> None:
    """Integrate every stream of the batch into ``vals`` (stage 1). Stream ``s`` reads its
    residuals from ``res`` when ``rank[s] < 0``, else from zstd symbols ``rank[s]`` of
    ``symbols`` (``kernels.symbols``), its first value then ``first[s]``. ``width``: streams a
    task (default: :data:`CPU_WIDTH` on the CPU, 1 on a GPU); ``launch``: ``kernels.launch.launch`` or
    a ``kernels.launch.LaunchCache``'s (either splits the CPU's tasks over cores, :func:`~mocap_archive.kernels.launch.cpu_parts`)."""
    dev = arrays.device
    for name, arr, dtype in (("res", res, wp.int64), ("rank", rank, wp.int32), ("first", first, wp.int64),
                             ("vals", vals, wp.float64)):
        _check(name, arr, dtype, dev)
    width = width or (CPU_WIDTH if dev.is_cpu else 1)
    if arrays.num_streams:
        tasks = -(-arrays.num_streams // width)
        launch(
            integrate_clips_kernel,
            dim=tasks,
            inputs=[0, arrays.clip, arrays.stream_clip, arrays.predictor, arrays.step, arrays.num_streams, width, res,
                    rank, first, symbols.content, symbols.sym_start, symbols.esc_start, symbols.esc_value],
            outputs=[vals],
            device=dev,
            parts=cpu_parts(dev, arrays.num_values, INTEGRATE_GRAIN, tasks),
        )


def reconstruct(
    arrays: DecodeArrays, vals: wp.array, lrot: wp.array, ltrans: wp.array, grot: wp.array, gpos: wp.array,
    block: int | None = None, launch: Launcher = plain_launch,
) -> None:
    """Local transforms (and world ones for clips with ``WORLD``) of every output frame, stage 2.

    ``grot`` / ``gpos`` may be empty when no clip of the batch sets ``WORLD``. ``block``: frames
    a task (default: :data:`CPU_BLOCK` on the CPU, 1 on a GPU); ``launch`` as in
    :func:`integrate_clips`.
    """
    dev = arrays.device
    _check("vals", vals, wp.float64, dev)
    for name, arr, dtype in (("lrot", lrot, wp.quatd), ("ltrans", ltrans, wp.vec3d),
                             ("grot", grot, wp.quatd), ("gpos", gpos, wp.vec3d)):
        _check(name, arr, dtype, dev)
    block = block or (CPU_BLOCK if dev.is_cpu else 1)
    if arrays.num_frames:
        tasks = -(-arrays.num_frames // block)
        launch(
            reconstruct_kernel,
            dim=tasks,
            inputs=[0, arrays.clip_frame_start, arrays.clip, arrays.num_clips, arrays.num_frames, block, vals,
                    arrays.joint_code, arrays.fixed_rot, arrays.base_trans, arrays.pole_frame, arrays.rest_axis],
            outputs=[lrot, ltrans, grot, gpos],
            device=dev,
            parts=cpu_parts(dev, lrot.size, RECONSTRUCT_GRAIN, tasks),
        )
