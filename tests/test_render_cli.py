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
    # Frames 1 to 4, as Blender, Houdini and Nuke number them and as the USD's time codes.
    for n in range(1, 5):
        for name in (
            f"renders/frame_{n:04d}.exr",
            f"renders/frame_{n:04d}.png",
            f"motion/frame_{n:04d}.exr",
            f"velocity/velocity_{n:04d}.exr",
            f"meshes/tet/tet_{n:04d}.obj",
            f"meshes/tet/tet_{n:04d}.ply",
            f"particles/particles_{n:04d}.ply",
        ):
            assert (out / name).is_file(), name
    assert not list(out.rglob("*_0000.*")) and not list(out.rglob("*_0005.*"))
    assert (out / "anim.usda").is_file() and (out / "particles.npz").is_file()
    summary = json.loads((out / "render.json").read_text())
    assert summary["meshes"] == ["tet"] and "usd" in summary["outputs"]
    assert summary["start_frame"] == 1 and summary["end_frame"] == 4
    assert summary["nothing_to_write"] == {}
    assert summary["fps"] == pytest.approx(10.0) and summary["resolution"] == [48, 32]
    # The stage's units, for the Blender helper (Blender 4.2 ignores metersPerUnit).
    assert summary["usd"] == {"meters_per_unit": 1.0, "up_axis": "Z"}
    # The Blender import script, a copy of the packaged one (tests/test_blender.py runs it).
    from flowjax._app._blender import HELPER

    assert (out / "blender_import.py").read_bytes() == HELPER.read_bytes()
    assert str(out / "blender_import.py") in summary["files"]
    assert not list(out.rglob(".*"))  # no temporary files left


def test_meshes_and_cache_follow_the_analytic_flow(rendered):
    times = 0.1 * np.arange(4)
    for k, t in enumerate(times):
        for fmt in ("obj", "ply"):
            m = flowjax.io.load_mesh(rendered / "meshes" / "tet" / f"tet_{k + 1:04d}.{fmt}")
            np.testing.assert_allclose(np.asarray(m.vertices), TET_V + WIND * t, atol=1e-6)
            np.testing.assert_array_equal(np.asarray(m.faces), TET_F)
    cache = flowjax.io.load_particle_cache(rendered / "particles.npz")
    assert cache.num_frames == 4 and cache.fps == pytest.approx(10.0)
    np.testing.assert_allclose(cache.times, times, atol=1e-12)
    np.testing.assert_allclose(cache.positions, SEEDS + WIND * times[:, None, None], atol=1e-6)
    np.testing.assert_allclose(cache.velocities, np.broadcast_to(WIND, (4, 3, 3)), atol=1e-6)
    assert cache.ids.tolist() == [[0, 1, 2]] * 4 and cache.alive.all()
    import trimesh

    cloud = trimesh.load(rendered / "particles" / "particles_0003.ply")
    np.testing.assert_allclose(np.asarray(cloud.vertices), SEEDS + WIND * 0.2, atol=1e-6)


def test_particle_ply_carries_ids_blender_keeps(rendered):
    # Parsed with plain Python: Blender 4.2's PLY importer drops a property named `id`
    # (a name its meshes reserve), whatever its type, and keeps every other numeric
    # property as a float attribute; `particle_id` carries the ids there, `id` elsewhere.
    data = (rendered / "particles" / "particles_0003.ply").read_bytes()
    head, body = data.split(b"end_header\n", 1)
    lines = head.decode("ascii").splitlines()
    assert any(line.startswith("comment") and "Z up" in line for line in lines)
    props = [tuple(line.split()[1:]) for line in lines if line.startswith("property")]
    assert props == [
        ("float", "x"),
        ("float", "y"),
        ("float", "z"),
        ("float", "vx"),
        ("float", "vy"),
        ("float", "vz"),
        ("int", "id"),
        ("int", "particle_id"),
    ]
    rows = np.frombuffer(body, [(name, "<f4" if t == "float" else "<i4") for t, name in props])
    assert rows["id"].tolist() == rows["particle_id"].tolist() == [0, 1, 2]
    np.testing.assert_allclose(rows["vx"], WIND[0], atol=1e-6)


