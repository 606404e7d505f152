"""Point flow primitives: uniform, source, sink, dipole, line vortex (Gates 1994, section 4.3)."""

import abc
from collections.abc import Callable
from typing import ClassVar, Literal

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._custom_types import Param, Point, Scalar, TimeLike, Vector
from .._misc import as_param, check_shape, off_axis, param_at, tiny, where_safe
from ._base import AbstractField, as_point
from ._schema import Option, Parameter, declared_values


class Uniform(AbstractField):
    """Uniform flow: the same velocity everywhere.

    Gates (1994), section 4.3.1. Trivially divergence-free.

    **Arguments:**

    - `velocity`: shape `(3,)`, or a function of time returning one.
    """

    _arithmetic_bound: ClassVar[bool] = True
    schema: ClassVar = (Parameter("velocity", (3,), unit="length/time", new=(1.0, 0.0, 0.0)),)

    velocity: Param = eqx.field(converter=as_param)

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        x = as_point(x, "Uniform")
        (u,) = declared_values(self, t)
        return jnp.broadcast_to(u, x.shape).astype(jnp.result_type(x, u))


class GeneralizedUniform(AbstractField):
    """The generalized uniform flow of Gates (1994), section 4.3.1.

    `v = (a + f(y, z), b + g(x, z), c + h(x, y))`: each component is a constant plus an
    arbitrary function of the *other two* coordinates (and time), so `d v_x / d x = 0`,
    and so on, and the field is divergence-free whatever the functions are.

    **Arguments:**

    - `velocity`: the constant part `(a, b, c)`, shape `(3,)`.
    - `fx`: `fx(y, z, t) -> scalar`, added to `v_x`; default none.
    - `fy`: `fy(x, z, t) -> scalar`, added to `v_y`; default none.
    - `fz`: `fz(x, y, t) -> scalar`, added to `v_z`; default none.

    ```python
    shear = flowjax.GeneralizedUniform([0.0, 0.0, 0.0], fx=lambda y, z, t: 0.5 * y)
    ```
    """

    _arithmetic_bound: ClassVar[bool] = True

    velocity: Param = eqx.field(converter=as_param)
    fx: Callable | None = None
    fy: Callable | None = None
    fz: Callable | None = None

    def __check_init__(self):
        check_shape("velocity", self.velocity, (3,), "GeneralizedUniform")
        for name in ("fx", "fy", "fz"):
            f = getattr(self, name)
            if f is not None and not callable(f):
                raise ValueError(f"GeneralizedUniform: `{name}` must be a function or None.")

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        x = as_point(x, "GeneralizedUniform")
        u = param_at(self, "velocity", t, (3,))
        extra = []
        for f, (i, j) in zip((self.fx, self.fy, self.fz), ((1, 2), (0, 2), (0, 1))):
            extra.append(jnp.zeros((), x.dtype) if f is None else jnp.asarray(f(x[i], x[j], t)))
        return u + jnp.stack(extra).astype(x.dtype)


CoreKind = Literal["rankine", "lamb-oseen"]


def _source_velocity(r: Float[Array, "3"], strength: Scalar, core: Scalar) -> Float[Array, "3"]:
    # Outside the core: m r / |r|^3 (eq. 4.1). Inside a core of radius a > 0: m r / a^3,
    # the Rankine-type core that matches at |r| = a and spreads the discharge uniformly
    # over the core ball. With a = 0 the singular point itself returns zero.
    r2 = jnp.sum(r * r)
    a2 = core * core
    outside = r2 > jnp.maximum(a2, tiny(r2.dtype))
    inv_r3 = where_safe(outside, lambda s: s**-1.5, r2)
    inv_a3 = where_safe(a2 > 0, lambda s: s**-1.5, a2)
    return strength * r * jnp.where(outside, inv_r3, jnp.where(a2 > 0, inv_a3, 0.0))


# The finite core of a source, a sink or a line vortex: 0 is the singular primitive.
_CORE_RADIUS = Parameter(
    "core_radius", (), "nonnegative", unit="length", required=False, default=0.0, new=0.1
)


