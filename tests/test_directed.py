"""The directed flow primitive (Gates 1994, section 4.4.2) and rigid motions of fields."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flowjax

from .helpers import (
    FAST_COMPILE,
    Ramp,
    assert_divergence_free,
    parametrize,
    product,
    values,
)

# Each evaluation is one compiled program per field structure, dtype and number of points.
# Point sets are padded (with their first point) to one of two sizes, and large ones are
# evaluated in chunks of the larger, so that the checks of one primitive share programs
# whatever their point counts.
_SMALL, _LARGE = 32, 1280


def _values(field, points, t=0.0) -> np.ndarray:
    """[`values`][] at `points` (shape `(..., 3)`), evaluated on padded point sets."""
    points = np.asarray(points, dtype=np.float64)
    flat = points.reshape(-1, 3)
    size = _SMALL if len(flat) <= _SMALL else _LARGE
    padded = np.concatenate([flat, np.repeat(flat[:1], -len(flat) % size, axis=0)])
    out = np.concatenate(
        [values(field, chunk, t) for chunk in np.split(padded, len(padded) // size)]
    )
    return out[: len(flat)].reshape(*points.shape[:-1], 3)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _frame(direction):
    """`(e1, e2, e)`: right-handed orthonormal, `e` along `direction`."""
    e = _unit(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(e[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = _unit(np.cross(helper, e))
    return e1, np.cross(e, e1), e


def _cylindrical_points(p, direction, rho, theta, z):
    e1, e2, e = _frame(direction)
    rho, theta, z = (np.asarray(u)[..., None] for u in (rho, theta, z))
    return p + rho * (np.cos(theta) * e1 + np.sin(theta) * e2) + z * e


def _gates_reference(x, p, direction, a, b, c):
    """Gates (1994), eq. 4.4-4.6 with f(r) = 0, in cylindrical coordinates about the axis."""
    e = _unit(direction)
    r = np.asarray(x) - p
    z = r @ e
    r_perp = r - z[..., None] * e
    rho = np.linalg.norm(r_perp, axis=-1)
    r_hat = r_perp / rho[..., None]
    v_r = c * z / ((a + z**2) ** 2 * (b + rho**2))  # eq. 4.4
    v_z = c / (2 * (a + z**2)) * (1 / (rho * (b + rho**2)) - 2 * rho / (b + rho**2) ** 2)  # 4.6
    return v_r[..., None] * r_hat + v_z[..., None] * e  # v_theta = 0, eq. 4.5


def _smooth_reference(rho, z, a, b, c):
    """`(v_rho, v_z)` from the stream function `psi = (c/2) rho^2 exp(-rho^2/b^2 - z^2/a^2)`."""

    # Differentiated by JAX, not by hand, in one small program (not one per operation).
    @jax.jit
    def gradient(rho, z):
        def psi(rho, z):
            return c / 2 * rho**2 * jnp.exp(-(rho**2) / b**2 - z**2 / a**2)

        return jax.vmap(jax.grad(psi, argnums=(0, 1)))(rho, z)

    dpsi_drho, dpsi_dz = gradient(jax.device_put(rho), jax.device_put(z))
    return -np.asarray(dpsi_dz) / rho, np.asarray(dpsi_drho) / rho


# ---------------------------------------------------------------------------------------
# Both profiles.


@product(profile=["smooth", "gates"], precision=["float32", "float64"])
def test_divergence_free_off_axis(profile, precision, request):
    if precision == "float64":
        request.getfixturevalue("x64")
    rng = np.random.default_rng(0)
    p, direction = rng.uniform(-1, 1, 3), rng.normal(size=3)
    field = flowjax.DirectedFlow(p.tolist(), direction.tolist(), 0.7, 1.3, -1.1, profile=profile)
    points = _cylindrical_points(
        p, direction, rng.uniform(0.1, 2.5, 32), rng.uniform(0, 2 * np.pi, 32), rng.normal(size=32)
    )
    assert_divergence_free(field, jnp.asarray(points, dtype=precision))


@pytest.mark.parametrize("profile", ["smooth", "gates"])
def test_direction_is_normalized(profile):
    rng = np.random.default_rng(1)
    p, d = rng.uniform(-1, 1, 3).tolist(), _unit(rng.normal(size=3))
    unit = flowjax.DirectedFlow(p, d.tolist(), 0.8, 1.2, 1.5, profile=profile)
    scaled = flowjax.DirectedFlow(p, (3.7 * d).tolist(), 0.8, 1.2, 1.5, profile=profile)
    points = _cylindrical_points(
        np.asarray(p), d, rng.uniform(0.2, 2, 16), rng.uniform(0, 6, 16), rng.normal(size=16)
    )
    np.testing.assert_allclose(_values(scaled, points), _values(unit, points), rtol=2e-6, atol=1e-7)


# ---------------------------------------------------------------------------------------
# The gates profile: eq. 4.4-4.6 exactly.


def test_gates_matches_thesis_equations(x64):
    rng = np.random.default_rng(2)
    for _ in range(3):
        p, direction = rng.uniform(-1, 1, 3), rng.normal(size=3) * rng.uniform(0.5, 2)
        a, b, c = rng.uniform(0.3, 2.0), rng.uniform(0.3, 2.0), rng.uniform(-2, 2)
        field = flowjax.DirectedFlow(p.tolist(), direction.tolist(), a, b, c, profile="gates")
        points = _cylindrical_points(
            p, direction, rng.uniform(0.05, 3, 24), rng.uniform(0, 6.3, 24), 2 * rng.normal(size=24)
        )
        np.testing.assert_allclose(
            _values(field, points), _gates_reference(points, p, direction, a, b, c), rtol=1e-12
        )


@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _value_and_derivatives(field, x):
    v = field(x)
    jac_fwd, jac_rev = jax.jacfwd(field)(x), jax.jacrev(field)(x)
    grad_params = eqx.filter_grad(lambda f: jnp.sum(f(x) * jnp.array([1.0, -0.5, 2.0])))(field)
    return v, (jac_fwd, jac_rev, grad_params)


# float32 by default, where round-off in `x - p` is largest; float64 in the slow suite.
@parametrize("precision", ["float32", "float64"], default=["float32"])
def test_gates_is_finite_zero_on_axis(precision, request):
    if precision == "float64":
        request.getfixturevalue("x64")
    # Points where `x - p` is exactly along the axis, the origin included.
    field = flowjax.DirectedFlow([0.3, -0.2, 0.1], [0.0, 0.0, 2.0], 0.5, 0.8, 1.2, profile="gates")
    for x in ([0.3, -0.2, 0.1], [0.3, -0.2, 1.6], [0.3, -0.2, -0.9]):
        v, derivatives = _value_and_derivatives(field, jnp.asarray(x, dtype=precision))
        assert np.all(np.asarray(v) == 0)
        for leaf in jax.tree_util.tree_leaves(derivatives):
            assert np.all(np.isfinite(np.asarray(leaf)))


@parametrize("precision", ["float32", "float64"], default=["float32"])
def test_gates_is_zero_all_along_its_axis(precision, request):
    if precision == "float64":
        request.getfixturevalue("x64")
    p, d = np.array([0.1, 0.2, 0.3]), _unit([1.0, 2.0, 3.0])
    field = flowjax.DirectedFlow(p.tolist(), d.tolist(), 1.0, 1.0, 1.0, profile="gates")
    on_axis = p + np.array([-1.1, 0.5, 1.7])[:, None] * d  # up to round-off in `x - p`
    np.testing.assert_array_equal(_values(field, on_axis), 0.0)


# ---------------------------------------------------------------------------------------
# The smooth profile.


def test_smooth_matches_stream_function(x64):
    rng = np.random.default_rng(3)
    p, direction = rng.uniform(-1, 1, 3), rng.normal(size=3)
    a, b, c = 0.7, 1.4, -0.9
    field = flowjax.DirectedFlow(p.tolist(), direction.tolist(), a, b, c)
    rho, theta, z = rng.uniform(0.05, 3, 24), rng.uniform(0, 6.3, 24), 1.5 * rng.normal(size=24)
    v = _values(field, _cylindrical_points(p, direction, rho, theta, z))
    e1, e2, e = _frame(direction)
    r_hat = np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2
    v_rho, v_z = _smooth_reference(rho, z, a, b, c)
    np.testing.assert_allclose(v, v_rho[:, None] * r_hat + v_z[:, None] * e, rtol=1e-12, atol=1e-14)


def test_smooth_speed_c_at_origin_and_decays(x64):
    p, d, a, b, c = np.array([0.2, 0.1, -0.4]), _unit([1.0, -1.0, 0.5]), 0.6, 0.9, 1.7
    field = flowjax.DirectedFlow(p.tolist(), d.tolist(), a, b, c)
    np.testing.assert_allclose(_values(field, p), c * d, rtol=1e-12)
    # Along the axis: c exp(-z^2 / a^2) along the direction, decreasing in |z|.
    z = np.linspace(0, 4 * a, 9)
    along = _values(field, p + z[:, None] * d)
    np.testing.assert_allclose(along, c * np.exp(-((z / a) ** 2))[:, None] * d, rtol=1e-12)
    speed = np.linalg.norm(along, axis=-1)
    assert np.all(np.diff(speed) < 0)
    # Across the axis: decreasing out to rho = b (where v_z changes sign), then tiny.
    rho = np.linspace(0, 0.95 * b, 8)
    across = np.linalg.norm(_values(field, _cylindrical_points(p, d, rho, 0.3, 0.0)), axis=-1)
    assert np.all(np.diff(across) < 0)
    far = _cylindrical_points(
        p, d, np.array([5 * b, 0.0, 4 * b]), 1.0, np.array([0.0, 5 * a, 4 * a])
    )
    assert np.max(np.abs(_values(field, far))) < 1e-6 * c


def _max_speed_on_grid(b_over_a):
    a, c = 0.5, 1.3
    b = b_over_a * a
    p, d = np.array([0.1, 0.0, -0.2]), _unit([0.0, 1.0, 1.0])
    field = flowjax.DirectedFlow(p.tolist(), d.tolist(), a, b, c)
    # The field is axisymmetric: a dense grid on a half-plane through the axis is enough.
    rho, z = np.meshgrid(np.linspace(0, 3 * b, 241), np.linspace(-3 * a, 3 * a, 241))
    speed = np.linalg.norm(_values(field, _cylindrical_points(p, d, rho, 0.0, z)), axis=-1)
    return speed.max() / c


@pytest.mark.parametrize(
    "b_over_a",
    [
        0.25,
        1.0,
        3.0,
        5.0,
        5.3,
    ],
)
def test_smooth_speed_is_largest_at_origin(b_over_a, x64):
    assert _max_speed_on_grid(b_over_a) <= 1 + 1e-12


def test_smooth_speed_is_not_largest_at_origin_beyond_the_documented_ratio(x64):
    # The docstring promises the maximum at the origin for b <= 5 a only: at b = 6 a an
    # off-axis maximum of about 1.12 c appears near rho = 0.7 b, z = 0.7 a.
    assert _max_speed_on_grid(6.0) > 1.05


def test_smooth_is_smooth_on_axis(x64):
    p, d = np.array([0.0, 0.3, 0.1]), _unit([1.0, 0.2, -0.4])
    field = flowjax.DirectedFlow(p.tolist(), d.tolist(), 0.8, 0.6, 1.1)
    on_axis = p + np.array([0.0, 0.3, -0.5])[:, None] * d
    e1, _, _ = _frame(d)
    # Every derivative is finite at the origin and on the axis, and the field is
    # continuous across the axis: J changes by O(offset) just off it. (One program, for
    # the point and its derivatives, at each point.)
    points = np.concatenate([p[None], on_axis, on_axis + 1e-9 * e1])
    derivatives = [_value_and_derivatives(field, jax.device_put(x))[1] for x in points]
    for leaf in jax.tree_util.tree_leaves(derivatives):
        assert np.all(np.isfinite(np.asarray(leaf)))
    j = np.stack([np.asarray(jac_fwd) for jac_fwd, _, _ in derivatives])
    j_on, j_near = j[1:4], j[4:]
    np.testing.assert_allclose(j_on, j_near, atol=1e-7)


@pytest.mark.parametrize("z0", [0.0, 0.4, -1.1])
def test_smooth_net_flux_through_perpendicular_plane_is_zero(z0, x64):
    p, d, a, b, c = np.array([0.3, -0.1, 0.2]), _unit([0.5, 1.0, -0.3]), 0.7, 0.9, 2.0
    field = flowjax.DirectedFlow(p.tolist(), d.tolist(), a, b, c)
    # Gauss-Legendre in rho on [0, 8 b] (the Gaussian tail beyond is below round-off),
    # trapezoid in theta.
    nodes, weights = np.polynomial.legendre.leggauss(160)
    rho, w_rho = 4 * b * (nodes + 1), 4 * b * weights
    theta = np.arange(8) * (2 * np.pi / 8)
    rho_g, theta_g = np.meshgrid(rho, theta, indexing="ij")
    v_axial = _values(field, _cylindrical_points(p, d, rho_g, theta_g, z0)) @ d
    area = (w_rho * rho)[:, None] * (2 * np.pi / 8)
    flux, total = np.sum(area * v_axial), np.sum(area * np.abs(v_axial))
    assert total > 0.1 * c * b**2
    assert abs(flux) < 1e-10 * total


# ---------------------------------------------------------------------------------------
# Rigid motions.


def test_rotation_matrix_matches_scipy(x64):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(4)
    axes = rng.normal(size=(5, 3)) * rng.uniform(0.3, 3, (5, 1))
    angles = rng.uniform(-4, 4, 5)
    # All five in one compiled call (eagerly, each operation would compile on its own).
    got = jax.jit(jax.vmap(flowjax.rotation_matrix))(jax.device_put(axes), jax.device_put(angles))
    for axis, angle, matrix in zip(axes, angles, np.asarray(got)):
        expected = Rotation.from_rotvec(_unit(axis) * angle).as_matrix()
        np.testing.assert_allclose(matrix, expected, rtol=1e-12, atol=1e-14)


# The moving rigid motion of either profile runs the same code; the default suite moves the
# smooth one, in float32 (the gates profile's divergence is `test_divergence_free_off_axis`'s).
@parametrize(
    "profile, precision",
    [("smooth", "float32"), ("gates", "float64")],
    default=[("smooth", "float32")],
)
def test_rigid_motion_keeps_divergence_zero(profile, precision, request):
    from scipy.spatial.transform import Rotation

    if precision == "float64":
        request.getfixturevalue("x64")
    p, d = np.array([0.2, 0.0, 0.1]), np.array([0.0, 0.0, 1.0])
    inner = flowjax.DirectedFlow(p.tolist(), d.tolist(), 0.8, 1.1, 1.3, profile=profile)
    moved = flowjax.RigidMotion(
        inner,
        Ramp([0.1, -0.3, 0.2], [0.5, 0.2, -0.1]),
        [1.0, 2.0, -0.5],
        Ramp(0.4, 1.3),
        [0.3, 0.3, -0.2],
    )
    t = 0.6
    # Points off the moved axis: pick them in the primitive's frame, then move them.
    rng = np.random.default_rng(5)
    local = _cylindrical_points(
        p, d, rng.uniform(0.2, 2, 16), rng.uniform(0, 6.3, 16), rng.normal(size=16)
    )
    rot = Rotation.from_rotvec(_unit([1.0, 2.0, -0.5]) * (0.4 + 1.3 * t)).as_matrix()
    center, shift = (
        np.array([0.3, 0.3, -0.2]),
        np.array([0.1, -0.3, 0.2]) + t * np.array([0.5, 0.2, -0.1]),
    )
    points = (local - center) @ rot.T + center + shift
    assert_divergence_free(moved, jnp.asarray(points, dtype=precision), t)
    # The moved field is the rotated velocity of the original at the original point.
    np.testing.assert_allclose(
        _values(moved, points, t), _values(inner, local, t) @ rot.T, rtol=1e-4, atol=1e-5
    )


# The rotation is the same code for either profile (the field is moved, not changed): the
# default suite turns the smooth one, the slow suite the gates one too.
@parametrize("profile", ["smooth", "gates"], default=["smooth"])
def test_rotating_z_directed_flow_about_y_points_it_along_x(profile, x64):
    from scipy.spatial.transform import Rotation

    a, b, c = 0.6, 0.9, 1.4
    p = np.array([0.3, -0.4, 0.5])
    along_z = flowjax.DirectedFlow(p.tolist(), [0.0, 0.0, 1.0], a, b, c, profile=profile)
    rng = np.random.default_rng(6)
    # About an axis through the primitive's origin: the same primitive, pointing along x.
    along_x = flowjax.DirectedFlow(p.tolist(), [1.0, 0.0, 0.0], a, b, c, profile=profile)
    turned = flowjax.rotate(along_z, [0.0, 1.0, 0.0], np.pi / 2, center=p.tolist())
    points = _cylindrical_points(
        p, [1.0, 0.0, 0.0], rng.uniform(0.2, 2, 16), rng.uniform(0, 6.3, 16), rng.normal(size=16)
    )
    np.testing.assert_allclose(_values(turned, points), _values(along_x, points), rtol=1e-10)
    # About the world origin: the origin of the primitive turns too.
    moved_p = Rotation.from_rotvec([0.0, np.pi / 2, 0.0]).apply(p)
    along_x = flowjax.DirectedFlow(moved_p.tolist(), [1.0, 0.0, 0.0], a, b, c, profile=profile)
    turned = flowjax.rotate(along_z, [0.0, 1.0, 0.0], np.pi / 2)
    points = points - p + moved_p
    np.testing.assert_allclose(_values(turned, points), _values(along_x, points), rtol=1e-10)


def test_time_varying_translation_moves_the_pattern(x64):
    p, d = np.array([0.0, 0.2, -0.1]), [0.3, 1.0, 0.2]
    field = flowjax.DirectedFlow(p.tolist(), d, 0.7, 0.8, 1.5)
    velocity = np.array([0.5, -0.2, 1.0])
    moving = flowjax.translate(field, lambda t: jnp.asarray(velocity) * t)
    points = np.random.default_rng(7).uniform(-1.5, 1.5, (16, 3))
    for t in (0.0, 0.5, 1.3):
        moved = flowjax.DirectedFlow((p + velocity * t).tolist(), d, 0.7, 0.8, 1.5)
        np.testing.assert_allclose(
            _values(moving, points, t), _values(moved, points, t), rtol=1e-12
        )
        np.testing.assert_allclose(
            _values(moving, points, t), _values(field, points - velocity * t, t), rtol=1e-12
        )
    # A trainable time-varying translation behaves the same.
    ramp = flowjax.translate(field, Ramp([0.0, 0.0, 0.0], velocity.tolist()))
    np.testing.assert_allclose(_values(ramp, points, 1.3), _values(moving, points, 1.3), rtol=1e-12)
