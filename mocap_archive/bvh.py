"""BVH reading and writing.

The HIERARCHY is small and parsed token by token; the MOTION block is most of the bytes and is
parsed by a compiled Warp kernel, one thread per line (``kernels.parse``), with exact float
conversion, so values equal Python's ``float(token)``. Rows it cannot take (a lone CR inside
an LF line, many numbers past its exact conversion) go to pyarrow's CSV reader, also correctly
rounded.
Only when both fail, a slower pass walks the rows to name the offending line, so errors stay
precise without slowing clean files.

The writer emits LF line endings and tab indentation, keeps names, channel orders and the
``Frame Time`` text, and by default writes every value as the shortest decimal that reads back
to the same float64.
"""

from __future__ import annotations

import math
import re
from bisect import bisect_right
from functools import lru_cache
from itertools import accumulate, chain
from pathlib import Path
from typing import Iterator, NoReturn

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv

from mocap_archive.clip import Clip
from mocap_archive.errors import BVHParseError, SettingsError
from mocap_archive.skeleton import VALID_CHANNELS, Skeleton

__all__ = ["read_bvh", "parse_bvh_text", "write_bvh", "hierarchy_text", "read_hierarchy"]

END_SITE = "End Site"
_CHANNEL_BY_LOWER = {c.lower(): c for c in VALID_CHANNELS}
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?", re.ASCII)  # float() takes other digits too
_MOTION_LINE = re.compile(rb"(?im)(?:^|(?<=\r))[ \t]*motion[ \t]*(?=\r|$)")  # any line ending
_FRAME_TIME_END = re.compile(rb"(?i)frame[ \t]*time[^\r\n]*(?:\r\n?|\n|\Z)")
_FRAMES_LINE = re.compile(rb"(?i)^\s*frames\s*:?\s*(\S+)\s*$")
_FRAME_TIME_LINE = re.compile(rb"(?i)^\s*frame\s*time\s*:?\s*(\S+)\s*$")
_FIRST_ROW = re.compile(rb"[\r\n]*([^\r\n]*)")
_SEARCH_WINDOW = 1 << 14  # holds a typical HIERARCHY
_BLOCK_SIZE = 1 << 20  # fits in L2; ~30% faster than one huge block
_SLOW_ROWS_SHARE = 50  # more than 1 row in 50 past the kernel's exact conversion: use pyarrow
_BOM = b"\xef\xbb\xbf"  # UTF-8 byte order mark, written by some Windows tools

#: Limits on a hierarchy, far above real rigs (the 266 dev files: at most 212 joints, 14 levels
#: deep); past them a file is refused with its line instead of costing time and memory that
#: grow faster than the file (packing a 9,981-joint star took 27 s and 2.7 GB, a 4,001-joint
#: one 4 s and 0.64 GB; a 10,000-level chain 58 s and 2.7 GB).
MAX_JOINTS = 4_096  # joints, End Sites included
MAX_DEPTH = 1_000  # levels below the root
MAX_HIERARCHY_CHARS = 8 << 20  # HIERARCHY text, checked before it is split into tokens


# ----------------------------------------------------------------------------------- reading


def read_bvh(source: str | Path | bytes, *, name: str | None = None) -> Clip:
    """Read a BVH file (a path, or its bytes); ``name`` labels the clip and its messages."""
    if isinstance(source, (bytes, bytearray, memoryview)):
        return parse_bvh_text(bytes(source), name)
    return parse_bvh_text(Path(source).read_bytes(), name if name is not None else str(source))


