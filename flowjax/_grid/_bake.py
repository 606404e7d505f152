"""Sampling an analytic field on a lattice (Gates 1994, sections 1.2.3 and 4.6)."""

from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._custom_types import TimeLike
from .._field._base import AbstractField, sample
from .._misc import error_if, filter_jit, gauss_legendre, is_concrete
from ._field import CurlGridField, GridField, Outside, check_outside
from ._lattice import Grid

Method = Literal["trilinear", "curl"]
_METHODS = ("trilinear", "curl")


def _first_bad(values: Array, points: Array) -> tuple[Array, Array]:
    """How many samples are not finite, and where the first of them is."""
    bad = ~jnp.all(jnp.isfinite(values), axis=-1).reshape(-1)
    return jnp.sum(bad, dtype=jnp.int32), points.reshape(-1, 3)[jnp.argmax(bad)]


def _raise_bad(count: Array, where: Array, total: int, what: str) -> None:
    # At bake time the samples are usually concrete, so the error can say where the
    # field failed; inside `jit` it can only say that it did (see `_checked`).
    if int(count):
        raise ValueError(
            f"bake: `field` returned NaN or inf at {int(count)} of {total} {what}, first at "
            f"x = {np.asarray(where).tolist()}."
        )


def _checked(out: Array, count: Array, where: Array, total: int, what: str) -> Array:
    if is_concrete(count):
        _raise_bad(count, where, total, what)
        return out
    return error_if(out, count > 0, f"bake: `field` returned NaN or inf at {what}.")


def _extended_axes(grid: Grid, pad: int) -> list[Float[Array, " n"]]:
    h = grid.spacing
    return [
        grid.lower[d] + h[d] * jnp.arange(-pad, n + pad, dtype=grid.lower.dtype)
        for d, n in enumerate(grid.shape)
    ]


def _potential_nodes(
    field: AbstractField, grid: Grid, t, order: int, chunk_size: int
) -> tuple[Float[Array, "nx+4 ny+4 nz+4 2"], Array, Array]:
    """`(A_y, A_z)` of the line-integral construction at nodes -2 .. n + 1 of each axis.

    Also returns the number of non-finite samples and the first bad point.
    """
    xs, ys, zs = _extended_axes(grid, 2)
    nx, ny, nz = xs.shape[0], ys.shape[0], zs.shape[0]
    h = grid.spacing
    dtype = grid.lower.dtype
    s, w = (jnp.asarray(a, dtype) for a in gauss_legendre(order))

    def points(sq):
        # Quadrature nodes of the cells along x from the extended lower face, at every
        # (y, z) node, then those of the cells along y on that face (x = x0), at every
        # z node: one array, so the field is traced once.
        along_x = jnp.stack(jnp.meshgrid(xs[:-1] + h[0] * sq, ys, zs, indexing="ij"), -1)
        along_y = jnp.stack(jnp.meshgrid(xs[:1], ys[:-1] + h[1] * sq, zs, indexing="ij"), -1)
        return jnp.concatenate([along_x.reshape(-1, 3), along_y.reshape(-1, 3)])

    def step(carry, sw):
        # One quadrature node per scan step keeps the temporaries the size of the lattice.
        acc, count, where = carry
        pts = points(sw[0])
        v = sample(field, pts, t, chunk_size=chunk_size)
        c, p = _first_bad(v, pts)
        where = jnp.where((count == 0) & (c > 0), p, where)
        return (acc + sw[1] * v, count + c, where), None

    init = (
        jnp.zeros(((nx - 1) * ny * nz + (ny - 1) * nz, 3), dtype),
        jnp.zeros((), jnp.int32),
        grid.lower,
    )
    (acc, count, where), _ = jax.lax.scan(step, init, jnp.stack([s, w], axis=-1))
    along_x = acc[: (nx - 1) * ny * nz].reshape(nx - 1, ny, nz, 3)
    along_y = acc[(nx - 1) * ny * nz :].reshape(ny - 1, nz, 3)
    zero = jnp.zeros((1, ny, nz), dtype)
    # A_y = int v_z dx, and the first term of A_z, -int v_y dx.
    a_y = jnp.concatenate([zero, jnp.cumsum(h[0] * along_x[..., 2], axis=0)], axis=0)
    a_z = -jnp.concatenate([zero, jnp.cumsum(h[0] * along_x[..., 1], axis=0)], axis=0)
    # The second term of A_z, int v_x(x0, y', z) dy', is the same for every x.
    face = jnp.concatenate(
        [jnp.zeros((1, nz), dtype), jnp.cumsum(h[1] * along_y[..., 0], axis=0)], axis=0
    )
    return jnp.stack([a_y, a_z + face[None]], axis=-1), count, where


def _quasi_interpolant(nodes: Float[Array, "nx+4 ny+4 nz+4 c"]) -> Float[Array, "nx+2 ny+2 nz+2 c"]:
    # Cubic B-spline coefficients c_i = (-f_{i-1} + 8 f_i - f_{i+1}) / 6 along each axis:
    # exact for cubic polynomials, hence O(h^4) for smooth data, with no linear solve.
    out = nodes
    for axis in range(3):
        n = out.shape[axis]
        lo = jnp.take(out, jnp.arange(0, n - 2), axis=axis)
        mid = jnp.take(out, jnp.arange(1, n - 1), axis=axis)
        hi = jnp.take(out, jnp.arange(2, n), axis=axis)
        out = (8.0 * mid - lo - hi) / 6.0
    return out


