"""Type aliases used across flowjax (in one place, as `diffrax/_custom_types.py`)."""

from collections.abc import Callable
from typing import TypeAlias

from jaxtyping import Array, ArrayLike, Float

Point: TypeAlias = Float[Array, "3"]
"""One point in space, shape `(3,)`."""

Vector: TypeAlias = Float[Array, "3"]
"""One vector (a velocity, a direction, a moment), shape `(3,)`."""

Points: TypeAlias = Float[Array, "*batch 3"]
"""Any batch of points, shape `(..., 3)`."""

Scalar: TypeAlias = Float[Array, ""]
"""A scalar array."""

ScalarLike: TypeAlias = float | int | Float[ArrayLike, ""]
"""Anything that converts to a scalar array."""

TimeLike: TypeAlias = float | int | Float[ArrayLike, ""]
"""A time, in scene seconds."""

Param: TypeAlias = Float[Array, "..."] | Callable[[Scalar], Float[Array, "..."]]
"""A primitive parameter: an array, or a function of time `t -> array` (for example a
[`flowjax.Keyframes`][]) for parameters that vary in time."""
