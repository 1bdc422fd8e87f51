"""The analysis kernels (``kernels.analyse``) and the step allocation, against their references.

On the CPU the kernels repeat their numpy twins' operations in order, so transforms are
compared bit for bit there; CUDA may fuse multiply-adds, and Warp's ``atan2`` differs from
numpy's in the last bit, so stream values are compared to round-off.
"""

from __future__ import annotations

import numpy as np
import pytest

from mocap_archive.clip import Clip
from mocap_archive.codec import CodecSettings
from mocap_archive.codec.format import decode_step, encode_step
from mocap_archive.codec.layout import Layout
from mocap_archive.codec.stages import analyse, plan
from mocap_archive.codec.stages.analyse import skeleton_tables
from mocap_archive.codec.steps import allocate_steps, bound_terms
from mocap_archive.kernels import analyse as ka
from mocap_archive.kernels.fk import fk_numpy
from mocap_archive.kernels.geometry import pole_frame_axes
from mocap_archive.synthetic import humanoid_skeleton, synthetic_humanoid


def _same(got: np.ndarray, want: np.ndarray, device: str) -> None:
    if device == "cpu":
        np.testing.assert_array_equal(got, want)
    else:
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


@pytest.fixture(scope="module")
def clips() -> list[Clip]:
    six = humanoid_skeleton(rotation_order="ZYX", six_channel=("Spine", "LeftShoulder"))
    still = synthetic_humanoid(seed=7, frames=12, style="idle")
    still.motion[:] = still.motion[:1]  # every channel constant
    return [
        synthetic_humanoid(seed=1, frames=50, fps=60.0, style="walk"),
        synthetic_humanoid(seed=2, frames=1, fps=30.0, style="run"),
        synthetic_humanoid(seed=3, frames=37, fps=120.0, style="run", skeleton=six),
        still,
    ]


def test_analysis_matches_numpy(device, clips):
    ref = analyse(clips)
    got = analyse(clips, device)
    for name in ("lrot", "ltrans", "gpos", "grot"):
        _same(getattr(got, name).numpy(), getattr(ref, name), device)
    for name in ("rot_constant", "pos_constant", "link_length", "off_axis_length"):
        _same(getattr(got.scan, name), getattr(ref.scan, name), device)
    _same(got.moments, ref.moments, device)


def test_analysis_is_the_clips_own_kinematics(clips):
    """The numpy twins give the clips' continuous local rotations and their FK truth."""
    a = analyse(clips)
    for c, clip in enumerate(clips):
        s0, s1 = a.batch.sample_start[c], a.batch.sample_start[c + 1]
        shape = (clip.num_frames, clip.skeleton.num_joints)
        np.testing.assert_allclose(a.lrot[s0:s1].reshape(shape + (4,)), clip.local_rotations(), atol=1e-15)
        gpos, _ = fk_numpy(clip.skeleton.parents, clip.local_rotations(), clip.local_translations())
        np.testing.assert_allclose(a.gpos[s0:s1].reshape(shape + (3,)), gpos, atol=1e-9)
        j0, j1 = a.batch.joint_start[c], a.batch.joint_start[c + 1]
        t = skeleton_tables(clip.skeleton)
        ptp = np.ptp(clip.motion, axis=0) == 0
        for j in range(j1 - j0):
            cols = t.channels["rot_chan"][j][t.channels["rot_chan"][j] >= 0]
            assert a.scan.rot_constant[j0 + j] == (len(cols) > 0 and bool(ptp[cols].all()))
    assert a.scan.rot_constant[a.batch.joint_start[3] : a.batch.joint_start[4]][skeleton_tables(clips[3].skeleton).has_rot].all()


