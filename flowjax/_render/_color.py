"""Colours for particles (by speed, age or id) and screen-space motion vectors."""

import functools

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._misc import filter_jit
from ._camera import Camera
from ._image import srgb_to_linear


@functools.cache
def _lut(name: str) -> np.ndarray:
    import matplotlib

    try:
        cmap = matplotlib.colormaps[name]
    except KeyError:
        raise ValueError(
            f"particle_colors: unknown `colormap` {name!r}; use a matplotlib colormap name "
            "such as 'viridis', 'magma' or 'coolwarm'."
        ) from None
    return np.asarray(cmap(np.linspace(0.0, 1.0, 256))[:, :3], dtype=np.float64)


def particle_colors(
    values: Float[ArrayLike, " N"],
    *,
    colormap: str = "viridis",
    vmin: float | None = None,
    vmax: float | None = None,
) -> Float[Array, "N 3"]:
    """Scene-linear RGB colours for per-particle values (speed, age, ...) through a
    matplotlib colormap.

    Values are mapped linearly from `[vmin, vmax]` (default: their range) to the
    colormap, whose display (sRGB) colours are converted to scene-linear for the
    renderer, so a PNG of a render shows the colormap's own colours.

    **Arguments:**

    - `values`: shape `(N,)`.
    - `colormap`: a matplotlib colormap name.
    - `vmin`, `vmax`: the value range (a constant range keeps colours steady across
      the frames of a sequence).

    **Returns:** shape `(N, 3)`.

    ```python
    speed = jnp.linalg.norm(flowjax.sample(field, positions, t), axis=-1)
    colors = flowjax.render.particle_colors(speed, vmin=0.0, vmax=2.0)
    ```
    """
    v = jnp.asarray(values)
    if v.ndim != 1:
        raise ValueError(f"particle_colors: `values` must have shape (N,), got {v.shape}.")
    lut = jnp.asarray(srgb_to_linear(_lut(colormap)), jnp.result_type(float))
    lo = jnp.min(v) if vmin is None else jnp.asarray(vmin, lut.dtype)
    hi = jnp.max(v) if vmax is None else jnp.asarray(vmax, lut.dtype)
    span = jnp.where(hi > lo, hi - lo, 1.0)
    u = jnp.clip((v - lo) / span, 0.0, 1.0) * 255.0
    i = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, 254)
    f = (u - i)[:, None]
    return lut[i] * (1 - f) + lut[i + 1] * f


# One compiled program per shape (eagerly, each of the operations below would be a program
# of its own, ~20 ms each, on every render's first frame).
@filter_jit
def id_colors(ids: Int[ArrayLike, " N"]) -> Float[Array, "N 3"]:
    """A distinct, stable colour per particle id (a golden-ratio walk around the hue
    circle), scene-linear RGB of shape `(N, 3)`: the same particle keeps its colour in
    every frame whatever slot it sits in.

    ```python
    colors = flowjax.render.id_colors(buffer.ids)  # a ParticleBuffer's ids, one frame
    ```
    """
    ids = jnp.asarray(ids)
    if ids.ndim != 1:
        raise ValueError(f"id_colors: `ids` must have shape (N,), got {ids.shape}.")
    h = jnp.mod(ids.astype(jnp.result_type(float)) * 0.618033988749895, 1.0)
    # HSV to RGB at saturation 0.65, value 0.95.
    k = jnp.mod(jnp.array([5.0, 3.0, 1.0]) + h[:, None] * 6.0, 6.0)
    rgb = 0.95 - 0.95 * 0.65 * jnp.clip(jnp.minimum(k, 4.0 - k), 0.0, 1.0)
    return srgb_to_linear(rgb)


@filter_jit
def motion_vectors(
    camera: Camera,
    current: Float[ArrayLike, "N 3"],
    previous: Float[ArrayLike, "N 3"] | None = None,
    next: Float[ArrayLike, "N 3"] | None = None,
) -> Float[Array, "N 4"]:
    """Screen-space motion of particles between frames, in Nuke's `forward`/`backward`
    convention: `(forward.u, forward.v, backward.u, backward.v)` per particle.

    `forward` is the motion in pixels from this frame to the next, `backward` from
    this frame to the previous one; `u` is positive to the right and `v` positive
    **up** (Nuke's pixel axes, y up), so a particle moving up the screen has
    `forward.v > 0`. A missing neighbour frame gives zero motion; so does a neighbour
    behind the camera.

    **Arguments:**

    - `camera`: a [`flowjax.render.Camera`][].
    - `current`: particle positions at this frame, shape `(N, 3)`.
    - `previous`, `next`: the same particles (same rows) at the neighbouring frames.

    **Returns:** shape `(N, 4)`, pixels per frame.

    ```python
    mv = flowjax.render.motion_vectors(camera, positions[k], positions[k - 1], positions[k + 1])
    image = flowjax.render.splat_particles(camera, positions[k], composite="depth", attributes=mv)
    flowjax.io.write_render_exr("motion.exr", image, pixel_type="float",
                             extra_channels=("forward.u", "forward.v", "backward.u", "backward.v"))
    ```
    """
    cur = jnp.asarray(current)
    if cur.ndim != 2 or cur.shape[1] != 3:
        raise ValueError(f"motion_vectors: `current` must have shape (N, 3), got {cur.shape}.")
    xy0, d0 = camera.project(cur)

    def delta(other, name):
        if other is None:
            return jnp.zeros((cur.shape[0], 2), cur.dtype)
        o = jnp.asarray(other, cur.dtype)
        if o.shape != cur.shape:
            raise ValueError(
                f"motion_vectors: `{name}` must have the shape of `current` {cur.shape}, "
                f"got {o.shape}."
            )
        xy1, d1 = camera.project(o)
        good = (d1 > camera.near) & (d0 > camera.near)
        uv = jnp.stack([xy1[:, 0] - xy0[:, 0], -(xy1[:, 1] - xy0[:, 1])], axis=-1)
        return jnp.where(good[:, None], uv, 0.0)

    return jnp.concatenate([delta(next, "next"), delta(previous, "previous")], axis=-1)
