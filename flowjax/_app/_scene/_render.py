"""What `flowjax render` writes for a scene's `[output]`: the I/O side of rendering.

It advects the scene's particles (targets' seeds and emitters) and meshes once, then
hands the frames to the writers (PNG plots, EXR, USD, OBJ/PLY, the particle cache).
The numerics are the library's (advection, [`flowjax.render.splat_particles`][], ...).
"""

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np

# Nuke's motion channels, then Blender's four-channel vector pass (the compositor's Vector
# Blur input): `Vector.X, Vector.Y` = previous - current and `Vector.Z, Vector.W` =
# current - next, in pixels with y up, as Cycles writes it (checked against a Cycles
# render of a moving cube). A dotted channel also makes Blender read the file as
# multilayer, so its `Z` arrives as the Depth pass.
MOTION_CHANNELS = (
    "forward.u",
    "forward.v",
    "backward.u",
    "backward.v",
    "Vector.X",
    "Vector.Y",
    "Vector.Z",
    "Vector.W",
)


@dataclasses.dataclass
class SceneFrames:
    """Every particle and mesh of a scene, frame by frame (NumPy arrays).

    `seed_status` is the [`flowjax.ParticleStatus`][] of each of the targets' seeds
    (shape `(n_traced,)`), and `stopped` counts the particles, seeds and emitted ones
    together, that were stopped early, by the lowercase name of their status:
    `unresolved` (a step could not resolve the flow: a singular core), `nonfinite`,
    `out_of_bounds` and `solver_failed`. A count is present only when nonzero.
    """

    times: np.ndarray  # (T,)
    positions: np.ndarray  # (T, N, 3)
    velocities: np.ndarray  # (T, N, 3)
    ids: np.ndarray  # (T, N) int64
    alive: np.ndarray  # (T, N) bool
    ages: np.ndarray  # (T, N)
    n_traced: int  # the first columns are the targets' seeds
    meshes: dict  # name -> Mesh with vertices (T, V, 3)
    dropped: int = 0
    seed_status: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int32))
    stopped: dict = dataclasses.field(default_factory=dict)  # status name -> count


def simulate_scene(scene, frames: int, dt: float) -> SceneFrames:
    """Advect a scene's seeds, emitters and `[[output.meshes]]` for `frames` frames."""
    import jax.numpy as jnp
    import jax.random as jr

    from ..._advect import ParticleStatus, advect_particles, simulate_particles
    from ..._advect._mesh import advect_mesh
    from ..._field._base import sample
    from ..._mesh import Mesh, load_mesh

    o = scene.output
    seeds = scene.seeds
    times = scene.t0 + dt * np.arange(frames + 1)
    parts_pos, parts_alive, parts_ids, parts_age = [], [], [], []
    seed_status = np.zeros(0, np.int32)
    counts = {
        s: 0 for s in ParticleStatus if s not in (ParticleStatus.ALIVE, ParticleStatus.EXPIRED)
    }
    if seeds.shape[0]:
        tr = advect_particles(scene.field, seeds, scene.t0, dt, frames)
        seed_status = np.asarray(tr.status, np.int32)
        for s in counts:
            counts[s] += int(np.sum(seed_status == int(s)))
        parts_pos.append(np.asarray(tr.positions))
        parts_alive.append(np.asarray(tr.alive))
        parts_ids.append(np.broadcast_to(np.arange(seeds.shape[0]), tr.alive.shape))
        parts_age.append(np.broadcast_to((times - scene.t0)[:, None], tr.alive.shape))
    dropped = 0
    if scene.emitters:
        buf = simulate_particles(
            scene.field,
            list(scene.emitters),
            jr.PRNGKey(o.seed),
            scene.t0,
            dt,
            frames,
            o.capacity,
        )
        ids = np.asarray(buf.ids).astype(np.int64)
        parts_pos.append(np.asarray(buf.positions))
        parts_alive.append(np.asarray(buf.alive))
        parts_ids.append(np.where(ids >= 0, ids + seeds.shape[0], -1))
        parts_age.append(np.asarray(buf.ages))
        dropped = int(np.asarray(buf.dropped)[-1])
        counts[ParticleStatus.UNRESOLVED] += int(np.asarray(buf.unresolved)[-1])
        counts[ParticleStatus.NONFINITE] += int(np.asarray(buf.nonfinite)[-1])
        counts[ParticleStatus.OUT_OF_BOUNDS] += int(np.asarray(buf.escaped)[-1])
    positions = np.concatenate(parts_pos, axis=1) if parts_pos else np.zeros((frames + 1, 0, 3))
    alive = np.concatenate(parts_alive, axis=1) if parts_alive else np.zeros((frames + 1, 0), bool)
    ids = np.concatenate(parts_ids, axis=1).astype(np.int64) if parts_ids else alive.astype(int)
    ages = np.concatenate(parts_age, axis=1) if parts_age else alive.astype(float)
    velocities = np.zeros_like(positions)
    if positions.shape[1]:
        for k, t in enumerate(times):
            velocities[k] = np.asarray(sample(scene.field, jnp.asarray(positions[k]), t))
        velocities[~alive] = 0.0
    meshes = {}
    for m in o.meshes:
        mesh = load_mesh(m.file, up=m.up)
        if m.advect:
            meshes[m.name] = advect_mesh(scene.field, mesh, scene.t0, dt, frames)
        else:
            v = np.broadcast_to(np.asarray(mesh.vertices), (frames + 1, *mesh.vertices.shape))
            meshes[m.name] = Mesh(jnp.asarray(v), mesh.faces)
    return SceneFrames(
        times,
        positions,
        velocities,
        ids,
        alive,
        ages,
        int(seeds.shape[0]),
        meshes,
        dropped,
        seed_status,
        {s.name.lower(): n for s, n in counts.items() if n},
    )


