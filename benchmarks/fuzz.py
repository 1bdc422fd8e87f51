"""Fuzzing the untrusted-input readers: BVH text, the coded-clip container, shard and index bytes.

A *crash* is any exception other than our documented ones (:class:`MocapArchiveError`
subclasses), a hang (an input taking longer than ``--hang-s``), or wrong data returned without
an error (a damaged shard or index byte that decodes to motion other than the original).

Targets (each takes mutated bytes):

* ``bvh``: :func:`mocap_archive.bvh.parse_bvh_text`; what loads must be finite and shaped
  (frames, channels).
* ``container``: :func:`mocap_archive.codec.decode` on damaged coded bytes: must refuse
  (CorruptClipError) or, if the bytes are unchanged, give the original motion.
* ``container-resealed``: as ``container`` but with the container's checksum recomputed, so
  the header/payload parsers see the damage (only "no foreign exception, no hang" is checked).
* ``shard``: a shard file of a packed archive replaced by the mutated bytes; every clip decodes
  to exactly the original motion or raises CorruptClipError.
* ``index``: the clip-index Parquet replaced; the archive refuses to open (CorruptArchiveError)
  unless the bytes are unchanged, and ``read_table`` without a checksum (older archives) raises
  only CorruptArchiveError.

    python benchmarks/fuzz.py --seconds 120      # writes benchmarks/results/fuzz.json + fuzz.md

The tests (tests/test_fuzz.py) drive the same targets from hypothesis with a small budget.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import hashlib
import json
import platform
import random
import shutil
import signal
import struct
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from mocap_archive.archive import Archive, pack  # noqa: E402
from mocap_archive.archive.index import CLIP_SCHEMA, read_table  # noqa: E402
from mocap_archive.bvh import parse_bvh_text, read_bvh  # noqa: E402
from mocap_archive.codec import CodecSettings, decode, encode  # noqa: E402
from mocap_archive.errors import MocapArchiveError  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"

HIERARCHY = """HIERARCHY
ROOT Hips
{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT Spine
\t{
\t\tOFFSET 0 10 0
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\tJOINT Head
\t\t{
\t\t\tOFFSET 0 5 0
\t\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\t\tEnd Site
\t\t\t{
\t\t\t\tOFFSET 0 3 0
\t\t\t}
\t\t}
\t}
\tJOINT Leg
\t{
\t\tOFFSET 2 -8 0
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t}
}
MOTION
"""
COLUMNS = 15


class WrongData(Exception):
    """A reader returned data other than the truth without raising."""


class Hang(Exception):
    pass


def bvh_text(frames: int, seed: int, fmt: str = "{:.4f}", newline: str = "\n") -> bytes:
    rng = np.random.default_rng(seed)
    m = np.cumsum(rng.normal(0, 3.0, (frames, COLUMNS)), axis=0)
    rows = newline.join(" ".join(fmt.format(v) for v in r) for r in m)
    text = f"{HIERARCHY}Frames: {frames}\nFrame Time: 0.0333333\n".replace("\n", newline) + rows + newline
    return text.encode()


def bvh_seeds() -> list[bytes]:
    return [bvh_text(3, 0), bvh_text(5, 1, "{:.6g}", "\r\n"), bvh_text(2, 2, "{:e}", "\r")]


# ------------------------------------------------------------------------------ targets


def target_bvh(data: bytes) -> None:
    try:
        clip = parse_bvh_text(data, "fuzz.bvh")
    except MocapArchiveError:
        return
    if clip.motion.shape != (clip.num_frames, clip.skeleton.num_channels) or not np.isfinite(clip.motion).all():
        raise WrongData(f"loaded motion of shape {clip.motion.shape}, {clip.skeleton.num_channels} channels")
    if not (clip.frame_time > 0 and np.isfinite(clip.frame_time)):
        raise WrongData(f"frame time {clip.frame_time}")


class Corpus:
    """The coded clips and the small archive the byte-level targets mutate."""

    def __init__(self, work: Path) -> None:
        self.work = work
        settings = CodecSettings(representation="local")
        self.clips = [read_bvh(bvh_text(f, s)) for f, s in ((6, 10), (2, 11), (9, 12))]
        two = CodecSettings(representation="two-angle")
        self.coded = [encode(c, settings).data for c in self.clips] + [encode(self.clips[0], two).data]
        self.coded_clip = self.clips + [self.clips[0]]
        self.truth = [decode(d, c.skeleton).rotations for d, c in zip(self.coded, self.coded_clip)]
        src = work / "src"
        src.mkdir(parents=True)
        for i, f in enumerate((4, 7, 3, 5, 6)):
            (src / f"c{i}.bvh").write_bytes(bvh_text(f, 20 + i))
        self.archive = work / "archive"
        pack(src, self.archive, shard_bytes=1200)
        a = Archive.open(self.archive)
        self.manifest = a.manifest
        self.archive_truth = {cid: a.decode(cid).rotations for cid in a.clip_ids}
        self.shard_files = [s.file for s in a.manifest.shards]
        self.shard_bytes = [(self.archive / f).read_bytes() for f in self.shard_files]
        self.index_bytes = (self.archive / a.manifest.index).read_bytes()
        self.scratch = work / "scratch"

    def fresh_copy(self) -> Path:
        if self.scratch.exists():
            shutil.rmtree(self.scratch)
        shutil.copytree(self.archive, self.scratch)
        return self.scratch

    # -- targets

    def container(self, which: int, data: bytes) -> None:
        try:
            out = decode(data, self.coded_clip[which].skeleton).rotations
        except MocapArchiveError:
            return
        if data != self.coded[which] or not np.array_equal(out, self.truth[which]):
            raise WrongData("damaged coded bytes decoded without an error")

    def container_resealed(self, which: int, data: bytes) -> None:
        if len(data) >= 8:
            data = data[:-8] + hashlib.blake2b(data[:-8], digest_size=8).digest()
        try:
            decode(data, self.coded_clip[which].skeleton)
        except MocapArchiveError:
            return

    def shard(self, which: int, data: bytes) -> None:
        root = self.fresh_copy()
        (root / self.shard_files[which]).write_bytes(data)
        archive = Archive.open(root)
        for cid, truth in self.archive_truth.items():
            try:
                out = archive.decode(cid).rotations
            except MocapArchiveError:
                continue
            if not np.array_equal(out, truth):
                raise WrongData(f"clip {cid} decoded to other motion")

    def index(self, data: bytes) -> None:
        root = self.fresh_copy()
        path = root / self.manifest.index
        path.write_bytes(data)
        try:
            read_table(path, CLIP_SCHEMA)  # no checksum: what pyarrow sees must never leak
        except MocapArchiveError:
            pass
        try:
            archive = Archive.open(root)
        except MocapArchiveError:
            return
        if data != self.index_bytes:
            raise WrongData("an archive with a damaged index opened")
        if sorted(archive.clip_ids) != sorted(self.archive_truth):
            raise WrongData("index lists other clips")


# ------------------------------------------------------------------------------ mutation


INTERESTING = [b"{", b"}", b"\n", b"\r", b" ", b"\t", b"-", b"e", b"e308", b"nan", b"inf", b"0", b"9" * 20,
               b"\x00", b"\xff", b"JOINT", b"End Site", b"MOTION", b"CHANNELS 3", b"Frames: 0", b"1e-320"]


def mutate(data: bytes, rng: random.Random) -> bytes:
    """One to four random edits: bit flips, byte sets, deletions, insertions, duplications,
    interesting tokens, truncation, 32-bit field overwrites (lengths, frame counts)."""
    buf = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        n = len(buf)
        op = rng.randrange(9)
        at = rng.randrange(n + 1) if n else 0
        if op == 0 and n:
            buf[min(at, n - 1)] ^= 1 << rng.randrange(8)
        elif op == 1 and n:
            buf[min(at, n - 1)] = rng.randrange(256)
        elif op == 2:
            del buf[at : at + rng.randint(1, 16)]
        elif op == 3:
            buf[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        elif op == 4 and n:
            start = rng.randrange(n)
            buf[at:at] = buf[start : start + rng.randint(1, 64)]
        elif op == 5:
            buf[at : at + rng.randint(0, 3)] = rng.choice(INTERESTING)
        elif op == 6:
            del buf[at:]
        elif op == 7 and n >= 4:
            at = min(at, n - 4)
            buf[at : at + 4] = struct.pack("<I", rng.choice([0, 1, 2, 255, 65535, 2**31 - 1, 2**32 - 1, rng.randrange(2**32)]))
        elif op == 8 and n:
            buf[min(at, n - 1)] ^= 0xFF
    return bytes(buf)


# ------------------------------------------------------------------------------ runner


@contextlib.contextmanager
def alarm(seconds: float) -> Iterator[None]:
    def fire(*_: object) -> None:
        raise Hang(f"no result within {seconds}s")

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def crash_of(fn: Callable[[bytes], None], data: bytes, hang_s: float) -> str | None:
    """None when ``fn`` behaves; else a one-line description of the crash."""
    try:
        with alarm(hang_s):
            fn(data)
    except MocapArchiveError:
        return None  # targets swallow these; one escaping is still documented behaviour
    except (Hang, WrongData) as exc:
        return f"{type(exc).__name__}: {exc}"
    except Exception as exc:  # noqa: BLE001
        frame = traceback.extract_tb(exc.__traceback__)[-1]
        return f"{type(exc).__name__}: {str(exc)[:120]} at {Path(frame.filename).name}:{frame.lineno}"
    return None


@dataclass
class TargetStats:
    inputs: int = 0
    seconds: float = 0.0
    crashes: int = 0
    kinds: dict[str, int] = field(default_factory=dict)
    examples: list[dict] = field(default_factory=list)


def targets(corpus: Corpus) -> dict[str, tuple[list[bytes], Callable[[int, bytes], None]]]:
    """name -> (seed inputs, fn(seed index, data))."""
    return {
        "bvh": (bvh_seeds(), lambda i, d: target_bvh(d)),
        "container": (corpus.coded, corpus.container),
        "container-resealed": (corpus.coded, corpus.container_resealed),
        "shard": (corpus.shard_bytes, corpus.shard),
        "index": ([corpus.index_bytes], lambda i, d: corpus.index(d)),
    }


def run(seconds: float, seed: int, hang_s: float) -> dict:
    rng = random.Random(seed)
    with tempfile.TemporaryDirectory(prefix="mocap-fuzz-") as tmp:
        corpus = Corpus(Path(tmp))
        table = targets(corpus)
        stats = {name: TargetStats() for name in table}
        share = seconds / len(table)
        for name, (seeds, fn) in table.items():
            st = stats[name]
            start = time.perf_counter()
            while time.perf_counter() - start < share:
                which = rng.randrange(len(seeds))
                data = mutate(seeds[which], rng)
                st.inputs += 1
                crash = crash_of(lambda d: fn(which, d), data, hang_s)
                if crash is not None:
                    st.crashes += 1
                    kind = crash.split(" at ")[-1] if " at " in crash else crash.split(":")[0]
                    st.kinds[kind] = st.kinds.get(kind, 0) + 1
                    if len(st.examples) < 5:
                        st.examples.append({"crash": crash, "seed_input": which,
                                            "input_b64": base64.b64encode(data[:4096]).decode()})
            st.seconds = time.perf_counter() - start
    return {name: vars(s) for name, s in stats.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=120.0, help="total time, split over the targets")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--hang-s", type=float, default=10.0, help="an input taking longer is a hang")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    t = time.perf_counter()
    stats = run(args.seconds, args.seed, args.hang_s)
    total = time.perf_counter() - t
    record = {
        "benchmark": "fuzz",
        "command": " ".join(sys.argv),
        "seconds": total,
        "seed": args.seed,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "inputs": sum(s["inputs"] for s in stats.values()),
        "crashes": sum(s["crashes"] for s in stats.values()),
        "targets": stats,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "fuzz.json").write_text(json.dumps(record, indent=2) + "\n")
    lines = [
        "# Fuzzing the readers (random mutations of valid inputs)",
        "",
        f"`{record['command']}`: {total:.0f} s, {record['inputs']:,} inputs, {record['crashes']} crashes "
        "(an exception other than MocapArchiveError, a hang, or wrong data without an error).",
        "",
        "| target | inputs | seconds | inputs/s | crashes | kinds |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for name, s in stats.items():
        kinds = "; ".join(f"{k} x{v}" for k, v in s["kinds"].items()) or "-"
        lines.append(f"| {name} | {s['inputs']:,} | {s['seconds']:.1f} | {s['inputs'] / max(s['seconds'], 1e-9):.0f} | "
                     f"{s['crashes']} | {kinds} |")
    (args.out / "fuzz.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
