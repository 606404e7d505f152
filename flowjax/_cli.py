"""The `flowjax` command line. Thin: it parses, validates, calls the library and reports."""

import argparse
import math
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

from ._interrupt import EXIT_INTERRUPTED, Interrupts, exit_now
from ._scene._limits import LIMITS, check_memory
from ._scene._scene import RENDER

_DESCRIPTION = """\
flowjax designs incompressible flow fields for computer animation (Gates 1994).

A scene file (TOML) describes the flow primitives, the targets the particles should meet
(paths to follow, regions to reach or avoid), what to fit and how to render. See
docs/scene-format.md for the format; `flowjax demo` runs the built-in example.

Commands:
  demo     fit the built-in hose/loop/bucket example and write its pictures
  check    validate a scene file and list every problem in it
  fit      fit a scene's parameters so the particles meet its targets
  render   advect a scene's particles and write plots and frames
  figures  write the thesis figures
  edit     open a scene in the interactive browser editor

Examples:
  flowjax demo --out out/demo
  flowjax check hose.toml
  flowjax fit hose.toml --out out/hose
  flowjax fit hose.toml --out out/hose --resume     (after Ctrl-C)
  flowjax render out/hose/scene.toml --out out/hose-render
  flowjax edit hose.toml                            (prints the editor's address)

Exit codes: 0 success; 1 invalid scene or output error; 2 bad command line;
3 the fit ended without reaching its targets; 130 interrupted (Ctrl-C).
"""

EXIT_OK, EXIT_INVALID, EXIT_USAGE, EXIT_NOT_REACHED = 0, 1, 2, 3
_interrupts: Interrupts | None = None
# The built-in example's goals, printed by `flowjax demo` only (a scene has its own tolerance).
DEMO_RMS_GOAL = 0.02
DEMO_TIME_GOAL = 30.0


class Progress:
    """A one-line progress bar with elapsed time and ETA, on stderr.

    [`Progress.wait`][] shows what is being waited for (the compiler, before the first
    step) with the elapsed time, redrawn from a background thread until the first update.
    """

    def __init__(self, total: int, label: str, stream: TextIO | None = None, width: int = 24):
        self.total = max(int(total), 1)
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        self.width = width
        self.start = time.perf_counter()
        self.first: float | None = None
        self.count = 0
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_print = -math.inf
        self._shown = False
        self._lock = threading.Lock()
        self._stop = threading.Event()

    def wait(self, what: str, every: float | None = None) -> None:
        """Until the first `update`, show `label: what` and the elapsed time (every 0.5 s
        on a terminal, every 5 s in a log)."""
        every = (0.5 if self._tty else 5.0) if every is None else every

        def line() -> str:
            return f"{self.label}: {what} {time.perf_counter() - self.start:.1f}s"

        def tick() -> None:
            while not self._stop.wait(every):
                with self._lock:
                    if self.first is not None or self._stop.is_set():
                        return
                    self._write(line(), force=True)

        with self._lock:
            self._write(line(), force=True)
        threading.Thread(target=tick, name="flowjax-progress", daemon=True).start()

    def _write(self, line: str, force: bool = False) -> None:
        now = time.perf_counter()
        # On a terminal, redraw in place; in a log, one line every few seconds at most.
        if self._tty:
            self.stream.write("\r" + line + "\033[K")
            self._shown = True
        elif force or now - self._last_print >= 5.0:
            self.stream.write(line + "\n")
            self._last_print = now
        self.stream.flush()

    def update(self, count: int, info: str = "") -> None:
        with self._lock:
            now = time.perf_counter()
            if self.first is None:
                # The first step includes compilation: leave it out of the ETA.
                self.first = now
                self._first_count = count
            self.count = count
            done = min(count / self.total, 1.0)
            bar = "#" * int(round(done * self.width))
            elapsed = now - self.start
            eta = ""
            if count > self._first_count and count < self.total:
                rate = (now - self.first) / (count - self._first_count)
                eta = f" eta {_seconds(rate * (self.total - count))}"
            line = (
                f"{self.label} [{bar:<{self.width}}] {count}/{self.total} "
                f"{elapsed:.1f}s{eta}{'  ' + info if info else ''}"
            )
            # The first step is always shown (it ends the wait), and the last.
            self._write(line, force=count >= self.total or count == self._first_count)

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            if self._shown:
                self.stream.write("\n")
                self.stream.flush()
                self._shown = False


def _seconds(s: float) -> str:
    return f"{s:.0f}s" if s < 120 else f"{s / 60:.1f}min"


def _error(message: str) -> None:
    print(f"flowjax: error: {message}", file=sys.stderr)


def _load(path: str):
    from ._scene import load_scene

    return load_scene(path)


