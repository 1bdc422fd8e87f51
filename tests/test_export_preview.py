"""Bulk export (``mocap-archive export``) and previews (``mocap-archive preview``): files
round-trip within the bound, nothing is overwritten or left half-written, a damaged clip is
named while the others are written; preview images open, have the asked size and are not blank."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from mocap_archive.archive import Archive, pack
from mocap_archive.bvh import read_bvh, write_bvh
from mocap_archive.cli.main import main
from mocap_archive.synthetic import synthetic_library

from conftest import write_library

EPS = 0.01


@pytest.fixture(scope="module")
def src(tmp_path_factory) -> Path:
    return write_library(tmp_path_factory.mktemp("export") / "src", synthetic_library(4, seed=3, seconds=(0.5, 1.5)))


@pytest.fixture(scope="module")
def archive(src: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "lib.mca"
    assert pack(src, out, shard_bytes=4000).ok
    return out


def _originals(src: Path) -> dict[str, Path]:
    return {p.relative_to(src).with_suffix("").as_posix(): p for p in src.rglob("*.bvh")}


@pytest.mark.parametrize("fmt", ["bvh", "npz"])
def test_export_round_trips_within_the_bound(archive, src, tmp_path, fmt, capsys):
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["export", str(archive), str(out), "--format", fmt, "--device", "cpu", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    originals = _originals(src)
    assert sorted(report["written"]) == sorted(originals) and not report["failed"]
    for cid, path in originals.items():
        target = out / f"{cid}.{fmt}"
        truth = read_bvh(path).world_positions()
        if fmt == "bvh":
            got = read_bvh(target).world_positions()
        else:
            data = np.load(target)
            got = data["world_positions"]
            assert list(data["joint_names"]) == list(read_bvh(path).skeleton.names)
        assert got.shape == truth.shape
        assert np.linalg.norm(got - truth, axis=-1).max() <= EPS
    assert not [p for p in out.rglob("*") if p.name.startswith(".")]  # no temporary files left


def test_export_refuses_to_overwrite_and_selects(archive, src, tmp_path):
    out = tmp_path / "out"
    first = sorted(_originals(src))[0]
    assert main(["export", str(archive), str(out), "--where", f"clip_id == '{first}'"]) == 0
    assert [p.relative_to(out).with_suffix("").as_posix() for p in out.rglob("*.bvh")] == [first]
    target = out / f"{first}.bvh"
    target.write_text("mine")
    assert main(["export", str(archive), str(out)]) == 2  # refused before anything is written
    assert target.read_text() == "mine" and len(list(out.rglob("*.bvh"))) == 1
    assert main(["export", str(archive), str(out), "--overwrite"]) == 0
    assert target.read_text() != "mine" and len(list(out.rglob("*.bvh"))) == len(_originals(src))


def test_export_names_a_damaged_clip_and_goes_on(archive, src, tmp_path, capsys):
    copy = tmp_path / "copy.mca"
    shutil.copytree(archive, copy)
    lib = Archive.open(copy)
    victim = lib.clip_ids[1]
    row = lib.row(victim)
    shard = copy / row["shard"]
    data = bytearray(shard.read_bytes())
    data[row["offset"] + row["length"] // 2] ^= 0x40
    shard.write_bytes(bytes(data))
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["export", str(copy), str(out), "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert list(report["failed"]) == [victim] and "checksum" in report["failed"][victim]
    assert sorted(report["written"]) == sorted(set(_originals(src)) - {victim})
    assert not (out / f"{victim}.bvh").exists()


def _image(path: Path):
    from PIL import Image

    return Image.open(path)


@pytest.mark.parametrize("name, extra, size", [
    ("clip.png", [], (1600, 300)),
    ("clip.png", ["--compare", "ORIGINAL", "--frames", "4", "--size", "800x500"], (800, 500)),
    ("clip.gif", ["--frames", "12"], (360, 400)),
    ("clip.gif", ["--compare", "ORIGINAL", "--frames", "6", "--size", "640x320"], (640, 320)),
])
def test_preview_images(archive, src, tmp_path, name, extra, size):
    pytest.importorskip("matplotlib")
    cid, original = sorted(_originals(src).items())[0]
    out = tmp_path / name
    argv = ["preview", str(archive), cid, "-o", str(out)] + [str(original) if a == "ORIGINAL" else a for a in extra]
    assert main(argv) == 0
    image = _image(out)
    assert image.size == size
    frames = getattr(image, "n_frames", 1)
    assert frames == (int(extra[extra.index("--frames") + 1]) if name.endswith(".gif") else 1)
    for k in range(frames):
        image.seek(k)
        pixels = np.asarray(image.convert("RGB"), dtype=np.int16)
        assert (np.abs(pixels - pixels[0, 0]).sum(axis=-1) > 60).mean() > 0.005  # bones drawn, not blank
    assert main(argv) == 2  # exists


def test_preview_refuses_a_mismatched_original(archive, src, tmp_path):
    pytest.importorskip("matplotlib")
    from dataclasses import replace

    cid, original = sorted(_originals(src).items())[0]
    clip = read_bvh(original)
    write_bvh(replace(clip, motion=clip.motion[:3]), tmp_path / "short.bvh")
    assert main(["preview", str(archive), cid, "-o", str(tmp_path / "x.png"), "--compare", str(tmp_path / "short.bvh")]) == 2
    assert not (tmp_path / "x.png").exists()


def test_export_library_names_unknown_ids(archive, tmp_path):
    from mocap_archive.archive.export import export_clips

    lib = Archive.open(archive)
    report = export_clips(lib, tmp_path / "out", [lib.clip_ids[0], "no/such", "../up"], fmt="npz")
    assert list(report.written) == [lib.clip_ids[0]]
    assert sorted(report.failed) == ["../up", "no/such"]
