"""Stored runs as fields: `flowjax.SimulatedField`, its files and its place in the algebra.

References are independent of the interpolation code: analytic fields sampled onto the
lattice (affine fields, Taylor-Green, ABC flow), discrete divergences computed with NumPy
from the stored faces, the exact paths of uniform and rigid rotation, and the weights of
`flowjax.Keyframes` evaluated on their own.

Nearly all of the cost is compiling, so each field is evaluated by one compiled program
(every time and point at once; values and divergences together where both are checked),
and data is made in NumPy.
"""

import functools
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flowjax

from .helpers import FAST_COMPILE, parametrize

# -- host data on the device -----------------------------------------------------------------


def device(a, dtype=None):
    """A host array (or list, or number) as a device array of its float dtype (or `dtype`),
    by `jax.device_put`: `jnp.asarray` of host data compiles a small program per shape and
    dtype, which the records and points below would pay dozens of times."""
    a = np.asarray(a)
    if dtype is None and not np.issubdtype(a.dtype, np.floating):
        dtype = float
    return jax.device_put(a if dtype is None else a.astype(dtype))


def staggered(lower, upper, times, faces, **options):
    """`SimulatedField.from_staggered` of host arrays, moved to the device first."""
    args = (device(lower), device(upper), device(times), tuple(device(f) for f in faces))
    return flowjax.SimulatedField.from_staggered(*args, **options)


# -- building records from analytic fields (NumPy only) ---------------------------------------


def face_points(lower, upper, cells, d):
    """World positions of the faces normal to axis `d`: shape `(*cells with d + 1, dim)`."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    h = (upper - lower) / np.asarray(cells)
    axes = []
    for a, n in enumerate(cells):
        if a == d:
            axes.append(lower[a] + h[a] * np.arange(n + 1))
        else:
            axes.append(lower[a] + h[a] * (np.arange(n) + 0.5))
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def mac_record(fn, lower, upper, cells, times):
    """Point samples of `fn(points, t) -> velocity` at the face centres, one array per axis."""
    faces = []
    for d in range(len(cells)):
        pts = face_points(lower, upper, cells, d)
        faces.append(np.stack([fn(pts, t)[..., d] for t in times]))
    return tuple(faces)


def discrete_divergence(faces, h):
    """`sum_d (u_d[i + e_d] - u_d[i]) / h_d` per cell, shape `(frames, *cells)`."""
    return sum(np.diff(f, axis=1 + d) / h[d] for d, f in enumerate(faces))


def random_points(rng, lower, upper, n):
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    p = lower + (upper - lower) * rng.uniform(size=(n, lower.shape[0]))
    if p.shape[1] == 2:
        p = np.concatenate([p, rng.uniform(-3.0, 3.0, size=(n, 1))], axis=1)
    return p


# Each test compiles a few evaluators and runs them once or twice, so compile time is
# nearly all their cost (see tests/helpers.py).
@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _divergences(field, points, t):
    return jax.vmap(lambda x: flowjax.divergence(field, x, t))(points)


def divergences(field, points, t):
    """`div v` at `points` by autodiff (`t` passed as an array: one compile for all times)."""
    pts = device(points, jnp.result_type(float))
    return _divergences(field, pts, device(t, pts.dtype))


@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _values(field, points, ts):
    return jax.vmap(lambda t: jax.vmap(lambda x: field(x, t))(points))(ts)


def values(field, points, ts):
    """The field at `points` (shape `(n, 3)`) for each time of `ts`: shape `(len(ts), n, 3)`.

    The times are padded (with copies of the last) to a multiple of 32, so that one field
    evaluated at a few different numbers of times shares one compiled program."""
    pts = device(points, jnp.result_type(float))
    ts = np.atleast_1d(np.asarray(ts, float))
    padded = np.concatenate([ts, np.full(-len(ts) % 32, ts[-1])])
    return np.asarray(_values(field, pts, device(padded, pts.dtype)))[: len(ts)]


@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _values_and_divergences(field, points, ts):
    def one(x, t):
        # The Jacobian by forward mode, the value from the same pass (and one trace of
        # the field).
        def f(y):
            v = field(y, t)
            return v, v

        jac, v = jax.jacfwd(f, has_aux=True)(x)
        return v, jnp.trace(jac)

    return jax.vmap(lambda t: jax.vmap(lambda x: one(x, t))(points))(ts)


def values_and_divergences(field, points, ts):
    """The field and `div v` (by autodiff) at `points` for each time of `ts`, as one
    compiled program: shapes `(len(ts), n, 3)` and `(len(ts), n)`."""
    pts = device(points, jnp.result_type(float))
    v, div = _values_and_divergences(field, pts, device(ts, pts.dtype))
    return np.asarray(v), np.asarray(div)


def curl_record(potential, lower, upper, cells, times):
    """Faces holding the discrete curl of an analytic vector potential sampled on the cell
    edges: the discrete divergence is zero to round-off, and the faces approximate
    `curl potential` to O(h^2)."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    h = (upper - lower) / np.asarray(cells)

    def edges(d):
        # Edges along axis d: cell centres along d, nodes along the others.
        axes = [
            lower[a] + h[a] * (np.arange(n) + 0.5 if a == d else np.arange(n + 1))
            for a, n in enumerate(cells)
        ]
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1)

    faces = ([], [], [])
    for t in times:
        ax, ay, az = (potential(edges(d), t)[..., d] for d in range(3))
        faces[0].append(np.diff(az, axis=1) / h[1] - np.diff(ay, axis=2) / h[2])
        faces[1].append(np.diff(ax, axis=2) / h[2] - np.diff(az, axis=0) / h[0])
        faces[2].append(np.diff(ay, axis=0) / h[0] - np.diff(ax, axis=1) / h[1])
    return tuple(np.stack(f) for f in faces)


