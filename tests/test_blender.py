"""Blender (4.2 and 4.5 LTS) and OpenImageIO read what `flowjax render` writes: the
contract of the Blender import helper (`blender_import.py` in every render folder) and of
the EXR files.

One small scene (a mesh carried by the flow, seeds, an emitter, a camera, a velocity plane
and motion vectors; five frames of 48 x 32 pixels) is rendered once with `flowjax render`.
Then tests/blender_check.py runs in a Python with `bpy` (Blender as a Python module),
OpenImageIO and NumPy: it imports the folder with the helper found there and reports, as
JSON, what Blender and OpenImageIO read. Every value is compared here with what flowjax
wrote, read back by flowjax's own readers or by usd-core and the OpenEXR bindings: the
particle cache, the USD file, the EXR files and `render.json`. Frame numbers come from
`render.json` and the files (the USD file's first time code, the sequences' first
number), never from a fixed `_0000`. A second render of the scene, USD only at
`metersPerUnit = 0.01`, is imported with the helper and with Blender's USD importer
alone: the helper puts it at its size in metres in every Blender version, the importer
alone does in 4.5 but not in 4.2 (the test knows which from `bpy.app.version`).

That Python is `$FLOWJAX_BLENDER_PYTHON` (CI makes one: `.ci/run`). Without it the tests
skip, saying so, unless `FLOWJAX_REQUIRE_BLENDER=1`, where they fail. The check also
renders one Cycles frame of the imported scene, the picture of the export tutorial; with
`FLOWJAX_UPDATE_DOCS_IMAGES=1` it is copied to docs/images/blender_import.png.
"""

import base64
import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

import flowjax
import flowjax._app._cli as cli

from .test_render_cli import TET_F, TET_V

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
CHECK = Path(__file__).with_name("blender_check.py")
DOCS_PICTURE = ROOT / "docs" / "images" / "blender_import.png"

# The scene's flow: a wind and a cored vortex (tests/test_vdb_readers.py writes it too).
WIND_AND_SWIRL = """\
[[primitives]]
name = "wind"
kind = "uniform"
velocity = [0.5, 0.0, 0.2]
[[primitives]]
name = "swirl"
kind = "line_vortex"
position = [0.0, 0.0, 0.0]
axis = [0.0, 0.0, 1.0]
strength = 0.5
core_radius = 0.3
"""
SCENE = (
    """\
schema_version = 1
name = "blender-round-trip"
[time]
fps = 12.5
n_steps = 4
[output]
render = ["exr", "motion_vectors", "velocity_exr", "usd", "obj", "ply", "cache"]
color = "id"
radius = 0.03
capacity = 160
[output.camera]
position = [0.6, -1.7, 0.75]
target = [0.6, 0.05, 0.1]
width = 48
height = 32
fov = 40
[output.velocity]
plane = { origin = [0, 0, 0], axes = "xz", extent = [-1, 1, -1, 1], resolution = [8, 4] }
[output.usd]
file = "anim.usdc"
[[output.meshes]]
name = "tet"
file = "tet.obj"
"""
    + WIND_AND_SWIRL
    + """[[targets]]
kind = "path"
name = "line"
path = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.2]]
times = [0.0, 0.3]
seeds = [[0.0, 0.0, 0.0], [0.0, 0.4, 0.0], [0.3, 0.2, 0.1]]
[[emitters]]
kind = "disc"
center = [0.0, 0.0, 0.0]
normal = [0.0, 0.0, 1.0]
radius = 0.3
rate = 300.0
lifetime = 0.3
"""
)
CAMERA_POSITION = np.array([0.6, -1.7, 0.75])
CAMERA_TARGET = np.array([0.6, 0.05, 0.1])
# The second render's units: one scene unit is a centimetre.
CM = 0.01
SCENE_CM = SCENE.replace('file = "anim.usdc"\n', f'file = "anim.usdc"\nmeters_per_unit = {CM}\n')
# The Blender versions whose behaviour the tests know.
VERSIONS = {(4, 2), (4, 5)}