def parse_bvh_text(data: bytes, path: str | Path | None) -> Clip:
    """Parse a whole BVH file's bytes; ``path`` only names the source in the clip and errors.

    Raises :class:`BVHParseError` (with the 1-based line) for anything that is not a usable BVH.
    """
    if data.startswith(_BOM):
        data = data[len(_BOM) :]
    if not data or data.isspace():
        raise BVHParseError(path, 1, "empty file")
    # Only the header (up to the Frame Time line) is line-normalised; the MOTION rows go to the
    # parse kernel as they are, since it takes LF, CRLF and CR alike: no copy of the bulk.
    match = _motion_line(data)
    split = match and _FRAME_TIME_END.search(data, match.end())
    split_at = split.end() if split else len(data)
    head = _lf(data[:split_at])
    match = _motion_line(head)
    header_end = match.start() if match else len(head)
    skeleton = _parse_hierarchy(_decode(head[:header_end]), path)
    if match is None:
        raise BVHParseError(path, head.count(b"\n", 0, len(head.rstrip())) + 1, "no MOTION section")

    line = head.count(b"\n", 0, header_end) + 1  # the MOTION line
    pos = match.end() + 1
    frames_text, pos, line = _header_value(head, pos, line, _FRAMES_LINE, "Frames:", path)
    if not frames_text.isdigit():
        raise BVHParseError(path, line, f"Frames: {frames_text!r} is not a whole number")
    frames = int(frames_text)
    time_text, pos, line = _header_value(head, pos, line, _FRAME_TIME_LINE, "Frame Time:", path)
    frame_time = float(time_text) if _NUMBER.fullmatch(time_text) else math.nan
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise BVHParseError(path, line, f"Frame Time {time_text!r} must be a finite number > 0")
    if frames == 0:
        raise BVHParseError(path, line, "no frames (Frames: 0)")
    if skeleton.num_channels == 0:
        raise BVHParseError(path, line, "the hierarchy declares no channels")

    # a view, not a copy of the bulk (the kernel reads any buffer)
    body = memoryview(data)[split_at:] if pos >= len(head) else head[pos:] + data[split_at:]
    motion, extra_rows = _parse_motion(body, frames, skeleton.num_channels, path, line + 1)
    warnings = []
    if extra_rows:
        label = Path(path).name if path is not None else "<bvh>"
        warnings.append(
            f"{label}: {frames + extra_rows} motion rows, {frames} declared; extra rows ignored"
        )
    return Clip(
        skeleton,
        motion,
        frame_time,
        frame_time_text=time_text,
        source=str(path) if path is not None else None,
        warnings=warnings,
    )


def read_hierarchy(text: str, path: str | Path | None = None) -> Skeleton:
    """Parse a HIERARCHY section (as :func:`hierarchy_text` writes it) into a Skeleton."""
    return _parse_hierarchy(text.replace("\r\n", "\n").replace("\r", "\n"), path)


def _motion_line(data: bytes) -> re.Match[bytes] | None:
    """``_MOTION_LINE.search(data)``: that regex is tried at every offset of the hierarchy, so
    find the word first and try the regex only where a line holding it starts."""
    for at in _find_any_case(data, b"motion"):
        start = at
        while start and data[start - 1] in b" \t":
            start -= 1
        if line := _MOTION_LINE.match(data, start):
            return line
    return None


def _find_any_case(data: bytes, word: bytes) -> Iterator[int]:
    """Offsets of lower-case ``word`` in ``data``, in any ASCII case: find() in lower-cased
    windows that double in size, ~5x faster than a case-insensitive regex, and only the
    start of a big file is copied."""
    start, size = 0, _SEARCH_WINDOW
    while start < len(data):
        window = data[start : start + size].lower()
        at = window.find(word)
        while at >= 0:
            yield start + at
            at = window.find(word, at + 1)
        start += size - len(word) + 1  # windows overlap by one byte less than the word
        size *= 2


def _lf(data: bytes) -> bytes:
    """CRLF, CR-only or mixed line endings to LF, counting lines as universal newlines do."""
    return data.replace(b"\r\n", b"\n").replace(b"\r", b"\n") if b"\r" in data else data


def _decode(header: bytes) -> str:
    """UTF-8, else Latin-1: old exporters write joint names in the local code page."""
    try:
        return header.decode("utf-8")
    except UnicodeDecodeError:
        return header.decode("latin-1")


