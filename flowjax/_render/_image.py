"""The result of a preview render: premultiplied linear RGBA with a depth pass."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float


class RenderedImage(eqx.Module):
    """A rendered preview image.

    **Fields:**

    - `rgba`: shape `(height, width, 4)`: scene-linear colour **premultiplied** by alpha
      (the OpenEXR convention), row 0 at the top of the image.
    - `depth`: shape `(height, width)`: the depth along the view
      (`Camera.project`) of the nearest visible surface or particle; the
      camera's `far` where nothing was drawn (alpha 0).
    - `extra`: shape `(height, width, C)`: attribute channels carried through the same
      compositing as the colour (for example motion vectors), or `None`.

    ```python
    image = flowjax.render.splat_particles(camera, positions)
    image.rgba.shape, image.depth.shape  # (360, 640, 4), (360, 640)
    flowjax.io.write_png("preview.png", image)
    ```
    """

    rgba: Float[Array, "h w 4"]
    depth: Float[Array, "h w"]
    extra: Float[Array, "h w c"] | None = None

    @property
    def alpha(self) -> Float[Array, "h w"]:
        """The coverage, shape `(height, width)`."""
        return self.rgba[..., 3]

    def to_srgb8(self) -> np.ndarray:
        """The image as 8-bit sRGB with straight (not premultiplied) alpha, shape
        `(height, width, 4)`, `uint8`: what a PNG holds."""
        rgba = np.asarray(self.rgba, dtype=np.float64)
        a = rgba[..., 3:4]
        rgb = np.where(a > 0, rgba[..., :3] / np.where(a > 0, a, 1.0), 0.0)
        srgb = linear_to_srgb(np.clip(rgb, 0.0, 1.0))
        out = np.concatenate([srgb, np.clip(a, 0.0, 1.0)], axis=-1)
        return np.round(out * 255.0).astype(np.uint8)


def srgb_to_linear(c):
    """The sRGB transfer function, inverted (IEC 61966-2-1): display values in `[0, 1]` to
    scene-linear."""
    c = jnp.asarray(c) if not isinstance(c, np.ndarray) else c
    xp = np if isinstance(c, np.ndarray) else jnp
    return xp.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c):
    """The sRGB transfer function (IEC 61966-2-1): scene-linear in `[0, 1]` to display."""
    xp = np if isinstance(c, np.ndarray) else jnp
    c = xp.clip(c, 0.0, None)
    return xp.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)
