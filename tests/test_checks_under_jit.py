"""Value checks still fire, naming the parameter, when the checks run once per `prepare()`.

`prepare` validates the constant parameters of a whole field in one branch at the entry
points (`advect`, `sample`, ...); time-varying parameters are still checked at every
evaluation. These cases pass bad values *through* a jitted `advect`, so nothing is caught
at construction time.

The checks are runtime branches of the compiled program, not part of its structure, so
most cases put their bad value into one and the same scene (a superposition holding one
of every kind of parameter, constant and time-varying): its `advect` is compiled once and
each case runs it with other values, which is also what a user's fit does.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import Array

import flowjax

from .helpers import parametrize

# The particles every case advects, as NumPy: `jnp` arithmetic here would compile its
# programs when this file is collected, in every test worker.
X = np.zeros((4, 3), np.float32) + np.array([0.5, 0.3, 0.1], np.float32)


def _good():
    return flowjax.LineVortex([0.0, 0, 0], [0.0, 0, 1], 0.3, 0.2)


@eqx.filter_jit
def _advect(field):
    # One Euler step per frame: the checks are in the field's evaluation (and in the one
    # `prepare` branch at the entry), not in the integrator, and the third step evaluates
    # the field at t = 0.06, after the time-varying values below turn NaN.
    return flowjax.advect(field, X, 0.0, 0.03, 3, "euler", checkpoint=False)


class NanAfter(eqx.Module):
    """A time-varying value, 1 until `t0` and NaN after: `t0` is a leaf, so moving it does
    not recompile (a lambda per case would)."""

    t0: Array = eqx.field(converter=lambda v: jnp.asarray(v, jnp.float32))

    def __call__(self, t):
        return jnp.where(t > self.t0, jnp.nan, 1.0)


def _spline(seed=1):
    points = np.random.default_rng(seed).uniform(-1, 1, (5, 3))
    return flowjax.BSpline(jnp.asarray(points, jnp.float32))


@functools.cache
def _scene():
    # Every parameter below is valid; each case makes one of them bad. Built once, when
    # the first case runs (not when this file is collected).
    return flowjax.Superposition(
        [
            flowjax.Source([1.0, 0, 0], 0.1),
            flowjax.Source([0.0, 1.0, 0], NanAfter(np.inf)),
            _good(),
            flowjax.DirectedFlow([0.0, 0, 0], [0.0, 1, 0], a=1.0),
            flowjax.RigidMotion(flowjax.Sink([1.0, 0, 0], 0.2), axis=[0.0, 0, 1], angle=0.1),
            # Two splines, as the original case had: a superposition evaluating many
            # points merges them into one sum over all their nodes, whose checks must
            # still name the spline.
            flowjax.SplineFlow(_spline(1)),
            flowjax.SplineFlow(_spline(2)),
        ],
        [NanAfter(np.inf), 1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
    )


def _bad_scene(where, value):
    """`advect` of the scene with the leaf at `where` set to `value`."""
    return lambda: _advect(eqx.tree_at(where, _scene(), jax.device_put(np.float32(value))))


CASES = {
    "source strength": (
        _bad_scene(lambda s: s.fields[0].strength, np.nan),
        ["Source", "`strength`"],
    ),
    # A bare primitive is prepared at the entry point as a superposition's terms are.
    "vortex core radius": (
        lambda: _advect(
            eqx.tree_at(lambda f: f.core_radius, _good(), jax.device_put(np.float32(-1.0)))
        ),
        ["LineVortex", "`core_radius`"],
    ),
    "vortex axis": (
        lambda: _advect(flowjax.LineVortex([0.0, 0, 0], [0.0, 0, 0], 0.3)),
        ["LineVortex", "`axis` must be nonzero"],
    ),
    "vortex axis in a sum": (
        _bad_scene(lambda s: s.fields[2].axis, [0.0, 0.0, 0.0]),
        ["LineVortex", "`axis` must be nonzero"],
    ),
    "weight": (_bad_scene(lambda s: s.weights[2], np.nan), ["`weights[2]`"]),
    "directed a": (_bad_scene(lambda s: s.fields[3].a, -1.0), ["DirectedFlow", "`a`"]),
    "time-varying strength": (
        _bad_scene(lambda s: s.fields[1].strength.t0, 0.05),
        ["Source", "`strength`"],
    ),
    "time-varying weight": (_bad_scene(lambda s: s.weights[0].t0, 0.05), ["`weights[0]`"]),
    "sample dipole": (
        lambda: flowjax.sample(flowjax.Dipole([0.0, 0, 0], [0.0, float("inf"), 0]), X),
        ["Dipole", "`moment`"],
    ),
    "adaptive uniform": (
        lambda: flowjax.advect(
            flowjax.Uniform([0.0, float("nan"), 0]), X, 0.0, 0.1, 2, method="adaptive"
        ),
        ["Uniform", "`velocity`"],
    ),
    "inside rigid motion": (
        _bad_scene(lambda s: s.fields[4].field.strength, np.nan),
        ["Sink", "`strength`"],
    ),
    "direct call": (
        lambda: flowjax.Source([1.0, 0, 0], float("nan"))(np.zeros(3, np.float32)),
        ["Source", "`strength`"],
    ),
    "spline radius": (
        _bad_scene(lambda s: s.fields[6].radius, -1.0),
        ["SplineFlow", "`radius` must be positive"],
    ),
    "spline strength": (
        _bad_scene(lambda s: s.fields[6].strength, np.nan),
        ["SplineFlow", "`strength`"],
    ),
}


def test_the_scene_is_valid():
    # Otherwise every case below would pass for the wrong reason.
    assert np.all(np.isfinite(np.asarray(_advect(_scene()))))


# The adaptive solve is the one case in the slow suite: tracing diffrax's adaptive solve
# takes seconds, and it validates the field with the same `prepare` branch as the fixed
# steps of every other case (test_advect.py's test_adaptive_matches_exact runs that solve
# in the default suite).
@parametrize("case", list(CASES), default=[c for c in CASES if c != "adaptive uniform"])
def test_bad_value_is_named(case):
    run, words = CASES[case]
    with pytest.raises(Exception) as info:
        jax.block_until_ready(run())
    message = str(info.value)
    for word in words:
        assert word in message, (case, message)


@pytest.mark.slow
def test_prepared_evaluation_equals_plain_calls():
    from flowjax._field._base import prepare

    field = flowjax.Superposition(
        [
            flowjax.Source([1.0, 0, 0], 0.1, core_radius=0.2),
            _good(),
            flowjax.DirectedFlow([0.0, 0, 0], [0.0, 1, 0]),
        ]
    )
    # Each side compiled as one program: run eagerly, every operation of the fields'
    # evaluation compiled a program of its own (some 270 of them).
    plain = eqx.filter_jit(lambda f: jax.vmap(lambda p: f(p, 0.0))(X))
    np.testing.assert_array_equal(np.asarray(flowjax.sample(field, X)), np.asarray(plain(field)))
    two = flowjax.SplineFlow(_spline()) + 0.5 * flowjax.SplineFlow(_spline(), radius=0.3)
    batched = eqx.filter_jit(lambda f: prepare(f).evaluate_many(X))(two)
    np.testing.assert_allclose(batched, plain(two), rtol=1e-5, atol=1e-6)


def test_tracing_checks_asks_about_each_file_once(monkeypatch):
    """Each traced check records the user's frames for its message, and JAX's test of
    whether a frame is its own (~40 path comparisons, with `stat`s) is asked once per
    file, not once per frame per check: a field with several checks traces in
    milliseconds at a notebook's stack depth, with the same frames kept."""
    import jax._src.traceback_util as traceback_util  # the test JAX answers

    original_frame_test = traceback_util.include_frame
    asked: list[str] = []
    original = traceback_util.include_filename
    monkeypatch.setattr(
        traceback_util, "include_filename", lambda f: asked.append(f) or original(f)
    )
    checks: list[str] = []
    error_if = eqx.error_if
    monkeypatch.setattr(eqx, "error_if", lambda x, p, m: checks.append(m) or error_if(x, p, m))
    # Frames from a file no earlier test has traced from: it must be asked about once.
    name = "<flowjax test: the caller's own file>"
    source = "def run(f, x):\n    return jax.jit(f).trace(x)\n"
    scope = {"jax": jax}
    exec(compile(source, name, "exec"), scope)
    curve = flowjax.BSpline(np.array([[0.0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 1, 1]], np.float32))
    field = flowjax.SplineFlow(curve, strength=1.0, radius=0.5) + flowjax.SplineFlow(
        curve, strength=2.0, radius=0.3
    )
    scope["run"](lambda x: flowjax.sample(field, x), X)
    assert len(checks) >= 2, checks
    assert asked.count(name) == 1, asked.count(name)
    assert len(asked) == len(set(asked))
    assert traceback_util.include_frame is original_frame_test
