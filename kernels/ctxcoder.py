"""Context-modelled adaptive rANS coding of int64 streams, one thread per lane.

A *lane* is a run of consecutive streams that share one byte string; lanes are independent (no
lane reads another's data), so a batch of many clips' lanes encodes in parallel on a GPU and one
clip's lanes decode anywhere, the CPU included. Streams use the flat ``start``/``length``/
``stride`` layout of :class:`~mocap_archive.kernels.predict.StreamLayout` (value ``n`` of stream
``i`` at ``start[i] + n * stride[i]``); lane ``l`` holds streams ``lane_first[l] ..
lane_first[l + 1] - 1``. Every stream starts from the same model state, so grouping streams
into lanes changes only the per-lane overhead (a 4-byte state, one length each), never how a
value is modelled.

Per stream (with values): one raw flag bit, set when every value is zero; such a stream codes
nothing else (a quarter of the dev corpus' values and 44 % of the 1,950-frame CMU clip's sit
in them). Per value ``r`` of the other streams (integer arithmetic only, so every device writes
the same bytes):

1. an adaptive predictor (sign-sign LMS, order 2, weights in 1/64) takes out what is left of
   the residual's correlation with the two previous ones: ``e = r - p`` (mod 2**64);
2. the magnitude class ``c = bitlen(|e|)`` (0 for zero, up to 64) is one adaptive symbol
   ``s = min(c, 15)`` of a 16-letter alphabet; ``s = 15`` escapes to 6 raw bits of ``c - 15``;
   for ``c > 0`` the sign and the ``c - 1`` bits below the leading one follow as raw bits;
3. the symbol's model is chosen by context: the larger class of ``e[n-1]`` and ``e[n-2]``,
   capped at 7 (``NUM_CONTEXTS`` models a stream). A model is a cumulative frequency table
   of 15-bit probabilities, every letter keeping at least 1/32768; after each symbol every
   entry moves towards the coded letter's step by a shift ``rate = bitlen(count + 2) - 1``
   (1 at first, 6 from the 62nd symbol on), so young contexts learn fast. The tables start
   from trained priors (``_PRIOR_CUM``, count ``_PRIOR_COUNT``).

Symbols are coded with rANS (32-bit state, 16-bit renormalisation words): the decoder needs
one table search (15 compares, one SIMD compare on the CPU), one multiply and a table update
per value, no division and no per-bit loop. rANS codes in reverse, so the encoder runs each lane
twice: forward to model the symbols (their frequency and cumulative frequency go to a scratch
array, the raw bits to the lane's top), then backward to code them. A lane's bytes are the
rANS bytes (the final state, 4 bytes, then the words the decoder reads forward) followed by
the raw bytes last-first: the decoder reads from both ends towards the middle, and no length
is stored inside a lane. A lane without values has no bytes. ``benchmarks/coder.py`` records
the measurements behind each of these choices.

Decoding checks what it can without a checksum (the container has one): the two readers must
meet exactly, the raw padding bits be zero, the rANS state end where the encoder started it
(so a wrong value count fails), and no class pass 64 (or 64 stand for anything but -2**63);
otherwise the lane is CORRUPT. No read leaves the lane's bytes and every loop is bounded by
the lane's value count.

The decoder's hot loop is a native snippet (Warp's array indexing and vector code cost about
3x in it); on the CPU one thread decodes two lanes interleaved (their dependency chains
overlap; a lane that runs out hands its slot to the next), on a GPU one lane. ``encode_numpy`` / ``decode_numpy`` are the references: all lanes
step in lockstep over their values with masks, and give the kernels' bytes and values exactly.
"""

from __future__ import annotations

import string
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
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
    "letters",
]

wp.set_module_options({"enable_backward": False})

# per-lane status
OK, OVERFLOW, CORRUPT = 0, 1, 2

# ---- the model (format constants: changing any of them changes the bytes) ----------------

_PROB_BITS = 15
_ONE = 1 << _PROB_BITS
_SYMBOLS = 16  # magnitude classes 0..14 and the escape
_ESC = _SYMBOLS - 1
_ESC_BITS = 6  # raw bits of (class - _ESC) after the escape
_ADAPT = _ONE - _SYMBOLS  # the adaptive share of the probability mass (each letter keeps 1)
NUM_CONTEXTS = 8  # models a stream: the larger class of e[n-1], e[n-2], capped
_COUNT_TOP = 64  # a model's count + 2 stops here: rate 6
_LMS_SHIFT = 6
_LMS_MAX = 1 << _LMS_SHIFT  # weights stay in [-1, 1]
_HIST_MAX = 1 << 31  # |previous residual| seen by the predictor
_STATE_LOW = 1 << 16  # rANS state interval [2**16, 2**32); the encoder starts (and the decoder ends) here
#: Initial cumulative frequencies ``C[1..15]`` per context (``C[0] = 0``, ``C[16] = 2**15``;
#: letter ``k`` has ``C[k + 1] - C[k]``): the pooled letter frequencies of the 266 dev clips'
#: coded residuals at eps 0.01 (all-zero streams code none), after the predictor
#: (``benchmarks/coder.py --fit-priors`` prints them). A format constant: fitted once, never
#: refitted. Started with count 14 (first rate 4); fitted on half the dev clips, they coded
#: the other half in 2.419 bits/value (benchmarks/results/coder.md: against flat tables).
_PRIOR_CUM = (
    (26336, 31564, 32238, 32384, 32460, 32521, 32577, 32622, 32660, 32698, 32728, 32748, 32760, 32765, 32767),
    (14525, 28264, 31833, 32461, 32621, 32699, 32740, 32755, 32760, 32762, 32763, 32764, 32765, 32766, 32767),
    (7421, 18828, 28023, 31541, 32384, 32621, 32713, 32747, 32758, 32762, 32763, 32764, 32765, 32766, 32767),
    (3375, 9359, 18381, 27249, 31408, 32436, 32679, 32739, 32756, 32761, 32762, 32763, 32765, 32766, 32767),
    (1806, 4983, 10415, 18476, 27247, 31505, 32498, 32702, 32748, 32759, 32761, 32763, 32764, 32765, 32766),
    (1057, 2845, 5869, 11094, 19035, 27869, 31727, 32567, 32722, 32753, 32760, 32762, 32763, 32765, 32766),
    (685, 1718, 3452, 6468, 11763, 19965, 28448, 31892, 32598, 32734, 32757, 32760, 32762, 32765, 32766),
    (909, 1351, 2146, 3469, 5765, 9799, 16115, 23575, 28857, 31438, 32402, 32644, 32711, 32739, 32754),
)
_PRIOR_COUNT = 14
_ROW = 32  # uint16 entries a model row: C[0..16], count + 2, padding to 64 bytes


