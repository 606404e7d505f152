"""Rigid motions of fields: translation and rotation, constant or varying in time."""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._custom_types import Param, Point, TimeLike, Vector
from .._misc import as_param, check_shape, error_if, param_at
from ._base import AbstractField, as_point
from ._point import rotation_matrix


class RigidMotion(AbstractField):
    """A field moved rigidly: rotated by `angle` about `axis` through `center`, then translated.

    With `R` the rotation and `T` the translation, the moved field is
    `v'(x, t) = R v(R^T (x - c - T) + c, t)`. The Jacobian of `v'` is `R J R^T`, whose
    trace equals that of `J`, so a rigid motion keeps `div v = 0`. Every parameter may
    be a function of time, which moves or turns the primitive as the animation plays
    (Gates 1994, end of section 4.4.3: "the position and orientation of these primitives
    can vary in time"). Note that moving a field does not add the motion's own velocity
    to it: the pattern moves, the fluid velocity is still `v`'s.

    **Arguments:**

    - `field`: the field to move.
    - `translation`: `T`, shape `(3,)`; default zero.
    - `axis`: rotation axis, shape `(3,)`; default `(0, 0, 1)`.
    - `angle`: rotation angle in radians (right-handed about `axis`); default 0.
    - `center`: `c`, the point the rotation turns about, shape `(3,)`; default origin.
    """

    _arithmetic_bound: ClassVar[bool] = True

    field: AbstractField
    translation: Param = eqx.field(default=(0.0, 0.0, 0.0), converter=as_param)
    axis: Param = eqx.field(default=(0.0, 0.0, 1.0), converter=as_param)
    angle: Param = eqx.field(default=0.0, converter=as_param)
    center: Param = eqx.field(default=(0.0, 0.0, 0.0), converter=as_param)

    def __check_init__(self):
        if not isinstance(self.field, AbstractField):
            raise ValueError("RigidMotion: `field` must be a flowjax field.")
        for name, shape in (("translation", (3,)), ("axis", (3,)), ("angle", ()), ("center", (3,))):
            check_shape(name, getattr(self, name), shape, "RigidMotion")

    def _frame(self, t: TimeLike, dtype) -> tuple[Float[Array, "3 3"], Vector, Vector]:
        # The rotation `R`, the centre `c` and the translation `T` at time `t`.
        axis = param_at(self, "axis", t, (3,))
        axis = error_if(axis, ~jnp.any(axis != 0), "RigidMotion: `axis` must be nonzero.")
        rot = rotation_matrix(axis, param_at(self, "angle", t, ())).astype(dtype)
        return rot, param_at(self, "center", t, (3,)), param_at(self, "translation", t, (3,))

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        x = as_point(x, "RigidMotion")
        rot, c, shift = self._frame(t, x.dtype)
        return rot @ self.field(rot.T @ (x - c - shift) + c, t)

    def evaluate_many(self, points: Float[Array, "n 3"], t: TimeLike = 0.0) -> Float[Array, "n 3"]:
        """The moved field at many points: the points taken into the field's frame, the
        field's own batched evaluation there, the velocities turned back (`x R` is
        `R^T x` for each row)."""
        rot, c, shift = self._frame(t, points.dtype)
        local = (points - (c + shift)) @ rot + c
        return self.field.evaluate_many(local, t) @ rot.T


def translate(field: AbstractField, offset: Param | ArrayLike) -> RigidMotion:
    """Move `field` by `offset` (shape `(3,)`, or a function of time)."""
    return RigidMotion(field, translation=offset)


def rotate(
    field: AbstractField,
    axis: Param | ArrayLike,
    angle: Param | ArrayLike,
    center: Param | ArrayLike = (0.0, 0.0, 0.0),
) -> RigidMotion:
    """Turn `field` by `angle` radians about `axis` through `center` (each may vary in time)."""
    return RigidMotion(field, axis=axis, angle=angle, center=center)
