"""Bad inputs: every malformed dev clip and a generated corpus of broken BVH.

Each case either gives a clear :class:`BVHParseError` naming the file and line, or loads with
exactly the motion written (checked against an independent reference parse) and then packs and
decodes within the error bound. Never another exception type, never a hang (a per-case alarm),
never silently wrong motion. ``test_outcome_table`` prints every case with its outcome; the CLI
test packs a folder mixing good and bad files.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from mocap_archive.archive import Archive, pack
from mocap_archive.bvh import MAX_DEPTH, MAX_JOINTS, parse_bvh_text, read_bvh
from mocap_archive.errors import BVHParseError, MocapArchiveError
from mocap_archive.synthetic import tiny_rig_hierarchy

EPS = 0.01
PARSE_TIMEOUT_S = 20
PACK_TIMEOUT_S = 120
REPO = Path(__file__).resolve().parent.parent


# ------------------------------------------------------------------------------ helpers


class CaseTimeout(Exception):
    pass


@contextlib.contextmanager
def deadline(seconds: int) -> Iterator[None]:
    """SIGALRM after ``seconds``: a parse or pack that loops forever fails the case, not the run."""

    def fire(*_: object) -> None:
        raise CaseTimeout(f"no result within {seconds}s")

    old = signal.signal(signal.SIGALRM, fire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def reference_motion(data: bytes) -> tuple[int, np.ndarray]:
    """An independent, slow parse of the MOTION block: (declared frames, the first rows)."""
    text = data.decode("latin-1").replace("\r\n", "\n").replace("\r", "\n")
    lines = text.split("\n")
    at = next(i for i, ln in enumerate(lines) if ln.strip().lower() == "motion")
    frames = int(lines[at + 1].split(":")[1])
    rows = [ln.split() for ln in lines[at + 3 :] if ln.strip()]
    return frames, np.array([[float(v) for v in r] for r in rows[:frames]], dtype=np.float64)


def max_world_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b, axis=-1).max()) if a.size else 0.0


def pack_and_check(name: str, data: bytes, tmp: Path) -> str:
    """Pack one loaded file, decode it and check the bound; returns a short outcome note."""
    src = tmp / "src"
    src.mkdir()
    (src / f"{name}.bvh").write_bytes(data)
    with deadline(PACK_TIMEOUT_S):
        report = pack(src, tmp / "archive")
    original = read_bvh(data, name=name)
    if report.failed:  # refused at encode time with a documented error: acceptable, and named
        (fail,) = report.failed
        assert fail.reason, fail
        return f"pack refused: {fail.error}: {fail.reason[:60]}"
    archive = Archive.open(tmp / "archive")
    decoded = archive.decode(name)
    assert decoded.num_frames == original.num_frames
    err = max_world_error(decoded.world_positions(), original.world_positions())
    assert err <= EPS * (1 + 1e-9), f"{name}: decoded error {err} > {EPS}"
    assert archive.verify().ok
    return f"packed, max err {err:.2g}"


# ------------------------------------------------------------------------------ generated corpus

JOINTS3 = tiny_rig_hierarchy(2, motion=False)
COLUMNS = 12


def motion_rows(frames: int, columns: int = COLUMNS, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.round(np.cumsum(rng.normal(0, 2.0, (frames, columns)), axis=0), 4)


def rows_text(m: np.ndarray) -> str:
    return "".join(" ".join(repr(float(v)) for v in r) + "\n" for r in m)


def bvh(hierarchy: str = JOINTS3, frames: int = 4, frame_time: str = "0.0333333", rows: str | None = None,
        declared: str | None = None) -> bytes:
    body = rows if rows is not None else rows_text(motion_rows(frames))
    return (f"{hierarchy}MOTION\nFrames: {declared if declared is not None else frames}\n"
            f"Frame Time: {frame_time}\n{body}").encode()


GOOD = bvh()


def replace_value(row: int, col: int, token: str, frames: int = 4) -> bytes:
    m = motion_rows(frames)
    lines = rows_text(m).splitlines()
    toks = lines[row].split(" ")
    toks[col] = token
    lines[row] = " ".join(toks)
    return bvh(rows="\n".join(lines) + "\n")


def chain_hierarchy(joints: int, close: bool = True) -> str:
    """A single chain of ``joints`` 3-channel joints (root 6) ending in an End Site."""
    out = ["HIERARCHY"]
    for i in range(joints):
        kw = "ROOT" if i == 0 else "JOINT"
        ch = "6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" if i == 0 else "3 Zrotation Xrotation Yrotation"
        out += [f"{kw} j{i}", "{", f"OFFSET 0 {0 if i == 0 else 0.5} 0", f"CHANNELS {ch}"]
    if close:
        out += ["End Site", "{", "OFFSET 0 0.5 0", "}"] + ["}"] * joints
    return "\n".join(out) + "\n"


def star_hierarchy(children: int) -> str:
    """A root with ``children`` 3-channel child joints, each with an End Site."""
    out = ["HIERARCHY", "ROOT Hips", "{", "OFFSET 0 0 0", "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    for i in range(children):
        angle = 2 * math.pi * i / children
        out += [f"JOINT c{i}", "{", f"OFFSET {math.cos(angle):.4f} {math.sin(angle):.4f} {i % 7 * 0.1:.1f}",
                "CHANNELS 3 Zrotation Xrotation Yrotation", "End Site", "{", "OFFSET 0 1 0", "}", "}"]
    return "\n".join(out + ["}"]) + "\n"


@dataclass(frozen=True)
class Case:
    id: str
    data: bytes
    expect: str  # "refuse", "load" or "either"
    line: int | None = None  # the line a refusal must name, where it is certain


def _truncations() -> list[Case]:
    """GOOD cut inside each section; none of these cut points leaves a valid file."""
    text = GOOD.decode()
    points = {
        "after-HIERARCHY": text.index("ROOT"),
        "in-ROOT-name": text.index("Hips") + 2,
        "in-root-OFFSET": text.index("OFFSET 0 0 0") + 9,
        "in-root-CHANNELS": text.index("Zposition") + 3,
        "in-JOINT-block": text.index("JOINT Head"),
        "in-End-Site": text.index("End Site") + 4,
        "in-End-Site-OFFSET": text.index("OFFSET 0 3") + 8,
        "before-last-brace": text.rindex("}"),
        "before-MOTION": text.index("MOTION"),
        "after-MOTION": text.index("MOTION") + 7,
        "in-Frames": text.index("Frames:") + 4,
        "after-Frames": text.index("Frame Time"),
        "in-Frame-Time-label": text.index("Frame Time") + 7,
        "after-Frame-Time": text.index("Frame Time") + len("Frame Time: 0.0333333\n"),
        "mid-first-row": text.index("Frame Time") + len("Frame Time: 0.0333333\n") + 12,
        "row-boundary": len(text) - len(text.splitlines(keepends=True)[-1]),
    }
    cases = [Case(f"truncated-{k}", GOOD[:v], "refuse") for k, v in points.items()]
    # the last row cut between two values: the row is short of values, never a shorter clip
    last = text.splitlines(keepends=True)[-1]
    cut = len(text) - len(last) + last.index(" ", len(last) // 2)
    cases.append(Case("truncated-mid-last-row", GOOD[:cut], "refuse", line=text.count("\n")))
    return cases


def _cases() -> list[Case]:
    rng = np.random.default_rng(7)
    motion_line = GOOD.decode().count("\n", 0, GOOD.decode().index("MOTION")) + 1
    row0 = motion_line + 3
    cases = [
        Case("empty-file", b"", "refuse", 1),
        Case("only-whitespace", b" \n\t\r\n  ", "refuse", 1),
        Case("binary-junk", rng.integers(0, 256, 4096, dtype=np.uint8).tobytes(), "refuse"),
        Case("nul-bytes", b"\0" * 1000, "refuse"),
        Case("junk-after-HIERARCHY", b"HIERARCHY\n" + rng.integers(0, 256, 2000, dtype=np.uint8).tobytes(), "refuse"),
        Case("junk-instead-of-motion", GOOD[: GOOD.index(b"Frame Time")] + b"Frame Time: 0.03\n"
             + rng.integers(0, 256, 2000, dtype=np.uint8).tobytes(), "refuse"),
        Case("utf16-encoded", GOOD.decode().encode("utf-16"), "refuse"),
        *_truncations(),
        # channel counts
        Case("channels-count-above-names", GOOD.replace(b"CHANNELS 3 Zrotation Xrotation Yrotation\n\t\tJOINT",
                                                         b"CHANNELS 4 Zrotation Xrotation Yrotation\n\t\tJOINT"), "refuse", 9),
        Case("channels-count-below-names", GOOD.replace(b"CHANNELS 6", b"CHANNELS 5"), "refuse", 5),
        Case("channels-count-negative", GOOD.replace(b"CHANNELS 6", b"CHANNELS -6"), "refuse", 5),
        Case("channels-count-word", GOOD.replace(b"CHANNELS 6", b"CHANNELS six"), "refuse", 5),
        Case("channels-count-huge", GOOD.replace(b"CHANNELS 6", b"CHANNELS 99999999999999999999"), "refuse", 5),
        Case("channels-unknown-name", GOOD.replace(b"Zposition", b"Wposition"), "refuse", 5),
        Case("channels-repeated", GOOD.replace(b"Zposition", b"Xposition"), "refuse", 5),
        Case("channels-on-end-site", GOOD.replace(b"OFFSET 0 3 0", b"OFFSET 0 3 0\n CHANNELS 1 Xrotation"), "refuse"),
        Case("row-one-value-short", bvh(rows="\n".join(" ".join(r.split()[:-1]) if i == 2 else r
                                                       for i, r in enumerate(rows_text(motion_rows(4)).splitlines())) + "\n"),
             "refuse", row0 + 2),
        Case("row-one-value-extra", bvh(rows="\n".join(r + (" 7" if i == 1 else "")
                                                       for i, r in enumerate(rows_text(motion_rows(4)).splitlines())) + "\n"),
             "refuse", row0 + 1),
        Case("all-rows-one-short", bvh(rows=rows_text(motion_rows(4, COLUMNS - 1))), "refuse", row0),
        Case("all-rows-one-extra", bvh(rows=rows_text(motion_rows(4, COLUMNS + 1))), "refuse", row0),
        Case("no-channels-at-all", bvh(hierarchy=JOINTS3.replace("CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation", "CHANNELS 0")
                                        .replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 0"), rows="\n"), "refuse"),
        Case("a-joint-with-zero-channels", bvh(hierarchy=JOINTS3.replace("\t\tCHANNELS 3 Zrotation Xrotation Yrotation\n\t\tJOINT",
                                                                         "\t\tCHANNELS 0\n\t\tJOINT"),
                                               rows=rows_text(motion_rows(4, COLUMNS - 3))), "load"),
        # non-finite and extreme numbers
        Case("nan-in-motion", replace_value(1, 3, "nan"), "refuse", row0 + 1),
        Case("NaN-in-motion", replace_value(2, 0, "NaN"), "refuse", row0 + 2),
        Case("inf-in-motion", replace_value(0, 5, "inf"), "refuse", row0),
        Case("minus-Infinity-in-motion", replace_value(3, 11, "-Infinity"), "refuse", row0 + 3),
        Case("1e999-in-motion", replace_value(1, 1, "1e999"), "refuse", row0 + 1),
        Case("nan-in-offset", GOOD.replace(b"OFFSET 0 10 0", b"OFFSET 0 nan 0"), "refuse", 8),
        Case("inf-in-offset", GOOD.replace(b"OFFSET 0 10 0", b"OFFSET 0 inf 0"), "refuse", 8),
        Case("1e999-in-offset", GOOD.replace(b"OFFSET 0 10 0", b"OFFSET 0 1e999 0"), "refuse", 8),
        Case("1e308-position", replace_value(1, 0, "1e308"), "either"),
        Case("1e308-rotation", replace_value(1, 4, "1e308"), "either"),
        Case("1e308-offset", GOOD.replace(b"OFFSET 0 10 0", b"OFFSET 0 1e308 0"), "either"),
        Case("1e200-every-position", bvh(rows=rows_text(np.hstack([np.full((4, 3), 1e200), motion_rows(4, 9)]))), "either"),
        Case("denormal-values", replace_value(1, 4, "4.9e-324"), "load"),
        Case("negative-zero-and-exponents", replace_value(2, 2, "-0.0e+00"), "load"),
        # tokens that are not numbers
        Case("word-in-motion", replace_value(1, 2, "abc"), "refuse", row0 + 1),
        Case("comma-decimal", replace_value(0, 2, "1,5"), "refuse", row0),
        Case("hex-number", replace_value(0, 2, "0x10"), "refuse", row0),
        Case("bare-exponent", replace_value(0, 2, "1e"), "refuse", row0),
        Case("double-sign", replace_value(0, 2, "--1"), "refuse", row0),
        Case("lone-dot", replace_value(0, 2, "."), "refuse", row0),
        Case("two-dots", replace_value(0, 2, "1.2.3"), "refuse", row0),
        Case("arabic-digits", replace_value(0, 2, "\u0661\u0662"), "refuse", row0),
        Case("fullwidth-digits", replace_value(3, 2, "\uff11"), "refuse", row0 + 3),
        Case("NA-token", replace_value(0, 2, "NA"), "refuse", row0),
        Case("empty-quoted", replace_value(0, 2, '""'), "refuse", row0),
        Case("word-in-offset", GOOD.replace(b"OFFSET 0 10 0", b"OFFSET 0 ten 0"), "refuse", 8),
        Case("offset-two-values", GOOD.replace(b"OFFSET 0 10 0", b"OFFSET 0 10"), "refuse"),
        Case("offset-four-values", GOOD.replace(b"OFFSET 0 10 0", b"OFFSET 0 10 0 1"), "refuse"),
        # sizes
        Case("1000-joint-chain", bvh(hierarchy=chain_hierarchy(1000), frames=3,  # deep nesting, closed
                                     rows=rows_text(np.round(np.random.default_rng(1).normal(0, 1, (3, 3 + 3 * 1000)), 3))), "load"),
        Case("1000-joint-star", bvh(hierarchy=star_hierarchy(500), frames=3,  # 500 joints + 500 End Sites
                                    rows=rows_text(np.round(np.random.default_rng(2).normal(0, 5, (3, 6 + 3 * 500)), 3))), "load"),
        Case("10000-frames", bvh(frames=10000), "load"),
        # past the documented limits: refused at the joint that crosses them, in bounded time
        Case("chain-past-depth-limit", bvh(hierarchy=chain_hierarchy(MAX_DEPTH + 2), frames=1, rows="0 " * 3),
             "refuse", 2 + 4 * (MAX_DEPTH + 1)),
        Case("star-past-joint-limit", bvh(hierarchy=star_hierarchy(MAX_JOINTS // 2), frames=1, rows="0 " * 6),
             "refuse"),
        Case("huge-declared-frames", bvh(declared="99999999999999999999"), "refuse"),
        Case("one-frame", bvh(frames=1), "load"),
        Case("one-giant-line", bvh(rows="1 " * 2_000_000 + "\n"), "refuse"),
        # bones, frames, frame times
        Case("zero-length-bones", bvh(hierarchy=JOINTS3.replace("OFFSET 0 10 0", "OFFSET 0 0 0")
                                       .replace("OFFSET 0 5 0", "OFFSET 0 0 0").replace("OFFSET 0 3 0", "OFFSET 0 0 0")), "load"),
        Case("zero-frames", bvh(frames=0, rows=""), "refuse"),
        Case("zero-frames-with-rows", bvh(declared="0"), "refuse"),
        Case("negative-frames", bvh(declared="-4"), "refuse"),
        Case("fractional-frames", bvh(declared="4.5"), "refuse"),
        Case("fewer-rows-than-declared", bvh(declared="5"), "refuse"),
        Case("more-rows-than-declared", bvh(declared="3"), "load"),
        Case("frame-time-zero", bvh(frame_time="0"), "refuse"),
        Case("frame-time-negative", bvh(frame_time="-0.033"), "refuse"),
        Case("frame-time-nan", bvh(frame_time="nan"), "refuse"),
        Case("frame-time-inf", bvh(frame_time="inf"), "refuse"),
        Case("frame-time-overflow", bvh(frame_time="1e999"), "refuse"),
        Case("frame-time-word", bvh(frame_time="fast"), "refuse"),
        Case("frame-time-denormal", bvh(frame_time="5e-324"), "either"),
        Case("frame-time-huge", bvh(frame_time="1e300"), "either"),
        Case("frame-time-missing", GOOD.replace(b"Frame Time: 0.0333333\n", b""), "refuse"),
        Case("frames-line-missing", GOOD.replace(b"Frames: 4\n", b""), "refuse"),
        # structure
        Case("duplicate-joint-names", GOOD.replace(b"JOINT Head", b"JOINT Spine"), "refuse", 10),
        Case("two-end-sites-in-one-joint", GOOD.replace(b"\t\t\tEnd Site", b"\t\t\tEnd Site\n{ OFFSET 0 1 0 }\nEnd Site"), "refuse"),
        Case("deep-nesting-unclosed", bvh(hierarchy=chain_hierarchy(5000, close=False), rows="\n"), "refuse"),
        Case("extra-closing-brace", GOOD.replace(b"\t}\n}\n", b"\t}\n}\n}\n"), "refuse"),
        Case("missing-open-brace", GOOD.replace(b"JOINT Head\n\t\t{", b"JOINT Head\n"), "refuse"),
        Case("missing-HIERARCHY", GOOD.replace(b"HIERARCHY\n", b""), "refuse", 1),
        Case("missing-ROOT", GOOD.replace(b"ROOT Hips", b"Hips"), "refuse", 2),
        Case("missing-MOTION", GOOD[: GOOD.index(b"MOTION")], "refuse"),
        Case("no-offset", GOOD.replace(b"\t\tOFFSET 0 10 0\n", b""), "refuse"),
        Case("two-offsets", GOOD.replace(b"OFFSET 0 10 0", b"OFFSET 0 10 0\nOFFSET 0 1 0"), "refuse"),
        Case("joint-without-name", GOOD.replace(b"JOINT Head", b"JOINT"), "refuse", 10),
        Case("text-before-MOTION", GOOD.replace(b"MOTION", b"garbage here\nMOTION"), "refuse"),
        Case("two-roots", bvh(hierarchy=JOINTS3 + JOINTS3.replace("HIERARCHY\n", "").replace("Hips", "Hips2")
                              .replace("Spine", "Spine2").replace("Head", "Head2"), rows=rows_text(motion_rows(4, 2 * COLUMNS))), "load"),
        Case("utf8-bom", b"\xef\xbb\xbf" + GOOD, "load"),
        Case("end-site-with-a-name", GOOD.replace(b"End Site", b"End Head_End"), "load"),
        Case("unicode-names", GOOD.replace(b"Head", "K\u00f6pf\u00e9".encode()), "load"),
        Case("latin1-names", GOOD.replace(b"Head", "K\u00f6pf".encode("latin-1")), "load"),
        Case("crlf-and-cr-mixed", GOOD.replace(b"\n", b"\r\n", 10).replace(b"\n", b"\r", 3), "either"),
        Case("readme-after-frames", GOOD + b"\nThis animation was made by me.\nDo not copy.\n", "load"),
        Case("tab-separated-rows", bvh(rows=rows_text(motion_rows(4)).replace(" ", "\t")), "load"),
        Case("blank-lines-between-rows", bvh(rows=rows_text(motion_rows(4)).replace("\n", "\n\n  \n")), "load"),
    ]
    ids = [c.id for c in cases]
    assert len(ids) == len(set(ids)), "case ids must be unique"
    return cases


CASES = _cases()
OUTCOMES: dict[str, str] = {}


def run_case(case: Case, tmp: Path) -> str:
    """The case's outcome text; fails the test on a broken promise."""
    name = f"{case.id}.bvh"
    try:
        with deadline(PARSE_TIMEOUT_S):
            clip = parse_bvh_text(case.data, name)
    except BVHParseError as err:
        assert err.path == name and str(err).startswith(f"{name}:"), err
        assert err.line is not None and err.line >= 1, f"refused without a line: {err}"
        assert err.reason.strip(), err
        if case.line is not None:
            assert err.line == case.line, f"line {err.line}, expected {case.line}: {err}"
        assert case.expect != "load", f"expected to load, refused: {err}"
        return f"refused: line {err.line}: {err.reason[:70]}"
    assert case.expect != "refuse", f"expected a BVHParseError, loaded {clip.num_frames} frames"
    frames, reference = reference_motion(case.data)
    assert clip.num_frames == frames == reference.shape[0]
    assert clip.motion.shape == reference.shape and np.array_equal(clip.motion, reference), "wrong motion"
    assert np.isfinite(clip.motion).all()
    note = pack_and_check(case.id, case.data, tmp)
    return f"loaded {clip.num_frames}x{clip.skeleton.num_joints}; {note}"


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_generated_case(case: Case, tmp_path: Path) -> None:
    try:
        outcome = run_case(case, tmp_path)
    except AssertionError:
        OUTCOMES[case.id] = "FAILED"
        raise
    except Exception as exc:  # noqa: BLE001 - any other type is the bug this test looks for
        OUTCOMES[case.id] = f"CRASH {type(exc).__name__}"
        raise AssertionError(f"{case.id}: {type(exc).__name__}: {exc}") from exc
    OUTCOMES[case.id] = outcome


