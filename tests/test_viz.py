"""Visualization (Gates 1994, section 5.1.2): streamlines from a disc against flows whose
streamlines are known, the sampled slice quantities against analytic values, and the
plotting and file helpers (smoke tests on a headless canvas, atomic writes)."""

import importlib.util
import os

import equinox as eqx
import imageio.v3 as iio
import jax.numpy as jnp
import numpy as np
import pytest

import flowjax

from .helpers import parametrize

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


# ---------------------------------------------------------------------------------------
# Streamlines.


# The uniform-flow checks all trace N_LINES lines of STEPS steps: one compiled program
# (per dtype) serves them all, whatever the flow's velocity, the disc or the length.
N_LINES, STEPS = 25, 100


def test_seeds_lie_on_the_disc_normal_to_the_flow(x64):
    d = _unit([0.3, -1.0, 0.5])
    center = np.array([0.2, 0.4, -0.1])
    radius, n = 0.7, N_LINES
    lines = np.asarray(flowjax.viz.streamlines(flowjax.Uniform(2.5 * d), center, radius, n, 1.0))
    assert lines.shape == (n, STEPS + 1, 3)  # 100 steps by default
    offsets = lines[:, 0] - center
    np.testing.assert_allclose(offsets @ d, 0.0, atol=1e-13)  # in the plane normal to v
    dist = np.linalg.norm(offsets, axis=1)
    assert np.all(dist <= radius * (1 + 1e-12))
    np.testing.assert_allclose(dist[[0, -1]], [0.0, radius], atol=1e-13)  # centre and rim
    # Spread over the disc: distinct seeds, filling it (equal-area rings).
    gaps = np.linalg.norm(offsets[:, None] - offsets[None], axis=-1) + np.eye(n)
    assert gaps.min() > 0.1 * radius
    np.testing.assert_allclose(np.mean(dist**2), radius**2 / 2, rtol=0.1)


def test_uniform_flow_gives_straight_lines_of_the_given_length(x64):
    d = _unit([1.0, 2.0, -2.0])
    center = np.array([1.0, 0.0, 0.0])
    length, steps = 2.75, STEPS
    for speed in (0.01, 1.0, 30.0):  # arc length, not time: the speed doesn't matter
        lines = np.asarray(
            flowjax.viz.streamlines(
                flowjax.Uniform(speed * d), center, 0.3, N_LINES, length, steps=steps
            )
        )
        s = np.linspace(0.0, length, steps + 1)
        np.testing.assert_allclose(lines, lines[:, :1] + s[None, :, None] * d, atol=1e-12)
        arc = np.sum(np.linalg.norm(np.diff(lines, axis=1), axis=-1), axis=1)
        np.testing.assert_allclose(arc, length, rtol=1e-13)
    # A negative length traces upstream.
    back = np.asarray(
        flowjax.viz.streamlines(flowjax.Uniform(d), center, 0.0, N_LINES, -1.0, steps=STEPS)
    )
    np.testing.assert_allclose(back[:, -1], np.broadcast_to(center - d, (N_LINES, 3)), atol=1e-13)


