"""The table of overlapped cells (culled turbulence) equals the per-point sum of every vortex.

`flowjax.TurbulentField` lists each vortex in every cell its support sphere overlaps and
sums, at a point, only the entries of the point's own cell. Every blob is exactly zero
beyond its radius (Gates 1994, section 4.5), so the culled sum must equal the sum over
all vortices to round-off: checked in float64 against the blob formula in NumPy (itself
checked against the public `VortexBlob`) and against `jax.vmap` of the per-point
`__call__` (which sums every slot), at points on cell faces, just inside and just outside
support spheres, with vortices straddling many cells, far from the origin, after
overflow, through `advect` and through `jax.grad`.

Nearly all of this file's cost is compiling the table's programs, so the population
checks share one shape (`C` slots, `N` points, `CELLS` entries per cell): every check
that keeps the default table settings runs the same two compiled programs (the table's
build and its sum), with other values.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flowjax
from flowjax._kernels._cull import (
    CELL_MARGIN,
    SPILL,
    _group_slots,
    _hash,
    _linear_multipliers,
    _table_bucket,
    _window_class,
    build_table,
    default_cells_per_radius,
    dense_velocities,
    table_velocities,
    window_terms,
    window_widths,
)

from .helpers import parametrize

# The shared shape of the population checks: slots, points and entries per cell.
C, N, CELLS = 64, 1536, 32


@eqx.filter_jit
def per_point(field, x, t=0.0):
    # One compiled program: evaluated op by op, the per-point formula compiles each of its
    # primitives on its own (seconds per test).
    return jax.vmap(lambda p: field(p, t))(x)


@eqx.filter_jit
def evaluate_many(field, x, t=0.0):
    # `field.evaluate_many` compiled as one program (as `sample` and `advect` run it).
    return field.evaluate_many(x, t)


@eqx.filter_jit
def batched_per_point_and_sample(field, x, t):
    # The batched path, the per-point path and `flowjax.sample` (which prepares the field
    # and then takes the batched path) as ONE compiled program per field structure; `t`
    # is an array, so that every time shares it.
    return (
        field.evaluate_many(x, t),
        jax.vmap(lambda p: field(p, t))(x),
        flowjax.sample(field, x, t),
    )


def vortices(rng, c=C, lo=0.0, hi=1.0, radius=(0.05, 0.2)):
    """`c` random vortices in `[lo, hi]^3` (NumPy float64): centres, unit axes, radii and
    weights."""
    position = rng.uniform(lo, hi, (c, 3))
    axis = rng.normal(size=(c, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return position, axis, rng.uniform(*radius, c), rng.normal(size=c)


def hard_points(rng, position, radius, h, n=N):
    # Points just inside and just outside each support sphere along every axis, points
    # on the faces, edges and corners of cells (multiples of the cell size), and random
    # points around the vortices, `n` in all.
    e = np.concatenate([np.eye(3), -np.eye(3)])
    rim = position[:, None, :] + radius[:, None, None] * e
    inside = (position[:, None, :] + (1 - 1e-9) * radius[:, None, None] * e).reshape(-1, 3)
    outside = (position[:, None, :] + (1 + 1e-9) * radius[:, None, None] * e).reshape(-1, 3)
    faces = (np.round(rim / h) * h).reshape(-1, 3)
    hard = np.concatenate([inside, outside, faces])
    lo, hi = position.min() - 0.3, position.max() + 0.3
    return np.concatenate([hard, rng.uniform(lo, hi, (n - hard.shape[0], 3))])


def blob_sum(position, axis, radius, weight, x):
    """Every vortex at every point by the blob formula `w (a x r) (1 - |r|^2/R^2)^3` (zero
    outside), in float64 NumPy: independent of the table and of the library's sums."""
    x, position = np.asarray(x, np.float64), np.asarray(position, np.float64)
    axis, radius = np.asarray(axis, np.float64), np.asarray(radius, np.float64)
    r = x[:, None, :] - position[None]
    q2 = np.sum(r * r, axis=-1) / radius**2
    phi = np.maximum(1.0 - q2, 0.0) ** 3 * np.asarray(weight, np.float64)
    return np.einsum("nc,nck->nk", phi, np.cross(axis[None], r))


