"""Error and size metrics shared by the codec, the archive and the benchmarks.

- The paper's metric: ``E_i`` = mean over frames of joint i's world-position distance between
  original and decoded motion, and ``E`` = mean of ``E_i`` over joints.
- ACL's shell error: object-space distance of virtual vertices ``shell_distance`` out along
  each joint's local x, y and z axes, so a wrong twist counts.
- ACL's raw size measure: joints (End Sites included) x frames x 40 bytes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocap_archive.rotations import quat_angle, quat_rotate

__all__ = [
    "bounded_error",
    "shell_vertices",
    "PositionErrors",
    "position_errors",
    "rotation_error_deg",
    "acl_raw_bytes",
    "ACL_BYTES_PER_SAMPLE",
]

ACL_BYTES_PER_SAMPLE = 40  # float32 rotation (4), translation (3), scale (3)


def shell_vertices(gpos: np.ndarray, grot: np.ndarray, distance: float) -> np.ndarray:
    """``(F, J, 3, 3)``: for each joint, the points ``distance`` out along its local axes."""
    axes = np.eye(3) * distance
    return gpos[..., None, :] + quat_rotate(grot[..., None, :], axes)


@dataclass(frozen=True)
class PositionErrors:
    per_joint_mean: np.ndarray  # E_i, (J,)
    mean: float  # E
    max: float
    per_joint_max: np.ndarray  # (J,)


def position_errors(original: np.ndarray, decoded: np.ndarray) -> PositionErrors:
    """Errors between point sets ``(F, J, ...3)``; trailing point axes are flattened into J."""
    f = original.shape[0]
    d = np.linalg.norm((decoded - original).reshape(f, -1, 3), axis=-1)
    if d.size == 0:
        return PositionErrors(np.zeros(d.shape[1]), 0.0, 0.0, np.zeros(d.shape[1]))
    per_joint = d.mean(axis=0)
    return PositionErrors(per_joint, float(per_joint.mean()), float(d.max()), d.max(axis=0))


def bounded_error(
    original: tuple[np.ndarray, np.ndarray], decoded: tuple[np.ndarray, np.ndarray], metric: str, shell_distance: float
) -> float:
    """The largest error of the points a codec bound holds on, between two motions given as
    world ``(positions (F, J, 3), rotations (F, J, 4))``: joint positions (``metric="position"``)
    or the shell vertices at ``shell_distance`` (``"shell"``). The one re-measure of a decoded
    clip against its original (benchmarks, ``Archive.check_sources``)."""
    (tp, tr), (gp, gr) = original, decoded
    if metric == "shell":
        tp, gp = shell_vertices(tp, tr, shell_distance), shell_vertices(gp, gr, shell_distance)
    elif metric != "position":
        raise ValueError(f"unknown metric {metric!r}")
    return position_errors(tp, gp).max


def rotation_error_deg(original: np.ndarray, decoded: np.ndarray) -> float:
    """Largest geodesic angle (degrees) between two sets of rotations ``(..., 4)``."""
    if original.size == 0:
        return 0.0
    return float(np.rad2deg(quat_angle(original, decoded).max()))


def acl_raw_bytes(num_joints_with_end_sites: int, frames: int) -> int:
    return num_joints_with_end_sites * frames * ACL_BYTES_PER_SAMPLE
