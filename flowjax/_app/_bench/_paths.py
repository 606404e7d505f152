"""One evaluation path: the same RK4 frame through every public integration loop.

20,000 particles, one RK4 frame through the 8 spline flows of the `spline` suite's scene
(Gates 1994, eq. 4.17 after quadrature), timed through each entry point that steps
particles: `flowjax.advect`, `advect_particles`, `advect` of the field under
`flowjax.translate`, `ParticleStepper.step` (a frame-by-frame loop), `step_particles` on
a full buffer (the loop of `simulate_particles` and of `flowjax render` with an emitter),
and the vortices of `Turbulence.step` carried by the field (`streamlines` takes the same
step engine; `tests/test_advect.py` checks that every loop, streamlines included, asks
the field for all its points at once). The baseline of each row is the fastest entry
point of the same run, and the goal is every one within 1.5x of it.
"""

import numpy as np

from ._common import best_time, block, row
from ._spline import scene

SUITE = "paths"


def run(*, quick: bool = False) -> list[dict]:
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import flowjax

    n = 4_000 if quick else 20_000
    field = scene()
    dt = 1.0 / 30.0
    x = jnp.asarray(np.random.default_rng(1).uniform(-1.2, 1.2, (n, 3)).astype(np.float32))
    buffer = flowjax.ParticleBuffer.empty(n)
    buffer = eqx.tree_at(
        lambda b: (b.positions, b.alive, b.lifetimes),
        buffer,
        (x, jnp.ones((n,), bool), jnp.full((n,), 1e9, jnp.float32)),
    )
    moved = flowjax.translate(field, jnp.asarray([0.1, 0.0, 0.0]))
    # Vortices carried by the field: a population whose every slot is alive, stepped once.
    source = flowjax.TurbulentSource(
        flowjax.Box(lower=[-1.2, -1.2, -1.2], upper=[1.2, 1.2, 1.2]),
        rate=3.0 * n / dt,
        lifetime=1e9,
        radius=0.1,
        strength=1.0,
    )
    turbulence = flowjax.Turbulence([source], capacity=n)
    state = turbulence.step(turbulence.init(0.0), None, dt, jax.random.key(0))
    step_vortices = jax.jit(lambda s: turbulence.step(s, field, dt, jax.random.key(1)))

    stepper = flowjax.ParticleStepper(field, 0.0, dt)
    stepper_state = stepper.init(x)

    entries = {
        "advect": lambda: flowjax.advect(field, x, 0.0, dt, 1),
        "advect_particles": lambda: flowjax.advect_particles(field, x, 0.0, dt, 1),
        "advect, field under translate": lambda: flowjax.advect(moved, x, 0.0, dt, 1),
        "ParticleStepper.step": lambda: stepper.step(stepper_state),
        "step_particles (full buffer)": lambda: flowjax.step_particles(buffer, field, 0.0, dt),
        "Turbulence.step (vortices carried)": lambda: step_vortices(state),
    }
    n_alive = int(jnp.sum(state.alive))
    times = {}
    for name, fn in entries.items():
        block(fn())
    # Interleaved rounds, the best of each: the machine's load falls on all alike.
    for _ in range(2 if quick else 4):
        for name, fn in entries.items():
            t = best_time(lambda fn=fn: block(fn()), 1)
            times[name] = min(times.get(name, np.inf), t)
    fastest = min(times.values())
    best = min(times, key=times.get)
    rows = []
    for name, t in times.items():
        count = n_alive if name.startswith("Turbulence") else n
        rows.append(
            row(
                SUITE,
                f"one RK4 frame, {name}",
                t * 1e3,
                "ms",
                baseline=f"fastest entry point ({best})",
                baseline_value=fastest * 1e3,
                ratio=fastest / t,
                goal="<= 1.5x the fastest entry point",
                met=t <= 1.5 * fastest,
                notes=f"{count} particles, 8 spline flows",
            )
        )
    return rows
