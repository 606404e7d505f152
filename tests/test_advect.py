"""Particle advection (`flowjax.advect`, `flowjax.advect_particles`): exact solutions, the
order of each integrator, gradients against finite differences, bounded memory, no
retracing, and never a NaN from `advect_particles`.

Nearly all the cost of these checks is compiling: results are read back as NumPy and
compared there, gradients and their finite differences are formed in one jitted program,
and tests that can share a compiled advection (same field structure, particle count,
method and number of steps) use the same one.
"""

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import Array

import flowjax

from .helpers import central_difference_gradient, parametrize


class Swirl(flowjax.AbstractField):
    """Differential rotation about the z axis that pulses in time,
    `v = w (1 + sin t / 2) / (1 + r^2 / c^2) (-y, x, 0)`: divergence-free, and each particle
    circles at radius r0, turning through `w (t - cos t / 2) / (1 + r0^2 / c^2)` (up to a
    constant), so the exact flow map is known, and a wrong stage time shows."""

    w: Array
    c: Array

    def __call__(self, x, t=0.0):
        r2 = x[0] ** 2 + x[1] ** 2
        omega = self.w * (1.0 + 0.5 * jnp.sin(t)) / (1.0 + r2 / self.c**2)
        return omega * jnp.stack([-x[1], x[0], jnp.zeros_like(x[2])])


def swirl_exact(x0, t0, t, w, c):
    x0 = np.asarray(x0, dtype=np.float64)
    r2 = x0[..., 0] ** 2 + x0[..., 1] ** 2
    turn = (t - 0.5 * np.cos(t)) - (t0 - 0.5 * np.cos(t0))
    ang = w * turn / (1.0 + r2 / c**2)
    cs, sn = np.cos(ang), np.sin(ang)
    z = np.broadcast_to(x0[..., 2], ang.shape)
    return np.stack([cs * x0[..., 0] - sn * x0[..., 1], sn * x0[..., 0] + cs * x0[..., 1], z], -1)


class NanBeyond(flowjax.AbstractField):
    """A uniform stream along x whose velocity is NaN beyond `x > edge`."""

    speed: Array
    edge: float = eqx.field(static=True)

    def __call__(self, x, t=0.0):
        v = jnp.stack([self.speed, 0.0 * self.speed, 0.0 * self.speed])
        return jnp.where(x[0] > self.edge, jnp.nan, v)


def _points(n, seed=0):
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.2, 1.5, n)
    a = rng.uniform(0, 2 * np.pi, n)
    return np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-1, 1, n)], -1)


def _device(x, dtype=np.float32):
    # On the device without `jnp.asarray`, which compiles a staging program per shape.
    return jax.device_put(np.asarray(x, dtype))


def test_shapes_first_frame_and_backward_in_time():
    field = Swirl(jnp.array(1.0), jnp.array(1.0))
    x0 = _device(_points(4))
    xs = flowjax.advect(field, x0, 0.0, 0.1, 5)
    assert xs.shape == (6, 4, 3) and xs.dtype == jnp.float32
    xs = np.asarray(xs)
    np.testing.assert_array_equal(xs[0], x0)
    one = flowjax.advect(field, _device(_points(4)[0]), 0.0, 0.1, 5)
    assert one.shape == (6, 3)
    np.testing.assert_allclose(one, xs[:, 0], rtol=1e-6, atol=1e-7)
    # (Traced only: the shape is all there is to see, and nothing need be compiled for it.)
    assert jax.eval_shape(lambda x: flowjax.advect(field, x, 0.0, 0.1, 0), x0).shape == (1, 4, 3)
    out = flowjax.advect_particles(field, x0, 0.0, 0.1, 5)
    assert out.positions.shape == (6, 4, 3) and out.alive.shape == (6, 4)
    assert out.status.shape == (4,) and out.times.shape == (6,)
    np.testing.assert_allclose(out.times, 0.1 * np.arange(6), rtol=1e-6)

    # Backward in time, particles return to where they started. (The same compiled
    # advection as above: `t0` and `dt` are traced.)
    back = np.asarray(flowjax.advect(field, _device(xs[-1]), 0.5, -0.1, 5))
    np.testing.assert_allclose(back[-1], x0, atol=1e-5)


