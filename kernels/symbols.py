"""The zstd stream coder's symbols to residuals on a device: the device half of its decode.

The coder (``codec.entropy.ZstdStreamCoder``, whose numpy ``decode`` is the reference) stores
each group of streams as one zstd frame holding ``main`` (one byte a value,
``min(zigzag(v), ESC)``, stream after stream) and then an escape section (``LEB128(zigzag(v) -
ESC)`` for every ``ESC`` byte of ``main``, in order). zstd runs on the host; these kernels turn
the decompressed frames into int64 residuals in the decoder's stream buffer, so only about one
byte a value crosses the bus:

1. :data:`count_escapes_kernel` — one thread per stream counts its escape bytes;
2. an exclusive scan of the counts numbers every escape of the batch (streams in frame order);
3. :data:`decode_escapes_kernel` — one thread per group decodes its LEB128 section into those
   slots, checking what the numpy decoder checks (count, canonical form, width, no trailing
   bytes) and flagging a damaged group instead of raising;
4. :data:`expand_kernel` — one thread per stream writes its first value and residuals into the
   stream buffer (``kernels.reconstruct``'s layout: position 0 the first value, then one
   residual a frame), reading each escape's value from its slot.

Flat layout: ``content`` uint8 holds every frame's bytes back to back. Per stream (in frame
order): ``sym_start``/``sym_len`` its symbols in ``content``, ``out_start``/``out_len`` its rows
in the stream buffer (``out_len`` may stop short of ``sym_len + 1``: only the frames needed),
``first``. Per group: ``group_escapes``/``group_end`` the escape section in ``content``,
``group_stream``/``group_streams`` its streams.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

__all__ = [
    "ESC",
    "SymbolBatch",
    "count_escapes_kernel",
    "decode_escapes_kernel",
    "expand_kernel",
    "expand_symbols",
]

#: escape byte of the zstd coder's ``main`` section (a format constant, shared with codec.entropy)
ESC = 255
_ESC = wp.constant(wp.uint8(ESC))
_MAX_VARINT = 10  # LEB128 bytes of a 64-bit value


@wp.func
def _unzigzag(u: wp.uint64) -> wp.int64:
    return wp.int64(u >> wp.uint64(1)) ^ (wp.int64(0) - wp.int64(u & wp.uint64(1)))


@wp.kernel(enable_backward=False)
def count_escapes_kernel(
    content: wp.array(dtype=wp.uint8),
    sym_start: wp.array(dtype=wp.int32),
    sym_len: wp.array(dtype=wp.int32),
    # outputs
    esc_count: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    start = sym_start[i]
    n = int(0)
    for k in range(sym_len[i]):
        if content[start + k] == _ESC:
            n += 1
    esc_count[i] = n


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
    g = wp.tid()
    pos = group_escapes[g]
    end = group_end[g]
    first = group_stream[g]
    expected = int(0)
    for s in range(group_streams[g]):
        expected += esc_count[first + s]
    base = esc_start[first]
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
    group_bad[g] = bad


@wp.kernel(enable_backward=False)
def expand_kernel(
    content: wp.array(dtype=wp.uint8),
    sym_start: wp.array(dtype=wp.int32),
    out_start: wp.array(dtype=wp.int32),
    out_len: wp.array(dtype=wp.int32),
    first: wp.array(dtype=wp.int64),
    esc_start: wp.array(dtype=wp.int32),
    esc_value: wp.array(dtype=wp.int64),
    # outputs
    q: wp.array(dtype=wp.int64),
):
    i = wp.tid()
    out = out_start[i]
    n_out = out_len[i]
    if n_out > 0:
        q[out] = first[i]
    start = sym_start[i] - 1
    cursor = esc_start[i]
    for n in range(1, n_out):
        b = content[start + n]
        r = wp.int64(0)
        if b == _ESC:
            r = esc_value[cursor]  # left unset only in a group flagged as damaged
            cursor += 1
        else:
            r = _unzigzag(wp.uint64(b))
        q[out + n] = r


@dataclass(frozen=True, eq=False)
class SymbolBatch:
    """Host arrays of a batch of zstd frames (see the module docstring), ready to upload."""

    content: np.ndarray  # uint8
    sym_start: np.ndarray  # int32 per stream
    sym_len: np.ndarray
    out_start: np.ndarray
    out_len: np.ndarray
    first: np.ndarray  # int64 per stream
    group_escapes: np.ndarray  # int32 per group
    group_end: np.ndarray
    group_stream: np.ndarray
    group_streams: np.ndarray

    @property
    def num_streams(self) -> int:
        return len(self.sym_start)

    @property
    def num_groups(self) -> int:
        return len(self.group_end)



def expand_symbols(batch: SymbolBatch, q: wp.array) -> wp.array:
    """Write every stream of ``batch`` into the stream buffer ``q`` (on its device); returns
    int32 ``group_bad`` (1 where a group's escape section is damaged), still on the device."""
    dev = q.device

    def up(a: np.ndarray, dtype) -> wp.array:
        return wp.array(np.ascontiguousarray(a), dtype=dtype, device=dev)

    content = up(batch.content, wp.uint8)
    sym_start, sym_len = up(batch.sym_start, wp.int32), up(batch.sym_len, wp.int32)
    esc_count = wp.empty(batch.num_streams, dtype=wp.int32, device=dev)
    esc_start = wp.empty(batch.num_streams, dtype=wp.int32, device=dev)
    group_bad = wp.zeros(batch.num_groups, dtype=wp.int32, device=dev)
    if batch.num_streams == 0:
        return group_bad
    wp.launch(count_escapes_kernel, dim=batch.num_streams, inputs=[content, sym_start, sym_len],
              outputs=[esc_count], device=dev)
    wp.utils.array_scan(esc_count, esc_start, inclusive=False)
    last = batch.num_streams - 1
    total = int(esc_start[last:].numpy()[0]) + int(esc_count[last:].numpy()[0])  # two 4-byte reads
    esc_value = wp.empty(max(total, 1), dtype=wp.int64, device=dev)
    if batch.num_groups:
        wp.launch(
            decode_escapes_kernel, dim=batch.num_groups,
            inputs=[content, up(batch.group_escapes, wp.int32), up(batch.group_end, wp.int32),
                    up(batch.group_stream, wp.int32), up(batch.group_streams, wp.int32), esc_start, esc_count],
            outputs=[esc_value, group_bad], device=dev,
        )
    wp.launch(
        expand_kernel, dim=batch.num_streams,
        inputs=[content, sym_start, up(batch.out_start, wp.int32), up(batch.out_len, wp.int32),
                up(batch.first, wp.int64), esc_start, esc_value],
        outputs=[q], device=dev,
    )
    return group_bad
