"""OpenVDB output, without an OpenVDB reader: the header and the grid descriptors as the
format lays them out (OpenVDB's `io/Archive.cc` and `io/GridDescriptor.cc`), sizes from
the tree's layout, and the errors. That OpenVDB and Blender read the files, value for
value, is tests/test_vdb_readers.py (slow tier)."""

import struct

import numpy as np
import pytest

import flowjax


def _string(data: bytes, at: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", data, at)
    return data[at + 4 : at + 4 + n].decode(), at + 4 + n


def _sphere(n=24, radius=0.3):
    x = (np.indices((n, n, n)).transpose(1, 2, 3, 0) + 0.5) / n
    r = np.linalg.norm(x - 0.5, axis=-1)
    return np.clip(1 - r / radius, 0, 1)


def test_header_descriptors_and_offsets(tmp_path):
    d = _sphere()
    v = np.zeros((24, 24, 24, 3))
    v[..., 0] = 1.0
    path = flowjax.io.write_vdb(
        tmp_path / "a.vdb", {"density": d, "velocity": v}, voxel_size=0.1, compression="none"
    )
    data = path.read_bytes()
    magic, version, major, minor, offsets = struct.unpack_from("<qIII?", data, 0)
    assert (magic, version, offsets) == (0x56444220, 224, True)
    assert (major, minor) == (10, 0)
    uuid = data[21:57].decode("ascii")
    assert [len(p) for p in uuid.split("-")] == [8, 4, 4, 4, 12]
    assert struct.unpack_from("<Ii", data, 57) == (0, 2)  # no file metadata; two grids
    at, ends = 65, []
    for name, tree in (("density", "Tree_float_5_4_3"), ("velocity", "Tree_vec3s_5_4_3")):
        got, at = _string(data, at)
        typ, at = _string(data, at)
        parent, at = _string(data, at)
        assert (got, typ, parent) == (name, tree, "")
        grid_pos, block_pos, end_pos = struct.unpack_from("<qqq", data, at)
        assert grid_pos == at + 24 < block_pos < end_pos
        # Active-mask compression (0x2), no zip: the grid's compression flags.
        assert struct.unpack_from("<I", data, grid_pos) == (2,)
        ends.append(end_pos)
        at = end_pos
    assert ends[-1] == len(data)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporaries


def test_only_leaves_with_active_voxels_are_written(tmp_path):
    # One active voxel in each of two leaves far apart: the float grid's buffers are two
    # leaves of (value mask 64 bytes, flag 1 byte, one float32).
    a = np.zeros((40, 9, 9))
    a[1, 2, 3], a[39, 8, 8] = 0.5, -2.0
    path = flowjax.io.write_vdb(tmp_path / "s.vdb", {"s": a}, voxel_size=1.0, compression="none")
    data = path.read_bytes()
    _, at = _string(data, 65)
    _, at = _string(data, at)
    _, at = _string(data, at)
    _, block_pos, end_pos = struct.unpack_from("<qqq", data, at)
    assert end_pos - block_pos == 2 * (64 + 1 + 4)
    # Tolerance: both values at or below it leave no leaf at all.
    path = flowjax.io.write_vdb(tmp_path / "t.vdb", {"s": a}, voxel_size=1.0, tolerance=2.0)
    data = path.read_bytes()
    _, at = _string(data, 65)
    _, at = _string(data, at)
    _, at = _string(data, at)
    _, block_pos, end_pos = struct.unpack_from("<qqq", data, at)
    assert end_pos == block_pos


def test_half_float_and_per_axis_transform(tmp_path):
    d = _sphere(10)
    path = flowjax.io.write_vdb(
        tmp_path / "h.vdb", {"density": d}, voxel_size=[0.1, 0.2, 0.3], half=True
    )
    data = path.read_bytes()
    _, at = _string(data, 65)
    typ, _ = _string(data, at)
    assert typ == "Tree_float_5_4_3_HalfFloat"
    assert b"ScaleTranslateMap" in data and b"UniformScaleTranslateMap" not in data
    full = flowjax.io.write_vdb(tmp_path / "f.vdb", {"density": d}, voxel_size=[0.1, 0.2, 0.3])
    assert len(data) < len(full.read_bytes())


def test_the_same_volume_writes_the_same_bytes(tmp_path):
    d = _sphere(12)
    a = flowjax.io.write_vdb(tmp_path / "a.vdb", {"density": d}, voxel_size=0.5).read_bytes()
    b = flowjax.io.write_vdb(tmp_path / "b.vdb", {"density": d}, voxel_size=0.5).read_bytes()
    assert a == b
    c = flowjax.io.write_vdb(tmp_path / "c.vdb", {"density": d * 0.5}, voxel_size=0.5)
    assert c.read_bytes()[21:57] != a[21:57]  # the UUID is the grids' digest


@pytest.mark.parametrize(
    "grids, kwargs, message",
    [
        ({"density": np.full((4, 4, 4), np.nan)}, {}, "grid 'density' holds 64 non-finite"),
        ({"velocity": np.zeros((4, 4, 4, 2))}, {}, "grid 'velocity' must have shape"),
        ({"density": np.zeros((4, 4))}, {}, "grid 'density' must have shape"),
        ({"my grid": np.zeros((4, 4, 4))}, {}, "grid name 'my grid'"),
        ({"": np.zeros((4, 4, 4))}, {}, "grid name ''"),
        ({"a": np.zeros((4, 4, 4)), "b": np.zeros((4, 4, 5))}, {}, "same (nx, ny, nz)"),
        ({"a": np.zeros((4, 4, 4))}, {"voxel_size": 0.0}, "`voxel_size` must be finite and > 0"),
        ({"a": np.zeros((4, 4, 4))}, {"voxel_size": [1, -1, 1]}, "`voxel_size` must be"),
        ({"a": np.zeros((4, 4, 4))}, {"origin": [0, 0]}, "`origin` must be 3"),
        ({"a": np.zeros((4, 4, 4))}, {"classes": {"a": "smoke"}}, "grid 'a': class must be"),
        ({"a": np.zeros((4, 4, 4))}, {"classes": {"b": "unknown"}}, "names grid 'b'"),
        ({"a": np.full((4, 4, 4), 1e6)}, {"half": True}, "grid 'a' holds values beyond"),
        ({"a": np.zeros((4, 4, 4))}, {"compression": "blosc"}, "`compression`"),
        ({"a": np.zeros((4, 4, 4))}, {"metadata": {"t": [1.0]}}, "metadata 't'"),
        ({}, {}, "`grids` must be a non-empty dict"),
    ],
)
def test_errors_name_the_grid_and_the_problem(tmp_path, grids, kwargs, message):
    kwargs = {"voxel_size": 1.0, **kwargs}
    with pytest.raises(ValueError, match="write_vdb: ") as e:
        flowjax.io.write_vdb(tmp_path / "x.vdb", grids, **kwargs)
    assert message in str(e.value)
    assert not list(tmp_path.iterdir())  # nothing written, not even a temporary


def test_the_first_non_finite_voxel_is_named(tmp_path):
    a = np.zeros((4, 5, 6, 3))
    a[2, 3, 1, 2] = np.inf
    with pytest.raises(
        ValueError, match=r"grid 'velocity' holds 1 non-finite .* voxel \(2, 3, 1\)"
    ):
        flowjax.io.write_vdb(tmp_path / "x.vdb", {"velocity": a}, voxel_size=1.0)


def test_velocity_vdb_checks_its_grid_and_density(tmp_path):
    field = flowjax.Uniform([1.0, 0.0, 0.0])
    grid = flowjax.Grid([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], (4, 4, 4))
    with pytest.raises(ValueError, match="write_velocity_vdb: `grid` must be a flowjax.Grid"):
        flowjax.io.write_velocity_vdb(tmp_path / "x.vdb", field, None)
    with pytest.raises(ValueError, match="grid 'density' must have the grid's shape"):
        flowjax.io.write_velocity_vdb(tmp_path / "x.vdb", field, grid, density=np.zeros((3, 4, 4)))


def test_scene_volume_key_is_checked(tmp_path):
    scene = tmp_path / "s.toml"
    scene.write_text(
        'schema_version = 1\n[time]\nn_steps = 2\nfps = 10\n[output]\nrender = ["vdb"]\n'
        "volume = { lower = [0, 0, 0], upper = [1, 0, 1], shape = [4, 4, 1] }\n"
        '[[primitives]]\nkind = "uniform"\nvelocity = [1.0, 0.0, 0.0]\n'
    )
    with pytest.raises(flowjax.SceneError) as e:
        flowjax.load_scene(scene)
    text = str(e.value)
    assert "output.volume.shape[2]" in text
    scene.write_text(
        'schema_version = 1\n[time]\nn_steps = 2\nfps = 10\n[output]\nrender = ["vdb"]\n'
        "volume = { lower = [0, 0, 0], upper = [1, 2, 1], shape = [4, 5, 6] }\n"
        '[[primitives]]\nkind = "uniform"\nvelocity = [1.0, 0.0, 0.0]\n'
    )
    o = flowjax.load_scene(scene).output
    assert o.volume == ((0.0, 0.0, 0.0), (1.0, 2.0, 1.0), (4, 5, 6)) and "vdb" in o.render
