"""IK-based prediction: chains, Jacobian, Warp/numpy parity, round trips, and that it predicts."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_archive.codec import CodecSettings, decode, encode
from mocap_archive.codec.chains import chain_table, motion_chains
from mocap_archive.codec.stages import analyse, plan
from mocap_archive.kernels import ik
from mocap_archive.kernels.predict import residual_cost, residuals_numpy
from mocap_archive.kernels.quantize import quantize_numpy
from mocap_archive.metrics import position_errors
from mocap_archive.synthetic import humanoid_skeleton, synthetic_humanoid


def _setup(clip, eps=0.01, s_ee=None):
    """The two-angle layout of ``clip``, its integers at the gain-1 steps, chain table,
    end-effector integers and step, and its continuous stream values."""
    p = plan(analyse([clip]), CodecSettings(error_bound=eps), "two-angle")
    layout = p.layouts[0].layout
    q = quantize_numpy(p.batch, p.base_steps[p.stream_group]).q.reshape(clip.num_frames, -1)
    chains = motion_chains(layout)
    table = chain_table(layout, chains, p.poles[0], p.base_steps)
    s_ee = eps if s_ee is None else s_ee
    tip = [c.end_effector for c in chains]
    base = [c.base for c in chains]
    true_pos = p.analysis.gpos.reshape(clip.num_frames, -1, 3)
    ee = np.rint((true_pos[:, tip] - true_pos[:, base]) / s_ee).astype(np.int64)
    return layout, q, table, ee, s_ee, p.batch.cont.reshape(clip.num_frames, -1)


@pytest.fixture(scope="module")
def walk():
    return synthetic_humanoid(seed=5, frames=160, fps=60.0)


def test_humanoid_has_the_papers_five_chains(walk):
    layout, *_ = _setup(walk)
    sk = walk.skeleton
    got = {tuple(sk.names[j] for j in c.joints): sk.names[c.end_effector] for c in motion_chains(layout)}
    legs = [(s + "UpLeg", s + "Leg", s + "Foot", s + "ToeBase") for s in ("Left", "Right")]
    arms = [(s + "Shoulder", s + "Arm", s + "ForeArm", s + "Hand") for s in ("Left", "Right")]
    expected = {
        # the hips' longest child link is the left hip, so the root heads the left leg
        ("Hips",) + legs[0]: "LeftToeBase/End Site",
        legs[1]: "RightToeBase/End Site",
        ("Spine", "Spine1", "Spine2", "Neck", "Head"): "Head/End Site",
        arms[0]: "LeftHand/End Site",
        arms[1]: "RightHand/End Site",
    }
    assert got == expected
    assert humanoid_skeleton().num_joints == sk.num_joints


def test_chain_geometry_matches_world_positions(walk):
    _, q, table, ee, s_ee, cont = _setup(walk)
    theta = cont[:, np.maximum(table.theta_col, 0)]
    phi = cont[:, np.maximum(table.phi_col, 0)]
    f = ik.chain_fk_numpy(theta, phi, table.length, table.axes)
    assert np.abs(f - ee * s_ee).max() <= 0.5 * s_ee * np.sqrt(3) + 1e-4


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    n = 4
    theta, phi = rng.uniform(0.3, 2.8, n), rng.uniform(-3, 3, n)
    length = rng.uniform(5, 30, n)
    axes = np.stack([np.linalg.qr(rng.standard_normal((3, 3)))[0].T for _ in range(n)])
    jac = ik.chain_jacobian_numpy(theta, phi, length, axes)
    h = 1e-6
    for k in range(2 * n):
        d = np.zeros(2 * n)
        d[k] = h
        fp = ik.chain_fk_numpy(theta + d[:n], phi + d[n:], length, axes)
        fm = ik.chain_fk_numpy(theta - d[:n], phi - d[n:], length, axes)
        np.testing.assert_allclose(jac[:, k], (fp - fm) / (2 * h), rtol=1e-6, atol=1e-6)


def test_ik_step_reaches_a_near_target():
    rng = np.random.default_rng(1)
    n = 3
    theta, phi = rng.uniform(0.5, 2.5, n), rng.uniform(-3, 3, n)
    length = np.array([20.0, 15.0, 10.0])
    axes = np.stack([np.eye(3)] * n)
    start = ik.chain_fk_numpy(theta, phi, length, axes)
    target = start + np.array([0.05, -0.03, 0.02])
    t, p = ik.ik_predict_numpy(theta, phi, length, axes, target)
    # one Gauss-Newton step: the miss is second order in the 0.065 displacement
    assert np.linalg.norm(ik.chain_fk_numpy(t, p, length, axes) - target) < 0.01 * 0.065


@pytest.mark.parametrize("modes", [[3] * 5, [4] * 5, [3, 4, 0, 4, 3]])
def test_warp_kernels_match_numpy(walk, device, modes):
    """Bit for bit on the CPU; on CUDA (other float rounding) the residuals may differ by a step
    in rare frames, but the kernel's own integration still rebuilds the integers exactly."""
    _, q, table, ee, s_ee, _ = _setup(walk)
    r_np = ik.ik_residuals_numpy(q, table, ee, s_ee, modes)
    r_wp = ik.ik_residuals(q, table, ee, s_ee, modes, device=device)
    if device == "cpu":
        assert np.array_equal(r_np, r_wp)
    else:
        assert np.abs(r_np - r_wp).max() <= 1 and np.mean(r_np != r_wp) < 0.01
    cols = np.concatenate([table.columns(c) for c in range(table.num_chains) if modes[c]])
    blank = q.copy()
    blank[1:, cols] = 0
    assert np.array_equal(ik.ik_integrate_numpy(blank, r_np, table, ee, s_ee, modes), q)
    assert np.array_equal(ik.ik_integrate(blank, r_wp, table, ee, s_ee, modes, device=device), q)


