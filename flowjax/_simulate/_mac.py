"""The staggered (MAC) grid, its boundaries, and the discrete operators on it.

Gates (1994), sections 1.2.3 and 4.6: the dynamically simulated flow `v_d` lives on a grid.
Velocity component `d` is stored at the centres of the cell faces normal to axis `d`
(Harlow and Welch's marker-and-cell layout), scalars (pressure, smoke density,
temperature) at the cell centres. On this layout the discrete divergence of a face field
and the discrete gradient of a cell field are exact adjoints (`D = -G^T`), so the
pressure Poisson operator `D G` is symmetric and a projection can remove the discrete
divergence to round-off.

Nothing here is public except [`flowjax.MACGrid`][] and [`flowjax.Boundary`][]. One code
path serves 2D and 3D: the dimension is the length of `MACGrid.shape`.
"""

import itertools
from collections.abc import Sequence
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._misc import as_param, error_if, is_concrete

Kind = Literal["periodic", "free-slip", "no-slip", "open"]
KINDS = ("periodic", "free-slip", "no-slip", "open")
Faces = tuple[Array, ...]


class MACGrid(eqx.Module):
    """A regular staggered grid of `shape` cells filling the box `[lower, upper]`.

    The dimension (2 or 3) is `len(shape)`. Cell `i` has its centre at
    `lower + (i + 1/2) h` with `h = (upper - lower) / shape`; velocity component `d` lives
    at the centres of the faces normal to axis `d`, face `i` along `d` at
    `lower[d] + i h[d]`, so face array `d` has `shape[d] + 1` entries along axis `d`
    (the layout of `flowjax.SimulatedField.from_staggered`).

    **Arguments:**

    - `lower`, `upper`: the corners of the box, shape `(dim,)`, `lower < upper`.
    - `shape`: cells per axis, a tuple of 2 or 3 Python ints, each at least 2 (static:
      it fixes array shapes).

    **Example:**

    ```python
    grid = flowjax.MACGrid(lower=[0.0, 0.0], upper=[1.0, 1.0], shape=(64, 64))
    grid.spacing  # (1/64, 1/64)
    ```
    """

    lower: Float[Array, " dim"] = eqx.field(converter=as_param)
    upper: Float[Array, " dim"] = eqx.field(converter=as_param)
    shape: tuple[int, ...] = eqx.field(static=True, converter=lambda s: _as_shape(s))

    def __check_init__(self):
        dim = len(self.shape)
        for name in ("lower", "upper"):
            value = getattr(self, name)
            if jnp.shape(value) != (dim,):
                raise ValueError(
                    f"MACGrid: `{name}` must have shape ({dim},) for a grid of shape "
                    f"{self.shape}, got shape {jnp.shape(value)}."
                )
        if is_concrete(self.lower) and is_concrete(self.upper):
            lo, hi = np.asarray(self.lower), np.asarray(self.upper)
            if not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)) or np.any(lo >= hi):
                raise ValueError(
                    f"MACGrid: need finite `lower < upper` on every axis, got lower "
                    f"{lo.tolist()} and upper {hi.tolist()}."
                )

    @property
    def dim(self) -> int:
        """2 or 3."""
        return len(self.shape)

    @property
    def spacing(self) -> Float[Array, " dim"]:
        """The cell size `h` per axis."""
        return (self.upper - self.lower) / jnp.asarray(self.shape, self.lower.dtype)

    def face_shape(self, d: int) -> tuple[int, ...]:
        """The shape of face array `d`: `shape` with `shape[d] + 1`."""
        return tuple(n + (a == d) for a, n in enumerate(self.shape))

    def cell_centers(self) -> Float[Array, "*shape dim"]:
        """World positions of the cell centres, shape `(*shape, dim)`."""
        return self._points(None)

    def face_centers(self, d: int) -> Float[Array, "*faces dim"]:
        """World positions of the centres of the faces normal to axis `d`."""
        return self._points(d)

    def _points(self, d: int | None) -> Array:
        h = self.spacing
        axes = []
        for a, n in enumerate(self.shape):
            if a == d:
                axes.append(self.lower[a] + h[a] * jnp.arange(n + 1, dtype=h.dtype))
            else:
                axes.append(self.lower[a] + h[a] * (jnp.arange(n, dtype=h.dtype) + 0.5))
        return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1)


