"""ClipBatch: many clips with different skeletons and lengths packed into flat arrays.

Layout (C clips, clip c with ``F_c`` frames and ``J_c`` joints), as newton's
``articulation_start`` / ``joint_q_start`` do for articulations:

- ``joint_start`` int32 ``(C + 1,)``: clip c's joints are rows ``[joint_start[c], joint_start[c+1])``
  of ``parents`` (int32, LOCAL indices within the clip, -1 for roots, topological);
- ``frame_start`` int32 ``(C + 1,)``: clip c's frames are global frames ``[frame_start[c], frame_start[c+1])``;
  ``frame_clip`` int32 ``(total_frames,)`` maps a global frame back to its clip, so a kernel can run
  one thread per global frame;
- ``sample_start`` int32 ``(C + 1,)``: clip c's per-(frame, joint) values are rows
  ``[sample_start[c], sample_start[c+1])`` of the flat sample arrays, frame-major
  (row ``sample_start[c] + f * J_c + j``), with ``sample_start[c+1] - sample_start[c] = F_c * J_c``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import warp as wp

if TYPE_CHECKING:
    from mocap_archive.clip import Clip

__all__ = ["ClipBatch", "DeviceClipBatch", "warp_types", "starts", "gather", "scatter", "scatter_numpy"]

_INT32_MAX = np.iinfo(np.int32).max


_WARP_TYPES = {np.dtype(np.float32): (wp.quatf, wp.vec3f), np.dtype(np.float64): (wp.quatd, wp.vec3d)}


def warp_types(dtype: type | np.dtype) -> tuple[type, type]:
    """Warp ``(quat, vec3)`` types for numpy ``float32`` or ``float64``."""
    try:
        return _WARP_TYPES[np.dtype(dtype)]
    except KeyError:
        raise TypeError(f"dtype must be float32 or float64, got {np.dtype(dtype)}") from None


def starts(counts: Sequence[int], what: str) -> np.ndarray:
    """int32 ``(n + 1,)`` start offsets of consecutive blocks of ``counts`` items; refuses a
    batch whose last offset would not fit the kernels' int32 indexing."""
    out = np.concatenate([[0], np.cumsum(np.asarray(counts, dtype=np.int64))])
    if out[-1] > _INT32_MAX:
        raise ValueError(f"batch too large: {out[-1]} {what} exceed int32 indexing; split it")
    return out.astype(np.int32)


@dataclass(frozen=True, eq=False)
class ClipBatch:
    """Host-side (numpy) packed batch; see the module docstring for the layout.

    Attributes:
        parents: int32 ``(total_joints,)`` local parent indices, -1 for roots.
        joint_start, frame_start, sample_start: int32 ``(C + 1,)`` start offsets.
        frame_clip: int32 ``(total_frames,)`` clip index of every global frame.
        lrot: float64 ``(total_samples, 4)`` local rotations, xyzw.
        lpos: float64 ``(total_samples, 3)`` local translations.
    """

    parents: np.ndarray
    joint_start: np.ndarray
    frame_start: np.ndarray
    sample_start: np.ndarray
    frame_clip: np.ndarray
    lrot: np.ndarray
    lpos: np.ndarray

    @classmethod
    def from_arrays(
        cls,
        parents_list: Sequence[np.ndarray],
        lrot_list: Sequence[np.ndarray],
        lpos_list: Sequence[np.ndarray],
    ) -> "ClipBatch":
        """Pack per-clip ``parents (J,)``, ``lrot (F, J, 4)`` and ``lpos (F, J, 3)`` arrays."""
        if not len(parents_list) == len(lrot_list) == len(lpos_list):
            raise ValueError(
                f"list lengths disagree: {len(parents_list)} parents, {len(lrot_list)} lrot, "
                f"{len(lpos_list)} lpos"
            )
        parents_list = [np.asarray(p, dtype=np.int32).reshape(-1) for p in parents_list]
        for c, (parents, lrot, lpos) in enumerate(zip(parents_list, lrot_list, lpos_list)):
            j = len(parents)
            if np.any(parents >= np.arange(j)) or np.any(parents < -1):
                raise ValueError(f"clip {c}: parents must be topological local indices (-1 for roots)")
            if np.shape(lrot)[1:] != (j, 4) or np.shape(lpos) != (np.shape(lrot)[0], j, 3):
                raise ValueError(
                    f"clip {c}: expected lrot (F, {j}, 4) and lpos (F, {j}, 3), "
                    f"got {np.shape(lrot)} and {np.shape(lpos)}"
                )
        frames = [np.shape(r)[0] for r in lrot_list]
        joints = [len(p) for p in parents_list]
        frame_start = starts(frames, "frames")
        sample_start = starts([f * j for f, j in zip(frames, joints)], "samples")
        return cls(
            parents=np.concatenate(parents_list or [np.zeros(0, np.int32)]),
            joint_start=starts(joints, "joints"),
            frame_start=frame_start,
            sample_start=sample_start,
            frame_clip=np.repeat(np.arange(len(frames), dtype=np.int32), frames),
            lrot=np.concatenate([np.reshape(r, (-1, 4)) for r in lrot_list] or [np.zeros((0, 4))]).astype(np.float64),
            lpos=np.concatenate([np.reshape(p, (-1, 3)) for p in lpos_list] or [np.zeros((0, 3))]).astype(np.float64),
        )

    @classmethod
    def from_clips(cls, clips: Sequence["Clip"]) -> "ClipBatch":
        """Pack clips' local rotations and translations (float64, as ``Clip`` derives them)."""
        return cls.from_arrays(
            [c.skeleton.parents for c in clips],
            [c.local_rotations() for c in clips],
            [c.local_translations() for c in clips],
        )

    @property
    def num_clips(self) -> int:
        return len(self.joint_start) - 1

    @property
    def num_frames(self) -> int:
        """Total frames over all clips (the FK launch dimension)."""
        return int(self.frame_start[-1])

    @property
    def num_samples(self) -> int:
        """Total (frame, joint) rows over all clips."""
        return int(self.sample_start[-1])

    def split(self, flat: np.ndarray) -> list[np.ndarray]:
        """Per-clip ``(F_c, J_c, ...)`` views of a flat ``(total_samples, ...)`` array."""
        flat = np.asarray(flat)
        if flat.shape[0] != self.num_samples:
            raise ValueError(f"expected {self.num_samples} rows, got array of shape {flat.shape}")
        frames = np.diff(self.frame_start)
        joints = np.diff(self.joint_start)
        return [
            flat[s:e].reshape((f, j) + flat.shape[1:])
            for s, e, f, j in zip(self.sample_start[:-1], self.sample_start[1:], frames, joints)
        ]

    def to_device(self, device: wp.DeviceLike, dtype: type | np.dtype = np.float32) -> "DeviceClipBatch":
        """Copy to Warp arrays on ``device``; rotations and translations as ``dtype`` (float32/64)."""
        quat, vec3 = warp_types(dtype)
        ints = {
            name: wp.array(getattr(self, name), dtype=wp.int32, device=device)
            for name in ("parents", "joint_start", "frame_start", "sample_start", "frame_clip")
        }
        return DeviceClipBatch(
            **ints,
            lrot=wp.array(self.lrot.astype(dtype), dtype=quat, device=device),
            lpos=wp.array(self.lpos.astype(dtype), dtype=vec3, device=device),
        )


