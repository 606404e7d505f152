"""Tolerance helpers, a finite-difference gradient checker and random scenes for the tests.

A *scene* is a structure (which primitives, how they are moved and summed, which
parameters vary in time: the things that decide how a field traces) plus a seed that fills
in the values. Hypothesis draws structures; the values come from the seed, so two seeds
with one structure give two fields that must share a single trace. Every scene also knows,
in plain NumPy, how far a point is from the places where its field is singular, not smooth
(a Rankine core boundary) or not divergence-free (inside a source core), so that tests can
pick points a safe distance from them.
"""

import dataclasses
import itertools
import math
from collections.abc import Callable

import equinox as eqx
import hypothesis.strategies as st
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import Array

import flowjax

# Relative divergence `|tr J| / |J|_F` allowed for a divergence-free field: a few ulps of
# the Jacobian's entries, per dtype.
DIV_RTOL = {jnp.dtype("float32"): 1e-5, jnp.dtype("float64"): 1e-12}
_TINY = {jnp.dtype("float32"): 1e-30, jnp.dtype("float64"): 1e-300}

Clearance = Callable[[np.ndarray, float], float]

# The checking programs are compiled once per scene structure and run once or twice, so
# compile time is nearly all their cost: skip LLVM's expensive optimizations and XLA's newer
# (slower to compile) CPU fusion emitters. Neither changes the floating-point semantics.
FAST_COMPILE = {
    "xla_backend_optimization_level": 0,
    "xla_llvm_disable_expensive_passes": True,
    "xla_cpu_use_fusion_emitters": False,
}


def default_float() -> jnp.dtype:
    """The dtype a Python float becomes now (float64 under the `x64` fixture)."""
    return jnp.dtype(jnp.result_type(float))


def as_points(points) -> Array:
    return jnp.asarray(np.asarray(points), dtype=default_float())


# ---------------------------------------------------------------------------------------
# Tiers. A check that is run over a cross product of settings (dimension x boundary x
# obstacle, method x dtype) runs in the default suite on a *covering* subset, in which every
# value of every setting occurs at least once, and in CI's slow suite on the rest of the
# product: each setting is exercised by the README's test command, every combination by CI.


def _covering(rows: list[tuple]) -> set[int]:
    """Indices of a small subset of `rows` in which every (position, value) pair occurs.

    Greedy: take the row that covers the most pairs not yet covered, preferring on ties
    the row whose values have been taken least (so that the subset mixes the settings
    rather than pairing one value of a name with all the others), then the first. Values
    are compared by `repr`, so unhashable settings (arrays, functions) work.
    """
    pairs = [{(i, repr(v)) for i, v in enumerate(row)} for row in rows]
    uncovered = set().union(*pairs)
    used: dict = {}
    keep: set[int] = set()

    def score(k):
        return (len(pairs[k] & uncovered), -sum(used.get(p, 0) for p in pairs[k]), -k)

    while uncovered:
        best = max((k for k in range(len(rows)) if k not in keep), key=score)
        keep.add(best)
        uncovered -= pairs[best]
        for p in pairs[best]:
            used[p] = used.get(p, 0) + 1
    return keep


def parametrize(argnames: str, argvalues, *, default=None, ids=None) -> pytest.MarkDecorator:
    """`pytest.mark.parametrize`, with the cases outside the default tier marked `slow`.

    **Arguments:**

    - `argnames`, `argvalues`, `ids`: as for `pytest.mark.parametrize` (a list of tuples
      for several names, of values for one).
    - `default`: the cases the default suite runs: a list of values (of tuples for several
      names). `None`: a covering subset, in which every value of every name occurs.
    """
    names = [n.strip() for n in argnames.split(",") if n.strip()]
    rows = [tuple(v) if len(names) > 1 else (v,) for v in argvalues]
    if default is None:
        keep = _covering(rows)
    else:
        wanted = [tuple(d) if len(names) > 1 else (d,) for d in default]
        keep = {i for i, row in enumerate(rows) if any(_same(row, w) for w in wanted)}
        if len(keep) != len(wanted):
            raise ValueError(f"parametrize: `default` {default!r} is not among the cases")
    params = [
        pytest.param(*row, marks=() if i in keep else pytest.mark.slow)
        for i, row in enumerate(rows)
    ]
    return pytest.mark.parametrize(argnames, params, ids=ids)


