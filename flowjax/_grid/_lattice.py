"""The regular lattice on which the mean flow is sampled (Gates 1994, sections 1.2.3 and 4.6)."""

import operator

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from .._misc import check_shape, compiled_at_top_level, is_concrete


def _as_corner(value: ArrayLike, name: str) -> Float[Array, "3"]:
    arr = jnp.asarray(value)
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        arr = arr.astype(jnp.result_type(float))
    check_shape(name, arr, (3,), "Grid")
    return arr


def _as_shape(shape) -> tuple[int, int, int]:
    try:
        dims = tuple(shape)
    except TypeError:
        raise ValueError(f"Grid: `shape` must be a tuple of 3 integers, got {shape!r}.") from None
    if len(dims) != 3:
        raise ValueError(f"Grid: `shape` must be a tuple of 3 integers, got {shape!r}.")
    out = []
    for d in dims:
        # `operator.index` accepts Python and NumPy integers and rejects floats; bools are
        # integers to Python but never a meaningful node count.
        if isinstance(d, bool | np.bool_):
            raise ValueError(f"Grid: `shape` must hold integers, got {shape!r}.")
        try:
            d = operator.index(d)
        except TypeError:
            raise ValueError(f"Grid: `shape` must hold integers, got {shape!r}.") from None
        if d < 2:
            raise ValueError(
                f"Grid: every entry of `shape` must be >= 2 (a lattice needs two nodes per "
                f"axis), got {shape!r}."
            )
        out.append(d)
    return (out[0], out[1], out[2])


def _check_points(x: ArrayLike, name: str, method: str) -> Array:
    x = jnp.asarray(x)
    if x.ndim == 0 or x.shape[-1] != 3:
        raise ValueError(f"Grid.{method}: `{name}` must have shape (..., 3), got {x.shape}.")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


class Grid(eqx.Module):
    """A regular lattice of nodes filling an axis-aligned box.

    Gates (1994), sections 1.2.3 and 4.6: "the mean flow can be computed on a grid to make
    it more efficient; the turbulent flow is described by continuous functions". A `Grid`
    only describes where the nodes are; [`flowjax.bake`][] samples a field on it.

    Node `(i, j, k)` sits at `lower + (i, j, k) * spacing`, with
    `spacing = (upper - lower) / (shape - 1)`, so the first and last nodes of each axis lie
    on the faces of the box. Index coordinates are continuous: `to_index` of a point half
    way between nodes 3 and 4 along `x` has first component `3.5`.

    **Arguments:**

    - `lower`: the corner of the box with the smallest coordinates, shape `(3,)`.
    - `upper`: the opposite corner, shape `(3,)`, with `upper > lower` componentwise.
    - `shape`: the number of nodes along each axis, a tuple of 3 integers `>= 2`
      (static: changing it recompiles).

    `lower` and `upper` are ordinary array leaves, so moving the box never retraces.

    ```python
    grid = flowjax.Grid(lower=[-1.0, -1.0, 0.0], upper=[1.0, 1.0, 2.0], shape=(33, 33, 33))
    grid.spacing  # Array([0.0625, 0.0625, 0.0625], dtype=float32)
    grid.points().shape  # (33, 33, 33, 3)
    ```
    """

    lower: Float[Array, "3"]
    upper: Float[Array, "3"]
    shape: tuple[int, int, int] = eqx.field(static=True)

    def __init__(
        self,
        lower: Float[ArrayLike, "3"],
        upper: Float[ArrayLike, "3"],
        shape: tuple[int, int, int],
    ):
        lower = _as_corner(lower, "lower")
        upper = _as_corner(upper, "upper")
        dtype = jnp.result_type(lower, upper)
        self.lower = lower.astype(dtype)
        self.upper = upper.astype(dtype)
        self.shape = _as_shape(shape)

    def __check_init__(self):
        # Values can only be checked when they are known; inside `jit` a traced box is
        # trusted (it came from a Grid that was checked when it was built).
        if is_concrete(self.lower) and is_concrete(self.upper):
            lo, hi = np.asarray(self.lower), np.asarray(self.upper)
            if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
                raise ValueError(
                    f"Grid: `lower` and `upper` must be finite, got lower={lo}, upper={hi}."
                )
            if not np.all(lo < hi):
                raise ValueError(
                    f"Grid: `upper` must be greater than `lower` along every axis, got "
                    f"lower={lo.tolist()}, upper={hi.tolist()}."
                )

    @property
    def spacing(self) -> Float[Array, "3"]:
        """The distance between neighbouring nodes along each axis, shape `(3,)`."""
        return (self.upper - self.lower) / (jnp.asarray(self.shape, self.lower.dtype) - 1)

    @property
    def num_nodes(self) -> int:
        """The number of nodes, `nx * ny * nz`."""
        return self.shape[0] * self.shape[1] * self.shape[2]

    @compiled_at_top_level
    def axes(self) -> tuple[Float[Array, " nx"], Float[Array, " ny"], Float[Array, " nz"]]:
        """The node coordinates along each axis: three 1-D arrays of lengths `shape`.

        The first and last nodes of each axis are exactly `lower` and `upper` (not
        `lower + (n - 1) * spacing`, which may differ by round-off).
        """
        out = []
        for d, n in enumerate(self.shape):
            s = jnp.arange(n, dtype=self.lower.dtype) / (n - 1)
            # The two-sided blend is exact at both ends.
            out.append((1.0 - s) * self.lower[d] + s * self.upper[d])
        return out[0], out[1], out[2]

    @compiled_at_top_level
    def points(self) -> Float[Array, "nx ny nz 3"]:
        """The node positions, shape `(nx, ny, nz, 3)`; `points()[i, j, k]` is node `(i, j, k)`."""
        return jnp.stack(jnp.meshgrid(*self.axes(), indexing="ij"), axis=-1)

    def to_index(self, x: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
        """Continuous index coordinates `(x - lower) / spacing` of points `x`, shape `(..., 3)`.

        Node `(i, j, k)` has index coordinates `(i, j, k)`; points outside the box have
        coordinates outside `[0, shape - 1]`.
        """
        x = _check_points(x, "x", "to_index")
        return (x - self.lower) / self.spacing

    def to_world(self, index: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
        """World positions `lower + index * spacing` of (continuous) index coordinates."""
        index = _check_points(index, "index", "to_world")
        return self.lower + index * self.spacing

    def contains(self, x: Float[ArrayLike, "*batch 3"]) -> Bool[Array, "*batch"]:
        """Whether each point lies in the closed box `lower <= x <= upper`."""
        x = _check_points(x, "x", "contains")
        return jnp.all((x >= self.lower) & (x <= self.upper), axis=-1)
