"""Reading a lattice at many points: trilinear node values, and the curl of a cubic
B-spline vector potential.

The formulas of [`flowjax.GridField`][] and [`flowjax.CurlGridField`][], written once, for
`n` points at a time; a single point is the case `n = 1` (the fields' `__call__`), so the
per-point value, its derivatives and the batched one are the same arithmetic. Both are
checked against references that share no code with them (tests/test_lattice_kernels.py):
SciPy's `RegularGridInterpolator` for the trilinear read, and forward-mode autodiff of a
plain sum over all 64 B-splines of the potential for the curl.

Why they are arranged so (CPU, measured in one process each):

- Node values are read with the cell's index computed once, by one gather per point of
  the slab of the cell's 8 corners (the lattice seen as `(nx, ny, 3 nz)`: 2 x 2 rows of
  6 numbers). On CPU that is markedly faster than `dynamic_slice` of the cell or
  `jax.scipy.ndimage.map_coordinates` (an RK4 step of 10^5 particles on a 128^3 lattice:
  34 ms against 76 ms and 106 ms, per point under `vmap`); 8 gathers of a node row each,
  for all points at once, were about 4 times faster again, and the one slab gather is
  1.3-1.6x faster than those 8 (10^5 points on a 128^3 lattice: 2.5 against 4.1 ms over
  the whole box, 1.2 against 1.6 ms over its centre).
- Contractions are written out as sums of weighted slices, which XLA fuses into
  elementwise passes over the points. Written as per-point `dot`/`tensordot` and batched
  by `vmap`, they become batched products of a few numbers each, which XLA's CPU backend
  runs one tiny product at a time (3.5-7x slower for the trilinear read, about 36x for
  the curl).
- The points and the result are materialized (`materialize`): otherwise XLA fuses the
  work that computed the points (the previous Runge-Kutta stage: 8 gathers more) into
  each gather that reads at them, and the result into every consumer; an RK4 step
  written out stage by stage took 10x longer so.
"""

import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Float, Int

from ._fusion import materialize


def cell_and_fraction(
    lower: Float[Array, "3"],
    upper: Float[Array, "3"],
    shape: tuple[int, int, int],
    x: Float[Array, "n 3"],
) -> tuple[Int[Array, "n 3"], Float[Array, "n 3"]]:
    """The lattice cell holding each point (already inside the closed box) and the
    fractional position in it. The last cell is closed at the top, so `x = upper` gives
    fraction 1. A product with the reciprocal spacing (one per lattice, not per point) is
    measurably cheaper than a division per point."""
    scale = (jnp.asarray(shape, x.dtype) - 1) / (upper - lower)
    u = (x - lower) * scale
    top = jnp.asarray(shape, u.dtype) - 2
    cell = jnp.clip(jnp.floor(u), 0, top)
    frac = jnp.clip(u - cell, 0.0, 1.0)
    return cell.astype(jnp.int32), frac


def trilinear(
    values: Float[Array, "nx ny nz c"],
    lower: Float[Array, "3"],
    upper: Float[Array, "3"],
    x: Float[Array, "n 3"],
) -> Float[Array, "n c"]:
    """The trilinear interpolant of node `values` at points `x` of the closed box
    `[lower, upper]` (Gates 1994, section 4.6: a mean flow sampled on a lattice)."""
    shape = values.shape[:3]
    comps = values.shape[3]
    x = materialize(x)
    cell, f = cell_and_fraction(lower, upper, shape, x)
    # Seen as (nx, ny, c nz), a cell's 8 corners are 2 x 2 rows of 2 c contiguous
    # numbers: one gather of that slab per point. The cell is clipped into the lattice,
    # so the slab is always in bounds.
    flat = values.reshape(shape[0], shape[1], comps * shape[2])
    starts = jnp.stack([cell[:, 0], cell[:, 1], comps * cell[:, 2]], axis=-1)
    dims = lax.GatherDimensionNumbers(
        offset_dims=(1, 2, 3), collapsed_slice_dims=(), start_index_map=(0, 1, 2)
    )
    corners = lax.gather(flat, starts, dims, (2, 2, 2 * comps), mode="promise_in_bounds")
    corners = corners.reshape(-1, 2, 2, 2, comps)
    g = 1.0 - f
    wx, wy, wz = ((g[:, d : d + 1], f[:, d : d + 1]) for d in range(3))
    out = jnp.zeros((x.shape[0], comps), jnp.result_type(x, values))
    for dx in range(2):
        for dy in range(2):
            for dz in range(2):
                out = out + (wx[dx] * wy[dy] * wz[dz]) * corners[:, dx, dy, dz]
    return materialize(out)