def _as_shape(shape: Any) -> tuple[int, ...]:
    try:
        out = tuple(int(n) for n in shape)
        ok = all(int(n) == n for n in shape)
    except (TypeError, ValueError):
        raise ValueError(f"MACGrid: `shape` must be a tuple of 2 or 3 ints, got {shape!r}.")
    if not ok or len(out) not in (2, 3) or any(n < 2 for n in out):
        raise ValueError(
            f"MACGrid: `shape` must be a tuple of 2 or 3 ints, each at least 2, got {shape!r}."
        )
    return out


class Boundary(eqx.Module):
    """What happens at the six (3D) or four (2D) sides of the simulation box.

    Each axis has a low and a high side, each of one kind:

    - `"periodic"` (both sides of the axis together): the flow leaving one side enters
      the opposite one.
    - `"free-slip"`: a solid wall; the normal velocity is the wall's, the tangential
      velocity slides freely (zero normal gradient).
    - `"no-slip"`: a solid wall; the fluid moves with the wall (normal and tangential
      velocity equal the wall's velocity, `velocity` below: a moving lid).
    - `"open"`: an outflow side; the pressure is zero there and the velocity has zero
      normal gradient, so fluid may leave (or enter) freely.

    **Arguments:**

    - `kinds`: one kind for every side (a string), or one per axis: a string (both
      sides) or a pair `(low, high)`.
    - `velocity`: the wall velocities, shape `(dim, 2, dim)`: `velocity[a, s]` is the
      velocity of the side `s` (0 low, 1 high) of axis `a`. Only solid walls use it; the
      normal component must keep the box's volume (for example zero; checked by
      [`flowjax.Simulation`][], which knows the box). Finite: a NaN or inf raises a
      `ValueError` (inside `jit`, a runtime error). Default zero.
    - `dim`: 2 or 3, needed when `kinds` is one string.

    **Example:**

    ```python
    # The lid-driven cavity: no-slip walls, the top (high y) wall moving at 1 along x.
    flowjax.Boundary.lid_driven(dim=2, speed=1.0)
    # Periodic in x, walls in y and z.
    flowjax.Boundary(("periodic", "free-slip", ("no-slip", "open")))
    ```
    """

    kinds: tuple[tuple[str, str], ...] = eqx.field(static=True)
    velocity: Float[Array, "dim 2 dim"]

    def __init__(
        self,
        kinds: str | Sequence[str | tuple[str, str]],
        velocity: Float[ArrayLike, "dim 2 dim"] | None = None,
        *,
        dim: int | None = None,
    ):
        if isinstance(kinds, str):
            if dim not in (2, 3):
                raise ValueError(
                    f"Boundary: with one kind for every side, give `dim` (2 or 3), got {dim!r}."
                )
            kinds = [kinds] * dim
        per_axis = []
        for a, k in enumerate(kinds):
            pair = (k, k) if isinstance(k, str) else tuple(k)
            if len(pair) != 2 or any(p not in KINDS for p in pair):
                raise ValueError(
                    f"Boundary: `kinds[{a}]` must be one of {KINDS} or a (low, high) pair of "
                    f"them, got {k!r}."
                )
            if ("periodic" in pair) and pair != ("periodic", "periodic"):
                raise ValueError(
                    f"Boundary: `kinds[{a}]` is periodic on one side only ({pair!r}); an axis "
                    "is periodic on both sides or neither."
                )
            per_axis.append(pair)
        if len(per_axis) not in (2, 3) or (dim is not None and len(per_axis) != dim):
            raise ValueError(
                f"Boundary: need one kind per axis (2 or 3 axes), got {len(per_axis)}."
            )
        self.kinds = tuple(per_axis)
        n = len(per_axis)
        if velocity is None:
            velocity = np.zeros((n, 2, n))
        velocity = as_param(velocity)
        if jnp.shape(velocity) != (n, 2, n):
            raise ValueError(
                f"Boundary: `velocity` must have shape {(n, 2, n)} (axis, side, component), "
                f"got shape {jnp.shape(velocity)}."
            )
        self.velocity = check_wall_velocity(velocity, "Boundary: `velocity`")

    @classmethod
    def periodic(cls, dim: int) -> "Boundary":
        """Periodic on every axis."""
        return cls("periodic", dim=dim)

    @classmethod
    def closed(cls, dim: int, kind: str = "free-slip") -> "Boundary":
        """A closed box with resting walls of one kind (`"free-slip"` or `"no-slip"`)."""
        if kind not in ("free-slip", "no-slip"):
            raise ValueError(f"Boundary.closed: `kind` must be a wall kind, got {kind!r}.")
        return cls(kind, dim=dim)

    @classmethod
    def lid_driven(cls, dim: int = 2, speed: float = 1.0) -> "Boundary":
        """The lid-driven cavity: no-slip walls, the high side of axis 1 moving along axis 0
        at `speed` (a finite scalar; it may be a traced value)."""
        if dim not in (2, 3):
            raise ValueError(f"Boundary.lid_driven: `dim` must be 2 or 3, got {dim!r}.")
        speed = as_param(speed)
        if jnp.shape(speed) != ():
            raise ValueError(
                f"Boundary.lid_driven: `speed` must be a scalar, got shape {jnp.shape(speed)}."
            )
        speed = check_wall_velocity(speed, "Boundary.lid_driven: `speed`")
        if is_concrete(speed):  # on the host: eagerly, the update compiles programs
            host = np.zeros((dim, 2, dim), speed.dtype)
            host[1, 1, 0] = np.asarray(speed)
            velocity = jax.device_put(host)
        else:
            velocity = jnp.zeros((dim, 2, dim), speed.dtype).at[1, 1, 0].set(speed)
        return cls("no-slip", velocity, dim=dim)

    @property
    def dim(self) -> int:
        return len(self.kinds)

    def is_periodic(self, a: int) -> bool:
        return self.kinds[a][0] == "periodic"

    @property
    def all_periodic(self) -> bool:
        return all(self.is_periodic(a) for a in range(self.dim))

    @property
    def has_open(self) -> bool:
        return any("open" in pair for pair in self.kinds)


