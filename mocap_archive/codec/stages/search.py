"""Stage 3, the gain search: the coarsest verified steps of every clip of a plan.

The gain-1 steps meet the bound by construction (:mod:`mocap_archive.codec.steps`), but leave
most of it unused; so all steps of a clip are loosened by one gain, searched by bisection in
log2 between 1 and 16, each trial verified by quantizing, decoding and measuring every frame
(:func:`mocap_archive.kernels.quantize.quantize`: one launch for the whole batch, inactive
clips skipped). Error is not monotone in the gain, so only verified trials are kept: the
integers of the best passing trial of each clip are copied aside on the device as the search
goes. Only the clips' largest errors come back to the host between trials.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mocap_archive.codec.format import decode_step, encode_step
from mocap_archive.codec.settings import CodecSettings
from mocap_archive.codec.stages.plan import Plan
from mocap_archive.kernels.quantize import QuantizeOutputs, keep, quantize, quantize_numpy

__all__ = ["Quantized", "search_gains", "MARGIN", "GAIN_MAX", "GAIN_STEPS"]

GAIN_MAX = 16.0  # the coarsest gain tried
GAIN_STEPS = 7  # bisection rounds in log2(gain)
MARGIN = 1.0 - 1e-9  # keeps float64 round-off of another device's decoder inside eps
_MIN_GAIN = 1e-6  # below this, a clip cannot meet the bound (values too large for its steps)


@dataclass(eq=False)
class Quantized:
    """Stage 3's result.

    Attributes:
        plan: the plan searched.
        codes: uint16 ``(total_groups,)``: the chosen step of every group, as coded in headers.
        gains: float64 ``(C,)``; failed: bool ``(C,)``: no gain met the bound.
        q: int64 ``(total_values,)``: the integers of the chosen steps (numpy or on the device).
        clip_err: float64 ``(C,)``: largest error of the bounded points (positions or shell).
        pos_max, pos_mean: float64 ``(C,)``: largest and mean joint position error.
    """

    plan: Plan
    codes: np.ndarray
    gains: np.ndarray
    failed: np.ndarray
    q: Any
    clip_err: np.ndarray
    pos_max: np.ndarray
    pos_mean: np.ndarray

    def steps(self) -> np.ndarray:
        """float64 ``(total_groups,)``: the decoded steps of :attr:`codes`."""
        return decode_step(self.codes)


class _Trials:
    """Runs verification trials of a plan and keeps each clip's best passing one."""

    def __init__(self, plan: Plan, shell_distance: float) -> None:
        self.plan = plan
        self.shell = shell_distance
        self.group_clip = plan.group_clip()
        b = plan.batch
        if plan.device is None:
            self.out: QuantizeOutputs | None = None  # quantize_numpy allocates it
            self.best = self._numpy_outputs()
        else:
            self.out = QuantizeOutputs.empty(plan.device_batch)
            self.best = QuantizeOutputs.empty(plan.device_batch)
        self.codes = np.zeros(len(plan.base_steps), np.uint16)
        self.clip_err = np.zeros(b.num_clips)

    def _numpy_outputs(self) -> QuantizeOutputs:
        b = self.plan.batch
        return QuantizeOutputs(
            q=np.zeros(b.num_values, np.int64), gpos=None, grot=None, frame_err=None,
            frame_pos_max=np.zeros(b.num_frames), frame_pos_sum=np.zeros(b.num_frames), clip_err=None,
        )

    def run(self, gains: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Step codes ``(total_groups,)`` at ``gains`` and each clip's error (0 where inactive)."""
        codes = encode_step(self.plan.base_steps * gains[self.group_clip])
        stream_steps = decode_step(codes)[self.plan.stream_group]
        if self.plan.device is None:
            self.out = quantize_numpy(self.plan.batch, stream_steps, active, self.shell, self.out)
            return codes, self.out.clip_err.copy()
        quantize(self.plan.device_batch, stream_steps, active, self.shell, self.out)
        return codes, self.out.clip_err.numpy()

    def keep(self, ok: np.ndarray, codes: np.ndarray, err: np.ndarray) -> None:
        """The last trial becomes the best one of the clips in ``ok``."""
        if not ok.any():
            return
        keep(self.plan.batch if self.plan.device is None else self.plan.device_batch, self.out, ok, self.best)
        chosen = ok[self.group_clip]
        self.codes[chosen] = codes[chosen]
        self.clip_err[ok] = err[ok]


def search_gains(plan: Plan, settings: CodecSettings) -> Quantized:
    """Stage 3 over ``plan`` with ``settings``' bound, metric and ``gain_search`` switch."""
    n = plan.num_clips
    limit = settings.error_bound * MARGIN
    trials = _Trials(plan, settings.shell_distance if settings.metric == "shell" else 0.0)
    # gain 1 must pass, else halve: the bound is rigorous, this only guards against round-off
    gain = np.ones(n)
    failed = np.zeros(n, bool)
    pending = np.ones(n, bool)
    while pending.any():
        codes, err = trials.run(gain, pending)
        trials.keep(pending & (err <= limit), codes, err)
        pending &= err > limit
        gain[pending] *= 0.5
        failed |= pending & (gain < _MIN_GAIN)
        pending &= ~failed
    streams = np.diff(plan.batch.stream_start)
    search = ~failed & (streams > 0) & settings.gain_search
    best_gain = gain.copy()
    lo, hi = np.log2(gain), np.log2(gain * GAIN_MAX)
    for _ in range(GAIN_STEPS if search.any() else 0):
        mid = 0.5 * (lo + hi)
        g = np.power(2.0, mid)  # as 2.0 ** m: the same bits as a scalar search
        codes, err = trials.run(g, search)
        ok = search & (err <= limit)
        trials.keep(ok, codes, err)
        best_gain = np.where(ok, g, best_gain)
        lo = np.where(ok, mid, lo)
        hi = np.where(search & ~ok, mid, hi)
    best = trials.best
    frames = np.diff(plan.batch.frame_start)
    pos_max_f = best.frame_pos_max if plan.device is None else best.frame_pos_max.numpy()
    pos_sum_f = best.frame_pos_sum if plan.device is None else best.frame_pos_sum.numpy()
    starts = plan.batch.frame_start[:-1]
    nonempty = frames > 0
    pos_max = np.zeros(n)
    pos_sum = np.zeros(n)
    if nonempty.any():
        pos_max[nonempty] = np.maximum.reduceat(pos_max_f, starts[nonempty])
        pos_sum[nonempty] = np.add.reduceat(pos_sum_f, starts[nonempty])
    joints = np.diff(plan.batch.joint_start)
    pos_mean = pos_sum / np.maximum(frames * joints, 1)
    return Quantized(plan, trials.codes, best_gain, failed, best.q, trials.clip_err, pos_max, pos_mean)
