"""The spline flow primitive: directed flow distributed along a cubic B-spline (eq. 4.17)."""

import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._custom_types import Point, TimeLike, Vector
from .._field._base import AbstractField, as_point
from .._field._directed import AbstractDirectedSum, Profile, directed_velocity
from .._field._schema import UNBOUNDED, Option, Parameter
from .._misc import at_time, branched_error_if, safe_norm, safe_normalize
from ._bspline import BSpline


def _per_point(name: str, value, n: int, dtype) -> Float[Array, "..."]:
    if callable(value):  # a function of time; its shape is checked when evaluated
        return value
    arr = jnp.asarray(value, dtype=dtype)
    if arr.shape not in ((), (n,)):
        raise ValueError(
            f"SplineFlow: `{name}` must be a scalar or have one value per control point, shape "
            f"({n},), got shape {arr.shape}."
        )
    return arr


class SplineFlow(AbstractDirectedSum):
    """A flow whose streamlines follow a cubic B-spline: Gates (1994), section 4.4.3, eq. 4.17.

    Directed flow primitives ([`flowjax.DirectedFlow`][]) are distributed along the
    curve `Q(u)`, each oriented along the unit tangent and weighted by the arc-length
    element `ds = |dQ/du| du`:

    `v(x) = int c(u) v_dir(x - Q(u); T(u), a(u), b(u)) |dQ/du| du`,

    and the integral is approximated by Gauss-Legendre quadrature with `order` nodes per
    segment. The result is a finite sum of divergence-free fields, so the *discrete*
    field is exactly divergence-free too, at any order.

    With the default smooth profile, each node's primitive is normalized by
    `a sqrt(pi)` (the integral of its axial Gaussian), so along a straight spline
    `strength` is the flow speed on the curve itself; `radius` is the distance from the
    curve at which the along-curve speed has fallen to zero (with a gentle return flow
    outside), and `axial_extent` (default: `radius`) sets how far each node's influence
    reaches along the curve. The quadrature resolves the curve when the node spacing,
    about `segment length / order`, is below `axial_extent`.

    With `profile="gates"`, the thesis's own primitive (eq. 4.4-4.6) is integrated
    without normalization, with `a = axial_extent^2`, `b = radius^2` and
    `c = strength`; its speed is unbounded on the curve.

    Strength, radius and axial extent may be given per control point: they are
    interpolated along the curve with the spline's own basis, so the animator controls
    the speed at each point of the curve. Where the tangent vanishes (coincident control
    points) the node contributes nothing, and no NaN appears.

    **Arguments:**

    - `spline`: a [`flowjax.BSpline`][], whose control points may move in time.
    - `strength`: scalar or shape `(n,)`, or a function of time returning one; speed on
      the curve (scene units per second).
    - `radius`: scalar or shape `(n,)`, positive; radius of influence (scene units).
    - `axial_extent`: scalar, shape `(n,)`, or `None` (same as `radius`).
    - `order`: Gauss-Legendre nodes per segment.
    - `profile`: `"smooth"` or `"gates"`.

    ```python
    spline = flowjax.BSpline(jnp.array([[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 1, 0.]]))
    flow = flowjax.SplineFlow(spline, strength=1.0, radius=0.5)
    flow(jnp.array([1.5, 0.5, 0.0]), 0.0)
    ```
    """

    _arithmetic_bound: ClassVar[bool] = True
    # The values along the curve are checked where they are interpolated (`nodes`); the
    # spline is a module of its own.
    schema: ClassVar = (
        Parameter(
            "strength", (), unit="length/time", required=False, default=1.0, new=1.0, per_point=True
        ),
        Parameter(
            "radius",
            (),
            "positive",
            unit="length",
            required=False,
            default=1.0,
            new=0.3,
            per_point=True,
        ),
        Parameter("axial_extent", (), "positive", unit="length", required=False, per_point=True),
        Option("order", range(1, UNBOUNDED), 4, editor_range=(1, 16)),
        Option("profile", ("smooth", "gates"), "smooth"),
    )

    spline: BSpline
    strength: Float[Array, "..."]
    radius: Float[Array, "..."]
    axial_extent: Float[Array, "..."]
    order: int = eqx.field(static=True)
    profile: Profile = eqx.field(static=True)

    def __init__(
        self,
        spline: BSpline,
        strength: Float[ArrayLike, "..."] = 1.0,
        radius: Float[ArrayLike, "..."] = 1.0,
        axial_extent: Float[ArrayLike, "..."] | None = None,
        order: int = 4,
        profile: Profile = "smooth",
    ):
        if not isinstance(spline, BSpline):
            raise ValueError(
                f"SplineFlow: `spline` must be a BSpline, got {type(spline).__name__}."
            )
        n = spline.num_control_points
        dtype = spline.knots.dtype
        self.spline = spline
        self.strength = _per_point("strength", strength, n, dtype)
        self.radius = _per_point("radius", radius, n, dtype)
        self.axial_extent = _per_point(
            "axial_extent", radius if axial_extent is None else axial_extent, n, dtype
        )
        self.order = order
        self.profile = profile

    @classmethod
    def from_path(
        cls,
        path: Float[ArrayLike, "k 3"],
        duration: float,
        *,
        seeds: Float[ArrayLike, "m 3"] | None = None,
        control_points: int | None = None,
        strength: float | None = None,
        radius: float | None = None,
        order: int | None = None,
        profile: Profile = "smooth",
    ) -> "SplineFlow":
        """A spline flow along a path the animator drew: the start of an inverse design.

        The clamped cubic B-spline is the least-squares fit to the path's points (by
        chord length, ends on the path's ends), with `control_points` of them or the
        fewest whose curve stays within 1% of the path's diameter; the strength covers
        the path's length in `duration` seconds; the radius comes from the spread of
        `seeds` (the particles that should follow the path), the path's length and its
        tightest bend; the quadrature order puts its nodes closer than the radius. Any
        of them may be given instead.
        [`flowjax.design_from_path`][] returns the same choices with the reasons.

        ```python
        s = jnp.linspace(0, 1, 50)
        path = jnp.stack([2 * s, jnp.sin(3 * s), 0 * s], axis=1)
        flow = flowjax.SplineFlow.from_path(path, duration=2.0)
        ```
        """
        from ._from_path import design_from_path

        d = design_from_path(
            np.asarray(path),
            duration,
            seeds=None if seeds is None else np.asarray(seeds),
            control_points=control_points,
            strength=strength,
            radius=radius,
            order=order,
        )
        dtype = jnp.result_type(float)
        spline = BSpline(jnp.asarray(d["control_points"], dtype), clamped=True)
        n = spline.num_control_points
        return cls(
            spline,
            strength=jnp.full((n,), d["strength"], dtype),
            radius=jnp.asarray(d["radius"], dtype),
            order=d["order"],
            profile=profile,
        )

    def nodes(
        self,
    ) -> tuple[Float[Array, "q 3"], Float[Array, "q 3"], Float[Array, " q"], Array, Array]:
        """The quadrature nodes: positions, unit tangents, weights (strength times `ds`,
        normalized for the smooth profile), and the profile constants `a` and `b`.

        Independent of the evaluation point, so under `jax.vmap` over points these are
        computed once.
        """
        spline = self.spline
        points, _ = spline._checked()
        u, w = spline.quadrature(self.order)
        spans = jnp.asarray(spline.quadrature_spans(self.order))
        span, b, db = jax.vmap(spline.basis_with_derivative)(u, spans)
        blend = jax.vmap(spline.blend, in_axes=(0, 0, None))
        pos = blend(span, b, points)
        tangent = blend(span, db, points)

        def along(values):
            if values.ndim == 0:
                return jnp.broadcast_to(values, u.shape)
            return blend(span, b, spline.extend(values))

        c, radius, extent = along(self.strength), along(self.radius), along(self.axial_extent)
        # The three checks as one branch in the compiled program, first failure reported.
        bads = jnp.stack([~jnp.all(radius > 0), ~jnp.all(extent > 0), ~jnp.all(jnp.isfinite(c))])
        radius, extent, c = branched_error_if(
            (radius, extent, c),
            jnp.any(bads),
            jnp.argmax(bads),
            [
                "SplineFlow: `radius` must be positive.",
                "SplineFlow: `axial_extent` must be positive.",
                "SplineFlow: `strength` holds NaN or inf.",
            ],
        )
        speed = safe_norm(tangent)
        direction = safe_normalize(tangent)
        if self.profile == "smooth":
            weight = w * speed * c / (extent * math.sqrt(math.pi))
            return pos, direction, weight, extent, radius
        return pos, direction, w * speed * c, extent**2, radius**2

    @property
    def is_moving(self) -> bool:
        """Whether the curve or any per-point value varies in time."""
        return self.spline.is_moving or any(
            callable(v) for v in (self.strength, self.radius, self.axial_extent)
        )

    def at(self, t: TimeLike) -> "SplineFlow":
        """This flow frozen at time `t` (itself if nothing varies in time)."""
        if not self.is_moving:
            return self
        n = self.spline.num_control_points
        dtype = self.spline.knots.dtype
        values = [
            _per_point(name, at_time(v, t), n, dtype)
            for name, v in (
                ("strength", self.strength),
                ("radius", self.radius),
                ("axial_extent", self.axial_extent),
            )
        ]
        return eqx.tree_at(
            lambda f: (f.spline, f.strength, f.radius, f.axial_extent),
            self,
            (self.spline.at(t), *values),
        )

    # `prepare` is array work only, so the spline flows of a scene are prepared as one
    # `vmap` (see `flowjax.prepare`).
    _has_preparation: ClassVar[bool] = True
    _prepare_vmappable: ClassVar[bool] = True

    def prepare(self) -> "AbstractField":
        """The quadrature nodes as a [`flowjax.DirectedFlowSum`][] (the same field).

        A flow that varies in time has nothing to precompute and returns itself.
        """
        if self.is_moving:
            return self
        pos, direction, weight, a, b = self.nodes()
        return DirectedFlowSum(pos, direction, weight, a, b, self.profile)

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        x = as_point(x, "SplineFlow")
        flow = self.at(t)
        pos, direction, weight, a, b = flow.nodes()
        return DirectedFlowSum(pos, direction, weight, a, b, self.profile)(x, t)

    def directed_terms(self, t: TimeLike = 0.0) -> tuple[Array, Array, Array, Array, Array]:
        """The quadrature nodes at time `t`, as [`flowjax.SplineFlow.nodes`][] gives them:
        a superposition merges the nodes of all its spline flows into one batched sum."""
        return self.at(t).nodes()