def smooth_potential(p, t):
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    a = np.stack([np.sin(y) * np.sin(z), np.sin(z) * np.cos(x), np.cos(x) * np.sin(y)], -1)
    return a * (1.0 + 0.5 * t)


def affine(A, b, c=None):
    """`v(x, t) = b + A x (+ t c)` on points of shape `(..., dim)`."""

    def fn(p, t):
        v = b + p @ np.asarray(A).T
        return v if c is None else v + t * np.asarray(c)

    return fn


A2 = np.array([[0.3, -1.2], [0.7, -0.3]])  # trace 0
A3 = np.array([[0.4, -1.0, 0.2], [0.5, 0.1, -0.7], [0.3, 0.9, -0.5]])  # trace 0


# -- interpolation in space ------------------------------------------------------------------


# A covering subset by default, of two records: every dimension, method and time
# interpolation; the rest in the slow suite.
@parametrize(
    "dim, method, time_interpolation",
    [
        (2, "linear", "cubic"),
        (2, "curl", "linear"),
        (3, "linear", "linear"),
        (3, "curl", "cubic"),
        (3, "curl", "linear"),
    ],
    default=[(2, "linear", "cubic"), (3, "curl", "linear")],
)
def test_affine_fields_are_exact(x64, dim, method, time_interpolation):
    # An affine, divergence-free field, changing linearly in time, is reproduced exactly
    # everywhere in the box (the half cells at the walls included), at any time.
    rng = np.random.default_rng(0)
    A = A2 if dim == 2 else A3
    b, c = rng.normal(size=dim), rng.normal(size=dim)
    lower, upper = -np.ones(dim), np.linspace(1.0, 2.0, dim)
    cells = (5, 4, 3)[:dim]
    times = np.array([0.0, 0.4, 1.0, 1.7])
    fn = affine(A, b, c)
    field = staggered(
        lower,
        upper,
        times,
        mac_record(fn, lower, upper, cells, times),
        method=method,
        time_interpolation=time_interpolation,
    )
    pts = random_points(rng, lower, upper, 64)
    corner = np.concatenate([upper, [0.0]])[:3]
    pts = np.concatenate([pts, corner[None], np.zeros((1, 3))])
    ts = (0.0, 0.25, 1.0, 1.3, 1.7)
    for got, t in zip(values(field, pts, ts), ts):
        np.testing.assert_allclose(got[:, :dim], fn(pts[:, :dim], t), atol=1e-11)
        np.testing.assert_array_equal(got[:, dim:], 0.0)


def test_node_records_are_trilinear(x64):
    # A node record is trilinear: exact for products of per-axis affine functions.
    grid = flowjax.Grid([-1.0, 0.0, 0.5], [1.0, 2.0, 1.5], (4, 5, 3))
    axes = [
        np.linspace(lo, hi, n) for lo, hi, n in zip([-1.0, 0.0, 0.5], [1.0, 2.0, 1.5], (4, 5, 3))
    ]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    times = np.array([0.0, 1.0])

    def fn(p, t):
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        return np.stack([x * y * z + t, 1.0 - x * z, y + 2 * t * x], -1)

    vel = np.stack([fn(g, t) for t in times])
    field = flowjax.SimulatedField.from_nodes(grid, device(times), device(vel))
    pts = random_points(np.random.default_rng(1), grid.lower, grid.upper, 64)
    ts = (0.0, 0.3, 1.0)
    for got, t in zip(values(field, pts, ts), ts):
        np.testing.assert_allclose(got, fn(pts, t), atol=1e-12)


def taylor_green_2d(p, t):
    x, y = p[..., 0], p[..., 1]
    return np.stack([np.sin(x) * np.cos(y), -np.cos(x) * np.sin(y)], -1)


def abc_flow(p, t):
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    a, b, c = 1.0, 0.7, 0.4
    return np.stack(
        [
            a * np.sin(z) + c * np.cos(y),
            b * np.sin(x) + a * np.cos(z),
            c * np.sin(y) + b * np.cos(x),
        ],
        -1,
    )


# The 2D linear interpolant by default, the other three cases in the slow suite (the curl
# interpolant is checked by default in 3-D, test_curl_is_divergence_free_in_3d, and on
# exact flows, tests/test_grid.py's test_curl_reproduces_uniform_and_linear_flow). The
# outside modes are incidental here (the points are inside the box); clamping is checked
# by test_outside_modes_and_finite_gradients.
@parametrize(
    "dim, method, outside",
    [
        (2, "linear", "periodic"),
        (2, "curl", "periodic"),
        (3, "linear", "clamp"),
        (3, "curl", "zero"),
    ],
    default=[(2, "linear", "periodic")],
)
def test_second_order_under_refinement(x64, dim, method, outside):
    # Steady analytic fields sampled at the face centres: the error at random points of
    # the box falls as h^2. The 2D flow drifts, which a periodic stream function cannot
    # hold: the curl interpolant carries each frame's mean velocity apart.
    fn = (lambda p, t: taylor_green_2d(p, t) + np.array([0.3, -0.2])) if dim == 2 else abc_flow
    L = 2 * np.pi if dim == 2 else 2.0
    lower, upper = np.zeros(dim), np.full(dim, L)
    pts = random_points(np.random.default_rng(2), lower, upper, 400)
    errors = []
    sizes = (16, 32) if dim == 2 else (6, 12)
    for n in sizes:
        cells = (n,) * dim
        field = staggered(
            lower,
            upper,
            [0.0],
            mac_record(fn, lower, upper, cells, [0.0]),
            method=method,
            outside=outside,
        )
        got = values(field, pts, [0.0])[0, :, :dim]
        errors.append(np.max(np.abs(got - fn(pts[:, :dim], 0.0))))
    if outside == "periodic":  # continuous across the period
        shifted = pts + np.concatenate([[L, -2 * L], [1.0]])
        np.testing.assert_allclose(
            values(field, shifted, [0.0]), values(field, pts, [0.0]), atol=1e-9
        )
    orders = np.log2(np.asarray(errors[:-1]) / np.asarray(errors[1:]))
    assert np.all(orders > 1.8), (errors, orders)


