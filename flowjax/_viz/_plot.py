"""Plotting helpers (Gates 1994, section 5.1.2): vector arrows, colour slices, 2D streamlines
and particle trajectories, drawn with matplotlib.

Pure drawing: the field is only sampled, through the functions of `_sampling.py`.
matplotlib is imported when a function is called, and figures are made on an off-screen
Agg canvas (`matplotlib.figure.Figure`, not `pyplot`), so nothing needs a display and no
global backend is changed. Every function returns the `Figure`; pass `ax=` to draw into
existing axes instead (to overlay a slice, arrows and streamlines, say).
"""

from collections.abc import Sequence
from typing import Any

import numpy as np

from .._custom_types import TimeLike
from .._field._base import AbstractField
from ._sampling import Plane, Quantity, plane_quantity, sample_plane

_VIEWS = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}
_TITLES = {
    "speed": "speed |v|",
    "divergence": "divergence div v",
    "vorticity": "vorticity (normal component)",
    "normal": "velocity through the plane",
}


def _axes(ax, *, projection: str | None = None, figsize=(6.0, 5.0), dpi: int = 100):
    if ax is not None:
        return ax.figure, ax
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot(projection=projection)


def _plane_axes(ax, plane: Plane, title: str | None) -> None:
    ax.set_xlim(plane.extent[0], plane.extent[1])
    ax.set_ylim(plane.extent[2], plane.extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel(plane.labels[0])
    ax.set_ylabel(plane.labels[1])
    if title is not None:
        ax.set_title(title)


def _check(field: Any, plane: Any, owner: str) -> Plane:
    if not isinstance(field, AbstractField):
        raise ValueError(f"{owner}: `field` must be a flowjax field, got {type(field).__name__}.")
    if plane is None:
        return Plane()
    if not isinstance(plane, Plane):
        raise ValueError(
            f"{owner}: `plane` must be a flowjax.viz.Plane, got {type(plane).__name__}."
        )
    return plane


def _in_plane(field, plane, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v = sample_plane(field, plane, t)
    comps = np.asarray(plane.project(v))
    return comps[..., 0], comps[..., 1], np.linalg.norm(np.asarray(v), axis=-1)


def plot_arrows(
    field: AbstractField,
    plane: Plane | None = None,
    t: TimeLike = 0.0,
    *,
    ax=None,
    normalize: bool = False,
    color: str | None = None,
    cmap: str = "viridis",
    scale: float | None = None,
    title: str | None = None,
):
    """Vector arrows on a grid: Gates (1994), section 5.1.2.

    One arrow per grid point of `plane`, showing the in-plane part of the velocity
    (its direction, and its magnitude unless `normalize`).

    **Arguments:**

    - `field`: any [`flowjax.AbstractField`][].
    - `plane`: a [`flowjax.viz.Plane`][] (default: the `xy` plane, `[-1, 1]^2`, 32 x 32).
    - `t`: the time.
    - `ax`: matplotlib axes to draw into; default a new figure.
    - `normalize`: draw every arrow the same length (direction only), coloured by
      speed. Useful for singular primitives, whose speed spans decades.
    - `color`: one colour for every arrow; default: coloured by speed `|v|` with `cmap`.
    - `scale`: speed per unit of plot length (matplotlib's `quiver` scale, in `"xy"`
      units); default: the longest arrow spans 90% of the grid spacing.
    - `title`: the axes title.

    **Returns:** the matplotlib `Figure`.
    """
    plane = _check(field, plane, "plot_arrows")
    fig, ax = _axes(ax)
    u, v, speed = _in_plane(field, plane, t)
    mag = np.hypot(u, v)
    if normalize:
        safe = np.where(mag > 0, mag, 1.0)
        u, v = np.where(mag > 0, u / safe, 0.0), np.where(mag > 0, v / safe, 0.0)
        mag = np.where(mag > 0, 1.0, 0.0)
    if scale is None:
        # The longest arrow spans 90% of the grid spacing, so arrows never overlap.
        spacing = min(
            (plane.extent[1] - plane.extent[0]) / (plane.resolution[0] - 1),
            (plane.extent[3] - plane.extent[2]) / (plane.resolution[1] - 1),
        )
        scale = max(float(mag.max()), 1e-30) / (0.9 * spacing)
    # Arrows too short to see would be drawn as dots: leave them out.
    hidden = mag < 0.02 * max(float(mag.max()), 1e-30)
    u, v = np.ma.masked_where(hidden, u), np.ma.masked_where(hidden, v)
    s, r = plane.coordinates()
    ss, rr = np.meshgrid(s, r)
    kwargs = dict(angles="xy", scale_units="xy", scale=scale, pivot="middle")
    if color is None:
        ax.quiver(ss, rr, u, v, speed, cmap=cmap, **kwargs)
    else:
        ax.quiver(ss, rr, u, v, color=color, **kwargs)
    _plane_axes(ax, plane, title)
    return fig


def plot_slice(
    field: AbstractField,
    plane: Plane | None = None,
    quantity: Quantity = "speed",
    t: TimeLike = 0.0,
    *,
    ax=None,
    cmap: str | None = None,
    log: bool = False,
    vmin: float | None = None,
    vmax: float | None = None,
    colorbar: bool = True,
    title: str | None = None,
):
    """A colour slice of a scalar of the flow on a plane.

    **Arguments:**

    - `field`: any [`flowjax.AbstractField`][].
    - `plane`: a [`flowjax.viz.Plane`][].
    - `quantity`: `"speed"` (`|v|`), `"divergence"` (`div v`, which shows where a
      field is not incompressible: zero to round-off everywhere for flowjax's
      primitives), `"vorticity"` (the component of `curl v` along the plane's normal,
      positive counter-clockwise), or `"normal"` (the velocity through the plane).
    - `t`: the time.
    - `ax`: matplotlib axes to draw into; default a new figure.
    - `cmap`: colour map; default `"magma"` for speed, a diverging map centred on zero
      for the signed quantities.
    - `log`: logarithmic colours (speed only), for singular primitives.
    - `vmin`, `vmax`: colour limits; default the data's range (symmetric about zero for
      the signed quantities).
    - `colorbar`: add a colour bar.
    - `title`: the axes title; default names the quantity.

    **Returns:** the matplotlib `Figure`.
    """
    plane = _check(field, plane, "plot_slice")
    if log and quantity != "speed":
        raise ValueError(f"plot_slice: `log=True` needs `quantity='speed'`, got {quantity!r}.")
    values = np.asarray(plane_quantity(field, plane, quantity, t))
    from matplotlib.colors import LogNorm, Normalize

    fig, ax = _axes(ax)
    finite = values[np.isfinite(values)]
    if quantity == "speed":
        cmap = cmap or "magma"
        hi = vmax if vmax is not None else (float(finite.max()) if finite.size else 1.0)
        if log:
            positive = finite[finite > 0]
            lo = (
                vmin
                if vmin is not None
                else max(float(positive.min()) if positive.size else hi * 1e-3, hi * 1e-4)
            )
            norm = LogNorm(vmin=lo, vmax=max(hi, lo * 10))
        else:
            norm = Normalize(vmin=0.0 if vmin is None else vmin, vmax=hi if hi > 0 else 1.0)
    else:
        cmap = cmap or "RdBu_r"
        bound = float(np.abs(finite).max()) if finite.size else 0.0
        bound = bound if bound > 0 else 1.0
        norm = Normalize(
            vmin=-bound if vmin is None else vmin, vmax=bound if vmax is None else vmax
        )
    image = ax.imshow(
        values, origin="lower", extent=plane.extent, cmap=cmap, norm=norm, interpolation="bilinear"
    )
    if colorbar:
        fig.colorbar(image, ax=ax, shrink=0.85, label=_TITLES[quantity])
    _plane_axes(ax, plane, title)
    return fig


def plot_streamlines(
    field: AbstractField,
    plane: Plane | None = None,
    t: TimeLike = 0.0,
    *,
    ax=None,
    density: float = 1.0,
    color: str | None = "white",
    cmap: str = "viridis",
    linewidth: float = 0.9,
    vary_width: bool = False,
    title: str | None = None,
):
    """2D streamlines of the in-plane velocity on a plane (matplotlib's `streamplot`).

    These are streamlines of the projected field: for a plane that contains the flow
    (a symmetry plane, say) they are the streamlines themselves; elsewhere they ignore
    the flow through the plane. For true 3D streamlines use [`flowjax.viz.streamlines`][].

    **Arguments:**

    - `field`: any [`flowjax.AbstractField`][].
    - `plane`: a [`flowjax.viz.Plane`][]; its grid is where the field is sampled.
    - `t`: the time.
    - `ax`: matplotlib axes to draw into; default a new figure.
    - `density`: `streamplot`'s line density.
    - `color`: one line colour, or `None` to colour by in-plane speed with `cmap`.
    - `linewidth`: line width (points).
    - `vary_width`: make the width proportional to the in-plane speed (up to twice
      `linewidth`), so slow regions recede.
    - `title`: the axes title.

    **Returns:** the matplotlib `Figure`.
    """
    plane = _check(field, plane, "plot_streamlines")
    fig, ax = _axes(ax)
    u, v, _ = _in_plane(field, plane, t)
    s, r = plane.coordinates()
    if color is None:
        line_color: Any = np.hypot(u, v)
        kwargs = dict(cmap=cmap)
    else:
        line_color, kwargs = color, {}
    in_plane = np.hypot(u, v)
    if vary_width:
        width: Any = linewidth * (0.15 + 1.85 * in_plane / max(float(in_plane.max()), 1e-30))
    else:
        width = linewidth
    if np.any(in_plane > 0):
        ax.streamplot(
            s,
            r,
            u,
            v,
            density=density,
            color=line_color,
            linewidth=width,
            arrowsize=0.8,
            **kwargs,
        )
    _plane_axes(ax, plane, title)
    return fig


def _polylines(value, name: str) -> list[np.ndarray]:
    # Targets: one polyline (k, 3), several (m, k, 3), or a sequence of polylines or of
    # objects with a `path` attribute (flowjax.PathTarget).
    if value is None:
        return []
    if hasattr(value, "path"):
        value = [value]
    if isinstance(value, np.ndarray) or hasattr(value, "shape"):
        arr = np.asarray(value)
        if arr.ndim == 2 and arr.shape[1] == 3:
            return [arr]
        if arr.ndim == 3 and arr.shape[2] == 3:
            return list(arr)
        raise ValueError(
            f"plot_trajectories: `{name}` must have shape (k, 3) or (m, k, 3), got {arr.shape}."
        )
    out = []
    for i, item in enumerate(value):
        arr = np.asarray(getattr(item, "path", item))
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ValueError(
                f"plot_trajectories: `{name}[{i}]` must be a polyline of shape (k, 3), "
                f"got {arr.shape}."
            )
        out.append(arr)
    return out


def project(points: np.ndarray, view: str) -> tuple[np.ndarray, ...]:
    """The coordinates of `points` (`(..., 3)`) drawn in `view` ("xy", "xz", "yz", "3d")."""
    points = np.asarray(points)
    if view == "3d":
        return points[..., 0], points[..., 1], points[..., 2]
    i, j = _VIEWS[view]
    return points[..., i], points[..., j]


def label_axes(ax, view: str, up: int | None = None) -> None:
    """Name the axes of a `view`; `up` (an axis index) is marked "(up)"."""
    names = [n + (" (up)" if k == up else "") for k, n in enumerate("xyz")]
    if view == "3d":
        ax.set_xlabel(names[0])
        ax.set_ylabel(names[1])
        ax.set_zlabel(names[2])
    else:
        i, j = _VIEWS[view]
        ax.set_xlabel(names[i])
        ax.set_ylabel(names[j])


def plot_trajectories(
    trajectories: Any,
    targets: Any = None,
    *,
    view: str = "xy",
    ax=None,
    labels: tuple[str, str] = ("trajectories", "targets"),
    title: str | None = None,
):
    """Particle trajectories against target paths, projected on a coordinate plane or in 3D.

    **Arguments:**

    - `trajectories`: positions over time, shape `(frames, n, 3)` (the layout
      `flowjax.advect` returns) or `(frames, 3)` for one particle. Each particle's
      start is marked with a dot.
    - `targets`: optional paths to compare with: a polyline `(k, 3)`, an array of them
      `(m, k, 3)`, or a sequence of polylines or of [`flowjax.PathTarget`][]s. Drawn
      dashed.
    - `view`: `"xy"`, `"xz"`, `"yz"` (a projection) or `"3d"`.
    - `ax`: matplotlib axes to draw into (3D axes for `view="3d"`); default a new figure.
    - `labels`: legend labels of the trajectories and the targets.
    - `title`: the axes title.

    **Returns:** the matplotlib `Figure`.
    """
    if view not in (*_VIEWS, "3d"):
        raise ValueError(
            f"plot_trajectories: `view` must be 'xy', 'xz', 'yz' or '3d', got {view!r}."
        )
    traj = np.asarray(trajectories, dtype=float)
    if traj.ndim == 2:
        traj = traj[:, None, :]
    if traj.ndim != 3 or traj.shape[2] != 3 or traj.shape[0] < 1:
        raise ValueError(
            f"plot_trajectories: `trajectories` must have shape (frames, n, 3) or (frames, 3), "
            f"got {np.shape(trajectories)}."
        )
    paths = _polylines(targets, "targets")
    fig, ax = _axes(ax, projection="3d" if view == "3d" else None)

    def coords(points):
        return project(points, view)

    for k in range(traj.shape[1]):
        ax.plot(
            *coords(traj[:, k]),
            color="tab:blue",
            lw=1.0,
            alpha=0.8,
            label=labels[0] if k == 0 else None,
        )
    ax.plot(*coords(traj[0]), "o", color="tab:blue", ms=2.5)
    for k, path in enumerate(paths):
        ax.plot(*coords(path), "--", color="tab:red", lw=1.6, label=labels[1] if k == 0 else None)
    label_axes(ax, view)
    if view != "3d":
        ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    if title is not None:
        ax.set_title(title)
    return fig


def figure_grid(
    ncols: int = 1, nrows: int = 1, *, size: Sequence[float] = (5.0, 4.5), dpi: int = 100
):
    """A new off-screen figure with `nrows x ncols` axes: `(fig, axes)`, axes as a 2D array."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size[0] * ncols, size[1] * nrows), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_2d(fig.subplots(nrows, ncols, squeeze=False))
    return fig, axes
