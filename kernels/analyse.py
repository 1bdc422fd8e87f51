"""The encoder's analysis of a batch of clips, from BVH channel values to the values it codes.

Flat layout (C clips; clip c has ``F_c`` frames, ``J_c`` joints, ``K_c`` channels), as
:mod:`mocap_archive.kernels.batch`: ``frame_start``, ``joint_start``, ``sample_start`` (rows
``sample_start[c] + f * J_c + j`` of per-(frame, joint) arrays) and ``frame_clip``, plus

- ``value_start`` int32 ``(C + 1,)`` and ``channel_count`` int32 ``(C,)``: clip c's channel
  values are ``motion[value_start[c] + f * K_c + k]`` (the BVH MOTION rows, frame-major);
- ``joint_clip`` int32 ``(total_joints,)``: the clip of every joint row;
- per joint: ``parents`` (clip-local, -1 for roots), ``offsets``, ``rot_chan`` / ``rot_axis``
  ``(J, 3)`` (clip-local channel and axis 0..2 of the joint's k-th rotation channel in file
  order, -1 / 0 on pads), ``pos_chan`` ``(J, 3)`` (the channel that sets translation axis a, or
  -1) and ``rest_axis`` (unit rest direction of the joint's axis link, zero where it has none).

The stages, each a kernel with its numpy twin (same operation order, so on the CPU both give
the same bits, but for Warp's ``atan2``, which can differ from numpy's in the last bit):

1. :func:`local_transforms` (one thread per frame): Euler channels (degrees, intrinsic, in file
   order) to local quaternions (xyzw) and the offsets with position channels in place;
2. :func:`scan_joints` (a loop over each joint's frames: a GPU thread a joint, a CPU thread
   eight side by side): makes the quaternions hemisphere-continuous in time, finds constant
   rotation / position channels and each link's largest length;
3. :func:`mocap_archive.kernels.fk.fk` gives the true world transforms;
4. :func:`direction_moments` (one thread per joint): ``sum_f u u^T`` of each axis-link world
   direction ``u``, from which the host picks the two-angle poles (a 3 x 3 eigenproblem);
5. :func:`stream_values` (one thread per frame): the continuous value of every coded stream
   (rotation vectors, the two angles in the pole frame, the twist against the true parent,
   translations), then :func:`unwrap_streams` (one thread per periodic stream) unwraps phi and
   twist over time exactly as ``np.unwrap`` does.

Every reduction runs in a fixed order inside one thread, so results do not depend on scheduling.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
import warp as wp

from mocap_archive.kernels.batch import starts
from mocap_archive.kernels.geometry import (
    continuous_rotvec,
    continuous_rotvec_numpy,
    direction_reference,
    wrapped_twist,
    wrapped_twist_numpy,
)
from mocap_archive.ids import StreamKind
from mocap_archive.kernels.quantize import DIRECTION, LOCAL, DeviceQuantizeBatch, QuantizeArrays, QuantizeBatch
from mocap_archive.kernels.quat import axis_angle_quat, quat_mul, quat_rotate
from mocap_archive.rotations import axis_angle_quat as axis_angle_quat_numpy
from mocap_archive.rotations import quat_mul as quat_mul_numpy
from mocap_archive.rotations import quat_rotate as quat_rotate_numpy

__all__ = [
    "ChannelBatch",
    "ChannelArrays",
    "DeviceChannels",
    "JointScan",
    "local_transforms",
    "scan_joints",
    "direction_moments",
    "stream_values",
    "unwrap_streams",
]

DEG = wp.constant(wp.float64(math.pi / 180.0))
PI = wp.constant(wp.float64(math.pi))
TWO_PI = wp.constant(wp.float64(2.0 * math.pi))
_PERIODIC = (int(StreamKind.PHI), int(StreamKind.TWIST))


@dataclass(frozen=True, eq=False)
class ChannelBatch:
    """Host-side (numpy) batch of clips' channel values and skeleton tables (module docstring)."""

    frame_clip: np.ndarray
    frame_start: np.ndarray
    joint_start: np.ndarray
    sample_start: np.ndarray
    value_start: np.ndarray
    channel_count: np.ndarray
    joint_clip: np.ndarray
    parents: np.ndarray
    offsets: np.ndarray
    rot_chan: np.ndarray
    rot_axis: np.ndarray
    pos_chan: np.ndarray
    rest_axis: np.ndarray
    motion: np.ndarray

    #: per-joint table fields, in the order :meth:`from_parts` takes them
    TABLES = ("parents", "offsets", "rot_chan", "rot_axis", "pos_chan", "rest_axis")

    @classmethod
    def from_parts(
        cls, motions: Sequence[np.ndarray], tables: Sequence[dict[str, np.ndarray]], *, pinned: bool = False
    ) -> "ChannelBatch":
        """Pack per-clip ``motion (F, K)`` float64 arrays and per-skeleton ``tables`` (dicts
        with the :attr:`TABLES` fields, ``(J, ...)`` each). ``pinned``: gather the channel
        values in page-locked memory (reused across batches), which a GPU reads several times
        faster than pageable memory."""
        if len(motions) != len(tables):
            raise ValueError(f"{len(motions)} motions but {len(tables)} skeleton tables")
        frames = [int(m.shape[0]) for m in motions]
        joints = [len(t["parents"]) for t in tables]
        channels = [int(m.shape[1]) for m in motions]
        cat = {
            name: np.concatenate([t[name] for t in tables]) if tables else np.zeros((0,) + shape)
            for name, shape in (("parents", ()), ("offsets", (3,)), ("rot_chan", (3,)), ("rot_axis", (3,)),
                                ("pos_chan", (3,)), ("rest_axis", (3,)))
        }
        return cls(
            frame_clip=np.repeat(np.arange(len(frames), dtype=np.int32), frames),
            frame_start=starts(frames, "frames"),
            joint_start=starts(joints, "joints"),
            sample_start=starts([f * j for f, j in zip(frames, joints)], "samples"),
            value_start=starts([f * k for f, k in zip(frames, channels)], "channel values"),
            channel_count=np.asarray(channels, np.int32),
            joint_clip=np.repeat(np.arange(len(joints), dtype=np.int32), joints),
            parents=cat["parents"].astype(np.int32),
            offsets=cat["offsets"].astype(np.float64),
            rot_chan=cat["rot_chan"].astype(np.int32),
            rot_axis=cat["rot_axis"].astype(np.int32),
            pos_chan=cat["pos_chan"].astype(np.int32),
            rest_axis=cat["rest_axis"].astype(np.float64),
            motion=_gather_motion(motions, pinned),
        )

    @property
    def num_clips(self) -> int:
        return len(self.frame_start) - 1

    @property
    def num_frames(self) -> int:
        return int(self.frame_start[-1])

    @property
    def num_joints(self) -> int:
        return int(self.joint_start[-1])

    @property
    def num_samples(self) -> int:
        return int(self.sample_start[-1])

    def clip_motion(self, c: int) -> np.ndarray:
        """Clip c's channel values ``(F_c, K_c)`` (a view)."""
        f = int(self.frame_start[c + 1] - self.frame_start[c])
        return self.motion[self.value_start[c] : self.value_start[c + 1]].reshape(f, int(self.channel_count[c]))

    def to_device(self, device: wp.DeviceLike) -> "DeviceChannels":
        a = ChannelArrays()
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("offsets", "rest_axis"):
                setattr(a, f.name, wp.array(value, dtype=wp.vec3d, device=device))
            elif f.name == "motion":
                staged = _PINNED.owner(value)
                if staged is not None and wp.get_device(device).is_cuda:
                    dst = wp.empty(value.size, dtype=wp.float64, device=device)
                    wp.copy(dst, staged, count=value.size)
                    setattr(a, f.name, dst)
                else:
                    setattr(a, f.name, wp.array(value, dtype=wp.float64, device=device))
            else:
                setattr(a, f.name, wp.array(value, dtype=wp.int32, device=device))
        return DeviceChannels(a, wp.get_device(device), self.num_frames, self.num_joints, self.num_samples)


