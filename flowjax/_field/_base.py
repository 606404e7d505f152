"""The field base class, superposition (Gates 1994, eq. 4.18-4.20) and differential operators."""

import abc
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._custom_types import Param, Point, Points, Scalar, TimeLike, Vector
from .._kernels._backend import WIDE_VECTORS, wide_vectors_pay
from .._misc import (
    as_inexact,
    as_param,
    at_time,
    branched_error_if,
    compiled_at_top_level,
    constants_are_checked,
    constants_checked,
    filter_jit,
)
from ._schema import Declaration, check_declared, constant_checks, value_checks


def as_point(x: ArrayLike, owner: str = "field") -> Point:
    """Check and convert the point argument of `field(x, t)` at trace time."""
    x = jnp.asarray(x)
    if x.shape != (3,):
        raise ValueError(
            f"{owner}: the point `x` must have shape (3,), got {x.shape}. "
            "Batch with `jax.vmap` or `flowjax.sample`."
        )
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


class AbstractField(eqx.Module):
    """A velocity field `v(x, t)`: the base class of every flow primitive.

    A field is an `equinox.Module`, so it is a pytree whose array leaves are its
    parameters: `eqx.partition(field, eqx.is_inexact_array)` yields the trainable leaves.
    Fields that satisfy the continuity equation for incompressible flow (Gates 1994,
    eq. 3.10, `div v = 0`) can be scaled and summed freely (section 4.2, the principle of
    superposition), and the algebra below does exactly that:

    - `f + g`, `f - g`, `-f` and `a * f` build a [`flowjax.Superposition`][].

    **Arguments of `__call__`:**

    - `x`: one point, shape `(3,)`. Batch with `jax.vmap` or [`flowjax.sample`][].
    - `t`: the time, a scalar (scene seconds).

    **Returns:** the velocity at `x`, shape `(3,)` (scene units per second).

    **Class attribute `schema`:** the primitive's parameters, a tuple of
    [`flowjax.Parameter`][] (array parameters: shape, constraint, unit, whether a scene
    may fit it, its default and the editor's range) and [`flowjax.Option`][] (static
    choices), in the order of the scene format's keys. A primitive that declares one
    gets its checks from it: the shapes and options when it is made, the values (with
    one branch, once per [`flowjax.prepare`][] for constant ones) when it is evaluated
    through `declared_values`. The scene format and the editor read it too. Fields that
    are not primitives of a scene (sums, lattices, wrappers) declare none.
    """

    schema: ClassVar[tuple[Declaration, ...]] = ()

    # Whether evaluating many points is bound by arithmetic (closed-form primitives),
    # not by memory reads (lattice lookups, vortex tables): `sample` compiles fields
    # made only of such parts with wider vectors on CPU. Subclasses opt in.
    _arithmetic_bound: ClassVar[bool] = False

    # Whether the field has work for `prepare` (a class that overrides `prepare` declares
    # it, which `__init_subclass__` holds it to): `flowjax.prepare` prepares exactly the
    # fields that declare it, wherever they sit in a pytree.
    _has_preparation: ClassVar[bool] = False

    # Whether `prepare` is pure array work (no decisions on concrete values, which `vmap`
    # would hide), so that `flowjax.prepare` may prepare fields of one structure as one
    # `vmap` over their stacked parameters. Subclasses that override `prepare` opt in.
    _prepare_vmappable: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        # The declaration and the method agree, checked once when the class is made (not
        # by inspecting methods whenever a field is prepared).
        overrides = any(
            "prepare" in vars(c)
            for c in cls.__mro__
            if c is not AbstractField and issubclass(c, AbstractField)
        )
        if overrides != cls._has_preparation or (cls._prepare_vmappable and not overrides):
            raise TypeError(
                f"{cls.__name__}: a field class that overrides `prepare` declares "
                "`_has_preparation: ClassVar[bool] = True`, and only such a class sets "
                "`_prepare_vmappable`."
            )
        # A point evaluation at top level (a notebook's `field(x)`) runs as one compiled
        # program per field structure, not as one small program per operation.
        call = vars(cls).get("__call__")
        if call is not None and not getattr(call, "__isabstractmethod__", False):
            cls.__call__ = compiled_at_top_level(call)

    def __check_init__(self):
        check_declared(self)

    @abc.abstractmethod
    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        raise NotImplementedError

    def prepare(self) -> "AbstractField":
        """The same field with the work that depends on neither `x` nor `t` done once.

        Evaluating many points or steps (advection, sampling) calls this first, so that
        for example a spline primitive's quadrature nodes are computed once per
        trajectory rather than once per particle per Runge-Kutta stage. The result is
        the same field (it is differentiable with respect to the original parameters).
        Fields with nothing to precompute return themselves.
        """
        return self

    def evaluate_many(self, points: Float[Array, "n 3"], t: TimeLike = 0.0) -> Float[Array, "n 3"]:
        """The velocities at many points at one time: `jax.vmap(self)(points, t)`.

        [`flowjax.sample`][] and every integration loop call this (advection, particle
        buffers and emitters, turbulence's vortices, streamlines: each steps all its
        particles at once). Fields with a faster arrangement for many points at once
        override it (a spline primitive's quadrature sum as two small matrix products
        around fused elementwise work, turbulence culled through a spatial hash, a rigid
        motion passing the moved points on to its field); the result is the same field
        to round-off.

        **Arguments:**

        - `points`: shape `(n, 3)`.
        - `t`: the time, a scalar.

        **Returns:** the velocities, shape `(n, 3)`.
        """
        return jax.vmap(lambda p: self(p, t))(points)

    def __add__(self, other: "AbstractField") -> "Superposition":
        if not isinstance(other, AbstractField):
            return NotImplemented
        return Superposition(_terms(self)[0] + _terms(other)[0], _terms(self)[1] + _terms(other)[1])

    def __radd__(self, other: Any) -> "AbstractField":
        # Lets `sum(fields)` start from 0.
        if isinstance(other, int | float) and other == 0:
            return self
        return NotImplemented

    def __sub__(self, other: "AbstractField") -> "Superposition":
        if not isinstance(other, AbstractField):
            return NotImplemented
        return self + (-other)

    def __neg__(self) -> "Superposition":
        return Superposition((self,), (-1.0,))

    def __mul__(self, weight: Any) -> "Superposition":
        if isinstance(weight, AbstractField):
            raise TypeError("The product of two fields is not divergence-free; scale by a number.")
        if not (callable(weight) or jnp.shape(weight) == ()):
            raise ValueError(
                f"A field can only be scaled by a scalar or a function of time, got shape "
                f"{jnp.shape(weight)}."
            )
        return Superposition((self,), (weight,))

    def __rmul__(self, weight: Any) -> "Superposition":
        return self.__mul__(weight)


