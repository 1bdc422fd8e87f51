"""RDO quantisation (``kernels.rdoq``, ``codec.stages.rdoq``): the kernel against its numpy twin,
every frame within the bound on the decoder's own maths, key frames untouched, and the encoder
keeping the smallest coding."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_archive.codec import CodecSettings, Encoder, decode
from mocap_archive.codec.reconstruct import reconstruct
from mocap_archive.codec.stages import analyse, plan, predict, refine, search_gains
from mocap_archive.codec.stages.search import MARGIN
from mocap_archive.errors import SettingsError
from mocap_archive.kernels.fk import fk_numpy
from mocap_archive.kernels.predict import choose_predictors_numpy, residual_units
from mocap_archive.kernels.rdoq import ROUNDS, class_counts, class_counts_numpy
from mocap_archive.metrics import shell_vertices
from mocap_archive.synthetic import humanoid_skeleton, synthetic_humanoid

SETTINGS = [("local", "position"), ("local", "shell"), ("two-angle", "position"), ("two-angle", "shell")]
SEGMENT = 30  # the 70-frame clip becomes two segments


@pytest.fixture(scope="module")
def clips():
    fingers = humanoid_skeleton(fingers=True, rotation_order="XYZ", scale=0.9)
    six = humanoid_skeleton(rotation_order="ZYX", six_channel=("Spine", "LeftShoulder"))
    return [
        synthetic_humanoid(seed=1, frames=70, fps=60.0, style="walk"),
        synthetic_humanoid(seed=2, frames=25, fps=30.0, style="run", skeleton=fingers),
        synthetic_humanoid(seed=3, frames=1, style="walk"),  # nothing to refine
        synthetic_humanoid(seed=4, frames=33, fps=120.0, style="idle", skeleton=six),
    ]


def settings(metric: str, **kw) -> CodecSettings:
    return CodecSettings(metric=metric, shell_distance=3.0, segment_frames=SEGMENT, **kw)


def stages(clips, device, s: CodecSettings, representation: str):
    quantized = search_gains(plan(analyse(clips, device), s, representation), s)
    return quantized, predict(quantized, s)


def host(a) -> np.ndarray:
    return a if isinstance(a, np.ndarray) else a.numpy()


def decoded_frame_errors(p, c: int, q: np.ndarray, step: np.ndarray, s: CodecSettings) -> np.ndarray:
    """Each frame's error of clip ``c``'s integers, rebuilt by the decoder's numpy reference."""
    b = p.batch
    layout = p.layouts[c].layout
    frames, joints = int(b.frame_start[c + 1] - b.frame_start[c]), layout.skeleton.num_joints
    lrot, ltrans = reconstruct(layout, q * step[None, :], p.fixed[c], p.poles[c])
    gpos, grot = fk_numpy(layout.skeleton.parents, lrot, ltrans)
    s0, s1 = b.sample_start[c], b.sample_start[c + 1]
    tpos, trot = b.true_pos[s0:s1].reshape(frames, joints, 3), b.true_rot[s0:s1].reshape(frames, joints, 4)
    if s.metric == "shell":
        gpos, tpos = shell_vertices(gpos, grot, s.shell_distance), shell_vertices(tpos, trot, s.shell_distance)
    return np.linalg.norm((gpos - tpos).reshape(frames, -1, 3), axis=-1).max(axis=1)


@pytest.mark.parametrize("estimate", ["units", "context"])
@pytest.mark.parametrize("representation,metric", SETTINGS)
def test_rdoq_kernel_matches_numpy_and_holds_the_bound(device, clips, representation, metric, estimate):
    s = settings(metric)
    ref_q, ref_p = stages(clips, None, s, representation)
    ref = refine(ref_p, s, estimate)
    got_q, got_p = stages(clips, device, s, representation)
    got = refine(got_p, s, estimate)
    p = ref_q.plan
    b = p.batch
    step = ref_q.steps()[p.stream_group]
    limit = s.error_bound * MARGIN  # the search's: refined frames keep well inside it
    moved = 0
    for name, before, after in (("numpy", ref_q, ref), (device, got_q, got)):
        for c, (q0, q1) in enumerate(zip(b.split_values(host(before.q)), b.split_values(host(after.q)))):
            if not len(q0):
                continue
            errors = decoded_frame_errors(p, c, q1, step[b.stream_start[c] : b.stream_start[c + 1]], s)
            assert errors.max() <= limit, (name, c)
            assert after.clip_err[c] == pytest.approx(errors.max(), rel=1e-7)
            assert np.all(np.abs(q1 - q0) <= ROUNDS)  # by one a round at most
            key = before_key_rows(ref_p, c)
            assert np.array_equal(q1[key], q0[key])  # segment key frames are stored as they are
            moved += int((q1 != q0).sum())
    assert moved > 0
    if device == "cpu":  # the twin's very operations: the same integers and errors
        assert np.array_equal(host(got.q), ref.q)
        np.testing.assert_allclose(got.clip_err, ref.clip_err, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got.pos_mean, ref.pos_mean, rtol=0, atol=1e-12)


