"""The zstd stream coder's escapes on a device: the device half of its decode.

The coder (``codec.entropy.ZstdStreamCoder``, whose numpy ``decode`` is the reference) stores
each group of streams as one zstd frame holding ``main`` (one byte a value,
``min(zigzag(v), ESC)``, stream after stream) and then an escape section (``LEB128(zigzag(v) -
ESC)`` for every ``ESC`` byte of ``main``, in order). zstd runs on the host; the decompressed
frames go to the device as they are, and

1. :data:`count_escapes_kernel` — one thread per stream counts its escape bytes;
2. an exclusive scan of the counts numbers every escape of the batch (streams in frame order);
3. :data:`decode_escapes_kernel` — one thread per group decodes its LEB128 section into those
   slots, checking what the numpy decoder checks (count, canonical form, width, no trailing
   bytes) and flagging a damaged group instead of raising.

On the CPU, where a launch runs on one thread anyway, :data:`serial_escapes_kernel` does the
three steps group after group in one launch.

Integration (``kernels.reconstruct``) then reads each value's byte straight from ``content``
(:func:`symbol_value`) and, at an escape byte, the next slot of its stream: about one byte a
value crosses the bus and is read, not eight.

Flat layout: ``content`` uint8 holds every frame's bytes back to back. Per stream, in frame
order: ``sym_start``/``sym_len`` its bytes in ``content``. Per group: ``group_escapes``/
``group_end`` its escape section in ``content``, ``group_stream``/``group_streams`` its streams.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import warp as wp

from mocap_archive.ids import ZSTD_ESCAPE
from mocap_archive.kernels.launch import Launcher, launch as plain_launch

__all__ = [
    "ESC",
    "SymbolArrays",
    "count_escapes_kernel",
    "decode_escapes_kernel",
    "serial_escapes_kernel",
    "decode_escapes",
    "host_layout",
]

#: escape byte of the zstd coder's ``main`` section (a format constant, shared with codec.entropy)
ESC = ZSTD_ESCAPE
_MAX_VARINT = 10  # LEB128 bytes of a 64-bit value

_COUNT = f"""
const unsigned char* b = content.data + start;
int n = 0;
for (int k = 0; k < length; ++k) n += b[k] == {ESC};
return n;
"""


@wp.func_native(_COUNT)
def _count(content: wp.array(dtype=wp.uint8), start: int, length: int) -> int: ...


@wp.kernel(enable_backward=False)
def count_escapes_kernel(
    content: wp.array(dtype=wp.uint8),
    sym_start: wp.array(dtype=wp.int32),
    sym_len: wp.array(dtype=wp.int32),
    # outputs
    esc_count: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    esc_count[i] = _count(content, sym_start[i], sym_len[i])


@wp.func
def _unzigzag(u: wp.uint64) -> wp.int64:
    return wp.int64(u >> wp.uint64(1)) ^ (wp.int64(0) - wp.int64(u & wp.uint64(1)))


@wp.func
def _decode_section(
    content: wp.array(dtype=wp.uint8), pos: int, end: int, expected: int, base: int, esc_value: wp.array(dtype=wp.int64)
) -> int:
    """Decode one group's escape section ``content[pos:end]`` (``expected`` LEB128 values) into
    ``esc_value[base:]``; 1 if it is damaged (what the numpy decoder refuses), else 0."""
    bad = int(0)
    if expected > end - pos:  # every escape takes at least one byte of the section
        bad = 1
    k = int(0)
    while k < expected and bad == 0:
        value = wp.uint64(0)
        width = int(0)
        more = int(1)
        while more == 1 and bad == 0:
            if pos >= end or width == _MAX_VARINT:
                bad = 1
            else:
                b = content[pos]
                pos += 1
                value = value | ((wp.uint64(b) & wp.uint64(0x7F)) << wp.uint64(7 * width))
                width += 1
                if b < wp.uint8(0x80):
                    more = 0
                    # canonical: no trailing zero byte, and a 10th byte holds only bit 63
                    if (width > 1 and b == wp.uint8(0)) or (width == _MAX_VARINT and b > wp.uint8(1)):
                        bad = 1
        if bad == 0:
            esc_value[base + k] = _unzigzag(value + wp.uint64(ESC))
        k += 1
    if pos != end:
        bad = 1
    return bad


@wp.kernel(enable_backward=False)
def decode_escapes_kernel(
    content: wp.array(dtype=wp.uint8),
    group_escapes: wp.array(dtype=wp.int32),
    group_end: wp.array(dtype=wp.int32),
    group_stream: wp.array(dtype=wp.int32),
    group_streams: wp.array(dtype=wp.int32),
    esc_start: wp.array(dtype=wp.int32),
    esc_count: wp.array(dtype=wp.int32),
    # outputs
    esc_value: wp.array(dtype=wp.int64),
    group_bad: wp.array(dtype=wp.int32),
):
    """One thread per group, its escapes numbered by the scan of ``esc_count``."""
    g = wp.tid()
    first = group_stream[g]
    expected = int(0)
    for s in range(group_streams[g]):
        expected += esc_count[first + s]
    group_bad[g] = _decode_section(content, group_escapes[g], group_end[g], expected, esc_start[first], esc_value)


@wp.kernel(enable_backward=False)
def serial_escapes_kernel(
    content: wp.array(dtype=wp.uint8),
    sym_start: wp.array(dtype=wp.int32),
    sym_len: wp.array(dtype=wp.int32),
    group_escapes: wp.array(dtype=wp.int32),
    group_end: wp.array(dtype=wp.int32),
    group_stream: wp.array(dtype=wp.int32),
    group_streams: wp.array(dtype=wp.int32),
    groups: int,
    # outputs
    esc_start: wp.array(dtype=wp.int32),
    esc_value: wp.array(dtype=wp.int64),
    group_bad: wp.array(dtype=wp.int32),
):
    """Steps 1-3 in one thread, group after group: the CPU's way (one launch, no scan and no
    read-back); ``esc_value`` holds a slot for every symbol, so no count can overrun it."""
    base = int(0)
    for g in range(groups):
        first = group_stream[g]
        expected = int(0)
        for s in range(group_streams[g]):
            esc_start[first + s] = base + expected
            expected += _count(content, sym_start[first + s], sym_len[first + s])
        group_bad[g] = _decode_section(content, group_escapes[g], group_end[g], expected, base, esc_value)
        base += expected


@dataclass(frozen=True, eq=False)
class SymbolArrays:
    """A batch's zstd frames on the device, escapes decoded (see the module docstring)."""

    content: wp.array  # uint8
    sym_start: wp.array  # int32 per stream, frame order
    esc_start: wp.array  # int32 per stream: its first escape's slot in esc_value
    esc_value: wp.array  # int64
    group_bad: wp.array  # int32 per group: 1 where the escape section is damaged