def _terms(field: AbstractField) -> tuple[tuple, tuple]:
    # Flatten only unweighted nesting that we created ourselves, so `a + b + c` is one sum.
    if isinstance(field, Superposition):
        return tuple(field.fields), tuple(field.weights)
    return (field,), (1.0,)


class Superposition(AbstractField):
    """A weighted sum of fields, `v(x, t) = sum_i c_i(t) v_i(x, t)`.

    Gates (1994), eq. 4.18-4.19. Each weight is a constant or any function of time (for
    example a [`flowjax.Keyframes`][]); since each `v_i` is divergence-free, so is the sum
    (eq. 4.20), whatever the weights. `dc_i/dt` is directly related to a force on the fluid.

    **Arguments:**

    - `fields`: a sequence of fields.
    - `weights`: a sequence of the same length of scalars or functions `t -> scalar`;
      defaults to all ones. Constant weights are stored as arrays (trainable leaves).

    ```python
    v = flowjax.Superposition(
        [designed, simulated, turbulence],
        [1.0, lambda t: jnp.clip(t / 2.0, 0.0, 1.0), 0.3],
    )
    ```
    """

    _arithmetic_bound: ClassVar[bool] = True

    fields: tuple[AbstractField, ...]
    weights: tuple[Param, ...]

    def __init__(
        self,
        fields: Sequence[AbstractField],
        weights: Sequence[float | Float[ArrayLike, ""] | Callable[[Scalar], Scalar]] | None = None,
    ):
        fields = tuple(fields)
        for i, f in enumerate(fields):
            if not isinstance(f, AbstractField):
                raise ValueError(
                    f"Superposition: `fields[{i}]` must be a flowjax field, got {type(f).__name__}."
                )
        if weights is None:
            weights = (1.0,) * len(fields)
        weights = tuple(weights)
        if len(weights) != len(fields):
            raise ValueError(f"Superposition: got {len(fields)} fields but {len(weights)} weights.")
        converted = []
        for i, w in enumerate(weights):
            w = as_param(w)
            if not callable(w) and jnp.shape(w) != ():
                raise ValueError(
                    f"Superposition: `weights[{i}]` must be a scalar or a function of time, "
                    f"got shape {jnp.shape(w)}."
                )
            converted.append(w)
        self.fields = fields
        self.weights = tuple(converted)

    def _constant_weight_checks(self) -> tuple[list[Array], list[str]]:
        bads, msgs = [], []
        for i, w in enumerate(self.weights):
            if not callable(w):
                bads.append(~jnp.isfinite(w))
                msgs.append(f"Superposition: `weights[{i}]` is NaN or inf.")
        return bads, msgs

    def _weights_at(self, t: TimeLike) -> list[Array]:
        # All weights checked with one branch (see `checked_params`); constant ones not
        # again when `prepare` has checked them.
        skip_constant = constants_are_checked()
        weights, bads, msgs = [], [], []
        for i, w in enumerate(self.weights):
            c = at_time(w, t, (), f"weights[{i}]", "Superposition")
            weights.append(c)
            if callable(w) or not skip_constant:
                bads.append(~jnp.isfinite(c))
                msgs.append(f"Superposition: `weights[{i}]` is NaN or inf.")
        if not bads:
            return weights
        preds = jnp.stack(bads)
        return branched_error_if(weights, jnp.any(preds), jnp.argmax(preds), msgs)

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        x = as_point(x, "Superposition")
        out = jnp.zeros_like(x)
        for f, c in zip(self.fields, self._weights_at(t)):
            out = out + c * f(x, t)
        return out

    def evaluate_many(self, points: Float[Array, "n 3"], t: TimeLike = 0.0) -> Float[Array, "n 3"]:
        out = jnp.zeros_like(points)
        # Terms that are sums of directed flow primitives (spline flows) are merged into
        # one sum over all their nodes, so many splines cost one batched pass.
        from ._directed import AbstractDirectedSum, directed_sum_many  # a subclass's module

        directed: dict[str, list] = {}
        for f, c in zip(self.fields, self._weights_at(t)):
            if isinstance(f, AbstractDirectedSum):
                pos, d, wq, a, b = f.directed_terms(t)
                directed.setdefault(f.profile, []).append((pos, d, c * wq, a, b))
            else:
                out = out + c * f.evaluate_many(points, t)

        for profile, parts in directed.items():
            merged = [jnp.concatenate(arrays) for arrays in zip(*parts)]
            out = out + directed_sum_many(points, *merged, profile)
        return out