@pytest.mark.parametrize("method, order", [("euler", 1), ("midpoint", 2), ("heun", 2), ("rk4", 4)])
def test_order_of_convergence(method, order, x64):
    # Two runs with the same (static) number of steps: step h to time m h is compared
    # with step h / 2 to the same time, against the exact solution. The field varies in
    # time, so a stage evaluated at the wrong time would lower the order.
    w, c, t0 = 2.0, 0.8, 0.3
    field = Swirl(jnp.array(w), jnp.array(c))
    x0 = _device(_points(16, seed=1), np.float64)
    n, h = 40, 0.1
    coarse = np.asarray(flowjax.advect(field, x0, t0, h, n, method))[n // 2]
    fine = np.asarray(flowjax.advect(field, x0, t0, h / 2, n, method))[n]
    exact = swirl_exact(x0, t0, t0 + h * n / 2, w, c)
    e_coarse = np.max(np.abs(coarse - exact))
    e_fine = np.max(np.abs(fine - exact))
    assert abs(np.log2(e_coarse / e_fine) - order) < 0.25, (e_coarse, e_fine)


def test_adaptive_matches_exact(x64):
    w, c = 2.0, 0.8
    field = Swirl(jnp.array(w), jnp.array(c))
    x0 = _device(_points(8, seed=2), np.float64)
    t0, dt, n = 0.25, 0.2, 10
    xs = np.asarray(flowjax.advect(field, x0, t0, dt, n, "tsit5", rtol=1e-10, atol=1e-10))
    exact = swirl_exact(x0[None], t0, t0 + dt * np.arange(n + 1)[:, None], w, c)
    np.testing.assert_allclose(xs, exact, rtol=0, atol=1e-8)


def _flat_loss(field, x0, t0, dt, n, method, checkpoint):
    params, static = eqx.partition(field, eqx.is_inexact_array)
    flat_p, unravel = jax.flatten_util.ravel_pytree(params)
    n_p = flat_p.size
    rng = np.random.default_rng(3)
    cot = rng.normal(size=(n + 1, *x0.shape))

    def loss(z):
        f = eqx.combine(unravel(z[:n_p]), static)
        x = z[n_p:].reshape(x0.shape)
        xs = flowjax.advect(f, x, t0, dt, n, method, checkpoint=checkpoint, rtol=1e-12, atol=1e-12)
        return jnp.sum(cot * xs)

    z = np.concatenate([np.asarray(flat_p), np.asarray(x0).reshape(-1)])
    return loss, z


@eqx.filter_jit
def _grads_and_central_differences(loss, z, others=(), step=1e-6):
    # `jax.grad` of the loss (and of `others`, the same loss computed another way) and
    # the loss's central differences, each parameter perturbed on its own by
    # `step * max(1, |z_i|)`: one compiled program, all perturbations batched.
    h = step * jnp.maximum(1.0, jnp.abs(z))
    steps = jnp.diag(h)
    up, down = jnp.split(jax.vmap(loss)(jnp.concatenate([z + steps, z - steps])), 2)
    grads = [jax.grad(f)(z) for f in (loss, *others)]
    return grads, (up - down) / (2 * h)


# The checkpointed scan (the default) by default; the plain scan and another method and
# checkpoint count in the slow suite. (By default the plain scan's reverse mode is checked
# against the exact gradient through `advect_particles` in
# test_advect_particles_freezes_at_nan_and_keeps_gradients.)
@pytest.mark.parametrize(
    "method, checkpoints",
    [
        ("rk4", (True,)),
        pytest.param("rk4", (False,), marks=pytest.mark.slow),
        pytest.param("midpoint", (3,), marks=pytest.mark.slow),
    ],
)
def test_gradients_match_finite_differences(method, checkpoints, x64):
    # With respect to the field's parameters and the initial positions at once, through
    # every frame of the trajectory, by a plain or a checkpointed scan. Checkpointing
    # changes how the gradient is formed, not the trajectory: one set of finite
    # differences serves any number of them.
    field = Swirl(jnp.array(1.5), jnp.array(0.7))
    x0 = _points(3, seed=4)
    (loss, z), *others = (_flat_loss(field, x0, 0.0, 0.1, 12, method, c) for c in checkpoints)
    grads, fd = _grads_and_central_differences(loss, z, tuple(f for f, _ in others))
    for checkpoint, grad in zip(checkpoints, grads):
        np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-7, err_msg=f"{checkpoint=}")


@pytest.mark.parametrize(
    "method, checkpoint, rtol",
    [
        pytest.param("rk4", False, 1e-6, marks=pytest.mark.slow),
        pytest.param("tsit5", True, 1e-5, marks=pytest.mark.slow),
    ],
)
def test_gradients_through_primitives(method, checkpoint, rtol, x64):
    # The library's own primitives (a Lamb-Oseen vortex, a stream and a cored source),
    # by fixed RK4 and by the adaptive solver with its checkpointed adjoint.
    field = (
        flowjax.LineVortex([0.1, 0.0, 0.0], [0.0, 0.2, 1.0], 0.8, 0.4, core="lamb-oseen")
        + flowjax.Uniform([0.2, 0.1, 0.0])
        + flowjax.Source([1.5, 1.0, 0.0], 0.05, core_radius=0.3)
    )
    x0 = _points(2, seed=5)
    loss, z = _flat_loss(field, x0, 0.0, 0.1, 8, method, checkpoint)
    # The loss and its gradient jitted on their own: batched, the adaptive solves would
    # all take the steps of the hardest.
    grad = np.asarray(jax.jit(jax.grad(loss))(z))
    loss = jax.jit(loss)
    fd = central_difference_gradient(lambda v: float(loss(v)), z)
    np.testing.assert_allclose(grad, fd, rtol=rtol, atol=rtol * np.max(np.abs(fd)))


def test_checkpointing_bounds_gradient_residuals():
    # What the backward pass keeps: the residuals of `jax.vjp` of a 400-step advection
    # (found by tracing alone, `jax.eval_shape`, so nothing is compiled). A plain scan keeps
    # every stage of every step; the checkpointed scan keeps the trajectory and a few
    # states. (`test_checkpointing_bounds_gradient_memory`, with the slow checks, measures
    # the same in the compiled gradient's scratch memory.)
    field = Swirl(jnp.array(1.0), jnp.array(1.0))
    x0 = _device(_points(128))
    sizes = {}
    for checkpoint in (False, True):

        def residuals(f, checkpoint=checkpoint):
            _, vjp = jax.vjp(
                lambda g: flowjax.advect(g, x0, 0.0, 0.01, 400, checkpoint=checkpoint), f
            )
            return vjp

        leaves = jax.tree.leaves(jax.eval_shape(residuals, field))
        sizes[checkpoint] = sum(leaf.size * leaf.dtype.itemsize for leaf in leaves)
    trajectory = 401 * 128 * 3 * 4
    assert sizes[True] < 3 * trajectory < sizes[False], sizes


