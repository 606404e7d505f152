"""The batched directed-flow sum and its hand-written derivative rule.

`directed_sum_many` (the smooth profile's hot kernel, used by spline flows) has a
`jax.custom_jvp` rule. Its values are checked in float64 against the per-point path
(`jax.vmap` of `directed_velocity` summed over the nodes), and every kind of derivative
(JVP, VJP, `jacfwd`, `jacrev`, `hessian`) against plain autodiff of a per-pair
implementation. The float32 exponential it uses is checked against NumPy's float64 `exp`.

Each check is one jitted program: the sum is not jitted itself, and evaluated (or
differentiated) op by op it compiles each of its many small operations on its own. The
inputs are drawn with NumPy, for the same reason.
"""

import functools

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from flowjax._app._bench._spline import numpy_reference
from flowjax._field._directed import directed_sum_many, directed_velocity
from flowjax._kernels._directed import _gaussian_exp2


def reference_sum(x, positions, directions, weights, a, b):
    # The per-point formula of `DirectedFlow.__call__`, summed over nodes: no batching.
    one = jnp.ones((), x.dtype)

    def at(xi):
        per = jax.vmap(lambda p, d, ai, bi: directed_velocity(xi - p, d, ai, bi, one, "smooth"))(
            positions, directions, a, b
        )
        return jnp.tensordot(weights, per, axes=1)

    return jax.vmap(at)(x)


def reference_pairs(x, positions, directions, weights, a, b):
    # Pair by pair with plain autodiff. `rho^2 = |r|^2 - z^2` as the batched sum writes
    # it: the same as `|r - z d|^2` for unit directions (which is all a spline flow
    # passes), and so the same derivatives along the sphere of unit directions, but it
    # defines the derivative off the sphere too, which a full Jacobian or Hessian sees.
    def term(xi, p, d, w, ai, bi):
        r = xi - p
        z = jnp.dot(r, d)
        rho2 = jnp.dot(r, r) - z * z
        e = w * jnp.exp(-rho2 / bi**2 - z * z / ai**2)
        return e * (z / ai**2) * (r - z * d) + e * (1.0 - rho2 / bi**2) * d

    per_node = jax.vmap(term, in_axes=(None, 0, 0, 0, 0, 0))
    return jax.vmap(lambda xi: jnp.sum(per_node(xi, positions, directions, weights, a, b), 0))(x)


def random_nodes(rng, q, offset=0.0):
    positions = rng.uniform(-1.0, 1.0, (q, 3)) + offset
    d = rng.normal(size=(q, 3))
    directions = d / np.linalg.norm(d, axis=-1, keepdims=True)
    weights = rng.normal(size=q)
    a = rng.uniform(0.3, 1.2, q)
    b = rng.uniform(0.3, 1.2, q)
    return positions, directions, weights, a, b


def as_arrays(values, dtype):
    # NumPy arrays go into the jitted checks as they are (`jnp.asarray` would compile a
    # staging program per shape).
    return tuple(np.asarray(v, dtype) for v in values)


def relative(got, ref):
    got, ref = np.asarray(got), np.asarray(ref)
    return float(np.max(np.abs(got - ref)) / np.max(np.abs(ref)))


@functools.partial(jax.jit, static_argnames="chunk")
def fast_and_reference(x, nodes, chunk):
    return directed_sum_many(x, *nodes, "smooth", chunk=chunk), reference_sum(x, *nodes)


@pytest.mark.parametrize("n, chunk", [(37, 1024), (300, 64), (300, 33)])
def test_values_match_per_point(x64, n, chunk):
    # One chunk, chunks that do not divide the points, and an odd chunk (not split in two);
    # near the origin and far from it (where the offsets must be formed exactly, so that
    # nothing cancels). Both offsets run the same compiled program.
    rng = np.random.default_rng(n + chunk)
    for offset in (0.0, 50.0):
        nodes = as_arrays(random_nodes(rng, 13, offset), np.float64)
        x = rng.uniform(-1.5, 1.5, (n, 3)) + offset
        got, ref = fast_and_reference(x, nodes, chunk)
        assert np.max(np.abs(np.asarray(ref))) > 1e-2
        assert relative(got, ref) < 1e-12, offset


