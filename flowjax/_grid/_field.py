"""Fields stored on a lattice: trilinear samples and the curl of a cubic B-spline potential."""

import abc
from typing import Literal

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._custom_types import Point, TimeLike, Vector
from .._field._base import AbstractField, as_point
from .._kernels._lattice import curl_bspline, trilinear
from .._misc import check_finite, is_concrete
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


class _AbstractGridField(AbstractField):
    """Shared outside-the-box logic of [`flowjax.GridField`][] and [`flowjax.CurlGridField`][]."""

    grid: eqx.AbstractVar[Grid]
    outside: eqx.AbstractVar[str]
    fallback: eqx.AbstractVar[AbstractField | None]

    @abc.abstractmethod
    def _interior_many(self, x: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
        """The velocities at many points `x` of the closed box (a kernel of
        `flowjax/_kernels/_lattice.py`); one point is the case `n = 1`."""
        raise NotImplementedError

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
        return self._outside(x, self._interior_many(self._inner(x)[None])[0], t, many=False)

    def evaluate_many(self, points: Float[Array, "n 3"], t: TimeLike = 0.0) -> Float[Array, "n 3"]:
        """The velocities at many points, shape `(n, 3)`: `__call__` at each point, with
        the lattice read for all points at once."""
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

    The interpolation is one kernel for any number of points (`flowjax/_kernels/_lattice.py`,
    which says why it is arranged as it is): one gather of the 8 corners of each point's
    cell and a weighted sum.
    `__call__` reads one point with it, and [`flowjax.advect`][] and [`flowjax.sample`][]
    all of theirs at once (`evaluate_many`), so both give the same values.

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

    def _interior_many(self, x: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
        return trilinear(self.values, self.grid.lower, self.grid.upper, x)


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
    against 8 velocity triples for trilinear interpolation. The curl is one kernel for
    any number of points (`flowjax/_kernels/_lattice.py`), contracted slice by slice: on
    CPU, an RK4 frame of 10^5 particles on a 64^3 lattice took 47 ms so, against 220 ms
    with per-point contractions under `jax.vmap` (trilinear: 5 ms).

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

    def _interior_many(self, x: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
        return curl_bspline(self.potential, self.grid.lower, self.grid.upper, x)
