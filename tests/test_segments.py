"""Seekable segments (``codec.segments``): the cut, the bytes, and partial decodes that read only
the segments they touch, on the CPU and (when present) CUDA."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mocap_archive.archive import Archive, pack
from mocap_archive.bvh import write_bvh
from mocap_archive.codec import CodecSettings, Decoder, Encoder
from mocap_archive.codec.clips import parse_clip
from mocap_archive.codec.decode_batch import segment_pieces
from mocap_archive.codec.format import pack_container, unpack_container
from mocap_archive.codec.segments import SegmentTable, segment_length, segment_starts
from mocap_archive.errors import CorruptClipError
from mocap_archive.synthetic import synthetic_humanoid
from test_codec import _max_error

K = 90  # a small target, so a short test clip has several segments
FRAMES = 500  # 5 segments of 100 frames


@pytest.fixture(scope="module")
def clip():
    return synthetic_humanoid(seed=4, frames=FRAMES)


@pytest.fixture(scope="module", params=["zstd", "ctx"])
def coded(request, clip):
    """(coder, segmented bytes, the same clip's bytes in one segment), encoded with numpy."""
    seg, one = (Encoder(CodecSettings(coder=request.param, segment_frames=k)).encode(clip).data for k in (K, 0))
    return request.param, seg, one


@given(st.integers(1, 5000), st.integers(0, 700))
def test_cut_keeps_segments_long(frames, target):
    length = segment_length(frames, target)
    starts = segment_starts(frames, length)
    sizes = np.diff(starts)
    assert starts[0] == 0 and starts[-1] == frames and np.all(sizes >= 1)
    if length == 0:
        assert len(sizes) == 1 and (target == 0 or frames < 2 * target)
    else:
        assert np.all(sizes[:-1] == length) and length >= target and 2 <= len(sizes) <= frames // target


def test_segmented_clip_decodes_to_the_same_values(coded, clip):
    _, seg, one = coded
    assert unpack_container(seg).segmented and not unpack_container(one).segmented
    assert parse_clip(seg, clip.skeleton).num_segments == len(segment_starts(FRAMES, segment_length(FRAMES, K))) - 1
    for use_kernels in (False, True):
        decoder = Decoder(use_kernels=use_kernels)
        a, b = decoder.decode(seg, clip.skeleton), decoder.decode(one, clip.skeleton)
        # the integers are the search's, whatever the segments: decoded values are equal bit for bit
        np.testing.assert_array_equal(a.rotations, b.rotations)
        np.testing.assert_array_equal(a.translations, b.translations)
    assert _max_error(clip, Decoder().decode(seg, clip.skeleton), CodecSettings()) <= CodecSettings().error_bound


@pytest.mark.parametrize("frames", [slice(150, 250), slice(199, 201), slice(None, None, -7), slice(480, 10, -130),
                                    slice(3, 490, 110), slice(7, 7), slice(-1, None), slice(0, 1)])
def test_frame_selections_cross_segments(coded, clip, frames):
    _, seg, one = coded
    for use_kernels in (False, True):
        decoder = Decoder(use_kernels=use_kernels)
        whole = decoder.decode(one, clip.skeleton)
        part = decoder.decode(seg, clip.skeleton, frames=frames)
        np.testing.assert_array_equal(part.rotations, whole.rotations[frames])
        np.testing.assert_array_equal(part.translations, whole.translations[frames])


def test_partial_decode_reads_only_its_segments(coded, clip):
    """A damaged first segment fails a whole decode but not one of frames in the last segment:
    only the segments a selection touches are entropy-decoded."""
    coder, seg, _ = coded
    c = unpack_container(seg)
    parsed = parse_clip(seg, clip.skeleton)
    lo, hi = int(parsed.segment_ends[0]), int(parsed.segment_ends[1])
    # the container's fixed part, its zstd header, then the payload: garble segment 0's bytes
    start = len(seg) - 4 - len(c.payload)  # the payload, then the CRC-32
    bad = bytearray(seg)
    bad[start + lo : start + hi] = bytes(hi - lo)
    decoder = Decoder()
    with pytest.raises(CorruptClipError):
        decoder.decode(bytes(bad), clip.skeleton, checked=True)
    tail = slice(FRAMES - 50, FRAMES)
    np.testing.assert_array_equal(decoder.decode(bytes(bad), clip.skeleton, frames=tail, checked=True).rotations,
                                  decoder.decode(seg, clip.skeleton).rotations[tail])


def test_short_clips_keep_their_bytes():
    """A clip shorter than two segments is coded as before segments existed (version 2's header
    body: the container says it is not segmented)."""
    short = synthetic_humanoid(seed=1, frames=2 * K - 1)
    a, b = (Encoder(CodecSettings(segment_frames=k)).encode(short).data for k in (K, 0))
    assert a == b and not unpack_container(a).segmented


def test_devices_code_segments_alike(clip, device):
    """numpy and warp-cpu give the same bytes (CUDA: a decode within the bound)."""
    s = CodecSettings(coder="ctx", segment_frames=K)
    ref = Encoder(s).encode(clip).data
    out = Encoder(s).encode_batch([clip, synthetic_humanoid(seed=5, frames=3 * K)], device=device)
    if device == "cpu":
        assert out[0].data == ref
    items = [(r.data, clip.skeleton) for r in out]
    batch = Decoder().decode_many(items, device=device, frames=slice(100, 260))
    for (data, _), got in zip(items, batch):
        want = Decoder().decode(data, clip.skeleton, frames=slice(100, 260))  # the CPU's kernels
        np.testing.assert_allclose(got.rotations, want.rotations, rtol=0, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 400), st.integers(0, 80)), min_size=1, max_size=4), st.data())
