"""Stage 4, prediction: integer streams -> residual streams, a temporal predictor per stream.

Each seekable segment (``codec.segments``) is predicted on its own: its first frame is sent
as is. ``predictor="auto"`` picks per stream and segment the cheapest of last (the paper's SPBLF), linear,
damped, accel and half-accel (:func:`mocap_archive.kernels.predict.choose_predictors`: one thread per stream of the
whole batch, closed loop in the integer domain); a named temporal predictor forces it. The
IK predictors (``"ik"``, ``"ik-velocity"``, two-angle only, opt-in: on the dev clips they
never paid for their end-effector streams, see benchmarks/results/rd.md) run per clip on the
host, over the chains of its layout.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from mocap_archive.codec.chains import chain_table, motion_chains
from mocap_archive.codec.format import ByteWriter
from mocap_archive.codec.segments import SegmentTable
from mocap_archive.codec.settings import CodecSettings
from mocap_archive.codec.stages.search import Quantized
from mocap_archive.ids import LINEAR, PREDICTOR_IDS
from mocap_archive.kernels.ik import ik_residuals_numpy
from mocap_archive.kernels.predict import StreamLayout, choose_predictors, choose_predictors_numpy, residuals_numpy

__all__ = ["Predicted", "IkStreams", "predict"]


@dataclass(frozen=True, eq=False)
class IkStreams:
    """One IK-predicted clip: its predictor ids ``(S,)``, residuals ``(F - 1, S + 3 K)`` (the
    K chains' end-effector streams follow the regular ones) and the chain header bytes."""

    predictors: np.ndarray
    residuals: np.ndarray
    header: bytes


@dataclass(eq=False)
class Predicted:
    """Stage 4's result.

    Attributes:
        quantized: what was predicted.
        segments: the clips' seekable segments (``codec.segments``); prediction restarts at
            each one's first frame.
        predictors: uint8 ``(total segment streams,)``: the predictor id of every stream of
            every segment (``segments.stream_start`` offsets).
        residuals: int64 ``(total_values,)`` in the layout of ``quantized.q``; the row of each
            segment's first frame holds its integers, every other row the residuals of its
            frame (numpy or on the device).
        ik: the clips coded with IK prediction, by clip index (one segment each; they
            replace the above).
    """

    quantized: Quantized
    segments: SegmentTable
    predictors: np.ndarray
    residuals: Any
    ik: dict[int, IkStreams] = field(default_factory=dict)

    def host_residuals(self) -> list[np.ndarray]:
        """Per clip, its ``(F, S)`` block of :attr:`residuals` on the host (one download)."""
        flat = self.residuals if self.quantized.plan.device is None else self.residuals.numpy()
        return self.quantized.plan.batch.split_values(flat)

    def segment_ids(self, c: int) -> list[np.ndarray]:
        """Clip ``c``'s predictor ids, one ``(S,)`` array a segment."""
        ik = self.ik.get(c)
        if ik is not None:
            return [ik.predictors]
        seg, start = self.segments, self.stream_start
        return [self.predictors[start[g] : start[g + 1]] for g in range(seg.clip_start[c], seg.clip_start[c + 1])]

    def clip_streams(self, c: int, block: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Clip ``c``'s segments from its ``block``: (first integers ``(S,)``, the residual
        streams its payload codes as the columns of an ``(F_g - 1, S)`` array) each (IK clips
        add their end-effector streams)."""
        ik = self.ik.get(c)
        if ik is not None:
            return [(block[0], ik.residuals)]
        seg = self.segments
        out = []
        for g in range(seg.clip_start[c], seg.clip_start[c + 1]):
            a, n = int(seg.frame0[g]), int(seg.frames[g])
            out.append((block[a], block[a + 1 : a + n]))
        return out

    @cached_property
    def stream_start(self) -> np.ndarray:
        """int64 ``(N + 1,)``: offsets of each segment's streams in :attr:`predictors`."""
        return self.segments.stream_start(np.diff(self.quantized.plan.batch.stream_start))


def predict(quantized: Quantized, settings: CodecSettings) -> Predicted:
    """Stage 4 of ``quantized`` with ``settings.predictor``, segment by segment."""
    plan = quantized.plan
    b = plan.batch
    name = settings.predictor
    forced = None if name == "auto" or name.startswith("ik") else PREDICTOR_IDS[name]
    frames, streams = np.diff(b.frame_start).astype(np.int64), np.diff(b.stream_start).astype(np.int64)
    segments = SegmentTable.of(frames, 0 if name.startswith("ik") else settings.segment_frames)
    if plan.device is None:
        residuals = np.zeros(b.num_values, np.int64)
        ids = []
        blocks = list(zip(b.split_values(quantized.q), b.split_values(residuals)))
        for c, a, n in zip(segments.clip, segments.frame0, segments.frames):
            q, r = blocks[c][0][a : a + n], blocks[c][1][a : a + n]
            if forced is None:
                pid, res = choose_predictors_numpy(q, settings.temporal_predictors)
            else:
                pid, res = np.full(q.shape[1], forced, np.uint8), residuals_numpy(q, forced)
            r[:1], r[1:] = q[:1], res
            ids.append(pid.astype(np.uint8))
        predictors = np.concatenate(ids or [np.zeros(0, np.uint8)])
    else:
        layout = StreamLayout(*segments.streams(b.value_start, streams, 0), device=plan.device)
        residuals, ids_dev, _ = choose_predictors(quantized.q, layout, forced, columns=settings.temporal_predictors)
        predictors = ids_dev.numpy().astype(np.uint8)
    ik = _ik_streams(quantized, settings) if name.startswith("ik") else {}
    return Predicted(quantized, segments, predictors, residuals, ik)


def _ik_streams(quantized: Quantized, settings: CodecSettings) -> dict[int, IkStreams]:
    """The paper's IKBP per clip: every chain's THETA/PHI streams on the IK predictor, driven by
    a quantized end-effector stream (linear predictor) sent after the regular streams; the
    other streams keep the cheapest temporal predictor."""
    plan = quantized.plan
    b = plan.batch
    q_host = quantized.q if plan.device is None else quantized.q.numpy()
    true_pos = plan.analysis.gpos if plan.device is None else plan.analysis.gpos.numpy()
    steps = quantized.steps()
    mode = PREDICTOR_IDS[settings.predictor]
    s_ee = settings.ik_ee_step * settings.error_bound
    out: dict[int, IkStreams] = {}
    for c, q in enumerate(b.split_values(q_host)):
        layout = plan.layouts[c].layout
        chains = motion_chains(layout) if len(q) >= 2 else []
        if quantized.failed[c] or not chains:
            continue
        group_steps = steps[plan.group_start[c] : plan.group_start[c + 1]]
        table = chain_table(layout, chains, plan.poles[c], group_steps)
        pos = true_pos[b.sample_start[c] : b.sample_start[c + 1]].reshape(len(q), layout.skeleton.num_joints, 3)
        tip = [ch.end_effector for ch in chains]
        base = [ch.base for ch in chains]
        ee = np.rint((pos[:, tip] - pos[:, base]) / s_ee).astype(np.int64)
        ee_res = residuals_numpy(ee.reshape(len(q), -1), LINEAR)
        ids, temporal = choose_predictors_numpy(q, settings.temporal_predictors)
        residuals = ik_residuals_numpy(q, table, ee, s_ee, np.full(len(chains), mode), out=temporal)
        for k in range(len(chains)):
            ids[table.columns(k)] = mode
        w = ByteWriter()
        w.array([s_ee], "<f8")
        w.ints(ee[0].ravel())
        out[c] = IkStreams(ids, np.concatenate([residuals, ee_res], axis=1), w.getvalue())
    return out
