"""The decoder's device stages: integer streams of a batch of clips to local and world transforms.

Two launches over a flat batch (C clips with their own skeletons, layouts and lengths):

1. :func:`integrate_clips` — one thread per stream runs the temporal recursion of
   ``kernels.predict`` in place, turning first value + residuals into the integer stream;
2. :func:`reconstruct` — one thread per output frame walks the joints in topological order the
   way the numpy reference ``mocap_archive.codec.reconstruct.reconstruct`` does (LOCAL rotation
   vectors to quaternions, DIRECTION joints from direction and twist against the decoded parent,
   FIXED and NONE joints from their tables, coded position channels in place), and, where asked,
   forward kinematics in the same thread (``kernels.fk.fk_numpy``'s world positions and rotations).

Both run on the CPU (one core) and on CUDA alike; float64 throughout, so devices agree to
round-off (FMA contraction may differ in the last bits).

Flat layout (see :mod:`mocap_archive.kernels.batch` for the sample layout):

- ``q`` int64: stream ``s`` of clip ``c`` holds its integrated frames at
  ``q[clip[Q_BASE] + s * clip[STREAM_LEN] + f]`` for ``f < STREAM_LEN`` (stream-major, each stream
  contiguous). Before :func:`integrate_clips`, position 0 holds the first value and position ``n``
  the residual of frame ``n``; afterwards the integers. A clip's ``STREAM_LEN`` may stop short of
  its frame count: the recursion only needs the frames up to the last one decoded.
- ``clip_frame_start`` int32 ``(C + 1,)``: clip c's output frames are global frames
  ``[clip_frame_start[c], clip_frame_start[c+1])``; output frame ``k`` of clip c is coded frame
  ``FRAME0 + k * FRAME_STEP`` (a ``frames=slice``).
- per stream (``clip[STREAM_START] + s``): ``predictor`` int32, ``step`` float64;
- per joint (``clip[JOINT_START] + j``): ``joint_code`` (:data:`JointCode`: rotation mode,
  parent, first rotation stream, coded translation stream per axis or -1) and the float tables of
  ``kernels.quantize.JointTables``;
- outputs, per sample (``clip[SAMPLE_START] + k * JOINTS + j``): ``lrot``, ``ltrans`` and, for
  clips whose ``WORLD`` is set, ``grot``, ``gpos``. DIRECTION joints need the decoded parent's
  world rotation, so their clips always set ``WORLD``.

Segments (a clip's streams restarting at segment boundaries) map onto this layout as more
streams: one per (stream, segment), each with its own first value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from mocap_archive.kernels.predict import integrated_delta
from mocap_archive.kernels.quantize import (
    DIRECTION,
    FIXED,
    LOCAL,
    JointTables,
    direction_reference,
    direction_rotation,
    spherical_to_unit,
)
from mocap_archive.kernels.quantize import rotvec_to_quat as rotvec_to_quat_trig

__all__ = [
    "ClipInfo",
    "JointCode",
    "CLIP_FIELDS",
    "rotvec_to_quat",
    "joint_codes",
    "DecodeArrays",
    "integrate_clips_kernel",
    "reconstruct_kernel",
    "integrate_clips",
    "reconstruct",
]

#: per-clip fields of :data:`ClipInfo`, in order
CLIP_FIELDS = ("FRAME0", "FRAME_STEP", "Q_BASE", "STREAM_LEN", "STREAM_START", "STREAMS",
               "JOINT_START", "JOINTS", "SAMPLE_START", "WORLD")
FRAME0, FRAME_STEP, Q_BASE, STREAM_LEN, STREAM_START, STREAMS, JOINT_START, JOINTS, SAMPLE_START, WORLD = range(10)
ClipInfo = wp.types.vector(length=len(CLIP_FIELDS), dtype=wp.int32)
#: per joint: rotation mode, parent (-1 root), first rotation stream (-1), translation stream x, y, z (-1)
JointCode = wp.types.vector(length=6, dtype=wp.int32)

# ---- rotation vector -> quaternion without trigonometric calls ---------------------------------
#
# sin and cos of the half angle are the decoder's costliest maths (two libm calls a joint a frame).
# With h = angle / 4 and x = h**2, sin(h) / h and cos(h) are even Taylor series in x; on
# angle <= 8 (x <= 4) the first 12 and 13 terms leave a remainder below 1e-18, and two
# double-angle steps give sin(angle / 2) / angle = S C / 2 and cos(angle / 2) = C**2 - x S**2.
# The result matches the libm form to a few ulps (tests: 1e-15); decoded rotation vectors stay
# below 2 pi plus a step, and larger ones (only from hostile bytes) take the libm form.

_S = [wp.constant(wp.float64((-1) ** n / math.factorial(2 * n + 1))) for n in range(12)]
_C = [wp.constant(wp.float64((-1) ** n / math.factorial(2 * n))) for n in range(13)]
_POLY_MAX_ANGLE2 = wp.constant(wp.float64(64.0))
_QUARTER2 = wp.constant(wp.float64(0.0625))


@wp.func
def _sinc_cos_quarter(x: wp.float64) -> wp.vec2d:
    """(sin(h) / h, cos(h)) for ``x = h**2 <= 4``, evaluated in Estrin form (short dependency
    chains, so consecutive joints overlap in the CPU's pipelines)."""
    x2 = x * x
    x4 = x2 * x2
    x8 = x4 * x4
    s = ((wp.static(_S[0]) + wp.static(_S[1]) * x) + (wp.static(_S[2]) + wp.static(_S[3]) * x) * x2) + ((wp.static(_S[4]) + wp.static(_S[5]) * x) + (wp.static(_S[6]) + wp.static(_S[7]) * x) * x2) * x4
    s = s + ((wp.static(_S[8]) + wp.static(_S[9]) * x) + (wp.static(_S[10]) + wp.static(_S[11]) * x) * x2) * x8
    c = ((wp.static(_C[0]) + wp.static(_C[1]) * x) + (wp.static(_C[2]) + wp.static(_C[3]) * x) * x2) + ((wp.static(_C[4]) + wp.static(_C[5]) * x) + (wp.static(_C[6]) + wp.static(_C[7]) * x) * x2) * x4
    c = c + ((wp.static(_C[8]) + wp.static(_C[9]) * x) + (wp.static(_C[10]) + wp.static(_C[11]) * x) * x2 + wp.static(_C[12]) * x4) * x8
    return wp.vec2d(s, c)


@wp.func
def rotvec_to_quat(r: wp.vec3d) -> wp.quatd:
    """``rotations.rotvec_to_quat`` for one rotation vector, trig-free (see above)."""
    a2 = wp.dot(r, r)
    if a2 > _POLY_MAX_ANGLE2:
        return rotvec_to_quat_trig(r)
    x = a2 * _QUARTER2
    sc = _sinc_cos_quarter(x)
    k = wp.float64(0.5) * sc[0] * sc[1]
    return wp.quatd(r[0] * k, r[1] * k, r[2] * k, sc[1] * sc[1] - x * sc[0] * sc[0])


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
    ``num_clips`` clips, ``num_streams`` streams and ``num_frames`` output frames are read.
    """

    clip_frame_start: wp.array  # int32 (C + 1,)
    clip: wp.array  # ClipInfo (C,)
    stream_clip: wp.array  # int32 (streams,): clip of each stream, for the integration launch
    predictor: wp.array  # int32 (streams,)
    step: wp.array  # float64 (streams,)
    joint_code: wp.array  # JointCode (joints,)
    fixed_rot: wp.array  # quatd (joints,)
    base_trans: wp.array  # vec3d (joints,)
    pole_frame: wp.array  # mat33d (joints,)
    rest_axis: wp.array  # vec3d (joints,)
    num_clips: int
    num_streams: int
    num_frames: int

    @property
    def device(self) -> wp.Device:
        return self.clip.device


# ---- kernels -------------------------------------------------------------------------------------


@wp.kernel(enable_backward=False)
def integrate_clips_kernel(
    clip: wp.array(dtype=ClipInfo),
    stream_clip: wp.array(dtype=wp.int32),
    predictor: wp.array(dtype=wp.int32),
    # in place: first value + residuals in, integers out
    q: wp.array(dtype=wp.int64),
):
    """One thread per stream of the batch; a thread reads each value before it overwrites it."""
    i = wp.tid()
    c = stream_clip[i]
    info = clip[c]
    length = info[STREAM_LEN]
    start = info[Q_BASE] + (i - info[STREAM_START]) * length
    pid = predictor[i]
    value = q[start]
    d = wp.int64(0)
    for n in range(1, length):
        d = integrated_delta(pid, n, d, q[start + n])
        value = value + d
        q[start + n] = value


@wp.func
def _clip_of(clip_frame_start: wp.array(dtype=wp.int32), num_clips: int, t: int) -> int:
    """The clip whose output frames hold global frame ``t`` (binary search; empty clips skipped)."""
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
def _value(q: wp.array(dtype=wp.int64), step: wp.array(dtype=wp.float64), qb: int, length: int, sb: int, s: int) -> wp.float64:
    return wp.float64(q[qb + s * length]) * step[sb + s]


@wp.kernel(enable_backward=False)
def reconstruct_kernel(
    clip_frame_start: wp.array(dtype=wp.int32),
    clip: wp.array(dtype=ClipInfo),
    num_clips: int,
    q: wp.array(dtype=wp.int64),
    step: wp.array(dtype=wp.float64),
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
    """One thread per output frame of the batch (see the module docstring)."""
    t = wp.tid()
    c = _clip_of(clip_frame_start, num_clips, t)
    info = clip[c]
    k = t - clip_frame_start[c]
    length = info[STREAM_LEN]
    qb = info[Q_BASE] + info[FRAME0] + k * info[FRAME_STEP]
    sb = info[STREAM_START]
    jb = info[JOINT_START]
    joints = info[JOINTS]
    ob = info[SAMPLE_START] + k * joints
    world = info[WORLD]
    zero = wp.float64(0.0)
    identity = wp.quatd(zero, zero, zero, wp.float64(1.0))
    for j in range(joints):
        jj = jb + j
        code = joint_code[jj]
        mode = code[0]
        p = code[1]
        col = code[2]
        parent_rot = identity
        if world != 0 and p >= 0:
            parent_rot = grot[ob + p]
        local = identity
        if mode == FIXED:
            local = fixed_rot[jj]
        elif mode == LOCAL:
            local = rotvec_to_quat(
                wp.vec3d(_value(q, step, qb, length, sb, col), _value(q, step, qb, length, sb, col + 1),
                         _value(q, step, qb, length, sb, col + 2))
            )
        elif mode == DIRECTION:
            u = spherical_to_unit(_value(q, step, qb, length, sb, col), _value(q, step, qb, length, sb, col + 1), pole_frame[jj])
            reference = direction_reference(parent_rot, rest_axis[jj], u)
            local = wp.quat_inverse(parent_rot) * direction_rotation(reference, u, _value(q, step, qb, length, sb, col + 2))
        lrot[ob + j] = local
        tr = base_trans[jj]
        for a in range(3):
            tc = code[3 + a]
            if tc >= 0:
                tr[a] = _value(q, step, qb, length, sb, tc)
        ltrans[ob + j] = tr
        if world != 0:
            if p >= 0:
                grot[ob + j] = parent_rot * local
                gpos[ob + j] = gpos[ob + p] + wp.quat_rotate(parent_rot, tr)
            else:
                grot[ob + j] = local
                gpos[ob + j] = tr


# ---- launches ------------------------------------------------------------------------------------


def _check(name: str, arr: wp.array, dtype, device: wp.Device, rows: int) -> None:
    if arr.dtype != dtype or arr.device != device or arr.shape[0] < rows:
        raise ValueError(
            f"{name}: expected {dtype.__name__} with at least {rows} rows on {device}; "
            f"got {arr.dtype.__name__} {arr.shape} on {arr.device}"
        )


def integrate_clips(arrays: DecodeArrays, q: wp.array) -> None:
    """Integrate every stream of the batch in ``q``, in place (stage 1)."""
    _check("q", q, wp.int64, arrays.device, 0)
    if arrays.num_streams:
        wp.launch(
            integrate_clips_kernel,
            dim=arrays.num_streams,
            inputs=[arrays.clip, arrays.stream_clip, arrays.predictor],
            outputs=[q],
            device=arrays.device,
        )


def reconstruct(
    arrays: DecodeArrays, q: wp.array, lrot: wp.array, ltrans: wp.array, grot: wp.array, gpos: wp.array
) -> None:
    """Local transforms (and world ones for clips with ``WORLD``) of every output frame (stage 2).

    ``grot`` / ``gpos`` may be empty when no clip of the batch sets ``WORLD``.
    """
    dev = arrays.device
    _check("q", q, wp.int64, dev, 0)
    for name, arr, dtype in (("lrot", lrot, wp.quatd), ("ltrans", ltrans, wp.vec3d),
                             ("grot", grot, wp.quatd), ("gpos", gpos, wp.vec3d)):
        _check(name, arr, dtype, dev, 0)
    if arrays.num_frames:
        wp.launch(
            reconstruct_kernel,
            dim=arrays.num_frames,
            inputs=[arrays.clip_frame_start, arrays.clip, arrays.num_clips, q, arrays.step, arrays.joint_code,
                    arrays.fixed_rot, arrays.base_trans, arrays.pole_frame, arrays.rest_axis],
            outputs=[lrot, ltrans, grot, gpos],
            device=dev,
        )