class _PinnedBuffer(threading.local):
    """A growing page-locked float64 buffer, one a thread: batches gather their channel values
    in it (page-locking is slow, so it is kept). Groups encoded at once on threads of their own
    (``Encoder.encode_batch(threads=...)``, as a GPU pack does) each need their own: one shared
    buffer let one group's values overwrite another's before they were uploaded, and the clips
    came out coded from the wrong motion. A thread's next batch overwrites its buffer only after
    its stages have read their results back, so its upload has finished by then."""

    def __init__(self) -> None:
        self.array: wp.array | None = None

    def view(self, n: int) -> np.ndarray:
        if self.array is None or self.array.shape[0] < n:
            self.array = wp.empty(max(n, 1), dtype=wp.float64, device="cpu", pinned=True)
        return self.array.numpy()[:n]

    def owner(self, values: np.ndarray) -> wp.array | None:
        """The pinned array ``values`` is a view of, else None."""
        if self.array is None or values.size == 0:
            return None
        base = self.array.numpy()
        return self.array if np.shares_memory(values, base) and values.ctypes.data == base.ctypes.data else None


_PINNED = _PinnedBuffer()


def _gather_motion(motions: Sequence[np.ndarray], pinned: bool) -> np.ndarray:
    parts = [np.ascontiguousarray(m, np.float64).reshape(-1) for m in motions]
    if not parts:
        return np.zeros(0)
    if not pinned:
        return np.concatenate(parts)
    out = _PINNED.view(sum(p.size for p in parts))
    np.concatenate(parts, out=out)
    return out


