"""Small numerical helpers shared by every family. Nothing here is public."""

import contextlib
import functools
import inspect
import threading
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

_SQRT_TINY = {jnp.dtype("float32"): 1e-18, jnp.dtype("float64"): 1e-140}

# How the value checks of this package are traced, per thread (the editor fits in one
# thread while another draws): raising with their message (equinox's host callback), or,
# inside `checks_as_nan`, as NaN in the checked value.
_MODE = threading.local()


def _as_nan() -> bool:
    return getattr(_MODE, "as_nan", False)


@contextlib.contextmanager
def _checks(as_nan: bool) -> Iterator[None]:
    previous = _as_nan()
    _MODE.as_nan = as_nan
    try:
        yield
    finally:
        _MODE.as_nan = previous


def checks_as_nan() -> contextlib.AbstractContextManager[None]:
    """While tracing inside this context, a failed value check of flowjax turns the
    floating leaves of the checked value into NaN instead of raising.

    For programs that handle a non-finite result themselves (a fit treats a NaN loss as
    a failed step) and should be stored in JAX's persistent compilation cache, which
    does not keep programs with host callbacks (and so with a raising check). Rerun
    the computation outside the context for the check's message.
    """
    return _checks(True)


# Tracing a check costs equinox one walk of the whole Python stack (to show the user's
# frames when the check fails), and JAX's test of whether a frame is its own compares the
# frame's file with each of ~40 excluded paths (`abspath`, `commonpath`, two `stat`s
# each): about 1 ms per frame, 20-75 ms per check traced at the depth of a notebook or a
# test, for an answer that only depends on the file name. While flowjax traces a check,
# that test is answered once per file name (and per exclusion list: a path registered
# later is honoured) and remembered. The frames kept and the message are unchanged.
try:
    import jax._src.traceback_util as _traceback_util

    _ORIGINAL_INCLUDE_FRAME = _traceback_util.include_frame
    _traceback_util.include_filename  # noqa: B018  # both must exist to be replaced
    _traceback_util._exclude_paths  # noqa: B018
except (ImportError, AttributeError):  # pragma: no cover - depends on the JAX version
    _traceback_util = None


_FRAME_FILTER_LOCK = threading.Lock()
_frame_filter_depth = 0


@functools.lru_cache(maxsize=8192)
def _include_filename(filename: str, n_excluded: int) -> bool:
    del n_excluded  # part of the key only
    return _traceback_util.include_filename(filename)


def _include_frame(frame: Any) -> bool:
    return _include_filename(frame.f_code.co_filename, len(_traceback_util._exclude_paths))


@contextlib.contextmanager
def _remembered_frame_filter() -> Iterator[None]:
    global _frame_filter_depth
    if _traceback_util is None:  # pragma: no cover - depends on the JAX version
        yield
        return
    with _FRAME_FILTER_LOCK:
        if _frame_filter_depth == 0:
            _traceback_util.include_frame = _include_frame
        _frame_filter_depth += 1
    try:
        yield
    finally:
        with _FRAME_FILTER_LOCK:
            _frame_filter_depth -= 1
            if _frame_filter_depth == 0:
                _traceback_util.include_frame = _ORIGINAL_INCLUDE_FRAME


def filter_jit(fn: Callable | None = None, **jit_kwargs: Any) -> Any:
    """`eqx.filter_jit` whose trace depends on whether it is called inside
    `checks_as_nan`: a program traced one way is not reused the other.

    Every jitted function of flowjax that a check can reach is built with this.
    """
    if fn is None:
        return functools.partial(filter_jit, **jit_kwargs)

    def traced(as_nan: bool, *args, **kwargs):
        # The frame filter covers the checks of the libraries below too (diffrax,
        # optimistix), traced inside this program.
        with _checks(as_nan), _remembered_frame_filter():
            return fn(*args, **kwargs)

    traced.__name__ = getattr(fn, "__name__", "traced")  # as JAX's logs name the program
    traced.__qualname__ = getattr(fn, "__qualname__", "traced")
    traced = eqx.filter_jit(traced, **jit_kwargs)

    @functools.wraps(fn)
    def call(*args, **kwargs):
        return traced(_as_nan(), *args, **kwargs)

    call._cached = traced._cached  # type: ignore[attr-defined]  # as eqx.filter_jit's
    return call


