"""Semi-Lagrangian advection on the staggered grid, first and second order.

Stam (1999): the new value at a grid point is the old field read at the point the flow
carried there, found by tracing back through the velocity. Reading an interpolant never
creates new extrema, so the scheme is stable for any time step. Plain semi-Lagrangian
with multilinear interpolation is first order (it smears); MacCormack (Selle et al. 2008)
and BFECC (Kim et al. 2005) estimate the error of a forward-then-backward trace and
correct it, second order where the field is smooth, with the clamping limiter (the
result is kept within the values the forward trace read) keeping them stable.

Back-traces use the midpoint rule (second order in time) through the velocity frozen at
the start of the step.
"""

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._mac import Boundary, Faces, MACGrid, index_coordinates, interpolate, pad_cells

METHODS = ("semi-lagrangian", "maccormack", "bfecc")


def velocity_at(faces: Faces, grid: MACGrid, boundary: Boundary, x: Array) -> Array:
    """The multilinear velocity of the staggered field at world points `x` `(..., dim)`."""
    comps = []
    for e, u in enumerate(faces):
        others = [a for a in range(grid.dim) if a != e]
        padded = pad_cells(u, boundary, others, e, homogeneous=False)
        comps.append(interpolate(padded, index_coordinates(x, grid, boundary, e)))
    return jnp.stack(comps, axis=-1)


def velocity_on_grid(faces: Faces, boundary: Boundary, component: int | None) -> Array:
    """The velocity at the face centres of `component` (or the cell centres for `None`),
    by averaging the neighbouring faces: the multilinear interpolant at those points,
    without a gather."""
    comps = []
    for e, u in enumerate(faces):
        if e == component:
            comps.append(u)
            continue
        # Along axis e: from faces to the centres (mean of faces i and i + 1).
        n = u.shape[e]
        v = 0.5 * (jnp.take(u, jnp.arange(n - 1), axis=e) + jnp.take(u, jnp.arange(1, n), axis=e))
        if component is not None:
            # Along the component's axis: from centres to faces, with the walls' ghosts.
            v = pad_cells(v, boundary, [component], e, homogeneous=False)
            m = v.shape[component]
            v = 0.5 * (
                jnp.take(v, jnp.arange(m - 1), axis=component)
                + jnp.take(v, jnp.arange(1, m), axis=component)
            )
        comps.append(v)
    return jnp.stack(comps, axis=-1)


def trace(velocity: Callable[[Array], Array], x: Array, dt, v0: Array | None = None) -> Array:
    """Where the flow carries the points `x` over `-dt` (midpoint rule); `v0` is the
    velocity at `x` if known."""
    v0 = velocity(x) if v0 is None else v0
    mid = jax.lax.optimization_barrier(x - 0.5 * dt * v0)
    return jax.lax.optimization_barrier(x - dt * velocity(mid))


def _sampler(grid: MACGrid, boundary: Boundary, component: int | None):
    if component is None:
        axes = list(range(grid.dim))
    else:
        axes = [a for a in range(grid.dim) if a != component]

    def read(q: Array, x: Array, with_range: bool = False):
        padded = pad_cells(q, boundary, axes, component, homogeneous=False)
        return interpolate(padded, index_coordinates(x, grid, boundary, component), with_range)

    return read


def advect_quantity(
    q: Array,
    back: Array,
    forward: Array | None,
    grid: MACGrid,
    boundary: Boundary,
    component: int | None,
    method: str,
) -> Array:
    """Advect `q`; `back` (and for the second-order methods `forward`) are where the flow
    carries the points where `q` is stored over `-dt` (and `+dt`).

    **Arguments:**

    - `component`: the velocity component `q` is (its face layout and wall ghosts), or
      `None` for a cell-centred scalar.
    - `method`: `"semi-lagrangian"`, `"maccormack"` or `"bfecc"`.
    """
    read = _sampler(grid, boundary, component)
    if method == "semi-lagrangian":
        return read(q, back)
    hat, lo, hi = read(q, back, with_range=True)
    # Materialise `hat` before reading it again: otherwise XLA may fuse its computation
    # into the next gather and recompute it for each of the 2^dim corners read.
    hat = jax.lax.optimization_barrier(hat)
    if method == "maccormack":
        # The error of a forward-then-backward round trip estimates twice the error of
        # one trace; subtract half of it.
        tilde = read(hat, forward)
        new = hat + 0.5 * (q - tilde)
    else:  # bfecc
        tilde = read(hat, forward)
        corrected = q + 0.5 * (q - tilde)
        new = read(corrected, back)
    return jnp.clip(new, lo, hi)