@pytest.mark.slow
def test_checkpointing_bounds_gradient_memory():
    # The compiled gradient's scratch memory: a plain scan keeps every stage of every
    # step for the backward pass; the checkpointed scan keeps the trajectory and a few
    # states.
    field = Swirl(jnp.array(1.0), jnp.array(1.0))
    x0 = _device(_points(128))
    sizes = {}
    for checkpoint in (False, True):

        def loss(f, checkpoint=checkpoint):
            return jnp.sum(flowjax.advect(f, x0, 0.0, 0.01, 400, checkpoint=checkpoint) ** 2)

        compiled = jax.jit(jax.grad(loss)).lower(field).compile()
        analysis = compiled.memory_analysis()
        if analysis is None:
            pytest.skip("this backend reports no memory analysis")
        sizes[checkpoint] = analysis.temp_size_in_bytes
    trajectory = 401 * 128 * 3 * 4
    assert sizes[True] < 3 * trajectory < sizes[False], sizes


def test_no_retrace_when_values_change():
    traces = []

    class Counting(flowjax.AbstractField):
        u: Array

        def __call__(self, x, t=0.0):
            traces.append(None)  # runs only while tracing
            return self.u * jnp.ones_like(x)

    # (The particle count and step counts of the tests above and below: the eager
    # checks on the trajectories are compiled per shape.)
    x0 = np.zeros((4, 3), np.float32)
    flowjax.advect(Counting(_device(1.0)), x0, 0.0, 0.1, 5)
    first = len(traces)
    assert first > 0
    out = flowjax.advect(Counting(_device(2.0)), x0 + 1.0, 0.5, 0.2, 5)
    assert len(traces) == first
    np.testing.assert_allclose(np.asarray(out)[-1], 1.0 + 2.0 * 0.2 * 5, rtol=1e-6)
    # n_steps is static: another number of steps is traced anew. (Traced only, by
    # `jax.eval_shape`: the trace is what is counted, and nothing need be compiled.)
    jax.eval_shape(lambda: flowjax.advect(Counting(_device(2.0)), x0, 0.0, 0.1, 6))
    assert len(traces) > first


def test_advect_particles_freezes_at_nan_and_keeps_gradients():
    field = NanBeyond(jnp.array(1.0), edge=1.02)
    x0 = _device([[0.0, 0.0, 0.0], [-1.0, 1.0, 0.0], [-3.0, 2.0, 0.0]])

    # The trajectories and d(sum of final x) / d speed, in one program: the gradient's
    # primal (without checkpoints, the same path) is the trajectory checked first.
    def loss(f):
        out = flowjax.advect_particles(f, x0, 0.0, 0.1, 30, checkpoint=False)
        return jnp.sum(out.positions[-1, :, 0]), out

    g, out = eqx.filter_jit(eqx.filter_grad(loss, has_aux=True))(field)
    positions, alive = np.asarray(out.positions), np.asarray(out.alive)
    assert np.all(np.isfinite(positions))
    # Particle 0 reaches x = 1 after 10 steps; the next step samples x = 1.05: frozen.
    np.testing.assert_allclose(positions[10:, 0, 0], 1.0, atol=1e-5)
    np.testing.assert_array_equal(alive[:, 0], np.arange(31) <= 10)
    np.testing.assert_allclose(positions[20:, 1, 0], 1.0, atol=1e-5)
    np.testing.assert_allclose(positions[:, 2, 0], -3.0 + 0.1 * np.arange(31), atol=1e-5)
    expected = [flowjax.ParticleStatus.NONFINITE] * 2 + [flowjax.ParticleStatus.ALIVE]
    np.testing.assert_array_equal(out.status, expected)
    np.testing.assert_array_equal(out.last_frame, [10, 20, 30])
    assert int(out.count(flowjax.ParticleStatus.NONFINITE)) == 2

    # The gradient: the frozen particles moved for 1 and 2 seconds (their rejected steps
    # contribute nothing, not NaN), the third for 3.
    np.testing.assert_allclose(g.speed, 1.0 + 2.0 + 3.0, rtol=1e-5)

    with pytest.raises(Exception, match="advect_particles"):
        flowjax.advect(field, x0, 0.0, 0.1, 30)
    with pytest.raises(Exception, match="non-finite"):
        flowjax.advect_particles(field, x0, 0.0, 0.1, 30, throw=True)


@pytest.mark.slow
def test_adaptive_particles_flag_failed_solves():
    field = NanBeyond(jnp.array(1.0), edge=1.02)
    x0 = _device([[0.0, 0.0, 0.0], [-1.0, 1.0, 0.0], [-3.0, 2.0, 0.0]])
    out = flowjax.advect_particles(field, x0, 0.0, 0.1, 30, "tsit5", max_steps=256)
    positions, status = np.asarray(out.positions), np.asarray(out.status)
    assert np.all(np.isfinite(positions))
    np.testing.assert_array_equal(status[:2], [flowjax.ParticleStatus.SOLVER_FAILED] * 2)
    assert status[2] == flowjax.ParticleStatus.ALIVE
    np.testing.assert_allclose(positions[-1, 2, 0], 0.0, atol=1e-5)
    # The failed particles are frozen below the NaN region, at the last frame reached.
    assert np.all(positions[:, :2, 0] <= 1.02)


