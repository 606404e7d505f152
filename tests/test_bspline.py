"""`flowjax.BSpline` against `scipy.interpolate.BSpline`, an independent Cox-de Boor recursion
(Gates 1994, eq. 4.13-4.16) written here, and curves whose shape and length are known."""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.interpolate
from jaxtyping import Array

import flowjax

from .helpers import parametrize

# The uniform cubic B-spline basis matrix, rows multiplying [t^3, t^2, t, 1] (eq. 4.8-4.9
# with the sign of the first row's third entry corrected).
M_CORRECT = np.array([[-1, 3, -3, 1], [3, -6, 3, 0], [-3, 0, 3, 0], [1, 4, 1, 0]]) / 6.0
# As printed in eq. 4.9.
M_PRINTED = np.array([[-1, 3, 3, 1], [3, -6, 3, 0], [-3, 0, 3, 0], [1, 4, 1, 0]]) / 6.0


# Every check of a curve reads what it needs off one compiled program per curve structure
# (the number of control points and `closed`: uniform, non-uniform and clamped knots are
# all an array of knots), evaluated at a fixed number of parameters. Compiling is nearly
# all of this file's cost, and op-by-op dispatch would compile a program per operation.
N_PARAMETERS = 64


class Curve(NamedTuple):
    """What the checks read off a curve: at each parameter, the point and its first three
    derivatives (`values`), the span and the four basis functions; the arc length with 16
    (the default) Gauss-Legendre nodes per segment; for an open curve, with 64 too, and the
    gradients of the arc length (in the control points) and of `|Q(u_0)|^2` (in the
    control points and the first parameter `u_0`) (`gradients`); and for the 4-node rule,
    its nodes, weights, known spans, searched spans, basis and its derivative at the known
    spans, and basis at the searched spans (`quadrature`)."""

    values: list
    span: Array
    basis: Array
    length: Array | None
    length_64: Array | None
    gradients: tuple | None
    quadrature: tuple


@eqx.filter_jit
def _curve(spline, u):
    values = [spline.evaluate(u)] + [spline.derivative(u, nu) for nu in (1, 2, 3)]
    span, basis = jax.vmap(spline.basis)(u)
    nodes, weights = spline.quadrature(4)
    known = spline.quadrature_spans(4)
    _, b, db = jax.vmap(spline.basis_with_derivative)(nodes, known)
    quadrature = (
        nodes,
        weights,
        known,
        jax.vmap(spline.span)(nodes),
        b,
        db,
        jax.vmap(spline.basis_with_derivative)(nodes)[1],
    )
    # A closed curve's length, with the default rule, is the loop's check; nothing reads
    # the other lengths or the gradients of one: not compiled for it.
    if spline.closed:
        return Curve(values, span, basis, spline.arc_length(), None, None, quadrature)

    def rebuilt(p):  # the curve of control points `p`, built as a user's would be
        return flowjax.BSpline(p, spline.knots)

    p = spline.control_points
    gradients = (
        jax.grad(lambda p: rebuilt(p).arc_length())(p),
        jax.grad(lambda p, s: jnp.sum(rebuilt(p).evaluate(s) ** 2), (0, 1))(p, u[0]),
    )
    return Curve(
        values, span, basis, spline.arc_length(), spline.arc_length(64), gradients, quadrature
    )


def curve(spline, u) -> Curve:
    """[`Curve`][] of `spline` at parameters `u` (at most `N_PARAMETERS`), as NumPy."""
    u = np.atleast_1d(np.asarray(u, dtype=np.float64))
    assert u.ndim == 1 and u.size <= N_PARAMETERS
    padded = np.concatenate([u, np.full(N_PARAMETERS - u.size, u[0])])
    out = jax.tree.map(np.asarray, _curve(spline, jax.device_put(padded)))
    at_u = lambda a: a[: u.size]  # noqa: E731
    return out._replace(
        values=[at_u(v) for v in out.values], span=at_u(out.span), basis=at_u(out.basis)
    )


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
    for nu, got in enumerate(curve(spline, u).values):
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
    at_ends = curve(spline, [lo, hi])
    want = np.stack(
        [cox_de_boor_curve(knots, points, lo), cox_de_boor_curve(knots, points, hi - 1e-12)]
    )
    np.testing.assert_allclose(at_ends.values[0], want, atol=1e-10)
    np.testing.assert_allclose(np.sum(at_ends.basis, axis=1), 1.0, atol=1e-14)


