"""How far a (lattice) field is from incompressible: the divergence report."""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from .._custom_types import TimeLike
from .._field._base import AbstractField
from .._misc import filter_jit, is_concrete
from ._field import _AbstractGridField
from ._lattice import Grid


class DivergenceReport(eqx.Module):
    """The divergence of a field over random points of a box; see [`flowjax.lattice_divergence`][].

    All entries are scalar arrays. The relative entries divide by `gradient_rms`, the RMS
    Frobenius norm of the velocity gradient, so they are dimensionless and compare fields
    of any size and speed: `1` means the divergence is as large as the whole gradient.

    - `rms`: `sqrt(mean(div v ^ 2))` (1 / time).
    - `max`: `max |div v|`.
    - `gradient_rms`: `sqrt(mean(|grad v|_F ^ 2))`.
    - `relative_rms`: `rms / gradient_rms`.
    - `relative_max`: `max / gradient_rms`.
    """

    rms: Float[Array, ""]
    max: Float[Array, ""]
    gradient_rms: Float[Array, ""]
    relative_rms: Float[Array, ""]
    relative_max: Float[Array, ""]

    def __repr__(self) -> str:
        names = ("rms", "max", "gradient_rms", "relative_rms", "relative_max")
        values = [getattr(self, n) for n in names]
        if not all(is_concrete(v) for v in values):
            return eqx.tree_pformat(self)
        body = ", ".join(f"{n}={float(v):.3e}" for n, v in zip(names, values))
        return f"DivergenceReport({body})"


@filter_jit
def _report(field, points, t, chunk_size) -> DivergenceReport:
    def one(x):
        j = jax.jacfwd(lambda p: field(p, t))(x)
        return jnp.trace(j), jnp.sum(j * j)

    div, grad2 = jax.lax.map(one, points, batch_size=chunk_size)
    rms = jnp.sqrt(jnp.mean(div * div))
    worst = jnp.max(jnp.abs(div))
    scale = jnp.sqrt(jnp.mean(grad2))
    safe = jnp.where(scale > 0, scale, 1.0)
    return DivergenceReport(
        rms=rms,
        max=worst,
        gradient_rms=scale,
        relative_rms=jnp.where(scale > 0, rms / safe, 0.0),
        relative_max=jnp.where(scale > 0, worst / safe, 0.0),
    )


def lattice_divergence(
    field: AbstractField,
    grid: Grid | None = None,
    t: TimeLike = 0.0,
    *,
    num_points: int = 4096,
    key: PRNGKeyArray | None = None,
    chunk_size: int = 4096,
) -> DivergenceReport:
    """Report how far a field is from divergence-free inside a box.

    The continuity equation for incompressible flow (Gates 1994, eq. 3.10) is `div v = 0`.
    This evaluates `div v = trace(grad v)` by forward-mode autodiff at `num_points`
    uniformly random points of the box and summarizes it relative to the size of the
    velocity gradient. A trilinear [`flowjax.GridField`][] gives a relative divergence of
    order `h` (it halves when the lattice is refined twice over); a
    [`flowjax.CurlGridField`][] and every analytic primitive give round-off (about `1e-7`
    in float32, `1e-15` in float64).

    **Arguments:**

    - `field`: any [`flowjax.AbstractField`][].
    - `grid`: the box to sample; defaults to `field.grid` when `field` is a
      [`flowjax.GridField`][] or [`flowjax.CurlGridField`][].
    - `t`: the time.
    - `num_points`: how many random points.
    - `key`: a `jax.random` key for the points; defaults to `jax.random.key(0)`, so the
      report is reproducible.
    - `chunk_size`: points differentiated together (bounds memory).

    **Returns:** a [`flowjax.DivergenceReport`][].

    ```python
    grid = flowjax.Grid([-1.0] * 3, [1.0] * 3, (33, 33, 33))
    flowjax.lattice_divergence(flowjax.bake(vortex, grid)).relative_rms  # ~1e-2
    flowjax.lattice_divergence(flowjax.bake(vortex, grid, method="curl")).relative_rms  # ~1e-7
    ```
    """
    if not isinstance(field, AbstractField):
        raise ValueError(
            f"lattice_divergence: `field` must be a flowjax field, got {type(field).__name__}."
        )
    if grid is None:
        if not isinstance(field, _AbstractGridField):
            raise ValueError(
                "lattice_divergence: `grid` is needed unless `field` is a GridField or "
                f"CurlGridField, got a {type(field).__name__}."
            )
        grid = field.grid
    if not isinstance(grid, Grid):
        raise ValueError(
            f"lattice_divergence: `grid` must be a flowjax.Grid, got {type(grid).__name__}."
        )
    if not isinstance(num_points, int) or isinstance(num_points, bool) or num_points < 1:
        raise ValueError(
            f"lattice_divergence: `num_points` must be a positive integer, got {num_points!r}."
        )
    if not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(
            f"lattice_divergence: `chunk_size` must be a positive integer, got {chunk_size!r}."
        )
    key = jax.random.key(0) if key is None else key
    dtype = grid.lower.dtype
    points = jax.random.uniform(key, (num_points, 3), dtype, minval=grid.lower, maxval=grid.upper)
    return _report(field, points, jnp.asarray(t, dtype), chunk_size)