def _header_value(
    data: bytes, pos: int, line: int, pattern: re.Pattern[bytes], label: str, path: str | Path | None
) -> tuple[str, int, int]:
    """The value of the next non-blank line, which must match ``pattern``; returns it, the
    offset after that line and its line number."""
    while True:
        line += 1
        end = data.find(b"\n", pos)
        end = len(data) if end < 0 else end
        text = data[pos:end]
        if text.strip():
            found = pattern.match(text)
            if found is None:
                shown = text.decode("utf-8", "replace").strip()[:60]
                raise BVHParseError(path, line, f"expected {label!r}, found {shown!r}")
            return found.group(1).decode("ascii", "replace"), end + 1, line
        if end >= len(data):
            raise BVHParseError(path, line, f"file ends before {label!r}")
        pos = end + 1


class _Tokens:
    """HIERARCHY tokens and a cursor; braces are tokens even when glued to words. Token lines
    are needed only for names and errors, so each line's end is kept as a token index and a
    token's line is looked up on demand instead of being stored with every token."""

    def __init__(self, text: str, path: str | Path | None) -> None:
        # str.split() breaks at exactly the characters a str regex's \s matches
        lines = list(map(str.split, text.replace("{", " { ").replace("}", " } ").split("\n")))
        self.words = list(chain.from_iterable(lines))
        self.ends = list(accumulate(map(len, lines)))  # index past each line's last token
        self.i = 0
        self.path = path

    def line(self, at: int) -> int:
        """The 1-based line of token ``at``; past the last token, the last line."""
        return min(bisect_right(self.ends, at), len(self.ends) - 1) + 1

    def take(self) -> str | None:
        try:
            tok = self.words[self.i]
        except IndexError:
            return None
        self.i += 1
        return tok

    def name(self, keyword: str, at: int) -> str:
        """The rest of token ``at``'s line up to a brace: joint names may contain spaces."""
        words, start, stop = self.words, self.i, self.ends[bisect_right(self.ends, at)]
        end = start
        while end < stop and words[end] != "{" and words[end] != "}":
            end += 1
        if end == start:
            self.fail(at, f"{keyword} without a name")
        self.i = end
        return " ".join(words[start:end])

    def expect(self, want: str, context: str) -> None:
        at, tok = self.i, self.take()
        if tok is None or tok.lower() != want.lower():
            self.fail(at, f"expected {want!r} {context}, found {_shown(tok)}")

    def number(self, context: str) -> float:
        at, tok = self.i, self.take()
        if tok is None or not _NUMBER.fullmatch(tok):
            self.fail(at, f"expected a number {context}, found {_shown(tok)}")
        value = float(tok)
        if not math.isfinite(value):
            self.fail(at, f"non-finite value {tok!r} {context}")
        return value

    def numbers(self, count: int, context: str) -> list[float]:
        """The next ``count`` numbers, checked together; when one is off, :meth:`number`
        re-reads them one by one to name it."""
        chunk = self.words[self.i : self.i + count]
        values = _plain_floats(chunk) if len(chunk) == count else None
        if values is None:
            return [self.number(context) for _ in range(count)]
        self.i += count
        return values

    def channels(self, count: int) -> tuple[str, ...] | None:
        """The next ``count`` channel names, canonically spelt, if exactly that many are listed."""
        ahead = self.words[self.i : self.i + count + 1]
        found = _channel_names(tuple(ahead[:count]))
        runs_on = len(ahead) > count and ahead[count].lower() in _CHANNEL_BY_LOWER
        if found is None or len(found) != count or runs_on:
            return None
        self.i += count
        return found

    def listed_channels(self) -> int:
        """How many channel names follow in a row (for the message when the count is off)."""
        n = self.i
        while n < len(self.words) and self.words[n].lower() in _CHANNEL_BY_LOWER:
            n += 1
        return n - self.i

    def fail(self, at: int, reason: str) -> NoReturn:
        """Raise for token ``at``, counting its line only now."""
        raise BVHParseError(self.path, self.line(at), reason)


def _plain_floats(tokens: list[str]) -> list[float] | None:
    """The tokens as floats if all are finite plain decimals (what ``_NUMBER`` matches), else
    None. float() takes those plus non-ASCII digits, underscores and inf/nan; ruling these out
    costs less than a regex match per token."""
    joined = "".join(tokens)
    if not joined.isascii() or "_" in joined:
        return None
    try:
        values = list(map(float, tokens))
    except ValueError:
        return None
    return values if all(map(math.isfinite, values)) else None


