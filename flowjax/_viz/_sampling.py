"""The numerics of flow visualization (Gates 1994, section 5.1.2): planes to sample a field
on, the scalar quantities drawn on them, and streamlines traced from a disc.

Nothing here draws or writes files; the plotting helpers in `_plot.py` call these.
"""

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._advect._step import rk4_step, velocities
from .._custom_types import TimeLike
from .._field._base import AbstractField, curl, divergence, sample
from .._misc import compiled_at_top_level, filter_jit, is_concrete, safe_normalize

Quantity = Literal["speed", "divergence", "vorticity", "normal"]

_NAMED_AXES = {
    "xy": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "xz": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "yz": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
}


def _pair(value, name: str, kind: type) -> tuple:
    if isinstance(value, kind) and not isinstance(value, bool):
        return (value, value)
    try:
        a, b = value
    except (TypeError, ValueError):
        raise ValueError(f"Plane: `{name}` must be a {kind.__name__} or a pair, got {value!r}.")
    return (a, b)


class Plane(eqx.Module):
    """A rectangle in space, sampled on a regular grid: where slices, arrows and 2D
    streamlines are drawn.

    The point at plane coordinates `(s, r)` is `origin + s * axes[0] + r * axes[1]`, for
    `s` in `extent[0:2]` and `r` in `extent[2:4]`. The two axes are unit vectors at right
    angles; the plane's normal is `axes[0] x axes[1]`.

    **Arguments:**

    - `origin`: a point of the plane, shape `(3,)`.
    - `axes`: `"xy"`, `"xz"` or `"yz"` (the coordinate planes, with those axis names on
      the plots), or two orthogonal in-plane directions, shape `(2, 3)` (normalized here).
    - `extent`: `(s_min, s_max, r_min, r_max)` in plane coordinates (scene units).
    - `resolution`: grid points along each axis, an int or `(n_s, n_r)`.

    ```python
    plane = flowjax.viz.Plane(origin=[0, 0, 0.5], axes="xy", extent=(-2, 2, -1, 1), resolution=32)
    plane.points().shape  # (32, 32, 3): rows along r, columns along s
    ```
    """

    origin: Float[Array, "3"]
    axes: Float[Array, "2 3"]
    extent: tuple[float, float, float, float] = eqx.field(static=True)
    resolution: tuple[int, int] = eqx.field(static=True)
    labels: tuple[str, str] = eqx.field(static=True)

    def __init__(
        self,
        origin: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0),
        axes: str | Float[ArrayLike, "2 3"] = "xy",
        extent: tuple[float, float, float, float] = (-1.0, 1.0, -1.0, 1.0),
        resolution: int | tuple[int, int] = 32,
    ):
        origin = np.asarray(origin, dtype=float)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ValueError(f"Plane: `origin` must be a finite point of shape (3,), got {origin}.")
        if isinstance(axes, str):
            if axes not in _NAMED_AXES:
                raise ValueError(
                    f"Plane: `axes` must be 'xy', 'xz', 'yz' or shape (2, 3), got {axes!r}."
                )
            labels = (axes[0], axes[1])
            axes = np.asarray(_NAMED_AXES[axes])
        else:
            labels = ("s", "r")
            axes = np.asarray(axes, dtype=float)
            if axes.shape != (2, 3) or not np.all(np.isfinite(axes)):
                raise ValueError(f"Plane: `axes` must have shape (2, 3), got {axes.shape}.")
            lengths = np.linalg.norm(axes, axis=1)
            if np.any(lengths == 0):
                raise ValueError("Plane: `axes` must be nonzero.")
            axes = axes / lengths[:, None]
            if abs(float(axes[0] @ axes[1])) > 1e-6:
                raise ValueError(
                    "Plane: `axes` must be at right angles, got cos(angle) = "
                    f"{axes[0] @ axes[1]:.3g}."
                )
        extent = tuple(float(e) for e in np.asarray(extent, dtype=float).reshape(-1))
        if len(extent) != 4 or not (extent[0] < extent[1] and extent[2] < extent[3]):
            raise ValueError(
                "Plane: `extent` must be (s_min, s_max, r_min, r_max) with min < max, "
                f"got {extent}."
            )
        res = tuple(int(n) for n in _pair(resolution, "resolution", int))
        if min(res) < 2:
            raise ValueError(f"Plane: `resolution` must be at least 2 along each axis, got {res}.")
        self.origin = jnp.asarray(origin, dtype=jnp.result_type(float))
        self.axes = jnp.asarray(axes, dtype=jnp.result_type(float))
        self.extent = extent  # pyright: ignore[reportAttributeAccessIssue]
        self.resolution = res  # pyright: ignore[reportAttributeAccessIssue]
        self.labels = labels

    @property
    def normal(self) -> Float[Array, "3"]:
        """The unit normal `axes[0] x axes[1]`."""
        return jnp.cross(self.axes[0], self.axes[1])

    def coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """The grid's plane coordinates `(s, r)`, shapes `(n_s,)` and `(n_r,)`."""
        s = np.linspace(self.extent[0], self.extent[1], self.resolution[0])
        r = np.linspace(self.extent[2], self.extent[3], self.resolution[1])
        return s, r

    @compiled_at_top_level
    def points(self) -> Float[Array, "n_r n_s 3"]:
        """The grid points in space, shape `(n_r, n_s, 3)` (rows along `r`, as images)."""
        s, r = (jnp.asarray(c, self.origin.dtype) for c in self.coordinates())
        return self.origin + s[None, :, None] * self.axes[0] + r[:, None, None] * self.axes[1]

    @compiled_at_top_level
    def project(self, vectors: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3"]:
        """Components of `vectors` along `axes[0]`, `axes[1]` and the normal."""
        frame = jnp.concatenate([self.axes, self.normal[None]], axis=0)
        return jnp.asarray(vectors) @ frame.T


def sample_plane(field: AbstractField, plane: Plane, t: TimeLike = 0.0) -> Float[Array, "r s 3"]:
    """The velocity at every grid point of a plane, through [`flowjax.sample`][].

    **Arguments:**

    - `field`: any [`flowjax.AbstractField`][].
    - `plane`: a [`flowjax.viz.Plane`][].
    - `t`: the time.

    **Returns:** the velocities, shape `(n_r, n_s, 3)` (rows along the plane's second axis).
    """
    return sample(field, plane.points(), t)


@filter_jit
def _pointwise(field, points, t, quantity):
    if quantity == "divergence":
        fn = divergence
    else:
        fn = curl
    return jax.lax.map(lambda x: fn(field, x, t), points, batch_size=4096)


def plane_quantity(
    field: AbstractField, plane: Plane, quantity: Quantity = "speed", t: TimeLike = 0.0
) -> Float[Array, "r s"]:
    """A scalar quantity of the flow at every grid point of a plane.

    **Arguments:**

    - `field`: any [`flowjax.AbstractField`][].
    - `plane`: a [`flowjax.viz.Plane`][].
    - `quantity`: one of
        - `"speed"`: `|v|`;
        - `"divergence"`: `div v` by autodiff ([`flowjax.divergence`][]): zero, to
          round-off, for every incompressible field (Gates 1994, eq. 3.10);
        - `"vorticity"`: the component of `curl v` ([`flowjax.curl`][]) along the
          plane's normal (positive: counter-clockwise as plotted);
        - `"normal"`: the velocity along the plane's normal (the flow through it).
    - `t`: the time.

    **Returns:** the values, shape `(n_r, n_s)`.
    """
    if quantity not in ("speed", "divergence", "vorticity", "normal"):
        raise ValueError(
            "plane_quantity: `quantity` must be 'speed', 'divergence', 'vorticity' or 'normal', "
            f"got {quantity!r}."
        )
    if quantity == "speed":
        return jnp.linalg.norm(sample_plane(field, plane, t), axis=-1)
    if quantity == "normal":
        return sample_plane(field, plane, t) @ plane.normal
    pts = plane.points()
    out = _pointwise(field, pts.reshape(-1, 3), jnp.asarray(t, pts.dtype), quantity)
    if quantity == "vorticity":
        out = out @ plane.normal
    return out.reshape(pts.shape[:-1])


# ---------------------------------------------------------------------------------------
# Streamlines from a disc (section 5.1.2).


def _disc_frame(normal: Float[Array, "3"]) -> tuple[Array, Array]:
    # Two unit vectors spanning the plane normal to `normal`, from the coordinate axis
    # least aligned with it (so the cross product is never small).
    helper = jnp.eye(3, dtype=normal.dtype)[jnp.argmin(jnp.abs(normal))]
    e1 = safe_normalize(jnp.cross(normal, helper))
    return e1, jnp.cross(normal, e1)


def disc_seeds(
    center: Float[Array, "3"], normal: Float[Array, "3"], radius: Float[Array, ""], n: int
) -> Float[Array, "n 3"]:
    """`n` points spread evenly over a disc (a sunflower spiral of equal-area rings):
    the first at the centre, the last on the rim. `normal` is a unit vector."""
    k = jnp.arange(n, dtype=center.dtype)
    rho = radius * jnp.sqrt(k / max(n - 1, 1))
    theta = k * jnp.pi * (3.0 - jnp.sqrt(5.0))  # the golden angle
    e1, e2 = _disc_frame(normal)
    return center + rho[:, None] * (jnp.cos(theta)[:, None] * e1 + jnp.sin(theta)[:, None] * e2)


@filter_jit
def _trace(field, center, radius, length, t, n, steps):
    v = velocities(field)
    # Where v(center) = 0 there is no flow direction, and any disc will do.
    normal = safe_normalize(v(center, t), jnp.array([0.0, 0.0, 1.0], center.dtype))
    seeds = disc_seeds(center, normal, radius, n)
    ds = length / steps

    def unit_velocity(x, _):
        # dx/ds = v / |v|: arc-length parametrization. Zero (not NaN) where v = 0, so a
        # streamline that reaches a stagnation point stops there.
        return safe_normalize(v(x, t))

    def step(x, _):
        # Every streamline at once, through the field's batched evaluation.
        x = rk4_step(unit_velocity, x, 0.0, ds)
        return x, x

    _, path = jax.lax.scan(step, seeds, None, length=steps)
    return jnp.swapaxes(jnp.concatenate([seeds[None], path], axis=0), 0, 1)


def streamlines(
    field: AbstractField,
    center: Float[ArrayLike, "3"],
    radius: float | Float[ArrayLike, ""],
    n: int,
    length: float | Float[ArrayLike, ""],
    t: TimeLike = 0.0,
    *,
    steps: int = 100,
) -> Float[Array, "n steps+1 3"]:
    """Streamlines from a disc normal to the flow: the particle traces of Gates (1994),
    section 5.1.2.

    `n` seeds are spread over the disc of `radius` centred at `center` and normal to the
    velocity there (the first seed at the centre), and each is traced through the field
    frozen at time `t` for an arc length `length`, by `steps` classical Runge-Kutta
    steps of `dx/ds = v / |v|`. Since the integration variable is arc length, each
    polyline has length `length` (up to the chord error of the steps), however fast
    or slow the flow; a streamline that reaches a stagnation point (`v = 0`) stops
    there, without NaN. If `v(center) = 0` the disc is normal to `z`.

    jit-compiled; a negative `length` traces upstream.

    **Arguments:**

    - `field`: any [`flowjax.AbstractField`][].
    - `center`: the disc's centre, shape `(3,)`.
    - `radius`: the disc's radius (0: all seeds at `center`).
    - `n`: the number of streamlines.
    - `length`: arc length of each streamline (scene units).
    - `t`: the time at which the field is frozen.
    - `steps`: Runge-Kutta steps per streamline.

    **Returns:** the polylines, shape `(n, steps + 1, 3)`, starting at the seeds.

    ```python
    lines = flowjax.viz.streamlines(flow, center=[0.0, 0.0, 0.0], radius=0.2, n=16, length=3.0)
    ```
    """
    if not isinstance(field, AbstractField):
        raise ValueError(
            f"streamlines: `field` must be a flowjax field, got {type(field).__name__}."
        )
    center = jnp.asarray(center)
    if not jnp.issubdtype(center.dtype, jnp.floating):
        center = center.astype(jnp.result_type(float))
    if center.shape != (3,):
        raise ValueError(f"streamlines: `center` must have shape (3,), got {center.shape}.")
    for name, value in (("n", n), ("steps", steps)):
        if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < 1:
            raise ValueError(f"streamlines: `{name}` must be a positive integer, got {value!r}.")
    radius = jnp.asarray(radius, center.dtype)
    length = jnp.asarray(length, center.dtype)
    for name, value in (("radius", radius), ("length", length)):
        if value.shape != ():
            raise ValueError(f"streamlines: `{name}` must be a scalar, got shape {value.shape}.")
    if is_concrete(radius) and not (np.isfinite(float(radius)) and float(radius) >= 0):
        raise ValueError(f"streamlines: `radius` must be finite and >= 0, got {float(radius)}.")
    if is_concrete(length) and not np.isfinite(float(length)):
        raise ValueError(f"streamlines: `length` must be finite, got {float(length)}.")
    if is_concrete(center) and not np.all(np.isfinite(np.asarray(center))):
        raise ValueError(f"streamlines: `center` must be finite, got {np.asarray(center)}.")
    return _trace(field, center, radius, length, jnp.asarray(t, center.dtype), int(n), int(steps))
