"""One explicit step of the particle ODE `dx/dt = v(x, t)`."""

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._custom_types import TimeLike


def rk4_step(field, x: Float[Array, "3"], t: TimeLike, dt: TimeLike) -> Float[Array, "3"]:
    """The classical fourth-order Runge-Kutta step for one particle at `x`, time `t`."""
    k1 = field(x, t)
    k2 = field(x + 0.5 * dt * k1, t + 0.5 * dt)
    k3 = field(x + 0.5 * dt * k2, t + 0.5 * dt)
    k4 = field(x + dt * k3, t + dt)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def euler_step(field, x: Float[Array, "3"], t: TimeLike, dt: TimeLike) -> Float[Array, "3"]:
    """The forward Euler step (first order; for comparison and cheap previews)."""
    return x + dt * field(x, t)


def midpoint_step(field, x: Float[Array, "3"], t: TimeLike, dt: TimeLike) -> Float[Array, "3"]:
    """The explicit midpoint step (second order, two evaluations)."""
    k1 = field(x, t)
    return x + dt * field(x + 0.5 * dt * k1, t + 0.5 * dt)


def heun_step(field, x: Float[Array, "3"], t: TimeLike, dt: TimeLike) -> Float[Array, "3"]:
    """Heun's step, the explicit trapezoidal rule (second order, two evaluations)."""
    k1 = field(x, t)
    k2 = field(x + dt * k1, t + dt)
    return x + (0.5 * dt) * (k1 + k2)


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


def rk4_step_checked(field, x, k1, t, dt, t_next):
    """One RK4 step from `x` at time `t`, given its first stage `k1 = field(x, t)`.

    The arithmetic is that of `rk4_step` (to round-off: the compiler may fuse it
    differently). Returns `(x_new, k_end,
    disagreement)` with `k_end = field(x_new, t_next)` (`t_next`: the time `t + dt` as
    the caller computes frame times), the next step's first stage, and the step's
    `rk4_disagreement`.
    """
    k2 = field(x + 0.5 * dt * k1, t + 0.5 * dt)
    k3 = field(x + 0.5 * dt * k2, t + 0.5 * dt)
    k4 = field(x + dt * k3, t + dt)
    x_new = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    k_end = field(x_new, t_next)
    return x_new, k_end, rk4_disagreement(dt, x, k1, k2, k3, k4, k_end)
