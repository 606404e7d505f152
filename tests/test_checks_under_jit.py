"""Value checks still fire, naming the parameter, when the checks run once per `prepare()`.

`prepare` validates the constant parameters of a whole field in one branch at the entry
points (`advect`, `sample`, ...); time-varying parameters are still checked at every
evaluation. These cases pass bad values *through* a jitted `advect`, so nothing is caught
at construction time.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flowjax

X = jnp.zeros((4, 3)) + jnp.array([0.5, 0.3, 0.1])
GOOD = flowjax.LineVortex([0.0, 0, 0], [0.0, 0, 1], 0.3, 0.2)


@eqx.filter_jit
def _advect(field):
    return flowjax.advect(field, X, 0.0, 0.03, 3)


def _nan_after(t0):
    return lambda t: jnp.where(t > t0, jnp.nan, 1.0)


def _spline():
    points = np.random.default_rng(1).uniform(-1, 1, (5, 3))
    return flowjax.BSpline(jnp.asarray(points, jnp.float32))


CASES = {
    "source strength": (
        lambda: _advect(flowjax.Source([1.0, 0, 0], float("nan")) + GOOD),
        ["Source", "`strength`"],
    ),
    "vortex core radius": (
        lambda: _advect(eqx.tree_at(lambda f: f.core_radius, GOOD, jnp.asarray(-1.0))),
        ["LineVortex", "`core_radius`"],
    ),
    "vortex axis": (
        lambda: _advect(flowjax.LineVortex([0.0, 0, 0], [0.0, 0, 0], 0.3)),
        ["LineVortex", "`axis` must be nonzero"],
    ),
    "weight": (
        lambda: _advect(flowjax.Superposition([GOOD, GOOD], [1.0, float("nan")])),
        ["`weights[1]`"],
    ),
    "directed a": (
        lambda: _advect(flowjax.DirectedFlow([0.0, 0, 0], [0.0, 1, 0], a=-1.0)),
        ["DirectedFlow", "`a`"],
    ),
    "time-varying strength": (
        lambda: _advect(flowjax.Source([1.0, 0, 0], _nan_after(0.05))),
        ["Source", "`strength`"],
    ),
    "time-varying weight": (
        lambda: _advect(flowjax.Superposition([GOOD], [_nan_after(0.05)])),
        ["`weights[0]`"],
    ),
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
        lambda: _advect(
            flowjax.RigidMotion(
                flowjax.Sink([1.0, 0, 0], float("nan")), axis=[0.0, 0, 1], angle=0.1
            )
        ),
        ["Sink", "`strength`"],
    ),
    "direct call": (
        lambda: flowjax.Source([1.0, 0, 0], float("nan"))(jnp.zeros(3)),
        ["Source", "`strength`"],
    ),
    "spline radius": (
        lambda: _advect(flowjax.SplineFlow(_spline()) + flowjax.SplineFlow(_spline(), radius=-1.0)),
        ["SplineFlow", "`radius` must be positive"],
    ),
    "spline strength": (
        lambda: _advect(
            flowjax.SplineFlow(_spline()) + flowjax.SplineFlow(_spline(), strength=float("nan"))
        ),
        ["SplineFlow", "`strength`"],
    ),
}


@pytest.mark.parametrize("case", list(CASES))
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
            GOOD,
            flowjax.DirectedFlow([0.0, 0, 0], [0.0, 1, 0]),
        ]
    )
    plain = jax.vmap(lambda p: field(p, 0.0))(X)
    np.testing.assert_array_equal(np.asarray(flowjax.sample(field, X)), np.asarray(plain))
    two = flowjax.SplineFlow(_spline()) + 0.5 * flowjax.SplineFlow(_spline(), radius=0.3)
    batched = prepare(two).evaluate_many(X)
    np.testing.assert_allclose(batched, jax.vmap(lambda p: two(p, 0.0))(X), rtol=1e-5, atol=1e-6)
