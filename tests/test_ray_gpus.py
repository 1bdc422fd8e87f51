"""Scheduling on GPUs, on a local Ray cluster that declares two GPUs it does not have (Ray's
``num_gpus`` resource; the actors encode on numpy): one encode worker per GPU, each on the GPU
Ray assigned it, a worker that dies is replaced on a GPU and its batch redone, nothing is
committed twice, and the archive's bytes do not depend on the worker count.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from mocap_archive.archive import Archive, pack
from mocap_archive.archive.distributed import DistributedPackError, pack_distributed, worker_device
from mocap_archive.bvh import write_bvh
from mocap_archive.errors import SettingsError
from mocap_archive.synthetic import synthetic_library

PLACE = ("shard", "offset", "packed_at")


@pytest.fixture(scope="module")
def gpu_cluster():
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, num_gpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> Path:
    src = tmp_path_factory.mktemp("gpu-lib")
    for clip in synthetic_library(8, seed=9, seconds=(0.4, 1.2)):
        write_bvh(clip, src / f"{Path(clip.source).name}.bvh")
    return src


@pytest.fixture(scope="module")
def local(sources: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("gpu-local") / "a"
    pack(sources, out)
    return out


def _content(root: Path) -> tuple[list[dict], dict[str, bytes]]:
    a = Archive.open(root)
    rows = [{k: v for k, v in r.items() if k not in PLACE} for r in a.index.to_pylist()]
    return rows, {cid: a.coded_bytes(cid) for cid in a.clip_ids}


def test_worker_device_is_the_gpu_ray_assigned() -> None:
    assert worker_device("cuda", ["3"], "3") == "cuda:0"  # Ray's usual: only its GPU visible
    assert worker_device("cuda", ["3"], "1,3") == "cuda:1"
    assert worker_device("cuda", ["3"], None) == "cuda:3"  # every GPU visible
    assert worker_device("cuda", ["GPU-5d3e"], "GPU-9a1b,GPU-5d3e") == "cuda:1"  # UUIDs
    assert worker_device("cuda:1", ["3"], "3") == "cuda:1"  # a device named by the caller stays
    assert worker_device("cpu", ["3"], "3") == "cpu" and worker_device(None, [], None) is None
    with pytest.raises(DistributedPackError, match="CUDA_VISIBLE_DEVICES"):
        worker_device("cuda", ["3"], "0,1")


def test_one_worker_per_gpu_each_on_its_own(gpu_cluster, sources: Path, local: Path, tmp_path: Path) -> None:
    report = pack_distributed(sources, tmp_path / "a", device=None, batch_files=2)
    workers = sorted(report.workers, key=lambda w: w.worker)
    assert [w.worker for w in workers] == [0, 1]  # one per GPU of the cluster, no more
    assert sorted(w.gpu_ids for w in workers) == [("0",), ("1",)]
    assert all(w.cuda_visible_devices == w.gpu_ids[0] for w in workers)  # the process sees its GPU only
    assert len({w.pid for w in workers}) == 2
    assert {s.file.split("-")[1] for s in Archive.open(tmp_path / "a").manifest.shards} == {"w00", "w01"}
    assert _content(tmp_path / "a") == _content(local)
    with pytest.raises(SettingsError, match="2 GPUs"):
        pack_distributed(sources, tmp_path / "b", workers=3, device=None)


def test_byte_identical_whatever_the_worker_count(gpu_cluster, sources: Path, local: Path, tmp_path: Path) -> None:
    one = pack_distributed(sources, tmp_path / "one", workers=1, device=None, batch_files=3)
    two = pack_distributed(sources, tmp_path / "two", workers=2, device=None, batch_files=1)
    assert len(one.workers) == 1 and len(two.workers) == 2
    assert (one.packed, one.duplicates, one.failed) == (two.packed, two.duplicates, two.failed)
    assert _content(tmp_path / "one") == _content(tmp_path / "two") == _content(local)


def test_a_dead_gpu_worker_is_replaced_and_its_batch_redone(gpu_cluster, sources: Path, local: Path, tmp_path: Path) -> None:
    marker = tmp_path / "died"
    fault = {"kind": "crash", "batch": 2, "marker": str(marker)}
    report = pack_distributed(sources, tmp_path / "a", device=None, batch_files=2, _fault=fault)
    dead = int(marker.read_text())
    assert dead not in {w.pid for w in report.workers}  # the worker that died was replaced ...
    assert sorted(w.gpu_ids for w in report.workers) == [("0",), ("1",)]  # ... on a GPU again
    a = Archive.open(tmp_path / "a")
    assert _content(tmp_path / "a") == _content(local) and len(report.packed) == 8  # its batch redone, once
    assert sum(s.clips for s in a.manifest.shards) == 8  # no clip's bytes stored twice
    on_disk = {f"shards/{p.name}" for p in (tmp_path / "a" / "shards").iterdir()}
    assert on_disk == {s.file for s in a.manifest.shards}  # the half-written shard was collected
    assert a.verify().ok
