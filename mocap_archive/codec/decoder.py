"""The decoder: coded bytes + skeleton -> local rotations, translations, world positions, BVH.

It imports nothing from the encoder: everything it needs is in the container and the skeleton.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mocap_archive.clip import Clip
from mocap_archive.codec.entropy import coder_from_id
from mocap_archive.codec.format import (
    PREDICTOR_IDS,
    REPRESENTATION_IDS,
    ByteReader,
    decode_step,
    unpack_container,
)
from mocap_archive.codec.chains import Chain, chain_table, motion_chains
from mocap_archive.codec.layout import Layout, RotMode, StreamKind, TransMode
from mocap_archive.codec.reconstruct import joint_tables, reconstruct
from mocap_archive.errors import CorruptClipError
from mocap_archive.kernels.fk import fk_numpy
from mocap_archive.kernels.ik import ik_integrate_numpy
from mocap_archive.kernels.predict import integrate_numpy, integrate_streams
from mocap_archive.kernels.reconstruct import reconstruct_batch
from mocap_archive.skeleton import Skeleton

__all__ = ["DecodedClip", "Decoder", "decode"]


@dataclass
class DecodedClip:
    """Decoded motion: local transforms, with world positions and a BVH-ready Clip on demand."""

    skeleton: Skeleton
    rotations: np.ndarray  # local, (F, J, 4) xyzw
    translations: np.ndarray  # local, (F, J, 3)
    frame_time: float
    frame_time_text: str

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def root_translation(self) -> np.ndarray:
        """(F, R, 3) for the skeleton's R roots."""
        return self.translations[:, self.skeleton.roots]

    def world(self) -> tuple[np.ndarray, np.ndarray]:
        return fk_numpy(self.skeleton.parents, self.rotations, self.translations)

    def world_positions(self) -> np.ndarray:
        return self.world()[0]

    def to_clip(self, source: str | None = None) -> Clip:
        return Clip.from_local(
            self.skeleton, self.rotations, self.translations, self.frame_time, self.frame_time_text, source
        )


