"""Meshes carried by the flow: volume by the divergence theorem against known solids,
conservation of volume in a divergence-free flow (split into the integrator's error, which
falls with dt, and the flat-triangle error, which falls with refinement), the discharge of
a source, and OBJ/PLY files written atomically."""

import os

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import flowjax


def test_volume_and_area_of_known_solids():
    box = trimesh.creation.box(extents=[1.0, 2.0, 3.0])
    mesh = flowjax.Mesh(box.vertices, box.faces)
    np.testing.assert_allclose(flowjax.mesh_volume(mesh), 6.0, rtol=1e-6)
    np.testing.assert_allclose(flowjax.mesh_area(mesh), 2 * (2 + 3 + 6), rtol=1e-6)
    flipped = flowjax.Mesh(box.vertices, box.faces[:, ::-1])
    np.testing.assert_allclose(flowjax.mesh_volume(flipped), -6.0, rtol=1e-6)
    # A regular tetrahedron with edge s has volume s^3 / (6 sqrt 2).
    tet = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)
    faces = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    s = 2 * np.sqrt(2)
    np.testing.assert_allclose(
        flowjax.mesh_volume(flowjax.Mesh(tet, faces)), s**3 / (6 * np.sqrt(2)), rtol=1e-6
    )
    # Far from the origin, in float32, centring keeps the volume accurate.
    ball = trimesh.creation.icosphere(3, 0.5)
    far = flowjax.Mesh(jnp.asarray(ball.vertices + 1000.0, jnp.float32), ball.faces)
    np.testing.assert_allclose(flowjax.mesh_volume(far), ball.volume, rtol=1e-4)
    # Frames: one volume per frame.
    frames = flowjax.Mesh(np.stack([box.vertices, 2.0 * box.vertices]), box.faces)
    np.testing.assert_allclose(flowjax.mesh_volume(frames), [6.0, 48.0], rtol=1e-6)
    np.testing.assert_allclose(flowjax.mesh_volume(frames.frame(1)), 48.0, rtol=1e-6)


def _volume(vertices, faces):
    """The enclosed volume by the divergence theorem, in NumPy float64 (the tests below
    measure many meshes of different sizes and frames: `flowjax.mesh_volume`, checked
    against known solids above, would compile a program for each shape)."""
    v = np.asarray(vertices, np.float64)
    v = v - v.mean(axis=-2, keepdims=True)
    tri = v[..., faces, :]
    return np.sum(tri[..., 0, :] * np.cross(tri[..., 1, :], tri[..., 2, :]), axis=(-2, -1)) / 6.0


def _combined(meshes):
    """Several meshes as one (disjoint components), and a function giving each one's
    volume (per frame) from vertices of the combined mesh."""
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])
    vertices = np.concatenate([m.vertices for m in meshes])
    faces = np.concatenate([m.faces + o for m, o in zip(meshes, offsets)])

    def volumes(v):
        v = np.asarray(v)
        return np.stack(
            [
                _volume(v[..., lo:hi, :], m.faces)
                for m, lo, hi in zip(meshes, offsets[:-1], offsets[1:])
            ],
            axis=-1,
        )

    return flowjax.Mesh(vertices, faces), vertices, volumes


