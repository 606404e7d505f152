"""The pictures of the documentation: one per primitive for the concepts page, and the
pictures the tutorials draw.

Concepts (`docs/concepts.md`): uniform and generalized uniform flow, source, sink,
dipole, line vortex (Rankine and Lamb-Oseen cores), directed flow, spline flow, vortex
blob and turbulence, flow around a sphere, superposition, rigid motion and keyframed
weights. Each is a slice of the speed with streamlines and arrows (Gates 1994, section
5.1.2), drawn with the package's own plotting helpers.

Tutorials (`docs/tutorials/*.md`): a page that opts in with `<!-- test: run -->` is a
program. Its python blocks are run top to bottom in one namespace, in a scratch folder,
and the PNGs it writes there are copied here. So each tutorial picture is what the code
on its page draws, and `tests/test_docs.py` runs the same pages with the same functions.

    python experiments/docs_figures.py                  # everything, into docs/images
    python experiments/docs_figures.py --only concepts --out out/docs_figures
    python experiments/docs_figures.py --page docs/tutorials/splines.md   # one page
"""

import argparse
import os
import pathlib
import re
import shutil
import tempfile
import time
from collections.abc import Callable
from contextlib import contextmanager

import jax
import jax.numpy as jnp
import numpy as np

import flowjax
from flowjax._viz._figures import _draw_spline, _flow_picture
from flowjax._viz._plot import figure_grid

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
DPI = 80  # documentation pictures stay well under 150 KB as palette PNGs
ORIGIN = [0.0, 0.0, 0.0]
SQUARE = (-1.0, 1.0, -1.0, 1.0)

# --------------------------------------------------------------------------------------
# Runnable pages: shared with tests/test_docs.py.

_MARKER = re.compile(r"<!--\s*test:\s*(run(?:\s+slow)?|skip)\b\s*(.*?)\s*-->")
_BLOCK = re.compile(r"^```python[^\n]*\n(.*?)^```\s*$", re.DOTALL | re.MULTILINE)


def page_mode(page: pathlib.Path) -> tuple[str, str]:
    """How a docs page opts in: `("run", "")`, `("run slow", "")`, `("skip", reason)`, or
    `("none", "")` for a page without a `<!-- test: ... -->` marker."""
    match = _MARKER.search(page.read_text())
    if match is None:
        return "none", ""
    return " ".join(match.group(1).split()), match.group(2)


def python_blocks(page: pathlib.Path) -> list[str]:
    """The ```python blocks of a Markdown page, in order."""
    return _BLOCK.findall(page.read_text())


@contextmanager
def _inside(folder: pathlib.Path):
    previous = pathlib.Path.cwd()
    os.chdir(folder)
    try:
        yield
    finally:
        os.chdir(previous)


def _name(page: pathlib.Path) -> str:
    return str(page.relative_to(ROOT)) if page.is_relative_to(ROOT) else page.name


def run_page(page: pathlib.Path, folder: pathlib.Path) -> dict:
    """Run the python blocks of `page` in sequence, in one namespace, with `folder` as the
    working directory. Returns the namespace. A failing block raises with the page and
    the block's number in the traceback's file name."""
    namespace: dict = {"__name__": "__docs__"}
    with _inside(folder):
        for i, block in enumerate(python_blocks(page), start=1):
            code = compile(block, f"{_name(page)} (python block {i})", "exec")
            exec(code, namespace)
    return namespace


def runnable_pages() -> list[pathlib.Path]:
    """Every docs page that opts in to being run."""
    return [p for p in sorted(DOCS.rglob("*.md")) if page_mode(p)[0].startswith("run")]


def tutorial_figures(
    out: pathlib.Path, pages: list[pathlib.Path] | None = None
) -> list[pathlib.Path]:
    """Run every opted-in page (or just `pages`) and copy the PNGs it writes into `out`."""
    written = []
    for page in runnable_pages() if pages is None else [p.resolve() for p in pages]:
        with tempfile.TemporaryDirectory() as scratch:
            run_page(page, pathlib.Path(scratch))
            for png in sorted(pathlib.Path(scratch).rglob("*.png")):
                target = out / png.name
                shutil.copyfile(png, target)
                written.append(target)
    return written


# --------------------------------------------------------------------------------------
# Concept pictures.


def _save(fig, out: pathlib.Path, name: str) -> pathlib.Path:
    return flowjax.viz.write_figure(fig, out / name, dpi=DPI, palette=True)


