"""The encoder's stages and kernels: every Warp stage against its numpy twin, and the
batched encoder's bytes.

- ``kernels.quantize``: q and per-frame errors of one trial vs ``quantize_numpy``;
- ``kernels.predict``: predictor choice, residuals and integration vs the numpy functions;
- ``Encoder.encode_batch``: the same bytes on numpy and on a Warp device, decoding within
  the bound.
"""

from __future__ import annotations

import numpy as np
import pytest

from mocap_archive.clip import Clip
from mocap_archive.codec import CodecSettings, Encoder, decode
from mocap_archive.codec.encoder import _groups
from mocap_archive.codec.layout import RotMode, TransMode
from mocap_archive.codec.stages import analyse, plan
from mocap_archive.codec.format import decode_step, encode_step
from mocap_archive.errors import MocapArchiveError
from mocap_archive.ids import ACCEL, DAMPED, HALF_ACCEL, LAST, LINEAR, TEMPORAL_PREDICTORS
from mocap_archive.kernels.fk import fk_numpy
from mocap_archive.kernels.predict import (
    StreamLayout,
    choose_predictors,
    choose_predictors_numpy,
    integrate_numpy,
    residuals_numpy,
)
from mocap_archive.kernels.quantize import quantize, quantize_numpy
from mocap_archive.metrics import shell_vertices
from mocap_archive.skeleton import POSITION_CHANNELS, Skeleton
from mocap_archive.synthetic import humanoid_skeleton, synthetic_humanoid

ERR_TOL = 1e-9

SETTINGS = [
    ("local", "position"),
    ("local", "shell"),
    ("two-angle", "position"),
    ("two-angle", "shell"),
]


def multi_root_skeleton() -> Skeleton:
    """The 6-channel-spine humanoid plus a second root (a 6-channel prop with one link)."""
    base = humanoid_skeleton(rotation_order="ZYX", six_channel=("Spine", "LeftShoulder"))
    rot = ("Zrotation", "Yrotation", "Xrotation")
    j = base.num_joints
    return Skeleton(
        names=base.names + ("Prop", "Prop/End Site"),
        parents=np.concatenate([base.parents, [-1, j]]),
        offsets=np.concatenate([base.offsets, [[30.0, 90.0, 5.0], [0.0, 0.0, 20.0]]]),
        channels=base.channels + (POSITION_CHANNELS + rot, ()),
        end_site=np.concatenate([base.end_site, [False, True]]),
    )


def with_fixed_joint(clip: Clip, joint: str) -> Clip:
    """``clip`` with ``joint``'s rotation held at its first frame's value (a FIXED joint)."""
    sk = clip.skeleton
    j = sk.index(joint)
    start = int(sk.channel_start[j])
    cols = [start + k for k, c in enumerate(sk.channels[j]) if c.endswith("rotation")]
    motion = clip.motion.copy()
    motion[:, cols] = motion[0, cols] + np.array([10.0, -20.0, 5.0])
    return Clip(sk, motion, clip.frame_time, source=f"{clip.source}+fixed")


@pytest.fixture(scope="module")
def clips() -> list[Clip]:
    fingers = humanoid_skeleton(fingers=True, rotation_order="XYZ", scale=0.9)
    out = [
        synthetic_humanoid(seed=1, frames=40, fps=60.0, style="walk"),
        synthetic_humanoid(seed=2, frames=25, fps=30.0, style="run", skeleton=fingers),
        synthetic_humanoid(seed=3, frames=33, fps=120.0, style="idle", skeleton=multi_root_skeleton()),
        synthetic_humanoid(seed=4, frames=1, fps=60.0, style="walk"),  # a single frame
    ]
    out.append(with_fixed_joint(synthetic_humanoid(seed=5, frames=30, style="run"), "LeftForeArm"))
    return out


def test_fixture_covers_the_modes(clips):
    a = analyse(clips)
    layouts = [cl.layout for rep in ("local", "two-angle") for cl in plan(a, CodecSettings(), rep).layouts]
    rot = np.concatenate([lay.rot_mode for lay in layouts])
    trans = np.concatenate([lay.trans_mode for lay in layouts])
    assert set(rot.tolist()) == {RotMode.NONE, RotMode.FIXED, RotMode.LOCAL, RotMode.DIRECTION}
    assert set(trans.tolist()) == {TransMode.NONE, TransMode.FIXED, TransMode.CODED}
    assert len(clips[2].skeleton.roots) == 2


