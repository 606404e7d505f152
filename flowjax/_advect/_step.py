"""The step engine: one explicit step of the particle ODE `dx/dt = v(x, t)`, for one
particle or for all of them at once through the field's batched evaluation."""

import functools
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._custom_types import TimeLike
from .._field._base import AbstractField


class Velocities(eqx.Module):
    """A field's velocities at every point of an array of points at once.

    The step engine's one way into a field: it calls
    [`flowjax.AbstractField.evaluate_many`][], so every integration loop (advection,
    particle buffers and emitters, turbulence's vortices, streamlines) reaches the
    field's batched kernels. Takes points of shape `(3,)` or `(..., 3)`.
    """

    field: AbstractField

    def __call__(self, x: Float[Array, "*n 3"], t: TimeLike) -> Float[Array, "*n 3"]:
        flat = x.reshape(-1, 3)
        return self.field.evaluate_many(flat, t).astype(x.dtype).reshape(x.shape)


def velocities(field: AbstractField | Callable) -> Callable:
    """`field` as a function of `(points, t)` for the step engine: a flowjax field through
    its batched evaluation ([`Velocities`][]); any other callable (a velocity function of
    its own, say a normalized one for streamlines) as it is."""
    if isinstance(field, AbstractField):
        return Velocities(field)
    return field


def _step_lengths(dt, h, x):
    # `h`: how far the positions step (`dt` unless given, for example per particle, shape
    # `(N, 1)`); the times step by `dt`.
    return jnp.asarray(dt, x.dtype) if h is None else h


def rk4_step(
    field, x: Float[Array, "*n 3"], t: TimeLike, dt: TimeLike, h=None
) -> Float[Array, "*n 3"]:
    """The classical fourth-order Runge-Kutta step from `x` at time `t`.

    `x` is one particle, shape `(3,)`, or many, shape `(N, 3)`: all are stepped at once
    through the field's batched evaluation. `field` is a flowjax field or any function
    `(points, t) -> velocities` of the same shape. The four stages are a `lax.scan`, so
    the field is traced and compiled once per step rather than four times (a
    20-primitive scene compiled about 3x faster). `h` (optional, for example shape
    `(N, 1)`) is how far the positions step, where it differs from `dt` (a particle
    with `h = 0` stays where it is, and every stage evaluates the field there).
    """
    v = velocities(field)
    x = jnp.asarray(x)
    dtype = x.dtype
    dt = jnp.asarray(dt, dtype)
    h = _step_lengths(dt, h, x)
    a = jnp.asarray([0.0, 0.5, 0.5, 1.0], dtype)
    b = jnp.asarray([1.0, 2.0, 2.0, 1.0], dtype) / 6.0

    def stage(carry, ab):
        k_prev, acc = carry
        ai, bi = ab
        k = v(x + (ai * h) * k_prev, t + ai * dt)
        return (k, acc + bi * k), None

    zero = jnp.zeros_like(x)
    (_, acc), _ = jax.lax.scan(stage, (zero, zero), (a, b))
    return x + h * acc


def euler_step(
    field, x: Float[Array, "*n 3"], t: TimeLike, dt: TimeLike, h=None
) -> Float[Array, "*n 3"]:
    """The forward Euler step (first order; for comparison and cheap previews)."""
    v = velocities(field)
    return x + _step_lengths(dt, h, x) * v(x, t)


def midpoint_step(
    field, x: Float[Array, "*n 3"], t: TimeLike, dt: TimeLike, h=None
) -> Float[Array, "*n 3"]:
    """The explicit midpoint step (second order, two evaluations)."""
    v = velocities(field)
    h = _step_lengths(dt, h, x)
    k1 = v(x, t)
    return x + h * v(x + 0.5 * h * k1, t + 0.5 * dt)


def heun_step(
    field, x: Float[Array, "*n 3"], t: TimeLike, dt: TimeLike, h=None
) -> Float[Array, "*n 3"]:
    """Heun's step, the explicit trapezoidal rule (second order, two evaluations)."""
    v = velocities(field)
    h = _step_lengths(dt, h, x)
    k1 = v(x, t)
    k2 = v(x + h * k1, t + dt)
    return x + (0.5 * h) * (k1 + k2)


# -- whether a step resolves the flow -----------------------------------------------------


