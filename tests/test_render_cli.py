"""`flowjax render` writing EXR, USD, OBJ/PLY and caches from a scene's [output], and the
scene-file keys that ask for them (checked, and saved back exactly)."""

import json
import textwrap

import numpy as np
import OpenEXR
import pytest

import flowjax
import flowjax._app._cli as cli

WIND = np.array([0.5, 0.0, 0.2])
SEEDS = np.array([[0.0, 0.0, 0.0], [0.0, 0.4, 0.0], [0.3, 0.2, 0.1]])

SCENE = """\
schema_version = 1
name = "export"
[time]
dt = 0.1
n_steps = 3
[output]
render = ["exr", "motion_vectors", "velocity_exr", "usd", "obj", "ply", "cache"]
color = "id"
radius = 0.03
pixel_type = "float"
[output.camera]
position = [0.5, -4.0, 0.5]
target = [0.5, 0.0, 0.0]
width = 48
height = 32
fov = 40
[output.velocity]
plane = { origin = [0, 0, 0], axes = "xz", extent = [-1, 1, -1, 1], resolution = [8, 4] }
[output.usd]
file = "anim.usda"
[[output.meshes]]
name = "tet"
file = "tet.obj"
[[primitives]]
name = "wind"
kind = "uniform"
velocity = [0.5, 0.0, 0.2]
[[targets]]
kind = "path"
name = "line"
path = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.2]]
times = [0.0, 0.3]
seeds = [[0.0, 0.0, 0.0], [0.0, 0.4, 0.0], [0.3, 0.2, 0.1]]
"""

# Large enough that the rasterizer's window (a power of two of pixels holding the largest
# face) is the same in every frame: one compiled program draws all four.
TET_V = np.array([[1.0, 0, 0], [1.3, 0, 0], [1.0, 0.3, 0], [1.0, 0, 0.3]])
TET_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def write_scene(folder, text=SCENE):
    folder.mkdir(parents=True, exist_ok=True)
    flowjax.io.write_mesh(flowjax.Mesh(TET_V, TET_F), folder / "tet.obj")
    path = folder / "s.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scene")
    out = folder / "out"
    code = cli.main(["render", str(write_scene(folder)), "--out", str(out)])
    assert code == 0
    return out


def test_every_output_is_written(rendered):
    out = rendered
    for k in range(4):
        for name in (
            f"renders/frame_{k:04d}.exr",
            f"renders/frame_{k:04d}.png",
            f"motion/frame_{k:04d}.exr",
            f"velocity/velocity_{k:04d}.exr",
            f"meshes/tet/tet_{k:04d}.obj",
            f"meshes/tet/tet_{k:04d}.ply",
            f"particles/particles_{k:04d}.ply",
        ):
            assert (out / name).is_file(), name
    assert (out / "anim.usda").is_file() and (out / "particles.npz").is_file()
    summary = json.loads((out / "render.json").read_text())
    assert summary["meshes"] == ["tet"] and "usd" in summary["outputs"]
    assert not list(out.rglob(".*"))  # no temporary files left


def test_meshes_and_cache_follow_the_analytic_flow(rendered):
    times = 0.1 * np.arange(4)
    for k, t in enumerate(times):
        for fmt in ("obj", "ply"):
            m = flowjax.io.load_mesh(rendered / "meshes" / "tet" / f"tet_{k:04d}.{fmt}")
            np.testing.assert_allclose(np.asarray(m.vertices), TET_V + WIND * t, atol=1e-6)
            np.testing.assert_array_equal(np.asarray(m.faces), TET_F)
    cache = flowjax.io.load_particle_cache(rendered / "particles.npz")
    assert cache.num_frames == 4 and cache.fps == pytest.approx(10.0)
    np.testing.assert_allclose(cache.times, times, atol=1e-12)
    np.testing.assert_allclose(cache.positions, SEEDS + WIND * times[:, None, None], atol=1e-6)
    np.testing.assert_allclose(cache.velocities, np.broadcast_to(WIND, (4, 3, 3)), atol=1e-6)
    assert cache.ids.tolist() == [[0, 1, 2]] * 4 and cache.alive.all()
    import trimesh

    cloud = trimesh.load(rendered / "particles" / "particles_0002.ply")
    np.testing.assert_allclose(np.asarray(cloud.vertices), SEEDS + WIND * 0.2, atol=1e-6)


