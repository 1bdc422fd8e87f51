"""The coded-clip container: magic, version, header, payload, checksum.

Byte layout (little endian)::

    magic "MCAC" | u8 version | u8 coder id | u8 representation id | u8 reserved
    u32 frames | u32 header bytes | u32 payload bytes
    header  (zstd frame: modes, fixed values, steps, predictors, first values, extras)
    payload (the entropy coder's bytes of the residual streams)
    8-byte blake2b of everything before it

Untrusted bytes are checked (lengths, checksum) before anything is decoded, so a damaged clip
raises :class:`CorruptClipError` instead of turning into wrong motion.
"""

from __future__ import annotations

import hashlib
import struct
import threading
from dataclasses import dataclass

import numpy as np
import zstandard

from mocap_archive.codec import varint
from mocap_archive.errors import CorruptClipError, FormatVersionError
from mocap_archive.ids import PREDICTOR_IDS, REPRESENTATION_IDS

__all__ = [
    "MAX_CLIP_VALUES",
    "MAGIC",
    "FORMAT_VERSION",
    "REPRESENTATION_IDS",
    "PREDICTOR_IDS",
    "Container",
    "pack_container",
    "unpack_container",
    "ByteWriter",
    "ByteReader",
    "encode_step",
    "decode_step",
]

#: values a clip may hold, frames x max(channels or streams, joints): 2^26, about 50 minutes of a
#: 60-joint skeleton at 120 Hz. A damaged (or crafted) header claiming more is refused before
#: the decoder allocates anything (a ctx payload of all-zero streams is a few bytes whatever the
#: frame count), and the encoder refuses longer clips, so every archive it writes decodes.
MAX_CLIP_VALUES = 1 << 26

MAGIC = b"MCAC"
FORMAT_VERSION = 1
_FIXED = struct.Struct("<4sBBBBIII")
_CHECK = 8
_MAX_HEADER_BYTES = 1 << 28  # far above any real header (a few bytes per stream)


_contexts = threading.local()  # zstd contexts are not thread-safe: one pair per thread


def _zstd() -> tuple[zstandard.ZstdCompressor, zstandard.ZstdDecompressor]:
    if not hasattr(_contexts, "pair"):
        _contexts.pair = (zstandard.ZstdCompressor(level=19, write_content_size=True), zstandard.ZstdDecompressor())
    return _contexts.pair


def _checksum(data: bytes | memoryview) -> bytes:
    return hashlib.blake2b(data, digest_size=_CHECK).digest()


@dataclass
class Container:
    coder_id: int
    representation_id: int
    frames: int
    header: bytes  # uncompressed header body
    payload: bytes


def pack_container(c: Container) -> bytes:
    header = _zstd()[0].compress(c.header)
    body = _FIXED.pack(
        MAGIC, FORMAT_VERSION, c.coder_id, c.representation_id, 0, c.frames, len(header), len(c.payload)
    ) + header + c.payload
    return body + _checksum(body)


def unpack_container(data: bytes, *, checked: bool = False) -> Container:
    """Check and split a container. ``checked``: the caller has verified these exact bytes
    against a stronger digest (an archive index's 16-byte blake2b), so the container's own
    8-byte one is not computed again (it is the most costly step of reading a header)."""
    if len(data) < _FIXED.size + _CHECK:
        raise CorruptClipError(f"coded clip too short ({len(data)} bytes)")
    magic, version, coder_id, rep_id, _, frames, hlen, plen = _FIXED.unpack_from(data)
    if magic != MAGIC:
        raise CorruptClipError("not a coded clip (bad magic)")
    if version > FORMAT_VERSION:
        raise FormatVersionError(f"clip format version {version} is newer than this reader ({FORMAT_VERSION})")
    end = _FIXED.size + hlen + plen
    if end + _CHECK != len(data):
        raise CorruptClipError(f"coded clip length {len(data)} does not match its header ({end + _CHECK})")
    view = memoryview(data)
    if not checked and _checksum(view[:end]) != bytes(view[end:]):
        raise CorruptClipError("coded clip checksum mismatch")
    raw = bytes(view[_FIXED.size : _FIXED.size + hlen])
    try:
        # the frame declares its size: refuse an absurd one instead of trying to allocate it
        if zstandard.frame_content_size(raw) > _MAX_HEADER_BYTES:
            raise CorruptClipError("coded clip header declares an impossible size")
        header = _zstd()[1].decompress(raw, max_output_size=_MAX_HEADER_BYTES)
    except (zstandard.ZstdError, MemoryError) as exc:
        raise CorruptClipError(f"coded clip header does not decompress: {exc}") from None
    return Container(coder_id, rep_id, frames, header, bytes(view[_FIXED.size + hlen : end]))


# ---- header body primitives -------------------------------------------------------------


class ByteWriter:
    """Appends varints, strings and numpy arrays; the reader mirrors each call."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []

    def uint(self, v: int) -> None:
        self._parts.append(varint.encode(np.array([v], dtype=np.uint64)))

    def ints(self, values: np.ndarray) -> None:
        """Signed integers as zigzag LEB128 varints (count not stored)."""
        self._parts.append(varint.encode(varint.zigzag(values)))

    def text(self, s: str) -> None:
        b = s.encode("utf-8")
        self.uint(len(b))
        self._parts.append(b)

    def array(self, a: np.ndarray, dtype: str) -> None:
        """Raw little-endian array of a known length (the reader is told the count)."""
        self._parts.append(np.ascontiguousarray(a, dtype=dtype).tobytes())

    def getvalue(self) -> bytes:
        return b"".join(self._parts)


class ByteReader:
    def __init__(self, data: bytes) -> None:
        self._buf = np.frombuffer(data, dtype=np.uint8)
        self._data = data
        self._pos = 0

    def uint(self) -> int:
        value, self._pos = varint.read_uint(self._data, self._pos, "coded clip header")
        return value

    def ints(self, count: int) -> np.ndarray:
        u, n = varint.decode(self._buf[self._pos :], count, "coded clip header")
        self._pos += n
        return varint.unzigzag(u)

    def text(self) -> str:
        n = self.uint()
        raw = self._take(n)
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise CorruptClipError("coded clip header holds invalid text") from None

    def array(self, count: int, dtype: str) -> np.ndarray:
        size = np.dtype(dtype).itemsize * count
        return np.frombuffer(self._take(size), dtype=dtype).copy()

    def done(self) -> None:
        if self._pos != len(self._data):
            raise CorruptClipError(f"coded clip header has {len(self._data) - self._pos} trailing bytes")

    def _take(self, n: int) -> bytes:
        if n < 0 or self._pos + n > len(self._data):
            raise CorruptClipError("coded clip header is truncated")
        out = self._data[self._pos : self._pos + n]
        self._pos += n
        return out



# ---- step sizes: 1/256-octave log codes, always rounded down (finer is safe) -------------

_STEP_BIAS = 64 * 256


def encode_step(step: np.ndarray) -> np.ndarray:
    """uint16 codes of step sizes, rounded down so a coded step never exceeds the asked one."""
    code = np.floor((np.log2(np.asarray(step, dtype=np.float64)) * 256.0) + _STEP_BIAS)
    return np.clip(code, 0, 65535).astype(np.uint16)


def decode_step(code: np.ndarray) -> np.ndarray:
    return np.exp2((np.asarray(code, dtype=np.float64) - _STEP_BIAS) / 256.0)
