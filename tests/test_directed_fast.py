"""The batched directed-flow sum and its hand-written derivative rule.

`directed_sum_many` (the smooth profile's hot kernel, used by spline flows) has a
`jax.custom_jvp` rule. Its values are checked in float64 against the per-point path
(`jax.vmap` of `directed_velocity` summed over the nodes), and every kind of derivative
(JVP, VJP, `jacfwd`, `jacrev`, `hessian`) against plain autodiff of a per-pair
implementation. The float32 exponential it uses is checked against NumPy's float64 `exp`.
"""

import jax
import jax.flatten_util
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from flowjax._bench._spline import numpy_reference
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


def random_nodes(key, q, offset=0.0):
    k = jr.split(key, 5)
    positions = jr.uniform(k[0], (q, 3), minval=-1.0, maxval=1.0) + offset
    d = jr.normal(k[1], (q, 3))
    directions = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    weights = jr.normal(k[2], (q,))
    a = jr.uniform(k[3], (q,), minval=0.3, maxval=1.2)
    b = jr.uniform(k[4], (q,), minval=0.3, maxval=1.2)
    return positions, directions, weights, a, b


def relative(got, ref):
    return float(jnp.max(jnp.abs(got - ref)) / jnp.max(jnp.abs(ref)))


@pytest.mark.parametrize("offset", [0.0, 50.0])
@pytest.mark.parametrize("n, chunk", [(37, 1024), (300, 64), (300, 33)])
def test_values_match_per_point(x64, getkey, offset, n, chunk):
    # One chunk, chunks that do not divide the points, and an odd chunk (not split in two).
    nodes = random_nodes(getkey(), 13, offset)
    x = jr.uniform(getkey(), (n, 3), minval=-1.5, maxval=1.5) + offset
    ref = reference_sum(x, *nodes)
    got = directed_sum_many(x, *nodes, "smooth", chunk=chunk)
    assert float(jnp.max(jnp.abs(ref))) > 1e-2
    assert relative(got, ref) < 1e-12


@pytest.fixture
def problem(x64, getkey):
    nodes = random_nodes(getkey(), 7)
    x = jr.uniform(getkey(), (23, 3), minval=-1.0, maxval=1.0)
    args = (x, *nodes)
    tangents = tuple(jr.normal(getkey(), v.shape) for v in args)
    cotangent = jr.normal(getkey(), (23, 3))
    return args, tangents, cotangent


def fast(*args):
    return directed_sum_many(*args, "smooth", chunk=8)


def test_jvp_and_vjp(problem):
    args, tangents, cotangent = problem
    _, t_fast = jax.jvp(fast, args, tangents)
    _, t_ref = jax.jvp(reference_pairs, args, tangents)
    assert relative(t_fast, t_ref) < 1e-10
    v_fast = jax.vjp(fast, *args)[1](cotangent)
    v_ref = jax.vjp(reference_pairs, *args)[1](cotangent)
    for name, got, ref in zip(("x", "positions", "directions", "w", "a", "b"), v_fast, v_ref):
        assert relative(got, ref) < 1e-10, name


def test_derivatives_match_per_point_for_unit_directions(problem):
    # Directions normalized inside, as a spline flow's are: then the per-point
    # `directed_velocity` has the same derivatives as the batched sum.
    args, tangents, cotangent = problem

    def unit(fn):
        def normalized(x, p, d, *rest):
            return fn(x, p, d / jnp.linalg.norm(d, axis=-1, keepdims=True), *rest)

        return normalized

    _, t_fast = jax.jvp(unit(fast), args, tangents)
    _, t_ref = jax.jvp(unit(reference_sum), args, tangents)
    assert relative(t_fast, t_ref) < 1e-10
    v_fast = jax.vjp(unit(fast), *args)[1](cotangent)
    v_ref = jax.vjp(unit(reference_sum), *args)[1](cotangent)
    for got, ref in zip(v_fast, v_ref):
        assert relative(got, ref) < 1e-10


@pytest.mark.slow
def test_jacobians_forward_and_reverse(problem):
    args, _, _ = problem
    argnums = tuple(range(6))
    ref = jax.jacrev(reference_pairs, argnums=argnums)(*args)
    for jac in (jax.jacfwd, jax.jacrev):
        got = jac(fast, argnums=argnums)(*args)
        for g, r in zip(got, ref):
            assert relative(g, r) < 1e-10


