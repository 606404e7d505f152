"""OpenVDB itself and Blender read what `flowjax.io.write_vdb` and `flowjax render --what
vdb` write: the contract of the OpenVDB files.

(a) Debian's OpenVDB 10.0.1 (`python3-openvdb`, module `pyopenvdb`, for Debian's
`/usr/bin/python3`, and `vdb_print` from `libopenvdb-tools`): tests/openvdb_check.py
reports every grid's name, type, class, vector type, half-float flag, background,
transform and metadata and every active voxel, compared here with the arrays written.
Without them the tests skip, saying so, unless `FLOWJAX_REQUIRE_OPENVDB=1` (CI sets it:
`.ci/run` installs them), where they fail.

(b) Blender 4.2 and 4.5 (`bpy`, in `$FLOWJAX_BLENDER_PYTHON`, as tests/test_blender.py):
tests/blender_vdb_check.py imports the files as Volume objects; the grids' names, data
types and channels, the bounding box, and a Volume to Mesh of an analytic density (a
cone of a sphere: the surface at the threshold is a sphere of known radius) are compared
with what is known independently of flowjax's writer.
"""

import base64
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import flowjax
import flowjax._app._cli as cli

from .test_blender import VERSIONS, WIND_AND_SWIRL, _blender_python

pytestmark = pytest.mark.slow

HERE = Path(__file__).resolve().parent
DEBIAN_PYTHON = "/usr/bin/python3"
CENTRE = np.array([0.05, 0.1, -0.05])
RADIUS = 0.8  # the density falls linearly from 1 at CENTRE to 0 at RADIUS
H = 0.05
LOWER = np.array([-1.2, -1.0, -1.1])
N = (48, 44, 46)

SCENE = (
    """\
schema_version = 1
name = "vdb-round-trip"
[time]
fps = 10
n_steps = 2
[output]
render = ["vdb"]
start_frame = 7
volume = { lower = [-1, -1, -0.5], upper = [1, 1, 0.5], shape = [21, 21, 11] }
"""
    + WIND_AND_SWIRL
    + """[[targets]]
kind = "path"
name = "line"
path = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.2]]
times = [0.0, 0.2]
seeds = [[0.0, 0.0, 0.0]]
"""
)


def _array(d: dict) -> np.ndarray:
    return np.frombuffer(base64.b64decode(d["b64"]), np.dtype(d["dtype"])).reshape(d["shape"])


def _sphere_grids():
    x = LOWER + H * np.indices(N).transpose(1, 2, 3, 0)
    r = np.linalg.norm(x - CENTRE, axis=-1)
    density = np.clip(1 - r / RADIUS, 0, 1)
    # A rigid rotation about z inside r < 0.9 (speed = distance from the axis).
    v = np.stack([-(x[..., 1] - CENTRE[1]), x[..., 0] - CENTRE[0], np.zeros(N)], -1)
    v *= (r < 0.9)[..., None]
    return {"density": density, "velocity": v, "speed": np.linalg.norm(v, axis=-1)}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """Three files (float and zip; half and per-axis voxels, uncompressed) and a render
    folder; with, for each file, what was written."""
    folder = tmp_path_factory.mktemp("vdb")
    grids = _sphere_grids()
    files = {}
    path = flowjax.io.write_vdb(
        folder / "sphere.vdb",
        grids,
        voxel_size=H,
        origin=LOWER,
        metadata={"flowjax.time": 0.25, "flowjax.frame": 3, "note": "a sphere"},
    )
    files[str(path)] = dict(grids=grids, voxel=np.full(3, H), origin=LOWER, half=False, tol=0.0)
    voxel = np.array([0.05, 0.1, 0.025])
    small = {k: v[::2, 1::3, :40] for k, v in grids.items()}
    path = flowjax.io.write_vdb(
        folder / "half.vdb",
        small,
        voxel_size=voxel,
        origin=[1.0, 2.0, 3.0],
        half=True,
        compression="none",
        tolerance=0.01,
    )
    files[str(path)] = dict(
        grids=small, voxel=voxel, origin=np.array([1.0, 2, 3]), half=True, tol=0.01
    )
    (folder / "s.toml").write_text(SCENE)
    out = folder / "out"
    assert cli.main(["render", str(folder / "s.toml"), "--out", str(out)]) == 0
    return folder, files, out


