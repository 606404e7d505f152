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

A step is bound by the gathers of these traces. Points are kept as one array per axis,
and the midpoints, the traced points and MacCormack's first estimate are materialized
(`materialize`) so that XLA does not recompute them inside every gather that reads at
them; see `flowjax._simulate._mac.interpolate` and the performance guide.
"""

import abc
from collections.abc import Callable, Sequence
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from equinox import AbstractClassVar
from jaxtyping import Array

from .._kernels._fusion import materialize
from ._mac import Boundary, Faces, MACGrid, _take, index_coordinates, interpolate, pad_cells

METHODS = ("semi-lagrangian", "maccormack", "bfecc")  # the names `Simulation` takes

# Points are kept as one array per axis (struct of arrays): see `interpolate`.
Points = list[Array]


def pad_faces(faces: Faces, grid: MACGrid, boundary: Boundary) -> Faces:
    """Each face component with the ghost layers [`velocity_at`][] reads: padded once per
    step and shared by every back-trace."""
    out = []
    for e, u in enumerate(faces):
        others = [a for a in range(grid.dim) if a != e]
        out.append(pad_cells(u, boundary, others, e, homogeneous=False))
    return tuple(out)


def velocity_at(padded: Faces, grid: MACGrid, boundary: Boundary, x: Sequence[Array]) -> Points:
    """The multilinear velocity of the staggered field at world points `x` (one array per
    axis), one array per component; `padded` is [`pad_faces`][] of the face velocities."""
    return [interpolate(u, index_coordinates(x, grid, boundary, e)) for e, u in enumerate(padded)]


def _mean_along(v: Array, axis: int) -> Array:
    """The mean of neighbours `i` and `i + 1` along `axis` (one entry fewer)."""
    return 0.5 * (_take(v, axis, 0, -1) + _take(v, axis, 1, None))


def velocity_on_grid(faces: Faces, boundary: Boundary, component: int | None) -> Points:
    """The velocity at the face centres of `component` (or the cell centres for `None`),
    by averaging the neighbouring faces: the multilinear interpolant at those points,
    without a gather. One array per component."""
    comps = []
    for e, u in enumerate(faces):
        if e == component:
            comps.append(u)
            continue
        # Along axis e: from faces to the centres (mean of faces i and i + 1).
        v = _mean_along(u, e)
        if component is not None:
            # Along the component's axis: from centres to faces, with the walls' ghosts.
            v = _mean_along(pad_cells(v, boundary, [component], e, homogeneous=False), component)
        comps.append(v)
    return comps


def trace(velocity: Callable[[Points], Points], x: Points, dt, v0: Points | None = None) -> Points:
    """Where the flow carries the points `x` over `-dt` (midpoint rule); `v0` is the
    velocity at `x` if known."""
    v0 = velocity(x) if v0 is None else v0
    mid = materialize([xa - 0.5 * dt * va for xa, va in zip(x, v0)])
    vm = velocity(mid)
    return materialize([xa - dt * va for xa, va in zip(x, vm)])


def _sampler(grid: MACGrid, boundary: Boundary, component: int | None):
    if component is None:
        axes = list(range(grid.dim))
    else:
        axes = [a for a in range(grid.dim) if a != component]

    def read(q: Array, x: Points, with_range: bool = False):
        padded = pad_cells(q, boundary, axes, component, homogeneous=False)
        return interpolate(padded, index_coordinates(x, grid, boundary, component), with_range)

    return read


class AbstractAdvection(eqx.Module):
    """A scheme that carries a grid quantity with the flow over one step.

    `Simulation(advection=...)` takes one. A scheme of your own subclasses this: set
    `needs_forward` (whether it reads the forward trace too), and write `__call__`.

    **Arguments of `__call__`:**

    - `q`: the quantity on its grid points (a velocity component or a cell scalar).
    - `back`: where the flow carries those points over `-dt` (one array per axis).
    - `forward`: over `+dt`, or `None` when `needs_forward` is false.
    - `read`: `read(values, points, with_range=False)` interpolates `values` (same
      layout as `q`) at `points`; with `with_range=True` it also returns the smallest
      and largest value each interpolation read (for a clamping limiter).

    **Returns:** the advected quantity, the shape of `q`.
    """

    needs_forward: AbstractClassVar[bool]

    @abc.abstractmethod
    def __call__(self, q: Array, back: Points, forward: Points | None, read: Callable) -> Array:
        raise NotImplementedError


class SemiLagrangian(AbstractAdvection):
    """Plain semi-Lagrangian advection (Stam 1999): the quantity read at the back-traced
    point. First order; never creates new extrema."""

    needs_forward: ClassVar[bool] = False

    def __call__(self, q, back, forward, read):
        return read(q, back)


class MacCormack(AbstractAdvection):
    """MacCormack advection (Selle et al. 2008): the error of a forward-then-backward
    round trip estimates twice the error of one trace, and half of it is subtracted;
    clamped to the values the back-trace read. Second order where the flow is smooth."""

    needs_forward: ClassVar[bool] = True

    def __call__(self, q, back, forward, read):
        hat, lo, hi = read(q, back, with_range=True)
        # Materialise `hat` before reading it again: otherwise XLA may fuse its
        # computation into the next gather and recompute it for each of the 2^dim
        # corners read.
        hat = materialize(hat)
        tilde = read(hat, forward)
        return jnp.clip(hat + 0.5 * (q - tilde), lo, hi)


class BFECC(AbstractAdvection):
    """Back and Forth Error Compensation and Correction (Kim et al. 2005): the quantity
    corrected by half the round trip's error, then advected; clamped to the values the
    first back-trace read. Second order where the flow is smooth."""

    needs_forward: ClassVar[bool] = True

    def __call__(self, q, back, forward, read):
        hat, lo, hi = read(q, back, with_range=True)
        hat = materialize(hat)
        tilde = read(hat, forward)
        corrected = materialize(q + 0.5 * (q - tilde))
        return jnp.clip(read(corrected, back), lo, hi)


SCHEMES: dict[str, type[AbstractAdvection]] = {
    "semi-lagrangian": SemiLagrangian,
    "maccormack": MacCormack,
    "bfecc": BFECC,
}


def advect_quantity(
    q: Array,
    back: Points,
    forward: Points | None,
    grid: MACGrid,
    boundary: Boundary,
    component: int | None,
    scheme: AbstractAdvection,
) -> Array:
    """Advect `q` with `scheme`; `back` (and for the second-order schemes `forward`) are
    where the flow carries the points where `q` is stored over `-dt` (and `+dt`), one
    array per axis. `component`: the velocity component `q` is (its face layout and wall
    ghosts), or `None` for a cell-centred scalar."""
    return scheme(q, back, forward, _sampler(grid, boundary, component))