def test_stream_values_match_numpy(device, clips):
    for rep in ("local", "two-angle"):
        ref = plan(analyse(clips), CodecSettings(), rep)
        got = plan(analyse(clips, device), CodecSettings(), rep)
        np.testing.assert_allclose(got.device_batch.arrays.cont.numpy(), ref.batch.cont, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(got.base_steps, ref.base_steps)


def test_steps_do_not_hang_on_rounding_noise(clips):
    """Translations along the OFFSET leave off-axis lengths of rounding noise (about 1e-15 of
    the link, different on each device): the steps must not depend on that noise."""
    from mocap_archive.codec.steps import NEGLIGIBLE_LEVER, allocate_steps

    a = analyse(clips)
    p = plan(a, CodecSettings(), "two-angle")
    jb = a.batch.joint_start
    links = [a.scan.link_length[jb[c] : jb[c + 1]] for c in range(a.num_clips)]
    terms = [cl.terms for cl in p.layouts]
    noise = [ln * NEGLIGIBLE_LEVER * 0.5 * (np.arange(len(ln)) % 3) for ln in links]  # 0, noise, more noise
    clean = allocate_steps(terms, links, 0.01, None, [np.zeros(len(ln)) for ln in links])
    noisy = allocate_steps(terms, links, 0.01, None, noise)
    np.testing.assert_array_equal(noisy, clean)
    real = allocate_steps(terms, links, 0.01, None, [ln * 1e-3 for ln in links])  # a real lever counts
    assert np.any(real != clean)


def test_unwrap_kernel_is_np_unwrap(device):
    """Adversarial angle sequences, including jumps of exactly +-pi and 2 pi."""
    import warp as wp

    rng = np.random.default_rng(4)
    seqs = [
        np.array([0.0, np.pi, 0.0, -np.pi, np.pi, 2 * np.pi, -3 * np.pi]),
        rng.uniform(-np.pi, np.pi, 300),
        np.cumsum(rng.normal(0, 1.5, 200)),
        np.array([1.0]),
        np.zeros(0),
    ]
    flat = np.concatenate(seqs)
    starts = np.concatenate([[0], np.cumsum([len(s) for s in seqs])[:-1]])
    values = wp.array(flat, dtype=wp.float64, device=device)
    wp.launch(ka.unwrap_kernel, dim=len(seqs), inputs=[values] + [
        wp.array(np.asarray(x, np.int32), dtype=wp.int32, device=device)
        for x in (starts, [len(s) for s in seqs], np.ones(len(seqs)))
    ], device=device)
    got = values.numpy()
    for s, seq in zip(starts, seqs):
        _same(got[s : s + len(seq)], np.unwrap(seq), device)


def test_continuous_rotvec_kernel_matches_its_twin_and_the_atan2_form(device):
    """Small rotations take the series branch (bit for bit the twin's on the CPU); every angle
    and both signs of w give 2 atan2(|v|, w) v / |v| to round-off."""
    import warp as wp

    from mocap_archive.kernels.geometry import ATAN_RATIO_MAX_T2, continuous_rotvec, continuous_rotvec_numpy

    @wp.kernel
    def rotvecs(q: wp.array(dtype=wp.quatd), out: wp.array(dtype=wp.vec3d)):
        i = wp.tid()
        out[i] = continuous_rotvec(q[i])

    rng = np.random.default_rng(7)
    n = 20000
    angle = np.concatenate([rng.uniform(0, 0.6, n // 2), rng.uniform(0, 2 * np.pi, n // 2), [0.0, 1e-13, 2 * np.arctan(0.25)]])
    axis = rng.normal(size=(angle.size, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    q = np.concatenate([axis * np.sin(angle / 2)[:, None], np.cos(angle / 2)[:, None]], axis=1)
    q[::7] *= -1.0  # the other hemisphere: w < 0 never takes the series
    out = wp.empty(len(q), dtype=wp.vec3d, device=device)
    wp.launch(rotvecs, dim=len(q), inputs=[wp.array(q, dtype=wp.quatd, device=device), out], device=device)
    got, twin = out.numpy(), continuous_rotvec_numpy(q)
    v, w = q[:, :3], q[:, 3]
    s = np.linalg.norm(v, axis=1)
    exact = v * np.where(s < 1e-12, 2.0, 2.0 * np.arctan2(s, w) / np.where(s < 1e-12, 1.0, s))[:, None]
    np.testing.assert_allclose(twin, exact, rtol=0, atol=4e-15)
    np.testing.assert_allclose(got, exact, rtol=0, atol=4e-15)
    series = (w > 0) & (np.sum(v * v, axis=1) <= ATAN_RATIO_MAX_T2 * w * w)
    assert 0.3 < series.mean() < 0.9  # both branches are exercised
    if device == "cpu":
        np.testing.assert_array_equal(got[series], twin[series])


def test_wrapped_twist_is_the_twist_after_the_minimal_swing():
    """The twist part of ``world * reference^-1`` about ``u`` is the rotation about ``u`` left
    once the true rotation is swung minimally onto ``u`` (the definition), and rebuilds the
    true rotation from the reference when ``u`` is the true axis."""
    from mocap_archive.kernels.geometry import (
        direction_reference_numpy, direction_rotation_numpy, swing_quat_numpy, wrapped_twist_numpy,
    )
    from mocap_archive.rotations import quat_conj, quat_mul, quat_rotate, rotvec_to_quat

    rng = np.random.default_rng(11)
    n = 5000

    def rotations(angle):
        r = rng.normal(size=(n, 3))
        return rotvec_to_quat(r / np.linalg.norm(r, axis=1, keepdims=True) * rng.uniform(0, angle, (n, 1)))

    world, parent = rotations(np.pi), rotations(np.pi)
    rest = rng.normal(size=(n, 3))
    rest /= np.linalg.norm(rest, axis=1, keepdims=True)
    axis = quat_rotate(world, rest)
    u = quat_rotate(rotations(0.1), axis)  # a decoded direction near the true one
    aligned = quat_mul(swing_quat_numpy(axis, u), world)
    d = quat_mul(aligned, quat_conj(direction_reference_numpy(parent, rest, u)))
    want = 2.0 * np.arctan2(np.sum(d[:, :3] * u, axis=1), d[:, 3])
    np.testing.assert_allclose(wrapped_twist_numpy(parent, rest, u, world), want, rtol=0, atol=1e-12)
    back = direction_rotation_numpy(parent, rest, axis, wrapped_twist_numpy(parent, rest, axis, world))
    np.testing.assert_allclose(np.abs(np.sum(back * world, axis=1)), 1.0, rtol=0, atol=1e-12)


def test_poles_are_least_visited_directions(clips):
    p = plan(analyse(clips), CodecSettings(), "two-angle")
    layout = p.layouts[0].layout
    clip = clips[0]
    _, grot = clip.world()
    from mocap_archive.rotations import quat_rotate

    for j in np.flatnonzero(layout.rot_mode == 3):
        u = quat_rotate(grot[:, j], np.broadcast_to(layout.rest_axis[j], (clip.num_frames, 3)))
        pole = p.poles[0][j]
        assert np.isclose(np.linalg.norm(pole), 1.0)
        # the least-visited direction's mean squared alignment is the smallest over a sphere of
        # candidates, and the pole is that direction to within its 2-byte code (0.94 degrees)
        exact = np.linalg.eigh(u.T @ u)[1][:, 0]
        cand = np.random.default_rng(0).normal(size=(500, 3))
        cand /= np.linalg.norm(cand, axis=1, keepdims=True)
        assert np.mean((u @ exact) ** 2) <= np.mean((u @ cand.T) ** 2, axis=0).min() + 1e-6
        assert np.degrees(np.arccos(min(1.0, abs(float(pole @ exact))))) < 0.94
        x, y, z = pole_frame_axes(pole)
        assert np.allclose([x @ y, y @ z, x @ z], 0, atol=1e-12)


@pytest.mark.parametrize("metric", ["position", "shell"])
def test_allocated_steps_meet_the_linear_bound_with_equal_shares(clips, metric):
    """Brute force over each point's path: its linear bound at the allocated steps is <= eps,
    and some point is tight for every group (no step could be larger)."""
    eps, shell = 0.01, (3.0 if metric == "shell" else None)
    for clip in clips[:3]:
        for two_angle in (False, True):
            rot = np.where(skeleton_tables(clip.skeleton).has_rot, 3 if two_angle else 2, 0)
            rot[skeleton_tables(clip.skeleton).axis_child < 0] = np.minimum(rot[skeleton_tables(clip.skeleton).axis_child < 0], 2)
            trans = np.where(skeleton_tables(clip.skeleton).has_pos, 2, 0)
            layout = Layout(clip.skeleton, rot, trans)
            link = np.linalg.norm(clip.local_translations(), axis=2).max(axis=0)
            terms = bound_terms(layout)
            steps = allocate_steps([terms], [link], eps, shell)
            coeff = np.zeros((clip.skeleton.num_joints, len(layout.groups)))
            w = terms.weight + (shell or 0.0) * terms.shell
            np.add.at(coeff, (terms.pair_point[terms.pair], terms.pair_group[terms.pair]),
                      w * np.append(link, 1.0)[terms.joint])
            assert (coeff @ steps <= eps * (1 + 1e-12)).all()
            shares = (coeff > 0).sum(axis=1, keepdims=True)
            tight = np.isclose(coeff * steps[None, :] * shares, eps, rtol=1e-9) & (coeff > 0)
            touched = (coeff > 0).any(axis=0)
            assert tight[:, touched].any(axis=0).all()


def test_step_codes_round_trip():
    """Headers store step codes; the decoder's step must re-encode to the very same code."""
    codes = np.arange(65536, dtype=np.uint16)
    np.testing.assert_array_equal(encode_step(decode_step(codes)), codes)


@pytest.mark.realdata
@pytest.mark.parametrize("metric", ["position", "shell"])
def test_gain_one_steps_hold_when_translations_leave_the_rest_axis(dev_files, metric):
    """A real rig whose 6-channel joints swing far off their OFFSET direction (mocapnet's
    empi003: a thorax translation of -116..95 against an OFFSET of (-2, 0, 6)): a parent's twist
    then moves its axis link, and the gain-1 steps must still meet the bound by construction
    (they exceeded it 5.9x when the axis link was taken to stay on its rest axis)."""
    from mocap_archive.bvh import read_bvh
    from mocap_archive.kernels.quantize import quantize_numpy

    path = next((f for f in dev_files if f.name == "empi003.bvh"), None)
    if path is None:
        pytest.skip("empi003.bvh is not in the dev corpus")
    settings = CodecSettings(metric=metric)
    p = plan(analyse([read_bvh(path)]), settings, "two-angle")
    shell = settings.shell_distance if metric == "shell" else 0.0
    out = quantize_numpy(p.batch, p.base_steps[p.stream_group], shell_distance=shell)
    assert out.clip_err[0] <= settings.error_bound


def test_each_thread_gathers_channel_values_into_a_buffer_of_its_own(monkeypatch):
    """Groups encoded at once on threads of their own (a GPU pack runs two) once shared one
    page-locked gather buffer, and one group's values overwrote another's before they were
    uploaded: clips came out coded from the wrong motion (found on an H200 by
    ``test_groups_in_flight_do_not_change_bytes``). Each thread now gathers into its own.
    Page-locking needs CUDA, so plain memory stands in for it here."""
    import threading

    import warp as wp

    real_empty = wp.empty
    monkeypatch.setattr(wp, "empty", lambda *args, pinned=False, **kwargs: real_empty(*args, **kwargs))
    both_gathered = threading.Barrier(2)
    seen: dict[int, np.ndarray] = {}

    def gather(k: int) -> None:
        out = ka._gather_motion([np.full((10, 3), float(k))], pinned=True)
        both_gathered.wait(timeout=10)
        seen[k] = out.copy()

    ka._gather_motion([np.zeros((10, 3))], pinned=True)  # a buffer grown before the threads start
    threads = [threading.Thread(target=gather, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [float(seen[k].min()) for k in range(2)] == [0.0, 1.0] == [float(seen[k].max()) for k in range(2)]
