"""Codec round trips: the error bound holds, twist survives, bytes are deterministic and checked."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st

from mocap_archive.bvh import read_bvh, write_bvh
from mocap_archive.codec import CodecSettings, decode, encode
from mocap_archive.codec.entropy import get_coder
from mocap_archive.codec.format import (
    FORMAT_VERSION, MAGIC, PREDICTOR_IDS, REPRESENTATION_IDS, SEGMENTED, SEGMENTS_VERSION,
)
from mocap_archive.errors import CorruptClipError, MocapArchiveError, SettingsError
from mocap_archive.metrics import position_errors, shell_vertices
from mocap_archive.rotations import quat_angle
from mocap_archive.synthetic import humanoid_skeleton, synthetic_humanoid, synthetic_library


def _max_error(clip, decoded, settings: CodecSettings) -> float:
    tp, tr = clip.world()
    gp, gr = decoded.world()
    if settings.metric == "shell":
        d = settings.shell_distance
        return position_errors(shell_vertices(tp, tr, d), shell_vertices(gp, gr, d)).max
    return position_errors(tp, gp).max


@pytest.fixture(scope="module")
def walk():
    return synthetic_humanoid(seed=3, frames=300, fps=60.0)


@pytest.mark.parametrize("representation", ["local", "two-angle"])
@pytest.mark.parametrize("metric", ["position", "shell"])
@pytest.mark.parametrize("eps", [0.1, 0.01, 0.001])
def test_bound_holds_on_every_frame(walk, representation, metric, eps):
    settings = CodecSettings(error_bound=eps, metric=metric, representation=representation)
    coded = encode(walk, settings)
    decoded = decode(coded.data, walk.skeleton)
    measured = _max_error(walk, decoded, settings)
    assert measured <= eps
    # what the encoder reports is what a decoder gets
    assert measured == pytest.approx(coded.max_error, rel=1e-6, abs=1e-12)


def test_steps_loosen_with_the_bound(walk):
    sizes = [encode(walk, CodecSettings(error_bound=e)).size for e in (0.001, 0.01, 0.1)]
    assert sizes[0] > sizes[1] > sizes[2]


@pytest.mark.parametrize("predictor", ["last", "linear", "damped", "accel", "half-accel", "auto"])
def test_each_predictor_decodes_what_it_encoded(walk, predictor):
    settings = CodecSettings(error_bound=0.01, predictor=predictor)
    coded = encode(walk, settings)
    assert _max_error(walk, decode(coded.data, walk.skeleton), settings) <= 0.01
    if predictor != "auto":
        assert set(coded.predictors) == {predictor}


def test_auto_predictor_is_no_larger_than_any_single_one(walk):
    single = ("last", "linear", "damped", "accel", "half-accel")
    sizes = {p: encode(walk, CodecSettings(predictor=p)).size for p in single + ("auto",)}
    assert sizes["auto"] <= min(sizes[p] for p in single) * 1.02


def test_auto_representation_keeps_the_smaller(walk):
    local = encode(walk, CodecSettings(representation="local")).size
    two = encode(walk, CodecSettings(representation="two-angle")).size
    assert encode(walk, CodecSettings(representation="auto")).size == min(local, two)


def test_auto_codes_a_representation_only_where_it_may_win():
    """``auto`` estimates both forms with a cheap coder and codes a form for real only where
    its estimate is within the margin of the clip's smallest: each clip is coded at least
    once, a far-behind form never, the smallest coding is kept, and a coder without an
    estimator (ctx) codes both."""
    from mocap_archive.codec import Encoder
    from mocap_archive.codec.stages import analyse, code, plan, predict, search_gains
    from mocap_archive.codec.stages.code import REPRESENTATION_MARGIN

    clips = [synthetic_humanoid(seed=k, frames=60 + 40 * k, fps=30.0 * (1 + k % 2)) for k in range(4)]
    settings = CodecSettings(representation="auto")
    enc = Encoder(settings)
    a = analyse(clips, None)
    cands = [predict(search_gains(plan(a, settings, rep), settings), settings) for rep in ("local", "two-angle")]
    est = np.array([[r.size for r in code(p, enc.coder.estimator, settings.error_bound)] for p in cands])
    real = np.array([[r.size for r in code(p, enc.coder, settings.error_bound)] for p in cands])
    wanted = est <= est.min(axis=0) * (1 + REPRESENTATION_MARGIN)
    assert 0 < wanted.sum() < wanted.size  # these clips exercise both cases
    for coder, codings in ((enc.coder, wanted.sum()), (get_coder("ctx"), wanted.size)):
        calls = []
        real_code = coder.encode_columns
        coder.encode_columns = lambda block, f=real_code: calls.append(1) or f(block)
        got = code(cands, coder, settings.error_bound)
        del coder.encode_columns
        assert len(calls) == codings
        if coder is enc.coder:
            assert [r.size for r in got] == [real[wanted[:, c], c].min() for c in range(len(clips))]
    assert [r.data for r in enc.encode_batch(clips)] == [r.data for r in code(cands, enc.coder, settings.error_bound)]


def test_shell_bound_keeps_twist(walk):
    """A shell-error bound limits every joint's world rotation error, twist included."""
    eps, d = 0.01, 3.0
    for representation in ("local", "two-angle"):
        settings = CodecSettings(error_bound=eps, metric="shell", shell_distance=d, representation=representation)
        decoded = decode(encode(walk, settings).data, walk.skeleton)
        _, tr = walk.world()
        _, gr = decoded.world()
        # a rotation by alpha moves one of the three axis points by >= 2 sin(alpha/2) d sqrt(2/3);
        # that point's error is at most eps plus the joint's own error (<= eps)
        limit = 2.0 * np.arcsin(eps / (d * np.sqrt(2.0 / 3.0)))
        assert quat_angle(tr, gr).max() <= limit


