"""Quantize, reconstruct and verify: the encoder's inner trial as one batched Warp kernel.

One thread per global frame of a batch of clips (different skeletons, lengths and layouts).
Given per-stream steps it quantizes the frame's continuous stream values onto their absolute
grids (``q = rint(x / step)``), rebuilds the local transforms the way
``codec.reconstruct.reconstruct`` does (LOCAL rotations and DIRECTION twists quantized against
the *decoded* parent, as the encoder's ``fill`` hook does), runs FK in the same thread and writes the frame's largest
error of the bounded points (joint positions, or shell vertices when ``shell_distance > 0``),
plus a per-clip ``atomic_max``. Everything is float64 so that a CUDA and a CPU run agree with
each other and with the numpy reference (``Encoder._quantize`` + ``fk_numpy`` + error).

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
from dataclasses import dataclass

import numpy as np
import warp as wp

__all__ = [
    "NONE",
    "FIXED",
    "LOCAL",
    "DIRECTION",
    "JointTables",
    "QuantizeClip",
    "QuantizeBatch",
    "QuantizeArrays",
    "DeviceQuantizeBatch",
    "QuantizeOutputs",
    "quantize_kernel",
    "quantize",
]

#: rotation modes, equal to ``codec.layout.RotMode`` (format constants)
NONE, FIXED, LOCAL, DIRECTION = 0, 1, 2, 3

_INT32_MAX = np.iinfo(np.int32).max
TWO_PI = wp.constant(wp.float64(2.0 * math.pi))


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


@dataclass(frozen=True, eq=False)
class QuantizeClip(JointTables):
    """One clip's inputs to :func:`quantize` (numpy, float64; J joints, S streams, F frames):
    its :class:`JointTables` plus

    Attributes:
        cont: ``(F, S)`` continuous stream values; TWIST columns hold the unwrapped true twist.
        true_pos: ``(F, J, 3)``, true_rot ``(F, J, 4)``: the clip's true world transforms.
    """

    cont: np.ndarray
    true_pos: np.ndarray
    true_rot: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.cont.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.parents)

    @property
    def num_streams(self) -> int:
        return int(self.cont.shape[1])

    def device_bytes(self) -> int:
        """Device memory this clip takes in a batch (inputs, outputs and the residual buffer)."""
        f, j, s = self.num_frames, self.num_joints, self.num_streams
        return f * (j * (24 + 32) * 2 + s * 8 * 3 + 8 * 4 + 4) + j * 200 + s * 24


def _starts(counts: Sequence[int], what: str) -> np.ndarray:
    starts = np.concatenate([[0], np.cumsum(np.asarray(counts, dtype=np.int64))])
    if starts[-1] > _INT32_MAX:
        raise ValueError(f"batch too large: {starts[-1]} {what} exceed int32 indexing; split it")
    return starts.astype(np.int32)


def _cat(parts: list[np.ndarray], tail: tuple[int, ...], dtype) -> np.ndarray:
    if not parts:
        return np.zeros((0,) + tail, dtype=dtype)
    return np.concatenate([np.reshape(p, (-1,) + tail) for p in parts]).astype(dtype, copy=False)


@dataclass(frozen=True, eq=False)
class QuantizeBatch:
    """Host-side packed batch of :class:`QuantizeClip`; see the module docstring for the layout."""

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
    cont: np.ndarray
    true_pos: np.ndarray
    true_rot: np.ndarray

    @classmethod
    def from_clips(cls, clips: Sequence[QuantizeClip]) -> "QuantizeBatch":
        for c, k in enumerate(clips):
            j, s, f = k.num_joints, k.num_streams, k.num_frames
            shapes = {
                "rot_mode": (k.rot_mode, (j,)), "rot_col": (k.rot_col, (j,)), "trans_col": (k.trans_col, (j, 3)),
                "fixed_rot": (k.fixed_rot, (j, 4)), "base_trans": (k.base_trans, (j, 3)),
                "pole_frame": (k.pole_frame, (j, 3, 3)), "rest_axis": (k.rest_axis, (j, 3)),
                "true_pos": (k.true_pos, (f, j, 3)), "true_rot": (k.true_rot, (f, j, 4)),
            }
            for name, (arr, shape) in shapes.items():
                if np.shape(arr) != shape:
                    raise ValueError(f"clip {c}: {name} has shape {np.shape(arr)}, expected {shape}")
            if np.any(k.parents >= np.arange(j)) or np.any(k.parents < -1):
                raise ValueError(f"clip {c}: parents must be topological local indices (-1 for roots)")
            coded = (k.rot_mode == LOCAL) | (k.rot_mode == DIRECTION)
            rot_cols = np.asarray(k.rot_col)[coded]
            if np.any(rot_cols < 0) or np.any(rot_cols + 2 >= s) or np.any(np.asarray(k.trans_col) >= s):
                raise ValueError(f"clip {c}: stream columns out of range for {s} streams")
        frames = [k.num_frames for k in clips]
        joints = [k.num_joints for k in clips]
        streams = [k.num_streams for k in clips]
        return cls(
            frame_clip=np.repeat(np.arange(len(clips), dtype=np.int32), frames),
            frame_start=_starts(frames, "frames"),
            joint_start=_starts(joints, "joints"),
            sample_start=_starts([f * j for f, j in zip(frames, joints)], "samples"),
            stream_start=_starts(streams, "streams"),
            value_start=_starts([f * s for f, s in zip(frames, streams)], "stream values"),
            parents=_cat([k.parents for k in clips], (), np.int32),
            rot_mode=_cat([k.rot_mode for k in clips], (), np.int32),
            rot_col=_cat([k.rot_col for k in clips], (), np.int32),
            trans_col=_cat([k.trans_col for k in clips], (3,), np.int32),
            fixed_rot=_cat([k.fixed_rot for k in clips], (4,), np.float64),
            base_trans=_cat([k.base_trans for k in clips], (3,), np.float64),
            pole_frame=_cat([k.pole_frame for k in clips], (3, 3), np.float64),
            rest_axis=_cat([k.rest_axis for k in clips], (3,), np.float64),
            cont=_cat([k.cont for k in clips], (), np.float64),
            true_pos=_cat([k.true_pos for k in clips], (3,), np.float64),
            true_rot=_cat([k.true_rot for k in clips], (4,), np.float64),
        )

    @property
    def num_clips(self) -> int:
        return len(self.frame_start) - 1

    @property
    def num_frames(self) -> int:
        return int(self.frame_start[-1])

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

    def to_device(self, device: wp.DeviceLike) -> "DeviceQuantizeBatch":
        a = QuantizeArrays()
        for name in ("frame_clip", "frame_start", "joint_start", "sample_start", "stream_start",
                     "value_start", "parents", "rot_mode", "rot_col"):
            setattr(a, name, wp.array(getattr(self, name), dtype=wp.int32, device=device))
        a.trans_col = wp.array(self.trans_col, dtype=wp.int32, device=device)
        a.fixed_rot = wp.array(self.fixed_rot, dtype=wp.quatd, device=device)
        a.base_trans = wp.array(self.base_trans, dtype=wp.vec3d, device=device)
        a.pole_frame = wp.array(self.pole_frame, dtype=wp.mat33d, device=device)
        a.rest_axis = wp.array(self.rest_axis, dtype=wp.vec3d, device=device)
        a.cont = wp.array(self.cont, dtype=wp.float64, device=device)
        a.true_pos = wp.array(self.true_pos, dtype=wp.vec3d, device=device)
        a.true_rot = wp.array(self.true_rot, dtype=wp.quatd, device=device)
        return DeviceQuantizeBatch(
            a, wp.get_device(device), self.num_clips, self.num_frames, int(self.sample_start[-1]),
            self.num_streams, self.num_values,
        )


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


# ---- geometry: twins of codec.twoangle and rotations.rotvec_to_quat ----------------------


@wp.func
def least_aligned_axis(v: wp.vec3d) -> wp.vec3d:
    """Unit coordinate axis of the smallest ``|v_i|`` (first on ties, as ``np.argmin``)."""
    ax = wp.abs(v[0])
    ay = wp.abs(v[1])
    az = wp.abs(v[2])
    zero = wp.float64(0.0)
    one = wp.float64(1.0)
    if ax <= ay and ax <= az:
        return wp.vec3d(one, zero, zero)
    if ay <= az:
        return wp.vec3d(zero, one, zero)
    return wp.vec3d(zero, zero, one)


@wp.func
def swing_quat(a: wp.vec3d, b: wp.vec3d) -> wp.quatd:
    """Minimal rotation taking unit ``a`` onto unit ``b`` (``twoangle.swing_quat``)."""
    dot = wp.dot(a, b)
    if dot < wp.float64(-1.0 + 1e-12):
        perp = wp.normalize(wp.cross(a, least_aligned_axis(a)))
        return wp.normalize(wp.quatd(perp[0], perp[1], perp[2], wp.float64(0.0)))
    axis = wp.cross(a, b)
    return wp.normalize(wp.quatd(axis[0], axis[1], axis[2], wp.float64(1.0) + dot))


@wp.func
def direction_reference(parent_rot: wp.quatd, rest_axis: wp.vec3d, u: wp.vec3d) -> wp.quatd:
    """``Swing(P rest_axis -> u) * P``: the twist-zero world rotation of a DIRECTION joint."""
    return swing_quat(wp.quat_rotate(parent_rot, rest_axis), u) * parent_rot


@wp.func
def wrapped_twist(reference: wp.quatd, rest_axis: wp.vec3d, u: wp.vec3d, world_rot: wp.quatd) -> wp.float64:
    """``twoangle.twist_angle`` for one frame, before unwrapping: in ``(-pi, pi]``."""
    true_axis = wp.quat_rotate(world_rot, rest_axis)
    aligned = swing_quat(true_axis, u) * world_rot
    d = aligned * wp.quat_inverse(reference)
    return wp.float64(2.0) * wp.atan2(d[0] * u[0] + d[1] * u[1] + d[2] * u[2], d[3])


@wp.func
def direction_rotation(reference: wp.quatd, u: wp.vec3d, twist: wp.float64) -> wp.quatd:
    """``Rot(u, twist) * reference`` (``twoangle.direction_rotation``)."""
    half = wp.float64(0.5) * twist
    s = wp.sin(half)
    return wp.quatd(u[0] * s, u[1] * s, u[2] * s, wp.cos(half)) * reference


@wp.func
def spherical_to_unit(theta: wp.float64, phi: wp.float64, frame: wp.mat33d) -> wp.vec3d:
    """Unit vector of polar ``theta`` and azimuth ``phi`` in the pole frame (rows x, y, z)."""
    st = wp.sin(theta)
    return (st * wp.cos(phi)) * frame[0] + (st * wp.sin(phi)) * frame[1] + wp.cos(theta) * frame[2]


@wp.func
def rotvec_to_quat(r: wp.vec3d) -> wp.quatd:
    angle = wp.length(r)
    half = wp.float64(0.5) * angle
    k = wp.float64(0.0)
    if angle < wp.float64(1e-12):
        k = wp.float64(0.5) - angle * angle / wp.float64(48.0)
    else:
        k = wp.sin(half) / angle
    return wp.quatd(r[0] * k, r[1] * k, r[2] * k, wp.cos(half))


@wp.func
def continuous_rotvec(q: wp.quatd) -> wp.vec3d:
    """Rotation vector with angle 2 atan2(|v|, w) in [0, 2 pi): no flip at half a turn."""
    v = wp.vec3d(q[0], q[1], q[2])
    s = wp.length(v)
    scale = wp.float64(2.0)
    if s >= wp.float64(1e-12):
        scale = wp.float64(2.0) * wp.atan2(s, q[3]) / s
    return v * scale


@wp.func
def grid_value(q: wp.array(dtype=wp.int64), step: wp.array(dtype=wp.float64), value: int, stream: int) -> wp.float64:
    return wp.float64(q[value]) * step[stream]


# ---- the kernel ---------------------------------------------------------------------------


@wp.kernel
def quantize_kernel(
    b: QuantizeArrays,
    step: wp.array(dtype=wp.float64),
    active: wp.array(dtype=wp.int32),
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
    """One thread per global frame; see the module docstring."""
    t = wp.tid()
    c = b.frame_clip[t]
    if active[c] == 0:
        return
    f = t - b.frame_start[c]
    joint_base = b.joint_start[c]
    joint_count = b.joint_start[c + 1] - joint_base
    sample_base = b.sample_start[c] + f * joint_count
    stream_base = b.stream_start[c]
    stream_count = b.stream_start[c + 1] - stream_base
    value_base = b.value_start[c] + f * stream_count

    for s in range(stream_count):  # TWIST columns are overwritten in the walk below
        q[value_base + s] = wp.int64(wp.rint(b.cont[value_base + s] / step[stream_base + s]))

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
            true_local = rotvec_to_quat(wp.vec3d(b.cont[v0], b.cont[v0 + 1], b.cont[v0 + 2]))
            target = wp.quat_inverse(parent_rot) * b.true_rot[i]
            if wp.dot(target, true_local) < zero:
                target = -target
            rv = continuous_rotvec(target)
            r = wp.vec3d(zero, zero, zero)
            for k in range(3):
                qk = wp.int64(wp.rint(rv[k] / step[stream_base + col + k]))
                q[v0 + k] = qk
                r[k] = wp.float64(qk) * step[stream_base + col + k]
            lrot = rotvec_to_quat(r)
        world = lrot
        if p >= 0:
            world = parent_rot * lrot
        if mode == DIRECTION:
            u = spherical_to_unit(
                grid_value(q, step, value_base + col, stream_base + col),
                grid_value(q, step, value_base + col + 1, stream_base + col + 1),
                b.pole_frame[jj],
            )
            rest = b.rest_axis[jj]
            reference = direction_reference(parent_rot, rest, u)
            tw = wrapped_twist(reference, rest, u, b.true_rot[i])
            tw = tw + TWO_PI * wp.rint((b.cont[value_base + col + 2] - tw) / TWO_PI)
            tstep = step[stream_base + col + 2]
            qt = wp.int64(wp.rint(tw / tstep))
            q[value_base + col + 2] = qt
            world = direction_rotation(reference, u, wp.float64(qt) * tstep)
        lpos = b.base_trans[jj]
        for a in range(3):
            tc = b.trans_col[jj, a]
            if tc >= 0:
                lpos[a] = grid_value(q, step, value_base + tc, stream_base + tc)
        pos = lpos
        if p >= 0:
            pos = parent_pos + wp.quat_rotate(parent_rot, lpos)
        grot[i] = world
        gpos[i] = pos

        true_pos = b.true_pos[i]
        d = wp.length(pos - true_pos)
        pos_max = wp.max(pos_max, d)
        pos_sum += d
        if shell_distance > zero:
            true_rot = b.true_rot[i]
            for k in range(3):
                e = wp.vec3d(zero, zero, zero)
                e[k] = shell_distance
                dv = (pos + wp.quat_rotate(world, e)) - (true_pos + wp.quat_rotate(true_rot, e))
                err = wp.max(err, wp.length(dv))
        else:
            err = wp.max(err, d)
    frame_err[t] = err
    frame_pos_max[t] = pos_max
    frame_pos_sum[t] = pos_sum
    wp.atomic_max(clip_err, c, err)


def quantize(
    batch: DeviceQuantizeBatch,
    step: wp.array,
    active: wp.array | None = None,
    shell_distance: float = 0.0,
    out: QuantizeOutputs | None = None,
) -> QuantizeOutputs:
    """One verification trial of every active clip of ``batch``, on the batch's device.

    Args:
        step: float64 ``(total_streams,)``: each stream's grid step (its group's step).
        active: int32 ``(C,)``; clips with 0 are skipped (their outputs keep their old values).
            None: all clips.
        shell_distance: > 0 bounds the shell vertices at that distance, else joint positions.
        out: buffers to reuse (``clip_err`` is reset here); None allocates them.
    """
    dev = batch.device
    if active is None:
        active = wp.ones(batch.num_clips, dtype=wp.int32, device=dev)
    for name, arr, shape, dtype in (
        ("step", step, (batch.num_streams,), wp.float64),
        ("active", active, (batch.num_clips,), wp.int32),
    ):
        if arr.shape != shape or arr.dtype != dtype or arr.device != dev:
            raise ValueError(
                f"{name}: expected shape {shape}, dtype {dtype.__name__}, device {dev}; "
                f"got shape {arr.shape}, dtype {arr.dtype.__name__}, device {arr.device}"
            )
    if out is None:
        out = QuantizeOutputs.empty(batch)
    else:
        out.clip_err.zero_()
    wp.launch(
        quantize_kernel,
        dim=batch.num_frames,
        inputs=[batch.arrays, step, active, wp.float64(shell_distance)],
        outputs=[out.q, out.gpos, out.grot, out.frame_err, out.frame_pos_max, out.frame_pos_sum, out.clip_err],
        device=dev,
    )
    return out