def product(**axes) -> pytest.MarkDecorator:
    """[`parametrize`][] over the product of `axes` (name=values), covering in the default tier.

    `@product(dim=[2, 3], kind=["a", "b", "c"])` runs three cases in the default suite
    (each dimension and each kind at least once) and the other three in the slow suite.
    """
    names = list(axes)
    rows = list(itertools.product(*axes.values()))
    return parametrize(",".join(names), rows if len(names) > 1 else [r[0] for r in rows])


def _same(row: tuple, wanted: tuple) -> bool:
    return len(row) == len(wanted) and all(repr(a) == repr(b) for a, b in zip(row, wanted))


# ---------------------------------------------------------------------------------------
# Evaluation. Tests compare fields with references at a handful of points; one small
# compiled program per field structure is cheaper than eager dispatch of every operation.


@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _values(field, points, t):
    return jax.vmap(lambda x: field(x, t))(points)


@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _jacobians(field, points, t):
    return jax.vmap(jax.jacfwd(lambda x: field(x, t)))(points)


def _batched(fn, field, points, t):
    points = as_points(points)
    flat = points.reshape(-1, 3)
    out = np.asarray(fn(field, flat, jnp.asarray(t, flat.dtype)))
    return out.reshape(*points.shape[:-1], *out.shape[1:])


def values(field: flowjax.AbstractField, points, t=0.0) -> np.ndarray:
    """`field(x, t)` at each of `points` (shape `(..., 3)`), as NumPy."""
    return _batched(_values, field, points, t)


def jacobians(field: flowjax.AbstractField, points, t=0.0) -> np.ndarray:
    """`jax.jacfwd` of `field` at each of `points` (shape `(..., 3)`), as NumPy."""
    return _batched(_jacobians, field, points, t)


# ---------------------------------------------------------------------------------------
# Divergence.


def jacobian_scale(field: flowjax.AbstractField, x: Array, t) -> Array:
    """The size of the Jacobian that round-off in `div v` should be measured against.

    `|J|_F`, except that for a superposition it is `sum_i |c_i| |J_i|_F` (which bounds
    `|J|_F`): where superposed terms nearly cancel, the round-off left in the trace is that
    of the terms, not of their small sum.
    """
    if isinstance(field, flowjax.Superposition):
        terms = zip(field.fields, field.weights)
        return sum(
            jnp.abs(jnp.asarray(w(t) if callable(w) else w)) * jacobian_scale(f, x, t)
            for f, w in terms
        )
    if isinstance(field, flowjax.RigidMotion) and isinstance(field.field, flowjax.Superposition):
        inner = field.field
        return sum(
            jnp.abs(jnp.asarray(w(t) if callable(w) else w))
            * jacobian_scale(eqx.tree_at(lambda m: m.field, field, f), x, t)
            for f, w in zip(inner.fields, inner.weights)
        )
    return _frobenius(jax.jacfwd(lambda y: field(y, t))(x))


def _frobenius(m: Array) -> Array:
    # Scaled, so that a Jacobian of 1e-27 (far out in a Gaussian's tail) does not
    # underflow to 0 when squared in float32.
    big = jnp.max(jnp.abs(m))
    safe = jnp.where(big > 0, big, 1.0)
    return big * jnp.linalg.norm(m / safe)


@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _relative_divergence(field, points, t):
    tiny = _TINY[jnp.dtype(points.dtype)]

    def one(x):
        div = jnp.trace(jax.jacfwd(lambda y: field(y, t))(x))
        return jnp.abs(div) / (jacobian_scale(field, x, t) + tiny)

    return jax.vmap(one)(points)


