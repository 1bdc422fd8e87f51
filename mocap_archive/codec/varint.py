"""The one LEB128 varint and zigzag of the codec (container headers and stream coders), and
its one packing of 2-bit values (zstd stream groups, FIXED value kinds).

LEB128: 7 bits a byte, low bits first, the high bit set on every byte but the last; at most
10 bytes for a uint64. Zigzag maps signed integers to unsigned ones, small magnitudes to small
codes (0, -1, 1, -2, ... -> 0, 1, 2, 3, ...). Everything is vectorised over numpy arrays, and
decoding refuses what an encoder never writes (truncation, non-canonical or oversized
values), so damaged bytes raise :class:`CorruptClipError` instead of decoding to garbage.
"""

from __future__ import annotations

import numpy as np

from mocap_archive.errors import CorruptClipError

__all__ = ["MAX_BYTES", "zigzag", "unzigzag", "encode", "encode_uint", "size", "decode", "read_uint", "read_ints", "pack2", "unpack2"]

MAX_BYTES = 10  # LEB128 bytes of a 64-bit value


def zigzag(x: np.ndarray) -> np.ndarray:
    """int64 -> uint64 (0, -1, 1, -2 -> 0, 1, 2, 3)."""
    x = np.asarray(x, np.int64)
    return ((x << 1) ^ (x >> 63)).view(np.uint64)


def unzigzag(u: np.ndarray) -> np.ndarray:
    """Inverse of :func:`zigzag`."""
    u = np.asarray(u, np.uint64)
    return (u >> np.uint64(1)).view(np.int64) ^ -(u & np.uint64(1)).view(np.int64)


#: the smallest value of each length past one byte, and each byte's shift
_LENGTH_STEPS = np.array([1 << (7 * k) for k in range(1, MAX_BYTES)], np.uint64)
_SHIFTS = np.arange(0, 7 * MAX_BYTES, 7, dtype=np.uint64)
_BYTE_POS = np.arange(MAX_BYTES)


def encode(values: np.ndarray) -> bytes:
    """LEB128 of unsigned values, back to back: every value's bytes as one row of a
    ``(n, longest)`` table, in a fixed handful of numpy calls (a header writes a few short
    arrays a clip, where the per-call cost is what counts)."""
    v = np.asarray(values, np.uint64).reshape(-1)
    if v.size == 0:
        return b""
    extra = np.searchsorted(_LENGTH_STEPS, v, side="right")  # bytes after the first
    top = int(extra.max())
    if top == 0:
        return v.astype(np.uint8).tobytes()
    pos = _BYTE_POS[: top + 1]
    table = (v[:, None] >> _SHIFTS[: top + 1]) & np.uint64(0x7F)
    table |= np.where(pos < extra[:, None], np.uint64(0x80), np.uint64(0))
    return table[pos <= extra[:, None]].astype(np.uint8).tobytes()


def encode_uint(value: int) -> bytes:
    """:func:`encode` of one value, in Python (a numpy call costs more than a short varint)."""
    if not 0 <= value < 1 << 64:
        raise ValueError(f"{value} is not a uint64")
    out = bytearray()
    while value >= 0x80:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _ends(buf: np.ndarray, count: int, what: str) -> np.ndarray:
    """Positions of the last bytes of the first ``count > 0`` varints of uint8 ``buf``."""
    ends = np.flatnonzero(buf[: count * MAX_BYTES] < 0x80)[:count]
    if ends.size < count:
        raise CorruptClipError(f"{what} is truncated")
    return ends


def size(buf: np.ndarray, count: int, what: str) -> int:
    """Bytes the first ``count`` varints of uint8 ``buf`` take (their values left unread)."""
    return int(_ends(buf, count, what)[-1]) + 1 if count else 0


def decode(buf: np.ndarray, count: int, what: str) -> tuple[np.ndarray, int]:
    """The first ``count`` LEB128 values of uint8 ``buf`` and the bytes they took; damaged or
    missing values raise :class:`CorruptClipError` naming ``what`` was being read."""
    if count == 0:
        return np.zeros(0, np.uint64), 0
    ends = _ends(buf, count, what)
    n = int(ends[-1]) + 1
    if n == count:  # every value one byte (always canonical)
        return buf[:n].astype(np.uint64), n
    starts = np.empty(count, np.int64)
    starts[0] = 0
    starts[1:] = ends[:-1] + 1
    glen = ends - starts + 1
    last = buf[ends]
    if glen.max() > MAX_BYTES or np.any((glen == MAX_BYTES) & (last > 1)) or np.any((glen > 1) & (last == 0)):
        raise CorruptClipError(f"{what} holds a malformed varint")
    shift = (np.arange(n) - np.repeat(starts, glen)).astype(np.uint64) * np.uint64(7)
    parts = (buf[:n].astype(np.uint64) & np.uint64(0x7F)) << shift
    return np.bitwise_or.reduceat(parts, starts), n


def read_ints(data: bytes | memoryview, pos: int, count: int, what: str) -> tuple[list[int], int]:
    """``count`` zigzag LEB128 values at ``pos`` as Python ints, read in Python (for a few tens:
    fewer calls than :func:`decode`); returns (values, next position)."""
    out = []
    n = len(data)
    for _ in range(count):
        if pos < n and data[pos] < 0x80:  # one byte: most header values
            u = data[pos]
            pos += 1
        else:
            u, pos = read_uint(data, pos, what)
        out.append((u >> 1) ^ -(u & 1))
    return out, pos


def read_uint(data: bytes | memoryview, pos: int, what: str) -> tuple[int, int]:
    """One LEB128 value at ``pos``, read in Python (a numpy call costs more than a short
    varint); returns (value, next position)."""
    n = len(data)
    if pos < n and data[pos] < 0x80:
        return data[pos], pos + 1
    value = 0
    for i in range(MAX_BYTES):
        if pos + i >= n:
            raise CorruptClipError(f"{what} is truncated")
        b = data[pos + i]
        value |= (b & 0x7F) << (7 * i)
        if b < 0x80:
            if i and b == 0 or i == MAX_BYTES - 1 and b > 1:
                raise CorruptClipError(f"{what} holds a malformed varint")
            return value, pos + i + 1
    raise CorruptClipError(f"{what} holds a malformed varint")


def pack2(values: np.ndarray) -> bytes:
    """Values 0..3, four to a byte, value ``i`` in bits ``2 * (i % 4)``; the last byte zero-padded."""
    v = np.asarray(values, np.uint8).reshape(-1)
    g = np.zeros(-(-v.size // 4) * 4, np.uint8)
    g[: v.size] = v
    g = g.reshape(-1, 4)
    return (g[:, 0] | g[:, 1] << 2 | g[:, 2] << 4 | g[:, 3] << 6).astype(np.uint8).tobytes()


#: the four 2-bit values of every byte (one table lookup a header, not four shifts and a stack)
_UNPACK2 = (np.arange(256, dtype=np.uint8)[:, None] >> np.array([0, 2, 4, 6], np.uint8)) & np.uint8(3)


def unpack2(data: bytes, count: int, what: str) -> np.ndarray:
    """uint8 ``(count,)``: the inverse of :func:`pack2` over all of ``data``; nonzero padding
    raises :class:`CorruptClipError` naming ``what`` was being read."""
    g = _UNPACK2[np.frombuffer(data, np.uint8)].reshape(-1)
    if g[count:].any():
        raise CorruptClipError(f"nonzero padding in the {what}")
    return g[:count]