# -- divergence ------------------------------------------------------------------------------


# 3D by default (every axis); the 2D record in the slow suite (its divergence at a cell
# centre is checked against the discrete one, zero there, by
# test_divergence_free_record_is_order_h_between_centres).
@parametrize("dim", [2, 3], default=[3])
def test_divergence_at_cell_centres_is_the_discrete_divergence(x64, dim):
    # Any record (random faces, not divergence-free): the autodiff divergence of the MAC
    # interpolant at each cell centre equals the cell's discrete divergence.
    rng = np.random.default_rng(3)
    cells = (5, 4, 3)[:dim]
    lower, upper = np.zeros(dim), np.array([1.0, 0.8, 0.6])[:dim]
    h = (upper - lower) / np.asarray(cells)
    faces = tuple(
        rng.normal(size=(2, *(n + 1 if a == d else n for a, n in enumerate(cells))))
        for d in range(dim)
    )
    field = staggered(lower, upper, [0.0, 1.0], faces)
    axes = [lower[a] + h[a] * (np.arange(n) + 0.5) for a, n in enumerate(cells)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, dim)
    if dim == 2:
        centres = np.concatenate([centres, np.full((centres.shape[0], 1), 0.3)], axis=1)
    want = discrete_divergence(faces, h)
    for k, t in enumerate((0.0, 1.0)):
        got = np.asarray(divergences(field, centres, t))
        np.testing.assert_allclose(got, want[k].reshape(-1), atol=1e-10)
    # Half way between the two frames the divergence is the average of theirs.
    got = np.asarray(divergences(field, centres, 0.5))
    np.testing.assert_allclose(got, want.mean(axis=0).reshape(-1), atol=1e-10)


def stream_record(n):
    # The Taylor-Green stream function psi = sin x sin y sampled at the nodes; the faces
    # hold its exact fluxes, so the discrete divergence is zero to round-off.
    L = 2 * np.pi
    xs = np.linspace(0.0, L, n + 1)
    psi = np.sin(xs)[:, None] * np.sin(2 * xs)[None, :] / 2.0
    h = L / n
    u = np.diff(psi, axis=1)[None] / h
    v = -np.diff(psi, axis=0)[None] / h
    return (u, v), h


def test_divergence_free_record_is_order_h_between_centres(x64):
    # Discrete divergence zero: the linear interpolant's divergence is zero at cell
    # centres but O(h) in between (it halves with h); the curl interpolant's is round-off.
    L = 2 * np.pi
    pts = random_points(np.random.default_rng(4), [0, 0], [L, L], 500)
    worst = []
    for n in (16, 32):
        faces, h = stream_record(n)
        assert np.max(np.abs(discrete_divergence(faces, (h, h)))) < 1e-12
        linear = staggered([0, 0], [L, L], [0.0], faces)
        # The random points and, last, a cell centre, in one evaluation.
        centre = np.asarray([[(3 + 0.5) * h, (7 + 0.5) * h, 0.0]])
        div = np.asarray(divergences(linear, np.concatenate([pts, centre]), 0.0))
        worst.append(np.max(np.abs(div[:-1])))
        assert abs(div[-1]) < 1e-12
    curl = staggered([0, 0], [L, L], [0.0], faces, method="curl")
    assert np.max(np.abs(np.asarray(divergences(curl, pts, 0.0)))) < 1e-11
    ratio = worst[0] / worst[1]
    assert 0.1 < worst[0] < 1.0 and 1.6 < ratio < 2.5, worst


def test_curl_is_divergence_free_in_3d(x64):
    # Any 3D record that is discretely divergence-free (the discrete curl of random edge
    # potentials): the curl interpolant is divergence-free to round-off and matches the
    # faces' discrete structure well enough to stay close to the linear interpolant.
    rng = np.random.default_rng(5)
    n = (5, 4, 6)
    ax = rng.normal(size=(n[0], n[1] + 1, n[2] + 1))
    ay = rng.normal(size=(n[0] + 1, n[1], n[2] + 1))
    az = rng.normal(size=(n[0] + 1, n[1] + 1, n[2]))
    h = np.array([0.2, 0.25, 0.15])
    u = np.diff(az, axis=1) / h[1] - np.diff(ay, axis=2) / h[2]
    v = np.diff(ax, axis=2) / h[2] - np.diff(az, axis=0) / h[0]
    w = np.diff(ay, axis=0) / h[0] - np.diff(ax, axis=1) / h[1]
    faces = (u[None], v[None], w[None])
    assert np.max(np.abs(discrete_divergence(faces, h))) < 1e-10
    upper = h * np.asarray(n)
    field = staggered(np.zeros(3), upper, [0.0], faces, method="curl")
    pts = random_points(rng, np.zeros(3), upper, 300)
    v, div = values_and_divergences(field, pts, [0.0])
    scale = np.max(np.abs(v)) / h.min()
    assert np.max(np.abs(div)) < 1e-11 * scale


# -- interpolation in time -------------------------------------------------------------------


def mac_bilinear(faces, lower, upper, cells, x):
    """The linear MAC interpolant of the first frame of a 2D record at an interior point
    `x` (at least half a cell from the walls), in NumPy: each component bilinear between
    its four nearest faces."""
    h = (np.asarray(upper, float) - np.asarray(lower, float)) / np.asarray(cells)
    out = []
    for d, f in enumerate(faces):
        # Faces normal to `d` sit at nodes along `d` and at cell centres along the other.
        u = (np.asarray(x) - lower) / h - np.where(np.arange(2) == d, 0.0, 0.5)
        i = np.floor(u).astype(int)
        s = u - i
        g = np.asarray(f[0], np.float64)
        out.append(
            (1 - s[0]) * (1 - s[1]) * g[i[0], i[1]]
            + s[0] * (1 - s[1]) * g[i[0] + 1, i[1]]
            + (1 - s[0]) * s[1] * g[i[0], i[1] + 1]
            + s[0] * s[1] * g[i[0] + 1, i[1] + 1]
        )
    return np.asarray(out)