def check_wall_velocity(value: Array, what: str) -> Array:
    """`value` checked finite: a `ValueError` naming `what` now if it holds values, else
    (inside `jit`) a runtime error. A NaN wall speed would otherwise reach only the
    tangential ghost values, and from there the viscosity solve."""
    if is_concrete(value):
        arr = np.asarray(value)
        bad = ~np.isfinite(arr)
        if np.any(bad):
            if arr.ndim == 0:
                raise ValueError(f"{what} must be finite, got {arr.item()}.")
            first = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(
                f"{what} must be finite, got {arr[first].item()} at index {list(first)} "
                "(axis, side, component)."
            )
        return value
    return error_if(value, ~jnp.all(jnp.isfinite(value)), f"{what} holds NaN or inf.")


# -- padding and operators -----------------------------------------------------------------


def _take(x: Array, axis: int, start: int, stop: int | None) -> Array:
    idx = [slice(None)] * x.ndim
    idx[axis] = slice(start, stop)
    return x[tuple(idx)]


def _ghost(interior: Array, kind: str, wall: Array | float, homogeneous: bool) -> Array:
    """The ghost value across a side for a quantity stored half a cell from the side."""
    if kind == "no-slip":
        return (0.0 if homogeneous else 2.0 * wall) - interior
    # free-slip and open: zero normal gradient.
    return interior


def pad_cells(
    q: Array, boundary: Boundary, axes: Sequence[int], component: int | None, homogeneous: bool
) -> Array:
    """Add one ghost layer on each side of the given cell-centred axes of `q`.

    Periodic axes wrap. For a velocity component (`component` set) the walls' ghost
    values enforce the tangential condition (no-slip: the mean of interior and ghost is
    the wall velocity; free-slip and open: zero gradient). For scalars (`component`
    `None`) every non-periodic side has zero normal gradient. With `homogeneous`, the
    wall velocity counts as zero (the linear part of an affine operator).
    """
    for a in axes:
        lo, hi = _take(q, a, 0, 1), _take(q, a, -1, None)
        if boundary.is_periodic(a):
            g_lo, g_hi = hi, lo
        elif component is None:
            g_lo, g_hi = lo, hi
        else:
            k_lo, k_hi = boundary.kinds[a]
            w = boundary.velocity[a, :, component]
            g_lo = _ghost(lo, k_lo, w[0], homogeneous)
            g_hi = _ghost(hi, k_hi, w[1], homogeneous)
        q = jnp.concatenate([g_lo, q, g_hi], axis=a)
    return q


def divergence(faces: Faces, h: Array) -> Array:
    """The discrete divergence at the cell centres: `sum_d (u_d[i+1] - u_d[i]) / h_d`."""
    return sum(jnp.diff(u, axis=d) / h[d] for d, u in enumerate(faces))