def _blender_python() -> str:
    path = os.environ.get("FLOWJAX_BLENDER_PYTHON")
    if path:
        return path
    reason = (
        "FLOWJAX_BLENDER_PYTHON is not set: no Python with bpy (4.2 or 4.5), OpenImageIO and "
        "NumPy "
        "to run tests/blender_check.py in (.ci/run makes one)"
    )
    if os.environ.get("FLOWJAX_REQUIRE_BLENDER") == "1":
        pytest.fail(f"FLOWJAX_REQUIRE_BLENDER=1 but {reason}")
    print(f"skipping the Blender round trip: {reason}", file=sys.stderr)
    pytest.skip(reason)


def _array(d: dict) -> np.ndarray:
    return np.frombuffer(base64.b64decode(d["b64"]), np.dtype(d["dtype"])).reshape(d["shape"])


def _obj_up(path: Path) -> str:
    # The up axis an OBJ file declares in a comment ("Y-up", "up: y", ...); a file that
    # declares none was written Z-up, flowjax's own axes.
    for line in path.read_text().splitlines():
        if line.startswith("#"):
            m = re.search(r"\b([yz])[- ]?up\b|\bup(?: axis)?[:= ]+([yz])\b", line, re.I)
            if m:
                return (m.group(1) or m.group(2)).upper()
    return "Z"


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    python = _blender_python()
    folder = tmp_path_factory.mktemp("blender")
    flowjax.io.write_mesh(flowjax.Mesh(TET_V, TET_F), folder / "tet.obj")
    (folder / "s.toml").write_text(SCENE)
    out = folder / "out"
    assert cli.main(["render", str(folder / "s.toml"), "--out", str(out)]) == 0
    (folder / "cm.toml").write_text(SCENE_CM)
    cm = folder / "cm"
    assert cli.main(["render", str(folder / "cm.toml"), "--out", str(cm), "--what", "usd"]) == 0
    obj = sorted((out / "meshes" / "tet").glob("*.obj"))[0]
    report = folder / "report.json"
    picture = folder / "blender_import.png"
    command = [python, str(CHECK), str(out), str(report), "--obj-up", _obj_up(obj)]
    command += ["--units", str(cm)]
    run = subprocess.run(
        [*command, "--picture", str(picture)], capture_output=True, text=True, timeout=600
    )
    assert run.returncode == 0, f"{' '.join(command)} failed:\n{run.stdout[-3000:]}\n{run.stderr}"
    return out, json.loads(report.read_text())


@pytest.fixture(scope="module")
def info(rendered):
    return json.loads((rendered[0] / "render.json").read_text())


@pytest.fixture(scope="module")
def stage(rendered):
    from pxr import Usd

    return Usd.Stage.Open(str(rendered[0] / "anim.usdc"))


@pytest.fixture(scope="module")
def first_frame(info, stage):
    # The scene frame of the animation's first frame: render.json's, else the USD's.
    return int(info.get("start_frame", stage.GetStartTimeCode()))


def _sequence(folder: Path) -> list[Path]:
    # A sequence's files in frame order, whatever the first number.
    return sorted(folder.glob("*.exr"), key=lambda p: int(re.findall(r"\d+", p.stem)[-1]))


def _exr_channels(path: Path) -> list[dict]:
    with OpenEXR.File(str(path), separate_channels=True) as f:
        return [
            {n: np.asarray(c.pixels) for n, c in part.channels.items()} | {"": part.header}
            for part in f.parts
        ]


def test_the_helper_is_written_beside_the_outputs(rendered, info):
    from flowjax._app._blender import HELPER

    out, report = rendered
    helper = out / "blender_import.py"
    assert helper.read_bytes() == HELPER.read_bytes()
    assert str(helper) in info["files"]
    assert info["fps"] == pytest.approx(12.5) and info["resolution"] == [48, 32]
    assert tuple(report["version"][:2]) in VERSIONS, report["blender"]
    # `blender --python blender_import.py -- OUT --save F.blend`, and File > Import.
    assert report["main"] == {"new_scenes": 1, "saved": True}
    assert report["addon"] == {"result": ["FINISHED"], "new_scenes": 1}


