"""Stage 4, prediction: integer streams -> residual streams, a temporal predictor per stream.

``predictor="auto"`` picks per stream the cheapest of last (the paper's SPBLF), linear and
damped (:func:`mocap_archive.kernels.predict.choose_predictors`: one thread per stream of the
whole batch, closed loop in the integer domain); a named temporal predictor forces it. The
IK predictors (``"ik"``, ``"ik-velocity"``, two-angle only, opt-in: on the dev clips they
never paid for their end-effector streams, see benchmarks/results/rd.md) run per clip on the
host, over the chains of its layout.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mocap_archive.codec.chains import chain_table, motion_chains
from mocap_archive.codec.format import ByteWriter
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
        predictors: uint8 ``(total_streams,)`` predictor id of every stream.
        residuals: int64 ``(total_values,)`` in the layout of ``quantized.q``; row 0 of each
            clip holds its first integers, row n >= 1 the residuals of frame n (numpy or on the
            device).
        ik: the clips coded with IK prediction, by clip index (they replace the above).
    """

    quantized: Quantized
    predictors: np.ndarray
    residuals: Any
    ik: dict[int, IkStreams] = field(default_factory=dict)

    def host_residuals(self) -> list[np.ndarray]:
        """Per clip, its ``(F, S)`` block of :attr:`residuals` on the host (one download)."""
        flat = self.residuals if self.quantized.plan.device is None else self.residuals.numpy()
        return self.quantized.plan.batch.split_values(flat)

    def clip_streams(self, c: int, block: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Clip ``c``'s predictor ids and the residual streams its payload codes, as the
        columns of an ``(F - 1, S)`` array (IK clips add their end-effector streams), from its
        ``block``."""
        ik = self.ik.get(c)
        b = self.quantized.plan.batch
        ids = self.predictors[b.stream_start[c] : b.stream_start[c + 1]] if ik is None else ik.predictors
        return ids, block[1:] if ik is None else ik.residuals


def predict(quantized: Quantized, settings: CodecSettings) -> Predicted:
    """Stage 4 of ``quantized`` with ``settings.predictor``."""
    plan = quantized.plan
    b = plan.batch
    name = settings.predictor
    forced = None if name == "auto" or name.startswith("ik") else PREDICTOR_IDS[name]
    if plan.device is None:
        residuals = np.zeros(b.num_values, np.int64)
        ids = []
        for q, r in zip(b.split_values(quantized.q), b.split_values(residuals)):
            if forced is None:
                pid, res = choose_predictors_numpy(q)
            else:
                pid, res = np.full(q.shape[1], forced, np.uint8), residuals_numpy(q, forced)
            r[:1], r[1:] = q[:1], res
            ids.append(pid.astype(np.uint8))
        predictors = np.concatenate(ids or [np.zeros(0, np.uint8)])
    else:
        frames = np.diff(b.frame_start).astype(np.int64)
        streams = np.diff(b.stream_start).astype(np.int64)
        clip = np.repeat(np.arange(b.num_clips), streams)
        local = np.arange(len(clip)) - b.stream_start[clip]
        layout = StreamLayout(b.value_start[clip] + local, frames[clip], np.maximum(streams[clip], 1), device=plan.device)
        residuals, ids_dev, _ = choose_predictors(quantized.q, layout, forced)
        predictors = ids_dev.numpy().astype(np.uint8)
    ik = _ik_streams(quantized, settings) if name.startswith("ik") else {}
    return Predicted(quantized, predictors, residuals, ik)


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
        ids, temporal = choose_predictors_numpy(q)
        residuals = ik_residuals_numpy(q, table, ee, s_ee, np.full(len(chains), mode), out=temporal)
        for k in range(len(chains)):
            ids[table.columns(k)] = mode
        w = ByteWriter()
        w.array([s_ee], "<f8")
        w.ints(ee[0].ravel())
        out[c] = IkStreams(ids, np.concatenate([residuals, ee_res], axis=1), w.getvalue())
    return out
