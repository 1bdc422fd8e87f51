"""Distributed packing on a real local Ray cluster: the same archive as a local pack, a worker
that crashes once is retried without duplicating clips, a worker that fails for good leaves the
archive as it was, the CLI's --ray, and the clear error when Ray is missing.

The tests that need Ray skip when it is not installed (``pip install 'mocap-archive[ray]'``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mocap_archive.archive import Archive, pack
from mocap_archive.archive.distributed import (
    INSTALL_HINT,
    DistributedPackError,
    RayNotInstalledError,
    plan_workers,
    pack_distributed,
)
from mocap_archive.archive.layout import MANIFEST_NAME
from mocap_archive.bvh import write_bvh
from mocap_archive.cli.main import main
from mocap_archive.errors import InconsistentArchiveError, SettingsError
from mocap_archive.synthetic import synthetic_library

BAD_BVH = "HIERARCHY\nROOT Hips\n{\n\tOFFSET 0 0 0\n\tCHANNELS 3 Xposition Yposition Zposition\n}\nMOTION\nFrames: 2\nFrame Time: 0.01\n1 2 3\n4 oops 6\n"
PLACE_DEPENDENT = ("shard", "offset", "packed_at")


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> list[Path]:
    """Ten synthetic clips, a broken file, a same-bytes duplicate and a same-id collision."""
    base = tmp_path_factory.mktemp("ray-lib")
    src = base / "src"
    src.mkdir()
    for clip in synthetic_library(10, seed=5, seconds=(0.5, 1.5)):
        write_bvh(clip, src / f"{Path(clip.source).name}.bvh")
    files = sorted(src.glob("*.bvh"))
    (src / "broken.bvh").write_text(BAD_BVH)
    (src / "zz_copy.bvh").write_bytes(files[0].read_bytes())  # same bytes as the first clip
    other = base / "other"
    other.mkdir()
    (other / files[1].name).write_bytes(files[2].read_bytes())  # same bytes as clip 2 (and clip 1's id)
    (other / files[3].name).write_text(files[3].read_text() + "\n")  # clip 3's id, other bytes: a collision
    return [src, other / files[1].name, other / files[3].name]


def _table(archive: Archive, name: str = "index") -> list[dict]:
    table = archive.index if name == "index" else pq.read_table(archive.skeletons_path)
    return [{k: v for k, v in row.items() if k not in PLACE_DEPENDENT} for row in table.to_pylist()]


def test_same_archive_as_local_pack_even_when_a_worker_crashes(ray_cluster, sources: list[Path], tmp_path: Path) -> None:
    """Ray restarts the worker that died half way through a shard and retries its batch: no clip
    twice, the half-written shard unreferenced and collected, the archive the local pack's."""
    local = pack(sources, tmp_path / "local")
    marker = tmp_path / "crashed"
    fault = {"kind": "crash", "batch": 1, "marker": str(marker)}
    seen = []
    remote = pack_distributed(
        sources, tmp_path / "ray", workers=2, batch_files=3, read_files=4, on_progress=seen.append, _fault=fault
    )
    assert marker.exists()  # the worker did die once
    assert seen[-1].files_done == seen[-1].files_total == 14 and seen[-1].bytes_done == seen[-1].bytes_total
    assert (seen[-1].clips_packed, seen[-1].failed) == (10, 3)
    assert remote.packed == local.packed and len(local.packed) == 10
    assert remote.duplicates == local.duplicates and [(d.clip_id, d.alias) for d in local.duplicates] == [("zz_copy", True)]
    assert remote.failed == local.failed
    assert [(f.clip_id, f.error, f.line) for f in local.failed] == [
        ("broken", "BVHParseError", 11), (sources[1].stem, "ClipIdCollision", None), (sources[2].stem, "ClipIdCollision", None)
    ]
    assert "its bytes are stored as" in local.failed[1].reason  # clip 2's bytes under clip 1's id
    a, b = Archive.open(tmp_path / "local"), Archive.open(tmp_path / "ray")
    assert a.clip_ids == b.clip_ids and len(set(b.clip_ids)) == 11 and b.row("zz_copy")["alias_of"]
    assert _table(a) == _table(b)
    assert _table(a, "skeletons") == _table(b, "skeletons")
    for cid in a.clip_ids:
        assert a.coded_bytes(cid) == b.coded_bytes(cid)
        np.testing.assert_array_equal(a.decode(cid).rotations, b.decode(cid).rotations)
    ma, mb = a.manifest, b.manifest
    assert ma.codec == mb.codec
    assert {k: v for k, v in ma.counts.items() if k != "shards"} == {k: v for k, v in mb.counts.items() if k != "shards"}
    assert len(mb.shards) >= 3 and all(s.file.startswith("shards/shard-w") for s in mb.shards)
    assert {s.file.split("-")[1] for s in mb.shards} == {"w00", "w01"}  # both workers wrote shards
    on_disk = {f"shards/{p.name}" for p in (tmp_path / "ray" / "shards").iterdir()}
    assert on_disk == {s.file for s in mb.shards}
    assert b.verify().ok