def _single(field, *, axes="xy", extent=SQUARE, point=True, title="", size=(5.2, 4.4)):
    fig, ax = figure_grid(size=size, dpi=DPI)
    _flow_picture(ax[0, 0], field, ORIGIN, axes, extent, point=point, title=title)
    return fig, ax[0, 0]


def _uniform(out):
    fig, axes = figure_grid(2, size=(4.6, 4.2), dpi=DPI)
    uniform = flowjax.Uniform([0.6, 0.3, 0.0])
    flowjax.viz.plot_arrows(uniform, flowjax.viz.Plane(ORIGIN, "xy", SQUARE, 11), ax=axes[0, 0])
    axes[0, 0].set_title("Uniform (0.6, 0.3, 0)")
    shear = flowjax.GeneralizedUniform(
        [0.3, 0.0, 0.0], fx=lambda y, z, t: 0.5 * jnp.sin(jnp.pi * y), fy=lambda x, z, t: 0.2 * x
    )
    _flow_picture(
        axes[0, 1],
        shear,
        ORIGIN,
        "xy",
        SQUARE,
        point=False,
        title="GeneralizedUniform: v = (0.3 + f(y), g(x), 0)",
    )
    return [_save(fig, out, "concepts_uniform.png")]


def _point_sources(out):
    source = flowjax.Source(ORIGIN, 0.05, core_radius=0.1)
    sink = flowjax.Sink(ORIGIN, 0.05, core_radius=0.1)
    dipole = flowjax.Dipole(ORIGIN, [0.02, 0.0, 0.0])
    cases = (
        ("concepts_source.png", source, "Source, m = 0.05 (eq. 4.1)"),
        ("concepts_sink.png", sink, "Sink, m = 0.05"),
        ("concepts_dipole.png", dipole, "Dipole, moment along +x"),
    )
    return [_save(_single(field, title=title)[0], out, name) for name, field, title in cases]


def _line_vortex(out):
    fig, axes = figure_grid(3, size=(4.4, 4.0), dpi=DPI)
    k, a = 0.2, 0.3
    cores = {
        "rankine": flowjax.LineVortex(ORIGIN, [0.0, 0.0, 1.0], k, core_radius=a, core="rankine"),
        "lamb-oseen": flowjax.LineVortex(
            ORIGIN, [0.0, 0.0, 1.0], k, core_radius=a, core="lamb-oseen"
        ),
    }
    for ax, (core, field) in zip(axes[0, :2], cores.items()):
        _flow_picture(ax, field, ORIGIN, "xy", SQUARE, point=False, title=f'core="{core}"')
    # The profile v_theta(r), measured from the fields along the x axis: v_y at (r, 0, 0).
    r = np.linspace(0.0, 1.0, 201)
    points = jnp.stack([r, 0 * r, 0 * r], axis=-1)
    ax = axes[0, 2]
    ax.plot(r[1:], k / r[1:], "k:", label="k / r (no core)")
    for core, field in cores.items():
        ax.plot(r, np.asarray(flowjax.sample(field, points))[:, 1], label=core)
    ax.axvline(a, color="0.6", lw=0.8, ls="--")
    ax.set_ylim(0.0, 1.2 * k / a)
    ax.set_xlabel("distance r from the axis")
    ax.set_ylabel("v_theta")
    ax.set_title(f"k = {k}, core radius a = {a}")
    ax.legend(fontsize=8)
    return [_save(fig, out, "concepts_line_vortex.png")]


def _directed_flow(out):
    fig, axes = figure_grid(2, size=(4.8, 4.4), dpi=DPI)
    extent = (-1.5, 1.5, -1.5, 1.5)
    smooth = flowjax.DirectedFlow(ORIGIN, [0.0, 0.0, 1.0], a=0.6, b=0.5, c=1.0)
    gates = flowjax.DirectedFlow(ORIGIN, [0.0, 0.0, 1.0], a=0.36, b=0.25, c=0.2, profile="gates")
    _flow_picture(
        axes[0, 0], smooth, ORIGIN, "xz", extent, point=False, title='profile="smooth" (default)'
    )
    _flow_picture(
        axes[0, 1], gates, ORIGIN, "xz", extent, point=True, title='profile="gates" (eq. 4.4-4.6)'
    )
    return [_save(fig, out, "concepts_directed_flow.png")]


