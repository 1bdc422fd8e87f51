"""BVH MOTION rows to float64, one thread per line: the reader's fast path.

numpy finds the line breaks (a few GB/s); the kernel then converts each line's numbers in
compiled code, which on one CPU core outruns the best library CSV readers (about 230 MB/s on
these rows, ``../shared/reference/measured-facts.md``). Threads are independent, but the
launch stays on the CPU: the text is in host memory, and parsing does not limit a pack.

Lines hold numbers ``[+-]digits[.digits][e[+-]digits]`` separated by spaces, tabs or a CR (so
CRLF and CR-only files work). The digits are scanned by a native snippet (``wp.func_native``):
Warp's own array indexing (negative-index wrap, strides) costs several instructions a byte,
and the pure-Warp scanner ran at about half the speed.

Every number converts exactly, to the bits of Python's ``float``:
- Clinger's fast path: a mantissa of at most 2**53 and a power of ten within 1e+-22 are both
  exact doubles, so one IEEE multiply or divide rounds correctly;
- mantissas past 2**53 (17-digit output) or powers down to 1e-27 (float noise such as
  3.88e-19, two in every CMU row): a long division by 5**k in uint64, rounded half to even;
- anything else (1e-31 noise, 20 significant digits) is converted by ``float`` after the
  launch, up to 16 a line; a line with more is SLOW, left to the caller.

``parse_lines_numpy`` is the reference: Python's ``float`` on the split tokens.
"""

from __future__ import annotations

import re
import string

import numpy as np
import warp as wp

__all__ = ["OK", "BLANK", "BAD", "SLOW", "MAX_BYTES", "parse_lines_kernel", "line_starts", "parse_lines", "parse_lines_numpy"]

# per-line states
OK, BLANK, BAD, SLOW = 0, 1, 2, 3
MAX_BYTES = 2**31 - 1  # offsets are int32
_PATCHES = 16  # numbers per line the kernel may leave to float() before the line is SLOW

_EXACT_MANTISSA = wp.constant(wp.int64(2**53))  # every integer up to it is a double
_NUMBER = re.compile(rb"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")  # what the kernel takes
_POW10 = np.array([10.0**k for k in range(23)], dtype=np.float64)  # all exact doubles
_MAX_FIVE = wp.constant(27)  # 5**27 < 2**63: the long division's divisor fits a uint64
_QUOTIENT_TOP = wp.constant(wp.uint64(2**54))  # the division stops with 55 quotient bits
_POW5 = np.array([5**k for k in range(28)], dtype=np.uint64)
_POW2_AT = wp.constant(8)  # _POW2[_POW2_AT + k] = 2**-k, from 2**8 down to 2**-191
_POW2 = np.array([2.0 ** (8 - j) for j in range(200)], dtype=np.float64)  # exact, all normal


@wp.func
def _is_separator(c: int) -> bool:
    return c == 32 or c == 9 or c == 13 or c == 10


_scan = wp.types.vector(length=4, dtype=wp.int64)  # (end, mantissa, power of ten, flags)
_NEGATIVE, _MALFORMED, _LONG = 1, 2, 4  # flags

# one number, scanned with raw pointers (see the module docstring)
_SCAN_NUMBER = string.Template("""
    const unsigned char* s = text.data;
    int k = i;
    long long flags = 0;
    if (s[k] == '-' || s[k] == '+') { flags |= (s[k] == '-') * $NEGATIVE; ++k; }
    const int first = k;
    unsigned long long m = 0;
    while ((unsigned)(s[k] - '0') < 10u) { m = m * 10u + (unsigned)(s[k] - '0'); ++k; }
    int digits = k - first;
    long long scale = 0;
    if (s[k] == '.') {
        const int point = ++k;
        while ((unsigned)(s[k] - '0') < 10u) { m = m * 10u + (unsigned)(s[k] - '0'); ++k; }
        scale = point - k;
        digits += k - point;
    }
    if (digits == 0) flags |= $MALFORMED;
    if ((s[k] | 0x20) == 'e' && digits) {
        ++k;
        long long sign = 1;
        if (s[k] == '-' || s[k] == '+') { sign = (s[k] == '-') ? -1 : 1; ++k; }
        const int e0 = k;
        long long e = 0;
        while ((unsigned)(s[k] - '0') < 10u) { if (e < 100000) e = e * 10 + (s[k] - '0'); ++k; }
        if (k == e0) flags |= $MALFORMED;
        scale += sign * e;
    }
    const unsigned c = s[k];
    if (!(c == ' ' || c == '\\t' || c == '\\r' || c == '\\n' || k == end)) flags |= $MALFORMED;
    if (digits > 18) {  /* leading zeros leave m at 0: only significant digits overflow it */
        int zeros = 0;
        for (int p = first; s[p] == '0' || s[p] == '.'; ++p) zeros += (s[p] == '0');
        if (digits - zeros > 18) flags |= $LONG;
    }
    return wp::vec_t<4, wp::int64>(k, (long long)m, scale, flags);
""").substitute(NEGATIVE=_NEGATIVE, MALFORMED=_MALFORMED, LONG=_LONG)


