"""Entropy coding of a clip's integer residual streams (one int64 stream per channel).

The caller knows every stream's length, so coded bytes never store lengths. Three coders encode:

* :class:`ZstdStreamCoder` (default, id 5): zigzag bytes + LEB128 escapes, a zstd frame
  (without its 4-byte magic) per magnitude group of streams.
* :class:`RansStreamCoder` (id 2): a per-stream discretised Laplace model (1 byte) coded with
  rANS via the optional ``constriction`` package; wins on short clips where zstd cannot
  learn the statistics.
* :class:`CtxStreamCoder` (id 4): the context-modelled adaptive rANS coder of
  :mod:`mocap_archive.kernels.ctxcoder` (Warp kernels, one thread per lane of streams); about
  12 % smaller than zstd-19 on the dev clips, its decode about 1.5x zstd's on one CPU core
  (``benchmarks/results/coder.md``).

and two decode only, so archives of their time still decode: :class:`Ctx1StreamCoder` (id 3,
"ctx1"), the binary range coder that ``ctx`` was up to commit bc0a4c8
(:mod:`mocap_archive.kernels.ctxcoder_v1`), and :class:`Zstd1StreamCoder` (id 1, "zstd1"),
``zstd`` up to container version 4, its frames with their magic. Both ctx formats share
:class:`LaneStreamCoder`'s lanes and batch decode.

:func:`entropy_bits` and :func:`per_stream_entropy_bits` give the order-0 bounds that
benchmarks compare coded sizes against.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
import zstandard

from ..errors import CorruptClipError, SettingsError
from . import varint
from ..ids import ZSTD_ESCAPE as ESC

__all__ = [
    "StreamCoder",
    "ZstdStreamCoder",
    "RansStreamCoder",
    "LaneStreamCoder",
    "CtxStreamCoder",
    "Ctx1StreamCoder",
    "Zstd1StreamCoder",
    "CODER_IDS",
    "DEFAULT_CODER",
    "get_coder",
    "coder_names",
    "check_encoder",
    "coder_from_id",
    "encode",
    "decode",
    "entropy_bits",
    "per_stream_entropy_bits",
]

#: One-byte coder ids stored in the container header. Format constants: never renumber (a coder
#: whose bytes change gets a new id; the old id keeps decoding, as "ctx1" does).
CODER_IDS: dict[str, int] = {"zstd1": 1, "rans": 2, "ctx1": 3, "ctx": 4, "zstd": 5}
DEFAULT_CODER = "zstd"

_ESC = ESC  # zstd coder: byte value that announces an escaped (large) value


@runtime_checkable
class StreamCoder(Protocol):
    """Turns a list of int64 streams into bytes and back (lengths are supplied on decode)."""

    name: str

    def encode(self, streams: Sequence[np.ndarray]) -> bytes: ...

    def encode_columns(self, block: np.ndarray) -> bytes:
        """:meth:`encode` of the columns of a 2-D int64 ``block`` (the encoder's frame-major
        residual rows: column ``i`` is stream ``i``). This default hands over column views;
        a coder that can take the block whole (zstd) saves a pass of numpy calls a stream,
        which hold the GIL that the encoder's coding threads share."""
        return self.encode([block[:, i] for i in range(block.shape[1])])

    def decode(self, data: bytes, lengths: Sequence[int]) -> list[np.ndarray]: ...

    def decode_into(self, data: bytes, out: np.ndarray, length: int) -> None:
        """Decode ``out.shape[0]`` streams of ``length`` values each, writing the first
        ``out.shape[1]`` values of stream ``i`` into row ``i`` of the int64 view ``out`` (the
        decoder's own buffer: no per-stream arrays, no stacking). This default goes through
        :meth:`decode`; coders that subclass the protocol inherit it."""
        for row, values in zip(out, self.decode(data, [length] * out.shape[0])):
            row[:] = values[: out.shape[1]]


# ---------------------------------------------------------------------------- helpers


def _as_streams(streams: Sequence[np.ndarray]) -> list[np.ndarray]:
    out = []
    for s in streams:
        a = np.asarray(s)
        if a.ndim != 1 or a.dtype.kind not in "iu":
            raise SettingsError(f"residual streams must be 1-D integer arrays, got {a.dtype} {a.shape}")
        if a.dtype == np.uint64 and a.size and int(a.max()) > np.iinfo(np.int64).max:
            raise SettingsError("residual values must fit in int64")
        out.append(a.astype(np.int64, copy=False))
    return out


def _check_lengths(lengths: Sequence[int]) -> list[int]:
    ls = [int(n) for n in lengths]
    if any(n < 0 for n in ls):
        raise SettingsError("stream lengths must be >= 0")
    return ls


def _decode_all(buf: np.ndarray, count: int, what: str = "escape section") -> np.ndarray:
    """Exactly ``count`` canonical LEB128 values filling all of ``buf``, else CorruptClipError
    (naming ``what`` it was reading)."""
    values, n = varint.decode(buf, count, what)
    if n != buf.size:
        raise CorruptClipError(f"trailing bytes after the {what}" if count else f"{what} holds unexpected bytes")
    return values


