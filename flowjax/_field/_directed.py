"""The directed flow primitive of Gates (1994), section 4.4.2, and a smooth variant."""

from typing import ClassVar, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._custom_types import Param, Point, Scalar, TimeLike, Vector
from .._misc import (
    ParamSpec,
    as_param,
    check_shape,
    checked_params,
    nonfinite,
    not_positive,
    off_axis,
    safe_normalize,
    where_safe,
    zero_vector,
)
from ._base import AbstractField, as_point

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

    position: Param = eqx.field(converter=as_param)
    direction: Param = eqx.field(converter=as_param)
    a: Param = eqx.field(default=1.0, converter=as_param)
    b: Param = eqx.field(default=1.0, converter=as_param)
    c: Param = eqx.field(default=1.0, converter=as_param)
    profile: Profile = eqx.field(default="smooth", static=True)

    def __check_init__(self):
        check_shape("position", self.position, (3,), "DirectedFlow")
        check_shape("direction", self.direction, (3,), "DirectedFlow")
        for name in ("a", "b", "c"):
            check_shape(name, getattr(self, name), (), "DirectedFlow")
        if self.profile not in ("smooth", "gates"):
            raise ValueError(
                f"DirectedFlow: `profile` must be 'smooth' or 'gates', got {self.profile!r}."
            )

    def _param_specs(self) -> tuple[ParamSpec, ...]:
        return (
            ("position", (3,), nonfinite, "DirectedFlow: `position` holds NaN or inf."),
            ("direction", (3,), nonfinite, "DirectedFlow: `direction` holds NaN or inf."),
            ("direction", (3,), zero_vector, "DirectedFlow: `direction` must be nonzero."),
            ("a", (), not_positive, "DirectedFlow: `a` must be finite and positive."),
            ("b", (), not_positive, "DirectedFlow: `b` must be finite and positive."),
            ("c", (), nonfinite, "DirectedFlow: `c` holds NaN or inf."),
        )

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        x = as_point(x, "DirectedFlow")
        p, d, _, a, b, c = checked_params(self, self._param_specs(), t)
        return directed_velocity(x - p, safe_normalize(d), a, b, c, self.profile)


# Points evaluated together by one iteration of the batched sum below, in two independent
# halves: the `(half, q)` temporaries of each stay in cache, and XLA's CPU runtime runs the
# two halves' kernels concurrently, so both cores of a 2-core CPU work inside the loop
# (one `(chunk, q)` kernel per iteration keeps one core busy at a time).
SUM_CHUNK = 1024
_SUM_SPLIT = 2


# `2^f` on `[-1/2, 1/2]`, highest power first: the float32 coefficients of a weighted
# least-squares fit of `e^(f ln 2)`, with a relative error of 1.6e-8, below float32's
# rounding.
_EXP2_POLY = (
    0.0001533757895231247,
    0.0013399859890341759,
    0.009618519805371761,
    0.05550329014658928,
    0.24022646248340607,
    0.6931471824645996,
    1.0,
)
_LOG2_E = 1.4426950408889634
_LN_2 = 0.6931471805599453


def _gaussian_exp2(arg):
    # `2^arg` for the Gaussian's exponent in base 2, `arg <= 0` (up to round-off). In
    # float32, `2^n 2^f` with `n = round(arg)`, `f = arg - n` (exact, so there is no
    # range reduction by `ln 2` in two parts, as for `e^arg`) and a degree-6 polynomial:
    # about half the operations of XLA's `exp`, which also clamps an argument of either
    # sign, and this is the costliest part of the sum over pairs. Below `arg = -125` the
    # value stays at `2^-125 = 2.4e-38` rather than going subnormal (a weight of
    # nothing). Other dtypes use `jnp.exp2`.
    if arg.dtype != jnp.float32:
        return jnp.exp2(arg)
    arg = jnp.maximum(arg, -125.0)
    n = jnp.round(arg)
    f = arg - n
    p = _EXP2_POLY[0]
    for c in _EXP2_POLY[1:]:
        p = p * f + c
    # `p / 2^-n` (exact: a power of two) rather than `p * 2^n` or adding `n` to the
    # exponent bits: XLA counts a division as expensive, so it computes the result once
    # and stores it, instead of recomputing the whole pass inside each of the two passes
    # that use it (measured at 10^6 points: 1.15x faster than adding to the bits, and a
    # run-time fusion boundary instead costs more than it saves).
    inv_scale = jax.lax.bitcast_convert_type(
        jax.lax.shift_left(127 - n.astype(jnp.int32), jnp.int32(23)), jnp.float32
    )
    return p / inv_scale


