"""Stage 1, analysis: clips -> true transforms and per-joint facts, on the batch's device.

The host packs the clips' channel values with per-skeleton tables (built once per distinct
skeleton) into one :class:`~mocap_archive.kernels.analyse.ChannelBatch`, uploads it once, and
runs the analysis kernels of :mod:`mocap_archive.kernels.analyse` plus FK over the whole batch;
only per-joint facts (constancy, link lengths, direction moments) come back to the host.
``device=None`` runs the kernels' numpy twins on the same batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
import warp as wp

from mocap_archive.clip import Clip
from mocap_archive.codec.layout import axis_children
from mocap_archive.kernels import analyse as ka
from mocap_archive.kernels.batch import DeviceClipBatch
from mocap_archive.kernels.fk import fk, fk_numpy
from mocap_archive.skeleton import Skeleton

__all__ = ["Analysis", "SkeletonTables", "skeleton_tables", "analyse"]


@dataclass(frozen=True, eq=False)
class SkeletonTables:
    """What the kernels need of one skeleton (see :mod:`mocap_archive.kernels.analyse`).

    Attributes:
        channels: the :attr:`ChannelBatch.TABLES` arrays of this skeleton.
        axis_child: int32 ``(J,)``: each joint's axis child, -1 where it has none.
        has_rot, has_pos: bool ``(J,)``: the joint has rotation / position channels.
    """

    channels: dict[str, np.ndarray]
    axis_child: np.ndarray
    has_rot: np.ndarray
    has_pos: np.ndarray


def _build_tables(sk: Skeleton) -> SkeletonTables:
    j = sk.num_joints
    rot_chan = np.full((j, 3), -1, np.int32)
    rot_axis = np.zeros((j, 3), np.int32)
    pos_chan = np.full((j, 3), -1, np.int32)
    for joint, names in enumerate(sk.channels):
        start = int(sk.channel_start[joint])
        rot = [(start + k, "XYZ".index(c[0])) for k, c in enumerate(names) if c.endswith("rotation")]
        for k, (col, axis) in enumerate(rot):
            rot_chan[joint, k], rot_axis[joint, k] = col, axis
        for k, c in enumerate(names):
            if c.endswith("position"):
                pos_chan[joint, "XYZ".index(c[0])] = start + k
    axis_child = axis_children(sk)
    rest = np.zeros((j, 3))
    has = axis_child >= 0
    off = sk.offsets[axis_child[has]]
    rest[has] = off / np.linalg.norm(off, axis=1, keepdims=True)
    channels = {"parents": sk.parents, "offsets": sk.offsets, "rot_chan": rot_chan, "rot_axis": rot_axis,
                "pos_chan": pos_chan, "rest_axis": rest}
    return SkeletonTables(channels, axis_child, (rot_chan >= 0).any(axis=1), (pos_chan >= 0).any(axis=1))


_tables_by_fingerprint = lru_cache(maxsize=256)(lambda fingerprint, sk: _build_tables(sk))


def skeleton_tables(sk: Skeleton) -> SkeletonTables:
    """The :class:`SkeletonTables` of ``sk``, built once per distinct skeleton."""
    return _tables_by_fingerprint(sk.fingerprint, sk)


@dataclass(eq=False)
class Analysis:
    """Stage 1's result for a batch of clips.

    Attributes:
        clips: the clips, in batch order.
        batch: the host channel batch (offsets, tables, channel values).
        device: the Warp device the arrays below live on; None for numpy arrays.
        lrot, ltrans: local rotations (hemisphere-continuous) and translations, per sample.
        gpos, grot: the true world transforms, per sample.
        scan: per-joint constancy and link lengths (host).
        moments: float64 ``(total_joints, 3, 3)`` direction moments (host).
    """

    clips: list[Clip]
    batch: ka.ChannelBatch
    device: wp.Device | None
    lrot: Any
    ltrans: Any
    gpos: Any
    grot: Any
    scan: ka.JointScan
    moments: np.ndarray

    @property
    def num_clips(self) -> int:
        return len(self.clips)


def analyse(clips: Sequence[Clip], device: wp.DeviceLike | None = None) -> Analysis:
    """Stage 1 over ``clips`` (each with at least one frame) on Warp ``device`` (None: numpy)."""
    tables = [skeleton_tables(c.skeleton) for c in clips]
    on_gpu = device is not None and wp.get_device(device).is_cuda
    batch = ka.ChannelBatch.from_parts([c.motion for c in clips], [t.channels for t in tables], pinned=on_gpu)
    if device is None:
        lrot, ltrans = ka.local_transforms(batch)
        scan = ka.scan_joints(batch, lrot, ltrans)
        gpos, grot = np.empty_like(ltrans), np.empty_like(lrot)
        for c, clip in enumerate(clips):
            s0, s1 = batch.sample_start[c], batch.sample_start[c + 1]
            shape = (clip.num_frames, clip.skeleton.num_joints)
            gp, gr = fk_numpy(clip.skeleton.parents, lrot[s0:s1].reshape(shape + (4,)), ltrans[s0:s1].reshape(shape + (3,)))
            gpos[s0:s1], grot[s0:s1] = gp.reshape(-1, 3), gr.reshape(-1, 4)
        moments = ka.direction_moments(batch, grot)
        return Analysis(list(clips), batch, None, lrot, ltrans, gpos, grot, scan, moments)
    dev = wp.get_device(device)
    channels = batch.to_device(dev)
    lrot, ltrans = ka.local_transforms(channels)
    scan = ka.scan_joints(channels, lrot, ltrans)
    a = channels.arrays
    gpos, grot = fk(DeviceClipBatch(a.parents, a.joint_start, a.frame_start, a.sample_start, a.frame_clip, lrot, ltrans))
    moments = ka.direction_moments(channels, grot)
    return Analysis(list(clips), batch, dev, lrot, ltrans, gpos, grot, scan, moments)