def _split(flat: np.ndarray, lengths: list[int]) -> list[np.ndarray]:
    return np.split(flat, np.cumsum(lengths)[:-1]) if lengths else []


# ---------------------------------------------------------------------------- zstd


def compression_parameters(level: int, frame_format: int, small_values: bool = False) -> zstandard.ZstdCompressionParameters:
    """zstd's parameters for ``level``; for a frame of small values (the stream groups of mean
    byte below 16), where the level looks for 3-byte matches (levels 18-22), matches start at
    4 bytes and the search goes 4 deep at most. There a 3-byte match seldom pays for itself:
    level-19 payloads came out 0.08 % (dev corpus) and 0.13 % (ACL clips) smaller and 1.13-1.15x
    faster to code (``benchmarks/coder.py``). Frames of large values keep 3-byte matches: with 4
    in every frame, the paper's coding (last-frame prediction, no gain search: the first row of
    ``benchmarks/levers.py``) grew 2.7 % on the ACL clips; with 4 in small-value frames only, 0.05 %."""
    p = zstandard.ZstdCompressionParameters.from_level(level)
    min_match, search_log = p.min_match, p.search_log
    if small_values and min_match < 4:
        min_match, search_log = 4, min(search_log, 4)
    return zstandard.ZstdCompressionParameters(
        window_log=p.window_log, chain_log=p.chain_log, hash_log=p.hash_log, search_log=search_log,
        min_match=min_match, target_length=p.target_length, strategy=p.strategy, format=frame_format,
        write_content_size=True)


