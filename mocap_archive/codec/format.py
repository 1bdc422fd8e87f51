"""The coded-clip container: magic, version, header, payload, checksum.

Byte layout (little endian), versions 4 and 5::

    magic "MCAC" | u8 version | u8 coder id | u8 representation id | u8 flags
    varint frames | varint header bytes | varint payload bytes
    header  (zstd frame without its magic: modes, fixed values, steps, predictors, first values, extras)
    payload (the entropy coder's bytes of the residual streams)
    u32 CRC-32 of everything before it

Versions 1-3 have the same first five bytes, then ``u8 reserved | u32 frames | u32 header
bytes | u32 payload bytes``, a header zstd frame with its 4-byte magic, and an 8-byte
blake2b digest. (An archive's index keeps a 16-byte blake2b of every clip's bytes besides.) A reader decodes
every version up to its own and refuses newer ones (the version byte stays at offset 4).

Untrusted bytes are checked (lengths, checksum) before anything is decoded, so a damaged clip
raises :class:`CorruptClipError` instead of turning into wrong motion.

Versions (the header body's layout): 1 stored FIXED channel values as float64 and two-angle
poles as 3 float32s; 2 stores each FIXED value as its prediction, its shortest decimal or its
float64 (:func:`write_fixed`: the same values in fewer bytes) and each pole as a 2-byte
octahedral code (:func:`encode_poles`); 3 (:data:`SEGMENTS_VERSION`, written only for clips cut
into seekable segments, ``codec.segments``) writes every segment's predictor ids and first
integers, with the segment length and payload lengths, where version 2 has the clip's
(:func:`write_segments`), the payload then being the segments' payloads one after the other;
4 is version 2's body, or version 3's where flag :data:`SEGMENTED`
is set, in the smaller framing above: varint lengths, a magicless header frame and a 4-byte
digest, 12-13 bytes a clip (0.2 % of the dev corpus; the zstd coder's payload frames dropped
their magic at the same time, as coder id 5); 5 (:data:`FORMAT_VERSION`, :data:`ACCEL_VERSION`)
is version 4 whose streams may also name the ``accel`` and ``half-accel`` predictors
(``mocap_archive.ids``), so that a reader of version 4 refuses such clips as newer; the encoder
writes version 5 only for clips that name them.
"""

from __future__ import annotations

import hashlib
import struct
import threading
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import zstandard

from mocap_archive.codec import varint
from mocap_archive.errors import CorruptClipError, FormatVersionError
from mocap_archive.ids import ACCEL, HALF_ACCEL, PREDICTOR_IDS, REPRESENTATION_IDS

__all__ = [
    "MAX_CLIP_VALUES",
    "MAGIC",
    "FORMAT_VERSION",
    "ACCEL_VERSION",
    "ACCEL_PREDICTORS",
    "oldest_version",
    "REPRESENTATION_IDS",
    "PREDICTOR_IDS",
    "Container",
    "pack_container",
    "unpack_container",
    "ByteWriter",
    "ByteReader",
    "write_fixed",
    "read_fixed",
    "fixed_size",
    "encode_poles",
    "decode_poles",
    "encode_step",
    "decode_step",
    "SEGMENTS_VERSION",
    "write_segments",
    "read_segments",
]

#: values a clip may hold, frames x max(channels or streams, joints): 2^26, about 50 minutes of a
#: 60-joint skeleton at 120 Hz. A damaged (or crafted) header claiming more is refused before
#: the decoder allocates anything (a ctx payload of all-zero streams is a few bytes whatever the
#: frame count), and the encoder refuses longer clips, so every archive it writes decodes.
MAX_CLIP_VALUES = 1 << 26

MAGIC = b"MCAC"
FORMAT_VERSION = 5
#: the first version whose streams may name the ``accel`` and ``half-accel`` predictors
ACCEL_VERSION = 5
#: the predictor ids that came with :data:`ACCEL_VERSION`
ACCEL_PREDICTORS = (ACCEL, HALF_ACCEL)
#: the first version whose clips may be cut into segments (version 3: always; 4: by its flag)
SEGMENTS_VERSION = 3
#: version 4's flag bits: the header body holds segments (version 3's layout of that part)
SEGMENTED = 1
_FIXED = struct.Struct("<4sBBBBIII")  # versions 1-3
_HEAD = struct.Struct("<4sBBBB")  # version 4, before its varint lengths
#: digest bytes: version 4's CRC-32 (a fourth of blake2b's time, which hashing every payload
#: on the host made a tenth of a clip's header work), versions 1-3's 8-byte blake2b
_CHECK, _OLD_CHECK = 4, 8
_MAX_HEADER_BYTES = 1 << 28  # far above any real header (a few bytes per stream)


