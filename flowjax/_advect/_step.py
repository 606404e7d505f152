"""One explicit step of the particle ODE `dx/dt = v(x, t)`."""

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