def test_volume_conserved_by_divergence_free_flow(x64):
    # A ball sheared by a Lamb-Oseen vortex while it rises in a uniform stream: every
    # point circles at omega(r) = k / r^2 (1 - exp(-r^2 / a^2)), so the exact vertex
    # positions are known. The mesh's volume error splits into the integrator's
    # (advected vs exact vertices: falls like dt^4 or faster) and the flat triangles'
    # (exact vertices vs the start: falls like h^2, a factor 4 per subdivision).
    k, a, w, T = 1.0, 0.5, 0.3, 1.0
    field = flowjax.LineVortex([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], k, a, core="lamb-oseen")
    field = field + flowjax.Uniform([0.0, 0.0, w])
    balls = [trimesh.creation.icosphere(s, 0.4) for s in (2, 3, 4)]
    for b in balls:
        b.vertices += [0.6, 0.0, 0.0]
    mesh, start, volumes = _combined(balls)

    def exact(x, t):
        r2 = x[:, 0] ** 2 + x[:, 1] ** 2
        ang = k / r2 * (1 - np.exp(-r2 / a**2)) * t
        c, s = np.cos(ang), np.sin(ang)
        return np.stack([c * x[:, 0] - s * x[:, 1], s * x[:, 0] + c * x[:, 1], x[:, 2] + w * t], -1)

    v0 = volumes(start)
    ve = volumes(exact(start, T))
    spatial = np.abs(ve - v0) / v0
    temporal, total = [], []
    for dt in (0.1, 0.05):
        # A plain scan: nothing here is differentiated, so no checkpoints are needed.
        frames = flowjax.advect_mesh(field, mesh, 0.0, dt, 20, checkpoint=False)  # one compile
        assert frames.vertices.shape == (21, mesh.num_vertices, 3)
        np.testing.assert_array_equal(frames.faces, mesh.faces)
        at_t = np.asarray(frames.vertices)[round(T / dt)]  # sliced in NumPy, not eagerly
        vn = volumes(at_t)
        temporal.append(np.abs(vn - ve) / v0)
        total.append(np.abs(vn - v0) / v0)
    temporal = np.array(temporal)
    assert np.all(temporal[0] / temporal[1] > 12), temporal
    assert np.all(temporal < 1e-4)
    ratios = spatial[:-1] / spatial[1:]
    assert np.all((ratios > 3.5) & (ratios < 4.5)), spatial
    assert total[1][-1] < 1e-3, total  # 2562 vertices, dt = 1/20


def test_source_inside_mesh_adds_its_discharge(x64):
    # A cored source inside a closed surface creates 4 pi m of volume per second, wherever
    # it sits inside (Gates 1994, eq. 4.1): an independent conservation law.
    m, T = 0.01, 1.0
    source = flowjax.Source([0.1, 0.05, -0.05], m, core_radius=0.15)
    balls = [trimesh.creation.icosphere(s, 0.5) for s in (3, 4)]
    mesh, _, volumes = _combined(balls)
    frames = flowjax.advect_mesh(source, mesh, 0.0, T / 20, 20, checkpoint=False)
    v = volumes(np.asarray(frames.vertices)[[0, -1]])
    gained = v[1] - v[0]
    err = np.abs(gained / (4 * np.pi * m * T) - 1)
    assert err[1] < 3e-3 and err[0] / err[1] > 3.5, err


def test_mesh_validation():
    with pytest.raises(ValueError, match="vertices"):
        flowjax.Mesh(np.zeros((4, 2)), [[0, 1, 2]])
    with pytest.raises(ValueError, match="faces"):
        flowjax.Mesh(np.zeros((4, 3)), [0, 1, 2])
    with pytest.raises(ValueError, match="faces"):
        flowjax.Mesh(np.zeros((4, 3)), [[0, 1, 4]])
    with pytest.raises(ValueError, match="faces"):
        flowjax.Mesh(np.zeros((4, 3)), [[0.0, 1.5, 2.0]])
    with pytest.raises(ValueError, match="mesh"):
        flowjax.mesh_volume(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="mesh"):
        flowjax.advect_mesh(flowjax.Uniform([1.0, 0, 0]), np.zeros((4, 3)), 0.0, 0.1, 2)


