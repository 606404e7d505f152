"""Interactive preview: particles advected through a baked mean flow plus turbulence.

100,000 particles, RK4 at `dt = 1/30`, through a mean flow baked on a 128^3 lattice (8
spline flows and a uniform stream) plus 256 vortex blobs. The figure is frames per
second (one RK4 step per frame); the parts (the baked flow alone, the turbulence alone,
culled and dense) are timed in the same rounds so the split of a frame is visible (a
round's figure of each is the fastest of `REPEATS` calls back to back, of the dense sum
one call). The
reference is the same maths in vectorized NumPy (trilinear interpolation by fancy
indexing, the dense vortex sum).

**FLOPs per particle and frame** (`flop_per_frame`), counted as the kernels are written:
four RK4 stages, each a trilinear lookup (`TRILINEAR_FLOP`: the cell coordinates, 9;
the eight corner weights, 12; the eight weighted corners of three components, 48) and
the turbulence table's entries read (`pairs_per_particle` of the turbulence suite: on
average over the particles, each chunk of them reading the window its cells need and
none where no vortex is near, at the turbulence suite's 29 FLOP each), and the RK4
combination (`RK4_FLOP`: the stage points and the weighted sum, 24 per stage). The
fraction of peak of a preview row is that count per second against the float32 peak
measured in the same run: a frame's gathers (the lattice's corners, the table's
entries), not its arithmetic, set its time.
"""

import numpy as np

from ._common import REPEATS, best_time, block, peak_fraction, row, spread

SUITE = "preview"
TRILINEAR_FLOP = 9 + 12 + 48
RK4_FLOP = 24


def flop_per_frame(pairs: float) -> float:
    """FLOPs of one particle's RK4 frame through the baked flow plus `pairs` vortex
    terms per evaluation."""
    from ._turbulence import FLOP_PER_PAIR

    return 4 * (TRILINEAR_FLOP + pairs * FLOP_PER_PAIR + RK4_FLOP)


def _numpy_trilinear(values, lower, upper, x):
    shape = np.array(values.shape[:3])
    u = (np.clip(x, lower, upper) - lower) * (shape - 1) / (upper - lower)
    cell = np.clip(np.floor(u), 0, shape - 2).astype(np.int64)
    f = u - cell
    out = np.zeros_like(x)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = (
                    (f[:, 0] if dx else 1 - f[:, 0])
                    * (f[:, 1] if dy else 1 - f[:, 1])
                    * (f[:, 2] if dz else 1 - f[:, 2])
                )
                out += w[:, None] * values[cell[:, 0] + dx, cell[:, 1] + dy, cell[:, 2] + dz]
    return out