def relative_divergence(field: flowjax.AbstractField, points, t=0.0) -> np.ndarray:
    """`|tr J| / (scale + tiny)` at each of `points` (shape `(n, 3)`), `J` by `jax.jacfwd`.

    jit-compiled once per field structure (one XLA program is much cheaper than eager
    dispatch of every primitive operation).
    """
    points = jnp.asarray(points)
    return np.asarray(_relative_divergence(field, points, jnp.asarray(t, points.dtype)))


def assert_divergence_free(field, points, t=0.0, rtol=None) -> None:
    """Assert that `field` is divergence-free at `points` to round-off of their dtype."""
    points = jnp.asarray(points)
    if rtol is None:
        rtol = DIV_RTOL[jnp.dtype(points.dtype)]
    rel = relative_divergence(field, points, t)
    assert np.all(np.isfinite(rel)), rel
    worst = int(np.argmax(rel))
    assert rel[worst] <= rtol, (
        f"relative divergence {rel[worst]:.3g} > {rtol:.1g} at x={np.asarray(points[worst])}"
    )


# ---------------------------------------------------------------------------------------
# Gradients.


@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _grad_and_differences(field, points, t, cotangent, step):
    params, static = eqx.partition(field, eqx.is_inexact_array)
    flat, unravel = jax.flatten_util.ravel_pytree(params)

    def loss(flat):
        f = eqx.combine(unravel(flat), static)
        return jnp.sum(jax.vmap(lambda x: f(x, t))(points) * cotangent)

    value, grad = jax.value_and_grad(loss)(flat)
    h = step * jnp.maximum(1.0, jnp.abs(flat))
    # A parameter that is exactly zero is usually at the edge of its domain (a singular
    # primitive's `core_radius = 0`), so it is differenced forwards, to second order:
    # f'(0) ~ (-3 f(0) + 4 f(h) - f(2h)) / (2h). Nothing is evaluated below an edge,
    # where the field may (rightly) raise.
    edge = flat == 0
    steps = jnp.diag(h)
    below = jnp.where(edge[:, None], 2 * steps, -steps)
    # One batched evaluation of the loss (one copy of the field in the program).
    up, other = jnp.split(jax.vmap(loss)(jnp.concatenate([flat + steps, flat + below])), 2)
    fd = jnp.where(edge, 4 * up - other - 3 * value, up - other) / (2 * h)
    return value, grad, fd


def assert_grads_match_fd(
    field: flowjax.AbstractField,
    points,
    t=0.0,
    *,
    step: float = 1e-5,
    rtol: float = 1e-6,
    seed: int = 0,
) -> None:
    """Compare `jax.grad` w.r.t. every inexact-array leaf of `field` with central differences.

    The loss is a fixed random projection of the velocities at `points`. Every parameter
    is perturbed on its own (steps relative to its size). Needs float64: use the `x64`
    fixture and build the field inside the test.
    """
    points = jnp.asarray(points)
    leaves = jax.tree_util.tree_leaves(eqx.filter(field, eqx.is_inexact_array))
    assert leaves, "no trainable parameters"
    assert all(leaf.dtype == jnp.float64 for leaf in leaves), (
        "finite differences need float64 (use the x64 fixture)"
    )
    cotangent = jnp.asarray(np.random.default_rng(seed).normal(size=points.shape))
    value, grad, fd = _grad_and_differences(
        field, points, jnp.asarray(t, points.dtype), cotangent, step
    )
    grad, fd = np.asarray(grad), np.asarray(fd)
    assert np.all(np.isfinite(grad)), grad
    scale = max(float(np.max(np.abs(grad))), abs(float(value)), 1.0)
    np.testing.assert_allclose(grad, fd, rtol=rtol, atol=rtol * scale)


def central_difference_gradient(fn: Callable[[np.ndarray], float], x, step=1e-6) -> np.ndarray:
    """The gradient of a scalar function of a float64 vector by central differences."""
    x = np.asarray(x, dtype=np.float64)
    out = np.empty_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = step * max(1.0, abs(x[i]))
        out[i] = (fn(x + e) - fn(x - e)) / (2 * e[i])
    return out


