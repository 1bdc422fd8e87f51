"""Flat batches of clips through the decoder's stages, on the CPU or a GPU.

For a batch of parsed clips (:class:`~mocap_archive.codec.clips.CodedClip`): their residual
streams (``codec.device_entropy``: the zstd coder's frames decompressed on the host and read by
the kernels as one byte a value, other coders as int64 rows) -> ``kernels.reconstruct.
integrate_clips`` (one launch) -> ``kernels.reconstruct.reconstruct`` with forward kinematics
(one launch), giving a :class:`DecodedBatch` of flat Warp arrays on the device.

:class:`StreamBatch` is the state after integration: any frames of its clips can be rebuilt
from it, many times (the training windows do that).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
import warp as wp

from mocap_archive.codec.clips import CodedClip, DecodedClip, decode_numpy
from mocap_archive.codec.device_entropy import prepare_residuals, res_lengths
from mocap_archive.codec.reconstruct import joint_tables
from mocap_archive.errors import CorruptClipError, MocapArchiveError, SettingsError
from mocap_archive.kernels import reconstruct as K
from mocap_archive.kernels.fk import fk_numpy
from mocap_archive.kernels.launch import LaunchCache, Launcher, launch
from mocap_archive.skeleton import Skeleton

if TYPE_CHECKING:
    from mocap_archive.codec.decoder import Decoder

__all__ = [
    "DecodedBatch", "StreamBatch", "Frames", "Workspace", "decode_items", "decode_coded", "integrate_coded",
    "segment_pieces",
]

_INT32_MAX = np.iinfo(np.int32).max
ERRORS = ("raise", "skip")


@dataclass(eq=False)
class DecodedBatch:
    """Decoded clips as flat arrays on one device.

    Layout (C clips; clip ``c`` has ``F_c`` frames and ``J_c`` joints, End Sites included):
    its frames are rows ``frame_start[c] : frame_start[c+1]``, its (frame, joint) samples rows
    ``sample_start[c] : sample_start[c+1]`` of the sample arrays, frame-major (row
    ``sample_start[c] + f * J_c + j``); ``joint_start`` indexes ``parents`` (clip-local parent of
    each joint, -1 for roots). Offsets are host int64 arrays of ``C + 1`` entries.

    Sample arrays are Warp arrays on :attr:`device`, float64: ``rotations`` (local, ``quatd``
    xyzw) and ``translations`` (local, ``vec3d``), and with ``world=True`` ``positions`` and
    ``world_rotations``. Each hands itself zero-copy to PyTorch, JAX or CuPy through DLPack
    as an ``(N, 4)`` / ``(N, 3)`` tensor: ``torch.from_dlpack(batch.positions)``.

    ``failed`` maps the position of each clip that could not be decoded (``errors="skip"``)
    to the reason; such clips have zero frames.
    """

    skeletons: list[Skeleton]
    frame_times: list[float]
    frame_time_texts: list[str]
    frame_start: np.ndarray
    joint_start: np.ndarray
    sample_start: np.ndarray
    parents: np.ndarray
    rotations: wp.array
    translations: wp.array
    positions: wp.array | None = None
    world_rotations: wp.array | None = None
    failed: dict[int, str] = field(default_factory=dict)
    clip_ids: list[str] | None = None
    _host: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.skeletons)

    @property
    def device(self) -> wp.Device:
        return self.rotations.device

    @property
    def num_frames(self) -> int:
        return int(self.frame_start[-1])

    @property
    def frames(self) -> np.ndarray:
        """int64 ``(C,)`` frames of each clip."""
        return np.diff(self.frame_start)

    def host(self, name: str) -> np.ndarray | None:
        """A sample array (``"rotations"``, ``"translations"``, ``"positions"``,
        ``"world_rotations"``) as a host numpy ``(N, 4|3)`` array: a view on the CPU, one
        copy (kept) from a GPU."""
        if name not in self._host:
            arr = getattr(self, name)
            self._host[name] = None if arr is None else arr.numpy()
        return self._host[name]

    def clip(self, c: int) -> DecodedClip:
        """Clip ``c`` as a :class:`DecodedClip` of host arrays (views of :meth:`host`)."""
        f, j = int(self.frame_start[c + 1] - self.frame_start[c]), self.skeletons[c].num_joints
        a, b = int(self.sample_start[c]), int(self.sample_start[c + 1])

        def part(name: str, width: int) -> np.ndarray | None:
            arr = self.host(name)
            return None if arr is None else arr[a:b].reshape(f, j, width)

        return DecodedClip(self.skeletons[c], part("rotations", 4), part("translations", 3), self.frame_times[c],
                           self.frame_time_texts[c], part("positions", 3), part("world_rotations", 4))

    def __iter__(self):
        return (self.clip(c) for c in range(len(self)))

    def items(self):
        """(clip id, :class:`DecodedClip`) pairs, for batches decoded from an archive."""
        if self.clip_ids is None:
            raise ValueError("this batch was not decoded by clip id")
        return zip(self.clip_ids, self)


class Workspace:
    """Reusable buffers of one decoding thread on one device.

    Constructing a Warp array costs 10-20 us and a launch about 16 us: for one clip that is more
    than its geometry. So on the CPU the decoder keeps its input arrays (grown by doubling),
    fills them through numpy views, and the kernels read only the rows of the current batch; on
    a GPU it keeps the pinned host buffer the zstd symbols are staged in (pinning hundreds of
    megabytes costs more than copying them). CPU launches are recorded once
    (``kernels.launch``). Outputs are new arrays every call: they belong to the caller.
    """

    def __init__(self, device: wp.Device) -> None:
        self.device = device
        self._arrays: dict[str, tuple[wp.array, np.ndarray]] = {}
        self._pinned: tuple[wp.array, np.ndarray] | None = None
        self.launches = LaunchCache()

    @staticmethod
    def for_device(device: str) -> Workspace:
        return Workspace(wp.get_device(device))

    def take(self, name: str, dtype, rows: int) -> tuple[wp.array, np.ndarray]:
        """The CPU buffer ``name`` with room for ``rows`` rows, and its numpy view."""
        arr, view = self._arrays.get(name, (None, None))
        if arr is None or arr.shape[0] < rows or arr.dtype != dtype:
            size = max(rows, 16, 2 * arr.shape[0] if arr is not None else 0)
            arr = wp.empty(size, dtype=dtype, device="cpu")
            view = arr.numpy()
            self._arrays[name] = (arr, view)
        return arr, view

    def pinned(self, rows: int) -> tuple[wp.array, np.ndarray]:
        """A pinned host uint8 buffer of at least ``rows`` bytes, and its numpy view."""
        if self._pinned is None or self._pinned[0].shape[0] < rows:
            size = max(rows, 1 << 20, 2 * self._pinned[0].shape[0] if self._pinned is not None else 0)
            arr = wp.empty(size, dtype=wp.uint8, device="cpu", pinned=True)
            self._pinned = (arr, arr.numpy())
        return self._pinned


class Buffers:
    """Where a batch's arrays come from (``device_entropy.Buffers``): a workspace's reusable
    ones on the CPU, new device arrays on a GPU (symbol bytes staged in its pinned buffer);
    without a workspace (arrays kept beyond the call, as the training windows do) new ones."""

    def __init__(self, device: wp.Device, workspace: Workspace | None) -> None:
        self.device = device
        self.ws = workspace
        self.reuse = workspace is not None and device.is_cpu
        self.launch: Launcher = workspace.launches.launch if self.reuse else launch
        self._staged: wp.array | None = None

    def put(self, name: str, data: np.ndarray, dtype) -> wp.array:
        """``data`` as a Warp array: copied into the workspace on the CPU, uploaded else."""
        if not self.reuse:
            return wp.array(np.ascontiguousarray(data), dtype=dtype, device=self.device)
        arr, view = self.ws.take(name, dtype, len(data))
        view[: len(data)] = data
        return arr

    def alloc(self, name: str, dtype, rows: int) -> wp.array:
        """A scratch array of at least ``rows`` rows."""
        return self.ws.take(name, dtype, rows)[0] if self.reuse else wp.empty(rows, dtype=dtype, device=self.device)

    def staging(self, rows: int) -> np.ndarray:
        """Host bytes to fill with the symbol frames, then :meth:`upload_staged`."""
        if self.reuse:
            self._staged, view = self.ws.take("content", wp.uint8, rows)
        elif self.ws is not None:
            self._staged, view = self.ws.pinned(rows)
        else:
            view = np.empty(rows, np.uint8)
            self._staged = wp.array(view, dtype=wp.uint8, device="cpu", copy=False)
        return view[:rows]

    def upload_staged(self, rows: int) -> wp.array:
        """The bytes last staged, on the device (no copy on the CPU)."""
        if self.device.is_cpu:
            return self._staged
        dev = wp.empty(max(rows, 1), dtype=wp.uint8, device=self.device)
        if rows:
            wp.copy(dev, self._staged, count=rows)
        return dev


def _new(rows: int, dtype, width: int, device: wp.Device, host: dict[str, np.ndarray], name: str) -> wp.array:
    """A fresh output array; on the CPU numpy-backed, the numpy array kept in ``host`` (a Warp
    array's ``.numpy()`` view costs tens of microseconds)."""
    if device.is_cpu:
        host[name] = np.empty((rows, width))
        return wp.array(host[name], dtype=dtype, device=device, copy=False)
    return wp.empty(rows, dtype=dtype, device=device)


@dataclass(frozen=True, eq=False)
class Frames:
    """What :meth:`StreamBatch.reconstruct` gives: the sample arrays (world ones only when
    asked), their host views on the CPU, and the output clips' frame and sample starts."""

    rotations: wp.array
    translations: wp.array
    positions: wp.array | None
    world_rotations: wp.array | None
    host: dict[str, np.ndarray]
    frame_start: np.ndarray
    sample_start: np.ndarray


def _starts(counts: np.ndarray, what: str) -> np.ndarray:
    s = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=s[1:])
    if s[-1] > _INT32_MAX:
        raise SettingsError(f"batch too large: {s[-1]} {what} exceed int32 indexing; decode fewer clips at once")
    return s