def _model_rows(cum: Sequence[Sequence[int]], count: int) -> np.ndarray:
    """The decoder's model rows (uint16 ``(NUM_CONTEXTS, _ROW)``) for priors ``cum``."""
    rows = np.zeros((NUM_CONTEXTS, _ROW), np.uint16)
    rows[:, 1:_SYMBOLS] = np.asarray(cum, np.int64)
    rows[:, _SYMBOLS] = _ONE
    rows[:, _SYMBOLS + 1] = count + 2
    return rows


#: ``_model_rows`` of the priors; :func:`bin_stats` and the benchmarks may pass others
_INIT_ROWS = _model_rows(_PRIOR_CUM, _PRIOR_COUNT)

#: Worst case of one value: a letter of probability 1/32768 (15 bits), the escape's 6 bits, a
#: sign and 63 bits, and a stream flag.
MAX_BYTES_PER_VALUE = 11
_LANE_SLACK = 8  # rANS state, last word, raw padding

_W_LMS_MAX = wp.constant(wp.int64(_LMS_MAX))
_W_HIST = wp.constant(wp.int64(_HIST_MAX))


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
        self._value_start: wp.array | None = None

    @property
    def num_lanes(self) -> int:
        return len(self.first_host) - 1

    @property
    def device(self) -> wp.Device:
        return self.streams.device

    @property
    def value_start(self) -> wp.array:
        """int64 (L,): each lane's first slot in the encoder's symbol scratch."""
        if self._value_start is None:
            start = np.cumsum(self.values) - self.values
            self._value_start = wp.array(start, dtype=wp.int64, device=self.device)
        return self._value_start


# ---- Warp: the encoder ----------------------------------------------------------------

_U16 = wp.types.vector(length=_SYMBOLS, dtype=wp.int16)
_W_K = wp.constant(_U16(*range(_SYMBOLS)))
_W_ADAPT = wp.constant(_U16(*([_ADAPT] * _SYMBOLS)))
_W_SIGN = wp.constant(_U16(*([15] * _SYMBOLS)))


@wp.func
def _adapt(c: _U16, s: int) -> _U16:
    """One model row after coding letter ``s``: entry ``k`` (1..15) moves towards ``k`` (``k <=
    s``) or ``_ADAPT + k`` by the count's rate; entry 0 holds the count + 2."""
    u = int(c[0])
    rate = 1 + int(u >= 4) + int(u >= 8) + int(u >= 16) + int(u >= 32) + int(u >= 64)
    t = wp.bit_and((_U16(wp.int16(s)) - _W_K) >> _W_SIGN, _W_ADAPT) + _W_K  # _ADAPT where k > s
    c = c + ((t - c) >> _U16(wp.int16(rate)))
    c[0] = wp.int16(wp.min(u + 1, _COUNT_TOP))
    return c


@wp.func
def _sgn(x: wp.int64) -> wp.int64:
    return wp.int64(int(x > wp.int64(0)) - int(x < wp.int64(0)))


@wp.func
def _bitlen(m: wp.uint64) -> int:
    k = int(0)
    while m != wp.uint64(0):
        m = m >> wp.uint64(1)
        k += 1
    return k


@wp.func
def _put_raw(out: wp.array(dtype=wp.uint8), buf: wp.uint64, cnt: int, rpos: wp.int64, floor: wp.int64, value: wp.uint64, nbits: int):
    """Append ``nbits`` <= 32 raw bits, most significant first; whole bytes go down from ``rpos``
    (not below ``floor``)."""
    buf = (buf << wp.uint64(nbits)) | (value & ((wp.uint64(1) << wp.uint64(nbits)) - wp.uint64(1)))
    cnt = cnt + nbits
    while cnt >= 8:
        cnt = cnt - 8
        rpos = rpos - wp.int64(1)
        if rpos >= floor:
            out[rpos] = wp.uint8((buf >> wp.uint64(cnt)) & wp.uint64(0xFF))
    return buf & ((wp.uint64(1) << wp.uint64(cnt)) - wp.uint64(1)), cnt, rpos


@wp.func
def _all_zero(values: wp.array(dtype=wp.int64), start: int, length: int, stride: int) -> int:
    for n in range(length):
        if values[start + n * stride] != wp.int64(0):
            return 0
    return 1


