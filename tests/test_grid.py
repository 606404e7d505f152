"""The lattice-sampled mean flow (Gates 1994, sections 1.2.3 and 4.6): Grid, bake, GridField,
CurlGridField, lattice_divergence.

References are independent of the code under test: exact reproduction of polynomial fields,
random node values read back at the nodes, SciPy's `RegularGridInterpolator`, orders of
convergence under refinement, divergence by `jax.jacfwd` (tests/helpers.py), finite
differences and the definitions of the outside modes.

Nearly all of the cost is compiling, one program per field structure (the lattice's shape
is static), so the checks share a few: most lattices are `_grid(9)` (or 17 and 33 for
refinement), `sample` pads its points to a multiple of `PAD` (one program whatever the
number of points), the analytic test fields of one kind share a structure (their
coefficients are array leaves), and node values and points are made in NumPy.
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

from .helpers import DIV_RTOL, default_float, parametrize

LOWER, UPPER = [-1.0, -0.8, -1.2], [1.0, 1.2, 0.9]
# Points per compiled `sample` program (see `sample`).
PAD = 1024


def _grid(n, lower=LOWER, upper=UPPER) -> flowjax.Grid:
    shape = (n, n, n) if isinstance(n, int) else n
    return flowjax.Grid(lower, upper, shape)


def _inside(n: int, seed: int = 0, lower=LOWER, upper=UPPER) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(lower, upper, (n, 3)).astype(default_float())


def _nodes(shape, lower=LOWER, upper=UPPER) -> np.ndarray:
    # `Grid.points` in NumPy: the same two-sided blend of the corners in the same
    # precision, so the same nodes.
    f = np.dtype(default_float()).type
    s = [np.arange(n, dtype=f) / f(n - 1) for n in shape]
    axes = [(f(1) - si) * f(lo) + si * f(hi) for si, lo, hi in zip(s, lower, upper)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def sample(field, x, t=0.0) -> np.ndarray:
    """`flowjax.sample(field, x, t)` as NumPy. The points are padded (with copies of the
    first) to a multiple of `PAD`, so that every call for one field structure and dtype
    shares one compiled program whatever the number of points. (Host data goes to the
    device by `jax.device_put` throughout: `jnp.asarray` of it compiles a small program
    per shape and dtype.)"""
    x = np.asarray(x, default_float()).reshape(-1, 3)
    n = x.shape[0]
    padded = np.concatenate([x, np.broadcast_to(x[:1], (-n % PAD, 3))])
    return np.asarray(flowjax.sample(field, jax.device_put(padded), t))[:n]


def _vortex() -> flowjax.AbstractField:
    # Smooth (Lamb-Oseen core), with an axis along no lattice direction.
    return flowjax.LineVortex(
        [0.1, 0.2, -0.1], [0.3, 0.2, 1.0], 0.8, core_radius=0.5, core="lamb-oseen"
    )


class _Bilinear(eqx.Module):
    """`a u + b v + c u v`, with the coefficients as array leaves: every field built from
    these has one structure, so bakes and lookups of any coefficients share a program."""

    a: jax.Array = eqx.field(converter=jnp.asarray)
    b: jax.Array = eqx.field(converter=jnp.asarray)
    c: jax.Array = eqx.field(converter=jnp.asarray)

    def __call__(self, u, v, t):
        return self.a * u + self.b * v + self.c * u * v


def _affine(velocity=(0.3, -0.2, 0.5), scale=1.0, yz=0.7) -> flowjax.GeneralizedUniform:
    # Divergence-free whatever the coefficients (each component ignores its own
    # coordinate); the `y z` product is reproduced by trilinear interpolation as well.
    # `scale=0` is a uniform flow (of the same structure).
    return flowjax.GeneralizedUniform(
        list(velocity),
        fx=_Bilinear(0.5 * scale, -0.2 * scale, yz * scale),
        fy=_Bilinear(-0.4 * scale, 0.3 * scale, 0.0),
        fz=_Bilinear(0.6 * scale, 0.1 * scale, 0.0),
    )


def _affine_reference(field, x) -> np.ndarray:
    """An `_affine` field in NumPy: `(a + fx(y, z), b + fy(x, z), c + fz(x, y))`."""
    x = np.asarray(x, np.float64)
    out = np.broadcast_to(np.asarray(field.velocity, np.float64), x.shape).copy()
    for d, (f, (i, j)) in enumerate(zip((field.fx, field.fy, field.fz), ((1, 2), (0, 2), (0, 1)))):
        a, b, c = (float(v) for v in (f.a, f.b, f.c))
        out[:, d] += a * x[:, i] + b * x[:, j] + c * x[:, i] * x[:, j]
    return out


@eqx.filter_jit
def _per_point(field, x):
    # The per-point path (`__call__`), where `sample` takes the batched one.
    return jax.vmap(field)(x)


@eqx.filter_jit
def _relative_divergence(field, points):
    # Pointwise |tr J| / |J|_F with J by jax.jacfwd, as tests/helpers.py does, compiled
    # once per field structure (the field is an argument, not a constant of the program).
    def rel(x):
        j = jax.jacfwd(field)(x)
        return jnp.abs(jnp.trace(j)) / jnp.linalg.norm(j)

    return jax.vmap(rel)(points)


def _assert_divergence_free(field, points, rtol):
    r = np.asarray(_relative_divergence(field, jax.device_put(points)))
    assert np.all(np.isfinite(r)), r
    assert r.max() <= rtol, (r.max(), np.asarray(points[np.argmax(r)]))


def _rms_error(field, reference, points) -> float:
    diff = sample(field, points) - sample(reference, points)
    return float(np.sqrt(np.mean(np.sum(diff**2, axis=-1))))


# ---------------------------------------------------------------------------------------
# Grid.


def test_grid_nodes_and_index_conversions():
    grid = _grid((5, 4, 3))
    x = _inside(64)

    @eqx.filter_jit
    def conversions(grid, x):
        pts = grid.points()
        outside = jnp.asarray(UPPER, x.dtype) + 0.01
        index = grid.to_index(x)
        return (
            pts,
            grid.spacing,
            grid.to_index(pts),
            grid.to_world(index),
            grid.contains(x),
            grid.contains(outside),
        )

    # As NumPy: indexing the results eagerly would compile a small program per index.
    pts, spacing, node_index, back, inside, outside = (
        np.asarray(a) for a in conversions(grid, jax.device_put(x))
    )
    assert pts.shape == (5, 4, 3, 3)
    np.testing.assert_allclose(pts[0, 0, 0], LOWER)
    np.testing.assert_allclose(pts[-1, -1, -1], UPPER)
    np.testing.assert_allclose(spacing, (np.array(UPPER) - LOWER) / [4, 3, 2], rtol=1e-6)
    assert grid.num_nodes == 60
    # Node (i, j, k) has index coordinates (i, j, k).
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in (5, 4, 3)], indexing="ij"), -1)
    np.testing.assert_allclose(node_index, idx, atol=1e-5)
    np.testing.assert_allclose(back, x, atol=1e-6)
    assert bool(np.all(inside))
    assert not bool(outside)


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
    grid = _grid(9)
    x = _inside(64)
    # An affine flow with a `y z` term, and a uniform one.
    for field in (_affine(), _affine([0.3, -1.0, 2.0], scale=0.0)):
        baked = flowjax.bake(field, grid)
        assert isinstance(baked, flowjax.GridField)
        assert isinstance(baked, flowjax.AbstractField)
        want = _affine_reference(field, x)
        np.testing.assert_allclose(sample(baked, x), want, rtol=1e-5, atol=1e-5)


# The random lattices below are small (4 x 5 x 6 nodes): the round-off of the index
# coordinates, hence of the values read at the nodes, grows with the index.


def test_trilinear_interpolates_node_values_exactly():
    field = _random_gridfield(20, shape=(4, 5, 6))
    got = sample(field, _nodes(field.grid.shape)).reshape(field.values.shape)
    np.testing.assert_allclose(got, field.values, atol=2e-6)


def test_trilinear_matches_scipy():
    field = _random_gridfield(21, shape=(4, 5, 6))
    axes = [np.linspace(lo, hi, n) for lo, hi, n in zip(LOWER, UPPER, field.grid.shape)]
    ref = RegularGridInterpolator(axes, np.asarray(field.values, np.float64))
    x = _inside(64, seed=1)
    np.testing.assert_allclose(sample(field, x), ref(x.astype(np.float64)), rtol=1e-5, atol=1e-5)


def _orders(errors: list[float]) -> np.ndarray:
    # The lattices below halve the spacing each time.
    return np.log2(np.asarray(errors[:-1]) / np.asarray(errors[1:]))


# Slow: the orders under refinement; trilinear values are checked by default against
# SciPy and exactly on affine fields (test_trilinear_matches_scipy,
# test_trilinear_reproduces_affine_fields_exactly).
@pytest.mark.slow
def test_trilinear_error_is_second_order_and_divergence_first_order():
    # One vortex baked on three lattices (the finest error ~8e-3, far above float32
    # round-off): the interpolation error falls as h^2, and the divergence (not zero: a
    # trilinear interpolant of a divergence-free field is not divergence-free) as h.
    # The 9- and 17-node lattices are those of the tests below (their bakes and lookups
    # are compiled once); the orders here are 1.87 and 1.98, and 0.91 and 1.02 for the
    # divergence (a first-order interpolant would show ~1 and ~0).
    field = _vortex()
    x = _inside(500, seed=2)
    baked = [flowjax.bake(field, _grid(n)) for n in (5, 9, 17)]
    errors = [_rms_error(b, field, x) for b in baked]
    orders = _orders(errors)
    assert np.all((orders > 1.8) & (orders < 2.3)), (errors, orders)
    rel = [float(flowjax.lattice_divergence(b).relative_rms) for b in baked]
    orders = _orders(rel)
    # Far from round-off, and halving with the spacing.
    assert rel[-1] > 1e-3, rel
    assert np.all((orders > 0.8) & (orders < 1.3)), (rel, orders)


# ---------------------------------------------------------------------------------------
# CurlGridField.


# Random coefficients (any coefficients, so a baked vortex's too) are checked by default in
# test_curl_of_random_coefficients_is_divergence_free_and_differentiable, in float64 for the
# tighter tolerance (in the program of its gradient check). The baked vortex (float32 and
# float64) in the slow suite: its float32 bake and sample (the dtype kept) are also checked
# by test_curl_error_converges_and_beats_trilinear.
@pytest.mark.slow
@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_curl_is_divergence_free_to_round_off(request, precision):
    if precision == "float64":
        request.getfixturevalue("x64")
    precision = jnp.dtype(precision)
    x = _inside(64, seed=3)
    field = flowjax.bake(_vortex(), _grid(9), method="curl")
    assert isinstance(field, flowjax.CurlGridField)
    assert field.potential.dtype == precision
    assert sample(field, x).dtype == precision
    # Pointwise |div v| / |grad v| by jax.jacfwd (tests/helpers.py): a few ulps times the
    # lattice size, since each contraction sums differences of neighbouring coefficients
    # divided by h^2.
    _assert_divergence_free(field, x, rtol=10 * DIV_RTOL[precision])


# Slow: convergence under refinement; the curl lattice is checked by default on exact
# flows and for divergence (test_curl_reproduces_uniform_and_linear_flow,
# test_curl_of_random_coefficients_is_divergence_free_and_differentiable).
@pytest.mark.slow
def test_curl_error_converges_and_beats_trilinear():
    field = _vortex()
    x = _inside(64, seed=4)
    curl = [flowjax.bake(field, _grid(n), method="curl") for n in (9, 17)]
    assert all(isinstance(c, flowjax.CurlGridField) for c in curl)
    # In float32 (the default), the coefficients and samples keep the dtype.
    assert all(c.potential.dtype == jnp.float32 for c in curl)
    assert sample(curl[0], x).dtype == jnp.float32
    coarse, fine = (_rms_error(c, field, x) for c in curl)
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


def test_curl_reproduces_uniform_and_linear_flow():
    # A uniform flow has a linear potential, a linear flow (without the y z term) a
    # quadratic one: both are reproduced by the cubic quasi-interpolant.
    grid = _grid(9)
    x = np.concatenate([_inside(64, seed=5), _nodes(grid.shape).reshape(-1, 3)])
    for field in (_affine([0.3, -1.0, 2.0], scale=0.0), _affine(yz=0.0)):
        baked = flowjax.bake(field, grid, method="curl")
        want = _affine_reference(field, x)
        np.testing.assert_allclose(sample(baked, x), want, rtol=1e-5, atol=2e-5)


# ---------------------------------------------------------------------------------------
# Outside the box.


def _random_gridfield(seed, outside="clamp", fallback=None, shape=(9, 9, 9)):
    values = np.random.default_rng(seed).normal(size=(*shape, 3))
    values = jax.device_put(values.astype(default_float()))
    return flowjax.GridField(_grid(shape), values, outside=outside, fallback=fallback)


def test_outside_clamp_holds_edge_values():
    field = _random_gridfield(22, shape=(4, 5, 6))
    values = np.asarray(field.values)
    up = np.asarray(UPPER)
    # Beyond the +x face, at the (y, z) of a node: that face node's value.
    beyond = _nodes(field.grid.shape)[-1, 2, 3].copy()
    beyond[0] += 0.7
    # Beyond the -y face in general: the value at the nearest point of the box.
    x = _inside(64, seed=6)
    moved, on_face = x.copy(), x.copy()
    moved[:, 1] = LOWER[1] - 2.0
    on_face[:, 1] = LOWER[1]
    corners = np.stack([up + 5.0, np.asarray(LOWER) - 0.3, beyond]).astype(x.dtype)
    at = np.asarray(_per_point(field, jax.device_put(corners)))
    np.testing.assert_allclose(at[0], values[-1, -1, -1], atol=1e-6)
    np.testing.assert_allclose(at[1], values[0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(at[2], values[-1, 2, 3], atol=1e-6)
    got = sample(field, np.concatenate([moved, on_face]))
    np.testing.assert_allclose(got[:64], got[64:], atol=1e-6)


def _periodic_field() -> flowjax.AbstractField:
    # Divergence-free and of period `UPPER - LOWER` along every axis.
    k = 2 * np.pi / (np.asarray(UPPER) - np.asarray(LOWER))
    return flowjax.GeneralizedUniform(
        [0.2, 0.0, -0.1],
        fx=lambda y, z, t: jnp.sin(k[1] * y) * jnp.cos(k[2] * z),
        fy=lambda x, z, t: jnp.cos(k[0] * x + k[2] * z),
        fz=lambda x, y, t: 0.5 * jnp.sin(k[0] * x),
    )


def _periodic_reference(x) -> np.ndarray:
    # `_periodic_field` in NumPy.
    k = 2 * np.pi / (np.asarray(UPPER) - np.asarray(LOWER))
    x, y, z = np.asarray(x, np.float64).T
    return np.stack(
        [
            0.2 + np.sin(k[1] * y) * np.cos(k[2] * z),
            np.cos(k[0] * x + k[2] * z),
            -0.1 + 0.5 * np.sin(k[0] * x),
        ],
        -1,
    )


# Every mode with each method: trilinear zero and periodic and curl fallback by default
# (each method and each mode once), the rest in the slow suite.
@parametrize(
    "method, outside",
    [(m, o) for m in ("trilinear", "curl") for o in ("zero", "fallback", "periodic")],
    default=[("trilinear", "zero"), ("trilinear", "periodic"), ("curl", "fallback")],
)
def test_outside_modes(method, outside):
    if outside == "periodic":
        _check_periodic(method)
        return
    field = _vortex()
    grid = _grid(9)
    baked = flowjax.bake(field, grid, method=method, outside=outside)
    clamp = flowjax.bake(field, grid, method=method)
    if outside == "fallback":
        assert baked.fallback is field
    rng = np.random.default_rng(7)
    far = rng.uniform(-3.0, 3.0, (400, 3))
    far = far[~np.all((far >= LOWER) & (far <= UPPER), axis=-1)]
    assert far.shape[0] > 100
    x = _inside(64, seed=8)
    got = sample(baked, np.concatenate([far, x]))
    if outside == "zero":
        np.testing.assert_array_equal(got[: len(far)], 0.0)
    else:
        np.testing.assert_array_equal(got[: len(far)], sample(field, far))
    inside = sample(clamp, x)
    assert float(np.min(np.linalg.norm(inside, axis=-1))) > 0
    # Inside, every mode is the same lattice: equal to round-off (each is its own
    # compiled program, which may fuse and round the interpolation differently).
    np.testing.assert_allclose(got[len(far) :], inside, rtol=1e-6, atol=1e-7)


def _check_periodic(method):
    field = _periodic_field()
    grid = _grid(17)
    baked = flowjax.bake(field, grid, method=method, outside="periodic")
    period = np.asarray(UPPER) - np.asarray(LOWER)
    x = _inside(64, seed=9)
    shifts = ([0, 0, 0], [1, 0, 0], [0, -1, 0], [0, 0, 2], [-1, 1, -3], [2, -1, 1])
    moved = np.concatenate([x + (period * s).astype(x.dtype) for s in shifts])
    got = sample(baked, moved).reshape(len(shifts), *x.shape)
    for shifted in got[1:-1]:
        np.testing.assert_allclose(shifted, got[0], atol=2e-4)
    # Far outside, the wrapped lattice follows the periodic field itself.
    far = moved[-x.shape[0] :]
    tol = 0.05 if method == "trilinear" else 0.01
    assert float(np.max(np.abs(got[-1] - _periodic_reference(far)))) < tol


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(outside="wrap"), "outside"),
        (dict(outside="fallback"), "fallback"),
        (dict(outside="zero", fallback=flowjax.Uniform([1.0, 0.0, 0.0])), "fallback"),
        (dict(outside="fallback", fallback=lambda x, t: x), "fallback"),
    ],
)
def test_outside_rejects_bad_modes(kwargs, name):
    with pytest.raises(ValueError, match=name):
        _random_gridfield(23, **kwargs)


# ---------------------------------------------------------------------------------------
# Gradients and tracing.


@eqx.filter_jit
def _grads_and_differences(field, x, cot, ps, xs, div_points):
    # The gradient, the losses the differences are taken of and, at `div_points` (or
    # None), the relative divergence: one program per field structure.
    params, static = eqx.partition(field, eqx.is_inexact_array)
    _, unravel = jax.flatten_util.ravel_pytree(params)

    def loss(p, x):
        return jnp.sum(jax.vmap(eqx.combine(unravel(p), static))(x) * cot)

    flat = jax.flatten_util.ravel_pytree(params)[0]
    grads = jax.grad(loss, argnums=(0, 1))(flat, x)
    div = None if div_points is None else _relative_divergence.__wrapped__(field, div_points)
    return grads, jax.vmap(loss)(ps, xs), div


def _assert_grads_match_fd(field, points, num=12, seed=0, div_points=None):
    # `jax.grad` of a random projection of the velocities, with respect to `num` random
    # entries of the flattened array leaves (the stored values and the box corners) and
    # to the points, against central differences; differencing every entry would be as
    # many evaluations, so a few are picked, and all differences run as one batch, in the
    # gradient's program. Returns the relative divergence at `div_points`, if given.
    leaves = jax.tree_util.tree_leaves(eqx.filter(field, eqx.is_inexact_array))
    assert all(leaf.dtype == jnp.float64 for leaf in leaves)
    # The flattening of `ravel_pytree`, in NumPy (eagerly it compiles a program per leaf).
    flat = np.concatenate([np.ravel(np.asarray(leaf)) for leaf in leaves])
    rng = np.random.default_rng(seed)
    cot = rng.normal(size=points.shape)
    x = np.asarray(points, np.float64)
    # The 6 box-corner entries come first in the flattening order of a grid field.
    picks = np.concatenate([np.arange(6), rng.choice(np.arange(6, flat.size), num, False)])
    step = 1e-6
    dp = np.zeros((len(picks), flat.size))
    dp[np.arange(len(picks)), picks] = step
    # The points: each coordinate moved by `step * max(1, |x|)`.
    coords = np.arange(x.size)
    hx = step * np.maximum(1.0, np.abs(x.reshape(-1)))
    dx = np.zeros((x.size, x.size))
    dx[coords, coords] = hx
    dx = dx.reshape(-1, *x.shape)
    ps = np.concatenate([flat + dp, flat - dp, np.broadcast_to(flat, (2 * x.size, flat.size))])
    xs = np.concatenate([np.broadcast_to(x, (2 * len(picks), *x.shape)), x + dx, x - dx])
    (grad, grad_x), losses, div = _grads_and_differences(
        field, *jax.device_put((x, cot, ps, xs)), div_points
    )
    grad, grad_x = np.asarray(grad), np.asarray(grad_x)
    up, down, up_x, down_x = np.split(
        np.asarray(losses), np.cumsum([len(picks), len(picks), x.size])
    )
    np.testing.assert_allclose(grad[picks], (up - down) / (2 * step), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(grad_x.reshape(-1), (up_x - down_x) / (2 * hx), rtol=1e-6, atol=1e-8)
    # Only the stencils of the points carry gradient: most entries are exactly zero.
    assert 0 < np.count_nonzero(grad) < flat.size
    return div


def test_gridfield_gradients_match_finite_differences(x64):
    # A small lattice: a good share of the picked entries are in the points' stencils.
    field = _random_gridfield(24, shape=(4, 5, 6))
    _assert_grads_match_fd(field, _inside(6, seed=10))


def test_gridfield_gradient_wrt_values_are_the_trilinear_weights():
    field = _random_gridfield(25)
    x = jax.device_put(_inside(1, seed=11)[0])
    g = np.asarray(eqx.filter_jit(eqx.filter_grad(lambda f: f(x)[1]))(field).values)
    # Only the y component's 8 cell nodes get weight, and the weights sum to 1.
    assert int(np.sum(g[..., 1] != 0)) == 8
    np.testing.assert_array_equal(g[..., 0], 0.0)
    np.testing.assert_allclose(np.sum(g), 1.0, rtol=1e-6)
    assert bool(np.all(g >= 0))


def test_curl_of_random_coefficients_is_divergence_free_and_differentiable(x64):
    # Any coefficients (so a baked vortex's too), in float64 for the tighter tolerance:
    # divergence-free to round-off, |div v| / |grad v| by jax.jacfwd (tests/helpers.py),
    # and gradients against finite differences, from one program. (The baked vortex's
    # divergence, in both precisions, is test_curl_is_divergence_free_to_round_off.)
    grid = _grid((4, 5, 6))
    potential = np.random.default_rng(26).normal(size=(6, 7, 8, 2))
    field = flowjax.CurlGridField(grid, jax.device_put(potential))
    assert field.potential.dtype == jnp.float64
    x = _inside(64, seed=3)
    r = np.asarray(_assert_grads_match_fd(field, _inside(6, seed=12), div_points=x))
    assert np.all(np.isfinite(r)), r
    assert r.max() <= DIV_RTOL[jnp.dtype("float64")], (r.max(), x[np.argmax(r)])


def test_new_values_do_not_retrace():
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def step(field, x):
        return jax.vmap(lambda p: rk4_step(field, p, 0.0, 0.05))(x)

    # Traced and lowered, not compiled: a second trace is what would fail.
    x = jax.device_put(_inside(16, seed=13))
    for seed in range(3):
        step.lower(_random_gridfield(seed), x)
    shifted = _random_gridfield(3)
    # (The shift in NumPy: an eager subtraction compiles a program.)
    lower = jax.device_put(np.asarray(shifted.grid.lower) - np.float32(0.1))
    shifted = eqx.tree_at(lambda f: f.grid.lower, shifted, lower)
    step.lower(shifted, x)

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def evaluate(field, x):
        return jax.vmap(field)(x)

    grid = _grid((3, 4, 3))
    rng = np.random.default_rng(27)
    for _ in range(3):
        potential = jax.device_put(rng.normal(size=(5, 6, 5, 2)).astype(np.float32))
        evaluate.lower(flowjax.CurlGridField(grid, potential), x)


# Slow: `bake` traced inside a user's `jit` and differentiated; the lattice's gradients
# with respect to its values and points are checked by default
# (test_gridfield_gradient_wrt_values_are_the_trilinear_weights,
# test_gridfield_gradients_match_finite_differences).
@pytest.mark.slow
def test_bake_inside_jit_is_differentiable():
    # d/du of the baked uniform flow is the identity, through sampling and quadrature.
    grid = _grid(5)
    x = jax.device_put(_inside(4, seed=14))
    # (Host data by `jax.device_put`: `jnp.array` compiles a small program per shape.)
    c = jax.device_put(np.array([0.3, -1.0, 0.5], np.float32))

    def loss(u, method):
        baked = flowjax.bake(flowjax.Uniform(u), grid, method=method)
        return jnp.sum(jax.vmap(baked)(x) @ c)

    # Both methods' gradients in one compiled program.
    grads = jax.jit(lambda u: [jax.grad(loss)(u, m) for m in ("trilinear", "curl")])
    for g in grads(jax.device_put(np.array([0.1, 0.2, 0.3], np.float32))):
        np.testing.assert_allclose(g, 4 * np.asarray(c), rtol=1e-5)


# ---------------------------------------------------------------------------------------
# Use with the rest of flowjax, and bad input.


# Slow: a baked field in a sum; sums of any fields are checked by default
# (test_algebra_and_errors.py), and the bake itself above.
@pytest.mark.slow
def test_baked_mean_plus_analytic_turbulence():
    # Gates (1994), section 4.6: the mean flow on the lattice, turbulence analytic on top
    # (the mean flow is the vortex of the checks above: its bake is compiled once).
    eddy = flowjax.LineVortex([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 0.05, core_radius=0.1)
    baked = flowjax.bake(_vortex(), _grid(9))
    total = baked + eddy
    assert isinstance(total, flowjax.Superposition)
    x = jax.device_put(_inside(64, seed=15))

    @eqx.filter_jit
    def run(total, baked, eddy, x):
        # The sum and its parts, and a Runge-Kutta step through the sum, as one program.
        step = jax.vmap(lambda p: rk4_step(total, p, 0.0, 1 / 30))(x)
        return [flowjax.sample(f, x) for f in (total, baked, eddy)], step

    (v_total, v_baked, v_eddy), step = run(total, baked, eddy, x)
    v_total, v_baked, v_eddy = (np.asarray(v) for v in (v_total, v_baked, v_eddy))
    np.testing.assert_allclose(v_total, v_baked + v_eddy, rtol=1e-6, atol=1e-6)
    assert bool(np.all(np.isfinite(step)))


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
    # A field that is NaN everywhere (of the structure of test_trilinear_reproduces_affine_
    # fields_exactly and test_curl_reproduces_uniform_and_linear_flow, so the bake is
    # compiled once): the first bad sample is named.
    broken = eqx.tree_at(lambda f: f.fx.a, _affine(), jnp.asarray(np.nan))
    with pytest.raises(ValueError, match="NaN or inf .* first at x") as info:
        flowjax.bake(broken, _grid(9), method=method)
    if method == "trilinear":  # every node is bad: the first is the lower corner
        assert "at 729 of 729 lattice nodes" in str(info.value)
        assert f"x = {np.asarray(LOWER, np.float32).tolist()}" in str(info.value)


def test_fields_reject_bad_values():
    grid = _grid((4, 5, 6))
    with pytest.raises(ValueError, match="`values`.*shape"):
        flowjax.GridField(grid, np.zeros((4, 5, 6), np.float32))
    with pytest.raises(ValueError, match="`values`.*shape"):
        flowjax.GridField(grid, np.zeros((6, 5, 4, 3), np.float32))
    with pytest.raises(ValueError, match="`potential`.*shape"):
        flowjax.CurlGridField(grid, np.zeros((4, 5, 6, 2), np.float32))
    with pytest.raises(ValueError, match="`grid`"):
        flowjax.GridField(None, np.zeros((4, 5, 6, 3), np.float32))
    good = np.zeros((4, 5, 6, 3), np.float32)
    bad = good.copy()
    bad[1, 2, 3, 0] = np.nan
    with pytest.raises(ValueError, match="`values` holds 1 NaN"):
        flowjax.GridField(grid, jax.device_put(bad))
    # Built inside jit, the check travels with the traced values.
    build = eqx.filter_jit(lambda v, x: flowjax.GridField(grid, v)(x))
    x = jax.device_put(_inside(1)[0])
    build(jax.device_put(good), x)
    with pytest.raises(Exception, match="`values` holds NaN or inf"):
        build(jax.device_put(bad), x)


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
