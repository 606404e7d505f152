"""The vortex population: a fixed-capacity pytree stepped with the mean flow (section 4.5)."""

import math
import warnings
from collections.abc import Sequence
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from .._advect import rk4_step
from .._custom_types import Point, TimeLike, Vector
from .._field._base import AbstractField, as_point
from .._kernels._cull import (
    DEFAULT_CELL_CAPACITY,
    MAX_TABLE_SIZE,
    SPILL,
    VortexTable,
    build_table,
    dense_velocities,
    fitting_cell_capacity,
    table_occupancy,
    table_velocities,
)
from .._misc import as_inexact, error_if, filter_jit, is_concrete
from ._blob import blob_velocities
from ._source import NUM_UNIFORMS, TurbulentSource

# The per-vortex attributes a source draws at birth (see `TurbulentSource.sample_vortices`).
_BIRTH_FIELDS = (
    "position",
    "axis",
    "radius",
    "strength",
    "lifetime",
    "growth",
    "fade_in",
    "fade_out",
)


class TurbulenceState(eqx.Module):
    """The data (not a field): the vortices alive at one time, or stacked over the frames
    of [`flowjax.simulate_turbulence`][]; a fixed-capacity population with an alive mask.

    Every array has a leading axis of size `capacity` (one slot per possible vortex), so
    the state has fixed shapes and steps inside `jit` and `jax.lax.scan`. Each vortex is a
    [`flowjax.VortexBlob`][] at `position` with unit `axis`, whose radius and strength
    evolve with its `age` as [`flowjax.TurbulentSource`][] describes. A dead slot keeps
    the values of the vortex that last used it (its final position included), with
    `alive = False`. [`flowjax.simulate_turbulence`][] returns this class with one more
    leading axis, over frames.

    **Fields:**

    - `time`: the time of this state.
    - `position`, `axis`: shape `(capacity, 3)`.
    - `radius`, `strength`, `lifetime`, `growth`, `fade_in`, `fade_out`, `age`: shape
      `(capacity,)`; `radius` and `strength` are the values at birth and at full strength.
    - `alive`: boolean, shape `(capacity,)`.
    - `source`: the index of the emitting source, shape `(capacity,)`.
    - `spawned`: the number of vortices born so far.
    - `overflow`: the number of births dropped so far because every slot was taken (raise
      the capacity if it is nonzero).
    """

    # `*f`: the frame axis of stacked states (none for a single state).
    time: Float[Array, "*f"]
    position: Float[Array, "*f c 3"]
    axis: Float[Array, "*f c 3"]
    radius: Float[Array, "*f c"]
    strength: Float[Array, "*f c"]
    lifetime: Float[Array, "*f c"]
    growth: Float[Array, "*f c"]
    fade_in: Float[Array, "*f c"]
    fade_out: Float[Array, "*f c"]
    age: Float[Array, "*f c"]
    alive: Bool[Array, "*f c"]
    source: Int[Array, "*f c"]
    spawned: Int[Array, "*f"]
    overflow: Int[Array, "*f"]

    @property
    def capacity(self) -> int:
        """The number of slots."""
        return self.position.shape[-2]

    def current_radius(self) -> Float[Array, "*f c"]:
        """The support radius of each vortex now, `R0 (1 + (growth - 1) age / lifetime)`,
        and 0 for dead slots: the turbulent velocity is exactly zero farther than this
        from every vortex (what spatial culling needs)."""
        return jnp.where(self.alive, _radius_at(self, self.age), 0.0)

    def num_alive(self) -> Int[Array, "*f"]:
        """The number of vortices alive."""
        return jnp.sum(self.alive, axis=-1, dtype=jnp.int32)


def _max_count(capacity: int) -> int:
    # Births per step are counted exactly up to this many; more than twice the capacity in
    # one step overflows anyway.
    return 2 * capacity + 16


