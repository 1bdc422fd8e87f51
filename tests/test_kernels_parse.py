"""The MOTION line kernel against its Python-``float`` reference, bit for bit."""

from __future__ import annotations

import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocap_archive.kernels.parse import BAD, BLANK, OK, SLOW, parse_lines, parse_lines_numpy


def _agree(body: bytes, columns: int) -> tuple[np.ndarray, np.ndarray]:
    """Kernel and reference give the same states (SLOW aside, which the reference has not) and
    the same bits wherever the kernel converted a line; returns the kernel's output."""
    out, state, starts = parse_lines(body, columns)
    ref, ref_state, ref_starts = parse_lines_numpy(body, columns)
    assert np.array_equal(starts, ref_starts)
    fast = state != SLOW
    assert np.array_equal(state[fast], ref_state[fast])
    assert (ref_state[~fast] == OK).all()  # SLOW lines hold valid numbers
    ok = state == OK
    assert np.array_equal(out[ok].view(np.int64), ref[ok].view(np.int64))
    return out, state


def _random_number(rng: random.Random) -> str:
    """Numbers as exporters write them, and the awkward ones: tiny noise, 17 digits (repr),
    long fractions, leading zeros, bare points, explicit signs."""
    kind = rng.random()
    if kind < 0.3:
        return f"{rng.uniform(-1000, 1000):.{rng.randint(0, 8)}f}"
    if kind < 0.5:
        return f"{rng.gauss(0, 1) * 10 ** rng.randint(-30, 25):.{rng.randint(0, 9)}e}"
    if kind < 0.65:
        return repr(rng.gauss(0, 1) * 10 ** rng.randint(-25, 20))
    if kind < 0.8:
        return str(rng.randint(-(10**18), 10**18)) + rng.choice(["", ".", ".5", "e-3", "e2", "E+1"])
    if kind < 0.9:
        return f"{rng.random():.{rng.randint(15, 21)}f}"
    return rng.choice(["0", "-0", "+0.0", "-0.000", "1.", ".5", "+3", "00012.50", "0.0000000000000000000012", "-.0e5"])


def test_random_numbers_convert_exactly() -> None:
    rng = random.Random(7)
    columns = 7
    lines = [" ".join(_random_number(rng) for _ in range(columns)) for _ in range(4000)]
    body = ("\n".join(lines) + "\n").encode()
    _, state = _agree(body, columns)
    assert (state == OK).mean() > 0.05  # the fast path really ran
    tokens = [_random_number(rng) for _ in range(20000)]  # one per line: a SLOW one spoils no other
    out, state = _agree(("\n".join(tokens) + "\n").encode(), 1)
    assert (state == OK).mean() > 0.7


def test_long_division_path_is_exact() -> None:
    """Values past Clinger's fast path that the kernel still converts: mantissas over 2**53
    (17-digit repr output) and powers of ten down to 1e-27 (BVH float noise such as 3.88e-19)."""
    rng = np.random.default_rng(3)
    tiny = [f"{m:.5f}e-{k}" for m, k in zip(rng.uniform(-9.9, 9.9, 3000), rng.integers(16, 22, 3000))]
    long = [repr(float(v)) for v in rng.normal(size=3000)]
    tokens = tiny + long
    out, state = _agree(("\n".join(tokens) + "\n").encode(), 1)
    assert (state == OK).all()
    assert np.array_equal(out[:, 0], [float(t) for t in tokens])


def test_negative_zero_keeps_its_sign() -> None:
    out, state = _agree(b"-0 -0.0 0 -0e5\n", 4)
    assert (state == OK).all() and list(np.signbit(out[0])) == [True, True, False, True]