def test_clamped_matches_references_and_interpolates_ends(x64):
    rng = np.random.default_rng(3)
    n = 9
    points = rng.normal(size=(n, 3))
    knots = np.concatenate([[0.0] * 4, np.arange(1.0, n - 3), [n - 3.0] * 4])
    spline = flowjax.BSpline(points, clamped=True)
    np.testing.assert_array_equal(np.asarray(spline.knots), knots)
    _check_against_references(spline, knots, points, _interior(rng, 0, n - 3, 30, knots), 1e-12)
    at_ends = curve(spline, [0.0, n - 3.0])
    np.testing.assert_allclose(at_ends.values[0], points[[0, -1]], atol=1e-14)
    # A clamped end is tangent to the control polygon: Q'(0) = 3 (P1 - P0) / (t4 - t1).
    np.testing.assert_allclose(
        at_ends.values[1],
        3 * np.stack([points[1] - points[0], points[-1] - points[-2]]),
        atol=1e-12,
    )


# Slow: the closed curve's seam; closed curves are checked by default through the flow
# along them (tests/test_spline_flow.py, test_closed_spline_flow_circulates), and open
# ones against references (test_uniform_matches_references).
@pytest.mark.slow
def test_closed_is_periodic_and_c2_across_the_seam(x64):
    rng = np.random.default_rng(4)
    n = 9  # as the closed curves below, so one compilation
    points = rng.normal(size=(n, 3))
    spline = flowjax.BSpline(points, closed=True)
    lo, hi = (float(d) for d in spline.domain)
    assert (lo, hi) == (0.0, float(n))
    # A closed loop is the uniform spline of the wrapped control points P0..P{n-1}, P0, P1, P2.
    wrapped = np.concatenate([points, points[:3]])
    knots = np.arange(-3.0, n + 3 + 1)
    u = _interior(rng, lo, hi, 30, knots)
    _check_against_references(spline, knots, wrapped, u, 1e-12)
    # Then the seam u = n == u = 0 and points either side of it, h apart.
    h = 1e-4
    near_seam = [hi - 2 * h, hi - h, hi, lo, lo + h, lo + 2 * h]
    at = curve(spline, np.concatenate([u, near_seam]))
    # scipy's periodic extrapolation of that spline agrees: the curve has period n.
    periodic = scipy.interpolate.BSpline(knots, wrapped, 3, extrapolate="periodic")
    np.testing.assert_allclose(at.values[0][: u.size], periodic(u - n), atol=1e-12)
    np.testing.assert_allclose(at.values[0][: u.size], periodic(u + n), atol=1e-12)
    # Across the seam: value, first and second derivatives agree between the last
    # segment's left limit (at u = n) and the first segment's right limit (at u = 0); the
    # third jumps, as at any knot of a cubic spline.
    for nu in (0, 1, 2):
        left, right = at.values[nu][u.size + 2], at.values[nu][u.size + 3]
        np.testing.assert_allclose(left, right, atol=1e-12, err_msg=f"nu={nu}")
    # The same by one-sided finite differences of the values on either side of the seam.
    q = at.values[0][u.size :]
    np.testing.assert_allclose(q[2], q[3], atol=1e-14)
    np.testing.assert_allclose((q[2] - q[1]) / h, (q[4] - q[3]) / h, atol=1e-3)
    d2_left = (q[2] - 2 * q[1] + q[0]) / h**2
    d2_right = (q[5] - 2 * q[4] + q[3]) / h**2
    np.testing.assert_allclose(d2_left, d2_right, atol=1e-2 * max(1, np.abs(d2_left).max()))


def test_extrapolation_continues_end_segments(x64):
    rng = np.random.default_rng(5)
    n = 9
    points = rng.normal(size=(n, 3))
    knots = np.arange(-3.0, n + 1)
    u = np.array([-0.7, -0.1, n - 2.9, n - 2.1])  # either side of the domain [0, n - 3]
    ref = scipy.interpolate.BSpline(knots, points, 3, extrapolate=True)
    np.testing.assert_allclose(curve(flowjax.BSpline(points), u).values[0], ref(u), atol=1e-12)


def test_batched_shapes_and_default_dtype():
    spline = flowjax.BSpline(np.random.default_rng(6).normal(size=(5, 3)))

    def shapes(spline):
        scalar = spline.evaluate(0.5)
        return scalar, spline.evaluate(jnp.zeros((2, 4))), spline.derivative(jnp.zeros((7,)), 2)

    # Shapes and dtypes are decided when the program is traced: read them off the trace,
    # without compiling a program that would not change them.
    scalar, grid, second = eqx.filter_eval_shape(shapes, spline)
    assert scalar.shape == (3,)
    assert grid.shape == (2, 4, 3)
    assert second.shape == (7, 3)
    assert scalar.dtype == jnp.float32


# ---------------------------------------------------------------------------------------
# The uniform basis (eq. 4.8-4.11) and its errata.


