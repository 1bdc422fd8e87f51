"""Temporal predictors of quantized integer streams (closed loop by construction).

Values are quantized onto an absolute grid first, so every prediction is made from decoded
integers and encoder and decoder agree bit for bit on any device. Predictor ids are format
constants (see :mod:`mocap_archive.ids`):

- 0 ``last``   (SPBLF, the paper's baseline): ``q[n-1]``
- 1 ``linear``: ``2 q[n-1] - q[n-2]``
- 2 ``damped``: ``q[n-1] + floor((q[n-1] - q[n-2]) / 2)``

The first frame is sent as is; frame 1 is predicted by ``q[0]`` for every predictor.

The choice among them costs each stream's residuals ``sum log2(1 + 2|r|)`` bits, a smooth proxy
of code length, counted in fixed point (:data:`COST_UNIT` units a bit) from one table: exact
for ``|r| < 1024`` (``v = 1 + 2|r| < 2048``), from the top 11 bits of ``v`` above (short of the
true log by under 0.0014 bit), and summed as integers, so the kernel and its numpy twin get the
very same costs and choices on every device, with a table load instead of a ``log2`` per
residual.

The numpy functions work on one clip's ``(F, S)`` array. The Warp kernels run one thread per
stream over a flat batch: stream ``i`` has ``stream_length[i]`` values at
``stream_start[i] + n * stream_stride[i]`` (stride 1 for streams laid end to end; ``S_c`` for
a clip's frame-major ``(F, S)`` block, as ``kernels.quantize`` writes ``q``). Residuals use the
same layout: position ``n = 0`` holds the first value ``q[0]`` itself and position ``n >= 1``
the residual of frame ``n`` (row ``n - 1`` of :func:`residuals_numpy`). The decoder's
integration (the inverse) runs in ``kernels.reconstruct``, over its own batch layout.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from mocap_archive.ids import DAMPED, LAST, LINEAR, TEMPORAL_PREDICTORS

__all__ = [
    "COST_UNIT",
    "residuals_numpy",
    "integrate_numpy",
    "residual_units",
    "residual_cost",
    "choose_predictors_numpy",
    "choose_predictors_kernel",
    "cost_table",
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
_BITS_PER_UNIT = wp.constant(wp.float64(1.0 / COST_UNIT))


def residuals_numpy(q: np.ndarray, predictor: int) -> np.ndarray:
    """Residuals ``(F - 1, S)`` of int64 streams ``q (F, S)`` under one predictor."""
    q = np.asarray(q, dtype=np.int64)
    d = np.diff(q, axis=0)
    if predictor == LAST or len(d) == 0:
        return d
    r = d.copy()
    if predictor == LINEAR:
        r[1:] = d[1:] - d[:-1]
    elif predictor == DAMPED:
        r[1:] = d[1:] - np.floor_divide(d[:-1], 2)
    else:
        raise ValueError(f"unknown temporal predictor {predictor}")
    return r


def integrate_numpy(first: np.ndarray, r: np.ndarray, predictors: np.ndarray) -> np.ndarray:
    """Inverse of :func:`residuals_numpy` for streams with per-stream predictor ids."""
    first = np.asarray(first, dtype=np.int64)
    r = np.asarray(r, dtype=np.int64)
    predictors = np.asarray(predictors)
    d = np.empty_like(r)
    for pid in np.unique(predictors):
        cols = predictors == pid
        rc = r[:, cols]
        if pid == LAST:
            d[:, cols] = rc
        elif pid == LINEAR:
            d[:, cols] = np.cumsum(rc, axis=0)
        elif pid == DAMPED:
            dc = np.empty_like(rc)
            prev = np.zeros(rc.shape[1], dtype=np.int64)
            for n in range(len(rc)):  # nonlinear recursion; the Warp kernel runs it per stream
                prev = (np.floor_divide(prev, 2) if n else prev) + rc[n]
                dc[n] = prev
            d[:, cols] = dc
        else:
            raise ValueError(f"unknown temporal predictor {pid}")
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


def choose_predictors_numpy(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per stream, the cheapest temporal predictor: (ids uint8 (S,), residuals (F-1, S))."""
    cands = [residuals_numpy(q, p) for p in TEMPORAL_PREDICTORS]
    costs = np.stack([residual_cost(r) for r in cands])
    best = np.argmin(costs, axis=0).astype(np.uint8)
    r = np.choose(best[None, :], cands) if len(cands[0]) else cands[0]
    return best, r


# ---- Warp kernels: one thread per stream ------------------------------------------------