@pytest.mark.parametrize("predictor", ["ik", "ik-velocity", "auto"])
@pytest.mark.parametrize("ee_step", [0.25, 4.0])
def test_round_trip_within_bound(predictor, ee_step):
    clip = synthetic_humanoid(seed=7, frames=120, fps=60.0, style="run")
    s = CodecSettings(error_bound=0.01, representation="two-angle", predictor=predictor, ik_ee_step=ee_step)
    coded = encode(clip, s)
    if predictor != "auto":
        assert coded.predictors.get(predictor, 0) > 0
    decoded = decode(coded.data, clip.skeleton)
    err = position_errors(clip.world()[0], decoded.world_positions()).max
    assert err <= 0.01
    assert err == pytest.approx(coded.max_error, rel=1e-6, abs=1e-12)


def test_auto_stays_temporal_and_ik_is_opt_in(walk):
    """IK never paid for its end-effector streams on the dev clips, so "auto" does not try it;
    asking for it codes every chain with it, at any end-effector grid, within the bound."""
    auto = encode(walk, CodecSettings(representation="two-angle", predictor="auto"))
    assert not {"ik", "ik-velocity"} & set(auto.predictors)
    for step in (1e-3, 8.0):
        coded = encode(walk, CodecSettings(representation="two-angle", predictor="ik", ik_ee_step=step))
        assert "ik" in coded.predictors
        decoded = decode(coded.data, walk.skeleton)
        assert position_errors(walk.world()[0], decoded.world_positions()).max <= 0.01


@pytest.mark.parametrize("representation", ["local", "two-angle"])
@pytest.mark.parametrize("predictor", ["last", "linear", "damped", "auto"])
def test_non_ik_clips_ignore_the_ik_settings(walk, representation, predictor):
    """Without an IK predictor no chain header or end-effector stream is written."""
    s = CodecSettings(representation=representation, predictor=predictor, ik_ee_step=64.0)
    new = encode(walk, s)
    assert "ik" not in new.predictors and "ik-velocity" not in new.predictors
    assert new.data == encode(walk, s.with_(ik_ee_step=1.0)).data


def test_free_end_effector_beats_last_on_a_smooth_chain(warp_cpu):
    clip = synthetic_humanoid(seed=11, frames=200, fps=120.0, noise=0.0)
    _, q, table, ee, s_ee, _ = _setup(clip, eps=0.01, s_ee=1e-9)
    last = residuals_numpy(q, 0)
    for mode in (ik.IK, ik.IK_VELOCITY):
        r = ik.ik_residuals_numpy(q, table, ee, s_ee, np.full(table.num_chains, mode))
        for c in range(table.num_chains):
            cols = table.columns(c)
            assert residual_cost(r[:, cols]).sum() < residual_cost(last[:, cols]).sum()
