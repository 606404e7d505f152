"""The output keys of a scene file that choose the preview camera and the interchange
files: `[output.camera]` (or `[camera]`), `[output.velocity]`, `[output.usd]`,
`[[output.meshes]]`, `[output] start_frame` and `[output] volume`. Read with the same
checked readers as the rest of the file."""

import dataclasses
import warnings
from pathlib import Path
from typing import Any

from ._kinds import resolve
from ._limits import LIMITS
from ._read import BAD, Reader, is_bad, join

CAMERA_KEYS = (
    "position",
    "target",
    "up",
    "fov",
    "width",
    "height",
    "near",
    "far",
    "projection",
    "ortho_height",
)
COLORS = ("speed", "age", "id")
COMPOSITES = ("weighted", "depth")
PIXEL_TYPES = ("half", "float")
UP_AXES = ("Z", "Y")
# The nodes along the longest side of the default `vdb` lattice (`scene_volume`).
DEFAULT_VOLUME_NODES = 64
_VELOCITY_KEYS = ("plane", "grid", "every", "pixel_type", "divergence", "layout")
_PLANE_KEYS = ("origin", "axes", "extent", "resolution")
_GRID_KEYS = ("lower", "upper", "shape")
_USD_KEYS = ("file", "up_axis", "meters_per_unit", "start_frame")
_MESH_KEYS = ("name", "file", "up", "advect", "color")
MESH_UP = ("y", "z")


@dataclasses.dataclass(frozen=True)
class CameraSettings:
    """The `[output.camera]` table: the arguments of [`flowjax.render.Camera`][] of the same
    names. `to_camera()` builds it."""

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov: float = 40.0
    width: int = 640
    height: int = 360
    near: float = 0.01
    far: float = 1000.0
    projection: str = "perspective"
    ortho_height: float = 2.0

    def to_camera(self):
        from ..._render._camera import Camera

        return Camera(**dataclasses.asdict(self))


@dataclasses.dataclass(frozen=True)
class VelocitySettings:
    """The `[output.velocity]` table: where `velocity_exr` samples the flow.

    - `plane`: `(origin, axes, extent, resolution)` for a [`flowjax.viz.Plane`][], or `None`.
    - `grid`: `(lower, upper, shape)` for a [`flowjax.Grid`][], or `None`.
    - `every`: write every `every`-th frame; `pixel_type`, `divergence`, `layout`:
      the arguments of [`flowjax.io.write_velocity_exr`][].
    """

    plane: tuple | None = None
    grid: tuple | None = None
    every: int = 1
    pixel_type: str = "float"
    divergence: bool = True
    layout: str = "multipart"

    def where(self):
        """The [`flowjax.viz.Plane`][] or [`flowjax.Grid`][] to sample on."""
        if self.plane is not None:
            from ..._viz._sampling import Plane

            origin, axes, extent, resolution = self.plane
            return Plane(origin, axes, extent, resolution)
        from ..._grid._lattice import Grid

        lower, upper, shape = self.grid
        return Grid(lower, upper, shape)


@dataclasses.dataclass(frozen=True)
class UsdSettings:
    """The `[output.usd]` table: the file name and the arguments of [`flowjax.io.write_usd`][].
    The first time code is `[output] start_frame` (`read_start_frame` reads the table's
    own `start_frame`, that key's old place)."""

    file: str = "scene.usdc"
    up_axis: str = "Z"
    meters_per_unit: float = 1.0


@dataclasses.dataclass(frozen=True)
class MeshSettings:
    """One `[[output.meshes]]` table: a mesh file (OBJ or PLY) carried by the flow
    (`advect = true`, Gates 1994, section 5.3) or standing still, drawn in the preview
    and written to the `obj`, `ply` and `usd` outputs. `up` is the file's up axis
    (`"y"` or `"z"`), or `None` for its format's (OBJ Y-up, PLY Z-up), as
    [`flowjax.io.load_mesh`][] reads it."""

    name: str
    file: Path
    advect: bool = True
    color: tuple[float, float, float] = (0.8, 0.8, 0.8)
    up: str | None = None


def _vec(r: Reader, v: Any, path: str):
    a = r.array(v, path, (3,))
    return a if a is BAD else tuple(float(x) for x in a)