@wp.struct
class ChannelArrays:
    """:class:`ChannelBatch` as Warp arrays on one device."""

    frame_clip: wp.array(dtype=wp.int32)
    frame_start: wp.array(dtype=wp.int32)
    joint_start: wp.array(dtype=wp.int32)
    sample_start: wp.array(dtype=wp.int32)
    value_start: wp.array(dtype=wp.int32)
    channel_count: wp.array(dtype=wp.int32)
    joint_clip: wp.array(dtype=wp.int32)
    parents: wp.array(dtype=wp.int32)
    offsets: wp.array(dtype=wp.vec3d)
    rot_chan: wp.array2d(dtype=wp.int32)
    rot_axis: wp.array2d(dtype=wp.int32)
    pos_chan: wp.array2d(dtype=wp.int32)
    rest_axis: wp.array(dtype=wp.vec3d)
    motion: wp.array(dtype=wp.float64)


@dataclass(frozen=True, eq=False)
class DeviceChannels:
    """A :class:`ChannelBatch` uploaded to ``device``, with its sizes."""

    arrays: ChannelArrays
    device: wp.Device
    num_frames: int
    num_joints: int
    num_samples: int


# ---- 1. local transforms -------------------------------------------------------------------


@wp.kernel
def local_transforms_kernel(
    b: ChannelArrays,
    # outputs
    lrot: wp.array(dtype=wp.quatd),
    ltrans: wp.array(dtype=wp.vec3d),
):
    """One thread per global frame."""
    t = wp.tid()
    c = b.frame_clip[t]
    f = t - b.frame_start[c]
    jb = b.joint_start[c]
    joints = b.joint_start[c + 1] - jb
    vb = b.value_start[c] + f * b.channel_count[c]
    sb = b.sample_start[c] + f * joints
    zero = wp.float64(0.0)
    for j in range(joints):
        jj = jb + j
        q = wp.quatd(zero, zero, zero, wp.float64(1.0))
        for k in range(3):
            ch = b.rot_chan[jj, k]
            if ch >= 0:
                q = quat_mul(q, axis_angle_quat(b.rot_axis[jj, k], b.motion[vb + ch] * DEG))
        tr = b.offsets[jj]
        for a in range(3):
            ch = b.pos_chan[jj, a]
            if ch >= 0:
                tr[a] = b.motion[vb + ch]
        lrot[sb + j] = q
        ltrans[sb + j] = tr


