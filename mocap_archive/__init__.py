"""mocap-archive: error-bounded, GPU-batched compression and archiving of BVH motion libraries.

Public surface: :func:`read_bvh` / :func:`write_bvh` (BVH I/O), :class:`Skeleton` and
:class:`Clip` (the model), :mod:`mocap_archive.codec` (encode / decode clips) and
:class:`Archive` (packed libraries). See docs/ARCHITECTURE.md for the data flow.
"""

import importlib.abc
import importlib.util
import sys
from pathlib import Path


class _CheckoutFolders(importlib.abc.MetaPathFinder):
    """Finds ``mocap_archive.kernels`` and ``mocap_archive.cli`` in a source checkout.

    The repository keeps ``kernels/`` and ``cli/`` beside this package; an install maps them
    into it (``pyproject.toml``'s package-dir). When this package is imported from a checkout
    (its root on ``sys.path``: ``python -c`` or a Ray worker started there, even with a
    non-editable install present), those names would not exist; this finder maps them to the
    checkout's folders, so the checkout imports as an install does.
    """

    def __init__(self, folders: dict[str, Path]) -> None:
        self.folders = folders

    def find_spec(self, fullname, path=None, target=None):  # noqa: ANN001 - MetaPathFinder API
        folder = self.folders.get(fullname)
        if folder is None:
            return None
        return importlib.util.spec_from_file_location(
            fullname, folder / "__init__.py", submodule_search_locations=[str(folder)]
        )


def _map_checkout_folders() -> None:
    here = Path(__file__).resolve().parent
    folders = {
        f"{__name__}.{name}": here.parent / name
        for name in ("kernels", "cli")
        if not (here / name).is_dir() and (here.parent / name / "__init__.py").is_file()
    }
    if folders:
        sys.meta_path.insert(0, _CheckoutFolders(folders))


_map_checkout_folders()

from mocap_archive.clip import Clip  # noqa: E402
from mocap_archive.errors import (  # noqa: E402
    BVHParseError,
    CorruptArchiveError,
    CorruptClipError,
    MocapArchiveError,
)
from mocap_archive.skeleton import Skeleton  # noqa: E402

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
