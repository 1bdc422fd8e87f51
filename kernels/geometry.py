"""Geometry of the paper's two-angle form, made invertible, and rotation-vector maps: each Warp
function beside its numpy twin (``*_numpy``), so kernels and references share one definition.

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

import math
import string

import numpy as np
import warp as wp

from mocap_archive.rotations import quat_conj, quat_mul, quat_normalize, quat_rotate

__all__ = [
    "least_aligned_axis",
    "swing_quat",
    "direction_reference",
    "wrapped_twist",
    "direction_rotation",
    "spherical_to_unit",
    "rotvec_to_quat",
    "rotvec_c",
    "continuous_rotvec",
    "atan_ratio",
    "pole_frame_axes",
    "pole_from_moments",
    "swing_quat_numpy",
    "direction_reference_numpy",
    "wrapped_twist_numpy",
    "direction_rotation_numpy",
    "spherical_to_unit_numpy",
    "continuous_rotvec_numpy",
    "atan_ratio_numpy",
]

# ---- Warp functions -----------------------------------------------------------------------


@wp.func
def least_aligned_axis(v: wp.vec3d) -> wp.vec3d:
    """Unit coordinate axis of the smallest ``|v_i|`` (first on ties, as ``np.argmin``)."""
    ax = wp.abs(v[0])
    ay = wp.abs(v[1])
    az = wp.abs(v[2])
    zero = wp.float64(0.0)
    one = wp.float64(1.0)
    if ax <= ay and ax <= az:
        return wp.vec3d(one, zero, zero)
    if ay <= az:
        return wp.vec3d(zero, one, zero)
    return wp.vec3d(zero, zero, one)


@wp.func
def swing_quat(a: wp.vec3d, b: wp.vec3d) -> wp.quatd:
    """Minimal rotation taking unit ``a`` onto unit ``b`` (:func:`swing_quat_numpy`)."""
    dot = wp.dot(a, b)
    if dot < wp.float64(-1.0 + 1e-12):
        perp = wp.normalize(wp.cross(a, least_aligned_axis(a)))
        return wp.normalize(wp.quatd(perp[0], perp[1], perp[2], wp.float64(0.0)))
    axis = wp.cross(a, b)
    return wp.normalize(wp.quatd(axis[0], axis[1], axis[2], wp.float64(1.0) + dot))


@wp.func
def direction_reference(parent_rot: wp.quatd, rest_axis: wp.vec3d, u: wp.vec3d) -> wp.quatd:
    """``Swing(P rest_axis -> u) * P``: the twist-zero world rotation of a DIRECTION joint."""
    return swing_quat(wp.quat_rotate(parent_rot, rest_axis), u) * parent_rot


@wp.func
def wrapped_twist(reference: wp.quatd, u: wp.vec3d, world_rot: wp.quatd) -> wp.float64:
    """The twist bringing ``reference`` closest to ``world_rot``, in ``(-pi, pi]``: the twist
    part about ``u`` of ``world_rot * reference^-1`` (see :func:`wrapped_twist_numpy`)."""
    d = world_rot * wp.quat_inverse(reference)
    return wp.float64(2.0) * wp.atan2(d[0] * u[0] + d[1] * u[1] + d[2] * u[2], d[3])


@wp.func
def direction_rotation(reference: wp.quatd, u: wp.vec3d, twist: wp.float64) -> wp.quatd:
    """``Rot(u, twist) * reference`` (:func:`direction_rotation_numpy`)."""
    half = wp.float64(0.5) * twist
    s = wp.sin(half)
    return wp.quatd(u[0] * s, u[1] * s, u[2] * s, wp.cos(half)) * reference


@wp.func
def spherical_to_unit(theta: wp.float64, phi: wp.float64, frame: wp.mat33d) -> wp.vec3d:
    """Unit vector of polar ``theta`` and azimuth ``phi`` in the pole frame (rows x, y, z)."""
    st = wp.sin(theta)
    return (st * wp.cos(phi)) * frame[0] + (st * wp.sin(phi)) * frame[1] + wp.cos(theta) * frame[2]


def _poly(coefficients: list[float], x: str, x2: str, x4: str, x8: str) -> str:
    """C text of ``sum c_n x**n`` (n < 16) in Estrin form: short dependency chains, so the
    rotations of consecutive joints overlap in the CPU's pipelines."""
    terms = [repr(v) for v in coefficients]
    level = [f"({terms[i]} + {terms[i + 1]} * {x})" if i + 1 < len(terms) else terms[i] for i in range(0, len(terms), 2)]
    for power in (x2, x4, x8):
        level = [f"({level[i]} + {level[i + 1]} * {power})" if i + 1 < len(level) else level[i]
                 for i in range(0, len(level), 2)]
    assert len(level) == 1, "at most 16 coefficients"
    return level[0]