def test_truncated_at_every_byte(tmp_path: Path) -> None:
    """GOOD cut at every offset: refused with a line, or (only where the cut lands in the last
    value, which BVH cannot tell from a shorter number) every other value intact."""
    reference = motion_rows(4)
    loaded = refused = 0
    for n in range(len(GOOD)):
        try:
            with deadline(PARSE_TIMEOUT_S):
                clip = parse_bvh_text(GOOD[:n], "cut.bvh")
        except BVHParseError as err:
            assert err.line is not None
            refused += 1
            continue
        loaded += 1
        assert clip.motion.shape == reference.shape
        assert np.array_equal(clip.motion.ravel()[:-1], reference.ravel()[:-1]), n
    assert loaded <= len(repr(float(reference[-1, -1]))) + 1
    OUTCOMES["truncated-at-every-byte"] = f"{refused} cuts refused, {loaded} loaded (cut inside the last value)"


def test_outcome_table(capsys: pytest.CaptureFixture[str]) -> None:
    """Runs last in this module: prints every case and its outcome."""
    rows = [(c.id, c.expect, OUTCOMES.get(c.id, "not run")) for c in CASES]
    if "truncated-at-every-byte" in OUTCOMES:
        rows.append(("truncated-at-every-byte", "either", OUTCOMES["truncated-at-every-byte"]))
    width = max(len(r[0]) for r in rows)
    with capsys.disabled():
        print(f"\n{'case'.ljust(width)}  expect  outcome")
        for cid, expect, outcome in rows:
            print(f"{cid.ljust(width)}  {expect.ljust(6)}  {outcome}")
        ran = [r for r in rows if r[2] != "not run"]
        print(f"{len(ran)} cases: {sum(r[2].startswith('loaded') for r in ran)} loaded, "
              f"{sum(r[2].startswith('refused') for r in ran)} refused, "
              f"{sum(r[2].startswith(('FAILED', 'CRASH')) for r in ran)} failed")
    assert not [r for r in rows if r[2].startswith(("FAILED", "CRASH"))]


