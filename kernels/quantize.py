"""Quantize, reconstruct and verify: the encoder's inner trial as one batched Warp kernel.

One thread per global frame of a batch of clips (different skeletons, lengths and layouts).
Given per-stream steps it quantizes the frame's continuous stream values onto their absolute
grids (``q = rint(x * (1 / step))``, the reciprocal made once per stream on the host: a
division per value costs more than the rest of the snapping), rebuilds the local transforms
the way ``codec.reconstruct.reconstruct`` does (LOCAL rotations and DIRECTION twists quantized against
the *decoded* parent, as the encoder's ``fill`` hook does), runs FK in the same thread and writes the frame's largest
error of the bounded points (joint positions, or shell vertices when ``shell_distance > 0``),
plus a per-clip ``atomic_max``. Everything is float64 so that a CUDA and a CPU run agree with
each other and with the numpy reference :func:`quantize_numpy`.

Only the reconstruction is the decoder's maths; the rest is kept cheap: the hemisphere of a
LOCAL rotation is told without trigonometry (:func:`hemisphere_sign`), shell vertices come
from the columns of two rotation matrices, and with a ``limit`` a failing trial stops at its
first frame beyond it (on the CPU, where threads run in order, a failing clip then costs a
fraction of its frames).

Flat layout (C clips; clip c has ``F_c`` frames, ``J_c`` joints and ``S_c`` streams), extending
:mod:`mocap_archive.kernels.batch`:

- ``frame_start``, ``joint_start``, ``sample_start`` and ``frame_clip`` as in ``ClipBatch``;
- ``stream_start`` int32 ``(C + 1,)``: clip c's streams are rows ``[stream_start[c],
  stream_start[c+1])`` of the per-stream arrays (``step``);
- ``value_start`` int32 ``(C + 1,)``: clip c's ``(frame, stream)`` values are rows
  ``value_start[c] + f * S_c + s`` (frame-major, as the encoder's ``(F, S)`` arrays) of ``cont``
  and ``q``.

Per joint: ``rot_mode`` (the values of ``codec.layout.RotMode``), ``rot_col`` (clip-local stream
of the joint's first rotation stream: ROTVEC x, y, z or THETA, PHI, TWIST follow it), ``trans_col``
``(J, 3)`` (clip-local stream of each coded translation axis, -1 where the axis is not coded),
``fixed_rot`` (local rotation of FIXED joints), ``base_trans`` (the local translation with the
offsets and FIXED channel values in place), ``pole_frame`` (rows x, y, z of the pole frame of
DIRECTION joints) and ``rest_axis``.

Twist unwrapping. The numpy encoder unwraps each twist over time (``np.unwrap``) before
``rint``, a sequential scan that a per-frame thread cannot do. The decoder uses ``q * step``
only as a rotation angle, so any ``q`` whose ``q * step`` lies within half a step of the twist
modulo 2 pi decodes within the bound; but which multiple of 2 pi is added changes the rounding
residue (2 pi / step is not an integer), i.e. the exact ``q`` and error. So the host puts the
unwrapped *true* twist (measured against the true parent and direction) into ``cont`` at each
TWIST stream, and the kernel adds to its wrapped twist the multiple of 2 pi that brings it
closest to that reference. That is the branch ``np.unwrap`` picks on the decoded sequence
whenever the decoded twist stays within pi of the true one and the clip's first frame is not
within a few steps of +-pi: then ``q`` and errors equal the numpy path's (up to rounding ties).
Otherwise ``q`` may differ from the numpy path by a whole turn, and the verified error (which
the kernel measures on the very ``q`` it writes) still holds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import warp as wp

from mocap_archive.kernels.geometry import (
    continuous_rotvec,
    continuous_rotvec_numpy,
    direction_reference,
    direction_rotation,
    direction_rotation_numpy,
    rotvec_to_quat,
    spherical_to_unit,
    spherical_to_unit_numpy,
    wrapped_twist,
    wrapped_twist_numpy,
)
from mocap_archive.kernels.batch import starts
from mocap_archive.ids import RotMode
from mocap_archive.rotations import quat_conj, quat_identity
from mocap_archive.rotations import quat_mul as quat_mul_numpy
from mocap_archive.rotations import quat_rotate as quat_rotate_numpy
from mocap_archive.rotations import rotvec_to_quat as rotvec_to_quat_numpy

__all__ = [
    "NONE",
    "FIXED",
    "LOCAL",
    "DIRECTION",
    "JointTables",
    "QuantizeBatch",
    "QuantizeArrays",
    "DeviceQuantizeBatch",
    "QuantizeOutputs",
    "quantize_kernel",
    "quantize",
    "quantize_numpy",
    "hemisphere_sign",
    "hemisphere_sign_numpy",
    "keep",
    "device_bytes",
    "clip_tables",
    "depth_levels",
    "level_start",
    "level_positions",
    "point_errors",
]

#: rotation modes as plain ints, for kernel code (:class:`~mocap_archive.ids.RotMode`)
NONE, FIXED, LOCAL, DIRECTION = (int(m) for m in RotMode)

PI = wp.constant(wp.float64(math.pi))
TWO_PI = wp.constant(wp.float64(2.0 * math.pi))
TURNS = wp.constant(wp.float64(1.0 / (2.0 * math.pi)))  # turns per radian
INF = wp.constant(wp.float64(math.inf))
NAN = wp.constant(wp.float64(math.nan))
#: grid indices past this magnitude do not fit int64 safely: such a value fails its trial
MAX_INDEX = 2.0**62
_W_MAX_INDEX = wp.constant(wp.float64(MAX_INDEX))


# ---- host-side packing ------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class JointTables:
    """Per-joint tables of one clip, shared by this kernel and ``kernels.reconstruct`` (numpy).

    Attributes:
        parents: int32 ``(J,)``, -1 for roots, topological; rot_mode: int32 ``(J,)``
        (``codec.layout.RotMode`` values); rot_col: int32 ``(J,)`` first rotation stream of
        LOCAL / DIRECTION joints (-1 else); trans_col: int32 ``(J, 3)`` stream of each coded
        translation axis (-1 where none); fixed_rot: ``(J, 4)`` local rotation of FIXED joints;
        base_trans: ``(J, 3)`` offsets with FIXED position channels in place; pole_frame:
        ``(J, 3, 3)`` rows x, y, z of DIRECTION joints' pole frames; rest_axis: ``(J, 3)``.
    """

    parents: np.ndarray
    rot_mode: np.ndarray
    rot_col: np.ndarray
    trans_col: np.ndarray
    fixed_rot: np.ndarray
    base_trans: np.ndarray
    pole_frame: np.ndarray
    rest_axis: np.ndarray


#: per-joint fields of :class:`JointTables`, with their trailing shapes and dtypes
_TABLE_FIELDS = {
    "parents": ((), np.int32), "rot_mode": ((), np.int32), "rot_col": ((), np.int32),
    "trans_col": ((3,), np.int32), "fixed_rot": ((4,), np.float64), "base_trans": ((3,), np.float64),
    "pole_frame": ((3, 3), np.float64), "rest_axis": ((3,), np.float64),
}


@dataclass(frozen=True, eq=False)
class QuantizeBatch:
    """A packed batch (see the module docstring for the layout): per-clip offsets and the
    per-joint :class:`JointTables` of all clips as numpy arrays; ``cont`` ``(total_values,)``,
    ``true_pos`` / ``true_rot`` ``(total_samples, 3 / 4)`` as numpy arrays (the numpy twin) or
    as Warp arrays already on the device that :meth:`to_device` targets."""

    frame_clip: np.ndarray
    frame_start: np.ndarray
    joint_start: np.ndarray
    sample_start: np.ndarray
    stream_start: np.ndarray
    value_start: np.ndarray
    parents: np.ndarray
    rot_mode: np.ndarray
    rot_col: np.ndarray
    trans_col: np.ndarray
    fixed_rot: np.ndarray
    base_trans: np.ndarray
    pole_frame: np.ndarray
    rest_axis: np.ndarray
    cont: Any
    true_pos: Any
    true_rot: Any

    @classmethod
    def from_tables(
        cls, tables: JointTables, joints: Sequence[int], frames: Sequence[int], streams: Sequence[int], cont: Any,
        true_pos: Any, true_rot: Any,
    ) -> "QuantizeBatch":
        """Pack a batch from the clips' :class:`JointTables`, concatenated clip after clip;
        ``joints``, ``frames`` and ``streams`` give each clip's J, F and S."""
        total = int(np.sum(joints))
        for name, (tail, _) in _TABLE_FIELDS.items():
            if np.shape(getattr(tables, name)) != (total,) + tail:
                raise ValueError(f"{name} has shape {np.shape(getattr(tables, name))}, expected {(total,) + tail}")
        joint_start = starts(joints, "joints")
        clip_of = np.repeat(np.arange(len(joints)), joints)
        coded = (tables.rot_mode == LOCAL) | (tables.rot_mode == DIRECTION)
        s = np.asarray(streams, np.int64)[clip_of]
        rot_bad = coded & ((tables.rot_col < 0) | (tables.rot_col + 2 >= s))
        trans_bad = (tables.trans_col >= s[:, None]).any(axis=1)
        if np.any(rot_bad | trans_bad):
            c = int(clip_of[np.flatnonzero(rot_bad | trans_bad)[0]])
            raise ValueError(f"clip {c}: stream columns out of range for {streams[c]} streams")
        local = np.arange(total) - joint_start[clip_of]
        if np.any(tables.parents >= local) or np.any(tables.parents < -1):
            raise ValueError("parents must be topological clip-local indices (-1 for roots)")
        out = cls(
            frame_clip=np.repeat(np.arange(len(frames), dtype=np.int32), frames),
            frame_start=starts(frames, "frames"),
            joint_start=joint_start,
            sample_start=starts([f * j for f, j in zip(frames, joints)], "samples"),
            stream_start=starts(streams, "streams"),
            value_start=starts([f * s for f, s in zip(frames, streams)], "stream values"),
            **{name: np.asarray(getattr(tables, name), dtype) for name, (_, dtype) in _TABLE_FIELDS.items()},
            cont=cont,
            true_pos=true_pos,
            true_rot=true_rot,
        )
        for name, rows in (("cont", out.num_values), ("true_pos", out.num_samples), ("true_rot", out.num_samples)):
            if len(getattr(out, name)) != rows:
                raise ValueError(f"{name} has {len(getattr(out, name))} rows, expected {rows}")
        return out

    @property
    def num_clips(self) -> int:
        return len(self.frame_start) - 1

    @property
    def num_frames(self) -> int:
        return int(self.frame_start[-1])

    @property
    def num_samples(self) -> int:
        return int(self.sample_start[-1])

    @property
    def num_streams(self) -> int:
        return int(self.stream_start[-1])

    @property
    def num_values(self) -> int:
        return int(self.value_start[-1])

    def split_values(self, flat: np.ndarray) -> list[np.ndarray]:
        """Per-clip ``(F_c, S_c)`` views of a flat ``(total_values,)`` array (``q``, ``cont``)."""
        frames, streams = np.diff(self.frame_start), np.diff(self.stream_start)
        return [
            flat[s:e].reshape(f, n)
            for s, e, f, n in zip(self.value_start[:-1], self.value_start[1:], frames, streams)
        ]

    def with_cont(self, cont: Any) -> "QuantizeBatch":
        return replace(self, cont=cont)

    def to_device(self, device: wp.DeviceLike) -> "DeviceQuantizeBatch":
        """Upload the tables (and any numpy per-frame array) to ``device``."""
        a = QuantizeArrays()
        for name in ("frame_clip", "frame_start", "joint_start", "sample_start", "stream_start",
                     "value_start", "parents", "rot_mode", "rot_col", "trans_col"):
            setattr(a, name, wp.array(getattr(self, name), dtype=wp.int32, device=device))
        for name, dtype in (("fixed_rot", wp.quatd), ("base_trans", wp.vec3d), ("pole_frame", wp.mat33d),
                            ("rest_axis", wp.vec3d), ("cont", wp.float64), ("true_pos", wp.vec3d),
                            ("true_rot", wp.quatd)):
            value = getattr(self, name)
            setattr(a, name, value if isinstance(value, wp.array) else wp.array(value, dtype=dtype, device=device))
        return DeviceQuantizeBatch(
            a, wp.get_device(device), self.num_clips, self.num_frames, self.num_samples,
            self.num_streams, self.num_values,
        )


