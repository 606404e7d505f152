"""USD export (usd-core): time-sampled particles, meshes and the preview camera.

The stage is built in memory with `pxr` and exported atomically. Conventions, chosen
so that Blender (File > Import > Universal Scene Description) and Houdini (Solaris
LOPs, or the USD Import SOP) read the animation as flowjax computed it:

- `timeCodesPerSecond = framesPerSecond = fps`; frame `k` of the animation (time
  `t0 + k dt`) is time code `start_frame + k`, and `startTimeCode`/`endTimeCode`
  span the frames.
- `metersPerUnit` (default 1: a scene unit is a metre) and `upAxis` (default `"Z"`,
  flowjax's own axes, as Blender's; `"Y"` rotates every position and velocity by -90
  degrees about x, `(x, y, z) -> (x, z, -y)`, for Y-up applications like Houdini).
- Particles: one `UsdGeomPoints` prim, `/World/particles`, with per-frame `points`,
  `velocities` (scene units per second, so motion blur is right at any frame rate),
  `ids` (stable particle ids, for attribute transfer and motion blur across changing
  point counts; also written as the int primvar `primvars:id`, which Blender imports
  as the points' `id` attribute), `widths` (diameters) and `extent`. Only live particles are
  written, so the point count varies between time samples.
- Meshes: one `UsdGeomMesh` per mesh, `/World/meshes/<name>`, triangles with
  `subdivisionScheme = "none"` (USD's default would subdivide them), right-handed
  (counter-clockwise) winding, and time-sampled `points` and `extent`.
- The camera: `/World/camera`, a `UsdGeomCamera` with the same view as the preview
  renderer (36 mm horizontal aperture; the focal length gives the vertical field of
  view). USD writes lens values in tenths of a scene unit (millimetres only for
  centimetre units, `metersPerUnit = 0.01`): with the default metre units a 36 mm
  aperture is `horizontalAperture = 0.36`, which Blender reads as 36 mm.
"""

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .._files._atomic import atomic_write_with

UpAxis = Literal["Z", "Y"]
_APERTURE_MM = 36.0


def require_pxr(owner: str):
    """Import `pxr`, or raise an `ImportError` that names the extra to install."""
    try:
        from pxr import Gf, Sdf, Usd, UsdGeom, Vt  # noqa: F401
    except ImportError as e:
        raise ImportError(
            f"{owner}: USD export needs usd-core, which is not installed; install the extra "
            "with `pip install 'flowjax-design[usd]'` (or `pip install usd-core`)."
        ) from e
    import pxr

    return pxr


def _axes(up_axis: str, owner: str) -> np.ndarray:
    if up_axis == "Z":
        return np.eye(3)
    if up_axis == "Y":
        # Row vectors: p_usd = p @ M, (x, y, z) -> (x, z, -y), a proper rotation.
        return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    raise ValueError(f"{owner}: `up_axis` must be 'Z' or 'Y', got {up_axis!r}.")


def _frames(owner: str, name: str, value, last: int = 3) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[-1] != last:
        raise ValueError(f"{owner}: `{name}` must have shape (T, N, {last}), got {arr.shape}.")
    return arr