@lru_cache(maxsize=256)
def _channel_names(tokens: tuple[str, ...]) -> tuple[str, ...] | None:
    """Channel tokens in canonical spelling, None if one is not a channel; cached, as a file
    repeats the same few lists for all its joints."""
    found = tuple(_CHANNEL_BY_LOWER.get(tok.lower()) for tok in tokens)
    return None if None in found else found  # type: ignore[return-value]


def _shown(tok: str | None) -> str:
    return "end of file" if tok is None else repr(tok[:40])


def _parse_hierarchy(text: str, path: str | Path | None) -> Skeleton:
    """HIERARCHY text to a Skeleton, stopping at the end or at MOTION; iterative, so deeply
    nested junk cannot overflow the Python stack."""
    if len(text) > MAX_HIERARCHY_CHARS:
        line = text.count("\n", 0, MAX_HIERARCHY_CHARS) + 1
        raise BVHParseError(path, line, f"HIERARCHY section longer than {MAX_HIERARCHY_CHARS >> 20} MiB (the limit)")
    toks = _Tokens(text, path)
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float] | None] = []
    channels: list[tuple[str, ...]] = []
    end_site: list[bool] = []
    opened_at: dict[str, int] = {}  # token index of each joint's keyword
    stack: list[int] = []

    def open_joint(name: str, parent: int, at: int, is_end: bool) -> None:
        if len(names) == MAX_JOINTS:
            toks.fail(at, f"more than {MAX_JOINTS:,} joints (the limit, End Sites included)")
        if len(stack) > MAX_DEPTH:
            toks.fail(at, f"joints nested more than {MAX_DEPTH:,} levels deep (the limit)")
        if name in opened_at:
            toks.fail(at, f"duplicate joint name {name!r} (first at line {toks.line(opened_at[name])})")
        opened_at[name] = at
        toks.expect("{", f"after {name!r}")
        stack.append(len(names))
        names.append(name)
        parents.append(parent)
        offsets.append(None)
        channels.append(())
        end_site.append(is_end)

    at, tok = toks.i, toks.take()
    if tok is None or tok.lower() != "hierarchy":
        toks.fail(at, f"expected 'HIERARCHY', found {_shown(tok)}")
    while True:
        at, tok = toks.i, toks.take()
        key = tok.lower() if tok is not None else None
        if not stack:
            if key == "root":
                open_joint(toks.name("ROOT", at), -1, at, False)
                continue
            if names and key in (None, "motion"):
                break
            toks.fail(at, f"expected 'ROOT', found {_shown(tok)}")
        j = stack[-1]
        if key == "}":
            if offsets[j] is None:
                toks.fail(at, f"{names[j]!r} has no OFFSET")
            stack.pop()
        elif key == "offset":
            if offsets[j] is not None:
                toks.fail(at, f"second OFFSET in {names[j]!r}")
            offsets[j] = toks.numbers(3, f"in OFFSET of {names[j]!r}")
        elif key is None:
            kind = END_SITE if end_site[j] else "JOINT"
            opened = toks.line(opened_at[names[j]])
            toks.fail(at, f"file ends inside {kind} {names[j]!r} (opened at line {opened})")
        elif end_site[j]:
            toks.fail(at, f"unexpected {_shown(tok)} in End Site of {names[parents[j]]!r}")
        elif key == "channels":
            channels[j] = _read_channels(toks, names[j], at)
        elif key == "joint":
            open_joint(toks.name("JOINT", at), j, at, False)
        elif key in ("end", "endsite"):
            if key == "end":
                _end_site_label(toks, at)
            open_joint(f"{names[j]}/{END_SITE}", j, at, True)
        else:
            toks.fail(at, f"unexpected {_shown(tok)} in JOINT {names[j]!r}")
    try:
        return Skeleton(tuple(names), np.array(parents), np.array(offsets), tuple(channels), np.array(end_site))
    except ValueError as exc:  # duplicate channels within a joint and the like
        raise BVHParseError(path, None, f"invalid hierarchy: {exc}") from exc