def _local_transforms_numpy(b: ChannelBatch) -> tuple[np.ndarray, np.ndarray]:
    lrot = np.zeros((b.num_samples, 4))
    ltrans = np.zeros((b.num_samples, 3))
    for c in range(b.num_clips):
        j0, j1 = b.joint_start[c], b.joint_start[c + 1]
        motion = b.clip_motion(c)
        q = np.zeros((motion.shape[0], j1 - j0, 4))
        q[..., 3] = 1.0
        tr = np.broadcast_to(b.offsets[j0:j1], q.shape[:2] + (3,)).copy()
        for j in range(j1 - j0):
            for k in range(3):
                ch = b.rot_chan[j0 + j, k]
                if ch >= 0:
                    q[:, j] = quat_mul_numpy(q[:, j], axis_angle_quat_numpy(b.rot_axis[j0 + j, k], np.deg2rad(motion[:, ch])))
            for a in range(3):
                if b.pos_chan[j0 + j, a] >= 0:
                    tr[:, j, a] = motion[:, b.pos_chan[j0 + j, a]]
        s0, s1 = b.sample_start[c], b.sample_start[c + 1]
        lrot[s0:s1], ltrans[s0:s1] = q.reshape(-1, 4), tr.reshape(-1, 3)
    return lrot, ltrans


def local_transforms(b: ChannelBatch | DeviceChannels) -> tuple:
    """Local rotations (xyzw) and translations of every sample: ``(S, 4)`` / ``(S, 3)`` numpy
    arrays for a :class:`ChannelBatch`, ``quatd`` / ``vec3d`` Warp arrays on the device of
    :class:`DeviceChannels` (quaternions not yet hemisphere-continuous: see :func:`scan_joints`)."""
    if isinstance(b, ChannelBatch):
        return _local_transforms_numpy(b)
    lrot = wp.empty(b.num_samples, dtype=wp.quatd, device=b.device)
    ltrans = wp.empty(b.num_samples, dtype=wp.vec3d, device=b.device)
    wp.launch(local_transforms_kernel, dim=b.num_frames, inputs=[b.arrays], outputs=[lrot, ltrans], device=b.device)
    return lrot, ltrans


# ---- 2. per-joint scans --------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class JointScan:
    """What :func:`scan_joints` finds per joint (numpy, ``(total_joints,)`` each).

    Attributes:
        rot_constant, pos_constant: bool: every rotation (position) channel of the joint keeps
            its first frame's value (False for a joint without such channels).
        link_length: float64: the joint's largest local translation length over the clip.
        off_axis_length: float64: the largest part of that translation off the direction of
            the joint's OFFSET (all of it where the OFFSET is zero): how far a twist of the
            parent about that direction moves the joint.
    """

    rot_constant: np.ndarray
    pos_constant: np.ndarray
    link_length: np.ndarray
    off_axis_length: np.ndarray


#: joints a CPU thread of :func:`scan_joints` walks side by side (a frame's samples of them lie
#: together; one joint a thread read a cache line a value, a frame of 57 joints apart)
SCAN_CPU_WIDTH = 8
_vec8d = wp.types.vector(length=SCAN_CPU_WIDTH, dtype=wp.float64)
_vec8i = wp.types.vector(length=SCAN_CPU_WIDTH, dtype=wp.int32)


