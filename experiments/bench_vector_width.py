"""8 against 16 float32 lanes on the CPU, program by program (`flowjax/_kernels/_backend.py`).

`import flowjax` asks XLA for 16-lane vectors for every program of the process. This
script measures, on this machine, what that choice costs or gains for each kind of work:
every program is compiled twice in one process, with
`compiler_options={"xla_cpu_prefer_vector_width": w}` for `w` = 256 (XLA's default) and
512 (an option given to a `jit` overrides the process-wide flag for that program), and
the two are timed in alternation, round after round, so that both see the same load.
The scenes are those of `flowjax bench`: the spline sum (closed-form arithmetic), the
preview's baked 128^3 lattice and culled vortices (gathers), a dense population of 4,096
vortices, and the gradient of a 60-frame trajectory loss through the spline flows (the
reverse pass).

Prints, per program, the median over the rounds of each width's time (each round's the
fastest of 2 calls) and their ratio, 512 / 256: below 1, the wide vectors are faster.

Run with `python experiments/bench_vector_width.py` (about a minute on 2 CPU cores;
`--rounds` to change the 4 rounds, `--quick` for smaller problems).
"""

import argparse
import os
import statistics
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import flowjax
from flowjax._app._bench._spline import scene
from flowjax._app._bench._turbulence import vortex_state

WIDTHS = (256, 512)


def programs(quick: bool) -> dict:
    """Label -> (one jitted function per width, its arguments)."""
    rng = np.random.default_rng(0)
    n = 20_000 if quick else 100_000
    res = 48 if quick else 128
    spline = scene()
    mean = spline + flowjax.Uniform([0.3, 0.0, 0.0])
    grid = flowjax.Grid(lower=[-1.5] * 3, upper=[1.5] * 3, shape=(res,) * 3)
    baked = flowjax.bake(mean, grid)
    turbulence = flowjax.TurbulentField(vortex_state(256, radius=(0.1, 0.25)))
    side = 16.0 ** (1.0 / 3.0)
    dense = flowjax.TurbulentField(vortex_state(4096, seed=4, radius=(0.1, 0.25), box=side))

    def points(m, lo, hi):
        return jnp.asarray(rng.uniform(lo, hi, (m, 3)).astype(np.float32))

    x_spline = points(10 * n, -1.0, 1.0)
    x_full, x_centre, x_wide = points(n, -1.5, 1.5), points(n, -1.0, 1.0), points(n, 0, side)
    x_grad = points(n // 10, -1.0, 1.0)
    params, static = eqx.partition(spline, eqx.is_inexact_array)
    target = jnp.asarray([0.5, 0.2, -0.1], jnp.float32)

    def loss(p):
        xs = flowjax.advect(eqx.combine(p, static), x_grad, 0.0, 1 / 30, 60, checkpoint=False)
        return jnp.mean(jnp.sum((xs[-1] - target) ** 2, axis=-1))

    def sample(f, x):
        return flowjax.sample(f, x)

    def frames(k):
        return lambda f, x: flowjax.advect(f, x, 0.0, 1 / 30, k, checkpoint=False)

    cases = {
        f"spline sum, sample of {10 * n} points": (sample, (spline, x_spline)),
        "baked lattice, sample over the whole box": (sample, (baked, x_full)),
        "preview, one RK4 frame over the whole box": (frames(1), (baked + turbulence, x_full)),
        "preview, 10 frames in the centre": (frames(10), (baked + turbulence, x_centre)),
        "culled 256 vortices, sample": (sample, (turbulence, x_centre)),
        "culled 4096 vortices, sample": (sample, (dense, x_wide)),
        "culled 4096 vortices, one RK4 frame": (frames(1), (dense, x_wide)),
        "spline flows, 60-frame loss": (loss, (params,)),
        "spline flows, its gradient": (jax.value_and_grad(loss), (params,)),
    }
    return {
        label: (
            {w: jax.jit(fn, compiler_options={"xla_cpu_prefer_vector_width": w}) for w in WIDTHS},
            args,
        )
        for label, (fn, args) in cases.items()
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--quick", action="store_true", help="smaller problems")
    args = parser.parse_args()
    if args.rounds < 1:
        parser.error(f"--rounds must be at least 1, got {args.rounds}")
    if jax.default_backend() != "cpu":
        parser.error(f"the vector width is a CPU option; JAX runs on {jax.default_backend()}")
    cases = programs(args.quick)
    for fns, a in cases.values():
        for fn in fns.values():
            jax.block_until_ready(fn(*a))
    times = {label: {w: [] for w in WIDTHS} for label in cases}
    for _ in range(args.rounds):
        for label, (fns, a) in cases.items():
            for w, fn in fns.items():
                best = float("inf")
                for _ in range(2):
                    start = time.perf_counter()
                    jax.block_until_ready(fn(*a))
                    best = min(best, time.perf_counter() - start)
                times[label][w].append(best)
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    print(f"{args.rounds} rounds, load average {load} at the end; median ms per call")
    print(f"{'program':46s} {'8 lanes':>9s} {'16 lanes':>9s} {'16 / 8':>7s}")
    for label, by_width in times.items():
        narrow, wide = (statistics.median(by_width[w]) for w in WIDTHS)
        print(f"{label:46s} {narrow * 1e3:9.2f} {wide * 1e3:9.2f} {wide / narrow:7.3f}")


if __name__ == "__main__":
    main()