def test_uniform_basis_matrix(x64):
    spline = flowjax.BSpline(np.zeros((9, 3)))
    rng = np.random.default_rng(7)
    seg = np.repeat(np.arange(6), 5)
    t = rng.uniform(0.2, 1.0, seg.size)
    at = curve(spline, seg + t)
    i, b = at.span, at.basis
    # Segment Q_i (eq. 4.8) is the span starting at knot i and uses P_{i-3} .. P_i (eq. 4.10).
    np.testing.assert_array_equal(i, seg + 3)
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


# The closed curve's case is slow, with test_closed_is_periodic_and_c2_across_the_seam: its
# programs are the closed curve's own (closed curves are checked by default through the
# flow along them, tests/test_spline_flow.py's test_closed_spline_flow_circulates).
@parametrize(
    "kind",
    ["uniform", "nonuniform", "repeated", "clamped", "closed"],
    default=["uniform", "nonuniform", "repeated", "clamped"],
)
def test_partition_of_unity(x64, kind):
    rng = np.random.default_rng(8)
    n = 9
    spline = _spline_of_kind(rng, n, kind)
    lo, hi = (float(d) for d in spline.domain)
    u = np.concatenate([rng.uniform(lo, hi, 20), [lo, hi]])
    b = curve(spline, u).basis
    np.testing.assert_allclose(np.sum(b, axis=1), 1.0, atol=1e-12)
    assert np.all(b >= -1e-15)
    # Hence a spline of identical control points is that point.
    same = eqx.tree_at(
        lambda s: s.control_points, spline, jax.device_put(np.tile([1.0, -2, 3], (n, 1)))
    )
    np.testing.assert_allclose(curve(same, u).values[0], np.tile([1.0, -2, 3], (u.size, 1)))


@pytest.mark.parametrize("kind", ["uniform", "nonuniform", "repeated", "clamped", "closed"])
def test_quadrature_spans_are_the_spans_a_search_finds(x64, kind):
    # The nodes' spans, known without a search, are those `span` finds; at a zero-length
    # segment (repeated knot) the weights are zero and the basis there is finite.
    rng = np.random.default_rng(9)
    n = 9
    spline = _spline_of_kind(rng, n, kind)
    # (The program evaluates `quadrature(4)`, `quadrature_spans(4)`, and the spans and
    # bases at the nodes.)
    _, w, known, searched, b, db, b_searched = curve(spline, 0.0).quadrature
    np.testing.assert_array_equal(known, spline.quadrature_spans(4))
    live = w > 0
    np.testing.assert_array_equal(known[live], searched[live])
    assert np.all(np.isfinite(b)) and np.all(np.isfinite(db))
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
    at = curve(spline, knots[3])
    np.testing.assert_allclose(float(at.length), want, rtol=2e-5)
    np.testing.assert_allclose(float(at.length_64), want, rtol=1e-10)


def test_arc_length_of_a_straight_line(x64):
    # Equally spaced collinear control points: the uniform spline is the segment from
    # (P0 + 4 P1 + P2) / 6 = P1 to P_{n-2}, so its length is n - 3 spacings.
    n, step = 9, np.array([0.3, -0.4, 1.2])
    points = np.arange(n)[:, None] * step + np.array([1.0, 2.0, 3.0])
    at = curve(flowjax.BSpline(points), [0.0, n - 3.0])
    np.testing.assert_allclose(float(at.length), (n - 3) * np.linalg.norm(step), rtol=1e-13)
    np.testing.assert_allclose(at.values[0], points[[1, -2]], atol=1e-13)
    # Clamped: from P0 to P_{n-1} (with non-constant speed near the ends).
    clamped = curve(flowjax.BSpline(points, clamped=True), 0.0)
    np.testing.assert_allclose(float(clamped.length), (n - 1) * np.linalg.norm(step), rtol=1e-10)


def test_arc_length_of_a_parabola(x64):
    # The parabola (t, t^2, 0), 0 <= t <= 1, is a cubic spline on any knots: on the clamped
    # knots 0, 0, 0, 0, 1/6, ..., 5/6, 1, 1, 1, 1 its control points are the values of its
    # blossom (polar form) at three consecutive interior knots a, b, c: ((a + b + c) / 3,
    # (ab + bc + ca) / 3, 0). (With four control points, the cubic Bezier curve degree-
    # elevated from the quadratic (0,0), (1/2,0), (1,1); nine, as the other curves here,
    # share their compiled program.)
    knots = np.concatenate([[0.0] * 3, np.linspace(0, 1, 7), [1.0] * 3])
    a, b, c = (knots[k : k + 9] for k in (1, 2, 3))
    points = np.stack([(a + b + c) / 3, (a * b + b * c + c * a) / 3, 0 * a], 1)
    t = np.linspace(0, 1, 9)
    at = curve(flowjax.BSpline(points, knots), t)
    np.testing.assert_allclose(at.values[0], np.stack([t, t**2, 0 * t], 1), atol=1e-14)
    exact = (2 * np.sqrt(5) + np.arcsinh(2)) / 4
    np.testing.assert_allclose(float(at.length), exact, rtol=1e-12)