def _poisson_quantile(u: Array, lam: Array, max_count: int) -> Int[Array, ""]:
    """A Poisson(`lam`) draw by inverting its CDF at the uniform number `u`.

    `N = #{k : F(k) <= u}` over `k < max_count` (so the result saturates at `max_count`).
    The probabilities are summed from log space, `log p_k = k log(lam) - lam - log k!`,
    which needs no rejection loop, scaled by the largest before `exp`, so that no `lam`
    underflows them all. The CDF is
    divided by its last value so that it ends at exactly 1: otherwise a `u` within
    round-off of 1 could exceed every rounded `F(k)` and give `max_count` births.
    """
    k = np.arange(max_count)
    # log k! as a running sum of log j, in float64 (SciPy's gammaln is not needed for
    # integers, and importing scipy.special would slow every `import flowjax`).
    log_fact = jnp.asarray(
        np.concatenate([[0.0], np.cumsum(np.log(np.arange(1.0, max_count)))])[:max_count], lam.dtype
    )
    safe = jnp.where(lam > 0, lam, 1.0)
    log_pmf = jnp.asarray(k, lam.dtype) * jnp.log(safe) - safe - log_fact
    # Relative to the largest term: where `lam` is far beyond `max_count` every term
    # underflows (`lam = 6000`, `max_count = 4016`: `exp(-372)`), and the draw saturates.
    pmf = jnp.exp(log_pmf - jnp.max(log_pmf))
    cdf = jnp.cumsum(pmf)
    cdf = cdf / cdf[-1]
    n = jnp.sum(cdf <= u, dtype=jnp.int32)
    return jnp.where(lam > 0, n, 0)


def _ramp(u: Array) -> Array:
    return jnp.sin(0.5 * math.pi * jnp.clip(u, 0.0, 1.0)) ** 2


def envelope(age: Array, lifetime: Array, fade_in: Array, fade_out: Array) -> Array:
    """`ramp(s / fade_in) ramp((1 - s) / fade_out)` with `s = age / lifetime`; zero outside
    `[0, lifetime)` (see [`flowjax.TurbulentSource`][])."""
    s = age / lifetime
    up = jnp.where(fade_in > 0, _ramp(s / jnp.where(fade_in > 0, fade_in, 1.0)), s >= 0)
    down = jnp.where(fade_out > 0, _ramp((1.0 - s) / jnp.where(fade_out > 0, fade_out, 1.0)), s < 1)
    return up * down


def _radius_at(state: TurbulenceState, age: Array) -> Array:
    s = jnp.clip(age / state.lifetime, 0.0, 1.0)
    return state.radius * (1.0 + (state.growth - 1.0) * s)


def _vortices(state: TurbulenceState, age: Array, position: Array) -> tuple[Array, ...]:
    """`(position, axis, radius, weight)` per slot: dead slots have weight zero and a unit
    radius, so that no 0 / 0 appears."""
    alive = state.alive
    weight = jnp.where(
        alive, state.strength * envelope(age, state.lifetime, state.fade_in, state.fade_out), 0.0
    )
    radius = jnp.where(alive, _radius_at(state, age), 1.0)
    return position, state.axis, radius, weight


def _velocity(state: TurbulenceState, x: Point, age: Array, position: Array) -> Vector:
    """The sum of every alive vortex at `x`, vectorized over the slots and masked."""
    position, axis, radius, weight = _vortices(state, age, position)
    per_vortex = blob_velocities(x - position, axis, radius, weight)
    return jnp.sum(per_vortex, axis=0)


def _check_culling(
    owner: str, cull, cell_capacity: int, table_size: int | None, capacity: int
) -> None:
    if cull is not None and not isinstance(cull, bool):
        raise ValueError(f"{owner}: `cull` must be True, False or None, got {cull!r}.")
    if isinstance(cell_capacity, bool) or not isinstance(cell_capacity, int) or cell_capacity < 1:
        raise ValueError(
            f"{owner}: `cell_capacity` must be a positive integer, got {cell_capacity!r}."
        )
    if table_size is not None and (
        isinstance(table_size, bool)
        or not isinstance(table_size, int)
        or table_size < 1
        or table_size & (table_size - 1)
    ):
        raise ValueError(
            f"{owner}: `table_size` must be a power of two or None, got {table_size!r}."
        )
    if table_size is not None and table_size > MAX_TABLE_SIZE:
        raise ValueError(
            f"{owner}: `table_size` must be at most {MAX_TABLE_SIZE}, got {table_size}."
        )


