"""The decoder's per-clip types: a coded clip read and checked (:class:`CodedClip`, stage 1 of
decoding, :func:`parse_clip`) and a decoded one (:class:`DecodedClip`), plus the numpy
reference path of one clip.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mocap_archive.clip import Clip
from mocap_archive.codec.chains import Chain, chain_table, motion_chains
from mocap_archive.codec.entropy import StreamCoder, coder_from_id
from mocap_archive.codec.format import (
    ACCEL_PREDICTORS,
    ACCEL_VERSION,
    MAX_CLIP_VALUES,
    PREDICTOR_IDS,
    REPRESENTATION_IDS,
    ByteReader,
    decode_poles,
    decode_step,
    fixed_size,
    read_fixed,
    read_segments,
    unpack_container,
)
from mocap_archive.codec.layout import Layout, RotMode, StreamKind, TransMode
from mocap_archive.codec.reconstruct import reconstruct
from mocap_archive.errors import CorruptClipError
from mocap_archive.ids import TEMPORAL_PREDICTORS
from mocap_archive.kernels.fk import fk_numpy
from mocap_archive.kernels.ik import ik_integrate_numpy
from mocap_archive.kernels.predict import integrate_numpy
from mocap_archive.skeleton import Skeleton

__all__ = ["DecodedClip", "CodedClip", "IKHeader", "parse_clip", "decode_numpy"]


@dataclass
class DecodedClip:
    """Decoded motion: local transforms, with world positions and a BVH-ready Clip on demand.

    ``positions`` / ``world_rotations`` are set when the clip was decoded with ``world=True``
    (the kernels' forward kinematics); otherwise :meth:`world` computes them with numpy.
    """

    skeleton: Skeleton
    rotations: np.ndarray  # local, (F, J, 4) xyzw
    translations: np.ndarray  # local, (F, J, 3)
    frame_time: float
    frame_time_text: str
    positions: np.ndarray | None = None  # world, (F, J, 3)
    world_rotations: np.ndarray | None = None  # world, (F, J, 4)

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def root_translation(self) -> np.ndarray:
        """(F, R, 3) for the skeleton's R roots."""
        return self.translations[:, self.skeleton.roots]

    def world(self) -> tuple[np.ndarray, np.ndarray]:
        """World positions ``(F, J, 3)`` and rotations ``(F, J, 4)``."""
        if self.positions is None or self.world_rotations is None:
            self.positions, self.world_rotations = fk_numpy(self.skeleton.parents, self.rotations, self.translations)
        return self.positions, self.world_rotations

    def world_positions(self) -> np.ndarray:
        return self.world()[0]

    def to_clip(self, source: str | None = None) -> Clip:
        return Clip.from_local(
            self.skeleton, self.rotations, self.translations, self.frame_time, self.frame_time_text, source
        )


@dataclass(frozen=True, eq=False)
class IKHeader:
    """The header fields of a clip whose chains are IK-predicted."""

    chains: list[Chain]
    modes: np.ndarray  # one predictor id per chain
    s_ee: float
    ee_first: np.ndarray  # int64 (chains, 3)


@dataclass(eq=False, slots=True)
class CodedClip:
    """One clip's container, checked and read: the header fields and the still-coded payload.
    (Not frozen: a frozen dataclass's ``__init__`` costs microseconds a field, per clip.)"""

    layout: Layout
    frames: int
    frame_time: float
    frame_time_text: str
    fixed: np.ndarray  # float64: exact channel values of FIXED joints, layout.fixed_columns() order
    group_steps: np.ndarray  # float64 (groups,)
    stream_steps: np.ndarray  # float64 (S,)
    predictors: np.ndarray  # uint8 (S,), codec.format.PREDICTOR_IDS
    first: np.ndarray  # int64 (S,): each stream's frame-0 integer
    poles: np.ndarray  # float64 (J, 3): unit poles of DIRECTION joints (other rows 0)
    coder: StreamCoder
    payload: bytes
    ik: IKHeader | None
    #: seekable segments (``codec.segments``): their length (0: the clip is one segment), their
    #: predictor ids and first integers ``(n, S)`` (:attr:`predictors` and :attr:`first` are
    #: segment 0's), and their payloads' offsets ``(n + 1,)`` in :attr:`payload`
    segment_frames: int = 0
    segment_predictors: np.ndarray | None = None
    segment_first: np.ndarray | None = None
    segment_ends: np.ndarray | None = None

    @property
    def num_streams(self) -> int:
        return self.layout.num_streams

    def coded_streams(self) -> int:
        """Residual streams in the payload (the layout's, then 3 end-effector streams a chain)."""
        return self.num_streams + (3 * len(self.ik.modes) if self.ik else 0)

    @property
    def num_segments(self) -> int:
        return 1 if self.segment_ends is None else len(self.segment_ends) - 1

    def segment(self, j: int) -> "CodedClip":
        """Segment ``j`` as a clip of its own (one segment): its frames, first integers,
        predictor ids and payload."""
        if self.segment_ends is None:
            if j != 0:
                raise IndexError(f"segment {j} of a clip of one segment")
            return self
        assert self.segment_first is not None and self.segment_predictors is not None
        k = self.segment_frames
        frames = min(k, self.frames - j * k)
        return CodedClip(
            self.layout, frames, self.frame_time, self.frame_time_text, self.fixed, self.group_steps, self.stream_steps,
            self.segment_predictors[j], self.segment_first[j], self.poles,
            self.coder, self.payload[self.segment_ends[j] : self.segment_ends[j + 1]], None,
        )

    def integers(self) -> np.ndarray:
        """int64 ``(F, S)`` integer streams, integrated in numpy: the reference path, and the
        path of IK-predicted clips (their chains integrate frame by frame on the host)."""
        if self.segment_ends is not None:
            return np.concatenate([self.segment(j).integers() for j in range(self.num_segments)])
        n = max(self.frames - 1, 0)
        if self.frames == 0:
            return np.zeros((0, self.num_streams), np.int64)
        resid = np.zeros((n, self.coded_streams()), np.int64)
        if n:
            self.coder.decode_into(self.payload, resid.T, n)
        else:  # still checks that the payload holds exactly the empty streams
            self.coder.decode(self.payload, [0] * self.coded_streams())
        if self.ik is None:
            return integrate_numpy(self.first, resid, self.predictors)
        return _integrate_ik(self, resid)


def _allowed_predictors(newer: bool, cut: bool) -> np.ndarray:
    """bool ``(256,)``: the predictor ids a clip may name (IK-predicted clips are never cut;
    ``accel`` and ``half-accel`` from :data:`~mocap_archive.codec.format.ACCEL_VERSION` on)."""
    ids = set(TEMPORAL_PREDICTORS if cut else PREDICTOR_IDS.values())
    if not newer:
        ids -= set(ACCEL_PREDICTORS)
    table = np.zeros(256, bool)
    table[sorted(ids)] = True
    return table


_ALLOWED = {(newer, cut): _allowed_predictors(newer, cut) for newer in (False, True) for cut in (False, True)}
_IK_IDS = np.isin(np.arange(256), [PREDICTOR_IDS["ik"], PREDICTOR_IDS["ik-velocity"]])  # bool (256,) by id


def _check_predictors(ids: np.ndarray, version: int, *, cut: bool) -> None:
    if not _ALLOWED[(version >= ACCEL_VERSION, cut)][ids].all():
        raise CorruptClipError("unknown predictor id")


def parse_clip(
    data: bytes, skeleton: Skeleton, layouts: dict[tuple[str, bytes], Layout] | None = None, *, checked: bool = False
) -> CodedClip:
    """Stage 1: check a container and read its header. ``layouts`` caches the layout of each
    (skeleton, joint modes): building one (and its per-joint tables) costs more than a short
    clip's geometry. ``checked``: the bytes were verified against an archive index's digest
    (see ``format.unpack_container``). Raises :class:`CorruptClipError` for damaged or
    mismatched bytes."""
    c = unpack_container(data, checked=checked)
    if c.representation_id not in REPRESENTATION_IDS.values():
        raise CorruptClipError(f"unknown representation id {c.representation_id}")
    coder = _coders.get(c.coder_id) or _coders.setdefault(c.coder_id, coder_from_id(c.coder_id))
    r = ByteReader(c.header)
    frame_time_text = r.text()
    try:
        frame_time = float(frame_time_text)
    except ValueError:
        raise CorruptClipError(f"bad frame time {frame_time_text!r}") from None
    layout = _layout(skeleton, r.array(skeleton.num_joints, "u1"), {} if layouts is None else layouts)
    if c.frames * max(layout.num_streams, skeleton.num_joints) > MAX_CLIP_VALUES:
        raise CorruptClipError(f"{c.frames} frames of {layout.num_streams} streams: more values than a clip may hold "
                               f"({MAX_CLIP_VALUES:,})")
    if c.version >= 2:
        fixed = _fixed_values(r, layout)
    else:
        fixed = r.array(len(layout.fixed_columns()), "<f8")
    steps = decode_step(r.array(len(layout.groups), "<u2"))
    segments = read_segments(r, c.frames, layout.num_streams, len(c.payload)) if c.segmented else ()
    if segments:
        pred_ids, first = segments[1][0], segments[2][0]
        _check_predictors(segments[1], c.version, cut=True)
    else:
        pred_ids = r.array(layout.num_streams, "u1")
        _check_predictors(pred_ids, c.version, cut=False)
        first = r.ints(layout.num_streams)
    direction = _layout_fact(layout, "direction", lambda: np.flatnonzero(layout.rot_mode == RotMode.DIRECTION))
    poles = np.zeros((skeleton.num_joints, 3))
    if len(direction) and c.version >= 2:
        poles[direction] = decode_poles(r.array(len(direction) * 2, "u1").reshape(-1, 2))
    elif len(direction):
        p = r.array(len(direction) * 3, "<f4").reshape(-1, 3)
        if not np.all(np.isfinite(p)):  # checked before the cast: a signalling NaN warns there
            raise CorruptClipError("bad two-angle pole (not a finite vector)")
        p = p.astype(np.float64)
        norm = np.linalg.norm(p, axis=1, keepdims=True)
        if not np.all(norm > 0):
            raise CorruptClipError("bad two-angle pole (a zero vector)")
        poles[direction] = p / norm
    ik = None
    chains, modes = _ik_chains(layout, pred_ids) if _IK_IDS[pred_ids].any() else ([], ())
    if len(modes):
        s_ee = float(r.array(1, "<f8")[0])
        if not s_ee > 0:
            raise CorruptClipError(f"bad end-effector step {s_ee!r}")
        ik = IKHeader(chains, modes, s_ee, r.ints(3 * len(modes)).reshape(-1, 3))
    r.done()
    stream_steps = steps[_layout_fact(layout, "groups", layout.stream_groups)]
    coded = CodedClip(
        layout, c.frames, frame_time, frame_time_text, fixed, steps, stream_steps, pred_ids, first, poles, coder, c.payload, ik,
    )
    if segments:
        coded.segment_frames, coded.segment_predictors, coded.segment_first, coded.segment_ends = segments
    return coded



#: one decoding coder a coder id: they keep their (zstd) contexts per thread, so sharing is safe,
#: and a fresh one a clip would build fresh contexts a clip
_coders: dict[int, StreamCoder] = {}


def _layout(skeleton: Skeleton, modes: np.ndarray, cache: dict[tuple[str, bytes], Layout]) -> Layout:
    key = (skeleton.fingerprint, modes.tobytes())
    layout = cache.get(key)
    if layout is None:
        rot_mode, trans_mode = modes & 0x0F, modes >> 4
        if rot_mode.max(initial=0) > max(RotMode) or trans_mode.max(initial=0) > max(TransMode):
            raise CorruptClipError("unknown joint coding mode")
        try:
            layout = cache[key] = Layout(skeleton, rot_mode, trans_mode)
        except (KeyError, IndexError, ValueError) as exc:
            raise CorruptClipError(f"coded clip does not fit this skeleton: {exc}") from None
    return layout


_FIXED_ATTR = "_decoder_fixed"
_FIXED_KEPT = 64  # FIXED sections kept per layout


def _fixed_values(r: ByteReader, layout: Layout) -> np.ndarray:
    """:func:`~mocap_archive.codec.format.read_fixed`, kept on the (cached) layout by the
    section's bytes: clips of one rig mostly repeat them, and reading them anew was a third of a
    header's parse. The values are read-only: clips share them."""
    cache: dict[bytes, np.ndarray] = layout.__dict__.setdefault(_FIXED_ATTR, {})
    raw = r.peek(fixed_size(r, len(layout.fixed_predictions)))
    values = cache.get(raw)
    if values is not None:
        r.bytes(len(raw))
        return values
    values = read_fixed(r, layout.fixed_predictions)
    values.flags.writeable = False
    if len(cache) >= _FIXED_KEPT:
        cache.clear()
    cache[raw] = values
    return values


_FACTS_ATTR = "_decoder_facts"


def _layout_fact(layout: Layout, name: str, make: Callable[[], np.ndarray]) -> np.ndarray:
    """``make()``, kept on the (cached) layout under ``name``: what every clip of a layout
    shares (its streams' groups, a Python loop over streams; its DIRECTION joints) is worked
    out once, not once a header."""
    facts: dict[str, np.ndarray] = layout.__dict__.setdefault(_FACTS_ATTR, {})
    value = facts.get(name)
    if value is None:
        value = facts[name] = make()
    return value


def decode_numpy(coded: CodedClip, frames: slice | None) -> DecodedClip:
    """The numpy reference path: integrate, select frames, walk the joints."""
    q = coded.integers()
    if frames is not None:
        q = q[frames]
    lrot, ltrans = reconstruct(coded.layout, q * coded.stream_steps[None, :], coded.fixed, coded.poles)
    return DecodedClip(coded.layout.skeleton, lrot, ltrans, coded.frame_time, coded.frame_time_text)


def _ik_chains(layout: Layout, pred_ids: np.ndarray) -> tuple[list[Chain], np.ndarray]:
    """The chains whose THETA/PHI streams are IK-predicted, and their modes (one id each)."""
    ik_ids = (PREDICTOR_IDS["ik"], PREDICTOR_IDS["ik-velocity"])
    flagged = np.isin(pred_ids, ik_ids)
    if not flagged.any():
        return [], np.zeros(0, np.int64)
    used, modes = [], []
    covered = np.zeros(len(pred_ids), bool)
    for chain in motion_chains(layout):
        cols = [layout.columns[(j, int(kind), 0)] for j in chain.joints for kind in (StreamKind.THETA, StreamKind.PHI)]
        ids = np.unique(pred_ids[cols])
        if ids[0] in ik_ids:
            if len(ids) != 1:
                raise CorruptClipError("a motion chain mixes IK and other predictors")
            used.append(chain)
            modes.append(int(ids[0]))
            covered[cols] = True
    if np.any(flagged & ~covered):
        raise CorruptClipError("IK predictor on a stream outside the chains it predicts")
    return used, np.array(modes, np.int64)


def _integrate_ik(coded: CodedClip, resid: np.ndarray) -> np.ndarray:
    """Integer streams (F, S) when some chains are IK-predicted: the end-effector streams
    (linear predictor, after the regular ones in the payload) give the targets; the other
    streams integrate as usual; the chains' angles follow frame by frame."""
    layout, ik, streams = coded.layout, coded.ik, coded.num_streams
    ee_res = resid[:, streams:]
    ee = integrate_numpy(ik.ee_first.ravel(), ee_res, np.full(ee_res.shape[1], PREDICTOR_IDS["linear"], np.uint8))
    ik_ids = (PREDICTOR_IDS["ik"], PREDICTOR_IDS["ik-velocity"])
    temporal = np.where(np.isin(coded.predictors, ik_ids), 0, coded.predictors)
    q = integrate_numpy(coded.first, resid[:, :streams], temporal)
    table = chain_table(layout, ik.chains, coded.poles, coded.group_steps)
    return ik_integrate_numpy(q, resid[:, :streams], table, ee.reshape(len(q), -1, 3), ik.s_ee, ik.modes)
