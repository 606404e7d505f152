"""A rock in a river: turbulence born behind an obstacle and carried downstream.

Gates (1994), section 4.5: "it is unclear how to use [FFT turbulence] to create an
animation of a rock in a river creating turbulent motion that diffuses downstream". Here
the mean flow is the potential flow past a sphere (a uniform stream plus a dipole of
moment `-U a^3 / 2`, `flowjax.flow_around_sphere`), and a turbulent source just behind the
rock emits vortex blobs that the mean flow carries away; they grow as they go, so the
turbulence is localized behind the rock and spreads downstream. Dye is injected upstream
along a line across the stream, and the streaks show the wake.

    v = v_mean + c_t v_t,   v_t = flowjax.TurbulentFlow(vortex history)   (eq. 4.19)

Writes a few PNG frames (top view), a strip of frames and a GIF to `--out` (default
`out/rock_in_river`).

    python experiments/rock_in_river.py --out out/rock_in_river
"""

import argparse
import pathlib
import time

import imageio.v2 as imageio
import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle

import flowjax

FPS = 30
U = 1.0  # free-stream speed, along +x
A = 0.5  # rock radius
X_IN, X_OUT, HALF_WIDTH = -2.5, 6.0, 1.6  # the frame shows x in [X_IN, X_OUT], |y| <= HALF_WIDTH
N_STREAKS = 11


def mean_flow() -> flowjax.AbstractField:
    # Uniform + Dipole with moment -U a^3 / 2: the exact potential flow past the rock.
    return flowjax.flow_around_sphere([0.0, 0.0, 0.0], A, [U, 0.0, 0.0])


def build_scene(seed: int, duration: float):
    mean = mean_flow()
    turbulence = flowjax.TurbulentSource(
        # Just behind the rock, clear of it: the rear stagnation point is at x = A.
        flowjax.Box([A + 0.15, -0.45, -0.15], [A + 0.55, 0.45, 0.15]),
        rate=12.0,
        lifetime=flowjax.UniformRange(3.0, 5.0),
        spectrum=flowjax.KolmogorovSpectrum(k_min=3.0, k_max=10.0, velocity=0.5),
        # Mostly vertical axes of both senses, like the eddies of a wake seen from above.
        axis=flowjax.AxisDistribution([0.0, 0.0, 1.0], concentration=20.0, symmetric=True),
        growth=2.5,  # the wake widens downstream
        fade_in=0.15,
        fade_out=0.4,
    )
    n_steps = int(round(duration * FPS))
    key_turb, key_dye = jax.random.split(jax.random.key(seed))
    states = flowjax.simulate_turbulence(
        turbulence, mean, key_turb, 0.0, 1.0 / FPS, n_steps, capacity=96
    )
    field = mean + 1.0 * flowjax.TurbulentFlow(states)
    lifetime = (X_OUT - X_IN) / U + 1.0
    dye = [
        flowjax.PointEmitter([X_IN, y, 0.0], rate=45.0, lifetime=lifetime)
        for y in np.linspace(-0.9, 0.9, N_STREAKS)
    ]
    frames = flowjax.simulate_particles(
        field,
        dye,
        key_dye,
        0.0,
        1.0 / FPS,
        n_steps,
        capacity=int(N_STREAKS * 45 * (lifetime + 0.5)),
        bounds=([X_IN - 0.5, -3.0, -2.0], [X_OUT + 0.5, 3.0, 2.0]),
    )
    return states, frames


def render(ax, states, frames, k: int, show_vortices: bool = True) -> None:
    ax.set_facecolor("#0b2239")
    alive = np.asarray(frames.alive[k])
    pos = np.asarray(frames.positions[k])[alive]
    which = np.asarray(frames.emitter[k])[alive]
    colors = plt.get_cmap("cool")(which / max(N_STREAKS - 1, 1))
    ax.scatter(pos[:, 0], pos[:, 1], s=1.2, c=colors, linewidths=0, alpha=0.8)
    if show_vortices:
        v_alive = np.asarray(states.alive[k])
        centres = np.asarray(states.position[k])[v_alive]
        radii = np.asarray(states.current_radius()[k])[v_alive]
        for c, r in zip(centres, radii):
            ax.add_patch(Circle((c[0], c[1]), r, fill=False, lw=0.4, ec="w", alpha=0.25))
    ax.add_patch(Circle((0.0, 0.0), A, color="#8a7f72", zorder=3))
    ax.set_xlim(X_IN, X_OUT)
    ax.set_ylim(-HALF_WIDTH, HALF_WIDTH)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def frame_image(states, frames, k: int) -> np.ndarray:
    fig, ax = plt.subplots(figsize=(6.4, 2.4), dpi=100)
    fig.subplots_adjust(0, 0, 1, 1)
    render(ax, states, frames, k)
    ax.text(
        0.01,
        0.96,
        f"t = {k / FPS:.1f} s",
        color="w",
        fontsize=7,
        transform=ax.transAxes,
        va="top",
    )
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return image


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out/rock_in_river"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=9.0, help="seconds of animation")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    start = time.perf_counter()
    states, frames = build_scene(args.seed, args.duration)
    jax.block_until_ready(frames.positions)
    n = frames.positions.shape[0]
    print(
        f"simulated {n - 1} frames in {time.perf_counter() - start:.1f} s: up to "
        f"{int(np.max(states.num_alive()))} vortices ({int(states.spawned[-1])} born, "
        f"{int(states.overflow[-1])} dropped), up to {int(np.max(frames.alive.sum(-1)))} "
        f"dye particles ({int(frames.nonfinite[-1])} removed for a non-finite velocity)"
    )

    picks = [int(round(t * FPS)) for t in np.linspace(args.duration / 2, args.duration, 3)]
    picks = [min(k, n - 1) for k in picks]
    for k in picks:
        imageio.imwrite(args.out / f"frame_{k:04d}.png", frame_image(states, frames, k))

    fig, axes = plt.subplots(len(picks), 1, figsize=(6.4, 2.3 * len(picks)), dpi=120)
    for ax, k in zip(axes, picks):
        render(ax, states, frames, k)
        ax.set_title(f"t = {k / FPS:.1f} s", fontsize=8)
    fig.suptitle("A rock in a river: turbulence carried downstream (top view)", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out / "strip.png")
    plt.close(fig)

    # Every third frame, 100 ms each: real time at 30 frames per second.
    gif_frames = [frame_image(states, frames, k) for k in range(0, n, 3)]
    imageio.mimsave(args.out / "rock_in_river.gif", gif_frames, duration=3000 / FPS, loop=0)
    print(
        f"wrote {len(picks)} frames, strip.png and rock_in_river.gif to {args.out} "
        f"({time.perf_counter() - start:.1f} s in all)"
    )


if __name__ == "__main__":
    main()