def _span(frames: int, sel: slice | None) -> tuple[int, int, int]:
    """(first coded frame, step, count) of a frame selection."""
    if sel is None:
        return 0, 1, frames
    r = range(frames)[sel]
    return (r.start if len(r) else 0), r.step, len(r)


def _needed(span: tuple[int, int, int]) -> int:
    """Frames the streams must be integrated to for ``span``."""
    first, step, count = span
    return 0 if count == 0 else max(first, first + (count - 1) * step) + 1


# ---- stage 2-3: entropy decoding and integration ------------------------------------------------


@dataclass(eq=False)
class StreamBatch:
    """Clips whose integer streams are integrated on a device: :meth:`reconstruct` rebuilds any
    of their frames. ``info`` holds each clip's static :data:`~mocap_archive.kernels.reconstruct.ClipInfo`
    fields (stream buffer base and length, stream and joint starts)."""

    coded: list[CodedClip]
    lengths: np.ndarray  # int64 (C,): frames integrated
    info: np.ndarray  # int32 (C, len(CLIP_FIELDS))
    has_direction: np.ndarray  # bool (C,)
    parents: np.ndarray  # int32 (total joints,)
    arrays: K.DecodeArrays
    vals: wp.array  # float64 stream values, frame-major (kernels.reconstruct)
    buffers: Buffers
    failed: dict[int, str] = field(default_factory=dict)  # position -> reason: rows not decoded

    @property
    def device(self) -> wp.Device:
        return self.vals.device

    def reconstruct(self, clips: np.ndarray, first: np.ndarray, step: np.ndarray, count: np.ndarray, world: bool) -> Frames:
        """Frames ``first[i] + k * step[i]`` (``k < count[i]``) of clips ``clips[i]``, each an
        output clip of their own (stage 4)."""
        last = first + np.maximum(count - 1, 0) * step
        if np.any((count > 0) & ((np.maximum(first, last) >= self.lengths[clips]) | (np.minimum(first, last) < 0))):
            raise ValueError("frames outside what the streams were integrated to")
        buf, dev = self.buffers, self.device
        info = self.info[clips].copy()
        info[:, K.FRAME0] = first
        info[:, K.FRAME_STEP] = step
        frame_start = _starts(count, "frames")
        sample_start = _starts(count * info[:, K.JOINTS], "samples")
        info[:, K.SAMPLE_START] = sample_start[:-1]
        need_world = world | self.has_direction[clips]
        info[:, K.WORLD] = need_world
        arrays = replace(
            self.arrays, clip=buf.put("clip_out", info, K.ClipInfo),
            clip_frame_start=buf.put("clip_frame_start", frame_start, wp.int32),
            num_clips=len(clips), num_frames=int(frame_start[-1]),
        )
        n = int(sample_start[-1])
        host: dict[str, np.ndarray] = {}
        lrot, ltrans = _new(n, wp.quatd, 4, dev, host, "rotations"), _new(n, wp.vec3d, 3, dev, host, "translations")
        if world:
            grot = _new(n, wp.quatd, 4, dev, host, "world_rotations")
            gpos = _new(n, wp.vec3d, 3, dev, host, "positions")
        elif need_world.any():  # DIRECTION joints need their parents' world rotations: scratch
            grot, gpos = buf.alloc("grot", wp.quatd, n), buf.alloc("gpos", wp.vec3d, n)
        else:
            grot, gpos = buf.alloc("grot", wp.quatd, 0), buf.alloc("gpos", wp.vec3d, 0)
        K.reconstruct(arrays, self.vals, lrot, ltrans, grot, gpos, launch=buf.launch)
        return Frames(lrot, ltrans, gpos if world else None, grot if world else None, host, frame_start, sample_start)


