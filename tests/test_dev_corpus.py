"""Every real dev BVH file either loads and round-trips exactly, or is refused with a line number."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mocap_archive.bvh import hierarchy_text, parse_bvh_text, read_bvh, read_hierarchy, write_bvh
from mocap_archive.errors import BVHParseError

pytestmark = pytest.mark.realdata


def test_dev_corpus_loads_and_round_trips(dev_files: list[Path], dev_root: Path, tmp_path: Path):
    assert dev_files, "the dev corpus unpacked to no BVH files"
    loaded: list[str] = []
    refused: dict[str, str] = {}
    warned: dict[str, list[str]] = {}
    for path in dev_files:
        rel = str(path.relative_to(dev_root))
        try:
            clip = read_bvh(path)
        except BVHParseError as err:
            assert err.line is not None, f"{rel}: refused without a line: {err}"
            refused[rel] = f"line {err.line}: {err.reason}"
            continue
        loaded.append(rel)
        if clip.warnings:
            warned[rel] = clip.warnings

        again = parse_bvh_text(write_bvh(clip, None).encode(), rel)
        sk, sk2 = clip.skeleton, again.skeleton
        assert sk2.fingerprint == sk.fingerprint, rel
        assert again.motion.tobytes() == clip.motion.tobytes(), rel
        assert again.frame_time_text == clip.frame_time_text, rel
        assert again.warnings == [], rel

        assert read_hierarchy(hierarchy_text(sk)).fingerprint == sk.fingerprint, rel

    record = {"loaded": len(loaded), "refused": refused, "warnings": warned}
    (tmp_path / "dev_corpus.json").write_text(json.dumps(record, indent=1))
    print(f"\ndev corpus: {len(loaded)} loaded, {len(refused)} refused, {len(warned)} with warnings "
          f"(record: {tmp_path / 'dev_corpus.json'})")
    for rel, reason in refused.items():
        print(f"  refused {rel}: {reason}")
    for rel, messages in warned.items():
        print(f"  warning {rel}: {'; '.join(messages)}")
    assert len(loaded) >= 240