def test_frame_rate_range_and_camera(rendered, info, stage, first_frame):
    _, report = rendered
    sc = report["scene"]
    assert sc["name"] == "s"  # the scene file's name
    assert sc["fps"] / sc["fps_base"] == pytest.approx(info["fps"], rel=1e-12)
    assert stage.GetTimeCodesPerSecond() == pytest.approx(info["fps"])
    assert sc["frame_start"] == first_frame
    assert sc["frame_end"] == first_frame + info["frames"] == stage.GetEndTimeCode()
    assert sc["resolution"] == info["resolution"]
    cam = report["camera"]
    assert cam["name"] == "camera" and sc["objects"]["camera"] == "CAMERA"
    assert cam["sensor_width"] == pytest.approx(36.0) and cam["sensor_fit"] == "HORIZONTAL"
    # The scene file's vertical field of view, from Blender's lens and sensor.
    aspect = info["resolution"][0] / info["resolution"][1]
    fov = 2 * math.degrees(math.atan(36.0 / aspect / 2 / cam["lens"]))
    assert fov == pytest.approx(40.0, abs=1e-4)
    m = np.array(cam["matrix_world"])
    np.testing.assert_allclose(m[:3, 3], CAMERA_POSITION, atol=1e-6)
    view = CAMERA_TARGET - CAMERA_POSITION
    np.testing.assert_allclose(-m[:3, 2], view / np.linalg.norm(view), atol=1e-6)


def test_points_are_the_particle_cache(rendered, info, first_frame):
    out, report = rendered
    cache = flowjax.io.load_particle_cache(out / "particles.npz")
    frames = sorted(map(int, report["frames"]))
    assert frames == [first_frame, first_frame + 2, first_frame + 4]
    for frame in frames:
        k = frame - first_frame
        live = cache.alive[k]
        (points,) = report["frames"][str(frame)]["points"].values()
        assert points["types"]["id"] == ["INT", "POINT"]
        assert points["types"]["velocity"] == ["FLOAT_VECTOR", "POINT"]
        assert points["types"]["speed"] == ["FLOAT", "POINT"]  # the helper's
        where = f"scene frame {frame}"
        assert _array(points["position"]).shape == (live.sum(), 3), where
        np.testing.assert_allclose(
            _array(points["position"]), cache.positions[k][live], atol=1e-6, err_msg=where
        )
        np.testing.assert_allclose(
            _array(points["velocity"]), cache.velocities[k][live], atol=1e-6, err_msg=where
        )
        np.testing.assert_array_equal(_array(points["id"]), cache.ids[k][live], err_msg=where)
        np.testing.assert_allclose(_array(points["radius"]), 0.03, rtol=1e-6)
        speed = np.linalg.norm(cache.velocities[k][live], axis=-1)
        np.testing.assert_allclose(_array(points["speed"]), speed, rtol=1e-5, err_msg=where)
    assert cache.alive[-1].sum() == info["particles_alive_at_end"] > 50  # the emitter's too


def test_meshes_are_the_usd_and_the_obj_and_ply_sequences(rendered, stage, first_frame):
    from pxr import Usd, UsdGeom

    _, report = rendered
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/meshes/tet"))
    for frame_key, got in report["frames"].items():
        frame = int(frame_key)
        usd = np.asarray(mesh.GetPointsAttr().Get(Usd.TimeCode(frame)), np.float64)
        where = f"scene frame {frame}"
        # The flow carried the mesh (the wind moves it by 0.5 in x per second).
        assert usd[0, 0] > TET_V[0, 0] or frame == first_frame
        np.testing.assert_allclose(_array(got["meshes"]["tet"]), usd, atol=1e-7, err_msg=where)
        for fmt in ("obj", "ply"):
            imported = _array(report["importers"][fmt]["tet"][frame_key])
            np.testing.assert_allclose(imported, usd, atol=1e-6, err_msg=f"{fmt}, {where}")


