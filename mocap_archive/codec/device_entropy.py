"""Stage 2 of a batch decode: the clips' residual streams, where integration will read them.

zstd-coded clips (the default coder) are decompressed on the host, several at a time on large
batches (zstd releases the GIL), and their frames go to the device as they are: one byte a
value. ``kernels.symbols`` decodes their escapes there, and integration reads each value's byte
directly, on the CPU as on a GPU. ctx-coded clips decode on the device: every lane of the
batch's ctx clips in one launch of ``kernels.ctxcoder`` (one more of ``kernels.ctxcoder_v1``
for clips of the first ctx format), straight into their rows of ``res``
(the host writes only each stream's first value). Clips of other coders, IK-predicted clips
(integrated on the host) and ctx clips decoded to fewer frames are written as int64 rows on the
host (one upload on a GPU).

A coder that decodes on the device plugs in here: it only has to leave each stream's first
value and residuals at the stream's rows of ``res`` (``kernels.reconstruct``'s layout).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Protocol, TypeVar

import numpy as np
import warp as wp

from mocap_archive.codec.clips import CodedClip
from mocap_archive.codec.entropy import LaneStreamCoder, ZstdStreamCoder
from mocap_archive.errors import MocapArchiveError
from mocap_archive.kernels.batch import scatter, scatter_numpy
from mocap_archive.kernels.launch import Launcher
from mocap_archive.kernels.symbols import SymbolArrays, decode_escapes, host_layout

__all__ = ["CTX_HOST_BELOW", "Residuals", "prepare_residuals", "res_lengths", "as_symbols", "ctx_rows", "host_map"]

T = TypeVar("T")
_SERIAL_BELOW = 16  # clips: fewer are not worth a thread hand-off
#: ctx values of a GPU batch below which its lanes decode on the host, then upload: a GPU
#: thread takes a lane of 16,384 values in about 12 ms (the ctx by-id decode on an H100: 12.4
#: ms; on its host's CPU 4.4 ms)
CTX_HOST_BELOW = 1 << 21
_pool: ThreadPoolExecutor | None = None
_WORKERS = min(32, os.cpu_count() or 1)

#: (clip, frames, rows (S, frames) int64) -> None: a clip's first values and residuals, on the host
HostRows = Callable[[CodedClip, int, np.ndarray], None]


class Buffers(Protocol):
    """Where stage 2 gets its arrays (``codec.decode_batch.Buffers``)."""

    device: wp.Device
    launch: Launcher

    def put(self, name: str, data: np.ndarray, dtype: type) -> wp.array:
        """``data`` as an array on the device."""
        ...

    def alloc(self, name: str, dtype: type, rows: int) -> wp.array:
        """A scratch array of at least ``rows`` rows on the device."""
        ...

    def staging(self, rows: int) -> np.ndarray:
        """Host bytes to fill, then :meth:`upload_staged`."""
        ...

    def upload_staged(self, rows: int) -> wp.array:
        """The staged bytes on the device."""
        ...


def host_map(fn: Callable[[int], T], indices: Sequence[int]) -> list[T | MocapArchiveError]:
    """``fn(i)`` for each index, on a thread pool for large batches; a clip's
    :class:`MocapArchiveError` is returned in its place, so one bad clip stops nothing. For work
    that spends its time outside the GIL (zstd, large copies): on Python-bound work the pool's
    GIL hand-offs made headers 2-3x slower than a plain loop (2-core CPU)."""
    global _pool

    def safe(i: int) -> T | MocapArchiveError:
        try:
            return fn(i)
        except MocapArchiveError as exc:
            return exc

    if len(indices) < _SERIAL_BELOW:
        return [safe(i) for i in indices]
    if _pool is None:
        _pool = ThreadPoolExecutor(max_workers=_WORKERS, thread_name_prefix="mocap-decode")
    # a task a run of indices: a thread pool's map makes a future an item (its chunksize is
    # for process pools), and a thousand futures cost more than the zstd calls they carry
    size = -(-len(indices) // (4 * _WORKERS))
    runs = [indices[k : k + size] for k in range(0, len(indices), size)]
    return [r for run in _pool.map(lambda run: [safe(i) for i in run], runs) for r in run]


@dataclass(frozen=True, eq=False)
class Residuals:
    """Integration's inputs (``kernels.reconstruct.integrate_clips``) and the clips found damaged."""

    res: wp.array  # int64 rows of host-decoded clips, at their RES_BASE
    rank: wp.array  # int32 per stream: its index among the zstd symbol streams, -1 for rows of res
    first: wp.array  # int64 per stream: first value of symbol streams
    symbols: SymbolArrays
    failed: dict[int, str]  # clip position -> reason


