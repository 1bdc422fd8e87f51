"""The batched Warp FK kernel (CPU, and CUDA when present) against the numpy reference and against independent facts."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from mocap_archive.kernels.batch import ClipBatch
from mocap_archive.kernels.fk import fk, fk_batch, fk_numpy
from mocap_archive.rotations import axis_angle_quat, quat_identity, quat_normalize
from mocap_archive.synthetic import synthetic_library

TOLERANCE = {np.float32: 1e-5, np.float64: 1e-12}  # relative to the batch's position scale


def random_parents(rng: np.random.Generator, joints: int) -> np.ndarray:
    """A random topological forest: joint 0 is a root, later joints are roots 15 % of the time."""
    parents = [-1]
    for j in range(1, joints):
        parents.append(-1 if rng.random() < 0.15 else int(rng.integers(j)))
    return np.array(parents, dtype=np.int32)


def random_clips(seed: int, count: int = 12, const_offsets: bool = False):
    """Seeded per-clip parents, unit lrot ``(F, J, 4)``, lpos ``(F, J, 3)``; clip 1 has 0 frames."""
    rng = np.random.default_rng(seed)
    parents, lrot, lpos = [], [], []
    for c in range(count):
        joints = int(rng.integers(1, 30))
        frames = 0 if c == 1 else int(rng.integers(1, 40))
        parents.append(random_parents(rng, joints))
        lrot.append(quat_normalize(rng.normal(size=(frames, joints, 4))))
        if const_offsets:
            pos = np.broadcast_to(rng.normal(scale=10.0, size=(joints, 3)), (frames, joints, 3)).copy()
        else:
            pos = rng.normal(scale=10.0, size=(frames, joints, 3))
        lpos.append(pos)
    return parents, lrot, lpos


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_warp_fk_matches_numpy(device, dtype):
    parents, lrot, lpos = random_clips(seed=7)
    batch = ClipBatch.from_arrays(parents, lrot, lpos)
    gpos, grot = fk_batch(batch, device=device, dtype=dtype)
    assert gpos.dtype == dtype and gpos.shape == (batch.num_samples, 3)
    assert grot.dtype == dtype and grot.shape == (batch.num_samples, 4)
    ref = [fk_numpy(p, r, t) for p, r, t in zip(parents, lrot, lpos)]
    scale = max(np.abs(g).max() for g, _ in ref if g.size)
    tol = TOLERANCE[dtype]
    for (ref_pos, ref_rot), pos, rot in zip(ref, batch.split(gpos), batch.split(grot)):
        np.testing.assert_allclose(pos, ref_pos, rtol=tol, atol=tol * scale)
        np.testing.assert_allclose(rot, ref_rot, rtol=tol, atol=tol)


def test_roots_keep_their_local_transform(device):
    parents, lrot, lpos = random_clips(seed=3)
    batch = ClipBatch.from_arrays(parents, lrot, lpos)
    gpos, grot = (batch.split(a) for a in fk_batch(batch, device=device, dtype=np.float64))
    assert sum(int(np.sum(p < 0)) for p in parents) > len(parents)  # some clips have several roots
    for p, r, t, pos, rot in zip(parents, lrot, lpos, gpos, grot):
        np.testing.assert_array_equal(pos[:, p < 0], t[:, p < 0])
        np.testing.assert_array_equal(rot[:, p < 0], r[:, p < 0])


def test_bone_lengths_are_offset_lengths(device):
    parents, lrot, lpos = random_clips(seed=11, const_offsets=True)
    batch = ClipBatch.from_arrays(parents, lrot, lpos)
    for p, t, pos in zip(parents, lpos, batch.split(fk_batch(batch, device=device, dtype=np.float64)[0])):
        child = np.flatnonzero(p >= 0)
        bones = np.linalg.norm(pos[:, child] - pos[:, p[child]], axis=-1)
        np.testing.assert_allclose(bones, np.linalg.norm(t[:, child], axis=-1), rtol=1e-12)


def test_quarter_turn_about_z_moves_child_to_y(device):
    lrot = quat_identity((1, 2))
    lrot[0, 0] = axis_angle_quat(2, np.pi / 2)
    lpos = np.array([[[5.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    batch = ClipBatch.from_arrays([np.array([-1, 0])], [lrot], [lpos])
    gpos, grot = fk_batch(batch, device=device, dtype=np.float64)
    np.testing.assert_allclose(gpos, [[5.0, 0.0, 0.0], [5.0, 1.0, 0.0]], atol=1e-15)
    np.testing.assert_allclose(grot[1], lrot[0, 0], atol=1e-15)


def test_identity_rotations_accumulate_offsets(device):
    parents, lrot, lpos = random_clips(seed=5, const_offsets=True)
    lrot = [quat_identity(r.shape[:2]) for r in lrot]
    batch = ClipBatch.from_arrays(parents, lrot, lpos)
    gpos, grot = fk_batch(batch, device=device, dtype=np.float64)
    np.testing.assert_array_equal(grot, quat_identity((batch.num_samples,)))
    for p, t, pos in zip(parents, lpos, batch.split(gpos)):
        expected = np.zeros_like(t)
        for j in range(len(p)):
            k = j
            while k >= 0:  # walk up to the root, summing offsets
                expected[:, j] += t[:, k]
                k = p[k]
        np.testing.assert_allclose(pos, expected, rtol=1e-12, atol=1e-12)


def test_batch_layout_and_split():
    parents, lrot, lpos = random_clips(seed=2, count=5)
    batch = ClipBatch.from_arrays(parents, lrot, lpos)
    frames = [len(r) for r in lrot]
    joints = [len(p) for p in parents]
    assert batch.num_clips == 5 and batch.num_frames == sum(frames)
    np.testing.assert_array_equal(np.diff(batch.frame_start), frames)
    np.testing.assert_array_equal(np.diff(batch.joint_start), joints)
    np.testing.assert_array_equal(np.diff(batch.sample_start), np.multiply(frames, joints))
    np.testing.assert_array_equal(batch.frame_clip, np.repeat(np.arange(5), frames))
    for c, (r, t) in enumerate(zip(batch.split(batch.lrot), batch.split(batch.lpos))):
        np.testing.assert_array_equal(r, lrot[c])
        np.testing.assert_array_equal(t, lpos[c])


def test_batch_rejects_bad_input():
    with pytest.raises(ValueError, match="topological"):
        ClipBatch.from_arrays([np.array([-1, 1])], [quat_identity((1, 2))], [np.zeros((1, 2, 3))])
    with pytest.raises(ValueError, match=r"lpos \(F, 2, 3\)"):
        ClipBatch.from_arrays([np.array([-1, 0])], [quat_identity((3, 2))], [np.zeros((2, 2, 3))])
    with pytest.raises(ValueError, match="rows"):
        ClipBatch.from_arrays([np.array([-1])], [quat_identity((3, 1))], [np.zeros((3, 1, 3))]).split(np.zeros(4))
    with pytest.raises(TypeError, match="float32 or float64"):
        ClipBatch.from_arrays([], [], []).to_device("cpu", np.float16)


def test_fk_checks_output_buffers(device):
    import warp as wp

    parents, lrot, lpos = random_clips(seed=1, count=3)
    device_batch = ClipBatch.from_arrays(parents, lrot, lpos).to_device(device, np.float32)
    n = device_batch.num_samples
    with pytest.raises(ValueError, match=r"expected shape .* got shape"):
        fk(device_batch, gpos=wp.empty(n + 1, dtype=wp.vec3f, device=device))
    with pytest.raises(ValueError, match="dtype quatf"):
        fk(device_batch, grot=wp.empty(n, dtype=wp.quatd, device=device))
    gpos = wp.empty(n, dtype=wp.vec3f, device=device)
    assert fk(device_batch, gpos=gpos)[0] is gpos


def test_empty_batch(device):
    gpos, grot = fk_batch(ClipBatch.from_arrays([], [], []), device=device)
    assert gpos.shape == (0, 3) and grot.shape == (0, 4)


def test_synthetic_clips_match_clip_world(device):
    clips = synthetic_library(6, seed=4, seconds=(0.2, 0.5))
    batch = ClipBatch.from_clips(clips)
    gpos, grot = fk_batch(batch, device=device, dtype=np.float64)
    for clip, pos, rot in zip(clips, batch.split(gpos), batch.split(grot)):
        ref_pos, ref_rot = clip.world()
        np.testing.assert_allclose(pos, ref_pos, rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(rot, ref_rot, rtol=1e-12, atol=1e-12)


@pytest.mark.realdata
@pytest.mark.skipif(importlib.util.find_spec("mocap_archive.bvh") is None, reason="mocap_archive.bvh not written yet")
def test_real_clips_match_numpy(device, dev_files):
    from mocap_archive.bvh import read_bvh

    clips = [read_bvh(path).frames(0, 50) for path in dev_files[:: max(1, len(dev_files) // 8)]]
    batch = ClipBatch.from_clips(clips)
    gpos = batch.split(fk_batch(batch, device=device, dtype=np.float32)[0])
    for clip, pos in zip(clips, gpos):
        ref = clip.world_positions()
        np.testing.assert_allclose(pos, ref, rtol=1e-5, atol=1e-5 * np.abs(ref).max())
