"""Turbulence evaluation: the cost of many vortices, culled through a table of overlapped cells.

100,000 particles in the unit box, among 256 vortices (radius 0.05-0.1) in the same box,
or the same 256 plus 3,840 more far away. Culling keeps the cost per particle set by the
vortices near it; the dense sum (every vortex at every particle) grows with all of them.
The baseline is the fastest NumPy formulation of the dense sum at the 256 vortices.

And a population the other rows do not pick: 4,096 larger vortices (radius 0.1-0.25) at
the density of 256 in the unit box, over a box of 16 times its volume that the particles
fill, timed as one `sample` (the table built and read once) and as one RK4 frame of
`advect` (built once, read four times). Beyond 512 slots a cell is the whole largest
radius, so about 40 vortices list a particle's cell (15 for the 256, two cells per
radius): a table of 32 entries per cell (the fixed capacity of earlier releases) dropped
some of them and summed every batch densely. The table is sized to its population, each
chunk of particles reads only the window its cells need, and each goal is judged in
every round.

**The NumPy formulations** of the dense sum (`FORMULATIONS`), float32 throughout:

- `(chunk, vortices, 3)` with `np.cross`: the formula as written (`numpy_cross`);
- per component, `(chunk, vortices)`, the cross product per pair: one array per
  component, in place, as flowjax's kernel (`_blob_terms`) arranges it;
- per component, the cross product out of the sum: `sum_j phi_j a_j x (x - p_j) = (sum_j
  phi_j a_j) x x - sum_j phi_j (a_j x p_j)`, both sums one product of the `(chunk,
  vortices)` profile with a `(vortices, 6)` matrix (`numpy_dense`, the fastest on one
  core; the preview suite uses it too), which rounds to about 3e-6 of the largest
  velocity rather than 2e-7 (the two terms cancel);
- the same on two threads (two halves of the particles on the two cores).

Each run measures all of them, interleaved with flowjax's rows in each round (a round's
figure of each is the fastest of `REPEATS` calls back to back); the
baseline is the one with the highest median rate in that run, and the notes of the dense
256 row give each one's rate against it.

**FLOPs per particle-vortex pair** (`FLOP_PER_PAIR`), counted from `_blob_terms` in
`flowjax/_kernels/_cull.py` as written: the offset (3), `|r|^2` (5), times `1 / R^2`
(1), the profile `max(1 - q, 0)^3` (4), the weight (1), the cross product (9), the
profile times its three components (3) and the sum over vortices (3): 29. A culled row
counts the same 29 per table entry its particles read, on average (each chunk of
particles reads the window that holds its particles' cells, none where a cell lists no
vortex), plus the spilled vortices when there are any; the key test and the sum as a
product with a vector of ones (three more multiplications) are not counted.
"""

import statistics

import numpy as np

from ._common import (
    REPEATS,
    best_time,
    block,
    interleaved_times,
    on_threads,
    peak_fraction,
    row,
    spread,
)

SUITE = "turbulence"
FLOP_PER_PAIR = 29
ROUNDS = 5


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


def numpy_cross(x, vortices, chunk: int = 512):
    """Every vortex at every point, straightforward vectorized NumPy on `(chunk,
    vortices, 3)` arrays."""
    p, e, radius, w = (np.asarray(v, x.dtype) for v in vortices)
    out = np.empty_like(x)
    for s in range(0, x.shape[0], chunk):
        r = x[s : s + chunk, None, :] - p
        q2 = np.sum(r * r, axis=-1) / (radius * radius)
        phi = w * np.maximum(1.0 - q2, 0.0) ** 3
        out[s : s + chunk] = np.sum(phi[..., None] * np.cross(e, r), axis=1)
    return out


def _columns(vortices, dtype):
    p, e, radius, w = (np.asarray(v, dtype) for v in vortices)
    columns = [np.ascontiguousarray(c) for c in (*p.T, *e.T)]
    # `[a, a x p]` for the sums of the cross product taken out of the sum over vortices.
    sums = np.concatenate([e, np.cross(e, p)], axis=1)
    return dict(p=columns[:3], a=columns[3:], ir2=1 / (radius * radius), w=w, sums=sums)


