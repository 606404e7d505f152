"""The vortex blob: a compactly supported, exactly divergence-free swirl (Gates 1994, 4.5)."""

import math
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._custom_types import Param, Point, TimeLike, Vector
from .._field._base import AbstractField, as_point
from .._field._schema import Parameter, declared_values
from .._misc import as_param, tiny

PEAK_SPEED_FACTOR = (6.0 / 7.0) ** 3 / math.sqrt(7.0)
"""`max_q q (1 - q^2)^3 = (6/7)^3 / sqrt(7)`, about 0.2380, reached at `q = 1 / sqrt(7)`:
the peak speed of a vortex blob is `PEAK_SPEED_FACTOR * strength * radius`."""


def blob_profile(q2: Array) -> Array:
    """`phi = (1 - q^2)^3` for `q^2 < 1`, exactly zero beyond.

    A polynomial in `q^2 = |r|^2 / R^2` (no square root, so smooth and NaN-free at the
    centre) with a triple root at the edge, so the velocity and its first two derivatives
    are continuous across the support sphere.
    """
    return jnp.maximum(1.0 - q2, 0.0) ** 3


def blob_velocities(
    r: Float[Array, "*c 3"],
    axis: Float[Array, "*c 3"],
    radius: Float[Array, "*c"],
    weight: Float[Array, "*c"],
) -> Float[Array, "*c 3"]:
    """`weight (axis x r) phi(|r|^2 / radius^2)` for one or many blobs (broadcast over `*c`).

    `axis` must be a unit vector and `radius` positive; callers mask dead vortices through
    `weight` and pass a safe radius for them.
    """
    q2 = jnp.sum(r * r, axis=-1) / (radius * radius)
    return (weight * blob_profile(q2))[..., None] * jnp.cross(axis, r)


class VortexBlob(AbstractField):
    """A localized vortex: fluid in a ball turning about an axis, exactly zero outside it.

    The building block of the turbulence of Gates (1994), section 4.5 ("vortices of
    various shapes, sizes and rotational speeds carried along by the mean flow"). With
    `r = x - position` and `e` the unit axis,

    `v(x) = strength * (e x r) * phi(|r| / radius)`,  `phi(q) = (1 - q^2)^3` for `q < 1`,
    and `phi = 0` for `q >= 1`.

    - **Divergence-free, exactly.** The velocity is `f(|r|) (e x r)` with `f` a function of
      `|r|` alone, so `div v = grad f . (e x r) + f div(e x r) = f'(|r|) / |r| r . (e x r)
      + 0 = 0`: every streamline is a circle about the axis.
    - **Compact support.** `v = 0` exactly wherever `|x - position| >= radius`: the
      support is the closed ball of radius `radius`, which is what lets a turbulent field
      be localized in space (and culled). `phi` is a polynomial in `q^2` with a triple
      root at `q = 1`, so `v` is C^2 everywhere, the edge included.
    - **Units and convention.** `strength` is the angular velocity at the centre (radians
      per second, right-handed about `axis`): near `position` the blob turns rigidly, with
      vorticity `curl v = 2 strength e`. The speed is largest on the circle of radius
      `radius / sqrt(7)` in the equatorial plane, where it is `0.2380 strength radius`.
      The circulation around a circle of radius `rho` about the axis, at height `h` above
      the equatorial plane, is `2 pi strength rho^2 phi(sqrt(rho^2 + h^2) / radius)`.

    **Arguments:**

    - `position`: the centre, shape `(3,)`.
    - `axis`: the rotation axis, shape `(3,)`, nonzero (normalized internally).
    - `radius`: the support radius `R > 0`.
    - `strength`: the angular velocity at the centre (any sign).

    Every parameter may be a function of time.

    ```python
    blob = flowjax.VortexBlob(position=[0.0, 0.0, 0.0], axis=[0.0, 0.0, 1.0], radius=0.5,
                              strength=2.0)
    blob(jnp.array([0.1, 0.0, 0.0]))  # mostly along +y
    ```
    """

    schema: ClassVar = (
        Parameter("position", (3,), unit="position"),
        Parameter("axis", (3,), "nonzero", unit="direction", new=(0.0, 0.0, 1.0)),
        Parameter("radius", (), "positive", unit="length", new=0.3),
        Parameter("strength", (), unit="1/time", new=1.0),
    )

    position: Param = eqx.field(converter=as_param)
    axis: Param = eqx.field(converter=as_param)
    radius: Param = eqx.field(converter=as_param)
    strength: Param = eqx.field(converter=as_param)

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        x = as_point(x, "VortexBlob")
        p, axis, radius, s = declared_values(self, t)
        ax2 = jnp.sum(axis * axis)
        e = axis / jnp.sqrt(jnp.maximum(ax2, tiny(ax2.dtype)))
        out = blob_velocities(x - p, e, radius, s)
        return out.astype(jnp.result_type(x, out))