@pytest.mark.slow  # 11 s: the first-order rules are checked in the default suite
def test_hessian(problem):
    # Second derivatives differentiate the derivative rule itself: one Hessian with respect
    # to every argument at once (points, node positions, directions, weights, a, b).
    args, _, _ = problem
    flat, unravel = jax.flatten_util.ravel_pytree(args)

    def loss(fn):
        return lambda v: jnp.sum(jnp.sin(fn(*unravel(v))))

    got = jax.hessian(loss(fast))(flat)
    ref = jax.hessian(loss(reference_pairs))(flat)
    assert relative(got, ref) < 1e-10


def test_float32_exponential():
    arg = jnp.linspace(-125.0, 0.0, 250_001, dtype=jnp.float32)
    got = np.asarray(jax.jit(_gaussian_exp2)(arg), np.float64)
    ref = np.exp2(np.asarray(arg, np.float64))
    assert np.max(np.abs(got / ref - 1.0)) < 2e-7  # about the rounding of float32
    # Integer exponents are exact; the polynomial meets them from both sides.
    ints = jnp.arange(-125.0, 1.0, dtype=jnp.float32)
    np.testing.assert_array_equal(
        np.asarray(jax.jit(_gaussian_exp2)(ints)), 2.0 ** np.asarray(ints)
    )
    # Far below: a tiny positive number, never a NaN or an overflow; NaN propagates.
    extreme = jax.jit(_gaussian_exp2)(jnp.asarray([-200.0, -1e30, -jnp.inf, jnp.nan], jnp.float32))
    assert np.all(np.asarray(extreme[:3]) < 3e-38) and np.all(np.asarray(extreme[:3]) > 0)
    assert np.isnan(np.asarray(extreme[3]))


def test_float32_sum_matches_float64(getkey):
    # The float32 path (its own exponential, two halves per chunk) to float32 accuracy.
    nodes = random_nodes(getkey(), 40)
    x = jr.uniform(getkey(), (2100, 3), minval=-1.5, maxval=1.5)
    got = directed_sum_many(x, *nodes, "smooth")
    assert got.dtype == jnp.float32
    # The benchmark's NumPy reference, straight from the formula, in float64.
    ref = numpy_reference(np.asarray(x, np.float64), [np.asarray(v, np.float64) for v in nodes])
    assert np.max(np.abs(np.asarray(got, np.float64) - ref)) / np.max(np.abs(ref)) < 2e-6


def test_sample_gives_the_same_values_at_top_level_and_inside_a_trace(getkey):
    # `sample` compiles arithmetic-bound fields with CPU-specific options at top level
    # only; inside a user's jit, vmap or grad it must still work and agree to round-off.
    import equinox as eqx

    import flowjax
    from flowjax._field._base import _wide_vectors

    field = flowjax.SplineFlow(
        flowjax.BSpline(jr.uniform(getkey(), (5, 3), minval=-1.0, maxval=1.0)), radius=0.4
    ) + flowjax.Uniform([0.1, 0.0, 0.0])
    x = jr.uniform(getkey(), (300, 3), minval=-1.2, maxval=1.2)
    top = flowjax.sample(field, x)
    inside = jax.jit(lambda: flowjax.sample(field, x))()
    batched = jax.vmap(lambda p: flowjax.sample(field, p))(x.reshape(3, 100, 3))
    np.testing.assert_allclose(inside, top, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(batched.reshape(-1, 3), top, rtol=1e-5, atol=1e-6)
    spline = field.fields[0]
    g = jax.grad(lambda s: jnp.sum(flowjax.sample(eqx.tree_at(lambda f: f.strength, spline, s), x)))
    assert bool(jnp.all(jnp.isfinite(g(spline.strength))))
    # Which fields get the option: closed-form parts only, and only outside a trace.
    assert _wide_vectors(field) == (jax.default_backend() == "cpu")
    grid = flowjax.Grid(lower=[-1.0] * 3, upper=[1.0] * 3, shape=(8, 8, 8))
    assert not _wide_vectors(flowjax.bake(field, grid) + field)
    assert not jax.jit(lambda: jnp.asarray(_wide_vectors(field)))()
