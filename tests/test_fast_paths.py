"""The batched fast paths equal the straightforward per-point evaluation to round-off.

`AbstractField.evaluate_many` (used by `flowjax.sample` and `flowjax.advect`) arranges a
spline flow's quadrature sum as matrix products around fused elementwise work, and culls
turbulence through a spatial hash grid. Both are checked against `jax.vmap` of the
per-point `__call__`, which sums every node and every vortex, in float64.
"""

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


def splines(key, n=3, offset=0.0, profile="smooth", order=6):
    out = []
    for k in jr.split(key, n):
        cp = jr.uniform(k, (5, 3), minval=-1.0, maxval=1.0) + offset
        out.append(
            flowjax.SplineFlow(
                flowjax.BSpline(cp), strength=1.3, radius=0.4, order=order, profile=profile
            )
        )
    return out


@pytest.mark.parametrize("profile", ["smooth", "gates"])
@pytest.mark.parametrize("offset", [0.0, pytest.param(100.0, marks=pytest.mark.slow)])
def test_spline_superposition_matches_per_point(x64, getkey, profile, offset):
    # Far from the origin the offsets are formed exactly, so nothing cancels.
    fs = splines(getkey(), offset=offset, profile=profile)
    field = flowjax.Superposition(fs + [flowjax.Uniform([0.1, 0.0, 0.0])], [1.0, -0.5, 2.0, 1.0])
    x = jr.uniform(getkey(), (300, 3), minval=-1.2, maxval=1.2) + offset
    ref = per_point(field, x)
    got = evaluate_many(field, x, 0.0)
    assert float(jnp.max(jnp.abs(ref))) > 1e-2  # the points see the flow
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(ref))))
    # The same through `sample` with chunks that do not divide the points.
    np.testing.assert_allclose(flowjax.sample(field, x, chunk_size=128), ref, atol=1e-12)


def test_directed_flow_sum_and_prepare(x64, getkey):
    (flow,) = splines(getkey(), n=1)
    prepared = flow.prepare()
    assert isinstance(prepared, flowjax.DirectedFlowSum)
    x = jr.normal(getkey(), (700, 3))
    ref = per_point(flow, x)
    np.testing.assert_allclose(evaluate_many(prepared, x), ref, atol=1e-13)
    np.testing.assert_allclose(evaluate_many(flow, x), ref, atol=1e-13)


@pytest.mark.slow
def test_particle_loops_match_advect(x64, getkey):
    # `advect_particles` and `step_particles` step every particle at once through the
    # same engine as `advect`, with their per-particle guards: the same positions.
    field = flowjax.Superposition(splines(getkey(), n=2, order=4))
    x0 = jr.uniform(getkey(), (200, 3), minval=-1, maxval=1)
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


def test_rigid_motion_passes_the_batch_on(x64, getkey):
    # `RigidMotion.evaluate_many`: the points moved into the field's frame at once, the
    # field's own batched sum, the velocities turned back; a turn that varies in time.
    nodes = splines(getkey(), n=1, order=4)[0].prepare()  # a DirectedFlowSum
    field = nodes + flowjax.LineVortex([0.2, 0, 0], [0, 1.0, 1], 0.7)
    moved = flowjax.rotate(
        flowjax.translate(field, [0.3, -0.2, 0.1]), [1.0, 2.0, 0.5], lambda t: 0.4 + t, [0.1, 0, 0]
    )
    x = jr.uniform(getkey(), (64, 3), minval=-1.2, maxval=1.2)
    for t in jnp.asarray([0.0, 0.9]):  # arrays, so both times share one program
        ref = per_point(moved, x, t)
        assert float(jnp.max(jnp.abs(ref))) > 1e-2
        np.testing.assert_allclose(evaluate_many(moved, x, t), ref, rtol=0, atol=1e-12)


@pytest.mark.slow
def test_moving_spline_and_time_weights(x64, getkey):
    cp0 = jr.uniform(getkey(), (5, 3), minval=-1, maxval=1)
    frames = jnp.stack([cp0, cp0 + 0.3, cp0 - 0.2])
    spline = flowjax.BSpline(flowjax.Keyframes(jnp.array([0.0, 1.0, 2.0]), frames))
    flow = flowjax.SplineFlow(spline, strength=lambda t: 1.0 + t, radius=0.5)
    field = flowjax.Superposition([flow], [lambda t: jnp.cos(t)])
    x = jr.uniform(getkey(), (300, 3), minval=-1.5, maxval=1.5)
    for t in (0.0, 0.7, 1.6):
        np.testing.assert_allclose(evaluate_many(field, x, t), per_point(field, x, t), atol=1e-12)


