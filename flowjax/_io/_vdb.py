"""OpenVDB output: sparse volumes for Houdini, Blender, Maya and renderers, in pure NumPy.

The file is OpenVDB's own format, version 224, as OpenVDB 10 writes it (read from
`openvdb/io/Archive.cc`, `io/GridDescriptor.cc`, `io/Compression.h`, `tree/RootNode.h`,
`tree/InternalNode.h`, `tree/LeafNode.h`, `math/Transform.cc` and `math/Maps.h`):

- the header: the magic number `0x56444220`, the file version, the library version the
  layout is OpenVDB's of, a flag saying the grids' offsets are recorded, a 36-character
  UUID (here a digest of the file's grids, so the same volume writes the same bytes), and
  the file's metadata (none);
- per grid: its descriptor (name, tree type, no instance parent, and the file offsets of
  the grid, its buffers and its end), its compression flags, its metadata, its transform,
  and its tree: the topology (the background, then root, internal (5), internal (4)
  and leaf (3) nodes with their child and value masks) and then every leaf's values.

Values are written with OpenVDB's active-mask compression: a node stores its active values
only, and its inactive ones are the background, 0. Then optionally zlib (`"zip"`) per
node, as OpenVDB does; Blosc is not written (every OpenVDB reader reads zip).

Index space: voxel `(i, j, k)` of an array is OpenVDB's voxel `(i, j, k)`, and its value
sits at the world point `origin + (i, j, k) * voxel_size`: voxel *centres* are the sample
points, as OpenVDB, Houdini and Blender take them (each draws the voxel as the cube of side
`voxel_size` around that point). So the nodes of a [`flowjax.Grid`][] are voxel centres
(`origin = grid.lower`), and the box Blender shows is half a voxel larger on every side;
for cell-centred data (a simulation's density, on cells of `h` from `lower`) use
`origin = lower + h / 2`, and the box is the simulation's.
"""

import hashlib
import importlib.metadata
import io
import os
import re
import struct
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .._files._atomic import atomic_write_with

MAGIC = 0x56444220
FILE_VERSION = 224
# The OpenVDB release whose layout this is (the header's library version).
LIBRARY_VERSION = (10, 0)
COMPRESS_ZIP = 0x1
COMPRESS_ACTIVE_MASK = 0x2
# Per-node flag of active-mask compression: every inactive value is the background.
_NO_MASK_OR_INACTIVE_VALS = 0
GRID_CLASSES = ("unknown", "fog volume", "level set", "staggered")
VECTOR_TYPES = (
    "invariant",
    "covariant",
    "covariant normalize",
    "contravariant relative",
    "contravariant absolute",
)
_TREE_TYPES = {1: "Tree_float_5_4_3", 3: "Tree_vec3s_5_4_3"}
_HALF_SUFFIX = "_HalfFloat"
# Log2 of the child count per axis of the leaf (3) and the two internal levels (4, 5).
_LOG2 = (3, 4, 5)
# A name of letters, digits, `_` and `.`, as shader attribute lookups take it.
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_.]*\Z")
_HALF_MAX = float(np.finfo(np.float16).max)
_MAX_INDEX = 2**30  # voxel coordinates are int32; far beyond any lattice flowjax writes


def _version() -> str:
    # As `flowjax.__version__`, without importing the namespace this module is part of.
    try:
        return importlib.metadata.version("flowjax-design")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - a source tree
        return "0.0.0"


