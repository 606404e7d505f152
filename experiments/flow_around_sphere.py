"""Flow around an object: Gates (1994), section 5.3 and figure 5.1.

Flow around objects simulated with point primitives (section 4.3): two bodies whose
potential flow is exact, each shown as the thesis's FLOW program showed flows (section
5.1.2), with particle traces from a disc upstream and a grid of vector arrows:

- a sphere of radius `a` in a uniform stream `U`: `flowjax.flow_around_sphere`, a
  `flowjax.Uniform` plus a `flowjax.Dipole` of moment `-U a^3 / 2`;
- a Rankine ovoid (the 3D Rankine oval of section 5.3): `flowjax.rankine_body`, a
  uniform stream plus a source and an equal sink on the stream axis, sized with
  `flowjax.rankine_body_parameters` and drawn with `flowjax.rankine_body_radius`.

Top row: 3D particle traces (`flowjax.viz.streamlines` from a disc normal to the flow,
upstream of the body) around the body. Bottom row: the symmetry plane `z = 0`, coloured by
the speed over `U`, with the in-plane streamlines and the arrow grid, and the body's
outline.

It also prints an accuracy check against the textbook solution: on the sphere the normal
velocity must vanish and the speed be `(3/2) U sin(theta)` (so `1.5 U` on the equator); on
the Rankine body the normal velocity must vanish too; and no particle trace may enter
either body.

    python experiments/flow_around_sphere.py --out out/flow_around_sphere
"""

import argparse
import pathlib
import time

import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Polygon
from matplotlib.path import Path

import flowjax

U = 1.0  # free-stream speed, along +x
A = 0.5  # sphere radius
HALF_LENGTH, RADIUS = 0.9, 0.4  # the Rankine ovoid's size
EXTENT = (-2.0, 2.0, -1.25, 1.25)  # the symmetry-plane panels: x, then y
UPSTREAM = -2.6  # where the disc of seeds sits
DPI = 100


def sphere_check(flow) -> dict[str, float]:
    # The exact solution: no flow through the surface, |v| = 1.5 U sin(theta) on it.
    n = 4000
    k = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * k / n)  # theta from the upstream (-x) axis, equal areas
    azimuth = np.pi * (3.0 - np.sqrt(5.0)) * k
    normals = np.stack(
        [-np.cos(polar), np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth)], 1
    )
    v = np.asarray(flowjax.sample(flow, jnp.asarray(A * normals, jnp.float32)))
    speed = np.linalg.norm(v, axis=1)
    phi = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    equator = A * np.stack([np.zeros_like(phi), np.cos(phi), np.sin(phi)], 1)
    v_eq = np.asarray(flowjax.sample(flow, jnp.asarray(equator, jnp.float32)))
    return {
        "normal": float(np.max(np.abs(np.sum(v * normals, axis=1))) / U),
        "surface": float(np.max(np.abs(speed - 1.5 * U * np.sin(polar))) / U),
        "equator": float(np.mean(np.linalg.norm(v_eq, axis=1)) / U),
        "equator_spread": float(np.ptp(np.linalg.norm(v_eq, axis=1)) / U),
    }


def rankine_check(flow, strength, separation) -> float:
    # The body is the stream surface psi = 0 of the textbook Stokes stream function
    # psi = U rho^2 / 2 - m ((z + d) / r1 - (z - d) / r2) (source at z = -d, sink at +d),
    # so its normal is grad psi, written out here in float64 independently of flowjax.
    # The surface points are flowjax's solved profile (float32 bisection).
    m, d = float(strength), 0.5 * float(separation)
    z = np.linspace(-0.98, 0.98, 197) * HALF_LENGTH
    rho = np.asarray(flowjax.rankine_body_radius(U, strength, separation, z), np.float64)
    r1, r2 = np.hypot(rho, z + d), np.hypot(rho, z - d)
    dpsi_drho = U * rho + m * rho * ((z + d) / r1**3 - (z - d) / r2**3)
    dpsi_dz = -m * rho**2 * (1.0 / r1**3 - 1.0 / r2**3)
    phi = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    points = np.stack([zz, rho[:, None] * np.cos(pp), rho[:, None] * np.sin(pp)], -1)
    normals = np.stack(
        np.broadcast_arrays(
            dpsi_dz[:, None], dpsi_drho[:, None] * np.cos(pp), dpsi_drho[:, None] * np.sin(pp)
        ),
        -1,
    )
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    v = np.asarray(flowjax.sample(flow, jnp.asarray(points.reshape(-1, 3), jnp.float32)))
    return float(np.max(np.abs(np.sum(v * normals.reshape(-1, 3), axis=1))) / U)


