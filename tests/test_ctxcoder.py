"""The context-modelled coder: kernels == numpy references byte for byte, exact round trips on
random, adversarial and real residuals, damage flags lanes CORRUPT (the wrapper then raises
CorruptClipError: tests/test_entropy.py), and the coder through
``Encoder`` keeps the bound."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from hypothesis import given, settings
from hypothesis import strategies as st

from mocap_archive.codec import CodecSettings, Encoder, decode
from mocap_archive.codec.entropy import CtxStreamCoder, ZstdStreamCoder, per_stream_entropy_bits
from mocap_archive.kernels import ctxcoder as cc
from mocap_archive.kernels.predict import StreamLayout, choose_predictors_numpy
from mocap_archive.metrics import position_errors
from mocap_archive.synthetic import synthetic_humanoid

I64 = np.iinfo(np.int64)
DEVICES = ["cpu"] + (["cuda"] if wp.get_cuda_device_count() > 0 else [])


@pytest.fixture(params=DEVICES)
def device(request: pytest.FixtureRequest, warp_cpu) -> str:
    return request.param


def _layout(lengths, stride_of=None):
    """Start/length/stride of streams laid end to end (stride 1) or frame-major (stride S)."""
    n = np.asarray(lengths, np.int64)
    if stride_of is None:
        return np.cumsum(n) - n, n, np.ones(n.size, np.int64)
    s = len(n)
    return np.arange(s), n, np.full(s, stride_of)


def _kernel_encode(values, start, length, stride, first, device, capacity=None):
    lanes = cc.LaneLayout(StreamLayout(start, length, stride, device), first)
    cap = cc.lane_capacity(lanes.values) if capacity is None else np.asarray(capacity, np.int64)
    off = np.cumsum(cap) - cap
    out = wp.zeros(int(cap.sum()), dtype=wp.uint8, device=device)
    nb, status = cc.encode(
        wp.array(values, dtype=wp.int64, device=device), lanes,
        wp.array(off, dtype=wp.int64, device=device), wp.array(cap, dtype=wp.int64, device=device), out,
    )
    buf, nb, status = out.numpy(), nb.numpy(), status.numpy()
    return [buf[o : o + n].tobytes() if s == cc.OK else b"" for o, n, s in zip(off, nb, status)], status, lanes


def _kernel_decode(lane_bytes, lanes, device, threads=1):
    nb = np.array([len(b) for b in lane_bytes], np.int64)
    data = np.frombuffer(b"".join(lane_bytes) or b"\0", np.uint8)
    values, status = cc.decode(
        wp.array(data, dtype=wp.uint8, device=device),
        wp.array(np.cumsum(nb) - nb, dtype=wp.int64, device=device), wp.array(nb, dtype=wp.int64, device=device), lanes,
        threads=threads,
    )
    return values.numpy(), status.numpy()


def _mixed_streams(rng: np.random.Generator) -> list[np.ndarray]:
    """Laplace streams of many scales, runs of zeros, huge values, int64 extremes, lengths 0/1."""
    out = [np.round(rng.laplace(0, b, n)).astype(np.int64) for b, n in [(0.3, 400), (2, 250), (40, 90), (0.02, 300), (1, 1)]]
    out += [np.zeros(0, np.int64), np.zeros(120, np.int64), np.full(30, -(2**40), np.int64)]
    out.append(np.array([I64.min, I64.max, 0, -1, 1, I64.min, I64.min, I64.max, 2**62, -(2**62) - 1], np.int64))
    out.append(rng.integers(I64.min, I64.max, 50, dtype=np.int64, endpoint=True))
    return out


@pytest.mark.parametrize("target", [1, 300, 1 << 20])
def test_kernel_bytes_equal_numpy_and_round_trip(device, target):
    streams = _mixed_streams(np.random.default_rng(1))
    lengths = [s.size for s in streams]
    start, length, stride = _layout(lengths)
    flat = np.concatenate(streams)
    first = cc.group_lanes(lengths, target)
    ref, ref_status = cc.encode_numpy(flat, start, length, stride, first)
    got, status, lanes = _kernel_encode(flat, start, length, stride, first, device)
    assert np.all(ref_status == cc.OK) and np.all(status == cc.OK)
    assert got == ref
    for threads in (1, 3):  # the CPU decodes lanes two at a time, on several threads
        values, dstatus = _kernel_decode(got, lanes, device, threads)
        assert np.all(dstatus == cc.OK)
        np.testing.assert_array_equal(values, flat)
    nb = np.array([len(b) for b in ref], np.int64)
    np_values, np_status = cc.decode_numpy(
        np.frombuffer(b"".join(ref), np.uint8), np.cumsum(nb) - nb, nb, start, length, stride, first, flat.size
    )
    assert np.all(np_status == cc.OK)
    np.testing.assert_array_equal(np_values, flat)


def test_strided_frame_major_layout(device):
    """Residuals laid out (F, S) frame-major, as the device pipeline holds them."""
    rng = np.random.default_rng(2)
    q = np.cumsum(np.round(rng.laplace(0, 3, (400, 7))), axis=0).astype(np.int64)
    _, residuals = choose_predictors_numpy(q)
    frames, streams = residuals.shape
    start, length, stride = _layout([frames] * streams, stride_of=streams)
    first = cc.group_lanes(length, 1000)
    flat = residuals.ravel()
    ref, _ = cc.encode_numpy(flat, start, length, stride, first)
    got, status, lanes = _kernel_encode(flat, start, length, stride, first, device)
    assert got == ref and np.all(status == cc.OK)
    values, dstatus = _kernel_decode(got, lanes, device)
    assert np.all(dstatus == cc.OK)
    np.testing.assert_array_equal(values.reshape(frames, streams), residuals)
    # the same streams laid end to end code to the same bytes: the layout is only addressing
    s2, l2, d2 = _layout([frames] * streams)
    assert cc.encode_numpy(residuals.T.ravel(), s2, l2, d2, first)[0] == ref


def test_overflow_is_reported_not_written(device):
    rng = np.random.default_rng(3)
    streams = [np.round(rng.laplace(0, 50, 500)).astype(np.int64), np.zeros(10, np.int64)]
    start, length, stride = _layout([500, 10])
    flat = np.concatenate(streams)
    first = cc.group_lanes([500, 10], 1)
    full, _ = cc.encode_numpy(flat, start, length, stride, first)
    cap = np.array([len(full[0]) - 1, len(full[1])], np.int64)  # one byte short for lane 0
    ref, ref_status = cc.encode_numpy(flat, start, length, stride, first, capacity=cap)
    got, status, _ = _kernel_encode(flat, start, length, stride, first, device, capacity=cap)
    assert ref_status.tolist() == status.tolist() == [cc.OVERFLOW, cc.OK]
    assert got == ref and got[1] == full[1]
    # nothing written past a lane's region: a guard region after lane 0 stays zero
    lanes = cc.LaneLayout(StreamLayout(start, length, stride, device), first)
    out = wp.zeros(int(cap[0]) + 64, dtype=wp.uint8, device=device)
    cc.encode(
        wp.array(flat, dtype=wp.int64, device=device), lanes, wp.array([0, int(cap[0]) + 32], dtype=wp.int64, device=device),
        wp.array([cap[0], 32], dtype=wp.int64, device=device), out,
    )
    assert not out.numpy()[cap[0] : cap[0] + 32].any()


def test_capacity_bound_holds_on_worst_inputs():
    rng = np.random.default_rng(4)
    worst = rng.choice(np.array([I64.min, I64.max, 2**62, -(2**62)], np.int64), 400)
    for stream in (worst, rng.integers(I64.min, I64.max, 400, dtype=np.int64, endpoint=True)):
        lanes, status = cc.encode_numpy(stream, [0], [stream.size], [1], [0, 1])
        assert status[0] == cc.OK and len(lanes[0]) <= cc.lane_capacity(stream.size)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(st.one_of(st.integers(-4, 4), st.integers(I64.min, I64.max)), max_size=40), max_size=6),
       st.sampled_from([1, 16, 10_000]))
def test_numpy_round_trip_random(streams, target):
    arrs = [np.array(s, np.int64) for s in streams]
    lengths = [a.size for a in arrs]
    start, length, stride = _layout(lengths)
    flat = np.concatenate(arrs) if arrs else np.zeros(0, np.int64)
    first = cc.group_lanes(lengths, target)
    lanes, status = cc.encode_numpy(flat, start, length, stride, first)
    nb = np.array([len(b) for b in lanes], np.int64)
    values, dstatus = cc.decode_numpy(np.frombuffer(b"".join(lanes), np.uint8), np.cumsum(nb) - nb, nb,
                                      start, length, stride, first, flat.size)
    assert np.all(status == cc.OK) and np.all(dstatus == cc.OK)
    np.testing.assert_array_equal(values, flat)


def test_damaged_lanes_are_corrupt_in_kernel_and_numpy(device):
    """Truncated, extended or bit-flipped lanes (each damaged copy a lane of one batch) never
    decode silently where the checks can tell, and the kernel and the reference agree."""
    rng = np.random.default_rng(5)
    stream = np.round(rng.laplace(0, 2, 600)).astype(np.int64)
    stream[::97] = 2**41
    lane = cc.encode_numpy(stream, [0], [600], [1], [0, 1])[0][0]
    cases = [lane[:k] for k in range(0, len(lane), 7)] + [lane + b"\x00", lane + b"\x01", b"\x00" + lane]
    for _ in range(150):
        b = bytearray(lane)
        b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
        cases.append(bytes(b))
    k = len(cases)
    start, length, stride = _layout([600] * k)
    first = np.arange(k + 1)
    values, status = _kernel_decode(cases, cc.LaneLayout(StreamLayout(start, length, stride, device), first), device)
    nb = np.array([len(c) for c in cases], np.int64)
    ref_values, ref_status = cc.decode_numpy(np.frombuffer(b"".join(cases), np.uint8), np.cumsum(nb) - nb, nb,
                                             start, length, stride, first, 600 * k)
    np.testing.assert_array_equal(status, ref_status)
    np.testing.assert_array_equal(values, ref_values)
    assert np.all(status[nb != len(lane)] == cc.CORRUPT)
    # a flip among the raw bits changes values without a trace (the container's checksum
    # catches it); flips among the range-coder bytes desynchronise the lane and fail
    assert np.mean(status == cc.CORRUPT) >= 0.5


def test_wrong_value_counts_are_corrupt():
    stream = np.round(np.random.default_rng(6).laplace(0, 1, 300)).astype(np.int64)
    lane = cc.encode_numpy(stream, [0], [300], [1], [0, 1])[0][0]
    for n in (299, 301, 0):
        _, status = cc.decode_numpy(np.frombuffer(lane, np.uint8), [0], [len(lane)], [0], [n], [1], [0, 1])
        assert status[0] == cc.CORRUPT


def test_bin_stats_match_the_binarisation_and_the_bytes():
    zeros = cc.bin_stats(np.zeros(50, np.int64), [0], [50], [1], [0, 1])
    assert (zeros.modelled, zeros.bypass) == (0, 1)  # an all-zero stream: its flag only
    fives = np.array([5, -5, 5, -5], np.int64)  # sign flips: the LMS weights stay too small to predict
    st = cc.bin_stats(fives, [0], [4], [1], [0, 1])
    assert st.modelled == 4  # one letter a value: class 3
    assert st.bypass == 1 + 4 * 3  # the flag; a sign and the two bits below the leading one of |5| = 0b101
    rng = np.random.default_rng(8)
    streams = [np.round(rng.laplace(0, b, 2000)).astype(np.int64) for b in (0.5, 3, 20)]
    start, length, stride = _layout([2000] * 3)
    first = np.arange(4)
    ideal = cc.bin_stats(np.concatenate(streams), start, length, stride, first).bits / 8
    coded = np.array([len(b) for b in cc.encode_numpy(np.concatenate(streams), start, length, stride, first)[0]])
    assert np.all(coded >= ideal) and np.all(coded <= ideal * 1.001 + 8)


def test_trained_priors_beat_flat_tables():
    """Short streams of every scale: starting from the trained tables costs fewer bits than
    starting from flat ones (the models adapt from either)."""
    rng = np.random.default_rng(9)
    streams = [np.round(rng.laplace(0, b, 600)).astype(np.int64) for b in (0.3, 1, 4, 30) for _ in range(3)]
    flat = np.concatenate(streams)
    start, length, stride = _layout([600] * len(streams))
    first = np.arange(len(streams) + 1)
    trained = cc.bin_stats(flat, start, length, stride, first).bits.sum()
    uniform = cc._model_rows(np.arange(1, cc._SYMBOLS) * (cc._ADAPT // cc._SYMBOLS) + np.arange(1, cc._SYMBOLS), 0)
    assert trained < cc.bin_stats(flat, start, length, stride, first, priors=uniform).bits.sum()


def test_smaller_than_zstd_and_below_h0_on_correlated_residuals():
    """Residuals whose scale drifts and whose signs repeat: the contexts and the predictor must
    take the coder below the static order-0 bound, which zstd cannot."""
    rng = np.random.default_rng(7)
    streams = []
    for _ in range(20):
        scale = np.exp(np.cumsum(rng.normal(0, 0.05, 3000)))
        e = rng.laplace(0, 1, 3000) * scale
        streams.append(np.round(e + 0.6 * np.concatenate([[0], e[:-1]])).astype(np.int64))
    ctx = 8 * len(CtxStreamCoder().encode(streams))
    assert ctx < 8 * len(ZstdStreamCoder().encode(streams))
    assert ctx < per_stream_entropy_bits(streams)


def test_through_the_encoder_the_bound_holds():
    clip = synthetic_humanoid(seed=5, frames=240, fps=60.0)
    for rep in ("local", "two-angle"):
        s = CodecSettings(error_bound=0.01, coder="ctx", representation=rep)
        coded = Encoder(s).encode(clip)
        decoded = decode(coded.data, clip.skeleton)
        assert position_errors(clip.world()[0], decoded.world()[0]).max <= 0.01
        zstd = Encoder(s.with_(coder="zstd")).encode(clip)
        # same integers, another coder: identical motion
        np.testing.assert_array_equal(decoded.rotations, decode(zstd.data, clip.skeleton).rotations)
        assert coded.header_bytes == zstd.header_bytes


@pytest.mark.slow
def test_real_residuals_round_trip(dev_files):
    """Real clips as the encoder hands their residuals over: the ctx-coded clip decodes to the
    very motion of the zstd-coded one (same integers), within the bound."""
    from mocap_archive.bvh import read_bvh

    for path in dev_files[::30]:
        clip = read_bvh(path)
        s = CodecSettings(error_bound=0.01, coder="ctx", representation="local")
        decoded = decode(Encoder(s).encode(clip).data, clip.skeleton)
        reference = decode(Encoder(s.with_(coder="zstd")).encode(clip).data, clip.skeleton)
        np.testing.assert_array_equal(decoded.rotations, reference.rotations)
        np.testing.assert_array_equal(decoded.translations, reference.translations)
        assert position_errors(clip.world()[0], decoded.world()[0]).max <= 0.01
