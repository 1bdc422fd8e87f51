"""Stage 2, planning: how each clip of an analysed batch is coded in one representation.

Per clip the host picks every joint's mode from the analysis (constant channels are FIXED;
the two-angle form codes joints with an axis link as DIRECTION, the others LOCAL), reuses the
:class:`~mocap_archive.codec.layout.Layout` of that skeleton and modes (built once), picks the
two-angle poles from the direction moments (one batched 3 x 3 eigenproblem), and allocates the
gain-1 steps of all clips at once (:func:`~mocap_archive.codec.steps.allocate_steps`). Then the
stream values of the whole batch are computed on the device (``kernels.analyse.stream_values``)
straight into the batch the gain search quantizes.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp

from mocap_archive.codec.layout import Layout, RotMode, TransMode
from mocap_archive.codec.reconstruct import batch_joint_tables
from mocap_archive.codec.settings import CodecSettings
from mocap_archive.codec.stages.analyse import Analysis, skeleton_tables
from mocap_archive.codec.steps import BoundTerms, allocate_steps, bound_terms
from mocap_archive.kernels.analyse import stream_values
from mocap_archive.codec.format import decode_poles, encode_poles
from mocap_archive.kernels.geometry import pole_from_moments
from mocap_archive.kernels.quantize import DeviceQuantizeBatch, QuantizeBatch
from mocap_archive.skeleton import Skeleton

__all__ = ["Plan", "CodedLayout", "coded_layout", "plan"]


@dataclass(frozen=True, eq=False)
class CodedLayout:
    """A layout with what the encoder derives from it once: stream kinds and groups, bound terms."""

    layout: Layout
    kinds: np.ndarray  # int32 (S,): StreamKind of every stream
    groups: np.ndarray  # int64 (S,): step group of every stream
    terms: BoundTerms


_LAYOUTS: OrderedDict[tuple[str, bytes], CodedLayout] = OrderedDict()
_MAX_LAYOUTS = 1024


def coded_layout(skeleton: Skeleton, rot_mode: np.ndarray, trans_mode: np.ndarray) -> CodedLayout:
    """The :class:`CodedLayout` of these modes, reused across clips of one skeleton coded alike."""
    key = (skeleton.fingerprint, np.concatenate([rot_mode, trans_mode]).astype(np.uint8).tobytes())
    hit = _LAYOUTS.get(key)
    if hit is None:
        layout = Layout(skeleton, rot_mode, trans_mode)
        kinds = np.array([int(s.kind) for s in layout.streams], np.int32)
        hit = _LAYOUTS[key] = CodedLayout(layout, kinds, layout.stream_groups(), bound_terms(layout))
        if len(_LAYOUTS) > _MAX_LAYOUTS:
            _LAYOUTS.popitem(last=False)
    return hit


@dataclass(eq=False)
class Plan:
    """Stage 2's result: one representation of every clip of an analysis, ready to quantize.

    Attributes:
        analysis: the analysed batch.
        representation: "local" or "two-angle".
        layouts: per clip.
        fixed: per clip, the exact channel values of FIXED joints (header).
        poles: per clip, ``(J, 3)`` unit poles (rows of non-DIRECTION joints unused), those a
            decoder makes of ``pole_codes``, the header's uint8 ``(J, 2)`` octahedral codes.
        batch: the quantize batch (tables on the host; ``cont`` and the true transforms numpy
            or on the device).
        device_batch: ``batch`` on the analysis' device (None for numpy).
        stream_group: int64 ``(total_streams,)``: global step group of every stream.
        group_start: int64 ``(C + 1,)``: clip c's groups are ``[group_start[c], group_start[c+1])``.
        base_steps: float64 ``(total_groups,)``: the steps at gain 1.
    """

    analysis: Analysis
    representation: str
    layouts: list[CodedLayout]
    fixed: list[np.ndarray]
    poles: list[np.ndarray]
    pole_codes: list[np.ndarray]
    batch: QuantizeBatch
    device_batch: DeviceQuantizeBatch | None
    stream_group: np.ndarray
    group_start: np.ndarray
    base_steps: np.ndarray

    @property
    def device(self) -> wp.Device | None:
        return self.analysis.device

    @property
    def num_clips(self) -> int:
        return self.analysis.num_clips

    def group_clip(self) -> np.ndarray:
        """int64 ``(total_groups,)``: the clip of every step group."""
        return np.repeat(np.arange(self.num_clips), np.diff(self.group_start))


def _modes(a: Analysis, two_angle: bool) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation modes of every joint of the batch, ``(total_joints,)`` uint8."""
    tables = [skeleton_tables(c.skeleton) for c in a.clips]
    has_rot = np.concatenate([t.has_rot for t in tables])
    has_pos = np.concatenate([t.has_pos for t in tables])
    rot = np.where(has_rot, RotMode.LOCAL, RotMode.NONE).astype(np.uint8)
    if two_angle:
        axis = np.concatenate([t.axis_child for t in tables]) >= 0
        rot[has_rot & axis] = RotMode.DIRECTION
    rot[has_rot & a.scan.rot_constant] = RotMode.FIXED
    trans = np.where(has_pos, np.where(a.scan.pos_constant, TransMode.FIXED, TransMode.CODED), TransMode.NONE)
    return rot, trans.astype(np.uint8)


