"""The cost of evaluating a stored run, against a steady trilinear lattice, in the same run.

`flowjax.sample` of 10^5 random points of the unit cube through

- a steady `flowjax.GridField` on 65^3 nodes (the baseline: one trilinear lookup);
- a two-frame 64^3 MAC `flowjax.SimulatedField` with `method="linear"` (three components,
  each on its own faces, two frames blended in time);
- the same record with `method="curl"` (the curl of a Catmull-Rom vector potential:
  exactly divergence-free, a 4^3 stencil per potential component).

Prints milliseconds per call (best of `--repeats`) and each one's ratio to the baseline
(>1: slower than the baseline). Run with `python experiments/bench_simulated_field.py`
(under a minute on 2 CPU cores); `--quick` uses a 16^3 record and 10^4 points.
"""

import argparse
import time

import jax.numpy as jnp
import numpy as np

import flowjax


def best_of(fn, repeats: int) -> float:
    fn().block_until_ready()  # compile
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn().block_until_ready()
        times.append(time.perf_counter() - t)
    return min(times)


def run(n: int, n_points: int, repeats: int) -> list[dict]:
    rng = np.random.default_rng(0)
    faces = tuple(
        rng.normal(size=(2, *(n + 1 if a == d else n for a in range(3)))).astype(np.float32)
        for d in range(3)
    )
    box = (np.zeros(3), np.ones(3))
    grid = flowjax.Grid(*box, (n + 1,) * 3)
    fields = {
        "GridField (steady, trilinear)": flowjax.GridField(
            grid, jnp.asarray(rng.normal(size=(n + 1,) * 3 + (3,)), jnp.float32)
        ),
        "SimulatedField linear (2 frames)": flowjax.SimulatedField.from_staggered(
            *box, [0.0, 1.0], faces
        ),
        "SimulatedField curl (2 frames)": flowjax.SimulatedField.from_staggered(
            *box, [0.0, 1.0], faces, method="curl"
        ),
    }
    points = jnp.asarray(rng.uniform(size=(n_points, 3)), jnp.float32)
    rows = []
    for name, field in fields.items():
        seconds = best_of(lambda f=field: flowjax.sample(f, points, 0.5), repeats)
        rows.append({"name": name, "ms": 1e3 * seconds})
    base = rows[0]["ms"]
    for r in rows:
        r["ratio"] = r["ms"] / base
    return rows


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a 16^3 record, 10^4 points")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    n, n_points = (16, 10_000) if args.quick else (64, 100_000)
    rows = run(n, n_points, args.repeats)
    print(f"{n_points} points, {n}^3 cells")
    for r in rows:
        print(f"{r['name']:36s} {r['ms']:8.1f} ms   {r['ratio']:5.2f} x the GridField time")
    return rows


if __name__ == "__main__":
    main()
