"""Particles splatted into an image, in JAX (the preview half of Gates 1994, section 5.1)."""

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float

from .._misc import is_concrete
from ._camera import Camera
from ._image import RenderedImage

Kernel = Literal["gaussian", "disc"]
Composite = Literal["weighted", "depth"]
_MIN_PIXEL_RADIUS = 0.9  # below 1: a point at a pixel centre covers just that pixel
# A contribution this faint does not count as covering a pixel (for the depth pass).
_COVER = 1.0 / 256.0


def _device(value, dtype=None) -> Array:
    # Host values go to the device as they are: eagerly, `jnp.asarray(value, dtype)`
    # compiles a conversion program per shape (every frame of a render has its own).
    if isinstance(value, np.ndarray | np.generic | float | int | list | tuple):
        host = np.asarray(value) if dtype is None else np.asarray(value, dtype)
        return jax.device_put(host.astype(jax.dtypes.canonicalize_dtype(host.dtype)))
    return jnp.asarray(value) if dtype is None else jnp.asarray(value, dtype)


def _check_points(owner: str, name: str, value, last: int | None = 3) -> Array:
    arr = _device(value)
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        floating = jnp.result_type(float)
        arr = _device(np.asarray(arr), floating) if is_concrete(arr) else arr.astype(floating)
    if arr.ndim != 2 or (last is not None and arr.shape[1] != last):
        want = f"(N, {last})" if last is not None else "(N, C)"
        raise ValueError(f"{owner}: `{name}` must have shape {want}, got {arr.shape}.")
    return arr


def _per_particle(owner: str, name: str, value, n: int, dtype) -> Array:
    # A number stays one: `_splat` broadcasts it, inside its program.
    arr = _device(value, dtype)
    if arr.ndim == 0:
        return arr
    if arr.shape != (n,):
        raise ValueError(f"{owner}: `{name}` must be a number or shape ({n},), got {arr.shape}.")
    return arr


def _background(owner: str, background, camera: Camera, n_extra: int):
    if background is None:
        return None
    if not isinstance(background, RenderedImage):
        raise ValueError(
            f"{owner}: `background` must be a flowjax.render.RenderedImage, got "
            f"{type(background).__name__}."
        )
    if background.rgba.shape != (camera.height, camera.width, 4):
        raise ValueError(
            f"{owner}: `background` is {background.rgba.shape[1]}x{background.rgba.shape[0]}, "
            f"the camera {camera.width}x{camera.height}."
        )
    return background


