"""A buoyant 3D smoke plume from the grid solver: Gates (1994), sections 1.2.3 and 4.6.

A hot, smoky sphere near the floor of a closed box (free-slip walls) emits density and
heat; Boussinesq buoyancy lifts the hot smoke, the flow is advected with MacCormack and
projected divergence-free by the DCT pressure solve each step (dt = 1/30 s, split into
substeps where the CFL number would pass 5). Writes to
`--out` (default `out/smoke_plume`):

- `plume.png`: the density integrated along y (a volume projection) at a few times,
  and a vertical slice through the centre at the last frame;
- `numbers.txt`: the time per step, the largest CFL number, the divergence, the height
  of the plume's centroid per frame.

    python experiments/smoke_plume.py --out out/smoke_plume        # 64^3, 3 s
    python experiments/smoke_plume.py --n 24 --seconds 0.5 --out /tmp/plume   # quick
"""

import argparse
import pathlib
import time

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import flowjax

FPS = 30


def build(n: int) -> flowjax.Simulation:
    grid = flowjax.MACGrid([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], (n, n, n))
    source = flowjax.SmokeSource(
        flowjax.Sphere(jnp.array([0.5, 0.5, 0.12]), 0.07), density=2.0, temperature=4.0
    )
    return flowjax.Simulation(
        grid,
        flowjax.Boundary.closed(3, "free-slip"),
        sources=source,
        buoyancy=flowjax.Buoyancy(alpha=0.2, beta=0.5, ambient=0.0),
        advection="maccormack",
        # The hot column keeps accelerating; split a step where it would move the smoke
        # more than 5 cells, rather than let back-traces skip cells.
        cfl="substep",
        max_substeps=4,
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/smoke_plume")
    parser.add_argument("--n", type=int, default=64, help="cells per axis")
    parser.add_argument("--seconds", type=float, default=3.0)
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    sim = build(args.n)
    n_frames = max(int(round(args.seconds * FPS)), 4)
    state = sim.init()
    start = time.perf_counter()
    record = flowjax.simulate(sim, state, n_steps=n_frames, dt=1.0 / FPS, checkpoint=False)
    jax.block_until_ready(record.density)
    first = time.perf_counter() - start
    # Time the steps again, compiled.
    start = time.perf_counter()
    jax.block_until_ready(
        flowjax.simulate(sim, state, n_steps=n_frames, dt=1.0 / FPS, checkpoint=False).density
    )
    per_step = (time.perf_counter() - start) / n_frames

    density = np.asarray(record.density)  # (T, n, n, n)
    z = (np.arange(args.n) + 0.5) / args.n
    mass = density.sum(axis=(1, 2, 3))
    height = (density.sum(axis=(1, 2)) @ z) / np.maximum(mass, 1e-12)
    picks = np.unique(np.linspace(n_frames // 4, n_frames, 4).astype(int))
    fig, axes = plt.subplots(1, len(picks) + 1, figsize=(3.0 * (len(picks) + 1), 3.4))
    for ax, k in zip(axes, picks):
        projection = density[k].sum(axis=1).T / args.n  # integrate along y
        ax.imshow(projection, origin="lower", extent=(0, 1, 0, 1), cmap="magma")
        ax.set_title(f"t = {float(record.times[k]):.2f} s")
        ax.set_xticks([])
        ax.set_yticks([])
    ax = axes[-1]
    ax.imshow(density[-1][:, args.n // 2, :].T, origin="lower", extent=(0, 1, 0, 1), cmap="magma")
    ax.set_title("slice y = 1/2")
    ax.set_xticks([])
    ax.set_yticks([])
    fig.suptitle(f"buoyant smoke plume, {args.n}^3 cells, dt = 1/{FPS} s (volume projections)")
    fig.tight_layout()
    fig.savefig(out / "plume.png", dpi=110)
    plt.close(fig)

    lines = [
        f"grid {args.n}^3, {n_frames} steps of dt = 1/{FPS} s",
        f"first run (with compilation): {first:.1f} s; time per step: {1000 * per_step:.1f} ms",
        f"largest CFL number: {float(np.max(record.cfl)):.3f}",
        f"largest |div u| * h: {float(np.max(record.divergence)):.2e}",
        f"status: {flowjax.SimulationStatus(int(record.status)).name}",
        "frame  t  smoke mass  centroid height",
    ]
    for k in range(0, n_frames + 1, max(n_frames // 10, 1)):
        lines.append(f"{k:4d} {float(record.times[k]):5.2f} {mass[k]:10.4g} {height[k]:8.4f}")
    text = "\n".join(lines) + "\n"
    (out / "numbers.txt").write_text(text)
    print(text, end="")
    return record


if __name__ == "__main__":
    main()
