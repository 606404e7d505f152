"""What a turbulent source draws at random: scalars, axes, vortex sizes and spawn points.

Every sampler is an `eqx.Module` whose parameters are arrays (changing them never
retraces) and draws by transforming independent uniform numbers on `[0, 1)` (inverse CDFs
and the like), with fixed output shapes. A turbulent source draws all the uniforms of a
time step with one call to `jax.random.uniform`: each call inlines a counter-based PRNG,
and one call per step instead of one per attribute keeps the scan cheap to compile.
"""

import abc
import math
from typing import Any, TypeAlias

import equinox as eqx
import jax.numpy as jnp
import jax.random as jr
from jax.scipy.special import ndtri
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from .._custom_types import Param, TimeLike
from .._field._regions import Box, Sphere
from .._misc import (
    as_param,
    at_time,
    check_shape,
    is_concrete,
    safe_normalize,
    warn_renamed,
)
from ._blob import PEAK_SPEED_FACTOR


def _concrete_value(x) -> float | None:
    if callable(x) or not is_concrete(x):
        return None
    return float(x)


# ---------------------------------------------------------------------------------------
# Scalars.


class AbstractDistribution(eqx.Module):
    """A distribution of one real attribute of a vortex (its radius, strength or lifetime).

    Subclasses implement `quantile(u)`, the inverse CDF, applied elementwise to uniform
    numbers `u` in `[0, 1)`. A plain number passed where a distribution is expected means
    that fixed value.
    """

    @abc.abstractmethod
    def quantile(self, u: Float[Array, "..."]) -> Float[Array, "..."]:
        raise NotImplementedError

    def draw(self, key: PRNGKeyArray, shape: tuple[int, ...]) -> Float[Array, "..."]:
        """Independent random draws of shape `shape`."""
        return self.quantile(jr.uniform(key, shape, dtype=jnp.result_type(float)))

    def sample(self, key: PRNGKeyArray, shape: tuple[int, ...]) -> Float[Array, "..."]:
        """Deprecated: the old name of `draw` (until the next release)."""
        warn_renamed(f"{type(self).__name__}.sample", f"{type(self).__name__}.draw")
        return self.draw(key, shape)


class UniformRange(AbstractDistribution):
    """The uniform distribution on `[low, high]`; `low == high` gives that value exactly.

    **Arguments:**

    - `low`, `high`: scalars with `low <= high`.
    """

    low: Float[Array, ""] = eqx.field(converter=as_param)
    high: Float[Array, ""] = eqx.field(converter=as_param)

    def __check_init__(self):
        check_shape("low", self.low, (), "UniformRange")
        check_shape("high", self.high, (), "UniformRange")
        lo, hi = _concrete_value(self.low), _concrete_value(self.high)
        if lo is not None and hi is not None and not (math.isfinite(lo) and lo <= hi < math.inf):
            raise ValueError(f"UniformRange: need finite `low <= high`, got low={lo}, high={hi}.")

    def quantile(self, u: Float[Array, "..."]) -> Float[Array, "..."]:
        return self.low + u * (self.high - self.low)


class LogNormal(AbstractDistribution):
    """The log-normal distribution: `exp(log(median) + sigma * N(0, 1))`, always positive.

    **Arguments:**

    - `median`: the median, `> 0`.
    - `sigma`: the standard deviation of the logarithm, `>= 0`.
    """

    median: Float[Array, ""] = eqx.field(converter=as_param)
    sigma: Float[Array, ""] = eqx.field(converter=as_param)

    def __check_init__(self):
        check_shape("median", self.median, (), "LogNormal")
        check_shape("sigma", self.sigma, (), "LogNormal")
        m, s = _concrete_value(self.median), _concrete_value(self.sigma)
        if m is not None and not (0 < m < math.inf):
            raise ValueError(f"LogNormal: `median` must be positive and finite, got {m}.")
        if s is not None and not (0 <= s < math.inf):
            raise ValueError(f"LogNormal: `sigma` must be >= 0 and finite, got {s}.")

    def quantile(self, u: Float[Array, "..."]) -> Float[Array, "..."]:
        # Keep u off 0, where the normal quantile is -inf (a zero radius).
        eps = jnp.finfo(jnp.result_type(u)).eps
        z = ndtri(jnp.clip(u, eps, 1.0 - eps))
        return self.median * jnp.exp(self.sigma * z)