def _scene_or_exit(path: str):
    from ._scene import SceneError

    try:
        return _load(path), None
    except SceneError as e:
        print(str(e), file=sys.stderr)
        return None, EXIT_INVALID


def _fit_problems(scene) -> list[str]:
    label = str(scene.path)
    out = []
    if not scene.fit.parameters:
        out.append(
            f"{label}:primitives: nothing to fit: no primitive has a `fit` list (for example "
            '`fit = ["control_points", "strength"]`)'
        )
    if not scene.targets:
        out.append(f"{label}:targets: nothing to fit to: the scene has no [[targets]]")
    return out


# -- check -------------------------------------------------------------------------------------


def _cmd_check(args: argparse.Namespace) -> int:
    from ._scene import SceneError

    try:
        scene = _load(args.scene)
    except SceneError as e:
        print(str(e))
        return EXIT_INVALID
    parts = ", ".join(f"{n} ({k})" for n, k in zip(scene.primitives, scene.kinds))
    fitted = ", ".join(f"{a}.{b}" for a, b in scene.fit.parameters) or "nothing"
    print(f"{args.scene}: OK")
    print(f"  primitives: {parts}")
    print(f"  targets: {', '.join(t.name for t in scene.targets) or 'none'}")
    print(f"  fits: {fitted}")
    print(f"  frames: {scene.n_steps} at dt = {scene.dt:g} s from t0 = {scene.t0:g} s")
    for line in scene.choices:
        print(f"  chose: {line}" if not line.startswith(" ") else f"  {line}")
    return EXIT_OK


# -- fit ---------------------------------------------------------------------------------------


def _advect_targets(field, scene, frames: int | None = None, dt: float | None = None):
    from ._advect import advect_particles

    frames = scene.n_steps if frames is None else frames
    dt = scene.dt if dt is None else dt
    out = advect_particles(field, scene.seeds, scene.t0, dt, frames)
    import numpy as np

    return np.asarray(out.positions), np.asarray(out.times), np.asarray(out.alive)


def _unfinished_checkpoint(checkpoint: Path, max_steps: int) -> int | None:
    """The step of an unfinished fit's checkpoint (interrupted, or stopped by a failure);
    `None` when there is none or when its fit finished (converged, reached its targets or
    took its `max_steps`), so that starting over loses nothing."""
    from ._files._checkpoint import load_checkpoint

    if not checkpoint.exists():
        return None
    try:
        ck = load_checkpoint(checkpoint)
    except ValueError:  # unreadable: keep it, the user decides
        return 0
    if ck["done"] or ck["step"] >= max_steps:
        return None
    return int(ck["step"])


def _saved_progress(checkpoint: Path, resume_command: str) -> str:
    """What a fit interrupted now leaves behind, as printed on exit."""
    from ._files._checkpoint import load_checkpoint

    try:
        step = int(load_checkpoint(checkpoint)["step"])
    except ValueError:  # no checkpoint (or an unreadable one) yet
        return "flowjax: interrupted before the first solver step; nothing to resume\n"
    return (
        f"flowjax: interrupted; progress saved in {checkpoint} (step {step})\n"
        f"  resume with: {resume_command}\n"
    )


def _failure_message(e: BaseException) -> str:
    """The message of a runtime check that failed inside compiled code, without the stack
    that JAX and Equinox print around it."""
    import re

    text = str(e).strip()
    m = re.search(r"EquinoxRuntimeError: (.+)", text)
    if m:
        return m.group(1).strip()
    noise = ("Above is the stack", "Below is the stack", "---", "An error occurred", "Traceback")
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith(noise) and not line.startswith("File "):
            return line
    return type(e).__name__


def _runaway_primitives(scene, limit: float = 1e15) -> list[str]:
    """The primitives whose velocity at the targets' seeds, at the start, is not finite or
    past `limit` (a speed no scene means, which overflows float32 within a few frames)."""
    import numpy as np

    from ._field import sample

    lines = []
    seeds = np.asarray(scene.seeds)
    if seeds.size == 0:
        return lines
    for i, (name, prim, w) in enumerate(
        zip(scene.primitives, scene.field.fields, scene.field.weights)
    ):
        try:
            weight = np.asarray(w(scene.t0) if callable(w) else w, float)
            v = np.asarray(sample(prim, seeds, scene.t0), float) * weight
        except Exception:  # a primitive that cannot be sampled alone says nothing here
            continue
        speed = np.linalg.norm(v, axis=-1)
        worst = float(np.max(np.where(np.isfinite(speed), speed, np.inf)))
        if not worst <= limit:
            lines.append(
                f"{scene.path}:primitives[{i}] ({name}) moves the seeds at speed {worst:.3g} at "
                f"t = {scene.t0:g}: no particle path survives that; check its strength"
            )
    return lines