_ROTVEC = string.Template("""{
    const double a2_ = $x0 * $x0 + $x1 * $x1 + $x2 * $x2;
    if (a2_ <= 64.0) {
        const double x_ = a2_ * 0.0625, x2_ = x_ * x_, x4_ = x2_ * x2_, x8_ = x4_ * x4_;
        const bool small_ = a2_ <= 4.0;  // most joints: fewer terms reach the same accuracy
        const double s_ = small_ ? $S_SMALL : $S, c_ = small_ ? $C_SMALL : $C;
        const double k_ = 0.5 * s_ * c_;
        $out[0] = $x0 * k_; $out[1] = $x1 * k_; $out[2] = $x2 * k_; $out[3] = c_ * c_ - x_ * s_ * s_;
    } else {
        const double a_ = wp::sqrt(a2_), k_ = wp::sin(0.5 * a_) / a_;
        $out[0] = $x0 * k_; $out[1] = $x1 * k_; $out[2] = $x2 * k_; $out[3] = wp::cos(0.5 * a_);
    }
}""").safe_substitute(
    # angle <= 8 (x <= 4): remainders below 1e-18; angle <= 2 (x <= 1/4): below 5e-17 with 7 and 8 terms
    S=_poly([(-1) ** n / math.factorial(2 * n + 1) for n in range(12)], "x_", "x2_", "x4_", "x8_"),
    C=_poly([(-1) ** n / math.factorial(2 * n) for n in range(13)], "x_", "x2_", "x4_", "x8_"),
    S_SMALL=_poly([(-1) ** n / math.factorial(2 * n + 1) for n in range(7)], "x_", "x2_", "x4_", "x8_"),
    C_SMALL=_poly([(-1) ** n / math.factorial(2 * n) for n in range(8)], "x_", "x2_", "x4_", "x8_"),
)


def rotvec_c(x0: str, x1: str, x2: str, out: str) -> str:
    """C block writing the quaternion of rotation vector ``(x0, x1, x2)`` to ``out[0..3]``
    (:func:`rotvec_to_quat`; the decoder's native loops inline it)."""
    return string.Template(_ROTVEC).substitute(x0=x0, x1=x1, x2=x2, out=out)


@wp.func_native(
    "double o[4];\n" + rotvec_c("r[0]", "r[1]", "r[2]", "o") + "\nreturn wp::quat_t<double>(o[0], o[1], o[2], o[3]);"
)
def rotvec_to_quat(r: wp.vec3d) -> wp.quatd:
    """``rotations.rotvec_to_quat`` without trigonometric calls: with ``h = angle / 4`` and
    ``x = h**2``, ``sin(h) / h`` and ``cos(h)`` are even Taylor series in ``x``; on
    ``angle <= 8`` their first 12 and 13 terms leave a remainder below 1e-18 (7 and 8 terms
    below 5e-17 on ``angle <= 2``, most joints), and two double-angle steps give
    ``sin(angle / 2) / angle = S C / 2`` and ``cos(angle / 2) = C**2 - x S**2``: the libm form
    to a few ulps (tests: 2e-15). Longer vectors (only from hostile bytes) take the libm form.
    The encoder's verification (``kernels.quantize``, ``kernels.rdoq``) and the decoder
    (``kernels.reconstruct``) run this same code; in the encoder it replaced three libm calls
    (sqrt, sin, cos) a LOCAL joint a frame a trial."""
    ...