def as_distribution(value, name: str, owner: str) -> AbstractDistribution:
    """A distribution, or a fixed number turned into the degenerate `UniformRange(v, v)`."""
    if isinstance(value, AbstractDistribution):
        return value
    arr = as_param(value)
    if callable(arr) or jnp.shape(arr) != ():
        raise ValueError(
            f"{owner}: `{name}` must be a number or a distribution (UniformRange, LogNormal), "
            f"got {type(value).__name__} of shape {jnp.shape(arr)}."
        )
    return UniformRange(arr, arr)


# ---------------------------------------------------------------------------------------
# Axes.


def _orthonormal_pair(e: Float[Array, "3"]) -> tuple[Array, Array]:
    # Cross with the coordinate axis least aligned with `e`, so the pair is well conditioned.
    helper = jnp.eye(3, dtype=e.dtype)[jnp.argmin(jnp.abs(e))]
    u = safe_normalize(jnp.cross(e, helper))
    return u, jnp.cross(e, u)


class AxisDistribution(eqx.Module):
    """The distribution of vortex axes: von Mises-Fisher about `mean` on the unit sphere.

    The density of an axis `a` is proportional to `exp(concentration * mean . a)`:
    `concentration = 0` (the default) is uniform on the sphere (isotropic turbulence);
    large values bias axes towards `mean` (their angle from `mean` is then about
    `1 / sqrt(concentration)` radians); `inf` gives `mean` itself every time.

    Sampled exactly (Wood, 1994): the cosine of the angle from `mean` is
    `w = 1 + log(1 + v (exp(-2 kappa) - 1)) / kappa` for `v` uniform on `[0, 1)`, and the
    azimuth is uniform.

    **Arguments:**

    - `mean`: the preferred direction, shape `(3,)`, nonzero (normalized internally).
    - `concentration`: `kappa >= 0` (`inf` allowed).
    - `symmetric`: if `True`, each axis is flipped with probability 1/2, so that vortices
      turning either way about `mean` are equally likely (with a fixed-sign strength).
    """

    mean: Float[Array, "3"] = eqx.field(default=(0.0, 0.0, 1.0), converter=as_param)
    concentration: Float[Array, ""] = eqx.field(default=0.0, converter=as_param)
    symmetric: bool = eqx.field(default=False, static=True)

    def __check_init__(self):
        check_shape("mean", self.mean, (3,), "AxisDistribution")
        check_shape("concentration", self.concentration, (), "AxisDistribution")
        k = _concrete_value(self.concentration)
        if k is not None and not (k >= 0):
            raise ValueError(f"AxisDistribution: `concentration` must be >= 0, got {k}.")
        if is_concrete(self.mean) and float(jnp.sum(self.mean**2)) == 0.0:
            raise ValueError("AxisDistribution: `mean` must be nonzero.")

    def draw(self, key: PRNGKeyArray, n: int) -> Float[Array, "n 3"]:
        """`n` independent random unit axes, shape `(n, 3)`."""
        return self.from_uniform(jr.uniform(key, (n, 3), dtype=self.mean.dtype))

    def sample(self, key: PRNGKeyArray, n: int) -> Float[Array, "n 3"]:
        """Deprecated: the old name of `draw` (until the next release)."""
        warn_renamed("AxisDistribution.sample", "AxisDistribution.draw")
        return self.draw(key, n)

    def from_uniform(self, u: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
        """Unit axes from uniform numbers on `[0, 1)`, three per axis."""
        dtype = self.mean.dtype
        u = u.astype(dtype)
        v, phi = u[:, 0], 2 * math.pi * u[:, 1]
        kappa = self.concentration
        small = kappa < 1e-6
        safe_k = jnp.where(small, 1.0, kappa)
        # `log1p` / `expm1` keep this accurate for small and large kappa alike; its
        # kappa -> 0 limit is the uniform cosine 1 - 2 v.
        w_fisher = 1.0 + jnp.log1p(v * jnp.expm1(-2.0 * safe_k)) / safe_k
        w = jnp.clip(jnp.where(small, 1.0 - 2.0 * v, w_fisher), -1.0, 1.0)
        e = safe_normalize(self.mean)
        e1, e2 = _orthonormal_pair(e)
        sin = jnp.sqrt(jnp.maximum(1.0 - w * w, 0.0))
        axes = (
            (sin * jnp.cos(phi))[:, None] * e1 + (sin * jnp.sin(phi))[:, None] * e2 + w[:, None] * e
        )
        if self.symmetric:
            sign = jnp.where(u[:, 2] < 0.5, 1.0, -1.0).astype(dtype)
            axes = axes * sign[:, None]
        return axes


def as_axis_distribution(value, owner: str) -> AxisDistribution:
    """An axis distribution, or a fixed axis (shape `(3,)`) turned into a degenerate one."""
    if isinstance(value, AxisDistribution):
        return value
    arr = as_param(value)
    if callable(arr) or jnp.shape(arr) != (3,):
        raise ValueError(
            f"{owner}: `axis` must be an AxisDistribution or a fixed axis of shape (3,), got "
            f"{type(value).__name__} of shape {jnp.shape(arr)}."
        )
    # An infinitely concentrated Fisher distribution is the fixed axis itself.
    return AxisDistribution(arr, jnp.asarray(jnp.inf, arr.dtype), symmetric=False)


# ---------------------------------------------------------------------------------------
# Sizes and strengths from a power spectrum.


class KolmogorovSpectrum(eqx.Module):
    """Vortex sizes and strengths drawn from a power-law energy spectrum `E(k) ~ k^p`.

    The default exponent `p = -5/3` is Kolmogorov's inertial range. Each vortex gets a
    wavenumber `k` in `[k_min, k_max]` with probability density proportional to `E(k)`,
    sampled by inverting the CDF exactly:

    `F(k) = (k^(p+1) - k_min^(p+1)) / (k_max^(p+1) - k_min^(p+1))`  (for `p != -1`; for
    `p = -1` it is `log(k / k_min) / log(k_max / k_min)`).

    Its size is `radius = 1 / k`. Its speed follows the spectrum: the kinetic energy in the
    band of wavenumbers around `k` whose width is of the order of `k` itself is
    `u(k)^2 ~ k E(k)`, so `u(k) ~ (k E(k))^(1/2) ~ k^((1 + p) / 2)`, which is `k^(-1/3)`
    for Kolmogorov (small eddies turn slower but, since `u / radius ~ k^(2/3)`, faster in
    angle). With `u(k_min) = velocity`,

    `u(k) = velocity (k / k_min)^((1 + p) / 2)`,

    and the [`flowjax.VortexBlob`][] strength (angular velocity at its centre) is set so
    that the blob's *peak* speed is `u(k)`: `strength = u(k) k / 0.2380`.

    **Arguments:**

    - `k_min`, `k_max`: the wavenumber range (inverse scene units), `0 < k_min < k_max`:
      radii lie in `[1 / k_max, 1 / k_min]`.
    - `velocity`: the peak swirl speed of the largest vortices (scene units per second);
      its sign is the sense of rotation about the axis.
    - `exponent`: `p`, default `-5/3`.
    """

    k_min: Float[Array, ""] = eqx.field(converter=as_param)
    k_max: Float[Array, ""] = eqx.field(converter=as_param)
    velocity: Float[Array, ""] = eqx.field(default=1.0, converter=as_param)
    exponent: Float[Array, ""] = eqx.field(default=-5.0 / 3.0, converter=as_param)

    def __check_init__(self):
        for name in ("k_min", "k_max", "velocity", "exponent"):
            check_shape(name, getattr(self, name), (), "KolmogorovSpectrum")
        lo, hi = _concrete_value(self.k_min), _concrete_value(self.k_max)
        if lo is not None and hi is not None and not (0 < lo < hi < math.inf):
            raise ValueError(
                f"KolmogorovSpectrum: need `0 < k_min < k_max < inf`, got k_min={lo}, k_max={hi}."
            )

    def wavenumbers(self, key: PRNGKeyArray, shape: tuple[int, ...]) -> Float[Array, "..."]:
        """Wavenumbers `k` with density proportional to `k^exponent` on `[k_min, k_max]`."""
        return self.wavenumber_quantile(jr.uniform(key, shape, dtype=self.k_min.dtype))

    def wavenumber_quantile(self, u: Float[Array, "..."]) -> Float[Array, "..."]:
        """The inverse of the CDF `F(k)` above, applied to uniform numbers `u`."""
        q = self.exponent + 1.0
        log_ratio = jnp.log(self.k_max / self.k_min)
        near_log = jnp.abs(q * log_ratio) < 1e-4
        safe_q = jnp.where(near_log, 1.0, q)
        # In units of k_min: k / k_min = (1 + u ((k_max/k_min)^q - 1))^(1/q), with the
        # log-uniform limit where q ~ 0.
        power = jnp.exp(jnp.log1p(u * jnp.expm1(safe_q * log_ratio)) / safe_q)
        return self.k_min * jnp.where(near_log, jnp.exp(u * log_ratio), power)

    def speed(self, k: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
        """`u(k) = velocity (k / k_min)^((1 + exponent) / 2)`."""
        return self.velocity * (jnp.asarray(k) / self.k_min) ** (0.5 * (1.0 + self.exponent))

    def draw(
        self, key: PRNGKeyArray, shape: tuple[int, ...]
    ) -> tuple[Float[Array, "..."], Float[Array, "..."]]:
        """Random `(radius, strength)` arrays of shape `shape`, for
        [`flowjax.VortexBlob`][]s."""
        return self.from_uniform(jr.uniform(key, shape, dtype=self.k_min.dtype))

    def sample(
        self, key: PRNGKeyArray, shape: tuple[int, ...]
    ) -> tuple[Float[Array, "..."], Float[Array, "..."]]:
        """Deprecated: the old name of `draw` (until the next release)."""
        warn_renamed("KolmogorovSpectrum.sample", "KolmogorovSpectrum.draw")
        return self.draw(key, shape)

    def from_uniform(self, u: Float[Array, "..."]) -> tuple[Float[Array, "..."], Array]:
        """`(radius, strength)` from uniform numbers on `[0, 1)`, one per vortex."""
        k = self.wavenumber_quantile(u)
        return 1.0 / k, self.speed(k) * k / PEAK_SPEED_FACTOR


# ---------------------------------------------------------------------------------------
# Where vortices are born: the public regions of `flowjax` (a `Sphere`, a `Box`) or a point.

SpawnRegion: TypeAlias = Sphere | Box | Param
"""A [`flowjax.Sphere`][], a [`flowjax.Box`][], or a point of shape `(3,)` (an array or a
function of time)."""


def check_region(region: Any, owner: str) -> SpawnRegion:
    """Check a spawn region at construction time; a point becomes an array (or stays a
    function of time)."""
    if isinstance(region, Sphere | Box):
        if isinstance(region, Sphere) and not callable(region.radius):
            r = _concrete_value(region.radius)
            if r is not None and not (0 < r < math.inf):
                raise ValueError(f"{owner}: the Sphere `region` needs a positive radius, got {r}.")
        if (
            isinstance(region, Box)
            and not callable(region.lower)
            and not callable(region.upper)
            and is_concrete(region.lower)
            and is_concrete(region.upper)
        ):
            if bool(jnp.any(region.lower > region.upper)):
                raise ValueError(
                    f"{owner}: the Box `region` needs `lower <= upper`, got lower="
                    f"{region.lower}, upper={region.upper}."
                )
        return region
    if isinstance(region, eqx.Module) and not callable(region):
        raise ValueError(
            f"{owner}: `region` must be a flowjax.Sphere, a flowjax.Box or a point of shape "
            f"(3,), got {type(region).__name__}."
        )
    point = as_param(region)
    if not callable(point) and jnp.shape(point) != (3,):
        raise ValueError(
            f"{owner}: `region` must be a flowjax.Sphere, a flowjax.Box or a point of shape "
            f"(3,), got {type(region).__name__} of shape {jnp.shape(point)}."
        )
    return point


def region_from_uniform(region: SpawnRegion, u: Float[Array, "n 3"], t: TimeLike) -> Array:
    """Uniformly distributed points of `region` (at time `t`) from uniform numbers on
    `[0, 1)`, three per point."""
    if isinstance(region, Sphere):
        c = jnp.asarray(at_time(region.center, t))
        radius = jnp.asarray(at_time(region.radius, t))
        u = u.astype(c.dtype)
        # Archimedes: the height of a uniform point on the unit sphere is uniform on
        # [-1, 1]; the distance of a uniform point in a ball has CDF (s / R)^3.
        z = 1.0 - 2.0 * u[:, 0]
        phi = 2 * math.pi * u[:, 1]
        rho = jnp.sqrt(jnp.maximum(1.0 - z * z, 0.0))
        direction = jnp.stack([rho * jnp.cos(phi), rho * jnp.sin(phi), z], axis=-1)
        s = radius * u[:, 2] ** (1.0 / 3.0)
        return c + s[:, None] * direction
    if isinstance(region, Box):
        lo = jnp.asarray(at_time(region.lower, t))
        hi = jnp.asarray(at_time(region.upper, t))
        return lo + u.astype(lo.dtype) * (hi - lo)
    p = jnp.asarray(at_time(region, t))
    return jnp.broadcast_to(p, u.shape).astype(jnp.result_type(p, u))