def test_time_interpolation(x64):
    # One cell pattern scaled by a function of time q(t): the field at any point is
    # q(t) times the steady field, with q interpolated between the frames. (The lattice,
    # frame count and point of test_cubic_time_is_third_order: the same two compiled
    # programs, one per interpolation.)
    lower, upper, cells = np.zeros(2), np.ones(2), (2, 2)
    rng = np.random.default_rng(6)
    base = tuple(
        rng.normal(size=(1, *(n + 1 if a == d else n for a, n in enumerate(cells))))
        for d in range(2)
    )
    times = np.arange(13.0)
    q = (times - 1.5) ** 2  # quadratic in time
    faces = tuple(b * q[:, None, None] for b in base)
    x = np.asarray([[0.37, 0.61, 0.0]])
    steady = np.append(mac_bilinear(base, lower, upper, cells, x[0, :2]), 0.0)
    lin = staggered(lower, upper, times, faces)
    cub = staggered(lower, upper, times, faces, time_interpolation="cubic")
    interior = np.array([1.25, 1.5, 2.8])
    outside = np.array([-5.0, 20.0])
    ts = np.concatenate([times, interior, outside])
    got_lin, got_cub = values(lin, x, ts)[:, 0], values(cub, x, ts)[:, 0]
    tol = dict(rtol=1e-12, atol=1e-12)
    n = len(times)
    # Exact at the frames.
    np.testing.assert_allclose(got_lin[:n], q[:, None] * steady, **tol)
    np.testing.assert_allclose(got_cub[:n], q[:, None] * steady, **tol)
    # Interior intervals: linear blends of the neighbouring frames, and Catmull-Rom on
    # equally spaced frames reproduces a quadratic in time.
    k = np.floor(interior).astype(int)
    s = interior - k
    want = ((1 - s) * q[k] + s * q[k + 1])[:, None] * steady
    np.testing.assert_allclose(got_lin[n : n + 3], want, **tol)
    np.testing.assert_allclose(got_cub[n : n + 3], ((interior - 1.5) ** 2)[:, None] * steady, **tol)
    # Clamped outside the recorded interval: the first and last frames are held.
    for got in (got_lin, got_cub):
        np.testing.assert_allclose(got[n + 3 :], q[[0, -1]][:, None] * steady, **tol)
    # Uneven frames: the cubic still reproduces a field linear in time (as many frames as
    # above: the same compiled program).
    uneven = np.cumsum(np.r_[0.0, rng.uniform(0.1, 1.2, n - 1)])
    f2 = staggered(
        lower,
        upper,
        uneven,
        tuple(b * (1 + 2 * uneven[:, None, None]) for b in base),
        time_interpolation="cubic",
    )
    ts = np.array([0.5 * (uneven[1] + uneven[2]), uneven[4] + 0.01, uneven[-2] - 0.05])
    np.testing.assert_allclose(values(f2, x, ts)[:, 0], (1 + 2 * ts)[:, None] * steady, **tol)


def test_cubic_time_is_third_order(x64):
    # q(t) = sin(t) on equally spaced frames: interior error falls as dt^2 (linear) and
    # dt^3 (Catmull-Rom). Both resolutions have 13 frames (one compiled program per
    # interpolation), the finer over a shorter span that still holds `ts` well inside
    # (two frames on either side).
    base = (np.ones((1, 3, 2)), np.zeros((1, 2, 3)))
    x = np.asarray([[0.37, 0.61, 0.0]])
    ts = np.linspace(1.0, 2.0, 32)
    err = {"linear": [], "cubic": []}
    for start, stop in ((0.0, 3.0), (0.75, 2.25)):
        times = np.linspace(start, stop, 13)
        faces = (base[0] * np.sin(times)[:, None, None], base[1] * times[:, None, None])
        for kind in err:
            f = staggered([0, 0], [1, 1], times, faces, time_interpolation=kind)
            got = values(f, x, ts)[:, 0, 0]
            err[kind].append(np.max(np.abs(got - np.sin(ts))))
    assert 3.5 < err["linear"][0] / err["linear"][1] < 4.5
    assert 7.0 < err["cubic"][0] / err["cubic"][1] < 9.5
    assert err["cubic"][1] < err["linear"][1] / 10


# -- outside the box, faces and corners -------------------------------------------------------


@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _value_jacobian_grad(field, points, t):
    # The values and Jacobians at the points, and whether the gradient with respect to
    # every parameter of the field is finite: a NaN or inf at any point makes the
    # gradient of the sum over the points non-finite too.
    def with_value(y):
        v = field(y, t)
        return v, v

    def one(p):
        jac, v = jax.jacfwd(with_value, has_aux=True)(p)
        return v, jac

    v, jac = jax.vmap(one)(points)
    grads = jax.grad(lambda g: jnp.sum(jax.vmap(lambda p: g(p, t))(points)))(field)
    leaves = jax.tree.leaves(eqx.filter(grads, eqx.is_inexact_array))
    return v, jac, jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in leaves]))


AFFINE_2D = affine(A2, np.array([0.2, -0.1]))


def _affine_2d(outside, method="linear"):
    lower, upper, cells = np.array([-1.0, 0.0]), np.array([1.0, 1.0]), (4, 3)
    faces = mac_record(AFFINE_2D, lower, upper, cells, [0.0, 1.0])
    return staggered(lower, upper, [0.0, 1.0], faces, outside=outside, method=method)


