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
is their own quantization error and does not accumulate; FIXED joints inherit their parent's.
A DIRECTION joint's twist moves its axis link only as far as that link leaves the rest axis (an
axis child with position channels can swing far off it), so that term is weighted by the link's
largest off-axis length rather than by its length.
Each point then gives each group touching it an equal share of eps (optimal for a single
chain); a group takes the smallest share it is offered.

The coefficients are linear in the clips' link lengths, so each layout's structure is derived
once (:func:`bound_terms`, cached with the layout) and a whole batch of clips is then allocated
with a few vectorised numpy passes (:func:`allocate_steps`), with no loop over clips or joints.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mocap_archive.codec.layout import Layout, RotMode, TransMode

__all__ = ["BoundTerms", "bound_terms", "allocate_steps", "NEGLIGIBLE_LEVER"]

#: an off-axis length at most this share of its link is rounding noise, not a lever
NEGLIGIBLE_LEVER = 1e-12

_ROTVEC = np.sqrt(3.0) / 2.0
_DIRECTION = np.sqrt(2.0) / 2.0
_TWIST = 0.5


@dataclass(frozen=True, eq=False)
class BoundTerms:
    """The bound of one layout as sparse terms: the coefficient of (point, group) pair ``i`` is
    ``sum of weight[t] * length[joint[t]]`` over the terms ``t`` with ``pair[t] == i``, where
    ``length`` is the clip's link lengths with a 1 appended (``joint == -1``: a constant term,
    or shell_distance for the shell terms). Terms are in path order, root first, so the sums
    add in the order of the tree walk.

    Attributes:
        pair_point, pair_group: int64 ``(N,)``: the point (joint) and group of every pair,
            sorted by group.
        pair, joint: int64 ``(T,)``; weight, shell: float64 ``(T,)`` (shell terms carry their
            weight in ``shell`` and 0 in ``weight``).
        axis_edge: int64 ``(T,)``: 1 for the twist term of a DIRECTION joint's axis link (it
            scales with the link's length off the rest axis, not its length), else 0.
        num_groups: the layout's step groups.
    """

    pair_point: np.ndarray
    pair_group: np.ndarray
    pair: np.ndarray
    joint: np.ndarray
    weight: np.ndarray
    shell: np.ndarray
    axis_edge: np.ndarray
    num_groups: int


def bound_terms(layout: Layout) -> BoundTerms:
    """The :class:`BoundTerms` of ``layout`` (a walk over its joints; cache it with the layout)."""
    sk = layout.skeleton
    group_of = {g: i for i, g in enumerate(layout.groups)}
    world: list[dict[int, float]] = []  # world rotation error of each joint, all its links
    world_axis: list[dict[int, float]] = []  # ... of its axis link only
    path: list[list[tuple[int, int, float, int]]] = []  # (group, link joint or -1, weight, axis edge), root first
    for j in range(sk.num_joints):
        p = int(sk.parents[j])
        mode = layout.rot_mode[j]
        if mode == RotMode.DIRECTION:
            world_axis.append({group_of[(j, "dir")]: _DIRECTION})
            world.append({group_of[(j, "dir")]: _DIRECTION, group_of[(j, "twist")]: _TWIST})
        elif mode == RotMode.LOCAL:  # coded against the decoded parent: no accumulation
            world.append({group_of[(j, "rot")]: _ROTVEC})
            world_axis.append(world[j])
        else:  # FIXED / NONE: exact local rotation, the parent's world error carries over
            world.append(world[p] if p >= 0 else {})
            world_axis.append(world[j])
        terms = list(path[p]) if p >= 0 else []
        if p >= 0:
            # a DIRECTION joint's twist does not move its axis link while the link lies on the
            # rest axis; position channels can move it off, and then the twist counts too
            axis = layout.axis_child[p] == j
            terms += [(g, j, w, int(axis and g not in world_axis[p])) for g, w in world[p].items()]
        if layout.trans_mode[j] == TransMode.CODED:
            terms.append((group_of[(j, "trans")], -1, np.sqrt(len(sk.position_axes(j))) / 2.0, 0))
        path.append(terms)
    pairs: dict[tuple[int, int], int] = {}
    rows: list[tuple[int, int, float, float, int]] = []  # (pair, joint, weight, shell weight, axis edge)
    for point, terms in enumerate(path):
        for g, k, w, edge in terms:
            rows.append((pairs.setdefault((g, point), len(pairs)), k, w, 0.0, edge))
        for g, w in world[point].items():  # shell vertices sit on the joint's axes
            rows.append((pairs.setdefault((g, point), len(pairs)), -1, 0.0, w, 0))
    keys = sorted(pairs, key=lambda gp: (gp[0], gp[1]))
    renumber = np.empty(len(keys), np.int64)
    renumber[[pairs[k] for k in keys]] = np.arange(len(keys))
    cols = list(zip(*rows)) if rows else [(), (), (), (), ()]
    return BoundTerms(
        pair_point=np.array([p for _, p in keys], np.int64),
        pair_group=np.array([g for g, _ in keys], np.int64),
        pair=renumber[np.array(cols[0], np.int64)] if rows else np.zeros(0, np.int64),
        joint=np.array(cols[1], np.int64),
        weight=np.array(cols[2], np.float64),
        shell=np.array(cols[3], np.float64),
        axis_edge=np.array(cols[4], np.int64),
        num_groups=len(layout.groups),
    )