class Decoder:
    """Reusable decoder.

    ``use_kernels`` (the default) rebuilds the transforms with the compiled Warp CPU kernel
    (``kernels.reconstruct``); False runs the numpy reference walk, which gives the same
    transforms to round-off.
    """

    def __init__(self, *, use_kernels: bool = True) -> None:
        self.use_kernels = use_kernels
        self._layouts: dict[tuple[str, bytes], Layout] = {}

    def decode(self, data: bytes, skeleton: Skeleton, frames: slice | None = None) -> DecodedClip:
        return self.decode_many([(data, skeleton)], frames)[0]

    def decode_many(
        self, items: Sequence[tuple[bytes, Skeleton]], frames: slice | None = None, *, device: str = "cpu"
    ) -> list[DecodedClip]:
        """Decode many clips; with kernels, their geometry is one launch on ``device``.

        Raises :class:`CorruptClipError` for the first damaged clip (decode one by one to
        tell damaged clips apart, as ``Archive.verify`` does).
        """
        parsed = [self._integers(data, skeleton, frames) for data, skeleton in items]
        if self.use_kernels:
            transforms = reconstruct_batch(
                [p.q for p in parsed], [p.stream_steps for p in parsed],
                [joint_tables(p.layout, p.fixed, p.poles) for p in parsed], device,
            )
        else:
            transforms = [
                reconstruct(p.layout, p.q * p.stream_steps[None, :], p.fixed, p.poles) for p in parsed
            ]
        return [
            DecodedClip(p.layout.skeleton, lrot, ltrans, p.frame_time, p.frame_time_text)
            for p, (lrot, ltrans) in zip(parsed, transforms)
        ]

    def _integers(self, data: bytes, skeleton: Skeleton, frames: slice | None) -> "_Integers":
        """Container -> checked header and the integer streams (everything but the geometry)."""
        c = unpack_container(data)
        if c.representation_id not in REPRESENTATION_IDS.values():
            raise CorruptClipError(f"unknown representation id {c.representation_id}")
        coder = coder_from_id(c.coder_id)
        r = ByteReader(c.header)
        frame_time_text = r.text()
        try:
            frame_time = float(frame_time_text)
        except ValueError:
            raise CorruptClipError(f"bad frame time {frame_time_text!r}") from None
        layout = self._layout(skeleton, r.array(skeleton.num_joints, "u1"))
        fixed = r.array(len(layout.fixed_columns()), "<f8")
        steps = decode_step(r.array(len(layout.groups), "<u2"))
        pred_ids = r.array(layout.num_streams, "u1")
        if pred_ids.max(initial=0) > max(PREDICTOR_IDS.values()):
            raise CorruptClipError("unknown predictor id")
        first = r.ints(layout.num_streams)
        direction = np.flatnonzero(layout.rot_mode == RotMode.DIRECTION)
        poles = np.zeros((skeleton.num_joints, 3))
        if len(direction):
            p = r.array(len(direction) * 3, "<f4").astype(np.float64).reshape(-1, 3)
            poles[direction] = p / np.linalg.norm(p, axis=1, keepdims=True)
        ik_chains, modes = _ik_chains(layout, pred_ids)
        if len(modes):
            s_ee = float(r.array(1, "<f8")[0])
            ee_first = r.ints(3 * len(modes)).reshape(-1, 3)
        r.done()
        n = max(c.frames - 1, 0)
        streams = coder.decode(c.payload, [n] * (layout.num_streams + 3 * len(modes)))
        if c.frames == 0 or layout.num_streams == 0:
            # no streams (every joint constant, e.g. a held pose): the header's frame count is
            # the only record of the clip's length, so it must not be derived from stream lengths
            q = np.zeros((c.frames, layout.num_streams), np.int64)
        elif len(modes):
            resid = np.stack(streams, axis=1)
            q = _integrate_ik(layout, ik_chains, modes, pred_ids, first, resid, s_ee, ee_first, steps, poles)
        else:
            q = integrate_streams(first, streams, pred_ids).T
        if q.shape[0] != c.frames:
            raise CorruptClipError(f"streams hold {q.shape[0]} frames, the header says {c.frames}")
        if frames is not None:
            q = q[frames]
        return _Integers(layout, q, steps[layout.stream_groups()], fixed, poles, frame_time, frame_time_text)

    def _layout(self, skeleton: Skeleton, modes: np.ndarray) -> Layout:
        """The layout of the header's joint modes, reused across clips of one skeleton coded
        alike: building it (and its per-joint tables) costs more than a short clip's geometry."""
        key = (skeleton.fingerprint, modes.tobytes())
        layout = self._layouts.get(key)
        if layout is None:
            rot_mode, trans_mode = modes & 0x0F, modes >> 4
            if rot_mode.max(initial=0) > max(RotMode) or trans_mode.max(initial=0) > max(TransMode):
                raise CorruptClipError("unknown joint coding mode")
            try:
                layout = self._layouts[key] = Layout(skeleton, rot_mode, trans_mode)
            except (KeyError, IndexError, ValueError) as exc:
                raise CorruptClipError(f"coded clip does not fit this skeleton: {exc}") from None
        return layout


@dataclass
class _Integers:
    """One clip decoded down to its integer streams."""

    layout: Layout
    q: np.ndarray
    stream_steps: np.ndarray
    fixed: np.ndarray
    poles: np.ndarray
    frame_time: float
    frame_time_text: str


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


def _integrate_ik(layout, chains, modes, pred_ids, first, resid, s_ee, ee_first, steps, poles) -> np.ndarray:
    """Integer streams (F, S) when some chains are IK-predicted: the end-effector streams
    (linear predictor, after the regular ones in the payload) give the targets; the other
    streams integrate as usual; the chains' angles follow frame by frame."""
    streams = layout.num_streams
    if not s_ee > 0:
        raise CorruptClipError(f"bad end-effector step {s_ee!r}")
    ee_res = resid[:, streams:]
    ee = integrate_numpy(ee_first.ravel(), ee_res, np.full(ee_res.shape[1], PREDICTOR_IDS["linear"], np.uint8))
    temporal = np.where(np.isin(pred_ids, (PREDICTOR_IDS["ik"], PREDICTOR_IDS["ik-velocity"])), 0, pred_ids)
    q = integrate_numpy(first, resid[:, :streams], temporal)
    table = chain_table(layout, chains, poles, steps)
    return ik_integrate_numpy(q, resid[:, :streams], table, ee.reshape(len(q), -1, 3), s_ee, modes)


def decode(data: bytes, skeleton: Skeleton, frames: slice | None = None) -> DecodedClip:
    """One-shot shorthand for ``Decoder().decode(data, skeleton, frames)``."""
    return Decoder().decode(data, skeleton, frames)