@wp.kernel
def scan_joints_kernel(
    b: ChannelArrays,
    lrot: wp.array(dtype=wp.quatd),
    ltrans: wp.array(dtype=wp.vec3d),
    num_joints: int,
    width: int,
    # outputs
    rot_constant: wp.array(dtype=wp.int32),
    pos_constant: wp.array(dtype=wp.int32),
    link_length: wp.array(dtype=wp.float64),
    off_axis_length: wp.array(dtype=wp.float64),
):
    """A thread takes ``width`` (at most :data:`SCAN_CPU_WIDTH`) consecutive joints, frame after
    frame, each as if alone; ``lrot`` is made hemisphere-continuous in place."""
    j0 = wp.tid() * width
    j_end = wp.min(j0 + width, num_joints)
    while j0 < j_end:
        c = b.joint_clip[j0]
        first = b.joint_start[c]
        joints = b.joint_start[c + 1] - first
        w = wp.min(j_end, first + joints) - j0  # this clip's joints of the range
        frames = b.frame_start[c + 1] - b.frame_start[c]
        channels = b.channel_count[c]
        sb = b.sample_start[c] + j0 - first
        vb = b.value_start[c]
        sign = _vec8d()
        longest = _vec8d()
        longest_off = _vec8d()
        has_rot = _vec8i()
        has_pos = _vec8i()
        rot_same = _vec8i()
        pos_same = _vec8i()
        ax = _vec8d()
        ay = _vec8d()
        az = _vec8d()
        for k in range(w):
            sign[k] = wp.float64(1.0)
            rot_same[k] = 1
            pos_same[k] = 1
            axis = offset_direction(b.offsets[j0 + k])
            ax[k] = axis[0]
            ay[k] = axis[1]
            az[k] = axis[2]
        for f in range(frames):
            for k in range(w):
                jj = j0 + k
                i = sb + k + f * joints
                if f > 0:  # quat_unroll: the sign flips with every consecutive pair in opposite hemispheres
                    raw = lrot[i]
                    prev = lrot[i - joints] * sign[k]  # the previous frame as it came (signs are exact)
                    if wp.dot(raw, prev) < wp.float64(0.0):
                        sign[k] = -sign[k]
                    lrot[i] = raw * sign[k]
                t = ltrans[i]
                axis = wp.vec3d(ax[k], ay[k], az[k])
                longest[k] = wp.max(longest[k], wp.length(t))
                along = t[0] * axis[0] + t[1] * axis[1] + t[2] * axis[2]
                longest_off[k] = wp.max(longest_off[k], wp.length(t - axis * along))
                for m in range(3):
                    ch = b.rot_chan[jj, m]
                    if ch >= 0:
                        has_rot[k] = 1
                        if b.motion[vb + f * channels + ch] != b.motion[vb + ch]:
                            rot_same[k] = 0
                    ch = b.pos_chan[jj, m]
                    if ch >= 0:
                        has_pos[k] = 1
                        if b.motion[vb + f * channels + ch] != b.motion[vb + ch]:
                            pos_same[k] = 0
        for k in range(w):
            rot_constant[j0 + k] = has_rot[k] * rot_same[k]
            pos_constant[j0 + k] = has_pos[k] * pos_same[k]
            link_length[j0 + k] = longest[k]
            off_axis_length[j0 + k] = longest_off[k]
        j0 += w


@wp.func
def offset_direction(offset: wp.vec3d) -> wp.vec3d:
    """The unit direction of an OFFSET, or zero for a zero OFFSET (:func:`offset_direction_numpy`)."""
    n = wp.length(offset)
    if n > wp.float64(0.0):
        return offset / n
    return wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))


def offset_direction_numpy(offsets: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(offsets, axis=-1, keepdims=True)
    return np.where(n > 0, offsets / np.where(n > 0, n, 1.0), 0.0)


def _scan_joints_numpy(b: ChannelBatch, lrot: np.ndarray, ltrans: np.ndarray) -> JointScan:
    rot_constant = np.zeros(b.num_joints, bool)
    pos_constant = np.zeros(b.num_joints, bool)
    link = np.zeros(b.num_joints)
    off = np.zeros(b.num_joints)
    axis = offset_direction_numpy(b.offsets)
    for c in range(b.num_clips):
        j0, j1 = b.joint_start[c], b.joint_start[c + 1]
        s0, s1 = b.sample_start[c], b.sample_start[c + 1]
        q = lrot[s0:s1].reshape(-1, j1 - j0, 4)
        if len(q) > 1:
            dots = np.sum(q[1:] * q[:-1], axis=-1)
            q[1:] *= np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)[..., None]
        motion = b.clip_motion(c)
        same = (motion == motion[:1]).all(axis=0) if len(motion) else np.ones(motion.shape[1], bool)
        for name, out in (("rot_chan", rot_constant), ("pos_chan", pos_constant)):
            cols = getattr(b, name)[j0:j1]
            out[j0:j1] = (cols >= 0).any(axis=1) & np.where(cols >= 0, same[np.maximum(cols, 0)], True).all(axis=1)
        if len(q):
            t = ltrans[s0:s1].reshape(-1, j1 - j0, 3)
            link[j0:j1] = np.linalg.norm(t, axis=2).max(axis=0)
            a = axis[j0:j1]
            along = t[..., 0] * a[:, 0] + t[..., 1] * a[:, 1] + t[..., 2] * a[:, 2]
            off[j0:j1] = np.linalg.norm(t - a * along[..., None], axis=2).max(axis=0)
    return JointScan(rot_constant, pos_constant, link, off)