def test_written_back_bvh_meets_the_bound(walk, tmp_path):
    settings = CodecSettings(error_bound=0.01, representation="two-angle", metric="shell")
    decoded = decode(encode(walk, settings).data, walk.skeleton)
    path = tmp_path / "decoded.bvh"
    write_bvh(decoded.to_clip(), path)
    back = read_bvh(path)
    assert back.skeleton.is_same(walk.skeleton)
    assert back.frame_time_text == walk.frame_time_text
    assert _max_error(walk, back, settings) <= 0.01 * (1 + 1e-6)


def test_joints_with_several_children_place_all_of_them(walk):
    """Hips and chest have several children: every child, not just the axis one, is in bound."""
    settings = CodecSettings(error_bound=0.01, representation="two-angle")
    decoded = decode(encode(walk, settings).data, walk.skeleton)
    sk = walk.skeleton
    branching = [j for j, kids in enumerate(sk.children) if len(kids) > 1]
    assert branching
    kids = [k for j in branching for k in sk.children[j]]
    err = np.linalg.norm(walk.world_positions()[:, kids] - decoded.world_positions()[:, kids], axis=-1)
    assert err.max() <= 0.01


def test_same_input_same_bytes(walk):
    s = CodecSettings(representation="auto")
    assert encode(walk, s).data == encode(walk, s).data


def test_frame_range_decode_matches_full_decode(walk):
    coded = encode(walk, CodecSettings())
    full = decode(coded.data, walk.skeleton)
    part = decode(coded.data, walk.skeleton, frames=slice(100, 180))
    assert part.num_frames == 80
    np.testing.assert_array_equal(part.rotations, full.rotations[100:180])


def test_constant_joints_are_exact():
    sk = humanoid_skeleton()
    clip = synthetic_humanoid(seed=1, frames=50, style="idle", skeleton=sk)
    clip.motion[:, sk.channel_start[5] : sk.channel_start[6]] = 12.5  # freeze one joint
    decoded = decode(encode(clip, CodecSettings()).data, sk)
    np.testing.assert_allclose(decoded.rotations[:, 5], clip.local_rotations()[:, 5], atol=1e-12)


def test_single_frame_clip_round_trips():
    clip = synthetic_humanoid(seed=2, frames=1)
    decoded = decode(encode(clip, CodecSettings()).data, clip.skeleton)
    assert decoded.num_frames == 1
    assert position_errors(clip.world_positions(), decoded.world_positions()).max <= 0.01


def test_library_variants_round_trip():
    """Rotation orders, fingers, 6-channel joints and scales all stay within the bound."""
    for clip in synthetic_library(4, seed=5, seconds=(0.5, 1.0)):
        settings = CodecSettings(error_bound=0.01, representation="auto")
        decoded = decode(encode(clip, settings).data, clip.skeleton)
        assert _max_error(clip, decoded, settings) <= 0.01, clip.source


