"""Emitters and particle buffers: exact release counts and sub-frame timing, uniform
sampling of each emitter's shape, overflow and NaN accounting, determinism, and jit.

Compiling is nearly all the cost here: the results of a run are read back as NumPy once
and checked there (each slice of a device array would compile a small program), and
direct draws from an emitter are jitted.
"""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import Array

import flowjax


class NanBeyond(flowjax.AbstractField):
    """A uniform stream along x whose velocity is NaN beyond `x > edge`."""

    speed: Array
    edge: float = eqx.field(static=True)

    def __call__(self, x, t=0.0):
        v = jnp.stack([self.speed, 0.0 * self.speed, 0.0 * self.speed])
        return jnp.where(x[0] > self.edge, jnp.nan, v)


def _numpy(tree):
    return jax.tree.map(np.asarray, tree)


def _uniform(u):
    # Kolmogorov-Smirnov against U(0, 1). (SciPy's statistics are imported here, not at the
    # top: importing them takes most of a second, which every test worker would pay.)
    import scipy.stats

    return scipy.stats.kstest(u, "uniform").pvalue > 1e-3


# One run for two tests (one compiled program): two point emitters in a uniform stream,
# whose counts, ages and positions are exact, and a disc whose lifetimes are drawn. The
# disc's own particles are told apart by their emitter index (2) and checked separately.
STREAM_U = np.array([1.0, 0.5, 0.0])
STREAM_EMITTERS = (
    flowjax.PointEmitter([0.0, 0.0, 0.0], rate=10.0, lifetime=1.0),
    flowjax.PointEmitter([0.0, 2.0, 0.0], rate=7.3, start=0.4),
    flowjax.DiscEmitter(
        [0.0, 0.0, 0.0],
        [0.0, 0.0, 1.0],
        0.2,
        rate=200.0,
        lifetime=2.0,
        lifetime_spread=0.25,
        stop=0.5,
    ),
)
STREAM_DT, STREAM_N = 0.1, 30


def _stream(seed):
    # Capacity for the disc's 100 particles (released in its first 0.5 s) and the
    # points' ~30: a small buffer keeps each of the thirty frames cheap to run.
    frames = flowjax.simulate_particles(
        flowjax.Uniform(STREAM_U),
        list(STREAM_EMITTERS),
        jax.random.key(seed),
        0.0,
        STREAM_DT,
        STREAM_N,
        160,
    )
    return _numpy(frames)


def test_stream_counts_ages_and_positions_are_exact():
    # In a uniform stream U, a particle released at time tau sits at p + U (t - tau):
    # the partial first step puts new particles where they belong inside the frame.
    # Releases happen at (j + 1/2) / rate, so the number released by time t is
    # ceil(rate t - 1/2), and with lifetime L the live count settles at rate * L.
    u, dt, n = STREAM_U, STREAM_DT, STREAM_N
    frames = _stream(4)
    t = dt * np.arange(n + 1)
    released = np.ceil(10.0 * t - 0.5).clip(0) + np.ceil(7.3 * (t - 0.4) - 0.5).clip(0)
    released += np.ceil(200.0 * np.minimum(t, 0.5) - 0.5).clip(0)  # the disc's
    np.testing.assert_array_equal(frames.next_id, released)
    assert int(frames.dropped[-1]) == 0 and not bool(frames.overflowed[-1])
    alive_short = np.sum(frames.alive & (frames.emitter == 0), axis=1)
    np.testing.assert_array_equal(alive_short[10:], 10)
    for k in (5, 17, 30):
        alive = frames.alive[k] & (frames.emitter[k] < 2)  # the two point emitters'
        pos = frames.positions[k][alive]
        age = frames.ages[k][alive]
        src = np.where(frames.emitter[k][alive] == 0, 0.0, 2.0)
        expect = np.stack([u[0] * age, src + u[1] * age, np.zeros_like(age)], -1)
        np.testing.assert_allclose(pos, expect, atol=2e-5)
        assert np.all(age > 0) and np.all(age[src == 0.0] < 1.0)
        # Ids are unique and issued in release order: older particles have smaller ids.
        ids = frames.ids[k][alive]
        assert len(set(ids.tolist())) == ids.size
        for e in (0.0, 2.0):
            sel = src == e
            order = np.argsort(ids[sel])
            assert np.all(np.diff(age[sel][order]) < 0)


