"""Fields stored on a lattice: trilinear samples and the curl of a cubic B-spline potential."""

import abc
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Float, Int

from .._custom_types import Point, TimeLike, Vector
from .._field._base import AbstractField, as_point
from .._misc import check_finite, is_concrete, materialize
from ._lattice import Grid

Outside = Literal["clamp", "zero", "periodic", "fallback"]
OUTSIDE_MODES = ("clamp", "zero", "periodic", "fallback")


def check_outside(owner: str, outside: str, fallback) -> None:
    """Trace-time checks of the `outside` / `fallback` pair shared by every lattice field."""
    if outside not in OUTSIDE_MODES:
        raise ValueError(f"{owner}: `outside` must be one of {OUTSIDE_MODES}, got {outside!r}.")
    if outside == "fallback":
        if fallback is None:
            raise ValueError(
                f"{owner}: `outside='fallback'` needs a `fallback` field to evaluate outside "
                "the box."
            )
        if not isinstance(fallback, AbstractField):
            raise ValueError(
                f"{owner}: `fallback` must be a flowjax field, got {type(fallback).__name__}."
            )
    elif fallback is not None:
        raise ValueError(
            f"{owner}: a `fallback` field is only used with `outside='fallback'`, got "
            f"outside={outside!r}."
        )


def _check_array(owner: str, name: str, value, shape: tuple[int, ...], what: str) -> None:
    got = jnp.shape(value)
    if got != shape:
        raise ValueError(f"{owner}: `{name}` must have shape {shape} ({what}), got shape {got}.")
    dtype = jnp.asarray(value).dtype
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"{owner}: `{name}` must be a real floating array, got dtype {dtype}.")
    if is_concrete(value):
        # NumPy, not jnp: an eager jnp reduction compiles a kernel per shape.
        bad = int(np.sum(~np.isfinite(np.asarray(value))))
        if bad:
            raise ValueError(f"{owner}: `{name}` holds {bad} NaN or inf entries.")


def _finite_when_built(value, name: str, owner: str):
    # Checked once when the field is built, never per call: an `error_if` on the cells
    # read by each call made a vmapped trilinear lookup 4x slower (measured on CPU).
    # Concrete arrays are checked by `_check_array`; traced ones (a field built inside
    # `jit`) carry the check with them.
    value = jnp.asarray(value)
    if jnp.issubdtype(value.dtype, jnp.integer):
        value = value.astype(jnp.result_type(float))
    if is_concrete(value) or not jnp.issubdtype(value.dtype, jnp.floating):
        return value
    return check_finite(value, name, owner)


def _flat_offsets(width: int, shape: tuple[int, int, int]) -> np.ndarray:
    # Offsets, in a C-ordered flattening of an array of `shape`, of the `width^3` nodes
    # of a stencil relative to its first node. One gather of these rows is markedly
    # faster under `vmap` on CPU than `dynamic_slice` or `map_coordinates` (measured:
    # see `GridField`).
    r = np.arange(width)
    ny, nz = shape[1], shape[2]
    return ((r[:, None, None] * ny + r[None, :, None]) * nz + r[None, None, :]).reshape(-1)


def _cell(grid: Grid, x: Point) -> tuple[Int[Array, "3"], Float[Array, "3"]]:
    # The cell holding `x` (already inside the closed box) and the fractional position
    # in it. The last cell is closed at the top, so `x = upper` gives `frac = 1`.
    # A product with the reciprocal spacing (one per lattice, not per point) is
    # measurably cheaper than a division per point.
    scale = (jnp.asarray(grid.shape, x.dtype) - 1) / (grid.upper - grid.lower)
    u = (x - grid.lower) * scale
    top = jnp.asarray(grid.shape, u.dtype) - 2
    cell = jnp.clip(jnp.floor(u), 0, top)
    frac = jnp.clip(u - cell, 0.0, 1.0)
    return cell.astype(jnp.int32), frac