@wp.func_native(_SCAN_NUMBER)
def _scan_number(text: wp.array(dtype=wp.uint8), i: int, end: int) -> _scan:
    """The number at ``i`` (``[+-]digits[.digits][e[+-]digits]``, then a separator or ``end``):
    (offset after it, decimal mantissa, its power of ten, flags)."""
    ...


@wp.func
def _divide_by_ten_power(
    mantissa: wp.int64, k: int, pow5: wp.array(dtype=wp.uint64), pow2: wp.array(dtype=wp.float64)
) -> wp.float64:
    """``mantissa / 10**k``, correctly rounded, where ``10**k`` is no double (k up to 27) or the
    mantissa is past 2**53: long division by ``5**k`` (an exact uint64) to 55 quotient bits,
    round half to even with the remainder as sticky bit, then an exact scale by a power of two.
    About a hundred simple steps: fine for the few numbers (tiny noise values) that need it."""
    n = pow5[k]
    r = wp.uint64(mantissa)
    q = r / n
    r = r - q * n
    shift = int(0)
    while q < _QUOTIENT_TOP:  # r < n < 2**63, so 2r cannot overflow
        r = r + r
        q = q + q
        shift += 1
        if r >= n:
            r = r - n
            q = q + wp.uint64(1)
    while q >= _QUOTIENT_TOP + _QUOTIENT_TOP:  # an integer part past 55 bits: drop bits into sticky
        r = r | (q & wp.uint64(1))
        q = q >> wp.uint64(1)
        shift -= 1
    half = (q >> wp.uint64(1)) & wp.uint64(1)
    below = (q & wp.uint64(1)) | wp.where(r != wp.uint64(0), wp.uint64(1), wp.uint64(0))
    q = q >> wp.uint64(2)
    if half != wp.uint64(0) and (below != wp.uint64(0) or (q & wp.uint64(1)) != wp.uint64(0)):
        q = q + wp.uint64(1)
    return wp.float64(q) * pow2[_POW2_AT + shift - 2 + k]  # times 2**-(shift - 2) / 2**k: exact


@wp.kernel
def parse_lines_kernel(
    text: wp.array(dtype=wp.uint8),
    starts: wp.array(dtype=wp.int32),
    columns: int,
    pow10: wp.array(dtype=wp.float64),
    pow5: wp.array(dtype=wp.uint64),
    pow2: wp.array(dtype=wp.float64),
    out: wp.array2d(dtype=wp.float64),
    state: wp.array(dtype=wp.int8),
    patches: wp.array3d(dtype=wp.int32),
    patch_count: wp.array(dtype=wp.int8),
):
    """Thread t converts line t, bytes ``[starts[t], starts[t + 1])``, into ``out[t]``. The byte
    after every number must be readable: a line break, or a 0 the caller appended. Numbers it
    cannot convert go to ``patches[t]`` as (start, end, column), up to its length; past that
    the line is SLOW."""
    t = wp.tid()
    i = int(starts[t])
    end = int(starts[t + 1])
    col = int(0)
    s = int(OK)
    patched = int(0)
    while i < end:
        c = int(text[i])
        if c == 13 and i + 1 < end and int(text[i + 1]) != 10:
            s = BAD  # a CR alone inside a line breaks it (mixed line ends): the caller splits
            break
        if _is_separator(c):
            i += 1
            continue
        if col >= columns:
            s = BAD
            break
        start = i
        number = _scan_number(text, i, end)
        i = int(number[0])
        mantissa = number[1]
        scale = int(number[2])
        flags = number[3]
        if flags & wp.int64(_MALFORMED):
            s = BAD
            break
        ok = (flags & wp.int64(_LONG)) == wp.int64(0)
        if mantissa == wp.int64(0):
            value = wp.float64(0.0)
        elif ok and mantissa <= _EXACT_MANTISSA and scale <= 22 and scale >= -22:
            m = wp.float64(mantissa)
            p = pow10[wp.abs(scale)]
            value = wp.where(scale >= 0, m * p, m / p)
        elif ok and scale < 0 and scale >= -_MAX_FIVE:
            value = _divide_by_ten_power(mantissa, -scale, pow5, pow2)
        else:
            ok = False
            value = wp.float64(0.0)
        if ok:
            # times the sign: unary minus turns -0.0 into 0.0
            out[t, col] = value * wp.where(flags & wp.int64(_NEGATIVE), wp.float64(-1.0), wp.float64(1.0))
        elif patched < patches.shape[1]:
            patches[t, patched, 0] = start
            patches[t, patched, 1] = i
            patches[t, patched, 2] = col
            patched += 1
        else:
            s = SLOW
        col += 1
    if s != BAD:
        if col == 0:
            s = BLANK
        elif col != columns:
            s = BAD
    state[t] = wp.int8(s)
    patch_count[t] = wp.int8(patched)