# ---- kernels.quantize ---------------------------------------------------------------------


def trial_steps(p, gains) -> np.ndarray:
    """Per-stream steps of one trial with a gain per clip."""
    codes = encode_step(p.base_steps * np.asarray(gains)[p.group_clip()])
    return decode_step(codes)[p.stream_group]


@pytest.mark.parametrize("representation,metric", SETTINGS)
def test_quantize_kernel_matches_numpy(device, clips, representation, metric):
    settings = CodecSettings(representation=representation, metric=metric)
    ref = plan(analyse(clips), settings, representation)
    dev = plan(analyse(clips, device), settings, representation)
    np.testing.assert_allclose(dev.device_batch.arrays.cont.numpy(), ref.batch.cont, rtol=0, atol=1e-12)
    steps = trial_steps(ref, [1.0, 2.5, 7.0, 3.3, 12.0])
    shell = settings.shell_distance if metric == "shell" else 0.0
    want = quantize_numpy(ref.batch, steps, shell_distance=shell)
    got = quantize(dev.device_batch, steps, shell_distance=shell)
    np.testing.assert_array_equal(got.q.numpy(), want.q)
    np.testing.assert_allclose(got.frame_err.numpy(), want.frame_err, rtol=0, atol=ERR_TOL)
    np.testing.assert_allclose(got.clip_err.numpy(), want.clip_err, rtol=0, atol=ERR_TOL)
    np.testing.assert_allclose(got.frame_pos_sum.numpy(), want.frame_pos_sum, rtol=0, atol=ERR_TOL)


