"""A stored fluid run as a field of the field algebra (Gates 1994, sections 1.2.3 and 4.6)."""

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Float

from .._custom_types import Point, TimeLike, Vector
from .._field._base import AbstractField, as_point
from .._grid._lattice import Grid
from .._misc import check_finite, error_if, is_concrete
from ._interp import (
    catmull_rom_axis,
    flat_indices,
    gather,
    linear_axis,
    pad_periodic,
    pad_quadratic,
    tensor_weights,
    time_stencil,
)

Staggering = Literal["mac", "nodes"]
SpaceOutside = Literal["clamp", "zero", "periodic"]
TimeInterpolation = Literal["linear", "cubic"]
Method = Literal["linear", "curl"]

STAGGERINGS = ("mac", "nodes")
OUTSIDE_MODES = ("clamp", "zero", "periodic")
TIME_INTERPOLATIONS = ("linear", "cubic")
METHODS = ("linear", "curl")

_OWNER = "SimulatedField"


def _choice(name: str, value, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{_OWNER}: `{name}` must be one of {choices}, got {value!r}.")


def _as_float(value, name: str) -> Array:
    host = isinstance(value, np.ndarray | list | tuple | float | int)
    # Host data is converted on the host and put on the device as it is (eagerly,
    # `jnp.asarray` and `astype` compile a program per shape and dtype).
    arr = np.asarray(value) if host else jnp.asarray(value)
    if jnp.issubdtype(arr.dtype, jnp.integer) and not jnp.issubdtype(arr.dtype, jnp.bool_):
        arr = arr.astype(jnp.result_type(float))
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        raise ValueError(
            f"{_OWNER}: `{name}` must be a real floating array, got dtype {arr.dtype}."
        )
    if host:
        return jax.device_put(arr.astype(jax.dtypes.canonicalize_dtype(arr.dtype)))
    return arr


def _finite(value: Array, name: str) -> Array:
    # Concrete data is checked once here with NumPy (an eager jnp reduction would compile
    # a kernel per shape); data traced inside `jit` carries a runtime check with it.
    if is_concrete(value):
        bad = np.argwhere(~np.isfinite(np.asarray(value)))
        if bad.size:
            raise ValueError(
                f"{_OWNER}: `{name}` holds {bad.shape[0]} NaN or inf entries (first at index "
                f"{bad[0].tolist()})."
            )
        return value
    return check_finite(value, name, _OWNER)


def _centred(staggering: str, dim: int, component: int) -> tuple[bool, ...]:
    """Per axis, whether component `component`'s samples sit at cell centres."""
    if staggering == "nodes":
        return (False,) * dim
    return tuple(a != component for a in range(dim))


def _potential_2d(faces, h, xp) -> Array:
    # The discrete stream function at the nodes, `u = d psi / dy`, `v = -d psi / dx`:
    # `psi[i, 0] = -sum_{i' < i} h_x v[i', 0]`, then up each column
    # `psi[i, j] = psi[i, 0] + sum_{j' < j} h_y u[i, j']`. Its face differences give
    # back every face value exactly when the record's discrete divergence is zero.
    u, v = faces
    t = u.shape[0]
    zero = xp.zeros((t, 1), u.dtype)
    bottom = -xp.concatenate([zero, xp.cumsum(h[0] * v[:, :, 0], axis=1)], axis=1)
    zcol = xp.zeros((*u.shape[:2], 1), u.dtype)
    up = xp.concatenate([zcol, xp.cumsum(h[1] * u, axis=2)], axis=2)
    return bottom[:, :, None] + up


def _potential_3d(faces, h, xp) -> tuple[Array, Array]:
    # A discrete vector potential in the gauge A_x = 0 on the cell edges:
    # A_y at (i h_x, (j + 1/2) h_y, k h_z) is `sum_{i' < i} h_x w[i', j, k]`, and
    # A_z at (i h_x, j h_y, (k + 1/2) h_z) is
    # `-sum_{i' < i} h_x v[i', j, k] + sum_{j' < j} h_y u[0, j', k]`. Its discrete curl
    # gives back every face value exactly when the discrete divergence is zero (the
    # line-integral construction of `flowjax.bake(method="curl")`, on the lattice).
    u, v, w = faces

    def running(a, axis, step):
        shape = list(a.shape)
        shape[axis] = 1
        z = xp.zeros(shape, a.dtype)
        return xp.concatenate([z, xp.cumsum(step * a, axis=axis)], axis=axis)

    a_y = running(w, 1, h[0])
    face = running(u[:, 0], 1, h[1])
    a_z = -running(v, 1, h[0]) + face[:, None]
    return a_y, a_z


class SimulatedField(AbstractField):
    """A stored fluid run `v_d(x, t)`: velocity frames on a lattice, interpolated in space and time.

    Gates (1994), sections 1.2.3 and 4.6 and eq. 4.18-4.20: a simulated flow `v_d` is one
    more term of the superposition `c_d v_d + sum_i c_i(t) v_i + c_t v_t` of the modeled
    primitives and the turbulence, so the animator can move continuously between
    simulated and designed motion by keying the weights. A `SimulatedField` is an
    ordinary field: it samples, bakes, advects, differentiates and superposes like any
    other (blend it with `flowjax.Superposition` and `flowjax.Keyframes` weights).

    Build it with [`flowjax.SimulatedField.from_staggered`][] (a MAC record, 2D or 3D),
    [`flowjax.SimulatedField.from_nodes`][] (collocated samples on a [`flowjax.Grid`][])
    or [`flowjax.load_simulation`][] (a `.npz` file).

    **Space.** With `method="linear"` (the default) each velocity component is
    interpolated multilinearly on its own lattice: on a MAC record component `d` lives
    on the faces normal to axis `d` (standard MAC interpolation); on a node record all
    three live on the nodes. Affine velocity fields are reproduced exactly in the whole
    box (the half cells between the outermost cell-centred samples and the walls are
    extrapolated linearly), and smooth fields to `O(h^2)`.

    *Divergence.* For a MAC record, the analytic divergence of the linear interpolant
    at the centre of every cell equals that cell's discrete divergence
    `sum_d (u_d[i + e_d] - u_d[i]) / h_d` exactly, because there each `d u_d / d x_d` is
    the face difference. Elsewhere `d u_d / d x_d` is the face difference interpolated
    across the other axes, each by a different stencil, so even a record whose discrete
    divergence is zero everywhere (a projection solver's output) gives an interpolant
    whose divergence is zero at the cell centres and `O(h)` in between (the difference
    of two interpolants of the velocity gradient). Node records have an `O(h)`
    divergence everywhere, like [`flowjax.GridField`][].

    With `method="curl"` (MAC records; in 3D with `outside` `"clamp"` or `"zero"`) the
    record is turned once into a discrete stream function (2D) or a vector potential in
    the gauge `A_x = 0` on the cell edges (3D), by the line-integral construction whose
    discrete curl gives back every face value when the record's discrete divergence is
    zero. A periodic 2D record keeps each frame's mean velocity apart (a uniform term)
    and takes the stream function of the rest, which is then periodic. The field is the
    analytic curl of a Catmull-Rom (C^1 piecewise cubic) interpolant of that potential:
    its divergence is zero to round-off everywhere in the box whatever the data, the
    velocity is continuous, affine divergence-free fields are reproduced exactly, and
    smooth ones to `O(h^2)`. If the record's discrete divergence is not zero, the curl
    field is a divergence-free field that matches the faces the line integrals run over
    and not the others. Each evaluation reads `4^dim` potential samples per frame
    instead of `2^dim` velocities.

    **Time.** Frames are interpolated linearly (`time_interpolation="linear"`), or by
    a C^1 Hermite cubic with Catmull-Rom tangents (`"cubic"`: centred differences
    between frames, one-sided at the first and last), which is exact at the frames,
    reproduces fields linear in time, and reproduces quadratics on interior intervals
    of equally spaced frames. Outside `[times[0], times[-1]]` the first or last frame
    is held (clamped in time). A record of one frame is steady.

    **Outside the box** (`outside`): `"clamp"` gives the value at the nearest point of
    the box; `"zero"` gives zero velocity; `"periodic"` wraps the point into the box
    along every axis (for periodic data the last face or node along each axis equals the
    first, which is checked). A 2D record uses `x[:2]` of the point and returns a zero
    `z` component (the flow is the same in every plane `z = const`).

    All arrays are ordinary leaves, so new values never retrace; the field is
    differentiable with respect to the stored values (the potential, for
    `method="curl"`), the box, the frame times and `x`, and is NaN-free at faces and
    corners. NaN or inf in the data is an error when the field is built.

    **Attributes:** `lower`, `upper` (shape `(dim,)`), `times` (shape `(frames,)`),
    `components` (the stored velocity arrays: `dim` face arrays for a MAC record, three
    node arrays of shape `(frames, nx, ny, nz)` for a node record), `potential`
    (`method="curl"` only), and the static `staggering`, `outside`,
    `time_interpolation`, `method`, `length_unit`, `time_unit`.

    ```python
    # A 2D Taylor-Green record on 32 x 32 cells, 3 frames, from its stream function.
    n, L = 32, 2 * jnp.pi
    psi = lambda x, y, t: jnp.sin(x) * jnp.sin(y) * jnp.exp(-t)
    xs = jnp.linspace(0.0, L, n + 1)
    times = jnp.array([0.0, 0.5, 1.0])
    P = psi(xs[None, :, None], xs[None, None, :], times[:, None, None])
    u = jnp.diff(P, axis=2) / (L / n)     # (3, n + 1, n): fluxes through x-faces
    v = -jnp.diff(P, axis=1) / (L / n)    # (3, n, n + 1)
    field = flowjax.SimulatedField.from_staggered([0.0, 0.0], [L, L], times, (u, v),
                                                  outside="periodic")
    field(jnp.array([1.0, 2.0, 0.0]), 0.25)
    ```
    """

    lower: Float[Array, " dim"]
    upper: Float[Array, " dim"]
    times: Float[Array, " frames"]
    components: tuple[Float[Array, "frames ..."], ...]
    potential: tuple[Float[Array, "frames ..."], ...]
    staggering: Staggering = eqx.field(static=True)
    outside: SpaceOutside = eqx.field(static=True)
    time_interpolation: TimeInterpolation = eqx.field(static=True)
    method: Method = eqx.field(static=True)
    length_unit: str = eqx.field(static=True)
    time_unit: str = eqx.field(static=True)

    def __init__(
        self,
        lower: Float[ArrayLike, " dim"],
        upper: Float[ArrayLike, " dim"],
        times: Float[ArrayLike, " frames"],
        components,
        *,
        staggering: Staggering = "mac",
        outside: SpaceOutside = "clamp",
        time_interpolation: TimeInterpolation = "linear",
        method: Method = "linear",
        length_unit: str = "m",
        time_unit: str = "s",
    ):
        """Low-level constructor; prefer `from_staggered`, `from_nodes` or `load_simulation`.

        **Arguments:**

        - `lower`, `upper`: the box, shape `(dim,)`.
        - `times`: frame times, shape `(frames,)`, strictly increasing.
        - `components`: for `staggering="mac"`, the `dim` face arrays of
          [`flowjax.SimulatedField.from_staggered`][]; for `"nodes"`, three arrays of shape
          `(frames, nx, ny, nz)` (the velocity components at the nodes).
        - `staggering`, `outside`, `time_interpolation`, `method`: see above.
        - `length_unit`, `time_unit`: free-text units of the record (metadata carried to
          files; the velocity is in `length_unit / time_unit`).
        """
        _choice("staggering", staggering, STAGGERINGS)
        _choice("outside", outside, OUTSIDE_MODES)
        _choice("time_interpolation", time_interpolation, TIME_INTERPOLATIONS)
        _choice("method", method, METHODS)
        for name, unit in (("length_unit", length_unit), ("time_unit", time_unit)):
            if not isinstance(unit, str):
                raise ValueError(f"{_OWNER}: `{name}` must be a string, got {unit!r}.")
        lower = _as_float(lower, "lower")
        upper = _as_float(upper, "upper")
        times = _as_float(times, "times")
        if lower.ndim != 1 or lower.shape[0] not in (2, 3) or upper.shape != lower.shape:
            raise ValueError(
                f"{_OWNER}: `lower` and `upper` must both have shape (2,) or (3,), got "
                f"{lower.shape} and {upper.shape}."
            )
        dim = lower.shape[0]
        if staggering == "nodes" and dim != 3:
            raise ValueError(f"{_OWNER}: a node record is 3D; `lower` must have shape (3,).")
        if times.ndim != 1 or times.shape[0] < 1:
            raise ValueError(
                f"{_OWNER}: `times` must have shape (frames,) with frames >= 1, got {times.shape}."
            )
        n_frames = times.shape[0]
        if not isinstance(components, tuple | list):
            raise ValueError(
                f"{_OWNER}: `components` must be a tuple of arrays, got "
                f"{type(components).__name__}."
            )
        want = dim if staggering == "mac" else 3
        if len(components) != want:
            raise ValueError(
                f"{_OWNER}: `components` must hold {want} arrays (one per velocity component), "
                f"got {len(components)}."
            )
        comps = tuple(_as_float(c, f"components[{d}]") for d, c in enumerate(components))
        cells = _cells(comps, staggering, dim, n_frames)
        if method == "curl":
            if staggering != "mac":
                raise ValueError(
                    f"{_OWNER}: `method='curl'` needs a MAC record (staggering 'mac')."
                )
            if outside == "periodic" and dim == 3:
                raise ValueError(
                    f"{_OWNER}: `method='curl'` supports `outside='periodic'` only in 2D (the "
                    "gauge A_x = 0 potential of a 3D periodic flow is not periodic); use "
                    "method='linear'."
                )
            if min(cells) < 3:
                raise ValueError(
                    f"{_OWNER}: `method='curl'` needs at least 3 cells per axis, got {cells}."
                )
        dtype = jnp.result_type(lower, upper, times, *comps)
        lower, upper, times = lower.astype(dtype), upper.astype(dtype), times.astype(dtype)
        comps = tuple(c.astype(dtype) for c in comps)
        if is_concrete(lower) and is_concrete(upper):
            lo, hi = np.asarray(lower), np.asarray(upper)
            if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
                raise ValueError(
                    f"{_OWNER}: need finite `lower` < `upper` on every axis, got lower="
                    f"{lo.tolist()}, upper={hi.tolist()}."
                )
        if is_concrete(times):
            tn = np.asarray(times)
            if not np.all(np.isfinite(tn)):
                raise ValueError(f"{_OWNER}: `times` holds NaN or inf: {tn.tolist()}.")
            step = np.diff(tn)
            if np.any(step <= 0):
                k = int(np.argmax(step <= 0))
                raise ValueError(
                    f"{_OWNER}: `times` must be strictly increasing, got times[{k + 1}] = "
                    f"{tn[k + 1]:g} after times[{k}] = {tn[k]:g}."
                )
        else:
            times = error_if(
                times,
                ~jnp.all(jnp.isfinite(times)) | jnp.any(jnp.diff(times) <= 0),
                f"{_OWNER}: `times` must be finite and strictly increasing.",
            )
        comps = tuple(_finite(c, f"components[{d}]") for d, c in enumerate(comps))
        if outside == "periodic":
            for d, c in enumerate(comps):
                _check_periodic(c, _centred(staggering, dim, d if staggering == "mac" else -1), d)
        potential: tuple[Array, ...] = ()
        if method == "curl":
            # Once per record, in NumPy when the data is concrete: a dozen eager jnp
            # operations would each compile a kernel for their shapes.
            concrete = all(is_concrete(a) for a in (lower, upper, *comps))
            xp = np if concrete else jnp
            data = tuple(xp.asarray(c) for c in comps)
            h = (xp.asarray(upper) - xp.asarray(lower)) / xp.asarray(cells, dtype)
            h = h.astype(dtype)
            periodic = outside == "periodic"
            mean = None
            if periodic:
                # The stream function of a periodic flow with a net drift is not periodic
                # (psi = U y for a uniform U): store the mean velocity of each frame apart,
                # as a uniform (divergence-free) term, and the stream function of the rest,
                # which is periodic when the discrete divergence is zero (the flux through
                # every section is then the same).
                mean = xp.stack(
                    [
                        xp.mean(data[0][:, :-1], axis=(1, 2)),
                        xp.mean(data[1][:, :, :-1], axis=(1, 2)),
                    ],
                    -1,
                )
                data = (data[0] - mean[:, 0, None, None], data[1] - mean[:, 1, None, None])
            raw = (_potential_2d(data, h, xp),) if dim == 2 else _potential_3d(data, h, xp)
            padded = []
            for a in raw:
                for axis in range(1, a.ndim):
                    a = pad_periodic(a, axis, xp) if periodic else pad_quadratic(a, axis, xp)
                padded.append(jnp.asarray(a, dtype))
            if mean is not None:
                padded.append(jnp.asarray(mean, dtype))
            potential = tuple(padded)
        self.lower = lower
        self.upper = upper
        self.times = times
        self.components = comps
        self.potential = potential
        self.staggering = staggering
        self.outside = outside
        self.time_interpolation = time_interpolation
        self.method = method
        self.length_unit = length_unit
        self.time_unit = time_unit

    # -- constructors ----------------------------------------------------------------------

    @classmethod
    def from_staggered(
        cls,
        lower: Float[ArrayLike, " dim"],
        upper: Float[ArrayLike, " dim"],
        times: Float[ArrayLike, " frames"],
        faces,
        *,
        outside: SpaceOutside = "clamp",
        time_interpolation: TimeInterpolation = "linear",
        method: Method = "linear",
        length_unit: str = "m",
        time_unit: str = "s",
    ) -> "SimulatedField":
        """A MAC (staggered) record, the native output of a grid Navier-Stokes solver.

        **Arguments:**

        - `lower`, `upper`: shape `(dim,)` with `dim` 2 or 3, the box of the cell grid.
        - `times`: shape `(frames,)`, strictly increasing frame times.
        - `faces`: a tuple of `dim` arrays; array `d` has shape `(frames, *N)` with `N[d]`
          replaced by `N[d] + 1`, where `N` is the number of cells per axis (at least 2),
          and holds velocity component `d` at the centres of the cell faces normal to
          axis `d`: face `i` along axis `d` sits at `lower[d] + i * h[d]`,
          `h = (upper - lower) / N`, and at cell centres `lower + (j + 1/2) h` along the
          other axes. For periodic data the last face along `d` equals the first.
        - `outside`: `"clamp"`, `"zero"` or `"periodic"`.
        - `time_interpolation`: `"linear"` or `"cubic"`.
        - `method`: `"linear"` (MAC interpolation) or `"curl"` (exactly divergence-free).
        - `length_unit`, `time_unit`: the record's units (metadata).

        **Returns:** a [`flowjax.SimulatedField`][].
        """
        return cls(
            lower,
            upper,
            times,
            tuple(faces),
            staggering="mac",
            outside=outside,
            time_interpolation=time_interpolation,
            method=method,
            length_unit=length_unit,
            time_unit=time_unit,
        )

    @classmethod
    def from_nodes(
        cls,
        grid: Grid,
        times: Float[ArrayLike, " frames"],
        velocity: Float[ArrayLike, "frames nx ny nz 3"],
        *,
        outside: SpaceOutside = "clamp",
        time_interpolation: TimeInterpolation = "linear",
        length_unit: str = "m",
        time_unit: str = "s",
    ) -> "SimulatedField":
        """A collocated record: velocities at the nodes of a [`flowjax.Grid`][], per frame.

        **Arguments:**

        - `grid`: the [`flowjax.Grid`][]; node `(i, j, k)` at `grid.points()[i, j, k]`.
        - `times`: shape `(frames,)`, strictly increasing.
        - `velocity`: shape `(frames, nx, ny, nz, 3)` with `(nx, ny, nz) = grid.shape`.
          For periodic data the last node along each axis equals the first.
        - `outside`, `time_interpolation`, `length_unit`, `time_unit`: as for
          [`flowjax.SimulatedField.from_staggered`][] (node records use
          `method="linear"`, trilinear in space).

        **Returns:** a [`flowjax.SimulatedField`][].
        """
        if not isinstance(grid, Grid):
            raise ValueError(f"{_OWNER}: `grid` must be a flowjax.Grid, got {type(grid).__name__}.")
        velocity = _as_float(velocity, "velocity")
        want = (*np.shape(times)[:1], *grid.shape, 3)
        if velocity.shape != want:
            raise ValueError(
                f"{_OWNER}: `velocity` must have shape (frames, nx, ny, nz, 3) = {want}, got "
                f"{velocity.shape}."
            )
        if is_concrete(velocity):  # sliced on the host (eagerly, a program per slice)
            host = np.asarray(velocity)
            comps = tuple(jax.device_put(np.ascontiguousarray(host[..., c])) for c in range(3))
        else:
            comps = tuple(velocity[..., c] for c in range(3))
        return cls(
            grid.lower,
            grid.upper,
            times,
            comps,
            staggering="nodes",
            outside=outside,
            time_interpolation=time_interpolation,
            length_unit=length_unit,
            time_unit=time_unit,
        )

    # -- shape information -----------------------------------------------------------------

    @property
    def dim(self) -> int:
        """2 or 3: the dimension of the record."""
        return self.lower.shape[0]

    @property
    def cells(self) -> tuple[int, ...]:
        """The number of cells per axis (`nodes - 1` for a node record)."""
        return _cells(self.components, self.staggering, self.dim, self.times.shape[0])

    @property
    def num_frames(self) -> int:
        """The number of stored frames."""
        return self.times.shape[0]

    @property
    def spacing(self) -> Float[Array, " dim"]:
        """The cell size along each axis, `(upper - lower) / cells`."""
        return (self.upper - self.lower) / jnp.asarray(self.cells, self.lower.dtype)

    # -- evaluation ------------------------------------------------------------------------

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        x = as_point(x, _OWNER)
        dim = self.dim
        dtype = jnp.result_type(x, self.lower)
        p = x[:dim].astype(dtype)
        lower, upper = self.lower.astype(dtype), self.upper.astype(dtype)
        if self.outside == "periodic":
            inner = lower + jnp.mod(p - lower, upper - lower)
        else:
            inner = jnp.clip(p, lower, upper)
        frames, wt = time_stencil(self.times, t, self.time_interpolation == "cubic")
        wt = wt.astype(dtype)
        # Index coordinates in cells from the lower corner: a product with the reciprocal
        # spacing (one per record, not per point).
        scale = jnp.asarray(self.cells, dtype) / (upper - lower)
        u = (inner - lower) * scale
        if self.method == "curl":
            v = self._curl(u, frames, wt, scale)
        else:
            v = jnp.stack([self._linear(c, u, frames, wt) for c in range(len(self.components))])
        v = v.astype(dtype)
        if dim == 2:
            v = jnp.concatenate([v, jnp.zeros((1,), dtype)])
        if self.outside == "zero":
            inside = jnp.all((p >= lower) & (p <= upper))
            v = jnp.where(inside, v, jnp.zeros_like(v))
        return v

    def _linear(self, c: int, u: Array, frames: Array, wt: Array) -> Array:
        values = self.components[c]
        shape = values.shape[1:]
        centred = _centred(self.staggering, self.dim, c)
        periodic = self.outside == "periodic"
        idx, ws = [], []
        for a in range(self.dim):
            ua = u[a] - 0.5 if centred[a] else u[a]
            i, w = linear_axis(ua, shape[a], centred[a], periodic)
            idx.append(i)
            ws.append(w)
        # Eight scattered reads per frame: for a 2^dim stencil this measured faster on CPU
        # than the sliced gather `_block` (148 ms against 204 ms for 1e5 points of a
        # 64^3 record; the 4^dim stencil of the curl is the other way round).
        rows = gather(values, frames, flat_indices(idx, shape))
        return wt @ rows @ tensor_weights(ws).astype(rows.dtype)

    def _gradient(self, a: Array, centred: tuple[bool, ...], u, frames, wt, scale) -> list[Array]:
        # The gradient (world units) of the Catmull-Rom interpolant of one padded
        # potential array at index coordinates `u`.
        shape = tuple(n - 2 for n in a.shape[1:])
        idx, w, dw = [], [], []
        for ax in range(self.dim):
            ua = u[ax] - 0.5 if centred[ax] else u[ax]
            i, wa, dwa = catmull_rom_axis(ua, shape[ax])
            idx.append(i)
            w.append(wa)
            dw.append(dwa)
        rows = _block(a, frames, [i[0] for i in idx], 4)
        # The derivative weights along each axis sum to zero, so subtracting one sample of
        # the stencil from every sample changes no gradient in exact arithmetic; in
        # floating point it shrinks the terms of each contraction from |A| to about
        # h |v|, which cuts the round-off of `v` and of `div v` (as `CurlGridField` does).
        centre = sum(4 ** (self.dim - 1 - ax) for ax in range(self.dim))
        rows = wt @ (rows - rows[:, centre : centre + 1])
        out = []
        for ax in range(self.dim):
            ws = [dw[b] if b == ax else w[b] for b in range(self.dim)]
            out.append(rows @ tensor_weights(ws).astype(rows.dtype) * scale[ax])
        return out

    def _curl(self, u, frames, wt, scale) -> Array:
        if self.dim == 2:
            psi = self.potential[0]
            gx, gy = self._gradient(psi, (False, False), u, frames, wt, scale)
            v = jnp.stack([gy, -gx])
            if len(self.potential) == 2:  # periodic: the mean drift of each frame
                v = v + wt @ self.potential[1][frames]
            return v
        a_y, a_z = self.potential
        dyx, _, dyz = self._gradient(a_y, (False, True, False), u, frames, wt, scale)
        dzx, dzy, _ = self._gradient(a_z, (False, False, True), u, frames, wt, scale)
        return jnp.stack([dzy - dyz, -dzx, dyx])


def _block(values: Array, frames: Array, starts: list[Array], width: int) -> Array:
    """The `width^dim` block of `values[frame]` from `starts`, for each frame, flattened
    in C order: shape `(len(frames), width^dim)`.

    One sliced gather of contiguous rows rather than `width^dim` scattered reads per
    frame: for the 4^3 stencil of the curl this measured 2.4x faster on CPU under `vmap`
    (724 ms against 1742 ms for 1e5 points of a 64^3 record). The starts are in bounds,
    as the stencils are clipped to the lattice.
    """
    dim = values.ndim - 1
    index = jnp.stack([frames, *(jnp.broadcast_to(s, frames.shape) for s in starts)], -1)
    dims = lax.GatherDimensionNumbers(
        offset_dims=tuple(range(1, dim + 1)),
        collapsed_slice_dims=(0,),
        start_index_map=tuple(range(dim + 1)),
    )
    rows = lax.gather(values, index, dims, (1,) + (width,) * dim, mode="promise_in_bounds")
    return rows.reshape(frames.shape[0], -1)


def _cells(comps, staggering: str, dim: int, n_frames: int) -> tuple[int, ...]:
    """The cell counts implied by the component arrays, with a clear error if they disagree."""
    for d, c in enumerate(comps):
        if c.ndim != 1 + dim:
            raise ValueError(
                f"{_OWNER}: `components[{d}]` must have {1 + dim} axes (frames and {dim} space "
                f"axes), got shape {c.shape}."
            )
        if c.shape[0] != n_frames:
            raise ValueError(
                f"{_OWNER}: `components[{d}]` must have one entry per frame along axis 0 "
                f"({n_frames}, the length of `times`), got shape {c.shape}."
            )
    if staggering == "nodes":
        shape = comps[0].shape[1:]
        for d, c in enumerate(comps):
            if c.shape[1:] != shape:
                raise ValueError(
                    f"{_OWNER}: node components must share one shape, got {shape} and "
                    f"{c.shape[1:]} for components[{d}]."
                )
        cells = tuple(n - 1 for n in shape)
    else:
        cells = tuple(comps[d].shape[1 + d] - 1 for d in range(dim))
        for d, c in enumerate(comps):
            want = (n_frames, *(n + 1 if a == d else n for a, n in enumerate(cells)))
            if c.shape != want:
                raise ValueError(
                    f"{_OWNER}: face array `faces[{d}]` must have shape {want} (frames, then the "
                    f"cell counts {cells} with axis {d} one longer), got {c.shape}."
                )
    # Linear interpolation needs two samples per axis: two nodes, or two cell centres.
    least = 1 if staggering == "nodes" else 2
    if min(cells) < least:
        what = "2 nodes" if staggering == "nodes" else "2 cells"
        raise ValueError(f"{_OWNER}: the record needs at least {what} per axis, got cells={cells}.")
    return cells


def _check_periodic(c: Array, centred: tuple[bool, ...], d: int) -> None:
    # Along node-like axes a periodic record repeats its first sample at the end.
    if not is_concrete(c):
        return
    a = np.asarray(c)
    tol = 1e-5 * max(1.0, float(np.max(np.abs(a))) if a.size else 1.0)
    for ax, cen in enumerate(centred):
        if cen:
            continue
        first = np.take(a, 0, axis=ax + 1)
        last = np.take(a, -1, axis=ax + 1)
        gap = float(np.max(np.abs(first - last)))
        if gap > tol:
            raise ValueError(
                f"{_OWNER}: with `outside='periodic'` the last sample of `components[{d}]` "
                f"along space axis {ax} must equal the first (the period closes there), but "
                f"they differ by up to {gap:.3g}."
            )
