"""The decoder's batch path: kernels against their numpy references, on the CPU and (when
present) CUDA; the layout of DecodedBatch; damaged clips in a batch.

- ``kernels.geometry``: the trig-free rotation vector vs ``rotations.rotvec_to_quat``; ``kernels.reconstruct``:
  integration vs ``kernels.predict.integrate_numpy``; geometry + FK vs the numpy decoder;
  the CPU's task sizes and a GPU's (one stream / one frame a task) give the same bits, and
  ctx clips decoded by the kernels straight into the residual rows equal their host decode;
- ``kernels.symbols``: the device expansion of zstd symbols vs the coder's numpy decode, and
  damaged escape sections flagged, not decoded;
- ``DecodedBatch``: offsets, per-clip views, DLPack, frame selections, ``errors="skip"``.
"""

from __future__ import annotations

import importlib.util
import math
from dataclasses import replace

import numpy as np
import pytest
import zstandard

from mocap_archive.codec import CodecSettings, Decoder, encode
from mocap_archive.codec.clips import parse_clip
from mocap_archive.codec.decode_batch import decode_coded, integrate_coded
from mocap_archive.errors import CorruptClipError
from mocap_archive.kernels.predict import integrate_numpy
from mocap_archive.synthetic import humanoid_skeleton, synthetic_humanoid, synthetic_library


def _clips():
    """Different skeletons, lengths and modes: local, two-angle, FIXED joints, 1 and 2 frames,
    and a clip with no coded stream at all (every joint constant)."""
    clips = synthetic_library(3, seed=11, seconds=(0.3, 0.7))
    fixed = synthetic_humanoid(seed=4, frames=30, skeleton=humanoid_skeleton(six_channel=("Spine",)))
    fixed.motion[:, 9:12] = 7.0
    still = synthetic_humanoid(seed=7, frames=25)
    still.motion[:] = still.motion[0]
    return clips + [fixed, synthetic_humanoid(seed=5, frames=1), synthetic_humanoid(seed=6, frames=2), still]


CASES = [CodecSettings(representation="local"), CodecSettings(representation="two-angle"),
         CodecSettings(representation="two-angle", predictor="ik"), CodecSettings(predictor="damped"),
         *([CodecSettings(coder="rans")] if importlib.util.find_spec("constriction") else []),  # rANS clips
         # reach the kernels as int64 rows, zstd ones as symbols (rans needs the optional constriction)
         CodecSettings(coder="ctx"),  # ctx ones decoded on the device into the rows
         CodecSettings(coder="ctx", representation="two-angle", predictor="ik")]  # ... or on the host (IK)


@pytest.fixture(scope="module")
def coded_items():
    return [(encode(c, s).data, c.skeleton) for s in CASES for c in _clips()]


# ---- kernels.reconstruct ---------------------------------------------------------------------