def device_bytes(frames: int, joints: int, channels: int, streams: int, refinements: int = 0) -> int:
    """Device memory one clip takes through the encoder's stages: its channel values, true and
    decoded transforms (analysis and trial), its streams' values, integers (trial and best) and
    residuals, those of the other representation's candidate (``auto`` keeps both until it
    chooses what to code: 24 bytes a value), a device coder's reserved and compacted bytes (4 a
    value), and the per-frame errors; per stream its steps (a trial's step and reciprocal among
    them), per clip a trial's flag and limit. Each of ``refinements`` RDO-quantised candidates
    (``kernels.rdoq``) of each representation keeps its integers and residuals (32 bytes a
    value for two representations); refining takes 44 bytes a value and 184 a sample besides."""
    extra = frames * (streams * (44 + 32 * refinements) + joints * 184) if refinements else 0
    return frames * (joints * 168 + channels * 8 + streams * 60 + 40) + joints * 256 + streams * 40 + 16 + extra


@wp.struct
class QuantizeArrays:
    """The inputs of :func:`quantize_kernel` on one device (see the module docstring)."""

    frame_clip: wp.array(dtype=wp.int32)
    frame_start: wp.array(dtype=wp.int32)
    joint_start: wp.array(dtype=wp.int32)
    sample_start: wp.array(dtype=wp.int32)
    stream_start: wp.array(dtype=wp.int32)
    value_start: wp.array(dtype=wp.int32)
    parents: wp.array(dtype=wp.int32)
    rot_mode: wp.array(dtype=wp.int32)
    rot_col: wp.array(dtype=wp.int32)
    trans_col: wp.array2d(dtype=wp.int32)
    fixed_rot: wp.array(dtype=wp.quatd)
    base_trans: wp.array(dtype=wp.vec3d)
    pole_frame: wp.array(dtype=wp.mat33d)
    rest_axis: wp.array(dtype=wp.vec3d)
    cont: wp.array(dtype=wp.float64)
    true_pos: wp.array(dtype=wp.vec3d)
    true_rot: wp.array(dtype=wp.quatd)


