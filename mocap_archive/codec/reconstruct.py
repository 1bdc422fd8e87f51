"""Decoded stream values to local rotations and translations: the numpy reference of the
decoder's geometry (``kernels.reconstruct`` is its Warp twin, and ``kernels.quantize`` runs the
same walk inside the encoder's verification).

The walk goes level by level (all joints of one depth at once, their parents being done), so
its numpy cost grows with the skeleton's depth, not its joint count.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mocap_archive.codec.layout import Layout, RotMode, StreamKind
from mocap_archive.kernels.geometry import direction_rotation_numpy, pole_frame_axes, spherical_to_unit_numpy
from mocap_archive.kernels.quantize import JointTables
from mocap_archive.rotations import euler_to_quat, quat_conj, quat_identity, quat_mul, rotvec_to_quat

__all__ = ["reconstruct", "joint_tables", "batch_joint_tables"]


def reconstruct(
    layout: Layout,
    values: np.ndarray,
    fixed: np.ndarray,
    poles: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations ``(F, J, 4)`` and translations ``(F, J, 3)`` from decoded values.

    Args:
        layout: the clip's modes and streams.
        values: float64 ``(F, S)``, stream values on their grids (integers times steps).
        fixed: exact channel values of FIXED joints, in ``layout.fixed_columns()`` order.
        poles: float64 ``(J, 3)`` unit pole vectors of DIRECTION joints (other rows unused).
    """
    sk = layout.skeleton
    frames = values.shape[0]
    lrot = quat_identity((frames, sk.num_joints))
    fixed = np.asarray(fixed, dtype=np.float64)
    col = layout.columns
    mode = layout.rot_mode
    lrot[:] = _fixed_rotations(layout, fixed)[None, :]  # identity except FIXED joints
    if not np.any(mode == RotMode.DIRECTION):  # the decoder's common case: every rotation is local already
        local = np.flatnonzero(mode == RotMode.LOCAL)
        lrot[:, local] = rotvec_to_quat(values[:, _rotvec_columns(layout, local)])
        return lrot, _translations(layout, values, fixed)
    # world rotations, one extra slot holding the identity for roots' parents
    grot = quat_identity((frames, sk.num_joints + 1))
    parents = np.where(sk.parents < 0, sk.num_joints, sk.parents)
    for level in range(int(sk.depth.max()) + 1):
        at = sk.depth == level
        local = np.flatnonzero(at & (mode == RotMode.LOCAL))
        if len(local):
            lrot[:, local] = rotvec_to_quat(values[:, _rotvec_columns(layout, local)])
        direction = np.flatnonzero(at & (mode == RotMode.DIRECTION))
        if len(direction):
            parent_rot = grot[:, parents[direction]]
            x, y, z = pole_frame_axes(poles[direction])
            theta = values[:, [col[(j, StreamKind.THETA, 0)] for j in direction]]
            phi = values[:, [col[(j, StreamKind.PHI, 0)] for j in direction]]
            twist = values[:, [col[(j, StreamKind.TWIST, 0)] for j in direction]]
            u = spherical_to_unit_numpy(theta, phi, x, y, z)
            world = direction_rotation_numpy(parent_rot, layout.rest_axis[direction], u, twist)
            lrot[:, direction] = quat_mul(quat_conj(parent_rot), world)
        joints = np.flatnonzero(at)
        grot[:, joints] = quat_mul(grot[:, parents[joints]], lrot[:, joints])
    return lrot, _translations(layout, values, fixed)


def _fixed_rotations(layout: Layout, fixed: np.ndarray) -> np.ndarray:
    """(J, 4) local rotations of FIXED joints from their exact channel values (identity for
    the others)."""
    return batch_joint_tables([layout], [fixed], None).fixed_rot


def _rotvec_columns(layout: Layout, joints: np.ndarray) -> np.ndarray:
    """(K, 3) stream columns of the rotation vectors of LOCAL ``joints`` (x, y, z in a row)."""
    return layout.rot_columns[joints].astype(np.int64)[:, None] + np.arange(3)


