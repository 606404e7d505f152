"""OpenEXR output, read back with the OpenEXR bindings themselves."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import OpenEXR
import pytest

import flowjax


def read(path, part=0):
    with OpenEXR.File(str(path), separate_channels=True) as f:
        chans = f.channels(part)
        return (
            {k: c.pixels.copy() for k, c in chans.items()},
            {k: c.type() for k, c in chans.items()},
            dict(f.header(part)),
            len(f.parts),
        )


def test_channels_pixel_types_and_values(tmp_path):
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 7, 5))
    path = flowjax.io.write_exr(
        tmp_path / "x.exr",
        {"vel.X": a, "speed": b},
        pixel_type={"vel.X": "half", "speed": "float"},
        header={"flowjax.time": 1.5, "flowjax.names": ("a", "b")},
    )
    px, types, head, parts = read(path)
    assert set(px) == {"vel.X", "speed"} and parts == 1
    assert types["vel.X"] == OpenEXR.HALF and types["speed"] == OpenEXR.FLOAT
    assert px["vel.X"].shape == (7, 5)
    np.testing.assert_array_equal(px["vel.X"], a.astype(np.float16))
    np.testing.assert_array_equal(px["speed"], b.astype(np.float32))
    assert head["flowjax.time"] == 1.5 and head["flowjax.names"] == ["a", "b"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporaries


def test_render_exr_and_png(tmp_path):
    cam = flowjax.render.Camera([0, -5, 0], [0, 0, 0], [0, 0, 1], fov=40, width=48, height=32)
    img = flowjax.render.splat_particles(
        cam, jnp.asarray([[0.0, 0, 0], [0.3, 1, 0.2]]), (0.2, 0.5, 1.0)
    )
    for pixel_type, want in (("half", OpenEXR.HALF), ("float", OpenEXR.FLOAT)):
        path = flowjax.io.write_render_exr(
            tmp_path / f"r_{pixel_type}.exr", img, pixel_type=pixel_type
        )
        px, types, head, _ = read(path)
        assert set(px) == {"R", "G", "B", "A", "Z"}
        assert all(types[c] == want for c in "RGBA") and types["Z"] == OpenEXR.FLOAT
        rgba = np.stack([px[c] for c in "RGBA"], -1).astype(np.float64)
        np.testing.assert_allclose(
            rgba, np.asarray(img.rgba), atol=1e-3 if want == OpenEXR.HALF else 0
        )
        np.testing.assert_array_equal(px["Z"], np.asarray(img.depth))
        assert head["dataWindow"][1].tolist() == [47, 31]  # width x height
        # One view, the default: Blender 4.2 then offers Z as Depth (tests/test_blender.py).
        assert head["multiView"] == ["main"]
    png = flowjax.io.write_png(tmp_path / "r.png", img)
    from PIL import Image

    im = np.asarray(Image.open(png))
    assert im.shape == (32, 48, 4) and im.dtype == np.uint8
    np.testing.assert_array_equal(im, img.to_srgb8())


def test_motion_vector_channels(tmp_path):
    cam = flowjax.render.Camera([0, -5, 0], [0, 0, 0], [0, 0, 1], fov=40, width=40, height=40)
    cur = jnp.asarray([[0.0, 0.0, 0.0]])
    # Compiled: eagerly, every operation of the projections is compiled on its own.
    motion_vectors = eqx.filter_jit(flowjax.render.motion_vectors)
    mv = motion_vectors(cam, cur, next=jnp.asarray([[0.1, 0.0, 0.0]]))
    img = flowjax.render.splat_particles(
        cam, cur, composite="depth", kernel="disc", opacity=1.0, radius=0.05, attributes=mv
    )
    names = ("forward.u", "forward.v", "backward.u", "backward.v")
    path = flowjax.io.write_render_exr(
        tmp_path / "m.exr", img, pixel_type="float", extra_channels=names
    )
    px, types, _, _ = read(path)
    assert set(names) <= set(px) and all(types[n] == OpenEXR.FLOAT for n in names)
    covered = np.asarray(img.rgba)[..., 3] > 0  # read in NumPy (eager indexing compiles)
    np.testing.assert_allclose(px["forward.u"][covered], np.asarray(mv)[0, 0], rtol=1e-6)
    assert np.all(px["forward.u"][~covered] == 0) and np.all(px["backward.u"] == 0)


@eqx.filter_jit
def _nodes(grid):
    # One program per grid (eagerly, each axis's arange, scale and shift, the mesh grid
    # and the stack are a program each).
    return grid.points()


def linear_field(grid, fn):
    pts = np.asarray(_nodes(grid))
    return flowjax.GridField(grid, jnp.asarray(fn(pts), jnp.float32))


def test_velocity_on_a_plane(tmp_path):
    # The lattice shape and the number of pixels (60) are the volume test's below, so
    # that both share their compiled programs (the box is a leaf: moving it never retraces).
    grid = flowjax.Grid([-1, -1, -1], [1, 1, 1], (3, 4, 5))
    # Trilinear interpolation reproduces a linear field exactly: v = (x, 2 y, z).
    field = linear_field(grid, lambda p: p * np.array([1.0, 2.0, 1.0]))
    plane = flowjax.viz.Plane(
        origin=[0, 0.25, 0], axes="xz", extent=(-0.45, 0.45, -0.7, 0.8), resolution=(6, 10)
    )
    (path,) = flowjax.io.write_velocity_exr(tmp_path / "v.exr", field, plane, t=0.5)
    px, types, head, _ = read(path)
    assert set(px) == {"vel.X", "vel.Y", "vel.Z", "speed", "div"}
    assert all(t == OpenEXR.FLOAT for t in types.values())
    assert px["vel.X"].shape == (10, 6)  # rows along r (z here), columns along s (x)
    s = np.linspace(-0.45, 0.45, 6)
    r = np.linspace(-0.7, 0.8, 10)[::-1]  # row 0 at the top: r = r_max
    np.testing.assert_allclose(px["vel.X"], np.broadcast_to(s, (10, 6)), atol=1e-6)
    np.testing.assert_allclose(px["vel.Y"], 0.5, atol=1e-6)
    np.testing.assert_allclose(px["vel.Z"], np.broadcast_to(r[:, None], (10, 6)), atol=1e-6)
    # 1 + 2 + 1. (The plane avoids the grid's nodes, where the autodiff derivative of
    # the trilinear interpolant is one-sided.)
    np.testing.assert_allclose(px["div"], 4.0, atol=1e-5)
    np.testing.assert_allclose(
        px["speed"], np.sqrt(px["vel.X"] ** 2 + 0.25 + px["vel.Z"] ** 2), rtol=1e-6
    )
    assert head["flowjax.time"] == 0.5
    (half,) = flowjax.io.write_velocity_exr(
        tmp_path / "h.exr", field, plane, pixel_type="half", divergence=False
    )
    px, types, _, _ = read(half)
    assert "div" not in px and types["vel.X"] == OpenEXR.HALF


def test_velocity_volume_multipart_and_slices(tmp_path):
    grid = flowjax.Grid([0, 0, 0], [1, 2, 3], (3, 4, 5))
    field = linear_field(grid, lambda p: np.stack([p[..., 1], -p[..., 0], p[..., 2] * 0], -1))
    (path,) = flowjax.io.write_velocity_exr(tmp_path / "vol.exr", field, grid)
    with OpenEXR.File(str(path), separate_channels=True) as f:
        assert [p.name() for p in f.parts] == [f"z{k:04d}" for k in range(5)]
    pts = np.asarray(_nodes(grid))
    for k in range(5):
        px, types, head, parts = read(path, k)
        assert parts == 5 and px["vel.X"].shape == (4, 3)  # rows along y, columns along x
        want = np.transpose(pts[:, :, k, 1])[::-1]  # vel.X = y, row 0 at y = upper
        np.testing.assert_allclose(px["vel.X"], want, atol=1e-6)
        np.testing.assert_allclose(px["div"], 0.0, atol=1e-5)
        assert head["flowjax.z_index"] == k
        assert head["flowjax.z"] == pytest.approx(0.75 * k)
        np.testing.assert_allclose(head["flowjax.upper"], [1, 2, 3])
        assert head["flowjax.shape"].tolist() == [3, 4, 5]
    files = flowjax.io.write_velocity_exr(tmp_path / "s.exr", field, grid, layout="slices")
    assert [p.name for p in files] == [f"s_z{k:04d}.exr" for k in range(5)]
    assert all(p.is_file() for p in files)


def test_bad_values_and_paths(tmp_path):
    with pytest.raises(ValueError, match="half-float range"):
        flowjax.io.write_exr(tmp_path / "a.exr", {"x": np.full((2, 2), 1e6)})
    with pytest.raises(ValueError, match="NaN"):
        flowjax.io.write_exr(tmp_path / "a.exr", {"x": np.full((2, 2), np.nan)})
    with pytest.raises(ValueError, match="pixel_type"):
        flowjax.io.write_exr(tmp_path / "a.exr", {"x": np.zeros((2, 2))}, pixel_type="double")
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    target = blocker / "sub" / "a.exr"
    with pytest.raises(ValueError, match=str(target)):
        flowjax.io.write_exr(target, {"x": np.zeros((2, 2))})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]