def run_fit(
    scene,
    out: Path,
    *,
    resume: bool,
    max_steps: int | None,
    solver: str | None,
    plots: bool,
    demo: bool | str = False,
    force: bool = False,
) -> int:
    from . import __version__
    from ._design import fit
    from ._files._write import write_json
    from ._scene import save_scene

    checkpoint = out / "checkpoint.npz"
    if demo:
        command = "flowjax demo" if demo in (True, "hose") else f"flowjax demo {demo}"
    else:
        command = f"flowjax fit {scene.path}"
    resume_command = f"{command} --out {out} --resume"
    written = [out / n for n in ("report.json", "scene.toml", "checkpoint.npz")]
    if plots:
        written += [out / "before.png", out / "after.png", out / "design.png"]
    source = Path(scene.path).resolve()
    for f in written:
        if f.resolve() == source:
            _error(
                f"--out {out}: the fit writes {f.name} there, which is the input scene "
                f"{scene.path}; choose another --out (the input is never overwritten)"
            )
            return EXIT_INVALID
    overrides: dict[str, Any] = {}
    if max_steps is not None:
        overrides["max_steps"] = max_steps
    if solver is not None:
        overrides["solver"] = solver
    kwargs = scene.fit_arguments(**overrides)
    if not resume and checkpoint.exists():
        step = _unfinished_checkpoint(checkpoint, kwargs["max_steps"])
        if step is not None and not force:
            _error(
                f"{checkpoint} holds an unfinished fit (step {step}); continue it with "
                f"`{resume_command}`, or start over with --force"
            )
            return EXIT_INVALID
        checkpoint.unlink()
    tolerance = kwargs["tolerance"]
    if resume and not checkpoint.exists():
        print(
            f"flowjax: no checkpoint at {checkpoint}; starting from the scene's values",
            file=sys.stderr,
        )
    elif resume:
        print(f"flowjax: resuming from {checkpoint}", file=sys.stderr)
    _on_forced_exit(lambda: _saved_progress(checkpoint, resume_command))

    before = None
    if plots:
        before = _advect_targets(scene.field, scene)

    for line in scene.choices:
        print(f"chose: {line}" if not line.startswith(" ") else line)
    bar = Progress(kwargs["max_steps"], f"fit {kwargs['solver']}")
    bar.wait("compiling the solver step")
    try:
        sol = fit(
            scene.field,
            scene.targets,
            callback=lambda s: bar.update(s.step, f"loss {s.loss:.3e}"),
            checkpoint=checkpoint,
            resume=resume,
            **kwargs,
        )
    except ValueError as e:
        # The checkpoint belongs to another problem (scene, targets, starting values), or
        # the loss is not finite at the start.
        bar.close()
        _error(str(e))
        for line in _runaway_primitives(scene):
            print(f"  {line}", file=sys.stderr)
        if resume:
            print(
                f"  start over with: {command} --out {out} --force (the checkpoint is replaced)",
                file=sys.stderr,
            )
        return EXIT_INVALID
    except KeyboardInterrupt:
        # Before the first step finished (while compiling): there is no progress to keep.
        bar.close()
        print(
            "flowjax: interrupted before the first solver step; nothing to resume", file=sys.stderr
        )
        return EXIT_INTERRUPTED
    except RuntimeError as e:
        # A runtime check inside the solver step failed (a NaN or inf trajectory, a radius
        # driven negative): report it, and where the last good parameters are.
        bar.close()
        _error(f"the fit failed: {_failure_message(e)}")
        for line in _runaway_primitives(scene):
            print(f"  {line}", file=sys.stderr)
        if checkpoint.exists():
            print(
                f"  the last good parameters are in {checkpoint}; continue from them with "
                f"--resume (after fixing the scene), or inspect them",
                file=sys.stderr,
            )
        return EXIT_INVALID
    finally:
        bar.close()

    met = sol.relative_rms_error <= tolerance
    report = sol.report()
    report.update(
        {
            "scene": str(scene.path),
            "scene_name": scene.name,
            "flowjax_version": __version__,
            "checkpoint": str(checkpoint),
            "tolerance": {"relative_rms_error": tolerance, "met": met},
        }
    )
    if demo:
        report["goal"] = {
            "relative_rms_error": DEMO_RMS_GOAL,
            "relative_rms_error_met": sol.relative_rms_error <= DEMO_RMS_GOAL,
            "wall_seconds": DEMO_TIME_GOAL,
            "wall_seconds_met": sol.total_wall_seconds <= DEMO_TIME_GOAL,
        }
    write_json(out / "report.json", report)
    if sol.result == "cancelled":
        print(
            f"flowjax: interrupted after {sol.iterations} steps; progress saved in {checkpoint}",
            file=sys.stderr,
        )
        print(f"  resume with: {resume_command}", file=sys.stderr)
        return EXIT_INTERRUPTED
    fitted = scene.with_field(sol.field)
    save_scene(fitted, out / "scene.toml")
    files = [out / "report.json", out / "scene.toml"]
    if plots:
        from ._io._plot import plot_design, plot_trajectories

        after = _advect_targets(sol.field, scene)
        view = scene.output.view
        dpi = scene.output.dpi
        files.append(
            plot_trajectories(
                out / "before.png",
                {"before the fit": before[0]},
                scene.targets,
                title=f"{scene.name or 'scene'}: before the fit",
                view=view,
                dpi=dpi,
            )
        )
        files.append(
            plot_trajectories(
                out / "after.png",
                {"after the fit": after[0]},
                scene.targets,
                title=f"{scene.name or 'scene'}: after {sol.iterations} steps "
                f"({100 * sol.relative_rms_error:.2f}% rms error)",
                view=view,
                dpi=dpi,
            )
        )
        streams = [None, None]
        if scene.emitters:
            # The emitters' stream in each field, as `flowjax render` releases it.
            import jax.random as jr
            import numpy as np

            from ._advect import simulate_particles

            o = scene.output
            for k, field in enumerate((scene.field, sol.field)):
                buf = simulate_particles(
                    field,
                    list(scene.emitters),
                    jr.PRNGKey(o.seed),
                    scene.t0,
                    scene.dt,
                    scene.n_steps,
                    o.capacity,
                )
                streams[k] = tuple(np.asarray(a) for a in (buf.positions, buf.alive, buf.ages))
        files.append(
            plot_design(
                out / "design.png",
                before[0],
                after[0],
                scene.targets,
                sol.loss_history,
                title=f"{scene.name or 'scene'}: {sol.iterations} steps of {sol.solver}, "
                f"{100 * sol.relative_rms_error:.2f}% rms error (tolerance {100 * tolerance:g}%)",
                titles=("before the fit", f"after the fit ({sol.iterations} steps)"),
                tolerance=tolerance,
                view=view,
                dpi=dpi,
                stream_before=streams[0],
                stream_after=streams[1],
            )
        )

    print(f"fit: {sol.result} ({sol.message})")
    for t in sol.targets:
        print(
            f"  {t.name}: rms error {t.rms_error:.4g} ({100 * t.relative_rms_error:.2f}% of "
            f"{t.target_size:g}), max {t.max_error:.4g}"
        )
    wall = f"{sol.wall_seconds:.1f} s"
    if sol.total_wall_seconds > sol.wall_seconds + 0.05:
        wall += f" ({sol.total_wall_seconds:.1f} s with the runs before --resume)"
    print(f"  {sol.iterations} steps of {sol.solver} in {wall}")
    if sol.jacobian is not None:
        print(
            f"  Jacobian: {sol.jacobian} ({sol.num_parameters} parameters, "
            f"{sol.num_residuals} residuals)"
        )
    print(
        f"tolerance: relative rms error {100 * sol.relative_rms_error:.2f}% (the scene's "
        f"tolerance {100 * tolerance:g}%: {'met' if met else 'NOT met'})"
    )
    if demo:
        g = report["goal"]
        print(
            f"goal: relative rms error {100 * sol.relative_rms_error:.2f}% (goal "
            f"{100 * DEMO_RMS_GOAL:g}%: {'met' if g['relative_rms_error_met'] else 'NOT met'}); "
            f"fit wall time {sol.total_wall_seconds:.1f} s (goal {DEMO_TIME_GOAL:g} s: "
            f"{'met' if g['wall_seconds_met'] else 'NOT met'})"
        )
    if sol.result in ("max_steps", "targets_not_reached"):
        for line in _strategy_hints(scene):
            print(f"hint: {line}")
    if sol.result == "nan":
        print(
            f"flowjax: the fit stopped at a NaN; the last good parameters are in {checkpoint} "
            f"and {out / 'scene.toml'}",
            file=sys.stderr,
        )
    print("wrote:")
    for f in files:
        print(f"  {f}")
    return EXIT_OK if sol.result == "success" else EXIT_NOT_REACHED