@dataclass(frozen=True, eq=False)
class DeviceQuantizeBatch:
    arrays: QuantizeArrays
    device: wp.Device
    num_clips: int
    num_frames: int
    num_samples: int
    num_streams: int
    num_values: int


@dataclass(frozen=True, eq=False)
class QuantizeOutputs:
    """What :func:`quantize` writes, on the batch's device.

    Attributes:
        q: int64 ``(total_values,)`` integer streams (rows of inactive clips are left as they were).
        gpos, grot: ``vec3d`` / ``quatd`` ``(total_samples,)``: decoded world transforms.
        frame_err: float64 ``(total_frames,)``: largest bounded-point error of each frame.
        frame_pos_max, frame_pos_sum: float64 ``(total_frames,)``: largest and summed joint
            position error of each frame (the encoder's reported position statistics).
        clip_err: float64 ``(C,)``: largest ``frame_err`` of each active clip (0 when inactive).
    """

    q: wp.array
    gpos: wp.array
    grot: wp.array
    frame_err: wp.array
    frame_pos_max: wp.array
    frame_pos_sum: wp.array
    clip_err: wp.array

    @classmethod
    def empty(cls, batch: DeviceQuantizeBatch) -> "QuantizeOutputs":
        d = batch.device
        return cls(
            q=wp.zeros(batch.num_values, dtype=wp.int64, device=d),
            gpos=wp.empty(batch.num_samples, dtype=wp.vec3d, device=d),
            grot=wp.empty(batch.num_samples, dtype=wp.quatd, device=d),
            frame_err=wp.zeros(batch.num_frames, dtype=wp.float64, device=d),
            frame_pos_max=wp.zeros(batch.num_frames, dtype=wp.float64, device=d),
            frame_pos_sum=wp.zeros(batch.num_frames, dtype=wp.float64, device=d),
            clip_err=wp.zeros(batch.num_clips, dtype=wp.float64, device=d),
        )


