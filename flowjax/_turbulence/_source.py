"""Turbulent sources: where, when and how often vortices are born, and what they are like."""

import math

import equinox as eqx
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, PRNGKeyArray

from .._custom_types import Param, Scalar, TimeLike
from .._misc import as_param, at_time, check_shape, error_if, is_concrete
from ._sampling import (
    AbstractDistribution,
    AxisDistribution,
    KolmogorovSpectrum,
    SpawnRegion,
    UniformRange,
    as_axis_distribution,
    as_distribution,
    check_region,
    region_from_uniform,
)

# Uniform numbers per newborn vortex: 3 for its position, 3 for its axis, then radius (or
# wavenumber), strength and lifetime.
NUM_UNIFORMS = 9


def _scalar(value, name: str, owner: str) -> Array:
    arr = as_param(value)
    if callable(arr) or jnp.shape(arr) != ():
        raise ValueError(f"{owner}: `{name}` must be a scalar, got shape {jnp.shape(arr)}.")
    return arr


def _concrete(x) -> float | None:
    return float(x) if is_concrete(x) else None


class TurbulentSource(eqx.Module):
    """Where, how often and how large vortices are born (not a field): the input of a
    [`flowjax.Turbulence`][] or [`flowjax.simulate_turbulence`][].

    Vortices appear stochastically in space and time.

    Gates (1994), section 4.5: "flows corresponding to vortex flow can be generated where
    stochastic motion is desired and these flows can be advected with the mean flow
    field". Births form a Poisson process of intensity `rate(t)` (vortices per second)
    while `start <= t < stop`; each vortex is born at a uniformly random point of
    `region`, lives `lifetime` seconds, and is a [`flowjax.VortexBlob`][] whose axis,
    radius and strength are drawn independently:

    - sizes and strengths either from `radius` and `strength` (numbers or distributions
      such as [`flowjax.UniformRange`][] and [`flowjax.LogNormal`][]), or from a power
      spectrum, `spectrum` (a [`flowjax.KolmogorovSpectrum`][]), which sets both;
    - axes from `axis`, an [`flowjax.AxisDistribution`][] (isotropic by default) or a
      fixed direction.

    Over its life (age `a` from 0 to the lifetime `L`) a vortex's attributes change:

    - its radius grows linearly from `R0` to `growth * R0`: `R(a) = R0 (1 + (growth - 1)
      a / L)` (`growth = 1`: constant; `> 1`: the eddy spreads as it is carried);
    - its strength is `strength * envelope(a / L)`, with the smooth envelope
      `envelope(s) = ramp(s / fade_in) * ramp((1 - s) / fade_out)`,
      `ramp(u) = sin^2(pi / 2 * clip(u, 0, 1))`: it ramps in over the first `fade_in`
      of its life and dissipates over the last `fade_out`, reaching exactly zero at the
      end of its life (with zero slope, so no impulsive force, section 4.6). With the
      defaults `fade_in = fade_out = 1/2` the envelope is `sin^2(pi a / L)`.

    **Arguments:**

    - `region`: where vortices are born, uniformly: a [`flowjax.Sphere`][], a
      [`flowjax.Box`][], or a point of shape `(3,)` (an array, or a function of time for a
      source that moves).
    - `rate`: births per second, `>= 0`; a scalar or a function of time (for example a
      [`flowjax.Keyframes`][]).
    - `lifetime`: seconds, `> 0`: a number or a distribution.
    - `radius`: the support radius at birth, `> 0`: a number or a distribution.
    - `strength`: the angular velocity at the centre at full strength (radians per
      second): a number or a distribution.
    - `spectrum`: instead of `radius` and `strength`, a [`flowjax.KolmogorovSpectrum`][].
    - `axis`: an [`flowjax.AxisDistribution`][] or a fixed axis of shape `(3,)`; default
      isotropic.
    - `growth`: the ratio of the final to the initial radius, `> 0`; default 1.
    - `fade_in`, `fade_out`: fractions of the lifetime, each in `[0, 1]`, with
      `fade_in + fade_out <= 1`; default 1/2 each. A zero makes vortices appear (or
      vanish) abruptly, which jolts the flow.
    - `start`, `stop`: births happen for `start <= t < stop` (default: from 0 on).

    ```python
    source = flowjax.TurbulentSource(
        flowjax.Sphere(center=[0.0, 0.0, 1.5], radius=0.2),
        rate=20.0, lifetime=flowjax.UniformRange(1.0, 2.0),
        spectrum=flowjax.KolmogorovSpectrum(k_min=3.0, k_max=12.0, velocity=0.4),
        growth=1.5,
    )
    ```
    """

    region: SpawnRegion
    rate: Param
    lifetime: AbstractDistribution
    radius: AbstractDistribution | None
    strength: AbstractDistribution | None
    spectrum: KolmogorovSpectrum | None
    axis: AxisDistribution
    growth: Array
    fade_in: Array
    fade_out: Array
    start: Array
    stop: Array

    def __init__(
        self,
        region: SpawnRegion,
        rate: float | Param,
        lifetime: float | AbstractDistribution = 1.0,
        *,
        radius: float | AbstractDistribution | None = None,
        strength: float | AbstractDistribution | None = None,
        spectrum: KolmogorovSpectrum | None = None,
        axis: AxisDistribution | Array | None = None,
        growth: float | Array = 1.0,
        fade_in: float | Array = 0.5,
        fade_out: float | Array = 0.5,
        start: float | Array = 0.0,
        stop: float | Array = math.inf,
    ):
        owner = "TurbulentSource"
        self.region = check_region(region, owner)
        rate = as_param(rate)
        check_shape("rate", rate, (), owner)
        self.rate = rate
        self.lifetime = as_distribution(lifetime, "lifetime", owner)
        if spectrum is not None:
            if not isinstance(spectrum, KolmogorovSpectrum):
                raise ValueError(
                    f"{owner}: `spectrum` must be a KolmogorovSpectrum, got "
                    f"{type(spectrum).__name__}."
                )
            if radius is not None or strength is not None:
                raise ValueError(
                    f"{owner}: give either `spectrum` or `radius` and `strength`, not both."
                )
            self.radius = self.strength = None
        else:
            if radius is None or strength is None:
                raise ValueError(
                    f"{owner}: give `radius` and `strength` (numbers or distributions), or a "
                    "`spectrum`."
                )
            self.radius = as_distribution(radius, "radius", owner)
            self.strength = as_distribution(strength, "strength", owner)
        self.spectrum = spectrum
        self.axis = as_axis_distribution(AxisDistribution() if axis is None else axis, owner)
        self.growth = _scalar(growth, "growth", owner)
        self.fade_in = _scalar(fade_in, "fade_in", owner)
        self.fade_out = _scalar(fade_out, "fade_out", owner)
        self.start = _scalar(start, "start", owner)
        self.stop = _scalar(stop, "stop", owner)
        self._check_values()

    def _check_values(self):
        owner = "TurbulentSource"
        rate = None if callable(self.rate) else _concrete(self.rate)
        if rate is not None and not (0 <= rate < math.inf):
            raise ValueError(f"{owner}: `rate` must be >= 0 and finite, got {rate}.")
        # Log-normal draws are positive by construction; other distributions are checked
        # when they are drawn from.
        for name, dist in (("lifetime", self.lifetime), ("radius", self.radius)):
            if isinstance(dist, UniformRange):
                lo = _concrete(dist.low)
                if lo is not None and not lo > 0:
                    raise ValueError(
                        f"{owner}: `{name}` must be positive, got a lowest value {lo}."
                    )
        g = _concrete(self.growth)
        if g is not None and not (0 < g < math.inf):
            raise ValueError(f"{owner}: `growth` must be positive, got {g}.")
        fi, fo = _concrete(self.fade_in), _concrete(self.fade_out)
        if fi is not None and fo is not None:
            if not (0 <= fi <= 1 and 0 <= fo <= 1 and fi + fo <= 1 + 1e-6):
                raise ValueError(
                    f"{owner}: need `fade_in`, `fade_out` in [0, 1] with `fade_in + fade_out "
                    f"<= 1`, got fade_in={fi}, fade_out={fo}."
                )
        t0, t1 = _concrete(self.start), _concrete(self.stop)
        if t0 is not None and t1 is not None and not (math.isfinite(t0) and t0 <= t1):
            raise ValueError(f"{owner}: need finite `start <= stop`, got start={t0}, stop={t1}.")

    def expected_count(self, t: TimeLike, dt: TimeLike) -> Scalar:
        """The mean number of births in `[t, t + dt)`: `rate` (at the midpoint) times the
        length of the part of that interval inside `[start, stop)`. Exact for a constant
        rate."""
        t = jnp.asarray(t)
        dt = jnp.asarray(dt)
        overlap = jnp.minimum(t + dt, self.stop) - jnp.maximum(t, self.start)
        rate = at_time(self.rate, t + 0.5 * dt)
        rate = error_if(
            rate, ~(rate >= 0) | ~jnp.isfinite(rate), "TurbulentSource: `rate` must be >= 0."
        )
        return rate * jnp.maximum(overlap, 0.0)

    def sample_vortices(self, key: PRNGKeyArray, n: int, t: TimeLike) -> dict[str, Array]:
        """`n` independent newborn vortices at time `t`: a dict of arrays of leading size `n`
        (`position`, `axis`, `radius`, `strength`, `lifetime`, `growth`, `fade_in`,
        `fade_out`)."""
        u = jr.uniform(key, (n, NUM_UNIFORMS), dtype=jnp.result_type(float))
        return self.vortices_from_uniform(u, t)

    def vortices_from_uniform(self, u: Array, t: TimeLike) -> dict[str, Array]:
        """As `sample_vortices`, from uniform numbers on `[0, 1)` of shape
        `(n, NUM_UNIFORMS)`, one row per vortex."""
        n = u.shape[0]
        position = region_from_uniform(self.region, u[:, 0:3], t)
        dtype = position.dtype
        axis = self.axis.from_uniform(u[:, 3:6]).astype(dtype)
        if self.spectrum is not None:
            radius, strength = self.spectrum.from_uniform(u[:, 6])
        else:
            assert self.radius is not None and self.strength is not None
            radius = self.radius.quantile(u[:, 6])
            strength = self.strength.quantile(u[:, 7])
        lifetime = self.lifetime.quantile(u[:, 8])
        radius = error_if(radius, ~jnp.all(radius > 0), "TurbulentSource: radius must be > 0.")
        lifetime = error_if(
            lifetime, ~jnp.all(lifetime > 0), "TurbulentSource: lifetime must be > 0."
        )

        def full(v):
            return jnp.broadcast_to(jnp.asarray(v, dtype), (n,))

        return dict(
            position=position,
            axis=axis,
            radius=full(radius),
            strength=full(strength),
            lifetime=full(lifetime),
            growth=full(self.growth),
            fade_in=full(self.fade_in),
            fade_out=full(self.fade_out),
        )