def splat_particles(
    camera: Camera,
    positions: Float[ArrayLike, "N 3"],
    colors: Float[ArrayLike, "N 3"] | Float[ArrayLike, "3"] = (1.0, 1.0, 1.0),
    *,
    alive: Bool[ArrayLike, " N"] | None = None,
    radius: float | Float[ArrayLike, " N"] = 0.02,
    opacity: float | Float[ArrayLike, " N"] = 0.8,
    kernel: Kernel = "gaussian",
    composite: Composite = "weighted",
    max_pixel_radius: int = 3,
    attributes: Float[ArrayLike, "N C"] | None = None,
    background: RenderedImage | None = None,
) -> RenderedImage:
    """Draw particles as camera-facing splats, with depth and alpha.

    Each particle is a disc of `radius` scene units facing the camera, so it shrinks
    with distance in perspective; its radius in pixels is kept between 0.9 and
    `max_pixel_radius`. Each particle touches a fixed `S x S` window of pixels (static
    shapes, jit-compiled scatters): `S = 2 max_pixel_radius` inside `jit`, and
    otherwise the smallest size that holds the largest particle (`S = 2` for particles
    under a pixel in radius), which changes the cost but not the picture.
    Coverage is sampled at pixel centres: `"disc"` covers a pixel fully inside the
    radius; `"gaussian"` falls off as `exp(-r^2 / 2 sigma^2)` with
    `sigma = radius / 2.5`, cut at the radius. A particle's alpha at a pixel is
    `opacity` times its coverage.

    Compositing (both are independent of the order of the particles):

    - `"weighted"`: weighted blended order-independent transparency (McGuire and
      Bavoil 2013, eq. 6): colour `sum(c a w) / sum(a w)` with the depth weight
      `w = (near / depth)^4` (nearer particles dominate the colour), alpha
      `1 - prod(1 - a)`. Good for clouds of many translucent particles.
    - `"depth"`: a depth test: each pixel shows the nearest particle that covers it
      (ties go to the higher index), with its alpha.

    The depth pass holds the depth of the nearest particle covering a pixel, and the
    camera's `far` where none does. With a `background` (for example a mesh from
    [`flowjax.render.rasterize_mesh`][]), particles behind its depth are hidden and the
    result is composited over it.

    **Arguments:**

    - `camera`: a [`flowjax.render.Camera`][].
    - `positions`: shape `(N, 3)`.
    - `colors`: scene-linear RGB, shape `(N, 3)` or `(3,)` (see
      [`flowjax.render.particle_colors`][]).
    - `alive`: shape `(N,)`; particles where it is false are not drawn (as the
      `alive` of a [`flowjax.ParticleBuffer`][]).
    - `radius`, `opacity`: numbers or shape `(N,)`.
    - `kernel`: `"gaussian"` or `"disc"`.
    - `composite`: `"weighted"` or `"depth"`.
    - `max_pixel_radius`: int >= 1 (static): the largest splat radius in pixels.
    - `attributes`: extra per-particle values, shape `(N, C)`, composited like the
      colour and returned unpremultiplied in `extra` (0 where nothing is drawn): the
      motion-vector pass uses this.
    - `background`: a [`flowjax.render.RenderedImage`][] of the camera's size, or `None`.

    **Returns:** a [`flowjax.render.RenderedImage`][].

    ```python
    camera = flowjax.render.Camera([0, -5, 1], [0, 0, 1], fov=40, width=640, height=360)
    image = flowjax.render.splat_particles(camera, buffer.positions, alive=buffer.alive)
    flowjax.io.write_render_exr("frame_0001.exr", image)
    ```
    """
    owner = "splat_particles"
    if not isinstance(camera, Camera):
        raise ValueError(
            f"{owner}: `camera` must be a flowjax.render.Camera, got {type(camera).__name__}."
        )
    x = _check_points(owner, "positions", positions)
    n = x.shape[0]
    c = _device(colors, x.dtype)
    if c.shape not in ((n, 3), (3,)):
        raise ValueError(f"{owner}: `colors` must have shape ({n}, 3) or (3,), got {c.shape}.")
    live = None if alive is None else _device(alive)
    if live is not None and (live.shape != (n,) or live.dtype != jnp.bool_):
        raise ValueError(
            f"{owner}: `alive` must be a bool array of shape ({n},), got {live.shape} {live.dtype}."
        )
    r = _per_particle(owner, "radius", radius, n, x.dtype)
    o = _per_particle(owner, "opacity", opacity, n, x.dtype)
    if kernel not in ("gaussian", "disc"):
        raise ValueError(f"{owner}: `kernel` must be 'gaussian' or 'disc', got {kernel!r}.")
    if composite not in ("weighted", "depth"):
        raise ValueError(f"{owner}: `composite` must be 'weighted' or 'depth', got {composite!r}.")
    if (
        isinstance(max_pixel_radius, bool)
        or not isinstance(max_pixel_radius, int)
        or (max_pixel_radius < 1)
    ):
        raise ValueError(
            f"{owner}: `max_pixel_radius` must be an int >= 1, got {max_pixel_radius!r}."
        )
    if attributes is None:
        attrs = jax.device_put(np.zeros((n, 0), x.dtype))
    else:
        attrs = _check_points(owner, "attributes", attributes, last=None)
        if attrs.shape[0] != n:
            raise ValueError(f"{owner}: `attributes` must have {n} rows, got {attrs.shape[0]}.")
    bg = _background(owner, background, camera, attrs.shape[1])
    size = 2 * max_pixel_radius
    if is_concrete(x) and is_concrete(r) and is_concrete(camera.position):
        largest = float(_largest_radius(camera, x, live, r))
        size = int(min(size, max(2, np.ceil(2 * largest))))
    return _splat(camera, x, c, live, r, o, attrs, bg, kernel, composite, max_pixel_radius, size)