def _prepares(node: Any) -> bool:
    return isinstance(node, AbstractField) and node._has_preparation


class Prepared(AbstractField):
    """A field as [`flowjax.prepare`][] returns it (users call `prepare`, not this): the
    work that depends on neither `x` nor `t` done, and the constant parameters of every
    primitive and the constant weights of every superposition inside checked, once.

    Evaluating it checks only the time-varying parameters: it tells the fields inside,
    while they are traced, that their constants passed. The state is this node of the
    pytree, so it survives `jax.tree.map`, `eqx.partition` and `eqx.combine`; the
    entry points ([`flowjax.advect`][], [`flowjax.sample`][], ...) prepare what they are
    given again (a prepared field is unwrapped and checked anew), so parameters replaced
    after preparing are still checked there.

    **Arguments:**

    - `field`: the prepared field inside.
    """

    _arithmetic_bound: ClassVar[bool] = True

    field: AbstractField

    def __call__(self, x: Point, t: TimeLike = 0.0) -> Vector:
        with constants_checked():
            return self.field(x, t)

    def evaluate_many(self, points: Float[Array, "n 3"], t: TimeLike = 0.0) -> Float[Array, "n 3"]:
        with constants_checked():
            return self.field.evaluate_many(points, t)


def prepare(field: AbstractField) -> AbstractField:
    """Apply [`flowjax.AbstractField.prepare`][] to every field inside `field` (inside
    superpositions, rigid motions and any other container) that has work to precompute.

    The constant parameter values of the point primitives and the constant superposition
    weights inside are checked here, once, with a single branch (time-varying ones at
    every evaluation): evaluating the result under `vmap` and `scan` carries no per-point
    checks of them. Errors still name the parameter. The result is the same field inside
    a wrapper that says so while it is evaluated (the state is part of the pytree, so it
    survives `jax.tree.map` and `eqx.partition`); preparing it again checks its
    parameters again.
    """
    if isinstance(field, Prepared):
        field = field.field
    nodes = [n for n in jax.tree.leaves(field, is_leaf=_prepares) if _prepares(n)]
    prepared = iter(_prepare_batched(nodes))
    field = jax.tree.map(lambda n: next(prepared) if _prepares(n) else n, field, is_leaf=_prepares)
    return Prepared(_precheck(field))