def _host_radii(state: TurbulenceState, stacked: bool) -> np.ndarray:
    # The current radius of every alive slot (a dead one's is 1, as `_vortices` makes
    # it), in NumPy; over frames, the larger of a frame's and the radius it grows to by
    # the next frame, for the vortices of a `TurbulentFlow` between its frames.
    radius0, growth, lifetime = (
        np.asarray(a) for a in (state.radius, state.growth, state.lifetime)
    )

    def radius(age, frames=slice(None)):
        s = np.clip(age / lifetime[frames], 0.0, 1.0)
        return radius0[frames] * (1.0 + (growth[frames] - 1.0) * s)

    age = np.asarray(state.age)
    r = radius(age)
    if stacked and age.shape[0] > 1:
        step = np.diff(np.asarray(state.time))[:, None]
        r[:-1] = np.maximum(r[:-1], radius(age[:-1] + step, slice(None, -1)))
    return np.where(np.asarray(state.alive), r, 1.0)


def _cell_capacity(
    owner: str, state: TurbulenceState, cull, cell_capacity, table_size, stacked: bool
) -> int:
    """The field's `cell_capacity`: `None` sized from the population when its values are
    known (`fitting_cell_capacity`), else 32; a given one checked, and a warning when it
    leaves so many vortices out of the table that the dense sum is used."""
    _check_state(state, owner, stacked)
    auto = cell_capacity is None
    k = DEFAULT_CELL_CAPACITY if auto else cell_capacity
    _check_culling(owner, cull, k, table_size, state.capacity)
    known = is_concrete(state.position) and is_concrete(state.age) and is_concrete(state.alive)
    # (Not culled, whatever the table: the dense sum of a few slots, or `cull=False`.)
    small = auto and cull is None and state.capacity <= 3 * DEFAULT_CELL_CAPACITY
    if cull is False or small or not known:
        return k
    try:
        radii = _host_radii(state, stacked)
    except jax.errors.ConcretizationTypeError:  # a leaf traced (inside `jit`): keep 32
        return k
    position, alive = np.asarray(state.position), np.asarray(state.alive)
    most, spilled = table_occupancy(position, radii, alive, cell_capacity=k, table_size=table_size)
    if auto:
        k = fitting_cell_capacity(most, spare=stacked)
        if k >= most:
            return k
        spilled = table_occupancy(position, radii, alive, cell_capacity=k, table_size=table_size)[1]
    if spilled > SPILL and (cull or state.capacity > 3 * k):
        warnings.warn(
            f"{owner}: {spilled} vortices do not fit a table of `cell_capacity={k}` (the "
            f"most crowded cell lists {most}), more than the {SPILL} summed besides it: "
            "every batch of points is evaluated by the dense sum, exact but slower. Pass "
            f"cell_capacity={fitting_cell_capacity(most, spare=stacked)} or None (sized from "
            "the population).",
            stacklevel=4,
        )
    return k


def _culls(field, capacity: int) -> bool:
    # The table costs at most `cell_capacity` pairs per point, each about 3 times a pair of the
    # dense sum (its attributes are gathered rather than broadcast; measured on CPU), plus
    # a sort of the vortices' cells: it pays from about 3 * cell_capacity slots on.
    if field.cull is not None:
        return field.cull
    return capacity > 3 * field.cell_capacity


def _table(field, vortices, alive) -> VortexTable:
    return build_table(
        *vortices, cell_capacity=field.cell_capacity, table_size=field.table_size, active=alive
    )


def _many(field, vortices, points: Array, alive: Array) -> tuple[Array, Array]:
    # The batched velocity of `vortices` at `points` (dtype of the vortices), culled or
    # dense, and the number of vortices that did not fit in the table.
    points = points.astype(vortices[0].dtype)
    if not _culls(field, vortices[0].shape[0]):
        return dense_velocities(points, *vortices), jnp.zeros((), jnp.int32)
    table = _table(field, vortices, alive)
    return table_velocities(table, points), table.overflow


def _check_state(state, owner: str, stacked: bool) -> None:
    if not isinstance(state, TurbulenceState):
        raise ValueError(f"{owner}: expected a TurbulenceState, got {type(state).__name__}.")
    want = 1 if stacked else 0
    if jnp.ndim(state.time) != want:
        if stacked:
            raise ValueError(
                f"{owner}: `states` must be stacked over frames (as simulate_turbulence "
                f"returns them), got `time` of shape {jnp.shape(state.time)}; use "
                "TurbulentField for a single state."
            )
        raise ValueError(
            f"{owner}: `state` must be a single state, got `time` of shape "
            f"{jnp.shape(state.time)}; use TurbulentFlow for stacked frames."
        )


