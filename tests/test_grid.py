"""The lattice-sampled mean flow (Gates 1994, sections 1.2.3 and 4.6): Grid, bake, GridField,
CurlGridField, lattice_divergence.

References are independent of the code under test: exact reproduction of polynomial fields,
random node values read back at the nodes, SciPy's `RegularGridInterpolator`, orders of
convergence under refinement, divergence by `jax.jacfwd` (tests/helpers.py), finite
differences and the definitions of the outside modes.
"""

import math

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

import flowjax
from flowjax._advect import rk4_step

from .helpers import (
    DIV_RTOL,
    central_difference_gradient,
    default_float,
)

LOWER, UPPER = [-1.0, -0.8, -1.2], [1.0, 1.2, 0.9]


@pytest.fixture(params=["float32", "float64"])
def precision(request):
    if request.param == "float64":
        request.getfixturevalue("x64")
    return jnp.dtype(request.param)


def _grid(n, lower=LOWER, upper=UPPER) -> flowjax.Grid:
    shape = (n, n, n) if isinstance(n, int) else n
    return flowjax.Grid(lower, upper, shape)


def _inside(n: int, seed: int = 0, lower=LOWER, upper=UPPER) -> jax.Array:
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.uniform(lower, upper, (n, 3)), default_float())


def _vortex() -> flowjax.AbstractField:
    # Smooth (Lamb-Oseen core), with an axis along no lattice direction.
    return flowjax.LineVortex(
        [0.1, 0.2, -0.1], [0.3, 0.2, 1.0], 0.8, core_radius=0.5, core="lamb-oseen"
    )


def _affine() -> flowjax.AbstractField:
    # Divergence-free whatever the coefficients (each component ignores its own
    # coordinate); the `y z` product is reproduced by trilinear interpolation as well.
    return flowjax.GeneralizedUniform(
        [0.3, -0.2, 0.5],
        fx=lambda y, z, t: 0.5 * y - 0.2 * z + 0.7 * y * z,
        fy=lambda x, z, t: -0.4 * x + 0.3 * z,
        fz=lambda x, y, t: 0.6 * x + 0.1 * y,
    )


def _assert_divergence_free(field, points, rtol):
    # Pointwise |tr J| / |J|_F with J by jax.jacfwd, as tests/helpers.py does, but
    # compiled: the helper's eager vmap re-dispatches every operation of the lattice
    # lookup and dominated this file's run time.
    @jax.jit
    def rel(x):
        j = jax.jacfwd(field)(x)
        return jnp.abs(jnp.trace(j)) / jnp.linalg.norm(j)

    r = np.asarray(jax.vmap(rel)(points))
    assert np.all(np.isfinite(r)), r
    assert r.max() <= rtol, (r.max(), np.asarray(points[np.argmax(r)]))


def _rms_error(field, reference, points) -> float:
    diff = flowjax.sample(field, points) - flowjax.sample(reference, points)
    return float(jnp.sqrt(jnp.mean(jnp.sum(diff**2, axis=-1))))


# ---------------------------------------------------------------------------------------
# Grid.


