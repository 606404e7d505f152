"""Scaling plots: how the cost of flowjax's hot paths grows with problem size.

Four curves, each the wall time of one jitted call (the fastest of a few, after a warm-up
call that compiles), written as `docs/images/scaling_*.png` and `out/scaling.json`:

- particles: one RK4 frame through 8 spline flows, against the number of particles;
- primitives: sampling 100,000 points, against the number of spline flows (24 nodes each);
- vortices: sampling 100,000 points among vortices in the unit box plus more far away,
  against the total number of vortices, culled (cell table) and dense;
- grid size: baking the 8 spline flows on an `n^3` lattice, against `n^3`.

Run: `python experiments/scaling_plots.py [--quick]`. Timings on a shared machine are
noisy; the slopes (log-log) are what the plots show.
"""

import argparse
import json
import os

import jax.numpy as jnp
import numpy as np

import flowjax
from flowjax._app._bench._common import best_time, block
from flowjax._app._bench._spline import scene
from flowjax._app._bench._turbulence import vortex_state
from flowjax._files._atomic import atomic_write_bytes


def timed(fn):
    block(fn())
    return best_time(lambda: block(fn()), 2)


def particles(sizes):
    field = scene()
    rng = np.random.default_rng(0)
    out = []
    for n in sizes:
        x = jnp.asarray(rng.uniform(-1, 1, (n, 3)), jnp.float32)
        out.append(timed(lambda x=x: flowjax.advect(field, x, 0.0, 1 / 30, 1, checkpoint=False)))
    return out


def primitives(counts, n=100_000):
    x = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (n, 3)), jnp.float32)
    out = []
    for c in counts:
        field = scene(n_splines=c)
        out.append(timed(lambda f=field: flowjax.sample(f, x)))
    return out


def vortices(counts, n=100_000):
    x = jnp.asarray(np.random.default_rng(2).uniform(0, 1, (n, 3)), jnp.float32)
    culled, dense = [], []
    for c in counts:
        state = vortex_state(min(c, 256), max(c - 256, 0), seed=c)
        culled.append(
            timed(lambda s=state: flowjax.sample(flowjax.TurbulentField(s, cull=True), x))
        )
        dense.append(
            timed(lambda s=state: flowjax.sample(flowjax.TurbulentField(s, cull=False), x))
        )
    return culled, dense


def grids(sizes):
    field = scene()
    out = []
    for m in sizes:
        grid = flowjax.Grid(lower=[-1.5] * 3, upper=[1.5] * 3, shape=(m, m, m))
        out.append(timed(lambda g=grid: flowjax.bake(field, g).values))
    return out


def plot(path, xs, series, xlabel, title):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.0, 3.6), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for label, ys in series.items():
        ax.loglog(xs, ys, "o-", label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("seconds per call")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(path, buf.getvalue())


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer, smaller sizes")
    parser.add_argument("--out", default="docs/images")
    args = parser.parse_args(argv)
    q = args.quick
    sizes = [1_000, 10_000, 100_000] if q else [1_000, 10_000, 100_000, 1_000_000]
    counts = [1, 4, 16] if q else [1, 2, 4, 8, 16, 32]
    vcounts = [64, 256, 1024] if q else [64, 256, 1024, 4096]
    gsizes = [16, 32, 48] if q else [16, 32, 64, 128]
    n_pts = 20_000 if q else 100_000

    results = {}
    results["particles"] = dict(x=sizes, flowjax=particles(sizes))
    results["primitives"] = dict(x=counts, flowjax=primitives(counts, n_pts))
    culled, dense = vortices(vcounts, n_pts)
    results["vortices"] = dict(x=vcounts, culled=culled, dense=dense)
    results["grid"] = dict(x=[m**3 for m in gsizes], flowjax=grids(gsizes))
    labels = {
        "particles": ("particles", "one RK4 frame, 8 spline flows"),
        "primitives": ("spline flows (24 nodes each)", f"sampling {n_pts:,} points"),
        "vortices": ("vortices (256 near, the rest far)", f"turbulence at {n_pts:,} points"),
        "grid": ("lattice nodes", "baking 8 spline flows"),
    }
    for name, data in results.items():
        series = {k: v for k, v in data.items() if k != "x"}
        xlabel, title = labels[name]
        plot(os.path.join(args.out, f"scaling_{name}.png"), data["x"], series, xlabel, title)
        print(name, {k: [f"{t:.3g}" for t in v] for k, v in series.items()})
    atomic_write_bytes("out/scaling.json", json.dumps(results, indent=2).encode())
    return results


if __name__ == "__main__":
    main()
