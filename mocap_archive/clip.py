"""Clip: a skeleton plus its motion, and the conversions between BVH channels and local transforms.

The motion matrix keeps the file's own channel values (degrees, file length units) so that a
BVH round trip is exact; codecs work on local rotations (quaternions, xyzw) and local
translations derived from it, and :meth:`Clip.from_local` turns decoded transforms back into
channel values.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from mocap_archive.rotations import euler_to_quat, quat_to_euler, quat_unroll
from mocap_archive.skeleton import Skeleton

__all__ = ["Clip"]


@dataclass(eq=False)
class Clip:
    """A motion clip.

    Attributes:
        skeleton: the hierarchy.
        motion: float64 ``(F, C)``, channel values in file order (degrees for rotations).
        frame_time: seconds per frame.
        frame_time_text: the ``Frame Time:`` value exactly as written in the file.
        source: where the clip came from (a path), for messages.
    """

    skeleton: Skeleton
    motion: np.ndarray
    frame_time: float
    frame_time_text: str = ""
    source: str | None = None
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.motion = np.asarray(self.motion, dtype=np.float64).reshape(-1, self.skeleton.num_channels)
        if not self.frame_time_text:
            self.frame_time_text = repr(float(self.frame_time))

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time if self.frame_time > 0 else float("nan")

    @property
    def duration(self) -> float:
        return self.num_frames * self.frame_time

    def local_rotations(self) -> np.ndarray:
        """float64 ``(F, J, 4)`` local rotations, hemisphere-continuous over time."""
        sk = self.skeleton
        q = np.zeros((self.num_frames, sk.num_joints, 4))
        q[..., 3] = 1.0
        for j in range(sk.num_joints):
            cols = self._columns(j, "rotation")
            if cols:
                q[:, j] = euler_to_quat(self.motion[:, cols], sk.rotation_order(j))
        return quat_unroll(q, axis=0)

    def local_translations(self) -> np.ndarray:
        """float64 ``(F, J, 3)``: offsets, with position channels replacing their components."""
        sk = self.skeleton
        t = np.broadcast_to(sk.offsets, (self.num_frames, sk.num_joints, 3)).copy()
        for j in range(sk.num_joints):
            cols = self._columns(j, "position")
            if cols:
                t[:, j, list(sk.position_axes(j))] = self.motion[:, cols]
        return t

    def world(self) -> tuple[np.ndarray, np.ndarray]:
        """World positions ``(F, J, 3)`` and rotations ``(F, J, 4)`` by the numpy FK reference."""
        from mocap_archive.kernels.fk import fk_numpy

        return fk_numpy(self.skeleton.parents, self.local_rotations(), self.local_translations())

    def world_positions(self) -> np.ndarray:
        return self.world()[0]

    @classmethod
    def from_local(
        cls,
        skeleton: Skeleton,
        rotations: np.ndarray,
        translations: np.ndarray,
        frame_time: float,
        frame_time_text: str = "",
        source: str | None = None,
    ) -> "Clip":
        """Build channel values from local rotations ``(F, J, 4)`` and translations ``(F, J, 3)``.

        Euler angles are unwrapped over time so that curves stay continuous in an editor.
        Translations of joints without position channels are ignored (they are the offsets).
        """
        frames = rotations.shape[0]
        motion = np.zeros((frames, skeleton.num_channels))
        for j in range(skeleton.num_joints):
            order = skeleton.rotation_order(j)
            if order:
                euler = quat_to_euler(rotations[:, j], order)
                motion[:, cls._columns_of(skeleton, j, "rotation")] = np.rad2deg(
                    np.unwrap(np.deg2rad(euler), axis=0)
                )
            pos_cols = cls._columns_of(skeleton, j, "position")
            if pos_cols:
                motion[:, pos_cols] = translations[:, j, list(skeleton.position_axes(j))]
        return cls(skeleton, motion, frame_time, frame_time_text, source)

    def frames(self, start: int | None, stop: int | None) -> "Clip":
        """A copy holding only frames ``[start, stop)``."""
        return replace(self, motion=self.motion[start:stop].copy(), warnings=list(self.warnings))

    def _columns(self, j: int, kind: str) -> list[int]:
        return self._columns_of(self.skeleton, j, kind)

    @staticmethod
    def _columns_of(skeleton: Skeleton, j: int, kind: str) -> list[int]:
        start = int(skeleton.channel_start[j])
        return [start + k for k, c in enumerate(skeleton.channels[j]) if c.endswith(kind)]

    def __repr__(self) -> str:
        return (
            f"Clip({self.source or '<memory>'}: {self.num_frames} frames at "
            f"{self.fps:.6g} fps, {self.skeleton!r})"
        )