@pytest.mark.parametrize("method", ["rk4", pytest.param("tsit5", marks=pytest.mark.slow)])
def test_advect_particles_bounds(method):
    field = flowjax.Uniform([1.0, 0.0, 0.0])
    x0 = np.array([[0.0, 0.0, 0.0], [-0.5, 0.5, 0.0], [2.0, 0.0, 0.0]], np.float32)
    bounds = ([-1.0, -1.0, -1.0], [0.55, 1.0, 1.0])
    # (30 frames, 3 particles: the shapes of the test above, whose eager checks of the
    # trajectory are compiled per shape.)
    out = flowjax.advect_particles(field, _device(x0), 0.0, 0.1, 30, method, bounds=bounds)
    s = flowjax.ParticleStatus
    np.testing.assert_array_equal(out.status, [s.OUT_OF_BOUNDS] * 3)
    # x = 0.6 at frame 6 is the first position outside; frozen there.
    np.testing.assert_array_equal(out.last_frame, [5, 10, -1])
    positions = np.asarray(out.positions)
    np.testing.assert_allclose(positions[6:, 0, 0], 0.6, atol=1e-5)
    np.testing.assert_allclose(positions[11:, 1, 0], 0.6, atol=1e-5)
    np.testing.assert_allclose(positions[:, 2], np.broadcast_to(x0[2], (31, 3)))
    assert int(out.n_alive) == 0


class _CountedStream(flowjax.AbstractField):
    """NanBeyond's stream (NaN beyond `x > 1.02`), counting, as the program runs, how
    many times it is evaluated (each batched evaluation appends to `calls`)."""

    speed: Array
    calls: list = eqx.field(static=True)

    def __call__(self, x, t=0.0):
        v = jnp.stack([self.speed, 0.0 * self.speed, 0.0 * self.speed])
        return jnp.where(x[0] > 1.02, jnp.nan, v)

    def evaluate_many(self, points, t=0.0):
        jax.debug.callback(lambda: self.calls.append(1))
        return jax.vmap(self.__call__, (0, None))(points, t)


def test_particle_stepper_is_advect_particles_frame_by_frame(x64):
    # One frame per call, the stepper gives advect_particles' frames (checked against
    # exact flows above) with its statuses, at four evaluations of the field per frame
    # where a loop of one-frame advect_particles calls makes five: the stage it carries
    # is the last evaluation of the frame before.
    calls = []
    rest = flowjax.Sink([0.3, 0.6, 0.0], 0.02) + flowjax.Uniform([0.0, 0.0, 0.2])
    field = _CountedStream(jnp.array(1.0), calls) + rest
    # Into the NaN region; straight into the sink's core; out of the box; outside from
    # the start; through to the end.
    x0 = _device(
        [[0.45, 0.0, 0.0], [0.0, 0.6, 0.0], [-0.5, -0.5, 0.8], [3.0, 0.0, 0.0], [-0.9, -0.9, 0]],
        np.float64,
    )
    bounds = ([-1.0, -1.0, -1.0], [1.5, 1.0, 0.85])
    ref = flowjax.advect_particles(field, x0, 0.1, 0.1, 8, bounds=bounds)
    stepper = flowjax.ParticleStepper(field, 0.1, 0.1, bounds=bounds)
    del calls[:]
    state = stepper.init(x0)
    jax.block_until_ready(state)
    assert len(calls) == 1 and int(state.frame) == 0
    for k in range(1, 9):
        state = stepper.step(state)
        np.testing.assert_allclose(state.positions, ref.positions[k], rtol=1e-13, atol=1e-13)
        np.testing.assert_array_equal(state.alive, ref.alive[k])
        assert int(state.frame) == k and float(state.time) == float(ref.times[k])
    jax.block_until_ready(state)
    assert len(calls) == 1 + 4 * 8
    s = flowjax.ParticleStatus
    expected = [s.NONFINITE, s.UNRESOLVED, s.OUT_OF_BOUNDS, s.OUT_OF_BOUNDS, s.ALIVE]
    np.testing.assert_array_equal(state.status, expected)
    np.testing.assert_array_equal(state.status, ref.status)
    assert np.all(np.isfinite(np.asarray(state.positions)))
    # The carried stage is the field at the positions at the frame's time.
    alive = np.asarray(state.alive)
    here = flowjax.sample(rest, state.positions[alive], state.time) + np.array([1.0, 0, 0])
    np.testing.assert_allclose(np.asarray(state.stage)[alive], here, rtol=1e-12)
    # Frame by frame through advect_particles: five evaluations a frame.
    del calls[:]
    jax.block_until_ready(flowjax.advect_particles(field, x0, 0.1, 0.1, 1, bounds=bounds))
    assert len(calls) == 5
    # Restarting from a frame: the time is t0 + k dt.
    again = stepper.init(state.positions, 8)
    assert float(again.time) == float(state.time)
    with pytest.raises(ValueError, match="method"):
        flowjax.ParticleStepper(field, 0.0, 0.1, "tsit5")
    with pytest.raises(ValueError, match="dt"):
        flowjax.ParticleStepper(field, 0.0, float("nan"))
    with pytest.raises(ValueError, match="positions"):
        stepper.init(jnp.zeros(3))
    with pytest.raises(ValueError, match="frame"):
        stepper.init(x0, 0.5)
    with pytest.raises(ValueError, match="state"):
        stepper.step(x0)