def read_camera(r: Reader, v: Any, path: str) -> CameraSettings | Any:
    n0 = len(r.problems)
    t = r.table(v, path, CAMERA_KEYS, ("position", "target"), what="a camera table")
    if t is BAD:
        return BAD
    d = CameraSettings((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    out: dict[str, Any] = {}
    for k in ("position", "target", "up"):
        if k in t:
            out[k] = _vec(r, t[k], join(path, k))
    for k in ("fov", "near", "far", "ortho_height"):
        if k in t:
            out[k] = r.number(t[k], join(path, k), positive=True)
    for k in ("width", "height"):
        if k in t:
            out[k] = r.integer(t[k], join(path, k), minimum=1, maximum=LIMITS["camera.size"])
    if "projection" in t:
        out["projection"] = r.choice(
            t["projection"], join(path, "projection"), ("perspective", "orthographic")
        )
    if len(r.problems) > n0 or "position" not in out or "target" not in out:
        return BAD
    fov = out.get("fov", d.fov)
    if not fov < 180:
        r.expected(join(path, "fov"), "a vertical field of view in degrees below 180", t["fov"])
    near, far = out.get("near", d.near), out.get("far", d.far)
    if not near < far:
        r.problem(join(path, "far"), f"expected far > near ({near:g}), got {far:g}")
    settings = CameraSettings(**out)
    if len(r.problems) > n0:
        return BAD
    try:
        settings.to_camera()
    except ValueError as e:
        return r.problem(path, str(e).removeprefix("Camera: "))
    return settings


def _read_plane(r: Reader, v: Any, path: str):
    n0 = len(r.problems)
    t = r.table(v, path, _PLANE_KEYS, ("origin", "extent", "resolution"), what="a plane table")
    if t is BAD:
        return BAD
    origin = _vec(r, t.get("origin"), join(path, "origin")) if "origin" in t else BAD
    axes = t.get("axes", "xy")
    if isinstance(axes, str):
        axes = r.choice(axes, join(path, "axes"), ("xy", "xz", "yz"))
    else:
        a = r.array(axes, join(path, "axes"), (2, 3), what='"xy", "xz", "yz" or two vectors')
        axes = a if a is BAD else tuple(tuple(float(x) for x in row) for row in a)
    extent = r.array(t["extent"], join(path, "extent"), (4,)) if "extent" in t else BAD
    res = t.get("resolution")
    if isinstance(res, int) and not isinstance(res, bool):
        res = r.integer(
            res, join(path, "resolution"), minimum=2, maximum=LIMITS["plane.resolution"]
        )
        res = res if res is BAD else (res, res)
    elif isinstance(res, list) and len(res) == 2:
        res = tuple(
            r.integer(
                x, join(join(path, "resolution"), i), minimum=2, maximum=LIMITS["plane.resolution"]
            )
            for i, x in enumerate(res)
        )
    else:
        res = r.expected(join(path, "resolution"), "an integer >= 2 or [n_s, n_r]", res)
    if len(r.problems) > n0 or is_bad(origin, axes, extent, res) or BAD in tuple(res):
        return BAD
    extent = tuple(float(x) for x in extent)
    if not (extent[0] < extent[1] and extent[2] < extent[3]):
        return r.problem(
            join(path, "extent"),
            f"expected [s_min, s_max, r_min, r_max] with min < max, got {list(extent)}",
        )
    try:
        from ..._viz._sampling import Plane

        Plane(origin, axes, extent, res)
    except ValueError as e:
        return r.problem(path, str(e).removeprefix("Plane: "))
    return (origin, axes, extent, tuple(res))


def read_grid(r: Reader, v: Any, path: str):
    """A `{lower, upper, shape}` table (a [`flowjax.Grid`][]), as `(lower, upper, shape)`."""
    n0 = len(r.problems)
    t = r.table(v, path, _GRID_KEYS, _GRID_KEYS, what="a grid table")
    if t is BAD:
        return BAD
    lower = _vec(r, t["lower"], join(path, "lower")) if "lower" in t else BAD
    upper = _vec(r, t["upper"], join(path, "upper")) if "upper" in t else BAD
    shape = t.get("shape")
    if not (isinstance(shape, list) and len(shape) == 3):
        shape = r.expected(join(path, "shape"), "three integers >= 2 [nx, ny, nz]", shape)
    else:
        shape = tuple(
            r.integer(x, join(join(path, "shape"), i), minimum=2, maximum=LIMITS["grid.shape"])
            for i, x in enumerate(shape)
        )
    if len(r.problems) > n0 or is_bad(lower, upper, shape) or BAD in tuple(shape):
        return BAD
    if not all(a < b for a, b in zip(lower, upper)):
        return r.problem(
            join(path, "upper"),
            f"expected upper > lower componentwise, got {list(upper)} and {list(lower)}",
        )
    return (lower, upper, tuple(shape))


def read_velocity(r: Reader, v: Any, path: str) -> VelocitySettings | Any:
    n0 = len(r.problems)
    t = r.table(v, path, _VELOCITY_KEYS, what="a velocity table")
    if t is BAD:
        return BAD
    if ("plane" in t) == ("grid" in t):
        r.problem(path, "expected exactly one of `plane` and `grid`")
    plane = _read_plane(r, t["plane"], join(path, "plane")) if "plane" in t else None
    grid = read_grid(r, t["grid"], join(path, "grid")) if "grid" in t else None
    d = VelocitySettings()
    every = r.integer(t.get("every", d.every), join(path, "every"), minimum=1)
    pixel_type = r.choice(t.get("pixel_type", d.pixel_type), join(path, "pixel_type"), PIXEL_TYPES)
    div = r.boolean(t.get("divergence", d.divergence), join(path, "divergence"))
    layout = r.choice(t.get("layout", d.layout), join(path, "layout"), ("multipart", "slices"))
    if len(r.problems) > n0:
        return BAD
    return VelocitySettings(plane, grid, every, pixel_type, div, layout)


def read_usd(r: Reader, v: Any, path: str) -> UsdSettings | Any:
    n0 = len(r.problems)
    t = r.table(v, path, _USD_KEYS, what="a usd table")
    if t is BAD:
        return BAD
    d = UsdSettings()
    file = r.string(t.get("file", d.file), join(path, "file"))
    if file is not BAD and (
        Path(file).suffix not in (".usd", ".usda", ".usdc") or Path(file).name != file
    ):
        file = r.expected(join(path, "file"), "a file name ending in .usd, .usda or .usdc", file)
    up = r.choice(t.get("up_axis", d.up_axis), join(path, "up_axis"), UP_AXES)
    mpu = r.number(
        t.get("meters_per_unit", d.meters_per_unit), join(path, "meters_per_unit"), positive=True
    )
    if len(r.problems) > n0:
        return BAD
    return UsdSettings(file, up, mpu)


def read_start_frame(r: Reader, t: dict) -> int | Any:
    """`[output] start_frame`, the number of the first frame of every sequence and the
    USD's first time code; `[output.usd] start_frame`, its old place, is read as it
    (with a `DeprecationWarning`) until the next release."""
    new = None
    if "start_frame" in t:
        new = r.integer(t["start_frame"], "output.start_frame", minimum=0)
    usd = t.get("usd")
    if not (isinstance(usd, dict) and "start_frame" in usd):
        return 1 if new is None else new
    old = r.integer(usd["start_frame"], "output.usd.start_frame", minimum=0)
    if is_bad(old, new):
        return BAD
    if new is not None and old != new:
        return r.problem(
            "output.usd.start_frame",
            f"expected the value of output.start_frame ({new}), got {old}: output.start_frame "
            "is the USD's first time code too; write only output.start_frame",
        )
    warnings.warn(
        f"{r.file}: output.usd.start_frame is now output.start_frame, which numbers every "
        "sequence flowjax render writes as well as the USD's first time code; the old key "
        "goes in the next release.",
        DeprecationWarning,
        stacklevel=2,
    )
    return old


def read_meshes(r: Reader, v: Any, path: str, folder: Path) -> tuple | Any:
    if not isinstance(v, list):
        return r.expected(path, "a list of [[output.meshes]] tables", v)
    out, names = [], set()
    n0 = len(r.problems)
    for i, m in enumerate(v):
        p = join(path, i)
        t = r.table(m, p, _MESH_KEYS, ("name", "file"), what="a mesh table")
        if t is BAD:
            continue
        name = r.string(t["name"], join(p, "name")) if "name" in t else BAD
        if name is not BAD:
            if not name.isidentifier():
                name = r.expected(join(p, "name"), "a name of letters, digits and _", name)
            elif name in names:
                name = r.problem(join(p, "name"), f'expected a unique name, got "{name}" again')
            else:
                names.add(name)
        file = r.string(t["file"], join(p, "file")) if "file" in t else BAD
        if file is not BAD:
            fp = resolve(folder, file)
            if fp.suffix.lower() not in (".obj", ".ply"):
                file = r.expected(join(p, "file"), "an .obj or .ply file", file)
            elif not fp.is_file():
                file = r.problem(join(p, "file"), f"no such file {fp}")
        up = r.choice(t["up"], join(p, "up"), MESH_UP) if "up" in t else None
        advect = r.boolean(t.get("advect", True), join(p, "advect"))
        color = _vec(r, t.get("color", [0.8, 0.8, 0.8]), join(p, "color"))
        if not is_bad(name, file, up, advect, color):
            out.append(MeshSettings(name, resolve(folder, file).resolve(), advect, color, up))
    if len(r.problems) > n0:
        return BAD
    return tuple(out)