@wp.kernel
def encode_kernel(
    values: wp.array(dtype=wp.int64),
    stream_start: wp.array(dtype=wp.int32),
    stream_length: wp.array(dtype=wp.int32),
    stream_stride: wp.array(dtype=wp.int32),
    lane_first: wp.array(dtype=wp.int32),
    value_start: wp.array(dtype=wp.int64),
    init: wp.array(dtype=_U16),
    out_offset: wp.array(dtype=wp.int64),
    out_capacity: wp.array(dtype=wp.int64),
    model: wp.array(dtype=_U16),
    symbols: wp.array(dtype=wp.uint32),
    # outputs
    out: wp.array(dtype=wp.uint8),
    nbytes: wp.array(dtype=wp.int64),
    status: wp.array(dtype=wp.int32),
):
    """One lane's streams into ``out[out_offset[l] :]``: ``nbytes[l]`` bytes, or OVERFLOW
    (nothing is written outside the lane's capacity)."""
    lane = wp.tid()
    mb = lane * NUM_CONTEXTS  # this lane's models
    base = out_offset[lane]
    top = base + out_capacity[lane]
    nbytes[lane] = wp.int64(0)
    status[lane] = OK
    v0 = value_start[lane]
    vi = v0  # next symbol slot
    rbuf = wp.uint64(0)
    rcnt = int(0)
    rpos = top
    coded = int(0)
    # pass 1, forward: model every value; letters to the scratch, raw bits down from the top
    for st in range(lane_first[lane], lane_first[lane + 1]):
        start = stream_start[st]
        length = stream_length[st]
        stride = stream_stride[st]
        if length == 0:
            continue
        coded = 1
        zero = _all_zero(values, start, length, stride)
        rbuf, rcnt, rpos = _put_raw(out, rbuf, rcnt, rpos, base, wp.uint64(zero), 1)
        if zero != 0:
            continue
        for ci in range(NUM_CONTEXTS):
            model[mb + ci] = init[ci]
        k1 = int(0)
        kmax = int(0)
        r1 = wp.int64(0)
        r2 = wp.int64(0)
        w1 = wp.int64(0)
        w2 = wp.int64(0)
        for n in range(length):
            r = values[start + n * stride]
            p = (w1 * r1 + w2 * r2 + wp.int64(1 << (_LMS_SHIFT - 1))) >> wp.int64(_LMS_SHIFT)
            eu = wp.uint64(r) - wp.uint64(p)
            neg = int(wp.int64(eu) < wp.int64(0))
            m = eu
            if neg != 0:
                m = wp.uint64(0) - eu
            cls = _bitlen(m)
            s = wp.min(cls, _ESC)
            c = model[mb + kmax]
            lo = int(0)
            if s > 0:
                lo = int(c[s])
            hi = _ONE
            if s < _ESC:
                hi = int(c[s + 1])
            symbols[vi] = wp.uint32(lo) | (wp.uint32(hi - lo) << wp.uint32(16))
            vi += wp.int64(1)
            model[mb + kmax] = _adapt(c, s)
            if s == _ESC:
                rbuf, rcnt, rpos = _put_raw(out, rbuf, rcnt, rpos, base, wp.uint64(cls - _ESC), _ESC_BITS)
            if cls > 0:
                rbuf, rcnt, rpos = _put_raw(out, rbuf, rcnt, rpos, base, wp.uint64(neg), 1)
                k = cls - 1
                if k > 32:
                    rbuf, rcnt, rpos = _put_raw(out, rbuf, rcnt, rpos, base, m >> wp.uint64(32), k - 32)
                    k = 32
                rbuf, rcnt, rpos = _put_raw(out, rbuf, rcnt, rpos, base, m, k)
            se = wp.int64(0)
            if m != wp.uint64(0):
                se = wp.int64(1 - 2 * neg)
            w1 = wp.clamp(w1 + se * _sgn(r1), -_W_LMS_MAX, _W_LMS_MAX)
            w2 = wp.clamp(w2 + se * _sgn(r2), -_W_LMS_MAX, _W_LMS_MAX)
            r2 = r1
            r1 = wp.clamp(r, -_W_HIST, _W_HIST)
            kc = wp.min(cls, NUM_CONTEXTS - 1)
            kmax = wp.max(kc, k1)
            k1 = kc
    if coded == 0:
        return
    if rcnt > 0:  # pad the last raw byte with zeros
        rbuf, rcnt, rpos = _put_raw(out, rbuf, rcnt, rpos, base, wp.uint64(0), 8 - rcnt)
    # pass 2, backward: rANS, 16-bit words down from the raw bytes, the final state below them
    x = wp.uint32(_STATE_LOW)
    wpos = rpos
    j = vi
    while j > v0:
        j -= wp.int64(1)
        sym = symbols[j]
        f = sym >> wp.uint32(16)
        if x >= (f << wp.uint32(32 - _PROB_BITS)):
            wpos -= wp.int64(2)
            if wpos >= base:
                out[wpos] = wp.uint8(x & wp.uint32(0xFF))
                out[wpos + wp.int64(1)] = wp.uint8((x >> wp.uint32(8)) & wp.uint32(0xFF))
            x = x >> wp.uint32(16)
        x = ((x / f) << wp.uint32(_PROB_BITS)) + (x % f) + (sym & wp.uint32(0xFFFF))
    wpos -= wp.int64(4)
    if wpos < base:
        status[lane] = OVERFLOW
        return
    for i in range(4):
        out[wpos + wp.int64(i)] = wp.uint8((x >> wp.uint32(8 * i)) & wp.uint32(0xFF))
    total = top - wpos
    for i in range(int(total)):  # down to the lane's start (dest <= source)
        out[base + wp.int64(i)] = out[wpos + wp.int64(i)]
    nbytes[lane] = total


# ---- Warp: the decoder (native) ------------------------------------------------------------