def _strategy_hints(scene) -> list[str]:
    """What to try when a fit stops short: start each hand-placed spline flow on a drawn
    path of the scene (the strategy docs/tutorials/inverse-design.md measures), and let
    stalled solves restart."""
    from ._design import PathTarget

    paths = [t.name for t in scene.targets if isinstance(t, PathTarget)]
    lines = []
    for name, kind, entry in zip(scene.primitives, scene.kinds, scene._entries):
        if kind == "spline_flow" and "from_target" not in entry.spec["spline"] and paths:
            lines.append(
                f"start {name!r} on the drawn path: [primitives.spline] "
                f'from_target = "{paths[0]}" (the spline is fitted to the path when the '
                "scene loads; a straight or hand-placed start often stalls on winding paths)"
            )
    if scene.solver.restarts == 0:
        lines.append("let a stalled solve start again from a perturbed best: [solver] restarts = 3")
    return lines


def _prepare_out(out: str) -> Path | None:
    from ._files._write import ensure_writable_dir

    try:
        return ensure_writable_dir(out)
    except ValueError as e:
        _error(str(e))
        return None


def _bad_max_steps(args: argparse.Namespace) -> bool:
    n, limit = args.max_steps, LIMITS["solver.max_steps"]
    if n is not None and not 0 <= n <= limit:
        _error(f"--max-steps must be in [0, {limit:,}], got {n}")
        return True
    return False


