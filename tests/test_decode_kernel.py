"""The decoder's Warp reconstruct kernel against its numpy reference walk, on the CPU."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_archive.codec import CodecSettings, Decoder, encode
from mocap_archive.rotations import quat_angle
from mocap_archive.synthetic import humanoid_skeleton, synthetic_humanoid, synthetic_library


def _clips():
    clips = synthetic_library(4, seed=11, seconds=(0.4, 0.8))
    fixed = synthetic_humanoid(seed=4, frames=30, skeleton=humanoid_skeleton(six_channel=("Spine",)))
    fixed.motion[:, 9:12] = 7.0  # one joint constant over the clip: FIXED mode
    return clips + [fixed]


@pytest.mark.parametrize("representation", ["local", "two-angle"])
@pytest.mark.parametrize("predictor", ["auto", "damped", "ik"])
def test_kernel_matches_numpy_walk(warp_cpu, representation, predictor):
    if predictor == "ik" and representation == "local":
        pytest.skip("IK predicts two-angle chains only")
    for clip in _clips():
        data = encode(clip, CodecSettings(representation=representation, predictor=predictor)).data
        ref = Decoder(use_kernels=False).decode(data, clip.skeleton)
        fast = Decoder().decode(data, clip.skeleton)
        assert fast.rotations.shape == ref.rotations.shape
        assert quat_angle(ref.rotations, fast.rotations).max() < 1e-9
        np.testing.assert_allclose(fast.translations, ref.translations, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fast.world_positions(), ref.world_positions(), rtol=0, atol=1e-9)


def test_frame_range_and_single_frame(warp_cpu):
    clip = synthetic_humanoid(seed=5, frames=1)
    data = encode(clip, CodecSettings()).data
    assert Decoder().decode(data, clip.skeleton).num_frames == 1
    longer = synthetic_humanoid(seed=6, frames=90)
    data = encode(longer, CodecSettings()).data
    part = Decoder().decode(data, longer.skeleton, frames=slice(10, 20))
    full = Decoder(use_kernels=False).decode(data, longer.skeleton)
    assert quat_angle(part.rotations, full.rotations[10:20]).max() < 1e-9


def test_many_clips_in_one_launch_equal_one_by_one(warp_cpu, tmp_path):
    """Different skeletons, lengths and modes decoded together match each clip decoded alone,
    through the codec and through an archive's decode_many."""
    from mocap_archive.archive import Archive, pack
    from mocap_archive.bvh import write_bvh

    clips = _clips()
    settings = CodecSettings(representation="auto")
    items = [(encode(c, settings).data, c.skeleton) for c in clips]
    together = Decoder().decode_many(items)
    for (data, sk), got in zip(items, together):
        alone = Decoder(use_kernels=False).decode(data, sk)
        assert quat_angle(alone.rotations, got.rotations).max() < 1e-9
        np.testing.assert_allclose(got.translations, alone.translations, rtol=0, atol=1e-12)

    for i, c in enumerate(clips):
        write_bvh(c, tmp_path / f"c{i}.bvh")
    pack([tmp_path], tmp_path / "lib.mca", settings=settings)
    lib = Archive.open(tmp_path / "lib.mca")
    ids = sorted(lib.clip_ids)
    for cid, decoded in lib.decode_many(ids).items():
        single = lib.decode(cid)
        assert quat_angle(single.rotations, decoded.rotations).max() < 1e-9