def test_grid_nodes_and_index_conversions():
    grid = _grid((5, 4, 3))
    pts = grid.points()
    assert pts.shape == (5, 4, 3, 3)
    np.testing.assert_allclose(pts[0, 0, 0], LOWER)
    np.testing.assert_allclose(pts[-1, -1, -1], UPPER)
    np.testing.assert_allclose(grid.spacing, (np.array(UPPER) - LOWER) / [4, 3, 2], rtol=1e-6)
    assert grid.num_nodes == 60
    # Node (i, j, k) has index coordinates (i, j, k).
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in (5, 4, 3)], indexing="ij"), -1)
    np.testing.assert_allclose(grid.to_index(pts), idx, atol=1e-5)
    x = _inside(64)
    np.testing.assert_allclose(grid.to_world(grid.to_index(x)), x, atol=1e-6)
    assert bool(jnp.all(grid.contains(x)))
    assert not bool(grid.contains(jnp.asarray(UPPER) + 0.01))


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(lower=[0.0, 0.0, 1.0], upper=[1.0, 1.0, 1.0], shape=(4, 4, 4)), "upper"),
        (dict(lower=[0.0, 0.0], upper=[1.0, 1.0, 1.0], shape=(4, 4, 4)), "lower"),
        (dict(lower=[0.0, 0.0, float("nan")], upper=[1.0] * 3, shape=(4, 4, 4)), "finite"),
        (dict(lower=[0.0] * 3, upper=[1.0] * 3, shape=(1, 4, 4)), "shape"),
        (dict(lower=[0.0] * 3, upper=[1.0] * 3, shape=(4, 4)), "shape"),
        (dict(lower=[0.0] * 3, upper=[1.0] * 3, shape=(4.5, 4, 4)), "shape"),
        (dict(lower=[0.0] * 3, upper=[1.0] * 3, shape=(True, 4, 4)), "shape"),
        (dict(lower=[0.0] * 3, upper=[1.0] * 3, shape=8), "shape"),
    ],
)
def test_grid_rejects_bad_input(kwargs, name):
    with pytest.raises(ValueError, match=name):
        flowjax.Grid(**kwargs)


# ---------------------------------------------------------------------------------------
# Trilinear GridField.


def test_trilinear_reproduces_affine_fields_exactly():
    grid = _grid((5, 6, 4))
    x = _inside(64)
    for field in (_affine(), flowjax.Uniform([0.3, -1.0, 2.0])):
        baked = flowjax.bake(field, grid)
        assert isinstance(baked, flowjax.GridField)
        assert isinstance(baked, flowjax.AbstractField)
        np.testing.assert_allclose(
            flowjax.sample(baked, x), flowjax.sample(field, x), rtol=1e-5, atol=1e-5
        )


def test_trilinear_interpolates_node_values_exactly(getkey):
    grid = _grid((4, 5, 6))
    values = jax.random.normal(getkey(), (4, 5, 6, 3))
    field = flowjax.GridField(grid, values)
    np.testing.assert_allclose(flowjax.sample(field, grid.points()), values, atol=2e-6)


def test_trilinear_matches_scipy(getkey):
    grid = _grid((6, 5, 7))
    values = np.asarray(jax.random.normal(getkey(), (6, 5, 7, 3)))
    ref = RegularGridInterpolator([np.asarray(a) for a in grid.axes()], values)
    x = _inside(64, seed=1)
    got = flowjax.sample(flowjax.GridField(grid, values), x)
    np.testing.assert_allclose(got, ref(np.asarray(x)), rtol=1e-5, atol=1e-5)


def _orders(errors: list[float]) -> np.ndarray:
    # The lattices below halve the spacing each time.
    return np.log2(np.asarray(errors[:-1]) / np.asarray(errors[1:]))


def test_trilinear_error_is_second_order(x64):
    field = _vortex()
    x = _inside(500, seed=2)
    errors = [_rms_error(flowjax.bake(field, _grid(n)), field, x) for n in (9, 17, 33)]
    orders = _orders(errors)
    assert np.all((orders > 1.8) & (orders < 2.3)), (errors, orders)


# ---------------------------------------------------------------------------------------
# CurlGridField.


def test_curl_is_divergence_free_to_round_off(precision):
    baked = flowjax.bake(_vortex(), _grid(9), method="curl")
    assert isinstance(baked, flowjax.CurlGridField)
    assert baked.potential.dtype == precision
    x = _inside(64, seed=3)
    assert flowjax.sample(baked, x).dtype == precision
    # Pointwise |div v| / |grad v| by jax.jacfwd (tests/helpers.py). The bound is a few
    # ulps times the lattice size, since each contraction sums differences of
    # neighbouring coefficients divided by h^2.
    _assert_divergence_free(baked, x, rtol=10 * DIV_RTOL[precision])


