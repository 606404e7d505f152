"""Time-varying parameters: keyframes interpolated smoothly (Gates 1994, end of section 4.4.3)."""

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._custom_types import TimeLike
from ._misc import is_concrete

Interpolation = Literal["cubic", "monotone", "linear", "step"]


class Keyframes(eqx.Module):
    """A parameter that varies in time, given by keyframes: `Keyframes(times, values)(t)`.

    Any primitive parameter (position, strength, axis, core radius, ...) and any
    superposition weight `c_i(t)` of eq. 4.18 accepts one in place of a constant, as it
    accepts any JAX function of `t`. Existence is a weight keyed from 0 to 1 and back.

    Before the first key and after the last, the value is held. Between keys:

    - `"cubic"` (default): cubic Hermite interpolation with Catmull-Rom tangents
      (centred differences for unequal spacing; zero slope at the ends), so the value
      and its first derivative are continuous. A force on the fluid is proportional to
      `d c / dt` (section 4.6), so C^1 keys avoid impulsive forces.
    - `"monotone"`: cubic Hermite with Fritsch-Carlson (PCHIP) tangents: also C^1, but
      never overshoots the keys, so a weight keyed 0 -> 1 -> 0 stays within [0, 1].
    - `"linear"`: piecewise linear.
    - `"step"`: the value of the last key at or before `t`.

    **Arguments:**

    - `times`: shape `(k,)`, strictly increasing, `k >= 1`.
    - `values`: shape `(k, ...)`: one value per key (scalars, vectors, control points).
    - `interpolation`: `"cubic"`, `"linear"` or `"step"`.

    ```python
    strength = flowjax.Keyframes([0.0, 1.0, 2.0], [0.0, 2.0, 0.5])
    source = flowjax.Source(position=[0.0, 0.0, 0.0], strength=strength)
    ```
    """

    times: Float[Array, " k"]
    values: Float[Array, "k ..."]
    interpolation: Interpolation = eqx.field(default="cubic", static=True)

    def __init__(
        self,
        times: Float[ArrayLike, " k"],
        values: Float[ArrayLike, "k ..."],
        interpolation: Interpolation = "cubic",
    ):
        times = jnp.asarray(times)
        values = jnp.asarray(values)
        if not jnp.issubdtype(times.dtype, jnp.inexact):
            times = times.astype(jnp.result_type(float))
        if not jnp.issubdtype(values.dtype, jnp.inexact):
            values = values.astype(jnp.result_type(float))
        if times.ndim != 1 or times.shape[0] < 1:
            raise ValueError(f"Keyframes: `times` must have shape (k,), k >= 1, got {times.shape}.")
        if values.ndim < 1 or values.shape[0] != times.shape[0]:
            raise ValueError(
                f"Keyframes: `values` must have shape (k, ...) with k = {times.shape[0]} "
                f"(one value per time), got {values.shape}."
            )
        if interpolation not in ("cubic", "monotone", "linear", "step"):
            raise ValueError(
                "Keyframes: `interpolation` must be 'cubic', 'monotone', 'linear' or 'step', "
                f"got {interpolation!r}."
            )
        if is_concrete(times):
            tn = np.asarray(times)
            if not np.all(np.isfinite(tn)) or np.any(np.diff(tn) <= 0):
                raise ValueError(
                    f"Keyframes: `times` must be finite and strictly increasing: {tn}."
                )
        self.times = times
        self.values = values
        self.interpolation = interpolation

    @property
    def value_shape(self) -> tuple[int, ...]:
        """The shape of one value."""
        return self.values.shape[1:]

    def __call__(self, t: TimeLike) -> Array:
        times, values = self.times, self.values
        t = jnp.asarray(t, dtype=times.dtype)
        k = times.shape[0]
        if k == 1:
            return values[0]
        tc = jnp.clip(t, times[0], times[-1])
        i = jnp.clip(jnp.searchsorted(times, tc, side="right") - 1, 0, k - 2)
        t0, t1 = times[i], times[i + 1]
        v0, v1 = values[i], values[i + 1]
        if self.interpolation == "step":
            return jnp.where(t >= times[-1], values[-1], v0)
        h = t1 - t0
        s = (tc - t0) / h
        if self.interpolation == "linear":
            return v0 + s * (v1 - v0)

        # Tangents (per unit time), zero at the first and last keys: Catmull-Rom, or
        # Fritsch-Carlson's weighted harmonic mean of the neighbouring secants (zero where
        # they differ in sign), which keeps each piece within its keys.
        def slope(j):
            jm, jp = jnp.maximum(j - 1, 0), jnp.minimum(j + 1, k - 1)
            inner = (j > 0) & (j < k - 1)
            if self.interpolation == "cubic":
                m = (values[jp] - values[jm]) / (times[jp] - times[jm])
            else:
                h0, h1 = times[j] - times[jm], times[jp] - times[j]
                h0, h1 = jnp.where(inner, h0, 1.0), jnp.where(inner, h1, 1.0)
                d0 = (values[j] - values[jm]) / h0
                d1 = (values[jp] - values[j]) / h1
                w0, w1 = 2 * h1 + h0, h1 + 2 * h0
                same = d0 * d1 > 0
                safe0, safe1 = jnp.where(same, d0, 1.0), jnp.where(same, d1, 1.0)
                m = jnp.where(same, (w0 + w1) / (w0 / safe0 + w1 / safe1), 0.0)
            return jnp.where(inner, m, jnp.zeros_like(m))

        m0, m1 = slope(i) * h, slope(i + 1) * h
        s2, s3 = s * s, s * s * s
        return (
            (2 * s3 - 3 * s2 + 1) * v0
            + (s3 - 2 * s2 + s) * m0
            + (-2 * s3 + 3 * s2) * v1
            + (s3 - s2) * m1
        )