def _profile(xs, c, phi, t):
    # `w max(1 - |x - p|^2 / R^2, 0)^3` into `phi`, `(n, vortices)`, in place.
    np.subtract(xs[:, 0:1], c["p"][0], out=t)
    np.multiply(t, t, out=phi)
    for i in (1, 2):
        np.subtract(xs[:, i : i + 1], c["p"][i], out=t)
        t *= t
        phi += t
    phi *= c["ir2"]
    np.subtract(1, phi, out=phi)
    np.maximum(phi, 0, out=phi)
    np.multiply(phi, phi, out=t)
    phi *= t
    phi *= c["w"]
    return phi


def numpy_pairwise_cross(x, vortices, chunk: int = 256):
    """Every vortex at every point on one `(chunk, vortices)` array per component, in
    place, the cross product formed for every pair (as flowjax's kernel does)."""
    c = _columns(vortices, x.dtype)
    v = c["w"].shape[0]
    ax, ay, az = c["a"]
    out = np.empty_like(x)
    bufs = [np.empty((chunk, v), x.dtype) for _ in range(6)]
    for s in range(0, x.shape[0], chunk):
        xs = x[s : s + chunk]
        n = xs.shape[0]
        rx, ry, rz, phi, t, u = (b[:n] for b in bufs)
        _profile(xs, c, phi, t)
        for r, i in ((rx, 0), (ry, 1), (rz, 2)):
            np.subtract(xs[:, i : i + 1], c["p"][i], out=r)
        for j, (r1, a1, r2, a2) in enumerate(
            ((rz, ay, ry, az), (rx, az, rz, ax), (ry, ax, rx, ay))
        ):
            np.multiply(r1, a1, out=t)
            t -= np.multiply(r2, a2, out=u)
            t *= phi
            out[s : s + n, j] = t.sum(axis=1)
    return out


