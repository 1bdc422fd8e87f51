"""The seeded synthetic humanoid: determinism, requested sizes, smooth periodic motion, round trips."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_archive.clip import Clip
from mocap_archive.rotations import quat_angle
from mocap_archive.synthetic import STYLES, humanoid_skeleton, synthetic_humanoid, synthetic_library


def test_same_seed_same_clip_and_different_seeds_differ():
    a, b = synthetic_humanoid(seed=3), synthetic_humanoid(seed=3)
    np.testing.assert_array_equal(a.motion, b.motion)
    assert a.skeleton.is_same(b.skeleton)
    assert not np.allclose(a.motion, synthetic_humanoid(seed=4).motion)


@pytest.mark.parametrize("frames, fps", [(1, 30.0), (90, 30.0), (240, 60.0), (500, 120.0)])
def test_frames_and_fps_are_honoured(frames, fps):
    clip = synthetic_humanoid(frames=frames, fps=fps)
    assert clip.num_frames == frames
    assert clip.frame_time == 1.0 / fps and clip.fps == pytest.approx(fps)


def test_default_skeleton_shape():
    sk = humanoid_skeleton()
    assert sk.num_joints == 27 and int(sk.end_site.sum()) == 5
    assert list(sk.roots) == [0] and sk.names[0] == "Hips" and len(sk.channels[0]) == 6
    assert all(sk.rotation_order(j) == "ZXY" for j in range(1, sk.num_joints) if sk.channels[j])
    assert "LeftToeBase/End Site" in sk.names and "RightHand/End Site" in sk.names
    fingers = humanoid_skeleton(fingers=True, rotation_order="XYZ", six_channel=("Spine",))
    assert "LeftHandIndex2/End Site" in fingers.names and fingers.num_joints == 37
    assert fingers.channels[fingers.index("Spine")][:3] == ("Xposition", "Yposition", "Zposition")
    with pytest.raises(ValueError, match="permutation"):
        humanoid_skeleton(rotation_order="XXY")
    with pytest.raises(ValueError, match="unknown"):
        humanoid_skeleton(six_channel=("Tail",))


@pytest.mark.parametrize("style", sorted(STYLES))
def test_motion_is_smooth(style):
    fps = 60.0
    clip = synthetic_humanoid(seed=1, frames=300, fps=fps, style=style)
    lrot = clip.local_rotations()
    step_deg = np.rad2deg(quat_angle(lrot[1:], lrot[:-1]))
    assert step_deg.max() * fps < 720.0  # deg/s: a running knee peaks near 550
    speed = np.linalg.norm(np.diff(clip.world_positions(), axis=0), axis=-1) * fps
    assert speed.max() < 1500.0  # cm/s: the swinging toe of a run is the fastest point


def test_motion_is_periodic_and_moves_forward():
    fps = 60.0
    clip = synthetic_humanoid(seed=2, frames=600, fps=fps, noise=0.0, style="walk")
    sk = clip.skeleton
    hip = sk.channel_start[sk.index("LeftUpLeg")] + sk.channels[sk.index("LeftUpLeg")].index("Xrotation")
    x = clip.motion[:, hip] - clip.motion[:, hip].mean()
    corr = np.array([np.dot(x[:-lag], x[lag:]) / np.sqrt(np.dot(x[:-lag], x[:-lag]) * np.dot(x[lag:], x[lag:]))
                     for lag in range(1, 120)])
    cycle = 1 + int(np.argmax(corr[40:])) + 40  # the stride: 0.9 Hz +- 10 %, 61 to 74 frames
    assert 55 <= cycle <= 80 and corr[cycle - 1] > 0.95
    assert corr[cycle // 2 - 1] < -0.5  # half a stride later the leg swings the other way
    root = clip.world_positions()[:, 0]
    travelled = np.linalg.norm(root[-1, [0, 2]] - root[0, [0, 2]])
    assert 0.6 * STYLES["walk"].speed * clip.duration < travelled < 1.2 * STYLES["walk"].speed * clip.duration


def test_library_is_varied_and_shares_skeletons():
    clips = synthetic_library(24, seed=0, seconds=(0.5, 1.0))
    assert len(clips) == 24
    assert {round(c.fps) for c in clips} == {30, 60, 120}
    assert {c.source.split("/")[1].rsplit("_", 1)[0] for c in clips} == set(STYLES)
    assert clips[5].source.startswith("synthetic/") and clips[5].source.endswith("_005")
    fingerprints = {c.skeleton.fingerprint for c in clips}
    assert 2 <= len(fingerprints) <= 4
    orders = {c.skeleton.rotation_order(1) for c in clips}
    assert len(orders) >= 2
    assert all(0.5 * c.fps <= c.num_frames <= 1.0 * c.fps + 1 for c in clips)
    again = synthetic_library(24, seed=0, seconds=(0.5, 1.0))
    assert all(np.array_equal(a.motion, b.motion) for a, b in zip(clips, again))


@pytest.mark.parametrize("index", range(8))
def test_local_transforms_round_trip_to_same_world_positions(index):
    clip = synthetic_library(8, seed=9, seconds=(0.5, 1.0))[index]
    again = Clip.from_local(clip.skeleton, clip.local_rotations(), clip.local_translations(), clip.frame_time)
    np.testing.assert_allclose(again.world_positions(), clip.world_positions(), rtol=0, atol=1e-9)


def test_unknown_style_is_rejected():
    with pytest.raises(ValueError, match="unknown style"):
        synthetic_humanoid(style="moonwalk")
