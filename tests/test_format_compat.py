"""Bytes written by a shipped version keep decoding (``tests/data/formats/``, see its README).

The clips and the archive there were coded by commit bc0a4c8 (``tests/data/make_legacy.py``):
ctx payloads of the first ctx format (coder id 3, now "ctx1") and zstd ones (id 1, now "zstd1");
those in ``formats/v3`` by commit 055dd7f: containers of versions 2 and 3 (segments); those in
``formats/v4`` by commit 7d2e796: version 4, before the accel predictors. Every test
regenerates the seeded synthetic clips they were coded from and checks the decode against them
with the bound they were coded at; none holds a decoded number.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from mocap_archive.archive import Archive, append
from mocap_archive.bvh import write_bvh
from mocap_archive.cli.main import main as cli_main
from mocap_archive.codec import CodecSettings, Decoder, Encoder
from mocap_archive.codec.clips import parse_clip
from mocap_archive.codec.entropy import (
    CODER_IDS,
    Ctx1StreamCoder,
    CtxStreamCoder,
    Zstd1StreamCoder,
    ZstdStreamCoder,
    coder_from_id,
    coder_names,
    get_coder,
)
from mocap_archive.codec.format import FORMAT_VERSION, unpack_container
from mocap_archive.errors import CorruptClipError, SettingsError
from mocap_archive.synthetic import humanoid_skeleton, synthetic_humanoid
from test_codec import _max_error  # the error the settings bound, as the codec's tests measure it

FORMATS = Path(__file__).parent / "data" / "formats"
LEGACY = json.loads((FORMATS / "legacy.json").read_text())
CLIPS = sorted(LEGACY["clips"])


def _source(name: str):
    """The synthetic clip a legacy clip file was coded from, and its settings."""
    spec = LEGACY["clips"][name]
    clip = synthetic_humanoid(**spec["synthetic"], skeleton=humanoid_skeleton(**spec["skeleton"]))
    return clip, CodecSettings.from_dict(spec["settings"])


def _data(name: str) -> bytes:
    return (FORMATS / "clips" / f"{name}.mca").read_bytes()


def test_the_files_are_of_the_formats_the_note_names() -> None:
    """Each file's container names the coder id legacy.json says it was written with, and the
    ctx ones are the first ctx format: today's ctx decoder (id 4) refuses their payloads."""
    assert LEGACY["written_by"].startswith("bc0a4c8") and LEGACY["coder_ids"]["ctx"] == 3
    ids = {unpack_container(_data(n)).coder_id for n in CLIPS}
    assert ids == {1, 3}
    for name in CLIPS:
        c = unpack_container(_data(name))
        assert c.coder_id == LEGACY["clips"][name]["coder_id"]
        if c.coder_id == 3:
            clip, _ = _source(name)
            coded = parse_clip(_data(name), clip.skeleton)
            assert isinstance(coded.coder, Ctx1StreamCoder)
            with pytest.raises(CorruptClipError):
                CtxStreamCoder().decode(coded.payload, [coded.frames - 1] * coded.num_streams)


@pytest.mark.parametrize("kernels", [True, False], ids=["kernels", "numpy"])
@pytest.mark.parametrize("name", CLIPS)
def test_a_legacy_clip_decodes_within_its_bound(name: str, kernels: bool) -> None:
    clip, settings = _source(name)
    decoded = Decoder(use_kernels=kernels).decode(_data(name), clip.skeleton)
    assert decoded.rotations.shape[:2] == (clip.num_frames, clip.skeleton.num_joints)
    assert _max_error(clip, decoded, settings) <= settings.error_bound


def test_legacy_and_new_clips_decode_in_one_batch() -> None:
    """``decode_many`` over ctx1, zstd and today's ctx (id 4) clips together: each ctx format's
    lanes go to their own decoder, every clip meets its bound."""
    sources = [_source(n) for n in CLIPS]
    fresh = synthetic_humanoid(seed=5, frames=70, fps=30.0)
    new = Encoder(CodecSettings(coder="ctx")).encode(fresh).data
    items = [(_data(n), clip.skeleton) for n, (clip, _) in zip(CLIPS, sources)] + [(new, fresh.skeleton)]
    batch = Decoder().decode_many(items)
    assert not batch.failed
    for c, (clip, settings) in enumerate(sources + [(fresh, CodecSettings(coder="ctx"))]):
        assert _max_error(clip, batch.clip(c), settings) <= settings.error_bound


