"""IK-based prediction (the paper's IKBP, section 3-4) of the THETA/PHI integer streams of chains.

Each chain ``c`` (see :mod:`mocap_archive.codec.chains`) has an end-effector stream
``e[n] = rint((p_ee - p_base)[n] / s_ee)`` (3 integers a frame) sent beside its angles. At frame
``n >= 1`` both sides predict the chain's angles from the decoded angles of frames ``n-1, n-2``
(``theta = q * step``) and the target ``e[n] * s_ee``:

- ``IK`` (mode 3, the paper, closed loop): ``theta0 = theta[n-1]``;
- ``IK_VELOCITY`` (mode 4): ``theta0 = 2 theta[n-1] - theta[n-2]`` (``theta[n-1]`` at n = 1);

then ``theta_pred = theta0 + J^+(theta0) (target - f(theta0))`` with ``f(theta) = sum_k L_k u_k``,
the closed-form 3 x 2n Jacobian ``J`` of ``f`` in the links' pole frames, and the damped
pseudo-inverse ``J^+ = J^T (J J^T + lambda^2 I)^-1``, ``lambda^2 = DAMPING * trace(J J^T) / 3``
(a one-link chain's ``J J^T`` is always singular; the damping keeps long straight chains tame).
Predicted integers are ``rint(theta_pred / step)``; residual ``= q[n] - pred``.

The encoder computes residuals from the true integers (frames are independent); the decoder
integrates frame by frame. Everything is float64 with the same operation order in the numpy
reference and the Warp kernel, so a clip coded on a GPU decodes on a CPU: the integers could
differ only if ``theta_pred / step`` fell within a few ulps of a half-integer on one side
(``sin``/``cos`` and FMA contraction may differ in the last bit between devices), which for
float64 is astronomically rare. ``DAMPING`` is a format constant: changing it changes decoding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from mocap_archive.ids import IK, IK_VELOCITY

__all__ = [
    "ChainTable",
    "DAMPING",
    "chain_fk_numpy",
    "chain_jacobian_numpy",
    "ik_predict_numpy",
    "ik_residuals_numpy",
    "ik_integrate_numpy",
    "ik_kernel",
    "ik_residuals",
    "ik_integrate",
]

DAMPING = 1e-4  # format constant


@dataclass
class ChainTable:
    """Geometry of a clip's chains (``codec.chains`` builds it), padded to ``N`` links (pads
    have zero length and no columns). ``C`` chains; angles in radians, lengths in file units.
    """

    theta_col: np.ndarray  # int64 (C, N): stream index of each link's THETA, -1 on pads
    phi_col: np.ndarray  # int64 (C, N)
    length: np.ndarray  # float64 (C, N): L_k, 0 on pads
    axes: np.ndarray  # float64 (C, N, 3, 3): pole frame (x, y, z) rows of each link
    step: np.ndarray  # float64 (C, N): the link's "dir" step (THETA and PHI share it), 1 on pads
    link_count: np.ndarray  # int64 (C,)

    @property
    def num_chains(self) -> int:
        return int(self.theta_col.shape[0])

    def columns(self, c: int) -> np.ndarray:
        """THETA and PHI stream indices of chain ``c`` (int64, 2 n)."""
        n = int(self.link_count[c])
        return np.concatenate([self.theta_col[c, :n], self.phi_col[c, :n]])


# ---- numpy reference --------------------------------------------------------------------


def _frame_vectors(theta, phi, axes):
    """u, du/dtheta, du/dphi (..., N, 3) from angles (..., N) and pole frames (..., N, 3, 3)."""
    st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
    x, y, z = axes[..., 0, :], axes[..., 1, :], axes[..., 2, :]
    u = x * (st * cp)[..., None] + y * (st * sp)[..., None] + z * ct[..., None]
    dt = x * (ct * cp)[..., None] + y * (ct * sp)[..., None] - z * st[..., None]
    dp = y * (st * cp)[..., None] - x * (st * sp)[..., None]
    return u, dt, dp


def chain_fk_numpy(theta, phi, length, axes) -> np.ndarray:
    """f(theta) = sum_k L_k u_k, (..., 3)."""
    u, _, _ = _frame_vectors(theta, phi, axes)
    f = np.zeros(u.shape[:-2] + (3,))
    for k in range(u.shape[-2]):  # fixed order: the Warp kernel sums the same way
        f = f + length[..., k, None] * u[..., k, :]
    return f


def chain_jacobian_numpy(theta, phi, length, axes) -> np.ndarray:
    """J (..., 3, 2N): columns d f / d theta_k for k < N, then d f / d phi_k."""
    _, dt, dp = _frame_vectors(theta, phi, axes)
    jt = length[..., None] * dt
    jp = length[..., None] * dp
    return np.concatenate([np.swapaxes(jt, -1, -2), np.swapaxes(jp, -1, -2)], axis=-1)


def ik_predict_numpy(theta0, phi0, length, axes, target):
    """One damped-least-squares step from (theta0, phi0) (..., N) towards ``target`` (..., 3)."""
    u, dt, dp = _frame_vectors(theta0, phi0, axes)
    n = u.shape[-2]
    f = np.zeros(u.shape[:-2] + (3,))
    a = np.zeros(u.shape[:-2] + (6,))  # J J^T: 00 11 22 01 02 12
    for k in range(n):
        lk = length[..., k, None]
        f = f + lk * u[..., k, :]
        gt = lk * dt[..., k, :]
        gp = lk * dp[..., k, :]
        a = a + np.stack(
            [
                gt[..., 0] * gt[..., 0] + gp[..., 0] * gp[..., 0],
                gt[..., 1] * gt[..., 1] + gp[..., 1] * gp[..., 1],
                gt[..., 2] * gt[..., 2] + gp[..., 2] * gp[..., 2],
                gt[..., 0] * gt[..., 1] + gp[..., 0] * gp[..., 1],
                gt[..., 0] * gt[..., 2] + gp[..., 0] * gp[..., 2],
                gt[..., 1] * gt[..., 2] + gp[..., 1] * gp[..., 2],
            ],
            axis=-1,
        )
    y = _damped_solve(a, target - f)
    d_theta = np.zeros(theta0.shape)
    d_phi = np.zeros(phi0.shape)
    for k in range(n):
        lk = length[..., k, None]
        gt = lk * dt[..., k, :]
        gp = lk * dp[..., k, :]
        d_theta[..., k] = gt[..., 0] * y[..., 0] + gt[..., 1] * y[..., 1] + gt[..., 2] * y[..., 2]
        d_phi[..., k] = gp[..., 0] * y[..., 0] + gp[..., 1] * y[..., 1] + gp[..., 2] * y[..., 2]
    return theta0 + d_theta, phi0 + d_phi


def _damped_solve(a, r):
    """(A + lambda^2 I)^-1 r for symmetric A packed as (00 11 22 01 02 12), by the adjugate."""
    lam2 = DAMPING * (a[..., 0] + a[..., 1] + a[..., 2]) / 3.0
    m00, m11, m22 = a[..., 0] + lam2, a[..., 1] + lam2, a[..., 2] + lam2
    m01, m02, m12 = a[..., 3], a[..., 4], a[..., 5]
    c00 = m11 * m22 - m12 * m12
    c01 = m02 * m12 - m01 * m22
    c02 = m01 * m12 - m02 * m11
    c11 = m00 * m22 - m02 * m02
    c12 = m01 * m02 - m00 * m12
    c22 = m00 * m11 - m01 * m01
    det = m00 * c00 + m01 * c01 + m02 * c02
    inv = np.where(det > 0.0, 1.0 / np.where(det > 0.0, det, 1.0), 0.0)
    r0, r1, r2 = r[..., 0], r[..., 1], r[..., 2]
    return np.stack(
        [
            (c00 * r0 + c01 * r1 + c02 * r2) * inv,
            (c01 * r0 + c11 * r1 + c12 * r2) * inv,
            (c02 * r0 + c12 * r1 + c22 * r2) * inv,
        ],
        axis=-1,
    )


def _gather(q: np.ndarray, cols: np.ndarray) -> np.ndarray:
    return q[..., np.maximum(cols, 0)]


def _predict_frames(q_prev, q_prev2, table: ChainTable, ee_target, velocity):
    """Predicted integers (..., C, N) of THETA and PHI from decoded integer rows (..., S)."""
    t1 = _gather(q_prev, table.theta_col) * table.step
    p1 = _gather(q_prev, table.phi_col) * table.step
    if velocity is not None:
        t2 = _gather(q_prev2, table.theta_col) * table.step
        p2 = _gather(q_prev2, table.phi_col) * table.step
        v = velocity[..., None]
        t1 = np.where(v, 2.0 * t1 - t2, t1)
        p1 = np.where(v, 2.0 * p1 - p2, p1)
    t, p = ik_predict_numpy(t1, p1, table.length, table.axes, ee_target)
    return np.rint(t / table.step).astype(np.int64), np.rint(p / table.step).astype(np.int64)


def _check(q, table, ee, modes):
    q = np.asarray(q, dtype=np.int64)
    ee = np.asarray(ee, dtype=np.int64)
    modes = np.asarray(modes, dtype=np.int64)
    if ee.shape != (q.shape[0], table.num_chains, 3) or modes.shape != (table.num_chains,):
        raise ValueError(
            f"ee: expected {(q.shape[0], table.num_chains, 3)}, got {ee.shape}; "
            f"modes: expected {(table.num_chains,)}, got {modes.shape}"
        )
    return q, ee, modes


def ik_residuals_numpy(q, table: ChainTable, ee, s_ee: float, modes, out=None) -> np.ndarray:
    """Residuals (F-1, S) of the chains with ``modes[c]`` in (IK, IK_VELOCITY) from true integers.

    Args:
        q: int64 (F, S) integer streams. ee: int64 (F, C, 3) end-effector integers.
        s_ee: end-effector step. modes: (C,) 0 (chain not IK-predicted), IK or IK_VELOCITY.
        out: (F-1, S) residuals of the other streams, copied (zeros if None); chain columns of
            IK chains are overwritten.
    """
    q, ee, modes = _check(q, table, ee, modes)
    frames = q.shape[0]
    r = np.zeros((max(frames - 1, 0), q.shape[1]), np.int64) if out is None else np.array(out, np.int64)
    if frames < 2 or not np.any(modes):
        return r
    q_prev = q[:-1]
    q_prev2 = np.concatenate([q[:1], q[:-2]], axis=0)  # frame 1 has no n-2: theta0 = theta[0]
    velocity = np.broadcast_to(modes == IK_VELOCITY, (frames - 1, table.num_chains))
    pt, pp = _predict_frames(q_prev, q_prev2, table, ee[1:] * float(s_ee), velocity)
    for c in np.flatnonzero(modes):
        n = int(table.link_count[c])
        tc, pc = table.theta_col[c, :n], table.phi_col[c, :n]
        r[:, tc] = q[1:, tc] - pt[:, c, :n]
        r[:, pc] = q[1:, pc] - pp[:, c, :n]
    return r


def ik_integrate_numpy(q, r, table: ChainTable, ee, s_ee: float, modes) -> np.ndarray:
    """Decoder side: q (F, S) with the IK chains' columns rebuilt frame by frame.

    ``q`` holds the other streams already integrated and row 0 of every stream; ``r`` (F-1, S)
    the residuals. Returns a new array.
    """
    q, ee, modes = _check(q, table, ee, modes)
    q = q.copy()
    r = np.asarray(r, dtype=np.int64)
    active = np.flatnonzero(modes)
    if q.shape[0] < 2 or len(active) == 0:
        return q
    velocity = modes == IK_VELOCITY
    cols = [(table.theta_col[c, : table.link_count[c]], table.phi_col[c, : table.link_count[c]]) for c in active]
    for n in range(1, q.shape[0]):
        prev2 = q[n - 2] if n >= 2 else q[0]
        pt, pp = _predict_frames(q[n - 1], prev2, table, ee[n] * float(s_ee), velocity)
        for c, (tc, pc) in zip(active, cols):
            k = len(tc)
            q[n, tc] = pt[c, :k] + r[n - 1, tc]
            q[n, pc] = pp[c, :k] + r[n - 1, pc]
    return q


# ---- Warp kernel ------------------------------------------------------------------------


@wp.func
def _link_vectors(t: wp.float64, p: wp.float64, x: wp.vec3d, y: wp.vec3d, z: wp.vec3d, lk: wp.float64):
    st = wp.sin(t)
    ct = wp.cos(t)
    sp = wp.sin(p)
    cp = wp.cos(p)
    u = x * (st * cp) + y * (st * sp) + z * ct
    gt = (x * (ct * cp) + y * (ct * sp) - z * st) * lk
    gp = (y * (st * cp) - x * (st * sp)) * lk
    return u * lk, gt, gp


@wp.func
def _start_angle(q: wp.array(dtype=wp.int64), row1: int, row2: int, col: int, step: wp.float64, velocity: int):
    a1 = wp.float64(q[row1 + col]) * step
    if velocity != 0:
        a2 = wp.float64(q[row2 + col]) * step
        return wp.float64(2.0) * a1 - a2
    return a1


@wp.kernel
def ik_kernel(
    chain_link_start: wp.array(dtype=wp.int32),
    chain_mode: wp.array(dtype=wp.int32),
    chain_frames: wp.array(dtype=wp.int32),
    chain_q_start: wp.array(dtype=wp.int64),
    chain_stride: wp.array(dtype=wp.int32),
    chain_ee_start: wp.array(dtype=wp.int64),
    chain_ee_stride: wp.array(dtype=wp.int32),
    chain_s_ee: wp.array(dtype=wp.float64),
    link_theta_col: wp.array(dtype=wp.int32),
    link_phi_col: wp.array(dtype=wp.int32),
    link_length: wp.array(dtype=wp.float64),
    link_x: wp.array(dtype=wp.vec3d),
    link_y: wp.array(dtype=wp.vec3d),
    link_z: wp.array(dtype=wp.vec3d),
    link_step: wp.array(dtype=wp.float64),
    ee: wp.array(dtype=wp.int64),
    integrate: int,
    # outputs (q is read, and written when integrating)
    q: wp.array(dtype=wp.int64),
    r: wp.array(dtype=wp.int64),
):
    """One thread per (clip, chain), frames in order.

    A clip's integers are a flat row-major (F, S) block of ``q`` from ``chain_q_start`` (S =
    ``chain_stride``); its residuals use the same addressing in ``r`` (row n-1 holds frame n's
    residuals, the last row unused), so several clips can share one launch. ``ee`` holds chain
    c's frame-n targets at ``chain_ee_start + n * chain_ee_stride``. ``integrate`` 0 writes ``r``
    from ``q``; 1 rebuilds ``q`` of frames 1.. from ``r``."""
    c = wp.tid()
    mode = chain_mode[c]
    if mode == 0:
        return
    velocity = int(0)
    if mode == 4:
        velocity = 1
    k0 = chain_link_start[c]
    k1 = chain_link_start[c + 1]
    stride = chain_stride[c]
    base = chain_q_start[c]
    s_ee = chain_s_ee[c]
    damping = wp.float64(DAMPING)
    for n in range(1, chain_frames[c]):
        row1 = int(base) + (n - 1) * stride
        row2 = row1
        if n >= 2:
            row2 = row1 - stride
        e0 = int(chain_ee_start[c]) + n * chain_ee_stride[c]
        target = wp.vec3d(wp.float64(ee[e0]) * s_ee, wp.float64(ee[e0 + 1]) * s_ee, wp.float64(ee[e0 + 2]) * s_ee)
        f = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
        a00 = wp.float64(0.0)
        a11 = wp.float64(0.0)
        a22 = wp.float64(0.0)
        a01 = wp.float64(0.0)
        a02 = wp.float64(0.0)
        a12 = wp.float64(0.0)
        for k in range(k0, k1):
            t = _start_angle(q, row1, row2, link_theta_col[k], link_step[k], velocity)
            p = _start_angle(q, row1, row2, link_phi_col[k], link_step[k], velocity)
            lu, gt, gp = _link_vectors(t, p, link_x[k], link_y[k], link_z[k], link_length[k])
            f = f + lu
            a00 = a00 + (gt[0] * gt[0] + gp[0] * gp[0])
            a11 = a11 + (gt[1] * gt[1] + gp[1] * gp[1])
            a22 = a22 + (gt[2] * gt[2] + gp[2] * gp[2])
            a01 = a01 + (gt[0] * gt[1] + gp[0] * gp[1])
            a02 = a02 + (gt[0] * gt[2] + gp[0] * gp[2])
            a12 = a12 + (gt[1] * gt[2] + gp[1] * gp[2])
        lam2 = damping * (a00 + a11 + a22) / wp.float64(3.0)
        m00 = a00 + lam2
        m11 = a11 + lam2
        m22 = a22 + lam2
        c00 = m11 * m22 - a12 * a12
        c01 = a02 * a12 - a01 * m22
        c02 = a01 * a12 - a02 * m11
        c11 = m00 * m22 - a02 * a02
        c12 = a01 * a02 - m00 * a12
        c22 = m00 * m11 - a01 * a01
        det = m00 * c00 + a01 * c01 + a02 * c02
        inv = wp.float64(0.0)
        if det > wp.float64(0.0):
            inv = wp.float64(1.0) / det
        res = target - f
        y0 = (c00 * res[0] + c01 * res[1] + c02 * res[2]) * inv
        y1 = (c01 * res[0] + c11 * res[1] + c12 * res[2]) * inv
        y2 = (c02 * res[0] + c12 * res[1] + c22 * res[2]) * inv
        row = row1 + stride
        for k in range(k0, k1):
            step = link_step[k]
            tcol = link_theta_col[k]
            pcol = link_phi_col[k]
            t = _start_angle(q, row1, row2, tcol, step, velocity)
            p = _start_angle(q, row1, row2, pcol, step, velocity)
            lu, gt, gp = _link_vectors(t, p, link_x[k], link_y[k], link_z[k], link_length[k])
            pt = wp.int64(wp.rint((t + (gt[0] * y0 + gt[1] * y1 + gt[2] * y2)) / step))
            pp = wp.int64(wp.rint((p + (gp[0] * y0 + gp[1] * y1 + gp[2] * y2)) / step))
            if integrate != 0:
                q[row + tcol] = pt + r[row - stride + tcol]
                q[row + pcol] = pp + r[row - stride + pcol]
            else:
                r[row - stride + tcol] = q[row + tcol] - pt
                r[row - stride + pcol] = q[row + pcol] - pp


def _launch(q: np.ndarray, r: np.ndarray, table: ChainTable, ee, s_ee, modes, integrate: bool, device):
    """Run :func:`ik_kernel` on one clip. ``r`` is padded to (F, S) so r rows align with q rows
    minus one (row n-1 of the residuals sits at flat row n-1)."""
    frames, streams = q.shape
    chains = table.num_chains
    counts = table.link_count.astype(np.int64)
    link_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    mask = np.arange(table.theta_col.shape[1])[None, :] < counts[:, None]
    axes = table.axes[mask]
    vec = lambda a: wp.array(np.ascontiguousarray(a), dtype=wp.vec3d, device=device)  # noqa: E731
    i32 = lambda a: wp.array(np.ascontiguousarray(a, np.int32), dtype=wp.int32, device=device)  # noqa: E731
    f64 = lambda a: wp.array(np.ascontiguousarray(a, np.float64), dtype=wp.float64, device=device)  # noqa: E731
    i64 = lambda a: wp.array(np.ascontiguousarray(a, np.int64).ravel(), dtype=wp.int64, device=device)  # noqa: E731
    q_dev = i64(q)
    r_dev = i64(r)
    wp.launch(
        ik_kernel,
        dim=chains,
        inputs=[
            i32(link_start),
            i32(modes),
            i32(np.full(chains, frames)),
            i64(np.zeros(chains)),
            i32(np.full(chains, streams)),
            i64(np.arange(chains) * 3),
            i32(np.full(chains, 3 * chains)),
            f64(np.full(chains, s_ee)),
            i32(table.theta_col[mask]),
            i32(table.phi_col[mask]),
            f64(table.length[mask]),
            vec(axes[:, 0]),
            vec(axes[:, 1]),
            vec(axes[:, 2]),
            f64(table.step[mask]),
            i64(ee),
            int(integrate),
        ],
        outputs=[q_dev, r_dev],
        device=device,
    )
    return q_dev.numpy().reshape(frames, streams), r_dev.numpy().reshape(frames, streams)


def ik_residuals(q, table: ChainTable, ee, s_ee: float, modes, out=None, device="cpu") -> np.ndarray:
    """Warp twin of :func:`ik_residuals_numpy` (same arguments, same integers)."""
    q, ee, modes = _check(q, table, ee, modes)
    frames = q.shape[0]
    r = np.zeros((frames, q.shape[1]), np.int64)
    if out is not None and frames > 1:
        r[:-1] = out
    if frames < 2 or table.num_chains == 0 or not np.any(modes):
        return r[:-1] if frames else r[:0]
    _, r = _launch(q, r, table, ee, s_ee, modes, False, device)
    return r[:-1]


def ik_integrate(q, r, table: ChainTable, ee, s_ee: float, modes, device="cpu") -> np.ndarray:
    """Warp twin of :func:`ik_integrate_numpy`."""
    q, ee, modes = _check(q, table, ee, modes)
    frames = q.shape[0]
    if frames < 2 or table.num_chains == 0 or not np.any(modes):
        return q.copy()
    rp = np.zeros((frames, q.shape[1]), np.int64)
    rp[:-1] = r
    q_out, _ = _launch(q, rp, table, ee, s_ee, modes, True, device)
    return q_out