def auto_camera(frames: SceneFrames, width: int = 640, height: int = 360):
    """A perspective camera that frames every live particle and mesh vertex of every frame,
    seen from the front-right and above (z up)."""
    from ..._render._camera import Camera

    pts = [frames.positions[frames.alive]]
    pts += [np.asarray(m.vertices).reshape(-1, 3) for m in frames.meshes.values()]
    allp = np.concatenate([p for p in pts if p.size] or [np.zeros((1, 3))])
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    fov = 40.0
    direction = np.array([0.6, -1.0, 0.5]) / np.linalg.norm([0.6, -1.0, 0.5])
    distance = radius / np.sin(np.deg2rad(fov / 2) * height / max(width, height)) * 1.05
    return Camera(
        centre + direction * distance,
        centre,
        (0.0, 0.0, 1.0),
        fov,
        width,
        height,
        near=distance * 1e-3,
        far=distance + 4 * radius,
    )


def scene_camera(scene, frames: SceneFrames):
    """The camera of the renders and the USD file: `[output.camera]`, or else one that
    frames the whole animation (`auto_camera`)."""
    o = scene.output
    return o.camera.to_camera() if o.camera is not None else auto_camera(frames)


def scene_volume(scene, frames: SceneFrames):
    """The [`flowjax.Grid`][] whose nodes the `vdb` output samples: `[output] volume`, else
    `[output.velocity]`'s grid, else the box holding every live particle and mesh vertex
    of the whole animation, widened by a tenth of its longest side on every side, with
    cubic voxels and `DEFAULT_VOLUME_NODES` nodes along that side."""
    from ..._grid._lattice import Grid
    from ._output import DEFAULT_VOLUME_NODES

    o = scene.output
    given = o.volume or (o.velocity.grid if o.velocity is not None else None)
    if given is not None:
        lower, upper, shape = given
        return Grid(np.asarray(lower), np.asarray(upper), shape)
    pts = [frames.positions[frames.alive]]
    pts += [np.asarray(m.vertices).reshape(-1, 3) for m in frames.meshes.values()]
    allp = np.concatenate([p for p in pts if p.size] or [np.zeros((1, 3))])
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    side = max(float(np.max(hi - lo)), 1e-3)
    h = 1.2 * side / (DEFAULT_VOLUME_NODES - 1)
    shape = tuple(max(2, int(np.ceil((hi[i] - lo[i] + 0.2 * side) / h)) + 1) for i in range(3))
    centre = (lo + hi) / 2
    lower = centre - h * (np.asarray(shape) - 1) / 2
    return Grid(lower, lower + h * (np.asarray(shape) - 1), shape)


def particle_rgb(o, frames: SceneFrames):
    """The colours of every particle in every frame, shape `(T, N, 3)`, scene-linear."""
    import jax.numpy as jnp

    from ..._render._color import id_colors, particle_colors

    T, N = frames.alive.shape
    if N == 0:
        return np.zeros((T, 0, 3))
    if isinstance(o.color, tuple):
        from ..._render._image import srgb_to_linear

        return np.broadcast_to(srgb_to_linear(np.asarray(o.color, float)), (T, N, 3))
    if o.color == "id":
        return np.asarray(id_colors(jnp.asarray(frames.ids.reshape(-1)))).reshape(T, N, 3)
    if o.color == "age":
        values = frames.ages
    else:
        values = np.linalg.norm(frames.velocities, axis=-1)
    live = values[frames.alive]
    vmax = float(np.percentile(live, 99)) if live.size else 1.0
    flat = particle_colors(jnp.asarray(values.reshape(-1)), vmin=0.0, vmax=max(vmax, 1e-12))
    return np.asarray(flat).reshape(T, N, 3)