@wp.func
def floor_half(x: wp.int64) -> wp.int64:
    """``floor(x / 2)`` for signed integers (``np.floor_divide(x, 2)``)."""
    h = x / wp.int64(2)  # truncates towards zero
    if h * wp.int64(2) != x and x < wp.int64(0):
        h = h - wp.int64(1)
    return h


@wp.func
def cost_units(r: wp.int64, table: wp.array(dtype=wp.int64)) -> wp.int64:
    """One term of :func:`residual_units`."""
    v = wp.int64(1) + wp.int64(2) * wp.abs(r)
    shift = wp.int64(0)
    while (v >> (shift + wp.int64(_TABLE_BITS))) > wp.int64(0):
        shift += wp.int64(1)
    return table[wp.int32(v >> shift)] + shift * wp.int64(COST_UNIT)


@wp.func
def predictor_residual(predictor: int, n: int, d: wp.int64, prev_d: wp.int64) -> wp.int64:
    """Residual of frame ``n >= 1`` given the frame's delta ``d`` and the previous delta."""
    if n == 1 or predictor == LAST:
        return d
    if predictor == LINEAR:
        return d - prev_d
    return d - floor_half(prev_d)


@wp.kernel
def choose_predictors_kernel(
    q: wp.array(dtype=wp.int64),
    stream_start: wp.array(dtype=wp.int32),
    stream_length: wp.array(dtype=wp.int32),
    stream_stride: wp.array(dtype=wp.int32),
    forced: int,
    table: wp.array(dtype=wp.int64),
    # outputs
    residuals: wp.array(dtype=wp.int64),
    predictor: wp.array(dtype=wp.int32),
    cost: wp.array2d(dtype=wp.float64),
):
    """Costs of the three predictors (``table`` is :data:`COST_TABLE`), the cheapest (lowest id
    on ties, as ``np.argmin``) or ``forced`` (when >= 0), and its residuals; one thread per stream."""
    i = wp.tid()
    start = stream_start[i]
    length = stream_length[i]
    stride = stream_stride[i]
    c0 = wp.int64(0)
    c1 = wp.int64(0)
    c2 = wp.int64(0)
    prev_d = wp.int64(0)
    prev = wp.int64(0)
    if length > 0:
        prev = q[start]
    for n in range(1, length):
        value = q[start + n * stride]
        d = value - prev
        prev = value
        c0 += cost_units(predictor_residual(LAST, n, d, prev_d), table)
        c1 += cost_units(predictor_residual(LINEAR, n, d, prev_d), table)
        c2 += cost_units(predictor_residual(DAMPED, n, d, prev_d), table)
        prev_d = d
    best = LAST
    best_cost = c0
    if c1 < best_cost:
        best = LINEAR
        best_cost = c1
    if c2 < best_cost:
        best = DAMPED
    if forced >= 0:
        best = forced
    cost[i, 0] = wp.float64(c0) * _BITS_PER_UNIT
    cost[i, 1] = wp.float64(c1) * _BITS_PER_UNIT
    cost[i, 2] = wp.float64(c2) * _BITS_PER_UNIT
    predictor[i] = best
    if length > 0:
        prev = q[start]
        residuals[start] = prev
    prev_d = wp.int64(0)
    for n in range(1, length):
        value = q[start + n * stride]
        d = value - prev
        prev = value
        residuals[start + n * stride] = predictor_residual(best, n, d, prev_d)
        prev_d = d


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
    """A launch wrapper's input check: a 1-d ``dtype`` array of at least ``min_len`` on ``device``."""
    if arr.dtype != dtype or arr.device != device or arr.ndim != 1 or arr.shape[0] < min_len:
        raise ValueError(
            f"{name}: expected a 1-d {dtype.__name__} array of at least {min_len} on {device}; "
            f"got shape {arr.shape}, dtype {arr.dtype.__name__}, device {arr.device}"
        )


def choose_predictors(
    q: wp.array, layout: StreamLayout, predictor: int | None = None, residuals: wp.array | None = None
) -> tuple[wp.array, wp.array, wp.array]:
    """Per stream the cheapest predictor (or ``predictor`` for all), on ``q``'s device.

    Returns ``residuals`` (int64, ``q``'s shape and layout; entry ``n = 0`` of a stream is its
    first value), ``predictor`` ids (int32 ``(N,)``) and ``cost`` (float64 ``(N, 3)``, bits as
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
    ids = wp.empty(layout.num_streams, dtype=wp.int32, device=dev)
    cost = wp.empty((layout.num_streams, 3), dtype=wp.float64, device=dev)
    table = cost_table(dev)
    wp.launch(
        choose_predictors_kernel,
        dim=layout.num_streams,
        inputs=[q, layout.start, layout.length, layout.stride, forced, table],
        outputs=[residuals, ids, cost],
        device=dev,
    )
    return residuals, ids, cost