class _AbstractGridField(AbstractField):
    """Shared outside-the-box logic of [`flowjax.GridField`][] and [`flowjax.CurlGridField`][]."""

    grid: eqx.AbstractVar[Grid]
    outside: eqx.AbstractVar[str]
    fallback: eqx.AbstractVar[AbstractField | None]

    @abc.abstractmethod
    def _interior(self, x: Point) -> Vector:
        """The velocity at a point `x` of the closed box."""
        raise NotImplementedError

    def _interior_many(self, x: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
        """The velocities at many points `x` of the closed box."""
        return jax.vmap(self._interior)(x)

    def _inner(self, x):
        # The point of the closed box at which `x` is evaluated (one point or many).
        lower, upper = self.grid.lower, self.grid.upper
        if self.outside == "periodic":
            inner = lower + jnp.mod(x - lower, upper - lower)
        else:
            inner = jnp.clip(x, lower, upper)
        return inner.astype(jnp.result_type(x, lower))

    def _outside(self, x, v, t, many: bool):
        # `v` inside the box, and by `outside` beyond it (`x` one point or many).
        if self.outside in ("clamp", "periodic"):
            return v
        inside = self.grid.contains(x)
        if many:
            inside = inside[:, None]
        if self.outside == "zero":
            return jnp.where(inside, v, jnp.zeros_like(v))
        assert self.fallback is not None
        far = self.fallback.evaluate_many(x, t) if many else self.fallback(x, t)
        return jnp.where(inside, v, far.astype(v.dtype))

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        x = as_point(x, type(self).__name__)
        return self._outside(x, self._interior(self._inner(x)), t, many=False)

    def evaluate_many(self, points: Float[Array, "n 3"], t: TimeLike = 0.0) -> Float[Array, "n 3"]:
        """The velocities at many points, shape `(n, 3)`: `__call__` at each point, to
        round-off, with the lattice read for all points at once."""
        return self._outside(points, self._interior_many(self._inner(points)), t, many=True)


class GridField(_AbstractGridField):
    """Velocities stored at the nodes of a [`flowjax.Grid`][], interpolated trilinearly.

    Gates (1994), sections 1.2.3 and 4.6: the mean flow is sampled once on a lattice so
    that advecting through it costs a few memory reads per step, whatever the primitives
    it was built from; turbulence stays analytic on top of it. Usually built by
    [`flowjax.bake`][]. The field is steady: it is a snapshot of the sampled flow, and
    the time `t` of a call is only passed on to the `fallback` field.

    Inside the box the velocity is the trilinear interpolant of the 8 nodes of the cell,
    which reproduces every affine field (and every product of per-axis affine functions)
    exactly and has error `O(h^2)` for smooth fields. It is **not** divergence-free: its
    divergence is an `O(h)` approximation of the sampled field's (zero) divergence, so
    particles slowly gain or lose volume. Use [`flowjax.CurlGridField`][] where exact
    incompressibility matters; [`flowjax.lattice_divergence`][] measures both.

    Outside the box, by `outside`:

    - `"clamp"` (default): the value at the nearest point of the box (edge values held).
    - `"zero"`: zero velocity.
    - `"periodic"`: the box is one period; `x` is wrapped into it along every axis, so
      `v(x + (upper - lower) * e_i) = v(x)`. The result is continuous only if the values
      on opposite faces agree, as they do when baking a field of period `upper - lower`.
    - `"fallback"`: `fallback(x, t)`, typically the analytic field that was baked.

    The interpolation is written by hand (one gather of the cell's 8 nodes): on CPU under
    `jax.vmap`, an RK4 step of 10^5 particles on a 128^3 lattice took 34 ms this way
    against 106 ms with `jax.scipy.ndimage.map_coordinates(order=1)` (one call per
    component) and 76 ms with a `dynamic_slice` of the cell. Many points at once
    (`evaluate_many`, which [`flowjax.advect`][] and [`flowjax.sample`][] call) are read
    as 8 gathers of node rows and a weighted sum, about 4 times faster again on CPU; the
    values are those of `__call__` at each point, to round-off.

    Differentiable with respect to `values`, to the box and to `x` (piecewise: the
    gradient jumps across cell faces). NaN or inf in `values` is an error when the field
    is built (a `ValueError` for concrete values, a runtime error for values traced
    inside `jit`); it is not checked again per call, which would cost 4x in speed.

    **Arguments:**

    - `grid`: the [`flowjax.Grid`][].
    - `values`: node velocities, shape `grid.shape + (3,)`; `values[i, j, k]` is the
      velocity at `grid.points()[i, j, k]`.
    - `outside`: `"clamp"`, `"zero"`, `"periodic"` or `"fallback"` (static).
    - `fallback`: the field evaluated outside the box when `outside="fallback"`.
    """

    grid: Grid
    values: Float[Array, "nx ny nz 3"]
    outside: Outside = eqx.field(static=True)
    fallback: AbstractField | None

    def __init__(
        self,
        grid: Grid,
        values: Float[Array, "nx ny nz 3"],
        *,
        outside: Outside = "clamp",
        fallback: AbstractField | None = None,
    ):
        if not isinstance(grid, Grid):
            raise ValueError(
                f"GridField: `grid` must be a flowjax.Grid, got {type(grid).__name__}."
            )
        self.grid = grid
        self.values = _finite_when_built(values, "values", "GridField")
        self.outside = outside
        self.fallback = fallback

    def __check_init__(self):
        check_outside("GridField", self.outside, self.fallback)
        _check_array("GridField", "values", self.values, (*self.grid.shape, 3), "grid.shape + (3,)")

    def _interior(self, x: Point) -> Vector:
        shape = self.grid.shape
        cell, f = _cell(self.grid, x)
        base = (cell[0] * shape[1] + cell[1]) * shape[2] + cell[2]
        rows = self.values.reshape(-1, 3)[base + _flat_offsets(2, shape)]
        wx, wy, wz = (jnp.stack([1.0 - f[d], f[d]]) for d in range(3))
        w = (wx[:, None, None] * wy[None, :, None] * wz[None, None, :]).reshape(-1)
        # A contraction (a dot) rather than a broadcast-and-sum: 4x faster on CPU.
        return jnp.einsum("kc,k->c", rows, w).astype(jnp.result_type(x, rows))

    def _interior_many(self, x: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
        # The same interpolant for all points at once, as 8 gathers of one node row per
        # point and a weighted sum of them. Under `vmap`, `_interior`'s per-point dot
        # becomes a batched (8, 3) x (8,) product, which XLA's CPU backend runs one tiny
        # product at a time: for 10^5 points on a 128^3 lattice an RK4 step took 3.5-7x
        # longer that way (measured, same process; the gathers themselves are cheap).
        # The points and the result are materialized: otherwise XLA fuses the work that
        # computes the points (the previous Runge-Kutta stage: 8 gathers more) into each
        # gather that reads at them, and the result into every consumer; an RK4 step
        # written out stage by stage took 10x longer so (measured).
        shape = self.grid.shape
        x = materialize(x)
        cell, f = _cell(self.grid, x)
        base = (cell[:, 0] * shape[1] + cell[:, 1]) * shape[2] + cell[:, 2]
        rows = self.values.reshape(-1, 3)
        g = 1.0 - f
        wx, wy, wz = ((g[:, d : d + 1], f[:, d : d + 1]) for d in range(3))
        out = jnp.zeros(x.shape, jnp.result_type(x, rows))
        for k, offset in enumerate(_flat_offsets(2, shape)):
            dx, dy, dz = (k >> 2) & 1, (k >> 1) & 1, k & 1
            # `base + offset` is a node of the lattice: the cell is clipped into it.
            node = rows.at[base + int(offset)].get(mode="promise_in_bounds")
            out = out + (wx[dx] * wy[dy] * wz[dz]) * node
        return materialize(out)


def _bspline_weights(f: Float[Array, ""]) -> tuple[Float[Array, "4"], Float[Array, "4"]]:
    # The four uniform cubic B-splines that are nonzero on a cell, at fraction `f` of it,
    # and their derivatives with respect to `f`.
    g = 1.0 - f
    f2, f3 = f * f, f * f * f
    b = jnp.stack([g * g * g, 3.0 * f3 - 6.0 * f2 + 4.0, -3.0 * f3 + 3.0 * f2 + 3.0 * f + 1.0, f3])
    db = jnp.stack([-3.0 * g * g, 9.0 * f2 - 12.0 * f, -9.0 * f2 + 6.0 * f + 3.0, 3.0 * f2])
    return b / 6.0, db / 6.0


class CurlGridField(_AbstractGridField):
    """An exactly divergence-free lattice field: the curl of a cubic B-spline vector potential.

    Trilinear samples ([`flowjax.GridField`][]) break the continuity equation (Gates 1994,
    eq. 3.10) by `O(h)`. This field stores instead a vector potential `A` on the lattice,
    in the gauge `A_x = 0`, as the coefficients of a tensor-product uniform cubic B-spline,
    and returns

    `v = curl A = (dA_z/dy - dA_y/dz, -dA_z/dx, dA_y/dx)`,

    computed from the analytic derivatives of the B-spline basis. Whatever the
    coefficients, `div v = d^2 A_z/dxdy - d^2 A_y/dxdz - d^2 A_z/dydx + d^2 A_y/dzdx = 0`
    identically, so the field is divergence-free to round-off everywhere in the box, and
    stays so under optimization of the coefficients. The cubic B-spline is `C^2`, so `v`
    is `C^1`: continuous, with a continuous velocity gradient, across cell faces.

    [`flowjax.bake`][] with `method="curl"` builds the potential from an analytic
    divergence-free field `v` by the line-integral construction

    - `A_y(x, y, z) = int_{x0}^{x} v_z(x', y, z) dx'`,
    - `A_z(x, y, z) = -int_{x0}^{x} v_y(x', y, z) dx' + int_{y0}^{y} v_x(x0, y', z) dy'`,

    for which `curl A = v` exactly when `div v = 0` (the `x` component uses
    `dv_x/dx = -dv_y/dy - dv_z/dz`). The integrals are Gauss-Legendre sums over each cell
    of the analytic field, so the node values of `A` are exact to quadrature precision;
    the coefficients are then the tensor-product quasi-interpolant
    `c_i = (-A_{i-1} + 8 A_i - A_{i+1}) / 6` per axis, which reproduces cubic polynomials.
    This needs no linear solve and no end conditions, at the price of sampling `A` two
    nodes beyond each face of the box (the analytic field is evaluated up to `2h` outside
    it). The potential's error is `O(h^4)`, so the velocity's is `O(h^3)` (measured:
    about `h^3.7` on a Lamb-Oseen vortex from 9 to 65 nodes per axis), against `O(h^2)`
    for trilinear samples; uniform and linear flows have polynomial potentials of degree
    at most 2 and are reproduced exactly. Each evaluation reads `4^3` coefficient pairs,
    against 8 velocity triples for trilinear interpolation. Many points at once
    (`evaluate_many`, which [`flowjax.advect`][] and [`flowjax.sample`][] call) are
    contracted slice by slice for all points together: on CPU, an RK4 frame of 10^5
    particles on a 64^3 lattice took 47 ms so, against 220 ms point by point under
    `jax.vmap` (trilinear: 5 ms); the values are those of `__call__`, to round-off.

    Why this design: a potential makes incompressibility a property of the
    representation rather than of the data, which a projection of sampled velocities
    would only give on the lattice (and only to solver tolerance); the `A_x = 0` gauge
    halves the storage of a general potential; and the analytic field, available at bake
    time, makes the line integrals as accurate as wanted.

    The field is steady and handles points outside the box as [`flowjax.GridField`][]
    does (`"clamp"` and `"periodic"` evaluate it at the clamped or wrapped point, so it is
    divergence-free only inside the box).

    **Arguments:**

    - `grid`: the [`flowjax.Grid`][].
    - `potential`: B-spline coefficients of `(A_y, A_z)`, shape
      `(nx + 2, ny + 2, nz + 2, 2)`; entry `[i + 1, j + 1, k + 1]` belongs to the B-spline
      centred on node `(i, j, k)` (one extra coefficient beyond each face).
    - `outside`: `"clamp"`, `"zero"`, `"periodic"` or `"fallback"` (static).
    - `fallback`: the field evaluated outside the box when `outside="fallback"`.
    """

    grid: Grid
    potential: Float[Array, "nx+2 ny+2 nz+2 2"]
    outside: Outside = eqx.field(static=True)
    fallback: AbstractField | None

    def __init__(
        self,
        grid: Grid,
        potential: Float[Array, "nx+2 ny+2 nz+2 2"],
        *,
        outside: Outside = "clamp",
        fallback: AbstractField | None = None,
    ):
        if not isinstance(grid, Grid):
            raise ValueError(
                f"CurlGridField: `grid` must be a flowjax.Grid, got {type(grid).__name__}."
            )
        self.grid = grid
        self.potential = _finite_when_built(potential, "potential", "CurlGridField")
        self.outside = outside
        self.fallback = fallback

    def __check_init__(self):
        check_outside("CurlGridField", self.outside, self.fallback)
        shape = tuple(n + 2 for n in self.grid.shape) + (2,)
        _check_array(
            "CurlGridField", "potential", self.potential, shape, "(nx + 2, ny + 2, nz + 2, 2)"
        )

    def _interior(self, x: Point) -> Vector:
        px, py, pz = (n + 2 for n in self.grid.shape)
        cell, f = _cell(self.grid, x)
        # Cell i is spanned by the B-splines centred on nodes i - 1 .. i + 2, stored at
        # i .. i + 3. Seen as (px, py, 2 pz), the stencil is 4 slabs of 4 x 8 contiguous
        # numbers: one gather of those is 2x faster on CPU than gathering 64 pairs.
        # The cell is clipped to the lattice, so the slabs are always in bounds.
        flat = self.potential.reshape(px, py, 2 * pz)
        starts = jnp.stack(
            [cell[0] + jnp.arange(4), jnp.broadcast_to(cell[1], (4,)), jnp.full((4,), 2 * cell[2])],
            axis=-1,
        )
        dims = lax.GatherDimensionNumbers(
            offset_dims=(1, 2), collapsed_slice_dims=(0,), start_index_map=(0, 1, 2)
        )
        c = lax.gather(flat, starts, dims, (1, 4, 8), mode="promise_in_bounds")
        # The derivative weights sum to zero, so subtracting one coefficient of the
        # stencil changes nothing in exact arithmetic; in floating point it shrinks the
        # terms of each contraction from |A| to about h |v| (the subtraction itself is
        # exact for nearby values), which cuts the round-off in `v`, and in `div v`, by
        # a factor of the lattice size.
        c = c.reshape(4, 4, 4, 2)
        c = c - c[1, 1, 1]
        # Contract x, y, z against (value, derivative) weight pairs; `g[comp, dz, dy, dx]`
        # is then the derivative of A_comp of orders (dx, dy, dz) in index units.
        wx, wy, wz = (jnp.stack(_bspline_weights(f[d])) for d in range(3))
        g = jnp.tensordot(c, wz, axes=[[2], [1]])
        g = jnp.tensordot(g, wy, axes=[[1], [1]])
        g = jnp.tensordot(g, wx, axes=[[0], [1]])
        h = self.grid.spacing
        grad_x, grad_y, grad_z = g[:, 0, 0, 1] / h[0], g[:, 0, 1, 0] / h[1], g[:, 1, 0, 0] / h[2]
        # Components: index 0 is A_y, index 1 is A_z.
        v = jnp.stack([grad_y[1] - grad_z[0], -grad_x[1], grad_x[0]])
        return v.astype(jnp.result_type(x, c))

    def _interior_many(self, x: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
        # The same curl for all points at once. The stencils are gathered as in
        # `_interior`, and the three contractions are written out as sums of four
        # weighted slices each, which XLA fuses into elementwise passes over the points
        # (laying the coefficients out one per row first cost more than it saved: XLA's
        # CPU transpose of the `(n, 128)` stencils took 4x the gather). Under `vmap`, `_interior`'s
        # `tensordot`s become batched products of a few numbers each, which XLA's CPU
        # backend runs one at a time (about 36x the cost of a trilinear lookup, measured).
        px, py, pz = (n + 2 for n in self.grid.shape)
        x = materialize(x)
        cell, f = _cell(self.grid, x)
        flat = self.potential.reshape(px, py, 2 * pz)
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
        # As in `_interior`: subtract one coefficient of the stencil (exact in exact
        # arithmetic, since the derivative weights sum to zero) to cut the round-off.
        c = c - c[:, 1:2, 1:2, 1:2]
        (bx, dbx), (by, dby), (bz, dbz) = (_bspline_weights(f[:, d]) for d in range(3))

        def dot4(rows, w, axes):
            w = [wk.reshape(-1, *(1,) * axes) for wk in w]
            return rows[0] * w[0] + rows[1] * w[1] + rows[2] * w[2] + rows[3] * w[3]

        # z first: values and z-derivatives, `(n, 4, 4, 2)` each.
        tb = dot4([c[:, :, :, k] for k in range(4)], bz, 3)
        td = dot4([c[:, :, :, k] for k in range(4)], dbz, 3)
        # Then y, then x: the three first derivatives of each component, `(n, 2)`.
        ubb = dot4([tb[:, :, k] for k in range(4)], by, 2)
        udb = dot4([tb[:, :, k] for k in range(4)], dby, 2)
        ubd = dot4([td[:, :, k] for k in range(4)], by, 2)
        h = self.grid.spacing
        grad_x = dot4([ubb[:, k] for k in range(4)], dbx, 1) / h[0]
        grad_y = dot4([udb[:, k] for k in range(4)], bx, 1) / h[1]
        grad_z = dot4([ubd[:, k] for k in range(4)], bx, 1) / h[2]
        # Components: index 0 is A_y, index 1 is A_z.
        v = jnp.stack([grad_y[:, 1] - grad_z[:, 0], -grad_x[:, 1], grad_x[:, 0]], axis=-1)
        return materialize(v.astype(jnp.result_type(x, c)))
