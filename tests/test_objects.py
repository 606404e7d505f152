"""Flow around objects (Gates 1994, section 5.3): the sphere against the textbook potential
flow, and the Rankine ovoid against an independent solution of its stream function."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

import flowjax


def _frame(e):
    """An orthonormal frame (e, p, q) with e the given unit vector."""
    e = np.asarray(e, float) / np.linalg.norm(e)
    p = np.cross(e, [0.3, 0.5, 0.8])
    p /= np.linalg.norm(p)
    return e, p, np.cross(e, p)


def sphere_velocity(x, c, a, u):
    # Potential flow past a sphere in spherical coordinates about the stream axis:
    # u_r = U cos(th) (1 - a^3 / r^3), u_th = -U sin(th) (1 + a^3 / (2 r^3)).
    speed = np.linalg.norm(u)
    e, _, _ = _frame(u)
    r_vec = x - c
    r = np.linalg.norm(r_vec, axis=-1, keepdims=True)
    er = r_vec / r
    cos = er @ e
    # The unit vector of increasing theta (away from the upstream... downstream axis e).
    eth = cos[:, None] * er - e
    eth /= np.linalg.norm(eth, axis=-1, keepdims=True)
    sin = np.sqrt(1 - cos**2)
    ur = speed * cos * (1 - a**3 / r[:, 0] ** 3)
    uth = -speed * sin * (1 + a**3 / (2 * r[:, 0] ** 3))
    return ur[:, None] * er + uth[:, None] * eth


# The flow built and evaluated in one program per stream structure: eagerly, each
# operation of its construction would be compiled on its own.
@eqx.filter_jit
def _sphere_flow(center, radius, velocity, points, t):
    flow = flowjax.flow_around_sphere(center, radius, velocity)
    divergence = jax.vmap(lambda x: flowjax.divergence(flow, x, t))(points)
    return flowjax.sample(flow, points, t), divergence


def test_sphere_is_textbook_potential_flow(x64):
    c, a, u = np.array([0.3, -0.2, 0.5]), 0.7, np.array([0.4, -1.0, 0.6])
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    x = c + d / np.linalg.norm(d, axis=-1, keepdims=True) * rng.uniform(a, 4 * a, (200, 1))
    # On the surface: no flow through it, slip speed (3/2) U sin(theta), stagnation at
    # the poles; far away, the free stream; divergence-free outside. Every point is
    # sampled at once (one compiled program).
    n = d / np.linalg.norm(d, axis=-1, keepdims=True)
    speed = np.linalg.norm(u)
    poles = np.stack([c + a * u / speed, c - a * u / speed])
    far = c + 1e3 * n[:1]
    velocities, div = _sphere_flow(c, a, u, np.concatenate([x, c + a * n, poles, far]), 0.0)
    v, vs, v_poles, v_far = np.split(np.asarray(velocities), [200, 400, 402])
    np.testing.assert_allclose(v, sphere_velocity(x, c, a, u), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.sum(vs * n, -1), 0.0, atol=1e-12 * speed)
    sin = np.sqrt(1 - (n @ (u / speed)) ** 2)
    np.testing.assert_allclose(np.linalg.norm(vs, axis=-1), 1.5 * speed * sin, atol=1e-12)
    np.testing.assert_allclose(v_poles, 0.0, atol=1e-12)
    np.testing.assert_allclose(v_far[0], u, rtol=1e-8)
    assert np.max(np.abs(np.asarray(div)[:200])) < 1e-12


# Slow: a keyframed stream; the sphere's flow is checked by default in a steady
# one (test_sphere_is_textbook_potential_flow).
@pytest.mark.slow
def test_sphere_follows_a_time_varying_stream():
    u = flowjax.Keyframes([0.0, 1.0], [[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]], "linear")
    rng = np.random.default_rng(1)
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    # The surface and a point far away, together (one compiled program for every time).
    points = np.concatenate([0.5 * n, [[0.0, 0.0, 400.0]]])
    for t in (0.0, 0.3, 1.0):
        vs = np.asarray(_sphere_flow(np.zeros(3), 0.5, u, points, jnp.asarray(t))[0])
        np.testing.assert_allclose(np.sum(vs[:-1] * n, -1), 0.0, atol=1e-5)
    np.testing.assert_allclose(vs[-1], [0.0, 2.0, 0.0], atol=1e-5)  # at t = 1


def _reference_size(speed, m, sep):
    # Independently of the library: the stagnation point balances the stream, source
    # and sink on the axis, and the midplane radius solves psi = 0 with the Stokes
    # stream function psi = U rho^2 / 2 - m (cos th_1 - cos th_2).
    d = sep / 2
    half = scipy.optimize.brentq(
        lambda z: speed - m / (z - d) ** 2 + m / (z + d) ** 2, d + 1e-12, 1e3
    )
    radius = scipy.optimize.brentq(
        lambda r: speed * r**2 / 2 - 2 * m * d / np.sqrt(r**2 + d**2), 1e-12, 1e3
    )
    return half, radius


def _psi(z, rho, speed, m, d):
    return speed * rho**2 / 2 - m * (
        (z + d) / np.hypot(rho, z + d) - (z - d) / np.hypot(rho, z - d)
    )


# Compiled: eagerly, every operation of the argument checks and the scaling around the
# solvers is a program of its own. The parameters are arguments, so every case below
# shares one program per function (their checks run compiled, as `error_if`; the eager
# checks are test_bad_arguments_are_named's).
_size = jax.jit(flowjax.rankine_body_size)
_parameters = jax.jit(flowjax.rankine_body_parameters)
_radius = jax.jit(flowjax.rankine_body_radius)


# The body built and sampled in one program, as a fit builds it from traced parameters:
# eagerly, each operation of its construction and checks would be compiled on its own.
@jax.jit
def _rankine_velocity(center, velocity, m, sep, points):
    return flowjax.sample(flowjax.rankine_body(center, velocity, m, sep), points)


@pytest.mark.parametrize("speed, m, sep", [(1.0, 0.5, 1.0), (2.0, 0.01, 1.5), (0.5, 3.0, 0.2)])
def test_rankine_size_matches_independent_solution(speed, m, sep, x64):
    half, radius = _size(speed, m, sep)
    ref_half, ref_radius = _reference_size(speed, m, sep)
    np.testing.assert_allclose([half, radius], [ref_half, ref_radius], rtol=1e-10)
    # The field stagnates at the body's ends.
    ends = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]) * float(half)
    v_ends = _rankine_velocity(np.zeros(3), np.array([speed, 0.0, 0.0]), m, sep, ends)
    np.testing.assert_allclose(v_ends, 0.0, atol=1e-9 * speed)
    # The inverse gives the parameters back.
    m_back, sep_back = _parameters(speed, half, radius)
    np.testing.assert_allclose([m_back, sep_back], [m, sep], rtol=1e-8)


def test_rankine_surface_is_a_stream_surface(x64):
    # Placed off the origin with its axis along an oblique stream: at points of the
    # computed profile, psi = 0 and the velocity has no component normal to the body.
    center, velocity, m, sep = (
        np.array([1.0, -0.5, 2.0]),
        np.array([0.6, 0.0, -0.8]) * 1.5,
        0.4,
        0.8,
    )
    speed, d = 1.5, sep / 2
    half, radius = _size(speed, m, sep)
    z = np.linspace(-0.98, 0.98, 41) * float(half)
    # With a point just past the body's end, in the same call (one program, not two).
    rho, beyond = np.split(
        np.asarray(_radius(speed, m, sep, np.append(z, 1.01 * float(half)))), [41]
    )
    assert np.all(rho > 0) and rho.max() <= float(radius) * (1 + 1e-12)
    np.testing.assert_allclose(rho[20], radius, rtol=1e-12)
    np.testing.assert_allclose(_psi(z, rho, speed, m, d), 0.0, atol=1e-12)
    assert float(beyond[0]) == 0.0
    # Normal to the surface psi(z, rho) = 0 in the meridian plane: grad psi.
    h = 1e-6
    dz = (_psi(z + h, rho, speed, m, d) - _psi(z - h, rho, speed, m, d)) / (2 * h)
    dr = (_psi(z, rho + h, speed, m, d) - _psi(z, rho - h, speed, m, d)) / (2 * h)
    e, p, q = _frame(velocity)
    rng = np.random.default_rng(2)
    phi = rng.uniform(0, 2 * np.pi, z.size)
    radial = np.cos(phi)[:, None] * p + np.sin(phi)[:, None] * q
    x = center + z[:, None] * e + rho[:, None] * radial
    normal = dz[:, None] * e + dr[:, None] * radial
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    v = np.asarray(_rankine_velocity(center, velocity, m, sep, x))
    assert np.max(np.abs(np.sum(v * normal, -1))) / speed < 1e-7
    # It is not a trivially slow surface: fluid slides along it at about the stream speed.
    assert np.min(np.linalg.norm(v, axis=-1)[5:-5]) > 0.5 * speed


@pytest.mark.slow
def test_particles_go_around_the_body():
    # Figure 5.1: fluid from upstream passes around the object and never enters it.
    speed, m, sep = 1.0, 0.3, 1.0
    flow = flowjax.rankine_body([0.0, 0.0, 0.0], [speed, 0.0, 0.0], m, sep)
    half, radius = (float(v) for v in flowjax.rankine_body_size(speed, m, sep))
    y = np.linspace(0.05, 1.5, 30)
    x0 = np.stack([np.full_like(y, -3.0), y, 0.2 * y], -1)
    xs = np.asarray(flowjax.advect(flow, x0, 0.0, 0.02, 300))
    z = xs[..., 0]
    rho = np.hypot(xs[..., 1], xs[..., 2])
    inside = np.abs(z) < half
    body = np.asarray(flowjax.rankine_body_radius(speed, m, sep, jnp.asarray(z[inside])))
    assert np.all(rho[inside] >= body * (1 - 1e-3))
    assert np.all(z[-1] > half)  # all passed the body


@pytest.mark.slow
def test_rankine_size_gradients_match_finite_differences(x64):
    def size(params):
        return jnp.stack(flowjax.rankine_body_size(*params))

    def inverse(params):
        return jnp.stack(flowjax.rankine_body_parameters(*params))

    for fn, p in ((size, np.array([1.3, 0.4, 0.9])), (inverse, np.array([1.3, 1.2, 0.5]))):
        jac = np.asarray(jax.jacrev(fn)(jnp.asarray(p)))
        h = 1e-6
        fd = np.stack(
            [(np.asarray(fn(p + h * e)) - np.asarray(fn(p - h * e))) / (2 * h) for e in np.eye(3)],
            axis=1,
        )
        np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-9)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="radius"):
        flowjax.flow_around_sphere([0.0, 0.0, 0.0], 0.0, [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="center"):
        flowjax.flow_around_sphere([0.0, 0.0], 1.0, [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="velocity"):
        flowjax.flow_around_sphere([0.0, 0.0, 0.0], 1.0, [1.0, 0.0])
    with pytest.raises(ValueError, match="velocity"):
        flowjax.rankine_body([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 1.0, 1.0)
    with pytest.raises(ValueError, match="strength"):
        flowjax.rankine_body([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], -1.0, 1.0)
    with pytest.raises(ValueError, match="separation"):
        flowjax.rankine_body_size(1.0, 1.0, 0.0)
    with pytest.raises(ValueError, match="radius"):
        flowjax.rankine_body_parameters(1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="speed"):
        flowjax.rankine_body_parameters(float("nan"), 1.0, 0.5)