def _openvdb():
    missing = []
    if not os.access(DEBIAN_PYTHON, os.X_OK):
        missing.append(DEBIAN_PYTHON)
    elif subprocess.run([DEBIAN_PYTHON, "-c", "import pyopenvdb"], capture_output=True).returncode:
        missing.append("pyopenvdb (python3-openvdb) for /usr/bin/python3")
    if shutil.which("vdb_print") is None:
        missing.append("vdb_print (libopenvdb-tools)")
    if missing:
        reason = f"Debian's OpenVDB is not installed: no {', '.join(missing)} (.ci/run installs it)"
        if os.environ.get("FLOWJAX_REQUIRE_OPENVDB") == "1":
            pytest.fail(f"FLOWJAX_REQUIRE_OPENVDB=1 but {reason}")
        print(f"skipping the OpenVDB round trip: {reason}", file=sys.stderr)
        pytest.skip(reason)


@pytest.fixture(scope="module")
def openvdb_report(written, tmp_path_factory):
    _openvdb()
    folder, files, out = written
    report = tmp_path_factory.mktemp("openvdb") / "report.json"
    volumes = sorted(str(p) for p in (out / "volumes").glob("*.vdb"))
    run = subprocess.run(
        [DEBIAN_PYTHON, str(HERE / "openvdb_check.py"), str(report), *files, *volumes],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(report.read_text())


def _by_name(report_file: dict) -> dict:
    return {g["name"]: g for g in report_file["grids"]}


def test_openvdb_reads_every_voxel_as_written(written, openvdb_report):
    _, files, _ = written
    assert openvdb_report["library"] == [10, 0, 1] and openvdb_report["format"] == 224
    for path, w in files.items():
        grids = _by_name(openvdb_report["files"][path])
        assert sorted(grids) == sorted(w["grids"]), path
        for name, values in w["grids"].items():
            g = grids[name]
            where = f"{path}: {name}"
            vector = values.ndim == 4
            assert g["type"] == ("Vec3SGrid" if vector else "FloatGrid"), where
            assert g["class"] == ("fog volume" if name == "density" else "unknown"), where
            if vector:
                assert g["vector_type"] == "contravariant relative", where
            assert g["half"] == w["half"], where
            assert g["background"] == ([0.0, 0.0, 0.0] if vector else 0.0), where
            assert g["tiles"] == 0, where
            # Active: |value| > tolerance, nothing else; values to the precision stored.
            magnitude = np.linalg.norm(values, axis=-1) if vector else np.abs(values)
            expected = np.argwhere(magnitude > w["tol"])
            coords = _array(g["coords"])
            order = np.lexsort(coords.T[::-1])
            coords = coords[order]
            np.testing.assert_array_equal(coords, expected, err_msg=where)
            assert g["active_voxel_count"] == len(expected), where
            got = _array(g["values"])[order]
            want = values[tuple(expected.T)].astype(np.float16 if w["half"] else np.float32)
            np.testing.assert_array_equal(got, want.astype(np.float32), err_msg=where)
            # Leaves: the 8^3 blocks holding an active voxel, and only those.
            assert g["leaf_count"] == len(np.unique(expected // 8, axis=0)), where
            np.testing.assert_allclose(g["voxel_size"], w["voxel"], rtol=1e-12, err_msg=where)
            for probe, world in g["index_to_world"].items():
                ijk = np.array(json.loads(probe), float)
                np.testing.assert_allclose(world, w["origin"] + ijk * w["voxel"], rtol=1e-12)
            meta = g["metadata"]
            assert meta["name"] == name and meta["class"] == g["class"], where
            assert meta["creator"].startswith("flowjax"), where
            assert meta["is_saved_as_half_float"] is w["half"], where
            assert meta["file_voxel_count"] == len(expected), where
            assert meta["file_bbox_min"] == expected.min(0).tolist(), where
            assert meta["file_bbox_max"] == expected.max(0).tolist(), where
    sphere = _by_name(
        next(f for p, f in openvdb_report["files"].items() if p.endswith("sphere.vdb"))
    )
    meta = sphere["density"]["metadata"]
    assert meta["flowjax.time"] == 0.25 and meta["flowjax.frame"] == 3
    assert meta["note"] == "a sphere"


def test_openvdb_reads_the_rendered_frames(written, openvdb_report):
    _, _, out = written
    info = json.loads((out / "render.json").read_text())
    assert info["outputs"] == ["vdb"] and str(out / "volumes" / "*.vdb") in info["files"]
    first = info["start_frame"]
    names = sorted(p.name for p in (out / "volumes").glob("*.vdb"))
    assert names == [f"frame_{first + k:04d}.vdb" for k in range(info["frames"] + 1)]
    assert first == 7
    vol = info["volume"]
    grid = flowjax.Grid(vol["lower"], vol["upper"], tuple(vol["shape"]))
    scene = flowjax.load_scene(info["scene"])
    times = scene.t0 + np.arange(info["frames"] + 1) * info["dt"]
    pts = np.asarray(grid.points())
    for k, name in enumerate(names):
        grids = _by_name(openvdb_report["files"][str(out / "volumes" / name)])
        assert sorted(grids) == ["divergence", "speed", "velocity"], name
        v = np.asarray(flowjax.sample(scene.field, pts.reshape(-1, 3), times[k])).reshape(pts.shape)
        g = grids["velocity"]
        assert g["metadata"]["flowjax.frame"] == first + k
        assert g["metadata"]["flowjax.time"] == pytest.approx(times[k])
        np.testing.assert_allclose(g["voxel_size"], vol["voxel_size"], rtol=1e-12)
        np.testing.assert_allclose(g["index_to_world"]["[1, 2, 3]"], pts[1, 2, 3], atol=1e-6)
        coords = _array(g["coords"])
        np.testing.assert_allclose(
            _array(g["values"]), v[tuple(coords.T)], rtol=1e-6, atol=1e-6, err_msg=name
        )
        assert len(coords) == np.sum(np.linalg.norm(v, axis=-1) > 0)
        # Incompressible: the divergence is round-off wherever it is stored.
        div = _array(grids["divergence"]["values"])
        assert np.max(np.abs(div), initial=0.0) < 1e-3, name


def test_vdb_print_reads_every_file(written, openvdb_report):
    _, files, out = written
    for path in [*files, *sorted(map(str, (out / "volumes").glob("*.vdb")))]:
        run = subprocess.run(["vdb_print", "-l", "-m", path], capture_output=True, text=True)
        assert run.returncode == 0, f"vdb_print {path}: {run.stderr}"
        assert "VDB version: 10.0/224" in run.stdout, path
        assert "Name: velocity" in run.stdout and "Name: speed" in run.stdout, path


@pytest.fixture(scope="module")
def blender_report(written, tmp_path_factory):
    python = _blender_python()
    folder, files, out = written
    sphere, half = files
    report = tmp_path_factory.mktemp("blender_vdb") / "report.json"
    first = sorted((out / "volumes").glob("*.vdb"))[0]
    command = [python, str(HERE / "blender_vdb_check.py"), str(report), sphere, half]
    command += ["--mesh", sphere, "density", "0.5", "--mesh", sphere, "speed", "0.5"]
    command += ["--sequence", str(first), "8"]
    run = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, f"{' '.join(command)} failed:\n{run.stdout[-3000:]}\n{run.stderr}"
    return json.loads(report.read_text())


def test_blender_imports_the_grids(written, blender_report):
    _, files, _ = written
    version = tuple(blender_report["version"][:2])
    assert version in VERSIONS, blender_report["blender"]
    for path, w in files.items():
        got = blender_report["files"][path]
        assert got["loaded"] and not got["error"], got["error"]
        assert sorted(got["grids"]) == sorted(w["grids"]), path
        for name, values in w["grids"].items():
            g = got["grids"][name]
            vector = values.ndim == 4
            assert g["load"], (path, name)
            # Blender 4.5 loads a grid's values when something reads them (Volume to
            # Mesh, the renderer): `is_loaded` stays False after `load()`, as it is True
            # in 4.2. The values are checked through Volume to Mesh below.
            assert g["is_loaded"] is (version < (4, 5)), (path, name)
            assert (g["data_type"], g["channels"]) == (
                ("VECTOR_FLOAT", 3) if vector else ("FLOAT", 1)
            ), (path, name)
            m = np.array(g["matrix_object"])
            np.testing.assert_allclose(np.diag(m)[:3], w["voxel"], rtol=1e-6)
            np.testing.assert_allclose(m[:3, 3], w["origin"], rtol=1e-6, atol=1e-6)


def test_blender_bounding_box_in_world_units(written, blender_report):
    # Blender's box of a file (4.2 and 4.5 alike): from the first to the last voxel centre
    # of the leaves (8^3 blocks) holding an active voxel of any grid.
    _, files, _ = written
    for path, w in files.items():
        active = np.zeros(next(iter(w["grids"].values())).shape[:3], bool)
        for v in w["grids"].values():
            active |= (np.linalg.norm(v, axis=-1) if v.ndim == 4 else np.abs(v)) > w["tol"]
        leaves = np.unique(np.argwhere(active) // 8, axis=0)
        lo, hi = leaves.min(0) * 8, leaves.max(0) * 8 + 7
        lower, upper = blender_report["files"][path]["bounds"]
        np.testing.assert_allclose(lower, w["origin"] + lo * w["voxel"], atol=1e-5, err_msg=path)
        np.testing.assert_allclose(upper, w["origin"] + hi * w["voxel"], atol=1e-5, err_msg=path)


def test_blender_volume_to_mesh_finds_the_analytic_surfaces(blender_report):
    (density, speed) = blender_report["meshes"]
    # Density 1 - r / RADIUS is 0.5 on the sphere r = RADIUS / 2 about CENTRE.
    co = _array(density["vertices"])
    assert len(co) > 500
    r = np.linalg.norm(co - CENTRE, axis=1)
    assert np.all(np.abs(r - RADIUS / 2) < H), (r.min(), r.max())
    # Blender's Volume to Mesh (4.2.23 and 4.5.18 alike) puts the surface half a voxel
    # along +x, +y, +z from where OpenVDB's own mesher (and the voxel-centre convention)
    # puts it: the least-squares sphere through the vertices is centred at CENTRE + H / 2.
    r = np.linalg.norm(co - (CENTRE + H / 2), axis=1)
    assert np.all(np.abs(r - RADIUS / 2) < H / 5), (r.min(), r.max())
    fit = np.linalg.lstsq(np.c_[2 * co, np.ones(len(co))], (co**2).sum(1), rcond=None)[0]
    np.testing.assert_allclose((fit[:3] - CENTRE) / H, 0.5, atol=0.02)
    # Speed 0.5 (a rigid rotation): the cylinder 0.5 from the z axis through CENTRE.
    co = _array(speed["vertices"]) - (CENTRE + H / 2)
    inside = np.linalg.norm(co, axis=1) < 0.75  # away from where the rotation is cut off
    rho = np.linalg.norm(co[inside, :2], axis=1)
    assert inside.sum() > 300 and np.all(np.abs(rho - 0.5) < H / 5), (rho.min(), rho.max())


def test_blender_reads_the_rendered_frames_as_a_sequence(written, blender_report):
    _, _, out = written
    seq = blender_report["sequence"]
    assert Path(seq["file"]).name == "frame_0008.vdb"  # scene frame 8 loads file 8
    assert seq["grids"] == ["divergence", "speed", "velocity"]