def _smooth_pairs(x, pt, dt, w, wia2, m2, k2):
    # Every (point, node) pair, component by component, from node data laid out as
    # contiguous rows (`pt`, `dt` are `(3, q)`: a strided `(q, 3)` column costs XLA a
    # shuffle per vector and made this pass 1.5x slower, measured). The offsets `x - p`
    # are formed exactly (not by expanding `|x - p|^2`, which cancels catastrophically
    # far from the origin). The exponent is kept in base 2: `arg = (-rho^2 / b^2 - z^2
    # / a^2) / ln 2`, written with `r^2 = rho^2 + z^2` and the node constants `m2 = -1 /
    # (b^2 ln 2)`, `k2 = (1/b^2 - 1/a^2) / ln 2`; `E = 2^arg`, `c1 = w E z / a^2` and
    # `c2 = w E (1 - rho^2/b^2) - c1 z = w E (1 + arg ln 2)`.
    rx = x[:, 0:1] - pt[0]
    ry = x[:, 1:2] - pt[1]
    rz = x[:, 2:3] - pt[2]
    z = rx * dt[0] + ry * dt[1] + rz * dt[2]
    zz = z * z
    r2 = rx * rx + ry * ry + rz * rz
    arg = r2 * m2 + zz * k2
    g = _gaussian_exp2(arg)
    c1 = g * (z * wia2)
    c2 = g * (w + arg * (w * _LN_2))
    return z, zz, r2, arg, g, c1, c2


def _smooth_combine(x, c1, c2, pt, dt):
    # `sum_q c1 (x - p) + c2 d = x sum_q c1 - c1 @ P + c2 @ D`, the first two as one
    # matrix product with `[-P, 1]`. The node matrices are `(k, q)`, so that the sums over
    # points in the transposed (reverse-mode) products come out as `(k, q)` products of a
    # small matrix with the `(n, q)` array, which XLA's CPU backend does about ten times
    # faster than the `(q, k)` arrangement (measured).
    p4t = jnp.concatenate([-pt, jnp.ones_like(pt[:1])], axis=0)
    o = c1 @ p4t.T
    return o[:, :3] + x * o[:, 3:] + c2 @ dt.T, o


@jax.custom_jvp
def _smooth_sum_chunk(x, pt, dt, w, wia2, m2, k2):
    # The smooth-profile sum over nodes for one chunk of points; the node data come
    # prepared by `_smooth_node_data`. Its derivative rule below is written by hand.
    c1, c2 = _smooth_pairs(x, pt, dt, w, wia2, m2, k2)[5:]
    return _smooth_combine(x, c1, c2, pt, dt)[0]


