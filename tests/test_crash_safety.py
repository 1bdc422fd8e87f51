"""Crash safety and concurrent readers.

``pack`` and ``append`` run in a child process (a small driver, and the CLI) that is SIGKILLed
after a random delay, many times over. Afterwards the archive opens, verify passes and every clip
committed before the kill decodes within its bound; a first pack killed midway leaves no archive
(a clear :class:`ArchiveNotFoundError`) or a complete one, never half-written clips. Readers in
this process decode while appends commit in another and always see a committed state.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mocap_archive.archive import Archive, ArchiveNotFoundError
from mocap_archive.archive.layout import MANIFEST_NAME, read_manifest
from mocap_archive.bvh import read_bvh
from mocap_archive.errors import MocapArchiveError
from mocap_archive.synthetic import tiny_rig_hierarchy

EPS = 0.01
REPO = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": str(REPO)}
HIERARCHY = tiny_rig_hierarchy(1)

# the driver says "ready" once imported, so the kill lands inside the pack, not the imports
DRIVER = r"""
import sys
from pathlib import Path
from mocap_archive.archive import append, pack
mode, archive, *sources = sys.argv[1:]
print("ready", flush=True)
if mode == "pack":
    pack(sources, archive, shard_bytes=2048, batch_samples=1)
elif mode == "overwrite":
    pack(sources, archive, shard_bytes=2048, batch_samples=1, overwrite=True)
else:
    append(archive, sources, shard_bytes=2048, batch_samples=1)