def _poison(x: Any, pred: Any) -> Any:
    pred = jnp.any(pred)

    def leaf(a):
        if eqx.is_array(a) and jnp.issubdtype(a.dtype, jnp.inexact):
            return jnp.where(pred, jnp.asarray(jnp.nan, a.dtype), a)
        return a

    return jax.tree.map(leaf, x)


def error_if(x: Any, pred: Any, msg: str) -> Any:
    """`eqx.error_if`, or NaN in `x` inside `checks_as_nan`."""
    if _as_nan():
        return _poison(x, pred)
    with _remembered_frame_filter():
        return eqx.error_if(x, pred, msg)


def branched_error_if(x: Any, pred: Any, index: Any, msgs: Sequence[str]) -> Any:
    """`eqx.branched_error_if`, or NaN in `x` inside `checks_as_nan`."""
    if _as_nan():
        return _poison(x, pred)
    with _remembered_frame_filter():
        return eqx.branched_error_if(x, pred, index, msgs)


def top_level() -> bool:
    """Whether a call now is outside every trace (no `jit`, `vmap` or `grad` around it).
    JAX has no public test for this; without the private one, `False` (the always valid
    answer: a caller then takes its inside-a-trace path)."""
    try:
        from jax._src.core import trace_state_clean
    except ImportError:  # pragma: no cover - depends on the JAX version
        return False
    return bool(trace_state_clean())


def compiled_at_top_level(method: Callable | None = None, *, static: tuple[str, ...] = ()) -> Any:
    """`method(self, ...)` compiled (once per structure and shape) when called outside
    every trace, and inlined as it is inside one. Numeric arguments, positional or by
    keyword, are staged as arrays (`as_inexact`), so that new values never compile
    again; the keywords named in `static` (an `order`) are static. For the evaluation
    methods of flowjax's objects, which a notebook calls eagerly, where each operation
    would otherwise compile on its own."""
    if method is None:
        return functools.partial(compiled_at_top_level, static=static)
    compiled = filter_jit(method)

    def stage(a):
        if isinstance(a, bool) or not isinstance(a, np.ndarray | float | int | list | tuple):
            return a
        return as_inexact(a)

    names = list(inspect.signature(method).parameters)[1:]

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        if not top_level():
            return method(self, *args, **kwargs)
        args = tuple(a if n in static else stage(a) for n, a in zip(names, args))
        kwargs = {k: v if k in static else stage(v) for k, v in kwargs.items()}
        return compiled(self, *args, **kwargs)

    return wrapper