def test_library_sequences_number_from_one(tmp_path):
    # As flowjax render numbers its sequences (and the USD's time codes) by default.
    names = [
        p.name
        for p in flowjax.io.write_point_cloud_sequence(tmp_path, np.stack([SEEDS, 2 * SEEDS]))
    ]
    assert names == ["particles_0001.ply", "particles_0002.ply"]
    with pytest.warns(DeprecationWarning, match="`start_frame`"):
        old = flowjax.io.write_point_cloud_sequence(tmp_path, SEEDS[None], start=0)
    assert [p.name for p in old] == ["particles_0000.ply"]
    tet = flowjax.Mesh(TET_V, TET_F)
    for call in (
        lambda: flowjax.io.write_point_cloud_sequence(tmp_path, SEEDS[None], start_frame=-1),
        lambda: flowjax.io.write_mesh_sequence([tet], None, tmp_path, start_frame=-1),
        lambda: flowjax.io.write_mesh_sequence([tet], None, tmp_path, start_frame=1.0),
    ):
        with pytest.raises(ValueError, match="`start_frame` must be an integer >= 0"):
            call()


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
    assert stage.GetStartTimeCode() == 1 and stage.GetEndTimeCode() == 4
    # Frame 2 of every sequence is time code 2 (t = 0.1).
    with OpenEXR.File(str(rendered / "renders" / "frame_0002.exr"), separate_channels=True) as f:
        ch = f.channels()
        assert set(ch) == {"R", "G", "B", "A", "Z"}
        assert ch["R"].type() == OpenEXR.FLOAT  # pixel_type = "float"
        assert ch["A"].pixels.shape == (32, 48) and ch["A"].pixels.max() > 0
        assert f.header()["flowjax.frame"] == 2
        assert f.header()["flowjax.time"] == pytest.approx(0.1)
    with OpenEXR.File(str(rendered / "motion" / "frame_0002.exr"), separate_channels=True) as f:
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
        str(rendered / "velocity" / "velocity_0001.exr"), separate_channels=True
    ) as f:
        np.testing.assert_allclose(f.channels()["vel.X"].pixels, 0.5)


def test_what_overrides_the_scene(tmp_path):
    out = tmp_path / "out"
    assert (
        cli.main(["render", str(write_scene(tmp_path)), "--out", str(out), "--what", "cache"]) == 0
    )
    assert sorted(p.name for p in out.iterdir()) == ["particles.npz", "render.json"]


def test_start_frame_numbers_every_sequence_and_the_usd(tmp_path, capsys):
    from pxr import Usd

    text = SCENE.replace('pixel_type = "float"\n', 'pixel_type = "float"\nstart_frame = 7\n')
    scene = write_scene(tmp_path, text)
    out = tmp_path / "out"
    what = ["--what", "obj", "ply", "usd"]
    assert cli.main(["render", str(scene), "--out", str(out), *what]) == 0
    names = sorted(p.name for p in (out / "meshes" / "tet").iterdir())
    assert names == [f"tet_{n:04d}.{f}" for n in range(7, 11) for f in ("obj", "ply")]
    assert sorted(p.name for p in (out / "particles").iterdir()) == [
        f"particles_{n:04d}.ply" for n in range(7, 11)
    ]
    stage = Usd.Stage.Open(str(out / "anim.usda"))
    assert stage.GetStartTimeCode() == 7 and stage.GetEndTimeCode() == 10
    summary = json.loads((out / "render.json").read_text())
    assert summary["start_frame"] == 7 and summary["end_frame"] == 10
    # --start-frame overrides the scene's.
    out0 = tmp_path / "out0"
    assert (
        cli.main(["render", str(scene), "--out", str(out0), "--what", "ply", "--start-frame", "0"])
        == 0
    )
    assert sorted(p.name for p in (out0 / "particles").iterdir()) == [
        f"particles_{n:04d}.ply" for n in range(4)
    ]
    assert json.loads((out0 / "render.json").read_text())["start_frame"] == 0
    capsys.readouterr()
    assert (
        cli.main(["render", str(scene), "--out", str(tmp_path / "o"), "--start-frame", "-1"]) == 2
    )
    assert "--start-frame must be an integer >= 0, got -1" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_usd_start_frame_is_read_as_the_output_start_frame(tmp_path):
    def load(extra_output, extra_usd):
        text = SCENE.replace('pixel_type = "float"\n', f'pixel_type = "float"\n{extra_output}')
        text = text.replace('file = "anim.usda"\n', f'file = "anim.usda"\n{extra_usd}')
        return flowjax.load_scene(write_scene(tmp_path, text))

    assert load("", "").output.start_frame == 1
    assert load("start_frame = 3\n", "").output.start_frame == 3
    with pytest.warns(DeprecationWarning, match="output.usd.start_frame is now output.start_frame"):
        assert load("", "start_frame = 0\n").output.start_frame == 0
    with pytest.warns(DeprecationWarning):
        assert load("start_frame = 4\n", "start_frame = 4\n").output.start_frame == 4
    with pytest.raises(flowjax.SceneError) as e:
        load("start_frame = 1\n", "start_frame = 0\n")
    (problem,) = e.value.problems
    assert "output.usd.start_frame: expected the value of output.start_frame (1), got 0" in problem