def _prepare_batched(nodes: list[AbstractField]) -> list[AbstractField]:
    # Fields of one structure (the spline flows of a scene, with the same number of
    # control points) are prepared as one `vmap` over their stacked parameters: their
    # precomputation is traced and compiled once rather than once per field (4 spline
    # flows were two thirds of the program of a 20-primitive scene's advection).
    groups: dict[Any, list[int]] = {}
    for i, n in enumerate(nodes):
        leaves, treedef = jax.tree.flatten(n)
        key = None
        # Only fields whose `prepare` is known to be pure array work (no decisions on
        # concrete values, which `vmap` would hide) opt in.
        batchable = type(n)._prepare_vmappable
        if batchable and leaves and all(eqx.is_array(leaf) for leaf in leaves):
            key = (treedef, tuple((leaf.shape, leaf.dtype) for leaf in leaves))
            try:
                hash(key)
            except TypeError:
                key = None
        groups.setdefault(key if key is not None else ("single", i), []).append(i)
    out: list[Any] = [None] * len(nodes)
    for indices in groups.values():
        if len(indices) == 1:
            out[indices[0]] = nodes[indices[0]].prepare()
            continue
        stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *[nodes[i] for i in indices])
        batch = eqx.filter_vmap(lambda n: n.prepare())(stacked)
        for k, i in enumerate(indices):
            out[i] = jax.tree.map(lambda a, k=k: a[k] if eqx.is_array(a) else a, batch)
    return out


def _fields_in(tree: Any) -> list[AbstractField]:
    # Every field inside `tree`, nested ones included (a superposition's terms, a rigid
    # motion's field), outermost first.
    found = []

    def walk(node):
        def inner(n):
            return n is not node and isinstance(n, AbstractField)

        for n in jax.tree.leaves(node, is_leaf=inner):
            if isinstance(n, AbstractField):
                found.append(n)
                walk(n)

    walk([tree])
    return found


def _is_checked(node: AbstractField) -> bool:
    return isinstance(node, Superposition) or bool(value_checks(type(node)))


def _precheck(field: AbstractField) -> AbstractField:
    # The checks of every primitive's constant parameters and every superposition's
    # constant weights as one branch, so that evaluations under `vmap` and `scan` check
    # only the time-varying ones: a 20-primitive scene had about 100 branches per field
    # evaluation before (one per check), a third of its program.
    bads, msgs = [], []
    for node in _fields_in(field):
        if isinstance(node, Superposition):
            b, m = node._constant_weight_checks()
        elif _is_checked(node):
            b, m = constant_checks(node)
        else:
            continue
        bads += b
        msgs += m
    if not bads:
        return field
    dynamic, static = eqx.partition(field, eqx.is_array)
    preds = jnp.stack(bads)
    # Every array of the result is an output of the check, so every use depends on it.
    dynamic = branched_error_if(dynamic, jnp.any(preds), jnp.argmax(preds), msgs)
    return eqx.combine(dynamic, static)