#: ``atan(t) / t = sum_k (-1)**k t**(2k) / (2k + 1)``: on ``t**2 <= 1/16`` (rotations of up to
#: 2 atan(1/4), 28 degrees: most joints of most frames) its first 13 terms leave a remainder
#: below 1e-17, so the encoder's hottest map (a rotation vector a joint, a frame and a trial)
#: needs no atan2, sqrt or division by |v| there. Kernel and twin add the terms in one order.
ATAN_RATIO_TERMS = tuple((-1) ** k / (2 * k + 1) for k in range(13))
ATAN_RATIO_MAX_T2 = 0.0625
(_C0, _C1, _C2, _C3, _C4, _C5, _C6, _C7, _C8, _C9, _C10, _C11, _C12) = (wp.constant(wp.float64(c)) for c in ATAN_RATIO_TERMS)
_W_T2_MAX = wp.constant(wp.float64(ATAN_RATIO_MAX_T2))


@wp.func
def atan_ratio(x: wp.float64) -> wp.float64:
    """``atan(t) / t`` for ``x = t**2 <= 1/16`` (:func:`atan_ratio_numpy`), in Estrin form."""
    x2 = x * x
    x4 = x2 * x2
    x8 = x4 * x4
    a = (_C0 + _C1 * x) + (_C2 + _C3 * x) * x2
    b = (_C4 + _C5 * x) + (_C6 + _C7 * x) * x2
    c = (_C8 + _C9 * x) + (_C10 + _C11 * x) * x2
    return (a + b * x4) + (c + _C12 * x4) * x8


@wp.func
def continuous_rotvec(q: wp.quatd) -> wp.vec3d:
    """Rotation vector with angle 2 atan2(|v|, w) in [0, 2 pi): no flip at half a turn
    (:func:`continuous_rotvec_numpy`)."""
    v = wp.vec3d(q[0], q[1], q[2])
    w = q[3]
    s2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    if w > wp.float64(0.0) and s2 <= _W_T2_MAX * (w * w):
        return v * (wp.float64(2.0) * atan_ratio(s2 / (w * w)) / w)
    s = wp.sqrt(s2)
    scale = wp.float64(2.0)
    if s >= wp.float64(1e-12):
        scale = wp.float64(2.0) * wp.atan2(s, w) / s
    return v * scale


# ---- numpy twins ----------------------------------------------------------------------------


def least_aligned_axis_numpy(v: np.ndarray) -> np.ndarray:
    e = np.zeros(v.shape)
    idx = np.argmin(np.abs(v), axis=-1)
    np.put_along_axis(e, idx[..., None], 1.0, axis=-1)
    return e