class _AbstractSourceLike(AbstractField):
    """Shared code of [`flowjax.Source`][] and [`flowjax.Sink`][]."""

    _arithmetic_bound: ClassVar[bool] = True

    schema: ClassVar = (
        Parameter("position", (3,), unit="position"),
        Parameter("strength", (), unit="length^3/time", new=1.0),
        _CORE_RADIUS,
    )

    position: eqx.AbstractVar[Param]
    strength: eqx.AbstractVar[Param]
    core_radius: eqx.AbstractVar[Param]

    @abc.abstractmethod
    def _sign(self) -> float:
        raise NotImplementedError

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        x = as_point(x, type(self).__name__)
        p, m, a = declared_values(self, t)
        return _source_velocity(x - p, self._sign() * m, a)


class Source(_AbstractSourceLike):
    """A point source: `v = strength * (x - p) / |x - p|^3`.

    Gates (1994), eq. 4.1 (`m / R^2` along the radial unit vector). The discharge through
    any closed surface around `p` is `4 pi strength`. Divergence-free everywhere except
    at `p` (or, with a core, inside the core ball, where the fluid is created uniformly).

    **Arguments:**

    - `position`: `p`, shape `(3,)`.
    - `strength`: `m`, a scalar (positive: outflow). Units: length^3 / time.
    - `core_radius`: radius `a` of a finite core; inside it `v = strength (x - p) / a^3`
      (finite speeds, continuous at `|x - p| = a`). The default 0 is the singular
      primitive, which returns zero (and zero gradients) at `p` itself.

    Both `position` and `strength` may be functions of time.
    """

    position: Param = eqx.field(converter=as_param)
    strength: Param = eqx.field(converter=as_param)
    core_radius: Param = eqx.field(default=0.0, converter=as_param)

    def _sign(self) -> float:
        return 1.0


class Sink(_AbstractSourceLike):
    """A point sink: the negative of a [`flowjax.Source`][] with positive `strength`.

    `v = -strength * (x - p) / |x - p|^3`; Gates (1994), section 4.3.2. The flow through
    any closed surface around `p` is `-4 pi strength`.

    **Arguments:** as [`flowjax.Source`][]; a positive `strength` draws fluid in.
    """

    position: Param = eqx.field(converter=as_param)
    strength: Param = eqx.field(converter=as_param)
    core_radius: Param = eqx.field(default=0.0, converter=as_param)

    def _sign(self) -> float:
        return -1.0


class Dipole(AbstractField):
    """A point dipole (doublet).

    The limit of a source at `p + eps m / 2` and a sink at `p - eps m / 2` of strength
    `1 / eps` as `eps -> 0`. Potential `phi = -moment . r / |r|^3` with `r = x - p`, and
    `v = grad phi = -moment / |r|^3 + 3 (moment . r) r / |r|^5`. Divergence-free
    everywhere but `p`, where it returns zero. With a uniform flow `U` it gives potential
    flow past a sphere of radius `a` for `moment = -U a^3 / 2` (see
    [`flowjax.flow_around_sphere`][]).

    **Arguments:**

    - `position`: `p`, shape `(3,)`.
    - `moment`: `m`, shape `(3,)`; points from the sink to the source.
    """

    _arithmetic_bound: ClassVar[bool] = True
    schema: ClassVar = (
        Parameter("position", (3,), unit="position"),
        Parameter("moment", (3,), unit="length^4/time", new=(1.0, 0.0, 0.0)),
    )

    position: Param = eqx.field(converter=as_param)
    moment: Param = eqx.field(converter=as_param)

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        x = as_point(x, "Dipole")
        p, m = declared_values(self, t)
        r = x - p
        r2 = jnp.sum(r * r)
        ok = r2 > tiny(r2.dtype)
        inv_r3 = where_safe(ok, lambda s: s**-1.5, r2)
        inv_r5 = where_safe(ok, lambda s: s**-2.5, r2)
        return -m * inv_r3 + 3.0 * jnp.dot(m, r) * r * inv_r5


