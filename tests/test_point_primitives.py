"""Point primitives against independent references: fluxes, circulations, potential flows."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flowjax

from . import helpers
from .helpers import FAST_COMPILE, jacobians, parametrize

# Every evaluation is padded to the size of the sphere quadrature below (repeating its last
# point), so that one compiled program per field structure and dtype serves every test that
# evaluates that structure, whatever number of points it asks for.
N_POINTS = 48 * 96


def values(field, points, t=0.0) -> np.ndarray:
    """`field(x, t)` at each of `points` (shape `(..., 3)`), as NumPy."""
    points = np.asarray(points, dtype=float)
    flat = points.reshape(-1, 3)
    n = len(flat)
    padded = np.concatenate([flat, np.repeat(flat[-1:], max(N_POINTS - n, 0), axis=0)])
    return helpers.values(field, padded, t)[:n].reshape(points.shape)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _perpendicular_basis(axis) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`(e1, e2, e)` right-handed and orthonormal, with `e` along `axis`."""
    e = _unit(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(e[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = _unit(np.cross(helper, e))
    return e1, np.cross(e, e1), e


def _sphere_quadrature(center, radius, n_theta=48, n_phi=96):
    """Points, outward normals and area weights of a sphere (Gauss-Legendre x trapezoid)."""
    mu, w_mu = np.polynomial.legendre.leggauss(n_theta)
    phi = np.arange(n_phi) * (2 * np.pi / n_phi)
    mu, phi = np.meshgrid(mu, phi, indexing="ij")
    s = np.sqrt(1 - mu**2)
    normals = np.stack([s * np.cos(phi), s * np.sin(phi), mu], -1).reshape(-1, 3)
    weights = (w_mu[:, None] * np.full(n_phi, 2 * np.pi / n_phi)).reshape(-1) * radius**2
    return np.asarray(center) + radius * normals, normals, weights


def _flux(field, center, radius) -> float:
    points, normals, weights = _sphere_quadrature(center, radius)
    v = values(field, points)
    return float(np.sum(weights * np.sum(v * normals, -1)))


def _loop(position, axis, radius, offset=(0.0, 0.0), wobble=0.0, n=256):
    """A closed loop around the line through `position` along `axis`: points and dx/ds ds.

    A circle of `radius` in the plane perpendicular to the axis, its centre moved by
    `offset` (in that plane) and, with `wobble`, bent out of the plane.
    """
    e1, e2, e = _perpendicular_basis(axis)
    s = (np.arange(n) * (2 * np.pi / n))[:, None]
    centre = np.asarray(position) + offset[0] * e1 + offset[1] * e2
    points = centre + radius * (np.cos(s) * e1 + np.sin(s) * e2) + wobble * np.sin(2 * s) * e
    tangents = radius * (-np.sin(s) * e1 + np.cos(s) * e2) + 2 * wobble * np.cos(2 * s) * e
    return points, tangents * (2 * np.pi / n)


def _circulation(field, points, dl) -> float:
    v = values(field, points)
    return float(np.sum(v * dl))


# ---------------------------------------------------------------------------------------
# Sources and sinks: the discharge through a closed surface is 4 pi m (Gates 1994, eq. 4.1).


def test_source_flux_through_offset_sphere(x64):
    center, radius = np.array([0.2, -0.1, 0.3]), 1.3
    position = center + 0.4 * radius * _unit([1.0, 2.0, -0.5])
    field = flowjax.Source(position.tolist(), 0.8)
    assert _flux(field, center, radius) == pytest.approx(4 * np.pi * 0.8, rel=1e-9)


def test_sink_flux_through_offset_sphere(x64):
    center, radius = np.array([-0.4, 0.5, 0.0]), 0.9
    position = center + 0.5 * radius * _unit([-1.0, 0.3, 0.7])
    field = flowjax.Sink(position.tolist(), 1.7)
    assert _flux(field, center, radius) == pytest.approx(-4 * np.pi * 1.7, rel=1e-9)


def test_source_outside_sphere_has_no_net_flux(x64):
    center, radius = np.array([0.0, 0.0, 0.0]), 1.0
    field = flowjax.Source([1.8, 0.4, -0.3], 2.0)
    assert abs(_flux(field, center, radius)) < 1e-9 * 4 * np.pi * 2.0


def test_cored_source_flux(x64):
    # Outside the core: the full discharge. A sphere inside the core ball encloses the
    # fraction (R / a)^3 of it, since the core creates fluid uniformly.
    a = 0.6
    field = flowjax.Source([0.1, 0.2, 0.3], 1.5, core_radius=a)
    outer = _flux(field, [0.3, 0.1, 0.2], 1.4)
    assert outer == pytest.approx(4 * np.pi * 1.5, rel=1e-9)
    inner = _flux(field, [0.15, 0.25, 0.3], 0.3)
    assert inner == pytest.approx(4 * np.pi * 1.5 * (0.3 / a) ** 3, rel=1e-9)


def test_source_core_continuous_and_uniform(x64):
    a, m = 0.5, 1.2
    p = np.array([0.3, -0.2, 0.1])
    field = flowjax.Source(p.tolist(), m, core_radius=a)
    d = _unit([1.0, -2.0, 0.5])
    inside, outside = values(field, [p + a * (1 - 1e-9) * d, p + a * d])
    np.testing.assert_allclose(inside, outside, rtol=1e-8)
    np.testing.assert_allclose(outside, m * d / a**2, rtol=1e-12)
    # Inside: v = m r / a^3, so J = (m / a^3) I.
    j = jacobians(field, p + 0.3 * a * d)
    np.testing.assert_allclose(j, m / a**3 * np.eye(3), rtol=1e-12, atol=1e-14)


def test_source_matches_formula(x64):
    p, m = np.array([0.5, 0.1, -0.3]), -0.7
    field = flowjax.Source(p.tolist(), m)
    xs = np.random.default_rng(0).uniform(-2, 2, (16, 3))
    r = xs - p
    expected = m * r / np.linalg.norm(r, axis=-1, keepdims=True) ** 3
    np.testing.assert_allclose(values(field, xs), expected, rtol=1e-12)
    sink = flowjax.Sink(p.tolist(), m)
    np.testing.assert_allclose(values(sink, xs), -expected, rtol=1e-12)


# ---------------------------------------------------------------------------------------
# Line vortex: the circulation around the line is 2 pi k (Gates 1994, eq. 4.2).


@pytest.mark.parametrize("core, core_radius", [(None, 0.0), ("rankine", 0.1), ("lamb-oseen", 0.1)])
def test_vortex_circulation_outside_core(core, core_radius, x64):
    position, axis, k = [0.2, -0.3, 0.4], [0.3, -1.0, 0.6], 1.3
    kwargs = {} if core is None else {"core_radius": core_radius, "core": core}
    field = flowjax.LineVortex(position, axis, k, **kwargs)
    # An off-centre, non-planar loop: its nearest approach to the line is 0.7 = 7 a, where
    # a Lamb-Oseen core has exp(-49) of its circulation left outside.
    points, dl = _loop(position, axis, 1.0, offset=(0.3, 0.0), wobble=0.4)
    assert _circulation(field, points, dl) == pytest.approx(2 * np.pi * k, rel=1e-9)
    # A loop that does not go round the line.
    points, dl = _loop(position, axis, 0.5, offset=(1.5, 0.5), wobble=0.2)
    assert abs(_circulation(field, points, dl)) < 1e-9 * 2 * np.pi * abs(k)


def test_rankine_circulation_inside_core(x64):
    position, axis, k, a = [0.0, 0.1, -0.2], [1.0, 1.0, 0.0], -0.8, 0.5
    field = flowjax.LineVortex(position, axis, k, core_radius=a, core="rankine")
    for r in (0.1, 0.3, 0.45):
        points, dl = _loop(position, axis, r, wobble=0.1)
        expected = 2 * np.pi * k * (r / a) ** 2
        assert _circulation(field, points, dl) == pytest.approx(expected, rel=1e-9)


def test_lamb_oseen_circulation_at_any_radius(x64):
    position, axis, k, a = [0.3, 0.0, 0.0], [0.0, 0.2, 1.0], 0.9, 0.4
    field = flowjax.LineVortex(position, axis, k, core_radius=a, core="lamb-oseen")
    for r in (0.1, 0.4, 1.0):
        points, dl = _loop(position, axis, r)
        expected = 2 * np.pi * k * (1 - np.exp(-((r / a) ** 2)))
        assert _circulation(field, points, dl) == pytest.approx(expected, rel=1e-9)


def test_vortex_is_right_handed():
    field = flowjax.LineVortex([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 1.0)
    xs = [[1.0, 0.0, 0.0], [0.0, 2.0, 5.0]]
    np.testing.assert_allclose(values(field, xs), [[0.0, 1.0, 0.0], [-0.5, 0.0, 0.0]], atol=1e-7)
    # The same structure at the same points: one compiled program for both.
    flipped = flowjax.LineVortex([0.0, 0.0, 0.0], [0.0, 0.0, -3.0], 1.0)
    np.testing.assert_allclose(values(flipped, xs), [[0.0, -1.0, 0.0], [0.5, 0.0, 0.0]], atol=1e-7)


def test_vortex_matches_formula(x64):
    p, k = np.array([0.1, 0.2, 0.3]), 0.6
    e1, e2, e = _perpendicular_basis([1.0, -0.5, 2.0])
    field = flowjax.LineVortex(p.tolist(), (2.5 * e).tolist(), k)
    rng = np.random.default_rng(1)
    rho, theta, z = rng.uniform(0.2, 2.0, 16), rng.uniform(0, 2 * np.pi, 16), rng.normal(size=16)
    radial = np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2
    azimuthal = -np.sin(theta)[:, None] * e1 + np.cos(theta)[:, None] * e2
    xs = p + rho[:, None] * radial + z[:, None] * e
    expected = (k / rho)[:, None] * azimuthal
    np.testing.assert_allclose(values(field, xs), expected, rtol=1e-12)


@pytest.mark.parametrize("core", ["rankine", "lamb-oseen"])
def test_vortex_cores_are_solid_rotation_on_the_axis(core, x64):
    k, a = 1.4, 0.3
    e1, e2, e = _perpendicular_basis([0.4, 0.3, -1.0])
    p = np.array([0.5, -0.5, 0.2])
    field = flowjax.LineVortex(p.tolist(), e.tolist(), k, core_radius=a, core=core)
    on_axis = p + 0.8 * e  # on the axis up to round-off
    # Either side of the core boundary, evaluated with the point on the axis (one program).
    boundary = [p + a * (1 - 1e-9) * e1, p + a * (1 + 1e-9) * e1]
    v_axis, inside, outside = values(field, [on_axis, *boundary])
    np.testing.assert_allclose(v_axis, 0.0, atol=1e-14)
    # Near the axis both cores turn like a solid body at angular speed k / a^2:
    # v = (k / a^2) e x r, so J = (k / a^2) [e]_x.
    skew = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
    np.testing.assert_allclose(jacobians(field, on_axis), k / a**2 * skew, atol=1e-12)
    if core == "rankine":
        # Continuous at the core boundary.
        np.testing.assert_allclose(inside, outside, rtol=1e-8)
        np.testing.assert_allclose(outside, k / a * e2, rtol=1e-8)


def test_lamb_oseen_matches_singular_far_away(x64):
    p, axis, k, a = [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], 2.0, 0.2
    cored = flowjax.LineVortex(p, axis, k, core_radius=a, core="lamb-oseen")
    singular = flowjax.LineVortex(p, axis, k)
    xs = np.random.default_rng(2).normal(size=(16, 3))
    xs[:, [0, 2]] *= 10 * a / np.linalg.norm(xs[:, [0, 2]], axis=-1, keepdims=True)  # r = 10 a
    np.testing.assert_allclose(values(cored, xs), values(singular, xs), rtol=1e-12)


# ---------------------------------------------------------------------------------------
# Dipole.


def _dipole_phi(x, p, m):
    r = x - p
    return -jnp.dot(m, r) / jnp.linalg.norm(r) ** 3


def test_dipole_is_gradient_of_its_potential(x64):
    p, m = np.array([0.1, -0.2, 0.3]), np.array([0.5, 1.0, -0.7])
    field = flowjax.Dipole(p, m)
    xs = np.random.default_rng(3).uniform(-2, 2, (16, 3))
    # The reference is autodiff of the potential, compiled (eagerly, each of its
    # operations would be compiled on its own).
    expected = jax.jit(jax.vmap(jax.grad(_dipole_phi), in_axes=(0, None, None)))(xs, p, m)
    np.testing.assert_allclose(values(field, xs), expected, rtol=1e-12)


def test_dipole_is_the_limit_of_a_source_sink_pair(x64):
    p, m = np.array([0.2, 0.1, -0.3]), np.array([0.4, -0.8, 0.3])
    dipole = flowjax.Dipole(p.tolist(), m.tolist())
    rng = np.random.default_rng(4)
    xs = p + rng.uniform(0.8, 2.0, (16, 1)) * np.stack([_unit(v) for v in rng.normal(size=(16, 3))])
    exact = values(dipole, xs)

    def pair_error(eps):
        pair = flowjax.Source((p + eps * m / 2).tolist(), 1 / eps) + flowjax.Sink(
            (p - eps * m / 2).tolist(), 1 / eps
        )
        return np.max(np.abs(values(pair, xs) - exact))

    scale = np.max(np.abs(exact))
    errors = [pair_error(eps) for eps in (2e-2, 1e-2)]
    assert errors[1] < 1e-4 * scale
    # Second order in eps: the pair is symmetric about p.
    assert 3.5 < errors[0] / errors[1] < 4.5


# Uniform flow past a sphere: U + Dipole(moment = -U a^3 / 2).


def _sphere_flow(center, velocity, a):
    velocity = np.asarray(velocity)
    moment = (-velocity * a**3 / 2).tolist()
    return flowjax.Uniform(velocity.tolist()) + flowjax.Dipole(list(center), moment)


def test_flow_past_sphere_has_no_normal_velocity():
    # float32: the normal velocity vanishes to round-off of the free stream.
    center, velocity, a = [0.3, -0.2, 0.5], np.array([1.2, -0.4, 0.7]), 0.8
    field = _sphere_flow(center, velocity, a)
    normals = np.stack([_unit(v) for v in np.random.default_rng(5).normal(size=(64, 3))])
    v = values(field, np.asarray(center) + a * normals)
    assert np.max(np.abs(np.sum(v * normals, -1))) < 1e-6 * np.linalg.norm(velocity) * 2


def test_flow_past_sphere_surface_velocity(x64):
    center, velocity, a = np.array([0.3, -0.2, 0.5]), np.array([1.2, -0.4, 0.7]), 0.8
    field = _sphere_flow(center, velocity, a)
    normals = np.stack([_unit(v) for v in np.random.default_rng(6).normal(size=(32, 3))])
    surface = center + a * normals
    # The equator (perpendicular to U), the poles and a point far away.
    e1, e2, _ = _perpendicular_basis(velocity)
    theta = np.linspace(0, 2 * np.pi, 12, endpoint=False)[:, None]
    equator = center + a * (np.cos(theta) * e1 + np.sin(theta) * e2)
    poles = center + a * np.stack([_unit(velocity), -_unit(velocity)])
    far = center + 1e3 * normals[:1]
    # All of them in one evaluation (one compiled program, not one per set of points).
    v, v_equator, v_poles, v_far = np.split(
        values(field, np.concatenate([surface, equator, poles, far])), [32, 44, 46]
    )
    # The classical solution: on the sphere, v = (3/2) (U - (U . n) n).
    tangential = velocity - np.sum(velocity * normals, -1, keepdims=True) * normals
    np.testing.assert_allclose(v, 1.5 * tangential, rtol=1e-12, atol=1e-12)
    # The equator: speed 3/2 |U|.
    speed = np.linalg.norm(v_equator, axis=-1)
    np.testing.assert_allclose(speed, 1.5 * np.linalg.norm(velocity), rtol=1e-12)
    # The poles are stagnation points.
    np.testing.assert_allclose(v_poles, 0.0, atol=1e-12)
    # Far away the free stream is recovered.
    np.testing.assert_allclose(v_far[0], velocity, rtol=1e-8)


# ---------------------------------------------------------------------------------------
# Singular points: finite zero velocity and finite derivatives, for every primitive.


@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _derivatives_at(fields, points, t):
    def one(field, x):
        v = field(x, t)
        # Forward mode w.r.t. x; reverse mode w.r.t. x and every parameter at once (one
        # backward pass through the field, not one per argument: the same derivatives).
        jac_fwd = jax.jacfwd(lambda y: field(y, t))(x)
        grad_params, grad_x = eqx.filter_grad(
            lambda fy: jnp.sum(fy[0](fy[1], t) * jnp.array([0.3, -1.0, 0.7]))
        )((field, x))
        return v, (jac_fwd, grad_x, grad_params)

    return {name: one(fields[name], points[name]) for name in fields}


# Each primitive and a point where it is singular (or, with a core, special).
SINGULAR = {
    "source": (lambda: flowjax.Source([0.1, 0.2, 0.3], 1.5), [0.1, 0.2, 0.3]),
    "source-cored": (lambda: flowjax.Source([0.1, 0.2, 0.3], 1.5, 0.4), [0.1, 0.2, 0.3]),
    "sink": (lambda: flowjax.Sink([0.1, 0.2, 0.3], 1.5), [0.1, 0.2, 0.3]),
    "dipole": (lambda: flowjax.Dipole([-0.3, 0.0, 0.5], [1.0, -0.5, 0.2]), [-0.3, 0.0, 0.5]),
    # A point of the line where `x - p` is exactly along the axis.
    "vortex": (
        lambda: flowjax.LineVortex([0.3, -0.2, 0.0], [0.0, 0.0, 3.0], 2.0),
        [0.3, -0.2, 1.7],
    ),
    "vortex-rankine": (
        lambda: flowjax.LineVortex([0.0, 1.0, 0.0], [0.0, 0.0, 2.0], 2.0, 0.3, "rankine"),
        [0.0, 1.0, -4.0],
    ),
    "vortex-lamb-oseen": (
        lambda: flowjax.LineVortex([0.0, 1.0, 0.0], [0.0, 0.0, 2.0], 2.0, 0.3, "lamb-oseen"),
        [0.0, 1.0, 0.5],
    ),
    "translated-dipole": (
        lambda: flowjax.translate(
            flowjax.Dipole([0.0, 0.0, 0.0], [0.0, 1.0, 0.0]), [1.0, 0.5, 0.0]
        ),
        [1.0, 0.5, 0.0],
    ),
}


# One compiled program holding every primitive, per precision: a program of them all costs
# about what they cost apart (each one's forward and reverse derivatives are most of it),
# but pays XLA's fixed cost per program once. The default suite runs float32, where
# round-off in `x - p` is largest; the slow suite float64.
@parametrize("precision", ["float32", "float64"], default=["float32"])
def test_singular_points_are_finite_zero(precision, request):
    if precision == "float64":
        request.getfixturevalue("x64")
    fields = {name: make() for name, (make, _) in SINGULAR.items()}
    points = {name: jnp.asarray(x, dtype=precision) for name, (_, x) in SINGULAR.items()}
    results = _derivatives_at(fields, points, jnp.asarray(0.0))
    for name, (v, derivatives) in results.items():
        assert np.all(np.asarray(v) == 0), (name, v)
        for leaf in jax.tree_util.tree_leaves(derivatives):
            assert np.all(np.isfinite(np.asarray(leaf))), (name, derivatives)


# float32 by default, where round-off in `x - p` is largest; float64 in the slow suite.
@parametrize("precision", ["float32", "float64"], default=["float32"])
def test_singular_vortex_is_zero_all_along_its_line(precision, request):
    if precision == "float64":
        request.getfixturevalue("x64")
    p, axis = np.array([0.1, 0.2, 0.3]), np.array([1.0, 2.0, 3.0])
    field = flowjax.LineVortex(p.tolist(), axis.tolist(), 2.0)
    s = np.array([-1.3, 0.5, 1.7, 2.9])[:, None]
    on_line = p + s * _unit(axis)  # on the line up to round-off in `x - p`
    np.testing.assert_array_equal(values(field, on_line), 0.0)
    # Just off the line (far above round-off) the vortex is its usual k / rho.
    e1, e2, _ = _perpendicular_basis(axis)
    rho = 1e-4 * np.abs(s)
    near = values(field, on_line + rho * e1)
    np.testing.assert_allclose(near, (2.0 / rho) * e2, rtol=1e-2)


# ---------------------------------------------------------------------------------------
# Uniform and generalized uniform flow (Gates 1994, section 4.3.1).


def test_uniform_is_constant():
    field = flowjax.Uniform([1.0, -2.0, 0.5])
    xs = np.random.default_rng(7).normal(size=(8, 3))
    np.testing.assert_array_equal(values(field, xs, 3.0), np.tile([1.0, -2.0, 0.5], (8, 1)))
    assert np.all(jacobians(field, xs) == 0)


def test_generalized_uniform_nonlinear(x64):
    def fx(y, z, t):
        return jnp.sin(3 * y) * z**2 + t

    def fy(x, z, t):
        return jnp.exp(0.5 * x * z)

    def fz(x, y, t):
        return x**3 * y - jnp.cos(t * y)

    field = flowjax.GeneralizedUniform([0.5, -1.0, 2.0], fx, fy, fz)
    t = 0.8
    xs = np.random.default_rng(8).uniform(-1.5, 1.5, (5, 3))
    v, div, curl = _field_div_curl(field, jnp.asarray(xs), jnp.asarray(t))
    px, py, pz = xs.T
    expected = np.stack(
        [
            0.5 + np.sin(3 * py) * pz**2 + t,
            -1.0 + np.exp(0.5 * px * pz),
            2.0 + px**3 * py - np.cos(t * py),
        ],
        -1,
    )
    np.testing.assert_allclose(v, expected, rtol=1e-12)
    # Each component ignores its own coordinate, so the divergence is exactly zero.
    assert np.all(np.asarray(div) == 0.0)
    # The curl is not: this is a genuinely nonlinear field.
    dvz_dy, dvy_dz = px**3 + t * np.sin(t * py), 0.5 * px * np.exp(0.5 * px * pz)
    dvx_dz, dvz_dx = 2 * np.sin(3 * py) * pz, 3 * px**2 * py
    dvy_dx, dvx_dy = 0.5 * pz * np.exp(0.5 * px * pz), 3 * np.cos(3 * py) * pz**2
    expected_curl = np.stack([dvz_dy - dvy_dz, dvx_dz - dvz_dx, dvy_dx - dvx_dy], -1)
    np.testing.assert_allclose(curl, expected_curl, rtol=1e-12, atol=1e-12)


@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _field_div_curl(field, xs, t):
    return jax.vmap(
        lambda x: (field(x, t), flowjax.divergence(field, x, t), flowjax.curl(field, x, t))
    )(xs)
