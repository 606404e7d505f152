"""Flow around objects by superposed point primitives (Gates 1994, section 5.3, figure 5.1).

The thesis simulates flow around an object with point sources: "in general a
distribution of point sources and sinks can be used to simulate flow around an object",
naming the Rankine oval. Two such bodies have exact potential flows, built here from
the primitives of section 4.3:

- a sphere: a uniform stream plus a dipole (the limit of a source-sink pair);
- a Rankine ovoid (the 3D, axisymmetric Rankine oval): a uniform stream plus a source
  and an equal sink on the stream axis.

A single source in a uniform stream, as the thesis's figure 5.1 describes, gives a
Rankine half-body: a semi-infinite blunt nose, not a closed object, so it is not
offered separately (it is `flowjax.Uniform(...) + flowjax.Source(...)`).

The body shapes are solved from the axisymmetric Stokes stream function in units of
`d` (half the source-sink distance) with `kappa = strength / (speed d^2)`:

`psi / (U d^2) = eta^2 / 2 - kappa ((zeta + 1) / r_1 - (zeta - 1) / r_2)`,

with `zeta = z / d`, `eta = rho / d` and `r_{1,2}` the distances (over `d`) to the
source at `zeta = -1` and the sink at `zeta = +1`. The body is `psi = 0` (together with
the axis outside it), a stream surface, so no fluid crosses it.
"""

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._custom_types import Param, ScalarLike
from .._misc import as_param, at_time, error_if, is_concrete
from ._base import Superposition
from ._point import Dipole, Sink, Source, Uniform


class _ScaledParam(eqx.Module):
    # A time-varying parameter times a constant, as a module (not a lambda) so its
    # arrays stay trainable leaves.
    param: Any
    factor: Array

    def __call__(self, t):
        return self.factor * at_time(self.param, t)


def _positive(value: Any, name: str, owner: str) -> Array:
    arr = jnp.asarray(value)
    if arr.shape != ():
        raise ValueError(f"{owner}: `{name}` must be a scalar, got shape {arr.shape}.")
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        arr = arr.astype(jnp.result_type(float))
    if is_concrete(arr):
        if not (np.isfinite(arr) and arr > 0):
            raise ValueError(f"{owner}: `{name}` must be finite and positive, got {value!r}.")
    else:
        arr = error_if(arr, ~(arr > 0), f"{owner}: `{name}` must be positive.")
    return arr


def _vector(value: Any, name: str, owner: str) -> Array:
    arr = jnp.asarray(value)
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        arr = arr.astype(jnp.result_type(float))
    if arr.shape != (3,):
        raise ValueError(f"{owner}: `{name}` must have shape (3,), got shape {arr.shape}.")
    if is_concrete(arr) and not np.all(np.isfinite(arr)):
        raise ValueError(f"{owner}: `{name}` holds NaN or inf.")
    return arr


def flow_around_sphere(
    center: Float[ArrayLike, "3"],
    radius: ScalarLike,
    velocity: Param | Float[ArrayLike, "3"],
) -> Superposition:
    """Potential flow past a sphere: a uniform stream plus a dipole at the centre.

    Gates (1994), section 5.3 and figure 5.1 (flow around an object). With free-stream
    velocity `U` and radius `a`, the potential `phi = U . r (1 + a^3 / (2 |r|^3))`
    (`r = x - center`) is a [`flowjax.Uniform`][] plus a [`flowjax.Dipole`][] of moment
    `-U a^3 / 2`. This is the exact inviscid, irrotational flow: the normal velocity
    vanishes on the sphere, the surface speed is `(3/2) |U| sin(theta)` (`theta` from the
    upstream axis) with stagnation points at the poles, and the disturbance decays like
    `1 / |r|^3`. Divergence-free outside the centre. Inside the sphere the formula
    continues into a flow with no physical meaning: start particles outside.

    **Arguments:**

    - `center`: shape `(3,)`.
    - `radius`: `a > 0`.
    - `velocity`: the free stream `U`, shape `(3,)`, or a function of time (the dipole
      follows it, so the sphere stays a stream surface at every instant).

    **Returns:** a [`flowjax.Superposition`][] of the two primitives.

    ```python
    flow = flowjax.flow_around_sphere([0.0, 0.0, 0.0], 0.5, [1.0, 0.0, 0.0])
    flow(jnp.array([0.0, 0.5, 0.0]))  # (1.5, 0, 0) on the equator
    ```
    """
    owner = "flow_around_sphere"
    c = _vector(center, "center", owner)
    a = _positive(radius, "radius", owner)
    factor = -0.5 * a**3
    if callable(velocity) or isinstance(velocity, eqx.Module):
        moment = _ScaledParam(velocity, factor)
        u = velocity
    else:
        u = _vector(velocity, "velocity", owner)
        moment = factor * u
    return Superposition([Uniform(u), Dipole(c, moment)])