def _cmd_fit(args: argparse.Namespace) -> int:
    from ._design._fit import SOLVERS

    if args.solver is not None and args.solver not in SOLVERS:
        _error(f"unknown --solver {args.solver!r}; choose one of {', '.join(SOLVERS)}")
        return EXIT_USAGE
    if _bad_max_steps(args):
        return EXIT_USAGE
    scene, code = _scene_or_exit(args.scene)
    if scene is None:
        return code
    problems = _fit_problems(scene)
    if problems:
        print("\n".join(problems), file=sys.stderr)
        return EXIT_INVALID
    out = _prepare_out(args.out)
    if out is None:
        return EXIT_INVALID
    return run_fit(
        scene,
        out,
        resume=args.resume,
        max_steps=args.max_steps,
        solver=args.solver,
        plots=not args.no_plots,
        force=args.force,
    )


def _cmd_demo(args: argparse.Namespace) -> int:
    from ._scene import example_description, example_names, example_scene

    if args.list:
        names = example_names()
        width = max(len(n) for n in names)
        for n in names:
            print(f"{n:<{width}}  {example_description(n)}")
        return EXIT_OK
    if args.name not in example_names():
        _error(f"no demo {args.name!r}; choose one of {', '.join(example_names())} (--list)")
        return EXIT_USAGE
    if _bad_max_steps(args):
        return EXIT_USAGE
    scene = _load(str(example_scene(args.name)))
    out = _prepare_out(args.out or ("out/demo" if args.name == "hose" else f"out/{args.name}"))
    if out is None:
        return EXIT_INVALID
    print(f"flowjax demo: fitting {scene.path.name}: {scene.description}")
    return run_fit(
        scene,
        out,
        resume=args.resume,
        max_steps=args.max_steps,
        solver=None,
        plots=True,
        demo=args.name,
        force=args.force,
    )


# -- render ------------------------------------------------------------------------------------


def _cmd_render(args: argparse.Namespace) -> int:
    import importlib.util

    import numpy as np

    from ._files._write import write_json
    from ._io._plot import plot_trajectories, render_frames, write_gif
    from ._scene._render import simulate_scene, write_scene_outputs

    scene, code = _scene_or_exit(args.scene)
    if scene is None:
        return code
    o = scene.output
    frames = o.frames if args.frames is None else args.frames
    if not 1 <= frames <= LIMITS["output.frames"]:
        _error(f"--frames must be in [1, {LIMITS['output.frames']:,}], got {frames}")
        return EXIT_USAGE
    if args.frames is not None:
        from ._scene._read import Reader
        from ._scene._scene import scene_memory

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
    render = set(o.render) if args.what is None else set(args.what)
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
        bar = Progress(positions.shape[0], "render frames")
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
            )
        finally:
            bar.close()
        files.append(out / "frames" / "frame_*.png")
    if "animation" in render and frame_files:
        files.append(write_gif(out / "animation.gif", frame_files, 1.0 / o.dt))
    if render & {"exr", "motion_vectors"}:
        bar = Progress(positions.shape[0], "render exr")
        try:
            extra = write_scene_outputs(scene, data, out, render, progress=bar.update)
        finally:
            bar.close()
    else:
        extra = write_scene_outputs(scene, data, out, render)
    seen = set(files)
    for f in map(Path, extra):
        # One line per folder of frames.
        if f.parent.name in ("renders", "motion", "velocity"):
            f = f.parent / f"*{f.suffix}"
        if f not in seen:
            seen.add(f)
            files.append(f)
    summary = {
        "scene": str(scene.path),
        "frames": int(frames),
        "dt": o.dt,
        "seeds": int(traced.shape[1]),
        "emitters": len(scene.emitters),
        "meshes": [m.name for m in o.meshes],
        "outputs": sorted(render),
        "particles_alive_at_end": int(np.sum(alive[-1])),
        "particles_stopped": dict(data.stopped),
        "wall_seconds": time.perf_counter() - start,
        "files": [str(f) for f in files],
    }
    write_json(out / "render.json", summary)
    print(
        f"render: {frames + 1} frames, {summary['particles_alive_at_end']} particles alive at "
        f"the end, in {summary['wall_seconds']:.1f} s; wrote:"
    )
    for f in [*files, out / "render.json"]:
        print(f"  {f}")
    return EXIT_OK