def allocate_steps(
    terms: Sequence[BoundTerms], link_length: Sequence[np.ndarray], eps: float, shell_distance: float | None,
    off_axis_length: Sequence[np.ndarray] | None = None,
) -> np.ndarray:
    """Steps of every group of a batch of clips (clip after clip), such that each point's
    bound ``sum_g c[p, g] s_g <= eps`` holds with equal shares.

    Args:
        terms: each clip's :class:`BoundTerms`.
        link_length: each clip's largest link length per joint ``(J_c,)`` (translation
            channels included).
        shell_distance: None bounds joint positions; otherwise the shell vertices at that distance.
        off_axis_length: each clip's largest translation length off each joint's OFFSET
            direction ``(J_c,)``, for the :attr:`BoundTerms.axis_edge` terms; None: the whole
            link length (a bound for any translation).
    """
    n_pairs = np.array([len(t.pair_point) for t in terms], np.int64)
    pair_base = np.concatenate([[0], np.cumsum(n_pairs)])[:-1]
    joints = np.array([len(x) for x in link_length], np.int64)
    groups = np.array([t.num_groups for t in terms], np.int64)
    length = np.concatenate([np.append(np.asarray(x, np.float64), 1.0) for x in link_length] or [np.zeros(0)])
    length_base = np.concatenate([[0], np.cumsum(joints + 1)])[:-1]
    point_base = np.concatenate([[0], np.cumsum(joints)])[:-1]
    group_base = np.concatenate([[0], np.cumsum(groups)])[:-1]
    steps = np.full(int(groups.sum()), float(eps))
    if not n_pairs.sum():
        return steps  # a group that touches no point (zero-length links only) still needs a step
    n_terms = np.array([len(t.pair) for t in terms], np.int64)
    pair = np.concatenate([t.pair for t in terms]) + np.repeat(pair_base, n_terms)
    link = np.concatenate([np.where(t.joint >= 0, t.joint, j) for t, j in zip(terms, joints)]) + np.repeat(length_base, n_terms)
    weight = np.concatenate([t.weight for t in terms])
    if shell_distance is not None:
        weight = weight + float(shell_distance) * np.concatenate([t.shell for t in terms])
    lever = length[link]
    if off_axis_length is not None:
        edge = np.concatenate([t.axis_edge for t in terms]).astype(bool)
        off = np.concatenate([np.append(np.asarray(x, np.float64), 1.0) for x in off_axis_length])
        # a translation along the OFFSET leaves only rounding noise off the axis (1e-15 of the
        # link, another on each device): it is no lever, so the group's step does not hang on noise
        off_lever = np.where(off[link] > NEGLIGIBLE_LEVER * lever, off[link], 0.0)
        lever = np.where(edge, off_lever, lever)
    coeff = np.bincount(pair, weights=weight * lever, minlength=int(n_pairs.sum()))
    point = np.concatenate([t.pair_point for t in terms]) + np.repeat(point_base, n_pairs)
    group = np.concatenate([t.pair_group for t in terms]) + np.repeat(group_base, n_pairs)
    touching = coeff > 0
    shares = np.bincount(point[touching], minlength=int(joints.sum()))
    offered = eps / (shares[point[touching]] * coeff[touching])
    g = group[touching]  # sorted: groups are sorted within each clip and clips follow each other
    first = np.flatnonzero(np.concatenate([[True], g[1:] != g[:-1]]))
    steps[g[first]] = np.minimum.reduceat(offered, first)
    return steps