# ------------------------------------------------------------------------------ dev corpus


def _odd(path: Path, data: bytes) -> list[str]:
    """Why a dev file counts as malformed or unusual (README's list), or [] when plain."""
    why = []
    if b"\r" in data:
        why.append("CR" if b"\r\n" not in data else "CRLF")
    if not data.endswith((b"\n", b"\r")):
        why.append("no final newline")
    if b"End Site" not in data and b"end site" not in data.lower():
        why.append("no End Site")
    if b"\t" in data[data.lower().find(b"frame time"):]:
        why.append("tab in motion")
    if path.name.startswith("~") or " " in path.name or "(" in path.name:
        why.append("odd name")
    return why


@pytest.mark.realdata
def test_malformed_dev_files(dev_files: list[Path], dev_root: Path, tmp_path: Path) -> None:
    """The dev files that are malformed or unusual: each loads with exactly the motion a slow
    reference parse finds (or is refused with a line), and the loaded ones pack and decode
    within the bound."""
    chosen: dict[Path, list[str]] = {}
    for path in dev_files:
        data = path.read_bytes()
        try:
            with deadline(PARSE_TIMEOUT_S):
                clip = read_bvh(path)
        except BVHParseError as err:
            assert err.line is not None and str(path) in str(err), err
            chosen[path] = [f"refused line {err.line}"]
            continue
        why = _odd(path, data) + (["extra rows"] if clip.warnings else [])
        if not why:
            continue
        chosen[path] = why
        frames, reference = reference_motion(data)
        assert clip.num_frames == frames and np.array_equal(clip.motion, reference), path
    assert chosen
    loaded = [p for p, why in chosen.items() if not why[0].startswith("refused")]
    # pack a sample (long clips make packing all of them slow): every kind of oddity at least once
    sample: dict[str, Path] = {}
    for p in loaded:
        for reason in chosen[p]:
            sample.setdefault(reason, p)
    src = tmp_path / "src"
    ids = {}
    for i, p in enumerate(sorted(set(sample.values()))):
        dst = src / f"{i:02d}-{p.stem}.bvh"
        dst.parent.mkdir(exist_ok=True)
        dst.write_bytes(p.read_bytes())
        ids[dst.stem] = p
    with deadline(PACK_TIMEOUT_S * 3):
        report = pack(src, tmp_path / "archive")
    assert report.ok, report.failed
    archive = Archive.open(tmp_path / "archive")
    for cid, p in ids.items():
        original = read_bvh(p)
        err = max_world_error(archive.decode(cid).world_positions(), original.world_positions())
        assert err <= EPS * (1 + 1e-9), (p, err)
    print(f"\ndev corpus: {len(chosen)} malformed/unusual files "
          f"({len(loaded)} loaded, {len(chosen) - len(loaded)} refused); packed {len(ids)} of them")
    for p, why in sorted(chosen.items()):
        print(f"  {p.relative_to(dev_root)}: {', '.join(why)}")


