"""`flowjax fit`: fit a scene's parameters so the particles meet its targets (and the fit
that `flowjax demo` runs)."""

import argparse
import sys
from pathlib import Path
from typing import Any

from ..._interrupt import EXIT_INTERRUPTED
from ._check import _fit_problems
from ._common import (
    EXIT_INVALID,
    EXIT_NOT_REACHED,
    EXIT_OK,
    EXIT_USAGE,
    Progress,
    _bad_max_steps,
    _error,
    _failure_message,
    _on_forced_exit,
    _prepare_out,
    _saved_progress,
    _scene_or_exit,
    _unfinished_checkpoint,
)

# The built-in example's goals, printed by `flowjax demo` only (a scene has its own tolerance).
DEMO_RMS_GOAL = 0.02


DEMO_TIME_GOAL = 30.0


def _advect_targets(field, scene, frames: int | None = None, dt: float | None = None):
    from ..._advect import advect_particles

    frames = scene.n_steps if frames is None else frames
    dt = scene.dt if dt is None else dt
    out = advect_particles(field, scene.seeds, scene.t0, dt, frames)
    import numpy as np

    return np.asarray(out.positions), np.asarray(out.times), np.asarray(out.alive)


def _runaway_primitives(scene, limit: float = 1e15) -> list[str]:
    """The primitives whose velocity at the targets' seeds, at the start, is not finite or
    past `limit` (a speed no scene means, which overflows float32 within a few frames)."""
    import numpy as np

    from ..._field import sample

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
    from ... import __version__
    from ..._design import fit
    from ..._files._write import write_json
    from .._scene import save_scene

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
        from ..._io._plot import plot_design, plot_trajectories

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

            from ..._advect import simulate_particles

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
    from ..._design import PathTarget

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


def _cmd_fit(args: argparse.Namespace) -> int:
    from ..._design._fit import SOLVERS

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