def test_trilinear_divergence_is_first_order(x64):
    field = _vortex()
    rel = [
        float(flowjax.lattice_divergence(flowjax.bake(field, _grid(n))).relative_rms)
        for n in (9, 17, 33)
    ]
    orders = _orders(rel)
    # Far from round-off, and halving with the spacing.
    assert rel[-1] > 1e-3, rel
    assert np.all((orders > 0.8) & (orders < 1.3)), (rel, orders)


def test_curl_error_converges_and_beats_trilinear():
    field = _vortex()
    x = _inside(64, seed=4)
    coarse, fine = (
        _rms_error(flowjax.bake(field, _grid(n), method="curl"), field, x) for n in (9, 17)
    )
    tri = _rms_error(flowjax.bake(field, _grid(17)), field, x)
    # Third order or better: at least 2^3 per halving of the spacing.
    assert coarse / fine > 8, (coarse, fine)
    assert fine < tri / 5, (fine, tri)


@pytest.mark.slow
def test_curl_error_is_third_order_and_beats_trilinear(x64):
    field = _vortex()
    x = _inside(500, seed=4)
    curl = [_rms_error(flowjax.bake(field, _grid(n), method="curl"), field, x) for n in (9, 17, 33)]
    tri = _rms_error(flowjax.bake(field, _grid(33)), field, x)
    orders = _orders(curl)
    assert np.all(orders > 2.8), (curl, orders)
    assert curl[-1] < tri / 10, (curl, tri)


@pytest.mark.parametrize("field", [flowjax.Uniform([0.3, -1.0, 2.0]), _affine()])
def test_curl_reproduces_uniform_and_linear_flow(field):
    # A uniform flow has a linear potential, a linear flow (without the y z term) a
    # quadratic one: both are reproduced by the cubic quasi-interpolant.
    if isinstance(field, flowjax.GeneralizedUniform):
        field = eqx.tree_at(lambda f: f.fx, field, lambda y, z, t: 0.5 * y - 0.2 * z)
    grid = _grid((6, 5, 7))
    baked = flowjax.bake(field, grid, method="curl")
    x = jnp.concatenate([_inside(64, seed=5), grid.points().reshape(-1, 3)])
    np.testing.assert_allclose(
        flowjax.sample(baked, x), flowjax.sample(field, x), rtol=1e-5, atol=2e-5
    )


# ---------------------------------------------------------------------------------------
# Outside the box.


def _random_gridfield(key, outside="clamp", fallback=None):
    grid = _grid((4, 5, 6))
    return flowjax.GridField(
        grid, jax.random.normal(key, (4, 5, 6, 3)), outside=outside, fallback=fallback
    )


def test_outside_clamp_holds_edge_values(getkey):
    field = _random_gridfield(getkey())
    pts = field.grid.points()
    up = jnp.asarray(UPPER)
    np.testing.assert_allclose(field(up + 5.0), field.values[-1, -1, -1], atol=1e-6)
    np.testing.assert_allclose(field(jnp.asarray(LOWER) - 0.3), field.values[0, 0, 0], atol=1e-6)
    # Beyond the +x face, at the (y, z) of a node: that face node's value.
    beyond = pts[-1, 2, 3].at[0].add(0.7)
    np.testing.assert_allclose(field(beyond), field.values[-1, 2, 3], atol=1e-6)
    # Beyond the -y face in general: the value at the nearest point of the box.
    x = _inside(64, seed=6)
    moved = x.at[:, 1].set(LOWER[1] - 2.0)
    on_face = x.at[:, 1].set(LOWER[1])
    np.testing.assert_allclose(
        flowjax.sample(field, moved), flowjax.sample(field, on_face), atol=1e-6
    )