# ---------------------------------------------------------------------------------------
# Trainable callables: time-varying parameters and the functions of a generalized uniform
# flow, as modules so their coefficients are leaves like any other parameter.


class Ramp(eqx.Module):
    """A parameter varying linearly in time: `start + rate * t`."""

    start: Array = eqx.field(converter=jnp.asarray)
    rate: Array = eqx.field(converter=jnp.asarray)

    def __call__(self, t):
        return self.start + self.rate * t


class Wave(eqx.Module):
    """A nonlinear function of two coordinates and time, `amp sin(ku u + kv v^2 + omega t)`."""

    amp: Array = eqx.field(converter=jnp.asarray)
    ku: Array = eqx.field(converter=jnp.asarray)
    kv: Array = eqx.field(converter=jnp.asarray)
    omega: Array = eqx.field(converter=jnp.asarray)

    def __call__(self, u, v, t):
        return self.amp * jnp.sin(self.ku * u + self.kv * v * v + self.omega * t)


# ---------------------------------------------------------------------------------------
# Scene structures. `build(rng)` returns the field and its clearance function; values are
# Python floats and lists of floats, so the fields are "built from Python floats".


def _floats(rng, lo, hi, n=3) -> list[float]:
    return [float(v) for v in rng.uniform(lo, hi, n)]


def _signed(rng, lo, hi) -> float:
    return float(rng.choice([-1.0, 1.0]) * rng.uniform(lo, hi))


def _direction(rng) -> list[float]:
    # A random direction of random length: primitives normalize it themselves.
    v = rng.normal(size=3)
    v = v / np.linalg.norm(v) * rng.uniform(0.5, 2.0)
    return [float(u) for u in v]


def _vector_param(rng, moving: bool, lo: float, hi: float):
    """A `(3,)` parameter and its value at time `t` (NumPy, for clearances)."""
    start = _floats(rng, lo, hi)
    if not moving:
        return start, lambda t: np.asarray(start)
    rate = _floats(rng, -0.5, 0.5)
    return Ramp(start, rate), lambda t: np.asarray(start) + np.asarray(rate) * t


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _distance_to_line(x, p, e) -> float:
    r = np.asarray(x) - p
    return float(np.linalg.norm(r - np.dot(r, e) * e))


def _inf(x, t) -> float:
    return math.inf


@dataclasses.dataclass(frozen=True)
class UniformNode:
    moving: bool = False

    def build(self, rng):
        velocity, _ = _vector_param(rng, self.moving, -2.0, 2.0)
        return flowjax.Uniform(velocity), _inf


@dataclasses.dataclass(frozen=True)
class GeneralizedUniformNode:
    which: tuple[bool, bool, bool] = (True, True, True)

    def build(self, rng):
        fns = [Wave(*_floats(rng, -1.5, 1.5, 4)) if used else None for used in self.which]
        field = flowjax.GeneralizedUniform(_floats(rng, -1.0, 1.0), *fns)
        return field, _inf


@dataclasses.dataclass(frozen=True)
class SourceNode:
    sink: bool = False
    cored: bool = False
    moving: bool = False

    def build(self, rng):
        position, p_at = _vector_param(rng, self.moving, -1.5, 1.5)
        strength = _signed(rng, 0.2, 2.0)
        cls = flowjax.Sink if self.sink else flowjax.Source
        if self.cored:
            a = float(rng.uniform(0.2, 0.6))
            field = cls(position, strength, core_radius=a)
        else:
            a = 0.0
            field = cls(position, strength)

        def clearance(x, t):
            # Inside a core the fluid is created, so div v != 0 there.
            return float(np.linalg.norm(np.asarray(x) - p_at(t))) - a

        return field, clearance


@dataclasses.dataclass(frozen=True)
class DipoleNode:
    moving: bool = False

    def build(self, rng):
        position, p_at = _vector_param(rng, self.moving, -1.5, 1.5)
        field = flowjax.Dipole(position, _floats(rng, -1.0, 1.0))
        return field, lambda x, t: float(np.linalg.norm(np.asarray(x) - p_at(t)))