@filter_jit
def _bake_curl(field, grid, t, order, chunk_size):
    nodes, count, where = _potential_nodes(field, grid, t, order, chunk_size)
    return _quasi_interpolant(nodes), count, where


@filter_jit
def _bake_nodes(field, grid, t, chunk_size):
    points = grid.points()
    values = sample(field, points, t, chunk_size=chunk_size)
    return (values, *_first_bad(values, points))


def bake(
    field: AbstractField,
    grid: Grid,
    t: TimeLike = 0.0,
    *,
    method: Method = "trilinear",
    outside: Outside = "clamp",
    fallback: AbstractField | None = None,
    quadrature_order: int = 4,
    chunk_size: int = 65536,
) -> GridField | CurlGridField:
    """Sample a field on a lattice once, to advect through it cheaply.

    Gates (1994), sections 1.2.3 and 4.6: the mean flow (modeled primitives blended with
    simulated flow) "can be computed on a grid to make it more efficient; the turbulent
    flow is described by continuous functions for detail at small scales". The result is
    itself a field, so it superposes with analytic fields, blends in time and advects
    like any other.

    **Arguments:**

    - `field`: any [`flowjax.AbstractField`][], evaluated with [`flowjax.sample`][].
    - `grid`: the [`flowjax.Grid`][] to sample on.
    - `t`: the time of the snapshot (the baked field is steady).
    - `method`: `"trilinear"` stores the node velocities (a [`flowjax.GridField`][];
      error `O(h^2)`, divergence `O(h)`); `"curl"` stores a vector potential (a
      [`flowjax.CurlGridField`][]; error `O(h^3)`, divergence zero to round-off). The
      curl construction assumes `field` is divergence-free on the box grown by two cells,
      with no singular point or core-less vortex line in it; costs `2 * quadrature_order`
      evaluations per node.
    - `outside`: what the baked field does outside the box: `"clamp"`, `"zero"`,
      `"periodic"` or `"fallback"` (see [`flowjax.GridField`][]).
    - `fallback`: with `outside="fallback"`, the field evaluated outside the box;
      defaults to `field` itself.
    - `quadrature_order`: Gauss-Legendre nodes per cell for the line integrals of
      `method="curl"`.
    - `chunk_size`: points evaluated together (see [`flowjax.sample`][]).

    **Returns:** a [`flowjax.GridField`][] or a [`flowjax.CurlGridField`][].

    Bake the modeled mean flow once, then add the turbulence analytically on top (the
    sum is ordinary field algebra, a [`flowjax.Superposition`][]):

    ```python
    designed = flowjax.SplineFlow(spline, strength=1.0, radius=0.3) + flowjax.Uniform([0, 0, 0.5])
    grid = flowjax.Grid(lower=[-2.0, -2.0, 0.0], upper=[2.0, 2.0, 4.0], shape=(64, 64, 64))
    mean = flowjax.bake(designed, grid, method="curl", outside="fallback")
    states = flowjax.simulate_turbulence(source, mean, jax.random.key(0), 0.0, 1 / 24, 240)
    flow = mean + 0.8 * flowjax.TurbulentFlow(states)
    velocities = flowjax.sample(flow, particles, t=1.0)
    ```

    For a mean flow that changes in time, bake snapshots and blend them with weights that
    are functions of time (Gates 1994, eq. 4.18), for example
    `(1 - s(t)) * bake(v, grid, t=0.0) + s(t) * bake(v, grid, t=1.0)`.

    A NaN or inf anywhere in the samples is an error that names the first bad point.
    """
    if not isinstance(field, AbstractField):
        raise ValueError(f"bake: `field` must be a flowjax field, got {type(field).__name__}.")
    if not isinstance(grid, Grid):
        raise ValueError(f"bake: `grid` must be a flowjax.Grid, got {type(grid).__name__}.")
    if method not in _METHODS:
        raise ValueError(f"bake: `method` must be one of {_METHODS}, got {method!r}.")
    if outside == "fallback" and fallback is None:
        fallback = field
    check_outside("bake", outside, fallback)
    if (
        not isinstance(quadrature_order, int)
        or isinstance(quadrature_order, bool)
        or quadrature_order < 1
    ):
        raise ValueError(
            f"bake: `quadrature_order` must be a positive integer, got {quadrature_order!r}."
        )
    t = jnp.asarray(t, grid.lower.dtype)
    if method == "trilinear":
        values, count, where = _bake_nodes(field, grid, t, chunk_size)
        values = _checked(values, count, where, grid.num_nodes, "lattice nodes")
        return GridField(grid, values, outside=outside, fallback=fallback)
    coeffs, count, where = _bake_curl(field, grid, t, quadrature_order, chunk_size)
    nx, ny, nz = grid.shape
    total = quadrature_order * ((nx + 3) * (ny + 4) + (ny + 3)) * (nz + 4)
    coeffs = _checked(coeffs, count, where, total, "quadrature points")
    return CurlGridField(grid, coeffs, outside=outside, fallback=fallback)