@functools.partial(jax.jit, static_argnames=("cells_per_radius", "table_size"))
def _culled(x, position, axis, radius, weight, active, *, cells_per_radius, table_size):
    table = build_table(
        position,
        axis,
        radius,
        weight,
        cell_capacity=CELLS,
        table_size=table_size,
        cells_per_radius=cells_per_radius,
        active=active,
    )
    return table_velocities(table, x), table.overflow, table.direct


def culled(
    x, position, axis, radius, weight, active, cells_per_radius=None, table_size=None, direct=None
):
    """The culled sum and the overflow: the table's build and its sum as one compiled
    program per table setting. `active` is always given (the default is `weight != 0`)
    and the settings always passed, so that every check with the default ones shares it.
    `direct`: whether the cells must be numbered inside their box (True) or hashed."""
    args = (x, position, axis, radius, weight, active)
    settings = dict(cells_per_radius=cells_per_radius, table_size=table_size)
    got, overflow, numbered = _culled(*args, **settings)
    if direct is not None:
        assert bool(numbered) == direct
    return got, overflow


def test_reference_is_the_public_blob(x64):
    # The NumPy reference that the culled sums are checked against is the public
    # `VortexBlob` (a superposition of three), at the hard points of the checks below.
    rng = np.random.default_rng(0)
    pos, axis, r, w = vortices(rng, 3, radius=(0.3, 0.6))
    x = hard_points(rng, pos, r, 0.1, n=256)
    blobs = flowjax.Superposition(
        [flowjax.VortexBlob(p, a, ri, wi) for p, a, ri, wi in zip(pos, axis, r, w)]
    )
    ref = blob_sum(pos, axis, r, w, x)
    assert np.abs(ref).max() > 1e-2 and np.mean(np.all(ref == 0.0, axis=-1)) > 0.1
    np.testing.assert_allclose(ref, per_point(blobs, jax.device_put(x)), rtol=0, atol=1e-14)


# (cells per radius, table size): the default table (one packed sort key, with the
# default cells per radius: the program the other checks share), one cell per radius,
# and a table too large for the packed key (a key and a payload sorted). Each setting is
# a program of its own: one cell per radius (the same sum over a coarser table) is with
# the slow checks, as is the key-and-payload one; the default suite keeps the default
# table.
@parametrize("s, size", [(None, None), (1, None), (2, 1 << 19)], default=[(None, None)])
def test_table_equals_every_vortex(x64, s, size):
    rng = np.random.default_rng(1)
    pos, axis, r, w = vortices(rng)
    # Vortices centred on cell corners and faces, straddling the most cells.
    h = r.max() * CELL_MARGIN / (default_cells_per_radius(C) if s is None else s)
    pos[:10] = np.round(pos[:10] / h) * h
    pos[10:15, 0] = np.round(pos[10:15, 0] / h) * h
    x = hard_points(rng, pos, r, h)
    # The vortices' cells fit their table: numbered inside their box, one cell a bucket.
    got, overflow = culled(
        x, pos, axis, r, w, w != 0, cells_per_radius=s, table_size=size, direct=True
    )
    assert int(overflow) == 0
    ref = blob_sum(pos, axis, r, w, x)
    assert np.abs(ref).max() > 1e-2
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13)