def test_usd_and_exr_outputs(rendered):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(rendered / "anim.usda"))
    assert stage.GetTimeCodesPerSecond() == pytest.approx(10.0)
    pts = UsdGeom.Points(stage.GetPrimAtPath("/World/particles"))
    np.testing.assert_allclose(
        np.asarray(pts.GetPointsAttr().Get(Usd.TimeCode(3))), SEEDS + WIND * 0.2, atol=1e-6
    )
    np.testing.assert_allclose(np.asarray(pts.GetWidthsAttr().Get(Usd.TimeCode(3))), 0.06)
    assert stage.GetPrimAtPath("/World/meshes/tet").IsValid()
    assert stage.GetPrimAtPath("/World/camera").IsValid()
    with OpenEXR.File(str(rendered / "renders" / "frame_0001.exr"), separate_channels=True) as f:
        ch = f.channels()
        assert set(ch) == {"R", "G", "B", "A", "Z"}
        assert ch["R"].type() == OpenEXR.FLOAT  # pixel_type = "float"
        assert ch["A"].pixels.shape == (32, 48) and ch["A"].pixels.max() > 0
        assert f.header()["flowjax.frame"] == 1
    with OpenEXR.File(str(rendered / "motion" / "frame_0001.exr"), separate_channels=True) as f:
        ch = f.channels()
        assert {"forward.u", "forward.v", "backward.u", "backward.v"} <= set(ch)
        # The wind moves the particles right and up on screen (the mesh, which carries no
        # motion vectors, only hides them).
        moving = ch["forward.u"].pixels != 0
        assert moving.sum() >= 3 and np.all(ch["A"].pixels[moving] > 0)
        assert np.all(ch["forward.u"].pixels[moving] > 0)
        assert np.all(ch["forward.v"].pixels[moving] > 0)
        assert np.all(ch["backward.u"].pixels[moving] < 0)
        # Blender's vector pass, as Cycles writes it (a Cycles render of a cube moving
        # right and up gave X, Y, Z, W all negative): X, Y = previous - current, Z, W =
        # current - next, in pixels with y up.
        assert np.all(ch["Vector.X"].pixels[moving] < 0)
        assert np.all(ch["Vector.Y"].pixels[moving] < 0)
        assert np.all(ch["Vector.Z"].pixels[moving] < 0)
        assert np.all(ch["Vector.W"].pixels[moving] < 0)
        np.testing.assert_array_equal(ch["Vector.X"].pixels, ch["backward.u"].pixels)
        np.testing.assert_array_equal(ch["Vector.W"].pixels, -ch["forward.v"].pixels)
    with OpenEXR.File(
        str(rendered / "velocity" / "velocity_0000.exr"), separate_channels=True
    ) as f:
        np.testing.assert_allclose(f.channels()["vel.X"].pixels, 0.5)


def test_what_overrides_the_scene(tmp_path):
    out = tmp_path / "out"
    assert (
        cli.main(["render", str(write_scene(tmp_path)), "--out", str(out), "--what", "cache"]) == 0
    )
    assert sorted(p.name for p in out.iterdir()) == ["particles.npz", "render.json"]


def test_unwritable_output_path_is_named_and_nothing_is_written(tmp_path, capsys):
    scene = write_scene(tmp_path / "scene")
    blocker = tmp_path / "blocker"
    blocker.write_text("a regular file")
    out = blocker / "out"
    assert cli.main(["render", str(scene), "--out", str(out)]) == 1
    assert str(out) in capsys.readouterr().err
    assert blocker.read_text() == "a regular file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocker", "scene"]


def test_velocity_exr_needs_a_plane_or_grid(tmp_path, capsys):
    text = SCENE.replace(
        '[output.velocity]\nplane = { origin = [0, 0, 0], axes = "xz", extent = [-1, 1, -1, 1], '
        "resolution = [8, 4] }\n",
        "",
    )
    scene = write_scene(tmp_path, text)
    assert cli.main(["render", str(scene), "--out", str(tmp_path / "o")]) == 1
    assert "output.velocity: missing" in capsys.readouterr().err
    text = text.replace('"velocity_exr", ', "")
    scene = write_scene(tmp_path, text)
    assert (
        cli.main(["render", str(scene), "--out", str(tmp_path / "o"), "--what", "velocity_exr"])
        == 1
    )
    assert "output.velocity" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_new_output_keys_round_trip(tmp_path):
    a = write_scene(tmp_path / "a")
    s1 = flowjax.load_scene(a)
    o = s1.output
    assert o.render == ("exr", "motion_vectors", "velocity_exr", "usd", "obj", "ply", "cache")
    assert o.camera.position == (0.5, -4.0, 0.5) and o.camera.width == 48
    assert o.color == "id" and o.radius == 0.03 and o.pixel_type == "float"
    assert o.velocity.plane[2] == (-1.0, 1.0, -1.0, 1.0) and o.velocity.plane[3] == (8, 4)
    assert o.usd.file == "anim.usda" and o.usd.up_axis == "Z"
    assert o.meshes[0].name == "tet" and o.meshes[0].file == (tmp_path / "a" / "tet.obj").resolve()
    cam = o.camera.to_camera()
    assert isinstance(cam, flowjax.render.Camera) and cam.height == 32
    # Saved elsewhere, the mesh path is rewritten and everything reads back equal.
    b = tmp_path / "b" / "deeper" / "s.toml"
    flowjax.save_scene(s1, b)
    s2 = flowjax.load_scene(b)
    assert s2.output == s1.output
    assert "../../a/tet.obj" in b.read_text()
    # A top-level [camera] and the other tables, and a grid.
    text = (
        SCENE.replace("[output.camera]", "[camera]")
        .replace(
            'plane = { origin = [0, 0, 0], axes = "xz", extent = [-1, 1, -1, 1], '
            "resolution = [8, 4] }",
            'grid = { lower = [0, 0, 0], upper = [1, 1, 1], shape = [3, 3, 3] }\nlayout = "slices"',
        )
        .replace(
            '[output.usd]\nfile = "anim.usda"',
            '[output.usd]\nfile = "anim.usdc"\nup_axis = "Y"\nmeters_per_unit = 0.01\n'
            "start_frame = 0",
        )
    )
    # [camera] must come after [output]'s own tables in TOML; move it to the end.
    head, cam_block = text.split("[camera]\n", 1)
    cam_lines, rest = cam_block.split("[output.velocity]", 1)
    text = head + "[output.velocity]" + rest + "[camera]\n" + cam_lines
    c = write_scene(tmp_path / "c", text)
    s3 = flowjax.load_scene(c)
    assert s3.output.camera == s1.output.camera
    assert s3.output.velocity.grid == ((0, 0, 0), (1, 1, 1), (3, 3, 3))
    assert s3.output.usd == flowjax._app._scene._output.UsdSettings("anim.usdc", "Y", 0.01, 0)
    d = tmp_path / "d" / "s.toml"
    flowjax.save_scene(s3, d)
    assert flowjax.load_scene(d).output == s3.output