# -- the Rankine ovoid ---------------------------------------------------------------------

_NEWTON_STEPS = 40
_BISECTION_STEPS = 60


def _newton(f: Callable, y0: Array, *params) -> Array:
    """Root of `f(y, *params)` by Newton's method from `y0`, with implicit gradients.

    The iteration is run without gradients and one last Newton step is taken with them,
    which gives exactly the implicit-function-theorem derivative `-f_p / f_y` at the
    root (the iterates' own derivatives are never formed).
    """
    df = jax.grad(f)
    sp = jax.lax.stop_gradient(params)

    def body(_, y):
        return y - f(y, *sp) / df(y, *sp)

    y = jax.lax.stop_gradient(jax.lax.fori_loop(0, _NEWTON_STEPS, body, y0))
    return y - f(y, *params) / jax.lax.stop_gradient(df(y, *sp))


@jax.jit
def _half_length(kappa: Array) -> Array:
    # Stagnation points zeta = +-lambda: U - m / (L - d)^2 + m / (L + d)^2 = 0, i.e.
    # (lambda^2 - 1)^2 = 4 kappa lambda. The left side minus the right is convex and
    # increasing beyond the root for lambda > 1/sqrt(3), and positive at the start
    # max(2, 2 kappa^(1/3)), so Newton's iterates fall monotonically to the root.
    def f(lam, k):
        return (lam * lam - 1.0) ** 2 - 4.0 * k * lam

    lam0 = jnp.maximum(2.0, 2.0 * jnp.cbrt(jax.lax.stop_gradient(kappa)))
    return _newton(f, lam0, kappa)


@jax.jit
def _max_radius(kappa: Array) -> Array:
    # At zeta = 0: eta^2 sqrt(eta^2 + 1) = 4 kappa. With s = eta^2 this is the cubic
    # s^3 + s^2 = 16 kappa^2, convex and increasing for s > 0 and positive at
    # s = (16 kappa^2)^(1/3), where Newton starts.
    def f(s, k):
        return s * s * (s + 1.0) - 16.0 * k * k

    s0 = jnp.cbrt(16.0 * jax.lax.stop_gradient(kappa) ** 2)
    return jnp.sqrt(_newton(f, s0, kappa))


def _stream_function(eta, zeta, kappa):
    r1 = jnp.sqrt(eta * eta + (zeta + 1.0) ** 2)
    r2 = jnp.sqrt(eta * eta + (zeta - 1.0) ** 2)
    return 0.5 * eta * eta - kappa * ((zeta + 1.0) / r1 - (zeta - 1.0) / r2)


def _profile(zeta: Array, kappa: Array, lam: Array, sigma: Array) -> Array:
    # psi < 0 between the axis and the body and psi > 0 outside, at every |zeta| <
    # lambda, and the body is no wider than at zeta = 0: bisect in (0, sigma].
    zeta = jnp.abs(zeta)

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        neg = _stream_function(mid, zeta, kappa) < 0
        return jnp.where(neg, mid, lo), jnp.where(neg, hi, mid)

    lo, hi = jax.lax.fori_loop(0, _BISECTION_STEPS, body, (jnp.zeros_like(sigma), sigma))
    return jnp.where(zeta < lam, 0.5 * (lo + hi), 0.0)


