"""Decoder of the ctx coder's first format (coder id 3, "ctx1"): adaptive binary range coding.

mocap-archive up to commit bc0a4c8 wrote ``--coder ctx`` payloads in this format; the ctx coder
of today (:mod:`mocap_archive.kernels.ctxcoder`, coder id 4) replaced it. Format ids are never
renumbered, so archives of that time keep decoding through this module: only the decoder (its
Warp kernel and numpy reference), never an encoder. Lanes, their grouping and the stream layout
are today's (:func:`~mocap_archive.kernels.ctxcoder.group_lanes`,
:class:`~mocap_archive.kernels.ctxcoder.LaneLayout`: unchanged since), as are the stream
predictor's numpy steps.

Per value ``r`` (all integer arithmetic, so every device decodes the same values):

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
   ``min(log2(count + 2) - 1, rate)`` while the context is young.

The range coder is LZMA's (32-bit range, carry by cache and pending bytes) without its leading
zero byte; raw bits bypass it. A lane's bytes are its range-coder bytes (flushed whole)
followed by its raw bytes last-first: the decoder reads from both ends towards the middle, and
no length is stored inside a lane. A lane without values has no bytes.

Decoding checks what it can without a checksum (the container has one): the two readers must
meet exactly, the raw padding bits be zero, the range decoder end on the top of its interval
(where the encoder's flush left it, so a wrong value count fails), and no magnitude pass
2**63; otherwise the lane is CORRUPT. No read leaves the lane's bytes and every loop is
bounded by the lane's value count. :func:`decode_numpy` is the kernel's reference: all lanes
step in lockstep over their values with masks, and give the kernel's values exactly.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from mocap_archive.kernels.ctxcoder import (  # shared with today's coder, unchanged since the first format
    CORRUPT,
    OK,
    LaneLayout,
    decode_outputs,
    _lms_predict,
    _lms_update,
    _np_bitlen,
    _Sequences,
    _sgn,
)

__all__ = ["OK", "CORRUPT", "NUM_CONTEXTS", "decode_kernel", "decode", "decode_numpy"]

wp.set_module_options({"enable_backward": False})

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

_W_ONE = wp.constant(wp.int64(_ONE))
_W_TOP = wp.constant(wp.uint32(_TOP))
_W_ALL = wp.constant(wp.uint32(0xFFFFFFFF))
_W_MATURE = wp.constant(wp.int64(_COUNT_MAX << 32))  # states at or past it adapt at full rates
_W_HIST = wp.constant(wp.int64(_HIST_MAX))
_W_MAG = wp.constant(wp.uint64(_MAG_MAX))
_W_LMS_MAX = wp.constant(wp.int64(_LMS_MAX))
_W_ROUND = wp.constant(wp.int64(1 << (_LMS_SHIFT - 1)))
_W_HALF64 = wp.constant(wp.uint64(1 << 63))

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


@wp.func
def _lane_values(lane: int, lane_first: wp.array(dtype=wp.int32), stream_length: wp.array(dtype=wp.int32)) -> int:
    total = int(0)
    for s in range(lane_first[lane], lane_first[lane + 1]):
        total += stream_length[s]
    return total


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
    """One lane's bytes into its streams' values (``values[start + n * stride]``), and its status."""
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


# ---- launch wrapper ----------------------------------------------------------------------

_INIT_ARRAYS: dict[str, wp.array] = {}


def _init(device: wp.Device) -> wp.array:
    """The initial bit-model states on ``device`` (uploaded once per device)."""
    key = str(device)
    if key not in _INIT_ARRAYS:
        _INIT_ARRAYS[key] = wp.array(_INIT_STATES, dtype=wp.int64, device=device)
    return _INIT_ARRAYS[key]


def decode(
    data: wp.array, lane_offset: wp.array, lane_bytes: wp.array, lanes: LaneLayout, values: wp.array | None = None
) -> tuple[wp.array, wp.array]:
    """``(values, status)``: every lane of ``lanes`` decoded, values (int64) in the layout's
    positions and a per-lane status (OK or CORRUPT), one thread a lane on ``data``'s device.
    Lane ``l``'s bytes are ``data[lane_offset[l] : lane_offset[l] + lane_bytes[l]]``, which the
    caller keeps inside ``data`` (the kernel reads nothing outside them)."""
    dev = data.device
    s = lanes.streams
    values, status = decode_outputs(data, lane_offset, lane_bytes, lanes, values)
    model = wp.empty(lanes.num_lanes * NUM_CONTEXTS, dtype=wp.int64, device=dev)
    wp.launch(
        decode_kernel,
        dim=lanes.num_lanes,
        inputs=[data, lane_offset, lane_bytes, s.start, s.length, s.stride, lanes.lane_first, _init(dev), model],
        outputs=[values, status],
        device=dev,
    )
    return values, status


# ---- numpy reference: all lanes in lockstep over their values ------------------------------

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
        return _lms_predict(self.w1[idx], self.r1[idx], self.w2[idx], self.r2[idx])

    def update(self, idx: np.ndarray, r: np.ndarray, m: np.ndarray, se: np.ndarray) -> None:
        self.w1[idx], self.r1[idx], self.w2[idx], self.r2[idx] = _lms_update(
            self.w1[idx], self.r1[idx], self.w2[idx], self.r2[idx], se, r)
        self.a2[idx] = self.a1[idx]
        self.a1[idx] = np.minimum(m, _U(_MAG_MAX)).astype(np.int64)
        self.s2[idx] = self.s1[idx]
        self.s1[idx] = se

    def sign_ctx(self, idx: np.ndarray) -> np.ndarray:
        return _SIGN_BASE + (self.s1[idx] + 1) * 3 + self.s2[idx] + 1

    def bin(self, idx: np.ndarray, ctx: np.ndarray, dec: "_NpDecoder") -> np.ndarray:
        """One modelled bin per lane of ``idx``, decoded with context ``ctx``, which then adapts."""
        st = self.model[idx, ctx]
        bit = dec.bit(idx, _np_p0(st))
        self.model[idx, ctx] = _np_adapt(st, bit)
        return bit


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

    def bit(self, idx: np.ndarray, p0: np.ndarray) -> np.ndarray:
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


def _magnitude_class(h: _History, idx: np.ndarray, cz: np.ndarray, dec: _NpDecoder) -> np.ndarray:
    """The magnitude class of lanes ``idx``: its unary bins, then the escape's raw bits."""
    k = np.zeros(idx.size, np.int64)
    live = np.arange(idx.size)
    for j in range(_UNARY_MAX):
        if live.size == 0:
            break
        more = h.bin(idx[live], _UNARY_BASE + cz[live] * _UNARY_PER + min(j, _UNARY_PER - 1), dec)
        k[live] += more
        live = live[more != 0]
    esc = np.flatnonzero(k == _UNARY_MAX)
    k[esc] += dec.raw(idx[esc], np.full(esc.size, _ESC_BITS)).astype(np.int64)
    return k


def decode_numpy(data: np.ndarray, lane_offset, lane_bytes, start, length, stride, lane_first, extent: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Reference of :func:`decode_kernel`: (values int64 in the layout, status per lane)."""
    seq = _Sequences(None, start, length, stride, lane_first)
    off, nb = np.asarray(lane_offset, np.int64), np.asarray(lane_bytes, np.int64)
    dec = _NpDecoder(np.asarray(data, np.uint8), off, nb)
    h = _History(seq.lanes)
    out = np.zeros(int(seq.pos.max(initial=-1)) + 1 if extent is None else extent, np.int64)
    bad = np.zeros(seq.lanes, bool)
    for idx, flat in seq.steps():
        h.reset(idx[seq.begin[flat]])
        p = h.predict(idx)
        cz = _np_zero_ctx(h.a1[idx], h.a2[idx])
        nz = h.bin(idx, cz, dec)
        sel = np.flatnonzero(nz)
        li = idx[sel]
        neg = h.bin(li, h.sign_ctx(li), dec) != 0
        k = _magnitude_class(h, li, cz[sel], dec)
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
