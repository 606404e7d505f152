"""Triangle meshes rasterized with a z-buffer and Lambert shading, in JAX."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from .._mesh import Mesh
from .._misc import is_concrete
from ._camera import Camera
from ._image import RenderedImage

# Face-window contributions evaluated per scan step: bounds the memory of large windows.
_CHUNK_CONTRIBUTIONS = 1 << 21
# Depths within this many ulps of the nearest count as the nearest (see `face_pass`).
_DEPTH_ULPS = 16


def _window(camera: Camera, tri_xy: np.ndarray, ok: np.ndarray) -> tuple[int, int]:
    # The smallest power-of-two window that holds every drawn face's pixel bounding box,
    # so that faces never get clipped and similar meshes share one compilation.
    if not np.any(ok):
        return 1, 1
    lo = np.ceil(tri_xy.min(axis=1) - 0.5)
    hi = np.floor(tri_xy.max(axis=1) - 0.5)
    lo = np.clip(lo, 0, [camera.width - 1, camera.height - 1])
    hi = np.clip(hi, 0, [camera.width - 1, camera.height - 1])
    span = np.max((hi - lo + 1)[ok], axis=0)
    sx, sy = (
        int(min(2 ** int(np.ceil(np.log2(max(s, 1)))), lim))
        for s, lim in zip(span, (camera.width, camera.height))
    )
    return sx, sy


def rasterize_mesh(
    camera: Camera,
    mesh: Mesh,
    color: Float[ArrayLike, "3"] | Float[ArrayLike, "F 3"] = (0.8, 0.8, 0.8),
    *,
    light: Float[ArrayLike, "3"] | None = None,
    ambient: float = 0.15,
    two_sided: bool = True,
) -> RenderedImage:
    """Draw a triangle mesh, opaque, with a z-buffer and flat Lambert shading.

    Each face is sampled at the pixel centres inside it (no antialiasing: a preview).
    Depth is interpolated perspective-correctly (linearly in `1 / depth` across the
    image; linearly for an orthographic camera) and the nearest face wins each pixel.
    A face's colour is `color * (ambient + (1 - ambient) * max(0, n . l))` for its unit
    normal `n` (from the counter-clockwise winding of [`flowjax.Mesh`][]; turned to face
    the camera when `two_sided`) and the unit direction `l` towards the light. Faces
    with a corner outside `[near, far]` are not drawn (no clipping).

    Faces are processed in windows the size of the largest face's bounding box (a
    power of two of pixels, computed from the concrete vertices), so the cost is
    `faces x window`; inside `jit`, where the vertices are traced, the window is the
    whole image.

    **Arguments:**

    - `camera`: a [`flowjax.render.Camera`][].
    - `mesh`: a [`flowjax.Mesh`][] with vertices of shape `(V, 3)` (one frame).
    - `color`: scene-linear RGB, shape `(3,)` or one per face `(F, 3)`.
    - `light`: the direction towards the light, shape `(3,)`; default a headlight
      (towards the camera).
    - `ambient`: the shading floor, in `[0, 1]`.
    - `two_sided`: light back faces as front faces.

    **Returns:** a [`flowjax.render.RenderedImage`][] (alpha 1 where a face is drawn).

    ```python
    image = flowjax.render.rasterize_mesh(camera, mesh, (0.9, 0.3, 0.2), light=[1, -1, 2])
    image = flowjax.render.splat_particles(camera, positions, background=image)
    ```
    """
    owner = "rasterize_mesh"
    if not isinstance(camera, Camera):
        raise ValueError(
            f"{owner}: `camera` must be a flowjax.render.Camera, got {type(camera).__name__}."
        )
    if not isinstance(mesh, Mesh):
        raise ValueError(f"{owner}: `mesh` must be a flowjax.Mesh, got {type(mesh).__name__}.")
    if mesh.vertices.ndim != 2:
        raise ValueError(
            f"{owner}: `mesh` must have vertices of shape (V, 3), got {mesh.vertices.shape}; "
            "pass one frame (`mesh.frame(k)`)."
        )
    nf = mesh.num_faces
    col = jnp.asarray(color, mesh.vertices.dtype)
    if col.shape == (3,):
        col = jnp.broadcast_to(col, (nf, 3))
    if col.shape != (nf, 3):
        raise ValueError(f"{owner}: `color` must have shape (3,) or ({nf}, 3), got {col.shape}.")
    if light is None:
        light_dir = None
    else:
        light_dir = jnp.asarray(light, mesh.vertices.dtype)
        if light_dir.shape != (3,):
            raise ValueError(f"{owner}: `light` must have shape (3,), got {light_dir.shape}.")
        if is_concrete(light_dir) and not np.linalg.norm(np.asarray(light_dir)) > 0:
            raise ValueError(f"{owner}: `light` must be nonzero.")
    if not 0.0 <= float(ambient) <= 1.0:
        raise ValueError(f"{owner}: `ambient` must be in [0, 1], got {ambient!r}.")
    if is_concrete(mesh.vertices):
        tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
        xy, d = (np.asarray(a) for a in camera.project(jnp.asarray(tri)))
        near, far = float(camera.near), float(camera.far)
        ok = np.all((d >= near) & (d <= far) & np.isfinite(xy).all(-1), axis=1)
        window = _window(camera, xy, ok)
    else:
        window = (camera.width, camera.height)
    return _raster(camera, mesh, col, light_dir, float(ambient), bool(two_sided), window)


@eqx.filter_jit
def _raster(camera, mesh, col, light_dir, ambient, two_sided, window):
    H, W = camera.height, camera.width
    sx, sy = window
    dtype = mesh.vertices.dtype
    far = camera.far.astype(dtype)
    tri = mesh.vertices[mesh.faces]  # (F, 3, 3)
    xy, d = camera.project(tri)  # (F, 3, 2), (F, 3)
    e1 = xy[:, 1] - xy[:, 0]
    e2 = xy[:, 2] - xy[:, 0]
    area2 = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]  # twice the signed pixel area
    ok = (
        jnp.all((d >= camera.near) & (d <= far), axis=1)
        & jnp.all(jnp.isfinite(xy), axis=(1, 2))
        & (jnp.abs(area2) > 0)
    )
    lo = jnp.clip(jnp.ceil(jnp.min(xy, axis=1) - 0.5), 0, jnp.array([W - 1, H - 1])).astype(
        jnp.int32
    )
    nf = tri.shape[0]
    per = sx * sy
    chunk = max(1, min(nf, _CHUNK_CONTRIBUTIONS // per))
    n_chunks = -(-nf // chunk)
    pad = n_chunks * chunk - nf
    ix, iy = (a.reshape(-1) for a in np.meshgrid(np.arange(sx), np.arange(sy), indexing="xy"))
    safe_area = jnp.where(ok, area2, 1.0)
    inv_d = 1.0 / jnp.where(ok[:, None], d, 1.0)

    def padded(a, fill):
        return jnp.concatenate([a, jnp.full((pad, *a.shape[1:]), fill, a.dtype)]).reshape(
            n_chunks, chunk, *a.shape[1:]
        )

    chunks = (
        padded(xy, 0.0),
        padded(d, 1.0),
        padded(inv_d, 1.0),
        padded(safe_area, 1.0),
        padded(ok, False),
        padded(lo, 0),
        padded(jnp.arange(nf, dtype=jnp.int32), -1),
    )

    def fragments(c):
        cxy, cd, cinv, carea, cok, clo, _ = c
        px = clo[:, 0:1] + ix[None]
        py = clo[:, 1:2] + iy[None]
        p = jnp.stack([px + 0.5, py + 0.5], axis=-1)  # (chunk, per, 2)

        def edge(a, b):
            ab = b - a
            ap = p - a[:, None, :]
            return ab[:, None, 0] * ap[..., 1] - ab[:, None, 1] * ap[..., 0]

        # Barycentrics from the edge functions, normalized by the signed area so that
        # either winding gives weights in [0, 1] inside.
        b0 = edge(cxy[:, 1], cxy[:, 2]) / carea[:, None]
        b1 = edge(cxy[:, 2], cxy[:, 0]) / carea[:, None]
        b2 = edge(cxy[:, 0], cxy[:, 1]) / carea[:, None]
        inside = (b0 >= 0) & (b1 >= 0) & (b2 >= 0) & cok[:, None] & (px < W) & (py < H)
        if camera.projection == "perspective":
            depth = 1.0 / (b0 * cinv[:, 0:1] + b1 * cinv[:, 1:2] + b2 * cinv[:, 2:3])
        else:
            depth = b0 * cd[:, 0:1] + b1 * cd[:, 1:2] + b2 * cd[:, 2:3]
        inside = inside & jnp.isfinite(depth)
        pixel = jnp.where(inside, py * W + px, H * W)
        return pixel.reshape(-1), depth.reshape(-1)

    def depth_pass(zbuf, c):
        pixel, depth = fragments(c)
        return zbuf.at[pixel].min(depth, mode="drop"), None

    zbuf, _ = jax.lax.scan(depth_pass, jnp.full((H * W,), jnp.inf, dtype), chunks)

    def face_pass(winner, c):
        pixel, depth = fragments(c)
        face = jnp.repeat(c[6], per)
        # The depth is computed again here, and a compiler may fuse the two passes
        # differently (an FMA in one and not the other): allow a few ulps, or a face
        # loses its own pixels. Faces that close in depth are z-fighting anyway, and the
        # highest face index wins them, as it wins exact ties.
        nearest = zbuf.at[pixel].get(mode="fill", fill_value=-np.inf)
        front = depth <= nearest + _DEPTH_ULPS * jnp.finfo(dtype).eps * jnp.abs(nearest)
        return winner.at[jnp.where(front, pixel, H * W)].max(face, mode="drop"), None

    winner, _ = jax.lax.scan(face_pass, jnp.full((H * W,), -1, jnp.int32), chunks)

    n = jnp.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = n / jnp.where(
        jnp.linalg.norm(n, axis=-1, keepdims=True) > 0,
        jnp.linalg.norm(n, axis=-1, keepdims=True),
        1.0,
    )
    if camera.projection == "perspective":
        to_eye = camera.position - jnp.mean(tri, axis=1)
    else:
        to_eye = jnp.broadcast_to(-camera.basis()[2], n.shape)
    if two_sided:
        n = jnp.where(jnp.sum(n * to_eye, axis=-1, keepdims=True) < 0, -n, n)
    if light_dir is None:
        to_light = -camera.basis()[2]
    else:
        to_light = light_dir / jnp.linalg.norm(light_dir)
    shade = col * (ambient + (1.0 - ambient) * jnp.maximum(n @ to_light, 0.0))[:, None]
    has = winner >= 0
    rgb = jnp.where(has[:, None], shade[jnp.maximum(winner, 0)], 0.0)
    rgba = jnp.concatenate([rgb, has[:, None].astype(dtype)], axis=-1)
    depth = jnp.where(has, zbuf, far)
    return RenderedImage(rgba.reshape(H, W, 4), depth.reshape(H, W), None)
