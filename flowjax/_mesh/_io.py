"""Reading and writing triangle meshes (OBJ, PLY) with trimesh.

Each format is written in the axes its readers assume. flowjax is Z-up (as Blender);
OBJ readers (Blender's, Houdini's, Maya's) assume Y-up, and Blender's OBJ importer turns
a Y-up file (forward -Z) to Z-up, so an OBJ is written Y-up: a flowjax point
`(x, y, z)` is the file's `(x, z, -y)`, a rotation of -90 degrees about x. PLY readers
(Blender's importer among them) take the file's axes as they are, so a PLY is written
Z-up, unrotated. [`flowjax.io.load_mesh`][] undoes the same rotation, so a write and a
read give back the same vertices, and an OBJ exported from Blender with its defaults
(Y up, -Z forward) lands upright.
"""

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float, Int

from .._misc import check_start_frame, renamed_keywords
from ._mesh import Mesh

MeshFormat = Literal["obj", "ply"]
UpAxis = Literal["y", "z"]
_FORMATS = ("obj", "ply")
# The up axis each format's readers assume.
_DEFAULT_UP = {"obj": "y", "ply": "z"}
_COMMENT = {
    "y": "flowjax: Y up, -Z forward: flowjax's Z-up point (x, y, z) is written (x, z, -y)",
    "z": "flowjax: Z up: flowjax's axes, unrotated",
}


def _up(owner: str, up: str | None, fmt: str) -> str:
    if up is None:
        return _DEFAULT_UP[fmt]
    if up not in ("y", "z"):
        raise ValueError(
            f"{owner}: `up` must be 'y' or 'z' (or None: 'y' for .obj, 'z' for .ply), got {up!r}."
        )
    return up


def _to_file(vertices: np.ndarray, up: str) -> np.ndarray:
    # Y up: (x, y, z) -> (x, z, -y), a rotation of -90 degrees about x (proper, so
    # windings and volumes are kept). A permutation and a sign change: exact in floating
    # point, as is the inverse.
    if up == "z":
        return vertices
    x, y, z = vertices[:, 0], vertices[:, 1], vertices[:, 2]
    return np.stack([x, z, -y], axis=-1)


def _from_file(vertices: np.ndarray, up: str) -> np.ndarray:
    if up == "z":
        return vertices
    x, y, z = vertices[:, 0], vertices[:, 1], vertices[:, 2]
    return np.stack([x, -z, y], axis=-1)


def load_mesh(path: str | os.PathLike, *, up: UpAxis | None = None) -> Mesh:
    """Read a triangle mesh from an OBJ or PLY file.

    The file is read with trimesh without any processing, so the vertex order is the
    file's (vertices are not merged or reordered); polygons are triangulated and
    scenes with several objects are concatenated.

    The file's axes are turned to flowjax's (Z up): a Y-up file's point `(x, y, z)` is
    flowjax's `(x, -z, y)`, the inverse of what [`flowjax.io.write_mesh`][] writes, so a
    write and a read give back the same vertices, and an OBJ exported from Blender with
    its defaults (Y up, -Z forward) lands upright.

    **Arguments:**

    - `path`: a `.obj` or `.ply` file.
    - `up`: the file's up axis, `"y"` or `"z"`; by default the one its format's readers
      assume: `"y"` for OBJ, `"z"` for PLY.

    **Returns:** a [`flowjax.Mesh`][] (vertices in the default float dtype, faces int32).

    ```python
    mesh = flowjax.io.load_mesh("skull.obj")  # a Y-up OBJ, as Blender exports it
    mesh = flowjax.io.load_mesh("scan.obj", up="z")  # an OBJ written Z-up
    ```
    """
    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in _FORMATS:
        raise ValueError(f"load_mesh: `path` must end in .obj or .ply, got {str(path)!r}.")
    up = _up("load_mesh", up, fmt)
    if not path.is_file():
        raise FileNotFoundError(f"load_mesh: no such file {str(path)!r}.")
    try:
        import trimesh  # imported on use: it adds a noticeable part of `import flowjax`

        loaded = trimesh.load(path, file_type=fmt, force="mesh", process=False)
    except Exception as e:
        raise ValueError(f"load_mesh: could not read {str(path)!r} as {fmt}: {e}") from e
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f"load_mesh: {str(path)!r} holds no triangle faces.")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    if not np.all(np.isfinite(vertices)):
        raise ValueError(f"load_mesh: {str(path)!r} has NaN or inf vertex coordinates.")
    vertices = _from_file(vertices, up)
    return Mesh(jnp.asarray(vertices, dtype=jnp.result_type(float)), np.asarray(loaded.faces))