# ---- the kernel ---------------------------------------------------------------------------


@wp.func
def snap(cont: wp.array(dtype=wp.float64), inv_step: wp.array(dtype=wp.float64), step: wp.array(dtype=wp.float64),
         q: wp.array(dtype=wp.int64), value: int, stream: int) -> wp.float64:
    """Quantize stream value ``value`` onto its stream's grid, write its integer, return the grid
    value; a value whose index would not fit int64 gets 0 and returns NaN (its trial fails)."""
    x = cont[value] * inv_step[stream]
    if not (wp.abs(x) < _W_MAX_INDEX):
        q[value] = wp.int64(0)
        return NAN
    qv = wp.int64(wp.rint(x))
    q[value] = qv
    return wp.float64(qv) * step[stream]


@wp.func
def hemisphere_sign(target: wp.quatd, rotvec: wp.vec3d) -> wp.float64:
    """A value whose sign is that of ``dot(target, rotvec_to_quat(rotvec))`` whenever ``target`` is
    near either sign of that rotation: the dot with ``(pi r, pi^2 - |r|^2)``, a vector within
    34 degrees of ``rotvec_to_quat(r)`` for every angle ``|r|`` in [0, 2 pi) (no sin, cos or sqrt)."""
    return PI * (target[0] * rotvec[0] + target[1] * rotvec[1] + target[2] * rotvec[2]) + target[3] * (
        PI * PI - wp.dot(rotvec, rotvec))


@wp.func
def not_nan(e: wp.float64) -> wp.float64:
    """``e``, or +inf where it is NaN: ``wp.max`` (C ``fmax``) would drop a NaN, and a trial
    with one must fail, as in :func:`quantize_numpy`."""
    if wp.isnan(e):
        return INF
    return e


@wp.func
def shell_error(dp: wp.vec3d, world: wp.quatd, true_rot: wp.quatd, distance: wp.float64) -> wp.float64:
    """Largest distance of the three shell vertices ``pos + d R e_k`` from their true places,
    ``dp = pos - true_pos``: ``dp`` plus the columns of ``d (R(world) - R(true_rot))``."""
    dm = (rotation_matrix(world) - rotation_matrix(true_rot)) * distance
    e = wp.float64(0.0)
    for k in range(3):
        dv = dp + wp.vec3d(dm[0, k], dm[1, k], dm[2, k])
        e = wp.max(e, not_nan(wp.dot(dv, dv)))
    return wp.sqrt(e)


