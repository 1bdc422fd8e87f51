"""Skeleton: the hierarchy, rest offsets and channel layout of a BVH file, as flat arrays.

Joints are stored in file order, which is topological (a parent always precedes its children);
End Sites are joints too (leaves with a fixed offset and no channels), because the codec's end
effectors sit on them. A skeleton may have several roots (``parents == -1``).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

__all__ = ["Skeleton", "POSITION_CHANNELS", "ROTATION_CHANNELS", "VALID_CHANNELS"]

POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
VALID_CHANNELS = POSITION_CHANNELS + ROTATION_CHANNELS


@dataclass(frozen=True, eq=False)
class Skeleton:
    """An immutable joint hierarchy.

    Attributes:
        names: joint names, unique; End Sites are named ``"<parent>/End Site"``.
        parents: int32 ``(J,)``, -1 for roots, ``parents[j] < j``.
        offsets: float64 ``(J, 3)`` rest offsets from the parent, in the file's length unit.
        channels: per joint, the channel names in file order (empty for End Sites).
        end_site: bool ``(J,)``, True for End Site leaves.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    end_site: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        parents = np.asarray(self.parents, dtype=np.int32)
        offsets = np.asarray(self.offsets, dtype=np.float64).reshape(-1, 3)
        end_site = (
            np.zeros(len(self.names), dtype=bool)
            if self.end_site is None
            else np.asarray(self.end_site, dtype=bool)
        )
        n = len(self.names)
        if not (len(parents) == len(offsets) == len(self.channels) == len(end_site) == n):
            raise ValueError(
                f"skeleton arrays disagree: {n} names, {len(parents)} parents, "
                f"{len(offsets)} offsets, {len(self.channels)} channel lists, {len(end_site)} flags"
            )
        if n == 0:
            raise ValueError("a skeleton needs at least one joint")
        if np.any(parents >= np.arange(n)) or np.any(parents < -1):
            raise ValueError("parents must be topologically ordered (parents[j] < j, roots -1)")
        if len(set(self.names)) != n:
            raise ValueError("joint names must be unique")
        for names in self.channels:
            bad = [c for c in names if c not in VALID_CHANNELS]
            if bad or len(set(names)) != len(names):
                raise ValueError(f"invalid channel list {names}")
        for arr in (parents, offsets, end_site):
            arr.setflags(write=False)
        object.__setattr__(self, "parents", parents)
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "end_site", end_site)
        object.__setattr__(self, "channels", tuple(tuple(c) for c in self.channels))

    @property
    def num_joints(self) -> int:
        """Joints including End Sites."""
        return len(self.names)

    @cached_property
    def channel_start(self) -> np.ndarray:
        """int64 ``(J + 1,)``: joint j's channels are motion columns ``[start[j], start[j+1])``."""
        return np.concatenate([[0], np.cumsum([len(c) for c in self.channels])]).astype(np.int64)

    @property
    def num_channels(self) -> int:
        return int(self.channel_start[-1])

    @cached_property
    def roots(self) -> np.ndarray:
        return np.flatnonzero(self.parents < 0)

    @cached_property
    def children(self) -> tuple[tuple[int, ...], ...]:
        kids: list[list[int]] = [[] for _ in self.names]
        for j, p in enumerate(self.parents):
            if p >= 0:
                kids[p].append(j)
        return tuple(tuple(k) for k in kids)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def rotation_order(self, j: int) -> str:
        """Axes of joint j's rotation channels in file order, e.g. ``"ZXY"`` (may be empty)."""
        return "".join(c[0] for c in self.channels[j] if c.endswith("rotation"))

    def position_axes(self, j: int) -> tuple[int, ...]:
        """Axes (0, 1, 2) that joint j's position channels set, in file order."""
        return tuple("XYZ".index(c[0]) for c in self.channels[j] if c.endswith("position"))

    @cached_property
    def depth(self) -> np.ndarray:
        d = np.zeros(self.num_joints, dtype=np.int32)
        for j, p in enumerate(self.parents):
            if p >= 0:
                d[j] = d[p] + 1
        return d

    def is_same(self, other: "Skeleton") -> bool:
        return self.fingerprint == other.fingerprint

    @cached_property
    def fingerprint(self) -> str:
        """sha256 over names, parents, offsets (exact bits), channels and End Site flags.

        Two clips with the same fingerprint share one skeleton row in an archive.
        """
        h = hashlib.sha256()
        h.update("\x1f".join(self.names).encode())
        h.update(self.parents.astype("<i4").tobytes())
        h.update(self.offsets.astype("<f8").tobytes())
        h.update("\x1e".join(",".join(c) for c in self.channels).encode())
        h.update(self.end_site.astype(np.uint8).tobytes())
        return h.hexdigest()

    def __repr__(self) -> str:
        return (
            f"Skeleton({self.num_joints} joints, {int(self.end_site.sum())} end sites, "
            f"{self.num_channels} channels, roots={[self.names[r] for r in self.roots]})"
        )