def test_advect_matches_per_point_rk4(x64, getkey):
    field = flowjax.Superposition(splines(getkey(), n=2, order=4))
    x0 = jr.uniform(getkey(), (200, 3), minval=-1, maxval=1)
    dt = 1.0 / 30.0
    got = flowjax.advect(field, x0, 0.0, dt, 3, checkpoint=False)

    def rk4(x, t):
        k1 = field(x, t)
        k2 = field(x + 0.5 * dt * k1, t + 0.5 * dt)
        k3 = field(x + 0.5 * dt * k2, t + 0.5 * dt)
        k4 = field(x + dt * k3, t + dt)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    step = jax.jit(jax.vmap(rk4, in_axes=(0, None)))
    x = x0
    for k in range(3):
        x = step(x, k * dt)
        np.testing.assert_allclose(got[k + 1], x, atol=1e-12)


@pytest.mark.slow
def test_gradient_matches_per_point(x64, getkey):
    field = flowjax.Superposition(splines(getkey(), n=1, order=4))
    x = jr.uniform(getkey(), (100, 3), minval=-1, maxval=1)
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


def random_vortices(key, c, box=1.0, radius=(0.05, 0.2)):
    k1, k2, k3, k4 = jr.split(key, 4)
    position = jr.uniform(k1, (c, 3), minval=0.0, maxval=box)
    axis = jr.normal(k2, (c, 3))
    axis = axis / jnp.linalg.norm(axis, axis=1, keepdims=True)
    r = jr.uniform(k3, (c,), minval=radius[0], maxval=radius[1])
    w = jr.normal(k4, (c,))
    return position, axis, r, w


def boundary_points(position, radius, h):
    # Points just inside and just outside each support sphere along the axes, and points
    # on the cell faces of the grid (multiples of the cell size).
    e = jnp.eye(3)
    inside = (position[:, None, :] + (1 - 1e-9) * radius[:, None, None] * e).reshape(-1, 3)
    minus = (position[:, None, :] - (1 - 1e-9) * radius[:, None, None] * e).reshape(-1, 3)
    outside = (position[:, None, :] + (1 + 1e-9) * radius[:, None, None] * e).reshape(-1, 3)
    faces = jnp.round(position / h) * h
    return jnp.concatenate([inside, minus, outside, faces])


def test_culled_equals_dense_at_cell_boundaries(x64, getkey):
    pos, axis, r, w = random_vortices(getkey(), 120)
    # Vortices placed exactly on cell faces and corners too.
    h = float(jnp.max(r)) * CELL_MARGIN
    pos = pos.at[:20].set(jnp.round(pos[:20] / h) * h)
    x = jnp.concatenate(
        [jr.uniform(getkey(), (500, 3), minval=-0.2, maxval=1.2), boundary_points(pos, r, h)]
    )
    ref = dense_velocities(x, pos, axis, r, w)
    # 120 vortices of radius up to 0.2 in a unit box: at most about 25 overlap one cell.
    got, overflow = culled_velocities(x, pos, axis, r, w, cell_capacity=32, table_size=2048)
    assert int(overflow) == 0
    assert float(jnp.max(jnp.abs(ref))) > 1e-3
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13)
    # Per-point reference through the public blob too.
    blobs = flowjax.Superposition(
        [flowjax.VortexBlob(p, a, ri, wi) for p, a, ri, wi in zip(pos[:4], axis[:4], r[:4], w[:4])]
    )
    got4, _ = culled_velocities(x, pos[:4], axis[:4], r[:4], w[:4], cell_capacity=8, table_size=256)
    np.testing.assert_allclose(got4, per_point(blobs, x), atol=1e-13)


@pytest.mark.parametrize("c", [20, 40])
def test_overflow_is_still_exact(x64, getkey, c):
    # Every vortex overlaps the same cells: with 2 slots per cell at most 2 vortices
    # fit (fewer where cells share a bucket of the small table). 18 to 20 spilled
    # vortices are summed besides the culled sum; 38 to 40 (more than SPILL) make the
    # whole batch dense.
    pos, axis, r, w = random_vortices(getkey(), c, box=0.05, radius=(0.2, 0.3))
    x = jr.uniform(getkey(), (500, 3), minval=-0.3, maxval=0.4)
    got, overflow = culled_velocities(x, pos, axis, r, w, cell_capacity=2, table_size=64)
    assert c - 2 <= int(overflow) <= c
    np.testing.assert_allclose(got, dense_velocities(x, pos, axis, r, w), atol=1e-13)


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


def test_culling_arguments_are_checked():
    state = flowjax.Turbulence(
        flowjax.TurbulentSource(jnp.zeros(3), rate=1.0, radius=0.1, strength=1.0), capacity=4
    ).init()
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

    from flowjax._bench import _runner

    broken = types.ModuleType("flowjax._bench._broken")

    def fail(*, quick=False):
        raise RuntimeError("boom")

    broken.run = fail
    monkeypatch.setitem(sys.modules, "flowjax._bench._broken", broken)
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
