"""Properties every field must have: divergence-free, correct gradients, one trace per structure."""

import equinox as eqx
import hypothesis.strategies as st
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
    assert_divergence_free,
    assert_grads_match_fd,
    default_float,
    parametrize,
    product,
    safe_points,
    scenes,
)

# Time-varying parameters have moved away from their t = 0 values by then.
T = 0.7
ALL_SCENES = {**PRIMITIVES, **COMPOUNDS}
# Each compound scene's terms are primitives checked on their own, so a compound checks the
# machinery that sums and moves them. The default suite runs every primitive and one compound
# per property, each compound in one of them (the operator-built sum for the divergence, the
# moving rigid motion of a sum for the gradients), and the random scenes below, which are
# mostly compounds; the slow suite runs the other compounds.
DIVERGENCE_SCENES = parametrize("name", list(ALL_SCENES), default=[*PRIMITIVES, "algebra"])
GRADIENT_SCENES = parametrize("name", list(ALL_SCENES), default=[*PRIMITIVES, "rigid-sum"])
# Every example of a random scene compiles new programs (about a second on a small CPU),
# and every primitive and a few compounds are covered deterministically by the
# `_each_primitive` tests. So the default suite runs a few random scenes of each property,
# and CI's slow suite the rest: together at least half the profile's examples, as before.
FEW = settings(max_examples=max(2, settings.default.max_examples // 5))
HALF = settings(max_examples=max(5, settings.default.max_examples // 2))
REST = settings(max_examples=max(3, HALF.max_examples - FEW.max_examples))


@pytest.fixture(params=["float32", "float64"])
def precision(request):
    """Run a test once in float32 and once in float64 (via the `x64` fixture)."""
    if request.param == "float64":
        request.getfixturevalue("x64")
    return jnp.dtype(request.param)


def _check_divergence(scene: Scene, dtype, check_dtype: bool = True) -> None:
    assert default_float() == dtype
    field, clearance = scene.build()
    points = as_points(safe_points(clearance, T, 8, seed=scene.seed))
    if check_dtype:
        assert eqx.filter_eval_shape(field, points[0], T).dtype == dtype
    assert_divergence_free(field, points, T)


@DIVERGENCE_SCENES
def test_divergence_free_each_primitive(name):
    # float32, where round-off is largest; the random scenes below run in both precisions.
    # (The seeds change values only, so the dtype is that of the first.)
    for seed in range(3):
        _check_divergence(Scene(ALL_SCENES[name], seed), jnp.dtype("float32"), seed == 0)


def _check_divergence_and_no_retrace(scene: Scene, other_seed: int, dtype) -> None:
    """Divergence-free with the scene's values and with other values of its structure, and
    the second is the first's compiled program: new values do not retrace. (Both fields
    are built from different Python floats; the time is an array.)"""
    _check_divergence(scene, dtype)
    programs = helpers._relative_divergence._cached._cache_size()
    _check_divergence(Scene(scene.structure, other_seed), dtype, check_dtype=False)
    assert helpers._relative_divergence._cached._cache_size() == programs, "retraced"


@FEW
@given(scene=scenes(), other_seed=st.integers(0, 2**31 - 1))
def test_divergence_free_random_scenes(scene, other_seed, x64):
    # float64 here; in float32 (as every primitive above) and more scenes in the slow suite.
    _check_divergence_and_no_retrace(scene, other_seed, jnp.dtype("float64"))


@pytest.mark.slow
@HALF
@given(scene=scenes(), other_seed=st.integers(0, 2**31 - 1))
def test_divergence_free_more_random_scenes(scene, other_seed, precision):
    _check_divergence_and_no_retrace(scene, other_seed, precision)


def _check_grads(scene: Scene) -> None:
    field, clearance = scene.build()
    points = as_points(safe_points(clearance, T, 4, seed=scene.seed))
    assert_grads_match_fd(field, points, T, seed=scene.seed)


@GRADIENT_SCENES
def test_grads_match_finite_differences_each_primitive(name, x64):
    for seed in range(2):
        _check_grads(Scene(ALL_SCENES[name], seed))


@FEW
@given(scene=scenes())
def test_grads_match_finite_differences_random_scenes(scene, x64):
    _check_grads(scene)


@pytest.mark.slow
@REST
@given(scene=scenes())
def test_grads_match_finite_differences_more_random_scenes(scene, x64):
    _check_grads(scene)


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


@product(name=["sum", "rigid-sum"], chunk_size=[3, 65536])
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