def as_symbols(c: CodedClip, length: int) -> bool:
    """Whether integration reads the clip's residuals as zstd symbols (else as rows of ``res``)."""
    return bool(length) and c.ik is None and isinstance(c.coder, ZstdStreamCoder)


def ctx_rows(c: CodedClip, length: int) -> bool:
    """Whether the ctx kernels (either format) decode the clip's residuals straight into its rows
    of ``res`` (whole ctx-coded clips whose streams integrate on the device)."""
    return length > 1 and length == c.frames and c.ik is None and isinstance(c.coder, LaneStreamCoder)


def res_lengths(coded: Sequence[CodedClip], lengths: np.ndarray, symbols: bool = True) -> np.ndarray:
    """int64 values of ``res`` each clip takes (0 for clips read as symbols)."""
    return np.array([0 if symbols and as_symbols(c, int(n)) else c.num_streams * int(n) for c, n in zip(coded, lengths)],
                    np.int64)


def prepare_residuals(
    coded: Sequence[CodedClip], lengths: np.ndarray, res_start: np.ndarray, stream_start: np.ndarray,
    buffers: Buffers, host_rows: HostRows, *, symbols: bool = True,
) -> Residuals:
    """Stage 2 for a batch: clip ``c``'s first ``lengths[c]`` frames of residuals, as rows of
    ``res`` at ``res_start[c]`` (stream-major) or as zstd symbols (all rows with
    ``symbols=False``: numpy's decode, the reference)."""
    device = buffers.device
    failed: dict[int, str] = {}
    rank = np.full(int(stream_start[-1]), -1, np.int32)
    first = np.concatenate([c.first for c in coded] or [np.zeros(0, np.int64)]).astype(np.int64)
    symbol_clips = [i for i, c in enumerate(coded) if symbols and as_symbols(c, int(lengths[i]))]
    chosen = set(symbol_clips)
    ctx_clips = [i for i, c in enumerate(coded) if symbols and ctx_rows(c, int(lengths[i]))]
    if not device.is_cpu and sum(coded[i].num_streams * int(lengths[i]) for i in ctx_clips) < CTX_HOST_BELOW:
        ctx_clips = []  # a GPU runs a lane on one slow thread: few lanes decode sooner on the host
    on_device = set(ctx_clips)
    res = _host_decoded_rows(coded, lengths, res_start, chosen | on_device, buffers, host_rows, failed)
    if ctx_clips:  # their rows start with the first values; the ctx kernels write the rest
        at = np.concatenate([res_start[i] + np.arange(coded[i].num_streams) * int(lengths[i]) for i in ctx_clips])
        values = np.concatenate([coded[i].first for i in ctx_clips])
        if device.is_cpu:
            scatter_numpy(res.numpy(), at, values)
        else:
            scatter(res, at, values)
    for fmt in dict.fromkeys(coded[i].coder.name for i in ctx_clips):  # one launch per ctx format
        picked = [i for i in ctx_clips if coded[i].coder.name == fmt]
        ctx = [coded[i] for i in picked]
        errors = ctx[0].coder.decode_many(
            [c.payload for c in ctx], [c.num_streams for c in ctx], [c.frames - 1 for c in ctx],
            [int(res_start[i]) + 1 for i in picked], [int(lengths[i]) for i in picked], res)
        failed.update({i: e for i, e in zip(picked, errors) if e})
    frames = host_map(lambda i: coded[i].coder.group_frames(
        coded[i].payload, np.full(coded[i].num_streams, coded[i].frames - 1, np.int64)), symbol_clips)
    good = [(i, groups) for i, groups in zip(symbol_clips, frames) if not isinstance(groups, MocapArchiveError)]
    failed.update({i: str(groups) for i, groups in zip(symbol_clips, frames) if isinstance(groups, MocapArchiveError)})
    idxs = [idx for _, groups in good for idx, _ in groups]
    g_clip = np.array([i for i, groups in good for _ in groups], np.int64)
    sizes = np.array([len(content) for _, groups in good for _, content in groups], np.int64)
    layout = host_layout(sizes, np.array([len(i) for i in idxs], np.int64),
                         np.array([coded[i].frames - 1 for i in g_clip], np.int64))
    if idxs:
        rank[np.concatenate([stream_start[i] + idx for i, idx in zip(g_clip, idxs)])] = np.arange(len(layout["sym_start"]))
    content = _stage(buffers, good, sizes)
    arrays = {name: buffers.put(name, data, wp.int32) for name, data in layout.items()}
    escapes = decode_escapes(content, arrays["sym_start"], arrays["sym_len"], arrays["group_escapes"], arrays["group_end"],
                             arrays["group_stream"], arrays["group_streams"], len(layout["sym_start"]), len(g_clip),
                             int(layout["sym_len"].sum()), buffers.alloc, launch=buffers.launch)
    if len(g_clip):
        for g in np.flatnonzero(escapes.group_bad.numpy()[: len(g_clip)]):
            failed.setdefault(int(g_clip[g]), "damaged escape section in a zstd frame")
    return Residuals(res, buffers.put("rank", rank, wp.int32), buffers.put("first", first, wp.int64), escapes, failed)


