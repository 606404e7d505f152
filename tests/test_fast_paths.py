"""The batched fast paths equal the straightforward per-point evaluation to round-off.

`AbstractField.evaluate_many` (used by `flowjax.sample` and `flowjax.advect`) arranges a
spline flow's quadrature sum as matrix products around fused elementwise work, and culls
turbulence through a spatial hash grid. Both are checked against `jax.vmap` of the
per-point `__call__`, which sums every node and every vortex, in float64.

Each side of a comparison is one compiled program, and the inputs are drawn with NumPy:
evaluated op by op, the per-point formulas, the quadrature of a spline flow and the
random draws would each compile every small operation on its own.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import flowjax
from flowjax._kernels._cull import CELL_MARGIN, culled_velocities, dense_velocities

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


@eqx.filter_jit
def both(field, x, t=0.0):
    # `field.evaluate_many` and the per-point reference, as one compiled program.
    return field.evaluate_many(x, t), jax.vmap(lambda p: field(p, t))(x)


@eqx.filter_jit
def prepare(field):
    # `field.prepare()` (a spline flow's quadrature) as one program.
    return field.prepare()


def uniform(rng, shape, lo, hi, offset=0.0):
    # Float64 NumPy draws on the device (`jax.device_put`: `jnp.asarray` would compile a
    # staging program per shape), shifted by `offset` in NumPy (an addition on the device
    # would compile one too).
    return jax.device_put(rng.uniform(lo, hi, shape) + offset)


def splines(rng, n=2, offset=0.0, profile="smooth", order=6):
    return [
        flowjax.SplineFlow(
            flowjax.BSpline(uniform(rng, (5, 3), -1.0, 1.0, offset)),
            strength=1.3,
            radius=0.4,
            order=order,
            profile=profile,
        )
        for _ in range(n)
    ]


# Slow: both profiles merged in one sum, in float64; the batched directed sum against the
# per-point reference is checked by default (test_directed_flow_sum_and_prepare,
# test_advect_matches_per_point_rk4).
@pytest.mark.slow
def test_spline_superposition_matches_per_point(x64):
    # Spline flows of both profiles, two of each (each profile's nodes merged into one
    # batched sum) of comparable weights, and a stream: one field, so one program per side
    # for both profiles (each weighs as much in the sum, so a wrong term of either shows).
    # Near the origin, and far from it, where the offsets are formed exactly, so nothing
    # cancels: the same compiled programs (only values differ).
    for offset in (0.0, 100.0):
        rng = np.random.default_rng(int(offset) + 5)
        fs = splines(rng, offset=offset) + splines(rng, offset=offset, profile="gates")
        weights = [1.0, -0.5, 0.8, -1.2, 1.0]
        field = flowjax.Superposition(fs + [flowjax.Uniform([0.1, 0.0, 0.0])], weights)
        x = uniform(rng, (300, 3), -1.2, 1.2, offset)
        got, ref = both(field, x, 0.0)
        ref = np.asarray(ref)
        scale = np.max(np.abs(ref))
        assert scale > 1e-2, offset  # the points see the flow
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * scale)
        # The same through `sample` with chunks that do not divide the points.
        sampled = flowjax.sample(field, x, chunk_size=128)
        np.testing.assert_allclose(sampled, ref, atol=1e-12)


def test_directed_flow_sum_and_prepare(x64):
    rng = np.random.default_rng(1)
    (flow,) = splines(rng, n=1)
    x = jax.device_put(rng.normal(size=(700, 3)))

    # The preparation, the prepared sum's and the flow's batched evaluation and the
    # per-point reference: one compiled program.
    @eqx.filter_jit
    def run(flow, x):
        prepared = flow.prepare()
        return prepared, prepared.evaluate_many(x, 0.0), both(flow, x)

    prepared, got_prepared, (got, ref) = run(flow, x)
    assert isinstance(prepared, flowjax.DirectedFlowSum)
    np.testing.assert_allclose(got_prepared, ref, atol=1e-13)
    np.testing.assert_allclose(got, ref, atol=1e-13)


@pytest.mark.slow
def test_particle_loops_match_advect(x64):
    # `advect_particles` and `step_particles` step every particle at once through the
    # same engine as `advect`, with their per-particle guards: the same positions.
    rng = np.random.default_rng(2)
    field = flowjax.Superposition(splines(rng, n=1, order=4))
    x0 = uniform(rng, (200, 3), -1.0, 1.0)
    dt = 1.0 / 30.0
    got = flowjax.advect(field, x0, 0.0, dt, 3, checkpoint=False)
    traj = flowjax.advect_particles(field, x0, 0.0, dt, 3)
    np.testing.assert_allclose(traj.positions, got, atol=1e-12)
    buffer = eqx.tree_at(
        lambda b: (b.positions, b.alive, b.lifetimes),
        flowjax.ParticleBuffer.empty(x0.shape[0]),
        (x0, jnp.ones(x0.shape[:1], bool), jnp.full(x0.shape[:1], 10.0)),
    )
    stepped = flowjax.step_particles(buffer, field, 0.0, dt)
    np.testing.assert_allclose(stepped.positions, got[1], atol=1e-12)


def test_rigid_motion_passes_the_batch_on(x64):
    # `RigidMotion.evaluate_many`: the points moved into the field's frame at once, the
    # field's own batched sum, the velocities turned back; a turn that varies in time.
    rng = np.random.default_rng(3)
    nodes = prepare(splines(rng, n=1)[0])  # a DirectedFlowSum
    field = nodes + flowjax.LineVortex([0.2, 0, 0], [0, 1.0, 1], 0.7)
    moved = flowjax.rotate(
        flowjax.translate(field, [0.3, -0.2, 0.1]), [1.0, 2.0, 0.5], lambda t: 0.4 + t, [0.1, 0, 0]
    )
    x = uniform(rng, (64, 3), -1.2, 1.2)
    for t in (0.0, 0.9):  # arrays, so both times share one program
        t = jax.device_put(np.float64(t))
        got, ref = both(moved, x, t)
        ref = np.asarray(ref)
        assert np.max(np.abs(ref)) > 1e-2
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


@pytest.mark.slow
def test_moving_spline_and_time_weights(x64):
    rng = np.random.default_rng(4)
    cp0 = rng.uniform(-1.0, 1.0, (5, 3))
    frames = jax.device_put(np.stack([cp0, cp0 + 0.3, cp0 - 0.2]))
    spline = flowjax.BSpline(flowjax.Keyframes(jax.device_put(np.array([0.0, 1.0, 2.0])), frames))
    flow = flowjax.SplineFlow(spline, strength=lambda t: 1.0 + t, radius=0.5)
    field = flowjax.Superposition([flow], [lambda t: jnp.cos(t)])
    x = uniform(rng, (300, 3), -1.5, 1.5)
    for t in (0.0, 0.7, 1.6):  # arrays, so the times share one program
        t = jax.device_put(np.float64(t))
        np.testing.assert_allclose(evaluate_many(field, x, t), per_point(field, x, t), atol=1e-12)


def test_advect_matches_per_point_rk4(x64):
    # One spline flow: the reference evaluates it per point at every stage (its
    # quadrature too), so each flow is another four copies of it in the program.
    rng = np.random.default_rng(2)
    field = flowjax.Superposition(splines(rng, n=1, order=4))
    x0 = uniform(rng, (200, 3), -1.0, 1.0)
    dt = 1.0 / 30.0

    def rk4(x, t):
        k1 = field(x, t)
        k2 = field(x + 0.5 * dt * k1, t + 0.5 * dt)
        k3 = field(x + 0.5 * dt * k2, t + 0.5 * dt)
        k4 = field(x + dt * k3, t + dt)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    @jax.jit
    def both(x0):
        # `advect` and the per-point steps (a scan: one copy of the reference step), as
        # one compiled program.
        got = flowjax.advect(field, x0, 0.0, dt, 3, checkpoint=False)

        def step(x, k):
            x = jax.vmap(rk4, in_axes=(0, None))(x, k * dt)
            return x, x

        return got, jax.lax.scan(step, x0, jnp.arange(3.0))[1]

    got, ref = (np.asarray(a) for a in both(x0))
    for k in range(3):
        np.testing.assert_allclose(got[k + 1], ref[k], atol=1e-12)


@pytest.mark.slow
def test_gradient_matches_per_point(x64):
    rng = np.random.default_rng(5)
    field = flowjax.Superposition(splines(rng, n=1, order=4))
    x = uniform(rng, (100, 3), -1.0, 1.0)
    params, static = eqx.partition(field, eqx.is_inexact_array)

    def loss(p, fast):
        f = eqx.combine(p, static)
        v = evaluate_many(f, x, 0.0) if fast else per_point(f, x)
        return jnp.sum(jnp.sin(v))

    g_fast = eqx.filter_jit(jax.grad(loss))(params, True)
    g_ref = eqx.filter_jit(jax.grad(loss))(params, False)
    for a, b in zip(jax.tree.leaves(g_fast), jax.tree.leaves(g_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-11)


# -- turbulence ------------------------------------------------------------------------------


def random_vortices(rng, c, box=1.0, radius=(0.05, 0.2)):
    position = rng.uniform(0.0, box, (c, 3))
    axis = rng.normal(size=(c, 3))
    axis = axis / np.linalg.norm(axis, axis=1, keepdims=True)
    r = rng.uniform(radius[0], radius[1], c)
    w = rng.normal(size=c)
    return position, axis, r, w


def boundary_points(position, radius, h):
    # Points just inside and just outside each support sphere along the axes, and points
    # on the cell faces of the grid (multiples of the cell size).
    e = np.eye(3)
    inside = (position[:, None, :] + (1 - 1e-9) * radius[:, None, None] * e).reshape(-1, 3)
    minus = (position[:, None, :] - (1 - 1e-9) * radius[:, None, None] * e).reshape(-1, 3)
    outside = (position[:, None, :] + (1 + 1e-9) * radius[:, None, None] * e).reshape(-1, 3)
    faces = np.round(position / h) * h
    return np.concatenate([inside, minus, outside, faces])


@functools.partial(jax.jit, static_argnames=("cell_capacity", "table_size", "dense"))
def culled_and_dense(x, vortices, cell_capacity, table_size, dense=True):
    # The culled sum, its overflow count and (with `dense`) the dense reference, as one
    # program.
    got, overflow = culled_velocities(
        x, *vortices, cell_capacity=cell_capacity, table_size=table_size
    )
    return got, overflow, dense_velocities(x, *vortices) if dense else None


# Slow: vortices exactly on cell boundaries, in float64; the culled table against the
# dense sum is checked by default (test_the_table_is_sized_to_its_population, and
# tests/test_preview_fast.py's test_table_equals_every_vortex).
@pytest.mark.slow
def test_culled_equals_dense_at_cell_boundaries(x64):
    rng = np.random.default_rng(6)
    pos, axis, r, w = random_vortices(rng, 120)
    # Vortices placed exactly on cell faces and corners too.
    h = float(np.max(r)) * CELL_MARGIN
    pos[:20] = np.round(pos[:20] / h) * h
    x = np.concatenate([rng.uniform(-0.2, 1.2, (500, 3)), boundary_points(pos, r, h)])
    # Per-point reference through the public blob too: four of the vortices, the others
    # given weight zero in the culled sum.
    blobs = flowjax.Superposition(
        [flowjax.VortexBlob(p, a, ri, wi) for p, a, ri, wi in zip(pos[:4], axis[:4], r[:4], w[:4])]
    )
    four = (pos, axis, r, np.where(np.arange(w.size) < 4, w, 0.0))

    @eqx.filter_jit
    def run(x, vortices, four, blobs):
        # Both culled sums (with the dense reference) and the blobs', as one program.
        got4 = culled_velocities(x, *four, cell_capacity=32, table_size=2048)[0]
        return culled_and_dense(x, vortices, 32, 2048), got4, jax.vmap(blobs)(x)

    # 120 vortices of radius up to 0.2 in a unit box: at most about 25 overlap one cell.
    (got, overflow, ref), got4, blob_ref = run(x, (pos, axis, r, w), four, blobs)
    assert int(overflow) == 0
    ref = np.asarray(ref)
    assert np.max(np.abs(ref)) > 1e-3
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13)
    blob_ref = np.asarray(blob_ref)
    assert np.max(np.abs(blob_ref)) > 1e-3
    np.testing.assert_allclose(got4, blob_ref, atol=1e-13)


# With the slow checks: in the default suite `test_preview_fast.py`'s
# `test_overflow_counted_and_exact` checks the same two overflow branches (spilled
# vortices summed besides the table, and the whole batch dense) of the same culled sum.
@pytest.mark.slow
@pytest.mark.parametrize("c", [20, 40])
def test_overflow_is_still_exact(x64, c):
    # Every vortex overlaps the same cells: with 2 slots per cell at most 2 vortices
    # fit (fewer where cells share a bucket of the small table). 18 to 20 spilled
    # vortices are summed besides the culled sum; 38 to 40 (more than SPILL) make the
    # whole batch dense.
    rng = np.random.default_rng(c)
    vortices = random_vortices(rng, c, box=0.05, radius=(0.2, 0.3))
    x = rng.uniform(-0.3, 0.4, (500, 3))
    got, overflow, ref = culled_and_dense(x, vortices, cell_capacity=2, table_size=64)
    assert c - 2 <= int(overflow) <= c
    np.testing.assert_allclose(got, ref, atol=1e-13)


@pytest.mark.slow
def test_turbulent_flow_culled_with_moving_vortices(x64, getkey):
    states = moving_turbulence(getkey(), capacity=64, sphere_radius=0.6, rate=150.0)
    x = jr.uniform(getkey(), (400, 3), minval=-0.8, maxval=1.2)
    for cull in (True, False):
        flow = flowjax.TurbulentFlow(states, cull=cull, cell_capacity=16)
        for t in (0.13, 0.171):  # between frames: vortices move, grow and fade
            assert int(flow.grid_overflow(t)) == 0
            ref = per_point(flow, x, t)
            assert float(jnp.max(jnp.abs(ref))) > 1e-3
            np.testing.assert_allclose(evaluate_many(flow, x, t), ref, atol=1e-12)
    frame = jax.tree.map(lambda a: a[-1], states)
    field = flowjax.TurbulentField(frame, cull=True)
    np.testing.assert_allclose(flowjax.sample(field, x), per_point(field, x), atol=1e-12)


def _crowded_state(rng, c, box, radius):
    # `c` alive vortices in a box, in NumPy (no program per field): a full population.
    f = np.float32
    axis = rng.normal(size=(c, 3))
    return flowjax.TurbulenceState(
        time=f(0.0),
        position=rng.uniform(0.0, box, (c, 3)).astype(f),
        axis=(axis / np.linalg.norm(axis, axis=1, keepdims=True)).astype(f),
        radius=rng.uniform(*radius, c).astype(f),
        strength=rng.uniform(-4.0, 4.0, c).astype(f),
        lifetime=np.full(c, 2.0, f),
        growth=np.ones(c, f),
        fade_in=np.full(c, 0.5, f),
        fade_out=np.full(c, 0.5, f),
        age=rng.uniform(0.2, 1.8, c).astype(f),
        alive=np.ones(c, bool),
        source=np.zeros(c, np.int32),
        spawned=np.int32(c),
        overflow=np.int32(0),
    )


def test_the_table_is_sized_to_its_population():
    # 1,500 vortices of radius 0.1-0.25 in a box of side 1.5: up to ~100 of them list one
    # cell (the whole largest radius per cell beyond 512 slots), where a table of 32
    # entries per cell, the fixed capacity of earlier releases, dropped most of them and
    # summed the whole batch densely.
    from flowjax._kernels._cull import table_occupancy

    rng = np.random.default_rng(3)
    state = _crowded_state(rng, 1500, 1.5, (0.1, 0.25))
    x = rng.uniform(0.0, 1.5, (300, 3)).astype(np.float32)
    field = flowjax.TurbulentField(state)
    k = field.cell_capacity
    assert k > 32 and k & (k - 1) == 0, k
    assert int(field.grid_overflow()) == 0
    # The host's count of the table (NumPy) is the kernel's, entry for entry.
    from flowjax._turbulence._population import _vortices

    position, _, radius, _ = (np.asarray(a) for a in _vortices(state, state.age, state.position))
    most, _ = table_occupancy(position, radius, state.alive, cell_capacity=k)
    assert k // 2 < most <= k
    # A given capacity too small is said, by name, with the one that fits (its dense
    # fallback is exact: test_preview_fast.py's test_overflow_counted_and_exact).
    with pytest.warns(UserWarning, match=rf"cell_capacity={k}\b"):
        small = flowjax.TurbulentField(state, cell_capacity=32)
    spilled = table_occupancy(position, radius, state.alive, cell_capacity=32)[1]
    assert int(small.grid_overflow()) == spilled > 32
    ref = flowjax.sample(flowjax.TurbulentField(state, cull=False), x)
    assert float(jnp.max(jnp.abs(ref))) > 1e-2
    np.testing.assert_allclose(flowjax.sample(field, x), ref, rtol=0, atol=2e-5)
    # Over the frames of a history: sized for the most crowded, between frames too.
    later = eqx.tree_at(lambda s: (s.time, s.position), state, (np.float32(0.1), state.position))
    later = eqx.tree_at(lambda s: s.position, later, state.position * np.float32(0.7))
    states = jax.tree.map(lambda a, b: np.stack([a, b]), state, later)
    flow = flowjax.TurbulentFlow(states)
    assert flow.cell_capacity >= k
    assert int(flow.grid_overflow(0.05)) == 0


def test_culling_arguments_are_checked():
    # The state built in one program (eagerly, its every operation compiles on its own).
    state = jax.jit(
        lambda: flowjax.Turbulence(
            flowjax.TurbulentSource(jnp.zeros(3), rate=1.0, radius=0.1, strength=1.0), capacity=4
        ).init()
    )()
    with pytest.raises(ValueError, match="cell_capacity"):
        flowjax.TurbulentField(state, cell_capacity=0)
    with pytest.raises(ValueError, match="table_size"):
        flowjax.TurbulentField(state, table_size=100)
    with pytest.raises(ValueError, match="cull"):
        flowjax.TurbulentField(state, cull="yes")


# -- the benchmark runner ----------------------------------------------------------------------


def test_bench_runner_turns_missing_and_failing_suites_into_rows(monkeypatch, tmp_path):
    import json
    import sys
    import types

    from flowjax._app._bench import _runner

    broken = types.ModuleType("flowjax._app._bench._broken")

    def fail(*, quick=False):
        raise RuntimeError("boom")

    broken.run = fail
    monkeypatch.setitem(sys.modules, "flowjax._app._bench._broken", broken)
    monkeypatch.setattr(_runner, "SUITES", {"missing": "_no_such_suite", "broken": "_broken"})
    monkeypatch.setattr(_runner, "peak_flops", lambda: 1.0)
    report = _runner.run_suites(["missing", "broken"])
    notes = {r["suite"]: r["notes"] for r in report["rows"]}
    assert notes["missing"] == "suite not available"
    assert "boom" in notes["broken"]
    assert "broken" in _runner.format_table(report["rows"])
    path = tmp_path / "bench.json"
    _runner.write_json(str(path), report)
    assert json.loads(path.read_text())["rows"][0]["value"] is None  # NaN written as null
    with pytest.raises(ValueError, match="unknown suite"):
        _runner.run_suites(["nonsense"])


def test_preparation_is_declared_not_detected():
    # `flowjax.prepare` prepares the fields that declare work for it; a class that
    # overrides `prepare` without declaring it is refused when it is defined, so it cannot
    # be skipped silently.
    assert flowjax.SplineFlow._has_preparation and flowjax.TurbulentField._has_preparation
    assert not flowjax.Uniform._has_preparation and not flowjax.Superposition._has_preparation
    with pytest.raises(TypeError, match="_has_preparation"):

        class Undeclared(flowjax.AbstractField):
            def __call__(self, x, t=0.0):
                return x

            def prepare(self):
                return self

    with pytest.raises(TypeError, match="_prepare_vmappable"):

        class Vmappable(flowjax.AbstractField):
            _prepare_vmappable = True

            def __call__(self, x, t=0.0):
                return x
