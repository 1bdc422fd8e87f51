"""Stage 2 on a device: the batch's residual streams into the stream buffer that integration reads.

zstd-coded clips (the default coder): their frames are decompressed on the host, several clips
at a time (zstd releases the GIL), and their symbol bytes go to the device in one upload for the
whole batch, where ``kernels.symbols`` expands them: about one byte a value crosses the bus
instead of eight. Clips of other coders, and IK-predicted clips (integrated on the host), are
written on the host and uploaded clip by clip. A coder that decodes on the device plugs in here:
it only has to write each stream's first value and residuals at its rows of the buffer.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import numpy as np
import warp as wp

from mocap_archive.codec.clips import CodedClip
from mocap_archive.codec.entropy import ZstdStreamCoder
from mocap_archive.errors import MocapArchiveError
from mocap_archive.kernels.symbols import SymbolBatch, expand_symbols

__all__ = ["fill_streams", "host_map"]

T = TypeVar("T")
_SERIAL_BELOW = 16  # clips: fewer are not worth a thread hand-off
_pool: ThreadPoolExecutor | None = None


def host_map(fn: Callable[[int], T], indices: Sequence[int]) -> list[T | MocapArchiveError]:
    """``fn(i)`` for each index, on a thread pool for large batches; a clip's
    :class:`MocapArchiveError` is returned in its place, so one bad clip stops nothing."""
    global _pool

    def safe(i: int) -> T | MocapArchiveError:
        try:
            return fn(i)
        except MocapArchiveError as exc:
            return exc

    if len(indices) < _SERIAL_BELOW:
        return [safe(i) for i in indices]
    if _pool is None:
        _pool = ThreadPoolExecutor(max_workers=min(32, os.cpu_count() or 1), thread_name_prefix="mocap-decode")
    return list(_pool.map(safe, indices, chunksize=max(1, len(indices) // (4 * _pool._max_workers))))


def fill_streams(
    coded: Sequence[CodedClip],
    lengths: np.ndarray,
    q_start: np.ndarray,
    q: wp.array,
    host_rows: Callable[[CodedClip, int, np.ndarray], None],
) -> dict[int, str]:
    """Write clip ``c``'s first value and residuals of its first ``lengths[c]`` frames at
    ``q[q_start[c]:]`` (stream-major, ``lengths[c]`` rows a stream) on ``q``'s device.

    Returns the clips found damaged here (position -> reason); their rows are left unset.
    """
    failed: dict[int, str] = {}
    on_device = [i for i, c in enumerate(coded) if lengths[i] and c.ik is None and isinstance(c.coder, ZstdStreamCoder)]
    chosen = set(on_device)
    for i, c in enumerate(coded):
        if lengths[i] and i not in chosen:
            rows = np.empty((c.num_streams, int(lengths[i])), np.int64)
            try:
                host_rows(c, int(lengths[i]), rows)
            except MocapArchiveError as exc:
                failed[i] = str(exc)
                continue
            if rows.size:
                wp.copy(q, wp.array(rows.ravel(), dtype=wp.int64, device=q.device), dest_offset=int(q_start[i]), count=rows.size)
    frames = host_map(lambda i: coded[i].coder.group_frames(coded[i].payload, [coded[i].frames - 1] * coded[i].num_streams),
                      on_device)
    good = []
    for i, f in zip(on_device, frames):
        if isinstance(f, MocapArchiveError):
            failed[i] = str(f)
        else:
            good.append((i, f))
    if good:
        batch, group_clip = _symbol_batch(coded, lengths, q_start, good)
        bad = expand_symbols(batch, q).numpy()
        for g in np.flatnonzero(bad):
            failed.setdefault(int(group_clip[g]), "damaged escape section in a zstd frame")
    return failed


def _symbol_batch(
    coded: Sequence[CodedClip], lengths: np.ndarray, q_start: np.ndarray, frames: list[tuple[int, list]]
) -> tuple[SymbolBatch, np.ndarray]:
    """The :class:`SymbolBatch` of the clips' decompressed frames, and the clip of each group."""
    contents, idxs, g_clip = [], [], []
    for i, groups in frames:
        for idx, content in groups:
            contents.append(content)
            idxs.append(idx)
            g_clip.append(i)
    g_clip = np.array(g_clip, np.int64)
    g_size = np.array([len(c) for c in contents], np.int64)
    g_n = np.array([len(i) for i in idxs], np.int64)
    g_off = np.zeros(len(contents), np.int64)
    np.cumsum(g_size[:-1], out=g_off[1:])
    residuals = np.array([c.frames - 1 for c in coded], np.int64)[g_clip]  # symbols a stream
    g_stream = np.zeros(len(contents), np.int64)
    np.cumsum(g_n[:-1], out=g_stream[1:])
    s_group = np.repeat(np.arange(len(contents)), g_n)
    s_rank = np.arange(int(g_n.sum())) - g_stream[s_group]
    s_clip = g_clip[s_group]
    idx = np.concatenate(idxs)
    content = np.concatenate(contents)
    if content.size > np.iinfo(np.int32).max:
        raise ValueError(f"batch too large: {content.size} symbol bytes exceed int32 indexing; decode fewer clips at once")
    batch = SymbolBatch(
        content=content,
        sym_start=(g_off[s_group] + s_rank * residuals[s_group]).astype(np.int32),
        sym_len=residuals[s_group].astype(np.int32),
        out_start=(q_start[s_clip] + idx * lengths[s_clip]).astype(np.int32),
        out_len=lengths[s_clip].astype(np.int32),
        first=np.concatenate([coded[i].first[j] for i, j in zip(g_clip, idxs)]).astype(np.int64),
        group_escapes=(g_off + g_n * residuals).astype(np.int32),
        group_end=(g_off + g_size).astype(np.int32),
        group_stream=g_stream.astype(np.int32),
        group_streams=g_n.astype(np.int32),
    )
    return batch, g_clip