@pytest.mark.parametrize("method", ["trilinear", "curl"])
def test_outside_zero_and_fallback(method):
    field = _vortex()
    grid = _grid(9)
    zero = flowjax.bake(field, grid, method=method, outside="zero")
    fall = flowjax.bake(field, grid, method=method, outside="fallback")
    clamp = flowjax.bake(field, grid, method=method)
    assert fall.fallback is field
    rng = np.random.default_rng(7)
    far = jnp.asarray(rng.uniform(-3.0, 3.0, (400, 3)), default_float())
    far = far[~grid.contains(far)]
    assert far.shape[0] > 100
    np.testing.assert_array_equal(flowjax.sample(zero, far), 0.0)
    np.testing.assert_array_equal(flowjax.sample(fall, far), flowjax.sample(field, far))
    x = _inside(64, seed=8)
    inside = flowjax.sample(clamp, x)
    assert float(jnp.min(jnp.linalg.norm(inside, axis=-1))) > 0
    # Inside, all three are the same lattice: equal to round-off (each is its own compiled
    # program, which may fuse and round the interpolation differently).
    np.testing.assert_allclose(flowjax.sample(zero, x), inside, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(flowjax.sample(fall, x), inside, rtol=1e-6, atol=1e-7)


def _periodic_field() -> flowjax.AbstractField:
    # Divergence-free and of period `UPPER - LOWER` along every axis.
    k = 2 * np.pi / (np.asarray(UPPER) - np.asarray(LOWER))
    return flowjax.GeneralizedUniform(
        [0.2, 0.0, -0.1],
        fx=lambda y, z, t: jnp.sin(k[1] * y) * jnp.cos(k[2] * z),
        fy=lambda x, z, t: jnp.cos(k[0] * x + k[2] * z),
        fz=lambda x, y, t: 0.5 * jnp.sin(k[0] * x),
    )


@pytest.mark.parametrize("method", ["trilinear", "curl"])
def test_outside_periodic_wraps(method):
    field = _periodic_field()
    grid = _grid(17)
    baked = flowjax.bake(field, grid, method=method, outside="periodic")
    period = np.asarray(UPPER) - np.asarray(LOWER)
    x = _inside(64, seed=9)
    base = flowjax.sample(baked, x)
    for shift in ([1, 0, 0], [0, -1, 0], [0, 0, 2], [-1, 1, -3]):
        moved = x + jnp.asarray(period * shift, x.dtype)
        np.testing.assert_allclose(flowjax.sample(baked, moved), base, atol=2e-4)
    # Far outside, the wrapped lattice follows the periodic field itself.
    far = x + jnp.asarray(period * [2, -1, 1], x.dtype)
    tol = 0.05 if method == "trilinear" else 0.01
    err = jnp.max(jnp.abs(flowjax.sample(baked, far) - flowjax.sample(field, far)))
    assert float(err) < tol


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(outside="wrap"), "outside"),
        (dict(outside="fallback"), "fallback"),
        (dict(outside="zero", fallback=flowjax.Uniform([1.0, 0.0, 0.0])), "fallback"),
        (dict(outside="fallback", fallback=lambda x, t: x), "fallback"),
    ],
)
def test_outside_rejects_bad_modes(kwargs, name, getkey):
    with pytest.raises(ValueError, match=name):
        _random_gridfield(getkey(), **kwargs)


# ---------------------------------------------------------------------------------------
# Gradients and tracing.


def _assert_leaf_grads_match_fd(field, points, num=12, seed=0):
    # `jax.grad` of a random projection of the velocities against central differences,
    # for `num` random entries of the flattened array leaves (the stored values and the
    # box corners); differencing all of them would cost a compilation per entry.
    params, static = eqx.partition(field, eqx.is_inexact_array)
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    assert flat.dtype == jnp.float64
    rng = np.random.default_rng(seed)
    cot = jnp.asarray(rng.normal(size=points.shape))
    loss = jax.jit(lambda p: jnp.sum(jax.vmap(eqx.combine(unravel(p), static))(points) * cot))
    grad = np.asarray(jax.grad(loss)(flat))
    # The 6 box-corner entries come first in the flattening order of a grid field.
    picks = np.concatenate([np.arange(6), rng.choice(np.arange(6, flat.size), num, False)])
    step = 1e-6
    for i in picks:
        e = jnp.zeros_like(flat).at[i].set(step)
        fd = (float(loss(flat + e)) - float(loss(flat - e))) / (2 * step)
        np.testing.assert_allclose(grad[i], fd, rtol=1e-6, atol=1e-7)
    # Only the stencils of the points carry gradient: most entries are exactly zero.
    assert 0 < np.count_nonzero(grad) < flat.size


