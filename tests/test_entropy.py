"""Entropy coders: exact round trips, deterministic bytes, damage detection, size vs H0."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocap_archive.codec import entropy
from mocap_archive.codec.entropy import (
    CODER_IDS,
    RansStreamCoder,
    ZstdStreamCoder,
    coder_from_id,
    entropy_bits,
    get_coder,
    per_stream_entropy_bits,
)
from mocap_archive.errors import CorruptClipError, SettingsError

try:
    import constriction  # noqa: F401

    CODERS = ["zstd", "rans", "ctx"]
except ImportError:
    CODERS = ["zstd", "ctx"]

I64 = np.iinfo(np.int64)

_value = st.one_of(
    st.integers(-3, 3),
    st.integers(-300, 300),
    st.sampled_from([2**40, -(2**40), I64.max, I64.min, 254, 255, 256, -128, 127]),
    st.integers(I64.min, I64.max),
)
_stream = st.one_of(
    st.lists(_value, max_size=60),
    st.builds(lambda v, n: [v] * n, _value, st.integers(0, 300)),  # constant runs
)
_streams = st.lists(_stream, max_size=8)


def _laplace(rng: np.random.Generator, n: int, length: int, lo: float, hi: float) -> list[np.ndarray]:
    scales = np.exp(rng.uniform(np.log(lo), np.log(hi), n))
    return [np.round(rng.laplace(0.0, b, length)).astype(np.int64) for b in scales]


def _roundtrip(coder: entropy.StreamCoder, streams: list[np.ndarray]) -> bytes:
    data = coder.encode(streams)
    out = coder.decode(data, [s.size for s in streams])
    assert len(out) == len(streams)
    for a, b in zip(out, streams):
        assert a.dtype == np.int64
        np.testing.assert_array_equal(a, b)
    return data


@pytest.fixture(scope="module", params=CODERS)
def coder(request: pytest.FixtureRequest) -> entropy.StreamCoder:
    return get_coder(request.param)


@settings(max_examples=150, deadline=None)
@given(_streams)
def test_roundtrip_random(streams: list[list[int]]) -> None:
    arrs = [np.array(s, np.int64) for s in streams]
    for name in CODERS:
        _roundtrip(get_coder(name), arrs)


@pytest.mark.parametrize(
    "streams",
    [
        [],
        [np.zeros(0, np.int64)],
        [np.zeros(0, np.int64), np.zeros(5, np.int64), np.zeros(0, np.int64)],
        [np.array([7])],
        [np.zeros(10_000, np.int64)] * 3,
        [np.array([I64.min, I64.max, 0, -1, 2**40, -(2**40)])],
        [np.full(5000, 2**40, np.int64), np.full(5000, -(2**40), np.int64)],
    ],
)
def test_roundtrip_edge_cases(coder: entropy.StreamCoder, streams: list[np.ndarray]) -> None:
    _roundtrip(coder, streams)


def test_accepts_other_integer_dtypes(coder: entropy.StreamCoder) -> None:
    s = [np.array([1, -2, 3], np.int16), np.array([4, 5], np.uint8)]
    out = coder.decode(coder.encode(s), [3, 2])
    assert [o.tolist() for o in out] == [[1, -2, 3], [4, 5]]


def test_rejects_non_integer(coder: entropy.StreamCoder) -> None:
    with pytest.raises(SettingsError):
        coder.encode([np.array([0.5])])


def test_deterministic_bytes(coder: entropy.StreamCoder) -> None:
    streams = _laplace(np.random.default_rng(3), 30, 500, 0.1, 20)
    fresh = get_coder(coder.name)
    assert coder.encode(streams) == coder.encode(streams) == fresh.encode(streams)


def _damaged(data: bytes) -> list[bytes]:
    rng = np.random.default_rng(5)
    cases = [data[:k] for k in range(len(data)) if k < 40 or k % 37 == 0]
    cases += [data + b"\x00", data + data[-3:]]
    for _ in range(200):
        b = bytearray(data)
        b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
        cases.append(bytes(b))
    return cases


def test_damaged_bytes_raise_corrupt_or_decode_to_right_lengths(coder: entropy.StreamCoder) -> None:
    """Damage never escapes as a foreign exception; truncation and trailing bytes are caught.

    A bit flip inside the rANS body may decode to other values (no checksum at this layer:
    the container's checksum catches that), but never to wrong lengths.
    """
    streams = _laplace(np.random.default_rng(4), 12, 300, 0.3, 5) + [np.array([2**40, -5, I64.min])]
    lengths = [s.size for s in streams]
    data = coder.encode(streams)
    for bad in _damaged(data):
        if len(bad) != len(data):
            with pytest.raises(CorruptClipError):
                coder.decode(bad, lengths)
            continue
        try:
            out = coder.decode(bad, lengths)
        except CorruptClipError:
            continue
        assert [o.size for o in out] == lengths


def test_wrong_lengths_raise_corrupt(coder: entropy.StreamCoder) -> None:
    streams = _laplace(np.random.default_rng(6), 5, 200, 0.5, 3)
    data = coder.encode(streams)
    with pytest.raises(CorruptClipError):
        coder.decode(data, [200] * 4 + [201])
    with pytest.raises(CorruptClipError):
        coder.decode(b"", [200] * 5)


def test_zstd_size_near_h0() -> None:
    streams = _laplace(np.random.default_rng(7), 20, 2000, 1.0, 1.0)
    bits = 8 * len(ZstdStreamCoder().encode(streams))
    assert bits <= 1.25 * per_stream_entropy_bits(streams)


@pytest.mark.parametrize("level", [3, 12, 17, 18, 19, 22])
def test_zstd_parameters_depart_from_the_level_only_in_matches_of_small_values(level: int) -> None:
    import zstandard

    stock = zstandard.ZstdCompressionParameters.from_level(level)
    fmt = zstandard.FORMAT_ZSTD1_MAGICLESS
    large = entropy.compression_parameters(level, fmt)
    small = entropy.compression_parameters(level, fmt, small_values=True)
    for p in (large, small):
        assert (p.strategy, p.window_log, p.target_length) == (stock.strategy, stock.window_log, stock.target_length)
    assert (large.min_match, large.search_log) == (stock.min_match, stock.search_log)
    assert small.min_match == max(4, stock.min_match)
    assert small.search_log == (min(4, stock.search_log) if stock.min_match < 4 else stock.search_log)
    # the frames are plain (magicless) zstd: any zstd decompressor reads them
    data = np.random.default_rng(level).laplace(0, 3, 20000).astype(np.int8).tobytes() * 2
    frame = zstandard.ZstdCompressor(compression_params=small).compress(data)
    assert zstandard.ZstdDecompressor(format=fmt).decompress(frame) == data


@pytest.mark.skipif("rans" not in CODERS, reason="constriction not installed")
def test_rans_size_near_h0() -> None:
    streams = _laplace(np.random.default_rng(7), 20, 2000, 1.0, 1.0)
    bits = 8 * len(RansStreamCoder().encode(streams))
    assert bits <= 1.05 * per_stream_entropy_bits(streams)


def test_entropy_functions() -> None:
    a, b = np.array([0, 0, 1, 1]), np.array([5, 5, 5, 5])
    assert entropy_bits([a, b]) == pytest.approx(8 * (-(0.25 * np.log2(0.25)) * 2 - 0.5 * np.log2(0.5)))
    assert per_stream_entropy_bits([a, b]) == pytest.approx(4.0)
    assert entropy_bits([]) == per_stream_entropy_bits([np.zeros(0, np.int64)]) == 0.0


def test_registry_and_ids() -> None:
    assert CODER_IDS == {"zstd1": 1, "rans": 2, "ctx1": 3, "ctx": 4, "zstd": 5}  # format constants: never renumber
    assert isinstance(get_coder(), ZstdStreamCoder)
    assert get_coder("zstd", level=3).level == 3
    assert coder_from_id(5).name == "zstd" and coder_from_id(1).name == "zstd1"
    assert coder_from_id(3).name == "ctx1" and coder_from_id(4).name == "ctx"
    with pytest.raises(SettingsError):
        get_coder("lzma")
    with pytest.raises(SettingsError):
        get_coder("zstd", level=0)
    with pytest.raises(CorruptClipError):
        coder_from_id(0)
    s = [np.arange(-5, 5)]
    assert entropy.decode(entropy.encode(s), [10])[0].tolist() == list(range(-5, 5))


@pytest.mark.parametrize("view", ["rows", "offset", "transposed", "partial"])
def test_decode_into_fills_the_callers_buffer(coder: entropy.StreamCoder, view: str) -> None:
    """``decode_into`` (the decoder's entropy stage) writes each stream's first ``out.shape[1]``
    values into its row of any int64 view: rows of a buffer, rows after a first column (the
    decoder's residual rows), a transposed (frame-major) view, or fewer columns."""
    streams = _laplace(np.random.default_rng(8), 9, 120, 0.2, 30)
    streams[3][:] = 0
    streams[5][::17] = 2**40
    data = coder.encode(streams)
    want = np.stack(streams)
    buf = np.full((9, 121), -7, np.int64)
    if view == "rows":
        out = buf[:, :120]
    elif view == "offset":
        out = buf[:, 1:]
    elif view == "transposed":
        out = np.full((120, 9), -7, np.int64).T
    else:
        out, want = buf[:, :50], want[:, :50]
    coder.decode_into(data, out, 120)
    np.testing.assert_array_equal(out, want)
    if view == "offset":
        assert np.all(buf[:, 0] == -7)  # nothing written outside the view


def test_ctx_decode_many_isolates_damaged_payloads() -> None:
    """The ctx coder's batched decode (one launch for many clips' lanes) puts every payload's
    streams where asked and names only the damaged payloads."""
    import warp as wp

    coder = get_coder("ctx")
    rng = np.random.default_rng(10)
    clips = [_laplace(rng, k, n, 0.3, 8) for k, n in ((4, 300), (7, 50), (2, 9000))]
    payloads = [coder.encode(c) for c in clips]
    bad = bytearray(payloads[1])
    bad[2] ^= 0xFF  # inside the first lane's rANS state
    payloads[1] = bytes(bad)
    starts = [0, 10_000, 20_000]
    target = wp.zeros(40_000, dtype=wp.int64)
    errors = coder.decode_many(payloads, [len(c) for c in clips], [c[0].size for c in clips], starts,
                               [c[0].size + 3 for c in clips], target)
    assert errors[0] is None and errors[2] is None and "does not decode" in errors[1]
    got = target.numpy()
    for k in (0, 2):
        for i, s in enumerate(clips[k]):
            at = starts[k] + i * (s.size + 3)
            np.testing.assert_array_equal(got[at : at + s.size], s)
    assert coder.decode_many([b"\x05"], [1], [10], [0], [10], target)[0] == "ctx payload holds 1 bytes, its lane table says 6"


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 40), st.lists(_value, min_size=0, max_size=6), st.integers(0, 2**32))
def test_a_block_codes_as_its_columns(length: int, spikes: list[int], seed: int) -> None:
    """encode_columns (the encoder's call: one frame-major residual block) writes the bytes
    of the streams one by one: zstd's one-pass form against its per-stream form, the other
    coders' column views against encode."""
    rng = np.random.default_rng(seed)
    block = np.round(rng.laplace(0, rng.uniform(0.1, 30), (length, 7))).astype(np.int64)
    for k, v in enumerate(spikes):  # escapes and extremes at random places
        if length:
            block[rng.integers(length), k % 7] = v
    columns = [block[:, i].copy() for i in range(block.shape[1])]
    zstd = ZstdStreamCoder()
    assert zstd.encode_columns(block) == zstd._encode_streams(columns)
    for name in CODERS:
        c = get_coder(name)
        assert c.encode_columns(block) == c.encode(columns)