def _kappa(speed, strength, separation, owner):
    u = _positive(speed, "speed", owner)
    m = _positive(strength, "strength", owner)
    d = 0.5 * _positive(separation, "separation", owner)
    return m / (u * d * d), d


def rankine_body_size(
    speed: ScalarLike, strength: ScalarLike, separation: ScalarLike
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """The half-length and the largest radius of the Rankine ovoid of [`flowjax.rankine_body`][].

    The half-length `L` is the distance from the centre to the stagnation points, where
    the stream speed `U` balances the source and sink; the radius `R` is that of the
    dividing stream surface at the midplane. Both are solved to float precision by
    Newton's method (started where it converges monotonically), and are differentiable
    (implicit derivatives) in the parameters.

    **Arguments:**

    - `speed`: the free-stream speed `U > 0`.
    - `strength`: the source's `m > 0` ([`flowjax.Source`][] convention: discharge
      `4 pi m`); the sink has the same strength.
    - `separation`: the distance `2 d > 0` between the source and the sink.

    **Returns:** `(half_length, radius)`.
    """
    kappa, d = _kappa(speed, strength, separation, "rankine_body_size")
    return d * _half_length(kappa), d * _max_radius(kappa)


def rankine_body_radius(
    speed: ScalarLike, strength: ScalarLike, separation: ScalarLike, z: Float[ArrayLike, "*n"]
) -> Float[Array, "*n"]:
    """The radius of the Rankine ovoid's cross-section at axial distance `z` from its centre.

    Solves `psi(rho, z) = 0` for `rho` (by bisection, to float precision); zero where
    `|z|` is at least the half-length. Useful to build a mesh of the body for rendering.

    **Arguments:**

    - `speed`, `strength`, `separation`: as [`flowjax.rankine_body_size`][].
    - `z`: axial coordinates measured from the centre along the stream, any shape.

    **Returns:** the radii, the shape of `z`.
    """
    kappa, d = _kappa(speed, strength, separation, "rankine_body_radius")
    z = jnp.asarray(z, dtype=kappa.dtype)
    return (d * _profiles(z.reshape(-1) / d, kappa)).reshape(z.shape)


@jax.jit
def _profiles(zeta: Array, kappa: Array) -> Array:
    lam, sigma = _half_length(kappa), _max_radius(kappa)
    return jax.vmap(lambda zi: _profile(zi, kappa, lam, sigma))(zeta)


def rankine_body_parameters(
    speed: ScalarLike, half_length: ScalarLike, radius: ScalarLike
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """The source strength and separation that give a Rankine ovoid of the given size.

    The inverse of [`flowjax.rankine_body_size`][]: any aspect ratio `radius /
    half_length` in `(0, 1)` is reached (near 0, a slender body with the source and sink
    close to the ends; near 1, nearly a sphere, for which
    [`flowjax.flow_around_sphere`][] is exact).

    **Arguments:**

    - `speed`: the free-stream speed `U > 0`.
    - `half_length`: `L > 0`.
    - `radius`: `R`, with `0 < R < L`.

    **Returns:** `(strength, separation)` for [`flowjax.rankine_body`][].
    """
    owner = "rankine_body_parameters"
    u = _positive(speed, "speed", owner)
    length = _positive(half_length, "half_length", owner)
    r = _positive(radius, "radius", owner)
    if is_concrete(length) and is_concrete(r) and not r < length:
        raise ValueError(
            f"{owner}: a Rankine ovoid is longer than it is wide; need `radius` < "
            f"`half_length`, got {float(r)} and {float(length)} (use flow_around_sphere)."
        )
    q = error_if(r / length, ~(r < length), f"{owner}: need `radius` < `half_length`.")
    lam, kappa = _shape_for_aspect(q)
    d = length / lam
    return kappa * u * d * d, 2.0 * d


@jax.jit
def _shape_for_aspect(q: Array) -> tuple[Array, Array]:
    # With mu = log(lambda - 1): kappa(lambda) = (lambda^2 - 1)^2 / (4 lambda) makes
    # lambda the half-length, and the aspect ratio sigma(kappa) / lambda rises
    # monotonically from 0 to 1 as mu goes from -inf to inf.
    def aspect_minus(mu, q):
        lam = 1.0 + jnp.exp(mu)
        kappa = (lam * lam - 1.0) ** 2 / (4.0 * lam)
        return _max_radius(kappa) / lam - q

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        below = aspect_minus(mid, jax.lax.stop_gradient(q)) < 0
        return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

    lo, hi = jax.lax.fori_loop(
        0, _BISECTION_STEPS, body, (jnp.asarray(-15.0, q.dtype), jnp.asarray(12.0, q.dtype))
    )
    mu = jax.lax.stop_gradient(0.5 * (lo + hi))
    mu = mu - aspect_minus(mu, q) / jax.lax.stop_gradient(jax.grad(aspect_minus)(mu, q))
    lam = 1.0 + jnp.exp(mu)
    return lam, (lam * lam - 1.0) ** 2 / (4.0 * lam)


def rankine_body(
    center: Float[ArrayLike, "3"],
    velocity: Float[ArrayLike, "3"],
    strength: ScalarLike,
    separation: ScalarLike,
) -> Superposition:
    """Potential flow past a Rankine ovoid: a uniform stream, a source and a sink on its axis.

    Gates (1994), section 5.3: "a source-sink pair is known as a Rankine oval as it gives
    the flow pattern around an oval-shaped object"; this is its 3D, axisymmetric form.
    A [`flowjax.Source`][] of strength `m` sits `separation / 2` upstream of `center`
    and an equal [`flowjax.Sink`][] as far downstream, in the uniform stream
    `velocity`. All the fluid from the source enters the sink, and the dividing stream
    surface between that fluid and the free stream is a closed, egg-shaped body: an
    exact stream surface of the flow, so no fluid crosses it, and outside it the flow is
    exact inviscid potential flow past that body. Divergence-free outside the source and
    sink points (which lie inside the body).

    Its size is given by [`flowjax.rankine_body_size`][] and its profile by
    [`flowjax.rankine_body_radius`][]; [`flowjax.rankine_body_parameters`][] finds
    `strength` and `separation` for a wanted length and radius.

    **Arguments:**

    - `center`: the body's centre, shape `(3,)`.
    - `velocity`: the free stream `U`, shape `(3,)`, nonzero; the body's axis is along it.
    - `strength`: `m > 0` (the source's discharge is `4 pi m`).
    - `separation`: the source-sink distance, `> 0`.

    **Returns:** a [`flowjax.Superposition`][] of the three primitives.

    ```python
    strength, separation = flowjax.rankine_body_parameters(1.0, half_length=1.0, radius=0.4)
    flow = flowjax.rankine_body([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], strength, separation)
    ```
    """
    owner = "rankine_body"
    c = _vector(center, "center", owner)
    u = _vector(velocity, "velocity", owner)
    speed = jnp.sqrt(jnp.sum(u * u))
    if is_concrete(speed) and not speed > 0:
        raise ValueError(f"{owner}: `velocity` must be nonzero.")
    speed = error_if(speed, ~(speed > 0), f"{owner}: `velocity` must be nonzero.")
    m = _positive(strength, "strength", owner)
    d = 0.5 * _positive(separation, "separation", owner)
    e = u / speed
    return Superposition([Uniform(u), Source(c - d * e, as_param(m)), Sink(c + d * e, as_param(m))])
