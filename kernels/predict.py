"""Temporal predictors of quantized integer streams (closed loop by construction).

Values are quantized onto an absolute grid first, so every prediction is made from decoded
integers and encoder and decoder agree bit for bit on any device. Predictor ids are format
constants (see ``codec.format.PREDICTOR_IDS``):

- 0 ``last``   (SPBLF, the paper's baseline): ``q[n-1]``
- 1 ``linear``: ``2 q[n-1] - q[n-2]``
- 2 ``damped``: ``q[n-1] + floor((q[n-1] - q[n-2]) / 2)``

The first frame is sent as is; frame 1 is predicted by ``q[0]`` for every predictor.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "LAST",
    "LINEAR",
    "DAMPED",
    "residuals_numpy",
    "integrate_numpy",
    "residual_cost",
    "choose_predictors_numpy",
]

LAST, LINEAR, DAMPED = 0, 1, 2
TEMPORAL_PREDICTORS = (LAST, LINEAR, DAMPED)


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


def residual_cost(r: np.ndarray) -> np.ndarray:
    """Per-stream cost estimate in bits: sum of log2(1 + 2|r|), a smooth proxy of code length."""
    return np.sum(np.log2(1.0 + 2.0 * np.abs(r)), axis=0)


def choose_predictors_numpy(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per stream, the cheapest temporal predictor: (ids uint8 (S,), residuals (F-1, S))."""
    cands = [residuals_numpy(q, p) for p in TEMPORAL_PREDICTORS]
    costs = np.stack([residual_cost(r) for r in cands])
    best = np.argmin(costs, axis=0).astype(np.uint8)
    r = np.choose(best[None, :], cands) if len(cands[0]) else cands[0]
    return best, r
