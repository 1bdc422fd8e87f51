"""Geometry of the paper's two-angle form, made invertible: direction of the axis link + twist.

A DIRECTION joint's world rotation is coded as the spherical angles (theta, phi) of its axis
link's world direction ``u`` in a per-joint pole frame, plus a twist about ``u``. The twist is
measured against a reference built from the *decoded* parent rotation ``P``: the minimal swing
that takes ``P * rest_axis`` onto ``u``, applied after ``P``. So the decoded world rotation is
``R = Rot(u, twist) * Swing(P * rest_axis -> u) * P``, and its error is at most the direction
error plus the twist error, whatever the parent's error was (closed loop down the tree).

The pole of each joint's frame is the direction its link visits least, so phi stays defined
(sin theta far from 0) and theta far from the poles for typical motion.
"""

from __future__ import annotations

import numpy as np

from mocap_archive.rotations import quat_conj, quat_mul, quat_normalize, quat_rotate

__all__ = [
    "pole_frame_axes",
    "spherical_to_unit",
    "unit_to_spherical",
    "swing_quat",
    "direction_rotation",
    "twist_angle",
    "choose_pole",
]


def _least_aligned_axis(v: np.ndarray) -> np.ndarray:
    e = np.zeros(v.shape)
    idx = np.argmin(np.abs(v), axis=-1)
    np.put_along_axis(e, idx[..., None], 1.0, axis=-1)
    return e


def pole_frame_axes(pole: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orthonormal (x, y, z) with z along ``pole`` ``[..., 3]``, derived deterministically."""
    z = pole / np.linalg.norm(pole, axis=-1, keepdims=True)
    x = np.cross(z, _least_aligned_axis(z))
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    return x, np.cross(z, x), z


def spherical_to_unit(theta: np.ndarray, phi: np.ndarray, x, y, z) -> np.ndarray:
    st = np.sin(theta)[..., None]
    return st * np.cos(phi)[..., None] * x + st * np.sin(phi)[..., None] * y + np.cos(theta)[..., None] * z


def unit_to_spherical(u: np.ndarray, x, y, z) -> tuple[np.ndarray, np.ndarray]:
    """(theta, phi) with phi unwrapped over the leading (time) axis."""
    ux, uy, uz = u @ x, u @ y, u @ z
    theta = np.arctan2(np.hypot(ux, uy), uz)
    phi = np.unwrap(np.arctan2(uy, ux), axis=0)
    return theta, phi


def swing_quat(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimal rotation taking unit vectors ``a`` onto ``b`` (any fixed axis when opposite)."""
    dot = np.sum(a * b, axis=-1, keepdims=True)
    axis = np.cross(a, b)
    opposite = dot[..., 0] < -1.0 + 1e-12
    if np.any(opposite):
        perp = np.cross(a, _least_aligned_axis(a))
        perp /= np.linalg.norm(perp, axis=-1, keepdims=True)
        axis = np.where(opposite[..., None], perp, axis)
        dot = np.where(opposite[..., None], 0.0 * dot - 1.0, dot)
    q = np.concatenate([axis, 1.0 + dot], axis=-1)
    q = np.where(opposite[..., None], np.concatenate([axis, np.zeros_like(dot)], -1), q)
    return quat_normalize(q)


def _reference(parent_rot: np.ndarray, rest_axis: np.ndarray, u: np.ndarray) -> np.ndarray:
    a = quat_rotate(parent_rot, np.broadcast_to(rest_axis, u.shape))
    return quat_mul(swing_quat(a, u), parent_rot)


def direction_rotation(
    parent_rot: np.ndarray, rest_axis: np.ndarray, u: np.ndarray, twist: np.ndarray
) -> np.ndarray:
    """World rotation ``Rot(u, twist) * Swing(P rest_axis -> u) * P`` for ``(F,)`` frames."""
    half = 0.5 * np.asarray(twist)[..., None]
    about_u = np.concatenate([u * np.sin(half), np.cos(half)], axis=-1)
    return quat_mul(about_u, _reference(parent_rot, rest_axis, u))


def twist_angle(
    parent_rot: np.ndarray, rest_axis: np.ndarray, u_dec: np.ndarray, world_rot: np.ndarray
) -> np.ndarray:
    """Encoder side: the twist that brings the reference closest to the true world rotation.

    The true rotation is first swung minimally so its axis lies on the decoded direction; the
    remaining rotation about ``u_dec`` is the twist (unwrapped over time).
    """
    true_axis = quat_rotate(world_rot, np.broadcast_to(rest_axis, u_dec.shape))
    aligned = quat_mul(swing_quat(true_axis, u_dec), world_rot)
    d = quat_mul(aligned, quat_conj(_reference(parent_rot, rest_axis, u_dec)))
    tw = 2.0 * np.arctan2(np.sum(d[..., :3] * u_dec, axis=-1), d[..., 3])
    return np.unwrap(tw, axis=0)


def choose_pole(u: np.ndarray) -> np.ndarray:
    """Unit vector (float32-exact) least aligned with the directions ``u (F, 3)``."""
    _, vecs = np.linalg.eigh(u.T @ u)
    pole = vecs[:, 0].astype(np.float32).astype(np.float64)
    return pole / np.linalg.norm(pole)
