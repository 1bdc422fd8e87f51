"""The decoder: coded bytes + skeleton -> local rotations, translations, world positions, BVH.

It imports nothing from the encoder: everything it needs is in the container and the skeleton.
Decoding runs in stages over flat batches of clips:

1. :func:`~mocap_archive.codec.clips.parse_clip` (host, per clip): container checks, header
   fields, the still-coded payload;
2. entropy decoding of the residual streams into the batch's stream buffer (host, or on the
   device for the zstd coder's symbol stage, ``kernels.symbols``);
3. integration of the streams and 4. geometry + forward kinematics (``kernels.reconstruct``),
   one launch each for the whole batch, on the CPU or a GPU (``codec.decode_batch``).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

from mocap_archive.codec.clips import CodedClip, DecodedClip, decode_numpy, parse_clip
from mocap_archive.codec.decode_batch import DecodedBatch, Workspace, decode_coded, decode_items
from mocap_archive.codec.layout import Layout
from mocap_archive.errors import CorruptClipError
from mocap_archive.skeleton import Skeleton

__all__ = ["DecodedClip", "DecodedBatch", "Decoder", "decode"]


class Decoder:
    """Reusable decoder: caches layouts (and, per thread, its CPU buffers) across calls.

    ``use_kernels`` (the default) runs integration and geometry as Warp launches
    (``kernels.reconstruct``); False runs the numpy reference walk, which gives the same
    transforms to round-off.
    """

    def __init__(self, *, use_kernels: bool = True) -> None:
        self.use_kernels = use_kernels
        self._layouts: dict[tuple[str, bytes], Layout] = {}
        self._local = threading.local()  # per-thread reusable CPU buffers (codec.decode_batch)

    def parse(self, data: bytes, skeleton: Skeleton, *, checked: bool = False) -> CodedClip:
        """:func:`parse_clip` with this decoder's layout cache."""
        return parse_clip(data, skeleton, self._layouts, checked=checked)

    def decode(
        self, data: bytes, skeleton: Skeleton, frames: slice | None = None, *, checked: bool = False
    ) -> DecodedClip:
        """One clip to local transforms (host numpy arrays); raises :class:`CorruptClipError`.
        ``checked``: the bytes were verified against an archive index's digest already."""
        coded = self.parse(data, skeleton, checked=checked)
        if not self.use_kernels:
            return decode_numpy(coded, frames)
        batch = decode_coded([coded], [frames], "cpu", world=False, workspace=self._workspace("cpu"))
        if batch.failed:
            raise CorruptClipError(batch.failed[0])
        return batch.clip(0)

    def decode_many(
        self,
        items: Sequence[tuple[bytes, Skeleton]],
        frames: slice | Sequence[slice | None] | None = None,
        *,
        device: str = "cpu",
        world: bool = True,
        errors: str = "raise",
        checked: bool = False,
        names: Sequence[str] | None = None,
    ) -> DecodedBatch:
        """Decode many clips into one :class:`~mocap_archive.codec.decode_batch.DecodedBatch`
        of flat arrays on ``device`` ("cpu" or "cuda"): integration, geometry and (with
        ``world``) forward kinematics run as one launch each for the whole batch.

        ``frames``: one slice for every clip, or one per clip. ``errors="raise"`` raises
        :class:`CorruptClipError` naming the first damaged clip (by its position in ``items``);
        ``"skip"`` decodes the others and lists the damaged ones in ``batch.failed``
        (position -> reason), each with zero frames. ``checked``: as in :meth:`decode`. ``names``:
        what messages call the clips (default "clip <position>").
        """
        return decode_items(self, items, frames, device, world=world, errors=errors, checked=checked, names=names)

    def _workspace(self, device: str) -> Workspace | None:
        """This thread's reusable buffers for ``device`` (CPU only; None elsewhere)."""
        spaces = self._local.__dict__.setdefault("spaces", {})
        if device not in spaces:
            spaces[device] = Workspace.for_device(device)
        return spaces[device]


def decode(data: bytes, skeleton: Skeleton, frames: slice | None = None) -> DecodedClip:
    """One-shot shorthand for ``Decoder().decode(data, skeleton, frames)``."""
    return Decoder().decode(data, skeleton, frames)