def integrate_coded(
    coded: Sequence[CodedClip], lengths: Sequence[int], device: str, workspace: Workspace | None,
    *, zstd_symbols: bool = True,
) -> StreamBatch:
    """Stages 2-3 for a batch: each clip's first ``lengths[c]`` frames of residuals
    (``codec.device_entropy``), integrated into one values buffer on ``device`` (one launch).

    ``zstd_symbols=False`` decodes zstd clips with numpy into int64 rows instead of reading
    their symbols in the kernels (the reference, for tests). Clips found damaged are listed in
    ``StreamBatch.failed``.
    """
    dev = wp.get_device(device)
    buf = Buffers(dev, workspace)
    put = buf.put
    lengths = np.asarray(lengths, np.int64)
    streams = np.array([c.num_streams for c in coded], np.int64)
    joints = np.array([c.layout.skeleton.num_joints for c in coded], np.int64)
    q_start = _starts(streams * lengths, "stream values")
    res_start = _starts(res_lengths(coded, lengths, zstd_symbols), "residuals")
    stream_start = _starts(streams, "streams")
    joint_start = _starts(joints, "joints")
    residuals = prepare_residuals(coded, lengths, res_start, stream_start, buf, _host_rows, symbols=zstd_symbols)
    info = np.zeros((len(coded), len(K.CLIP_FIELDS)), np.int32)
    info[:, K.RES_BASE] = res_start[:-1]
    info[:, K.Q_BASE] = q_start[:-1]
    info[:, K.STREAM_LEN] = lengths
    # a clip that stage 2 found damaged has no rows or symbols to read: integrate none of it
    info[list(residuals.failed), K.STREAM_LEN] = 0
    info[:, K.STREAM_START] = stream_start[:-1]
    info[:, K.STREAMS] = streams
    info[:, K.JOINT_START] = joint_start[:-1]
    info[:, K.JOINTS] = joints
    tables = [_joint_tables(c) for c in coded]
    predictor = _cat([c.predictors if c.ik is None else np.zeros(c.num_streams, np.uint8) for c in coded], ())
    arrays = K.DecodeArrays(
        clip_frame_start=put("clip_frame_start", np.zeros(1), wp.int32),
        clip=put("clip", info, K.ClipInfo),
        stream_clip=put("stream_clip", np.repeat(np.arange(len(coded), dtype=np.int32), streams), wp.int32),
        predictor=put("predictor", predictor, wp.int32),
        step=put("step", _cat([c.stream_steps for c in coded], ()), wp.float64),
        joint_code=put("joint_code", _cat([t.codes for t in tables], (6,)), K.JointCode),
        fixed_rot=put("fixed_rot", _cat([t.fixed_rot for t in tables], (4,)), wp.quatd),
        base_trans=put("base_trans", _cat([t.base_trans for t in tables], (3,)), wp.vec3d),
        pole_frame=put("pole_frame", _cat([t.pole_frame for t in tables], (3, 3)), wp.mat33d),
        rest_axis=put("rest_axis", _cat([t.rest_axis for t in tables], (3,)), wp.vec3d),
        num_clips=len(coded), num_streams=int(stream_start[-1]), num_values=int(q_start[-1]), num_frames=0,
    )
    vals = buf.alloc("vals", wp.float64, int(q_start[-1]))
    K.integrate_clips(arrays, residuals.res, residuals.rank, residuals.first, residuals.symbols, vals, launch=buf.launch)
    has_direction = np.array([c.layout.has_direction for c in coded], bool)
    parents = _cat([c.layout.skeleton.parents for c in coded], ()).astype(np.int32)
    return StreamBatch(list(coded), lengths, info, has_direction, parents, arrays, vals, buf, residuals.failed)