def _taylor_green_periodic():
    # A Taylor-Green record of period 2 pi.
    L = 2 * np.pi
    return staggered(
        [0, 0],
        [L, L],
        [0.0],
        mac_record(taylor_green_2d, [0, 0], [L, L], (8, 8), [0.0]),
        outside="periodic",
    )


# Each method and each mode by default (the linear zero record in the slow suite).
@parametrize(
    "method, outside",
    [("linear", "clamp"), ("linear", "zero"), ("linear", "periodic"), ("curl", "zero")],
    default=[("linear", "clamp"), ("linear", "periodic"), ("curl", "zero")],
)
def test_outside_modes_and_finite_gradients(method, outside):
    # The affine record (reproduced exactly inside, both methods: test_affine_fields_are_
    # exact) beyond its +x wall, and a Taylor-Green record of period 2 pi across periods;
    # values and gradients NaN-free on faces, edges and corners, inside and out. One
    # compiled program per record.
    L = 2 * np.pi
    special = [[-1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.5, 0.0], [-1.0, 0.5, 2.0], [5, -5, 0]]
    if outside == "periodic":
        field = _taylor_green_periodic()
        pair = [[0.3, 1.1, 0.0], [0.3 + L, 1.1 - 2 * L, 5.0]]  # one period apart
    else:
        field = _affine_2d(outside, method)
        pair = [[3.0, 0.5, 0.0], [1.0, 0.5, 0.0]]  # far beyond the wall, and on it
    pts = device(special + pair, np.float32)
    v, jac, finite = (np.asarray(a) for a in _value_jacobian_grad(field, pts, jnp.float32(0.3)))
    if outside == "periodic":  # continuous across the period
        np.testing.assert_allclose(v[-2], v[-1], atol=1e-5)
    else:
        far, wall = v[-2], v[-1]
        # On the wall, the record's value, which clamping holds beyond it.
        want = AFFINE_2D(np.asarray([1.0, 0.5]), 0.3)
        np.testing.assert_allclose(wall[:2], want, rtol=1e-5, atol=1e-5)
        if outside == "clamp":
            np.testing.assert_allclose(far, wall)
        else:
            np.testing.assert_array_equal(far, 0.0)
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(jac))
    assert finite


def test_new_values_never_retrace():
    lower, upper, cells = np.zeros(3), np.ones(3), (3, 3, 3)
    rng = np.random.default_rng(7)

    def make(seed_scale):
        fn = affine(A3 * seed_scale, rng.normal(size=3))
        times = np.array([0.0, 1.0], np.float32)
        faces = tuple(a.astype(np.float32) for a in mac_record(fn, lower, upper, cells, times))
        return staggered(lower, upper, times, faces)

    @eqx.filter_jit(compiler_options=FAST_COMPILE)
    @eqx.debug.assert_max_traces(max_traces=1)
    def run(f, x, t):
        return jax.vmap(lambda p: f(p, t))(x)

    # Traced and lowered, not compiled: a second trace is what would fail.
    x = device(rng.uniform(size=(5, 3)), np.float32)
    for s in (1.0, 2.0, -0.5):
        run.lower(make(s), x, 0.5)


# -- the field algebra and advection ---------------------------------------------------------


# The 3D records by default (one compiled path for both: the same structure); the 2D
# record's rigid rotation in the slow suite (a rotation, with a rate that varies in time,
# is followed by the spun-up case, and 2D records are reproduced exactly by
# test_affine_fields_are_exact).
@parametrize(
    "kind, dim",
    [("uniform", 3), ("rotation", 2), ("spun_up", 3)],
    default=[("uniform", 3), ("spun_up", 3)],
)
def test_advection_matches_the_exact_path(kind, dim):
    # Uniform flow, rigid rotation about z, and a rotation whose rate grows linearly in
    # time (recorded at three frames): the interpolant is exact for all of them, so RK4
    # paths through the record follow the exact ones.
    a, b = 1.3, 0.6
    if kind == "uniform":
        vel = np.array([0.3, -0.2, 0.1])[:dim]

        def fn(p, t):
            return np.broadcast_to(vel, p.shape)

        def exact(x0, t):
            out = np.array(x0, float)
            out[:dim] += t * vel
            return out
    else:
        rate = (lambda t: a) if kind == "rotation" else (lambda t: a + b * t)
        angle = (lambda t: a * t) if kind == "rotation" else (lambda t: a * t + b * t * t / 2)

        def fn(p, t):
            v = np.zeros(p.shape)
            v[..., 0], v[..., 1] = -rate(t) * p[..., 1], rate(t) * p[..., 0]
            return v

        def exact(x0, t):
            c, s = np.cos(angle(t)), np.sin(angle(t))
            return np.array([c * x0[0] - s * x0[1], s * x0[0] + c * x0[1], x0[2]])

    lower, upper = -np.ones(dim), np.ones(dim)
    times = np.array([0.0, 1.0, 2.0])
    cells = (6, 5, 4)[:dim]
    field = staggered(lower, upper, times, mac_record(fn, lower, upper, cells, times))
    x0 = np.array([[0.5, 0.0, 0.2], [-0.2, 0.3, -0.4]])
    traj = np.asarray(flowjax.advect(field, device(x0, np.float32), 0.0, 0.05, 40))
    for k in (10, 40):
        for j in range(2):
            np.testing.assert_allclose(traj[k, j], exact(x0[j], 0.05 * k), atol=2e-5)