def test_cpu_passes_split_over_cores_agree(warp_cpu, clips, monkeypatch):
    """A pass split into three concurrent launches over frame ranges gives one launch's integers."""
    from mocap_archive.kernels import rdoq as K

    s = settings("shell")
    _, predicted = stages(clips, "cpu", s, "two-angle")
    got = {}
    for parts in (1, 3):
        monkeypatch.setattr(K, "cpu_parts", lambda dev, work, grain, tasks, n=parts: min(n, tasks))
        got[parts] = host(refine(predicted, s, "context").q)
    assert np.array_equal(got[3], got[1])
    assert not np.array_equal(got[1], host(predicted.quantized.q))


def before_key_rows(predicted, c: int) -> np.ndarray:
    seg = predicted.segments
    return seg.frame0[seg.clip_start[c] : seg.clip_start[c + 1]]


@pytest.mark.parametrize("representation", ["local", "two-angle"])
def test_units_estimate_lowers_the_estimated_bits(clips, representation):
    s = settings("position")
    quantized, predicted = stages(clips, None, s, representation)
    after = refine(predicted, s, "units")
    b = quantized.plan.batch
    before_bits = after_bits = 0
    for q0, q1 in zip(b.split_values(quantized.q), b.split_values(after.q)):
        if len(q0) > 1:
            before_bits += residual_units(choose_predictors_numpy(q0)[1]).sum()
            after_bits += residual_units(choose_predictors_numpy(q1)[1]).sum()
    assert after_bits < 0.97 * before_bits


def test_class_counts_kernel_matches_numpy(device, clips):
    s = settings("position")
    quantized, predicted = stages(clips, None, s, "local")
    b = quantized.plan.batch
    seg = predicted.segments
    streams = np.diff(b.stream_start).astype(np.int64)
    layout = seg.streams(b.value_start, streams, 0)
    stream_clip = np.repeat(seg.clip, streams[seg.clip])
    import warp as wp

    want = class_counts_numpy(quantized.q, *layout, stream_clip, b.num_clips)
    got = class_counts(wp.array(quantized.q, dtype=wp.int64, device=device), *layout, stream_clip, b.num_clips)
    assert np.array_equal(got, want)
    # every frame-to-frame difference of every segment's streams is counted once
    assert want.sum() == int(np.sum(np.maximum(layout[1] - 1, 0)))


@pytest.mark.parametrize("coder", ["zstd", "ctx"])
def test_encoder_keeps_the_smallest_coding_and_the_bound(device, clips, coder):
    base = Encoder(settings("shell", coder=coder)).encode_batch(clips, device)
    enc = Encoder(settings("shell", coder=coder, rdoq="both"))
    got = enc.encode_batch(clips, device)
    eps = enc.settings.error_bound
    for clip, before, after in zip(clips, base, got):
        assert after.size <= before.size
        assert after.max_error <= eps
        tp, tr = clip.world()
        gp, gr = decode(after.data, clip.skeleton).world()
        err = np.linalg.norm(shell_vertices(gp, gr, 3.0) - shell_vertices(tp, tr, 3.0), axis=-1).max()
        assert err <= eps
    assert sum(r.size for r in got) < 0.97 * sum(r.size for r in base)
    if device == "cpu":
        assert [r.data for r in got] == [r.data for r in enc.encode_batch(clips)]


def test_settings_refuse_what_rdoq_cannot_do():
    with pytest.raises(SettingsError, match="rdoq"):
        CodecSettings(rdoq="always")
    with pytest.raises(SettingsError, match="IK"):
        CodecSettings(representation="two-angle", predictor="ik", rdoq="units")
    assert CodecSettings.from_dict({"error_bound": 0.1}).rdoq == "off"  # manifests from before it