def _flat_call(field: AbstractField, points: Float[Array, "n 3"], t: Array, chunk_size: int):
    n = points.shape[0]
    if n <= chunk_size:
        return field.evaluate_many(points, t)
    # Whole chunks through `evaluate_many` (so batched fast paths apply), the rest after.
    full = (n // chunk_size) * chunk_size
    head = jax.lax.map(
        lambda p: field.evaluate_many(p, t), points[:full].reshape(-1, chunk_size, 3)
    ).reshape(full, 3)
    if full == n:
        return head
    return jnp.concatenate([head, field.evaluate_many(points[full:], t)])


def _sample_impl(field, points, t, chunk_size):
    return _flat_call(prepare(field), points, t, chunk_size)


# Wide CPU vectors only for arithmetic-bound fields (see `flowjax/_kernels/_backend.py`).
_sample_default = filter_jit(_sample_impl)
_sample_wide = filter_jit(_sample_impl, compiler_options=WIDE_VECTORS)


def _wide_vectors(field: AbstractField) -> bool:
    return wide_vectors_pay(all(type(node)._arithmetic_bound for node in _fields_in(field)))


def _sample(field, points, t, chunk_size):
    run = _sample_wide if _wide_vectors(field) else _sample_default
    return run(field, points, t, chunk_size)


def sample(
    field: AbstractField, points: Points, t: TimeLike = 0.0, *, chunk_size: int = 65536
) -> Points:
    """Evaluate a field at many points.

    jit-compiled and batched; points are evaluated in chunks of `chunk_size`, so memory
    stays bounded however many points are asked for (10^7 points need only the output
    array and one chunk of temporaries).

    **Arguments:**

    - `field`: any [`flowjax.AbstractField`][].
    - `points`: an array of shape `(..., 3)`.
    - `t`: the time.
    - `chunk_size`: points evaluated together.

    **Returns:** the velocities, shape `(..., 3)`.

    ```python
    xs = jnp.stack(jnp.meshgrid(*[jnp.linspace(-1, 1, 64)] * 3, indexing="ij"), -1)
    v = flowjax.sample(field, xs, t=0.0)  # (64, 64, 64, 3)
    ```
    """
    if not isinstance(field, AbstractField):
        raise ValueError(f"sample: `field` must be a flowjax field, got {type(field).__name__}.")
    points = as_inexact(points) if not isinstance(points, jax.Array) else points
    if points.ndim == 0 or points.shape[-1] != 3:
        raise ValueError(f"sample: `points` must have shape (..., 3), got {points.shape}.")
    if not jnp.issubdtype(points.dtype, jnp.floating):
        points = points.astype(jnp.result_type(float))
    if chunk_size < 1:
        raise ValueError(f"sample: `chunk_size` must be positive, got {chunk_size}.")
    batch = points.shape[:-1]
    flat = points.reshape(-1, 3)
    if flat.shape[0] == 0:
        return jnp.zeros(points.shape, points.dtype)
    out = _sample(field, flat, as_inexact(t, points.dtype), chunk_size)
    return out.reshape(*batch, 3)


def jacobian(field: AbstractField, x: Point, t: TimeLike = 0.0) -> Float[Array, "3 3"]:
    """The velocity gradient `J[i, j] = d v_i / d x_j` at `x`, by forward-mode autodiff."""
    x = as_point(x, "jacobian")
    return jax.jacfwd(lambda p: field(p, t))(x)


def divergence(field: AbstractField, x: Point, t: TimeLike = 0.0) -> Scalar:
    """`div v` at `x` (the trace of the Jacobian), by autodiff.

    Zero for every incompressible field: Gates (1994), eq. 3.10 and 4.20.
    """
    return jnp.trace(jacobian(field, x, t))


def curl(field: AbstractField, x: Point, t: TimeLike = 0.0) -> Vector:
    """The vorticity `curl v` at `x`, by autodiff."""
    j = jacobian(field, x, t)
    return jnp.stack([j[2, 1] - j[1, 2], j[0, 2] - j[2, 0], j[1, 0] - j[0, 1]])