class LineVortex(AbstractField):
    """A straight line vortex: `v = strength / r` along `theta-hat`.

    Gates (1994), eq. 4.2. `theta-hat = axis-hat x r-hat` (right-handed about `axis`),
    with `r` the distance from the line through `position` along `axis`. The
    circulation around the line is `2 pi strength`. Divergence-free everywhere, since
    the velocity is azimuthal and its magnitude depends on `r` alone.

    **Arguments:**

    - `position`: a point on the line, shape `(3,)`.
    - `axis`: the line's direction, shape `(3,)` (normalized internally).
    - `strength`: `k`, a scalar (units length^2 / time).
    - `core_radius`: radius `a` of a finite core (0: singular, zero on the line itself).
    - `core`: `"rankine"` (solid-body rotation `v = k r / a^2` inside `r < a`) or
      `"lamb-oseen"` (`v = k / r (1 - exp(-r^2 / a^2))`, smooth everywhere).
    """

    _arithmetic_bound: ClassVar[bool] = True
    schema: ClassVar = (
        Parameter("position", (3,), unit="position"),
        Parameter("axis", (3,), "nonzero", unit="direction", new=(0.0, 0.0, 1.0)),
        Parameter("strength", (), unit="length^2/time", new=1.0),
        _CORE_RADIUS,
        Option("core", ("rankine", "lamb-oseen"), "rankine"),
    )

    position: Param = eqx.field(converter=as_param)
    axis: Param = eqx.field(converter=as_param)
    strength: Param = eqx.field(converter=as_param)
    core_radius: Param = eqx.field(default=0.0, converter=as_param)
    core: CoreKind = eqx.field(default="rankine", static=True)

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        x = as_point(x, "LineVortex")
        p, axis, k, a = declared_values(self, t)
        ax2 = jnp.sum(axis * axis)
        e = axis / jnp.sqrt(jnp.maximum(ax2, tiny(ax2.dtype)))
        r = x - p
        r_perp = r - jnp.dot(r, e) * e
        # |theta-hat| / r = 1 / r, so v = k (e x r_perp) / r^2 times the core factor.
        swirl = jnp.cross(e, r_perp)
        rho2 = jnp.sum(r_perp * r_perp)
        a2 = a * a
        ok = off_axis(rho2, jnp.sum(r * r))
        inv = where_safe(ok, lambda s: 1.0 / s, rho2)
        if self.core == "rankine":
            inside = rho2 < a2
            inv_a2 = where_safe(a2 > 0, lambda s: 1.0 / s, a2)
            factor = jnp.where(inside, inv_a2, inv)
        else:
            # (1 - exp(-s/a^2)) / s, written with expm1 for accuracy near the axis; its
            # limit at s = 0 is 1 / a^2.
            safe_a2 = jnp.where(a2 > 0, a2, 1.0)
            lo = where_safe(ok, lambda s: -jnp.expm1(-s / safe_a2) / s, rho2)
            lo = jnp.where(ok, lo, 1.0 / safe_a2)
            factor = jnp.where(a2 > 0, lo, inv)
        return k * swirl * factor


def rotation_matrix(
    axis: Float[ArrayLike, "3"], angle: Float[ArrayLike, ""]
) -> Float[Array, "3 3"]:
    """The rotation by `angle` radians about `axis` (right-handed), by Rodrigues' formula."""
    axis = jnp.asarray(axis)
    if axis.shape != (3,):
        raise ValueError(f"rotation_matrix: `axis` must have shape (3,), got {axis.shape}.")
    n2 = jnp.sum(axis * axis)
    e = axis / jnp.sqrt(jnp.maximum(n2, tiny(n2.dtype)))
    kx = jnp.array([[0.0, -e[2], e[1]], [e[2], 0.0, -e[0]], [-e[1], e[0], 0.0]], dtype=e.dtype)
    s, c = jnp.sin(angle), jnp.cos(angle)
    return jnp.eye(3, dtype=e.dtype) + s * kx + (1.0 - c) * (kx @ kx)