def test_damaged_bytes_raise(walk):
    data = bytearray(encode(walk, CodecSettings()).data)
    for pos in (0, 10, len(data) // 2, len(data) - 1):
        bad = bytearray(data)
        bad[pos] ^= 0x40
        with pytest.raises(CorruptClipError):
            decode(bytes(bad), walk.skeleton)
    with pytest.raises(CorruptClipError):
        decode(bytes(data[:-3]), walk.skeleton)
    with pytest.raises(CorruptClipError):
        decode(bytes(data) + b"\0", walk.skeleton)


def test_format_constants_are_pinned():
    assert MAGIC == b"MCAC"
    assert FORMAT_VERSION == 5
    assert SEGMENTS_VERSION == 3
    assert SEGMENTED == 1
    assert REPRESENTATION_IDS == {"local": 0, "two-angle": 1}
    assert PREDICTOR_IDS == {"last": 0, "linear": 1, "damped": 2, "ik": 3, "ik-velocity": 4, "accel": 5, "half-accel": 6}


@pytest.mark.parametrize(
    "bad",
    [dict(error_bound=0), dict(error_bound=-1), dict(error_bound=float("nan")), dict(metric="x"),
     dict(representation="euler"), dict(predictor="ik", representation="local"),
     # wrong types, as a crafted manifest may hold them
     dict(gain_search=".."), dict(gain_search=1), dict(zstd_level=True), dict(zstd_level=3.0),
     dict(error_bound="0.01"), dict(coder=1), dict(shell_distance=None),
     dict(error_bound=10**400), dict(shell_distance=float("inf")), dict(ik_ee_step=float("nan"))],
)
def test_bad_settings_are_refused(bad):
    with pytest.raises(SettingsError):
        CodecSettings(**bad)


def test_numbers_are_kept_as_floats():
    """A manifest may hold an integer bound (even one past int64): it is kept as the float that
    the index's Parquet columns store."""
    s = CodecSettings(error_bound=2**63, shell_distance=3, ik_ee_step=1)
    assert [type(v) for v in (s.error_bound, s.shell_distance, s.ik_ee_step)] == [float] * 3
    assert CodecSettings.from_dict(s.to_dict()) == s


@pytest.mark.realdata
def test_bound_holds_on_every_dev_clip(dev_files):
    """Every dev clip that loads, at a bound relative to its size, in shell and position mode."""
    checked = 0
    for k, path in enumerate(dev_files):
        try:
            clip = read_bvh(path)
        except Exception:  # refused files are covered by the corpus test
            continue
        extent = np.ptp(clip.world_positions().reshape(-1, 3), axis=0).max()
        eps = max(extent, 1e-3) * 1e-4
        metric = "shell" if k % 2 else "position"
        settings = CodecSettings(error_bound=eps, metric=metric, shell_distance=eps * 300)
        decoded = decode(encode(clip, settings).data, clip.skeleton)
        assert _max_error(clip, decoded, settings) <= eps, str(path)
        checked += 1
    assert checked >= 200


def test_clips_past_the_value_limit_are_refused_on_both_sides(monkeypatch, walk):
    """The encoder refuses a clip of more than MAX_CLIP_VALUES values (one clear error, the
    batch goes on) and the decoder a header claiming more, before it allocates anything."""
    import mocap_archive.codec.clips as clips_module
    import mocap_archive.codec.encoder as encoder_module
    from mocap_archive.codec import Encoder

    sk = walk.skeleton
    limit = walk.num_frames * max(sk.num_channels, sk.num_joints) - 1
    data = encode(walk).data
    monkeypatch.setattr(encoder_module, "MAX_CLIP_VALUES", limit)
    short = walk.frames(0, walk.num_frames - 1)  # one frame less: within the limit
    got = Encoder(CodecSettings()).encode_batch([walk, short])
    assert isinstance(got[0], MocapArchiveError) and "split the take" in str(got[0])
    assert not isinstance(got[1], Exception)
    monkeypatch.setattr(clips_module, "MAX_CLIP_VALUES", walk.num_frames * max(sk.num_joints, 1) - 1)
    with pytest.raises(CorruptClipError, match="more values than a clip may hold"):
        decode(data, sk)


_float = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from([0.0, -0.0, 1e-300, 5e-324, 1.7976931348623157e308, 12.3456, -0.000123, 1e20, 123456789012345678.0]),
    st.decimals(min_value=-1000, max_value=1000, places=6, allow_nan=False).map(float),
)


@hypothesis_settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(_float, _float, st.booleans()), max_size=40))
def test_fixed_values_are_stored_exactly(rows):
    """Version 2's FIXED values (prediction / shortest decimal / float64) read back bit for bit,
    whatever the value (NaN, infinities, -0.0 against a 0.0 prediction, subnormals)."""
    from mocap_archive.codec.format import ByteReader, ByteWriter, fixed_size, read_fixed, write_fixed

    values = np.array([v if not same else p for v, p, same in rows], np.float64)
    predicted = np.array([p for _, p, _ in rows], np.float64)
    w = ByteWriter()
    write_fixed(w, values, predicted)
    r = ByteReader(w.getvalue())
    assert fixed_size(r, len(values)) == len(w.getvalue())  # what the decoder's cache keys on
    out = read_fixed(r, predicted)
    r.done()
    assert out.view(np.int64).tolist() == values.view(np.int64).tolist()


