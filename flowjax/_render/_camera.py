"""A pinhole or orthographic camera: where the preview renderer and motion vectors look from."""

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._misc import compiled_at_top_level

Projection = Literal["perspective", "orthographic"]
_PROJECTIONS = ("perspective", "orthographic")


def _vector(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"Camera: `{name}` must be a finite vector of shape (3,), got {value!r}.")
    return arr


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"Camera: `{name}` must be a positive int, got {value!r}.")
    return int(value)


class Camera(eqx.Module):
    """A camera: where the preview renderer, the motion-vector pass and the USD export look
    from (Gates 1994, section 5.1: the flow is previewed through a camera before the
    particles and models go to the renderer).

    The camera sits at `position` and looks at `target`; `up` fixes the roll (it need
    not be at right angles to the view direction, only not parallel to it). The camera
    frame is `forward = normalize(target - position)`,
    `right = normalize(forward x up)`, `true_up = right x forward`.

    Image conventions (those of EXR and PNG files): pixel `(row, column)` covers
    `[column, column + 1) x [row, row + 1)` in continuous pixel coordinates `(x, y)`,
    `x` to the right from the left edge, `y` **down** from the top edge, so the
    centre of pixel `(i, j)` is `(j + 0.5, i + 0.5)`. Pixels are square.

    - `"perspective"`: a pinhole with vertical field of view `fov` (degrees); a point
      at camera coordinates `(a, b, d)` (along right, true up, forward) lands at
      `x = width / 2 + f a / d`, `y = height / 2 - f b / d`, with the focal length in
      pixels `f = (height / 2) / tan(fov / 2)`.
    - `"orthographic"`: parallel projection; the image spans `ortho_height` scene
      units vertically: `x = width / 2 + s a`, `y = height / 2 - s b`,
      `s = height / ortho_height`.

    In both, the depth of a point is `d`, its distance along the viewing direction
    (camera-space `z`, not the distance to the eye), and only points with
    `near <= d <= far` are drawn.

    **Arguments:**

    - `position`, `target`, `up`: shape `(3,)`.
    - `fov`: vertical field of view in degrees, in `(0, 180)` (perspective).
    - `width`, `height`: the image size in pixels (static: changing them recompiles).
    - `near`, `far`: the depth range, `0 < near < far`.
    - `projection`: `"perspective"` or `"orthographic"`.
    - `ortho_height`: the height of the view in scene units (orthographic).

    ```python
    camera = flowjax.render.Camera(position=[4, -6, 3], target=[0, 0, 0.5], up=[0, 0, 1],
                            fov=40, width=640, height=360)
    xy, depth = camera.project(jnp.array([[0.0, 0.0, 0.5]]))  # the centre of the image
    ```
    """

    position: Float[Array, "3"]
    target: Float[Array, "3"]
    up: Float[Array, "3"]
    fov: Float[Array, ""]
    near: Float[Array, ""]
    far: Float[Array, ""]
    ortho_height: Float[Array, ""]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    projection: str = eqx.field(static=True)

    def __init__(
        self,
        position: Float[ArrayLike, "3"] = (0.0, -5.0, 0.0),
        target: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0),
        up: Float[ArrayLike, "3"] = (0.0, 0.0, 1.0),
        fov: float = 40.0,
        width: int = 640,
        height: int = 360,
        near: float = 0.01,
        far: float = 1000.0,
        projection: Projection = "perspective",
        ortho_height: float = 2.0,
    ):
        position = _vector(position, "position")
        target = _vector(target, "target")
        up = _vector(up, "up")
        forward = target - position
        if np.linalg.norm(forward) == 0:
            raise ValueError("Camera: `position` and `target` must differ.")
        forward = forward / np.linalg.norm(forward)
        right = np.cross(forward, up)
        if np.linalg.norm(right) < 1e-6 * max(np.linalg.norm(up), 1e-30):
            raise ValueError(
                f"Camera: `up` {up.tolist()} must not be parallel to the view direction "
                f"{forward.tolist()} (from `position` to `target`)."
            )
        if projection not in _PROJECTIONS:
            raise ValueError(
                f"Camera: `projection` must be 'perspective' or 'orthographic', got {projection!r}."
            )
        for name, v in (("fov", fov), ("near", near), ("far", far), ("ortho_height", ortho_height)):
            if isinstance(v, bool) or not np.isfinite(v) or not v > 0:
                raise ValueError(f"Camera: `{name}` must be a positive number, got {v!r}.")
        if not fov < 180:
            raise ValueError(f"Camera: `fov` must be below 180 degrees, got {fov!r}.")
        if not near < far:
            raise ValueError(f"Camera: `near` must be below `far`, got near={near}, far={far}.")
        dtype = jnp.result_type(float)
        self.position = jnp.asarray(position, dtype)
        self.target = jnp.asarray(target, dtype)
        self.up = jnp.asarray(up, dtype)
        self.fov = jnp.asarray(fov, dtype)
        self.near = jnp.asarray(near, dtype)
        self.far = jnp.asarray(far, dtype)
        self.ortho_height = jnp.asarray(ortho_height, dtype)
        self.width = _positive_int(width, "width")
        self.height = _positive_int(height, "height")
        self.projection = projection

    def basis(self) -> Float[Array, "3 3"]:
        """The rows `right`, `true_up`, `forward` (orthonormal, right-handed with
        `right x true_up = -forward`, as a camera looking down its `-z` axis)."""
        forward = self.target - self.position
        forward = forward / jnp.linalg.norm(forward)
        right = jnp.cross(forward, self.up)
        right = right / jnp.linalg.norm(right)
        true_up = jnp.cross(right, forward)
        return jnp.stack([right, true_up, forward])

    @property
    def focal_pixels(self) -> Float[Array, ""]:
        """The perspective focal length in pixels, `(height / 2) / tan(fov / 2)`."""
        return (self.height / 2) / jnp.tan(jnp.deg2rad(self.fov) / 2)

    @compiled_at_top_level
    def camera_coordinates(self, points: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3"]:
        """Points in the camera frame: components along `right`, `true_up`, `forward`."""
        return (jnp.asarray(points) - self.position) @ self.basis().T

    def pixel_scale(self, depth: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
        """Pixels per scene unit, for a length at right angles to the view at `depth`."""
        depth = jnp.asarray(depth)
        if self.projection == "perspective":
            return self.focal_pixels / depth
        return jnp.broadcast_to(self.height / self.ortho_height, depth.shape)

    @compiled_at_top_level
    def project(
        self, points: Float[ArrayLike, "... 3"]
    ) -> tuple[Float[Array, "... 2"], Float[Array, "..."]]:
        """Where points land in the image.

        **Arguments:**

        - `points`: shape `(..., 3)`.

        **Returns:** `(xy, depth)`: continuous pixel coordinates `(x, y)` (x right from
        the left edge, y down from the top), shape `(..., 2)`, and the depth along the
        view, shape `(...)`. Points behind the camera get a negative depth (their `xy`
        is meaningless); the renderer discards every point outside `[near, far]`.
        """
        c = self.camera_coordinates(points)
        a, b, d = c[..., 0], c[..., 1], c[..., 2]
        if self.projection == "perspective":
            safe = jnp.where(jnp.abs(d) > 0, d, 1.0)
            s = self.focal_pixels / safe
        else:
            s = self.height / self.ortho_height
        x = self.width / 2 + s * a
        y = self.height / 2 - s * b
        return jnp.stack([x, y], axis=-1), d