def test_compositor_reads_depth_colour_and_vectors(rendered, first_frame):
    out, report = rendered
    comp = report["compositor"]
    renders, motion = _sequence(out / "renders"), _sequence(out / "motion")
    first = int(re.findall(r"\d+", renders[0].stem)[-1])
    for name, files in (("flowjax renders", renders), ("flowjax motion", motion)):
        node = comp["nodes"][name]
        # Single-layer, Blender would offer no Depth (the renders' multiView attribute).
        assert node["image_type"] == "MULTILAYER", name
        assert Path(node["image"]).resolve() == files[0].resolve()
        assert node["frame_start"] == first_frame and node["frame_duration"] == len(files)
        assert node["frame_offset"] == first - 1
    assert {"Combined", "Alpha", "Depth"} <= set(comp["nodes"]["flowjax renders"]["outputs"])
    assert {"Vector", "Depth"} <= set(comp["nodes"]["flowjax motion"]["outputs"])
    assert sorted(map(tuple, comp["links"])) == [
        ("Vector Blur", "Image", "Composite", "Image"),
        ("Vector Blur", "Image", "Viewer", "Image"),
        ("flowjax motion", "Vector", "Vector Blur", "Speed"),
        ("flowjax renders", "Combined", "Vector Blur", "Image"),
        ("flowjax renders", "Depth", "Vector Blur", "Z"),
    ]
    for frame_key, got in comp["read"].items():
        k = int(frame_key) - first_frame
        where = f"scene frame {frame_key}"
        (r,) = _exr_channels(renders[k])
        (m,) = _exr_channels(motion[k])
        depth = _array(got["flowjax renders/Depth"])
        np.testing.assert_array_equal(depth[..., 0], r["Z"], err_msg=where)
        colour = _array(got["flowjax renders/Combined"])
        for i, c in enumerate("RGBA"):
            np.testing.assert_array_equal(colour[..., i], r[c].astype(np.float32), err_msg=where)
        vector = _array(got["flowjax motion/Vector"])
        for i, c in enumerate("XYZW"):
            np.testing.assert_array_equal(vector[..., i], m[f"Vector.{c}"], err_msg=where)
        assert np.any(vector != 0), where
        blurred = _array(got["Vector Blur/Image"])
        assert np.all(np.isfinite(blurred)) and blurred[..., 3].max() > 0, where


def test_openimageio_reads_every_exr_as_written(rendered):
    out, report = rendered
    files = report["oiio_files"]
    written = sorted(str(p.relative_to(out)) for p in out.glob("*/*.exr"))
    assert sorted(files) == written and len(written) == 15
    for name, parts in files.items():
        expected = _exr_channels(out / name)
        assert len(parts) == len(expected), name
        for part, ref in zip(parts, expected):
            types = {n: ("half" if a.dtype == np.float16 else "float") for n, a in ref.items() if n}
            assert dict(zip(part["channels"], part["formats"])) == types, name
            for n in part["channels"]:
                got = _array(part["pixels"][n])
                np.testing.assert_array_equal(got, ref[n].astype(np.float32), err_msg=name)
        if name.startswith(("renders/", "motion/")):
            (part,) = parts
            # Nuke's and OpenImageIO's rgba and depth: R G B A first, Z the depth.
            assert part["channels"][:5] == ["R", "G", "B", "A", "Z"], name
            assert (part["alpha_channel"], part["z_channel"]) == (3, 4), name


def test_openimageio_reads_the_flow_on_the_velocity_plane(rendered, info):
    out, report = rendered
    scene = flowjax.load_scene(info["scene"])
    plane = scene.output.velocity.where()
    points = np.asarray(plane.points())[::-1]  # row 0 at the top
    times = flowjax.io.load_particle_cache(out / "particles.npz").times
    for k, path in enumerate(_sequence(out / "velocity")):
        (part,) = report["oiio_files"][str(path.relative_to(out))]
        v = np.asarray(flowjax.sample(scene.field, points.reshape(-1, 3), times[k]))
        v = v.reshape(points.shape)
        for i, c in enumerate("XYZ"):
            got = _array(part["pixels"][f"vel.{c}"])
            np.testing.assert_allclose(got, v[..., i], rtol=1e-6, atol=1e-6, err_msg=str(path))


def test_cycles_renders_the_imported_scene(rendered):
    from PIL import Image

    _, report = rendered
    pic = report["picture"]
    image = np.asarray(Image.open(pic["path"]).convert("RGB"), np.float64)
    assert image.shape == (pic["size"][1], pic["size"][0], 3) == (320, 480, 3)
    # Coloured points (by speed, blue to orange) and the mesh on a grey sky.
    saturation = image.max(axis=-1) - image.min(axis=-1)
    assert (saturation > 60).sum() > 500
    assert Path(pic["path"]).stat().st_size < 200_000
    if os.environ.get("FLOWJAX_UPDATE_DOCS_IMAGES") == "1":
        shutil.copyfile(pic["path"], DOCS_PICTURE)