@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_write_sequence_and_reload(fmt, tmp_path):
    ball = trimesh.creation.icosphere(1, 0.5)
    v = np.stack([ball.vertices + [0.0, 0.0, 0.1 * k] for k in range(3)]).astype(np.float32)
    frames = flowjax.Mesh(v, ball.faces)
    paths = flowjax.io.write_mesh_sequence(frames, None, tmp_path / "seq", f"f_{{:03d}}.{fmt}")
    # Numbered from 1, as Blender, Houdini and Nuke count frames.
    assert [p.name for p in paths] == [f"f_{k:03d}.{fmt}" for k in (1, 2, 3)]
    assert sorted(os.listdir(tmp_path / "seq")) == [p.name for p in paths]  # no temp files
    for k, p in enumerate(paths):
        back = flowjax.io.load_mesh(p)
        np.testing.assert_allclose(back.vertices, v[k], rtol=0, atol=1e-6)
        np.testing.assert_array_equal(back.faces, ball.faces)
        # An independent reader agrees on the geometry.
        ref = trimesh.load(p, process=False, force="mesh")
        np.testing.assert_allclose(ref.volume, flowjax.mesh_volume(back), rtol=1e-5)
    # Vertices and faces, an explicit format, a start number; overwriting is fine.
    again = flowjax.io.write_mesh_sequence(
        v, ball.faces, tmp_path / "seq", "g{}.dat", fmt, start_frame=7
    )
    assert [p.name for p in again] == ["g7.dat", "g8.dat", "g9.dat"]
    with pytest.warns(DeprecationWarning, match="`start_frame`"):
        old = flowjax.io.write_mesh_sequence(
            v, ball.faces, tmp_path / "seq", "g{}.dat", fmt, start=0
        )
    assert [p.name for p in old] == ["g0.dat", "g1.dat", "g2.dat"]
    flowjax.io.write_mesh_sequence([frames.frame(0)], None, tmp_path / "seq", f"f_{{:03d}}.{fmt}")
    np.testing.assert_allclose(flowjax.io.load_mesh(paths[0]).vertices, v[0], atol=1e-6)


# A triangle with distinct coordinates on every axis, all exact in binary.
TRI_V = np.array([[0.25, 1.5, 3.0], [2.0, -0.75, 0.5], [-1.25, 0.125, -2.5]])
TRI_F = np.array([[0, 1, 2]])


def _obj_vertices(path):
    # The file as any OBJ reader sees it: `v x y z` lines, parsed with plain Python.
    lines = path.read_text().splitlines()
    return lines, [[float(x) for x in line.split()[1:4]] for line in lines if line.startswith("v ")]


def _ply_vertices(path):
    # A binary little-endian PLY of float vertices, parsed with plain Python and NumPy.
    data = path.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    lines = head.decode("ascii").splitlines()
    assert lines[1] == "format binary_little_endian 1.0"
    n = int(next(line.split()[2] for line in lines if line.startswith("element vertex")))
    props = [line.split()[1:] for line in lines if line.startswith("property ")]
    assert props[:3] == [["float", "x"], ["float", "y"], ["float", "z"]]
    return lines, np.frombuffer(body, "<f4", count=3 * n).reshape(n, 3)


def test_obj_is_written_y_up_and_ply_z_up(tmp_path):
    mesh = flowjax.Mesh(TRI_V, TRI_F)
    obj = flowjax.io.write_mesh(mesh, tmp_path / "tri.obj")
    lines, v = _obj_vertices(obj)
    # OBJ readers (Blender's importer: up Y, forward -Z) take the file as Y-up: flowjax's
    # (x, y, z) is written (x, z, -y), which Blender turns back to (x, y, z).
    x, y, z = TRI_V.T
    np.testing.assert_array_equal(v, np.stack([x, z, -y], -1))
    assert lines[0].startswith("#") and "Y up" in lines[0]
    # Read back exactly, and with the same winding (a proper rotation).
    back = flowjax.io.load_mesh(obj)
    np.testing.assert_array_equal(np.asarray(back.vertices), TRI_V)
    np.testing.assert_array_equal(np.asarray(back.faces), TRI_F)
    # PLY readers (Blender's importer among them) take the axes as they are: unrotated.
    ply = flowjax.io.write_mesh(mesh, tmp_path / "tri.ply")
    lines, v = _ply_vertices(ply)
    np.testing.assert_array_equal(v, TRI_V.astype(np.float32))
    assert any(line.startswith("comment") and "Z up" in line for line in lines)
    np.testing.assert_array_equal(np.asarray(flowjax.io.load_mesh(ply).vertices), TRI_V)