class TurbulentField(AbstractField):
    """The field of one [`flowjax.TurbulenceState`][], frozen at its time: the same
    velocity for every `t` (what [`flowjax.Turbulence`][]`.field` returns).

    `v_t(x) = sum_i envelope_i strength_i (a_i x r_i) phi(|r_i| / R_i)` over the alive
    vortices `i` (each a [`flowjax.VortexBlob`][] with its current radius and envelope),
    a continuous function of `x`: no grid, any resolution (Gates 1994, section 4.6: "the
    turbulent flow is described by continuous functions for detail at small scales").
    Exactly divergence-free, and exactly zero farther than `state.current_radius()` from
    every vortex. The time argument is ignored; for a field that evolves use
    [`flowjax.TurbulentFlow`][].

    **Culling.** Evaluating many points at once ([`flowjax.sample`][], [`flowjax.advect`][],
    [`flowjax.TurbulentField.evaluate_many`][]) lists every vortex in each cell of a
    uniform grid (cells of half the largest current radius, or the whole radius beyond
    512 slots) that its support sphere overlaps, ordered by cell with the vortices'
    attributes stored in the list itself. Each point reads one contiguous slab of
    entries at its own cell and sums those vortices only: the cost per point does not
    grow with the number of vortices far away, and the result equals the sum over every
    vortex to round-off (each blob is exactly zero beyond its radius). The points are
    grouped by the slab their cell needs (at most `cell_capacity` entries, shorter ones
    from 16 up; none where the cell lists no vortex), so a chunk of points reads only
    the entries its cells hold. The cells are found through a table of `table_size`
    buckets: numbered inside the box of cells the vortices overlap when it has no more
    cells than buckets (one cell per bucket), hashed otherwise, so the grid is unbounded
    and every shape static. A vortex that does not fit in one of its cells
    (more than `cell_capacity` entries there) is taken out of the table; up to 32 such
    vortices are summed at every point besides, and beyond that the batch is evaluated
    by the exact dense sum instead (slower, never wrong);
    [`flowjax.TurbulentField.grid_overflow`][] says how many did not fit. So that none
    spills, `cell_capacity` is sized from the population itself when the field is made
    from known values; a capacity given too small for them is reported by a warning
    that names the one that fits. The table is
    built once per [`flowjax.advect`][] or [`flowjax.sample`][] call (by
    [`flowjax.AbstractField.prepare`][]), not once per Runge-Kutta stage.

    **Arguments:**

    - `state`: a [`flowjax.TurbulenceState`][].
    - `cull`: `True` always uses the table for many points, `False` never, and `None`
      (the default) uses it when the population has more than `3 * cell_capacity`
      slots (below that the dense sum is as fast: an entry of the table costs about 3
      pairs of the dense sum).
    - `cell_capacity`: the most entries a point reads, the most vortices one cell (one
      bucket) can list (static). `None` (the default): sized from the population, the smallest
      power of two from 32 on that holds its most crowded cell (32 holds 256 vortices of
      radius 0.1 to 0.25 in a unit box, at most 30 of which overlap one cell of side
      0.125; 1,500 of them in a box of side 1.5 take 128, since beyond 512 slots a
      cell is the whole largest radius), or 32 where the state is traced (made inside
      `jit`). The field's attribute holds the value chosen. A given value that leaves
      more than 32 vortices out of the table warns (a `UserWarning` naming the value that
      fits).
    - `table_size`: buckets of the table, a power of two (static); default about twice
      the number of candidate (vortex, cell) pairs, or fewer where that keeps the build's
      sort to one 32-bit key.

    ```python
    field = flowjax.TurbulentField(state)
    v = flowjax.sample(field, points)  # culled when the population is large
    assert int(field.grid_overflow()) == 0
    ```
    """

    _has_preparation: ClassVar[bool] = True  # the culling table

    state: TurbulenceState
    cull: bool | None = eqx.field(static=True)
    cell_capacity: int = eqx.field(static=True)
    table_size: int | None = eqx.field(static=True)

    def __init__(
        self,
        state: TurbulenceState,
        cull: bool | None = None,
        cell_capacity: int | None = None,
        table_size: int | None = None,
    ):
        self.state = state
        self.cull = cull
        self.table_size = table_size
        self.cell_capacity = _cell_capacity(
            "TurbulentField", state, cull, cell_capacity, table_size, stacked=False
        )

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        del t
        x = as_point(x, "TurbulentField")
        state = self.state
        out = _velocity(state, x.astype(state.position.dtype), state.age, state.position)
        return out.astype(jnp.result_type(x, out))

    def prepare(self) -> AbstractField:
        """The same field with its table of overlapped cells built (when it culls), so
        that advecting through it builds the table once rather than once per stage."""
        state = self.state
        if not _culls(self, state.capacity):
            return self
        vortices = _vortices(state, state.age, state.position)
        return _TabledTurbulence(self, _table(self, vortices, state.alive))

    def evaluate_many(self, points: Float[Array, "n 3"], t: TimeLike = 0.0) -> Float[Array, "n 3"]:
        """The velocity at many points, shape `(n, 3)`, culled through the table of
        overlapped cells (see above); equal to `__call__` at each point to round-off."""
        del t
        state = self.state
        vortices = _vortices(state, state.age, state.position)
        out, _ = _many(self, vortices, points, state.alive)
        return out.astype(jnp.result_type(points, out))

    def grid_overflow(self) -> Int[Array, ""]:
        """The number of vortices that did not fit in the table of overlapped cells (up
        to 32 are summed at every point besides the culled sum; beyond that the dense
        sum is used); 0 when the field does not cull."""
        state = self.state
        if not _culls(self, state.capacity):
            return jnp.zeros((), jnp.int32)
        return _table(self, _vortices(state, state.age, state.position), state.alive).overflow


