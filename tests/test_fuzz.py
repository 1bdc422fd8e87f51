"""Fuzzing under hypothesis with a bounded budget: the BVH reader, the coded-clip container, the
archive's shard and index bytes, crafted manifests and index rows (targets shared with
``benchmarks/fuzz.py``, which runs them longer). A crash is any exception other than
MocapArchiveError, or wrong data without one.
"""

from __future__ import annotations

import importlib.util
import random
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from mocap_archive.bvh import parse_bvh_text
from mocap_archive.errors import MocapArchiveError

_spec = importlib.util.spec_from_file_location(
    "mocap_fuzz", Path(__file__).resolve().parent.parent / "benchmarks" / "fuzz.py"
)
fuzz = importlib.util.module_from_spec(_spec)
sys.modules["mocap_fuzz"] = fuzz
_spec.loader.exec_module(fuzz)

BUDGET = settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck), database=None)
SMALL = settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck), database=None)


@st.composite
def mutated(draw, seeds: list[bytes]) -> tuple[int, bytes]:
    """(seed index, the seed with 1-4 edits: replace/insert/delete spans, flips, truncation)."""
    which = draw(st.integers(0, len(seeds) - 1))
    buf = bytearray(seeds[which])
    for _ in range(draw(st.integers(1, 4))):
        at = draw(st.integers(0, len(buf)))
        op = draw(st.sampled_from(["flip", "replace", "insert", "delete", "truncate", "token"]))
        if op == "flip" and buf:
            buf[min(at, len(buf) - 1)] ^= 1 << draw(st.integers(0, 7))
        elif op == "replace":
            buf[at : at + draw(st.integers(1, 4))] = draw(st.binary(min_size=1, max_size=4))
        elif op == "insert":
            buf[at:at] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete":
            del buf[at : at + draw(st.integers(1, 16))]
        elif op == "truncate":
            del buf[at:]
        elif op == "token":
            buf[at : at + draw(st.integers(0, 3))] = draw(st.sampled_from(fuzz.INTERESTING))
    return which, bytes(buf)


def assert_no_crash(fn, which: int, data: bytes) -> None:
    crash = fuzz.crash_of(lambda d: fn(which, d), data, hang_s=20.0)
    assert crash is None, crash


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> "fuzz.Corpus":
    return fuzz.Corpus(tmp_path_factory.mktemp("fuzz"))


SEEDS = fuzz.bvh_seeds()


@BUDGET
@given(mutated(SEEDS))
def test_fuzz_bvh_reader(case) -> None:
    which, data = case
    assert_no_crash(lambda i, d: fuzz.target_bvh(d), which, data)


@st.composite
def valid_bvh(draw) -> tuple[bytes, np.ndarray, int]:
    """A random valid file: a random tree, random channel orders, random number formats."""
    joints = draw(st.integers(1, 12))
    parents = [-1] + [draw(st.integers(0, j - 1)) for j in range(1, joints)]
    rot = ["Zrotation", "Xrotation", "Yrotation"]
    channels = []
    for j in range(joints):
        order = draw(st.permutations(rot))
        pos = ["Xposition", "Yposition", "Zposition"] if j == 0 or draw(st.booleans()) else []
        channels.append((pos + list(order)) if draw(st.booleans()) else (list(order) + pos))
    children = {j: [k for k in range(joints) if parents[k] == j] for j in range(joints)}
    lines = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        pad = "\t" * depth
        lines.append(f"{pad}{'ROOT' if j == 0 else 'JOINT'} j{j}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}\tOFFSET {j % 3} {1 + j} {-(j % 2)}")
        lines.append(f"{pad}\tCHANNELS {len(channels[j])} {' '.join(channels[j])}")
        for k in children[j]:
            emit(k, depth + 1)
        if not children[j] and draw(st.booleans()):
            lines.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET 0 1 0", f"{pad}\t}}"])
        lines.append(f"{pad}}}")

    emit(0, 0)
    frames = draw(st.integers(1, 6))
    columns = sum(len(c) for c in channels)
    values = np.array(draw(st.lists(st.floats(-1e6, 1e6, allow_nan=False, width=64),
                                    min_size=frames * columns, max_size=frames * columns))).reshape(frames, columns)
    fmt = draw(st.sampled_from(["{!r}", "{:.17g}", "{:e}"]))
    sep = draw(st.sampled_from([" ", "\t", "  "]))
    nl = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    text = nl.join(lines) + f"{nl}MOTION{nl}Frames: {frames}{nl}Frame Time: 0.01{nl}"
    text += nl.join(sep.join(fmt.format(float(v)) for v in row) for row in values) + nl * draw(st.integers(0, 2))
    written = np.array([[float(fmt.format(float(v))) for v in row] for row in values])  # "{:e}" rounds
    return text.encode(), written, joints


@BUDGET
@given(valid_bvh())
def test_fuzz_valid_bvh_loads_exactly(case) -> None:
    data, values, joints = case
    clip = parse_bvh_text(data, "valid.bvh")
    assert clip.num_frames == values.shape[0]
    assert np.array_equal(clip.motion, values), "wrong motion without an error"


@BUDGET
@given(st.data())
def test_fuzz_container(corpus, data) -> None:
    which, blob = data.draw(mutated(corpus.coded))
    assert_no_crash(corpus.container, which, blob)


@BUDGET
@given(st.data())
def test_fuzz_container_resealed(corpus, data) -> None:
    which, blob = data.draw(mutated(corpus.coded))
    assert_no_crash(corpus.container_resealed, which, blob)


@SMALL
@given(st.data())
def test_fuzz_shard_bytes(corpus, data) -> None:
    which, blob = data.draw(mutated(corpus.shard_bytes))
    assert_no_crash(corpus.shard, which, blob)


@SMALL
@given(st.data())
def test_fuzz_index_bytes(corpus, data) -> None:
    _, blob = data.draw(mutated([corpus.index_bytes]))
    assert_no_crash(lambda i, d: corpus.index(d), 0, blob)


@SMALL
@given(st.integers(0, 2**32 - 1))
@example(seed=304672)  # once set "gain_search": ".." and reached a stage as a TypeError
def test_fuzz_crafted_manifest(corpus, seed: int) -> None:
    blob = fuzz.mutate_manifest(corpus.manifest_text, random.Random(seed), str(corpus.outside))
    assert_no_crash(lambda i, d: corpus.manifest_target(d), 0, blob)


@SMALL
@given(st.integers(0, 2**32 - 1))
def test_fuzz_crafted_index_rows(corpus, seed: int) -> None:
    blob = fuzz.mutate_rows(corpus.index_rows, random.Random(seed), str(corpus.outside))
    assert_no_crash(lambda i, d: corpus.index_rows_target(d), 0, blob)


def test_random_mutation_smoke(corpus) -> None:
    """The benchmark's own mutators for a few hundred inputs per target (fast, seeded)."""
    rng = random.Random(5)
    for name, (seeds, fn, mutator) in fuzz.targets(corpus).items():
        for _ in range(40 if name in ("shard", "index", "manifest", "index-rows") else 300):
            which = rng.randrange(len(seeds))
            blob = mutator(seeds[which], rng)
            crash = fuzz.crash_of(lambda d: fn(which, d), blob, hang_s=20.0)
            assert crash is None, (name, crash)
    assert issubclass(fuzz.WrongData, Exception) and not issubclass(fuzz.WrongData, MocapArchiveError)