def line_starts(body: bytes | memoryview) -> np.ndarray:
    """Offsets where each line of ``body`` begins, plus the end: line t is
    ``body[starts[t]:starts[t + 1]]``. Lines end in LF (CRLF included), or in CR alone where
    the block holds no LF (old Mac exporters)."""
    codes = np.frombuffer(body, dtype=np.uint8)
    breaks = np.flatnonzero(codes == 10) + 1
    if not len(breaks):
        breaks = np.flatnonzero(codes == 13) + 1
    tail = [len(body)] if len(body) and (not len(breaks) or breaks[-1] != len(body)) else []
    return np.concatenate([[0], breaks, tail]).astype(np.int32)


def parse_lines(body: bytes | memoryview, columns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every line of ``body`` as (values (lines, columns), state per line, line starts), on the
    CPU. A line's values are meaningful only where its state is OK. The few numbers past the
    kernel's exact conversion are converted here by ``float`` (a line with a non-finite one
    is SLOW); SLOW lines hold valid numbers that need the caller's general conversion."""
    if len(body) >= MAX_BYTES:
        raise ValueError("MOTION block over 2 GiB: the kernel's offsets are int32")
    starts = line_starts(body)
    lines = len(starts) - 1
    text = np.frombuffer(body, dtype=np.uint8)
    if body and body[-1:] not in (b"\n", b"\r", b" ", b"\t"):  # a 0 must end the last number
        text = np.concatenate([text, np.zeros(1, dtype=np.uint8)])
    out = np.empty((lines, columns), dtype=np.float64)
    state = np.empty(lines, dtype=np.int8)
    patches = np.empty((lines, _PATCHES, 3), dtype=np.int32)
    patch_count = np.zeros(lines, dtype=np.int8)
    if lines:
        wp.launch(
            parse_lines_kernel,
            dim=lines,
            inputs=[
                wp.array(text, dtype=wp.uint8, copy=False, device="cpu"),
                wp.array(starts, dtype=wp.int32, copy=False, device="cpu"),
                columns,
                wp.array(_POW10, dtype=wp.float64, copy=False, device="cpu"),
                wp.array(_POW5, dtype=wp.uint64, copy=False, device="cpu"),
                wp.array(_POW2, dtype=wp.float64, copy=False, device="cpu"),
                wp.array(out, dtype=wp.float64, copy=False, device="cpu"),
                wp.array(state, dtype=wp.int8, copy=False, device="cpu"),
                wp.array(patches, dtype=wp.int32, copy=False, device="cpu"),
                wp.array(patch_count, dtype=wp.int8, copy=False, device="cpu"),
            ],
            device="cpu",
        )
    _apply_patches(body, out, state, patches, patch_count)
    return out, state, starts


def _apply_patches(
    body: bytes | memoryview, out: np.ndarray, state: np.ndarray, patches: np.ndarray, patch_count: np.ndarray
) -> None:
    """``float`` for the numbers the kernel left in ``patches`` (noise such as 1.7e-31 in
    Mixamo exports: about one number in a hundred there)."""
    line, slot = np.nonzero(patch_count[:, None] > np.arange(_PATCHES))
    if not len(line):
        return
    view = memoryview(body)  # per-number copies, not one of the whole block
    where = patches[line, slot]
    values = np.array([float(view[a:b].tobytes()) for a, b in where[:, :2].tolist()])
    out[line, where[:, 2]] = values
    state[line[~np.isfinite(values)]] = SLOW


def parse_lines_numpy(body: bytes, columns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference for :func:`parse_lines`: the same lines and states, values by ``float``
    (SLOW lines too: the reference has no fast path to fall out of)."""
    starts = line_starts(body)
    lines = [body[a:b] for a, b in zip(starts[:-1], starts[1:])]
    out = np.zeros((len(lines), columns), dtype=np.float64)
    state = np.full(len(lines), OK, dtype=np.int8)
    for t, line in enumerate(lines):
        content = line.removesuffix(b"\n").removesuffix(b"\r")  # the line end, LF, CRLF or CR
        tokens = content.split()
        if b"\r" in content:
            state[t] = BAD  # a line break of its own, which the caller's general path splits at
        elif not tokens:
            state[t] = BLANK
        elif len(tokens) != columns or not all(_NUMBER.fullmatch(tok) for tok in tokens):
            state[t] = BAD
        else:
            out[t] = [float(tok) for tok in tokens]
    return out, state, starts