@dataclass(frozen=True, eq=False)
class _Tables:
    """A clip's ``JointTables`` and its :data:`~mocap_archive.kernels.reconstruct.JointCode` rows."""

    fixed_rot: np.ndarray
    base_trans: np.ndarray
    pole_frame: np.ndarray
    rest_axis: np.ndarray
    codes: np.ndarray


_TABLES_ATTR = "_decoder_tables"
_TABLES_KEPT = 64  # per layout


def _joint_tables(c: CodedClip) -> _Tables:
    """``codec.reconstruct.joint_tables`` of a clip, kept on its (cached) layout by the values
    they depend on (FIXED channels, poles): clips of one rig mostly share them, and the Euler
    conversion of the FIXED joints costs more than a short clip's entropy decoding."""
    cache: dict[bytes, _Tables] = c.layout.__dict__.setdefault(_TABLES_ATTR, {})
    key = c.fixed.tobytes() + c.poles.tobytes()
    t = cache.get(key)
    if t is None:
        if len(cache) >= _TABLES_KEPT:
            cache.clear()
        j = joint_tables(c.layout, c.fixed, c.poles)
        t = cache[key] = _Tables(j.fixed_rot, j.base_trans, j.pole_frame, j.rest_axis, K.joint_codes(j))
    return t


