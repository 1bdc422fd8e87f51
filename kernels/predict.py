"""Temporal predictors of quantized integer streams (closed loop by construction).

Values are quantized onto an absolute grid first, so every prediction is made from decoded
integers and encoder and decoder agree bit for bit on any device. Predictor ids are format
constants (see :mod:`mocap_archive.ids`); each predicts the frame's delta from the two previous
ones, ``d1 = q[n-1] - q[n-2]`` and ``d2 = q[n-2] - q[n-3]``, as ``(b1 d1 + b2 d2 + r) >> 4``
(:data:`~mocap_archive.ids.PREDICTOR_TAPS`):

- 0 ``last``   (SPBLF, the paper's baseline): ``q[n-1]``
- 1 ``linear``: ``2 q[n-1] - q[n-2]``
- 2 ``damped``: ``q[n-1] + floor(d1 / 2)``
- 5 ``accel``: ``q[n-1] + round(d1 + 7/8 (d1 - d2))``
- 6 ``half-accel``: ``q[n-1] + round(d1 + 1/2 (d1 - d2))``

The first frame is sent as is; frame 1 is predicted by ``q[0]`` for every predictor, and frame
2 takes ``d2 = 0``. Integer products and sums wrap like numpy's int64 (only hostile bytes reach
that far), so every device and the numpy twins agree on any input.

The choice among them costs each stream's residuals ``sum log2(1 + 2|r|)`` bits, a smooth proxy
of code length, counted in fixed point (:data:`COST_UNIT` units a bit) from one table: exact
for ``|r| < 1024`` (``v = 1 + 2|r| < 2048``), from the top 11 bits of ``v`` above (short of the
true log by under 0.0014 bit), and summed as integers, so the kernel and its numpy twin get the
very same costs and choices on every device, with a table load instead of a ``log2`` per
residual.

The numpy functions work on one clip's ``(F, S)`` array. The Warp kernel works over a flat
batch, one thread a stream on a GPU and eight side by side on the CPU (its loop is a native
snippet, whose integer arithmetic is :func:`cost_units` and :func:`predicted_delta`'s; those
two serve ``kernels.rdoq``): stream ``i`` has ``stream_length[i]`` values at
``stream_start[i] + n * stream_stride[i]`` (stride 1 for streams laid end to end; ``S_c`` for
a clip's frame-major ``(F, S)`` block, as ``kernels.quantize`` writes ``q``). Residuals use the
same layout: position ``n = 0`` holds the first value ``q[0]`` itself and position ``n >= 1``
the residual of frame ``n`` (row ``n - 1`` of :func:`residuals_numpy`). The decoder's
integration (the inverse) runs in ``kernels.reconstruct``, over its own batch layout.
"""

from __future__ import annotations

import string

import numpy as np
import warp as wp

from mocap_archive.ids import LAST, LINEAR, PREDICTOR_TAPS, TEMPORAL_PREDICTORS

__all__ = [
    "COST_UNIT",
    "NUM_TEMPORAL",
    "predicted_delta_numpy",
    "residuals_numpy",
    "integrate_numpy",
    "residual_units",
    "residual_cost",
    "choose_predictors_numpy",
    "choose_predictors_kernel",
    "cost_table",
    "predicted_delta",
    "taps_c",
    "predicted_delta_c",
    "StreamLayout",
    "check_array",
    "choose_predictors",
]

#: fixed-point units of one bit in the predictor costs
COST_UNIT = 1 << 24
_TABLE_BITS = 11
#: ``rint(log2(v) * COST_UNIT)`` for ``v < 2 ** _TABLE_BITS`` (entry 0 unused)
COST_TABLE = np.rint(np.log2(np.maximum(np.arange(1 << _TABLE_BITS), 1)) * COST_UNIT).astype(np.int64)
_COST_TABLES: dict[str, wp.array] = {}  # COST_TABLE on each device, uploaded once
#: streams a CPU thread of :func:`choose_predictors` takes (a frame's 8 int64 values fill a cache line)
CPU_WIDTH = 8


#: columns of the predictor costs: one a temporal predictor, in :data:`TEMPORAL_PREDICTORS` order
NUM_TEMPORAL = len(TEMPORAL_PREDICTORS)