@wp.func
def rotation_matrix(q: wp.quatd) -> wp.mat33d:
    """The rotation matrix of unit ``q`` (xyzw)."""
    one = wp.float64(1.0)
    two = wp.float64(2.0)
    x = q[0]
    y = q[1]
    z = q[2]
    w = q[3]
    return wp.mat33d(
        one - two * (y * y + z * z), two * (x * y - w * z), two * (x * z + w * y),
        two * (x * y + w * z), one - two * (x * x + z * z), two * (y * z - w * x),
        two * (x * z - w * y), two * (y * z + w * x), one - two * (x * x + y * y),
    )


@wp.kernel
def quantize_kernel(
    b: QuantizeArrays,
    step: wp.array(dtype=wp.float64),
    inv_step: wp.array(dtype=wp.float64),
    active: wp.array(dtype=wp.int32),
    limit: wp.array(dtype=wp.float64),
    shell_distance: wp.float64,
    # outputs
    q: wp.array(dtype=wp.int64),
    gpos: wp.array(dtype=wp.vec3d),
    grot: wp.array(dtype=wp.quatd),
    frame_err: wp.array(dtype=wp.float64),
    frame_pos_max: wp.array(dtype=wp.float64),
    frame_pos_sum: wp.array(dtype=wp.float64),
    clip_err: wp.array(dtype=wp.float64),
):
    """One thread per global frame; see the module docstring. A frame whose clip has already
    exceeded its ``limit`` is skipped, and a frame stops at its first joint beyond it."""
    t = wp.tid()
    c = b.frame_clip[t]
    if active[c] == 0:
        return
    bound = limit[c]
    if clip_err[c] > bound:
        return
    f = t - b.frame_start[c]
    joint_base = b.joint_start[c]
    joint_count = b.joint_start[c + 1] - joint_base
    sample_base = b.sample_start[c] + f * joint_count
    stream_base = b.stream_start[c]
    stream_count = b.stream_start[c + 1] - stream_base
    value_base = b.value_start[c] + f * stream_count

    zero = wp.float64(0.0)
    err = zero
    pos_max = zero
    pos_sum = zero
    for j in range(joint_count):
        jj = joint_base + j
        i = sample_base + j
        p = b.parents[jj]
        parent_rot = wp.quatd(zero, zero, zero, wp.float64(1.0))
        parent_pos = wp.vec3d(zero, zero, zero)
        if p >= 0:
            parent_rot = grot[sample_base + p]
            parent_pos = gpos[sample_base + p]
        mode = b.rot_mode[jj]
        col = b.rot_col[jj]
        lrot = wp.quatd(zero, zero, zero, wp.float64(1.0))
        if mode == FIXED:
            lrot = b.fixed_rot[jj]
        elif mode == LOCAL:
            # closed loop: code the rotation relative to the decoded parent world rotation,
            # in the hemisphere of the true local rotation (whose rotation vector is in cont)
            v0 = value_base + col
            target = wp.quat_inverse(parent_rot) * b.true_rot[i]
            if hemisphere_sign(target, wp.vec3d(b.cont[v0], b.cont[v0 + 1], b.cont[v0 + 2])) < zero:
                target = -target
            rv = continuous_rotvec(target)
            r = wp.vec3d(zero, zero, zero)
            for k in range(3):
                qk = wp.int64(wp.rint(rv[k] * inv_step[stream_base + col + k]))
                q[v0 + k] = qk
                r[k] = wp.float64(qk) * step[stream_base + col + k]
            lrot = rotvec_to_quat(r)
        world = lrot
        if p >= 0:
            world = parent_rot * lrot
        if mode == DIRECTION:
            u = spherical_to_unit(
                snap(b.cont, inv_step, step, q, value_base + col, stream_base + col),
                snap(b.cont, inv_step, step, q, value_base + col + 1, stream_base + col + 1),
                b.pole_frame[jj],
            )
            rest = b.rest_axis[jj]
            reference = direction_reference(parent_rot, rest, u)
            tw = wrapped_twist(reference, u, b.true_rot[i])
            tw = tw + TWO_PI * wp.rint((b.cont[value_base + col + 2] - tw) * TURNS)
            qt = wp.int64(wp.rint(tw * inv_step[stream_base + col + 2]))
            q[value_base + col + 2] = qt
            world = direction_rotation(reference, u, wp.float64(qt) * step[stream_base + col + 2])
        lpos = b.base_trans[jj]
        for a in range(3):
            tc = b.trans_col[jj, a]
            if tc >= 0:
                lpos[a] = snap(b.cont, inv_step, step, q, value_base + tc, stream_base + tc)
        pos = lpos
        if p >= 0:
            pos = parent_pos + wp.quat_rotate(parent_rot, lpos)
        grot[i] = world
        gpos[i] = pos

        dp = pos - b.true_pos[i]
        d = not_nan(wp.length(dp))
        pos_max = wp.max(pos_max, d)
        pos_sum += d
        if shell_distance > zero:
            err = wp.max(err, shell_error(dp, world, b.true_rot[i], shell_distance))
        else:
            err = wp.max(err, d)
        if err > bound:
            break
    frame_err[t] = err
    frame_pos_max[t] = pos_max
    frame_pos_sum[t] = pos_sum
    wp.atomic_max(clip_err, c, err)


