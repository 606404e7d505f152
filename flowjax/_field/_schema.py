"""A primitive's parameter schema, declared once on its class.

Every flow primitive lists its parameters in `schema`, a class attribute of
[`flowjax.AbstractField`][]: a [`flowjax.Parameter`][] for each array parameter and a
[`flowjax.Option`][] for each static choice. The field checks its arguments from it (shapes
when it is made, values when it is evaluated or prepared), and the application reads it:
the scene format's reader and writer, which parameters a scene may fit, the editor's
controls and the defaults of a primitive added in the editor.
"""

import dataclasses
import functools
from typing import Any, Literal

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array

from .._misc import (
    ParamSpec,
    at_time,
    branched_error_if,
    check_shape,
    constants_are_checked,
    nonfinite,
    not_nonnegative,
    not_positive,
    zero_vector,
)

# The end of the `range` of an integer option that has no upper bound of its own.
UNBOUNDED = 2**31

Constraint = Literal["finite", "nonnegative", "positive", "nonzero"]


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One array parameter of a primitive: a field of its class (a trainable leaf).

    **Arguments:**

    - `name`: the field's name, which is also the key in a scene file.
    - `shape`: the shape of a constant value, `()` or `(3,)`. A time-varying parameter
      (a function of time) returns this shape.
    - `constraint`: what a value must be: `"finite"` (the default), `"nonnegative"`
      (finite and `>= 0`), `"positive"` (finite and `> 0`) or `"nonzero"` (a finite vector
      that is not zero: a direction, normalized by the primitive).
    - `unit`: the parameter's units, in words, for people (`"length"`, `"length/time"`,
      `"position"` for a point of the scene, `"direction"` for a unit-free direction).
    - `fittable`: whether a scene's `fit = [...]` list may name it.
    - `required`: whether it must be given; an optional one takes `default`.
    - `default`: the value an omitted optional parameter takes (`None` where the
      primitive chooses, as a spline flow's axial extent follows its radius).
    - `new`: its value in a primitive added in the editor; parameters of unit
      `"position"` are placed where the primitive is added instead.
    - `editor_range`: `(low, high)`, the range of the editor's slider, or `None` for the
      editor's own choice (a range around the current value).
    - `per_point`: a scalar or one value per control point of a curve (shape `(n,)`),
      interpolated along it; the primitive checks those values where it interpolates
      them.

    ```python
    Parameter("core_radius", (), "nonnegative", unit="length", required=False, default=0.0)
    ```
    """

    name: str
    shape: tuple[int, ...]
    constraint: Constraint = "finite"
    unit: str = ""
    fittable: bool = True
    required: bool = True
    default: Any = None
    new: Any = None
    editor_range: tuple[float, float] | None = None
    per_point: bool = False

    def __post_init__(self):
        if self.constraint not in ("finite", "nonnegative", "positive", "nonzero"):
            raise ValueError(
                f"Parameter {self.name!r}: `constraint` must be 'finite', 'nonnegative', "
                f"'positive' or 'nonzero', got {self.constraint!r}."
            )
        if self.constraint == "nonzero" and self.shape == ():
            raise ValueError(f"Parameter {self.name!r}: only a vector can be 'nonzero'.")


@dataclasses.dataclass(frozen=True)
class Option:
    """One static option of a primitive: a string from a fixed set (a profile, a core
    model) or an integer in a range (a quadrature order). A field of its class marked
    `eqx.field(static=True)`: changing it retraces.

    **Arguments:**

    - `name`: the field's name, which is also the key in a scene file.
    - `choices`: the strings allowed, or a `range` of the integers allowed.
    - `default`: the value when the option is left out.
    - `editor_range`: for an integer option, `(low, high)`, the range of the editor's
      slider.

    ```python
    Option("core", ("rankine", "lamb-oseen"), "rankine")
    ```
    """

    name: str
    choices: tuple[str, ...] | range
    default: str | int
    editor_range: tuple[int, int] | None = None

    @property
    def is_integer(self) -> bool:
        """Whether the option is an integer (its `choices` a `range`)."""
        return isinstance(self.choices, range)


Declaration = Parameter | Option


def parameters(schema: tuple[Declaration, ...]) -> tuple[Parameter, ...]:
    """The array parameters of a schema, in order."""
    return tuple(d for d in schema if isinstance(d, Parameter))


def options(schema: tuple[Declaration, ...]) -> tuple[Option, ...]:
    """The static options of a schema, in order."""
    return tuple(d for d in schema if isinstance(d, Option))


_BAD = {"finite": nonfinite, "nonnegative": not_nonnegative, "positive": not_positive}
_WORDS = {
    "finite": "holds NaN or inf",
    "nonnegative": "must be finite and >= 0",
    "positive": "must be finite and positive",
}


@functools.cache
def value_checks(cls: type) -> tuple[ParamSpec, ...]:
    """The value checks of `cls.schema` as `(name, shape, bad, message)`, one branch's
    worth (see `checked_params`): each parameter's constraint in schema order, then the
    nonzero checks of directions (meaningful once the values are finite). Parameters
    given per control point are the primitive's to check."""
    owner = cls.__name__
    checks, nonzero = [], []
    for p in parameters(cls.schema):
        if p.per_point:
            continue
        kind = "finite" if p.constraint == "nonzero" else p.constraint
        checks.append((p.name, p.shape, _BAD[kind], f"{owner}: `{p.name}` {_WORDS[kind]}."))
        if p.constraint == "nonzero":
            nonzero.append((p.name, p.shape, zero_vector, f"{owner}: `{p.name}` must be nonzero."))
    return tuple(checks + nonzero)


def check_declared(module: Any) -> None:
    """Raise a trace-time `ValueError` naming the argument if a declared parameter of
    `module` has the wrong shape or dtype, or an option is not one of its choices."""
    owner = type(module).__name__
    for d in type(module).schema:
        value = getattr(module, d.name)
        if isinstance(d, Parameter):
            if not d.per_point:
                check_shape(d.name, value, d.shape, owner)
        elif d.is_integer:
            if not isinstance(value, int) or value not in d.choices:
                lo, hi = d.choices.start, d.choices.stop - 1
                bound = f">= {lo}" if hi >= UNBOUNDED - 1 else f"from {lo} to {hi}"
                raise ValueError(f"{owner}: `{d.name}` must be an integer {bound}, got {value!r}.")
        elif value not in d.choices:
            allowed = " or ".join(repr(c) for c in d.choices)
            raise ValueError(f"{owner}: `{d.name}` must be {allowed}, got {value!r}.")


def is_prechecked(module: Any) -> bool:
    """Whether `module` is evaluated inside a prepared field that checked its constant
    parameters (see `flowjax.prepare`): a primitive whose schema declares value checks."""
    return bool(value_checks(type(module))) and constants_are_checked()


def checked_params(module: Any, specs: tuple[ParamSpec, ...], t: Any) -> tuple[Array, ...]:
    """The parameters named in `specs` at time `t`, their values checked with one branch.

    Every check of one evaluation is a single `eqx.branched_error_if` (one branch in the
    compiled program rather than one per check), raising the message of the first check
    in `specs` that fails. Constant parameters of a module that `flowjax.prepare` already
    checked are not checked again: time-varying ones are checked at every evaluation.
    """
    owner = type(module).__name__
    skip_constant = is_prechecked(module)
    values, bads, msgs = [], [], []
    for name, shape, bad, message in specs:
        param = getattr(module, name)
        value = at_time(param, t, shape, name, owner)
        values.append(value)
        if isinstance(value, eqx.Module):
            continue  # as `check_finite`: a module parameter checks itself
        if callable(param) or not skip_constant:
            bads.append(bad(value))
            msgs.append(message)
    if not bads:
        return tuple(values)
    preds = jnp.stack(bads)
    return tuple(branched_error_if(values, jnp.any(preds), jnp.argmax(preds), msgs))


def declared_values(module: Any, t: Any) -> tuple[Array, ...]:
    """The declared parameters of `module` at time `t`, one per [`flowjax.Parameter`][]
    of its schema and in its order, every value check of the schema made with one
    branch (see `checked_params`)."""
    specs = value_checks(type(module))
    values = dict(zip((name for name, *_ in specs), checked_params(module, specs, t)))
    return tuple(values[p.name] for p in parameters(type(module).schema))


def constant_checks(module: Any) -> tuple[list[Array], list[str]]:
    """The value checks of `module`'s schema (see `checked_params`) on its constant
    parameters, as `(bads, messages)`: time-varying ones can only be checked when
    evaluated."""
    bads, msgs = [], []
    for name, _, bad, message in value_checks(type(module)):
        param = getattr(module, name)
        if not (callable(param) or isinstance(param, eqx.Module)):
            bads.append(bad(jnp.asarray(param)))
            msgs.append(message)
    return bads, msgs