@dataclasses.dataclass(frozen=True)
class VortexNode:
    core: str | None = None  # None: singular; else "rankine" or "lamb-oseen"
    moving: bool = False

    def build(self, rng):
        position, p_at = _vector_param(rng, self.moving, -1.5, 1.5)
        axis = _direction(rng)
        strength = _signed(rng, 0.2, 2.0)
        e = _unit(axis)
        if self.core is None:
            field = flowjax.LineVortex(position, axis, strength)

            def clearance(x, t):
                return _distance_to_line(x, p_at(t), e)

        else:
            a = float(rng.uniform(0.2, 0.6))
            field = flowjax.LineVortex(position, axis, strength, core_radius=a, core=self.core)
            if self.core == "rankine":

                def clearance(x, t):
                    # The velocity is continuous at the core boundary but its gradient
                    # jumps there.
                    return abs(_distance_to_line(x, p_at(t), e) - a)

            else:
                clearance = _inf
        return field, clearance


@dataclasses.dataclass(frozen=True)
class DirectedNode:
    profile: str = "smooth"
    moving: bool = False

    def build(self, rng):
        position, p_at = _vector_param(rng, self.moving, -1.5, 1.5)
        direction = _direction(rng)
        a, b = (float(v) for v in rng.uniform(0.3, 1.5, 2))
        c = _signed(rng, 0.2, 2.0)
        field = flowjax.DirectedFlow(position, direction, a, b, c, profile=self.profile)
        if self.profile == "smooth":
            return field, _inf
        e = _unit(direction)
        return field, lambda x, t: _distance_to_line(x, p_at(t), e)


@dataclasses.dataclass(frozen=True)
class RigidNode:
    child: object
    moving: bool = False

    def build(self, rng):
        inner, inner_clearance = self.child.build(rng)
        translation, translation_at = _vector_param(rng, self.moving, -1.0, 1.0)
        axis = _direction(rng)
        angle0 = float(rng.uniform(-math.pi, math.pi))
        if self.moving:
            rate = float(rng.uniform(-1.0, 1.0))
            angle = Ramp(angle0, rate)

            def angle_at(t):
                return angle0 + rate * t

        else:
            angle = angle0

            def angle_at(t):
                return angle0

        center = _floats(rng, -1.0, 1.0)
        field = flowjax.RigidMotion(inner, translation, axis, angle, center)
        e, c = _unit(axis), np.asarray(center)

        def clearance(x, t):
            # The moved field at `x` is the original at `R^T (x - c - T) + c`.
            from scipy.spatial.transform import Rotation

            rot = Rotation.from_rotvec(e * angle_at(t)).as_matrix()
            local = rot.T @ (np.asarray(x) - c - translation_at(t)) + c
            return inner_clearance(local, t)

        return field, clearance


@dataclasses.dataclass(frozen=True)
class SumNode:
    children: tuple
    timed_weights: tuple[bool, ...]
    algebra: bool = False  # build with `w * f + ...` rather than `Superposition(...)`

    def build(self, rng):
        fields, clearances = zip(*(child.build(rng) for child in self.children))
        weights = [
            Ramp(_signed(rng, 0.2, 2.0), float(rng.uniform(-1.0, 1.0)))
            if timed
            else _signed(rng, 0.2, 2.0)
            for timed in self.timed_weights
        ]
        if self.algebra:
            field = sum(w * f for w, f in zip(weights, fields))
        else:
            field = flowjax.Superposition(fields, weights)
        return field, lambda x, t: min(c(x, t) for c in clearances)


@dataclasses.dataclass(frozen=True)
class Scene:
    """A scene structure and the seed of its values."""

    structure: object
    seed: int = 0

    def build(self) -> tuple[flowjax.AbstractField, Clearance]:
        return self.structure.build(np.random.default_rng(self.seed))