def quantize(
    batch: DeviceQuantizeBatch,
    step: np.ndarray,
    active: np.ndarray | None = None,
    shell_distance: float = 0.0,
    out: QuantizeOutputs | None = None,
    limit: np.ndarray | None = None,
) -> QuantizeOutputs:
    """One verification trial of every active clip of ``batch``, on the batch's device.

    Args:
        step: float64 ``(total_streams,)`` (host): each stream's grid step (its group's step);
            values are snapped with ``rint(value * (1 / step))``, as :func:`quantize_numpy` does.
        active: bool ``(C,)`` (host); inactive clips are skipped (their outputs keep their old
            values). None: all clips.
        shell_distance: > 0 bounds the shell vertices at that distance, else joint positions.
        out: buffers to reuse (``clip_err`` is reset here); None allocates them.
        limit: float64 ``(C,)`` (host) or None: a clip's frames stop once its error is known to
            exceed its limit (a failing trial is cut short). Its ``clip_err`` then still exceeds
            the limit, but is only a lower bound, and its other outputs are incomplete; clips
            within their limit get exactly the outputs of a run without one.
    """
    dev = batch.device
    step = np.asarray(step, dtype=np.float64)
    active = np.ones(batch.num_clips, bool) if active is None else np.asarray(active, bool)
    limit = np.full(batch.num_clips, np.inf) if limit is None else np.asarray(limit, np.float64)
    for name, arr, n in (("step", step, batch.num_streams), ("active", active, batch.num_clips),
                         ("limit", limit, batch.num_clips)):
        if arr.shape != (n,):
            raise ValueError(f"{name}: expected shape ({n},), got {arr.shape}")
    if out is None:
        out = QuantizeOutputs.empty(batch)
    else:
        out.clip_err.zero_()
    wp.launch(
        quantize_kernel,
        dim=batch.num_frames,
        inputs=[
            batch.arrays,
            wp.array(step, dtype=wp.float64, device=dev),
            wp.array(1.0 / step, dtype=wp.float64, device=dev),
            wp.array(active.astype(np.int32), dtype=wp.int32, device=dev),
            wp.array(limit, dtype=wp.float64, device=dev),
            wp.float64(shell_distance),
        ],
        outputs=[out.q, out.gpos, out.grot, out.frame_err, out.frame_pos_max, out.frame_pos_sum, out.clip_err],
        device=dev,
    )
    return out


def quantize_numpy(
    batch: QuantizeBatch, step: np.ndarray, active: np.ndarray | None = None, shell_distance: float = 0.0,
    out: QuantizeOutputs | None = None,
) -> QuantizeOutputs:
    """The numpy twin of :func:`quantize` on a :class:`QuantizeBatch` of numpy arrays: the
    kernel's walk, one depth level of a clip's joints at a time. Outputs are numpy arrays in
    a :class:`QuantizeOutputs` (``gpos``/``grot`` ``(S, 3)``/``(S, 4)``); inactive clips keep
    the rows ``out`` had."""
    active = np.ones(batch.num_clips, bool) if active is None else np.asarray(active, bool)
    if out is None:
        out = QuantizeOutputs(
            q=np.zeros(batch.num_values, np.int64), gpos=np.zeros((batch.num_samples, 3)),
            grot=np.zeros((batch.num_samples, 4)), frame_err=np.zeros(batch.num_frames),
            frame_pos_max=np.zeros(batch.num_frames), frame_pos_sum=np.zeros(batch.num_frames),
            clip_err=np.zeros(batch.num_clips),
        )
    else:
        out.clip_err[:] = 0.0
    q_blocks = batch.split_values(out.q)
    for c in np.flatnonzero(active):
        j0, j1 = batch.joint_start[c], batch.joint_start[c + 1]
        s0, s1 = batch.sample_start[c], batch.sample_start[c + 1]
        f0, f1 = batch.frame_start[c], batch.frame_start[c + 1]
        errs = _quantize_clip_numpy(
            batch, c, step[batch.stream_start[c] : batch.stream_start[c + 1]], shell_distance, q_blocks[c],
            out.gpos[s0:s1].reshape(f1 - f0, j1 - j0, 3), out.grot[s0:s1].reshape(f1 - f0, j1 - j0, 4),
        )
        out.frame_err[f0:f1], out.frame_pos_max[f0:f1], out.frame_pos_sum[f0:f1] = errs
        out.clip_err[c] = errs[0].max(initial=0.0)
    return out


