"""Small numerical helpers shared by every family. Nothing here is public."""

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

_SQRT_TINY = {jnp.dtype("float32"): 1e-18, jnp.dtype("float64"): 1e-140}


def as_param(x: Any) -> Any:
    """Store a numeric parameter as an inexact JAX array, whatever the user passed.

    Callables (time-varying parameters) and modules are kept as they are. Python floats,
    ints, lists and NumPy arrays become JAX arrays in the default float dtype (float32
    unless x64 is enabled), so a jitted function that takes a field never retraces when
    only values change.
    """
    if callable(x) or isinstance(x, eqx.Module):
        return x
    if isinstance(x, jax.Array | np.ndarray | float | int | list | tuple) or np.isscalar(x):
        arr = jnp.asarray(x)
        if not jnp.issubdtype(arr.dtype, jnp.inexact):
            arr = arr.astype(jnp.result_type(float))
        # Drop JAX's weak type: `jnp.asarray(1.0)` is weakly typed and `jit` traces it
        # apart from a strong float32, so `rate=5` then `rate=5.5` would compile twice.
        return jnp.asarray(arr, dtype=arr.dtype)
    return x


def at_time(
    param: Any,
    t: Any,
    shape: tuple[int, ...] | None = None,
    name: str = "parameter",
    owner: str = "field",
) -> Array:
    """Evaluate a parameter at time `t`: call it if it is a function of time.

    With `shape`, a function's result must have that shape (checked at trace time, with
    a `ValueError` naming the parameter), so a strength function returning a vector
    cannot silently scale each component apart.
    """
    if not callable(param):
        return param
    value = jnp.asarray(param(t))
    if shape is not None and value.shape != shape:
        raise ValueError(
            f"{owner}: the time-varying `{name}` must return shape {shape}, "
            f"got shape {value.shape}."
        )
    return value


def param_at(module: Any, name: str, t: Any, shape: tuple[int, ...]) -> Array:
    """The parameter `module.<name>` at time `t`, its shape and finiteness checked.

    Errors name the parameter and the module's class.
    """
    owner = type(module).__name__
    value = at_time(getattr(module, name), t, shape, name, owner)
    return check_finite(value, name, owner)


def check_shape(name: str, value: Any, shape: tuple[int, ...], owner: str) -> None:
    """Raise a trace-time `ValueError` naming the argument if `value` has the wrong shape.

    Time-varying parameters are not checked here (their shape is only known at call
    time); they are checked when evaluated.
    """
    if callable(value) or isinstance(value, eqx.Module):
        return
    got = jnp.shape(value)
    if got != shape:
        raise ValueError(f"{owner}: `{name}` must have shape {shape}, got shape {got}.")
    dtype = jnp.asarray(value).dtype
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"{owner}: `{name}` must be a real floating array, got dtype {dtype}.")


def check_finite(x: Array, name: str, owner: str) -> Array:
    """Inside jit: raise a clear runtime error if `x` holds NaN or inf."""
    if callable(x) or isinstance(x, eqx.Module):
        return x
    return eqx.error_if(x, ~jnp.all(jnp.isfinite(x)), f"{owner}: `{name}` holds NaN or inf.")


def tiny(dtype: Any) -> float:
    """A squared length below which a point counts as singular, per dtype."""
    return _SQRT_TINY.get(jnp.dtype(dtype), 1e-18)


def off_axis(rho2: Array, r2: Array) -> Array:
    """Whether a point at squared distance `rho2` from an axis, and `r2` from the origin on
    it, is off the axis by more than round-off.

    Projecting `x - p` off an axis leaves round-off of about `eps |x - p|`, so on-axis
    points must be recognised relative to `|x - p|`, not by an absolute threshold.
    """
    eps = jnp.finfo(rho2.dtype).eps
    return rho2 > (64 * eps) ** 2 * r2 + tiny(rho2.dtype)


def safe_norm(v: Float[Array, "... 3"], axis: int = -1) -> Float[Array, "..."]:
    """`|v|` with a zero (not NaN) gradient at `v = 0`."""
    sq = jnp.sum(v * v, axis=axis)
    ok = sq > tiny(sq.dtype)
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def safe_normalize(v: Float[Array, "... 3"], fallback: Array | None = None) -> Array:
    """`v / |v|`, returning `fallback` (default zero) where `v = 0`, with finite gradients."""
    sq = jnp.sum(v * v, axis=-1, keepdims=True)
    ok = sq > tiny(sq.dtype)
    unit = v / jnp.sqrt(jnp.where(ok, sq, 1.0))
    fb = jnp.zeros_like(v) if fallback is None else jnp.broadcast_to(fallback, v.shape)
    return jnp.where(ok, unit, fb)


def where_safe(
    cond: Array, fn: Callable[[Array], Array], x: Array, safe_value: float = 1.0
) -> Array:
    """`where(cond, fn(x), 0)` with the double-`where` trick, so gradients stay finite."""
    return jnp.where(cond, fn(jnp.where(cond, x, safe_value)), 0.0)


def is_concrete(x: Any) -> bool:
    """Whether `x` holds values now (not a tracer inside `jit`)."""
    return not isinstance(x, jax.core.Tracer)


def gauss_legendre(order: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on `[0, 1]` (static, computed at trace time)."""
    if not isinstance(order, int) or order < 1:
        raise ValueError(f"quadrature `order` must be a positive integer, got {order!r}.")
    x, w = np.polynomial.legendre.leggauss(order)
    return (x + 1.0) / 2.0, w / 2.0