def plan(a: Analysis, settings: CodecSettings, representation: str) -> Plan:
    """Stage 2 of analysis ``a`` in ``representation`` ("local" or "two-angle")."""
    rot, trans = _modes(a, representation == "two-angle")
    joint_base = a.batch.joint_start
    layouts = [
        coded_layout(clip.skeleton, rot[joint_base[c] : joint_base[c + 1]], trans[joint_base[c] : joint_base[c + 1]])
        for c, clip in enumerate(a.clips)
    ]
    all_codes = np.zeros((a.batch.num_joints, 2), np.uint8)
    all_poles = np.zeros((a.batch.num_joints, 3))
    rows = np.flatnonzero(rot == RotMode.DIRECTION)
    if len(rows):  # the header's octahedral codes, and the poles a decoder makes of them
        all_codes[rows] = encode_poles(pole_from_moments(a.moments[rows]))
        all_poles[rows] = decode_poles(all_codes[rows])
    poles = [all_poles[joint_base[c] : joint_base[c + 1]] for c in range(a.num_clips)]
    pole_codes = [all_codes[joint_base[c] : joint_base[c + 1]] for c in range(a.num_clips)]
    fixed = [clip.motion[0, cl.layout.fixed_columns()] for clip, cl in zip(a.clips, layouts)]
    tables = batch_joint_tables([cl.layout for cl in layouts], fixed, poles)
    frames = [c.num_frames for c in a.clips]
    streams = [cl.layout.num_streams for cl in layouts]
    num_values = int(np.dot(frames, streams))
    cont: Any = np.zeros(num_values) if a.device is None else wp.empty(num_values, dtype=wp.float64, device=a.device)
    joints = np.diff(joint_base)
    batch = QuantizeBatch.from_tables(tables, joints, frames, streams, cont, a.gpos, a.grot)
    device_batch = None if a.device is None else batch.to_device(a.device)
    kinds = np.concatenate([cl.kinds for cl in layouts] or [np.zeros(0, np.int32)])
    stream_values(batch, a.lrot, a.ltrans, kinds, device_batch)
    group_start = np.concatenate([[0], np.cumsum([cl.terms.num_groups for cl in layouts])]).astype(np.int64)
    stream_group = np.concatenate([cl.groups + group_start[c] for c, cl in enumerate(layouts)] or [np.zeros(0, np.int64)])
    links = [a.scan.link_length[joint_base[c] : joint_base[c + 1]] for c in range(a.num_clips)]
    shell = settings.shell_distance if settings.metric == "shell" else None
    off = [a.scan.off_axis_length[joint_base[c] : joint_base[c + 1]] for c in range(a.num_clips)]
    base = allocate_steps([cl.terms for cl in layouts], links, settings.error_bound, shell, off)
    return Plan(a, representation, layouts, fixed, poles, pole_codes, batch, device_batch, stream_group, group_start, base)
