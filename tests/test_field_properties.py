"""Properties every field must have: divergence-free, correct gradients, one trace per structure."""

import equinox as eqx
import hypothesis.strategies as st
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

import flowjax

from .helpers import (
    COMPOUNDS,
    FAST_COMPILE,
    PRIMITIVES,
    Scene,
    as_points,
    assert_divergence_free,
    assert_grads_match_fd,
    default_float,
    safe_points,
    scene_structures,
    scenes,
)

# Time-varying parameters have moved away from their t = 0 values by then.
T = 0.7
ALL_SCENES = {**PRIMITIVES, **COMPOUNDS}
# Every example of a random scene compiles a new program (about a second on a small CPU),
# so the heaviest property tests run half the profile's examples; every primitive is also
# covered deterministically by the `_each_primitive` tests.
HALF = settings(max_examples=max(5, settings.default.max_examples // 2))


@pytest.fixture(params=["float32", "float64"])
def precision(request):
    """Run a test once in float32 and once in float64 (via the `x64` fixture)."""
    if request.param == "float64":
        request.getfixturevalue("x64")
    return jnp.dtype(request.param)


def _check_divergence(scene: Scene, dtype) -> None:
    assert default_float() == dtype
    field, clearance = scene.build()
    points = as_points(safe_points(clearance, T, 8, seed=scene.seed))
    assert eqx.filter_eval_shape(field, points[0], T).dtype == dtype
    assert_divergence_free(field, points, T)


@pytest.mark.parametrize("name", ALL_SCENES)
def test_divergence_free_each_primitive(name):
    # float32, where round-off is largest; the random scenes below run in both precisions.
    for seed in range(3):
        _check_divergence(Scene(ALL_SCENES[name], seed), jnp.dtype("float32"))


@HALF
@given(scene=scenes())
def test_divergence_free_random_scenes(scene, precision):
    _check_divergence(scene, precision)


def _check_grads(scene: Scene) -> None:
    field, clearance = scene.build()
    points = as_points(safe_points(clearance, T, 4, seed=scene.seed))
    assert_grads_match_fd(field, points, T, seed=scene.seed)


@pytest.mark.parametrize("name", ALL_SCENES)
def test_grads_match_finite_differences_each_primitive(name, x64):
    for seed in range(2):
        _check_grads(Scene(ALL_SCENES[name], seed))


@HALF
@given(scene=scenes())
def test_grads_match_finite_differences_random_scenes(scene, x64):
    _check_grads(scene)


@given(structure=scene_structures(), seeds=st.tuples(st.integers(0, 999), st.integers(0, 999)))
def test_new_values_do_not_retrace(structure, seeds):
    @eqx.filter_jit(compiler_options=FAST_COMPILE)
    @eqx.debug.assert_max_traces(max_traces=1)
    def evaluate(field, x, t):
        return field(x, t)

    first, _ = Scene(structure, seeds[0]).build()
    second, _ = Scene(structure, seeds[1] + 1000).build()
    # Both are built from (different) Python floats; only the values differ. (The time
    # is an array: `filter_jit` treats a Python float argument as static, by design.)
    evaluate(first, jnp.array([0.1, 0.2, 0.3]), jnp.asarray(0.0))
    evaluate(second, jnp.array([-0.4, 0.5, 1.3]), jnp.asarray(T))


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


@pytest.mark.parametrize("chunk_size", [3, 65536])
@pytest.mark.parametrize("name", ["sum", "rigid-sum"])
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

    x = jnp.array([1.0, 0.5, 0.2])
    for value in [2, 2.5, np.float32(3.0), np.float64(0.5), jnp.array(1.5), np.array(-1.0)]:
        evaluate(make(value), x)