def test_rotvec_to_quat_matches_trig_form(device):
    import warp as wp

    from mocap_archive.kernels.geometry import rotvec_to_quat
    from mocap_archive.rotations import rotvec_to_quat as reference

    @wp.kernel
    def run(r: wp.array(dtype=wp.vec3d), out: wp.array(dtype=wp.quatd)):
        i = wp.tid()
        out[i] = rotvec_to_quat(r[i])

    rng = np.random.default_rng(3)
    axis = rng.normal(size=(4000, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.concatenate([rng.uniform(0, 2 * math.pi + 0.1, 3000), 10.0 ** rng.uniform(-12, -2, 500),
                            rng.uniform(7.9, 40.0, 499), [0.0]])  # > 8 takes the libm branch
    r = axis * angle[:, None]
    out = wp.empty(len(r), dtype=wp.quatd, device=device)
    wp.launch(run, dim=len(r), inputs=[wp.array(r, dtype=wp.vec3d, device=device)], outputs=[out], device=device)
    # CUDA contracts multiply-adds (about one more rounding of the half-angle terms)
    np.testing.assert_allclose(out.numpy(), reference(r), rtol=0, atol=2e-15 if device == "cpu" else 1e-14)


def _integration_batch(device: str, rng: np.random.Generator):
    """Random int64 streams of several 'clips' (0, 1, 2 and more frames; values near 2**62 so
    that sums wrap as in numpy), their residuals and the DecodeArrays of one integration."""
    import warp as wp

    from mocap_archive.kernels import reconstruct as K
    from mocap_archive.kernels.predict import residuals_numpy

    blocks, preds = [], []
    for c, frames in enumerate([0, 1, 2, 3, 17, 60, 45]):
        streams = int(rng.integers(1, 20))
        q = np.cumsum(rng.integers(-50, 50, size=(frames, streams)), axis=0).astype(np.int64)
        if c == 6:
            q += np.int64(2**62)
        blocks.append(q)
        preds.append(rng.integers(0, 3, streams).astype(np.int32))
    info = np.zeros((len(blocks), len(K.CLIP_FIELDS)), np.int32)
    res, base, sb = [], 0, 0
    for c, (q, p) in enumerate(zip(blocks, preds)):
        frames, streams = q.shape
        r = np.zeros((streams, frames), np.int64)
        if frames:
            r[:, 0] = q[0]
            for s in range(streams):
                r[s, 1:] = residuals_numpy(q[:, s : s + 1], int(p[s]))[:, 0]
        info[c, [K.RES_BASE, K.Q_BASE, K.STREAM_LEN, K.STREAM_START, K.STREAMS]] = base, base, frames, sb, streams
        res.append(r.ravel())
        base += r.size
        sb += streams
    up = lambda a, t: wp.array(a, dtype=t, device=device)  # noqa: E731
    empty = wp.empty(0, dtype=wp.float64, device=device)
    arrays = K.DecodeArrays(
        clip_frame_start=up(np.zeros(1, np.int32), wp.int32), clip=up(info, K.ClipInfo),
        stream_clip=up(np.repeat(np.arange(len(blocks), dtype=np.int32), [q.shape[1] for q in blocks]), wp.int32),
        predictor=up(np.concatenate(preds), wp.int32), step=up(np.ones(sb), wp.float64),
        joint_code=empty, fixed_rot=empty, base_trans=empty, pole_frame=empty, rest_axis=empty,
        num_clips=len(blocks), num_streams=sb, num_values=base, num_frames=0,
    )
    return blocks, preds, info, up(np.concatenate(res), wp.int64), arrays


@pytest.mark.parametrize("width", [None, 1, 3])
def test_integration_matches_numpy(device, width):
    """Values ``q * step`` (step 1: the integers, exactly) per clip, frame-major, for any task width."""
    import warp as wp

    from mocap_archive.kernels import reconstruct as K

    from mocap_archive.kernels.symbols import SymbolArrays

    blocks, preds, info, res, arrays = _integration_batch(device, np.random.default_rng(7))
    vals = wp.zeros(res.shape[0], dtype=wp.float64, device=device)
    rows_only = wp.full(arrays.num_streams, -1, dtype=wp.int32, device=device)
    one = lambda dtype: wp.zeros(1, dtype=dtype, device=device)  # noqa: E731
    no_symbols = SymbolArrays(one(wp.uint8), one(wp.int32), one(wp.int32), one(wp.int64), one(wp.int32))
    K.integrate_clips(arrays, res, rows_only, wp.zeros(arrays.num_streams, dtype=wp.int64, device=device),
                      no_symbols, vals, width)
    got = vals.numpy()
    for q, p, row in zip(blocks, preds, info):
        frames, streams = q.shape
        block = got[row[K.Q_BASE] : row[K.Q_BASE] + frames * streams].reshape(frames, streams)
        if frames:
            np.testing.assert_array_equal(block, integrate_numpy(q[0], _residuals(q, p), p).astype(np.float64))
        assert block.size == q.size


def test_scatter_matches_numpy(device):
    """``kernels.batch.scatter`` (a batch's first values into its residual rows on a GPU) writes
    what its numpy reference writes and leaves every other value alone."""
    import warp as wp

    from mocap_archive.kernels.batch import scatter, scatter_numpy

    rng = np.random.default_rng(3)
    base = rng.integers(-(2**40), 2**40, 1000)
    index = rng.choice(1000, 137, replace=False)
    values = rng.integers(-(2**62), 2**62, 137)
    dst = wp.array(base, dtype=wp.int64, device=device)
    scatter(dst, index, values)
    want = base.copy()
    scatter_numpy(want, index, values)
    np.testing.assert_array_equal(dst.numpy(), want)
    assert not np.array_equal(want, base)
    scatter(dst, np.zeros(0, np.int64), np.zeros(0, np.int64))  # nothing to write
    np.testing.assert_array_equal(dst.numpy(), want)


def _residuals(q: np.ndarray, preds: np.ndarray) -> np.ndarray:
    from mocap_archive.kernels.predict import residuals_numpy

    return np.stack([residuals_numpy(q[:, s : s + 1], int(p))[:, 0] for s, p in enumerate(preds)], axis=1)


@pytest.mark.parametrize("ctx_host_below", [0, 1 << 40], ids=["ctx-lanes-on-device", "ctx-lanes-on-host"])
def test_decode_matches_numpy_reference(device, coded_items, ctx_host_below, monkeypatch):
    """Every mode (local, two-angle, IK, FIXED joints, 1-2 frames) against the numpy walk + FK,
    to round-off (two-angle joints' swing normalisation amplifies it to about 1e-12). On a GPU,
    ctx lanes decode there or (a small batch: ``CTX_HOST_BELOW``) on the host."""
    from mocap_archive.codec import device_entropy as DE

    monkeypatch.setattr(DE, "CTX_HOST_BELOW", ctx_host_below)
    batch = Decoder().decode_many(coded_items, device=device)
    assert not batch.failed
    ref = Decoder(use_kernels=False)
    for (data, sk), got in zip(coded_items, batch):
        want = ref.decode(data, sk)
        assert got.num_frames == parse_clip(data, sk).frames
        assert got.rotations.shape == want.rotations.shape
        np.testing.assert_allclose(got.rotations, want.rotations, rtol=0, atol=1e-10)
        np.testing.assert_allclose(got.translations, want.translations, rtol=0, atol=1e-12)
        pos, rot = want.world()
        np.testing.assert_allclose(got.positions, pos, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got.world_rotations, rot, rtol=0, atol=1e-10)


def test_devices_and_task_sizes_agree(coded_items, monkeypatch):
    """The CPU's decomposition (8 streams, 64 frames a task) with residuals decoded by numpy,
    and a GPU's (1 and 1, escapes counted, scanned and decoded in parallel) reading the zstd
    symbols, give the same bits on the CPU; CUDA agrees to round-off (it may contract
    multiply-adds differently)."""
    from mocap_archive.codec import device_entropy as DE
    from mocap_archive.kernels import reconstruct as K

    dec = Decoder()
    coded = [dec.parse(*item) for item in coded_items]
    sels = [None] * len(coded)
    cpu = decode_coded(coded, sels, "cpu", world=True, workspace=None, zstd_symbols=False)
    orig_i, orig_r = K.integrate_clips, K.reconstruct
    monkeypatch.setattr(K, "integrate_clips", lambda *a, width=None, **k: orig_i(*a, width=1, **k))
    monkeypatch.setattr(K, "reconstruct", lambda a, v, *o, block=None, **k: orig_r(a, v, *o, block=1, **k))
    orig_e = DE.decode_escapes
    monkeypatch.setattr(DE, "decode_escapes", lambda *a, **k: orig_e(*a, serial=False, **k))
    gpu_like = decode_coded(coded, sels, "cpu", world=True, workspace=None, zstd_symbols=True)
    monkeypatch.undo()
    for name in ("rotations", "translations", "positions", "world_rotations"):
        np.testing.assert_array_equal(cpu.host(name), gpu_like.host(name))
    import warp as wp

    if wp.get_cuda_device_count() > 0:
        cuda = decode_coded(coded, sels, "cuda", world=True, workspace=None)
        for name in ("rotations", "translations", "positions", "world_rotations"):
            np.testing.assert_allclose(cuda.host(name), cpu.host(name), rtol=0, atol=1e-9)


@pytest.mark.parametrize("reuse", [False, True], ids=["new-arrays", "workspace"])
def test_cpu_launches_split_over_cores_agree(coded_items, reuse, monkeypatch):
    """Integration and reconstruction split into three concurrent launches over consecutive
    task ranges (``kernels.launch``; recorded ones with a workspace) give the bits of one launch."""
    from mocap_archive.codec.decode_batch import Workspace
    from mocap_archive.kernels import reconstruct as K

    dec = Decoder()
    coded = [dec.parse(*item) for item in coded_items]
    sels = [None] * len(coded)
    kept = []  # every output stays alive: a freed one's memory could come back holding the answer

    def run(parts: int):
        monkeypatch.setattr(K, "cpu_parts", lambda dev, work, grain, tasks: min(parts, tasks))
        ws = Workspace.for_device("cpu") if reuse else None
        out = [decode_coded(coded, sels, "cpu", world=True, workspace=ws) for _ in range(2)]  # recorded, then reused
        kept.append((ws, out))
        return {name: out[1].host(name) for name in ("rotations", "translations", "positions", "world_rotations")}

    one, three = run(1), run(3)
    for name, want in one.items():
        assert want.size
        np.testing.assert_array_equal(three[name], want)


# ---- kernels.symbols -------------------------------------------------------------------------


def _escaping_clip():
    """A clip coded so finely that its residuals need escapes (|v| >= 128)."""
    clip = synthetic_humanoid(seed=9, frames=40)
    data = encode(clip, CodecSettings(error_bound=1e-7, representation="local")).data
    coded = parse_clip(data, clip.skeleton)
    frames = coded.coder.group_frames(coded.payload, [coded.frames - 1] * coded.num_streams)
    assert any(len(content) > len(idx) * (coded.frames - 1) for idx, content in frames), "no escapes"
    return coded, frames


def _repacked(coded, frames, edit):
    """``coded`` with its zstd frames' contents passed through ``edit(contents)``."""
    nhead = (coded.num_streams + 3) // 4
    cctx = zstandard.ZstdCompressor(level=3, write_content_size=True)
    body = b"".join(cctx.compress(bytes(c)) for c in edit([bytearray(c.tobytes()) for _, c in frames]))
    return replace(coded, payload=coded.payload[:nhead] + body)


@pytest.mark.parametrize("serial", [True, False])
def test_device_symbols_match_host_decode(device, serial, monkeypatch):
    from mocap_archive.codec import device_entropy as DE

    orig_e = DE.decode_escapes
    monkeypatch.setattr(DE, "decode_escapes", lambda *a, **k: orig_e(*a, serial=serial, **k))
    coded, _ = _escaping_clip()
    on_host = integrate_coded([coded], [coded.frames], device, None, zstd_symbols=False)
    on_device = integrate_coded([coded, coded], [coded.frames, 7], device, None, zstd_symbols=True)
    assert not on_host.failed and not on_device.failed
    values = on_device.vals.numpy()
    np.testing.assert_array_equal(values[: on_host.vals.shape[0]], on_host.vals.numpy())
    np.testing.assert_array_equal(values[on_host.vals.shape[0] :], on_host.vals.numpy()[: 7 * coded.num_streams])


@pytest.mark.parametrize("serial", [True, False])
@pytest.mark.parametrize("damage", ["truncated varint", "missing escape", "trailing byte", "overlong varint"])
def test_damaged_escape_sections_are_flagged(device, damage, serial, monkeypatch):
    """What the numpy decoder refuses, the symbol kernels flag (the CPU's serial kernel and the
    parallel one alike): the clip fails, its batch neighbour decodes as alone."""
    from mocap_archive.codec import device_entropy as DE

    orig_e = DE.decode_escapes
    monkeypatch.setattr(DE, "decode_escapes", lambda *a, **k: orig_e(*a, serial=serial, **k))
    coded, frames = _escaping_clip()
    g = next(k for k, (idx, c) in enumerate(frames) if len(c) > len(idx) * (coded.frames - 1))

    def edit(contents):
        c = contents[g]
        if damage == "truncated varint":
            c[-1] |= 0x80
        elif damage == "missing escape":
            del c[-1]
        elif damage == "trailing byte":
            c.append(0)
        else:
            c[-1:] = bytes([c[-1] | 0x80, 0x00])  # a needless zero continuation byte
        return contents

    bad = _repacked(coded, frames, edit)
    with pytest.raises(CorruptClipError):
        bad.integers()
    good_clip = synthetic_humanoid(seed=2, frames=20)
    good = parse_clip(encode(good_clip).data, good_clip.skeleton)
    for zstd_symbols in (True, False):
        batch = decode_coded([bad, good], [None, None], device, world=False, workspace=None, zstd_symbols=zstd_symbols)
        assert list(batch.failed) == [0]
        assert batch.frames.tolist() == [0, good.frames]
        alone = Decoder(use_kernels=False).decode(encode(good_clip).data, good_clip.skeleton)
        np.testing.assert_allclose(batch.clip(1).rotations, alone.rotations, rtol=0, atol=1e-12)


# ---- DecodedBatch -----------------------------------------------------------------------------


def test_batch_layout_views_and_dlpack(coded_items):
    batch = Decoder().decode_many(coded_items[:6])
    frames = [parse_clip(d, sk).frames for d, sk in coded_items[:6]]
    joints = [sk.num_joints for _, sk in coded_items[:6]]
    assert batch.frames.tolist() == frames
    assert np.diff(batch.sample_start).tolist() == [f * j for f, j in zip(frames, joints)]
    assert np.diff(batch.joint_start).tolist() == joints
    for c, (_, sk) in enumerate(coded_items[:6]):
        np.testing.assert_array_equal(batch.parents[batch.joint_start[c] : batch.joint_start[c + 1]], sk.parents)
        one = batch.clip(c)
        a, b = batch.sample_start[c], batch.sample_start[c + 1]
        assert np.shares_memory(one.rotations, batch.host("rotations"))
        np.testing.assert_array_equal(one.positions.reshape(-1, 3), batch.host("positions")[a:b])
    # DLPack: the consumer sees (N, 4) / (N, 3) float64 without a copy (numpy stands in for torch)
    rot = np.from_dlpack(batch.rotations)
    assert rot.shape == (batch.sample_start[-1], 4) and rot.dtype == np.float64
    assert np.shares_memory(rot, batch.host("rotations"))
    assert np.from_dlpack(batch.positions).shape == (batch.sample_start[-1], 3)


@pytest.mark.parametrize("coder", ["zstd", "ctx"])
@pytest.mark.parametrize("frames", [slice(5, 15), slice(None, None, 3), slice(20, 2, -4), slice(40, 50), slice(0, 1)])
def test_frame_selections(device, frames, coder):
    clip = synthetic_humanoid(seed=12, frames=33)
    data = encode(clip, CodecSettings(representation="two-angle", coder=coder)).data
    want = Decoder(use_kernels=False).decode(data, clip.skeleton, frames)
    got = Decoder().decode_many([(data, clip.skeleton)] * 2, [frames, None], device=device)
    part = got.clip(0)
    assert part.num_frames == want.num_frames == len(range(33)[frames])
    np.testing.assert_allclose(part.rotations, want.rotations, rtol=0, atol=1e-10)
    assert got.clip(1).num_frames == 33
    if device == "cpu":
        one = Decoder().decode(data, clip.skeleton, frames)
        np.testing.assert_array_equal(one.rotations, part.rotations)


def test_errors_skip_names_damaged_clips(coded_items):
    items = list(coded_items[:4])
    data, sk = items[1]
    items[1] = (data[:-3] + bytes(3), sk)  # checksum no longer matches
    with pytest.raises(CorruptClipError, match="clip 1"):
        Decoder().decode_many(items)
    batch = Decoder().decode_many(items, errors="skip")
    assert list(batch.failed) == [1] and "checksum" in batch.failed[1]
    assert batch.frames[1] == 0 and len(batch) == 4
    alone = Decoder().decode(*items[2])
    np.testing.assert_array_equal(batch.clip(2).rotations, alone.rotations)
    assert batch.clip(1).num_frames == 0


def test_reused_decoder_buffers_and_launches(coded_items):
    """One CPU decoder keeps its buffers and recorded launches across clips of other sizes and
    layouts: each decode equals a fresh decoder's, and no output outlives its caller."""
    import gc
    import weakref

    dec = Decoder()
    order = [0, 5, 3, 0, len(coded_items) - 1, 2]
    for i in order:
        got = dec.decode(*coded_items[i])
        want = Decoder().decode(*coded_items[i])
        np.testing.assert_array_equal(got.rotations, want.rotations)
        np.testing.assert_array_equal(got.translations, want.translations)
    alive = weakref.ref(got.rotations)
    del got
    gc.collect()
    assert alive() is None


@pytest.mark.parametrize("frames", [65282, 2**32 - 1])  # past the payload; past int32 indexing
@pytest.mark.parametrize("coder", ["zstd", "ctx"])
def test_a_frame_count_the_payload_does_not_hold_is_an_error(device, coder, frames):
    """A container whose frame count was changed and its checksum made to match (as the fuzzer's
    resealed target does) is refused as damaged, alone and beside good clips, on every device;
    the damaged clip is integrated by no kernel (it once read past its rows)."""
    from mocap_archive.codec.format import pack_container, unpack_container

    clips = synthetic_library(3, seed=21)
    datas = [encode(c, CodecSettings(coder=coder)).data for c in clips]
    bad = pack_container(replace(unpack_container(datas[1]), frames=frames))
    with pytest.raises(CorruptClipError):
        Decoder().decode(bad, clips[1].skeleton)
    items = [(datas[0], clips[0].skeleton), (bad, clips[1].skeleton), (datas[2], clips[2].skeleton)]
    batch = Decoder().decode_many(items, device=device, errors="skip")
    assert list(batch.failed) == [1]
    # the CPU's bits exactly; CUDA contracts multiply-adds its own way (two-angle joints' swing
    # normalisation takes that to about 1e-12, see the test of CPU and GPU agreement above)
    atol = 0.0 if device == "cpu" else 1e-12
    for c in (0, 2):
        want = Decoder().decode(datas[c], clips[c].skeleton)
        np.testing.assert_allclose(batch.clip(c).rotations, want.rotations, rtol=0, atol=atol)