# Slow: 10,000 frames; a step's accuracy and the bounds are checked by default
# (test_order_of_convergence, test_advect_particles_bounds).
@pytest.mark.slow
def test_ten_thousand_frames_stay_bounded():
    # A Lamb-Oseen vortex moves every particle on a circle; 10,000 frames at 30 fps
    # (333 s, up to ~200 turns near the core) must keep every particle alive, inside the
    # box and on its circle. Running the frames is this test's cost, so it has 16
    # particles, at radii spread evenly from near the core (r = 0.2, the fastest turning)
    # to near the box (r = 1.5).
    vortex = flowjax.LineVortex([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 1.0, 0.5, core="lamb-oseen")
    rng = np.random.default_rng(6)
    r0 = np.linspace(0.2, 1.5, 16)
    a = rng.uniform(0, 2 * np.pi, 16)
    x0 = np.stack([r0 * np.cos(a), r0 * np.sin(a), rng.uniform(-1, 1, 16)], -1).astype(np.float32)
    bounds = ([-2.0, -2.0, -2.0], [2.0, 2.0, 2.0])
    out = flowjax.advect_particles(vortex, _device(x0), 0.0, 1 / 30, 10_000, bounds=bounds)
    # (Counted in NumPy: `n_alive`, which test_advect_particles_bounds checks, would
    # compile its eager slice and sum for this shape.)
    assert np.sum(np.asarray(out.alive)[-1]) == 16
    positions = np.asarray(out.positions)
    assert np.all(np.isfinite(positions))
    r = np.linalg.norm(positions[-1, :, :2], axis=-1)
    np.testing.assert_allclose(r, np.linalg.norm(x0[:, :2], axis=-1), rtol=2e-3)
    np.testing.assert_allclose(positions[-1, :, 2], x0[:, 2], atol=1e-6)


def test_bad_arguments_are_named():
    field = flowjax.Uniform([1.0, 0.0, 0.0])
    x0 = jnp.zeros((2, 3))
    with pytest.raises(ValueError, match="positions"):
        flowjax.advect(field, jnp.zeros((2, 2)), 0.0, 0.1, 3)
    with pytest.raises(ValueError, match="positions"):
        flowjax.advect(field, jnp.array([[0.0, jnp.nan, 0.0]]), 0.0, 0.1, 3)
    with pytest.raises(ValueError, match="method"):
        flowjax.advect(field, x0, 0.0, 0.1, 3, "rk5")
    with pytest.raises(ValueError, match="n_steps"):
        flowjax.advect(field, x0, 0.0, 0.1, -1)
    with pytest.raises(ValueError, match="n_steps"):
        flowjax.advect(field, x0, 0.0, 0.1, 3.0)
    with pytest.raises(ValueError, match="field"):
        flowjax.advect(lambda x, t: x, x0, 0.0, 0.1, 3)
    with pytest.raises(ValueError, match="dt"):
        flowjax.advect(field, x0, 0.0, jnp.array([0.1, 0.2]), 3)
    with pytest.raises(ValueError, match="dt"):
        flowjax.advect(field, x0, 0.0, float("nan"), 3)
    with pytest.raises(ValueError, match="dt"):
        flowjax.advect(field, x0, 0.0, 0.0, 3, "tsit5")
    with pytest.raises(ValueError, match="checkpoint"):
        flowjax.advect(field, x0, 0.0, 0.1, 3, checkpoint=0)
    with pytest.raises(ValueError, match="bounds"):
        flowjax.advect_particles(field, x0, 0.0, 0.1, 3, bounds=([1.0] * 3, [0.0] * 3))
    with pytest.raises(ValueError, match="bounds"):
        flowjax.advect_particles(field, x0, 0.0, 0.1, 3, bounds=[0.0, 1.0])
    with pytest.raises(ValueError, match="positions"):
        flowjax.advect_particles(field, jnp.zeros(3), 0.0, 0.1, 3)


# -- particles at singular points ------------------------------------------------------------


def test_sink_swallows_particles_at_the_analytic_time():
    # A sink with core_radius 0, v = -m (x - p) / |x - p|^3: on a radial line
    # dr/dt = -m / r^2, so a particle from r0 reaches the centre at t* = r0^3 / (3 m),
    # with r(t) = (r0^3 - 3 m t)^(1/3) until then. It must be stopped (UNRESOLVED) in the
    # frame before t*, never come out of the far side, and follow r(t) up to there.
    m, dt, n = 0.7, 1 / 30, 40
    sink = flowjax.Sink([0.2, -0.1, 0.3], m)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(8, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r0 = np.array([0.06, 0.15, 0.17, 0.3, 0.5, 0.8, 0.95, 1.3])  # t* up to 1.05 s
    x0 = _device(np.asarray(sink.position) + r0[:, None] * d)

    # `advect` (what fits use) stops them the same way. Their derivatives stay finite, in
    # forward mode (the fits' Jacobians: one JVP gives the trajectories and their
    # derivative with respect to the strength, in every frame) and in reverse mode
    # through `advect_particles`, whose trajectory (the gradient's primal, without
    # checkpoints: the same path) is checked against r(t) below. All in one program.
    def final(strength):
        f = flowjax.Sink(sink.position, strength)
        return flowjax.advect(f, x0, 0.0, dt, n, checkpoint=False)

    def loss(f):
        out = flowjax.advect_particles(f, x0, 0.0, dt, n, checkpoint=False)
        return jnp.sum(out.positions[-1] ** 2), out

    @eqx.filter_jit
    def run(sink):
        m_ = sink.strength
        forward = jax.jvp(final, (m_,), (jnp.ones_like(m_),))
        return forward, eqx.filter_grad(loss, has_aux=True)(sink)

    (xs, j), (g, out) = run(sink)
    s = flowjax.ParticleStatus
    t_star = r0**3 / (3 * m)
    reaches = t_star < n * dt
    np.testing.assert_array_equal(out.status, np.where(reaches, s.UNRESOLVED, s.ALIVE))
    last_frame = np.asarray(out.last_frame)
    t_stop = last_frame * dt
    assert np.all(
        (t_stop[reaches] <= t_star[reaches]) & (t_stop[reaches] > t_star[reaches] - 2 * dt)
    )
    rel = np.asarray(out.positions) - np.asarray(sink.position)
    radial = np.einsum("fni,ni->fn", rel, d)
    assert np.all(radial > 0)  # never on the far side
    r = np.linalg.norm(rel, axis=-1)
    assert np.all(np.diff(r, axis=0) <= 1e-6)
    for i in range(8):
        k = np.arange(last_frame[i] + 1)
        exact = np.cbrt(r0[i] ** 3 - 3 * m * k * dt)
        np.testing.assert_allclose(r[k, i], exact, atol=1e-3 * r0[i])

    np.testing.assert_allclose(xs, out.positions, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(j))) and np.isfinite(g.strength)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(g))