def gradient(phi: Array, h: Array, boundary: Boundary, face_open: Faces | None) -> Faces:
    """The discrete gradient of a cell field on the faces (the negative adjoint of
    [`divergence`][]).

    Walls have zero normal gradient (the normal velocity there is prescribed), open sides
    a zero value half a cell outside (`phi = 0` on the side), periodic axes wrap. Faces
    closed by obstacles (`face_open` false) get zero.
    """
    out = []
    for d in range(phi.ndim):
        lo, hi = _take(phi, d, 0, 1), _take(phi, d, -1, None)
        if boundary.is_periodic(d):
            g_lo, g_hi = hi, lo
        else:
            k_lo, k_hi = boundary.kinds[d]
            g_lo = -lo if k_lo == "open" else lo
            g_hi = -hi if k_hi == "open" else hi
        g = jnp.diff(jnp.concatenate([g_lo, phi, g_hi], axis=d), axis=d) / h[d]
        if face_open is not None:
            g = jnp.where(face_open[d], g, 0.0)
        out.append(g)
    return tuple(out)


def face_weights(shape: tuple[int, ...], boundary: Boundary, face_open: Faces | None) -> Faces:
    """How much each face contributes to the diagonal of `-D G` (times `h_d^2`).

    Interior and periodic faces 1, walls 0, open sides 2 (the ghost is `-phi`), faces
    closed by obstacles 0.
    """
    out = []
    for d in range(len(shape)):
        n = shape[d]
        w = np.ones(n + 1)
        if not boundary.is_periodic(d):
            k_lo, k_hi = boundary.kinds[d]
            w[0] = 2.0 if k_lo == "open" else 0.0
            w[-1] = 2.0 if k_hi == "open" else 0.0
        bshape = [1] * len(shape)
        bshape[d] = n + 1
        w = jnp.asarray(w.reshape(bshape))
        if face_open is not None:
            w = jnp.where(face_open[d], w, 0.0)
        else:
            w = jnp.broadcast_to(w, tuple(s + (a == d) for a, s in enumerate(shape)))
        out.append(w)
    return tuple(out)


def vector_laplacian(u: Array, d: int, h: Array, boundary: Boundary, homogeneous: bool) -> Array:
    """The 5- (7-) point Laplacian of face component `d`, with the walls' ghost values.

    Along axis `d` the faces reach the sides; the side faces are prescribed (walls) or
    held (open), and callers mask them out, so they are padded by copying. Along a
    periodic axis `d`, face `N` repeats face `0`.
    """
    dim = u.ndim
    others = [a for a in range(dim) if a != d]
    if boundary.is_periodic(d):
        core = _take(u, d, 0, -1)
        padded_d = jnp.concatenate([_take(core, d, -1, None), core, _take(core, d, 0, 1)], axis=d)
        lap_d = jnp.diff(padded_d, 2, axis=d) / h[d] ** 2
        lap_d = jnp.concatenate([lap_d, _take(lap_d, d, 0, 1)], axis=d)
    else:
        padded_d = jnp.concatenate([_take(u, d, 0, 1), u, _take(u, d, -1, None)], axis=d)
        lap_d = jnp.diff(padded_d, 2, axis=d) / h[d] ** 2
    out = lap_d
    padded = pad_cells(u, boundary, others, d, homogeneous)
    for a in others:
        # Strip the ghost layers of the other padded axes before differencing along `a`.
        q = padded
        for b in others:
            if b != a:
                q = _take(q, b, 1, -1)
        out = out + jnp.diff(q, 2, axis=a) / h[a] ** 2
    return out


def side_masks(shape: tuple[int, ...], boundary: Boundary) -> Faces:
    """Per face array: true where the face's normal velocity is free (not a wall side)."""
    out = []
    for d in range(len(shape)):
        n = shape[d]
        m = np.ones(n + 1, bool)
        if not boundary.is_periodic(d):
            k_lo, k_hi = boundary.kinds[d]
            m[0] = k_lo == "open"
            m[-1] = k_hi == "open"
        bshape = [1] * len(shape)
        bshape[d] = n + 1
        full = tuple(s + (a == d) for a, s in enumerate(shape))
        out.append(jnp.broadcast_to(jnp.asarray(m.reshape(bshape)), full))
    return tuple(out)


