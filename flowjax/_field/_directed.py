"""The directed flow primitive of Gates (1994), section 4.4.2, and a smooth variant."""

import abc
from typing import ClassVar, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._custom_types import Param, Point, Scalar, TimeLike, Vector
from .._kernels._chunks import chunk_size, map_chunks
from .._kernels._directed import SUM_CHUNK, SUM_SPLIT, smooth_node_data, smooth_sum_chunk
from .._misc import as_param, off_axis, safe_normalize, where_safe
from ._base import AbstractField, as_point
from ._schema import Option, Parameter, declared_values

Profile = Literal["smooth", "gates"]


def directed_velocity(
    r: Float[Array, "3"],
    direction: Float[Array, "3"],
    a: Scalar,
    b: Scalar,
    c: Scalar,
    profile: Profile,
) -> Float[Array, "3"]:
    """Velocity of a directed flow primitive at offset `r = x - p`; `direction` is a unit vector.

    See [`flowjax.DirectedFlow`][] for the formulas. Used by the spline primitive too.
    """
    z = jnp.dot(r, direction)
    r_perp = r - z * direction
    rho2 = jnp.sum(r_perp * r_perp)
    if profile == "smooth":
        a2, b2 = a * a, b * b
        e = jnp.exp(-rho2 / b2 - z * z / a2)
        return c * e * ((z / a2) * r_perp + (1.0 - rho2 / b2) * direction)
    # Gates (1994), eq. 4.4-4.6 with f(r) = 0. Both terms are singular on the axis
    # (rho = 0): v_z ~ c / (2 a b rho) and r-hat is undefined. The axis returns zero.
    ok = off_axis(rho2, rho2 + z * z)
    rho = where_safe(ok, jnp.sqrt, rho2)
    inv_rho = where_safe(ok, lambda s: 1.0 / jnp.sqrt(s), rho2)
    q = b + rho2
    az = a + z * z
    v_r_over_rho = c * z / (az * az * q) * inv_rho
    v_z = c / (2.0 * az) * (inv_rho / q - 2.0 * rho / (q * q))
    return v_r_over_rho * r_perp + jnp.where(ok, v_z, 0.0) * direction


class DirectedFlow(AbstractField):
    """The directed flow primitive: a localized jet along `direction` (Gates 1994, section 4.4.2).

    In the local frame whose `z` axis is `direction` (cylindrical `(rho, theta, z)` about
    `position`), two profiles are offered, both exactly divergence-free and with no swirl
    (`v_theta = 0`).

    **`profile="smooth"` (the default).** Derived from the Stokes stream function

    `psi(rho, z) = (c / 2) rho^2 exp(-rho^2 / b^2 - z^2 / a^2)`,

    for which `v_rho = -(1/rho) d psi / dz` and `v_z = (1/rho) d psi / d rho` satisfy
    the continuity equation in cylindrical coordinates (eq. 4.7) identically. This gives

    - `v_rho = c rho z / a^2 exp(-rho^2 / b^2 - z^2 / a^2)`,
    - `v_z = c (1 - rho^2 / b^2) exp(-rho^2 / b^2 - z^2 / a^2)`,

    i.e. in Cartesian form `v = c E ((z / a^2) r_perp + (1 - rho^2 / b^2) d)`, which is
    smooth everywhere (it depends on `rho^2`, not `rho`). The speed is `c` at the
    origin and is largest there whenever `b <= 5 a` (beyond about `5.3 a`, a weak off-axis
    maximum of the radial part can exceed it); it decays like a Gaussian along (`a`,
    a length: the axial extent) and across (`b`, a length: the radius) the axis. Since
    the stream function vanishes far away, the net flux through any plane is zero: the
    flow returns outside `rho = b` (where `v_z < 0`), as any localized incompressible
    jet must.

    **`profile="gates"`.** Eq. 4.4-4.6 exactly, with `f(r) = 0`:

    - `v_r = c z / ((a + z^2)^2 (b + r^2))`,
    - `v_z = c / (2 (a + z^2)) (1 / (r (b + r^2)) - 2 r / (b + r^2)^2)`,

    where `a` and `b` have units of length squared. Its stream function is
    `psi = c r / (2 (a + z^2)(b + r^2))`, which grows like `r` (not `r^2`) off the
    axis, so `v_z` grows like `c / (2 a b r)` near the axis: the velocity is *not*
    largest at the origin, as the thesis says, but unbounded along the whole axis. The
    axis itself returns zero, so no NaN reaches the user; use the smooth profile where
    particles pass close to the axis.

    **Arguments:**

    - `position`: the origin `p`, shape `(3,)`.
    - `direction`: the jet direction, shape `(3,)` (normalized internally).
    - `a`, `b`, `c`: the profile constants above (scalars, positive `a` and `b`).
    - `profile`: `"smooth"` or `"gates"`.
    """

    _arithmetic_bound: ClassVar[bool] = True
    # `a` and `b` are lengths for the smooth profile, lengths squared for Gates's.
    schema: ClassVar = (
        Parameter("position", (3,), unit="position"),
        Parameter("direction", (3,), "nonzero", unit="direction", new=(1.0, 0.0, 0.0)),
        Parameter(
            "a", (), "positive", unit="length or length^2", required=False, default=1.0, new=0.5
        ),
        Parameter(
            "b", (), "positive", unit="length or length^2", required=False, default=1.0, new=0.25
        ),
        Parameter("c", (), unit="length/time", required=False, default=1.0),
        Option("profile", ("smooth", "gates"), "smooth"),
    )

    position: Param = eqx.field(converter=as_param)
    direction: Param = eqx.field(converter=as_param)
    a: Param = eqx.field(default=1.0, converter=as_param)
    b: Param = eqx.field(default=1.0, converter=as_param)
    c: Param = eqx.field(default=1.0, converter=as_param)
    profile: Profile = eqx.field(default="smooth", static=True)

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        x = as_point(x, "DirectedFlow")
        p, d, a, b, c = declared_values(self, t)
        return directed_velocity(x - p, safe_normalize(d), a, b, c, self.profile)


