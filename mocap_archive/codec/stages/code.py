"""Stage 5, coding: residual streams -> entropy-coded payload + header -> container bytes.

Per clip: the header (frame time text, joint modes, FIXED values, step codes, predictor ids,
first integers (with segments: their length, every segment's predictor ids and first integers,
the payload lengths), two-angle poles, IK chain data) and the payload (the stream coder's bytes of each segment's residual
streams, each one frame shorter than its segment, one after the other), sealed in the checksummed container of
:mod:`mocap_archive.codec.format`. A coder with a device path (``encode_strided``: the ctx
coder) codes every clip's residuals where they are, in one launch, and only coded bytes and
first integers come back to the host; other coders get each clip's residual block on a thread
pool (zstd releases the GIL). Both give the same bytes. Of two candidate representations
(``auto``) each clip keeps the smaller; zstd first ranks them with a cheap estimate. A clip is
written in the oldest container version that holds it (4, or 5 where it names the accel
predictors), so a reader of version 4 decodes every clip it can.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mocap_archive.codec.entropy import CODER_IDS, StreamCoder
from mocap_archive.codec.format import ByteWriter, Container, oldest_version, pack_container, write_fixed, write_segments
from mocap_archive.codec.layout import RotMode
from mocap_archive.codec.stages.predict import Predicted
from mocap_archive.errors import MocapArchiveError
from mocap_archive.ids import PREDICTOR_IDS, REPRESENTATION_IDS
from mocap_archive.metrics import acl_raw_bytes

__all__ = ["EncodedClip", "EncodeError", "REPRESENTATION_MARGIN", "DEVICE_CODED_WORKERS", "code"]

_PREDICTOR_NAMES = {v: k for k, v in PREDICTOR_IDS.items()}

#: a representation is coded where its estimate is within this share of the clip's smallest
#: (zstd-3 ranked as zstd-19 on all 532 codings of the 266 dev clips at both metrics, 0.01 cm;
#: at 0.02 one clip was coded in the larger form, at 0.005 five; 13 % of them are coded in both)
REPRESENTATION_MARGIN = 0.03


#: threads that assemble device-coded clips (headers, containers: Python under the GIL, which
#: a pool only slows: the code stage of 30 CMU clips, ctx on the 2-core CPU, took 0.42 s on one
#: thread and 0.45-0.47 s on two)
DEVICE_CODED_WORKERS = 1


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


class _Candidate:
    """One representation of a batch, ready to code clip by clip on any thread: its residual
    blocks on the host, or (a device coder) its segments' payloads and first integers."""

    def __init__(self, predicted: Predicted, coder: StreamCoder) -> None:
        self.predicted = predicted
        plan = predicted.quantized.plan
        self.on_device = plan.device is not None and hasattr(coder, "encode_strided")
        if self.on_device:
            self.payloads = _device_payloads(predicted, coder)
            self.firsts = _first_rows(predicted)
        else:
            self.blocks = predicted.host_residuals()
        self.representation = REPRESENTATION_IDS[plan.representation]

    def payload_bytes(self, c: int) -> int | None:
        """Clip ``c``'s payload size where the device has coded it already (None: the host codes
        it, as for IK-predicted clips)."""
        if not self.on_device or c in self.predicted.ik:
            return None
        seg = self.predicted.segments
        return sum(len(self.payloads[k]) for k in range(seg.clip_start[c], seg.clip_start[c + 1]))

    def segments(self, c: int, coder: StreamCoder) -> list[tuple[np.ndarray, np.ndarray, bytes]]:
        """Clip ``c``'s segments: (predictor ids, first integers, payload) each."""
        predicted = self.predicted
        ids = predicted.segment_ids(c)
        ik = predicted.ik.get(c)
        if self.on_device:
            seg = predicted.segments
            g = range(seg.clip_start[c], seg.clip_start[c + 1])
            if ik is not None:
                return [(ids[0], self.firsts[g[0]], coder.encode_columns(ik.residuals))]
            return [(i, self.firsts[k], self.payloads[k]) for i, k in zip(ids, g)]
        parts = predicted.clip_streams(c, self.blocks[c])
        return [(i, first, coder.encode_columns(streams)) for i, (first, streams) in zip(ids, parts)]

    def clip(self, c: int, coder: StreamCoder, error_bound: float) -> EncodedClip | EncodeError:
        """Clip ``c`` coded with ``coder`` (the stage's coder, or its estimator on the host)."""
        predicted = self.predicted
        quantized = predicted.quantized
        plan = quantized.plan
        if quantized.failed[c]:
            return EncodeError(f"cannot meet error bound {error_bound:g}: its values are too large for steps that fine")
        clip = plan.analysis.clips[c]
        layout = plan.layouts[c].layout
        ik = predicted.ik.get(c)
        segments = self.segments(c, coder)
        ids, firsts, payloads = (list(part) for part in zip(*segments))
        w = ByteWriter()
        w.text(clip.frame_time_text)
        w.array(layout.rot_mode | (layout.trans_mode << 4), "u1")
        write_fixed(w, plan.fixed[c], layout.fixed_predictions)
        w.array(quantized.codes[plan.group_start[c] : plan.group_start[c + 1]], "<u2")
        if len(segments) > 1:
            write_segments(w, int(predicted.segments.length[c]), ids, firsts, payloads)
        else:
            w.array(ids[0], "u1")
            w.ints(firsts[0])
        w.array(plan.pole_codes[c][layout.rot_mode == RotMode.DIRECTION], "u1")
        header = w.getvalue() + (ik.header if ik is not None else b"")
        payload = b"".join(payloads)
        data = pack_container(Container(CODER_IDS[coder.name], self.representation, clip.num_frames, header, payload,
                                        version=oldest_version(ids), segmented=len(segments) > 1))
        tally = np.bincount(np.concatenate(ids)).tolist()
        counts = {_PREDICTOR_NAMES[i]: n for i, n in enumerate(tally) if n}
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