def safe_points(
    clearance: Clearance,
    t: float = 0.0,
    n: int = 8,
    *,
    seed: int = 0,
    margin: float = 0.25,
    box: float = 2.0,
) -> np.ndarray:
    """`n` random points in `[-box, box]^3` at least `margin` from the scene's bad set."""
    rng = np.random.default_rng(seed)
    found = []
    for _ in range(200 * n):
        x = rng.uniform(-box, box, 3)
        if clearance(x, t) > margin:
            found.append(x)
            if len(found) == n:
                return np.stack(found)
    raise AssertionError("could not find points clear of the scene's singularities")


# One structure per primitive and variant, for tests that must cover every one of them.
PRIMITIVES = {
    "uniform-moving": UniformNode(moving=True),
    "generalized-uniform": GeneralizedUniformNode((True, False, True)),
    "source": SourceNode(),
    "source-cored-moving": SourceNode(cored=True, moving=True),
    "sink-cored": SourceNode(sink=True, cored=True),
    "dipole-moving": DipoleNode(moving=True),
    "vortex": VortexNode(),
    "vortex-rankine": VortexNode("rankine"),
    "vortex-lamb-oseen-moving": VortexNode("lamb-oseen", moving=True),
    "directed-smooth": DirectedNode("smooth"),
    "directed-gates-moving": DirectedNode("gates", moving=True),
    "rigid-directed-gates-moving": RigidNode(DirectedNode("gates"), moving=True),
}

# A few compound scenes, likewise.
COMPOUNDS = {
    "sum": SumNode((SourceNode(), VortexNode("lamb-oseen"), UniformNode()), (False, True, False)),
    "algebra": SumNode(
        (DipoleNode(), RigidNode(DirectedNode("smooth")), SourceNode(sink=True, cored=True)),
        (True, False, False),
        algebra=True,
    ),
    "rigid-sum": RigidNode(
        SumNode((VortexNode(), DirectedNode("gates")), (False, True)), moving=True
    ),
}


# ---------------------------------------------------------------------------------------
# Hypothesis strategies over structures.


def primitive_structures() -> st.SearchStrategy:
    moving = st.booleans()
    return st.one_of(
        st.builds(UniformNode, moving),
        st.builds(GeneralizedUniformNode, st.tuples(st.booleans(), st.booleans(), st.booleans())),
        st.builds(SourceNode, st.booleans(), st.booleans(), moving),
        st.builds(DipoleNode, moving),
        st.builds(VortexNode, st.sampled_from([None, "rankine", "lamb-oseen"]), moving),
        st.builds(DirectedNode, st.sampled_from(["smooth", "gates"]), moving),
    )


def leaf_structures() -> st.SearchStrategy:
    return st.one_of(
        primitive_structures(), st.builds(RigidNode, primitive_structures(), st.booleans())
    )


@st.composite
def sum_structures(draw) -> SumNode:
    children = tuple(draw(st.lists(leaf_structures(), min_size=2, max_size=3)))
    timed = tuple(draw(st.lists(st.booleans(), min_size=len(children), max_size=len(children))))
    return SumNode(children, timed, draw(st.booleans()))


def scene_structures() -> st.SearchStrategy:
    return st.one_of(
        leaf_structures(), sum_structures(), st.builds(RigidNode, sum_structures(), st.booleans())
    )


def scenes() -> st.SearchStrategy:
    """Random scenes: every primitive, rigid motions and superpositions of them."""
    return st.builds(Scene, scene_structures(), st.integers(0, 2**31 - 1))


def moving_turbulence(key, capacity: int, sphere_radius: float, rate: float):
    """Five frames of moving, growing vortices from a sphere, carried by a uniform stream
    (the states of a [`flowjax.TurbulentFlow`][] whose vortices move between frames)."""
    source = flowjax.TurbulentSource(
        flowjax.Sphere(center=[0.0, 0.0, 0.0], radius=sphere_radius),
        rate=rate,
        lifetime=flowjax.UniformRange(0.3, 0.8),
        radius=flowjax.UniformRange(0.05, 0.15),
        strength=flowjax.UniformRange(-3.0, 3.0),
        growth=1.5,
    )
    mean = flowjax.Uniform([0.5, 0.2, 0.0])
    return flowjax.simulate_turbulence(source, mean, key, 0.0, 0.05, 5, capacity=capacity)
