"""Regions that particles must reach or avoid: spheres and boxes, by signed distance."""

import abc

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._misc import as_param, check_shape, is_concrete


class AbstractRegion(eqx.Module):
    """A region of space, described by its signed distance (negative inside)."""

    @abc.abstractmethod
    def signed_distance(self, x: Float[Array, "3"]) -> Float[Array, ""]:
        raise NotImplementedError

    @property
    @abc.abstractmethod
    def size(self) -> Float[Array, ""]:
        """A length that errors against this region are made relative to."""
        raise NotImplementedError


class Sphere(AbstractRegion):
    """A ball of `radius` around `center`.

    **Arguments:**

    - `center`: shape `(3,)`.
    - `radius`: positive scalar.
    """

    center: Float[Array, "3"] = eqx.field(converter=as_param)
    radius: Float[Array, ""] = eqx.field(converter=as_param)

    def __check_init__(self):
        check_shape("center", self.center, (3,), "Sphere")
        check_shape("radius", self.radius, (), "Sphere")

    def signed_distance(self, x: Float[Array, "3"]) -> Float[Array, ""]:
        d = x - self.center
        return jnp.sqrt(jnp.sum(d * d) + 1e-20) - self.radius

    @property
    def size(self) -> Float[Array, ""]:
        if is_concrete(self.radius):  # on the host: no program compiled for it
            return jnp.asarray(2.0 * np.asarray(self.radius))
        return 2.0 * self.radius


class Box(AbstractRegion):
    """An axis-aligned box from `lower` to `upper` (a bucket, an obstacle).

    **Arguments:**

    - `lower`, `upper`: shape `(3,)`, with `lower < upper` componentwise.
    """

    lower: Float[Array, "3"] = eqx.field(converter=as_param)
    upper: Float[Array, "3"] = eqx.field(converter=as_param)

    def __check_init__(self):
        check_shape("lower", self.lower, (3,), "Box")
        check_shape("upper", self.upper, (3,), "Box")

    def signed_distance(self, x: Float[Array, "3"]) -> Float[Array, ""]:
        center = 0.5 * (self.lower + self.upper)
        half = 0.5 * (self.upper - self.lower)
        q = jnp.abs(x - center) - half
        outside = jnp.sqrt(jnp.sum(jnp.maximum(q, 0.0) ** 2) + 1e-20) - 1e-10
        inside = jnp.minimum(jnp.max(q), 0.0)
        return jnp.where(jnp.max(q) > 0, outside, inside)

    @property
    def size(self) -> Float[Array, ""]:
        if is_concrete(self.upper) and is_concrete(self.lower):  # on the host
            return jnp.asarray(np.linalg.norm(np.asarray(self.upper) - np.asarray(self.lower)))
        return jnp.linalg.norm(self.upper - self.lower)


def as_region(region: AbstractRegion | ArrayLike, owner: str) -> AbstractRegion:
    """Check that `region` is a region, naming the owner in the error."""
    if not isinstance(region, AbstractRegion):
        raise ValueError(
            f"{owner}: `region` must be a flowjax.Sphere or flowjax.Box, "
            f"got {type(region).__name__}."
        )
    return region
