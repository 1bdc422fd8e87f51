"""Decoded stream values to local rotations and translations (the decoder's geometry).

The encoder runs the same walk inside its verification loop, passing a ``fill`` hook that
quantizes each coded joint against the decoded parent just before it is used (a LOCAL joint's
rotation relative to the decoded parent world rotation, a DIRECTION joint's twist), so world
rotation errors do not accumulate down the tree, and what the encoder measures is exactly what
a decoder will produce.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from mocap_archive.codec.layout import Layout, RotMode, StreamKind, TransMode
from mocap_archive.codec.twoangle import direction_rotation, pole_frame_axes, spherical_to_unit
from mocap_archive.rotations import euler_to_quat, quat_conj, quat_identity, quat_mul, rotvec_to_quat

__all__ = ["reconstruct", "Fill"]

#: encoder hook: (joint, decoded parent world rotation (F, 4), values (F, S)) -> None, fills
#: the joint's LOCAL or DIRECTION streams in ``values`` in place
Fill = Callable[[int, np.ndarray, np.ndarray], None]


def reconstruct(
    layout: Layout,
    values: np.ndarray,
    fixed: np.ndarray,
    poles: np.ndarray,
    fill: Fill | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations ``(F, J, 4)`` and translations ``(F, J, 3)`` from decoded values.

    Args:
        layout: the clip's modes and streams.
        values: float64 ``(F, S)``, stream values on their grids (integers times steps).
        fixed: exact channel values of FIXED joints, in ``layout.fixed_columns()`` order.
        poles: float64 ``(J, 3)`` unit pole vectors of DIRECTION joints (other rows unused).
        fill: encoder-only hook, see :data:`Fill`.
    """
    sk = layout.skeleton
    frames = values.shape[0]
    lrot = quat_identity((frames, sk.num_joints))
    ltrans = np.broadcast_to(sk.offsets, (frames, sk.num_joints, 3)).copy()
    fixed_of = dict(zip(layout.fixed_columns().tolist(), np.asarray(fixed, dtype=np.float64)))
    col = layout.columns
    grot = np.empty((frames, sk.num_joints, 4))
    for j in range(sk.num_joints):
        start = int(sk.channel_start[j])
        mode = layout.rot_mode[j]
        p = sk.parents[j]
        parent_rot = grot[:, p] if p >= 0 else quat_identity((frames,))
        if mode == RotMode.FIXED:
            cols = [start + k for k, c in enumerate(sk.channels[j]) if c.endswith("rotation")]
            angles = np.array([fixed_of[c] for c in cols])
            lrot[:, j] = euler_to_quat(angles, sk.rotation_order(j))[None, :]
        elif mode == RotMode.LOCAL:
            if fill is not None:
                fill(j, parent_rot, values)
            lrot[:, j] = rotvec_to_quat(values[:, [col[(j, StreamKind.ROTVEC, c)] for c in range(3)]])
        if mode == RotMode.DIRECTION:
            if fill is not None:
                fill(j, parent_rot, values)
            x, y, z = pole_frame_axes(poles[j])
            u = spherical_to_unit(
                values[:, col[(j, StreamKind.THETA, 0)]], values[:, col[(j, StreamKind.PHI, 0)]], x, y, z
            )
            twist = values[:, col[(j, StreamKind.TWIST, 0)]]
            grot[:, j] = direction_rotation(parent_rot, layout.rest_axis[j], u, twist)
            lrot[:, j] = quat_mul(quat_conj(parent_rot), grot[:, j])
        else:
            grot[:, j] = quat_mul(parent_rot, lrot[:, j])
        if layout.trans_mode[j] != TransMode.NONE:
            pos_cols = [start + k for k, c in enumerate(sk.channels[j]) if c.endswith("position")]
            for a, cidx in zip(sk.position_axes(j), pos_cols):
                if layout.trans_mode[j] == TransMode.FIXED:
                    ltrans[:, j, a] = fixed_of[cidx]
                else:
                    ltrans[:, j, a] = values[:, col[(j, StreamKind.TRANS, a)]]
    return lrot, ltrans
