"""Liquid Skull: a closed mesh carried by a designed flow (Gates 1994, section 5.3, figs 5.2-5.17).

"A short animation called *Liquid Skull* was produced to demonstrate how a polygonal object
can be advected in an animator-designed flow field." Here the object is a closed triangle
mesh (an icosphere, or a torus with `--mesh torus`) and the flow is designed from two
primitives of chapter 4, superposed with a time-varying weight (eq. 4.18-4.19):

    v(x, t) = v_path(x) + c(t) v_vortex(x)

- `v_path`: a `flowjax.SplineFlow` (eq. 4.17) along a curved, rising path drawn as a
  cubic B-spline: it carries the mesh along the path, and its fall-off away from the curve
  shears it;
- `v_vortex`: a Lamb-Oseen `flowjax.LineVortex` (eq. 4.2, smooth core) whose axis is the
  path's tangent half way along, switched on and off by `c(t)`, a `flowjax.Keyframes` of
  0 -> 1 -> 0, so the mesh is wrung as it passes.

Every vertex is advected with `flowjax.advect_mesh` (RK4, one step per frame). Each
primitive is divergence-free and so is any weighted sum (eq. 4.20): the enclosed volume
(`flowjax.mesh_volume`) must stay constant, up to the time integrator's error and the
error of representing the carried surface by flat triangles, which grows as the surface
stretches and falls as the mesh is refined (`--subdivisions`). The script prints it.

Writes `frame_XXXX.png` for 8 frames, `liquid_skull_frames.png` (the 8 frames in a grid),
`liquid_skull.gif` and the mesh sequence `obj/skull_XXXX.obj` (section 5.2, step 4) to
`--out` (default `out/liquid_skull`).

    python experiments/liquid_skull.py --out out/liquid_skull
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
import trimesh
from matplotlib.collections import PolyCollection

import flowjax

FPS = 24
DURATION = 4.0  # seconds
N_SHOWN = 8  # frames drawn as PNG (the thesis shows 16)
VIEW = (12.0, -78.0)  # camera elevation and azimuth, degrees
LIGHT = np.array([0.35, -0.55, 0.75])  # towards the light
BONE = np.array([0.93, 0.89, 0.78])
DARK = np.array([0.55, 0.47, 0.36])
BACKGROUND = "#10141c"

CONTROL_POINTS = np.array(
    [
        [-3.0, 0.0, -1.0],
        [-2.0, 0.0, -1.0],
        [-0.8, 0.0, -0.9],
        [0.3, 0.1, -0.5],
        [1.1, 0.2, 0.3],
        [1.4, 0.3, 1.2],
        [1.3, 0.3, 2.3],
    ]
)


def build_field():
    """The designed flow, the spline and the vortex axis (a point and a direction)."""
    spline = flowjax.BSpline(jnp.asarray(CONTROL_POINTS, jnp.float32))
    path = flowjax.SplineFlow(spline, strength=1.3, radius=1.0)
    lo, hi = (float(d) for d in spline.domain)
    u_mid = jnp.asarray(0.5 * (lo + hi))
    centre, tangent = spline.evaluate(u_mid), spline.derivative(u_mid)
    vortex = flowjax.LineVortex(centre, tangent, 2.5, core_radius=0.5, core="lamb-oseen")
    # Off until the mesh nears the middle of the path, on while it passes, off again. The
    # cubic keys are C^1, so the force on the fluid (proportional to dc/dt, section 4.6)
    # has no impulse.
    weight = flowjax.Keyframes(jnp.array([1.0, 2.2, 3.4]), jnp.array([0.0, 1.0, 0.0]))
    field = flowjax.Superposition([path, vortex], [1.0, weight])
    return field, spline, weight, (np.asarray(centre), np.asarray(tangent))


def initial_mesh(kind: str, level: int, start: np.ndarray) -> trimesh.Trimesh:
    # `level` refines either mesh alike, each level quartering the triangles' area: the
    # icosphere's subdivisions (642 vertices at 3, 2562 at 4), or the torus's
    # 2^(level+2) x 2^(level+1) sections.
    if kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=level, radius=0.5)
    else:
        mesh = trimesh.creation.torus(
            major_radius=0.4,
            minor_radius=0.16,
            major_sections=2 ** (level + 2),
            minor_sections=2 ** (level + 1),
        )
        # Face the hole along the path, so the vortex wrings the ring about its axis.
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    mesh.apply_translation(start)
    return mesh


def face_colours(vertices: np.ndarray, faces: np.ndarray, centre: np.ndarray) -> np.ndarray:
    # A checker in the *initial* spherical angles about the x axis (the direction the
    # path starts in), so every later frame shows how the material was stretched and twisted.
    rel = vertices[faces].mean(axis=1) - centre
    polar = np.arccos(np.clip(rel[:, 0] / np.linalg.norm(rel, axis=1), -1, 1))
    azimuth = np.arctan2(rel[:, 2], rel[:, 1])
    checker = (np.floor(polar / (np.pi / 6)) + np.floor(azimuth / (np.pi / 4))) % 2
    return np.where(checker[:, None] > 0, BONE, DARK)


def camera(view: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # Orthographic camera: towards the eye, and the screen's right and up directions.
    elev, azim = np.radians(view)
    eye = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    right = np.cross([0.0, 0.0, 1.0], eye)
    right /= np.linalg.norm(right)
    return eye, right, np.cross(eye, right)


def draw_mesh(ax, vertices, faces, colours, view, curve=None, axis=None, vortex_on=0.0):
    """Project and draw a closed mesh: back faces culled, front faces painted far to near,
    each shaded by its angle to the light."""
    eye, right, up = camera(view)
    tri = vertices[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    front = normals @ eye > 0
    depth = tri.mean(axis=1) @ eye
    order = np.argsort(depth[front])
    light = LIGHT / np.linalg.norm(LIGHT)
    shade = 0.35 + 0.65 * np.clip(normals[front] @ light, 0.0, 1.0)
    rgb = np.clip(colours[front] * shade[:, None], 0, 1)[order]
    screen = np.stack([tri[front] @ right, tri[front] @ up], axis=-1)[order]
    if curve is not None:
        ax.plot(curve @ right, curve @ up, "--", color="tab:orange", lw=1.0, alpha=0.8, zorder=1)
    if axis is not None:
        c, d = axis
        d = d / np.linalg.norm(d)
        line = c + np.outer([-1.2, 1.2], d)
        ax.plot(
            line @ right,
            line @ up,
            "-",
            color="tab:cyan",
            lw=1.0 + 2.0 * vortex_on,
            alpha=0.25 + 0.65 * vortex_on,
            zorder=1,
        )
    ax.add_collection(PolyCollection(screen, facecolors=rgb, edgecolors=rgb, linewidths=0.2))


def view_box(vertices_all, curve, view):
    eye, right, up = camera(view)
    pts = np.concatenate([vertices_all.reshape(-1, 3), curve])
    s, r = pts @ right, pts @ up
    pad = 0.15
    return (s.min() - pad, s.max() + pad), (r.min() - pad, r.max() + pad)


def style(ax, box, label=None):
    ax.set_facecolor(BACKGROUND)
    ax.set_xlim(*box[0])
    ax.set_ylim(*box[1])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if label:
        ax.text(0.02, 0.96, label, color="w", fontsize=8, transform=ax.transAxes, va="top")


def frame_image(vertices, faces, colours, curve, axis, weight, k, box) -> np.ndarray:
    fig = plt.figure(figsize=(6.4, 4.8), dpi=100, facecolor=BACKGROUND)
    ax = fig.add_axes((0, 0, 1, 1))
    draw_mesh(ax, vertices, faces, colours, VIEW, curve, axis, weight)
    style(ax, box, f"Liquid Skull   t = {k / FPS:.2f} s")
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return image


def advect(field, kind: str, levels: tuple[int, ...], origin: np.ndarray) -> list[flowjax.Mesh]:
    """Advect the mesh at each refinement level with `flowjax.advect_mesh`.

    The meshes go through as one mesh of disjoint pieces (every vertex is advected as an
    independent particle, so this changes nothing), which compiles the integrator once
    instead of once per vertex count.
    """
    pieces = [initial_mesh(kind, level, origin) for level in levels]
    sizes = np.cumsum([0] + [len(p.vertices) for p in pieces])
    vertices = np.concatenate([p.vertices for p in pieces]).astype(np.float32)
    faces = np.concatenate([p.faces + offset for p, offset in zip(pieces, sizes)]).astype(np.int32)
    moved = flowjax.advect_mesh(
        field, flowjax.Mesh(vertices, faces), 0.0, 1.0 / FPS, int(round(DURATION * FPS))
    )
    return [
        flowjax.Mesh(moved.vertices[:, lo:hi], np.asarray(p.faces, np.int32))
        for p, lo, hi in zip(pieces, sizes[:-1], sizes[1:])
    ]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out",
        type=pathlib.Path,
        default=pathlib.Path("out/liquid_skull"),
        help="output directory (default: out/liquid_skull)",
    )
    parser.add_argument("--mesh", choices=("sphere", "torus"), default="sphere")
    parser.add_argument(
        "--subdivisions",
        type=int,
        default=4,
        help="mesh refinement: icosphere subdivisions (default 4: 2562 vertices)",
    )
    parser.add_argument(
        "--no-refinement",
        action="store_true",
        help="skip the volume check on the next coarser and finer meshes",
    )
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()

    field, spline, weight, axis = build_field()
    lo, hi = (float(d) for d in spline.domain)
    curve = np.asarray(jax.vmap(spline.evaluate)(jnp.linspace(lo, hi, 120)))
    origin = np.asarray(spline.evaluate(jnp.asarray(lo + 0.2)))
    # The refinement check: the same flow carries the next coarser and finer meshes too.
    levels = (args.subdivisions,)
    if not args.no_refinement:
        levels += (args.subdivisions - 1, args.subdivisions + 1)
    frames, *others = advect(field, args.mesh, levels, origin)
    volume = np.asarray(flowjax.mesh_volume(frames))
    vertices, faces = np.asarray(frames.vertices), np.asarray(frames.faces)
    n_steps = vertices.shape[0] - 1
    print(
        f"advected a {args.mesh} of {vertices.shape[1]} vertices and {faces.shape[0]} faces "
        f"(and {sum(o.vertices.shape[1] for o in others)} vertices of the refinement check) "
        f"through {n_steps} frames in {time.perf_counter() - start:.1f} s"
    )

    shown = np.linspace(0, n_steps, N_SHOWN).round().astype(int)
    on = np.asarray(jax.vmap(weight)(jnp.arange(n_steps + 1) / FPS))
    relative = volume / volume[0]
    print("frame   t (s)   vortex weight   volume / volume at frame 0")
    for k in shown:
        print(f"{k:5d}   {k / FPS:5.2f}   {on[k]:13.3f}   {relative[k]:.6f}")
    change = np.max(np.abs(relative - 1.0))
    print(f"max |V / V0 - 1| over all {n_steps + 1} frames: {change:.2e}")
    if not args.no_refinement:
        # The flow is divergence-free to round-off, so what volume is lost is the error of
        # flat triangles on a curved, stretched surface: it must fall about fourfold per
        # level (second order in the edge length).
        for level, other in zip(levels[1:], others):
            v = np.asarray(flowjax.mesh_volume(other))
            print(
                f"  the same flow on the level-{level} mesh ({other.vertices.shape[1]} vertices): "
                f"{np.max(np.abs(v / v[0] - 1)):.2e}"
            )

    paths = flowjax.io.write_mesh_sequence(frames, None, args.out / "obj", "skull_{:04d}.obj")

    colours = face_colours(vertices[0], faces, origin)
    box = view_box(vertices, curve, VIEW)
    for k in shown:
        image = frame_image(vertices[k], faces, colours, curve, axis, on[k], k, box)
        plt.imsave(args.out / f"frame_{k:04d}.png", image)

    # The frames in a grid, as the thesis's figures 5.2-5.17 show them one per figure.
    cols = N_SHOWN // 2
    aspect = (box[1][1] - box[1][0]) / (box[0][1] - box[0][0])
    fig, axes = plt.subplots(2, cols, figsize=(11.0, 2 * 11.0 / cols * aspect + 0.4), dpi=100)
    fig.patch.set_facecolor(BACKGROUND)
    for ax, k in zip(axes.flat, shown):
        draw_mesh(ax, vertices[k], faces, colours, VIEW, curve, axis, on[k])
        style(ax, box, f"t = {k / FPS:.2f} s   V/V0 = {relative[k]:.4f}")
    fig.suptitle(
        "Liquid Skull (Gates 1994, figs 5.2-5.17): a closed mesh in a designed "
        "divergence-free flow (spline flow + keyed line vortex)",
        color="w",
        fontsize=9,
    )
    fig.subplots_adjust(0.004, 0.004, 0.996, 1 - 0.35 / fig.get_figheight(), 0.01, 0.01)
    flowjax.viz.write_figure(fig, args.out / "liquid_skull_frames.png", dpi=100, palette=True)
    plt.close(fig)

    gif = [
        frame_image(vertices[k], faces, colours, curve, axis, on[k], k, box)
        for k in range(0, n_steps + 1, 2)
    ]
    flowjax.viz.write_animation(gif, args.out / "liquid_skull.gif", fps=FPS / 2)
    print(
        f"wrote {len(shown)} frames, liquid_skull_frames.png, liquid_skull.gif and "
        f"{len(paths)} OBJ files to {args.out} ({time.perf_counter() - start:.1f} s in all)"
    )


if __name__ == "__main__":
    main()