class DirectedFlowSum(AbstractDirectedSum):
    """A weighted sum of directed flow primitives, `sum_q w_q v_dir(x - p_q; d_q, a_q, b_q)`.

    What a [`flowjax.SplineFlow`][] is after quadrature (eq. 4.17): the nodes computed
    once, so that evaluating many points or time steps costs only the sum. Exactly
    divergence-free, as each term is.

    **Arguments:**

    - `positions`: node positions, shape `(q, 3)`.
    - `directions`: unit directions, shape `(q, 3)`.
    - `weights`: shape `(q,)`.
    - `a`, `b`: profile constants per node, shape `(q,)`.
    - `profile`: `"smooth"` or `"gates"`.
    """

    _arithmetic_bound: ClassVar[bool] = True

    positions: Float[Array, "q 3"]
    directions: Float[Array, "q 3"]
    weights: Float[Array, " q"]
    a: Float[Array, " q"]
    b: Float[Array, " q"]
    profile: Profile = eqx.field(static=True)

    def __check_init__(self):
        q = jnp.shape(self.weights)
        if jnp.ndim(self.weights) != 1:
            raise ValueError(f"DirectedFlowSum: `weights` must have shape (q,), got {q}.")
        for name in ("positions", "directions"):
            if jnp.shape(getattr(self, name)) != (*q, 3):
                raise ValueError(f"DirectedFlowSum: `{name}` must have shape ({q[0]}, 3).")
        for name in ("a", "b"):
            if jnp.shape(getattr(self, name)) != q:
                raise ValueError(f"DirectedFlowSum: `{name}` must have shape ({q[0]},).")

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        x = as_point(x, "DirectedFlowSum")
        one = jnp.ones((), self.weights.dtype)
        per_node = jax.vmap(
            lambda p, d, ai, bi: directed_velocity(x - p, d, ai, bi, one, self.profile)
        )(self.positions, self.directions, self.a, self.b)
        return jnp.tensordot(self.weights, per_node, axes=1)

    def directed_terms(self, t: TimeLike = 0.0) -> tuple[Array, Array, Array, Array, Array]:
        """`(positions, directions, weights, a, b)`: a superposition merges the terms of
        all its directed flow sums into one batched sum."""
        del t
        return self.positions, self.directions, self.weights, self.a, self.b