def test_sample_bake_and_superposition_with_keyframes():
    lower, upper, cells = np.zeros(3), np.ones(3), (4, 4, 4)
    fn = affine(A3, np.array([0.1, 0.2, -0.3]))
    field = staggered(lower, upper, [0.0], mac_record(fn, lower, upper, cells, [0.0]))
    grid = flowjax.Grid(lower, upper, (5, 5, 5))
    baked = flowjax.bake(field, grid)
    pts = random_points(np.random.default_rng(8), lower, upper, 32)
    weight = flowjax.Keyframes([0.0, 1.0, 2.0], [0.0, 1.0, 0.25], "linear")
    blend = flowjax.Superposition([field, flowjax.Uniform([1.0, 0.0, 0.0])], [weight, 0.5])
    ts, cs = zip((0.0, 0.0), (0.5, 0.5), (1.0, 1.0), (1.5, 0.625), (3.0, 0.25))
    got_baked, got_blend = _sample_baked_and_blend(baked, blend, device(pts), device(ts))
    np.testing.assert_allclose(np.asarray(got_baked), fn(pts, 0.0), atol=1e-5)
    for got, c in zip(np.asarray(got_blend), cs):
        np.testing.assert_allclose(got, c * fn(pts, 0.0) + [0.5, 0, 0], atol=1e-5)


@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _sample_baked_and_blend(baked, blend, points, ts):
    # `flowjax.sample` of the baked record, and of the blend at every time: one program.
    return flowjax.sample(baked, points), jax.vmap(lambda t: flowjax.sample(blend, points, t))(ts)


@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _weights(keyframes, ts):
    # Each keyframed weight at every time of `ts`, compiled once.
    return [jax.vmap(k)(ts) for k in keyframes]


# The curl record's blend is in the slow suite: the blend's weights and divergence are
# checked with the linear record, and the curl interpolant's divergence in 3D (to
# round-off for any discretely divergence-free record) by test_curl_is_divergence_free_in_3d.
@parametrize("method", ["linear", "curl"], default=["linear"])
def test_blend_with_designed_flow_and_turbulence(x64, method):
    # Gates (1994), eq. 4.19-4.20: c_d(t) v_d + sum_i c_i(t) v_i + c_t v_t. The designed
    # primitives and the turbulence are divergence-free to round-off, so the blend's
    # divergence is exactly c_d(t) times the simulated field's: zero to round-off for
    # the curl interpolant, and O(h) (zero at cell centres) for the linear one.
    L = 2.0
    lower, upper, cells = np.zeros(3), np.full(3, L), (8, 8, 8)
    times = np.array([0.0, 1.0, 2.0])
    faces = curl_record(smooth_potential, lower, upper, cells, times)
    h = L / 8
    assert np.max(np.abs(discrete_divergence(faces, (h, h, h)))) < 1e-12
    sim = staggered(lower, upper, times, faces, method=method)
    designed = [
        flowjax.LineVortex([1.0, 1.0, 0.0], [0.0, 0.3, 1.0], 0.4, 0.3, core="lamb-oseen"),
        flowjax.Uniform([0.2, 0.0, 0.1]),
    ]
    turbulence = flowjax.VortexBlob([0.8, 1.2, 1.0], [1.0, 0.0, 0.5], 0.6, 2.0)
    c_d = flowjax.Keyframes([0.0, 1.0, 2.0], [1.0, 0.2, 0.6], "cubic")
    c_1 = flowjax.Keyframes([0.0, 2.0], [0.0, 1.0], "linear")
    blend = flowjax.Superposition([sim, *designed, turbulence], [c_d, c_1, 0.5, 0.8])
    # The simulated part alone (for its divergence) and each part on its own (for the
    # weighted sum): the same superposition, so the same compiled program, with weights
    # that pick one part. Every part's weight is a distinct kind (cubic and linear
    # keyframes, plain floats), so a weight applied wrongly shows in the sum below.
    fields = [sim, *designed, turbulence]

    def picking(k):
        w = [float(i == k) for i in range(4)]
        return flowjax.Superposition(
            fields,
            [
                flowjax.Keyframes([0.0, 1.0, 2.0], [w[0]] * 3, "cubic"),
                flowjax.Keyframes([0.0, 2.0], [w[1]] * 2, "linear"),
                w[2],
                w[3],
            ],
        )

    pts = random_points(np.random.default_rng(9), lower + 0.1, upper - 0.1, 100)
    ts = (0.0, 0.7, 1.6, 1.0)
    # Each field at every time in one compiled program; the keyframed weights likewise.
    blended, blend_div = values_and_divergences(blend, pts, ts)
    parts, divs = zip(*(values_and_divergences(picking(k), pts, ts) for k in range(4)))
    sim_div = divs[0]
    # Picking reads out each part (the uniform one is known exactly) and drops none.
    np.testing.assert_allclose(parts[2], np.broadcast_to([0.2, 0.0, 0.1], parts[2].shape))
    assert all(np.max(np.abs(p - q)) > 1e-3 for i, p in enumerate(parts) for q in parts[:i])
    c_d_at, c_1_at = (np.asarray(w) for w in _weights((c_d, c_1), device(ts)))
    for k, t in enumerate(ts):
        div_blend, div_sim = blend_div[k], sim_div[k]
        np.testing.assert_allclose(div_blend, c_d_at[k] * div_sim, atol=1e-10)
        # The weights follow the keyframes: the blend is the weighted sum of its parts.
        ws = [c_d_at[k], c_1_at[k], 0.5, 0.8]
        want = sum(w * p[k] for w, p in zip(ws, parts))
        np.testing.assert_allclose(blended[k], want, atol=1e-12)
        if method == "curl":
            assert np.max(np.abs(div_blend)) < 1e-10
        else:
            # O(h) at h = 0.25 for a record whose velocity gradient is of order 1.
            assert 1e-3 < np.max(np.abs(div_sim)) < 0.5
    # The record's weight is keyed: at t = 1 the simulated part enters with weight 0.2.
    assert c_d_at[3] == pytest.approx(0.2)


# -- files -----------------------------------------------------------------------------------


