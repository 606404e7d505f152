"""`flowjax.SplineFlow` (Gates 1994, eq. 4.17): divergence-free at any quadrature order,
flow along the curve at the requested speed, convergence in the order, streamlines that
follow the curve, gradients against finite differences, and no NaN on degenerate curves."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.interpolate

import flowjax

from .helpers import DIV_RTOL, central_difference_gradient, default_float, parametrize


def _random_spline(rng, n=6, closed=False):
    # A wandering curve: steps of about unit length in random directions.
    steps = rng.normal(size=(n, 3))
    steps /= np.linalg.norm(steps, axis=1, keepdims=True)
    # (On the device by `jax.device_put`: an eager `jnp.asarray` compiles a conversion.)
    points = np.cumsum(steps, axis=0).astype(default_float())
    return flowjax.BSpline(jax.device_put(points), closed=closed)


def _arc_points(n=9, radius=2.0, sweep=1.5 * np.pi):
    angle = np.linspace(0.0, sweep, n)
    return radius * np.stack([np.cos(angle), np.sin(angle), np.zeros(n)], 1)


def _loop_points(n=12, radius=2.0):
    angle = 2 * np.pi * np.arange(n) / n
    return radius * np.stack([np.cos(angle), np.sin(angle), np.zeros(n)], 1)


@eqx.filter_jit
def _sample(field, points):
    return jax.vmap(field)(points)


# A compiled program per flow structure and number of points: point sets are padded (with
# their first point) to a multiple of this, so that the checks of one flow share one.
_BLOCK = 32


def _velocities(flow, points) -> np.ndarray:
    """The velocities of `flow` at `points` (shape `(n, 3)`), as NumPy."""
    points = np.asarray(points, dtype=np.float64)
    padded = np.concatenate([points, np.repeat(points[:1], -len(points) % _BLOCK, axis=0)])
    return np.asarray(_sample(flow, jax.device_put(padded)))[: len(points)]


@eqx.filter_jit
def _sample_each(flows, points):
    return [jax.vmap(flow)(points) for flow in flows]


@eqx.filter_jit
def _relative_divergences(fields, points):
    """`|tr J| / |J|_F` of each of `fields` at `points`, in one program: round-off in the
    trace is measured against the size of the entries."""

    def one(field, x):
        jac = jax.jacfwd(field)(x)
        return jnp.abs(jnp.trace(jac)) / (jnp.linalg.norm(jac) + 1e-30)

    return [jax.vmap(lambda x, f=f: one(f, x))(points) for f in fields]


def _scipy_curve(spline) -> scipy.interpolate.BSpline:
    # The curve from scipy: no compilation, and an independent evaluation.
    cp = np.asarray(spline.control_points)
    if spline.closed:
        cp = np.concatenate([cp, cp[:3]])
    return scipy.interpolate.BSpline(np.asarray(spline.knots), cp, 3)


def _distance_to_curve(spline, points, samples=4000):
    lo, hi = (float(d) for d in np.asarray(spline.knots)[[3, -4]])
    curve = _scipy_curve(spline)(np.linspace(lo, hi, samples))
    diff = np.asarray(points)[:, None, :] - curve[None, :, :]
    return np.min(np.linalg.norm(diff, axis=-1), axis=1)


# ---------------------------------------------------------------------------------------
# Divergence.


# Both profiles are checked in one program (each profile is a public feature, and the
# gates profile's only default-tier check is this one); the order and the precision are
# values of the same quadrature, so the default suite runs one of them (the lowest order,
# in float32, where round-off is largest) and the slow suite the rest.
@parametrize(
    "order, dtype",
    [(1, "float32"), (5, "float32"), (1, "float64"), (5, "float64")],
    default=[(1, "float32")],
)
def test_divergence_free_at_any_order(request, order, dtype):
    # The discrete field is a finite sum of divergence-free directed flows, so it is exactly
    # divergence-free at every order, however poorly the quadrature resolves the curve.
    if dtype == "float64":
        request.getfixturevalue("x64")
    precision = jnp.dtype(dtype)
    rng = np.random.default_rng(order)
    n = 6
    spline = _random_spline(rng, n)
    flows = [
        flowjax.SplineFlow(
            spline,
            strength=rng.uniform(0.5, 2.0, n),
            radius=rng.uniform(0.3, 1.0, n),
            axial_extent=rng.uniform(0.3, 1.0, n),
            order=order,
            profile=profile,
        )
        for profile in ("smooth", "gates")
    ]
    assert all(f.spline.control_points.dtype == precision == default_float() for f in flows)
    points = np.asarray(spline.control_points)[1:-1].mean(0) + rng.normal(size=(32, 3))
    for profile, rel in zip(
        ("smooth", "gates"),
        _relative_divergences(flows, jax.device_put(points.astype(precision))),
    ):
        rel = np.asarray(rel)
        assert np.all(np.isfinite(rel)), profile
        assert rel.max() <= DIV_RTOL[precision], (profile, rel.max())


# A closed loop runs the same quadrature as an open curve, of its wrapped control points:
# the default suite checks the divergence on open curves (above) and the closed loop's flow
# in `test_closed_spline_flow_circulates`; this closed loop of strengths of either sign runs
# in the slow suite.
@pytest.mark.slow
def test_divergence_free_closed_loop_per_point_strength(x64):
    rng = np.random.default_rng(3)
    spline = flowjax.BSpline(_loop_points(8) + 0.3 * rng.normal(size=(8, 3)), closed=True)
    flow = flowjax.SplineFlow(spline, strength=rng.uniform(-1, 2, 8), radius=0.6, order=2)
    (rel,) = _relative_divergences([flow], jnp.asarray(2.5 * rng.normal(size=(32, 3))))
    rel = np.asarray(rel)
    assert rel.max() <= DIV_RTOL[jnp.dtype("float64")], rel.max()


# ---------------------------------------------------------------------------------------
# Speed and direction along a straight spline.


def test_straight_spline_flows_at_strength_along_the_curve(x64):
    rng = np.random.default_rng(4)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    n, strength = 12, 1.7
    origin = np.array([0.5, -1.0, 2.0])
    spline = flowjax.BSpline(origin + np.arange(n)[:, None] * d)
    # Given per control point (all equal), as in the next test, so that the two share a
    # compiled program; scalar strengths are taken by the tests further down.
    flow = flowjax.SplineFlow(spline, strength=np.full(n, strength), radius=0.4, order=4)
    # The curve runs from P1 to P_{n-2}; stay a few radii away from its ends.
    s = np.linspace(3.0, n - 4.0, 25)
    on_curve = origin + s[:, None] * d
    v = _velocities(flow, on_curve)
    speed = np.linalg.norm(v, axis=1)
    np.testing.assert_allclose(speed, strength, rtol=2e-3)
    # Tangent to the curve (exactly, by symmetry, up to round-off).
    np.testing.assert_allclose(np.linalg.norm(np.cross(v, d), axis=1) / speed, 0, atol=1e-12)
    assert np.all(v @ d > 0)
    # Slower away from the curve, and still along it, inside the radius; far away, nothing.
    side = np.cross(d, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    for offset, lo, hi in [(0.1, 0.8, 0.99), (0.25, 0.3, 0.8)]:
        vo = _velocities(flow, on_curve + offset * side)
        np.testing.assert_array_less(lo * strength, vo @ d)
        np.testing.assert_array_less(vo @ d, hi * strength)
    far = _velocities(flow, on_curve + 5.0 * side)
    assert np.abs(far).max() < 1e-8


def test_per_point_strength_sets_the_speed_locally(x64):
    n = 12  # the curve runs from x = 1 to x = 10
    d = np.array([1.0, 0.0, 0.0])
    spline = flowjax.BSpline(np.arange(n)[:, None] * d)
    base = flowjax.SplineFlow(spline, strength=np.ones(n), radius=0.4, order=4)
    # Double the strength on the second half of the curve's control points (x >= 6). The
    # points are 2.5 and 3.5 away from the change, several axial extents (0.4).
    doubled = flowjax.SplineFlow(
        spline, strength=np.where(np.arange(n) < n // 2, 1.0, 2.0), radius=0.4, order=4
    )
    first = np.array([[2.5, 0, 0], [2.5, 0.1, 0]])
    second = np.array([[8.5, 0, 0], [8.5, 0.1, 0]])
    for pts, ratio in [(first, 1.0), (second, 2.0)]:
        vb = np.linalg.norm(_velocities(base, pts), axis=1)
        vd = np.linalg.norm(_velocities(doubled, pts), axis=1)
        np.testing.assert_allclose(vd / vb, ratio, rtol=1e-2)


# ---------------------------------------------------------------------------------------
# Quadrature order.


# Slow: convergence in the quadrature order; the default suite checks divergence at any
# order (test_divergence_free_at_any_order) and the flow along a curve at the default one.
@pytest.mark.slow
@pytest.mark.parametrize("profile", ["smooth", "gates"])
def test_field_converges_with_order(x64, profile):
    spline = flowjax.BSpline(_arc_points())
    rng = np.random.default_rng(5)
    # Points around the curve, a little off it (the gates profile is singular on it).
    u = rng.uniform(0.5, 5.5, 40)
    pos, tangent = _scipy_curve(spline)(u), _scipy_curve(spline).derivative()(u)
    off = rng.normal(size=(40, 3))
    off -= np.sum(off * tangent, 1, keepdims=True) * tangent / np.sum(tangent**2, 1)[:, None]
    off *= rng.uniform(0.15, 0.6, (40, 1)) / np.linalg.norm(off, axis=1, keepdims=True)
    points = jax.device_put(pos + off)
    orders = (2, 4, 8) if profile == "smooth" else (2, 4, 8, 16)
    flows = [flowjax.SplineFlow(spline, 1.0, radius=0.5, order=k, profile=profile) for k in orders]
    # The orders in one compiled program.
    fields = dict(zip(orders, (np.asarray(v) for v in _sample_each(flows, points))))
    errors = [np.abs(fields[k] - fields[2 * k]).max() for k in orders[:-1]]
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    if profile == "smooth":
        # A smooth integrand: Gauss-Legendre converges fast.
        assert all(b < 0.2 * a for a, b in zip(errors, errors[1:])), errors
        assert errors[-1] < 2e-3 * np.abs(fields[orders[-1]]).max(), errors
    else:
        # Each node's field is singular along its own axis (v_z ~ 1 / rho), and the
        # tangent lines of a curved spline sweep through the points: slower, but converging.
        assert errors[-1] < 0.2 * errors[0], errors


# ---------------------------------------------------------------------------------------
# Streamlines follow the curve.


def _trace(field, x0, dt, steps, at=None):
    """The RK4 path from `x0`; with `at`, also the velocities there, from the same program
    (one compilation for a test that needs both)."""

    @eqx.filter_jit
    def run(field, x0, at):
        def step(x, _):
            x = flowjax._advect.rk4_step(field, x, 0.0, dt)
            return x, x

        path = jax.lax.scan(step, x0, None, length=steps)[1]
        return path, None if at is None else jax.vmap(field)(at)

    path, v = jax.tree.map(np.asarray, run(field, x0, at))
    return path if at is None else (path, v)


def test_streamline_follows_a_circular_arc(x64):
    radius = 0.5
    spline = flowjax.BSpline(_arc_points())
    flow = flowjax.SplineFlow(spline, strength=1.0, radius=radius, order=4)
    x0 = jax.device_put(_scipy_curve(spline)(0.3))
    path = _trace(flow, x0, 0.02, 300)  # about 6 units of arc, stopping short of the end
    travelled = np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))
    assert travelled > 4.0
    assert _distance_to_curve(spline, path).max() < 0.1 * radius


def test_closed_spline_flow_circulates(x64):
    radius = 0.5
    spline = flowjax.BSpline(_loop_points(), closed=True)
    flow = flowjax.SplineFlow(spline, strength=1.0, radius=radius, order=4)

    # The loop and its tangent from scipy, at Gauss-Legendre nodes (8 per unit segment):
    # only the flow is evaluated by the program.
    nodes, weights = np.polynomial.legendre.leggauss(8)
    segments = len(_loop_points())
    u = (np.arange(segments)[:, None] + (nodes + 1) / 2).ravel()
    w = np.tile(weights / 2, segments)
    pos, tangent = _scipy_curve(spline)(u), _scipy_curve(spline).derivative()(u)
    length, start = np.sum(w * np.linalg.norm(tangent, axis=1)), pos[0]
    # The path of a particle from a point of the loop, and the velocities on the loop.
    path, v = _trace(flow, jax.device_put(start), 0.05, int(1.1 * length / 0.05), pos)
    circulation = np.sum(w * np.sum(v * tangent, axis=1))
    # The circulation round the loop is about strength times its length.
    np.testing.assert_allclose(circulation, length, rtol=0.05)
    # A particle on the loop goes once round it, and stays on it.
    assert _distance_to_curve(spline, path).max() < 0.1 * radius
    angle = np.unwrap(np.arctan2(path[:, 1], path[:, 0]))
    assert np.all(np.diff(angle) > 0)  # counter-clockwise, as the control points run
    assert angle[-1] - angle[0] > 2 * np.pi


# ---------------------------------------------------------------------------------------
# Gradients and degenerate curves.


# The gradient check and the degenerate curves share one program (a curve of 7 control
# points, 4 points, order 3): the velocities, a fixed random projection of them as the loss,
# and its gradient with respect to the control points, strengths and radii.
@eqx.filter_jit
def _values_loss_and_grads(cp, strength, radius, points, cotangent, profile):
    def loss(cp, strength, radius):
        spline = flowjax.BSpline(cp)
        flow = flowjax.SplineFlow(spline, strength, radius, order=3, profile=profile)
        v = jax.vmap(flow)(points)
        return jnp.sum(v * cotangent), v

    (value, v), grads = jax.value_and_grad(loss, (0, 1, 2), has_aux=True)(cp, strength, radius)
    return v, value, grads


@pytest.mark.parametrize("profile", ["smooth", pytest.param("gates", marks=pytest.mark.slow)])
def test_gradients_match_finite_differences(x64, profile):
    rng = np.random.default_rng(6)
    n = 7
    spline = _random_spline(rng, n)
    cp = np.asarray(spline.control_points)
    strength = rng.uniform(0.5, 2.0, n)
    radius = rng.uniform(0.4, 1.0, n)
    points = jax.device_put(cp[1:5] + 0.3 * rng.normal(size=(4, 3)))
    cotangent = jax.device_put(rng.normal(size=(4, 3)))
    sizes = np.cumsum([0, 3 * n, n, n])

    def run(flat):
        p, c, r = (flat[a:b] for a, b in zip(sizes[:-1], sizes[1:]))
        args = jax.device_put((p.reshape(n, 3), c, r))
        return _values_loss_and_grads(*args, points, cotangent, profile)

    flat = np.concatenate([cp.ravel(), strength, radius])
    grad = np.concatenate([np.ravel(np.asarray(g)) for g in run(flat)[2]])
    fd = central_difference_gradient(lambda f: float(run(f)[1]), flat, step=1e-6)
    scale = max(np.abs(fd).max(), 1.0)
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6 * scale)


def test_coincident_control_points_give_no_nan(x64):
    # The first four control points coincide: along the first segment the tangent vanishes.
    # (Inputs built in NumPy: each eager `jnp` constructor compiles a program.)
    cp = jax.device_put(np.array([[0.0, 0, 0]] * 4 + [[1.0, 0, 0], [2.0, 1, 0], [3.0, 1, 0]]))
    points = np.array([[0.0, 0, 0], [0.05, 0.02, 0], [1.5, 0.5, 0.1], [2.5, 1.0, 0]])
    # Any nonzero projection: a NaN in any derivative of the velocities reaches the grads.
    cotangent = np.random.default_rng(9).normal(size=points.shape)
    strength, radius, points, cotangent = jax.device_put(
        (np.linspace(0.5, 1.5, 7), np.full(7, 0.5), points, cotangent)
    )
    # (The profile passed as the gradient test passes it: a default would be a new program.)
    out = _values_loss_and_grads(cp, strength, radius, points, cotangent, "smooth")
    for leaf in jax.tree_util.tree_leaves(out):
        assert np.all(np.isfinite(np.asarray(leaf)))
    # Every point coinciding: the curve is a point, and the field is zero.
    v, _, grads = _values_loss_and_grads(
        jax.device_put(np.ones((7, 3))), strength, radius, points, cotangent, "smooth"
    )
    np.testing.assert_allclose(np.asarray(v), 0.0, atol=1e-12)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)


def test_no_retrace_when_values_change():
    rng = np.random.default_rng(7)

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def speed(flow, x):
        return jnp.linalg.norm(flow(x))

    x = jnp.array([0.5, 0.5, 0.0])
    for _ in range(3):
        spline = flowjax.BSpline(rng.normal(size=(6, 3)))
        flow = flowjax.SplineFlow(
            spline, strength=rng.uniform(0.5, 2, 6), radius=rng.uniform(0.3, 1, 6)
        )
        assert np.isfinite(float(speed(flow, x)))

    # Python scalars become arrays too, so scalar parameters don't retrace either. (Traced
    # and lowered, not compiled: a second trace is what would fail.)
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def speed_scalar(flow, x):
        return jnp.linalg.norm(flow(x))

    spline = flowjax.BSpline(rng.normal(size=(6, 3)))
    for s, r in [(1.0, 0.5), (2.0, 0.7), (3, 1)]:
        speed_scalar.lower(flowjax.SplineFlow(spline, strength=s, radius=r), x)


# ---------------------------------------------------------------------------------------
# Bad input.


def test_bad_input_names_the_argument():
    spline = flowjax.BSpline(np.random.default_rng(8).normal(size=(5, 3)))
    with pytest.raises(ValueError, match="spline"):
        flowjax.SplineFlow(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="strength"):
        flowjax.SplineFlow(spline, strength=np.ones(4))
    with pytest.raises(ValueError, match="radius"):
        flowjax.SplineFlow(spline, radius=np.ones((5, 1)))
    with pytest.raises(ValueError, match="axial_extent"):
        flowjax.SplineFlow(spline, axial_extent=np.ones(6))
    with pytest.raises(ValueError, match="order"):
        flowjax.SplineFlow(spline, order=0)
    with pytest.raises(ValueError, match="profile"):
        flowjax.SplineFlow(spline, profile="gaussian")
    # Values are checked when the field is evaluated (under jit, as everywhere).
    x = jax.device_put(np.zeros((1, 3), np.float32))
    with pytest.raises(Exception, match="radius"):
        _sample(flowjax.SplineFlow(spline, radius=-1.0), x)
    with pytest.raises(Exception, match="axial_extent"):
        _sample(flowjax.SplineFlow(spline, axial_extent=0.0), x)
    with pytest.raises(Exception, match="strength"):
        _sample(flowjax.SplineFlow(spline, strength=jnp.nan), x)
    with pytest.raises(ValueError, match="x"):
        _sample(flowjax.SplineFlow(spline), jax.device_put(np.zeros((1, 2), np.float32)))


@pytest.mark.slow
def test_moving_spline_matches_the_spline_frozen_at_each_time():
    # Control points keyed in time (Gates 1994, end of section 4.4.3): at every time the
    # moving flow equals a flow built directly on the interpolated control points.
    p0 = jnp.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0.0]])
    p1 = p0 + jnp.array([0.0, 1.0, 0.5]) * jnp.linspace(0, 1, 5)[:, None]
    keys = flowjax.Keyframes([0.0, 2.0], jnp.stack([p0, p1]), interpolation="linear")
    strength = flowjax.Keyframes([0.0, 2.0], [1.0, 3.0], interpolation="linear")
    moving = flowjax.SplineFlow(flowjax.BSpline(keys), strength=strength, radius=0.6)
    assert moving.is_moving and moving.prepare() is moving
    x = jnp.array([2.1, 0.3, 0.2])
    for t in (0.0, 0.7, 2.0):
        s = t / 2.0
        frozen = flowjax.SplineFlow(
            flowjax.BSpline((1 - s) * p0 + s * p1), strength=1.0 + 2.0 * s, radius=0.6
        )
        np.testing.assert_allclose(moving(x, t), frozen(x, t), rtol=1e-5, atol=1e-6)
        j = jax.jacfwd(lambda p: moving(p, t))(x)
        assert abs(float(jnp.trace(j))) <= 1e-5 * float(jnp.linalg.norm(j))


def test_bad_moving_control_points():
    with pytest.raises(ValueError, match="control_points"):
        flowjax.BSpline(flowjax.Keyframes([0.0, 1.0], jnp.zeros((2, 5, 2))))
    moving = flowjax.BSpline(flowjax.Keyframes([0.0, 1.0], jnp.zeros((2, 5, 3))))
    with pytest.raises(ValueError, match="at\\(t\\)"):
        moving.evaluate(0.5)