def _end_site_label(toks: _Tokens, at: int) -> None:
    """Consume what follows ``End`` (token ``at``): ``Site``, or the name some exporters give
    an End Site (``End LeftToeBase_End``, ``End headSite``), dropped since End Sites are named
    after their parent."""
    following = toks.words[toks.i] if toks.i < len(toks.words) else None
    if following is not None and following.lower() == "site":
        toks.i += 1
    elif following is None or following in ("{", "}"):
        toks.fail(at, f"expected 'Site' or a name after 'End', found {_shown(following)}")
    else:
        toks.name("End", at)


def _read_channels(toks: _Tokens, joint: str, at: int) -> tuple[str, ...]:
    """The channels after the CHANNELS keyword (token ``at``); errors name its line."""
    tok = toks.take()
    if tok is None or not (tok.isascii() and tok.isdigit()):  # str.isdigit also takes '²', '٣'
        toks.fail(at, f"CHANNELS of {joint!r} needs a count, found {_shown(tok)}")
    count = int(tok)
    found = toks.channels(count)
    if found is None:
        toks.fail(at, f"CHANNELS of {joint!r} declares {count} channels but lists {toks.listed_channels()}")
    if len(set(found)) != len(found):
        toks.fail(at, f"CHANNELS of {joint!r} repeats a channel: {' '.join(found)}")
    return found


@lru_cache(maxsize=64)
def _csv_options(
    columns: int, lead: bool, trail: bool
) -> tuple[pacsv.ReadOptions, pacsv.ParseOptions, pacsv.ConvertOptions]:
    """Options for ``columns`` numbers per row, with an empty text column where every row has
    one leading / trailing space (common exporter output, cheaper to read than to strip)."""
    names = ["lead"] * lead + [f"c{k}" for k in range(columns)] + ["trail"] * trail
    types = {n: (pa.string() if n in ("lead", "trail") else pa.float64()) for n in names}
    return (
        # single-threaded: clips are parsed in parallel by the archive's worker pool
        pacsv.ReadOptions(column_names=names, use_threads=False, block_size=_BLOCK_SIZE),
        pacsv.ParseOptions(delimiter=" ", quote_char=False, escape_char=False, double_quote=False),
        # no null spellings: "NA" or "" must fail, not become a silent NaN
        pacsv.ConvertOptions(column_types=types, null_values=[], strings_can_be_null=False),
    )


def _kernel_table(body: bytes | memoryview, frames: int, columns: int) -> tuple[np.ndarray, int] | None:
    """The compiled per-line parser (``kernels.parse``): the first ``frames`` non-blank rows
    and the count beyond them, or None when a row is bad or the rows need the general path
    (a lone CR inside an LF line, many rows full of numbers past the kernel's conversion)."""
    # imported here: Warp loads only when motion is read, not for hierarchies or writing
    from mocap_archive.kernels.parse import BAD, BLANK, MAX_BYTES, SLOW, parse_lines

    if len(body) >= MAX_BYTES:
        return None
    values, state, starts = parse_lines(body, columns)
    rows = np.flatnonzero(state != BLANK)
    if len(rows) < frames:
        return None
    first = rows[:frames]
    kinds = np.bincount(state[first], minlength=SLOW + 1)
    if kinds[BAD] or kinds[SLOW] > frames // _SLOW_ROWS_SHARE:
        return None
    table = values[:frames] if first[-1] == frames - 1 else values[first]  # a view, unless blank lines
    for r in np.flatnonzero(state[first] == SLOW):  # rare: over 16 such numbers in one row
        line = bytes(body[starts[first[r]] : starts[first[r] + 1]])
        table[r] = [float(tok) for tok in line.split()]
    if kinds[SLOW] and not np.isfinite(table).all():
        return None
    return table, len(rows) - frames