def test_overflow_and_leaving_bounds_are_counted_never_silent():
    # Both loops step and emit with one compiled program each (the same field and emitter
    # structure, the bounds a value): here the box is far beyond where the particles go.
    field = flowjax.Uniform([0.0, 0.0, 1.0])
    em = flowjax.PointEmitter([0.0, 0.0, 0.0], rate=10.0)
    buf = flowjax.ParticleBuffer.empty(8)
    key = jax.random.key(1)
    far = ([-1e3, -1e3, -1e3], [1e3, 1e3, 1e3])
    for k in range(20):
        buf = flowjax.step_particles(buf, field, 0.1 * k, 0.1, bounds=far)
        buf = flowjax.emit(buf, em, jax.random.key(k), 0.1 * k, 0.1, field)
    assert int(buf.n_alive) == 8
    assert int(buf.next_id) == 8 and int(buf.dropped) == 12 and bool(buf.overflowed)
    # Releasing more in one frame than `max_per_step` allows also counts as dropped: 5
    # due, 3 released into the 8 free slots. (The emit program of the loop above, whose
    # `max_per_step` is 3, 10/s for 0.1 s in float32 and one more; the rate is a value.)
    burst = flowjax.PointEmitter([0.0, 0.0, 0.0], rate=50.0)
    one = flowjax.emit(flowjax.ParticleBuffer.empty(8), burst, key, 0.0, 0.1, field, max_per_step=3)
    assert int(one.n_alive) == 3 and int(one.dropped) == 2

    box = ([-1.0, -1.0, -1.0], [0.5, 1.0, 1.0])
    buf = flowjax.ParticleBuffer.empty(8)
    stream = flowjax.Uniform([1.0, 0.0, 0.0])
    for k in range(12):
        buf = flowjax.step_particles(buf, stream, 0.1 * k, 0.1, bounds=box)
        buf = flowjax.emit(buf, em, jax.random.key(k), 0.1 * k, 0.1, stream)
    # Released at 0.05, 0.15, ...: at t = 1.2 a particle is at x = its age, and those
    # beyond x = 0.5 have been found outside the box and removed.
    ages = 1.2 - (np.arange(12) + 0.5) / 10.0
    assert int(buf.escaped) == np.sum(ages > 0.5) == 7
    assert int(buf.n_alive) == np.sum(ages <= 0.5)


# Slow: the sampling statistics of every shape; the counts, ages and exact positions of a
# stream are checked by default (test_stream_counts_ages_and_positions_are_exact,
# test_lifetimes_spread_and_determinism).
@pytest.mark.slow
def test_emitter_shapes_are_sampled_uniformly():
    # One emit call for all four emitters (one compilation); each releases n particles.
    import trimesh

    n = 4000
    center = np.array([0.3, -0.2, 1.0])
    normal = np.array([1.0, 2.0, 2.0]) / 3.0
    box = trimesh.creation.box(extents=[1.0, 2.0, 4.0])
    emitters = [
        flowjax.DiscEmitter(center, 3.0 * normal, 0.5, rate=float(n)),
        flowjax.SphereEmitter(center, 0.7, rate=float(n)),
        flowjax.SphereEmitter(center, 0.7, rate=float(n), surface=True),
        flowjax.MeshEmitter(flowjax.Mesh(box.vertices, box.faces), rate=float(n)),
    ]
    buf = flowjax.ParticleBuffer.empty(4 * n)
    buf = flowjax.emit(buf, emitters, jax.random.key(2), 0.0, 1.0, max_per_step=n)
    assert int(buf.n_alive) == 4 * n and int(buf.dropped) == 0
    pos = np.asarray(buf.positions, dtype=np.float64)
    which = np.asarray(buf.emitter)

    uniform = _uniform

    # Disc: in the plane, inside the radius, (r / R)^2 and the angle uniform (by area).
    p = pos[which == 0] - center
    np.testing.assert_allclose(p @ normal, 0.0, atol=1e-5)
    r = np.linalg.norm(p, axis=-1)
    assert r.max() <= 0.5 + 1e-5 and uniform((r / 0.5) ** 2)
    e1 = np.cross(normal, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    assert uniform((np.arctan2(p @ np.cross(normal, e1), p @ e1) + np.pi) / (2 * np.pi))

    # Ball: (r / R)^3 uniform (by volume). Sphere: on it, with z uniform (Archimedes).
    r = np.linalg.norm(pos[which == 1] - center, axis=-1)
    assert uniform((r / 0.7) ** 3)
    q = pos[which == 2] - center
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 0.7, rtol=1e-5)
    assert uniform((q[:, 2] / 0.7 + 1) / 2)

    # A 1 x 2 x 4 box: the faces normal to x, y, z hold 8/14, 4/14 and 2/14 of the area,
    # whatever the triangles (two per face).
    p = pos[which == 3]
    on_x = np.isclose(np.abs(p[:, 0]), 0.5, atol=1e-5)
    on_y = np.isclose(np.abs(p[:, 1]), 1.0, atol=1e-5)
    on_z = np.isclose(np.abs(p[:, 2]), 2.0, atol=1e-5)
    assert np.all(on_x | on_y | on_z)
    assert np.all(np.abs(p) <= np.array([0.5, 1.0, 2.0]) + 1e-5)
    for hits, frac in ((on_x, 8 / 14), (on_y, 4 / 14), (on_z, 2 / 14)):
        assert abs(hits.mean() - frac) < 5 * np.sqrt(frac * (1 - frac) / n)
    assert uniform((p[on_x, 1] + 1.0) / 2.0) and uniform((p[on_x, 2] + 2.0) / 4.0)