@dataclass(frozen=True, eq=False)
class DeviceClipBatch:
    """The same layout as :class:`ClipBatch`, as Warp arrays on one device.

    ``lrot`` is ``wp.quatf`` or ``wp.quatd`` and ``lpos`` the matching ``vec3`` type; both
    ``(total_samples,)``. Construction checks that all arrays agree in device, dtype and length.
    """

    parents: wp.array
    joint_start: wp.array
    frame_start: wp.array
    sample_start: wp.array
    frame_clip: wp.array
    lrot: wp.array
    lpos: wp.array

    def __post_init__(self) -> None:
        arrays = {name: getattr(self, name) for name in self.__dataclass_fields__}
        devices = {name: str(a.device) for name, a in arrays.items()}
        if len(set(devices.values())) != 1:
            raise ValueError(f"batch arrays on different devices: {devices}")
        for name in ("parents", "joint_start", "frame_start", "sample_start", "frame_clip"):
            if arrays[name].dtype != wp.int32:
                raise TypeError(f"{name} must be int32, got {arrays[name].dtype}")
        if (self.lrot.dtype, self.lpos.dtype) not in _WARP_TYPES.values():
            raise TypeError(
                "lrot/lpos must be quatf/vec3f or quatd/vec3d, "
                f"got {self.lrot.dtype.__name__}/{self.lpos.dtype.__name__}"
            )
        if not (self.joint_start.shape == self.frame_start.shape == self.sample_start.shape):
            raise ValueError(
                f"start arrays disagree: joint_start {self.joint_start.shape}, "
                f"frame_start {self.frame_start.shape}, sample_start {self.sample_start.shape}"
            )
        if self.lrot.shape != self.lpos.shape:
            raise ValueError(f"lrot {self.lrot.shape} and lpos {self.lpos.shape} lengths disagree")

    @property
    def device(self) -> wp.Device:
        return self.lrot.device

    @property
    def num_frames(self) -> int:
        return self.frame_clip.shape[0]

    @property
    def num_samples(self) -> int:
        return self.lrot.shape[0]


@wp.kernel
def gather_kernel(src: wp.array(dtype=wp.int64), index: wp.array(dtype=wp.int64), dst: wp.array(dtype=wp.int64)):
    i = wp.tid()
    dst[i] = src[index[i]]


def gather(src: wp.array, index: np.ndarray) -> np.ndarray:
    """``src[index]`` of an int64 device array, downloading only those values."""
    if not len(index):
        return np.zeros(0, np.int64)
    dev = src.device
    dst = wp.empty(len(index), dtype=wp.int64, device=dev)
    wp.launch(gather_kernel, dim=len(index), inputs=[src, wp.array(np.asarray(index, np.int64), dtype=wp.int64, device=dev)],
              outputs=[dst], device=dev)
    return dst.numpy()


@wp.kernel
def scatter_kernel(index: wp.array(dtype=wp.int64), values: wp.array(dtype=wp.int64), dst: wp.array(dtype=wp.int64)):
    i = wp.tid()
    dst[index[i]] = values[i]


def scatter(dst: wp.array, index: np.ndarray, values: np.ndarray) -> None:
    """``dst[index] = values`` on an int64 device array, uploading only those values (not the
    whole array): a batch's first values into its residual rows on a GPU. Indices must be
    distinct and inside ``dst``."""
    if not len(index):
        return
    dev = dst.device
    wp.launch(scatter_kernel, dim=len(index),
              inputs=[wp.array(np.asarray(index, np.int64), dtype=wp.int64, device=dev),
                      wp.array(np.asarray(values, np.int64), dtype=wp.int64, device=dev)],
              outputs=[dst], device=dev)


def scatter_numpy(dst: np.ndarray, index: np.ndarray, values: np.ndarray) -> None:
    """The reference of :func:`scatter`."""
    dst[np.asarray(index, np.int64)] = values