_STOPPED = {
    "nonfinite": "the flow was NaN or inf where they were (nonfinite)",
    "out_of_bounds": "they left the bounding box (out_of_bounds)",
    "solver_failed": "the adaptive solver gave up (solver_failed)",
    "expired": "they outlived their lifetime (expired)",
    "unresolved": "a step could not resolve the flow, as at a singular core (unresolved)",
}


# -- bench -------------------------------------------------------------------------------------


def _cmd_bench(args: argparse.Namespace) -> int:
    from ._bench import SUITES, format_markdown, format_table, run_suites, write_json
    from ._files._atomic import atomic_write_bytes, check_writable

    for name in args.suite or []:
        if name not in SUITES:
            raise ValueError(f"bench: unknown suite {name!r}; choose from {', '.join(SUITES)}.")
    # The output folders are checked before minutes of benchmarks, not after.
    check_writable([p for p in (args.json, args.markdown) if p], "flowjax bench")
    printed = [False]

    def echo(rows):
        print(format_table(rows, header=not printed[0]), flush=True)
        printed[0] = True

    report = run_suites(args.suite, quick=args.quick, echo=echo)
    m = report["machine"]
    print(
        f"\n{m['backend']} ({m['device']}, {m['devices']} device(s), {m['cores']} cores), "
        f"jax {m['jax']}; float32 peak {report['peak_flops']:.2e} FLOP/s (matrix product, "
        f"this run); load average {m['load_average']}"
    )
    if args.json:
        write_json(args.json, report)
        print(f"wrote {args.json}")
    if args.markdown:
        atomic_write_bytes(args.markdown, format_markdown(report["rows"]).encode())
        print(f"wrote {args.markdown}")
    return 0


# -- figures -----------------------------------------------------------------------------------


def _cmd_figures(args: argparse.Namespace) -> int:
    try:
        from ._viz._figures import make_thesis_figures
    except ImportError as e:
        _error(f"the thesis figures are not available in this installation: {e}")
        return EXIT_INVALID
    out = _prepare_out(args.out)
    if out is None:
        return EXIT_INVALID
    start = time.perf_counter()
    paths = make_thesis_figures(out)
    seconds = time.perf_counter() - start
    print(f"flowjax figures: wrote {len(paths)} figures to {out} in {seconds:.1f} s")
    for p in paths:
        print(f"  {p}")
    return EXIT_OK


# -- edit --------------------------------------------------------------------------------------


def _cmd_edit(args: argparse.Namespace) -> int:
    scene, code = _scene_or_exit(args.scene)
    if scene is None:
        return code
    if args.port < 0 or args.port > 65535:
        _error(f"--port must be in 0..65535, got {args.port}")
        return EXIT_USAGE
    if args.capacity < 1:
        _error(f"--capacity must be >= 1, got {args.capacity}")
        return EXIT_USAGE
    if args.no_token and args.host not in ("127.0.0.1", "localhost", "::1"):
        print(
            f"flowjax edit: warning: --no-token with --host {args.host}: anyone who can reach "
            "this machine's port can edit and save the scene",
            file=sys.stderr,
        )
    try:
        from ._edit import Editor
    except ImportError as e:
        _error(f"the editor needs viser: pip install 'flowjax-design[edit]' ({e})")
        return EXIT_INVALID
    try:
        editor = Editor(
            args.scene,
            host=args.host,
            port=args.port,
            save_to=args.save_to,
            capacity=args.capacity,
            token=not args.no_token,
        )
    except OSError as e:
        _error(f"cannot serve the editor on {args.host}:{args.port}: {e}")
        return EXIT_INVALID
    try:
        print(f"flowjax edit: {args.scene} at {editor.url}", flush=True)
        print("  press Ctrl-C to stop (Save writes the scene file)", flush=True)
        editor.wait()
    except KeyboardInterrupt:  # Ctrl-C is how the editor is meant to stop
        pass
    finally:
        editor.stop()
    if editor.model.dirty:
        print(f"flowjax edit: stopped with unsaved edits ({args.scene} is unchanged)")
    return EXIT_OK