def _assert_x_grad_matches_fd(field, points):
    c = jnp.array([0.3, -1.0, 0.5])
    fn = jax.jit(lambda q: jnp.dot(field(q), c))
    grad_fn = jax.jit(jax.grad(fn))
    for p in np.asarray(points):
        grad = grad_fn(jnp.asarray(p))
        fd = central_difference_gradient(lambda q: float(fn(jnp.asarray(q))), p)
        np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8)


def test_gridfield_gradients_match_finite_differences(x64, getkey):
    field = _random_gridfield(getkey())
    x = _inside(6, seed=10)
    _assert_leaf_grads_match_fd(field, x)
    _assert_x_grad_matches_fd(field, x[:3])


def test_gridfield_gradient_wrt_values_are_the_trilinear_weights(getkey):
    field = _random_gridfield(getkey())
    x = _inside(1, seed=11)[0]
    g = eqx.filter_jit(eqx.filter_grad(lambda f: f(x)[1]))(field).values
    # Only the y component's 8 cell nodes get weight, and the weights sum to 1.
    assert int(jnp.sum(g[..., 1] != 0)) == 8
    np.testing.assert_array_equal(g[..., 0], 0.0)
    np.testing.assert_allclose(jnp.sum(g), 1.0, rtol=1e-6)
    assert bool(jnp.all(g >= 0))


def test_curlgridfield_gradients_match_finite_differences(x64, getkey):
    grid = _grid((4, 5, 6))
    field = flowjax.CurlGridField(grid, jax.random.normal(getkey(), (6, 7, 8, 2)))
    x = _inside(6, seed=12)
    _assert_leaf_grads_match_fd(field, x)
    _assert_x_grad_matches_fd(field, x[:3])
    # Random coefficients: still divergence-free.
    _assert_divergence_free(field, x, rtol=DIV_RTOL[jnp.dtype("float64")])


def test_new_values_do_not_retrace(getkey):
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def step(field, x):
        return jax.vmap(lambda p: rk4_step(field, p, 0.0, 0.05))(x)

    x = _inside(16, seed=13)
    for _ in range(3):
        step(_random_gridfield(getkey()), x)
    shifted = _random_gridfield(getkey())
    shifted = eqx.tree_at(lambda f: f.grid.lower, shifted, shifted.grid.lower - 0.1)
    step(shifted, x)

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def evaluate(field, x):
        return jax.vmap(field)(x)

    grid = _grid((3, 4, 3))
    for _ in range(3):
        evaluate(flowjax.CurlGridField(grid, jax.random.normal(getkey(), (5, 6, 5, 2))), x)


def test_bake_inside_jit_is_differentiable():
    # d/du of the baked uniform flow is the identity, through sampling and quadrature.
    grid = _grid(5)
    x = _inside(4, seed=14)
    c = jnp.array([0.3, -1.0, 0.5])

    for method in ("trilinear", "curl"):

        def loss(u):
            baked = flowjax.bake(flowjax.Uniform(u), grid, method=method)
            return jnp.sum(jax.vmap(baked)(x) @ c)

        g = jax.jit(jax.grad(loss))(jnp.array([0.1, 0.2, 0.3]))
        np.testing.assert_allclose(g, 4 * c, rtol=1e-5)


# ---------------------------------------------------------------------------------------
# Use with the rest of flowjax, and bad input.


