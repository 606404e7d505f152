"""Pictures for the command line: trajectories against targets, the design problem (before
and after the fit, with the loss), and animation frames.

Built on the plotting helpers of `flowjax._viz` and plain matplotlib on an off-screen
canvas (no display needed); every file is written atomically. Numbers come in as NumPy
arrays: nothing here computes a flow.
"""

import io
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._files._atomic import atomic_write_bytes
from .._misc import check_start_frame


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

    Drawn with [`flowjax.viz.plot_trajectories`][] (paths) plus the target regions, saved
    with [`flowjax.viz.write_figure`][] (atomically).
    """
    from .._viz import write_figure

    fig, ax = _figure(view, dpi)
    _draw_paths(ax, trajectories, targets, view, title)
    lo, hi = _limits([*trajectories.values(), *_target_points(targets)])
    _set_limits(ax, lo, hi, view)
    _label_axes(ax, view)
    ax.legend(loc="upper left", fontsize=8)
    return write_figure(fig, path)


def _draw_paths(ax, trajectories: dict[str, np.ndarray], targets, view: str, title: str) -> None:
    """The targets' regions, then each set of paths with [`flowjax.viz.plot_trajectories`][]
    (the target paths, dashed, with the first)."""
    from .._viz import plot_trajectories as viz_trajectories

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


def _stream_points(stream, frames: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The live particles of an emitter run's last `frames` frames (a few apart), and
    their ages: `(points (m, 3), ages (m,))`."""
    positions, alive, ages = (np.asarray(a) for a in stream)
    n = positions.shape[0]
    stride = max(1, n // 30)
    picked = [k for k in range(n - 1, -1, -stride)][:frames]
    pts = np.concatenate([positions[k][alive[k]] for k in picked]).reshape(-1, 3)
    age = np.concatenate([ages[k][alive[k]] for k in picked]).reshape(-1)
    ok = np.all(np.isfinite(pts), axis=1)
    return pts[ok], age[ok]


def _draw_stream(ax, pts: np.ndarray, age: np.ndarray, view: str) -> None:
    """A scatter of an emitter's particles, darkest at release and lighter with age."""
    if not pts.shape[0]:
        return
    from matplotlib import colormaps

    shade = age / max(float(np.max(age)), 1e-12)
    colors = colormaps["Blues"](0.95 - 0.6 * shade)
    kw = {"depthshade": False} if view == "3d" else {}
    ax.scatter(
        *_xyz(pts, view),
        s=6,
        c=colors,
        alpha=0.6,
        linewidths=0,
        zorder=2.5,
        **kw,
    )
    # The legend's marker in a mid tone (a scatter's would be its first point's colour).
    ax.plot(
        [], [], "o", ms=3, color=colormaps["Blues"](0.65), label="emitter stream (lighter: older)"
    )


def _draw_nozzle(ax, nozzle: np.ndarray, direction, length: float, view: str) -> None:
    """A star at the nozzle with its label, and an arrow of `length` along `direction`."""
    ax.plot(
        *_xyz(nozzle[None], view),
        marker="*",
        ms=13,
        color="black",
        mec="white",
        mew=0.8,
        ls="none",
        label="nozzle (seeds' centre)",
        zorder=5,
    )
    d = None if direction is None else np.asarray(direction, float)
    if d is not None and np.all(np.isfinite(d)) and np.linalg.norm(d) > 0:
        d = d / np.linalg.norm(d)
        tip = nozzle + length * d
        if view == "3d":
            ax.quiver(
                *nozzle,
                *(tip - nozzle),
                color="darkorange",
                lw=2.5,
                arrow_length_ratio=0.3,
                label="flow direction at the nozzle",
                zorder=6,
            )
        else:
            (a0, a1), (b0, b1) = _xyz(nozzle, view), _xyz(tip, view)
            if np.hypot(b0 - a0, b1 - a1) > 1e-3 * length:  # not along the line of sight
                ax.annotate(
                    "",
                    xy=(b0, b1),
                    xytext=(a0, a1),
                    arrowprops={"arrowstyle": "-|>", "color": "darkorange", "lw": 2.5},
                    zorder=6,
                )
                # a legend entry for the arrow
                ax.plot([], [], color="darkorange", lw=2.5, label="flow direction at the nozzle")
    if view == "3d":
        at = nozzle - 0.08 * length * (d if d is not None else 0)
        ax.text(*at, "nozzle  ", ha="right", va="top", fontsize=9, fontweight="bold")
    else:
        ax.annotate(
            "nozzle",
            _xyz(nozzle, view),
            xytext=(0, -9),
            textcoords="offset points",
            ha="center",
            va="top",
            fontsize=9,
            fontweight="bold",
        )


def _tolerance_loss(targets, tolerance: float) -> float:
    """The loss with every target's rms error exactly at `tolerance` times its size:
    `sum_targets weight * (tolerance * size)^2` (the fit's loss, regularizers aside)."""
    total = 0.0
    for t in targets:
        size = float(t.size) if float(t.size) > 0 else 1.0  # as `flowjax.fit` does
        total += float(t.weight) * (tolerance * size) ** 2
    return total


def plot_design(
    path: str | Path,
    before: np.ndarray,
    after: np.ndarray,
    targets: Sequence[Any],
    loss_history: Sequence[float],
    *,
    title: str = "",
    titles: tuple[str, str] = ("before the fit", "after the fit"),
    tolerance: float | None = None,
    view: str = "3d",
    dpi: int = 100,
    nozzle: np.ndarray | None = None,
    direction: np.ndarray | None = None,
    stream_before: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    stream_after: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> Path:
    """The design problem in one PNG: before the fit | after the fit | loss against step.

    **Arguments:**

    - `before`, `after`: the seeds' paths, shape `(frames, n, 3)`, in the starting and
      the fitted field; drawn against the `targets` on the same axes limits.
    - `loss_history`: the loss after each accepted step (the first is the start), drawn
      on a log scale; with `tolerance` (a relative rms error), a line at the loss that
      every target exactly at the tolerance gives (`sum weight * (tolerance * size)^2`,
      regularizers aside): below it is needed for success, not enough (each target must
      be within its own tolerance).
    - `title`: the figure's title; `titles`: the two path panels'.
    - `view`: `"xy"`, `"xz"`, `"yz"` or `"3d"`; `dpi`: resolution.
    - `nozzle`: where the particles start (a star); default the seeds' centre.
    - `direction`: the flow direction drawn there (an arrow); default, in each panel,
      the seeds' mean first step in its field.
    - `stream_before`, `stream_after`: an emitter run in each field, `(positions
      (frames, n, 3), alive (frames, n), ages (frames, n))` (the fields of a
      [`flowjax.ParticleBuffer`][]): its live particles over the last few frames are
      drawn as a stream, lighter with age.

    Written atomically with [`flowjax.viz.write_figure`][]; returns `path`.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    from .._viz import write_figure

    before, after = np.asarray(before, float), np.asarray(after, float)
    fig = Figure(figsize=(15.0, 5.6), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(1, 3, width_ratios=(1.0, 1.0, 0.8))
    proj = "3d" if view == "3d" else None
    panels = [fig.add_subplot(grid[0, k], projection=proj) for k in range(2)]
    if view == "3d":
        for ax in panels:
            ax.computed_zorder = False  # drawn in zorder: paths, stream, targets, nozzle
    loss_ax = fig.add_subplot(grid[0, 2])

    streams = [None if s is None else _stream_points(s) for s in (stream_before, stream_after)]
    lo, hi = _limits(
        [before, after, *(s[0] for s in streams if s is not None), *_target_points(targets)]
    )
    length = 0.18 * float(np.max(hi - lo))
    if nozzle is None and before.shape[1]:
        start = before[0][np.all(np.isfinite(before[0]), axis=1)]
        nozzle = start.mean(axis=0) if start.shape[0] else None
    for ax, traj, stream, name in zip(panels, (before, after), streams, titles):
        _draw_paths(ax, {"seeds' paths": traj}, targets, view, name)
        if stream is not None:
            _draw_stream(ax, *stream, view)
        for line in ax.get_lines():  # the target paths above the stream
            if line.get_linestyle() == "--":
                line.set_zorder(3)
        if nozzle is not None:
            d = direction
            if d is None and traj.shape[0] > 1:
                first = traj[1] - traj[0]
                first = first[np.all(np.isfinite(first), axis=1)]
                d = first.mean(axis=0) if first.shape[0] else None
            _draw_nozzle(ax, np.asarray(nozzle, float), d, length, view)
        _set_limits(ax, lo, hi, view)
        if view != "3d":
            ax.set_aspect("equal", adjustable="box")  # the same limits in both panels
        _label_axes(ax, view)
        if ax.get_legend() is not None:
            ax.get_legend().remove()
        ax.title.set_fontsize(11)
    handles, labels = panels[0].get_legend_handles_labels()
    panels[0].legend(handles, labels, loc="upper left", fontsize=8, framealpha=0.85)

    h = np.asarray(loss_history, float)
    steps = np.arange(h.size)
    ok = np.isfinite(h) & (h > 0)
    loss_ax.plot(steps[ok], h[ok], "o-", color="tab:blue", ms=3.5, lw=1.5, label="loss")
    loss_ax.set_yscale("log")
    if tolerance is not None and targets:
        level = _tolerance_loss(targets, tolerance)
        if level > 0:
            loss_ax.axhline(
                level,
                color="tab:green",
                ls="--",
                lw=1.2,
                label=f"loss with every target exactly at the tolerance ({100 * tolerance:g}%)",
            )
    loss_ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    loss_ax.set_xlabel("solver step")
    loss_ax.set_ylabel("loss (log scale)")
    loss_ax.set_title("loss against step", fontsize=11)
    loss_ax.grid(True, which="both", alpha=0.3)
    loss_ax.legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=13)
    return write_figure(fig, path)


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
    start_frame: int = 1,
    frame_range: tuple[int, int] | None = None,
) -> list[Path]:
    """One PNG per frame of `positions` (shape `(frames, n, 3)`), in `folder`.

    Returns the paths, `frame_0001.png`, `frame_0002.png`, ... (numbered from
    `start_frame`); `progress(k)` is called after each frame. With `frame_range = (a, b)`
    only frames `a <= k < b` are drawn, each as the whole sequence draws it (the axes
    span every frame).
    """
    start_frame = check_start_frame("render_frames", start_frame)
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
    a, b = (0, positions.shape[0]) if frame_range is None else frame_range
    for k in range(a, b):
        pts = positions[k]
        if alive is not None:
            pts = pts[np.asarray(alive[k])]
        coords = _xyz(pts, view)
        dots.set_data(coords[0], coords[1])
        if view == "3d":
            dots.set_3d_properties(coords[2])
        title.set_text(f"t = {float(times[k]):.3f} s  (frame {start_frame + k})")
        p = folder / f"frame_{start_frame + k:04d}.png"
        atomic_write_bytes(p, _png(fig))
        paths.append(p)
        if progress is not None:
            progress(k + 1 - a)
    return paths


def write_gif(path: str | Path, frame_files: Sequence[Path], fps: float) -> Path:
    """Assemble PNG frames into an animated GIF with [`flowjax.viz.write_animation`][]."""
    import imageio.v3 as iio

    from .._viz import write_animation

    return write_animation([iio.imread(p) for p in frame_files], path, fps=fps)