class _TabledTurbulence(AbstractField):
    # A TurbulentField with its table built (see `TurbulentField.prepare`): the same
    # field, evaluated per point by the field itself and in batches through the table.
    field: TurbulentField
    table: VortexTable

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        return self.field(x, t)

    def evaluate_many(self, points: Float[Array, "n 3"], t: TimeLike = 0.0) -> Float[Array, "n 3"]:
        del t
        out = table_velocities(self.table, points)
        return out.astype(jnp.result_type(points, out))

    def grid_overflow(self) -> Int[Array, ""]:
        return self.table.overflow


class TurbulentFlow(AbstractField):
    """The field of a whole vortex history, `v_t(x, t)` (Gates 1994, eq. 4.19): it moves
    with `t`, where a [`flowjax.TurbulentField`][] is one frame frozen.

    Looks up the frame of `states` (from [`flowjax.simulate_turbulence`][]) for time `t`.
    With `interpolate=True` (the default), between frames `i` and `i + 1` each vortex alive
    at frame `i` moves linearly from its position there to its position at `i + 1`, and
    its age, radius and envelope follow continuously, so the velocity is continuous in
    `t` as well as in `x`: vortices born during the step have zero envelope at birth and
    those dying in it fade out to exactly zero. With `interpolate=False` it is piecewise
    constant (the latest frame at or before `t`). Before the first frame and after the
    last, the first and last frames are held.

    Divergence-free for every `t` (a sum of vortex blobs), so it superposes with any other
    field, weighted by `c_t` (eq. 4.19): `mean + c_t * flowjax.TurbulentFlow(states)`.

    **Arguments:**

    - `states`: a [`flowjax.TurbulenceState`][] stacked over frames (shape `(frames, ...)`),
      with strictly increasing `time`.
    - `interpolate`: see above.
    - `cull`, `cell_capacity`, `table_size`: how many points at once are evaluated, as
      for [`flowjax.TurbulentField`][] (a table of the vortices at time `t`, built at
      each evaluation since the vortices move); `cell_capacity=None` is sized for the
      most crowded frame with an eighth to spare, each vortex at the larger of its radii
      at that frame and the next.
    """

    states: TurbulenceState
    interpolate: bool = eqx.field(static=True)
    cull: bool | None = eqx.field(static=True)
    cell_capacity: int = eqx.field(static=True)
    table_size: int | None = eqx.field(static=True)

    def __init__(
        self,
        states: TurbulenceState,
        interpolate: bool = True,
        cull: bool | None = None,
        cell_capacity: int | None = None,
        table_size: int | None = None,
    ):
        self.states = states
        self.interpolate = interpolate
        self.cull = cull
        self.table_size = table_size
        self.cell_capacity = _cell_capacity(
            "TurbulentFlow", states, cull, cell_capacity, table_size, stacked=True
        )

    def __check_init__(self):
        times = self.states.time
        if times.shape[0] < 1:
            raise ValueError("TurbulentFlow: `states` must hold at least one frame.")
        if is_concrete(times) and np.any(np.diff(np.asarray(times)) <= 0):
            raise ValueError("TurbulentFlow: `states.time` must be strictly increasing.")

    def _frame(self, t: TimeLike) -> tuple[TurbulenceState, Array, Array]:
        # The frame, ages and positions of the vortices at time `t`.
        states = self.states
        times = states.time
        n = times.shape[0]
        if n == 1:
            frame = jax.tree.map(lambda a: a[0], states)
            return frame, frame.age, frame.position
        t = jnp.asarray(t, times.dtype)
        tc = jnp.clip(t, times[0], times[-1])
        i = jnp.clip(jnp.searchsorted(times, tc, side="right") - 1, 0, n - 2)
        h = times[i + 1] - times[i]
        s = jnp.clip((tc - times[i]) / h, 0.0, 1.0)
        if not self.interpolate:
            j = jnp.where(s >= 1.0, i + 1, i)
            frame = jax.tree.map(lambda a: a[j], states)
            return frame, frame.age, frame.position
        # Slots alive at frame i are never reused during step i -> i + 1 (births only take
        # slots that were free at its start), so frame i + 1 holds the same vortex there.
        frame = jax.tree.map(lambda a: a[i], states)
        position = (1.0 - s) * frame.position + s * states.position[i + 1]
        return frame, frame.age + s * h, position

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        x = as_point(x, "TurbulentFlow")
        x = x.astype(self.states.position.dtype)
        frame, age, position = self._frame(t)
        return _velocity(frame, x, age, position)

    def evaluate_many(self, points: Float[Array, "n 3"], t: TimeLike = 0.0) -> Float[Array, "n 3"]:
        """The velocity at many points at time `t`, shape `(n, 3)`: the vortices at `t`
        once, culled through a table of overlapped cells built for `t` (see
        [`flowjax.TurbulentField`][]); equal to
        `__call__` at each point to round-off."""
        frame = self._frame(t)
        out, _ = _many(self, _vortices(*frame), points, frame[0].alive)
        return out.astype(jnp.result_type(points, out))

    def grid_overflow(self, t: TimeLike = 0.0) -> Int[Array, ""]:
        """The number of vortices at time `t` that did not fit in the table of overlapped
        cells (see [`flowjax.TurbulentField.grid_overflow`][])."""
        frame = self._frame(t)
        if not _culls(self, frame[0].capacity):
            return jnp.zeros((), jnp.int32)
        return _table(self, _vortices(*frame), frame[0].alive).overflow