def numpy_dense(x, vortices, chunk: int | None = None, columns=None):
    """Every vortex at every point: the profile on one `(chunk, vortices)` array in
    place, and the cross product out of the sum over vortices (see the module
    docstring)."""
    c = _columns(vortices, x.dtype) if columns is None else columns
    v = c["w"].shape[0]
    # The `(chunk, v) @ (v, 6)` product below the size at which OpenBLAS splits it over
    # threads (see `_spline.COMPONENT_CHUNK`).
    chunk = max(16, (1 << 19) // (6 * max(v, 1))) if chunk is None else chunk
    out = np.empty_like(x)
    phi_buf, t_buf = np.empty((chunk, v), x.dtype), np.empty((chunk, v), x.dtype)
    for s in range(0, x.shape[0], chunk):
        xs = x[s : s + chunk]
        n = xs.shape[0]
        m = _profile(xs, c, phi_buf[:n], t_buf[:n]) @ c["sums"]
        out[s : s + n] = np.cross(m[:, :3], xs) - m[:, 3:]
    return out


def numpy_dense_threaded(x, vortices, threads: int = 2):
    """`numpy_dense` on `threads` parts of the points at once."""
    columns = _columns(vortices, x.dtype)
    return on_threads(lambda part: numpy_dense(part, vortices, columns=columns), x, threads)


# Label -> `fn(points, vortices)`; see the module docstring.
FORMULATIONS = {
    "(chunk, vortices, 3), np.cross": numpy_cross,
    "per component, cross per pair": numpy_pairwise_cross,
    "per component, cross out of the sum": numpy_dense,
    "per component, cross out of the sum, 2 threads": numpy_dense_threaded,
}


def pairs_per_particle(field, capacity: int, overflow: int, points=None) -> float:
    """Vortex terms the field evaluates per particle, on average: every slot when it
    sums densely, else the table entries read at `points` (each chunk's window, none
    where a particle's cell lists no vortex; the whole `cell_capacity` without
    `points`), plus the spilled vortices, or every slot if more than `SPILL` of the
    `overflow` vortices were left out of the table."""
    from flowjax._kernels._cull import SPILL, window_terms
    from flowjax._turbulence._population import _culls

    if not _culls(field, capacity):
        return capacity
    if overflow > SPILL:
        return capacity
    spill = SPILL if overflow else 0
    if points is None:
        return field.cell_capacity + spill
    return window_terms(field.prepare().table, points) + spill


def run(*, quick: bool = False) -> list[dict]:
    import jax.numpy as jnp

    import flowjax

    n = 20_000 if quick else 100_000
    rounds = 2 if quick else ROUNDS
    n_np = 2_000 if quick else 20_000
    x = np.random.default_rng(2).uniform(0.0, 1.0, (n, 3)).astype(np.float32)
    xj = jnp.asarray(x)
    small, large = vortex_state(256), vortex_state(256, 3840, seed=1)
    runs, overflow, pairs, outputs = {}, {}, {}, {}
    for label, state in (("256", small), ("4096", large)):
        overflow[label] = int(flowjax.TurbulentField(state, cull=True).grid_overflow())
        for cull in (True, False, None):
            field = flowjax.TurbulentField(state, cull=cull)
            outputs[label, cull] = block(flowjax.sample(field, xj))
            runs[label, cull] = lambda f=field: block(flowjax.sample(f, xj))
            pairs[label, cull] = pairs_per_particle(field, state.capacity, overflow[label], xj)
    # Every configuration and every NumPy formulation (at the 256 vortices; the
    # `np.cross` one, ten times slower, on fewer particles) once per round, in turn.
    vort = numpy_vortices(small)
    sizes = {k: n_np // 10 if "np.cross" in k else n_np for k in FORMULATIONS}
    runs |= {k: (lambda fn=fn, m=sizes[k]: fn(x[:m], vort)) for k, fn in FORMULATIONS.items()}
    reps = 1 if quick else REPEATS
    times = interleaved_times(runs, rounds, reps)
    rates = {k: [sizes[k] / t for t in times.pop(k)] for k in FORMULATIONS}
    median_np = {k: statistics.median(v) for k, v in rates.items()}
    best = max(median_np, key=median_np.__getitem__)
    rate_np = median_np[best]
    tried = "; ".join(
        f"{k} {median_np[k]:.3g} "
        + ("(the baseline)" if k == best else f"({median_np[k] / rate_np:.2f})")
        for k in sorted(median_np, key=median_np.__getitem__, reverse=True)
    )
    median = {k: statistics.median(v) for k, v in times.items()}
    fastest = {k: min(v) for k, v in times.items()}

    # At the first particles, from the programs that are timed: every formulation
    # against flowjax's dense sum, and the culled sum of all 4096 against NumPy.
    check = x[:2000]
    want = np.asarray(outputs["256", False])[:2000]
    err_np = max(
        float(np.max(np.abs(fn(check, vort) - want)) / np.max(np.abs(want)))
        for fn in FORMULATIONS.values()
    )
    ref = numpy_pairwise_cross(check, numpy_vortices(large))
    got = np.asarray(outputs["4096", True])[:2000]
    err = float(np.max(np.abs(got - ref)) / np.max(np.abs(ref)))
    # The cost ratio in each round (the two timed a moment apart): the value is the
    # median round's, the goal judged in every round.
    growth = [a / b for a, b in zip(times["4096", None], times["256", None])]
    rows = [
        row(
            SUITE,
            "4096 / 256 vortices, cost ratio (default)",
            statistics.median(growth),
            "x",
            baseline="the 256 vortices (ms)",
            baseline_value=median["256", None] * 1e3,
            ratio=statistics.median(growth),
            peak_fraction=peak_fraction(
                n * pairs["4096", None] * FLOP_PER_PAIR / median["4096", None]
            ),
            goal="<= 2 in every round",
            met=None if quick else max(growth) <= 2.0,
            notes=(
                f"{n} particles; median of {rounds} rounds (each the fastest of {reps} calls), "
                "ratio per round min / median / "
                f"max {spread(growth)}; 3840 of the 4096 far away; default culls both; "
                f"table overflow {overflow['256']} / {overflow['4096']}; culled vs NumPy "
                f"dense max rel. difference {err:.1e}; culled / dense at 256: "
                f"{fastest['256', True] / fastest['256', False]:.2f}"
            ),
        )
    ]
    rows.extend(_equal_density(n, quick))
    for label in ("256", "4096"):
        for cull, what in ((True, "culled"), (False, "dense"), (None, "default")):
            t = median[label, cull]
            k = pairs[label, cull]
            notes = (
                f"{t * 1e3:.1f} ms for {n} particles, {k:.3g} vortex terms each on average, "
                f"{FLOP_PER_PAIR} FLOP per term; median of {rounds} rounds, min / median / "
                f"max {spread([n / s for s in times[label, cull]])} particle/s"
            )
            if (label, cull) == ("256", False):
                notes += (
                    f"; NumPy formulations at 256 vortices, median particle/s (share of the "
                    f"fastest), each on {n_np} particles or a tenth: {tried}; NumPy "
                    f"baseline at {peak_fraction(rate_np * 256 * FLOP_PER_PAIR):.2g} of "
                    f"peak; max rel. difference of the NumPy formulations to flowjax "
                    f"{err_np:.1e}"
                )
            rows.append(
                row(
                    SUITE,
                    f"{label} vortices, {what}",
                    n / t,
                    "particle/s",
                    baseline=f"NumPy dense, 256 vortices, {best}",
                    baseline_value=rate_np,
                    ratio=n / t / rate_np,
                    peak_fraction=peak_fraction(n * k * FLOP_PER_PAIR / t),
                    notes=notes,
                )
            )
    return rows


def _equal_density(n: int, quick: bool) -> list[dict]:
    """4,096 vortices at the density of 256 in the unit box (16 times its volume), against
    those 256, each with the particles filling its box: the cost of a `sample` (the
    table built and read once) and of an RK4 frame of `advect` (built once, read four
    times) should grow by at most 2x."""
    import warnings

    import equinox as eqx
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
    # The table's build alone (what `sample` does before it reads the table), in the
    # same rounds: how much of a `sample` the build is.
    build = eqx.filter_jit(lambda f: f.prepare())
    runs = {}
    for k, f in fields.items():
        x = points[k]
        runs["build", k] = lambda f=f: block(build(f))
        runs["sample", k] = lambda f=f, x=x: block(flowjax.sample(f, x))
        runs["frame", k] = lambda f=f, x=x: block(
            flowjax.advect(f, x, 0.0, 1.0 / 30.0, 1, checkpoint=False)
        )
    for go in runs.values():
        go()
    times = interleaved_times(runs, 2 if quick else ROUNDS, 1 if quick else REPEATS)
    n_fixed = min(n, 20_000)
    block(flowjax.sample(fixed, x_wide[:n_fixed]))
    t_fixed = best_time(lambda: block(flowjax.sample(fixed, x_wide[:n_fixed])), 1) * n / n_fixed
    overflow = {k: int(f.grid_overflow()) for k, f in fields.items()}
    terms = {
        k: pairs_per_particle(f, 4096 if k == "4096" else 256, overflow[k], points[k])
        for k, f in fields.items()
    }
    rows = []
    for what, label in (("sample", "flowjax.sample"), ("frame", "an RK4 frame of advect")):
        growth = [a / b for a, b in zip(times[what, "4096"], times[what, "256"])]
        t256, t4096 = (statistics.median(times[what, k]) for k in ("256", "4096"))
        notes = (
            f"{n} particles filling each box; radius 0.1-0.25; median of the per-round "
            f"ratios, min / median / max {spread(growth)}; {t256 * 1e3:.1f} / "
            f"{t4096 * 1e3:.1f} ms (medians); cell_capacity {fields['256'].cell_capacity} / "
            f"{fields['4096'].cell_capacity} (sized to the population), overflow "
            f"{overflow['256']} / {overflow['4096']}; table entries read per particle "
            f"{terms['256']:.3g} / {terms['4096']:.3g}"
        )
        if what == "sample":
            b256, b4096 = (statistics.median(times["build", k]) for k in ("256", "4096"))
            notes += (
                f"; the table's build alone {b256 * 1e3:.1f} / {b4096 * 1e3:.1f} ms "
                f"(medians; {b4096 / t4096:.2f} of the 4096's sample)"
                f"; with the fixed cell_capacity 32: overflow {int(fixed.grid_overflow())}, "
                f"dense fallback, {t_fixed / t256:.0f}x"
            )
        # The table's vortex terms per second at the 4,096 (its build not counted).
        evaluations = 1 if what == "sample" else 4
        rate = n * terms["4096"] * FLOP_PER_PAIR * evaluations / t4096
        rows.append(
            row(
                SUITE,
                f"4096 / 256 vortices at equal density, cost ratio of {label}",
                statistics.median(growth),
                "x",
                baseline=f"the 256 vortices, {label} (ms)",
                baseline_value=t256 * 1e3,
                ratio=statistics.median(growth),
                peak_fraction=peak_fraction(rate),
                goal="<= 2 in every round",
                met=None if quick else max(growth) <= 2.0,
                notes=notes,
            )
        )
    return rows