def _encode(vertices: np.ndarray, faces: np.ndarray, fmt: str, up: str) -> bytes:
    import trimesh

    tm = trimesh.Trimesh(
        vertices=_to_file(vertices, up), faces=faces, process=False, validate=False
    )
    if fmt == "obj":
        # Full float precision, so a written sequence reloads exactly.
        data = tm.export(file_type="obj", digits=9, include_normals=False, include_texture=False)
        return f"# {_COMMENT[up]}\n{data}".encode()
    data = bytes(tm.export(file_type="ply", encoding="binary"))
    # The comment goes after the `format` line, as the PLY header requires.
    head, sep, rest = data.partition(b"\n")
    fmt_line, sep2, rest = rest.partition(b"\n")
    return head + sep + fmt_line + sep2 + f"comment {_COMMENT[up]}\n".encode() + rest


def write_atomic(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that readers never see a partial file.

    The bytes go to a temporary file in the same directory (so the rename cannot cross
    file systems), are flushed to disk, and replace `path` with `os.replace`, which is
    atomic on POSIX and Windows.
    """
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_mesh(mesh: Mesh, path: str | os.PathLike, *, up: UpAxis | None = None) -> Path:
    """Write one mesh to an OBJ or PLY file (by the suffix), atomically.

    Each format is written in the axes its readers assume, and says so in a comment
    line: an OBJ Y-up (flowjax's `(x, y, z)` is written `(x, z, -y)`, which Blender's
    OBJ importer turns back to Z-up), a PLY Z-up, as flowjax's axes are (Blender's PLY
    importer rotates nothing). [`flowjax.io.load_mesh`][] reads either back exactly.

    **Arguments:**

    - `mesh`: a [`flowjax.Mesh`][] with vertices of shape `(V, 3)`.
    - `path`: the file, ending in `.obj` or `.ply`.
    - `up`: the file's up axis, `"y"` or `"z"`; by default `"y"` for OBJ and `"z"` for
      PLY. Give it for a program that reads the other one.

    **Returns:** the path written.
    """
    if not isinstance(mesh, Mesh):
        raise ValueError(f"write_mesh: `mesh` must be a flowjax.Mesh, got {type(mesh).__name__}.")
    if mesh.vertices.ndim != 2:
        raise ValueError(
            f"write_mesh: `mesh` must have vertices of shape (V, 3), got "
            f"{mesh.vertices.shape}; use write_mesh_sequence for frames."
        )
    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in _FORMATS:
        raise ValueError(f"write_mesh: `path` must end in .obj or .ply, got {str(path)!r}.")
    up = _up("write_mesh", up, fmt)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    if not np.all(np.isfinite(vertices)):
        raise ValueError("write_mesh: `mesh` has NaN or inf vertices.")
    write_atomic(path, _encode(vertices, np.asarray(mesh.faces), fmt, up))
    return path


@renamed_keywords(start="start_frame")
def write_mesh_sequence(
    frames: Mesh | Sequence[Mesh] | Float[ArrayLike, "T V 3"],
    faces: Int[ArrayLike, "F 3"] | None,
    directory: str | os.PathLike,
    pattern: str = "frame_{:04d}.obj",
    format: MeshFormat | None = None,
    *,
    start_frame: int = 1,
    up: UpAxis | None = None,
) -> list[Path]:
    """Write one mesh file per frame, each atomically, for a renderer to pick up.

    Gates (1994), section 5.2, step 4: the advected models are recorded as a series of
    files. Each file is written to a temporary file in `directory` and moved into place
    with `os.replace`, so a renderer watching the directory never reads a half-written
    frame, and an interrupted run leaves every earlier frame whole.

    **Arguments:**

    - `frames`: a [`flowjax.Mesh`][] whose vertices have a frame axis, shape
      `(T, V, 3)` (as [`flowjax.advect_mesh`][] returns), a sequence of meshes, or an
      array of vertices of shape `(T, V, 3)`.
    - `faces`: shape `(F, 3)`; required with an array of vertices, and otherwise `None`
      (or equal to the meshes' faces).
    - `directory`: where to write; created if missing.
    - `pattern`: the file name, formatted with the frame number.
    - `format`: `"obj"` or `"ply"`; by default taken from the pattern's suffix.
    - `start_frame`: the number of the first frame: 1, as Blender, Houdini and Nuke
      number frames (and as `flowjax render` does). (`start`, its old name, works until
      the next release.)
    - `up`: the files' up axis, `"y"` or `"z"`; by default `"y"` for OBJ, `"z"` for PLY.

    **Returns:** the paths written, in frame order.

    ```python
    frames = flowjax.advect_mesh(field, mesh, 0.0, 1 / 24, 96)
    flowjax.io.write_mesh_sequence(frames, None, "out/skull", "skull_{:04d}.ply")
    # out/skull/skull_0001.ply, skull_0002.ply, ...
    ```
    """
    owner = "write_mesh_sequence"
    if isinstance(frames, Mesh):
        if frames.vertices.ndim != 3:
            raise ValueError(
                f"{owner}: a Mesh in `frames` must have vertices of shape (T, V, 3), got "
                f"{frames.vertices.shape}."
            )
        verts = [np.asarray(v) for v in frames.vertices]
        face_list = [np.asarray(frames.faces)] * len(verts)
    elif isinstance(frames, Sequence) and frames and all(isinstance(m, Mesh) for m in frames):
        for i, m in enumerate(frames):
            if m.vertices.ndim != 2:
                raise ValueError(f"{owner}: `frames[{i}]` must have vertices of shape (V, 3).")
        verts = [np.asarray(m.vertices) for m in frames]
        face_list = [np.asarray(m.faces) for m in frames]
    else:
        arr = np.asarray(frames)
        if arr.ndim != 3 or arr.shape[-1] != 3:
            raise ValueError(
                f"{owner}: `frames` must be a Mesh, a sequence of meshes or vertices of "
                f"shape (T, V, 3), got shape {arr.shape}."
            )
        if faces is None:
            raise ValueError(f"{owner}: `faces` is required when `frames` is an array.")
        verts = list(arr)
        face_list = None
    if faces is not None:
        f = np.asarray(faces)
        check = Mesh(np.zeros((verts[0].shape[0], 3), np.float32), f)  # validates shape/range
        if face_list is not None and not all(np.array_equal(g, f) for g in face_list):
            raise ValueError(f"{owner}: `faces` differs from the faces of the meshes in `frames`.")
        face_list = [np.asarray(check.faces)] * len(verts)
    if not isinstance(pattern, str):
        raise ValueError(f"{owner}: `pattern` must be a format string, got {pattern!r}.")
    check_start_frame(owner, start_frame)
    try:
        names = [pattern.format(start_frame + i) for i in range(len(verts))]
    except (IndexError, KeyError, ValueError) as e:
        raise ValueError(f"{owner}: `pattern` {pattern!r} cannot format a frame number.") from e
    if len(set(names)) != len(names):
        raise ValueError(f"{owner}: `pattern` {pattern!r} gives the same name to several frames.")
    fmt = format if format is not None else Path(names[0]).suffix.lower().lstrip(".")
    if fmt not in _FORMATS:
        raise ValueError(
            f"{owner}: `format` must be 'obj' or 'ply' (or implied by the pattern's suffix), "
            f"got {fmt!r}."
        )
    up = _up(owner, up, fmt)
    for i, v in enumerate(verts):
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{owner}: frame {i} has NaN or inf vertices; nothing was written.")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, v, f in zip(names, verts, face_list):
        path = directory / name
        write_atomic(path, _encode(np.asarray(v, dtype=np.float64), f, fmt, up))
        paths.append(path)
    return paths
