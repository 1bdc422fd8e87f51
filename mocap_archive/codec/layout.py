"""Layout of one coded clip: which joint is coded how, and the integer streams that follow.

Encoder and decoder derive the same stream list from the per-joint modes and the skeleton, so
only the modes travel in the header. Streams are ordered joint by joint (topological), rotation
streams before translation streams.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from mocap_archive.ids import RotMode, StreamKind, TransMode
from mocap_archive.skeleton import Skeleton

__all__ = ["RotMode", "TransMode", "StreamKind", "Stream", "Layout", "axis_children"]

#: links shorter than this (file units) carry no direction: twist/share bones of some rigs.
MIN_LINK = 1e-5


@dataclass(frozen=True)
class Stream:
    joint: int
    kind: StreamKind
    component: int  # 0..2 (rotvec / translation axis)
    group: int  # index into the step table


@dataclass
class Layout:
    """Per-joint coding modes and the derived streams and step groups."""

    skeleton: Skeleton
    rot_mode: np.ndarray  # uint8 (J,)
    trans_mode: np.ndarray  # uint8 (J,)
    streams: list[Stream] = field(init=False)
    #: (joint, kind) of every step group; DIRECTION joints own a direction and a twist group
    groups: list[tuple[int, str]] = field(init=False)

    def __post_init__(self) -> None:
        self.rot_mode = np.asarray(self.rot_mode, dtype=np.uint8)
        self.trans_mode = np.asarray(self.trans_mode, dtype=np.uint8)
        streams: list[Stream] = []
        groups: list[tuple[int, str]] = []
        coded_trans = (self.trans_mode == TransMode.CODED).tolist()
        for j, mode in enumerate(self.rot_mode.tolist()):  # plain ints: enum lookups are slow
            if mode == RotMode.LOCAL:
                g = len(groups)
                groups.append((j, "rot"))
                streams += [Stream(j, StreamKind.ROTVEC, c, g) for c in range(3)]
            elif mode == RotMode.DIRECTION:
                g = len(groups)
                groups += [(j, "dir"), (j, "twist")]
                streams += [
                    Stream(j, StreamKind.THETA, 0, g),
                    Stream(j, StreamKind.PHI, 0, g),
                    Stream(j, StreamKind.TWIST, 0, g + 1),
                ]
            if coded_trans[j]:
                g = len(groups)
                groups.append((j, "trans"))
                streams += [
                    Stream(j, StreamKind.TRANS, a, g) for a in self.skeleton.position_axes(j)
                ]
        self.streams = streams
        self.groups = groups

    @cached_property
    def axis_child(self) -> np.ndarray:
        return axis_children(self.skeleton)

    @cached_property
    def rest_axis(self) -> np.ndarray:
        """float64 (J, 3): unit rest direction of each joint's axis link (zero where none)."""
        out = np.zeros((self.skeleton.num_joints, 3))
        has = self.axis_child >= 0
        off = self.skeleton.offsets[self.axis_child[has]]
        out[has] = off / np.linalg.norm(off, axis=1, keepdims=True)
        return out

    @cached_property
    def columns(self) -> dict[tuple[int, int, int], int]:
        """(joint, kind, component) -> stream index."""
        return {(s.joint, int(s.kind), s.component): i for i, s in enumerate(self.streams)}

    @property
    def num_streams(self) -> int:
        return len(self.streams)

    @cached_property
    def has_direction(self) -> bool:
        """Whether any joint is DIRECTION-coded (its decode needs its parents' world rotations)."""
        return bool(np.any(self.rot_mode == RotMode.DIRECTION))

    def stream_groups(self) -> np.ndarray:
        """int64 (S,): step group of every stream."""
        return np.array([s.group for s in self.streams], dtype=np.int64)

    @cached_property
    def _fixed_columns(self) -> np.ndarray:
        sk = self.skeleton
        rot_fixed = (self.rot_mode == RotMode.FIXED).tolist()
        trans_fixed = (self.trans_mode == TransMode.FIXED).tolist()
        cols = [
            int(sk.channel_start[j]) + k
            for j, names in enumerate(sk.channels)
            for k, name in enumerate(names)
            if (rot_fixed[j] if name.endswith("rotation") else trans_fixed[j])
        ]
        return np.array(cols, dtype=np.int64)

    def fixed_columns(self) -> np.ndarray:
        """Motion columns whose values are stored exactly (FIXED joints), in column order."""
        return self._fixed_columns

    # Per-joint tables that depend on the layout only: computed once per layout, so that a
    # decoder reusing its layouts builds a clip's joint tables without a loop over joints.

    @cached_property
    def rot_columns(self) -> np.ndarray:
        """int32 (J,): first rotation stream of LOCAL / DIRECTION joints (ROTVEC x or THETA), -1 else."""
        out = np.full(self.skeleton.num_joints, -1, np.int32)
        for i, s in enumerate(self.streams):
            if s.kind in (StreamKind.ROTVEC, StreamKind.THETA) and s.component == 0:
                out[s.joint] = i
        return out

    @cached_property
    def trans_columns(self) -> np.ndarray:
        """int32 (J, 3): stream of each CODED translation axis, -1 where the axis is not coded."""
        out = np.full((self.skeleton.num_joints, 3), -1, np.int32)
        for i, s in enumerate(self.streams):
            if s.kind == StreamKind.TRANS:
                out[s.joint, s.component] = i
        return out

    @cached_property
    def fixed_rotation_slots(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """Per rotation order: (FIXED joints (K,), positions (K, len(order)) of their rotation
        channels in the stored fixed values), for one Euler conversion per order."""
        sk = self.skeleton
        slot = {c: i for i, c in enumerate(self._fixed_columns.tolist())}
        by_order: dict[str, tuple[list[int], list[list[int]]]] = {}
        for j in np.flatnonzero(self.rot_mode == RotMode.FIXED).tolist():
            joints, positions = by_order.setdefault(sk.rotation_order(j), ([], []))
            joints.append(j)
            positions.append([slot[int(sk.channel_start[j]) + k] for k, c in enumerate(sk.channels[j]) if c.endswith("rotation")])
        return [(order, np.array(j, np.int64), np.array(p, np.int64)) for order, (j, p) in by_order.items()]

    @cached_property
    def fixed_predictions(self) -> np.ndarray:
        """float64, one a FIXED value (:meth:`fixed_columns`): what a header predicts it is, the
        joint's OFFSET component for a position channel, 0.0 for a rotation (``format.write_fixed``)."""
        out = np.zeros(len(self._fixed_columns))
        joints, axes, positions = self.fixed_translation_slots
        out[positions] = self.skeleton.offsets[joints, axes]
        return out

    @cached_property
    def fixed_translation_slots(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(joints, axes, positions in the stored fixed values) of FIXED position channels."""
        sk = self.skeleton
        slot = {c: i for i, c in enumerate(self._fixed_columns.tolist())}
        rows = [
            (j, a, slot[c])
            for j in np.flatnonzero(self.trans_mode == TransMode.FIXED).tolist()
            for a, c in zip(sk.position_axes(j), (int(sk.channel_start[j]) + k for k, n in enumerate(sk.channels[j]) if n.endswith("position")))
        ]
        joints, axes, positions = (np.array(x, np.int64) for x in zip(*rows)) if rows else (np.zeros(0, np.int64),) * 3
        return joints, axes, positions


def axis_children(skeleton: Skeleton) -> np.ndarray:
    """int32 (J,): each joint's axis child (longest child link, >= MIN_LINK), or -1 if none.

    The two-angle form codes the direction of this link; a joint without one needs a full
    rotation stream.
    """
    out = np.full(skeleton.num_joints, -1, dtype=np.int32)
    lengths = np.linalg.norm(skeleton.offsets, axis=1)
    for j, kids in enumerate(skeleton.children):
        if kids:
            best = max(kids, key=lambda c: lengths[c])
            if lengths[best] >= MIN_LINK:
                out[j] = best
    return out