def test_an_output_with_nothing_to_write_is_reported(tmp_path, capsys):
    # No [[output.meshes]]: `obj` writes nothing, says so, and render.json says what was
    # written and what was not, and why.
    text = SCENE.replace('[[output.meshes]]\nname = "tet"\nfile = "tet.obj"\n', "")
    scene = write_scene(tmp_path, text)
    out = tmp_path / "out"
    assert cli.main(["render", str(scene), "--out", str(out), "--what", "obj", "cache"]) == 0
    err = capsys.readouterr().err
    assert "render: obj: nothing written: the scene has no [[output.meshes]]" in err
    assert sorted(p.name for p in out.iterdir()) == ["particles.npz", "render.json"]
    summary = json.loads((out / "render.json").read_text())
    assert summary["outputs"] == ["cache"]
    assert summary["nothing_to_write"] == {"obj": "the scene has no [[output.meshes]]"}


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
            '[output.usd]\nfile = "anim.usdc"\nup_axis = "Y"\nmeters_per_unit = 0.01',
        )
        .replace('pixel_type = "float"\n', 'pixel_type = "float"\nstart_frame = 0\n')
        .replace('file = "tet.obj"\n', 'file = "tet.obj"\nup = "z"\n')
    )
    # [camera] must come after [output]'s own tables in TOML; move it to the end.
    head, cam_block = text.split("[camera]\n", 1)
    cam_lines, rest = cam_block.split("[output.velocity]", 1)
    text = head + "[output.velocity]" + rest + "[camera]\n" + cam_lines
    c = write_scene(tmp_path / "c", text)
    s3 = flowjax.load_scene(c)
    assert s3.output.camera == s1.output.camera
    assert s3.output.velocity.grid == ((0, 0, 0), (1, 1, 1), (3, 3, 3))
    assert s3.output.usd == flowjax._app._scene._output.UsdSettings("anim.usdc", "Y", 0.01)
    assert s3.output.start_frame == 0 and s1.output.start_frame == 1
    assert s3.output.meshes[0].up == "z" and s1.output.meshes[0].up is None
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
        (
            'file = "tet.obj"',
            'file = "tet.obj"\nup = "Y"',
            'output.meshes[0].up: expected one of "y", "z", got "Y"',
        ),
        (
            'pixel_type = "float"',
            'pixel_type = "float"\nstart_frame = -1',
            "output.start_frame: expected an integer >= 0, got -1",
        ),
        (
            'pixel_type = "float"',
            'pixel_type = "float"\nstart_frame = 1.5',
            "output.start_frame: expected an integer >= 0, got 1.5",
        ),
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


def test_the_blender_script_needs_only_bpy_and_the_standard_library():
    # It runs in Blender's own Python, which has no JAX, NumPy or flowjax.
    import ast
    import sys

    from flowjax._app._blender import HELPER

    tree = ast.parse(HELPER.read_text())
    modules = {
        a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names
    }
    modules |= {
        n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module
    }
    assert not any(isinstance(n, ast.ImportFrom) and n.level for n in ast.walk(tree))
    assert modules - set(sys.stdlib_module_names) == {"bpy"}
    (info,) = [
        n.value
        for n in tree.body
        if isinstance(n, ast.Assign) and getattr(n.targets[0], "id", None) == "bl_info"
    ]
    assert ast.literal_eval(info)["blender"] == (4, 2, 0)


def _frame_files(folder):
    from flowjax._app._cli._merge import FRAME_FOLDERS

    return {
        p.relative_to(folder): p.read_bytes()
        for name in FRAME_FOLDERS
        for p in sorted((folder / name).rglob("*"))
        if p.is_file()
    }


def _usd_samples(path):
    # Every attribute's default value and time samples, by path (values as NumPy arrays).
    from pxr import Usd

    stage = Usd.Stage.Open(str(path))
    out = {}
    for prim in stage.Traverse():
        for attr in prim.GetAttributes():
            times = attr.GetTimeSamples()
            values = [np.asarray(attr.Get(t)) for t in times] if times else [attr.Get()]
            out[str(attr.GetPath())] = (list(times), values)
    return out, (stage.GetStartTimeCode(), stage.GetEndTimeCode())