def test_a_legacy_ctx_archive_opens_verifies_decodes_and_appends(tmp_path: Path) -> None:
    root = shutil.copytree(FORMATS / "archive", tmp_path / "legacy")
    spec = LEGACY["archive"]
    settings = CodecSettings.from_dict(spec["settings"])
    archive = Archive.open(root)
    assert sorted(archive.clip_ids) == sorted(spec["clips"])
    report = archive.verify()
    assert report.ok, (report.problems, report.damaged)
    for cid in spec["clips"]:
        assert unpack_container(archive.coded_bytes(cid)).coder_id == spec["coder_id"] == 3
    originals = {cid: synthetic_humanoid(**args) for cid, args in spec["clips"].items()}
    originals["extra"] = synthetic_humanoid(seed=7, frames=50, fps=30.0, style="run")
    write_bvh(originals["extra"], tmp_path / "extra.bvh")
    append(root, [tmp_path / "extra.bvh"])  # with the archive's settings: today's ctx, id 4
    archive = Archive.open(root)
    assert unpack_container(archive.coded_bytes("extra")).coder_id == 4 and archive.verify().ok
    ids = sorted(originals)
    batch = archive.decode_many(ids)  # both ctx formats in one batch
    for c, cid in enumerate(ids):
        assert _max_error(originals[cid], archive.decode(cid), settings) <= settings.error_bound
        assert _max_error(originals[cid], batch.clip(c), settings) <= settings.error_bound