@jax.jit
def _disc_draws(disc, key):
    # One program for both disc checks below, with the disc an argument, as `emit` passes
    # it: its deprecated `.sample` and `.draw` with one key, and 64 draws.
    draws = jax.vmap(lambda k: disc.draw(k, 0.0))(jax.random.split(key, 64))
    return disc.sample(key, 0.0), disc.draw(key, 0.0), draws


# Slow: a deprecated name and an extreme normal; the disc's draws are checked
# by default (test_emitter_shapes_are_sampled_uniformly).
@pytest.mark.slow
def test_disc_sample_is_draw_and_a_huge_normal_does_not_overflow():
    # `.sample` was a random draw while `flowjax.sample` evaluates a field.
    disc = flowjax.DiscEmitter([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 1.0, rate=1.0)
    # (The warning is given when the program is traced: the first call, with this disc,
    # whose structure the huge disc below shares.)
    with pytest.warns(DeprecationWarning, match="DiscEmitter.sample is now DiscEmitter.draw"):
        old, new, _ = _disc_draws(disc, jax.random.key(1))
    np.testing.assert_array_equal(old, new)

    # A huge normal: 1.8e19 squared is past float32's range; the direction is still +x.
    # (Closed over, the normal would be a constant of the program, and XLA's constant
    # folding of the scaled square overflows: `sum(n * n)` comes out 0 and the draw
    # reports a zero normal.) The same program: the disc's structure is the same.
    disc = flowjax.DiscEmitter([0.0, 0.0, 0.0], [1.8e19, 0.0, 0.0], 1.0, rate=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no retrace (it would warn again)
        _, _, p = _disc_draws(disc, jax.random.key(0))
    p = np.asarray(p)
    assert np.all(np.isfinite(p))
    np.testing.assert_allclose(p[:, 0], 0.0, atol=1e-6)
    assert np.max(np.hypot(p[:, 1], p[:, 2])) > 0.5


def test_an_emitter_written_for_the_last_release_still_works():
    with pytest.warns(DeprecationWarning, match="Fixed.sample is now Fixed.draw"):

        class Fixed(flowjax.AbstractEmitter):
            rate: Array = eqx.field(default=10.0, converter=jnp.asarray)
            lifetime: Array = eqx.field(default=jnp.inf, converter=jnp.asarray)
            lifetime_spread: Array = eqx.field(default=0.0, converter=jnp.asarray)
            start: Array = eqx.field(default=0.0, converter=jnp.asarray)
            stop: Array = eqx.field(default=jnp.inf, converter=jnp.asarray)

            def sample(self, key, t):
                return jnp.array([1.0, 2.0, 3.0])

    buf = flowjax.emit(flowjax.ParticleBuffer.empty(4), Fixed(), jax.random.key(0), 0.0, 0.25)
    buf = _numpy(buf)
    np.testing.assert_array_equal(buf.positions[buf.alive], [[1.0, 2.0, 3.0]] * 2)


def test_lifetimes_spread_and_determinism():
    # The disc of the stream's run (rate 200/s, lifetime 2 +- 0.25 s), with the program
    # `test_stream_counts_ages_and_positions_are_exact` compiled.
    a, b, c = _stream(4), _stream(4), _stream(5)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a.positions[5], c.positions[5])
    # At t = 0.5 s, before any can expire, the disc has released all its 100.
    life = a.lifetimes[5][a.alive[5] & (a.emitter[5] == 2)]
    assert life.size == 100
    assert np.all((life >= 1.5) & (life <= 2.5))
    assert _uniform(life - 1.5)


# Slow: NaN in an emitter's stream; a NaN velocity freezing particles and being counted is
# checked by default (tests/test_advect.py's
# test_advect_particles_freezes_at_nan_and_keeps_gradients), the stream's other counts here.
@pytest.mark.slow
def test_nan_velocity_is_counted():
    field = NanBeyond(jnp.array(1.0), edge=1.02)
    em = flowjax.PointEmitter([0.0, 0.0, 0.0], rate=10.0)
    frames = flowjax.simulate_particles(field, em, jax.random.key(6), 0.0, 0.1, 30, 64)
    frames = _numpy(frames)
    # `frames.n_alive`, counted in NumPy (the property's eager sum compiles a program).
    n_alive = np.sum(frames.alive, axis=-1)
    assert np.all(np.isfinite(frames.positions))
    # A particle released at tau is at x = t - tau. An RK4 step from x samples x + dt,
    # so the first position beyond 0.92 is the last: the step from it would meet NaN.
    last = frames.positions[-1][~frames.alive[-1] & (frames.ids[-1] >= 0)]
    assert np.all((last[:, 0] > 0.92 - 1e-5) & (last[:, 0] <= 1.02))
    # Nothing expires here: every particle released is alive or was removed, counted.
    removed = frames.nonfinite
    np.testing.assert_array_equal(removed + n_alive, frames.next_id)
    assert removed[-1] >= 15
    # A slot keeps its last occupant's status until reused (here, at once by the next
    # release): step the last frame alone to see it.
    last = jax.tree.map(lambda a: jax.device_put(a[-1]), frames)
    after = _numpy(flowjax.step_particles(last, field, 3.0, 0.1))
    last = _numpy(last)
    died = last.alive & ~after.alive
    assert died.sum() == 1 and int(after.nonfinite) == int(last.nonfinite) + 1
    assert after.status[died][0] == flowjax.ParticleStatus.NONFINITE
    np.testing.assert_array_equal(after.positions[died], last.positions[died])
    # (Leaving the bounds is counted in
    # `test_overflow_and_leaving_bounds_are_counted_never_silent`.)


# Stepping and emitting inside a jitted function of one's own, frame by frame: the
# editor's preview does exactly that (`step_particles` and `emit` with `max_per_step`, in
# its compiled frame loop), and the default suite checks it against
# `simulate_particles` in test_edit.py::test_seek_is_the_librarys_particle_animation. This
# program of its own runs in the slow suite.
@pytest.mark.slow
def test_emit_and_step_inside_jit():
    field = flowjax.Uniform([0.0, 0.0, 1.0])
    em = flowjax.SphereEmitter([0.0, 0.0, 0.0], 0.1, rate=30.0, lifetime=1.0)

    @jax.jit
    def frame(buf, key, t):
        buf = flowjax.step_particles(buf, field, t, 1 / 30)
        return flowjax.emit(buf, em, key, t, 1 / 30, field, max_per_step=2)

    buf = flowjax.ParticleBuffer.empty(64)
    for k in range(45):
        buf = frame(buf, jax.random.key(k), k / 30)
    assert 29 <= int(buf.n_alive) <= 31 and int(buf.dropped) == 0


def test_emit_inside_jit_needs_max_per_step():
    em = flowjax.SphereEmitter([0.0, 0.0, 0.0], 0.1, rate=30.0, lifetime=1.0)

    @jax.jit
    def missing(buf, key, em):
        # The rate is traced here, so the number of new slots cannot be worked out.
        return flowjax.emit(buf, em, key, 0.0, 1 / 30)

    # (Refused while tracing: nothing is compiled.)
    with pytest.raises(ValueError, match="max_per_step"):
        missing(flowjax.ParticleBuffer.empty(64), jax.random.key(0), em)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="rate"):
        flowjax.PointEmitter([0.0, 0.0, 0.0], rate=lambda t: 1.0)
    with pytest.raises(ValueError, match="rate"):
        flowjax.PointEmitter([0.0, 0.0, 0.0], rate=-1.0)
    with pytest.raises(ValueError, match="lifetime"):
        flowjax.PointEmitter([0.0, 0.0, 0.0], rate=1.0, lifetime=0.0)
    with pytest.raises(ValueError, match="lifetime_spread"):
        flowjax.PointEmitter([0.0, 0.0, 0.0], rate=1.0, lifetime_spread=1.5)
    with pytest.raises(ValueError, match="position"):
        flowjax.PointEmitter([0.0, 0.0], rate=1.0)
    with pytest.raises(ValueError, match="normal"):
        flowjax.DiscEmitter([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 1.0, rate=1.0)
    with pytest.raises(ValueError, match="radius"):
        flowjax.SphereEmitter([0.0, 0.0, 0.0], -1.0, rate=1.0)
    with pytest.raises(ValueError, match="mesh"):
        flowjax.MeshEmitter(np.zeros((3, 3)), rate=1.0)
    with pytest.raises(ValueError, match="capacity"):
        flowjax.ParticleBuffer.empty(0)
    em = flowjax.PointEmitter([0.0, 0.0, 0.0], rate=1.0)
    field = flowjax.Uniform([0.0, 0.0, 1.0])
    buf = flowjax.ParticleBuffer.empty(4)
    with pytest.raises(ValueError, match="emitters"):
        flowjax.emit(buf, [em, "disc"], jax.random.key(0), 0.0, 0.1)
    with pytest.raises(ValueError, match="dt"):
        flowjax.emit(buf, em, jax.random.key(0), 0.0, -0.1)
    with pytest.raises(ValueError, match="buffer"):
        flowjax.emit(np.zeros((4, 3)), em, jax.random.key(0), 0.0, 0.1)
    with pytest.raises(ValueError, match="method"):
        flowjax.simulate_particles(field, em, jax.random.key(0), 0.0, 0.1, 3, 4, "tsit5")
    with pytest.raises(ValueError, match="n_steps"):
        flowjax.simulate_particles(field, em, jax.random.key(0), 0.0, 0.1, -3, 4)


def test_particles_swallowed_by_a_sink_are_counted_never_thrown_out():
    # A sink of strength m with core_radius 0 swallows a particle released at distance
    # r0 after r0^3 / (3 m) = 1.11 s: each is removed (UNRESOLVED) in the frame before,
    # counted, and none comes out of the far side.
    import types

    from flowjax._app._scene._render import simulate_scene

    sink = flowjax.Sink([0.0, 0.0, 0.0], 0.3)
    em = flowjax.PointEmitter([1.0, 0.0, 0.0], rate=10.0)
    dt, n = 1 / 30, 60
    # (The key as `simulate_scene` makes it, so that it reuses this compiled run.)
    frames = flowjax.simulate_particles(sink, [em], jax.random.PRNGKey(0), 0.0, dt, n, 32)
    frames = _numpy(frames)
    # `frames.n_alive`, counted in NumPy (the property's eager sum compiles a program).
    n_alive = np.sum(frames.alive, axis=-1)
    pos = frames.positions[frames.ids >= 0]
    assert np.all((pos[:, 0] > 0) & (pos[:, 0] <= 1.0)) and np.all(pos[:, 1:] == 0)
    unresolved = frames.unresolved
    np.testing.assert_array_equal(unresolved + n_alive, frames.next_id)
    # Released at (j + 1/2) / 10 s: by t, those with tau + 1.11 s <= t have been swallowed
    # (give or take the frame in which each is stopped).
    t = dt * np.arange(n + 1)
    swallowed = np.ceil(10.0 * (t - 1.0 / 0.9) - 0.5).clip(0)
    assert np.all(np.abs(unresolved - swallowed) <= 1) and unresolved[-1] >= 8
    assert int(frames.nonfinite[-1]) == 0
    # One frame at a time (the editor's way) removes the same particles at the same place.
    k = int(np.argmax(np.diff(unresolved) > 0))
    buf = jax.tree.map(lambda a: a[k], frames)
    after = _numpy(flowjax.step_particles(jax.device_put(buf), sink, t[k], dt))
    died = buf.alive & ~after.alive
    assert died.sum() == 1 and after.status[died][0] == flowjax.ParticleStatus.UNRESOLVED
    np.testing.assert_array_equal(after.positions[died], buf.positions[died])
    same = after.alive
    np.testing.assert_allclose(after.positions[same], frames.positions[k + 1][same], atol=1e-6)

    # What `flowjax render` gets: the seeds' statuses and the counts of stopped particles.
    seeds = jnp.array([[0.0, 0.2, 0.0], [0.0, 0.0, 1.3]])  # t* = 0.009 s and 2.4 s
    scene = types.SimpleNamespace(
        field=sink,
        seeds=seeds,
        emitters=(em,),
        t0=0.0,
        output=types.SimpleNamespace(seed=0, capacity=32, meshes=()),
    )
    out = simulate_scene(scene, n, dt)
    s = flowjax.ParticleStatus
    np.testing.assert_array_equal(out.seed_status, [s.UNRESOLVED, s.ALIVE])
    assert out.stopped == {"unresolved": 1 + int(unresolved[-1])}
