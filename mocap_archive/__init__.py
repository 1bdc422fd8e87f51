"""mocap-archive: error-bounded, GPU-batched compression and archiving of BVH motion libraries.

Public surface: :func:`read_bvh` / :func:`write_bvh` (BVH I/O), :class:`Skeleton` and
:class:`Clip` (the model), :mod:`mocap_archive.codec` (encode / decode clips) and
:class:`Archive` (packed libraries). See docs/ARCHITECTURE.md for the data flow.
"""

from mocap_archive.clip import Clip
from mocap_archive.errors import (
    BVHParseError,
    CorruptArchiveError,
    CorruptClipError,
    MocapArchiveError,
)
from mocap_archive.skeleton import Skeleton

__version__ = "0.1.0"

__all__ = [
    "Clip",
    "Skeleton",
    "MocapArchiveError",
    "BVHParseError",
    "CorruptClipError",
    "CorruptArchiveError",
    "__version__",
]
