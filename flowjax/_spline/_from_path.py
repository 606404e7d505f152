"""Splines from what the animator drew: a least-squares cubic B-spline through a path, the
number of control points it needs, and exact knot insertion (Boehm's algorithm).

All of it is set-up work on concrete NumPy arrays (it runs once, before anything is
compiled), so none of it is traced. SciPy's B-splines are imported on first use, not
with flowjax.
"""

import math

import numpy as np

DEGREE = 3
MIN_CONTROL_POINTS = 4
MAX_CONTROL_POINTS = 64
MAX_ORDER = 32


def _scipy_bspline():
    import scipy.interpolate

    return scipy.interpolate.BSpline


def _as_path(path, owner: str) -> np.ndarray:
    p = np.asarray(path, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2:
        raise ValueError(f"{owner}: `path` must have shape (k, 3), k >= 2, got {p.shape}.")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{owner}: `path` holds NaN or inf.")
    # Repeated points (a path drawn as joined pieces repeats each joint) carry no shape.
    keep = np.concatenate([[True], np.linalg.norm(np.diff(p, axis=0), axis=1) > 0])
    p = p[keep]
    if p.shape[0] < 2:
        raise ValueError(f"{owner}: `path` has no length (all its points coincide).")
    return p


def path_length(path) -> float:
    """The length of the polyline through `path`."""
    p = np.asarray(path, dtype=float)
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def turning_angle(path) -> float:
    """The total angle (radians) the polyline's direction turns through: the integral of
    its curvature over its length."""
    p = np.asarray(path, dtype=float)
    d = np.diff(p, axis=0)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    cos = np.clip(np.sum(d[1:] * d[:-1], axis=1), -1.0, 1.0)
    return float(np.sum(np.arccos(cos)))


def clamped_knots(n: int) -> np.ndarray:
    """The clamped uniform knot vector of [`flowjax.BSpline`][] `clamped=True` (domain
    `[0, n - 3]`)."""
    inner = np.arange(1, n - DEGREE, dtype=float)
    return np.concatenate([np.zeros(DEGREE + 1), inner, np.full(DEGREE + 1, n - DEGREE)])


def least_squares_control_points(path, n: int, *, smoothing: float = 1e-4) -> np.ndarray:
    """The `n` control points of the clamped cubic B-spline nearest (in least squares) to
    the points of `path`, parameterized by chord length.

    The end control points are the path's ends (a clamped curve passes through them), and
    a small second-difference penalty (`smoothing`, relative to the data term) keeps the
    solve well posed where the path has fewer points than a span needs.
    """
    p = _as_path(path, "least_squares_control_points")
    if n < MIN_CONTROL_POINTS:
        raise ValueError(f"least_squares_control_points: `n` must be >= 4, got {n}.")
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    u = s / s[-1] * (n - DEGREE)
    basis = _scipy_bspline().design_matrix(u, clamped_knots(n), DEGREE).toarray()
    # Fixed ends: solve for the inner points only.
    inner = basis[:, 1:-1]
    rhs = p - np.outer(basis[:, 0], p[0]) - np.outer(basis[:, -1], p[-1])
    d2 = np.diff(np.eye(n), 2, axis=0)  # second differences of all n points
    reg = math.sqrt(smoothing * len(p) / max(len(d2), 1))
    a = np.concatenate([inner, reg * d2[:, 1:-1]])
    b = np.concatenate([rhs, -reg * (np.outer(d2[:, 0], p[0]) + np.outer(d2[:, -1], p[-1]))])
    mid, *_ = np.linalg.lstsq(a, b, rcond=None)
    return np.concatenate([p[:1], mid, p[-1:]])


def curve_deviation(control_points: np.ndarray, path) -> float:
    """The largest distance from a point of `path` to the clamped curve of
    `control_points` (sampled densely)."""
    n = control_points.shape[0]
    curve = _scipy_bspline()(clamped_knots(n), control_points, DEGREE)
    q = curve(np.linspace(0.0, n - DEGREE, 40 * (n - DEGREE) + 1))
    p = np.asarray(path, dtype=float)
    # Distance from each path point to the nearest segment of the sampled curve.
    a, b = q[:-1], q[1:]
    ab = b - a
    t = np.clip(
        np.einsum("kmj,mj->km", p[:, None, :] - a[None], ab)
        / np.maximum(np.sum(ab * ab, 1), 1e-30),
        0.0,
        1.0,
    )
    near = a[None] + t[..., None] * ab[None]
    return float(np.max(np.min(np.linalg.norm(p[:, None, :] - near, axis=-1), axis=1)))


def choose_control_points(path, tolerance: float) -> int:
    """The fewest control points whose least-squares curve stays within `tolerance` of
    every point of `path`, starting from the count the path's turning asks for (one span
    per 45 degrees of turning, at least one per straight stretch)."""
    p = _as_path(path, "choose_control_points")
    start = MIN_CONTROL_POINTS + math.ceil(turning_angle(p) / (math.pi / 4))
    n = min(max(start, MIN_CONTROL_POINTS + 1), MAX_CONTROL_POINTS)
    while n < MAX_CONTROL_POINTS:
        if curve_deviation(least_squares_control_points(p, n), p) <= tolerance:
            return n
        n += 1
    return MAX_CONTROL_POINTS


def insert_knot(knots: np.ndarray, values: np.ndarray, u: float) -> tuple[np.ndarray, np.ndarray]:
    """Boehm's knot insertion: the knot vector and per-control-point values (points,
    strengths, ...: any array of shape `(n, ...)`) of the same cubic B-spline with one
    more knot at `u`. The curve (and every value blended by its basis) is unchanged.
    """
    t = np.asarray(knots, dtype=float)
    v = np.asarray(values, dtype=float)
    n = v.shape[0]
    if t.shape != (n + DEGREE + 1,):
        raise ValueError(f"insert_knot: expected {n + DEGREE + 1} knots for {n} values.")
    lo, hi = t[DEGREE], t[n]
    if not lo < u < hi:
        raise ValueError(f"insert_knot: `u` must lie inside the domain ({lo:g}, {hi:g}), got {u}.")
    k = int(np.searchsorted(t, u, side="right") - 1)  # t[k] <= u < t[k + 1]
    new = np.empty((n + 1, *v.shape[1:]), dtype=float)
    new[: k - DEGREE + 1] = v[: k - DEGREE + 1]
    new[k + 1 :] = v[k:]
    for i in range(k - DEGREE + 1, k + 1):
        den = t[i + DEGREE] - t[i]
        a = 0.0 if den == 0 else (u - t[i]) / den
        new[i] = (1.0 - a) * v[i - 1] + a * v[i]
    return np.insert(t, k + 1, u), new


def refine(knots: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A knot at the middle of every span of the domain (the curve unchanged, about twice
    the freedom): the coarse-to-fine step of experiments/design_strategies.py."""
    t = np.asarray(knots, dtype=float)
    n = np.asarray(values).shape[0]
    spans = np.unique(t[DEGREE : n + 1])
    for u in 0.5 * (spans[:-1] + spans[1:]):
        t, values = insert_knot(t, values, float(u))
    return t, np.asarray(values)


def min_curvature_radius(control_points: np.ndarray) -> float:
    """The smallest radius of curvature of the clamped curve of `control_points`."""
    n = control_points.shape[0]
    curve = _scipy_bspline()(clamped_knots(n), control_points, DEGREE)
    u = np.linspace(0.0, n - DEGREE, 50 * (n - DEGREE) + 1)
    d1, d2 = curve.derivative(1)(u), curve.derivative(2)(u)
    speed = np.linalg.norm(d1, axis=1)
    ok = speed > 1e-9 * max(float(np.max(speed)), 1e-30)
    kappa = np.linalg.norm(np.cross(d1, d2), axis=1)[ok] / speed[ok] ** 3
    return math.inf if not np.any(kappa > 0) else float(1.0 / np.max(kappa))


def design_from_path(
    path,
    duration: float,
    *,
    seeds=None,
    control_points: int | None = None,
    strength: float | None = None,
    radius: float | None = None,
    order: int | None = None,
) -> dict:
    """What a spline flow drawn along `path` should start from, and why.

    - control points: the least-squares clamped B-spline through the path
      (`least_squares_control_points`), with `control_points` of them, or the fewest
      that stay within 1% of the path's diameter (`choose_control_points`);
    - strength: the speed that covers the path's length in `duration`;
    - radius: four times the seeds' spread about their centre (so every seed rides the
      flow), at least 3% of the path's length, and at most 45% of the curve's tightest
      radius of curvature (so the flow of one side of a bend does not cross to the other),
      but never less than 1.5 times the spread;
    - order (quadrature nodes per segment): enough that the nodes lie closer than 0.75
      radius along the longest segment, so the flow along the curve has no gaps.

    Returns a dict with `control_points` (shape `(n, 3)`), `strength`, `radius`,
    `order` and `reasons` (one line per choice, for `flowjax fit` to print).
    """
    p = _as_path(path, "SplineFlow.from_path")
    if not (duration > 0 and math.isfinite(duration)):
        raise ValueError(f"SplineFlow.from_path: `duration` must be positive, got {duration}.")
    length = path_length(p)
    diameter = float(np.max(np.linalg.norm(p[:, None] - p[None], axis=-1)))
    reasons = []
    if control_points is None:
        n = choose_control_points(p, 0.01 * diameter)
        reasons.append(
            f"{n} control points: the fewest whose curve stays within 1% of the path's "
            f"diameter ({diameter:.3g}); it turns through {math.degrees(turning_angle(p)):.0f} "
            "degrees"
        )
    else:
        n = int(control_points)
        if not MIN_CONTROL_POINTS <= n <= MAX_CONTROL_POINTS:
            raise ValueError(
                f"SplineFlow.from_path: `control_points` must be in [{MIN_CONTROL_POINTS}, "
                f"{MAX_CONTROL_POINTS}], got {control_points}."
            )
        reasons.append(f"{n} control points (as given), least squares to the path")
    cp = least_squares_control_points(p, n)
    if strength is None:
        strength = length / duration
        reasons.append(
            f"strength {strength:.3g}: the path's length {length:.3g} over {duration:.3g} s"
        )
    if radius is None:
        spread = 0.0
        if seeds is not None:
            s = np.asarray(seeds, dtype=float).reshape(-1, 3)
            spread = float(np.max(np.linalg.norm(s - s.mean(axis=0), axis=1)))
        bend = min_curvature_radius(cp)
        radius = max(4.0 * spread, 0.03 * length)
        radius = max(min(radius, 0.45 * bend), 1.5 * spread)
        if radius <= 0:
            radius = 0.03 * length
        reasons.append(
            f"radius {radius:.3g}: from the seeds' spread {spread:.3g}, the path's length and "
            f"its tightest bend (radius {bend:.3g})"
        )
    if order is None:
        # The quadrature resolves the curve when its nodes are closer than the axial
        # extent (the radius here); otherwise the flow is a string of separate jets and
        # particles stall between them.
        seg = _longest_segment(cp)
        order = min(max(4, math.ceil(seg / (0.75 * radius))), MAX_ORDER)
        reasons.append(
            f"order {order}: Gauss-Legendre nodes per segment, so that they lie closer than "
            f"0.75 radius along its longest segment ({seg:.3g})"
        )
    return {
        "control_points": cp,
        "strength": float(strength),
        "radius": float(radius),
        "order": int(order),
        "reasons": tuple(reasons),
    }


def _longest_segment(control_points: np.ndarray) -> float:
    n = control_points.shape[0]
    curve = _scipy_bspline()(clamped_knots(n), control_points, DEGREE)
    u = np.linspace(0.0, n - DEGREE, 64 * (n - DEGREE) + 1)
    step = np.linalg.norm(np.diff(curve(u), axis=0), axis=1)
    return float(np.max(step.reshape(n - DEGREE, 64).sum(axis=1)))