@_smooth_sum_chunk.defjvp
def _smooth_sum_chunk_jvp(primals, tangents):
    # Linear in the tangents, and arranged so that its transpose (what reverse mode runs)
    # is a few fused elementwise passes over the pairs plus matrix products: the tangents
    # of the per-pair quantities `z = r.d` and `r^2` come from matrix products of the
    # point tangents (`tx`) and node tangents, and every sum over points in the transpose
    # is a product with a small matrix on the left. Autodiff of the forward instead
    # differentiates each component of every offset separately, with many more passes
    # over the pairs (see the performance guide). A `custom_jvp` (not `custom_vjp`)
    # keeps forward mode (`jax.jvp`, `jax.jacfwd`, `jax.hessian`) working.
    x, pt, dt, w, wia2, m2, k2 = primals
    tx, tpt, tdt, tw, twia2, tm2, tk2 = tangents
    z, zz, r2, arg, g, c1, c2 = _smooth_pairs(*primals)
    out, o = _smooth_combine(x, c1, c2, pt, dt)
    x1 = jnp.concatenate([x, jnp.ones_like(x[:, :1])], axis=1)
    # dz = (tx - tp).d + r.td and dr2 = 2 r.(tx - tp), with r.v = x.v - p.v for node
    # tangents v (the same expansion as `_smooth_combine`).
    tz_node = jnp.concatenate([tdt, -jnp.sum(pt * tdt + tpt * dt, axis=0, keepdims=True)])
    tr_node = jnp.concatenate([-2.0 * tpt, 2.0 * jnp.sum(pt * tpt, axis=0, keepdims=True)])
    dz = tx @ dt + x1 @ tz_node
    dr2 = 2.0 * jnp.sum(x * tx, axis=-1, keepdims=True) - 2.0 * (tx @ pt) + x1 @ tr_node
    # With `E = 2^arg`, `dE = E ln 2 darg`; the factor `ln 2` is folded into `darg`.
    darg = _LN_2 * (m2 * dr2 + (2.0 * k2) * (z * dz) + r2 * tm2 + zz * tk2)
    dc1 = c1 * darg + (g * wia2) * dz + (g * z) * twia2
    dc2 = (c2 + g * w) * darg + (g * (1.0 + arg * _LN_2)) * tw
    p4t = jnp.concatenate([-pt, jnp.ones_like(pt[:1])], axis=0)
    do = dc1 @ p4t.T
    dout = tx * o[:, 3:] + x * do[:, 3:] + do[:, :3] - c1 @ tpt.T + dc2 @ dt.T + c2 @ tdt.T
    return out, dout


def _smooth_node_data(positions, directions, weights, a, b):
    # Per-node constants, computed once outside the loop over chunks of points (see
    # `_smooth_pairs`).
    ia2 = 1.0 / (a * a)
    ib2 = 1.0 / (b * b)
    return (
        positions.T,
        directions.T,
        weights,
        weights * ia2,
        -ib2 * _LOG2_E,
        (ib2 - ia2) * _LOG2_E,
    )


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
    chunk: int = SUM_CHUNK,
) -> Float[Array, "n 3"]:
    """`sum_q weights_q v_dir(x_n - positions_q; directions_q, a_q, b_q, 1)` for many points.

    The batched form of a sum of directed flow primitives (what a spline primitive is
    after quadrature, Gates 1994, eq. 4.17): the same values as evaluating each point
    on its own, arranged for throughput. Points go in chunks of `chunk` (a static
    `lax.map`, so memory is bounded), each as two independent halves that run
    concurrently. The smooth profile has a hand-written derivative rule
    (`jax.custom_jvp`: forward and reverse mode, any order); the kernel is
    rematerialized chunk by chunk in reverse mode. For unit directions (all that spline
    flows pass) its derivatives are those of the per-point formula.
    """
    dtype = jnp.result_type(points, positions)
    points = points.astype(dtype)
    args = tuple(jnp.asarray(v, dtype) for v in (positions, directions, weights, a, b))
    if profile == "smooth":
        kernel = jax.checkpoint(_smooth_sum_chunk)
        args = _smooth_node_data(*args)
    else:
        kernel = jax.checkpoint(_gates_sum_chunk)
    n = points.shape[0]
    if n <= chunk:
        return kernel(points, *args)
    split = _SUM_SPLIT if chunk % _SUM_SPLIT == 0 else 1

    def body(c):
        # Independent halves: XLA runs their kernels concurrently (see `SUM_CHUNK`).
        parts = [kernel(h, *args) for h in jnp.split(c, split)]
        return jnp.concatenate(parts) if split > 1 else parts[0]

    pad = (-n) % chunk
    # Padding repeats the first point (finite, so no NaN enters a gradient), then is cut.
    padded = jnp.concatenate([points, jnp.broadcast_to(points[:1], (pad, 3))])
    out = jax.lax.map(body, padded.reshape(-1, chunk, 3))
    return out.reshape(-1, 3)[:n]
