"""`flowjax render`: advect a scene's particles and write plots and frames."""

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from .._scene._limits import LIMITS, check_memory
from ._common import (
    EXIT_INVALID,
    EXIT_OK,
    EXIT_USAGE,
    Progress,
    _error,
    _prepare_out,
    _scene_or_exit,
)


def _cmd_render(args: argparse.Namespace) -> int:
    import importlib.util

    import numpy as np

    from ..._files._write import write_json
    from ..._io._plot import plot_trajectories, render_frames, write_gif
    from .._blender import write_blender_helper
    from .._scene._render import (
        nothing_to_write,
        scene_camera,
        scene_volume,
        simulate_scene,
        write_scene_outputs,
    )

    if args.merge is not None:
        from ._merge import merge_renders

        return merge_renders(args.merge, args.out, scene=args.scene)
    if args.scene is None:
        _error("render: a scene file is required (or --merge DIR ...)")
        return EXIT_USAGE
    scene, code = _scene_or_exit(args.scene)
    if scene is None:
        return code
    o = scene.output
    # `--frames A:B`: the scene's whole animation is simulated (the state at frame A, the
    # camera and the colours are those of the whole run) and frames A <= k < B written.
    frame_range = args.frames if isinstance(args.frames, tuple) else None
    count = None if frame_range is not None else args.frames
    frames = o.frames if count is None else count
    if not 1 <= frames <= LIMITS["output.frames"]:
        _error(f"--frames must be in [1, {LIMITS['output.frames']:,}], got {frames}")
        return EXIT_USAGE
    if frame_range is not None and frame_range[1] > frames + 1:
        _error(
            f"--frames {frame_range[0]}:{frame_range[1]}: the scene's animation has frames "
            f"0 to {frames} ([output] frames = {frames}): B must be at most {frames + 1}"
        )
        return EXIT_USAGE
    if count is not None:
        from .._scene._read import Reader
        from .._scene._scene import scene_memory

        r = Reader(f"--frames {frames}: {scene.path}")
        check_memory(
            r,
            scene_memory(
                scene._entries,
                scene.n_steps,
                scene.targets,
                scene.regularizers,
                o,
                emitters=bool(scene.emitters),
                frames=frames,
            ),
        )
        if r.problems:
            print("\n".join(r.problems), file=sys.stderr)
            return EXIT_INVALID
    start_frame = o.start_frame if args.start_frame is None else args.start_frame
    if start_frame < 0:
        _error(f"--start-frame must be an integer >= 0, got {start_frame}")
        return EXIT_USAGE
    render = set(o.render) if args.what is None else set(args.what)
    whole = sorted(render & {"trajectories", "animation"})
    if frame_range is not None and whole:
        _error(
            f"--frames {frame_range[0]}:{frame_range[1]}: {', '.join(whole)} draw the whole "
            "run in one file: render them without a range, or from the joined folder"
        )
        return EXIT_USAGE
    # Everything that can be known before advecting is checked first.
    if "velocity_exr" in render and o.velocity is None:
        _error(
            f"{scene.path}:output.velocity: missing: velocity_exr needs an [output.velocity] "
            "table with a plane or grid"
        )
        return EXIT_INVALID
    if "usd" in render and importlib.util.find_spec("pxr") is None:
        _error(
            "USD output needs usd-core, which is not installed: "
            "pip install 'flowjax-design[usd]' (or pip install usd-core)"
        )
        return EXIT_INVALID
    if scene.seeds.shape[0] == 0 and not scene.emitters and not o.meshes:
        _error(f"{scene.path}: nothing to render: the scene has no seeds, emitters or meshes")
        return EXIT_INVALID
    out = _prepare_out(args.out)
    if out is None:
        return EXIT_INVALID
    start = time.perf_counter()
    print(
        f"render: advecting {scene.seeds.shape[0]} seeds, {len(scene.emitters)} emitters and "
        f"{len(o.meshes)} meshes for {frames} frames (dt = {o.dt:g} s)",
        file=sys.stderr,
    )
    data = simulate_scene(scene, frames, o.dt)
    if data.dropped:
        print(
            f"render: {data.dropped} emitted particles found no free slot; raise [output] capacity",
            file=sys.stderr,
        )
    for status, count in sorted(data.stopped.items()):
        print(
            f"render: {count} particles stopped early: {_STOPPED.get(status, status)}",
            file=sys.stderr,
        )
    positions, times, alive = data.positions, data.times, data.alive
    traced = positions[:, : data.n_traced]
    empty = nothing_to_write(data, render)
    for name, why in sorted(empty.items()):
        print(f"render: {name}: nothing written: {why}", file=sys.stderr)
    files: list[Any] = []
    if "trajectories" in render and traced.shape[1]:
        files.append(
            plot_trajectories(
                out / "trajectories.png",
                {"particles": traced},
                scene.targets,
                title=f"{scene.name or 'scene'}: {frames} frames",
                view=o.view,
                dpi=o.dpi,
            )
        )
    frame_files: list[Path] = []
    if ("frames" in render or "animation" in render) and positions.shape[1]:
        n_written = positions.shape[0] if frame_range is None else frame_range[1] - frame_range[0]
        bar = Progress(n_written, "render frames")
        try:
            frame_files = render_frames(
                out / "frames",
                positions,
                times,
                scene.targets,
                alive=alive,
                view=o.view,
                dpi=o.dpi,
                progress=bar.update,
                start_frame=start_frame,
                frame_range=frame_range,
            )
        finally:
            bar.close()
        files.append(out / "frames" / "frame_*.png")
    if "animation" in render and frame_files:
        files.append(write_gif(out / "animation.gif", frame_files, 1.0 / o.dt))
    if render & {"exr", "motion_vectors"}:
        n_written = positions.shape[0] if frame_range is None else frame_range[1] - frame_range[0]
        bar = Progress(n_written, "render exr")
        try:
            extra = write_scene_outputs(
                scene,
                data,
                out,
                render,
                start_frame=start_frame,
                frame_range=frame_range,
                progress=bar.update,
            )
        finally:
            bar.close()
    else:
        extra = write_scene_outputs(
            scene, data, out, render, start_frame=start_frame, frame_range=frame_range
        )
    if render & BLENDER_OUTPUTS:
        # The Blender side: a script for Blender's Python that imports this folder.
        extra.append(write_blender_helper(out))
    seen = set(files)
    for f in map(Path, extra):
        # One line per folder of frames.
        if f.parent.name in ("renders", "motion", "velocity", "volumes"):
            f = f.parent / f"*{f.suffix}"
        if f not in seen:
            seen.add(f)
            files.append(f)
    summary = {
        "scene": str(scene.path),
        "frames": int(frames),
        "dt": o.dt,
        "fps": 1.0 / o.dt,
        "seeds": int(traced.shape[1]),
        "emitters": len(scene.emitters),
        "meshes": [m.name for m in o.meshes],
        # What was written, and what was asked for but had nothing to write (with why).
        "outputs": sorted(render - set(empty)),
        "nothing_to_write": dict(sorted(empty.items())),
        # Frame k (time t0 + k dt) is numbered start_frame + k in every sequence and is
        # the USD's time code start_frame + k.
        "start_frame": int(start_frame),
        "end_frame": int(start_frame + frames),
        # The frames written: all, or a --frames A:B share (k = A .. B - 1).
        "frame_range": [0, int(frames) + 1] if frame_range is None else list(frame_range),
        "particles_alive_at_end": int(np.sum(alive[-1])),
        "particles_stopped": dict(data.stopped),
        "wall_seconds": time.perf_counter() - start,
        "files": [str(f) for f in files],
    }
    if "vdb" in render:  # the lattice of the volumes: voxel centres on its nodes
        grid = scene_volume(scene, data)
        summary["volume"] = {
            "lower": np.asarray(grid.lower).tolist(),
            "upper": np.asarray(grid.upper).tolist(),
            "shape": list(grid.shape),
            "voxel_size": (
                (np.asarray(grid.upper, float) - np.asarray(grid.lower, float))
                / (np.asarray(grid.shape) - 1)
            ).tolist(),
        }
    if "usd" in render and "usd" not in empty:
        # The stage's units and axes, for importers that do not apply them (Blender 4.2
        # ignores metersPerUnit; the import helper scales by it).
        summary["usd"] = {
            "meters_per_unit": float(o.usd.meters_per_unit),
            "up_axis": o.usd.up_axis,
        }
    if render & BLENDER_OUTPUTS:  # the camera's image size, for Blender's render settings
        camera = scene_camera(scene, data)
        summary["resolution"] = [int(camera.width), int(camera.height)]
    write_json(out / "render.json", summary)
    print(
        f"render: {frames + 1} frames, {summary['particles_alive_at_end']} particles alive at "
        f"the end, in {summary['wall_seconds']:.1f} s; wrote:"
    )
    for f in [*files, out / "render.json"]:
        print(f"  {f}")
    return EXIT_OK


# The outputs that Blender imports with the helper (blender_import.py).
BLENDER_OUTPUTS = frozenset({"usd", "exr", "motion_vectors"})

_STOPPED = {
    "nonfinite": "the flow was NaN or inf where they were (nonfinite)",
    "out_of_bounds": "they left the bounding box (out_of_bounds)",
    "solver_failed": "the adaptive solver gave up (solver_failed)",
    "expired": "they outlived their lifetime (expired)",
    "unresolved": "a step could not resolve the flow, as at a singular core (unresolved)",
}