@functools.cache
def _records():
    lower, upper = np.array([-1.0, 0.0, 0.5]), np.array([1.0, 1.5, 1.0])
    times = np.array([0.0, 0.5, 1.25])
    rng = np.random.default_rng(10)
    f2 = staggered(
        lower[:2],
        upper[:2],
        times.astype(np.float32),
        tuple(rng.normal(size=s).astype(np.float32) for s in ((3, 5, 4), (3, 4, 5))),
        outside="zero",
        time_interpolation="cubic",
        length_unit="cm",
    )
    fn = affine(A3, np.array([0.1, 0.2, 0.3]))
    f3 = staggered(
        lower, upper, times, mac_record(fn, lower, upper, (3, 4, 3), times), method="curl"
    )
    grid = flowjax.Grid(lower, upper, (3, 4, 3))
    f4 = flowjax.SimulatedField.from_nodes(
        grid, times, rng.normal(size=(3, 3, 4, 3, 3)), time_unit="frame"
    )
    return {"mac2d": f2, "mac3d_curl": f3, "nodes": f4}


@pytest.mark.parametrize("name", ["mac2d", "mac3d_curl", "nodes"])
def test_save_load_round_trip_is_exact(tmp_path, name):
    field = _records()[name]
    path = tmp_path / "deep" / f"{name}.npz"
    flowjax.save_simulation(path, field)
    back = flowjax.load_simulation(path)
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary left
    da, sa = eqx.partition(field, eqx.is_array)
    db, sb = eqx.partition(back, eqx.is_array)
    assert sa == sb  # static options and units
    for x, y in zip(jax.tree.leaves(da), jax.tree.leaves(db), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert np.array_equal(x.view(np.uint8), y.view(np.uint8))
    # Overriding an option when loading.
    assert flowjax.load_simulation(path, outside="clamp").outside == "clamp"


def _good_arrays():
    times = np.array([0.0, 1.0, 2.0])
    return {
        "format_version": np.asarray(1),
        "staggering": np.asarray("mac"),
        "lower": np.zeros(2),
        "upper": np.ones(2),
        "cells": np.array([4, 3]),
        "times": times,
        "velocity_x": np.zeros((3, 5, 3)),
        "velocity_y": np.zeros((3, 4, 4)),
    }


def _nan_x():
    a = np.zeros((3, 5, 3))
    a[1, 2, 0] = np.nan
    return {"velocity_x": a}


@pytest.mark.parametrize(
    "change, words",
    [
        ({"times": None}, ["times", "missing"]),
        ({"velocity_y": None}, ["velocity_y", "missing"]),
        ({"velocity_x": np.zeros((3, 4, 3))}, ["velocity_x", "(3, 5, 3)", "got (3, 4, 3)"]),
        ({"lower": np.zeros(3)}, ["upper", "shape (3,)"]),
        ({"times": np.array([0.0, 2.0, 1.0])}, ["times", "strictly increasing", "times[2] = 1"]),
        (_nan_x(), ["velocity_x", "NaN", "[1, 2, 0]"]),
        ({"velocity_x": np.zeros((3, 5, 3), np.int32)}, ["velocity_x", "floating", "int32"]),
        ({"velocity_x": np.zeros((3, 5, 3), np.complex64)}, ["velocity_x", "complex64"]),
        ({"times": np.array(["a", "b", "c"])}, ["times", "numeric"]),
        ({"staggering": np.asarray("faces")}, ["staggering", "mac, nodes", "'faces'"]),
        ({"staggering": np.asarray(1)}, ["staggering", "string"]),
        ({"format_version": np.asarray(7)}, ["format_version", "version 1", "got 7"]),
        ({"cells": np.array([4.0, 3.0])}, ["cells", "integer"]),
        ({"upper": np.array([1.0, -1.0])}, ["upper", "lower < upper"]),
        ({"pressure": np.zeros(3)}, ["pressure", "unknown"]),
        ({"velocity_z": np.zeros(3)}, ["velocity_z", "2D 'mac' record"]),
        ({"outside": np.asarray("wrap")}, ["outside", "clamp, zero, periodic"]),
    ],
)
def test_bad_files_name_the_file_and_key(tmp_path, change, words):
    arrays = _good_arrays()
    for k, v in change.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    path = tmp_path / "bad_run.npz"
    np.savez(path, **arrays)
    with pytest.raises(ValueError) as info:
        flowjax.load_simulation(path)
    msg = str(info.value)
    assert "bad_run.npz" in msg
    for w in words:
        assert w in msg, msg


def test_curl_needs_a_mac_record(tmp_path):
    grid = flowjax.Grid(np.zeros(3), np.ones(3), (3, 3, 3))
    field = flowjax.SimulatedField.from_nodes(
        grid, device([0.0]), device(np.zeros((1, 3, 3, 3, 3)))
    )
    flowjax.save_simulation(tmp_path / "nodes.npz", field)
    with pytest.raises(ValueError, match="nodes.npz.*method='curl'.* needs a MAC record"):
        flowjax.load_simulation(tmp_path / "nodes.npz", method="curl")


def test_unreadable_files(tmp_path):
    obj = np.empty(2, dtype=object)
    obj[0], obj[1] = {"a": 1}, [1, 2]
    arrays = _good_arrays()
    arrays["times"] = obj
    np.savez(tmp_path / "evil.npz", **arrays)
    with pytest.raises(ValueError, match=r"evil.npz:times: an object array .*refused"):
        flowjax.load_simulation(tmp_path / "evil.npz")
    with pytest.raises(ValueError, match="does not exist"):
        flowjax.load_simulation(tmp_path / "nothing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="junk.npz: not a .npz file"):
        flowjax.load_simulation(tmp_path / "junk.npz")
    np.save(tmp_path / "single.npy", np.zeros(3))
    with pytest.raises(ValueError, match="single array"):
        flowjax.load_simulation(tmp_path / "single.npy")
    with pytest.raises(ValueError, match="must be a flowjax.SimulatedField"):
        flowjax.save_simulation(tmp_path / "x.npz", flowjax.Uniform([1.0, 0, 0]))


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"faces": (np.zeros((2, 5, 3)),)}, "2 arrays"),
        ({"faces": (np.zeros((2, 5, 3)), np.zeros((2, 4, 3)))}, "must have shape (2, 5, 2)"),
        ({"faces": (np.zeros((3, 5, 3)), np.zeros((3, 4, 4)))}, "one entry per frame"),
        ({"times": [0.0, 0.0]}, "strictly increasing"),
        ({"lower": [0.0, 0.0, 0.0]}, "shape (2,) or (3,)"),
        ({"upper": [1.0, 0.0]}, "lower` < `upper"),
        ({"outside": "wrap"}, "`outside` must be one of"),
        ({"time_interpolation": "spline"}, "`time_interpolation`"),
        (
            {
                "method": "curl",
                "outside": "periodic",
                "lower": [0.0] * 3,
                "upper": [1.0] * 3,
                "faces": tuple(
                    np.zeros((2, *(4 if a == d else 3 for a in range(3)))) for d in range(3)
                ),
            },
            "only in 2D",
        ),
        ({"faces": (np.full((2, 5, 3), np.nan), np.zeros((2, 4, 4)))}, "NaN or inf"),
        ({"faces": (np.zeros((2, 2, 3)), np.zeros((2, 1, 4)))}, "at least 2 cells"),
        (
            {
                "outside": "periodic",
                "faces": (np.arange(30.0).reshape(2, 5, 3), np.zeros((2, 4, 4))),
            },
            "must equal the first",
        ),
    ],
)
def test_constructor_errors(kwargs, words):
    args = {
        "lower": [0.0, 0.0],
        "upper": [1.0, 1.0],
        "times": [0.0, 1.0],
        "faces": (np.zeros((2, 5, 3)), np.zeros((2, 4, 4))),
    }
    args.update(kwargs)
    options = {k: args.pop(k) for k in ("outside", "time_interpolation", "method") if k in args}
    with pytest.raises(ValueError) as info:
        flowjax.SimulatedField.from_staggered(
            args["lower"], args["upper"], args["times"], args["faces"], **options
        )
    assert words in str(info.value) and "SimulatedField" in str(info.value)
    with pytest.raises(ValueError, match="shape"):
        flowjax.SimulatedField.from_nodes(
            flowjax.Grid(np.zeros(3), np.ones(3), (3, 3, 3)), [0.0], np.zeros((1, 3, 3, 3))
        )


