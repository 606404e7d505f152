"""Properties every field must have: divergence-free, correct gradients, one trace per structure."""

import equinox as eqx
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

import flowjax

from . import helpers
from .helpers import (
    COMPOUNDS,
    PRIMITIVES,
    Scene,
    as_points,
    default_float,
    parametrize,
    safe_points,
    scenes,
)

# Time-varying parameters have moved away from their t = 0 values by then.
T = 0.7
ALL_SCENES = {**PRIMITIVES, **COMPOUNDS}
# Each compound scene's terms are primitives checked on their own, so a compound checks the
# machinery that sums and moves them. The default suite checks the divergence of every
# primitive and one compound (the operator-built sum), and the gradients of every class of
# primitive once, in its variant with the most parameters (cores, moving positions, the
# gates profile, the generalized flow's functions), and of the moving rigid motion of a sum
# (of a singular vortex and a gates flow); the random scenes below, mostly compounds, check
# both. The slow suite runs the other compounds and the other variants' gradients.
DIVERGENCE_GROUPS = {
    "primitives": [*PRIMITIVES, "algebra"],
    "compounds": ["sum", "rigid-sum"],
}
GRADIENT_GROUPS = {
    "primitives": [
        "uniform-moving",
        "generalized-uniform",
        "source-cored-moving",
        "dipole-moving",
        "vortex-lamb-oseen-moving",
        "directed-gates-moving",
        "rigid-sum",
    ],
    "variants": [
        "source",
        "sink-cored",
        "vortex",
        "vortex-rankine",
        "directed-smooth",
        "rigid-directed-gates-moving",
    ],
    "compounds": ["sum", "algebra"],
}
assert {n for g in GRADIENT_GROUPS.values() for n in g} == set(ALL_SCENES)
# Every example of a random scene compiles a new program (a few seconds on a small CPU),
# and every primitive and a few compounds are covered deterministically by the
# `_each_primitive` tests. So the default suite runs a couple of random scenes, each
# checking both properties, and CI's slow suite the rest: together at least half the
# profile's examples, as before.
FEW = settings(max_examples=2)
HALF = settings(max_examples=max(5, settings.default.max_examples // 2))
REST = settings(max_examples=max(3, HALF.max_examples - FEW.max_examples))


@pytest.fixture(params=["float32", "float64"])
def precision(request):
    """Run a test once in float32 and once in float64 (via the `x64` fixture)."""
    if request.param == "float64":
        request.getfixturevalue("x64")
    return jnp.dtype(request.param)


# The checks of many fields are compiled as one program (a list of the fields is one
# pytree): a program per field would pay XLA's fixed cost per program a dozen times over,
# for programs that run once or twice.


def _relative_divergence(field, points, t):
    """`|tr J| / scale` at `points`, as `helpers.relative_divergence` (whose Jacobian scale
    is recomputed by a second `jacfwd`): here a single field's scale is the `|J|_F` of the
    Jacobian already taken, and a superposition's is `helpers.jacobian_scale`'s."""
    tiny = helpers._TINY[jnp.dtype(points.dtype)]
    compound = isinstance(field, flowjax.Superposition) or (
        isinstance(field, flowjax.RigidMotion) and isinstance(field.field, flowjax.Superposition)
    )

    def one(x):
        jac = jax.jacfwd(lambda y: field(y, t))(x)
        scale = helpers.jacobian_scale(field, x, t) if compound else helpers._frobenius(jac)
        return jnp.abs(jnp.trace(jac)) / (scale + tiny)

    return jax.vmap(one)(points)


@eqx.filter_jit(compiler_options=helpers.FAST_COMPILE)
def _divergences(fields, points, t):
    return [_relative_divergence(f, p, t) for f, p in zip(fields, points)]


# `helpers.assert_grads_match_fd`'s program, unjitted, to be inlined into the programs here.
_grad_and_differences = helpers._grad_and_differences.__wrapped__


@eqx.filter_jit(compiler_options=helpers.FAST_COMPILE)
def _grads(fields, points, t, cotangents):
    return [_grad_and_differences(f, p, t, c, 1e-5) for f, p, c in zip(fields, points, cotangents)]


@eqx.filter_jit(compiler_options=helpers.FAST_COMPILE)
def _divergence_and_grads(field, points, t, cotangent):
    return _relative_divergence(field, points, t), _grad_and_differences(
        field, points, t, cotangent, 1e-5
    )


def _assert_divergence_free(rel, points, label) -> None:
    """As `helpers.assert_divergence_free`, on relative divergences already computed.

    Also checks the field's dtype: `rel` has that of its Jacobian, which is the field's
    (a field of another precision than its points would give another), read off the
    program already run instead of tracing each field once more.
    """
    assert rel.dtype == points.dtype == default_float(), (label, rel.dtype)
    rtol = helpers.DIV_RTOL[jnp.dtype(points.dtype)]
    rel = np.asarray(rel)
    assert np.all(np.isfinite(rel)), (label, rel)
    worst = int(np.argmax(rel))
    assert rel[worst] <= rtol, (
        f"{label}: relative divergence {rel[worst]:.3g} > {rtol:.1g} "
        f"at x={np.asarray(points[worst])}"
    )


def _assert_grads_match_fd(field, out, label, rtol=1e-6) -> None:
    """As `helpers.assert_grads_match_fd`, on a gradient and differences already computed."""
    leaves = jax.tree_util.tree_leaves(eqx.filter(field, eqx.is_inexact_array))
    assert leaves, f"{label}: no trainable parameters"
    assert all(leaf.dtype == jnp.float64 for leaf in leaves), label
    value, grad, fd = (np.asarray(a) for a in out)
    assert np.all(np.isfinite(grad)), (label, grad)
    scale = max(float(np.max(np.abs(grad))), abs(float(value)), 1.0)
    np.testing.assert_allclose(grad, fd, rtol=rtol, atol=rtol * scale, err_msg=label)


def _divergence_inputs(scene: Scene, dtype):
    assert default_float() == dtype
    field, clearance = scene.build()
    points = as_points(safe_points(clearance, T, 8, seed=scene.seed))
    return field, points


@parametrize("group", list(DIVERGENCE_GROUPS), default=["primitives"])
def test_divergence_free_each_primitive(group):
    # float32, where round-off is largest; the random scenes below run in both precisions.
    # (The seeds change values only: the three seeds run one compiled program.)
    names = DIVERGENCE_GROUPS[group]
    t = jnp.asarray(T, jnp.float32)
    for seed in range(3):
        built = [
            _divergence_inputs(Scene(ALL_SCENES[n], seed), jnp.dtype("float32")) for n in names
        ]
        fields, points = zip(*built)
        for name, rel, pts in zip(names, _divergences(list(fields), list(points), t), points):
            _assert_divergence_free(rel, pts, f"{name}, seed {seed}")


def _check_divergence_and_no_retrace(scene: Scene, other_seed: int, dtype) -> None:
    """Divergence-free with the scene's values and with other values of its structure, and
    the second is the first's compiled program: new values do not retrace. (Both fields
    are built from different Python floats; the time is an array.)"""
    field, points = _divergence_inputs(scene, dtype)
    t = jnp.asarray(T, dtype)
    _assert_divergence_free(_divergences([field], [points], t)[0], points, "scene")
    programs = _divergences._cached._cache_size()
    field, points = _divergence_inputs(Scene(scene.structure, other_seed), dtype)
    _assert_divergence_free(_divergences([field], [points], t)[0], points, "other values")
    assert _divergences._cached._cache_size() == programs, "retraced"


def _grad_inputs(scene: Scene):
    field, clearance = scene.build()
    points = as_points(safe_points(clearance, T, 4, seed=scene.seed))
    # The loss is a fixed random projection of the velocities at the points.
    cotangent = jax.device_put(np.random.default_rng(scene.seed).normal(size=points.shape))
    return field, points, cotangent


@FEW
@given(scene=scenes(), other_seed=st.integers(0, 2**31 - 1))
def test_divergence_free_and_grads_random_scenes(scene, other_seed, x64):
    # float64, as the gradients need, in one program per scene for both properties, which
    # the scene's other values must not retrace; in float32 (as every primitive above) and
    # more scenes of each property in the slow suite.
    programs = None
    for seed in (scene.seed, other_seed):
        field, points = _divergence_inputs(Scene(scene.structure, seed), jnp.dtype("float64"))
        # The loss of the gradients is a fixed random projection of the velocities.
        cotangent = jax.device_put(np.random.default_rng(seed).normal(size=points.shape))
        rel, grads = _divergence_and_grads(field, points, jnp.asarray(T, points.dtype), cotangent)
        _assert_divergence_free(rel, points, f"seed {seed}")
        _assert_grads_match_fd(field, grads, f"seed {seed}")
        if programs is None:
            programs = _divergence_and_grads._cached._cache_size()
    assert _divergence_and_grads._cached._cache_size() == programs, "retraced"


@pytest.mark.slow
@HALF
@given(scene=scenes(), other_seed=st.integers(0, 2**31 - 1))
def test_divergence_free_more_random_scenes(scene, other_seed, precision):
    _check_divergence_and_no_retrace(scene, other_seed, precision)


# Slow: every primitive's gradient against finite differences; the default suite checks
# the gradients of random scenes of them (test_divergence_free_and_grads_random_scenes).
@parametrize("group", list(GRADIENT_GROUPS), default=[])
def test_grads_match_finite_differences_each_primitive(group, x64):
    names = GRADIENT_GROUPS[group]
    t = jnp.asarray(T, jnp.float64)
    for seed in range(2):
        fields, points, cotangents = zip(*(_grad_inputs(Scene(ALL_SCENES[n], seed)) for n in names))
        outs = _grads(list(fields), list(points), t, list(cotangents))
        for name, field, out in zip(names, fields, outs):
            _assert_grads_match_fd(field, out, f"{name}, seed {seed}")


@pytest.mark.slow
@REST
@given(scene=scenes())
def test_grads_match_finite_differences_more_random_scenes(scene, x64):
    field, points, cotangent = _grad_inputs(scene)
    outs = _grads([field], [points], jnp.asarray(T, points.dtype), [cotangent])
    _assert_grads_match_fd(field, outs[0], "scene")


class _TraceCounter:
    """Counts how often a field is traced; hashable by identity, so usable as static."""

    def __init__(self):
        self.count = 0


class _Counted(flowjax.AbstractField):
    field: flowjax.AbstractField
    counter: _TraceCounter = eqx.field(static=True)

    def __call__(self, x, t=0.0):
        self.counter.count += 1  # runs at trace time only
        return self.field(x, t)


# The scene's values are what must not retrace, whichever path `sample` takes: the moving
# rigid motion of a sum and the plain sum, through the chunked path (three points a chunk)
# and the single-chunk one. Slow: that new values do not retrace is checked by default for a
# twenty-primitive scene (test_recompile.py), spline flows and lattices, and both paths are
# sampled by default in `test_algebra_and_errors.py`.
@parametrize(
    "name, chunk_size",
    [("sum", 3), ("sum", 65536), ("rigid-sum", 3), ("rigid-sum", 65536)],
    default=[],
)
def test_sample_does_not_retrace_on_new_values(name, chunk_size):
    counter = _TraceCounter()
    rng = np.random.default_rng(0)
    points = [rng.uniform(-2, 2, (7, 3)) for _ in range(3)]
    first, _ = Scene(ALL_SCENES[name], 0).build()
    flowjax.sample(_Counted(first, counter), points[0], 0.0, chunk_size=chunk_size)
    traced = counter.count
    assert traced >= 1
    for seed, (pts, t) in enumerate(zip(points[1:], [0.3, T]), start=1):
        field, _ = Scene(ALL_SCENES[name], seed).build()
        flowjax.sample(_Counted(field, counter), pts, t, chunk_size=chunk_size)
    assert counter.count == traced


@pytest.mark.parametrize(
    "make",
    [
        lambda s: flowjax.Source([0.0, 0.0, 0.0], s),
        lambda s: s * flowjax.Uniform([1.0, 0.0, 0.0]),
        lambda s: flowjax.rotate(flowjax.Uniform([1.0, 0.0, 0.0]), [0.0, 0.0, 1.0], s),
    ],
    ids=["source-strength", "scaled-weight", "rotate-angle"],
)
def test_ints_floats_and_arrays_share_a_trace(make):
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def evaluate(field, x):
        return field(x, 0.0)

    # Traced and lowered, not compiled: a second trace is what would fail.
    x = jnp.array([1.0, 0.5, 0.2])
    for value in [2, 2.5, np.float32(3.0), np.float64(0.5), jnp.array(1.5), np.array(-1.0)]:
        evaluate.lower(make(value), x)