def test_arc_length_of_a_closed_loop_near_circle(x64):
    # A closed uniform spline of points on a circle is close to that circle: at the knots
    # it has radius R (4 + 2 cos(2 pi / n)) / 6 (the blend (P_{j-1} + 4 P_j + P_{j+1}) / 6).
    # Nine points, as the other closed curves here, so that it shares their program.
    n, radius = 9, 2.0
    angle = 2 * np.pi * np.arange(n) / n
    points = radius * np.stack([np.cos(angle), np.sin(angle), 0 * angle], 1)
    shrink = (4 + 2 * np.cos(2 * np.pi / n)) / 6
    at = curve(flowjax.BSpline(points, closed=True), np.arange(n, dtype=float))
    r = np.linalg.norm(at.values[0], axis=1)
    np.testing.assert_allclose(r, radius * shrink, rtol=1e-12)
    # Its length is that of the wrapped uniform spline over one period (scipy's quad)...
    wrapped = np.concatenate([points, points[:3]])
    ref = scipy.interpolate.BSpline(np.arange(-3.0, n + 4), wrapped, 3).derivative()
    want, _ = scipy.integrate.quad(
        lambda u: np.linalg.norm(ref(u)), 0, n, points=np.arange(1, n), epsabs=1e-13, epsrel=1e-13
    )
    np.testing.assert_allclose(float(at.length), want, rtol=1e-10)
    # ...and close to the shrunk circle's: between its knots a loop of few points bulges
    # out further, 4e-4 of the length for nine points (for 64, 1e-4 sufficed).
    np.testing.assert_allclose(float(at.length), 2 * np.pi * radius * shrink, rtol=1e-3)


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

    good = np.arange(15.0).reshape(5, 3)
    knots = np.arange(9.0)
    assert np.all(np.isfinite(np.asarray(at_one_and_a_half(*jax.device_put((good, knots))))))
    bad_points = good.copy()
    bad_points[2, 1] = np.nan
    with pytest.raises(Exception, match="control_points"):
        at_one_and_a_half(*jax.device_put((bad_points, knots)))
    bad_knots = knots.copy()
    bad_knots[4] = -1.0
    with pytest.raises(Exception, match="knots"):
        at_one_and_a_half(*jax.device_put((good, bad_knots)))


# The degenerate curves are open uniform curves of nine points, as most curves here: their
# values, lengths and gradients are read off the program the other tests compile.


def test_coincident_control_points_give_no_nan(x64):
    # All four points of the first segment coincide: the tangent vanishes along it. The
    # first parameter (0.5, where `|Q|^2` is differentiated) lies on that segment.
    points = np.array(
        [[0.0, 0, 0]] * 4 + [[1.0, 0, 0], [1.0, 1, 0], [2.0, 1, 0.5]] + [[2.0, 2, 1]] * 2
    )
    u = [0.5, 0.0, 0.999, 1.5, 2.5, 5.9]
    at = curve(flowjax.BSpline(points), u)
    checked = (at.values[:3], at.length, at.length_64, at.gradients)
    for leaf in jax.tree_util.tree_leaves(checked):
        assert np.all(np.isfinite(leaf))
    np.testing.assert_allclose(at.values[1][0], 0.0, atol=1e-15)
    # All points equal: a point, of length zero (to round-off), with a finite gradient.
    at = curve(flowjax.BSpline(np.ones((9, 3))), u)
    for leaf in jax.tree_util.tree_leaves((at.values[:3], at.gradients)):
        assert np.all(np.isfinite(leaf))
    assert abs(float(at.length)) < 1e-12


def test_arc_length_gradient_matches_finite_differences(x64):
    rng = np.random.default_rng(10)
    points = rng.normal(size=(9, 3))

    def length(p):
        return float(curve(flowjax.BSpline(p), 0.5).length)

    g = curve(flowjax.BSpline(points), 0.5).gradients[0].ravel()
    h = 1e-6
    steps = h * np.eye(27).reshape(27, 9, 3)
    fd = np.array([(length(points + e) - length(points - e)) / (2 * h) for e in steps])
    np.testing.assert_allclose(g, fd, atol=1e-7)
