"""Training windows: deterministic for a seed, equal to the decoded frames, drawn in
proportion to each clip's windows; on the CPU and (when present) CUDA."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_archive.archive import Archive, pack
from mocap_archive.bvh import write_bvh
from mocap_archive.errors import SettingsError
from mocap_archive.synthetic import humanoid_skeleton, synthetic_humanoid

LENGTH = 16
FRAMES = {"short": 10, "mid": 40, "long": 120}  # windows of 16 frames: 0, 25, 105


@pytest.fixture(scope="module")
def archive(tmp_path_factory) -> Archive:
    tmp = tmp_path_factory.mktemp("windows")
    src = tmp / "src"
    src.mkdir()
    for i, (name, frames) in enumerate(FRAMES.items()):
        write_bvh(synthetic_humanoid(seed=i, frames=frames, fps=30.0), src / f"{name}.bvh")
    write_bvh(synthetic_humanoid(seed=9, frames=50, skeleton=humanoid_skeleton(fingers=True)), src / "fingers.bvh")
    assert pack(src, tmp / "lib.mca").ok
    return Archive.open(tmp / "lib.mca")


def _ids(archive: Archive) -> list[str]:
    return [cid for cid in archive.clip_ids if cid != "fingers"]


def test_same_seed_same_batches(archive, device):
    def batches(seed):
        return [(b.clip_ids, b.starts.tolist(), b.positions.numpy())
                for b in archive.windows(LENGTH, 6, seed=seed, device=device, ids=_ids(archive), batches=3)]

    first, again, other = batches(5), batches(5), batches(6)
    for (ids_a, starts_a, pos_a), (ids_b, starts_b, pos_b) in zip(first, again):
        assert ids_a == ids_b and starts_a == starts_b
        np.testing.assert_array_equal(pos_a, pos_b)
    assert [b[1] for b in first] != [b[1] for b in other]


def test_windows_are_the_decoded_frames(archive, device):
    sampler = archive.windows(LENGTH, 8, seed=1, device=device, ids=_ids(archive), batches=2)
    for batch in sampler:
        assert batch.rotations.shape == (8, LENGTH, sampler.skeleton.num_joints)
        rot, pos = batch.rotations.numpy(), batch.positions.numpy()
        for b, (cid, start) in enumerate(zip(batch.clip_ids, batch.starts)):
            whole = archive.decode_many([cid], device=device).clip(0)
            np.testing.assert_array_equal(rot[b], whole.rotations[start : start + LENGTH])
            np.testing.assert_array_equal(pos[b], whole.positions[start : start + LENGTH])
            assert 0 <= start <= FRAMES[cid] - LENGTH


def test_clips_drawn_by_their_windows(archive):
    sampler = archive.windows(LENGTH, 20000, seed=2, ids=_ids(archive), batches=0)
    clips, starts = sampler.draw(np.random.default_rng(0))
    drawn = np.bincount(clips, minlength=len(sampler.clip_ids))
    windows = np.array([FRAMES[c] - LENGTH + 1 for c in sampler.clip_ids], float)
    expected = 20000 * windows / windows.sum()
    assert "short" not in sampler.clip_ids  # shorter than a window: never drawn
    assert np.all(np.abs(drawn - expected) < 4 * np.sqrt(expected))
    for c, cid in enumerate(sampler.clip_ids):  # starts cover every window of a clip
        assert set(starts[clips == c]) == set(range(FRAMES[cid] - LENGTH + 1))


def test_bad_selections_raise(archive):
    with pytest.raises(SettingsError, match="skeletons"):
        archive.windows(LENGTH, 4)  # the fingers clip has another skeleton
    with pytest.raises(SettingsError, match="has 500 frames"):
        archive.windows(500, 4, ids=_ids(archive))
    with pytest.raises(SettingsError):
        archive.windows(0, 4, ids=_ids(archive))
