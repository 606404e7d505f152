"""`flowjax.BSpline` against `scipy.interpolate.BSpline`, an independent Cox-de Boor recursion
(Gates 1994, eq. 4.13-4.16) written here, and curves whose shape and length are known."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.interpolate

import flowjax

# The uniform cubic B-spline basis matrix, rows multiplying [t^3, t^2, t, 1] (eq. 4.8-4.9
# with the sign of the first row's third entry corrected).
M_CORRECT = np.array([[-1, 3, -3, 1], [3, -6, 3, 0], [-3, 0, 3, 0], [1, 4, 1, 0]]) / 6.0
# As printed in eq. 4.9.
M_PRINTED = np.array([[-1, 3, 3, 1], [3, -6, 3, 0], [-3, 0, 3, 0], [1, 4, 1, 0]]) / 6.0


# Evaluation is jitted once per curve structure: op-by-op dispatch would dominate the runtime.
@eqx.filter_jit
def _evaluate(spline, u):
    return spline.evaluate(u)


@eqx.filter_jit
def _derivative(spline, u, nu):
    return spline.evaluate(u) if nu == 0 else spline.derivative(u, nu)


@eqx.filter_jit
def _all_derivatives(spline, u):
    return [spline.evaluate(u)] + [spline.derivative(u, nu) for nu in (1, 2, 3)]


@eqx.filter_jit
def _basis(spline, u):
    return jax.vmap(spline.basis)(u)


@eqx.filter_jit
def _arc_length(spline, order=16):
    return spline.arc_length(order)


# ---------------------------------------------------------------------------------------
# An independent reference: the Cox-de Boor recursion of eq. 4.13-4.16 (order k = 4 for
# cubics, as in the thesis), with 0/0 = 0, and its derivative by the standard formula
# d/du B_{i,k} = (k-1) (B_{i,k-1} / (t_{i+k-1} - t_i) - B_{i+1,k-1} / (t_{i+k} - t_{i+1})).


def _ratio(num, den):
    return 0.0 if den == 0 else num / den


def cox_de_boor(knots, i, k, u, nu=0):
    """`d^nu/du^nu B_{i,k}(u)` for order `k` (degree `k - 1`), by plain recursion."""
    t = knots
    if nu > 0:
        if k == 1:
            return 0.0
        return (k - 1) * (
            _ratio(cox_de_boor(t, i, k - 1, u, nu - 1), t[i + k - 1] - t[i])
            - _ratio(cox_de_boor(t, i + 1, k - 1, u, nu - 1), t[i + k] - t[i + 1])
        )
    if k == 1:
        return 1.0 if t[i] <= u < t[i + 1] else 0.0
    return _ratio(u - t[i], t[i + k - 1] - t[i]) * cox_de_boor(t, i, k - 1, u) + _ratio(
        t[i + k] - u, t[i + k] - t[i + 1]
    ) * cox_de_boor(t, i + 1, k - 1, u)


def cox_de_boor_curve(knots, points, u, nu=0):
    """`sum_i P_i d^nu B_{i,4}(u)` (eq. 4.12), for `u` inside the domain (half-open)."""
    return sum(p * cox_de_boor(knots, i, 4, u, nu) for i, p in enumerate(points))


def _interior(rng, lo, hi, size, knots):
    """Random parameters in `(lo, hi)`, kept off the knots (where derivatives may jump)."""
    u = rng.uniform(lo, hi, size)
    gap = np.min(np.abs(u[:, None] - np.asarray(knots)[None, :]), axis=1)
    return u[gap > 1e-6]


def _random_knots(rng, n, repeat=False):
    knots = np.sort(rng.uniform(-1.0, 4.0, n + 4))
    if repeat:
        # A double and a triple interior knot (C1 and C0 joins).
        knots[5] = knots[6]
        knots[8] = knots[9] = knots[7]
    return knots


# ---------------------------------------------------------------------------------------
# Values and derivatives against scipy and Cox-de Boor.


def _check_against_references(spline, knots, points, u, rtol):
    ref = scipy.interpolate.BSpline(knots, points, 3)
    for nu, got in enumerate(_all_derivatives(spline, jnp.asarray(u))):
        got = np.asarray(got)
        want = ref(u, nu=nu)
        scale = max(1.0, float(np.max(np.abs(want))))
        np.testing.assert_allclose(got, want, rtol=0, atol=rtol * scale, err_msg=f"scipy, nu={nu}")
        cdb = np.stack([cox_de_boor_curve(knots, points, ui, nu) for ui in u])
        np.testing.assert_allclose(
            got, cdb, rtol=0, atol=rtol * scale, err_msg=f"Cox-de Boor, nu={nu}"
        )


def test_uniform_matches_references(x64):
    rng = np.random.default_rng(0)
    n = 9  # the same structure as the other open splines here, so one compilation
    points = rng.normal(size=(n, 3))
    knots = np.arange(-3.0, n + 1)
    spline = flowjax.BSpline(points)
    np.testing.assert_array_equal(np.asarray(spline.knots), knots)
    lo, hi = (float(d) for d in spline.domain)
    assert (lo, hi) == (0.0, n - 3.0)
    _check_against_references(spline, knots, points, _interior(rng, lo, hi, 40, knots), 1e-12)


@pytest.mark.parametrize("repeat", [False, True], ids=["distinct", "repeated"])
def test_nonuniform_matches_references(x64, repeat):
    rng = np.random.default_rng(1 + repeat)
    n = 9
    points = rng.normal(size=(n, 3))
    knots = _random_knots(rng, n, repeat)
    spline = flowjax.BSpline(points, knots)
    lo, hi = knots[3], knots[n]
    np.testing.assert_allclose(np.asarray(spline.domain), [lo, hi])
    # Close knots make large third derivatives; measure against the size of the values.
    _check_against_references(spline, knots, points, _interior(rng, lo, hi, 40, knots), 1e-9)


def test_repeated_knot_at_the_ends_of_the_domain(x64):
    # knots[3] == knots[4] and knots[n - 1] == knots[n]: the ends of the domain are double
    # knots, so the first and last spans inside [knots[3], knots[n]] are empty. The curve
    # at the ends is the limit from inside (scipy returns 0 at the right end here).
    rng = np.random.default_rng(11)
    n = 9
    points = rng.normal(size=(n, 3))
    knots = np.array([0, 1, 2, 3, 3, 4, 5, 6, 7, 7, 8, 9, 10.0])
    spline = flowjax.BSpline(points, knots)
    lo, hi = 3.0, 7.0
    got = np.asarray(_evaluate(spline, jnp.array([lo, hi])))
    want = np.stack(
        [cox_de_boor_curve(knots, points, lo), cox_de_boor_curve(knots, points, hi - 1e-12)]
    )
    np.testing.assert_allclose(got, want, atol=1e-10)
    _, b = _basis(spline, jnp.array([lo, hi]))
    np.testing.assert_allclose(np.asarray(jnp.sum(b, axis=1)), 1.0, atol=1e-14)


def test_clamped_matches_references_and_interpolates_ends(x64):
    rng = np.random.default_rng(3)
    n = 9
    points = rng.normal(size=(n, 3))
    knots = np.concatenate([[0.0] * 4, np.arange(1.0, n - 3), [n - 3.0] * 4])
    spline = flowjax.BSpline(points, clamped=True)
    np.testing.assert_array_equal(np.asarray(spline.knots), knots)
    _check_against_references(spline, knots, points, _interior(rng, 0, n - 3, 30, knots), 1e-12)
    ends = jnp.array([0.0, n - 3.0])
    np.testing.assert_allclose(np.asarray(_evaluate(spline, ends)), points[[0, -1]], atol=1e-14)
    # A clamped end is tangent to the control polygon: Q'(0) = 3 (P1 - P0) / (t4 - t1).
    np.testing.assert_allclose(
        np.asarray(_derivative(spline, ends, 1)),
        3 * np.stack([points[1] - points[0], points[-1] - points[-2]]),
        atol=1e-12,
    )


def test_closed_is_periodic_and_c2_across_the_seam(x64):
    rng = np.random.default_rng(4)
    n = 6
    points = rng.normal(size=(n, 3))
    spline = flowjax.BSpline(points, closed=True)
    lo, hi = (float(d) for d in spline.domain)
    assert (lo, hi) == (0.0, float(n))
    # A closed loop is the uniform spline of the wrapped control points P0..P{n-1}, P0, P1, P2.
    wrapped = np.concatenate([points, points[:3]])
    knots = np.arange(-3.0, n + 3 + 1)
    u = _interior(rng, lo, hi, 30, knots)
    _check_against_references(spline, knots, wrapped, u, 1e-12)
    # scipy's periodic extrapolation of that spline agrees: the curve has period n.
    periodic = scipy.interpolate.BSpline(knots, wrapped, 3, extrapolate="periodic")
    np.testing.assert_allclose(np.asarray(_evaluate(spline, u)), periodic(u - n), atol=1e-12)
    np.testing.assert_allclose(np.asarray(_evaluate(spline, u)), periodic(u + n), atol=1e-12)
    # Across the seam u = n == u = 0: value, first and second derivatives agree between the
    # last segment's left limit and the first segment's right limit (the third jumps, as
    # at any knot of a cubic spline).
    seam = jnp.array([hi, lo])
    for nu in (0, 1, 2):
        left, right = np.asarray(_derivative(spline, seam, nu))
        np.testing.assert_allclose(left, right, atol=1e-12, err_msg=f"nu={nu}")
    # The same by one-sided finite differences of the values on either side of the seam.
    h = 1e-4
    q = np.asarray(_evaluate(spline, jnp.array([hi - 2 * h, hi - h, hi, lo, lo + h, lo + 2 * h])))
    np.testing.assert_allclose(q[2], q[3], atol=1e-14)
    np.testing.assert_allclose((q[2] - q[1]) / h, (q[4] - q[3]) / h, atol=1e-3)
    d2_left = (q[2] - 2 * q[1] + q[0]) / h**2
    d2_right = (q[5] - 2 * q[4] + q[3]) / h**2
    np.testing.assert_allclose(d2_left, d2_right, atol=1e-2 * max(1, np.abs(d2_left).max()))


def test_extrapolation_continues_end_segments(x64):
    rng = np.random.default_rng(5)
    points = rng.normal(size=(5, 3))
    knots = np.arange(-3.0, 6)
    u = jnp.array([-0.7, -0.1, 2.1, 2.9])
    ref = scipy.interpolate.BSpline(knots, points, 3, extrapolate=True)
    np.testing.assert_allclose(
        np.asarray(_evaluate(flowjax.BSpline(points), u)), ref(np.asarray(u)), atol=1e-12
    )


def test_batched_shapes_and_default_dtype():
    spline = flowjax.BSpline(np.random.default_rng(6).normal(size=(5, 3)))
    assert _evaluate(spline, 0.5).shape == (3,)
    assert _evaluate(spline, jnp.zeros((2, 4))).shape == (2, 4, 3)
    assert _derivative(spline, jnp.zeros((7,)), 2).shape == (7, 3)
    assert _evaluate(spline, 0.5).dtype == jnp.float32


# ---------------------------------------------------------------------------------------
# The uniform basis (eq. 4.8-4.11) and its errata.


def test_uniform_basis_matrix(x64):
    spline = flowjax.BSpline(np.zeros((8, 3)))
    rng = np.random.default_rng(7)
    seg = np.repeat(np.arange(5), 6)
    t = rng.uniform(0.2, 1.0, seg.size)
    i, b = _basis(spline, jnp.asarray(seg + t))
    b = np.asarray(b)
    # Segment Q_i (eq. 4.8) is the span starting at knot i and uses P_{i-3} .. P_i (eq. 4.10).
    np.testing.assert_array_equal(np.asarray(i), seg + 3)
    tt = np.stack([t**3, t**2, t, np.ones_like(t)], 1)
    np.testing.assert_allclose(b, tt @ M_CORRECT, atol=1e-14)
    # The expanded basis functions of eq. 4.11, the third one with its sign corrected.
    expanded = np.stack(
        [(1 - t) ** 3, 3 * t**3 - 6 * t**2 + 4, -3 * t**3 + 3 * t**2 + 3 * t + 1, t**3], 1
    )
    np.testing.assert_allclose(b, expanded / 6.0, atol=1e-14)
    # As printed, eq. 4.9 and 4.11 differ from ours by t^3 in the third function, and do
    # not sum to one.
    printed_third = (3 * t**3 + 3 * t**2 + 3 * t + 1) / 6.0
    np.testing.assert_allclose(printed_third - b[:, 2], t**3, atol=1e-14)
    np.testing.assert_allclose((tt @ M_PRINTED)[:, 2] - b[:, 2], t**3, atol=1e-14)
    np.testing.assert_allclose(np.sum(tt @ M_PRINTED, axis=1) - 1.0, t**3, atol=1e-14)


def _spline_of_kind(rng, n: int, kind: str) -> flowjax.BSpline:
    points = rng.normal(size=(n, 3))
    if kind == "uniform":
        return flowjax.BSpline(points)
    if kind in ("nonuniform", "repeated"):
        return flowjax.BSpline(points, _random_knots(rng, n, kind == "repeated"))
    return flowjax.BSpline(points, **{kind: True})


@pytest.mark.parametrize("kind", ["uniform", "nonuniform", "repeated", "clamped", "closed"])
def test_partition_of_unity(x64, kind):
    rng = np.random.default_rng(8)
    n = 9
    spline = _spline_of_kind(rng, n, kind)
    lo, hi = (float(d) for d in spline.domain)
    u = jnp.asarray(np.concatenate([rng.uniform(lo, hi, 20), [lo, hi]]))
    _, b = _basis(spline, u)
    np.testing.assert_allclose(np.asarray(jnp.sum(b, axis=1)), 1.0, atol=1e-12)
    assert np.all(np.asarray(b) >= -1e-15)
    # Hence a spline of identical control points is that point.
    same = eqx.tree_at(
        lambda s: s.control_points, spline, jnp.tile(jnp.array([1.0, -2, 3]), (n, 1))
    )
    np.testing.assert_allclose(np.asarray(_evaluate(same, u)), np.tile([1.0, -2, 3], (u.size, 1)))


@pytest.mark.parametrize("kind", ["uniform", "nonuniform", "repeated", "clamped", "closed"])
def test_quadrature_spans_are_the_spans_a_search_finds(x64, kind):
    # The nodes' spans, known without a search, are those `span` finds; at a zero-length
    # segment (repeated knot) the weights are zero and the basis there is finite.
    rng = np.random.default_rng(9)
    n = 9
    spline = _spline_of_kind(rng, n, kind)
    u, w = spline.quadrature(4)
    known = spline.quadrature_spans(4)
    searched = np.asarray(jax.vmap(spline.span)(u))
    live = np.asarray(w) > 0
    np.testing.assert_array_equal(known[live], searched[live])
    _, b, db = (np.asarray(a) for a in jax.vmap(spline.basis_with_derivative)(u, known))
    assert np.all(np.isfinite(b)) and np.all(np.isfinite(db))
    b_searched = np.asarray(jax.vmap(spline.basis_with_derivative)(u)[1])
    np.testing.assert_allclose(b[live], b_searched[live], atol=1e-12)


# ---------------------------------------------------------------------------------------
# Arc length.


def test_arc_length_against_scipy_quad(x64):
    rng = np.random.default_rng(9)
    n = 9
    points = rng.normal(size=(n, 3))
    knots = _random_knots(rng, n)
    ref = scipy.interpolate.BSpline(knots, points, 3).derivative()
    want, _ = scipy.integrate.quad(
        lambda u: np.linalg.norm(ref(u)),
        knots[3],
        knots[n],
        points=knots[4:n],
        limit=200,
        epsabs=1e-13,
        epsrel=1e-13,
    )
    spline = flowjax.BSpline(points, knots)
    # |Q'| is the root of a polynomial, not a polynomial: Gauss-Legendre converges
    # quickly but not exactly.
    np.testing.assert_allclose(float(_arc_length(spline)), want, rtol=2e-5)
    np.testing.assert_allclose(float(_arc_length(spline, 64)), want, rtol=1e-10)


def test_arc_length_of_a_straight_line(x64):
    # Equally spaced collinear control points: the uniform spline is the segment from
    # (P0 + 4 P1 + P2) / 6 = P1 to P_{n-2}, so its length is n - 3 spacings.
    n, step = 8, np.array([0.3, -0.4, 1.2])
    points = np.arange(n)[:, None] * step + np.array([1.0, 2.0, 3.0])
    spline = flowjax.BSpline(points)
    np.testing.assert_allclose(
        float(_arc_length(spline)), (n - 3) * np.linalg.norm(step), rtol=1e-13
    )
    ends = np.asarray(_evaluate(spline, jnp.array([0.0, n - 3.0])))
    np.testing.assert_allclose(ends, points[[1, -2]], atol=1e-13)
    # Clamped: from P0 to P_{n-1} (with non-constant speed near the ends).
    clamped = flowjax.BSpline(points, clamped=True)
    np.testing.assert_allclose(
        float(_arc_length(clamped)), (n - 1) * np.linalg.norm(step), rtol=1e-10
    )


def test_arc_length_of_a_parabola(x64):
    # Clamped with four control points is a cubic Bezier curve. These are the parabola
    # (t, t^2, 0), 0 <= t <= 1, degree-elevated from the quadratic Bezier (0,0), (1/2,0), (1,1).
    points = np.array([[0, 0, 0], [1 / 3, 0, 0], [2 / 3, 1 / 3, 0], [1, 1, 0.0]])
    spline = flowjax.BSpline(points, clamped=True)
    t = np.linspace(0, 1, 9)
    np.testing.assert_allclose(
        np.asarray(_evaluate(spline, t)), np.stack([t, t**2, 0 * t], 1), atol=1e-14
    )
    exact = (2 * np.sqrt(5) + np.arcsinh(2)) / 4
    np.testing.assert_allclose(float(_arc_length(spline)), exact, rtol=1e-12)


def test_arc_length_of_a_closed_loop_near_circle(x64):
    # A closed uniform spline of many points on a circle is close to that circle: at the
    # knots it has radius R (4 + 2 cos(2 pi / n)) / 6 (the blend (P_{j-1} + 4 P_j + P_{j+1}) / 6).
    n, radius = 64, 2.0
    angle = 2 * np.pi * np.arange(n) / n
    points = radius * np.stack([np.cos(angle), np.sin(angle), 0 * angle], 1)
    spline = flowjax.BSpline(points, closed=True)
    shrink = (4 + 2 * np.cos(2 * np.pi / n)) / 6
    np.testing.assert_allclose(
        float(_arc_length(spline, 4)), 2 * np.pi * radius * shrink, rtol=1e-4
    )
    r = np.linalg.norm(np.asarray(_evaluate(spline, jnp.arange(n, dtype=float))), axis=1)
    np.testing.assert_allclose(r, radius * shrink, rtol=1e-12)


# ---------------------------------------------------------------------------------------
# Bad input and degenerate curves.


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(control_points=np.zeros((3, 3))), "control_points"),
        (dict(control_points=np.zeros((5, 2))), "control_points"),
        (dict(control_points=np.zeros((5,))), "control_points"),
        (dict(control_points=np.zeros((2, 5, 3))), "control_points"),
        (dict(control_points=np.full((5, 3), np.nan)), "control_points"),
        (dict(control_points=np.array([[0, 0, np.inf]] * 5)), "control_points"),
        (dict(control_points=np.zeros((5, 3)), knots=np.arange(8.0)), "knots"),
        (dict(control_points=np.zeros((5, 3)), knots=np.arange(10.0)), "knots"),
        (dict(control_points=np.zeros((5, 3)), knots=np.zeros((3, 3))), "knots"),
        (dict(control_points=np.zeros((5, 3)), knots=np.arange(9.0)[::-1]), "knots"),
        (dict(control_points=np.zeros((5, 3)), knots=[0, 1, 2, 3, 5, 4, 6, 7, 8.0]), "knots"),
        (dict(control_points=np.zeros((5, 3)), knots=[0, 1, 2, 3, np.nan, 5, 6, 7, 8]), "knots"),
        (dict(control_points=np.zeros((5, 3)), knots=[0, 0, 0, 1, 1, 1, 2, 2, 2.0]), "domain"),
        (dict(control_points=np.zeros((5, 3)), knots=np.arange(9.0), clamped=True), "knots"),
        (dict(control_points=np.zeros((5, 3)), closed=True, clamped=True), "closed"),
    ],
)
def test_bad_input_names_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        flowjax.BSpline(**kwargs)


def test_bad_values_inside_jit_raise():
    # Traced control points and knots can only be checked when the curve is evaluated.
    @eqx.filter_jit
    def at_one_and_a_half(points, knots):
        return flowjax.BSpline(points, knots).evaluate(1.5)

    good = jnp.arange(15.0).reshape(5, 3)
    knots = jnp.arange(9.0)
    assert np.all(np.isfinite(np.asarray(at_one_and_a_half(good, knots))))
    with pytest.raises(Exception, match="control_points"):
        at_one_and_a_half(good.at[2, 1].set(jnp.nan), knots)
    with pytest.raises(Exception, match="knots"):
        at_one_and_a_half(good, knots.at[4].set(-1.0))


def test_coincident_control_points_give_no_nan(x64):
    # All four points of the first segment coincide: the tangent vanishes along it.
    points = jnp.array([[0.0, 0, 0]] * 4 + [[1.0, 0, 0], [1.0, 1, 0]])
    spline = flowjax.BSpline(points)
    u = jnp.array([0.0, 0.5, 0.999, 1.5, 2.5])

    @eqx.filter_jit
    def everything(p, s):
        spline = flowjax.BSpline(p)
        values = (spline.evaluate(u), spline.derivative(u), spline.derivative(u, 2))
        grads = jax.grad(lambda p, s: flowjax.BSpline(p).arc_length(), (0, 1))(p, s)
        grads_eval = jax.grad(lambda p, s: jnp.sum(flowjax.BSpline(p).evaluate(s) ** 2), (0, 1))(
            p, s
        )
        return values, grads, grads_eval, spline.arc_length()

    out = everything(points, jnp.asarray(0.5))
    for leaf in jax.tree_util.tree_leaves(out):
        assert np.all(np.isfinite(np.asarray(leaf)))
    np.testing.assert_allclose(np.asarray(_derivative(spline, 0.5, 1)), 0.0, atol=1e-15)
    # All points equal: a point, of length zero (to round-off), with a finite gradient.
    out = everything(jnp.ones((6, 3)), jnp.asarray(0.5))
    for leaf in jax.tree_util.tree_leaves(out):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert abs(float(out[-1])) < 1e-12


def test_arc_length_gradient_matches_finite_differences(x64):
    rng = np.random.default_rng(10)
    points = jnp.asarray(rng.normal(size=(6, 3)))
    length = eqx.filter_jit(lambda p: flowjax.BSpline(p).arc_length())
    g = np.asarray(jax.grad(length)(points)).ravel()
    h = 1e-6
    steps = h * jnp.eye(18).reshape(18, 6, 3)
    fd = np.array(
        [(float(length(points + e)) - float(length(points - e))) / (2 * h) for e in steps]
    )
    np.testing.assert_allclose(g, fd, atol=1e-7)