_DECODE = string.Template(r"""
#if defined(__CUDA_ARCH__)
#define CTX_CLZ32(v) __clz((int)(v))
#define CTX_INLINE __device__ __forceinline__
#define CTX_COLD __device__ __noinline__
#else
#define CTX_CLZ32(v) __builtin_clz(v)
#define CTX_INLINE __attribute__((always_inline))
#define CTX_COLD __attribute__((noinline, cold))
#endif
// the next n <= 57 raw bits (n = 0 gives 0)
#define CTX_TAKE(dst, n) do { dst = (CtxRaw::raw64(d, len, bits) >> 1) >> (63 - (n)); bits += (n); } while (0)
// an escaped value: the class in 6 raw bits, then the sign and up to 63 bits
struct CtxEscape { unsigned long long v, bits; int cls, bad; };
struct CtxRaw {
// 64 raw bits from raw bit ``bits`` on, first bit highest: the raw bytes sit last-first at the
// lane's end, so one little-endian load holds 8 of them in order; zero bytes past the lane
static CTX_INLINE unsigned long long raw64(const unsigned char* d, unsigned long long len, unsigned long long bits) {
    const unsigned long long k = bits >> 3;
    unsigned long long w = 0;
#if !defined(__CUDA_ARCH__)
    if (k + 8 <= len) {
        __builtin_memcpy(&w, d + (len - 8 - k), 8);
        return w << (bits & 7);
    }
#endif
    for (unsigned long long j = 0; j < 8; ++j) {
        const unsigned long long p = len - 1 - k - j;  // wraps past the lane's start: read as 0
        w = (w << 8) | (p < len ? d[p] : 0u);
    }
    return w << (bits & 7);
}
static CTX_COLD CtxEscape escape(const unsigned char* d, unsigned long long len, unsigned long long bits) {
    CtxEscape r;
    unsigned long long t;
    CTX_TAKE(t, $ESC_BITS);
    r.cls = $ESC + (int)t;
    r.bad = r.cls > 64;
    if (r.bad) r.cls = 64;
    r.v = 0;
    for (int k = r.cls; k > 0;) {
        const int n = k < 32 ? k : 32;
        CTX_TAKE(t, n);
        r.v = (r.v << n) | t;
        k -= n;
    }
    if (r.cls == 64 && r.v != 1ull << 63) r.bad = 1;  // only -2**63 has class 64
    r.bits = bits;
    return r;
}
};
// one lane's readers and the stream it is on; values go to out as e (before the predictor)
struct Lane {
    const unsigned char* d;  // the lane's bytes
    unsigned long long len, pos, bits;  // rANS reader at pos; raw bits read so far, from the end
    long long* out;
    long long stride;
    unsigned short* model;
    unsigned x;
    int bad, kmax, k1, st, s1, left, length, coded;
    CTX_INLINE unsigned byte_at(unsigned long long p) const { return p < len ? (unsigned)d[p] : 0u; }
    CTX_INLINE void step() {
        unsigned short* C = model + $ROW * kmax;
        const unsigned slot = x & $SLOT;
        const unsigned u = C[$COUNT];
        const int rate = 31 - CTX_CLZ32(u);
#if defined(__CUDA_ARCH__)
        int s = 0;
        #pragma unroll
        for (int k = 1; k < $ESC + 1; ++k) s += C[k] <= slot;
        const unsigned lo = C[s], hi = C[s + 1];
        #pragma unroll
        for (int k = 1; k < $ESC + 1; ++k) {
            const int t = (k > s ? $ADAPT : 0) + k;
            C[k] = (unsigned short)((int)C[k] + ((t - (int)C[k]) >> rate));
        }
#else
        typedef short v16 __attribute__((ext_vector_type(16)));
        typedef bool b16 __attribute__((ext_vector_type(16)));
        v16 c;
        __builtin_memcpy(&c, C, 32);
        const int s = $ESC - __builtin_popcount(__builtin_bit_cast(unsigned short, __builtin_convertvector(c > (short)slot, b16)));
        const unsigned lo = C[s], hi = C[s + 1];
        const v16 kv = {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15};
        const v16 t = ((kv > (short)s) & (short)$ADAPT) + kv;
        c += (t - c) >> (short)rate;
        __builtin_memcpy(C, &c, 32);
#endif
        C[$COUNT] = (unsigned short)(u + (u < $COUNT_TOP));
        x = (hi - lo) * (x >> $PROB_BITS) + slot - lo;
        {  // renormalise without a branch: whether it reads is data, which a branch mispredicts
            const unsigned w = pos + 2 <= len ? (unsigned)d[pos] | (unsigned)d[pos + 1] << 8 : byte_at(pos) | byte_at(pos + 1) << 8;
            const bool more = x < $STATE_LOW;
            x = more ? (x << 16) | w : x;
            pos += more ? 2 : 0;
        }
        int cls = s;
        unsigned long long v;
        if (s == $ESC) {
            const CtxEscape e = CtxRaw::escape(d, len, bits);
            bits = e.bits;
            bad |= e.bad;
            cls = e.cls;
            v = e.v;
        } else {
            CTX_TAKE(v, s);
        }
        // v: the sign, then the bits below the leading one
        const unsigned long long half = cls ? 1ull << (cls - 1) : 0ull;
        const unsigned long long neg = 0ull - (unsigned long long)((v & half) != 0);
        *out = (long long)((((v & (half - 1)) | half) ^ neg) - neg);
        out += stride;
        const int kc = cls < $CTX_TOP ? cls : $CTX_TOP;
        kmax = kc > k1 ? kc : k1;
        k1 = kc;
    }
    CTX_INLINE void begin(const unsigned char* data, long long lo, long long nbytes, int s0, int s1_) {
        d = data + lo; len = (unsigned long long)nbytes; st = s0; s1 = s1_; left = length = coded = bad = 0;
        x = byte_at(0) | byte_at(1) << 8 | byte_at(2) << 16 | byte_at(3) << 24;
        pos = 4; bits = 0;
    }
    // moves to the next stream holding coded values; false when the lane has none left
    // (all-zero streams are written here)
    CTX_INLINE bool next(const unsigned short* init, long long* values, const int* sstart, const int* slen, const int* sstride) {
        while (left == 0) {
            if (st >= s1) return false;
            const int n = slen[st];
            out = values + sstart[st];
            stride = sstride[st];
            ++st;
            if (n == 0) continue;
            coded = 1;
            unsigned long long zero;
            CTX_TAKE(zero, 1);
            if (zero) {
                for (int i = 0; i < n; ++i) out[i * stride] = 0;
                continue;
            }
            left = length = n;
            for (int i = 0; i < $ROWS; ++i) model[i] = init[i];
            kmax = k1 = 0;
        }
        return true;
    }
    // the readers meet exactly, the padding bits are zero and the state is where the encoder began
    CTX_INLINE int status() const {
        const unsigned long long raw = (bits + 7) >> 3;
        const unsigned long long padding = (CtxRaw::raw64(d, len, bits) >> 1) >> (63 - (raw * 8 - bits));
        return bad || x != $STATE_LOW || pos + raw != len || padding;
    }
};
// the predictor over a stream whose residuals e are decoded, in place: e -> r
struct Lms {
    long long* o;
    long long stride, r1, r2, w1, w2, g1, g2;
    CTX_INLINE Lms(const Lane& l) : o(l.out - l.length * l.stride), stride(l.stride), r1(0), r2(0), w1(0), w2(0), g1(0), g2(0) {}
    CTX_INLINE void step() {
        const long long e = *o;
        const long long r = (long long)((unsigned long long)e + (unsigned long long)((w1 * r1 + w2 * r2 + $LMS_ROUND) >> $LMS_SHIFT));
        *o = r;
        o += stride;
        const long long se = (e > 0) - (e < 0);
        w1 += se * g1; w1 = w1 < -$LMS_MAX ? -$LMS_MAX : (w1 > $LMS_MAX ? $LMS_MAX : w1);
        w2 += se * g2; w2 = w2 < -$LMS_MAX ? -$LMS_MAX : (w2 > $LMS_MAX ? $LMS_MAX : w2);
        r2 = r1;
        r1 = r < -$HIST ? -$HIST : (r > $HIST ? $HIST : r);
        g2 = g1;
        g1 = (r1 > 0) - (r1 < 0);
    }
};
const unsigned short* in = init.data;
long long* vals = values.data;
const int* sst = stream_start.data;
const int* sln = stream_length.data;
const int* ssd = stream_stride.data;
// lanes [lane_begin, lane_end), ``slots`` (1 or 2) at a time: a slot whose lane runs out of
// coded streams takes the next lane, so two lanes are interleaved for as long as any are left
Lane L[2];
unsigned short models[2][$ROWS];
L[0].model = models[0];
L[1].model = models[1];
int id[2] = {-1, -1};
int todo = lane_begin;
while (true) {
    for (int j = 0; j < slots; ++j) {
        while (id[j] < 0 || !L[j].next(in, vals, sst, sln, ssd)) {
            if (id[j] >= 0)  // a lane without values has no bytes
                status.data[id[j]] = (L[j].coded ? L[j].status() : L[j].len != 0) ? $CORRUPT : $OK;
            id[j] = -1;
            if (todo >= lane_end) break;
            id[j] = todo++;
            L[j].begin(data.data, lane_offset.data[id[j]], lane_bytes.data[id[j]], lane_first.data[id[j]], lane_first.data[id[j] + 1]);
        }
    }
    if (id[0] < 0 && (slots == 1 || id[1] < 0)) break;
    if (slots == 2 && id[0] >= 0 && id[1] >= 0) {  // both slots a value at a time
        const int n = L[0].left < L[1].left ? L[0].left : L[1].left;
        Lane a = L[0], b = L[1];
        for (int i = 0; i < n; ++i) { a.step(); b.step(); }
        a.left -= n;
        b.left -= n;
        if (a.left == 0 && b.left == 0 && a.length == b.length) {  // both streams done: their predictors together
            Lms p(a), q(b);
            for (int i = a.length; i > 0; --i) { p.step(); q.step(); }
        } else {
            if (a.left == 0) { Lms p(a); for (int i = a.length; i > 0; --i) p.step(); }
            if (b.left == 0) { Lms q(b); for (int i = b.length; i > 0; --i) q.step(); }
        }
        L[0] = a;
        L[1] = b;
    } else {  // one lane left: its stream alone
        const int j = id[0] >= 0 ? 0 : 1;
        Lane a = L[j];
        for (int i = a.left; i > 0; --i) a.step();
        a.left = 0;
        Lms p(a);
        for (int i = a.length; i > 0; --i) p.step();
        L[j] = a;
    }
}
#undef CTX_TAKE
#undef CTX_CLZ32
#undef CTX_INLINE
#undef CTX_COLD
""").substitute(
    ROW=_ROW, ROWS=_ROW * NUM_CONTEXTS, COUNT=_SYMBOLS + 1, COUNT_TOP=_COUNT_TOP, SLOT=_ONE - 1, ESC=_ESC,
    ESC_BITS=_ESC_BITS, ADAPT=_ADAPT, PROB_BITS=_PROB_BITS, STATE_LOW=f"{_STATE_LOW}u", CTX_TOP=NUM_CONTEXTS - 1,
    LMS_SHIFT=_LMS_SHIFT, LMS_ROUND=1 << (_LMS_SHIFT - 1), LMS_MAX=_LMS_MAX, HIST=f"{_HIST_MAX}ll", OK=OK, CORRUPT=CORRUPT,
)