def _fast_table(body: bytes, columns: int) -> np.ndarray | None:
    """Rows of single-space separated numbers to float64 ``(rows, columns)``; None if any row
    does not fit (wrong count, stray spaces, a non-number). Blank lines are skipped."""
    first = _FIRST_ROW.match(body).group(1)  # type: ignore[union-attr]  # always matches
    lead, trail = first.startswith(b" "), first.endswith(b" ")
    read, parse, convert = _csv_options(columns, lead, trail)
    try:
        table = pacsv.read_csv(pa.py_buffer(body), read_options=read, parse_options=parse, convert_options=convert)
    except pa.ArrowException:
        return None
    for pad in [name for name, on in (("lead", lead), ("trail", trail)) if on]:
        if pc.max(pc.binary_length(table.column(pad))).as_py() not in (None, 0):
            return None  # some row held a value where the others have a blank
    out = np.empty((columns, table.num_rows))
    for k in range(columns):  # one copy per column, not per value
        out[k] = table.column(f"c{k}").to_numpy()
    return np.ascontiguousarray(out.T)


def _collapse_spaces(body: bytes) -> bytes:
    """Tabs and space runs to single spaces, none at line ends: the form the fast path takes."""
    body = body.replace(b"\t", b" ")
    while b"  " in body:
        body = body.replace(b"  ", b" ")
    return body.replace(b" \n", b"\n").replace(b"\n ", b"\n").strip(b" ")


def _parse_motion(
    body: bytes | memoryview, frames: int, columns: int, path: str | Path | None, first_line: int
) -> tuple[np.ndarray, int]:
    """The first ``frames`` non-blank rows as float64 and the count of rows beyond them."""
    fast = _kernel_table(body, frames, columns)
    if fast is not None:
        return fast
    body = bytes(body)
    table = _fast_table(body, columns)
    if table is not None and table.shape[0] >= frames and np.isfinite(table[:frames]).all():
        return table[:frames], table.shape[0] - frames

    body = _lf(body)
    clean = _collapse_spaces(body)  # keeps every newline, so line numbers still hold
    codes = np.frombuffer(clean, dtype=np.uint8)
    newlines = np.flatnonzero(codes == 10)
    starts = np.concatenate([[0], newlines + 1])
    ends = np.concatenate([newlines, [len(clean)]])
    rows = np.flatnonzero(ends > starts)  # line indices of non-blank rows
    if len(rows) < frames:
        at = first_line + (int(rows[-1]) + 1 if len(rows) else 0)
        raise BVHParseError(path, at, f"{len(rows)} motion rows, {frames} declared")
    table = _fast_table(clean[: ends[rows[frames - 1]]], columns)
    if table is None or table.shape[0] != frames or not np.isfinite(table).all():
        _locate_motion_error(body, frames, columns, path, first_line)
    return table, len(rows) - frames


def _locate_motion_error(
    body: bytes, frames: int, columns: int, path: str | Path | None, first_line: int
) -> NoReturn:
    """Slow path, run only after the fast one failed: raise for the first bad row."""
    seen = 0
    for index, raw in enumerate(body.split(b"\n")):
        tokens = raw.replace(b"\t", b" ").split(b" ")
        tokens = [t for t in tokens if t]
        if not tokens:
            continue
        line = first_line + index
        if len(tokens) != columns:
            raise BVHParseError(path, line, f"motion row has {len(tokens)} values, expected {columns}")
        for tok in tokens:
            text = tok.decode("utf-8", "replace")
            if not _NUMBER.fullmatch(text):
                if text.lower().lstrip("+-") in ("nan", "inf", "infinity"):
                    raise BVHParseError(path, line, f"non-finite value {text!r} (nan/inf not allowed)")
                raise BVHParseError(path, line, f"not a number: {text[:40]!r}")
            if not math.isfinite(float(text)):
                raise BVHParseError(path, line, f"non-finite value {text!r} (overflows float64)")
        seen += 1
        if seen == frames:
            break
    raise BVHParseError(path, None, "motion data could not be parsed")


# ----------------------------------------------------------------------------------- writing