# -- the `simulated` scene primitive ----------------------------------------------------------


def _scene(folder, body):
    text = textwrap.dedent(
        """\
        schema_version = 1
        [time]
        dt = 0.1
        n_steps = 4
        [[primitives]]
        name = "smoke"
        kind = "simulated"
        """
    )
    path = folder / "scene.toml"
    path.write_text(text + body)
    return path


@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _values_of_both(a, b, points, t):
    return [jax.vmap(lambda x: f(x, t))(points) for f in (a, b)]


def test_scene_kind_round_trip(tmp_path):
    from .test_scene import assert_same_scene

    field = _records()["mac2d"]
    flowjax.save_simulation(tmp_path / "runs" / "smoke.npz", field)
    body = (
        'file = "runs/smoke.npz"\ntime_interpolation = "linear"\n'
        'weight = { times = [0.0, 1.0], values = [0.0, 2.0], interpolation = "linear" }\n'
    )
    scene = flowjax.load_scene(_scene(tmp_path, body))
    assert scene.kinds == ("simulated",)
    sim = scene.field.fields[0]
    assert isinstance(sim, flowjax.SimulatedField)
    # The scene's option overrides the file's; the rest comes from the file.
    assert (sim.time_interpolation, sim.outside, sim.length_unit) == ("linear", "zero", "cm")
    x = np.asarray([[0.1, 0.7, 0.0]])
    direct = flowjax.load_simulation(tmp_path / "runs" / "smoke.npz", time_interpolation="linear")
    # Compiled (op by op, each field's call compiles dozens of small programs).
    # Both fields in one compiled program.
    got, want = (np.asarray(v) for v in _values_of_both(scene.field, direct, device(x), 0.5))
    np.testing.assert_allclose(got, 1.0 * want, rtol=1e-6)
    out = tmp_path / "elsewhere" / "copy.toml"
    flowjax.save_scene(scene, out)
    text = out.read_text()
    assert 'file = "../runs/smoke.npz"' in text and "outside" not in text
    again = flowjax.load_scene(out)
    assert_same_scene(scene, again)
    out2 = tmp_path / "elsewhere" / "copy2.toml"
    flowjax.save_scene(again, out2)
    assert out2.read_text() == text


def test_scene_kind_errors(tmp_path):
    np.savez(tmp_path / "bad.npz", **{**_good_arrays(), "times": np.array([0.0, 0.0, 1.0])})
    with pytest.raises(flowjax.SceneError) as info:
        flowjax.load_scene(_scene(tmp_path, 'file = "bad.npz"\nmethod = "spline"\n'))
    text = "\n".join(info.value.problems)
    assert "primitives[0].method" in text
    with pytest.raises(flowjax.SceneError) as info:
        flowjax.load_scene(_scene(tmp_path, 'file = "bad.npz"\n'))
    (line,) = info.value.problems
    assert "primitives[0].file" in line and "bad.npz:times" in line and "increasing" in line
    with pytest.raises(flowjax.SceneError, match="primitives\\[0\\].file.*missing"):
        flowjax.load_scene(_scene(tmp_path, "weight = 1.0\n"))


@pytest.mark.slow
def test_benchmark_script_runs():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "experiments" / "bench_simulated_field.py"
    spec = importlib.util.spec_from_file_location("_bench_simulated_field", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    rows = module.main(["--quick", "--repeats", "1"])
    assert [r["ratio"] for r in rows][0] == 1.0 and all(r["ms"] > 0 for r in rows)