def inside_depth(lines: np.ndarray, radius_at) -> float:
    # How far the deepest trace point lies inside the body, as a fraction of its radius
    # (0 if none enters). The trace along the axis ends at the front stagnation point,
    # where the direction of v / |v| flips and the trace jitters by one step about it:
    # it is left out.
    off_axis = np.linalg.norm(lines[:, 0, 1:], axis=1) > 1e-6
    pts = lines[off_axis].reshape(-1, 3)
    rho = np.linalg.norm(pts[:, 1:], axis=1)
    depth = (radius_at(pts[:, 0]) - rho) / radius_at(np.zeros(1))[0]
    return float(max(0.0, np.max(depth)))


def hide_behind(lines: np.ndarray, radius_at, view: tuple[float, float]) -> np.ndarray:
    # matplotlib's 3D axes sort whole artists, not pixels, so a trace behind the body
    # would be drawn over it: blank out (NaN) the trace points that a ray towards the
    # camera (orthographic, along `view` = (elevation, azimuth)) finds hidden by the body.
    elev, azim = np.radians(view)
    eye = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    s = np.linspace(0.0, 3.0, 121)
    ray = lines[..., None, :] + s[:, None] * eye
    rho = np.linalg.norm(ray[..., 1:], axis=-1)
    hidden = np.any(rho < radius_at(ray[..., 0]), axis=-1)
    return np.where(hidden[..., None], np.nan, lines)


def traces_panel(ax, lines, profile_z, profile_r, title):
    # The body first and the traces over it, with the hidden parts of the traces removed.
    view = (20.0, -58.0)
    ax.computed_zorder = False
    phi = np.linspace(0.0, 2.0 * np.pi, 49)
    zz, pp = np.meshgrid(profile_z, phi, indexing="ij")
    rr = np.broadcast_to(profile_r[:, None], zz.shape)
    ax.plot_surface(
        zz, rr * np.cos(pp), rr * np.sin(pp), color="0.8", shade=True, linewidth=0, zorder=1
    )

    def radius_at(x):
        return np.interp(x, profile_z, profile_r, left=0.0, right=0.0)

    for line in hide_behind(lines, radius_at, view):
        ax.plot(*line.T, color="tab:blue", lw=0.8, zorder=2)
    ax.plot(*lines[:, 0].T, "o", color="tab:red", ms=2.0, zorder=3, label="seeds (disc)")
    ax.set_xlim(-2.6, 2.6)
    ax.set_ylim(-1.3, 1.3)
    ax.set_zlim(-1.3, 1.3)
    ax.set_box_aspect((2.6, 1.3, 1.3), zoom=1.25)
    ax.view_init(*view)
    ax.set_xlabel("x (stream)", fontsize=8)
    ax.set_ylabel("y", fontsize=8)
    ax.set_zlabel("z", fontsize=8)
    ax.tick_params(labelsize=6)
    ax.set_title(title, fontsize=10)