def test_baked_mean_plus_analytic_turbulence():
    # Gates (1994), section 4.6: the mean flow on the lattice, turbulence analytic on top.
    mean = _vortex() + flowjax.Uniform([0.1, -0.2, 0.3])
    eddy = flowjax.LineVortex([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 0.05, core_radius=0.1)
    baked = flowjax.bake(mean, _grid(9))
    total = baked + eddy
    assert isinstance(total, flowjax.Superposition)
    x = _inside(64, seed=15)
    np.testing.assert_allclose(
        flowjax.sample(total, x),
        flowjax.sample(baked, x) + flowjax.sample(eddy, x),
        rtol=1e-6,
        atol=1e-6,
    )
    step = eqx.filter_jit(jax.vmap(lambda f, p: rk4_step(f, p, 0.0, 1 / 30), (None, 0)))
    assert bool(jnp.all(jnp.isfinite(step(total, x))))


class _Broken(flowjax.AbstractField):
    def __call__(self, x, t=0.0):
        return jnp.where(x[0] > 0.5, jnp.nan, 1.0) * jnp.ones(3)


@pytest.mark.parametrize("method", ["trilinear", "curl"])
def test_bake_rejects_bad_input(method):
    grid = _grid(4)
    good = flowjax.Uniform([1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="`field`"):
        flowjax.bake(lambda x, t: x, grid, method=method)
    with pytest.raises(ValueError, match="`grid`"):
        flowjax.bake(good, (LOWER, UPPER, (4, 4, 4)), method=method)
    with pytest.raises(ValueError, match="`method`"):
        flowjax.bake(good, grid, method="cubic")
    with pytest.raises(ValueError, match="`outside`"):
        flowjax.bake(good, grid, method=method, outside="mirror")
    with pytest.raises(ValueError, match="`quadrature_order`"):
        flowjax.bake(good, grid, method=method, quadrature_order=0)
    with pytest.raises(ValueError, match="NaN or inf .* first at x"):
        flowjax.bake(_Broken(), grid, method=method)


def test_fields_reject_bad_values(getkey):
    grid = _grid((4, 5, 6))
    with pytest.raises(ValueError, match="`values`.*shape"):
        flowjax.GridField(grid, jnp.zeros((4, 5, 6)))
    with pytest.raises(ValueError, match="`values`.*shape"):
        flowjax.GridField(grid, jnp.zeros((6, 5, 4, 3)))
    with pytest.raises(ValueError, match="`potential`.*shape"):
        flowjax.CurlGridField(grid, jnp.zeros((4, 5, 6, 2)))
    with pytest.raises(ValueError, match="`grid`"):
        flowjax.GridField(None, jnp.zeros((4, 5, 6, 3)))
    bad = jnp.zeros((4, 5, 6, 3)).at[1, 2, 3, 0].set(jnp.nan)
    with pytest.raises(ValueError, match="`values` holds 1 NaN"):
        flowjax.GridField(grid, bad)
    # Built inside jit, the check travels with the traced values.
    build = eqx.filter_jit(lambda v, x: flowjax.GridField(grid, v)(x))
    x = _inside(1)[0]
    build(jnp.zeros((4, 5, 6, 3)), x)
    with pytest.raises(Exception, match="`values` holds NaN or inf"):
        build(bad, x)


def test_lattice_divergence_of_analytic_fields_and_bad_input():
    grid = _grid(9)
    report = flowjax.lattice_divergence(_vortex(), grid, num_points=512)
    assert float(report.relative_max) < DIV_RTOL[default_float()]
    assert float(report.gradient_rms) > 0
    assert "relative_rms=" in repr(report)
    with pytest.raises(ValueError, match="`grid`"):
        flowjax.lattice_divergence(_vortex())
    with pytest.raises(ValueError, match="`field`"):
        flowjax.lattice_divergence(lambda x, t: x, grid)
    with pytest.raises(ValueError, match="`num_points`"):
        flowjax.lattice_divergence(_vortex(), grid, num_points=0)
    # The two lattice representations of the same field, as the docs show them.
    tri = flowjax.lattice_divergence(flowjax.bake(_vortex(), grid))
    curl = flowjax.lattice_divergence(flowjax.bake(_vortex(), grid, method="curl"))
    assert float(tri.relative_rms) > 1e-2
    assert float(curl.relative_max) < 10 * DIV_RTOL[default_float()]
    assert math.isclose(float(tri.gradient_rms), float(report.gradient_rms), rel_tol=0.2)