def test_the_id3_kernel_matches_its_numpy_reference(device: str) -> None:
    """``kernels.ctxcoder_v1``'s decode kernel against ``decode_numpy`` on the legacy payloads,
    whole and with a damaged byte in every lane (the same values and the same lanes failing)."""
    import warp as wp

    from mocap_archive.kernels import ctxcoder_v1

    coder = Ctx1StreamCoder(device)
    lane_counts = []
    for name in CLIPS:
        if LEGACY["clips"][name]["coder_id"] != 3:
            continue
        clip, _ = _source(name)
        coded = parse_clip(_data(name), clip.skeleton)
        n = coded.frames - 1
        lanes = coder.lanes([n] * coded.num_streams)
        buf = np.frombuffer(coded.payload, np.uint8)
        off, nb = coder.lane_table(buf, lanes.num_lanes)
        damaged = buf.copy()
        damaged[off + nb // 2] ^= 0x5A
        s = lanes.streams
        for data in (buf, damaged):
            values, status = ctxcoder_v1.decode(wp.array(data, dtype=wp.uint8, device=device),
                                                wp.array(off, dtype=wp.int64, device=device),
                                                wp.array(nb, dtype=wp.int64, device=device), lanes)
            ref, ref_status = ctxcoder_v1.decode_numpy(data, off, nb, s.start.numpy(), s.length.numpy(),
                                                       s.stride.numpy(), lanes.first_host, s.extent)
            np.testing.assert_array_equal(status.numpy(), ref_status)
            np.testing.assert_array_equal(values.numpy(), ref)
            assert np.all(ref_status == ctxcoder_v1.OK) if data is buf else np.any(ref_status == ctxcoder_v1.CORRUPT)
        lane_counts.append(lanes.num_lanes)
    assert max(lane_counts) > 1  # lanes of several streams each, laid out as today's ctx lays them


def test_ctx_now_writes_id_4_and_ctx1_only_decodes(capsys: pytest.CaptureFixture[str]) -> None:
    clip = synthetic_humanoid(seed=6, frames=40, fps=30.0)
    data = Encoder(CodecSettings(coder="ctx")).encode(clip).data
    assert unpack_container(data).coder_id == CODER_IDS["ctx"] == 4
    assert isinstance(coder_from_id(4), CtxStreamCoder) and isinstance(coder_from_id(3), Ctx1StreamCoder)
    assert "ctx1" not in coder_names() and "ctx" in coder_names()
    for refuse in (lambda: get_coder("ctx1").encode([np.arange(5)]), lambda: CodecSettings(coder="ctx1")):
        with pytest.raises(SettingsError, match="read-only legacy format.*use 'ctx'"):
            refuse()
    with pytest.raises(SystemExit) as exit_:
        cli_main(["pack", "--coder", "ctx1", "nothing", "nowhere"])
    assert exit_.value.code == 2 and "read-only legacy format" in capsys.readouterr().err


def test_a_version_1_header_keeps_its_fixed_values_and_poles() -> None:
    """A clip re-written with version 1's header (FIXED values as float64, poles as float32)
    decodes to the FIXED values of its version-2 form, bit for bit, and to the same motion up
    to the float32 poles. The legacy files above hold no FIXED joints, so this writes one."""
    from mocap_archive.codec.format import (
        ByteReader, ByteWriter, Container, decode_poles, pack_container, read_fixed,
    )
    from mocap_archive.codec.layout import RotMode

    clip = synthetic_humanoid(seed=11, frames=80, fps=30.0)
    sk = clip.skeleton
    motion = clip.motion.copy()
    for j in (5, 9):  # two joints held still: FIXED
        cols = slice(int(sk.channel_start[j]), int(sk.channel_start[j + 1]))
        motion[:, cols] = motion[0, cols] + np.array([0.5, 0.0, -12.25])[: cols.stop - cols.start]
    clip = type(clip)(sk, motion, clip.frame_time, frame_time_text=clip.frame_time_text)
    # the predictors of that time (accel and half-accel came with version 5)
    new = Encoder(CodecSettings(representation="two-angle", predictor="linear")).encode(clip).data
    c = unpack_container(new)
    coded = parse_clip(new, sk)
    assert c.version == 4 and not c.segmented  # version 2's header body; no accel predictor
    assert len(coded.fixed) and (coded.layout.rot_mode == RotMode.DIRECTION).any()
    r, w = ByteReader(c.header), ByteWriter()
    w.text(r.text())
    w.array(r.array(sk.num_joints, "u1"), "u1")
    w.array(read_fixed(r, coded.layout.fixed_predictions), "<f8")
    w.array(r.array(len(coded.layout.groups), "<u2"), "<u2")
    w.array(r.array(coded.num_streams, "u1"), "u1")
    w.ints(r.ints(coded.num_streams))
    direction = int((coded.layout.rot_mode == RotMode.DIRECTION).sum())
    w.array(decode_poles(r.array(2 * direction, "u1").reshape(-1, 2)), "<f4")
    r.done()
    old = pack_container(Container(c.coder_id, c.representation_id, c.frames, w.getvalue(), c.payload, version=1))
    legacy = parse_clip(old, sk)
    assert legacy.fixed.tobytes() == coded.fixed.tobytes()
    np.testing.assert_allclose(legacy.poles, coded.poles, atol=1e-7)
    a, b = Decoder().decode(old, sk), Decoder().decode(new, sk)
    np.testing.assert_allclose(a.rotations, b.rotations, atol=1e-5)


# ---- containers of versions 2 and 3 (commit 055dd7f, ``formats/v3``): zstd frames with their
# magic; of version 4 (commit 7d2e796, ``formats/v4``): the predictors before accel / half-accel

SETS = {v: (FORMATS / v, json.loads((FORMATS / v / "legacy.json").read_text())) for v in ("v3", "v4")}
V3_LEGACY = SETS["v3"][1]
V3_CLIPS = sorted(V3_LEGACY["clips"])
SET_CLIPS = [(v, name) for v, (_, legacy) in SETS.items() for name in sorted(legacy["clips"])]


def _set_source(version: str, name: str):
    """A clip of set ``version``: the synthetic clip it was coded from, its settings, its bytes."""
    root, legacy = SETS[version]
    spec = legacy["clips"][name]
    clip = synthetic_humanoid(**spec["synthetic"], skeleton=humanoid_skeleton(**spec["skeleton"]))
    return clip, CodecSettings.from_dict(spec["settings"]), (root / "clips" / f"{name}.mca").read_bytes()


def test_the_v3_files_are_versions_2_and_3_with_zstd1_and_ctx() -> None:
    """The set holds what it says: segmented clips in version 3, an uncut one in version 2, zstd
    payloads under coder id 1 (frames with their magic: today's zstd, id 5, refuses them)."""
    assert V3_LEGACY["written_by"].startswith("055dd7f") and V3_LEGACY["coder_ids"]["zstd"] == 1
    for name in V3_CLIPS:
        clip, _, data = _set_source("v3", name)
        c = unpack_container(data)
        assert c.coder_id == V3_LEGACY["clips"][name]["coder_id"]
        assert (c.version, c.segmented) == ((3, True) if "segmented" in name else (2, False))
        coded = parse_clip(data, clip.skeleton)
        assert coded.num_segments > 1 if c.segmented else coded.num_segments == 1
        if c.coder_id == 1:
            assert isinstance(coded.coder, Zstd1StreamCoder)
            with pytest.raises(CorruptClipError):
                ZstdStreamCoder().decode(coded.segment(0).payload, [coded.segment(0).frames - 1] * coded.num_streams)


def test_the_v4_files_are_version_4_with_the_first_three_predictors() -> None:
    """Version 4 containers (cut into segments by their flag or not), zstd (id 5) and ctx (id 4),
    every stream on last, linear or damped."""
    _, legacy = SETS["v4"]
    assert legacy["written_by"].startswith("7d2e796")
    for name in sorted(legacy["clips"]):
        clip, _, data = _set_source("v4", name)
        c = unpack_container(data)
        assert (c.version, c.coder_id, c.segmented) == (4, legacy["clips"][name]["coder_id"], "segmented" in name)
        coded = parse_clip(data, clip.skeleton)
        ids = np.concatenate([coded.segment(k).predictors for k in range(coded.num_segments)])
        assert set(ids.tolist()) <= {0, 1, 2} and len(set(ids.tolist())) > 1


@pytest.mark.parametrize("kernels", [True, False], ids=["kernels", "numpy"])
@pytest.mark.parametrize("version,name", SET_CLIPS)
def test_an_old_clip_decodes_within_its_bound_whole_and_in_part(version: str, name: str, kernels: bool) -> None:
    clip, settings, data = _set_source(version, name)
    decoder = Decoder(use_kernels=kernels)
    whole = decoder.decode(data, clip.skeleton)
    assert whole.rotations.shape[:2] == (clip.num_frames, clip.skeleton.num_joints)
    assert _max_error(clip, whole, settings) <= settings.error_bound
    part = slice(clip.num_frames // 3, clip.num_frames - 5, 3)  # across segment boundaries
    np.testing.assert_array_equal(decoder.decode(data, clip.skeleton, frames=part).rotations, whole.rotations[part])


@pytest.mark.parametrize("version,old", [("v3", {2, 3}), ("v4", {4})])
def test_an_old_archive_verifies_decodes_and_takes_todays_clips(tmp_path: Path, version: str, old: set[int]) -> None:
    """An archive of older containers (zstd id 1 in v3, id 5 in v4) opens and verifies; an
    append writes today's version (zstd id 5) beside them; one batch decodes all of them within
    their bound."""
    src, legacy = SETS[version]
    root = shutil.copytree(src / "archive", tmp_path / version)
    spec = legacy["archive"]
    settings = CodecSettings.from_dict(spec["settings"])
    archive = Archive.open(root)
    assert sorted(archive.clip_ids) == sorted(spec["clips"]) and archive.verify().ok
    versions = {cid: unpack_container(archive.coded_bytes(cid)) for cid in spec["clips"]}
    assert {c.coder_id for c in versions.values()} == {spec["coder_id"]} and {c.version for c in versions.values()} == old
    originals = {cid: synthetic_humanoid(**args) for cid, args in spec["clips"].items()}
    originals["extra"] = synthetic_humanoid(seed=8, frames=60, fps=30.0, style="walk")
    write_bvh(originals["extra"], tmp_path / "extra.bvh")
    append(root, [tmp_path / "extra.bvh"])
    archive = Archive.open(root)
    new = unpack_container(archive.coded_bytes("extra"))
    extra = parse_clip(archive.coded_bytes("extra"), archive.skeleton(archive.row("extra")["skeleton_id"]))
    newer = np.isin(extra.predictors, [5, 6]).any()  # the oldest version that holds the clip
    assert (new.version, new.coder_id) == (5 if newer else 4, CODER_IDS["zstd"]) == (new.version, 5)
    assert archive.verify().ok
    ids = sorted(originals)
    batch = archive.decode_many(ids)
    for c, cid in enumerate(ids):
        assert _max_error(originals[cid], archive.decode(cid), settings) <= settings.error_bound
        assert _max_error(originals[cid], batch.clip(c), settings) <= settings.error_bound


def test_zstd_now_writes_magicless_frames_and_zstd1_only_decodes() -> None:
    clip = synthetic_humanoid(seed=6, frames=40, fps=30.0)
    data = Encoder(CodecSettings()).encode(clip).data
    c = unpack_container(data)
    assert c.version in (4, FORMAT_VERSION) and c.coder_id == 5
    assert b"\x28\xb5\x2f\xfd" not in data  # no zstd frame keeps its magic
    assert "zstd1" not in coder_names() and "zstd" in coder_names()
    for refuse in (lambda: get_coder("zstd1").encode([np.arange(5)]),
                   lambda: get_coder("zstd1").encode_columns(np.arange(6).reshape(3, 2)),
                   lambda: CodecSettings(coder="zstd1")):
        with pytest.raises(SettingsError, match="read-only legacy format.*use 'zstd'"):
            refuse()


def test_only_version_5_clips_may_name_the_accel_predictors() -> None:
    """A clip that uses accel or half-accel is written as version 5; the same bytes labelled
    version 4 (which never had those ids) are refused."""
    from mocap_archive.codec.format import Container, pack_container
    from mocap_archive.ids import ACCEL, HALF_ACCEL

    clip = synthetic_humanoid(seed=3, frames=120, fps=120.0, style="run")
    data = Encoder(CodecSettings()).encode(clip).data
    coded = parse_clip(data, clip.skeleton)
    assert np.isin(coded.predictors, [ACCEL, HALF_ACCEL]).any()
    c = unpack_container(data)
    assert c.version == FORMAT_VERSION == 5
    as_v4 = pack_container(Container(c.coder_id, c.representation_id, c.frames, c.header, c.payload, version=4,
                                     segmented=c.segmented))
    with pytest.raises(CorruptClipError, match="unknown predictor id"):
        parse_clip(as_v4, clip.skeleton)


def test_format_version_4_writes_clips_a_version_4_reader_decodes() -> None:
    """``format_version=4`` codes with last, linear and damped only and writes version 4; by
    default each clip takes the oldest version that holds it (5 only where it names accel or
    half-accel), and refusing accel under version 4 is a settings error."""
    from mocap_archive.ids import ACCEL, HALF_ACCEL

    clip = synthetic_humanoid(seed=3, frames=120, fps=120.0, style="run")
    new = Encoder(CodecSettings()).encode(clip)
    old = Encoder(CodecSettings(format_version=4)).encode(clip)
    uses = np.isin(parse_clip(new.data, clip.skeleton).predictors, [ACCEL, HALF_ACCEL]).any()
    assert uses and unpack_container(new.data).version == 5
    coded = parse_clip(old.data, clip.skeleton)
    assert unpack_container(old.data).version == 4 and set(coded.predictors.tolist()) <= {0, 1, 2}
    assert old.size > new.size
    settings = CodecSettings(format_version=4)
    assert _max_error(clip, Decoder().decode(old.data, clip.skeleton), settings) <= settings.error_bound
    idle = synthetic_humanoid(seed=4, frames=3, fps=30.0, style="idle")  # too short for accel to pay
    short = Encoder(CodecSettings()).encode(idle).data
    assert unpack_container(short).version == (5 if np.isin(parse_clip(short, idle.skeleton).predictors,
                                                             [ACCEL, HALF_ACCEL]).any() else 4)
    for bad in (dict(format_version=3), dict(format_version=4, predictor="accel")):
        with pytest.raises(SettingsError):
            CodecSettings(**bad)
