"""Turbulence evaluation: the cost of many vortices, culled through a table of overlapped cells.

100,000 particles in the unit box, among 256 vortices (radius 0.05-0.1) in the same box,
or the same 256 plus 3,840 more far away. Culling keeps the cost per particle set by the
vortices near it; the dense sum (every vortex at every particle) grows with all of them.
The reference is the dense sum in vectorized NumPy.

And a population the other rows do not pick: 4,096 larger vortices (radius 0.1-0.25) at
the density of 256 in the unit box, over a box of 16 times its volume that the particles
fill. Beyond 1,024 slots a cell is the whole largest radius, so ~110 vortices list one
cell; a table of 32 entries per cell (the fixed capacity of earlier releases) dropped
half of them and summed every batch densely. The table is now sized to its population.
"""

import numpy as np

from ._common import best_time, block, peak_fraction, row

SUITE = "turbulence"
# FLOPs per particle-vortex pair of the blob: offset (3), |r|^2 / R^2 (6), profile (4),
# weight (1), cross product (9), accumulate (3).
FLOP_PER_PAIR = 26


def vortex_state(n_near: int, n_far: int = 0, seed: int = 0, radius=(0.05, 0.1), box: float = 1.0):
    """A `TurbulenceState` of `n_near` alive vortices in the box `[0, box]^3` and `n_far`
    more in boxes at least 2 units away."""
    import jax.numpy as jnp

    import flowjax

    rng = np.random.default_rng(seed)
    c = n_near + n_far
    pos = rng.uniform(0.0, box, (c, 3))
    pos[n_near:] += rng.choice([-1.0, 1.0], (n_far, 3)) * rng.uniform(2.0, 6.0, (n_far, 3))
    axis = rng.standard_normal((c, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    f32 = np.float32

    def a(v, dtype=f32):
        return jnp.asarray(v, dtype)

    return flowjax.TurbulenceState(
        time=a(0.0),
        position=a(pos),
        axis=a(axis),
        radius=a(rng.uniform(*radius, c)),
        strength=a(rng.uniform(-4.0, 4.0, c)),
        lifetime=a(np.full(c, 2.0)),
        growth=a(np.ones(c)),
        fade_in=a(np.full(c, 0.5)),
        fade_out=a(np.full(c, 0.5)),
        age=a(rng.uniform(0.2, 1.8, c)),
        alive=jnp.ones((c,), bool),
        source=jnp.zeros((c,), jnp.int32),
        spawned=jnp.asarray(c, jnp.int32),
        overflow=jnp.asarray(0, jnp.int32),
    )


def numpy_vortices(state):
    """`(position, axis, radius, weight)` of the alive vortices, NumPy float32."""
    from flowjax._turbulence._population import _vortices

    return [np.asarray(v, np.float32) for v in _vortices(state, state.age, state.position)]


def numpy_dense(x, vortices, chunk: int = 512):
    """Every vortex at every point, straightforward vectorized NumPy."""
    p, e, radius, w = vortices
    out = np.empty_like(x)
    for s in range(0, x.shape[0], chunk):
        r = x[s : s + chunk, None, :] - p
        q2 = np.sum(r * r, axis=-1) / (radius * radius)
        phi = w * np.maximum(1.0 - q2, 0.0) ** 3
        out[s : s + chunk] = np.sum(phi[..., None] * np.cross(e, r), axis=1)
    return out


def run(*, quick: bool = False) -> list[dict]:
    import jax.numpy as jnp

    import flowjax

    n = 20_000 if quick else 100_000
    x = np.random.default_rng(2).uniform(0.0, 1.0, (n, 3)).astype(np.float32)
    xj = jnp.asarray(x)
    small, large = vortex_state(256), vortex_state(256, 3840, seed=1)
    runs, overflow = {}, {}
    for label, state in (("256", small), ("4096", large)):
        for cull in (True, False, None):
            field = flowjax.TurbulentField(state, cull=cull)
            block(flowjax.sample(field, xj))
            runs[label, cull] = lambda f=field: block(flowjax.sample(f, xj))
        overflow[label] = int(flowjax.TurbulentField(state, cull=True).grid_overflow())
    # Interleaved rounds (every configuration once per round, best of the rounds), so
    # that a shared machine's load changing over the run skews no ratio.
    times = {k: float("inf") for k in runs}
    for _ in range(3):
        for k, go in runs.items():
            times[k] = min(times[k], best_time(go, 1))
    vort = numpy_vortices(small)
    n_np = min(n, 5_000)
    t_np = best_time(lambda: numpy_dense(x[:n_np], vort), 2) * n / n_np
    ref = numpy_dense(x[:2000], numpy_vortices(large))
    got = np.asarray(flowjax.sample(flowjax.TurbulentField(large, cull=True), xj[:2000]))
    err = float(np.max(np.abs(got - ref)) / np.max(np.abs(ref)))
    growth = times["4096", None] / times["256", None]
    rows = [
        row(
            SUITE,
            "4096 / 256 vortices, cost ratio (default)",
            growth,
            "x",
            goal="<= 2",
            met=growth <= 2.0,
            notes=(
                f"{n} particles; 3840 of the 4096 far away; default culls both; "
                f"table overflow {overflow['256']} / {overflow['4096']}; culled vs dense "
                f"max rel. difference {err:.1e}; culled / dense at 256: "
                f"{times['256', True] / times['256', False]:.2f}"
            ),
        )
    ]
    rows.append(_equal_density(n, quick))
    for label in ("256", "4096"):
        for cull, what in ((True, "culled"), (False, "dense"), (None, "default")):
            t = times[label, cull]
            pairs = n * int(label)
            rows.append(
                row(
                    SUITE,
                    f"{label} vortices, {what}",
                    n / t,
                    "particle/s",
                    baseline="NumPy dense, 256 vortices",
                    baseline_value=n / t_np,
                    ratio=t_np / t,
                    peak_fraction=peak_fraction(pairs * FLOP_PER_PAIR / t)
                    if cull is False
                    else None,
                    notes=f"{t * 1e3:.1f} ms for {n} particles",
                )
            )
    return rows


def _equal_density(n: int, quick: bool) -> dict:
    """4,096 vortices at the density of 256 in the unit box (16 times its volume), against
    those 256, each with the particles filling its box: the time per frame should grow
    with the table's build only."""
    import warnings

    import jax.numpy as jnp

    import flowjax

    side = 16.0 ** (1.0 / 3.0)
    big_radius = (0.1, 0.25)
    unit = vortex_state(256, seed=3, radius=big_radius)
    wide = vortex_state(4096, seed=4, radius=big_radius, box=side)
    rng = np.random.default_rng(5)
    x_unit = jnp.asarray(rng.uniform(0.0, 1.0, (n, 3)).astype(np.float32))
    x_wide = jnp.asarray(rng.uniform(0.0, side, (n, 3)).astype(np.float32))
    fields = {"256": flowjax.TurbulentField(unit), "4096": flowjax.TurbulentField(wide)}
    with warnings.catch_warnings():  # the fixed capacity of earlier releases: it says so
        warnings.filterwarnings("ignore", message="TurbulentField: .* do not fit")
        fixed = flowjax.TurbulentField(wide, cell_capacity=32)
    points = {"256": x_unit, "4096": x_wide}
    runs = {k: (lambda f=f, x=points[k]: block(flowjax.sample(f, x))) for k, f in fields.items()}
    for go in runs.values():
        go()
    times = {k: float("inf") for k in runs}
    for _ in range(3):
        for k, go in runs.items():
            times[k] = min(times[k], best_time(go, 1))
    n_fixed = min(n, 20_000)
    block(flowjax.sample(fixed, x_wide[:n_fixed]))
    t_fixed = best_time(lambda: block(flowjax.sample(fixed, x_wide[:n_fixed])), 1) * n / n_fixed
    growth = times["4096"] / times["256"]
    overflow = {k: int(f.grid_overflow()) for k, f in fields.items()}
    return row(
        SUITE,
        "4096 / 256 vortices at equal density, cost ratio (default)",
        growth,
        "x",
        goal="<= 2",
        met=growth <= 2.0,
        notes=(
            f"{n} particles filling each box; radius 0.1-0.25; cell_capacity "
            f"{fields['256'].cell_capacity} / {fields['4096'].cell_capacity} (sized to the "
            f"population), overflow {overflow['256']} / {overflow['4096']}; "
            f"{times['256'] * 1e3:.1f} / {times['4096'] * 1e3:.1f} ms; with the fixed "
            f"cell_capacity 32: overflow {int(fixed.grid_overflow())}, dense fallback, "
            f"{t_fixed / times['256']:.0f}x"
        ),
    )
