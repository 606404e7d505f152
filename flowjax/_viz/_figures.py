"""The flow-field figures of Gates (1994), chapter 4, redrawn with flowjax.

- Figure 4.1: a point source; 4.2: a point sink; 4.3: a line vortex.
- Figures 4.6 and 4.7: one spline flow primitive, from two views.
- Figure 4.8: two spline flow primitives, superposed.

Each picture is a slice of the speed with the in-plane streamlines and vector arrows of
section 5.1.2; figure 4.7 adds 3D streamlines traced from a disc, as the thesis's FLOW
program drew them. `make_thesis_figures` is what `flowjax figures` (and, until the
inverse-design demo exists, `flowjax demo`) and `experiments/thesis_figures.py` run.
"""

from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._field._base import Superposition
from .._field._point import LineVortex, Sink, Source
from .._spline import BSpline, SplineFlow
from ._output import write_figure
from ._plot import figure_grid, plot_arrows, plot_slice, plot_streamlines, plot_trajectories
from ._sampling import Plane, streamlines

DPI = 100
FINE = 96  # grid of the speed slices and the 2D streamlines
COARSE = 17  # grid of the arrows


@eqx.filter_jit
def _curve(spline: BSpline, u):
    return spline.evaluate(u), spline.derivative(u)


def _curve_points(spline: BSpline, n: int = 200) -> np.ndarray:
    lo, hi = (float(d) for d in spline.domain)
    return np.asarray(_curve(spline, jnp.linspace(lo, hi, n))[0])


def _planes(origin, axes, extent):
    return Plane(origin, axes, extent, FINE), Plane(origin, axes, extent, COARSE)


def _flow_picture(ax, field, origin, axes, extent, *, point: bool, title: str):
    # Point primitives: speeds spanning decades, so log colours and arrows of one length.
    # Spline primitives: arrows and line widths follow the speed, so the weak return
    # flow around a jet recedes behind the jet itself.
    fine, coarse = _planes(origin, axes, extent)
    plot_slice(field, fine, "speed", ax=ax, log=point, title=title)
    plot_streamlines(
        field,
        fine,
        ax=ax,
        density=0.9 if point else 1.0,
        color="white",
        linewidth=0.8,
        vary_width=not point,
    )
    plot_arrows(field, coarse, ax=ax, normalize=point, color="cyan")


def _draw_spline(ax, spline: BSpline, view=(0, 1), label=True) -> None:
    curve = _curve_points(spline)
    cp = np.asarray(spline.control_points)
    if spline.closed:
        cp = np.concatenate([cp, cp[:1]])
    i, j = view
    ax.plot(
        curve[:, i], curve[:, j], "--", color="tab:red", lw=1.5, label="spline" if label else None
    )
    ax.plot(
        cp[:, i],
        cp[:, j],
        "o:",
        color="tab:orange",
        ms=3.5,
        lw=0.8,
        label="control points" if label else None,
    )


def _save(fig, out: Path, name: str) -> Path:
    return write_figure(fig, out / name, dpi=DPI, palette=True)