class ZstdStreamCoder:
    """zstd over zigzag bytes, streams grouped by magnitude. Layout::

        groups   ceil(n/4) bytes: each stream's 2-bit group, stream i in bits 2*(i%4) of byte i//4
        frames   for each group 0..3 holding any value: one magicless zstd frame (with content size) of
                   main     min(zigzag(v), 255) for the group's streams, stream after stream
                   escapes  LEB128(zigzag(v) - 255) for every 255 in ``main``, in order

    A stream's group is set by its mean byte (thresholds 1, 4, 16, i.e. mean |v| about 0.5, 2,
    8); separate frames give each group its own literal statistics. On Laplace streams with
    b in 0.1..20 this coded 4-8 % smaller than one channel-major frame (1 % on 30-value
    streams); a frame-major transpose was 3-8 % larger and sorting streams within one frame
    gained nothing. The frames leave out zstd's 4-byte magic (the container says what they are):
    0.3 % of the dev corpus.
    """

    name = "zstd"
    #: zstd's frame format: without (this coder) or with (:class:`Zstd1StreamCoder`) the magic
    frame_format = zstandard.FORMAT_ZSTD1_MAGICLESS
    _EDGES = np.array([1.0, 4.0, 16.0])

    def __init__(self, level: int = 19) -> None:
        if not 1 <= level <= 22:
            raise SettingsError(f"zstd level must be 1..22, got {level}")
        self.level = level
        self._local = threading.local()  # zstd contexts are not thread-safe: one per thread
        self._estimator: ZstdStreamCoder | None = None

    #: level of :attr:`estimator`: sizes within about 2 % of level 19's ranking, 7x faster
    ESTIMATOR_LEVEL = 3

    @property
    def estimator(self) -> ZstdStreamCoder | None:
        """A cheaper zstd coder whose sizes rank representations as this one's do (the
        encoder's code stage); None at or below its level."""
        if self.level <= self.ESTIMATOR_LEVEL:
            return None
        if self._estimator is None:
            self._estimator = ZstdStreamCoder(self.ESTIMATOR_LEVEL)
        return self._estimator

    def _compressor(self, group: int) -> zstandard.ZstdCompressor:
        """This thread's compressor for a frame of stream group ``group`` (0-3)."""
        if not hasattr(self._local, "cctx"):
            self._local.cctx = [zstandard.ZstdCompressor(compression_params=self._parameters(small))
                                for small in (False, True)]
        return self._local.cctx[group < len(self._EDGES)]  # the last group holds the large values

    def _parameters(self, small_values: bool) -> zstandard.ZstdCompressionParameters:
        return compression_parameters(self.level, self.frame_format, small_values)

    @property
    def _dctx(self) -> zstandard.ZstdDecompressor:
        if not hasattr(self._local, "dctx"):
            self._local.dctx = zstandard.ZstdDecompressor(format=self.frame_format)
        return self._local.dctx

    def encode(self, streams: Sequence[np.ndarray]) -> bytes:
        return self._encode_streams(_as_streams(streams))

    def _encode_streams(self, arrs: list[np.ndarray]) -> bytes:
        """The layout above for streams of any lengths."""
        lengths = np.array([a.size for a in arrs], np.int64)
        flat = np.concatenate(arrs) if arrs else np.zeros(0, np.int64)
        return self._encode_flat(varint.zigzag(flat), lengths)

    def encode_columns(self, block: np.ndarray) -> bytes:
        """:meth:`encode` of the columns of ``block`` (equal-length streams), a few numpy calls
        in all rather than a few a stream."""
        block = np.asarray(block)
        if block.ndim != 2 or block.dtype.kind not in "iu":
            raise SettingsError(f"a residual block must be a 2-D integer array, got {block.dtype} {block.shape}")
        if block.dtype == np.uint64 and block.size and int(block.max()) > np.iinfo(np.int64).max:
            raise SettingsError("residual values must fit in int64")
        length, count = block.shape
        # frame-major as given: only the uint8 bytes of each group are transposed, not the int64s
        zz = varint.zigzag(block.astype(np.int64, copy=False))
        mains = np.minimum(zz, np.uint64(_ESC)).astype(np.uint8)
        groups = self._groups(mains.sum(axis=0, dtype=np.int64), np.full(count, length, np.int64))
        bodies = {}
        for g in range(len(self._EDGES) + 1):
            cols = np.flatnonzero(groups == g)
            if cols.size and length:
                m = mains[:, cols].T  # stream after stream
                stream, frame = np.nonzero(m == _ESC)
                bodies[g] = m.tobytes() + varint.encode(zz[frame, cols[stream]] - np.uint64(_ESC))
        return self._pack(groups, bodies)

    def _encode_flat(self, zz: np.ndarray, lengths: np.ndarray) -> bytes:
        """The layout above from every stream's zigzag values back to back (uint64) and the
        streams' lengths."""
        mains = np.minimum(zz, np.uint64(_ESC)).astype(np.uint8)
        starts = np.cumsum(lengths) - lengths
        sums = np.concatenate([[0], np.cumsum(mains, dtype=np.int64)])
        groups = self._groups(sums[starts + lengths] - sums[starts], lengths)
        bodies = {}
        for g in range(len(self._EDGES) + 1):
            idx = np.flatnonzero(groups == g)
            n = lengths[idx]
            total = int(n.sum())
            if total:
                at = np.repeat(starts[idx] - (np.cumsum(n) - n), n) + np.arange(total)  # the group's values in order
                z = zz[at]
                bodies[g] = mains[at].tobytes() + varint.encode(z[z >= _ESC] - np.uint64(_ESC))
        return self._pack(groups, bodies)

    def _groups(self, sums: np.ndarray, lengths: np.ndarray) -> np.ndarray:
        """Each stream's group from its mean byte: its exact integer sum over its length (empty
        streams: group 0)."""
        return np.searchsorted(self._EDGES, sums / np.maximum(lengths, 1)).astype(np.uint8)

    def _pack(self, groups: np.ndarray, bodies: dict[int, bytes]) -> bytes:
        """The group table, then one frame per group holding values (``bodies``: their bytes)."""
        return varint.pack2(groups) + b"".join(self._compressor(g).compress(bodies[g]) for g in sorted(bodies))

    def decode(self, data: bytes, lengths: Sequence[int]) -> list[np.ndarray]:
        ls = _check_lengths(lengths)
        out: list[np.ndarray] = [np.zeros(0, np.int64)] * len(ls)
        for idx, content in self.group_frames(data, ls):
            glens = [ls[i] for i in idx]
            total = sum(glens)
            vals = _small_values(content[:total]).astype(np.int64)
            esc, big = _escapes(content, total)
            vals[esc] = big
            for i, v in zip(idx, _split(vals, glens)):
                out[i] = v
        return out

    def decode_into(self, data: bytes, out: np.ndarray, length: int) -> None:
        cols = out.shape[1]
        for idx, content in self.group_frames(data, np.full(out.shape[0], length, np.int64)):
            total = len(idx) * length
            out[idx, :] = _small_values(content[:total]).reshape(len(idx), length)[:, :cols]
            esc, big = _escapes(content, total)
            if esc.size:
                rows, at = np.divmod(esc, length)
                keep = at < cols
                out[idx[rows[keep]], at[keep]] = big[keep]

    def group_frames(self, data: bytes, lengths: Sequence[int] | np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """The decompressed frame of each non-empty group: (its streams in coded order, the
        frame's bytes as uint8: ``main`` then the escape section). The host half of a decode;
        ``kernels.symbols`` does the rest on a device."""
        lens = np.asarray(lengths, np.int64).reshape(-1)
        if lens.size and lens.min() < 0:
            raise SettingsError("stream lengths must be >= 0")
        rest = bytes(data)
        nhead = (lens.size + 3) // 4
        if len(rest) < nhead:
            raise CorruptClipError("truncated stream group table")
        groups = varint.unpack2(rest[:nhead], lens.size, "stream group table")
        rest = rest[nhead:]
        dctx = self._dctx
        out = []
        for g in range(len(self._EDGES) + 1):
            idx = np.flatnonzero(groups == g)
            total = int(lens[idx].sum())
            if not total:
                continue
            raw, rest = self._decompress(dctx, rest, total, total + varint.MAX_BYTES * total)
            out.append((idx, np.frombuffer(raw, np.uint8)))
        if rest:
            raise CorruptClipError("trailing bytes after the last zstd frame")
        return out

    def _decompress(
        self, dctx: zstandard.ZstdDecompressor, data: bytes, min_size: int, max_size: int
    ) -> tuple[bytes, bytes]:
        """One whole frame off the front of ``data``: (content, remaining bytes)."""
        try:
            params = zstandard.get_frame_parameters(data, format=self.frame_format)
        except zstandard.ZstdError as e:
            raise CorruptClipError(f"not a zstd frame: {e}") from None
        size = params.content_size  # 0 or 2**64 - 1 where the frame does not say
        if not min_size <= size <= max_size:
            raise CorruptClipError(f"zstd frame content size {size} outside {min_size}..{max_size}")
        obj = dctx.decompressobj()
        try:
            raw = obj.decompress(data)
        except zstandard.ZstdError as e:
            raise CorruptClipError(f"zstd frame does not decompress: {e}") from None
        if not obj.eof or len(raw) != size:
            raise CorruptClipError("truncated zstd frame")
        return raw, obj.unused_data


class Zstd1StreamCoder(ZstdStreamCoder):
    """``zstd`` as it was up to container version 4 (id 1): the same layout, each frame with its
    4-byte magic. Decode only (encoding refuses), so archives of that time keep decoding."""

    name = "zstd1"
    frame_format = zstandard.FORMAT_ZSTD1
    #: the coder that writes what this one no longer does
    replaced_by = "zstd"

    def _pack(self, groups: np.ndarray, bodies: dict[int, bytes]) -> bytes:
        raise SettingsError(_read_only(self.name))


def _small_values(main: np.ndarray) -> np.ndarray:
    """int16 values of ``main`` bytes below the escape (the escape byte gives a placeholder):
    unzigzag in 2-byte arithmetic, converted once when stored."""
    v = main.astype(np.int16)
    return (v >> 1) ^ -(v & 1)


def _escapes(content: np.ndarray, total: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions of the escape bytes in ``content[:total]`` and the int64 values they stand for."""
    esc = np.flatnonzero(content[:total] == _ESC)
    return esc, varint.unzigzag(_decode_all(content[total:], esc.size) + np.uint64(_ESC))


# ---------------------------------------------------------------------------- rANS


def _constriction() -> Any:
    try:
        import constriction
    except ImportError:
        raise SettingsError(
            "the 'rans' coder needs the optional package constriction: pip install 'mocap-archive[rans]'"
        ) from None
    return constriction


_P_ZERO = 0  # parameter byte: stream is all zeros, nothing coded
_P_BIAS = 64  # parameter byte p in 1..255: Laplace scale b = 2 ** ((p - 64) / 16)
_PREC_BITS = 24.0  # constriction's default ANS probability precision (floor of the model)
_R_MAX = 1 << 20


def _scale(p: int) -> float:
    return 2.0 ** ((p - _P_BIAS) / 16)


def _radius(p: int) -> int:
    """Escape radius of parameter ``p``: symbols +-R mean |v| >= R, rest in the escape section."""
    return min(_R_MAX, 4 + math.ceil(24 * _scale(p)))


def _laplace_pmf(mag: np.ndarray, b: np.ndarray | float, r: np.ndarray | int) -> np.ndarray:
    """Probability of a value of magnitude ``mag`` (one sign) under the escape-capped model.

    Discretised Laplace: P(0) = 1 - e^(-1/2b), P(k) = (e^(-(|k|-1/2)/b) - e^(-(|k|+1/2)/b)) / 2
    for 0 < |k| < R, and each escape symbol +-R carries its whole tail, e^(-(R-1/2)/b) / 2.
    """
    a = np.minimum(mag, r).astype(np.float64)
    lo, hi = np.exp(-np.maximum(a - 0.5, 0.0) / b), np.exp(-(a + 0.5) / b)
    return np.where(a == 0, 1.0 - hi, 0.5 * (lo - np.where(a >= r, 0.0, hi)))


def _laplace_bits(values: np.ndarray, counts: np.ndarray, ps: np.ndarray) -> np.ndarray:
    """Approximate coded bits of a histogram under each candidate parameter (model choice only)."""
    b = (2.0 ** ((ps - _P_BIAS) / 16))[:, None]
    r = np.array([_radius(int(p)) for p in ps], np.float64)[:, None]
    mag = np.abs(values).astype(np.float64)[None, :]
    prob = np.maximum(_laplace_pmf(mag, b, r), 2.0**-_PREC_BITS)
    bits = -np.log2(prob) + np.where(mag >= r, 8.0, 0.0)
    return bits @ counts.astype(np.float64)


def _choose_param(s: np.ndarray) -> int:
    """Parameter byte minimising the estimated size: coarse grid, then refine around the best."""
    if not s.any():
        return _P_ZERO
    values, counts = np.unique(np.clip(s, -_R_MAX - 1, _R_MAX + 1), return_counts=True)
    coarse = np.arange(1, 256, 8)
    best = int(coarse[np.argmin(_laplace_bits(values, counts, coarse))])
    fine = np.arange(max(1, best - 7), min(255, best + 7) + 1)
    return int(fine[np.argmin(_laplace_bits(values, counts, fine))])


def _signed(neg: np.ndarray, extra: np.ndarray, r: int) -> np.ndarray:
    """Escaped values from their signs and LEB128 extras (|v| - r), range-checked for int64."""
    if extra.size and int(extra.max()) > (1 << 63) - r:
        raise CorruptClipError("escaped value out of range")
    mag = extra + np.uint64(r)
    if np.any(~neg & (mag > np.uint64((1 << 63) - 1))):
        raise CorruptClipError("escaped value out of range")
    return np.where(neg, ~mag + np.uint64(1), mag).view(np.int64)


class RansStreamCoder(StreamCoder):
    """Static order-0 rANS with a fitted discretised Laplace (mean 0) per stream. Layout::

        params   one byte per stream: 0 = all zeros (not coded), else scale b = 2**((p-64)/16)
        W        LEB128 count of 32-bit words
        words    W little-endian uint32: constriction's AnsCoder stack, stream 0 decodes first
        escapes  LEB128(|v| - R) for every symbol coded as +-R (R = escape radius of p),
                 in stream order; the sign rides on the coded symbol

    Each model is a constriction ``Categorical`` over -R..R (table decoding: about 5x faster
    than its ``QuantizedLaplace``); the escape symbols carry the model's tail mass. The
    bytes depend on constriction's 24-bit quantisation of the float pmf: pin its version.
    """

    name = "rans"

    def __init__(self) -> None:
        self._c = _constriction()
        self._models: dict[int, Any] = {}

    def _model(self, p: int) -> Any:
        m = self._models.get(p)
        if m is None:
            r = _radius(p)
            pmf = _laplace_pmf(np.abs(np.arange(-r, r + 1)), _scale(p), r)
            m = self._models[p] = self._c.stream.model.Categorical(pmf / pmf.sum(), perfect=False)
        return m

    def encode(self, streams: Sequence[np.ndarray]) -> bytes:
        arrs = _as_streams(streams)
        params = [_choose_param(s) for s in arrs]
        coder = self._c.stream.stack.AnsCoder()
        escapes = []
        for s, p in zip(arrs, params):
            if p != _P_ZERO:
                r = _radius(p)
                mag = np.abs(s).view(np.uint64)  # |int64 min| wraps to 2**63: right as uint64
                escapes.append(mag[mag >= np.uint64(r)] - np.uint64(r))
        for s, p in zip(reversed(arrs), reversed(params)):
            if p != _P_ZERO:
                r = _radius(p)
                coder.encode_reverse((np.clip(s, -r, r) + r).astype(np.int32), self._model(p))
        words = coder.get_compressed().astype("<u4")
        esc = np.concatenate(escapes) if escapes else np.zeros(0, np.uint64)
        return bytes(params) + varint.encode(np.array([words.size], np.uint64)) + words.tobytes() + varint.encode(esc)

    def decode(self, data: bytes, lengths: Sequence[int]) -> list[np.ndarray]:
        ls = _check_lengths(lengths)
        data = bytes(data)
        n = len(ls)
        if len(data) < n:
            raise CorruptClipError("truncated rANS parameters")
        params = data[:n]
        nwords, pos = varint.read_uint(data, n, "rANS body")
        if pos + 4 * nwords > len(data):
            raise CorruptClipError("truncated rANS body")
        words = np.frombuffer(data, "<u4", nwords, pos).astype(np.uint32)
        pos += 4 * nwords
        try:
            coder = self._c.stream.stack.AnsCoder(words)
            syms = [
                np.zeros(k, np.int64) if p == _P_ZERO else coder.decode(self._model(p), k).astype(np.int64) - _radius(p)
                for p, k in zip(params, ls)
            ]
            empty = coder.is_empty()
        except Exception as e:  # constriction reports bad words as ValueError and the like
            raise CorruptClipError(f"rANS body does not decode: {e}") from None
        if not empty:
            raise CorruptClipError("rANS body has unused words")
        radii = [_radius(p) if p != _P_ZERO else 0 for p in params]
        is_esc = [(np.abs(s) == r) & (r > 0) for s, r in zip(syms, radii)]
        nesc = sum(int(m.sum()) for m in is_esc)
        extra = _decode_all(np.frombuffer(data, np.uint8, offset=pos), nesc)
        out, i = [], 0
        for s, r, m in zip(syms, radii, is_esc):
            k = int(m.sum())
            if k:
                s[m] = _signed(s[m] < 0, extra[i : i + k], r)
                i += k
            out.append(s)
        return out


# ---------------------------------------------------------------------------- context-modelled


def _ctx_kernels() -> tuple[Any, Any]:
    """``kernels.ctxcoder`` and ``StreamLayout``, imported on first use: they import Warp, which
    reading an archive's index never needs."""
    from ..kernels import ctxcoder
    from ..kernels.predict import StreamLayout

    return ctxcoder, StreamLayout


class LaneStreamCoder(StreamCoder):
    """The decoding half both ctx formats share (ids 3 and 4). Layout::

        lane bytes   LEB128 byte count of every lane, lane 0 first
        lanes        each lane's bytes, back to back

    Lanes are runs of consecutive streams of at least ``LANE_VALUES`` values
    (:func:`~mocap_archive.kernels.ctxcoder.group_lanes`), so the decoder finds them from the
    stream lengths alone; a device pipeline that groups its lanes the same way writes the same
    bytes. A subclass names its lanes' decoder (:meth:`_decode_lanes`: one Warp launch for
    every lane of a batch).
    """

    #: values per lane: a format constant (the decoder regroups the streams with it)
    LANE_VALUES = 16384
    _LAYOUTS_KEPT = 256

    def __init__(self, device: str = "cpu") -> None:
        self.device = device
        self._layouts: dict[tuple, Any] = {}  # (lengths or (count, length), row stride) -> LaneLayout

    def _decode_lanes(self, data: Any, offset: Any, nbytes: Any, lanes: Any, target: Any) -> Any:
        """Every lane of ``lanes`` (bytes ``data[offset[l] : offset[l] + nbytes[l]]``, Warp
        arrays on ``target``'s device) into ``target``; returns the per-lane status array."""
        raise NotImplementedError

    def lanes(self, lengths: Sequence[int] | np.ndarray, strides: tuple[int, int] | None = None, start: int = 0,
              device: str | None = None) -> Any:
        """The :class:`~mocap_archive.kernels.ctxcoder.LaneLayout` of streams of ``lengths``,
        laid end to end, or (``strides = (row, column)``, in values) value ``n`` of stream ``i``
        at ``start + i * row + n * column``; on ``device`` (the coder's by default), kept for reuse."""
        ctxcoder, stream_layout = _ctx_kernels()
        n = np.asarray(lengths, np.int64).reshape(-1)
        device = device or self.device
        same = n.size > 0 and bool(np.all(n == n[0]))
        key = ((n.size, int(n[0])) if same else n.tobytes(), strides, start, device)
        lanes = self._layouts.get(key)
        if lanes is None:
            row, col = strides if strides else (0, 1)
            begin = start + (np.arange(n.size) * row if strides else np.cumsum(n) - n)
            lanes = ctxcoder.LaneLayout(stream_layout(begin, n, np.full(n.size, col), device),
                                        ctxcoder.group_lanes(n, self.LANE_VALUES))
            if len(self._layouts) >= self._LAYOUTS_KEPT:
                self._layouts.clear()
            self._layouts[key] = lanes
        return lanes

    def lane_table(self, buf: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
        """Offsets and byte counts (int64) of a payload's ``count`` lanes, checked against its size."""
        ends = np.flatnonzero(buf[: varint.MAX_BYTES * count] < 0x80)[:count]
        if ends.size < count:
            raise CorruptClipError(f"truncated {self.name} lane table")
        head = int(ends[-1]) + 1 if count else 0
        nb = _decode_all(buf[:head], count, f"{self.name} lane table").astype(np.int64)
        if head + int(nb.sum()) != buf.size:
            raise CorruptClipError(f"{self.name} payload holds {buf.size} bytes, its lane table says {head + int(nb.sum())}")
        return head + np.cumsum(nb) - nb, nb

    def _decode_to(self, data: bytes, lanes: Any, target: Any) -> None:
        """Every lane of ``data`` into the Warp array ``target`` (``lanes``' positions)."""
        error = self._launch([data], lanes, [lanes.num_lanes], target)[0]
        if error:
            raise CorruptClipError(error)

    def decode_many(self, payloads: Sequence[bytes], streams: Sequence[int], length: Sequence[int],
                    start: Sequence[int], row_stride: Sequence[int], target: Any) -> list[str | None]:
        """Many payloads in one launch on ``target``'s device (a Warp int64 array): payload ``k``
        holds ``streams[k]`` streams of ``length[k]`` values, value ``n`` of stream ``i`` going to
        ``target[start[k] + i * row_stride[k] + n]`` (the decoder's batches put each clip's streams
        at its rows). Returns per payload None or what is wrong with it; a damaged payload leaves
        its positions undefined and stops nothing else."""
        ctxcoder, stream_layout = _ctx_kernels()
        dev = str(target.device)
        if len(payloads) == 1:
            lanes = self.lanes(np.full(streams[0], length[0]), (row_stride[0], 1), start[0], dev)
            return self._launch(payloads, lanes, [lanes.num_lanes], target)
        counts = np.asarray(streams, np.int64)
        lengths = np.repeat(np.asarray(length, np.int64), counts)
        begin = (np.repeat(np.asarray(start, np.int64), counts)
                 + (np.arange(lengths.size) - np.repeat(np.cumsum(counts) - counts, counts)) * np.repeat(row_stride, counts))
        firsts = [ctxcoder.group_lanes(np.full(c, n), self.LANE_VALUES) for c, n in zip(streams, length)]
        shift = np.cumsum(counts) - counts
        lane_first = np.concatenate([[0]] + [f[1:] + d for f, d in zip(firsts, shift)])
        lanes = ctxcoder.LaneLayout(stream_layout(begin, lengths, np.ones(lengths.size), dev), lane_first)
        return self._launch(payloads, lanes, [len(f) - 1 for f in firsts], target)

    def _launch(self, payloads: Sequence[bytes], lanes: Any, lane_counts: Sequence[int], target: Any) -> list[str | None]:
        """:meth:`decode_many`'s launch: the payloads' lanes, ``lane_counts[k]`` of them payload
        ``k``'s, in order, as ``lanes`` lays them out."""
        import warp as wp

        ctxcoder, _ = _ctx_kernels()
        errors: list[str | None] = [None] * len(payloads)
        offsets, sizes, base = [], [], 0
        for k, (data, count) in enumerate(zip(payloads, lane_counts)):
            try:
                off, nb = self.lane_table(np.frombuffer(data, np.uint8), count)
            except CorruptClipError as exc:  # its lanes are read as empty
                errors[k] = str(exc)
                off, nb = np.zeros(count, np.int64), np.zeros(count, np.int64)
            offsets.append(off + base)
            sizes.append(nb)
            base += len(data)
        count = lanes.num_lanes
        if count == 0:  # no streams: the lane tables checked that the payloads are empty
            return errors
        buf = np.frombuffer(payloads[0] if len(payloads) == 1 else b"".join(payloads), np.uint8)
        dev = target.device
        table = wp.array(np.concatenate(offsets + sizes), dtype=wp.int64, device=dev)
        status = self._decode_lanes(wp.array(buf if buf.size else np.zeros(1, np.uint8), dtype=wp.uint8, device=dev),
                                    table[:count], table[count:], lanes, target)
        bad = np.flatnonzero(status.numpy() != ctxcoder.OK)
        first_lane = np.cumsum(lane_counts) - np.asarray(lane_counts, np.int64)
        owner = np.searchsorted(first_lane, bad, side="right") - 1
        for k in np.unique(owner).tolist():
            if errors[k] is None:
                damaged = bad[owner == k] - first_lane[k]
                errors[k] = (f"{self.name} lane {int(damaged[0])} does not decode "
                             f"({damaged.size} of {lane_counts[k]} lanes damaged)")
        return errors

    def decode(self, data: bytes, lengths: Sequence[int]) -> list[np.ndarray]:
        import warp as wp

        ls = _check_lengths(lengths)
        lanes = self.lanes(ls)
        values = wp.zeros(max(lanes.streams.extent, 1), dtype=wp.int64, device=self.device)
        self._decode_to(data, lanes, values)
        return _split(values.numpy()[: sum(ls)], ls)

    def decode_into(self, data: bytes, out: np.ndarray, length: int) -> None:
        import warp as wp

        rows, cols = out.shape
        strides = tuple(st // out.itemsize for st in out.strides)
        if (rows == 0 or length == 0 or cols < length or min(strides) < 1 or not out.flags.writeable
                or not wp.get_device(self.device).is_cpu):
            full = np.zeros((rows, length), np.int64)  # whole streams, then a copy
            streams = self.decode(data, [length] * rows)
            if streams and length:
                full[:] = np.stack(streams)
            out[:] = full[:, :cols]
            return
        lanes = self.lanes(np.full(rows, length, np.int64), strides)
        extent = (rows - 1) * strides[0] + (length - 1) * strides[1] + 1
        self._decode_to(data, lanes, wp.array(ptr=out.ctypes.data, dtype=wp.int64, shape=(extent,), device="cpu"))


class CtxStreamCoder(LaneStreamCoder):
    """Context-modelled adaptive rANS (:mod:`mocap_archive.kernels.ctxcoder`), run by Warp on
    ``device``, in :class:`LaneStreamCoder`'s lanes. Lanes of 16,384 values cost 0.1 % over one
    lane a clip on the dev clips (one lane a stream: +3 % on the ACL clips, +7 % on the dev
    corpus, in states and lane lengths) and still leave thousands of lanes to a GPU batch. A
    clip's lanes decode on ``threads`` CPU threads (default: half the CPUs this process may
    use, at most 8; one on a 2-core machine, where a second thread measured no faster,
    ``benchmarks/results/coder.md``).
    """

    name = "ctx"

    def __init__(self, device: str = "cpu", threads: int | None = None) -> None:
        super().__init__(device)
        if threads is None:
            cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
            threads = max(1, min(8, cpus // 2))
        self.threads = threads

    def _decode_lanes(self, data: Any, offset: Any, nbytes: Any, lanes: Any, target: Any) -> Any:
        ctxcoder, _ = _ctx_kernels()
        return ctxcoder.decode(data, offset, nbytes, lanes, target, threads=self.threads)[1]

    def encode(self, streams: Sequence[np.ndarray]) -> bytes:
        import warp as wp

        _, stream_layout = _ctx_kernels()
        arrs = _as_streams(streams)
        n = np.array([a.size for a in arrs], np.int64)
        values = np.concatenate(arrs) if arrs else np.zeros(0, np.int64)
        layout = stream_layout(np.cumsum(n) - n, n, np.ones(n.size), self.device)
        return self.encode_strided(wp.array(values, dtype=wp.int64, device=self.device), layout, np.array([0, n.size]))[0]

    def encode_strided(self, values: Any, streams: Any, clip_stream: np.ndarray) -> list[bytes]:
        """Payloads of many clips whose streams lie in a Warp array, coded on its device in one
        launch: clip c's streams are ``clip_stream[c] .. clip_stream[c + 1] - 1`` of the
        :class:`~mocap_archive.kernels.predict.StreamLayout` ``streams`` (the encoder passes its
        frame-major residuals in place). Each payload equals :meth:`encode` of the clip's streams."""
        ctxcoder, _ = _ctx_kernels()
        coded = ctxcoder.encode_clips(values, streams, clip_stream, self.LANE_VALUES)
        out = []
        for c in range(len(clip_stream) - 1):
            nb, data = coded.clip(c)
            out.append(varint.encode(nb.astype(np.uint64)) + data.tobytes())
        return out


class Ctx1StreamCoder(LaneStreamCoder):
    """The ctx coder's first format (id 3; :mod:`mocap_archive.kernels.ctxcoder_v1`: adaptive
    binary range coding), which ``--coder ctx`` wrote up to commit bc0a4c8. Decode only: its
    archives keep decoding, nothing new is written in it (:meth:`encode` refuses)."""

    name = "ctx1"
    #: the coder that writes what this one no longer does
    replaced_by = "ctx"

    def _decode_lanes(self, data: Any, offset: Any, nbytes: Any, lanes: Any, target: Any) -> Any:
        from ..kernels import ctxcoder_v1

        return ctxcoder_v1.decode(data, offset, nbytes, lanes, target)[1]

    def encode(self, streams: Sequence[np.ndarray]) -> bytes:
        raise SettingsError(_read_only(self.name))


# ---------------------------------------------------------------------------- registry, shorthands

_CODERS: dict[str, type] = {
    "zstd": ZstdStreamCoder, "rans": RansStreamCoder, "ctx1": Ctx1StreamCoder, "ctx": CtxStreamCoder,
    "zstd1": Zstd1StreamCoder,
}


def coder_names() -> tuple[str, ...]:
    """The coders that encode, for ``CodecSettings.coder`` and the CLI's ``--coder`` (decode-only
    legacy formats such as "ctx1" are left out; :data:`CODER_IDS` lists every format)."""
    return tuple(name for name, cls in _CODERS.items() if not getattr(cls, "replaced_by", None))


def check_encoder(name: str) -> None:
    """Raise :class:`SettingsError` unless ``name`` is a coder that encodes (see :func:`coder_names`)."""
    if name not in _CODERS:
        raise SettingsError(f"unknown entropy coder {name!r}; known: {', '.join(coder_names())}")
    if name not in coder_names():
        raise SettingsError(_read_only(name))


def _read_only(name: str) -> str:
    new = _CODERS[name].replaced_by
    return (f"entropy coder {name!r} is a read-only legacy format (coder id {CODER_IDS[name]}, what {new!r} wrote "
            f"before): archives holding it still decode, but nothing encodes it any more; use {new!r}")


def get_coder(name: str = DEFAULT_CODER, **opts: Any) -> StreamCoder:
    """A coder by registry name ("zstd", "rans", "ctx", or the decode-only "ctx1", "zstd1"); ``opts`` go
    to its constructor."""
    try:
        cls = _CODERS[name]
    except KeyError:
        raise SettingsError(f"unknown entropy coder {name!r}; known: {sorted(_CODERS)}") from None
    return cls(**opts)


def coder_from_id(coder_id: int, **opts: Any) -> StreamCoder:
    """The coder a container header's one-byte id names; unknown ids are corrupt data."""
    for name, i in CODER_IDS.items():
        if i == coder_id:
            return get_coder(name, **opts)
    raise CorruptClipError(f"unknown entropy coder id {coder_id}")


def encode(streams: Sequence[np.ndarray], coder: str = DEFAULT_CODER, **opts: Any) -> bytes:
    """One-shot :meth:`StreamCoder.encode` with a fresh coder of that name."""
    return get_coder(coder, **opts).encode(streams)


def decode(data: bytes, lengths: Sequence[int], coder: str = DEFAULT_CODER, **opts: Any) -> list[np.ndarray]:
    """One-shot :meth:`StreamCoder.decode` with a fresh coder of that name."""
    return get_coder(coder, **opts).decode(data, lengths)


# ---------------------------------------------------------------------------- entropy bounds


def _h0_bits(x: np.ndarray) -> float:
    if x.size == 0:
        return 0.0
    _, c = np.unique(x, return_counts=True)
    return float(-(c * np.log2(c / x.size)).sum())


def entropy_bits(streams: Sequence[np.ndarray]) -> float:
    """Order-0 empirical entropy (bits) of all residuals pooled into one histogram."""
    arrs = _as_streams(streams)
    return _h0_bits(np.concatenate(arrs)) if arrs else 0.0


def per_stream_entropy_bits(streams: Sequence[np.ndarray]) -> float:
    """Sum of each stream's own order-0 entropy (bits): the bound for per-stream models."""
    return sum(_h0_bits(s) for s in _as_streams(streams))