@pytest.fixture
def problem(x64):
    rng = np.random.default_rng(7)
    x = rng.uniform(-1.0, 1.0, (23, 3))
    args = as_arrays((x, *random_nodes(rng, 7)), np.float64)
    tangents = as_arrays([rng.normal(size=v.shape) for v in args], np.float64)
    cotangent = rng.normal(size=(23, 3))
    return args, tangents, cotangent


def fast(*args):
    return directed_sum_many(*args, "smooth", chunk=8)


def unit(fn):
    # Directions normalized inside, as a spline flow's are.
    def normalized(x, p, d, *rest):
        return fn(x, p, d / jnp.linalg.norm(d, axis=-1, keepdims=True), *rest)

    return normalized


fast_unit, reference_sum_unit = unit(fast), unit(reference_sum)


def _jvp_and_vjp(fn, ref, args, tangents, cotangent):
    # The JVP and the VJP of `fn` and of its reference `ref`.
    out = []
    for f in (fn, ref):
        _, jvp = jax.jvp(f, args, tangents)
        out.append((jvp, jax.vjp(f, *args)[1](cotangent)))
    return out


@jax.jit
def derivatives(args, tangents, cotangent):
    # Against the pair-by-pair reference, and (with unit directions) against the per-point
    # `directed_velocity`: one compiled program for both checks.
    return (
        _jvp_and_vjp(fast, reference_pairs, args, tangents, cotangent),
        _jvp_and_vjp(fast_unit, reference_sum_unit, args, tangents, cotangent),
    )


def test_jvp_and_vjp(problem):
    args, tangents, cotangent = problem
    pairs, unit_directions = derivatives(args, tangents, cotangent)
    (t_fast, v_fast), (t_ref, v_ref) = pairs
    assert relative(t_fast, t_ref) < 1e-10
    for name, got, ref in zip(("x", "positions", "directions", "w", "a", "b"), v_fast, v_ref):
        assert relative(got, ref) < 1e-10, name

    # With unit directions the per-point `directed_velocity` has the same derivatives as
    # the batched sum.
    (t_fast, v_fast), (t_ref, v_ref) = unit_directions
    assert relative(t_fast, t_ref) < 1e-10
    for got, ref in zip(v_fast, v_ref):
        assert relative(got, ref) < 1e-10


@pytest.mark.slow
def test_jacobians_forward_and_reverse(problem):
    args, _, _ = problem
    argnums = tuple(range(6))
    ref = jax.jit(jax.jacrev(reference_pairs, argnums=argnums))(*args)
    for jac in (jax.jacfwd, jax.jacrev):
        got = jax.jit(jac(fast, argnums=argnums))(*args)
        for g, r in zip(got, ref):
            assert relative(g, r) < 1e-10


@pytest.mark.slow  # the first-order rules are checked in the default suite
def test_hessian(problem):
    # Second derivatives differentiate the derivative rule itself: one Hessian with respect
    # to every argument at once (points, node positions, directions, weights, a, b).
    args, _, _ = problem
    flat, unravel = jax.flatten_util.ravel_pytree(args)

    def loss(fn):
        return lambda v: jnp.sum(jnp.sin(fn(*unravel(v))))

    got = jax.jit(jax.hessian(loss(fast)))(flat)
    ref = jax.jit(jax.hessian(loss(reference_pairs)))(flat)
    assert relative(got, ref) < 1e-10