def test_far_vortices_and_negative_cells(x64):
    # The turbulence benchmark's layout: near vortices plus many far away in every
    # direction (negative cell coordinates, far from the origin), points near both.
    rng = np.random.default_rng(2)
    near = vortices(rng, 24)
    far = vortices(rng, C - 24, lo=-30.0, hi=30.0)
    pos, axis, r, w = (np.concatenate([a, b]) for a, b in zip(near, far))
    x = np.concatenate(
        [
            hard_points(rng, near[0], near[2], 0.1, n=N // 2),
            hard_points(rng, far[0][:20], far[2][:20], 0.1, n=N // 2),
        ]
    )
    # The box of their cells is far larger than the table: the cells are hashed, and
    # cells of both groups share buckets.
    got, overflow = culled(x, pos, axis, r, w, w != 0, direct=False)
    assert int(overflow) == 0
    np.testing.assert_allclose(got, blob_sum(pos, axis, r, w, x), rtol=0, atol=1e-13)


@pytest.mark.parametrize("bits", [6, 10, 14, 20])
def test_hash_is_linear_and_spreads_neighbourhoods(bits):
    # Hashed cells: the bucket is linear in the cell (the build lists a vortex's stencil
    # as its first cell's bucket plus one shift per stencil cell, so it must hold for
    # every cell and offset, negative ones included), and the cells of any cube of 0.7 e
    # cells on a side (e the odd integer nearest the table's cube root) have distinct
    # buckets, so that the cells of one neighbourhood never share one.
    size = 1 << bits
    rng = np.random.default_rng(bits)
    base = rng.integers(-(1 << 20), 1 << 20, (200, 3))
    shift = rng.integers(-8, 9, (200, 3))

    def bucket(cells):
        return np.asarray(_hash(jnp.asarray(cells, jnp.int32), size)).astype(np.int64)

    np.testing.assert_array_equal((bucket(base) + bucket(shift)) % size, bucket(base + shift))
    side = int(0.7 * int(_linear_multipliers(size)[1]))
    r = np.arange(side)
    cube = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
    got = bucket(rng.integers(-1000, 1000, 3) + cube)
    assert got.min() >= 0 and got.max() < size
    assert np.unique(got).size == cube.shape[0]


# Active vortices, all overlapping the same cells: more than fit in them.
@pytest.mark.parametrize("c", [40, C])
def test_overflow_counted_and_exact(x64, c):
    # All active vortices overlap the same cells, more than `CELLS` of them: the rest
    # are counted, and summed besides the table (up to SPILL of them: 40 vortices in
    # cells numbered one per bucket leave 8 out) or the batch is dense (more than SPILL:
    # 64 vortices hashed into a table of 64 buckets, where cells share buckets).
    rng = np.random.default_rng(3)
    pos, axis, r, w = vortices(rng, hi=0.05, radius=(0.2, 0.3))
    active = np.arange(C) < c
    w = np.where(active, w, 0.0)
    x = rng.uniform(-0.3, 0.4, (N, 3))
    if c == 40:
        got, overflow = culled(x, pos, axis, r, w, active, direct=True)
        assert int(overflow) == c - CELLS  # the spilled vortices summed besides the table
        assert int(overflow) <= SPILL
    else:
        got, overflow = culled(x, pos, axis, r, w, active, table_size=64, direct=False)
        assert SPILL < int(overflow) <= c  # the dense sum
    np.testing.assert_allclose(got, blob_sum(pos, axis, r, w, x), rtol=0, atol=1e-13)


def test_dead_slots_and_empty_population(x64):
    rng = np.random.default_rng(4)
    pos, axis, r, w = vortices(rng)
    active = np.arange(C) % 3 != 0
    w = np.where(active, w, 0.0)
    x = hard_points(rng, pos, r, 0.1)
    got, overflow = culled(x, pos, axis, r, w, active)
    assert int(overflow) == 0
    np.testing.assert_allclose(got, blob_sum(pos, axis, r, w, x), rtol=0, atol=1e-13)
    got, _ = culled(x, pos, axis, r, 0.0 * w, np.zeros(C, bool))
    np.testing.assert_array_equal(got, 0.0)


def _bench_arrays(rng, c, radius=(0.1, 0.25)):
    # The turbulence benchmark's layout of `c` slots, as NumPy arrays.
    axis = rng.normal(size=(c, 3))
    return dict(
        time=np.asarray(0.0),
        position=rng.uniform(size=(c, 3)),
        axis=axis / np.linalg.norm(axis, axis=1, keepdims=True),
        radius=rng.uniform(*radius, c),
        strength=rng.uniform(-4.0, 4.0, c),
        lifetime=np.full(c, 2.0),
        growth=np.full(c, 1.5),
        fade_in=np.full(c, 0.5),
        fade_out=np.full(c, 0.5),
        age=rng.uniform(0.2, 1.8, c),
        alive=np.arange(c) % 7 != 3,
        source=np.zeros(c, np.int32),
        spawned=np.asarray(c, np.int32),
        overflow=np.asarray(0, np.int32),
    )


def _state(arrays):
    # On the device, of the default precision (float64 under the `x64` fixture), by
    # `jax.device_put`: `jnp.asarray` of host data compiles a program per shape.
    return flowjax.TurbulenceState(**{k: jax.device_put(v) for k, v in arrays.items()})


def bench_like_state(rng, c):
    return _state(_bench_arrays(rng, c))


@pytest.mark.slow
def test_field_advect_and_grad_match_dense(x64):
    # The default policy culls 128 slots; `prepare` builds the table once per advect.
    rng = np.random.default_rng(5)
    state = bench_like_state(rng, 128)
    culled, dense = flowjax.TurbulentField(state), flowjax.TurbulentField(state, cull=False)
    assert int(culled.grid_overflow()) == 0
    x = jnp.asarray(rng.uniform(-0.2, 1.2, (300, 3)))
    ref = per_point(dense, x)
    assert float(jnp.max(jnp.abs(ref))) > 1e-2
    np.testing.assert_allclose(evaluate_many(culled, x), ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(flowjax.sample(culled, x), ref, rtol=0, atol=1e-12)
    mean = flowjax.Uniform([0.3, 0.1, 0.0])
    paths = [flowjax.advect(mean + f, x, 0.0, 1 / 30, 4, checkpoint=False) for f in (culled, dense)]
    np.testing.assert_allclose(paths[0], paths[1], rtol=0, atol=1e-12)


@pytest.mark.slow
def test_grad_through_culled_advect_matches_dense(x64):
    # The table's structure is built with gradients stopped; its columns carry the vortex
    # attributes, so gradients with respect to strengths and positions are those of the
    # dense sum.
    rng = np.random.default_rng(6)
    state = bench_like_state(rng, 128)
    x = jnp.asarray(rng.uniform(-0.2, 1.2, (50, 3)))
    mean = flowjax.Uniform([0.3, 0.1, 0.0])

    def loss(strength, position, cull):
        s = eqx.tree_at(lambda s: (s.strength, s.position), state, (strength, position))
        f = mean + flowjax.TurbulentField(s, cull=cull)
        return jnp.sum(flowjax.advect(f, x, 0.0, 1 / 30, 3)[-1] ** 2)

    g_cull = eqx.filter_jit(jax.grad(loss, argnums=(0, 1)))(state.strength, state.position, True)
    g_dense = eqx.filter_jit(jax.grad(loss, argnums=(0, 1)))(state.strength, state.position, False)
    assert float(jnp.max(jnp.abs(g_dense[0]))) > 1e-6
    for a, b in zip(g_cull, g_dense):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def moving_states(rng, c, dt=0.1, velocity=(0.5, 0.2, 0.0)):
    """Two frames of moving, growing vortices: the benchmark's layout carried by a uniform
    flow for `dt` (the states of a `flowjax.TurbulentFlow`, without simulating them)."""
    first = _bench_arrays(rng, c)
    second = dict(first, time=first["time"] + dt, age=first["age"] + dt)
    second["position"] = first["position"] + np.asarray(velocity) * dt
    return _state({k: np.stack([first[k], second[k]]) for k in first})


def test_turbulent_flow_table_per_time(x64):
    # Moving, growing vortices between frames: the table is built for each time (one
    # compiled program for both times, `t` an array).
    rng = np.random.default_rng(7)
    flow = flowjax.TurbulentFlow(moving_states(rng, 128))
    x = jax.device_put(rng.uniform(-0.2, 1.2, (300, 3)))

    @eqx.filter_jit
    def at(flow, t):
        return (flow.grid_overflow(t), *batched_per_point_and_sample(flow, x, t))

    for t in (0.03, 0.071):
        overflow, got, ref, sampled = at(flow, jax.device_put(np.float64(t)))
        assert int(overflow) == 0
        assert np.max(np.abs(np.asarray(ref))) > 1e-3
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(sampled, ref, rtol=0, atol=1e-12)


def test_table_size_is_checked():
    state = bench_like_state(np.random.default_rng(8), 4)
    with pytest.raises(ValueError, match="table_size"):
        flowjax.TurbulentField(state, table_size=1 << 31)


# Slow: float32 far out; vortices on cell faces and corners are checked by
# default (test_fast_paths.py::test_culled_equals_dense_at_cell_boundaries).
@pytest.mark.slow
def test_float32_far_from_origin():
    # In float32 at coordinates ~500 (about 10^4 cells of 0.05 from the origin) the
    # rounding of `x / h` moves points across cell faces; no vortex may be missed
    # (a miss is an error of the size of the velocity, not of round-off). The float64
    # reference sums the same float32 vortices at the same float32 points; their
    # differences `x - p` are exact in float32 (within a factor of 2 of each other), so
    # the two differ by float32 round-off of the sum only.
    rng = np.random.default_rng(9)
    pos, axis, r, w = (a.astype(np.float32) for a in vortices(rng, radius=(0.05, 0.1)))
    pos = pos + np.asarray([500.0, -300.0, 200.0], np.float32)
    h = float(r.max()) * CELL_MARGIN / 2
    x = hard_points(rng, pos, r, h).astype(np.float32)
    got, overflow = culled(x, pos, axis, r, w, w != 0)
    assert got.dtype == jnp.float32
    assert int(overflow) == 0
    ref = blob_sum(pos, axis, r, w, x)
    assert np.abs(ref).max() > 1e-2
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5)


def test_points_grouped_by_window(x64):
    # More points than one chunk: they are grouped by the window their cell needs (a
    # stable counting sort, the points of empty cells left out), summed chunk by chunk
    # and put back. The values and their gradients (with respect to the points and the
    # vortex weights, through the gathers of the grouping) equal the dense sum's, with
    # points in crowded, sparse and empty cells, and in every order.
    rng = np.random.default_rng(13)
    pos, axis, r, w = vortices(rng, hi=0.55, radius=(0.1, 0.25))
    x = np.concatenate(
        [
            rng.uniform(0.0, 0.55, (3000, 3)),  # among the vortices
            rng.uniform(-3.0, 4.0, (2000, 3)),  # mostly far from all of them
            hard_points(rng, pos, r, 0.1, n=N),
        ]
    )
    x = x[rng.permutation(x.shape[0])]
    active = w != 0

    def loss(x, w, cull):
        if cull:
            table = build_table(pos, axis, r, w, cell_capacity=CELLS, active=active)
            v = table_velocities(table, x)
        else:
            v = dense_velocities(x, pos, axis, r, w)
        return jnp.sum(jnp.sin(3.0 * v)), v

    grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True), static_argnums=2)
    (_, got), (gx, gw) = grad(x, w, True)
    (_, want), (hx, hw) = grad(x, w, False)
    np.testing.assert_allclose(got, blob_sum(pos, axis, r, w, x), rtol=0, atol=1e-13)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)
    np.testing.assert_allclose(gx, hx, rtol=0, atol=1e-11)
    np.testing.assert_allclose(gw, hw, rtol=0, atol=1e-11)
    table = build_table(pos, axis, r, w, cell_capacity=CELLS, active=active)
    assert int(table.overflow) == 0 and bool(table.direct)  # the culled sum alone
    _, cls = _window_class(table, jnp.asarray(x))
    cls = np.asarray(cls)
    # Every window is used, and some points are in empty cells.
    assert set(np.unique(cls)) == set(range(len(window_widths(CELLS)) + 1))
    # The grouping is numpy's stable sort by window, without the empty cells.
    slot, _ = _group_slots(jnp.asarray(cls), len(window_widths(CELLS)))
    slot = np.asarray(slot)
    order = np.argsort(np.where(cls > 0, cls, 99), kind="stable")[: np.sum(cls > 0)]
    np.testing.assert_array_equal(slot[order], np.arange(order.size))
    assert np.all(slot[cls == 0] >= x.shape[0])
    # The entries read per point (the benchmarks' FLOP count): at least every point's
    # own cell's, at most the capacity in every chunk of grouped points (of 2,048).
    need = np.asarray(table.count[_table_bucket(table, jnp.asarray(x))])
    chunks = -(-np.sum(cls > 0) // 2048)
    assert need.mean() <= window_terms(table, x) <= CELLS * chunks * 2048 / x.shape[0]


# The baked mean flow: `GridField.evaluate_many` reads the lattice for all points at once
# (one gather of each cell's 8 corners and a weighted sum), and must equal the per-point `__call__`
# and an independent interpolation.

LOWER, UPPER, SHAPE = np.array([-1.0, -0.5, 0.2]), np.array([1.0, 0.7, 2.0]), (9, 7, 11)


def node_axes(lower, upper, shape):
    # `Grid.axes` in NumPy: the same two-sided blend, so the same float64 nodes.
    return [
        (1.0 - np.arange(n) / (n - 1)) * lo + np.arange(n) / (n - 1) * hi
        for lo, hi, n in zip(lower, upper, shape)
    ]


def lattice_points(rng, lower=LOWER, upper=UPPER, shape=SHAPE):
    # Random points inside and beyond the box, the nodes themselves, points on cell
    # faces, and the box's corners (where `frac = 1` in the last cell).
    span = upper - lower
    rand = rng.uniform(lower - 0.3 * span, upper + 0.3 * span, (400, 3))
    axes = node_axes(lower, upper, shape)
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1)[::3, ::2, ::4].reshape(-1, 3)
    faces = np.stack(
        [
            rng.choice(axes[0], 100),
            rng.uniform(lower[1], upper[1], 100),
            rng.uniform(lower[2], upper[2], 100),
        ],
        axis=-1,
    )
    corners = np.stack(np.meshgrid(*zip(lower, upper), indexing="ij"), -1).reshape(-1, 3)
    return np.concatenate([rand, nodes, faces, corners])


