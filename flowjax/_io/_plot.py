"""Pictures for the command line: trajectories against targets, and animation frames.

Built on the plotting helpers of `flowjax._viz` and plain matplotlib on an off-screen
canvas (no display needed); every file is written atomically. Numbers come in as NumPy
arrays: nothing here computes a flow.
"""

import io
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ._checkpoint import atomic_write_bytes


def _figure(view: str, dpi: int, size=(7.0, 5.5)):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=dpi)
    FigureCanvasAgg(fig)
    if view == "3d":
        ax = fig.add_subplot(projection="3d")
    else:
        ax = fig.add_subplot()
        ax.set_aspect("equal", adjustable="datalim")
    return fig, ax


def _xyz(points: np.ndarray, view: str):
    from .._viz._plot import project

    return project(points, view)


def _label_axes(ax, view: str) -> None:
    from .._viz._plot import label_axes

    label_axes(ax, view, up=2)  # scenes are z-up


def _box_edges(lower: np.ndarray, upper: np.ndarray) -> list[np.ndarray]:
    c = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    corners = lower + c * (upper - lower)
    edges = []
    for a in range(8):
        for b in range(a + 1, 8):
            if np.sum(np.abs(c[a] - c[b])) == 1:
                edges.append(corners[[a, b]])
    return edges


def _sphere_lines(center: np.ndarray, radius: float) -> list[np.ndarray]:
    s = np.linspace(0, 2 * np.pi, 49)
    out = []
    for i, j in ((0, 1), (0, 2), (1, 2)):
        ring = np.tile(center, (s.size, 1))
        ring[:, i] += radius * np.cos(s)
        ring[:, j] += radius * np.sin(s)
        out.append(ring)
    return out


def draw_targets(ax, targets: Sequence[Any], view: str) -> None:
    """Draw target paths (dashed), regions to reach (green) and to avoid (red)."""
    for tgt in targets:
        kind = type(tgt).__name__
        if kind == "PathTarget":
            ax.plot(*_xyz(np.asarray(tgt.path), view), "k--", lw=1.5, label=f"{tgt.name} (path)")
            continue
        region = tgt.region
        color = "tab:green" if kind == "ReachTarget" else "tab:red"
        if type(region).__name__ == "Box":
            lines = _box_edges(np.asarray(region.lower), np.asarray(region.upper))
        else:
            lines = _sphere_lines(np.asarray(region.center), float(region.radius))
        for k, seg in enumerate(lines):
            label = f"{tgt.name} ({'reach' if kind == 'ReachTarget' else 'avoid'})"
            ax.plot(*_xyz(seg, view), color=color, lw=1.0, label=label if k == 0 else None)


def _limits(arrays: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    pts = np.concatenate([np.asarray(a, float).reshape(-1, 3) for a in arrays if np.size(a)])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre, half = (lo + hi) / 2, np.max(hi - lo) / 2 * 1.1 + 1e-3
    return centre - half, centre + half


def _target_points(targets) -> list[np.ndarray]:
    out = []
    for tgt in targets:
        if hasattr(tgt, "path"):
            out.append(np.asarray(tgt.path))
        region = getattr(tgt, "region", None)
        if region is not None and hasattr(region, "lower"):
            out += [np.asarray(region.lower)[None], np.asarray(region.upper)[None]]
        elif region is not None:
            c, r = np.asarray(region.center), float(region.radius)
            out += [(c - r)[None], (c + r)[None]]
    return out


def _set_limits(ax, lo, hi, view):
    if view == "3d":
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect((1, 1, 1))
    else:
        from .._viz._plot import _VIEWS

        i, j = _VIEWS[view]
        ax.set_xlim(lo[i], hi[i])
        ax.set_ylim(lo[j], hi[j])


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def plot_trajectories(
    path: str | Path,
    trajectories: dict[str, np.ndarray],
    targets: Sequence[Any] = (),
    *,
    title: str = "",
    view: str = "3d",
    dpi: int = 100,
) -> Path:
    """Plot particle paths (`name -> array (frames, n, 3)`) against the targets, to a PNG.

    Drawn with [`flowjax.plot_trajectories`][] (paths) plus the target regions, saved
    with [`flowjax.save_figure`][] (atomically).
    """
    from .. import plot_trajectories as viz_trajectories, save_figure

    fig, ax = _figure(view, dpi)
    draw_targets(ax, [t for t in targets if type(t).__name__ != "PathTarget"], view)
    paths = [t for t in targets if type(t).__name__ == "PathTarget"]
    for k, (name, traj) in enumerate(trajectories.items()):
        viz_trajectories(
            np.asarray(traj),
            paths if k == 0 else None,
            view=view,
            ax=ax,
            labels=(name, "target paths"),
            title=title,
        )
    lo, hi = _limits([*trajectories.values(), *_target_points(targets)])
    _set_limits(ax, lo, hi, view)
    _label_axes(ax, view)
    ax.legend(loc="upper left", fontsize=8)
    return save_figure(fig, path)


def render_frames(
    folder: str | Path,
    positions: np.ndarray,
    times: np.ndarray,
    targets: Sequence[Any] = (),
    *,
    alive: np.ndarray | None = None,
    view: str = "3d",
    dpi: int = 100,
    progress: Callable[[int], None] | None = None,
) -> list[Path]:
    """One PNG per frame of `positions` (shape `(frames, n, 3)`), in `folder`.

    Returns the paths, `frame_0000.png`, `frame_0001.png`, ...; `progress(k)` is called
    after each frame.
    """
    folder = Path(folder)
    positions = np.asarray(positions)
    fig, ax = _figure(view, dpi)
    draw_targets(ax, targets, view)
    lo, hi = _limits([positions, *_target_points(targets)])
    _set_limits(ax, lo, hi, view)
    _label_axes(ax, view)
    (dots,) = ax.plot(*_xyz(positions[0], view), "o", ms=2.5, color="tab:blue")
    title = ax.set_title("")
    paths = []
    for k in range(positions.shape[0]):
        pts = positions[k]
        if alive is not None:
            pts = pts[np.asarray(alive[k])]
        coords = _xyz(pts, view)
        dots.set_data(coords[0], coords[1])
        if view == "3d":
            dots.set_3d_properties(coords[2])
        title.set_text(f"t = {float(times[k]):.3f} s  (frame {k})")
        p = folder / f"frame_{k:04d}.png"
        atomic_write_bytes(p, _png(fig))
        paths.append(p)
        if progress is not None:
            progress(k + 1)
    return paths


def write_gif(path: str | Path, frame_files: Sequence[Path], fps: float) -> Path:
    """Assemble PNG frames into an animated GIF with [`flowjax.write_animation`][]."""
    import imageio.v3 as iio

    from .. import write_animation

    return write_animation([iio.imread(p) for p in frame_files], path, fps=fps)
