"""Cubic B-spline curves: uniform (Gates 1994, eq. 4.8-4.11) and non-uniform (eq. 4.12-4.16)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._misc import (
    as_inexact,
    compiled_at_top_level,
    error_if,
    gauss_legendre,
    is_concrete,
    safe_norm,
)

DEGREE = 3


def _uniform_knots(n: int, dtype) -> Float[Array, " n+4"]:
    # Unit spacing with the domain starting at 0: segments are [j, j + 1] for j < n - 3.
    return as_inexact(np.arange(-DEGREE, n + 1), dtype)


def _clamped_knots(n: int, dtype) -> Float[Array, " n+4"]:
    inner = np.arange(1, n - DEGREE)
    k = np.concatenate([np.zeros(DEGREE + 1), inner, np.full(DEGREE + 1, n - DEGREE)])
    return as_inexact(k, dtype)


def basis_functions(
    knots: Float[Array, " m+4"], span: Int[Array, ""], u: Float[Array, ""]
) -> Float[Array, "4"]:
    """The four nonzero cubic basis functions `B_{span-3..span, 4}(u)` (eq. 4.13-4.16).

    Computed with the triangular Cox-de Boor scheme (Piegl and Tiller, algorithm A2.2),
    which needs no division by zero on a non-degenerate span; degenerate spans (repeated
    knots) give zeros rather than NaN.
    """
    left = [jnp.zeros_like(u)] * (DEGREE + 1)
    right = [jnp.zeros_like(u)] * (DEGREE + 1)
    n = [jnp.ones_like(u)] + [jnp.zeros_like(u)] * DEGREE
    for j in range(1, DEGREE + 1):
        left[j] = u - knots[span + 1 - j]
        right[j] = knots[span + j] - u
        saved = jnp.zeros_like(u)
        for r in range(j):
            den = right[r + 1] + left[j - r]
            ok = den != 0
            temp = jnp.where(ok, n[r] / jnp.where(ok, den, 1.0), 0.0)
            n[r] = saved + right[r + 1] * temp
            saved = left[j - r] * temp
        n[j] = saved
    return jnp.stack(n)


class BSpline(eqx.Module):
    """A cubic B-spline curve in 3D.

    **Uniform** (`knots=None`): Gates (1994), eq. 4.8-4.11, with unit knot spacing and
    parameter domain `[0, n - 3]` for `n` control points (`n - 3` segments). As printed,
    the first row of the basis matrix of eq. 4.9 and the third basis function of eq.
    4.11 carry sign errors; the correct ones are `[-1, 3, -3, 1] / 6` and
    `(-3t^3 + 3t^2 + 3t + 1) / 6`. This class is tested against
    `scipy.interpolate.BSpline` and an independent Cox-de Boor recursion, not the page.

    **Non-uniform** (`knots` given): eq. 4.12-4.16, in the convention of
    `scipy.interpolate.BSpline`: `len(knots) == n + 4` and the parameter domain is
    `[knots[3], knots[n]]`. Knots must be non-decreasing.

    **Variants:** `clamped=True` repeats the end knots four times so the curve starts at
    the first control point and ends at the last; `closed=True` makes a periodic loop
    (C^2 everywhere, domain `[0, n]`), for flows that circulate.

    Outside its domain the curve continues the polynomial of its end segment (as scipy
    does with `extrapolate=True`).

    **Moving curves:** `control_points` may be a function of time returning `(n, 3)`,
    such as a [`flowjax.Keyframes`][] whose values have shape `(k, n, 3)`; the curve at
    time `t` is `spline.at(t)` (Gates 1994, end of section 4.4.3: control points that
    vary in time). A [`flowjax.SplineFlow`][] on a moving curve follows it.

    **Arguments:**

    - `control_points`: shape `(n, 3)`, `n >= 4`, or a function of time returning one.
    - `knots`: optional, shape `(n + 4,)`.
    - `clamped`, `closed`: the variants above (neither takes explicit `knots`).

    ```python
    spline = flowjax.BSpline(jnp.array([[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 1, 0.]]))
    spline.evaluate(0.5), spline.derivative(0.5), spline.arc_length()
    ```
    """

    control_points: Float[Array, "n 3"]
    knots: Float[Array, " m+4"]
    closed: bool = eqx.field(static=True)

    def __init__(
        self,
        control_points: Float[ArrayLike, "n 3"],
        knots: Float[ArrayLike, " n+4"] | None = None,
        *,
        clamped: bool = False,
        closed: bool = False,
    ):
        moving = callable(control_points)
        if moving:
            # A function of time (for example `Keyframes(times, values)` with values of
            # shape (k, n, 3)): the curve moves. Its shape is read without calling it.
            struct = jax.eval_shape(control_points, jnp.zeros(()))
            shape, dtype = struct.shape, struct.dtype
            cp = control_points
        else:
            cp = as_inexact(control_points)
            shape, dtype = cp.shape, cp.dtype
        if len(shape) != 2 or shape[1] != 3:
            raise ValueError(f"BSpline: `control_points` must have shape (n, 3), got {shape}.")
        n = shape[0]
        if n < 4:
            raise ValueError(
                f"BSpline: `control_points` must hold at least 4 points for a cubic B-spline, "
                f"got {n}."
            )
        if closed and (clamped or knots is not None):
            raise ValueError("BSpline: `closed=True` takes neither `knots` nor `clamped=True`.")
        if clamped and knots is not None:
            raise ValueError("BSpline: give either `knots` or `clamped=True`, not both.")
        if not moving and is_concrete(cp) and not np.all(np.isfinite(np.asarray(cp))):
            raise ValueError("BSpline: `control_points` hold NaN or inf.")
        if closed:
            k = _uniform_knots(n + DEGREE, dtype)
        elif clamped:
            k = _clamped_knots(n, dtype)
        elif knots is None:
            k = _uniform_knots(n, dtype)
        else:
            k = as_inexact(knots, dtype)
            if k.shape != (n + 4,):
                raise ValueError(
                    f"BSpline: `knots` must have shape (n + 4,) = ({n + 4},) for {n} control "
                    f"points, got {k.shape}."
                )
            if is_concrete(k):
                kn = np.asarray(k)
                if not np.all(np.isfinite(kn)):
                    raise ValueError("BSpline: `knots` hold NaN or inf.")
                if np.any(np.diff(kn) < 0):
                    i = int(np.argmax(np.diff(kn) < 0))
                    raise ValueError(
                        f"BSpline: `knots` must be non-decreasing, but knots[{i + 1}] = "
                        f"{kn[i + 1]} < knots[{i}] = {kn[i]}."
                    )
                if not kn[n] > kn[DEGREE]:
                    raise ValueError(
                        f"BSpline: the parameter domain [knots[3], knots[{n}]] = "
                        f"[{kn[DEGREE]}, {kn[n]}] is empty."
                    )
        self.control_points = cp
        self.knots = k
        self.closed = closed

    # -- structure (static) -------------------------------------------------------------

    @property
    def is_moving(self) -> bool:
        """Whether the control points are a function of time (see [`flowjax.BSpline.at`][])."""
        return callable(self.control_points)

    def at(self, t: Float[ArrayLike, ""]) -> "BSpline":
        """The curve at time `t`: a `BSpline` with fixed control points (itself if fixed)."""
        if not self.is_moving:
            return self
        return eqx.tree_at(
            lambda s: s.control_points, self, jnp.asarray(self.control_points(t), self.knots.dtype)
        )

    def _fixed(self, what: str) -> None:
        if self.is_moving:
            raise ValueError(
                f"BSpline.{what}: this curve's control points vary in time; call "
                f"`spline.at(t).{what}(...)` for its shape at time t."
            )

    @property
    def num_control_points(self) -> int:
        """`n`, the number of control points given."""
        if self.is_moving:
            return jax.eval_shape(self.control_points, jnp.zeros(())).shape[0]
        return self.control_points.shape[0]

    @property
    def num_segments(self) -> int:
        """The number of polynomial segments (knot spans in the domain)."""
        return self.knots.shape[0] - 2 * DEGREE - 1

    def _points(self) -> Float[Array, "m 3"]:
        return self.extend(self.control_points)

    def extend(self, values: Float[Array, "n ..."]) -> Float[Array, "m ..."]:
        """Per-control-point values as the basis sees them (wrapped round for closed loops)."""
        if self.closed:
            return jnp.concatenate([values, values[:DEGREE]], axis=0)
        return values

    @property
    def domain(self) -> tuple[Float[Array, ""], Float[Array, ""]]:
        """The parameter interval `(u_start, u_end)` the curve is defined on."""
        m = self.knots.shape[0] - DEGREE - 1
        return self.knots[DEGREE], self.knots[m]

    # -- evaluation ---------------------------------------------------------------------

    def _checked_knots(self) -> Float[Array, " m+4"]:
        k = self.knots
        return error_if(k, jnp.any(jnp.diff(k) < 0), "BSpline: `knots` must be non-decreasing.")

    def _checked(self) -> tuple[Float[Array, "m 3"], Float[Array, " m+4"]]:
        # Values are checked once per call here, not once per parameter value below: each
        # check is a branch in the compiled program.
        self._fixed("evaluate")
        cp = error_if(
            self.control_points,
            ~jnp.all(jnp.isfinite(self.control_points)),
            "BSpline: `control_points` hold NaN or inf.",
        )
        return self.extend(cp), self._checked_knots()

    def span(self, u: Float[Array, ""]) -> Int[Array, ""]:
        """The index `i` with `knots[i] <= u < knots[i + 1]`, clipped to the domain's spans.

        At and beyond the ends of the domain this is the first or last span of nonzero
        length, so a repeated knot at an end of the domain never selects an empty span
        (whose basis functions are all zero).
        """
        k = self.knots
        m = k.shape[0] - DEGREE - 1
        i = jnp.searchsorted(k, u, side="right") - 1
        first = jnp.searchsorted(k, k[DEGREE], side="right") - 1
        last = jnp.searchsorted(k, k[m], side="left") - 1
        return jnp.clip(i, first, last)

    def _basis(self, knots, u) -> tuple[Int[Array, ""], Float[Array, "4"]]:
        i = self.span(jax.lax.stop_gradient(u))
        return i, basis_functions(knots, i, u)

    def basis(self, u: Float[ArrayLike, ""]) -> tuple[Int[Array, ""], Float[Array, "4"]]:
        """`(i, B)`: the curve at `u` is `sum_j B[j] P[i - 3 + j]` (eq. 4.12)."""
        return self._basis(self._checked_knots(), jnp.asarray(u, dtype=self.knots.dtype))

    def basis_with_derivative(
        self, u: Float[ArrayLike, ""], span: Int[ArrayLike, ""] | None = None
    ) -> tuple[Int[Array, ""], Float[Array, "4"], Float[Array, "4"]]:
        """`(i, B, dB/du)`: the basis of [`flowjax.BSpline.basis`][] and its derivative,
        so a point and its tangent come from one basis evaluation.

        `span`, when the caller knows it (as for the nodes of
        [`flowjax.BSpline.quadrature`][], see `quadrature_spans`), is used instead of
        searching the knots for it.
        """
        knots = self._checked_knots()
        u = jnp.asarray(u, dtype=self.knots.dtype)
        i = self.span(jax.lax.stop_gradient(u)) if span is None else jnp.asarray(span, jnp.int32)
        b, db = jax.jvp(lambda v: basis_functions(knots, i, v), (u,), (jnp.ones_like(u),))
        return i, b, db

    @staticmethod
    def blend(i: Int[Array, ""], weights: Float[Array, "4"], values: Array) -> Array:
        """`sum_j weights[j] values[i - 3 + j]` for already extended `values`."""
        vals = jax.lax.dynamic_slice_in_dim(values, i - DEGREE, DEGREE + 1, 0)
        return jnp.tensordot(weights, vals, axes=1)

    def interpolate(self, values: Float[Array, "n ..."], u: Float[ArrayLike, ""]) -> Array:
        """Blend per-control-point `values` with the curve's own basis at parameter `u`.

        Used for strength and radius given per control point.
        """
        i, b = self.basis(u)
        return self.blend(i, b, self.extend(values))

    def _point(self, points, knots, u: Float[Array, ""]) -> Float[Array, "3"]:
        i, b = self._basis(knots, u)
        return self.blend(i, b, points)

    @compiled_at_top_level
    def evaluate(self, u: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch 3"]:
        """The point on the curve at parameter(s) `u`; returns shape `u.shape + (3,)`."""
        points, knots = self._checked()
        u = jnp.asarray(u, dtype=self.knots.dtype)
        out = jax.vmap(lambda v: self._point(points, knots, v))(u.reshape(-1))
        return out.reshape(*u.shape, 3)

    @compiled_at_top_level(static=("order",))
    def derivative(self, u: Float[ArrayLike, "*batch"], order: int = 1) -> Float[Array, "*batch 3"]:
        """The `order`-th derivative with respect to the parameter at `u` (autodiff, exact)."""
        if not isinstance(order, int) or order < 0:
            raise ValueError(f"BSpline.derivative: `order` must be an integer >= 0, got {order!r}.")
        points, knots = self._checked()

        def at(v):
            # The curve is linear in its control points, so only the four basis
            # functions are differentiated (nested forward mode in `u`, on the span
            # found once), not the span search and the blend around them.
            i = self.span(jax.lax.stop_gradient(v))

            def d(f):
                return lambda w: jax.jvp(f, (w,), (jnp.ones_like(w),))[1]

            fn = lambda w: basis_functions(knots, i, w)  # noqa: E731
            for _ in range(order):
                fn = d(fn)
            return self.blend(i, fn(v), points)

        u = jnp.asarray(u, dtype=self.knots.dtype)
        return jax.vmap(at)(u.reshape(-1)).reshape(*u.shape, 3)

    def quadrature(self, order: int) -> tuple[Float[Array, " q"], Float[Array, " q"]]:
        """Gauss-Legendre nodes `u_q` and weights `w_q` with `order` nodes per segment.

        `sum_q w_q f(u_q)` approximates the integral of `f` over the whole domain.
        """
        xi, wi = gauss_legendre(order)
        lo = self.knots[DEGREE : DEGREE + self.num_segments]
        hi = self.knots[DEGREE + 1 : DEGREE + 1 + self.num_segments]
        u = lo[:, None] + (hi - lo)[:, None] * jnp.asarray(xi, self.knots.dtype)
        w = (hi - lo)[:, None] * jnp.asarray(wi, self.knots.dtype)
        return u.reshape(-1), w.reshape(-1)

    def quadrature_spans(self, order: int) -> np.ndarray:
        """The knot span of each node of `quadrature(order)`: segment `s` is the span
        `3 + s` (known without a search, as the nodes lie inside their segments; a
        segment of zero length has zero weights and a basis of zeros)."""
        return np.repeat(np.arange(self.num_segments, dtype=np.int32) + DEGREE, order)

    def insert_knot(self, u: float) -> "BSpline":
        """The same curve with one more knot at `u` and one more control point
        (Boehm's algorithm; a non-uniform spline). Not for closed or moving curves."""
        from ._from_path import insert_knot

        self._fixed("insert_knot")
        if self.closed:
            raise ValueError("BSpline.insert_knot: not defined for closed curves.")
        knots, cp = insert_knot(np.asarray(self.knots), np.asarray(self.control_points), u)
        dtype = self.knots.dtype
        return BSpline(jnp.asarray(cp, dtype), jnp.asarray(knots, dtype))

    def arc_length(self, order: int = 16) -> Float[Array, ""]:
        """The curve's length, `int |dQ/du| du` over the domain, by Gauss-Legendre quadrature."""
        u, w = self.quadrature(order)
        return jnp.sum(w * safe_norm(self.derivative(u)))