_TAP_TABLE = np.array(PREDICTOR_TAPS, np.int64)
_TEMPORAL = np.isin(np.arange(len(PREDICTOR_TAPS)), TEMPORAL_PREDICTORS)


def _temporal_ids(predictor: int | np.ndarray) -> np.ndarray:
    """``predictor`` as an array of ids, refused unless every one is a temporal predictor."""
    ids = np.asarray(predictor).astype(np.int64)
    if not (np.all((ids >= 0) & (ids < len(PREDICTOR_TAPS))) and _TEMPORAL[ids].all()):
        raise ValueError(f"unknown temporal predictor {predictor}")
    return ids


def predicted_delta_numpy(predictor: int | np.ndarray, d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """The delta ``predictor`` (an id, or ids broadcasting with ``d1``) predicts from the two
    previous ones (int64, wrapping)."""
    ids = _temporal_ids(predictor)
    b1, b2, r = (_TAP_TABLE[ids, k] for k in range(3))
    with np.errstate(over="ignore"):
        return (b1 * d1 + b2 * d2 + r) >> 4


def residuals_numpy(q: np.ndarray, predictor: int) -> np.ndarray:
    """Residuals ``(F - 1, S)`` of int64 streams ``q (F, S)`` under one predictor."""
    q = np.asarray(q, dtype=np.int64)
    d = np.diff(q, axis=0)
    d1 = np.zeros_like(d)
    d1[1:] = d[:-1]
    d2 = np.zeros_like(d)
    d2[2:] = d[:-2]
    r = d - predicted_delta_numpy(predictor, d1, d2)
    r[:1] = d[:1]  # frame 1: q[0]
    return r


def integrate_numpy(first: np.ndarray, r: np.ndarray, predictors: np.ndarray) -> np.ndarray:
    """Inverse of :func:`residuals_numpy` for streams with per-stream predictor ids."""
    first = np.asarray(first, dtype=np.int64)
    r = np.asarray(r, dtype=np.int64)
    predictors = np.asarray(predictors)
    d = np.empty_like(r)
    for pid in np.unique(_temporal_ids(predictors)):
        cols = predictors == pid
        rc = r[:, cols]
        if pid == LAST:  # the deltas are the residuals
            d[:, cols] = rc
            continue
        if pid == LINEAR:  # each delta adds its residual to the one before
            d[:, cols] = np.cumsum(rc, axis=0)
            continue
        dc = np.empty_like(rc)
        d1 = np.zeros(rc.shape[1], dtype=np.int64)
        d2 = np.zeros(rc.shape[1], dtype=np.int64)
        for n in range(len(rc)):  # a recursion; the Warp kernel runs it per stream
            cur = rc[n] + (predicted_delta_numpy(int(pid), d1, d2) if n else 0)
            dc[n], d1, d2 = cur, cur, d1
        d[:, cols] = dc
    with np.errstate(over="ignore"):
        return np.concatenate([first[None, :], first[None, :] + np.cumsum(d, axis=0)], axis=0)


def residual_units(r: np.ndarray) -> np.ndarray:
    """int64 cost of every residual in :data:`COST_UNIT` units (see the module docstring)."""
    v = 1 + 2 * np.abs(np.asarray(r, dtype=np.int64))
    shift = np.zeros(v.shape, np.int64)
    big = np.flatnonzero(v >> _TABLE_BITS)  # rare: their bit length, a bit at a time
    while len(big):
        shift.flat[big] += 1
        big = big[(v.flat[big] >> (shift.flat[big] + _TABLE_BITS)) > 0]
    return COST_TABLE[v >> shift] + shift * COST_UNIT


def residual_cost(r: np.ndarray) -> np.ndarray:
    """Per-stream cost estimate in bits: sum of log2(1 + 2|r|) over the rows of ``r (F, S)``,
    in fixed point (exact multiples of ``1 / COST_UNIT``)."""
    return np.sum(residual_units(r), axis=0) / COST_UNIT


def choose_predictors_numpy(q: np.ndarray, columns: int = NUM_TEMPORAL) -> tuple[np.ndarray, np.ndarray]:
    """Per stream, the cheapest of the first ``columns`` temporal predictors: (ids uint8 (S,),
    residuals (F-1, S))."""
    cands = [residuals_numpy(q, p) for p in TEMPORAL_PREDICTORS[:columns]]
    costs = np.stack([residual_cost(r) for r in cands])
    column = np.argmin(costs, axis=0)
    r = np.choose(column[None, :], cands) if len(cands[0]) else cands[0]
    return np.asarray(TEMPORAL_PREDICTORS, np.uint8)[column], r


# ---- Warp kernels: one thread per stream ------------------------------------------------


def taps_c() -> str:
    """C text of :data:`~mocap_archive.ids.PREDICTOR_TAPS` as ``long long TAPS[ids][3]``, for
    the native loops that predict (here and ``kernels.reconstruct``; :func:`predicted_delta_c`)."""
    rows = ", ".join("{%d, %d, %d}" % t for t in PREDICTOR_TAPS)
    return f"const long long TAPS[{len(PREDICTOR_TAPS)}][3] = {{{rows}}};"


def predicted_delta_c(p: str, d1: str, d2: str) -> str:
    """C expression (``long long``) of :func:`predicted_delta` for predictor ``p`` and previous
    deltas ``d1``, ``d2``, over :func:`taps_c`'s table; unsigned products and sums wrap like
    numpy's int64."""
    u = "(unsigned long long)"
    return f"((long long)({u}TAPS[{p}][0] * {u}({d1}) + {u}TAPS[{p}][1] * {u}({d2}) + {u}TAPS[{p}][2]) >> 4)"


_TAPS = wp.constant(wp.types.matrix(shape=(len(PREDICTOR_TAPS), 3), dtype=wp.int64)(*[v for t in PREDICTOR_TAPS for v in t]))


@wp.func
def predicted_delta(predictor: int, d1: wp.int64, d2: wp.int64) -> wp.int64:
    """:func:`predicted_delta_numpy` of one frame (products wrap as unsigned)."""
    b1 = wp.uint64(_TAPS[predictor, 0])
    b2 = wp.uint64(_TAPS[predictor, 1])
    s = b1 * wp.uint64(d1) + b2 * wp.uint64(d2) + wp.uint64(_TAPS[predictor, 2])
    return wp.int64(s) >> wp.int64(4)


@wp.func
def cost_units(r: wp.int64, table: wp.array(dtype=wp.int64)) -> wp.int64:
    """One term of :func:`residual_units`."""
    v = wp.int64(1) + wp.int64(2) * wp.abs(r)
    shift = wp.int64(0)
    while (v >> (shift + wp.int64(_TABLE_BITS))) > wp.int64(0):
        shift += wp.int64(1)
    return table[wp.int32(v >> shift)] + shift * wp.int64(COST_UNIT)


_CHOOSE_RUN = """
// streams [s0, s1): runs of up to RUN streams side by side in memory (consecutive starts, one
// length and stride: a clip's frame-major block), so that a run reads a frame's cache line at
// a time; per stream the costs of the temporal predictors (COST_TABLE units, as cost_units), the
// cheapest (lowest id on ties, as np.argmin) or forced, and its residuals.
// A GPU thread takes one stream (its neighbours read the rest of the line): RUN 1 keeps its
// state in registers.
#if defined(__CUDA_ARCH__)
#define RUN 1
#else
#define RUN 8
#endif
const long long* tab = table.data;
$TAPS
// the residual of frame n >= 1 under predictor p from the frame's delta d and the two before
// (ids.PREDICTOR_TAPS; unsigned products and sums wrap like numpy's int64)
auto residual = [&TAPS](int p, long long n, long long d, long long d1, long long d2) -> long long {
    if (n == 1) return d;
    return (long long)((unsigned long long)d - (unsigned long long)$DELTA);
};
// cost_units
auto units = [tab](long long r) -> long long {
    const long long v = 1 + 2 * (r < 0 ? -r : r);
    long long shift = 0;
    while ((v >> (shift + $BITS)) > 0) ++shift;
    return tab[(int)(v >> shift)] + shift * $UNIT;
};
const int ids[$N] = {$IDS};  // the cost columns
int s = s0;
while (s < s1) {
    const long long start = stream_start.data[s], length = stream_length.data[s], stride = stream_stride.data[s];
    int w = 1;
    while (w < RUN && s + w < s1 && stream_start.data[s + w] == start + w && stream_length.data[s + w] == length
           && stream_stride.data[s + w] == stride) ++w;
    const long long* qv = q.data + start;
    long long* rv = residuals.data + start;
    long long c[RUN][$N], prev[RUN], d1[RUN], d2[RUN];
    for (int k = 0; k < w; ++k) {
        for (int m = 0; m < $N; ++m) c[k][m] = 0;
        prev[k] = length > 0 ? qv[k] : 0;
        d1[k] = d2[k] = 0;
    }
    for (long long n = 1; n < length; ++n) {
        const long long* row = qv + n * stride;
        for (int k = 0; k < w; ++k) {
            const long long d = row[k] - prev[k];
            prev[k] = row[k];
            for (int m = 0; m < $N; ++m) c[k][m] += units(residual(ids[m], n, d, d1[k], d2[k]));
            d2[k] = d1[k];
            d1[k] = d;
        }
    }
    int best[RUN];
    for (int k = 0; k < w; ++k) {
        int b = 0;  // the first cheapest of the allowed columns
        for (int m = 1; m < columns; ++m) if (c[k][m] < c[k][b]) b = m;
        best[k] = forced >= 0 ? forced : ids[b];
        predictor.data[s + k] = best[k];
        char* co = (char*)cost.data + (long long)(s + k) * cost.strides[0];
        for (int m = 0; m < $N; ++m) *(double*)(co + m * cost.strides[1]) = (double)c[k][m] * $PER_UNIT;
        if (length > 0) rv[k] = qv[k];
        prev[k] = length > 0 ? qv[k] : 0;
        d1[k] = d2[k] = 0;
    }
    for (long long n = 1; n < length; ++n) {
        const long long* row = qv + n * stride;
        long long* out = rv + n * stride;
        for (int k = 0; k < w; ++k) {
            const long long d = row[k] - prev[k];
            prev[k] = row[k];
            out[k] = residual(best[k], n, d, d1[k], d2[k]);
            d2[k] = d1[k];
            d1[k] = d;
        }
    }
    s += w;
}
#undef RUN
"""


@wp.func_native(string.Template(_CHOOSE_RUN).substitute(
    BITS=_TABLE_BITS, UNIT=f"{COST_UNIT}ll", TAPS=taps_c(), DELTA=predicted_delta_c("p", "d1", "d2"), N=NUM_TEMPORAL,
    IDS=", ".join(map(str, TEMPORAL_PREDICTORS)), PER_UNIT=repr(1.0 / COST_UNIT)))
def _choose_run(
    q: wp.array(dtype=wp.int64), stream_start: wp.array(dtype=wp.int32), stream_length: wp.array(dtype=wp.int32),
    stream_stride: wp.array(dtype=wp.int32), forced: int, columns: int, table: wp.array(dtype=wp.int64),
    residuals: wp.array(dtype=wp.int64), predictor: wp.array(dtype=wp.int32), cost: wp.array2d(dtype=wp.float64),
    s0: int, s1: int,
): ...


@wp.kernel
def choose_predictors_kernel(
    q: wp.array(dtype=wp.int64),
    stream_start: wp.array(dtype=wp.int32),
    stream_length: wp.array(dtype=wp.int32),
    stream_stride: wp.array(dtype=wp.int32),
    forced: int,
    columns: int,
    table: wp.array(dtype=wp.int64),
    num_streams: int,
    width: int,
    # outputs
    residuals: wp.array(dtype=wp.int64),
    predictor: wp.array(dtype=wp.int32),
    cost: wp.array2d(dtype=wp.float64),
):
    """Costs of the temporal predictors (``table`` is :data:`COST_TABLE`), the cheapest of the
    first ``columns`` (the first in :data:`TEMPORAL_PREDICTORS` order on ties, as ``np.argmin``)
    or ``forced`` (when >= 0), and its residuals; a thread takes ``width`` consecutive streams."""
    s0 = wp.tid() * width
    _choose_run(q, stream_start, stream_length, stream_stride, forced, columns, table, residuals, predictor, cost,
                s0, wp.min(s0 + width, num_streams))


def cost_table(device: wp.Device) -> wp.array:
    """:data:`COST_TABLE` on ``device``, uploaded once per device."""
    table = _COST_TABLES.get(device.alias)
    if table is None:
        table = _COST_TABLES[device.alias] = wp.array(COST_TABLE, dtype=wp.int64, device=device)
    return table


class StreamLayout:
    """Per-stream ``start``, ``length`` and ``stride`` (int32 ``(N,)`` Warp arrays on one device)."""

    def __init__(self, start, length, stride, device: wp.DeviceLike = None) -> None:
        arrays = [np.asarray(a, dtype=np.int64).reshape(-1) for a in (start, length, stride)]
        if not arrays[0].shape == arrays[1].shape == arrays[2].shape:
            raise ValueError(f"start, length, stride shapes disagree: {[a.shape for a in arrays]}")
        if np.any(arrays[1] < 0) or np.any(arrays[2] < 1) or np.any(arrays[0] < 0):
            raise ValueError("stream starts and lengths must be >= 0 and strides >= 1")
        last = arrays[0] + np.maximum(arrays[1] - 1, 0) * arrays[2]
        if last.size and last.max() > np.iinfo(np.int32).max:
            raise ValueError("stream layout exceeds int32 indexing; split the batch")
        self.start, self.length, self.stride = (wp.array(a, dtype=wp.int32, device=device) for a in arrays)
        self.extent = int((last + 1)[arrays[1] > 0].max(initial=0))

    @property
    def num_streams(self) -> int:
        return self.start.shape[0]

    @property
    def device(self) -> wp.Device:
        return self.start.device


def check_array(name: str, arr: wp.array, dtype, device, min_len: int) -> None:
    """A launch wrapper's input check: a contiguous 1-d ``dtype`` array of at least ``min_len``
    on ``device`` (the kernels' native loops index its memory directly)."""
    if (arr.dtype != dtype or arr.device != device or arr.ndim != 1 or arr.shape[0] < min_len
            or not arr.is_contiguous):
        raise ValueError(
            f"{name}: expected a contiguous 1-d {dtype.__name__} array of at least {min_len} on {device}; "
            f"got shape {arr.shape}, dtype {arr.dtype.__name__}, device {arr.device}"
        )


def choose_predictors(
    q: wp.array, layout: StreamLayout, predictor: int | None = None, residuals: wp.array | None = None,
    columns: int = NUM_TEMPORAL,
) -> tuple[wp.array, wp.array, wp.array]:
    """Per stream the cheapest of the first ``columns`` temporal predictors (or ``predictor``
    for all), on ``q``'s device.

    Returns ``residuals`` (int64, ``q``'s shape and layout; entry ``n = 0`` of a stream is its
    first value), ``predictor`` ids (int32 ``(N,)``) and ``cost`` (float64 ``(N, NUM_TEMPORAL)``, bits as
    :func:`residual_cost`, equal to it). A 16 KiB cost table is uploaded once per device.
    """
    dev = q.device
    check_array("q", q, wp.int64, layout.device, layout.extent)
    if residuals is None:
        residuals = wp.zeros(q.shape[0], dtype=wp.int64, device=dev)
    check_array("residuals", residuals, wp.int64, dev, q.shape[0])
    forced = -1 if predictor is None else int(predictor)
    if forced not in (-1,) + TEMPORAL_PREDICTORS:
        raise ValueError(f"unknown temporal predictor {predictor}")
    if not 1 <= columns <= NUM_TEMPORAL:
        raise ValueError(f"columns must be 1..{NUM_TEMPORAL}, got {columns}")
    ids = wp.empty(layout.num_streams, dtype=wp.int32, device=dev)
    cost = wp.empty((layout.num_streams, NUM_TEMPORAL), dtype=wp.float64, device=dev)
    table = cost_table(dev)
    width = CPU_WIDTH if dev.is_cpu else 1
    n = layout.num_streams
    wp.launch(
        choose_predictors_kernel,
        dim=-(-n // width),
        inputs=[q, layout.start, layout.length, layout.stride, forced, int(columns), table, n, width],
        outputs=[residuals, ids, cost],
        device=dev,
    )
    return residuals, ids, cost