def pole_frame_axes(pole: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orthonormal (x, y, z) with z along ``pole`` ``[..., 3]``, derived deterministically."""
    z = pole / np.linalg.norm(pole, axis=-1, keepdims=True)
    x = np.cross(z, least_aligned_axis_numpy(z))
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    return x, np.cross(z, x), z


def pole_from_moments(moments: np.ndarray) -> np.ndarray:
    """Unit poles ``(..., 3)`` least aligned with the directions whose moment matrices
    ``sum u u^T`` are ``moments (..., 3, 3)`` (the encoder stores them as octahedral codes)."""
    _, vecs = np.linalg.eigh(moments)
    return vecs[..., :, 0] / np.linalg.norm(vecs[..., :, 0], axis=-1, keepdims=True)


def spherical_to_unit_numpy(theta: np.ndarray, phi: np.ndarray, x, y, z) -> np.ndarray:
    st = np.sin(theta)[..., None]
    return st * np.cos(phi)[..., None] * x + st * np.sin(phi)[..., None] * y + np.cos(theta)[..., None] * z


def swing_quat_numpy(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimal rotation taking unit vectors ``a`` onto ``b`` (any fixed axis when opposite)."""
    dot = np.sum(a * b, axis=-1, keepdims=True)
    axis = np.cross(a, b)
    opposite = dot[..., 0] < -1.0 + 1e-12
    if np.any(opposite):
        perp = np.cross(a, least_aligned_axis_numpy(a))
        perp /= np.linalg.norm(perp, axis=-1, keepdims=True)
        axis = np.where(opposite[..., None], perp, axis)
        dot = np.where(opposite[..., None], 0.0 * dot - 1.0, dot)
    q = np.concatenate([axis, 1.0 + dot], axis=-1)
    q = np.where(opposite[..., None], np.concatenate([axis, np.zeros_like(dot)], -1), q)
    return quat_normalize(q)


def direction_reference_numpy(parent_rot: np.ndarray, rest_axis: np.ndarray, u: np.ndarray) -> np.ndarray:
    a = quat_rotate(parent_rot, np.broadcast_to(rest_axis, u.shape))
    return quat_mul(swing_quat_numpy(a, u), parent_rot)


def direction_rotation_numpy(
    parent_rot: np.ndarray, rest_axis: np.ndarray, u: np.ndarray, twist: np.ndarray
) -> np.ndarray:
    """World rotation ``Rot(u, twist) * Swing(P rest_axis -> u) * P`` for ``(F,)`` frames."""
    half = 0.5 * np.asarray(twist)[..., None]
    about_u = np.concatenate([u * np.sin(half), np.cos(half)], axis=-1)
    return quat_mul(about_u, direction_reference_numpy(parent_rot, rest_axis, u))


def wrapped_twist_numpy(
    parent_rot: np.ndarray, rest_axis: np.ndarray, u: np.ndarray, world_rot: np.ndarray
) -> np.ndarray:
    """The twist (in ``(-pi, pi]``) that brings the reference of direction ``u`` closest to the
    true ``world_rot``: the true rotation swung minimally so its axis lies on ``u``, then the
    remaining rotation about ``u``. That is the twist part about ``u`` of ``E = world_rot *
    reference^-1`` (a rotation taking ``u`` to the true axis): in the swing-twist split
    ``E = swing * twist`` the swing is that minimal one, and the twist's angle is
    ``2 atan2(E_xyz . u, E_w)``, with no swing to build."""
    d = quat_mul(world_rot, quat_conj(direction_reference_numpy(parent_rot, rest_axis, u)))
    return 2.0 * np.arctan2(np.sum(d[..., :3] * u, axis=-1), d[..., 3])


def atan_ratio_numpy(x: np.ndarray) -> np.ndarray:
    """:func:`atan_ratio`, term for term."""
    c = ATAN_RATIO_TERMS
    x2 = x * x
    x4 = x2 * x2
    x8 = x4 * x4
    a = (c[0] + c[1] * x) + (c[2] + c[3] * x) * x2
    b = (c[4] + c[5] * x) + (c[6] + c[7] * x) * x2
    d = (c[8] + c[9] * x) + (c[10] + c[11] * x) * x2
    return (a + b * x4) + (d + c[12] * x4) * x8


def continuous_rotvec_numpy(q: np.ndarray) -> np.ndarray:
    """Rotation vectors of quaternions ``(..., 4)``, angle 2 atan2(|v|, w) in [0, 2 pi)."""
    v = q[..., :3]
    w = q[..., 3]
    s2 = v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1] + v[..., 2] * v[..., 2]
    series = (w > 0.0) & (s2 <= ATAN_RATIO_MAX_T2 * (w * w))
    w2 = np.where(series, w * w, 1.0)
    near = 2.0 * atan_ratio_numpy(np.where(series, s2 / w2, 0.0)) / np.where(series, w, 1.0)
    s = np.sqrt(s2)
    far = np.where(s < 1e-12, 2.0, 2.0 * np.arctan2(s, w) / np.where(s < 1e-12, 1.0, s))
    return v * np.where(series, near, far)[..., None]
