"""Rotation helpers over numpy arrays that broadcast over leading batch dimensions.

Conventions, fixed for the whole project:
- quaternions are ``xyzw`` (Warp's order), unit length, float64, shape ``[..., 4]``;
- rotation vectors are axis * angle in radians, shape ``[..., 3]``;
- Euler orders are strings such as ``"ZXY"``: intrinsic rotations applied in the listed order,
  i.e. ``R = R_Z(a) @ R_X(b) @ R_Y(c)`` for ``"ZXY"`` with angles ``(a, b, c)``, as BVH does.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "quat_identity",
    "quat_mul",
    "quat_conj",
    "quat_rotate",
    "quat_normalize",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_angle",
    "euler_to_quat",
    "quat_to_euler",
    "quat_to_rotvec",
    "rotvec_to_quat",
    "quat_unroll",
    "axis_angle_quat",
]

_AXIS = {"X": 0, "Y": 1, "Z": 2}


def quat_identity(shape: tuple[int, ...] = ()) -> np.ndarray:
    q = np.zeros(shape + (4,))
    q[..., 3] = 1.0
    return q


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v [..., 3]`` by unit quaternions ``q [..., 4]``."""
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` to unit quaternions (Shepperd's method, stable everywhere)."""
    m = np.asarray(m, dtype=np.float64)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cand = np.stack(
        [
            np.stack([1 + 2 * m[..., 0, 0] - tr, m[..., 0, 1] + m[..., 1, 0],
                      m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]], -1),
            np.stack([m[..., 0, 1] + m[..., 1, 0], 1 + 2 * m[..., 1, 1] - tr,
                      m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]], -1),
            np.stack([m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                      1 + 2 * m[..., 2, 2] - tr, m[..., 1, 0] - m[..., 0, 1]], -1),
            np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                      m[..., 1, 0] - m[..., 0, 1], 1 + tr], -1),
        ],
        axis=-2,
    )
    diag = np.stack([m[..., 0, 0], m[..., 1, 1], m[..., 2, 2], tr], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = quat_normalize(q)
    return np.where(q[..., 3:4] < 0, -q, q)


def quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Geodesic angle in radians between rotations ``a`` and ``b``."""
    d = quat_mul(quat_conj(a), b)  # atan2 form keeps full precision near zero
    return 2.0 * np.arctan2(np.linalg.norm(d[..., :3], axis=-1), np.abs(d[..., 3]))


def axis_angle_quat(axis: int, angle: np.ndarray) -> np.ndarray:
    """Quaternions of rotations by ``angle`` (radians) about coordinate axis 0, 1 or 2."""
    angle = np.asarray(angle, dtype=np.float64)
    q = np.zeros(angle.shape + (4,))
    q[..., axis] = np.sin(0.5 * angle)
    q[..., 3] = np.cos(0.5 * angle)
    return q


def euler_to_quat(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic Euler angles in degrees ``[..., len(order)]`` to quaternions.

    ``order`` lists the axes as the BVH CHANNELS line does; it may hold 1 to 3 axes.
    """
    rad = np.deg2rad(np.asarray(angles_deg, dtype=np.float64))
    q = quat_identity(rad.shape[:-1])
    for k, name in enumerate(order):
        q = quat_mul(q, axis_angle_quat(_AXIS[name], rad[..., k]))
    return q


def quat_to_euler(q: np.ndarray, order: str) -> np.ndarray:
    """Quaternions to intrinsic Euler angles in degrees for a permutation ``order`` of "XYZ".

    Returns the branch with the middle angle in [-90, 90]; at gimbal lock the last angle is 0.
    Orders with fewer than three axes are solved exactly only when the rotation lies in them.
    """
    if len(order) != 3:
        return _quat_to_partial_euler(q, order)
    i, j, k = (_AXIS[c] for c in order)
    s = 1.0 if (j - i) % 3 == 1 else -1.0  # +1 for cyclic orders (XYZ, YZX, ZXY)
    m = quat_to_matrix(q)
    sin_b = np.clip(s * m[..., i, k], -1.0, 1.0)
    b = np.arcsin(sin_b)
    a = np.arctan2(-s * m[..., j, k], m[..., k, k])
    c = np.arctan2(-s * m[..., i, j], m[..., i, i])
    lock = np.abs(sin_b) > 1.0 - 1e-12
    if np.any(lock):
        # gimbal lock: only a +- c is defined; put it all into a
        a_lock = np.arctan2(s * m[..., k, j], m[..., j, j])
        a = np.where(lock, a_lock, a)
        c = np.where(lock, 0.0, c)
    return np.rad2deg(np.stack([a, b, c], axis=-1))


def _quat_to_partial_euler(q: np.ndarray, order: str) -> np.ndarray:
    if len(order) == 0:
        return np.zeros(q.shape[:-1] + (0,))
    if len(order) == 1:
        ax = _AXIS[order]
        return np.rad2deg(2.0 * np.arctan2(q[..., ax], q[..., 3]))[..., None]
    # two axes: complete with the missing axis last, then drop it (exact when it is ~0)
    missing = next(c for c in "XYZ" if c not in order)
    return quat_to_euler(q, order + missing)[..., :2]


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Unit quaternions to rotation vectors with angle in [0, pi] (w >= 0 hemisphere)."""
    q = np.where(q[..., 3:4] < 0, -q, q)
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 3])
    small = s < 1e-12
    scale = np.where(small, 2.0, angle / np.where(small, 1.0, s))
    return v * scale[..., None]


def rotvec_to_quat(r: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(r, axis=-1)
    half = 0.5 * angle
    small = angle < 1e-12
    k = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([r * k[..., None], np.cos(half)[..., None]], axis=-1)


def quat_unroll(q: np.ndarray, axis: int = 0) -> np.ndarray:
    """Flip signs along ``axis`` (time) so consecutive quaternions lie in one hemisphere."""
    q = np.moveaxis(np.array(q, dtype=np.float64), axis, 0)
    if q.shape[0] > 1:
        dots = np.sum(q[1:] * q[:-1], axis=-1)
        flips = np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)
        q[1:] *= flips[..., None]
    return np.moveaxis(q, 0, axis)