def test_fixed_values_cost_less_than_float64_and_damage_is_refused():
    from mocap_archive.codec.format import ByteReader, ByteWriter, read_fixed, write_fixed

    values = np.array([0.0, 0.0, 12.5, -3.25, 0.000001, 90.0, np.pi * 1e200])  # BVH-like, and one past a decimal
    predicted = np.array([0.0, 0.0, 12.5, 0.0, 0.0, 0.0, 0.0])
    w = ByteWriter()
    write_fixed(w, values, predicted)
    data = w.getvalue()
    assert len(data) < 8 * len(values) / 2
    r = ByteReader(data)
    assert read_fixed(r, predicted).tolist() == values.tolist()
    r.done()
    for bad in (bytes([data[0] | 0b11]) + data[1:], data[:1] + bytes([data[1] | 0xC0]) + data[2:]):  # kind 3, padding
        with pytest.raises(CorruptClipError):
            read_fixed(ByteReader(bad), predicted)
    with pytest.raises(CorruptClipError):  # truncated
        read_fixed(ByteReader(data[:-1]), predicted)


def test_a_decoder_keeps_fixed_values_by_their_bytes():
    """A decoder keeps each FIXED section it has read by its bytes (clips of one rig repeat
    them): a clip whose section differs in one value still decodes to that value, the kept
    values are shared read-only, and a damaged section is refused however many good ones came
    before it."""
    from mocap_archive.codec.clips import parse_clip
    from mocap_archive.codec.format import Container, pack_container, unpack_container

    clip = synthetic_humanoid(seed=11, frames=60, fps=30.0)
    sk = clip.skeleton
    motion = clip.motion.copy()
    j = 5
    cols = slice(int(sk.channel_start[j]), int(sk.channel_start[j + 1]))
    motion[:, cols] = np.array([12.5, 0.0, -3.25])[: cols.stop - cols.start]  # held still: FIXED
    clip = type(clip)(sk, motion, clip.frame_time, frame_time_text=clip.frame_time_text)
    data = encode(clip, CodecSettings()).data
    c = unpack_container(data)
    layouts: dict = {}
    first = parse_clip(data, sk, layouts)
    assert not first.fixed.flags.writeable and 12.5 in first.fixed.tolist()
    assert parse_clip(data, sk, layouts).fixed is first.fixed  # kept, not read again

    def with_header(header: bytes) -> bytes:
        return pack_container(Container(c.coder_id, c.representation_id, c.frames, header, c.payload, version=c.version))

    # the FIXED section starts after the frame time text and the joint modes; its first decimal
    # mantissa (a zigzag varint) follows the packed kinds: bit 1 of its first byte moves it by 1
    pos = 1 + len(clip.frame_time_text.encode()) + sk.num_joints
    kinds = -(-len(first.layout.fixed_predictions) // 4)
    m = c.header[pos + kinds]
    other = parse_clip(with_header(c.header[: pos + kinds] + bytes([m ^ 2]) + c.header[pos + kinds + 1 :]), sk, layouts)
    fresh = parse_clip(with_header(c.header[: pos + kinds] + bytes([m ^ 2]) + c.header[pos + kinds + 1 :]), sk)
    assert other.fixed.tobytes() == fresh.fixed.tobytes() != first.fixed.tobytes()
    with pytest.raises(CorruptClipError):  # the varint made non-canonical: a continuation, then a zero byte
        parse_clip(with_header(c.header[: pos + kinds] + bytes([m | 0x80, 0]) + c.header[pos + kinds + 1 :]), sk, layouts)


def test_pole_codes_name_unit_vectors_near_the_pole():
    """Every one of the 65,536 octahedral codes decodes to a unit vector, and a unit vector's
    code decodes within 0.94 degrees of it (version 2's 2-byte poles)."""
    from mocap_archive.codec.format import decode_poles, encode_poles

    codes = np.stack(np.meshgrid(np.arange(256), np.arange(256), indexing="ij"), -1).reshape(-1, 2).astype(np.uint8)
    v = decode_poles(codes)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-15)
    rng = np.random.default_rng(5)
    u = rng.normal(size=(20000, 3))
    u = np.concatenate([u / np.linalg.norm(u, axis=1, keepdims=True), np.eye(3), -np.eye(3)])
    angle = np.degrees(np.arccos(np.clip(np.sum(decode_poles(encode_poles(u)) * u, axis=1), -1.0, 1.0)))
    assert angle.max() < 0.94
