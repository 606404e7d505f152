"""Compile time of a 20-primitive scene, and recompiles when parameter values change.

The scene: a uniform stream, 3 sources, 2 sinks, 2 dipoles, 4 line vortices, 4 directed
flows and 4 spline flows. The figure is the first call of a jitted 10-frame RK4 advection
(trace + compile + one run) less a warm call; then every parameter value is changed 3
times and the number of new traces is counted (it should be zero).
"""

import time

from ._common import block, row

SUITE = "compile"


def twenty_primitives():
    """A `Superposition` of 20 primitives of every point kind and 4 spline flows."""
    import jax.numpy as jnp
    import numpy as np

    import flowjax

    rng = np.random.default_rng(5)

    def p():
        return rng.uniform(-1.0, 1.0, 3).astype(np.float32)

    fields = [flowjax.Uniform([0.2, 0.0, 0.0])]
    fields += [flowjax.Source(p(), 0.05, core_radius=0.2) for _ in range(3)]
    fields += [flowjax.Sink(p(), 0.04, core_radius=0.2) for _ in range(2)]
    fields += [flowjax.Dipole(p(), [0.0, 0.02, 0.01]) for _ in range(2)]
    fields += [flowjax.LineVortex(p(), [0.0, 0.0, 1.0], 0.3, 0.2) for _ in range(4)]
    fields += [flowjax.DirectedFlow(p(), [0.0, 1.0, 0.0], a=0.5, b=0.4, c=0.5) for _ in range(4)]
    fields += [
        flowjax.SplineFlow(flowjax.BSpline(jnp.asarray(rng.uniform(-1, 1, (5, 3)), jnp.float32)))
        for _ in range(4)
    ]
    return flowjax.Superposition(fields)


def run(*, quick: bool = False) -> list[dict]:
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import flowjax

    del quick
    field = twenty_primitives()
    x0 = jnp.asarray(np.random.default_rng(6).uniform(-1, 1, (1000, 3)), jnp.float32)
    traces = [0]

    @eqx.filter_jit
    def run_scene(f, x):
        traces[0] += 1
        return flowjax.advect(f, x, 0.0, 1.0 / 30.0, 10)[-1]

    start = time.perf_counter()
    block(run_scene(field, x0))
    first = time.perf_counter() - start
    start = time.perf_counter()
    block(run_scene(field, x0))
    warm = time.perf_counter() - start
    params, static = eqx.partition(field, eqx.is_inexact_array)
    for k in range(3):
        scaled = jax.tree.map(lambda a, k=k: a * (1.0 + 0.01 * (k + 1)), params)
        block(run_scene(eqx.combine(scaled, static), x0))
    retraces = traces[0] - 1
    return [
        row(
            SUITE,
            "first compile, 20-primitive scene",
            first - warm,
            "s",
            goal="<= 10 s",
            met=first - warm <= 10.0,
            notes=f"trace + compile of a 10-frame RK4 advection; warm call {warm * 1e3:.0f} ms",
        ),
        row(
            SUITE,
            "recompiles after 3 changes of every parameter value",
            retraces,
            "traces",
            goal="0",
            met=retraces == 0,
        ),
    ]
