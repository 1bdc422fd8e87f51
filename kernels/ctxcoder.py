"""Context-modelled adaptive binary range coding of int64 streams, one thread per lane.

A *lane* is a run of consecutive streams that share one range coder and so one byte string;
lanes are independent (no lane reads another's data), so a batch of many clips' lanes encodes
in parallel on a GPU and one clip's lanes decode anywhere, the CPU included. Streams use the
flat ``start``/``length``/``stride`` layout of :class:`~mocap_archive.kernels.predict.StreamLayout`
(value ``n`` of stream ``i`` at ``start[i] + n * stride[i]``); lane ``l`` holds streams
``lane_first[l] .. lane_first[l + 1] - 1``. Every stream starts from the same model state, so
grouping streams into lanes changes only the per-lane overhead (flush bytes, one length each),
never how a value is modelled.

Per value ``r`` (all integer arithmetic, so every device writes the same bytes):

1. An adaptive predictor (sign-sign LMS, order 2, weights in 1/64) takes out what is left of
   the residual's correlation with the two previous ones: ``e = r - p`` (mod 2**64).
2. ``e`` is binarised: a zero flag; if non-zero a sign and the magnitude class
   ``k = floor(log2 |e|)`` in unary (an escape to 6 raw bits after 20 ones), then the ``k``
   bits below the leading one raw (bypass bins).
3. Modelled bins are coded with adaptive probabilities chosen by context: the zero flag and
   the unary bins by the magnitude class of ``|e[n-1]| + |e[n-2]|`` (6 classes; the unary
   bins also by their position), the sign by the signs of ``e[n-1]`` and ``e[n-2]`` (9).
   Each probability is the mean of a fast and a slow estimator (15-bit, shift updates with
   rates 4 and 7) that start from a trained prior (``_PRIOR_P0``) and adapt at rate
   ``min(log2(count + 2) - 1, rate)`` while the context is young, so short streams learn fast.

The range coder is LZMA's (32-bit range, carry by cache and pending bytes) without its leading
zero byte. Raw bits bypass it: they go to a bit string of their own, whose bytes the encoder
writes down from the top of the lane's buffer, so a field of ``k`` raw bits costs a few
instructions instead of ``k`` coder steps. A lane's bytes are its range-coder bytes (flushed
whole, so the decoder reads exactly them) followed by its raw bytes last-first: the decoder
reads from both ends towards the middle, and no length is stored inside a lane. A lane
without values has no bytes. ``benchmarks/coder.py`` records the measurements behind each of
these choices.

Decoding checks what it can without a checksum (the container has one): the two readers must
meet exactly, the raw padding bits be zero, the range decoder end on the top of its interval
(where the flush leaves it, so a wrong value count fails), and no magnitude pass 2**63;
otherwise the lane is CORRUPT. No read leaves the lane's
bytes and every loop is bounded by the lane's value count.

``encode_numpy`` / ``decode_numpy`` are the references: all lanes step in lockstep over their
values with masks, and give the kernels' bytes and values exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

from mocap_archive.kernels.predict import StreamLayout, check_array

__all__ = [
    "OK",
    "OVERFLOW",
    "CORRUPT",
    "NUM_CONTEXTS",
    "MAX_BYTES_PER_VALUE",
    "lane_capacity",
    "group_lanes",
    "LaneLayout",
    "encode_kernel",
    "decode_kernel",
    "encode",
    "decode",
    "CodedLanes",
    "encode_clips",
    "encode_numpy",
    "decode_numpy",
    "BinStats",
    "bin_stats",
]

wp.set_module_options({"enable_backward": False})

# per-lane status
OK, OVERFLOW, CORRUPT = 0, 1, 2

# ---- the model (format constants: changing any of them changes the bytes) ----------------

_PROB_BITS = 15
_ONE = 1 << _PROB_BITS
_RATE_FAST, _RATE_SLOW = 4, 7
_COUNT_MAX = 126  # a context's count stops where the slow rate is reached
_ZERO_CTX, _SIGN_CTX, _UNARY_PER = 6, 9, 12
_SIGN_BASE = _ZERO_CTX
_UNARY_BASE = _ZERO_CTX + _SIGN_CTX
NUM_CONTEXTS = _UNARY_BASE + _ZERO_CTX * _UNARY_PER  # 87 adaptive bit models per stream
_UNARY_MAX = 20  # unary class bins before the escape
_ESC_BITS = 6  # raw bits of (class - _UNARY_MAX) after the escape
_LMS_SHIFT = 6
_LMS_MAX = 1 << _LMS_SHIFT  # weights stay in [-1, 1]
_HIST_MAX = 1 << 31  # |previous residual| seen by the predictor
_MAG_MAX = 1 << 20  # |previous e| kept for the contexts
_TOP = 1 << 24
#: Initial probability of a 0 bin per context (15 bits): the pooled frequencies of the 266 dev
#: clips' residuals at eps 0.01 (1/2 where a context saw fewer than 64 bins). A format
#: constant: fitted once, never refitted. Started with count 6 (first rates 3), they saved
#: 1.0 % on the dev corpus cross-validated (fitted on half the clips, coding the other half).
_PRIOR_P0 = (
    29994, 15425, 10698, 4745, 2378, 988,  # zero flag by magnitude class 0..5
    12913, 19076, 15301, 16314, 16249, 16471, 17232, 13938, 19951,  # sign by the previous two signs
    26692, 18415, 9460, 6506, 6692, 7588, 7853, 8832, 12531, 14897, 17609, 24125,  # unary bins 0..11, class 0
    25426, 26385, 22101, 17659, 18167, 21736, 24232, 25559, 16384, 16384, 16384, 16384,  # class 1
    19863, 23974, 23845, 20232, 19203, 22332, 24871, 26145, 16384, 16384, 16384, 16384,  # class 2
    9606, 16702, 22735, 24728, 23599, 23502, 23106, 26423, 16384, 16384, 16384, 16384,  # class 3
    4665, 9008, 15847, 22842, 25529, 25331, 24634, 24517, 25614, 16384, 16384, 16384,  # class 4
    1458, 2693, 4909, 8523, 12682, 15342, 17330, 19552, 21859, 23546, 22722, 16353,  # class 5
)
_PRIOR_COUNT = 6
_INIT_STATES = np.array([p | (p << 16) | (_PRIOR_COUNT << 32) for p in _PRIOR_P0], np.int64)

#: Worst case of one value: 22 modelled bins of at most 15.003 bits and 69 bypass bits.
MAX_BYTES_PER_VALUE = 50
_LANE_SLACK = 8  # range-coder flush, raw padding

_W_ONE = wp.constant(wp.int64(_ONE))
_W_TOP = wp.constant(wp.uint32(_TOP))
_W_ALL = wp.constant(wp.uint32(0xFFFFFFFF))
_W_LOW24 = wp.constant(wp.uint64(0x00FFFFFF))
_W_LOW32 = wp.constant(wp.uint64(0xFFFFFFFF))
_W_HIGH8 = wp.constant(wp.uint64(0xFF000000))
_W_MATURE = wp.constant(wp.int64(_COUNT_MAX << 32))  # states at or past it adapt at full rates
_W_HIST = wp.constant(wp.int64(_HIST_MAX))
_W_MAG = wp.constant(wp.uint64(_MAG_MAX))
_W_LMS_MAX = wp.constant(wp.int64(_LMS_MAX))
_W_ROUND = wp.constant(wp.int64(1 << (_LMS_SHIFT - 1)))
_W_HALF64 = wp.constant(wp.uint64(1 << 63))


def lane_capacity(values: np.ndarray | int, per_value: int = MAX_BYTES_PER_VALUE) -> np.ndarray:
    """Bytes to reserve for lanes of ``values`` values: by default the worst case of any int64
    input. Real residuals take under 2.4 bytes a value in every lane of the dev corpus, so a
    device pipeline can reserve ``per_value=3``, say, and code again with the worst case only
    the lanes that report OVERFLOW."""
    return np.asarray(values, np.int64) * per_value + _LANE_SLACK


def group_lanes(lengths: Sequence[int] | np.ndarray, target: int) -> np.ndarray:
    """``lane_first`` (int32, L + 1) grouping consecutive streams into lanes of at least
    ``target`` values each (the last lane may hold fewer); ``target`` <= 1 gives one stream
    a lane. Encoder and decoder derive the same lanes from the stream lengths alone."""
    lengths = np.asarray(lengths, np.int64)
    if lengths.size == 0:
        return np.zeros(1, np.int32)
    if target <= 1:
        return np.arange(lengths.size + 1, dtype=np.int32)
    first = [0]
    acc = 0
    for i, n in enumerate(lengths.tolist()):
        acc += n
        if acc >= target and i + 1 < lengths.size:
            first.append(i + 1)
            acc = 0
    first.append(int(lengths.size))
    return np.array(first, np.int32)


def _lane_values_host(lengths: np.ndarray, lane_first: np.ndarray) -> np.ndarray:
    """Values per lane (int64, L)."""
    total = np.concatenate([[0], np.cumsum(np.asarray(lengths, np.int64))])
    first = np.asarray(lane_first, np.int64)
    return total[first[1:]] - total[first[:-1]]


class LaneLayout:
    """Streams (a :class:`StreamLayout`) grouped into lanes by ``lane_first`` (int32, L + 1)."""

    def __init__(self, streams: StreamLayout, lane_first: np.ndarray) -> None:
        first = np.asarray(lane_first, np.int64).reshape(-1)
        if first.size < 1 or first[0] != 0 or first[-1] != streams.num_streams or np.any(np.diff(first) < 0):
            raise ValueError("lane_first must rise from 0 to the number of streams")
        self.streams = streams
        self.first_host = first
        self.lane_first = wp.array(first, dtype=wp.int32, device=streams.device)
        self.values = _lane_values_host(streams.length.numpy(), first)

    @property
    def num_lanes(self) -> int:
        return len(self.first_host) - 1

    @property
    def device(self) -> wp.Device:
        return self.streams.device


# ---- Warp: adaptive bit models --------------------------------------------------------


@wp.func
def _p0(state: wp.int64) -> wp.uint32:
    """Probability of a 0 bin (15 bits, 1..32767): the mean of the two estimators."""
    return wp.uint32(((state & wp.int64(0xFFFF)) + ((state >> wp.int64(16)) & wp.int64(0xFFFF))) >> wp.int64(1))


@wp.func
def _adapt(state: wp.int64, bit: int) -> wp.int64:
    pa = state & wp.int64(0xFFFF)
    pb = (state >> wp.int64(16)) & wp.int64(0xFFFF)
    n = state >> wp.int64(32)
    ra = wp.int64(_RATE_FAST)
    rb = wp.int64(_RATE_SLOW)
    if state < _W_MATURE:  # young context: rate min(log2(n + 2) - 1, rate)
        rb = wp.int64(1 + int(n >= wp.int64(2)) + int(n >= wp.int64(6)) + int(n >= wp.int64(14)) + int(n >= wp.int64(30)) + int(n >= wp.int64(62)))
        ra = wp.min(rb, ra)
        n = n + wp.int64(1)
    if bit == 0:
        pa = pa + ((_W_ONE - pa) >> ra)
        pb = pb + ((_W_ONE - pb) >> rb)
    else:
        pa = pa - (pa >> ra)
        pb = pb - (pb >> rb)
    return pa | (pb << wp.int64(16)) | (n << wp.int64(32))


@wp.struct
class _Past:
    """What a stream's next value is modelled from (all zero at a stream's start)."""

    a1: wp.int64  # |e[n-1]| and |e[n-2]|, capped
    a2: wp.int64
    s1: wp.int64  # signs of e[n-1] and e[n-2]
    s2: wp.int64
    r1: wp.int64  # r[n-1] and r[n-2], clamped, for the predictor
    r2: wp.int64
    w1: wp.int64  # predictor weights (1/64)
    w2: wp.int64


@wp.func
def _new_stream(model: wp.array(dtype=wp.int64), mb: int, init: wp.array(dtype=wp.int64)) -> _Past:
    for c in range(NUM_CONTEXTS):
        model[mb + c] = init[c]
    return _Past()


@wp.func
def _predict(h: _Past) -> wp.int64:
    return (h.w1 * h.r1 + h.w2 * h.r2 + _W_ROUND) >> wp.int64(_LMS_SHIFT)


@wp.func
def _zero_ctx(h: _Past) -> int:
    """Magnitude class of |e[n-1]| + |e[n-2]|: 0, 1, 2-3, 4-7, 8-15, 16+."""
    x = h.a1 + h.a2
    return int(x >= wp.int64(1)) + int(x >= wp.int64(2)) + int(x >= wp.int64(4)) + int(x >= wp.int64(8)) + int(x >= wp.int64(16))


@wp.func
def _sign_ctx(h: _Past) -> int:
    return _SIGN_BASE + int((h.s1 + wp.int64(1)) * wp.int64(3) + h.s2 + wp.int64(1))


@wp.func
def _sgn(x: wp.int64) -> wp.int64:
    return wp.int64(int(x > wp.int64(0)) - int(x < wp.int64(0)))


@wp.func
def _advance(h: _Past, r: wp.int64, m: wp.uint64, se: wp.int64) -> _Past:
    """After coding ``r`` (``e``'s magnitude ``m``, sign ``se``): sign-sign LMS step, shift."""
    h.w1 = wp.clamp(h.w1 + se * _sgn(h.r1), -_W_LMS_MAX, _W_LMS_MAX)
    h.w2 = wp.clamp(h.w2 + se * _sgn(h.r2), -_W_LMS_MAX, _W_LMS_MAX)
    h.a2 = h.a1
    h.a1 = wp.int64(wp.min(m, _W_MAG))
    h.s2 = h.s1
    h.s1 = se
    h.r2 = h.r1
    h.r1 = wp.clamp(r, -_W_HIST, _W_HIST)
    return h


@wp.func
def _bitlen(m: wp.uint64) -> int:
    k = int(0)
    while m != wp.uint64(0):
        m = m >> wp.uint64(1)
        k += 1
    return k


# ---- Warp: encoder (range-coder bytes up from the lane's start, raw bytes down from its top) --


@wp.func
def _emit(out: wp.array(dtype=wp.uint8), b: wp.uint64, pos: wp.int64, limit: wp.int64, skip: int):
    """One range-coder byte at ``pos`` unless it reaches the raw bytes at ``limit``; the
    coder's first byte (always 0) is dropped."""
    if skip != 0:
        return pos, 0
    if pos < limit:
        out[pos] = wp.uint8(b & wp.uint64(0xFF))
    return pos + wp.int64(1), 0


@wp.func
def _shift_low(out: wp.array(dtype=wp.uint8), low: wp.uint64, cache: wp.uint64, pending: int, pos: wp.int64, limit: wp.int64, skip: int):
    if (low & _W_LOW32) < _W_HIGH8 or (low >> wp.uint64(32)) != wp.uint64(0):
        carry = low >> wp.uint64(32)
        pos, skip = _emit(out, cache + carry, pos, limit, skip)
        for _i in range(pending - 1):
            pos, skip = _emit(out, wp.uint64(0xFF) + carry, pos, limit, skip)
        pending = 0
        cache = (low >> wp.uint64(24)) & wp.uint64(0xFF)
    return (low & _W_LOW24) << wp.uint64(8), cache, pending + 1, pos, skip


@wp.func
def _enc_bit(
    out: wp.array(dtype=wp.uint8), low: wp.uint64, rng: wp.uint32, cache: wp.uint64, pending: int,
    pos: wp.int64, limit: wp.int64, skip: int, p0: wp.uint32, bit: int,
):
    bound = (rng >> wp.uint32(_PROB_BITS)) * p0
    if bit == 0:
        rng = bound
    else:
        low = low + wp.uint64(bound)
        rng = rng - bound
    while rng < _W_TOP:
        rng = rng << wp.uint32(8)
        low, cache, pending, pos, skip = _shift_low(out, low, cache, pending, pos, limit, skip)
    return low, rng, cache, pending, pos, skip


@wp.func
def _put_raw(out: wp.array(dtype=wp.uint8), buf: wp.uint64, cnt: int, rpos: wp.int64, floor: wp.int64, value: wp.uint64, nbits: int):
    """Append ``nbits`` <= 32 raw bits, most significant first; whole bytes go down from ``rpos``."""
    buf = (buf << wp.uint64(nbits)) | (value & ((wp.uint64(1) << wp.uint64(nbits)) - wp.uint64(1)))
    cnt = cnt + nbits
    while cnt >= 8:
        cnt = cnt - 8
        rpos = rpos - wp.int64(1)
        if rpos >= floor:
            out[rpos] = wp.uint8((buf >> wp.uint64(cnt)) & wp.uint64(0xFF))
    return buf & ((wp.uint64(1) << wp.uint64(cnt)) - wp.uint64(1)), cnt, rpos


# ---- Warp: decoder ------------------------------------------------------------------


@wp.func
def _byte(data: wp.array(dtype=wp.uint8), pos: wp.int64, lo: wp.int64, hi: wp.int64) -> wp.uint32:
    """The lane's byte at ``pos``, zero outside ``[lo, hi)`` (then the lane fails its final check)."""
    b = wp.uint32(0)
    if wp.uint64(pos - lo) < wp.uint64(hi - lo):  # one compare for lo <= pos < hi
        b = wp.uint32(data[pos])
    return b


@wp.func
def _dec_bit(data: wp.array(dtype=wp.uint8), code: wp.uint32, rng: wp.uint32, pos: wp.int64, lo: wp.int64, hi: wp.int64, p0: wp.uint32):
    bound = (rng >> wp.uint32(_PROB_BITS)) * p0
    bit = int(0)
    if code < bound:
        rng = bound
    else:
        code = code - bound
        rng = rng - bound
        bit = 1
    while rng < _W_TOP:
        rng = rng << wp.uint32(8)
        code = (code << wp.uint32(8)) | _byte(data, pos, lo, hi)
        pos = pos + wp.int64(1)
    return code, rng, pos, bit


@wp.func
def _get_raw(data: wp.array(dtype=wp.uint8), buf: wp.uint64, cnt: int, rpos: wp.int64, lo: wp.int64, hi: wp.int64, nbits: int):
    """``nbits`` <= 32 raw bits, reading bytes down from ``rpos``."""
    while cnt < nbits:
        rpos = rpos - wp.int64(1)
        buf = (buf << wp.uint64(8)) | wp.uint64(_byte(data, rpos, lo, hi))
        cnt = cnt + 8
    cnt = cnt - nbits
    value = (buf >> wp.uint64(cnt)) & ((wp.uint64(1) << wp.uint64(nbits)) - wp.uint64(1))
    return buf & ((wp.uint64(1) << wp.uint64(cnt)) - wp.uint64(1)), cnt, rpos, value


# ---- Warp kernels ----------------------------------------------------------------------


@wp.func
def _lane_values(lane: int, lane_first: wp.array(dtype=wp.int32), stream_length: wp.array(dtype=wp.int32)) -> int:
    total = int(0)
    for s in range(lane_first[lane], lane_first[lane + 1]):
        total += stream_length[s]
    return total


@wp.kernel
def encode_kernel(
    values: wp.array(dtype=wp.int64),
    stream_start: wp.array(dtype=wp.int32),
    stream_length: wp.array(dtype=wp.int32),
    stream_stride: wp.array(dtype=wp.int32),
    lane_first: wp.array(dtype=wp.int32),
    init: wp.array(dtype=wp.int64),
    out_offset: wp.array(dtype=wp.int64),
    out_capacity: wp.array(dtype=wp.int64),
    model: wp.array(dtype=wp.int64),
    # outputs
    out: wp.array(dtype=wp.uint8),
    nbytes: wp.array(dtype=wp.int64),
    status: wp.array(dtype=wp.int32),
):
    """One lane's streams into ``out[out_offset[l] :]``: ``nbytes[l]`` bytes, or OVERFLOW
    (nothing is written outside the lane's capacity)."""
    lane = wp.tid()
    mb = lane * NUM_CONTEXTS  # this lane's bit models
    base = out_offset[lane]
    top = base + out_capacity[lane]
    nbytes[lane] = wp.int64(0)
    status[lane] = OK
    if _lane_values(lane, lane_first, stream_length) == 0:
        return
    low = wp.uint64(0)
    rng = _W_ALL
    cache = wp.uint64(0)
    pending = int(1)
    pos = base
    skip = int(1)
    rbuf = wp.uint64(0)
    rcnt = int(0)
    rpos = top
    for s in range(lane_first[lane], lane_first[lane + 1]):
        h = _new_stream(model, mb, init)
        start = stream_start[s]
        stride = stream_stride[s]
        for n in range(stream_length[s]):
            r = values[start + n * stride]
            eu = wp.uint64(r) - wp.uint64(_predict(h))
            neg = wp.int64(eu) < wp.int64(0)
            m = eu
            if neg:
                m = wp.uint64(0) - eu
            cz = _zero_ctx(h)
            nz = int(m != wp.uint64(0))
            st = model[mb + cz]
            low, rng, cache, pending, pos, skip = _enc_bit(out, low, rng, cache, pending, pos, rpos, skip, _p0(st), nz)
            model[mb + cz] = _adapt(st, nz)
            se = wp.int64(0)
            if nz != 0:
                sbit = int(neg)
                se = wp.int64(1 - 2 * sbit)
                sc = _sign_ctx(h)
                st = model[mb + sc]
                low, rng, cache, pending, pos, skip = _enc_bit(out, low, rng, cache, pending, pos, rpos, skip, _p0(st), sbit)
                model[mb + sc] = _adapt(st, sbit)
                k = _bitlen(m) - 1
                for j in range(wp.min(k + 1, _UNARY_MAX)):
                    more = int(j < k)
                    uc = _UNARY_BASE + cz * _UNARY_PER + wp.min(j, _UNARY_PER - 1)
                    st = model[mb + uc]
                    low, rng, cache, pending, pos, skip = _enc_bit(out, low, rng, cache, pending, pos, rpos, skip, _p0(st), more)
                    model[mb + uc] = _adapt(st, more)
                if k >= _UNARY_MAX:
                    rbuf, rcnt, rpos = _put_raw(out, rbuf, rcnt, rpos, pos, wp.uint64(k - _UNARY_MAX), _ESC_BITS)
                if k > 32:
                    rbuf, rcnt, rpos = _put_raw(out, rbuf, rcnt, rpos, pos, m >> wp.uint64(32), k - 32)
                    k = 32
                rbuf, rcnt, rpos = _put_raw(out, rbuf, rcnt, rpos, pos, m, k)
            h = _advance(h, r, m, se)
    if rcnt > 0:  # pad the last raw byte with zeros
        rbuf, rcnt, rpos = _put_raw(out, rbuf, rcnt, rpos, pos, wp.uint64(0), 8 - rcnt)
    low = low + wp.uint64(rng - wp.uint32(1))  # the interval's top: the decoder must end on it
    for _t in range(5):  # LZMA's flush: all of it
        low, cache, pending, pos, skip = _shift_low(out, low, cache, pending, pos, rpos, skip)
    if pos > rpos:
        status[lane] = OVERFLOW
        return
    raw = top - rpos
    for i in range(int(raw)):  # the raw bytes down onto the range-coder bytes (dest <= source)
        out[pos + wp.int64(i)] = out[rpos + wp.int64(i)]
    nbytes[lane] = pos - base + raw


@wp.kernel
def decode_kernel(
    data: wp.array(dtype=wp.uint8),
    lane_offset: wp.array(dtype=wp.int64),
    lane_bytes: wp.array(dtype=wp.int64),
    stream_start: wp.array(dtype=wp.int32),
    stream_length: wp.array(dtype=wp.int32),
    stream_stride: wp.array(dtype=wp.int32),
    lane_first: wp.array(dtype=wp.int32),
    init: wp.array(dtype=wp.int64),
    model: wp.array(dtype=wp.int64),
    # outputs
    values: wp.array(dtype=wp.int64),
    status: wp.array(dtype=wp.int32),
):
    """Inverse of :func:`encode_kernel`: one lane's bytes into its streams' values."""
    lane = wp.tid()
    mb = lane * NUM_CONTEXTS  # this lane's bit models
    lo = lane_offset[lane]
    hi = lo + lane_bytes[lane]
    status[lane] = OK
    if _lane_values(lane, lane_first, stream_length) == 0:
        if hi != lo:
            status[lane] = CORRUPT
        return
    pos = lo
    code = wp.uint32(0)
    for _i in range(4):
        code = (code << wp.uint32(8)) | _byte(data, pos, lo, hi)
        pos = pos + wp.int64(1)
    rng = _W_ALL
    rbuf = wp.uint64(0)
    rcnt = int(0)
    rpos = hi
    bad = int(0)
    for s in range(lane_first[lane], lane_first[lane + 1]):
        h = _new_stream(model, mb, init)
        start = stream_start[s]
        stride = stream_stride[s]
        for n in range(stream_length[s]):
            p = _predict(h)
            cz = _zero_ctx(h)
            st = model[mb + cz]
            code, rng, pos, nz = _dec_bit(data, code, rng, pos, lo, hi, _p0(st))
            model[mb + cz] = _adapt(st, nz)
            m = wp.uint64(0)
            se = wp.int64(0)
            eu = wp.uint64(0)
            if nz != 0:
                sc = _sign_ctx(h)
                st = model[mb + sc]
                code, rng, pos, sbit = _dec_bit(data, code, rng, pos, lo, hi, _p0(st))
                model[mb + sc] = _adapt(st, sbit)
                k = int(0)
                more = int(1)
                while more != 0 and k < _UNARY_MAX:
                    uc = _UNARY_BASE + cz * _UNARY_PER + wp.min(k, _UNARY_PER - 1)
                    st = model[mb + uc]
                    code, rng, pos, more = _dec_bit(data, code, rng, pos, lo, hi, _p0(st))
                    model[mb + uc] = _adapt(st, more)
                    k += more
                if k == _UNARY_MAX:
                    rbuf, rcnt, rpos, esc = _get_raw(data, rbuf, rcnt, rpos, lo, hi, _ESC_BITS)
                    k = _UNARY_MAX + int(esc)
                    if k > 63:
                        bad = 1
                        k = 63
                m = wp.uint64(1) << wp.uint64(k)
                if k > 32:
                    rbuf, rcnt, rpos, top_bits = _get_raw(data, rbuf, rcnt, rpos, lo, hi, k - 32)
                    m = m | (top_bits << wp.uint64(32))
                    k = 32
                rbuf, rcnt, rpos, bits = _get_raw(data, rbuf, rcnt, rpos, lo, hi, k)
                m = m | bits
                se = wp.int64(1 - 2 * sbit)
                eu = m
                if sbit != 0:
                    eu = wp.uint64(0) - m
                if m > _W_HALF64 or (m == _W_HALF64 and sbit == 0):
                    bad = 1
            r = wp.int64(eu + wp.uint64(p))
            values[start + n * stride] = r
            h = _advance(h, r, m, se)
    # the two readers meet exactly, the padding bits are zero, and the range decoder ends on
    # the top of its interval, where the encoder's flush put it (so too few or too many
    # values requested fail here)
    if pos != rpos or rbuf != wp.uint64(0) or code != rng - wp.uint32(1):
        bad = 1
    if bad != 0:
        status[lane] = CORRUPT


# ---- launch wrappers ---------------------------------------------------------------------


_INIT_ARRAYS: dict[str, wp.array] = {}


def _init(device: wp.Device) -> wp.array:
    """The initial bit-model states on ``device`` (uploaded once per device)."""
    key = str(device)
    if key not in _INIT_ARRAYS:
        _INIT_ARRAYS[key] = wp.array(_INIT_STATES, dtype=wp.int64, device=device)
    return _INIT_ARRAYS[key]


def encode(
    values: wp.array, lanes: LaneLayout, out_offset: wp.array, out_capacity: wp.array, out: wp.array
) -> tuple[wp.array, wp.array]:
    """Code every lane of ``lanes`` into ``out`` (uint8) at ``out_offset`` (int64, per lane),
    at most ``out_capacity`` (int64) bytes each, on ``values``' device.

    Returns ``nbytes`` (int64, per lane) and ``status`` (int32, per lane: OK, or OVERFLOW
    where a lane needed more than its capacity; :func:`lane_capacity` never overflows), so a
    caller can compact the lanes on the device and download only coded bytes.
    """
    dev = values.device
    s = lanes.streams
    check_array("values", values, wp.int64, lanes.device, s.extent)
    for name, arr in (("out_offset", out_offset), ("out_capacity", out_capacity)):
        check_array(name, arr, wp.int64, dev, lanes.num_lanes)
    check_array("out", out, wp.uint8, dev, 0)
    nbytes = wp.empty(lanes.num_lanes, dtype=wp.int64, device=dev)
    status = wp.empty(lanes.num_lanes, dtype=wp.int32, device=dev)
    model = wp.empty(lanes.num_lanes * NUM_CONTEXTS, dtype=wp.int64, device=dev)
    wp.launch(
        encode_kernel,
        dim=lanes.num_lanes,
        inputs=[values, s.start, s.length, s.stride, lanes.lane_first, _init(dev), out_offset, out_capacity, model],
        outputs=[out, nbytes, status],
        device=dev,
    )
    return nbytes, status


def decode(
    data: wp.array, lane_offset: wp.array, lane_bytes: wp.array, lanes: LaneLayout, values: wp.array | None = None
) -> tuple[wp.array, wp.array]:
    """Inverse of :func:`encode`: ``(values, status)`` with values (int64) in the layout's
    positions and a per-lane status (OK or CORRUPT). Lane ``l``'s bytes are
    ``data[lane_offset[l] : lane_offset[l] + lane_bytes[l]]``, which the caller keeps inside
    ``data`` (the kernel reads nothing outside them)."""
    dev = data.device
    s = lanes.streams
    check_array("data", data, wp.uint8, lanes.device, 0)
    for name, arr in (("lane_offset", lane_offset), ("lane_bytes", lane_bytes)):
        check_array(name, arr, wp.int64, dev, lanes.num_lanes)
    if values is None:
        values = wp.zeros(s.extent, dtype=wp.int64, device=dev)
    check_array("values", values, wp.int64, dev, s.extent)
    status = wp.empty(lanes.num_lanes, dtype=wp.int32, device=dev)
    model = wp.empty(lanes.num_lanes * NUM_CONTEXTS, dtype=wp.int64, device=dev)
    wp.launch(
        decode_kernel,
        dim=lanes.num_lanes,
        inputs=[data, lane_offset, lane_bytes, s.start, s.length, s.stride, lanes.lane_first, _init(dev), model],
        outputs=[values, status],
        device=dev,
    )
    return values, status


@wp.kernel
def gather_lanes_kernel(
    src: wp.array(dtype=wp.uint8),
    src_offset: wp.array(dtype=wp.int64),
    nbytes: wp.array(dtype=wp.int64),
    dst_offset: wp.array(dtype=wp.int64),
    # outputs
    dst: wp.array(dtype=wp.uint8),
):
    """One thread per lane: its bytes from ``src`` to ``dst`` (compaction after :func:`encode`)."""
    lane = wp.tid()
    a = src_offset[lane]
    b = dst_offset[lane]
    n = int(nbytes[lane])
    for k in range(n):
        dst[b + wp.int64(k)] = src[a + wp.int64(k)]


@dataclass(frozen=True, eq=False)
class CodedLanes:
    """What :func:`encode_clips` made: the lanes' bytes back to back on the host, each lane's
    byte count, and each clip's lanes (``clip_lane[c] .. clip_lane[c + 1] - 1``)."""

    data: np.ndarray
    nbytes: np.ndarray
    clip_lane: np.ndarray

    def clip(self, c: int) -> tuple[np.ndarray, np.ndarray]:
        """Clip ``c``'s lane byte counts and bytes."""
        a, b = self.clip_lane[c], self.clip_lane[c + 1]
        start = int(self.nbytes[:a].sum())
        nb = self.nbytes[a:b]
        return nb, self.data[start : start + int(nb.sum())]


def encode_clips(
    values: wp.array, streams: StreamLayout, clip_stream: np.ndarray, target: int, per_value: int = 3
) -> CodedLanes:
    """Code many clips' streams in one launch on ``values``' device: each clip's streams
    (``clip_stream[c] .. clip_stream[c + 1] - 1`` of ``streams``) grouped into lanes by
    :func:`group_lanes` with ``target``, so every clip gets the lanes (and bytes) a one-clip
    call gives. ``per_value`` bytes a value are reserved first; lanes that overflow are coded
    again with the worst case. The lanes are compacted on the device, so only coded bytes
    come back to the host."""
    dev = values.device
    clip_stream = np.asarray(clip_stream, np.int64)
    lengths = streams.length.numpy().astype(np.int64)
    parts = [np.zeros(1, np.int64)]
    clip_lane = [0]
    for a, b in zip(clip_stream[:-1], clip_stream[1:]):
        first = group_lanes(lengths[a:b], target).astype(np.int64)[1:] + a
        parts.append(first)
        clip_lane.append(clip_lane[-1] + len(first))
    lane_first = np.concatenate(parts)
    lanes = LaneLayout(streams, lane_first)
    cap = lane_capacity(lanes.values, per_value)
    off = np.cumsum(cap) - cap
    out = wp.empty(max(int(cap.sum()), 1), dtype=wp.uint8, device=dev)
    nbytes, status = encode(values, lanes, wp.array(off, dtype=wp.int64, device=dev),
                            wp.array(cap, dtype=wp.int64, device=dev), out)
    nb, st = nbytes.numpy(), status.numpy()
    dense_off = np.cumsum(nb) - nb
    bad = np.flatnonzero(st != OK)
    retry = None
    if bad.size:  # real residuals stay far below per_value; code the few that did not worst-case
        sub_first = np.concatenate([[0], np.cumsum(lane_first[bad + 1] - lane_first[bad])])
        pick = np.concatenate([np.arange(lane_first[k], lane_first[k + 1]) for k in bad])
        sub_streams = StreamLayout(streams.start.numpy()[pick], lengths[pick], streams.stride.numpy()[pick], device=dev)
        sub = LaneLayout(sub_streams, sub_first)
        cap2 = lane_capacity(sub.values)
        off2 = np.cumsum(cap2) - cap2
        out2 = wp.empty(int(cap2.sum()), dtype=wp.uint8, device=dev)
        nb2, st2 = encode(values, sub, wp.array(off2, dtype=wp.int64, device=dev),
                          wp.array(cap2, dtype=wp.int64, device=dev), out2)
        if np.any(st2.numpy() != OK):
            raise RuntimeError("ctx coder overflowed a worst-case lane capacity")
        nb[bad] = nb2.numpy()
        dense_off = np.cumsum(nb) - nb
        retry = (out2, off2)
    dense = wp.empty(max(int(nb.sum()), 1), dtype=wp.uint8, device=dev)
    keep = nb.copy()
    keep[bad] = 0
    if lanes.num_lanes:
        wp.launch(gather_lanes_kernel, dim=lanes.num_lanes,
                  inputs=[out, wp.array(off, dtype=wp.int64, device=dev), wp.array(keep, dtype=wp.int64, device=dev),
                          wp.array(dense_off, dtype=wp.int64, device=dev)], outputs=[dense], device=dev)
    if retry is not None:
        out2, off2 = retry
        wp.launch(gather_lanes_kernel, dim=len(bad),
                  inputs=[out2, wp.array(off2, dtype=wp.int64, device=dev), wp.array(nb[bad], dtype=wp.int64, device=dev),
                          wp.array(dense_off[bad], dtype=wp.int64, device=dev)], outputs=[dense], device=dev)
    return CodedLanes(dense.numpy()[: int(nb.sum())], nb, np.asarray(clip_lane, np.int64))


# ---- numpy references: all lanes in lockstep over their values ------------------------------

_U = np.uint64


def _np_p0(state: np.ndarray) -> np.ndarray:
    return (((state & 0xFFFF) + ((state >> 16) & 0xFFFF)) >> 1).astype(np.uint64)


def _np_adapt(state: np.ndarray, bit: np.ndarray) -> np.ndarray:
    pa, pb, n = state & 0xFFFF, (state >> 16) & 0xFFFF, state >> 32
    rb = 1 + sum((n >= t).astype(np.int64) for t in (2, 6, 14, 30, 62, _COUNT_MAX))
    ra = np.minimum(rb, _RATE_FAST)
    one = bit != 0
    pa = np.where(one, pa - (pa >> ra), pa + ((_ONE - pa) >> ra))
    pb = np.where(one, pb - (pb >> rb), pb + ((_ONE - pb) >> rb))
    return pa | (pb << 16) | (np.minimum(n + 1, _COUNT_MAX) << 32)


def _np_bitlen(m: np.ndarray) -> np.ndarray:
    k = np.zeros(m.shape, np.int64)
    m = m.copy()
    for sh in (32, 16, 8, 4, 2, 1):
        big = m >= _U(1 << sh)
        k[big] += sh
        m[big] >>= _U(sh)
    return k + (m > 0)


def _np_zero_ctx(a1: np.ndarray, a2: np.ndarray) -> np.ndarray:
    return np.minimum(_np_bitlen((a1 + a2).astype(np.uint64)), _ZERO_CTX - 1)


class _History:
    """Per-lane bit models and :class:`_Past` (as arrays) of the stream each lane is on."""

    def __init__(self, lanes: int) -> None:
        self.model = np.tile(_INIT_STATES, (lanes, 1))
        self.a1, self.a2, self.s1, self.s2, self.r1, self.r2, self.w1, self.w2 = (np.zeros(lanes, np.int64) for _ in range(8))

    def reset(self, idx: np.ndarray) -> None:
        self.model[idx] = _INIT_STATES
        for a in (self.a1, self.a2, self.s1, self.s2, self.r1, self.r2, self.w1, self.w2):
            a[idx] = 0

    def predict(self, idx: np.ndarray) -> np.ndarray:
        return (self.w1[idx] * self.r1[idx] + self.w2[idx] * self.r2[idx] + (1 << (_LMS_SHIFT - 1))) >> _LMS_SHIFT

    def update(self, idx: np.ndarray, r: np.ndarray, m: np.ndarray, se: np.ndarray) -> None:
        self.w1[idx] = np.clip(self.w1[idx] + se * np.sign(self.r1[idx]), -_LMS_MAX, _LMS_MAX)
        self.w2[idx] = np.clip(self.w2[idx] + se * np.sign(self.r2[idx]), -_LMS_MAX, _LMS_MAX)
        self.a2[idx] = self.a1[idx]
        self.a1[idx] = np.minimum(m, _U(_MAG_MAX)).astype(np.int64)
        self.s2[idx] = self.s1[idx]
        self.s1[idx] = se
        self.r2[idx] = self.r1[idx]
        self.r1[idx] = np.clip(r, -_HIST_MAX, _HIST_MAX)

    def sign_ctx(self, idx: np.ndarray) -> np.ndarray:
        return _SIGN_BASE + (self.s1[idx] + 1) * 3 + self.s2[idx] + 1

    def code(self, idx: np.ndarray, ctx: np.ndarray, coder, bit: np.ndarray | None = None) -> np.ndarray:
        """One modelled bin per lane of ``idx`` (encoded if ``bit`` is given, else decoded)."""
        st = self.model[idx, ctx]
        bit = coder.bit(idx, _np_p0(st), bit)
        self.model[idx, ctx] = _np_adapt(st, bit)
        return bit


class _Sequences:
    """Each lane's values in coding order: flat positions, stream starts, offsets per lane."""

    def __init__(self, start, length, stride, lane_first) -> None:
        start, length, stride, first = (np.asarray(a, np.int64).reshape(-1) for a in (start, length, stride, lane_first))
        per_stream = [s + np.arange(n) * d for s, n, d in zip(start.tolist(), length.tolist(), stride.tolist())]
        self.pos = np.concatenate(per_stream) if per_stream else np.zeros(0, np.int64)
        self.reset = np.zeros(self.pos.size, bool)
        stream_off = np.cumsum(length) - length
        self.reset[stream_off[length > 0]] = True
        self.lane_len = _lane_values_host(length, first)
        self.lane_off = np.concatenate([[0], np.cumsum(length)])[first[:-1]]
        self.lanes = first.size - 1

    def steps(self):
        """(step, active lanes, their flat sequence indices) for every step of the longest lane."""
        for t in range(int(self.lane_len.max(initial=0))):
            idx = np.flatnonzero(self.lane_len > t)
            yield idx, self.lane_off[idx] + t


class _NpEncoder:
    """Range-coder and raw-bit writers of many lanes, as :func:`encode_kernel` writes them."""

    def __init__(self, lanes: int, size: int) -> None:
        self.rc = np.zeros((lanes, size), np.uint8)
        self.raw_bytes = np.zeros((lanes, size), np.uint8)
        self.low = np.zeros(lanes, np.uint64)
        self.rng = np.full(lanes, 0xFFFFFFFF, np.uint64)
        self.cache = np.zeros(lanes, np.uint64)
        self.pending = np.ones(lanes, np.int64)
        self.pos = np.zeros(lanes, np.int64)
        self.skip = np.ones(lanes, bool)
        self.rbuf = np.zeros(lanes, np.uint64)
        self.rcnt = np.zeros(lanes, np.int64)
        self.rlen = np.zeros(lanes, np.int64)

    def _emit(self, idx: np.ndarray, b: np.ndarray) -> None:
        drop = self.skip[idx]
        self.skip[idx] = False
        idx = idx[~drop]
        self.rc[idx, self.pos[idx]] = (b[~drop] & _U(0xFF)).astype(np.uint8)
        self.pos[idx] += 1

    def _shift_low(self, idx: np.ndarray) -> None:
        low = self.low[idx]
        carry = low >> _U(32)
        go = ((low & _U(0xFFFFFFFF)) < _U(0xFF000000)) | (carry != 0)
        g, c = idx[go], carry[go]
        self._emit(g, self.cache[g] + c)
        for q in range(int(self.pending[g].max(initial=1)) - 1):
            more = self.pending[g] - 1 > q
            self._emit(g[more], _U(0xFF) + c[more])
        self.pending[g] = 0
        self.cache[g] = (low[go] >> _U(24)) & _U(0xFF)
        self.pending[idx] += 1
        self.low[idx] = (low & _U(0x00FFFFFF)) << _U(8)

    def bit(self, idx: np.ndarray, p0: np.ndarray, bit: np.ndarray) -> np.ndarray:
        rng = self.rng[idx]
        bound = (rng >> _U(_PROB_BITS)) * p0
        one = bit != 0
        self.low[idx] += np.where(one, bound, _U(0))
        self.rng[idx] = np.where(one, rng - bound, bound)
        while True:
            small = idx[self.rng[idx] < _U(_TOP)]
            if small.size == 0:
                return bit
            self.rng[small] <<= _U(8)
            self._shift_low(small)

    def raw(self, idx: np.ndarray, value: np.ndarray, nbits: np.ndarray) -> None:
        """``nbits`` (0..63) raw bits of ``value`` per lane, most significant first."""
        nbits = np.asarray(nbits, np.int64)
        high = nbits > 32
        self._put(idx[high], value[high] >> _U(32), nbits[high] - 32)
        self._put(idx, value, np.minimum(nbits, 32))

    def _put(self, idx: np.ndarray, value: np.ndarray, nbits: np.ndarray) -> None:
        n = nbits.astype(np.uint64)
        self.rbuf[idx] = (self.rbuf[idx] << n) | (value & ((_U(1) << n) - _U(1)))
        self.rcnt[idx] += nbits
        while True:
            full = idx[self.rcnt[idx] >= 8]
            if full.size == 0:
                return
            self.rcnt[full] -= 8
            self.raw_bytes[full, self.rlen[full]] = ((self.rbuf[full] >> self.rcnt[full].astype(np.uint64)) & _U(0xFF)).astype(np.uint8)
            self.rlen[full] += 1
            self.rbuf[full] &= (_U(1) << self.rcnt[full].astype(np.uint64)) - _U(1)

    def finish(self, has_values: np.ndarray) -> list[bytes]:
        """Flush as :func:`encode_kernel` does: each lane's range-coder bytes, then its raw
        bytes last-first (b"" for a lane without values)."""
        idx = np.arange(self.low.size)
        pad = idx[self.rcnt > 0]
        self._put(pad, np.zeros(pad.size, np.uint64), 8 - self.rcnt[pad])
        self.low += self.rng - _U(1)
        for _ in range(5):
            self._shift_low(idx)
        return [
            self.rc[i, : self.pos[i]].tobytes() + self.raw_bytes[i, : self.rlen[i]][::-1].tobytes() if has_values[i] else b""
            for i in idx
        ]


class _NpDecoder:
    """Range-coder and raw-bit readers of many lanes, as :func:`decode_kernel` reads them."""

    def __init__(self, data: np.ndarray, offset: np.ndarray, nbytes: np.ndarray) -> None:
        self.data = data
        self.lo, self.hi = offset, offset + nbytes
        self.pos = offset.copy()
        self.code = np.zeros(offset.size, np.uint64)
        every = np.arange(offset.size)
        for _ in range(4):
            self.code = (self.code << _U(8)) | self._byte(every, self.pos)
            self.pos += 1
        self.rng = np.full(offset.size, 0xFFFFFFFF, np.uint64)
        self.rbuf = np.zeros(offset.size, np.uint64)
        self.rcnt = np.zeros(offset.size, np.int64)
        self.rpos = self.hi.copy()

    def _byte(self, idx: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Bytes at positions ``p`` of lanes ``idx``, zero outside each lane."""
        inside = (p >= self.lo[idx]) & (p < self.hi[idx])
        b = np.zeros(idx.size, np.uint64)
        b[inside] = self.data[p[inside]]
        return b

    def bit(self, idx: np.ndarray, p0: np.ndarray, _unused=None) -> np.ndarray:
        rng, code = self.rng[idx], self.code[idx]
        bound = (rng >> _U(_PROB_BITS)) * p0
        one = code >= bound
        self.code[idx] = np.where(one, code - bound, code)
        self.rng[idx] = np.where(one, rng - bound, bound)
        while True:
            small = idx[self.rng[idx] < _U(_TOP)]
            if small.size == 0:
                return one.astype(np.int64)
            self.rng[small] <<= _U(8)
            self.code[small] = ((self.code[small] << _U(8)) & _U(0xFFFFFFFF)) | self._byte(small, self.pos[small])
            self.pos[small] += 1

    def raw(self, idx: np.ndarray, nbits: np.ndarray) -> np.ndarray:
        nbits = np.asarray(nbits, np.int64)
        high = np.flatnonzero(nbits > 32)
        value = np.zeros(idx.size, np.uint64)
        value[high] = self._get(idx[high], nbits[high] - 32) << _U(32)
        return value | self._get(idx, np.minimum(nbits, 32))

    def _get(self, idx: np.ndarray, nbits: np.ndarray) -> np.ndarray:
        while True:
            short = idx[self.rcnt[idx] < nbits] if idx.size else idx
            if short.size == 0:
                break
            self.rpos[short] -= 1
            self.rbuf[short] = (self.rbuf[short] << _U(8)) | self._byte(short, self.rpos[short])
            self.rcnt[short] += 8
        self.rcnt[idx] -= nbits
        sh = self.rcnt[idx].astype(np.uint64)
        value = (self.rbuf[idx] >> sh) & ((_U(1) << nbits.astype(np.uint64)) - _U(1))
        self.rbuf[idx] &= (_U(1) << sh) - _U(1)
        return value


def _magnitude_bins(h: _History, idx: np.ndarray, cz: np.ndarray, coder, k: np.ndarray | None = None) -> np.ndarray:
    """The unary class bins (and escape) of lanes ``idx``; encodes ``k`` if given, else decodes it."""
    encoding = k is not None
    k_out = np.zeros(idx.size, np.int64)
    live = np.arange(idx.size)
    for j in range(_UNARY_MAX):
        if live.size == 0:
            break
        ctx = _UNARY_BASE + cz[live] * _UNARY_PER + min(j, _UNARY_PER - 1)
        more = h.code(idx[live], ctx, coder, (k[live] > j).astype(np.int64) if encoding else None)
        k_out[live] += more
        live = live[more != 0]
    esc = np.flatnonzero(k_out == _UNARY_MAX)
    if encoding:
        coder.raw(idx[esc], (k[esc] - _UNARY_MAX).astype(np.uint64), np.full(esc.size, _ESC_BITS))
        return k
    k_out[esc] += coder.raw(idx[esc], np.full(esc.size, _ESC_BITS)).astype(np.int64)
    return k_out


def _code_values(values: np.ndarray, seq: _Sequences, coder) -> None:
    """Every lane's values through ``coder`` (an encoder, or a counter of bins)."""
    h = _History(seq.lanes)
    for idx, flat in seq.steps():
        h.reset(idx[seq.reset[flat]])
        r = values[seq.pos[flat]]
        eu = r.view(np.uint64) - h.predict(idx).view(np.uint64)
        neg = eu.view(np.int64) < 0
        m = np.where(neg, _U(0) - eu, eu)
        cz = _np_zero_ctx(h.a1[idx], h.a2[idx])
        nz = (m != 0).astype(np.int64)
        h.code(idx, cz, coder, nz)
        sel = np.flatnonzero(nz)
        li = idx[sel]
        h.code(li, h.sign_ctx(li), coder, neg[sel].astype(np.int64))
        k = _np_bitlen(m[sel]) - 1
        _magnitude_bins(h, li, cz[sel], coder, k)
        coder.raw(li, m[sel], k)
        h.update(idx, r, m, np.where(nz == 0, 0, np.where(neg, -1, 1)))


def encode_numpy(values: np.ndarray, start, length, stride, lane_first, capacity: np.ndarray | None = None) -> tuple[list[bytes], np.ndarray]:
    """Reference of :func:`encode_kernel`: (each lane's bytes, b"" where it overflowed; status per lane)."""
    seq = _Sequences(start, length, stride, lane_first)
    cap = lane_capacity(seq.lane_len) if capacity is None else np.asarray(capacity, np.int64)
    enc = _NpEncoder(seq.lanes, int(lane_capacity(seq.lane_len).max(initial=0)))
    _code_values(np.asarray(values, np.int64), seq, enc)
    lanes = enc.finish(seq.lane_len > 0)
    status = np.where(np.array([len(b) for b in lanes], np.int64) > cap, OVERFLOW, OK).astype(np.int32)
    return [b if s == OK else b"" for b, s in zip(lanes, status)], status


def decode_numpy(data: np.ndarray, lane_offset, lane_bytes, start, length, stride, lane_first, extent: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Reference of :func:`decode_kernel`: (values int64 in the layout, status per lane)."""
    seq = _Sequences(start, length, stride, lane_first)
    data = np.asarray(data, np.uint8)
    off, nb = np.asarray(lane_offset, np.int64), np.asarray(lane_bytes, np.int64)
    dec = _NpDecoder(data, off, nb)
    h = _History(seq.lanes)
    out = np.zeros(int(seq.pos.max(initial=-1)) + 1 if extent is None else extent, np.int64)
    bad = np.zeros(seq.lanes, bool)
    for idx, flat in seq.steps():
        h.reset(idx[seq.reset[flat]])
        p = h.predict(idx)
        cz = _np_zero_ctx(h.a1[idx], h.a2[idx])
        nz = h.code(idx, cz, dec)
        sel = np.flatnonzero(nz)
        li = idx[sel]
        neg = h.code(li, h.sign_ctx(li), dec) != 0
        k = _magnitude_bins(h, li, cz[sel], dec)
        bad[li[k > 63]] = True
        k = np.minimum(k, 63)
        m_nz = (_U(1) << k.astype(np.uint64)) | dec.raw(li, k)
        half = _U(1 << 63)
        bad[li[(m_nz > half) | ((m_nz == half) & ~neg)]] = True
        m = np.zeros(idx.size, np.uint64)
        m[sel] = m_nz
        eu = m.copy()
        eu[sel] = np.where(neg, _U(0) - m_nz, m_nz)
        r = (eu + p.view(np.uint64)).view(np.int64)
        out[seq.pos[flat]] = r
        se = np.zeros(idx.size, np.int64)
        se[sel] = np.where(neg, -1, 1)
        h.update(idx, r, m, se)
    coded = seq.lane_len > 0
    bad |= coded & ((dec.pos != dec.rpos) | (dec.rbuf != 0) | (dec.code != dec.rng - _U(1)))
    bad |= ~coded & (nb != 0)
    return out, np.where(bad, CORRUPT, OK).astype(np.int32)


class _BinCounter:
    """Stands in for the range coder: counts the bins a decoder runs and their ideal cost."""

    def __init__(self, lanes: int) -> None:
        self.modelled = 0
        self.bypass = 0
        self.bits = np.zeros(lanes)

    def bit(self, idx: np.ndarray, p0: np.ndarray, bit: np.ndarray) -> np.ndarray:
        self.modelled += idx.size
        p = p0.astype(np.float64) / _ONE
        np.add.at(self.bits, idx, -np.log2(np.where(bit != 0, 1.0 - p, p)))
        return bit

    def raw(self, idx: np.ndarray, value: np.ndarray, nbits: np.ndarray) -> None:
        self.bypass += int(np.sum(nbits))
        np.add.at(self.bits, idx, nbits)


@dataclass(frozen=True)
class BinStats:
    """What coding some lanes takes: ``modelled`` bins and ``bypass`` (raw) bits, the decoder's
    work, and each lane's ideal code length in ``bits`` (-log2 p of every modelled bin plus
    the raw bits; the coded bytes add the range coder's rounding and 4-5 flush bytes a lane)."""

    modelled: int
    bypass: int
    bits: np.ndarray


def bin_stats(values: np.ndarray, start, length, stride, lane_first) -> BinStats:
    seq = _Sequences(start, length, stride, lane_first)
    counter = _BinCounter(seq.lanes)
    _code_values(np.asarray(values, np.int64), seq, counter)
    return BinStats(counter.modelled, counter.bypass, counter.bits)