def _host_decoded_rows(
    coded: Sequence[CodedClip], lengths: np.ndarray, res_start: np.ndarray, skip: set[int], buffers: Buffers,
    host_rows: HostRows, failed: dict[int, str],
) -> wp.array:
    """``res`` with the rows of every clip not in ``skip`` decoded on the host (IK-predicted,
    rANS, numpy's reference). On the CPU they are decoded in place; on a GPU into a host buffer
    of their own, each then copied to its place: ``res`` of a batch of ctx clips is gigabytes
    that the device fills, and is not uploaded (that upload was a third of a GPU batch decode)."""
    total = int(res_start[-1])
    res = buffers.alloc("res", wp.int64, total)
    host = [i for i in range(len(coded)) if int(lengths[i]) and i not in skip]
    own = res.numpy() if buffers.device.is_cpu else None
    for i in host:
        c, n = coded[i], int(lengths[i])
        rows = own[res_start[i] : res_start[i + 1]] if own is not None else np.empty(c.num_streams * n, np.int64)
        try:
            host_rows(c, n, rows.reshape(c.num_streams, n))
        except MocapArchiveError as exc:
            failed[i] = str(exc)
            continue
        if own is None:
            wp.copy(res, wp.array(rows, dtype=wp.int64, device="cpu", copy=False), dest_offset=int(res_start[i]), count=rows.size)
    return res


def _stage(buffers: Buffers, clips: list[tuple[int, list]], sizes: np.ndarray) -> wp.array:
    """Every clip's frames back to back in the staging bytes (clip by clip on the thread pool:
    numpy copies release the GIL), then on the device in one copy."""
    total = int(sizes.sum())
    host = buffers.staging(total)
    ends = np.cumsum(sizes)
    bounds, g = [], 0
    for _, groups in clips:
        bounds.append((g, g + len(groups)))
        g += len(groups)

    def copy(k: int) -> None:
        lo, hi = bounds[k]
        _, groups = clips[k]
        for (_, content), end in zip(groups, ends[lo:hi]):
            host[end - len(content) : end] = content

    host_map(copy, range(len(clips)))
    return buffers.upload_staged(total)