def as_inexact(x: Any, dtype: Any = None) -> Array:
    """`x` as an inexact JAX array, of `dtype` if given: integers and booleans become the
    default float dtype (float32 unless x64 is enabled), and the result is strongly typed.

    Host values (Python numbers, lists, NumPy arrays) are converted on the host and put
    on the device as they are: eagerly, `jnp.asarray` and `astype` compile a small
    program per shape and dtype, which every constructor of flowjax would pay. JAX arrays
    and tracers go through `jnp`.
    """
    if isinstance(x, np.ndarray | float | int | list | tuple) or np.isscalar(x):
        host = np.asarray(x)
        if not (np.issubdtype(host.dtype, np.number) or host.dtype == bool):
            return jnp.asarray(x)  # JAX's own error for what is not numeric
        if dtype is None:
            dtype = host.dtype if np.issubdtype(host.dtype, np.inexact) else jnp.result_type(float)
        # `device_put` gives a strong type and, from the canonical dtype, float32 for
        # float64 unless x64 is enabled.
        return jax.device_put(host.astype(jax.dtypes.canonicalize_dtype(dtype)))
    arr = jnp.asarray(x)
    if dtype is None:
        dtype = arr.dtype if jnp.issubdtype(arr.dtype, jnp.inexact) else jnp.result_type(float)
    # Drop JAX's weak type: `jnp.asarray(1.0)` is weakly typed and `jit` traces it apart
    # from a strong float32, so `rate=5` then `rate=5.5` would compile twice.
    return jnp.asarray(arr, dtype=dtype)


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
        return as_inexact(x)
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

    Errors name the parameter and the module's class. (A primitive that declares its
    parameters in a schema checks them with `checked_params` instead, once per
    `flowjax.prepare` for constant ones.)
    """
    owner = type(module).__name__
    param = getattr(module, name)
    value = at_time(param, t, shape, name, owner)
    return check_finite(value, name, owner)


# A parameter check, made from a primitive's schema: `(name, shape, bad, message)`, with
# `bad(value)` a boolean scalar that is true where the value is wrong, and `message`
# naming the parameter.
ParamSpec = tuple[str, tuple[int, ...], Callable[[Array], Array], str]


def nonfinite(value: Array) -> Array:
    return ~jnp.all(jnp.isfinite(value))


def not_nonnegative(value: Array) -> Array:
    # Also true for NaN.
    return ~jnp.all(value >= 0)


def not_positive(value: Array) -> Array:
    return ~jnp.all(value > 0)


def zero_vector(value: Array) -> Array:
    sq = jnp.sum(value * value)
    return sq <= tiny(sq.dtype)


# Whether the evaluation being traced is that of a prepared field (`flowjax.prepare`),
# whose constant parameters passed their checks when it was prepared: set at trace time
# by the prepared field itself, for the nodes inside it, per thread.
_CONSTANTS_CHECKED = threading.local()


@contextlib.contextmanager
def constants_checked() -> Iterator[None]:
    """Within: the constant parameters of the modules evaluated were checked already (a
    prepared field sets this around its evaluation)."""
    before = getattr(_CONSTANTS_CHECKED, "on", False)
    _CONSTANTS_CHECKED.on = True
    try:
        yield
    finally:
        _CONSTANTS_CHECKED.on = before


def constants_are_checked() -> bool:
    """Whether the evaluation being traced is inside a prepared field, whose constant
    parameters were checked when it was prepared (see `constants_checked`)."""
    return getattr(_CONSTANTS_CHECKED, "on", False)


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
    return error_if(x, ~jnp.all(jnp.isfinite(x)), f"{owner}: `{name}` holds NaN or inf.")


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


def warn_renamed(old: str, new: str, stacklevel: int = 3) -> None:
    """The `DeprecationWarning` of a name renamed in this release (kept until the next)."""
    warnings.warn(
        f"{old} is now {new}; the old name goes in the next release.",
        DeprecationWarning,
        stacklevel=stacklevel,
    )


def renamed_keywords(**renames: str) -> Callable:
    """Let a function take the old names of its renamed keywords (`old="new"`), with
    `warn_renamed`, until the next release."""

    def decorate(fn: Callable) -> Callable:
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            for old, new in renames.items():
                if old in kwargs:
                    if new in kwargs:
                        raise TypeError(
                            f"{fn.__qualname__}: pass `{new}`, not both `{new}` and `{old}`."
                        )
                    warn_renamed(f"{fn.__qualname__}'s `{old}`", f"`{new}`")
                    kwargs[new] = kwargs.pop(old)
            return fn(*args, **kwargs)

        return wrapper

    return decorate


def check_start_frame(owner: str, start_frame: Any) -> int:
    """`start_frame`, the number of a sequence's first frame, checked: an integer >= 0."""
    if (
        isinstance(start_frame, bool)
        or not isinstance(start_frame, int | np.integer)
        or start_frame < 0
    ):
        raise ValueError(f"{owner}: `start_frame` must be an integer >= 0, got {start_frame!r}.")
    return int(start_frame)