# ------------------------------------------------------------------------------ CLI


def test_cli_pack_mixed_folder(tmp_path: Path) -> None:
    """``mocap-archive pack`` on good and bad files: exit 1, the good ones packed, every bad
    file named on stderr with its line and reason."""
    src = tmp_path / "src"
    src.mkdir()
    good = {"good1": bvh(frames=5), "good2": bvh(frames=7), "sub/good3": bvh(frames=3, frame_time="0.01")}
    bad = {  # name: (bytes, line)
        "bad-nan": (replace_value(1, 3, "nan"), 25),
        "bad-word": (replace_value(0, 2, "abc"), 24),
        "bad-truncated": (GOOD[: GOOD.index(b"End Site") + 4], 14),
        "bad-dup": (GOOD.replace(b"JOINT Head", b"JOINT Spine"), 10),
        "sub/bad-empty": (b"", 1),
    }
    for name, data in {**good, **{k: v[0] for k, v in bad.items()}}.items():
        (src / f"{name}.bvh").parent.mkdir(parents=True, exist_ok=True)
        (src / f"{name}.bvh").write_bytes(data)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-m", "cli.main", "pack", str(src), "-o", str(tmp_path / "a")],
                          capture_output=True, text=True, timeout=300, cwd=REPO, env=env)
    assert proc.returncode == 1, proc.stderr
    archive = Archive.open(tmp_path / "a")
    assert sorted(archive.clip_ids) == sorted(good)
    assert archive.verify().ok
    failed_lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("failed: ")]
    assert len(failed_lines) == len(bad), proc.stderr
    for name, (data, line) in bad.items():
        path = src / f"{name}.bvh"
        with pytest.raises(BVHParseError) as info:
            read_bvh(path)
        assert info.value.line == line, (name, info.value)
        expected = f"failed: {path}:{line}: {info.value.reason}"
        assert any(ln.startswith(expected) for ln in failed_lines), (expected, proc.stderr)
    for name in good:
        assert not any(str(src / f"{name}.bvh") in ln for ln in failed_lines)
    assert isinstance(BVHParseError(None, 1, "x"), MocapArchiveError)