def code(
    candidates: Predicted | Sequence[Predicted], coder: StreamCoder, error_bound: float
) -> list[EncodedClip | EncodeError]:
    """Stage 5: per clip of the batch, its smallest :class:`EncodedClip` over the candidate
    representations (``representation="auto"`` passes two, of the same clips), or the
    :class:`EncodeError` of a clip whose gain search failed in all of them.

    Coding a representation that loses costs a full coding: zstd-19 took about 60 % of a CUDA
    encode, twice over. A coder with an ``estimator`` (a cheap coder whose sizes rank like its
    own: zstd at level 3, about a seventh of level 19's time) first codes a clip's candidates
    with it, exact headers included, and codes for real only those within
    :data:`REPRESENTATION_MARGIN` of the smallest estimate (where all estimates are equal, the
    same streams: no joint took the two-angle form, only the first). A device coder's payloads
    are made already (ctx): the candidate with the smallest payload is assembled first, and
    another only where its payload alone is smaller than that whole clip (about 0.5 ms of
    header and container a clip on the host, which a GPU encode waits on). Other coders code
    every candidate. One task a clip on a thread pool (zstd releases the
    GIL), so a batch waits once, for its slowest clip; device-coded clips are only assembled
    here (:data:`DEVICE_CODED_WORKERS`).
    """
    cands = [_Candidate(p, coder) for p in ([candidates] if isinstance(candidates, Predicted) else candidates)]
    count = cands[0].predicted.quantized.plan.batch.num_clips if cands else 0
    # an estimator codes on the host: a device coder's payloads are made already (and it has none)
    estimator = getattr(coder, "estimator", None) if len(cands) > 1 and not cands[0].on_device else None

    def one(c: int) -> EncodedClip | EncodeError:
        order = list(range(len(cands)))
        payload = [k.payload_bytes(c) for k in cands]
        if estimator is not None:
            sizes = np.array([_size(k.clip(c, estimator, error_bound)) for k in cands])
            keep = sizes <= sizes.min() * (1.0 + REPRESENTATION_MARGIN)
            if np.isfinite(sizes[0]) and np.all(sizes == sizes[0]):
                keep[1:] = False
            order = [i for i in order if keep[i]]
        elif None not in payload:  # device-coded: the smallest payload first
            order.sort(key=lambda i: payload[i])
        best: EncodedClip | EncodeError | None = None
        best_i = 0
        for i in order:
            p = payload[i]
            if isinstance(best, EncodedClip) and p is not None and p >= best.size:
                continue  # its payload alone is no smaller than a whole coded clip: it cannot win
            r = cands[i].clip(c, coder, error_bound)
            # on equal sizes the first candidate wins, whatever the order
            if (best is None or isinstance(best, EncodeError)
                    or isinstance(r, EncodedClip) and (r.size, i) < (best.size, best_i)):
                best, best_i = r, i
        assert best is not None
        return best

    workers = min(DEVICE_CODED_WORKERS if cands and cands[0].on_device else 32, os.cpu_count() or 1, count)
    if workers <= 1:
        return [one(c) for c in range(count)]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(one, range(count)))


def _size(r: EncodedClip | EncodeError) -> float:
    return float(r.size) if isinstance(r, EncodedClip) else np.inf


def _device_payloads(predicted: Predicted, coder: StreamCoder) -> list[bytes]:
    """Every segment's payload, coded on the device straight from the residual array."""
    from mocap_archive.kernels.predict import StreamLayout

    plan = predicted.quantized.plan
    b = plan.batch
    streams = np.diff(b.stream_start).astype(np.int64)
    layout = StreamLayout(*predicted.segments.streams(b.value_start, streams, 1), device=plan.device)
    return coder.encode_strided(predicted.residuals, layout, predicted.stream_start)


def _first_rows(predicted: Predicted) -> list[np.ndarray]:
    """The first row of every segment (its integers, ``(S,)``): the only residuals a
    device-coded clip downloads."""
    from mocap_archive.kernels.batch import gather

    b = predicted.quantized.plan.batch
    streams = np.diff(b.stream_start).astype(np.int64)
    start, _, _ = predicted.segments.streams(b.value_start, streams, 0)
    rows = gather(predicted.residuals, start)
    offsets = predicted.stream_start
    return [rows[offsets[g] : offsets[g + 1]] for g in range(len(offsets) - 1)]