print("done", flush=True)
"""


def write_clips(folder: Path, prefix: str, count: int, seed: int, frames: int = 12) -> list[Path]:
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(count):
        m = np.round(np.cumsum(rng.normal(0, 2.0, (frames, 9)), axis=0), 4)
        rows = "".join(" ".join(repr(float(v)) for v in r) + "\n" for r in m)
        p = folder / f"{prefix}{i:02d}.bvh"
        p.write_text(f"{HIERARCHY}Frames: {frames}\nFrame Time: 0.0333333\n{rows}")
        paths.append(p)
    return paths


def run_and_kill(args: list[str], delay: float, *, cli: bool = False) -> bool:
    """Run the driver (or the CLI) and SIGKILL it ``delay`` s after it is ready; True if it
    finished before the kill."""
    cmd = [sys.executable, "-m", "cli.main", *args] if cli else [sys.executable, "-c", DRIVER, *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=REPO, env=ENV)
    try:
        if not cli:
            assert proc.stdout.readline().strip() == "ready"
        else:
            delay += 0.9  # the CLI has no ready signal: roughly its import time
        try:
            proc.wait(timeout=delay)
            return proc.returncode == 0
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
            return False
    finally:
        proc.stdout.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def check_archive(root: Path, expected: dict[str, Path], bound: set[str] | None = None) -> Archive:
    """The archive opens, verifies (every clip's checksum and decode), holds exactly
    ``expected``, and each clip (of ``bound``, default all) is within the bound."""
    archive = Archive.open(root)
    assert sorted(archive.clip_ids) == sorted(expected)
    report = archive.verify()
    assert report.ok, (report.damaged, report.problems)
    for cid, path in expected.items():
        if bound is not None and cid not in bound:
            continue
        decoded = archive.decode(cid)
        original = read_bvh(path)
        err = np.linalg.norm(decoded.world_positions() - original.world_positions(), axis=-1).max()
        assert err <= EPS * (1 + 1e-9), (cid, err)
    return archive


def leftovers(root: Path, archive: Archive) -> list[str]:
    m = archive.manifest
    named = {s.file for s in m.shards} | {m.index, m.skeletons}
    return [f"{d}/{p.name}" for d in ("shards", "index") for p in (root / d).glob("*") if f"{d}/{p.name}" not in named]


def test_killed_first_pack_leaves_nothing_or_everything(tmp_path: Path) -> None:
    files = write_clips(tmp_path / "src", "a", 10, seed=1)
    expected = {p.stem: p for p in files}
    rng = random.Random(11)
    outcomes = []
    for k in range(5):
        root = tmp_path / f"first{k}"
        finished = run_and_kill(["pack", str(root), str(tmp_path / "src")], rng.uniform(0.0, 0.5))
        try:
            archive = Archive.open(root)
        except ArchiveNotFoundError as err:
            assert not finished and "no archive" in str(err)
            assert not (root / MANIFEST_NAME).exists()
            outcomes.append("absent")
            continue
        check_archive(root, expected)  # complete, never a subset
        outcomes.append(f"complete ({len(archive)} clips)")
    print(f"\nfirst-pack kills: {outcomes}")


def test_killed_appends_keep_every_committed_clip(tmp_path: Path) -> None:
    root = tmp_path / "archive"
    base = write_clips(tmp_path / "src0", "base", 6, seed=2)
    assert run_and_kill(["pack", str(root), str(tmp_path / "src0")], 60.0)
    committed = {p.stem: p for p in base}
    check_archive(root, committed)
    rng = random.Random(12)
    outcomes = []
    for k in range(10):
        batch = write_clips(tmp_path / f"src{k + 1}", f"b{k:02d}_", 6, seed=100 + k)
        cli = k % 4 == 3  # every fourth through the CLI's `mocap-archive append`
        finished = run_and_kill(["append", str(root), str(tmp_path / f"src{k + 1}")], rng.uniform(0.0, 0.45), cli=cli)
        archive = Archive.open(root)
        gained = set(archive.clip_ids) - set(committed)
        assert gained in (set(), {p.stem for p in batch}), f"append {k}: a partial append is visible: {sorted(gained)}"
        if finished:
            assert gained
        if gained:
            committed.update({p.stem: p for p in batch})
        check_archive(root, committed, bound=gained)
        outcomes.append("committed" if gained else "rolled back")
    # a final clean append commits and collects every crash leftover
    last = write_clips(tmp_path / "src-last", "last", 2, seed=999)
    assert run_and_kill(["append", str(root), str(tmp_path / "src-last")], 60.0)
    committed.update({p.stem: p for p in last})
    archive = check_archive(root, committed)
    assert leftovers(root, archive) == []
    assert not list(root.glob(".manifest-*"))
    print(f"\nappend kills: {outcomes}")
    assert "rolled back" in outcomes, "no kill landed inside an append: tune the delays"


def test_killed_overwrite_keeps_old_or_new(tmp_path: Path) -> None:
    old = write_clips(tmp_path / "old", "old", 4, seed=3)
    new = write_clips(tmp_path / "new", "new", 8, seed=4)
    root = tmp_path / "archive"
    assert run_and_kill(["pack", str(root), str(tmp_path / "old")], 60.0)
    rng = random.Random(13)
    outcomes = []
    for _ in range(3):
        finished = run_and_kill(["overwrite", str(root), str(tmp_path / "new")], rng.uniform(0.0, 0.4))
        archive = Archive.open(root)
        if set(archive.clip_ids) == {p.stem for p in new}:
            check_archive(root, {p.stem: p for p in new})
            outcomes.append("new")
            break
        assert not finished
        check_archive(root, {p.stem: p for p in old})
        outcomes.append("old")
    print(f"\noverwrite kills: {outcomes}")


# ------------------------------------------------------------------------------ concurrency

APPENDER = r"""
import sys
from pathlib import Path
from mocap_archive.archive import append
archive, *folders = sys.argv[1:]
for folder in folders:
    append(archive, [folder], batch_samples=1, shard_bytes=4096)
    print("committed", folder, flush=True)
"""


def test_readers_see_committed_states_during_appends(tmp_path: Path) -> None:
    root = tmp_path / "archive"
    paths = {p.stem: p for p in write_clips(tmp_path / "src0", "base", 4, seed=5)}
    assert run_and_kill(["pack", str(root), str(tmp_path / "src0")], 60.0)
    folders = []
    for k in range(5):
        folders.append(tmp_path / f"src{k + 1}")
        paths.update({p.stem: p for p in write_clips(folders[-1], f"n{k}_", 4, seed=50 + k)})
    allowed = {4 * (k + 1) for k in range(6)}  # clip counts of the committed states
    originals = {cid: read_bvh(p).world_positions() for cid, p in paths.items()}
    proc = subprocess.Popen([sys.executable, "-c", APPENDER, str(root), *map(str, folders)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=ENV)
    opens = decodes = 0
    seen = []
    try:
        deadline = time.monotonic() + 240
        while proc.poll() is None and time.monotonic() < deadline:
            archive = Archive.open(root)
            opens += 1
            n = len(archive)
            assert n == archive.manifest.counts["clips"] and n in allowed, n
            assert not seen or n >= seen[-1], "a reader went back to an older state"
            seen.append(n)
            for cid in archive.clip_ids:  # every clip of the state it opened decodes
                err = np.linalg.norm(archive.decode(cid).world_positions() - originals[cid], axis=-1).max()
                assert err <= EPS * (1 + 1e-9)
                decodes += 1
        out, errs = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, errs
    assert sum(ln.startswith("committed ") for ln in out.splitlines()) == 5
    final = check_archive(root, paths)
    assert len(final) == 24 and read_manifest(root).generation == 6
    print(f"\nreaders: {opens} opens, {decodes} decodes, states seen {sorted(set(seen))}")
    assert len(set(seen)) >= 2, "the readers never overlapped an append"


def test_second_writer_is_refused_while_one_writes(tmp_path: Path) -> None:
    from mocap_archive.archive import append
    from mocap_archive.archive.layout import writer_lock

    root = tmp_path / "archive"
    write_clips(tmp_path / "src0", "base", 2, seed=6)
    assert run_and_kill(["pack", str(root), str(tmp_path / "src0")], 60.0)
    more = write_clips(tmp_path / "src1", "more", 2, seed=7)
    with writer_lock(root):  # another writer holds the lock (flock is per open file)
        with pytest.raises(MocapArchiveError, match="another process"):
            append(root, more)
    assert len(Archive.open(root)) == 2