@pytest.mark.parametrize(
    "old,new,message",
    [
        (
            "fov = 40\n",
            'fov = "wide"\n',
            'output.camera.fov: expected a positive number, got "wide"',
        ),
        ("width = 48\n", "widht = 48\n", 'output.camera.widht: unknown key; did you mean "width"?'),
        ("fov = 40\n", "fov = 200\n", "output.camera.fov: expected a vertical field of view"),
        ("position = [0.5, -4.0, 0.5]\n", "", "output.camera.position: missing (required)"),
        (
            "target = [0.5, 0.0, 0.0]\n",
            "target = [0.5, 0.0]\n",
            "output.camera.target: expected a vector [x, y, z]",
        ),
        (
            "target = [0.5, 0.0, 0.0]\n",
            "target = [0.5, 0.0, 0.0]\nup = [0, 4, -0.5]\n",
            "output.camera: `up`",
        ),
        ("width = 48\n", "width = 48\nnear = 5\nfar = 1\n", "output.camera.far: expected far"),
        ('color = "id"', 'color = "rainbow"', 'output.color: expected one of "speed", "age"'),
        ("radius = 0.03", "radius = -1", "output.radius: expected a positive number"),
        ('"cache"]', '"caches"]', "output.render[6]: expected one of"),
        ('axes = "xz"', 'axes = "xw"', "output.velocity.plane.axes: expected one of"),
        (
            "[output.velocity]\n",
            "[output.velocity]\ngrid = { lower = [0, 0, 0], upper = [1, 1, 1],"
            " shape = [3, 3, 3] }\n",
            "output.velocity: expected exactly one of `plane` and `grid`",
        ),
        ('file = "anim.usda"', 'file = "anim.abc"', "output.usd.file: expected a file name"),
        (
            'file = "anim.usda"',
            'file = "anim.usda"\nup_axis = "X"',
            'output.usd.up_axis: expected one of "Z", "Y"',
        ),
        ('file = "tet.obj"', 'file = "missing.obj"', "output.meshes[0].file: no such file"),
        ('name = "tet"', 'name = "t t"', "output.meshes[0].name: expected a name"),
    ],
)
def test_output_key_errors_name_file_and_key(tmp_path, old, new, message):
    assert old in SCENE
    path = write_scene(tmp_path, SCENE.replace(old, new, 1))
    with pytest.raises(flowjax.SceneError) as e:
        flowjax.load_scene(path)
    assert f"{path}:{message}" in str(e.value), str(e.value)


def test_both_camera_tables_is_an_error(tmp_path):
    text = SCENE + textwrap.dedent("""
        [camera]
        position = [0, -1, 0]
        target = [0, 0, 0]
        """)
    path = write_scene(tmp_path, text)
    with pytest.raises(flowjax.SceneError, match=r"s.toml:camera: expected one of \[camera\]"):
        flowjax.load_scene(path)


def test_cli_outputs_match_the_scene_format():
    from flowjax._app._scene._scene import RENDER

    parser = cli.build_parser()
    (sub,) = [a for a in parser._actions if a.dest == "command"]
    (what,) = [a for a in sub.choices["render"]._actions if a.dest == "what"]
    assert tuple(what.choices) == RENDER