def test_up_chooses_the_files_axes(tmp_path):
    mesh = flowjax.Mesh(TRI_V, TRI_F)
    x, y, z = TRI_V.T
    obj = flowjax.io.write_mesh(mesh, tmp_path / "z.obj", up="z")
    lines, v = _obj_vertices(obj)
    np.testing.assert_array_equal(v, TRI_V)
    assert "Z up" in lines[0]
    np.testing.assert_array_equal(np.asarray(flowjax.io.load_mesh(obj, up="z").vertices), TRI_V)
    ply = flowjax.io.write_mesh(mesh, tmp_path / "y.ply", up="y")
    np.testing.assert_array_equal(_ply_vertices(ply)[1], np.stack([x, z, -y], -1))
    np.testing.assert_array_equal(np.asarray(flowjax.io.load_mesh(ply, up="y").vertices), TRI_V)
    paths = flowjax.io.write_mesh_sequence(
        np.stack([TRI_V, TRI_V + 1]), TRI_F, tmp_path / "seq", "t_{:04d}.obj", up="z"
    )
    np.testing.assert_array_equal(_obj_vertices(paths[1])[1], TRI_V + 1)
    for call in (
        lambda: flowjax.io.load_mesh(obj, up="Y"),
        lambda: flowjax.io.write_mesh(mesh, tmp_path / "a.obj", up="x"),
        lambda: flowjax.io.write_mesh_sequence(mesh.vertices[None], TRI_F, tmp_path, up="up"),
    ):
        with pytest.raises(ValueError, match="`up` must be 'y' or 'z'"):
            call()


def test_an_obj_from_blender_lands_upright(tmp_path):
    # Blender's OBJ export (forward -Z, up Y, its defaults) writes its (x, y, z) as
    # (x, z, -y): a point 2 above the origin is `v 0 2 0`, one 3 ahead (+y) is `v 0 0 -3`.
    (tmp_path / "blender.obj").write_text(
        "# Blender 4.2.0\no Cube\nv 0 2 0\nv 1 0 0\nv 0 0 -3\nf 1 2 3\n"
    )
    mesh = flowjax.io.load_mesh(tmp_path / "blender.obj")
    np.testing.assert_array_equal(np.asarray(mesh.vertices), [[0, 0, 2], [1, 0, 0], [0, 3, 0]])


def test_writes_are_atomic(tmp_path, monkeypatch):
    box = trimesh.creation.box()
    mesh = flowjax.Mesh(box.vertices, box.faces)
    path = flowjax.io.write_mesh(mesh, tmp_path / "box.obj")
    before = path.read_bytes()

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    bigger = flowjax.Mesh(2.0 * box.vertices, box.faces)
    with pytest.raises(OSError, match="disk full"):
        flowjax.io.write_mesh(bigger, path)
    # The old file is whole and the temporary file is gone.
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["box.obj"]


def test_io_errors_are_clear(tmp_path):
    box = trimesh.creation.box()
    with pytest.raises(FileNotFoundError, match="missing.obj"):
        flowjax.io.load_mesh(tmp_path / "missing.obj")
    with pytest.raises(ValueError, match="obj or .ply"):
        flowjax.io.load_mesh(tmp_path / "mesh.stl")
    (tmp_path / "empty.obj").write_text("# nothing here\n")
    with pytest.raises(ValueError, match="empty.obj"):
        flowjax.io.load_mesh(tmp_path / "empty.obj")
    bad = np.stack([box.vertices, np.full_like(box.vertices, np.nan)])
    with pytest.raises(ValueError, match="frame 1"):
        flowjax.io.write_mesh_sequence(bad, box.faces, tmp_path / "out")
    assert not (tmp_path / "out").exists() or not os.listdir(tmp_path / "out")
    with pytest.raises(ValueError, match="faces"):
        flowjax.io.write_mesh_sequence(bad[:1], None, tmp_path / "out")
    with pytest.raises(ValueError, match="pattern"):
        flowjax.io.write_mesh_sequence(np.zeros_like(bad), box.faces, tmp_path / "out", "same.obj")
    with pytest.raises(ValueError, match="format"):
        flowjax.io.write_mesh_sequence(box.vertices[None], box.faces, tmp_path / "out", "a{}.stl")