@pytest.mark.parametrize("metric", ["position", "shell"])
def test_quantize_limit_cuts_only_failing_clips(device, clips, metric):
    """With a limit, clips within it get exactly the outputs of a full trial; clips beyond it
    still report an error beyond it (a failing trial may stop early, never pass)."""
    settings = CodecSettings(representation="two-angle", metric=metric)
    p = plan(analyse(clips, device), settings, "two-angle")
    shell = settings.shell_distance if metric == "shell" else 0.0
    steps = trial_steps(p, [1.0, 6.0, 2.0, 3.0, 9.0])
    full = quantize(p.device_batch, steps, shell_distance=shell)
    full_err = full.clip_err.numpy()
    limit = np.sort(full_err)[len(full_err) // 2] * np.ones(len(clips))  # some pass, some fail
    cut = quantize(p.device_batch, steps, shell_distance=shell, limit=limit)
    passing = full_err <= limit
    assert passing.any() and not passing.all()
    np.testing.assert_array_equal(cut.clip_err.numpy() <= limit, passing)
    np.testing.assert_array_equal(cut.clip_err.numpy()[passing], full_err[passing])
    for c in np.flatnonzero(passing):
        v0, v1 = p.batch.value_start[c], p.batch.value_start[c + 1]
        f0, f1 = p.batch.frame_start[c], p.batch.frame_start[c + 1]
        np.testing.assert_array_equal(cut.q.numpy()[v0:v1], full.q.numpy()[v0:v1])
        np.testing.assert_array_equal(cut.frame_pos_sum.numpy()[f0:f1], full.frame_pos_sum.numpy()[f0:f1])


def test_hemisphere_sign_tells_the_hemisphere():
    """The trig-free hemisphere test agrees with the dot product with the true local rotation
    for rotations of any angle in [0, 2 pi), perturbed by up to 0.5 rad, of either sign."""
    from mocap_archive.kernels.quantize import hemisphere_sign_numpy
    from mocap_archive.rotations import quat_mul, rotvec_to_quat

    rng = np.random.default_rng(3)
    n = 20000
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    r = axis * rng.uniform(0.0, 2.0 * np.pi, size=(n, 1))
    r[:100] *= 1e-9  # near identity
    true_local = rotvec_to_quat(r)
    wobble = rng.normal(size=(n, 3))
    wobble *= rng.uniform(0.0, 0.5, size=(n, 1)) / np.linalg.norm(wobble, axis=1, keepdims=True)
    target = quat_mul(rotvec_to_quat(wobble), true_local) * rng.choice([-1.0, 1.0], size=(n, 1))
    np.testing.assert_array_equal(hemisphere_sign_numpy(target, r) < 0, np.sum(target * true_local, axis=-1) < 0)


def test_quantize_numpy_measures_the_decoded_clip(clips):
    """The numpy twin's error is the error of what the decoder reconstructs from its integers."""
    settings = CodecSettings(representation="two-angle", metric="shell")
    p = plan(analyse(clips), settings, "two-angle")
    steps = trial_steps(p, [3.0] * len(clips))
    out = quantize_numpy(p.batch, steps, shell_distance=settings.shell_distance)
    from mocap_archive.codec.reconstruct import reconstruct

    for c, (clip, q) in enumerate(zip(clips, p.batch.split_values(out.q))):
        s0, s1 = p.batch.stream_start[c], p.batch.stream_start[c + 1]
        lrot, ltrans = reconstruct(p.layouts[c].layout, q * steps[s0:s1], p.fixed[c], p.poles[c])
        gpos, grot = fk_numpy(clip.skeleton.parents, lrot, ltrans)
        tpos, trot = clip.world()
        d = shell_vertices(gpos, grot, settings.shell_distance) - shell_vertices(tpos, trot, settings.shell_distance)
        assert abs(np.linalg.norm(d, axis=-1).max(initial=0.0) - out.clip_err[c]) <= ERR_TOL


def test_quantize_skips_inactive_clips(warp_cpu, clips):
    p = plan(analyse(clips[:2], warp_cpu), CodecSettings(), "two-angle")
    batch = p.device_batch
    steps = np.full(batch.num_streams, 0.01)
    out = quantize(batch, steps, np.array([False, True]))
    assert out.clip_err.numpy()[0] == 0.0 and out.clip_err.numpy()[1] > 0.0
    assert not np.any(p.batch.split_values(out.q.numpy())[0])
    with pytest.raises(ValueError, match="step"):
        quantize(batch, np.zeros(batch.num_streams + 1))
    with pytest.raises(ValueError, match="limit"):
        quantize(batch, steps, limit=np.ones(3))


# ---- kernels.predict ----------------------------------------------------------------------


def random_streams(seed: int) -> list[np.ndarray]:
    """Seeded int64 (F, S) blocks: random walks, constants, ramps, jumps of any size, short and
    empty clips."""
    rng = np.random.default_rng(seed)
    blocks = []
    for c in range(24):
        frames = [0, 1, 2][c] if c < 3 else int(rng.integers(3, 60))
        streams = int(rng.integers(1, 7))
        kind = c % 5
        if kind == 4:  # jumps far beyond the cost table
            q = rng.integers(-(2**40), 2**40, size=(frames, streams)) >> rng.integers(0, 40, size=(frames, streams))
        elif kind == 0:
            q = np.cumsum(rng.integers(-9, 10, size=(frames, streams)), axis=0)
        elif kind == 1:
            q = np.cumsum(np.cumsum(rng.integers(-2, 3, size=(frames, streams)), axis=0), axis=0)
        elif kind == 2:
            q = np.broadcast_to(rng.integers(-1000, 1000, size=streams), (frames, streams)).copy()
        else:
            q = (np.arange(frames)[:, None] * rng.integers(-5, 6, size=streams)) + rng.integers(-(2**40), 2**40)
        blocks.append(q.astype(np.int64))
    return blocks


def frame_major_layout(blocks: list[np.ndarray], device) -> tuple[np.ndarray, StreamLayout]:
    flat = np.concatenate([b.ravel() for b in blocks])
    starts, lengths, strides, base = [], [], [], 0
    for b in blocks:
        f, s = b.shape
        starts += [base + k for k in range(s)]
        lengths += [f] * s
        strides += [s] * s
        base += f * s
    return flat, StreamLayout(starts, lengths, strides, device=device)


@pytest.mark.parametrize("forced", [None, *TEMPORAL_PREDICTORS])
def test_predictor_kernels_match_numpy(device, forced):
    import warp as wp

    blocks = random_streams(seed=5)
    flat, layout = frame_major_layout(blocks, device)
    r, ids, cost = choose_predictors(wp.array(flat, dtype=wp.int64, device=device), layout, forced)
    r, ids, cost = r.numpy(), ids.numpy(), cost.numpy()
    k = off = 0
    for q in blocks:
        f, s = q.shape
        if forced is None:
            ref_ids, ref_r = choose_predictors_numpy(q)
        else:
            ref_ids, ref_r = np.full(s, forced, np.uint8), residuals_numpy(q, forced)
        got = r[off : off + f * s].reshape(f, s)
        np.testing.assert_array_equal(ids[k : k + s], ref_ids)
        np.testing.assert_array_equal(got[1:], ref_r)
        np.testing.assert_array_equal(got[:1], q[:1])
        back = integrate_numpy(q[0], ref_r, ref_ids) if f else q
        np.testing.assert_array_equal(back, q)
        k += s
        off += f * s


def test_predictor_costs_match_numpy(device):
    import warp as wp
    from mocap_archive.kernels.predict import residual_cost

    blocks = random_streams(seed=9)
    flat, layout = frame_major_layout(blocks, device)
    _, _, cost = choose_predictors(wp.array(flat, dtype=wp.int64, device=device), layout)
    ref = np.concatenate(
        [np.stack([residual_cost(residuals_numpy(q, p)) for p in TEMPORAL_PREDICTORS], axis=1) for q in blocks]
    )
    np.testing.assert_array_equal(cost.numpy(), ref)


def test_predictors_predict_the_delta_their_taps_say():
    """Each predictor's residuals, against its definition written out in q: last q[n-1], linear
    2 q[n-1] - q[n-2], damped q[n-1] + floor(d1 / 2), accel and half-accel q[n-1] plus d1 and
    7/8 or 1/2 of d1 - d2 (rounded half up); frame 1 predicted by q[0], frame 2 with d2 = 0."""
    rng = np.random.default_rng(4)
    q = np.cumsum(np.cumsum(rng.integers(-50, 51, size=(40, 6)), axis=0), axis=0).astype(np.int64)
    d = np.diff(q, axis=0)
    d1 = np.vstack([np.zeros((1, 6), np.int64), d[:-1]])
    d2 = np.vstack([np.zeros((2, 6), np.int64), d[:-2]])
    expected = {
        LAST: np.zeros_like(d1), LINEAR: d1, DAMPED: np.floor_divide(d1, 2),
        ACCEL: np.floor(d1 + 0.875 * (d1 - d2) + 0.5).astype(np.int64),
        HALF_ACCEL: np.floor(d1 + 0.5 * (d1 - d2) + 0.5).astype(np.int64),
    }
    assert set(expected) == set(TEMPORAL_PREDICTORS)
    for pid, pred in expected.items():
        r = residuals_numpy(q, pid)
        np.testing.assert_array_equal(r[1:], (d - pred)[1:])
        np.testing.assert_array_equal(r[0], d[0])
        np.testing.assert_array_equal(integrate_numpy(q[0], r, np.full(6, pid)), q)


def test_residual_cost_is_log2_in_fixed_point():
    """Each residual costs log2(1 + 2|r|) bits: to the unit for |r| < 1024, at most 0.0014 bit
    short of it above (top 11 bits of 1 + 2|r|), for residuals up to 2^62."""
    from mocap_archive.kernels.predict import COST_UNIT, residual_units

    powers = np.int64(1) << np.arange(10, 62)
    r = np.concatenate([np.arange(-1500, 1500), powers, 3 * powers[:50] + 7])
    exact = np.log2(1.0 + 2.0 * np.abs(r).astype(np.float64))
    got = residual_units(r) / COST_UNIT
    small = np.abs(r) < 1024
    assert np.all(np.abs(got[small] - exact[small]) <= 0.5 / COST_UNIT + 1e-12)
    assert np.all(got[~small] <= exact[~small] + 1e-12) and np.all(got[~small] >= exact[~small] - 0.0014)


def test_stride_one_layout(device):
    import warp as wp

    rng = np.random.default_rng(2)
    lengths = [5, 0, 17, 1, 30]
    flat = np.cumsum(rng.integers(-4, 5, size=sum(lengths))).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    layout = StreamLayout(starts, lengths, np.ones(len(lengths)), device=device)
    r, ids, _ = choose_predictors(wp.array(flat, dtype=wp.int64, device=device), layout)
    for s, n, pid in zip(starts, lengths, ids.numpy()):
        q = flat[s : s + n, None]
        ref_ids, ref_r = choose_predictors_numpy(q)
        assert pid == ref_ids[0]
        np.testing.assert_array_equal(r.numpy()[s + 1 : s + n], ref_r[:, 0])


# ---- the batched encoder --------------------------------------------------------------------


def decoded_error(enc: Encoder, clip: Clip, data: bytes) -> float:
    """Max error of the bounded metric between ``clip`` and its decoded bytes (numpy decoder)."""
    dec = decode(data, clip.skeleton)
    gpos, grot = fk_numpy(clip.skeleton.parents, dec.rotations, dec.translations)
    tpos, trot = clip.world()
    s = enc.settings
    if s.metric == "shell":
        gpos, tpos = shell_vertices(gpos, grot, s.shell_distance), shell_vertices(tpos, trot, s.shell_distance)
    return float(np.linalg.norm((gpos - tpos).reshape(clip.num_frames, -1, 3), axis=-1).max())


@pytest.mark.parametrize("representation,metric", SETTINGS)
def test_device_encoder_gives_the_numpy_bytes(device, clips, representation, metric):
    enc = Encoder(CodecSettings(representation=representation, metric=metric))
    eps = enc.settings.error_bound
    got = enc.encode_batch(clips, device)
    ref = enc.encode_batch(clips)
    assert len(got) == len(clips)
    for clip, res, want in zip(clips, got, ref):
        assert not isinstance(res, Exception), res
        assert res.frames == clip.num_frames and res.joints == clip.skeleton.num_joints
        assert res.max_error <= eps
        assert decoded_error(enc, clip, res.data) <= eps
        if device == "cpu":  # the very operations of the twins: the same bytes
            assert res.data == want.data
            assert res.gain == want.gain
            assert abs(res.max_error - want.max_error) <= ERR_TOL
            assert abs(res.mean_position_error - want.mean_position_error) <= ERR_TOL
    # CUDA fuses multiply-adds and has its own transcendentals: last-bit differences can flip a
    # rounding tie or a degenerate pole (a joint whose link barely moves), giving another valid
    # coding; real clips come out identical (benchmarks/cross_device.py), the bound always holds


def test_search_verifies_every_gain_in_few_trials(device, clips):
    """Each clip's gain is its best passing trial: its error within the bound, at most
    TRIALS trials and the gain-1 fallback, the same gains and trials on numpy and on the
    device."""
    from mocap_archive.codec.stages import search_gains
    from mocap_archive.codec.stages.search import MARGIN, TRIALS

    settings = CodecSettings(representation="two-angle")
    ref = search_gains(plan(analyse(clips), settings, "two-angle"), settings)
    got = search_gains(plan(analyse(clips, device), settings, "two-angle"), settings)
    np.testing.assert_array_equal(got.gains, ref.gains)
    np.testing.assert_array_equal(got.trials, ref.trials)
    assert np.all(got.clip_err <= settings.error_bound * MARGIN) and not got.failed.any()
    assert np.all(got.trials <= TRIALS + 1) and np.all(got.gains >= 1.0)
    assert np.any(got.gains > 1.0)


def test_search_shrinks_below_gain_one_when_it_fails(device, clips):
    """Steps made for joint positions but verified on shell vertices break the bound at gain
    1: the search shrinks the gain until a trial passes, then climbs from there."""
    from mocap_archive.codec.stages import search_gains
    from mocap_archive.codec.stages.search import MARGIN, TRIALS

    shell = CodecSettings(representation="local", metric="shell", shell_distance=100.0)
    p = plan(analyse(clips[:2], device), CodecSettings(representation="local"), "local")
    q = search_gains(p, shell)
    assert not q.failed.any() and np.all(q.gains < 1.0)
    assert np.all(q.trials >= TRIALS + 3)  # failed search, failed gain 1, a shrunk pass, a climb
    assert np.all(q.clip_err <= shell.error_bound * MARGIN)
    ref = search_gains(plan(analyse(clips[:2]), CodecSettings(representation="local"), "local"), shell)
    np.testing.assert_array_equal(q.gains, ref.gains)


@pytest.mark.parametrize("metric", ["position", "shell"])
def test_search_gives_up_on_a_clip_that_never_passes(device, clips, metric):
    """A clip whose errors are NaN in one frame (a truth no trial can meet) fails alone, after
    a bounded number of trials, on numpy and on the device; the other clip is searched as
    usual."""
    import warp as wp

    from mocap_archive.codec.stages import search_gains

    settings = CodecSettings(representation="local", metric=metric)
    for dev in (None, device):
        p = plan(analyse(clips[:2], dev), settings, "local")
        row = p.batch.sample_start[1] + 7
        if dev is None:
            p.batch.true_pos[row] = np.nan
        else:
            pos = p.device_batch.arrays.true_pos.numpy()
            pos[row] = np.nan
            wp.copy(p.device_batch.arrays.true_pos, wp.array(pos, dtype=wp.vec3d, device=dev))
        q = search_gains(p, settings)
        assert q.failed.tolist() == [False, True]
        assert q.gains[0] > 1.0 and q.trials[1] < 20


@pytest.mark.parametrize("predictor", ["auto", "ik"])
def test_device_coded_payloads_equal_the_per_clip_coder(device, clips, predictor):
    """With the ctx coder the code stage codes every clip on the device straight from the
    residual array (IK clips on the host); each payload equals the per-clip coder's bytes of
    the same residuals, and the clips decode within the bound."""
    from mocap_archive.codec.format import unpack_container
    from mocap_archive.codec.stages import code, predict, search_gains

    settings = CodecSettings(coder="ctx", predictor=predictor, representation="two-angle")
    enc = Encoder(settings)
    predicted = predict(search_gains(plan(analyse(clips, device), settings, "two-angle"), settings), settings)
    coded = code(predicted, enc.coder, settings.error_bound)
    for c, (clip, res) in enumerate(zip(clips, coded)):
        parts = predicted.clip_streams(c, predicted.host_residuals()[c])
        assert unpack_container(res.data).payload == b"".join(enc.coder.encode_columns(s) for _, s in parts)
        assert decoded_error(enc, clip, res.data) <= settings.error_bound


def test_bad_clip_yields_error_entry(warp_cpu, clips):
    enc = Encoder(CodecSettings(representation="two-angle"))
    empty = Clip(clips[0].skeleton, np.zeros((0, clips[0].skeleton.num_channels)), 1 / 60, source="empty")
    batch = [clips[0], empty, clips[2]]
    got = enc.encode_batch(batch, warp_cpu, max_frames=50)  # also splits into groups
    assert isinstance(got[1], MocapArchiveError) and "no frames" in str(got[1])
    for clip, res in zip((clips[0], clips[2]), (got[0], got[2])):
        assert not isinstance(res, Exception), res
        assert decoded_error(enc, clip, res.data) <= enc.settings.error_bound


def test_groups_and_options_do_not_change_results(warp_cpu, clips):
    enc = Encoder(CodecSettings(predictor="damped", gain_search=False))
    whole = enc.encode_batch(clips, warp_cpu)
    split = enc.encode_batch(clips, warp_cpu, max_frames=1, max_bytes=1)
    assert [r.data for r in whole] == [r.data for r in split]
    assert all(r.gain == 1.0 and set(r.predictors) <= {"damped"} for r in whole)
    assert whole[1].data == enc.encode(clips[1]).data


@pytest.mark.parametrize("coder", ["zstd", "ctx"])
def test_groups_in_flight_do_not_change_bytes(device, clips, coder):
    """Groups encoded at once on threads of their own (``threads=``, on a GPU too) give the
    bytes of one group at a time."""
    enc = Encoder(CodecSettings(coder=coder))
    one = enc.encode_batch(clips, device, threads=1)
    spread = enc.encode_batch(clips, device, threads=3, max_frames=max(c.num_frames for c in clips))
    assert [r.data for r in spread] == [r.data for r in one]


def test_auto_representation_keeps_the_smaller(warp_cpu, clips):
    enc = Encoder(CodecSettings(representation="auto"))
    got = enc.encode_batch(clips[:2], warp_cpu)
    for clip, res in zip(clips[:2], got):
        sizes = [
            len(Encoder(enc.settings.with_(representation=rep)).encode_batch([clip], warp_cpu)[0].data)
            for rep in ("local", "two-angle")
        ]
        assert res.size == min(sizes)
        assert decoded_error(enc, clip, res.data) <= enc.settings.error_bound


def test_device_coded_auto_assembles_a_form_only_where_it_may_win(warp_cpu, clips, monkeypatch):
    """ctx on a device: each clip's form with the smaller payload is assembled first, the other
    only where its payload alone is smaller than that whole clip; the bytes are those of the
    smaller single-form coding (the local form on equal sizes), as when both were assembled."""
    import importlib

    code = importlib.import_module("mocap_archive.codec.stages.code")
    settings = CodecSettings(coder="ctx", representation="auto")
    counts: list[int] = []
    real = code._Candidate.clip
    monkeypatch.setattr(code._Candidate, "clip", lambda self, c, *a: counts.append(c) or real(self, c, *a))
    # the fixture's short clips code their forms to near sizes; on these two the two-angle form wins by more
    clips = clips + [synthetic_humanoid(seed=8, frames=400, fps=30.0, style="idle"),
                     synthetic_humanoid(seed=9, frames=300, fps=120.0, style="walk", noise=0.0)]
    got = Encoder(settings).encode_batch(clips, warp_cpu, threads=1)
    monkeypatch.setattr(code._Candidate, "clip", real)
    singles = [Encoder(settings.with_(representation=rep)).encode_batch(clips, warp_cpu, threads=1)
               for rep in ("local", "two-angle")]
    for c, res in enumerate(got):
        local, two = singles[0][c], singles[1][c]
        assert res.data == (local if local.size <= two.size else two).data
        needed = 1 if max(local.payload_bytes, two.payload_bytes) >= min(local.size, two.size) else 2
        assert counts.count(c) == needed
    assert len(counts) < 2 * len(clips)  # some clips were assembled once


def test_groups_bound_the_clips_encoded_at_once():
    """Clips are encoded a group at a time: consecutive, every clip once, at most max_frames
    frames a group unless one clip alone is longer, and no group closed early."""
    lengths = [30, 30, 50, 200, 10, 10, 10, 90]
    sk = humanoid_skeleton()
    clips = [Clip(sk, np.zeros((n, sk.num_channels)), 1 / 30) for n in lengths]
    groups = _groups(clips, 100, 1 << 40)
    assert [i for c in groups for i in c] == list(range(len(lengths)))
    for c in groups:
        assert len(c) == 1 or sum(lengths[i] for i in c) <= 100
    for c, nxt in zip(groups, groups[1:]):  # each group is as full as the next clip allows
        assert sum(lengths[i] for i in c) + lengths[nxt[0]] > 100


def test_values_too_large_for_the_grid_fail_cleanly(warp_cpu, clips):
    """A position of 1e17 at eps 0.01 needs grid indices past int64: every path refuses the
    clip with the encoder's reason (no garbage integers, no numpy cast warnings), others code."""
    import warnings

    huge = Clip(clips[0].skeleton, clips[0].motion.copy(), clips[0].frame_time, source="huge")
    huge.motion[:, 0] = 1e17 * np.linspace(1.0, 2.0, huge.num_frames)
    enc = Encoder(CodecSettings())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for device in (None, warp_cpu):
            got = enc.encode_batch([huge, clips[1]], device)
            assert isinstance(got[0], MocapArchiveError) and "too large" in str(got[0])
            assert not isinstance(got[1], Exception)


def test_predictor_kernels_match_numpy_on_wide_blocks(device):
    """Clips of 1 to 21 streams: the CPU kernel takes eight side by side, so runs end at clip
    edges and at thread edges alike; every stream's choice and residuals are numpy's."""
    import warp as wp

    rng = np.random.default_rng(11)
    blocks = [np.cumsum(np.cumsum(rng.integers(-3, 4, size=(int(rng.integers(2, 40)), s)), axis=0), axis=0)
              * rng.integers(1, 50) for s in (1, 7, 8, 9, 13, 16, 21, 3)]
    flat, layout = frame_major_layout(blocks, device)
    r, ids, cost = choose_predictors(wp.array(flat, dtype=wp.int64, device=device), layout)
    r, ids, cost = r.numpy(), ids.numpy(), cost.numpy()
    k = off = 0
    for q in blocks:
        f, s = q.shape
        ref_ids, ref_r = choose_predictors_numpy(q)
        np.testing.assert_array_equal(ids[k : k + s], ref_ids)
        got = r[off : off + f * s].reshape(f, s)
        np.testing.assert_array_equal(got[1:], ref_r)
        np.testing.assert_array_equal(got[:1], q[:1])
        k += s
        off += f * s


def test_predictor_kernel_refuses_a_strided_view():
    import warp as wp

    flat = wp.array(np.arange(40, dtype=np.int64), dtype=wp.int64, device="cpu")
    layout = StreamLayout([0], [10], [1], device="cpu")
    with pytest.raises(ValueError, match="contiguous"):
        choose_predictors(flat[::2], layout)