def write_usd(
    path: str | os.PathLike,
    *,
    fps: float,
    points: Any = None,
    velocities: Any = None,
    ids: Any = None,
    alive: Any = None,
    widths: float | Any = 0.02,
    meshes: Mapping[str, Any] | None = None,
    camera: Any = None,
    start_frame: int = 1,
    up_axis: UpAxis = "Z",
    meters_per_unit: float = 1.0,
) -> Path:
    """Write particles and meshes, frame by frame, to a USD file (`.usd`, `.usda` or
    `.usdc`), atomically. Needs usd-core (`pip install 'flowjax-design[usd]'`).

    Gates (1994), section 5.1: the particle and model animation goes to the renderer
    as time-sampled geometry. The module docstring of `flowjax._io._usd` and the
    "Export to Blender" tutorial give the conventions (time codes, units, up axis).

    **Arguments:**

    - `path`: the file; `.usda` is text, `.usd` and `.usdc` binary crate.
    - `fps`: frames per second (`1 / dt`).
    - `points`: particle positions, shape `(T, N, 3)`, or `None`.
    - `velocities`: shape `(T, N, 3)`, scene units per second, or `None`.
    - `ids`: stable particle ids, shape `(T, N)` or `(N,)` (default: the column),
      fitting in 32 bits; written as the schema's `ids` and the int primvar `id`.
    - `alive`: shape `(T, N)`, bool; only live particles are written.
    - `widths`: particle diameters, a number or shape `(N,)`.
    - `meshes`: name to [`flowjax.Mesh`][] (vertices `(V, 3)`, or `(T, V, 3)` as
      [`flowjax.advect_mesh`][] returns).
    - `camera`: a [`flowjax.render.Camera`][] to add as `/World/camera`, or `None`;
      its lens values are in tenths of a scene unit, as USD defines them.
    - `start_frame`: the time code of the first frame (1, as Blender and Houdini start).
    - `up_axis`: `"Z"` (flowjax's axes) or `"Y"` (rotated for Y-up applications).
    - `meters_per_unit`: the length of a scene unit in metres.

    **Returns:** `path`, as a `Path`.

    ```python
    flowjax.io.write_usd("particles.usdc", fps=24, points=buf.positions, ids=buf.ids,
                      alive=buf.alive, velocities=velocities)
    ```
    """
    owner = "write_usd"
    pxr = require_pxr(owner)
    Gf, Sdf, Usd, UsdGeom, Vt = pxr.Gf, pxr.Sdf, pxr.Usd, pxr.UsdGeom, pxr.Vt
    path = Path(path)
    if path.suffix not in (".usd", ".usda", ".usdc"):
        raise ValueError(f"{owner}: `path` must end in .usd, .usda or .usdc, got {str(path)!r}.")
    if isinstance(fps, bool) or not np.isfinite(fps) or not fps > 0:
        raise ValueError(f"{owner}: `fps` must be a positive number, got {fps!r}.")
    if not (np.isfinite(meters_per_unit) and meters_per_unit > 0):
        raise ValueError(f"{owner}: `meters_per_unit` must be positive, got {meters_per_unit!r}.")
    if isinstance(start_frame, bool) or not isinstance(start_frame, int | np.integer):
        raise ValueError(f"{owner}: `start_frame` must be an int, got {start_frame!r}.")
    M = _axes(up_axis, owner)
    if points is None and not meshes and camera is None:
        raise ValueError(f"{owner}: nothing to write: give `points`, `meshes` or `camera`.")

    n_frames = 1
    if points is not None:
        pts = _frames(owner, "points", points)
        T, N = pts.shape[:2]
        n_frames = T
        vel = None if velocities is None else _frames(owner, "velocities", velocities)
        if vel is not None and vel.shape != pts.shape:
            raise ValueError(
                f"{owner}: `velocities` must have the shape of `points` {pts.shape}, got "
                f"{vel.shape}."
            )
        live = np.ones((T, N), bool) if alive is None else np.asarray(alive, bool)
        if live.ndim == 1:
            live = np.broadcast_to(live, (T, N))
        if live.shape != (T, N):
            raise ValueError(f"{owner}: `alive` must have shape ({T}, {N}), got {live.shape}.")
        pid = np.arange(N, dtype=np.int64) if ids is None else np.asarray(ids, np.int64)
        if pid.ndim == 1:
            pid = np.broadcast_to(pid, (T, N))
        if pid.shape != (T, N):
            raise ValueError(
                f"{owner}: `ids` must have shape ({T}, {N}) or ({N},), got {pid.shape}."
            )
        if pid.size and not (pid.min() >= -(2**31) and pid.max() < 2**31):
            raise ValueError(
                f"{owner}: `ids` must fit in 32 bits (the `id` primvar), got values from "
                f"{pid.min()} to {pid.max()}."
            )
        w = np.broadcast_to(np.asarray(widths, np.float64), (N,))
        if not np.all(np.isfinite(w) & (w > 0)):
            raise ValueError(f"{owner}: `widths` must be positive.")
        for k in range(T):
            bad = live[k] & ~np.all(np.isfinite(pts[k]), axis=-1)
            if np.any(bad):
                raise ValueError(f"{owner}: live particles of frame {k} have NaN or inf positions.")
    mesh_items = []
    for name, mesh in (meshes or {}).items():
        if not isinstance(name, str) or not name or not Sdf.Path.IsValidIdentifier(name):
            raise ValueError(f"{owner}: mesh name {name!r} is not a valid USD prim name.")
        verts = _frames(owner, f"meshes[{name!r}].vertices", np.asarray(mesh.vertices))
        if not np.all(np.isfinite(verts)):
            raise ValueError(f"{owner}: mesh {name!r} has NaN or inf vertices.")
        if points is not None and verts.shape[0] not in (1, n_frames):
            raise ValueError(
                f"{owner}: mesh {name!r} has {verts.shape[0]} frames, the particles {n_frames}."
            )
        n_frames = max(n_frames, verts.shape[0])
        # Time-sampled when the vertices have a frame axis (even of one frame: a render
        # farm's share of one frame), a default value when they have none.
        timed = np.ndim(mesh.vertices) == 3
        mesh_items.append((name, verts, np.asarray(mesh.faces), timed))

    stage = Usd.Stage.CreateInMemory()
    stage.SetTimeCodesPerSecond(float(fps))
    stage.SetFramesPerSecond(float(fps))
    stage.SetStartTimeCode(float(start_frame))
    stage.SetEndTimeCode(float(start_frame + n_frames - 1))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if up_axis == "Z" else UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, float(meters_per_unit))
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    stage.GetRootLayer().customLayerData = {"creator": "flowjax"}

    def vec3(a: np.ndarray):
        return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray((a @ M).astype(np.float32)))

    if points is not None:
        prim = UsdGeom.Points.Define(stage, "/World/particles")
        p_attr, v_attr = prim.CreatePointsAttr(), prim.CreateVelocitiesAttr()
        i_attr, w_attr, e_attr = (
            prim.CreateIdsAttr(),
            prim.CreateWidthsAttr(),
            prim.CreateExtentAttr(),
        )
        prim.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
        # The ids again as an int primvar `id`: Blender's importer drops the schema's
        # int64 `ids` and reads primvars as attributes (Houdini reads either).
        id_var = UsdGeom.PrimvarsAPI(prim).CreatePrimvar(
            "id", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.vertex
        )
        for k in range(T):
            tc = Usd.TimeCode(start_frame + k)
            sel = live[k]
            p = vec3(pts[k][sel])
            wk = Vt.FloatArray.FromNumpy(np.ascontiguousarray(w[sel].astype(np.float32)))
            p_attr.Set(p, tc)
            i_attr.Set(Vt.Int64Array.FromNumpy(np.ascontiguousarray(pid[k][sel])), tc)
            id_var.Set(Vt.IntArray.FromNumpy(np.ascontiguousarray(pid[k][sel], np.int32)), tc)
            w_attr.Set(wk, tc)
            if vel is not None:
                v_attr.Set(vec3(vel[k][sel]), tc)
            if int(sel.sum()):
                e_attr.Set(UsdGeom.Points.ComputeExtent(p, wk), tc)
            else:
                e_attr.Set(Vt.Vec3fArray([Gf.Vec3f(0.0), Gf.Vec3f(0.0)]), tc)
    if mesh_items:
        UsdGeom.Scope.Define(stage, "/World/meshes")
    for name, verts, faces, timed in mesh_items:
        m = UsdGeom.Mesh.Define(stage, f"/World/meshes/{name}")
        m.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        m.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        m.CreateFaceVertexIndicesAttr(
            Vt.IntArray.FromNumpy(np.ascontiguousarray(faces.reshape(-1).astype(np.int32)))
        )
        p_attr, e_attr = m.CreatePointsAttr(), m.CreateExtentAttr()
        for k, v in enumerate(verts):
            p = vec3(v)
            tc = Usd.TimeCode(start_frame + k) if timed else Usd.TimeCode.Default()
            p_attr.Set(p, tc)
            e_attr.Set(UsdGeom.PointBased.ComputeExtent(p), tc)
    if camera is not None:
        _define_camera(stage, camera, M, pxr, float(meters_per_unit))

    def write(tmp: Path) -> None:
        if not stage.GetRootLayer().Export(str(tmp)):
            raise OSError(f"USD could not export the stage to {tmp}")

    return atomic_write_with(path, write, owner)