def _point_primitives(out: Path) -> list[Path]:
    extent = (-1.0, 1.0, -1.0, 1.0)
    cases = [
        (
            "fig4_1_source.png",
            Source([0.0, 0.0, 0.0], 0.05, core_radius=0.08),
            "Figure 4.1: point source (eq. 4.1)",
        ),
        (
            "fig4_2_sink.png",
            Sink([0.0, 0.0, 0.0], 0.05, core_radius=0.08),
            "Figure 4.2: point sink",
        ),
        (
            "fig4_3_vortex.png",
            LineVortex([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.2, core_radius=0.1, core="lamb-oseen"),
            "Figure 4.3: line vortex along z (eq. 4.2)",
        ),
    ]
    paths = []
    for name, field, title in cases:
        fig, axes = figure_grid(size=(5.2, 4.4), dpi=DPI)
        _flow_picture(axes[0, 0], field, [0.0, 0.0, 0.0], "xy", extent, point=True, title=title)
        paths.append(_save(fig, out, name))
    return paths


def _one_spline() -> SplineFlow:
    points = jnp.array(
        [
            [-3.2, -1.2, 0.0],
            [-2.2, -1.2, 0.0],
            [-1.0, -0.9, 0.0],
            [0.0, 0.3, 0.0],
            [1.0, 1.2, 0.0],
            [2.2, 1.0, 0.0],
            [3.2, 0.2, 0.0],
        ]
    )
    return SplineFlow(BSpline(points), strength=1.0, radius=0.5, order=4)


def _spline_figures(out: Path) -> list[Path]:
    flow = _one_spline()
    spline = flow.spline
    extent = (-3.0, 3.0, -2.0, 2.0)

    # Figure 4.6: the plane of the curve.
    fig, axes = figure_grid(size=(7.0, 4.6), dpi=DPI)
    ax = axes[0, 0]
    _flow_picture(
        ax,
        flow,
        [0.0, 0.0, 0.0],
        "xy",
        extent,
        point=False,
        title="Figure 4.6: a spline flow primitive (eq. 4.17), plane of the curve",
    )
    _draw_spline(ax, spline)
    ax.legend(loc="lower right", fontsize=8)
    paths = [_save(fig, out, "fig4_6_spline.png")]

    # Figure 4.7: another view. Left: 3D streamlines from a disc at the start of the
    # curve (section 5.1.2). Right: the cross-section normal to the curve at its middle,
    # coloured by the flow through it, with the in-plane (return) flow as arrows.
    lo, hi = (float(d) for d in spline.domain)
    (start, _), (mid, tangent) = (
        tuple(np.asarray(a) for a in _curve(spline, jnp.asarray(u)))
        for u in (lo + 0.3, 0.5 * (lo + hi))
    )
    lines = np.asarray(streamlines(flow, start, 0.3, 24, 5.2, steps=128))
    fig = _two_views(flow, spline, lines, mid, tangent)
    paths.append(_save(fig, out, "fig4_7_spline_view2.png"))
    return paths


def _two_views(flow, spline, lines, mid, tangent):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    fig = Figure(figsize=(10.0, 4.6), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax3d = fig.add_subplot(1, 2, 1, projection="3d")
    plot_trajectories(
        np.swapaxes(lines, 0, 1),
        targets=_curve_points(spline),
        view="3d",
        ax=ax3d,
        labels=("streamlines from a disc", "spline"),
        title="Figure 4.7: another view (3D streamlines)",
    )
    ax3d.set_zlim(-1.5, 1.5)
    ax3d.view_init(elev=28, azim=-60)
    ax = fig.add_subplot(1, 2, 2)
    t = tangent / np.linalg.norm(tangent)
    side = np.cross([0.0, 0.0, 1.0], t)
    side /= np.linalg.norm(side)
    extent = (-1.2, 1.2, -1.2, 1.2)
    section = Plane(mid, np.stack([side, [0.0, 0.0, 1.0]]), extent, FINE)
    # In this plane the flow is almost all through it (in-plane components are ~1% of
    # the speed), so it is drawn as colour: along the curve inside the radius (dashed),
    # returning outside it.
    plot_slice(flow, section, "normal", ax=ax, title="cross-section at the middle of the curve")
    ax.add_patch(Circle((0.0, 0.0), float(flow.radius), fill=False, ls="--", color="k", lw=0.8))
    ax.set_xlabel("across the curve")
    ax.set_ylabel("z")
    return fig


def _two_splines(out: Path) -> list[Path]:
    first = SplineFlow(
        BSpline(
            jnp.array(
                [
                    [-3.5, 1.2, 0.0],
                    [-2.5, 1.2, 0.0],
                    [-1.2, 1.0, 0.0],
                    [0.0, 0.2, 0.0],
                    [1.2, -0.2, 0.0],
                    [2.5, -0.2, 0.0],
                    [3.5, -0.2, 0.0],
                ]
            )
        ),
        strength=1.0,
        radius=0.45,
        order=4,
    )
    second = SplineFlow(
        BSpline(
            jnp.array(
                [
                    [-1.0, -3.0, 0.0],
                    [-1.0, -2.0, 0.0],
                    [-0.6, -1.0, 0.0],
                    [0.4, -0.4, 0.0],
                    [1.4, -0.2, 0.0],
                    [2.6, -0.2, 0.0],
                    [3.6, -0.2, 0.0],
                ]
            )
        ),
        strength=1.0,
        radius=0.45,
        order=4,
    )
    flow = Superposition([first, second])
    fig, axes = figure_grid(size=(7.0, 4.6), dpi=DPI)
    ax = axes[0, 0]
    _flow_picture(
        ax,
        flow,
        [0.0, 0.0, 0.0],
        "xy",
        (-3.0, 3.0, -2.0, 2.0),
        point=False,
        title="Figure 4.8: two spline flow primitives, superposed",
    )
    _draw_spline(ax, first.spline)
    _draw_spline(ax, second.spline, label=False)
    ax.legend(loc="upper right", fontsize=8)
    return [_save(fig, out, "fig4_8_two_splines.png")]


def make_thesis_figures(out_dir: str | Path) -> list[Path]:
    """Draw figures 4.1-4.3 and 4.6-4.8 of Gates (1994) into `out_dir` as PNGs.

    **Arguments:**

    - `out_dir`: the folder to write into (created if missing).

    **Returns:** the paths written, in figure order.
    """
    out = Path(out_dir)
    return [*_point_primitives(out), *_spline_figures(out), *_two_splines(out)]