@wp.func_native(_DECODE)
def _decode_lanes(
    data: wp.array(dtype=wp.uint8), lane_offset: wp.array(dtype=wp.int64), lane_bytes: wp.array(dtype=wp.int64),
    stream_start: wp.array(dtype=wp.int32), stream_length: wp.array(dtype=wp.int32), stream_stride: wp.array(dtype=wp.int32),
    lane_first: wp.array(dtype=wp.int32), init: wp.array(dtype=wp.uint16), values: wp.array(dtype=wp.int64),
    status: wp.array(dtype=wp.int32), lane_begin: int, lane_end: int, slots: int,
): ...


@wp.kernel
def decode_kernel(
    data: wp.array(dtype=wp.uint8),
    lane_offset: wp.array(dtype=wp.int64),
    lane_bytes: wp.array(dtype=wp.int64),
    stream_start: wp.array(dtype=wp.int32),
    stream_length: wp.array(dtype=wp.int32),
    stream_stride: wp.array(dtype=wp.int32),
    lane_first: wp.array(dtype=wp.int32),
    init: wp.array(dtype=wp.uint16),
    first_lane: int,
    end_lane: int,
    per_thread: int,
    # outputs
    values: wp.array(dtype=wp.int64),
    status: wp.array(dtype=wp.int32),
):
    """Inverse of :func:`encode_kernel` for lanes ``first_lane .. end_lane - 1``, ``per_thread``
    consecutive ones a thread (one: a GPU's thread a lane; more: two at a time, interleaved)."""
    a = first_lane + wp.tid() * per_thread
    b = wp.min(a + per_thread, end_lane)
    slots = 2
    if per_thread == 1:
        slots = 1
    _decode_lanes(data, lane_offset, lane_bytes, stream_start, stream_length, stream_stride, lane_first, init, values,
                  status, a, b, slots)


# ---- launch wrappers ---------------------------------------------------------------------

_INIT_ARRAYS: dict[tuple[str, bytes], wp.array] = {}
_pool: ThreadPoolExecutor | None = None


def _init(device: wp.Device, rows: np.ndarray, dtype) -> wp.array:
    """Model rows on ``device`` (uploaded once per device and table)."""
    key = (f"{device}:{dtype.__name__}", rows.tobytes())
    if key not in _INIT_ARRAYS:
        data = rows[:, :_SYMBOLS].copy().view(np.int16) if dtype is _U16 else rows.reshape(-1)
        if dtype is _U16:  # the encoder's rows keep the count + 2 in entry 0
            data[:, 0] = rows[:, _SYMBOLS + 1]
        _INIT_ARRAYS[key] = wp.array(data, dtype=dtype, device=device)
    return _INIT_ARRAYS[key]


def encode(
    values: wp.array, lanes: LaneLayout, out_offset: wp.array, out_capacity: wp.array, out: wp.array
) -> tuple[wp.array, wp.array]:
    """Code every lane of ``lanes`` into ``out`` (uint8) at ``out_offset`` (int64, per lane),
    at most ``out_capacity`` (int64) bytes each, on ``values``' device.

    Returns ``nbytes`` (int64, per lane) and ``status`` (int32, per lane: OK, or OVERFLOW
    where a lane needed more than its capacity; :func:`lane_capacity` never overflows), so a
    caller can compact the lanes on the device and download only coded bytes. A scratch of
    4 bytes a value holds the modelled symbols between the encoder's two passes.
    """
    dev = values.device
    s = lanes.streams
    check_array("values", values, wp.int64, lanes.device, s.extent)
    for name, arr in (("out_offset", out_offset), ("out_capacity", out_capacity)):
        check_array(name, arr, wp.int64, dev, lanes.num_lanes)
    check_array("out", out, wp.uint8, dev, 0)
    nbytes = wp.empty(lanes.num_lanes, dtype=wp.int64, device=dev)
    status = wp.empty(lanes.num_lanes, dtype=wp.int32, device=dev)
    model = wp.empty(lanes.num_lanes * NUM_CONTEXTS, dtype=_U16, device=dev)
    symbols = wp.empty(max(int(lanes.values.sum()), 1), dtype=wp.uint32, device=dev)
    wp.launch(
        encode_kernel,
        dim=lanes.num_lanes,
        inputs=[values, s.start, s.length, s.stride, lanes.lane_first, lanes.value_start, _init(dev, _INIT_ROWS, _U16),
                out_offset, out_capacity, model, symbols],
        outputs=[out, nbytes, status],
        device=dev,
    )
    return nbytes, status