def bspline_weights(f: Float[Array, " n"]) -> tuple[Float[Array, "4 n"], Float[Array, "4 n"]]:
    """The four uniform cubic B-splines that are nonzero on a cell, at fraction `f` of it,
    and their derivatives with respect to `f`."""
    g = 1.0 - f
    f2, f3 = f * f, f * f * f
    b = jnp.stack([g * g * g, 3.0 * f3 - 6.0 * f2 + 4.0, -3.0 * f3 + 3.0 * f2 + 3.0 * f + 1.0, f3])
    db = jnp.stack([-3.0 * g * g, 9.0 * f2 - 12.0 * f, -9.0 * f2 + 6.0 * f + 3.0, 3.0 * f2])
    return b / 6.0, db / 6.0


def curl_bspline(
    potential: Float[Array, "px py pz 2"],
    lower: Float[Array, "3"],
    upper: Float[Array, "3"],
    x: Float[Array, "n 3"],
) -> Float[Array, "n 3"]:
    """`curl A` at points `x` of the closed box, for the tensor-product uniform cubic
    B-spline potential `A = (0, A_y, A_z)` whose coefficients are `potential[..., 0]`
    (`A_y`) and `potential[..., 1]` (`A_z`), shape `(nx + 2, ny + 2, nz + 2, 2)` for a
    lattice of `(nx, ny, nz)` nodes: cell `i` is spanned by the B-splines centred on nodes
    `i - 1 .. i + 2`, stored at `i .. i + 3`.

    `v = (dA_z/dy - dA_y/dz, -dA_z/dx, dA_y/dx)`, from the analytic derivatives of the
    basis, so `div v = 0` to round-off whatever the coefficients.
    """
    px, py, pz = potential.shape[:3]
    shape = (px - 2, py - 2, pz - 2)
    x = materialize(x)
    cell, f = cell_and_fraction(lower, upper, shape, x)
    # Seen as (px, py, 2 pz), a cell's stencil is 4 slabs of 4 x 8 contiguous numbers:
    # one gather of those is 2x faster on CPU than gathering 64 pairs. The cell is
    # clipped to the lattice, so the slabs are always in bounds.
    flat = potential.reshape(px, py, 2 * pz)
    steps = jnp.arange(4)
    starts = jnp.stack(
        [
            cell[:, :1] + steps,
            jnp.broadcast_to(cell[:, 1:2], (x.shape[0], 4)),
            jnp.broadcast_to(2 * cell[:, 2:3], (x.shape[0], 4)),
        ],
        axis=-1,
    )
    dims = lax.GatherDimensionNumbers(
        offset_dims=(2, 3), collapsed_slice_dims=(0,), start_index_map=(0, 1, 2)
    )
    c = lax.gather(flat, starts, dims, (1, 4, 8), mode="promise_in_bounds")
    c = c.reshape(-1, 4, 4, 4, 2)
    # The derivative weights sum to zero, so subtracting one coefficient of the stencil
    # changes nothing in exact arithmetic; in floating point it shrinks the terms of each
    # contraction from |A| to about h |v| (the subtraction itself is exact for nearby
    # values), which cuts the round-off in `v`, and in `div v`, by a factor of the
    # lattice size.
    c = c - c[:, 1:2, 1:2, 1:2]
    (bx, dbx), (by, dby), (bz, dbz) = (bspline_weights(f[:, d]) for d in range(3))

    def dot4(rows, w, axes):
        w = [wk.reshape(-1, *(1,) * axes) for wk in w]
        return rows[0] * w[0] + rows[1] * w[1] + rows[2] * w[2] + rows[3] * w[3]

    # z first: values and z-derivatives, `(n, 4, 4, 2)` each.
    tb = dot4([c[:, :, :, k] for k in range(4)], bz, 3)
    td = dot4([c[:, :, :, k] for k in range(4)], dbz, 3)
    # Then y, then x: the three first derivatives of each component, `(n, 2)`, in index
    # units, divided by the spacing.
    ubb = dot4([tb[:, :, k] for k in range(4)], by, 2)
    udb = dot4([tb[:, :, k] for k in range(4)], dby, 2)
    ubd = dot4([td[:, :, k] for k in range(4)], by, 2)
    h = (upper - lower) / (jnp.asarray(shape, lower.dtype) - 1)
    grad_x = dot4([ubb[:, k] for k in range(4)], dbx, 1) / h[0]
    grad_y = dot4([udb[:, k] for k in range(4)], bx, 1) / h[1]
    grad_z = dot4([ubd[:, k] for k in range(4)], bx, 1) / h[2]
    # Components: index 0 is A_y, index 1 is A_z.
    v = jnp.stack([grad_y[:, 1] - grad_z[:, 0], -grad_x[:, 1], grad_x[:, 0]], axis=-1)
    return materialize(v.astype(jnp.result_type(x, c)))