def _define_camera(stage, camera, M: np.ndarray, pxr, meters_per_unit: float) -> None:
    Gf, UsdGeom = pxr.Gf, pxr.UsdGeom
    basis = np.asarray(camera.basis(), np.float64) @ M  # right, true_up, forward
    pos = np.asarray(camera.position, np.float64) @ M
    rows = [basis[0], basis[1], -basis[2]]  # the camera looks down its local -z
    mat = Gf.Matrix4d(*[float(x) for r in rows for x in (*r, 0.0)], *[float(x) for x in pos], 1.0)
    cam = UsdGeom.Camera.Define(stage, "/World/camera")
    cam.AddTransformOp().Set(mat)
    aspect = camera.width / camera.height
    if camera.projection == "perspective":
        # Lens values are in tenths of a scene unit: one is `100 * metersPerUnit` mm.
        tenth_mm = 100.0 * meters_per_unit
        vertical = _APERTURE_MM / aspect
        focal = (vertical / 2) / np.tan(np.deg2rad(float(camera.fov)) / 2)
        cam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
        cam.CreateHorizontalApertureAttr(_APERTURE_MM / tenth_mm)
        cam.CreateVerticalApertureAttr(float(vertical) / tenth_mm)
        cam.CreateFocalLengthAttr(float(focal) / tenth_mm)
    else:
        # Orthographic apertures are in tenths of a scene unit.
        h = float(camera.ortho_height) * 10.0
        cam.CreateProjectionAttr(UsdGeom.Tokens.orthographic)
        cam.CreateHorizontalApertureAttr(h * aspect)
        cam.CreateVerticalApertureAttr(h)
    cam.CreateClippingRangeAttr(Gf.Vec2f(float(camera.near), float(camera.far)))