@eqx.filter_jit
def _visible_radius(camera, x, live, r):
    _, d = camera.project(x)
    ok = live & jnp.isfinite(d) & (d >= camera.near) & (d <= camera.far)
    return ok, r * camera.pixel_scale(jnp.where(ok, d, 1.0))


@eqx.filter_jit
def _largest_radius(camera, x, live, r):
    live = jnp.ones(x.shape[:1], bool) if live is None else live
    ok, rpx = _visible_radius(camera, x, live, jnp.broadcast_to(r, x.shape[:1]))
    return jnp.max(jnp.where(ok, rpx, 0.0), initial=0.0)


def _coverage(kernel, dtype, xy, rpx, px, py):
    """The kernel's weight at the centre of pixel `(py, px)` for a splat at `xy` of radius
    `rpx` pixels (all broadcast together; `xy` has a trailing axis of 2)."""
    dist2 = (px + 0.5 - xy[..., 0]) ** 2 + (py + 0.5 - xy[..., 1]) ** 2
    inside_disc = dist2 <= rpx**2
    if kernel == "disc":
        return inside_disc.astype(dtype)
    sigma = rpx / 2.5
    return jnp.where(inside_disc, jnp.exp(-0.5 * dist2 / sigma**2), 0.0)


@eqx.filter_jit
def _splat(camera, x, c, live, r, o, attrs, bg, kernel, composite, R, S):
    n = x.shape[0]
    c, r, o = jnp.broadcast_to(c, (n, 3)), jnp.broadcast_to(r, (n,)), jnp.broadcast_to(o, (n,))
    live = jnp.ones((n,), bool) if live is None else live
    H, W = camera.height, camera.width
    P = H * W  # pixels; index P is off the image and dropped by the scatters
    dtype = x.dtype
    far = camera.far.astype(dtype)
    xy, d = camera.project(x)
    ok = live & jnp.isfinite(d) & (d >= camera.near) & (d <= far) & jnp.all(jnp.isfinite(xy), -1)
    xy = jnp.where(ok[:, None], xy, 0.0)
    index = jnp.arange(x.shape[0], dtype=jnp.int32)
    safe_d = jnp.where(ok, d, 1.0)
    # A window of S pixels per axis starting at floor(x - (S - 1) / 2) holds every pixel
    # centre within S / 2 of x: the radius is clipped to that.
    rpx = jnp.clip(r * camera.pixel_scale(safe_d), _MIN_PIXEL_RADIUS, min(R, S / 2))
    base = jnp.floor(xy - (S - 1) / 2).astype(jnp.int32)
    bg_depth = jnp.full((P,), far, dtype) if bg is None else bg.depth.reshape(-1)

    # The S^2 window offsets are visited by a loop, each offset scattering one
    # contribution per particle. One scatter of all N S^2 contributions at once would
    # need (S^2, N) arrays flattened to (N S^2,), which XLA on CPU lowers to slow scalar
    # copies that recompute the whole fused expression per element (about 10x the cost
    # of the loop); a loop of (N,)-shaped scatters updates its accumulators in place.
    def contribution(j):
        """Pixel index (P where nothing is drawn) and alpha of every particle at offset j."""
        px = base[:, 0] + j % S
        py = base[:, 1] + j // S
        w = _coverage(kernel, dtype, xy, rpx, px, py)
        on_image = (px >= 0) & (px < W) & (py >= 0) & (py < H)
        cover = ok & on_image & (w > _COVER)
        pixel = jnp.where(cover, py * W + px, P)
        if bg is not None:
            # Hidden behind the background (an opaque mesh): not drawn at all.
            hidden = d > bg_depth.at[pixel].get(mode="fill", fill_value=np.inf)
            pixel = jnp.where(hidden, P, pixel)
        return pixel, jnp.clip(o * w, 0.0, 1.0 - 1e-6)

    def over_window(step, init):
        return lax.fori_loop(0, S * S, lambda j, carry: step(*contribution(j), carry), init)

    C = attrs.shape[1]
    if composite == "weighted":
        # Scale-free depth weight: twice as far counts 16 times less in the colour.
        zw = jnp.maximum((camera.near / d) ** 4, 1e-30)
        # Everything but alpha is per particle, so it is built once, not per offset.
        weighted_payload = zw[:, None] * jnp.concatenate([c, attrs, jnp.ones_like(zw)[:, None]], -1)

        def weighted(pixel, alpha, carry):
            acc, log_t, depth = carry
            acc = acc.at[pixel].add(alpha[:, None] * weighted_payload, mode="drop")
            log_t = log_t.at[pixel].add(jnp.log1p(-alpha), mode="drop")
            return acc, log_t, depth.at[pixel].min(d, mode="drop")

        acc, log_t, depth = over_window(
            weighted,
            (
                jnp.zeros((P, 3 + C + 1), dtype),
                jnp.zeros((P,), dtype),
                jnp.full((P,), far, dtype),
            ),
        )
        denom = acc[:, 3 + C]
        has = denom > 0
        a_p = jnp.where(has, -jnp.expm1(log_t), 0.0)
        safe = jnp.where(has, denom, 1.0)
        rgb = jnp.where(has[:, None], acc[:, :3] / safe[:, None], 0.0) * a_p[:, None]
        extra = jnp.where(has[:, None], acc[:, 3 : 3 + C] / safe[:, None], 0.0)
    else:
        zbuf = over_window(lambda pixel, _, z: z.at[pixel].min(d, mode="drop"), bg_depth)

        def nearest(pixel, _, winner):
            front = d <= zbuf.at[pixel].get(mode="fill", fill_value=-np.inf)
            return winner.at[jnp.where(front, pixel, P)].max(index, mode="drop")

        winner = over_window(nearest, jnp.full((P,), -1, jnp.int32))
        # Each pixel shows one particle, so its colour is that particle's splat evaluated
        # at the pixel: a gather, not another pass over the windows. Pixels showing none
        # gather a row of zeros appended after the last particle (valid for N = 0 too).
        has = winner >= 0
        p = jnp.where(has, winner, x.shape[0])

        def at_winner(v):
            return jnp.concatenate([v, jnp.zeros((1, *v.shape[1:]), v.dtype)])[p]

        row, col = jnp.divmod(jnp.arange(P, dtype=jnp.int32), W)
        w = _coverage(kernel, dtype, at_winner(xy), at_winner(rpx), col, row)
        a_p = jnp.where(has, jnp.clip(at_winner(o) * w, 0.0, 1.0 - 1e-6), 0.0)
        rgb = jnp.where(has[:, None], at_winner(c) * a_p[:, None], 0.0)
        extra = jnp.where(has[:, None], at_winner(attrs), 0.0)
        depth = jnp.where(has, zbuf, far)

    rgba = jnp.concatenate([rgb, a_p[:, None]], axis=-1)
    if bg is not None:
        under = bg.rgba.reshape(-1, 4)
        rgba = rgba + (1.0 - a_p[:, None]) * under
        depth = jnp.minimum(depth, bg_depth)
        if bg.extra is not None and bg.extra.shape[-1] == C:
            extra = jnp.where(has[:, None], extra, bg.extra.reshape(-1, C))
    return RenderedImage(
        rgba.reshape(H, W, 4),
        depth.reshape(H, W),
        extra.reshape(H, W, C) if C else None,
    )
