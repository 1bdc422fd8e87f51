"""Previews of decoded clips: a filmstrip (PNG) or a stick-figure animation (GIF).

People browse a motion library by looking. A preview draws every bone (parent joint to child,
End Sites included) of the world positions, projected on the clip's most telling plane: up is
the axis along which the first pose is tallest, across the horizontal axis the root travels
furthest along (so a walk walks across the picture). With ``compare`` (the original clip) each
panel gets a twin drawn from the original, and the decoded one is labelled with the largest
joint distance between the two in that frame, so the error can be seen and read.

Uses matplotlib (the ``bench`` extra) with its Agg backend, and Pillow (a matplotlib dependency)
to write GIFs.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mocap_archive.archive.export import atomic_file
from mocap_archive.errors import SettingsError

if TYPE_CHECKING:
    from mocap_archive.archive.reader import Archive

__all__ = ["KINDS", "view_axes", "render_preview", "preview_clip"]

KINDS = (".png", ".gif")


def view_axes(positions: np.ndarray, roots: Sequence[int]) -> tuple[int, int]:
    """(horizontal, up) axes of world ``positions`` (F, J, 3) for drawing (see the module docstring)."""
    first = positions[0]
    up = int(np.argmax(first.max(axis=0) - first.min(axis=0)))
    others = [a for a in range(3) if a != up]
    travel = positions[:, list(roots)].max(axis=(0, 1)) - positions[:, list(roots)].min(axis=(0, 1))
    across = max(others, key=lambda a: (travel[a], -a))
    return across, up


def _matplotlib():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SettingsError("previews need matplotlib: pip install 'mocap-archive[bench]'") from None
    return plt


def render_preview(
    positions: np.ndarray,
    parents: np.ndarray,
    out: str | Path,
    *,
    compare: np.ndarray | None = None,
    frames: int = 8,
    size: tuple[int, int] | None = None,
    fps: float = 15.0,
    title: str = "",
) -> Path:
    """Draw world ``positions`` (F, J, 3) of a skeleton with ``parents`` to ``out``.

    ``.png``: a filmstrip of ``frames`` evenly spaced frames; ``.gif``: an animation of at most
    ``frames`` frames (evenly spaced) at ``fps``. ``compare`` (F, J, 3): the original, drawn
    in a second row (PNG) or beside (GIF). ``size``: (width, height) in pixels (default: 200
    x 300 a panel for PNG, 360 x 400 a view for GIF). The file appears whole or not at all
    (written under a temporary name, then renamed).
    """
    out = Path(out)
    kind = out.suffix.lower()
    if kind not in KINDS:
        raise SettingsError(f"preview must be a .png or .gif file, got {out.name!r}")
    positions = np.asarray(positions, np.float64)
    if positions.ndim != 3 or positions.shape[0] == 0:
        raise SettingsError("nothing to draw: the clip has no frames")
    if compare is not None and compare.shape != positions.shape:
        raise SettingsError(f"the original has {compare.shape[:2]} frames x joints, the decoded clip {positions.shape[:2]}")
    if frames < 1:
        raise SettingsError(f"frames must be >= 1, got {frames}")
    plt = _matplotlib()
    parents = np.asarray(parents)
    roots = np.flatnonzero(parents < 0)
    views = [positions] if compare is None else [positions, np.asarray(compare, np.float64)]
    h, v = view_axes(positions, roots)
    picks = np.unique(np.linspace(0, len(positions) - 1, min(frames, len(positions))).round().astype(int))
    errors = None if compare is None else np.linalg.norm(positions - views[1], axis=-1).max(axis=1)
    # every panel: the same scale, centred on its own pose (a walk stays in the picture)
    half = 0.5 * max(float((p[f].max(axis=0) - p[f].min(axis=0))[[h, v]].max()) for p in views for f in picks)
    half = 1.08 * max(half, 1e-9)
    bones = [(j, int(p)) for j, p in enumerate(parents) if p >= 0]
    labels = ["decoded", "original"]
    colors = ["tab:blue", "tab:orange"]

    def draw(ax, pts: np.ndarray, color: str) -> None:
        for j, p in bones:
            ax.plot([pts[p, h], pts[j, h]], [pts[p, v], pts[j, v]], color=color, lw=1.5, solid_capstyle="round")
        centre = 0.5 * (pts.max(axis=0) + pts.min(axis=0))
        ax.set_xlim(centre[h] - half, centre[h] + half)
        ax.set_ylim(centre[v] - half, centre[v] + half)
        ax.set_aspect("equal")
        ax.axis("off")

    if kind == ".png":
        w, ht = size or (200 * len(picks), 300 * len(views))
        fig, axes = plt.subplots(len(views), len(picks), figsize=(w / 100, ht / 100), dpi=100, squeeze=False)
        for r, pts in enumerate(views):
            for c, f in enumerate(picks):
                ax = axes[r, c]
                draw(ax, pts[f], colors[r])
                label = f"frame {f}" + (f"\nmax error {errors[f]:.3g}" if errors is not None and r == 0 else "")
                ax.set_title(label if compare is None else f"{labels[r]} {label}", fontsize=7)
        if title:
            fig.suptitle(title, fontsize=9)
        fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.88 if title else 0.93, wspace=0.04, hspace=0.15)
        with atomic_file(out) as tmp:
            fig.savefig(tmp, dpi=100)
        plt.close(fig)
        return out
    from matplotlib.animation import FuncAnimation, PillowWriter

    w, ht = size or (360 * len(views), 400)
    fig, axes = plt.subplots(1, len(views), figsize=(w / 100, ht / 100), dpi=100, squeeze=False)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.86 if title else 0.92, wspace=0.04)

    def frame(i: int):
        f = picks[i]
        for c, pts in enumerate(views):
            ax = axes[0, c]
            ax.clear()
            draw(ax, pts[f], colors[c])
            label = f"frame {f}" + (f", max error {errors[f]:.3g}" if errors is not None and c == 0 else "")
            ax.set_title(label if compare is None else f"{labels[c]} {label}", fontsize=8)
        return []

    if title:
        fig.suptitle(title, fontsize=9)
    anim = FuncAnimation(fig, frame, frames=len(picks), blit=False)
    with atomic_file(out) as tmp:
        anim.save(tmp, writer=PillowWriter(fps=fps), dpi=100)
    plt.close(fig)
    return out


def preview_clip(
    archive: Archive,
    clip_id: str,
    out: str | Path,
    *,
    compare: str | Path | None = None,
    frames: int | None = None,
    size: tuple[int, int] | None = None,
    fps: float | None = None,
) -> Path:
    """Decode ``clip_id`` (batch path, world positions from the kernels) and draw it to ``out``
    (see :func:`render_preview`); ``compare``: the original BVH file. Defaults: 8 frames in a
    filmstrip, 100 in a GIF played at the clip's own speed (2 to 30 frames a second)."""
    from mocap_archive.bvh import read_bvh

    out = Path(out)
    if out.suffix.lower() not in KINDS:
        raise SettingsError(f"preview must be a .png or .gif file, got {out.name!r}")
    decoded = archive.decode_many([clip_id], world=True).clip(0)
    original = None
    if compare is not None:
        clip = read_bvh(compare)
        if clip.skeleton.num_joints != decoded.skeleton.num_joints or clip.num_frames != decoded.num_frames:
            raise SettingsError(
                f"{compare}: {clip.num_frames} frames of {clip.skeleton.num_joints} joints, but {clip_id} has "
                f"{decoded.num_frames} of {decoded.skeleton.num_joints}: not its original"
            )
        original = clip.world_positions()
    gif = out.suffix.lower() == ".gif"
    count = frames or (100 if gif else 8)
    if fps is None:
        shown = min(count, decoded.num_frames)
        seconds = decoded.num_frames * decoded.frame_time
        fps = float(np.clip(shown / seconds, 2.0, 30.0)) if seconds > 0 else 15.0
    return render_preview(decoded.positions, decoded.skeleton.parents, out, compare=original, frames=count,
                          size=size, fps=fps, title=clip_id)
