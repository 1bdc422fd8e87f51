"""Hierarchical step sizes from one error bound, so that the bound holds by construction.

Every decoded point (a joint, an End Site, or a shell vertex) is the root position plus a sum of
links ``R_m t_c`` down its path. A world rotation error of alpha moves a link by at most
``alpha |t_c|``; so each point's error is at most a linear combination ``sum_g c[p, g] s_g``
of the step sizes ``s_g``. Quantizing to a grid of step ``s`` errs by at most ``s / 2`` per
component, which gives the per-group factors:

- rotation vector (3 components): ``sqrt(3) / 2 * s`` of rotation (exp is 1-Lipschitz);
- two-angle direction: ``sqrt(2) / 2 * s`` of direction; twist: ``s / 2``;
- translation with k coded components: ``sqrt(k) / 2 * s``.

LOCAL and DIRECTION joints are coded against the decoded parent, so their world rotation error
is their own quantization error and does not accumulate; FIXED joints inherit their parent's. Each point then gives
each group touching it an equal share of eps (optimal for a single chain); a group takes the
smallest share it is offered.
"""

from __future__ import annotations

import numpy as np

from mocap_archive.codec.layout import Layout, RotMode, TransMode

__all__ = ["bound_coefficients", "allocate_steps"]

_ROTVEC = np.sqrt(3.0) / 2.0
_DIRECTION = np.sqrt(2.0) / 2.0
_TWIST = 0.5


def bound_coefficients(
    layout: Layout, link_length: np.ndarray, shell_distance: float | None
) -> np.ndarray:
    """(P, G) matrix: point p's error is at most ``coeffs[p] @ steps``.

    Args:
        link_length: float64 (J,), the largest length of each joint's link to its parent over
            the clip (translation channels included).
        shell_distance: None for joint positions (P = J); otherwise the points are the shell
            vertices, one per joint standing for its three (P = J).
    """
    sk = layout.skeleton
    num_groups = len(layout.groups)
    group_of = {g: i for i, g in enumerate(layout.groups)}
    world = np.zeros((sk.num_joints, num_groups))  # world rotation error, all links
    world_axis = np.zeros((sk.num_joints, num_groups))  # ... for the axis link only
    pos = np.zeros((sk.num_joints, num_groups))
    for j in range(sk.num_joints):
        p = sk.parents[j]
        mode = layout.rot_mode[j]
        base = world[p] if p >= 0 else np.zeros(num_groups)
        if mode == RotMode.DIRECTION:
            world_axis[j, group_of[(j, "dir")]] = _DIRECTION
            world[j] = world_axis[j]
            world[j, group_of[(j, "twist")]] = _TWIST
        elif mode == RotMode.LOCAL:  # coded against the decoded parent: no accumulation
            world[j, group_of[(j, "rot")]] = _ROTVEC
            world_axis[j] = world[j]
        else:  # FIXED / NONE: exact local rotation, the parent's world error carries over
            world[j] = base
            world_axis[j] = world[j]
        if p >= 0:
            lever = world_axis[p] if layout.axis_child[p] == j else world[p]
            pos[j] = pos[p] + link_length[j] * lever
        if layout.trans_mode[j] == TransMode.CODED:
            pos[j, group_of[(j, "trans")]] += np.sqrt(len(sk.position_axes(j))) / 2.0
    if shell_distance is None:
        return pos
    return pos + shell_distance * world


def allocate_steps(coeffs: np.ndarray, eps: float) -> np.ndarray:
    """Step per group such that ``coeffs @ steps <= eps`` for every point (equal shares)."""
    touching = coeffs > 0
    shares = touching.sum(axis=1, keepdims=True)
    with np.errstate(divide="ignore"):
        offered = np.where(touching, eps / (np.maximum(shares, 1) * coeffs), np.inf)
    steps = offered.min(axis=0)
    # a group that touches no point (zero-length links only) still needs a finite step
    return np.where(np.isfinite(steps), steps, eps)
