"""OpenEXR output: preview renders, motion vectors and velocity slices and volumes.

Everything goes through the `OpenEXR` bindings (3.x, `OpenEXR.File` with channel
dicts) and is written atomically. Channel names follow the usual compositing layers:
`R, G, B, A` and `Z` for renders, `forward.u, forward.v, backward.u, backward.v` for
motion vectors (Nuke) with Blender's `Vector.X, Vector.Y, Vector.Z, Vector.W` beside
them in a scene's motion files, `vel.X, vel.Y, vel.Z`, `speed` and `div` for velocities.

Renders also carry the header attribute `multiView = ["main"]`: one view, the default
one, which the unprefixed channels belong to (OpenEXR's multi-view convention; `main`
is Nuke's name for a single view). Nuke and OpenImageIO read the channels as before
(`R G B A` as rgba, `Z` as depth). Blender 4.2 reads a single-layer file's `Z` into
nothing it can reach (its Image node offers only Image and Alpha); a multi-view or
multilayer file it reads as layers, with `Z` as the Depth pass. A dotted channel beside
`R G B A Z` does that too, but one named for a pass Blender already has (`Depth.Z`,
`Combined.A`) breaks that pass, and any other is a channel that carries nothing new; the
attribute adds no data. (Measured with Blender 4.2.23 LTS, the `bpy` module, and
OpenImageIO 3.2.)
"""

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .._files._atomic import atomic_write_with

PixelType = Literal["half", "float"]
_DTYPES = {"half": np.float16, "float": np.float32}
MOTION_CHANNELS = ("forward.u", "forward.v", "backward.u", "backward.v")
_HALF_MAX = float(np.finfo(np.float16).max)
# One view, the default (see the module docstring): Blender then reads `Z` as Depth.
_ONE_VIEW = {"multiView": ["main"]}


def _dtype(pixel_type: Any, owner: str, name: str = "pixel_type"):
    if pixel_type not in _DTYPES:
        raise ValueError(f"{owner}: `{name}` must be 'half' or 'float', got {pixel_type!r}.")
    return _DTYPES[pixel_type]