# -- the parser --------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(prog="flowjax", description=_DESCRIPTION, formatter_class=fmt)
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    demo = sub.add_parser(
        "demo",
        help="fit a built-in example (default: the hose/loop/bucket) and write its pictures",
        formatter_class=fmt,
        description=(
            "Fit a built-in example end to end. The default, hose: water from a hose nozzle\n"
            "should make a loop and land in a bucket (Gates 1994, section 4.1). The others\n"
            "are flowjax's design suite, each from a naive start (--list shows them). Writes\n"
            "report.json, the fitted scene.toml and before/after plots to --out, and prints\n"
            "the error and time against the goals (2% relative rms error, 30 s).\n\n"
            "examples:\n  flowjax demo --out out/demo\n  flowjax demo --list\n"
            "  flowjax demo figure-eight"
        ),
    )
    demo.add_argument(
        "name", nargs="?", default="hose", help="which example (default: hose; see --list)"
    )
    demo.add_argument("--list", action="store_true", help="list the examples and exit")
    demo.add_argument(
        "--out", default=None, help="output directory (default: out/demo, or out/NAME)"
    )
    demo.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted demo from --out/checkpoint.npz",
    )
    demo.add_argument(
        "--force",
        action="store_true",
        help="start over even if --out holds an unfinished fit's checkpoint",
    )
    demo.add_argument(
        "--max-steps",
        type=int,
        default=None,
        metavar="N",
        help="solver steps (default: the example's)",
    )
    demo.set_defaults(func=_cmd_demo)

    check = sub.add_parser(
        "check",
        help="validate a scene file and list every problem",
        formatter_class=fmt,
        description=(
            "Validate a scene file without running anything. Prints OK and a summary, or every\n"
            "problem as file:key.path: what was expected, what was found; exits 1 on problems.\n\n"
            "example:\n  flowjax check hose.toml"
        ),
    )
    check.add_argument("scene", help="the scene file (.toml)")
    check.set_defaults(func=_cmd_check)

    fitp = sub.add_parser(
        "fit",
        help="fit a scene's parameters to its targets",
        formatter_class=fmt,
        description=(
            "Fit the parameters a scene marks with `fit = [...]` so that particles meet its\n"
            "targets. Writes to --out: report.json (errors, iterations, time, result),\n"
            "scene.toml (the fitted scene, loadable again), before.png, after.png and\n"
            "design.png (both side by side with the loss), and checkpoint.npz (progress).\n"
            "The result is judged by the scene's [solver] tolerance. Ctrl-C stops cleanly;\n"
            "--resume continues from the checkpoint to the same result as an uninterrupted\n"
            "run. The input scene is never overwritten, and\n"
            "an unfinished checkpoint in --out is kept unless --resume or --force is given.\n\n"
            "examples:\n"
            "  flowjax fit hose.toml --out out/hose\n"
            "  flowjax fit hose.toml --out out/hose --max-steps 10 --solver gauss-newton\n"
            "  flowjax fit hose.toml --out out/hose --resume"
        ),
    )
    fitp.add_argument("scene", help="the scene file (.toml)")
    fitp.add_argument("--out", required=True, help="output directory")
    fitp.add_argument("--resume", action="store_true", help="continue from --out/checkpoint.npz")
    fitp.add_argument(
        "--force",
        action="store_true",
        help="start over even if --out holds an unfinished fit's checkpoint",
    )
    fitp.add_argument(
        "--max-steps",
        type=int,
        default=None,
        metavar="N",
        help="solver steps (default: the scene's [solver] max_steps)",
    )
    fitp.add_argument(
        "--solver",
        default=None,
        metavar="NAME",
        help="solver (default: the scene's): levenberg-marquardt, gauss-newton, "
        "dogleg, bfgs, adam, lbfgs, lbfgsb, projected-gradient",
    )
    fitp.add_argument("--no-plots", action="store_true", help="skip before/after plots")
    fitp.set_defaults(func=_cmd_fit)

    render = sub.add_parser(
        "render",
        help="advect a scene's particles and write plots, EXR, USD, meshes and caches",
        formatter_class=fmt,
        description=(
            "Advect the particles of a scene (its targets' seeds and emitters) and its\n"
            "[[output.meshes]], and write what its [output] render list asks for (--what\n"
            "overrides it), every file atomically:\n"
            "  trajectories    trajectories.png (paths against the targets)\n"
            "  frames          frames/frame_0000.png, ... (matplotlib views)\n"
            "  animation       animation.gif\n"
            "  exr             renders/frame_0000.exr (R,G,B,A,Z) and .png (preview renderer)\n"
            "  motion_vectors  motion/frame_0000.exr (forward.u/v, backward.u/v in pixels)\n"
            "  velocity_exr    velocity/velocity_0000.exr (vel.X/Y/Z, speed, div)\n"
            "  usd             scene.usdc (time-sampled points, meshes, camera; needs usd-core)\n"
            "  obj, ply        meshes/<name>/<name>_0000.obj|ply (and particles/*.ply)\n"
            "  cache           particles.npz (see docs/particle-cache.md)\n"
            "plus render.json. See docs/scene-format.md, section [output].\n\n"
            "examples:\n"
            "  flowjax render out/hose/scene.toml --out out/hose-render\n"
            "  flowjax render hose.toml --out out/usd --what usd cache"
        ),
    )
    render.add_argument("scene", help="the scene file (.toml)")
    render.add_argument("--out", required=True, help="output directory")
    render.add_argument(
        "--frames",
        type=int,
        default=None,
        metavar="N",
        help="frames to render (default: the scene's)",
    )
    render.add_argument(
        "--what",
        nargs="+",
        default=None,
        choices=RENDER,
        help="what to write (default: the scene's [output] render)",
    )
    render.set_defaults(func=_cmd_render)

    figures = sub.add_parser(
        "figures",
        help="write the thesis figures",
        formatter_class=fmt,
        description="Write the figures of the thesis reproduction.\n\n"
        "example:\n  flowjax figures --out out/figures",
    )
    figures.add_argument(
        "--out", default="out/figures", help="output directory (default: out/figures)"
    )
    figures.set_defaults(func=_cmd_figures)

    edit = sub.add_parser(
        "edit",
        help="open a scene in the interactive browser editor",
        formatter_class=fmt,
        description=(
            "Serve an interactive editor for a scene file (Gates 1994, section 5.2) and print\n"
            "its address: drag primitives and spline control points, set strengths, radii,\n"
            "weights and quadrature order, inspect the flow with particle traces, arrow grids\n"
            "and the emitters' particles, fit to the targets, undo, and save.\n"
            "It listens on 127.0.0.1 only unless --host says otherwise.\n\n"
            "examples:\n"
            "  flowjax edit hose.toml\n"
            "  flowjax edit hose.toml --port 8080 --save-to edited.toml\n"
            "  flowjax edit hose.toml --host 0.0.0.0    (reachable from other machines)"
        ),
    )
    edit.add_argument("scene", help="the scene file (.toml)")
    edit.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1)"
    )
    edit.add_argument(
        "--port", type=int, default=0, help="port to listen on (default: 0, a free port)"
    )
    edit.add_argument(
        "--save-to", default=None, metavar="FILE", help="where Save writes (default: SCENE)"
    )
    edit.add_argument(
        "--no-token",
        action="store_true",
        help="serve without the per-session token in the address (any program that can "
        "reach the port can then edit and save the scene)",
    )
    edit.add_argument(
        "--capacity",
        type=int,
        default=10_000,
        metavar="N",
        help="emitted particles in the preview at most (default: 10000)",
    )
    edit.set_defaults(func=_cmd_edit)

    bench = sub.add_parser(
        "bench",
        help="run the performance benchmarks and print a table",
        description="Run flowjax's benchmark suites: each figure as absolute throughput, as a "
        "ratio to a baseline measured in the same run, and as a fraction of the float32 peak "
        "measured in the same run (see docs/performance.md).",
    )
    bench.add_argument("--quick", action="store_true", help="smaller problems (a smoke test)")
    bench.add_argument(
        "--suite",
        action="append",
        metavar="NAME",
        help="run only this suite (repeatable): spline, preview, turbulence, gradient, "
        "compile, design, simulate, render, edit, startup",
    )
    bench.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    bench.add_argument(
        "--markdown", metavar="PATH", help="also write the table as Markdown (as in the docs)"
    )
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one `flowjax` command and return its exit code.

    Ctrl-C ends any command with exit code 130 within two seconds (see `_interrupt`): a
    fit saves its progress first when the main thread can, and says what was saved."""
    global _interrupts
    with Interrupts() as _interrupts:
        try:
            return _main(argv)
        finally:
            _interrupts = None


def run() -> None:
    """The `flowjax` console script and `python -m flowjax`.

    It keeps compiled programs in the per-user cache ([`flowjax.enable_compilation_cache`][]),
    set up before anything is compiled; `main` called from Python leaves JAX's settings
    as they are."""
    from ._compilation import enable_compilation_cache

    enable_compilation_cache()
    code = main()
    if code == EXIT_INTERRUPTED:
        # Leave without the interpreter's shutdown, which can crash while XLA's compiler
        # threads still run.
        exit_now(code)
    sys.exit(code)


def _on_forced_exit(farewell) -> None:
    """What to print if Ctrl-C has to end the process before the command returns."""
    if _interrupts is not None:
        _interrupts.farewell = farewell


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse exits on --help and on bad usage
        return int(e.code or 0)
    if args.version:
        from . import __version__

        print(__version__)
        return EXIT_OK
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("flowjax: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except ValueError as e:  # unwritable outputs and other bad input, named by the library
        _error(str(e))
        return EXIT_INVALID


if __name__ == "__main__":
    run()