def scan_joints(b: ChannelBatch | DeviceChannels, lrot, ltrans) -> JointScan:
    """Hemisphere-continuous ``lrot`` (in place) and the :class:`JointScan` of every joint."""
    if isinstance(b, ChannelBatch):
        return _scan_joints_numpy(b, lrot, ltrans)
    n, dev = b.num_joints, b.device
    rot = wp.empty(n, dtype=wp.int32, device=dev)
    pos = wp.empty(n, dtype=wp.int32, device=dev)
    link = wp.empty(n, dtype=wp.float64, device=dev)
    off = wp.empty(n, dtype=wp.float64, device=dev)
    width = SCAN_CPU_WIDTH if dev.is_cpu else 1  # a GPU: a thread a joint
    wp.launch(scan_joints_kernel, dim=-(-n // width), inputs=[b.arrays, lrot, ltrans, n, width],
              outputs=[rot, pos, link, off], device=dev)
    return JointScan(rot.numpy().astype(bool), pos.numpy().astype(bool), link.numpy(), off.numpy())


# ---- 4. direction moments --------------------------------------------------------------------


@wp.kernel
def direction_moments_kernel(
    b: ChannelArrays,
    grot: wp.array(dtype=wp.quatd),
    # outputs
    moments: wp.array(dtype=wp.mat33d),
):
    """One thread per joint: ``sum_f u u^T``, ``u`` its axis link's world direction (zero for
    joints without an axis link)."""
    jj = wp.tid()
    c = b.joint_clip[jj]
    joints = b.joint_start[c + 1] - b.joint_start[c]
    frames = b.frame_start[c + 1] - b.frame_start[c]
    sb = b.sample_start[c] + jj - b.joint_start[c]
    rest = b.rest_axis[jj]
    m = wp.mat33d()
    if wp.dot(rest, rest) > wp.float64(0.0):
        for f in range(frames):
            u = quat_rotate(grot[sb + f * joints], rest)
            for r in range(3):
                for s in range(3):
                    m[r, s] = m[r, s] + u[r] * u[s]
    moments[jj] = m


def _direction_moments_numpy(b: ChannelBatch, grot: np.ndarray) -> np.ndarray:
    out = np.zeros((b.num_joints, 3, 3))
    for c in range(b.num_clips):
        j0, j1 = b.joint_start[c], b.joint_start[c + 1]
        s0, s1 = b.sample_start[c], b.sample_start[c + 1]
        frames = b.frame_start[c + 1] - b.frame_start[c]
        has = np.flatnonzero(np.any(b.rest_axis[j0:j1] != 0, axis=1))
        if not len(has) or not frames:
            continue
        g = grot[s0:s1].reshape(frames, j1 - j0, 4)[:, has]
        u = quat_rotate_numpy(g, np.broadcast_to(b.rest_axis[j0 + has], g.shape[:-1] + (3,)))
        # cumsum adds in frame order, as the kernel's loop does
        out[j0 + has] = np.cumsum(u[..., :, None] * u[..., None, :], axis=0)[-1]
    return out


def direction_moments(b: ChannelBatch | DeviceChannels, grot) -> np.ndarray:
    """float64 ``(total_joints, 3, 3)`` on the host: ``sum_f u u^T`` per joint."""
    if isinstance(b, ChannelBatch):
        return _direction_moments_numpy(b, grot)
    out = wp.empty(b.num_joints, dtype=wp.mat33d, device=b.device)
    wp.launch(direction_moments_kernel, dim=b.num_joints, inputs=[b.arrays, grot], outputs=[out], device=b.device)
    return out.numpy()


# ---- 5. stream values ------------------------------------------------------------------------


@wp.kernel
def stream_values_kernel(
    b: QuantizeArrays,
    lrot: wp.array(dtype=wp.quatd),
    ltrans: wp.array(dtype=wp.vec3d),
    # outputs
    cont: wp.array(dtype=wp.float64),
):
    """One thread per global frame: the continuous value of each of its streams (phi and
    twist wrapped; :func:`unwrap_streams` follows)."""
    t = wp.tid()
    c = b.frame_clip[t]
    f = t - b.frame_start[c]
    jb = b.joint_start[c]
    joints = b.joint_start[c + 1] - jb
    sb = b.sample_start[c] + f * joints
    vb = b.value_start[c] + f * (b.stream_start[c + 1] - b.stream_start[c])
    zero = wp.float64(0.0)
    for j in range(joints):
        jj = jb + j
        i = sb + j
        mode = b.rot_mode[jj]
        col = b.rot_col[jj]
        if mode == LOCAL:
            r = continuous_rotvec(lrot[i])
            for k in range(3):
                cont[vb + col + k] = r[k]
        elif mode == DIRECTION:
            rest = b.rest_axis[jj]
            u = quat_rotate(b.true_rot[i], rest)
            frame = b.pole_frame[jj]
            ux = u[0] * frame[0, 0] + u[1] * frame[0, 1] + u[2] * frame[0, 2]
            uy = u[0] * frame[1, 0] + u[1] * frame[1, 1] + u[2] * frame[1, 2]
            uz = u[0] * frame[2, 0] + u[1] * frame[2, 1] + u[2] * frame[2, 2]
            cont[vb + col] = wp.atan2(wp.sqrt(ux * ux + uy * uy), uz)
            cont[vb + col + 1] = wp.atan2(uy, ux)
            p = b.parents[jj]
            parent_rot = wp.quatd(zero, zero, zero, wp.float64(1.0))
            if p >= 0:
                parent_rot = b.true_rot[sb + p]
            cont[vb + col + 2] = wrapped_twist(direction_reference(parent_rot, rest, u), u, b.true_rot[i])
        for a in range(3):
            tc = b.trans_col[jj, a]
            if tc >= 0:
                cont[vb + tc] = ltrans[i][a]


def _stream_values_numpy(b: QuantizeBatch, lrot: np.ndarray, ltrans: np.ndarray) -> np.ndarray:
    cont = np.zeros(b.num_values)
    for c, block in enumerate(b.split_values(cont)):
        j0, j1 = b.joint_start[c], b.joint_start[c + 1]
        s0, s1 = b.sample_start[c], b.sample_start[c + 1]
        shape = (block.shape[0], j1 - j0)
        q = lrot[s0:s1].reshape(shape + (4,))
        tr = ltrans[s0:s1].reshape(shape + (3,))
        true_rot = b.true_rot[s0:s1].reshape(shape + (4,))
        mode, col, parents = b.rot_mode[j0:j1], b.rot_col[j0:j1], b.parents[j0:j1]
        local = np.flatnonzero(mode == LOCAL)
        block[:, col[local, None] + np.arange(3)] = continuous_rotvec_numpy(q[:, local])
        direction = np.flatnonzero(mode == DIRECTION)
        if len(direction):
            rest = b.rest_axis[j0 + direction]
            u = quat_rotate_numpy(true_rot[:, direction], np.broadcast_to(rest, (shape[0], len(direction), 3)))
            frame = b.pole_frame[j0 + direction]
            ux, uy, uz = (u[..., 0] * frame[:, r, 0] + u[..., 1] * frame[:, r, 1] + u[..., 2] * frame[:, r, 2] for r in range(3))
            d = col[direction]
            block[:, d] = np.arctan2(np.sqrt(ux * ux + uy * uy), uz)
            block[:, d + 1] = np.arctan2(uy, ux)
            world = np.concatenate([true_rot, np.broadcast_to([0.0, 0.0, 0.0, 1.0], (shape[0], 1, 4))], axis=1)
            parent_rot = world[:, np.where(parents[direction] >= 0, parents[direction], shape[1])]
            block[:, d + 2] = wrapped_twist_numpy(parent_rot, rest, u, true_rot[:, direction])
        joints, axes = np.nonzero(b.trans_col[j0:j1] >= 0)
        block[:, b.trans_col[j0 + joints, axes]] = tr[:, joints, axes]
    return cont


def stream_values(b: QuantizeBatch, lrot, ltrans, kinds: np.ndarray, on_device: DeviceQuantizeBatch | None = None) -> None:
    """Fill ``cont`` with the continuous value of every stream, PHI and TWIST unwrapped over
    time: ``b.cont`` (numpy), or with ``on_device`` (``b`` uploaded; ``lrot`` and ``ltrans`` on
    its device too) its ``arrays.cont``. ``b``'s tables and true transforms must be set;
    ``kinds`` is the :class:`StreamKind` of every stream, ``(total_streams,)``."""
    if on_device is None:
        b.cont[:] = _stream_values_numpy(b, lrot, ltrans)
        unwrap_streams(b, b.cont, kinds)
        return
    dev = on_device.device
    wp.launch(stream_values_kernel, dim=b.num_frames, inputs=[on_device.arrays, lrot, ltrans],
              outputs=[on_device.arrays.cont], device=dev)
    unwrap_streams(b, on_device.arrays.cont, kinds, dev)


# ---- unwrapping ------------------------------------------------------------------------------


@wp.func
def python_mod(x: wp.float64, m: wp.float64) -> wp.float64:
    """``np.mod`` for a positive modulus: the remainder with the sign of ``m``."""
    r = wp.mod(x, m)
    if r < wp.float64(0.0):
        r = r + m
    if r == wp.float64(0.0):
        r = wp.float64(0.0)
    return r


@wp.kernel
def unwrap_kernel(
    values: wp.array(dtype=wp.float64),
    start: wp.array(dtype=wp.int32),
    length: wp.array(dtype=wp.int32),
    stride: wp.array(dtype=wp.int32),
):
    """One thread per periodic stream, in place: ``np.unwrap`` (period 2 pi) term for term."""
    i = wp.tid()
    s = start[i]
    n = length[i]
    step = stride[i]
    if n < 2:
        return
    correction = wp.float64(0.0)
    prev = values[s]
    for k in range(1, n):
        raw = values[s + k * step]
        dd = raw - prev
        ddmod = python_mod(dd + PI, TWO_PI) - PI
        if ddmod == -PI and dd > wp.float64(0.0):
            ddmod = PI
        fix = ddmod - dd
        if wp.abs(dd) < PI:
            fix = wp.float64(0.0)
        correction = correction + fix
        values[s + k * step] = raw + correction
        prev = raw


def periodic_streams(b: QuantizeBatch, kinds: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(start, length, stride) in the flat value array of every PHI and TWIST stream, given
    every stream's :class:`StreamKind` (``(total_streams,)``)."""
    streams = np.diff(b.stream_start).astype(np.int64)
    clip = np.repeat(np.arange(b.num_clips), streams)
    local = np.arange(len(clip)) - b.stream_start[clip]
    sel = np.isin(kinds, _PERIODIC)
    frames = np.diff(b.frame_start)[clip[sel]]
    return b.value_start[clip[sel]] + local[sel], frames, streams[clip[sel]]


def unwrap_streams(b: QuantizeBatch, cont, kinds: np.ndarray, device: wp.Device | None = None):
    """Unwrap the PHI and TWIST streams of ``cont`` in place (numpy: ``np.unwrap`` per stream)."""
    start, length, stride = periodic_streams(b, kinds)
    if device is None:
        for s, n, k in zip(start, length, stride):
            view = cont[s : s + n * k : k]
            view[:] = np.unwrap(view)
        return cont
    if len(start):
        wp.launch(
            unwrap_kernel,
            dim=len(start),
            inputs=[cont] + [wp.array(a.astype(np.int32), dtype=wp.int32, device=device) for a in (start, length, stride)],
            device=device,
        )
    return cont