def _check_choice(owner: str, what: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(
            f"{owner}: {what} must be one of {', '.join(map(repr, choices))}, got {value!r}."
        )


def _string(s: str) -> bytes:
    b = s.encode("utf-8")
    return struct.pack("<I", len(b)) + b


def _meta_value(owner: str, where: str, value: Any) -> tuple[str, bytes]:
    # OpenVDB's metadata type names and their little-endian values.
    if isinstance(value, bool | np.bool_):
        return "bool", struct.pack("<?", bool(value))
    if isinstance(value, str):
        return "string", value.encode("utf-8")
    if isinstance(value, int | np.integer):
        return "int64", struct.pack("<q", int(value))
    if isinstance(value, float | np.floating):
        if not np.isfinite(value):
            raise ValueError(f"{owner}: {where} is not finite: {value!r}.")
        return "double", struct.pack("<d", float(value))
    a = np.asarray(value)
    if a.shape == (3,) and a.dtype.kind in "iu":
        return "vec3i", a.astype("<i4").tobytes()
    if a.shape == (3,) and a.dtype.kind == "f":
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{owner}: {where} is not finite: {a.tolist()}.")
        return "vec3d", a.astype("<f8").tobytes()
    raise ValueError(
        f"{owner}: {where} must be a bool, int, float, string or 3 numbers, got "
        f"{type(value).__name__} {value!r}."
    )


def _metamap(owner: str, grid: str, items: Mapping[str, Any]) -> bytes:
    out = [struct.pack("<I", len(items))]
    for key in sorted(items):  # a std::map: OpenVDB writes its metadata in key order
        tname, data = _meta_value(owner, f"grid {grid!r}: metadata {key!r}", items[key])
        out += [_string(key), _string(tname), struct.pack("<I", len(data)), data]
    return b"".join(out)


def _transform(voxel_size: np.ndarray, origin: np.ndarray) -> bytes:
    uniform = bool(np.all(voxel_size == voxel_size[0]))
    name = "UniformScaleTranslateMap" if uniform else "ScaleTranslateMap"
    # ScaleTranslateMap::write: translation, scale, voxel size, 1 / scale, 1 / scale^2,
    # 1 / (2 scale), each three doubles.
    parts = (
        origin,
        voxel_size,
        np.abs(voxel_size),
        1.0 / voxel_size,
        1.0 / voxel_size**2,
        1.0 / (2.0 * voxel_size),
    )
    return _string(name) + b"".join(np.asarray(p, "<f8").tobytes() for p in parts)


def _mask(bits: np.ndarray) -> bytes:
    # A node mask: bit n (word n >> 6, bit n & 63) for offset n, as uint64 words.
    return np.packbits(bits.reshape(-1), bitorder="little").tobytes()


def _values(data: np.ndarray, compression: int) -> bytes:
    # io::writeCompressedValues with active-mask compression and every inactive value
    # the background: the per-node flag, then the active values, raw or zipped.
    raw = data.tobytes()
    out = struct.pack("<b", _NO_MASK_OR_INACTIVE_VALS)
    if not raw and data.dtype.itemsize == 2:
        return out  # io::HalfWriter writes nothing, not even a zip size, for no values
    if compression & COMPRESS_ZIP:
        zipped = zlib.compress(raw, 6)
        if raw and len(zipped) < len(raw):
            return out + struct.pack("<q", len(zipped)) + zipped
        return out + struct.pack("<q", -len(raw)) + raw  # io::zipToStream: stored as is
    return out + raw


class _Tree:
    """The sparse tree of one grid: its leaves (8^3 voxels) holding an active voxel,
    under the internal nodes of 16^3 leaves and 32^3 of those, under the root."""

    def __init__(self, values: np.ndarray, active: np.ndarray, dtype: np.dtype):
        nx, ny, nz = active.shape
        p = [-(-n // 8) * 8 for n in (nx, ny, nz)]
        pad = [(0, p[0] - nx), (0, p[1] - ny), (0, p[2] - nz)]
        act = np.pad(active, pad)
        vals = np.pad(values, pad + [(0, 0)] * (values.ndim - 3))
        vals = np.where(act.reshape(act.shape + (1,) * (values.ndim - 3)), vals, 0)
        L = [q // 8 for q in p]
        comps = values.shape[3:]
        # (Lx, Ly, Lz, 8, 8, 8, ...): leaf (a, b, c), voxel offset x * 64 + y * 8 + z
        # within it (LeafNode::coordToOffset: z fastest).
        act = act.reshape(L[0], 8, L[1], 8, L[2], 8).transpose(0, 2, 4, 1, 3, 5)
        vals = vals.reshape(L[0], 8, L[1], 8, L[2], 8, *comps)
        vals = vals.transpose(0, 2, 4, 1, 3, 5, *range(6, 6 + len(comps)))
        keep = np.argwhere(act.reshape(*L, -1).any(axis=-1))  # leaf indices, C order
        self.leaves = keep
        self.masks = act[tuple(keep.T)].reshape(len(keep), 512)
        self.data = vals[tuple(keep.T)].reshape(len(keep), 512, *comps).astype(dtype)
        self.dtype = dtype
        self.comps = comps

    def topology(self, background: bytes, compression: int) -> tuple[bytes, list[int]]:
        """TreeBase and RootNode::writeTopology; the order the leaves' buffers follow."""
        order: list[int] = []
        root: dict[tuple, list[int]] = {}
        for n, (a, b, c) in enumerate(self.leaves):
            root.setdefault((a // 512, b // 512, c // 512), []).append(n)
        out = [struct.pack("<i", 1), background, struct.pack("<II", 0, len(root))]
        for key in sorted(root):  # the root's std::map<Coord, ...>: x, then y, then z
            out.append(struct.pack("<3i", *(k * 4096 for k in key)))  # the child's origin
            out.append(self._internal(root[key], 5, compression, order))
        return b"".join(out), order

    def _internal(self, members: list[int], level: int, compression: int, order: list[int]):
        # InternalNode::writeTopology: child mask, value mask (no active tiles), the tile
        # values (none active: all background), then the children in offset order.
        shift = 0 if level == 4 else 4  # a level-4 node's children are leaves, 16 per axis
        dim = 1 << _LOG2[level - 3]
        groups: dict[int, list[int]] = {}
        for n in members:
            a, b, c = ((self.leaves[n] >> shift) & (dim - 1)).tolist()
            groups.setdefault((a * dim + b) * dim + c, []).append(n)
        child = np.zeros(dim**3, bool)
        child[list(groups)] = True
        empty = np.zeros((0, *self.comps), self.dtype)
        out = [_mask(child), _mask(np.zeros(dim**3, bool)), _values(empty, compression)]
        for offset in sorted(groups):
            if level == 4:
                (n,) = groups[offset]
                order.append(n)
                out.append(_mask(self.masks[n]))  # LeafNode::writeTopology
            else:
                out.append(self._internal(groups[offset], 4, compression, order))
        return b"".join(out)

    def buffers(self, order: list[int], compression: int) -> bytes:
        # LeafNode::writeBuffers: the value mask again, then the active values.
        return b"".join(
            _mask(self.masks[n]) + _values(self.data[n][self.masks[n]], compression) for n in order
        )


def _check_grid(owner: str, name: Any, values: Any) -> np.ndarray:
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(
            f"{owner}: grid name {name!r} must be a letter or _ followed by letters, digits, "
            "_ or . (the names renderers' attribute lookups take)."
        )
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{owner}: grid {name!r} must be an array of numbers: {e}") from None
    if not (a.ndim == 3 or (a.ndim == 4 and a.shape[3] == 3)):
        raise ValueError(
            f"{owner}: grid {name!r} must have shape (nx, ny, nz) (a float grid) or "
            f"(nx, ny, nz, 3) (a vector grid), got {a.shape}."
        )
    if min(a.shape[:3]) < 1 or max(a.shape[:3]) > _MAX_INDEX:
        raise ValueError(f"{owner}: grid {name!r} has shape {a.shape}: an axis is empty.")
    bad = ~np.isfinite(a)
    if bad.any():
        i = tuple(int(x) for x in np.argwhere(bad)[0][:3])
        raise ValueError(
            f"{owner}: grid {name!r} holds {int(bad.sum())} non-finite values (NaN or inf), "
            f"the first at voxel {i}."
        )
    return a


def write_vdb(
    path: str | os.PathLike,
    grids: Mapping[str, Any],
    *,
    voxel_size: float | Any,
    origin: Any = (0.0, 0.0, 0.0),
    tolerance: float = 0.0,
    half: bool = False,
    classes: Mapping[str, str] | None = None,
    vector_type: str = "contravariant relative",
    compression: Literal["zip", "none"] = "zip",
    metadata: Mapping[str, Any] | None = None,
) -> Path:
    """Write named volumes to one OpenVDB file (format 224, as OpenVDB 10 writes),
    sparse, atomically.

    Every grid shares one voxel lattice: voxel `(i, j, k)` of each array is OpenVDB's
    voxel `(i, j, k)`, whose value sits at the world point
    `origin + (i, j, k) * voxel_size` (a voxel **centre**, as OpenVDB, Houdini and
    Blender read it: each draws the voxel as the cube of side `voxel_size` around it).
    The nodes of a [`flowjax.Grid`][] are then voxel centres with `origin = grid.lower`
    and `voxel_size = grid.spacing`; cell-centred data on cells of size `h` from `lower`
    takes `origin = lower + h / 2`.

    Only the leaf nodes (blocks of 8^3 voxels) holding an active voxel are written. A
    voxel is active where `|value| > tolerance` (the length, for a vector); the others
    are the background, 0, and inactive.

    **Arguments:**

    - `path`: the `.vdb` file.
    - `grids`: grid name to values: shape `(nx, ny, nz)` for a float grid (density,
      speed, divergence), `(nx, ny, nz, 3)` for a `vec3s` grid (a velocity), all with
      the same `(nx, ny, nz)`. Names are a letter or `_` followed by letters, digits,
      `_` and `.`; Blender's volume shaders read `density` and `velocity`.
    - `voxel_size`: the voxel's edge in scene units, one number or one per axis, `> 0`.
    - `origin`: the world position of voxel `(0, 0, 0)`'s centre.
    - `tolerance`: values with `|value| <= tolerance` are inactive background.
    - `half`: store the values as 16-bit floats (OpenVDB's `_HalfFloat` grids).
    - `classes`: grid name to OpenVDB grid class (`"unknown"`, `"fog volume"`,
      `"level set"`, `"staggered"`); default `"fog volume"` for a grid named `density`,
      `"unknown"` for the others.
    - `vector_type`: the `vector_type` of the vector grids: `"contravariant relative"`
      (a velocity or displacement, OpenVDB's class for them), or `"invariant"`,
      `"covariant"`, `"covariant normalize"`, `"contravariant absolute"`.
    - `compression`: `"zip"` (zlib per node, as OpenVDB writes) or `"none"`.
    - `metadata`: extra metadata for every grid: bools, ints, floats, strings or 3
      numbers (`flowjax.time`, say).

    **Returns:** `path`, as a `Path`.

    ```python
    grid = flowjax.Grid([-1.0, -1.0, 0.0], [1.0, 1.0, 2.0], (64, 64, 64))
    v = flowjax.sample(scene.field, grid.points().reshape(-1, 3), 0.0).reshape(64, 64, 64, 3)
    flowjax.io.write_vdb(
        "flow.vdb", {"velocity": v}, voxel_size=grid.spacing, origin=grid.lower
    )
    ```
    """
    owner = "write_vdb"
    if not isinstance(grids, Mapping) or not grids:
        raise ValueError(f"{owner}: `grids` must be a non-empty dict of name to array.")
    arrays = {name: _check_grid(owner, name, v) for name, v in grids.items()}
    shapes = {a.shape[:3] for a in arrays.values()}
    if len(shapes) != 1:
        got = ", ".join(f"{n!r}: {a.shape}" for n, a in arrays.items())
        raise ValueError(f"{owner}: every grid must have the same (nx, ny, nz), got {got}.")
    size = np.broadcast_to(np.asarray(voxel_size, np.float64), (3,)).copy()
    if np.ndim(voxel_size) not in (0, 1) or np.size(voxel_size) not in (1, 3):
        raise ValueError(f"{owner}: `voxel_size` must be a number or 3, got {voxel_size!r}.")
    if not np.all(np.isfinite(size) & (size > 0)):
        raise ValueError(f"{owner}: `voxel_size` must be finite and > 0, got {size.tolist()}.")
    org = np.asarray(origin, np.float64)
    if org.shape != (3,) or not np.all(np.isfinite(org)):
        raise ValueError(f"{owner}: `origin` must be 3 finite numbers, got {origin!r}.")
    tol = float(tolerance)
    if not np.isfinite(tol) or tol < 0:
        raise ValueError(f"{owner}: `tolerance` must be finite and >= 0, got {tolerance!r}.")
    if compression not in ("zip", "none"):
        raise ValueError(f"{owner}: `compression` must be 'zip' or 'none', got {compression!r}.")
    _check_choice(owner, "`vector_type`", vector_type, VECTOR_TYPES)
    classes = dict(classes or {})
    for name, cls in classes.items():
        if name not in arrays:
            raise ValueError(f"{owner}: `classes` names grid {name!r}, which is not in `grids`.")
        _check_choice(owner, f"grid {name!r}: class", cls, GRID_CLASSES)
    extra = dict(metadata or {})
    for key in extra:
        if not isinstance(key, str) or not key:
            raise ValueError(f"{owner}: metadata names must be non-empty strings, got {key!r}.")
        _meta_value(owner, f"metadata {key!r}", extra[key])
    flags = COMPRESS_ACTIVE_MASK | (COMPRESS_ZIP if compression == "zip" else 0)

    blocks = []
    for name, a in arrays.items():
        vector = a.ndim == 4
        if half and np.any(np.abs(a) > _HALF_MAX):
            raise ValueError(
                f"{owner}: grid {name!r} holds values beyond the half-float range "
                f"(|x| > {_HALF_MAX:g}); write it with half=False."
            )
        magnitude = np.linalg.norm(a, axis=-1) if vector else np.abs(a)
        active = magnitude > tol
        dtype = np.dtype("<f2" if half else "<f4")
        tree = _Tree(a, active, dtype)
        lo, hi = (
            (np.argwhere(active).min(0), np.argwhere(active).max(0))
            if active.any()
            else (
                np.zeros(3, int),
                np.zeros(3, int),
            )
        )
        meta: dict[str, Any] = {
            **extra,
            "class": classes.get(name, "fog volume" if name == "density" else "unknown"),
            "creator": f"flowjax {_version()}",
            "name": name,
            "is_local_space": False,
            "is_saved_as_half_float": bool(half),
            "file_bbox_min": lo.astype(np.int32),
            "file_bbox_max": hi.astype(np.int32),
            "file_voxel_count": int(active.sum()),
        }
        if vector:
            meta["vector_type"] = vector_type
        # The background as the value type, full width even in a half-float grid.
        background = np.zeros(3 if vector else 1, "<f4").tobytes()
        topology, order = tree.topology(background, flags)
        tree_type = _TREE_TYPES[3 if vector else 1] + (_HALF_SUFFIX if half else "")
        head = struct.pack("<I", flags) + _metamap(owner, name, meta) + _transform(size, org)
        blocks.append((name, tree_type, head + topology, tree.buffers(order, flags)))

    body = io.BytesIO()
    digest = hashlib.md5(usedforsecurity=False)
    for name, tree_type, head, buffers in blocks:
        digest.update(head + buffers)
    uuid = digest.hexdigest().upper()
    uuid = f"{uuid[:8]}-{uuid[8:12]}-{uuid[12:16]}-{uuid[16:20]}-{uuid[20:32]}"
    body.write(struct.pack("<qIII?", MAGIC, FILE_VERSION, *LIBRARY_VERSION, True))
    body.write(uuid.encode("ascii"))
    body.write(struct.pack("<I", 0))  # the file's metadata: none
    body.write(struct.pack("<i", len(blocks)))
    for name, tree_type, head, buffers in blocks:
        # GridDescriptor::writeHeader and writeStreamPos: the grid's start (its
        # compression flags), its buffers' start and its end, as file offsets.
        body.write(_string(name) + _string(tree_type) + _string(""))
        grid_pos = body.tell() + 24
        block_pos = grid_pos + len(head)
        end_pos = block_pos + len(buffers)
        body.write(struct.pack("<qqq", grid_pos, block_pos, end_pos))
        body.write(head)
        body.write(buffers)
    data = body.getvalue()
    return atomic_write_with(path, lambda tmp: tmp.write_bytes(data), owner)


def write_velocity_vdb(
    path: str | os.PathLike,
    field,
    grid,
    t: float = 0.0,
    *,
    divergence: bool = True,
    density: Any = None,
    tolerance: float = 0.0,
    half: bool = False,
    compression: Literal["zip", "none"] = "zip",
    metadata: Mapping[str, Any] | None = None,
) -> Path:
    """Write a field's velocity on the nodes of a [`flowjax.Grid`][] as an OpenVDB file,
    the nodes being the voxel centres ([`flowjax.io.write_vdb`][]).

    Grids: `velocity` (`vec3s`, the world components in scene units per second, vector
    type `contravariant relative`, class `unknown`), `speed` (`|v|`), with `divergence`
    also `divergence` (`div v` by autodiff, [`flowjax.divergence`][]: zero to round-off
    for an incompressible field, Gates 1994, eq. 3.10), and with `density` (an array of
    the grid's shape) `density` (class `fog volume`). Each grid carries `flowjax.time`
    (`t`) in its metadata.

    **Arguments:**

    - `path`: the `.vdb` file.
    - `field`: any [`flowjax.AbstractField`][].
    - `grid`: the [`flowjax.Grid`][] whose nodes are sampled.
    - `t`: the time.
    - `divergence`: also write `divergence`.
    - `density`: smoke density on the grid's nodes, shape `grid.shape`, or `None`.
    - `tolerance`, `half`, `compression`, `metadata`: as for [`flowjax.io.write_vdb`][].

    **Returns:** `path`, as a `Path`.

    ```python
    grid = flowjax.Grid([-1.0, -1.0, 0.0], [1.0, 1.0, 2.0], (48, 48, 48))
    flowjax.io.write_velocity_vdb("flow_0001.vdb", scene.field, grid, t=0.0)
    ```
    """
    import jax.numpy as jnp

    from .._field._base import sample
    from .._grid._lattice import Grid
    from .._viz._sampling import _pointwise

    owner = "write_velocity_vdb"
    if not isinstance(grid, Grid):
        raise ValueError(f"{owner}: `grid` must be a flowjax.Grid, got {type(grid).__name__}.")
    pts = np.asarray(grid.points())
    flat = jnp.asarray(pts.reshape(-1, 3))
    vel = np.asarray(sample(field, flat, t), np.float64).reshape(pts.shape)
    if not np.all(np.isfinite(vel)):
        raise ValueError(f"{owner}: the field is not finite at some nodes of `grid`.")
    grids: dict[str, Any] = {"velocity": vel, "speed": np.linalg.norm(vel, axis=-1)}
    if divergence:
        tt = jnp.asarray(t, flat.dtype)
        div = _pointwise(field, flat, tt, "divergence")
        grids["divergence"] = np.asarray(div, np.float64).reshape(pts.shape[:-1])
    if density is not None:
        d = np.asarray(density, np.float64)
        if d.shape != tuple(grid.shape):
            raise ValueError(
                f"{owner}: grid 'density' must have the grid's shape {tuple(grid.shape)}, "
                f"got {d.shape}."
            )
        grids["density"] = d
    # The spacing in double precision from the box, as the scene file gives it.
    lower, upper = np.asarray(grid.lower, np.float64), np.asarray(grid.upper, np.float64)
    return write_vdb(
        path,
        grids,
        voxel_size=(upper - lower) / (np.asarray(grid.shape) - 1),
        origin=lower,
        tolerance=tolerance,
        half=half,
        compression=compression,
        metadata={"flowjax.time": float(t), **(metadata or {})},
    )