def test_float32_exponential():
    # One program for all three sets of arguments.
    arg = np.linspace(-125.0, 0.0, 250_001, dtype=np.float32)
    ints = np.arange(-125.0, 1.0, dtype=np.float32)
    extreme = np.asarray([-200.0, -1e30, -np.inf, np.nan], np.float32)
    out = np.asarray(jax.jit(_gaussian_exp2)(np.concatenate([arg, ints, extreme])))
    got, exact, far = np.split(out, [arg.size, arg.size + ints.size])
    ref = np.exp2(arg.astype(np.float64))
    assert np.max(np.abs(got.astype(np.float64) / ref - 1.0)) < 2e-7  # about float32 rounding
    # Integer exponents are exact; the polynomial meets them from both sides.
    np.testing.assert_array_equal(exact, 2.0**ints)
    # Far below: a tiny positive number, never a NaN or an overflow; NaN propagates.
    assert np.all(far[:3] < 3e-38) and np.all(far[:3] > 0)
    assert np.isnan(far[3])


def test_float32_sum_matches_float64():
    # The float32 path (its own exponential, two halves per chunk) to float32 accuracy.
    rng = np.random.default_rng(3)
    nodes64 = random_nodes(rng, 40)
    x64 = rng.uniform(-1.5, 1.5, (2100, 3))
    x, nodes = x64.astype(np.float32), as_arrays(nodes64, np.float32)
    got = jax.jit(lambda x, nodes: directed_sum_many(x, *nodes, "smooth"))(x, nodes)
    assert got.dtype == jnp.float32
    # The benchmark's NumPy reference, straight from the formula, in float64 (of the same
    # float32 inputs).
    ref = numpy_reference(x.astype(np.float64), [v.astype(np.float64) for v in nodes])
    assert np.max(np.abs(np.asarray(got, np.float64) - ref)) / np.max(np.abs(ref)) < 2e-6


def test_sample_gives_the_same_values_at_top_level_and_inside_a_trace():
    # `sample` compiles arithmetic-bound fields with CPU-specific options at top level
    # only; inside a user's jit, vmap or grad it must still work and agree to round-off.
    import equinox as eqx

    import flowjax
    from flowjax._field._base import _wide_vectors

    rng = np.random.default_rng(11)
    control = rng.uniform(-1.0, 1.0, (5, 3)).astype(np.float32)
    field = flowjax.SplineFlow(flowjax.BSpline(control), radius=0.4) + flowjax.Uniform(
        [0.1, 0.0, 0.0]
    )
    x = rng.uniform(-1.2, 1.2, (300, 3)).astype(np.float32)
    top = flowjax.sample(field, x)
    spline = field.fields[0]
    g = jax.grad(lambda s: jnp.sum(flowjax.sample(eqx.tree_at(lambda f: f.strength, spline, s), x)))

    # Inside a jit, a vmap (within the same jit: a trace either way) and a gradient, and
    # the option's test inside a trace (it must say no there): one compiled program.
    @jax.jit
    def traced(x3):
        batched = jax.vmap(lambda p: flowjax.sample(field, p))(x3)
        wide = jnp.asarray(_wide_vectors(field))
        return flowjax.sample(field, x), batched, g(spline.strength), wide

    inside, batched, grad, wide_inside = traced(jax.device_put(x.reshape(3, 100, 3)))
    np.testing.assert_allclose(inside, top, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(batched).reshape(-1, 3), top, rtol=1e-5, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(grad)))
    # Which fields get the option: closed-form parts only, and only outside a trace. (A
    # lattice of velocities is not closed-form; its values do not matter here, so it is
    # built directly rather than baked.)
    # (Per call only where the process-wide flag came too late: `flowjax/_kernels/_backend.py`.)
    from flowjax._kernels import _backend

    assert _wide_vectors(field) == (jax.default_backend() == "cpu" and _backend._per_call)
    grid = flowjax.Grid(lower=[-1.0] * 3, upper=[1.0] * 3, shape=(2, 2, 2))
    assert not _wide_vectors(flowjax.GridField(grid, np.zeros((2, 2, 2, 3), np.float32)) + field)
    assert not wide_inside