def _assert_same_render(whole, joined, usd="anim.usda"):
    # A render farm's shares, joined, are the whole run: every frame's files byte for byte,
    # the particle cache array for array and the USD stage sample for sample.
    assert _frame_files(joined) == _frame_files(whole)
    with np.load(whole / "particles.npz") as a, np.load(joined / "particles.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    (want, want_range), (got, got_range) = (_usd_samples(f / usd) for f in (whole, joined))
    assert got_range == want_range and sorted(got) == sorted(want)
    for path, (times, values) in want.items():
        assert got[path][0] == times, path
        for u, v in zip(got[path][1], values):
            np.testing.assert_array_equal(u, v, err_msg=path)
    summary = json.loads((joined / "render.json").read_text())
    assert summary["frame_range"] == json.loads((whole / "render.json").read_text())["frame_range"]


def test_frame_ranges_join_into_the_whole_run(rendered, tmp_path, capsys):
    # Frames 0-3 as two farm jobs, --frames 0:2 and --frames 2:4, then --merge.
    scene = rendered.parent / "s.toml"
    shares = []
    for a, b in ((2, 4), (0, 2)):  # in any order
        share = tmp_path / f"share_{a}"
        assert cli.main(["render", str(scene), "--out", str(share), "--frames", f"{a}:{b}"]) == 0
        got = {p.name for p in (share / "renders").glob("*.exr")}
        assert got == {f"frame_{n:04d}.exr" for n in range(a + 1, b + 1)}
        with np.load(share / "particles.npz") as cache:  # the share's frames only
            assert cache["positions"].shape[0] == b - a
        shares.append(str(share))
    joined = tmp_path / "joined"
    assert cli.main(["render", "--merge", *shares, "--out", str(joined)]) == 0
    _assert_same_render(rendered, joined)
    # Overlapping shares, a range backwards and one past the animation are refused.
    bad = tmp_path / "bad"
    assert cli.main(["render", "--merge", shares[0], shares[0], "--out", str(bad)]) == 1
    assert "overlaps" in capsys.readouterr().err
    for frames in ("3:2", "2:9", "a:b"):
        assert cli.main(["render", str(scene), "--out", str(bad), "--frames", frames]) == 2
        assert "--frames" in capsys.readouterr().err
    assert not bad.exists()


# With the slow checks: the default suite joins the shares of a scene with a fixed camera
# and no emitter (test_frame_ranges_join_into_the_whole_run).
@pytest.mark.slow
def test_frame_ranges_of_an_emitter_and_turbulence_join_into_the_whole_run(tmp_path):
    # Emitted particles and a vortex population are simulated from the start by every
    # share (the same seeds, the same state at its first frame), and the camera frames
    # the whole animation, so the shares' files are the whole run's.
    camera = "[output.camera]\nposition = [0.5, -4.0, 0.5]\ntarget = [0.5, 0.0, 0.0]\n"
    camera += "width = 48\nheight = 32\nfov = 40\n"
    assert camera in SCENE
    text = SCENE.replace(camera, "")  # the camera that frames the whole animation
    text = text.replace("n_steps = 3", "n_steps = 5")
    text += textwrap.dedent(
        """
        [[primitives]]
        name = "eddies"
        kind = "turbulence"
        seed = 3
        capacity = 64
        weight = 0.5
        [[primitives.sources]]
        region = { kind = "sphere", center = [0.3, 0.1, 0.0], radius = 0.3 }
        rate = 40.0
        lifetime = 1.0
        radius = 0.2
        strength = 2.0
        [[emitters]]
        kind = "disc"
        center = [0.0, 0.0, 0.0]
        normal = [1.0, 0.0, 0.0]
        radius = 0.1
        rate = 30.0
        lifetime = 2.0
        """
    )
    text = text.replace("[output]\n", "[output]\ncapacity = 64\n", 1)
    scene = write_scene(tmp_path / "scene", text)
    whole = tmp_path / "whole"
    assert cli.main(["render", str(scene), "--out", str(whole)]) == 0
    shares = []
    for a, b in ((0, 2), (2, 5), (5, 6)):
        share = tmp_path / f"share_{a}"
        assert cli.main(["render", str(scene), "--out", str(share), "--frames", f"{a}:{b}"]) == 0
        shares.append(str(share))
    joined = tmp_path / "joined"
    assert cli.main(["render", "--merge", *shares, "--out", str(joined)]) == 0
    _assert_same_render(whole, joined)


@pytest.mark.slow
def test_the_demo_scene_split_into_frame_ranges_is_the_whole_run(tmp_path):
    # The built-in hose (`flowjax demo`'s scene, with its nozzle's stream), frames 0-100 as
    # two farm jobs: its particle point clouds, USD and cache (the pictures of a frame are
    # checked by the tests above; 101 of them would cost a minute here).
    from flowjax._app._scene import example_scene

    scene = str(example_scene("hose"))
    what = ["--what", "ply", "usd", "cache"]
    whole = tmp_path / "whole"
    assert cli.main(["render", scene, "--out", str(whole), *what]) == 0
    shares = [str(tmp_path / "a"), str(tmp_path / "b")]
    for share, frames in zip(shares, ("0:40", "40:101")):
        assert cli.main(["render", scene, "--out", share, "--frames", frames, *what]) == 0
    joined = tmp_path / "joined"
    assert cli.main(["render", "--merge", *shares, "--out", str(joined)]) == 0
    assert len(list((joined / "particles").glob("particles_*.ply"))) == 101
    _assert_same_render(whole, joined, usd="scene.usdc")