_contexts = threading.local()  # zstd contexts are not thread-safe: one set per thread


def _frame_format(version: int) -> int:
    """The header's zstd frame format: without its magic from version 4, with it before."""
    return zstandard.FORMAT_ZSTD1_MAGICLESS if version >= 4 else zstandard.FORMAT_ZSTD1


def _zstd(fmt: int) -> tuple[zstandard.ZstdCompressor, zstandard.ZstdDecompressor]:
    """This thread's header compressor and decompressor for frames of format ``fmt``."""
    pairs = _contexts.__dict__.setdefault("pairs", {})
    if fmt not in pairs:
        params = zstandard.ZstdCompressionParameters.from_level(19, format=fmt, write_content_size=True)
        pairs[fmt] = (zstandard.ZstdCompressor(compression_params=params), zstandard.ZstdDecompressor(format=fmt))
    return pairs[fmt]


def _checksum(data: bytes | memoryview, version: int) -> bytes:
    if version >= 4:
        return zlib.crc32(data).to_bytes(_CHECK, "little")
    return hashlib.blake2b(data, digest_size=_OLD_CHECK).digest()


_ACCEL_IDS = np.isin(np.arange(256), ACCEL_PREDICTORS)  # bool (256,) by predictor id: a lookup, not np.isin a segment


def oldest_version(predictor_ids: Sequence[np.ndarray]) -> int:
    """The oldest container version that holds a clip whose segments name these predictor ids,
    so that older readers decode every clip they can: :data:`ACCEL_VERSION` only for
    :data:`ACCEL_PREDICTORS`."""
    newer = any(_ACCEL_IDS[ids].any() for ids in predictor_ids)
    return ACCEL_VERSION if newer else ACCEL_VERSION - 1


@dataclass
class Container:
    coder_id: int
    representation_id: int
    frames: int
    header: bytes  # uncompressed header body
    payload: bytes
    version: int = FORMAT_VERSION  # of the layout (a reader's: what it read)
    segmented: bool = False  # the header body holds segments (version 3 always, 4 by its flag)


def pack_container(c: Container) -> bytes:
    """The container's bytes; versions before :data:`FORMAT_VERSION` only for tests of old data."""
    if c.version >= 4:
        head = _HEAD.pack(MAGIC, c.version, c.coder_id, c.representation_id, SEGMENTED if c.segmented else 0)
        header = _zstd(_frame_format(c.version))[0].compress(c.header)
        lengths = b"".join(varint.encode_uint(v) for v in (c.frames, len(header), len(c.payload)))
        body = head + lengths + header + c.payload
    else:
        if c.segmented != (c.version == SEGMENTS_VERSION):
            raise ValueError(f"a version {c.version} container is {'' if c.version == 3 else 'never '}segmented")
        header = _zstd(_frame_format(c.version))[0].compress(c.header)
        body = _FIXED.pack(
            MAGIC, c.version, c.coder_id, c.representation_id, 0, c.frames, len(header), len(c.payload)
        ) + header + c.payload
    return body + _checksum(body, c.version)


