"""Training access: batches of fixed-length windows of decoded frames, as device arrays.

People who train motion models on a library want random windows (say 64 frames) from all its
clips, batch after batch, on the GPU. :class:`WindowSampler` decodes the selected clips'
integer streams once, on the device, and keeps their values there (8 bytes a stream a frame:
about 0.8 KB a frame of a 57-joint CMU clip, 1.6 GB for a thousand of them); each batch is then
one geometry launch (``kernels.reconstruct``) over just its windows.

Sampling: a window is a clip and a start frame. Clips are drawn with probability proportional
to their number of windows (``frames - length + 1``), then the start uniformly, so every window
of the selection is equally likely; clips shorter than ``length`` never come up. A seeded
``numpy`` generator draws on the host: the same seed, clips and sizes give the same batches, on
any device.

Every window of a batch has the same shape, so the flat sample arrays are ``(B, L, J)`` views:
``torch.from_dlpack(batch.positions)`` is a ``(B, L, J, 3)`` float64 tensor on the device.
Clips cut into seekable segments (``codec.segments``) are integrated segment by segment; a
window that crosses a segment boundary is rebuilt from both, in one launch all the same. With
``resident=False`` nothing is kept: each batch entropy-decodes and integrates only the segments
its windows touch, so a library far larger than the device's memory can be sampled.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import warp as wp

from mocap_archive.codec import Decoder
from mocap_archive.codec.decode_batch import StreamBatch, integrate_coded, segment_pieces
from mocap_archive.errors import ClipNotFoundError, CorruptClipError, SettingsError
from mocap_archive.skeleton import Skeleton

if TYPE_CHECKING:
    from mocap_archive.archive.reader import Archive

__all__ = ["WindowBatch", "WindowSampler"]


@dataclass(eq=False)
class WindowBatch:
    """One batch: ``B`` windows of ``L`` frames of a ``J``-joint skeleton, on the sampler's device.

    Sample arrays are Warp arrays of shape ``(B, L, J)`` (float64 ``quatd`` xyzw / ``vec3d``):
    ``rotations`` and ``translations`` local, ``positions`` and ``world_rotations`` world (when
    the sampler has ``world=True``). ``clip_ids[b]`` and ``starts[b]`` say where window ``b``
    comes from (its first frame).
    """

    rotations: wp.array
    translations: wp.array
    positions: wp.array | None
    world_rotations: wp.array | None
    clip_ids: list[str]
    starts: np.ndarray


class WindowSampler:
    """Endless (or ``batches``-long) iterator of :class:`WindowBatch` (see the module docstring).

    Args:
        archive: the archive to read.
        length: frames a window (>= 1).
        batch_size: windows a batch (>= 1).
        seed: seeds the draws; same seed and arguments, same batches.
        device: "cpu" or "cuda" (any Warp device).
        ids: the clips to draw from (default: all); they must share one skeleton.
        world: also give world positions and rotations (forward kinematics in the same launch).
        batches: stop after this many batches (default: never).
        resident: integrate every clip once and keep its values on the device (fast batches,
            8 bytes a stream a frame); False decodes, for each batch, only the seekable segments
            its windows touch (memory bounded by the batch, for libraries larger than the
            device; clips coded without segments are decoded whole). Same batches either way.
    """

    def __init__(
        self,
        archive: Archive,
        length: int,
        batch_size: int,
        *,
        seed: int = 0,
        device: str = "cpu",
        ids: Sequence[str] | None = None,
        world: bool = True,
        batches: int | None = None,
        resident: bool = True,
    ) -> None:
        if length < 1 or batch_size < 1:
            raise SettingsError(f"window length and batch size must be >= 1, got {length} and {batch_size}")
        if batches is not None and batches < 0:
            raise SettingsError(f"batches must be >= 0, got {batches}")
        table = archive.query(None, ["clip_id", "frames", "skeleton_id"]).to_pydict()
        rows = {cid: (f, sk) for cid, f, sk in zip(table["clip_id"], table["frames"], table["skeleton_id"])}
        ids = list(table["clip_id"] if ids is None else ids)
        unknown = [cid for cid in ids if cid not in rows]
        if unknown:
            raise ClipNotFoundError(f"no clip {unknown[0]!r} in {archive.root}")
        frames = np.array([rows[cid][0] for cid in ids], np.int64)
        windows = np.maximum(frames - length + 1, 0)
        if not windows.sum():
            raise SettingsError(f"no clip of the selection has {length} frames")
        keep = np.flatnonzero(windows)
        self.clip_ids = [ids[i] for i in keep]
        self.skeleton = _one_skeleton(archive, {rows[cid][1] for cid in self.clip_ids})
        self.length, self.batch_size, self.world, self.batches = length, batch_size, world, batches
        self.seed = seed
        self._weights = windows[keep] / windows[keep].sum()
        self._windows = windows[keep]
        decoder = Decoder()
        coded = []
        for cid in self.clip_ids:
            try:
                coded.append(decoder.parse(archive.coded_bytes(cid), self.skeleton, checked=True))
            except CorruptClipError as exc:
                raise CorruptClipError(f"{cid}: {exc}") from None
        self._coded = coded
        self._segment_base = np.cumsum([0] + [c.num_segments for c in coded])
        self._device = wp.get_device(device)
        self.resident = resident
        self._streams: StreamBatch | None = None
        if resident:
            self._streams = self._integrate(np.arange(self._segment_base[-1]))

    @property
    def device(self) -> wp.Device:
        return self._device

    def _integrate(self, segments: np.ndarray) -> StreamBatch:
        """Global segments ``segments`` (``_segment_base`` numbering) integrated on the device."""
        clip = np.searchsorted(self._segment_base, segments, side="right") - 1
        parts = [self._coded[c].segment(int(g - self._segment_base[c])) for c, g in zip(clip.tolist(), segments.tolist())]
        streams = integrate_coded(parts, [p.frames for p in parts], self._device, None)
        if streams.failed:
            p, reason = min(streams.failed.items())
            raise CorruptClipError(f"{self.clip_ids[clip[p]]}: {reason}")
        return streams

    def draw(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(clip positions, start frames) of one batch's windows."""
        clips = rng.choice(len(self.clip_ids), size=self.batch_size, p=self._weights)
        starts = np.floor(rng.random(self.batch_size) * self._windows[clips]).astype(np.int64)
        return clips, starts

    def __iter__(self) -> Iterator[WindowBatch]:
        rng = np.random.default_rng(self.seed)
        made = 0
        while self.batches is None or made < self.batches:
            clips, starts = self.draw(rng)
            yield self._batch(clips, starts)
            made += 1

    def _batch(self, clips: np.ndarray, starts: np.ndarray) -> WindowBatch:
        b, n, j = self.batch_size, self.length, self.skeleton.num_joints
        # a window that crosses into the next segment is rebuilt as two pieces, one after the other
        sel, seg, first, step, count = segment_pieces(
            self._coded, clips, starts, np.ones(b, np.int64), np.full(b, n, np.int64))
        segments = self._segment_base[clips[sel]] + seg
        streams = self._streams
        if streams is None:  # streaming: integrate just the segments these windows touch
            segments, entry = np.unique(segments, return_inverse=True)
            streams = self._integrate(segments)
            segments = entry.reshape(-1)
        out = streams.reconstruct(segments, first, step, count, self.world)
        shape = (b, n, j)
        return WindowBatch(
            out.rotations.reshape(shape), out.translations.reshape(shape),
            out.positions.reshape(shape) if out.positions is not None else None,
            out.world_rotations.reshape(shape) if out.world_rotations is not None else None,
            [self.clip_ids[c] for c in clips], starts,
        )


def _one_skeleton(archive: Archive, skeleton_ids: set[str]) -> Skeleton:
    """The selection's single skeleton (windows of a batch must share one joint layout)."""
    if len(skeleton_ids) != 1:
        raise SettingsError(
            f"the clips use {len(skeleton_ids)} skeletons; windows of one batch need one: pick the clips of one "
            f"with ids=archive.query(\"skeleton_id == '...'\").column('clip_id').to_pylist()"
        )
    return archive.skeleton(skeleton_ids.pop())