def _spline_flow(out):
    # A closed loop: the fluid circulates along it for ever (BSpline(closed=True)).
    theta = np.linspace(0.0, 2.0 * np.pi, 6, endpoint=False)
    points = np.stack([1.6 * np.cos(theta), 1.0 * np.sin(theta), 0 * theta], axis=-1)
    points[1] += [0.5, 0.5, 0.0]
    flow = flowjax.SplineFlow(flowjax.BSpline(points, closed=True), strength=1.0, radius=0.35)
    fig, ax = _single(
        flow,
        extent=(-2.5, 2.5, -2.0, 2.0),
        point=False,
        title="SplineFlow on a closed B-spline (eq. 4.17)",
        size=(6.2, 4.6),
    )
    _draw_spline(ax, flow.spline)
    ax.legend(loc="lower right", fontsize=8)
    return [_save(fig, out, "concepts_spline_flow.png")]


def _turbulence(out):
    fig, axes = figure_grid(2, size=(4.8, 4.4), dpi=DPI)
    blob = flowjax.VortexBlob(ORIGIN, [0.0, 0.0, 1.0], radius=0.8, strength=2.0)
    _flow_picture(
        axes[0, 0], blob, ORIGIN, "xy", SQUARE, point=False, title="VortexBlob, radius 0.8"
    )
    axes[0, 0].add_patch(_circle((0.0, 0.0), 0.8))
    # A snapshot of the vortices a turbulent source has emitted into a rising mean flow.
    mean = flowjax.Uniform([0.0, 0.0, 0.5])
    source = flowjax.TurbulentSource(
        flowjax.Box([-0.8, -0.1, -1.6], [0.8, 0.1, -1.2]),
        rate=30.0,
        lifetime=4.0,
        spectrum=flowjax.KolmogorovSpectrum(k_min=3.0, k_max=10.0, velocity=0.3),
        axis=jnp.array([0.0, 1.0, 0.0]),
        growth=1.5,
    )
    states = flowjax.simulate_turbulence(source, mean, jax.random.key(1), 0.0, 0.1, 50)
    # The last frame, frozen: a TurbulentField (the drawing helpers sample at t = 0).
    flow = flowjax.TurbulentField(jax.tree.map(lambda leaf: leaf[-1], states))
    _flow_picture(
        axes[0, 1],
        flow,
        ORIGIN,
        "xz",
        (-1.5, 1.5, -1.6, 1.6),
        point=False,
        title="vortices of a TurbulentSource at t = 5 s",
    )
    return [_save(fig, out, "concepts_turbulence.png")]


def _circle(centre, radius, **kwargs):
    from matplotlib.patches import Circle

    style = dict(fill=False, ls="--", color="w", lw=0.8) | kwargs
    return Circle(centre, radius, **style)


def _sphere(out):
    # Inside the sphere the formula continues into a flow with no meaning (and a singular
    # dipole at the centre): colours are capped at the largest speed outside, 1.5 U, and
    # the inside is covered.
    flow = flowjax.flow_around_sphere(ORIGIN, 0.5, [1.0, 0.0, 0.0])
    fig, axes = figure_grid(size=(6.0, 4.4), dpi=DPI)
    ax = axes[0, 0]
    extent = (-2.0, 2.0, -1.5, 1.5)
    flowjax.viz.plot_slice(flow, flowjax.viz.Plane(ORIGIN, "xz", extent, 96), ax=ax, vmax=1.5)
    flowjax.viz.plot_streamlines(
        flow, flowjax.viz.Plane(ORIGIN, "xz", extent, 96), ax=ax, density=1.2
    )
    ax.add_patch(_circle((0.0, 0.0), 0.5, fill=True, color="0.5", ls="-", zorder=3))
    ax.set_title("flow_around_sphere: Uniform + Dipole, U = 1")
    return [_save(fig, out, "concepts_flow_around_sphere.png")]


def _superposition(out):
    fig, axes = figure_grid(3, size=(4.4, 4.0), dpi=DPI)
    extent = (-1.5, 1.5, -1.5, 1.5)
    half_body = flowjax.Uniform([0.5, 0.0, 0.0]) + flowjax.Source(ORIGIN, 0.1, core_radius=0.1)
    drain = flowjax.Sink(ORIGIN, 0.05, core_radius=0.15) + flowjax.LineVortex(
        ORIGIN, [0.0, 0.0, 1.0], 0.15, core_radius=0.15, core="lamb-oseen"
    )
    _flow_picture(axes[0, 0], half_body, ORIGIN, "xy", extent, point=True, title="Uniform + Source")
    _flow_picture(axes[0, 1], drain, ORIGIN, "xy", extent, point=True, title="Sink + LineVortex")
    # The divergence of the sum, by automatic differentiation: round-off only, away from
    # the cores, where the finite sink core removes fluid on purpose.
    plane = flowjax.viz.Plane([0.0, 0.0, 0.3], "xy", extent, 96)
    flowjax.viz.plot_slice(
        drain, plane, "divergence", ax=axes[0, 2], title="div v of Sink + LineVortex, z = 0.3"
    )
    return [_save(fig, out, "concepts_superposition.png")]


