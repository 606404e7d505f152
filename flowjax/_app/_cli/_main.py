"""The parser and the entry points (`flowjax` and `python -m flowjax`)."""

import argparse
import sys
from collections.abc import Sequence

from ..._interrupt import EXIT_INTERRUPTED, Interrupts, exit_now
from .._scene._scene import RENDER
from . import _common
from ._bench import _cmd_bench
from ._check import _cmd_check
from ._common import EXIT_INVALID, EXIT_OK, EXIT_USAGE, _error
from ._demo import _cmd_demo
from ._edit import _cmd_edit
from ._figures import _cmd_figures
from ._fit import _cmd_fit
from ._render import _cmd_render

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


def _frames_arg(text: str) -> int | tuple[int, int]:
    """`--frames`: a count `N`, or a range `A:B` of frame indices (`A < B`)."""
    if ":" not in text:
        try:
            return int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected N or A:B, got {text!r}") from None
    a, _, b = text.partition(":")
    try:
        a, b = int(a), int(b)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected A:B with integers A < B, got {text!r}"
        ) from None
    if not 0 <= a < b:
        raise argparse.ArgumentTypeError(f"expected A:B with 0 <= A < B, got {text!r}")
    return a, b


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
            "  frames          frames/frame_0001.png, ... (matplotlib views)\n"
            "  animation       animation.gif\n"
            "  exr             renders/frame_0001.exr (R,G,B,A,Z) and .png (preview renderer)\n"
            "  motion_vectors  motion/frame_0001.exr (forward.u/v, backward.u/v; Vector.XYZW)\n"
            "  velocity_exr    velocity/velocity_0001.exr (vel.X/Y/Z, speed, div)\n"
            "  vdb             volumes/frame_0001.vdb (OpenVDB: velocity, speed, divergence\n"
            "                  on [output] volume's nodes)\n"
            "  usd             scene.usdc (time-sampled points, meshes, camera; needs usd-core)\n"
            "  obj, ply        meshes/<name>/<name>_0001.obj (Y up) | .ply (Z up), and\n"
            '                  particles/particles_0001.ply with "ply"\n'
            "  cache           particles.npz (see docs/particle-cache.md)\n"
            "plus render.json (what was written, and what had nothing to write). Sequences\n"
            "are numbered from [output] start_frame (default 1, as Blender, Houdini and Nuke\n"
            "count; --start-frame overrides it), the USD's first time code. See\n"
            "docs/scene-format.md, section [output].\n\n"
            "examples:\n"
            "  flowjax render out/hose/scene.toml --out out/hose-render\n"
            "  flowjax render hose.toml --out out/usd --what usd cache\n"
            "  flowjax render shot.toml --out parts/0 --frames 0:25   # a farm job's share\n"
            "  flowjax render --merge parts/* --out shot              # the shares joined"
        ),
    )
    render.add_argument("scene", nargs="?", help="the scene file (.toml)")
    render.add_argument("--out", required=True, help="output directory")
    render.add_argument(
        "--frames",
        type=_frames_arg,
        default=None,
        metavar="N|A:B",
        help="N: frames to render (default: the scene's); A:B: of the scene's animation "
        "(frames 0 to N), write frames A <= k < B only, each file as the whole run writes "
        "it (a render farm's share; see --merge)",
    )
    render.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="DIR",
        help="instead of rendering, join the folders of --frames A:B runs of one scene into "
        "--out: their frames, one USD file and one particle cache, as one run writes them",
    )
    render.add_argument(
        "--start-frame",
        type=int,
        default=None,
        metavar="N",
        help="the number of the first frame in every sequence and the USD's first time "
        "code, >= 0 (default: the scene's [output] start_frame, 1)",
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
    with Interrupts() as _common._interrupts:
        try:
            return _main(argv)
        finally:
            _common._interrupts = None


def run() -> None:
    """The `flowjax` console script and `python -m flowjax`.

    It keeps compiled programs in the per-user cache ([`flowjax.enable_compilation_cache`][]),
    set up before anything is compiled; `main` called from Python leaves JAX's settings
    as they are."""
    from ..._compilation import enable_compilation_cache

    enable_compilation_cache()
    code = main()
    if code == EXIT_INTERRUPTED:
        # Leave without the interpreter's shutdown, which can crash while XLA's compiler
        # threads still run.
        exit_now(code)
    sys.exit(code)


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse exits on --help and on bad usage
        return int(e.code or 0)
    if args.version:
        from ... import __version__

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
