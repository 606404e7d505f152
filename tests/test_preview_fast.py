"""The table of overlapped cells (culled turbulence) equals the per-point sum of every vortex.

`flowjax.TurbulentField` lists each vortex in every cell its support sphere overlaps and
sums, at a point, only the entries of the point's own cell. Every blob is exactly zero
beyond its radius (Gates 1994, section 4.5), so the culled sum must equal the sum over
all vortices to round-off: checked in float64 against `jax.vmap` of the per-point
`__call__` (which sums every slot) and against the public `VortexBlob`, at points on
cell faces, just inside and just outside support spheres, with vortices straddling many
cells, far from the origin, after overflow, through `advect` and through `jax.grad`.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import flowjax
from flowjax._kernels._cull import (
    CELL_MARGIN,
    SPILL,
    build_table,
    culled_velocities,
    dense_velocities,
    table_velocities,
)
from flowjax._turbulence._blob import blob_velocities

from .helpers import moving_turbulence


@eqx.filter_jit
def per_point(field, x, t=0.0):
    # One compiled program: evaluated op by op, the per-point formula compiles each of its
    # primitives on its own (seconds per test).
    return jax.vmap(lambda p: field(p, t))(x)


@eqx.filter_jit
def evaluate_many(field, x, t=0.0):
    # `field.evaluate_many` compiled as one program (as `sample` and `advect` run it).
    return field.evaluate_many(x, t)


def vortices(key, c, lo=0.0, hi=1.0, radius=(0.05, 0.2)):
    k1, k2, k3, k4 = jr.split(key, 4)
    position = jr.uniform(k1, (c, 3), minval=lo, maxval=hi)
    axis = jr.normal(k2, (c, 3))
    axis = axis / jnp.linalg.norm(axis, axis=1, keepdims=True)
    r = jr.uniform(k3, (c,), minval=radius[0], maxval=radius[1])
    w = jr.normal(k4, (c,))
    return position, axis, r, w


def hard_points(key, position, radius, h):
    # Points just inside and just outside each support sphere along every axis, points
    # on the faces, edges and corners of cells (multiples of the cell size), and random
    # points around the vortices.
    e = jnp.concatenate([jnp.eye(3), -jnp.eye(3)])
    rim = position[:, None, :] + radius[:, None, None] * e
    inside = (position[:, None, :] + (1 - 1e-9) * radius[:, None, None] * e).reshape(-1, 3)
    outside = (position[:, None, :] + (1 + 1e-9) * radius[:, None, None] * e).reshape(-1, 3)
    faces = (jnp.round(rim / h) * h).reshape(-1, 3)
    lo, hi = jnp.min(position) - 0.3, jnp.max(position) + 0.3
    rand = jr.uniform(key, (400, 3), minval=lo, maxval=hi)
    return jnp.concatenate([inside, outside, faces, rand])


def blob_sum(position, axis, r, w, x):
    # Every vortex at every point through `blob_velocities`, the formula of the public
    # `VortexBlob` (independent of the culled code's component-wise sum).
    return jax.vmap(lambda p: jnp.sum(blob_velocities(p - position, axis, r, w), axis=0))(x)


def test_blob_sum_is_the_public_blob(x64, getkey):
    pos, axis, r, w = vortices(getkey(), 3)
    x = hard_points(getkey(), pos, r, 0.1)
    blobs = flowjax.Superposition(
        [flowjax.VortexBlob(p, a, ri, wi) for p, a, ri, wi in zip(pos, axis, r, w)]
    )
    np.testing.assert_allclose(blob_sum(pos, axis, r, w, x), per_point(blobs, x), atol=1e-14)


# (cells per radius, table size): the default table (one packed sort key) and one too
# large for the packed key (a key and a payload sorted).
@pytest.mark.parametrize("s, size", [(1, None), (2, None), (2, 1 << 19)])
def test_table_equals_every_vortex(x64, getkey, s, size):
    pos, axis, r, w = vortices(getkey(), 60)
    # Vortices centred on cell corners and faces, straddling the most cells.
    h = float(jnp.max(r)) * CELL_MARGIN / s
    pos = pos.at[:10].set(jnp.round(pos[:10] / h) * h)
    pos = pos.at[10:15, 0].set(jnp.round(pos[10:15, 0] / h) * h)
    x = hard_points(getkey(), pos, r, h)
    got, overflow = culled_velocities(
        x, pos, axis, r, w, cell_capacity=48, cells_per_radius=s, table_size=size
    )
    assert int(overflow) == 0
    ref = blob_sum(pos, axis, r, w, x)
    assert float(jnp.max(jnp.abs(ref))) > 1e-2
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13)


def test_far_vortices_and_negative_cells(x64, getkey):
    # The turbulence benchmark's layout: near vortices plus many far away in every
    # direction (negative cell coordinates, far from the origin), points near only.
    near = vortices(getkey(), 40)
    far = vortices(getkey(), 200, lo=-30.0, hi=30.0)
    pos, axis, r, w = (jnp.concatenate([a, b]) for a, b in zip(near, far))
    x = jnp.concatenate(
        [
            hard_points(getkey(), near[0], near[2], 0.1),
            hard_points(getkey(), far[0][:20], far[2][:20], 0.1),
        ]
    )
    got, overflow = culled_velocities(x, pos, axis, r, w, cell_capacity=32)
    assert int(overflow) == 0
    np.testing.assert_allclose(got, dense_velocities(x, pos, axis, r, w), rtol=0, atol=1e-13)


@pytest.mark.parametrize("c", [12, SPILL + 8])
def test_overflow_counted_and_exact(x64, getkey, c):
    # All vortices overlap the same cells and only 4 fit per cell: the rest are counted,
    # and summed besides the table (c = 12) or the batch is dense (more than SPILL).
    pos, axis, r, w = vortices(getkey(), c, hi=0.05, radius=(0.2, 0.3))
    x = jr.uniform(getkey(), (300, 3), minval=-0.3, maxval=0.4)
    table = build_table(pos, axis, r, w, cell_capacity=4)
    assert c - 4 <= int(table.overflow) <= c
    ref = blob_sum(pos, axis, r, w, x)
    np.testing.assert_allclose(table_velocities(table, x), ref, rtol=0, atol=1e-13)


def test_dead_slots_and_empty_population(x64, getkey):
    pos, axis, r, w = vortices(getkey(), 30)
    active = jnp.arange(30) % 3 != 0
    w = jnp.where(active, w, 0.0)
    x = hard_points(getkey(), pos, r, 0.1)
    got, overflow = culled_velocities(x, pos, axis, r, w, cell_capacity=32, active=active)
    assert int(overflow) == 0
    np.testing.assert_allclose(got, blob_sum(pos, axis, r, w, x), rtol=0, atol=1e-13)
    none = jnp.zeros(30, bool)
    got, _ = culled_velocities(x, pos, axis, r, 0.0 * w, cell_capacity=32, active=none)
    np.testing.assert_array_equal(got, 0.0)


def bench_like_state(key, c, radius=(0.1, 0.25)):
    k1, k2, k3, k4, k5 = jr.split(key, 5)
    axis = jr.normal(k2, (c, 3))
    return flowjax.TurbulenceState(
        time=jnp.asarray(0.0),
        position=jr.uniform(k1, (c, 3)),
        axis=axis / jnp.linalg.norm(axis, axis=1, keepdims=True),
        radius=jr.uniform(k3, (c,), minval=radius[0], maxval=radius[1]),
        strength=jr.uniform(k4, (c,), minval=-4.0, maxval=4.0),
        lifetime=jnp.full(c, 2.0),
        growth=jnp.full(c, 1.5),
        fade_in=jnp.full(c, 0.5),
        fade_out=jnp.full(c, 0.5),
        age=jr.uniform(k5, (c,), minval=0.2, maxval=1.8),
        alive=jnp.arange(c) % 7 != 3,
        source=jnp.zeros(c, jnp.int32),
        spawned=jnp.asarray(c, jnp.int32),
        overflow=jnp.asarray(0, jnp.int32),
    )


@pytest.mark.slow
def test_field_advect_and_grad_match_dense(x64, getkey):
    # The default policy culls 128 slots; `prepare` builds the table once per advect.
    state = bench_like_state(getkey(), 128)
    culled, dense = flowjax.TurbulentField(state), flowjax.TurbulentField(state, cull=False)
    assert int(culled.grid_overflow()) == 0
    x = jr.uniform(getkey(), (300, 3), minval=-0.2, maxval=1.2)
    ref = per_point(dense, x)
    assert float(jnp.max(jnp.abs(ref))) > 1e-2
    np.testing.assert_allclose(evaluate_many(culled, x), ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(flowjax.sample(culled, x), ref, rtol=0, atol=1e-12)
    mean = flowjax.Uniform([0.3, 0.1, 0.0])
    paths = [flowjax.advect(mean + f, x, 0.0, 1 / 30, 4, checkpoint=False) for f in (culled, dense)]
    np.testing.assert_allclose(paths[0], paths[1], rtol=0, atol=1e-12)


@pytest.mark.slow
def test_grad_through_culled_advect_matches_dense(x64, getkey):
    # The table's structure is built with gradients stopped; its columns carry the vortex
    # attributes, so gradients with respect to strengths and positions are those of the
    # dense sum.
    state = bench_like_state(getkey(), 128)
    x = jr.uniform(getkey(), (50, 3), minval=-0.2, maxval=1.2)
    mean = flowjax.Uniform([0.3, 0.1, 0.0])

    def loss(strength, position, cull):
        s = eqx_replace(state, strength=strength, position=position)
        f = mean + flowjax.TurbulentField(s, cull=cull)
        return jnp.sum(flowjax.advect(f, x, 0.0, 1 / 30, 3)[-1] ** 2)

    g_cull = eqx.filter_jit(jax.grad(loss, argnums=(0, 1)))(state.strength, state.position, True)
    g_dense = eqx.filter_jit(jax.grad(loss, argnums=(0, 1)))(state.strength, state.position, False)
    assert float(jnp.max(jnp.abs(g_dense[0]))) > 1e-6
    for a, b in zip(g_cull, g_dense):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def eqx_replace(state, **changes):
    import equinox as eqx

    names = tuple(changes)
    return eqx.tree_at(
        lambda s: tuple(getattr(s, n) for n in names), state, tuple(changes.values())
    )


def test_turbulent_flow_table_per_time(x64, getkey):
    # Moving, growing vortices between frames: the table is built for each time.
    states = moving_turbulence(getkey(), capacity=128, sphere_radius=0.5, rate=300.0)
    flow = flowjax.TurbulentFlow(states)
    x = jr.uniform(getkey(), (300, 3), minval=-0.7, maxval=0.9)
    for t in (0.13, 0.171):
        assert int(flow.grid_overflow(t)) == 0
        ref = per_point(flow, x, t)
        assert float(jnp.max(jnp.abs(ref))) > 1e-3
        np.testing.assert_allclose(evaluate_many(flow, x, t), ref, rtol=0, atol=1e-12)


def test_table_size_is_checked():
    state = flowjax.Turbulence(
        flowjax.TurbulentSource(jnp.zeros(3), rate=1.0, radius=0.1, strength=1.0), capacity=4
    ).init()
    with pytest.raises(ValueError, match="table_size"):
        flowjax.TurbulentField(state, table_size=1 << 31)


def test_float32_far_from_origin(getkey):
    # In float32 at coordinates ~500 (about 10^4 cells of 0.05 from the origin) the
    # rounding of `x / h` moves points across cell faces; no vortex may be missed
    # (a miss is an error of the size of the velocity, not of round-off).
    pos, axis, r, w = vortices(getkey(), 80, radius=(0.05, 0.1))
    pos = pos + jnp.asarray([500.0, -300.0, 200.0], jnp.float32)
    h = float(jnp.max(r)) * CELL_MARGIN / 2
    x = hard_points(getkey(), pos, r, h)
    got, overflow = culled_velocities(x, pos, axis, r, w, cell_capacity=32)
    assert int(overflow) == 0
    ref = dense_velocities(x, pos, axis, r, w)
    assert float(jnp.max(jnp.abs(ref))) > 1e-2
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5)


# The baked mean flow: `GridField.evaluate_many` reads the lattice for all points at once
# (8 gathers of node rows and a weighted sum), and must equal the per-point `__call__`
# and an independent interpolation.


def lattice_points(key, grid):
    # Random points inside and beyond the box, the nodes themselves, points on cell
    # faces, and the box's corners (where `frac = 1` in the last cell).
    lo, hi = grid.lower, grid.upper
    span = hi - lo
    k1, k2 = jr.split(key)
    rand = jr.uniform(k1, (400, 3), minval=lo - 0.3 * span, maxval=hi + 0.3 * span)
    nodes = grid.points()[::3, ::2, ::4].reshape(-1, 3)
    faces = jnp.stack(
        [
            jr.choice(k2, grid.axes()[0], (100,)),
            jr.uniform(k2, (100,), minval=lo[1], maxval=hi[1]),
            jr.uniform(k1, (100,), minval=lo[2], maxval=hi[2]),
        ],
        axis=-1,
    )
    ends = [jnp.stack([lo[d], hi[d]]) for d in range(3)]
    corners = jnp.stack(jnp.meshgrid(*ends, indexing="ij"), axis=-1).reshape(-1, 3)
    return jnp.concatenate([rand, nodes, faces, corners])


@pytest.mark.parametrize("outside", ["clamp", "zero", "periodic", "fallback"])
def test_grid_field_batched_equals_per_point(x64, getkey, outside):
    grid = flowjax.Grid(lower=[-1.0, -0.5, 0.2], upper=[1.0, 0.7, 2.0], shape=(9, 7, 11))
    values = jr.normal(getkey(), (*grid.shape, 3))
    fallback = flowjax.Uniform([0.3, -0.1, 0.2]) if outside == "fallback" else None
    field = flowjax.GridField(grid, values, outside=outside, fallback=fallback)
    x = lattice_points(getkey(), grid)
    got = evaluate_many(field, x)
    assert got.dtype == jnp.float64
    np.testing.assert_allclose(got, per_point(field, x), rtol=0, atol=1e-12)
    np.testing.assert_allclose(flowjax.sample(field, x), got, rtol=0, atol=1e-12)
    if outside == "clamp":
        # SciPy's linear `map_coordinates` at the clamped index coordinates.
        scipy_ndimage = pytest.importorskip("scipy.ndimage")
        u = np.asarray(grid.to_index(jnp.clip(x, grid.lower, grid.upper)))
        ref = np.stack(
            [
                scipy_ndimage.map_coordinates(np.asarray(values[..., c]), u.T, order=1)
                for c in range(3)
            ],
            axis=-1,
        )
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("outside", ["clamp", "zero", "periodic", "fallback"])
def test_curl_grid_field_batched_equals_per_point(x64, getkey, outside):
    # The batched curl (stencils contracted slice by slice) against the per-point
    # `tensordot` path, on random coefficients, at nodes, faces, corners and outside.
    grid = flowjax.Grid(lower=[-1.0, -0.5, 0.2], upper=[1.0, 0.7, 2.0], shape=(9, 7, 11))
    potential = jr.normal(getkey(), (*(n + 2 for n in grid.shape), 2))
    fallback = flowjax.Uniform([0.3, -0.1, 0.2]) if outside == "fallback" else None
    field = flowjax.CurlGridField(grid, potential, outside=outside, fallback=fallback)
    x = lattice_points(getkey(), grid)
    got = evaluate_many(field, x)
    assert got.dtype == jnp.float64
    scale = float(jnp.max(jnp.abs(got)))
    np.testing.assert_allclose(got, per_point(field, x), rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(flowjax.sample(field, x), got, rtol=0, atol=1e-12 * scale)
    if outside == "clamp":
        # Still exactly divergence-free through the batched path (forward-mode Jacobian
        # of the batch, point by point), inside the box.
        inside = x[np.asarray(grid.contains(x))][:16]
        jac = jax.jit(jax.vmap(jax.jacfwd(lambda p: field.evaluate_many(p[None])[0])))(inside)
        div = jnp.trace(jac, axis1=-2, axis2=-1)
        assert float(jnp.max(jnp.abs(div))) < 1e-10 * float(jnp.max(jnp.abs(jac)))


@pytest.mark.slow
def test_curl_grid_field_batched_gradients(x64, getkey):
    # With respect to the coefficients and the points, the batched curl has the
    # per-point path's derivatives.
    grid = flowjax.Grid(lower=[-1.0, -0.5, 0.2], upper=[1.0, 0.7, 2.0], shape=(6, 5, 7))
    potential = jr.normal(getkey(), (*(n + 2 for n in grid.shape), 2))
    x = jr.uniform(getkey(), (48, 3), minval=grid.lower - 0.2, maxval=grid.upper + 0.2)
    weights = jr.normal(getkey(), (48, 3))

    def loss(potential, x, many):
        f = flowjax.CurlGridField(grid, potential)
        v = evaluate_many(f, x) if many else per_point(f, x)
        return jnp.sum(weights * v)

    fast = eqx.filter_jit(jax.grad(loss, argnums=(0, 1)))(potential, x, True)
    slow = eqx.filter_jit(jax.grad(loss, argnums=(0, 1)))(potential, x, False)
    for a, b in zip(fast, slow):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(b))))


@pytest.mark.slow
def test_grid_field_batched_gradients(x64, getkey):
    # With respect to the node values, the box and the points (piecewise: away from
    # cell faces), the batched lookup has the per-point path's derivatives.
    grid = flowjax.Grid(lower=[-1.0, -0.5, 0.2], upper=[1.0, 0.7, 2.0], shape=(6, 5, 7))
    values = jr.normal(getkey(), (*grid.shape, 3))
    x = jr.uniform(getkey(), (64, 3), minval=grid.lower - 0.2, maxval=grid.upper + 0.2)
    weights = jr.normal(getkey(), (64, 3))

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


def test_grid_field_batched_inside_rk4(getkey):
    # A Runge-Kutta step written out stage by stage (no scan between the stages, so XLA
    # could fuse one stage's lookup into the next one's gathers) gives the per-point
    # values, in float32 too.
    grid = flowjax.Grid(lower=[-1.0, -1.0, -1.0], upper=[1.0, 1.0, 1.0], shape=(16, 16, 16))
    field = flowjax.GridField(grid, jr.normal(getkey(), (*grid.shape, 3)))
    x = jr.uniform(getkey(), (2000, 3), minval=-1.2, maxval=1.2)

    @functools.partial(jax.jit, static_argnums=1)
    def rk4(x, many):
        def v(p):
            return field.evaluate_many(p) if many else per_point(field, p)

        dt = 0.05
        k1 = v(x)
        k2 = v(x + 0.5 * dt * k1)
        k3 = v(x + 0.5 * dt * k2)
        k4 = v(x + dt * k3)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    np.testing.assert_allclose(rk4(x, True), rk4(x, False), rtol=0, atol=1e-5)