def _rigid_motion(out):
    fig, axes = figure_grid(2, size=(4.8, 4.4), dpi=DPI)
    extent = (-1.5, 1.5, -1.5, 1.5)
    jet = flowjax.DirectedFlow(ORIGIN, [1.0, 0.0, 0.0], a=0.5, b=0.35, c=1.0)
    moved = flowjax.RigidMotion(jet, translation=[0.4, 0.3, 0.0], axis=[0, 0, 1], angle=np.pi / 3)
    _flow_picture(axes[0, 0], jet, ORIGIN, "xy", extent, point=False, title="a jet along +x")
    _flow_picture(
        axes[0, 1],
        moved,
        ORIGIN,
        "xy",
        extent,
        point=False,
        title="RigidMotion: turned 60 degrees, moved",
    )
    return [_save(fig, out, "concepts_rigid_motion.png")]


def _keyframes(out):
    weight = flowjax.Keyframes([0.0, 1.0, 2.0], [0.0, 1.0, 0.0], interpolation="monotone")
    flow = flowjax.Uniform([0.3, 0.0, 0.0]) + weight * flowjax.LineVortex(
        ORIGIN, [0.0, 0.0, 1.0], 0.1, core_radius=0.25, core="lamb-oseen"
    )
    times = (0.0, 0.5, 1.0)
    fig, axes = figure_grid(4, size=(3.7, 3.6), dpi=DPI)
    t = np.linspace(-0.25, 2.25, 200)
    ax = axes[0, 0]
    ax.plot(t, np.asarray(jax.vmap(weight)(jnp.asarray(t))), color="tab:blue")
    ax.plot([0.0, 1.0, 2.0], [0.0, 1.0, 0.0], "o", color="tab:blue", label="keys")
    ax.plot(times, np.asarray(jax.vmap(weight)(jnp.asarray(times))), "x", color="tab:red")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("c(t)")
    ax.set_title("weight c(t) of the vortex")
    ax.legend(fontsize=8)
    for ax, ti in zip(axes[0, 1:], times):
        plane = flowjax.viz.Plane(ORIGIN, "xy", SQUARE, 64)
        flowjax.viz.plot_slice(flow, plane, t=ti, ax=ax, vmin=0.0, vmax=0.6, colorbar=False)
        flowjax.viz.plot_streamlines(flow, plane, t=ti, ax=ax, density=0.7, linewidth=0.7)
        ax.set_title(f"t = {ti} s")
    return [_save(fig, out, "concepts_keyframes.png")]


CONCEPTS: tuple[Callable[[pathlib.Path], list[pathlib.Path]], ...] = (
    _uniform,
    _point_sources,
    _line_vortex,
    _directed_flow,
    _spline_flow,
    _turbulence,
    _sphere,
    _superposition,
    _rigid_motion,
    _keyframes,
)


def concept_figures(out: pathlib.Path) -> list[pathlib.Path]:
    """Draw every picture of the concepts page into `out`."""
    out.mkdir(parents=True, exist_ok=True)
    return [path for draw in CONCEPTS for path in draw(out)]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, default=DOCS / "images")
    parser.add_argument("--only", choices=("concepts", "tutorials"), default=None)
    parser.add_argument(
        "--page",
        type=pathlib.Path,
        action="append",
        help="run only this docs page (repeatable); implies --only tutorials",
    )
    args = parser.parse_args(argv)
    args.out = args.out.resolve()
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    paths = []
    if args.page:
        args.only = "tutorials"
    if args.only in (None, "concepts"):
        paths += concept_figures(args.out)
    if args.only in (None, "tutorials"):
        paths += tutorial_figures(args.out, args.page)
    print(f"wrote {len(paths)} pictures to {args.out} in {time.perf_counter() - start:.1f} s:")
    for p in paths:
        print(f"  {p.name}  {p.stat().st_size / 1024:.0f} KB")


if __name__ == "__main__":
    main()
