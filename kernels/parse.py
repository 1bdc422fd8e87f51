"""BVH MOTION rows to float64, one thread per line: the reader's fast path.

numpy finds the line breaks (a few GB/s); the kernel then converts each line's numbers in
compiled code, which on one CPU core outruns the best library CSV readers (about 230 MB/s on
these rows, ``../shared/reference/measured-facts.md``), and each thread is independent, so the
same launch runs on CUDA. Lines hold numbers ``[+-]digits[.digits][e[+-]digits]`` separated by
spaces, tabs or a CR (so CRLF works). A number converts exactly (the same bits as Python's
``float``) by Clinger's fast path: a mantissa of at most 2**53 and a power of ten within
1e+-22 are both exact doubles, so one IEEE multiply or divide rounds correctly. A line with a
number outside it (17-digit mantissas, 1e-25 noise) is marked SLOW and left to the caller.

``parse_lines_numpy`` is the reference: Python's ``float`` on the split tokens.
"""

from __future__ import annotations

import re

import numpy as np
import warp as wp

__all__ = ["OK", "BLANK", "BAD", "SLOW", "MAX_BYTES", "parse_lines_kernel", "line_starts", "parse_lines", "parse_lines_numpy"]

# per-line states
OK, BLANK, BAD, SLOW = 0, 1, 2, 3
MAX_BYTES = 2**31 - 1  # offsets are int32

_EXACT_MANTISSA = wp.constant(wp.int64(2**53))  # every integer up to it is a double
_MAX_DIGITS = wp.constant(18)  # an int64 holds any 18-digit mantissa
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


@wp.func
def _significant_digits(text: wp.array(dtype=wp.uint8), start: int, digits: int) -> int:
    """Digits of the number at ``start`` less its leading zeros (a rescan, for long numbers)."""
    i = start
    zeros = int(0)
    while True:
        c = int(text[i])
        if c == 48:
            zeros += 1
        elif c != 43 and c != 45 and c != 46:
            break
        i += 1
    return digits - zeros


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
):
    """Thread t converts line t, bytes ``[starts[t], starts[t + 1])``, into ``out[t]``. The byte
    after every number must be readable: a line break, or a 0 the caller appended."""
    t = wp.tid()
    i = int(starts[t])
    end = int(starts[t + 1])
    col = int(0)
    s = int(OK)
    while i < end:
        c = int(text[i])
        if _is_separator(c):
            i += 1
            continue
        if col >= columns:
            s = BAD
            break
        start = i
        sign = wp.where(c == 45, wp.float64(-1.0), wp.float64(1.0))  # selects, not branches:
        i += wp.where(c == 43 or c == 45, 1, 0)  # signs fall at random, a branch mispredicts
        c = int(text[i])
        # integer part, then fraction: two tight loops
        mantissa = wp.int64(0)
        at = i
        while c >= 48 and c <= 57:
            mantissa = mantissa * wp.int64(10) + wp.int64(c - 48)
            i += 1
            c = int(text[i])
        digits = i - at
        scale = int(0)  # power of ten the mantissa is off by
        if c == 46:
            i += 1
            c = int(text[i])
            at = i
            while c >= 48 and c <= 57:
                mantissa = mantissa * wp.int64(10) + wp.int64(c - 48)
                i += 1
                c = int(text[i])
            scale = at - i
            digits -= scale
        if digits == 0:
            s = BAD
            break
        if c == 101 or c == 69:
            i += 1
            c = int(text[i])
            exp_sign = wp.where(c == 45, -1, 1)
            i += wp.where(c == 43 or c == 45, 1, 0)
            c = int(text[i])
            at = i
            exponent = int(0)
            while c >= 48 and c <= 57:
                exponent = wp.min(exponent * 10 + (c - 48), 100000)
                i += 1
                c = int(text[i])
            if i == at:
                s = BAD
                break
            scale += exp_sign * exponent
        if not (_is_separator(c) or i == end):
            s = BAD
            break
        # leading zeros leave the mantissa 0: past 18 digits, only significant ones overflow
        ok = digits <= _MAX_DIGITS or _significant_digits(text, start, digits) <= _MAX_DIGITS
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
            out[t, col] = value * sign  # times the sign: unary minus turns -0.0 into 0.0
        else:
            s = SLOW
        col += 1
    if s != BAD:
        if col == 0:
            s = BLANK
        elif col != columns:
            s = BAD
    state[t] = wp.int8(s)


def line_starts(body: bytes) -> np.ndarray:
    """Offsets where each LF-terminated line of ``body`` begins, plus the end: line t is
    ``body[starts[t]:starts[t + 1]]``."""
    breaks = np.flatnonzero(np.frombuffer(body, dtype=np.uint8) == 10) + 1
    tail = [len(body)] if body and body[-1:] != b"\n" else []
    return np.concatenate([[0], breaks, tail]).astype(np.int32)


def parse_lines(body: bytes, columns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every line of ``body`` as (values (lines, columns), state per line, line starts), on the
    CPU. A line's values are meaningful only where its state is OK; SLOW lines hold valid
    numbers that need the caller's general conversion."""
    if len(body) >= MAX_BYTES:
        raise ValueError("MOTION block over 2 GiB: the kernel's offsets are int32")
    starts = line_starts(body)
    lines = len(starts) - 1
    text = np.frombuffer(body, dtype=np.uint8)
    if body and body[-1:] not in (b"\n", b"\r", b" ", b"\t"):  # a number ends the block
        text = np.concatenate([text, np.zeros(1, dtype=np.uint8)])
    out = np.empty((lines, columns), dtype=np.float64)
    state = np.empty(lines, dtype=np.int8)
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
            ],
            device="cpu",
        )
    return out, state, starts


def parse_lines_numpy(body: bytes, columns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference for :func:`parse_lines`: the same lines and states, values by ``float``
    (SLOW lines too: the reference has no fast path to fall out of)."""
    starts = line_starts(body)
    lines = [body[a:b] for a, b in zip(starts[:-1], starts[1:])]
    out = np.zeros((len(lines), columns), dtype=np.float64)
    state = np.full(len(lines), OK, dtype=np.int8)
    for t, line in enumerate(lines):
        tokens = line.replace(b"\r", b" ").split()
        if not tokens:
            state[t] = BLANK
        elif len(tokens) != columns or not all(_NUMBER.fullmatch(tok) for tok in tokens):
            state[t] = BAD
        else:
            out[t] = [float(tok) for tok in tokens]
    return out, state, starts