def _cat(parts: list[np.ndarray], tail: tuple[int, ...]) -> np.ndarray:
    if len(parts) == 1:
        return parts[0]
    return np.concatenate([np.reshape(p, (-1,) + tail) for p in parts]) if parts else np.zeros((0,) + tail)


def _host_rows(c: CodedClip, length: int, rows: np.ndarray) -> None:
    """Write clip ``c``'s first value and residuals of its first ``length`` frames into the
    stream-major ``rows (S, length)``: entropy decoding straight into the buffer, or (for
    IK-predicted clips, integrated on the host) the integers as last-value residuals."""
    if length == 0:
        return
    if c.ik is not None:
        q = c.integers()[:length]
        rows[:, 0] = q[0]
        rows[:, 1:] = np.diff(q, axis=0).T
        return
    rows[:, 0] = c.first
    if length > 1:
        c.coder.decode_into(c.payload, rows[:, 1:], c.frames - 1)


# ---- whole decodes --------------------------------------------------------------------------------


def segment_pieces(
    coded: Sequence[CodedClip], clips: np.ndarray, first: np.ndarray, step: np.ndarray, count: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Frame selections ``first[i] + k * step[i]`` (``k < count[i]``) of clips
    ``coded[clips[i]]``, cut where they cross from one seekable segment into the next.

    Returns per piece, in selection order and then frame order: the selection ``i``, the
    segment, the piece's first frame within the segment, its step and its count. A selection
    of a clip of one segment (or of no frames) is one piece of segment 0, so a batch without
    segments comes back as it went in."""
    clips, first, step, count = (np.asarray(x, np.int64) for x in (clips, first, step, count))
    n = len(clips)
    if not any(coded[c].segment_frames for c in set(clips.tolist())):
        return np.arange(n), np.zeros(n, np.int64), first, step, count
    k = np.array([coded[c].segment_frames or max(coded[c].frames, 1) for c in clips], np.int64)
    backward = step < 0
    last = first + np.maximum(count - 1, 0) * step
    lo, hop = np.where(backward, last, first), np.abs(step)  # the frames in ascending order
    j0, j1 = lo // k, np.maximum(lo, np.where(backward, first, last)) // k
    pieces = j1 - j0 + 1
    sel = np.repeat(np.arange(n), pieces)
    offset = np.zeros(n + 1, np.int64)
    np.cumsum(pieces, out=offset[1:])
    seg = j0[sel] + np.arange(len(sel)) - offset[sel]
    base = seg * k[sel]
    # selected frames of the ascending order inside [base, base + k): indices [i0, i1)
    i0 = np.maximum(0, -((lo[sel] - base) // hop[sel]))
    i1 = np.minimum(count[sel], -((lo[sel] - base - k[sel]) // hop[sel]))
    num = np.maximum(i1 - i0, 0)
    keep = (num > 0) | (count[sel] == 0)
    sel, seg, i0, num = sel[keep], seg[keep], i0[keep], num[keep]
    local = lo[sel] + i0 * hop[sel] - seg * k[sel]
    back = backward[sel]
    local = np.where(back, local + np.maximum(num - 1, 0) * hop[sel], local)
    if back.any():  # a backward selection visits its segments last to first
        order = np.lexsort((np.where(back, -seg, seg), sel))
        sel, seg, local, num = sel[order], seg[order], local[order], num[order]
    return sel, seg, local, step[sel], num


def decode_coded(
    coded: Sequence[CodedClip], frames: Sequence[slice | None], device: str, *, world: bool,
    workspace: Workspace | None, zstd_symbols: bool = True,
) -> DecodedBatch:
    """Stages 2-4 for parsed clips: one output clip each, ``frames[c]`` of clip ``c``; of a
    clip cut into segments only the segments those frames touch are decoded. Clips found
    damaged get zero frames and a ``failed`` entry (position -> reason)."""
    spans = np.array([_span(c.frames, f) for c, f in zip(coded, frames)], np.int64).reshape(-1, 3)
    sel, seg, first, step, count = segment_pieces(coded, np.arange(len(coded)), spans[:, 0], spans[:, 1], spans[:, 2])
    parts = [coded[i].segment(j) for i, j in zip(sel.tolist(), seg.tolist())]
    needed = [_needed(s) for s in zip(first.tolist(), step.tolist(), count.tolist())]
    streams = integrate_coded(parts, needed, device, workspace, zstd_symbols=zstd_symbols)
    failed: dict[int, str] = {}
    for p, reason in sorted(streams.failed.items()):
        failed.setdefault(int(sel[p]), reason)
    if failed:  # their pieces get no frames
        count = np.where(np.isin(sel, list(failed)), 0, count)
    out = streams.reconstruct(np.arange(len(parts)), first, step, count, world)
    clip_piece = np.searchsorted(sel, np.arange(len(coded) + 1))
    joints = np.array([c.layout.skeleton.num_joints for c in coded], np.int64)
    parents = _cat([c.layout.skeleton.parents for c in coded], ()).astype(np.int32)
    return DecodedBatch(
        [c.layout.skeleton for c in coded], [c.frame_time for c in coded], [c.frame_time_text for c in coded],
        out.frame_start[clip_piece], _starts(joints, "joints"), out.sample_start[clip_piece],
        parents, out.rotations, out.translations, out.positions, out.world_rotations,
        failed=failed, _host=dict(out.host),
    )


def decode_items(
    decoder: Decoder, items: Sequence[tuple[bytes, Skeleton]], frames: slice | Sequence[slice | None] | None,
    device: str, *, world: bool, errors: str, checked: bool = False, names: Sequence[str] | None = None,
) -> DecodedBatch:
    """``Decoder.decode_many``: parse every clip, decode the good ones as one batch, and give
    each damaged one (``errors="skip"``) zero frames and its reason in ``failed``."""
    if errors not in ERRORS:
        raise ValueError(f"errors must be one of {ERRORS}, got {errors!r}")
    sels = list(frames) if isinstance(frames, Sequence) else [frames] * len(items)
    if len(sels) != len(items):
        raise ValueError(f"{len(sels)} frame selections for {len(items)} clips")
    name = (lambda i: names[i]) if names is not None else (lambda i: f"clip {i}")  # noqa: E731
    coded: list[CodedClip] = []
    keep: list[int] = []
    failed: dict[int, str] = {}
    for i, (data, skeleton) in enumerate(items):  # serial: headers are Python work, a thread pool only adds GIL traffic
        try:
            coded.append(decoder.parse(data, skeleton, checked=checked))
            keep.append(i)
        except MocapArchiveError as exc:
            if errors == "raise":
                raise type(exc)(f"{name(i)}: {exc}") from None
            failed[i] = str(exc)
    kept_sels = [sels[i] for i in keep]
    if decoder.use_kernels:
        good = decode_coded(coded, kept_sels, device, world=world, workspace=decoder._workspace(device))
        late = {keep[p]: reason for p, reason in good.failed.items()}
        if late and errors == "raise":
            i = min(late)
            raise CorruptClipError(f"{name(i)}: {late[i]}")
        failed.update(late)
    else:
        good = _numpy_batch(coded, kept_sels, device, world)
    return _with_failed(good, keep, failed, items)


def _numpy_batch(coded: list[CodedClip], sels: list[slice | None], device: str, world: bool) -> DecodedBatch:
    """The numpy reference path as a batch (arrays copied to ``device``)."""
    dev = wp.get_device(device)
    clips = [decode_numpy(c, s) for c, s in zip(coded, sels)]
    worlds = [fk_numpy(c.skeleton.parents, c.rotations, c.translations) for c in clips] if world else []

    def flat(parts: list[np.ndarray], dtype, width: int) -> wp.array:
        return wp.array(_cat([p.reshape(-1, width) for p in parts], (width,)).reshape(-1, width), dtype=dtype, device=dev)

    frames = np.array([c.num_frames for c in clips], np.int64)
    joints = np.array([c.skeleton.num_joints for c in clips], np.int64)
    return DecodedBatch(
        [c.skeleton for c in clips], [c.frame_time for c in clips], [c.frame_time_text for c in clips],
        _starts(frames, "frames"), _starts(joints, "joints"), _starts(frames * joints, "samples"),
        _cat([c.skeleton.parents for c in clips], ()).astype(np.int32),
        flat([c.rotations for c in clips], wp.quatd, 4), flat([c.translations for c in clips], wp.vec3d, 3),
        flat([w[0] for w in worlds], wp.vec3d, 3) if world else None,
        flat([w[1] for w in worlds], wp.quatd, 4) if world else None,
    )


def _with_failed(good: DecodedBatch, keep: list[int], failed: dict[int, str], items) -> DecodedBatch:
    """``good`` (the decoded clips ``keep`` of ``items``) with zero-frame entries for the others."""
    if len(keep) == len(items):
        return replace(good, failed=failed)
    n = len(items)
    pos = np.full(n, -1, np.int64)
    pos[keep] = np.arange(len(keep))

    def spread(starts: np.ndarray) -> np.ndarray:
        counts = np.zeros(n, np.int64)
        counts[keep] = np.diff(starts)
        return _starts(counts, "rows")

    parents = [good.parents[good.joint_start[p] : good.joint_start[p + 1]] if p >= 0 else items[i][1].parents
               for i, p in enumerate(pos)]
    return replace(
        good,
        skeletons=[sk for _, sk in items],
        frame_times=[good.frame_times[p] if p >= 0 else float("nan") for p in pos],
        frame_time_texts=[good.frame_time_texts[p] if p >= 0 else "" for p in pos],
        frame_start=spread(good.frame_start),
        joint_start=_starts(np.array([len(p) for p in parents], np.int64), "joints"),
        sample_start=spread(good.sample_start),
        parents=_cat([np.asarray(p, np.int32) for p in parents], ()).astype(np.int32),
        failed=failed,
        _host={},
    )