@pytest.mark.parametrize(
    ("body", "states"),
    [
        (b"1 2\r\n3 4\r\n", [OK, OK]),  # CRLF
        (b"\t1  2 \n\n 3\t4", [OK, BLANK, OK]),  # tabs, runs of spaces, no final newline
        (b"1 2\n3\n", [OK, BAD]),  # short row
        (b"1 2 3\n", [BAD]),  # long row
        (b"1 x\n", [BAD]),
        (b"1 2.3.4\n", [BAD]),
        (b"- 1\n", [BAD]),
        (b". 1\n", [BAD]),
        (b"1e 1\n", [BAD]),
        (b"1 nan\n", [BAD]),
        (b"1 1e-40\n", [OK]),  # past the kernel's conversion: float() after the launch
        (b"1 1e400\n", [SLOW]),  # float() makes it inf: the caller refuses it
        (b"1 2\r3 4\r", [OK, OK]),  # CR alone ends lines where there is no LF
        (b"1\r2\n", [BAD]),  # a lone CR among LF lines is a line break: not one row of two
    ],
)
def test_line_states(body: bytes, states: list[int]) -> None:
    _, state = _agree(body, 2)
    assert list(state) == states


def test_a_line_of_many_unconvertible_numbers_is_slow() -> None:
    """Up to 16 numbers a line past the exact conversion are patched with float(); more make
    the whole line SLOW, and the caller converts it."""
    few = " ".join(["1e-40"] * 16 + ["1"] * 4).encode() + b"\n"
    many = " ".join(["1e-40"] * 17 + ["1"] * 3).encode() + b"\n"
    out, state = _agree(few + many, 20)
    assert list(state) == [OK, SLOW] and out[0, 0] == 1e-40


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=3, max_size=3),
        min_size=1,
        max_size=20,
    ),
    st.sampled_from(["{!r}", "{:.6g}", "{:.3f}", "{:.8e}"]),
    st.sampled_from([b"\n", b"\r\n"]),
)
def test_formatted_floats(rows: list[list[float]], fmt: str, newline: bytes) -> None:
    body = newline.join(" ".join(fmt.format(v) for v in row).encode() for row in rows) + newline
    _agree(body, 3)


def test_kernel_and_general_path_agree_on_mutated_blocks(monkeypatch: pytest.MonkeyPatch) -> None:
    """Differential check of the reader's two MOTION paths: on blocks with random bytes put in,
    taken out or changed, whatever the kernel path accepts the general (pyarrow, universal
    newlines) path accepts too, with the same values and extra-row count. (What the kernel
    passes on, the reader hands to the general path anyway.)"""
    import mocap_archive.bvh as bvh
    from mocap_archive.errors import BVHParseError
    from mocap_archive.synthetic import synthetic_humanoid

    clip = synthetic_humanoid(seed=3, frames=12, fps=30.0)
    text = bvh.write_bvh(clip, None).encode()
    body0 = text[text.index(b"\n", text.index(b"Frame Time")) + 1 :]
    frames, columns = clip.num_frames, clip.skeleton.num_channels
    kernel = bvh._kernel_table

    def general(body: bytes) -> tuple[np.ndarray, int] | None:
        with monkeypatch.context() as m:
            m.setattr(bvh, "_kernel_table", lambda *args: None)
            try:
                return bvh._parse_motion(body, frames, columns, "mutated.bvh", 1)
            except BVHParseError:
                return None

    rng = random.Random(5)
    alphabet = list(b"0123456789.eE+- \t\r\nx") + [0, 200]
    accepted = 0
    for _ in range(300):
        body = bytearray(body0)
        for _ in range(rng.randint(1, 3)):
            k = rng.randrange(len(body))
            op = rng.random()
            if op < 0.4:
                body[k:k] = bytes([rng.choice(alphabet)])
            elif op < 0.8:
                del body[k]
            else:
                body[k] = rng.choice(alphabet)
        fast, slow = kernel(bytes(body), frames, columns), general(bytes(body))
        if fast is not None:
            accepted += 1
            assert slow is not None and fast[1] == slow[1] and fast[0].tobytes() == slow[0].tobytes()
    assert accepted > 30  # the mutations leave enough valid blocks to compare