def _motion(camera, frames: SceneFrames, k: int) -> np.ndarray:
    from ..._render._color import motion_vectors

    T = frames.positions.shape[0]
    cur = frames.positions[k]

    def neighbour(j):
        # Past the first or last frame, the frame itself (masked out below): one
        # compiled program for every frame, not one each for the first and the last.
        if not 0 <= j < T:
            return cur, np.zeros(cur.shape[0], bool)
        same = frames.alive[j] & (frames.ids[j] == frames.ids[k])
        return frames.positions[j], same

    prev, ok_p = neighbour(k - 1)
    nxt, ok_n = neighbour(k + 1)
    mv = np.array(motion_vectors(camera, cur, prev, nxt))
    mv[:, 0:2] *= ok_n[:, None]
    mv[:, 2:4] *= ok_p[:, None]
    # Blender's vector pass: (backward.u, backward.v, -forward.u, -forward.v).
    return np.concatenate([mv, mv[:, 2:4], -mv[:, 0:2]], axis=1)


def nothing_to_write(frames: SceneFrames, what: set) -> dict[str, str]:
    """The outputs in `what` that have nothing to write for this scene, each with why
    (the writers below, and the plots, write no file for them)."""
    particles = frames.positions.shape[1] > 0
    why = {}
    if "trajectories" in what and not frames.n_traced:
        why["trajectories"] = "the scene has no targets' seeds, whose paths it plots"
    for name in ("frames", "animation"):
        if name in what and not particles:
            why[name] = "the scene has no particles (no targets' seeds or emitters)"
    if "obj" in what and not frames.meshes:
        why["obj"] = "the scene has no [[output.meshes]]"
    if "ply" in what and not frames.meshes and not particles:
        why["ply"] = "the scene has no [[output.meshes]] and no particles"
    return why