def apply_walls(faces: Faces, boundary: Boundary) -> Faces:
    """Set the wall sides' normal velocity to the walls' and repeat periodic faces."""
    out = []
    for d, u in enumerate(faces):
        if boundary.is_periodic(d):
            u = jnp.concatenate([_take(u, d, 0, -1), _take(u, d, 0, 1)], axis=d)
        else:
            k_lo, k_hi = boundary.kinds[d]
            idx_lo = [slice(None)] * u.ndim
            idx_lo[d] = 0
            idx_hi = [slice(None)] * u.ndim
            idx_hi[d] = -1
            if k_lo != "open":
                u = u.at[tuple(idx_lo)].set(boundary.velocity[d, 0, d])
            if k_hi != "open":
                u = u.at[tuple(idx_hi)].set(boundary.velocity[d, 1, d])
        out.append(u)
    return tuple(out)


# -- interpolation -------------------------------------------------------------------------


def point_axes(grid: MACGrid, component: int | None) -> list[Array]:
    """The world coordinates of the face centres of `component` (or the cell centres for
    `None`), one full-shape array per axis: the points of [`MACGrid.face_centers`][] in
    struct-of-arrays form."""
    h = grid.spacing
    shape = grid.shape if component is None else grid.face_shape(component)
    out = []
    for a, n in enumerate(shape):
        k = jnp.arange(n, dtype=h.dtype)
        line = grid.lower[a] + h[a] * (k if a == component else k + 0.5)
        bshape = [1] * len(shape)
        bshape[a] = n
        out.append(jnp.broadcast_to(line.reshape(bshape), shape))
    return out


def index_coordinates(
    x: Sequence[Array], grid: MACGrid, boundary: Boundary, component: int | None
) -> list[Array]:
    """Map world points (one array per axis) to index coordinates of a padded staggered
    array, one array per axis.

    For the face axis of `component` the index is `(x - lower) / h` into the unpadded
    face array; for cell-centred axes it is `(x - lower) / h + 1/2` into the array padded
    by [`pad_cells`][] (ghost layer first). Periodic axes wrap, other axes are clamped to
    the box (a backtrace that leaves the box reads the side's value).
    """
    h = grid.spacing
    cols = []
    for a, n in enumerate(grid.shape):
        sa = (x[a] - grid.lower[a]) / h[a]
        if boundary.is_periodic(a):
            sa = jnp.mod(sa, n)
        else:
            sa = jnp.clip(sa, 0.0, float(n))
        cols.append(sa if a == component else sa + 0.5)
    return cols


def interpolate(values: Array, idx: Sequence[Array], with_range: bool = False):
    """Multilinear interpolation of `values` at index coordinates `idx` (one array per
    axis, all of one shape).

    With `with_range`, also the minimum and maximum of the `2^dim` values the
    interpolant reads (the clamping limiter of MacCormack and BFECC advection).

    Fast on CPU because the points are kept as one array per axis (struct of arrays):
    each interpolation is then one loop over contiguous points, where an `(..., dim)`
    layout makes XLA interleave the components in one fused loop. Each corner is one
    gather from the flattened array at the cell's flat index plus the corner's constant
    offset, in `promise_in_bounds` mode (the cell index is clamped to the array first, so
    every read is in bounds): no bounds clamp per read, and the `2^dim` reads share one
    index computation. The corners are summed in a fixed order.
    """
    dim = values.ndim
    shape = values.shape
    strides = np.cumprod((1,) + tuple(shape[::-1]))[:-1][::-1]
    i0 = [jnp.clip(jnp.floor(idx[a]), 0, shape[a] - 2).astype(jnp.int32) for a in range(dim)]
    f = [idx[a] - i0[a] for a in range(dim)]
    base = i0[0] * int(strides[0])
    for a in range(1, dim):
        base = base + i0[a] * int(strides[a])
    flat = values.reshape(-1)
    total = 0.0
    lo = hi = None
    for corner in itertools.product((0, 1), repeat=dim):
        offset = sum(int(strides[a]) * c for a, c in enumerate(corner))
        v = flat.at[base + offset].get(mode="promise_in_bounds")
        w = 1.0
        for a, c in enumerate(corner):
            w = w * (f[a] if c else 1.0 - f[a])
        total = total + w * v
        if with_range:
            lo = v if lo is None else jnp.minimum(lo, v)
            hi = v if hi is None else jnp.maximum(hi, v)
    if with_range:
        return total, lo, hi
    return total