def run(*, quick: bool = False) -> list[dict]:
    import jax.numpy as jnp

    import flowjax

    from ._spline import scene
    from ._turbulence import numpy_dense, numpy_vortices, pairs_per_particle, vortex_state

    n = 20_000 if quick else 100_000
    res = 48 if quick else 128
    frames = 3 if quick else 10
    dt = 1.0 / 30.0
    mean = scene() + flowjax.Uniform([0.3, 0.0, 0.0])
    grid = flowjax.Grid(lower=[-1.5, -1.5, -1.5], upper=[1.5, 1.5, 1.5], shape=(res,) * 3)
    baked = flowjax.bake(mean, grid)
    state = vortex_state(256, radius=(0.1, 0.25))
    turbulence = flowjax.TurbulentField(state)
    field = baked + turbulence
    x0 = jnp.asarray(np.random.default_rng(3).uniform(-1.0, 1.0, (n, 3)).astype(np.float32))
    # The same number of particles filling the whole lattice box (not its central 30%).
    x_full = np.random.default_rng(4).uniform(-1.5, 1.5, (n, 3)).astype(np.float32)
    x_full = jnp.asarray(x_full)

    def runner(f, x=x0):
        def go():
            return block(flowjax.advect(f, x, 0.0, dt, frames, checkpoint=False))

        go()
        return go

    def frame_by_frame(step_once):
        # `frames` calls of one frame each, each drawn (read back) before the next, as an
        # interactive loop does.
        def go():
            x = None
            for k in range(frames):
                x = step_once(k, x)
                block(x)
            return x

        go()
        return go

    stepper = flowjax.ParticleStepper(field, 0.0, dt)

    def stepper_frame(k, state):
        return stepper.step(stepper.init(x0) if state is None else state)

    def advect_frame(k, x):
        x = x0 if x is None else x
        return flowjax.advect(field, x, k * dt, dt, 1, checkpoint=False)[-1]

    # The whole preview, its two parts alone and the frame-by-frame loops, interleaved in
    # rounds (repeats on a shared 2-core machine spread by 1.4x), so that the split of a
    # frame's cost and the loops' ratios are measured under the same load.
    parts = {
        "both": runner(field),
        "per call: ParticleStepper": frame_by_frame(stepper_frame),
        "per call: advect(n_steps=1)": frame_by_frame(advect_frame),
        "both, full box": runner(field, x_full),
        "baked": runner(baked),
        "turbulence": runner(turbulence),
        "turbulence, dense": runner(flowjax.TurbulentField(state, cull=False)),
    }
    # Every goal is judged in every round (its slowest round, or its largest ratio within
    # a round); the value is the fastest round, with the spread in the notes.
    rounds = 2 if quick else 5
    per_round = {k: [] for k in parts}
    for _ in range(rounds):
        for k, go in parts.items():
            # The fastest of a few calls back to back (the dense sum, 50 times the cost,
            # once).
            per_round[k].append(best_time(go, 1 if quick or k == "turbulence, dense" else REPEATS))
    times = {k: min(v) for k, v in per_round.items()}

    def fps_spread(key):
        rates = [frames / s for s in per_round[key]]
        return (
            f"frame/s over {rounds} rounds (each the fastest of {1 if quick else REPEATS} "
            f"calls), min / median / max {spread(rates)}"
        )

    def ratios(key):
        # Per round, the loop's time over the many-frame call's in the same round.
        return [a / b for a, b in zip(per_round[key], per_round["both"])]

    t = times["both"]
    fps = frames / t
    overflow = int(turbulence.grid_overflow())
    # Table entries read per particle and evaluation, at the first positions of each
    # set of particles (they move little over the frames).
    pairs = pairs_per_particle(turbulence, 256, overflow, x0)
    pairs_full = pairs_per_particle(turbulence, 256, overflow, x_full)

    def of_peak(seconds_per_frame, terms=pairs):
        return peak_fraction(n * flop_per_frame(terms) / seconds_per_frame)

    values = np.asarray(baked.values, np.float32)
    lo, hi = np.asarray(grid.lower), np.asarray(grid.upper)
    vort = numpy_vortices(state)
    turb_pos = vort[0]

    def v_np(x):
        return _numpy_trilinear(values, lo, hi, x) + numpy_dense(x, vort)

    def numpy_frame(x):
        k1 = v_np(x)
        k2 = v_np(x + 0.5 * dt * k1)
        k3 = v_np(x + 0.5 * dt * k2)
        k4 = v_np(x + dt * k3)
        return x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)

    def per_call(label, key, goal=None, notes=""):
        # A frame-by-frame loop against the one many-frame call, per frame.
        return row(
            SUITE,
            f"preview, one frame per call: {label}",
            times[key] / frames * 1e3,
            "ms/frame",
            baseline=f"one {frames}-frame advect call",
            baseline_value=t / frames * 1e3,
            ratio=times[key] / t,
            peak_fraction=of_peak(times[key] / frames),
            goal=goal,
            met=None if quick or goal is None else max(ratios(key)) <= 1.1,
            notes=f"{notes}; ratio per round, min / median / max {spread(ratios(key))}",
        )

    n_np = min(n, 5000)
    xs = np.asarray(x0[:n_np])
    t_np = best_time(lambda: numpy_frame(xs), 1) * n / n_np
    del turb_pos
    return [
        row(
            SUITE,
            f"preview, {n} particles, RK4, {res}^3 + 256 vortices",
            fps,
            "frame/s",
            baseline="NumPy (vectorized)",
            baseline_value=1.0 / t_np,
            ratio=fps * t_np,
            peak_fraction=of_peak(t / frames),
            goal=">= 30 frame/s",
            # A quick run's smaller problem does not measure the goal: no verdict.
            met=None if quick else frames / max(per_round["both"]) >= 30,
            notes=(
                f"{t / frames * 1e3:.0f} ms per frame; {flop_per_frame(pairs):.0f} FLOP per "
                f"particle and frame ({pairs:.3g} vortex terms per evaluation, on average); "
                f"{fps_spread('both')}"
            ),
        ),
        row(
            SUITE,
            f"preview, {n} particles over the whole {res}^3 box, RK4 + 256 vortices",
            frames / times["both, full box"],
            "frame/s",
            baseline="NumPy (vectorized)",
            baseline_value=1.0 / t_np,
            ratio=frames / times["both, full box"] * t_np,
            peak_fraction=of_peak(times["both, full box"] / frames, pairs_full),
            goal=">= 30 frame/s",
            met=None if quick else frames / max(per_round["both, full box"]) >= 30,
            notes=(
                f"{times['both, full box'] / frames * 1e3:.0f} ms per frame; "
                f"{flop_per_frame(pairs_full):.0f} FLOP per particle and frame "
                f"({pairs_full:.3g} vortex terms per evaluation, on average: most particles "
                "have no vortex near); the lattice's gathers in random particle order miss "
                f"the caches more than over its centre; {fps_spread('both, full box')}"
            ),
        ),
        per_call(
            "ParticleStepper.step",
            "per call: ParticleStepper",
            goal=f"<= 1.1x one {frames}-frame call",
            notes=(
                "each frame read back before the next (an interactive loop); the stepper "
                "made (the field prepared) once, outside the timing, `init` inside it as "
                "the many-frame call's first stage; the first RK4 stage of each frame "
                "carried from the frame before: 4 evaluations per frame"
            ),
        ),
        per_call(
            "advect(n_steps=1)",
            "per call: advect(n_steps=1)",
            notes=(
                "each call prepares the field again (the turbulence table) and evaluates "
                "the first stage again: 5 evaluations per frame; use ParticleStepper"
            ),
        ),
        *[
            row(
                SUITE,
                f"preview part: {k} alone",
                times[k] / frames * 1e3,
                "ms/frame",
                notes=(
                    f"{n} particles, 4 RK4 stages per frame; table overflow {overflow}"
                    if k == "turbulence"
                    else f"{n} particles, 4 RK4 stages per frame"
                ),
            )
            for k in ("baked", "turbulence", "turbulence, dense")
        ],
    ]