class Turbulence(eqx.Module):
    """The stepper (not a field): the sources and the capacity that take one
    [`flowjax.TurbulenceState`][] to the next. Gates (1994), section 4.5 and figure 4.9.

    A population of stochastic vortices emitted by turbulent sources and carried by the
    mean flow.

    The population has a fixed `capacity` (array shapes never change, so it steps inside
    `jit` and `jax.lax.scan`, and changing any parameter value never retraces). One step
    from `t` to `t + dt`:

    1. every alive vortex is carried by `mean_field`, one RK4 step (`dx/dt = v(x, t)`),
       and ages by `dt`;
    2. vortices whose age reaches their lifetime die (their envelope is zero by then);
    3. each source draws `N ~ Poisson(expected_count(t, dt))` births, placed in slots that
       were free at the start of the step; births beyond the free slots are counted in
       `overflow`. Newborns have age 0 at `t + dt`.

    The result is deterministic for a given PRNG key.

    **Arguments:**

    - `sources`: a [`flowjax.TurbulentSource`][] or a sequence of them.
    - `capacity`: the number of vortex slots, shared by all sources. In steady state a
      source holds about `rate * mean lifetime` vortices; leave headroom for the Poisson
      fluctuations (a few times the square root of that).

    ```python
    turb = flowjax.Turbulence(source, capacity=128)
    state = turb.init(t0=0.0)
    for k in jax.random.split(key, 100):
        state = turb.step(state, mean_field, 1 / 24, k)
    v_t = turb.field(state)  # a TurbulentField
    ```
    """

    sources: tuple[TurbulentSource, ...]
    capacity: int = eqx.field(static=True)

    def __init__(self, sources: TurbulentSource | Sequence[TurbulentSource], capacity: int = 256):
        if isinstance(sources, TurbulentSource):
            sources = (sources,)
        sources = tuple(sources)
        if not sources:
            raise ValueError("Turbulence: `sources` must hold at least one TurbulentSource.")
        for i, src in enumerate(sources):
            if not isinstance(src, TurbulentSource):
                raise ValueError(
                    f"Turbulence: `sources[{i}]` must be a TurbulentSource, got "
                    f"{type(src).__name__}."
                )
        if not isinstance(capacity, int) or isinstance(capacity, bool) or capacity < 1:
            raise ValueError(
                f"Turbulence: `capacity` must be a positive integer, got {capacity!r}."
            )
        self.sources = sources
        self.capacity = capacity

    def init(self, t0: TimeLike = 0.0) -> TurbulenceState:
        """The empty population at time `t0`."""
        dtype = jnp.result_type(float)
        c = self.capacity
        # Made on the host and put on the device as they are (eagerly, each `jnp.zeros`
        # and update would compile a program per capacity).
        axis = np.zeros((c, 3), dtype)
        axis[:, 2] = 1.0
        zeros, ones = np.zeros((c,), dtype), np.ones((c,), dtype)
        return TurbulenceState(
            time=as_inexact(t0, dtype),
            position=jax.device_put(np.zeros((c, 3), dtype)),
            axis=jax.device_put(axis),
            radius=jax.device_put(ones),
            strength=jax.device_put(zeros),
            lifetime=jax.device_put(ones),
            growth=jax.device_put(ones),
            fade_in=jax.device_put(zeros),
            fade_out=jax.device_put(zeros),
            age=jax.device_put(zeros),
            alive=jax.device_put(np.zeros((c,), bool)),
            source=jax.device_put(np.zeros((c,), np.int32)),
            spawned=jax.device_put(np.zeros((), np.int32)),
            overflow=jax.device_put(np.zeros((), np.int32)),
        )

    def step(
        self,
        state: TurbulenceState,
        mean_field: AbstractField | None,
        dt: TimeLike,
        key: PRNGKeyArray,
    ) -> TurbulenceState:
        """Advance `state` from `state.time` to `state.time + dt`.

        **Arguments:**

        - `state`: a [`flowjax.TurbulenceState`][] of this population's capacity.
        - `mean_field`: the mean flow that carries the vortices (any
          [`flowjax.AbstractField`][]), or `None` to leave them in place.
        - `dt`: the time step, `> 0`.
        - `key`: a `jax.random` key.

        **Returns:** the new state.
        """
        _check_state(state, "Turbulence.step", stacked=False)
        if state.capacity != self.capacity:
            raise ValueError(
                f"Turbulence.step: `state` has capacity {state.capacity}, this population "
                f"{self.capacity}."
            )
        if mean_field is not None and not isinstance(mean_field, AbstractField):
            raise ValueError(
                "Turbulence.step: `mean_field` must be a flowjax field or None, got "
                f"{type(mean_field).__name__}."
            )
        dtype = state.position.dtype
        t = state.time
        dt = jnp.asarray(dt, dtype)
        dt = error_if(dt, ~(dt > 0), "Turbulence.step: `dt` must be positive.")
        was_alive = state.alive
        if mean_field is None:
            position = state.position
        else:
            # All vortices at once through the mean field's batched evaluation.
            moved = rk4_step(mean_field, state.position, t, dt)
            position = jnp.where(was_alive[:, None], moved.astype(dtype), state.position)
        age = jnp.where(was_alive, state.age + dt, state.age)
        alive = was_alive & (age < state.lifetime)
        attrs = {name: getattr(state, name) for name in _BIRTH_FIELDS}
        attrs["position"] = position
        source = state.source
        spawned, overflow = state.spawned, state.overflow
        free = ~was_alive
        c = self.capacity
        # All the randomness of the step in one PRNG call (see `_sampling`): per source, one
        # uniform for the number of births and one row of uniforms per slot.
        u_all = jr.uniform(key, (len(self.sources), 1 + c * NUM_UNIFORMS), dtype=dtype)
        for index, src in enumerate(self.sources):
            lam = src.expected_count(t, dt).astype(dtype)
            n = _poisson_quantile(u_all[index, 0], lam, _max_count(c))
            rank = jnp.cumsum(free, dtype=jnp.int32) - 1
            take = free & (rank < n)
            n_free = jnp.sum(free, dtype=jnp.int32)
            spawned = spawned + jnp.minimum(n, n_free)
            overflow = overflow + jnp.maximum(n - n_free, 0)
            # One independent draw per slot: taking the draw of the slot a vortex lands in
            # has the same distribution as drawing per vortex, and keeps shapes fixed.
            born = src.vortices_from_uniform(u_all[index, 1:].reshape(c, NUM_UNIFORMS), t + dt)
            for name in _BIRTH_FIELDS:
                mask = take[:, None] if attrs[name].ndim == 2 else take
                attrs[name] = jnp.where(mask, born[name].astype(dtype), attrs[name])
            age = jnp.where(take, 0.0, age)
            source = jnp.where(take, index, source)
            alive = alive | take
            free = free & ~take
        return TurbulenceState(
            time=t + dt,
            age=age,
            alive=alive,
            source=source,
            spawned=spawned,
            overflow=overflow,
            **attrs,
        )

    def field(self, state: TurbulenceState) -> TurbulentField:
        """The turbulent velocity field of `state`: a [`flowjax.TurbulentField`][]."""
        return TurbulentField(state)