def plane_panel(ax, flow, outline, title):
    fine = flowjax.viz.Plane([0.0, 0.0, 0.0], "xy", EXTENT, (160, 100))
    coarse = flowjax.viz.Plane([0.0, 0.0, 0.0], "xy", EXTENT, (21, 13))
    # Inside the body the formula continues into the singular field of the dipole (or
    # source and sink), which has no meaning: fix the colours to the outer flow and
    # cover the inside.
    flowjax.viz.plot_slice(
        flow, fine, "speed", ax=ax, vmin=0.0, vmax=1.6 * U, cmap="Blues", colorbar=False
    )
    ax.figure.colorbar(ax.images[-1], ax=ax, shrink=0.62, label="speed |v| / U")
    pts = np.asarray(coarse.points())
    v = np.asarray(flowjax.viz.sample_plane(flow, coarse))
    outside = ~outline.contains_points(pts[..., :2].reshape(-1, 2)).reshape(pts.shape[:2])
    # Arrows to scale: U spans 80% of the grid spacing.
    spacing = (EXTENT[1] - EXTENT[0]) / (coarse.points().shape[1] - 1)
    ax.quiver(
        pts[..., 0][outside],
        pts[..., 1][outside],
        v[..., 0][outside],
        v[..., 1][outside],
        color="darkred",
        angles="xy",
        scale_units="xy",
        scale=U / (0.8 * spacing),
        width=0.0035,
        zorder=3,
    )
    ax.add_patch(Polygon(outline.vertices, closed=True, fc="0.75", ec="k", lw=1.2, zorder=4))
    ax.set_xlim(EXTENT[0], EXTENT[1])
    ax.set_ylim(EXTENT[2], EXTENT[3])
    ax.set_xlabel("x (stream)")
    ax.set_ylabel("y")
    ax.set_title(title, fontsize=10)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out",
        type=pathlib.Path,
        default=pathlib.Path("out/flow_around_sphere"),
        help="output directory (default: out/flow_around_sphere)",
    )
    parser.add_argument("--traces", type=int, default=40, help="particle traces per body")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()

    sphere = flowjax.flow_around_sphere([0.0, 0.0, 0.0], A, [U, 0.0, 0.0])
    strength, separation = flowjax.rankine_body_parameters(U, HALF_LENGTH, RADIUS)
    rankine = flowjax.rankine_body([0.0, 0.0, 0.0], [U, 0.0, 0.0], strength, separation)
    length, width = (float(s) for s in flowjax.rankine_body_size(U, strength, separation))

    # Particle traces of section 5.1.2: a disc normal to the velocity, upstream.
    upstream = jnp.array([UPSTREAM, 0.0, 0.0])
    lines = {
        name: np.asarray(flowjax.viz.streamlines(flow, upstream, 1.0, args.traces, 5.3, steps=265))
        for name, flow in (("sphere", sphere), ("rankine", rankine))
    }

    # Profiles: the sphere's is a semicircle; the ovoid's is solved from its stream function.
    theta = np.linspace(0.0, np.pi, 121)
    sphere_z, sphere_r = -A * np.cos(theta), A * np.sin(theta)
    rankine_z = length * -np.cos(theta)
    rankine_r = np.asarray(flowjax.rankine_body_radius(U, strength, separation, rankine_z))

    def sphere_radius(x):
        return np.sqrt(np.clip(A * A - x * x, 0.0, None))

    def rankine_radius(x):
        return np.asarray(flowjax.rankine_body_radius(U, strength, separation, x))

    check = sphere_check(sphere)
    print("sphere (radius a = 0.5, U = 1), against the exact potential flow:")
    print(f"  max |v . n| / U on the surface (4000 points):   {check['normal']:.2e}")
    print(f"  max ||v| - 1.5 U sin(theta)| / U on the surface: {check['surface']:.2e}")
    print(
        f"  speed at the equator / U: {check['equator']:.6f} (exact 1.5; spread over 64 "
        f"points {check['equator_spread']:.1e})"
    )
    depth = inside_depth(lines["sphere"], sphere_radius)
    print(f"  deepest point of a particle trace inside the sphere: {depth:.1e} a")
    print(
        f"Rankine ovoid (half-length {length:.4f}, radius {width:.4f}; asked {HALF_LENGTH}, "
        f"{RADIUS}): source strength {float(strength):.4f}, separation {float(separation):.4f}"
    )
    normal = rankine_check(rankine, strength, separation)
    print(f"  max |v . n| / U on the surface (3152 points): {normal:.2e}")
    stagnation = np.asarray(flowjax.sample(rankine, jnp.array([[-length, 0, 0], [length, 0, 0]])))
    print(f"  speed at the stagnation points / U: {np.max(np.linalg.norm(stagnation, axis=1)):.1e}")
    depth = inside_depth(lines["rankine"], rankine_radius)
    print(f"  deepest point of a particle trace inside the body: {depth:.1e} R")

    # The bodies' outlines in the symmetry plane: the profile and its mirror image.
    outlines = {
        name: Path(np.concatenate([np.stack([z, r], 1), np.stack([z[::-1], -r[::-1]], 1)]))
        for name, z, r in (
            ("sphere", sphere_z, sphere_r),
            ("rankine", rankine_z, rankine_r),
        )
    }

    fig = plt.figure(figsize=(11.0, 7.2), dpi=DPI, layout="constrained")
    grid = fig.add_gridspec(2, 2, height_ratios=(1.15, 1.0))
    ax = fig.add_subplot(grid[0, 0], projection="3d")
    traces_panel(
        ax, lines["sphere"], sphere_z, sphere_r, "sphere: particle traces from a disc upstream"
    )
    ax = fig.add_subplot(grid[0, 1], projection="3d")
    traces_panel(ax, lines["rankine"], rankine_z, rankine_r, "Rankine ovoid: particle traces")
    plane_panel(
        fig.add_subplot(grid[1, 0]), sphere, outlines["sphere"], "sphere: symmetry plane z = 0"
    )
    plane_panel(
        fig.add_subplot(grid[1, 1]),
        rankine,
        outlines["rankine"],
        "Rankine ovoid: symmetry plane z = 0",
    )
    fig.suptitle("Figure 5.1: flow around an object (uniform stream + dipole; + source and sink)")
    path = flowjax.viz.write_figure(
        fig, args.out / "fig5_1_flow_around_sphere.png", dpi=DPI, palette=True
    )
    plt.close(fig)
    print(f"wrote {path} ({time.perf_counter() - start:.1f} s in all)")


if __name__ == "__main__":
    main()