def test_line_vortex_streamlines_are_circles(x64):
    vortex = flowjax.LineVortex([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 1.3)
    center = np.array([1.0, 0.0, 0.4])
    radius, length, steps = 0.4, 2 * np.pi, 200
    lines = np.asarray(flowjax.viz.streamlines(vortex, center, radius, 9, length, steps=steps))
    # The disc is normal to v = theta-hat = y at the centre: it spans x and z.
    np.testing.assert_allclose(lines[:, 0, 1], 0.0, atol=1e-13)
    rho = np.hypot(lines[..., 0], lines[..., 1])
    np.testing.assert_allclose(rho, rho[:, :1] * np.ones_like(rho), rtol=1e-8)
    np.testing.assert_allclose(lines[..., 2], lines[:, :1, 2] * np.ones_like(rho), atol=1e-13)
    # Counter-clockwise about +z, and each polyline has length `length` (to chord error).
    angle = np.unwrap(np.arctan2(lines[..., 1], lines[..., 0]), axis=1)
    assert np.all(np.diff(angle, axis=1) > 0)
    np.testing.assert_allclose(angle[:, -1] - angle[:, 0], length / rho[:, 0], rtol=1e-6)
    arc = np.sum(np.linalg.norm(np.diff(lines, axis=1), axis=-1), axis=1)
    np.testing.assert_allclose(arc, length, rtol=1e-3)
    # The centre line, of radius 1 and length 2 pi, comes back to its start.
    np.testing.assert_allclose(lines[0, -1], center, atol=1e-7)


def test_stagnation_points_give_no_nan(x64):
    # Zero flow everywhere: the disc falls back to the plane normal to z and nothing moves.
    # (A uniform flow of N_LINES lines of STEPS steps, in float64: the program of the
    # uniform-flow checks above.)
    still = flowjax.Uniform([0.0, 0.0, 0.0])
    lines = np.asarray(flowjax.viz.streamlines(still, [1.0, 2.0, 3.0], 0.5, N_LINES, 1.0))
    assert np.all(np.isfinite(lines))
    np.testing.assert_allclose(lines[:, 0, 2], 3.0)
    np.testing.assert_allclose(lines, np.repeat(lines[:, :1], STEPS + 1, axis=1))
    # A sink: lines run into it and stop there, without NaN.
    sink = flowjax.Sink([0.0, 0.0, 0.0], 1.0)
    lines = np.asarray(flowjax.viz.streamlines(sink, [0.5, 0.0, 0.0], 0.1, 4, 3.0, steps=60))
    assert np.all(np.isfinite(lines))
    assert np.all(np.linalg.norm(lines[:, -1], axis=-1) < 0.1)


def test_streamlines_bad_input():
    field = flowjax.Uniform([1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="field"):
        flowjax.viz.streamlines(lambda x, t: x, [0.0, 0, 0], 1.0, 4, 1.0)
    with pytest.raises(ValueError, match="center"):
        flowjax.viz.streamlines(field, [0.0, 0], 1.0, 4, 1.0)
    with pytest.raises(ValueError, match="center"):
        flowjax.viz.streamlines(field, [0.0, np.nan, 0.0], 1.0, 4, 1.0)
    with pytest.raises(ValueError, match="radius"):
        flowjax.viz.streamlines(field, [0.0, 0, 0], -1.0, 4, 1.0)
    with pytest.raises(ValueError, match="`n`"):
        flowjax.viz.streamlines(field, [0.0, 0, 0], 1.0, 0, 1.0)
    with pytest.raises(ValueError, match="`n`"):
        flowjax.viz.streamlines(field, [0.0, 0, 0], 1.0, 2.5, 1.0)
    with pytest.raises(ValueError, match="length"):
        flowjax.viz.streamlines(field, [0.0, 0, 0], 1.0, 4, np.inf)
    with pytest.raises(ValueError, match="steps"):
        flowjax.viz.streamlines(field, [0.0, 0, 0], 1.0, 4, 1.0, steps=0)


# ---------------------------------------------------------------------------------------
# Planes and the quantities drawn on them.


@eqx.filter_jit
def _geometry(plane, x):
    # One program: eagerly, every operation of the grid and the projection is its own.
    return plane.points(), plane.normal, plane.project(x)


def test_plane_geometry():
    plane = flowjax.viz.Plane(
        [1.0, 2.0, 3.0], [[0.0, 2.0, 0.0], [0.0, 0.0, -3.0]], (-1, 1, 0, 2), (5, 3)
    )
    pts, normal, projected = (np.asarray(a) for a in _geometry(plane, jnp.array([1.0, 2.0, 3.0])))
    assert pts.shape == (3, 5, 3)
    np.testing.assert_allclose(pts[0, 0], [1.0, 1.0, 3.0])  # s = -1, r = 0
    np.testing.assert_allclose(pts[2, 4], [1.0, 3.0, 1.0])  # s = 1, r = 2
    np.testing.assert_allclose(normal, [-1.0, 0.0, 0.0])
    np.testing.assert_allclose(projected, [2, -3, -1])
    with pytest.raises(ValueError, match="axes"):
        flowjax.viz.Plane(axes=[[1.0, 0, 0], [1.0, 1, 0]])
    with pytest.raises(ValueError, match="axes"):
        flowjax.viz.Plane(axes="xw")
    with pytest.raises(ValueError, match="extent"):
        flowjax.viz.Plane(extent=(1, -1, 0, 1))
    with pytest.raises(ValueError, match="resolution"):
        flowjax.viz.Plane(resolution=1)
    with pytest.raises(ValueError, match="origin"):
        flowjax.viz.Plane(origin=[0.0, 0.0])


@eqx.filter_jit
def _plane_quantities(vortex, stream, plane):
    # Every quantity on the plane in one program (eagerly, the grid, the norm and the
    # projections on the normal are each compiled on their own, per quantity).
    return (
        plane.points(),
        *(
            flowjax.viz.plane_quantity(vortex, plane, q)
            for q in ("vorticity", "speed", "divergence")
        ),
        flowjax.viz.plane_quantity(stream, plane, "normal"),
    )


def test_plane_quantities_against_analytic_values(x64):
    a, k = 0.3, 0.7
    vortex = flowjax.LineVortex(
        [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], k, core_radius=a, core="lamb-oseen"
    )
    plane = flowjax.viz.Plane([0.0, 0.0, 0.2], "xy", (-1, 1, -1, 1), 9)
    pts, vort, speed, div, through = (
        np.asarray(q) for q in _plane_quantities(vortex, flowjax.Uniform([1.0, 2.0, 3.0]), plane)
    )
    r2 = pts[..., 0] ** 2 + pts[..., 1] ** 2
    # Lamb-Oseen: v = k / r (1 - exp(-r^2 / a^2)), vorticity 2 k / a^2 exp(-r^2 / a^2).
    np.testing.assert_allclose(vort, 2 * k / a**2 * np.exp(-r2 / a**2), atol=1e-10)
    r = np.sqrt(np.where(r2 > 0, r2, 1.0))
    np.testing.assert_allclose(
        speed, np.where(r2 > 0, k / r * -np.expm1(-r2 / a**2), 0.0), atol=1e-12
    )
    np.testing.assert_allclose(div, 0.0, atol=1e-12)
    np.testing.assert_allclose(through, 3.0)
    with pytest.raises(ValueError, match="quantity"):
        flowjax.viz.plane_quantity(vortex, plane, "pressure")


# ---------------------------------------------------------------------------------------
# Plotting (smoke tests: each picture is drawn off-screen and written as a PNG).


def _is_png(path, min_size=2000):
    data = path.read_bytes()
    return data[:8] == PNG_SIGNATURE and len(data) > min_size


# The smoke tests write their pictures at a low resolution: drawing (the layout, the
# artists) is the same at any, and the Agg rasterizer's time grows with the pixels. The
# figures' own resolution is written by the file tests below.
SMOKE_DPI = 50


@pytest.fixture(scope="module")
def smoke_flow():
    # The plots draw any field alike; a cored vortex in an oblique stream (swirl, shear,
    # flow through the plane) has every quantity they show and compiles in a fraction of
    # the time of a spline flow (whose plots the slow suite's test_thesis_figures draws).
    vortex = flowjax.LineVortex([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 1.0, core_radius=0.3)
    return vortex + flowjax.Uniform([0.5, 0.0, 0.2])


PLOT_PLANE = flowjax.viz.Plane([0.0, 0.0, 0.0], "xy", (-2, 2, -1.5, 1.5), 16)
SOURCE = flowjax.Source([0.0, 0.0, 0.0], 1.0, core_radius=0.1)
FIGURES = {
    "arrows": lambda flow: flowjax.viz.plot_arrows(flow, PLOT_PLANE),
    "arrows_unit": lambda flow: flowjax.viz.plot_arrows(
        SOURCE, PLOT_PLANE, normalize=True, color="k"
    ),
    "speed": lambda flow: flowjax.viz.plot_slice(flow, PLOT_PLANE),
    "speed_log": lambda flow: flowjax.viz.plot_slice(SOURCE, PLOT_PLANE, log=True),
    "divergence": lambda flow: flowjax.viz.plot_slice(flow, PLOT_PLANE, "divergence"),
    "vorticity": lambda flow: flowjax.viz.plot_slice(flow, PLOT_PLANE, "vorticity", colorbar=False),
    "normal": lambda flow: flowjax.viz.plot_slice(flow, PLOT_PLANE, "normal"),
    # Half matplotlib's default line density: its streamplot integrates in Python.
    "streamlines": lambda flow: flowjax.viz.plot_streamlines(
        flow, PLOT_PLANE, color=None, vary_width=True, density=0.5
    ),
    "still": lambda flow: flowjax.viz.plot_streamlines(
        flowjax.Uniform([0.0, 0.0, 0.0]), PLOT_PLANE
    ),
}


# The default suite draws each way the plot functions draw: arrows normalized in one
# colour, and coloured by speed (the overlay below); a linear speed (the overlay) and a
# logarithmic one; a signed quantity with a colour bar and without (`plot_slice` draws
# divergence, vorticity and the normal velocity alike, and their values, `plane_quantity`'s,
# are checked against analytic ones by test_plane_quantities_against_analytic_values);
# coloured streamlines of varying width, and a flow at rest. The slow suite draws the
# three other figures too.
@parametrize(
    "name",
    list(FIGURES),
    default=["arrows_unit", "speed_log", "vorticity", "normal", "streamlines", "still"],
)
def test_plot_writes_a_png(name, tmp_path, smoke_flow):
    fig = FIGURES[name](smoke_flow)
    assert _is_png(flowjax.viz.write_figure(fig, tmp_path / f"{name}.png", dpi=SMOKE_DPI))


def test_plots_overlay_and_name_bad_arguments(tmp_path, smoke_flow):
    # Overlays: one figure, several layers.
    fig = flowjax.viz.plot_slice(smoke_flow, PLOT_PLANE, title="overlay")
    ax = fig.axes[0]
    flowjax.viz.plot_streamlines(smoke_flow, PLOT_PLANE, ax=ax, density=0.5)
    flowjax.viz.plot_arrows(smoke_flow, PLOT_PLANE, ax=ax)
    overlay = flowjax.viz.write_figure(fig, tmp_path / "overlay.png", dpi=SMOKE_DPI, palette=True)
    assert _is_png(overlay)
    with pytest.raises(ValueError, match="plane"):
        flowjax.viz.plot_arrows(smoke_flow, plane="xy")
    with pytest.raises(ValueError, match="log"):
        flowjax.viz.plot_slice(smoke_flow, PLOT_PLANE, "vorticity", log=True)


def test_plot_trajectories(tmp_path):
    # Five helical paths, made in NumPy (tracing is the streamline tests' business; the
    # plot only needs trajectories of shape (frames, n, 3)).
    s = np.linspace(0.0, 2.0, 21)[:, None]
    phase = np.linspace(0.0, 2 * np.pi, 5, endpoint=False)[None]
    angle = 3 * s + phase
    traj = np.stack([s - 1.5 + 0 * phase, 0.2 * np.cos(angle), 0.2 * np.sin(angle)], -1)
    target = np.stack([np.linspace(-2, 2, 10), np.zeros(10), np.zeros(10)], 1)
    # Each figure costs its drawing: one particle (shape (frames, 3)) with no targets in
    # the first, every other kind of targets and view in the others.
    for i, (paths, targets, view) in enumerate(
        [
            (traj[:, 0], None, "xy"),
            (traj, target, "xz"),
            (traj, [target, target + 1], "3d"),
            (traj, target[None], "yz"),
        ]
    ):
        fig = flowjax.viz.plot_trajectories(paths, targets, view=view, title=view)
        assert _is_png(flowjax.viz.write_figure(fig, tmp_path / f"traj{i}.png", dpi=SMOKE_DPI))
    with pytest.raises(ValueError, match="trajectories"):
        flowjax.viz.plot_trajectories(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="targets"):
        flowjax.viz.plot_trajectories(traj, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="view"):
        flowjax.viz.plot_trajectories(traj, view="top")


# ---------------------------------------------------------------------------------------
# Files.


def _small_figure():
    return flowjax.viz.plot_trajectories(np.zeros((2, 3)))


def test_write_figure_is_atomic(tmp_path, monkeypatch):
    fig = _small_figure()
    target = tmp_path / "fig.png"
    flowjax.viz.write_figure(fig, target)
    before = target.read_bytes()

    # A write that fails before the rename leaves the old file as it was, and no temporary.
    def broken_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(ValueError, match="fig.png"):
        flowjax.viz.write_figure(fig, target, dpi=50)
    monkeypatch.undo()
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig.png"]
    # Missing folders are created (at the smoke tests' resolution: the figure's own was
    # written above).
    assert _is_png(
        flowjax.viz.write_figure(fig, tmp_path / "a" / "b" / "fig.png", dpi=SMOKE_DPI), 1000
    )
    with pytest.raises(ValueError, match="suffix"):
        flowjax.viz.write_figure(fig, tmp_path / "fig.unknown")
    with pytest.raises(ValueError, match="fig"):
        flowjax.viz.write_figure("not a figure", tmp_path / "x.png")


def test_write_figure_into_a_folder_that_cannot_exist(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("a file, not a folder")
    with pytest.raises(ValueError, match="cannot write .*fig.png"):
        flowjax.viz.write_figure(_small_figure(), blocker / "sub" / "fig.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_write_figure_into_a_folder_that_cannot_be_written(tmp_path):
    # A folder no user can write into, root included (for whom permission bits are no
    # obstacle): a path whose folder is a regular file. The write fails with the path
    # named, and leaves the "folder" as it was, with no temporary file beside it.
    folder = tmp_path / "ro"
    folder.write_text("a file, not a folder")
    with pytest.raises(ValueError, match="cannot write .*fig.png"):
        flowjax.viz.write_figure(_small_figure(), folder / "fig.png")
    assert folder.read_text() == "a file, not a folder"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ro"]
    if os.name == "posix" and os.geteuid() != 0:
        # And, where permissions bind, a real folder without write permission.
        ro = tmp_path / "ro_dir"
        ro.mkdir()
        ro.chmod(0o500)
        try:
            with pytest.raises(ValueError, match="cannot write"):
                flowjax.viz.write_figure(_small_figure(), ro / "fig.png")
            assert list(ro.iterdir()) == []
        finally:
            ro.chmod(0o700)


def test_write_animation_gif(tmp_path):
    # Two figures (each costs its drawing) make an animation of two frames.
    frames = [
        flowjax.viz.plot_trajectories(np.array([[0.0, 0, 0], [np.cos(a), np.sin(a), 0]]))
        for a in (0.0, np.pi)
    ]
    path = flowjax.viz.write_animation(frames, tmp_path / "anim.gif", fps=5)
    movie = iio.imread(path, index=None)
    assert movie.shape[0] == 2
    # Arrays work too: float images in [0, 1] and uint8 greyscale.
    ramp = np.linspace(0, 1, 32 * 32).reshape(32, 32)
    path = flowjax.viz.write_animation(
        [np.stack([ramp] * 3, -1), (255 * ramp.T).astype(np.uint8)], tmp_path / "arrays.gif"
    )
    assert iio.imread(path, index=None).shape[:3] == (2, 32, 32)
    with pytest.raises(ValueError, match="same size"):
        flowjax.viz.write_animation([np.zeros((4, 4)), np.zeros((5, 4))], tmp_path / "x.gif")
    with pytest.raises(ValueError, match="empty"):
        flowjax.viz.write_animation([], tmp_path / "x.gif")
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        flowjax.viz.write_animation([np.zeros((4, 4))], tmp_path / "x.avi")
    with pytest.raises(ValueError, match="NaN"):
        flowjax.viz.write_animation([np.full((4, 4), np.nan)], tmp_path / "x.gif")
    assert not (tmp_path / "x.gif").exists()


@pytest.mark.skipif(
    importlib.util.find_spec("av") is not None
    or importlib.util.find_spec("imageio_ffmpeg") is not None,
    reason="a video plugin is installed",
)
def test_write_animation_mp4_without_a_plugin_says_so(tmp_path):
    with pytest.raises(ValueError, match="imageio-ffmpeg"):
        flowjax.viz.write_animation([np.zeros((4, 4))], tmp_path / "x.mp4")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_thesis_figures(tmp_path):
    from flowjax._viz._figures import make_thesis_figures

    paths = make_thesis_figures(tmp_path)
    assert [p.name for p in paths] == [
        "fig4_1_source.png",
        "fig4_2_sink.png",
        "fig4_3_vortex.png",
        "fig4_6_spline.png",
        "fig4_7_spline_view2.png",
        "fig4_8_two_splines.png",
    ]
    for p in paths:
        assert _is_png(p, min_size=10_000) and p.stat().st_size < 150_000, p
