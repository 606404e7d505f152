"""Smoke from a recently extinguished candle: Gates (1994), section 4.5 and figure 4.9.

A uniform upward mean flow carries smoke particles released at the bottom of the frame.
Part of the way up, a turbulent source emits vortex blobs (sizes from a Kolmogorov
spectrum) that the same mean flow carries upwards, so the rising plume is laminar below
the source and breaks up into swirls above it, as in the thesis's figure:

    v = v_mean + c_t v_t,   v_t = flowjax.TurbulentFlow(vortex history)   (eq. 4.19)

Writes a few PNG frames, a strip of frames side by side (like figure 4.9) and a GIF to
`--out` (default `out/candle_smoke`).

    python experiments/candle_smoke.py --out out/candle_smoke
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
RISE = 0.6  # mean upward speed (scene units per second)
SOURCE_HEIGHT = 1.0  # height of the turbulent source
TOP = 4.0  # the frame shows 0 <= z <= TOP


def build_scene(seed: int, duration: float):
    mean = flowjax.Uniform([0.0, 0.0, RISE])
    turbulence = flowjax.TurbulentSource(
        flowjax.Sphere(center=[0.0, 0.0, SOURCE_HEIGHT], radius=0.12),
        rate=14.0,
        lifetime=flowjax.UniformRange(2.0, 3.5),
        # Radii 1/k from 0.06 to 0.25; peak swirl speed 0.45 for the largest, ~k^-1/3 below.
        spectrum=flowjax.KolmogorovSpectrum(k_min=4.0, k_max=16.0, velocity=0.45),
        growth=2.0,  # eddies spread as they rise
        fade_in=0.3,
        fade_out=0.5,
    )
    n_steps = int(round(duration * FPS))
    key_turb, key_smoke = jax.random.split(jax.random.key(seed))
    states = flowjax.simulate_turbulence(
        turbulence, mean, key_turb, 0.0, 1.0 / FPS, n_steps, capacity=96
    )
    field = mean + 1.0 * flowjax.TurbulentFlow(states)
    smoke = flowjax.SphereEmitter([0.0, 0.0, 0.05], 0.03, rate=700.0, lifetime=TOP / RISE + 1)
    frames = flowjax.simulate_particles(
        field,
        smoke,
        key_smoke,
        0.0,
        1.0 / FPS,
        n_steps,
        capacity=int(700 * (TOP / RISE + 1.5)),
        bounds=([-2.0, -2.0, -0.5], [2.0, 2.0, TOP + 0.5]),
    )
    return states, frames


def render(ax, states, frames, k: int, show_vortices: bool = True) -> None:
    ax.set_facecolor("black")
    alive = np.asarray(frames.alive[k])
    pos = np.asarray(frames.positions[k])[alive]
    age = np.asarray(frames.ages[k])[alive]
    # Smoke thins as it rises: older particles are fainter.
    alpha = np.clip(1.0 - age / (TOP / RISE + 1.0), 0.05, 1.0) * 0.5
    colors = np.zeros((pos.shape[0], 4))
    colors[:, :3] = 0.92
    colors[:, 3] = alpha
    ax.scatter(pos[:, 0], pos[:, 2], s=1.0, c=colors, linewidths=0)
    if show_vortices:
        v_alive = np.asarray(states.alive[k])
        centres = np.asarray(states.position[k])[v_alive]
        radii = np.asarray(states.current_radius()[k])[v_alive]
        for c, r in zip(centres, radii):
            ax.add_patch(Circle((c[0], c[2]), r, fill=False, lw=0.4, ec="tab:orange", alpha=0.35))
    ax.axhline(SOURCE_HEIGHT, color="tab:orange", lw=0.5, ls=":", alpha=0.6)
    ax.set_xlim(-1.2, 1.2)
    ax.set_ylim(0.0, TOP)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def frame_image(states, frames, k: int) -> np.ndarray:
    fig, ax = plt.subplots(figsize=(2.4, 4.0), dpi=100)
    fig.subplots_adjust(0, 0, 1, 1)
    render(ax, states, frames, k)
    ax.text(
        0.03, 0.97, f"t = {k / FPS:.1f} s", color="w", fontsize=7, transform=ax.transAxes, va="top"
    )
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return image


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out/candle_smoke"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=8.0, help="seconds of animation")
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
        "smoke particles"
    )

    picks = [int(round(t * FPS)) for t in np.linspace(args.duration / 4, args.duration, 4)]
    picks = [min(k, n - 1) for k in picks]
    for k in picks:
        imageio.imwrite(args.out / f"frame_{k:04d}.png", frame_image(states, frames, k))

    # Frames side by side, as in figure 4.9.
    fig, axes = plt.subplots(1, len(picks), figsize=(2.0 * len(picks), 3.6), dpi=120)
    for ax, k in zip(axes, picks):
        render(ax, states, frames, k)
        ax.set_title(f"t = {k / FPS:.1f} s", fontsize=8)
    fig.suptitle("Turbulent flow (Gates 1994, fig. 4.9): candle smoke", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out / "strip.png")
    plt.close(fig)

    # Every third frame, 100 ms each: real time at 30 frames per second.
    gif_frames = [frame_image(states, frames, k) for k in range(0, n, 3)]
    imageio.mimsave(args.out / "candle_smoke.gif", gif_frames, duration=3000 / FPS, loop=0)
    print(
        f"wrote {len(picks)} frames, strip.png and candle_smoke.gif to {args.out} "
        f"({time.perf_counter() - start:.1f} s in all)"
    )


if __name__ == "__main__":
    main()