@eqx.filter_jit
def _batched_divergence(field, points):
    # Forward-mode Jacobian of the batch, point by point: the trace and the scale.
    jac = jax.vmap(jax.jacfwd(lambda p: field.evaluate_many(p[None])[0]))(points)
    return jnp.trace(jac, axis1=-2, axis2=-1), jnp.max(jnp.abs(jac))


@eqx.filter_jit
def _lattice_checks(field, x, t, inside):
    # `batched_per_point_and_sample` and (where `inside` is given) the divergence at
    # `inside`: one compiled program per lattice.
    div = None if inside is None else _batched_divergence(field, inside)
    return (*batched_per_point_and_sample(field, x, t), div)


# Both lattices in every outside mode: each lattice and three modes by default (the zero
# mode outside is `test_outside_modes`'s in tests/test_grid.py), the other five in the slow
# suite.
@parametrize(
    "kind, outside",
    [(k, o) for k in ("trilinear", "curl") for o in ("clamp", "zero", "periodic", "fallback")],
    default=[
        ("trilinear", "clamp"),
        ("trilinear", "periodic"),
        ("curl", "fallback"),
    ],
)
def test_lattice_batched_equals_per_point(x64, kind, outside):
    # The batched lookup (one gather of the corners and a weighted sum) and the batched curl
    # (stencils contracted slice by slice) against the per-point paths (the curl's by
    # `tensordot`), on random values and coefficients, at nodes, faces, corners and outside.
    rng = np.random.default_rng(10)
    grid = flowjax.Grid(LOWER, UPPER, SHAPE)
    fallback = flowjax.Uniform([0.3, -0.1, 0.2]) if outside == "fallback" else None
    if kind == "trilinear":
        values = rng.normal(size=(*SHAPE, 3))
        field = flowjax.GridField(grid, values, outside=outside, fallback=fallback)
    else:
        potential = rng.normal(size=(*(n + 2 for n in SHAPE), 2))
        field = flowjax.CurlGridField(grid, potential, outside=outside, fallback=fallback)
    x = lattice_points(rng)
    # Still exactly divergence-free through the batched path, inside the box (where
    # every mode is the same lattice): checked for the curl with zero outside.
    inside = x[np.all((x >= LOWER) & (x <= UPPER), axis=-1)][:16]
    check_div = kind == "curl" and outside == "zero"
    got, ref, sampled, div = _lattice_checks(
        field,
        jax.device_put(x),
        jax.device_put(np.float64(0.0)),
        jax.device_put(inside) if check_div else None,
    )
    assert got.dtype == jnp.float64
    scale = 1.0 if kind == "trilinear" else np.abs(got).max()
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(sampled, got, rtol=0, atol=1e-12 * scale)
    if kind == "trilinear" and outside == "clamp":
        # SciPy's linear `map_coordinates` at the clamped index coordinates.
        scipy_ndimage = pytest.importorskip("scipy.ndimage")
        u = (np.clip(x, LOWER, UPPER) - LOWER) / ((UPPER - LOWER) / (np.asarray(SHAPE) - 1))
        ref = np.stack(
            [scipy_ndimage.map_coordinates(values[..., c], u.T, order=1) for c in range(3)],
            axis=-1,
        )
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    if check_div:
        div, jac_scale = div
        assert np.max(np.abs(np.asarray(div))) < 1e-10 * float(jac_scale)