def write_bvh(clip: Clip, dest: str | Path | None, *, precision: int | None = None) -> str | None:
    """Write ``clip`` as BVH to ``dest`` (LF endings), or return the text when ``dest`` is None.

    ``precision=None`` writes each motion value as the shortest decimal that reads back to the
    same float64, bit for bit (Python's ``repr``, ``12`` for ``12.0``, ``-0`` for ``-0.0``); an
    int writes that many significant digits instead.
    """
    if precision is not None and not (isinstance(precision, int) and 1 <= precision <= 17):
        raise SettingsError(f"precision must be an int in 1..17 or None, got {precision!r}")
    motion = np.ascontiguousarray(clip.motion, dtype=np.float64)
    if not np.isfinite(motion).all():
        raise ValueError("motion holds nan or inf, which BVH cannot represent")
    rows = _shortest_rows(motion) if precision is None else _format_rows(motion, f"%.{precision}g")
    text = (
        f"{hierarchy_text(clip.skeleton)}MOTION\nFrames: {clip.num_frames}\n"
        f"Frame Time: {clip.frame_time_text}\n{rows}"
    )
    if dest is None:
        return text
    Path(dest).write_bytes(text.encode("utf-8"))
    return None


def _format_rows(values: np.ndarray, spec: str) -> str:
    """One ``%`` call for the whole matrix: the formatting loop runs in C, not per value in Python."""
    frames, columns = values.shape
    row = " ".join([spec] * columns) + "\n"
    return (row * frames) % tuple(values.ravel().tolist())


def _shortest_rows(motion: np.ndarray) -> str:
    """Rows of shortest round-trip decimals: ``repr`` per value (about 2x faster than ``%.17g``
    and its digit search), then ``.0`` endings dropped."""
    text = _format_rows(motion, "%r")
    return text.replace(".0 ", " ").replace(".0\n", "\n")


def hierarchy_text(skeleton: Skeleton) -> str:
    """The HIERARCHY section for ``skeleton`` (tab-indented, LF, ends with a newline).

    Offsets are written with ``repr`` digits, so :func:`read_hierarchy` gives back a skeleton
    with the same fingerprint. Raises ValueError for skeletons BVH cannot express (joints not
    in depth-first order, names with stray whitespace or braces, End Sites with channels).
    """
    _check_writable(skeleton)
    lines = ["HIERARCHY"]
    closing: list[tuple[int, int]] = []  # (joint, depth) whose '}' is still due
    for j in range(skeleton.num_joints):
        depth = int(skeleton.depth[j])
        while closing and closing[-1][1] >= depth:
            lines.append("\t" * closing.pop()[1] + "}")
        pad = "\t" * depth
        if skeleton.end_site[j]:
            lines.append(f"{pad}{END_SITE}")
        else:
            lines.append(f"{pad}{'ROOT' if skeleton.parents[j] < 0 else 'JOINT'} {skeleton.names[j]}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}\tOFFSET {' '.join(_exact_number(v) for v in skeleton.offsets[j])}")
        if not skeleton.end_site[j]:
            chans = skeleton.channels[j]
            lines.append(f"{pad}\tCHANNELS {len(chans)}{''.join(' ' + c for c in chans)}")
        closing.append((j, depth))
    while closing:
        lines.append("\t" * closing.pop()[1] + "}")
    return "\n".join(lines) + "\n"


def _exact_number(value: float) -> str:
    """Shortest text that reads back to the same float64 (``repr``), without a bare ``.0``."""
    text = repr(float(value))
    if not math.isfinite(float(value)):
        raise ValueError(f"offset {text} cannot be written to BVH")
    return text[:-2] if text.endswith(".0") else text


def _check_writable(skeleton: Skeleton) -> None:
    order: list[int] = []
    todo = [int(r) for r in reversed(skeleton.roots)]
    while todo:
        j = todo.pop()
        order.append(j)
        todo.extend(reversed(skeleton.children[j]))
    if order != list(range(skeleton.num_joints)):
        raise ValueError("joints are not in depth-first file order, so BVH cannot keep their columns")
    for j, name in enumerate(skeleton.names):
        parent = int(skeleton.parents[j])
        if skeleton.end_site[j]:
            if parent < 0 or skeleton.channels[j] or skeleton.children[j]:
                raise ValueError(f"End Site {name!r} needs a parent and no channels or children")
            if name != f"{skeleton.names[parent]}/{END_SITE}":
                raise ValueError(f"End Site {name!r} must be named '<parent>/{END_SITE}'")
        elif not name or name != " ".join(name.split()) or "{" in name or "}" in name:
            raise ValueError(f"joint name {name!r} would not read back from BVH")