def test_failed_worker_leaves_the_archive_as_it_was(ray_cluster, sources: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "a"
    pack(sorted(sources[0].glob("[!bz]*.bvh"))[:2], out)
    before = (out / MANIFEST_NAME).read_text()
    fault = {"kind": "raise", "batch": 2, "marker": ""}
    with pytest.raises(DistributedPackError, match="left as it was"):
        pack_distributed(sorted(sources[0].glob("[!bz]*.bvh"))[:6], out, overwrite=True, workers=2, batch_files=2, _fault=fault)
    assert (out / MANIFEST_NAME).read_text() == before
    archive = Archive.open(out)
    assert len(archive) == 2 and archive.verify().ok
    referenced = {s.file for s in archive.manifest.shards}
    strays = [p for p in (out / "shards").iterdir() if f"shards/{p.name}" not in referenced]
    assert strays == []  # the workers' shards of the failed pack were removed before it raised


def test_refuses_an_archive_whose_manifest_and_index_disagree(sources: list[Path], tmp_path: Path) -> None:
    """Checked under the lock before any worker starts (so no cluster is needed to see it)."""
    pytest.importorskip("ray")
    out = tmp_path / "a"
    pack(sorted(sources[0].glob("[!bz]*.bvh"))[:2], out)
    m = json.loads((out / MANIFEST_NAME).read_text())
    m["counts"]["frames"] += 1
    (out / MANIFEST_NAME).write_text(json.dumps(m))
    before = {p.name: p.read_bytes() for p in (out / "shards").iterdir()}
    with pytest.raises(InconsistentArchiveError, match="disagree"):
        pack_distributed(sorted(sources[0].glob("[!bz]*.bvh"))[:3], out, overwrite=True, address="local")
    assert {p.name: p.read_bytes() for p in (out / "shards").iterdir()} == before


def test_cli_ray_option(ray_cluster, sources: list[Path], tmp_path: Path, capsys) -> None:
    files = [str(sources[0] / "broken.bvh"), *map(str, sorted(sources[0].glob("[!bz]*.bvh"))[:3])]
    code = main(["pack", *files, "-o", str(tmp_path / "a"), "--ray", "auto", "--workers", "2", "--json"])
    out = capsys.readouterr()
    assert code == 1  # the broken file
    report = json.loads(out.out)
    assert len(report["packed"]) == 3 and len(report["failed"]) == 1 and not report["ok"]
    assert "broken.bvh:11" in out.err
    assert len(Archive.open(tmp_path / "a")) == 3


def test_cli_workers_needs_ray(tmp_path: Path, sources: list[Path], capsys) -> None:
    assert main(["pack", str(sources[0]), "-o", str(tmp_path / "a"), "--workers", "2"]) == 2
    assert "--ray" in capsys.readouterr().err


def test_missing_ray_says_how_to_install(monkeypatch, sources: list[Path], tmp_path: Path, capsys) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(RayNotInstalledError, match=r"mocap-archive\[ray\]"):
        pack_distributed(sources, tmp_path / "a")
    assert not (tmp_path / "a").exists()
    assert main(["pack", str(sources[0]), "-o", str(tmp_path / "b"), "--ray", "local"]) == 1
    assert INSTALL_HINT in capsys.readouterr().err


def test_worker_plan() -> None:
    gpu = plan_workers({"CPU": 16, "GPU": 2}, None, None, "auto")
    assert (gpu.workers, gpu.gpus, gpu.device, gpu.read_cpus) == (2, 1.0, "cuda", 1.0)
    shared = plan_workers({"CPU": 16, "GPU": 1}, None, None, "auto", gpus_per_worker=0.5)
    assert (shared.workers, shared.gpus, shared.device) == (2, 0.5, "cuda")
    cpu = plan_workers({"CPU": 2}, None, None, "auto")
    assert (cpu.workers, cpu.gpus, cpu.device, cpu.read_cpus) == (2, 0.0, None, 0.0)
    one = plan_workers({"CPU": 2, "GPU": 1}, 1, False, "cpu")
    assert (one.workers, one.gpus, one.device, one.read_cpus) == (1, 0.0, "cpu", 1.0)
    for resources, workers, gpus, share in (
        ({"CPU": 8, "GPU": 1}, 2, None, 1.0), ({"CPU": 8, "GPU": 1}, 3, None, 0.5), ({"CPU": 2}, 3, None, 1.0),
        ({"CPU": 2}, None, True, 1.0), ({"CPU": 8, "GPU": 1}, None, None, 0.4), ({"CPU": 8, "GPU": 1}, None, None, 2.0),
    ):
        with pytest.raises(SettingsError):
            plan_workers(resources, workers, gpus, "auto", share)