def decode_escapes(
    content: wp.array, sym_start: wp.array, sym_len: wp.array, group_escapes: wp.array, group_end: wp.array,
    group_stream: wp.array, group_streams: wp.array, streams: int, groups: int, symbols: int,
    alloc: Callable[[str, type, int], wp.array] | None = None, serial: bool | None = None,
    launch: Launcher = plain_launch,
) -> SymbolArrays:
    """Count, number and decode every escape of a batch of ``streams`` streams (``symbols``
    bytes in all) in ``groups`` groups; arrays may be longer. On a GPU three launches and a
    scan, on the CPU :data:`serial_escapes_kernel` (``serial`` chooses; the two give the same
    slots). ``alloc(name, dtype, rows)`` gives scratch arrays (default: new ones); ``launch``:
    ``kernels.launch.launch`` or a ``kernels.launch.LaunchCache``'s."""
    dev = content.device
    alloc = alloc or (lambda name, dtype, rows: wp.empty(rows, dtype=dtype, device=dev))
    esc_start, group_bad = alloc("esc_start", wp.int32, streams), alloc("group_bad", wp.int32, groups)
    if dev.is_cpu if serial is None else serial:
        esc_value = alloc("esc_value", wp.int64, max(symbols, 1))
        if groups:
            launch(serial_escapes_kernel, dim=1,
                      inputs=[content, sym_start, sym_len, group_escapes, group_end, group_stream, group_streams, groups],
                      outputs=[esc_start, esc_value, group_bad], device=dev)
        return SymbolArrays(content, sym_start, esc_start, esc_value, group_bad)
    esc_count = alloc("esc_count", wp.int32, streams)
    total = 0
    if streams:
        wp.launch(count_escapes_kernel, dim=streams, inputs=[content, sym_start, sym_len], outputs=[esc_count], device=dev)
        wp.utils.array_scan(esc_count[:streams], esc_start[:streams], inclusive=False)
        total = int(esc_start[streams - 1 : streams].numpy()[0]) + int(esc_count[streams - 1 : streams].numpy()[0])
    esc_value = alloc("esc_value", wp.int64, max(total, 1))
    if groups:
        wp.launch(
            decode_escapes_kernel, dim=groups,
            inputs=[content, group_escapes, group_end, group_stream, group_streams, esc_start, esc_count],
            outputs=[esc_value, group_bad], device=dev,
        )
    return SymbolArrays(content, sym_start, esc_start, esc_value, group_bad)


def host_layout(sizes: np.ndarray, streams: np.ndarray, symbols: np.ndarray) -> dict[str, np.ndarray]:
    """Host arrays of a batch of groups: ``sizes`` (bytes of each group's frame), ``streams``
    (its stream count), ``symbols`` (symbols a stream, per group). Streams in frame order."""
    g_off = np.zeros(len(sizes), np.int64)
    np.cumsum(sizes[:-1], out=g_off[1:])
    g_stream = np.zeros(len(sizes), np.int64)
    np.cumsum(streams[:-1], out=g_stream[1:])
    s_group = np.repeat(np.arange(len(sizes)), streams)
    s_rank = np.arange(int(streams.sum())) - g_stream[s_group]
    if g_off.size and g_off[-1] + sizes[-1] > np.iinfo(np.int32).max:
        raise ValueError("batch too large: its zstd frames exceed int32 indexing; decode fewer clips at once")
    return {
        "sym_start": (g_off[s_group] + s_rank * symbols[s_group]).astype(np.int32),
        "sym_len": symbols[s_group].astype(np.int32),
        "group_escapes": (g_off + streams * symbols).astype(np.int32),
        "group_end": (g_off + sizes).astype(np.int32),
        "group_stream": g_stream.astype(np.int32),
        "group_streams": streams.astype(np.int32),
    }