@pytest.mark.slow
def test_curl_grid_field_batched_gradients(x64):
    # With respect to the coefficients and the points, the batched curl has the
    # per-point path's derivatives.
    rng = np.random.default_rng(12)
    grid = flowjax.Grid(LOWER, UPPER, (6, 5, 7))
    potential = jnp.asarray(rng.normal(size=(*(n + 2 for n in grid.shape), 2)))
    x = jnp.asarray(rng.uniform(LOWER - 0.2, UPPER + 0.2, (48, 3)))
    weights = jnp.asarray(rng.normal(size=(48, 3)))

    def loss(potential, x, many):
        f = flowjax.CurlGridField(grid, potential)
        v = evaluate_many(f, x) if many else per_point(f, x)
        return jnp.sum(weights * v)

    fast = eqx.filter_jit(jax.grad(loss, argnums=(0, 1)))(potential, x, True)
    slow = eqx.filter_jit(jax.grad(loss, argnums=(0, 1)))(potential, x, False)
    for a, b in zip(fast, slow):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(b))))


@pytest.mark.slow
def test_grid_field_batched_gradients(x64):
    # With respect to the node values, the box and the points (piecewise: away from
    # cell faces), the batched lookup has the per-point path's derivatives.
    rng = np.random.default_rng(13)
    grid = flowjax.Grid(LOWER, UPPER, (6, 5, 7))
    values = jnp.asarray(rng.normal(size=(*grid.shape, 3)))
    x = jnp.asarray(rng.uniform(LOWER - 0.2, UPPER + 0.2, (64, 3)))
    weights = jnp.asarray(rng.normal(size=(64, 3)))

    def loss(values, lower, x, many):
        f = flowjax.GridField(flowjax.Grid(lower, grid.upper, grid.shape), values)
        v = evaluate_many(f, x) if many else per_point(f, x)
        return jnp.sum(weights * v)

    args = (values, grid.lower, x)
    fast = eqx.filter_jit(jax.grad(loss, argnums=(0, 1, 2)))(*args, True)
    slow = eqx.filter_jit(jax.grad(loss, argnums=(0, 1, 2)))(*args, False)
    assert float(jnp.max(jnp.abs(fast[2]))) > 1e-3
    for a, b in zip(fast, slow):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_grid_field_batched_inside_rk4():
    # A Runge-Kutta step written out stage by stage (no scan between the stages, so XLA
    # could fuse one stage's lookup into the next one's gathers) gives the per-point
    # values, in float32 too.
    rng = np.random.default_rng(14)
    grid = flowjax.Grid([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], (16, 16, 16))
    field = flowjax.GridField(grid, rng.normal(size=(*grid.shape, 3)).astype(np.float32))
    x = jax.device_put(rng.uniform(-1.2, 1.2, (2000, 3)).astype(np.float32))

    def rk4(x, v):
        dt = 0.05
        k1 = v(x)
        k2 = v(x + 0.5 * dt * k1)
        k3 = v(x + 0.5 * dt * k2)
        k4 = v(x + dt * k3)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    # Both steps in one compiled program (each still written out stage by stage).
    many, per_point = jax.jit(lambda x: (rk4(x, field.evaluate_many), rk4(x, jax.vmap(field))))(x)
    np.testing.assert_allclose(many, per_point, rtol=0, atol=1e-5)
