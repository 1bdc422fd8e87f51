"""Shared fixtures: the real dev corpus (skipped with a reason when absent) and a Warp CPU setup."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Warp compiles kernels on first use; keep its cache inside the run, not in the user's home.
os.environ.setdefault("WARP_CACHE_PATH", str(Path(__file__).resolve().parent.parent / ".cache" / "warp"))

from mocap_archive.devdata import DEV_DATA_MISSING, dev_bvh_files, dev_bvh_root  # noqa: E402


@pytest.fixture(scope="session")
def dev_root() -> Path:
    root = dev_bvh_root()
    if root is None:
        pytest.skip(DEV_DATA_MISSING)
    return root


@pytest.fixture(scope="session")
def dev_files(dev_root: Path) -> list[Path]:
    return dev_bvh_files()


@pytest.fixture(scope="session")
def warp_cpu():
    """Warp initialised quietly, with the CPU device."""
    import warp as wp

    wp.config.quiet = True
    wp.init()
    return "cpu"


def _cuda_count() -> int:
    import warp as wp

    wp.config.quiet = True
    wp.init()
    return wp.get_cuda_device_count()


@pytest.fixture(scope="session", params=["cpu", "cuda"])
def device(request) -> str:
    """Each Warp device a kernel test runs on: the CPU always, CUDA too when Warp sees a GPU."""
    if request.param == "cuda" and _cuda_count() == 0:
        pytest.skip("no CUDA device")
    if request.param == "cpu":
        _cuda_count()  # initialises Warp quietly
    return request.param


def write_library(folder: Path, clips) -> Path:
    """Each clip as ``folder/<clip.source>.bvh`` (sub-folders as the source names them)."""
    from mocap_archive.bvh import write_bvh

    for clip in clips:
        path = folder / f"{clip.source}.bvh"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bvh(clip, path)
    return folder