def _to_pixels(values, dtype, owner: str, name: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 2:
        raise ValueError(
            f"{owner}: channel {name!r} must have shape (height, width), got {arr.shape}."
        )
    if np.any(np.isnan(arr)):
        raise ValueError(f"{owner}: channel {name!r} holds NaN.")
    if dtype is np.float16 and np.any(np.abs(arr[np.isfinite(arr)]) > _HALF_MAX):
        raise ValueError(
            f"{owner}: channel {name!r} holds values beyond the half-float range "
            f"(|x| > {_HALF_MAX:g}); write it as pixel type 'float'."
        )
    return np.ascontiguousarray(arr.astype(dtype))


def _header(header: Mapping[str, Any] | None, owner: str) -> dict:
    import OpenEXR

    out: dict[str, Any] = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    for k, v in (header or {}).items():
        if not isinstance(k, str):
            raise ValueError(f"{owner}: header keys must be strings, got {k!r}.")
        if isinstance(v, bool):
            v = int(v)
        elif isinstance(v, list | tuple) and v and all(isinstance(x, str) for x in v):
            v = list(v)  # a string vector, as the `multiView` attribute
        elif isinstance(v, np.ndarray | list | tuple):
            a = np.asarray(v)
            v = a.astype(np.int32) if np.issubdtype(a.dtype, np.integer) else a.astype(np.float32)
            if v.shape not in ((2,), (3,)):
                raise ValueError(f"{owner}: header {k!r} must hold 2 or 3 numbers, got {v.shape}.")
        elif isinstance(v, np.generic):
            v = v.item()
        elif not isinstance(v, int | float | str):
            raise ValueError(f"{owner}: header {k!r} has unsupported type {type(v).__name__}.")
        out[k] = v
    return out


def _write_file(path: Path, make_file, owner: str) -> Path:
    def write(tmp: Path) -> None:
        try:
            make_file().write(str(tmp))
        except RuntimeError as e:  # the bindings' own errors: name the real path
            raise OSError(str(e)) from e

    return atomic_write_with(path, write, owner)


def write_exr(
    path: str | os.PathLike,
    channels: Mapping[str, Any],
    *,
    pixel_type: PixelType | Mapping[str, PixelType] = "half",
    header: Mapping[str, Any] | None = None,
) -> Path:
    """Write named channels to a single-part scanline OpenEXR file, atomically.

    **Arguments:**

    - `path`: the `.exr` file.
    - `channels`: name to image, each of shape `(height, width)` (row 0 at the top),
      all the same size.
    - `pixel_type`: `"half"` (16-bit float) or `"float"` (32-bit), for every channel or
      per channel name (missing names get `"half"`).
    - `header`: extra header attributes (numbers, strings, 2 or 3 numbers, or a list of
      strings).

    **Returns:** `path`, as a `Path`. ZIP compression, as most compositors expect.

    ```python
    flowjax.io.write_exr("speed.exr", {"speed": speed}, pixel_type="float")
    ```
    """
    import OpenEXR

    owner = "write_exr"
    if not channels:
        raise ValueError(f"{owner}: `channels` is empty.")
    pixels = {}
    for name, values in channels.items():
        pt = pixel_type.get(name, "half") if isinstance(pixel_type, Mapping) else pixel_type
        pixels[name] = _to_pixels(values, _dtype(pt, owner), owner, name)
    shapes = {p.shape for p in pixels.values()}
    if len(shapes) != 1:
        raise ValueError(f"{owner}: channels must all be the same size, got {sorted(shapes)}.")
    hdr = _header(header, owner)
    return _write_file(Path(path), lambda: OpenEXR.File(hdr, pixels), owner)


def write_multipart_exr(
    path: str | os.PathLike,
    parts: Mapping[str, Mapping[str, Any]],
    *,
    pixel_type: PixelType | Mapping[str, PixelType] = "float",
    header: Mapping[str, Any] | None = None,
    part_headers: Mapping[str, Mapping[str, Any]] | None = None,
) -> Path:
    """Write a multi-part OpenEXR file: one named part per entry of `parts`, each a
    dict of channels as in [`flowjax.io.write_exr`][]. `header` goes in every part,
    `part_headers[name]` in that part only. **Returns:** `path`, as a `Path`.

    ```python
    flowjax.io.write_multipart_exr("layers.exr", {"near": {"Z": z0}, "far": {"Z": z1}})
    ```
    """
    import OpenEXR

    owner = "write_multipart_exr"
    if not parts:
        raise ValueError(f"{owner}: `parts` is empty.")
    built = []
    for pname, channels in parts.items():
        pixels = {}
        for name, values in channels.items():
            pt = pixel_type.get(name, "float") if isinstance(pixel_type, Mapping) else pixel_type
            pixels[name] = _to_pixels(values, _dtype(pt, owner), owner, f"{pname}/{name}")
        hdr = _header({**(header or {}), **((part_headers or {}).get(pname, {}))}, owner)
        hdr["name"] = pname
        built.append((hdr, pixels))

    def make():
        return OpenEXR.File([OpenEXR.Part(h, p) for h, p in built])

    return _write_file(Path(path), make, owner)


def write_render_exr(
    path: str | os.PathLike,
    image,
    *,
    pixel_type: PixelType = "half",
    extra_channels: tuple[str, ...] | None = None,
    header: Mapping[str, Any] | None = None,
) -> Path:
    """Write a [`flowjax.render.RenderedImage`][] as an OpenEXR file: `R, G, B, A` (scene-linear,
    premultiplied alpha, as EXR expects) in `pixel_type`, and `Z` (the depth along the
    view in scene units, the camera's `far` where empty) always as 32-bit float.

    The header says `multiView = ["main"]` (one view, the default): Nuke and OpenImageIO
    read `R G B A` and `Z` as rgba and depth as ever, and Blender 4.2, which hides a
    single-layer file's `Z`, offers it as the Depth pass of its Image node.

    **Arguments:**

    - `path`: the `.exr` file.
    - `image`: a [`flowjax.render.RenderedImage`][].
    - `pixel_type`: `"half"` or `"float"` for the colour channels.
    - `extra_channels`: names for the image's `extra` channels (written as float), for
      example `("forward.u", "forward.v", "backward.u", "backward.v")`; default none.
    - `header`: extra header attributes.

    **Returns:** `path`, as a `Path`.

    ```python
    image = flowjax.render.splat_particles(camera, positions)
    flowjax.io.write_render_exr("frame_0001.exr", image, header={"flowjax.frame": 1})
    ```
    """
    owner = "write_render_exr"
    rgba = np.asarray(image.rgba)
    channels = {n: rgba[..., i] for i, n in enumerate("RGBA")}
    types: dict[str, PixelType] = {n: pixel_type for n in "RGBA"}
    _dtype(pixel_type, owner)
    channels["Z"] = np.asarray(image.depth)
    types["Z"] = "float"
    if extra_channels:
        if image.extra is None or image.extra.shape[-1] != len(extra_channels):
            got = 0 if image.extra is None else image.extra.shape[-1]
            raise ValueError(
                f"{owner}: `extra_channels` names {len(extra_channels)} channels, the image "
                f"has {got}."
            )
        for i, n in enumerate(extra_channels):
            channels[n] = np.asarray(image.extra[..., i])
            types[n] = "float"
    return write_exr(path, channels, pixel_type=types, header={**_ONE_VIEW, **(header or {})})


def write_png(path: str | os.PathLike, image) -> Path:
    """Write a [`flowjax.render.RenderedImage`][] as an 8-bit sRGB PNG with straight alpha
    (what image viewers expect; the EXR holds the linear, premultiplied values),
    atomically. **Returns:** `path`, as a `Path`.

    ```python
    flowjax.io.write_png("frame_0001.png", flowjax.render.splat_particles(camera, positions))
    ```
    """
    import io

    from PIL import Image

    from .._files._atomic import atomic_write_bytes

    buf = io.BytesIO()
    Image.fromarray(image.to_srgb8(), mode="RGBA").save(buf, format="png")
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def _velocity_channels(vel: np.ndarray, div: np.ndarray | None) -> dict[str, np.ndarray]:
    out = {"vel.X": vel[..., 0], "vel.Y": vel[..., 1], "vel.Z": vel[..., 2]}
    out["speed"] = np.linalg.norm(vel, axis=-1)
    if div is not None:
        out["div"] = div
    return out


def write_velocity_exr(
    path: str | os.PathLike,
    field,
    where,
    t: float = 0.0,
    *,
    pixel_type: PixelType = "float",
    divergence: bool = True,
    layout: Literal["multipart", "slices"] = "multipart",
) -> list[Path]:
    """Write a field's velocity on a plane, or on every node of a grid, as OpenEXR.

    Channels: `vel.X`, `vel.Y`, `vel.Z` (the world components of the velocity, scene
    units per second), `speed` (`|v|`) and, with `divergence`, `div` (`div v` by
    autodiff, [`flowjax.divergence`][]: zero to round-off for an incompressible
    field, Gates 1994, eq. 3.10).

    - On a [`flowjax.viz.Plane`][]: one image of `resolution[1]` rows and
      `resolution[0]` columns, column `j` at `s = s_j` and row 0 at the **top**
      (`r = r_max`), so the picture is the plane seen from the side its normal
      points to. For an axis-aligned slice through the nodes of a baked grid, use a
      plane with the grid's extent and node counts.
    - On a [`flowjax.Grid`][] (a baked volume): one image per `z` node, rows along `y`
      (row 0 at `y = upper_y`), columns along `x`. `layout="multipart"` writes one
      multi-part file with parts named `z0000`, `z0001`, ...; `layout="slices"` writes
      one file per slice, `path` with `_z0000`, ... before the suffix. Each part or
      file carries `flowjax.lower`, `flowjax.upper`, `flowjax.shape`, `flowjax.z_index`
      and `flowjax.z` header attributes, so the lattice can be rebuilt.

    Every file also has `flowjax.time` (`t`).

    **Arguments:**

    - `path`: the `.exr` file.
    - `field`: any [`flowjax.AbstractField`][] (for example a [`flowjax.GridField`][]).
    - `where`: a [`flowjax.viz.Plane`][] or a [`flowjax.Grid`][].
    - `t`: the time.
    - `pixel_type`: `"float"` (default: velocities need the precision) or `"half"`.
    - `divergence`: also write `div`.
    - `layout`: for a grid, `"multipart"` or `"slices"`.

    **Returns:** the paths written.

    ```python
    plane = flowjax.viz.Plane(origin=[0, 0, 0.5], axes="xz", extent=(-2, 2, 0, 2), resolution=256)
    flowjax.io.write_velocity_exr("slice.exr", scene.field, plane, t=1.0)
    ```
    """
    import jax.numpy as jnp

    from .._field._base import sample
    from .._grid._lattice import Grid
    from .._viz._sampling import Plane, _pointwise

    owner = "write_velocity_exr"
    _dtype(pixel_type, owner)
    if layout not in ("multipart", "slices"):
        raise ValueError(f"{owner}: `layout` must be 'multipart' or 'slices', got {layout!r}.")
    path = Path(path)

    def values(points: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        flat = jnp.asarray(points.reshape(-1, 3))
        vel = np.asarray(sample(field, flat, t)).reshape(points.shape)
        div = None
        if divergence:
            tt = jnp.asarray(t, flat.dtype)
            div = np.asarray(_pointwise(field, flat, tt, "divergence")).reshape(points.shape[:-1])
        if not np.all(np.isfinite(vel)):
            raise ValueError(f"{owner}: the field is not finite at some points of `where`.")
        return vel, div

    head = {"flowjax.time": float(t)}
    if isinstance(where, Plane):
        pts = np.asarray(where.points())[::-1]  # row 0 at the top: r = r_max
        vel, div = values(pts)
        head.update(
            {
                "flowjax.origin": np.asarray(where.origin),
                "flowjax.axis_s": np.asarray(where.axes[0]),
                "flowjax.axis_r": np.asarray(where.axes[1]),
                "flowjax.extent_s": np.asarray(where.extent[:2]),
                "flowjax.extent_r": np.asarray(where.extent[2:]),
            }
        )
        return [write_exr(path, _velocity_channels(vel, div), pixel_type=pixel_type, header=head)]
    if not isinstance(where, Grid):
        raise ValueError(
            f"{owner}: `where` must be a flowjax.viz.Plane or a flowjax.Grid, got "
            f"{type(where).__name__}."
        )
    pts = np.asarray(where.points())  # (nx, ny, nz, 3)
    vel, div = values(pts)
    head.update(
        {
            "flowjax.lower": np.asarray(where.lower),
            "flowjax.upper": np.asarray(where.upper),
            "flowjax.shape": np.asarray(where.shape, np.int32),
        }
    )
    z = np.asarray(pts[0, 0, :, 2])
    slices, part_headers = {}, {}
    for k in range(where.shape[2]):
        # (nx, ny) -> rows along y from the top, columns along x.
        v = np.transpose(vel[:, :, k], (1, 0, 2))[::-1]
        d = None if div is None else np.transpose(div[:, :, k])[::-1]
        name = f"z{k:04d}"
        slices[name] = _velocity_channels(v, d)
        part_headers[name] = {"flowjax.z_index": k, "flowjax.z": float(z[k])}
    if layout == "multipart":
        return [
            write_multipart_exr(
                path, slices, pixel_type=pixel_type, header=head, part_headers=part_headers
            )
        ]
    return [
        write_exr(
            path.with_name(f"{path.stem}_{name}{path.suffix}"),
            chans,
            pixel_type=pixel_type,
            header={**head, **part_headers[name]},
        )
        for name, chans in slices.items()
    ]
