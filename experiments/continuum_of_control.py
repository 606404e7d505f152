"""A continuum of control: Gates (1994), section 4.6, eq. 4.19-4.20.

One 2D smoke scene run across the whole range between dynamic simulation and the
interactively modeled flow. The simulation (a buoyant plume in a closed box, free-slip
walls) is guided toward a designed flow `v_m`, a flowjax line vortex turning the plume
round the box, with weight `w`:

    u <- (1 - w) u + w v_m,   then projected divergence-free   (eq. 4.19 with c_d = 1 - w)

`w = 0` lets the simulation run free, `w = 1` follows the modeled flow exactly (the
projection of `v_m` on the grid), values between mix the two; a last run uses a weight
that varies in space (the modeled flow in the lower half only). Writes to `--out`
(default `out/continuum_of_control`):

- `continuum.png`: the smoke density at the end for each weight;
- `distance.png` and `numbers.txt`: the distance between the simulated velocity and the
  modeled flow projected on the box, `P(v_m)` (relative rms over the faces, last
  frame), against `w`; the distance to `v_m` itself; the largest divergence of each run.

    python experiments/continuum_of_control.py --out out/continuum_of_control
"""

import argparse
import pathlib

import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import flowjax

FPS = 30
WEIGHTS = (0.0, 0.05, 0.2, 0.5, 1.0)


def designed_flow() -> flowjax.AbstractField:
    # A vortex about the z axis through the box centre: divergence-free, in the plane.
    return flowjax.LineVortex(
        jnp.array([0.5, 0.5, 0.0]), jnp.array([0.0, 0.0, 1.0]), 0.08, core_radius=0.25
    )


def build(n: int, weight) -> flowjax.Simulation:
    grid = flowjax.MACGrid([0.0, 0.0], [1.0, 1.0], (n, n))
    guidance = None if weight is None else flowjax.Guidance(designed_flow(), weight=weight)
    return flowjax.Simulation(
        grid,
        flowjax.Boundary.closed(2, "free-slip"),
        sources=flowjax.SmokeSource(
            flowjax.Sphere(jnp.array([0.5, 0.15, 0.0]), 0.06), density=2.0, temperature=5.0
        ),
        buoyancy=flowjax.Buoyancy(alpha=0.1, beta=0.5),
        guidance=guidance,
    )


def distance(sim: flowjax.Simulation, faces, project: bool) -> float:
    """Relative rms distance over the faces to `v_m`, or with `project` to its projection
    `P(v_m)` (the modeled flow as the box's walls allow it: a vortex near a wall has a
    normal component there, which no flow in the box can have)."""
    target = sim.sample_faces(designed_flow())
    if project:
        target = sim.project(target)
    num = sum(float(jnp.sum((a - b) ** 2)) for a, b in zip(faces, target))
    den = sum(float(jnp.sum(b**2)) for b in target)
    return float(np.sqrt(num / den))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/continuum_of_control")
    parser.add_argument("--n", type=int, default=64)
    parser.add_argument("--seconds", type=float, default=3.0)
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n_frames = max(int(round(args.seconds * FPS)), 2)

    runs = [(f"w = {w:g}", w) for w in WEIGHTS]
    runs.append(("w = 1 below y = 1/2", lambda x, t: (x[1] < 0.5).astype(x.dtype)))
    results = []
    for label, w in runs:
        sim = build(args.n, w)
        record = flowjax.simulate(sim, sim.init(), n_steps=n_frames, dt=1.0 / FPS)
        results.append((label, w, sim, record))
    # The free run without any guidance term, to compare with w = 0.
    free = build(args.n, None)
    free_record = flowjax.simulate(free, free.init(), n_steps=n_frames, dt=1.0 / FPS)

    fig, axes = plt.subplots(1, len(results), figsize=(2.6 * len(results), 2.9))
    for ax, (label, _, _, record) in zip(axes, results):
        ax.imshow(np.asarray(record.density[-1]).T, origin="lower", extent=(0, 1, 0, 1),
                  cmap="magma", vmin=0.0)  # fmt: skip
        ax.set_title(label, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("from free simulation (left) to the modeled flow (right)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "continuum.png", dpi=110)
    plt.close(fig)

    lines = [
        "run                    |u - P(v_m)|  |u - v_m|  (relative rms)  max |div u| h  status"
    ]
    dists = []
    for label, w, sim, record in results:
        d = distance(sim, record.state.velocity, project=True)
        d_raw = distance(sim, record.state.velocity, project=False)
        if not callable(w):
            dists.append(d)
        lines.append(
            f"{label:22s} {d:10.2e}  {d_raw:9.4f}   {float(jnp.max(record.divergence)):.2e}   "
            f"{flowjax.SimulationStatus(int(record.status)).name}"
        )
    # The guided run is another compiled program than the free one, so it may round a
    # step differently (XLA promises no bit-identity across programs): round-off it is.
    free_u, guided_u = free_record.state.velocity, results[0][3].state.velocity
    scale = max(float(jnp.max(jnp.abs(b))) for b in free_u)
    rel = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(guided_u, free_u)) / scale
    same = rel <= 64 * float(jnp.finfo(free_u[0].dtype).eps)
    lines.append(
        f"w = 0 equals the unguided run to round-off: {same} (max difference {rel:.1e} of max |u|)"
    )
    sim1, record1 = results[WEIGHTS.index(1.0)][2], results[WEIGHTS.index(1.0)][3]
    projected = sim1.project(sim1.sample_faces(designed_flow(), record1.state.time))
    gap = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(record1.state.velocity, projected))
    lines.append(f"w = 1: max |u - P(v_m)| = {gap:.2e} (the projection of the modeled flow)")
    text = "\n".join(lines) + "\n"
    (out / "numbers.txt").write_text(text)
    print(text, end="")

    fig, ax = plt.subplots(figsize=(4.2, 3.2))
    ax.plot(WEIGHTS, dists, "o-")
    ax.set_xlabel("guidance weight w")
    ax.set_ylabel("relative rms distance to P(v_m)")
    ax.set_yscale("symlog", linthresh=1e-6)
    ax.set_title("continuum of control (eq. 4.19)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "distance.png", dpi=110)
    plt.close(fig)
    return dists


if __name__ == "__main__":
    main()