def unpack_container(data: bytes, *, checked: bool = False) -> Container:
    """Check and split a container. ``checked``: the caller has verified these exact bytes
    against a stronger digest (an archive index's 16-byte blake2b), so the container's own
    digest is not computed again (it was the most costly step of reading a header)."""
    if len(data) < _HEAD.size + 3 + _CHECK:
        raise CorruptClipError(f"coded clip too short ({len(data)} bytes)")
    magic, version, coder_id, rep_id, flags = _HEAD.unpack_from(data)
    if magic != MAGIC:
        raise CorruptClipError("not a coded clip (bad magic)")
    if version > FORMAT_VERSION:
        raise FormatVersionError(f"clip format version {version} is newer than this reader ({FORMAT_VERSION})")
    if version >= 4:
        if flags & ~SEGMENTED:
            raise CorruptClipError(f"unknown container flags {flags:#x}")
        pos = _HEAD.size
        frames, pos = varint.read_uint(data, pos, "coded clip lengths")
        hlen, pos = varint.read_uint(data, pos, "coded clip lengths")
        plen, pos = varint.read_uint(data, pos, "coded clip lengths")
        segmented = bool(flags & SEGMENTED)
    elif len(data) < _FIXED.size + _OLD_CHECK:
        raise CorruptClipError(f"coded clip too short ({len(data)} bytes)")
    else:
        _, _, _, _, _, frames, hlen, plen = _FIXED.unpack_from(data)
        pos, segmented = _FIXED.size, version == SEGMENTS_VERSION
    end = pos + hlen + plen
    check = _CHECK if version >= 4 else _OLD_CHECK
    if end + check != len(data):
        raise CorruptClipError(f"coded clip length {len(data)} does not match its header ({end + check})")
    view = memoryview(data)
    if not checked and _checksum(view[:end], version) != bytes(view[end:]):
        raise CorruptClipError("coded clip checksum mismatch")
    raw = bytes(view[pos : pos + hlen])
    fmt = _frame_format(version)
    try:
        # the frame declares its size: refuse an absurd one instead of trying to allocate it
        if zstandard.get_frame_parameters(raw, format=fmt).content_size > _MAX_HEADER_BYTES:
            raise CorruptClipError("coded clip header declares an impossible size")
        header = _zstd(fmt)[1].decompress(raw, max_output_size=_MAX_HEADER_BYTES)
    except (zstandard.ZstdError, MemoryError) as exc:
        raise CorruptClipError(f"coded clip header does not decompress: {exc}") from None
    return Container(coder_id, rep_id, frames, header, bytes(view[pos + hlen : end]), version, segmented)


# ---- header body primitives -------------------------------------------------------------


class ByteWriter:
    """Appends varints, strings and numpy arrays; the reader mirrors each call."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []

    def uint(self, v: int) -> None:
        self._parts.append(varint.encode_uint(int(v)))

    def ints(self, values: np.ndarray) -> None:
        """Signed integers as zigzag LEB128 varints (count not stored)."""
        self._parts.append(varint.encode(varint.zigzag(values)))

    def uints(self, values: np.ndarray) -> None:
        """Unsigned integers as LEB128 varints (count not stored)."""
        self._parts.append(varint.encode(np.asarray(values, np.uint64)))

    def text(self, s: str) -> None:
        b = s.encode("utf-8")
        self.uint(len(b))
        self._parts.append(b)

    def array(self, a: np.ndarray, dtype: str) -> None:
        """Raw little-endian array of a known length (the reader is told the count)."""
        self._parts.append(np.ascontiguousarray(a, dtype=dtype).tobytes())

    def bytes(self, data: bytes) -> None:
        """Bytes as they are (the reader is told the count)."""
        self._parts.append(data)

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

    def small_uints(self, count: int) -> list[int]:
        """``count`` unsigned varints as Python ints, read in Python (for a few values)."""
        out = []
        for _ in range(count):
            out.append(self.uint())
        return out

    def small_ints(self, count: int) -> list[int]:
        """:meth:`ints` as Python ints, read in Python: cheaper for a few tens of values."""
        values, self._pos = varint.read_ints(self._data, self._pos, count, "coded clip header")
        return values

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

    def bytes(self, count: int) -> bytes:
        """The next ``count`` bytes as they are."""
        return self._take(count)

    def peek(self, count: int) -> bytes:
        """The next ``count`` bytes, left unread."""
        if count < 0 or self._pos + count > len(self._data):
            raise CorruptClipError("coded clip header is truncated")
        return self._data[self._pos : self._pos + count]

    def varints_size(self, count: int, offset: int = 0) -> int:
        """Bytes that ``count`` varints take from ``offset`` bytes past the position (left unread)."""
        return varint.size(self._buf[self._pos + offset :], count, "coded clip header")

    def done(self) -> None:
        if self._pos != len(self._data):
            raise CorruptClipError(f"coded clip header has {len(self._data) - self._pos} trailing bytes")

    def _take(self, n: int) -> bytes:
        if n < 0 or self._pos + n > len(self._data):
            raise CorruptClipError("coded clip header is truncated")
        out = self._data[self._pos : self._pos + n]
        self._pos += n
        return out



# ---- FIXED channel values (version 2) ------------------------------------------------------

# a value's kind, 2 bits each (varint.pack2)
_AS_PREDICTED, _DECIMAL, _FLOAT64 = 0, 1, 2


def write_fixed(w: ByteWriter, values: np.ndarray, predicted: np.ndarray) -> None:
    """FIXED channel values, exactly: each one is its prediction (bit for bit: the joint's
    OFFSET component for a position channel, 0.0 for a rotation), or the shortest decimal that
    reads back to it (``repr``: a zigzag-varint mantissa, then its power of ten as one signed
    byte), or else its 8 bytes. BVH files write such values as short decimals, most of them 0
    or the offset: 8 bytes each in version 1."""
    vals = np.asarray(values, np.float64).reshape(-1)
    w.bytes(_fixed_section(vals.tobytes(), np.asarray(predicted, np.float64).reshape(-1).tobytes()))


@lru_cache(maxsize=1 << 10)
def _fixed_section(values: bytes, predicted: bytes) -> bytes:
    """:func:`write_fixed`'s bytes of float64 ``values`` against ``predicted``, kept by both: the
    clips of one rig repeat them, and finding the decimals is a Python loop a value."""
    vals = np.frombuffer(values, np.float64)
    bits = vals.view(np.int64)
    same = bits == np.frombuffer(predicted, np.int64)
    kinds = np.where(same, _AS_PREDICTED, _FLOAT64).astype(np.uint8)
    mantissas, exponents = [], []
    for i in np.flatnonzero(~same).tolist():
        parts = _decimal(int(bits[i]))
        if parts is not None:
            kinds[i] = _DECIMAL
            mantissas.append(parts[0])
            exponents.append(parts[1])
    w = ByteWriter()
    w.bytes(varint.pack2(kinds))
    w.ints(np.array(mantissas, np.int64))
    w.array(np.array(exponents, np.int8), "i1")
    w.array(vals[kinds == _FLOAT64], "<f8")
    return w.getvalue()


def fixed_size(r: ByteReader, count: int) -> int:
    """Bytes that :func:`read_fixed` of ``count`` values would read at the reader's position
    (left unread): the decoder keeps the values of the sections it has seen by their bytes, as
    clips of one rig mostly share them, and reading them is a Python loop a value."""
    head = -(-count // 4)
    decimals, floats = _kind_counts(r.peek(head), count)
    return head + r.varints_size(decimals, head) + decimals + 8 * floats


@lru_cache(maxsize=1 << 12)
def _kind_counts(packed: bytes, count: int) -> tuple[int, int]:
    """(DECIMAL, FLOAT64) values among ``count`` packed FIXED kinds; damaged kinds raise."""
    kinds = _fixed_kinds(packed, count).tolist()
    return kinds.count(_DECIMAL), kinds.count(_FLOAT64)


def _fixed_kinds(packed: bytes, count: int) -> np.ndarray:
    """The ``count`` kinds of a FIXED section's packed bytes; damaged kinds or padding raise."""
    kinds = varint.unpack2(packed, count, "FIXED value kinds of the coded clip header")
    if kinds.max(initial=0) > _FLOAT64:
        raise CorruptClipError("bad FIXED value kinds in the coded clip header")
    return kinds


