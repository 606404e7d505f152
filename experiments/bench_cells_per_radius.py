"""One against two cells per largest radius for culled turbulence (`default_cells_per_radius`).

The table of overlapped cells (`flowjax/_kernels/_cull.py`) cuts space into cells of the
largest radius over `s`. Two cells per radius list about half as many vortices per cell,
so each point reads a shorter window, but every vortex is a candidate in 125 cells
instead of 27, so the build lists 4.6 times the candidate pairs. This script measures
which costs less for a `sample` (the table built and read once, what `flowjax.sample`
and one `advect` call do) of 100,000 points filling a box with vortices of radius
0.1-0.25 at the density of 256 per unit volume, for populations of 256 to 4,096 slots:
the check behind `default_cells_per_radius` (two cells per radius up to 512 slots, one
beyond).

Both settings are compiled in one process and timed in alternation, round after round
(each round's figure the fastest of 3 calls), so that both see the same load. Prints,
per population, the median time of each and the median of the per-round ratios, two
cells per radius over one: above 1, one cell per radius is faster. Each table's
`cell_capacity` is sized to its population as `flowjax.TurbulentField` sizes it.

Run with `python experiments/bench_cells_per_radius.py` (about a minute on 2 CPU cores;
`--rounds` to change the 7 rounds, `--slots` for other populations).
"""

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import flowjax  # noqa: F401  (the process-wide CPU settings, as users run)
from flowjax._app._bench._turbulence import vortex_state
from flowjax._kernels import _cull
from flowjax._turbulence._population import _vortices


def programs(slots: int, points: int) -> dict:
    """`s` -> a call of `sample`'s work (build and read) for `slots` vortices."""
    side = (slots / 256) ** (1.0 / 3.0)
    state = vortex_state(slots, seed=4, radius=(0.1, 0.25), box=side)
    vortices = _vortices(state, state.age, state.position)
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.uniform(0.0, side, (points, 3)).astype(np.float32))
    out = {}
    for s in (1, 2):
        most, _ = _cull.table_occupancy(
            np.asarray(vortices[0]),
            np.asarray(vortices[2]),
            np.asarray(state.alive),
            cell_capacity=_cull.DEFAULT_CELL_CAPACITY,
            cells_per_radius=s,
        )
        capacity = _cull.fitting_cell_capacity(most)

        @jax.jit
        def sample(x, *v, capacity=capacity, s=s, alive=state.alive):
            table = _cull.build_table(*v, cell_capacity=capacity, active=alive, cells_per_radius=s)
            return _cull.table_velocities(table, x)

        out[s] = lambda f=sample: f(x, *vortices)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--slots", type=int, nargs="+", default=[256, 512, 1024, 2048, 4096])
    parser.add_argument("--points", type=int, default=100_000)
    args = parser.parse_args()
    runs = {(c, s): f for c in args.slots for s, f in programs(c, args.points).items()}
    for f in runs.values():
        jax.block_until_ready(f())
    times = {k: [] for k in runs}
    for _ in range(args.rounds):
        for k, f in runs.items():
            best = float("inf")
            for _ in range(3):
                t0 = time.perf_counter()
                jax.block_until_ready(f())
                best = min(best, time.perf_counter() - t0)
            times[k].append(best)
    print(f"{args.points} points, medians of {args.rounds} rounds")
    print(f"{'slots':>6} {'s=1 (ms)':>9} {'s=2 (ms)':>9} {'s=2 / s=1':>10}  default")
    for c in args.slots:
        one, two = (statistics.median(times[c, s]) * 1e3 for s in (1, 2))
        ratio = statistics.median(a / b for a, b in zip(times[c, 2], times[c, 1]))
        print(
            f"{c:>6} {one:>9.2f} {two:>9.2f} {ratio:>10.2f}  s={_cull.default_cells_per_radius(c)}"
        )


if __name__ == "__main__":
    main()
