"""Changing the parameter values of a 20-primitive scene never retraces.

Every parameter is an array leaf (`eqx.partition(scene, eqx.is_inexact_array)`), so a
jitted advection or sampling of the scene is traced once however its values change;
`eqx.debug.assert_max_traces` raises on a second trace.

Whether a value is traced or baked in is a property of the scene, not of the stepping
method: the advection is the cheapest to compile that evaluates every primitive, one
Euler step per frame without checkpointing (the default RK4 with its checkpointed scan
takes about three times as long to compile, for the same check).
"""

import equinox as eqx
import jax
import numpy as np

import flowjax
from flowjax._app._bench._compile import twenty_primitives

from .helpers import parametrize


def _advect(f, x):
    return flowjax.advect(f, x, 0.0, 1.0 / 30.0, 3, method="euler", checkpoint=False)[-1]


def _sample(f, x):
    return flowjax.sample(f, x)


# Each is one program holding all twenty primitives (a few seconds to compile), and the
# scene is what decides whether its values are traced: the default suite checks the
# advection; sampling, whose no-retrace on new values the default suite also checks for
# compound scenes (`test_field_properties.py::test_sample_does_not_retrace_on_new_values`),
# is checked on this scene in the slow suite.
@parametrize("use", [_advect, _sample], default=[_advect], ids=["advect", "sample"])
def test_twenty_primitive_scene_traces_once(use):
    field = twenty_primitives()
    assert len(field.fields) == 20
    x0 = np.random.default_rng(0).uniform(-1, 1, (64, 3)).astype(np.float32)

    @eqx.debug.assert_max_traces(max_traces=1)
    def counted(f, x):
        return use(f, x)

    run = eqx.filter_jit(counted)

    params, static = eqx.partition(field, eqx.is_inexact_array)
    # New values made in NumPy (eagerly in JAX, each operation on each shape of leaf would
    # compile a program of its own), of the leaves' own dtypes and shapes.
    params = jax.tree.map(np.asarray, params)
    outs = []
    for k in range(4):
        scaled = jax.tree.map(lambda a, k=k: a * np.asarray(1.0 + 0.05 * k, a.dtype), params)
        outs.append(run(eqx.combine(scaled, static), x0 + np.float32(0.01 * k)))
    # The values did change the result (the function really ran on the new values).
    assert not np.allclose(outs[0], outs[3])
    assert eqx.debug.get_num_traces(counted) == 1