@wp.kernel
def keep_kernel(
    b: QuantizeArrays,
    ok: wp.array(dtype=wp.int32),
    q: wp.array(dtype=wp.int64),
    frame_pos_max: wp.array(dtype=wp.float64),
    frame_pos_sum: wp.array(dtype=wp.float64),
    # outputs
    best_q: wp.array(dtype=wp.int64),
    best_pos_max: wp.array(dtype=wp.float64),
    best_pos_sum: wp.array(dtype=wp.float64),
):
    """One thread per frame: copy the frame's integers and position errors of ``ok`` clips."""
    t = wp.tid()
    c = b.frame_clip[t]
    if ok[c] == 0:
        return
    streams = b.stream_start[c + 1] - b.stream_start[c]
    vb = b.value_start[c] + (t - b.frame_start[c]) * streams
    for s in range(streams):
        best_q[vb + s] = q[vb + s]
    best_pos_max[t] = frame_pos_max[t]
    best_pos_sum[t] = frame_pos_sum[t]


def keep(batch: QuantizeBatch | DeviceQuantizeBatch, out: QuantizeOutputs, ok: np.ndarray, best: QuantizeOutputs) -> None:
    """Copy ``q``, ``frame_pos_max`` and ``frame_pos_sum`` of the clips flagged in ``ok``
    from ``out`` to ``best`` (numpy arrays for a :class:`QuantizeBatch`, else on its device)."""
    if isinstance(batch, QuantizeBatch):
        for c in np.flatnonzero(ok):
            v0, v1 = batch.value_start[c], batch.value_start[c + 1]
            f0, f1 = batch.frame_start[c], batch.frame_start[c + 1]
            best.q[v0:v1] = out.q[v0:v1]
            best.frame_pos_max[f0:f1] = out.frame_pos_max[f0:f1]
            best.frame_pos_sum[f0:f1] = out.frame_pos_sum[f0:f1]
        return
    wp.launch(
        keep_kernel,
        dim=batch.num_frames,
        inputs=[batch.arrays, wp.array(np.asarray(ok, np.int32), dtype=wp.int32, device=batch.device), out.q,
                out.frame_pos_max, out.frame_pos_sum],
        outputs=[best.q, best.frame_pos_max, best.frame_pos_sum],
        device=batch.device,
    )


def _quantize_clip_numpy(batch: QuantizeBatch, c: int, step: np.ndarray, shell_distance: float,
                         q: np.ndarray, gpos: np.ndarray, grot: np.ndarray) -> tuple[np.ndarray, ...]:
    """One clip of :func:`quantize_numpy`: fills ``q (F, S)``, ``gpos``, ``grot`` in place and
    returns the per-frame (bounded error, max and summed position error)."""
    j0, j1 = batch.joint_start[c], batch.joint_start[c + 1]
    frames, joints = gpos.shape[0], j1 - j0
    s0, s1 = batch.sample_start[c], batch.sample_start[c + 1]
    cont = batch.split_values(batch.cont)[c]
    true_pos = batch.true_pos[s0:s1].reshape(frames, joints, 3)
    true_rot = batch.true_rot[s0:s1].reshape(frames, joints, 4)
    t = clip_tables(batch, c)
    inv = 1.0 / step
    x = cont * inv[None, :]
    too_large = ~(np.abs(x) < MAX_INDEX)  # as snap: index 0, the frame fails
    q[:] = np.where(too_large, 0.0, np.rint(np.where(too_large, 0.0, x)))
    for at in depth_levels(t.parents):
        root, parent_rot, parent_pos, lrot = level_start(t, at, gpos, grot)
        mode, col = t.rot_mode[at], t.rot_col[at]
        local = np.flatnonzero(mode == LOCAL)
        if len(local):
            cols = col[local, None] + np.arange(3)
            target = quat_mul_numpy(quat_conj(parent_rot[:, local]), true_rot[:, at[local]])
            target = np.where((hemisphere_sign_numpy(target, cont[:, cols]) < 0)[..., None], -target, target)
            q[:, cols] = np.rint(continuous_rotvec_numpy(target) * inv[cols])
            lrot[:, local] = rotvec_to_quat_numpy(q[:, cols] * step[cols])
        world = np.where(root[None, :, None], lrot, quat_mul_numpy(parent_rot, lrot))
        direction = np.flatnonzero(mode == DIRECTION)
        if len(direction):
            d = col[direction]
            frame = t.pole_frame[at[direction]]
            u = spherical_to_unit_numpy(q[:, d] * step[d], q[:, d + 1] * step[d + 1], frame[:, 0], frame[:, 1], frame[:, 2])
            rest = t.rest_axis[at[direction]]
            prot = parent_rot[:, direction]
            tw = wrapped_twist_numpy(prot, rest, u, true_rot[:, at[direction]])
            tw = tw + 2.0 * math.pi * np.rint((cont[:, d + 2] - tw) * (1.0 / (2.0 * math.pi)))
            q[:, d + 2] = np.rint(tw * inv[d + 2])
            world[:, direction] = direction_rotation_numpy(prot, rest, u, q[:, d + 2] * step[d + 2])
        grot[:, at], gpos[:, at] = world, level_positions(t, at, q * step[None, :], root, parent_pos, parent_rot)
    err, d = point_errors(gpos, grot, true_pos, true_rot, shell_distance)
    err = err.max(axis=1, initial=0.0)
    bad = too_large.any(axis=1)
    err[bad] = np.inf
    d[bad] = np.inf
    return err, d.max(axis=1, initial=0.0), d.sum(axis=1)