@pytest.fixture(scope="module")
def cm_stage(rendered):
    from pxr import Usd

    return Usd.Stage.Open(str(rendered[0].parent / "cm" / "anim.usdc"))


def _assert_placed(got: dict, stage, factor: float, where: str) -> None:
    # Points, meshes and camera of the cm render's first frame in Blender's world space:
    # the USD file's values (in scene units) times `factor`.
    from pxr import Usd, UsdGeom

    tc = Usd.TimeCode(got["frame"])
    points = UsdGeom.Points(stage.GetPrimAtPath("/World/particles"))
    (p,) = got["points"].values()
    np.testing.assert_allclose(
        _array(p["position"]),
        np.asarray(points.GetPointsAttr().Get(tc)) * factor,
        rtol=1e-6,
        atol=1e-7 * factor,
        err_msg=where,
    )
    # Radius and velocity are stored in the points' own space, which the object scales.
    assert p["scale"] == pytest.approx(factor, rel=1e-6), where
    np.testing.assert_allclose(_array(p["radius"]) * p["scale"], 0.03 * factor, rtol=1e-5)
    np.testing.assert_allclose(
        _array(p["velocity"]), np.asarray(points.GetVelocitiesAttr().Get(tc)), atol=1e-6
    )
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/meshes/tet"))
    (vertices,) = got["meshes"].values()  # `tet.001`: the first import took `tet`
    np.testing.assert_allclose(
        _array(vertices),
        np.asarray(mesh.GetPointsAttr().Get(tc)) * factor,
        rtol=1e-6,
        atol=1e-7 * factor,
        err_msg=where,
    )
    cam = got["camera"]
    m = np.array(cam["matrix_world"])
    np.testing.assert_allclose(m[:3, 3], CAMERA_POSITION * factor, rtol=1e-6, err_msg=where)
    view = CAMERA_TARGET - CAMERA_POSITION
    forward = -m[:3, 2] / np.linalg.norm(m[:3, 2])
    np.testing.assert_allclose(forward, view / np.linalg.norm(view), atol=1e-6, err_msg=where)
    # The lens stays in millimetres (USD's lens values are tenths of a scene unit, which
    # both versions convert); the clipping distances are world lengths.
    fov = 2 * math.degrees(math.atan(36.0 / (48 / 32) / 2 / cam["lens"]))
    assert fov == pytest.approx(40.0, abs=1e-4), where
    near, far = UsdGeom.Camera(stage.GetPrimAtPath("/World/camera")).GetClippingRangeAttr().Get()
    np.testing.assert_allclose(cam["clip"], [near * factor, far * factor], rtol=1e-5)


def test_meters_per_unit_the_helper_imports_at_the_size_in_metres(rendered, cm_stage):
    from pxr import UsdGeom

    out, report = rendered
    info = json.loads((out.parent / "cm" / "render.json").read_text())
    assert info["usd"] == {"meters_per_unit": CM, "up_axis": "Z"}
    assert UsdGeom.GetStageMetersPerUnit(cm_stage) == pytest.approx(CM)
    # The same size in every Blender version: one scene unit is 1 cm = 0.01 m.
    _assert_placed(report["units"]["helper"], cm_stage, CM, report["blender"])


def test_meters_per_unit_blenders_importer_alone(rendered, cm_stage):
    _, report = rendered
    version = tuple(report["version"][:2])
    applies = "apply_unit_conversion_scale" in report["usd_import_options"]
    # Blender 4.5's importer has *Apply Unit Conversion Scale* (on by default) and scales
    # the root objects and the clipping distances by metersPerUnit; 4.2's has no such
    # option and imports the scene units as metres, 100 times too big here.
    assert applies == (version >= (4, 5)), report["blender"]
    _assert_placed(report["units"]["importer"], cm_stage, CM if applies else 1.0, report["blender"])
