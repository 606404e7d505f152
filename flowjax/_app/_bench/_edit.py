"""The editor's responsiveness: from dragging a spline control point to an updated preview.

The scene is the hose example (a spline flow of 14 control points, 8 target seeds over
100 frames) with a disc emitter at the nozzle releasing 5,000 particles a second for 4 s,
so the preview holds 10,000 live particles (its capacity). The editor runs as it does
under `flowjax edit` (a viser server on 127.0.0.1, playing), and each measured update is
one gizmo-drag event handled completely on the server: the edit checked and the scene
rebuilt, the particle traces from the disc and the arrow grid recomputed, the targets'
seeds advected over the whole interval, the 10,000 particles advanced one frame in the
new field, and the new point cloud, lines and arrows handed to viser. What the browser
then spends drawing is not included.

The baseline is what updating the same picture costs without the editor's live state:
the scene read from its file, the 10,000-particle animation simulated from the first
frame to the current one ([`flowjax.simulate_particles`][]), the traces and the targets'
paths, all with compiled code already cached.
"""

import tempfile
import time
from pathlib import Path

import numpy as np

from ._common import block, row

SUITE = "edit"
# On a machine shared with other work the wall-clock figure is inflated by waiting for a
# core; the CPU time the update itself used (all threads) is reported beside it.
GOAL_SECONDS = 0.100


def _scene_file(folder: Path, rate: float) -> Path:
    import flowjax
    from flowjax._app._edit import SceneModel, new_emitter

    model = SceneModel.from_file(flowjax.example_scene("hose"))
    model.add_emitter(new_emitter("disc", rate=rate) | {"lifetime": 4.0, "radius": 0.05})
    path = folder / "hose.toml"
    model.save(path)
    return path


def run(*, quick: bool = False) -> list[dict]:
    import flowjax
    from flowjax._app._edit import Editor, _preview

    capacity = 2_000 if quick else 10_000
    rate = capacity / 2.0  # particles a second: the buffer is full after 2 s
    frame = 60  # 2 s at 30 frames a second
    drags = 8 if quick else 30
    with tempfile.TemporaryDirectory(prefix="flowjax-bench-edit-") as tmp:
        path = _scene_file(Path(tmp), rate)
        editor = Editor(path, capacity=capacity)
        try:
            editor.seek(frame)
            alive = int(editor.preview.particles().shape[0])
            cp = ("primitives", 0, "spline", "control_points", 5)
            start = np.asarray(editor.model.get(cp), float)
            # Measure the drag handler alone: no play ticks in between (while playing,
            # an edit itself advances the particles by the frame it shows).
            editor._tick_stop.set()
            editor._ticker.join()
            editor.playing = True
            # One drag to warm up (the first update of a session may still compile).
            editor.drag(cp, start, "start")
            editor.drag(cp, start + [0.0, 0.0, 0.01], "update")
            caches = (
                _preview._inspect.cache_size(),
                _preview._advance.cache_size(),
            )
            times, cpu = [], []
            for k in range(drags):
                if editor.preview.frame >= editor.preview.n_frames - 1:
                    editor.preview.frame = frame  # stay clear of the wrap to frame 0
                c0, t0 = time.process_time(), time.perf_counter()
                editor.drag(cp, start + [0.0, 0.01 * np.sin(k), 0.02 * k], "update")
                times.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
            editor.drag(cp, start, "end")
            recompiled = (
                _preview._inspect.cache_size(),
                _preview._advance.cache_size(),
            ) != caches
            # Paused, a drag updates the traces, arrows and target paths only.
            editor.playing = False
            editor.drag(cp, start, "start")
            paused = []
            for k in range(drags):
                t0 = time.perf_counter()
                editor.drag(cp, start + [0.0, 0.0, 0.01 * k], "update")
                paused.append(time.perf_counter() - t0)
            editor.drag(cp, start, "end")
            scene = editor.model.scene
        finally:
            editor.stop()

        # The baseline: the same picture from scratch (compiled code warm).
        import jax.numpy as jnp

        emitters = list(scene.emitters)

        def from_scratch():
            s = flowjax.load_scene(path)
            buf = flowjax.simulate_particles(
                s.field, emitters, editor.preview.key, s.t0, s.output.dt, frame, capacity
            )
            lines = flowjax.viz.streamlines(
                s.field,
                editor.preview.disc_center,
                editor.preview.disc_radius,
                32,
                5.0,
                steps=64,
            )
            paths = flowjax.advect(s.field, jnp.asarray(s.seeds), s.t0, s.dt, s.n_steps)
            block((buf.positions, lines, paths))

        from_scratch()
        base = []
        for _ in range(2 if quick else 3):
            t0 = time.perf_counter()
            from_scratch()
            base.append(time.perf_counter() - t0)

    med, p90 = float(np.median(times)), float(np.percentile(times, 90))
    b = float(np.min(base))
    import os

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    note = (
        f"{alive} live particles at frame {frame}; median of {drags} drag events, "
        f"p90 {1e3 * p90:.0f} ms, fastest {1e3 * min(times):.0f} ms; CPU time per update "
        f"{1e3 * float(np.median(cpu)):.0f} ms (median, all threads); "
        f"{'RECOMPILED during drags' if recompiled else 'no recompilation during drags'}; "
        f"load average {load:.1f} on {os.cpu_count()} cores"
    )
    return [
        row(
            SUITE,
            f"drag update, traces + {capacity}-particle preview",
            1e3 * med,
            "ms",
            baseline="re-simulating the preview from the first frame (scene reloaded)",
            baseline_value=1e3 * b,
            ratio=b / med,
            goal=f"<= {1e3 * GOAL_SECONDS:.0f} ms on the 2-core CPU",
            met=med <= GOAL_SECONDS and not recompiled,
            notes=note,
        ),
        row(
            SUITE,
            "drag update while paused (traces, arrows, target paths)",
            1e3 * float(np.median(paused)),
            "ms",
            goal=f"<= {1e3 * GOAL_SECONDS:.0f} ms",
            met=float(np.median(paused)) <= GOAL_SECONDS,
            notes=f"median of {drags}, p90 {1e3 * float(np.percentile(paused, 90)):.0f} ms",
        ),
    ]