def test_pieces_cover_the_selection(shapes, data):
    class Coded:  # what segment_pieces reads of a CodedClip
        def __init__(self, frames: int, target: int) -> None:
            self.frames, self.segment_frames = frames, segment_length(frames, target)

    coded = [Coded(f, k) for f, k in shapes]
    picks = [data.draw(st.tuples(st.integers(-450, 450), st.integers(-450, 450), st.sampled_from([1, 2, 3, 7, 50, -1, -4])))
             for _ in coded]
    spans = []
    for c, (a, b, step) in zip(coded, picks):
        r = range(c.frames)[slice(a, b, step)]
        spans.append((r.start if len(r) else 0, r.step, len(r), list(r)))
    sel, seg, first, step, count = segment_pieces(coded, np.arange(len(coded)), *(np.array([s[i] for s in spans])
                                                                                   for i in range(3)))
    for i, c in enumerate(coded):
        cuts = segment_starts(c.frames, c.segment_frames)
        got = []
        for s, j, f, st_, n in zip(sel, seg, first, step, count):
            if s == i:
                frames = [int(cuts[j] + f + k * st_) for k in range(n)]
                assert all(cuts[j] <= x < cuts[j + 1] for x in frames)  # a piece stays in its segment
                got += frames
        assert got == spans[i][3]


def test_segment_table_streams_cover_the_values():
    frames, streams = np.array([5, 300, 1]), np.array([3, 2, 4])
    table = SegmentTable.of(frames, 100)
    value_start = np.concatenate([[0], np.cumsum(frames * streams)])
    start, length, stride = table.streams(value_start, streams, 0)
    hit = np.zeros(value_start[-1], int)
    for s, n, d in zip(start, length, stride):
        hit[s + d * np.arange(n)] += 1
    assert np.all(hit == 1)  # every value in exactly one (segment, stream)


def test_training_windows_cross_segments(tmp_path, device):
    src = tmp_path / "src"
    src.mkdir()
    write_bvh(synthetic_humanoid(seed=2, frames=FRAMES), src / "long.bvh")
    assert pack(src, tmp_path / "lib.mca", settings=CodecSettings(segment_frames=K)).ok
    archive = Archive.open(tmp_path / "lib.mca")
    whole = archive.decode_many(["long"], device=device).clip(0)
    crossed = 0
    streamed = archive.windows(40, 16, seed=3, device=device, batches=3, resident=False)
    for batch, other in zip(archive.windows(40, 16, seed=3, device=device, batches=3), streamed, strict=True):
        rot = batch.rotations.numpy()
        for b, start in enumerate(batch.starts):
            np.testing.assert_array_equal(rot[b], whole.rotations[start : start + 40])
            crossed += (start // 100) != ((start + 39) // 100)
        # decoding only the touched segments a batch gives the same windows
        assert other.starts.tolist() == batch.starts.tolist()
        np.testing.assert_array_equal(other.rotations.numpy(), rot)
        np.testing.assert_array_equal(other.positions.numpy(), batch.positions.numpy())
    assert crossed  # some windows did span two segments


@settings(max_examples=120, deadline=None)
@given(st.data())
def test_damaged_segment_fields_are_refused(coded, clip, data):
    """A header whose segment fields (its tail) are damaged, checksum made to match, decodes to
    motion of the clip's shape or raises CorruptClipError: never another error, never a crash."""
    _, seg, _ = coded
    c = unpack_container(seg)
    header = bytearray(c.header)
    pos = data.draw(st.integers(max(0, len(header) - 400), len(header) - 1))
    if data.draw(st.booleans()):
        header[pos] = data.draw(st.integers(0, 255))
    else:
        del header[pos:]
    bad = pack_container(replace(c, header=bytes(header)))
    for use_kernels in (False, True):
        try:
            out = Decoder(use_kernels=use_kernels).decode(bad, clip.skeleton, frames=slice(150, 420))
        except CorruptClipError:
            continue
        assert out.rotations.shape == (270, clip.skeleton.num_joints, 4)


def test_cli_pack_and_get_frames_across_segments(tmp_path, clip):
    """``pack --segment-frames K`` cuts the clip; ``get --frames`` across a boundary gives the
    same rows as a whole ``get``; a negative K is a clear error."""
    from mocap_archive.bvh import read_bvh
    from mocap_archive.cli.main import main

    src = tmp_path / "src"
    src.mkdir()
    write_bvh(clip, src / "long.bvh")
    lib = tmp_path / "lib.mca"
    assert main(["pack", str(src), "-o", str(lib), "--segment-frames", "-1"]) == 2
    assert main(["pack", str(src), "-o", str(lib), "--segment-frames", str(K), "--device", "cpu"]) == 0
    assert parse_clip(Archive.open(lib).coded_bytes("long"), clip.skeleton).num_segments > 1
    assert main(["get", str(lib), "long", "-o", str(tmp_path / "all.bvh")]) == 0
    assert main(["get", str(lib), "long", "-o", str(tmp_path / "part.bvh"), "--frames", "150:260"]) == 0
    whole, part = read_bvh(tmp_path / "all.bvh"), read_bvh(tmp_path / "part.bvh")
    np.testing.assert_array_equal(part.motion, whole.motion[150:260])