def write_scene_outputs(
    scene,
    frames: SceneFrames,
    out: Path,
    what: set,
    *,
    start_frame: int | None = None,
    frame_range: tuple[int, int] | None = None,
    progress: Callable[[int, str], None] | None = None,
) -> list[Path]:
    """Write the interchange outputs in `what` (every kind but the matplotlib plots).

    Frame `k` of `frames` is numbered `start_frame + k` (by default the scene's
    `[output] start_frame`) in every file name, EXR header and USD time code. With
    `frame_range = (a, b)` only the frames `a <= k < b` are written (a render farm's
    share): every file of a frame is the one the whole run writes (the camera, colours
    and motion vectors come from the whole animation), and the USD file and the cache
    hold those frames only.
    """
    import jax.numpy as jnp

    from ..._io._cache import write_particle_cache, write_point_cloud_sequence
    from ..._io._exr import write_png, write_render_exr, write_velocity_exr
    from ..._mesh import Mesh, write_mesh_sequence
    from ..._render._image import RenderedImage, srgb_to_linear
    from ..._render._raster import rasterize_mesh
    from ..._render._splat import splat_particles

    o = scene.output
    first = o.start_frame if start_frame is None else start_frame
    files: list[Path] = []
    T = frames.positions.shape[0]
    a, b = (0, T) if frame_range is None else frame_range
    step = (lambda k, label: progress(k, label)) if progress else (lambda k, label: None)
    fps = 1.0 / float(frames.times[1] - frames.times[0]) if T > 1 else 1.0 / scene.dt
    camera = None
    if what & {"exr", "motion_vectors", "usd"}:
        camera = scene_camera(scene, frames)
    if "exr" in what or "motion_vectors" in what:
        colors = particle_rgb(o, frames)
        meta = {"flowjax.fps": float(fps)}
        for k in range(a, b):
            bg = None
            for name, m in frames.meshes.items():
                color = next(s.color for s in o.meshes if s.name == name)
                img = rasterize_mesh(
                    camera,
                    Mesh(m.vertices[k], m.faces),
                    srgb_to_linear(np.asarray(color)),
                    light=np.asarray(camera.position - camera.target) + np.array([0, 0, 1.0]),
                )
                bg = img if bg is None else _nearest(bg, img)
            n = first + k
            head = {**meta, "flowjax.frame": n, "flowjax.time": float(frames.times[k])}
            if "exr" in what:
                image = splat_particles(
                    camera,
                    jnp.asarray(frames.positions[k]),
                    jnp.asarray(colors[k]),
                    alive=jnp.asarray(frames.alive[k]),
                    radius=o.radius,
                    opacity=o.opacity,
                    composite=o.composite,
                    background=bg,
                )
                files.append(
                    write_render_exr(
                        out / "renders" / f"frame_{n:04d}.exr",
                        image,
                        pixel_type=o.pixel_type,
                        header=head,
                    )
                )
                files.append(write_png(out / "renders" / f"frame_{n:04d}.png", image))
            if "motion_vectors" in what:
                mv = _motion(camera, frames, k)
                mimage = splat_particles(
                    camera,
                    jnp.asarray(frames.positions[k]),
                    alive=jnp.asarray(frames.alive[k]),
                    radius=o.radius,
                    opacity=1.0,
                    composite="depth",
                    kernel="disc",
                    attributes=jnp.asarray(mv),
                    background=None
                    if bg is None
                    else RenderedImage(
                        bg.rgba,
                        bg.depth,
                        jnp.zeros((*bg.depth.shape, len(MOTION_CHANNELS)), bg.rgba.dtype),
                    ),
                )
                files.append(
                    write_render_exr(
                        out / "motion" / f"frame_{n:04d}.exr",
                        mimage,
                        pixel_type="float",
                        extra_channels=MOTION_CHANNELS,
                        header=head,
                    )
                )
            step(k + 1 - a, "exr")
    if "velocity_exr" in what:
        v = o.velocity
        where = v.where()
        for k in range(-(-a // v.every) * v.every, b, v.every):
            files += write_velocity_exr(
                out / "velocity" / f"velocity_{first + k:04d}.exr",
                scene.field,
                where,
                float(frames.times[k]),
                pixel_type=v.pixel_type,
                divergence=v.divergence,
                layout=v.layout,
            )
    if "vdb" in what:
        from ..._io._vdb import write_velocity_vdb

        grid = scene_volume(scene, frames)
        for k in range(a, b):
            n = first + k
            files.append(
                write_velocity_vdb(
                    out / "volumes" / f"frame_{n:04d}.vdb",
                    scene.field,
                    grid,
                    float(frames.times[k]),
                    metadata={"flowjax.frame": n},
                )
            )
            step(k + 1 - a, "vdb")
    if frame_range is not None:  # the frames of the range, for the files of many frames
        frames = _frames_in(frames, a, b)
        first += a
    if "usd" in what:
        from ..._io._usd import write_usd

        widths = np.full(frames.positions.shape[1], 2 * o.radius)
        files.append(
            write_usd(
                out / o.usd.file,
                fps=fps,
                points=frames.positions if frames.positions.shape[1] else None,
                velocities=frames.velocities,
                ids=frames.ids,
                alive=frames.alive,
                widths=widths,
                meshes=frames.meshes,
                camera=camera,
                start_frame=first,
                up_axis=o.usd.up_axis,
                meters_per_unit=o.usd.meters_per_unit,
            )
        )
    for fmt in ("obj", "ply"):
        if fmt not in what:
            continue
        for name, m in frames.meshes.items():
            paths = write_mesh_sequence(
                m, None, out / "meshes" / name, f"{name}_{{:04d}}.{fmt}", start_frame=first
            )
            files.append(paths[0].parent / f"{name}_*.{fmt}")
    if "ply" in what and frames.positions.shape[1]:
        write_point_cloud_sequence(
            out / "particles",
            frames.positions,
            alive=frames.alive,
            velocities=frames.velocities,
            ids=frames.ids,
            start_frame=first,
        )
        files.append(out / "particles" / "particles_*.ply")
    if "cache" in what:
        files.append(
            write_particle_cache(
                out / "particles.npz",
                frames.positions,
                frames.times,
                velocities=frames.velocities,
                ids=frames.ids,
                alive=frames.alive,
                ages=frames.ages,
            )
        )
    return files


def _frames_in(frames: SceneFrames, a: int, b: int) -> SceneFrames:
    # Frames `a <= k < b` of `frames`.
    from ..._mesh import Mesh

    return dataclasses.replace(
        frames,
        times=frames.times[a:b],
        positions=frames.positions[a:b],
        velocities=frames.velocities[a:b],
        ids=frames.ids[a:b],
        alive=frames.alive[a:b],
        ages=frames.ages[a:b],
        meshes={n: Mesh(m.vertices[a:b], m.faces) for n, m in frames.meshes.items()},
    )


def _nearest(a, b):
    # The nearer of two opaque renders at every pixel (a scene with several meshes).
    import jax.numpy as jnp

    from ..._render._image import RenderedImage

    front = (b.depth < a.depth)[..., None]
    return RenderedImage(jnp.where(front, b.rgba, a.rgba), jnp.minimum(a.depth, b.depth), None)