def pair_disagreement(x: Array, sep: Array, ka: Array, kb: Array, dt: TimeLike) -> Array:
    """How much two velocities of one instant disagree, for the step of a particle at `x`.

    `ka`, `kb` are the field's velocities *at the same time* at two points `dt * sep`
    apart (`sep` in units of a step, a velocity). With `|dk| = |kb - ka|`, the result
    is the larger of

    - `|dk| / |sep|`, the difference quotient: an estimate of `|dt| |grad v|`, the step
      times the local rate of strain (the stiffness estimate of explicit Runge-Kutta
      methods, Hairer and Wanner, *Solving Ordinary Differential Equations II*, section
      IV.2);
    - `|dk| / min(|ka|, |kb|)`: the change relative to the slower velocity, which the
      quotient misses when one point lies far away (a particle 1e-4 from a point
      source, whose first stage throws the next a million units off);

    and `inf` where the velocity reverses between the points (`ka . kb < 0`: a particle
    overshooting a sink's centre). In a resolved step of a smooth flow both are small
    (`dt |grad v|` and about `(dt |grad v|)^2`); at a singular point they grow without
    bound. Both compare points of one instant, so a field that changes in time (a wind
    switched on within a frame) changes nothing here.

    Differences within round-off measure nothing: the denominators are at least
    `1000 eps (|x| / |dt| + max(|ka|, |kb|))`, so the noise of a field's evaluation (a
    particle sitting on a stagnation point) never reads as disagreement. The vectors are
    first divided by the velocities' largest component, so that velocities of 1e20 (next
    to a singular point, in float32) neither overflow nor hide. No gradient flows
    through it.

    **Returns:** shape `x.shape[:-1]`.
    """
    x, sep, ka, kb = (jax.lax.stop_gradient(a) for a in (x, sep, ka, kb))
    h = jnp.abs(jax.lax.stop_gradient(jnp.asarray(dt, x.dtype)))
    finfo = jnp.finfo(x.dtype)
    # Component by component: elementwise work on arrays of particles vectorizes, where
    # reductions over an axis of length 3 do not (measured: 4x the cost on CPU).
    xs, seps, kas, kbs = ([v[..., i] for i in range(3)] for v in (x, sep, ka, kb))
    # In units of the faster velocity's largest component. A separation far beyond the
    # velocities is clipped: the denominator takes the smaller of it and the speeds.
    big = functools.reduce(jnp.maximum, [jnp.abs(c) for c in kas + kbs])
    s = 1.0 / jnp.maximum(big, finfo.tiny)
    xs, kas, kbs = ([c * s for c in v] for v in (xs, kas, kbs))
    seps = [jnp.clip(c * s, -2.0, 2.0) for c in seps]

    def dot(u, v):
        return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]

    dk = [b - a for a, b in zip(kas, kbs)]
    sep2 = dot(seps, seps)
    floor2 = (1e3 * finfo.eps) ** 2 * (dot(xs, xs) / jnp.maximum(h * h, finfo.tiny) + 1.0)
    denom = jnp.maximum(jnp.minimum(sep2, jnp.minimum(dot(kas, kas), dot(kbs, kbs))), floor2)
    out = jnp.sqrt(dot(dk, dk) / denom)
    reverses = (dot(kas, kbs) < 0) & (sep2 > floor2)
    return jnp.where(reverses, jnp.inf, out)


def rk4_disagreement(dt, x, k1, k2, k3, k4, k_end) -> Array:
    """How far the RK4 step from `x` is from resolving the flow: the larger
    `pair_disagreement` of its two pairs of velocities of one instant, stages 2 and 3
    (at `t + dt / 2`) and stage 4 with the velocity at the new position (at `t + dt`,
    the next step's first stage, so it costs no extra evaluation in a run)."""
    acc = (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0
    mid = pair_disagreement(x, 0.5 * (k2 - k1), k2, k3, dt)
    end = pair_disagreement(x, acc - k3, k4, k_end, dt)
    return jnp.maximum(mid, end)


def rk4_step_checked(field, x, k1, t, dt, t_next, h=None):
    """One RK4 step from `x` at time `t`, given its first stage `k1 = field(x, t)`.

    The arithmetic is that of `rk4_step` (to round-off: the compiler may fuse it
    differently), with one more evaluation, `k_end = field(x_new, t_next)` (`t_next`:
    the time `t + dt` as the caller computes frame times): the next step's first stage,
    so a run evaluates the field four times per step, and the step's
    `rk4_disagreement` compares two pairs of velocities of one instant. Returns
    `(x_new, k_end, disagreement)`. `h` as in `rk4_step`: a particle with `h = 0`
    evaluates every stage where it is, so a frozen particle never samples (nor
    differentiates at) the singular point it was stopped before.
    """
    v = velocities(field)
    dtype = x.dtype
    dt = jnp.asarray(dt, dtype)
    h = _step_lengths(dt, h, x)
    a = jnp.asarray([0.5, 0.5, 1.0, 0.0], dtype)
    b = jnp.asarray([2.0, 2.0, 1.0, 0.0], dtype) / 6.0
    ts = jnp.stack([t + a[0] * dt, t + a[1] * dt, t + a[2] * dt, jnp.asarray(t_next, dtype)])
    last = jnp.asarray([False, False, False, True])

    def stage(carry, inputs):
        k_prev, acc = carry
        ai, bi, ti, is_last = inputs
        # The last point is the new position, written as below so it is the same number.
        point = jnp.where(is_last, x + h * acc, x + (ai * h) * k_prev)
        k = v(point, ti)
        acc = jnp.where(is_last, acc, acc + bi * k)
        return (k, acc), k

    acc0 = jnp.zeros_like(x) + (1.0 / 6.0) * k1
    (_, acc), ks = jax.lax.scan(stage, (k1, acc0), (a, b, ts, last))
    x_new = x + h * acc
    k2, k3, k4, k_end = ks
    return x_new, k_end, rk4_disagreement(dt, x, k1, k2, k3, k4, k_end)
