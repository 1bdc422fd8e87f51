"""Stage 5, coding: residual streams -> entropy-coded payload + header -> container bytes.

Per clip: the header (frame time text, joint modes, FIXED values, step codes, predictor ids,
first integers, two-angle poles, IK chain data) and the payload (the stream coder's bytes of
the residual streams, each ``F - 1`` long), sealed in the checksummed container of
:mod:`mocap_archive.codec.format`. A coder with a device path (``encode_strided``: the ctx
coder) codes every clip's residuals where they are, in one launch, and only coded bytes and
first integers come back to the host; other coders get each clip's streams on a thread pool
(zstd releases the GIL). Both give the same bytes.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mocap_archive.codec.entropy import CODER_IDS, StreamCoder
from mocap_archive.codec.format import ByteWriter, Container, pack_container
from mocap_archive.codec.layout import RotMode
from mocap_archive.codec.stages.predict import Predicted
from mocap_archive.errors import MocapArchiveError
from mocap_archive.ids import PREDICTOR_IDS, REPRESENTATION_IDS
from mocap_archive.metrics import acl_raw_bytes

__all__ = ["EncodedClip", "EncodeError", "REPRESENTATION_MARGIN", "code", "choose_representations"]

_PREDICTOR_NAMES = {v: k for k, v in PREDICTOR_IDS.items()}

#: a representation is coded where its estimate is within this share of the clip's smallest
#: (zstd-3 ranked as zstd-19 on all 532 codings of the 266 dev clips at both metrics, 0.01 cm;
#: at 0.02 one clip was coded in the larger form, at 0.005 five)
REPRESENTATION_MARGIN = 0.03


class EncodeError(MocapArchiveError):
    """A clip that cannot be coded (the message does not repeat the clip's source: callers
    name it)."""


@dataclass
class EncodedClip:
    """Coded bytes plus what the encoder measured on them."""

    data: bytes
    frames: int
    joints: int  # End Sites included
    max_error: float  # of the bounded metric (positions or shell vertices)
    max_position_error: float
    mean_position_error: float  # the paper's E
    gain: float
    header_bytes: int
    payload_bytes: int
    predictors: dict[str, int] = field(default_factory=dict)

    @property
    def size(self) -> int:
        return len(self.data)

    @property
    def acl_raw_bytes(self) -> int:
        return acl_raw_bytes(self.joints, self.frames)


def code(
    predicted: Predicted, coder: StreamCoder, error_bound: float, clips: np.ndarray | None = None
) -> list[EncodedClip | EncodeError | None]:
    """Stage 5: one :class:`EncodedClip` per clip of the batch, or the :class:`EncodeError`
    of a clip whose gain search failed; ``clips`` (bool ``(C,)``) codes only those clips, the
    others giving None."""
    quantized = predicted.quantized
    plan = quantized.plan
    b = plan.batch
    on_device = plan.device is not None and hasattr(coder, "encode_strided")
    if on_device:
        payloads = _device_payloads(predicted, coder)
        firsts = _first_rows(predicted)
    else:
        blocks = predicted.host_residuals()
    representation = REPRESENTATION_IDS[plan.representation]

    def one(c: int) -> EncodedClip | EncodeError | None:
        if clips is not None and not clips[c]:
            return None
        if quantized.failed[c]:
            return EncodeError(f"cannot meet error bound {error_bound:g}: its values are too large for steps that fine")
        clip = plan.analysis.clips[c]
        layout = plan.layouts[c].layout
        ik = predicted.ik.get(c)
        if on_device:
            first = firsts[c]
            ids = predicted.predictors[b.stream_start[c] : b.stream_start[c + 1]] if ik is None else ik.predictors
            payload = payloads[c] if ik is None else coder.encode_columns(ik.residuals)
        else:
            block = blocks[c]
            first = block[0] if len(block) else np.zeros(layout.num_streams, np.int64)
            ids, streams = predicted.clip_streams(c, block)
            payload = coder.encode_columns(streams)
        w = ByteWriter()
        w.text(clip.frame_time_text)
        w.array(layout.rot_mode | (layout.trans_mode << 4), "u1")
        w.array(plan.fixed[c], "<f8")
        w.array(quantized.codes[plan.group_start[c] : plan.group_start[c + 1]], "<u2")
        w.array(ids, "u1")
        w.ints(first)
        w.array(plan.poles[c][layout.rot_mode == RotMode.DIRECTION], "<f4")
        header = w.getvalue() + (ik.header if ik is not None else b"")
        data = pack_container(Container(CODER_IDS[coder.name], representation, clip.num_frames, header, payload))
        counts = {_PREDICTOR_NAMES[int(i)]: int(n) for i, n in zip(*np.unique(ids, return_counts=True))}
        return EncodedClip(
            data=data,
            frames=clip.num_frames,
            joints=clip.skeleton.num_joints,
            max_error=float(quantized.clip_err[c]),
            max_position_error=float(quantized.pos_max[c]),
            mean_position_error=float(quantized.pos_mean[c]),
            gain=float(quantized.gains[c]),
            header_bytes=len(header),
            payload_bytes=len(payload),
            predictors=counts,
        )

    workers = min(32, os.cpu_count() or 1, b.num_clips)
    if workers <= 1:
        return [one(c) for c in range(b.num_clips)]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(one, range(b.num_clips)))


def choose_representations(
    candidates: Sequence[Predicted], coder: StreamCoder, error_bound: float
) -> np.ndarray:
    """bool ``(R, C)``: which of the R candidate representations of the same clips stage 5
    codes for each clip (``representation="auto"`` keeps the smallest of those coded).

    Coding a representation that loses costs a full coding: zstd-19 took about 60 % of a CUDA
    encode, twice over. A coder with an ``estimator`` (a cheap coder whose sizes rank like its
    own: zstd at level 3, about a seventh of level 19's time) first codes every candidate with
    it, exact headers included; a candidate is then coded for real only where its estimate is
    within :data:`REPRESENTATION_MARGIN` of the clip's smallest, and where all estimates are
    equal (the same streams: no joint took the two-angle form) only the first. Other coders
    (ctx codes on the device, fast) and a single candidate code everything. Failed clips code
    both: their errors come from stage 5 as before.
    """
    count = candidates[0].quantized.plan.batch.num_clips if candidates else 0
    estimator = getattr(coder, "estimator", None)
    if len(candidates) < 2 or estimator is None:
        return np.ones((len(candidates), count), bool)
    sizes = np.array([[r.size if isinstance(r, EncodedClip) else np.inf for r in code(p, estimator, error_bound)]
                      for p in candidates])
    wanted = sizes <= sizes.min(axis=0) * (1.0 + REPRESENTATION_MARGIN)
    tie = np.isfinite(sizes[0]) & np.all(sizes == sizes[0], axis=0)  # e.g. no joint takes the two-angle form
    wanted[1:, tie] = False
    return wanted


def _stream_layout(predicted: Predicted) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(start, length, stride) of every residual stream of the batch in ``predicted.residuals``:
    frames 1 .. F - 1 of stream s of clip c (row 0 holds the first integers)."""
    b = predicted.quantized.plan.batch
    streams = np.diff(b.stream_start).astype(np.int64)
    clip = np.repeat(np.arange(b.num_clips), streams)
    local = np.arange(len(clip)) - b.stream_start[clip]
    frames = np.diff(b.frame_start).astype(np.int64)[clip]
    return b.value_start[clip] + streams[clip] + local, np.maximum(frames - 1, 0), np.maximum(streams[clip], 1)


def _device_payloads(predicted: Predicted, coder: StreamCoder) -> list[bytes]:
    """Every clip's payload, coded on the device straight from the residual array."""
    from mocap_archive.kernels.predict import StreamLayout

    plan = predicted.quantized.plan
    layout = StreamLayout(*_stream_layout(predicted), device=plan.device)
    return coder.encode_strided(predicted.residuals, layout, plan.batch.stream_start)


def _first_rows(predicted: Predicted) -> list[np.ndarray]:
    """Row 0 of every clip's residual block (its first integers, ``(S,)``): the only residuals
    a device-coded clip downloads."""
    from mocap_archive.kernels.batch import gather

    b = predicted.quantized.plan.batch
    streams = np.diff(b.stream_start).astype(np.int64)
    clip = np.repeat(np.arange(b.num_clips), streams)
    index = b.value_start[clip] + np.arange(len(clip)) - b.stream_start[clip]
    rows = gather(predicted.residuals, index)
    return [rows[b.stream_start[c] : b.stream_start[c + 1]] for c in range(b.num_clips)]