def decode(
    data: wp.array, lane_offset: wp.array, lane_bytes: wp.array, lanes: LaneLayout, values: wp.array | None = None,
    *, threads: int = 1,
) -> tuple[wp.array, wp.array]:
    """Inverse of :func:`encode`: ``(values, status)`` with values (int64) in the layout's
    positions and a per-lane status (OK or CORRUPT). Lane ``l``'s bytes are
    ``data[lane_offset[l] : lane_offset[l] + lane_bytes[l]]``, which the caller keeps inside
    ``data`` (the kernel reads nothing outside them).

    On the CPU a thread decodes two lanes at a time, and ``threads`` > 1 splits the lanes over
    that many Warp launches on a thread pool (a CPU launch runs on one thread and releases the
    GIL).
    """
    dev = data.device
    s = lanes.streams
    values, status = decode_outputs(data, lane_offset, lane_bytes, lanes, values)
    inputs = [data, lane_offset, lane_bytes, s.start, s.length, s.stride, lanes.lane_first, _init(dev, _INIT_ROWS, wp.uint16)]

    def run(span: tuple[int, int]) -> None:
        a, b = span
        per = b - a if dev.is_cpu else 1  # the CPU: one thread for the span
        wp.launch(decode_kernel, dim=(b - a) // per, inputs=[*inputs, a, b, per], outputs=[values, status], device=dev)

    spans = _spans(lane_bytes.numpy(), threads if dev.is_cpu else 1)
    if len(spans) > 1:
        global _pool
        if _pool is None:
            _pool = ThreadPoolExecutor(thread_name_prefix="mocap-ctx")
        list(_pool.map(run, spans))
    elif spans:
        run(spans[0])
    return values, status


def decode_outputs(
    data: wp.array, lane_offset: wp.array, lane_bytes: wp.array, lanes: LaneLayout, values: wp.array | None
) -> tuple[wp.array, wp.array]:
    """A lane decoder's inputs checked against ``lanes``, and its outputs: ``values`` (new,
    zeroed, when None) and an uninitialised per-lane ``status`` (both ctx formats' decoders)."""
    dev = data.device
    check_array("data", data, wp.uint8, lanes.device, 0)
    for name, arr in (("lane_offset", lane_offset), ("lane_bytes", lane_bytes)):
        check_array(name, arr, wp.int64, dev, lanes.num_lanes)
    if values is None:
        values = wp.zeros(lanes.streams.extent, dtype=wp.int64, device=dev)
    check_array("values", values, wp.int64, dev, lanes.streams.extent)
    return values, wp.empty(lanes.num_lanes, dtype=wp.int32, device=dev)


def _spans(lane_bytes: np.ndarray, threads: int) -> list[tuple[int, int]]:
    """Lane ranges of about equal byte counts (at least two lanes each), one a thread: a lane's
    work follows its bytes (its all-zero streams cost a flag bit and a fill)."""
    lanes = len(lane_bytes)
    parts = max(1, min(threads, lanes // 2))
    if parts == 1:
        return [(0, lanes)] if lanes else []
    ends = np.searchsorted(np.cumsum(lane_bytes), np.arange(1, parts) * lane_bytes.sum() / parts)
    cuts = sorted({0, lanes, *(int(e) + 1 for e in ends)})
    return [(a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]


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
_K = np.arange(_SYMBOLS, dtype=np.int64)


def _np_bitlen(m: np.ndarray) -> np.ndarray:
    k = np.zeros(m.shape, np.int64)
    m = m.astype(np.uint64, copy=True)
    for sh in (32, 16, 8, 4, 2, 1):
        big = m >= _U(1 << sh)
        k[big] += sh
        m[big] >>= _U(sh)
    return k + (m > 0)


class _Sequences:
    """Each lane's values in coding order: flat positions, stream starts and all-zero streams."""

    def __init__(self, values: np.ndarray | None, start, length, stride, lane_first) -> None:
        start, length, stride, first = (np.asarray(a, np.int64).reshape(-1) for a in (start, length, stride, lane_first))
        per_stream = [s + np.arange(n) * d for s, n, d in zip(start.tolist(), length.tolist(), stride.tolist())]
        self.pos = np.concatenate(per_stream) if per_stream else np.zeros(0, np.int64)
        self.stream = np.repeat(np.arange(length.size), length)
        self.begin = np.zeros(self.pos.size, bool)
        self.begin[(np.cumsum(length) - length)[length > 0]] = True
        if values is not None:  # the encoder's flags: streams whose values are all zero
            nonzero = np.zeros(length.size, bool)
            np.logical_or.at(nonzero, self.stream, values[self.pos] != 0)
            self.zero = ~nonzero
        self.starts, self.lengths, self.strides = start, length, stride
        self.lane_len = _lane_values_host(length, first)
        self.lane_off = np.concatenate([[0], np.cumsum(length)])[first[:-1]]
        self.lanes = first.size - 1

    def steps(self):
        """(active lanes, their flat sequence indices) for every step of the longest lane."""
        for t in range(int(self.lane_len.max(initial=0))):
            idx = np.flatnonzero(self.lane_len > t)
            yield idx, self.lane_off[idx] + t


class _Models:
    """Per lane: the models (``C[0..15]`` and count + 2 a context) and the predictor's and the
    contexts' state of the stream the lane is on."""

    def __init__(self, lanes: int, rows: np.ndarray) -> None:
        self.rows = rows.astype(np.int64)
        self.cum = np.tile(self.rows[None, :, :_SYMBOLS], (lanes, 1, 1))
        self.count = np.tile(self.rows[None, :, _SYMBOLS + 1], (lanes, 1))
        self.r1, self.r2, self.w1, self.w2, self.k1, self.kmax = (np.zeros(lanes, np.int64) for _ in range(6))

    def reset(self, idx: np.ndarray) -> None:
        self.cum[idx] = self.rows[:, :_SYMBOLS]
        self.count[idx] = self.rows[:, _SYMBOLS + 1]
        for a in (self.r1, self.r2, self.w1, self.w2, self.k1, self.kmax):
            a[idx] = 0

    def table(self, idx: np.ndarray) -> np.ndarray:
        return self.cum[idx, self.kmax[idx]]

    def adapt(self, idx: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo, frequency) of letter ``s`` in each lane's current model, which then adapts."""
        ctx = self.kmax[idx]
        c = self.cum[idx, ctx]
        rows = np.arange(idx.size)
        lo = c[rows, s]
        hi = np.where(s < _ESC, c[rows, np.minimum(s + 1, _ESC)], _ONE)
        u = self.count[idx, ctx]
        rate = _np_bitlen(u) - 1
        t = np.where(_K[None, :] > s[:, None], _ADAPT, 0) + _K
        self.cum[idx, ctx] = c + ((t - c) >> rate[:, None])
        self.count[idx, ctx] = np.minimum(u + 1, _COUNT_TOP)
        return lo, hi - lo

    def next_class(self, idx: np.ndarray, cls: np.ndarray) -> None:
        kc = np.minimum(cls, NUM_CONTEXTS - 1)
        self.kmax[idx] = np.maximum(kc, self.k1[idx])
        self.k1[idx] = kc


def _lms_predict(w1: np.ndarray, r1: np.ndarray, w2: np.ndarray, r2: np.ndarray) -> np.ndarray:
    return (w1 * r1 + w2 * r2 + (1 << (_LMS_SHIFT - 1))) >> _LMS_SHIFT


def _lms_update(w1, r1, w2, r2, e: np.ndarray, r: np.ndarray):
    """Sign-sign LMS step after ``r`` (residual ``e``): the new (w1, r1, w2, r2)."""
    se = np.sign(e)
    w1 = np.clip(w1 + se * np.sign(r1), -_LMS_MAX, _LMS_MAX)
    w2 = np.clip(w2 + se * np.sign(r2), -_LMS_MAX, _LMS_MAX)
    return w1, np.clip(r, -_HIST_MAX, _HIST_MAX), w2, r1


class _RawWriter:
    """Each lane's raw bit string, bytes in the order the kernel writes them (down from the top)."""

    def __init__(self, lanes: int) -> None:
        self.bytes: list[list[int]] = [[] for _ in range(lanes)]
        self.buf = np.zeros(lanes, np.uint64)
        self.cnt = np.zeros(lanes, np.int64)
        self.bits = np.zeros(lanes, np.int64)

    def put(self, idx: np.ndarray, value: np.ndarray, nbits: np.ndarray) -> None:
        """``nbits`` (0..64) raw bits of ``value`` per lane, most significant first."""
        nbits = np.broadcast_to(np.asarray(nbits, np.int64), idx.shape)
        value = np.broadcast_to(np.asarray(value, np.uint64), idx.shape)
        high = nbits > 32
        self._put(idx[high], value[high] >> _U(32), nbits[high] - 32)
        self._put(idx, value, np.minimum(nbits, 32))

    def _put(self, idx: np.ndarray, value: np.ndarray, nbits: np.ndarray) -> None:
        n = nbits.astype(np.uint64)
        self.buf[idx] = (self.buf[idx] << n) | (value & ((_U(1) << n) - _U(1)))
        self.cnt[idx] += nbits
        self.bits[idx] += nbits
        while True:
            full = idx[self.cnt[idx] >= 8]
            if full.size == 0:
                return
            self.cnt[full] -= 8
            for i, b in zip(full.tolist(), ((self.buf[full] >> self.cnt[full].astype(np.uint64)) & _U(0xFF)).tolist()):
                self.bytes[i].append(b)
            self.buf[full] &= (_U(1) << self.cnt[full].astype(np.uint64)) - _U(1)

    def finish(self) -> list[bytes]:
        """Pad each lane's last byte with zeros; each lane's raw bytes as they sit in the lane."""
        pad = np.flatnonzero(self.cnt > 0)
        self._put(pad, np.zeros(pad.size, np.uint64), 8 - self.cnt[pad])
        return [bytes(b[::-1]) for b in self.bytes]


def _model_values(values: np.ndarray, seq: _Sequences, rows: np.ndarray,
                  record: list | None = None) -> tuple[list[list[int]], _RawWriter]:
    """The encoder's first pass: each lane's symbols (``lo | frequency << 16``) and raw bits;
    ``record`` collects each coded value's (context, letter) arrays, step by step."""
    models = _Models(seq.lanes, rows)
    raw = _RawWriter(seq.lanes)
    symbols: list[list[int]] = [[] for _ in range(seq.lanes)]
    for idx, flat in seq.steps():
        first = seq.begin[flat]
        zero = seq.zero[seq.stream[flat]]
        raw.put(idx[first], zero[first].astype(np.uint64), 1)
        models.reset(idx[first])
        live = ~zero
        idx, flat = idx[live], flat[live]
        r = values[seq.pos[flat]]
        w1, r1, w2, r2 = models.w1[idx], models.r1[idx], models.w2[idx], models.r2[idx]
        eu = r.view(np.uint64) - _lms_predict(w1, r1, w2, r2).view(np.uint64)
        e = eu.view(np.int64)
        neg = e < 0
        m = np.where(neg, _U(0) - eu, eu)
        cls = _np_bitlen(m)
        s = np.minimum(cls, _ESC)
        if record is not None:
            record.append((models.kmax[idx].copy(), s))
        lo, f = models.adapt(idx, s)
        for i, v in zip(idx.tolist(), (lo | (f << 16)).tolist()):
            symbols[i].append(v)
        esc = s == _ESC
        raw.put(idx[esc], (cls[esc] - _ESC).astype(np.uint64), _ESC_BITS)
        nz = cls > 0
        raw.put(idx[nz], neg[nz].astype(np.uint64), 1)
        raw.put(idx[nz], m[nz], cls[nz] - 1)
        models.w1[idx], models.r1[idx], models.w2[idx], models.r2[idx] = _lms_update(w1, r1, w2, r2, e, r)
        models.next_class(idx, cls)
    return symbols, raw


def _rans_bytes(symbols: list[int]) -> bytes:
    """The encoder's second pass over one lane's symbols: the final state, then the words as
    the decoder reads them."""
    x = _STATE_LOW
    words: list[int] = []
    for sym in reversed(symbols):
        lo, f = sym & 0xFFFF, sym >> 16
        if x >= f << (32 - _PROB_BITS):
            words.append(x & 0xFFFF)
            x >>= 16
        x = ((x // f) << _PROB_BITS) + x % f + lo
    return np.array([x], "<u4").tobytes() + np.array(words[::-1], "<u2").tobytes()


def encode_numpy(values: np.ndarray, start, length, stride, lane_first, capacity: np.ndarray | None = None) -> tuple[list[bytes], np.ndarray]:
    """Reference of :func:`encode_kernel`: (each lane's bytes, b"" where it overflowed; status per lane)."""
    values = np.asarray(values, np.int64)
    seq = _Sequences(values, start, length, stride, lane_first)
    cap = lane_capacity(seq.lane_len) if capacity is None else np.asarray(capacity, np.int64)
    symbols, raw = _model_values(values, seq, _INIT_ROWS)
    coded = np.array([np.any(seq.lengths[a:b] > 0) for a, b in zip(np.asarray(lane_first)[:-1], np.asarray(lane_first)[1:])], bool)
    lanes = [_rans_bytes(sy) + rw if c else b"" for sy, rw, c in zip(symbols, raw.finish(), coded)]
    status = np.where(np.array([len(b) for b in lanes], np.int64) > cap, OVERFLOW, OK).astype(np.int32)
    return [b if st == OK else b"" for b, st in zip(lanes, status)], status


class _NpDecoder:
    """Every lane's readers, as :func:`decode_kernel`'s ``Lane`` reads them."""

    def __init__(self, data: np.ndarray, offset: np.ndarray, nbytes: np.ndarray) -> None:
        self.data, self.lo, self.len = data, offset, nbytes
        every = np.arange(offset.size)
        self.x = sum(self.byte(every, np.full(offset.size, i)) << _U(8 * i) for i in range(4))
        self.pos = np.full(offset.size, 4, np.int64)
        self.rpos = nbytes.copy()
        self.rb = np.zeros(offset.size, np.uint64)
        self.rc = np.zeros(offset.size, np.int64)

    def byte(self, idx: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Bytes at lane positions ``p`` of lanes ``idx``, zero outside each lane."""
        inside = (p >= 0) & (p < self.len[idx])
        b = np.zeros(idx.size, np.uint64)
        b[inside] = self.data[self.lo[idx][inside] + p[inside]]
        return b

    def refill(self, idx: np.ndarray, when: int = 56) -> None:
        """Bytes into the raw reader of lanes ``idx`` whose count is below ``when`` until it passes 55."""
        idx = idx[self.rc[idx] < when]
        while idx.size:
            self.rpos[idx] -= 1
            self.rb[idx] = (self.rb[idx] << _U(8)) | self.byte(idx, self.rpos[idx])
            self.rc[idx] += 8
            idx = idx[self.rc[idx] <= 55]

    def take(self, idx: np.ndarray, nbits: np.ndarray) -> np.ndarray:
        self.rc[idx] -= nbits
        return (self.rb[idx] >> self.rc[idx].astype(np.uint64)) & ((_U(1) << np.asarray(nbits).astype(np.uint64)) - _U(1))

    def letter(self, idx: np.ndarray, cum: np.ndarray) -> np.ndarray:
        """Decode one letter per lane of ``idx`` from its table ``cum`` (rows of ``C[0..15]``)."""
        x = self.x[idx]
        slot = (x & _U(_ONE - 1)).astype(np.int64)
        s = _ESC - np.sum(cum > slot[:, None], axis=1)
        rows = np.arange(idx.size)
        lo = cum[rows, s]
        hi = np.where(s < _ESC, cum[rows, np.minimum(s + 1, _ESC)], _ONE)
        x = ((hi - lo).astype(np.uint64) * (x >> _U(_PROB_BITS)) + slot.astype(np.uint64) - lo.astype(np.uint64)) & _U(0xFFFFFFFF)
        need = x < _U(_STATE_LOW)
        n = idx[need]
        p = self.pos[n]
        x[need] = (x[need] << _U(16)) | self.byte(n, p) | (self.byte(n, p + 1) << _U(8))
        self.pos[n] += 2
        self.x[idx] = x
        return s


def decode_numpy(data: np.ndarray, lane_offset, lane_bytes, start, length, stride, lane_first, extent: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Reference of :func:`decode_kernel`: (values int64 in the layout, status per lane)."""
    seq = _Sequences(None, start, length, stride, lane_first)
    off, nb = np.asarray(lane_offset, np.int64), np.asarray(lane_bytes, np.int64)
    dec = _NpDecoder(np.asarray(data, np.uint8), off, nb)
    models = _Models(seq.lanes, _INIT_ROWS)
    out = np.zeros(int(seq.pos.max(initial=-1)) + 1 if extent is None else extent, np.int64)
    bad = np.zeros(seq.lanes, bool)
    zero_stream = np.zeros(seq.lengths.size, bool)  # flags as read
    for idx, flat in seq.steps():
        first = seq.begin[flat]
        fi = idx[first]
        dec.refill(fi, 32)
        zero_stream[seq.stream[flat[first]]] = dec.take(fi, np.ones(fi.size, np.int64)) != 0
        models.reset(fi)
        live = ~zero_stream[seq.stream[flat]]  # values of all-zero streams stay 0
        idx, flat = idx[live], flat[live]
        s = dec.letter(idx, models.table(idx))
        models.adapt(idx, s)
        dec.refill(idx, 32)
        cls = s.copy()
        v = np.zeros(idx.size, np.uint64)
        plain = np.flatnonzero(s < _ESC)
        v[plain] = dec.take(idx[plain], s[plain])
        for i in np.flatnonzero(s == _ESC).tolist():  # escapes: rare, one lane at a time
            one = idx[i : i + 1]
            c = _ESC + int(dec.take(one, np.array([_ESC_BITS]))[0])
            if c > 64:
                bad[one] = True
                c = 64
            acc, k = 0, c
            while k > 0:
                tk = min(k, 32)
                dec.refill(one)
                acc = (acc << tk) | int(dec.take(one, np.array([tk]))[0])
                k -= tk
            if c == 64 and acc != 1 << 63:
                bad[one] = True
            cls[i], v[i] = c, acc
        half = np.where(cls > 0, _U(1) << np.maximum(cls - 1, 0).astype(np.uint64), _U(0))
        neg = (v & half) != 0
        m = (v & (half - _U(1))) | half
        out[seq.pos[flat]] = np.where(neg, _U(0) - m, m).view(np.int64)
        models.next_class(idx, cls)
    # the predictor over every coded stream, all of them in lockstep: e -> r
    streams = np.flatnonzero(~zero_stream & (seq.lengths > 0))
    w1, r1, w2, r2 = (np.zeros(streams.size, np.int64) for _ in range(4))
    for n in range(int(seq.lengths[streams].max(initial=0))):
        live = seq.lengths[streams] > n
        at = seq.starts[streams[live]] + n * seq.strides[streams[live]]
        e = out[at]
        r = (e.view(np.uint64) + _lms_predict(w1[live], r1[live], w2[live], r2[live]).view(np.uint64)).view(np.int64)
        out[at] = r
        w1[live], r1[live], w2[live], r2[live] = _lms_update(w1[live], r1[live], w2[live], r2[live], e, r)
    coded = seq.lane_len > 0
    pad = dec.rc & 7
    padding = (dec.rb >> (dec.rc - pad).astype(np.uint64)) & ((_U(1) << pad.astype(np.uint64)) - _U(1))
    bad |= coded & ((dec.x != _U(_STATE_LOW)) | (dec.pos != dec.rpos + (dec.rc >> 3)) | (padding != 0))
    bad |= ~coded & (nb != 0)
    return out, np.where(bad, CORRUPT, OK).astype(np.int32)


@dataclass(frozen=True)
class BinStats:
    """What coding some lanes takes: ``modelled`` rANS letters and ``bypass`` raw bits (the
    decoder's work), and each lane's ideal code length in ``bits`` (-log2 of every letter's
    probability plus the raw bits; the coded bytes add the rANS rounding and a 4-byte state a
    lane)."""

    modelled: int
    bypass: int
    bits: np.ndarray


def letters(values: np.ndarray, start, length, stride) -> tuple[np.ndarray, np.ndarray]:
    """(context, letter) int64 of every value the coder models (all-zero streams code none):
    the statistics the priors are fitted to."""
    values = np.asarray(values, np.int64)
    seq = _Sequences(values, start, length, stride, np.arange(np.asarray(length).size + 1))
    record: list = []
    _model_values(values, seq, _INIT_ROWS, record)
    if not record:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate([c for c, _ in record]), np.concatenate([s for _, s in record])


def bin_stats(values: np.ndarray, start, length, stride, lane_first, priors: np.ndarray | None = None) -> BinStats:
    """:class:`BinStats` of coding ``values`` in these lanes, with the format's priors or with
    ``priors`` (model rows as ``_model_rows`` gives them, for measuring the priors)."""
    values = np.asarray(values, np.int64)
    seq = _Sequences(values, start, length, stride, lane_first)
    symbols, raw = _model_values(values, seq, _INIT_ROWS if priors is None else priors)
    freq = [np.array(s, np.int64) >> 16 for s in symbols]
    bits = np.array([raw.bits[i] + float(np.sum(_PROB_BITS - np.log2(f))) for i, f in enumerate(freq)])
    return BinStats(sum(f.size for f in freq), int(raw.bits.sum()), bits)
