"""Quaternion maths for kernels, written as :mod:`mocap_archive.rotations` writes it.

Warp's built-in ``q * r`` and ``wp.quat_rotate`` order their sums differently from the numpy
helpers, which leaves last-bit differences between a kernel and its numpy twin. These functions
spell out the very expressions of ``rotations.quat_mul`` / ``quat_rotate`` (xyzw), so a kernel
on the CPU reproduces its numpy reference bit for bit (a CUDA build may still fuse multiply-adds).
Generic over float32 and float64.
"""

from __future__ import annotations

from typing import Any

import warp as wp

__all__ = ["quat_mul", "quat_rotate", "cross", "axis_angle_quat"]


@wp.func
def quat_mul(a: Any, b: Any):
    """Hamilton product ``a * b`` (``rotations.quat_mul``)."""
    return type(a)(
        a[3] * b[0] + a[0] * b[3] + a[1] * b[2] - a[2] * b[1],
        a[3] * b[1] - a[0] * b[2] + a[1] * b[3] + a[2] * b[0],
        a[3] * b[2] + a[0] * b[1] - a[1] * b[0] + a[2] * b[3],
        a[3] * b[3] - a[0] * b[0] - a[1] * b[1] - a[2] * b[2],
    )


@wp.func
def cross(a: Any, b: Any):
    """``np.cross`` of two 3-vectors."""
    return type(a)(a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@wp.func
def quat_rotate(q: Any, v: Any):
    """``v`` rotated by unit ``q`` (``rotations.quat_rotate``)."""
    u = type(v)(q[0], q[1], q[2])
    t = type(q[0])(2.0) * cross(u, v)
    return v + q[3] * t + cross(u, t)


@wp.func
def axis_angle_quat(axis: int, angle: wp.float64):
    """Rotation by ``angle`` (radians) about coordinate axis 0, 1 or 2 (``rotations.axis_angle_quat``)."""
    half = wp.float64(0.5) * angle
    s = wp.sin(half)
    q = wp.quatd(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0), wp.cos(half))
    q[axis] = s
    return q
