"""The batched sum of smooth directed flow primitives over (point, node) pairs.

What a spline flow is after quadrature (Gates 1994, eq. 4.17), evaluated at many points
at once: every pair's elementwise work fused, component by component, and the sum over
nodes as matrix products, with a derivative rule written by hand so that forward and
reverse mode are as fast. The per-point formula it equals is
`flowjax._field._directed.directed_velocity` (profile `"smooth"`); the tests compare the
two in float64 (tests/test_directed_fast.py). See the performance guide for the
measurements behind each choice.
"""

import jax
import jax.numpy as jnp

# Points evaluated together on the CPU by one iteration of the batched sum (`chunk_size`
# gives other backends more), in two independent halves: the `(half, q)` temporaries of
# each stay in cache, and XLA's CPU runtime runs the two halves' kernels concurrently, so
# both cores of a 2-core CPU work inside the loop (one `(chunk, q)` kernel per iteration
# keeps one core busy at a time).
SUM_CHUNK = 1024
SUM_SPLIT = 2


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
def smooth_sum_chunk(x, pt, dt, w, wia2, m2, k2):
    # The smooth-profile sum over nodes for one chunk of points; the node data come
    # prepared by `smooth_node_data`. Its derivative rule below is written by hand.
    c1, c2 = _smooth_pairs(x, pt, dt, w, wia2, m2, k2)[5:]
    return _smooth_combine(x, c1, c2, pt, dt)[0]


@smooth_sum_chunk.defjvp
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


def smooth_node_data(positions, directions, weights, a, b):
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