# ---- pieces of the numpy twins' walk (this one and ``kernels.rdoq``'s) ----------------------


def clip_tables(batch: QuantizeBatch, c: int) -> JointTables:
    """Clip ``c``'s rows of the batch's joint tables."""
    j0, j1 = batch.joint_start[c], batch.joint_start[c + 1]
    return JointTables(**{name: getattr(batch, name)[j0:j1] for name in _TABLE_FIELDS})


def depth_levels(parents: np.ndarray) -> list[np.ndarray]:
    """The joints of each depth (roots first) of a topological ``parents``: a level's parents
    are all in the levels before it, so a twin walks a clip one level at a time."""
    depth = np.zeros(len(parents), np.int64)
    for j, p in enumerate(parents):
        depth[j] = depth[p] + 1 if p >= 0 else 0
    return [np.flatnonzero(depth == k) for k in range(int(depth.max(initial=-1)) + 1)]


def level_start(t: JointTables, at: np.ndarray, gpos: np.ndarray, grot: np.ndarray) -> tuple[np.ndarray, ...]:
    """For the joints ``at`` of one level over frames ``(n, J, ...)``: which are roots, their
    parents' world rotations and positions (identity and 0 for roots), and their local
    rotations where fixed (FIXED joints' table rotation, identity elsewhere) to be filled in."""
    p = t.parents[at]
    root = p < 0
    n = gpos.shape[0]
    parent_rot = np.where(root[None, :, None], quat_identity((n, len(at))), grot[:, np.maximum(p, 0)])
    parent_pos = np.where(root[None, :, None], 0.0, gpos[:, np.maximum(p, 0)])
    lrot = np.broadcast_to(np.where((t.rot_mode[at] == FIXED)[:, None], t.fixed_rot[at], quat_identity((len(at),))),
                           (n, len(at), 4)).copy()
    return root, parent_rot, parent_pos, lrot


def level_positions(t: JointTables, at: np.ndarray, values: np.ndarray, root: np.ndarray, parent_pos: np.ndarray,
                    parent_rot: np.ndarray) -> np.ndarray:
    """World positions of the joints ``at`` of one level: their base translations with the
    coded axes taken from stream ``values (n, S)``, placed by their parents."""
    lpos = np.broadcast_to(t.base_trans[at], (len(values), len(at), 3)).copy()
    jj, axes = np.nonzero(t.trans_col[at] >= 0)
    lpos[:, jj, axes] = values[:, t.trans_col[at][jj, axes]]
    return np.where(root[None, :, None], lpos, parent_pos + quat_rotate_numpy(parent_rot, lpos))


def point_errors(gpos: np.ndarray, grot: np.ndarray, true_pos: np.ndarray, true_rot: np.ndarray,
                 shell_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Per frame and joint ``(n, J)``: the bounded error (the shell vertices' largest distance
    when ``shell_distance > 0``, else the position's) and the position error; NaN counts as
    infinite."""
    d = _not_nan(np.linalg.norm(gpos - true_pos, axis=-1))
    if shell_distance <= 0:
        return d, d
    axes = np.eye(3) * shell_distance
    dv = (gpos[..., None, :] + quat_rotate_numpy(grot[..., None, :], axes)) - (
        true_pos[..., None, :] + quat_rotate_numpy(true_rot[..., None, :], axes))
    return _not_nan(np.linalg.norm(dv, axis=-1)).max(axis=-1), d


def _not_nan(e: np.ndarray) -> np.ndarray:
    """:func:`not_nan`: NaN errors count as infinite."""
    return np.where(np.isnan(e), np.inf, e)


def hemisphere_sign_numpy(target: np.ndarray, r: np.ndarray) -> np.ndarray:
    """:func:`hemisphere_sign` of quaternions ``(..., 4)`` and rotation vectors ``(..., 3)``."""
    t = target
    dot = t[..., 0] * r[..., 0] + t[..., 1] * r[..., 1] + t[..., 2] * r[..., 2]
    norm_sq = r[..., 0] * r[..., 0] + r[..., 1] * r[..., 1] + r[..., 2] * r[..., 2]
    return math.pi * dot + t[..., 3] * (math.pi * math.pi - norm_sq)
