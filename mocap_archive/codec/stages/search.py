"""Stage 3, the gain search: the coarsest verified steps of every clip of a plan.

The gain-1 steps meet the bound by construction (:mod:`mocap_archive.codec.steps`), but leave
most of it unused; so all steps of a clip are loosened by one gain, each candidate verified by
quantizing, decoding and measuring every frame (:func:`mocap_archive.kernels.quantize.quantize`:
one launch per round for all clips still searching). Only verified trials are kept: the
integers of the best passing trial of each clip are copied aside on the device as the search
goes, and only the clips' largest errors come back to the host between rounds.

How candidates are chosen. The error of a trial is the largest of many rounding errors, so
``log2(error) = log2(gain) + c + noise``: proportional to the gain, with a clip constant ``c``
and a noise that is *independent* from one gain to the next, even 1/64 octave apart (sd about
0.1 octave, on both representations of the 18 ACL and 40 dev clips). So there is no sharp
threshold to bracket: a gain just below a failed one may fail and one above may pass, and
bisection spends most of its trials far from where passing becomes unlikely. Instead each
round estimates ``c`` from the clip's trials so far (a pass gives its error; a failure is
taken to have exceeded the bound by :data:`FAIL_EXCESS`) and tries, above the best verified
gain ``b``, the ``x = log2(gain)`` on the grid that maximises the expected improvement
``(x - b) P(pass at x)`` under that model. Starting at gain 2 (gain-1 errors are 0.3-0.65 of
the bound), the :data:`TRIALS` = 5 trials of a clip reach a larger gain than the 8 trials of
a bisection did (+0.023 octave on average over those 116 clip representations; see
benchmarks/results/encoder-kernels.md). A search trial stops as soon as its clip is known to
fail (``limit``), which makes failures cheap where threads run in order (the CPU); only the
pass or fail of such a trial is used, so every device takes the same decisions.

A clip with no verified trial falls back to gain 1, which must pass (the bound is rigorous,
this only guards against round-off); a clip failing even there (or a bound that does not
hold) is retried with whole errors at gains shrunk in proportion to its excess, fails below
:data:`_MIN_GAIN`, and otherwise climbs again from its verified gain with an error model
made from those trials only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from mocap_archive.codec.format import decode_step, encode_step
from mocap_archive.codec.settings import CodecSettings
from mocap_archive.codec.stages.plan import Plan
from mocap_archive.kernels.quantize import QuantizeOutputs, keep, quantize, quantize_numpy

__all__ = ["Quantized", "search_gains", "position_stats", "MARGIN", "GAIN_MAX", "GRID", "TRIALS"]

GAIN_MAX = 16.0  # the coarsest gain tried
GRID = 64  # candidate gains are 2 ** (k / GRID)
TRIALS = 5  # search trials per clip (the gain-1 fallback aside)
FIRST = GRID  # the first candidate: gain 2
SPREAD = 0.1  # sd of log2(error / gain) from one trial to the next
FAIL_EXCESS = 0.1  # log2 excess a failed trial is taken to have had
MARGIN = 1.0 - 1e-9  # keeps float64 round-off of another device's decoder inside eps
_MIN_GAIN = 1e-6  # below this, a clip cannot meet the bound (values too large for its steps)
_X_MAX = math.log2(GAIN_MAX)


def _best_z_table() -> tuple[np.ndarray, np.ndarray]:
    """``(D(z), z)``: the maximiser z of ``(D - z) Phi(z)`` satisfies ``D = z + Phi(z) / phi(z)``,
    increasing in z, so the table inverts it by interpolation."""
    z = np.linspace(-4.0, 6.0, 2001)
    cdf = np.array([0.5 * (1.0 + math.erf(v / math.sqrt(2.0))) for v in z])
    pdf = np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)
    return z + cdf / pdf, z


_D, _Z = _best_z_table()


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
        trials: int64 ``(C,)``: verification trials each clip took.
    """

    plan: Plan
    codes: np.ndarray
    gains: np.ndarray
    failed: np.ndarray
    q: Any
    clip_err: np.ndarray
    pos_max: np.ndarray
    pos_mean: np.ndarray
    trials: np.ndarray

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
        self.count = np.zeros(b.num_clips, np.int64)

    def _numpy_outputs(self) -> QuantizeOutputs:
        b = self.plan.batch
        return QuantizeOutputs(
            q=np.zeros(b.num_values, np.int64), gpos=None, grot=None, frame_err=None,
            frame_pos_max=np.zeros(b.num_frames), frame_pos_sum=np.zeros(b.num_frames), clip_err=None,
        )

    def run(
        self, gains: np.ndarray, active: np.ndarray, limit: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Step codes ``(total_groups,)`` at ``gains`` and each clip's error (0 where inactive;
        with ``limit``, only a lower bound where it exceeds the limit)."""
        codes = encode_step(self.plan.base_steps * gains[self.group_clip])
        stream_steps = decode_step(codes)[self.plan.stream_group]
        self.count += active
        if self.plan.device is None:
            self.out = quantize_numpy(self.plan.batch, stream_steps, active, self.shell, self.out)
            return codes, self.out.clip_err.copy()
        quantize(self.plan.device_batch, stream_steps, active, self.shell, self.out, limit)
        return codes, self.out.clip_err.numpy()

    def keep(self, ok: np.ndarray, codes: np.ndarray, err: np.ndarray) -> None:
        """The last trial becomes the best one of the clips in ``ok``."""
        if not ok.any():
            return
        keep(self.plan.batch if self.plan.device is None else self.plan.device_batch, self.out, ok, self.best)
        chosen = ok[self.group_clip]
        self.codes[chosen] = codes[chosen]
        self.clip_err[ok] = err[ok]


class _Search:
    """Per-clip state of the candidate search: x = log2(gain); candidates lie on the grid
    ``k / GRID`` above the best verified x (gain 1, the fallback, until one passes)."""

    def __init__(self, n: int, limit: float) -> None:
        self.limit = limit
        self.t = math.log2(limit)
        self.best = np.full(n, -np.inf)  # best verified x
        self.best_gain = np.ones(n)  # its gain
        self.tried: list[tuple[np.ndarray, np.ndarray]] = []  # (k, active) of every search round
        self.r_sum = np.zeros(n)
        self.r_count = np.zeros(n)

    def record(self, gain: np.ndarray, active: np.ndarray, err: np.ndarray, complete: bool) -> np.ndarray:
        """Adds a trial at ``gain`` of the ``active`` clips; returns the clips that passed
        (each pass is above the clip's best so far). ``complete``: the errors of failed
        clips are whole, not cut short, so they count as measured."""
        x = np.log2(gain)
        ok = active & (err <= self.limit)
        self.best = np.where(ok, x, self.best)
        self.best_gain = np.where(ok, gain, self.best_gain)
        measured = np.log2(np.maximum(err, 1e-300)) - x
        r = np.where((ok | complete) & np.isfinite(measured), measured, self.t - x + FAIL_EXCESS)
        self.r_sum += np.where(active, r, 0.0)
        self.r_count += active
        return ok

    def forget(self, clips: np.ndarray) -> None:
        """Drops the error model of ``clips`` (every trial failed: it did not hold)."""
        self.r_sum[clips] = 0.0
        self.r_count[clips] = 0.0

    def candidates(self, searching: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The next k of every searching clip and whether it has one (none above GAIN_MAX)."""
        count = np.maximum(self.r_count, 1.0)
        s = SPREAD * np.sqrt(1.0 + 1.0 / count)
        m = self.t - self.r_sum / count
        b = np.where(np.isfinite(self.best), self.best, 0.0)
        x = np.minimum(m - s * np.interp((m - b) / s, _D, _Z), _X_MAX)
        k = np.maximum(np.rint(x * GRID), np.floor(b * GRID) + 1).astype(np.int64)
        for _ in self.tried:  # a trial already run gives the same answer: step past it
            for kt, at in self.tried:
                k = np.where(at & (k == kt), k + 1, k)
        return k, searching & (k <= round(GRID * _X_MAX))

    def climb(self, trials: "_Trials", k: np.ndarray, active: np.ndarray) -> None:
        """:data:`TRIALS` rounds from candidates ``k`` of the ``active`` clips; a trial stops
        once its clip fails (only pass or fail of a failed trial is used)."""
        cutoff = np.full(len(k), self.limit)
        for trial in range(TRIALS):
            if trial:
                k, active = self.candidates(active)
            if not active.any():
                return
            gain = np.power(2.0, k / GRID)
            codes, err = trials.run(gain, active, cutoff)
            self.tried.append((k, active))
            trials.keep(self.record(gain, active, err, complete=False), codes, err)


def search_gains(plan: Plan, settings: CodecSettings) -> Quantized:
    """Stage 3 over ``plan`` with ``settings``' bound, metric and ``gain_search`` switch."""
    n = plan.num_clips
    limit = settings.error_bound * MARGIN
    trials = _Trials(plan, settings.shell_distance if settings.metric == "shell" else 0.0)
    searching = (np.diff(plan.batch.stream_start) > 0) & settings.gain_search
    search = _Search(n, limit)
    search.climb(trials, np.full(n, FIRST), searching)
    # no verified trial: gain 1, else shrink, with whole errors; a clip that shrank climbs again
    failed = np.zeros(n, bool)
    pending = ~np.isfinite(search.best)
    search.forget(pending)
    shrunk = np.zeros(n, bool)
    gain = np.ones(n)
    while pending.any():
        codes, err = trials.run(gain, pending)
        ok = search.record(gain, pending, err, complete=True)
        trials.keep(ok, codes, err)
        pending &= ~ok
        shrink = np.nan_to_num(0.9 * limit / np.maximum(err[pending], 1e-300), nan=0.0)  # NaN: the most
        gain[pending] *= np.clip(shrink, 1.0 / 16.0, 0.5)
        shrunk |= pending
        failed |= pending & (gain < _MIN_GAIN)
        pending &= ~failed
    if (shrunk & searching & ~failed).any():
        search.climb(trials, *search.candidates(shrunk & searching & ~failed))
    gain = np.where(failed, gain, search.best_gain)
    best = trials.best
    pos_max_f = best.frame_pos_max if plan.device is None else best.frame_pos_max.numpy()
    pos_sum_f = best.frame_pos_sum if plan.device is None else best.frame_pos_sum.numpy()
    pos_max, pos_mean = position_stats(plan, pos_max_f, pos_sum_f)
    return Quantized(plan, trials.codes, gain, failed, best.q, trials.clip_err, pos_max, pos_mean, trials.count)


def position_stats(plan: Plan, frame_pos_max: np.ndarray, frame_pos_sum: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per clip, the largest and the mean joint position error, from per-frame largest and
    summed ones (host arrays ``(total_frames,)``)."""
    n = plan.num_clips
    frames = np.diff(plan.batch.frame_start)
    starts = plan.batch.frame_start[:-1]
    nonempty = frames > 0
    pos_max = np.zeros(n)
    pos_sum = np.zeros(n)
    if nonempty.any():
        pos_max[nonempty] = np.maximum.reduceat(frame_pos_max, starts[nonempty])
        pos_sum[nonempty] = np.add.reduceat(frame_pos_sum, starts[nonempty])
    joints = np.diff(plan.batch.joint_start)
    return pos_max, pos_sum / np.maximum(frames * joints, 1)