def _gates_sum_chunk(x, positions, directions, weights, a, b):
    one = jnp.ones((), weights.dtype)
    per = jax.vmap(
        lambda xi: jax.vmap(
            lambda p, d, ai, bi: directed_velocity(xi - p, d, ai, bi, one, "gates")
        )(positions, directions, a, b)
    )(x)
    return jnp.einsum("q,nqc->nc", weights, per)


def directed_sum_many(
    points: Float[Array, "n 3"],
    positions: Float[Array, "q 3"],
    directions: Float[Array, "q 3"],
    weights: Float[Array, " q"],
    a: Float[Array, " q"],
    b: Float[Array, " q"],
    profile: Profile,
    chunk: int | None = None,
) -> Float[Array, "n 3"]:
    """`sum_q weights_q v_dir(x_n - positions_q; directions_q, a_q, b_q, 1)` for many points.

    The batched form of a sum of directed flow primitives (what a spline primitive is
    after quadrature, Gates 1994, eq. 4.17): the same values as evaluating each point
    on its own, arranged for throughput (the smooth profile's kernel is in
    `flowjax/_kernels/_directed.py`). Points go in chunks of `chunk` (a static
    `lax.map`, so memory is bounded; by default chosen per backend), each as two
    independent halves that run concurrently. The smooth profile has a hand-written derivative rule
    (`jax.custom_jvp`: forward and reverse mode, any order); the kernel is
    rematerialized chunk by chunk in reverse mode. For unit directions (all that spline
    flows pass) its derivatives are those of the per-point formula.
    """
    dtype = jnp.result_type(points, positions)
    points = points.astype(dtype)
    args = tuple(jnp.asarray(v, dtype) for v in (positions, directions, weights, a, b))
    if profile == "smooth":
        kernel = jax.checkpoint(smooth_sum_chunk)
        args = smooth_node_data(*args)
    else:
        kernel = jax.checkpoint(_gates_sum_chunk)
    chunk = chunk_size(SUM_CHUNK) if chunk is None else chunk
    split = SUM_SPLIT if points.shape[0] > chunk and chunk % SUM_SPLIT == 0 else 1

    def body(c):
        # Independent halves: XLA runs their kernels concurrently (see `SUM_CHUNK`).
        parts = [kernel(h, *args) for h in jnp.split(c, split)]
        return jnp.concatenate(parts) if split > 1 else parts[0]

    return map_chunks(body, points, chunk)


class AbstractDirectedSum(AbstractField):
    """A field that is a weighted sum of directed flow primitives (Gates 1994, eq. 4.17:
    a spline primitive after quadrature): [`flowjax.SplineFlow`][] and
    [`flowjax.DirectedFlowSum`][].

    Its terms are declared by `directed_terms`, so that a
    [`flowjax.Superposition`][] merges the terms of all its directed sums of one profile
    into one batched sum (many spline flows cost one pass over the points), and its
    `evaluate_many` is that batched sum.
    """

    profile: eqx.AbstractVar[Profile]

    @abc.abstractmethod
    def directed_terms(self, t: TimeLike = 0.0) -> tuple[Array, Array, Array, Array, Array]:
        """`(positions, directions, weights, a, b)` of the terms at time `t`: node
        positions and unit directions, shape `(q, 3)`, and per-node weights and profile
        constants, shape `(q,)`."""

    def evaluate_many(self, points: Float[Array, "n 3"], t: TimeLike = 0.0) -> Float[Array, "n 3"]:
        """The sum at many points at once, shape `(n, 3)`: the same values as `__call__`
        at each point, to round-off.

        For the smooth profile, every (point, node) pair is one fused elementwise pass
        and the sum over nodes is a matrix product, in chunks of points that stay in
        cache: an order of magnitude faster than `jax.vmap` of `__call__` on CPU (see
        the performance guide). Used by [`flowjax.sample`][] and [`flowjax.advect`][].
        """
        return directed_sum_many(points, *self.directed_terms(t), self.profile)
