"""The one LEB128 varint: round trips, the scalar writer, and what the reader refuses."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocap_archive.codec import varint
from mocap_archive.errors import CorruptClipError

uint64s = st.integers(min_value=0, max_value=(1 << 64) - 1)


def _reference(v: int) -> bytes:
    """LEB128 by its definition: 7 bits a byte, low first, the high bit on all but the last."""
    out = []
    while True:
        out.append((v & 0x7F) | (0x80 if v >> 7 else 0))
        v >>= 7
        if not v:
            return bytes(out)


@settings(max_examples=200, deadline=None)
@given(st.lists(uint64s, max_size=40))
def test_arrays_round_trip_and_match_the_definition(values):
    arr = np.array(values, np.uint64)
    data = varint.encode(arr)
    assert data == b"".join(_reference(v) for v in values)
    decoded, used = varint.decode(np.frombuffer(data + b"\x05", np.uint8), len(values), "test")
    assert used == len(data)
    assert decoded.tolist() == values


@given(uint64s)
def test_one_value_writes_what_an_array_of_one_does(v):
    assert varint.encode_uint(v) == varint.encode(np.array([v], np.uint64)) == _reference(v)
    assert varint.read_uint(varint.encode_uint(v), 0, "test") == (v, len(_reference(v)))


@pytest.mark.parametrize("bad", [-1, 1 << 64])
def test_one_value_outside_uint64_is_refused(bad):
    with pytest.raises(ValueError):
        varint.encode_uint(bad)


@given(st.lists(st.integers(min_value=-(1 << 63), max_value=(1 << 63) - 1), max_size=30))
def test_zigzag_round_trips_signed_values(values):
    arr = np.array(values, np.int64)
    assert varint.unzigzag(varint.zigzag(arr)).tolist() == values
    assert np.all(varint.zigzag(np.abs(arr[arr > -(1 << 62)])) % 2 == 0)  # non-negative values map to even codes


@pytest.mark.parametrize("data", [b"\x80", b"\x80\x00", b"\xff" * 10 + b"\x01"])
def test_the_reader_refuses_truncated_and_non_canonical_values(data):
    with pytest.raises(CorruptClipError):
        varint.decode(np.frombuffer(data, np.uint8), 1, "test")
    with pytest.raises(CorruptClipError):
        varint.read_uint(data, 0, "test")