def _base_translations(layout: Layout, fixed: np.ndarray) -> np.ndarray:
    """(J, 3) offsets with the FIXED position channels in place."""
    return batch_joint_tables([layout], [fixed], None).base_trans


def _translations(layout: Layout, values: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """Offsets, with FIXED and CODED position channels in place."""
    ltrans = np.broadcast_to(_base_translations(layout, fixed), (values.shape[0], layout.skeleton.num_joints, 3)).copy()
    joints, axes = np.nonzero(layout.trans_columns >= 0)
    ltrans[:, joints, axes] = values[:, layout.trans_columns[joints, axes]]
    return ltrans


def joint_tables(layout: Layout, fixed: np.ndarray, poles: np.ndarray) -> JointTables:
    """The per-joint tables the Warp kernels walk (``kernels.reconstruct``, ``kernels.quantize``)."""
    return batch_joint_tables([layout], [fixed], [poles])


def batch_joint_tables(
    layouts: Sequence[Layout], fixed: Sequence[np.ndarray], poles: Sequence[np.ndarray] | None
) -> JointTables:
    """:func:`joint_tables` of many clips, concatenated clip after clip: one Euler conversion
    per rotation order and one pole-frame computation for the whole batch (none with
    ``poles=None``: identity frames, for callers that need only the FIXED rotations)."""
    counts = np.array([lay.skeleton.num_joints for lay in layouts], np.int64)
    joint_base = np.concatenate([[0], np.cumsum(counts)])[:-1]
    fixed_base = np.concatenate([[0], np.cumsum([len(f) for f in fixed])])[:-1]
    all_fixed = np.concatenate([np.asarray(f, np.float64) for f in fixed] or [np.zeros(0)])
    total = int(counts.sum())
    rot_mode = np.concatenate([lay.rot_mode for lay in layouts] or [np.zeros(0, np.uint8)]).astype(np.int32)
    direction = np.flatnonzero(rot_mode == RotMode.DIRECTION)
    pole_frame = np.broadcast_to(np.eye(3), (total, 3, 3)).copy()
    if len(direction) and poles is not None:
        all_poles = np.concatenate([np.asarray(p, np.float64) for p in poles])
        pole_frame[direction] = np.stack(pole_frame_axes(all_poles[direction]), axis=1)
    fixed_rot = quat_identity((total,))
    by_order: dict[str, tuple[list[np.ndarray], list[np.ndarray]]] = {}
    for lay, jb, fb in zip(layouts, joint_base, fixed_base):
        for order, joints, positions in lay.fixed_rotation_slots:
            rows, cols = by_order.setdefault(order, ([], []))
            rows.append(joints + jb)
            cols.append(positions + fb)
    for order, (rows, cols) in by_order.items():
        fixed_rot[np.concatenate(rows)] = euler_to_quat(all_fixed[np.concatenate(cols)], order)
    base_trans = np.concatenate([lay.skeleton.offsets for lay in layouts] or [np.zeros((0, 3))]).astype(np.float64)
    slots = [lay.fixed_translation_slots for lay in layouts]
    joints = np.concatenate([j + jb for (j, _, _), jb in zip(slots, joint_base)] or [np.zeros(0, np.int64)])
    axes = np.concatenate([a for _, a, _ in slots] or [np.zeros(0, np.int64)])
    positions = np.concatenate([p + fb for (_, _, p), fb in zip(slots, fixed_base)] or [np.zeros(0, np.int64)])
    base_trans[joints, axes] = all_fixed[positions]

    def cat(name: str, dtype, tail=()) -> np.ndarray:
        parts = [np.asarray(getattr(lay, name) if name != "parents" else lay.skeleton.parents) for lay in layouts]
        return np.concatenate(parts or [np.zeros((0,) + tail)]).astype(dtype)

    return JointTables(
        parents=cat("parents", np.int32),
        rot_mode=rot_mode,
        rot_col=cat("rot_columns", np.int32),
        trans_col=cat("trans_columns", np.int32, (3,)),
        fixed_rot=fixed_rot,
        base_trans=base_trans,
        pole_frame=pole_frame,
        rest_axis=cat("rest_axis", np.float64, (3,)),
    )