@filter_jit
def _simulate(turbulence, mean_field, key, t0, dt, n_steps):
    init = turbulence.init(t0)

    def body(state, k):
        new = turbulence.step(state, mean_field, dt, k)
        return new, new

    _, frames = jax.lax.scan(body, init, jr.split(key, n_steps))
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), init, frames)


def simulate_turbulence(
    turbulence: Turbulence | TurbulentSource | Sequence[TurbulentSource],
    mean_field: AbstractField | None,
    key: PRNGKeyArray,
    t0: TimeLike,
    dt: TimeLike,
    n_steps: int,
    *,
    capacity: int = 256,
) -> TurbulenceState:
    """Precompute a whole animation's vortex history with `jax.lax.scan`.

    Steps a [`flowjax.Turbulence`][] population `n_steps` times from the empty state at
    `t0` (Gates 1994, section 4.5: the vortices are advected with the mean flow). Wrap the
    result in a [`flowjax.TurbulentFlow`][] for the field `v_t(x, t)` of eq. 4.19. A
    warning is raised (outside `jit`) if any birth was dropped for lack of capacity.

    **Arguments:**

    - `turbulence`: a [`flowjax.Turbulence`][], or source(s) to build one with `capacity`.
    - `mean_field`: the mean flow carrying the vortices, or `None`.
    - `key`: a `jax.random` key; the same key gives the same history.
    - `t0`: the start time. `dt`: the step, `> 0`. `n_steps`: the number of steps (frames)
      after the initial state.
    - `capacity`: the number of vortex slots, when `turbulence` is not a `Turbulence`.

    **Returns:** a [`flowjax.TurbulenceState`][] stacked over `n_steps + 1` frames, at
    times `t0 + k dt`, `k = 0 .. n_steps` (frame 0 is the empty initial state).

    ```python
    states = flowjax.simulate_turbulence(source, mean, jax.random.key(0), 0.0, 1 / 24, 240)
    flow = mean + 0.8 * flowjax.TurbulentFlow(states)
    ```
    """
    if not isinstance(turbulence, Turbulence):
        turbulence = Turbulence(turbulence, capacity)
    if not isinstance(n_steps, int) or isinstance(n_steps, bool) or n_steps < 1:
        raise ValueError(
            f"simulate_turbulence: `n_steps` must be a positive integer, got {n_steps!r}."
        )
    if mean_field is not None and not isinstance(mean_field, AbstractField):
        raise ValueError(
            "simulate_turbulence: `mean_field` must be a flowjax field or None, got "
            f"{type(mean_field).__name__}."
        )
    dtype = jnp.result_type(float)
    if is_concrete(dt) and not float(dt) > 0:
        raise ValueError(f"simulate_turbulence: `dt` must be positive, got {float(dt)}.")
    # Arrays, not Python floats, so that new values of t0 and dt do not retrace.
    states = _simulate(
        turbulence, mean_field, key, jnp.asarray(t0, dtype), jnp.asarray(dt, dtype), n_steps
    )
    if is_concrete(states.overflow):
        dropped = int(states.overflow[-1])
        if dropped > 0:
            warnings.warn(
                f"simulate_turbulence: {dropped} vortex births were dropped because all "
                f"{turbulence.capacity} slots were taken; raise `capacity`.",
                stacklevel=2,
            )
    return states