def read_fixed(r: ByteReader, predicted: np.ndarray) -> np.ndarray:
    """Inverse of :func:`write_fixed` (``predicted`` as written). The values go through Python
    lists: a clip has tens of FIXED values, where numpy's cost a call would double the parse."""
    pred = np.asarray(predicted, np.float64).reshape(-1)
    n = pred.size
    kinds = _fixed_kinds(r.bytes(-(-n // 4)), n).tolist()
    decimals, floats = kinds.count(_DECIMAL), kinds.count(_FLOAT64)
    if not decimals and not floats:
        return pred.copy()
    parts = iter(zip(r.small_ints(decimals), r.array(decimals, "i1").tolist()))
    raw = iter(r.array(floats, "<f8").tolist())
    out = pred.tolist()
    for i, kind in enumerate(kinds):
        if kind == _DECIMAL:
            m, e = next(parts)
            out[i] = float(f"{m}e{e}")
        elif kind == _FLOAT64:
            out[i] = next(raw)
    return np.array(out, np.float64)


@lru_cache(maxsize=1 << 14)
def _decimal(bits: int) -> tuple[int, int] | None:
    """``(m, e)`` with ``float(f"{m}e{e}")`` bit-identical to the float64 of int64 ``bits``, from
    its shortest repr; None where none fits (not finite, -0.0, a power of ten outside a signed
    byte). Keyed by the bits, not the float (0.0 == -0.0), and cached: a batch's clips share
    skeletons, so the same values recur clip after clip."""
    x = float(np.int64(bits).view(np.float64))
    text = repr(x)
    if text in ("-0.0", "nan", "inf", "-inf"):
        return None
    digits, _, power = text.partition("e")
    whole, _, frac = digits.partition(".")
    frac = frac.rstrip("0")
    m, e = int(whole + frac), int(power or 0) - len(frac)
    while m and m % 10 == 0:
        m //= 10
        e += 1
    if not -128 <= e <= 127 or m.bit_length() > 62 or float(f"{m}e{e}") != x:
        return None
    return m, e


# ---- seekable segments (version 3) ------------------------------------------------------------


def write_segments(
    w: ByteWriter, length: int, ids: list[np.ndarray], firsts: list[np.ndarray], payloads: list[bytes]
) -> None:
    """A cut clip's predictor ids and first integers, in place of an uncut one's: the segment
    length, every segment's predictor ids, every segment's first integers (the first segment's
    as they are, the others' as differences from the previous segment's: a key frame is near
    the one before it in quiet streams) in one varint run, and the payload lengths of all
    segments but the last."""
    w.uint(length)
    w.array(np.concatenate(ids), "u1")
    keys = np.stack(firsts)
    keys[1:] -= np.stack(firsts[:-1])
    w.ints(keys.ravel())
    w.uints(np.array([len(p) for p in payloads[:-1]], np.uint64))


def read_segments(
    r: ByteReader, frames: int, streams: int, payload_bytes: int
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`write_segments`: (segment length, predictor ids ``(n, S)`` and first
    integers ``(n, S)`` of all ``n`` segments, payload offsets ``(n + 1,)``)."""
    length = r.uint()
    if not 1 <= length < frames:
        raise CorruptClipError(f"bad segment length {length} for a clip of {frames} frames")
    n = -(-frames // length)
    ids = r.array(n * streams, "u1").reshape(n, streams)
    firsts = r.ints(n * streams).reshape(n, streams)
    np.cumsum(firsts, axis=0, out=firsts)
    sizes = r.small_uints(n - 1)
    if sum(sizes) > payload_bytes:  # Python ints: a damaged length cannot overflow here
        raise CorruptClipError("segment payload lengths exceed the payload")
    ends = np.zeros(n + 1, np.int64)
    np.cumsum(sizes, out=ends[1:n])
    ends[n] = payload_bytes
    return length, ids, firsts, ends


# ---- two-angle poles (version 2): octahedral codes ------------------------------------------


def encode_poles(poles: np.ndarray) -> np.ndarray:
    """uint8 ``(..., 2)`` octahedral codes of nonzero vectors ``(..., 3)``: the sphere folded onto
    a square, 8 bits an axis, within 0.94 degrees of the vector (a pole only has to be a direction
    the link seldom visits; 12 bytes a joint as float32s in version 1, 2 now). The encoder keeps
    the codes it made: :func:`decode_poles` of them is the pole both sides use."""
    v = np.asarray(poles, np.float64)
    v = v / np.abs(v).sum(axis=-1, keepdims=True)
    x, y = _unfold(v[..., 0], v[..., 1], v[..., 2])
    return np.stack([np.rint((x + 1.0) * 127.5), np.rint((y + 1.0) * 127.5)], axis=-1).astype(np.uint8)


def decode_poles(codes: np.ndarray) -> np.ndarray:
    """float64 unit vectors ``(..., 3)`` of octahedral codes ``(..., 2)`` (every code is one)."""
    c = np.asarray(codes, np.float64)
    x, y = c[..., 0] / 127.5 - 1.0, c[..., 1] / 127.5 - 1.0
    z = 1.0 - np.abs(x) - np.abs(y)
    x, y = _unfold(x, y, z)
    v = np.stack([x, y, z], axis=-1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _unfold(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The octahedral fold of the lower hemisphere (its own inverse)."""
    sx, sy = np.where(x < 0, -1.0, 1.0), np.where(y < 0, -1.0, 1.0)
    lower = z < 0
    return np.where(lower, (1.0 - np.abs(y)) * sx, x), np.where(lower, (1.0 - np.abs(x)) * sy, y)


# ---- step sizes: 1/256-octave log codes, always rounded down (finer is safe) -------------

_STEP_BIAS = 64 * 256


def encode_step(step: np.ndarray) -> np.ndarray:
    """uint16 codes of step sizes, rounded down so a coded step never exceeds the asked one."""
    code = np.floor((np.log2(np.asarray(step, dtype=np.float64)) * 256.0) + _STEP_BIAS)
    return np.clip(code, 0, 65535).astype(np.uint16)


def decode_step(code: np.ndarray) -> np.ndarray:
    return np.exp2((np.asarray(code, dtype=np.float64) - _STEP_BIAS) / 256.0)