# Built when a case runs (not when this file is collected).
_SINGULAR = {
    "source+wind": lambda: flowjax.Source([0.0, 0.0, 0.0], 1.0) + flowjax.Uniform([0.5, 0.0, 0.0]),
    # Next to the axis, stage 3 lands on it (where the vortex is zero) and sees only the
    # axial stream; stage 4 and the new position disagree instead.
    "vortex+axial wind": lambda: (
        flowjax.LineVortex([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.5) + flowjax.Uniform([0.0, 0.0, 0.5])
    ),
    "dipole+wind": lambda: (
        flowjax.Dipole([0.0, 0.0, 0.0], [0.0, 0.0, 0.2]) + flowjax.Uniform([0.5, 0.0, 0.0])
    ),
}


# One representative by default (the other singular points, each a program of its own,
# with the slow checks): the step bound is one check of the RK4 stages, whatever the field.
@parametrize("kind", list(_SINGULAR), default=["source+wind"])
def test_particles_next_to_singular_points_are_stopped_not_thrown(kind):
    field = _SINGULAR[kind]()
    # 1e-4 from a singular point the first RK4 stage is ~1e8: the step used to throw the
    # particle 1.67e6 away, "alive". Far particles must be untouched (to round-off).
    near = np.array([[1e-4, 0.0, 0.0], [0.0, 3e-4, 2e-4], [2e-3, 1e-3, 1e-3]])
    far = _points(6, seed=2) * 2.0 + np.array([3.0, 0.0, 0.0])
    x0 = _device(np.concatenate([near, far]))
    out = flowjax.advect_particles(field, x0, 0.0, 1 / 30, 10)
    s = flowjax.ParticleStatus
    status, positions = np.asarray(out.status), np.asarray(out.positions)
    np.testing.assert_array_equal(status[:3], s.UNRESOLVED)
    np.testing.assert_array_equal(status[3:], s.ALIVE)
    moves = np.linalg.norm(np.diff(positions, axis=0), axis=-1)
    assert np.max(moves) < 0.5
    old = np.asarray(
        flowjax.advect_particles(field, x0, 0.0, 1 / 30, 10, step_bound=None).positions
    )
    assert np.max(np.abs(old[:, :3])) > 1e3  # what it used to do
    np.testing.assert_allclose(positions[:, 3:], old[:, 3:], rtol=1e-6, atol=1e-6)


# Slow: the flag's false positives; what it must flag is checked by default
# (test_sink_swallows_particles_at_the_analytic_time, test_particles_next_to_singular_points_...).
@pytest.mark.slow
def test_steep_or_switched_fields_that_are_resolved_are_not_flagged():
    # The check compares velocities of one instant only, so a wind switched on and off
    # within a frame is no reason to stop anything; neither is a Lamb-Oseen core turning
    # particles by up to 0.5 rad per frame, nor a particle on a stagnation point.
    # Between two equal sources at +-1, the origin is a stagnation point. Both flows are
    # one sum, of one structure (so one compiled program), whose other terms are zero:
    # the gust and the core with the sources' strength zero, then the sources alone.
    def flow(wind_on, circulation, source_strength):
        wind = flowjax.Keyframes([0.0, 0.31, 0.52], [0.0, wind_on, 0.0], interpolation="step")
        gust = flowjax.Superposition([flowjax.Uniform([2.0, 0.0, 1.0])], [wind])
        core = flowjax.LineVortex(
            [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], circulation, 0.2, core="lamb-oseen"
        )
        pair = flowjax.Source([1.0, 0.0, 0.0], source_strength) + flowjax.Source(
            [-1.0, 0.0, 0.0], source_strength
        )
        return gust + core + pair

    x0 = _device(np.concatenate([_points(12, seed=7) * 0.3, np.zeros((1, 3))]))
    for field in (flow(1.0, 1.0, 0.0), flow(0.0, 0.0, 1.0)):
        out = flowjax.advect_particles(field, x0, 0.0, 1 / 30, 30)
        np.testing.assert_array_equal(out.status, flowjax.ParticleStatus.ALIVE)


def test_step_bound_argument_is_checked():
    field = flowjax.Uniform([1.0, 0.0, 0.0])
    for bad in (0.0, -1.0, float("inf"), "1", True):
        with pytest.raises(ValueError, match="step_bound"):
            flowjax.advect_particles(field, jnp.zeros((1, 3)), 0.0, 0.1, 3, step_bound=bad)
    with pytest.raises(ValueError, match="step_bound"):
        flowjax.advect(field, jnp.zeros((1, 3)), 0.0, 0.1, 3, step_bound=0.0)


# -- one evaluation path: every integration loop steps through the batched evaluation ----


_BATCHES: list[int] = []


class BatchOnly(flowjax.AbstractField):
    """A rigid rotation about z plus a stream up z, which records the batch sizes it is
    asked for and refuses to be evaluated one point at a time (outside `vmap`)."""

    tag: str = eqx.field(static=True)  # a new tag is a new trace

    def __call__(self, x, t=0.0):
        raise AssertionError("a loop evaluated the field point by point")

    def evaluate_many(self, points, t=0.0):
        _BATCHES.append(points.shape[0])
        return jnp.stack([-points[:, 1], points[:, 0], jnp.ones_like(points[:, 0])], -1)


def _entry_points(field, x):
    # Every public loop that integrates a field, with `x` (N, 3) as its particles. The
    # emitter releases at most 7 particles a frame (60/s for 0.1 s, and one more): given,
    # so that the loops can also be traced without being run.
    # The emitter, buffer, source, box, key and mesh are built inside each call, so that
    # when a loop is only traced they are built in the trace (eagerly, their construction
    # compiles small programs of its own).
    n = x.shape[0]

    def box():
        return jnp.array([[-9.0, -9.0, -9.0], [9.0, 9.0, 9.0]])

    def emitter():
        return flowjax.PointEmitter([0.0, 0.0, 0.0], rate=60.0, lifetime=1.0)

    def source():
        sphere = flowjax.Sphere(center=[0.0, 0.0, 0.0], radius=1.0)
        return flowjax.TurbulentSource(sphere, rate=20.0, radius=0.2, strength=1.0)

    def key():
        return jax.random.key(0)

    return {
        "advect": lambda: flowjax.advect(field, x, 0.0, 0.1, 2),
        "advect unchecked": lambda: flowjax.advect(field, x, 0.0, 0.1, 2, step_bound=None),
        "advect euler": lambda: flowjax.advect(field, x, 0.0, 0.1, 2, method="euler"),
        "advect midpoint": lambda: flowjax.advect(field, x, 0.0, 0.1, 2, method="midpoint"),
        "advect heun": lambda: flowjax.advect(field, x, 0.0, 0.1, 2, method="heun"),
        "advect translated": lambda: flowjax.advect(
            flowjax.translate(field, [1.0, 0, 0]), x, 0.0, 0.1, 2
        ),
        "advect rotated": lambda: flowjax.advect(
            flowjax.rotate(field, [1.0, 0, 0], 0.3) + flowjax.Uniform([0.1, 0, 0]), x, 0.0, 0.1, 2
        ),
        "advect_particles": lambda: flowjax.advect_particles(field, x, 0.0, 0.1, 2, bounds=box()),
        "advect_particles euler": lambda: flowjax.advect_particles(
            field, x, 0.0, 0.1, 2, method="euler"
        ),
        "step_particles": lambda: flowjax.step_particles(
            flowjax.emit(
                flowjax.ParticleBuffer.empty(n), emitter(), key(), 0.0, 0.1, max_per_step=7
            ),
            field,
            0.1,
            0.1,
        ),
        "simulate_particles": lambda: flowjax.simulate_particles(
            field, emitter(), key(), 0.0, 0.1, 2, capacity=n, max_per_step=7
        ),
        "sample": lambda: flowjax.sample(field, x),
        "simulate_turbulence": lambda: flowjax.simulate_turbulence(
            source(), field, key(), 0.0, 0.1, 2, capacity=n
        ),
        "streamlines": lambda: flowjax.viz.streamlines(
            field, [0.5, 0.0, 0.0], 0.2, n, 1.0, steps=3
        ),
        "advect_mesh": lambda: flowjax.advect_mesh(
            field, flowjax.Mesh(x[:3], jnp.array([[0, 1, 2]])), 0.0, 0.1, 2
        ),
        "ParticleStepper": lambda: (lambda stepper: stepper.step(stepper.init(x)))(
            flowjax.ParticleStepper(field, 0.0, 0.1, bounds=box())
        ),
        "advect tsit5": lambda: flowjax.advect(field, x, 0.0, 0.1, 2, method="tsit5"),
    }


# The keys of `_entry_points`, written out so that collecting this file builds no field
# (`_batches_asked_for` checks that they are all the keys).
_ENTRIES = [
    "advect",
    "advect unchecked",
    "advect euler",
    "advect midpoint",
    "advect heun",
    "advect translated",
    "advect rotated",
    "advect_particles",
    "advect_particles euler",
    "step_particles",
    "simulate_particles",
    "sample",
    "simulate_turbulence",
    "streamlines",
    "advect_mesh",
    "ParticleStepper",
    "advect tsit5",
]
# One loop per public entry point runs in the default suite; the other variants of
# `advect` and `advect_particles` (other methods, the unchecked step, a moved field: the
# same loops with other steps) and the adaptive solve (tracing diffrax's adaptive solve
# takes seconds) are traced with the slow checks (CI runs both).
_DEFAULT_ENTRIES = [
    "advect",
    "advect_particles",
    "step_particles",
    "simulate_particles",
    "sample",
    "simulate_turbulence",
    "streamlines",
    "advect_mesh",
    "ParticleStepper",
]


def _batches_asked_for(entry, tag, run):
    # The batch sizes `entry` asks the field for, when it is traced (`run=False`: only
    # traced, which is when the field's code runs, so nothing is compiled) or run.
    _BATCHES.clear()
    n = 24
    # Drawn with NumPy: `jax.random` outside a jit compiles its programs eagerly.
    x = _device(np.random.default_rng(1).uniform(-1.0, 1.0, (n, 3)))
    entries = _entry_points(BatchOnly(tag), x)
    assert list(entries) == _ENTRIES
    call = entries[entry]
    out = call() if run else eqx.filter_make_jaxpr(call)()
    calls = list(_BATCHES)
    assert calls, entry
    # Emitted particles, which start at their own release times within a frame, and
    # adaptive solves, where each particle has its own step sizes, are evaluated one
    # particle per batch.
    big = {"advect_mesh": 3, "advect tsit5": 1}.get(entry, n)
    assert max(calls) >= big, (entry, calls)
    return out


@parametrize("entry", _ENTRIES, default=_DEFAULT_ENTRIES)
def test_every_integration_loop_reaches_the_batched_evaluation(entry):
    # The fast path is a property of the field, not of the entry point: every loop asks
    # `evaluate_many` for all its particles at once (a field's batched kernel), never the
    # per-point `__call__`. The loops are traced, not run: the field is evaluated while
    # they are traced. `test_every_integration_loop_runs_on_the_batched_evaluation` (slow)
    # also runs them.
    _batches_asked_for(entry, entry, run=False)


@pytest.mark.slow
@pytest.mark.parametrize("entry", _ENTRIES)
def test_every_integration_loop_runs_on_the_batched_evaluation(entry):
    # As above, run: the loops produce finite output through the batched evaluation alone.
    # (A tag of its own, so that no trace of the test above is reused.) In the default
    # suite each loop is run, and its output checked, by its own tests: this file and
    # test_emitters.py, test_turbulence.py, test_viz.py and test_mesh.py.
    out = _batches_asked_for(entry, f"{entry} (run)", run=True)
    assert all(
        np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(out) if eqx.is_inexact_array(leaf)
    )


# Slow: solver objects of one's own; the diffrax path is checked by default
# against the exact flow map (test_adaptive_matches_exact).
@pytest.mark.slow
def test_diffrax_solver_and_controller_objects():
    # Any diffrax solver object is solved as the named adaptive methods are, with a
    # step-size controller of one's own: with a constant step of `dt` (one per frame)
    # diffrax's Heun is flowjax's "heun" step (which `test_order_of_convergence` checks
    # against the exact flow map). Were the controller ignored, the default adaptive
    # controller (1e-6) would be ~1e-3 away from one Heun step per frame.
    import diffrax

    field = Swirl(jnp.asarray(1.3), jnp.asarray(0.8))
    x0 = _device(_points(4))  # the shapes of the first test's (4 particles, 6 frames)
    heun = flowjax.advect(
        field, x0, 0.0, 0.1, 5, diffrax.Heun(), stepsize_controller=diffrax.ConstantStepSize()
    )
    ours = flowjax.advect(field, x0, 0.0, 0.1, 5, method="heun")
    np.testing.assert_allclose(heun, ours, atol=1e-5)
    controller = diffrax.PIDController(rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="`method` must be one of .* or a diffrax solver"):
        flowjax.advect(field, x0, 0.0, 0.1, 2, method=object())
    with pytest.raises(ValueError, match="`stepsize_controller` is for the adaptive"):
        flowjax.advect(field, x0, 0.0, 0.1, 2, stepsize_controller=controller)
    with pytest.raises(ValueError, match="`stepsize_controller` must be a diffrax"):
        flowjax.advect(field, x0, 0.0, 0.1, 2, method="tsit5", stepsize_controller=1e-3)


@pytest.mark.slow
def test_diffrax_adaptive_solver_object_matches_exact():
    # An adaptive diffrax solver object with its controller, against the exact flow map.
    # (In the default suite, `test_adaptive_matches_exact` checks the adaptive solve
    # against it, and `test_diffrax_solver_and_controller_objects` the solver and
    # controller objects.)
    import diffrax

    w, c = 1.3, 0.8
    field = Swirl(jnp.asarray(w), jnp.asarray(c))
    x0 = _points(5)
    controller = diffrax.PIDController(rtol=1e-5, atol=1e-5)
    got = flowjax.advect(field, x0, 0.0, 0.1, 6, diffrax.Tsit5(), stepsize_controller=controller)
    exact = np.stack([swirl_exact(x0, 0.0, 0.1 * k, w, c) for k in range(7)])
    np.testing.assert_allclose(got, exact, atol=2e-4)


@pytest.mark.slow
def test_diffrax_solver_objects_in_advect_particles():
    import diffrax

    field = Swirl(jnp.asarray(1.3), jnp.asarray(0.8))
    x0 = _points(5)
    loose = diffrax.PIDController(rtol=1e-3, atol=1e-3)
    traj = flowjax.advect_particles(
        field, x0, 0.0, 0.1, 6, diffrax.Dopri5(), stepsize_controller=loose
    )
    assert int(traj.count(flowjax.ParticleStatus.ALIVE)) == x0.shape[0]
    exact = np.stack([swirl_exact(x0, 0.0, 0.1 * k, 1.3, 0.8) for k in range(7)])
    np.testing.assert_allclose(traj.positions, exact, atol=1e-2)
